"""The multiplier solvers are one family: a solver written in one file outside the
package (tests/extra_solver.py) is picked up by Scene, the CLI's choices and the
tests' solver matrix; one that asks to be is one of Auto's candidates."""

from typing import ClassVar

import jax.numpy as jnp
import numpy as np
import pytest
from extra_solver import BiCGStab, solver_matrix

import particlejax as pj
from particlejax import cli


def test_a_solver_from_one_file_joins_scene_cli_and_the_matrix():
    assert pj.multipliers.solvers()["bicgstab"] is BiCGStab
    assert "bicgstab" in cli.multiplier_solvers()
    names = {p.id for p in solver_matrix()}
    assert {"Dense", "CG", "BiCGStab"} <= names and "Tridiagonal" not in names
    scene, s0 = pj.scenes.cloth(4, 4)
    rng = np.random.default_rng(0)
    state = pj.State(s0.q, jnp.asarray(rng.normal(size=s0.q.shape)) * 0.1)
    state = pj.project(scene, state)
    ours = pj.Scene(scene.mass, scene.forces, scene.constraints, multipliers=BiCGStab())
    dense = pj.Scene(
        scene.mass, scene.forces, scene.constraints, multipliers=pj.Dense()
    )
    np.testing.assert_allclose(
        pj.acceleration(ours, 0.0, state),
        pj.acceleration(dense, 0.0, state),
        rtol=0,
        atol=1e-9,
    )
    assert int(pj.solve_info(ours, 0.0, state).iterations) > 0
    assert (
        cli.main(
            ["run", "chain", "--multipliers", "bicgstab", "--t1", "0.01", "--no-movie"]
        )
        == 0
    )


@pytest.fixture
def eager():
    """A solver that asks Auto to try it first, for 5-row systems only; removed
    from the registry afterwards so no other test sees it."""

    class Eager(pj.MultiplierSolver):
        name: ClassVar[str] = "eager-test"
        auto_priority: ClassVar[float] = -1.0

        def suits(self, structure):
            return structure.m == 5

        def solve(self, jac, w, b):
            return pj.Dense().solve(jac, w, b)

    yield Eager
    pj.multipliers.base._registry.pop("eager-test")


def test_auto_takes_a_candidate_that_says_so(eager):
    five, s5 = pj.scenes.chain(5)
    six, s6 = pj.scenes.chain(6)
    assert isinstance(five.resolved(2).multipliers, eager)
    assert isinstance(six.resolved(2).multipliers, pj.Tridiagonal)
    np.testing.assert_allclose(
        pj.acceleration(five, 0.0, s5),
        pj.acceleration(
            pj.Scene(five.mass, five.forces, five.constraints, multipliers=pj.Dense()),
            0.0,
            s5,
        ),
        atol=1e-12,
    )
