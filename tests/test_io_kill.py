"""Kill-and-resume trials of `pj.simulate_to_file`: writers killed with SIGKILL at
random points, each directory resumed and compared bit for bit with one run.

The writers are forked from one zygote process (tests/_io_kill.py) and compute
their rows with a NumPy stand-in for `pj.simulate`, so a trial costs a fork, not a
compilation; the real simulate's chunks are compared with one run in test_io.py.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import _io_kill as kill
import diffrax
import numpy as np
import pytest

import particlejax as pj
from particlejax import io
from particlejax.integrate import time_grid

KILLS = 30

pytestmark = pytest.mark.skipif(
    not hasattr(os, "fork") or sys.platform == "win32", reason="needs fork, SIGKILL"
)


def _reference():
    scene, state0 = kill.problem()
    grid = time_grid(0.0, kill.T1, kill.DT)
    whole = kill.standin(
        scene,
        state0,
        kill.T1,
        kill.DT,
        t0=0.0,
        stepsize_controller=diffrax.StepTo(grid),
        save_every=kill.SAVE_EVERY,
        throw=False,
    )
    return [np.asarray(x) for x in (whole.t, whole.q, whole.v)]


def _leftovers(directory: Path) -> tuple[int, int]:
    """(temporary files, chunk files the manifest does not list) in `directory`."""
    names = os.listdir(directory)
    listed = {
        c["file"] for c in json.loads((directory / io.MANIFEST).read_text())["chunks"]
    }
    tmp = sum(name.endswith(".tmp") for name in names)
    unlisted = sum(n.startswith("chunk-") and n not in listed for n in names)
    return tmp, unlisted


def test_killed_writers_resume_to_one_run(tmp_path, monkeypatch):
    subprocess.run(
        [sys.executable, str(Path(kill.__file__)), str(tmp_path), str(KILLS), "0"],
        env=_env(),
        check=True,
        timeout=300,
    )
    trials = json.loads((tmp_path / "trials.json").read_text())["trials"]
    t, q, v = _reference()
    monkeypatch.setattr(io, "simulate", kill.standin)
    scene, state0 = kill.problem()
    figures = dict(kills=0, mid_run=0, stale_tmp=0, unlisted_chunk=0, identical=0)
    for trial in trials:
        figures["kills"] += 1
        figures["mid_run"] += trial["killed"]
        if trial["snapshot"] is None:  # killed before its manifest existed
            continue
        directory = tmp_path / trial["snapshot"]
        tmp, unlisted = _leftovers(directory)
        figures["stale_tmp"] += tmp > 0
        figures["unlisted_chunk"] += unlisted > 0
        # What a kill leaves is a prefix of the one run: no lost or mixed rows.
        part = pj.load(directory)
        rows = len(part)
        for name, x in zip("tqv", (t, q, v), strict=True):
            np.testing.assert_array_equal(np.asarray(getattr(part, name)), x[:rows])
        # The lock of the killed writer does not block; its leftovers are removed.
        status = pj.simulate_to_file(
            scene,
            state0,
            kill.T1,
            kill.DT,
            directory,
            chunk_steps=kill.CHUNK_STEPS,
            save_every=kill.SAVE_EVERY,
        )
        assert (
            int(status.code) == pj.state.OK
            and int(status.steps) == len(time_grid(0.0, kill.T1, kill.DT)) - 1
        )
        assert _leftovers(directory) == (0, 0)
        whole = pj.load(directory)
        for name, x in zip("tqv", (t, q, v), strict=True):
            np.testing.assert_array_equal(np.asarray(getattr(whole, name)), x)
        figures["identical"] += 1
    print("kill/resume:", figures)
    assert figures["kills"] == KILLS and figures["mid_run"] >= KILLS // 2
    assert figures["identical"] >= KILLS - 2


def _env():
    root = Path(__file__).resolve().parents[1]
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", JAX_ENABLE_X64="1")
    env["PYTHONPATH"] = os.pathsep.join([str(root), env.get("PYTHONPATH", "")])
    return env


def _paused_writer(directory: Path) -> subprocess.Popen:
    """A writer process holding `directory`, paused after its first chunk."""
    writer = subprocess.Popen(
        [sys.executable, str(Path(kill.__file__)), "hold", str(directory)],
        env=_env(),
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert writer.stdout.readline() == "writing\n"
    return writer


def test_a_second_writer_is_refused(tmp_path, monkeypatch):
    """Two processes, two scenes, one directory: the second is refused while the
    first writes (was: both finished "OK" with rows of both mixed), the first
    finishes its own rollout, and a writer killed mid-run leaves no stale lock."""
    monkeypatch.setattr(io, "simulate", kill.standin)
    _, state0 = kill.problem()
    heavier = pj.Scene(2 * np.ones(2))
    kwargs = dict(chunk_steps=kill.CHUNK_STEPS, save_every=kill.SAVE_EVERY)
    directory = tmp_path / "run"
    first = _paused_writer(directory)
    try:
        with pytest.raises(
            pj.FileError, match=f"another process \\(pid {first.pid}\\)"
        ):
            pj.simulate_to_file(heavier, state0, kill.T1, kill.DT, directory, **kwargs)
        with pytest.raises(pj.FileError, match="another process"):
            pj.simulate_to_file(
                heavier, state0, kill.T1, kill.DT, directory, resume=False, **kwargs
            )
        out, _ = first.communicate("go on\n", timeout=120)
    finally:
        first.kill()
    assert first.returncode == 0 and out == "done\n"
    t, q, v = _reference()
    whole = pj.load(directory)
    for name, x in zip("tqv", (t, q, v), strict=True):
        np.testing.assert_array_equal(np.asarray(getattr(whole, name)), x)

    # A writer killed while it holds the directory does not block the next one.
    other = tmp_path / "other"
    killed = _paused_writer(other)
    killed.send_signal(signal.SIGKILL)
    killed.wait(timeout=60)
    status = pj.simulate_to_file(
        heavier, state0, kill.T1, kill.DT, other, resume=False, **kwargs
    )
    assert int(status.code) == pj.state.OK
