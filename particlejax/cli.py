"""The `particlejax` command: run a catalog scene and write a movie, or hand over to
the benchmark harness (`particlejax bench`) and the fitter (`particlejax fit`).

    particlejax run [SCENE] [--t1 T] [--dt DT] [--solver NAME] [--out FILE] ...
    particlejax bench ...        particlejax.bench.main(argv)
    particlejax fit ...          particlejax.fit.main(argv)

Bad arguments get a one-line message and exit code 2, never a traceback; a rollout
that blows up gets its message and exit code 1. JAX is imported only once the
arguments are good, so `--help` and mistakes answer at once.
"""

from __future__ import annotations

import argparse
import ast
import importlib
import inspect
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path

DEFAULT_SCENE = "cloth"

# name: (what it is, default t1, default dt, movie trail in frames)
SCENES = {
    "pendulum": ("a point pendulum on a rod", 4.0, 1e-3, 0),
    "double_pendulum": ("two rods from a pivot, chaotic", 8.0, 1e-3, 0),
    "chain": ("n masses hanging by n rods", 4.0, 1e-3, 0),
    "spring": ("a mass on a spring: a harmonic oscillator", 3.0, 1e-3, 0),
    "orbit": ("a two-body Kepler orbit", 4 * math.pi, 2e-3, 40),
    "cloth": ("a rod cloth pinned at two corners (3D)", 3.0, 2e-3, 0),
    "bead_on_wire": ("a bead on a wire (pj.OnSurface)", 4.0, 1e-3, 0),
    "tinkertoy": ("a rigid triangle of rods hung by a rod", 6.0, 1e-3, 0),
    "jelly": ("a block of springs bouncing on a floor", 3.0, 1e-3, 0),
    "nbody": ("a small gravitating cluster", 6.0, 1e-3, 40),
}

# name: (diffrax class, adaptive step size?)
SOLVERS = {
    "rk4": ("particlejax.RK4", False),
    "euler": ("diffrax.Euler", False),
    "midpoint": ("diffrax.Midpoint", False),
    "heun": ("diffrax.Heun", False),
    "ralston": ("diffrax.Ralston", False),
    "bosh3": ("diffrax.Bosh3", True),
    "tsit5": ("diffrax.Tsit5", True),
    "dopri5": ("diffrax.Dopri5", True),
    "dopri8": ("diffrax.Dopri8", True),
    "kvaerno5": ("diffrax.Kvaerno5", True),
}

# Scenes with many constraint rows solve the multiplier system by CG by default.
CG_SCENES = ("cloth",)


class UsageError(Exception):
    """Bad arguments: reported in one line, exit code 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise UsageError(f"{self.prog}: error: {message}")


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return value


def _param(text: str) -> tuple[str, object]:
    key, sep, raw = text.partition("=")
    if not sep or not key.isidentifier():
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    try:
        value = ast.literal_eval(raw)
    except (ValueError, SyntaxError):
        value = raw  # a bare word such as links=springs
    return key, value


def _scene_name(text: str) -> str:
    name = text.replace("-", "_")
    if name not in SCENES:
        raise argparse.ArgumentTypeError(
            f"unknown scene {text!r}; choose from {', '.join(SCENES)}"
        )
    return name


def _epilog() -> str:
    scenes = "\n".join(f"  {k:16s} {v[0]}" for k, v in SCENES.items())
    fixed = ", ".join(k for k, (_, adaptive) in SOLVERS.items() if not adaptive)
    adaptive = ", ".join(k for k, (_, a) in SOLVERS.items() if a)
    return (
        f"scenes (default {DEFAULT_SCENE}):\n{scenes}\n\n"
        f"solvers: fixed step: {fixed}\n"
        f"         adaptive (a PID controller, --rtol/--atol): {adaptive}\n"
    )


def build_parser() -> argparse.ArgumentParser:
    """The parser of `particlejax`, with the `run`, `bench` and `fit` commands."""
    parser = _Parser(
        prog="particlejax",
        description="A differentiable particle system with constraints, in JAX.",
        epilog=_epilog(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")
    run = commands.add_parser(
        "run",
        help="simulate a catalog scene, write a movie and print a summary",
        description="Simulate a catalog scene, write a movie of it and print a "
        "one-line summary (steps, simulated and wall time, max |C|, energy drift).",
        epilog=_epilog(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    run.add_argument(
        "scene",
        nargs="?",
        default=DEFAULT_SCENE,
        type=_scene_name,
        metavar="SCENE",
        help=f"one of: {', '.join(SCENES)} (default {DEFAULT_SCENE})",
    )
    run.add_argument("--t1", type=_positive, help="simulated time (s)")
    run.add_argument("--dt", type=_positive, help="time step (initial, if adaptive)")
    run.add_argument(
        "--solver",
        default="rk4",
        choices=list(SOLVERS),
        metavar="NAME",
        help=f"ODE solver: {', '.join(SOLVERS)} (default rk4)",
    )
    run.add_argument(
        "--multipliers",
        choices=("auto", "dense", "cg", "tridiagonal"),
        help="how the multiplier system is solved (default: cg for the cloth, "
        "the scene's own, pj.Auto(), otherwise)",
    )
    run.add_argument("--rtol", type=_positive, default=1e-6, help="adaptive rtol")
    run.add_argument("--atol", type=_positive, default=1e-8, help="adaptive atol")
    run.add_argument(
        "-p",
        "--param",
        action="append",
        type=_param,
        default=[],
        metavar="KEY=VALUE",
        help="a scene parameter, e.g. -p rows=12 -p links=springs (repeatable)",
    )
    run.add_argument(
        "--out",
        default="particlejax.gif",
        help="the movie: .gif, .mp4 (needs ffmpeg) or .html (default particlejax.gif)",
    )
    run.add_argument("--no-movie", action="store_true", help="write no movie")
    run.add_argument("--fps", type=_positive, default=25.0, help="movie frame rate")
    run.add_argument(
        "--speed",
        type=_positive,
        default=1.0,
        help="simulated seconds per second of movie",
    )
    run.add_argument(
        "--progress",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="show a progress bar (default: for runs of 1000 steps or more, "
        "when stderr is a terminal)",
    )
    run.add_argument(
        "--float32",
        action="store_true",
        help="simulate in float32 (default float64)",
    )
    for name, what in (
        ("bench", "benchmarks: speed, accuracy, scaling (particlejax.bench)"),
        ("fit", "fit scene parameters to motion (particlejax.fit)"),
    ):
        commands.add_parser(name, help=what, add_help=False)
    return parser


def _delegate(command: str, argv: list[str]) -> int:
    """Hand `particlejax bench|fit ...` to its module's main(argv)."""
    module = {"bench": "particlejax.bench", "fit": "particlejax.fit"}[command]
    try:
        main = importlib.import_module(module).main
    except (ImportError, AttributeError) as e:
        print(
            f"particlejax {command}: {module} is not available in this install "
            f"({e}); `particlejax run` works without it",
            file=sys.stderr,
        )
        return 2
    try:
        code = main(argv)
    except SystemExit as e:  # its own argparse: --help, or bad arguments (2)
        code = e.code
    return 0 if code is None else code if isinstance(code, int) else 2


def _check_out(args) -> Path | None:
    if args.no_movie:
        return None
    out = Path(args.out)
    if out.suffix.lower() not in (".gif", ".mp4", ".html"):
        raise UsageError(
            f"particlejax run: error: --out: the suffix picks the format, one of "
            f".gif, .mp4, .html; got {args.out!r}"
        )
    if not out.parent.exists():
        raise UsageError(
            f"particlejax run: error: --out: the folder {str(out.parent)!r} does "
            "not exist"
        )
    if out.suffix.lower() == ".mp4":
        import shutil

        if shutil.which("ffmpeg") is None:
            raise UsageError(
                "particlejax run: error: --out: writing .mp4 needs ffmpeg on the "
                "PATH, and it is not there; use a .gif or .html"
            )
    return out


def _make_scene(name: str, params: dict, multipliers: str | None):
    import particlejax as pj

    factory = getattr(pj.scenes, name)
    signature = inspect.signature(factory)
    unknown = [k for k in params if k not in signature.parameters]
    if unknown:
        accepted = ", ".join(signature.parameters)
        raise UsageError(
            f"particlejax run: error: {name} has no parameter {unknown[0]!r}; "
            f"its parameters: {accepted}"
        )
    if multipliers is None and name in CG_SCENES:
        multipliers = "cg"
    make = {"auto": "Auto", "dense": "Dense", "cg": "CG", "tridiagonal": "Tridiagonal"}
    try:
        scene, state0 = factory(**params)
        if multipliers is not None:
            solver = getattr(pj, make[multipliers])()
            scene = pj.Scene(
                scene.mass, scene.forces, scene.constraints, scene.feedback, solver
            )
    except (TypeError, ValueError) as e:
        raise UsageError(f"particlejax run: error: {name}: {e}") from None
    return scene, state0


def _solver(name: str, rtol: float, atol: float):
    import diffrax

    import particlejax as pj

    path, adaptive = SOLVERS[name]
    module, cls = path.split(".")
    solver = getattr(pj if module == "particlejax" else diffrax, cls)()
    controller = diffrax.PIDController(rtol=rtol, atol=atol) if adaptive else None
    return solver, controller


def run(args) -> int:
    """`particlejax run`: simulate, summarise, write the movie."""
    out = _check_out(args)
    _, t1_default, dt_default, trail = SCENES[args.scene]
    t1 = args.t1 or t1_default
    dt = args.dt or dt_default
    if dt >= t1:
        raise UsageError(
            f"particlejax run: error: --dt {dt:g} must be smaller than --t1 {t1:g}"
        )

    import jax

    jax.config.update("jax_enable_x64", not args.float32)
    import numpy as np

    import particlejax as pj
    from particlejax import plot

    scene, state0 = _make_scene(args.scene, dict(args.param), args.multipliers)
    solver, controller = _solver(args.solver, args.rtol, args.atol)
    steps = math.ceil(t1 / dt)
    # Rows at four times the movie's frame rate: plenty for the frames and the
    # summary, without keeping every step of a long run.
    save_every = max(1, int(args.speed / (4 * args.fps * dt)))
    progress = (
        args.progress
        if args.progress is not None
        else steps >= 1000 and sys.stderr.isatty()
    )
    start = time.perf_counter()
    try:
        traj = pj.simulate(
            scene,
            state0,
            t1,
            dt,
            solver=solver,
            stepsize_controller=controller,
            save_every=save_every,
            progress=progress,
        )
        jax.block_until_ready(traj)
    except pj.SimulationError as e:
        print(f"particlejax run: {args.scene}: {e}", file=sys.stderr)
        return 1
    except (TypeError, ValueError) as e:
        raise UsageError(f"particlejax run: error: {args.scene}: {e}") from None
    except Exception as e:  # an error raised inside the compiled rollout
        first = str(e).strip().splitlines()[0] if str(e).strip() else ""
        print(
            f"particlejax run: {args.scene}: the rollout failed "
            f"({type(e).__name__}: {first}); try a smaller --dt or another --solver",
            file=sys.stderr,
        )
        return 1
    wall = time.perf_counter() - start

    c = float(np.max(pj.violation(scene, traj)[0]))
    e = np.asarray(pj.energy(scene, traj))
    peak = float(np.max(np.asarray(pj.kinetic_energy(scene, traj))))
    drift = float(np.max(np.abs(e - e[0])))
    relative = f" ({drift / peak:.1e} of the peak kinetic energy)" if peak > 0 else ""
    taken = int(traj.status.steps)
    summary = (
        f"{args.scene}: {taken} steps ({args.solver}), {t1:g} s simulated in "
        f"{wall:.2f} s wall (compile included), max |C| {c:.2e}, energy drift "
        f"{drift:.2e}{relative}"
    )
    if out is not None:
        plot.animate(scene, traj, out, fps=args.fps, speed=args.speed, trail=trail)
        summary += f" -> {out}"
    print(summary)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `particlejax` console script; returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in ("bench", "fit"):
        return _delegate(argv[0], argv[1:])
    parser = build_parser()
    try:
        try:
            args = parser.parse_args(argv)
        except SystemExit as e:  # --help
            return int(e.code or 0)
        if args.command is None:
            parser.print_help(sys.stderr)
            return 2
        return run(args)
    except UsageError as e:
        print(e, file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
