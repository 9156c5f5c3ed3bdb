"""What a state or a trajectory says about itself: energy, constraint violation, and
the projection of a state onto the constraint manifold."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._util import finite_mass
from .multipliers import linearize
from .scene import Scene
from .state import State, Trajectory


def _over_rows(fn, x: State | Trajectory):
    """Apply fn(q, v) to one state, or to every row of a trajectory (or batch)."""
    if isinstance(x, (State, Trajectory)):
        q, v = x.q, x.v
    else:
        raise TypeError(f"expected a pj.State or pj.Trajectory, got {type(x).__name__}")
    for _ in range(q.ndim - 2):
        fn = jax.vmap(fn)
    return fn(q, v)


@eqx.filter_jit
def kinetic_energy(scene: Scene, x: State | Trajectory) -> Float[Array, "*T"]:
    """sum_i m_i |v_i|^2 / 2 over movable particles; shape () or (T,)."""
    m = finite_mass(scene.mass)
    return _over_rows(lambda q, v: 0.5 * jnp.sum(m[:, None] * v * v), x)


@eqx.filter_jit
def potential_energy(scene: Scene, x: State | Trajectory) -> Float[Array, "*T"]:
    """The sum of the conservative forces' potentials; shape () or (T,)."""

    def U(q, v):
        total = jnp.zeros((), q.dtype)
        for force in scene.forces:
            u = force.potential(q, scene.mass)
            if u is not None:
                total = total + u
        return total

    return _over_rows(U, x)


@eqx.filter_jit
def energy(scene: Scene, x: State | Trajectory) -> Float[Array, "*T"]:
    """Kinetic plus potential energy of the conservative forces; shape () or (T,).

    Drag and spring damping have no potential: with them energy only decreases.
    """
    return kinetic_energy(scene, x) + potential_energy(scene, x)


@eqx.filter_jit
def violation(scene: Scene, x: State | Trajectory) -> tuple[Array, Array]:
    """(max |C|, max |J v|) over all constraint rows; each shape () or (T,).

    Zero for a scene without constraints.
    """

    def worst(q, v):
        if not scene.constraints:
            return jnp.zeros((), q.dtype), jnp.zeros((), q.dtype)
        jac = linearize(scene.constraints, q, v)
        if jac.m == 0:
            return jnp.zeros((), q.dtype), jnp.zeros((), q.dtype)
        return jnp.max(jnp.abs(jac.C)), jnp.max(jnp.abs(jac.Cdot))

    return _over_rows(worst, x)


def project(scene: Scene, state: State, *, iterations: int = 20) -> State:
    """A nearby state on the constraint manifold, moved in the mass-weighted norm.

    Positions: Gauss-Newton steps q <- q - W J^T (J W J^T)^+ C, which move each
    particle in proportion to 1/m (immovable ones stay), `iterations` times
    (quadratic convergence: a handful reach working precision).
    Each step is the mass-weighted least change for the linearised constraints, so
    the result is close to, not exactly, the nearest point of C = 0.
    Velocities: v <- v - W J^T (J W J^T)^+ J v removes the part that breaks J v = 0,
    the mass-weighted nearest velocity with J v = 0. The solve is the scene's own,
    least-squares where constraints are redundant.
    """
    if not scene.constraints:
        return state
    scene.check_state(state)
    return _project(scene.resolved(state.d), state, iterations)


@eqx.filter_jit
def _project(scene: Scene, state: State, iterations: int) -> State:
    w = scene.inverse_mass
    solver = scene.multipliers  # resolved by project

    def correction(q, u, residual):
        jac = linearize(scene.constraints, q, u)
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
