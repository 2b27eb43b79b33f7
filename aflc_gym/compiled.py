"""``backend="compile"``: a trial as compiled scans of :func:`~aflc_gym.models.newton_step`.

Imported only when that backend is selected: it loads torch's compiler.
"""

from __future__ import annotations

import logging

import torch
from torch._higher_order_ops.scan import scan

from .codegen import KERNEL_CODEGEN
from .exported import Exported, _describe
from .models import MuscleState, _subset, muscle_step, newton_step
from .simulation import _drive, _needs_grad, _outputs, _tensors

_log = logging.getLogger(__name__)

#: Inductor options of every compiled kernel. Their gathers read curve-table
#: rows that :meth:`~aflc_gym.curves.Curve.value_and_slope` clamps into the
#: table, and the task's samples at a step index it clamps to the episode,
#: so the bounds assert Inductor adds to each gather only costs. Those
#: gathers are hardware gathers, on AVX2 a lookup's four one row block, and a
#: scan's loop body allocates only the buffers its kernels use
#: (:mod:`aflc_gym.codegen`). Inductor keeps no compile of a graph with a
#: scan in its disk cache unless the scan is marked cacheable, so without
#: the mark every process compiled a batch's trial or control step again;
#: the key holds the scan's body, so a changed body misses (tested).
KERNEL_OPTIONS = {
    "assert_indirect_indexing": False,
    "post_grad_custom_post_pass": KERNEL_CODEGEN,
    "unsafe_marked_cacheable_functions": {"torch.ops.higher_order.scan": torch.__version__},
}


def compiled(fn, batch, one=None):
    """``fn`` compiled on first call per device type, once for one muscle
    and once for any batch (N of 2 or more; ``batch(*args)`` is a tensor
    of the call, for its device, and N); ``one``, if given, serves one
    muscle instead of ``fn``.

    Through torch.compile, every dimension of 2 or more of the tensor
    arguments is dynamic unless the code fixes it, so one compile serves
    every batch size from 2 and every trial length (numbers such as ``dt``
    are constants). On CPU the wrapper around the kernels is C++
    (``cpp_wrapper``): a loop over time
    (:func:`torch._higher_order_ops.scan`) then costs no Python per step,
    which is what limits one muscle. ``one`` on CPU is compiled ahead of time
    (:class:`~aflc_gym.exported.Exported`): a torch.compile call's guards and
    wrappers cost ~100 µs, more than one environment's control step.
    """
    cache = {}

    def compile(device, batched):
        if one is not None and device == "cpu" and not batched:
            return Exported(one, KERNEL_OPTIONS)
        # Each model, dtype and batch structure is one specialisation of
        # the same function; the default limit of 8 is too few for a sweep.
        torch._dynamo.config.recompile_limit = max(torch._dynamo.config.recompile_limit, 256)
        options = {**KERNEL_OPTIONS, "cpp_wrapper": device == "cpu"}
        if batched:
            # Inductor runs a loop in parallel if its size hint, the batch
            # size of the first call, is large enough; the compile serves
            # every batch after it: a small first batch would leave every
            # later large one serial, so loops over a batch are always parallel.
            options["cpp.min_chunk_size"] = 1
        target = fn if batched or one is None else one
        compiled = torch.compile(target, fullgraph=True, options=options)
        # The first call compiles for minutes and prints nothing of its own.
        _log.warning(
            "aflc-gym: compiling %s for %s on %s with torch.compile at its first call per model and dtype "
            "(~1 min on 2 cores; seconds from torch's disk cache in later processes)",
            _describe(getattr(target, "func", target)),
            "batches" if batched else "one muscle",
            device,
        )

        def call(*args):
            for t in _tensors(args):
                for dim, size in enumerate(t.shape):
                    if size >= 2:
                        torch._dynamo.maybe_mark_dynamic(t, dim)
            # scan takes no symbolic float, which torch would make of a number
            # (dt, a drive constant) that differs from the first compile's. Set
            # and restored by hand: config.patch costs ~40 µs a call.
            config = torch._dynamo.config
            specialize = config.specialize_float
            config.specialize_float = True
            try:
                return compiled(*args)
            finally:
                config.specialize_float = specialize

        return call

    def call(*args):
        t, n = batch(*args)
        key = t.device.type, n > 1
        if key not in cache:
            cache[key] = compile(*key)
        return cache[key](*args)

    return call


def _watched_step(carry, t, inputs, dt, m, model, coeffs, steps):
    """:func:`newton_step` from ``carry`` (fiber length, length step, first
    unconverged step, and the fiber length and length step before it) on
    step ``t``'s ``inputs`` (see :func:`_drive`): the next carry and the
    step's force, fiber length and velocity, pennation angle and tendon
    length. The first unconverged step is ``steps`` until one is."""
    length, length_step, first, *saved = carry
    mt_length, mt_velocity, activation = _drive(inputs)
    new, out = newton_step(MuscleState(length, length_step), mt_length, mt_velocity, activation, dt, m, model, coeffs)
    hit = (out.unconverged > 0) & (first == steps)
    saved = (torch.where(hit, now, before) for now, before in zip((length, length_step), saved))
    # The step's fiber length is its state's too: a scan's outputs may not alias each other.
    out = out._replace(fiber_length=out.fiber_length.clone())
    return (*new, torch.where(hit, t, first), *saved), _outputs(out, mt_length, m)


def _initial_carry(state: MuscleState, steps: int):
    # scan refuses a carry that aliases another
    return (*state, torch.full_like(state.fiber_length, steps, dtype=torch.int32), *(x.clone() for x in state))


def _scanned_trial(state: MuscleState, inputs, dt, m, model, coeffs):
    """:func:`_watched_step` over the rows of (T, N) ``inputs``, as one scan:
    the force, fiber length and velocity, pennation angle and tendon length,
    each (T, N), then the last carry."""
    steps = inputs[0].shape[0]
    index = torch.arange(steps, dtype=torch.int32, device=inputs[0].device)
    carry, ys = scan(
        lambda c, x: _watched_step(c, x[0], x[1:], dt, m, model, coeffs, steps),
        _initial_carry(state, steps),
        (index, *inputs),
    )
    return (*ys, *carry)


def _parts(result):
    """The outputs of :func:`_scanned_trial`: the five (T, N) outputs, the
    last state, each entry's first unconverged step and the state before it."""
    return result[:5], MuscleState(*result[5:7]), result[7], MuscleState(*result[8:])


def _window(state, inputs, dt, m, model, coeffs):
    """:func:`_scanned_trial` for one muscle as a Python loop over the rows,
    which a compile unrolls, on packed tensors: from the state as one (2, 1)
    (fiber length and length step) to the five outputs as one (5, T, 1), the
    last state (2, 1), the first unconverged step, and the state before it
    (2, 1): each output costs a copy per call (~5 µs; AOTInductor's come
    back in buffers that the next call overwrites)."""
    steps = inputs[0].shape[0]
    carry, rows = _initial_carry(MuscleState(*state), steps), []
    for t, step_inputs in enumerate(zip(*inputs)):
        carry, ys = _watched_step(carry, t, step_inputs, dt, m, model, coeffs, steps)
        rows.append(torch.stack(ys))
    length, length_step, first, *saved = carry
    return torch.stack(rows, 1), torch.stack((length, length_step)), first, torch.stack(saved)


# One muscle's window is unrolled into one kernel (compiled ahead of time
# on CPU): an iteration of a scan costs ~15 µs beyond its kernel, more than
# a step's arithmetic at N = 1.
_compiled_trial = compiled(_scanned_trial, lambda state, inputs, *rest: (inputs[0], inputs[0].shape[1]), one=_window)


def _held(x, length: int):
    """(T', N) ``x`` as ``length`` rows, its last row repeated."""
    return x if x.shape[0] == length else torch.cat([x, x[-1:].expand(length - x.shape[0], *x.shape[1:])])


def _pick(t, rows):
    """Entries ``rows`` (an index tensor or slice) of a per-muscle tensor (N,); a scalar or a (1,) tensor is shared."""
    return t[rows] if isinstance(t, torch.Tensor) and t.dim() and t.shape[0] > 1 else t


#: Steps of one muscle's compiled window, which is unrolled: more steps a
#: call spread the call's fixed cost further, and compile for longer (the
#: compile grows with the unrolled steps).
ONE_WINDOW = 16

#: Bytes of one output of a window of a batch's trial written into given
#: outputs (``into``): windows this small reuse the memory the one before
#: freed (glibc maps new memory for blocks above a threshold that rises to
#: 32 MiB at most), so the copy into ``into`` is paid and new pages' faults
#: are not.
WINDOW_BYTES = 4 << 20


def fused_trial(state: MuscleState, inputs, dt, m, model, coeffs, into=None):
    """The trial as compiled steps of :func:`newton_step`, as :func:`_eager_trial`:
    for a batch one scan over the trial, whose outputs are the trial's, or,
    writing into ``into``, scans over windows of ``WINDOW_BYTES`` per
    output, each copied there; for one muscle unrolled windows of
    ``ONE_WINDOW`` steps.

    Where an entry ends a step unconverged, that step is solved again by
    :func:`muscle_step` (on a bracket), from the state before it, and the
    entry alone scans on from there: each muscle is independent of the rest
    of the batch. The entries solved again are solved together, each at its
    own step, until none is left.
    """
    if _needs_grad(state, inputs, m, coeffs):
        # It works, and matches eager to 1e-13 in float64, but its backward
        # took 12 min to compile for one model on 2 cores.
        raise ValueError(
            "backend='compile' does not differentiate; use backend='eager' for gradients (or run under torch.no_grad())"
        )
    lmt = inputs[0]
    steps, n = lmt.shape

    def muscles(rows):
        """The (muscle tensors, model, coefficients) of entries ``rows``."""
        sub_m, sub_c = _subset(m, coeffs, lambda t: _pick(t, rows))
        return sub_m, model, sub_c

    def put(rows, start, values):
        """Write ``values`` (L, r), steps ``start`` on of entries ``rows``, into ``out`` as far as the trial goes."""
        at = start + torch.arange(values[0].shape[0], device=lmt.device)[:, None]
        inside = at < steps
        at, rows = at[inside], rows.expand_as(inside)[inside]
        for full, part in zip(out, values):
            full[at, rows] = part[inside]

    if n == 1:
        # A window may start at any step (after a step solved again), so
        # the inputs are held, and the outputs written, a window past the
        # trial's end: every window is whole, its outputs one copy.
        held = tuple(_held(x, steps + ONE_WINDOW) for x in inputs)
        values = torch.empty(5, steps + ONE_WINDOW, 1, dtype=lmt.dtype, device=lmt.device)
        out = list(values[:, :steps])

        def run(state, rows, start):
            """The muscle from step ``start`` on: its first unconverged step (``steps`` if none) and the state before."""
            start, state = int(start), torch.stack(tuple(state))
            while True:
                end = start + ONE_WINDOW
                window, state, first, saved = _compiled_trial(
                    state, tuple(x[start:end] for x in held), dt, m, model, coeffs
                )
                values.narrow(1, start, ONE_WINDOW).copy_(window)
                first = int(first)
                if first < min(ONE_WINDOW, steps - start) or end >= steps:
                    return torch.tensor([min(start + first, steps)], device=lmt.device), MuscleState(*saved)
                start = end

        first, saved = run(state, None, 0)
    else:
        # Without ``into``, the first pass writes its outputs once, as the
        # trial's: copied out of windows they would fault in every page twice.
        window = steps if into is None else max(2, WINDOW_BYTES // (n * lmt.element_size()))
        out, first, saved = into, torch.full((n,), steps, dtype=torch.int32, device=lmt.device), state
        for start in range(0, steps, window):
            end = min(start + window, steps)
            # A window of one step is held to two: a size of 1 would compile apart.
            values, state, at, before = _parts(
                _compiled_trial(
                    state, tuple(_held(x[start:end], max(2, end - start)) for x in inputs), dt, m, model, coeffs
                )
            )
            if into is None:
                out = [y[:steps] for y in values]
            else:
                for full, part in zip(into, values):
                    full[start:end] = part[: end - start]
            hit = (first == steps) & (at < end - start)
            first = torch.where(hit, at + start, first)
            saved = MuscleState(*(torch.where(hit, y, x) for x, y in zip(saved, before)))

        def run(state, rows, start):
            """Entries ``rows`` from steps ``start`` (per entry) on, in one
            scan to the trial's end (held there): their first unconverged
            steps (``steps`` if none) and the states before."""
            k = rows.shape[0]
            if k == 1:  # a batch of one would compile apart
                state, rows, start = MuscleState(*(x.repeat(2) for x in state)), rows.repeat(2), start.repeat(2)
            at = (start + torch.arange(max(2, steps - int(start.min())), device=lmt.device)[:, None]).clamp_max(
                steps - 1
            )
            sub_m = muscles(rows)
            values, _, first, saved = _parts(_compiled_trial(state, tuple(x[at, rows] for x in inputs), dt, *sub_m))
            put(rows, start, values)
            return (start + first).clamp_max(steps)[:k], MuscleState(*(x[:k] for x in saved))

    first = first.long()
    rows = (first < steps).nonzero()[:, 0]
    while rows.shape[0]:
        t = first[rows]
        sub_m, step_inputs = muscles(rows), [x[t, rows] for x in inputs]
        mt_length, mt_velocity, activation = _drive(step_inputs)
        new, o = muscle_step(MuscleState(*(x[rows] for x in saved)), mt_length, mt_velocity, activation, dt, *sub_m)
        put(rows, t, [y[None] for y in _outputs(o, step_inputs[0], sub_m[0])])
        going = t + 1 < steps
        rows, t, new = rows[going], t[going], MuscleState(*(x[going] for x in new))
        if not rows.shape[0]:
            break
        now, before = run(new, rows, t + 1)
        first[rows] = now.long()
        for x, y in zip(saved, before):
            x[rows] = y
        rows = rows[now < steps]
    # One muscle's outputs are views of one buffer: saving one would save all
    # five (with ``into`` they are copied there).
    return out if n > 1 or into else [y.clone() for y in out]
