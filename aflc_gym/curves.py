"""Millard 2012 muscle curves as in OpenSim 4.6, exact and fast.

Every curve is a chain of quintic Bezier "corners" built from a few named,
physical parameters (Millard et al. 2013, appendix; OpenSim's
``SmoothSegmentedFunctionFactory``), continued as straight lines beyond its
end knots. All inputs and outputs are normalised: lengths by the optimal
fiber length (fiber curves) or the tendon slack length (tendon curve),
velocities by the maximum contraction velocity, forces by the maximum
isometric force.

Two evaluation paths:

* ``curve.exact(x)``: the Bezier curve itself, float64, solving x(u) = x by
  safeguarded Newton. Used to build tables and in tests; it matches OpenSim to
  round-off.
* ``curve(x)`` / ``curve.value_and_slope(x)``: a cubic Hermite table sampled
  once from the exact curve on a uniform grid (exact value and slope at every
  knot, so the interpolant is C1). One floor, a gather per coefficient and
  one Horner per element, in the dtype and on the device of ``x``,
  differentiable. Its
  measured error against the exact curve is below 1e-7 (see
  ``tests/test_curves.py``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import math
import os
import zipfile
from collections import OrderedDict
from dataclasses import dataclass, fields
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from .cache import cache_dir, written_beside

__all__ = [
    "CurveBank",
    "curve_bank",
    "read_curves",
    "ActiveForceLengthCurve",
    "ForceVelocityCurve",
    "FiberForceLengthCurve",
    "TendonForceLengthCurve",
    "active_force_length",
    "force_velocity",
    "passive_force_length",
    "tendon_force_length",
]


def _corner(x0, y0, dydx0, x1, y1, dydx1, curviness):
    """Six control points of one quintic Bezier corner (OpenSim's
    ``calcQuinticBezierCornerControlPoints``): P1 = P2 and P3 = P4 sit a
    fraction ``c = 0.1 + 0.8 curviness`` of the way to where the two end
    tangents meet."""
    c = 0.1 + 0.8 * curviness
    if abs(dydx0 - dydx1) > math.sqrt(2.220446049250313e-16):
        xc = (y1 - y0 - x1 * dydx1 + x0 * dydx0) / (dydx0 - dydx1)
    else:
        xc = 0.5 * (x0 + x1)
    yc = (xc - x1) * dydx1 + y1
    p1 = (x0 + c * (xc - x0), y0 + c * (yc - y0))
    p3 = (x1 + c * (xc - x1), y1 + c * (yc - y1))
    return [(x0, y0), p1, p1, p3, p3, (x1, y1)]


def _bernstein5(u: torch.Tensor, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Value and d/du of quintic Beziers; ``p`` has shape (..., 6)."""
    # Powers by products: Tensor.pow with a float exponent is ~10x slower,
    # and this runs on every table sample.
    v = 1.0 - u
    u2, v2 = u * u, v * v
    u3, v3 = u2 * u, v2 * v
    u4, v4 = u3 * u, v3 * v
    p0, p1, p2, p3, p4, p5 = p.unbind(-1)
    value = (v4 * v) * p0 + 5 * u * v4 * p1 + 10 * u2 * v3 * p2 + 10 * u3 * v2 * p3 + 5 * u4 * v * p4 + (u4 * u) * p5
    # d/du of a quintic Bezier: 5 × the quartic Bezier of the differences.
    d0, d1, d2, d3, d4 = p1 - p0, p2 - p1, p3 - p2, p4 - p3, p5 - p4
    slope = 5 * (v4 * d0 + 4 * u * v3 * d1 + 6 * u2 * v2 * d2 + 4 * u3 * v * d3 + u4 * d4)
    return value, slope


#: Built tables, keyed by curve type and parameters (and device, dtype). Fits
#: that vary a curve parameter make a new table per value, so the cache keeps
#: only the most recent _TABLES_KEPT entries.
_TABLES: OrderedDict = OrderedDict()
_TABLES_KEPT = 64


def _remember(key, value):
    _TABLES[key] = value
    while len(_TABLES) > _TABLES_KEPT:
        _TABLES.popitem(last=False)
    return value


#: Bytes of tables kept on disk, in ``cache_dir() / "tables"``; beyond this
#: the least recently used are removed. A fit that varies a curve parameter
#: stores one per value: a run of ``aflc-gym validate`` stores 316 (107 MB
#: in all), all kept, so that the next run builds none.
_STORED_BYTES = 256 * 2**20


@functools.cache
def _version() -> str:
    """What a stored table depends on beyond its curve: this module's source and torch."""
    return f"torch {torch.__version__}; curves {hashlib.sha256(Path(__file__).read_bytes()).hexdigest()}"


def _store(path: Path, table: torch.Tensor, meta: list) -> None:
    """Write a table to ``path``, then prune the least recently used beyond
    ``_STORED_BYTES`` (a table read is touched). A cache that cannot be
    written only costs the next process the build."""
    try:
        with written_beside(path) as tmp:
            np.savez(tmp, table=table.numpy(), meta=np.array(meta, dtype=np.float64))
        stored = sorted(((p, p.stat()) for p in path.parent.glob("*.npz")), key=lambda e: -e[1].st_mtime)
        total = 0
        for old, stat in stored:
            total += stat.st_size
            if total > _STORED_BYTES:
                old.unlink(missing_ok=True)
    except OSError:
        pass


class Curve:
    """A smooth segmented curve: quintic Bezier corners, linear beyond the ends.

    Subclasses are dataclasses of named parameters whose ``_corners()`` returns
    the list of corners; everything else (exact evaluation, the fast table) is
    shared here.
    """

    #: Largest error the Hermite table may have against the exact curve, in
    #: value and in slope; the table is refined until it is met.
    _table_value_tol = 1e-10
    _table_slope_tol = 1e-7
    # Derived from the parameters in __post_init__ (not dataclass fields).
    _px: torch.Tensor
    _py: torch.Tensor
    _x_knots: torch.Tensor
    _resolved: dict
    _banks: dict
    _xs: torch.Tensor

    def __post_init__(self):
        self._validate()
        pts = torch.tensor([_corner(*c) for c in self._corners()], dtype=torch.float64)
        # Frozen, as a table is built from the parameters once; these are derived.
        object.__setattr__(self, "_px", pts[..., 0])  # (segments, 6)
        object.__setattr__(self, "_py", pts[..., 1])
        object.__setattr__(self, "_x_knots", torch.cat([self._px[:, 0], self._px[-1:, 5]]))
        object.__setattr__(self, "_resolved", {})
        object.__setattr__(self, "_banks", {})

    def _validate(self):
        """Subclasses raise ValueError for parameters outside the valid range."""

    @property
    def x_range(self) -> tuple[float, float]:
        """First and last knot: the curve is linear outside this interval."""
        return float(self._x_knots[0]), float(self._x_knots[-1])

    #: Samples of u per segment for the starting guess of the x(u) = x solve.
    _U_SAMPLES = 64

    def _x_of_u_samples(self) -> torch.Tensor:
        """x(u) at u = i / _U_SAMPLES on every segment, end to end: one globally
        increasing sequence (each segment is monotone and they share ends)."""
        if not hasattr(self, "_xs"):
            u = torch.linspace(0.0, 1.0, self._U_SAMPLES + 1, dtype=torch.float64)
            xs, _ = _bernstein5(u[None, :], self._px[:, None, :])
            object.__setattr__(self, "_xs", torch.cat([xs[:, :-1].reshape(-1), xs[-1:, -1]]))
        return self._xs

    def exact(self, x) -> tuple[torch.Tensor, torch.Tensor]:
        """Value and slope of the Bezier curve itself, in float64."""
        x = torch.as_tensor(x, dtype=torch.float64)
        flat = x.reshape(-1)
        xin = flat.clamp(self._x_knots[0], self._x_knots[-1])
        # Bracket each x between two samples of x(u) and start Newton from the
        # linear interpolant: a few rounds then reach round-off, instead of
        # dozens from the segment's midpoint.
        xs, k = self._x_of_u_samples(), self._U_SAMPLES
        j = (torch.searchsorted(xs, xin, right=True) - 1).clamp(0, len(xs) - 2)
        seg = torch.div(j, k, rounding_mode="floor")
        px, py = self._px[seg], self._py[seg]
        i = (j - seg * k).double()
        x0s, x1s = xs[j], xs[j + 1]
        lo, hi = i / k, (i + 1) / k
        u = (i + ((xin - x0s) / (x1s - x0s)).clamp(0, 1)) / k
        # x(u) is monotone on every segment: Newton, falling back to bisection
        # whenever a step leaves the bracket, until x(u) = x to a few ulps (u
        # itself may then still cycle at round-off where dx/du is small).
        tol = 4 * torch.finfo(torch.float64).eps * (1.0 + xin.abs())
        for _ in range(60):
            xu, dxu = _bernstein5(u, px)
            err = xu - xin
            if bool((err.abs() <= tol).all()):
                break
            lo = torch.where(err < 0, u, lo)
            hi = torch.where(err > 0, u, hi)
            step = u - err / dxu
            # Inclusive bounds: a converged step may land on a bracket end.
            u = torch.where((step >= lo) & (step <= hi), step, 0.5 * (lo + hi))
        else:  # u moved after the last dx/du: the slope needs its own
            _, dxu = _bernstein5(u, px)
        yu, dyu = _bernstein5(u, py)
        slope = dyu / dxu
        x0, x1 = self._x_knots[0], self._x_knots[-1]
        y0, y1 = self._py[0, 0], self._py[-1, 5]
        s0 = (self._py[0, 1] - self._py[0, 0]) / (self._px[0, 1] - self._px[0, 0])
        s1 = (self._py[-1, 5] - self._py[-1, 4]) / (self._px[-1, 5] - self._px[-1, 4])
        value = torch.where(flat < x0, y0 + s0 * (flat - x0), torch.where(flat > x1, y1 + s1 * (flat - x1), yu))
        slope = torch.where(flat < x0, s0, torch.where(flat > x1, s1, slope))
        return value.reshape(x.shape), slope.reshape(x.shape)

    def _hermite(self, k: int) -> tuple[torch.Tensor, float]:
        """Cubic Hermite coefficients (k, 4) in local t in [0, 1] on k intervals."""
        x0, x1 = self.x_range
        h = (x1 - x0) / k
        y, s = self.exact(torch.linspace(x0, x1, k + 1, dtype=torch.float64))
        m = s * h
        coef = torch.stack(
            [y[:-1], m[:-1], 3 * (y[1:] - y[:-1]) - 2 * m[:-1] - m[1:], 2 * (y[:-1] - y[1:]) + m[:-1] + m[1:]],
            dim=-1,
        )
        return coef, h

    def _build_table(self) -> tuple[torch.Tensor, float, float, bool]:
        x0, x1 = self.x_range
        k = 64
        while True:
            coef, h = self._hermite(k)
            t = torch.tensor([0.125, 0.25, 0.375, 0.5, 0.625, 0.75, 0.875], dtype=torch.float64)
            xs = (x0 + (torch.arange(k, dtype=torch.float64)[:, None] + t) * h).reshape(-1)
            y, s = self.exact(xs)
            tt = t.repeat(k)
            c = coef.repeat_interleave(len(t), 0)
            yv = c[:, 0] + tt * (c[:, 1] + tt * (c[:, 2] + tt * c[:, 3]))
            sv = (c[:, 1] + tt * (2 * c[:, 2] + tt * 3 * c[:, 3])) / h
            ev, es = float((yv - y).abs().max()), float((sv - s).abs().max())
            if (ev < self._table_value_tol and es < self._table_slope_tol) or k >= 2**20:
                break
            # Cubic Hermite errors fall as h^4 (value) and h^3 (slope): jump to
            # the power of two they predict instead of doubling through each.
            need = max(k * (ev / self._table_value_tol) ** 0.25, k * (es / self._table_slope_tol) ** (1 / 3))
            k = min(2**20, max(2 * k, 2 ** math.ceil(math.log2(need))))
        y0, m0 = coef[0, 0], coef[0, 1]
        y1 = coef[-1].sum()
        m1 = coef[-1, 1] + 2 * coef[-1, 2] + 3 * coef[-1, 3]
        # Two linear rows for the extrapolation, written in the same local t so
        # the same gathers and Horner serve every x: the left row is used with
        # t = u + 1 (t = 1 at the first knot), the right row with t = u - k.
        left = torch.stack([y0 - m0, m0, torch.zeros(()), torch.zeros(())]).double()[None]
        right = torch.stack([y1, m1, torch.zeros(()), torch.zeros(())]).double()[None]
        # A curve that is >= 0 everywhere (knots and both extrapolations) is
        # clamped at 0: the Hermite cubic can dip ~1e-9 below a zero-curvature
        # foot, and a force must not go negative.
        nonnegative = bool(coef[:, 0].min() > -1e-12 and m0 < 1e-12 and m1 > -1e-12)
        return torch.cat([left, coef, right]), x0, 1.0 / h, nonnegative

    def _table(self, device, dtype) -> tuple[torch.Tensor, float, float, bool]:
        key = (device, dtype)
        if key not in self._resolved:
            if dtype not in (torch.float32, torch.float64):
                raise TypeError(
                    f"{type(self).__name__}: input dtype {dtype} is not supported; "
                    f"curves are evaluated in float32 or float64 (convert with .float() or .double())"
                )
            self._resolved[key] = self._shared_table(device, dtype)
        return self._resolved[key]

    def _shared_table(self, device, dtype):
        # Keyed by the parameters, so equal curves share one table.
        base = (type(self), dataclasses.astuple(self))  # type: ignore[call-overload]  # subclasses are dataclasses
        key = base + (torch.device(device), dtype)
        if key in _TABLES:
            return _TABLES[key]
        table, x0, inv_h, nonneg = _TABLES[base] if base in _TABLES else _remember(base, self._stored_table())
        return _remember(key, (table.to(device=device, dtype=dtype), x0, inv_h, nonneg))

    def _stored_table(self) -> tuple[torch.Tensor, float, float, bool]:
        """:meth:`_build_table`, kept on disk keyed by the curve's type and
        parameters, the tolerances and :func:`_version`: a new process
        loads it in about a millisecond instead of building it (0.03-0.14 s
        a curve on this 2-core CPU)."""
        text = (
            f"{_version()}\n{type(self).__module__}.{type(self).__qualname__}"
            f"{dataclasses.astuple(self)!r}\n"  # type: ignore[call-overload]  # subclasses are dataclasses
            f"{self._table_value_tol!r} {self._table_slope_tol!r}"
        )
        path = cache_dir() / "tables" / f"{hashlib.sha256(text.encode()).hexdigest()[:32]}.npz"
        try:
            with np.load(path) as f:
                table, (x0, inv_h, nonnegative) = torch.from_numpy(f["table"]), f["meta"].tolist()
            with contextlib.suppress(OSError):  # used now: pruned last
                os.utime(path)
            return table, x0, inv_h, bool(nonnegative)
        except (OSError, ValueError, KeyError, zipfile.BadZipFile):  # absent, or unreadable: built (again)
            pass
        table, x0, inv_h, nonnegative = self._build_table()
        _store(path, table, [x0, inv_h, float(nonnegative)])
        return table, x0, inv_h, nonnegative

    def value_and_slope(self, x) -> tuple[torch.Tensor, torch.Tensor]:
        """Fast value and slope (d value / d x) from the Hermite table, as
        tensors of ``x``'s shape. ``x`` is a float32 or float64 tensor, or a
        number or NumPy array (float32 arrays stay float32, the rest become
        float64)."""
        if not isinstance(x, torch.Tensor):
            x = (
                torch.as_tensor(x)
                if isinstance(x, np.ndarray) and x.dtype == np.float32
                else torch.as_tensor(x).double()
            )
        (value,), (slope,) = read_curves(self._bank(x.device, x.dtype), (x,))
        return value, slope

    def _bank(self, device, dtype) -> "CurveBank":
        """This curve's table alone as a :class:`CurveBank`, kept on the curve."""
        key = (device, dtype)
        if key not in self._banks:
            self._banks[key] = curve_bank((self,), device, dtype)
        return self._banks[key]

    def __call__(self, x) -> torch.Tensor:
        """Fast value at ``x`` (as :meth:`value_and_slope`)."""
        return self.value_and_slope(x)[0]

    def __repr__(self):
        args = ", ".join(f"{f.name}={getattr(self, f.name)!r}" for f in fields(self))
        return f"{type(self).__name__}({args})"


def _check(name, value, lo, hi, lo_open=True, hi_open=True):
    ok_lo = value > lo if lo_open else value >= lo
    ok_hi = value < hi if hi_open else value <= hi
    if not (ok_lo and ok_hi and math.isfinite(value)):
        lb, rb = ("(" if lo_open else "["), (")" if hi_open else "]")
        raise ValueError(f"{name} must be in {lb}{lo}, {hi}{rb}, got {value}")


@dataclass(eq=False, repr=False, frozen=True)
class ActiveForceLengthCurve(Curve):
    """Active force-length f_L(l̃) of normalised fiber length l̃ = l_M/l_opt.

    Five corners: ascending limb from the minimum active length, shallow
    ascending limb, plateau rise to (1, 1), plateau fall, descending limb to
    the maximum active length. Never drops below ``minimum_value``.
    """

    min_active_norm_fiber_length: float = 0.4441
    transition_norm_fiber_length: float = 0.73
    max_active_norm_fiber_length: float = 1.8123
    shallow_ascending_slope: float = 0.8616
    minimum_value: float = 0.1

    def _validate(self):
        _check("min_active_norm_fiber_length", self.min_active_norm_fiber_length, 0, self.transition_norm_fiber_length)
        _check("transition_norm_fiber_length", self.transition_norm_fiber_length, self.min_active_norm_fiber_length, 1)
        _check("max_active_norm_fiber_length", self.max_active_norm_fiber_length, 1, math.inf)
        _check("shallow_ascending_slope", self.shallow_ascending_slope, 0, math.inf, lo_open=False)
        _check("minimum_value", self.minimum_value, 0, 1, lo_open=False)

    def _corners(self):
        x0, x1, x3 = (
            self.min_active_norm_fiber_length,
            self.transition_norm_fiber_length,
            self.max_active_norm_fiber_length,
        )
        x2, dydx, ylow, c = 1.0, self.shallow_ascending_slope, self.minimum_value, 1.0
        dx = 0.05 * x2
        xs = x2 - dx
        y0, y1 = 0.0, 1 - dydx * (xs - x1)
        dydx01 = 1.25 * (y1 - y0) / (x1 - x0)
        x01, y01 = x0 + 0.5 * (x1 - x0), y0 + 0.5 * (y1 - y0)
        x1s, y1s = x1 + 0.5 * (xs - x1), y1 + 0.5 * (1 - y1)
        y2, y3 = 1.0, 0.0
        x23, y23 = (x2 + dx) + 0.5 * (x3 - (x2 + dx)), y2 + 0.5 * (y3 - y2)
        dydx23 = (y3 - y2) / ((x3 - dx) - (x2 + dx))
        return [
            (x0, ylow, 0.0, x01, y01, dydx01, c),
            (x01, y01, dydx01, x1s, y1s, dydx, c),
            (x1s, y1s, dydx, x2, y2, 0.0, c),
            (x2, y2, 0.0, x23, y23, dydx23, c),
            (x23, y23, dydx23, x3, ylow, 0.0, c),
        ]


@dataclass(eq=False, repr=False, frozen=True)
class ForceVelocityCurve(Curve):
    """Force-velocity multiplier f_V(ṽ) of normalised fiber velocity
    ṽ = v_M/(v_max l_opt), negative when shortening; f_V(0) = 1.

    For the undamped equilibrium model both slopes at ±v_max must be > 0 so
    that f_V is strictly increasing (OpenSim requires the same).
    """

    concentric_slope_at_vmax: float = 0.0
    concentric_slope_near_vmax: float = 0.25
    isometric_slope: float = 5.0
    eccentric_slope_at_vmax: float = 0.0
    eccentric_slope_near_vmax: float = 0.15
    max_eccentric_velocity_force_multiplier: float = 1.4
    concentric_curviness: float = 0.6
    eccentric_curviness: float = 0.9

    def _validate(self):
        _check("concentric_slope_at_vmax", self.concentric_slope_at_vmax, 0, 1, lo_open=False)
        _check("concentric_slope_near_vmax", self.concentric_slope_near_vmax, 0, 1)
        fmax = self.max_eccentric_velocity_force_multiplier
        _check("max_eccentric_velocity_force_multiplier", fmax, 1, math.inf)
        _check("isometric_slope", self.isometric_slope, 1, math.inf)
        _check("eccentric_slope_at_vmax", self.eccentric_slope_at_vmax, 0, fmax - 1, lo_open=False)
        _check("eccentric_slope_near_vmax", self.eccentric_slope_near_vmax, 0, fmax - 1)
        _check("concentric_curviness", self.concentric_curviness, 0, 1, False, False)
        _check("eccentric_curviness", self.eccentric_curviness, 0, 1, False, False)

    def _corners(self):
        dc, dnc, diso = self.concentric_slope_at_vmax, self.concentric_slope_near_vmax, self.isometric_slope
        de, dne, fmax = (
            self.eccentric_slope_at_vmax,
            self.eccentric_slope_near_vmax,
            self.max_eccentric_velocity_force_multiplier,
        )
        cc, ce = self.concentric_curviness, self.eccentric_curviness
        xc, yc, xnc = -1.0, 0.0, -0.9
        ync = yc + 0.5 * dnc * (xnc - xc) + 0.5 * dc * (xnc - xc)
        xe, ye, xne = 1.0, fmax, 0.9
        yne = ye + 0.5 * dne * (xne - xe) + 0.5 * de * (xne - xe)
        return [
            (xc, yc, dc, xnc, ync, dnc, cc),
            (xnc, ync, dnc, 0.0, 1.0, diso, cc),
            (0.0, 1.0, diso, xne, yne, dne, ce),
            (xne, yne, dne, xe, ye, de, ce),
        ]


@dataclass(eq=False, repr=False, frozen=True)
class FiberForceLengthCurve(Curve):
    """Passive fiber force f_PE(l̃) of normalised fiber length; zero below
    1 + strain_at_zero_force."""

    strain_at_zero_force: float = 0.0
    strain_at_one_norm_force: float = 0.7
    stiffness_at_low_force: float = 0.2
    stiffness_at_one_norm_force: float = 2.0 / 0.7
    curviness: float = 0.75

    def _validate(self):
        e0, e1 = self.strain_at_zero_force, self.strain_at_one_norm_force
        _check("strain_at_one_norm_force", e1, e0, math.inf)
        _check("stiffness_at_one_norm_force", self.stiffness_at_one_norm_force, 1 / (e1 - e0), math.inf)
        _check("stiffness_at_low_force", self.stiffness_at_low_force, 0, 1 / (e1 - e0))
        _check("curviness", self.curviness, 0, 1, False, False)

    def _corners(self):
        x0, x1 = 1 + self.strain_at_zero_force, 1 + self.strain_at_one_norm_force
        klow, kiso, c = self.stiffness_at_low_force, self.stiffness_at_one_norm_force, self.curviness
        dx = min(0.1 * (1.0 / kiso), 0.1 * (x1 - x0))
        xlow = x0 + dx
        xfoot = x0 + 0.5 * (xlow - x0)
        ylow = klow * (xlow - xfoot)
        return [(x0, 0.0, 0.0, xlow, ylow, klow, c), (xlow, ylow, klow, x1, 1.0, kiso, c)]


@dataclass(eq=False, repr=False, frozen=True)
class TendonForceLengthCurve(Curve):
    """Tendon force f_T(l̃_T) of normalised tendon length l̃_T = l_T/l_s; zero
    when slack, a curved toe up to ``norm_force_at_toe_end``, then linear."""

    strain_at_one_norm_force: float = 0.049
    stiffness_at_one_norm_force: float = 1.375 / 0.049
    norm_force_at_toe_end: float = 2.0 / 3.0
    curviness: float = 0.5

    def _validate(self):
        e = self.strain_at_one_norm_force
        _check("strain_at_one_norm_force", e, 0, math.inf)
        _check("stiffness_at_one_norm_force", self.stiffness_at_one_norm_force, 1 / e, math.inf)
        _check("norm_force_at_toe_end", self.norm_force_at_toe_end, 0, 1)
        _check("curviness", self.curviness, 0, 1, False, False)

    def _corners(self):
        e, kiso, ftoe, c = (
            self.strain_at_one_norm_force,
            self.stiffness_at_one_norm_force,
            self.norm_force_at_toe_end,
            self.curviness,
        )
        xiso = 1.0 + e
        xtoe = (ftoe - 1) / kiso + xiso
        xfoot = 1.0 + (xtoe - 1.0) / 10.0
        ytoe_mid = 0.5 * ftoe
        xtoe_mid = (ytoe_mid - 1.0) / kiso + xiso
        dtoe_mid = ytoe_mid / (xtoe_mid - xfoot)
        xctrl = xfoot + 0.5 * (xtoe_mid - xfoot)
        yctrl = dtoe_mid * (xctrl - xfoot)
        return [(1.0, 0.0, 0.0, xctrl, yctrl, dtoe_mid, c), (xctrl, yctrl, dtoe_mid, xtoe, ftoe, kiso, c)]

    def approximate_inverse(self, force: torch.Tensor) -> torch.Tensor:
        """A normalised tendon length with about this normalised force (≥ 0):
        exact on the linear part, a parabola through the toe's ends below
        it. A start for solvers, not a solution."""
        slack, toe_end = self.x_range  # the curve's knots: linear beyond the last one
        linear = toe_end + (force - self.norm_force_at_toe_end) / self.stiffness_at_one_norm_force
        toe = slack + (toe_end - slack) * (force / self.norm_force_at_toe_end).sqrt()
        return torch.where(force < self.norm_force_at_toe_end, toe, linear)


# --------------------------------------------------------------------------
# Several curves read by one lookup
# --------------------------------------------------------------------------


class CurveBank(NamedTuple):
    """The Hermite tables of several curves end to end, so that one lookup
    (:func:`read_curves`) serves them all: a muscle step reads its four
    curves with one gather instead of four, each of ~15 small operations.

    Built by :func:`curve_bank` in one dtype and on one device. Row ``r`` of
    curve ``i`` is row ``base[i] - 1 + r`` of the bank, where ``r`` runs
    from 0 (the left linear row) to ``k + 1`` (the right one) for a curve of
    ``k`` intervals; between them, interval ``r - 1``.
    """

    rows: torch.Tensor  # (R, 7): c0..c3 of each row in local t, then the slope's c1/h, 2 c2/h, 3 c3/h
    coefficients: torch.Tensor  # (R, 4): c0..c3 alone, which compiled code gathers column by column
    scale: torch.Tensor  # (C, 1): 1/h of each curve, per unit of its input
    shift: torch.Tensor  # (C, 1): -x0/h, so that u = x/h - x0/h counts intervals from the first knot
    first: torch.Tensor  # (C, 1): -1, the interval index of the left linear row
    last: torch.Tensor  # (C, 1): k, that of the right linear row
    base: torch.Tensor  # (C, 1): the bank row of each curve's interval 0
    least: torch.Tensor  # (C, 1): 0 for a curve that is >= 0 everywhere, -inf for the others
    layout: tuple  # per curve (bank row of interval 0, x0, 1/h, k, nonnegative) as Python numbers


def curve_bank(curves, device, dtype) -> CurveBank:
    """The :class:`CurveBank` of ``curves`` (a sequence of :class:`Curve`) in ``dtype`` on ``device``.

    Built from each curve's float64 table (on disk after the first build) and
    kept with the tables, keyed by the curves' parameters."""
    if dtype not in (torch.float32, torch.float64):
        raise TypeError(
            f"{type(curves[0]).__name__}: input dtype {dtype} is not supported; "
            f"curves are evaluated in float32 or float64 (convert with .float() or .double())"
        )
    key = ("bank", tuple((type(c), dataclasses.astuple(c)) for c in curves), torch.device(device), dtype)
    if key in _TABLES:
        return _TABLES[key]
    tables, layout, start = [], [], 0
    for curve in curves:
        table, x0, inv_h, nonnegative = curve._table("cpu", torch.float64)
        k = table.shape[0] - 2
        slope = torch.stack([table[:, 1], 2 * table[:, 2], 3 * table[:, 3]], 1) * inv_h
        tables.append(torch.cat([table, slope], 1))
        layout.append((start + 1, x0, inv_h, k, nonnegative))
        start += k + 2
    rows = torch.cat(tables)
    column = lambda values: torch.tensor(values, dtype=torch.float64)[:, None]  # noqa: E731
    bank = CurveBank(
        rows,
        rows[:, :4].contiguous(),
        column([s[2] for s in layout]),
        column([-s[1] * s[2] for s in layout]),
        column([-1.0] * len(layout)),
        column([float(s[3]) for s in layout]),
        column([float(s[0]) for s in layout]),
        column([0.0 if s[4] else -math.inf for s in layout]),
        tuple(layout),
    )
    bank = bank._replace(**{f: getattr(bank, f).to(device=device, dtype=dtype) for f in CurveBank._fields[:-1]})
    return _remember(key, bank)


def _rows(bank: CurveBank, row: torch.Tensor) -> torch.Tensor:
    """The bank's rows at integer ``row`` (any shape), as ``row``'s shape × 7.
    By index_select: on the CPU, indexing (``rows[row]``) costs 3-6x as much
    at 10^3-10^5 entries."""
    return bank.rows.index_select(0, row.reshape(-1)).view(*row.shape, bank.rows.shape[1])


def read_curves(bank: CurveBank, xs) -> tuple[tuple, tuple]:
    """Values and slopes of the bank's curves, curve ``i`` at ``xs[i]``
    (tensors of shapes that broadcast, normalised inputs): ``(values,
    slopes)``, each a tuple of tensors of the broadcast shape. Differentiable.

    Eager, the inputs are stacked and read by one gather of whole rows.
    Compiled, each curve is read on its own, a gather per coefficient
    column: fused into the step's loop, and the rows of one curve are a
    fixed block of the table."""
    if torch.compiler.is_compiling():
        read = [_read_one(bank.coefficients, spec, x) for spec, x in zip(bank.layout, xs)]
        return tuple(v for v, _ in read), tuple(s for _, s in read)
    if len({x.shape for x in xs}) > 1:
        xs = torch.broadcast_tensors(*xs)
    x = torch.stack(xs)
    shape = x.shape
    if x.dim() != 2:
        x = x.reshape(shape[0], -1)
    u = torch.addcmul(bank.shift, x, bank.scale)
    cell = u.detach().floor().clamp(bank.first, bank.last)
    t = u - cell
    # A NaN (a diverged Newton iterate) converts to some integer: clamped into the bank.
    row = cell.add(bank.base).long().clamp(0, bank.rows.shape[0] - 1)
    c0, c1, c2, c3, s1, s2, s3 = _rows(bank, row).unbind(-1)
    value = torch.maximum(torch.addcmul(c0, t, torch.addcmul(c1, t, torch.addcmul(c2, t, c3))), bank.least)
    slope = torch.addcmul(s1, t, torch.addcmul(s2, t, s3))
    if len(shape) != 2:
        value, slope = value.reshape(shape), slope.reshape(shape)
    return value.unbind(0), slope.unbind(0)


def read_curvature(bank: CurveBank, index: int, x: torch.Tensor) -> torch.Tensor:
    """Second derivative of the bank's curve ``index`` at ``x``: the slope
    of its table's slope (piecewise linear; 0 beyond the ends)."""
    start, x0, inv_h, k, _ = bank.layout[index]
    u = (x - x0) * inv_h
    cell = u.detach().floor().clamp(-1, k)
    rows = _rows(bank, (cell + start).long().clamp(start - 1, start + k))
    return (rows[..., 5] + 2.0 * (u - cell) * rows[..., 6]) * inv_h


def _read_one(coefficients: torch.Tensor, spec: tuple, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """One curve of a bank at ``x``, for compiled code: the layout's numbers
    are constants of the kernel, and each coefficient is an embedding of
    one column at int32 rows (Inductor wraps an index_select's indices as if
    they could be negative, with 64-bit compares at every lookup, and an
    embedding's not; int32 rows make the kernel ~25 % faster)."""
    start, x0, inv_h, k, nonnegative = spec
    u = (x - x0) * inv_h
    cell = u.detach().floor().clamp(-1, k)
    t = u - cell
    # Clamped again as integers: compiled gathers are not bounds-checked.
    rows = (cell + start).reshape(-1).int().clamp(start - 1, start + k)
    c0, c1, c2, c3 = (
        torch.nn.functional.embedding(rows, column[:, None]).reshape(x.shape) for column in coefficients.unbind(1)
    )
    value = c0 + t * (c1 + t * (c2 + t * c3))
    slope = (c1 + t * (2 * c2 + t * (3 * c3))) * inv_h
    return (value.clamp_min(0.0) if nonnegative else value), slope


_DEFAULTS = {
    "active": ActiveForceLengthCurve(),
    "velocity": ForceVelocityCurve(),
    "passive": FiberForceLengthCurve(),
    "tendon": TendonForceLengthCurve(),
}


def active_force_length(x: torch.Tensor) -> torch.Tensor:
    """Default OpenSim 4.6 active force-length at normalised fiber length."""
    return _DEFAULTS["active"](torch.as_tensor(x))


def force_velocity(v: torch.Tensor) -> torch.Tensor:
    """Default OpenSim 4.6 force-velocity at normalised fiber velocity."""
    return _DEFAULTS["velocity"](torch.as_tensor(v))


def passive_force_length(x: torch.Tensor) -> torch.Tensor:
    """Default OpenSim 4.6 passive fiber force at normalised fiber length."""
    return _DEFAULTS["passive"](torch.as_tensor(x))


def tendon_force_length(x: torch.Tensor) -> torch.Tensor:
    """Default OpenSim 4.6 tendon force at normalised tendon length."""
    return _DEFAULTS["tendon"](torch.as_tensor(x))
