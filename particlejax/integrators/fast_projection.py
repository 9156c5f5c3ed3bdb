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
    the sparse CG with its preconditioner for cloths); the iterations converge
    quadratically from a predictor close to the manifold, but only linearly where
    J W J^T is nearly singular (a pinned row of rods pulled nearly taut, as the
    first row of `pj.scenes.cloth` under its weight): there each frame can take
    many iterations, and `max_iters` must be raised (README, "Large steps").

    When to pick it: taut constrained scenes at large steps, a rod cloth at
    animation frame rates (dt = 1/60) above all. Taking the direction at the end
    of the step approximates the implicit constraint direction, which damps the
    tension's fast transverse modes (w h >> 2) instead of letting them grow, as
    the start-of-step direction of `pj.RATTLE()` does. The price: first order,
    and energy is lost (numerical damping grows with h), so prefer `pj.RATTLE()`
    or `pj.RK4()` where accuracy or energy matters and the step is small enough.

    tol: the max |C| each step must meet, in the residual's units (a length for
    rods); None means eps**0.75 times (1 + max |q|).
    max_iters: Newton iterations per step before the step fails (a solver failure
    that `pj.simulate` reports with its time).

    Not differentiable (`jax.grad` and `jax.jvp` raise a ValueError that says
    why): the iteration's limit is not the root of one equation, so there is
    nothing to differentiate implicitly, and unrolling it is refused.
    """

    tol: float | None = eqx.field(static=True, default=None)
    max_iters: int = eqx.field(static=True, default=20)

    def __check_init__(self):
        _base.check_options("FastProjection", self.tol, self.max_iters)

    def order(self, terms):
        return 1

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        del solver_state, made_jump, args
        scene = _base.scene_of(terms, "FastProjection")
        h = t1 - t0
        w = scene.inverse_mass[:, None]
        q0, v0 = y0.q, y0.v
        v_free = v0 + h * w * applied_force(scene, t0, y0)
        q_pred = q0 + h * v_free
        if not scene.constraints or _base.jacobian(scene, q0).m == 0:
            y1 = State(q_pred, v_free)
            return self._finish(y0, y1, _base.outcome(jnp.zeros(()), 1.0))
        tol = _base.default_tol(q0) if self.tol is None else self.tol
        q1, error = _no_reverse(scene, q_pred, tol, self.max_iters)
        v1 = _base.project_velocity(scene, q1, (q1 - q0) / h)
        return self._finish(y0, State(q1, v1), _base.outcome(error, tol))


def _no_reverse(scene, q, tol, max_iters):
    """`_fast_projection` of q, with a derivative that raises instead of unrolling
    the iterations (`REVERSE_MODE` says why)."""
    frozen = jax.tree_util.tree_map(
        lambda x: jax.lax.stop_gradient(x) if eqx.is_inexact_array(x) else x, scene
    )
    q1, error, _ = _fast_projection(frozen, jax.lax.stop_gradient(q), tol, max_iters)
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


def _fast_projection(scene, q, tol, max_iters):
    """q on C = 0 by Newton steps along W J(q_k)^T; the final max |C|; the steps.

    Each step is shortened (halved, at most `HALVINGS` times) until it lowers
    max |C|: from a predictor far from the manifold (rods that turn by a large
    angle in one step, a buckling cloth) the full Newton step can overshoot and
    cycle."""
    w = scene.inverse_mass[:, None]
    size = lambda q: jnp.max(jnp.abs(_base.residual(scene.constraints, q)))

    def cond(carry):
        _, err, k = carry
        return (err > tol) & (k < max_iters) & jnp.isfinite(err)

    def body(carry):
        q, err, k = carry
        jac = _base.jacobian(scene, q)
        x, _ = _base.solve(scene, jac, jac.C)
        dq = w * jac.rmv(x)

        def shorter(c):
            alpha, _, _, j = c
            alpha = 0.5 * alpha
            return alpha, q - alpha * dq, size(q - alpha * dq), j + 1

        def worse(c):
            _, _, e, j = c
            return (e >= err) & (j < HALVINGS)

        one = jnp.ones((), q.dtype)
        _, q, e, _ = jax.lax.while_loop(
            worse, shorter, (one, q - dq, size(q - dq), jnp.array(0))
        )
        return q, e, k + 1

    return jax.lax.while_loop(cond, body, (q, size(q), jnp.array(0)))


HALVINGS = 6
