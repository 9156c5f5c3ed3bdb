"""Position-level integrators (pj.RATTLE, pj.FastProjection): stable where RK4 is
not, constraints exact at every step, their order fitted against an independent
reference (scipy DOP853 on the pendulum's angle), RATTLE's bounded energy error,
implicit gradients against central finite differences, and the rollout
features (throw=False, save_every, ensemble, float32, jit) working unchanged.
"""

import sys

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import particlejax as pj
from particlejax.state import OK, SOLVER_FAILED


def rod_strain(scene, q):
    """max |(|q_i - q_j| - L) / L| over the scene's Rod block, per saved row."""
    rod = next(c for c in scene.constraints if isinstance(c, pj.Rod))
    d = jnp.linalg.norm(q[..., rod.i, :] - q[..., rod.j, :], axis=-1)
    return jnp.max(jnp.abs(d / rod.length - 1), axis=-1)


def max_violation(scene, traj):
    """max |C| and max |J v| over every saved row."""
    c, cdot = jax.vmap(
        lambda q, v: (
            lambda jac: (jnp.max(jnp.abs(jac.C)), jnp.max(jnp.abs(jac.Cdot)))
        )(pj.multipliers.linearize(scene.constraints, q, v))
    )(traj.q, traj.v)
    return float(jnp.max(c)), float(jnp.max(cdot))


def test_cloth_at_frame_rate_fast_projection_holds_where_rk4_blows_up():
    scene, state0 = pj.scenes.cloth(8, 8)
    dt = 1 / 60
    rk4 = pj.simulate(scene, state0, 0.5, dt, throw=False)
    assert int(rk4.status.code) != OK  # RK4 cannot take a frame-rate step here
    with pytest.raises(pj.SimulationError, match="t = "):
        pj.simulate(scene, state0, 0.5, dt)
    tol = 1e-9
    traj = pj.simulate(scene, state0, 1.0, dt, solver=pj.FastProjection(tol=tol))
    assert int(traj.status.code) == OK
    c, cdot = max_violation(scene, traj)
    assert c <= tol  # every step, not only the last
    assert cdot <= 1e-8
    assert float(jnp.max(rod_strain(scene, traj.q))) <= tol / 0.14  # L = 1/7
    # It moved: the cloth fell and swung, it did not stall at the start.
    assert float(jnp.max(jnp.abs(traj.q[-1] - state0.q))) > 0.1


def test_pendulum_at_a_large_step_rattle_holds_where_rk4_blows_up():
    # RK4's Baumgarte feedback (sqrt(ks) = 31.6 /s) is beyond its stability limit
    # (2.8 / dt) at dt = 0.1; RATTLE needs no feedback.
    scene, state0 = pj.scenes.pendulum()
    rk4 = pj.simulate(scene, state0, 5.0, 0.1, throw=False)
    assert int(rk4.status.code) != OK
    traj = pj.simulate(scene, state0, 20.0, 0.1, solver=pj.RATTLE(tol=1e-12))
    c, cdot = max_violation(scene, traj)
    assert c <= 1e-12
    assert cdot <= 1e-10
    e = pj.energy(scene, traj)
    scale = 9.81  # m g L
    assert float(jnp.max(jnp.abs(e - e[0]))) <= 0.05 * scale


def _pendulum_reference(t1, length=1.0, g=9.81, angle=np.pi / 2):
    sol = solve_ivp(
        lambda t, y: [y[1], -g / length * np.sin(y[0])],
        (0.0, t1),
        [angle, 0.0],
        method="DOP853",
        rtol=1e-12,
        atol=1e-12,
    )
    theta = sol.y[0, -1]
    return length * np.array([np.sin(theta), -np.cos(theta)])


# RATTLE's substeps are its smaller steps (test_rattle_substeps_are_the_smaller_steps),
# so its order with substeps follows; FastProjection's substeps are checked here.
@pytest.mark.parametrize(
    "solver, order",
    [
        (pj.RATTLE(tol=1e-13), 2),
        (pj.FastProjection(tol=1e-13), 1),
        (pj.FastProjection(tol=1e-13, substeps=3), 1),
    ],
)
def test_convergence_order_on_the_pendulum(solver, order):
    scene, state0 = pj.scenes.pendulum()
    t1 = 1.0
    ref = _pendulum_reference(t1)
    dts = np.array([0.02, 0.01, 0.005])
    errors = []
    for dt in dts:
        traj = pj.simulate(scene, state0, t1, dt, solver=solver, save_every=1000)
        errors.append(np.linalg.norm(np.asarray(traj.q[-1, 1]) - ref))
    slope = np.polyfit(np.log(dts), np.log(errors), 1)[0]
    assert order - 0.2 <= slope <= order + 0.3, (slope, errors)


def test_rattle_energy_error_stays_bounded_on_a_long_run():
    scene, state0 = pj.scenes.double_pendulum()
    traj = pj.simulate(scene, state0, 200.0, 0.01, solver=pj.RATTLE(), save_every=10)
    e = np.asarray(pj.energy(scene, traj))
    err = np.abs(e - e[0])
    quarter = len(err) // 4
    print(
        "energy error per quarter",
        [err[k * quarter : (k + 1) * quarter].max() for k in range(4)],
    )
    # Bounded, and no drift: the last quarter no worse than the first.
    assert err.max() <= 1e-2 * 2 * 9.81  # of 2 m g L
    assert err[-quarter:].max() <= 1.5 * err[:quarter].max()


def test_throw_false_reports_a_projection_that_does_not_converge():
    scene, state0 = pj.scenes.cloth(8, 8)
    solver = pj.FastProjection(tol=1e-14, max_iters=1)
    traj = pj.simulate(scene, state0, 0.5, 1 / 60, solver=solver, throw=False)
    assert int(traj.status.code) == SOLVER_FAILED
    assert 0 < float(traj.status.t) < 0.5
    with pytest.raises(pj.SimulationError, match="did not converge"):
        pj.simulate(scene, state0, 0.5, 1 / 60, solver=solver)


@pytest.mark.parametrize("solver", [pj.RATTLE(), pj.FastProjection()])
def test_save_every_keeps_the_same_steps(solver):
    scene, state0 = pj.scenes.chain(3)
    every = pj.simulate(scene, state0, 1.0, 0.01, solver=solver)
    fifth = pj.simulate(scene, state0, 1.0, 0.01, solver=solver, save_every=5)
    np.testing.assert_allclose(fifth.q, every.q[::5], rtol=0, atol=1e-12)
    np.testing.assert_allclose(fifth.t, every.t[::5], rtol=0, atol=1e-12)


def test_ensemble_matches_single_rollouts():
    scene, state0 = pj.scenes.chain(3)
    solver = pj.RATTLE()
    starts = [pj.scenes.chain(3, angle=a)[1] for a in (0.3, 1.0)]
    states = jax.tree.map(lambda *x: jnp.stack(x), *starts)
    batch = pj.ensemble(scene, states, 0.5, 0.05, solver=solver)
    for k, start in enumerate(starts):
        one = pj.simulate(scene, start, 0.5, 0.05, solver=solver)
        np.testing.assert_allclose(batch.q[k], one.q, rtol=0, atol=1e-10)


@pytest.mark.parametrize("solver", [pj.RATTLE(), pj.FastProjection()])
def test_float32_rollout_stays_float32_and_on_the_manifold(solver):
    with jax.enable_x64(False):
        scene, state0 = pj.scenes.chain(4)
        traj = pj.simulate(scene, state0, 2.0, 0.05, solver=solver)
        assert traj.q.dtype == jnp.float32
        assert traj.v.dtype == jnp.float32
        c, _ = max_violation(scene, traj)
    assert c <= 1e-4


def test_first_call_under_jit():
    # A fresh scene and solver, first seen inside jax.jit.
    def final(length):
        scene, state0 = pj.scenes.chain(3, length=length)
        return pj.simulate(scene, state0, 0.2, 0.05, solver=pj.RATTLE()).q[-1]

    out = jax.jit(final)(1.3)
    scene, state0 = pj.scenes.chain(3, length=1.3)
    ref = pj.simulate(scene, state0, 0.2, 0.05, solver=pj.RATTLE()).q[-1]
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-12)


@pytest.mark.parametrize("solver", [pj.RATTLE(), pj.FastProjection()])
def test_refuses_a_term_without_a_scene(solver):
    term = diffrax.ODETerm(lambda t, y, args: y)
    y0 = pj.State(jnp.zeros((2, 2)))
    with pytest.raises(TypeError, match=r"pj\.vector_field\(scene\)"):
        diffrax.diffeqsolve(term, solver, 0.0, 1.0, 0.1, y0)


@pytest.mark.parametrize(
    "make",
    [
        lambda: pj.RATTLE(tol=-1.0),
        lambda: pj.FastProjection(max_iters=0),
        lambda: pj.FastProjection(substeps=0),
        lambda: pj.RATTLE(substeps=2.0),
        lambda: pj.RATTLE(solve_rtol=1.0),
        lambda: pj.FastProjection(solve_rtol=0.0),
    ],
)
def test_bad_options_are_refused(make):
    with pytest.raises(ValueError, match=r"\.(tol|max_iters|substeps|solve_rtol):"):
        make()


# --- sub-steps and inexact solves ------------------------------------------------


def test_cloth_substeps_hold_the_strain_at_every_frame():
    # Each frame of 1/60 s as 4 projected sub-steps, Newton directions solved to a
    # relative residual of 0.1: the strain tolerance still holds at every frame
    # (it is checked on C itself), where RK4 at this step blows up (the first
    # test) and the cloth swings.
    scene, state0 = pj.scenes.cloth(8, 8)
    length = float(scene.constraints[1].length[0])
    strain = 1e-3
    solver = pj.FastProjection(tol=strain * length, substeps=4, solve_rtol=0.1)
    traj = pj.simulate(scene, state0, 1.0, 1 / 60, solver=solver)
    assert int(traj.status.code) == OK
    assert len(traj.t) == 61  # the frames asked for, not the sub-steps
    assert float(jnp.max(rod_strain(scene, traj.q))) <= strain
    assert float(jnp.max(jnp.abs(traj.q[-1] - state0.q))) > 0.1


def test_rattle_substeps_are_the_smaller_steps():
    # RATTLE(substeps=4) at dt is RATTLE at dt / 4, saved every 4th step.
    scene, state0 = pj.scenes.chain(3)
    tol = 1e-13
    big = pj.simulate(scene, state0, 0.4, 0.02, solver=pj.RATTLE(tol=tol, substeps=4))
    small = pj.simulate(
        scene, state0, 0.4, 0.005, solver=pj.RATTLE(tol=tol), save_every=4
    )
    np.testing.assert_allclose(big.t, small.t, rtol=0, atol=1e-12)
    np.testing.assert_allclose(big.q, small.q, rtol=0, atol=1e-11)
    np.testing.assert_allclose(big.v, small.v, rtol=0, atol=1e-10)


def test_fast_projection_substeps_save_states_on_the_manifold():
    # The inner sub-steps skip the velocity projection; the saved states have it.
    scene, state0 = pj.scenes.chain(4)
    tol = 1e-12
    solver = pj.FastProjection(tol=tol, substeps=5)
    traj = pj.simulate(scene, state0, 1.0, 0.05, solver=solver)
    c, cdot = max_violation(scene, traj)
    assert c <= tol
    assert cdot <= 1e-9


def test_a_substep_that_misses_the_tolerance_fails_the_step():
    # One Newton iteration cannot reach 1e-14 from the predictor: every sub-step
    # misses it, and the rollout says so instead of returning the state.
    scene, state0 = pj.scenes.chain(3)
    solver = pj.FastProjection(tol=1e-14, max_iters=1, substeps=3)
    traj = pj.simulate(scene, state0, 0.5, 0.05, solver=solver, throw=False)
    assert int(traj.status.code) == SOLVER_FAILED
    with pytest.raises(pj.SimulationError, match="did not converge"):
        pj.simulate(scene, state0, 0.5, 0.05, solver=solver)


def test_projection_steps_never_raise_the_sum_of_squares():
    # The line search judges a Newton step by |C|^2 (which a Newton direction of
    # C descends), so each iteration's |C|^2 is at most the last one's, and the
    # iterations reach the tolerance: on a cloth from predictors far off the
    # manifold, and on a rope between two fixed ends, nearly straight (J W J^T
    # nearly singular: its full first Newton step moves the rope far across and
    # raises |C|^2 by 1e2 to 1e6).
    from particlejax.integrators import _base
    from particlejax.integrators.fast_projection import _fast_projection

    def squares(scene, q, iterations):
        @jax.jit
        def square(q, k):  # |C|^2 after k iterations (k traced: one compile)
            c = _base.residual(
                scene.constraints, _fast_projection(scene, q, 1e-12, k, 0.1)[0]
            )
            return jnp.sum(c * c)

        return np.asarray([square(q, k) for k in range(iterations + 1)])

    def check(s, m):
        assert s[1] < s[0]
        assert np.all(np.diff(s) <= 1e-12 * s[0]), s
        assert s[-1] <= m * 1e-12**2, s  # max |C| <= 1e-12 in every row

    cloth, state0 = pj.scenes.cloth(6, 6)
    cloth = cloth.resolved(3)
    length = float(cloth.constraints[1].length.min())
    m = _base.residual(cloth.constraints, state0.q).shape[0]
    rng = np.random.default_rng(3)
    for amplitude in (0.03, 0.3):
        noise = rng.normal(size=state0.q.shape) * amplitude * length
        check(squares(cloth, state0.q + jnp.asarray(noise), 11), m)

    n = 8
    ends = jnp.array([jnp.inf])
    rope = pj.Scene(
        jnp.concatenate([ends, jnp.ones(n - 1), ends]),
        [pj.Gravity([0.0, -9.81])],
        [pj.Rod(np.arange(n), np.arange(1, n + 1), 1.0)],
    ).resolved(2)
    for slack in (1e-3, 1e-2):
        x = np.linspace(0.0, n * (1 - slack), n + 1)
        y = np.r_[0.0, 1e-6 * rng.normal(size=n - 1), 0.0]
        check(squares(rope, jnp.asarray(np.stack([x, y], 1)), 6), n)


def test_loosened_cg_stops_early_and_direct_solvers_stay_exact():
    scene, state0 = pj.scenes.cloth(6, 6, multipliers=pj.CG())
    scene = scene.resolved(3)
    cg = scene.multipliers
    assert isinstance(cg, pj.CG)
    q = state0.q + 1e-3 * jnp.asarray(np.random.default_rng(1).normal(size=(36, 3)))
    w = scene.inverse_mass
    loose = cg.loosened(1e-2)
    assert loose.rtol == 1e-2 and not loose.refine

    @jax.jit
    def solves(q):
        # One compile for both solves (eagerly, each CG op compiles on its own).
        jac = pj.multipliers.linearize(scene.constraints, q, jnp.zeros_like(q))
        _, info = cg.solve(jac, w, jac.C)
        x, loose_info = loose.solve(jac, w, jac.C)
        residual = jac.mv(w[:, None] * jac.rmv(x)) - jac.C
        return info, loose_info, residual, jac.C

    info, loose_info, residual, b = solves(q)
    assert int(loose_info.iterations) < int(info.iterations)
    assert float(jnp.max(jnp.abs(residual))) <= 2e-2 * float(jnp.max(jnp.abs(b)))
    assert float(jnp.max(jnp.abs(residual))) > 1e-10  # it did stop early
    assert pj.Dense().loosened(0.1) == pj.Dense()
    assert cg.loosened(1e-20).rtol == cg.loosened(1e-20).atol == 1e-20


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
@pytest.mark.parametrize("m, starts", [(40, 0.15), (300, 0.0)])
def test_chain_preconditioner_solves_its_tridiagonal(dtype, m, starts):
    # The CG's chain preconditioner (recursive doubling, no LAPACK) against
    # NumPy's dense solve in float64: runs short enough for the written-out
    # levels (40 rows, many runs) and one run of 300 rows (the scanned levels),
    # nearly singular (the taut cloth's rows), in both dtypes.
    from particlejax.multipliers.cg import chain_factor, chain_solve

    rng = np.random.default_rng(3)
    lower = rng.normal(size=m)
    lower[0] = 0.0
    lower[rng.random(m) < starts] = 0.0
    up = np.concatenate([lower[1:], [0.0]])
    main = np.abs(lower) + np.abs(up) + 1e-3 * rng.random(m)
    T = np.diag(main) + np.diag(lower[1:], 1) + np.diag(lower[1:], -1)
    new = np.flatnonzero(np.concatenate([[True], lower[1:] == 0]))
    runs = int(np.diff(np.concatenate([new, [m]])).max())
    eps = float(jnp.finfo(dtype).eps)
    arr = lambda x: jnp.asarray(x, dtype)
    factor = jax.jit(chain_factor, static_argnums=3)(
        arr(lower), arr(main), arr(eps * main), runs
    )
    r = rng.normal(size=m)
    x = np.asarray(jax.jit(chain_solve)(factor, arr(r)), np.float64)
    assert x.dtype == np.float64 and factor.d.dtype == dtype
    want = np.linalg.solve(T, r)
    error = np.abs(x - want).max() / np.abs(want).max()
    assert error < (1e-9 if dtype == jnp.float64 else 3e-2), error


def test_cli_runs_the_rod_cloth_with_fast_projection_by_default():
    from particlejax import cli

    parse = lambda *words: cli.build_parser().parse_args(["run", *words])
    assert cli._pick_solver(parse("cloth")) == ("fast-projection", True)
    assert cli._pick_solver(parse("cloth", "--solver", "rk4")) == ("rk4", False)
    assert cli._pick_solver(parse("cloth", "-p", "links=springs")) == ("rk4", False)
    assert cli._pick_solver(parse("chain")) == ("rk4", False)
    # Sub-steps so that rho = (dt / k)^2 T / (m l) <= 0.4, T half the weight.
    for n, k in ((8, 2), (32, 11)):
        scene, _ = pj.scenes.cloth(n, n)
        solver = cli._large_step_solver(scene, 1 / 60)
        rho = (1 / 60) ** 2 * 0.5 * 9.81 * n * n * (n - 1)
        assert solver.substeps == k == int(np.ceil(np.sqrt(rho / 0.4)))
        assert solver.tol == pytest.approx(1e-3 / (n - 1))


# --- gradients -----------------------------------------------------------------

PARAMETERS = {
    "length": 0.9,
    "mass": 1.3,
    "g": 9.81,
    "ks": 30.0,
    "kd": 0.4,
}


def _spring_chain(p):
    """As pj.scenes.chain(3, length, g, mass) (released straight out sideways),
    with a damped spring from the pivot to the end; scene and state built
    together, so the length moves the initial state too."""
    mass = jnp.concatenate([jnp.array([jnp.inf]), jnp.full(3, p["mass"])])
    q0 = p["length"] * jnp.stack([jnp.arange(4.0), jnp.zeros(4)], axis=1)
    scene = pj.Scene(
        mass,
        [
            pj.Gravity(jnp.stack([0.0, -p["g"]])),
            pj.Springs([0], [3], 2.0 * p["length"], p["ks"], p["kd"]),
        ],
        [pj.Rod([0, 1, 2], [1, 2, 3], p["length"])],
    )
    return scene, pj.State(q0)


def _loss(p, solver):
    scene, state0 = _spring_chain(p)
    traj = pj.simulate(scene, state0, 0.5, 0.05, solver=solver)
    w = jnp.asarray(np.random.default_rng(0).normal(size=traj.q.shape))
    return jnp.sum(w * traj.q) + 0.1 * jnp.sum(w * traj.v)


@pytest.mark.parametrize(
    "solver", [pj.RATTLE(tol=1e-14), pj.RATTLE(tol=1e-14, substeps=2, solve_rtol=0.1)]
)
def test_rattle_gradients_match_central_differences(solver):
    p = {k: jnp.asarray(v) for k, v in PARAMETERS.items()}
    f = jax.jit(lambda p: _loss(p, solver))
    grad = jax.jit(jax.grad(lambda p: _loss(p, solver)))(p)
    for key, value in PARAMETERS.items():
        h = 1e-5 * max(1.0, abs(value))
        fd = (float(f({**p, key: p[key] + h})) - float(f({**p, key: p[key] - h}))) / (
            2 * h
        )
        assert abs(fd) > 1e-3, key
        assert float(grad[key]) == pytest.approx(fd, rel=1e-6), key


def test_fast_projection_gradient_raises_a_clear_error():
    p = {k: jnp.asarray(v) for k, v in PARAMETERS.items()}
    with pytest.raises(ValueError, match="FastProjection: gradients are not"):
        jax.grad(lambda p: _loss(p, pj.FastProjection()))(p)


def test_rattle_blow_up_is_reported_not_a_nan_gradient():
    # A step far beyond the chain's stability: the projection fails, simulate
    # says when, and with throw=False the gradient of the completed rows is finite.
    scene, state0 = pj.scenes.chain(4)
    traj = pj.simulate(scene, state0, 20.0, 1.0, solver=pj.RATTLE(), throw=False)
    assert int(traj.status.code) != OK

    def loss(length):
        scene, state0 = pj.scenes.chain(4, length=length)
        traj = pj.simulate(scene, state0, 20.0, 1.0, solver=pj.RATTLE(), throw=False)
        return jnp.sum(jnp.where(traj.valid[:, None, None], traj.q, 0.0))

    assert np.isfinite(float(jax.grad(loss)(1.0)))


if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-q", "-n", "0"]))
