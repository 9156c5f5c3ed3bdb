"""CG: conjugate gradients on the multiplier system, sparse or matrix-free."""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np

from .base import Info, MultiplierSolver
from .regularisation import regularisation
from .regularisation import scale as diagonal_scale
from .structure import Pattern


class CG(MultiplierSolver):
    """Matrix-free conjugate gradients (lineax): A x = J (W (J^T x)) by jvp/vjp-
    shaped products, Jacobi preconditioner from the local Jacobians, O(nnz) per
    iteration. Reverse mode goes through lineax's implicit differentiation, not
    through the iterations.

    With a `Pattern` (attached by `prepare` for library blocks) each
    iteration is a gather over the sparse rows of A and the preconditioner is the
    tridiagonal solve of A's chain runs (exact for a rope, a line relaxation over a
    cloth's rows and columns); without one, J (W (J^T x)) and Jacobi.

    rtol, atol: stopping tolerances, each relative to the largest entry of the
    right-hand side; None means eps**(5/8) of the dtype (about 1.6e-10 in
    float64, 4.8e-5 in float32).
    max_steps: iteration cap per solve; None means 10 m. Reaching it does not
    raise: `Info.converged` (see `pj.solve_info`) reports it.
    sparse: False keeps the matrix-free products and Jacobi even where a
    `Pattern` could be found.
    refine: True (the default) follows the solve with one refinement solve that
    removes the Tikhonov regularisation's bias (about eps relative); False skips
    it, for solves that need less accuracy than that (`loosened`).
    pattern: attached by `prepare`; leave it None.
    """

    name: ClassVar[str] = "cg"
    auto_priority: ClassVar[float] = 20.0

    rtol: float | None = eqx.field(static=True, default=None)
    atol: float | None = eqx.field(static=True, default=None)
    max_steps: int | None = eqx.field(static=True, default=None)
    sparse: bool = eqx.field(static=True, default=True)
    refine: bool = eqx.field(static=True, default=True)
    pattern: Pattern | None = None

    def __check_init__(self):
        for name in ("rtol", "atol"):
            value = getattr(self, name)
            if value is None:
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise TypeError(f"CG.{name}: expected a number, got {value!r}")
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(
                    f"CG.{name}: must be a finite number >= 0, got {value}"
                )
        if self.max_steps is not None and not (
            isinstance(self.max_steps, int)
            and not isinstance(self.max_steps, bool)
            and self.max_steps > 0
        ):
            raise ValueError(f"CG.max_steps: must be an int > 0, got {self.max_steps}")

    def loosened(self, rtol):
        """This CG stopping at the relative residual `rtol` (or its own, if
        tighter), without the refinement solve."""
        loose = float(rtol) if self.rtol is None else max(float(rtol), self.rtol)
        return dataclasses.replace(self, rtol=loose, atol=loose, refine=False)

    def prepare(self, structure):
        """This CG with the sparsity `Pattern` of A attached when there is one
        (library blocks with concrete indices)."""
        if self.pattern is not None or not self.sparse or structure is None:
            return self
        pattern = structure.pattern
        if pattern is None:
            return self
        return eqx.tree_at(
            lambda s: s.pattern, self, pattern, is_leaf=lambda x: x is None
        )

    def solve(self, jac, w, b):
        eps = regularisation(b.dtype)
        struct = jax.ShapeDtypeStruct(b.shape, b.dtype)
        if self.pattern is None:
            # Matrix-free: J (W (J^T x)), a scatter and a gather per iteration.
            D = diagonal_scale(jac, w)
            product = lambda x: jac.mv(w[:, None] * jac.rmv(x))
            # It shapes the iterations, not the answer: no gradient through it.
            preconditioner = lx.DiagonalLinearOperator(
                jax.lax.stop_gradient(1 / ((1 + eps) * D))
            )
        else:
            pattern = self.pattern
            A = pattern.values(jac, w)
            diag = jnp.sum(jnp.where(pattern.diagonal, A, 0.0), axis=1)
            D = jnp.where(diag > 0, diag, 1.0)
            product = lambda x: jnp.sum(A * x[pattern.nbr], axis=1)
            # The chain runs of A (tridiagonal, positive definite) + eps D.
            upper = jnp.sum(jnp.where(pattern.upper, A, 0.0), axis=1)[:-1]
            zero = jnp.zeros(1, b.dtype)
            lower, main, upper = jax.lax.stop_gradient(
                (
                    jnp.concatenate([zero, upper]),
                    (1 + eps) * D,
                    jnp.concatenate([upper, zero]),
                )
            )
            preconditioner = lx.FunctionLinearOperator(
                lambda r: jax.lax.linalg.tridiagonal_solve(
                    lower, main, upper, r[:, None]
                )[:, 0],
                struct,
            )

        op = lx.FunctionLinearOperator(
            lambda x: product(x) + eps * D * x, struct, lx.positive_semidefinite_tag
        )
        # eps^(5/8); tighter stalls at round-off on ill-conditioned cloths.
        tol = float(jnp.finfo(b.dtype).eps) ** 0.625
        rtol = tol if self.rtol is None else self.rtol
        atol = rtol if self.atol is None else self.atol
        solver = lx.CG(rtol=rtol, atol=atol, max_steps=self.max_steps)
        options = {
            "preconditioner": lx.TaggedLinearOperator(
                preconditioner, lx.positive_semidefinite_tag
            )
        }
        # lineax tests the residual against atol + rtol |r|; solving for r / max|b|
        # makes atol relative to the largest entry of b, so rows with b_i = 0 do
        # not demand the impossible, and the refinement step (whose right-hand side
        # is ~eps smaller) is solved to the same absolute residual as the first
        # solve, not to a relative one it would spend as many iterations on.
        scale = jnp.max(jnp.abs(b), initial=0.0)
        scale = jnp.where(scale > 0, scale, 1.0)

        def solve(r):
            # throw=False: a singular system with b outside the range of A (a taut
            # row of rods under a transverse load) cannot meet the tolerance, yet
            # its iterate gives the least-squares accelerations; Info says so.
            sol = lx.linear_solve(op, r / scale, solver, options=options, throw=False)
            return sol.value * scale, sol

        x1, first = solve(b)
        if not self.refine:
            converged = first.result == lx.RESULTS.successful
            return x1, Info(first.stats["num_steps"], converged)
        dx, refine = solve(eps * D * x1)
        steps = first.stats["num_steps"] + refine.stats["num_steps"]
        ok = (first.result == lx.RESULTS.successful) & (
            refine.result == lx.RESULTS.successful
        )
        return x1 + dx, Info(steps, ok)
