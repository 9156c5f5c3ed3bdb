"""Degenerate scenes: redundant and conflicting constraints, immovable particles,
singular wires, zero and one particle, no forces. Each test asserts the physics,
not only that nothing is NaN. float64 (conftest).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

import particlejax as pj

G = 9.81
SOLVERS = [pj.Dense(), pj.CG()]
IDS = ["dense", "cg"]

# One compiled program per scene structure, instead of op-by-op dispatch.
accel = pj.acceleration  # jit-compiled inside
constraint_force = pj.constraint_force


def _with(scene: pj.Scene, solver) -> pj.Scene:
    return pj.Scene(scene.mass, scene.forces, scene.constraints, multipliers=solver)


def _least_squares_acceleration(scene: pj.Scene, state: pj.State) -> np.ndarray:
    """a = W (Q + J^T lam) with lam the least-squares multipliers in the Jacobi-
    scaled norm, min |D^-1/2 (A lam - b)|, A = J W J^T, D = diag(A): computed
    densely in NumPy (pinv) as an independent reference.

    Where b is outside the range of A no lam solves A lam = b and the accelerations
    depend on the norm the residual is measured in; the solvers scale each row by
    its diagonal, so that is the norm of the reference."""
    from particlejax.multipliers import linearize, rhs

    jac = linearize(scene.constraints, state.q, state.v)
    J = np.asarray(jac.dense()).reshape(jac.m, -1)
    w = np.repeat(np.asarray(scene.inverse_mass), state.d)
    Q = np.asarray(pj.applied_force(scene, 0.0, state))
    b = np.asarray(rhs(jac, scene.inverse_mass, jnp.asarray(Q), scene.feedback))
    A = (J * w) @ J.T
    d = np.diag(A)
    s = 1 / np.sqrt(np.where(d > 0, d, 1.0))
    lam = s * (np.linalg.pinv(s[:, None] * A * s[None, :], rcond=1e-10) @ (s * b))
    return (w * (Q.reshape(-1) + J.T @ lam)).reshape(state.q.shape)


# ---------------------------------------------------------------- redundant


@pytest.mark.parametrize("solver", SOLVERS, ids=IDS)
def test_braced_square_is_a_rigid_body(solver):
    """A square with both diagonals: 6 rods on 8 - 3 = 5 degrees of freedom, so
    J W J^T is singular (b consistent). Spinning at w while falling, every corner
    accelerates at g - w^2 (q - c): the rigid body's own acceleration."""
    q = jnp.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    c = jnp.array([0.5, 0.5])
    omega = 2.0
    v = omega * jnp.stack([-(q[:, 1] - c[1]), q[:, 0] - c[0]], axis=1)
    rods = pj.Rod([0, 1, 2, 3, 0, 1], [1, 2, 3, 0, 2, 3], [1, 1, 1, 1, 2**0.5, 2**0.5])
    scene = pj.Scene(jnp.ones(4), [pj.Gravity([0.0, -G])], [rods], multipliers=solver)
    a = accel(scene, 0.0, pj.State(q, v))
    expected = jnp.array([0.0, -G]) - omega**2 * (q - c)
    np.testing.assert_allclose(a, expected, atol=1e-9)

    if isinstance(solver, pj.CG):
        return  # one rollout is enough; the solvers agree on the acceleration
    traj = pj.simulate(scene, pj.State(q, v), 1.0, 5e-3, save_every=100)
    # After 1 s: rotated by w t about the centre, which fell g t^2 / 2.
    angle = omega * 1.0
    R = jnp.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    q1 = (q - c) @ R.T + c + jnp.array([0.0, -G / 2])
    np.testing.assert_allclose(traj.q[-1], q1, atol=2e-6)  # RK4 with feedback
    assert float(pj.violation(scene, traj)[0].max()) < 1e-7


@pytest.mark.parametrize("solver", SOLVERS, ids=IDS)
def test_over_determined_triangle_holds_its_load(solver):
    """A rigid triangle with two vertices pinned: 4 pin rows and 3 rods on 6
    degrees of freedom (the rod between the pins repeats them). Under gravity
    nothing moves, and the constraints carry the whole weight."""
    q = jnp.array([[0.0, 0.0], [2.0, 0.0], [1.0, 1.0]])
    m = jnp.array([1.0, 3.0, 1e3])
    rods = pj.Rod([0, 1, 2], [1, 2, 0], [2.0, 2**0.5, 2**0.5])
    scene = pj.Scene(
        m,
        [pj.Gravity([0.0, -G])],
        [pj.Pin([0, 1], q[:2]), rods],
        multipliers=solver,
    )
    state = pj.State(q)
    np.testing.assert_allclose(accel(scene, 0.0, state), 0.0, atol=1e-8)
    Qc = constraint_force(scene, 0.0, state)
    # To the regularised solve's precision, relative to the largest load.
    np.testing.assert_allclose(
        Qc, m[:, None] * jnp.array([0.0, G]), atol=1e-9 * 1e3 * G
    )


@pytest.mark.parametrize("how", ["one block", "two blocks"])
def test_duplicate_rods_move_like_one(how):
    """A pendulum whose rod is listed twice moves exactly as with one rod; the
    tension is shared, the constraint force is the same."""
    single, state0 = pj.scenes.pendulum(angle=1.0)
    rod = single.constraints[0]
    if how == "one block":
        twice = [pj.Rod([0, 0], [1, 1], [1.0, 1.0])]
    else:
        twice = [rod, pj.Rod([1], [0], 1.0)]  # and the other way round
    double = pj.Scene(single.mass, single.forces, twice)
    moving = pj.State(state0.q, jnp.array([[0.0, 0.0], [0.5, 0.5 * np.tan(1.0)]]))
    np.testing.assert_allclose(
        constraint_force(double, 0.0, moving),
        constraint_force(single, 0.0, moving),
        rtol=1e-9,
        atol=1e-12,
    )
    np.testing.assert_allclose(
        accel(double, 0.0, moving), accel(single, 0.0, moving), atol=1e-9
    )
    if how == "one block":  # and one rollout, to see it last
        a = pj.simulate(single, state0, 1.0, 1e-2, save_every=20)
        b = pj.simulate(double, state0, 1.0, 1e-2, save_every=20)
        np.testing.assert_allclose(b.q, a.q, atol=1e-10)


def _taut_row(k=4):
    """k rods in a straight row between two immovable ends, exactly taut."""
    q = jnp.stack([jnp.arange(k + 1, dtype=float), jnp.zeros(k + 1)], axis=1)
    mass = jnp.concatenate(
        [jnp.array([jnp.inf]), jnp.ones(k - 1), jnp.array([jnp.inf])]
    )
    return q, mass, pj.Rod(jnp.arange(k), jnp.arange(1, k + 1), 1.0)


@pytest.mark.parametrize("solver", SOLVERS, ids=IDS)
def test_taut_row_of_rods(solver):
    """J W J^T of a taut row is singular (uniform tension is in its null space).
    Along the row the rods hold the load: a = 0, each rod carrying the weight.
    Across it they cannot, to first order: the beads start falling at g. With a
    transverse velocity b is outside the range of J W J^T; the answer is then the
    least-squares one (computed independently here), not NaN."""
    q, mass, rods = _taut_row()
    along = pj.Scene(mass, [pj.Gravity([G, 0.0])], [rods], multipliers=solver)
    np.testing.assert_allclose(accel(along, 0.0, pj.State(q)), 0.0, atol=1e-8)
    across = pj.Scene(mass, [pj.Gravity([0.0, -G])], [rods], multipliers=solver)
    a = accel(across, 0.0, pj.State(q))
    np.testing.assert_allclose(a[1:-1], jnp.array([[0.0, -G]] * 3), atol=1e-8)
    np.testing.assert_array_equal(np.asarray(a)[[0, -1]], 0.0)

    v = jnp.zeros_like(q).at[2, 1].set(1.0)
    kicked = pj.State(q, v)
    a = np.asarray(accel(across, 0.0, kicked))
    assert np.isfinite(a).all()
    np.testing.assert_allclose(
        a, _least_squares_acceleration(across, kicked), atol=1e-6
    )
    # The middle bead is pulled back from both sides alike: no sideways push.
    assert abs(a[2, 0]) < 1e-6 and a[1, 0] > 0.3 and a[3, 0] < -0.3


def test_taut_row_absorbs_a_transverse_kick():
    """An inextensible string between walls cannot move sideways: a kicked bead
    stays on the line (the rods take the kick), energy does not grow, no NaN.

    The gains are the former defaults ks = 100, kd = 20: with the current ks = 1000
    this ill-posed kick blows up at dt = 1e-3 (t = 0.22; fine at dt = 5e-4), a
    SimulationError that names the time, not a silent NaN."""
    q, mass, rods = _taut_row()
    scene = pj.Scene(mass, constraints=[rods], feedback=pj.Baumgarte(100.0, 20.0))
    state0 = pj.State(q, jnp.zeros_like(q).at[2, 1].set(1.0))
    traj = pj.simulate(scene, state0, 1.0, 1e-3, save_every=100)
    assert np.isfinite(np.asarray(traj.q)).all()
    assert float(jnp.abs(traj.q[:, 2, 1]).max()) < 1e-2  # free, it would move 1.0
    E = pj.energy(scene, traj)
    assert float(E.max()) <= float(E[0]) + 1e-12 and float(E[-1]) < 0.1
    assert float(pj.violation(scene, traj)[0].max()) < 1e-4


# ---------------------------------------------------------------- conflicting


def test_conflicting_pins_are_refused_at_construction():
    """Two pins of one particle: within one block, across blocks, at different
    points or at one point: a ValueError naming the particle and both blocks."""
    with pytest.raises(ValueError, match="Pin.i: a particle is pinned twice"):
        pj.Scene(jnp.ones(1), constraints=[pj.Pin([0, 0], [[0.0, 0.0], [1.0, 0.0]])])
    for other in ([1.0, 0.0], [0.0, 0.0]):
        with pytest.raises(ValueError, match=r"particle 0 is pinned by constraints"):
            pj.Scene(
                jnp.ones(2),
                constraints=[
                    pj.Pin([0], [0.0, 0.0]),
                    pj.Rod([0], [1], 1.0),
                    pj.Pin([0, 1], [other, [1.0, 1.0]]),
                ],
            )
    # Different particles in different blocks are fine.
    pj.Scene(
        jnp.ones(2), constraints=[pj.Pin([0], [0.0, 0.0]), pj.Pin([1], [1.0, 0.0])]
    )


def test_unsatisfiable_constraints_are_refused_by_simulate():
    """A pin off the circle its particle is held to: no state meets both, so any
    initial state is off the manifold and simulate says so (pointing to project)."""
    scene = pj.Scene(
        jnp.ones(1),
        [pj.Gravity([0.0, -G])],
        [pj.Pin([0], [0.0, 0.0]), pj.OnCircle([0], [2.0, 0.0], 1.0)],
    )
    with pytest.raises(ValueError, match="off the constraint manifold"):
        pj.simulate(scene, pj.State(jnp.array([[0.0, 0.0]])), 0.1, 1e-2)


# ---------------------------------------------------------------- immovable


@pytest.mark.parametrize("solver", SOLVERS, ids=IDS)
def test_rod_between_immovable_particles(solver):
    """A rod whose ends are both immovable is a row of zeros in J W J^T: nothing
    to solve, nothing moves, the free particle beside it falls freely."""
    q = jnp.array([[0.0, 0.0], [1.0, 0.0], [0.5, 0.5]])
    scene = pj.Scene(
        jnp.array([jnp.inf, jnp.inf, 2.0]),
        [pj.Gravity([0.0, -G])],
        [pj.Rod([0], [1], 1.0)],
        multipliers=solver,
    )
    state = pj.State(q)
    a = accel(scene, 0.0, state)
    np.testing.assert_allclose(a, [[0.0, 0.0], [0.0, 0.0], [0.0, -G]], atol=1e-12)
    np.testing.assert_allclose(constraint_force(scene, 0.0, state), 0.0, atol=1e-12)


# ---------------------------------------------------------------- singular wires


def test_bead_where_grad_phi_vanishes_is_refused():
    """phi = x^2 - y^2 (two crossing lines) has grad phi = 0 at the crossing: no
    normal, no force to hold the bead, which would silently fall off. Refused."""
    scene = pj.Scene(
        jnp.ones(1),
        [pj.Gravity([0.0, -G])],
        [pj.OnSurface([0], lambda x: x[0] ** 2 - x[1] ** 2)],
    )
    at_crossing = pj.State(jnp.array([[0.0, 0.0]]))
    with pytest.raises(ValueError, match="grad phi = 0 at bead 0"):
        pj.simulate(scene, at_crossing, 0.1, 1e-2)
    with pytest.raises(ValueError, match="grad phi = 0"):
        pj.project(scene, at_crossing)
    # Elsewhere on the same wire, it is a wire: the bead slides along y = x.
    on_line = pj.State(jnp.array([[1.0, 1.0]]))
    a = accel(scene, 0.0, on_line)
    np.testing.assert_allclose(a, [[-G / 2, -G / 2]], atol=1e-9)


def test_implicit_constraint_with_zero_gradient_is_refused():
    """C = (|q|^2 - 1)^2 is zero on the unit circle, but so is its gradient: it
    cannot be enforced by a force, and simulate says which row."""
    scene = pj.Scene(
        jnp.ones(1),
        [pj.Gravity([0.0, -G])],
        [pj.Implicit(lambda q: (jnp.sum(q[0] ** 2) - 1.0) ** 2)],
    )
    with pytest.raises(ValueError, match=r"row 0 of constraints\[0\] \(Implicit\)"):
        pj.simulate(scene, pj.State(jnp.array([[1.0, 0.0]])), 0.1, 1e-2)


# ---------------------------------------------------------------- tiny scenes


def test_zero_particles():
    """An empty scene is a valid scene: no motion, zero energy, every shape kept."""
    scene = pj.Scene(jnp.zeros((0,)), [pj.Gravity([0.0, -G]), pj.Drag(0.1)])
    state = pj.State(jnp.zeros((0, 2)))
    assert accel(scene, 0.0, state).shape == (0, 2)
    traj = pj.simulate(scene, state, 1.0, 0.1)
    assert traj.q.shape == (11, 0, 2) and int(traj.status.code) == 0
    np.testing.assert_allclose(traj.t, np.linspace(0.0, 1.0, 11), atol=1e-12)
    assert float(pj.energy(scene, state)) == 0.0
    assert float(pj.violation(scene, state)[0]) == 0.0


@pytest.mark.parametrize("n", [0, 2])
def test_empty_constraint_block(n):
    scene = pj.Scene(jnp.ones(n), [pj.Gravity([0.0, -G])], [pj.Rod([], [], 1.0)])
    state = pj.State(jnp.zeros((n, 2)))
    np.testing.assert_allclose(
        accel(scene, 0.0, state), jnp.zeros((n, 2)) + jnp.array([0.0, -G])
    )


def test_one_particle_falls_on_a_parabola():
    """One free particle under gravity: RK4 integrates a quadratic exactly."""
    q0, v0 = jnp.array([[1.0, 2.0, 3.0]]), jnp.array([[0.5, -1.0, 4.0]])
    g = jnp.array([0.0, 0.0, -G])
    scene = pj.Scene(jnp.array([0.3]), [pj.Gravity(g)])
    traj = pj.simulate(scene, pj.State(q0, v0), 2.0, 0.1)
    t = np.asarray(traj.t)[:, None, None]
    np.testing.assert_allclose(traj.q, q0 + v0 * t + 0.5 * g * t**2, atol=1e-12)
    np.testing.assert_allclose(traj.v, v0 + g * t, atol=1e-12)


def test_one_particle_bead_on_a_circle_conserves_energy():
    """One particle, one constraint: the circle pendulum keeps |q| = 1 and E."""
    scene, state0 = pj.scenes.pendulum(how="circle", angle=2.0)
    traj = pj.simulate(scene, state0, 2.0, 1e-3, save_every=100)
    E = pj.energy(scene, traj)
    assert float(jnp.abs(E - E[0]).max()) < 1e-8 * G
    np.testing.assert_allclose(jnp.linalg.norm(traj.q[:, 0], axis=-1), 1.0, atol=1e-9)


def test_no_forces_dumbbell_spins_uniformly():
    """Two masses on a rod, no forces: the rod spins about the centre of mass at a
    constant rate, the centre of mass drifts at constant velocity."""
    m = jnp.array([1.0, 3.0])
    q0 = jnp.array([[-0.75, 0.0], [0.25, 0.0]])  # centre of mass at 0
    omega, drift = 3.0, jnp.array([0.2, -0.1])
    v0 = omega * jnp.stack([-q0[:, 1], q0[:, 0]], axis=1) + drift
    scene = pj.Scene(m, constraints=[pj.Rod([0], [1], 1.0)], multipliers=pj.CG())
    traj = pj.simulate(scene, pj.State(q0, v0), 1.0, 5e-3, save_every=50)
    t = np.asarray(traj.t)
    rot = np.stack([np.cos(omega * t), np.sin(omega * t)], axis=1)  # (T, 2)
    expected = (
        q0[:, 0][None, :, None] * rot[:, None, :] + np.asarray(drift) * t[:, None, None]
    )
    np.testing.assert_allclose(traj.q, expected, atol=2e-6)  # RK4 with feedback
    E = pj.energy(scene, traj)
    assert float(jnp.abs(E - E[0]).max()) < 1e-6 * float(E[0])
