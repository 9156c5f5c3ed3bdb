"""Fast projection (Goldenthal, Harmon, Fattal, Bercovier and Grinspun 2007,
"Efficient simulation of inextensible cloth"): a symplectic Euler step, then
Newton iterations onto C(q) = 0 with the constraint directions taken at the
current iterate, so at the end of the step."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from ..dynamics import applied_force
from ..state import State
from . import _base


class FastProjection(_base.AbstractProjection):
    """First-order step with an end-of-step constraint direction; damps stiff modes.

        v~ = v0 + h W F(t0, q0, v0),     q~ = q0 + h v~
        q_k+1 = q_k - W J(q_k)^T x_k,    (J(q_k) W J(q_k)^T) x_k = C(q_k),  q_0 = q~
        v1 = P(q1) (q1 - q0) / h

    until max |C(q_k)| <= tol (q1 = that q_k); P(q) is the M-orthogonal projection
    onto J(q) v = 0. Each iteration is one multiplier solve (`scene.multipliers`:
    the sparse CG with its preconditioner for cloths). The iterations converge
    quadratically only from a predictor close to the manifold; on a taut cloth
    (tension T, particle mass m, rod length l) they contract at best by about
    rho = h^2 T / (m l) per iteration, because the Lagrangian's curvature term
    that Newton's J W J^T leaves out grows as h^2: at one step of 1/60 s on
    `pj.scenes.cloth(32, 32)` rho is about 40 and the iterations wander.

    Sub-steps are the remedy ("small steps", Macklin et al. 2019): `substeps=k`
    takes each step of h as k sub-steps of h / k, each projected to `tol`, so
    rho falls as 1 / k^2 and each sub-step needs one or two iterations. The
    inner sub-steps take v = (q1 - q0) / (h / k) without the projection P (the
    next sub-step's projection corrects it); the step's last one projects, so
    every state diffrax saves has C = 0 to tol and J v = 0 to the solve's
    accuracy. `solve_rtol` lets each Newton direction be solved to a loose
    relative residual (`MultiplierSolver.loosened`: CG stops early and skips its
    refinement), as an inexact Newton method may: the next iteration corrects
    the direction's error, and `tol` is still checked on C itself.

    When to pick it: taut constrained scenes at large steps, a rod cloth at
    animation frame rates (dt = 1/60) above all. Taking the direction at the end
    of the step approximates the implicit constraint direction, which damps the
    tension's fast transverse modes (w h >> 2) instead of letting them grow, as
    the start-of-step direction of `pj.RATTLE()` does. The price: first order,
    and energy is lost (numerical damping grows with h), so prefer `pj.RATTLE()`
    or `pj.RK4()` where accuracy or energy matters and the step is small enough.

    tol: the max |C| each sub-step must meet, in the residual's units (a length
    for rods, so tol = strain * length bounds a rod's relative strain); None
    means eps**0.75 times (1 + max |q|).
    max_iters: Newton iterations per sub-step before the step fails (a solver
    failure that `pj.simulate` reports with its time; it never returns a state
    that misses `tol`).
    substeps: sub-steps per step, k >= 1 (1: Goldenthal's step as published).
    solve_rtol: relative residual of the multiplier solves, in (0, 1); None
    solves them as the scene's solver is configured. Cloths at frame rate:
    `pj.FastProjection(tol=1e-3 * length, substeps=10, solve_rtol=0.1,
    max_iters=1000)` (README, "Large steps": a taut cloth's hardest sub-steps
    need far more iterations than the rest).

    Not differentiable (`jax.grad` and `jax.jvp` raise a ValueError that says
    why): the iteration's limit is not the root of one equation, so there is
    nothing to differentiate implicitly, and unrolling it is refused.
    """

    tol: float | None = eqx.field(static=True, default=None)
    max_iters: int = eqx.field(static=True, default=20)
    substeps: int = eqx.field(static=True, default=1)
    solve_rtol: float | None = eqx.field(static=True, default=None)

    def __check_init__(self):
        _base.check_options(
            "FastProjection", self.tol, self.max_iters, self.substeps, self.solve_rtol
        )

    def order(self, terms):
        return 1

    def _substep(self, scene, t0, t1, y0, warm, last):
        h = t1 - t0
        w = scene.inverse_mass[:, None]
        q0, v0 = y0.q, y0.v
        v_free = v0 + h * w * applied_force(scene, t0, y0)
        q_pred = q0 + h * v_free
        if not scene.constraints or _base.jacobian(scene, q0).m == 0:
            return State(q_pred, v_free), jnp.zeros((), q0.dtype), 1.0, warm
        tol = _base.default_tol(q0) if self.tol is None else self.tol
        q1, error = _no_reverse(scene, q_pred, tol, self.max_iters, self.solve_rtol)
        v1 = (q1 - q0) / h
        if last:
            v1 = _base.project_velocity(scene, q1, v1, self.solve_rtol)
        return State(q1, v1), error, tol, warm


def _no_reverse(scene, q, tol, max_iters, solve_rtol=None):
    """`_fast_projection` of q, with a derivative that raises instead of unrolling
    the iterations (`REVERSE_MODE` says why)."""
    frozen = jax.tree_util.tree_map(
        lambda x: jax.lax.stop_gradient(x) if eqx.is_inexact_array(x) else x, scene
    )
    q1, error, _, _ = _fast_projection(
        frozen, jax.lax.stop_gradient(q), tol, max_iters, solve_rtol
    )
    arrays = [x for x in jax.tree_util.tree_leaves(scene) if eqx.is_inexact_array(x)]
    return q1 + _refuse(q, arrays), error


@jax.custom_jvp
def _refuse(x, others):
    """Zeros like x, whose derivative (in x or in `others`) raises."""
    return jnp.zeros_like(x)


@_refuse.defjvp
def _refuse_jvp(primals, tangents):
    raise ValueError(REVERSE_MODE)


# The iterate's limit depends on the path the iterations took (every point of
# C = 0 is a fixed point), so there is no equation to differentiate implicitly;
# the exact gradient would need the iterations unrolled.
REVERSE_MODE = (
    "pj.FastProjection: gradients are not available: the fast "
    "projection's result is not the root of one equation (every point of C = 0 is "
    "a fixed point of its iteration), so it cannot be differentiated implicitly, "
    "and its iterations are not unrolled. Use pj.RATTLE() (its projection is "
    "differentiated implicitly) or pj.RK4() for gradients."
)


def _fast_projection(scene, q, tol, max_iters, solve_rtol=None):
    """q on C = 0 by Newton steps along W J(q_k)^T; the final max |C|; the steps;
    the iterations of their multiplier solves, summed (`Info.iterations`).

    Each step is shortened (halved, at most `HALVINGS` times) until it lowers
    the sum of squares of C: from a predictor far from the manifold (rods that
    turn by a large angle in one step, a buckling cloth) the full Newton step can
    overshoot and cycle. The step is judged by |C|^2, which a Newton direction
    of C always descends, not by max |C| (the stopping rule): near `tol` on a
    taut cloth the max-norm rejected most full steps, and the iterations crept
    by halved steps (more Newton iterations and halvings; README, "Large
    steps")."""
    w = scene.inverse_mass[:, None]

    def sizes(q):
        c = _base.residual(scene.constraints, q)
        return jnp.max(jnp.abs(c)), jnp.sum(c * c)

    def cond(carry):
        _, err, _, k, _ = carry
        return (err > tol) & (k < max_iters) & jnp.isfinite(err)

    def body(carry):
        q, _, square, k, solves = carry
        jac = _base.jacobian(scene, q)
        x, info = _base.solve(scene, jac, jac.C, solve_rtol)
        dq = w * jac.rmv(x)

        def shorter(c):
            alpha, _, _, _, j = c
            alpha = 0.5 * alpha
            return alpha, q - alpha * dq, *sizes(q - alpha * dq), j + 1

        def worse(c):
            _, _, _, s, j = c
            # `not s < square` rather than `s >= square`: a NaN is worse too.
            return ~(s < square) & (j < HALVINGS)

        one = jnp.ones((), q.dtype)
        _, q, e, s, _ = jax.lax.while_loop(
            worse, shorter, (one, q - dq, *sizes(q - dq), jnp.array(0))
        )
        return q, e, s, k + 1, solves + info.iterations.astype(solves.dtype)

    zero = jnp.array(0)
    q, err, _, k, solves = jax.lax.while_loop(cond, body, (q, *sizes(q), zero, zero))
    return q, err, k, solves


HALVINGS = 6
