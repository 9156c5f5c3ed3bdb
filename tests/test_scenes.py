"""Every catalog scene: starts on the constraint manifold, runs a short rollout, and
keeps its invariants. Where a closed form or scipy gives an answer nobody here
wrote (pendulum and compound-pendulum periods, the double pendulum, Kepler, the
harmonic spring), the rollout is compared with it. float64 (conftest)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.special import ellipk

import particlejax as pj
from particlejax import scenes

G = 9.81


def run(scene, state0, t1, dt=1e-3, save_every=10, **kw):
    return pj.simulate(scene, state0, t1, dt, save_every=save_every, **kw)


def drift(scene, traj):
    e = np.asarray(pj.energy(scene, traj))
    return np.abs(e - e[0]).max() / max(1.0, np.abs(e).max())


def on_manifold(scene, state):
    c, cdot = pj.violation(scene, state)
    return float(c) < 1e-12 and float(cdot) < 1e-12


def half_period(t, x):
    """The first time after t[0] at which x turns back (its rate changes sign), by
    linear interpolation of the rate."""
    rate = np.gradient(x, t)
    k = np.nonzero(np.sign(rate[2:]) != np.sign(rate[1:-1]))[0][0] + 1
    return t[k] - rate[k] * (t[k + 1] - t[k]) / (rate[k + 1] - rate[k])


def test_pendulum_three_ways_agree_with_the_elliptic_period():
    angle = 2.0  # large: the small-angle formula would be 20% off
    bobs = []
    for how in ("rod", "circle", "pin"):
        scene, s0 = scenes.pendulum(angle=angle, how=how)
        assert on_manifold(scene, s0)
        traj = run(scene, s0, 1.4, dt=2e-3, save_every=1)
        assert drift(scene, traj) < 1e-7
        bobs.append(np.asarray(traj.q[:, -1]))
    np.testing.assert_allclose(bobs[1], bobs[0], atol=1e-7)
    np.testing.assert_allclose(bobs[2], bobs[0], atol=1e-7)
    # Released at rest, the bob first turns back at the far side: T / 2.
    exact = 4 * np.sqrt(1.0 / G) * ellipk(np.sin(angle / 2) ** 2)
    theta = np.arctan2(bobs[0][:, 0], -bobs[0][:, 1])
    assert half_period(np.asarray(traj.t), theta) == pytest.approx(exact / 2, rel=1e-5)


def test_pendulum_rejects_an_unknown_way():
    with pytest.raises(ValueError, match="how"):
        scenes.pendulum(how="string")


def test_double_pendulum_matches_scipy():
    l1, l2, m1, m2 = 1.0, 0.7, 1.0, 0.5
    a1, a2 = 1.2, -0.4
    scene, s0 = scenes.double_pendulum((l1, l2), (m1, m2), (a1, a2))
    assert on_manifold(scene, s0)
    traj = run(scene, s0, 1.0, save_every=100)

    def rhs(t, y):
        # The textbook equations of motion in the angles from the vertical.
        t1, t2, w1, w2 = y
        dl = t1 - t2
        den = 2 * m1 + m2 - m2 * np.cos(2 * dl)
        d1 = (
            -G * (2 * m1 + m2) * np.sin(t1)
            - m2 * G * np.sin(t1 - 2 * t2)
            - 2 * np.sin(dl) * m2 * (w2**2 * l2 + w1**2 * l1 * np.cos(dl))
        ) / (l1 * den)
        d2 = (
            2
            * np.sin(dl)
            * (
                w1**2 * l1 * (m1 + m2)
                + G * (m1 + m2) * np.cos(t1)
                + w2**2 * l2 * m2 * np.cos(dl)
            )
        ) / (l2 * den)
        return [w1, w2, d1, d2]

    ref = solve_ivp(
        rhs, (0, 1), [a1, a2, 0, 0], "DOP853", t_eval=traj.t, rtol=1e-12, atol=1e-12
    )
    th1, th2 = ref.y[0], ref.y[1]
    p1 = np.stack([l1 * np.sin(th1), -l1 * np.cos(th1)], -1)
    p2 = p1 + np.stack([l2 * np.sin(th2), -l2 * np.cos(th2)], -1)
    np.testing.assert_allclose(traj.q[:, 1], p1, atol=1e-6)
    np.testing.assert_allclose(traj.q[:, 2], p2, atol=1e-6)


def test_chain_keeps_its_rods_and_energy():
    scene, s0 = scenes.chain(5)
    assert on_manifold(scene, s0)
    traj = run(scene, s0, 1.0)
    q = np.asarray(traj.q)
    np.testing.assert_allclose(
        np.linalg.norm(np.diff(q, axis=1), axis=-1), 1, atol=1e-6
    )
    assert drift(scene, traj) < 1e-6
    assert np.ptp(q[:, -1, 1]) > 2  # it fell


def test_spring_is_a_harmonic_oscillator():
    scene, s0 = scenes.spring(ks=50.0, mass=2.0, stretch=0.2)
    traj = run(scene, s0, 2.0)
    w = np.sqrt(50.0 / 2.0)
    exact = 1.0 + 0.2 * np.cos(w * np.asarray(traj.t))
    np.testing.assert_allclose(traj.q[:, 1, 0], exact, atol=1e-9)


def test_orbit_returns_to_periapsis_after_one_kepler_period():
    scene, s0 = scenes.orbit(e=0.3)
    period = 2 * np.pi * np.sqrt(1.0 / (1.0 + 1e-3))
    traj = pj.simulate(scene, s0, period, period / 4000)
    np.testing.assert_allclose(traj.q[-1], s0.q, atol=1e-8)
    assert drift(scene, traj) < 1e-9


@pytest.mark.parametrize("links", ["rods", "springs"])
def test_cloth_hangs_from_its_pins(links):
    rows, cols = 4, 5
    scene, s0 = scenes.cloth(rows, cols, links=links, kd=0.0)
    assert s0.q.shape == (rows * cols, 3)
    assert on_manifold(scene, s0)
    traj = run(scene, s0, 0.6)
    q = np.asarray(traj.q)
    # The pins stay put while the free corner falls.
    pinned = q[:, [0, cols - 1]]
    np.testing.assert_allclose(
        pinned, np.broadcast_to(pinned[0], pinned.shape), atol=1e-8
    )
    assert q[-1, -1, 1] < q[0, -1, 1] - 0.3
    assert float(pj.violation(scene, traj)[0].max()) < 1e-5
    assert drift(scene, traj) < 1e-4  # undamped: energy is conserved
    if links == "rods":
        spacing = 1.0 / (cols - 1)
        i, j = scenes.grid_edges(rows, cols)
        lengths = np.linalg.norm(q[:, i] - q[:, j], axis=-1)
        np.testing.assert_allclose(lengths, spacing, atol=1e-5)


def test_cloth_dense_and_cg_agree():
    trajs = [
        run(*scenes.cloth(3, 4, solver=solver), 0.3) for solver in (pj.Dense(), pj.CG())
    ]
    np.testing.assert_allclose(trajs[1].q, trajs[0].q, atol=1e-8)


def test_cloth_grid_edges_are_neighbours():
    i, j = scenes.grid_edges(3, 4, diagonals=True)
    r, c = np.divmod(i, 4), np.divmod(j, 4)
    steps = {(int(a), int(b)) for a, b in zip(r[0] - c[0], r[1] - c[1], strict=True)}
    assert steps == {(0, -1), (-1, 0), (-1, -1), (-1, 1)}
    # 3 x 3 along rows, 2 x 4 down columns, 2 x 3 cells with two diagonals each.
    assert i.size == 9 + 8 + 12


def test_cloth_rejects_bad_arguments():
    with pytest.raises(ValueError, match="links"):
        scenes.cloth(links="ropes")
    with pytest.raises(ValueError, match="bend"):
        scenes.cloth(bend=0.0)  # a taut row of rods between pins cannot sag
    with pytest.raises(ValueError, match="rows"):
        scenes.cloth(1, 4)


def test_beads_stay_on_their_wires():
    # One bead per catalog wire, side by side in one scene: one compilation.
    beads = [
        scenes.bead_on_wire(s, 0.3 if s == "figure8" else 0.6) for s in scenes.WIRES
    ]
    for scene, s0 in beads:
        assert on_manifold(scene, s0)
    together = pj.Scene(
        jnp.concatenate([sc.mass for sc, _ in beads]),
        beads[0][0].forces,
        [pj.OnSurface([k], sc.constraints[0].phi) for k, (sc, _) in enumerate(beads)],
    )
    s0 = pj.State(jnp.concatenate([s.q for _, s in beads]))
    traj = run(together, s0, 1.0)
    for k, (scene, _) in enumerate(beads):
        shape = scenes.WIRES[k]
        alone = pj.Trajectory(traj.t, traj.q[:, k : k + 1], traj.v[:, k : k + 1])
        phi = scene.constraints[0].phi
        assert np.abs(jax.vmap(phi)(alone.q[:, 0])).max() < 1e-8, shape
        assert drift(scene, alone) < 1e-7, shape
        assert np.ptp(np.asarray(alone.q[:, 0, 0])) > 0.1, shape  # it slid


def test_bead_on_a_parabola_has_the_small_oscillation_period():
    scene, s0 = scenes.bead_on_wire("parabola", 0.01, size=0.5)
    traj = run(scene, s0, 1.0, save_every=1)
    # y = c x^2 / 2 is a harmonic well of w^2 = g c for small x.
    exact = np.pi / np.sqrt(G / 0.5)
    t, x = np.asarray(traj.t), np.asarray(traj.q[:, 0, 0])
    assert half_period(t, x) == pytest.approx(exact, rel=1e-4)


def test_bead_on_any_wire_is_projected_onto_it():
    phi = lambda x: x[1] - jnp.sin(x[0])
    scene, s0 = scenes.bead_on_wire(phi, x0=0.5)
    x, y = np.asarray(s0.q[0])
    assert abs(y - np.sin(x)) < 1e-12
    assert on_manifold(scene, s0)
    # pj.project moves along the wire's normals: closer than straight up.
    assert np.hypot(x - 0.5, y) < np.sin(0.5)


def test_bead_on_a_figure_eight_must_not_reach_the_crossing():
    with pytest.raises(ValueError, match="crossing"):
        scenes.bead_on_wire("figure8", 0.3, speed=5.0)
    with pytest.raises(ValueError, match="x0"):
        scenes.bead_on_wire("figure8", 1.5)
    with pytest.raises(ValueError, match="shape"):
        scenes.bead_on_wire("spiral")


def test_tinkertoy_stays_rigid():
    scene, s0 = scenes.tinkertoy(side=0.5)
    assert on_manifold(scene, s0)
    traj = run(scene, s0, 1.0)
    q = np.asarray(traj.q)
    sides = np.linalg.norm(q[:, [1, 2, 3]] - q[:, [2, 3, 1]], axis=-1)
    np.testing.assert_allclose(sides, 0.5, atol=1e-7)
    assert drift(scene, traj) < 1e-8


def test_pinned_tinkertoy_is_a_compound_pendulum():
    side = 0.5
    scene, s0 = scenes.tinkertoy(side=side, angle=0.01, rod_length=0.0)
    traj = run(scene, s0, 0.8, save_every=1)
    # Three masses m at the vertices, hung from one: I = 2 m s^2 about the pivot,
    # 3 m at the centroid s / sqrt(3) below it.
    exact = np.pi * np.sqrt(2 * side / (np.sqrt(3) * G))
    t, x = np.asarray(traj.t), np.asarray(traj.q[:, 1:].mean(axis=1)[:, 0])
    assert half_period(t, x) == pytest.approx(exact, rel=1e-4)


def test_jelly_bounces_off_the_floor_and_keeps_its_energy():
    scene, s0 = scenes.jelly(3, 3, drop=0.3)
    assert scene.constraints == ()
    traj = run(scene, s0, 1.0)
    vy = np.asarray(traj.v[:, :, 1].mean(axis=1))
    landed = np.argmin(vy)
    assert vy[landed] < -1 and vy[landed:].max() > 0.5  # fell, then bounced up
    assert np.asarray(traj.q[:, :, 1]).min() > -0.1  # the floor held
    assert drift(scene, traj) < 1e-3


def test_nbody_conserves_momentum_angular_momentum_and_energy():
    scene, s0 = scenes.nbody(4, seed=1)
    traj = run(scene, s0, 1.0)
    q, v = np.asarray(traj.q), np.asarray(traj.v)
    m = np.asarray(scene.mass)[None, :, None]
    np.testing.assert_allclose((m * v).sum(axis=1), 0, atol=1e-10)
    mv = m * v
    L = np.sum(q[..., 0] * mv[..., 1] - q[..., 1] * mv[..., 0], axis=1)
    np.testing.assert_allclose(L, L[0], atol=1e-9)
    assert drift(scene, traj) < 1e-5
    assert np.abs(q - q[:1]).max() > 0.1  # they moved


def test_nbody_of_two_is_a_circular_orbit():
    scene, s0 = scenes.nbody(2, mass=0.1, jitter=0.0, softening=0.0, seed=3)
    traj = run(scene, s0, 2.0)
    gap = np.linalg.norm(np.asarray(traj.q[:, 1] - traj.q[:, 0]), axis=-1)
    np.testing.assert_allclose(gap, gap[0], rtol=1e-8)


def test_nbody_in_3d():
    scene, s0 = scenes.nbody(3, d=3, central=0.0, mass=1.0)
    assert s0.q.shape == (3, 3)
    np.testing.assert_allclose(s0.v.sum(axis=0), 0, atol=1e-12)
    np.testing.assert_allclose(s0.q.sum(axis=0), 0, atol=1e-12)
