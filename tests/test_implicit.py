"""pj.LinearlyImplicitEuler: the Baraff-Witkin step against the closed form of
backward Euler on a damped stiff spring (one Newton step is exact on a linear
force), its order against the spring's exact motion, stable where RK4 blows up,
pins held exactly, other constraints projected, gradients against central
finite differences, and the rollout features (throw=False, save_every,
ensemble, float32, the CLI) working unchanged. float64 unless said.
"""

import functools
import math
import sys
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jaxpr_walk import primitives

import particlejax as pj
from particlejax.state import OK, SOLVER_FAILED

KS, KD, STRETCH = 1e4, 2.0, 0.01  # w0 = 100, zeta = 0.01


def spring_x(solver, dt, steps, ks=KS, kd=KD):
    """The spring scene's moving particle, x - rest along the axis, shape (steps+1,)."""
    scene, s0 = pj.scenes.spring(ks=ks, kd=kd, stretch=STRETCH)
    traj = pj.simulate(scene, s0, steps * dt, dt, solver=solver)
    return np.asarray(traj.q[:, 1, 0]) - 1.0


def backward_euler(dt, steps, ks=KS, kd=KD):
    """Backward Euler's iterates of x'' = -ks x - kd x' (m = 1): (I - dt A)^-k y0."""
    A = np.array([[0.0, 1.0], [-ks, -kd]])
    step = np.linalg.inv(np.eye(2) - dt * A)
    y, out = np.array([STRETCH, 0.0]), []
    for _ in range(steps + 1):
        out.append(y[0])
        y = step @ y
    return np.array(out)


def exact(t, ks=KS, kd=KD):
    """The damped oscillator from x = STRETCH at rest, underdamped (closed form)."""
    w0, zeta = math.sqrt(ks), kd / (2 * math.sqrt(ks))
    wd = w0 * math.sqrt(1 - zeta**2)
    decay = np.exp(-zeta * w0 * t)
    return STRETCH * decay * (np.cos(wd * t) + zeta * w0 / wd * np.sin(wd * t))


@pytest.mark.parametrize("w_dt", [0.5, 100.0])
def test_one_newton_step_is_backward_euler_on_a_linear_spring(w_dt):
    dt = w_dt / math.sqrt(KS)
    x = spring_x(pj.LinearlyImplicitEuler(rtol=1e-14), dt, 40)
    np.testing.assert_allclose(x, backward_euler(dt, 40), rtol=0, atol=1e-13)


def test_stable_at_w_dt_100_where_rk4_blows_up():
    dt = 100.0 / math.sqrt(KS)
    scene, s0 = pj.scenes.spring(ks=KS, kd=KD, stretch=STRETCH)
    rk4 = pj.simulate(scene, s0, 200 * dt, dt, throw=False)
    assert int(rk4.status.code) != OK
    x = spring_x(pj.LinearlyImplicitEuler(), dt, 200)
    assert np.all(np.isfinite(x))
    # Amplification 1 / |1 - i w dt| < 1 a step: it decays, never grows.
    assert np.all(np.abs(x[1:]) <= STRETCH)
    assert abs(x[-1]) < 1e-6 * STRETCH


def test_first_order_against_the_exact_motion():
    # w = 10 over 0.8 periods, w dt = 0.04 to 0.01: the asymptotic range.
    ks, kd, t1 = 100.0, 0.2, 0.5
    dts = np.array([4e-3, 2e-3, 1e-3])
    errors = []
    for dt in dts:
        steps = round(t1 / dt)
        x = spring_x(pj.LinearlyImplicitEuler(rtol=1e-14), dt, steps, ks, kd)
        t = dt * np.arange(steps + 1)
        errors.append(np.max(np.abs(x - exact(t, ks, kd))))
    slope = np.polyfit(np.log(dts), np.log(errors), 1)[0]
    assert 0.9 <= slope <= 1.15, (slope, errors)


def stiff_cloth(rows=4, cols=4, ks=1e5):
    return pj.scenes.cloth(rows, cols, links="springs", ks=ks)


def test_spring_cloth_at_frame_rate_pins_exact_where_rk4_blows_up():
    scene, s0 = stiff_cloth()
    dt = 1 / 60
    rk4 = pj.simulate(scene, s0, 0.5, dt, throw=False)
    assert int(rk4.status.code) != OK
    traj = pj.simulate(scene, s0, 2.0, dt, solver=pj.LinearlyImplicitEuler())
    pins = np.array([0, 3])
    # Not a bit moved: the pinned particles' dv is 0 in the solve.
    assert np.array_equal(
        np.asarray(traj.q[:, pins]), np.broadcast_to(s0.q[pins], (121, 2, 3))
    )
    assert np.all(np.asarray(traj.v[:, pins]) == 0)
    springs = scene.forces[1]
    length = jnp.linalg.norm(traj.q[:, springs.i] - traj.q[:, springs.j], axis=-1)
    assert float(jnp.max(jnp.abs(length / springs.rest - 1))) < 1e-2
    assert float(jnp.max(jnp.abs(traj.q - s0.q))) > 0.5  # it swung down


def test_jelly_at_frame_rate():
    scene, s0 = pj.scenes.jelly()
    traj = pj.simulate(scene, s0, 3.0, 1 / 60, solver=pj.LinearlyImplicitEuler())
    # It fell, hit the floor and stays above it (a penetration under 5 cm).
    assert float(jnp.min(traj.q[:, :, 1])) > -0.05
    assert float(jnp.max(jnp.abs(traj.v[-1]))) < 1.0


def test_rods_are_projected_to_tol_every_step():
    scene, s0 = pj.scenes.cloth(5, 5)
    tol = 1e-10
    traj = pj.simulate(scene, s0, 1.0, 1 / 60, solver=pj.LinearlyImplicitEuler(tol=tol))
    c, cdot = pj.violation(scene, traj)
    assert float(jnp.max(c)) <= tol
    assert float(jnp.max(cdot)) <= 1e-8


def test_full_jacobian_with_gmres_agrees_where_both_are_exact():
    # An undamped spring that turns as it swings (w dt = 5, stretched all
    # along): the potential path's Hessian keeps the springs' geometric part
    # where they are stretched, so it is the whole Jacobian of the forces, and
    # CG's step is the exact first Newton step that GMRES takes on
    # jax.linearize's Jacobian.
    # (With the Gauss-Newton part alone the two differ by 0.35 m after one step:
    # the spring stretched by 12% as it turned.)
    scene, s0 = pj.scenes.spring(ks=KS, stretch=0.1)
    s0 = pj.State(s0.q, jnp.array([[0.0, 0.0], [0.0, 10.0]]))
    x = {}
    for jacobian in ("potential", "full"):
        solver = pj.LinearlyImplicitEuler(jacobian=jacobian, rtol=1e-13)
        x[jacobian] = np.asarray(pj.simulate(scene, s0, 0.25, 0.05, solver=solver).q)
    assert np.all(np.linalg.norm(x["full"][:, 1], axis=-1) > 1.0)  # stretched
    np.testing.assert_allclose(x["potential"], x["full"], rtol=0, atol=1e-12)


def test_newton_steps_converge_to_backward_euler():
    # One step of a stretched spring turning fast (w dt = 5) against backward
    # Euler's equation m (v1 - v0) = h f(q0 + h v1) solved by scipy's root (lm),
    # with the spring force written out here: the Newton steps close in on it.
    from scipy.optimize import root

    h, ks = 0.05, KS
    scene, s0 = pj.scenes.spring(ks=ks, stretch=0.1)
    v0 = np.array([0.0, 10.0])
    q0 = np.asarray(s0.q[1])

    def residual(v1):
        x = q0 + h * v1
        r = np.linalg.norm(x)
        return (v1 - v0) - h * (-ks * (r - 1.0) * x / r)

    exact = root(residual, v0, method="lm", tol=1e-14).x
    assert np.max(np.abs(residual(exact))) < 1e-10
    s0 = pj.State(s0.q, jnp.array([[0.0, 0.0], v0]))
    errors = []
    for steps in (1, 2, 8):
        solver = pj.LinearlyImplicitEuler(newton_steps=steps)
        v1 = np.asarray(pj.simulate(scene, s0, h, h, solver=solver).v[-1, 1])
        errors.append(float(np.max(np.abs(v1 - exact))))
    assert errors[0] > 1.0  # one linearised step is far off at w dt = 5
    assert errors[1] < errors[0] / 2, errors
    assert errors[2] < 1e-9, errors


def test_spring_cloth_at_frame_rate_stretches_no_more_than_rk4_at_fine_steps():
    # RK4 at 1/80 of a frame (well inside its limit) is the reference. Without
    # the springs' geometric stiffness the frame-rate step stretched this cloth
    # to 4.9e-3 against RK4's 1.1e-3 (and the 32x32 cloth by 300%).
    scene, s0 = stiff_cloth()
    springs = scene.forces[1]

    def strain(q):
        length = jnp.linalg.norm(q[:, springs.i] - q[:, springs.j], axis=-1)
        return float(jnp.max(jnp.abs(length / springs.rest - 1)))

    dt = 1 / 60
    reference = pj.simulate(scene, s0, 2.0, dt / 80, save_every=80)
    traj = pj.simulate(scene, s0, 2.0, dt, solver=pj.LinearlyImplicitEuler())
    assert strain(traj.q) <= 2 * strain(reference.q)


@pytest.mark.parametrize("name", ["cloth", "jelly"])
def test_direct_solve_agrees_with_cg(name):
    # The assembled matrix (coloured probing of the autodiff product) and its
    # block Cholesky against CG at a tight tolerance on the same matrix-free
    # product: a pinned 3-D spring cloth, and the 2-D jelly with its floor.
    if name == "cloth":
        scene, s0 = stiff_cloth(5, 5, ks=1e4)
    else:
        scene, s0 = pj.scenes.jelly()
    direct = pj.LinearlyImplicitEuler(linear_solve="direct")
    cg = pj.LinearlyImplicitEuler(linear_solve="iterative", rtol=1e-12)
    a = pj.simulate(scene, s0, 1.0, 1 / 60, solver=direct)
    b = pj.simulate(scene, s0, 1.0, 1 / 60, solver=cg)
    assert float(jnp.max(jnp.abs(a.q - s0.q))) > 0.1  # it moved
    np.testing.assert_allclose(a.q, b.q, rtol=0, atol=1e-9)
    # Under pj.ensemble (vmap over start states) too.
    nudged = pj.State(s0.q, s0.v.at[-1, 1].set(0.5))
    states = jax.tree.map(lambda *x: jnp.stack(x), s0, nudged)
    batch = pj.ensemble(scene, states, 1.0, 1 / 60, solver=direct)
    np.testing.assert_allclose(batch.q[0], a.q, rtol=0, atol=1e-12)
    alone = pj.simulate(scene, nudged, 1.0, 1 / 60, solver=direct)
    np.testing.assert_allclose(batch.q[1], alone.q, rtol=0, atol=1e-12)


def test_the_direct_solve_is_the_default_where_the_couplings_are_known():
    scene, s0 = stiff_cloth()
    resolved = scene.resolved(3)
    assert pj.LinearlyImplicitEuler().prepared(resolved, s0).assembly is not None
    # CG's options asked for, or a force of unknown coupling: CG.
    solver = pj.LinearlyImplicitEuler(rtol=1e-6)
    assert solver.prepared(resolved, s0).assembly is None
    bowl = pj.Potential(lambda q: 0.5 * jnp.sum(q**2))
    other = pj.Scene(scene.mass, [*scene.forces, bowl], scene.constraints)
    assert pj.LinearlyImplicitEuler().prepared(other, s0).assembly is None
    with pytest.raises(ValueError, match="linear_solve='direct'.*Potential"):
        pj.simulate(
            other, s0, 0.1, 0.05, solver=pj.LinearlyImplicitEuler(linear_solve="direct")
        )


class Swirl(pj.Force):
    """A non-conservative force, F = c (-y, x): no potential, so the default is
    the full Jacobian (GMRES)."""

    c: jax.Array

    def force(self, t, q, v, mass):
        return self.c * jnp.stack([-q[:, 1], q[:, 0]], axis=-1)


def test_a_force_without_a_potential_takes_the_full_jacobian():
    from particlejax.integrators.implicit import _default_jacobian

    scene, s0 = pj.scenes.spring(ks=100.0)
    assert _default_jacobian(scene, s0.q) == "potential"
    swirl = pj.Scene(scene.mass, [*scene.forces, Swirl(jnp.asarray(3.0))])
    assert _default_jacobian(swirl, s0.q) == "full"
    traj = pj.simulate(swirl, s0, 1.0, 0.05, solver=pj.LinearlyImplicitEuler())
    assert bool(traj.status.ok)


def test_a_linear_solve_that_does_not_converge_is_a_solver_failure():
    scene, s0 = stiff_cloth()
    solver = pj.LinearlyImplicitEuler(max_steps=2)
    traj = pj.simulate(scene, s0, 0.5, 1 / 60, solver=solver, throw=False)
    assert int(traj.status.code) == SOLVER_FAILED
    with pytest.raises(pj.SimulationError, match="t = "):
        pj.simulate(scene, s0, 0.5, 1 / 60, solver=solver)


def test_save_every_ensemble_and_float32():
    scene, s0 = stiff_cloth(3, 3, ks=1e4)
    solver = pj.LinearlyImplicitEuler(rtol=1e-13)
    every = pj.simulate(scene, s0, 0.5, 0.05, solver=solver)
    fifth = pj.simulate(scene, s0, 0.5, 0.05, solver=solver, save_every=5)
    np.testing.assert_allclose(fifth.q, every.q[::5], rtol=0, atol=1e-12)
    nudged = pj.State(s0.q, s0.v.at[4, 1].set(0.5))
    states = jax.tree.map(lambda *x: jnp.stack(x), s0, nudged)
    batch = pj.ensemble(scene, states, 0.5, 0.05, solver=solver)
    np.testing.assert_allclose(batch.q[0], every.q, rtol=0, atol=1e-10)
    with jax.enable_x64(False):
        scene, s0 = stiff_cloth(3, 3, ks=1e4)
        for linear_solve, atol in (("direct", 1e-4), ("iterative", 2e-2)):
            solver = pj.LinearlyImplicitEuler(linear_solve=linear_solve)
            traj = pj.simulate(scene, s0, 0.5, 0.05, solver=solver)
            assert traj.q.dtype == jnp.float32
            # The float32 CG stops at rtol 3.4e-4 (eps**0.5) a step: centimetres
            # after 10 stiff steps of a motion of 0.25 m, not a different motion;
            # the refined block Cholesky is exact to float32's rounding.
            np.testing.assert_allclose(traj.q, every.q, atol=atol)


def test_driven_constraints_are_refused():
    scene, s0 = pj.scenes.hoop()
    with pytest.raises(ValueError, match="driven"):
        pj.simulate(scene, s0, 0.1, 0.01, solver=pj.LinearlyImplicitEuler())


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(jacobian="exact"),
        dict(linear_solve="lu"),
        dict(linear_solve="direct", rtol=1e-6),
        dict(newton_steps=0),
        dict(rtol=-1.0),
        dict(max_steps=0),
        dict(tol=0.0),
    ],
)
def test_bad_options_are_refused(kwargs):
    with pytest.raises(ValueError, match="LinearlyImplicitEuler"):
        pj.LinearlyImplicitEuler(**kwargs)


PARAMETERS = {"ks": 60.0, "kd": 0.3, "rest": 1.1, "mass": 0.7, "g": 9.81}


def _loss(p, linear_solve="iterative", newton_steps=1):
    """A 3 x 3 spring cloth hung by two pinned corners, built from p (rest scales
    every rest length, so the start is stretched or slack), over 0.5 s."""
    x, z = np.meshgrid(np.arange(3.0), np.arange(3.0))
    q0 = jnp.asarray(np.stack([x.ravel(), np.zeros(9), z.ravel()], axis=-1))
    from particlejax.scenes import grid_edges

    i, j = grid_edges(3, 3, diagonals=True)
    rest = p["rest"] * jnp.linalg.norm(q0[i] - q0[j], axis=-1)
    scene = pj.Scene(
        jnp.full(9, p["mass"]),
        [
            pj.Gravity(jnp.stack([0.0, -p["g"], 0.0])),
            pj.Springs(i, j, rest, p["ks"], p["kd"]),
        ],
        [pj.Pin([0, 2], q0[np.array([0, 2])])],
    )
    rtol = 1e-14 if linear_solve == "iterative" else None
    solver = pj.LinearlyImplicitEuler(
        linear_solve=linear_solve, rtol=rtol, newton_steps=newton_steps
    )
    traj = pj.simulate(scene, pj.State(q0), 0.5, 0.05, solver=solver)
    w = jnp.asarray(np.random.default_rng(0).normal(size=traj.q.shape))
    return jnp.sum(w * traj.q) + 0.1 * jnp.sum(w * traj.v)


@pytest.mark.parametrize(
    "linear_solve, newton_steps", [("direct", 1), ("iterative", 1), ("direct", 2)]
)
def test_gradients_match_central_differences(linear_solve, newton_steps):
    p = {k: jnp.asarray(v) for k, v in PARAMETERS.items()}
    loss = functools.partial(
        _loss, linear_solve=linear_solve, newton_steps=newton_steps
    )
    f = jax.jit(loss)
    grad = jax.jit(jax.grad(loss))(p)
    for key, value in PARAMETERS.items():
        h = 1e-5 * max(1.0, abs(value))
        fd = (float(f({**p, key: p[key] + h})) - float(f({**p, key: p[key] - h}))) / (
            2 * h
        )
        assert abs(fd) > 1e-3, key
        assert float(grad[key]) == pytest.approx(fd, rel=1e-6), key


def test_the_direct_solve_is_differentiated_implicitly():
    # The adjoint of A u = b is A^T w = du's cotangent, by the same factorisation
    # (A symmetric), and dA's part through the matrix-free product: the gradient's
    # program factorises as often as the forward and its recomputation do (two
    # inverses a factorisation here), with no triangular solves from
    # differentiating the block Cholesky itself (10 against 4 before).
    scene, s0 = pj.scenes.cloth(3, 3, links="springs", ks=1e4)

    def loss(g):
        scene_g = eqx.tree_at(lambda s: s.forces[0].g, scene, g * scene.forces[0].g)
        traj = pj.simulate(scene_g, s0, 0.1, 0.05, solver=pj.LinearlyImplicitEuler())
        return jnp.sum(traj.q)

    forward = primitives(jax.make_jaxpr(loss)(1.0).jaxpr)
    reverse = primitives(jax.make_jaxpr(jax.grad(loss))(1.0).jaxpr)
    assert forward["triangular_solve"] == 2
    assert reverse["triangular_solve"] == 2 * forward["triangular_solve"]
    assert reverse["cholesky"] == 2 * forward["cholesky"]


def test_fit_takes_the_direct_solve_and_recovers_ks(monkeypatch):
    # pj.fit's scene is traced, so the step cannot find its couplings there: the
    # fit prepares the solver on the concrete scene first. Truth known: the
    # rollout at ks = 1e4 with the same step and dt (one spring, w dt = 1).
    from particlejax.integrators import _assembled

    traced = []
    solve = _assembled.solve
    monkeypatch.setattr(_assembled, "solve", lambda *a: traced.append(1) or solve(*a))
    solver = pj.LinearlyImplicitEuler()
    truth, s0 = pj.scenes.spring(ks=1e4, kd=2.0, stretch=0.05)
    observed = pj.simulate(truth, s0, 0.3, 0.01, solver=solver)
    traced.clear()
    guess, _ = pj.scenes.spring(ks=1.5e4, kd=2.0, stretch=0.05)
    result = pj.fit(
        guess,
        observed,
        lambda s: s.forces[0].ks,
        state0=s0,
        solver=solver,
        dt=0.01,
        steps=30,
        progress=False,
    )
    assert traced, "the fit's rollouts solved iteratively"
    assert float(result.scene.forces[0].ks[0]) == pytest.approx(1e4, rel=1e-6)


def test_gradient_through_a_rod_projection_raises_a_clear_error():
    def loss(g):
        scene, s0 = pj.scenes.chain(2, g=g)
        traj = pj.simulate(scene, s0, 0.1, 0.05, solver=pj.LinearlyImplicitEuler())
        return jnp.sum(traj.q)

    with pytest.raises(ValueError, match="gradients are not available"):
        jax.grad(loss)(9.81)


def test_the_cli_runs_it():
    from particlejax import cli

    args = ["run", "jelly", "--t1", "0.5", "--dt", str(1 / 60)]
    assert cli.main([*args, "--solver", "linearly-implicit"]) == 0


if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-q", "-n", "0"]))


def test_float32_iterative_stall_says_what_to_try():
    """A stiff spring cloth in float32 through the iterative solve stalls above
    its rtol at the first step (the solve's accuracy floor is about cond * eps):
    the error names the time and says what to try, eagerly and under jax.jit,
    where a scene passed in as an argument takes the iterative solve by default."""
    with jax.enable_x64(False):
        scene, s0 = pj.scenes.cloth(16, 16, links="springs", ks=1e5)
        solver = pj.LinearlyImplicitEuler(linear_solve="iterative")
        with pytest.raises(
            pj.SimulationError, match=r"(?s)t = 0\.0166667.*float32.*direct solve"
        ):
            pj.simulate(scene, s0, 1 / 30, 1 / 60, solver=solver)
        run = jax.jit(
            lambda sc: (
                pj.simulate(sc, s0, 1 / 30, 1 / 60, solver=pj.LinearlyImplicitEuler()).q
            )
        )
        # (It warns of the traced scene too, once a process.)
        with (
            warnings.catch_warnings(),
            pytest.raises(
                Exception, match=r"(?s)LinearlyImplicitEuler.*float32.*direct solve"
            ),
        ):
            warnings.simplefilter("ignore", UserWarning)
            run(scene)
