"""The multiplier system and its two solvers (float64)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from extra_solver import solver_matrix

import particlejax as pj


def cloth(rows, cols, solver):
    """A rows x cols grid of unit masses joined by rods, top corners pinned closer
    than the cloth is wide, so the top row sags (a taut straight row is singular).
    The grid is off the manifold; `pj.project` puts it on."""
    idx = np.arange(rows * cols).reshape(rows, cols)
    i = np.concatenate([idx[:, :-1].ravel(), idx[:-1, :].ravel()])
    j = np.concatenate([idx[:, 1:].ravel(), idx[1:, :].ravel()])
    x, y = np.meshgrid(np.arange(cols, dtype=float), -np.arange(rows, dtype=float))
    q = jnp.asarray(np.stack([x.ravel(), y.ravel()], 1) * 0.1)
    corners = np.array([idx[0, 0], idx[0, -1]])
    pins = q[corners] * jnp.array([0.8, 1.0])
    scene = pj.Scene(
        jnp.ones(rows * cols),
        [pj.Gravity([0.0, -9.81])],
        [pj.Rod(i, j, 0.1), pj.Pin(corners, pins)],
        multipliers=solver,
    )
    return scene, q


def test_dense_and_cg_agree_on_a_10x10_cloth():
    scene, q = cloth(10, 10, pj.Dense())
    rng = np.random.default_rng(1)
    # Crumpled a little, so no row of rods is taut and straight (that case is
    # singular with no exact answer; see test_taut_row_...).
    q = q + 0.02 * jnp.asarray(rng.normal(size=q.shape))
    state = pj.project(scene, pj.State(q, jnp.asarray(rng.normal(size=q.shape))))
    a_dense = pj.acceleration(scene, 0.0, state)
    a_cg = pj.acceleration(
        eqx_replace_solver(scene, pj.CG(rtol=1e-13, atol=1e-13)), 0.0, state
    )
    assert float(jnp.max(jnp.abs(a_dense))) > 1.0  # a real test: large accelerations
    np.testing.assert_allclose(a_cg, a_dense, atol=1e-10)


def eqx_replace_solver(scene, solver):
    import equinox as eqx

    return eqx.tree_at(lambda s: s.multipliers, scene, solver)


def test_constraint_force_keeps_acceleration_on_the_manifold():
    # The scene has the default Baumgarte feedback, so the multiplier system asks
    # for J a + Jdot v = -ks C - kd Cdot. On the manifold (C = 0, Cdot = J v = 0
    # after pj.project) the feedback terms vanish and J a + Jdot v = 0.
    scene, q = cloth(3, 4, pj.Dense())
    rng = np.random.default_rng(2)
    q = q + 0.02 * jnp.asarray(rng.normal(size=q.shape))
    state = pj.project(scene, pj.State(q, jnp.asarray(rng.normal(size=q.shape))))
    a = pj.acceleration(scene, 0.0, state)
    jac = pj.multipliers.linearize(scene.constraints, state.q, state.v)
    fb = scene.feedback
    assert float(fb.ks) > 0 and float(fb.kd) > 0  # feedback is on
    np.testing.assert_allclose(jac.C, 0.0, atol=1e-10)
    np.testing.assert_allclose(jac.Cdot, 0.0, atol=1e-10)
    np.testing.assert_allclose(
        jac.mv(a) + jac.jdotv, -fb.ks * jac.C - fb.kd * jac.Cdot, atol=1e-9
    )
    np.testing.assert_allclose(jac.mv(a) + jac.jdotv, 0.0, atol=1e-6)


@pytest.mark.parametrize("solver", solver_matrix())
def test_redundant_rigid_triangle_gives_the_exact_free_fall(solver):
    # A rigid triangle with every rod doubled: J W J^T is singular. Under gravity
    # alone the constraint forces are zero and every particle falls at g.
    q = jnp.array([[0.0, 0.0], [1.0, 0.0], [0.5, 0.8]])
    lengths = jnp.linalg.norm(q[jnp.array([0, 1, 2])] - q[jnp.array([1, 2, 0])], axis=1)
    rods = pj.Rod(
        [0, 1, 2, 0, 1, 2], [1, 2, 0, 1, 2, 0], jnp.concatenate([lengths, lengths])
    )
    scene = pj.Scene(
        jnp.array([1.0, 2.0, 3.0]),
        [pj.Gravity([0.0, -9.81])],
        [rods],
        multipliers=solver,
    )
    a = pj.acceleration(scene, 0.0, pj.State(q))
    np.testing.assert_allclose(a, jnp.tile(jnp.array([0.0, -9.81]), (3, 1)), atol=1e-9)


@pytest.mark.parametrize("solver", solver_matrix())
def test_redundant_spinning_triangle_keeps_its_centripetal_forces(solver):
    q = jnp.array([[1.0, 0.0], [-0.5, np.sqrt(3) / 2], [-0.5, -np.sqrt(3) / 2]])
    omega = 2.0
    v = omega * jnp.stack([-q[:, 1], q[:, 0]], 1)
    side = float(np.sqrt(3))
    single = pj.Scene(
        jnp.ones(3), [], [pj.Rod([0, 1, 2], [1, 2, 0], side)], multipliers=solver
    )
    double = pj.Scene(
        jnp.ones(3), [], [pj.Rod([0, 1, 2, 2], [1, 2, 0, 0], side)], multipliers=solver
    )
    a1 = pj.acceleration(single, 0.0, pj.State(q, v))
    a2 = pj.acceleration(double, 0.0, pj.State(q, v))
    np.testing.assert_allclose(a1, -(omega**2) * q, atol=1e-9)  # uniform rotation
    np.testing.assert_allclose(a2, a1, atol=1e-9)


def test_rod_between_immovable_particles_is_harmless():
    scene = pj.Scene(
        jnp.array([jnp.inf, jnp.inf, 1.0]),
        [pj.Gravity([0.0, -9.81])],
        [pj.Rod([0, 1], [1, 2], 1.0)],
    )
    q = jnp.array([[0.0, 0.0], [1.0, 0.0], [1.0, -1.0]])
    a = pj.acceleration(scene, 0.0, pj.State(q))
    np.testing.assert_allclose(a, 0.0, atol=1e-12)  # bob hangs straight down, at rest


@pytest.mark.parametrize("solver", solver_matrix())
def test_taut_row_under_transverse_load_gives_least_squares_accelerations(solver):
    # Three rods in a straight row between two pins, gravity across it: J W J^T is
    # singular and b is not in its range (the tension would be infinite). The
    # least-squares answer: the middle particles fall freely at first order, the
    # pinned ends stay.
    q = jnp.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0]])
    scene = pj.Scene(
        jnp.ones(4),
        [pj.Gravity([0.0, -9.81])],
        [pj.Rod([0, 1, 2], [1, 2, 3], 1.0), pj.Pin([0, 3], q[jnp.array([0, 3])])],
        multipliers=solver,
    )
    a = pj.acceleration(scene, 0.0, pj.State(q))
    assert np.all(np.isfinite(a))
    np.testing.assert_allclose(a[jnp.array([0, 3])], 0.0, atol=1e-6)
    np.testing.assert_allclose(
        a[jnp.array([1, 2])], jnp.array([[0.0, -9.81]] * 2), atol=1e-6
    )


@pytest.mark.parametrize(
    "sparse, distinct", [(True, 1), (False, 3)], ids=["sparse", "matrix-free"]
)
def test_cg_reports_iterations(sparse, distinct):
    """Info counts the iterations of CG's two solves (the answer and one
    refinement). Reference: in exact arithmetic preconditioned CG ends within as
    many iterations as the preconditioned A has distinct eigenvalues, and lineax
    takes one more to see the step vanish, so at most 2 (distinct + 1) in all. On
    a 3-rod rope (well conditioned, so round-off does not stretch it) A is 3 x 3:
    3 distinct eigenvalues under Jacobi, 1 under the sparse path's tridiagonal
    preconditioner, which is exact for a rope."""
    q = jnp.array([[0.0, 0.0], [1.0, 0.3], [1.6, 1.1], [2.5, 0.9]])
    rope = pj.Rod([0, 1, 2], [1, 2, 3], jnp.linalg.norm(q[1:] - q[:-1], axis=1))
    scene = pj.Scene(
        jnp.array([1.0, 2.0, 3.0, 4.0]),
        [pj.Gravity([0.0, -9.81])],
        [rope],
        multipliers=pj.CG(sparse=sparse),
    )
    v = jnp.asarray(np.random.default_rng(3).normal(size=q.shape))
    state = pj.project(scene, pj.State(q, v))
    info = pj.solve_info(scene, 0.0, state)
    assert bool(info.converged)
    assert 2 <= int(info.iterations) <= 2 * (distinct + 1)
    np.testing.assert_allclose(
        pj.acceleration(scene, 0.0, state),
        pj.acceleration(eqx_replace_solver(scene, pj.Dense()), 0.0, state),
        rtol=1e-9,
        atol=1e-9,
    )


@pytest.mark.parametrize("sparse", [True, False], ids=["sparse", "matrix-free"])
def test_cg_reports_a_capped_solve_as_not_converged(sparse):
    """On a 4 x 4 cloth CG converges to the Dense answer; capped at one iteration
    per solve it reports at most 2 iterations and not converged."""
    scene, q = cloth(4, 4, pj.CG(sparse=sparse))
    rng = np.random.default_rng(3)
    q = q + 0.01 * jnp.asarray(rng.normal(size=q.shape))
    state = pj.project(scene, pj.State(q))
    assert bool(pj.solve_info(scene, 0.0, state).converged)
    np.testing.assert_allclose(
        pj.acceleration(scene, 0.0, state),
        pj.acceleration(eqx_replace_solver(scene, pj.Dense()), 0.0, state),
        atol=1e-8,
    )
    capped = eqx_replace_solver(scene, pj.CG(sparse=sparse, max_steps=1))
    info = pj.solve_info(capped, 0.0, state)
    assert not bool(info.converged)
    assert int(info.iterations) <= 2


def test_no_constraints_means_no_solve():
    scene = pj.Scene(jnp.ones(3), [pj.Gravity([0.0, -1.0])])
    jaxpr = jax.make_jaxpr(lambda s: pj.acceleration(scene, 0.0, s))(
        pj.State(jnp.zeros((3, 2)))
    )
    text = str(jaxpr)
    assert (
        "cholesky" not in text
        and "while" not in text
        and "triangular_solve" not in text
    )


def test_tridiagonal_solve_matches_dense_on_a_chain_and_auto_picks_it():
    scene, state0 = pj.scenes.chain(12)
    assert isinstance(scene.resolved(2).multipliers, pj.Tridiagonal)
    rng = np.random.default_rng(4)
    state = pj.project(
        scene, pj.State(state0.q, jnp.asarray(rng.normal(size=state0.q.shape)))
    )
    a_tri = pj.acceleration(eqx_replace_solver(scene, pj.Tridiagonal()), 0.0, state)
    a_dense = pj.acceleration(eqx_replace_solver(scene, pj.Dense()), 0.0, state)
    assert float(jnp.abs(a_dense).max()) > 1.0
    np.testing.assert_allclose(a_tri, a_dense, atol=1e-10)


def test_tridiagonal_is_refused_where_rows_couple_beyond_neighbours():
    scene, q = cloth(3, 3, pj.Tridiagonal())
    with pytest.raises(ValueError, match="Tridiagonal"):
        pj.simulate(scene, pj.project(scene, pj.State(q)), 0.1, 1e-3)
    assert isinstance(
        eqx_replace_solver(scene, pj.Auto()).resolved(2).multipliers, pj.Dense
    )


@pytest.mark.parametrize(
    "make",
    [
        lambda n: pj.scenes.chain(n, multipliers=pj.Dense()),
        lambda n: pj.scenes.chain(n, multipliers=pj.CG()),
        lambda n: pj.scenes.chain(n, multipliers=pj.Tridiagonal()),
    ],
    ids=["chain-Dense", "chain-CG", "chain-Tridiagonal"],
)
def test_one_step_compiles_to_the_same_program_at_any_size(make):
    def equations(n):
        scene, state0 = make(n)
        step = lambda s: pj.vector_field(scene)(0.0, s)
        return len(jax.make_jaxpr(step)(state0).jaxpr.eqns)

    assert equations(10) == equations(10_000)


def test_cloth_step_compiles_to_the_same_program_at_any_size():
    def equations(n):
        scene, q = cloth(n, n, pj.CG())
        step = lambda s: pj.vector_field(scene)(0.0, s)
        return len(jax.make_jaxpr(step)(pj.State(q)).jaxpr.eqns)

    assert equations(4) == equations(100)


def _mixed_scene():
    """A 2D cloth with pins, a bead on a circle, and a rod to an immovable anchor:
    every library block, mixed sizes of element, an immovable particle."""
    scene, q = cloth(4, 5, pj.CG())
    n = scene.n
    mass = jnp.concatenate([scene.mass, jnp.array([2.0, jnp.inf])])
    q = jnp.concatenate([q, jnp.array([[0.3, 0.4], [0.3, 0.9]])])
    constraints = scene.constraints + (
        pj.OnCircle([n], [0.0, 0.0], 0.5),
        pj.Rod([n], [n + 1], 0.5),
    )
    return pj.Scene(mass, scene.forces, constraints, multipliers=pj.CG()), q


def test_sparsity_pattern_gives_the_dense_system_and_positive_chain_blocks():
    # float64. The ELL rows of A against J W J^T from the dense Jacobian, and the
    # chain runs CG preconditions with: A restricted to a run is tridiagonal (so
    # the preconditioner is a principal block of A, positive definite).
    scene, q = _mixed_scene()
    rng = np.random.default_rng(5)
    q = q + 0.01 * jnp.asarray(rng.normal(size=q.shape))
    v = jnp.asarray(rng.normal(size=q.shape))
    solver = scene.resolved(2).multipliers
    pattern = solver.pattern
    assert pattern is not None
    jac = pj.multipliers.linearize(scene.constraints, q, v)
    w = scene.inverse_mass
    J = np.asarray(jac.dense()).reshape(jac.m, -1)
    A = (J * np.repeat(np.asarray(w), 2)) @ J.T
    vals = np.asarray(pattern.values(jac, w))
    assembled = np.zeros_like(A)
    np.add.at(
        assembled,
        (np.repeat(np.arange(jac.m), vals.shape[1]), np.asarray(pattern.nbr).ravel()),
        vals.ravel(),
    )
    np.testing.assert_allclose(assembled, A, rtol=0, atol=1e-13)
    upper = np.asarray(pattern.upper)
    links = upper[:-1].any(axis=1)
    assert links.sum() >= 4 * 3  # the rows of rods along each of the 4 rows chain
    starts = np.flatnonzero(np.concatenate([[True], ~links]))
    for s, e in zip(starts, np.concatenate([starts[1:], [jac.m]]), strict=True):
        block = A[s:e, s:e]
        np.testing.assert_array_equal(np.triu(block, 2), 0.0)
    P = np.diag(np.diag(A)) + np.diag(np.where(links, np.diag(A, 1), 0.0), 1)
    P = P + np.triu(P, 1).T
    scale = np.where(np.diag(A) > 0, np.diag(A), 1.0)
    assert np.linalg.eigvalsh(P + 1e-8 * np.diag(scale)).min() > 0


def test_cg_preconditioned_by_chain_runs_takes_fewer_iterations():
    # A deterministic proxy for speed: iterations of one solve on a swinging 3D
    # cloth, with the sparse rows and chain preconditioner against the
    # matrix-free Jacobi one, both agreeing with each other.
    scene, state0 = pj.scenes.cloth(8, 8, multipliers=pj.CG())
    state = pj.simulate(scene, state0, 0.2, 1e-3, save_every=200).state()
    jac = pj.multipliers.linearize(scene.constraints, state.q, state.v)
    w = scene.inverse_mass
    Q = pj.dynamics.applied_force(scene, 0.0, state)
    b = pj.multipliers.rhs(jac, w, Q, scene.feedback)
    plain = pj.CG()
    chains = plain.prepare(scene.structure(3))
    solve = jax.jit(lambda solver, jac, b: solver.solve(jac, w, b))
    lam_plain, info_plain = solve(plain, jac, b)
    lam, info = solve(chains, jac, b)
    assert bool(info.converged) and bool(info_plain.converged)
    assert int(info.iterations) * 2 <= int(info_plain.iterations), (
        int(info.iterations),
        int(info_plain.iterations),
    )
    np.testing.assert_allclose(jac.rmv(lam), jac.rmv(lam_plain), atol=1e-7)


def test_cg_on_a_chain_converges_at_once_with_the_chain_preconditioner():
    scene, state0 = pj.scenes.chain(50, multipliers=pj.CG())
    state = pj.State(state0.q, jnp.ones_like(state0.q).at[0].set(0.0))
    state = pj.project(scene, state)
    info = pj.solve_info(scene, 0.0, state)
    assert bool(info.converged) and int(info.iterations) <= 4  # two solves


def test_sparse_cg_step_compiles_to_the_same_program_at_any_size():
    def equations(n):
        scene, q = cloth(n, n, pj.CG())
        assert scene.resolved(2).multipliers.pattern is not None
        step = lambda s: pj.vector_field(scene, 2)(0.0, s)
        return len(jax.make_jaxpr(step)(pj.State(q)).jaxpr.eqns)

    assert equations(4) == equations(100)


def test_cached_structure_tells_scenes_apart():
    # Scenes of one shape but other indices or other immovable particles must not
    # share a cached Auto choice or sparsity pattern.
    scene, q = cloth(4, 4, pj.CG())
    rod = scene.constraints[0]
    swapped = pj.Rod(rod.j, rod.i, rod.length)  # same rods, ends swapped
    shuffled = pj.Rod(rod.i[::-1], rod.j[::-1], rod.length[::-1])
    heavy = scene.mass.at[5].set(jnp.inf)
    keys = {
        pj.multipliers.analyse(blocks, mass, 2).key
        for blocks, mass in [
            (scene.constraints, scene.mass),
            ((swapped, scene.constraints[1]), scene.mass),
            ((shuffled, scene.constraints[1]), scene.mass),
            (scene.constraints, heavy),
        ]
    }
    assert len(keys) == 4 and None not in keys
    rng = np.random.default_rng(6)
    q = q + 0.01 * jnp.asarray(rng.normal(size=q.shape))
    v = jnp.asarray(rng.normal(size=q.shape))
    for blocks in [(shuffled, scene.constraints[1]), scene.constraints]:
        s = pj.Scene(scene.mass, scene.forces, blocks, multipliers=pj.CG())
        pattern = s.resolved(2).multipliers.pattern
        jac = pj.multipliers.linearize(s.constraints, q, v)
        x = jnp.asarray(rng.normal(size=jac.m))
        A_x = jnp.sum(pattern.values(jac, s.inverse_mass) * x[pattern.nbr], axis=1)
        exact = jac.mv(s.inverse_mass[:, None] * jac.rmv(x))
        np.testing.assert_allclose(A_x, exact, rtol=0, atol=1e-12)


def test_cg_in_float32_on_a_24x24_cloth():
    # lineax's CG calls a step a breakdown (NaN) where alpha = r.z / p.Ap exceeds
    # 1 / (100 eps m); in float32 a 24x24 rod cloth's first multiplier solve got
    # there, and both RK4 and the fast projection blew up at their first step.
    # Scaling the preconditioner (which changes no iterate) lifts it: float32
    # rollouts hold and agree with float64.
    with jax.enable_x64(False):
        scene, state0 = pj.scenes.cloth(24, 24)
        rk4 = pj.simulate(scene, state0, 0.02, 1e-3)  # raises if it blows up
        assert rk4.q.dtype == jnp.float32
        rod = scene.constraints[1]
        solver = pj.FastProjection(
            tol=1e-3 * float(rod.length.min()), substeps=5, solve_rtol=0.1
        )
        frame = pj.simulate(scene, state0, 2 / 60, 1 / 60, solver=solver)
        length = jnp.linalg.norm(frame.q[:, rod.i] - frame.q[:, rod.j], axis=-1)
        assert float(jnp.max(jnp.abs(length / rod.length - 1))) <= 1.001e-3
    scene, state0 = pj.scenes.cloth(24, 24)
    reference = pj.simulate(scene, state0, 0.02, 1e-3)
    # Below the pinned first row, to float32's resolution; the first row, a
    # nearly taut chain between the pins, is off by ~6e-4 (its acceleration by
    # ~17% of g, as on a 16x16 before this change): the float32 Tikhonov term's
    # bias in that nearly singular mode (test_properties' xfail, multipliers.py).
    below = slice(24, None)
    np.testing.assert_allclose(rk4.q[:, below], reference.q[:, below], atol=5e-6)
