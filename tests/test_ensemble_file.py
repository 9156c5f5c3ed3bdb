"""`pj.ensemble_to_file`: a batch streamed to a directory a chunk of members at a
time. Each member equals `pj.ensemble`'s of the same call (float64 and float32),
an interrupted run resumes after its last complete chunk without recomputing it,
another run in the directory is refused, a blow-up is raised after every member
is on disk, and bad arguments are named. Across processes: tests/test_distributed.py."""

import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import particlejax as pj
from particlejax import distributed

KS = [10.0, 20.0, 1e7, 40.0, 50.0]  # member 2 blows up at dt = 1e-2
T1, DT = 0.5, 1e-2


def sweep(ks=KS):
    scene, state0 = pj.scenes.spring()
    return scene, state0, dict(vary=lambda s: s.forces[0].ks, values=jnp.array(ks))


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_members_equal_the_ensemble_and_a_blow_up_is_raised_after_all_are_written(
    tmp_path, dtype
):
    with jax.enable_x64(dtype == "float64"):
        scene, state0, options = sweep()
        ref = pj.ensemble(scene, state0, T1, DT, throw=False, save_every=5, **options)
        with pytest.raises(pj.SimulationError, match="1 of 5 rollouts failed; the "
                           "first, member 2, at t = .* are in"):  # fmt: skip
            pj.ensemble_to_file(
                scene,
                state0,
                T1,
                DT,
                tmp_path,
                chunk_members=2,
                save_every=5,
                **options,
            )
        back = pj.load(tmp_path)
        status = pj.ensemble_to_file(  # complete already: read back, not rerun
            scene, state0, T1, DT, tmp_path, chunk_members=2, save_every=5,
            throw=False, **options,
        )  # fmt: skip
    assert back.q.shape == ref.q.shape == (5, 11, 2, 2)
    assert back.q.dtype == np.dtype(dtype)
    for field in ("t", "q", "v"):
        np.testing.assert_array_equal(getattr(back, field), getattr(ref, field))
    for field in ("code", "t", "steps"):
        np.testing.assert_array_equal(
            getattr(back.status, field), getattr(ref.status, field)
        )
        np.testing.assert_array_equal(
            getattr(status, field), getattr(ref.status, field)
        )
    assert int(status.code[2]) != 0 and np.all(np.delete(status.code, 2) == 0)
    assert pj.io.read_metadata(tmp_path / "member-000000.npz")["scene"] is not None
    assert not (tmp_path / "ensemble-progress.json").exists()


def test_an_interrupted_run_resumes_after_its_last_chunk(tmp_path, monkeypatch):
    scene, state0, options = sweep([10.0, 20.0, 30.0, 40.0, 50.0])
    ref = pj.ensemble(scene, state0, T1, DT, save_every=5, **options)
    module = sys.modules["particlejax.ensemble"]
    calls = []
    write = distributed.write_members

    def killed_in_the_second_chunk(directory, traj, scene, offset, count):
        if offset == 2:
            write(directory, traj, scene, offset, 1)  # half of it on disk
            raise KeyboardInterrupt
        write(directory, traj, scene, offset, count)

    def counted(*args, **kwargs):
        calls.append(kwargs["values"])
        return ensemble(*args, **kwargs)

    ensemble = module.ensemble
    monkeypatch.setattr(module, "ensemble", counted)
    monkeypatch.setattr(distributed, "write_members", killed_in_the_second_chunk)
    run = lambda: pj.ensemble_to_file(
        scene, state0, T1, DT, tmp_path, chunk_members=2, save_every=5, **options
    )
    with pytest.raises(KeyboardInterrupt):
        run()
    with pytest.raises(pj.FileError, match="an incomplete ensemble: 2 of 5 members"):
        pj.load(tmp_path)  # no ensemble.json yet
    monkeypatch.setattr(distributed, "write_members", write)
    calls.clear()
    run()
    # Chunks 1 and 2 rerun (the last padded to 2 members: one program); chunk 0 not.
    np.testing.assert_array_equal(np.stack(calls), [[30.0, 40.0], [50.0, 50.0]])
    back = pj.load(tmp_path)
    np.testing.assert_array_equal(back.q, ref.q)
    np.testing.assert_array_equal(back.status.code, ref.status.code)

    # Another run in the same directory: refused, then overwritten on request.
    other = dict(options, values=jnp.array([1.0, 2.0, 3.0]))
    with pytest.raises(ValueError, match="holds another ensemble.*resume=False"):
        pj.ensemble_to_file(
            scene, state0, T1, DT, tmp_path, chunk_members=2, save_every=5, **other
        )
    pj.ensemble_to_file(
        scene, state0, T1, DT, tmp_path, chunk_members=2, save_every=5,
        resume=False, **other,
    )  # fmt: skip
    assert pj.load(tmp_path).q.shape[0] == 3
    assert not (tmp_path / "member-000003.npz").exists()  # the old run's removed


def test_a_batch_of_states_and_saved_multipliers_stream_through(tmp_path):
    scene, _ = pj.scenes.chain(2)
    angles = np.linspace(0.2, 1.0, 3)
    states = pj.State(np.stack([pj.scenes.chain(2, angle=a)[1].q for a in angles]))
    kw = dict(save_every=10, save_multipliers=True)
    ref = pj.ensemble(scene, states, 0.05, 1e-3, **kw)
    pj.ensemble_to_file(scene, states, 0.05, 1e-3, tmp_path, chunk_members=2, **kw)
    back = pj.load(tmp_path)
    np.testing.assert_array_equal(back.q, ref.q)
    assert len(back.multipliers) == len(ref.multipliers)
    for a, b in zip(back.multipliers, ref.multipliers, strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize(
    "kwargs, error, message",
    [
        (dict(chunk_members=0), ValueError, "chunk_members: must be >= 1"),
        (dict(chunk_members=2.0), TypeError, "chunk_members: expected an int"),
        (dict(chunk_members=2, vary=lambda s: s.mass), ValueError, "vary and values"),
    ],
)
def test_bad_arguments_are_named(tmp_path, kwargs, error, message):
    scene, state0 = pj.scenes.spring()
    with pytest.raises(error, match=message):
        pj.ensemble_to_file(scene, state0, T1, DT, tmp_path, **kwargs)


@pytest.mark.parametrize(
    "t1, dt, error, message",
    [
        ("1.0", DT, TypeError, "t1: expected a number"),
        (T1, None, TypeError, "dt: expected a number"),
        (T1, -DT, ValueError, "dt: must be a finite number > 0"),
        (float("nan"), DT, ValueError, "t1: must be a finite number"),
    ],
)
def test_bad_times_are_named_before_anything_is_written(
    tmp_path, t1, dt, error, message
):
    """t1 and dt get pj.simulate's errors, not Python's float() one, and the
    directory is not created."""
    scene, state0 = pj.scenes.spring()
    out = tmp_path / "run"
    with pytest.raises(error, match=message):
        pj.ensemble_to_file(scene, state0, t1, dt, out, chunk_members=1)
    assert not out.exists()


def test_the_readme_example_runs(tmp_path, monkeypatch):
    """The README's block, with the multi-process recipe's scene and states."""
    import re
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    (code,) = re.findall(
        r"```python\n([^`]*pj\.ensemble_to_file\(.*?)```", readme, re.S
    )
    scene, _ = pj.scenes.chain(3)
    angles = np.linspace(0.2, 1.4, 8)
    states = pj.State(np.stack([pj.scenes.chain(3, angle=a)[1].q for a in angles]))
    monkeypatch.chdir(tmp_path)
    namespace = dict(pj=pj, scene=scene, states=states)
    exec(compile(code, "README.md", "exec"), namespace)
    assert namespace["traj"].q.shape == (8, 6, 4, 2)
    assert namespace["status"].code.shape == (8,) and np.all(namespace["status"].ok)
    ref = pj.ensemble(scene, states, 0.05, 1e-3, save_every=10)
    np.testing.assert_array_equal(namespace["traj"].q, ref.q)
