"""What the position-level integrators share: the scene behind a diffrax term, the
constraint residual, the velocity projection and the convergence tolerance.

Every linear system here is the multiplier system's own, (J W J^T) x = b, solved
by `scene.multipliers.solve` (Tridiagonal for a chain, Dense for small scenes, the
sparse CG for cloths), so the projections reuse its pattern and preconditioner.
"""

from __future__ import annotations

from typing import ClassVar

import diffrax
import jax.numpy as jnp
from diffrax._term import WrapTerm  # diffrax wraps every term it is given

from ..dynamics import VectorField
from ..multipliers import linearize
from ..scene import Scene
from ..state import State


def scene_of(terms, who: str) -> Scene:
    """The resolved `Scene` held by the term `pj.simulate` builds,
    `diffrax.ODETerm(pj.vector_field(scene))` (diffrax wraps it in a WrapTerm)."""
    term = terms
    while isinstance(term, WrapTerm):
        term = term.term
    if not (
        isinstance(term, diffrax.ODETerm) and isinstance(term.vector_field, VectorField)
    ):
        raise TypeError(
            f"{who}: needs the term pj.simulate builds, "
            "diffrax.ODETerm(pj.vector_field(scene)), to reach the scene's forces "
            f"and constraints; got {type(term).__name__}. Call it through "
            f"pj.simulate(scene, state0, t1, dt, solver=pj.{who}())"
        )
    return term.vector_field.scene


def residual(constraints, q):
    """C(q), shape (m,), in the row order of `linearize` (empty blocks add nothing)."""
    parts = [c.residual(q) for c in constraints]
    if not parts:
        return jnp.zeros(0, q.dtype)
    return jnp.concatenate(parts)


def jacobian(scene: Scene, q, v=None):
    """The constraint Jacobian at q (and v, for J v), `pj.multipliers.Jacobian`."""
    return linearize(scene.constraints, q, jnp.zeros_like(q) if v is None else v)


def solve(scene: Scene, jac, b):
    """x, shape (m,), with (J W J^T) x = b, by the scene's multiplier solver."""
    return scene.multipliers.solve(jac, scene.inverse_mass, b)


def project_velocity(scene: Scene, q, v):
    """v - W J^T x with (J W J^T) x = J v: the M-orthogonal projection of v, shape
    (n, d), onto the tangent space J(q) v = 0."""
    jac = jacobian(scene, q, v)
    if jac.m == 0:
        return v
    x, _ = solve(scene, jac, jac.Cdot)
    return v - scene.inverse_mass[:, None] * jac.rmv(x)


def default_tol(q):
    """|C| met by the projection when `tol` is None: eps**0.75 of the dtype times
    the scene's scale (1.8e-12 in float64, 6.6e-6 in float32, per metre of extent)."""
    eps = float(jnp.finfo(q.dtype).eps)
    return eps**0.75 * (1 + jnp.max(jnp.abs(q), initial=0.0))


def check_options(who: str, tol, max_iters) -> None:
    if tol is not None and (
        isinstance(tol, bool) or not isinstance(tol, (int, float)) or not tol > 0
    ):
        raise ValueError(f"{who}.tol: must be a number > 0 or None, got {tol!r}")
    if isinstance(max_iters, bool) or not isinstance(max_iters, int) or max_iters < 1:
        raise ValueError(f"{who}.max_iters: must be an int >= 1, got {max_iters!r}")


def outcome(error, tol):
    """diffrax's result for a projection that ended at max |C| = `error`."""
    return diffrax.RESULTS.where(
        jnp.isfinite(error),
        diffrax.RESULTS.where(
            error <= tol,
            diffrax.RESULTS.successful,
            diffrax.RESULTS.nonlinear_max_steps_reached,
        ),
        diffrax.RESULTS.nonlinear_divergence,
    )


class AbstractProjection(diffrax.AbstractSolver):
    """A fixed-step solver over `pj.State` that needs the scene itself, not only
    the vector field: a step, then a projection onto C(q) = 0 and J v = 0.

    Dense output is linear between steps (saves are taken at steps, exactly).
    """

    term_structure: ClassVar = diffrax.AbstractTerm
    interpolation_cls: ClassVar = diffrax.LocalLinearInterpolation

    def init(self, terms, t0, t1, y0, args):
        scene_of(terms, type(self).__name__)  # refuse a foreign term at trace time
        return None

    def func(self, terms, t0, y0, args):
        return terms.vf(t0, y0, args)

    def _finish(self, y0: State, y1: State, result):
        dense_info = dict(y0=y0, y1=y1)
        return y1, None, dense_info, None, result
