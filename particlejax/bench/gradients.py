"""Memory and time of gradients through long rollouts.

    python -m particlejax.bench.gradients [--steps 1000 10000 100000]
        [--cases chain8 cloth10 mjx] [--mjx-steps 20 100] [--diffrax]
        [--processes K] [--out FILE]

Cases (float64, dt = 1e-3, RK4, the loss on 100 saved frames: save_every = T / 100,
so the saved rows are the same at every T and what grows is the adjoint's memory):

- chain8: `pj.scenes.chain(8)` (the tridiagonal multiplier solve);
- cloth10: `pj.scenes.cloth(10, 10)`, 180 rods (the solver `pj.Auto()` picks);
- mjx: MuJoCo's MJX (`mujoco.mjx`, optional: skipped when it does not import) on
  the equivalent 8-link planar hinge chain (bench/scale.py's model), its RK4, the
  same rollout as a two-level lax.scan with jax.checkpoint per saved segment.

For each case and number of steps T, one fresh subprocess per mode measures

- forward: jit(loss), the rollout alone;
- grad: jit(value_and_grad(loss)) with respect to every float leaf of the scene
  and the initial state (for mjx: the initial qpos and qvel), through
  `pj.simulate`'s default reverse pass (fixed steps: segments of save_every steps
  under jax.checkpoint, `particlejax.integrate._fixed_steps`; a small state's
  steps each a cond of their own under jax.checkpoint, `ISOLATED_MAX_SIZE`);
- diffrax (with --diffrax): the same gradient through
  diffrax.RecursiveCheckpointAdjoint, the path an explicit adjoint= takes;

reporting the best wall time of a few runs after compilation (with --processes K:
the best of K fresh processes per mode), the process's peak
resident memory (ru_maxrss: the process is fresh, so this is this mode's peak, the
interpreter and XLA runtime included), and XLA's own account of the compiled
program (`memory_analysis()`: temporary buffers, where checkpoints live).

Targets (issue 16): value-and-grad <= 3x the forward rollout at every T; peak memory
flat in T (at the largest T <= 1.5x that at the smallest).
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

ROWS = 100
CASES = ("chain8", "cloth10", "mjx")


def _scene(pj, case):
    if case == "chain8":
        return pj.scenes.chain(8)
    return pj.scenes.cloth(10, 10)


def _mjx_loss(steps, dt, save_every):
    """(loss, its argument) for MJX's 8-link chain, or None without mujoco.mjx."""
    import jax
    import jax.numpy as jnp

    try:
        import mujoco
        from mujoco import mjx
    except ImportError:
        return None
    from .scale import mujoco_chain_xml

    model = mujoco.MjModel.from_xml_string(mujoco_chain_xml(8, dt))
    mx = mjx.put_model(model)
    data = mjx.make_data(mx)
    x0 = (jnp.full(8, 0.1), jnp.zeros(8))

    def loss(x):
        d = data.replace(qpos=x[0], qvel=x[1])

        @jax.checkpoint
        def segment(d, _):
            d, _ = jax.lax.scan(
                lambda d, _: (mjx.step(mx, d), None), d, None, length=save_every
            )
            return d, d.qpos

        _, qs = jax.lax.scan(segment, d, None, length=steps // save_every)
        return jnp.mean(qs**2)

    return loss, x0


def _worker(case: str, steps: int, mode: str, repeats: int) -> dict:
    import diffrax
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    import particlejax as pj

    dt = 1e-3
    save_every = max(1, steps // ROWS)
    if case == "mjx":
        made = _mjx_loss(steps, dt, save_every)
        if made is None:
            return {"case": case, "steps": steps, "mode": mode, "skipped": True}
        loss, diff = made
    else:
        scene, state0 = _scene(pj, case)
        adjoint = diffrax.RecursiveCheckpointAdjoint() if mode == "diffrax" else None
        # Every float leaf of the scene (masses, gravity, rod lengths, Baumgarte
        # gains) and the initial state.
        diff, static = eqx.partition((scene, state0), eqx.is_inexact_array)

        def loss(diff):
            sc, s0 = eqx.combine(diff, static)
            traj = pj.simulate(
                sc, s0, steps * dt, dt, save_every=save_every, adjoint=adjoint
            )
            return jnp.mean(traj.q[:, 1:] ** 2)

    fn = jax.jit(loss if mode == "forward" else jax.value_and_grad(loss))
    t0 = time.perf_counter()
    compiled = fn.lower(diff).compile()
    compile_s = time.perf_counter() - t0
    stats = compiled.memory_analysis()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = compiled(diff)
        jax.block_until_ready(out)
        times.append(time.perf_counter() - t0)
    ok = all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(out))
    return {
        "case": case,
        "steps": steps,
        "mode": mode,
        "seconds": min(times),
        "compile_seconds": compile_s,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "xla_temp_mb": getattr(stats, "temp_size_in_bytes", 0) / 2**20,
        "finite": ok,
        "device": str(jax.devices()[0]),
    }


def _best(case: str, steps: int, mode: str, repeats: int, processes: int) -> dict:
    """The fastest of `processes` measurements, each in a fresh interpreter: on
    this CPU a process runs the same compiled rollout at one of two speeds
    (forward and gradient alike, whatever its core; README, "Gradients through a
    rollout"), so the best of one process's repeats alone is not reproducible."""
    runs = [_run(case, steps, mode, repeats) for _ in range(processes)]
    best = min(runs, key=lambda r: r.get("seconds", 0.0))
    return {**best, "all_seconds": [r.get("seconds") for r in runs]}


def _run(case: str, steps: int, mode: str, repeats: int) -> dict:
    """One measurement in a fresh interpreter, so ru_maxrss is its own peak."""
    cmd = [
        sys.executable,
        "-m",
        "particlejax.bench.gradients",
        "--worker",
        "--cases",
        case,
        "--steps",
        str(steps),
        "--mode",
        mode,
        "--repeats",
        str(repeats),
    ]
    out = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise RuntimeError(
            f"worker {case} {steps} {mode} failed:\n{out.stderr[-4000:]}"
        )
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print a table; returns the exit status (1 when a target
    is missed)."""
    p = argparse.ArgumentParser(
        prog="python -m particlejax.bench.gradients",
        description="time and peak memory of value-and-grad through long rollouts",
    )
    p.add_argument("--steps", nargs="+", type=float, default=[1e3, 1e4, 1e5])
    p.add_argument("--cases", nargs="+", choices=CASES, default=list(CASES))
    p.add_argument("--repeats", type=int, default=3, help="timed runs per mode")
    p.add_argument(
        "--processes",
        type=int,
        default=1,
        help="fresh processes per mode, the fastest reported (default 1)",
    )
    p.add_argument(
        "--diffrax",
        action="store_true",
        help="also the gradient through diffrax.RecursiveCheckpointAdjoint",
    )
    p.add_argument(
        "--mjx-steps",
        nargs="+",
        type=float,
        default=None,
        help="the mjx case's numbers of steps in place of --steps (its reverse pass "
        "is slow on a CPU: README, 'Gradients through a rollout')",
    )
    p.add_argument("--out", default=None, help="write the results as JSON here")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument(
        "--mode", choices=("forward", "grad", "diffrax"), help=argparse.SUPPRESS
    )
    args = p.parse_args(argv)
    if args.worker:
        result = _worker(args.cases[0], int(args.steps[0]), args.mode, args.repeats)
        print(json.dumps(result))
        return 0

    rows, ok = [], True
    for case in args.cases:
        case_rows = []
        counts = args.steps
        if case == "mjx" and args.mjx_steps is not None:
            counts = args.mjx_steps
            print(
                f"mjx: --mjx-steps {' '.join(f'{int(k)}' for k in counts)}, not --steps"
            )
        for steps in (int(s) for s in counts):
            fwd = _best(case, steps, "forward", args.repeats, args.processes)
            if fwd.get("skipped"):
                print(f"{case}: skipped (mujoco.mjx does not import)", flush=True)
                break
            grad = _best(case, steps, "grad", args.repeats, args.processes)
            row = {
                "case": case,
                "steps": steps,
                "forward": fwd,
                "grad": grad,
                "ratio": grad["seconds"] / fwd["seconds"],
            }
            line = (
                f"{case:8s} T = {steps:>7}: forward {fwd['seconds']:8.3f} s "
                f"{fwd['peak_rss_mb']:6.0f} MB | value+grad {grad['seconds']:8.3f} s "
                f"{grad['peak_rss_mb']:6.0f} MB rss {grad['xla_temp_mb']:7.2f} MB xla "
                f"| ratio {row['ratio']:5.2f}"
            )
            if args.diffrax and case != "mjx":
                ref = _best(case, steps, "diffrax", args.repeats, args.processes)
                row["diffrax"] = ref
                line += (
                    f" | diffrax adjoint {ref['seconds']:7.3f} s "
                    f"{ref['peak_rss_mb']:6.0f} MB, "
                    f"{ref['seconds'] / fwd['seconds']:5.2f}x"
                )
            case_rows.append(row)
            print(line, flush=True)
        if len(case_rows) > 1 and case != "mjx":
            memory = (
                case_rows[-1]["grad"]["peak_rss_mb"]
                / case_rows[0]["grad"]["peak_rss_mb"]
            )
            ratios = [r["ratio"] for r in case_rows]
            met = memory <= 1.5 and all(r <= 3 for r in ratios)
            ok = ok and met
            print(
                f"{case}: peak RSS at T = {case_rows[-1]['steps']} / T = "
                f"{case_rows[0]['steps']}: {memory:.2f}x (target <= 1.5); "
                "value+grad / forward: "
                + ", ".join(f"{r:.2f}" for r in ratios)
                + " (target <= 3)",
                flush=True,
            )
        rows += case_rows
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"rows": rows, "targets_met": ok}, f, indent=2)
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
