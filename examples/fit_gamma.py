"""Fit a coupling coefficient and activation levels to recordings by autograd.

    python examples/fit_gamma.py

The "recordings" here are SYNTHETIC: AFLC 1 with γ = 0.3 at activations 0.2
and 0.6, two trials driven by an 8 mm length change, plus 0.05 N of noise.
From γ = 0.05 and activations 0.5, L-BFGS on the mean squared force error
recovers all three, with both trials in one batched ``simulate`` call and
gradients through it.
"""

import numpy as np
import torch

import aflc_gym

p = aflc_gym.MuscleParams.cat_soleus()
t = np.arange(301) * 1e-3
lmt = torch.tensor(p.reference_mt_length() + 0.008 * np.sin(2 * np.pi * 2 * t))[:, None].expand(-1, 2)  # (T, 2) m
true = aflc_gym.simulate("aflc1", lmt, torch.tensor([0.2, 0.6]).expand(len(t), 2), dt=1e-3, params=p, gamma=0.3).force
measured = true + 0.05 * torch.randn(true.shape, generator=torch.Generator().manual_seed(0), dtype=torch.float64)

# Unconstrained variables, mapped into (0, 1) for γ and each activation.
start = torch.tensor([0.05, 0.5, 0.5], dtype=torch.float64)
raw = torch.logit(start).requires_grad_()
opt = torch.optim.LBFGS([raw], max_iter=30, line_search_fn="strong_wolfe")


def loss():
    opt.zero_grad()
    gamma, *activation = torch.sigmoid(raw)
    force = aflc_gym.simulate(
        "aflc1", lmt, torch.stack(activation).expand(len(t), 2), dt=1e-3, params=p, gamma=gamma
    ).force
    value = ((force - measured) ** 2).mean()
    value.backward()
    return value


opt.step(loss)
gamma, a1, a2 = torch.sigmoid(raw).detach().tolist()
print(
    f"fitted gamma {gamma:.3f} (true 0.3), activations {a1:.3f}, {a2:.3f} (true 0.2, 0.6), "
    f"RMSE {float(loss().detach().sqrt()):.3f} N (noise 0.05 N)"
)
