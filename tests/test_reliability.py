"""Issue 18, items 6-10: degenerate blocks, a user's function that returns NaN or
complex values, bounds on the work asked for, gradients through a failed rollout,
and what a long-lived process compiles and caches."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import particlejax as pj

G = 9.81


def _empty_blocks(d=2):
    return (
        pj.Rod([], [], 1.0),
        pj.Pin([], jnp.zeros((0, d))),
        pj.Implicit(lambda q: jnp.zeros((0,), q.dtype)),
    )


def _falling(constraints=(), forces=(), multipliers=None):
    """Two free particles under gravity, a spring between them."""
    kw = {} if multipliers is None else {"multipliers": multipliers}
    forces = (pj.Gravity([0.0, -G]), pj.Springs([0], [1], 1.0, 10.0), *forces)
    scene = pj.Scene(jnp.ones(2), forces, constraints, **kw)
    state = pj.State(
        jnp.array([[0.0, 0.0], [1.2, 0.0]]), jnp.array([[0.0, 1.0], [0, 0]])
    )
    return scene, state


# --- 6: empty blocks are a scene without them ------------------------------------


@pytest.mark.parametrize("name", sorted(pj.multipliers.solvers()))
def test_empty_constraint_blocks_are_no_constraint_with_every_solver(name):
    plain, state = _falling()
    scene, _ = _falling(_empty_blocks(), multipliers=pj.multipliers.solvers()[name]())
    np.testing.assert_array_equal(
        pj.acceleration(scene, 0.0, state), pj.acceleration(plain, 0.0, state)
    )
    lams = pj.constraint_multipliers(scene, 0.0, state)
    assert [x.shape for x in lams] == [(0,), (0, 2), (0,)]
    np.testing.assert_array_equal(pj.project(scene, state).q, state.q)
    assert float(pj.violation(scene, state)[0]) == 0.0


def test_empty_constraint_blocks_at_every_rollout_entry_point():
    plain, state = _falling()
    scene, _ = _falling(_empty_blocks())
    want = pj.simulate(plain, state, 0.02, 1e-2)
    np.testing.assert_array_equal(pj.simulate(scene, state, 0.02, 1e-2).q, want.q)
    batch = jax.tree.map(lambda x: jnp.stack([x, x]), state)
    np.testing.assert_array_equal(pj.ensemble(scene, batch, 0.02, 1e-2).q[1], want.q)
    # The position-level integrators: with nothing to project, a plain step (close
    # to RK4's over two short steps).
    for solver in (pj.RATTLE(), pj.FastProjection()):
        got = pj.simulate(scene, state, 0.02, 1e-2, solver=solver)
        assert bool(got.status.ok)
        np.testing.assert_allclose(got.q, want.q, atol=1e-3)


def test_empty_force_blocks_are_no_force():
    plain, state = _falling()
    scene, _ = _falling(forces=(pj.Springs([], [], 1.0, 5.0),))
    np.testing.assert_array_equal(
        pj.acceleration(scene, 0.0, state), pj.acceleration(plain, 0.0, state)
    )
    assert float(pj.energy(scene, state)) == float(pj.energy(plain, state))
