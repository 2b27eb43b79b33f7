"""A prescribed trial's implicit steps solved together, a window of steps at a time.

Step n's residual R_n (:class:`aflc_gym.models._Step`) depends on its own
fiber length increment d_n, on the fiber length before it, l̃_n = l̃_start +
Σ_{k<n} d_k, and on BDF2's history d_{n−1}. Given a trial's MT lengths and
activations, the steps of a window are one system of equations, whose
Jacobian is lower triangular with a structure that Newton can use: with
a_n = ∂R_n/∂d_n and q_n its part through the fiber velocity,

    a_n δ_n + (a_n − q_n) S_{n−1} − (q_n / 3) δ_{n−1} = −R_n,   S_n = Σ_{k≤n} δ_k,

divided by a_n, a unit lower-triangular system in δ, solved for the whole window by one
batched triangular solve. One Newton iteration is
then a few dozen tensor operations over the whole window instead of a few
dozen per step. Where each operation costs its overhead and not its
arithmetic (small batches on a CPU), a trial runs about an order of
magnitude faster than step by step (``aflc-gym speed`` measures both).

It solves the same equations as :func:`~aflc_gym.models.muscle_step`, to
its tolerance or a tighter one (``TOLERANCE``, ``STEP``). Each window is
first solved by Newton on its whole system, every row free
(:func:`_plain_newton`): a smooth window, and a control step of the force
task's env even under random excitation, converge so in two to four
iterations of a few dozen operations each. Where that stalls (an
iteration leaves both the worst unsolved residual and the number of
unsolved rows no smaller), fronts solve the window from where it stopped.
Each muscle has its own front: the first
row of the window it has not solved. Rows before a muscle's front are
fixed; the window moves on past the rows every muscle has solved. With
the rows before it fixed, a front row's residual is an increasing function
of its own increment, so its iterates bracket its root. Where Newton stalls
on a front row (cycling across the knee of f_V, as it can step by step),
false position (Illinois) in that bracket takes the row; without a bracket
yet, the row starts again from the step before it, as ``muscle_step``'s
Newton does, and if it stalls again (or after ``TRIES`` iterations)
``muscle_step`` (Newton, then a bracketed solve) takes it: every step is
solved.

Gradients: the window is solved without autograd, then one Newton step of
its whole system with autograd gives the implicit-function gradient,
dD/dθ = −J⁻¹ ∂R/∂θ, with the value unchanged (a fiber held at its
minimum length has that length's gradient).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import torch

from .models import MuscleState, _at_steps, _select, _Step, _subset, muscle_step

__all__ = ["windowed", "windowed_trial"]

#: Steps × muscles of one window at most: the solve pays off where
#: operations cost their overhead, not their arithmetic.
WINDOW_ELEMENTS = 2048
#: The shortest and longest window, in steps: a window's triangular system
#: grows with the square of its steps.
WINDOW_STEPS = (16, 64)
#: A row is solved once its residual (units of f_o) is below this, per
#: dtype, and its Newton update below ``STEP``; it then takes that update.
#: In float32, muscle_step's NEWTON_TOLERANCE: Newton's error after the
#: update is ~C δ² with C ≈ 500-700 / l_opt here (f_V's curvature times
#: BDF2's 3 / (2 dt v_max)), ~5e-8 l_opt at δ = 1e-5, float32's resolution
#: of a fiber length near l_opt (from 1e-4 and 1e-6, a random-excitation
#: trial's forces moved by under 1e-7 f_o RMS against float64's, ~3e-6 f_o
#: away, and the force env's control steps took a third of an iteration
#: fewer). In float64 a trial is smooth in its parameters to ~1e-14, as a
#: fit's finite differences need: at the float32 tolerance a fit's cost
#: wandered at ~1e-8 and took 3x the iterations.
TOLERANCE = {torch.float32: 1e-3, torch.float64: 1e-8}
#: ... the update's bound (units of l_opt): where the residual hardly
#: depends on the fiber length (undamped, inactive), a small residual is
#: not yet a small error.
STEP = {torch.float32: 1e-5, torch.float64: 1e-10}
#: Newton stalls on a front row where an iteration leaves its residual
#: above SLOWER times the least it had, or after TRIES iterations on it.
SLOWER = 0.5
TRIES = 8


def windowed(n: int) -> bool:
    """Whether a batch of ``n`` muscles is solved a window at a time (else step by step)."""
    return n * WINDOW_STEPS[0] <= WINDOW_ELEMENTS


@functools.lru_cache(maxsize=64)
def _patterns(steps: int, dtype, device) -> tuple[torch.Tensor, torch.Tensor]:
    """(steps, steps) ones below the diagonal, and ones on the subdiagonal alone."""
    before = torch.ones(steps, steps, dtype=dtype, device=device).tril(-1)
    return before, before - before.tril(-2)


def _solve(coefficient: torch.Tensor, rho: torch.Tensor) -> torch.Tensor:
    """δ of the window's linear recurrence δ_n = ρ_n + (w_n − 1) S_{n−1} + (w_n / 3) δ_{n−1},
    S_n = S_{n−1} + δ_n, from δ = S = 0 before the window; ``coefficient`` is w = q / a, (W, N).

    The recurrence is a unit lower-triangular system per muscle: row n has
    1 − w_n in the columns before n − 1 and 1 − 4 w_n / 3 in column n − 1,
    solved by one batched triangular solve: a few operations for the whole window."""
    before, previous = _patterns(rho.shape[0], rho.dtype, rho.device)
    w = coefficient.T[:, :, None]
    system = torch.addcmul(before * (1.0 - w), previous, w, value=-1.0 / 3.0)
    return torch.linalg.solve_triangular(system, rho.T[:, :, None], upper=False, unitriangular=True)[:, :, 0].T


class _Bracket(NamedTuple):
    """Per muscle, the increments of its front row last seen with a residual
    below and above zero, and their residuals; ``kept``: the end the last
    narrowing kept (-1 below, +1 above), for Illinois."""

    below: torch.Tensor
    r_below: torch.Tensor
    above: torch.Tensor
    r_above: torch.Tensor
    kept: torch.Tensor

    @classmethod
    def empty(cls, like: torch.Tensor) -> "_Bracket":
        zero = torch.zeros_like(like)
        return cls(torch.full_like(like, -torch.inf), zero, torch.full_like(like, torch.inf), zero, zero)

    def reset(self, where: torch.Tensor) -> "_Bracket":
        return _Bracket(
            torch.where(where, -torch.inf, self.below),
            self.r_below,
            torch.where(where, torch.inf, self.above),
            self.r_above,
            torch.where(where, 0.0, self.kept),
        )

    def narrowed(self, d: torch.Tensor, r: torch.Tensor, where: torch.Tensor) -> "_Bracket":
        """With the iterate ``d`` and its residual ``r`` where ``where`` (and ``r`` is finite);
        an end kept twice running has its residual halved (Illinois), so that
        false position cannot stall on it."""
        on = where & torch.isfinite(r)
        low, high = on & (r < 0), on & (r >= 0)
        return _Bracket(
            torch.where(low, d, self.below),
            torch.where(low, r, torch.where(high & (self.kept < 0), 0.5 * self.r_below, self.r_below)),
            torch.where(high, d, self.above),
            torch.where(high, r, torch.where(low & (self.kept > 0), 0.5 * self.r_above, self.r_above)),
            torch.where(low, 1.0, torch.where(high, -1.0, self.kept)),
        )

    def closed(self) -> torch.Tensor:
        return torch.isfinite(self.below) & torch.isfinite(self.above)

    def open_anywhere(self) -> bool:
        return bool((torch.isfinite(self.below) | torch.isfinite(self.above)).any())

    def false_position(self) -> torch.Tensor:
        """Where the line through both ends crosses zero."""
        return (self.below * self.r_above - self.above * self.r_below) / (self.r_above - self.r_below)


def _window_step(
    start: torch.Tensor, last: torch.Tensor, increments: torch.Tensor, mt_length, activation, dt, m, model, coeffs
) -> _Step:
    """The steps of a window with the given fiber length increments (W, N), from
    the normalised fiber length ``start`` and increment ``last`` before it (N,)."""
    before = torch.cat([last[None], increments[:-1]])
    ln = start + torch.cat([torch.zeros_like(start)[None], torch.cumsum(increments[:-1], 0)])
    scale = m.neg_half_inv_vmax / dt
    return _Step(
        ln,
        before,
        before * scale,
        (scale * -3.0).expand_as(ln),
        m.min_norm_fiber_length - ln,
        mt_length * m.inv_tendon_slack_length,
        mt_length,
        model.coupling.prepared(activation, ln, coeffs),
        m,
        model,
        coeffs,
    )


def _update(p: _Step, e, d, coefficient, rho, tolerance, step):
    """One Newton update of a window's rows at increments ``d``, from its
    system's ``coefficient`` w and ``rho`` ρ (:func:`_solve`): the update δ, how far each
    row's fiber length moves (by every update up to it), its fiber length
    after, and whether the row is solved: a small residual and update, the
    fiber above its minimum length after it (NaN is not)."""
    delta = _solve(coefficient, rho)
    moved = torch.cumsum(delta, 0)
    updated = p.ln + d + moved
    good = (e.r.abs() <= tolerance) & (delta.abs() <= step) & (updated >= p.m.min_norm_fiber_length) & (d > p.low)
    return delta, moved, updated, good


def _plain_newton(start, last, d, mt_length, activation, dt, m, model, coeffs, tolerance, step):
    """Newton on the window's whole system from the increments ``d`` (W, N),
    every row free: the increments it reached and, where it solved every
    row, their tendon forces and normalised fiber lengths (each (W, N)),
    else None: where an iteration leaves both the worst unsolved residual
    and the number of unsolved rows no smaller (a stall, a NaN, a long
    window far from its solution), or after TRIES iterations. A smooth
    window is solved in a few iterations of a few dozen operations each,
    without the fronts and brackets that :func:`windowed_trial` keeps."""
    best = fewest = float("inf")
    for _ in range(TRIES):
        p = _window_step(start, last, d, mt_length, activation, dt, m, model, coeffs)
        e = p.evaluate(d)
        delta, moved, updated, good = _update(p, e, d, e.through_velocity / e.dr, -e.r / e.dr, tolerance, step)
        # One synchronisation per iteration; worst is negative where every row is solved.
        worst, unsolved = torch.stack([torch.where(good, -1.0, e.r.abs()).amax(), (~good).sum().to(e.r.dtype)]).tolist()
        if worst < 0.0:
            return d + delta, (torch.addcmul(e.tendon_force, e.tendon_slope, moved).clamp_min(0.0), updated)
        if not (worst <= tolerance or worst < best or unsolved < fewest):
            break
        best, fewest = min(best, worst), min(fewest, unsolved)
        d = torch.maximum(d + delta, p.low)
    return d, None


def _front_state(d: torch.Tensor, width: int):
    """The state of :func:`windowed_trial`'s fronts at a window's start, for its
    increments ``d`` (W, N): the window's row and muscle indices; the tendon force and
    fiber length of the rows solved; each muscle's front (its first row not solved),
    the least residual its front row had, whether it stalled there; each front
    row's bracket (kept only from the first stall on: a smooth trial has none),
    whether any is kept, and the last iterate on it (increment, residual and whether
    there was one), which seeds the bracket at a stall; the iterations since the front moved."""
    n = d.shape[1]
    best = torch.full((n,), torch.inf, dtype=d.dtype, device=d.device)
    stalled = torch.zeros(n, dtype=torch.bool, device=d.device)
    return (
        torch.arange(width, device=d.device)[:, None],
        torch.arange(n, device=d.device),
        torch.zeros_like(d),
        torch.zeros_like(d),
        torch.zeros(n, dtype=torch.long, device=d.device),
        best,
        stalled,
        _Bracket.empty(best),
        False,
        best,
        best,
        torch.zeros_like(stalled),
        torch.zeros(n, dtype=torch.long, device=d.device),
    )


def windowed_trial(state: MuscleState, inputs, dt, m, model, coeffs, differentiable: bool, per_step=None):
    """An elastic-tendon trial (``inputs``: MT length and activation, (T, N))
    from ``state``: the tendon force (N), and the normalised fiber length
    increments and fiber lengths of its steps, each (T, N). ``per_step``:
    coefficients that change from step to step, each (T, N, ...)."""
    mt_length, activation = inputs
    per_step = per_step or {}
    steps, n = mt_length.shape
    lopt = m.optimal_fiber_length
    start, last = state.fiber_length / lopt, state.fiber_length_step / lopt
    width = min(steps, max(WINDOW_STEPS[0], min(WINDOW_STEPS[1], WINDOW_ELEMENTS // n)))
    tolerance, step = TOLERANCE[mt_length.dtype], STEP[mt_length.dtype]
    forces, increments, lengths, at = [], [], [], 0
    with torch.no_grad():
        d = last.detach().expand(width, n).clone()
    formed = True  # a window has just formed
    fronts = False  # their state is made where a window first needs it, dropped where a window is solved
    while True:
        end = at + d.shape[0]
        window = (mt_length[at:end], activation[at:end], dt, m, model, _at_steps(coeffs, per_step, slice(at, end)))
        plain = None
        if formed:
            # Each window is first tried as a smooth one, all rows at once; where that
            # stalls, the fronts go on from where it stopped.
            formed = False
            with torch.no_grad():
                d, plain = _plain_newton(start.detach(), last.detach(), d, *window, tolerance, step)
        if plain is not None:
            force, length = plain
            k = d.shape[0]
        else:
            if not fronts:
                (
                    rows,
                    columns,
                    force,
                    length,
                    front,
                    best,
                    stalled,
                    bracket,
                    bracketing,
                    last_d,
                    last_r,
                    last_ok,
                    tries,
                ) = _front_state(d, width)
                fronts = True
            with torch.no_grad():
                here = rows[: d.shape[0]]
                p = _window_step(start.detach(), last.detach(), d, *window)
                e = p.evaluate(d)
                fixed = here < front
                # One Newton update of every row not fixed before: the last of the rows
                # solved now, which squares their residuals, and the next of the others.
                delta, moved, updated, good = _update(
                    p,
                    e,
                    d,
                    torch.where(fixed, 0.0, e.through_velocity / e.dr),
                    torch.where(fixed, 0.0, -e.r / e.dr),
                    tolerance,
                    step,
                )
                open_ = ~good & ~fixed
                solved = torch.where(open_.any(0), open_.to(torch.int8).argmax(0), d.shape[0])
                newly = (here < solved) & ~fixed
                going = solved < d.shape[0]
                guess = torch.where(fixed, d, torch.where(newly, d + delta, torch.maximum(d + delta, p.low)))
                force = torch.where(newly, torch.addcmul(e.tendon_force, e.tendon_slope, moved).clamp_min(0.0), force)
                length = torch.where(newly, updated, length)
                alone = going
                if bool(going.any()):
                    # Newton on each muscle's front row: progress, or a stall.
                    at_front = solved.clamp(max=d.shape[0] - 1)
                    front_r, front_d = e.r[at_front, columns], d[at_front, columns]
                    size = front_r.abs()
                    # A muscle whose window is solved waits for the others: its next front row,
                    # once the window moves on, starts afresh.
                    fresh = (solved > front) | ~going
                    best = torch.where(fresh, torch.inf, best)
                    stalled &= ~fresh
                    tries = torch.where(fresh, 0, tries + 1)
                    # A residual already below the tolerance is progress: one more update solves it.
                    progress = ((size <= tolerance) | (size <= SLOWER * best)) & (tries < TRIES)
                    stalling = going & ~progress
                    if not bracketing and bool(stalling.any()):
                        # Newton cycling across f_V's knee has crossed the root: its last iterate
                        # on the row, where it was one, is on the other side.
                        bracket, bracketing = _Bracket.empty(best).narrowed(last_d, last_r, last_ok & ~fresh), True
                    if bracketing:
                        # With the rows before it fixed, the front row's residual increases with its
                        # own increment: each iteration on it narrows its bracket (not where the
                        # front has just moved: its rows before were still moving).
                        bracket = bracket.reset(fresh).narrowed(front_d, front_r, ~fresh)
                        # Where Newton stalls in a closed bracket, false position takes the row.
                        false_position = stalling & bracket.closed() & (tries < TRIES)
                        stalling = stalling & ~false_position
                    last_d, last_r, last_ok = front_d, front_r, ~fresh
                    again = stalling & ~stalled  # from the step before, as muscle_step starts
                    alone = stalling & stalled
                    previous = torch.where(at_front > 0, guess[(at_front - 1).clamp(min=0), columns], last.detach())
                    # The rows after it were moved by Newton's steps on it: they start again too.
                    guess = torch.where(again & (here >= at_front), previous, guess)
                    best = torch.where(going & progress, size, best)
                    if bracketing and bool(false_position.any()):
                        guess = torch.where(false_position & (here > at_front), previous, guess)
                        guess = torch.where(false_position & (here == at_front), bracket.false_position(), guess)
                        best = torch.where(false_position, torch.minimum(size, best), best)
                    stalled = (stalled | again) & ~progress
                d = guess
            if bool(alone.any()):
                # Newton cycles on these muscles' front rows: muscle_step solves each alone.
                index = alone.nonzero()[:, 0]
                row = solved[index]
                pick = lambda t: _select(t, alone)  # noqa: E731
                before = torch.cumsum(torch.cat([torch.zeros_like(d[:1]), d]), 0)[row, index]
                prior = torch.where(row > 0, d[(row - 1).clamp(min=0), index], pick(last))
                with torch.no_grad():
                    sub_m, sub_coeffs = _subset(m, coeffs, pick)
                    sub_coeffs = _at_steps(sub_coeffs, per_step, (at + row, index))
                    new, out = muscle_step(
                        MuscleState(
                            (pick(start) + before) * sub_m.optimal_fiber_length, prior * sub_m.optimal_fiber_length
                        ),
                        mt_length[at + row, index],
                        None,
                        activation[at + row, index],
                        dt,
                        sub_m,
                        model,
                        sub_coeffs,
                    )
                    d[row, index] = new.fiber_length_step / sub_m.optimal_fiber_length
                    force[row, index] = out.force / sub_m.max_isometric_force
                    length[row, index] = new.fiber_length / sub_m.optimal_fiber_length
                    solved[index] += 1
                    stalled[index] = False
                    best[index] = torch.inf
                    tries[index] = 0
            front = solved
            k = int(front.min())
            if not k:
                continue
        # The fiber lengths as the window formed them, on which its rows kept
        # the minimum length (a sum over the whole trial would round apart).
        done, done_force, done_length = d[:k], force[:k], length[:k]
        if differentiable:
            done, done_force, done_length = _with_gradient(
                start,
                last,
                done,
                done_force,
                done_length,
                mt_length[at : at + k],
                activation[at : at + k],
                dt,
                m,
                model,
                _at_steps(coeffs, per_step, slice(at, at + k)),
            )
        forces.append(done_force)
        increments.append(done)
        lengths.append(done_length)
        start, last, at = done_length[-1], done[-1], at + k
        if at == steps:
            break
        with torch.no_grad():
            if k == d.shape[0]:
                d, fronts = last.detach().expand(min(width, steps - at), n).clone(), False
            else:
                room = min(width, steps - at) - (d.shape[0] - k)
                d = torch.cat([d[k:], d[-1:].expand(max(room, 0), n)])
                force, length = (torch.cat([x[k:], torch.zeros_like(d[: max(room, 0)])]) for x in (force, length))
                front = front - k
                bracketing = bracketing and bracket.open_anywhere()
        formed = True
    return torch.cat(forces) * m.max_isometric_force, torch.cat(increments), torch.cat(lengths)


def _with_gradient(start, last, d, force, length, mt_length, activation, dt, m, model, coeffs):
    """The window's increments ``d``, tendon force and normalised fiber
    lengths with the gradient of the implicit function theorem (their
    values unchanged): one Newton step of the window's system, its residual
    taken with autograd at ``d``."""
    d = d.detach()
    p = _window_step(start, last, d, mt_length, activation, dt, m, model, coeffs)
    e = p.evaluate(d)
    dr = e.dr.detach()
    # A fiber held at its minimum length: the row is d = low, whose
    # derivative in the fiber length before it is -1 (w = 0).
    held = d <= p.low.detach()
    w = torch.where(held, 0.0, e.through_velocity.detach() / dr)
    rho = torch.where(held, p.low - p.low.detach(), (e.r.detach() - e.r) / dr)
    delta = _solve(w, rho)
    moved = torch.cumsum(delta, 0)
    return (
        d + delta,
        force + (e.tendon_force - e.tendon_force.detach()) + e.tendon_slope.detach() * moved,
        length + (start - start.detach()) + moved,
    )
