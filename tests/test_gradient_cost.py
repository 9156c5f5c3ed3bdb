"""What the reverse pass of a fixed-step rollout stores and runs, by deterministic
proxies (the jaxpr of value-and-grad), not by timings (those are
particlejax.bench.gradients'): a small scene's reverse pass stacks one state per
step, not the step's intermediates, and runs each step as its own computation (a
cond), recomputed inside its transpose; a large one keeps the plain loop; the two
give the same gradient.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jaxpr_walk import eqns as _eqns
from jaxpr_walk import primitives

import particlejax as pj
from particlejax import integrate

STEPS, SAVE_EVERY, DT = 40, 20, 1e-3


def _loss(scene, state0):
    diff, static = eqx.partition((scene, state0), eqx.is_inexact_array)

    def loss(diff):
        sc, s0 = eqx.combine(diff, static)
        traj = pj.simulate(sc, s0, STEPS * DT, DT, save_every=SAVE_EVERY)
        return jnp.mean(traj.q[:, 1:] ** 2)

    return loss, diff


def _stacked_per_step(jaxpr) -> int:
    """The most arrays any scan over steps stacks (its ys: residuals of reverse
    mode, or the saved rows)."""
    most = 0
    for eqn in _eqns(jaxpr):
        if eqn.primitive.name == "scan":
            most = max(most, len(eqn.outvars) - eqn.params["num_carry"])
    return most


def _conds(jaxpr) -> int:
    """The conds inside loops over steps (scans)."""
    return sum(
        sub.primitive.name == "cond"
        for eqn in _eqns(jaxpr)
        if eqn.primitive.name == "scan"
        for sub in _eqns(eqn.params["jaxpr"].jaxpr)
    )


@pytest.fixture(scope="module")
def chain():
    """The value-and-grad jaxpr of a 2-link chain's rollout (a small state, as the
    8-link chain's, at a fraction of the compile time)."""
    loss, diff = _loss(*pj.scenes.chain(2))
    return loss, diff, jax.make_jaxpr(jax.value_and_grad(loss))(diff).jaxpr


def test_small_scene_reverse_pass_stacks_states_not_intermediates(chain):
    """An RK4 step of the chain has over a hundred intermediates that reverse mode
    would stack per step; isolated, it stacks the carry (state, solver state,
    flags): one array per leaf."""
    _, _, jaxpr = chain
    assert jax.default_backend() != "cpu" or _stacked_per_step(jaxpr) <= 8
    assert jax.default_backend() != "cpu" or _conds(jaxpr) >= 1


def test_a_step_is_recomputed_inside_its_transpose(chain):
    """The isolated step's branch is checkpointed too, so reverse mode runs one
    cond per step, the step's recomputation and its transpose together, and no
    cond hands the step's residuals to another (without it: a forward cond of
    319 outputs and a transposed one of 322 inputs for this chain)."""
    _, _, jaxpr = chain
    conds = [e for e in _eqns(jaxpr) if e.primitive.name == "cond"]
    assert jax.default_backend() != "cpu" or conds
    widest = max((max(len(e.invars), len(e.outvars)) for e in conds), default=0)
    assert widest <= 32, widest


def test_isolated_steps_give_the_plain_loops_gradient(chain, monkeypatch):
    loss, diff, _ = chain
    value, grad = jax.jit(jax.value_and_grad(loss))(diff)
    monkeypatch.setattr(integrate, "ISOLATED_MAX_SIZE", 0)
    jax.clear_caches()
    jaxpr = jax.make_jaxpr(jax.value_and_grad(loss))(diff).jaxpr
    assert _conds(jaxpr) == 0 and _stacked_per_step(jaxpr) > 50
    plain_value, plain_grad = jax.jit(jax.value_and_grad(loss))(diff)
    np.testing.assert_allclose(value, plain_value, rtol=1e-13)
    for a, b in zip(jax.tree.leaves(grad), jax.tree.leaves(plain_grad), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-13)


def _small_sums(jaxpr) -> int:
    """The reduce_sum equations over axes of at most 16 entries together."""
    return sum(
        e.primitive.name == "reduce_sum"
        and np.prod([e.invars[0].aval.shape[a] for a in e.params["axes"]]) <= 16
        for e in _eqns(jaxpr)
    )


def test_small_scene_sums_coordinates_by_reductions(chain, monkeypatch):
    """A small scene's steps sum a rod's few coordinates by one reduction each
    and couple the tridiagonal's rows without a dot_general (on a CPU each a
    kernel of its own; README, "Gradients through a rollout"); a larger state
    (here: past ISOLATED_MAX_SIZE) sums them entry by entry, as cloths do."""
    loss, diff, _ = chain
    jaxpr = jax.make_jaxpr(loss)(diff).jaxpr
    assert primitives(jaxpr)["dot_general"] == 0
    monkeypatch.setattr(integrate, "ISOLATED_MAX_SIZE", 0)
    jax.clear_caches()
    plain = _small_sums(jax.make_jaxpr(loss)(diff).jaxpr)  # the loss's, checks'
    assert jax.default_backend() != "cpu" or _small_sums(jaxpr) > plain + 4


def test_large_state_keeps_the_plain_loop():
    """A 10x10 cloth's state (600 numbers) is past ISOLATED_MAX_SIZE: no cond, and
    the forward rollout's jaxpr is the plain scan."""
    loss, diff = _loss(*pj.scenes.cloth(10, 10))
    assert _conds(jax.make_jaxpr(loss)(diff).jaxpr) == 0


def test_isolated_steps_stop_at_a_blow_up_as_the_plain_loop(monkeypatch):
    """The cond skips the steps after the first non-finite state; the rows, the
    time reached and the code are the plain loop's."""
    scene, state0 = pj.scenes.chain(2)
    scene = eqx.tree_at(lambda s: s.forces[0].g, scene, jnp.array([0.0, -1e305]))
    run = lambda: pj.simulate(scene, state0, 0.04, 1e-3, save_every=10, throw=False)
    isolated = run()
    monkeypatch.setattr(integrate, "ISOLATED_MAX_SIZE", 0)
    jax.clear_caches()
    plain = run()
    assert int(isolated.status.code) == int(plain.status.code) != 0
    assert float(isolated.status.t) == float(plain.status.t)
    np.testing.assert_array_equal(isolated.q, plain.q)
    assert not np.all(np.isfinite(isolated.q))
