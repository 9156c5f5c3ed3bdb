"""pj.fit against known true parameters: data are rollouts of the true scene (plus
noise where said), fits start from a wrong guess, and the answer is compared with
the truth. Small sizes; notebooks/fitting.ipynb runs the full ones."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import particlejax as pj
from particlejax.fit import fit


def positions_only(traj, every=1):
    """A tracked video: every k-th frame, positions only (velocities unknown)."""
    q = traj.q[::every]
    return pj.Trajectory(traj.t[::every], q, jnp.full_like(q, jnp.nan))


def test_recovers_one_spring_constant_noise_free():
    truth, state0 = pj.scenes.spring(ks=100.0, kd=0.0)
    observed = positions_only(pj.simulate(truth, state0, 1.0, 1e-3), every=20)
    guess, _ = pj.scenes.spring(ks=60.0, kd=0.0)
    fitted, history = fit(
        guess, observed, lambda s: s.forces[0].ks, state0=state0, steps=15
    )
    ks = float(fitted.forces[0].ks[0])
    assert abs(ks - 100.0) / 100.0 <= 1e-4, ks
    assert history.shape == (15,)
    assert history.min() < 1e-6 * history[0]
    # The rest of the scene is untouched.
    assert fitted.forces[0].rest == guess.forces[0].rest


def test_recovers_drag_and_gravity_from_a_projectile():
    g, kd = np.array([0.0, -9.81]), 0.3
    scene = lambda g, kd: pj.Scene(jnp.array([1.0]), [pj.Gravity(g), pj.Drag(kd)])
    state0 = pj.State(jnp.array([[0.0, 0.0]]), jnp.array([[6.0, 8.0]]))
    traj = pj.simulate(scene(g, kd), state0, 1.5, 1e-3, save_every=50)
    observed = positions_only(traj)
    # The tracker lost the projectile in two frames.
    observed = pj.Trajectory(
        observed.t, observed.q.at[5].set(jnp.nan).at[11].set(jnp.nan), observed.v
    )
    guess = scene([1.0, -5.0], 0.05)
    fitted, history = fit(
        guess,
        observed,
        lambda s: (s.forces[0].g, s.forces[1].kd),
        state0=state0,
        steps=60,
    )
    g_fit, kd_fit = np.asarray(fitted.forces[0].g), float(fitted.forces[1].kd)
    assert np.max(np.abs(g_fit - g)) / 9.81 <= 1e-3, g_fit
    assert abs(kd_fit - kd) / kd <= 1e-3, kd_fit
    assert np.all(np.isfinite(history))


def lattice(rows, cols, ks):
    """A rows x cols square lattice of unit spacing, springs between neighbours, each
    with its own ks; free (no gravity, nothing pinned)."""
    idx = np.arange(rows * cols).reshape(rows, cols)
    i = np.concatenate([idx[:, :-1].ravel(), idx[:-1, :].ravel()])
    j = np.concatenate([idx[:, 1:].ravel(), idx[1:, :].ravel()])
    q = np.stack(np.meshgrid(np.arange(cols), np.arange(rows)), -1).reshape(-1, 2)
    scene = pj.Scene(jnp.ones(rows * cols), [pj.Springs(i, j, 1.0, ks, 0.0)])
    return scene, jnp.asarray(q, float), i.size


def test_recovers_every_spring_of_a_noisy_lattice_batch():
    rows = cols = 3
    rng = np.random.default_rng(1)
    _, q0, s = lattice(rows, cols, 1.0)
    ks_true = rng.uniform(20.0, 60.0, s)
    truth, _, _ = lattice(rows, cols, ks_true)
    # Two experiments, each kicked differently, observed every 10th step.
    v0 = jnp.asarray(rng.normal(0.0, 0.5, (2, rows * cols, 2)))
    trajs = [pj.simulate(truth, pj.State(q0, v), 1.0, 2e-3, save_every=10) for v in v0]
    q = jnp.stack([t.q for t in trajs])
    size = float(cols - 1)
    noise = 1e-3 * size * jax.random.normal(jax.random.PRNGKey(0), q.shape)
    observed = pj.Trajectory(
        jnp.stack([t.t for t in trajs]), q + noise, jnp.full_like(q, jnp.nan)
    )
    guess, _, _ = lattice(rows, cols, 40.0)
    fitted, _ = fit(
        guess,
        observed,
        lambda s: s.forces[0].ks,
        state0=pj.State(jnp.stack([q0, q0]), v0),
        dt=2e-3,
        steps=40,
    )
    err = np.abs(np.asarray(fitted.forces[0].ks) - ks_true) / ks_true
    assert np.median(err) <= 0.02, err


def test_multiple_shooting_recovers_a_chaotic_double_pendulum():
    # Over 6 s the double pendulum's rollout depends chaotically on g and the rod
    # lengths: single shooting stalls far from the truth (about 14% off here),
    # 12 segments of 0.5 s recover them (about 0.3%).
    angles = (2.0, 2.5)
    truth, state0 = pj.scenes.double_pendulum(angles=angles)
    observed = positions_only(pj.simulate(truth, state0, 6.0, 0.02))
    guess, _ = pj.scenes.double_pendulum(lengths=(1.1, 0.9), g=8.0, angles=angles)
    select = lambda s: (s.forces[0].g, s.constraints[0].length)

    def error(shooting):
        fitted, _ = fit(guess, observed, select, dt=0.02, steps=40, shooting=shooting)
        g = np.asarray(fitted.forces[0].g)
        lengths = np.asarray(fitted.constraints[0].length)
        return max(np.max(np.abs(g - [0.0, -9.81])) / 9.81, np.max(np.abs(lengths - 1)))

    multiple = error(12)
    assert multiple <= 1e-2, multiple
    single = error(1)
    assert single >= max(5e-2, 5 * multiple), (single, multiple)


def test_bad_arguments_fail_early():
    scene, state0 = pj.scenes.spring()
    traj = pj.simulate(scene, state0, 0.1, 0.01)
    ks = lambda s: s.forces[0].ks
    with pytest.raises(TypeError, match="observed"):
        fit(scene, traj.q, ks)
    with pytest.raises(ValueError, match="steps"):
        fit(scene, traj, ks, steps=0)
    with pytest.raises(ValueError, match="shooting"):
        fit(scene, traj, ks, shooting=len(traj))
    with pytest.raises(ValueError, match="dt"):
        fit(scene, traj, ks, dt=0.003)
    with pytest.raises(ValueError, match="save_every"):
        fit(scene, traj, ks, save_every=2)
    with pytest.raises(ValueError, match="log_space"):
        fit(scene, traj, lambda s: s.forces[0].kd, log_space=True)
