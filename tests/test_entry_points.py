"""Every public entry point, called the way users call it, for every catalog scene
and every multiplier solver, in a fresh process (nothing cached): the first
`jax.make_jaxpr`, `jax.jit`, `jax.grad` and `jax.vmap` of a rollout or an
acceleration, with one resolution of the multiplier solver on every path.
(Issue 11.1-3: jit of a sparse-CG rollout crashed; Tridiagonal gave wrong
accelerations on a cloth through acceleration, constraint_force, solve_info and
vector_field; vector_field without d left Auto unresolved.)"""

import subprocess
import sys
import textwrap

import jax.numpy as jnp
import numpy as np
import pytest

import particlejax as pj

SCRIPT = textwrap.dedent(
    """
    import json, sys, warnings
    import jax, jax.numpy as jnp
    jax.config.update("jax_enable_x64", True)
    import particlejax as pj
    warnings.simplefilter("error")  # Auto's fallback warning would be a failure
    out = {}
    catalog = {
        "pendulum": pj.scenes.pendulum, "double_pendulum": pj.scenes.double_pendulum,
        "chain": lambda: pj.scenes.chain(5), "spring": pj.scenes.spring,
        "orbit": pj.scenes.orbit, "cloth": lambda: pj.scenes.cloth(12, 12),
        "bead_on_wire": pj.scenes.bead_on_wire, "tinkertoy": pj.scenes.tinkertoy,
        "jelly": lambda: pj.scenes.jelly(3, 3), "nbody": lambda: pj.scenes.nbody(4),
        "hoop": pj.scenes.hoop, "kapitza": pj.scenes.kapitza,
    }
    for name, make in catalog.items():
        scene, s0 = make()
        for solver in [None] + [cls() for k, cls in sorted(pj.multipliers.solvers().items())]:
            sc = scene if solver is None else pj.Scene(
                scene.mass, scene.forces, scene.constraints, scene.feedback, solver)
            label = f"{name}/{'default' if solver is None else type(solver).__name__}"
            try:
                jax.make_jaxpr(lambda s: pj.acceleration(sc, 0.0, s))(s0)
                a = pj.acceleration(sc, 0.0, s0)
                f = pj.vector_field(sc)(0.0, s0).v
                out[label] = ["ok", float(jnp.max(jnp.abs(a - f)))]
            except ValueError as e:
                out[label] = ["refused", str(e)]
            out[label].append(sc.structure(s0.d).tridiagonal)
    # The first jit, grad and vmap of a rollout where the sparse CG is chosen.
    cloth, c0 = pj.scenes.cloth(20, 20)
    q = jax.jit(lambda s: pj.simulate(cloth, s, 0.004, 2e-3).q)(c0)
    out["jit cloth"] = [q.shape[0], type(cloth.resolved(3).multipliers).__name__]
    g = jax.grad(lambda s: jnp.sum(pj.simulate(cloth, s, 0.004, 2e-3).q[-1, :, 1]))(c0)
    out["grad cloth"] = bool(jnp.all(jnp.isfinite(g.q)))
    chain, h0 = pj.scenes.chain(6)
    batch = pj.State(jnp.stack([h0.q, h0.q]), jnp.stack([h0.v, h0.v + 0.0]))
    qs = jax.vmap(lambda s: pj.simulate(chain, s, 0.01, 1e-3).q[-1])(batch)
    out["vmap chain"] = list(qs.shape)
    out["solvers"] = sorted(pj.multipliers.solvers())
    print(json.dumps(out))
    """
)


@pytest.fixture(scope="module")
def fresh():
    import json

    run = subprocess.run(
        [sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=900
    )
    assert run.returncode == 0, run.stderr[-3000:]
    return json.loads(run.stdout.strip().splitlines()[-1])


def test_every_scene_and_solver_traces_and_agrees_in_a_fresh_process(fresh):
    labels = [k for k in fresh if "/" in k]
    # The built-in family, as a fresh process has it (this one may hold more).
    assert {"auto", "cg", "dense", "tridiagonal"} <= set(fresh["solvers"])
    assert len(labels) == 12 * (1 + len(fresh["solvers"]))
    assert any(fresh[k][2] for k in labels) and not all(fresh[k][2] for k in labels)
    for label in labels:
        status, detail, chain = fresh[label]
        if label.endswith("/Tridiagonal") and not chain:
            assert status == "refused", (label, detail)
            assert "pj.Tridiagonal() needs rows" in detail
            continue
        assert status == "ok", (label, detail)
        # pj.vector_field (no d) runs the same resolved solve as pj.acceleration.
        assert detail <= 1e-12, label


def test_first_jit_grad_and_vmap_of_rollouts(fresh):
    assert fresh["jit cloth"] == [3, "CG"]
    assert fresh["grad cloth"] is True
    assert fresh["vmap chain"] == [2, 7, 2]


def test_tridiagonal_refuses_a_cloth_on_every_entry_point():
    scene, s0 = pj.scenes.cloth(3, 3, multipliers=pj.Tridiagonal())
    for call in (
        lambda: pj.acceleration(scene, 0.0, s0),
        lambda: pj.constraint_force(scene, 0.0, s0),
        lambda: pj.solve_info(scene, 0.0, s0),
        lambda: pj.vector_field(scene),
        lambda: pj.project(scene, s0),
        lambda: pj.simulate(scene, s0, 0.01, 1e-3),
    ):
        with pytest.raises(ValueError, match=r"pj.Tridiagonal\(\) needs rows"):
            call()


def test_vector_field_and_the_bench_run_what_simulate_runs(monkeypatch):
    """The bench's work-precision runs time the solver pj.simulate picks (the
    tridiagonal solve for a chain), not a size rule's Dense."""
    from particlejax.bench import methods

    chain, s0 = pj.scenes.chain(4)
    assert isinstance(pj.vector_field(chain).scene.multipliers, pj.Tridiagonal)
    seen = []
    solve = methods._solve
    monkeypatch.setattr(
        methods,
        "_solve",
        lambda scene, *args: seen.append(scene) or solve(scene, *args),
    )
    methods.rollout(
        chain, s0, 0.01, jnp.array([0.0, 0.01]), methods.METHODS["RK4"], dt=1e-3
    )
    assert isinstance(seen[0].multipliers, pj.Tridiagonal)
    # A scene whose blocks fix no dimension but whose solve does not depend on it.
    rods = pj.Scene(jnp.ones(3), [], [pj.Rod([0, 1], [1, 2], 1.0)])
    assert isinstance(pj.vector_field(rods).scene.multipliers, pj.Tridiagonal)
    # Dense for 2 x 45 rows, CG for 3 x 45: the dimension must be given.
    pinned = pj.Scene(jnp.ones(45), [], [pj.Implicit(lambda q: q.ravel())])
    with pytest.raises(ValueError, match="d=2"):
        pj.vector_field(pinned)
    field = pj.vector_field(pinned, 2)
    assert isinstance(field.scene.multipliers, pj.Dense)
    np.testing.assert_array_equal(field(0.0, pj.State(jnp.zeros((45, 2)))).v, 0.0)
