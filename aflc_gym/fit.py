"""Parameter identification: fit a model's quantities to measured forces.

    result = aflc_gym.fit.fit("aflc1", trials, {"gamma": (0, 2), "activation": (0, 1),
                                               "max_isometric_force": (5, 60)})

A :class:`Trial` is one recording: MT length (m) and measured tendon force
(N), sampled every ``dt`` seconds (a time series, run through
:func:`aflc_gym.simulate`), or with ``dt=None`` a set of independent static
samples (each an isometric equilibrium, :func:`aflc_gym.equilibrium`), plus
its activation or excitation, a weight, and a group.

Free quantities, each with bounds ``(lower, upper)`` or ``(lower, upper, start)``:

- any numeric :class:`~aflc_gym.MuscleParams` field (``max_isometric_force``, ...);
- any curve parameter as ``CURVE.PARAMETER`` with the curve field and
  OpenSim's parameter name (``active_force_length.min_norm_active_fiber_length``,
  ``tendon_force_length.strain_at_one_norm_force``; this package's own
  spellings are accepted too);
- the model's coupling coefficients (``gamma``, ``slack_shift_ratio``, ...);
- ``activation``: one constant level per group of trials (a trial's
  ``group``; trials without a group are a group each);
- ``length_offset`` (m), added to every trial's MT length.

The VEXAT models (``"vexat"``, ``"vexat-rigid"``: :mod:`aflc_gym.vexat`) fit
the same way with a :class:`~aflc_gym.vexat.VexatParams` muscle (default its
cat soleus): any of its numeric fields, activation levels (it takes no
excitation) and the length offset; it has no curve parameters or coupling
coefficients to free.

The fit is a projected Levenberg-Marquardt on the weighted force residuals:
the gradient of the cost Jᵀr, the Gauss-Newton curvature JᵀJ and the
standard errors come from a Jacobian J of central differences in which every
restart and every perturbation run in one batched call (Jᵀr is the gradient
autograd through the simulation gives, to ~1e-11 in a fit's result, without
a backward pass). All restarts (the given start, then scrambled Sobol points inside
the bounds) and all trials run batched; a restart iterates until it stalls
(accepted steps gain under ``tolerance`` of its cost, or rejected ones have
raised λ to its cap), then leaves the batch, so that its path does not depend
on the others. Curve parameters are baked into tables
shared by a batch, so each distinct curve setting gets its own call. Standard errors are
sqrt(diag(s² (JᵀJ)⁻¹)) at the optimum, s² the weighted residual variance,
for quantities not on a bound. A quantity within 1e-6 of its range of a
bound is reported in ``on_bound``.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from . import vexat
from .models import MODELS, get_model
from .params import MuscleParams
from .simulation import as_seconds, coupling_coefficients, equilibrium, simulate

__all__ = ["Trial", "FitResult", "fit", "check", "passive_force", "CURVE_ALIASES"]

#: OpenSim's parameter names where this package spells them differently.
CURVE_ALIASES = {
    "min_norm_active_fiber_length": "min_active_norm_fiber_length",
    "max_norm_active_fiber_length": "max_active_norm_fiber_length",
}


@dataclass
class Trial:
    """One recording.

    mt_length: MT length, m, (T,).
    force: measured tendon force, N, (T,).
    activation: (T,) or a number, in [0, 1]; or ``excitation`` for a time
        series; or neither when ``activation`` is a free quantity.
    dt: sample interval, s; ``None`` for independent static samples.
    weight: a number or (T,) of non-negative weights on the squared error.
    group: trials with the same group share a fitted activation level.
    active_only: the measured force is active tension, the total minus the
        force of the unstimulated muscle at the same length (as force-length
        experiments report it); the prediction is formed the same way, with
        activation 0. Static trials only.
    name: for tables and messages.
    """

    mt_length: np.ndarray
    force: np.ndarray
    activation: np.ndarray | float | None = None
    excitation: np.ndarray | None = None
    dt: float | None = None
    weight: np.ndarray | float = 1.0
    group: object = None
    active_only: bool = False
    name: str = ""

    def __post_init__(self):
        self.mt_length = np.asarray(self.mt_length, dtype=float).reshape(-1)
        self.force = np.asarray(self.force, dtype=float).reshape(-1)
        n = len(self.mt_length)
        label = self.name or "trial"
        if n == 0 or len(self.force) != n:
            raise ValueError(f"{label}: mt_length ({n}) and force ({len(self.force)}) need the same, non-zero length")
        if not (np.isfinite(self.mt_length).all() and np.isfinite(self.force).all()):
            raise ValueError(f"{label}: mt_length and force must be finite")
        if self.activation is not None and self.excitation is not None:
            raise ValueError(f"{label}: give activation or excitation, not both")
        for name in ("activation", "excitation"):
            v = getattr(self, name)
            if v is not None:
                v = np.broadcast_to(np.asarray(v, dtype=float), (n,)).copy()
                if not ((v >= 0) & (v <= 1)).all():
                    raise ValueError(f"{label}: {name} must be in [0, 1]")
                setattr(self, name, v)
        if self.excitation is not None and self.dt is None:
            raise ValueError(f"{label}: excitation needs a time series (dt); static samples take activation")
        if self.dt is not None:
            self.dt = as_seconds("dt", self.dt)
        if self.active_only and self.dt is not None:
            raise ValueError(f"{label}: active_only applies to static samples (dt=None)")
        self.weight = np.broadcast_to(np.asarray(self.weight, dtype=float), (n,)).copy()
        if not (np.isfinite(self.weight).all() and (self.weight >= 0).all()) or self.weight.sum() <= 0:
            raise ValueError(f"{label}: weights must be finite, non-negative and not all zero")


@dataclass
class FitResult:
    """What :func:`fit` found (the best restart)."""

    values: dict  # quantity -> float, or {group: float} for "activation"
    standard_errors: dict  # same layout; nan where on a bound or not identifiable
    rmse: float  # N, over all samples with weight > 0, unweighted
    rmse_per_trial: list  # N
    on_bound: list  # quantities (or "activation[group]") that ended on a bound
    predicted: list  # (T,) predicted force per trial, N
    params: Any  # the fitted muscle: a MuscleParams, or for a VEXAT model a VexatParams
    coefficients: dict  # the fitted coupling coefficients (floats)
    cost_per_restart: np.ndarray  # 0.5 Σ w r² per restart at its end
    iterations: int
    converged: bool  # every restart stalled before max_iterations (else fit warned)

    def rows(self) -> list[tuple[str, float, float, bool]]:
        """(quantity, value, standard error, on a bound) per fitted number;
        activation levels as ``activation[GROUP]``."""
        out = []
        for name, value in self.values.items():
            items = value.items() if isinstance(value, dict) else [(None, value)]
            for g, v in items:
                label = name if g is None else f"{name}[{g}]"
                se = self.standard_errors[name] if g is None else self.standard_errors[name][g]
                out.append((label, v, se, label in self.on_bound))
        return out

    def table(self) -> str:
        """A markdown table of the values, their standard errors and bound flags."""
        lines = ["| quantity | value | standard error | on bound |", "|---|---|---|---|"]
        lines += [f"| {q} | {v:.4g} | {se:.2g} | {'yes' if bound else ''} |" for q, v, se, bound in self.rows()]
        return "\n".join(lines)


@dataclass
class _Slot:
    quantity: str  # as given
    kind: str  # "param", "curve", "coefficient", "activation", "offset"
    key: object  # field name, (curve, parameter), coefficient name, group, None
    lower: float
    upper: float
    start: float | None


def _slots(model: str, free: dict, groups: list, params) -> list[_Slot]:
    spec = {} if model in vexat.NAMES else get_model(model).coupling.coefficients
    numeric = set(params.numeric_fields())
    out = []
    for quantity, bound in free.items():
        if not isinstance(bound, (tuple, list)) or len(bound) not in (2, 3):
            raise ValueError(f"free[{quantity!r}] must be (lower, upper) or (lower, upper, start), got {bound!r}")
        lo, hi = float(bound[0]), float(bound[1])
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ValueError(f"free[{quantity!r}]: need finite lower < upper, got {bound!r}")
        start = float(bound[2]) if len(bound) == 3 else None
        if start is not None and not lo <= start <= hi:
            raise ValueError(f"free[{quantity!r}]: start {start} is outside [{lo}, {hi}]")
        if quantity == "activation":
            if not (0 <= lo and hi <= 1):
                raise ValueError(f"free['activation']: bounds must lie in [0, 1], got {bound!r}")
            out += [_Slot(quantity, "activation", g, lo, hi, start) for g in groups]
            continue
        if quantity == "length_offset":
            kind, key = "offset", None
        elif quantity in numeric:
            kind, key = "param", quantity
        elif quantity in spec:
            kind, key = "coefficient", quantity
        elif "." in quantity:
            curve, _, name = quantity.partition(".")
            name = CURVE_ALIASES.get(name, name)
            target = getattr(params, curve, None)
            if not dataclasses.is_dataclass(target) or name not in {f.name for f in dataclasses.fields(target)}:
                raise ValueError(f"free[{quantity!r}]: no curve parameter {name!r} in {curve!r}")
            kind, key = "curve", (curve, name)
        else:
            valid = sorted(numeric | set(spec) | {"activation", "length_offset"})
            raise ValueError(f"unknown free quantity {quantity!r}; valid: {', '.join(valid)}, or CURVE.PARAMETER")
        for end in (lo, hi):
            try:
                _check_value(model, params, kind, key, end)
            except (TypeError, ValueError) as e:
                raise ValueError(f"free[{quantity!r}]: bound {end:g} is not a valid value: {e}") from None
        out.append(_Slot(quantity, kind, key, lo, hi, start))
    return out


def _check_value(model: str, params: MuscleParams, kind: str, key, value: float) -> None:
    """Raise what the muscle's own checks raise for ``value`` of a free
    quantity. (A curve parameter's valid range depends on the curve's other
    parameters, free too, so its bounds are not checked alone: restarts on
    invalid curves are dropped instead.)"""
    if kind == "param":
        params.replace(**{key: value})
    elif kind == "coefficient":
        coupling_coefficients(model, None, torch.float64, "cpu", **{key: value})


class _Problem:
    """The batched residual of R restarts: x (R, P) -> predicted forces (R, n)."""

    def __init__(self, model, trials, slots, params, coefficients):
        self.model, self.trials, self.slots, self.params = model, trials, slots, params
        self.coefficients = dict(coefficients)
        self.static = [k for k, t in enumerate(trials) if t.dt is None]
        self.dynamic = [k for k, t in enumerate(trials) if t.dt is not None]
        dts = {trials[k].dt for k in self.dynamic}
        if len(dts) > 1:
            raise ValueError(f"time-series trials must share one dt, got {sorted(dts)}")
        self.dt = dts.pop() if dts else None
        self.T = max((len(trials[k].mt_length) for k in self.dynamic), default=0)
        free_act = any(s.kind == "activation" for s in slots)
        for t in trials:
            if free_act and (t.activation is not None or t.excitation is not None):
                raise ValueError(
                    f"{t.name or 'a trial'}: activation is a free quantity, so the trial must not give one"
                )
            if not free_act and t.activation is None and t.excitation is None:
                raise ValueError(
                    f"{t.name or 'a trial'}: give its activation (or excitation), or make 'activation' free"
                )
        self.measured = torch.tensor(np.concatenate([t.force for t in trials]))
        self.weight = torch.tensor(np.concatenate([t.weight for t in trials]))

    def _columns(self, x, kind):
        return {s.key: x[:, j] for j, s in enumerate(self.slots) if s.kind == kind}

    def forces(self, x: torch.Tensor) -> torch.Tensor:
        """Predicted forces (M, n) in trial order, for M independent rows of x.

        Rows with the same curve parameters share one batched call (curves
        are baked into tables shared by a batch)."""
        curve_cols = [j for j, s in enumerate(self.slots) if s.kind == "curve"]
        if not curve_cols:
            return self._solved(x, self.params)
        keys = [tuple(float(v) for v in row) for row in x.detach()[:, curve_cols]]
        out: list[torch.Tensor | None] = [None] * x.shape[0]
        for key in dict.fromkeys(keys):
            rows = [i for i, k in enumerate(keys) if k == key]
            curves: dict[str, dict] = {}
            for j, v in zip(curve_cols, key):
                curve, name = self.slots[j].key
                curves.setdefault(curve, {})[name] = v
            try:
                p = self.params.replace(
                    **{c: dataclasses.replace(getattr(self.params, c), **kw) for c, kw in curves.items()}
                )
            except ValueError:  # an invalid curve (e.g. a stiffness below 1/strain): no prediction
                for i in rows:
                    out[i] = torch.full_like(self.measured, math.nan)
                continue
            for i, f in zip(rows, self._solved(x[rows], p)):
                out[i] = f
        return torch.stack(out)  # type: ignore[arg-type]  # every row is set

    def _solved(self, x, base):
        """:meth:`_forces`, with NaN (no prediction) in the rows whose muscle a
        solver cannot solve (:class:`~aflc_gym.vexat.NotConverged`: e.g. a
        length offset that leaves VEXAT's fibre near zero length), found by
        halving the rows: a bad restart drops out, not the fit."""
        try:
            return self._forces(x, base)
        except vexat.NotConverged:
            if x.shape[0] == 1:
                return torch.full_like(self.measured, math.nan)[None]
            half = x.shape[0] // 2
            return torch.cat([self._solved(x[:half], base), self._solved(x[half:], base)])

    def _forces(self, x, base: MuscleParams):
        K = len(self.trials)
        fields = {n: v.repeat_interleave(K) for n, v in self._columns(x, "param").items()}
        params = base.replace(**fields) if fields else base
        coeffs = {
            **self.coefficients,
            **{n: v.repeat_interleave(K) for n, v in self._columns(x, "coefficient").items()},
        }
        acts = self._columns(x, "activation")
        offset = self._columns(x, "offset").get(None)
        out: list[torch.Tensor | None] = [None] * K
        for which, run in ((self.static, self._static), (self.dynamic, self._dynamic)):
            if which:
                for k, f in zip(which, run(which, x.shape[0], params, coeffs, acts, offset, K)):
                    out[k] = f
        return torch.cat(out, dim=1)  # type: ignore[arg-type]  # every trial is static or dynamic

    def _select(self, value, which, R, K):
        """(R*K,)-batched tensors or floats, restricted to the trials ``which``."""
        if not isinstance(value, torch.Tensor) or value.dim() == 0:
            return value
        index = torch.tensor([r * K + k for r in range(R) for k in which])
        return value.index_select(0, index)

    def _drive(self, k, acts, R, T):
        t = self.trials[k]
        if acts:
            key = t.group if t.group is not None else ("trial", k)
            return acts[key][None, :].expand(T, R), "activation"
        name = "activation" if t.activation is not None else "excitation"
        v = torch.tensor(getattr(t, name))
        v = torch.cat([v, v[-1:].expand(T - len(v))]) if len(v) < T else v
        return v[:, None].expand(T, R), name

    def _batch(self, which, R, params, coeffs, offset, K, T):
        """Parameters, coefficients and MT lengths (T, R*len(which)) of the
        trials ``which``; shorter trials are padded with their last sample,
        columns are restart-major (r*len(which) + k)."""
        p = params.replace(**{n: self._select(getattr(params, n), which, R, K) for n in params.numeric_fields()})
        c = {n: self._select(v, which, R, K) for n, v in coeffs.items()}
        lmt = []
        for k in which:
            v = torch.tensor(self.trials[k].mt_length)
            lmt.append(torch.cat([v, v[-1:].expand(T - len(v))]) if len(v) < T else v)
        L = torch.stack(lmt, 1).repeat(1, R)
        if offset is not None:
            L = L + offset.repeat_interleave(len(which))[None, :]
        return p, c, L

    def _static(self, which, R, params, coeffs, acts, offset, K):
        # One equilibrium call: samples along dim 0, (restart, trial) along dim 1.
        T = max(len(self.trials[k].mt_length) for k in which)
        p, c, L = self._batch(which, R, params, coeffs, offset, K, T)
        A = torch.cat([self._drive(k, acts, R, T)[0] for k in which], 1)
        A = self._restart_major_cols(A, R, len(which))
        active_only = torch.tensor([self.trials[k].active_only for k in which]).repeat(R)
        if self.model in vexat.NAMES:  # no minimum activation to lift: one passive solve of its own
            f = equilibrium(self.model, L, A, params=p).force
            if bool(active_only.any()):
                f = torch.where(active_only, f - passive_force(self.model, L, p), f)
            return self._split(f, which, R)
        if not bool(active_only.any()):
            return self._split(equilibrium(self.model, L, A, params=p, **c).force, which, R)
        # The passive forces to subtract (activation 0, the minimum-activation
        # clamp lifted: passive_force) are solved in the same call, once per
        # distinct column (its MT lengths, parameters and coefficients): the
        # passive force does not depend on the activation, so the Jacobian's
        # perturbations of the activations share one solve. Each column's
        # equilibrium is solved on its own, so the result is the same.
        batched = lambda v: isinstance(v, torch.Tensor) and v.dim() == 1  # noqa: E731
        fields = {n: getattr(p, n) for n in p.numeric_fields() if batched(getattr(p, n))}
        per_column = [v for v in (*fields.values(), *c.values()) if batched(v)]
        _, inverse = torch.unique(torch.cat([L, *(v[None] for v in per_column)]), dim=1, return_inverse=True)
        M = L.shape[1]
        first = torch.full((int(inverse.max()) + 1,), M).scatter_reduce(0, inverse, torch.arange(M), "amin")
        both = lambda v: torch.cat([v, v.index_select(0, first)]) if batched(v) else v  # noqa: E731
        minimum = torch.as_tensor(p.minimum_activation, dtype=L.dtype).expand(M)  # a free quantity, or not
        fields["minimum_activation"] = torch.cat([minimum, torch.zeros_like(first, dtype=L.dtype)])
        p = p.replace(**{n: v if n == "minimum_activation" else both(v) for n, v in fields.items()})
        L = torch.cat([L, L[:, first]], 1)
        A = torch.cat([A, torch.zeros_like(L[:, M:])], 1)
        f = equilibrium(self.model, L, A, params=p, **{n: both(v) for n, v in c.items()}).force
        f = torch.where(active_only, f[:, :M] - f[:, M:][:, inverse], f[:, :M])
        return self._split(f, which, R)

    def _dynamic(self, which, R, params, coeffs, acts, offset, K):
        T = self.T
        p, c, L = self._batch(which, R, params, coeffs, offset, K, T)
        drives = [self._drive(k, acts, R, T) for k in which]
        names = {n for _, n in drives}
        if len(names) > 1:
            raise ValueError("time-series trials must all give activation, or all excitation")
        A = self._restart_major_cols(torch.cat([d for d, _ in drives], 1), R, len(which))
        f = simulate(self.model, L, dt=self.dt, params=p, **{names.pop(): A}, **c).force
        return self._split(f, which, R)

    @staticmethod
    def _restart_major_cols(A, R, K):
        """Columns ordered trial-major (k*R + r) -> restart-major (r*K + k)."""
        return A.reshape(A.shape[0], K, R).transpose(1, 2).reshape(A.shape[0], R * K)

    def _split(self, f, which, R):
        K = len(which)
        f = f.reshape(f.shape[0], R, K)
        return [f[: len(self.trials[k].mt_length), :, j].T for j, k in enumerate(which)]

    def residual(self, x):
        return (self.forces(x) - self.measured) * self.weight.sqrt()

    def jacobian(self, x: torch.Tensor) -> torch.Tensor:
        """(R, n, P) d residual / d x by central differences: every restart and
        every perturbation in one batched evaluation (forward-mode autograd
        through the step's mixed dual/plain operations is ~100x slower here,
        and reverse mode needs one backward pass per residual)."""
        R, P = x.shape
        lo = torch.tensor([s.lower for s in self.slots], dtype=x.dtype)
        hi = torch.tensor([s.upper for s in self.slots], dtype=x.dtype)
        # Curve tables are accurate to ~1e-10, so curve parameters take a
        # larger step than quantities that enter the step exactly.
        h = torch.tensor([1e-4 if s.kind == "curve" else 1e-6 for s in self.slots], dtype=x.dtype) * (hi - lo)
        eye = torch.eye(P, dtype=x.dtype) * h
        # One-sided at a bound: a quantity outside its range may not be valid.
        up = torch.minimum(x[:, None, :] + eye, hi)
        down = torch.maximum(x[:, None, :] - eye, lo)
        with torch.no_grad():
            r = self.residual(torch.cat([up, down], 1).reshape(R * 2 * P, P)).reshape(R, 2, P, -1)
        width = torch.diagonal(up, dim1=1, dim2=2) - torch.diagonal(down, dim1=1, dim2=2)  # (R, P)
        return ((r[:, 0] - r[:, 1]) / width[:, :, None]).transpose(1, 2)


def passive_force(model: str, lmt, params, **coupling) -> torch.Tensor:
    """Tendon force (N) of the unstimulated muscle at rest: activation 0, the
    minimum-activation clamp lifted. Subtracted from the total to form the
    active tension that force-length experiments report."""
    if model in vexat.NAMES:  # no minimum activation to lift
        return equilibrium(model, lmt, 0.0, params=params).force
    return equilibrium(model, lmt, 0.0, params=params.replace(minimum_activation=0.0), **coupling).force


def _groups(trials) -> list:
    seen: dict = {}
    for k, t in enumerate(trials):
        seen.setdefault(t.group if t.group is not None else ("trial", k), None)
    return list(seen)


def check(model: str, free: dict, *, params: MuscleParams | None = None, restarts: int = 16, **_) -> None:
    """Raise what :func:`fit` raises for these arguments whatever the trials,
    without fitting: an unknown model or free quantity, a bound outside its
    quantity's valid range, ``restarts`` below 1. (``fit`` then checks the
    trials themselves.)"""
    _arguments(model, free, params, restarts, [])


def _arguments(model, free, params, restarts, trials) -> tuple:
    if not isinstance(model, str) or model not in MODELS and model not in vexat.NAMES:
        raise ValueError(f"unknown model {model!r}; valid models are {', '.join([*MODELS, *vexat.NAMES])}")
    if not free:
        raise ValueError("nothing to fit: free is empty")
    if isinstance(restarts, bool) or not isinstance(restarts, int) or restarts < 1:
        raise ValueError(f"restarts must be a positive integer, got {restarts!r}")
    tendon = vexat.NAMES.get(model)
    kind = MuscleParams if tendon is None else vexat.VexatParams
    if params is None:
        params = MuscleParams.cat_soleus() if tendon is None else vexat.VexatParams.cat_soleus(tendon)
    if not isinstance(params, kind):
        raise TypeError(f"params of {model} must be a {kind.__name__}, got {type(params).__name__}")
    if params.batch_size() is not None:
        raise ValueError("fit takes a single muscle (float fields); restarts make the batch")
    slots = _slots(model, free, _groups(trials), params)
    shortest = min((float(np.min(t.mt_length)) for t in trials), default=math.inf)
    for s in slots:
        if s.kind == "offset" and shortest + s.lower <= 0:
            raise ValueError(
                f"free['length_offset']: lower bound {s.lower:g} m makes the shortest MT length "
                f"({shortest:g} m) non-positive; keep it above {-shortest:g}"
            )
    return params, slots


def fit(
    model: str,
    trials: list[Trial],
    free: dict,
    *,
    params: MuscleParams | vexat.VexatParams | None = None,
    coefficients: dict | None = None,
    restarts: int = 16,
    seed: int = 0,
    max_iterations: int = 60,
    tolerance: float = 1e-10,
    progress=None,
) -> FitResult:
    """Fit ``free`` quantities of ``model`` to ``trials``; see the module docstring.

    params: the muscle (default cat soleus; a VexatParams for a VEXAT model); fixed fields keep their values.
    coefficients: fixed coupling coefficients (free ones start from here, or mid-range).
    restarts: starting points in one batch: the given start, then scrambled
        Sobol points inside the bounds (``seed``). A restart where the model
        gives no prediction (invalid curve parameters, or a VEXAT muscle its
        solver cannot solve: :class:`~aflc_gym.vexat.NotConverged`) does not
        start, and its ``cost_per_restart`` stays inf; a step into such a
        region is rejected.
    progress: called with (iteration, best cost) after each iteration.
    """
    if not trials:
        raise ValueError("fit needs at least one trial")
    if not all(isinstance(t, Trial) for t in trials):
        raise TypeError("trials must be aflc_gym.fit.Trial objects")
    params, slots = _arguments(model, free, params, restarts, trials)
    coefficients = dict(coefficients or {})
    problem = _Problem(model, trials, slots, params, {k: v for k, v in coefficients.items() if k not in free})

    lo = torch.tensor([s.lower for s in slots], dtype=torch.float64)
    hi = torch.tensor([s.upper for s in slots], dtype=torch.float64)
    first = []
    for s in slots:
        if s.start is not None:
            first.append(s.start)
        elif s.kind == "param":
            first.append(min(max(float(getattr(params, s.key)), s.lower), s.upper))
        elif s.kind == "coefficient" and s.key in coefficients:
            first.append(min(max(float(coefficients[s.key]), s.lower), s.upper))
        elif s.kind == "curve":
            first.append(min(max(float(getattr(getattr(params, s.key[0]), s.key[1])), s.lower), s.upper))
        else:
            first.append(0.5 * (s.lower + s.upper))
    # Scrambled Sobol points cover the box more evenly than uniform draws.
    x = torch.tensor([first], dtype=torch.float64)
    if restarts > 1:
        spread = torch.quasirandom.SobolEngine(len(slots), scramble=True, seed=seed).draw(
            restarts - 1, dtype=torch.float64
        )
        x = torch.cat([x, lo + (hi - lo) * spread])
    R, P = x.shape

    with torch.no_grad():
        r = problem.residual(x)
    cost = torch.nan_to_num(0.5 * (r * r).sum(1), nan=math.inf)
    if not bool(torch.isfinite(cost).any()):
        raise ValueError("no starting point gives a valid model (invalid curve parameters?); narrow the bounds")
    cost0 = cost.clone()
    lam = torch.full((R,), 1e-3, dtype=torch.float64)
    eps = 1e-6 * (hi - lo)
    # A restart iterates until it stalls (accepted steps gain almost nothing,
    # or rejected ones only raise lambda: at its cap of 1e8 the step is ~0),
    # then drops out of the batch: each restart's path is its own. A restart
    # without a valid prediction does not start.
    running = torch.isfinite(cost)
    iterations, converged = 0, False
    for iterations in range(1, max_iterations + 1):
        k = running.nonzero()[:, 0]
        xk, rk, ck, lk = x[k], r[k], cost[k], lam[k]
        J = problem.jacobian(xk)
        g = torch.einsum("rnp,rn->rp", J, rk)
        H = torch.einsum("rnp,rnq->rpq", J, J)
        # Quantities on a bound whose gradient pushes outward stay there this step.
        held = ((xk <= lo + eps) & (g > 0)) | ((xk >= hi - eps) & (g < 0))
        keep = (~held).double()
        Hm = H * keep[:, :, None] * keep[:, None, :]
        diag = torch.diagonal(Hm, dim1=1, dim2=2).clamp_min(
            1e-12 * torch.diagonal(H, dim1=1, dim2=2).amax(1, keepdim=True).clamp_min(1e-300)
        )
        A = Hm + torch.diag_embed(lk[:, None] * diag + (1 - keep))
        # A perturbation without a valid prediction leaves NaN in J: no step.
        step = torch.nan_to_num(torch.linalg.solve(A, -(g * keep)[..., None])[..., 0], nan=0.0, posinf=0.0, neginf=0.0)
        trial_x = torch.minimum(torch.maximum(xk + step, lo), hi)
        with torch.no_grad():
            trial_r = problem.residual(trial_x)
        trial_cost = torch.nan_to_num(0.5 * (trial_r * trial_r).sum(1), nan=math.inf)
        better = trial_cost < ck
        change = torch.where(better, (ck - trial_cost) / ck.clamp_min(1e-300), torch.zeros_like(ck))
        x[k] = torch.where(better[:, None], trial_x, xk)
        r[k] = torch.where(better[:, None], trial_r, rk)
        cost[k] = torch.where(better, trial_cost, ck)
        lam[k] = lk = torch.where(better, (lk / 3).clamp_min(1e-12), (lk * 4).clamp_max(1e8))
        if progress is not None:
            progress(iterations, float(cost.min()))
        exact = cost[k] <= 1e-24 * cost0[k]  # noise-free data, fitted to round-off
        running[k] = ~((better & (change < tolerance)) | (~better & (lk >= 1e8)) | exact)
        if not bool(running.any()):
            converged = True
            break
    if not converged:
        warnings.warn(
            f"fit stopped at max_iterations={max_iterations} before every restart converged; "
            f"raise max_iterations or check FitResult.converged",
            stacklevel=2,
        )

    best = int(torch.argmin(cost))
    xb = x[best : best + 1]
    J = problem.jacobian(xb)[0]
    rb = r[best]
    on = [(bool(xb[0, j] <= lo[j] + eps[j]) or bool(xb[0, j] >= hi[j] - eps[j])) for j in range(P)]
    inner = [j for j in range(P) if not on[j]]
    n_eff = int((problem.weight > 0).sum())
    se = np.full(P, np.nan)
    if inner and n_eff > len(inner):
        Ji = J[:, inner]
        s2 = float((rb * rb).sum()) / (n_eff - len(inner))
        try:
            cov = torch.linalg.inv(Ji.T @ Ji) * s2
            se[inner] = torch.sqrt(torch.diagonal(cov).clamp_min(0)).numpy()
        except RuntimeError:  # singular: not identifiable from these data
            pass

    values: dict = {}
    errors: dict = {}
    bound: list = []
    for j, s in enumerate(slots):
        v = float(xb[0, j])
        if s.kind == "activation":
            label = s.key[1] if isinstance(s.key, tuple) else s.key
            values.setdefault("activation", {})[label] = v
            errors.setdefault("activation", {})[label] = float(se[j])
            if on[j]:
                bound.append(f"activation[{label}]")
        else:
            values[s.quantity], errors[s.quantity] = v, float(se[j])
            if on[j]:
                bound.append(s.quantity)

    with torch.no_grad():
        pred = problem.forces(xb)[0].numpy()
    splits = np.cumsum([len(t.force) for t in trials])[:-1]
    predicted = np.split(pred, splits)
    sq = [(p - t.force) ** 2 for p, t in zip(predicted, trials)]
    mask = [t.weight > 0 for t in trials]
    rmse = float(np.sqrt(np.concatenate([s[m] for s, m in zip(sq, mask)]).mean()))
    per_trial = [float(np.sqrt(s[m].mean())) for s, m in zip(sq, mask)]

    fitted_fields = {s.key: values[s.quantity] for s in slots if s.kind == "param"}
    curves: dict[str, dict] = {}
    for s in slots:
        if s.kind == "curve":
            curves.setdefault(s.key[0], {})[s.key[1]] = values[s.quantity]
    fitted = params.replace(
        **fitted_fields, **{c: dataclasses.replace(getattr(params, c), **kw) for c, kw in curves.items()}
    )
    coeffs = {
        **{k: float(v) for k, v in problem.coefficients.items()},
        **{s.key: values[s.quantity] for s in slots if s.kind == "coefficient"},
    }
    return FitResult(
        values, errors, rmse, per_trial, bound, predicted, fitted, coeffs, cost.numpy(), iterations, converged
    )
