"""A function compiled ahead of time by AOTInductor, for calls too small for torch.compile's per-call cost.

A torch.compile call checks dynamo's guards in Python and runs AOT
autograd's wrappers around the kernel: ~100-130 µs a call on this 2-core CPU,
twice the kernel of one environment's control step. :class:`Exported` exports
the function once per structure and tensor layout of its arguments
(``torch.export``, then ``torch._inductor.aoti_compile_and_package``), and a
call then costs a walk of the arguments, one C++ check of the tensors'
layout (torch's own ``TensorGuards``) and the kernel.

Packages are kept on disk, in ``$AFLC_GYM_CACHE`` (default
``~/.cache/aflc_gym``), keyed by everything that shapes the code: the
function and its non-tensor arguments (functions by qualified name), the
tensors' shapes, strides, dtypes and devices, the torch version, the CPU's
vector ISA and a hash of this package's source. A later process loads the
package instead of compiling it.
"""
from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import os
import platform
import tempfile
import warnings
from pathlib import Path
from typing import Callable, NamedTuple

import torch
import torch._inductor.cpu_vec_isa
from torch._C._dynamo.guards import TensorGuards

__all__ = ["Exported", "cache_dir", "written_beside"]

#: Stands for a tensor in the skeleton of a call's arguments.
_TENSOR = object()


class _Node(NamedTuple):
    """A container in a skeleton: its type, its keys (a dict's) and its items' skeletons."""

    kind: type
    keys: tuple | None
    items: tuple


def cache_dir() -> Path:
    """Where compiled packages (and curve tables, :mod:`aflc_gym.curves`) are kept: ``$AFLC_GYM_CACHE``, or ``~/.cache/aflc_gym``."""
    return Path(os.environ.get("AFLC_GYM_CACHE") or Path.home() / ".cache" / "aflc_gym")


@contextlib.contextmanager
def written_beside(path: Path):
    """A new temporary file's name beside ``path`` (its folder made if need
    be), renamed to ``path`` when the block ends and removed if it raises:
    no process reads a half-written file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".", suffix=path.suffix)
    os.close(fd)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def _split(x, tensors: list):
    """The skeleton of ``x``: ``x`` with each tensor appended to ``tensors``
    and replaced by ``_TENSOR``; tuples, named tuples, lists and dicts are walked."""
    if isinstance(x, torch.Tensor):
        tensors.append(x)
        return _TENSOR
    if isinstance(x, (tuple, list)):
        return _Node(type(x), None, tuple(_split(item, tensors) for item in x))
    if isinstance(x, dict):
        return _Node(dict, tuple(x), tuple(_split(item, tensors) for item in x.values()))
    return x


def _fill(skeleton, tensors):
    """The inverse of :func:`_split`: the skeleton with its tensors from the iterator ``tensors``."""
    if skeleton is _TENSOR:
        return next(tensors)
    if isinstance(skeleton, _Node):
        items = [_fill(item, tensors) for item in skeleton.items]
        if skeleton.kind is dict:
            return dict(zip(skeleton.keys, items))
        return skeleton.kind(*items) if hasattr(skeleton.kind, "_fields") else skeleton.kind(items)
    return skeleton


def _leaves(skeleton):
    """The non-tensor leaves of a skeleton, in order."""
    if isinstance(skeleton, _Node):
        for item in skeleton.items:
            yield from _leaves(item)
    elif skeleton is not _TENSOR:
        yield skeleton


def _substitute(skeleton, objects: dict):
    """The skeleton with each leaf found in ``objects`` (by id) replaced by its value there."""
    if isinstance(skeleton, _Node):
        return skeleton._replace(items=tuple(_substitute(item, objects) for item in skeleton.items))
    return objects.get(id(skeleton), skeleton)


def _describe(x) -> str:
    """The skeleton ``x`` as text that is the same in every process: functions and types by qualified name,
    tensors held by other objects by their values' hash."""
    if x is _TENSOR:
        return "tensor"
    if isinstance(x, _Node):
        keys = "" if x.keys is None else f"{_describe(x.keys)}: "
        return f"{_describe(x.kind)}({keys}{_describe(x.items)})"
    if isinstance(x, torch.Tensor):  # a constant inside an object: its values shape the code
        data = x.detach().cpu().contiguous()
        return f"tensor({tuple(x.shape)}, {x.dtype}, sha256 {hashlib.sha256(data.view(torch.uint8).numpy()).hexdigest()})"
    if isinstance(x, functools.partial):
        return f"partial({_describe(x.func)}, {_describe(x.args)}, {_describe(x.keywords)})"
    if isinstance(x, type) or (callable(x) and hasattr(x, "__qualname__") and not dataclasses.is_dataclass(x)):
        return f"{x.__module__}.{x.__qualname__}"
    if dataclasses.is_dataclass(x):
        fields = ", ".join(f"{f.name}={_describe(getattr(x, f.name))}" for f in dataclasses.fields(x) if f.compare)
        return f"{type(x).__qualname__}({fields})"
    if isinstance(x, dict):
        return "{" + ", ".join(f"{_describe(k)}: {_describe(v)}" for k, v in x.items()) + "}"
    if isinstance(x, (tuple, list)):
        return f"{type(x).__qualname__}(" + ", ".join(_describe(item) for item in x) + ")"
    return repr(x)


@functools.cache
def _environment() -> str:
    """What the compiled code depends on beyond the call: torch, the CPU and this package's source."""
    source = hashlib.sha256()
    root = Path(__file__).parent
    for path in sorted(root.rglob("*.py")):
        source.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes())
    isa = torch._inductor.cpu_vec_isa.pick_vec_isa()
    return f"torch {torch.__version__}; {platform.machine()} {isa}; source {source.hexdigest()}"


#: Argument sets an :class:`Exported` remembers: a few envs' configs, or a
#: randomised env's last resets.
ENTRIES = 16


class _Entry(NamedTuple):
    skeleton: object  # the arguments' skeleton (see _split)
    text: str  # its _describe
    guards: TensorGuards  # the tensors' layout
    run: Callable  # list of tensors -> list of tensors
    outputs: object  # the outputs' skeleton


class Exported:
    """``fn`` compiled ahead of time, once per structure and tensor layout of its arguments.

    Calls must not need gradients (tensors that require grad are refused)
    and ``fn`` must be pure: its non-tensor arguments are constants of the
    compiled code, which serves only calls whose non-tensor arguments are
    equal and whose tensors have the same shapes, strides, dtypes and
    devices; any other call compiles (or loads) its own.
    """

    def __init__(self, fn: Callable, options: dict | None = None):
        self.fn = fn
        self.options = dict(options or {})  # Inductor's, for the compile
        self._entries: list[_Entry] = []

    def __call__(self, *args):
        tensors: list = []
        skeleton = _split(args, tensors)
        entry = self._entry(skeleton, tensors)
        return _fill(entry.outputs, iter(entry.run(tensors)))

    def _entry(self, skeleton, tensors) -> _Entry:
        """The entry that serves these arguments: remembered, an alias of one, or built."""
        for entry in self._entries:
            if entry.skeleton == skeleton and entry.guards.check(*tensors):
                return entry
        # Equal arguments in other objects (another env's config, a reset's
        # new parameters): the entry serves them too, with these objects in
        # its outputs where it had its own, so that the next call (its state)
        # takes the test above.
        text = _describe(skeleton)
        for entry in self._entries:
            if entry.text == text and entry.guards.check(*tensors):
                objects = {id(old): new for old, new in zip(_leaves(entry.skeleton), _leaves(skeleton))}
                return self._remember(entry._replace(skeleton=skeleton, outputs=_substitute(entry.outputs, objects)))
        if torch.is_grad_enabled() and any(t.requires_grad for t in tensors):
            raise ValueError("a compiled step does not differentiate; use backend='eager' for gradients")
        return self._remember(self._build(skeleton, text, tensors))

    def _remember(self, entry: _Entry) -> _Entry:
        # Newest first; the oldest beyond ENTRIES are dropped (and reloaded from disk if needed).
        self._entries = [entry] + self._entries[:ENTRIES - 1]
        return entry

    def _build(self, skeleton, text: str, tensors) -> _Entry:
        fn = self.fn

        def flat(*args):
            outputs: list = []
            return _split(fn(*_fill(skeleton, iter(args))), outputs), tuple(outputs)

        class Module(torch.nn.Module):
            def forward(self, *args):
                return flat(*args)[1]

        with torch.no_grad():
            outputs = flat(*tensors)[0]
        layouts = [(tuple(t.shape), t.stride(), t.dtype, t.device.type) for t in tensors]
        key = hashlib.sha256("\n".join([_environment(), _describe(fn), text, repr(layouts),
                                        _describe(self.options)]).encode())
        path = cache_dir() / "aoti" / f"{key.hexdigest()[:32]}.pt2"
        if not path.exists():
            with warnings.catch_warnings():
                # torch 2.13 warns of its own use of LeafSpec while packaging: nothing a caller can act on.
                warnings.filterwarnings("ignore", message=r".*LeafSpec.*", category=FutureWarning)
                with torch.no_grad():
                    program = torch.export.export(Module(), tuple(tensors), strict=False)
                with written_beside(path) as tmp:
                    # Planned memory: a few buffers instead of one allocation per
                    # intermediate (~150 for one env's step), 1.7x faster a call.
                    torch._inductor.aoti_compile_and_package(program, package_path=tmp,
                                                             inductor_configs={"memory_planning": True, **self.options})
        # Every size and stride given, so none is dynamic (None would be).
        guards = TensorGuards(*tensors, dynamic_dims_sizes=[list(t.shape) for t in tensors],
                              dynamic_dims_strides=[list(t.stride()) for t in tensors])
        return _Entry(skeleton, text, guards, torch._inductor.aoti_load_package(str(path)).loader.run, outputs)
