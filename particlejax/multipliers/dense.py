"""Dense: assemble A = J W J^T and solve it by Cholesky; for small systems."""

from __future__ import annotations

from typing import ClassVar

import jax.numpy as jnp
import lineax as lx

from .base import Info, MultiplierSolver
from .regularisation import refined, regularisation, scale


def direct(jac, w, b, factorise):
    """The regularised direct solve shared by `Dense`, `Tridiagonal` (and
    `BlockTridiagonal`'s scheme): (lam, Info).

    Jacobi scaling s = diag(A)^-1/2 makes the diagonal one, so eps is relative to
    every row however its masses compare with the others'. `factorise(s, eps)`
    factorises M = s A s + eps I once and returns r -> M^-1 r, shape (m,) -> (m,),
    which every refinement step reuses.
    """
    s = 1 / jnp.sqrt(scale(jac, w))
    eps = regularisation(b.dtype)
    y = refined(factorise(s, eps), s * b, lambda y: eps * y)
    return s * y, Info(jnp.array(0), jnp.array(True))


class Dense(MultiplierSolver):
    """Assemble A = J W J^T, shape (m, m), and solve by Cholesky (lineax).

    Best for small m; its cost grows as m^3. `pj.Auto()` picks it for systems of up
    to AUTO_MAX_ROWS rows that are not chains (the crossover with the sparse CG,
    measured on catalog cloths: `python -m particlejax.bench --scale`).
    """

    name: ClassVar[str] = "dense"
    auto_priority: ClassVar[float] = 10.0
    AUTO_MAX_ROWS: ClassVar[int] = 90

    def suits(self, structure):
        return structure.m <= self.AUTO_MAX_ROWS

    def solve(self, jac, w, b):
        J = jac.dense().reshape(jac.m, -1)
        A = (J * jnp.repeat(w, J.shape[1] // w.shape[0])) @ J.T

        def factorise(s, eps):
            M = s[:, None] * A * s[None, :] + eps * jnp.eye(jac.m, dtype=A.dtype)
            op = lx.MatrixLinearOperator(M, lx.positive_semidefinite_tag)
            solver = lx.Cholesky()
            state = solver.init(op, {})
            # throw=False: a blown-up state must reach simulate's non-finite check,
            # which names the time, rather than stop here inside lineax.
            return lambda r: (
                lx.linear_solve(op, r, solver, state=state, throw=False).value
            )

        return direct(jac, w, b, factorise)
