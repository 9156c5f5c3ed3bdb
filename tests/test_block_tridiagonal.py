"""pj.BlockTridiagonal: the block Cholesky solve of a cloth's J W J^T against
NumPy's dense solve of the same matrix, its level layout, float32, derivatives
against central differences, and the refusals. (The solver matrix of tests/test_multipliers.py
runs it on the singular systems too.)"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jaxpr_walk import primitives

import particlejax as pj
from particlejax.multipliers.blocks import _levels


def _solve(scene, q, b):
    """(J W J^T)^-1 b by the resolved scene's solver, J at q (jitted: one
    compile)."""
    scene = scene.resolved(q.shape[1])

    @jax.jit
    def solve(q, b):
        jac = pj.multipliers.linearize(scene.constraints, q, jnp.zeros_like(q))
        return scene.multipliers.solve(jac, scene.inverse_mass, b)

    return solve(q, b)


def _matrix(scene, q):
    """A = J W J^T at q assembled densely in NumPy (the reference), shape (m, m)."""
    dense = jax.jit(
        lambda q: pj.multipliers.linearize(scene.constraints, q, 0 * q).dense()
    )
    J = np.asarray(dense(q), np.float64).reshape(-1, q.size)
    w = np.asarray(scene.resolved(q.shape[1]).inverse_mass, np.float64)
    return (J * np.repeat(w, q.shape[1])) @ J.T


def _perturbed(state, scale=1e-2, seed=0):
    noise = np.random.default_rng(seed).normal(size=state.q.shape)
    return state.q + scale * jnp.asarray(noise)


@pytest.mark.parametrize("rows, cols", [(4, 7)])
def test_solves_a_cloth_like_numpy(rows, cols):
    scene, state0 = pj.scenes.cloth(rows, cols, multipliers=pj.BlockTridiagonal())
    assert isinstance(scene.resolved(3).multipliers, pj.BlockTridiagonal)
    q = _perturbed(state0)
    A = _matrix(scene, q)
    b = np.random.default_rng(1).normal(size=A.shape[0])
    x, info = _solve(scene, q, jnp.asarray(b))
    np.testing.assert_allclose(x, np.linalg.solve(A, b), rtol=1e-9, atol=0)
    assert bool(info.converged)


def test_layout_is_a_grid_row_per_block():
    # An n x n cloth's rows fall in blocks of at most 2n + 1 rows (about one
    # grid row of rods and the rods below it), fewer than 1.5 n blocks: the
    # factorisation's cost is O(n b^3), not O(m^3).
    n = 8
    scene, state0 = pj.scenes.cloth(n, n, multipliers=pj.BlockTridiagonal())
    layout = scene.resolved(3).multipliers.layout
    assert layout.size <= 2 * n + 1
    assert layout.blocks <= 1.5 * n
    assert int(jnp.sum(~layout.padded)) == 2 * n * (n - 1) + 6  # every row placed


def test_levels_join_only_neighbouring_levels_in_every_part():
    # Two separate chains of 5 and 3 rows, listed interleaved.
    rows = np.array([0, 2, 4, 6, 1, 3])
    cols = np.array([2, 4, 6, 7, 3, 5])
    edges = np.concatenate([rows, cols]), np.concatenate([cols, rows])
    level = _levels(8, *edges)
    assert np.all(np.abs(level[edges[0]] - level[edges[1]]) <= 1)
    assert len(np.unique(level)) == 8  # each chain is a line: one row a level


def test_float32_stays_float32():
    with jax.enable_x64(False):
        scene, state0 = pj.scenes.cloth(5, 5, multipliers=pj.BlockTridiagonal())
        q = _perturbed(state0)
        A = _matrix(scene, q)
        b = np.random.default_rng(2).normal(size=A.shape[0]).astype(np.float32)
        x, _ = _solve(scene, q, jnp.asarray(b))
        assert x.dtype == jnp.float32
    # To float32's regularisation (eps = 3.5e-4, refined once: Dense's too).
    ref = np.linalg.solve(A, b.astype(np.float64))
    np.testing.assert_allclose(x, ref, rtol=0, atol=5e-3 * np.max(np.abs(ref)))


def test_derivative_matches_central_differences():
    # The solve's derivative in J (as RATTLE's implicit derivative needs),
    # along one direction of q.
    scene, state0 = pj.scenes.cloth(4, 4, multipliers=pj.BlockTridiagonal())
    scene = scene.resolved(3)
    q = _perturbed(state0)
    u = jnp.asarray(np.random.default_rng(4).normal(size=q.shape))
    b = jnp.asarray(np.random.default_rng(3).normal(size=2 * 4 * 3 + 6))

    def lam(q):
        jac = pj.multipliers.linearize(scene.constraints, q, jnp.zeros_like(q))
        return scene.multipliers.solve(jac, scene.inverse_mass, b)[0]

    f = jax.jit(lam)
    h = 1e-6
    fd = (f(q + h * u) - f(q - h * u)) / (2 * h)
    _, tangent = jax.jit(lambda q, u: jax.jvp(lam, (q,), (u,)))(q, u)
    np.testing.assert_allclose(tangent, fd, rtol=0, atol=1e-6 * np.max(np.abs(fd)))


def test_gradient_reuses_the_factorisation():
    # The solve is differentiated implicitly (lax.custom_linear_solve: the
    # adjoint by the same block Cholesky, dA through the matrix-free J W J^T):
    # the gradient's program holds the factorisations of the forward pass and
    # its checkpointed recomputation, and none of the triangular solves that
    # differentiating the factorisation adds (48 against 24 before).
    import equinox as eqx

    scene, s0 = pj.scenes.cloth(4, 4, multipliers=pj.BlockTridiagonal())

    def loss(g):
        scene_g = eqx.tree_at(lambda s: s.forces[0].g, scene, g * scene.forces[0].g)
        return jnp.sum(pj.simulate(scene_g, s0, 0.02, 1e-3, save_every=10).q)

    forward = primitives(jax.make_jaxpr(loss)(1.0).jaxpr)
    reverse = primitives(jax.make_jaxpr(jax.grad(loss))(1.0).jaxpr)
    assert forward["triangular_solve"] == forward["cholesky"] > 0
    assert reverse["triangular_solve"] == reverse["cholesky"]
    # And the gradient itself against central differences in g.
    f = jax.jit(loss)
    fd = (float(f(1.0 + 1e-6)) - float(f(1.0 - 1e-6))) / 2e-6
    assert float(jax.jit(jax.grad(loss))(1.0)) == pytest.approx(fd, rel=1e-6)


def test_refuses_a_scene_without_a_pattern():
    circle = pj.Implicit(lambda q: jnp.sum(q**2, axis=1) - 1.0)
    scene = pj.Scene(jnp.ones(2), [], [circle], multipliers=pj.BlockTridiagonal())
    with pytest.raises(ValueError, match="BlockTridiagonal"):
        scene.resolved(2)
    assert "block-tridiagonal" in pj.multipliers.solvers()
