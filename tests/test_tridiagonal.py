"""The tridiagonal multiplier solve (`particlejax.multipliers.tridiagonal`): equal
to a dense solve (NumPy's LAPACK) and to lineax's tridiagonal solve, the path it
replaced, to round-off in float64 and float32, on both of its paths (the unrolled
factorisation of small systems and LAPACK's gtsv for large ones); derivatives in
both modes equal to those of a dense jnp solve; batched without a loop; and a
reverse pass with no error callbacks."""

import re

import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import pytest

import particlejax as pj
from particlejax.multipliers import tridiagonal
from particlejax.multipliers.dense import direct
from particlejax.multipliers.tridiagonal import symmetric_tridiagonal_solver

EPS = {jnp.float64: 2.2e-16, jnp.float32: 1.2e-7}


def system(m, dtype, seed=0):
    """A symmetric positive definite tridiagonal system of a chain's kind: unit
    diagonal after scaling, neighbours coupled by up to 0.49."""
    rng = np.random.default_rng(seed)
    diag = rng.uniform(1.0, 1.5, m)
    off = rng.uniform(-0.49, 0.49, m - 1)
    r = rng.normal(size=m)
    M = np.diag(diag) + np.diag(off, 1) + np.diag(off, -1)
    return [jnp.asarray(x, dtype) for x in (diag, off, r)], M, r


@jax.jit
def three_solves(diag, off, r):
    """(unrolled, LAPACK, lineax) solutions."""
    old = lx.linear_solve(
        lx.TridiagonalLinearOperator(diag, off, off), r, lx.Tridiagonal()
    ).value
    return tuple(
        symmetric_tridiagonal_solver(diag, off, unrolled)(r)
        for unrolled in (True, False)
    ) + (old,)


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
@pytest.mark.parametrize("m", [1, 8, 16, 17])
def test_solve_equals_dense_and_lineax(m, dtype):
    (diag, off, r), M, r64 = system(m, dtype)
    ref = np.linalg.solve(M, r64)
    scale = np.abs(ref).max()
    *ours, old = three_solves(diag, off, r)
    for x in ours:
        assert x.dtype == dtype and x.shape == (m,)
        assert np.abs(np.asarray(x, float) - ref).max() <= 50 * EPS[dtype] * scale
        assert np.abs(np.asarray(x - old, float)).max() <= 50 * EPS[dtype] * scale


def test_rescaled_continuants_give_the_same_factors_and_no_underflow(monkeypatch):
    """The unrolled factorisation's power-of-two rescaling is exact (the same
    factors bit for bit as without it, where nothing underflows), and in float32
    it keeps the pivots of eight 2x2 blocks of condition 2e6 (pivots 1 and 1e-6
    in turn: leading minors down to 1e-48, below float32's smallest number)
    finite and the solve as accurate as NumPy's float32 LAPACK; without it the
    last minors underflow and the factors are not finite."""

    def factor(diag, off, rows):
        monkeypatch.setattr(tridiagonal, "RESCALE_ROWS", rows)
        # A new function each time: jax.jit caches traces by the function.
        return jax.jit(lambda d, o: tridiagonal._ldl(d, o))(diag, off)

    (diag, off, _), _, _ = system(16, jnp.float64, seed=4)
    for a, b in zip(factor(diag, off, 8), factor(diag, off, 1000), strict=True):
        np.testing.assert_array_equal(a, b)

    t, m = 1e-6, 16
    blocks = np.zeros(m - 1)
    blocks[0::2] = np.sqrt(1 - t)
    M = np.eye(m) + np.diag(blocks, 1) + np.diag(blocks, -1)
    r = np.random.default_rng(5).normal(size=m)
    ref = np.linalg.solve(M, r)
    lapack = np.linalg.solve(M.astype(np.float32), r.astype(np.float32))
    diag32, off32 = jnp.ones(m, jnp.float32), jnp.asarray(blocks, jnp.float32)
    assert not np.isfinite(np.asarray(factor(diag32, off32, 1000)[0])).all()
    inv_d, ell = factor(diag32, off32, 8)
    assert np.isfinite(np.asarray(inv_d)).all() and np.isfinite(np.asarray(ell)).all()
    x = np.asarray(tridiagonal._ldl_solve(inv_d, ell, jnp.asarray(r, jnp.float32)))
    err = lambda x: np.linalg.norm(x - ref) / np.linalg.norm(ref)
    assert err(x) <= 2 * err(lapack) + 1e-6, (err(x), err(lapack))


def test_tridiagonal_solver_equals_the_lineax_path_on_a_chain():
    """Tridiagonal().solve (multipliers of a swinging 12-link chain) against
    `direct` with lineax's tridiagonal solve, which it replaced."""
    scene, state0 = pj.scenes.chain(12, angle=1.0)
    rng = np.random.default_rng(1)
    v = jnp.asarray(rng.normal(size=state0.q.shape))
    jac = pj.multipliers.linearize(scene.constraints, state0.q, v)
    w = scene.inverse_mass
    b = jnp.asarray(rng.normal(size=jac.m))

    def factorise(s, eps):
        diag = jac.diagonal(w) * s * s + eps
        off = jac.superdiagonal(w) * s[:-1] * s[1:]
        op = lx.TridiagonalLinearOperator(diag, off, off)
        return lambda r: lx.linear_solve(op, r, lx.Tridiagonal(), throw=False).value

    ref, _ = jax.jit(lambda: direct(jac, w, b, factorise))()
    lam, _ = jax.jit(pj.Tridiagonal().solve)(jac, w, b)
    np.testing.assert_allclose(lam, ref, rtol=1e-12, atol=1e-12 * float(abs(ref).max()))


@pytest.mark.parametrize("unrolled", [True, False], ids=["unrolled", "lapack"])
def test_derivatives_equal_the_dense_solves(unrolled):
    (diag, off, r), _, _ = system(6, jnp.float64, seed=2)

    def dense(diag, off, r):
        return jnp.linalg.solve(
            jnp.diag(diag) + jnp.diag(off, 1) + jnp.diag(off, -1), r
        )

    ours = lambda d, o, r: symmetric_tridiagonal_solver(d, o, unrolled)(r)
    loss = lambda f: lambda d, o, r: jnp.sum(jnp.sin(f(d, o, r)))
    args = (diag, off, r)
    grads = jax.jit(jax.grad(loss(ours), argnums=(0, 1, 2)))(*args)
    refs = jax.jit(jax.grad(loss(dense), argnums=(0, 1, 2)))(*args)
    for g, ref in zip(grads, refs, strict=True):
        np.testing.assert_allclose(g, ref, rtol=1e-12, atol=1e-13)
    tangents = tuple(jnp.cos(jnp.arange(x.shape[0], dtype=x.dtype)) for x in args)
    jvp = jax.jit(lambda *a: jax.jvp(ours, a, tangents)[1])(*args)
    ref = jax.jit(lambda *a: jax.jvp(dense, a, tangents)[1])(*args)
    np.testing.assert_allclose(jvp, ref, rtol=1e-12, atol=1e-13)


def test_batched_solve_has_no_loop_and_equals_each_solve():
    (diag, off, _), _, _ = system(8, jnp.float64, seed=3)
    rs = jnp.asarray(np.random.default_rng(3).normal(size=(5, 8)))
    diags = diag * jnp.linspace(1.0, 2.0, 5)[:, None]
    batched = lambda d, r: symmetric_tridiagonal_solver(d, off, True)(r)
    text = str(jax.make_jaxpr(jax.vmap(batched))(diags, rs))
    # The only loops are the eliminations along the 8 rows (unrolled when lowered),
    # none over the 5 members.
    lengths = set(re.findall(r"length=(\d+)", text))
    assert "while" not in text and lengths == {"7"}, lengths
    x = jax.jit(jax.vmap(batched))(diags, rs)
    one = jax.jit(batched)
    for k in range(5):
        # vmap turns the unrolled scalar recurrences into vector ones, which the
        # compiler may contract into fused multiply-adds differently.
        np.testing.assert_allclose(x[k], one(diags[k], rs[k]), rtol=1e-14, atol=0)


def test_reverse_pass_through_a_chain_has_no_error_callbacks():
    """lineax's transposed solve carried a throw=True error check (a Python
    callback per solve) into every reverse step."""
    scene, state0 = pj.scenes.chain(4, multipliers=pj.Tridiagonal())
    loss = lambda q: jnp.sum(
        pj.acceleration(scene, 0.0, pj.State(q, state0.v + 0.1)) ** 2
    )
    text = jax.jit(jax.grad(loss)).lower(state0.q).as_text()
    assert "callback" not in text
