"""``simulate``: integrate a batch of muscles over a prescribed trial."""
from __future__ import annotations

import math
import numbers
from typing import NamedTuple

import numpy as np
import torch
from torch._higher_order_ops.scan import scan

from .exported import Exported
from .codegen import KERNEL_CODEGEN
from .models import (MuscleState, _subset, activation_step, at_rest, get_model, muscle_step, muscle_tensors, newton_step,
                     pennation_and_tendon_length, static_equilibrium)
from .params import MuscleParams

__all__ = ["simulate", "Trajectory", "equilibrium", "Equilibrium", "BACKENDS", "coupling_coefficients", "check_dtype", "as_seconds"]


class Trajectory(NamedTuple):
    """A simulated trial; every field has the shape of the inputs' (T,) or (T, N)."""

    time: torch.Tensor  # s
    force: torch.Tensor  # tendon force, N
    fiber_length: torch.Tensor  # m
    fiber_velocity: torch.Tensor  # m/s, positive lengthening
    activation: torch.Tensor  # 1
    pennation_angle: torch.Tensor  # rad
    tendon_length: torch.Tensor  # m


class Equilibrium(NamedTuple):
    """A musculotendon at rest; every field has the broadcast shape of the inputs."""

    force: torch.Tensor  # tendon force, N
    fiber_length: torch.Tensor  # m
    pennation_angle: torch.Tensor  # rad
    tendon_length: torch.Tensor  # m


def _tensors(x):
    """The tensors in nested tuples, lists and dicts (cheaper than torch's pytree, per call)."""
    if isinstance(x, torch.Tensor):
        yield x
    elif isinstance(x, (tuple, list, dict)):
        for item in x.values() if isinstance(x, dict) else x:
            yield from _tensors(item)


#: Inductor options of every compiled kernel. Their gathers read curve-table
#: rows that :meth:`~aflc_gym.curves.Curve.value_and_slope` clamps into the
#: table, and the task's samples at a step index it clamps to the episode,
#: so the bounds assert Inductor adds to each gather only costs: without it
#: a 65 536-muscle step ran 1.15x, and the 16 384-env control step 1.2x,
#: as fast. Those gathers are hardware gathers (:mod:`aflc_gym.codegen`):
#: 1.1x-1.2x again for the core's window at 1000-65 536 muscles, 1.25x for
#: the 16 384-env control step; on AVX2 a lookup's four are one row block,
#: 1.4x again for 65 536 muscles, 1.3x for the 16 384-env control step.
#: The same switch has a scan's loop body allocate only the buffers its
#: kernels use: 1.1x for 65 536 muscles, 1.4x for 64, 1.08x-1.5x for the
#: control step from 16 384 envs down to 64. Inductor keeps no compile of a
#: graph with a scan in its disk cache unless the scan is marked cacheable,
#: so every process compiled a batch's trial or control step again (40-70 s):
#: with the mark, a later process loads it (~8 s for the control step). The
#: key holds the scan's body: a changed body misses (tested).
KERNEL_OPTIONS = {"assert_indirect_indexing": False, "post_grad_custom_post_pass": KERNEL_CODEGEN,
                  "unsafe_marked_cacheable_functions": {"torch.ops.higher_order.scan": torch.__version__}}


def _compiled(fn, batch, one=None):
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
            # every batch after it. 64 envs first made every later
            # 16 384-env step serial (1.7x slower), so loops over a batch
            # are always parallel.
            options["cpp.min_chunk_size"] = 1
        compiled = torch.compile(fn if batched or one is None else one, fullgraph=True, options=options)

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


def _drive(inputs):
    """MT length, MT velocity and activation of a trial's (or a step's)
    ``inputs``: (MT length, activation), and the MT velocity only for the
    rigid tendon, the one model that reads it (None otherwise)."""
    mt_length, activation, *velocity = inputs
    return mt_length, velocity[0] if velocity else None, activation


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
    carry, ys = scan(lambda c, x: _watched_step(c, x[0], x[1:], dt, m, model, coeffs, steps),
                     _initial_carry(state, steps), (index, *inputs))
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
_compiled_trial = _compiled(_scanned_trial, lambda state, inputs, *rest: (inputs[0], inputs[0].shape[1]), one=_window)


def _held(x, length: int):
    """(T', N) ``x`` as ``length`` rows, its last row repeated."""
    return x if x.shape[0] == length else torch.cat([x, x[-1:].expand(length - x.shape[0], *x.shape[1:])])


def _pick(t, rows):
    """Entries ``rows`` (an index tensor or slice) of a per-muscle tensor (N,); a scalar or a (1,) tensor is shared."""
    return t[rows] if isinstance(t, torch.Tensor) and t.dim() and t.shape[0] > 1 else t


def _outputs(out, mt_length, m):
    """A step's force, fiber length and velocity, pennation angle and tendon length."""
    return (*out[:3], *pennation_and_tendon_length(out.fiber_length, mt_length, m))


def _eager_trial(state: MuscleState, inputs, dt, m, model, coeffs, into=None):
    """The trial step by step with :func:`muscle_step`: force, fiber length
    and velocity, pennation angle and tendon length, each (T, N), the
    first three written into ``into`` (five such tensors) if given."""
    lmt = inputs[0]
    # Preallocated outputs: the step's temporaries are freed and reused every
    # step, instead of each step's results landing in fresh memory; autograd
    # follows the slice assignments.
    force, fiber_length, fiber_velocity = into[:3] if into else (torch.empty_like(lmt) for _ in range(3))
    for t in range(lmt.shape[0]):
        state, out = muscle_step(state, *_drive([x[t] for x in inputs]), dt, m, model, coeffs)
        force[t], fiber_length[t], fiber_velocity[t] = out[:3]
    return force, fiber_length, fiber_velocity, *pennation_and_tendon_length(fiber_length, lmt, m)


#: Steps of one muscle's compiled window, which is unrolled. In
#: ``long_trial_speed`` 16 ran 9.9e4 muscle-steps/s and 8 7.9e4 (before
#: the writes were one foreach copy), against 4.9e4-5.1e4 as a scan of 128;
#: they compiled in ~100 s and ~50 s.
ONE_WINDOW = 16

#: Bytes of one output of a window of a batch's trial written into given
#: outputs (``into``): windows this small reuse the memory the one before
#: freed (glibc maps new memory for blocks above a threshold that rises to
#: 32 MiB at most). In a scratch A/B at 65 536 muscles x 500 steps (16-step
#: windows) they ran 1.2x as fast as one scan into new outputs, and windows
#: copied into new outputs 0.94x: the copy is paid, the page faults are not.
WINDOW_BYTES = 4 << 20


def _fused_trial(state: MuscleState, inputs, dt, m, model, coeffs, into=None):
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
    if torch.is_grad_enabled() and any(t.requires_grad for t in _tensors((state, inputs, m, coeffs))):
        # It works, and matches eager to 1e-13 in float64, but its backward
        # took 12 min to compile for one model on 2 cores.
        raise ValueError("backend='compile' does not differentiate; use backend='eager' for gradients "
                         "(or run under torch.no_grad())")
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
                window, state, first, saved = _compiled_trial(state, tuple(x[start:end] for x in held), dt, m, model, coeffs)
                values.narrow(1, start, ONE_WINDOW).copy_(window)
                first = int(first)
                if first < min(ONE_WINDOW, steps - start) or end >= steps:
                    return torch.tensor([min(start + first, steps)], device=lmt.device), MuscleState(*saved)
                start = end

        first, saved = run(state, None, 0)
    else:
        # Without ``into``, the first pass writes its outputs once, as the
        # trial's: copied out of windows they cost a page fault per 4 KiB
        # twice (at 65 536 muscles x 500 steps, 1.2x-1.5x as fast without).
        window = steps if into is None else max(2, WINDOW_BYTES // (n * lmt.element_size()))
        out, first, saved = into, torch.full((n,), steps, dtype=torch.int32, device=lmt.device), state
        for start in range(0, steps, window):
            end = min(start + window, steps)
            # A window of one step is held to two: a size of 1 would compile apart.
            values, state, at, before = _parts(_compiled_trial(
                state, tuple(_held(x[start:end], max(2, end - start)) for x in inputs), dt, m, model, coeffs))
            if into is None:
                out = [y[:steps] for y in values]
            else:
                for full, part in zip(into, values):
                    full[start:end] = part[:end - start]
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
            at = (start + torch.arange(max(2, steps - int(start.min())), device=lmt.device)[:, None]).clamp_max(steps - 1)
            sub_m = muscles(rows)
            values, _, first, saved = _parts(_compiled_trial(state, tuple(x[at, rows] for x in inputs), dt, *sub_m))
            put(rows, start, values)
            return (start + first).clamp_max(steps)[:k], MuscleState(*(x[:k] for x in saved))

    first = first.long()
    rows = (first < steps).nonzero()[:, 0]
    while rows.shape[0]:
        t = first[rows]
        sub_m, step_inputs = muscles(rows), [x[t, rows] for x in inputs]
        new, o = muscle_step(MuscleState(*(x[rows] for x in saved)), *_drive(step_inputs), dt, *sub_m)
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


#: Trial backends: each runs a trial from its initial state on its inputs
#: (the MT length and activation, and the MT velocity for the rigid tendon,
#: each (T, N); see :func:`_drive`) and returns its force, fiber length and
#: velocity, pennation angle and tendon length, each (T, N), writing into its
#: last argument (five such tensors), if given, those it can. "compile" runs
#: it as one compiled scan over the trial, for one muscle as unrolled
#: windows (the first call per model, dtype and batch structure compiles,
#: ~20-60 s on 2 cores; later processes load it from disk: torch's cache,
#: and for one muscle on CPU aflc-gym's).
BACKENDS = {"eager": _eager_trial, "compile": _fused_trial}


def _to_tensor(name, x, like: torch.Tensor | None) -> tuple[torch.Tensor, float, float]:
    """A finite float32/float64 tensor from an array or tensor, in ``like``'s
    dtype and device, with its least and greatest entries (inf and -inf if
    it is empty)."""
    if isinstance(x, torch.Tensor):
        t = x
    else:
        try:
            arr = np.asarray(x)
        except Exception as e:  # noqa: BLE001 - report what the user passed
            raise TypeError(f"{name} must be an array or tensor, got {type(x).__name__}") from e
        if arr.dtype == object or not np.issubdtype(arr.dtype, np.number):
            raise TypeError(f"{name} must be numeric, got dtype {arr.dtype}")
        t = torch.as_tensor(arr)
    if not t.is_floating_point():
        t = t.to(torch.float64 if like is None else like.dtype)
    check_dtype(name, t.dtype)
    if like is not None:
        t = t.to(dtype=like.dtype, device=like.device)
    if t.numel() == 0:
        return t, math.inf, -math.inf
    # One pass over the data (aminmax propagates NaN): the finite check and
    # the range checks as separate tests took ~0.4 s of a 65 536-muscle,
    # 500-step call.
    lo, hi = torch.stack(torch.aminmax(t.detach())).tolist()
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError(f"{name} contains NaN or inf")
    return t, lo, hi


def _as_tensor(name, x, like: torch.Tensor | None) -> tuple[torch.Tensor, float, float]:
    """:func:`_to_tensor` of a trial: shape (T,) or (T, N), T >= 1."""
    t, lo, hi = _to_tensor(name, x, like)
    if t.dim() not in (1, 2):
        raise ValueError(f"{name} must have shape (T,) or (T, N), got {tuple(t.shape)}")
    if t.shape[0] == 0:
        raise ValueError(f"{name} has no samples: a trial needs T >= 1 (shape {tuple(t.shape)})")
    return t, lo, hi


def _mt_velocity(lmt: torch.Tensor, dt: float) -> torch.Tensor:
    """MT velocity (m/s) of (T, N) MT lengths sampled every ``dt`` s: zero
    at the first sample (the trial starts at rest), central differences
    inside, one-sided at the last, as ``torch.gradient`` (which took ~2x as
    long)."""
    rest = torch.zeros_like(lmt[:1])
    if lmt.shape[0] == 1:
        return rest
    return torch.cat([rest, (lmt[2:] - lmt[:-2]).mul_(0.5 / dt), (lmt[-1:] - lmt[-2:-1]) / dt])


def check_dtype(name: str, dtype: torch.dtype) -> None:
    """Refuse dtypes too coarse for the core: float16 resolves a 6 cm MT length
    only to ~30 µm (about 0.03 f_o of tendon force at 30 f_o per unit strain) and bfloat16 to ~0.2 mm,
    and their curve-table indices overflow."""
    if dtype not in (torch.float32, torch.float64):
        raise TypeError(f"{name} has dtype {dtype}; the muscle models run in float32 or float64 "
                        f"(convert with .float() or .double())")


def as_seconds(name: str, x) -> float:
    """A positive time step in seconds from a Python, NumPy or 0-dim tensor number."""
    if isinstance(x, torch.Tensor) and x.dim() == 0:
        x = x.item()
    if isinstance(x, (bool, np.bool_)) or not isinstance(x, (numbers.Real, np.floating, np.integer)):
        raise ValueError(f"{name} must be a positive number of seconds, got {x!r}")
    x = float(x)
    if not math.isfinite(x) or x <= 0:
        raise ValueError(f"{name} must be a positive number of seconds, got {x!r}")
    return x


def coupling_coefficients(model_name: str, batch: int | None, dtype, device, **coefficients) -> dict:
    """Validated coupling coefficients for ``model_name``, defaults filled in."""
    spec = get_model(model_name).coupling.coefficients
    unknown = set(coefficients) - set(spec)
    if unknown:
        valid = ", ".join(spec) if spec else "none"
        raise TypeError(f"model {model_name!r} takes no coefficient {', '.join(sorted(unknown))}; its coefficients: {valid}")
    out = {}
    for name, (default, (lo, hi), meaning) in spec.items():
        value = coefficients.get(name, default)
        if isinstance(value, (str, bytes, bool)) or not isinstance(value, (numbers.Real, np.ndarray, np.generic, torch.Tensor, list, tuple)):
            raise TypeError(f"{name} must be a number or a tensor of shape (N,), got {value!r}")
        try:
            t = torch.as_tensor(value, dtype=dtype, device=device)
        except (TypeError, ValueError) as e:
            raise TypeError(f"{name} must be a number or a tensor of shape (N,), got {value!r}") from e
        if t.dim() > 1 or (t.dim() == 1 and batch is not None and t.shape[0] not in (1, batch)):
            raise ValueError(f"{name} must be a float or a tensor of shape (N,), got shape {tuple(t.shape)}")
        v = t.detach()
        if not bool((torch.isfinite(v) & (v >= lo) & (v <= hi)).all()):
            raise ValueError(f"{name} ({meaning}) must be in [{lo}, {hi}], got {value}")
        out[name] = t
    return out


def simulate(
    model: str,
    lmt,
    activation=None,
    excitation=None,
    *,
    dt: float,
    params: MuscleParams | None = None,
    backend: str = "eager",
    out: Trajectory | None = None,
    **coupling,
) -> Trajectory:
    """Simulate a batch of musculotendon units driven by a prescribed MT length.

    Args:
        model: a key of :data:`aflc_gym.MODELS`.
        lmt: musculotendon length, m, shape (T,) or (T, N), sampled every ``dt``.
        activation: activation in [0, 1], (T,) or (T, N); or
        excitation: excitation in [0, 1], (T,) or (T, N), turned into activation
            by OpenSim 4.6's Millard activation dynamics, starting at steady
            state (a(0) = u(0)). Give exactly one of the two. Both are clamped
            below at ``params.minimum_activation``, as in OpenSim.
        dt: sample interval, s.
        params: the muscles (default :meth:`MuscleParams.cat_soleus`); fields of
            shape (N,) make a batch of different muscles.
        backend: a key of :data:`BACKENDS`: "eager", or "compile" (compiled
            scans over time; compiles on first use, and refuses inputs that
            require grad).
        out: a :class:`Trajectory` to write the result into and return, such
            as an earlier call's on inputs of the same shape, dtype and
            device: each field contiguous, in memory of its own (not the
            inputs'). The call then takes no new memory for its outputs,
            which at 65 536 muscles x 500 steps with ``backend="compile"``
            ran ~1.2x as fast on a 2-core CPU (``aflc-gym speed`` prints it).
            Every field is overwritten.
        **coupling: the model's coupling coefficients, floats or (N,) tensors:
            ``gamma`` for aflc1; ``gamma`` and ``slack_shift_ratio`` for aflc2;
            defaults and ranges in ``MODELS[model].coupling.coefficients``.

    Returns a :class:`Trajectory` of tensors. Tensors follow the dtype and device
    of the tensor inputs (float64 on CPU for numpy input); with the eager
    backend, gradients flow from every output to ``lmt``, the activation, the
    parameters and the coefficients.
    The first sample is the static equilibrium at ``lmt[0]`` (the trial is
    assumed to start at rest). Each step is implicit: it reads ``lmt`` and the
    activation at its end. The rigid tendon takes the MT velocity from
    central differences of ``lmt``.
    """
    mdl = get_model(model)
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; valid backends are {', '.join(BACKENDS)}")
    dt = as_seconds("dt", dt)
    if (activation is None) == (excitation is None):
        raise ValueError("give exactly one of activation= or excitation=")
    params = MuscleParams.cat_soleus() if params is None else params
    if not isinstance(params, MuscleParams):
        raise TypeError(f"params must be a MuscleParams, got {type(params).__name__}")

    drive_name = "activation" if activation is not None else "excitation"
    drive = activation if activation is not None else excitation
    like = lmt if isinstance(lmt, torch.Tensor) else drive if isinstance(drive, torch.Tensor) else None
    lmt, lmt_min, _ = _as_tensor("lmt", lmt, like)
    drive, drive_min, drive_max = _as_tensor(drive_name, drive, lmt)
    if lmt_min <= 0:
        raise ValueError("lmt must be positive (musculotendon length in metres)")
    if drive_min < 0 or drive_max > 1:
        raise ValueError(f"{drive_name} must be in [0, 1]")
    if drive.shape[0] != lmt.shape[0]:
        raise ValueError(f"lmt has {lmt.shape[0]} samples but {drive_name} has {drive.shape[0]}")

    sizes = {t.shape[1] for t in (lmt, drive) if t.dim() == 2}
    pn = params.batch_size()
    if pn is not None:
        sizes.add(pn)
    sizes.discard(1)
    if len(sizes) > 1:
        raise ValueError(
            f"batch sizes do not match: lmt {tuple(lmt.shape)}, {drive_name} {tuple(drive.shape)}, params N={pn}"
        )
    batch = sizes.pop() if sizes else None
    coeffs = coupling_coefficients(model, batch, lmt.dtype, lmt.device, **coupling)
    batched = lmt.dim() == 2 or drive.dim() == 2 or pn is not None or any(c.dim() == 1 for c in coeffs.values())
    for c in coeffs.values():
        if c.dim() == 1 and c.shape[0] > 1:
            batch = c.shape[0] if batch is None else batch
    # A batch of one stays a batch: (T, 1) in, (T, 1) out.
    shape = (lmt.shape[0], batch or 1) if batched else (lmt.shape[0],)
    lmt, drive = lmt.reshape(lmt.shape[0], -1).expand(shape[0], batch or 1), drive.reshape(drive.shape[0], -1).expand(shape[0], batch or 1)

    steps = shape[0]
    if out is not None:
        # lmt and drive are views of the inputs here, in their storage.
        _check_out(out, shape, lmt, (lmt, drive))
    m = muscle_tensors(params, mdl, lmt.dtype, lmt.device)
    if drive_name == "excitation":
        acts = [torch.maximum(drive[0].clamp(max=1.0), m.minimum_activation) * torch.ones_like(lmt[0])]
        for t in range(1, steps):
            # OpenSim interpolates the excitation linearly between samples.
            acts.append(activation_step(acts[-1], 0.5 * (drive[t - 1] + drive[t]), dt, m))
        act = torch.stack(acts)
        if out is not None:
            act = out.activation.view(steps, -1).copy_(act)
    elif out is None:
        act = torch.maximum(drive, m.minimum_activation)
    else:
        # In place, not maximum(out=), which autograd refuses.
        act = out.activation.view(steps, -1).copy_(drive).clamp_(min=m.minimum_activation)

    # Differenced only where read: at 65 536 muscles x 500 steps the MT
    # velocity costs ~0.1-0.2 s of a ~2 s compiled call.
    inputs = (lmt, act, _mt_velocity(lmt, dt)) if mdl.tendon == "rigid" else (lmt, act)
    # From static equilibrium, a step at the same length has zero velocity and
    # zero residual, so sample 0 is the equilibrium itself.
    state = static_equilibrium(lmt[0], act[0], m, mdl, coeffs)
    time = torch.arange(steps, dtype=lmt.dtype, device=lmt.device) * dt
    if out is not None:
        into = [x.view(steps, -1) for x in (out.force, out.fiber_length, out.fiber_velocity, out.pennation_angle,
                                            out.tendon_length)]
        for full, part in zip(into, BACKENDS[backend](state, inputs, dt, m, mdl, coeffs, into)):
            if part is not full:
                full.copy_(part)
        out.time.copy_(time)
        return out
    force, fiber_length, fiber_velocity, pennation, tendon_length = (
        x.reshape(shape) for x in BACKENDS[backend](state, inputs, dt, m, mdl, coeffs))
    return Trajectory(time, force, fiber_length, fiber_velocity, act.reshape(shape), pennation, tendon_length)


def _check_out(out, shape: tuple, like: torch.Tensor, inputs) -> None:
    """Refuse an ``out=`` that :func:`simulate` cannot write its result of
    ``shape`` (and ``like``'s dtype and device) into."""
    if not isinstance(out, Trajectory):
        raise TypeError(f"out must be a Trajectory (such as an earlier simulate() result), got {type(out).__name__}")
    storages = {x.untyped_storage().data_ptr() for x in inputs}
    for name, x in zip(Trajectory._fields, out):
        want = shape[:1] if name == "time" else shape
        if not isinstance(x, torch.Tensor) or x.shape != want or x.dtype != like.dtype or x.device != like.device:
            got = f"{tuple(x.shape)} {x.dtype} on {x.device}" if isinstance(x, torch.Tensor) else type(x).__name__
            raise ValueError(f"out.{name} must be a {like.dtype} tensor of shape {want} on {like.device}, "
                             f"as this call returns; got {got}")
        if not x.is_contiguous():
            raise ValueError(f"out.{name} must be contiguous")
        storage = x.untyped_storage().data_ptr()
        if storage in storages:
            raise ValueError(f"out.{name} shares memory with another field of out or with an input")
        storages.add(storage)


def equilibrium(model: str, lmt, activation, *, params: MuscleParams | None = None, **coupling) -> Equilibrium:
    """Static equilibrium (fiber velocity zero) of ``model`` at MT length
    ``lmt`` (m) and ``activation`` (in [0, 1], clamped below at
    ``minimum_activation``), elementwise.

    ``lmt`` and ``activation`` may be numbers or arrays of any shapes that
    broadcast; (N,) parameter fields and coefficients broadcast along the last
    dimension. This is the isometric force-length relation of the model, the
    first sample of every :func:`simulate` trial, and differentiable like it.
    """
    mdl = get_model(model)
    params = MuscleParams.cat_soleus() if params is None else params
    if not isinstance(params, MuscleParams):
        raise TypeError(f"params must be a MuscleParams, got {type(params).__name__}")
    like = lmt if isinstance(lmt, torch.Tensor) else activation if isinstance(activation, torch.Tensor) else None
    L, lmt_min, _ = _to_tensor("lmt", lmt, like)
    A, act_min, act_max = _to_tensor("activation", activation, L)
    if lmt_min <= 0:
        raise ValueError("lmt must be positive (musculotendon length in metres)")
    if act_min < 0 or act_max > 1:
        raise ValueError("activation must be in [0, 1]")
    pn = params.batch_size()
    coeffs = coupling_coefficients(model, pn, L.dtype, L.device, **coupling)
    try:
        shape = torch.broadcast_shapes(L.shape, A.shape, (pn,) if pn else (), *(c.shape for c in coeffs.values()))
    except RuntimeError:
        raise ValueError(f"shapes do not broadcast: lmt {tuple(L.shape)}, activation {tuple(A.shape)}, params N={pn}, "
                         f"coefficients {[tuple(c.shape) for c in coeffs.values()]}") from None
    L, A = L.expand(shape), A.expand(shape)
    m = muscle_tensors(params, mdl, L.dtype, L.device)
    _, out = at_rest(L, torch.maximum(A, m.minimum_activation), m, mdl, coeffs)
    pennation, tendon_length = pennation_and_tendon_length(out.fiber_length, L, m)
    return Equilibrium(out.force, out.fiber_length, pennation, tendon_length)
