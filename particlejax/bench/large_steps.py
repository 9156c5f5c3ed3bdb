"""Large steps: the rod cloth at animation frame rate (dt = 1/60 s).

    python -m particlejax.bench.large_steps [--sizes 32 100] [--seconds 10 1]
        [--substeps 10 10] [--solve-rtol 0.1] [--repeats 1] [--strain 1e-3]
        [--multipliers auto block-tridiagonal] [--no-rk4] [--no-mujoco] [--float32]
        [--out DIR]

For each n x n rod cloth (`pj.scenes.cloth(n, n)`, float64, or float32 with
--float32): `pj.FastProjection` at dt = 1/60 with `--substeps` sub-steps a
frame, its Newton directions solved
to the relative residual `--solve-rtol`, and the projection tolerance set to a
relative rod strain of `--strain`: wall time per frame (median of the repeats,
compile excluded), the largest rod strain at any frame, and the Newton
iterations and multiplier-solve iterations (CG's) per frame, counted on a sample
of frames re-run whole; with `--multipliers`, once per multiplier solver (the
scene's default CG, the direct `block-tridiagonal`). Beside it, in
the same run: `pj.RK4()` at its largest stable dt from a short list (per frame
of 1/60 s), and MuJoCo's own flex cloth with the same points, total mass and two
corner pins (`flexcomp` grid, elastic stretch, its `discrete` integrator),
skipped when mujoco is absent. The machine is shared: the load average is
recorded with the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

FRAME = 1 / 60


def _strain(scene, q):
    import jax.numpy as jnp

    rod = scene.constraints[1]
    d = jnp.linalg.norm(q[..., rod.i, :] - q[..., rod.j, :], axis=-1)
    return jnp.max(jnp.abs(d / rod.length - 1), axis=-1)


def fast_projection(
    n: int,
    seconds: float,
    strain: float,
    repeats: int,
    max_iters=1000,
    substeps=10,
    solve_rtol=0.1,
    multipliers="auto",
    log=print,
):
    """FastProjection on the n x n rod cloth for `seconds` at dt = 1/60, its
    multiplier solves by the registered solver named `multipliers`."""
    import jax

    import particlejax as pj

    chosen = pj.multipliers.solvers()[multipliers]()
    scene, state0 = pj.scenes.cloth(n, n, multipliers=chosen)
    spacing = float(scene.constraints[1].length[0])
    solver = pj.FastProjection(
        tol=strain * spacing,
        max_iters=max_iters,
        substeps=substeps,
        solve_rtol=solve_rtol,
    )
    run = lambda: pj.simulate(scene, state0, seconds, FRAME, solver=solver, throw=False)
    start = time.perf_counter()
    traj = jax.block_until_ready(run())
    first = time.perf_counter() - start
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        traj = jax.block_until_ready(run())
        # Per frame actually taken: a failed run stops early.
        frames = max(1, round(float(traj.status.t) / FRAME))
        times.append((time.perf_counter() - start) / frames)
    ok = bool(traj.status.ok)
    done = traj.completed()
    row = {
        "method": "FastProjection",
        "multipliers": type(scene.resolved(3).multipliers).__name__,
        "n": n,
        "dt": FRAME,
        "substeps": substeps,
        "solve_rtol": solve_rtol,
        "seconds": seconds,
        "completed": ok,
        "failed_at": None if ok else float(traj.status.t),
        "ms_per_frame": 1e3 * float(np.median(times)),
        "first_call_s": first,
        "max_strain": float(np.max(np.asarray(_strain(scene, done.q)))),
    }
    row.update(_iterations(scene, done, solver))
    log(f"  FastProjection {n}x{n} ({row['multipliers']}): {row}")
    return row


def _iterations(scene, traj, solver, samples: int = 12):
    """Newton iterations and multiplier-solve iterations (CG's, 0 for a direct
    solve) per frame, counted by re-running `samples` saved frames whole: every
    sub-step's projection, and the last one's velocity projection, as
    `FastProjection` takes them."""
    import jax
    import jax.numpy as jnp

    import particlejax as pj
    from particlejax.integrators import _base
    from particlejax.integrators.fast_projection import _fast_projection

    scene = scene.resolved(3)
    w = scene.inverse_mass[:, None]
    k = solver.substeps
    h = FRAME / k

    @jax.jit
    def frame(q, v):
        def sub(carry, _):
            q0, v0 = carry
            force = pj.applied_force(scene, 0.0, pj.State(q0, v0))
            v_free = v0 + h * w * force
            q1, _, newton, solves = _fast_projection(
                scene, q0 + h * v_free, solver.tol, solver.max_iters, solver.solve_rtol
            )
            return (q1, (q1 - q0) / h), (newton, solves)

        (q1, v1), (newton, solves) = jax.lax.scan(sub, (q, v), None, length=k)
        jac = _base.jacobian(scene, q1, v1)
        _, info = _base.solve(scene, jac, jac.Cdot, solver.solve_rtol)
        return jnp.sum(newton), jnp.sum(solves) + info.iterations, jnp.max(newton)

    rows = np.unique(np.linspace(0, len(traj) - 2, samples).astype(int))
    counts = np.asarray([frame(traj.q[r], traj.v[r]) for r in rows], dtype=float)
    newton, solves, worst = counts.T
    return {
        "newton_per_frame": float(newton.mean()),
        "newton_per_substep_max": int(worst.max()),
        "solve_iterations_per_frame": float(solves.mean()),
        "solve_iterations_per_solve": float(solves.sum() / (newton.sum() + len(rows))),
    }


def rk4(n: int, seconds: float, dts=(1e-3, 5e-4, 2.5e-4), log=print):
    """RK4 at the largest dt of `dts` that completes `seconds`, per 1/60 s frame."""
    import jax

    import particlejax as pj

    scene, state0 = pj.scenes.cloth(n, n)
    for dt in dts:

        def run(dt=dt):
            every = max(1, round(FRAME / dt))
            return pj.simulate(
                scene, state0, seconds, dt, throw=False, save_every=every
            )

        jax.block_until_ready(run())
        start = time.perf_counter()
        traj = jax.block_until_ready(run())
        wall = time.perf_counter() - start
        row = {
            "method": "RK4",
            "n": n,
            "dt": dt,
            "seconds": seconds,
            "completed": bool(traj.status.ok),
            "failed_at": None if bool(traj.status.ok) else float(traj.status.t),
            "ms_per_frame": 1e3 * wall / float(traj.status.t) * FRAME,
            "max_strain": float(np.max(np.asarray(_strain(scene, traj.completed().q)))),
        }
        log(f"  RK4 {n}x{n}: {row}")
        if row["completed"]:
            return row
    return row


def mujoco_flex(n: int, seconds: float, young: float = 1e7, log=print):
    """MuJoCo's flex cloth at dt = 1/60: ms per frame and max edge strain, or None
    when mujoco is absent."""
    try:
        import mujoco
    except ImportError:
        return None
    spacing = 1.0 / (n - 1)

    def model(pins):
        xml = (
            f'<mujoco><option timestep="{FRAME}" integrator="discrete" '
            'gravity="0 0 -9.81"><flag contact="disable"/></option><worldbody>'
            f'<flexcomp name="cloth" type="grid" count="{n} {n} 1" '
            f'spacing="{spacing} {spacing} {spacing}" mass="1" radius="0.001" dim="2">'
            f'<elasticity young="{young}" poisson="0" thickness="1e-3" '
            'elastic2d="stretch" damping="1e-3"/>'
            f'<pin id="{pins}"/></flexcomp></worldbody></mujoco>'
        )
        return mujoco.MjModel.from_xml_string(xml)

    m = model("0")
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    x = d.flexvert_xpos.copy()
    edge = np.where(np.isclose(x[:, 1], x[:, 1].min()))[0]  # one edge of the grid
    a, b = edge[np.argmin(x[edge, 0])], edge[np.argmax(x[edge, 0])]
    m = model(f"{a} {b}")
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    ends = m.flex_edge.reshape(-1, 2)
    length = lambda x: np.linalg.norm(x[ends[:, 0]] - x[ends[:, 1]], axis=1)
    rest = length(d.flexvert_xpos)
    frames = int(round(seconds / FRAME))
    worst, wall = 0.0, 0.0
    for _ in range(frames):
        start = time.perf_counter()
        mujoco.mj_step(m, d)
        wall += time.perf_counter() - start
        worst = max(worst, float(np.max(np.abs(length(d.flexvert_xpos) / rest - 1))))
    row = {
        "method": f"MuJoCo flex (discrete, young={young:g})",
        "n": n,
        "dt": FRAME,
        "seconds": seconds,
        "completed": bool(np.all(np.isfinite(d.flexvert_xpos))),
        "ms_per_frame": 1e3 * wall / frames,
        "max_strain": worst,
    }
    log(f"  MuJoCo {n}x{n}: {row}")
    return row


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m particlejax.bench.large_steps")
    p.add_argument("--sizes", type=int, nargs="+", default=[32, 100])
    p.add_argument("--seconds", type=float, nargs="+", default=[10.0, 1.0])
    p.add_argument("--rk4-seconds", type=float, default=0.5)
    p.add_argument("--strain", type=float, default=1e-3)
    p.add_argument("--substeps", type=int, nargs="+", default=[10])
    p.add_argument("--solve-rtol", type=float, default=0.1)
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--max-iters", type=int, default=1000)
    p.add_argument(
        "--multipliers",
        nargs="+",
        default=["auto"],
        help="multiplier solvers to run FastProjection with, by registered name "
        "(auto: the scene's default, the sparse CG for these cloths; "
        "block-tridiagonal: the direct block Cholesky)",
    )
    p.add_argument("--no-rk4", action="store_true")
    p.add_argument("--no-mujoco", action="store_true")
    p.add_argument(
        "--float32",
        action="store_true",
        help="run particlejax in float32 (x64 off; MuJoCo computes in float64 "
        "whatever this says); the default is float64",
    )
    p.add_argument("--out", default="bench-results")
    args = p.parse_args(argv)
    seconds = args.seconds + args.seconds[-1:] * (len(args.sizes) - len(args.seconds))
    subs = args.substeps + args.substeps[-1:] * (len(args.sizes) - len(args.substeps))

    import jax

    jax.config.update("jax_enable_x64", not args.float32)
    dtype = "float32" if args.float32 else "float64"
    rows = []
    load = os.getloadavg()[0]
    print(
        f"large steps: {dtype}, load average {load:.1f} on {os.cpu_count()} cores",
        flush=True,
    )
    for n, s, k in zip(args.sizes, seconds, subs, strict=False):
        for name in args.multipliers:
            rows.append(
                fast_projection(
                    n,
                    s,
                    args.strain,
                    args.repeats,
                    args.max_iters,
                    k,
                    args.solve_rtol,
                    name,
                )
            )
        if not args.no_mujoco:
            row = mujoco_flex(n, s)
            if row is not None:
                rows.append(row)
        if not args.no_rk4 and n <= 32:
            rows.append(rk4(n, args.rk4_seconds))
    result = {
        "dtype": dtype,
        "load_average": load,
        "strain_tolerance": args.strain,
        "max_iters": args.max_iters,
        "solve_rtol": args.solve_rtol,
        "rows": rows,
    }
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "large_steps.json"), "w") as f:
        json.dump(result, f, indent=1)
    print(
        f"{'method':38} {'n':>4} {'dt':>9} {'ms/frame':>9} {'max strain':>10} ok "
        "newton/frame solve-iterations/frame"
    )
    for r in rows:
        method = r["method"] + (f" ({r['multipliers']})" if "multipliers" in r else "")
        counts = (
            f" {r['newton_per_frame']:.1f} {r['solve_iterations_per_frame']:.0f}"
            if "newton_per_frame" in r
            else ""
        )
        print(
            f"{method:38} {r['n']:4d} {r['dt']:9.3g} {r['ms_per_frame']:9.2f} "
            f"{r['max_strain']:10.2e} {r['completed']}{counts}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
