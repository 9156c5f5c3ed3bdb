"""particlejax's benchmark harness: speed against accuracy, and where methods fail.

    python -m particlejax.bench [--quick] [--out DIR] [--only SECTION ...]
    python -m particlejax.bench --scale ...        (particlejax.bench.scale)

Sections (all by default):
    wp         work-precision sweeps of every method on the reference problems
               (problems.py, methods.py, workprecision.py)
    stability  amplification factors, one spring measured, stiff springs against
               rods (stability.py)
    drift      constraint drift against Baumgarte gains (drift.py)
    perf       the performance bar: chain(8), float64, RK4, dt = 1e-3, against
               plain NumPy (perf.py, numpy_chain.py)
    large_steps  (only when named) the rod cloth at dt = 1/60 s: FastProjection
               against RK4 and MuJoCo's flex cloth (large_steps.py; also
               `python -m particlejax.bench.large_steps` with its own options)
    stiff_springs  (only when named) the stiff spring cloth and the jelly at
               dt = 1/60 s: LinearlyImplicitEuler against fine-step RK4
               (stiff_springs.py; also `python -m particlejax.bench.stiff_springs`)
    energy_drift  (only when named) the double pendulum's energy error, RK4 with
               Baumgarte against RATTLE, over 200 s (energy_drift.py; `python -m
               particlejax.bench.energy_drift --t1 1e4` for the full horizon)

Writes DIR/results.json (everything), one CSV a table, and PNG charts
(`particlejax.bench.charts`). Runs in float64. --quick is a subset for a smoke
run; the full run is what the README's figures come from.
"""

from __future__ import annotations

import argparse
import csv
import importlib.util
import json
import math
import os
import sys
import time

SECTIONS = ("wp", "stability", "drift", "perf")
QUICK_PROBLEMS = ("pendulum", "chain8")
QUICK_METHODS = ("Euler", "RK4", "Tsit5", "Tsit5+PID", "Dopri8+PID")


def _parser(prog: str):
    p = argparse.ArgumentParser(
        prog=prog,
        description="particlejax benchmarks: work-precision, stability, drift, speed",
    )
    p.add_argument("--quick", action="store_true", help="a small subset (< 3 min)")
    p.add_argument("--out", default="bench-results", help="output folder")
    p.add_argument(
        "--only",
        nargs="+",
        choices=SECTIONS + ("large_steps", "stiff_springs", "energy_drift"),
        default=None,
        help="sections to run",
    )
    p.add_argument(
        "--problems", nargs="+", default=None, help="work-precision problems"
    )
    p.add_argument("--methods", nargs="+", default=None, help="work-precision methods")
    p.add_argument("--repeats", type=int, default=None, help="timed repeats per run")
    p.add_argument("--no-charts", action="store_true", help="tables only")
    p.add_argument(
        "--scale", action="store_true", help="run particlejax.bench.scale instead"
    )
    return p


def _clean(x):
    """JSON without NaN/inf (null instead), so any JSON reader takes it."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    return x


def _csv(path, rows, skip=()):
    rows = [{k: v for k, v in r.items() if k not in skip} for r in rows]
    if not rows:
        return
    keys = list(dict.fromkeys(k for r in rows for k in r))
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, keys)
        w.writeheader()
        for r in rows:
            w.writerow({k: _flat(r.get(k)) for k in keys})


def _flat(v):
    if isinstance(v, dict):
        return json.dumps(_clean(v))
    return v


def _scale(argv):
    from . import scale

    return scale.main(argv)


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    """Run the benchmarks; returns the exit status. prog: the name its help and
    errors give it (`particlejax bench` when the CLI hands over)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--scale" in argv:
        argv.remove("--scale")
        return _scale(argv)
    prog = prog or "python -m particlejax.bench"
    args = _parser(prog).parse_args(argv)
    sections = args.only or SECTIONS
    # Before anything runs, not after it: what the sections asked for need.
    needs = []
    if "wp" in sections:
        needs.append(
            (
                "scipy",
                "the work-precision section needs scipy (its reference solutions)",
                "pip install 'particlejax[bench]', or run the others: "
                "--only stability drift perf",
            )
        )
    if not args.no_charts:
        needs.append(
            (
                "matplotlib",
                "the charts need matplotlib",
                "reinstall particlejax, or pass --no-charts",
            )
        )
    for module, what, fix in needs:
        if importlib.util.find_spec(module) is None:
            print(f"{prog}: {what}, which this install lacks: {fix}", file=sys.stderr)
            return 2

    import jax

    # References are to round-off and the performance bar is defined in float64.
    jax.config.update("jax_enable_x64", True)

    from . import drift, perf, problems, stability, workprecision

    quick = args.quick
    repeats = args.repeats or (2 if quick else 5)
    os.makedirs(args.out, exist_ok=True)
    start = time.perf_counter()
    results = {"quick": quick, "repeats": repeats, "backend": jax.default_backend()}
    log = lambda s: print(s, flush=True)

    if "wp" in sections:
        names = args.problems or (QUICK_PROBLEMS if quick else tuple(problems.PROBLEMS))
        log(f"work-precision: {', '.join(names)}")
        built = []
        for n in names:
            p = (
                problems.chain8(validate_long=False)
                if quick and n == "chain8"
                else problems.build(n)
            )
            built.append(p)
            log(f"  reference {n}: {p.reference}; checked {p.validation}")
        methods = args.methods or (QUICK_METHODS if quick else None)
        records = workprecision.run(
            built, quick=quick, repeats=repeats, methods=methods, log=log
        )
        results["problems"] = {
            p.name: {
                "t1": p.t1,
                "reference": p.reference,
                "validation": p.validation,
                "checked_to": p.checked_to,
            }
            for p in built
        }
        results["work_precision"] = records
        _csv(os.path.join(args.out, "work_precision.csv"), records)

    if "stability" in sections:
        log("stability: theory")
        results["amplification"] = stability.theory()
        log(f"  imaginary-axis limits: {results['amplification']['limit']}")
        ks_values = [1e4] if quick else [1.0, 1e2, 1e4, 1e6]
        names = (
            ["SemiImplicitEuler", "RK4"]
            if quick
            else [n for n in stability.EXPLICIT if n != "Euler"]
        )
        log("stability: one spring, measured")
        spring = stability.measured(ks_values, names, log=log)
        spring += [
            {
                "method": "Euler",
                "ks": ks,
                "w": math.sqrt(ks),
                "predicted_w_dt": stability.predicted_limit("Euler"),
                "measured_w_dt": None,
                "measured_dt": None,
            }
            for ks in ks_values
        ]
        results["spring_stability"] = spring
        results["implicit_spring"] = stability.implicit_spring(
            xs=(100.0,) if quick else (3.0, 10.0, 100.0, 1000.0)
        )
        log(f"  Kvaerno5 fixed steps: {results['implicit_spring']}")
        _csv(os.path.join(args.out, "spring_stability.csv"), spring)
        log("stability: stiff springs against rods")
        svr = stability.springs_vs_rods(
            [1e4, 1e6] if quick else [1e2, 1e3, 1e4, 1e5, 1e6, 1e7, 1e8], log=log
        )
        results["springs_vs_rods"] = svr
        _csv(os.path.join(args.out, "springs_vs_rods.csv"), svr["rows"])

    if "drift" in sections:
        log("drift: Baumgarte gains")
        study = drift.study(quick=quick, log=log)
        results["drift"] = study
        _csv(
            os.path.join(args.out, "drift.csv"), study["rows"], skip=("t", "violation")
        )

    if "perf" in sections:
        log("performance bar")
        results["perf"] = perf.bar(
            t1=1.0,
            repeats=3 if quick else 7,
            numpy_steps=200 if quick else 1000,
            marginal=not quick,
            log=log,
        )

    if "large_steps" in sections:
        from . import large_steps

        log("large steps: rod cloths at dt = 1/60 s")
        argv = ["--out", args.out, "--repeats", str(args.repeats or 1)]
        if quick:
            argv += ["--sizes", "8", "--seconds", "1", "--rk4-seconds", "0.2"]
        large_steps.main(argv)
        with open(os.path.join(args.out, "large_steps.json")) as f:
            results["large_steps"] = json.load(f)

    if "stiff_springs" in sections:
        from . import stiff_springs

        log("stiff springs: the spring cloth and the jelly at dt = 1/60 s")
        argv = ["--out", args.out, "--repeats", str(args.repeats or 1)]
        if quick:
            argv += ["--sizes", "8", "--seconds", "1"]
        stiff_springs.main(argv)
        with open(os.path.join(args.out, "stiff_springs.json")) as f:
            results["stiff_springs"] = json.load(f)

    if "energy_drift" in sections:
        from . import energy_drift

        log("energy drift: the double pendulum, RK4 against RATTLE")
        energy_drift.main(["--out", args.out, "--t1", "20" if quick else "200"])
        with open(os.path.join(args.out, "energy_drift.json")) as f:
            results["energy_drift"] = json.load(f)

    results["wall_s"] = time.perf_counter() - start
    with open(os.path.join(args.out, "results.json"), "w") as f:
        json.dump(_clean(results), f, indent=1)
    if not args.no_charts:
        write_charts(results, args.out, log=log)
    log(f"done in {results['wall_s']:.0f} s; results in {args.out}")
    return 0


def write_charts(results: dict, out: str, log=print) -> list[str]:
    """Every chart the results allow, as PNG files in `out`; their paths."""
    from . import charts

    made = []

    def save(fig, name):
        path = os.path.join(out, name)
        fig.savefig(path, dpi=110)
        made.append(path)

    for problem, info in results.get("problems", {}).items():
        fig = charts.work_precision_pair(
            results["work_precision"], problem, floor=info.get("checked_to")
        )
        save(fig, f"wp_{problem}.png")
    if "amplification" in results:
        save(charts.amplification(results["amplification"]), "amplification.png")
        save(
            charts.spring_stability(results["spring_stability"]), "spring_stability.png"
        )
        save(charts.springs_vs_rods(results["springs_vs_rods"]), "springs_vs_rods.png")
    if "drift" in results:
        save(charts.drift(results["drift"]), "drift.png")
    log(f"charts: {', '.join(os.path.basename(p) for p in made)}")
    return made
