"""CG: conjugate gradients on the multiplier system, sparse or matrix-free."""

from __future__ import annotations

import dataclasses
import functools
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
from jaxtyping import Array, Float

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
            product = functools.partial(jac.jwjt, w)
            # It shapes the iterations, not the answer: no gradient through it.
            preconditioner = lx.DiagonalLinearOperator(
                jax.lax.stop_gradient(1 / ((1 + eps) * D))
            )
        else:
            pattern = self.pattern
            A = pattern.columns(jac, w)
            diag = pattern.pick(A, pattern.diagonal)
            D = jnp.where(diag > 0, diag, 1.0)
            neighbours = pattern.neighbours()
            product = lambda x: pattern.product(A, x, neighbours)
            # The chain runs of A (tridiagonal, positive definite) + eps D,
            # factorised once per solve (`chain_factor`).
            upper = pattern.pick(A, pattern.upper)[:-1]
            zero = jnp.zeros(1, b.dtype)
            runs = b.shape[0] if pattern.longest_run is None else pattern.longest_run
            factor = jax.lax.stop_gradient(
                chain_factor(
                    jnp.concatenate([zero, upper]), (1 + eps) * D, eps * D, runs
                )
            )
            preconditioner = lx.FunctionLinearOperator(
                lambda r: chain_solve(factor, r), struct
            )

        op = lx.FunctionLinearOperator(
            lambda x: product(x) + eps * D * x, struct, lx.positive_semidefinite_tag
        )
        # lineax's CG calls a step a breakdown (NaN) where p.Ap <= 100 rcond r.z,
        # rcond = u m with u the dtype's epsilon (finfo): alpha = r.z / p.Ap above
        # 1 / (100 u m). CG's alpha is at most 1 / lambda_min of the
        # preconditioned operator, which the eps D term keeps above ~eps / 3
        # (eps = sqrt(u), the regularisation); in float32 a 24x24 rod cloth's
        # taut rows got there on the first solve. Scaling the preconditioner by
        # a constant c changes no iterate (alpha by 1 / c, the directions by c)
        # and lifts that ratio by c: c = 3000 u m / eps, so 1 in float64 up to
        # ~20,000 rows (the operator is then left as it was).
        boost = 3000 * float(jnp.finfo(b.dtype).eps) * b.shape[0] / eps
        if boost > 1:
            preconditioner = preconditioner * boost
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


class ChainFactor(eqx.Module):
    """T = L diag(d) L^T of a tridiagonal T whose nonzero couplings form chain
    runs, in the form `chain_solve` applies by recursive doubling.

    d: the pivots, shape (m,). forward[k], backward[k]: the coefficients of
    level k (shift 2^k) of the doubling for L^-1 and L^-T, shape (levels, m).
    """

    d: Float[Array, " m"]
    forward: Float[Array, "levels m"]
    backward: Float[Array, "levels m"]


# Doubling levels written out; any further ones (runs longer than 2^UNROLLED
# rows: a long rope) run in a scan, so the program has the same size for any m.
UNROLLED = 5


def _behind(x, s, fill):
    """x[i - s], with fill where i < s (s an int or traced)."""
    m = x.shape[0]
    if isinstance(s, int):  # the same ops whether or not s < m
        return jnp.concatenate([jnp.full((min(s, m),), fill, x.dtype), x])[:m]
    padded = jnp.concatenate([jnp.full((m,), fill, x.dtype), x])
    return jax.lax.dynamic_slice(padded, (m - s,), (m,))


def _ahead(x, s, fill):
    """x[i + s], with fill where i + s >= m (s an int or traced)."""
    m = x.shape[0]
    if isinstance(s, int):
        return jnp.concatenate([x, jnp.full((min(s, m),), fill, x.dtype)])[-m:]
    padded = jnp.concatenate([x, jnp.full((m,), fill, x.dtype)])
    return jax.lax.dynamic_slice(padded, (s,), (m,))


def _levels(runs: int) -> int:
    """Doubling levels whose window 2^levels covers a run of `runs` rows (at
    least UNROLLED)."""
    return max(int(np.ceil(np.log2(max(runs, 1)))), UNROLLED)


def _doubling(levels: int, carry, level, xs=None):
    """carry through level(k, s, carry, x_k) -> (carry, out) for k = 0 ..
    max(levels, UNROLLED) - 1 and s = 2^k: UNROLLED levels written out (always
    as many, so the program does not depend on the runs' length; surplus levels
    change nothing), the rest in a scan (of length 0 when there are none).
    Returns (carry, outs stacked, or None)."""
    outs = []
    for k in range(UNROLLED):
        carry, out = level(k, 2**k, carry, None if xs is None else xs[k])
        outs.append(out)

    def step(carry, kx):
        k, x = kx
        return level(k, jnp.left_shift(1, k), carry, x)

    ks = jnp.arange(UNROLLED, max(levels, UNROLLED))
    rest = None if xs is None else xs[UNROLLED:]
    carry, more = jax.lax.scan(step, carry, (ks, rest))
    if more is None or not outs:
        return carry, more
    stack = lambda more, *outs: jnp.concatenate([jnp.stack(outs), more])
    return carry, jax.tree.map(stack, more, *outs)


def chain_factor(lower, main, floor, runs: int) -> ChainFactor:
    """The `ChainFactor` of the symmetric tridiagonal T with diagonal `main` and
    T[i - 1, i] = lower[i] (lower[0] = 0; zero where a new run starts), each
    shape (m,), positive definite; no run longer than `runs` rows.

    Why not `lax.linalg.tridiagonal_solve`: LAPACK's gtsv refactorises T at
    every application, a sequential pass that costs a CG iteration's other work
    several times over on a CPU; here T is factorised once per solve and each
    application is 2 log2(runs) + 1 elementwise passes.

    The pivots d_i = main_i - lower_i^2 / d_(i-1) are the ratios theta_i /
    theta_(i-1) of T's leading minors, theta_i = main_i theta_(i-1) - lower_i^2
    theta_(i-2): prefix products of 2 x 2 matrices, by doubling, each product
    rescaled (only the ratio matters). Any d > 0 makes L diag(d) L^T positive
    definite, so pivots below `floor` (shape (m,), round-off on a nearly
    singular run) are raised to it: the preconditioner stays valid.
    """
    levels = _levels(runs)
    one, zero = jnp.ones_like(main), jnp.zeros_like(main)

    def pivots(k, s, carry, _):
        p, closed = carry
        q = [_behind(x, s, f) for x, f in zip(p, (1.0, 0.0, 0.0, 1.0), strict=True)]
        n = (
            p[0] * q[0] + p[1] * q[2],
            p[0] * q[1] + p[1] * q[3],
            p[2] * q[0] + p[3] * q[2],
            p[2] * q[1] + p[3] * q[3],
        )
        big = jnp.maximum(
            jnp.maximum(jnp.abs(n[0]), jnp.abs(n[1])),
            jnp.maximum(jnp.abs(n[2]), jnp.abs(n[3])),
        )
        big = jnp.where(big > 0, big, 1.0)
        p = tuple(jnp.where(closed, x, y / big) for x, y in zip(p, n, strict=True))
        return (p, closed | _behind(closed, s, True)), None

    # [[p00, p01], [p10, p11]] per row: the product of the window's matrices.
    start = ((main, -(lower**2), one, zero), lower == 0)
    (p, _), _ = _doubling(levels, start, pivots)
    d = p[0] / p[2]
    d = jnp.where(d > floor, d, floor)  # also where d is NaN
    c = -lower / _behind(d, 1, 1.0)  # -l_i: y_i = r_i - l_i y_(i-1)
    u = _ahead(c, 1, 0.0)  # -l_(i+1): x_i = z_i - l_(i+1) x_(i+1)

    def coefficients(k, s, carry, _):
        c, u = carry
        return (c * _behind(c, s, 0.0), u * _ahead(u, s, 0.0)), (c, u)

    _, (forward, backward) = _doubling(levels, (c, u), coefficients)
    return ChainFactor(d, forward, backward)


def chain_solve(factor: ChainFactor, r: Float[Array, " m"]) -> Float[Array, " m"]:
    """T^-1 r for the T of `factor`, shape (m,)."""
    levels = factor.forward.shape[0]
    forward = lambda k, s, y, c: (y + c * _behind(y, s, 0.0), None)
    backward = lambda k, s, x, u: (x + u * _ahead(x, s, 0.0), None)
    y, _ = _doubling(levels, r, forward, factor.forward)
    x, _ = _doubling(levels, y / factor.d, backward, factor.backward)
    return x
