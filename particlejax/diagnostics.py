"""What a state or a trajectory says about itself: energy, the work a drive does,
constraint violation, and the projection of a state onto the constraint manifold.

A driven scene (a constraint C(t, q), a force with a potential U(t, q)) needs the
time: a trajectory carries its own; a single state takes `t=`.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._util import finite_mass
from .constraints import LocalConstraint
from .dynamics import _acceleration, _solve
from .multipliers import linearize
from .multipliers.jacobian import block_rows
from .scene import Scene
from .state import State, Trajectory


def _over_rows(fn, x: State | Trajectory, t=None, *, needs_t=False):
    """Apply fn(t, q, v) to one state, or to every row of a trajectory (or batch).

    A trajectory brings its own times; a state takes t (required when needs_t,
    i.e. the scene is driven; else 0, which nothing reads).
    """
    if isinstance(x, Trajectory):
        q, v, t = x.q, x.v, x.t
    elif isinstance(x, State):
        q, v = x.q, x.v
        if t is None:
            if needs_t:
                raise ValueError(
                    "t: the scene depends on time (a driven constraint or force), "
                    "so a single state needs its time: pass t=..."
                )
            t = 0.0
        t = jnp.broadcast_to(jnp.asarray(t, q.dtype), q.shape[:-2])
    else:
        raise TypeError(f"expected a pj.State or pj.Trajectory, got {type(x).__name__}")
    t = jnp.asarray(t).astype(q.dtype)
    for _ in range(q.ndim - 2):
        fn = jax.vmap(fn)
    return fn(t, q, v)


@eqx.filter_jit
def kinetic_energy(scene: Scene, x: State | Trajectory) -> Float[Array, "*T"]:
    """sum_i m_i |v_i|^2 / 2 over movable particles; shape () or (T,)."""
    m = finite_mass(scene.mass)
    return _over_rows(lambda t, q, v: 0.5 * jnp.sum(m[:, None] * v * v), x)


def _potential(scene: Scene, t, q):
    total = jnp.zeros((), q.dtype)
    for force in scene.forces:
        u = force.potential_at(t, q, scene.mass)
        if u is not None:
            total = total + u
    return total


def _forces_driven(scene: Scene) -> bool:
    return any(f.depends_on_time for f in scene.forces)


@eqx.filter_jit
def potential_energy(scene: Scene, x: State | Trajectory, t=None) -> Float[Array, "*T"]:
    """The sum of the conservative forces' potentials U(q), or U(t, q) for driven
    ones (`pj.Potential(U(t, q))`, `pj.Tether`) at the state's time; shape () or
    (T,). t: the time of a single state (a trajectory brings its own)."""
    U = lambda t, q, v: _potential(scene, t, q)
    return _over_rows(U, x, t, needs_t=_forces_driven(scene))


@eqx.filter_jit
def energy(scene: Scene, x: State | Trajectory, t=None) -> Float[Array, "*T"]:
    """Kinetic plus potential energy of the conservative forces, T + U(t, q);
    shape () or (T,). t: the time of a single state (a trajectory brings its own).

    Drag and spring damping have no potential: with them energy only decreases.
    In a driven scene this is the instantaneous mechanical energy, not a conserved
    total: a moving constraint and a time-dependent potential put energy in and
    take it out. `drive_work` integrates what they put in, so
    energy - energy[0] - drive_work is the work of the non-conservative forces
    (zero without drag or damping).
    """
    return kinetic_energy(scene, x) + potential_energy(scene, x, t)


def _drive_power(scene: Scene, t, q, v):
    """dU/dt at fixed q (summed over forces) plus the constraint force's power
    Qc . v; shape ()."""
    dUdt = jax.jvp(lambda t: _potential(scene, t, q), (t,), (jnp.ones_like(t),))[1]
    _, Qc, _ = _solve(scene, t, State(q, v))
    return dUdt + jnp.sum(Qc * v)


@eqx.filter_jit
def _jit_drive_power(scene, x, t):
    return _over_rows(lambda t, q, v: _drive_power(scene, t, q, v), x, t, needs_t=True)


def drive_power(scene: Scene, x: State | Trajectory, t=None) -> Float[Array, "*T"]:
    """The power the drive puts into the scene, shape () or (T,):

        P = sum_f dU_f/dt (at fixed q) + Qc . v,

    the explicit time rate of the driven potentials plus the power of the
    constraint forces (zero, on the manifold, for constraints fixed in time; the
    work a moving pin or a spinning wire does). dE/dt = P + Q_nc . v, with Q_nc the
    forces without a potential (drag, damping, a tether's damper).
    t: the time of a single state (a trajectory brings its own).
    """
    if isinstance(x, (State, Trajectory)) and x.q.ndim == 2:
        scene.check_state(State(x.q, x.v), t)
    return _jit_drive_power(scene.resolved(x.q.shape[-1]), x, t)


@eqx.filter_jit
def _power_and_rate(scene: Scene, traj: Trajectory):
    """P and dP/dt along the motion (a jvp along (1, v, a)) at every row."""

    def one(t, q, v):
        a = _acceleration(scene, t, State(q, v))
        f = lambda t, q, v: _drive_power(scene, t, q, v)
        return jax.jvp(f, (t, q, v), (jnp.ones_like(t), v, a))

    return jax.vmap(one)(traj.t.astype(traj.q.dtype), traj.q, traj.v)


def drive_work(scene: Scene, traj: Trajectory) -> Float[Array, " T"]:
    """The work the drive has done since the first row, shape (T,), zero at the
    first: `drive_power` integrated over the saved rows by the corrected
    trapezoidal rule, h/2 (P0 + P1) + h^2/12 (P0' - P1'), with P' = dP/dt along
    the motion from autodiff (fourth order in the rows' spacing h; save every step
    for an accurate balance). In a driven scene without drag or damping,
    energy(traj) - energy(traj)[0] equals it to that accuracy.
    """
    if not isinstance(traj, Trajectory) or traj.q.ndim != 3:
        raise TypeError("traj: drive_work needs one pj.Trajectory (not a batch)")
    scene.check_state(traj.state(0), traj.t[0])
    P, dP = _power_and_rate(scene.resolved(traj.q.shape[-1]), traj)
    h = jnp.diff(traj.t.astype(P.dtype))
    steps = 0.5 * h * (P[1:] + P[:-1]) + h**2 / 12 * (dP[:-1] - dP[1:])
    return jnp.concatenate([jnp.zeros((1,), P.dtype), jnp.cumsum(steps)])


@eqx.filter_jit
def violation(scene: Scene, x: State | Trajectory, t=None) -> tuple[Array, Array]:
    """(max |C|, max |dC/dt|) over all constraint rows; each shape () or (T,).
    dC/dt = J v for constraints fixed in time, J v + dC/dt|_q for driven ones.

    t: the time of a single state, needed when a constraint depends on time (a
    trajectory brings its own). Zero for a scene without constraints.
    """

    def worst(t, q, v):
        if not scene.constraints:
            return jnp.zeros((), q.dtype), jnp.zeros((), q.dtype)
        jac = linearize(scene.constraints, q, v, t)
        if jac.m == 0:
            return jnp.zeros((), q.dtype), jnp.zeros((), q.dtype)
        return jnp.max(jnp.abs(jac.C)), jnp.max(jnp.abs(jac.Cdot))

    driven = any(c.depends_on_time for c in scene.constraints)
    return _over_rows(worst, x, t, needs_t=driven)


def project(scene: Scene, state: State, t=None, *, iterations: int = 20) -> State:
    """A nearby state on the constraint manifold, moved in the mass-weighted norm.

    Positions: Gauss-Newton steps q <- q - W J^T (J W J^T)^+ C, which move each
    particle in proportion to 1/m (immovable ones stay), `iterations` times
    (quadratic convergence: a handful reach working precision).
    Each step is the mass-weighted least change for the linearised constraints, so
    the result is close to, not exactly, the nearest point of C = 0.
    Velocities: v <- v - W J^T (J W J^T)^+ J v removes the part that breaks J v = 0,
    the mass-weighted nearest velocity with J v = 0. The solve is the scene's own,
    least-squares where constraints are redundant.
    t: the time, required when a constraint depends on time: then the manifold is
    C(t, q) = 0 and the velocities are corrected to dC/dt = J v + dC/dt|_q = 0
    (a bead on a spinning hoop moves with it).
    """
    if not scene.constraints:
        return state
    driven = any(c.depends_on_time for c in scene.constraints)
    if driven and t is None:
        raise ValueError(
            "t: the scene's constraints depend on time, so the manifold to project "
            "onto is that of a time: pass pj.project(scene, state, t)"
        )
    scene.check_state(state, t)
    t = jnp.asarray(0.0 if t is None else t, state.q.dtype)
    return _project(scene.resolved(state.d), state, t, iterations)


@eqx.filter_jit
def _project(scene: Scene, state: State, t, iterations: int) -> State:
    w = scene.inverse_mass
    solver = scene.multipliers  # resolved by project

    def correction(q, u, residual):
        jac = linearize(scene.constraints, q, u, t)
        if jac.m == 0:
            return jnp.zeros_like(q)
        r = residual(jac)
        lam, _ = solver.solve(jac, w, r)
        return w[:, None] * jac.rmv(lam)

    def newton(_, q):
        return q - correction(q, jnp.zeros_like(q), lambda jac: jac.C)

    q = jax.lax.fori_loop(0, iterations, newton, state.q)
    v = state.v - correction(q, state.v, lambda jac: jac.Cdot)
    return State(q, v)


# ---------------------------------------------------------------------------
# Which block went non-finite: a user's function (an Implicit residual, an
# OnSurface phi, a Potential U, a drive) named instead of "the integration blew up".


def user_functions(block) -> list[str]:
    """The user's functions a block evaluates, named as their arguments are
    (["Implicit.fn"], ["Pin.at"] for a moving pin); [] for a block of arrays."""
    name = type(block).__name__
    return [
        f"{name}.{field}"
        for field, value in vars(block).items()
        if callable(value) and not isinstance(value, jax.Array)
    ]


def block_values(scene: Scene, state: State, t):
    """Every block evaluated at (t, state): for each force its force, shape (n, d);
    for each constraint block its residuals C, shape (m,), and whether each row's
    C, dC/dt, second derivative and Jacobian entries are all finite, shape (m,).
    Traceable: the start-state check runs it in the same program as the manifold
    check."""
    q, v = state.q, state.v
    forces = tuple(f.force(t, q, v, scene.mass) for f in scene.forces)
    rows = block_rows(scene.constraints, q, v, t)
    finite = lambda x: jnp.isfinite(x).all(axis=tuple(range(1, x.ndim)))
    constraints = tuple(
        (r.C, finite(r.C) & finite(r.Cdot) & finite(r.jdotv) & finite(r.G))
        for r in rows
    )
    return forces, constraints


def _kind(x) -> str:
    x = np.asarray(x)
    return "NaN" if np.isnan(x).any() else "inf"


def describe_nonfinite(scene: Scene, values, t) -> str | None:
    """The first block whose values (from `block_values`) are not finite, in words
    (which block, which function of the user's, at which time, which particle or
    row); None when every block is finite."""
    forces, constraints = jax.tree.map(np.asarray, values)
    when = f"t = {float(t):.6g}"
    for k, (block, F) in enumerate(zip(scene.forces, forces, strict=True)):
        bad = ~np.isfinite(F).all(axis=-1)
        if bad.any():
            p = int(np.argmax(bad))
            fns = user_functions(block)
            what = f"{' / '.join(fns)} returned" if fns else "gave"
            return (
                f"forces[{k}] ({type(block).__name__}): {what} {_kind(F[p])} at "
                f"{when}: the force on particle {p} is {F[p]}"
            )
    for b, (block, (C, ok)) in enumerate(
        zip(scene.constraints, constraints, strict=True)
    ):
        if ok.all():
            continue
        r = int(np.argmin(ok))
        fns = user_functions(block)
        what = f"{' / '.join(fns)} returned" if fns else "gave"
        where = f"row {r}"
        if isinstance(block, LocalConstraint):
            e = r // (C.shape[0] // block.particles().shape[0])
            particles = np.asarray(block.particles())[e].tolist()
            where = f"element {e} (particle{'s' if len(particles) > 1 else ''} "
            where += f"{', '.join(map(str, particles))})"
        value = "" if np.isfinite(C[r]) else f"C = {C[r]}; "
        kind = _kind(C[r]) if value else "non-finite derivatives"
        return (
            f"constraints[{b}] ({type(block).__name__}): {what} {kind} at {when} "
            f"for {where} ({value}a constraint's residual and its first two "
            "derivatives must be finite along the motion)"
        )
    return None


@eqx.filter_jit
def _jit_block_values(scene, state, t):
    return block_values(scene, state, t)


def nonfinite_block(scene: Scene, state: State, t) -> str | None:
    """`describe_nonfinite` of the blocks at one concrete state and time."""
    t = jnp.asarray(t, state.q.dtype)
    return describe_nonfinite(scene, _jit_block_values(scene, state, t), t)


def blame_blowup(scene: Scene, traj: Trajectory, dt: float) -> str:
    """After a rollout turned non-finite, the block (a user's function) that is
    already non-finite at the last finite saved state, or a step of dt ahead of it
    along its velocity (where the next step's stages evaluate), as a sentence; ""
    when every block is finite there (then the step itself blew up)."""
    valid = np.asarray(traj.valid)
    if valid.ndim != 1 or valid.all():
        return ""
    k = int(np.argmin(valid)) - 1
    if k < 0:
        return ""
    state, t = traj.state(k), float(traj.t[k])
    for s in (0.0, 0.5, 1.0):
        probe = State(state.q + (s * dt) * state.v, state.v)
        said = nonfinite_block(scene, probe, t + s * dt)
        if said is not None:
            where = (
                "the last finite saved state"
                if s == 0
                else f"{s:g} dt along the velocity from the last finite saved state "
                f"(t = {t:.6g}), where the next step evaluates it"
            )
            return f"The blow-up starts in a block: {said}, at {where}. "
    return ""


# ---------------------------------------------------------------------------
# A loss through a rollout that may fail.


def trajectory_loss(traj: Trajectory, observed) -> Float[Array, ""]:
    """Mean squared position error over the rows a rollout computed before any
    failure: mean |q[r] - observed[r]|^2 over the rows r before the first that is
    not `valid` (and over observed entries that are not NaN, which mark missing
    data); shape ().

    traj: from `pj.simulate(..., throw=False)`, q of shape (T, n, d).
    observed: a `Trajectory` (its positions are used) or positions, shape (T, n, d).

    The pattern for fitting with throw=False: where the rollout blew up its later
    rows are inf, so a plain mean is inf and its gradient is zero (no row that
    still depends on the parameters is left finite); this loss keeps the rows
    before the failure, so its value is finite and its gradient is theirs. It is
    NaN only when not one row is usable. Whether the rollout completed is
    `traj.status.ok`: a fit should not take a failed rollout's loss as converged.
    """
    obs = observed.q if isinstance(observed, Trajectory) else jnp.asarray(observed)
    if obs.shape != traj.q.shape:
        raise ValueError(
            f"observed: positions of shape {tuple(obs.shape)} must match the "
            f"trajectory's {tuple(traj.q.shape)}"
        )
    # Rows up to the first bad one (a row after a failure is never kept).
    before = jnp.cumprod(traj.valid.astype(jnp.int32), axis=-1).astype(bool)
    mask = before[..., None, None] & jnp.isfinite(obs)
    # The double where: masked entries (inf rows, NaN observations) get a zero
    # cotangent, not a NaN one.
    diff = jnp.where(mask, traj.q - jnp.where(mask, obs, 0.0), 0.0)
    count = jnp.sum(mask).astype(diff.dtype)
    value = jnp.sum(diff * diff) / jnp.maximum(count, 1.0)
    return jnp.where(count > 0, value, jnp.nan)
