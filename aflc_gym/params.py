"""Musculotendon parameters in SI units, batched over muscles."""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np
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

# Upper bounds on lengths no muscle reaches (the longest fibers, in the human
# sartorius, are ~0.5 m): above them a value is taken to be in the wrong unit.
_PLAUSIBLE_LENGTHS_M = {"optimal_fiber_length": 1.0, "tendon_slack_length": 2.0}


def _curve_key(curve) -> tuple:
    """A curve's type and parameters: what makes two curves the same."""
    return (type(curve), dataclasses.astuple(curve))


def _reference_mt_length(p, tendon_stretch: float) -> float:
    """MT length (m) of a single muscle ``p`` (fields ``optimal_fiber_length``,
    ``pennation_angle``, ``tendon_slack_length``) with the fiber at l_opt and
    the tendon at ``tendon_stretch`` × l_s."""
    along = float(p.optimal_fiber_length) * math.cos(float(p.pennation_angle))
    return along + tendon_stretch * float(p.tendon_slack_length)


class JsonFile:
    """``save`` and ``load`` as JSON, through the class's ``to_dict`` and ``from_dict``."""

    def save(self, path) -> None:
        """Write :meth:`to_dict` as JSON to ``path``."""
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")  # type: ignore[attr-defined]

    @classmethod
    def load(cls, path):
        """Read parameters written by :meth:`save` (or by hand; see :meth:`to_dict` for the units)."""
        return cls.from_dict(read_json(path), source=str(path))  # type: ignore[attr-defined]


def read_json(path):
    """The JSON document in ``path``; a syntax error names the file, line and column."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}, line {e.lineno}, column {e.colno}: {e.msg}") from None


def check_fields(d, fields, source: str, also=()) -> None:
    """Refuse ``d`` unless it is a dict whose keys are among ``fields`` (or ``also``, unlisted), naming the others."""
    if not isinstance(d, dict):
        raise ValueError(f"{source}: expected a JSON object, got {type(d).__name__}")
    unknown = sorted(set(d) - set(fields) - set(also))
    if unknown:
        raise ValueError(f"{source}: unknown field(s) {', '.join(unknown)}; the fields are {', '.join(fields)}")


@dataclass(eq=False, frozen=True)
class MuscleParams(JsonFile):
    """Parameters of one muscle or of a batch of N different muscles.

    Every numeric field is a float or a tensor of shape (N,): a batch may mix
    muscles, and a tensor with ``requires_grad`` receives gradients from
    :func:`aflc_gym.simulate`. Defaults are OpenSim 4.6's
    ``Millard2012EquilibriumMuscle`` where it has one.

    The four curves are shared by the whole batch (normalised curves differ
    little between muscles; per-muscle curves would need per-muscle tables).
    Each model uses them as OpenSim 4.6 does for that variant (see
    :data:`aflc_gym.MODELS`).

    Frozen, as the curves are: :meth:`replace` makes a changed copy.
    Compares by value, so a preset saved and loaded equals the original.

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
            # NumPy users pass np.float64 scalars and arrays: take them as floats and tensors.
            if isinstance(value, np.ndarray):
                if value.dtype == object or not np.issubdtype(value.dtype, np.number):
                    raise TypeError(f"{name} must be numeric, got a NumPy array of dtype {value.dtype}")
                value = float(value) if value.ndim == 0 else torch.as_tensor(value, dtype=torch.float64)
                object.__setattr__(self, name, value)
            elif isinstance(value, (np.floating, np.integer)):
                value = float(value)
                object.__setattr__(self, name, value)
            if isinstance(value, torch.Tensor):
                if value.dim() > 1:
                    raise ValueError(
                        f"{name} must be a float or a tensor of shape (N,), got shape {tuple(value.shape)}"
                    )
                v = value.detach().double()
            elif isinstance(value, (int, float)) and not isinstance(value, bool):
                v = torch.tensor(float(value), dtype=torch.float64)
            else:
                raise TypeError(f"{name} must be a number, a NumPy array or a torch.Tensor, got {value!r}")
            ok = torch.isfinite(v) & ((v > lo) if lo_open else (v >= lo)) & ((v < hi) if hi_open else (v <= hi))
            if not bool(ok.all()):
                bad = v[~ok].reshape(-1)[0].item()
                lb, rb = ("(" if lo_open else "["), (")" if hi_open else "]")
                raise ValueError(f"{name} must be in {lb}{lo:g}, {hi:g}{rb} {unit}, got {bad:g}")
        alpha = torch.as_tensor(self.pennation_angle, dtype=torch.float64).detach()
        alpha_max = torch.as_tensor(self.maximum_pennation_angle, dtype=torch.float64).detach()
        bad = ~(alpha < alpha_max)
        if bool(bad.any()):
            a, b = torch.broadcast_tensors(alpha, alpha_max)
            a, b = a[bad].reshape(-1)[0].item(), b[bad].reshape(-1)[0].item()
            raise ValueError(f"pennation_angle ({a:g} rad) must be smaller than maximum_pennation_angle ({b:g} rad)")
        for name, cls in self._CURVES.items():
            if not isinstance(getattr(self, name), cls):
                raise TypeError(f"{name} must be a {cls.__name__}")
        self.batch_size()  # the fields' batch sizes agree
        # A length in mm passes every range above and gives forces 1e3-1e5x too large.
        for name, most in _PLAUSIBLE_LENGTHS_M.items():
            longest = float(torch.as_tensor(getattr(self, name)).detach().max())
            if longest > most:
                raise ValueError(
                    f"{name} is {longest:g} m, over {most:g} m: lengths are in metres "
                    f"(a length in mm is that number / 1000, e.g. {longest / 1000:g} m)"
                )

    def __eq__(self, other) -> bool:
        """Equal values: numeric fields (a float equals only a float, a
        tensor a tensor of the same shape and values) and curves."""
        if type(other) is not type(self):
            return NotImplemented
        for name in _RANGES:
            a, b = getattr(self, name), getattr(other, name)
            if isinstance(a, torch.Tensor) != isinstance(b, torch.Tensor):
                return False
            if isinstance(a, torch.Tensor):
                if a.shape != b.shape or not torch.equal(a.detach().cpu().double(), b.detach().cpu().double()):
                    return False
            elif a != b:
                return False
        return all(_curve_key(getattr(self, name)) == _curve_key(getattr(other, name)) for name in self._CURVES)

    def __hash__(self) -> int:
        # Tensor fields hash by shape only (their values may change in place); equal objects hash equal.
        return hash(
            tuple(tuple(v.shape) if isinstance(v, torch.Tensor) else v for v in (getattr(self, n) for n in _RANGES))
            + tuple(_curve_key(getattr(self, n)) for n in self._CURVES)
        )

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
        kw: dict = dict(
            max_isometric_force=22.0,
            optimal_fiber_length=0.038,
            tendon_slack_length=0.027,
            pennation_angle=math.radians(7.0),
            max_contraction_velocity=4.65,
            tendon_force_length=TendonForceLengthCurve(stiffness_at_one_norm_force=30.0),
        )
        kw.update(overrides)
        return cls(**kw)

    @classmethod
    def cat_soleus_scott1996(cls, **overrides) -> "MuscleParams":
        """:meth:`cat_soleus` with its active force-length, passive force-length
        and force-velocity curves refitted to Scott, Brown & Loeb 1996 (Figs.
        3A, 4A; real cat-soleus data, specimens S8-S12).

        A FIT, offered as an alternative: the default preset, the benchmark and
        the environment do not use it. ``aflc-gym validate --experiments
        tetanic`` reproduces the shipped file (``data/real/cat_soleus_scott1996.json``)
        and prints the fit's RMSE and standard errors. The active curve is
        stored as the damped models use it (minimum 0).
        """
        from .realdata import real_data_dir

        return cls.load(real_data_dir() / "cat_soleus_scott1996.json").replace(**overrides)

    def reference_mt_length(self, tendon_stretch: float = 1.03) -> float:
        """MT length (m) with the fiber at l_opt and the tendon at
        ``tendon_stretch`` × l_s: near the length of maximal active force,
        where the benchmark trials and the environment's MT length sit."""
        if self.batch_size() is not None:
            raise ValueError("reference_mt_length needs a single muscle (float fields)")
        return _reference_mt_length(self, tendon_stretch)

    def numeric_fields(self) -> list[str]:
        return list(_RANGES)

    def replace(self, **changes) -> "MuscleParams":
        return dataclasses.replace(self, **changes)

    def batch_size(self) -> int | None:
        """N when any field is a tensor of shape (N,), else None."""
        sizes = {
            getattr(self, n).shape[0]
            for n in _RANGES
            if isinstance(getattr(self, n), torch.Tensor) and getattr(self, n).dim() == 1
        }
        if len(sizes) > 1:
            raise ValueError(f"MuscleParams fields have different batch sizes {sorted(sizes)}")
        return sizes.pop() if sizes else None

    # ------------------------------------------------------------------
    # JSON: numeric fields in SI units (lists for batched fields), each curve
    # as its named OpenSim parameters.
    # ------------------------------------------------------------------

    _CURVES: ClassVar[dict] = {
        "active_force_length": ActiveForceLengthCurve,
        "force_velocity": ForceVelocityCurve,
        "passive_force_length": FiberForceLengthCurve,
        "tendon_force_length": TendonForceLengthCurve,
    }

    def to_dict(self) -> dict:
        """A JSON-ready dict: numeric fields (SI units; lists for (N,) tensors),
        ``units``, and each curve's parameters by name."""
        out: dict = {"units": {n: r[4] for n, r in _RANGES.items()}}
        for n in _RANGES:
            v = getattr(self, n)
            out[n] = v.detach().cpu().double().tolist() if isinstance(v, torch.Tensor) else float(v)
        for n in self._CURVES:
            out[n] = dataclasses.asdict(getattr(self, n))
        return out

    @classmethod
    def from_dict(cls, d: dict, source: str = "MuscleParams") -> "MuscleParams":
        """Inverse of :meth:`to_dict`; unknown keys raise ``ValueError`` naming them."""
        check_fields(d, sorted([*_RANGES, *cls._CURVES]), source, also=("units",))
        kw: dict = {}
        for n in _RANGES:
            if n in d:
                kw[n] = torch.tensor(d[n], dtype=torch.float64) if isinstance(d[n], list) else d[n]
        for n, curve in cls._CURVES.items():
            if n in d:
                try:
                    kw[n] = curve(**d[n])
                except (TypeError, ValueError) as e:
                    raise ValueError(f"{source}: {n}: {e}") from None
        try:
            return cls(**kw)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{source}: {e}") from None
