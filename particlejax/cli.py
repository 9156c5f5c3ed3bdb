"""The `particlejax` command: run a catalog scene and write a movie, or hand over to
the benchmark harness (`particlejax bench`) and the fitter (`particlejax fit`).

    particlejax run [SCENE] [--t1 T] [--dt DT] [--solver NAME] [--out FILE] ...
    particlejax bench ...        particlejax.bench.main(argv)
    particlejax fit ...          particlejax.fit.main(argv)

Bad arguments, and a missing piece of the install (ffmpeg for an .mp4, say), get a
one-line message and exit code 2 before anything is simulated, never a traceback; a
rollout that blows up gets its message and exit code 1. JAX is imported only once
the arguments are good, so `--help` and mistakes answer at once: the scene
catalog's parameters are read from particlejax/scenes.py's source, not imported.

Compiled programs are kept in JAX's persistent compilation cache, so a second run
of the same scene skips most of the compiling: by default in
$XDG_CACHE_HOME/particlejax/jax (~/.cache/particlejax/jax), elsewhere with
--cache-dir or PARTICLEJAX_CACHE_DIR, off with --no-cache or PARTICLEJAX_CACHE_DIR=off.
"""

from __future__ import annotations

import argparse
import ast
import difflib
import functools
import importlib
import inspect
import math
import os
import re
import sys
import textwrap
import time
from collections.abc import Sequence
from pathlib import Path

DEFAULT_SCENE = "cloth"

# name: (what it is, default t1, default dt, movie trail in frames). Each default
# t1 is a whole number of default dt steps.
SCENES = {
    "pendulum": ("a point pendulum on a rod", 4.0, 1e-3, 0),
    "double_pendulum": ("two rods from a pivot, chaotic", 8.0, 1e-3, 0),
    "chain": ("n masses hanging by n rods", 4.0, 1e-3, 0),
    "spring": ("a mass on a spring: a harmonic oscillator", 3.0, 1e-3, 0),
    # 4 pi, about two orbits, as 6283 whole steps of 2e-3.
    "orbit": ("a two-body Kepler orbit", 12.566, 2e-3, 40),
    "cloth": ("a rod cloth pinned at two corners (3D)", 3.0, 2e-3, 0),
    "bead_on_wire": ("a bead on a wire (pj.OnSurface)", 4.0, 1e-3, 0),
    "tinkertoy": ("a rigid triangle of rods hung by a rod", 6.0, 1e-3, 0),
    "jelly": ("a block of springs bouncing on a floor", 3.0, 1e-3, 0),
    "nbody": ("a small gravitating cluster", 6.0, 1e-3, 40),
    "hoop": ("a bead on a spinning hoop (a driven constraint, 3D)", 6.0, 1e-3, 40),
    "kapitza": ("a pendulum held upright by a shaken pivot (driven)", 4.0, 2e-4, 0),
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
    # Position-level projection (pj.integrators): exact constraints, large steps.
    "rattle": ("particlejax.RATTLE", False),
    "fast-projection": ("particlejax.FastProjection", False),
    # Linearly implicit (backward Euler, one Newton step): stiff springs.
    "linearly-implicit": ("particlejax.LinearlyImplicitEuler", False),
}
RTOL, ATOL = 1e-6, 1e-8  # the adaptive solvers' defaults

# Scenes whose default solver is the large-step fast-projection, at this --dt (a
# rod cloth: RK4 needs dt ~ 1e-3 there and still blows up on big cloths).
LARGE_STEPS = {"cloth": 1 / 60}
LARGE_STEP_STRAIN = 1e-3  # the rod strain the default fast-projection holds
LARGE_STEP_ITERATIONS = 1000  # its Newton iterations a sub-step before it fails

# Scene parameters the command line sets by an option of its own, not -p.
OWN_OPTIONS = {"multipliers": "--multipliers", "solver": "--multipliers"}

CACHE_ENV = "PARTICLEJAX_CACHE_DIR"
_OFF = ("", "0", "off", "no", "none", "false")


def multiplier_solvers() -> dict:
    """The --multipliers choices: name -> the pj.MultiplierSolver class, from the
    family's registry (`pj.multipliers.solvers()`), so a solver that subclasses
    the base with a `name` is a choice too. Imports JAX: called once the other
    arguments are good."""
    from particlejax.multipliers import solvers

    return solvers()


class UsageError(Exception):
    """Bad arguments or a missing tool: reported in one line, exit code 2."""


def _close(word: str, choices) -> str:
    """'; did you mean X?' for the choice nearest `word`, or ''."""
    match = difflib.get_close_matches(word, list(choices), n=1, cutoff=0.6)
    return f"; did you mean {match[0]}?" if match else ""


class _Parser(argparse.ArgumentParser):
    """Errors as UsageError, with the nearest option or choice suggested."""

    options: tuple[str, ...] = ()  # every option string of every command

    def error(self, message):
        unknown = re.match(r"unrecognized arguments: (.*)", message)
        if unknown:
            for word in unknown.group(1).split():
                if word.startswith("-"):
                    message += _close(word.partition("=")[0], self.options)
                    break
        choice = re.search(r"invalid choice: '([^']*)' \(choose from (.*)\)", message)
        if choice:
            message += _close(choice.group(1), re.findall(r"'([^']*)'", choice[2]))
        raise UsageError(f"{self.prog}: error: {message}")


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return value


def _param(text: str) -> tuple[str, object, str]:
    """KEY=VALUE -> (key, value, the text of the value)."""
    key, sep, raw = text.partition("=")
    if not sep or not key.isidentifier():
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    try:
        value = ast.literal_eval(raw)
    except (ValueError, SyntaxError):
        value = raw  # a bare word such as links=springs
    return key, value, raw


def _scene_name(text: str) -> str:
    name = text.replace("-", "_")
    if name not in SCENES:
        raise argparse.ArgumentTypeError(
            f"unknown scene {text!r}; choose from {', '.join(SCENES)}"
            + _close(name, SCENES)
        )
    return name


# ----------------------------------------------------------------------------------
# The catalog's parameters, read from scenes.py's source (no JAX import).


@functools.cache
def scene_parameters(name: str) -> dict[str, tuple[str, str, int]]:
    """The parameters of `pj.scenes.<name>` that -p sets: {parameter: (kind, default
    as written, length of a tuple default)}, kind one of "int", "float", "str",
    "bool", "tuple" or "any", from the annotation or else the default."""
    source = Path(__file__).with_name("scenes.py").read_text()
    (node,) = [
        n
        for n in ast.parse(source).body
        if isinstance(n, ast.FunctionDef) and n.name == name
    ]
    a = node.args
    positional = a.posonlyargs + a.args
    defaults = [None] * (len(positional) - len(a.defaults)) + a.defaults
    table = {}
    pairs = [
        *zip(positional, defaults, strict=True),
        *zip(a.kwonlyargs, a.kw_defaults, strict=True),
    ]
    for arg, default in pairs:
        if arg.arg in OWN_OPTIONS:
            continue
        annotation = arg.annotation or ast.Pass()
        names = {n.id for n in ast.walk(annotation) if isinstance(n, ast.Name)}
        kind = next((k for k in ("bool", "int", "float", "str") if k in names), None)
        if kind is None:
            if isinstance(default, ast.Tuple):
                kind = "tuple"
            elif isinstance(default, ast.Constant):
                value = default.value
                kind = "any" if value is None else type(value).__name__
            else:
                kind = "float"  # an expression such as np.pi / 2
        text = "" if default is None else ast.unparse(default)
        text = text.replace("np.", "").replace(" ", "")
        length = len(default.elts) if isinstance(default, ast.Tuple) else 0
        table[arg.arg] = (kind, text, length)
    return table


_WANTS = {
    "int": "an int",
    "float": "a number",
    "str": "a string",
    "bool": "True or False",
    "any": "a value",
}


def _is_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _scene_params(name: str, params) -> dict:
    """-p values checked against the scene's parameters and converted to their
    kinds; UsageError naming the parameter and what it takes."""
    table = scene_parameters(name)
    out = {}
    for key, value, raw in params:
        where = f"particlejax run: error: {name}: -p {key}={raw}"
        if key in OWN_OPTIONS:
            raise UsageError(f"{where}: set it with {OWN_OPTIONS[key]}, not -p")
        if key not in table:
            raise UsageError(
                f"particlejax run: error: {name} has no parameter {key!r}; its "
                f"parameters: {', '.join(table)}" + _close(key, table)
            )
        kind, default, length = table[key]
        if kind == "float" and isinstance(value, str):
            try:
                value = float(value)  # inf, nan
            except ValueError:
                pass
        ok = {
            "int": isinstance(value, int) and not isinstance(value, bool),
            "float": _is_number(value),
            "str": isinstance(value, str),
            "bool": isinstance(value, bool),
            "tuple": isinstance(value, (tuple, list))
            and len(value) == length
            and all(_is_number(x) for x in value),
            "any": True,
        }[kind]
        if not ok:
            wants = (
                f"{length} numbers, written {default}"
                if kind == "tuple"
                else f"{_WANTS[kind]} (default {default})"
            )
            raise UsageError(f"{where}: {key} takes {wants}, got {raw!r}")
        if kind == "float":
            value = float(value)
        elif kind == "tuple":
            value = tuple(float(x) for x in value)
        out[key] = value
    return out


# ----------------------------------------------------------------------------------
# The parser.


def _epilog() -> str:
    scenes = "\n".join(f"  {k:16s} {v[0]}" for k, v in SCENES.items())
    fixed = ", ".join(k for k, (_, adaptive) in SOLVERS.items() if not adaptive)
    adaptive = ", ".join(k for k, (_, a) in SOLVERS.items() if a)
    return (
        f"scenes (default {DEFAULT_SCENE}):\n{scenes}\n\n"
        f"solvers: fixed step: {fixed}\n"
        f"         adaptive (a PID controller, --rtol/--atol): {adaptive}\n"
    )


def _run_epilog() -> str:
    lines = [
        f"scenes (default {DEFAULT_SCENE}), their default --t1 and --dt, and the",
        "parameters -p KEY=VALUE sets, with their defaults:",
    ]
    for name, (what, t1, dt, _) in SCENES.items():
        if name in LARGE_STEPS:  # the default solver's own step
            dt = f"{dt:g} (fast-projection: {LARGE_STEPS[name]:.4g})"
        else:
            dt = f"{dt:g}"
        lines.append(f"  {name:16s} {what}; --t1 {t1:g} --dt {dt}")
        params = " ".join(f"{k}={v[1]}" for k, v in scene_parameters(name).items())
        lines += textwrap.wrap(
            params, 86, initial_indent=" " * 19, subsequent_indent=" " * 19
        )
    fixed = ", ".join(k for k, (_, adaptive) in SOLVERS.items() if not adaptive)
    adaptive = ", ".join(k for k, (_, a) in SOLVERS.items() if a)
    lines += [
        "",
        f"solvers: fixed step: {fixed}",
        f"         adaptive (a PID controller, --rtol/--atol): {adaptive}",
        "",
        "A fixed-step solver takes whole steps of --dt: a --t1 that is not a whole",
        "number of them is rounded to the nearest that is, and the run says so.",
        "",
        f"compilation cache: compiled programs are kept in {_default_cache_dir()}",
        f"(--cache-dir DIR or {CACHE_ENV}=DIR: elsewhere; --no-cache or",
        f"{CACHE_ENV}=off: none)",
    ]
    return "\n".join(lines) + "\n"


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
        "one-line summary (steps, max |C|, energy drift, and where the wall time "
        "went: import, compile, simulate, movie).",
        epilog=_run_epilog(),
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
    run.add_argument(
        "--t1", type=_positive, help="simulated time (s); default: the scene's, below"
    )
    run.add_argument(
        "--dt",
        type=_positive,
        help="time step (initial, if adaptive); default: the scene's, below",
    )
    run.add_argument(
        "--solver",
        default=None,
        choices=list(SOLVERS),
        metavar="NAME",
        help=f"ODE solver: {', '.join(SOLVERS)} (default rk4; for the rod cloth "
        "fast-projection at --dt 1/60, with sub-steps from the cloth's size and "
        f"a tolerance of {LARGE_STEP_STRAIN:g} rod strain, see README 'Large "
        "steps')",
    )
    run.add_argument(
        "--multipliers",
        metavar="NAME",
        help="how the multiplier system is solved: a registered multiplier solver "
        "(pj.multipliers.solvers(): auto, cg, dense, tridiagonal and any solver "
        "that subclasses pj.MultiplierSolver with a name; default: the scene's "
        "own, pj.Auto(), which picks from the scene's structure)",
    )
    run.add_argument(
        "--rtol", type=_positive, help=f"adaptive solvers only (default {RTOL:g})"
    )
    run.add_argument(
        "--atol", type=_positive, help=f"adaptive solvers only (default {ATOL:g})"
    )
    run.add_argument(
        "-p",
        "--param",
        action="append",
        type=_param,
        default=[],
        metavar="KEY=VALUE",
        help="a scene parameter, e.g. -p rows=12 -p links=springs (repeatable; "
        "each scene's are listed below)",
    )
    run.add_argument(
        "--out",
        help="the movie: .gif, .mp4 (needs ffmpeg) or .html, a player that works "
        "offline: play, scrub, speed, 3D rotation, energy and |C| curves "
        "(default particlejax.gif)",
    )
    run.add_argument("--no-movie", action="store_true", help="write no movie")
    run.add_argument("--fps", type=_positive, help="movie frame rate (default 25)")
    run.add_argument(
        "--speed",
        type=_positive,
        help="simulated seconds per second of movie (default 1)",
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
    run.add_argument(
        "--cache-dir",
        metavar="DIR",
        help=f"JAX's persistent compilation cache (default {_default_cache_dir()})",
    )
    run.add_argument(
        "--no-cache", action="store_true", help="no persistent compilation cache"
    )
    for name, what in (
        ("bench", "benchmarks: speed, accuracy, scaling (particlejax.bench)"),
        ("fit", "fit scene parameters to motion (particlejax.fit)"),
    ):
        commands.add_parser(name, help=what, add_help=False)
    parser.options = tuple(run._option_string_actions)
    parser.run = run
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
    # Its help and errors call it what the user typed.
    named = "prog" in inspect.signature(main).parameters
    try:
        code = main(argv, prog=f"particlejax {command}") if named else main(argv)
    except SystemExit as e:  # its own argparse: --help, or bad arguments (2)
        code = e.code
    return 0 if code is None else code if isinstance(code, int) else 2


# ----------------------------------------------------------------------------------
# Checks made before anything is imported or simulated.


def _refuse(message: str):
    raise UsageError(f"particlejax run: error: {message}")


def _check_options(args) -> None:
    """Options that would mean nothing together are refused, as the API does."""
    adaptive = SOLVERS[args.solver][1]
    for name in ("rtol", "atol"):
        if getattr(args, name) is not None and not adaptive:
            choices = ", ".join(k for k, (_, a) in SOLVERS.items() if a)
            _refuse(
                f"--{name}: {args.solver} takes fixed steps of --dt and has no "
                f"error control, so --{name} would mean nothing; pick an adaptive "
                f"solver (--solver {choices}) or drop --{name}"
            )
    if args.no_movie:
        for name in ("out", "fps", "speed"):
            if getattr(args, name) is not None:
                _refuse(f"--{name} sets the movie, and --no-movie writes none")
    if args.no_cache and args.cache_dir is not None:
        _refuse("--cache-dir and --no-cache contradict each other; pass one")


def _check_out(args) -> Path | None:
    if args.no_movie:
        return None
    out = Path(args.out or "particlejax.gif")
    if out.suffix.lower() not in (".gif", ".mp4", ".html"):
        _refuse(
            f"--out: the suffix picks the format, one of .gif, .mp4, .html; "
            f"got {str(out)!r}"
        )
    if not out.parent.exists():
        _refuse(f"--out: the folder {str(out.parent)!r} does not exist")
    if out.suffix.lower() == ".mp4":
        import shutil

        if shutil.which("ffmpeg") is None:
            _refuse(
                "--out: writing .mp4 needs ffmpeg on the PATH, and it is not there; "
                "use a .gif or .html"
            )
    return out


def _check_movie_tools(out: Path | None) -> None:
    """matplotlib (and Pillow for a GIF) import now, or the run stops before
    simulating: both are dependencies of particlejax, so a failure here is a
    broken install."""
    if out is None:
        return
    needs = [("matplotlib", "matplotlib.pyplot")]
    if out.suffix.lower() == ".gif":
        needs.append(("Pillow", "PIL.Image"))
    for package, module in needs:
        try:
            if module == "matplotlib.pyplot":
                import matplotlib

                matplotlib.use("Agg")  # files only: no display needed
            importlib.import_module(module)
        except ImportError as e:
            _refuse(
                f"--out: writing {out.name} needs {package}, which does not import "
                f"({e}); it is a dependency of particlejax, so reinstall it "
                "(pip install --force-reinstall particlejax), or pass --no-movie"
            )


def _whole_steps(args, t1: float, dt: float) -> float:
    """t1, rounded to a whole number of fixed steps of dt (said on stderr)."""
    if SOLVERS[args.solver][1]:
        return t1  # adaptive: dt is only the first step
    steps = max(1, round(t1 / dt))
    if abs(steps * dt - t1) <= 1e-9 * t1:
        return t1
    rounded = float(f"{steps * dt:.12g}")
    what = "--t1" if args.t1 is not None else f"{args.scene}'s default --t1"
    print(
        f"particlejax run: {what} {t1:g} is not a whole number of --dt {dt:g} "
        f"steps: taking {steps} steps, to t1 = {rounded:g}",
        file=sys.stderr,
    )
    return rounded


def _default_cache_dir() -> str:
    home = os.environ.get("XDG_CACHE_HOME") or os.path.join("~", ".cache")
    return os.path.join(home, "particlejax", "jax")


def cache_dir(args) -> str | None:
    """Where the persistent compilation cache lives: --cache-dir, then
    $PARTICLEJAX_CACHE_DIR (off, 0 or empty: none), then JAX's own
    $JAX_COMPILATION_CACHE_DIR, then the default under the user's cache home.
    None: no cache."""
    if args.no_cache:
        return None
    path = args.cache_dir
    if path is None:
        path = os.environ.get(CACHE_ENV)
        if path is not None and path.strip().lower() in _OFF:
            return None
    if path is None:
        path = os.environ.get("JAX_COMPILATION_CACHE_DIR") or _default_cache_dir()
    return os.path.expanduser(path)


# ----------------------------------------------------------------------------------
# Where the time goes.


class _Clock:
    """Wall time of the phases of a run. Compiling (tracing, lowering, XLA, or
    reading the persistent cache) is timed by JAX's own monitoring events: their
    intervals, merged, are the compile time, taken out of the phase they fell in."""

    EVENTS = (
        "/jax/core/compile/jaxpr_trace_duration",
        "/jax/core/compile/jaxpr_to_mlir_module_duration",
        "/jax/core/compile/backend_compile_duration",
    )
    current: _Clock | None = None  # the clock JAX's events go to
    _registered = False

    def __init__(self):
        self.start = time.perf_counter()
        self.spans: list[tuple[float, float]] = []
        self.hits = 0
        self.phases: dict[str, tuple[float, float]] = {}

    def listen(self):
        """Take JAX's compile events from now on (one listener per process)."""
        import jax.monitoring

        if not _Clock._registered:
            jax.monitoring.register_event_duration_secs_listener(_Clock._on_duration)
            jax.monitoring.register_event_listener(_Clock._on_event)
            _Clock._registered = True
        _Clock.current = self

    @staticmethod
    def _on_duration(event, duration, **_):
        if event in _Clock.EVENTS and _Clock.current is not None:
            end = time.perf_counter()
            _Clock.current.spans.append((end - duration, end))

    @staticmethod
    def _on_event(event, **_):
        if event == "/jax/compilation_cache/cache_hits" and _Clock.current is not None:
            _Clock.current.hits += 1

    def phase(self, name: str, start: float):
        self.phases[name] = (start, time.perf_counter())

    def compiling(self, lo=-math.inf, hi=math.inf) -> float:
        """Seconds spent compiling within [lo, hi] (nested spans counted once)."""
        total, reach = 0.0, -math.inf
        for a, b in sorted(self.spans):
            a, b = max(a, lo, reach), min(b, hi)
            if b > a:
                total += b - a
                reach = b
        return total

    def report(self) -> str:
        wall = time.perf_counter() - self.start
        parts = [("import", self.phases["import"][1] - self.start)]
        for name in ("simulate", "movie"):
            if name in self.phases:
                a, b = self.phases[name]
                parts.append((name, b - a - self.compiling(a, b)))
        compiled = self.compiling(self.phases["import"][1])
        parts.insert(1, ("compile", compiled))
        parts.append(("other", wall - sum(p for _, p in parts)))
        text = ", ".join(f"{name} {seconds:.2f}" for name, seconds in parts)
        plural = "s" if self.hits != 1 else ""
        cached = f" ({self.hits} program{plural} from the cache)" if self.hits else ""
        return f"{wall:.1f} s wall: {text}{cached}"


# ----------------------------------------------------------------------------------
# The run.


def _make_scene(name: str, params: dict, multipliers: str | None):
    import particlejax as pj

    try:
        scene, state0 = getattr(pj.scenes, name)(**params)
        if multipliers is not None:
            family = multiplier_solvers()
            if multipliers not in family:
                raise UsageError(
                    f"particlejax run: error: --multipliers: unknown solver "
                    f"{multipliers!r}; choose from {', '.join(sorted(family))}"
                    f"{_close(multipliers, family)}"
                )
            solver = family[multipliers]()
            scene = pj.Scene(
                scene.mass,
                scene.forces,
                scene.constraints,
                scene.feedback,
                multipliers=solver,
            )
        # The API's structural checks (say, Tridiagonal on a scene that is not a
        # chain), before anything compiles.
        scene.check_state(state0)
    except (TypeError, ValueError) as e:
        raise UsageError(f"particlejax run: error: {name}: {e}") from None
    return scene, state0


def _solver(name: str, rtol: float | None, atol: float | None):
    import diffrax

    import particlejax as pj

    path, adaptive = SOLVERS[name]
    module, cls = path.split(".")
    solver = getattr(pj if module == "particlejax" else diffrax, cls)()
    controller = (
        diffrax.PIDController(
            rtol=RTOL if rtol is None else rtol, atol=ATOL if atol is None else atol
        )
        if adaptive
        else None
    )
    return solver, controller


def _pick_solver(args) -> tuple[str, bool]:
    """(--solver's name, whether it is the large-step solver of a LARGE_STEPS
    scene): without --solver, fast-projection for a rod cloth, rk4 otherwise."""
    rods = args.scene in LARGE_STEPS and not any(
        key == "links" and value != "rods" for key, value, _ in args.param
    )
    name = args.solver or ("fast-projection" if rods else "rk4")
    return name, rods and name == "fast-projection"


def _large_step_solver(scene, dt: float):
    """pj.FastProjection for a rod cloth at dt: tol = LARGE_STEP_STRAIN of the
    shortest rod, and k sub-steps so that rho = (dt / k)^2 T / (m l) <= 0.4, the
    Newton iteration's contraction (README, 'Large steps'), with T half the
    cloth's weight, m the lightest particle and l the shortest rod."""
    import numpy as np

    import particlejax as pj

    rods = [c for c in scene.constraints if isinstance(c, pj.Rod)]
    if not rods:
        return pj.FastProjection()
    length = min(float(np.min(np.asarray(r.length))) for r in rods)
    mass = np.asarray(scene.mass)
    g = [
        np.linalg.norm(np.asarray(f.g))
        for f in scene.forces
        if isinstance(f, pj.Gravity)
    ]
    tension = 0.5 * float(np.sum(mass[np.isfinite(mass)])) * float(sum(g) or 9.81)
    rho = dt * dt * tension / (float(np.min(mass)) * length)
    return pj.FastProjection(
        tol=LARGE_STEP_STRAIN * length,
        # A taut cloth's rare hard sub-steps creep to tol by halved steps and
        # need far more iterations than the rest (README, "Large steps").
        max_iters=LARGE_STEP_ITERATIONS,
        substeps=max(1, math.ceil(math.sqrt(rho / 0.4))),
        solve_rtol=0.1,
    )


def run(args, clock: _Clock | None = None) -> int:
    """`particlejax run`: simulate, summarise, write the movie."""
    clock = clock or _Clock()
    args.solver, large = _pick_solver(args)
    _check_options(args)
    out = _check_out(args)
    _, t1_default, dt_default, trail = SCENES[args.scene]
    if large:
        dt_default = LARGE_STEPS[args.scene]
    t1 = args.t1 or t1_default
    dt = args.dt or dt_default
    if dt >= t1:
        _refuse(f"--dt {dt:g} must be smaller than --t1 {t1:g}")
    params = _scene_params(args.scene, args.param)
    fps = args.fps or 25.0
    speed = args.speed or 1.0
    _check_movie_tools(out)
    t1 = _whole_steps(args, t1, dt)
    cache = cache_dir(args)
    import jax

    jax.config.update("jax_enable_x64", not args.float32)
    if cache is not None:
        jax.config.update("jax_compilation_cache_dir", cache)
        # Every program, not only those over JAX's default second of compiling:
        # the run is many small programs besides the rollout.
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    import numpy as np

    import particlejax as pj
    import particlejax.integrate  # noqa: F401  (the import phase, timed as such)

    if out is not None:
        from particlejax import plot
    clock.phase("import", clock.start)
    clock.listen()

    scene, state0 = _make_scene(args.scene, params, args.multipliers)
    solver, controller = _solver(args.solver, args.rtol, args.atol)
    if large:
        solver = _large_step_solver(scene, dt)
    steps = math.ceil(t1 / dt)
    # Rows at four times the movie's frame rate: plenty for the frames and the
    # summary, without keeping every step of a long run.
    save_every = max(1, int(speed / (4 * fps * dt)))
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
    c = float(np.max(pj.violation(scene, traj)[0]))
    e = np.asarray(pj.energy(scene, traj))
    peak = float(np.max(np.asarray(pj.kinetic_energy(scene, traj))))
    clock.phase("simulate", start)
    drift = float(np.max(np.abs(e - e[0])))
    relative = f" ({drift / peak:.1e} of the peak kinetic energy)" if peak > 0 else ""
    driven = any(b.depends_on_time for b in scene.forces + scene.constraints)
    energy_words = f"energy drift {drift:.2e}{relative}"
    if driven:  # the drive does work: a change of energy is no drift
        energy_words = (
            f"energy change {float(e[-1] - e[0]):.2e} (a driven scene: the drive "
            "does work, see pj.drive_work)"
        )
    taken = int(traj.status.steps)
    how = args.solver
    if large:
        how += (
            f" with {solver.substeps} sub-steps a step, tolerance "
            f"{LARGE_STEP_STRAIN:g} rod strain"
        )
    if scene.constraints:
        how += f", multipliers {type(scene.resolved(state0.d).multipliers).__name__}"
    summary = (
        f"{args.scene}: {taken} steps ({how}), "
        f"{t1:g} s simulated, max |C| {c:.2e}, {energy_words}"
    )
    if out is not None:
        start = time.perf_counter()
        plot.animate(scene, traj, out, fps=fps, speed=speed, trail=trail)
        clock.phase("movie", start)
        summary += f" -> {out}"
    print(f"{summary}; {clock.report()}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `particlejax` console script; returns the exit code."""
    clock = _Clock()
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in ("bench", "fit"):
        return _delegate(argv[0], argv[1:])
    parser = build_parser()
    try:
        try:
            args, extra = parser.parse_known_args(argv)
        except SystemExit as e:  # --help
            return int(e.code or 0)
        if extra:  # named by the command they were given to
            command = parser.run if args.command == "run" else parser
            command.options = parser.options
            command.error(f"unrecognized arguments: {' '.join(extra)}")
        if args.command is None:
            parser.print_help(sys.stderr)
            return 2
        return run(args, clock)
    except UsageError as e:
        print(e, file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
