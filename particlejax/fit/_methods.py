"""The methods that move the unknowns, one compiled step at a time.

    "lbfgs" or an optax optimizer:  the loss and its gradient (reverse or forward)
    "levenberg-marquardt":          the residuals and their Jacobian (either mode)

Each step is one compiled function at module level, taking the problem, the data and
the method's state as traced arguments, so a second fit of the same structure
compiles nothing; the Python loop around it (in `_api.fit`) stops on convergence and
shows progress.

Forward mode pushes one tangent per unknown through the rollout (`jax.jvp`, vmapped
over the unknowns), reverse mode pulls one cotangent per output back through it
(`jax.vjp`, with diffrax's checkpointed adjoint). A loss has one output, so its
gradient costs one reverse pass or p forward ones: forward wins for a few unknowns.
A Jacobian of R residuals costs p forward passes or R reverse ones: with R far above
p, forward. Levenberg-Marquardt solves the damped Gauss-Newton step

    [J; sqrt(lam) D] delta = [-r; 0]   (least squares, lineax QR),  D^2 = diag(J^T J),

so it uses the curvature J^T J that L-BFGS must learn from many gradients: on a
least-squares loss it converges in a handful of iterations. Where there are too
many unknowns for a Jacobian, L-BFGS starts from the diagonal of J^T J instead
(`precondition`: Hutchinson's estimate from a few vjps, at the guess), so that
unknowns the data see strongly and weakly converge together.
"""

from __future__ import annotations

import dataclasses
import sys
from typing import Any

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optax
from jax.flatten_util import ravel_pytree

from ._problem import _finite_or_inf, _Problem

# The most unknowns for which `pj.fit` takes the gradient in forward mode by default
# (one jvp per unknown), and for which it picks Levenberg-Marquardt (a Jacobian of
# p columns each step, and a QR of it); and the most Jacobian entries it will hold.
FORWARD_MAX = 8
LM_MAX = 64
JACOBIAN_MAX_ENTRIES = 50_000_000

METHODS = ("auto", "lbfgs", "levenberg-marquardt")
JACOBIANS = ("auto", "forward", "reverse")


def choose(method: str, jacobian: str, optimizer, p: int, R: int) -> tuple[str, str]:
    """(method, jacobian) for a fit of p unknowns and R residuals.

    A least-squares loss with few enough unknowns: Levenberg-Marquardt, its
    Jacobian in forward mode (p tangents) unless there are fewer residuals than
    unknowns. Otherwise L-BFGS (or the optax optimizer given), its gradient in
    forward mode up to FORWARD_MAX unknowns and in reverse mode above."""
    if optimizer is not None:
        if method not in ("auto", "lbfgs"):
            raise ValueError(
                f"method: {method!r} does not use an optax optimizer; pass "
                "optimizer=None or method='auto'"
            )
        method = "optax"
    elif method == "auto":
        small = p <= LM_MAX and p * R <= JACOBIAN_MAX_ENTRIES
        method = "levenberg-marquardt" if small else "lbfgs"
    if jacobian == "auto":
        if method == "levenberg-marquardt":
            jacobian = "forward" if p <= R else "reverse"
        else:
            jacobian = "forward" if p <= FORWARD_MAX else "reverse"
    return method, jacobian


def in_mode(problem: _Problem, jacobian: str) -> _Problem:
    """The problem with rollouts that the chosen mode can differentiate: forward
    mode needs diffrax.ForwardMode() (the checkpointed adjoint is reverse-only),
    unless the caller chose an adjoint."""
    options = dict(problem.sim_options)
    if jacobian == "forward" and "adjoint" not in options:
        options["adjoint"] = diffrax.ForwardMode()
        options = tuple(sorted(options.items(), key=lambda kv: kv[0]))
        return dataclasses.replace(problem, sim_options=options)
    return problem


# ---------------------------------------------------------------------------
# Forward-mode derivatives.


def value_and_grad_forward(f, u):
    """(f(u), grad f(u)) by forward mode: one jvp per scalar unknown, vmapped.

    f: pytree -> scalar; u: a pytree of float arrays (p numbers in all)."""
    flat, unravel = ravel_pytree(u)
    push = lambda t: jax.jvp(lambda y: f(unravel(y)), (flat,), (t,))
    value, grad = jax.vmap(push, out_axes=(None, 0))(
        jnp.eye(flat.size, dtype=flat.dtype)
    )
    return value, unravel(grad)


def forward_gradient(f):
    """f with its reverse-mode derivative computed by forward mode, so that code
    which asks for `jax.value_and_grad` (optax's line search) gets forward mode."""

    @jax.custom_vjp
    def g(u):
        return f(u)

    def fwd(u):
        return value_and_grad_forward(f, u)

    def bwd(grad, cotangent):
        return (jax.tree.map(lambda x: cotangent * x, grad),)

    g.defvjp(fwd, bwd)
    return g


def residuals_and_jacobian(r, y, jacobian: str):
    """(r(y) (R,), dr/dy (R, p)) by forward mode (p jvps) or reverse (R vjps)."""
    if jacobian == "forward":
        push = lambda t: jax.jvp(r, (y,), (t,))
        value, cols = jax.vmap(push, out_axes=(None, 1))(jnp.eye(y.size, dtype=y.dtype))
        return value, cols
    value, pull = jax.vjp(r, y)
    (rows,) = jax.vmap(pull)(jnp.eye(value.size, dtype=value.dtype))
    return value, rows


# ---------------------------------------------------------------------------
# optax optimizers (L-BFGS by default).


def _stopped(history, value, gnorm, g0, rtol, gtol) -> str:
    """Why the fit stops at this step: "gtol", "rtol", or "steps" (it goes on)."""
    # A loss of inf is a blown-up rollout: never a point to compare against.
    if not history or not np.isfinite([value, gnorm, history[-1]]).all():
        return "steps"
    if gnorm <= gtol * g0:
        return "gtol"
    prev = history[-1]
    if abs(prev - value) <= rtol * max(abs(prev), abs(value)):
        return "rtol"
    return "steps"


@eqx.filter_jit
def _step(problem: _Problem, optimizer, u, opt_state, data, forward: bool = False):
    """One optimizer iteration: (new u, new optimizer state, loss at u, |grad| at u).

    At module level with the problem as an argument, so its arrays are traced and
    the compiled step is reused by every fit of the same structure. forward: the
    gradient (the line search's too) by forward mode."""
    value_fn = lambda u: problem.objective(u, data)
    if forward:
        value_fn = forward_gradient(value_fn)
    if optax.tree.get(opt_state, "value") is not None:
        # L-BFGS's line search already evaluated the loss and gradient at the
        # point it accepted; reuse them instead of recomputing.
        value, grad = optax.value_and_grad_from_state(value_fn)(u, state=opt_state)
    else:
        value, grad = jax.value_and_grad(value_fn)(u)
    with _optax_promotion():
        updates, opt_state = optimizer.update(
            grad, opt_state, u, value=value, grad=grad, value_fn=value_fn
        )
        gnorm = optax.tree.norm(grad)
    return optax.apply_updates(u, updates), _strong(opt_state), value, gnorm


def _typed(optimizer, u, opt_state, dtype):
    """The initial optimizer state with the types a step returns, or the second
    step would compile the whole rollout and its gradient again. The types come
    from one update on a stand-in loss of the same dtype: tracing the real step
    for them would cost as much as compiling it."""

    def once(u, opt_state):
        value_fn = lambda u: sum(jnp.sum(x * x) for x in jax.tree.leaves(u)).astype(
            dtype
        )
        value, grad = jax.value_and_grad(value_fn)(u)
        with _optax_promotion():
            _, opt_state = optimizer.update(
                grad, opt_state, u, value=value, grad=grad, value_fn=value_fn
            )
        return _strong(opt_state)

    shapes = jax.eval_shape(once, u, opt_state)
    return jax.tree.map(lambda x, s: jnp.asarray(x, s.dtype), opt_state, shapes)


_OPTIMIZERS: dict[int, tuple[Any, Any]] = {}
_DEFAULT: list = []


def _default_optimizer():
    # One object for every call, so the compiled step (keyed on it) is reused.
    if not _DEFAULT:
        _DEFAULT.append(optax.lbfgs())
    return _DEFAULT[0]


def _with_extra_args(optimizer):
    """optax.with_extra_args_support(optimizer), the same wrapper for the same
    optimizer (a new wrapper would be a new key of the compiled step)."""
    key = id(optimizer)
    hit = _OPTIMIZERS.get(key)
    if hit is None or hit[0] is not optimizer:
        if len(_OPTIMIZERS) > 32:
            _OPTIMIZERS.clear()
        hit = _OPTIMIZERS[key] = (optimizer, optax.with_extra_args_support(optimizer))
    return hit[1]


def _eps(dtype) -> float:
    dtype = np.dtype(dtype)
    return float(np.finfo(dtype).eps) if np.issubdtype(dtype, np.floating) else 0.0


def _strong(tree):
    # Weak types (from Python scalars in optax's updates) would make the jit cache
    # see a new signature; an explicit dtype makes every leaf strongly typed.
    return jax.tree.map(lambda x: jnp.asarray(x, x.dtype), tree)


def _optax_promotion():
    # optax mixes int32 and int64 counters under x64 (L-BFGS's memory index), which
    # strict dtype promotion refuses; the physics keeps the caller's setting.
    return jax.numpy_dtype_promotion("standard")


class _progress:
    """A tqdm bar showing the loss, or nothing."""

    def __init__(self, total: int, show: bool):
        self.bar = None
        if show:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=total, desc="fit", unit="step", file=sys.stderr)

    def update(self, loss: float):
        if self.bar is not None:
            self.bar.set_postfix(loss=f"{loss:.3e}", refresh=False)
            self.bar.update(1)

    def close(self):
        if self.bar is not None:
            self.bar.close()


# ---------------------------------------------------------------------------
# Levenberg-Marquardt.


class _LMState(eqx.Module):
    """The accepted point and what is known there, and the next point to try.

    y: the accepted unknowns, flat (p,); res: r(y) (R,); jac: dr/dy (R, p);
    value: sum res^2 (inf before the first evaluation); lam: the damping; nu: its
    growth factor after a rejected step; trial: the point the next step evaluates.
    """

    y: jax.Array
    res: jax.Array
    jac: jax.Array
    value: jax.Array
    lam: jax.Array
    nu: jax.Array
    trial: jax.Array


def lm_init(problem: _Problem, u, data) -> _LMState:
    """The state before the first step (which evaluates u)."""
    y, unravel = ravel_pytree(u)
    R = jax.eval_shape(lambda y: _residuals(problem, unravel, y, data), y).shape[0]
    inf = jnp.asarray(jnp.inf, y.dtype)
    state = _LMState(
        y,
        jnp.zeros(R, y.dtype),
        jnp.zeros((R, y.size), y.dtype),
        inf,
        jnp.ones((), y.dtype),
        jnp.asarray(2.0, y.dtype),
        y,
    )
    return state


def _residuals(problem: _Problem, unravel, y, data):
    u = unravel(y)
    return problem.residuals(u["params"], *problem.free_states(u, data), data)


def _lm_step(problem: _Problem, template, state: _LMState, data, jacobian: str):
    """Evaluate the trial point, accept it if the loss fell by enough of what the
    linear model predicted (Nielsen's damping update), and solve for the next.

    template: the unknowns' structure (u at the start; only its shapes are read).
    Returns (new state, loss at the accepted point, |grad| there, the next step's
    predicted loss decrease)."""
    unravel = ravel_pytree(template)[1]
    r_fn = lambda y: _residuals(problem, unravel, y, data)
    res, jac = residuals_and_jacobian(r_fn, state.trial, jacobian)
    value = _finite_or_inf(jnp.sum(res * res), res, jac)
    first = ~jnp.isfinite(state.value)
    delta = state.trial - state.y
    model = state.res + state.jac @ delta
    predicted = jnp.sum(state.res**2) - jnp.sum(model**2)
    tiny = jnp.finfo(value.dtype).tiny
    rho = (state.value - value) / jnp.maximum(predicted, tiny)
    accept = jnp.isfinite(value) & (first | ((value < state.value) & (rho > 1e-4)))
    keep = lambda new, old: jnp.where(accept, new, old)
    y, res, jac = keep(state.trial, state.y), keep(res, state.res), keep(jac, state.jac)
    value = keep(value, state.value)
    # Marquardt's scaling: damp each unknown by its own curvature, so the step does
    # not depend on the unknowns' units.
    scale = jnp.sum(jac * jac, axis=0)
    scale = jnp.maximum(scale, jnp.finfo(value.dtype).eps * jnp.max(scale) + tiny)
    lam = jnp.where(
        first,
        1e-3,
        jnp.where(
            accept,
            state.lam * jnp.maximum(1 / 3, 1 - (2 * rho - 1) ** 3),
            state.lam * state.nu,
        ),
    ).astype(value.dtype)
    nu = jnp.where(accept, 2.0, 2.0 * state.nu).astype(value.dtype)
    damped = jnp.concatenate([jac, jnp.diag(jnp.sqrt(lam * scale))])
    rhs = jnp.concatenate([-res, jnp.zeros_like(y)])
    solution = lx.linear_solve(
        lx.MatrixLinearOperator(damped), rhs, lx.QR(), throw=False
    )
    step = jnp.where(jnp.all(jnp.isfinite(solution.value)), solution.value, 0.0)
    model = res + jac @ step
    decrease = jnp.sum(res**2) - jnp.sum(model**2)
    gnorm = 2 * jnp.linalg.norm(jac.T @ res)
    new = _LMState(y, res, jac, value, lam, nu, y + step)
    return new, value, gnorm, decrease


lm_step = eqx.filter_jit(_lm_step)
# Independent fits at once: one step of each, vmapped (the problem is shared, the
# unknowns, state and data have a leading axis of fits).
lm_step_each = eqx.filter_jit(eqx.filter_vmap(_lm_step, in_axes=(None, 0, 0, 0, None)))
lm_init_each = eqx.filter_vmap(lm_init, in_axes=(None, 0, 0))


# ---------------------------------------------------------------------------
# Diagonal preconditioning for the gradient methods.

# Hutchinson samples (one vjp each) for the sensitivities, and the most a unit may
# differ from the median one: a number the data hardly see is not sent across the
# parameter space by a tiny curvature estimate.
PRECONDITION_SAMPLES = 4
UNIT_RANGE = (1e-2, 1e1)


def column_norms(r, y, key, samples: int):
    """diag(J^T J) for J = dr/dy at y, the same pytree as y, by Hutchinson's
    estimator: for z with independent +-1 entries, E[(J^T z)_k^2] = sum_r J_rk^2.
    One evaluation of r, then `samples` vjps (one at a time: each holds only the
    rollout's checkpoints). r: y -> (R,); non-finite rows count as 0."""
    res, pull = jax.vjp(r, y)
    res = jnp.where(jnp.isfinite(res), res, 0.0)

    def one(k):
        z = jax.random.rademacher(k, res.shape, res.dtype)
        return jax.tree.map(jnp.square, pull(z)[0])

    total = jax.lax.map(one, jax.random.split(key, samples))
    return jax.tree.map(lambda x: jnp.mean(x, axis=0), total)


@eqx.filter_jit
def _sensitivities(problem: _Problem, u, data, key, samples: int):
    """`column_norms` of the residuals r(params) at u, one array per fitted leaf."""
    states = problem.free_states(u, data)
    r = lambda p: problem.residuals(p, *states, data)
    return column_norms(r, u["params"], key, samples)


def precondition(problem: _Problem, u, data, samples: int = PRECONDITION_SAMPLES):
    """The problem with each fitted number rescaled by its sensitivity, d_k =
    sum_r (dr_r / du_k)^2 (the Gauss-Newton curvature's diagonal): unit_k =
    sqrt(median(d) / d_k), clipped to UNIT_RANGE. In the rescaled variables the
    diagonal of J^T J is about constant, which L-BFGS (whose curvature model starts
    from a multiple of the identity) needs when the unknowns' effects on the data
    differ by orders of magnitude (the stiff springs of a cloth against its slack
    ones). The free states keep their scaling."""
    d = _sensitivities(problem, u, data, jax.random.PRNGKey(0), samples)
    flat = np.concatenate([np.asarray(x).reshape(-1) for x in d])
    ref = float(np.median(flat[flat > 0])) if np.any(flat > 0) else 1.0
    lo, hi = UNIT_RANGE
    transforms = tuple(
        dataclasses.replace(
            tr,
            unit=jnp.asarray(
                np.clip(np.sqrt(ref / np.maximum(np.asarray(x), ref * lo**2)), lo, hi),
                tr.x0.dtype,
            ),
        )
        for tr, x in zip(problem.transforms, d, strict=True)
    )
    return dataclasses.replace(problem, transforms=transforms)
