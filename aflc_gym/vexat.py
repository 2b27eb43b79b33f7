"""VEXAT: the three-filament muscle model of Millard, Franklin & Herzog (2024), batched.

Millard, M., Franklin, D. W. & Herzog, W. (2024). A three filament
mechanistic model of musculotendon force and impedance. eLife 12:RP88344,
doi:10.7554/eLife.88344.3. Reference code (MIT; a few OpenSim-derived files
Apache-2.0): github.com/mjhmilla/Millard2023VexatMuscle, branch ``elife2023``,
doi:10.5281/zenodo.15551209. Written here from the equations (no code
copied), as ``VEXAT-NOTES.md`` of the project specifies them.

A half-sarcomere stands for the fibre. Its crossbridges are one lumped
spring-damper (XE), scaled by the attached fraction a·f_L, whose attachment
point slides on actin so that the XE force tracks the Hill force a·f_L·f_V
over a time constant τ; titin is two nonlinear springs in series whose
joint (in the PEVK segment) binds to actin through an activation-gated
damper; the extracellular matrix is a parallel spring; the tendon a
Kelvin-Voigt element. The fibre velocity enters the force balance only
linearly, so it has a closed form: no inner solve, and no singularity at
zero activation.

State, per muscle, normalised (lengths by the optimal fibre length l_opt,
forces by f_o, time in s):

- elastic tendon, ``(N, 4)``: fibre length l̃ (1), sliding velocity of
  the XE's attachment on actin ṽ_aH (1/s, half-sarcomere), XE strain
  l̃_x (half-sarcomere), proximal titin segment length l̃_1;
- rigid tendon, ``(N, 3)``: the last three (the fibre length follows the
  path).

The reference's state ``[lce, dlaH, laH, l1H]`` maps to it by l̃ = lce/l_opt,
ṽ_aH = dlaH/l_opt, l̃_x = lce/(2 l_opt) − L̃_mH − laH/l_opt, l̃_1 = l1H/l_opt:
the XE strain (~0.02) is stored, not laH (~0.15), so that it is not formed
by cancellation in float32.

Where this module departs from the reference, and why, is said at each
curve (:meth:`VexatParams.curves`) and in ``docs/models.md``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass, fields
from typing import NamedTuple

import numpy as np
import torch

from .curves import (
    ActiveForceLengthCurve,
    CurveBank,
    FiberForceLengthCurve,
    ForceVelocityCurve,
    TendonForceLengthCurve,
    curve_bank,
    read_curvature,
    read_curves,
)
from .params import JsonFile, MuscleParams, _reference_mt_length, check_fields
from .simulation import Trajectory, _as_tensor, _needs_grad, as_seconds

#: The fields that set a muscle's reference length.
_LENGTH_FIELDS = ("optimal_fiber_length", "pennation_angle", "tendon_slack_length")

__all__ = [
    "VexatParams",
    "VexatOutput",
    "VexatPower",
    "derivative",
    "jacobian",
    "stored_energy",
    "integrate",
    "equilibrium",
    "inverse_activation",
    "simulate",
    "TENDONS",
    "NAMES",
    "PRESETS",
]

TENDONS = ("elastic", "rigid")
#: The family's model names, by tendon (as :func:`aflc_gym.fit.fit` takes them).
NAMES = {"vexat": "elastic", "vexat-rigid": "rigid"}

#: Fitted parameter sets, as keywords of :meth:`VexatParams.cat_soleus`:
#:
#: - ``"fitted"``: fitted through simulation to REAL cat-soleus data, as the
#:   reference fits its own (``aflc-gym fit-vexat`` makes it; a fit to these
#:   data): the crossbridge stiffness and damping to Kirsch, Boskov & Rymer
#:   1994 Fig. 12 at one force, then the titin-actin bond (the PEVK bond point
#:   Q and its damping at full activation) to Herzog & Leonard 2002 Fig. 7B's
#:   9 mm stretch, to the force above the isometric one.
PRESETS: dict[str, dict[str, float]] = {
    "fitted": {
        "crossbridge_stiffness": 48.74,
        "crossbridge_damping": 0.3757,
        "titin_bond_point": 0.25,
        "active_bond_damping": 50.27,
    }
}

# Filament geometry of the cat soleus, as fractions of l_opt (a sarcomere of
# 2.425 µm at the optimum; VEXAT-NOTES §3.1, derived there from the active
# force-length key points [1.27, 1.70, 2.34, 2.51, 3.94] µm).
_SARCOMERE_UM = 2.425
_KEY_POINTS_UM = (1.27, 1.70, 2.34, 2.51, 3.94)
#: Actin length (Z-line to its tip), half-myosin length and the rigid
#: Z-line-to-T12 part of titin.
ACTIN, HALF_MYOSIN, T12 = 0.4619, 0.3299, 0.1 / _SARCOMERE_UM
# Contour lengths of the cat titin segments (IgP, PEVK, free IgD), l_opt.
_IGP, _PEVK, _IGD = 0.624, 0.303, 0.202


def _concentric_curviness(curve: ForceVelocityCurve, at: float, value: float) -> ForceVelocityCurve:
    """``curve`` with the concentric curviness that puts f_V(at) at ``value`` (bisection)."""
    lo, hi = 0.0, 1.0
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        f = float(ForceVelocityCurve(**{**_fields(curve), "concentric_curviness": mid}).exact(at)[0])
        # More curviness bends the concentric side down towards its corners.
        lo, hi = (lo, mid) if f < value else (mid, hi)
    return ForceVelocityCurve(**{**_fields(curve), "concentric_curviness": 0.5 * (lo + hi)})


def _fields(obj) -> dict:
    return {f.name: getattr(obj, f.name) for f in fields(obj)}


#: The curve constants: floats, shared by a batch.
_SHARED = ("passive_strain_at_one", "tendon_strain_at_one", "hill_a", "max_eccentric_force")
#: Closed ranges of the parameters that may be zero; the others must be positive.
_RANGES = {"titin_bond_point": (0.0, 1.0), "pennation_angle": (0.0, 1.5)}


@dataclass(frozen=True)
class VexatParams(JsonFile):
    """Parameters of a VEXAT muscle, cat soleus by default (VEXAT-NOTES §3.1).

    Numeric fields are floats or (N,) tensors (a batch may mix muscles);
    ``passive_strain_at_one`` and the curve constants are shared. Units: SI
    for the geometry; normalised (f_o, l_opt, s) for the rest.
    """

    #: f_o, N: (maximum isometric − passive force)/cos α of Herzog & Leonard
    #: 2002's isometric data; the reference computes it at run time, its
    #: LS-DYNA documentation gives 21.5 N.
    max_isometric_force: float | torch.Tensor = 21.5
    #: l_opt, m: 27 mm / 0.63 (Herzog & Leonard 2002, p. 1277).
    optimal_fiber_length: float | torch.Tensor = 0.027 / 0.63
    #: l_s, m: Scott & Loeb's tendon-to-fibre ratio, 27 mm × l_opt / 38 mm.
    tendon_slack_length: float | torch.Tensor = 0.027 * (0.027 / 0.63) / 0.038
    #: α_opt, rad: 7°.
    pennation_angle: float | torch.Tensor = math.radians(7.0)
    #: v_max, l_opt/s (Scott, Brown & Loeb 1996).
    max_contraction_velocity: float | torch.Tensor = 4.65
    #: k̃_x,max and β̃_x,max: XE stiffness (f_o per l_opt of half-sarcomere
    #: stretch) and damping (f_o s / l_opt) with every crossbridge attached:
    #: the reference's defaults before it fits them to Kirsch et al. 1994.
    crossbridge_stiffness: float | torch.Tensor = 47.9
    crossbridge_damping: float | torch.Tensor = 0.35
    #: τ, s: how fast the XE force tracks the Hill force.
    sliding_time_constant: float | torch.Tensor = 1e-3
    #: β̃_C: damping of the sliding acceleration per unit v̂_a.
    cycling_damping: float | torch.Tensor = 1.0
    #: g and a_T: at low activation the attachment point follows the fibre
    #: with gain g, gated by exp(−(a/a_T)²).
    low_activation_gain: float | torch.Tensor = 1000.0
    low_activation_threshold: float | torch.Tensor = 0.05
    #: Q: where in PEVK titin binds to actin (0: the IgP end, 1: the IgD end);
    #: the reference's default before it fits it to Herzog & Leonard 2002.
    titin_bond_point: float | torch.Tensor = 0.5
    #: β̃_1,P and β̃_1,A: damping of the titin-actin bond, passive and at full
    #: activation (the latter the reference's default before its fit).
    passive_bond_damping: float | torch.Tensor = 0.1
    active_bond_damping: float | torch.Tensor = 65.0
    #: a_Ti: activation at which the bond saturates (Fukutani & Herzog 2018).
    bond_activation_threshold: float | torch.Tensor = 0.1
    #: r: width of the smooth steps of the bond's gates, l_opt.
    smooth_step_radius: float | torch.Tensor = 0.01
    #: λ_ECM: the extracellular matrix's share of the passive force (Prado 2005).
    ecm_fraction: float | torch.Tensor = 0.56
    #: β̃_T: tendon damping per unit tendon stiffness, s (Netti 1996).
    tendon_damping: float | torch.Tensor = 0.0565
    #: β̃_num: a small damping of the fibre and the tendon, so that the fibre
    #: velocity's closed form never divides by zero.
    numerical_damping: float | torch.Tensor = 1e-4
    #: τ_act and τ_deact, s: the first-order activation dynamics that turn an
    #: excitation into activation (OpenSim's, as the reference's wrapper
    #: uses them): the reference's cat soleus (``createFelineSoleusParameters.m``).
    #: Read only where an excitation drives the muscle (the environments);
    #: :func:`simulate` takes the activation itself.
    activation_time_constant: float | torch.Tensor = 0.113
    deactivation_time_constant: float | torch.Tensor = 0.142
    #: Passive force-length: strain at f_PE = 1 (hand-tuned to Herzog &
    #: Leonard 2002's passive data in the reference: 0.3677 for the elastic
    #: tendon, 0.4214 for the rigid one).
    passive_strain_at_one: float = 0.3677
    #: Tendon strain at f_o (Scott & Loeb 1995; stiffness 1.375 / strain).
    tendon_strain_at_one: float = 0.0458
    #: Hill's a/f_o of the concentric force-velocity hyperbola (it sets
    #: f_V'(0) = 6.94 per v_max and f_V(−v_max/2) = 0.126; Scott, Brown & Loeb 1996).
    hill_a: float = 0.168
    #: f_V at v_max lengthening.
    max_eccentric_force: float = 1.55

    def __post_init__(self):
        for f in fields(self):
            value = getattr(self, f.name)
            v = value.detach().double() if isinstance(value, torch.Tensor) else torch.tensor(float(value))
            lo, hi = _RANGES.get(f.name, (0.0, math.inf))
            ok = (v >= lo) & (v <= hi) if f.name in _RANGES else v > 0
            if v.dim() > 1 or not bool((torch.isfinite(v) & ok).all()):
                where = f"in [{lo:g}, {hi:g}]" if f.name in _RANGES else "positive"
                raise ValueError(f"VexatParams.{f.name} must be a finite float or (N,) tensor, {where}; got {value!r}")

    @classmethod
    def cat_soleus(cls, tendon: str = "elastic", /, **overrides) -> "VexatParams":
        """The reference's cat soleus; the rigid tendon's passive curve is its own."""
        _state_size(tendon)  # refuses an unknown tendon
        kw: dict = {"passive_strain_at_one": 0.3677 if tendon == "elastic" else 0.4214}
        kw.update(overrides)
        return cls(**kw)

    def numeric_fields(self) -> list[str]:
        """The fields that may be (N,) tensors (the rest are shared by a batch)."""
        return [f.name for f in fields(self) if f.name not in _SHARED]

    def replace(self, **changes) -> "VexatParams":
        return dataclasses.replace(self, **changes)

    def batch_size(self) -> int | None:
        """N when any field is a tensor of shape (N,), else None."""
        sizes = {
            v.shape[0]
            for v in (getattr(self, n) for n in self.numeric_fields())
            if isinstance(v, torch.Tensor) and v.dim() == 1
        }
        if len(sizes) > 1:
            raise ValueError(f"VexatParams fields have different batch sizes {sorted(sizes)}")
        return sizes.pop() if sizes else None

    def to_dict(self) -> dict:
        """A JSON-ready dict of every field, in the units above (lists for (N,) tensors)."""
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            out[f.name] = v.detach().cpu().double().tolist() if isinstance(v, torch.Tensor) else float(v)
        return out

    @classmethod
    def from_dict(cls, d: dict, source: str = "VexatParams") -> "VexatParams":
        """Inverse of :meth:`to_dict`; a missing field takes its default, an unknown one raises ``ValueError``."""
        check_fields(d, [f.name for f in fields(cls)], source)
        kw: dict = {n: torch.tensor(v, dtype=torch.float64) if isinstance(v, list) else v for n, v in d.items()}
        try:
            return cls(**kw)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{source}: {e}") from None

    def reference_mt_length(self, tendon_stretch: float = 1.03) -> float:
        """MT length (m) with the fibre at l_opt and the tendon at
        ``tendon_stretch`` × l_s, as :meth:`MuscleParams.reference_mt_length
        <aflc_gym.params.MuscleParams.reference_mt_length>`; a single muscle's."""
        if any(isinstance(getattr(self, f), torch.Tensor) and getattr(self, f).numel() > 1 for f in _LENGTH_FIELDS):
            raise ValueError("reference_mt_length needs a single muscle (float fields)")
        return _reference_mt_length(self, tendon_stretch)

    def at_rest_hill(self) -> MuscleParams:
        """The Hill muscle whose rest is this one's: f_o, geometry, v_max and
        curves as here, no minimum activation. At rest VEXAT's tendon carries
        cos α (a f_L + f_PE) of its fibre length, the Hill balance on these
        curves, once the low-activation gate g·exp(−(a/a_T)²) has closed:
        the ``millard`` model's (for the rigid tendon ``millard-rigid``'s)
        static equilibrium on these parameters is VEXAT's within 1e-6 f_o
        from a = 0.2 (tested), 2e-5 of the force at 0.15. Below, VEXAT's XE
        carries less (0.4 % at a = 0.1, 13 % at 0.05). What fits to static
        data run through (``aflc-gym validate``'s Rack & Westbury); not its
        dynamics."""
        active, velocity, passive, tendon = self.curves()
        return MuscleParams(
            max_isometric_force=self.max_isometric_force,
            optimal_fiber_length=self.optimal_fiber_length,
            tendon_slack_length=self.tendon_slack_length,
            pennation_angle=self.pennation_angle,
            max_contraction_velocity=self.max_contraction_velocity,
            activation_time_constant=self.activation_time_constant,
            deactivation_time_constant=self.deactivation_time_constant,
            minimum_activation=0.0,
            active_force_length=active,
            force_velocity=velocity,
            passive_force_length=passive,
            tendon_force_length=tendon,
        )

    def curves(self) -> tuple:
        """The model's curves: active force-length, force-velocity, passive
        force-length and tendon force-length (OpenSim's curve families),
        built once per set of curve constants.

        - f_L passes through the VEXAT key points (0.52, 0.70, 1.62 l_opt
          as the minimum, transition and maximum active lengths), with
          OpenSim's plateau corner and shallow-limb slope and no floor; the
          reference builds its own quintic corners from the same points.
        - f_V: the concentric side is Hill's hyperbola with a/f_o =
          ``hill_a`` (its slopes at −v_max and −0.9 v_max, and the
          curviness that puts f_V(−v_max/2) on it); the eccentric side rises
          to ``max_eccentric_force`` with end slope 0.15 and curviness 0.9,
          as in the reference.
        - f_PE: zero force at l_opt, f_PE = 1 at 1 + ``passive_strain_at_one``,
          slopes 0.2 and 2/strain, curviness 0.75, as in the reference.
        - f_T: strain ``tendon_strain_at_one`` at f_o, stiffness 1.375/strain,
          toe to 2/3 f_o, curviness 0.5, as in the reference.
        """
        return _curves(*self._curve_constants())

    def _curve_constants(self) -> tuple:
        return self.passive_strain_at_one, self.tendon_strain_at_one, self.hill_a, self.max_eccentric_force

    def bank(self, device, dtype):
        """The curves as one lookup: f_L, f_V, f_PE three times (ECM and the
        two titin segments), f_T."""
        return _bank(self._curve_constants(), torch.device(device), dtype)

    @property
    def titin_shares(self) -> tuple[float | torch.Tensor, float | torch.Tensor]:
        """Each titin segment's share of titin's stretch (they sum to 1).

        Segment 1 is IgP and the fraction Q of PEVK, segment 2 the rest of
        PEVK and the free IgD. In series they carry one force; here each
        stretches in proportion to its contour length, so at rest (f_1 =
        f_2) titin's force is (1 − λ_ECM) f_PE of the fibre length. The
        reference splits the stiffness by stretch rates measured in human
        soleus titin (Trombitas 1998) instead, which VEXAT-NOTES does not
        give.
        """
        q = self.titin_bond_point
        proximal = _IGP + q * _PEVK
        return proximal / (_IGP + _PEVK + _IGD), (_IGD + (1.0 - q) * _PEVK) / (_IGP + _PEVK + _IGD)


@functools.lru_cache(maxsize=16)
def _curves(passive_strain_at_one: float, tendon_strain_at_one: float, hill_a: float, max_eccentric_force: float):
    """:meth:`VexatParams.curves` of these constants."""
    lengths = [x / _SARCOMERE_UM for x in _KEY_POINTS_UM]
    active = ActiveForceLengthCurve(
        min_active_norm_fiber_length=lengths[0],
        transition_norm_fiber_length=lengths[1],
        max_active_norm_fiber_length=lengths[4],
        minimum_value=0.0,
    )

    def hyperbola_slope(v):
        return (1.0 - v / hill_a + (1.0 + v) / hill_a) / (1.0 - v / hill_a) ** 2

    velocity = _concentric_curviness(
        ForceVelocityCurve(
            concentric_slope_at_vmax=hyperbola_slope(-1.0),
            concentric_slope_near_vmax=hyperbola_slope(-0.9),
            isometric_slope=hyperbola_slope(0.0),
            eccentric_slope_at_vmax=0.15,
            eccentric_slope_near_vmax=0.15,
            max_eccentric_velocity_force_multiplier=max_eccentric_force,
            eccentric_curviness=0.9,
        ),
        -0.5,
        0.5 / (1.0 + 0.5 / hill_a),
    )
    e = passive_strain_at_one
    passive = FiberForceLengthCurve(0.0, e, 0.2, 2.0 / e, 0.75)
    tendon = TendonForceLengthCurve(tendon_strain_at_one, 1.375 / tendon_strain_at_one, 2.0 / 3.0, 0.5)
    return active, velocity, passive, tendon


@functools.lru_cache(maxsize=16)
def _bank(constants: tuple, device: torch.device, dtype: torch.dtype):
    """:meth:`VexatParams.bank`, kept: finding a bank by its curves' parameters costs more than reading it."""
    active, velocity, passive, tendon = _curves(*constants)
    return curve_bank([active, velocity, passive, passive, passive, tendon], device, dtype)


class VexatPower(NamedTuple):
    """Where the power that the path delivers goes, W, each of the state's
    leading shape: ``path = passive_elastic + crossbridge_elastic +
    dissipated + crossbridge_work`` (force balance makes it an identity).

    Each element's power is its force times its own rate of stretch, both
    half-sarcomeres of the fibre counted (VEXAT-NOTES §2.10)."""

    path: torch.Tensor  # tendon force × path velocity
    passive_elastic: torch.Tensor  # into titin's two segments, the ECM and the tendon: d/dt of stored_energy
    crossbridge_elastic: torch.Tensor  # into the XE spring, 2 k_x l_x l̇_x (k_x follows a·f_L: no potential)
    dissipated: torch.Tensor  # by the XE damper, the titin-actin bond, the tendon's and the numerical dampers
    crossbridge_work: torch.Tensor  # absorbed by cycling crossbridges, 2 f_x v_aH (< 0 while they shorten)


class VexatOutput(NamedTuple):
    """What a state gives beside its derivative; each of the state's leading
    shape, (N,) or (T, N), the power terms too."""

    tendon_force: torch.Tensor  # N
    fiber_length: torch.Tensor  # m
    fiber_velocity: torch.Tensor  # m/s, positive lengthening
    pennation_angle: torch.Tensor  # rad
    tendon_length: torch.Tensor  # m
    power: VexatPower  # W


def _p(params: VexatParams, name: str, like: torch.Tensor) -> torch.Tensor | float:
    value = getattr(params, name)
    return value.to(device=like.device, dtype=like.dtype) if isinstance(value, torch.Tensor) else value


def _titin(p: VexatParams, like: torch.Tensor):
    """Each titin segment's share of titin's stretch, and its length at l̃ = 1,
    where titin is slack (titin spans the half-sarcomere from T12 to the tip
    of myosin, shared as the stretch is): (w1, w2, slack1, slack2), tensors
    in ``like``'s dtype where the bond point is a tensor."""
    span = 0.5 - T12 - HALF_MYOSIN
    w1, w2 = p.titin_shares
    out = (w1, w2, w1 * span, w2 * span)
    return tuple(x.to(device=like.device, dtype=like.dtype) if isinstance(x, torch.Tensor) else x for x in out)


class _Muscle(NamedTuple):
    """A batch's constants in the state's dtype and device (:func:`_muscle`)."""

    lopt: torch.Tensor | float
    ls: torch.Tensor | float
    vmax: torch.Tensor | float
    kx_max: torch.Tensor | float
    bx_max: torch.Tensor | float
    lam: torch.Tensor | float
    b_num: torch.Tensor | float
    tau: torch.Tensor | float
    cycling: torch.Tensor | float
    gain: torch.Tensor | float
    radius: torch.Tensor | float
    active_bond: torch.Tensor | float
    passive_bond: torch.Tensor | float
    tendon_damping: torch.Tensor | float
    fo: torch.Tensor | float
    a_t: torch.Tensor | float
    a_ti: torch.Tensor | float
    height: torch.Tensor  # sin α_opt
    titin: tuple  # :func:`_titin`
    bank: CurveBank  # :meth:`VexatParams.bank`


#: :class:`_Muscle`'s fields that are parameters, by the parameter's name.
_MUSCLE_PARAMS = {
    "lopt": "optimal_fiber_length",
    "ls": "tendon_slack_length",
    "vmax": "max_contraction_velocity",
    "kx_max": "crossbridge_stiffness",
    "bx_max": "crossbridge_damping",
    "lam": "ecm_fraction",
    "b_num": "numerical_damping",
    "tau": "sliding_time_constant",
    "cycling": "cycling_damping",
    "gain": "low_activation_gain",
    "radius": "smooth_step_radius",
    "active_bond": "active_bond_damping",
    "passive_bond": "passive_bond_damping",
    "tendon_damping": "tendon_damping",
    "fo": "max_isometric_force",
    "a_t": "low_activation_threshold",
    "a_ti": "bond_activation_threshold",
}


def _muscle(params: VexatParams, like: torch.Tensor) -> _Muscle:
    """``params`` as the derivative reads them, formed once per call: a
    stage evaluates the derivative many times, and each conversion here is
    a tensor operation."""
    pennation = torch.as_tensor(_p(params, "pennation_angle", like), dtype=like.dtype, device=like.device)
    return _Muscle(
        **{field: _p(params, name, like) for field, name in _MUSCLE_PARAMS.items()},
        height=torch.sin(pennation),
        titin=_titin(params, like),
        bank=params.bank(like.device, like.dtype),
    )


def _drive(activation: torch.Tensor, m: _Muscle) -> tuple:
    """What an activation gives the derivative, formed once per input (a
    stage evaluates the derivative at one input many times): the activation,
    the low-activation gain g·exp(−(a/a_T)²), and the bond's active damping
    β̃_1,A (1 − exp(−(a/a_Ti)²))."""
    gate = m.gain * torch.exp(-((activation / m.a_t) ** 2))
    bond = m.active_bond * (1.0 - torch.exp(-((activation / m.a_ti) ** 2)))
    return activation, gate, bond


def derivative(
    state: torch.Tensor,
    path_length: torch.Tensor,
    path_velocity: torch.Tensor,
    activation: torch.Tensor,
    params: VexatParams,
    tendon: str = "elastic",
) -> tuple[torch.Tensor, VexatOutput]:
    """The state's time derivative and the muscle's outputs.

    Args:
        state: (N, 4) for the elastic tendon, (N, 3) for the rigid one (see
            the module); any leading dimensions (such as (T, N, 4)) work alike.
        path_length: musculotendon length, m, (N,) (the state's leading shape).
        path_velocity: its rate, m/s, (N,).
        activation: in [0, 1], (N,).
        params: the muscles ((N,) tensor fields broadcast over the last leading dimension).
        tendon: "elastic" or "rigid".

    Returns the derivative (the state's shape, per second) and a
    :class:`VexatOutput`. Differentiable; dtype and device follow ``state``.
    """
    m = _muscle(params, state)
    rate, out, _ = _evaluate(state, path_length, path_velocity, _drive(activation, m), m, tendon, False)
    return rate, out


def jacobian(state, path_length, path_velocity, activation, params: VexatParams, tendon: str = "elastic"):
    """(N, S, S) ∂ derivative / ∂ state at ``state``, from the equations'
    own derivatives (the curves' slopes, and the tendon's curvature)."""
    m = _muscle(params, state)
    return _evaluate(state, path_length, path_velocity, _drive(activation, m), m, tendon, True)[2]


def _evaluate(state, path_length, path_velocity, drive, m: _Muscle, tendon: str, with_jacobian: bool, outputs=True):
    """:func:`derivative`'s derivative and outputs (None without
    ``outputs``), and with ``with_jacobian`` its Jacobian (else None), at
    the activation's :func:`_drive` for the muscles ``m``. ``d_*`` are the
    partial derivatives of a quantity, as (S, ...) rows over the state."""
    _state_size(tendon)  # refuses an unknown tendon
    like = state
    lopt, ls, vmax, kx_max, bx_max = m.lopt, m.ls, m.vmax, m.kx_max, m.bx_max
    lam, b_num, tau, cycling = m.lam, m.b_num, m.tau, m.cycling
    radius, height, bank = m.radius, m.height, m.bank
    a, gate, active_bond = drive
    elastic = tendon == "elastic"

    *_, v_slide, strain, titin1 = state.unbind(-1)
    fiber, along, titin1_arg, titin2_arg, tendon_length = _lengths(state, path_length, m, elastic)
    cos = along / fiber
    w1, w2 = m.titin[:2]
    slide_norm = 2.0 * v_slide / vmax  # v̂_a: the fibre's sliding velocity, v_max
    (fl, fv, ecm, f1, f2, ft), (dfl, dfv, decm, df1, df2, kt) = read_curves(
        bank,
        (
            fiber - 2.0 * strain + 2.0 / kx_max,  # calibrated f_L: f_L(l̃) at the isometric XE strain 1/k̃_x,max
            slide_norm,
            fiber,
            titin1_arg,
            titin2_arg,
            tendon_length,
        ),
    )
    passive = 1.0 - lam
    f1, f2, ecm = passive * f1, passive * f2, lam * ecm
    attached = a * fl
    kx, bx = attached * kx_max, attached * bx_max
    tendon_damping = m.tendon_damping * kt + b_num

    if elastic:
        # Force balance at the fibre-tendon junction, linear in the fibre velocity ṽ:
        # f_T,k + β_T (v_P − l_opt ṽ / cos α) / l_s = cos α (k_x l_x + β_x (ṽ/2 − ṽ_aH) + f_2 + f_ECM + β_num ṽ/2).
        fiber_load = kx * strain - bx * v_slide + f2 + ecm
        rhs = ft + tendon_damping * path_velocity / ls - cos * fiber_load
        slope = cos * (bx + b_num) * 0.5 + tendon_damping * lopt / (ls * cos)
        fiber_rate = rhs / slope
    else:
        fiber_rate = path_velocity * cos / lopt
    xe_rate = 0.5 * fiber_rate - v_slide
    xe_force = kx * strain + bx * xe_rate
    slide_accel = (xe_force - attached * fv) / tau - cycling * slide_norm + gate * (strain + xe_rate)
    tanh_actin = torch.tanh((ACTIN - (titin1 + T12)) / radius)
    tanh_long = torch.tanh((fiber - 1.0) / (2.0 * radius))
    on_actin, long_enough = 0.5 + 0.5 * tanh_actin, 0.5 + 0.5 * tanh_long
    bond = m.passive_bond + active_bond * on_actin * long_enough
    titin_rate = (f2 - f1) / bond

    rows = [fiber_rate, slide_accel, xe_rate, titin_rate] if elastic else [slide_accel, xe_rate, titin_rate]
    rate = torch.stack(rows, -1)
    out = None
    if outputs:
        if elastic:
            tendon_rate = path_velocity - lopt * fiber_rate / cos  # m/s
            force = ft + tendon_damping * tendon_rate / ls
        else:
            tendon_rate = torch.zeros_like(fiber_rate)
            force = (xe_force + f2 + ecm + b_num * 0.5 * fiber_rate) * cos
        # Powers in f_o l_opt / s; the factors 2 count both half-sarcomeres.
        unit = m.fo * lopt
        stored = (
            2.0 * (f1 * titin_rate + f2 * (0.5 * fiber_rate - titin_rate)) + ecm * fiber_rate + ft * tendon_rate / lopt
        )
        dissipated = (
            2.0 * (bx * xe_rate * xe_rate + bond * titin_rate * titin_rate) + 0.5 * b_num * fiber_rate * fiber_rate
        )
        power = VexatPower(
            force * path_velocity * m.fo,
            stored * unit,
            2.0 * kx * strain * xe_rate * unit,
            (dissipated + tendon_damping * tendon_rate * tendon_rate / (ls * lopt)) * unit,
            2.0 * xe_force * v_slide * unit,
        )
        out = VexatOutput(
            force * m.fo,
            fiber * lopt,
            fiber_rate * lopt,
            torch.atan2(height * torch.ones_like(along), along),
            tendon_length * ls,
            power,
        )
    if not with_jacobian:
        return rate, out, None

    # The Jacobian, by the chain rule through the quantities above.
    # Each row of partial derivatives is (S, ...), its component first: a
    # quantity (the state's leading shape, or a batch's (N,) parameter) times
    # a basis vector (S, 1, ...) broadcasts as it is, and over a large batch
    # its last dimension is contiguous.
    size = state.shape[-1]
    basis = torch.eye(size, dtype=like.dtype, device=like.device).view(size, size, *(1,) * (state.dim() - 1))
    e_v, e_x, e_t = basis[size - 3], basis[size - 2], basis[size - 1]
    zero = 0.0  # the rigid tendon's fibre length is no state
    e_l = basis[0] if elastic else zero
    d_titin2 = 0.5 * e_l - e_t
    d_fl = dfl * (e_l - 2.0 * e_x)
    d_att = a * d_fl
    d_f1 = (passive * df1 * 2.0 / w1) * e_t
    d_f2 = (passive * df2 * 2.0 / w2) * d_titin2
    d_ecm = (lam * decm) * e_l
    d_fv = (dfv * 2.0 / vmax) * e_v
    if elastic:
        d_along = (fiber / along) * e_l
        d_cos = (height * height / (along * fiber * fiber)) * e_l
        d_tendon_length = -(lopt / ls) * d_along
        curvature = read_curvature(bank, 5, tendon_length)
        d_damping = (m.tendon_damping * curvature) * d_tendon_length
        d_load = d_att * (kx_max * strain - bx_max * v_slide) - bx * e_v + kx * e_x + d_f2 + d_ecm
        d_rhs = kt * d_tendon_length + d_damping * (path_velocity / ls) - d_cos * fiber_load
        d_rhs = d_rhs - cos * d_load
        d_slope = d_cos * ((bx + b_num) * 0.5) + (cos * bx_max * 0.5) * d_att
        d_slope = d_slope + (lopt / ls) * (d_damping / cos - (tendon_damping / (cos * cos)) * d_cos)
        d_fiber_rate = (d_rhs - fiber_rate * d_slope) / slope
    else:
        d_fiber_rate = zero
    d_xe_rate = 0.5 * d_fiber_rate - e_v
    d_xe_force = d_att * (kx_max * strain + bx_max * xe_rate) + kx * e_x + bx * d_xe_rate
    d_slide = (d_xe_force - d_att * fv - attached * d_fv) / tau
    d_slide = d_slide - (2.0 * cycling / vmax) * e_v + gate * (e_x + d_xe_rate)
    d_on_actin = (-0.5 * (1.0 - tanh_actin * tanh_actin) / radius) * e_t
    d_long = (0.25 * (1.0 - tanh_long * tanh_long) / radius) * e_l
    d_bond = active_bond * (d_on_actin * long_enough + on_actin * d_long)
    d_titin = (d_f2 - d_f1 - titin_rate * d_bond) / bond
    rows = [d_fiber_rate, d_slide, d_xe_rate, d_titin] if elastic else [d_slide, d_xe_rate, d_titin]
    shape = (size, *state.shape[:-1])
    return rate, out, torch.stack([row.expand(shape) for row in rows]).movedim((0, 1), (-2, -1))


def _lengths(state, path_length, m: _Muscle, elastic: bool) -> tuple:
    """The springs' lengths at a state: the fibre's l̃ and its length along
    the tendon (l_opt), titin's two segments as f_PE's argument (each at 1
    when slack), and the tendon's l̃_T (l_s)."""
    lopt, ls, height = m.lopt, m.ls, m.height
    if elastic:
        fiber = state[..., 0]
    else:
        along = ((path_length - ls) / lopt).clamp_min(1e-3)
        fiber = torch.sqrt(along * along + height * height)
    along = torch.sqrt((fiber * fiber - height * height).clamp_min(1e-12))
    w1, w2, slack1, slack2 = m.titin
    titin1 = state[..., -1]
    titin2 = fiber * 0.5 - titin1 - (T12 + HALF_MYOSIN)
    return (
        fiber,
        along,
        1.0 + 2.0 * (titin1 - slack1) / w1,
        1.0 + 2.0 * (titin2 - slack2) / w2,
        (path_length - lopt * along) / ls,
    )


#: Gauss-Legendre nodes of :func:`stored_energy`'s integrals, on each side of
#: a curve's last Bezier point (the curves are C2 inside, linear beyond):
#: within ~1e-8 f_o l_opt of a fine trapezoid sum.
_ENERGY_NODES = np.polynomial.legendre.leggauss(32)


def _curve_integral(curve, x: torch.Tensor) -> torch.Tensor:
    """∫ curve from its first Bezier point, where it is slack (zero force below), to ``x``."""
    start, end = curve.x_range
    nodes, weights = (torch.as_tensor(v, dtype=x.dtype, device=x.device) for v in _ENERGY_NODES)
    total = torch.zeros_like(x)
    for lo, hi in ((start, x.clamp(start, end)), (end, x.clamp_min(end))):
        half = 0.5 * (hi - lo)
        total = total + (curve(lo + half[..., None] * (nodes + 1.0)) * weights).sum(-1) * half
    return total


def stored_energy(state, path_length, params: VexatParams, tendon: str = "elastic") -> torch.Tensor:
    """Elastic energy, J, held at ``state`` (shaped as for :func:`derivative`;
    the path length in m) by the springs whose force is a function of
    their length: titin's two segments, the ECM and the tendon. Its rate is
    :attr:`VexatPower.passive_elastic`. The XE spring has no such energy
    (its stiffness follows a·f_L); its power is
    :attr:`VexatPower.crossbridge_elastic`. Differentiable."""
    elastic = _state_size(tendon) == 4
    m = _muscle(params, state)
    fiber, _, titin1_arg, titin2_arg, tendon_length = _lengths(state, path_length, m, elastic)
    _, _, passive_curve, tendon_curve = params.curves()
    w1, w2 = m.titin[:2]
    energy = (1.0 - m.lam) * (
        w1 * _curve_integral(passive_curve, titin1_arg) + w2 * _curve_integral(passive_curve, titin2_arg)
    )
    energy = energy + m.lam * _curve_integral(passive_curve, fiber)
    if elastic:
        energy = energy + (m.ls / m.lopt) * _curve_integral(tendon_curve, tendon_length)
    return energy * m.fo * m.lopt


class NotConverged(RuntimeError):
    """A muscle of the batch (index ``muscle``) that a solve could not solve:
    its equilibrium's Newton iterations, or a step's TR-BDF2 stages at the
    shortest step."""

    def __init__(self, muscle: int, what: str):
        super().__init__(f"vexat: muscle {muscle}'s {what}")
        self.muscle, self.what = muscle, what


def _state_size(tendon: str) -> int:
    """The state's size for ``tendon``; an unknown tendon is refused."""
    if tendon not in TENDONS:
        raise ValueError(f"tendon must be one of {', '.join(TENDONS)}, got {tendon!r}")
    return 4 if tendon == "elastic" else 3


def _scale(state: torch.Tensor) -> torch.Tensor:
    """Typical size of each state component, for convergence tests: 1 for
    lengths of the fibre and velocities, 0.01 for the XE strain, 0.1 for titin."""
    scales = (1.0, 1.0, 0.01, 0.1) if state.shape[-1] == 4 else (1.0, 0.01, 0.1)
    return torch.tensor(scales, dtype=state.dtype, device=state.device)


def equilibrium(
    path_length: torch.Tensor,
    activation: torch.Tensor,
    params: VexatParams,
    tendon: str = "elastic",
) -> tuple[torch.Tensor, VexatOutput]:
    """The state at rest (zero derivative) at a fixed path length (m) and
    activation, each (N,), by Newton's method on the derivative with its
    Jacobian; and its outputs. Raises :class:`NotConverged` if a muscle's
    Newton step has not shrunk to round-off within ``EQUILIBRIUM_ITERATIONS``
    (e.g. a path so short that the fibre is near zero length).
    Differentiable with respect to the inputs and tensor parameters."""
    size = _state_size(tendon)
    # In float64 whatever the inputs: the Jacobian's fibre rows are ~1e4 times
    # its titin rows, so in float32 the solve would lose titin's direction.
    dtype, path_length, activation = path_length.dtype, path_length.double(), activation.double()
    m = _muscle(params, path_length)
    drive = _drive(activation, m)
    # From the Hill model's balance (bisection between a slack and a taut
    # tendon), the XE at its isometric strain and titin at rest.
    fiber = _hill_fiber_length(path_length, activation, params, m.height)
    w1, _, slack1, _ = m.titin
    titin1 = slack1 + w1 * (fiber - 1.0) * 0.5
    strain = torch.ones_like(fiber) / m.kx_max
    zero = torch.zeros_like(fiber)
    y = torch.stack([fiber, zero, strain, titin1] if size == 4 else [zero, strain, titin1], -1)
    velocity = torch.zeros_like(path_length)
    tol = 64 * torch.finfo(y.dtype).eps * (y.detach().abs() + _scale(y))
    for _ in range(EQUILIBRIUM_ITERATIONS):
        rate, _, J = _evaluate(y, path_length, velocity, drive, m, tendon, True, outputs=False)
        step = _newton_step(J, rate)
        y = y - step
        if bool((step.detach().abs() <= tol).all()):
            break
    else:
        bad = int((step.detach().abs() > tol).any(-1).nonzero()[0, 0])
        raise NotConverged(bad, f"equilibrium did not converge in {EQUILIBRIUM_ITERATIONS} Newton iterations")
    y = y.to(dtype)
    return y, derivative(y, path_length.to(dtype), velocity.to(dtype), activation.to(dtype), params, tendon)[1]


def _newton_step(J: torch.Tensor, rate: torch.Tensor) -> torch.Tensor:
    """J⁻¹ ``rate`` for (N, S, S) and (N, S); where J is singular, the least-squares
    step of least norm, which leaves a free length (a slack titin segment, or a
    slack musculotendon) where it was.

    A component whose row and column of J are zero and whose rate is zero is
    decoupled and free, so a unit pivot there gives the least-norm step (zero in
    it) by LU, ~40x faster than the SVD of ``lstsq`` on a batch: every muscle
    shorter than l_opt has slack titin. Other singular rows go to ``lstsq``."""
    free = (J == 0).all(-1) & (J == 0).all(-2) & (rate == 0)
    J = J + torch.diag_embed(free.to(J.dtype))
    step, info = torch.linalg.solve_ex(J, rate[..., None])
    step = step[..., 0]
    bad = (info != 0) | ~torch.isfinite(step).all(-1)
    if bool(bad.any()):
        rows = bad.nonzero(as_tuple=True)
        step = step.index_put(rows, torch.linalg.lstsq(J[rows], rate[rows][..., None], driver="gelsd").solution[..., 0])
    return step


def inverse_activation(force, path_length, params: VexatParams, tendon: str = "elastic") -> torch.Tensor:
    """The activation (N,) at which a muscle at rest at ``path_length`` (m,
    (N,)) carries ``force`` (N, (N,)), by bisection on :func:`equilibrium`'s
    tendon force (it rises with activation); 0 or 1 where the force is out
    of reach."""
    path_length = torch.as_tensor(path_length, dtype=torch.float64)
    force = torch.as_tensor(force, dtype=torch.float64).expand_as(path_length)
    lo, hi = torch.zeros_like(path_length), torch.ones_like(path_length)
    with torch.no_grad():
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            below = equilibrium(path_length, mid, params, tendon)[1].tendon_force < force
            lo, hi = torch.where(below, mid, lo), torch.where(below, hi, mid)
    return 0.5 * (lo + hi)


def _hill_fiber_length(path_length, activation, params: VexatParams, height) -> torch.Tensor:
    """Normalised fibre length where the tendon carries cos α (a f_L + f_PE),
    by bisection: the balance of the Hill model that VEXAT tracks at rest."""
    like = path_length
    lopt = _p(params, "optimal_fiber_length", like)
    ls = _p(params, "tendon_slack_length", like)
    active, _, passive, tendon = params.curves()
    bank = curve_bank([active, passive, tendon], like.device, like.dtype)
    along_slack = ((path_length - ls) / lopt).clamp_min(1e-3)
    lo = torch.full_like(path_length, 1e-3)  # the tendon taut: its force wins
    hi = along_slack  # the tendon slack: the fibre's force wins
    with torch.no_grad():
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            fiber = torch.sqrt(mid * mid + height * height)
            (fl, fpe, ft), _ = read_curves(bank, (fiber, fiber, (path_length - lopt * mid) / ls))
            taut = ft > (activation * fl + fpe) * mid / fiber
            lo, hi = torch.where(taut, mid, lo), torch.where(taut, hi, mid)
    along = 0.5 * (lo + hi)
    return torch.sqrt(along * along + height * height)


#: Newton iterations of the equilibrium solve, and simplified-Newton
#: iterations of a TR-BDF2 stage, at most.
EQUILIBRIUM_ITERATIONS = 60
STAGE_ITERATIONS = 12
#: A stage's simplified Newton stops once what it leaves (its step, or
#: θ/(1 − θ) of it where the steps contract by θ) is below this share of
#: each state component's size (:func:`_scale`): float32's round-off. A
#: float64 solve stops there too. Over eight 2 s random trials at 0.5 ms its
#: force was then within 2e-7 f_o of the solve to round-off (far below
#: TR-BDF2's own error), with a third of the iterations.
STAGE_TOLERANCE = 1e-6
#: TR-BDF2's γ: both stages then share one matrix, I − (γ h / 2) J.
_GAMMA = 2.0 - math.sqrt(2.0)
#: TR-BDF2's second stage: y_end = (y_mid − Q y) / D + beta f(y_end).
_Q, _D = (1.0 - _GAMMA) ** 2, _GAMMA * (2.0 - _GAMMA)


def _stage(c, beta, guess, inputs, inverse, m: _Muscle, tendon):
    """Solve y = c + beta · derivative(y) by simplified Newton (``inverse``:
    :func:`_factor` of I − beta J), from ``guess``, at ``inputs``
    (path length, its rate and the activation's :func:`_drive`). Returns y
    and None, or, where some muscles' iterations have not converged within
    ``STAGE_ITERATIONS``, y and an (N,) mask of those muscles.

    The iterations run without autograd. Where a graph is recorded, y
    carries the implicit function theorem's gradient instead, (I − beta
    J(y)) dy = dc + beta ∂derivative/∂θ: exact for the solved stage (the
    iterations' own derivative is not, with a matrix frozen at the step's
    start), and one derivative's worth of graph, not one per iteration."""
    path, velocity, drive = inputs
    with torch.no_grad():
        y = guess
        tol = STAGE_TOLERANCE * (guess.abs() + _scale(guess))
        last, converged = None, False
        for _ in range(STAGE_ITERATIONS):
            rate = _evaluate(y, path, velocity, drive, m, tendon, False, outputs=False)[0]
            step = _solve(inverse, y - c - beta * rate)
            y = y - step
            ratio = step.abs() / tol
            size = float(ratio.max())
            # The iteration contracts by θ per step, so what it leaves is θ/(1 − θ) of this step.
            theta = size / last if last else 1.0
            converged = size <= 1.0 or (theta < 1.0 and size * theta / (1.0 - theta) <= 1.0)
            if converged or not math.isfinite(size):
                break
            last = size
        failed = None if converged else ~(ratio.amax(-1) <= 1.0)  # NaN is not converged
    if _needs_grad(c, inputs, m):
        with torch.no_grad():
            here = _factor(beta, _evaluate(y, path, velocity, drive, m, tendon, True, outputs=False)[2])
        rate = _evaluate(y, path, velocity, drive, m, tendon, False, outputs=False)[0]
        correction = _solve(here, y - c - beta * rate)
        y = y - (correction - correction.detach())  # its value stays the solved y
    return y, failed


def _factor(beta, jac: torch.Tensor) -> torch.Tensor:
    """(I − beta ``jac``)⁻¹ of ``jac`` (N, S, S), a stage's Newton matrix
    inverted, as (S, S, N) entries (:func:`_solve` applies it): the
    Jacobian's own layout (:func:`_evaluate`), so that a solve is a product
    and a sum over contiguous rows. At 65 536 muscles an LU solve of the
    batch's 4 × 4 systems took 3.7 ms, this product 0.3 ms; the inverse,
    once per step against four or more solves, costs about twice the LU
    factorisation (on one thread 11 ms against 6)."""
    size = jac.shape[-1]
    eye = torch.eye(size, dtype=jac.dtype, device=jac.device).view(size, size, 1)
    system = eye - beta * jac.movedim((-2, -1), (0, 1))
    if size == 4:
        return _inverse4(system)
    # The rigid tendon's 3 × 3 system, bordered by a unit row and column.
    bordered = torch.nn.functional.pad(system, (0, 0, 0, 1, 0, 1))
    bordered[3, 3] = 1.0
    return _inverse4(bordered)[:size, :size]


#: 4 × 4 inverses by 2 × 2 minors: s_k of rows 0 and 1 and c_k of rows 2 and
#: 3 over the column pairs (01, 02, 03, 12, 13, 23), minors 0-5 and 6-11,
#: each m = e_a e_b − e_c e_d of the row-major entries e; the determinant
#: Σ ± s_k c_(5−k), its signs (:func:`_adjugate_terms` gives the adjugate).
_PAIRS = ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))
_MINORS = tuple(zip(*((4 * r + i, 4 * r + 4 + j, 4 * r + 4 + i, 4 * r + j) for r in (0, 2) for i, j in _PAIRS)))
_DETERMINANT = (1, -1, 1, 1, -1, 1)


def _adjugate_terms() -> tuple:
    """Entry (r, c) of the adjugate (row-major) as three (entry, minor, sign)
    products: the cofactor of (c, r), its 3 × 3 determinant Laplace-expanded
    along the other row of c's pair, times the 2 × 2 minors (:data:`_MINORS`)
    of the remaining pair of rows."""
    terms = []
    for r in range(4):
        for c in range(4):
            rows, cols = [x for x in range(4) if x != c], [x for x in range(4) if x != r]
            row, minors = c ^ 1, 6 if c < 2 else 0
            terms.append(
                tuple(
                    (
                        4 * row + q,
                        minors + _PAIRS.index(tuple(x for x in cols if x != q)),
                        (-1) ** (c + r + rows.index(row) + cols.index(q)),
                    )
                    for q in cols
                )
            )
    return tuple(terms)


@functools.lru_cache(maxsize=8)
def _inverse_tables(device: torch.device, dtype: torch.dtype) -> tuple:
    """:func:`_inverse4`'s tables as index and sign tensors."""
    index = lambda values: torch.tensor(values, dtype=torch.long, device=device)  # noqa: E731
    sign = lambda values: torch.tensor(values, dtype=dtype, device=device)[:, None]  # noqa: E731
    entry, minor, adjugate_sign = zip(*(term for terms in _adjugate_terms() for term in terms))
    return index(_MINORS).flatten(), sign(_DETERMINANT), index(entry), index(minor), sign(adjugate_sign)


def _inverse4(system: torch.Tensor) -> torch.Tensor:
    """The inverse of each 4 × 4 matrix of ``system`` (4, 4, N), entry by
    entry (:func:`_adjugate_terms`): a dozen tensor operations whatever N, where
    one per entry would take ~150, each its own overhead over small batches."""
    factors, determinant_sign, entry, minor, adjugate_sign = _inverse_tables(system.device, system.dtype)
    entries = system.reshape(16, -1)
    f = entries.index_select(0, factors).view(4, 12, -1)
    minors = f[0] * f[1] - f[2] * f[3]
    determinant = (minors[:6] * minors[6:].flip(0) * determinant_sign).sum(0)
    terms = entries.index_select(0, entry) * minors.index_select(0, minor) * adjugate_sign
    return (terms.view(16, 3, -1).sum(1) / determinant).view(system.shape)


def _solve(inverse: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
    """``inverse`` (:func:`_factor`, (S, S, N)) times ``r`` (N, S): a stage's Newton step."""
    return (inverse * r.T).sum(1).T


#: Halvings of a step whose stages do not converge, at most (to dt/64).
MAX_HALVINGS = 6


def _pick(x, index: torch.Tensor, n: int):
    """``x`` (a tensor, a number, or a tuple of them, as :class:`_Muscle`'s
    fields and a drive are) for the muscles ``index`` of a batch of ``n``."""
    if isinstance(x, tuple) and not isinstance(x, CurveBank):
        return (
            type(x)(*(_pick(v, index, n) for v in x)) if hasattr(x, "_fields") else tuple(_pick(v, index, n) for v in x)
        )
    if isinstance(x, torch.Tensor) and x.dim() > 0 and x.shape[0] == n:
        return x.index_select(0, index)
    return x


def _step(y, start, end, velocity, dt: float, m: _Muscle, tendon: str, halvings: int = 0):
    """One TR-BDF2 step of ``dt`` from ``y``, between the path lengths,
    activations and drives ``start`` and ``end`` (the path's ``velocity``
    constant over the step). A muscle whose stages do not converge (a
    transient too fast for the step) takes two steps of dt/2 instead, down
    to dt/2**MAX_HALVINGS; the others keep their step (so what a muscle's
    step does depends on its batch only within the stages' tolerance: a
    batch's stages iterate until all of its muscles converge)."""
    (path_a, act_a, drive_a), (path_b, act_b, drive_b) = start, end
    beta = 0.5 * _GAMMA * dt
    a_mid = act_a + _GAMMA * (act_b - act_a)
    middle = (path_a + _GAMMA * (path_b - path_a), velocity, _drive(a_mid, m))
    rate, _, jac = _evaluate(y, path_a, velocity, drive_a, m, tendon, True, outputs=False)
    inverse = _factor(beta, jac.detach())
    y_mid, failed_mid = _stage(y + beta * rate, beta, y + _GAMMA * dt * rate, middle, inverse, m, tendon)
    c = (y_mid - _Q * y) / _D
    y_end, failed = _stage(c, beta, y + (y_mid - y) / _GAMMA, (path_b, velocity, drive_b), inverse, m, tendon)
    if failed_mid is not None:
        failed = failed_mid if failed is None else failed | failed_mid
    if failed is None:
        return y_end
    index = failed.nonzero()[:, 0]
    if halvings == MAX_HALVINGS:
        raise NotConverged(
            int(index[0]),
            f"TR-BDF2 stages did not converge in {STAGE_ITERATIONS} iterations even at dt = {dt:g} s; "
            "its transient is too fast for this step",
        )
    n = y.shape[0]
    sub = [_pick(x, index, n) for x in (y, start, end, velocity, m)]
    y_sub, (path_a, act_a, _), (path_b, act_b, _), velocity, m_sub = sub
    act_h = act_a + 0.5 * (act_b - act_a)
    half = (path_a + 0.5 * (path_b - path_a), act_h, _drive(act_h, m_sub))
    try:
        y_sub = _step(y_sub, sub[1], half, velocity, 0.5 * dt, m_sub, tendon, halvings + 1)
        y_sub = _step(y_sub, half, sub[2], velocity, 0.5 * dt, m_sub, tendon, halvings + 1)
    except NotConverged as e:  # named by its index in this batch, not the halved one
        raise NotConverged(int(index[e.muscle]), e.what) from None
    return y_end.index_copy(0, index, y_sub)


def _trial(lmt, activation, dt, params, tendon):
    """Checked inputs of a trial: dt (s), the params, and the path length
    and activation as (T, N) tensors, with the inputs' shape."""
    dt = as_seconds("dt", dt)
    params = VexatParams.cat_soleus(tendon) if params is None else params
    if not isinstance(params, VexatParams):
        raise TypeError(f"params must be a VexatParams, got {type(params).__name__}")
    _state_size(tendon)  # refuses an unknown tendon
    lmt_t, lo, _ = _as_tensor("lmt", lmt, lmt if isinstance(lmt, torch.Tensor) else None)
    act, a_lo, a_hi = _as_tensor("activation", activation, lmt_t)
    if lo <= 0:
        raise ValueError("lmt must be positive (musculotendon length in metres)")
    if a_lo < 0 or a_hi > 1:
        raise ValueError("activation must be in [0, 1]")
    if act.shape != lmt_t.shape:
        raise ValueError(f"lmt {tuple(lmt_t.shape)} and activation {tuple(act.shape)} must have one shape")
    shape = lmt_t.shape
    return dt, params, lmt_t.reshape(shape[0], -1), act.reshape(shape[0], -1), shape


def _path_velocity(path: torch.Tensor, dt: float) -> torch.Tensor:
    """The path's velocity over the step to each sample (zero at the first): the path is linear between samples."""
    return torch.cat([torch.zeros_like(path[:1]), (path[1:] - path[:-1]) / dt])


#: Batches of at most this many muscles are solved a window of steps at a
#: time (:func:`windowed`); larger ones step by step, where an operation
#: costs its arithmetic rather than its overhead.
WINDOWED_MUSCLES = 256
#: A window's steps × muscles, about: a window's Newton evaluates the
#: derivative at all of its steps at once, which pays where an operation
#: costs its overhead, not its arithmetic; and it iterates until the
#: batch's slowest muscle has converged, so the more muscles, the fewer
#: steps. Within WINDOW_STEPS. A window's first iterations solve no step
#: (each step waits for the steps before it), so a longer window wastes a
#: smaller share of them: measured on 1 s of Kirsch's perturbations
#: (float64), 16 muscles took 1.34 ms a step in windows of 16 steps, 1.09
#: in windows of 32, 1.19 in windows of 64; 64 muscles about 2.6 ms in
#: windows of 8 to 32.
WINDOW_ELEMENTS = 512
WINDOW_STEPS = (8, 64)
#: A window's Newton iterations, at most; then the steps it has solved are
#: kept and the next window starts at the first it has not.
WINDOW_ITERATIONS = 8


def windowed(n: int) -> bool:
    """Whether a batch of ``n`` muscles is stepped a window of steps at a time (else step by step)."""
    return n <= WINDOWED_MUSCLES


def _recurrence(matrix: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
    """x_n = offset_n + matrix_n x_(n−1) over the leading axis, from x_0 = 0
    (``matrix`` (W, N, S, S), ``offset`` (W, N, S)): per muscle a unit lower
    block-bidiagonal system of W·S unknowns, solved by one batched
    triangular solve. A dozen tensor operations, where doubling took log2 W
    rounds of about 22 (a window's cost is its operations' overhead: with
    one muscle and 64 steps, 110 µs against 380)."""
    w, n, s = offset.shape
    system = offset.new_zeros(n, w, s, w, s)
    after = torch.arange(1, w, device=offset.device)
    # Advanced indices split by a slice put their dimension first: the blocks (W − 1, N, S, S).
    system[:, after, :, after - 1, :] = -matrix[1:]
    x = torch.linalg.solve_triangular(
        system.view(n, w * s, w * s), offset.transpose(0, 1).reshape(n, w * s, 1), upper=False, unitriangular=True
    )
    return x.view(n, w, s).transpose(0, 1)


def _window_update(jac, residual, beta):
    """Newton's update of a window's stages, (Δy_mid, Δy_end), each (W, N, S),
    from the Jacobians (at each step's start, middle and end, each (W, N, S,
    S)) and the residuals (of the middle and end stages). Each step's two
    stages are eliminated (two S × S solves), which leaves Δy_end_n =
    r_n + M_n Δy_end_(n−1): :func:`_recurrence`. Linear in the residuals,
    so a graph through them is the implicit function theorem's."""
    j_start, j_mid, j_end = jac
    r_mid, r_end = residual
    eye = torch.eye(r_mid.shape[-1], dtype=r_mid.dtype, device=r_mid.device)
    # Δy_mid_n = u_n + P_n Δy_end_(n−1), with (I − beta J_mid) [u P] = [−r_mid, I + beta J_start].
    mid = torch.linalg.solve(eye - beta * j_mid, torch.cat([-r_mid[..., None], eye + beta * j_start], -1))
    u, carry = mid[..., 0], mid[..., 1:]
    end = torch.linalg.solve(eye - beta * j_end, torch.cat([(u / _D - r_end)[..., None], (carry - _Q * eye) / _D], -1))
    d_end = _recurrence(end[..., 1:], end[..., 0])
    before = torch.cat([torch.zeros_like(d_end[:1]), d_end[:-1]])
    return u + (carry @ before[..., None])[..., 0], d_end


def _window(y, guess, end, path, act, velocity, dt: float, m: _Muscle, tendon: str) -> tuple:
    """The TR-BDF2 steps (:func:`_step`'s equations) from the state ``y`` at
    the sample ``end`` through the samples ``path``, ``act`` and the path's
    ``velocity`` (each (W, N)), solved as one system by Newton's method from
    ``guess`` (each step's end and middle stage, (W, N, S) each): each
    iteration evaluates the derivative and its Jacobian at every stage of
    the window in one call (:func:`_window_update`). A step's equations
    involve the steps before it alone, so a solved step stays solved
    whatever Newton does after it. Returns the (k, N, S) states of the
    first k steps solved within ``WINDOW_ITERATIONS`` (k may be 0), and the
    last iterates of the others (end and middle), for the next window to
    go on from. Where a graph is recorded, the solved steps carry the
    implicit function theorem's gradient (as a stage does, :func:`_stage`)."""
    beta = 0.5 * _GAMMA * dt
    path_a, act_a = torch.cat([end[0][None], path[:-1]]), torch.cat([end[1][None], act[:-1]])

    def rows(k: int) -> tuple:
        """The first k steps' inputs at each step's end, start and middle: the rows of one evaluation."""
        path_mid, act_mid = path_a[:k] + _GAMMA * (path[:k] - path_a[:k]), act_a[:k] + _GAMMA * (act[:k] - act_a[:k])
        drives = zip(_drive(act[:k], m), _drive(act_a[:k], m), _drive(act_mid, m))
        return (
            torch.cat([path[:k], path_a[:k], path_mid]),
            velocity[:k].repeat(3, 1),
            tuple(torch.cat(x) for x in drives),
        )

    def residuals(y_end, y_mid, at, with_jacobian=True):
        """The stages' residuals (middle, end), and the Jacobians at each step's start, middle and end."""
        y_start = torch.cat([y[None], y_end[:-1]])
        rate, _, jac = _evaluate(torch.cat([y_end, y_start, y_mid]), *at, m, tendon, with_jacobian, outputs=False)
        f_end, f_start, f_mid = rate.chunk(3)
        residual = (y_mid - y_start - beta * (f_start + f_mid), y_end - (y_mid - _Q * y_start) / _D - beta * f_end)
        if not with_jacobian:
            return residual, None
        j_end, j_start, j_mid = jac.chunk(3)
        return residual, (j_start, j_mid, j_end)

    w = path.shape[0]
    with torch.no_grad():
        at, (y_end, y_mid) = rows(w), guess
        last = torch.full((w,), math.nan, dtype=y.dtype, device=y.device)  # no contraction rate yet
        solved, scale = 0, _scale(y)
        for _ in range(WINDOW_ITERATIONS):
            residual, jac = residuals(y_end, y_mid, at)
            d_mid, d_end = _window_update(jac, residual, beta)
            y_mid, y_end = y_mid + d_mid, y_end + d_end
            tol = STAGE_TOLERANCE * (y_end.abs() + scale)
            size = torch.maximum(d_mid.abs(), d_end.abs()).div(tol).flatten(1).amax(1)
            # A stage's test (:func:`_stage`); Newton's quadratic convergence leaves far less than its step.
            theta = size / last
            done = (size <= 1.0) | ((theta < 1.0) & (size * theta / (1.0 - theta) <= 1.0))
            solved = int(done.cumprod(0).sum())
            if solved == w:
                break
            last = size
    tail = (y_end[solved:], y_mid[solved:])
    y_end, y_mid = y_end[:solved], y_mid[:solved]
    if solved and _needs_grad(y, path, act, velocity, m):
        at = rows(solved)
        with torch.no_grad():
            jac = residuals(y_end, y_mid, at)[1]
        d_end = _window_update(jac, residuals(y_end, y_mid, at, with_jacobian=False)[0], beta)[1]
        y_end = y_end + (d_end - d_end.detach())  # its value stays the solved one
    return y_end, tail


def _guess(y, trend, tail, k: int) -> tuple:
    """A window's first iterates for k steps from the state ``y``: the
    iterates ``tail`` left by the window before (up to its first non-finite
    step), then the line from the last of them with the slope ``trend``
    per step."""
    if tail is not None:
        finite = torch.isfinite(tail[0]).flatten(1).all(1) & torch.isfinite(tail[1]).flatten(1).all(1)
        kept = min(int(finite.cumprod(0).sum()), k)
        tail = tail[0][:kept], tail[1][:kept]
    if tail is None or not len(tail[0]):
        base, tail = y.detach(), (y.detach()[None][:0],) * 2
    else:
        base = tail[0][-1]
    steps = torch.arange(1, k - len(tail[0]) + 1, dtype=y.dtype, device=y.device).view(-1, *(1,) * y.dim())
    return torch.cat([tail[0], base + steps * trend]), torch.cat([tail[1], base + (steps - 1.0 + _GAMMA) * trend])


def _steps(y, end, path, act, velocity, dt: float, m: _Muscle, tendon: str) -> tuple[list, tuple]:
    """TR-BDF2 steps from the state ``y`` at the sample ``end`` (path length,
    activation and its drive) through the samples ``path`` and ``act`` (T,
    N), the path's velocity over each step ``velocity`` (T, N): the T
    states, and the last sample. Small batches (:func:`windowed`) are solved
    a window of steps at a time (:func:`_window`, from the trend of the last
    step), others step by step (:func:`_step`), as is a step that a window
    leaves unsolved."""
    states: list = []
    n, total, tail, before = 0, path.shape[0], None, y
    span = min(max(WINDOW_ELEMENTS // y.shape[0], WINDOW_STEPS[0]), WINDOW_STEPS[1]) if windowed(y.shape[0]) else 0
    while n < total:
        solved: list = []
        if span:
            rows = slice(n, min(n + span, total))
            guess = _guess(y, (y - before).detach(), tail, rows.stop - n)
            window, tail = _window(y, guess, end, path[rows], act[rows], velocity[rows], dt, m, tendon)
            solved = list(window.unbind(0))
        if solved:
            states.extend(solved)
            n += len(solved)
        else:
            states.append(_step(y, end, (path[n], act[n], _drive(act[n], m)), velocity[n], dt, m, tendon))
            n, tail = n + 1, None
        before, y = (states[-2] if len(states) > 1 else y), states[-1]
        end = (path[n - 1], act[n - 1], _drive(act[n - 1], m))
    return states, end


def _integrate(path, act, dt: float, params: VexatParams, tendon: str) -> torch.Tensor:
    """The (T, N, S) states of a checked trial (:func:`_trial`), one TR-BDF2 step per interval (:func:`_steps`)."""
    y, _ = equilibrium(path[0], act[0], params, tendon)
    m = _muscle(params, y)
    first = (path[0], act[0], _drive(act[0], m))
    states, _ = _steps(y, first, path[1:], act[1:], _path_velocity(path, dt)[1:], dt, m, tendon)
    return torch.stack([y, *states])


def integrate(
    lmt: torch.Tensor | np.ndarray,
    activation: torch.Tensor | np.ndarray,
    *,
    dt: float,
    params: VexatParams | None = None,
    tendon: str = "elastic",
) -> torch.Tensor:
    """The state at every sample of a trial, as :func:`simulate` steps it:
    (T, N, S) for (T, N) inputs, (T, S) for (T,) ones (S = 4 for the
    elastic tendon, 3 for the rigid one; see the module). What
    :func:`derivative` (with the path velocity of :func:`simulate`: constant
    over each step) and :func:`stored_energy` read."""
    dt, params, path, act, shape = _trial(lmt, activation, dt, params, tendon)
    states = _integrate(path, act, dt, params, tendon)
    return states.reshape(*shape, states.shape[-1])


def simulate(
    lmt: torch.Tensor | np.ndarray,
    activation: torch.Tensor | np.ndarray,
    *,
    dt: float,
    params: VexatParams | None = None,
    tendon: str = "elastic",
):
    """Simulate VEXAT muscles driven by a prescribed path length and activation.

    Args:
        lmt: musculotendon path length, m, (T, N) (or (T,)), sampled every ``dt``.
        activation: in [0, 1], the shape of ``lmt``.
        dt: sample interval, s; each interval is one TR-BDF2 step (second
            order and L-stable: the sliding mode is stiff, λ ≈ −3000/s).
        params: the muscles (default :meth:`VexatParams.cat_soleus` for ``tendon``).
        tendon: "elastic" or "rigid".

    Returns a :class:`~aflc_gym.simulation.Trajectory` (its ``activation``
    the input), from rest at the first sample (:func:`equilibrium`). Between
    samples the path length and activation are linear. Differentiable with
    respect to the inputs and tensor parameters. :func:`integrate` gives
    the states.
    """
    dt, params, path, act, shape = _trial(lmt, activation, dt, params, tendon)
    states = _integrate(path, act, dt, params, tendon)
    m = _muscle(params, states)
    # The outputs of every sample in one call: the derivative is elementwise over its leading dimensions.
    out = _evaluate(states, path, _path_velocity(path, dt), _drive(act, m), m, tendon, False)[1]
    force, fiber_length, fiber_velocity, pennation, tendon_length = (x.reshape(shape) for x in out[:5])
    time = torch.arange(shape[0], dtype=path.dtype, device=path.device) * dt
    return Trajectory(time, force, fiber_length, fiber_velocity, act.reshape(shape), pennation, tendon_length)
