"""Rollouts through diffrax: invariants, solvers, transformations and failures
(float64)."""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import particlejax as pj


def test_double_pendulum_conserves_energy_with_rk4():
    scene, state0 = pj.scenes.double_pendulum()
    traj = pj.simulate(scene, state0, 10.0, 1e-3, save_every=100)
    E = pj.energy(scene, traj)
    # Released at rest at height 0, E = 0: measure the drift against the kinetic
    # energy the swing reaches.
    scale = float(pj.kinetic_energy(scene, traj).max())
    drift = float(jnp.max(jnp.abs(E - E[0]))) / scale
    assert scale > 10.0
    assert drift <= 1e-8
    assert float(jnp.ptp(traj.q[:, 2, 1])) > 1.0  # it really swung


@pytest.mark.parametrize("damping", ["drag", "spring"])
def test_energy_never_increases_with_damping(damping):
    if damping == "drag":
        scene = pj.Scene(
            jnp.array([jnp.inf, 1.0, 1.0]),
            [pj.Gravity([0.0, -9.81]), pj.Drag(0.3)],
            [pj.Rod([0, 1], [1, 2], 1.0)],
        )
        state0 = pj.State(jnp.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]))
    else:
        scene, state0 = pj.scenes.spring(ks=50.0, kd=0.4, stretch=0.3)
    traj = pj.simulate(scene, state0, 5.0, 1e-3, save_every=10)
    E = np.asarray(pj.energy(scene, traj))
    assert np.all(np.diff(E) <= 1e-9 * abs(E[0]) + 1e-12)
    assert E[-1] < E[0] - 0.01 * abs(E[0] - E.min() + 1.0)


def test_chain_of_8_keeps_constraints_with_default_feedback():
    scene, state0 = pj.scenes.chain(8)
    traj = pj.simulate(scene, state0, 10.0, 1e-3, save_every=10)
    c, cdot = pj.violation(scene, traj)
    assert float(c.max()) <= 1e-6
    assert float(cdot.max()) <= 1e-5


def test_constraint_forces_do_no_work_on_a_fixed_wire():
    # A bead on a parabolic wire, started on it: the wire's force stays normal to
    # the motion, so Qc . v ~ 0 and energy is kept. Feedback off: its terms act on
    # drift and may do (tiny) work by design; the ideal constraint force does none.
    scene = pj.Scene(
        jnp.array([1.0]),
        [pj.Gravity([0.0, -9.81])],
        [pj.OnSurface([0], lambda x: x[1] - x[0] ** 2)],
        feedback=pj.Baumgarte(0.0, 0.0),
    )
    state0 = pj.State(jnp.array([[1.0, 1.0]]))
    traj = pj.simulate(scene, state0, 3.0, 1e-3, save_every=20)
    power = jax.vmap(
        lambda q, v: jnp.sum(pj.constraint_force(scene, 0.0, pj.State(q, v)) * v)
    )(traj.q, traj.v)
    force = jax.vmap(
        lambda q, v: jnp.abs(pj.constraint_force(scene, 0.0, pj.State(q, v))).max()
    )(traj.q, traj.v)
    assert float(force.max()) > 1.0  # the wire does push
    assert float(jnp.abs(power).max()) <= 1e-7
    E = pj.energy(scene, traj)
    assert float(jnp.abs(E - E[0]).max()) <= 1e-8 * float(jnp.abs(E[0]))


@pytest.mark.parametrize(
    "solver, controller",
    [
        (diffrax.Euler(), None),
        (diffrax.Midpoint(), None),
        (diffrax.Heun(), None),
        (diffrax.Tsit5(), diffrax.PIDController(rtol=1e-10, atol=1e-10)),
        (diffrax.Dopri8(), diffrax.PIDController(rtol=1e-10, atol=1e-10)),
        # Implicit (fixed steps: the tolerances of the dtype); adaptive is above.
        (diffrax.Kvaerno5(), None),
    ],
    ids=[
        "Euler",
        "Midpoint",
        "Heun",
        "Tsit5-PID",
        "Dopri8-PID",
        "Kvaerno5",
    ],
)
def test_every_diffrax_solver_goes_through_the_same_call(solver, controller):
    scene, state0 = pj.scenes.pendulum(angle=1.0)
    reference = pj.simulate(scene, state0, 1.0, 1e-3, save_every=500)
    dt = 1e-4 if isinstance(solver, diffrax.Euler) else 1e-3
    traj = pj.simulate(
        scene,
        state0,
        1.0,
        dt,
        solver=solver,
        stepsize_controller=controller,
        save_every=int(0.5 / dt),
    )
    assert traj.q.shape == reference.q.shape == (3, 2, 2)
    np.testing.assert_allclose(traj.t, reference.t, atol=1e-12)
    tol = 1e-3 if isinstance(solver, diffrax.Euler) else 1e-5
    np.testing.assert_allclose(traj.q, reference.q, atol=tol)


def test_semi_implicit_euler_is_refused_where_it_cannot_apply():
    scene, state0 = pj.scenes.pendulum()
    with pytest.raises(ValueError, match="SemiImplicitEuler"):
        pj.simulate(scene, state0, 1.0, 1e-3, solver=diffrax.SemiImplicitEuler())
    scene, state0 = pj.scenes.spring(kd=0.1)
    with pytest.raises(ValueError, match="velocity"):
        pj.simulate(scene, state0, 1.0, 1e-3, solver=diffrax.SemiImplicitEuler())
    # Also inside a caller's jit (the check is compiled, and run where it is called).
    rollout = lambda: pj.simulate(
        scene, state0, 1.0, 1e-3, solver=diffrax.SemiImplicitEuler()
    )
    with pytest.raises(ValueError, match="velocity"):
        jax.jit(rollout)()


def test_save_every_keeps_exact_steps_and_t1():
    scene, state0 = pj.scenes.spring()
    full = pj.simulate(scene, state0, 1.0, 1e-2)
    sparse = pj.simulate(scene, state0, 1.0, 1e-2, save_every=30)
    assert full.q.shape[0] == 101
    np.testing.assert_allclose(sparse.t, [0.0, 0.3, 0.6, 0.9, 1.0], atol=1e-12)
    np.testing.assert_array_equal(sparse.q[:4], full.q[::30])
    np.testing.assert_array_equal(sparse.q[-1], full.q[-1])


def test_simulate_inside_jit_vmap_and_grad():
    def final_x(ks):
        scene, state0 = pj.scenes.spring(ks=ks, stretch=0.1)
        return pj.simulate(scene, state0, 0.5, 1e-3, save_every=500).q[-1, 1, 0]

    exact = lambda ks: 1.0 + 0.1 * jnp.cos(jnp.sqrt(ks) * 0.5)
    ks = jnp.array([20.0, 40.0, 80.0])
    np.testing.assert_allclose(jax.jit(jax.vmap(final_x))(ks), exact(ks), atol=1e-9)
    np.testing.assert_allclose(
        jax.grad(final_x)(40.0), jax.grad(exact)(40.0), rtol=1e-6
    )


def test_stiff_spring_with_euler_raises_the_blow_up_error():
    scene, state0 = pj.scenes.spring(ks=1e6)
    with pytest.raises(
        pj.SimulationError, match=r"non-finite.*t = .*smaller dt.*implicit"
    ):
        pj.simulate(scene, state0, 10.0, 1e-2, solver=diffrax.Euler())


def test_blow_up_inside_jit_raises_too():
    scene, state0 = pj.scenes.spring(ks=1e6)
    run = jax.jit(lambda s: pj.simulate(scene, s, 10.0, 1e-2, solver=diffrax.Euler()).q)
    # Inside jit the message is the outcome's own (pj.state.Outcome), not a
    # catch-all: a blow-up and a step cap say different things.
    with pytest.raises(Exception, match=r"non-finite \(the integration blew up\)"):
        jax.block_until_ready(run(state0))
    capped = jax.jit(lambda s: pj.simulate(scene, s, 1.0, 1e-2, max_steps=5).q)
    with pytest.raises(Exception, match="reached max_steps before t1"):
        jax.block_until_ready(capped(state0))


def test_throw_false_keeps_rows_before_a_blow_up():
    scene, state0 = pj.scenes.spring(ks=1e6)
    traj = pj.simulate(scene, state0, 10.0, 1e-2, solver=diffrax.Euler(), throw=False)
    assert int(traj.status.code) == pj.state.NONFINITE
    kept = traj.completed()
    assert 0 < len(kept) < len(traj)
    assert float(kept.t[-1]) < float(traj.status.t) <= float(kept.t[-1]) + 1e-2 + 1e-12
    assert np.all(np.isfinite(kept.q))


def test_constrained_blow_up_is_reported_not_raised_inside_the_solve():
    # An absurd step for a chain: the state goes non-finite through the multiplier
    # solve, and simulate (not lineax) reports it with the time.
    scene, state0 = pj.scenes.chain(4)
    with pytest.raises(pj.SimulationError, match="non-finite"):
        pj.simulate(scene, state0, 200.0, 0.5, solver=diffrax.Euler())


def test_gradient_through_a_blown_up_rollout_does_not_raise():
    # A line search may probe a parameter at which the rollout blows up: its loss is
    # inf, and its gradient must come back (finite or not), not crash inside
    # lineax's tangent solves. The rollout stops before any inf or NaN is formed.
    scene, state0 = pj.scenes.chain(4)

    def loss(g):
        s = eqx.tree_at(lambda s: s.forces[0].g, scene, g)
        traj = pj.simulate(s, state0, 200.0, 0.5, solver=diffrax.Euler(), throw=False)
        rows = traj.completed()
        return jnp.sum(rows.q[-1] ** 2), traj.status.code

    (value, code), grad = jax.value_and_grad(loss, has_aux=True)(
        jnp.array([0.0, -9.81])
    )
    assert int(code) == pj.state.NONFINITE
    assert np.isfinite(float(value)) and grad.shape == (2,)


class _TableauRK4(diffrax.AbstractERK):
    tableau = pj.RK4.tableau
    interpolation_cls = diffrax.ThirdOrderHermitePolynomialInterpolation.from_k


def test_rk4_matches_diffrax_runge_kutta_of_its_tableau_without_a_stage_loop():
    # float64 (conftest). The written-out stages against diffrax's generic explicit
    # Runge-Kutta of the same Butcher tableau, on a constrained scene, including the
    # dense output; and the step has no inner loop (the stage loop cost 2x per step
    # on an 8-link chain).
    scene, state0 = pj.scenes.double_pendulum()
    ts = jnp.linspace(0.0, 0.5, 7)
    run = lambda solver: pj.simulate(scene, state0, 0.5, 0.01, solver=solver)
    ours, ref = run(pj.RK4()), run(_TableauRK4())
    np.testing.assert_allclose(ours.q, ref.q, rtol=0, atol=1e-13)
    term = diffrax.ODETerm(pj.vector_field(scene, 2))
    dense = lambda solver: (
        diffrax.diffeqsolve(
            term, solver, 0.0, 0.5, 0.01, state0, saveat=diffrax.SaveAt(ts=ts)
        ).ys.q
    )
    np.testing.assert_allclose(dense(pj.RK4()), dense(_TableauRK4()), atol=1e-13)
    step = lambda y: pj.RK4().step(term, 0.0, 0.01, y, None, None, False)[0]
    prims = {e.primitive.name for e in jax.make_jaxpr(step)(state0).eqns}
    assert "while" not in prims and "scan" not in prims, prims
    with pytest.raises(ValueError, match="stepsize_controller.*error estimate"):
        pj.simulate(
            scene,
            state0,
            0.1,
            0.01,
            solver=pj.RK4(),
            stepsize_controller=diffrax.PIDController(rtol=1e-6, atol=1e-6),
        )


def test_state_off_the_manifold_is_refused_and_project_fixes_it():
    scene, state0 = pj.scenes.chain(3)
    bad = pj.State(state0.q * 1.01, state0.v + 0.1)
    with pytest.raises(ValueError, match="pj.project"):
        pj.simulate(scene, bad, 1.0, 1e-3)
    fixed = pj.project(scene, bad)
    c, cdot = pj.violation(scene, fixed)
    assert float(c) <= 1e-12 and float(cdot) <= 1e-12
    assert float(fixed.q[0, 0]) == 0.0  # the immovable pivot did not move
    pj.simulate(scene, fixed, 0.1, 1e-3)


def test_adaptive_save_grid_and_max_steps_error():
    scene, state0 = pj.scenes.pendulum(angle=1.0)
    traj = pj.simulate(
        scene,
        state0,
        1.0,
        0.1,
        solver=diffrax.Tsit5(),
        stepsize_controller=diffrax.PIDController(rtol=1e-8, atol=1e-8),
    )
    np.testing.assert_allclose(traj.t, np.linspace(0, 1, 11), atol=1e-12)
    with pytest.raises(pj.SimulationError, match="max_steps"):
        pj.simulate(
            scene,
            state0,
            1.0,
            0.1,
            solver=diffrax.Tsit5(),
            stepsize_controller=diffrax.PIDController(rtol=1e-12, atol=1e-12),
            max_steps=5,
        )


def test_progress_bar_runs(capsys):
    scene, state0 = pj.scenes.spring()
    traj = pj.simulate(scene, state0, 0.1, 1e-3, progress=True)
    assert int(traj.status.code) == 0
    assert "100" in capsys.readouterr().err  # tqdm writes its bar to stderr


def test_dtype_is_preserved_in_float32():
    with jax.enable_x64(False):
        scene, state0 = pj.scenes.pendulum()
        traj = pj.simulate(scene, state0, 0.1, 1e-3)
        assert traj.q.dtype == jnp.float32
        assert float(pj.violation(scene, traj)[0].max()) < 1e-4


@pytest.mark.parametrize(
    "bad, match",
    [
        ({"t1": 0.0}, "t1"),
        ({"t1": -1.0}, "t1"),
        ({"dt": 0.0}, "dt"),
        ({"dt": float("nan")}, "dt"),
        ({"save_every": 0}, "save_every"),
        ({"t1": "1"}, "t1"),
    ],
)
def test_bad_rollout_arguments(bad, match):
    scene, state0 = pj.scenes.spring()
    kwargs = {"t1": 1.0, "dt": 1e-2} | bad
    with pytest.raises((ValueError, TypeError), match=match):
        pj.simulate(scene, state0, **kwargs)


def test_a_run_continues_from_its_own_last_state():
    """Issue 11.9: the last state of a rollout is a legal start (it was refused:
    |J v| = 1.4e-9 against a tolerance of 8e-13), also after coarse steps, and two
    calls equal one unbroken run; a state really off C = 0 is still refused."""
    scene, state0 = pj.scenes.chain(8)
    first = pj.simulate(scene, state0, 1.0, 1e-3)
    second = pj.simulate(scene, first.state(-1), 2.0, 1e-3, t0=1.0)
    whole = pj.simulate(scene, state0, 2.0, 1e-3)
    np.testing.assert_allclose(second.q[-1], whole.q[-1], rtol=0, atol=1e-12)
    np.testing.assert_allclose(second.t, whole.t[1000:], rtol=0, atol=1e-12)
    coarse = pj.simulate(scene, state0, 10.0, 1e-2, save_every=100)
    pj.simulate(scene, coarse.state(-1), 10.1, 1e-2, t0=10.0)
    # A rod 1% too long, or a velocity along the rods, is not a drift.
    stretched = pj.State(first.q[-1] * 1.01, first.v[-1])
    with pytest.raises(ValueError, match="off the constraint manifold"):
        pj.simulate(scene, stretched, 1.1, 1e-3, t0=1.0)
    along = pj.State(state0.q, state0.q * 0.05)
    with pytest.raises(ValueError, match="off the constraint manifold"):
        pj.simulate(scene, along, 0.1, 1e-3)


def test_fixed_steps_are_the_steps_asked_for():
    """Issue 11.10: simulate(scene, s0, 0.35, 0.1) took steps of 0.1, 0.075,
    0.0875, 0.0875 without a word. Fixed steps are dt each, and a t1 that is not a
    whole number of them is refused, naming the nearest that are."""
    scene, state0 = pj.scenes.pendulum()
    with pytest.raises(ValueError, match=r"t1: .*t1 = 0\.3 \(3 steps\) or t1 = 0\.4"):
        pj.simulate(scene, state0, 0.35, 0.1)
    traj = pj.simulate(scene, state0, 0.4, 0.1)
    np.testing.assert_allclose(np.diff(traj.t), 0.1, rtol=1e-12)
    assert int(traj.status.steps) == 4
    # Rounding of the inputs is not a different step: 1.0 / float32(0.002).
    traj = pj.simulate(scene, state0, 1.0, np.float32(0.002), save_every=100)
    assert int(traj.status.steps) == 500
    # The same holds for the chunks of a StepTo grid: each is a slice of one run.
    ts = pj.integrate.time_grid(0.0, 1.0, 1e-2)
    whole = pj.simulate(scene, state0, 1.0, 1e-2)
    head = pj.simulate(
        scene, state0, ts[40], 1e-2, stepsize_controller=diffrax.StepTo(ts[:41])
    )
    tail = pj.simulate(
        scene,
        head.state(-1),
        ts[-1],
        1e-2,
        t0=ts[40],
        stepsize_controller=diffrax.StepTo(ts[40:]),
    )
    assert np.array_equal(np.asarray(tail.q), np.asarray(whole.q[40:]))
