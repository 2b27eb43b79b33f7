"""Musculotendon parameters in SI units, batched over muscles."""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import torch

from .curves import ActiveForceLengthCurve, FiberForceLengthCurve, ForceVelocityCurve, TendonForceLengthCurve

__all__ = ["MuscleParams"]

# name: (lower bound, upper bound, lower bound open?, upper bound open?, unit)
_RANGES = {
    "max_isometric_force": (0.0, math.inf, True, True, "N"),
    "optimal_fiber_length": (0.0, math.inf, True, True, "m"),
    "tendon_slack_length": (0.0, math.inf, True, True, "m"),
    "pennation_angle": (0.0, math.pi / 2, False, True, "rad"),
    "max_contraction_velocity": (0.0, math.inf, True, True, "optimal fiber lengths/s"),
    "activation_time_constant": (0.0, math.inf, True, True, "s"),
    "deactivation_time_constant": (0.0, math.inf, True, True, "s"),
    "minimum_activation": (0.0, 1.0, False, True, "1"),
    "maximum_pennation_angle": (0.0, math.pi / 2, True, True, "rad"),
}


@dataclass(eq=False)
class MuscleParams:
    """Parameters of one muscle or of a batch of N different muscles.

    Every numeric field is a float or a tensor of shape (N,): a batch may mix
    muscles, and a tensor with ``requires_grad`` receives gradients from
    :func:`aflc_gym.simulate`. Defaults are OpenSim 4.6's
    ``Millard2012EquilibriumMuscle`` where it has one.

    The four curves are shared by the whole batch (normalised curves differ
    little between muscles; per-muscle curves would need per-muscle tables).
    Each model uses them as OpenSim 4.6 does for that variant (see
    :data:`aflc_gym.MODELS`).

    Fields:
        max_isometric_force: f_o, N.
        optimal_fiber_length: l_opt, m.
        tendon_slack_length: l_s, m.
        pennation_angle: α_opt, pennation at l_opt, rad, in [0, π/2).
        max_contraction_velocity: v_max, optimal fiber lengths per second.
        activation_time_constant, deactivation_time_constant: τ_act, τ_deact, s.
        minimum_activation: lower clamp of activation and excitation, as in OpenSim.
        maximum_pennation_angle: rad; with the active force-length curve's
            minimum active length it sets the minimum fiber length.
    """

    max_isometric_force: float | torch.Tensor
    optimal_fiber_length: float | torch.Tensor
    tendon_slack_length: float | torch.Tensor
    pennation_angle: float | torch.Tensor = 0.0
    max_contraction_velocity: float | torch.Tensor = 10.0
    activation_time_constant: float | torch.Tensor = 0.010
    deactivation_time_constant: float | torch.Tensor = 0.040
    minimum_activation: float | torch.Tensor = 0.01
    maximum_pennation_angle: float | torch.Tensor = math.acos(0.1)
    active_force_length: ActiveForceLengthCurve = field(default_factory=ActiveForceLengthCurve)
    force_velocity: ForceVelocityCurve = field(default_factory=ForceVelocityCurve)
    passive_force_length: FiberForceLengthCurve = field(default_factory=FiberForceLengthCurve)
    tendon_force_length: TendonForceLengthCurve = field(default_factory=TendonForceLengthCurve)

    def __post_init__(self):
        for name, (lo, hi, lo_open, hi_open, unit) in _RANGES.items():
            value = getattr(self, name)
            if isinstance(value, torch.Tensor):
                if value.dim() > 1:
                    raise ValueError(f"{name} must be a float or a tensor of shape (N,), got shape {tuple(value.shape)}")
                v = value.detach().double()
            elif isinstance(value, (int, float)) and not isinstance(value, bool):
                v = torch.tensor(float(value), dtype=torch.float64)
            else:
                raise TypeError(f"{name} must be a float or a torch.Tensor, got {type(value).__name__}")
            ok = torch.isfinite(v) & ((v > lo) if lo_open else (v >= lo)) & ((v < hi) if hi_open else (v <= hi))
            if not bool(ok.all()):
                bad = v[~ok].reshape(-1)[0].item()
                lb, rb = ("(" if lo_open else "["), (")" if hi_open else "]")
                raise ValueError(f"{name} must be in {lb}{lo:g}, {hi:g}{rb} {unit}, got {bad:g}")
        if not bool((torch.as_tensor(self.pennation_angle) < torch.as_tensor(self.maximum_pennation_angle)).all()):
            raise ValueError("pennation_angle must be smaller than maximum_pennation_angle")
        for name, cls in [
            ("active_force_length", ActiveForceLengthCurve),
            ("force_velocity", ForceVelocityCurve),
            ("passive_force_length", FiberForceLengthCurve),
            ("tendon_force_length", TendonForceLengthCurve),
        ]:
            if not isinstance(getattr(self, name), cls):
                raise TypeError(f"{name} must be a {cls.__name__}")

    @classmethod
    def cat_soleus(cls, **overrides) -> "MuscleParams":
        """The benchmark muscle: an adult cat soleus.

        l_opt = 38 mm and l_s = 27 mm (Scott & Loeb 1995), α_opt = 7° (Sacks &
        Roy 1982), v_max = 4.65 l_opt/s (Scott, Brown & Loeb 1996), tendon
        stiffness 30 f_o per unit strain at f_o (Scott & Loeb 1995).

        f_o = 22 N is a chosen scale, not a fitted value: it is of the order of
        the tetanic force of the cat soleus, and every error this project
        reports is normalised by f_o, so the tables do not depend on it.
        """
        kw = dict(
            max_isometric_force=22.0,
            optimal_fiber_length=0.038,
            tendon_slack_length=0.027,
            pennation_angle=math.radians(7.0),
            max_contraction_velocity=4.65,
            tendon_force_length=TendonForceLengthCurve(stiffness_at_one_norm_force=30.0),
        )
        kw.update(overrides)
        return cls(**kw)

    def reference_mt_length(self, tendon_stretch: float = 1.03) -> float:
        """MT length (m) with the fiber at l_opt and the tendon at
        ``tendon_stretch`` × l_s: near the length of maximal active force,
        where the benchmark trials and the environment's MT length sit."""
        if self.batch_size() is not None:
            raise ValueError("reference_mt_length needs a single muscle (float fields)")
        return float(self.optimal_fiber_length) * math.cos(float(self.pennation_angle)) + tendon_stretch * float(self.tendon_slack_length)

    def numeric_fields(self) -> list[str]:
        return list(_RANGES)

    def replace(self, **changes) -> "MuscleParams":
        return dataclasses.replace(self, **changes)

    def batch_size(self) -> int | None:
        """N when any field is a tensor of shape (N,), else None."""
        sizes = {getattr(self, n).shape[0] for n in _RANGES if isinstance(getattr(self, n), torch.Tensor) and getattr(self, n).dim() == 1}
        if len(sizes) > 1:
            raise ValueError(f"MuscleParams fields have different batch sizes {sorted(sizes)}")
        return sizes.pop() if sizes else None
