"""What the position-level integrators share: the scene behind a diffrax term, the
constraint residual, the velocity projection, the convergence tolerance and the
sub-steps a step is split into.

Every linear system here is the multiplier system's own, (J W J^T) x = b, solved
by `scene.multipliers.solve` (Tridiagonal for a chain, Dense for small scenes, the
sparse CG for cloths), so the projections reuse its pattern and preconditioner.
"""

from __future__ import annotations

from typing import ClassVar

import diffrax
import jax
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


def solve(scene: Scene, jac, b, rtol=None):
    """x, shape (m,), with (J W J^T) x = b, and its `Info`, by the scene's
    multiplier solver (`loosened` to the relative residual rtol unless None)."""
    solver = scene.multipliers if rtol is None else scene.multipliers.loosened(rtol)
    return solver.solve(jac, scene.inverse_mass, b)


def project_velocity(scene: Scene, q, v, rtol=None):
    """v - W J^T x with (J W J^T) x = J v: the M-orthogonal projection of v, shape
    (n, d), onto the tangent space J(q) v = 0 (to the solve's relative residual
    rtol; None: the scene's solver as configured)."""
    jac = jacobian(scene, q, v)
    if jac.m == 0:
        return v
    x, _ = solve(scene, jac, jac.Cdot, rtol)
    return v - scene.inverse_mass[:, None] * jac.rmv(x)


def default_tol(q):
    """|C| met by the projection when `tol` is None: eps**0.75 of the dtype times
    the scene's scale (1.8e-12 in float64, 6.6e-6 in float32, per metre of extent)."""
    eps = float(jnp.finfo(q.dtype).eps)
    return eps**0.75 * (1 + jnp.max(jnp.abs(q), initial=0.0))


def _positive_or_none(who, name, value, below=None):
    bad = value is not None and (
        isinstance(value, bool)
        or not isinstance(value, (int, float))
        or not value > 0
        or (below is not None and not value < below)
    )
    if bad:
        bound = "" if below is None else f" and < {below}"
        raise ValueError(
            f"{who}.{name}: must be a number > 0{bound} or None, got {value!r}"
        )


def _count(who, name, value):
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{who}.{name}: must be an int >= 1, got {value!r}")


def check_options(who: str, tol, max_iters, substeps=1, solve_rtol=None) -> None:
    _positive_or_none(who, "tol", tol)
    _count(who, "max_iters", max_iters)
    _count(who, "substeps", substeps)
    _positive_or_none(who, "solve_rtol", solve_rtol, below=1)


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

    A step of h is taken as `substeps` equal sub-steps (field of the subclass),
    each projected to its tolerance: the step the user asked for stays the step
    diffrax takes and saves, while the projection works on a predictor h^2 /
    substeps^2 closer to the manifold. Subclasses give `_substep`.

    Dense output is linear between steps (saves are taken at steps, exactly).
    """

    term_structure: ClassVar = diffrax.AbstractTerm
    interpolation_cls: ClassVar = diffrax.LocalLinearInterpolation

    def _substep(self, scene: Scene, t0, t1, y0: State, warm, last: bool):
        """(y1, error, tol, warm1): one sub-step from t0 to t1, the final max |C|
        of its projection, the tolerance it had to meet, and what the next
        sub-step starts from (`_warm_start`). last: the step's final sub-step
        (whose state diffrax saves)."""
        raise NotImplementedError

    def prepared(self, scene: Scene, state0: State) -> AbstractProjection:
        """This solver ready for this resolved scene: `pj.simulate` calls it
        once, on the concrete scene, before anything is traced (as
        `Scene.resolved` prepares the multiplier solver). Itself by default."""
        return self

    def _warm_start(self, scene: Scene, y0: State):
        """What the first sub-step of a rollout starts from (None: nothing)."""
        return None

    def init(self, terms, t0, t1, y0, args):
        return self._warm_start(scene_of(terms, type(self).__name__), y0)

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        del made_jump, args
        scene = scene_of(terms, type(self).__name__)
        k = self.substeps
        warm = solver_state
        worst = jnp.zeros((), y0.q.dtype)
        y = y0
        if k > 1:
            h = (t1 - t0) / k

            def one(carry, j):
                y, warm, worst = carry
                j = j.astype(jnp.result_type(h))
                y, error, tol, warm = self._substep(
                    scene, t0 + j * h, t0 + (j + 1) * h, y, warm, False
                )
                # The worst sub-step decides the step: error relative to its tol.
                return (y, warm, jnp.maximum(worst, error / tol)), None

            (y, warm, worst), _ = jax.lax.scan(one, (y, warm, worst), jnp.arange(k - 1))
            t0 = t0 + (k - 1) * h
        y1, error, tol, warm = self._substep(scene, t0, t1, y, warm, True)
        result = outcome(jnp.maximum(worst, error / tol), 1.0)
        return y1, None, dict(y0=y0, y1=y1), warm, result

    def func(self, terms, t0, y0, args):
        return terms.vf(t0, y0, args)
