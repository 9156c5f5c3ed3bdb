"""pj.fit against known true parameters: data are rollouts of the true scene (plus
noise where said), fits start from a wrong guess, and the answer is compared with
the truth. Small sizes; notebooks/fitting.ipynb runs the full ones."""

import os

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import particlejax as pj
from particlejax.fit import _frames, fit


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
    assert history.ndim == 1 and 2 <= len(history) <= 15  # the steps it ran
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


class compiles:
    """The XLA compilations (by function name) that happen inside the block."""

    EVENT = "/jax/core/compile/backend_compile_duration"

    def __enter__(self):
        self.names = []
        jax.monitoring.register_event_duration_secs_listener(self._record)
        return self

    def _record(self, event, duration, **kwargs):
        if event == self.EVENT:
            self.names.append(kwargs.get("fun_name"))

    def __exit__(self, *exc):
        jax.monitoring.unregister_event_duration_listener(self._record)


def test_stops_on_convergence_and_compiles_once_per_structure():
    # The README's case: the defaults must stop it by convergence, long before
    # steps = 100, and say so.
    truth, state0 = pj.scenes.spring(ks=100.0)
    observed = positions_only(pj.simulate(truth, state0, 1.0, 1e-3), every=20)
    guess, _ = pj.scenes.spring(ks=60.0)
    result = fit(guess, observed, lambda s: s.forces[0].ks, state0=state0)
    fitted, history = result  # the documented return still unpacks
    assert result.reason in ("gtol", "rtol") and result.converged, result
    assert history.shape == (result.steps,) and result.steps < 20, result
    assert abs(float(fitted.forces[0].ks[0]) - 100.0) <= 1e-6 * 100.0
    assert result.scene is fitted and result.history is history
    # A second fit of the same structure: a new guess value and a new lambda (a
    # new object, as in any user's loop) compile nothing, the rollout, its
    # gradient and the line search included.
    other, _ = pj.scenes.spring(ks=75.0)
    with compiles() as seen:
        again = fit(other, observed, lambda s: s.forces[0].ks, state0=state0, steps=2)
    assert seen.names == [], seen.names
    # Out of steps before converging: the history has the steps run, and says so.
    assert again.reason == "steps" and not again.converged
    assert again.history.shape == (2,)
    assert float(again.scene.forces[0].ks[0]) != 75.0  # it did move


def test_auto_chooses_its_solver_before_the_trace(monkeypatch):
    # Inside the compiled step the scene's index arrays are traced, where Auto
    # cannot see a chain and falls back to its size rule (Dense). It must have
    # chosen from the concrete indices before: the tridiagonal solve of a chain.
    def not_chosen(self, jac, w, b):
        raise AssertionError(f"{type(self).__name__} solve: not Auto's choice")

    for solver in (pj.Auto, pj.Dense, pj.CG):
        monkeypatch.setattr(solver, "solve", not_chosen)
    truth, state0 = pj.scenes.pendulum()
    observed = positions_only(pj.simulate(truth, state0, 0.1, 1e-2))
    guess = eqx.tree_at(lambda s: s.forces[0].g, truth, jnp.array([0.0, -8.0]))
    fitted, history = fit(
        guess,
        observed,
        lambda s: s.forces[0].g,
        state0=state0,
        dt=1e-2,
        steps=2,
        project_states=False,  # g does not move the manifold
        optimizer=optax.sgd(1e-3),  # compiles one rollout, not L-BFGS's three
    )
    assert np.all(np.isfinite(history))
    # The user's scene comes back as given, fitted leaves aside: still Auto.
    assert isinstance(fitted.multipliers, pj.Auto)


def test_float32_frame_times_match_their_steps():
    # Float32 frame times are never exact multiples of dt: 0.02 k in float32 is
    # off by up to an ulp of the latest time, 3e-5 steps of 2e-3 at t = 1.
    t = (jnp.arange(51, dtype=jnp.float32) * jnp.float32(0.02)).astype(jnp.float32)
    eps = float(jnp.finfo(jnp.float32).eps)
    dt, k, every = _frames(np.asarray(t), None, 10, eps)
    assert abs(dt - 2e-3) <= 1e-9 and every == 10
    np.testing.assert_array_equal(k, 10 * np.arange(51))
    dt, k, every = _frames(np.asarray(t), 1e-3, 10, eps)
    assert every == 20
    # Frames really off the grid are still refused, with the step they miss by.
    with pytest.raises(ValueError, match="dt: .* steps off the grid"):
        _frames(np.asarray(t), 3e-3, 10, eps)
    bumped = np.asarray(t).copy()
    bumped[7] += 1e-4  # 0.05 of a step of 2e-3: not rounding
    with pytest.raises(ValueError, match="dt"):
        _frames(bumped, 2e-3, 10, eps)


def test_tolerances_are_checked():
    scene, state0 = pj.scenes.spring()
    traj = pj.simulate(scene, state0, 0.1, 0.01)
    ks = lambda s: s.forces[0].ks
    with pytest.raises(ValueError, match="rtol"):
        fit(scene, traj, ks, rtol=-1.0)
    with pytest.raises(ValueError, match="gtol"):
        fit(scene, traj, ks, gtol=2.0)
    with pytest.raises(ValueError, match="params"):
        fit(scene, traj, lambda s: s.forces[0].ks * 2)


# ---------------------------------------------------------------------------
# Methods: Levenberg-Marquardt, forward mode, and the choice between them.


def spring_case(ks=100.0, kd=0.5, guess=0.6):
    """A damped spring observed every 20th step for 1 s (positions only), and a
    guess `guess` times the truth."""
    truth, state0 = pj.scenes.spring(ks=ks, kd=kd)
    observed = positions_only(pj.simulate(truth, state0, 1.0, 1e-3), every=20)
    guess, _ = pj.scenes.spring(ks=ks * guess, kd=kd * guess)
    return guess, observed, state0


def test_forward_mode_equals_reverse_mode_and_finite_differences():
    from particlejax.fit._methods import residuals_and_jacobian, value_and_grad_forward

    truth, state0 = pj.scenes.chain(3)
    t1, dt = 0.3, 1e-2
    observed = pj.simulate(truth, state0, t1, dt, save_every=5).q

    def residuals(y, adjoint=None):
        # Rod lengths and g from log-space unknowns, as the fit sees them.
        scene = eqx.tree_at(lambda s: s.constraints[0].length, truth, jnp.exp(y[:3]))
        scene = eqx.tree_at(
            lambda s: s.forces[0].g, scene, jnp.array([0.0, -9.0]) * jnp.exp(y[3])
        )
        start = pj.project(scene, state0)
        q = pj.simulate(scene, start, t1, dt, save_every=5, adjoint=adjoint).q
        return (q - observed).reshape(-1)

    y = jnp.array([0.1, -0.05, 0.02, 0.03])
    fwd = lambda y: residuals(y, diffrax.ForwardMode())
    loss = lambda r: lambda y: jnp.sum(r(y) ** 2)
    value, g_fwd = value_and_grad_forward(loss(fwd), y)
    g_rev = jax.grad(loss(residuals))(y)
    h = 1e-6
    g_fd = np.array(
        [
            (loss(residuals)(y.at[k].add(h)) - loss(residuals)(y.at[k].add(-h)))
            / (2 * h)
            for k in range(4)
        ]
    )
    np.testing.assert_allclose(value, loss(residuals)(y), rtol=1e-12)
    np.testing.assert_allclose(g_fwd, g_rev, rtol=1e-9)
    np.testing.assert_allclose(g_fwd, g_fd, rtol=1e-6)
    assert np.min(np.abs(g_fd)) > 1e-3  # every entry is exercised
    # The residuals' Jacobian: p forward tangents == R reverse cotangents.
    r_f, J_f = residuals_and_jacobian(fwd, y, "forward")
    r_r, J_r = residuals_and_jacobian(residuals, y, "reverse")
    np.testing.assert_allclose(r_f, r_r, rtol=1e-12)
    np.testing.assert_allclose(J_f, J_r, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(2 * J_f.T @ r_f, g_fd, rtol=1e-6)


def test_the_fit_takes_the_same_steps_in_either_mode():
    # One compiled problem, differentiated both ways: the first gradient norm and
    # the Levenberg-Marquardt iterates agree.
    guess, observed, state0 = spring_case()
    select = lambda s: (s.forces[0].ks, s.forces[0].kd)
    runs = {
        mode: fit(guess, observed, select, state0=state0, steps=3, jacobian=mode)
        for mode in ("forward", "reverse")
    }
    assert {r.jacobian for r in runs.values()} == {"forward", "reverse"}
    assert all(r.method == "levenberg-marquardt" for r in runs.values())
    f, r = runs["forward"], runs["reverse"]
    np.testing.assert_allclose(f.history, r.history, rtol=1e-9)
    np.testing.assert_allclose(f.scene.forces[0].ks, r.scene.forces[0].ks, rtol=1e-9)
    lbfgs = {
        mode: fit(
            guess,
            observed,
            select,
            state0=state0,
            steps=1,
            method="lbfgs",
            jacobian=mode,
        )
        for mode in ("forward", "reverse")
    }
    np.testing.assert_allclose(
        lbfgs["forward"].grad_norm, lbfgs["reverse"].grad_norm, rtol=1e-9
    )


def test_levenberg_marquardt_needs_far_fewer_iterations_than_lbfgs():
    # The same least-squares fit (the rod lengths of a 4-link chain from noisy
    # motion, every length 40% off) to the same tolerances: Gauss-Newton curvature
    # against the curvature L-BFGS learns from gradients.
    from particlejax.bench.fitting import chain_case

    guess, observed, start, lengths = chain_case(4)
    runs = {
        m: fit(
            guess,
            observed,
            lambda s: s.constraints[0].length,
            state0=start,
            dt=1e-3,
            steps=100,
            method=m,
        )
        for m in ("levenberg-marquardt", "lbfgs")
    }
    lm, lbfgs = runs["levenberg-marquardt"], runs["lbfgs"]
    err = np.abs(np.asarray(lm.scene.constraints[0].length) - lengths) / lengths
    assert lm.converged and np.median(err) <= 1e-2, (lm, err)
    assert 3 * lm.steps <= lbfgs.steps, (lm, lbfgs)
    # L-BFGS, given its many more iterations, gets no lower.
    assert lbfgs.history.min() >= lm.history.min() * (1 - 1e-6), (lm, lbfgs)


def test_default_choice_by_unknowns_and_what_it_reports(monkeypatch):
    from particlejax.fit import _methods

    guess, observed, state0 = spring_case()
    ks = lambda s: s.forces[0].ks
    few = fit(guess, observed, ks, state0=state0, steps=2)
    assert (few.method, few.jacobian, few.unknowns) == (
        "levenberg-marquardt",
        "forward",
        1,
    )
    assert "levenberg-marquardt" in repr(few)
    # The start state fitted too: q and v of the anchor and the bob, in 2D.
    assert fit(guess, observed, ks, steps=1).unknowns == 1 + 2 * 2 * 2
    # Above the limits: L-BFGS, and the gradient in reverse mode.
    monkeypatch.setattr(_methods, "LM_MAX", 0)
    monkeypatch.setattr(_methods, "FORWARD_MAX", 0)
    many = fit(guess, observed, ks, state0=state0, steps=2)
    assert (many.method, many.jacobian) == ("lbfgs", "reverse")
    # An optax optimizer given is the optimizer used.
    sgd = fit(guess, observed, ks, state0=state0, steps=2, optimizer=optax.sgd(1e-3))
    assert sgd.method == "optax"
    with pytest.raises(ValueError, match="method"):
        fit(guess, observed, ks, method="newton")
    with pytest.raises(ValueError, match="method"):
        fit(guess, observed, ks, method="levenberg-marquardt", optimizer=optax.sgd(1.0))
    with pytest.raises(ValueError, match="jacobian"):
        fit(guess, observed, ks, jacobian="both")


FLOAT32_FIT = """
import jax, jax.numpy as jnp, particlejax as pj
truth, state0 = pj.scenes.spring(ks=100.0, kd=0.5)
traj = pj.simulate(truth, state0, 1.0, 1e-3)
q = traj.q[::20]
observed = pj.Trajectory(traj.t[::20], q, jnp.full_like(q, jnp.nan))
guess, _ = pj.scenes.spring(ks=70.0, kd=0.35)
for method in ("levenberg-marquardt", "lbfgs"):
    r = pj.fit(guess, observed, lambda s: (s.forces[0].ks, s.forces[0].kd),
               state0=state0, steps=40, method=method)
    ks, kd = r.scene.forces[0].ks, r.scene.forces[0].kd
    assert ks.dtype == kd.dtype == jnp.float32, (ks.dtype, kd.dtype)
    print(r.method, r.jacobian, r.steps, float(ks[0]), float(kd[0]))
"""


def test_float32_fit_in_a_fresh_process():
    # JAX's default dtype: x64 off from the start (it cannot be turned off for one
    # test once arrays exist), strict promotion as in the suite. Both methods keep
    # float32 and get as close as float32 allows.
    import subprocess
    import sys

    env = {**os.environ, "JAX_ENABLE_X64": "0", "JAX_NUMPY_DTYPE_PROMOTION": "strict"}
    run = subprocess.run(
        [sys.executable, "-c", FLOAT32_FIT],
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert run.returncode == 0, run.stderr[-3000:]
    lines = run.stdout.split("\n")[:2]
    assert [line.split()[0] for line in lines] == ["levenberg-marquardt", "lbfgs"]
    for line in lines:
        ks, kd = (float(x) for x in line.split()[3:])
        assert abs(ks - 100.0) / 100.0 <= 1e-3, line
        assert abs(kd - 0.5) / 0.5 <= 1e-2, line


# ---------------------------------------------------------------------------
# Fitting at scale, at CI size (notebooks/fitting.ipynb runs the 16-link chain).


def test_recovers_every_rod_length_of_a_chain_from_noisy_motion():
    # 4 links, each its own length, released straight out; positions with noise
    # 1e-3 of the chain's length every 0.02 s for 1 s; every length 40% off.
    links = 4
    rng = np.random.default_rng(0)
    lengths = rng.uniform(0.8, 1.2, links) / links
    chain, _ = pj.scenes.chain(links, length=1.0 / links)
    truth = eqx.tree_at(lambda s: s.constraints[0].length, chain, jnp.asarray(lengths))
    q0 = jnp.concatenate(
        [jnp.zeros((1, 2)), jnp.cumsum(jnp.stack([lengths, 0 * lengths], -1), 0)]
    )
    start = pj.State(q0, jnp.zeros_like(q0))
    clean = pj.simulate(truth, start, 1.0, 1e-3, save_every=20)
    noise = 1e-3 * jax.random.normal(jax.random.PRNGKey(1), clean.q.shape)
    observed = positions_only(pj.Trajectory(clean.t, clean.q + noise, clean.v))
    off = lengths * rng.choice([0.6, 1.4], links)
    guess = eqx.tree_at(lambda s: s.constraints[0].length, chain, jnp.asarray(off))
    result = fit(
        guess, observed, lambda s: s.constraints[0].length, state0=start, dt=1e-3
    )
    assert (result.method, result.jacobian) == ("levenberg-marquardt", "forward")
    assert result.converged and result.steps <= 12, result
    fitted = np.asarray(result.scene.constraints[0].length)
    err = np.abs(fitted - lengths) / lengths
    # The guess was 40% off: only a fit that found the truth is within 1%.
    assert np.median(err) <= 1e-2 and err.max() <= 3e-2, err


def test_independent_fits_at_once_recover_each_trajectorys_own_parameters():
    # Three springs of different stiffness, observed together: independent=True
    # fits each its own ks in one vmapped run; the shared fit (one ks for all)
    # cannot match any of them.
    ks_true = np.array([70.0, 100.0, 140.0])
    trajs = []
    for ks in ks_true:
        truth, state0 = pj.scenes.spring(ks=float(ks), kd=0.2)
        trajs.append(positions_only(pj.simulate(truth, state0, 0.6, 1e-3), every=20))
    observed = pj.Trajectory(
        jnp.stack([t.t for t in trajs]),
        jnp.stack([t.q for t in trajs]),
        jnp.stack([t.v for t in trajs]),
    )
    starts = pj.State(jnp.stack([state0.q] * 3), jnp.stack([state0.v] * 3))
    guess, _ = pj.scenes.spring(ks=100.0 * 0.6, kd=0.2)
    ks = lambda s: s.forces[0].ks
    results = fit(guess, observed, ks, state0=starts, independent=True)
    assert isinstance(results, list) and len(results) == 3
    fitted = np.array([float(r.scene.forces[0].ks[0]) for r in results])
    np.testing.assert_allclose(fitted, ks_true, rtol=1e-6)
    assert all(r.converged and r.method == "levenberg-marquardt" for r in results)
    assert all(r.history.shape == (r.steps,) for r in results)
    with pytest.raises(ValueError, match="independent"):
        fit(guess, trajs[0], ks, state0=state0, independent=True)


def test_multiple_shooting_refuses_a_driven_constraint():
    """Each segment restarts its clock at 0: a constraint that moves with t (the
    shaken pivot of Kapitza's pendulum) would be read at the wrong times."""
    scene, state0 = pj.scenes.kapitza(frequency=40.0)
    observed = positions_only(pj.simulate(scene, state0, 0.2, 1e-3), every=20)
    with pytest.raises(ValueError, match="shooting.*constraints"):
        fit(
            scene,
            observed,
            lambda s: s.forces[0].g,
            state0=state0,
            steps=2,
            shooting=2,
        )
