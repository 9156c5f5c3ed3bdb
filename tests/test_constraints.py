"""Constraint blocks: residuals, and the derivatives autodiff derives from them,
checked against finite differences (float64)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jaxpr_walk import eqns

import particlejax as pj
from particlejax.multipliers import linearize

rng = np.random.default_rng(0)
Q = jnp.asarray(rng.normal(size=(5, 2)))
V = jnp.asarray(rng.normal(size=(5, 2)))
Q3 = jnp.asarray(rng.normal(size=(4, 3)))
V3 = jnp.asarray(rng.normal(size=(4, 3)))


def parabola(x):
    return x[1] - x[0] ** 2


BLOCKS_2D = {
    "pin": pj.Pin([0, 3], jnp.array([[0.5, 0.5], [1.0, -1.0]])),
    "rod": pj.Rod([0, 1, 2], [1, 2, 4], jnp.array([1.0, 0.5, 2.0])),
    "circle": pj.OnCircle([1, 4], jnp.array([0.0, 1.0]), jnp.array([1.0, 2.0])),
    "surface": pj.OnSurface([2, 3], parabola),
    "implicit": pj.Implicit(
        lambda q: jnp.array([q[0, 0] * q[1, 1] - 1.0, jnp.sum(q**2) - 4.0])
    ),
}


@pytest.mark.parametrize("name", BLOCKS_2D)
def test_rows_match_finite_differences(name):
    block = BLOCKS_2D[name]
    rows = block.linearize(Q, V)
    h = 1e-6
    C = lambda q: block.residual(q)
    Jv_fd = (C(Q + h * V) - C(Q - h * V)) / (2 * h)
    np.testing.assert_allclose(rows.C, C(Q), atol=1e-14)
    np.testing.assert_allclose(rows.Cdot, Jv_fd, rtol=1e-7, atol=1e-8)
    # Jdot v is the change of J(q) v along v: a finite difference of J v in q.
    jv = lambda q: jax.jvp(C, (q,), (V,))[1]
    jdotv_fd = (jv(Q + h * V) - jv(Q - h * V)) / (2 * h)
    np.testing.assert_allclose(rows.jdotv, jdotv_fd, rtol=1e-6, atol=1e-7)
    # The local entries G placed at their particles give the full Jacobian.
    jac = linearize([block], Q, V)
    full = jax.jacfwd(C)(Q)
    np.testing.assert_allclose(jac.dense(), full, atol=1e-12)
    lam = jnp.asarray(rng.normal(size=rows.C.shape))
    np.testing.assert_allclose(
        jac.rmv(lam), jnp.einsum("a,aid->id", lam, full), atol=1e-12
    )
    w = jnp.asarray(rng.uniform(0.5, 2.0, size=5))
    A = jnp.einsum("aid,i,bid->ab", full, w, full)
    np.testing.assert_allclose(jac.diagonal(w), jnp.diag(A), atol=1e-12)


def test_residuals_read_as_lengths():
    q = jnp.array([[0.0, 0.0], [1.001, 0.0]])
    rod = pj.Rod([0], [1], 1.0)
    assert abs(float(rod.residual(q)[0]) - 1e-3) < 1e-6
    circle = pj.OnCircle([1], [0.0, 0.0], 1.0)
    assert abs(float(circle.residual(q)[0]) - 1e-3) < 1e-6


def test_sphere_in_3d_and_pin_rows():
    sphere = pj.OnCircle([0], jnp.zeros(3), 2.0)
    q = jnp.array([[0.0, 0.0, 2.0], [1.0, 1.0, 1.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    assert float(sphere.residual(q)[0]) == 0.0
    pin = pj.Pin([1, 2], jnp.array([[1.0, 1.0, 1.0], [0.0, 0.0, 1.0]]))
    np.testing.assert_allclose(pin.residual(q), [0, 0, 0, 0, 0, -1])
    rows = pin.linearize(Q3, V3)
    assert rows.G.shape == (6, 1, 3)


def test_coincident_rod_ends_give_finite_rows():
    q = jnp.zeros((2, 2))
    rows = pj.Rod([0], [1], 1.0).linearize(q, jnp.ones((2, 2)))
    for x in (rows.C, rows.Cdot, rows.jdotv, rows.G):
        assert np.all(np.isfinite(x))


def test_size_counts_rows():
    assert BLOCKS_2D["pin"].size(5, 2) == 4
    assert BLOCKS_2D["rod"].size(5, 2) == 3
    assert BLOCKS_2D["implicit"].size(5, 2) == 2


def _small_reductions(fn, *args):
    """The reduce_sum equations of fn's jaxpr (sub-jaxprs included) that sum
    over axes of at most 16 entries together."""
    found = []
    for eqn in eqns(jax.make_jaxpr(fn)(*args).jaxpr):
        if eqn.primitive.name == "reduce_sum":
            shape = eqn.invars[0].aval.shape
            if int(np.prod([shape[a] for a in eqn.params["axes"]])) <= 16:
                found.append((shape, eqn.params["axes"]))
    return found


def test_cloth_rows_and_forces_sum_coordinates_without_reductions():
    """A cloth's rods and springs sum their few coordinates entry by entry: on a
    CPU a reduction over a size-3 axis, vmapped over thousands of rods, costs
    several times as much (README, "Large steps"). Fails on a jnp.sum over d."""
    jax.config.update("jax_enable_x64", True)
    scene, s0 = pj.scenes.cloth(4, 4)
    rows = lambda q, v: linearize(scene.constraints, q, v)
    assert _small_reductions(rows, s0.q, s0.v) == []
    residual = lambda q: jnp.concatenate([c.residual(q) for c in scene.constraints])
    assert _small_reductions(residual, s0.q) == []
    jac = linearize(scene.constraints, s0.q, s0.v)
    assert _small_reductions(jac.mv, s0.q) == []
    springs, s1 = pj.scenes.cloth(4, 4, links="springs")
    force = lambda q, v: springs.forces[1].force(0.0, q, v, springs.mass)
    assert _small_reductions(force, s1.q, s1.v + 0.1) == []


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
@pytest.mark.parametrize(
    "shape,axes",
    [((7, 3), (-1,)), ((5, 2, 3), (1, 2)), ((4, 20), (-1,)), ((3, 5, 4), (1, 2))],
)
def test_small_sum_equals_jnp_sum(dtype, shape, axes):
    from particlejax._util import small_sum

    jax.config.update("jax_enable_x64", True)
    x = jnp.asarray(rng.normal(size=shape), dtype)
    got = small_sum(x, axes)
    want = np.sum(np.asarray(x, np.float64), axis=axes)
    assert got.dtype == dtype and got.shape == want.shape
    tol = 1e-6 if dtype == jnp.float32 else 1e-14
    np.testing.assert_allclose(np.asarray(got), want, rtol=tol, atol=tol)
    cot = jnp.ones(want.shape, dtype)
    (grad,) = jax.vjp(lambda x: small_sum(x, axes), x)[1](cot)
    np.testing.assert_array_equal(np.asarray(grad), np.ones(shape))
