"""Equations of motion: dq/dt = v, dv/dt = W (Q + Qc).

Q is the sum of the scene's forces; Qc = J^T lam the constraint force from the
multiplier system. A scene without constraints never builds or solves it.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .multipliers import Info, linearize, rhs
from .scene import Scene
from .state import State


def applied_force(scene: Scene, t, state: State) -> Float[Array, "n d"]:
    """Q = the sum of the scene's forces, shape (n, d)."""
    Q = jnp.zeros_like(state.q)
    for force in scene.forces:
        Q = Q + force.force(t, state.q, state.v, scene.mass)
    return Q


def _solve(scene: Scene, t, state: State):
    """(Q, Qc, Info): applied and constraint forces, shape (n, d) each."""
    Q = applied_force(scene, t, state)
    free = Q, jnp.zeros_like(Q), Info(jnp.array(0), jnp.array(True))
    if not scene.constraints:
        return free
    jac = linearize(scene.constraints, state.q, state.v)
    if jac.m == 0:  # blocks of no rows: nothing to solve
        return free
    w = scene.inverse_mass
    lam, info = scene.multipliers.solve(jac, w, rhs(jac, w, Q, scene.feedback))
    return Q, jac.rmv(lam), info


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
