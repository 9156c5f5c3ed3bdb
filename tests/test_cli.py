"""The `particlejax` command: help lists the scenes and solvers, a run writes a movie
and a true summary, bad arguments exit 2 with one line (no traceback), and bench /
fit hand their arguments over."""

import ast
import inspect
import os
import re
import subprocess
import sys
import textwrap
import types
from pathlib import Path

import pytest
from PIL import Image

from particlejax import cli

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def _no_compilation_cache(monkeypatch):
    # In-process runs must not point this worker's JAX at the user's cache.
    monkeypatch.setenv("PARTICLEJAX_CACHE_DIR", "off")


def command(*args):
    return subprocess.run(
        [sys.executable, "-m", "particlejax.cli", *args],
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_the_console_script_is_declared():
    tomllib = pytest.importorskip("tomllib")  # Python 3.11+
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert project["project"]["scripts"]["particlejax"] == "particlejax.cli:main"


def test_help_lists_scenes_and_solvers():
    out = command("--help")
    assert out.returncode == 0
    for name in [*cli.SCENES, *cli.SOLVERS, "run", "bench", "fit"]:
        assert name in out.stdout
    run_help = command("run", "--help")
    assert run_help.returncode == 0 and "--t1" in run_help.stdout


def test_the_catalog_names_are_the_scenes_module():
    from particlejax import scenes

    for name in cli.SCENES:
        assert callable(getattr(scenes, name))


def test_a_bad_argument_exits_2_without_a_traceback():
    out = command("run", "cloht")
    assert out.returncode == 2
    assert "unknown scene 'cloht'" in out.stderr
    assert "Traceback" not in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize(
    "argv, message",
    [
        (["run", "nope"], "unknown scene"),
        (["run", "--dt", "0"], "--dt: must be a finite number > 0"),
        (["run", "--t1", "soon"], "--t1: expected a number"),
        (["run", "--solver", "rk5"], "invalid choice: 'rk5'"),
        (["run", "chain", "-p", "n=0"], "chain: n:"),
        (["run", "chain", "-p", "links=3"], "chain has no parameter 'links'"),
        (["run", "chain", "-p", "n"], "expected KEY=VALUE"),
        (["run", "cloth", "-p", "links='ropes'"], "links: expected 'rods'"),
        (["run", "--out", "movie.avi"], "the suffix picks the format"),
        (["run", "--out", "/no/such/folder/m.gif"], "does not exist"),
        (["run", "pendulum", "--t1", "1", "--dt", "2"], "smaller than --t1"),
        (["run", "tinkertoy", "--multipliers", "tridiagonal"], "Tridiagonal"),
        (["frobnicate"], "invalid choice: 'frobnicate'"),
        ([], "usage"),
    ],
)
def test_bad_arguments(argv, message, capsys):
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert message in err
    assert "Traceback" not in err


def test_run_writes_a_movie_and_a_true_summary(tmp_path, capsys):
    out = tmp_path / "p.gif"
    argv = ["run", "pendulum", "--t1", "0.4", "--dt", "1e-3", "--out", str(out)]
    assert cli.main([*argv, "--fps", "10", "-p", "length=0.5"]) == 0
    summary = capsys.readouterr().out.strip()
    assert summary.count("\n") == 0  # one line
    assert re.search(r"\b400 steps\b", summary)
    assert "0.4 s simulated" in summary
    c = float(re.search(r"max \|C\| (\S+),", summary).group(1))
    drift = float(re.search(r"energy drift (\S+)", summary).group(1))
    assert 0 <= c < 1e-8 and 0 <= drift < 1e-8
    assert Image.open(out).n_frames == 5  # 0.4 s at 10 frames a second, both ends


def test_a_blow_up_exits_1_with_the_reason(capsys):
    argv = ["run", "spring", "--solver", "euler", "--dt", "0.5", "--t1", "100"]
    assert cli.main([*argv, "-p", "ks=1e4", "--no-movie"]) == 1
    err = capsys.readouterr().err
    assert "non-finite" in err and "smaller dt" in err


@pytest.mark.parametrize("name", ["bench", "fit"])
def test_bench_and_fit_get_their_arguments(name, monkeypatch):
    seen = []
    fake = types.ModuleType(f"particlejax.{name}")
    fake.main = lambda argv: seen.append(argv) or 0
    monkeypatch.setitem(sys.modules, f"particlejax.{name}", fake)
    assert cli.main([name, "--quick", "x"]) == 0
    assert seen == [["--quick", "x"]]


@pytest.mark.parametrize("name", ["bench", "fit"])
def test_bench_and_fit_missing_exit_2(name, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, f"particlejax.{name}", None)  # import fails
    assert cli.main([name]) == 2
    assert "not available" in capsys.readouterr().err


# ----------------------------------------------------------------------------------
# The base install runs the main job; what it lacks fails before anything runs.


def script(code, env=None, timeout=180):
    """Run Python code in a fresh process, the compilation cache off."""
    environ = {**os.environ, "PARTICLEJAX_CACHE_DIR": "off", **(env or {})}
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=environ,
    )


@pytest.mark.parametrize(
    "blocked, out",
    [("matplotlib", "m.gif"), ("PIL", "m.gif"), ("matplotlib", "m.html")],
)
def test_a_missing_movie_tool_fails_before_simulating(blocked, out, tmp_path):
    # None in sys.modules makes the import fail, as if the package were absent.
    out = script(
        f"""
        import sys
        sys.modules[{blocked!r}] = None
        from particlejax import cli
        code = cli.main(["run", "pendulum", "--out", {str(tmp_path / out)!r}])
        print(code, "jax" in sys.modules)
        """
    )
    assert out.stdout.split() == ["2", "False"]  # refused before JAX, so before any run
    assert len(out.stderr.strip().splitlines()) == 1
    assert "--no-movie" in out.stderr and "Traceback" not in out.stderr
    assert ("matplotlib" if blocked == "matplotlib" else "import") in out.stderr


def test_mp4_without_ffmpeg_fails_before_simulating(tmp_path):
    out = script(
        f"""
        import sys
        from particlejax import cli
        code = cli.main(["run", "pendulum", "--out", {str(tmp_path / "m.mp4")!r}])
        print(code, "jax" in sys.modules)
        """,
        env={"PATH": str(tmp_path)},  # an empty folder: no ffmpeg on it
    )
    assert out.stdout.split() == ["2", "False"]
    assert "needs ffmpeg" in out.stderr


def test_the_run_without_a_movie_needs_no_matplotlib():
    out = script(
        """
        import sys
        sys.modules["matplotlib"] = None
        from particlejax import cli
        code = cli.main(["run", "pendulum", "--t1", "0.01", "--no-movie"])
        print(code, any(m.startswith("matplotlib") and sys.modules[m] for m in sys.modules))
        """
    )
    assert out.stdout.split()[-2:] == ["0", "False"], out.stderr
    assert "10 steps" in out.stdout


@pytest.mark.parametrize(
    "blocked, argv, message",
    [
        ("scipy", ["--quick"], "the work-precision section needs scipy"),
        ("matplotlib", ["--only", "drift"], "the charts need matplotlib"),
    ],
)
def test_the_bench_without_a_tool_fails_before_running(
    blocked, argv, message, tmp_path
):
    out = script(
        f"""
        import sys
        sys.modules[{blocked!r}] = None
        from particlejax import cli
        code = cli.main(["bench", *{argv!r}, "--out", {str(tmp_path)!r}])
        print(code, "jax" in sys.modules)
        """
    )
    assert out.stdout.split() == ["2", "False"]
    assert out.stderr.startswith(f"particlejax bench: {message}")
    fix = "--only stability drift perf" if blocked == "scipy" else "--no-charts"
    assert fix in out.stderr and len(out.stderr.strip().splitlines()) == 1


def test_bench_help_calls_itself_particlejax_bench():
    out = command("bench", "--help")
    assert out.returncode == 0
    assert out.stdout.startswith("usage: particlejax bench")


def distribution(requirement: str) -> str:
    name = re.match(r"[A-Za-z0-9_.-]+", requirement).group(0)
    return re.sub(r"[-_.]+", "-", name).lower()


def imports_of(path: Path):
    """(top-level module, inside a function?, inside try/except ImportError?) for
    each absolute import in a file."""
    found = []

    def visit(node, in_function, guarded):
        if isinstance(node, ast.Import | ast.ImportFrom):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            else:
                names = [node.module] if node.level == 0 else []
            found.extend((n.split(".")[0], in_function, guarded) for n in names)
        in_function |= isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef)
        if isinstance(node, ast.Try):
            caught = {getattr(h.type, "id", None) for h in node.handlers} & {
                "ImportError",
                "ModuleNotFoundError",
            }
            for child in node.body:
                visit(child, in_function, guarded or bool(caught))
            for child in node.handlers + node.orelse + node.finalbody:
                visit(child, in_function, guarded)
            return
        for child in ast.iter_child_nodes(node):
            visit(child, in_function, guarded)

    visit(ast.parse(path.read_text()), False, False)
    return found


def test_every_import_is_declared():
    tomllib = pytest.importorskip("tomllib")  # Python 3.11+
    from importlib.metadata import packages_distributions

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    base = {distribution(r) for r in project["dependencies"]}
    bench = base | {distribution(r) for r in project["optional-dependencies"]["bench"]}
    owners = packages_distributions()
    undeclared = []
    for path in sorted((ROOT / "particlejax").rglob("*.py")):
        declared = bench if "bench" in path.parts else base
        for module, in_function, guarded in imports_of(path):
            if module in sys.stdlib_module_names or module == "particlejax":
                continue
            if module == "scipy":  # optional: the bench's, and only where used
                assert "bench" in path.parts and in_function, path
            dists = {distribution(d) for d in owners.get(module, [module])}
            if not dists & declared and not guarded:
                undeclared.append(f"{path.relative_to(ROOT)}: {module}")
    assert not undeclared, undeclared


def test_import_particlejax_loads_nothing_heavy():
    out = script(
        """
        import sys
        import particlejax as pj
        print("jax" in sys.modules)
        [getattr(pj, name) for name in pj.__all__ if name != "plot"]
        print(sorted({m.split(".")[0] for m in sys.modules} & {"matplotlib", "scipy", "PIL"}))
        """
    )
    assert out.stdout.split("\n")[:2] == ["False", "[]"], out.stderr


def test_the_lazy_names_are_the_modules_names():
    import particlejax as pj

    tree = ast.parse((ROOT / "particlejax" / "__init__.py").read_text())
    (checking,) = [n for n in tree.body if isinstance(n, ast.If)]  # TYPE_CHECKING
    typed = {a.asname or a.name for n in checking.body for a in n.names}
    assert typed == set(pj.__all__)
    for name in pj.__all__:
        assert name in dir(pj)
        value = getattr(pj, name)
        if name not in ("plot", "scenes"):
            assert getattr(value, "__name__", name) == name
    import particlejax.ensemble  # noqa: F401  (binds the module on the package)
    import particlejax.fit  # noqa: F401

    assert callable(pj.fit) and callable(pj.ensemble)  # still the functions
    assert pj.multipliers.__name__ == "particlejax.multipliers"
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        _ = pj.nope


# ----------------------------------------------------------------------------------
# Options that mean nothing are refused, as the API refuses them.


@pytest.mark.parametrize(
    "argv, message",
    [
        (["run", "chain", "--rtol", "1e-6"], "--rtol: rk4 takes fixed steps"),
        (
            ["run", "chain", "--solver", "euler", "--atol", "1e-9"],
            "--atol: euler takes",
        ),
        (["run", "chain", "--rtol", "1e-6"], "pick an adaptive solver (--solver bosh3"),
        (["run", "chain", "--no-movie", "--fps", "10"], "--fps sets the movie"),
        (["run", "chain", "--no-movie", "--out", "x.gif"], "--out sets the movie"),
        (["run", "chain", "--no-cache", "--cache-dir", "x"], "contradict"),
        (["run", "chain", "-p", "multipliers=dense"], "set it with --multipliers"),
        (
            ["run", "chain", "-p", "n=abc"],
            "chain: -p n=abc: n takes an int (default 8), got 'abc'",
        ),
        (["run", "chain", "-p", "n=2.5"], "n takes an int (default 8)"),
        (
            ["run", "spring", "-p", "ks=stiff"],
            "ks takes a number (default 100.0), got 'stiff'",
        ),
        (["run", "cloth", "-p", "links=3"], "links takes a string (default 'rods')"),
        (
            ["run", "double_pendulum", "-p", "masses=(1,)"],
            "masses takes 2 numbers, written (1.0,1.0)",
        ),
        (["run", "chain", "-p", "lenght=2"], "did you mean length?"),
        (
            ["run", "chain", "--rtl", "1e-6"],
            "particlejax run: error: unrecognized arguments: --rtl 1e-6; did you mean --rtol?",
        ),
        (["run", "cloht"], "did you mean cloth?"),
        (["run", "--solver", "rk5"], "did you mean rk4?"),
    ],
)
def test_refused_before_anything_runs(argv, message, capsys):
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert message in err
    assert len(err.strip().splitlines()) == 1


def test_an_api_refusal_comes_before_compiling(monkeypatch, capsys):
    import particlejax as pj

    def simulate(*args, **kwargs):
        raise AssertionError("simulate was called")

    monkeypatch.setattr(pj, "simulate", simulate)
    assert cli.main(["run", "tinkertoy", "--multipliers", "tridiagonal"]) == 2
    assert "pj.Tridiagonal() needs rows" in capsys.readouterr().err


def test_an_adaptive_solver_takes_tolerances(capsys):
    argv = ["run", "orbit", "--solver", "tsit5", "--rtol", "1e-9", "--atol", "1e-12"]
    assert cli.main([*argv, "--t1", "0.5", "--no-movie"]) == 0
    out = capsys.readouterr()
    assert "0.5 s simulated" in out.out and out.err == ""


def test_a_fixed_step_run_takes_whole_steps_and_says_so(capsys):
    argv = ["run", "pendulum", "--t1", "0.37", "--dt", "0.1", "--no-movie"]
    assert cli.main(argv) == 0
    out = capsys.readouterr()
    assert (
        "--t1 0.37 is not a whole number of --dt 0.1 steps: taking 4 steps, to t1 = 0.4"
        in out.err
    )
    assert re.search(r"\b4 steps\b", out.out) and "0.4 s simulated" in out.out


@pytest.mark.parametrize("name", list(cli.SCENES))
def test_each_default_t1_is_whole_steps(name):
    _, t1, dt, _ = cli.SCENES[name]
    assert abs(t1 / dt - round(t1 / dt)) < 1e-9


# ----------------------------------------------------------------------------------
# Help tells what each scene takes.


@pytest.mark.parametrize("name", list(cli.SCENES))
def test_the_parameter_table_is_the_scene_signature(name):
    import numpy as np

    from particlejax import scenes

    signature = inspect.signature(getattr(scenes, name))
    table = cli.scene_parameters(name)
    expected = [p for p in signature.parameters if p not in cli.OWN_OPTIONS]
    assert list(table) == expected
    for key, (kind, text, length) in table.items():
        default = signature.parameters[key].default
        assert eval(text, {"pi": np.pi}) == default  # the default as help shows it
        python = {"int": int, "float": float, "str": str, "bool": bool, "tuple": tuple}
        assert isinstance(default, python[kind])
        assert length == (len(default) if kind == "tuple" else 0)


def test_run_help_lists_parameters_and_defaults():
    out = command("run", "--help")
    assert out.returncode == 0
    text = out.stdout
    assert "orbit            a two-body Kepler orbit; --t1 12.566 --dt 0.002" in text
    assert "n=8 length=1.0 g=9.81 mass=1.0 angle=pi/2" in text
    assert "rows=8 cols=8 links='rods'" in text
    assert "PARTICLEJAX_CACHE_DIR" in text


def test_help_answers_without_jax():
    out = script(
        """
        import sys
        from particlejax import cli
        code = cli.main(["run", "--help"])
        print(code, "jax" in sys.modules)
        """
    )
    assert out.stdout.split()[-2:] == ["0", "False"]


# ----------------------------------------------------------------------------------
# The compilation cache, and a summary that says where the time went.


def test_where_the_cache_lives(monkeypatch, tmp_path):
    parse = lambda *a: cli.build_parser().parse_args(["run", *a])
    monkeypatch.delenv("PARTICLEJAX_CACHE_DIR", raising=False)
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert cli.cache_dir(parse()) == str(tmp_path / "particlejax" / "jax")
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert cli.cache_dir(parse()) == os.path.expanduser("~/.cache/particlejax/jax")
    assert cli.cache_dir(parse("--cache-dir", "/x")) == "/x"
    assert cli.cache_dir(parse("--no-cache")) is None
    monkeypatch.setenv("PARTICLEJAX_CACHE_DIR", "/y")
    assert cli.cache_dir(parse()) == "/y"
    assert cli.cache_dir(parse("--cache-dir", "/x")) == "/x"
    for off in ("off", "0", ""):
        monkeypatch.setenv("PARTICLEJAX_CACHE_DIR", off)
        assert cli.cache_dir(parse()) is None


def test_the_rollout_is_kept_in_the_cache(tmp_path):
    # JAX keeps no program with a host callback: diffrax's error_if on dt0 (and
    # StepTo's checks of its times) kept the rollout out of the cache; the fixed
    # steps now run on a grid checked in NumPy, with no callback.
    out = script(
        f"""
        from particlejax import cli
        cli.main(["run", "pendulum", "--t1", "0.01", "--no-movie",
                  "--cache-dir", {str(tmp_path)!r}])
        """,
        env={"PARTICLEJAX_CACHE_DIR": ""},
    )
    assert "10 steps" in out.stdout, out.stderr
    assert any("_rollout" in p.name for p in tmp_path.iterdir())


def test_the_summary_accounts_for_the_wall_time(tmp_path, capsys):
    out = tmp_path / "p.html"
    argv = ["run", "spring", "--t1", "0.2", "--out", str(out), "--fps", "10"]
    assert cli.main(argv) == 0
    summary = capsys.readouterr().out
    match = re.search(
        r"; ([\d.]+) s wall: import ([\d.]+), compile ([\d.]+), simulate ([\d.]+), "
        r"movie ([\d.]+), other (-?[\d.]+)",
        summary,
    )
    assert match, summary
    wall, *parts = map(float, match.groups())
    # wall is printed to 0.1 s (+-0.05), each of the six parts to 0.01 s.
    assert sum(parts) == pytest.approx(wall, abs=0.05 + 6 * 0.005 + 1e-9)
    assert all(p >= 0 for p in parts[:-1]) and abs(parts[-1]) < 0.5 * wall


def test_a_driven_scene_reports_energy_change_not_drift(capsys):
    """The drive does work on a driven scene: its energy change is no drift."""
    assert cli.main(["run", "kapitza", "--t1", "0.01", "--no-movie"]) == 0
    summary = capsys.readouterr().out
    assert "energy change" in summary and "drive does work" in summary
    assert "energy drift" not in summary


def test_float32_run_of_a_24x24_rod_cloth(tmp_path):
    # The CLI's default cloth integrator (the fast projection at 1/60 s) in
    # float32 on a cloth big enough that lineax's CG once called its first
    # multiplier solve a breakdown (the run stopped at step 1, non-finite).
    out = command(
        "run", "cloth", "-p", "rows=24", "-p", "cols=24", "--float32",
        "--t1", "0.1", "--no-movie", "--no-cache",
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert "6 steps (fast-projection" in out.stdout, out.stdout
