"""Tridiagonal: the O(m) direct solve for chains.

M = s A s + eps I (symmetric positive definite, `direct`'s scaling) is solved as
a `jax.lax.custom_linear_solve`: its derivatives are solves with the same M (it is
symmetric: the transposed solve is the solve) plus the bands' own term, never a
differentiation through the elimination, and every mode (jvp, vjp, vmap) keeps it
one solve. Small systems (m <= UNROLLED_MAX_ROWS, a chain of up to 16 links)
factor M = L D L^T once by a fully unrolled elimination in jnp, which XLA fuses
into the step around it and vmap batches elementwise; larger ones call LAPACK's
gtsv (jax.lax.linalg.tridiagonal_solve), as lineax's tridiagonal solve does.
"""

from __future__ import annotations

import functools
from typing import ClassVar

import jax
import jax.numpy as jnp

from .base import MultiplierSolver
from .dense import direct

# `_ldl` rescales its continuants by a power of two every this many rows: the
# pivots of M (unit diagonal plus eps) lie in [eps, 1 + eps], so in float32 a
# product of 8 of them stays above 1e-28, far from underflow.
RESCALE_ROWS = 8


def _ldl(diag, off):
    """M = L D L^T of the symmetric tridiagonal M (diagonal `diag`, shape (m,),
    off-diagonal `off`, shape (m - 1,)): (the reciprocals of D's diagonal, shape
    (m,), L's subdiagonal, shape (m - 1,)). No pivoting: M is positive definite.

    The pivots are ratios of continuants (the leading minors), d_k = theta_k /
    theta_(k-1) with theta_k = a_k theta_(k-1) - o_(k-1)^2 theta_(k-2): in exact
    arithmetic the elimination's d_k = a_k - o_(k-1)^2 / d_(k-1), with the same
    cancellation, but its serial chain holds only products and sums, which XLA
    fuses into one kernel (a chain of divides it keeps one kernel per row). The
    pair (theta_k, theta_(k-1)) is scaled by an exact power of two every
    RESCALE_ROWS rows; the ratio does not change. The loop over rows is written
    out: only for m <= Tridiagonal.UNROLLED_MAX_ROWS (larger systems go to gtsv).
    """
    m = diag.shape[0]
    one = jnp.ones_like(diag[0])
    prev, cur = one, diag[0]
    nums, dens = [cur], [one]
    for k in range(1, m):
        if k % RESCALE_ROWS == 0:
            cur, e = jnp.frexp(cur)
            prev = jnp.ldexp(prev, -e)
        prev, cur = cur, diag[k] * cur - off[k - 1] ** 2 * prev
        nums.append(cur)
        dens.append(prev)
    inv_d = jnp.stack(dens) / jnp.stack(nums)
    return inv_d, off * inv_d[:-1]


def _ldl_solve(inv_d, ell, r):
    """x = M^-1 r, shape (m,), from `_ldl`'s factors."""

    def forward(z, row):
        ri, li = row
        z = ri - li * z
        return z, z

    _, z = jax.lax.scan(forward, r[0], (r[1:], ell), unroll=True)
    y = jnp.concatenate([r[:1], z]) * inv_d

    def backward(x, row):
        yi, li = row
        x = yi - li * x
        return x, x

    _, x = jax.lax.scan(backward, y[-1], (y[:-1], ell), reverse=True, unroll=True)
    return jnp.concatenate([x, y[-1:]])


@functools.partial(jax.jit, static_argnums=2)
def _factors(diag, off, unrolled: bool):
    """What the solves reuse, outside differentiation (custom_linear_solve
    differentiates through the matrix, not its factors): `_ldl`'s factors, or
    the three bands gtsv takes. One equation of the caller's program either way."""
    if unrolled:
        return jax.lax.stop_gradient(_ldl(diag, off))
    zero = jnp.zeros_like(diag[:1])
    bands = (jnp.concatenate([zero, off]), diag, jnp.concatenate([off, zero]))
    return jax.lax.stop_gradient(bands)


def symmetric_tridiagonal_solver(diag, off, unrolled: bool):
    """r -> M^-1 r for the symmetric positive definite tridiagonal M with diagonal
    `diag`, shape (m,), and off-diagonal `off`, shape (m - 1,); r of shape (m,).

    Differentiable in diag, off and r in forward and reverse mode (a
    custom_linear_solve: the tangent and the cotangent are solves with M).
    unrolled: factor once in jnp (small m); else LAPACK's gtsv per solve.
    """
    zero = jnp.zeros_like(diag[:1])

    def matvec(x):
        return (
            diag * x
            + jnp.concatenate([off * x[1:], zero])
            + jnp.concatenate([zero, off * x[:-1]])
        )

    factors = _factors(diag, off, unrolled)
    if unrolled:
        inverse = lambda r: _ldl_solve(*factors, r)
    else:
        inverse = lambda r: jax.lax.linalg.tridiagonal_solve(*factors, r[:, None])[:, 0]
    return lambda r: jax.lax.custom_linear_solve(
        matvec, r, lambda _, r: inverse(r), symmetric=True
    )


class Tridiagonal(MultiplierSolver):
    """O(m) direct solve for scenes whose rows couple only to their neighbours:
    every movable particle is touched by at most two rows, and those consecutive.
    A chain of rods listed in order is one; so is any rope. Refused, with a
    ValueError, for any other structure.

    Systems of up to UNROLLED_MAX_ROWS rows are factored by an unrolled
    elimination that XLA fuses; larger ones by LAPACK's tridiagonal solve.
    """

    name: ClassVar[str] = "tridiagonal"
    auto_priority: ClassVar[float] = 0.0
    UNROLLED_MAX_ROWS: ClassVar[int] = 16

    def suits(self, structure):
        return structure.tridiagonal

    def validate(self, structure):
        if structure is not None and not structure.tridiagonal:
            raise ValueError(
                "multipliers: pj.Tridiagonal() needs rows that couple only to their "
                "neighbours (a chain of rods listed in order); use pj.Auto(), "
                "pj.Dense() or pj.CG()"
            )

    def solve(self, jac, w, b):
        diag, off = jac.diagonal(w), jac.superdiagonal(w)
        unrolled = jac.m <= self.UNROLLED_MAX_ROWS

        def factorise(s, eps):
            scaled = (diag * s * s + eps, off * s[:-1] * s[1:])
            return symmetric_tridiagonal_solver(*scaled, unrolled)

        return direct(jac, w, b, factorise)
