"""pj.fit on many unknowns, against the known truth: every spring constant of a small
spring cloth (the full-size 32 x 32 fit is in notebooks/fitting.ipynb and
`python -m particlejax.bench.fitting`). The data are a rollout of the true scene
with Gaussian noise; the fit starts from a wrong guess; one compile for the file
(module-scoped fixture). The rod lengths of a chain (every length 40% off, noisy
motion) are test_fit.py's test_recovers_every_rod_length_of_a_chain_from_noisy_motion;
the 16-link one is in the notebook and the bench."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import particlejax as pj
from particlejax.bench.fitting import cloth_case
from particlejax.fit import _methods

# A 6 x 6 cloth: 60 structural springs, observed every 0.01 s for 0.6 s (120 steps of 5 ms).
CLOTH = dict(n=6, seconds=0.6, dt=5e-3, frame=1e-2)


def median_error(fitted, truth):
    fitted, truth = np.asarray(fitted, np.float64), np.asarray(truth, np.float64)
    return float(np.median(np.abs(fitted - truth) / truth))


def cloth_fit(steps, **options):
    guess, observed, start, ks_true, sim = cloth_case(**CLOTH)
    calls = []
    result = pj.fit(
        guess,
        observed,
        lambda s: s.forces[1].ks,
        state0=start,
        steps=steps,
        method="lbfgs",
        progress=False,
        callback=lambda k, scene, loss: calls.append(
            (k, np.asarray(scene.forces[1].ks), loss)
        ),
        **sim,
        **options,
    )
    return result, calls, guess, ks_true


@pytest.fixture(scope="module")
def cloth64():
    return cloth_fit(60, precondition=True)


def test_every_spring_constant_of_a_cloth_from_noisy_positions(cloth64):
    result, calls, guess, ks_true = cloth64
    assert result.method == "lbfgs" and result.jacobian == "reverse"
    assert result.preconditioned and result.unknowns == ks_true.size == 60
    start = median_error(guess.forces[1].ks, ks_true)
    assert start > 0.1  # the guess (every constant at the mean) is far off
    assert median_error(result.scene.forces[1].ks, ks_true) <= 0.01
    # The shear springs and the rest of the scene are untouched.
    assert np.array_equal(result.scene.forces[2].ks, guess.forces[2].ks)
    assert np.array_equal(result.scene.mass, guess.mass)


def test_callback_sees_every_iteration_in_order(cloth64):
    result, calls, guess, ks_true = cloth64
    assert [k for k, _, _ in calls] == list(range(result.steps))
    np.testing.assert_array_equal([loss for _, _, loss in calls], result.history)
    np.testing.assert_array_equal(calls[0][1], guess.forces[1].ks)
    # The fitted scene is the iterate of the lowest loss seen (one of the calls' or
    # the last update's, which L-BFGS's line search had already evaluated).
    errors = [median_error(ks, ks_true) for _, ks, _ in calls]
    assert errors[-1] < 0.25 * errors[0]


def test_the_plain_fit_reaches_the_same_answer(cloth64):
    # Units all one (precondition=False): the same compiled step (the units are
    # traced leaves), the same answer at this size, where every spring is seen
    # about equally; at 32 x 32 the preconditioned fit needs about half the
    # iterations (python -m particlejax.bench.fitting, README).
    result, _, _, ks_true = cloth64
    plain, _, _, _ = cloth_fit(60, precondition=False)
    assert not plain.preconditioned and plain.method == "lbfgs"
    fitted = np.asarray(result.scene.forces[1].ks)
    np.testing.assert_allclose(plain.scene.forces[1].ks, fitted, rtol=0.01)
    assert median_error(plain.scene.forces[1].ks, ks_true) <= 0.01


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_hutchinson_estimate_of_the_jacobian_column_norms(dtype):
    # r(y) = A tanh(y) at y = 0: J = A, whose column norms differ by 100x.
    rng = np.random.default_rng(0)
    A = rng.normal(size=(300, 6)) * np.logspace(0, 2, 6)
    exact = np.sum(A**2, axis=0)
    r = lambda y: jnp.asarray(A, dtype) @ jnp.tanh(y["a"])
    y = {"a": jnp.zeros(6, dtype)}
    estimate = _methods.column_norms(r, y, jax.random.PRNGKey(0), 200)["a"]
    assert estimate.dtype == dtype
    np.testing.assert_allclose(estimate, exact, rtol=0.15)


def test_precondition_and_callback_are_checked():
    truth, state0 = pj.scenes.spring()
    traj = pj.simulate(truth, state0, 0.1, 1e-2)
    observed = pj.Trajectory(traj.t, traj.q, jnp.full_like(traj.q, jnp.nan))
    select = lambda s: s.forces[0].ks
    check = lambda **options: pj.fit(truth, observed, select, state0=state0, **options)
    with pytest.raises(ValueError, match="precondition: Levenberg-Marquardt"):
        check(precondition=True)  # one unknown: Levenberg-Marquardt
    with pytest.raises(TypeError, match="precondition: expected"):
        check(precondition="yes")
    with pytest.raises(TypeError, match="callback: expected a function"):
        check(callback=3)
