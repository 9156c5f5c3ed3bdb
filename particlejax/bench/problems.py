"""Reference problems, each with a reference solution nobody here tuned.

    pendulum         90-degree pendulum over one exact period, 4 sqrt(L/g) K(1/2)
                     (scipy.special.ellipk); the trajectory from scipy DOP853 at
                     rtol 1e-13 in the angle coordinate
    double_pendulum  released horizontally, 2 s; DOP853 in angle coordinates
    kepler           two-body orbit, e = 0.5, one period; closed form (Kepler's
                     equation solved to round-off)
    damped_spring    w0 = 10, zeta = 0.05, 2 s; closed form
    chain8           8 rods released horizontally, 1 s; particlejax's own Dopri8 at
                     rtol = atol = 1e-12, validated against the angle-coordinate
                     DOP853 solve (2 links, and 8 links as well)

Every reference is a NumPy array of positions on a grid of `GRID` + 1 saved times,
shape (K, n, d), float64, and the exact energy there, shape (K,).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

import particlejax as pj

GRID = 64  # saved intervals per run; fixed-step sweeps use multiples of it


@dataclasses.dataclass(frozen=True)
class Problem:
    """A scene, its initial state and its reference.

    ts: saved times, shape (K,).  q_ref: reference positions, shape (K, n, d).
    q_final: the reference at t1, shape (n, d) (exact where a closed form exists).
    e_ref: the exact energy at ts, shape (K,).
    separable: SemiImplicitEuler applies (no constraints, no velocity forces).
    reference: where the reference comes from.  validation: how it was checked.
    checked_to: for a reference computed here, its largest gap to the independent
    one: errors below it are not resolved (None: closed form or scipy itself).
    """

    name: str
    scene: pj.Scene
    state0: pj.State
    t1: float
    ts: np.ndarray
    q_ref: np.ndarray
    q_final: np.ndarray
    e_ref: np.ndarray
    separable: bool
    reference: str
    validation: dict
    checked_to: float | None = None


# -- n-link pendulum in angle coordinates (the independent reference) ---------------


def _links_rhs(masses, lengths, g):
    """The Lagrange equations of a planar chain of point masses on rigid links,
    angles theta_j from the downward vertical:

        sum_k M_jk theta_k'' = -sum_k mu_jk L_j L_k sin(theta_j - theta_k) theta_k'^2
                               - g mu_j L_j sin(theta_j),
        M_jk = mu_jk L_j L_k cos(theta_j - theta_k),  mu_jk = sum_{i >= max(j,k)} m_i.
    """
    m = np.asarray(masses, float)
    L = np.asarray(lengths, float)
    mu = np.cumsum(m[::-1])[::-1]  # mu_j = sum_{i >= j} m_i
    idx = np.arange(m.size)
    mu_jk = mu[np.maximum(idx[:, None], idx[None, :])]
    LL = L[:, None] * L[None, :]

    def rhs(t, y):
        th, om = np.split(y, 2)
        diff = th[:, None] - th[None, :]
        M = mu_jk * LL * np.cos(diff)
        f = -(mu_jk * LL * np.sin(diff)) @ (om**2) - g * mu * L * np.sin(th)
        return np.concatenate([om, np.linalg.solve(M, f)])

    return rhs


def _links_positions(theta, lengths):
    """Particle positions (pivot first) from angles theta, shape (K, N) ->
    (K, N + 1, 2)."""
    L = np.asarray(lengths, float)
    x = np.cumsum(L * np.sin(theta), axis=-1)
    y = -np.cumsum(L * np.cos(theta), axis=-1)
    q = np.stack([x, y], axis=-1)
    zero = np.zeros(q.shape[:-2] + (1, 2))
    return np.concatenate([zero, q], axis=-2)


def links_reference(masses, lengths, angles, g, ts, rtol=1e-13):
    """Positions, shape (K, N + 1, 2), of a chain released at rest at `angles`,
    by scipy DOP853 in angle coordinates (atol = rtol)."""
    from scipy.integrate import solve_ivp

    y0 = np.concatenate([np.asarray(angles, float), np.zeros(len(angles))])
    sol = solve_ivp(
        _links_rhs(masses, lengths, g),
        (0.0, float(ts[-1])),
        y0,
        method="DOP853",
        rtol=rtol,
        atol=rtol,
        t_eval=ts,
    )
    if not sol.success:
        raise RuntimeError(f"reference solve failed: {sol.message}")
    return _links_positions(sol.y[: len(angles)].T, lengths)


def _energy(scene, q, v):
    return np.asarray(pj.energy(scene, pj.State(jnp.asarray(q), jnp.asarray(v))))


# -- the problems -------------------------------------------------------------------


def pendulum(length=1.0, g=9.81) -> Problem:
    from scipy.special import ellipk

    scene, s0 = pj.scenes.pendulum(length=length, angle=np.pi / 2, g=g)
    # T = 4 sqrt(L/g) K(m), m = sin^2(theta0 / 2) (scipy's parameter convention).
    period = 4 * np.sqrt(length / g) * ellipk(np.sin(np.pi / 4) ** 2)
    ts = np.linspace(0.0, period, GRID + 1)
    q_ref = links_reference([1.0], [length], [np.pi / 2], g, ts)
    q_final = np.asarray(s0.q)  # after one exact period the bob is back
    e0 = float(pj.energy(scene, s0))
    return Problem(
        "pendulum",
        scene,
        s0,
        float(period),
        ts,
        q_ref,
        q_final,
        np.full(ts.size, e0),
        False,
        "exact period 4 sqrt(L/g) K(1/2) (scipy.special.ellipk); trajectory by "
        "scipy DOP853 rtol 1e-13 in the angle coordinate",
        {
            "period": float(period),
            "dop853_vs_exact_at_period": _gap(q_ref[-1], q_final),
        },
    )


def double_pendulum(g=9.81, t1=2.0) -> Problem:
    scene, s0 = pj.scenes.double_pendulum(g=g)
    ts = np.linspace(0.0, t1, GRID + 1)
    q_ref = links_reference([1.0, 1.0], [1.0, 1.0], [np.pi / 2, np.pi / 2], g, ts)
    loose = links_reference([1.0, 1.0], [1.0, 1.0], [np.pi / 2] * 2, g, ts, 1e-11)
    e0 = float(pj.energy(scene, s0))
    return Problem(
        "double_pendulum",
        scene,
        s0,
        t1,
        ts,
        q_ref,
        q_ref[-1],
        np.full(ts.size, e0),
        False,
        "scipy DOP853 rtol 1e-13 in angle coordinates",
        {"dop853_rtol_1e-11_vs_1e-13": _gap(loose[-1], q_ref[-1])},
    )


def kepler_positions(ts, G, masses, a, e):
    """Closed-form positions, shape (K, 2, 2), of the two-body orbit of
    `pj.scenes.orbit` (periapsis at t = 0, centre of mass at rest at 0)."""
    m1, m2 = masses
    M = m1 + m2
    n = np.sqrt(G * M / a**3)  # mean motion
    mean = n * np.asarray(ts, float)
    E = mean.copy()
    for _ in range(50):  # Newton on Kepler's equation E - e sin E = M
        E = E - (E - e * np.sin(E) - mean) / (1 - e * np.cos(E))
    rel = np.stack(
        [a * (np.cos(E) - e), a * np.sqrt(1 - e**2) * np.sin(E)], axis=-1
    )  # q2 - q1
    return np.stack([-m2 / M * rel, m1 / M * rel], axis=-2)


def kepler(G=1.0, masses=(1.0, 1e-3), a=1.0, e=0.5) -> Problem:
    scene, s0 = pj.scenes.orbit(G=G, masses=masses, a=a, e=e)
    period = 2 * np.pi * np.sqrt(a**3 / (G * sum(masses)))
    ts = np.linspace(0.0, period, GRID + 1)
    q_ref = kepler_positions(ts, G, masses, a, e)
    e0 = float(pj.energy(scene, s0))
    return Problem(
        "kepler",
        scene,
        s0,
        float(period),
        ts,
        q_ref,
        q_ref[-1],
        np.full(ts.size, e0),
        True,
        "closed form (Kepler's equation by Newton to round-off), one period",
        {"closed_form_vs_initial_at_period": _gap(q_ref[-1], np.asarray(s0.q))},
    )


def damped_spring(ks=100.0, kd=1.0, stretch=0.1, t1=2.0) -> Problem:
    scene, s0 = pj.scenes.spring(ks=ks, kd=kd, stretch=stretch)
    w0 = np.sqrt(ks)  # mass 1
    zeta = kd / (2 * w0)
    wd = w0 * np.sqrt(1 - zeta**2)
    ts = np.linspace(0.0, t1, GRID + 1)
    decay = np.exp(-zeta * w0 * ts)
    x = stretch * decay * (np.cos(wd * ts) + zeta * w0 / wd * np.sin(wd * ts))
    xdot = -stretch * decay * (w0**2 / wd) * np.sin(wd * ts)
    q_ref = np.zeros((ts.size, 2, 2))
    q_ref[:, 1, 0] = 1.0 + x
    # energy of the closed-form state: ks x^2 / 2 + xdot^2 / 2 (it decays)
    e_ref = 0.5 * ks * x**2 + 0.5 * xdot**2
    return Problem(
        "damped_spring",
        scene,
        s0,
        t1,
        ts,
        q_ref,
        q_ref[-1],
        e_ref,
        False,
        "closed form of the underdamped oscillator, w0 = 10, zeta = 0.05",
        {"closed_form_energy_vs_pj_at_t0": abs(e_ref[0] - float(pj.energy(scene, s0)))},
    )


def tight_reference(scene, state0, t1, rtol=1e-12):
    """q on the grid, shape (GRID + 1, n, d): particlejax's own Dopri8 with a
    PIDController at rtol = atol = `rtol` (float64 assumed)."""
    import diffrax

    traj = pj.simulate(
        scene,
        state0,
        t1,
        t1 / GRID,
        solver=diffrax.Dopri8(),
        stepsize_controller=diffrax.PIDController(rtol=rtol, atol=rtol),
        max_steps=1_000_000,
    )
    return np.asarray(traj.q)


def chain8(t1=1.0, links=8, *, validate_long=True) -> Problem:
    """validate_long: also check the 8-link reference against DOP853 in angle
    coordinates (tens of seconds in scipy; --quick skips it)."""
    scene, s0 = pj.scenes.chain(links)
    ts = np.linspace(0.0, t1, GRID + 1)
    q_ref = tight_reference(scene, s0, t1)
    # Validation: the same procedure against the angle-coordinate DOP853 solve.
    scene2, s02 = pj.scenes.chain(2)
    two = tight_reference(scene2, s02, t1)
    two_ref = links_reference([1.0] * 2, [1.0] * 2, [np.pi / 2] * 2, 9.81, ts)
    validation = {"pj_dopri8_vs_angle_dop853_2_links_max_over_grid": _gap(two, two_ref)}
    if validate_long:
        many_ref = links_reference(
            [1.0] * links, [1.0] * links, [np.pi / 2] * links, 9.81, ts
        )
        validation[f"pj_dopri8_vs_angle_dop853_{links}_links_max_over_grid"] = _gap(
            q_ref, many_ref
        )
    e0 = float(pj.energy(scene, s0))
    return Problem(
        "chain8",
        scene,
        s0,
        t1,
        ts,
        q_ref,
        q_ref[-1],
        np.full(ts.size, e0),
        False,
        "particlejax diffrax.Dopri8 + PIDController rtol = atol = 1e-12",
        validation,
        max(v for k, v in validation.items() if k.startswith("pj_dopri8_vs_angle")),
    )


def _gap(a, b) -> float:
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b))))


PROBLEMS = {
    "pendulum": pendulum,
    "double_pendulum": double_pendulum,
    "kepler": kepler,
    "damped_spring": damped_spring,
    "chain8": chain8,
}


def build(name: str) -> Problem:
    """The named problem (float64 must be on: references are to round-off)."""
    if not jax.config.jax_enable_x64:
        raise RuntimeError("the benchmark needs float64: jax_enable_x64 is off")
    return PROBLEMS[name]()
