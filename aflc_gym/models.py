"""Musculotendon models as pure tensor functions over (state, muscle, inputs).

Every model is a row of :data:`MODELS`: a tendon kind (a key of the step
table), a fiber damping β, a coupling (how activation couples to the active
force-length curve: the only thing the AFLC models change), and the rule by
which OpenSim 4.6 adapts the curves to that variant. Tensors are batched over
a leading muscle dimension N (or are scalars) and follow the dtype and device
of the inputs.

Normalised quantities: l̃ = l_M / l_opt, ṽ = v_M / (v_max l_opt),
l̃_T = l_T / l_s, forces over f_o (Millard et al. 2013).

The elastic-tendon step is implicit: BDF2 on fiber length, solved by a few
batched Newton iterations on the equilibrium residual

    R(l̃) = (a f_L(φ(l̃, a)) f_V(ṽ) + f_PE(l̃) + β ṽ) cos α − f_T(l̃_T),
    ṽ = (3 l̃ − 4 l̃ₙ + l̃ₙ₋₁) / (2 dt v_max).

It is L-stable, so the stiff relaxed-and-stretched case (eigenvalue ~
tendon stiffness × v_max / β, thousands per second) needs no sub-stepping,
and the same residual with β = 0 is the undamped equilibrium model (no
inverse force-velocity curve is needed: f_V is strictly increasing there).
``aflc-gym accuracy`` measures the choice against OpenSim.

A fixed number of Newton iterations is not always enough: where the fiber
velocity crosses the knee of f_V at isometric (a sudden change of activation
or MT velocity, or a long step), Newton overshoots from the predictor and can
cycle. So each entry iterates until its residual before the last update is
below ``NEWTON_TOLERANCE``, and what has not converged after
``MAX_NEWTON_ITERATIONS`` is solved on a bracket (:func:`muscle_step`).
"""

from __future__ import annotations

import dataclasses
import weakref
from dataclasses import dataclass
from typing import Callable, NamedTuple

import torch

from .curves import CurveBank, curve_bank, read_curves
from .params import MuscleParams

__all__ = [
    "MODELS",
    "Model",
    "Coupling",
    "MuscleState",
    "MuscleTensors",
    "StepOutput",
    "muscle_tensors",
    "active_force",
    "static_equilibrium",
    "at_rest",
    "muscle_step",
    "newton_step",
    "activation_step",
    "activation_steps",
    "pennation_and_tendon_length",
]

Tensor = torch.Tensor

#: Newton iterations every implicit step takes, from a linear predictor,
#: before its convergence test. On random ±4 mm trials against OpenSim
#: (``aflc-gym accuracy``), 2 fixed iterations gave the same 0.001-0.003 %
#: f_o RMS error as 3 or 4, and 1 gave ~0.01 %.
NEWTON_ITERATIONS = 2
#: Under random excitations or pulse trains, whose activation changes
#: faster than the predictor assumes, 2 iterations leave residuals above
#: NEWTON_TOLERANCE in 13-28 % of steps and 4 in ~0.01 %: the compiled
#: steps (:func:`newton_step`) take this many, and their environments
#: still unconverged run again eagerly.
COMPILED_NEWTON_ITERATIONS = 4
#: :func:`muscle_step` iterates while any entry is unconverged, up to this
#: many times, before it solves the rest on a bracket. An iteration of the
#: whole batch costs a few tensor operations; the bracket, on even one
#: entry, a subset of every tensor and ~6 rounds. With 4, a batch of
#: hundreds went to the bracket at nearly every physics step under a rate
#: PID's unfused pulse trains (each such entry needed 5-6 iterations where
#: its fiber velocity changed sign); with 8, at ~6 % of them, and stepping
#: was 1.5-2x faster (``agents/evaluate.py``'s stimulation batch; ~1.6x for
#: 1024 force envs under random actions; no slower at 64 or 8192).
MAX_NEWTON_ITERATIONS = 8
#: Newton has converged when the residual before its last update is below
#: this (units of f_o): the last update then leaves ~10 × its square, ~1e-5.
#: Entries still above it go to the bracketed solve: there Newton cycles
#: across the knee of f_V.
NEWTON_TOLERANCE = 1e-3


# --------------------------------------------------------------------------
# Couplings: where the active force-length curve is read, and what scales it
# --------------------------------------------------------------------------
#
# A coupling maps (l̃, activation) to (x, dx/dl̃, s, ds/dl̃): the active
# force-length term is s · f_L(x). None stands for dx = 1 and ds = 0, so
# that the plain Hill model costs no operation for them.


def _no_coupling(norm_fiber_length: Tensor, activation: Tensor, active_curve):
    """Millard: linear scaling, a f_L(l̃)."""
    return norm_fiber_length, None, activation, None


def _optimal_length_coupling(norm_fiber_length, activation, active_curve, gamma):
    """AFLC 1 (Lloyd & Besier 2003): l_opt(a) = l_opt (1 + γ (1 − a)); f_L is
    read at l_M / l_opt(a), so the whole curve moves right as a falls."""
    inv_scale = torch.reciprocal(1.0 + gamma * (1.0 - activation))
    return norm_fiber_length * inv_scale, inv_scale, activation, None


def _curve_coupling(norm_fiber_length, activation, active_curve, gamma, slack_shift_ratio):
    """AFLC 2: the active force-length curve reshaped for the activation.

    Its optimum moves as in AFLC 1, to 1 + γ (1 − a); its active slack length
    (the minimum active length l̃₀) moves by κ γ (1 − a), κ =
    ``slack_shift_ratio`` in [0, 1.6] (Huijing 1998: both shift to longer
    lengths at low rates, the slack length less, κ < 1; Rack & Westbury's
    data suggest the foot may move more, κ > 1), and stays at least 0.05
    below the optimum; the maximum active
    length l̃₃ stays. Each limb is stretched affinely between its moved end
    points, which for a Bezier curve is the same as redrawing it through the
    moved points (Bezier curves are affine invariant), so the transition point
    keeps its place relative to slack and optimum. Evaluated as a map of
    l̃ onto the reference curve: a few elementwise operations, no redraw.
    """
    x0, x3 = active_curve.min_active_norm_fiber_length, active_curve.max_active_norm_fiber_length
    shift = gamma * (1.0 - activation)
    optimum = 1.0 + shift
    slack = torch.minimum(x0 + slack_shift_ratio * shift, optimum - 0.05)
    ascending = (1.0 - x0) / (optimum - slack)
    descending = (x3 - 1.0) / (x3 - optimum)
    slope = torch.where(norm_fiber_length < optimum, ascending, descending)
    return 1.0 + (norm_fiber_length - optimum) * slope, slope, activation, None


def _calcium_binding(calcium, norm_fiber_length, q0, nu, k, c_eta, recruitment):
    """γ^ν of the free calcium γ: the part of Hatze's (ρ γ)^ν that does not
    depend on the fiber length (:func:`_calcium_coupling`); a muscle's ν
    applies to each of its groups."""
    grouped = calcium.dim() > norm_fiber_length.dim()
    return calcium ** (nu[..., None] if grouped and isinstance(nu, Tensor) and nu.dim() else nu)


def _calcium_coupling(norm_fiber_length, binding, active_curve, q0, nu, k, c_eta, recruitment):
    """Hatze (1977) as written by Rockenfeller et al. (2015): the active state
    q = (q₀ + (ρ γ)^ν) / (1 + (ρ γ)^ν), ρ = c η (k − 1) / (k − l̃) · l̃, of the
    free calcium γ (the ``activation`` input, in [0, 1]; ``binding`` is its
    γ^ν, :func:`_calcium_binding`). Calcium sensitivity rises with fiber
    length, so at low γ the force-length optimum moves to longer lengths
    while tetanic force (q → 1) is unchanged.

    ``recruitment`` is the fraction of fibers that the calcium drives (1: the
    whole muscle); the other fibers are taken as passive. Electrical
    stimulation excites only part of a muscle, at different times, and
    fatigued fibers make no force, so the stimulation task gives calcium
    per group of motor units, shape (N, G), and recruitment as each group's
    share of the muscle's fresh fibers, (N, G); the active state is their sum.
    """
    length = norm_fiber_length.clamp(max=k - 0.05)  # ρ is singular at l̃ = k
    beyond = k - length
    rho = c_eta * (k - 1.0) * length / beyond
    # d ln ρ / d l̃
    dlog_rho = k / (length * beyond)
    grouped = binding.dim() > norm_fiber_length.dim()
    lift = lambda t: t[..., None] if isinstance(t, Tensor) and t.dim() else t  # noqa: E731
    # With u = 1 / (1 + x), x = (ρ γ)^ν: each group's q = 1 − (1 − q₀) u and
    # dq/d ln ρ = ν (1 − q₀) u (1 − u), so the sums over groups are of w u and w u².
    u = torch.reciprocal(1.0 + lift(rho**nu) * (binding if grouped else lift(binding)))
    weight = recruitment if grouped else lift(recruitment)
    weighted = weight * u
    first, second = weighted.sum(-1), (weighted * u).sum(-1)
    fresh = 1.0 - q0
    q = (weight.sum(-1) if isinstance(weight, Tensor) else weight) - fresh * first
    dq = (first - second) * (nu * fresh * dlog_rho)
    return norm_fiber_length, None, q, torch.where(norm_fiber_length < k - 0.05, dq, 0.0)


@dataclass(frozen=True)
class Coupling:
    """How activation couples to force-length.

    ``at_length(norm_fiber_length, prepared, active_curve, **coefficients)``
    gives ``(x, dx, s, ds)``: the active force-length term is s · f_L(x),
    with x and s functions of l̃ (their slopes dx/dl̃ and ds/dl̃, None for 1
    and 0). ``prepared`` is ``prepare(activation, norm_fiber_length,
    **coefficients)``: what depends on the activation alone (the length
    gives only its shape), formed once per step, as a step's Newton
    iterations read one activation at many lengths (None: the activation
    itself). :meth:`fn` does both; :func:`active_force` evaluates it.
    ``coefficients`` maps each keyword to (default, valid range, meaning).
    """

    at_length: Callable
    coefficients: dict
    prepare: Callable | None = None

    def prepared(self, activation: Tensor, norm_fiber_length: Tensor, coeffs: dict) -> Tensor:
        return activation if self.prepare is None else self.prepare(activation, norm_fiber_length, **coeffs)

    def fn(self, norm_fiber_length: Tensor, activation: Tensor, active_curve, **coeffs):
        prepared = self.prepared(activation, norm_fiber_length, coeffs)
        return self.at_length(norm_fiber_length, prepared, active_curve, **coeffs)


NO_COUPLING = Coupling(_no_coupling, {})
# Coefficient ranges. They bound what the formulas can mean, not what data
# may ask for, so that a fit does not stop on a range:
# - AFLC 1 gamma <= 3: the optimum then sits at up to 4 l_opt (at a = 0).
#   Fibers are not measured that long (the default passive force is already
#   ~1.9 f_o at 2 l_opt), so no data could show a larger shift.
# - AFLC 2 gamma <= 0.8: this model keeps the maximum active length fixed
#   (1.81 l_opt for the default curve), and the optimum 1 + gamma must stay
#   below it.
# - slack_shift_ratio <= 1.6: the active slack length may move more than the
#   optimum (Rack & Westbury's data suggest so), as long as it stays below
#   it: x0 + kappa s < 1 + s for shifts s up to 0.8 needs kappa < 1 + (1 - x0)
#   / 0.8 = 1.69 for the default x0 = 0.4441. _curve_coupling also keeps the
#   ascending limb at least 0.05 wide for curves with a larger x0.
AFLC1_COUPLING = Coupling(
    _optimal_length_coupling,
    {"gamma": (0.15, (0.0, 3.0), "optimal fiber length shift per unit of (1 - a)")},
)
AFLC2_COUPLING = Coupling(
    _curve_coupling,
    {
        "gamma": (0.15, (0.0, 0.8), "optimal fiber length shift per unit of (1 - a)"),
        "slack_shift_ratio": (0.5, (0.0, 1.6), "active slack length shift as a fraction of the optimum's"),
    },
)
# Rockenfeller et al. (2015), Table 1: q0 = 0.005, nu = 3, k = 2.9,
# c = 1.37e-4 mol/l, eta = 5.27e4 l/mol (c * eta = 7.22).
CALCIUM_COUPLING = Coupling(
    _calcium_coupling,
    {
        "q0": (0.005, (0.0, 0.1), "resting active state"),
        "nu": (3.0, (1.0, 5.0), "Hill exponent of calcium binding"),
        "k": (2.9, (2.0, 5.0), "length dependence of calcium sensitivity"),
        "c_eta": (1.37e-4 * 5.27e4, (0.1, 100.0), "c * eta: maximal calcium sensitivity"),
        "recruitment": (1.0, (0.0, 1.0), "fraction of fibers the calcium drives (excited and not fatigued)"),
    },
    _calcium_binding,
)


# --------------------------------------------------------------------------
# Curves in use: OpenSim 4.6 adapts the curves to the model variant
# --------------------------------------------------------------------------


def _damped_curves(p: MuscleParams) -> MuscleParams:
    """OpenSim 4.6, damped or rigid-tendon variant: f_L falls to 0 at its ends
    and f_V is flat beyond ±v_max."""
    fv = dataclasses.replace(p.force_velocity, concentric_slope_at_vmax=0.0, eccentric_slope_at_vmax=0.0)
    return p.replace(
        active_force_length=dataclasses.replace(p.active_force_length, minimum_value=0.0), force_velocity=fv
    )


def _classic_curves(p: MuscleParams) -> MuscleParams:
    """OpenSim 4.6, undamped elastic variant ("classic Hill model"): f_L never
    below 0.1 and f_V strictly increasing (end slopes half the near-v_max
    slopes), so the equilibrium equation has a unique fiber velocity."""
    fv = p.force_velocity
    fv = dataclasses.replace(
        fv,
        concentric_slope_at_vmax=0.5 * fv.concentric_slope_near_vmax,
        eccentric_slope_at_vmax=0.5 * fv.eccentric_slope_near_vmax,
    )
    return p.replace(
        active_force_length=dataclasses.replace(p.active_force_length, minimum_value=0.1), force_velocity=fv
    )


@dataclass(frozen=True)
class Model:
    """One musculotendon model: a row of :data:`MODELS`."""

    name: str
    tendon: str  # key of _STEPS
    fiber_damping: float  # β, dimensionless
    coupling: Coupling
    curves_in_use: Callable[[MuscleParams], MuscleParams]
    description: str


MODELS: dict[str, Model] = {
    m.name: m
    for m in [
        Model(
            "millard",
            "elastic",
            0.1,
            NO_COUPLING,
            _damped_curves,
            "Millard 2012 damped equilibrium model, β = 0.1 (the paper's common Hill-type model)",
        ),
        Model(
            "millard-equilibrium",
            "elastic",
            0.0,
            NO_COUPLING,
            _classic_curves,
            "Millard 2012 equilibrium model, undamped; activation ≥ minimum_activation",
        ),
        Model("millard-rigid", "rigid", 0.0, NO_COUPLING, _damped_curves, "Millard 2012 rigid-tendon model"),
        Model(
            "aflc1",
            "elastic",
            0.1,
            AFLC1_COUPLING,
            _damped_curves,
            "AFLC 1: damped Millard with optimal fiber length coupled to activation",
        ),
        Model(
            "aflc2",
            "elastic",
            0.1,
            AFLC2_COUPLING,
            _damped_curves,
            "AFLC 2: damped Millard with the active force-length curve reshaped per activation",
        ),
        Model(
            "hatze",
            "elastic",
            0.1,
            CALCIUM_COUPLING,
            _damped_curves,
            "damped Millard dynamics with Hatze's length-dependent calcium sensitivity; "
            "its activation input is the free calcium concentration (the benchmark's virtual soleus)",
        ),
    ]
}


def get_model(name: str) -> Model:
    if not isinstance(name, str) or name not in MODELS:
        from .vexat import NAMES  # here: vexat imports this module

        raise ValueError(
            f"unknown model {name!r}; valid models are {', '.join(MODELS)} (and {', '.join(NAMES)} for "
            "simulate, equilibrium, inverse_activation, fit and the force-tracking environments)"
        )
    return MODELS[name]


# --------------------------------------------------------------------------
# Tensors of one batch of muscles
# --------------------------------------------------------------------------


class MuscleTensors(NamedTuple):
    """A batch's parameters as tensors, with what the step derives from them."""

    max_isometric_force: Tensor  # N
    optimal_fiber_length: Tensor  # m
    tendon_slack_length: Tensor  # m
    sin_pennation_at_optimal: Tensor  # 1: fiber width h / l_opt
    max_contraction_velocity: Tensor  # l_opt/s
    min_norm_fiber_length: Tensor  # 1
    activation_time_constant: Tensor  # s
    deactivation_time_constant: Tensor  # s
    minimum_activation: Tensor  # 1
    max_fiber_velocity: Tensor  # m/s: v_max l_opt
    neg_sin_sq: Tensor  # -sin² α_opt: (l̃ cos α)² = l̃² - sin² α_opt
    neg_fiber_over_tendon: Tensor  # -l_opt / l_s: d l̃_T / d(l̃ cos α)
    inv_tendon_slack_length: Tensor  # 1/m
    neg_half_inv_vmax: Tensor  # -1 / (2 v_max), s/l_opt: BDF2's velocity scale, times dt
    curves: MuscleParams  # the curves in use (numeric fields unused)
    bank: CurveBank  # their tables, read together: active force-length, force-velocity, passive, tendon


#: The fields of :class:`MuscleTensors` that are not per-muscle tensors.
_SHARED_FIELDS = ("curves", "bank")

#: Each parameter set's curves in use, per model rule (params are frozen):
#: the same objects at every reset let a compiled single env
#: (:class:`~aflc_gym.exported.Exported`) match its arguments by identity.
_CURVES_IN_USE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def muscle_tensors(params: MuscleParams, model: Model, dtype, device) -> MuscleTensors:
    """Convert ``params`` to tensors of ``dtype`` on ``device`` for ``model``."""
    t = {n: torch.as_tensor(getattr(params, n), dtype=dtype, device=device) for n in params.numeric_fields()}
    sin_opt = torch.sin(t["pennation_angle"])
    rules = _CURVES_IN_USE.setdefault(params, {})
    if model.curves_in_use not in rules:
        rules[model.curves_in_use] = model.curves_in_use(params)
    curves = rules[model.curves_in_use]
    # Built here, outside any compiled code: building one inside a compiled
    # scan mutates the cache, which the scan refuses.
    bank = curve_bank([getattr(curves, name) for name in MuscleParams._CURVES], t["max_isometric_force"].device, dtype)
    # OpenSim: the fiber may not be shorter than the active curve's minimum
    # active length, nor so short that pennation exceeds its maximum.
    min_len = torch.clamp_min(
        sin_opt / torch.sin(t["maximum_pennation_angle"]), curves.active_force_length.min_active_norm_fiber_length
    )
    lopt, ls, vmax = t["optimal_fiber_length"], t["tendon_slack_length"], t["max_contraction_velocity"]
    return MuscleTensors(
        t["max_isometric_force"],
        lopt,
        ls,
        sin_opt,
        vmax,
        min_len,
        t["activation_time_constant"],
        t["deactivation_time_constant"],
        t["minimum_activation"],
        vmax * lopt,
        -sin_opt * sin_opt,
        -lopt / ls,
        1.0 / ls,
        -0.5 / vmax,
        curves,
        bank,
    )


class MuscleState(NamedTuple):
    """State between steps (SI units)."""

    fiber_length: Tensor  # m, at the current time
    fiber_length_step: Tensor  # m, change of fiber length over the last step (BDF2 history)


class StepOutput(NamedTuple):
    """What a step reports; pennation and tendon length follow from these
    (:func:`pennation_and_tendon_length`), outside the hot loop."""

    force: Tensor  # tendon force, N
    fiber_length: Tensor  # m
    fiber_velocity: Tensor  # m/s, positive lengthening
    # Newton ended above NEWTON_TOLERANCE here (muscle_step has then solved
    # the step on a bracket; after newton_step, the caller must): bool from
    # muscle_step, 1.0 or 0.0 in the inputs' dtype from newton_step.
    unconverged: Tensor


def active_force(
    norm_fiber_length: Tensor, activation: Tensor, m: MuscleTensors, model: Model, coeffs
) -> tuple[Tensor, Tensor]:
    """The active force-length term of ``model`` (units of f_o) as it couples
    activation, and its derivative with respect to the normalised fiber length."""
    x, dx, scale, dscale = model.coupling.fn(norm_fiber_length, activation, m.curves.active_force_length, **coeffs)
    fl, dfl = m.curves.active_force_length.value_and_slope(x)
    slope = scale * dfl * (1.0 if dx is None else dx)
    return scale * fl, slope if dscale is None else slope + dscale * fl


class _Eval(NamedTuple):
    """The residual of an elastic step at a fiber length increment, with what the step reports from it."""

    r: Tensor  # fiber force along the tendon minus tendon force, units of f_o
    dr: Tensor  # d r / d d
    tendon_force: Tensor  # units of f_o
    tendon_slope: Tensor  # d tendon_force / d d
    through_velocity: Tensor  # the part of dr that comes through the fiber velocity


class _Step(NamedTuple):
    """The BDF2 residual of one elastic step as a function of the fiber
    length increment d = l̃ − l̃ₙ: Newton runs on d, not on l̃, so that BDF2's
    velocity (3 d − dₙ) / (2 dt v_max) is formed from small numbers at full
    relative precision instead of a difference of three nearly equal lengths
    (which costs ~1e-4 f_o in float32). Every field that depends only on
    the step, not on d, is formed once, before the iterations."""

    ln: Tensor  # l̃ₙ
    last: Tensor  # dₙ
    v0: Tensor  # -dₙ / (2 dt v_max): ṽ = v0 + v1 d
    v1: Tensor  # 3 / (2 dt v_max)
    low: Tensor  # the smallest d: the fiber at its minimum length
    tendon0: Tensor  # l_MT / l_s: l̃_T = tendon0 − (l_opt / l_s) l̃ cos α
    mt_length: Tensor  # m
    activation: Tensor  # as the coupling prepares it (Coupling.prepared)
    m: MuscleTensors
    model: Model
    coeffs: dict

    def evaluate(self, d) -> _Eval:
        m, model = self.m, self.model
        norm = self.ln + d
        along = torch.addcmul(m.neg_sin_sq, norm, norm).sqrt()  # l̃ cos α
        velocity = torch.addcmul(self.v0, d, self.v1)
        tendon = torch.addcmul(self.tendon0, along, m.neg_fiber_over_tendon)
        x, dx, scale, dscale = model.coupling.at_length(
            norm, self.activation, m.curves.active_force_length, **self.coeffs
        )
        (fl, fv, fpe, ft), (dfl, dfv, dfpe, dft) = read_curves(m.bank, (x, velocity, norm, tendon))
        active = scale * fl
        dactive = scale * dfl if dx is None else scale * dfl * dx
        if dscale is not None:
            dactive = torch.addcmul(dactive, dscale, fl)
        fiber = torch.addcmul(fpe, active, fv)
        per_velocity = active * dfv  # d fiber / d ṽ
        if model.fiber_damping:
            fiber = fiber.add(velocity, alpha=model.fiber_damping)
            per_velocity = per_velocity.add(model.fiber_damping)
        cos = along / norm
        through_velocity = per_velocity * self.v1 * cos
        neg_dcos = m.neg_sin_sq / (norm * along * norm)  # d cos α / d l̃ = sin² α_opt / (l̃² · l̃ cos α)
        tendon_slope = dft * m.neg_fiber_over_tendon / cos  # d l̃_T / d l̃ = -(l_opt / l_s) / cos α
        dr = (
            torch.addcmul(
                torch.addcmul(through_velocity, torch.addcmul(dfpe, dactive, fv), cos), fiber, neg_dcos, value=-1.0
            )
            - tendon_slope
        )
        return _Eval(fiber * cos - ft, dr, ft, tendon_slope, through_velocity)

    def residual(self, d) -> tuple[Tensor, Tensor]:
        """The residual and its derivative in d."""
        e = self.evaluate(d)
        return e.r, e.dr

    def update(self, d, e: _Eval) -> tuple[Tensor, Tensor]:
        """The Newton update from ``d``, kept above ``low``, and the tendon
        force there to first order in the update (its error, ~½ f_T'' Δd²,
        is ~1e-7 f_o where Newton has converged), never below zero (the
        first order would cross it at a tendon going slack)."""
        new = torch.maximum(d - e.r / e.dr, self.low)
        return new, torch.addcmul(e.tendon_force, e.tendon_slope, new - d).clamp_min(0.0)

    def output(self, d, tendon_force, unconverged) -> tuple[MuscleState, StepOutput]:
        m = self.m
        lopt = m.optimal_fiber_length
        fiber_length = (self.ln + d) * lopt
        velocity = torch.addcmul(self.v0, d, self.v1) * m.max_fiber_velocity
        return (
            MuscleState(fiber_length, d * lopt),
            StepOutput(tendon_force * m.max_isometric_force, fiber_length, velocity, unconverged),
        )

    def subset(self, pick: Callable) -> "_Step":
        """The step of part of the batch, each per-entry tensor taken by ``pick``."""
        m, coeffs = _subset(self.m, self.coeffs, pick)
        return self._replace(**{f: pick(getattr(self, f)) for f in self._fields[:8]}, m=m, coeffs=coeffs)


def _elastic(state: MuscleState, mt_length, activation, dt, m: MuscleTensors, model: Model, coeffs) -> _Step:
    lopt = m.optimal_fiber_length
    ln = state.fiber_length / lopt
    last = state.fiber_length_step / lopt
    scale = m.neg_half_inv_vmax / dt  # -1 / (2 dt v_max)
    return _Step(
        ln,
        last,
        last * scale,
        scale * -3.0,
        m.min_norm_fiber_length - ln,
        mt_length * m.inv_tendon_slack_length,
        mt_length,
        model.coupling.prepared(activation, ln, coeffs),
        m,
        model,
        coeffs,
    )


def _at_rest(mt_length, activation, m: MuscleTensors, model: Model, coeffs) -> _Step:
    """The residual of the fiber at rest (ṽ = 0) as a :class:`_Step` whose increment d is l̃ itself."""
    zero = torch.zeros_like(mt_length)
    return _Step(
        zero,
        zero,
        zero,
        zero,
        m.min_norm_fiber_length * torch.ones_like(mt_length),
        mt_length * m.inv_tendon_slack_length,
        mt_length,
        model.coupling.prepared(activation, mt_length, coeffs),
        m,
        model,
        coeffs,
    )


#: Entries at least that :func:`_increasing_root` drops from the batch it
#: iterates when it narrows it: a narrowed copy of the batch costs about
#: one evaluation of ~1000 entries (measured: 0.4 ms against 0.33 µs an
#: entry per evaluation, on a 2-core CPU), so fewer are not worth it.
NARROW_MIN = 512


def _increasing_root(residual, x, a, b, ra, done, converged, narrow=None):
    """Root of an increasing ``residual(x) -> (r, dr)`` on the bracket [a, b]
    (``ra`` = r(a) < 0 <= r(b)), from ``x``, where ``done`` is false.

    Newton on the bracket, falling back to Illinois false position where
    Newton leaves the bracket, or neither halves it nor takes a step half
    the last one (the test of Numerical Recipes' ``rtsafe``): robust from
    any start, and quadratic from a near one.
    Bisection as the fallback took ~45 rounds where a root sits near a
    bracket end or the residual is flat (tendon and fiber both near zero
    force); Illinois converges superlinearly there. Run it without
    autograd: differentiating through the rounds is costly, and a fallback
    branch's inf/NaN (0 · inf in the chain rule) poisons gradients even where
    the branch is not taken. ``converged(r, a, b)`` says which entries are
    solved.

    ``narrow(mask)``, where given, is the residual of the entries of the
    batch under ``mask`` (a bool tensor of its shape): once at most half of
    the entries iterated are open (and at least :data:`NARROW_MIN` solved),
    the open ones go on alone. A few entries near a flat residual take
    three times the rounds of the rest; each entry's rounds are its own,
    so its root is the same. ``converged`` is then elementwise in its
    arguments.
    """
    a, b = a.clone(), b.clone()
    rb = torch.ones_like(ra)
    moved = torch.zeros_like(ra)  # the end the last round replaced: -1 a, +1 b
    last_step = torch.full_like(ra, torch.inf)
    roots, iterated = None, None  # every entry's x, and the entries iterated, once narrowed
    for _ in range(60):
        r, dr = residual(x)
        done = done | converged(r, a, b)
        open_ = ~done
        count = int(open_.sum())
        if not count:
            break
        if narrow is not None and 2 * count <= open_.numel() and open_.numel() - count >= NARROW_MIN:
            if roots is None:
                roots, iterated = x.clone(), open_
            else:
                roots[iterated] = x
                inner = torch.zeros_like(iterated)
                inner[iterated] = open_
                iterated = inner
            residual = narrow(iterated)
            x, a, b, ra, rb, moved, last_step, r, dr, done = (
                t[open_] for t in (x, a, b, ra, rb, moved, last_step, r, dr, done)
            )
        below = r < 0
        width = b - a
        a, ra = torch.where(below, x, a), torch.where(below, r, ra)
        b, rb = torch.where(below, b, x), torch.where(below, rb, r)
        # Illinois: an end kept twice running has its residual halved, so
        # false position cannot stall on it.
        rb = torch.where(below & (moved < 0), 0.5 * rb, rb)
        ra = torch.where(~below & (moved > 0), 0.5 * ra, ra)
        moved = torch.where(below, -1.0, 1.0)
        newton = x - r / dr
        secant = (a * rb - b * ra) / (rb - ra)
        inside = lambda t: (t > a) & (t < b) & torch.isfinite(t)  # noqa: E731
        # Newton can cycle inside the bracket across a knee of the residual
        # (f_V at isometric): where the last round neither halved the bracket
        # nor took a step twice this one's (Newton converging from one side,
        # as it does from a good start), false position takes the round.
        newton_ok = inside(newton) & ((b - a <= 0.5 * width) | (2.0 * (newton - x).abs() <= last_step))
        step = torch.where(newton_ok, newton, torch.where(inside(secant), secant, 0.5 * (a + b)))
        last_step = (step - x).abs()
        x = torch.where(done, x, step)
    if roots is None:
        return x
    roots[iterated] = x
    return roots


def _implicit(p: _Step, d: Tensor, fixed: Tensor | None = None) -> tuple[Tensor, _Eval]:
    """``d``, a root of ``p``'s residual found without autograd, with the
    gradient of the implicit function theorem, dd/dθ = −(∂r/∂θ)/(∂r/∂d),
    and the residual's evaluation there (with autograd). Its value is
    ``d`` itself, so that results do not depend on whether gradients are
    taken. Where ``fixed`` (the fiber held at its minimum length), d is
    ``p.low``, with its gradient."""
    e = p.evaluate(d)
    dr = e.dr.detach()
    solved = d + (e.r.detach() - e.r) / torch.where(dr == 0, torch.ones_like(dr), dr)
    return solved if fixed is None else torch.where(fixed, p.low, solved), e


def static_equilibrium(mt_length: Tensor, activation: Tensor, m: MuscleTensors, model: Model, coeffs) -> MuscleState:
    """Fiber length at rest (ṽ = 0) where fiber and tendon forces balance, as
    OpenSim's ``equilibrateMuscles`` for a musculotendon at rest."""
    lopt = m.optimal_fiber_length
    if model.tendon == "rigid":
        norm = _rigid_norm_length(mt_length, m)
        return MuscleState(norm * lopt, torch.zeros_like(norm))
    p = _at_rest(mt_length, activation, m, model, coeffs)
    # Tendon exactly slack: the residual is >= 0 there.
    hi = _rigid_norm_length(mt_length, m)
    eps = torch.finfo(mt_length.dtype).eps
    with torch.no_grad():
        r_lo = p.evaluate(p.low).r
        at_slack = r_lo >= 0
        # Newton from the slack tendon (where its stiffness is zero) took 4
        # rounds before any entry converged; the tendon stretched as far as the
        # fiber's force there would stretch it is a far nearer start.
        stretched = m.curves.tendon_force_length.approximate_inverse(p.evaluate(hi).r.clamp_min(0.0))
        along = (stretched - p.tendon0) / m.neg_fiber_over_tendon
        start = torch.addcmul(-m.neg_sin_sq, along, along).sqrt()
        start = torch.where(torch.isfinite(start), torch.minimum(torch.maximum(start, p.low), hi), hi)
        norm = _increasing_root(
            p.residual,
            start,
            p.low,
            hi,
            r_lo,
            at_slack,
            lambda r, a, b: (r.abs() <= 1e-14) | (b - a <= max(1e-13, 4 * eps) * b),
            lambda mask: p.subset(lambda t: _select(t, mask)).residual,
        )
        norm = torch.where(at_slack, p.low, norm)
    if torch.is_grad_enabled():
        norm = _implicit(p, norm, at_slack)[0]
    return MuscleState(norm * lopt, torch.zeros_like(norm))


def at_rest(
    mt_length: Tensor, activation: Tensor, m: MuscleTensors, model: Model, coeffs
) -> tuple[MuscleState, StepOutput]:
    """Static equilibrium and what a step reports there (tendon force, N).

    From equilibrium, a step at the same MT length has zero velocity and zero
    residual, so its output is the equilibrium's own force."""
    state = static_equilibrium(mt_length, activation, m, model, coeffs)
    _, out = muscle_step(state, mt_length, torch.zeros_like(mt_length), activation, 1e-3, m, model, coeffs)
    return state, out


def _rigid_norm_length(mt_length, m: MuscleTensors):
    along = (mt_length - m.tendon_slack_length).clamp_min(0.0) / m.optimal_fiber_length
    return torch.sqrt(along * along + m.sin_pennation_at_optimal**2).clamp_min(m.min_norm_fiber_length)


def _newton(p: _Step, iterations: int, adaptive: bool) -> tuple[Tensor, Tensor, Tensor]:
    """``iterations`` Newton updates from the linear predictor, or fewer if
    ``adaptive`` and every entry has converged: the increment, the tendon
    force there (units of f_o), and the entries still unconverged. An entry
    stops once converged, so that its result does not depend on the rest of
    the batch."""
    d = torch.maximum(p.last, p.low)
    active: Tensor | None = None
    for k in range(iterations):
        e = p.evaluate(d)
        new, new_force = p.update(d, e)
        if active is None:
            d, force = new, new_force
        else:
            d, force = torch.where(active, new, d), torch.where(active, new_force, force)
        if k + 1 >= NEWTON_ITERATIONS:
            going = (e.r.abs() <= NEWTON_TOLERANCE).logical_not_()  # NaN goes on
            active = going if active is None else active & going
            if adaptive and not bool(active.any()):
                break
    assert active is not None, "iterations must be at least NEWTON_ITERATIONS"
    return d, force, active


def _bracketed(p: _Step, d: Tensor, force: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
    """Solve the entries ``mask`` of an elastic step on the bracket from the
    minimum fiber length to the length at which the tendon is slack and the
    fiber is not shortening (there the residual is >= 0), from Newton's
    last iterate ``d``; without autograd. Returns ``d`` and ``force`` with
    those entries solved."""
    pick = lambda t: _select(t, mask)  # noqa: E731
    sub = p.subset(pick)
    eps = torch.finfo(sub.ln.dtype).eps
    hi = torch.maximum(_rigid_norm_length(sub.mt_length, sub.m) - sub.ln, sub.last / 3.0)
    r_low = sub.evaluate(sub.low).r
    at_min = r_low >= 0
    newton = pick(d)
    # From Newton's last iterate: the root is usually near.
    start = torch.where(torch.isfinite(newton), torch.minimum(torch.maximum(newton, sub.low), hi), hi)
    solved = _increasing_root(
        sub.residual,
        start,
        sub.low,
        hi,
        r_low,
        at_min,
        lambda r, a, b: (r.abs() <= NEWTON_TOLERANCE**2) | (b - a <= 4 * eps * sub.ln),
    )
    # One Newton update from there squares the residual (to ~1e-11 f_o).
    solved = torch.where(at_min, sub.low, solved)
    new, new_force = sub.update(solved, sub.evaluate(solved))
    new = torch.where(at_min, sub.low, new)

    def put(full, part):
        full = full.clone()
        full[mask] = part
        return full

    return put(d, new), put(force, new_force)


def _select(t, mask: Tensor):
    """The entries of ``t`` under ``mask``: ``t`` broadcast over the mask's
    shape (with trailing dimensions of its own, such as calcium per group),
    or a scalar, which every entry shares."""
    if not isinstance(t, Tensor) or t.dim() == 0:
        return t
    if t.dim() < mask.dim():
        t = torch.broadcast_to(t, mask.shape)
    return t.expand(*mask.shape, *t.shape[mask.dim() :])[mask]


def _subset(m: MuscleTensors, coeffs: dict, pick: Callable) -> tuple[MuscleTensors, dict]:
    """The muscle tensors and coupling coefficients of part of the batch,
    each tensor taken by ``pick``."""
    return (
        m._replace(**{f: pick(getattr(m, f)) for f in m._fields if f not in _SHARED_FIELDS}),
        {k: pick(v) for k, v in coeffs.items()},
    )


def _at_steps(coeffs: dict, per_step: dict, index) -> dict:
    """The coupling coefficients of the steps ``index`` (a step, a slice of
    steps, or rows and muscles): ``coeffs``'s constant ones, and those of
    ``per_step`` ((T, N, ...), changing from step to step) indexed there."""
    return {**coeffs, **{k: v[index] for k, v in per_step.items()}}


def _rigid_step(state: MuscleState, mt_length, mt_velocity, activation, dt, m: MuscleTensors, model: Model, coeffs):
    """The fiber length follows from the MT length: nothing to iterate."""
    lopt = m.optimal_fiber_length
    norm = _rigid_norm_length(mt_length, m)
    cos = torch.addcmul(m.neg_sin_sq, norm, norm).sqrt() / norm
    at_min = norm <= m.min_norm_fiber_length
    velocity = mt_velocity * cos
    # At the minimum length the fiber may not shorten further.
    velocity = torch.where(at_min, velocity.clamp_min(0.0), velocity)
    x, _, scale, _ = model.coupling.fn(norm, activation, m.curves.active_force_length, **coeffs)
    (fl, fv, fpe, _), _ = read_curves(m.bank, (x, velocity / m.max_fiber_velocity, norm, norm))
    fiber = torch.addcmul(fpe, scale * fl, fv)
    force = (fiber * cos).clamp_min(0.0) * m.max_isometric_force
    return (
        MuscleState(norm * lopt, norm * lopt - state.fiber_length),
        StepOutput(force, norm * lopt, velocity, torch.zeros_like(at_min)),
    )


def pennation_and_tendon_length(fiber_length: Tensor, mt_length: Tensor, m: MuscleTensors) -> tuple[Tensor, Tensor]:
    """Pennation angle (rad) and tendon length (m) of a fiber length (m).

    For the rigid tendon this is l_s, or less (a slack tendon) when the fiber
    is held at its minimum length."""
    sin = m.sin_pennation_at_optimal * m.optimal_fiber_length / fiber_length
    return torch.asin(sin), mt_length - fiber_length * torch.sqrt(1.0 - sin * sin)


def newton_step(
    state: MuscleState,
    mt_length: Tensor,
    mt_velocity: Tensor | None,
    activation: Tensor,
    dt: float,
    m: MuscleTensors,
    model: Model,
    coeffs: dict,
    iterations: int = COMPILED_NEWTON_ITERATIONS,
) -> tuple[MuscleState, StepOutput]:
    """One step of ``dt`` s with all ``iterations`` Newton iterations (at
    least ``NEWTON_ITERATIONS``) and no branch on the data, for torch.compile;
    ``out.unconverged`` flags the entries to solve again with
    :func:`muscle_step`, as 1.0 (0.0 where converged) in the inputs' dtype:
    a compiled CPU kernel stores a vector of bools lane by lane, in a loop
    over 64 lanes per 16 muscles. Arguments as :func:`muscle_step`."""
    if model.tendon == "rigid":
        new, out = _rigid_step(state, mt_length, mt_velocity, activation, dt, m, model, coeffs)
        return new, out._replace(unconverged=out.unconverged.to(mt_length.dtype))
    p = _elastic(state, mt_length, activation, dt, m, model, coeffs)
    d, force, active = _newton(p, iterations, False)
    return p.output(d, force, active.to(mt_length.dtype))


def muscle_step(
    state: MuscleState,
    mt_length: Tensor,
    mt_velocity: Tensor | None,
    activation: Tensor,
    dt: float,
    m: MuscleTensors,
    model: Model,
    coeffs: dict,
) -> tuple[MuscleState, StepOutput]:
    """Advance one batch of muscles by ``dt`` seconds.

    ``mt_length`` (m), ``mt_velocity`` (m/s, read by the rigid tendon alone)
    and ``activation`` (in [minimum_activation, 1]) are the inputs at the
    end of the step. The elastic step's force balance holds to ~1e-5 f_o:
    Newton, ``NEWTON_ITERATIONS`` times and on while any entry needs it, up
    to ``MAX_NEWTON_ITERATIONS``, then a bracketed solve where it has not
    converged. The iterations run without autograd; where grad mode is on,
    the solution carries the gradient of the implicit function theorem
    (exact for the solved step, and one residual's worth of graph).
    """
    if model.tendon == "rigid":
        return _rigid_step(state, mt_length, mt_velocity, activation, dt, m, model, coeffs)
    p = _elastic(state, mt_length, activation, dt, m, model, coeffs)
    differentiable = torch.is_grad_enabled()
    with torch.no_grad():
        d, force, active = _newton(p, MAX_NEWTON_ITERATIONS, True)
        unconverged = bool(active.any())
        if unconverged:
            d, force = _bracketed(p, d, force, active)
    if differentiable:
        d, e = _implicit(p, d, d <= p.low)
        # The force keeps its value; its gradient is the tendon force's at d.
        force = force + (e.tendon_force - e.tendon_force.detach()) + e.tendon_slope.detach() * (d - d.detach())
    return p.output(d, force, active if unconverged else torch.zeros_like(active))


def activation_step(activation: Tensor, excitation: Tensor, dt: float, m: MuscleTensors) -> Tensor:
    """OpenSim 4.6 Millard activation dynamics over one step of ``dt`` s,
    ``excitation`` its mean over the step (:func:`activation_steps`)."""
    return activation_steps(activation, excitation, dt, m, 1)[0]


#: Newton iterations of :func:`activation_steps`' rising branch: from its
#: start, 3 reach ~5e-11 of the exact activation over a whole 10 ms control
#: step (2: ~1e-5).
ACTIVATION_NEWTON_ITERATIONS = 3


def activation_steps(activation: Tensor, excitation: Tensor, dt: float, m: MuscleTensors, steps: int) -> Tensor:
    """OpenSim 4.6 Millard activation dynamics, ``excitation`` u held for
    ``steps`` steps of ``dt`` s: the activation at the end of each, (steps, N).

    u and a are clamped to [a_min, 1]; da/dt = (u − a)/τ, τ = τ_act (0.5 +
    1.5 a) while u > a, τ_deact / (0.5 + 1.5 a) otherwise. a relaxes
    towards u and does not cross it, so each branch holds over the whole
    interval and is solved exactly at every step's end at once (a few
    operations on (steps, N), not a dozen per step). With s = u + 1/3 and
    the gap g = u − a(0):

    - falling (g ≤ 0): da/dt = −(1.5/τ_deact)(a − u)(a + 1/3) is logistic,
      a(t) = u − s g E / (s − g + g E), E = exp(−1.5 s t / τ_deact);
    - rising: separating the variables, s ln(d/g) − (d − g) = −t / (1.5 τ_act)
      for d = u − a(t), solved for y = ln(d/g) by Newton (its residual is
      concave and increasing in y), started from τ frozen at the midpoint of
      the exponential estimate (:data:`ACTIVATION_NEWTON_ITERATIONS`).

    Both branches are finite for every input, so gradients through the
    selection are too.
    """
    u = torch.maximum(excitation.clamp(max=1.0), m.minimum_activation)
    a = torch.maximum(activation.clamp(max=1.0), m.minimum_activation)
    s = u + 1.0 / 3.0
    gap = u - a
    t = torch.arange(1, steps + 1, dtype=u.dtype, device=u.device)[:, None] * dt  # s, each step's end
    ge = gap * torch.exp(t * (s * (-1.5 / m.deactivation_time_constant)))
    falling = u - s * ge / (a + 1.0 / 3.0 + ge)  # s − g = a(0) + 1/3
    elapsed = t / (1.5 * m.activation_time_constant)
    y = -elapsed / (s - gap * torch.exp(elapsed / (-2.0 * s)))
    rest = gap + elapsed
    for _ in range(ACTIVATION_NEWTON_ITERATIONS):
        d = gap * torch.exp(y)
        y = torch.addcdiv(y, torch.addcmul(rest - d, s, y), s - d, value=-1.0)
    rising = u - gap * torch.exp(y)
    return torch.where(gap > 0, rising, falling)
