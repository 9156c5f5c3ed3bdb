"""Scaling benchmark: time per RK4 step (dt = 1e-3) against the number of
links of a 2D chain and the size of a cloth, for each multiplier solver, beside a
plain NumPy chain and MuJoCo's RK4 on the equivalent 2D hinge chain, all in one
process. Also compile times, CG iterations per solve, the fitted exponent of time
against N, ensemble throughput and the peak memory of a large cloth rollout.

    python -m particlejax.bench --scale [--quick] [--out DIR]
        [--device auto|cpu|gpu] [--dtype float64|float32]

--device: where the chains, cloths and ensembles run (default auto: a GPU when JAX
sees one, else the CPU; asking for gpu where there is none runs on the CPU and
says so); the device is recorded in scale.json. MuJoCo runs on the CPU always.
--dtype: float64 (default) or float32 (every array of the scenes and states).

Medians over repeats, after compile. MuJoCo (the optional `bench` extra) is
skipped, with a note, when it is not installed.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import textwrap
import time

import numpy as np

DT = 1e-3


def _setup(dtype="float64"):
    import jax

    jax.config.update("jax_enable_x64", dtype == "float64")
    import particlejax as pj

    return jax, pj


def pick_device(jax, want: str, log):
    """(the device to run on, a note): a GPU for auto or gpu when JAX has one,
    else the CPU (for gpu, with a note that says so)."""
    try:
        gpus = jax.devices("gpu")
    except RuntimeError:
        gpus = []
    if want in ("auto", "gpu") and gpus:
        return gpus[0], None
    note = "no GPU visible to JAX: running on the CPU" if want == "gpu" else None
    if note:
        log(note)
    return jax.devices("cpu")[0], note


def _time_rollout(pj, jax, scene, state0, steps, repeats, last=None, **options):
    """(compile seconds, median seconds per step) of `steps` RK4 steps; `last`, a
    list, receives the final state."""

    def run():
        traj = pj.simulate(scene, state0, steps * DT, DT, save_every=steps, **options)
        if last is not None:
            last[:] = [traj.state()]
        return jax.block_until_ready(traj.q)

    start = time.perf_counter()
    run()
    first = time.perf_counter() - start
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        times.append(time.perf_counter() - start)
    per_step = float(np.median(times)) / steps
    return max(first - per_step * steps, 0.0), per_step


def _steps_for(n_rows: int, quick: bool) -> int:
    """Enough steps for a run of ~0.2 s or more at the sizes we expect."""
    steps = int(np.clip(200_000 / max(n_rows, 1), 20, 4000))
    return max(steps // 4, 10) if quick else steps


def cloth(pj, rows, cols, solver):
    """A rows x cols cloth of rods in the vertical plane, top corners pinned at 0.8
    of its width so the top row sags (a taut row is singular), projected onto C = 0.
    """
    import jax.numpy as jnp

    idx = np.arange(rows * cols).reshape(rows, cols)
    i = np.concatenate([idx[:, :-1].ravel(), idx[:-1, :].ravel()])
    j = np.concatenate([idx[:, 1:].ravel(), idx[1:, :].ravel()])
    x, y = np.meshgrid(np.arange(cols, dtype=float), -np.arange(rows, dtype=float))
    h = 1.0 / max(cols - 1, 1)
    q = np.stack([x.ravel(), y.ravel()], 1) * h
    corners = np.array([idx[0, 0], idx[0, -1]])
    pins = q[corners] * np.array([0.8, 1.0])
    scene = pj.Scene(
        jnp.ones(rows * cols),
        [pj.Gravity([0.0, -9.81])],
        [pj.Rod(i, j, h), pj.Pin(corners, pins)],
        multipliers=pj.Dense() if rows * cols <= 1024 else solver,
    )
    # Projected with the direct solve: Gauss-Newton from a grid far off C = 0.
    state0 = pj.project(scene, pj.State(jnp.asarray(q)), iterations=30)
    import equinox as eqx

    return eqx.tree_at(lambda s: s.multipliers, scene, solver), state0


def mujoco_chain_xml(n: int, dt: float = DT) -> str:
    """MJCF of an n-link planar hinge chain of unit point masses and unit links,
    MuJoCo's RK4 at the step dt, no contacts: the equivalent of pj.scenes.chain(n)."""
    body = ""
    for _ in range(n):
        body = (
            '<body pos="1 0 0"><joint type="hinge" axis="0 1 0"/>'
            '<inertial pos="1 0 0" mass="1" diaginertia="1e-9 1e-9 1e-9"/>'
            + body
            + "</body>"
        )
    body = body.replace('<body pos="1 0 0">', '<body pos="0 0 0">', 1)
    return (
        f'<mujoco><option timestep="{dt}" integrator="RK4" gravity="0 0 -9.81">'
        '<flag contact="disable"/></option><worldbody>' + body + "</worldbody></mujoco>"
    )


def mujoco_chain_step(n: int, steps: int, repeats: int):
    """Median seconds per RK4 step of MuJoCo on an n-link planar hinge chain of
    unit point masses and unit links, or None when mujoco is absent."""
    try:
        import mujoco
    except ImportError:
        return None
    try:
        model = mujoco.MjModel.from_xml_string(mujoco_chain_xml(n))
    except Exception:  # e.g. a parser limit at very deep nesting
        return None
    data = mujoco.MjData(model)
    mujoco.mj_step(model, data, nstep=10)
    times = []
    for _ in range(repeats):
        mujoco.mj_resetData(model, data)
        start = time.perf_counter()
        mujoco.mj_step(model, data, nstep=steps)
        times.append((time.perf_counter() - start) / steps)
    return float(np.median(times))


def _fit_exponent(ns, times):
    ns, times = np.asarray(ns, float), np.asarray(times, float)
    keep = np.isfinite(times) & (ns >= 128)
    if keep.sum() < 2:
        return None
    return float(np.polyfit(np.log(ns[keep]), np.log(times[keep]), 1)[0])


def chains(jax, pj, quick, repeats, log):
    from .numpy_chain import time_per_step as numpy_step

    ns = [1, 2, 8, 32, 128] if quick else [1, 2, 8, 32, 128, 1024, 8192]
    solvers = {"Tridiagonal": pj.Tridiagonal(), "Dense": pj.Dense(), "CG": pj.CG()}
    rows = []
    for n in ns:
        scene0, state0 = pj.scenes.chain(n)
        steps = _steps_for(n, quick)
        row = {"system": "chain", "N": n, "steps": steps}
        for name, solver in solvers.items():
            if (name == "Dense" and n > 128) or (name == "CG" and n > 1024):
                # Dense assembles (m, m), m^3 to factor; CG on a chain costs a few
                # tridiagonal solves (each iteration a gather plus the same
                # tridiagonal solve; figures in README, "Scale"): skipped beyond.
                row[name] = None
                continue
            import equinox as eqx

            scene = eqx.tree_at(lambda s: s.multipliers, scene0, solver)
            compile_s, per_step = _time_rollout(pj, jax, scene, state0, steps, repeats)
            row[name] = per_step
            row[f"{name}_compile_s"] = compile_s
            if name == "CG":
                row["CG_iterations"] = int(pj.solve_info(scene, 0.0, state0).iterations)
            log(
                f"chain N={n:5d} {name:11s} {per_step * 1e6:10.2f} us/step  "
                f"compile {compile_s:.2f} s"
            )
        ks, kd = float(scene0.feedback.ks), float(scene0.feedback.kd)
        np_steps = max(steps // 10, 10) if n <= 1024 else 5
        row["NumPy"], _ = (
            numpy_step(n, DT, np_steps, repeats, ks=ks, kd=kd)
            if n <= 1024
            else (None, None)
        )
        row["MuJoCo"] = mujoco_chain_step(n, steps, repeats)
        best = min(v for k, v in row.items() if k in solvers and v)
        for other in ("NumPy", "MuJoCo"):
            if row[other]:
                row[f"best_over_{other}"] = best / row[other]
        log(
            f"chain N={n:5d} NumPy {_us(row['NumPy'])}  MuJoCo {_us(row['MuJoCo'])}  "
            "best particlejax / MuJoCo = "
            f"{row.get('best_over_MuJoCo', float('nan')):.3g}"
        )
        rows.append(row)
    return rows


def _us(x):
    return "   n/a    " if x is None else f"{x * 1e6:10.2f} us"


def cloths(jax, pj, quick, repeats, log, sizes=None):
    """The catalog cloth (`pj.scenes.cloth`: 3D, rods, rows curled so the pinned
    row has slack)."""
    sizes = sizes or ([10, 32] if quick else [10, 32, 100])
    rows = []
    for size in sizes:
        row = {"system": "cloth", "N": size * size}
        solvers = {
            "Dense": pj.Dense(),
            "CG": pj.CG(),  # sparse rows of A, chain-run preconditioner
            "CG_matrix_free": pj.CG(sparse=False),  # J (W J^T x), Jacobi
        }
        for name, solver in solvers.items():
            if (name == "Dense" and size > 10) or (
                name == "CG_matrix_free" and size > 32
            ):
                row[name] = None  # (m, m) with m ~ 2 size^2, m^3 to factor
                continue
            scene, state0 = pj.scenes.cloth(size, size, multipliers=solver)
            # Timed from a swinging state: at rest CG needs a fraction of the
            # iterations (the counts, at rest and swinging, in README, "Scale").
            # The 100x100 cloth blows up soon after t = 0.05 s at this dt (README,
            # "Scale"), so it starts from t = 0.05 s.
            row["from_t"] = warm = 0.5 if size <= 32 else 0.05
            if not quick:
                state0 = pj.simulate(
                    scene, state0, warm, DT, save_every=round(warm / DT)
                ).state()
            steps = max(_steps_for(size * size * 2, quick) // 4, 5)
            last = []
            compile_s, per_step = _time_rollout(
                pj, jax, scene, state0, steps, repeats, last, manifold_tol=np.inf
            )
            row[name], row[f"{name}_compile_s"] = per_step, compile_s
            row["steps"] = steps
            if name.startswith("CG"):
                # At the end of the timed run.
                info = pj.solve_info(scene, 0.0, last[0])
                row[f"{name}_iterations"] = int(info.iterations)
            log(
                f"cloth {size}x{size} {name:14s} {per_step * 1e3:9.3f} ms/step  "
                f"compile {compile_s:.2f} s"
                + (
                    f"  CG iterations per evaluation (both solves) "
                    f"{row[name + '_iterations']}"
                    if name.startswith("CG")
                    else ""
                )
            )
        rows.append(row)
    return rows


def ensemble_throughput(jax, pj, quick, repeats, log, device=None):
    import jax.numpy as jnp

    b = 128 if quick else 1024
    scene, _ = pj.scenes.chain(8)
    angles = np.linspace(0.2, 1.5, b)
    states = pj.State(
        jnp.stack([pj.scenes.chain(8, angle=float(a))[1].q for a in angles])
    )
    steps = 200 if quick else 1000

    def run():
        return jax.block_until_ready(
            pj.ensemble(
                scene,
                states,
                steps * DT,
                DT,
                save_every=steps,
                devices=None if device is None else [device],
            ).q
        )

    start = time.perf_counter()
    run()
    compile_s = time.perf_counter() - start
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        times.append(time.perf_counter() - start)
    rate = b * steps / float(np.median(times))
    mj = mujoco_chain_step(8, 2000, repeats)
    result = {
        "batch": b,
        "steps": steps,
        "chain_steps_per_s": rate,
        "first_call_s": compile_s,
        "mujoco_chain_steps_per_s": None if mj is None else 1 / mj,
    }
    log(
        f"ensemble of {b} 8-link chains: {rate:,.0f} chain-steps/s"
        + (
            ""
            if mj is None
            else f"  (MuJoCo single thread {1 / mj:,.0f}; ratio {rate * mj:.2f})"
        )
    )
    return result


_MEMORY = textwrap.dedent(
    """
    import resource, sys, time, json
    sys.path.insert(0, {path!r})
    import jax
    jax.config.update("jax_enable_x64", True)
    import particlejax as pj
    scene, state0 = pj.scenes.cloth({size}, {size}, multipliers=pj.CG())
    start = time.perf_counter()
    traj = pj.simulate(scene, state0, {steps} * 1e-3, 1e-3, save_every=100)
    jax.block_until_ready(traj.q)
    print(json.dumps({{"seconds": time.perf_counter() - start,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                       "rows": int(traj.q.shape[0])}}))
    """
)


def cloth_memory(size, steps, log):
    """Peak resident memory of one cloth rollout, in a fresh process."""
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    code = _MEMORY.format(path=root, size=size, steps=steps)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    if out.returncode:
        log(out.stderr[-2000:])
        return None
    result = json.loads(out.stdout.strip().splitlines()[-1]) | {
        "size": size,
        "steps": steps,
    }
    log(
        f"cloth {size}x{size}, {steps} steps saved every 100: peak RSS "
        f"{result['peak_rss_mb']:.0f} MB, {result['seconds']:.1f} s"
    )
    return result


def chart(results, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    rows = results["chains"]
    ns = [r["N"] for r in rows]
    for name, style in [
        ("Tridiagonal", "o-"),
        ("Dense", "s-"),
        ("CG", "^-"),
        ("NumPy", "x--"),
        ("MuJoCo", "d--"),
    ]:
        ys = [r.get(name) for r in rows]
        pts = [(n, y * 1e6) for n, y in zip(ns, ys, strict=True) if y]
        if pts:
            ax.loglog(
                *zip(*pts, strict=True),
                style,
                label=name if name in ("NumPy", "MuJoCo") else f"particlejax {name}",
            )
    ax.set_xlabel("links N")
    ax.set_ylabel(f"time per RK4 step (us), {results['dtype']}, dt = 1e-3")
    ax.set_title("2D chain: time per step against size")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m particlejax.bench --scale", description=__doc__.splitlines()[0]
    )
    parser.add_argument("--quick", action="store_true", help="small sizes only")
    parser.add_argument(
        "--out",
        default="bench-out",
        help="directory for scale.json, scale.csv, scale.png",
    )
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--device", choices=["auto", "cpu", "gpu"], default="auto")
    parser.add_argument("--dtype", choices=["float64", "float32"], default="float64")
    parser.add_argument("--cloth-sizes", type=int, nargs="*", default=None)
    parser.add_argument("--cloth-memory-size", type=int, default=100)
    parser.add_argument("--cloth-memory-steps", type=int, default=10_000)
    parser.add_argument(
        "--skip",
        nargs="*",
        default=[],
        choices=["chains", "cloths", "ensemble", "memory"],
    )
    args = parser.parse_args([a for a in (argv or []) if a != "--scale"])
    jax, pj = _setup(args.dtype)
    os.makedirs(args.out, exist_ok=True)
    log = lambda s: print(s, flush=True)
    device, note = pick_device(jax, args.device, log)
    log(f"device: {device} ({device.device_kind}), {args.dtype}")
    results = {
        "dt": DT,
        "dtype": args.dtype,
        "method": "RK4",
        "device": str(device),
        "device_kind": device.device_kind,
        "platform": device.platform,
        "device_note": note,
    }
    # A chosen device holds the ensemble; auto keeps every device of the backend.
    args.device_obj = None if args.device == "auto" else device
    with jax.default_device(device):
        _sections(jax, pj, args, results, log)
    return 0


def _sections(jax, pj, args, results, log):
    if "chains" not in args.skip:
        results["chains"] = chains(jax, pj, args.quick, args.repeats, log)
        ns = [r["N"] for r in results["chains"]]
        for name in ("Tridiagonal", "CG"):
            results[f"exponent_{name}_128_up"] = _fit_exponent(
                ns, [r.get(name) or np.nan for r in results["chains"]]
            )
        log(
            f"fitted exponent of time against N (N >= 128): "
            f"Tridiagonal {results['exponent_Tridiagonal_128_up']}, "
            f"CG {results['exponent_CG_128_up']}"
        )
        chart(results, os.path.join(args.out, "scale.png"))
    if "cloths" not in args.skip:
        results["cloths"] = cloths(
            jax, pj, args.quick, args.repeats, log, args.cloth_sizes
        )
    if "ensemble" not in args.skip:
        results["ensemble"] = ensemble_throughput(
            jax, pj, args.quick, args.repeats, log, device=args.device_obj
        )
    if "memory" not in args.skip and not args.quick:
        results["cloth_memory"] = cloth_memory(
            args.cloth_memory_size, args.cloth_memory_steps, log
        )
    with open(os.path.join(args.out, "scale.json"), "w") as f:
        json.dump(results, f, indent=1, default=float)
    if "chains" in results:
        keys = sorted({k for r in results["chains"] for k in r})
        with open(os.path.join(args.out, "scale.csv"), "w") as f:
            f.write(",".join(keys) + "\n")
            for r in results["chains"] + results.get("cloths", []):
                f.write(
                    ",".join("" if r.get(k) is None else str(r.get(k)) for k in keys)
                    + "\n"
                )


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
