"""Against references nobody here wrote: closed forms and the elliptic integral.
float64 throughout (tests/conftest.py turns x64 on)."""

import diffrax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.special import ellipk

import particlejax as pj

G_EARTH = 9.81


def pendulum_period(length, g, theta0):
    """Exact period, 4 sqrt(L/g) K(sin^2(theta0/2)) (scipy's K takes m = k^2)."""
    return 4 * np.sqrt(length / g) * ellipk(np.sin(theta0 / 2) ** 2)


def measured_period(scene, state0, period, bob):
    """Integrate to the exact period, then move to the true turning point with one
    Newton step on the bob's velocity (v = 0 there): the period the simulation gives.
    """
    steps = round(period / 1e-3)
    traj = pj.simulate(scene, state0, period, period / steps, save_every=steps)
    end = traj.state(-1)
    v, a = end.v[bob], pj.acceleration(scene, period, end)[bob]
    return period - float(jnp.dot(v, a) / jnp.dot(a, a)), traj


@pytest.mark.parametrize("how", ["circle", "rod", "pin"])
def test_pendulum_period_90_degrees_matches_elliptic_integral(how):
    scene, state0 = pj.scenes.pendulum(length=1.0, angle=np.pi / 2, how=how)
    exact = pendulum_period(1.0, G_EARTH, np.pi / 2)
    bob = 0 if how == "circle" else 1
    period, _ = measured_period(scene, state0, exact, bob)
    assert abs(period - exact) / exact <= 1e-8


def test_projectile_with_linear_drag():
    m, k = 2.0, 0.7
    g = np.array([0.0, -G_EARTH])
    q0, v0 = np.array([0.0, 1.0]), np.array([3.0, 4.0])
    scene = pj.Scene(jnp.array([m]), [pj.Gravity(g), pj.Drag(k)])
    traj = pj.simulate(scene, pj.State(q0[None], v0[None]), 2.0, 1e-3, save_every=50)
    t = np.asarray(traj.t)[:, None]
    v_inf = m * g / k
    decay = np.exp(-k * t / m)
    v = v_inf + (v0 - v_inf) * decay
    q = q0 + v_inf * t + (v0 - v_inf) * (m / k) * (1 - decay)
    np.testing.assert_allclose(traj.q[:, 0], q, rtol=0, atol=1e-11)
    np.testing.assert_allclose(traj.v[:, 0], v, rtol=0, atol=1e-11)


def test_damped_harmonic_oscillator():
    m, ks, kd, x0 = 1.5, 40.0, 0.9, 0.2
    scene, state0 = pj.scenes.spring(ks=ks, kd=kd, mass=m, stretch=x0)
    traj = pj.simulate(scene, state0, 3.0, 1e-3, save_every=25)
    t = np.asarray(traj.t)
    w0, zeta = np.sqrt(ks / m), kd / (2 * np.sqrt(ks * m))
    wd = w0 * np.sqrt(1 - zeta**2)
    x = x0 * np.exp(-zeta * w0 * t) * (np.cos(wd * t) + zeta * w0 / wd * np.sin(wd * t))
    np.testing.assert_allclose(traj.q[:, 1, 0] - 1.0, x, atol=1e-10)
    np.testing.assert_allclose(traj.q[:, 1, 1], 0.0, atol=1e-14)


def kepler_separation(t, a, e, GM):
    """Relative position at time t after periapsis, by Kepler's equation."""
    n = np.sqrt(GM / a**3)
    M = n * t
    E = M.copy()
    for _ in range(50):
        E = E - (E - e * np.sin(E) - M) / (1 - e * np.cos(E))
    return np.stack([a * (np.cos(E) - e), a * np.sqrt(1 - e**2) * np.sin(E)], -1)


def test_kepler_orbit_period_and_positions():
    G, masses, a, e = 1.0, (1.0, 1e-3), 1.0, 0.5
    scene, state0 = pj.scenes.orbit(G=G, masses=masses, a=a, e=e)
    GM = G * sum(masses)
    period = 2 * np.pi * np.sqrt(a**3 / GM)
    steps = 8000
    traj = pj.simulate(scene, state0, period, period / steps, save_every=400)
    rel = np.asarray(traj.q[:, 1] - traj.q[:, 0])
    np.testing.assert_allclose(
        rel, kepler_separation(np.asarray(traj.t), a, e, GM), atol=1e-8
    )
    # After one period the orbit closes where it started.
    np.testing.assert_allclose(traj.q[-1], state0.q, atol=1e-8)
    np.testing.assert_allclose(traj.v[-1], state0.v, atol=1e-8)


def _error(solver, dt):
    scene, state0 = pj.scenes.spring(ks=4.0, kd=0.0, stretch=0.3)
    traj = pj.simulate(scene, state0, 1.0, dt, solver=solver, save_every=10**6)
    exact = 0.3 * np.cos(2.0 * 1.0)
    return abs(float(traj.q[-1, 1, 0]) - 1.0 - exact)


@pytest.mark.parametrize(
    "solver, order, dts",
    [
        (diffrax.Euler(), 1, [1e-3, 5e-4, 2.5e-4]),
        (diffrax.Midpoint(), 2, [1e-2, 5e-3, 2.5e-3]),
        (pj.RK4(), 4, [4e-2, 2e-2, 1e-2]),
    ],
    ids=["Euler", "Midpoint", "RK4"],
)
def test_convergence_order(solver, order, dts):
    errors = [_error(solver, dt) for dt in dts]
    slope = np.polyfit(np.log(dts), np.log(errors), 1)[0]
    assert abs(slope - order) <= 0.2, (slope, errors)


def test_rk4_convergence_order_on_the_constrained_pendulum():
    scene, state0 = pj.scenes.pendulum(angle=1.0)
    # The exact motion: theta'' = -g sin(theta) (length 1), by scipy at 1e-13.
    exact = solve_ivp(
        lambda t, y: [y[1], -9.81 * np.sin(y[0])],
        (0.0, 1.0),
        [1.0, 0.0],
        method="DOP853",
        rtol=1e-13,
        atol=1e-13,
    ).y[0, -1]
    ref = np.array([np.sin(exact), -np.cos(exact)])
    dts = [4e-3, 2e-3, 1e-3]  # asymptotic: the feedback's rate sqrt(ks) ~ 32 / s
    errors = [
        float(
            jnp.linalg.norm(
                pj.simulate(scene, state0, 1.0, dt, save_every=10**6).q[-1, 1] - ref
            )
        )
        for dt in dts
    ]
    slope = np.polyfit(np.log(dts), np.log(errors), 1)[0]
    assert abs(slope - 4) <= 0.2, (slope, errors)
