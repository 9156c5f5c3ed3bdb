"""Constraint drift against Baumgarte feedback (ks, kd).

The 8-link chain, released horizontally, RK4 at dt = 1e-3 and 1e-2, float64, over
100 s (dt = 1e-3 over 10 s with --quick), for a set of gains including none at
all. For each: max |C| and max |J v| over the run, |C| on a grid of times (for the
chart), the energy drift, and whether the run finished. The library default
(`pj.Baumgarte()`) is
chosen from this table.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

import particlejax as pj

from .methods import METHODS, rollout

DTS = (1e-3, 1e-2)
# (ks, kd): none; damping only; stiffness only; critically damped kd = 2 sqrt(ks)
# over five decades of ks. ks = 1e6 puts the feedback's own rate sqrt(ks) = 1e3
# at w dt = 1, near where it starts to cost accuracy at this dt.
FULL_GAINS = [(0.0, 0.0), (0.0, 20.0), (100.0, 0.0)] + [
    (ks, 2 * math.sqrt(ks)) for ks in (1.0, 10.0, 100.0, 1e3, 1e4, 1e5, 1e6)
]
# none, the old defaults, the chosen defaults
QUICK_GAINS = [(0.0, 0.0), (100.0, 20.0), (1e3, 2 * math.sqrt(1e3))]


def run_gains(ks, kd, *, t1, dt, links=8, saves=201):
    """One rollout of the chain with Baumgarte(ks, kd): a summary and |C|(t)."""
    scene, s0 = pj.scenes.chain(links)
    scene = pj.Scene(
        scene.mass, scene.forces, scene.constraints, feedback=pj.Baumgarte(ks, kd)
    )
    ts = np.linspace(0.0, t1, saves)
    steps = math.ceil(t1 / dt)
    q, v, _, ok = rollout(
        scene,
        s0,
        t1,
        ts,
        METHODS["RK4"],
        dt=dt,
        max_steps=1 << 18 if steps < 1 << 18 else steps + 8,
    )
    traj = pj.Trajectory(jnp.asarray(ts), q, v)
    c, cdot = (np.asarray(x) for x in pj.violation(scene, traj))
    e = np.asarray(pj.energy(scene, traj))
    finite = np.isfinite(c)
    return {
        "ks": ks,
        "kd": kd,
        "dt": dt,
        "ok": bool(ok),
        "max_violation": float(np.max(c)),
        "final_violation": float(c[-1]),
        "max_velocity_violation": float(np.max(cdot)),
        "energy_drift": float(np.max(np.abs(e - e[0]))),
        "t": ts[finite].tolist(),
        "violation": c[finite].tolist(),
    }


def study(*, quick: bool, log=print) -> dict:
    t1 = 10.0 if quick else 100.0
    rows = []
    for dt in DTS[:1] if quick else DTS:
        for ks, kd in QUICK_GAINS if quick else FULL_GAINS:
            row = run_gains(ks, kd, t1=t1, dt=dt)
            rows.append(row)
            log(
                f"  dt {dt:.0e} Baumgarte ks {ks:8.3g} kd {kd:8.3g}: "
                f"max |C| {row['max_violation']:.2e}  "
                f"max |J v| {row['max_velocity_violation']:.2e}  "
                f"energy drift {row['energy_drift']:.2e}"
                + ("" if row["ok"] else "  (blew up)")
            )
    default = pj.Baumgarte()
    return {
        "links": 8,
        "dts": list(DTS[:1] if quick else DTS),
        "t1": t1,
        "solver": "RK4",
        "default": {"ks": float(default.ks), "kd": float(default.kd)},
        "rows": rows,
    }
