"""The two families of plant models the tasks can step, as a table (:data:`FAMILIES`).

- ``"hill"``: the Hill-type models of :data:`~aflc_gym.models.MODELS`,
  their state a :class:`~aflc_gym.models.MuscleState`, solved as
  ``simulate`` solves a trial;
- ``"vexat"``: the three-filament model of :mod:`aflc_gym.vexat`
  (``"vexat"``, ``"vexat-rigid"``), its state a :class:`VexatMuscle`, one
  TR-BDF2 step per physics step; eager only.

A task reads a family for everything that depends on the model's kind:
its parameters' type, its tensors, its coupling coefficients, its rest and
its physics steps. Everything else (the drive, targets, observation,
reward) is the same for both.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, NamedTuple

import torch

from .. import vexat
from ..models import MODELS, at_rest, get_model, muscle_tensors
from ..params import MuscleParams
from ..simulation import coupling_coefficients, solve_trial


@dataclass(frozen=True)
class Family:
    """How the tasks build, rest and step one family of plant models.

    - ``params_type``: the class of a muscle's parameters;
      ``default_params(name)``: the model's cat soleus;
    - ``model(name)``: what the physics steps take as the model;
    - ``tensors(params, name, dtype, device)``: the muscle as the steps read it;
    - ``coefficients(name, n, dtype, device, **given)``: the coupling
      coefficients, checked; ``coefficient_ranges(name)`` their defaults and
      ranges, ``{name: (default, (lo, hi), doc)}``;
    - ``at_rest(mt_length, activation, m, name, coeffs)``: the state at rest
      at the MT length (N,) m and activation input (N, ...), and its tendon force (N,), N;
    - ``muscle_over(state, (lengths, activations, velocity), dt, m, model,
      coeffs, iterations)``: a control step's physics steps, eager, at the
      MT lengths (substeps, N) m, activation inputs (substeps, N, ...) and
      MT velocity (N,) m/s: the state, the force (N,) of the last step and
      which environments were left unconverged (none: every step is solved);
    - ``backends``: the task's step backends it runs on.
    """

    params_type: type
    default_params: Callable
    model: Callable
    tensors: Callable
    coefficients: Callable
    coefficient_ranges: Callable
    at_rest: Callable
    muscle_over: Callable
    backends: tuple


def _hill_at_rest(mt_length, activation, m, name: str, coeffs):
    state, out = at_rest(mt_length, activation, m, get_model(name), coeffs)
    return state, out.force


def _hill_muscle_over(muscle, inputs, dt, m, model, coeffs, iterations):
    """As many Newton iterations as each step needs (``iterations`` is the
    compiled step's), differentiable where grad mode is on (the task's
    ``step`` turns it off, ``predict`` leaves it to its caller)."""
    lengths, activations, velocity = inputs
    given = (lengths, activations)
    if model.tendon == "rigid":  # simulate's inputs: the MT velocity only where it is read
        given += (velocity.expand(lengths.shape[0], -1),)
    muscle, force, *_ = solve_trial(muscle, given, dt, m, model, coeffs, torch.is_grad_enabled())
    return muscle, force[-1], torch.zeros_like(force[-1], dtype=torch.bool)


class VexatPlant(NamedTuple):
    """A VEXAT muscle as the tasks read it: its parameters (for its rest),
    its constants in the batch's dtype and device (for its steps), and its
    activation dynamics as the excitation drive reads them. VEXAT is
    defined down to zero activation, so there is no floor."""

    params: vexat.VexatParams
    muscle: vexat._Muscle
    activation_time_constant: torch.Tensor  # s
    deactivation_time_constant: torch.Tensor  # s
    minimum_activation: torch.Tensor


class VexatMuscle(NamedTuple):
    """A VEXAT muscle's state in a task, and the inputs of its last sample:
    a TR-BDF2 step reads the path length and activation at both ends."""

    state: torch.Tensor  # (N, S), as :mod:`aflc_gym.vexat` describes it
    path_length: torch.Tensor  # (N,) m
    activation: torch.Tensor  # (N,)


def _vexat_tensors(params: vexat.VexatParams, name: str, dtype, device) -> VexatPlant:
    like = torch.empty(0, dtype=dtype, device=device)

    def tensor(value):
        return torch.as_tensor(value, dtype=torch.float64).to(device=device, dtype=dtype)

    return VexatPlant(
        params,
        vexat._muscle(params, like),
        tensor(params.activation_time_constant),
        tensor(params.deactivation_time_constant),
        torch.zeros((), dtype=dtype, device=device),
    )


def _vexat_coefficients(name: str, n, dtype, device, **given) -> dict:
    if given:
        raise ValueError(f"{name} takes no coupling coefficients, got {sorted(given)}")
    return {}


def _vexat_at_rest(mt_length, activation, m: VexatPlant, name: str, coeffs):
    state, out = vexat.equilibrium(mt_length, activation, m.params, vexat.NAMES[name])
    return VexatMuscle(state, mt_length, activation), out.tendon_force


def _vexat_muscle_over(muscle: VexatMuscle, inputs, dt, m: VexatPlant, tendon: str, coeffs, iterations):
    lengths, activations, velocity = inputs
    first = (muscle.path_length, muscle.activation, vexat._drive(muscle.activation, m.muscle))
    velocities = velocity.expand(lengths.shape[0], -1)
    states, (path, activation, drive) = vexat._steps(
        muscle.state, first, lengths, activations, velocities, dt, m.muscle, tendon
    )
    out = vexat._evaluate(states[-1], path, velocity, drive, m.muscle, tendon, False)[1]
    force = out.tendon_force
    return VexatMuscle(states[-1], path, activation), force, torch.zeros_like(force, dtype=torch.bool)


FAMILIES = {
    "hill": Family(
        MuscleParams,
        lambda name: MuscleParams.cat_soleus(),
        get_model,
        lambda params, name, dtype, device: muscle_tensors(params, get_model(name), dtype, device),
        coupling_coefficients,
        lambda name: get_model(name).coupling.coefficients,
        _hill_at_rest,
        _hill_muscle_over,
        ("eager", "compile"),
    ),
    "vexat": Family(
        vexat.VexatParams,
        lambda name: vexat.VexatParams.cat_soleus(vexat.NAMES[name]),
        vexat.NAMES.__getitem__,
        _vexat_tensors,
        _vexat_coefficients,
        lambda name: {},
        _vexat_at_rest,
        _vexat_muscle_over,
        ("eager",),
    ),
}

_FAMILY_OF = {**dict.fromkeys(MODELS, "hill"), **dict.fromkeys(vexat.NAMES, "vexat")}


def family(name: str) -> Family:
    """The family of the model ``name``; an unknown name is refused, naming every model."""
    if name not in _FAMILY_OF:
        raise ValueError(f"unknown model {name!r}; choose one of {', '.join(_FAMILY_OF)}")
    return FAMILIES[_FAMILY_OF[name]]
