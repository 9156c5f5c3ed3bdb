"""RATTLE: the constrained Stormer-Verlet step (Andersen 1983), constraint
directions taken at the start of the step."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from ..dynamics import applied_force
from ..state import State
from . import _base


class RATTLE(_base.AbstractProjection):
    """RATTLE, second order, symplectic and time-reversible for conservative scenes.

    With W = diag(1/m), J0 = J(q0), forces F(t, q, v):

        q~  = q0 + h v0 + (h^2 / 2) W F(t0, q0, v0)
        q1  = q~ + W J0^T mu,       C(q1) = 0            (SHAKE)
        v12 = (q1 - q0) / h
        v1  = v12 + (h / 2) W F(t1, q1, v12) + W J1^T nu,  J(q1) v1 = 0

    mu, shape (m,), is found by Newton iterations whose matrix is J0 W J0^T (the
    multiplier system at the start of the step, solved by `scene.multipliers`),
    until max |C(q1)| <= tol; nu by one solve with J1 W J1^T. Constraints then hold
    to `tol` and J v = 0 to the linear solve's accuracy at every step, with no
    Baumgarte feedback (the scene's `feedback` is not used).

    Gradients: mu is differentiated implicitly (`jax.lax.custom_root`): the tangent
    system (J1 W J0^T) x = y and its transpose are solved by the same J0 W J0^T
    solve, refined; nothing is unrolled. A projection that does not reach `tol`
    within `max_iters` iterations, or that leaves the finite numbers, ends the
    rollout with a solver failure (`pj.simulate` raises, naming the time).

    When to pick it: scenes whose constraint forces vary slowly over a step
    (pendulums, chains, tinkertoys, bead on wire) at steps the scene's own
    frequencies allow, w h < 2 as for any Stormer-Verlet step; its energy error
    stays bounded over long runs instead of drifting. Velocity-dependent forces
    (drag, spring damping) are taken at v12 in the second half-kick, so damping is
    first order. It is not for taut cloths at frame rates: the tension's
    transverse modes there (w h >> 2) make the start-of-step direction unstable
    (the Newton iteration stops converging); use `pj.FastProjection()`.

    tol: the max |C| each (sub-)step must meet, in the residual's units (a length
    for rods); None means eps**0.75 times (1 + max |q|).
    max_iters: Newton iterations per (sub-)step before the step fails.
    substeps: each step of h is taken as this many RATTLE steps of h / substeps
    (each projected, symplectic as a whole): frame-rate output from steps the
    scene's frequencies allow.
    solve_rtol: relative residual of the Newton iterations' multiplier solves,
    in (0, 1) (`MultiplierSolver.loosened`); None solves them as the scene's
    solver is configured. The implicit derivative's solves stay exact.
    """

    tol: float | None = eqx.field(static=True, default=None)
    max_iters: int = eqx.field(static=True, default=50)
    substeps: int = eqx.field(static=True, default=1)
    solve_rtol: float | None = eqx.field(static=True, default=None)

    def __check_init__(self):
        _base.check_options(
            "RATTLE", self.tol, self.max_iters, self.substeps, self.solve_rtol
        )

    def order(self, terms):
        return 2

    def _substep(self, scene, t0, t1, y0, warm, last):
        h = t1 - t0
        w = scene.inverse_mass[:, None]
        q0, v0 = y0.q, y0.v
        F0 = applied_force(scene, t0, y0)
        q_tilde = q0 + h * v0 + (0.5 * h * h) * w * F0
        jac0 = _base.jacobian(scene, q0, v0)
        if jac0.m == 0:
            q1, error, tol = q_tilde, jnp.zeros((), q0.dtype), 1.0
        else:
            tol = _base.default_tol(q0) if self.tol is None else self.tol
            mu, error = _shake(
                scene, q_tilde, jac0, tol, self.max_iters, self.solve_rtol
            )
            q1 = q_tilde + w * jac0.rmv(mu)
        v_half = (q1 - q0) / h
        F1 = applied_force(scene, t1, State(q1, v_half))
        v1 = v_half + (0.5 * h) * w * F1
        if jac0.m > 0:
            v1 = _base.project_velocity(scene, q1, v1, self.solve_rtol)
        return State(q1, v1), error, tol, warm


def _shake(scene, q_tilde, jac0, tol, max_iters, solve_rtol=None):
    """mu, shape (m,), with C(q~ + W J0^T mu) = 0, and the final max |C|.

    Newton iterations with the fixed matrix J0 W J0^T; its true Jacobian is
    J(q1) W J0^T, so convergence is linear, at a rate set by how far the rods turn
    in one step. Differentiated implicitly through `jax.lax.custom_root`.
    """
    w = scene.inverse_mass[:, None]
    dtype = q_tilde.dtype

    def f(mu):
        return _base.residual(scene.constraints, q_tilde + w * jac0.rmv(mu))

    def precondition(r):
        return _base.solve(scene, jac0, r)[0]

    def direction(r):
        return _base.solve(scene, jac0, r, solve_rtol)[0]

    def newton(f, mu0):
        def cond(carry):
            _, r, k = carry
            err = jnp.max(jnp.abs(r))
            return (err > tol) & (k < max_iters) & jnp.isfinite(err)

        def body(carry):
            mu, r, k = carry
            mu = mu - direction(r)
            return mu, f(mu), k + 1

        mu, r, _ = jax.lax.while_loop(cond, body, (mu0, f(mu0), jnp.array(0)))
        err = jnp.max(jnp.abs(r))
        # A diverged iteration hands back a finite mu (its failure travels in
        # err): the implicit derivative is then taken at a finite point, so the
        # reverse pass of a failed rollout stays finite.
        finite = jnp.isfinite(err) & jnp.all(jnp.isfinite(mu))
        return jnp.where(finite, mu, mu0), jnp.where(finite, err, jnp.inf)

    def richardson(g, y):
        # x <- x + P^-1 (y - g x) with P = J0 W J0^T: g is J1 W J0^T or its
        # transpose, whose spectra relative to P are the Newton iteration's, so
        # it converges wherever the forward iteration did.
        rtol = float(jnp.finfo(dtype).eps) ** 0.75
        scale = jnp.max(jnp.abs(y), initial=0.0)

        def cond(carry):
            _, r, k = carry
            return (jnp.max(jnp.abs(r)) > rtol * scale) & (k < 4 * max_iters)

        def body(carry):
            x, r, k = carry
            x = x + precondition(r)
            return x, y - g(x), k + 1

        x0 = precondition(y)
        x, _, _ = jax.lax.while_loop(cond, body, (x0, y - g(x0), jnp.array(0)))
        return x

    def tangent_solve(g, y):
        # A custom linear solve, so reverse mode transposes it (into the same
        # iteration on g^T) instead of differentiating the loop.
        return jax.lax.custom_linear_solve(
            g, y, solve=richardson, transpose_solve=richardson
        )

    mu0 = jnp.zeros(jac0.m, dtype)
    return jax.lax.custom_root(f, mu0, newton, tangent_solve, has_aux=True)
