"""A float64 adaptive reference for :mod:`aflc_gym.vexat` (needs scipy).

The same state derivative (:func:`aflc_gym.vexat.derivative`, in float64)
integrated by scipy's Radau (implicit Runge-Kutta of order 5, adaptive
steps) with its exact Jacobian, to tolerances far below the fixed-step
solver's error: what :func:`aflc_gym.vexat.simulate` is checked against.
The path length and activation are linear between samples, so the path
velocity jumps at every sample: each interval is integrated on its own,
from the state the last one ended in.
"""

from __future__ import annotations

import numpy as np
import torch

from .. import vexat

__all__ = ["radau_trial", "MISSING"]

MISSING = "scipy is not installed; install it with: pip install scipy"


def radau_trial(
    lmt, activation, *, dt: float, params: vexat.VexatParams, tendon: str = "elastic", rtol=1e-8, atol=1e-10
) -> np.ndarray:
    """Tendon force (N) at every sample, (T, N), of a trial of (T, N) path
    lengths (m) and activations, from rest at the first sample."""
    try:
        from scipy.integrate import solve_ivp  # noqa: PLC0415 - optional dependency
    except ImportError:
        raise ModuleNotFoundError(MISSING) from None
    lmt = torch.as_tensor(np.asarray(lmt, dtype=np.float64))
    act = torch.as_tensor(np.asarray(activation, dtype=np.float64))
    n = lmt.shape[1]
    y, out = vexat.equilibrium(lmt[0], act[0], params, tendon)
    size = y.shape[1]
    forces = [out.tendon_force.numpy()]
    state = y.reshape(-1).numpy()
    for k in range(lmt.shape[0] - 1):
        velocity = (lmt[k + 1] - lmt[k]) / dt

        def inputs(t, k=k, velocity=velocity) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
            s = (t - k * dt) / dt
            return lmt[k] + s * (lmt[k + 1] - lmt[k]), velocity, act[k] + s * (act[k + 1] - act[k])

        def rate(t, z):
            d, _ = vexat.derivative(torch.from_numpy(z).reshape(n, size), *inputs(t), params, tendon)
            return d.reshape(-1).numpy()

        def jac(t, z):
            blocks = vexat.jacobian(torch.from_numpy(z).reshape(n, size), *inputs(t), params, tendon)
            return torch.block_diag(*blocks).numpy()

        sol = solve_ivp(rate, (k * dt, (k + 1) * dt), state, method="Radau", jac=jac, rtol=rtol, atol=atol)
        if not sol.success:
            raise RuntimeError(f"Radau failed in interval {k}: {sol.message}")
        state = sol.y[:, -1]
        _, out = vexat.derivative(torch.from_numpy(state).reshape(n, size), *inputs((k + 1) * dt), params, tendon)
        forces.append(out.tendon_force.numpy())
    return np.stack(forces)
