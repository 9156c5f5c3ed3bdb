"""The performance bar: the 8-link chain in float64, RK4 at dt = 1e-3.

`pj.simulate` exactly as a user calls it (saving only the end points), timed after
its first call: microseconds per step, compile time (first call minus a run), and
the ratio against the plain NumPy RK4 of `numpy_chain` in the same process, with
both final states compared so the two are known to compute the same thing.
"""

from __future__ import annotations

import time

import jax
import numpy as np

import particlejax as pj

from .numpy_chain import time_per_step


def _timed_simulate(scene, s0, t1, dt, repeats):
    """(trajectory, first-call seconds, median seconds of later calls)."""
    steps = round(t1 / dt)
    call = lambda: pj.simulate(scene, s0, t1, dt, save_every=steps)
    start = time.perf_counter()
    traj = jax.block_until_ready(call())
    first = time.perf_counter() - start
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        traj = jax.block_until_ready(call())
        times.append(time.perf_counter() - start)
    return traj, first, float(np.median(times))


def bar(
    *,
    links=8,
    dt=1e-3,
    t1=1.0,
    repeats=5,
    numpy_steps=1000,
    marginal=False,
    log=print,
) -> dict:
    """marginal: also time a 5x longer run; (T(5 t1) - T(t1)) / (4 t1 / dt) is the
    cost of a step without the fixed per-call cost (argument checks, dispatch)."""
    scene, s0 = pj.scenes.chain(links)
    steps = round(t1 / dt)
    traj, first, run = _timed_simulate(scene, s0, t1, dt, repeats)

    np_step, q_np = time_per_step(
        links,
        dt,
        numpy_steps,
        repeats=3,
        ks=float(scene.feedback.ks),
        kd=float(scene.feedback.kd),
    )
    # The same method over the same steps: compare where the NumPy run ended.
    check = pj.simulate(scene, s0, numpy_steps * dt, dt, save_every=numpy_steps)
    gap = float(np.max(np.abs(np.asarray(check.q[-1]) - q_np)))

    out = {
        "scene": f"pj.scenes.chain({links})",
        "dtype": str(traj.q.dtype),
        "solver": "pj.RK4",
        "dt": dt,
        "steps": steps,
        "us_per_step": 1e6 * run / steps,
        "compile_s": first - run,
        "first_call_s": first,
        "numpy_us_per_step": 1e6 * np_step,
        "speedup_vs_numpy": np_step / (run / steps),
        "numpy_vs_pj_final_q_gap": gap,
        "devices": [str(d) for d in jax.devices()],
    }
    if marginal:
        _, _, long = _timed_simulate(scene, s0, 5 * t1, dt, repeats)
        out["marginal_us_per_step"] = 1e6 * (long - run) / (4 * steps)
        out["per_call_overhead_ms"] = 1e3 * (run - (long - run) / 4)
        log(
            f"  marginal {out['marginal_us_per_step']:.1f} us/step, per-call "
            f"overhead {out['per_call_overhead_ms']:.2f} ms"
        )
    log(
        f"  chain({links}) float64 RK4 dt {dt:g}: {out['us_per_step']:.1f} us/step "
        f"(compile {out['compile_s']:.2f} s); NumPy {out['numpy_us_per_step']:.1f} "
        f"us/step: {out['speedup_vs_numpy']:.1f}x (same final q to {gap:.1e})"
    )
    return out
