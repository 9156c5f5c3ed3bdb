"""Trajectory files (pj.save / pj.load), rollouts streamed to disk
(pj.simulate_to_file), and failures that keep the data computed before them.

float64 (conftest). One small chain scene throughout, so its rollout compiles once
per distinct length.
"""

from __future__ import annotations

import json
import os
import pickle
import stat
import tempfile

import _io_kill as kill
import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import particlejax as pj
from particlejax import io
from particlejax.state import NONFINITE, OK

DT = 1e-2


class Bomb(pj.Force):
    """A force that is zero before time T and NaN from T on: a blow-up on cue.

    T: the time of the blow-up, shape ()."""

    T: jnp.ndarray

    def force(self, t, q, v, mass):
        return jnp.where(t >= self.T, jnp.nan, 0.0) * jnp.ones_like(q)


@pytest.fixture(scope="module")
def chain():
    return pj.scenes.chain(3)


@pytest.fixture(scope="module")
def rollout(chain):
    scene, state0 = chain
    return pj.simulate(scene, state0, 1.0, DT, save_every=5)


def _equal(a: pj.Trajectory, b: pj.Trajectory):
    for name in ("t", "q", "v"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape, name
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=name)


# ---------------------------------------------------------------- files


def test_round_trip_with_scene_and_status(tmp_path, chain, rollout):
    scene, _ = chain
    path = tmp_path / "run.npz"
    pj.save(path, rollout, scene)
    back = pj.load(path)
    _equal(back, rollout)
    for name in ("code", "t", "steps"):
        assert int(getattr(back.status, name) == getattr(rollout.status, name))
    assert int(back.status.code) == OK and float(back.status.t) == 1.0

    meta = io.read_metadata(path)
    assert meta["format"] == "particlejax.trajectory" and meta["version"] == 1
    assert meta["shapes"]["q"] == [21, 4, 2] and meta["dtype"] == "float64"
    assert meta["scene"]["blocks"]["constraints"] == ["Rod"]
    np.testing.assert_array_equal(meta["scene_leaves"][".mass"], np.asarray(scene.mass))

    # The stored leaves go back into a scene of the same structure.
    other = pj.scenes.chain(3, length=2.0, g=1.0)[0]
    restored = io.load_scene(path, like=other)
    np.testing.assert_array_equal(restored.constraints[0].length, 1.0)
    np.testing.assert_array_equal(restored.forces[0].g, [0.0, -9.81])
    with pytest.raises(ValueError, match="like"):
        io.load_scene(path, like=pj.scenes.chain(4)[0])


def test_round_trip_float32_without_status(tmp_path):
    t = np.linspace(0, 1, 7, dtype=np.float32)
    q = np.random.default_rng(0).normal(size=(7, 5, 3)).astype(np.float32)
    traj = pj.Trajectory(jnp.asarray(t), jnp.asarray(q), jnp.asarray(-q))
    pj.save(tmp_path / "f32", traj)  # the name is used as given
    back = pj.load(tmp_path / "f32")
    _equal(back, traj)
    assert back.status is None and back.q.dtype == jnp.float32


def test_save_refuses_a_batch(tmp_path, rollout):
    batch = pj.Trajectory(rollout.t[None], rollout.q[None], rollout.v[None])
    with pytest.raises(ValueError, match="trajectory"):
        pj.save(tmp_path / "b.npz", batch)
    with pytest.raises(TypeError, match="trajectory"):
        pj.save(tmp_path / "b.npz", rollout.q)


def test_crash_mid_write_keeps_the_previous_file(tmp_path, monkeypatch, rollout):
    path = tmp_path / "run.npz"
    pj.save(path, rollout)
    before = path.read_bytes()

    real = np.lib.format.write_array
    calls = []

    def crash_after_two_arrays(*args, **kwargs):
        calls.append(1)
        if len(calls) > 2:
            raise OSError("disk unplugged")
        return real(*args, **kwargs)

    monkeypatch.setattr(np.lib.format, "write_array", crash_after_two_arrays)
    half = pj.Trajectory(rollout.t, 2 * rollout.q, rollout.v)
    with pytest.raises(OSError, match="unplugged"):
        pj.save(path, half)
    assert len(calls) == 3  # it crashed halfway, after writing part of the file
    monkeypatch.undo()

    assert path.read_bytes() == before
    _equal(pj.load(path), rollout)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.npz"]  # no temp left


UNPICKLED = []


def _record():
    UNPICKLED.append(True)
    return "pwned"


class Payload:
    def __reduce__(self):
        return (_record, ())


def test_object_arrays_are_refused_without_unpickling(tmp_path, rollout):
    path = tmp_path / "evil.npz"
    meta = {"format": "particlejax.trajectory", "version": 1}
    meta["shapes"] = {"t": [1], "q": [1, 1, 2], "v": [1, 1, 2]}
    meta.update(dtype="float64", status=None, scene=None)
    evil = np.empty(1, dtype=object)
    evil[0] = Payload()
    np.savez(
        path,
        meta=np.frombuffer(json.dumps(meta).encode(), np.uint8),
        t=np.zeros(1),
        q=evil,
        v=np.zeros((1, 1, 2)),
    )
    assert pickle.loads(pickle.dumps(Payload())) == "pwned" and UNPICKLED
    UNPICKLED.clear()
    with pytest.raises(ValueError, match="unpickling"):
        pj.load(path)
    with pytest.raises(ValueError, match="unpickling"):
        io.read_metadata(path)
    assert not UNPICKLED


@pytest.mark.parametrize(
    "content, match",
    [
        (b"not a zip file at all", "not a readable"),
        (None, "metadata"),  # an npz without particlejax metadata
    ],
)
def test_foreign_files_are_refused(tmp_path, content, match):
    path = tmp_path / "x.npz"
    if content is None:
        np.savez(path, t=np.zeros(3))
    else:
        path.write_bytes(content)
    with pytest.raises(ValueError, match=match):
        pj.load(path)


def test_wrong_version_is_refused(tmp_path, rollout):
    path = tmp_path / "v.npz"
    meta = {"format": "particlejax.trajectory", "version": 99}
    np.savez(path, meta=np.frombuffer(json.dumps(meta).encode(), np.uint8))
    with pytest.raises(ValueError, match="version 99"):
        pj.load(path)


# ---------------------------------------------------------------- failures


def _blow_up_at(T, scene, state0):
    """A 4 s rollout that blows up at T, checked against a run stopped before T."""
    bomb = pj.Scene(
        scene.mass,
        scene.forces + (Bomb(jnp.asarray(T)),),
        scene.constraints,
        multipliers=scene.multipliers,
    )
    with pytest.raises(pj.SimulationError, match=r"t = 2\.(49|5)"):
        pj.simulate(bomb, state0, 4.0, DT, save_every=10)
    traj = pj.simulate(bomb, state0, 4.0, DT, save_every=10, throw=False)
    assert traj.status.code == NONFINITE
    # RK4's last stage reaches t + dt: the step from 2.49 to 2.5 is the first to
    # fail, and the status names the time it ended at.
    assert 2.49 <= float(traj.status.t) <= 2.5 + 1e-9
    assert len(traj) == 41 and not bool(traj.valid.all())
    kept = traj.completed()
    assert len(kept) == 25 and float(kept.t[-1]) == pytest.approx(2.4)
    # The failing step's row holds the non-finite state; the rows after it hold inf.
    assert not np.asarray(traj.valid[25:]).any()
    assert np.isinf(np.asarray(traj.t[26:])).all()

    # A run that never blows up (the bomb set for later: the same compiled program)
    # computes the same rows up to T, so they are those of a run stopped before T.
    later = eqx.tree_at(lambda s: s.forces[-1].T, bomb, jnp.asarray(1e9))
    whole = pj.simulate(later, state0, 4.0, DT, save_every=10)
    np.testing.assert_array_equal(kept.q, whole.q[:25])
    np.testing.assert_array_equal(kept.v, whole.v[:25])
    return kept


def test_blow_up_keeps_the_rows_before_it():
    """A blow-up at T = 2.5 s of a 4 s run leaves the rows before T, equal to those
    of a run stopped before T, and they are the scene's own physics."""
    scene, state0 = pj.scenes.spring(ks=100.0, stretch=0.1)
    kept = _blow_up_at(2.5, scene, state0)
    # The oscillator x(t) = 1 + 0.1 cos(10 t), RK4 at dt = 0.01: close to exact.
    x = 1.0 + 0.1 * np.cos(10.0 * np.asarray(kept.t))
    np.testing.assert_allclose(kept.q[:, 1, 0], x, atol=1e-5)


def test_blow_up_of_a_constrained_scene_keeps_the_rows_before_it(chain):
    scene, state0 = chain
    kept = _blow_up_at(2.5, scene, state0)
    # Up to the failure the rods held (RK4 at dt = 1e-2, default feedback).
    assert float(pj.violation(scene, kept)[0].max()) < 1e-4


# ---------------------------------------------------------------- streaming


def test_streamed_rollout_equals_one_run(tmp_path, chain, rollout):
    scene, state0 = chain
    status = pj.simulate_to_file(
        scene, state0, 1.0, DT, tmp_path / "r", chunk_steps=25, save_every=5
    )
    assert int(status.code) == OK and int(status.steps) == 100
    streamed = pj.load(tmp_path / "r")
    _equal(streamed, rollout)
    manifest = json.loads((tmp_path / "r" / "manifest.json").read_text())
    assert [c["rows"] for c in manifest["chunks"]] == [6, 5, 5, 5]

    # Running again finds it complete and computes nothing new.
    mtime = (tmp_path / "r" / "chunk-00000.npz").stat().st_mtime_ns
    again = pj.simulate_to_file(
        scene, state0, 1.0, DT, tmp_path / "r", chunk_steps=25, save_every=5
    )
    assert int(again.steps) == 100
    assert (tmp_path / "r" / "chunk-00000.npz").stat().st_mtime_ns == mtime


def test_resume_after_a_crash_equals_an_uninterrupted_run(tmp_path, monkeypatch, chain):
    scene, state0 = chain
    kwargs = dict(chunk_steps=25, save_every=5)
    pj.simulate_to_file(scene, state0, 1.0, DT, tmp_path / "whole", **kwargs)
    whole = pj.load(tmp_path / "whole")

    real = io._write_npz
    writes = []

    def crash_on_third_chunk(f, arrays):
        writes.append(1)
        if len(writes) == 3:
            f.write(b"half a chunk")
            raise KeyboardInterrupt  # the process dies mid-write
        real(f, arrays)

    monkeypatch.setattr(io, "_write_npz", crash_on_third_chunk)
    with pytest.raises(KeyboardInterrupt):
        pj.simulate_to_file(scene, state0, 1.0, DT, tmp_path / "cut", **kwargs)
    monkeypatch.undo()

    # Two complete chunks on disk, no half-written third one.
    partial = pj.load(tmp_path / "cut")
    assert len(partial) == 11
    _equal(partial, pj.Trajectory(whole.t[:11], whole.q[:11], whole.v[:11]))
    assert not list((tmp_path / "cut").glob("chunk-00002*"))

    status = pj.simulate_to_file(scene, state0, 1.0, DT, tmp_path / "cut", **kwargs)
    assert int(status.code) == OK and int(status.steps) == 100
    _equal(pj.load(tmp_path / "cut"), whole)

    # Another scene (or other settings) at the same path is not silently mixed in.
    heavier = pj.scenes.chain(3, mass=2.0)[0]
    with pytest.raises(ValueError, match="another rollout"):
        pj.simulate_to_file(heavier, state0, 1.0, DT, tmp_path / "cut", **kwargs)
    with pytest.raises(ValueError, match="chunk_steps"):
        pj.simulate_to_file(
            scene, state0, 1.0, DT, tmp_path / "cut", chunk_steps=20, save_every=5
        )
    # resume=False starts afresh.
    pj.simulate_to_file(
        heavier, state0, 1.0, DT, tmp_path / "cut", resume=False, **kwargs
    )
    assert float(io.read_metadata(tmp_path / "cut")["scene_leaves"][".mass"][1]) == 2


def test_streamed_blow_up_keeps_the_chunks_before_it(tmp_path):
    scene, state0 = pj.scenes.spring()
    bomb = pj.Scene(scene.mass, scene.forces + (Bomb(jnp.asarray(0.75)),))
    kwargs = dict(chunk_steps=30, save_every=5)
    with pytest.raises(pj.SimulationError, match="rows before it"):
        pj.simulate_to_file(bomb, state0, 1.0, DT, tmp_path / "b", **kwargs)
    traj = pj.load(tmp_path / "b")
    assert int(traj.status.code) == NONFINITE
    assert 0.74 <= float(traj.status.t) <= 0.75 + 1e-9
    assert float(traj.t[-1]) == pytest.approx(0.7) and bool(traj.valid.all())
    status = pj.simulate_to_file(
        bomb, state0, 1.0, DT, tmp_path / "b", throw=False, **kwargs
    )
    assert int(status.code) == NONFINITE  # a failed rollout stays failed on resume


def test_simulate_to_file_checks_its_arguments(tmp_path, chain):
    scene, state0 = chain
    with pytest.raises(ValueError, match="chunk_steps"):
        pj.simulate_to_file(
            scene, state0, 1.0, DT, tmp_path, chunk_steps=7, save_every=5
        )
    with pytest.raises(ValueError, match="chunk_steps"):
        pj.simulate_to_file(scene, state0, 1.0, DT, tmp_path, chunk_steps=0)
    with pytest.raises(TypeError, match="chunk_steps"):
        pj.simulate_to_file(scene, state0, 1.0, DT, tmp_path, chunk_steps=2.5)
    with pytest.raises(ValueError, match="dt"):
        pj.simulate_to_file(scene, state0, 1.0, -DT, tmp_path, chunk_steps=10)
    with pytest.raises(TypeError, match="t1"):
        pj.simulate_to_file(scene, state0, "1", DT, tmp_path, chunk_steps=10)
    with pytest.raises(ValueError, match="t1"):
        pj.simulate_to_file(scene, state0, 0.0, DT, tmp_path, chunk_steps=10)


# ---------------------------------------------------------------- one grid


def _simulate_equals_file(scene, state0, t1, dt, path, chunk_steps, save_every, **kw):
    """The directory written by simulate_to_file equals pj.simulate bit for bit."""
    status = pj.simulate_to_file(
        scene,
        state0,
        t1,
        dt,
        path,
        chunk_steps=chunk_steps,
        save_every=save_every,
        **kw,
    )
    one = pj.simulate(scene, state0, t1, dt, save_every=save_every, **kw)
    _equal(pj.load(path), one)
    assert int(status.steps) == int(one.status.steps)
    assert float(status.t) == float(one.status.t)
    assert float(one.t[-1]) == float(jnp.asarray(t1, one.t.dtype))
    return one


@pytest.mark.parametrize(
    "links, t1, chunk_steps, save_every", [(2, 0.646, 100, 1), (8, 2.035, 500, 5)]
)
def test_streamed_rollout_is_simulate_bit_for_bit(
    tmp_path, links, t1, chunk_steps, save_every
):
    """The issue's cases: chain(2) to t1 = 0.646 took 647 steps (the last chunk's
    step count recomputed in floats rounded up), chain(8) to 2.035 had rows at
    wrong times; every chunk now steps to its slice of simulate's one grid."""
    scene, state0 = pj.scenes.chain(links)
    one = _simulate_equals_file(
        scene, state0, t1, 1e-3, tmp_path / "r", chunk_steps, save_every
    )
    assert int(one.status.steps) == round(t1 / 1e-3)


@settings(max_examples=4, deadline=None, derandomize=True)
@given(
    steps=st.integers(3, 40),
    dt=st.sampled_from([1e-3, 7e-3, 0.01, 1 / 30]),
    save_every=st.integers(1, 3),
    chunks_of=st.integers(1, 6),
)
def test_streamed_rollout_is_simulate_for_any_whole_t1(
    steps, dt, save_every, chunks_of
):
    scene, state0 = pj.scenes.spring()
    with tempfile.TemporaryDirectory() as directory:
        _simulate_equals_file(
            scene,
            state0,
            steps * dt,
            dt,
            directory,
            save_every * chunks_of,
            save_every,
        )


def test_streamed_rollout_is_simulate_in_float32(tmp_path):
    with jax.enable_x64(False):
        scene, state0 = pj.scenes.spring()
        one = _simulate_equals_file(scene, state0, 0.061, 1e-3, tmp_path, 21, 3)
        assert one.q.dtype == jnp.float32


def test_t1_that_is_not_whole_is_refused_as_simulate_does(tmp_path, chain):
    scene, state0 = chain
    with pytest.raises(ValueError, match="t1") as simulate_error:
        pj.simulate(scene, state0, 1.0005, DT)
    with pytest.raises(ValueError, match="t1") as file_error:
        pj.simulate_to_file(scene, state0, 1.0005, DT, tmp_path, chunk_steps=10)
    assert str(file_error.value) == str(simulate_error.value)
    assert not list(tmp_path.iterdir())  # refused before anything is written


# ---------------------------------------------------------------- resume


def test_resume_compares_what_determines_the_rollout(tmp_path, chain):
    """Another ODE solver, state0 or multiplier solver is refused by name; the
    default solver passed explicitly is the default (was: Euler after RK4 and
    another state0 accepted, RK4() after the default refused)."""
    scene, state0 = chain
    path, kwargs = tmp_path / "r", dict(chunk_steps=25, save_every=5)
    pj.simulate_to_file(scene, state0, 0.5, DT, path, **kwargs)
    mtime = (path / "chunk-00000.npz").stat().st_mtime_ns
    status = pj.simulate_to_file(
        scene, state0, 0.5, DT, path, solver=pj.RK4(), **kwargs
    )
    assert int(status.steps) == 50
    assert (path / "chunk-00000.npz").stat().st_mtime_ns == mtime  # nothing rerun

    other = tmp_path / "rk4"
    pj.simulate_to_file(scene, state0, 0.5, DT, other, solver=pj.RK4(), **kwargs)
    with pytest.raises(ValueError, match="another rollout.*solver"):
        pj.simulate_to_file(
            scene, state0, 0.5, DT, other, solver=diffrax.Euler(), **kwargs
        )
    moved = pj.State(state0.q, state0.v.at[0, 0].add(1e-9))
    with pytest.raises(ValueError, match="another rollout.*state0"):
        pj.simulate_to_file(scene, moved, 0.5, DT, path, **kwargs)
    for multipliers in (pj.Dense(), pj.CG()):
        changed = eqx.tree_at(lambda s: s.multipliers, scene, multipliers)
        with pytest.raises(ValueError, match="another rollout.*scene"):
            pj.simulate_to_file(changed, state0, 0.5, DT, path, **kwargs)
    # What does not change the rows (a progress bar) is not compared.
    pj.simulate_to_file(scene, state0, 0.5, DT, path, progress=False, **kwargs)


def test_resume_removes_what_a_killed_writer_left(tmp_path, chain):
    scene, state0 = chain
    path, kwargs = tmp_path / "r", dict(chunk_steps=25, save_every=5)
    pj.simulate_to_file(scene, state0, 0.5, DT, path, **kwargs)
    (path / ".chunk-00002.npz.0a1b2c.tmp").write_bytes(b"half a chunk")
    (path / ".manifest.json.ffee00.tmp").write_bytes(b"{")
    (path / "chunk-00002.npz").write_bytes(b"unlisted")
    (path / "notes.txt").write_text("the user's own file")
    pj.simulate_to_file(scene, state0, 0.5, DT, path, **kwargs)
    names = sorted(p.name for p in path.iterdir())
    assert names == [
        ".lock",
        "chunk-00000.npz",
        "chunk-00001.npz",
        "manifest.json",
        "notes.txt",
    ]


@pytest.mark.parametrize("umask", [0o002, 0o022, 0o077])
def test_files_take_the_umask(tmp_path, monkeypatch, rollout, umask):
    """(was: 0o600 whatever the umask, from tempfile)"""
    monkeypatch.setattr(io, "simulate", kill.standin)  # the files, not the physics
    scene, state0 = kill.problem()
    old = os.umask(umask)
    try:
        pj.save(tmp_path / "run.npz", rollout)
        pj.simulate_to_file(scene, state0, 0.05, DT, tmp_path / "r", chunk_steps=2)
    finally:
        os.umask(old)
    for file in (
        tmp_path / "run.npz",
        tmp_path / "r" / "manifest.json",
        tmp_path / "r" / "chunk-00001.npz",
    ):
        assert stat.S_IMODE(file.stat().st_mode) == 0o666 & ~umask, file


def test_the_rollout_id_counts_functions_and_solver_settings_by_value():
    """Scenes that differ only in a Potential's function, and ODE solvers that differ
    only in a setting, are other rollouts; equal ones built twice are the same."""
    state0 = pj.State(jnp.zeros((2, 2)))

    def settings(U, solver=None):
        scene = pj.Scene(jnp.ones(2), (pj.Potential(U),))
        return io._settings(scene, state0, 0.0, 1.0, 0.1, 10, 5, 1, {"solver": solver})

    square = settings(lambda q, m: jnp.sum(q**2))
    assert square == settings(lambda q, m: jnp.sum(q**2))
    assert square["scene"] != settings(lambda q, m: jnp.sum(q**3))["scene"]
    assert square == settings(lambda q, m: jnp.sum(q**2), pj.RK4())
    loose = settings(lambda q, m: jnp.sum(q**2), diffrax.Kvaerno5())
    tight = diffrax.Kvaerno5(root_finder=diffrax.VeryChord(rtol=1e-9, atol=1e-9))
    assert loose["solver"] != settings(lambda q, m: jnp.sum(q**2), tight)["solver"]


def _equal_multipliers(a: pj.Trajectory, b: pj.Trajectory):
    assert a.multipliers is not None and b.multipliers is not None
    assert len(a.multipliers) == len(b.multipliers)
    for x, y in zip(a.multipliers, b.multipliers, strict=True):
        assert x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_saved_multipliers_survive_a_file(tmp_path, chain):
    """Rod tensions recorded with save_multipliers=True are stored and read back,
    in one file and in a streamed rollout (equal to simulate bit for bit)."""
    scene, state0 = chain
    kw = dict(save_every=5, save_multipliers=True)
    traj = pj.simulate(scene, state0, 0.5, DT, **kw)
    assert traj.multipliers is not None
    pj.save(tmp_path / "m.npz", traj, scene)
    back = pj.load(tmp_path / "m.npz")
    _equal(back, traj)
    _equal_multipliers(back, traj)
    pj.simulate_to_file(scene, state0, 0.5, DT, tmp_path / "run", chunk_steps=20, **kw)
    _equal(pj.load(tmp_path / "run"), traj)
    _equal_multipliers(pj.load(tmp_path / "run"), traj)
    # A file without multipliers reads back without them.
    pj.save(tmp_path / "plain.npz", pj.simulate(scene, state0, 0.1, DT))
    assert pj.load(tmp_path / "plain.npz").multipliers is None


def test_multipliers_of_the_wrong_length_are_refused(tmp_path, chain):
    scene, state0 = chain
    traj = pj.simulate(scene, state0, 0.1, DT, save_multipliers=True)
    short = eqx.tree_at(
        lambda tr: tr.multipliers, traj, tuple(x[:-1] for x in traj.multipliers)
    )
    with pytest.raises(ValueError, match="multipliers"):
        pj.save(tmp_path / "x.npz", short)
    # A file whose metadata declares multipliers of another length than t.
    pj.save(tmp_path / "m.npz", traj)
    with np.load(tmp_path / "m.npz") as z:
        arrays = dict(z)
    meta = json.loads(arrays["meta"].tobytes())
    meta["multipliers"][0][0] += 1
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(pj.FileError, match="multipliers"):
        pj.load(tmp_path / "bad.npz")
