"""Force blocks against hand-derived formulas and their own potentials (float64)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import particlejax as pj

rng = np.random.default_rng(0)
Q = jnp.asarray(rng.normal(size=(4, 3)))
V = jnp.asarray(rng.normal(size=(4, 3)))
M = jnp.asarray(rng.uniform(0.5, 2.0, size=4))


def test_conservative_forces_are_minus_the_gradient_of_their_potential():
    forces = [
        pj.Gravity([0.0, 0.0, -9.81]),
        pj.Springs([0, 1, 2], [1, 2, 3], [0.5, 1.0, 1.5], [10.0, 20.0, 30.0]),
        pj.NBodyGravity(2.0, softening=0.1),
        pj.Potential(lambda q: jnp.sum(q**4)),
        pj.Floor(height=0.2, ks=50.0),  # Q has y above and below 0.2
    ]
    for force in forces:
        F = force.force(0.0, Q, jnp.zeros_like(Q), M)
        minus_grad = -jax.grad(force.potential)(Q, M)
        np.testing.assert_allclose(F, minus_grad, rtol=1e-10, atol=1e-12)


def test_spring_damping_acts_along_the_spring_only():
    s = pj.Springs([0], [1], 1.0, ks=0.0, kd=2.0)
    q = jnp.array([[0.0, 0.0], [2.0, 0.0]])
    v = jnp.array([[0.0, 0.0], [3.0, 5.0]])  # stretching at 3, sliding across at 5
    F = s.force(0.0, q, v, jnp.ones(2))
    np.testing.assert_allclose(F, [[6.0, 0.0], [-6.0, 0.0]], atol=1e-14)


def test_coincident_spring_ends_give_finite_force_and_gradient():
    s = pj.Springs([0], [1], 1.0, ks=10.0, kd=1.0)
    q = jnp.zeros((2, 2))
    F = s.force(0.0, q, jnp.ones((2, 2)), jnp.ones(2))
    assert np.all(np.isfinite(F))
    g = jax.grad(
        lambda q: jnp.sum(s.force(0.0, q, jnp.ones((2, 2)), jnp.ones(2)) ** 2)
    )(q)
    assert np.all(np.isfinite(g))


def test_gravity_and_nbody_ignore_immovable_particles():
    mass = jnp.array([jnp.inf, 1.0])
    q = jnp.array([[0.0, 0.0], [1.0, 0.0]])
    F = pj.Gravity([0.0, -1.0]).force(0.0, q, q, mass)
    np.testing.assert_allclose(F, [[0.0, 0.0], [0.0, -1.0]])
    F = pj.NBodyGravity().force(0.0, q, q, mass)
    np.testing.assert_allclose(F, 0.0)


def test_nbody_newton_third_law_and_inverse_square():
    F = pj.NBodyGravity(G=3.0).force(0.0, Q, V, M)
    np.testing.assert_allclose(F.sum(0), 0.0, atol=1e-12)
    q = jnp.array([[0.0, 0.0], [2.0, 0.0]])
    F = pj.NBodyGravity(G=3.0).force(0.0, q, q, jnp.array([1.0, 2.0]))
    np.testing.assert_allclose(F[0], [3.0 * 2.0 / 4.0, 0.0])


def test_drag_per_particle():
    F = pj.Drag(jnp.array([1.0, 2.0, 0.0, 4.0])).force(0.0, Q, V, M)
    np.testing.assert_allclose(F, -jnp.array([1.0, 2.0, 0.0, 4.0])[:, None] * V)


def test_floor_pushes_up_only_below_its_height():
    floor = pj.Floor(height=0.0, ks=100.0)
    q = jnp.array([[0.0, -0.01], [1.0, 0.3]])
    F = floor.force(0.0, q, jnp.zeros_like(q), jnp.ones(2))
    np.testing.assert_allclose(F, [[0.0, 1.0], [0.0, 0.0]], atol=1e-14)
    assert float(floor.potential(q, jnp.ones(2))) == pytest.approx(0.5 * 100 * 1e-4)
