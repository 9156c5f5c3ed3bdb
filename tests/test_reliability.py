"""Issue 18, items 6-10: degenerate blocks, a user's function that returns NaN or
complex values, bounds on the work asked for, gradients through a failed rollout,
and what a long-lived process compiles and caches."""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import particlejax as pj

G = 9.81


def _empty_blocks(d=2):
    return (
        pj.Rod([], [], 1.0),
        pj.Pin([], jnp.zeros((0, d))),
        pj.Implicit(lambda q: jnp.zeros((0,), q.dtype)),
    )


def _falling(constraints=(), forces=(), multipliers=None):
    """Two free particles under gravity, a spring between them."""
    kw = {} if multipliers is None else {"multipliers": multipliers}
    forces = (pj.Gravity([0.0, -G]), pj.Springs([0], [1], 1.0, 10.0), *forces)
    scene = pj.Scene(jnp.ones(2), forces, constraints, **kw)
    state = pj.State(
        jnp.array([[0.0, 0.0], [1.2, 0.0]]), jnp.array([[0.0, 1.0], [0, 0]])
    )
    return scene, state


# --- 6: empty blocks are a scene without them ------------------------------------


@pytest.mark.parametrize("name", sorted(pj.multipliers.solvers()))
def test_empty_constraint_blocks_are_no_constraint_with_every_solver(name):
    plain, state = _falling()
    scene, _ = _falling(_empty_blocks(), multipliers=pj.multipliers.solvers()[name]())
    np.testing.assert_array_equal(
        pj.acceleration(scene, 0.0, state), pj.acceleration(plain, 0.0, state)
    )
    lams = pj.constraint_multipliers(scene, 0.0, state)
    assert [x.shape for x in lams] == [(0,), (0, 2), (0,)]
    np.testing.assert_array_equal(pj.project(scene, state).q, state.q)
    assert float(pj.violation(scene, state)[0]) == 0.0


def test_empty_constraint_blocks_at_every_rollout_entry_point():
    plain, state = _falling()
    scene, _ = _falling(_empty_blocks())
    want = pj.simulate(plain, state, 0.02, 1e-2)
    np.testing.assert_array_equal(pj.simulate(scene, state, 0.02, 1e-2).q, want.q)
    batch = jax.tree.map(lambda x: jnp.stack([x, x]), state)
    np.testing.assert_array_equal(pj.ensemble(scene, batch, 0.02, 1e-2).q[1], want.q)
    # The position-level integrators: with nothing to project, a plain step (close
    # to RK4's over two short steps).
    for solver in (pj.RATTLE(), pj.FastProjection()):
        got = pj.simulate(scene, state, 0.02, 1e-2, solver=solver)
        assert bool(got.status.ok)
        np.testing.assert_allclose(got.q, want.q, atol=1e-3)


def test_empty_force_blocks_are_no_force():
    plain, state = _falling()
    scene, _ = _falling(forces=(pj.Springs([], [], 1.0, 5.0),))
    np.testing.assert_array_equal(
        pj.acceleration(scene, 0.0, state), pj.acceleration(plain, 0.0, state)
    )
    assert float(pj.energy(scene, state)) == float(pj.energy(plain, state))


# --- 7: a user's function that returns NaN or complex values is named ----------

_Q0 = jnp.array([[0.0, 0.0], [1.0, 0.0]])
_S0 = pj.State(_Q0, jnp.array([[1.0, 0.0], [1.0, 0.0]]))


@pytest.mark.parametrize(
    "blocks, said",
    [
        (
            dict(constraints=[pj.Implicit(lambda q: jnp.sqrt(q[1, 1:] - 1.0))]),
            r"constraints\[0\] \(Implicit\): Implicit.fn returned NaN at t = 0 for "
            "row 0",
        ),
        (
            dict(constraints=[pj.OnSurface([1], lambda x: jnp.log(x[1]))]),
            r"constraints\[0\] \(OnSurface\): OnSurface.phi returned inf at t = 0 "
            r"for element 0 \(particle 1\)",
        ),
        (
            dict(forces=[pj.Potential(lambda q: jnp.sum(jnp.sqrt(q[:, 1] - 1.0)))]),
            r"forces\[0\] \(Potential\): Potential.U returned NaN at t = 0: the "
            "force on particle 0",
        ),
        (
            dict(forces=[pj.Tether([1], lambda t: jnp.array([t, 0.0]) / t, 1.0)]),
            r"forces\[0\] \(Tether\): Tether.target returned NaN at t = 0: the "
            "force on particle 1",
        ),
    ],
)
def test_a_users_function_nonfinite_at_the_start_is_named(blocks, said):
    scene = pj.Scene(jnp.ones(2), **blocks)
    with pytest.raises(ValueError, match=f"state0: {said}"):
        pj.simulate(scene, _S0, 1.0, 0.1)


def _cplx(x):
    return jax.lax.complex(x, jnp.zeros_like(x))


@pytest.mark.parametrize(
    "make, name",
    [
        (lambda: pj.Implicit(lambda q: _cplx(q[1, 1:])), "Implicit.fn"),
        (lambda: pj.OnSurface([1], lambda x: _cplx(x[1])), "OnSurface.phi"),
        (lambda: pj.Potential(lambda q: _cplx(jnp.sum(q))), "Potential.U"),
        (lambda: pj.Tether([0], lambda t: _cplx(jnp.array([t, 0.0])), 1.0), "Tether"),
        (lambda: pj.Pin([0], lambda t: _cplx(jnp.array([t, 0.0]))), "Pin.at"),
    ],
)
def test_a_users_function_returning_complex_is_refused(make, name):
    with pytest.raises(ValueError, match=f"{name}.*returned complex values"):
        block = make()
        kind = "forces" if isinstance(block, pj.Force) else "constraints"
        pj.simulate(pj.Scene(jnp.ones(2), **{kind: [block]}), _S0, 1.0, 0.1)


def test_a_users_function_turning_nan_later_is_named():
    """U is NaN beyond x = 1.5; particle 1 moves along x at unit speed."""
    U = lambda q: jnp.sum(jnp.where(q[:, 0] > 1.5, jnp.sqrt(1.5 - q[:, 0]), 0.0))
    scene = pj.Scene(jnp.ones(2), [pj.Potential(U)])
    with pytest.raises(
        pj.SimulationError,
        match=r"at t = 0.5 .*forces\[0\] \(Potential\): Potential.U returned NaN",
    ):
        pj.simulate(scene, _S0, 1.0, 0.1)
    # A blow-up of the step itself blames no block.
    stiff = pj.Scene(jnp.ones(2), [pj.Springs([0], [1], 1.0, 1e6)])
    with pytest.raises(pj.SimulationError) as info:
        pj.simulate(stiff, pj.State(_Q0 * 1.1), 2.0, 0.1)
    assert "blow-up starts in a block" not in str(info.value)


# --- 8: the work asked for is bounded before anything compiles --------------------


def test_a_rollout_of_too_many_steps_is_refused():
    scene, state = _falling()
    for dt in (1e-300, 1e-10):
        with pytest.raises(ValueError, match=r"dt: the rollout asks for 1e\+\d+ steps"):
            pj.simulate(scene, state, 1.0, dt)
    adaptive = dict(
        solver=diffrax.Tsit5(),
        stepsize_controller=diffrax.PIDController(rtol=1e-6, atol=1e-6),
    )
    with pytest.raises(ValueError, match="saved rows .*save_every"):
        pj.simulate(scene, state, 1.0, 1e-300, **adaptive)


def test_saved_rows_beyond_the_memory_limit_are_refused(monkeypatch):
    """The limit is particlejax.integrate.MEMORY_LIMIT: 2 particles in 2D, float64,
    1001 rows of 2 n d + 1 = 9 numbers: 72 kB."""
    scene, state = _falling()
    monkeypatch.setattr(pj.integrate, "MEMORY_LIMIT", 50e3)
    with pytest.raises(ValueError, match=r"72.1 kB.*1001 saved rows.*save_every=k"):
        pj.simulate(scene, state, 1.0, 1e-3)
    assert pj.integrate.memory_limit() == 50e3
    monkeypatch.setattr(pj.integrate, "MEMORY_LIMIT", None)
    assert 0 < pj.integrate.memory_limit() < 2**60


def test_an_nbody_pass_beyond_the_memory_limit_is_refused(monkeypatch):
    """30,000 bodies: the pair arrays alone are n^2 ((d + 3) 8 + 1) bytes = 37 GB."""
    monkeypatch.setattr(pj.integrate, "MEMORY_LIMIT", 16e9)
    n = 30_000
    scene = pj.Scene(jnp.ones(n), [pj.NBodyGravity()])
    q = jnp.asarray(np.random.default_rng(0).normal(size=(n, 2)))
    with pytest.raises(ValueError, match=r"scene: .*pair arrays 36.\d GB.*split"):
        pj.simulate(scene, pj.State(q), 0.01, 1e-3)


# --- 9: no silent zero gradient through a failed rollout --------------------------


def _stiff_loss(ks, loss):
    """A spring of ks = 1e9 between two unit masses: RK4 at dt = 1e-2 blows up."""
    scene = pj.Scene(jnp.ones(2), [pj.Springs([0], [1], 1.0, ks)])
    state = pj.State(jnp.array([[0.0, 0.0], [1.001, 0.0]]))
    traj = pj.simulate(scene, state, 0.2, 1e-2, throw=False)
    return loss(traj, jnp.zeros_like(traj.q).at[:, 1, 0].set(1.0))


def test_the_loss_helper_gives_the_gradient_of_the_rows_before_a_failure():
    ks = jnp.asarray(1e9)
    plain = lambda traj, obs: jnp.mean((traj.q - obs) ** 2)
    assert not np.isfinite(float(_stiff_loss(ks, plain)))  # inf rows: inf
    value, grad = jax.value_and_grad(_stiff_loss)(ks, pj.trajectory_loss)
    assert np.isfinite(float(value)) and np.isfinite(float(grad))
    # Against central differences (a nudge that keeps the same rows valid).
    h = 1e9 * 1e-6
    up = _stiff_loss(ks + h, pj.trajectory_loss)
    down = _stiff_loss(ks - h, pj.trajectory_loss)
    fd = (float(up) - float(down)) / (2 * h)
    assert float(grad) != 0.0
    np.testing.assert_allclose(float(grad), fd, rtol=1e-4)


def test_the_loss_helper_masks_after_the_first_bad_row_and_missing_data():
    q = jnp.ones((4, 1, 2)).at[2].set(jnp.inf)  # row 3 finite again: not kept
    traj = pj.Trajectory(jnp.arange(4.0), q, jnp.zeros_like(q))
    obs = jnp.zeros_like(q).at[1, 0, 0].set(jnp.nan)
    assert float(pj.trajectory_loss(traj, obs)) == 1.0  # 3 entries of rows 0, 1
    none = pj.Trajectory(jnp.arange(4.0), q.at[0].set(jnp.nan), jnp.zeros_like(q))
    assert np.isnan(float(pj.trajectory_loss(none, obs)))
    with pytest.raises(ValueError, match="observed: positions of shape"):
        pj.trajectory_loss(traj, obs[:2])


def test_fit_never_converges_on_a_comparison_with_a_blown_up_loss():
    """pj.fit's stopping rule: a previous loss of inf (a blown-up rollout) and a
    finite one now are not "within rtol" (|inf - x| <= rtol inf held)."""
    from particlejax.fit._methods import _stopped

    assert _stopped([np.inf], 1.0, 0.5, 1.0, 1e-6, 1e-8) == "steps"
    assert _stopped([1.0], np.inf, 0.0, 1.0, 1e-6, 1e-8) == "steps"
    assert _stopped([1.0], 1.0, 0.5, 1.0, 1e-6, 1e-8) == "rtol"


# --- 10: what a scene of a new shape compiles, and clearing it -------------------


def _compilations(fn):
    """(fn(), the number of XLA compilations it ran)."""
    count = []

    def listener(event, duration, **kwargs):
        if event == "/jax/core/compile/backend_compile_duration":
            count.append(event)

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        out = fn()
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
    return out, len(count)


def _rope(n):
    """n particles in a row, the first pinned, rods between neighbours; NumPy in."""
    q = np.stack([np.arange(n, dtype=float), np.zeros(n)], axis=1)
    scene = pj.Scene(
        np.ones(n),
        [pj.Gravity(np.array([0.0, -G]))],
        [pj.Pin([0], q[:1]), pj.Rod(np.arange(n - 1), np.arange(1, n), 1.0)],
    )
    return scene, pj.State(q)


def test_a_scene_of_a_new_shape_compiles_its_check_and_its_rollout_only():
    from particlejax import integrate
    from particlejax.multipliers import structure

    pj.simulate(*_rope(3), 0.02, 1e-2)  # the first scene: a process's first calls
    (scene, state), built = _compilations(lambda: _rope(4))
    _, ran = _compilations(lambda: pj.simulate(scene, state, 0.02, 1e-2))
    assert (built, ran) == (0, 2)  # the start-state check and the rollout
    assert integrate._rollout._cached._cache_size() >= 2 and structure._cache
    pj.clear_caches()
    assert integrate._rollout._cached._cache_size() == 0 and not structure._cache
