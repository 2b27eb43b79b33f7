"""Curves against OpenSim 4.6: exact path to 1e-9, fast path to 1e-6 (float64) / 1e-5 (float32)."""

import os

import numpy as np
import pytest
import torch

from aflc_gym import curves as C
from aflc_gym.harness.oracle import opensim_curves
from aflc_gym.params import MuscleParams

NON_DEFAULT = MuscleParams(
    1.0,
    0.1,
    0.2,
    active_force_length=C.ActiveForceLengthCurve(0.5, 0.75, 1.7, 0.7, 0.05),
    force_velocity=C.ForceVelocityCurve(0.1, 0.2, 4.0, 0.05, 0.1, 1.6, 0.4, 0.7),
    passive_force_length=C.FiberForceLengthCurve(0.05, 0.6, 0.3, 3.0, 0.6),
    tendon_force_length=C.TendonForceLengthCurve(0.04, 35.0, 0.6, 0.4),
)
DEFAULT = MuscleParams(1.0, 0.1, 0.2)
FIELDS = ["active_force_length", "force_velocity", "passive_force_length", "tendon_force_length"]


def cases():
    out = []
    for label, p in [("default", DEFAULT), ("non-default", NON_DEFAULT)]:
        for i, name in enumerate(FIELDS):
            out.append(pytest.param(p, i, name, id=f"{name}-{label}"))
    return out


def domain(curve):
    x0, x1 = curve.x_range
    pad = 0.3 * (x1 - x0)  # beyond both end knots: the linear extrapolation
    return np.linspace(x0 - pad, x1 + pad, 4001)


@pytest.mark.parametrize("params,index,name", cases())
def test_exact_path_matches_opensim(params, index, name):
    mine, ref = getattr(params, name), opensim_curves(params)[index]
    x = domain(mine)
    value, slope = mine.exact(torch.tensor(x))
    ref_value = np.array([ref.calcValue(float(v)) for v in x])
    ref_slope = np.array([ref.calcDerivative(float(v), 1) for v in x])
    np.testing.assert_allclose(value.numpy(), ref_value, rtol=0, atol=1e-9)
    np.testing.assert_allclose(slope.numpy(), ref_slope, rtol=0, atol=1e-9)


@pytest.mark.parametrize("params,index,name", cases())
@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-6), (torch.float32, 1e-5)])
def test_fast_path_matches_exact(params, index, name, dtype, tol):
    curve = getattr(params, name)
    x = torch.tensor(domain(curve), dtype=dtype)
    # Compare at the same (rounded) inputs: the float32 table is judged on its
    # own error, not on the rounding of x.
    value, slope = curve.exact(x.double())
    fast_value, fast_slope = curve.value_and_slope(x)
    assert fast_value.dtype == dtype
    assert (fast_value.double() - value).abs().max() < tol
    assert (fast_slope.double() - slope).abs().max() < tol


def test_module_functions_are_the_defaults():
    x = torch.linspace(0.3, 2.0, 7).reshape(7, 1)
    assert C.active_force_length(x).shape == (7, 1)
    assert torch.allclose(C.active_force_length(x), C.ActiveForceLengthCurve()(x))
    assert torch.allclose(C.force_velocity(x - 1), C.ForceVelocityCurve()(x - 1))
    assert torch.allclose(C.passive_force_length(x), C.FiberForceLengthCurve()(x))
    assert torch.allclose(C.tendon_force_length(x), C.TendonForceLengthCurve()(x))
    assert C.active_force_length(torch.tensor(1.0)).item() == pytest.approx(1.0, abs=1e-9)
    assert C.force_velocity(torch.tensor(0.0)).item() == pytest.approx(1.0, abs=1e-9)


def test_fast_path_is_differentiable():
    x = torch.linspace(0.5, 1.7, 50, dtype=torch.float64, requires_grad=True)
    curve = C.ActiveForceLengthCurve()
    value, slope = curve.value_and_slope(x)
    (grad,) = torch.autograd.grad(value.sum(), x)
    assert torch.allclose(grad, slope, atol=1e-10)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_fast_path_reads_inside_its_table_for_any_input(dtype):
    # A diverged Newton iterate may be NaN or huge; the compiled kernels do
    # not bounds-check their gathers, so the row must be in the table anyway
    # (in eager, index_select raises on a row outside it).
    curve = C.TendonForceLengthCurve()
    x = torch.tensor([float("nan"), -1e12, 1e12, 1.02], dtype=dtype)
    value, slope = curve.value_and_slope(x)
    assert torch.isnan(value[0]) and torch.isnan(slope[0])
    assert value[1] == 0 and slope[1] == 0  # slack: the left linear row
    assert value[2] > 1e9 and slope[2] == pytest.approx(curve.stiffness_at_one_norm_force, rel=1e-6)
    assert value[3] == pytest.approx(float(curve.exact(torch.tensor(1.02))[0]), abs=1e-6)


@pytest.mark.parametrize(
    "make,match",
    [
        (lambda: C.ActiveForceLengthCurve(min_active_norm_fiber_length=0.9), "min_active_norm_fiber_length"),
        (lambda: C.ActiveForceLengthCurve(max_active_norm_fiber_length=0.9), "max_active_norm_fiber_length"),
        (lambda: C.ForceVelocityCurve(max_eccentric_velocity_force_multiplier=0.9), "max_eccentric"),
        (lambda: C.FiberForceLengthCurve(curviness=1.5), "curviness"),
        (lambda: C.TendonForceLengthCurve(stiffness_at_one_norm_force=10.0), "stiffness_at_one_norm_force"),
        (lambda: C.TendonForceLengthCurve(strain_at_one_norm_force=float("nan")), "strain_at_one_norm_force"),
    ],
)
def test_invalid_curve_parameters_are_refused(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_tables_are_kept_on_disk_and_loaded_unchanged(tmp_path, monkeypatch):
    monkeypatch.setenv("AFLC_GYM_CACHE", str(tmp_path))
    curve = C.TendonForceLengthCurve(0.045, 30.0, 0.6, 0.5)
    built = curve._stored_table()
    assert len(list((tmp_path / "tables").glob("*.npz"))) == 1

    def no_build(self):
        raise AssertionError("built again: the stored table was not read")

    monkeypatch.setattr(C.Curve, "_build_table", no_build)
    loaded = C.TendonForceLengthCurve(0.045, 30.0, 0.6, 0.5)._stored_table()  # an equal curve, as in a new process
    assert torch.equal(loaded[0], built[0]) and loaded[0].dtype == torch.float64
    assert loaded[1:] == built[1:] and isinstance(loaded[3], bool)
    with pytest.raises(AssertionError, match="built again"):  # other parameters: another table
        C.TendonForceLengthCurve(0.045, 31.0, 0.6, 0.5)._stored_table()


def test_an_unreadable_or_unwritable_table_cache_only_costs_a_build(tmp_path, monkeypatch):
    curve = C.FiberForceLengthCurve(0.05, 0.6, 0.3, 3.0, 0.6)
    expected = curve._build_table()
    monkeypatch.setenv("AFLC_GYM_CACHE", str(tmp_path))
    curve._stored_table()
    (stored,) = (tmp_path / "tables").glob("*.npz")
    stored.write_bytes(b"half a file")
    assert torch.equal(curve._stored_table()[0], expected[0])
    assert np.load(stored)["table"].shape == tuple(expected[0].shape)  # written again, whole
    blocked = tmp_path / "a file, not a folder"
    blocked.write_text("")
    monkeypatch.setenv("AFLC_GYM_CACHE", str(blocked))
    assert torch.equal(curve._stored_table()[0], expected[0])


def test_the_table_cache_keeps_only_the_most_recently_used(tmp_path, monkeypatch):
    monkeypatch.setenv("AFLC_GYM_CACHE", str(tmp_path))
    first, second, third = (C.ActiveForceLengthCurve(shallow_ascending_slope=s) for s in (0.5, 0.6, 0.7))
    first._stored_table()
    (path,) = (tmp_path / "tables").glob("*.npz")
    monkeypatch.setattr(C, "_STORED_BYTES", int(2.5 * path.stat().st_size))  # two such tables
    old = path.stat().st_mtime - 60
    os.utime(path, (old - 60, old - 60))
    second._stored_table()
    os.utime(next(p for p in path.parent.glob("*.npz") if p != path), (old, old))
    first._stored_table()  # read from disk, the older: now the more recently used
    third._stored_table()
    kept = set(path.parent.glob("*.npz"))
    assert len(kept) == 2 and path in kept
