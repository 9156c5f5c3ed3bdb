"""Work against precision: every method over a sweep of dt (or tolerance) on every
reference problem.

One record a run: final-time error, error over the saved grid, max |C|, energy
error, wall time per simulated second (median of repeats after compiling),
vector-field evaluations, steps, and whether the run finished.
"""

from __future__ import annotations

import math
import time

import jax
import numpy as np

import particlejax as pj

from .methods import METHODS, applies, count_evaluations, evaluations, rollout
from .problems import GRID, Problem

# Fixed-step runs take N = GRID * 2**k steps, so the saved grid falls on steps.
FULL_STEPS = [GRID * 2**k for k in range(0, 10)]
QUICK_STEPS = [GRID * 2**k for k in (1, 2, 3, 4)]
FULL_TOLS = [10.0**-k for k in range(3, 13)]
QUICK_TOLS = [1e-4, 1e-7, 1e-10]
# Kvaerno5's Newton iterations make tight tolerances costly; 1e-9 is plenty to
# place it on the chart.
FULL_IMPLICIT_TOLS = [10.0**-k for k in range(3, 10)]
QUICK_IMPLICIT_TOLS = [1e-4, 1e-6]


def timed(fn, repeats: int):
    """(result, first-call seconds, median seconds of `repeats` further calls)."""
    start = time.perf_counter()
    out = jax.block_until_ready(fn())
    first = time.perf_counter() - start
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - start)
    return out, first, float(np.median(times))


def measure(problem: Problem, q, v) -> dict:
    """Errors of one run's saved grid, q and v of shape (K, n, d)."""
    traj = pj.Trajectory(jax.numpy.asarray(problem.ts), q, v)
    qn = np.asarray(q)
    c = np.asarray(pj.violation(problem.scene, traj)[0])
    e = np.asarray(pj.energy(problem.scene, traj))
    return {
        "error": float(np.max(np.abs(qn[-1] - problem.q_final))),
        "trajectory_error": float(np.max(np.abs(qn - problem.q_ref))),
        "max_violation": float(np.max(c)),
        "energy_error": float(np.max(np.abs(e - problem.e_ref))),
    }


def run_one(problem: Problem, method, *, dt, tol=None, repeats=3, compile_s=None):
    """One record; `compile_s` is filled from the first call when not known."""
    args = (problem.scene, problem.state0, problem.t1, problem.ts, method)
    fn = lambda: rollout(*args, dt=dt, tol=tol)
    (q, v, steps, ok), first, median = timed(fn, repeats)
    steps, ok = int(steps), bool(ok)
    counted = None
    if method.evals is None or method.adaptive:
        counted = count_evaluations(*args, dt=dt, tol=tol)
    record = {
        "problem": problem.name,
        "method": method.name,
        "adaptive": method.adaptive,
        "dt": None if method.adaptive else dt,
        "tol": tol,
        "steps": steps,
        "evaluations": evaluations(method, steps, counted),
        "ok": ok,
        "wall_s": median,
        "wall_per_sim_s": median / problem.t1,
        "first_call_s": first,
    }
    if ok:
        record.update(measure(problem, q, v))
    else:
        record.update(
            error=math.inf,
            trajectory_error=math.inf,
            max_violation=math.inf,
            energy_error=math.inf,
        )
    return record


def sweep(problem: Problem, method, *, quick: bool, repeats: int, log=print):
    """Every setting of `method` on `problem`: a list of records."""
    if method.adaptive:
        tols = (
            (QUICK_IMPLICIT_TOLS if quick else FULL_IMPLICIT_TOLS)
            if method.evals is None
            else (QUICK_TOLS if quick else FULL_TOLS)
        )
        settings = [dict(dt=problem.t1 / GRID, tol=t) for t in tols]
    else:
        settings = [
            dict(dt=problem.t1 / n) for n in (QUICK_STEPS if quick else FULL_STEPS)
        ]
    records = []
    for s in settings:
        r = run_one(problem, method, repeats=repeats, **s)
        records.append(r)
        log(
            f"  {problem.name:16s} {method.name:18s} "
            + (f"tol {s['tol']:.0e}" if method.adaptive else f"dt {s['dt']:.2e}")
            + f"  err {r['error']:.2e}  evals {r['evaluations']:7d}  "
            f"{1e3 * r['wall_per_sim_s']:8.2f} ms/sim-s"
        )
        if not r["ok"] and method.adaptive:
            break  # tighter tolerances will not finish either
        if r["ok"] and r["error"] < 1e-12:
            break  # at round-off: smaller steps or tolerances only cost more
    return records


def run(problems, *, quick: bool, repeats: int, methods=None, log=print) -> list[dict]:
    records = []
    for problem in problems:
        for name in methods or METHODS:
            method = METHODS[name]
            if applies(method, problem.separable):
                records.extend(
                    sweep(problem, method, quick=quick, repeats=repeats, log=log)
                )
    return records
