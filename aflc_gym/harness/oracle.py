"""OpenSim 4.6 as the oracle for the Millard models (needs ``pip install opensim==4.6``).

A one-muscle model: the muscle runs from the ground to a body on a slider, so
the musculotendon length is the slider coordinate, prescribed as a
``SimmSpline`` through the samples; activation (or excitation) is the control
of a ``PrescribedController`` through a ``PiecewiseLinearFunction``.
"""

from __future__ import annotations

import time

import numpy as np

from ..params import MuscleParams

__all__ = ["opensim_trial", "opensim_one_call", "opensim_curves", "available", "MISSING"]

MISSING = "OpenSim 4.6 is not installed; install it with: pip install 'aflc-gym[oracle]' (or pip install opensim==4.6)"


def available() -> bool:
    """Whether the optional ``opensim`` package can be imported."""
    try:
        import opensim  # noqa: F401, PLC0415 - optional dependency
    except ImportError:
        return False
    return True


# model name -> (fiber damping, ignore tendon compliance)
_VARIANTS = {"millard": (0.1, False), "millard-equilibrium": (0.0, False), "millard-rigid": (0.0, True)}


def _osim():
    try:
        import opensim  # noqa: PLC0415 - optional dependency
    except ImportError:
        raise ModuleNotFoundError(MISSING) from None

    # The Manager logs every integrate() call at info, to the console and to
    # an opensim.log in the working directory; keep warnings, on the console.
    opensim.Logger.setLevelString("warn")
    opensim.Logger.removeFileSink()
    return opensim


def opensim_curves(params: MuscleParams):
    """The four OpenSim curve objects with the parameters of ``params``."""
    osim = _osim()
    fl, fv, fpe, ft = (
        params.active_force_length,
        params.force_velocity,
        params.passive_force_length,
        params.tendon_force_length,
    )
    a = osim.ActiveForceLengthCurve(
        fl.min_active_norm_fiber_length,
        fl.transition_norm_fiber_length,
        fl.max_active_norm_fiber_length,
        fl.shallow_ascending_slope,
        fl.minimum_value,
    )
    v = osim.ForceVelocityCurve(
        fv.concentric_slope_at_vmax,
        fv.concentric_slope_near_vmax,
        fv.isometric_slope,
        fv.eccentric_slope_at_vmax,
        fv.eccentric_slope_near_vmax,
        fv.max_eccentric_velocity_force_multiplier,
        fv.concentric_curviness,
        fv.eccentric_curviness,
    )
    p = osim.FiberForceLengthCurve(
        fpe.strain_at_zero_force,
        fpe.strain_at_one_norm_force,
        fpe.stiffness_at_low_force,
        fpe.stiffness_at_one_norm_force,
        fpe.curviness,
    )
    t = osim.TendonForceLengthCurve(
        ft.strain_at_one_norm_force, ft.stiffness_at_one_norm_force, ft.norm_force_at_toe_end, ft.curviness
    )
    return a, v, p, t


def _model(model: str, lmt, drive, *, dt: float, params: MuscleParams | None, prescribe_activation: bool):
    """The one-muscle OpenSim model of a trial, its muscle and its equilibrated initial state."""
    osim = _osim()
    damping, rigid = _VARIANTS[model]
    params = MuscleParams.cat_soleus() if params is None else params
    times = np.arange(len(lmt)) * dt

    m_ = osim.Model()
    m_.setGravity(osim.Vec3(0))
    body = osim.Body("block", 1.0, osim.Vec3(0), osim.Inertia(1e-3))
    m_.addBody(body)
    joint = osim.SliderJoint("slider", m_.getGround(), body)
    m_.addJoint(joint)
    coord = joint.upd_coordinates(0)
    coord.setRangeMin(0.0)
    coord.setRangeMax(10.0)
    spline = osim.SimmSpline()
    for t, q in zip(times, lmt):
        spline.addPoint(float(t), float(q))
    coord.setPrescribedFunction(spline)
    coord.setDefaultIsPrescribed(True)
    coord.setDefaultValue(float(lmt[0]))

    f = lambda name: float(getattr(params, name))  # noqa: E731
    mus = osim.Millard2012EquilibriumMuscle(
        "muscle", f("max_isometric_force"), f("optimal_fiber_length"), f("tendon_slack_length"), f("pennation_angle")
    )
    mus.set_max_contraction_velocity(f("max_contraction_velocity"))
    mus.set_activation_time_constant(f("activation_time_constant"))
    mus.set_deactivation_time_constant(f("deactivation_time_constant"))
    mus.set_minimum_activation(f("minimum_activation"))
    mus.set_maximum_pennation_angle(f("maximum_pennation_angle"))
    a, v, p, t = opensim_curves(params)
    mus.set_ActiveForceLengthCurve(a)
    mus.set_ForceVelocityCurve(v)
    mus.set_FiberForceLengthCurve(p)
    mus.set_TendonForceLengthCurve(t)
    mus.set_fiber_damping(damping)
    mus.set_ignore_tendon_compliance(rigid)
    mus.set_ignore_activation_dynamics(prescribe_activation)
    mus.set_default_activation(float(max(drive[0], f("minimum_activation"))))
    mus.addNewPathPoint("origin", m_.getGround(), osim.Vec3(0))
    mus.addNewPathPoint("insertion", body, osim.Vec3(0))
    m_.addForce(mus)

    ctrl = osim.PrescribedController()
    ctrl.addActuator(mus)
    fn = osim.PiecewiseLinearFunction()
    for t, u in zip(times, drive):
        fn.addPoint(float(t), float(u))
    ctrl.prescribeControlForActuator("muscle", fn)
    m_.addController(ctrl)

    state = m_.initSystem()
    m_.equilibrateMuscles(state)
    return m_, mus, state


def _manager(model, lmt, activation, excitation, dt, params, accuracy):
    """The trial's model, muscle and initial state, and a Manager ready to integrate it."""
    osim = _osim()
    lmt = np.asarray(lmt, dtype=float)
    drive = np.asarray(activation if activation is not None else excitation, dtype=float)
    m_, mus, state = _model(model, lmt, drive, dt=dt, params=params, prescribe_activation=activation is not None)
    manager = osim.Manager(m_)
    manager.setIntegratorAccuracy(accuracy)
    manager.initialize(state)
    return m_, mus, state, manager


def opensim_trial(
    model: str,
    lmt,
    activation=None,
    excitation=None,
    *,
    dt: float,
    params: MuscleParams | None = None,
    accuracy: float = 1e-7,
    at=None,
) -> dict:
    """Integrate one trial with OpenSim's ``Millard2012EquilibriumMuscle``.

    ``model`` is "millard", "millard-equilibrium" or "millard-rigid"; ``lmt``
    and the drive are (T,) arrays sampled every ``dt``; ``params`` must be a
    single muscle. The integrator stops at every sample (or at the increasing
    times ``at``, s) to report it. Returns numpy arrays ``force`` (N),
    ``fiber_length`` (m), ``fiber_velocity`` (m/s), ``activation``, ``time``
    (s), and the wall time ``seconds`` of the integration alone.
    """
    m_, mus, state, manager = _manager(model, lmt, activation, excitation, dt, params, accuracy)
    times = np.arange(len(lmt)) * dt if at is None else np.asarray(at, dtype=float)
    out: dict = {k: np.empty(len(times)) for k in ("force", "fiber_length", "fiber_velocity", "activation")}
    start = time.perf_counter()
    for i, t in enumerate(times):
        s = manager.integrate(float(t)) if t > state.getTime() else state
        m_.realizeDynamics(s)
        out["force"][i] = mus.getTendonForce(s)
        out["fiber_length"][i] = mus.getFiberLength(s)
        out["fiber_velocity"][i] = mus.getFiberVelocity(s)
        out["activation"][i] = mus.getActivation(s)
    out["seconds"] = time.perf_counter() - start
    out["time"] = times
    return out


def opensim_one_call(
    model: str,
    lmt,
    activation=None,
    excitation=None,
    *,
    dt: float,
    params: MuscleParams | None = None,
    accuracy: float = 1e-7,
) -> dict:
    """The trial of :func:`opensim_trial` integrated in one ``Manager.integrate``
    call to its end, OpenSim's fastest mode: no stop at the samples.

    Returns ``seconds`` (wall time of that call alone), and ``time`` (s) and
    ``force`` (N) at the integrator's own steps, computed from the recorded
    states after the timed call.
    """
    m_, mus, state, manager = _manager(model, lmt, activation, excitation, dt, params, accuracy)
    start = time.perf_counter()
    manager.integrate(float((len(lmt) - 1) * dt))
    seconds = time.perf_counter() - start
    trajectory = _osim().StatesTrajectory.createFromStatesTable(m_, manager.getStatesTable())
    times, force = np.empty(trajectory.getSize()), np.empty(trajectory.getSize())
    for i in range(trajectory.getSize()):
        s = trajectory.get(i)
        m_.realizeDynamics(s)
        times[i], force[i] = s.getTime(), mus.getTendonForce(s)
    return {"seconds": seconds, "time": times, "force": force}
