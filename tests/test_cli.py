"""The `particlejax` command: help lists the scenes and solvers, a run writes a movie
and a true summary, bad arguments exit 2 with one line (no traceback), and bench /
fit hand their arguments over."""

import re
import subprocess
import sys
import types
from pathlib import Path

import pytest
from PIL import Image

from particlejax import cli

ROOT = Path(__file__).resolve().parents[1]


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
