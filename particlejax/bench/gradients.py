"""Memory and time of gradients through long rollouts (checkpointed adjoint).

    python -m particlejax.bench.gradients [--steps 1000 10000 100000] [--out FILE]

For an 8-link chain (`pj.scenes.chain(8)`, float64, RK4, dt = 1e-3) and each number
of steps T, one fresh subprocess per (T, mode) measures

- forward: jit(loss)(scene), the rollout alone;
- grad: jit(value_and_grad(loss))(scene) with respect to every float leaf of the
  scene and the initial state, through `pj.simulate`'s default adjoint
  (diffrax.RecursiveCheckpointAdjoint, about sqrt(2 T) checkpoints);

reporting the best wall time of a few runs after compilation, the process's peak
resident memory (ru_maxrss: the process is fresh, so this is this mode's peak, the
interpreter and XLA runtime included), and XLA's own account of the compiled
program (`memory_analysis()`: temporary buffers, which is where a stored trajectory
or the checkpoints live).

- scan (a reference, with --no-scan to skip): the same gradient through a
  two-level lax.scan with jax.checkpoint per segment, no diffrax.

The loss reads a subsampled trajectory (save_every = T / 100, so 101 rows at every
T): with save_every = 1 the saved trajectory itself would be O(T), and we want to
see the adjoint's memory, not the output's.

Targets (issue 4): peak memory at 1e5 steps <= 3x that at 1e3; gradient time <= 5x
the forward rollout's at each T.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

ROWS = 100


def _worker(steps: int, mode: str, repeats: int, checkpoints: int | None) -> dict:
    import diffrax
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    import particlejax as pj

    scene, state0 = pj.scenes.chain(8)
    dt = 1e-3
    adjoint = diffrax.RecursiveCheckpointAdjoint(checkpoints)
    save_every = max(1, steps // ROWS)
    # Every float leaf of the scene (masses, gravity, rod lengths, Baumgarte
    # gains) and the initial state.
    diff, static = eqx.partition((scene, state0), eqx.is_inexact_array)

    def loss(diff):
        sc, s0 = eqx.combine(diff, static)
        traj = pj.simulate(
            sc, s0, steps * dt, dt, save_every=save_every, adjoint=adjoint
        )
        return jnp.mean(traj.q[:, 1:] ** 2)

    if mode == "scan":
        loss = _scan_loss(pj, static, steps, dt, save_every)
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
        "steps": steps,
        "mode": mode,
        "seconds": min(times),
        "compile_seconds": compile_s,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "xla_temp_mb": getattr(stats, "temp_size_in_bytes", 0) / 2**20,
        "xla_total_mb": sum(
            getattr(stats, k, 0)
            for k in (
                "temp_size_in_bytes",
                "argument_size_in_bytes",
                "output_size_in_bytes",
            )
        )
        / 2**20,
        "finite": ok,
        "device": str(jax.devices()[0]),
    }


def _scan_loss(pj, static, steps, dt, save_every):
    """A reference, not the library's path: the same RK4 rollout as a two-level
    lax.scan (steps / save_every segments of save_every steps), each segment under
    jax.checkpoint, so reverse mode stores one state per segment and recomputes
    inside. It shows the cost of a vjp of the vector field without diffrax's
    per-step machinery."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    def rk4(f, y, h):
        def add(a, b, c):
            return jax.tree.map(lambda x, y: x + c * y, a, b)

        k1 = f(0.0, y)
        k2 = f(0.0, add(y, k1, h / 2))
        k3 = f(0.0, add(y, k2, h / 2))
        k4 = f(0.0, add(y, k3, h))
        return jax.tree.map(
            lambda y, a, b, c, d: y + h / 6 * (a + 2 * b + 2 * c + d), y, k1, k2, k3, k4
        )

    def loss(diff):
        sc, s0 = eqx.combine(diff, static)
        f = pj.vector_field(sc)

        @jax.checkpoint
        def segment(y, _):
            y, _ = jax.lax.scan(
                lambda y, _: (rk4(f, y, dt), None), y, None, length=save_every
            )
            return y, y.q

        _, qs = jax.lax.scan(segment, s0, None, length=steps // save_every)
        q = jnp.concatenate([s0.q[None], qs])
        return jnp.mean(q[:, 1:] ** 2)

    return loss


def _run(steps: int, mode: str, repeats: int, checkpoints: int | None) -> dict:
    """One measurement in a fresh interpreter, so ru_maxrss is its own peak."""
    cmd = [
        sys.executable,
        "-m",
        "particlejax.bench.gradients",
        "--worker",
        "--steps",
        str(steps),
        "--mode",
        mode,
        "--repeats",
        str(repeats),
    ]
    if checkpoints is not None:
        cmd += ["--checkpoints", str(checkpoints)]
    out = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"worker {steps} {mode} failed:\n{out.stderr[-4000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print a table; returns the exit status (1 when a target
    is missed)."""
    p = argparse.ArgumentParser(
        prog="python -m particlejax.bench.gradients",
        description="peak memory and time of value-and-grad through chain(8) rollouts",
    )
    p.add_argument("--steps", nargs="+", type=float, default=[1e3, 1e4, 1e5])
    p.add_argument("--repeats", type=int, default=3, help="timed runs per mode")
    p.add_argument(
        "--checkpoints",
        type=int,
        default=None,
        help="RecursiveCheckpointAdjoint checkpoints (default: diffrax's sqrt(2 T))",
    )
    p.add_argument("--out", default=None, help="write the results as JSON here")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument(
        "--mode", choices=("forward", "grad", "scan"), help=argparse.SUPPRESS
    )
    p.add_argument(
        "--no-scan",
        action="store_true",
        help="skip the reference two-level checkpointed lax.scan gradient",
    )
    args = p.parse_args(argv)
    if args.worker:
        result = _worker(int(args.steps[0]), args.mode, args.repeats, args.checkpoints)
        print(json.dumps(result))
        return 0

    rows = []
    for steps in (int(s) for s in args.steps):
        fwd = _run(steps, "forward", args.repeats, args.checkpoints)
        grad = _run(steps, "grad", args.repeats, args.checkpoints)
        row = {"steps": steps, "forward": fwd, "grad": grad}
        line = (
            f"T = {steps:>7}: forward {fwd['seconds']:8.3f} s "
            f"{fwd['peak_rss_mb']:6.0f} MB rss {fwd['xla_temp_mb']:7.3f} MB xla | "
            f"grad {grad['seconds']:8.3f} s {grad['peak_rss_mb']:6.0f} MB rss "
            f"{grad['xla_temp_mb']:7.3f} MB xla | "
            f"grad/forward {grad['seconds'] / fwd['seconds']:5.2f}"
        )
        if not args.no_scan:
            scan = _run(steps, "scan", args.repeats, args.checkpoints)
            row["scan"] = scan
            line += (
                f" | scan reference {scan['seconds']:7.3f} s "
                f"{scan['peak_rss_mb']:6.0f} MB rss, "
                f"{scan['seconds'] / fwd['seconds']:5.2f}x"
            )
        rows.append(row)
        print(line, flush=True)
    first, last = rows[0]["grad"], rows[-1]["grad"]
    summary = {
        "device": first["device"],
        "rss_ratio_last_first": last["peak_rss_mb"] / first["peak_rss_mb"],
        "xla_ratio_last_first": last["xla_total_mb"] / first["xla_total_mb"],
        "time_ratios": [r["grad"]["seconds"] / r["forward"]["seconds"] for r in rows],
    }
    memory_ok = summary["rss_ratio_last_first"] <= 3
    time_ok = all(r <= 5 for r in summary["time_ratios"])
    summary["targets_met"] = {"memory": memory_ok, "time": time_ok}
    print(
        f"peak memory (rss) at T = {rows[-1]['steps']} / T = {rows[0]['steps']}: "
        f"{summary['rss_ratio_last_first']:.2f}x (target <= 3); XLA buffers: "
        f"{summary['xla_ratio_last_first']:.2f}x; grad / forward time: "
        + ", ".join(f"{r:.2f}" for r in summary["time_ratios"])
        + " (target <= 5)"
    )
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"rows": rows, "summary": summary}, f, indent=2)
    return 0 if memory_ok and time_ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
