"""Equations of motion: dq/dt = v, dv/dt = W (Q + Qc).

Q is the sum of the scene's forces; Qc = J^T lam the constraint force from the
multiplier system. A scene without constraints never builds or solves it.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .multipliers import Info, Jacobian, rhs
from .multipliers.jacobian import block_rows
from .scene import Scene
from .state import State, Trajectory


def applied_force(scene: Scene, t, state: State) -> Float[Array, "n d"]:
    """Q = the sum of the scene's forces, shape (n, d)."""
    Q = jnp.zeros_like(state.q)
    for force in scene.forces:
        Q = Q + force.force(t, state.q, state.v, scene.mass)
    return Q


def _system(scene: Scene, t, state: State):
    """(Q, jac, lam, info, sizes): the applied force Q, shape (n, d), the
    multiplier system's Jacobian and solution (None when there is nothing to
    solve), and the rows of every block."""
    Q = applied_force(scene, t, state)
    none = Info(jnp.array(0), jnp.array(True))
    if not scene.constraints:
        return Q, None, None, none, []
    rows = block_rows(scene.constraints, state.q, state.v, t)
    sizes = [r.C.shape[0] for r in rows]
    if sum(sizes) == 0:  # blocks of no rows: nothing to solve
        return Q, None, None, none, sizes
    jac = Jacobian(tuple(r for r in rows if r.C.shape[0] > 0), state.q.shape[0])
    w = scene.inverse_mass
    lam, info = scene.multipliers.solve(jac, w, rhs(jac, w, Q, scene.feedback))
    return Q, jac, lam, info, sizes


def _solve(scene: Scene, t, state: State):
    """(Q, Qc, Info): applied and constraint forces, shape (n, d) each."""
    Q, jac, lam, info, _ = _system(scene, t, state)
    return Q, (jnp.zeros_like(Q) if jac is None else jac.rmv(lam)), info


def _reactions(scene: Scene, t, state: State) -> tuple:
    """Each block's reaction (`Constraint.reaction`) from its multipliers."""
    _, jac, lam, _, sizes = _system(scene, t, state)
    if jac is None:
        lams = [jnp.zeros((0,), state.q.dtype) for _ in sizes]
    else:
        lams = jnp.split(lam, np.cumsum(sizes)[:-1])
    return tuple(c.reaction(x) for c, x in zip(scene.constraints, lams, strict=True))


def _acceleration(scene: Scene, t, state: State):
    Q, Qc, _ = _solve(scene, t, state)
    return scene.inverse_mass[:, None] * (Q + Qc)


_jit_solve = eqx.filter_jit(_solve)
_jit_acceleration = eqx.filter_jit(_acceleration)


def constraint_force(scene: Scene, t, state: State) -> Float[Array, "n d"]:
    """Qc = J^T lam, shape (n, d): what the constraints add to the forces."""
    return _jit_solve(scene.resolved(state.d), t, state)[1]


def acceleration(scene: Scene, t, state: State) -> Float[Array, "n d"]:
    """dv/dt = W (Q + Qc), shape (n, d); zero for immovable particles."""
    return _jit_acceleration(scene.resolved(state.d), t, state)


_jit_reactions = eqx.filter_jit(_reactions)


def constraint_multipliers(scene: Scene, t, state: State) -> tuple:
    """The constraint forces as results: one array per block of
    `scene.constraints`, in the block's documented sign and scale (its
    `reaction`): a `Pin`'s force on each particle, shape (p, d), in newtons; a
    `Rod`'s tension, shape (r,), in newtons, positive when pulling; an
    `OnCircle`'s pull towards the centre, shape (b,); for `OnSurface` and
    `Implicit` the multipliers lam themselves, shape (m,), the force being
    J^T lam. The values the rollout itself uses (Baumgarte feedback included).

    t: time, shape (). state: q, v of shape (n, d). () for a scene without
    constraints.
    """
    scene.check_state(state, t)
    return _jit_reactions(scene.resolved(state.d), jnp.asarray(t, state.q.dtype), state)


@eqx.filter_jit
def trajectory_multipliers(scene: Scene, traj: Trajectory) -> tuple:
    """`constraint_multipliers` at every row of a trajectory (the scene resolved):
    a tuple per block, each with a leading axis of length T."""
    one = lambda t, q, v: _reactions(scene, t.astype(q.dtype), State(q, v))
    return jax.vmap(one)(traj.t, traj.q, traj.v)


def solve_info(scene: Scene, t, state: State) -> Info:
    """The multiplier solve's report (e.g. CG iterations) at one state."""
    return _jit_solve(scene.resolved(state.d), t, state)[2]


class VectorField(eqx.Module):
    """f(t, y, args) = State(v, a) for `diffrax.ODETerm`; y is a `pj.State`.

    A module, not a closure, so the scene's parameters are leaves of the term and
    every diffrax adjoint reaches them.
    """

    scene: Scene

    def __call__(self, t, y: State, args=None) -> State:
        return State(y.v, _acceleration(self.scene, t, y))


def vector_field(scene: Scene, d: int | None = None) -> VectorField:
    """The ODE of `scene` as a diffrax vector field over `pj.State`, with its
    multiplier solver resolved (`Scene.resolved`) as every rollout resolves it.

    d: the dimension; default the one the scene's blocks fix (a gravity vector,
    pin points). A scene whose blocks fix none and whose multiplier system would
    differ in 2 and 3 dimensions needs d (a ValueError says so).
    """
    if d is None:
        d = scene.dimension()
    if d is not None:
        return VectorField(scene.resolved(d))
    candidates = []
    for dim in (2, 3):
        try:
            candidates.append(scene.resolved(dim))
        except (ValueError, TypeError):
            continue
    if candidates and all(
        eqx.tree_equal(c.multipliers, candidates[0].multipliers) is True
        for c in candidates
    ):
        return VectorField(candidates[0])
    raise ValueError(
        "d: the scene's blocks do not fix its dimension, and its multiplier solve "
        "depends on it; pass pj.vector_field(scene, d=2) or d=3"
    )
