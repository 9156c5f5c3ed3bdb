"""A multiplier solver written outside the package, in one file: BiCGStab (lineax)
on the matrix-free product J (W (J^T x)), regularised and refined as the family's
own solvers are. It joins by subclassing `pj.MultiplierSolver` with a `name`, and
is then a choice of `Scene(multipliers=...)`, of the CLI's `--multipliers` and of
the tests' solver matrix (`solver_matrix()`, which the multiplier tests use).
Not a test module: the test files import it."""

from typing import ClassVar

import jax
import jax.numpy as jnp
import lineax as lx
import pytest

import particlejax as pj
from particlejax.multipliers.regularisation import refined, regularisation, scale


class BiCGStab(pj.MultiplierSolver):
    """Stabilised biconjugate gradients on A + eps D (no symmetry assumed)."""

    name: ClassVar[str] = "bicgstab"

    def solve(self, jac, w, b):
        eps = regularisation(b.dtype)
        D = scale(jac, w)
        op = lx.FunctionLinearOperator(
            lambda x: jac.mv(w[:, None] * jac.rmv(x)) + eps * D * x,
            jax.ShapeDtypeStruct(b.shape, b.dtype),
        )
        tol = float(jnp.finfo(b.dtype).eps) ** 0.75
        solver = lx.BiCGStab(rtol=tol, atol=tol, max_steps=20 * b.shape[0])
        steps = []

        def solve(r):
            sol = lx.linear_solve(op, r, solver, throw=False)
            steps.append(sol.stats["num_steps"])
            return sol.value

        lam = refined(solve, b, lambda x: eps * D * x)
        return lam, pj.Info(sum(steps), jnp.array(True))


def solver_matrix():
    """Every registered solver that solves any structure (its `validate` accepts a
    rigid triangle of rods, which is no chain) and is not `Auto`, as pytest
    params: the built-in Dense and CG, this file's BiCGStab, and any other."""
    triangle = pj.Scene(jnp.ones(3), [], [pj.Rod([0, 1, 2], [1, 2, 0], 1.0)])
    structure = triangle.structure(2)
    params = []
    for _, cls in sorted(pj.multipliers.solvers().items()):
        if cls is pj.Auto:
            continue
        try:
            cls().validate(structure)
        except ValueError:
            continue
        params.append(pytest.param(cls(), id=cls.__name__))
    return params
