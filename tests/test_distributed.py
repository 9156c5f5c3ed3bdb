"""`pj.ensemble` across processes: two local processes joined by jax.distributed
(coordinator on 127.0.0.1, gloo CPU collectives), two forced host devices each,
one batch sharded over all four devices. The README's recipe runs as written and
its gathered result equals this process's one-device run bit for bit (float64);
a member that blows up makes both processes raise the same error (float32), and
each writes its own members (`save_members`, `pj.ensemble_to_file`). The
launcher's own behaviour (loopback environment, a failure ends the others) is
tested without JAX."""

import os
import re
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import jax
import numpy as np
import pytest

import particlejax as pj
from particlejax import distributed

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
HEADING = "#### Across processes and hosts"
LIMIT = 150  # seconds for one two-process run on a loaded 2-core machine


def readme_recipe() -> tuple[str, str]:
    """The script and the command of the README's multi-process recipe."""
    text = README.read_text()
    start = text.index(HEADING)
    script = re.search(r"```python\n(.*?)```", text[start:], re.S)
    command = re.search(r"```bash\n(.*?)```", text[start:], re.S)
    assert script and command, "README: no recipe under " + HEADING
    return script.group(1), command.group(1).strip()


def run(command, cwd, shell=False):
    """`command` in its own session, PYTHONPATH on this checkout and this
    interpreter first on PATH; killed (with the processes it started) after
    LIMIT seconds."""
    env = dict(
        os.environ,
        PYTHONPATH=str(ROOT),
        PATH=os.pathsep.join([str(Path(sys.executable).parent), os.environ["PATH"]]),
    )
    env.pop("XLA_FLAGS", None)
    proc = subprocess.Popen(
        command,
        cwd=cwd,
        env=env,
        shell=shell,
        start_new_session=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        out, _ = proc.communicate(timeout=LIMIT)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGTERM)  # the launcher kills its processes
        out, _ = proc.communicate(timeout=30)
        pytest.fail(f"timed out after {LIMIT} s:\n{out[-3000:]}")
    return proc.returncode, out


def test_readme_recipe_equals_one_process_bit_for_bit(tmp_path):
    script, command = readme_recipe()
    assert command.startswith("python -m particlejax.distributed --processes 2 ")
    (tmp_path / "sweep.py").write_text(script)
    code, out = run(command, tmp_path, shell=True)
    assert code == 0, out[-3000:]
    q = np.load(tmp_path / "q.npy")

    # The same batch in this process (x64 on), on one device: 8 members at once
    # where each distributed device ran 2; the same compiled arithmetic per member.
    scene, _ = pj.scenes.chain(3)
    angles = np.linspace(0.2, 1.4, 8)
    states = pj.State(np.stack([pj.scenes.chain(3, angle=a)[1].q for a in angles]))
    one = pj.ensemble(
        scene, states, 0.05, 1e-3, save_every=10, devices=jax.devices()[:1]
    )
    assert q.shape == (8, 6, 4, 2) and q.dtype == np.float64
    np.testing.assert_array_equal(q, np.asarray(one.q))
    assert np.ptp(q[:, -1], axis=0).max() > 0.1  # the members differ


BLOWUP = textwrap.dedent(
    """
    import json, sys
    import jax, jax.numpy as jnp, numpy as np
    import particlejax as pj

    pj.distributed.initialize()  # float32: x64 stays off
    k = jax.process_index()
    scene, state0 = pj.scenes.spring()
    ks = jnp.array([10.0, 20.0, 1e7, 40.0])  # member 2 blows up at dt = 1e-2
    sweep = dict(vary=lambda s: s.forces[0].ks, values=ks)
    kept = pj.ensemble(scene, state0, 1.0, 1e-2, throw=False, **sweep)
    idx, mine = pj.distributed.local_members(kept)
    whole = pj.distributed.gather(kept)
    here = pj.ensemble(
        scene, state0, 1.0, 1e-2, throw=False, devices=jax.local_devices()[:1], **sweep
    )
    pj.distributed.save_members("members", kept, scene)  # each its own members
    if k == 0:
        np.savez("whole.npz", q=whole.q, code=whole.status.code)
    try:
        pj.ensemble(scene, state0, 1.0, 1e-2, **sweep)
        error = None
    except pj.SimulationError as e:
        error = str(e)
    six = dict(vary=sweep["vary"], values=jnp.array([1.0, 2, 3, 1e7, 5, 6]))
    padded = pj.ensemble(scene, state0, 1.0, 1e-2, throw=False, **six)
    here6 = pj.ensemble(
        scene, state0, 1.0, 1e-2, throw=False, devices=jax.local_devices()[:1], **six
    )
    q6 = pj.distributed.gather(padded).q
    stream = lambda **kw: pj.ensemble_to_file(
        scene, state0, 1.0, 1e-2, "streamed", chunk_members=4, **six, **kw
    )  # two chunks over the four devices, the second padded
    streamed_codes = stream(throw=False).code.tolist()
    try:
        stream()  # complete: read back, and raised the same in every process
        streamed_error = None
    except pj.SimulationError as e:
        streamed_error = str(e)
    if k == 0:
        np.save("here6.npy", here6.q)
    try:
        pj.ensemble(scene, state0, 1.0, 1e-2, **six)
        padded_error = None
    except pj.SimulationError as e:
        padded_error = str(e)
    json.dump({
        "padded": [len(q6), bool(np.array_equal(q6, here6.q, equal_nan=True))],
        "padded_error": padded_error,
        "devices": len(jax.devices()),
        "local": len(jax.local_devices()),
        "sharded": len(kept.q.sharding.device_set),
        "dtype": str(whole.q.dtype),
        "codes": whole.status.code.tolist(),
        "equal": bool(np.array_equal(whole.q, np.asarray(here.q), equal_nan=True)),
        "indices": idx.tolist(),
        "mine": bool(np.array_equal(mine.q, whole.q[idx], equal_nan=True)),
        "error": error,
        "streamed": [streamed_codes, streamed_error],
    }, open(f"out-{k}.json", "w"))
    """
)


def test_a_blow_up_raises_the_same_error_in_every_process(tmp_path):
    import json

    (tmp_path / "blowup.py").write_text(BLOWUP)
    command = [
        sys.executable, "-m", "particlejax.distributed", "--processes", "2",
        "--devices-per-process", "2", "--timeout", str(LIMIT - 10),
        "--", sys.executable, "blowup.py",
    ]  # fmt: skip
    code, out = run(command, tmp_path)
    assert code == 0, out[-3000:]
    results = [json.loads((tmp_path / f"out-{k}.json").read_text()) for k in (0, 1)]
    for r in results:
        assert (r["devices"], r["local"], r["sharded"]) == (4, 2, 4)
        assert r["dtype"] == "float32"
        assert r["codes"][2] != 0 and r["codes"][:2] + r["codes"][3:] == [0, 0, 0]
        assert r["equal"] and r["mine"]
        assert "1 of 4 rollouts failed; the first, member 2, at t = " in r["error"]
    assert results[0]["error"] == results[1]["error"]
    # 6 members on 4 devices: padded to 8 for the run, the same values.
    assert all(r["padded"] == [6, True] for r in results)
    assert "member 3" in results[0]["padded_error"]
    assert results[0]["padded_error"] == results[1]["padded_error"]
    assert [r["indices"] for r in results] == [[0, 1], [2, 3]]

    # Each process wrote its own members; pj.load gathers the directory.
    loaded = pj.load(tmp_path / "members")
    whole = np.load(tmp_path / "whole.npz")
    np.testing.assert_array_equal(loaded.q, whole["q"])
    np.testing.assert_array_equal(loaded.status.code, whole["code"])
    assert loaded.q.shape[0] == 4 and loaded.q.dtype == np.float32

    # pj.ensemble_to_file across the processes: each chunk's members written by
    # the processes holding them; equal to one device's run, the same error in both.
    streamed = pj.load(tmp_path / "streamed")
    np.testing.assert_array_equal(streamed.q, np.load(tmp_path / "here6.npy"))
    codes, error = results[0]["streamed"]
    assert results[1]["streamed"] == [codes, error]
    assert codes[3] != 0 and codes[:3] + codes[4:] == [0, 0, 0, 0, 0]
    assert "1 of 6 rollouts failed; the first, member 3" in error


def test_saved_members_load_as_the_batch_and_a_missing_one_is_refused(tmp_path):
    scene, state0 = pj.scenes.spring()
    ks = np.array([10.0, 20.0, 1e7])
    batch = pj.ensemble(
        scene,
        state0,
        0.5,
        1e-2,
        throw=False,
        vary=lambda s: s.forces[0].ks,
        values=ks,
        save_every=10,
    )
    distributed.save_members(tmp_path / "run", batch, scene)
    loaded = pj.load(tmp_path / "run")
    for field in ("t", "q", "v"):
        np.testing.assert_array_equal(getattr(loaded, field), getattr(batch, field))
    np.testing.assert_array_equal(loaded.status.code, batch.status.code)
    assert int(loaded.status.code[2]) != 0
    leaves = pj.io.read_metadata(tmp_path / "run" / "member-000000.npz")["scene"]
    assert leaves is not None  # the scene is kept once, with member 0

    (tmp_path / "run" / "member-000001.npz").unlink()
    with pytest.raises(pj.FileError, match="member 1 is missing"):
        pj.load(tmp_path / "run")
    (tmp_path / "run" / "ensemble.json").write_text('{"format": "x"}')
    with pytest.raises(pj.FileError, match="not a particlejax ensemble manifest"):
        pj.load(tmp_path / "run")


# ----------------------------------------------------------------------------------
# The launcher, without JAX.


def test_environment_is_loopback_and_sets_the_device_count(monkeypatch):
    monkeypatch.setenv(
        "XLA_FLAGS", "--xla_foo=1 --xla_force_host_platform_device_count=8"
    )
    env = distributed.environment(1, 3, 12345, devices=2)
    assert env["JAX_COORDINATOR_ADDRESS"] == "127.0.0.1:12345"
    assert env["JAX_COORDINATOR_BIND_ADDRESS"] == "127.0.0.1:12345"
    assert (env["PARTICLEJAX_NUM_PROCESSES"], env["PARTICLEJAX_PROCESS_ID"]) == (
        "3",
        "1",
    )
    assert env["XLA_FLAGS"] == "--xla_foo=1 --xla_force_host_platform_device_count=2"
    assert env["JAX_PLATFORMS"] == "cpu"


WAIT_OR_FAIL = (
    "import os, sys, time\n"
    "k = int(os.environ['PARTICLEJAX_PROCESS_ID'])\n"
    "time.sleep(0.5) if k == 1 else time.sleep(60)\n"
    "sys.exit(3 if k == 1 else 0)\n"
)


def test_a_failed_process_ends_the_others_with_its_status(tmp_path):
    start = time.monotonic()
    code = distributed.launch(
        [sys.executable, "-c", WAIT_OR_FAIL], processes=3, timeout=50
    )
    assert code == 3
    assert time.monotonic() - start < 30  # not the 60 s process 0 would sleep
    code = distributed.launch(
        [sys.executable, "-c", "import time; time.sleep(60)"], processes=2, timeout=1
    )
    assert code == 124


SLEEP = (
    "import os, time\n"
    "open(f'pid-{os.environ[\"PARTICLEJAX_PROCESS_ID\"]}', 'w').write(str(os.getpid()))\n"
    "time.sleep(60)\n"
)


def test_a_sigterm_to_the_launcher_ends_its_processes(tmp_path):
    launcher = subprocess.Popen(
        [sys.executable, "-m", "particlejax.distributed", "--processes", "2", "--",
         sys.executable, "-c", SLEEP],
        cwd=tmp_path,
        env=dict(os.environ, PYTHONPATH=str(ROOT)),
        start_new_session=True,
    )  # fmt: skip
    try:
        files = [tmp_path / f"pid-{k}" for k in (0, 1)]
        deadline = time.monotonic() + 30
        while not all(f.exists() and f.read_text() for f in files):
            assert time.monotonic() < deadline, "the processes did not start"
            time.sleep(0.1)
        pids = [int(f.read_text()) for f in files]
        launcher.send_signal(signal.SIGTERM)
        assert launcher.wait(timeout=20) == 128 + signal.SIGTERM
        for pid in pids:
            with pytest.raises(ProcessLookupError):
                os.kill(pid, 0)  # gone (reaped by the launcher)
    finally:
        if launcher.poll() is None:
            os.killpg(launcher.pid, signal.SIGKILL)
        for f in tmp_path.glob("pid-*"):  # survivors of a failed test
            try:
                os.killpg(int(f.read_text()), signal.SIGKILL)
            except (ProcessLookupError, ValueError):
                pass


def test_initialize_without_launcher_or_cluster_is_one_process(tmp_path):
    code = (
        "import jax, particlejax as pj\n"
        "pj.distributed.initialize()\n"
        "print(jax.process_count(), jax.process_index())\n"
    )
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "SLURM"))}
    out = subprocess.run(
        [sys.executable, "-c", code],
        env=dict(env, PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu"),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split() == ["1", "0"]


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--processes", "0", "--", "true"], "--processes: expected at least 1"),
        (
            ["--processes", "2", "--devices-per-process", "0", "--", "true"],
            "--devices-per-process: expected at least 1",
        ),
        (["--processes", "2"], "no command to run"),
    ],
)
def test_launcher_refuses_bad_arguments(argv, message, capsys):
    with pytest.raises(SystemExit) as exit:
        distributed.main(argv)
    assert exit.value.code == 2 and message in capsys.readouterr().err
