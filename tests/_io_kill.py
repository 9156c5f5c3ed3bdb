"""Kill-and-resume trials of `pj.simulate_to_file` (used by tests/test_io_kill.py).

Run as a script, it is a zygote: it imports particlejax once (without starting
JAX's runtime, so forking it is safe), then for each trial forks a writer, lets it
write one to three chunks and a random part of the next, kills it with SIGKILL,
and keeps a copy of the directory as the kill left it. The kills are counted in
the writer's chunks (it reports each on a pipe), not in seconds, so the writers
are killed mid-run on a loaded machine too. The test then resumes every copy and compares it
with one uninterrupted run.

A writer replaces `pj.simulate` by `standin`, a NumPy rollout with the same
contract (fixed steps to the StepTo times, every save_every-th row and the last),
so a trial costs a fork rather than a compilation; that a chunk of the real
`pj.simulate` equals the same steps of one run is tested in tests/test_io.py.

    python tests/_io_kill.py WORKDIR KILLS SEED
    python tests/_io_kill.py hold DIRECTORY    (a writer paused mid-rollout)
"""

from __future__ import annotations

import json
import os
import random
import shutil
import signal
import sys
import time
from pathlib import Path

import numpy as np

T1, DT, CHUNK_STEPS, SAVE_EVERY = 0.2, 1e-3, 10, 2


def standin(
    scene, state, t1, dt, *, t0, stepsize_controller, save_every, throw, **kwargs
):
    """A harmonic oscillator stepped by symplectic Euler to the StepTo times; the
    rows of `pj.simulate`'s layout: t (T,), q and v (T, n, d), with a status (as
    NumPy arrays: no JAX operation to compile in each new writer)."""
    import particlejax as pj

    ts = np.asarray(stepsize_controller.ts, dtype=np.float64)
    q, v = np.array(state.q, dtype=np.float64), np.array(state.v, dtype=np.float64)
    keep = sorted(set(range(0, len(ts), save_every)) | {len(ts) - 1})
    rows_q, rows_v = [], []
    for i in range(len(ts)):
        if i in keep:
            rows_q.append(q.copy())
            rows_v.append(v.copy())
        if i + 1 < len(ts):
            h = ts[i + 1] - ts[i]
            q = q + h * v
            v = v - h * (q - 0.5)
    status = pj.Status(
        code=np.asarray(pj.state.OK), t=ts[-1], steps=np.asarray(len(ts) - 1)
    )
    return pj.Trajectory(ts[keep], np.stack(rows_q), np.stack(rows_v), status=status)


def problem():
    """The scene and start state of every trial (two free particles)."""
    import particlejax as pj

    q = np.array([[0.0, 0.0], [1.0, 0.5]])
    return pj.Scene(np.ones(2)), pj.State(q, np.array([[0.1, 0.0], [0.0, -0.2]]))


def write(directory: Path, t1: float = T1, simulate=standin) -> None:
    """One writer's work: the rollout in `directory`, resumed."""
    import particlejax as pj
    from particlejax import io

    io.simulate = simulate
    scene, state0 = problem()
    pj.simulate_to_file(
        scene,
        state0,
        t1,
        DT,
        directory,
        chunk_steps=CHUNK_STEPS,
        save_every=SAVE_EVERY,
    )


def _fork(target) -> tuple[int, int]:
    """Fork a writer running `target()`; (pid, fd it reports readiness on)."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the writer
        os.close(r)
        try:
            import jax

            jax.config.update("jax_enable_x64", True)
            target(ready=lambda: os.write(w, b"r"))
        finally:
            os._exit(0)
    os.close(w)
    return pid, r


def main(work: Path, kills: int, seed: int) -> None:
    import particlejax  # noqa: F401  (imported once, before any fork)

    rng = random.Random(seed)
    work.mkdir(parents=True, exist_ok=True)
    directory = work / "run"

    def calibrate(ready):
        write(work / "warm", t1=3 * CHUNK_STEPS * DT)  # JAX's first calls
        ready()
        start = time.perf_counter()
        write(work / "timed")
        (work / "duration").write_text(str(time.perf_counter() - start))

    pid, r = _fork(calibrate)
    os.read(r, 1)
    os.close(r)
    os.waitpid(pid, 0)
    # A kill lands at a uniform time within the chunk after the writer's k-th.
    chunks = round(T1 / DT) // CHUNK_STEPS
    chunk_s = float((work / "duration").read_text()) / chunks
    shutil.rmtree(work / "warm")
    shutil.rmtree(work / "timed")

    def writer(ready):
        write(work / "warm-up", t1=3 * CHUNK_STEPS * DT)  # as in calibrate
        ready()

        def reporting(*args, **kwargs):
            ready()  # one byte per chunk begun
            return standin(*args, **kwargs)

        write(directory, simulate=reporting)

    trials = []
    for i in range(kills):
        if directory.exists() and _complete(directory):
            shutil.rmtree(directory)  # done: the next trials start a fresh one
        pid, r = _fork(writer)
        os.read(r, 1)
        begun = sum(len(os.read(r, 1)) for _ in range(rng.randint(1, 3)))
        delay = rng.uniform(0, chunk_s)
        time.sleep(delay)
        os.kill(pid, signal.SIGKILL)
        os.close(r)
        _, code = os.waitpid(pid, 0)
        snapshot = work / f"kill-{i:03d}"
        if directory.exists():
            shutil.copytree(directory, snapshot, symlinks=True)
        shutil.rmtree(work / "warm-up", ignore_errors=True)
        trials.append(
            {
                "chunks_begun": begun,
                "delay": delay,
                "killed": os.WIFSIGNALED(code),
                "snapshot": snapshot.name if snapshot.exists() else None,
            }
        )
    (work / "trials.json").write_text(json.dumps({"trials": trials}))


def _complete(directory: Path) -> bool:
    try:
        manifest = json.loads((directory / "manifest.json").read_text())
    except (OSError, ValueError):
        return False
    status = manifest.get("status") or {}
    return status.get("steps") == manifest.get("steps")


def hold(directory: Path) -> None:
    """A writer that stops after its first chunk until a line comes on stdin."""
    import jax

    jax.config.update("jax_enable_x64", True)
    calls = []

    def paused(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:  # chunk 0 is on disk
            print("writing", flush=True)
            sys.stdin.readline()
        return standin(*args, **kwargs)

    write(directory, simulate=paused)
    print("done", flush=True)


if __name__ == "__main__":
    if sys.argv[1] == "hold":
        hold(Path(sys.argv[2]))
    else:
        main(Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]))
