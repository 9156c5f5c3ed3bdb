"""The methods the benchmark compares, and one compiled rollout for them all.

`rollout` is what `pj.simulate` runs (the same `pj.vector_field`, the same diffrax
call, the same non-finite event), with two differences that make a sweep cheap: dt
and the tolerances are traced values, so a whole dt or tolerance sweep compiles
once, and only a fixed grid of GRID + 1 states is saved. tests/test_bench.py checks
that it agrees with `pj.simulate`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import particlejax as pj
from particlejax.integrate import _nonfinite, _with_tolerances  # as simulate


@dataclasses.dataclass(frozen=True)
class Method:
    """A solver and how it steps.

    name: label in tables and charts.  make: builds the diffrax solver.
    adaptive: driven by a PIDController over tolerances (else fixed dt).
    evals: vector-field evaluations per step (None: count them, implicit solvers).
    fsal: first-same-as-last: one extra evaluation for the whole run.
    order: the order of convergence.  separable_only: SemiImplicitEuler.
    """

    name: str
    make: Callable[[], diffrax.AbstractSolver]
    adaptive: bool
    evals: int | None
    fsal: bool
    order: int
    separable_only: bool = False


METHODS = {
    m.name: m
    for m in [
        Method("Euler", diffrax.Euler, False, 1, False, 1),
        Method(
            "SemiImplicitEuler", diffrax.SemiImplicitEuler, False, 1, False, 1, True
        ),
        Method("Midpoint", diffrax.Midpoint, False, 2, False, 2),
        Method("Heun", diffrax.Heun, False, 2, False, 2),
        Method("RK4", pj.RK4, False, 4, False, 4),
        Method("Tsit5", diffrax.Tsit5, False, 6, True, 5),
        Method("Dopri8", diffrax.Dopri8, False, 13, True, 8),
        Method("Tsit5+PID", diffrax.Tsit5, True, 6, True, 5),
        Method("Dopri8+PID", diffrax.Dopri8, True, 13, True, 8),
        Method("Kvaerno5+PID", diffrax.Kvaerno5, True, None, False, 5),
        # The large-step integrators evaluate the forces, not the vector field
        # (no multiplier solve): evals counts force evaluations a step; their
        # projections' and linear solves' cost shows in the wall time only.
        Method("RATTLE", pj.RATTLE, False, 2, False, 2),
        Method("FastProjection", pj.FastProjection, False, 1, False, 1),
        Method("LinearlyImplicitEuler", pj.LinearlyImplicitEuler, False, 1, False, 1),
    ]
}


def evaluations(method: Method, steps: int, counted: int | None = None) -> int:
    """Vector-field evaluations of a run of `steps` steps: the counted number when
    given (adaptive and implicit runs are counted: a rejected step or a Newton
    iteration changes the total), else steps * stages (+ 1 for FSAL), which is
    exact at fixed steps (tests/test_bench.py checks it against the count)."""
    if counted is not None:
        return int(counted)
    if method.evals is None or method.adaptive:
        raise ValueError(f"{method.name}: evaluations must be counted")
    return int(steps) * method.evals + int(method.fsal)


class _Counter:
    """Evaluations reported from inside a compiled run. One instance for the
    process: it is a static argument, hashed by identity, so reusing it reuses the
    compilation."""

    n = 0

    def bump(self):
        self.n += 1


COUNTER = _Counter()


class Counting(eqx.Module):
    """A vector field that reports each evaluation to the host.

    Used in a separate, untimed run: the count is deterministic. A forward-mode
    Jacobian (an implicit solver's Newton matrix) counts one evaluation per column.
    """

    f: Callable
    counter: _Counter = eqx.field(static=True)

    def __call__(self, t, y, args):
        jax.debug.callback(self.counter.bump)
        return self.f(t, y, args)


def _terms(scene, solver, d, counter=None):
    f = pj.vector_field(scene, d)
    wrap = (lambda g: Counting(g, counter)) if counter is not None else (lambda g: g)
    if isinstance(solver, diffrax.SemiImplicitEuler):
        # As pj.simulate splits it: q moves with v, then v with a(q).
        acc = lambda t, q, args: f(t, pj.State(q, jnp.zeros_like(q))).v
        return (diffrax.ODETerm(lambda t, v, args: v), diffrax.ODETerm(wrap(acc)))
    return diffrax.ODETerm(wrap(f))


@eqx.filter_jit
def _solve(scene, state0, t1, dt, tol, ts, solver, adaptive, max_steps, counter):
    terms = _terms(scene, solver, state0.d, counter)
    if isinstance(solver, diffrax.SemiImplicitEuler):
        y0 = (state0.q, state0.v)
    else:
        y0 = state0
    if adaptive:
        controller = diffrax.PIDController(rtol=tol, atol=tol)
    else:
        controller = diffrax.ConstantStepSize()
        solver = _with_tolerances(solver, diffrax.ConstantStepSize(), state0.q.dtype)
    sol = diffrax.diffeqsolve(
        terms,
        solver,
        0.0,
        t1,
        dt,
        y0,
        saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=controller,
        event=diffrax.Event(_nonfinite),
        max_steps=max_steps,
        throw=False,
    )
    q, v = sol.ys if isinstance(sol.ys, tuple) else (sol.ys.q, sol.ys.v)
    ok = sol.result == diffrax.RESULTS.successful
    return q, v, sol.stats["num_steps"], ok


def rollout(
    scene,
    state0,
    t1: float,
    ts,
    method: Method,
    *,
    dt: float,
    tol: float | None = None,
    max_steps: int = 1 << 18,
    counter: _Counter | None = None,
):
    """One run of `method`: (q (K, n, d), v (K, n, d), steps (), ok ()), saved at
    `ts` (K,). dt: the fixed step, or the first step of an adaptive run with
    PIDController(rtol = atol = tol). Runs already compiled for the same scene
    structure and method reuse the compilation whatever dt and tol are."""
    dtype = state0.q.dtype
    tol = jnp.asarray(1e-6 if tol is None else tol, dtype)
    # Resolved on the concrete scene, as pj.simulate resolves it: inside _solve's
    # trace the indices are traced and Auto could not see the structure.
    scene = scene.resolved(state0.d)
    return _solve(
        scene,
        state0,
        jnp.asarray(t1, dtype),
        jnp.asarray(dt, dtype),
        tol,
        jnp.asarray(ts, dtype),
        method.make(),
        method.adaptive,
        int(max_steps),
        counter,
    )


def count_evaluations(
    scene, state0, t1, ts, method, *, dt, tol=None, max_steps=1 << 18
):
    """Run once with the counting vector field: the number of evaluations."""
    COUNTER.n = 0
    out = rollout(
        scene,
        state0,
        t1,
        ts,
        method,
        dt=dt,
        tol=tol,
        max_steps=max_steps,
        counter=COUNTER,
    )
    jax.block_until_ready(out)
    return COUNTER.n


def applies(method: Method, separable: bool) -> bool:
    return separable or not method.separable_only


def order_slope(dts, errors) -> float:
    """The least-squares slope of log error against log dt."""
    x, y = np.log(np.asarray(dts)), np.log(np.asarray(errors))
    return float(np.polyfit(x, y, 1)[0])
