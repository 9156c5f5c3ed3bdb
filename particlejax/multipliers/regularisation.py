"""Why and how every multiplier solve is regularised, shared by the solvers.

Redundant constraints make A = J W J^T singular (a rigid triangle with an extra
rod, a rod between two immovable particles), and a taut straight row of rods under
a transverse load makes it singular with b outside its range. Every solver
therefore solves the Tikhonov-regularised system M = A + eps D, D = diag(A) (ones
for rows that touch only immovable particles), eps = sqrt(dtype epsilon), refined
by iterated Tikhonov:

    lam_0 = M^-1 b,   lam_k+1 = lam_0 + M^-1 (eps D lam_k)

(k = REFINEMENTS = 1 step). M is positive definite always. In a mode of A of
(Jacobi-scaled) eigenvalue lambda the error is (eps / lambda)^(k + 1): working
precision for well-posed systems, but 1e-3 relative at lambda = 4e-7 (nearly
collinear rods with masses 1e6 apart: a known limit, tests/test_properties.py).
In the null space of A, lam grows only like (k + 1) b / eps, where J^T of it
vanishes (a null vector x of A has W^(1/2) J^T x = 0), so the accelerations are
those of the least-squares answer (in the Jacobi-scaled norm) and nothing
overflows.
"""

from __future__ import annotations

import jax.numpy as jnp

from .jacobian import Jacobian

# One step. More would shrink the bias in nearly singular modes ((eps/lambda)^(k+1))
# but grow the null-space part of lam of a singular, inconsistent system (k b / eps),
# whose rounding then drives a kicked taut row of rods unstable (k = 2 or 3 blow up
# where k = 1 runs: the kicked taut row of tests/test_degenerate.py).
REFINEMENTS = 1


def refined(solve, r, eps_r):
    """Iterated Tikhonov: x0 = M^-1 r, x_k+1 = x0 + M^-1 (eps D x_k), k = REFINEMENTS.

    `eps_r(x)` gives eps D x in the solve's own scaling. After k steps the error in
    a mode of eigenvalue lambda is (eps / lambda)^(k + 1)."""
    x0 = solve(r)
    x = x0
    for _ in range(REFINEMENTS):
        x = x0 + solve(eps_r(x))
    return x


def regularisation(dtype) -> float:
    """eps = sqrt(dtype epsilon): 1.5e-8 in float64, 3.5e-4 in float32."""
    # Smaller lets the null space of a singular, inconsistent system (lam ~ b / eps)
    # lose accelerations to rounding, and makes CG on stiff cloths stall; after the
    # refinement step the bias on a well-posed system is (eps / lambda)^2.
    return float(jnp.finfo(dtype).eps) ** 0.5


def scale(jac: Jacobian, w):
    """D = diag(A), shape (m,), with rows that touch only immovable particles set
    to 1."""
    D = jac.diagonal(w)
    return jnp.where(D > 0, D, 1.0)
