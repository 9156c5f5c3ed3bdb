"""Batched rollouts, and the same batch sharded over four (forced host) devices
(float64)."""

import json
import os
import subprocess
import sys
import textwrap

import jax.numpy as jnp
import numpy as np
import pytest

import particlejax as pj


def chain_states(n_links, angles):
    return pj.State(
        jnp.stack([pj.scenes.chain(n_links, angle=float(a))[1].q for a in angles])
    )


def test_ensemble_equals_one_rollout_per_member():
    scene, _ = pj.scenes.chain(4)
    states = chain_states(4, np.linspace(0.3, 1.5, 5))
    batch = pj.ensemble(scene, states, 0.3, 1e-3, save_every=100)
    assert batch.q.shape == (5, 4, 5, 2) and batch.t.shape == (5, 4)
    for k in (0, 4):
        one = pj.simulate(scene, pj.State(states.q[k]), 0.3, 1e-3, save_every=100)
        np.testing.assert_allclose(batch.q[k], one.q, atol=1e-13)


def test_ensemble_sweeps_a_parameter_against_the_closed_form():
    scene, state0 = pj.scenes.spring(stretch=0.1)
    ks = jnp.array([10.0, 40.0, 90.0])
    batch = pj.ensemble(
        scene,
        state0,
        1.0,
        1e-3,
        vary=lambda s: s.forces[0].ks,
        values=ks,
        save_every=1000,
    )
    np.testing.assert_allclose(
        batch.q[:, -1, 1, 0], 1 + 0.1 * np.cos(np.sqrt(ks)), atol=1e-10
    )


def test_ensemble_names_the_member_that_blew_up():
    scene, state0 = pj.scenes.spring()
    ks = jnp.array([10.0, 1e7])
    with pytest.raises(pj.SimulationError, match="member 1"):
        pj.ensemble(scene, state0, 20.0, 1e-2, vary=lambda s: s.forces[0].ks, values=ks)


SHARDED = textwrap.dedent(
    """
    import importlib, json, sys
    import jax, jax.numpy as jnp, numpy as np
    jax.config.update("jax_enable_x64", True)
    import particlejax as pj
    scene, _ = pj.scenes.chain(3)
    angles = np.linspace(0.2, 1.4, 6)  # 6 members on 4 devices: padded to 8
    states = pj.State(jnp.stack([pj.scenes.chain(3, angle=float(a))[1].q for a in angles]))
    sharded = pj.ensemble(scene, states, 0.2, 1e-3, save_every=50)
    single = pj.ensemble(scene, states, 0.2, 1e-3, save_every=50, devices=jax.devices()[:1])
    full = pj.ensemble(scene, pj.State(jnp.concatenate([states.q, states.q[:2]])), 0.2, 1e-3, save_every=50)
    # Grouped (lax.map over groups of 4, one member of each group per device),
    # 10 members padded to 12, against one vmap of the whole batch on one device.
    ens = importlib.import_module("particlejax.ensemble")
    many = pj.State(jnp.concatenate([states.q, states.q[:4][::-1]]))
    ens.ENSEMBLE_GROUP = 4
    grouped = pj.ensemble(scene, many, 0.2, 1e-3, save_every=50)
    ens.ENSEMBLE_GROUP = None
    whole = pj.ensemble(scene, many, 0.2, 1e-3, save_every=50, devices=jax.devices()[:1])
    print(json.dumps({
        "devices": len(jax.devices()),
        "grouped_shape": list(grouped.q.shape),
        "grouped_diff": float(np.max(np.abs(np.asarray(grouped.q) - np.asarray(whole.q)))),
        "diff": float(np.max(np.abs(np.asarray(sharded.q) - np.asarray(single.q)))),
        "output_devices": len(full.q.sharding.device_set),
        "shape": list(sharded.q.shape),
    }))
    """
)


def test_sharded_ensemble_equals_single_device_and_lives_on_four_devices():
    env = dict(
        os.environ,
        XLA_FLAGS="--xla_force_host_platform_device_count=4",
        JAX_PLATFORMS="cpu",
    )
    out = subprocess.run(
        [sys.executable, "-c", SHARDED],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["devices"] == 4
    assert result["shape"] == [6, 5, 4, 2]
    assert result["diff"] <= 1e-13
    assert result["output_devices"] == 4
    assert result["grouped_shape"] == [10, 5, 4, 2]
    assert result["grouped_diff"] <= 1e-13


def test_repeated_calls_compile_once(monkeypatch):
    # A deterministic proxy for the per-call cost: the rollout is traced once for
    # two calls of one structure and shape (a closure per call traced every time:
    # 1 s per call for 1024 8-link chains).
    ens = sys.modules["particlejax.ensemble"]

    traces = []
    real = ens.simulate
    monkeypatch.setattr(
        ens, "simulate", lambda *a, **k: traces.append(1) or real(*a, **k)
    )
    scene, s0 = pj.scenes.chain(2)
    states = pj.State(jnp.stack([s0.q, s0.q]), jnp.stack([s0.v, s0.v + 0.0]))
    first = pj.ensemble(scene, states, 0.01, 1e-3)
    again = pj.ensemble(scene, pj.State(states.q, states.v), 0.01, 1e-3)
    assert len(traces) == 1
    np.testing.assert_array_equal(first.q, again.q)


def test_grouped_ensemble_keeps_every_member_in_its_place(monkeypatch):
    # On CPU a large batch runs as lax.map over groups vmapped within (ENSEMBLE_GROUP);
    # a group of 4 here, so 10 members are 3 groups, padded to 12.
    ens = sys.modules["particlejax.ensemble"]
    scene, _ = pj.scenes.chain(3)
    states = chain_states(3, np.linspace(0.2, 1.5, 10))
    monkeypatch.setattr(ens, "ENSEMBLE_GROUP", 4)
    assert ens.group_size(10, 1) == 4 and ens.group_size(4, 1) == 4
    grouped = pj.ensemble(scene, states, 0.2, 1e-3, save_every=50)
    monkeypatch.setattr(ens, "ENSEMBLE_GROUP", None)
    whole = pj.ensemble(scene, states, 0.2, 1e-3, save_every=50)
    assert grouped.q.shape == whole.q.shape == (10, 5, 4, 2)
    np.testing.assert_allclose(grouped.q, whole.q, rtol=0, atol=1e-13)
    np.testing.assert_array_equal(grouped.t, whole.t)
    for k in (0, 5, 9):
        one = pj.simulate(scene, pj.State(states.q[k]), 0.2, 1e-3, save_every=50)
        np.testing.assert_allclose(grouped.q[k], one.q, rtol=0, atol=1e-13)


def test_grouped_sweep_reports_each_members_status(monkeypatch):
    ens = sys.modules["particlejax.ensemble"]
    monkeypatch.setattr(ens, "ENSEMBLE_GROUP", 2)
    scene, state0 = pj.scenes.spring(stretch=0.1)
    ks = jnp.array([10.0, 40.0, 1e7, 90.0, 1e7])  # RK4 at dt 1e-2 blows the 1e7s up
    batch = pj.ensemble(
        scene, state0, 2.0, 1e-2, vary=lambda s: s.forces[0].ks, values=ks, throw=False
    )
    ok = np.asarray(batch.status.code) == 0
    np.testing.assert_array_equal(ok, [True, True, False, True, False])
    for k in np.flatnonzero(ok):  # x(t) = 1 + 0.1 cos(w t) for the stable ones
        w = np.sqrt(float(ks[k]))
        np.testing.assert_allclose(
            batch.q[k, :, 1, 0], 1 + 0.1 * np.cos(w * np.asarray(batch.t[k])), atol=2e-4
        )
    with pytest.raises(pj.SimulationError, match="member 2"):
        pj.ensemble(scene, state0, 2.0, 1e-2, vary=lambda s: s.forces[0].ks, values=ks)
