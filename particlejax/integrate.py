"""Rollouts: the scene's vector field integrated by diffrax.

    Scene + State -> VectorField -> diffrax.diffeqsolve -> Trajectory (+ Status)

`RK4` is the one solver written here (diffrax has no classic fourth-order
Runge-Kutta): its four stages, written out. Everything else (Euler, Midpoint, Heun,
Tsit5, Dopri8 with a PIDController, Kvaerno5, ...) is diffrax's own and goes through
the same call.
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Callable
from typing import ClassVar

import diffrax
import equinox as eqx
import equinox.internal as eqxi
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from . import _checks
from ._util import summed_by_reduction
from .caches import once_per
from .diagnostics import (
    blame_blowup,
    block_values,
    describe_nonfinite,
    user_functions,
)
from .dynamics import applied_force, trajectory_multipliers, vector_field
from .multipliers import linearize
from .scene import Scene
from .state import (
    MAX_STEPS,
    NONFINITE,
    OK,
    REASONS,
    SOLVER_FAILED,
    State,
    Status,
    Trajectory,
    in_range,
)

_rk4_tableau = diffrax.ButcherTableau(
    c=np.array([0.5, 0.5, 1.0]),
    b_sol=np.array([1 / 6, 1 / 3, 1 / 3, 1 / 6]),
    b_error=np.zeros(4),
    a_lower=(np.array([0.5]), np.array([0.0, 0.5]), np.array([0.0, 0.0, 1.0])),
)


class RK4(diffrax.AbstractSolver):
    """Classic fourth-order Runge-Kutta, 4 stages, for fixed steps.

    The four stages are written out (the Butcher tableau is `RK4.tableau`): diffrax's
    generic Runge-Kutta runs its stages in an inner loop, which costs more than the
    vector field of a small scene (figures in README, "Performance"; measured by
    `python -m particlejax.bench --only perf`).
    It has no embedded error estimate, so it does not drive an adaptive step-size
    controller. Dense output is third-order Hermite.
    """

    tableau: ClassVar[diffrax.ButcherTableau] = _rk4_tableau
    term_structure: ClassVar = diffrax.AbstractTerm
    interpolation_cls: ClassVar[Callable[..., diffrax.AbstractLocalInterpolation]] = (
        diffrax.ThirdOrderHermitePolynomialInterpolation
    )

    def order(self, terms):
        return 4

    def init(self, terms, t0, t1, y0, args):
        return None

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        del solver_state, made_jump
        h = terms.contr(t0, t1)
        half = t0 + 0.5 * (t1 - t0)
        axpy = lambda a, k: jax.tree.map(lambda y, k: y + a * k, y0, k)
        k1 = terms.vf_prod(t0, y0, args, h)
        k2 = terms.vf_prod(half, axpy(0.5, k1), args, h)
        k3 = terms.vf_prod(half, axpy(0.5, k2), args, h)
        k4 = terms.vf_prod(t1, axpy(1.0, k3), args, h)
        y1 = jax.tree.map(
            lambda y, a, b, c, d: y + (a + 2 * (b + c) + d) / 6, y0, k1, k2, k3, k4
        )
        # As diffrax's Runge-Kutta: Hermite data from the first and last stages.
        dense_info = dict(y0=y0, y1=y1, k0=k1, k1=k4)
        return y1, None, dense_info, None, diffrax.RESULTS.successful

    def func(self, terms, t0, y0, args):
        return terms.vf(t0, y0, args)


class _Grid(diffrax.AbstractStepSizeController):
    """Fixed steps to the times ts, shape (N + 1,), as `diffrax.StepTo` takes
    them, without StepTo's runtime checks of ts (`_plan` checked them in NumPy): a
    compiled rollout then holds no host callback, which JAX's persistent
    compilation cache refuses to store."""

    ts: jax.Array

    def wrap(self, direction):
        return self  # t1 > t0: direction is +1

    def init(self, terms, t0, t1, y0, dt0, args, func, error_order):
        return self.ts[1], 2

    def adapt_step_size(
        self, t0, t1, y0, y1_candidate, args, y_error, error_order, controller_state
    ):
        next_t1 = self.ts[jnp.minimum(controller_state, self.ts.shape[0] - 1)]
        ok = diffrax.RESULTS.successful
        return True, t1, next_t1, False, controller_state + 1, ok


class SimulationError(RuntimeError):
    """A rollout failed: the message names the time, the step and the reason."""


def _number(name: str, x, *, positive=True) -> float:
    if isinstance(x, (str, bytes, bool)) or x is None:
        raise TypeError(f"{name}: expected a number, got {x!r}")
    if isinstance(x, jax.core.Tracer):
        raise TypeError(
            f"{name}: must be a concrete number, not a traced value (it fixes the "
            "number of steps and the trajectory's length); close over it instead "
            "of passing it through jax.jit or jax.grad"
        )
    try:
        value = float(x)
    except (TypeError, ValueError):
        raise TypeError(f"{name}: expected a number, got {x!r}") from None
    if not math.isfinite(value) or (positive and value <= 0):
        what = "a finite number > 0" if positive else "a finite number"
        raise ValueError(f"{name}: must be {what}, got {x!r}")
    return value


# How far (relative to dt) the step that t1 implies may be from dt: rounding of
# float32 inputs (a few ulps), never a real difference in the step.
STEP_RTOL = 1e-6


# The memory a rollout may ask for (its time grid, its saved rows, an O(n^2)
# force's pair arrays), in bytes, before `simulate` refuses it without compiling;
# None: MEMORY_FRACTION of the device's memory (the host's physical memory on a
# CPU). A long run belongs in `pj.simulate_to_file`, which holds one chunk at a time.
MEMORY_LIMIT: float | None = None
MEMORY_FRACTION = 0.5
# The most steps one rollout counts (diffrax's step counter is an int32).
MAX_ROLLOUT_STEPS = 2**31 - 1


def memory_limit() -> float:
    """`MEMORY_LIMIT`, or MEMORY_FRACTION of the default device's memory (its
    `bytes_limit`, else the host's physical memory), in bytes."""
    if MEMORY_LIMIT is not None:
        return float(MEMORY_LIMIT)
    try:
        total = float(jax.devices()[0].memory_stats()["bytes_limit"])
    except Exception:  # a CPU device keeps no statistics: the host's memory
        total = float(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    return MEMORY_FRACTION * total


def _bytes(x: float) -> str:
    for unit, size in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if x >= size:
            return f"{x / size:.3g} {unit}"
    return f"{x:.3g} bytes"


def _check_work(
    steps: float, needs: dict[str, float], way_out: str, name: str = "dt"
) -> None:
    """Refuse, before any array is made or program compiled, a rollout of more
    steps than one counts or whose memory (`needs`: what, bytes) exceeds
    `memory_limit()`, with the figures and `way_out`."""
    if steps > MAX_ROLLOUT_STEPS:
        raise ValueError(
            f"dt: the rollout asks for {steps:.3g} steps, more than one rollout "
            f"counts ({MAX_ROLLOUT_STEPS}); take a larger dt or a shorter span"
        )
    total, limit = sum(needs.values()), memory_limit()
    if total > limit:
        parts = ", ".join(f"{what} {_bytes(b)}" for what, b in needs.items() if b)
        raise ValueError(
            f"{name}: the rollout asks for {steps:.3g} steps and {_bytes(total)} of "
            f"memory ({parts}), above the limit of {_bytes(limit)} "
            f"(particlejax.integrate.MEMORY_LIMIT, default {MEMORY_FRACTION:g} of "
            f"the device's memory); {way_out}, or raise "
            "particlejax.integrate.MEMORY_LIMIT"
        )


def time_grid(t0: float, t1: float, dt: float) -> np.ndarray:
    """The times of a fixed-step rollout: N + 1 evenly spaced points from t0 to t1,
    shape (N + 1,), float64, N = (t1 - t0) / dt a whole number.

    Raises ValueError naming t1 (and the nearest t1 that are whole numbers of steps)
    when (t1 - t0) / dt is not whole within STEP_RTOL: a fixed-step method takes
    the steps it was asked for, never a shortened last one.
    """
    span = t1 - t0
    ratio = span / dt
    _check_work(
        ratio,
        {"the time grid": 8.0 * (ratio + 1)},
        "take a larger dt (pj.simulate_to_file holds the grid of the whole run too)",
    )
    steps = max(round(ratio), 1)
    if abs(span / steps - dt) > STEP_RTOL * dt:
        below = max(math.floor(ratio), 1)
        options = sorted({below, below + 1})
        nearest = " or ".join(f"t1 = {t0 + k * dt:.10g} ({k} steps)" for k in options)
        raise ValueError(
            f"t1: t1 - t0 = {span:.10g} is not a whole number of steps of dt = "
            f"{dt:g} ({ratio:.6g} steps); fixed steps are taken as asked, so pass "
            f"{nearest}, or another dt"
        )
    ts = t0 + (span / steps) * np.arange(steps + 1, dtype=np.float64)
    ts[-1] = t1
    return ts


def _step_to_times(controller: diffrax.StepTo, t0: float, t1: float) -> np.ndarray:
    """The times of a user's `diffrax.StepTo(ts)`: they must run from t0 to t1 (as
    the times' own dtype holds them)."""
    ts = _checks.values(controller.ts)
    if ts is None:
        raise TypeError("stepsize_controller: StepTo(ts) needs concrete times")
    ends = np.asarray([t0, t1]).astype(ts.dtype)
    if ts[0] != ends[0] or ts[-1] != ends[1] or np.any(np.diff(ts) <= 0):
        raise ValueError(
            f"stepsize_controller: StepTo(ts) must increase from t0 = {t0:g} to t1 "
            f"= {t1:g}, got ts from {ts[0]:g} to {ts[-1]:g}"
        )
    return np.asarray(ts, dtype=np.float64)


# A start state's violation, relative to its scale, accepted by default: what a
# coarse fixed step leaves behind (an 8-link chain after 10 s of RK4 at dt = 1e-2
# continues: tests/test_integrate.py, test_a_run_continues_from_its_own_last_state),
# which the Baumgarte feedback pulls back, so a run continues from its own last
# state; a state really off (a rod a percent too long, a velocity along a rod) is
# refused.
MANIFOLD_RTOL = 1e-3


def _manifold_tolerance(q, v):
    """(tolerance on |C|, on |J v|): MANIFOLD_RTOL of the positions' extent and of
    the speed scale (extent per unit time plus the largest speed), never below a
    few hundred ulps of the dtype."""
    eps = jnp.finfo(q.dtype).eps
    extent = 1 + jnp.max(jnp.abs(q - jnp.mean(q, axis=0)), initial=0.0)
    speed = extent + jnp.max(jnp.abs(v), initial=0.0)
    rtol = jnp.maximum(MANIFOLD_RTOL, 1e3 * eps)
    return rtol * extent, rtol * speed


@eqx.filter_jit
def _violation(scene: Scene, state: State, tol, t0):
    """(max |C|, max |dC/dt|, their tolerances, whether either is exceeded, every
    block's values (`diagnostics.block_values`)), at the start time t0 (which
    driven blocks read): one program for the start checks."""
    jac = linearize(scene.constraints, state.q, state.v, t0)
    zero = jnp.zeros((0,), state.q.dtype)  # blocks of no rows: nothing violated
    c = jnp.max(jnp.abs(jac.C if jac.m else zero), initial=0.0)
    cdot = jnp.max(jnp.abs(jac.Cdot if jac.m else zero), initial=0.0)
    tol_c, tol_cdot = (
        _manifold_tolerance(state.q, state.v) if tol is None else (tol, tol)
    )
    values = block_values(scene, state, t0)
    return c, cdot, tol_c, tol_cdot, (c > tol_c) | (cdot > tol_cdot), values


def _check_on_manifold(scene: Scene, state: State, tol, t0=0.0):
    """Refuse a state off C = 0 or dC/dt = 0 at t0, pointing to pj.project, and a
    block (a user's function) that is not finite there, naming it."""
    if not scene.constraints and not any(user_functions(f) for f in scene.forces):
        return state  # library forces of finite arrays: nothing to evaluate
    t0 = jnp.asarray(t0, state.q.dtype)
    c, cdot, tol_c, tol_cdot, bad, values = _violation(scene, state, tol, t0)
    hint = (
        "the initial state is off the constraint manifold (|C| or |J v| above "
        "tolerance); call pj.project(scene, state) first, or pass a larger manifold_tol"
    )
    if _checks.concrete(bad):
        # A traced force (under jax.grad of its parameter) is the rollout's to see.
        known = all(_checks.concrete(x) for x in jax.tree.leaves(values))
        blame = describe_nonfinite(scene, values, t0) if known else None
        if blame is not None:
            raise ValueError(f"state0: {blame}")
        if bool(bad):
            raise ValueError(
                f"state0: {hint}: max |C| = {float(c):.3g} (tolerance "
                f"{float(tol_c):.3g}), max |J v| = {float(cdot):.3g} (tolerance "
                f"{float(tol_cdot):.3g})"
            )
        return state
    _warn_if_geometry_is_traced(scene, state)
    # Traced (under jit or grad, a fit): a non-finite block is left to the rollout,
    # whose status says NONFINITE (a fit's loss is then inf, not a crash).
    return eqx.error_if(state, bad, f"particlejax.simulate: {hint}")


def _warn_if_geometry_is_traced(scene: Scene, state: State) -> None:
    """Under jax.grad with respect to a constraint's parameters (a rod length, a
    pin point) the start state, if it is fixed, stays where it was: at a nudged
    parameter it lies off the manifold, so the derivative is that of another
    problem (a start the feedback pulls back). Say so, with the route that works."""
    traced = lambda tree: any(
        isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(tree)
    )
    if traced(scene.constraints) and not traced(state):
        warnings.warn(
            "particlejax.simulate: the constraints' parameters are traced (e.g. "
            "under jax.grad with respect to a rod length) but state0 is fixed, so "
            "the derivative moves the start off the constraint manifold; build the "
            "scene and its state together from the parameter (as "
            "pj.scenes.chain(n, length=L) does) or pj.project the state inside the "
            "differentiated function",
            stacklevel=4,
        )


def _check_driven(scene: Scene, solver) -> None:
    """The position-level integrators project onto C(q) = 0: refuse C(t, q)."""
    from .integrators import RATTLE, FastProjection

    if isinstance(solver, (RATTLE, FastProjection)) and any(
        c.depends_on_time for c in scene.constraints
    ):
        raise ValueError(
            f"solver: pj.{type(solver).__name__}() projects onto constraints fixed "
            "in time, C(q) = 0, and this scene has a driven one, C(t, q); use "
            "pj.RK4() or another diffrax solver"
        )


@eqx.filter_jit
def _force_velocity_jvp(scene: Scene, state: State, u):
    """(d applied force / d v) u, shape (n, d): compiled once per structure (eagerly,
    op by op, it cost more than a short rollout)."""
    a = lambda v: applied_force(scene, 0.0, State(state.q, v))
    return jax.jvp(a, (state.v,), (u,))[1]


def _check_separable(scene: Scene, state: State) -> None:
    """SemiImplicitEuler's velocity update sees positions only: refuse what needs v."""
    if scene.constraints:
        raise ValueError(
            "solver: diffrax.SemiImplicitEuler() cannot enforce constraints (the "
            "multiplier system needs velocities); use pj.RK4() or another solver"
        )
    # A random direction: a uniform one would miss forces on relative velocity.
    u = np.random.default_rng(0).normal(size=state.v.shape).astype(state.v.dtype)
    with jax.ensure_compile_time_eval():  # concrete in a caller's jit too
        dadv = _force_velocity_jvp(scene, state, jnp.asarray(u))
    if _checks.concrete(dadv) and np.any(np.asarray(dadv) != 0):
        raise ValueError(
            "solver: diffrax.SemiImplicitEuler() needs forces independent of "
            "velocity, but this scene has velocity-dependent forces (drag or spring "
            "damping); use pj.RK4() or another solver"
        )


def _nonfinite(t, y, args, **kwargs):
    """True once the state is non-finite or out of range (`pj.state.in_range`).

    Stopping before any inf or NaN is formed keeps the reverse pass of a blown-up
    rollout finite: lineax's tangent solves raise on a NaN cotangent (an L-BFGS line
    search that probes an unstable point would otherwise crash a fit).
    """
    leaves = jax.tree_util.tree_leaves(y)
    return jnp.any(jnp.stack([jnp.any(~in_range(x)) for x in leaves]))


def _with_tolerances(solver, controller, dtype):
    """Implicit solvers take their Newton tolerances from an adaptive controller; at
    fixed steps give them tolerances of the dtype instead."""
    if not isinstance(solver, diffrax.AbstractImplicitSolver) or not isinstance(
        controller, (diffrax.ConstantStepSize, diffrax.StepTo, _Grid)
    ):
        return solver
    finder = solver.root_finder
    if isinstance(finder.rtol, (int, float, jax.Array)):
        return solver  # the caller set them
    tol = float(jnp.finfo(dtype).eps) ** 0.5  # the chord iteration stalls tighter
    return eqx.tree_at(
        lambda s: (s.root_finder.rtol, s.root_finder.atol, s.root_finder.norm),
        solver,
        (tol, tol, optx.max_norm),
    )


# Fixed steps of these solvers run in `_fixed_steps`, a lax.scan; any other solver,
# an explicit adjoint, a progress meter or extra diffrax options go through
# diffrax.diffeqsolve.
def _lean_solvers():
    return (RK4, diffrax.Euler, diffrax.SemiImplicitEuler, diffrax.AbstractERK)


# Reverse mode recomputes each saved segment once (jax.checkpoint over it) and, in
# segments longer than this many steps, blocks of about its square root once more,
# so the memory of a gradient grows with the saved rows and sqrt(save_every), not
# with the number of steps (a small scene's isolated steps: up to
# ISOLATED_SEGMENT_NUMBERS numbers of states a segment, then in blocks as well).
SEGMENT_STEPS = 16

# A small scene's step is a hundred-odd kernels of a few numbers each, and what it
# costs is their dispatch: XLA's CPU runtime runs a loop body's kernels inline only
# when every buffer of that body is small, and reverse mode puts the stacked
# residuals of a segment's steps in the loop bodies, which then run through its
# thread pool (several times the forward cost per kernel, measured by
# particlejax.bench.gradients). For states of at most this many numbers (q and v
# together: an 8-link chain has 36) the step runs as its own computation, a
# lax.cond on `alive`, whose kernels run inline, and under jax.checkpoint, so the
# reverse pass stores one state per step, not the step's intermediates, and
# recomputes each step just before its transpose. Larger states (a 10x10 cloth)
# are limited by arithmetic, which the recomputation would only add to.
ISOLATED_MAX_SIZE = 256
ISOLATED_SEGMENT_NUMBERS = 2**16


def _isolated(y0) -> bool:
    """Whether a fixed-step rollout from y0 runs each step isolated (see
    ISOLATED_MAX_SIZE): on CPU, where a cond costs no device-to-host copy of its
    predicate, for states of at most ISOLATED_MAX_SIZE numbers."""
    size = sum(x.size for x in jax.tree.leaves(y0))
    return jax.default_backend() == "cpu" and size <= ISOLATED_MAX_SIZE


def _scan_steps(step, carry, t0s, t1s, most=SEGMENT_STEPS):
    """`step` over the steps t0s[k] -> t1s[k], shape (K,), as one lax.scan; for K >
    `most`, as blocks of ~sqrt(K) steps, each recomputed in reverse mode."""
    k = t0s.shape[0]
    body = lambda c, tt: (step(c, *tt), None)
    if k <= most:
        return jax.lax.scan(body, carry, (t0s, t1s))[0]
    size = math.isqrt(k)
    blocks, rest = divmod(k, size)
    block = jax.checkpoint(lambda c, tt: (jax.lax.scan(body, c, tt)[0], None))
    head = lambda x: x[: blocks * size].reshape(blocks, size)
    carry = jax.lax.scan(block, carry, (head(t0s), head(t1s)))[0]
    if rest:
        carry = jax.lax.scan(body, carry, (t0s[blocks * size :], t1s[blocks * size :]))[
            0
        ]
    return carry


def _fixed_steps(terms, solver, y0, ts, save_every, n_save, n_steps):
    """A fixed-step rollout over the grid ts, shape (N + 1,), as diffrax.diffeqsolve
    runs it with `SaveAt(t0=True, steps=save_every, t1=True)` and the non-finite
    event, without its general loop: (rows t (n_save,), rows y (n_save, ...), the
    code, the time reached, the steps taken).

    Steps are the solver's own `step`, so every state is bit for bit diffrax's. The
    rows are the ends of segments of save_every steps (an outer lax.scan), each
    segment an inner lax.scan under jax.checkpoint. After the first state out of
    range the loop stops: that state is the last row, later rows are inf. Stopped
    steps are recomputed from y0 and discarded (a `where` on both sides), which
    keeps their cotangents finite; a small state's step is a lax.cond on `alive`
    besides (ISOLATED_MAX_SIZE), which skips them unless vmap batches the cond
    into both branches.
    """
    t_end = ts[-1]
    floor = t_end
    for _ in range(100):  # diffrax rounds a step ending within 100 ulps onto t1
        floor = eqxi.prevbefore(floor)
    t0s = jnp.minimum(ts[:n_steps], t_end)
    t1s = ts[1 : n_steps + 1]
    t1s = jnp.where(t1s > floor, t_end, t1s)
    state0 = solver.init(terms, t0s[0], t1s[0], y0, None)
    select = lambda p, a, b: jax.tree.map(lambda a, b: jnp.where(p, a, b), a, b)

    def advance(y, state, t0, t1):
        y1, _, _, state1, _ = solver.step(terms, t0, t1, y, None, state, False)
        return y1, state1

    isolated = _isolated(y0)

    def step(carry, t0, t1):
        y, state, alive, t_stop, taken = carry
        y_in, state_in = select(alive, (y, state), (y0, state0))
        if isolated:
            keep = lambda y, state, t0, t1: (y, state)
            # The branch is checkpointed too, so in reverse mode the step is
            # recomputed inside the cond's transpose, one computation with it:
            # no residuals pass between a forward cond and a transposed one.
            go = jax.checkpoint(advance)
            y1, state1 = jax.lax.cond(alive, go, keep, y_in, state_in, t0, t1)
        else:
            y1, state1 = advance(y_in, state_in, t0, t1)
        y1, state1 = select(alive, (y1, state1), (y, state))
        stops = alive & _nonfinite(t1, y1, None)
        taken = taken + alive.astype(taken.dtype)
        return y1, state1, alive & ~stops, jnp.where(stops, t1, t_stop), taken

    if isolated:
        step = jax.checkpoint(step)
    # Isolated, reverse mode stacks one state per step: a segment of up to
    # ISOLATED_SEGMENT_NUMBERS numbers of states needs no blocks (and no third
    # forward computation of its steps).
    size = sum(x.size for x in jax.tree.leaves((y0, state0)))
    most = (
        max(SEGMENT_STEPS, ISOLATED_SEGMENT_NUMBERS // max(size, 1))
        if isolated
        else SEGMENT_STEPS
    )

    @jax.checkpoint
    def segment(carry, tt):
        alive_before = carry[2]
        carry = _scan_steps(step, carry, *tt, most)
        y, _, alive, t_stop, _ = carry
        inf = jax.tree.map(lambda x: jnp.full_like(x, jnp.inf), y)
        row_y = select(alive_before, y, inf)
        row_t = jnp.where(alive_before, jnp.where(alive, tt[1][-1], t_stop), jnp.inf)
        return carry, (row_t, row_y)

    carry = (
        y0,
        state0,
        jnp.array(True),
        jnp.asarray(jnp.inf, ts.dtype),
        jnp.array(0),
    )
    segments, rest = divmod(n_steps, save_every)
    rows_t, rows_y = [ts[:1]], [jax.tree.map(lambda x: x[None], y0)]
    if segments:
        split = lambda x: x[: segments * save_every].reshape(segments, save_every)
        carry, (row_t, row_y) = jax.lax.scan(segment, carry, (split(t0s), split(t1s)))
        rows_t.append(row_t)
        rows_y.append(row_y)
    if rest:
        tail = (t0s[segments * save_every :], t1s[segments * save_every :])
        carry, (row_t, row_y) = segment(carry, tail)
        rows_t.append(row_t[None])
        rows_y.append(jax.tree.map(lambda x: x[None], row_y))
    _, _, alive, t_stop, taken = carry
    rows_t = jnp.concatenate(rows_t)
    rows_y = jax.tree.map(lambda *xs: jnp.concatenate(xs), *rows_y)
    assert rows_t.shape[0] == n_save
    stopped = ~alive
    complete = OK if n_steps == ts.shape[0] - 1 else MAX_STEPS
    code = jnp.where(stopped, jnp.asarray(NONFINITE), jnp.asarray(complete))
    t_reached = jnp.where(stopped, t_stop, t1s[-1])
    return rows_t, rows_y, code, t_reached, taken


@eqx.filter_jit
def _rollout(scene, state0, *options):
    """`_traced_rollout`; a small scene's (`_isolated`) few-coordinate sums are
    reductions there (`_util.summed_by_reduction`), in every solver's steps."""
    with summed_by_reduction(_isolated(state0)):
        return _traced_rollout(scene, state0, *options)


def _traced_rollout(
    scene,
    state0,
    t0,
    t1,
    dt0,
    solver,
    controller,
    save_every,
    n_save,
    max_steps,
    adjoint,
    progress_meter,
    diffrax_options,
):
    if isinstance(solver, diffrax.SemiImplicitEuler):
        # Symplectic Euler splits the state: q moves with v, then v with a(q).
        f = vector_field(scene, state0.d)
        term = (
            diffrax.ODETerm(lambda t, v, args: v),
            diffrax.ODETerm(lambda t, q, args: f(t, State(q, jnp.zeros_like(q))).v),
        )
        y0 = (state0.q, state0.v)
    else:
        term = diffrax.ODETerm(vector_field(scene, state0.d))
        y0 = state0
    lean = (
        isinstance(controller, _Grid)
        and adjoint is None
        and isinstance(progress_meter, diffrax.NoProgressMeter)
        and not diffrax_options
        and isinstance(solver, _lean_solvers())
    )
    if lean:
        # diffrax wraps the terms to integrate backwards (times by a direction of
        # +-1); at +1 that is exact, so the bare terms give the same steps.
        ts, ys, code, t_reached, steps = _fixed_steps(
            term,
            solver,
            y0,
            controller.ts,
            save_every,
            n_save,
            min(max_steps, controller.ts.shape[0] - 1),
        )
        q, v = ys if isinstance(ys, tuple) else (ys.q, ys.v)
        return Trajectory(ts, q, v, Status(code=code, t=t_reached, steps=steps))
    if adjoint is None:
        adjoint = diffrax.RecursiveCheckpointAdjoint()
    if isinstance(controller, _Grid):
        # Save every k-th step itself: exact values, no interpolation.
        rows = diffrax.SubSaveAt(t0=True, steps=save_every, t1=True)
    else:
        steps = jnp.arange(n_save, dtype=jnp.result_type(float))
        rows = diffrax.SubSaveAt(ts=jnp.minimum(t0 + dt0 * save_every * steps, t1))
    saveat = diffrax.SaveAt(subs=(rows, diffrax.SubSaveAt(t1=True)))
    sol = diffrax.diffeqsolve(
        term,
        solver,
        t0,
        t1,
        dt0,
        y0,
        saveat=saveat,
        stepsize_controller=controller,
        adjoint=adjoint,
        event=diffrax.Event(_nonfinite),
        max_steps=max_steps,
        throw=False,
        progress_meter=progress_meter,
        **diffrax_options,
    )
    (ts, ts_end), (ys, _) = sol.ts, sol.ys
    q, v = ys if isinstance(ys, tuple) else (ys.q, ys.v)
    code = _code(sol.result)
    status = Status(code=code, t=ts_end[0], steps=sol.stats["num_steps"])
    return Trajectory(ts[:n_save], q[:n_save], v[:n_save], status)


# diffrax's outcomes as ours; any other is a failure of the solver.
_OUTCOME_OF = (
    (diffrax.RESULTS.successful, OK),
    (diffrax.RESULTS.event_occurred, NONFINITE),  # the non-finite event
    (diffrax.RESULTS.max_steps_reached, MAX_STEPS),
)


def _code(result) -> jax.Array:
    """Status.code of a diffrax result, shape ()."""
    return jnp.select(
        [result == r for r, _ in _OUTCOME_OF],
        [jnp.asarray(code) for _, code in _OUTCOME_OF],
        jnp.asarray(SOLVER_FAILED),
    )


_KEEP = (
    "Pass throw=False to keep the trajectory up to the failure "
    "(trajectory.completed())."
)


_EXPLICIT_HINT = (
    "a smaller dt or an implicit solver such as diffrax.Kvaerno5() may help. "
)


def _failure_hint(solver) -> str:
    """What to try when `solver`'s own solves fail (a solver failure), or ''."""
    from .integrators import RATTLE, FastProjection, LinearlyImplicitEuler

    name = type(solver).__name__
    if isinstance(solver, LinearlyImplicitEuler):
        return (
            f"pj.{name}: a step's linear solve or its constraint projection did not "
            "converge. The iterative solve (CG or GMRES: taken where the scene's "
            "indices are traced, as in a scene passed through jax.jit, or where "
            "rtol, atol or max_steps is given) stalls above its rtol on stiff "
            "springs in float32 (its accuracy floor is about the condition number "
            "times eps): use float64, the direct solve (close over a concrete scene "
            "instead of passing it through jax.jit), or a looser rtol. "
        )
    if isinstance(solver, (RATTLE, FastProjection)):
        return (
            f"pj.{name}: the projection onto the constraints did not reach tol "
            "within max_iters Newton iterations: raise max_iters or substeps, or "
            "take a smaller dt (README, 'Large steps'). "
        )
    return ""


class _Plan(eqx.Module):
    """What a rollout runs, checked and resolved once: the scene with its multiplier
    solver chosen, the start state, the ODE solver and step-size controller, the
    times (t0, t1, dt0 as arrays: a new t1 or dt of the same step count reuses the
    compiled rollout) and the saved rows."""

    scene: Scene
    state0: State
    times: tuple
    solver: diffrax.AbstractSolver
    controller: diffrax.AbstractStepSizeController
    save_every: int = eqx.field(static=True)
    n_save: int = eqx.field(static=True)
    max_steps: int = eqx.field(static=True)


def _check_int(name: str, x, *, optional=False) -> None:
    if optional and x is None:
        return
    if isinstance(x, bool) or not isinstance(x, (int, np.integer)) or x < 1:
        raise ValueError(f"{name}: must be an int >= 1, got {x!r}")


def _check_solver(solver, controller) -> None:
    if solver is not None and not isinstance(solver, diffrax.AbstractSolver):
        raise TypeError(
            f"solver: expected a diffrax solver instance such as pj.RK4() or "
            f"diffrax.Tsit5(), got {solver!r} (the multiplier solve, pj.Dense() or "
            "pj.CG(), is the Scene's multipliers=)"
        )
    if controller is not None and not isinstance(
        controller, diffrax.AbstractStepSizeController
    ):
        raise TypeError(
            "stepsize_controller: expected a diffrax step-size controller such as "
            f"diffrax.PIDController(rtol=..., atol=...), got {controller!r}"
        )
    if isinstance(controller, diffrax.PIDController) and not isinstance(
        solver, diffrax.AbstractAdaptiveSolver
    ):
        name = "RK4" if solver is None else type(solver).__name__
        raise ValueError(
            f"stepsize_controller: {name}() has no embedded error estimate, so it "
            "cannot adapt its step; use diffrax.Tsit5() or diffrax.Dopri8() with a "
            "PIDController, or fixed steps"
        )


def _check_rows(scene, state0, n_save, steps) -> None:
    """Refuse, before compiling, saved rows or a force's pair arrays that do not
    fit in memory (`_check_work`)."""
    n, d = state0.q.shape
    size = jnp.dtype(state0.q.dtype).itemsize
    pairs = max((f.work_bytes(n, d, size) for f in scene.forces), default=0)
    if pairs > memory_limit():
        name, way_out = "scene", "split the particles among several scenes"
    else:
        name, way_out = (
            "dt",
            (
                "save fewer rows (save_every=k), write them to disk a chunk at a time "
                "(pj.simulate_to_file), or take a larger dt"
            ),
        )
    rows = float(n_save) * (2 * n * d + 1) * size
    _check_work(
        steps,
        {
            f"{float(n_save):.4g} saved rows": rows,
            "an O(n^2) force's pair arrays": float(pairs),
        },
        way_out,
        name,
    )


def _prepared_solver(solver, scene: Scene, state0: State):
    """`solver` with what it builds from the concrete, resolved scene (a
    position-level integrator's `prepared`: the linearly implicit step's
    assembly), as `Scene.resolved` prepares the multiplier solver, before
    anything is traced; other solvers unchanged."""
    prepared = getattr(solver, "prepared", None)
    return prepared(scene, state0) if callable(prepared) else solver


def _plan(
    scene,
    state0,
    t0,
    t1,
    dt,
    *,
    solver=None,
    save_every=1,
    throw=True,
    stepsize_controller=None,
    max_steps=None,
    manifold_tol=None,
) -> _Plan:
    """Check the arguments of a rollout (ValueError or TypeError naming the one that
    is wrong) and resolve them into a `_Plan`; shared by `simulate` and the
    functions built on it."""
    if not isinstance(scene, Scene):
        raise TypeError(f"scene: expected a pj.Scene, got {type(scene).__name__}")
    t0 = _number("t0", t0, positive=False)
    scene.check_state(state0, t0)
    scene = scene.resolved(state0.d)
    t1 = _number("t1", t1, positive=False)
    dt = _number("dt", dt)
    if t1 <= t0:
        raise ValueError(f"t1: must be > t0 = {t0}, got {t1}")
    _check_int("save_every", save_every)
    _check_int("max_steps", max_steps, optional=True)
    if not isinstance(throw, bool):
        raise TypeError(f"throw: expected True or False, got {throw!r}")
    _check_solver(solver, stepsize_controller)
    if manifold_tol is not None and manifold_tol != math.inf:  # inf: no check
        manifold_tol = _number("manifold_tol", manifold_tol)
    for name, x in (("state0.q", state0.q), ("state0.v", state0.v)):
        a = _checks.values(x)
        if a is not None and not np.all(np.isfinite(a)):
            raise ValueError(f"{name}: must be finite, got {a}")
    state0 = once_per(
        (scene, state0),
        ("on manifold", manifold_tol, t0),
        lambda: _check_on_manifold(scene, state0, manifold_tol, t0),
    )
    solver = RK4() if solver is None else solver
    _check_driven(scene, solver)
    solver = _prepared_solver(solver, scene, state0)
    if isinstance(solver, diffrax.SemiImplicitEuler):
        once_per((scene, state0), "separable", lambda: _check_separable(scene, state0))
    controller = stepsize_controller
    # Times as arrays of the state's float type, not Python floats.
    time = lambda x: jnp.asarray(x, dtype=jnp.result_type(float))
    fixed = controller is None or isinstance(
        controller, (diffrax.ConstantStepSize, diffrax.StepTo)
    )
    if fixed:
        # Fixed steps on an explicit grid: exactly the steps asked for, each of
        # dt (to rounding), and a chunk of a run is a slice of the same grid.
        if isinstance(controller, diffrax.StepTo):
            ts = _step_to_times(controller, t0, t1)
        else:
            ts = time_grid(t0, t1, dt)
        steps = len(ts) - 1
        controller = _Grid(time(ts))
        max_steps = steps if max_steps is None else max_steps
        n_save = 1 + math.ceil(min(steps, max_steps) / save_every)
        times = (time(t0), time(t1), None)
    else:
        max_steps = 100_000 if max_steps is None else max_steps
        n_save = 1 + math.ceil((t1 - t0) / (dt * save_every) - 1e-9)
        times = (time(t0), time(t1), time(dt))
    _check_rows(scene, state0, n_save, max_steps)
    solver = _with_tolerances(solver, controller, state0.q.dtype)
    return _Plan(
        scene, state0, times, solver, controller, int(save_every), n_save, max_steps
    )


def simulate(
    scene: Scene,
    state0: State,
    t1: float,
    dt: float,
    *,
    solver: diffrax.AbstractSolver | None = None,
    save_every: int = 1,
    throw: bool = True,
    t0: float = 0.0,
    stepsize_controller: diffrax.AbstractStepSizeController | None = None,
    max_steps: int | None = None,
    progress: bool = False,
    adjoint: diffrax.AbstractAdjoint | None = None,
    manifold_tol: float | None = None,
    save_multipliers: bool = False,
    **diffrax_options,
) -> Trajectory:
    """Integrate `scene` from `state0` over [t0, t1].

    scene: the `pj.Scene`.  state0: the initial `pj.State`, q and v of shape (n, d),
    on the constraint manifold (see `pj.project`).
    t1: final time.  dt: the step (the initial step for an adaptive controller).
    With fixed steps (the default) t1 - t0 must be a whole number of steps of dt
    (to rounding): every step is dt, none is shortened to land on t1 (a
    ValueError names the nearest t1 that are).
    solver: any diffrax ODE solver; default `pj.RK4()`.
    save_every: keep every k-th step (with an adaptive controller: a grid of
    spacing save_every * dt, by dense interpolation). t1 is always kept.
    throw: raise `SimulationError` (naming the time) if the state turns non-finite
    or the solver fails; with throw=False the trajectory keeps the rows computed
    before the failure (later rows are inf) and `trajectory.status` says when and
    why it stopped.
    stepsize_controller: default fixed steps of dt (`diffrax.ConstantStepSize()`);
    `diffrax.StepTo(ts)` takes fixed steps to the times ts (t0 = ts[0], t1 =
    ts[-1]); `diffrax.PIDController(rtol, atol)` with `diffrax.Tsit5()` adapts.
    max_steps: step cap; default: the number of fixed steps, or 100,000 adaptive.
    progress: show a tqdm progress bar (diffrax.TqdmProgressMeter).
    adjoint: diffrax adjoint for reverse mode. Default: fixed steps of pj.RK4,
    diffrax.Euler, SemiImplicitEuler or an explicit Runge-Kutta run as a lax.scan
    over segments of save_every steps, each recomputed once in reverse mode (long
    segments in blocks of ~sqrt(save_every) steps), so memory grows with the saved
    rows, not the steps; anything else, or an adjoint given here, goes through
    diffrax.diffeqsolve (default diffrax.RecursiveCheckpointAdjoint). Both give
    the same rows bit for bit. Forward mode (`jax.jvp`, `jax.jacfwd`) through
    the latter needs adjoint=diffrax.ForwardMode() (the default is reverse
    only: a TypeError says so).
    manifold_tol: the |C| and |J v| above which state0 is refused; default
    MANIFOLD_RTOL (1e-3) of the positions' extent and of the speed scale, so the
    last state of a run (`trajectory.state(-1)`) is a legal start while a state
    really off C = 0 is refused; `math.inf` turns the check off. For a driven
    scene the check reads the constraints at t0, so a continued run passes t0.
    save_multipliers: also record `pj.constraint_multipliers` at every saved row,
    as `trajectory.multipliers` (a tuple per constraint block, each with a leading
    axis T); else it is None.
    diffrax_options: passed on to `diffrax.diffeqsolve`.

    Returns a `pj.Trajectory` with t (T,), q and v (T, n, d). Usable inside
    `jax.jit`, `jax.vmap` and `jax.grad` (t0, t1, dt, save_every are then Python
    numbers closed over, since they fix the trajectory's length).
    """
    if not isinstance(save_multipliers, bool):
        raise TypeError(
            f"save_multipliers: expected True or False, got {save_multipliers!r}"
        )
    plan = _plan(
        scene,
        state0,
        t0,
        t1,
        dt,
        solver=solver,
        save_every=save_every,
        throw=throw,
        stepsize_controller=stepsize_controller,
        max_steps=max_steps,
        manifold_tol=manifold_tol,
    )
    meter = diffrax.TqdmProgressMeter() if progress else diffrax.NoProgressMeter()
    try:
        traj = _rollout(
            plan.scene,
            plan.state0,
            *plan.times,
            plan.solver,
            plan.controller,
            plan.save_every,
            plan.n_save,
            plan.max_steps,
            adjoint,
            meter,
            diffrax_options,
        )
    except TypeError as err:
        if adjoint is not None or "forward-mode autodiff" not in str(err):
            raise
        raise TypeError(
            "pj.simulate: forward mode (jax.jvp, jax.jacfwd) through a rollout of "
            f"{type(plan.solver).__name__} needs adjoint=diffrax.ForwardMode(): "
            "the default adjoint, diffrax.RecursiveCheckpointAdjoint(), is "
            "reverse mode only (pj.fit(jacobian='forward') passes it itself). "
            "Fixed steps of pj.RK4 and the explicit Runge-Kutta methods take "
            "either mode."
        ) from err
    if save_multipliers:
        traj = eqx.tree_at(
            lambda tr: tr.multipliers,
            traj,
            trajectory_multipliers(plan.scene, traj),
            is_leaf=lambda x: x is None,
        )
    if not throw:
        return traj
    status = traj.status
    if _checks.concrete(status.code):
        if status.code.ndim == 0 and int(status.code) != OK:
            blame = (
                blame_blowup(plan.scene, traj, dt) if status.code == NONFINITE else ""
            )
            if status.code == SOLVER_FAILED:
                blame = _failure_hint(plan.solver)
            raise SimulationError(f"{status.describe(dt)}. {blame}{_KEEP}")
        return traj
    # Inside a trace the time is not known, the outcome is: its own message.
    hint = _failure_hint(plan.solver) or _EXPLICIT_HINT
    return eqx.branched_error_if(
        traj,
        status.code != OK,
        status.code,
        [
            f"particlejax.simulate: {reason}; "
            + (hint if code == SOLVER_FAILED else _EXPLICIT_HINT)
            + "Call with throw=False to get the time and the trajectory up to the "
            "failure."
            for code, reason in REASONS.items()
        ],
    )
