"""The checks of a rollout's arguments run once per scene and state object
(`particlejax.caches.once_per`), and never stand in for a check of another one."""

import gc

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import particlejax as pj
from particlejax import caches, integrate


def _counting(monkeypatch):
    """The number of start-state manifold checks and block checks that ran."""
    ran = {"manifold": 0, "rod": 0}
    manifold, rod_check = integrate._check_on_manifold, pj.Rod.check

    def count_manifold(*args):
        ran["manifold"] += 1
        return manifold(*args)

    def count_rod(self, n, d=None):
        ran["rod"] += 1
        return rod_check(self, n, d)

    monkeypatch.setattr(integrate, "_check_on_manifold", count_manifold)
    monkeypatch.setattr(pj.Rod, "check", count_rod)
    return ran


def test_a_repeated_call_checks_its_scene_and_state_once(monkeypatch):
    scene, state = pj.scenes.chain(3)
    ran = _counting(monkeypatch)
    first = pj.simulate(scene, state, 0.05, 1e-2)
    assert ran == {"manifold": 1, "rod": 1}
    for t1 in (0.05, 0.05, 0.03):  # a new t1: the same scene and state, not rechecked
        again = pj.simulate(scene, state, t1, 1e-2)
    assert ran == {"manifold": 1, "rod": 1}
    np.testing.assert_array_equal(again.q, first.q[:4])
    # Another state object with the same values is checked again: identity, not
    # values, is what is remembered.
    pj.simulate(scene, pj.State(state.q + 0.0, state.v + 0.0), 0.05, 1e-2)
    assert ran == {"manifold": 2, "rod": 1}


def test_a_state_off_the_manifold_is_refused_after_a_good_one():
    scene, state = pj.scenes.chain(3)
    pj.simulate(scene, state, 0.02, 1e-2)
    off = pj.State(state.q.at[1, 0].add(0.1), state.v)
    for _ in range(2):  # refused every time, not remembered as checked
        with pytest.raises(ValueError, match="off the constraint manifold"):
            pj.simulate(scene, off, 0.02, 1e-2)


def test_a_bad_scene_is_refused_at_every_call():
    # A 3-D pin in a 2-D state: the scene builds, its check for d = 2 fails.
    scene = pj.Scene(jnp.ones(2), [], [pj.Pin([0], [[0.0, 0.0, 0.0]])])
    for _ in range(2):
        with pytest.raises(ValueError, match="dimension 3 in a scene of dimension"):
            pj.simulate(scene, pj.State(jnp.zeros((2, 2))), 0.02, 1e-2)


def test_what_is_remembered_goes_with_its_objects():
    gc.collect()
    before = len(caches._seen)
    scene, state = pj.scenes.chain(2)
    pj.simulate(scene, state, 0.02, 1e-2)
    assert len(caches._seen) > before
    del scene, state
    gc.collect()
    assert len(caches._seen) == before
    scene, state = pj.scenes.chain(2)
    pj.simulate(scene, state, 0.02, 1e-2)
    pj.clear_caches()
    assert not caches._seen


def test_traced_scenes_and_states_are_not_remembered():
    scene, state = pj.scenes.chain(2)
    gc.collect()
    before = len(caches._seen)

    @jax.jit
    def final(g, q):
        traced = pj.Scene(
            scene.mass, [pj.Gravity(jnp.stack([0.0, -g]))], scene.constraints
        )
        return pj.simulate(traced, pj.State(q, state.v), 0.05, 1e-2).q[-1]

    a = final(9.81, state.q)
    assert len(caches._seen) == before  # nothing holding a tracer was kept
    b = pj.simulate(scene, state, 0.05, 1e-2).q[-1]
    np.testing.assert_allclose(a, b, rtol=1e-12)


def test_once_per_holds_a_value_that_is_one_of_its_objects_weakly():
    class Box:
        pass

    box = Box()
    assert caches.once_per((box,), "me", lambda b=box: b) is box
    assert caches.once_per((box,), "me", lambda: None) is box  # remembered
    key = next(k for k in caches._seen if k[1] == "me")
    del box
    gc.collect()
    assert key not in caches._seen
