"""A function compiled ahead of time by AOTInductor, for calls too small for torch.compile's per-call cost.

A torch.compile call checks dynamo's guards in Python and runs AOT
autograd's wrappers around the kernel: ~100-130 µs a call on this 2-core CPU,
twice the kernel of one environment's control step. :class:`Exported` exports
the function once per structure and tensor layout of its arguments
(``torch.export``, then ``torch._inductor.aoti_compile_and_package``), with
its intermediate buffers on the C++ stack (so it is for small calls: one
muscle, one env). A call then costs code generated for the arguments'
structure, which takes their tensors out, one C++ check of the tensors'
layout (torch's own ``TensorGuards``), the kernel, and code that puts the
outputs together (an output that is an input is that input, not one the
kernel returns).

Packages are kept on disk, in ``$AFLC_GYM_CACHE`` (default
``~/.cache/aflc_gym``), keyed by everything that shapes the code: the
function and its non-tensor arguments (functions by qualified name), the
function's file where it is not this package's (a script's), the tensors'
shapes, strides, dtypes and devices, the torch version and the CPU's vector
ISA. Beside each package are the hashes of the source files that its export
ran (this package's and the caller's, not torch's or the standard library's;
this package's named relative to it, so that every checkout or installation
of the same source shares its packages). A later process loads the package
whose files are unchanged, and compiles another once one changed: an edit
elsewhere (the CLI, the docs) keeps it, and an edit reverted (a branch
switched back) loads the package of before. Processes that need it at once
take turns (one compiles, the others wait and load it). Of one key's
packages the ``VARIANTS`` last loaded are kept, and a package not loaded for
``KEEP_DAYS`` days is removed when another is compiled.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import json
import logging
import os
import platform
import site
import sys
import sysconfig
import time
import warnings
from pathlib import Path
from typing import Callable, NamedTuple

import filelock
import torch
import torch._inductor.codecache
import torch._inductor.cpu_vec_isa
from torch._C._dynamo.guards import TensorGuards
from torch._inductor.codegen import common as codegen
from torch._inductor.codegen.cpp_wrapper_cpu_array_ref import CppWrapperCpuArrayRef

from .cache import cache_dir, written_beside

__all__ = ["Exported", "cache_dir", "written_beside"]

_log = logging.getLogger(__name__)

#: Stands for a tensor in the skeleton of a call's arguments.
_TENSOR = object()


class _Node(NamedTuple):
    """A container in a skeleton: its type, its keys (a dict's) and its items' skeletons."""

    kind: type
    keys: tuple | None
    items: tuple


@contextlib.contextmanager
def _stack_buffers():
    """Compiles in the block use AOTInductor's C++ wrapper that puts
    buffers on the stack. Torch registers its CPU wrapper once a process, by
    the config of the first compile (often a batch's torch.compile, which
    then keeps it), so it is swapped in here and put back after."""
    codegen.init_backend_registration()
    before = codegen.device_codegens["cpu"]
    codegen.device_codegens["cpu"] = dataclasses.replace(before, cpp_wrapper_codegen=CppWrapperCpuArrayRef)
    try:
        yield
    finally:
        codegen.device_codegens["cpu"] = before


@contextlib.contextmanager
def _alone(key: str):
    """The block run by one process at a time for ``key``, of those sharing Inductor's cache.

    Inductor writes a compile's files into its cache by the code's hash,
    and rewrites a package's metadata outside its own lock: of two processes
    compiling the same code at once (two test workers, two Ray workers), one
    could package the file the other had just emptied to rewrite it. The
    later one waits, then loads the package made, where the two share
    aflc-gym's cache.
    """
    lock = filelock.FileLock(os.path.join(torch._inductor.codecache.get_lock_dir(), f"aflc_gym-{key}.lock"))
    try:
        lock.acquire(timeout=0)
    except filelock.Timeout:
        _log.warning("aflc-gym: waiting for another process compiling the same code (%s)", lock.lock_file)
        lock.acquire()
    try:
        yield
    finally:
        lock.release()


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


def _code(skeleton, tensor: Callable[[int], str] = "t[{}]".format) -> tuple[Callable, Callable]:
    """Two functions generated for ``skeleton``: ``take(x)``, the tensors of
    ``x`` (a list) if ``x`` has the skeleton's containers and non-tensor
    leaves (the same objects, or equal ones), else None; and ``make(t,
    a)``, the inverse of :func:`_split`: the skeleton with its i-th tensor
    the expression ``tensor(i)`` of ``t`` and ``a``. Walking the arguments
    and the outputs recursively cost ~35 µs each for one env's step, more
    than its kernel."""
    consts: dict = {}
    checks: list[str] = []
    taken: list[str] = []

    def const(value) -> str:
        name = f"c{len(consts)}"
        consts[name] = value
        return name

    def visit(node, var: str) -> str:
        """Checks of the value ``var`` appended; returns ``make``'s expression of ``node``."""
        if node is _TENSOR:
            taken.append(var)
            return tensor(len(taken) - 1)
        if not isinstance(node, _Node):
            leaf = const(node)
            checks.append(f"if {var} is not {leaf} and {var} != {leaf}: return None")
            return leaf
        kind = const(node.kind)
        checks.append(f"if type({var}) is not {kind} or len({var}) != {len(node.items)}: return None")
        if node.kind is dict:
            keys = const(node.keys)
            checks.append(f"if tuple({var}) != {keys}: return None")
            children = [f"{var}[{keys}[{i}]]" for i in range(len(node.items))]
        else:
            children = [f"{var}[{i}]" for i in range(len(node.items))]
        parts = []
        for i, (item, child) in enumerate(zip(node.items, children)):
            name = f"{var}_{i}"
            checks.append(f"{name} = {child}")
            parts.append(visit(item, name))
        if node.kind is dict:
            return "{" + "".join(f"{keys}[{i}]: {part}, " for i, part in enumerate(parts)) + "}"
        if hasattr(node.kind, "_fields"):
            return f"{kind}({', '.join(parts)})"
        return f"{kind}([{', '.join(parts)}])"

    made = visit(skeleton, "x")
    source = (
        "def take(x):\n" + "".join(f"    {line}\n" for line in checks) + f"    return [{', '.join(taken)}]\n"
        f"def make(t, a=None):\n    return {made}\n"
    )
    namespace = dict(consts)
    exec(source, namespace)  # noqa: S102 (code from our own skeleton, as namedtuple and dataclasses generate theirs)
    return namespace["take"], namespace["make"]


class _Outputs(NamedTuple):
    """Where a call's output tensors come from: the kernel's outputs, or the
    call's inputs. An output that is an input (a state's constants, passed
    on) is taken from the call, not returned by the kernel: each output of
    the kernel costs ~1 µs."""

    sources: tuple  # per output tensor: ("input", i) or ("kernel", k)
    copied: frozenset  # the kernel's outputs to clone

    def tensor(self, j: int) -> str:
        """``make(t, a)``'s expression of output tensor ``j``: ``t`` the kernel's outputs, ``a`` the call's inputs."""
        kind, i = self.sources[j]
        return f"a[{i}]" if kind == "input" else f"t[{i}].clone()" if i in self.copied else f"t[{i}]"


def _sources(outputs, tensors) -> tuple:
    """:attr:`_Outputs.sources` of a call's output tensors from its input ``tensors``."""
    given, sources, k = {id(t): i for i, t in enumerate(tensors)}, [], 0
    for out in outputs:
        if id(out) in given:
            sources.append(("input", given[id(out)]))
        else:
            sources.append(("kernel", k))
            k += 1
    return tuple(sources)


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
        return f"tensor({tuple(x.shape)}, {x.dtype}, sha256 {hashlib.sha256(data.view(torch.uint8).numpy().tobytes()).hexdigest()})"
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
    """What the compiled code depends on beyond the call and its source: torch and the CPU."""
    isa = torch._inductor.cpu_vec_isa.pick_vec_isa()
    return f"torch {torch.__version__}; {platform.machine()} {isa}"


#: Days a package is kept on disk after it was last loaded.
KEEP_DAYS = 30
#: Packages kept per key, each of other traced source: two checkouts, a branch and another.
VARIANTS = 4
_PACKAGE = str(Path(__file__).parent)
#: How a manifest names this package's files, wherever the package is.
_IN_PACKAGE = "aflc_gym:"
#: Installed libraries (torch among them, wherever it is) and the standard library: not the traced code.
_LIBRARIES = tuple(
    sorted(
        {
            *(sysconfig.get_paths()[k] for k in ("stdlib", "platstdlib", "purelib", "platlib")),
            *site.getsitepackages(),
            site.getusersitepackages(),
            str(Path(torch.__file__).parent),
        }
    )
)


def _in_package(filename: str) -> bool:
    return filename.startswith(_PACKAGE + os.sep)


def _origin(fn: Callable) -> str:
    """``fn``'s file where it is not this package's: a function of the same
    name in another script or checkout is other code, and so are the
    helpers beside it, which its manifest names by their own paths."""
    code = getattr(getattr(fn, "func", fn), "__code__", None)
    filename = code.co_filename if code else ""
    return "" if _in_package(filename) else filename


def _traced_source(filename: str) -> bool:
    return _in_package(filename) or (not filename.startswith(_LIBRARIES) and os.path.isfile(filename))


@contextlib.contextmanager
def _sources_run(files: set):
    """The source files (see :func:`_traced_source`) of the functions this
    thread calls in the block, added to ``files``."""
    seen: set = set()

    def hook(frame, event, arg):
        if event == "call":
            seen.add(frame.f_code.co_filename)

    before = sys.getprofile()
    sys.setprofile(hook)
    try:
        yield
    finally:
        sys.setprofile(before)
        files.update(f for f in seen if _traced_source(f))


def _digest(filename: str) -> str | None:
    return hashlib.sha256(Path(filename).read_bytes()).hexdigest() if os.path.isfile(filename) else None


def _manifest(files) -> dict:
    """A manifest's ``traced``: each file's name (this package's relative to it) and hash."""
    return {(_IN_PACKAGE + os.path.relpath(f, _PACKAGE) if _in_package(f) else f): _digest(f) for f in sorted(files)}


def _file(name: str) -> str:
    return os.path.join(_PACKAGE, name.removeprefix(_IN_PACKAGE)) if name.startswith(_IN_PACKAGE) else name


def _current(folder: Path) -> Path | None:
    """The package in ``folder`` (one key's) whose manifest's source files are as they are here."""
    for manifest in folder.glob("*.json"):
        try:
            traced = json.loads(manifest.read_text())["traced"]
        except (OSError, ValueError, KeyError):
            continue
        package = manifest.with_suffix(".pt2")
        if package.exists() and all(_digest(_file(name)) == digest for name, digest in traced.items()):
            return package
    return None


def _prune(root: Path) -> None:
    """Remove the packages (and manifests) under ``root`` not loaded for ``KEEP_DAYS`` days,
    and in each key's folder all but the ``VARIANTS`` last loaded."""
    old = time.time() - KEEP_DAYS * 86400
    for folder in (root, *(p for p in root.iterdir() if p.is_dir())):
        loaded = []
        for package in folder.glob("*.pt2"):
            with contextlib.suppress(OSError):
                loaded.append((package.stat().st_mtime, package))
        loaded.sort(reverse=True)
        # The root holds the packages of before key folders: pruned by age only.
        keep = len(loaded) if folder == root else VARIANTS
        ranked = 0
        for mtime, package in loaded:
            # A temporary file (written_beside's) is another process's package being
            # written: not one of the key's, and removed only by age (a crash's leftover).
            temporary = package.name.startswith(".")
            ranked += not temporary
            if mtime < old or (ranked > keep and not temporary):
                with contextlib.suppress(OSError):
                    package.with_suffix(".json").unlink(missing_ok=True)
                    package.unlink()
        if folder != root:
            with contextlib.suppress(OSError):
                folder.rmdir()  # only if empty


#: Argument sets an :class:`Exported` remembers: a few envs' configs, or a
#: randomised env's last resets.
ENTRIES = 16


class _Entry(NamedTuple):
    skeleton: object  # the arguments' skeleton (see _split)
    text: str  # its _describe
    guards: TensorGuards  # the tensors' layout
    run: Callable  # list of tensors -> the kernel's outputs
    outputs: object  # the outputs' skeleton
    sources: _Outputs  # where the outputs' tensors come from
    take: Callable  # arguments -> their tensors, or None if they do not have the skeleton (see _code)
    make: Callable  # (the kernel's outputs, the call's tensors) -> the outputs


def _entry(skeleton, text: str, guards: TensorGuards, run: Callable, outputs, sources: _Outputs, take=None) -> _Entry:
    return _Entry(
        skeleton, text, guards, run, outputs, sources, take or _code(skeleton)[0], _code(outputs, sources.tensor)[1]
    )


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
        for entry in self._entries:
            tensors = entry.take(args)
            if tensors is not None and entry.guards.check(*tensors):
                return entry.make(entry.run(tensors), tensors)
        tensors = []
        entry = self._entry(_split(args, tensors), tensors)
        return entry.make(entry.run(tensors), tensors)

    def _entry(self, skeleton, tensors) -> _Entry:
        """The entry that serves arguments no remembered entry takes: an alias of one, or built."""
        # Equal arguments in other objects (another env's config, a reset's
        # new parameters), where equality is identity (MuscleParams): the
        # entry serves them too, with these objects in its outputs where it
        # had its own, so that the next call (its state) is taken.
        text = _describe(skeleton)
        for entry in self._entries:
            if entry.text == text and entry.guards.check(*tensors):
                objects = {id(old): new for old, new in zip(_leaves(entry.skeleton), _leaves(skeleton))}
                return self._remember(
                    _entry(skeleton, text, entry.guards, entry.run, _substitute(entry.outputs, objects), entry.sources)
                )
        if torch.is_grad_enabled() and any(t.requires_grad for t in tensors):
            raise ValueError("a compiled step does not differentiate; use backend='eager' for gradients")
        return self._remember(self._build(skeleton, text, tensors))

    def _remember(self, entry: _Entry) -> _Entry:
        # Newest first; the oldest beyond ENTRIES are dropped (and reloaded from disk if needed).
        self._entries = [entry] + self._entries[: ENTRIES - 1]
        return entry

    def _build(self, skeleton, text: str, tensors) -> _Entry:
        fn, (take, make_args) = self.fn, _code(skeleton)
        with torch.no_grad():
            flat: list = []
            outputs = _split(fn(*make_args(tensors)), flat)
        sources = _sources(flat, tensors)
        kernel = [j for j, (kind, _) in enumerate(sources) if kind == "kernel"]

        class Module(torch.nn.Module):
            def forward(self, *args):
                flat: list = []
                _split(fn(*make_args(args)), flat)
                return tuple(flat[j] for j in kernel)

        layouts = [(tuple(t.shape), t.stride(), t.dtype, t.device.type) for t in tensors]
        # A custom Inductor pass among the options runs in the compile, not in
        # the export: its uuid() (Inductor's own cache key of it) keys the package.
        passes = [v.uuid() for v in self.options.values() if callable(getattr(v, "uuid", None))]
        key = hashlib.sha256(
            "\n".join(
                [_environment(), _origin(fn), _describe(fn), text, repr(layouts), _describe(self.options), *passes]
            ).encode()
        )
        folder = cache_dir() / "aoti" / key.hexdigest()[:32]
        path = _current(folder)
        if path is None:
            with _alone(key.hexdigest()):
                # One made by a process this one waited for, or a new one.
                path = _current(folder) or self._compile(Module(), tensors, folder)
        with contextlib.suppress(OSError):  # a cache this process may not write is still read
            os.utime(path)  # loaded now: kept KEEP_DAYS more
        # Every size and stride given, so none is dynamic (None would be).
        # (torch's stub types the sizes as SymInt | None; ints are what it takes)
        sizes: list = [list(t.shape) for t in tensors]
        strides: list = [list(t.stride()) for t in tensors]
        guards = TensorGuards(*tensors, dynamic_dims_sizes=sizes, dynamic_dims_strides=strides)
        run = torch._inductor.aoti_load_package(str(path)).loader.run
        # An output in a stack buffer comes back in a thread-local tensor
        # that the next call overwrites (a state or an observation that a
        # caller still holds): outputs in the same memory in two calls that
        # is no input's are cloned. (Allocating them in the C++ wrapper
        # instead cost as much as the clones. Packing them into one tensor
        # per dtype, cloned once, cost more: a view costs what a clone does.)
        inputs = {t.untyped_storage().data_ptr() for t in tensors}
        first, second = run(tensors), run(tensors)
        copied = frozenset(
            k
            for k, (a, b) in enumerate(zip(first, second))
            if a.untyped_storage().data_ptr() == b.untyped_storage().data_ptr()
            and a.untyped_storage().data_ptr() not in inputs
        )
        return _entry(skeleton, text, guards, run, outputs, _Outputs(sources, copied), take)

    def _compile(self, module: torch.nn.Module, tensors, folder: Path) -> Path:
        """``module`` exported for ``tensors``, compiled and packaged in ``folder``: the package's path."""
        # A compile takes minutes and prints nothing of its own: at a
        # level Python's default handler shows, so that a first step
        # that seems to hang says why (silenced through logging).
        name = _describe(getattr(self.fn, "func", self.fn))
        _log.warning(
            "aflc-gym: compiling %s ahead of time for this layout of its arguments, once "
            "(an env's step or a muscle's window: 1-14 min in this project's runs on 2-core CPUs); "
            "kept in %s for later processes",
            name,
            folder.parent,
        )
        start = time.perf_counter()
        with warnings.catch_warnings():
            # torch 2.13 warns of its own use of LeafSpec while packaging: nothing a caller can act on.
            warnings.filterwarnings("ignore", message=r".*LeafSpec.*", category=FutureWarning)
            traced: set = set()
            with torch.no_grad(), _sources_run(traced):
                program = torch.export.export(module, tuple(tensors), strict=False)
            manifest = json.dumps({"traced": _manifest(traced)}, indent=1)
            path = folder / f"{hashlib.sha256(manifest.encode()).hexdigest()[:16]}.pt2"
            with written_beside(path) as tmp:
                with _stack_buffers():
                    # Intermediate buffers on the C++ stack: allocating them
                    # (88 for one env's step, from pools with planned memory)
                    # was most of a call, whose kernel is a few µs.
                    torch._inductor.aoti_compile_and_package(
                        program,
                        package_path=tmp,
                        inductor_configs={"aot_inductor.allow_stack_allocation": True, **self.options},
                    )
                # Loaded before it is put in place: a package that does not
                # load is not kept for later processes.
                torch._inductor.aoti_load_package(tmp)
            # The package is in place before its manifest: a manifest found is a package's.
            with written_beside(path.with_suffix(".json")) as tmp:
                Path(tmp).write_text(manifest)
        _prune(folder.parent)
        _log.info("aflc-gym: compiled %s in %.0f s", name, time.perf_counter() - start)
        return path
