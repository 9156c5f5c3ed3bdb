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


def _spring_forces_numpy(i, j, rest, ks, kd, q, v):
    """Witkin and Baraff's damped spring force, summed per particle with np.add.at."""
    l = q[i] - q[j]
    length = np.linalg.norm(l, axis=1)
    unit = l / length[:, None]
    rate = np.sum((v[i] - v[j]) * unit, axis=1)
    f = -(ks * (length - rest) + kd * rate)[:, None] * unit
    out = np.zeros_like(q)
    np.add.at(out, i, f)
    np.add.at(out, j, -f)
    return out


def _topology(r, n, s):
    i = r.integers(0, n, s)
    return i, (i + r.integers(1, n, s)) % n  # no spring joins a particle to itself


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_springs_sum_per_particle_matches_numpy_for_random_topologies(dtype):
    # Springs sums its forces per particle through an incidence table built at
    # construction; random graphs (repeated pairs, isolated particles, trailing
    # particles no spring touches) against np.add.at. One shape of scene (20
    # particles, 40 springs, the last one touching particle 19), so the jitted force
    # compiles once per largest degree.
    r = np.random.default_rng(3)
    rtol = 1e-12 if dtype == jnp.float64 else 2e-5
    force = jax.jit(lambda springs, q, v: springs.force(0.0, q, v, None))
    tables = 0
    for _ in range(16):
        i, j = _topology(r, 20, 40)
        i[-1], j[-1] = 19, int(r.integers(0, 19))
        rest, ks, kd = r.uniform(0.1, 1, 40), r.uniform(1, 10, 40), r.uniform(0, 1, 40)
        q, v = r.normal(size=(22, 3)), r.normal(size=(22, 3))
        springs = pj.Springs(
            i, j, rest.astype(dtype), ks.astype(dtype), kd.astype(dtype)
        )
        tables += springs.incidence is not None  # else a skewed degree: scatter
        springs.check(q.shape[0])
        F = force(springs, jnp.asarray(q, dtype), jnp.asarray(v, dtype))
        assert F.dtype == dtype and F.shape == q.shape
        ref = _spring_forces_numpy(i, j, rest, ks, kd, q, v)
        np.testing.assert_allclose(F, ref, rtol=rtol, atol=rtol * np.abs(ref).max())
    assert tables >= 12


def _scatters(fn, *args) -> int:
    return str(jax.make_jaxpr(fn)(*args)).count("scatter-add")


def test_springs_use_a_gather_table_and_fall_back_to_scatter_for_a_hub():
    q, v = jnp.asarray(rng.normal(size=(51, 3))), jnp.asarray(rng.normal(size=(51, 3)))
    scene, _ = pj.scenes.cloth(4, 4, links="springs")
    springs = next(f for f in scene.forces if isinstance(f, pj.Springs))
    n = springs.incidence.shape[1]
    force = lambda q, v: springs.force(0.0, q, v, None)
    assert _scatters(force, q[:n], v[:n]) == 0  # gathers only
    # One particle holding 50 springs would pad the table 25-fold: scatter-add.
    hub = pj.Springs(np.zeros(50, int), np.arange(1, 51), 0.5, 10.0, 0.1)
    assert hub.incidence is None
    assert _scatters(lambda q, v: hub.force(0.0, q, v, None), q, v) == 2
    ref = _spring_forces_numpy(
        np.zeros(50, int),
        np.arange(1, 51),
        0.5,
        10.0,
        0.1,
        np.asarray(q),
        np.asarray(v),
    )
    np.testing.assert_allclose(hub.force(0.0, q, v, None), ref, rtol=1e-12)


def test_springs_built_under_jit_and_their_derivatives_match_the_table():
    r = np.random.default_rng(5)
    i, j = _topology(r, 12, 30)
    q, v = jnp.asarray(r.normal(size=(12, 3))), jnp.asarray(r.normal(size=(12, 3)))
    table = pj.Springs(i, j, 0.5, 10.0, 0.3)

    @jax.jit
    def traced(i, j, q, v):  # indices traced: no table to build, scatter-add
        springs = pj.Springs(i, j, 0.5, 10.0, 0.3)
        assert springs.incidence is None
        return springs.force(0.0, q, v, None)

    np.testing.assert_allclose(
        traced(i, j, q, v), table.force(0.0, q, v, None), rtol=1e-12, atol=1e-12
    )
    # The table's sum transposes to the scatter's: the same Jacobians in q and v.
    for argnum in (0, 1):
        want = jax.jacfwd(lambda q, v: traced(i, j, q, v), argnum)(q, v)
        got = jax.jacrev(lambda q, v: table.force(0.0, q, v, None), argnum)(q, v)
        np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10)


def test_springs_refuse_a_table_that_no_longer_matches_their_ends():
    import equinox as eqx

    springs = pj.Springs([0, 1], [1, 2], 1.0, 1.0)
    moved = eqx.tree_at(lambda s: s.j, springs, jnp.array([2, 0], jnp.int32))
    with pytest.raises(ValueError, match="Springs.incidence: does not match"):
        moved.check(3)
    with pytest.raises(ValueError, match="Springs.incidence"):
        pj.Scene(jnp.ones(3), [moved]).check(2)
