"""``simulate``: integrate a batch of muscles over a prescribed trial."""

from __future__ import annotations

import contextlib
import functools
import math
import numbers
import warnings
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
import torch

from .models import (
    MuscleState,
    _at_steps,
    _increasing_root,
    _rigid_step,
    active_force,
    activation_step,
    at_rest,
    get_model,
    muscle_step,
    muscle_tensors,
    pennation_and_tendon_length,
    static_equilibrium,
)
from .drives import DRIVES, Stimulator
from .solver import windowed, windowed_trial
from .params import MuscleParams

if TYPE_CHECKING:
    from .vexat import VexatParams

__all__ = [
    "simulate",
    "Trajectory",
    "equilibrium",
    "Equilibrium",
    "inverse_activation",
    "BACKENDS",
    "compile_supported",
    "coupling_coefficients",
    "check_dtype",
    "as_seconds",
]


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


def _needs_grad(*xs) -> bool:
    """Whether autograd is on and a tensor in ``xs`` (nested) requires grad:
    a trial then keeps its graph, else it runs without one."""
    return torch.is_grad_enabled() and any(t.requires_grad for t in _tensors(xs))


def _drive(inputs):
    """MT length, MT velocity and activation of a trial's (or a step's)
    ``inputs``: (MT length, activation), and the MT velocity only for the
    rigid tendon, the one model that reads it (None otherwise)."""
    mt_length, activation, *velocity = inputs
    return mt_length, velocity[0] if velocity else None, activation


def _outputs(out, mt_length, m):
    """A step's force, fiber length and velocity, pennation angle and tendon length."""
    return (*out[:3], *pennation_and_tendon_length(out.fiber_length, mt_length, m))


def solve_trial(state: MuscleState, inputs, dt, m, model, coeffs, differentiable: bool, per_step=None):
    """A trial's steps from ``state`` (``inputs``: MT length and activation,
    and the MT velocity for the rigid tendon, each (T, N)): the muscle state
    after its last step, and its force (N), fiber length (m) and velocity
    (m/s), each (T, N). The rigid tendon is solved at every step at once, an
    elastic tendon a window of steps at a time (:mod:`aflc_gym.solver`) or,
    for large batches, step by step (:func:`muscle_step`). ``per_step``
    holds coupling coefficients that change from step to step (the
    stimulation's recruitment of fresh fibers), each with the inputs'
    leading (T,) dimension, beside ``coeffs``'s constant ones. With
    ``differentiable``, gradients flow to the inputs, parameters and
    coefficients; the caller sets the grad mode."""
    lmt = inputs[0]
    per_step = per_step or {}
    if model.tendon == "rigid":
        mt_length, mt_velocity, activation = _drive(inputs)
        # Every step at once: (T, N, ...) coefficients broadcast as the inputs do.
        new, out = _rigid_step(state, mt_length, mt_velocity, activation, dt, m, model, {**coeffs, **per_step})
        length = new.fiber_length
        before = length[-2] if length.shape[0] > 1 else state.fiber_length
        return MuscleState(length[-1], length[-1] - before), *out[:3]
    if windowed(lmt.shape[1]):
        force, increments, lengths = windowed_trial(state, inputs, dt, m, model, coeffs, differentiable, per_step)
        lopt = m.optimal_fiber_length
        before = torch.cat([(state.fiber_length_step / lopt)[None], increments[:-1]])
        fiber_velocity = (3.0 * increments - before) * (m.max_fiber_velocity * (m.neg_half_inv_vmax / -dt))
        return MuscleState(lengths[-1] * lopt, increments[-1] * lopt), force, lengths * lopt, fiber_velocity
    rows: tuple[list, list, list] = ([], [], [])
    for t, step_inputs in enumerate(zip(*(x.unbind(0) for x in inputs))):
        mt_length, mt_velocity, activation = _drive(step_inputs)
        state, out = muscle_step(
            state, mt_length, mt_velocity, activation, dt, m, model, _at_steps(coeffs, per_step, t)
        )
        for row, y in zip(rows, out):
            row.append(y)
    return state, *(torch.stack(row) for row in rows)


def _eager_trial(state: MuscleState, inputs, dt, m, model, coeffs, into=None):
    """The trial's force, fiber length and velocity, pennation angle and
    tendon length, each (T, N), by :func:`solve_trial`, the first three
    written into ``into`` (five such tensors) if given. Without autograd
    unless a tensor of the call requires grad."""
    lmt = inputs[0]
    differentiable = _needs_grad(state, inputs, m, coeffs)
    with contextlib.nullcontext() if differentiable else torch.no_grad():
        _, force, fiber_length, fiber_velocity = solve_trial(state, inputs, dt, m, model, coeffs, differentiable)
        if into:
            for full, part in zip(into, (force, fiber_length, fiber_velocity)):
                full.copy_(part)
            force, fiber_length, fiber_velocity = into[:3]
        return force, fiber_length, fiber_velocity, *pennation_and_tendon_length(fiber_length, lmt, m)


#: The torch releases (major.minor) that ``backend="compile"`` was tested
#: with. It builds on Inductor internals (:mod:`aflc_gym.compiled`,
#: :mod:`aflc_gym.exported`, :mod:`aflc_gym.codegen`) that change between
#: releases, so on any other it is not imported.
COMPILE_TESTED_TORCH = ("2.13",)


@functools.cache
def compile_supported() -> bool:
    """Whether ``backend="compile"`` compiles on this torch. On a release it
    was not tested with, it warns once (one line) and the eager backend,
    which uses public torch alone, runs in its place."""
    release = ".".join(torch.__version__.split("+")[0].split(".")[:2])
    if release in COMPILE_TESTED_TORCH:
        return True
    warnings.warn(
        f"aflc-gym: backend='compile' was tested with torch {', '.join(COMPILE_TESTED_TORCH)}, "
        f"not {torch.__version__}; running backend='eager' instead",
        RuntimeWarning,
        stacklevel=2,
    )
    return False


def _compiled_trial(*args):
    """The trial as compiled scans (:func:`aflc_gym.compiled.fused_trial`), loaded on first use."""
    if not compile_supported():
        return _eager_trial(*args)
    from .compiled import fused_trial

    return fused_trial(*args)


#: Trial backends: each runs a trial from its initial state on its inputs
#: (the MT length and activation, and the MT velocity for the rigid tendon,
#: each (T, N); see :func:`_drive`) and returns its force, fiber length and
#: velocity, pennation angle and tendon length, each (T, N), writing into its
#: last argument (five such tensors), if given, those it can. "compile" runs
#: it as one compiled scan over the trial, for one muscle as unrolled
#: windows (the first call per model, dtype and batch structure compiles,
#: ~20-60 s on 2 cores; later processes load it from disk: torch's cache,
#: and for one muscle on CPU aflc-gym's).
BACKENDS = {"eager": _eager_trial, "compile": _compiled_trial}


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


def unit_hint(longest: float, params: MuscleParams) -> str | None:
    """Why an MT length of ``longest`` m cannot be in metres (100x the
    longest muscle's l_opt + l_s or more, as lengths in mm are), or None."""
    rest = float(
        (torch.as_tensor(params.optimal_fiber_length) + torch.as_tensor(params.tendon_slack_length)).detach().max()
    )
    if longest <= 100 * rest:
        return None
    return (
        f"over 100x the muscle's l_opt + l_s ({rest:g} m): lengths are in metres "
        f"(were they in mm? {longest:g} mm is {longest / 1000:g} m)"
    )


def _check_lengths(lmt_min: float, lmt_max: float, params: MuscleParams) -> None:
    """Refuse MT lengths that are not positive, or that :func:`unit_hint` says are not in metres."""
    if lmt_min <= 0:
        raise ValueError("lmt must be positive (musculotendon length in metres)")
    hint = unit_hint(lmt_max, params)
    if hint:
        raise ValueError(f"lmt reaches {lmt_max:g} m, {hint}")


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
        raise TypeError(
            f"{name} has dtype {dtype}; the muscle models run in float32 or float64 "
            f"(convert with .float() or .double())"
        )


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
        raise TypeError(
            f"model {model_name!r} takes no coefficient {', '.join(sorted(unknown))}; its coefficients: {valid}"
        )
    out = {}
    for name, (default, (lo, hi), meaning) in spec.items():
        value = coefficients.get(name, default)
        if isinstance(value, (str, bytes, bool)) or not isinstance(
            value, (numbers.Real, np.ndarray, np.generic, torch.Tensor, list, tuple)
        ):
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


def _vexat_tendon(model) -> str | None:
    """The tendon of a VEXAT model (:data:`aflc_gym.vexat.NAMES`), None for
    the models table's."""
    from . import vexat  # here, not at the top: vexat imports this module

    return vexat.NAMES.get(model) if isinstance(model, str) else None


def _simulate_vexat(model, lmt, activation, dt, params, tendon, given: list) -> Trajectory:
    """:func:`simulate` of a VEXAT model, which takes an activation and a
    :class:`~aflc_gym.vexat.VexatParams` muscle, eager; ``given``: the
    arguments it does not take that the call gave."""
    from . import vexat

    if given or activation is None:
        what = f"; not {', '.join(given)}" if given else ""
        raise ValueError(f"{model} takes activation= and params= (a VexatParams), on the eager backend{what}")
    return vexat.simulate(lmt, activation, dt=dt, params=params, tendon=tendon)


def simulate(
    model: str,
    lmt: torch.Tensor | np.ndarray,
    activation: torch.Tensor | np.ndarray | None = None,
    excitation: torch.Tensor | np.ndarray | None = None,
    *,
    dt: float,
    stimulation: tuple | None = None,
    stimulator: Stimulator | None = None,
    params: MuscleParams | VexatParams | None = None,
    backend: str = "eager",
    out: Trajectory | None = None,
    **coupling: float | torch.Tensor,
) -> Trajectory:
    """Simulate a batch of musculotendon units driven by a prescribed MT length.

    Args:
        model: a key of :data:`aflc_gym.MODELS`, or a VEXAT model
            (:data:`aflc_gym.vexat.NAMES`: activation only, a
            :class:`~aflc_gym.vexat.VexatParams` muscle, eager;
            :func:`aflc_gym.vexat.simulate`).
        lmt: musculotendon length, m, shape (T,) or (T, N), sampled every ``dt``.
        activation: activation in [0, 1], (T,) or (T, N); or
        excitation: excitation in [0, 1], (T,) or (T, N), turned into activation
            by OpenSim 4.6's Millard activation dynamics, starting at steady
            state (a(0) = u(0)). Both are clamped below at
            ``params.minimum_activation``, as in OpenSim.
        dt: sample interval, s.
        stimulation: or a pair (rate, recruitment), each (T,) or (T, N): an
            electrical stimulator's pulse rate (Hz, in [0,
            ``stimulator.max_rate_hz``]) and the fraction of motor units
            its pulses excite (in [0, 1]), the command at sample t held
            until sample t + 1 (the last sample's is not used). The pulse
            train releases calcium per motor-unit bin, and the units fatigue,
            as in the stimulation task (:mod:`aflc_gym.drives`); the muscle
            starts at rest, unstimulated and fresh. For ``model="hatze"``,
            whose activation input is the free calcium. Give exactly one of
            ``activation``, ``excitation`` and ``stimulation``.
        stimulator: the constants of the pulse train, calcium and fatigue
            (default: a :class:`~aflc_gym.drives.Stimulator` of defaults),
            with ``stimulation`` only.
        params: the muscles (default :meth:`MuscleParams.cat_soleus`); fields of
            shape (N,) make a batch of different muscles.
        backend: a key of :data:`BACKENDS`: "eager" (windows of steps solved
            at once, :mod:`aflc_gym.solver`, for up to 128 muscles; step by
            step beyond), or "compile" (compiled scans over time, for large
            batches; loads torch's compiler, compiles on first use, and
            refuses inputs that require grad).
        out: a :class:`Trajectory` to write the result into and return, such
            as an earlier call's on inputs of the same shape, dtype and
            device: each field contiguous, in memory of its own (not the
            inputs'). The call then takes no new memory for its outputs,
            whose new pages are a large batch's call's largest cost beside
            its kernel (``aflc-gym speed`` times both). Every field is
            overwritten.
        **coupling: the model's coupling coefficients, floats or (N,) tensors:
            ``gamma`` for aflc1; ``gamma`` and ``slack_shift_ratio`` for aflc2;
            defaults and ranges in ``MODELS[model].coupling.coefficients``.

    Returns a :class:`Trajectory` of tensors (with ``stimulation``, its
    ``activation`` is the free calcium of the excited, fresh fibers, as a
    fraction of the muscle: Σ over bins of share × calcium). Tensors follow the dtype and device
    of the tensor inputs (float64 on CPU for numpy input); with the eager
    backend, gradients flow from every output to ``lmt``, the activation, the
    parameters and the coefficients.
    The first sample is the static equilibrium at ``lmt[0]`` (the trial is
    assumed to start at rest). Each step is implicit: it reads ``lmt`` and the
    activation at its end. The rigid tendon takes the MT velocity from
    central differences of ``lmt``.
    """
    tendon = _vexat_tendon(model)
    if tendon is not None:
        extras = {"excitation": excitation, "stimulation": stimulation, "stimulator": stimulator, "out": out}
        unused = [name for name, value in extras.items() if value is not None] + list(coupling)
        return _simulate_vexat(model, lmt, activation, dt, params, tendon, unused + [backend] * (backend != "eager"))
    mdl = get_model(model)
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; valid backends are {', '.join(BACKENDS)}")
    dt = as_seconds("dt", dt)
    given = {
        name: x
        for name, x in (("activation", activation), ("excitation", excitation), ("stimulation", stimulation))
        if x is not None
    }
    if len(given) != 1:
        raise ValueError("give exactly one of activation=, excitation= or stimulation=")
    (drive_name, drive), *_ = given.items()
    params = MuscleParams.cat_soleus() if params is None else params
    if not isinstance(params, MuscleParams):
        raise TypeError(f"params must be a MuscleParams, got {type(params).__name__}")
    if drive_name == "stimulation":
        stimulator = _check_stimulation(model, drive, stimulator, backend, coupling, dt)
        drive_names: tuple[str, ...] = ("rate", "recruitment")
        drives = tuple(drive)
    elif stimulator is not None:
        raise ValueError("stimulator= sets the constants of stimulation=; give it with stimulation= only")
    else:
        drive_names, drives = (drive_name,), (drive,)

    like = next((x for x in (lmt, *drives) if isinstance(x, torch.Tensor)), None)
    lmt, lmt_min, lmt_max = _as_tensor("lmt", lmt, like)
    _check_lengths(lmt_min, lmt_max, params)
    checked = []
    for name, x in zip(drive_names, drives):
        x, lo, hi = _as_tensor(name, x, lmt)
        top = stimulator.max_rate_hz if name == "rate" and stimulator is not None else 1
        if lo < 0 or hi > top:
            raise ValueError(f"{name} must be in [0, {top}]" + (" Hz (stimulator.max_rate_hz)" if top != 1 else ""))
        if x.shape[0] != lmt.shape[0]:
            raise ValueError(f"lmt has {lmt.shape[0]} samples but {name} has {x.shape[0]}")
        checked.append(x)

    sizes = {t.shape[1] for t in (lmt, *checked) if t.dim() == 2}
    rates = () if stimulator is None else (stimulator.fatigue_rate, stimulator.recovery_rate)
    per_muscle = [r for r in rates if isinstance(r, torch.Tensor) and r.dim() == 1]
    sizes.update(r.shape[0] for r in per_muscle)
    pn = params.batch_size()
    if pn is not None:
        sizes.add(pn)
    sizes.discard(1)
    if len(sizes) > 1:
        transposed = pn is not None and any(t.dim() == 2 and t.shape[0] == pn for t in (lmt, *checked))
        shapes = ", ".join(f"{name} {tuple(t.shape)}" for name, t in zip(drive_names, checked))
        shapes += "".join(f", stimulator rates N={r.shape[0]}" for r in per_muscle[:1])
        raise ValueError(
            f"batch sizes do not match: lmt {tuple(lmt.shape)}, {shapes}, params N={pn}"
            + ("; trials are (T, N), time first: transpose them (.T)" if transposed else "")
        )
    batch = sizes.pop() if sizes else None
    coeffs = coupling_coefficients(model, batch, lmt.dtype, lmt.device, **coupling)
    drive = checked[0]
    if batch is None and lmt.dim() == drive.dim() == 1 and lmt.shape[0] > 1:
        per_step = [name for name, c in coeffs.items() if c.dim() == 1 and c.shape[0] == lmt.shape[0]]
        if per_step:
            raise ValueError(
                f"{per_step[0]} has shape ({lmt.shape[0]},), the trial's length T: coefficients are per "
                f"muscle, not per step; to run {lmt.shape[0]} muscles on this trial, pass lmt of shape (T, 1)"
            )
    batched = (
        lmt.dim() == 2
        or any(x.dim() == 2 for x in checked)
        or bool(per_muscle)
        or pn is not None
        or any(c.dim() == 1 for c in coeffs.values())
    )
    for c in coeffs.values():
        if c.dim() == 1 and c.shape[0] > 1:
            batch = c.shape[0] if batch is None else batch
    # A batch of one stays a batch: (T, 1) in, (T, 1) out.
    shape = (lmt.shape[0], batch or 1) if batched else (lmt.shape[0],)
    lmt, *checked = (x.reshape(x.shape[0], -1).expand(shape[0], batch or 1) for x in (lmt, *checked))
    drive = checked[0]

    steps = shape[0]
    if out is not None:
        # lmt and the drive are views of the inputs here, in their storage.
        _check_out(out, shape, lmt, (lmt, *checked))
    m = muscle_tensors(params, mdl, lmt.dtype, lmt.device)
    if drive_name == "stimulation":
        assert stimulator is not None
        pulses = stimulator.pulse_params(batch or 1, lmt.device, lmt.dtype)
        traj = _stimulated_trial(lmt, checked[0], checked[1], dt, m, mdl, coeffs, pulses)
        traj = Trajectory(*(x.reshape(shape) if i else x for i, x in enumerate(traj)))
        if out is None:
            return traj
        for full, part in zip(out, traj):
            full.copy_(part)
        return out
    if drive_name == "excitation":
        act = activation_of(drive, dt, m)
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
        into = [
            x.view(steps, -1)
            for x in (out.force, out.fiber_length, out.fiber_velocity, out.pennation_angle, out.tendon_length)
        ]
        for full, part in zip(into, BACKENDS[backend](state, inputs, dt, m, mdl, coeffs, into)):
            if part is not full:
                full.copy_(part)
        out.time.copy_(time)
        return out
    force, fiber_length, fiber_velocity, pennation, tendon_length = (
        x.reshape(shape) for x in BACKENDS[backend](state, inputs, dt, m, mdl, coeffs)
    )
    return Trajectory(time, force, fiber_length, fiber_velocity, act.reshape(shape), pennation, tendon_length)


def _check_stimulation(model: str, stimulation, stimulator, backend: str, coupling: dict, dt: float) -> Stimulator:
    """Refuse a ``simulate(stimulation=...)`` call that cannot run; its stimulator."""
    drive = DRIVES["stimulation"]
    if model not in drive.models:
        raise ValueError(
            f"stimulation= drives {', '.join(map(repr, drive.models))}, whose activation input is free calcium; "
            f"got model {model!r} (give it activation= or excitation=)"
        )
    if not isinstance(stimulation, (tuple, list)) or len(stimulation) != 2:
        raise TypeError(f"stimulation must be a pair (rate in Hz, recruitment), got {type(stimulation).__name__}")
    stimulator = Stimulator() if stimulator is None else stimulator
    if not isinstance(stimulator, Stimulator):
        raise TypeError(f"stimulator must be an aflc_gym.Stimulator, got {type(stimulator).__name__}")
    stimulator.check_step(dt)
    taken = sorted(set(coupling) & set(drive.sets))
    if taken:
        raise ValueError(f"{', '.join(taken)} is set by the stimulation (its excited, fresh fibers) at every step")
    if backend != "eager":
        raise ValueError(f"stimulation= runs on the eager backend only, got backend={backend!r}")
    return stimulator


def _stimulated_trial(lmt, rate, recruitment, dt, m, model, coeffs, pulses) -> Trajectory:
    """``simulate(stimulation=...)`` on (T, N) inputs: the drive's control
    and pulse train (:data:`~aflc_gym.drives.DRIVES`) step by step, as the
    stimulation task runs a control step of one physics step, then the
    muscle's steps as :func:`solve_trial` solves a trial, with each step's
    recruitment (the drive does not depend on the muscle, so its steps can
    go first and the muscle's be solved a window at a time)."""
    drive = DRIVES["stimulation"]
    action = torch.stack([rate / pulses.max_rate, recruitment], dim=-1)
    differentiable = _needs_grad(lmt, action, m, coeffs, pulses)
    with contextlib.nullcontext() if differentiable else torch.no_grad():
        state, rest_coeffs, calcium = drive.at_rest(m, lmt.shape[1], coeffs, pulses, lmt.device, lmt.dtype)
        muscle, out = at_rest(lmt[0], calcium, m, model, rest_coeffs)
        calcium_steps, set_steps = [], []
        for t in range(1, lmt.shape[0]):
            state, step_coeffs = drive.control(state, action[t - 1], coeffs, pulses, dt)
            state, calcium = drive.steps(state, action[t - 1], dt, m, pulses, 1)
            calcium_steps.append(calcium[0])
            set_steps.append([step_coeffs[k] for k in drive.sets])
        rows = [out.force[None], muscle.fiber_length[None], torch.zeros_like(out.force)[None]]
        activation = [torch.zeros_like(out.force)[None]]
        if calcium_steps:
            calcium = torch.stack(calcium_steps)
            per_step = {k: torch.stack(v) for k, v in zip(drive.sets, zip(*set_steps))}
            _, *outs = solve_trial(muscle, (lmt[1:], calcium), dt, m, model, coeffs, differentiable, per_step)
            rows = [torch.cat([row, y]) for row, y in zip(rows, outs)]
            activation.append((calcium * per_step["recruitment"]).sum(-1))
        force, fiber_length, fiber_velocity = rows
        time = torch.arange(lmt.shape[0], dtype=lmt.dtype, device=lmt.device) * dt
        return Trajectory(
            time,
            force,
            fiber_length,
            fiber_velocity,
            torch.cat(activation),
            *pennation_and_tendon_length(fiber_length, lmt, m),
        )


def activation_of(excitation: torch.Tensor, dt: float, m) -> torch.Tensor:
    """Activation (T, N) under an excitation (T, N) sampled every ``dt`` s,
    by OpenSim 4.6's Millard activation dynamics (:func:`~aflc_gym.models.activation_step`,
    time constants from the muscle tensors ``m``), from steady state at the first sample."""
    acts = [torch.maximum(excitation[0].clamp(max=1.0), m.minimum_activation) * torch.ones_like(excitation[0])]
    # OpenSim interpolates the excitation linearly between samples.
    for mean in (0.5 * (excitation[1:] + excitation[:-1])).unbind(0):
        acts.append(activation_step(acts[-1], mean, dt, m))
    return torch.stack(acts)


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
            raise ValueError(
                f"out.{name} must be a {like.dtype} tensor of shape {want} on {like.device}, "
                f"as this call returns; got {got}"
            )
        if not x.is_contiguous():
            raise ValueError(f"out.{name} must be contiguous")
        storage = x.untyped_storage().data_ptr()
        if storage in storages:
            raise ValueError(f"out.{name} shares memory with another field of out or with an input")
        storages.add(storage)


def equilibrium(
    model: str, lmt, activation, *, params: MuscleParams | VexatParams | None = None, **coupling
) -> Equilibrium:
    """Static equilibrium (fiber velocity zero) of ``model`` at MT length
    ``lmt`` (m) and ``activation`` (in [0, 1], clamped below at
    ``minimum_activation``), elementwise.

    ``lmt`` and ``activation`` may be numbers or arrays of any shapes that
    broadcast; (N,) parameter fields and coefficients broadcast along the last
    dimension. This is the isometric force-length relation of the model, the
    first sample of every :func:`simulate` trial, and differentiable like it.
    A VEXAT model (:data:`aflc_gym.vexat.NAMES`) takes a
    :class:`~aflc_gym.vexat.VexatParams` muscle and no coefficients.
    """
    tendon = _vexat_tendon(model)
    if tendon is not None:
        from . import vexat

        if coupling:
            raise ValueError(f"{model} has no coupling coefficients; got {', '.join(coupling)}")
        like = lmt if isinstance(lmt, torch.Tensor) else activation if isinstance(activation, torch.Tensor) else None
        L, lmt_min, _ = _to_tensor("lmt", lmt, like)
        A, act_min, act_max = _to_tensor("activation", activation, L)
        if lmt_min <= 0:
            raise ValueError("lmt must be positive (musculotendon length in metres)")
        if act_min < 0 or act_max > 1:
            raise ValueError("activation must be in [0, 1]")
        shape = torch.broadcast_shapes(L.shape, A.shape)
        muscle = vexat.VexatParams.cat_soleus(tendon) if params is None else params
        if not isinstance(muscle, vexat.VexatParams):
            raise TypeError(f"params of {model} must be a VexatParams, got {type(muscle).__name__}")
        _, rest = vexat.equilibrium(L.expand(shape), A.expand(shape), muscle, tendon)
        return Equilibrium(rest.tendon_force, rest.fiber_length, rest.pennation_angle, rest.tendon_length)
    mdl = get_model(model)
    params = MuscleParams.cat_soleus() if params is None else params
    if not isinstance(params, MuscleParams):
        raise TypeError(f"params must be a MuscleParams, got {type(params).__name__}")
    like = lmt if isinstance(lmt, torch.Tensor) else activation if isinstance(activation, torch.Tensor) else None
    L, lmt_min, lmt_max = _to_tensor("lmt", lmt, like)
    A, act_min, act_max = _to_tensor("activation", activation, L)
    _check_lengths(lmt_min, lmt_max, params)
    if act_min < 0 or act_max > 1:
        raise ValueError("activation must be in [0, 1]")
    pn = params.batch_size()
    coeffs = coupling_coefficients(model, pn, L.dtype, L.device, **coupling)
    try:
        shape = torch.broadcast_shapes(L.shape, A.shape, (pn,) if pn else (), *(c.shape for c in coeffs.values()))
    except RuntimeError:
        raise ValueError(
            f"shapes do not broadcast: lmt {tuple(L.shape)}, activation {tuple(A.shape)}, params N={pn}, "
            f"coefficients {[tuple(c.shape) for c in coeffs.values()]}"
        ) from None
    L, A = L.expand(shape), A.expand(shape)
    m = muscle_tensors(params, mdl, L.dtype, L.device)
    _, out = at_rest(L, torch.maximum(A, m.minimum_activation), m, mdl, coeffs)
    pennation, tendon_length = pennation_and_tendon_length(out.fiber_length, L, m)
    return Equilibrium(out.force, out.fiber_length, pennation, tendon_length)


def _inverse(
    value_and_slope, lo: torch.Tensor, hi: torch.Tensor, target: torch.Tensor, start: torch.Tensor
) -> torch.Tensor:
    """x in [lo, hi] with f(x) = target for f increasing (elementwise), by
    ``value_and_slope(x) -> (f, f')``: Newton on the bracket from ``start``,
    falling back to Illinois false position
    (:func:`~aflc_gym.models._increasing_root`), to ~1e-14 in f; the nearer
    end where the target is outside [f(lo), f(hi)]. A few rounds of f where
    bisection took 50-60: a feedforward controller inverts its model every
    control step."""

    def residual(x):
        f, slope = value_and_slope(x)
        return f - target, slope

    r_lo, r_hi = residual(lo)[0], residual(hi)[0]
    low, high = r_lo >= 0, r_hi < 0
    eps = torch.finfo(target.dtype).eps
    x = _increasing_root(
        residual,
        torch.minimum(torch.maximum(start, lo), hi),
        lo,
        hi,
        r_lo,
        low | high,
        lambda r, a, b: (r.abs() <= 1e-14) | (b - a <= 4 * eps * b.abs().clamp_min(1.0)),
    )
    return torch.where(low, lo, torch.where(high, hi, x))


def inverse_activation(
    model: str, force, mt_length, params: MuscleParams | VexatParams, **coefficients
) -> torch.Tensor:
    """Activation in [0, 1] that makes ``model`` hold ``force`` (N) at
    ``mt_length`` (m) in static equilibrium (fiber velocity zero), elementwise.

    Tendon length from the inverse tendon curve, fiber length from the
    geometry, then the activation from a·f_L (as the model couples them) =
    f_T / cos α − f_PE (its slope in a by a forward difference); clipped to
    [0, 1] where noise asks for more or less. A VEXAT model's by
    :func:`aflc_gym.vexat.inverse_activation`.
    """
    family_tendon = _vexat_tendon(model)
    if family_tendon is not None:
        from . import vexat

        if coefficients:
            raise ValueError(f"{model} has no coupling coefficients; got {', '.join(coefficients)}")
        if not isinstance(params, vexat.VexatParams):
            raise TypeError(f"params of {model} must be a VexatParams, got {type(params).__name__}")
        return vexat.inverse_activation(force, mt_length, params, family_tendon)
    if not isinstance(params, MuscleParams):
        raise TypeError(f"params must be a MuscleParams, got {type(params).__name__}")
    mdl = get_model(model)
    force = torch.as_tensor(force, dtype=torch.float64)
    lmt = torch.as_tensor(mt_length, dtype=torch.float64)
    m = muscle_tensors(params, mdl, torch.float64, "cpu")
    coeffs = coupling_coefficients(model, None, torch.float64, "cpu", **coefficients)
    c = m.curves
    ft = (force / m.max_isometric_force).clamp_min(0.0)
    # Newton starts on the tendon curve's linear part (exact above its toe),
    # or on a parabola through the toe's ends, and at the uncoupled model's
    # activation: 11 rounds in all for 192 targets.
    t = c.tendon_force_length
    tendon = _inverse(t.value_and_slope, torch.ones_like(ft), torch.full_like(ft, 1.5), ft, t.approximate_inverse(ft))
    along = (lmt - tendon * m.tendon_slack_length).clamp_min(0.0) / m.optimal_fiber_length
    norm = torch.sqrt(along**2 + m.sin_pennation_at_optimal**2).clamp_min(m.min_norm_fiber_length)
    cos = torch.sqrt(1.0 - (m.sin_pennation_at_optimal / norm) ** 2)
    need = ft / cos - c.passive_force_length(norm)
    active = lambda a: active_force(norm, a, m, mdl, coeffs)[0]  # noqa: E731

    def active_and_slope(a):
        f = active(a)
        return f, (active(a + 1e-7) - f) / 1e-7

    uncoupled = need / c.active_force_length(norm).clamp_min(1e-3)
    return _inverse(active_and_slope, torch.zeros_like(need), torch.ones_like(need), need, uncoupled)
