"""Driven scenes (constraints C(t, q), potentials U(t, q), tethers to moving points)
and the constraint forces as results, against closed forms and finite differences
nobody here wrote (float64)."""

import math
import os
import re
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import particlejax as pj
from particlejax.constraints import _second_derivative

G = 9.81


# ----------------------------------------------------------------------------------
# Bead on a spinning hoop: relative equilibrium and small oscillations.


def hoop_angle(traj, w):
    """The bead's signed angle from the bottom, in the hoop's plane, shape (T,)."""
    x = traj.q[:, 0]
    along = jnp.cos(w * traj.t) * x[:, 0] + jnp.sin(w * traj.t) * x[:, 1]
    return np.asarray(jnp.arctan2(along, -x[:, 2]))


def period(t, x):
    """The mean period of x(t) oscillating about 0, from its upward zero crossings
    (linearly interpolated)."""
    up = np.nonzero((x[:-1] < 0) & (x[1:] >= 0))[0]
    crossings = t[up] - x[up] * (t[up + 1] - t[up]) / (x[up + 1] - x[up])
    assert len(crossings) >= 3, "too few oscillations"
    return np.mean(np.diff(crossings))


def test_hoop_relative_equilibrium_above_critical_speed():
    w, R = 5.0, 1.0  # w^2 = 25 > g / R
    theta = math.acos(G / (w**2 * R))
    scene, s0 = pj.scenes.hoop(w=w, radius=R, angle=theta)
    traj = pj.simulate(scene, s0, 3.0, 1e-3)
    np.testing.assert_allclose(hoop_angle(traj, w), theta, atol=1e-8)


def test_hoop_small_oscillations_at_the_closed_form_frequency():
    R = 1.0
    for w in (5.0, 2.0):  # above and below the critical speed sqrt(g / R) = 3.13
        if w**2 > G / R:
            theta = math.acos(G / (w**2 * R))
            omega = w * math.sin(theta)
        else:
            theta = 0.0  # the bottom
            omega = math.sqrt(G / R - w**2)
        scene, s0 = pj.scenes.hoop(w=w, radius=R, angle=theta + 1e-3)
        traj = pj.simulate(scene, s0, round(4 * 2 * math.pi / omega, 3), 1e-3)
        x = hoop_angle(traj, w) - theta
        assert np.abs(x).max() < 2e-3  # stays near the equilibrium
        T = period(np.asarray(traj.t), x)
        np.testing.assert_allclose(T, 2 * math.pi / omega, rtol=1e-4)


def test_hoop_below_critical_speed_leaves_the_off_bottom_angle():
    # Below the critical speed the angle arccos(g / (w^2 R)) does not exist: a bead
    # released off the bottom, co-rotating, swings through the bottom.
    scene, s0 = pj.scenes.hoop(w=2.0, angle=0.4)
    traj = pj.simulate(scene, s0, 3.0, 1e-3)
    angle = hoop_angle(traj, 2.0)
    assert angle.min() < -0.3 and angle.max() > 0.39


# ----------------------------------------------------------------------------------
# Kapitza's pendulum, both sides of (a W)^2 = 2 g L.


@pytest.mark.parametrize("factor", [1.3, 0.75])
def test_kapitza_inverted_position_stable_above_threshold_only(factor):
    a, L = 0.05, 1.0
    W = factor * math.sqrt(2 * G * L) / a
    scene, s0 = pj.scenes.kapitza(amplitude=a, frequency=W, length=L, angle=0.1)
    traj = pj.simulate(scene, s0, 4.0, 5e-4, save_every=10)
    pivot = jnp.stack([jnp.zeros_like(traj.t), a * jnp.cos(W * traj.t)], axis=-1)
    r = traj.q[:, 0] - pivot
    from_top = np.abs(np.asarray(jnp.arctan2(r[:, 0], r[:, 1])))
    if factor > 1:
        assert from_top.max() < 0.3, from_top.max()
    else:
        assert from_top.max() > 1.5, from_top.max()  # it falls


# ----------------------------------------------------------------------------------
# A particle on a moving pin; rod tensions.


def test_moving_pin_path_and_reaction_force():
    w, R, m = 2.0, 0.7, 2.0

    def path(t):
        return jnp.stack([R * jnp.cos(w * t), R * jnp.sin(w * t)])

    g = jnp.array([0.0, -G])
    scene = pj.Scene(jnp.array([m]), [pj.Gravity(g)], [pj.Pin([0], path)])
    s0 = pj.State(path(0.0)[None], jnp.array([[0.0, R * w]]))
    traj = pj.simulate(scene, s0, 2.0, 1e-3, save_every=10, save_multipliers=True)
    along = jax.vmap(path)(traj.t)
    np.testing.assert_allclose(traj.q[:, 0], along, atol=1e-10)
    (force,) = traj.multipliers
    assert force.shape == (len(traj), 1, 2)
    # path'' = -w^2 path for a circle: the pin supplies m (path'' - g).
    np.testing.assert_allclose(force[:, 0], m * (-(w**2) * along - g), atol=1e-6)
    # One state, one call: the same numbers.
    (one,) = pj.constraint_multipliers(scene, traj.t[7], traj.state(7))
    np.testing.assert_allclose(one, force[7], rtol=1e-12, atol=1e-12)


def test_pendulum_rod_tension_at_every_frame():
    L, m = 1.3, 0.8
    scene, s0 = pj.scenes.pendulum(length=L, angle=1.2, mass=m)
    traj = pj.simulate(scene, s0, 3.0, 1e-3, save_every=20, save_multipliers=True)
    (tension,) = traj.multipliers
    assert tension.shape == (len(traj), 1)  # one rod
    tension = tension[:, 0]
    r = traj.q[:, 1] - traj.q[:, 0]
    cos = -r[:, 1] / L
    speed2 = jnp.sum(traj.v[:, 1] ** 2, axis=-1)
    np.testing.assert_allclose(tension, m * (G * cos + speed2 / L), rtol=1e-7)
    assert float(tension.min()) > 0  # a rod pulling is positive


def test_hanging_chain_tensions_are_the_weight_below():
    m = np.array([np.inf, 1.0, 2.0, 0.5, 3.0])
    n = len(m)
    q = jnp.stack([jnp.zeros(n), -0.4 * jnp.arange(n, dtype=float)], axis=1)
    scene = pj.Scene(
        jnp.asarray(m),
        [pj.Gravity([0.0, -G])],
        [pj.Rod(np.arange(n - 1), np.arange(1, n), 0.4)],
    )
    (tension,) = pj.constraint_multipliers(scene, 0.0, pj.State(q))
    below = G * np.cumsum(m[1:][::-1])[::-1]
    np.testing.assert_allclose(tension, below, rtol=1e-10)
    assert pj.simulate(scene, pj.State(q), 0.01, 1e-3).multipliers is None


def test_reactions_per_block_shapes_and_signs():
    # A bead on a circle at rest at the bottom: the wire pulls it up (positive);
    # a pinned particle's pin holds its weight; an Implicit reports lam itself.
    scene = pj.Scene(
        jnp.array([1.0, 2.0, 1.0]),
        [pj.Gravity([0.0, -G])],
        [
            pj.OnCircle([0], [0.0, 0.0], 1.0),
            pj.Pin([1], [3.0, 0.0]),
            pj.Implicit(lambda q: q[2, 1:] - 5.0),
        ],
    )
    q = jnp.array([[0.0, -1.0], [3.0, 0.0], [0.0, 5.0]])
    circle, pin, implicit = pj.constraint_multipliers(scene, 0.0, pj.State(q))
    np.testing.assert_allclose(circle, [G], rtol=1e-10)
    np.testing.assert_allclose(pin, [[0.0, 2 * G]], atol=1e-10)
    np.testing.assert_allclose(implicit, [G], rtol=1e-10)
    assert pj.constraint_multipliers(pj.Scene(jnp.ones(1)), 0.0, pj.State(q[:1])) == ()


# ----------------------------------------------------------------------------------
# Native time dependence against the clock particle.


def test_native_time_equals_clock_particle():
    a, W, L = 0.1, 5.0, 1.0

    def C(t, x):  # the bob on a circle whose centre swings horizontally
        centre = jnp.stack([a * jnp.sin(W * t), jnp.zeros_like(t)])
        return jnp.sum((x - centre) ** 2) - L**2

    native = pj.Scene(
        jnp.array([1.0]),
        [pj.Gravity([0.0, -G])],
        [pj.Implicit(lambda t, q: C(t, q[0])[None])],
        multipliers=pj.Dense(),
    )
    # The workaround the drive replaces: an immovable particle whose x is the time.
    clock = pj.Scene(
        jnp.array([1.0, jnp.inf]),
        [pj.Gravity([0.0, -G])],
        [pj.Implicit(lambda q: C(q[1, 0], q[0])[None])],
        multipliers=pj.Dense(),
    )
    # On the manifold at t = 0: x - c = (0.6, -0.8), and v = c'(0) = (a W, 0)
    # makes dC/dt = 2 (x - c) . (v - c') vanish. The clock moves at speed 1.
    bob, v = jnp.array([0.6, -0.8]), jnp.array([a * W, 0.0])
    s_native = pj.State(bob[None], v[None])
    s_clock = pj.State(jnp.stack([bob, jnp.zeros(2)]), jnp.stack([v, jnp.eye(2)[0]]))
    t_native = pj.simulate(native, s_native, 2.0, 1e-3, save_every=50)
    t_clock = pj.simulate(clock, s_clock, 2.0, 1e-3, save_every=50)
    np.testing.assert_allclose(t_clock.q[:, 1, 0], t_clock.t, atol=1e-12)
    np.testing.assert_allclose(t_native.q[:, 0], t_clock.q[:, 0], atol=1e-12)
    np.testing.assert_allclose(t_native.v[:, 0], t_clock.v[:, 0], atol=1e-12)


# ----------------------------------------------------------------------------------
# Gradients with respect to a drive's parameter.


def test_gradient_wrt_hoop_speed_matches_finite_differences():
    def height(w):
        scene, s0 = pj.scenes.hoop(w=w, angle=0.6)
        return pj.simulate(scene, s0, 0.5, 5e-3).q[-1, 0, 2]

    w = 4.0
    grad = jax.grad(height)(w)
    h = 1e-5
    fd = (height(w + h) - height(w - h)) / (2 * h)
    np.testing.assert_allclose(grad, fd, rtol=1e-6)
    assert abs(float(grad)) > 1e-3


# ----------------------------------------------------------------------------------
# Runs that continue; the start check at t0.


def test_continued_run_equals_one_run_and_start_check_reads_t0():
    scene, s0 = pj.scenes.kapitza(frequency=40.0, angle=0.3)
    whole = pj.simulate(scene, s0, 2.0, 1e-3)
    first = pj.simulate(scene, s0, 1.0, 1e-3)
    second = pj.simulate(scene, first.state(-1), 2.0, 1e-3, t0=1.0)
    np.testing.assert_allclose(second.t, whole.t[1000:], atol=1e-12)
    np.testing.assert_allclose(second.q, whole.q[1000:], atol=1e-12)
    np.testing.assert_allclose(second.v, whole.v[1000:], atol=1e-12)
    # The same state is off the manifold of another time (the pivot has moved and
    # moves at another speed): refused, with t0 carrying the drive's phase.
    with pytest.raises(ValueError, match="off the constraint manifold"):
        pj.simulate(scene, first.state(-1), 1.52, 1e-3, t0=0.52)


def test_position_level_integrators_refuse_driven_constraints():
    scene, s0 = pj.scenes.kapitza()
    for solver in (pj.RATTLE(), pj.FastProjection()):
        with pytest.raises(ValueError, match="driven"):
            pj.simulate(scene, s0, 0.01, 1e-3, solver=solver)


def test_start_check_refuses_a_state_not_moving_with_the_drive():
    path = lambda t: jnp.stack([jnp.sin(3 * t), jnp.zeros_like(t)])
    scene = pj.Scene(jnp.array([1.0]), [], [pj.Pin([0], path)])
    at_rest = pj.State(jnp.zeros((1, 2)))  # on C = 0 at t = 0, but dC/dt = -3
    with pytest.raises(ValueError, match=r"\|J v\|"):
        pj.simulate(scene, at_rest, 0.1, 1e-3)
    projected = pj.project(scene, at_rest, 0.0)
    np.testing.assert_allclose(projected.v, [[3.0, 0.0]], atol=1e-12)
    c, cdot = pj.violation(scene, projected, t=0.0)
    assert float(c) < 1e-14 and float(cdot) < 1e-12
    with pytest.raises(ValueError, match="t: "):
        pj.violation(scene, projected)
    with pytest.raises(ValueError, match="t: "):
        pj.project(scene, at_rest)
    c, _ = pj.violation(scene, projected, t=0.5)  # the pin has moved on
    np.testing.assert_allclose(c, math.sin(1.5), rtol=1e-12)


# ----------------------------------------------------------------------------------
# Time-dependent forces, and the work the drive does.


def test_tether_to_moving_point_matches_forced_oscillator():
    # x'' = -w^2 (x - A sin(W t)) from rest at 0: x = B (sin W t - (W / w) sin w t)
    # with B = w^2 A / (w^2 - W^2).
    ks, m, A, W = 16.0, 1.0, 0.3, 1.5
    w = math.sqrt(ks / m)
    target = lambda t: jnp.stack([A * jnp.sin(W * t), jnp.zeros_like(t)])
    tether = pj.Scene(jnp.array([m]), [pj.Tether([0], target, ks)])
    traj = pj.simulate(tether, pj.State(jnp.zeros((1, 2))), 5.0, 1e-3, save_every=10)
    t = np.asarray(traj.t)
    B = w**2 * A / (w**2 - W**2)
    exact = B * (np.sin(W * t) - W / w * np.sin(w * t))
    np.testing.assert_allclose(traj.q[:, 0, 0], exact, atol=1e-10)
    np.testing.assert_allclose(traj.q[:, 0, 1], 0.0, atol=1e-14)
    # The same energy written as a Potential U(t, q) gives the same motion.
    U = lambda t, q: 0.5 * ks * jnp.sum((q[0] - target(t)) ** 2)
    potential = pj.Scene(jnp.array([m]), [pj.Potential(U)])
    other = pj.simulate(
        potential, pj.State(jnp.zeros((1, 2))), 5.0, 1e-3, save_every=10
    )
    np.testing.assert_allclose(other.q, traj.q, atol=1e-13)


def test_drive_work_balances_energy_tether_and_hoop():
    ks, A, W = 16.0, 0.3, 1.5
    target = lambda t: jnp.stack([A * jnp.sin(W * t), A * jnp.cos(2 * W * t)])
    scene = pj.Scene(jnp.array([1.0]), [pj.Tether([0], target, ks)])
    traj = pj.simulate(scene, pj.State(jnp.zeros((1, 2))), 3.0, 1e-3)
    E = pj.energy(scene, traj)
    work = pj.drive_work(scene, traj)
    assert float(jnp.abs(work).max()) > 0.1
    np.testing.assert_allclose(E - E[0], work, atol=1e-9)
    # The spinning hoop does work w dL_z (the Jacobi integral E - w L_z is
    # conserved in a frame spinning with the hoop).
    w = 5.0
    hoop, h0 = pj.scenes.hoop(w=w, angle=1.0)  # off equilibrium: it swings
    traj = pj.simulate(hoop, h0, 2.0, 1e-3)
    x, v = traj.q[:, 0], traj.v[:, 0]
    Lz = x[:, 0] * v[:, 1] - x[:, 1] * v[:, 0]
    work = pj.drive_work(hoop, traj)
    assert float(jnp.abs(work).max()) > 1.0
    # ~1e-6 of the work: the Baumgarte feedback's share of Qc . v, and RK4's error.
    np.testing.assert_allclose(work, w * (Lz - Lz[0]), atol=1e-5)
    E = pj.energy(hoop, traj)
    np.testing.assert_allclose(E - E[0], work, atol=1e-5)
    # A single state needs its time when the potential moves.
    with pytest.raises(ValueError, match="t: "):
        pj.energy(scene, pj.State(jnp.zeros((1, 2))))
    e = pj.energy(scene, pj.State(jnp.zeros((1, 2))), t=0.0)
    np.testing.assert_allclose(e, 0.5 * ks * A**2, rtol=1e-12)


# ----------------------------------------------------------------------------------
# Signatures, schedules and the static path.


def test_signature_is_read_once_and_ambiguity_refused():
    assert not pj.Implicit(lambda q: q[0]).depends_on_time
    assert pj.Implicit(lambda t, q: q[0]).depends_on_time
    assert not pj.Implicit(lambda q, scale=2.0: q[0]).depends_on_time
    with pytest.raises(ValueError, match="depends_on_time"):
        pj.Implicit(lambda *args: args[-1][0])
    assert pj.Implicit(lambda *args: args[-1][0], depends_on_time=True).depends_on_time
    with pytest.raises(ValueError, match="Potential.U"):
        pj.Potential(lambda a, b, c: 0.0)
    assert pj.Potential(lambda t, q: jnp.sum(q)).depends_on_time
    assert pj.OnSurface([0], lambda t, x: x[1]).depends_on_time
    assert not pj.Pin([0], [0.0, 0.0]).depends_on_time
    with pytest.raises(ValueError, match="Pin.at"):
        pj.Pin([0, 1], lambda t: jnp.zeros((3, 2)))


def test_driven_rows_match_finite_differences_in_t_and_q():
    rng = np.random.default_rng(1)
    q = jnp.asarray(rng.normal(size=(3, 2)))
    v = jnp.asarray(rng.normal(size=(3, 2)))
    t0 = 0.3
    blocks = [
        pj.Implicit(
            lambda t, q: jnp.array([jnp.sin(t) * q[0, 0] * q[1, 1], t**2 * q[2, 0]])
        ),
        pj.Pin([1], lambda t: jnp.stack([jnp.cos(2 * t), t**3])),
        pj.Rod([0], [2], lambda t: 1.0 + 0.5 * jnp.sin(t)),
        pj.OnCircle([0, 1], lambda t: jnp.stack([t, -t]), lambda t: 2.0 + t**2),
        pj.OnSurface([2], lambda t, x: x[1] - jnp.sin(t) * x[0] ** 2),
    ]
    h = 1e-4
    for block in blocks:
        rows = block.linearize(q, v, t0)
        C = lambda s, b=block: b.residual_at(t0 + s, q + s * v)  # along the motion
        np.testing.assert_allclose(rows.C, C(0.0), atol=1e-14)
        np.testing.assert_allclose(
            rows.Cdot, (C(h) - C(-h)) / (2 * h), rtol=1e-7, atol=1e-8
        )
        # d2C/ds2 along (q + s v, t + s) at constant v is exactly the rows' jdotv.
        second = (C(h) - 2 * C(0.0) + C(-h)) / h**2
        np.testing.assert_allclose(rows.jdotv, second, rtol=1e-5, atol=1e-5)
        with pytest.raises(ValueError, match="t: "):
            block.linearize(q, v)


def test_static_scene_compiles_as_before():
    # A scene without drives never reads t, and its rows are the same program as
    # the derivation without time (one jvp over another in q alone).
    scene, s0 = pj.scenes.chain(4)
    f = pj.vector_field(scene)
    jaxpr = jax.make_jaxpr(lambda t, y: f(t, y))(0.0, s0).jaxpr
    t_var = jaxpr.invars[0]
    assert not any(t_var in e.invars for e in jaxpr.eqns)
    rod = scene.constraints[-1]

    def old(q, v):  # LocalConstraint.linearize as it was before drives existed
        index = rod.particles()

        def element(x, u, p):
            g = lambda x: rod.local(x, p)
            C, Cdot, jdotv = _second_derivative(g, x, u)
            return C, Cdot, jdotv, jax.jacfwd(g)(x)

        C, Cdot, jdotv, G = jax.vmap(element)(q[index], v[index], rod.params())
        E, r = C.shape
        k, d = G.shape[-2:]
        return pj.Rows(
            C.reshape(E * r),
            Cdot.reshape(E * r),
            jdotv.reshape(E * r),
            jnp.repeat(index, r, axis=0),
            G.reshape(E * r, k, d),
        )

    count = lambda fn: len(jax.make_jaxpr(fn)(s0.q, s0.v).jaxpr.eqns)
    new = lambda q, v: rod.linearize(q, v)
    assert count(new) == count(old)
    # The same rods with a schedule do more (the time terms): the count can tell.
    driven = pj.Rod(rod.i, rod.j, lambda t: rod.length)
    assert count(lambda q, v: driven.linearize(q, v, 0.0)) > count(new)


# ----------------------------------------------------------------------------------
# The README's driven example runs as written, and says what it prints.


def test_readme_driven_example(capsys):
    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    heading = "## Driven scenes and constraint forces"
    found = re.search(rf"{re.escape(heading)}.*?```python\n(.*?)```", text, re.S)
    assert found, "README: no python block under the driven heading"
    exec(compile(found.group(1), "README.md", "exec"), {})
    angle, pull, balance = capsys.readouterr().out.split("\n")[:3]
    assert float(angle) < 0.3  # upright
    assert float(pull) > 100 * 9.81
    work, error = map(float, balance.split())
    assert work > 1 and error < 1e-4 * work


def test_driven_scene_in_float32():
    # JAX's default float32, x64 off, in a fresh process: a moving pin, a shaken
    # pivot's tension and a tether run in the state's own dtype.
    code = """
import jax, jax.numpy as jnp, particlejax as pj
path = lambda t: jnp.stack([jnp.cos(2 * t), jnp.sin(2 * t)])
scene = pj.Scene(jnp.ones(1), [pj.Gravity([0.0, -9.81]), pj.Tether([0], path, 1.0)],
                 [pj.Pin([0], path)])
s0 = pj.State(path(jnp.zeros(()))[None], jnp.array([[0.0, 2.0]]))
traj = pj.simulate(scene, s0, 1.0, 1e-3, save_every=100, save_multipliers=True)
err = jnp.max(jnp.abs(traj.q[:, 0] - jax.vmap(path)(traj.t)))
k, k0 = pj.scenes.kapitza()
t = pj.constraint_multipliers(k, 0.0, k0)[0]
print(traj.q.dtype, traj.multipliers[0].dtype, float(err), t.dtype,
      pj.energy(scene, traj).dtype)
"""
    env = {**os.environ, "JAX_ENABLE_X64": "0"}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env
    )
    assert out.returncode == 0, out.stderr[-2000:]
    q, lam, err, tension, energy = out.stdout.split()
    assert q == lam == tension == energy == "float32"
    assert float(err) < 1e-4
