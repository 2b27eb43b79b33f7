"""The core: a batch of different muscles in one call, with gradients.

    python examples/core.py

Three cat-soleus-like muscles with different optimal fiber lengths (a (N,)
tensor field) and one AFLC 1 coupling coefficient each run as one batched
``simulate`` call; the force's gradient with respect to l_opt and γ comes
from autograd.
"""

import numpy as np
import torch

import aflc_gym

p = aflc_gym.MuscleParams.cat_soleus(optimal_fiber_length=torch.tensor([0.036, 0.038, 0.040], requires_grad=True))
gamma = torch.tensor([0.0, 0.15, 0.3], requires_grad=True)
t = np.arange(501) * 1e-3  # 0.5 s at 1 kHz
lmt = aflc_gym.MuscleParams.cat_soleus().reference_mt_length() + 0.003 * np.sin(2 * np.pi * 2 * t)  # m
act = np.full((len(t), 3), 0.3)  # (T, N): one column per muscle
out = aflc_gym.simulate("aflc1", lmt, act, dt=1e-3, params=p, gamma=gamma)
print("force at the end (N):", out.force[-1].detach().numpy().round(3))
out.force.mean().backward()
print("d mean force / d l_opt (N/m):", p.optimal_fiber_length.grad.numpy().round(1))
print("d mean force / d gamma (N):  ", gamma.grad.numpy().round(3))
