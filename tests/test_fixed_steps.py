"""The fixed-step loop (`particlejax.integrate._fixed_steps`): the same rows and
status as diffrax's general loop bit for bit (the reference: diffrax.diffeqsolve,
which an explicit adjoint= selects), gradients equal to central differences, and
reverse-mode memory that grows with sqrt(steps), not with steps."""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import particlejax as pj
from particlejax import integrate

DIFFRAX = diffrax.RecursiveCheckpointAdjoint()


def assert_same(a, b):
    for f in ("t", "q", "v"):
        x, y = np.asarray(getattr(a, f)), np.asarray(getattr(b, f))
        assert x.dtype == y.dtype and x.shape == y.shape, f
        np.testing.assert_array_equal(x, y, err_msg=f)
    for f in ("code", "t", "steps"):
        x, y = getattr(a.status, f), getattr(b.status, f)
        assert x.dtype == y.dtype, f
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=f)


def stiff_spring():
    """A spring that RK4 at dt = 1e-2 blows up within a few steps."""
    scene, state0 = pj.scenes.spring(stretch=0.1)
    return eqx.tree_at(
        lambda s: s.forces[0].ks, scene, scene.forces[0].ks * 1e6
    ), state0


CASES = {
    "rk4 rows that do not divide the steps": (
        lambda: pj.scenes.chain(4),
        0.05,
        1e-3,
        dict(save_every=7),
    ),
    "max_steps before t1": (
        lambda: pj.scenes.chain(4),
        0.05,
        1e-3,
        dict(save_every=4, max_steps=30),
    ),
    "midpoint in blocks (a segment longer than SEGMENT_STEPS)": (
        lambda: pj.scenes.chain(2),
        0.3,
        1e-3,
        dict(save_every=150, solver=diffrax.Midpoint()),
    ),
    "blow-up mid-segment": (stiff_spring, 2.0, 1e-2, dict(save_every=3)),
    "blow-up on a saved row": (stiff_spring, 2.0, 1e-2, dict(save_every=8)),
}


@pytest.mark.parametrize("case", CASES, ids=list(CASES))
def test_fixed_steps_equal_diffrax_bit_for_bit(case):
    make, t1, dt, options = CASES[case]
    scene, state0 = make()
    lean = pj.simulate(scene, state0, t1, dt, throw=False, **options)
    ref = pj.simulate(scene, state0, t1, dt, throw=False, adjoint=DIFFRAX, **options)
    assert_same(lean, ref)


def test_fixed_steps_run_without_diffrax_while_loop():
    """The default fixed-step rollout is scans, not diffrax's checkpointed while."""
    scene, state0 = pj.scenes.chain(2)
    run = lambda s: pj.simulate(scene, s, 0.01, 1e-3, save_every=5).q
    text = str(jax.make_jaxpr(run)(state0))
    assert "scan[" in text and "while[" not in text


def test_semi_implicit_euler_equals_diffrax():
    scene, state0 = pj.scenes.spring(stretch=0.1)
    scene = eqx.tree_at(
        lambda s: s.forces[0].kd, scene, jnp.zeros_like(scene.forces[0].kd)
    )
    solver = diffrax.SemiImplicitEuler()
    lean = pj.simulate(scene, state0, 0.1, 1e-3, save_every=9, solver=solver)
    ref = pj.simulate(
        scene, state0, 0.1, 1e-3, save_every=9, solver=solver, adjoint=DIFFRAX
    )
    assert_same(lean, ref)


@pytest.mark.parametrize(
    "solver", [pj.RK4(), diffrax.Midpoint()], ids=["RK4", "Midpoint"]
)
def test_gradient_through_blocks_matches_central_differences(solver):
    """Tridiagonal multipliers, 300 steps in two saved segments of 150 (each split
    into blocks): d loss / d (gravity, Baumgarte gain ks) against central
    differences, and d loss / d gravity against diffrax's own adjoint."""
    scene, state0 = pj.scenes.chain(3, angle=1.0, multipliers=pj.Tridiagonal())

    def loss(p, adjoint=None):
        g, ks = p
        sc = eqx.tree_at(lambda s: (s.forces[0].g, s.feedback.ks), scene, (g, ks))
        traj = pj.simulate(
            sc, state0, 0.3, 1e-3, save_every=150, solver=solver, adjoint=adjoint
        )
        return jnp.sum(traj.q[:, 1:] ** 2) + jnp.sum(traj.v[-1] * traj.q[-1])

    p0 = (scene.forces[0].g, jnp.asarray(scene.feedback.ks))
    grad = jax.jit(jax.grad(loss))(p0)
    f = jax.jit(loss)
    for k in range(2):
        h = 1e-6 * max(1.0, abs(float(p0[0][k])))
        e = jnp.zeros(2).at[k].set(h)
        fd = (f((p0[0] + e, p0[1])) - f((p0[0] - e, p0[1]))) / (2 * h)
        assert abs(float(grad[0][k] - fd)) <= 1e-6 * max(1.0, abs(float(fd)))
    h = 1e-6 * float(p0[1])
    fd = (f((p0[0], p0[1] + h)) - f((p0[0], p0[1] - h))) / (2 * h)
    assert abs(float(grad[1] - fd)) <= 1e-6 * max(1.0, abs(float(fd)))
    ref = jax.grad(lambda p: loss(p, DIFFRAX))(p0)
    np.testing.assert_allclose(grad[0], ref[0], rtol=1e-10, atol=1e-14)


def test_reverse_memory_grows_slower_than_the_steps(monkeypatch):
    """XLA's temporary buffers of value-and-grad: with segments in blocks, 16x the
    steps (same saved rows) cost less than 5x the memory (sqrt: 4x), where storing
    every step is 16x. A small scene's segment of up to ISOLATED_SEGMENT_NUMBERS
    numbers of states is not blocked: at most that many float64s more, at any
    number of steps."""
    scene, state0 = pj.scenes.chain(2)

    def temp(steps):
        loss = lambda v: jnp.sum(
            pj.simulate(
                scene, pj.State(state0.q, v), steps * 1e-3, 1e-3, save_every=steps // 4
            ).q
            ** 2
        )
        compiled = jax.jit(jax.value_and_grad(loss)).lower(state0.v).compile()
        return compiled.memory_analysis().temp_size_in_bytes

    steps = (400, 6400, 102400)
    stored = [temp(k) for k in steps]
    cap = 8 * integrate.ISOLATED_SEGMENT_NUMBERS  # bytes of float64
    monkeypatch.setattr(integrate, "ISOLATED_SEGMENT_NUMBERS", 0)
    jax.clear_caches()
    blocked = [temp(k) for k in steps]
    assert blocked[1] < 5 * blocked[0], blocked
    assert all(s <= b + cap for s, b in zip(stored, blocked, strict=True)), (
        stored,
        blocked,
    )
    assert stored[1] > 2 * blocked[1]  # 1,600-step segments stored, not blocked
