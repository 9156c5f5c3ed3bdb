"""Long-time energy error: the double pendulum, RK4 (with the default Baumgarte
feedback) against RATTLE (symplectic), float64, dt = 0.01.

    python -m particlejax.bench.energy_drift [--t1 200] [--out DIR]
    python -m particlejax.bench.energy_drift --t1 1e4      # the full horizon

Writes DIR/energy_drift.json (|E - E0| on a grid of 500 times, each method) and
DIR/energy_drift.png (log |E - E0| against t).
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import numpy as np


def run(t1: float, dt: float = 0.01, saves: int = 500, log=print) -> dict:
    import particlejax as pj

    scene, s0 = pj.scenes.double_pendulum()
    steps = round(t1 / dt)
    every = max(steps // saves, 1)
    steps = every * (steps // every)
    t1 = steps * dt
    out = {"t1": t1, "dt": dt, "methods": {}}
    for name, solver in (("RK4 + Baumgarte", pj.RK4()), ("RATTLE", pj.RATTLE())):
        start = time.perf_counter()
        traj = pj.simulate(scene, s0, t1, dt, solver=solver, save_every=every)
        e = np.asarray(pj.energy(scene, traj))
        wall = time.perf_counter() - start
        err = np.abs(e - e[0])
        out["methods"][name] = {
            "t": np.asarray(traj.t).tolist(),
            "energy_error": err.tolist(),
            "wall_s": wall,
        }
        log(
            f"  {name}: max |E - E0| {err.max():.2e} over {t1:g} s "
            f"(first tenth {err[: len(err) // 10].max():.2e}, last tenth "
            f"{err[-len(err) // 10 :].max():.2e}), {wall:.1f} s"
        )
    return out


def chart(result: dict):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7, 4.5), layout="constrained")
    ax = fig.add_subplot()
    for name, r in result["methods"].items():
        t, err = np.asarray(r["t"]), np.asarray(r["energy_error"])
        keep = (t > 0) & (err > 0)
        ax.loglog(t[keep], err[keep], label=name, linewidth=1)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("|E - E0| (J)")
    ax.set_title(
        f"Double pendulum, dt = {result['dt']:g}: energy error over {result['t1']:g} s"
    )
    ax.grid(True, which="major", alpha=0.3)
    ax.legend()
    return fig


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m particlejax.bench.energy_drift")
    p.add_argument("--t1", type=float, default=200.0)
    p.add_argument("--dt", type=float, default=0.01)
    p.add_argument("--out", default="bench-results")
    args = p.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    result = run(args.t1, args.dt)
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "energy_drift.json"), "w") as f:
        json.dump(result, f)
    chart(result).savefig(os.path.join(args.out, "energy_drift.png"), dpi=110)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
