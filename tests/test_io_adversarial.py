"""Adversarial files: a few dozen damaged, forged and hostile trajectory files and
rollout directories. Each must be refused with `pj.FileError` naming the file,
quickly and without inflating or allocating what the file only claims; one that
loads must be bit for bit the original (a flip in a byte nothing reads).
"""

from __future__ import annotations

import io as bytesio
import json
import os
import random
import shutil
import signal
import sys
import time
import tracemalloc
import warnings
import zipfile
from pathlib import Path

import _io_kill as kill
import diffrax
import numpy as np
import pytest

import particlejax as pj
from particlejax import io
from particlejax.integrate import time_grid

BOMB = 64 << 20  # bytes an entry inflates to: far more than the reader may use
PEAK = 8 << 20  # what a refusal may allocate, at most


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    """A trajectory file with scene and status, a 4-chunk rollout directory, and a
    rollout of another start state with the same shapes; the rows come from the
    NumPy stand-in for pj.simulate of tests/_io_kill.py (no compilation)."""
    root = tmp_path_factory.mktemp("good")
    scene, state0 = kill.problem()
    kwargs = dict(chunk_steps=5, save_every=1)
    with pytest.MonkeyPatch.context() as m:
        m.setattr(io, "simulate", kill.standin)
        pj.simulate_to_file(scene, state0, 0.02, 1e-3, root / "run", **kwargs)
        other = pj.State(state0.q, -state0.v)
        pj.simulate_to_file(scene, other, 0.02, 1e-3, root / "other", **kwargs)
    grid = time_grid(0.0, 0.02, 1e-3)
    traj = kill.standin(
        scene,
        state0,
        0.02,
        1e-3,
        t0=0.0,
        stepsize_controller=diffrax.StepTo(grid),
        save_every=1,
        throw=False,
    )
    pj.save(root / "file.npz", traj, scene)
    return root


def _npy(a: np.ndarray) -> bytes:
    f = bytesio.BytesIO()
    np.lib.format.write_array(f, a, allow_pickle=True)
    return f.getvalue()


def _entries(path: Path) -> tuple[dict, dict[str, bytes]]:
    """The metadata and raw entries of a good file, to forge from."""
    with zipfile.ZipFile(path) as z:
        raw = {name[:-4]: z.read(name) for name in z.namelist()}
    meta = json.loads(np.load(bytesio.BytesIO(raw["meta"])).tobytes())
    return meta, raw


def _forge(path: Path, meta: dict | None, raw: dict, *, deflate=()) -> None:
    """Write a zip of `raw` entries ("name" -> bytes or array), `meta` first."""
    items = (
        {}
        if meta is None
        else {"meta": np.frombuffer(json.dumps(meta).encode(), np.uint8)}
    )
    items.update(raw)
    with zipfile.ZipFile(path, "w") as z:
        for name, value in items.items():
            data = value if isinstance(value, bytes) else _npy(np.asarray(value))
            how = zipfile.ZIP_DEFLATED if name in deflate else zipfile.ZIP_STORED
            z.writestr(name if "." in name[-4:] else f"{name}.npy", data, how)


def _bomb_entry(path: Path, name: str, head: bytes = b"") -> None:
    """Add `name`: `head` then BOMB zero bytes, deflated (a few dozen kB)."""
    with zipfile.ZipFile(path, "a", zipfile.ZIP_DEFLATED) as z:
        with z.open(name, "w", force_zip64=True) as f:
            f.write(head)
            zeros = bytes(1 << 20)
            for _ in range(BOMB >> 20):
                f.write(zeros)


def _header(shape, dtype=np.float64) -> bytes:
    f = bytesio.BytesIO()
    np.lib.format.write_array_header_1_0(
        f,
        {
            "descr": np.lib.format.dtype_to_descr(np.dtype(dtype)),
            "fortran_order": False,
            "shape": shape,
        },
    )
    return f.getvalue()


# ---------------------------------------------------------------- the cases


def _file_cases(good: Path):
    """(name, build(tmp) -> path to load) for single files."""
    src = good / "file.npz"
    data = src.read_bytes()
    meta, raw = _entries(src)
    T, n, d = meta["shapes"]["q"]
    rng = random.Random(0)
    cases = []

    def raw_bytes(content):
        def build(tmp):
            (tmp / "x.npz").write_bytes(content)
            return tmp / "x.npz"

        return build

    def forged(change_meta=None, change_raw=None, **kw):
        def build(tmp):
            m, r = json.loads(json.dumps(meta)), dict(raw)
            if change_meta:
                change_meta(m)
            if change_raw:
                change_raw(r)
            _forge(tmp / "x.npz", m, r, **kw)
            return tmp / "x.npz"

        return build

    for cut in sorted(rng.sample(range(1, len(data)), 8)):
        cases.append((f"truncated at {cut}", raw_bytes(data[:cut])))
    for pos in sorted(rng.sample(range(len(data)), 16)):
        flipped = bytearray(data)
        flipped[pos] ^= 1 << rng.randrange(8)
        cases.append((f"bit flip at {pos}", raw_bytes(bytes(flipped))))
    cases += [
        ("not a zip", raw_bytes(b"just some text, not a zip")),
        ("empty", raw_bytes(b"")),
    ]

    def fifo(tmp):
        os.mkfifo(tmp / "x.npz")
        return tmp / "x.npz"

    def device(tmp):
        os.symlink("/dev/zero", tmp / "x.npz")
        return tmp / "x.npz"

    def extra_bomb(tmp):
        shutil.copy(src, tmp / "x.npz")
        _bomb_entry(tmp / "x.npz", "bomb.bin")
        return tmp / "x.npz"

    def q_bomb(tmp):
        r = dict(raw)
        del r["q"]
        _forge(tmp / "x.npz", meta, r)
        _bomb_entry(tmp / "x.npz", "q.npy", _header((T, n, d)))
        return tmp / "x.npz"

    def meta_bomb(tmp):
        r = {k: v for k, v in raw.items() if k != "meta"}
        _forge(tmp / "x.npz", None, r)
        _bomb_entry(tmp / "x.npz", "meta.npy", _header((BOMB,), np.uint8))
        return tmp / "x.npz"

    def huge(m):
        m["shapes"] = {"t": [10**12], "q": [10**12, n, d], "v": [10**12, n, d]}

    def huge_raw(r):
        for key, shape in (
            ("t", (10**12,)),
            ("q", (10**12, n, d)),
            ("v", (10**12, n, d)),
        ):
            r[key] = _header(shape) + bytes(64)

    q = np.load(bytesio.BytesIO(raw["q"]))
    t = np.load(bytesio.BytesIO(raw["t"]))

    def set_raw(**arrays):
        return lambda r: r.update({k: _npy(v) for k, v in arrays.items()})

    def set_meta(**fields):
        return lambda m: m.update(fields)

    def duplicated(tmp):
        shutil.copy(src, tmp / "x.npz")
        with zipfile.ZipFile(tmp / "x.npz", "a") as z, warnings.catch_warnings():
            warnings.simplefilter("ignore")  # zipfile warns of the duplicate
            z.writestr("t.npy", raw["t"])
        return tmp / "x.npz"

    evil = np.empty(T, dtype=object)

    if hasattr(os, "mkfifo"):
        cases.append(("a FIFO", fifo))
    if os.path.exists("/dev/zero"):
        cases.append(("a link to /dev/zero", device))
    cases += [
        ("a deflated 64 MiB extra entry", extra_bomb),
        ("q deflated to 64 MiB behind a good header", q_bomb),
        ("metadata deflated to 64 MiB", meta_bomb),
        ("headers declaring 1e12 rows", forged(huge, huge_raw)),
        (
            "q and v of different shapes",
            forged(
                lambda m: m["shapes"].update(v=[T, n + 1, d]),
                set_raw(v=np.zeros((T, n + 1, d))),
            ),
        ),
        (
            "q of another shape than the metadata's",
            forged(None, set_raw(q=np.zeros((T, n + 1, d)))),
        ),
        ("q bool", forged(None, set_raw(q=q > 0))),
        ("q int", forged(None, set_raw(q=q.astype(np.int64)))),
        (
            "q float16",
            forged(set_meta(dtype="float16"), set_raw(q=q.astype(np.float16))),
        ),
        ("q float32, v float64", forged(None, set_raw(q=q.astype(np.float32)))),
        ("q complex", forged(None, set_raw(q=q.astype(np.complex128)))),
        ("q an object array", forged(None, set_raw(q=evil))),
        ("decreasing t", forged(None, set_raw(t=t[::-1].copy()))),
        ("NaN in t", forged(None, set_raw(t=np.where(np.arange(T) == 3, np.nan, t)))),
        (
            "status code 7",
            forged(
                lambda m: m["status"].update(code=7),
                set_raw(**{"status.code": np.asarray(7)}),
            ),
        ),
        (
            "status code array 9, metadata 0",
            forged(None, set_raw(**{"status.code": np.asarray(9)})),
        ),
        (
            "negative n",
            forged(lambda m: m["shapes"].update(q=[T, -2, d], v=[T, -2, d])),
        ),
        (
            "shapes as strings",
            forged(lambda m: m.update(shapes={"t": "T", "q": "Tnd", "v": 1})),
        ),
        ("no shapes", forged(lambda m: m.pop("shapes"))),
        ("version 99", forged(set_meta(version=99))),
        (
            "scene leaf of another dtype",
            forged(lambda m: m["scene"]["leaves"][0].update(dtype="int8")),
        ),
        (
            "scene leaf key outside the scene",
            forged(lambda m: m["scene"]["leaves"][0].update(key="../../q")),
        ),
        ("an entry missing", forged(None, lambda r: r.pop("v"))),
        ("an entry duplicated", duplicated),
    ]

    def meta_text(text: bytes):
        def build(tmp):
            r = {k: v for k, v in raw.items() if k != "meta"}
            r["meta"] = np.frombuffer(text, np.uint8)
            _forge(tmp / "x.npz", None, r)
            return tmp / "x.npz"

        return build

    cases += [
        ("metadata not JSON", meta_text(b"{not json")),
        ("metadata nested 100,000 deep", meta_text(b"[" * 100_000 + b"]" * 100_000)),
        ("metadata a JSON list", meta_text(b"[1, 2, 3]")),
        ("metadata not UTF-8", meta_text(b"\xff\xfe\x00")),
        (
            "metadata int32",
            forged(
                None,
                lambda r: r.update(
                    meta=_npy(
                        np.frombuffer(json.dumps(meta).encode(), np.uint8).astype(
                            np.int32
                        )
                    )
                ),
            ),
        ),
    ]
    return cases


def _dir_cases(good: Path):
    """(name, build(tmp) -> directory to load) for rollout directories."""
    manifest = json.loads((good / "run" / io.MANIFEST).read_text())
    cases = []

    def edited(change):
        def build(tmp):
            shutil.copytree(good / "run", tmp / "run")
            m = json.loads(json.dumps(manifest))
            change(m, tmp)
            (tmp / "run" / io.MANIFEST).write_text(json.dumps(m))
            return tmp / "run"

        return build

    def files(change):
        def build(tmp):
            shutil.copytree(good / "run", tmp / "run")
            change(tmp / "run", tmp)
            return tmp / "run"

        return build

    def outside(m, tmp):
        shutil.copy(good / "run" / "chunk-00001.npz", tmp / "outside.npz")
        m["chunks"][1]["file"] = "../outside.npz"

    def absolute(m, tmp):
        shutil.copy(good / "run" / "chunk-00001.npz", tmp / "outside.npz")
        m["chunks"][1]["file"] = str(tmp / "outside.npz")

    def chunks(order):
        return lambda m, tmp: m.update(chunks=[manifest["chunks"][k] for k in order])

    def fifo(name):
        def change(run, tmp):
            os.unlink(run / name)
            os.mkfifo(run / name)

        return change

    def link_chunk(run, tmp):
        shutil.copy(run / "chunk-00002.npz", tmp / "elsewhere.npz")
        os.unlink(run / "chunk-00002.npz")
        os.symlink(tmp / "elsewhere.npz", run / "chunk-00002.npz")

    def text(content: bytes):
        return lambda run, tmp: (run / io.MANIFEST).write_bytes(content)

    cases += [
        ("a chunk at ../outside.npz", edited(outside)),
        ("a chunk at an absolute path", edited(absolute)),
        ("a chunk listed twice", edited(chunks([0, 1, 1, 3]))),
        ("chunks reordered", edited(chunks([0, 2, 1, 3]))),
        ("a chunk left out", edited(chunks([0, 1, 3]))),
        (
            "a chunk file deleted",
            files(lambda run, tmp: os.unlink(run / "chunk-00002.npz")),
        ),
        (
            "a chunk of another rollout",
            files(
                lambda run, tmp: shutil.copy(
                    good / "other" / "chunk-00002.npz", run / "chunk-00002.npz"
                )
            ),
        ),
        (
            "chunk 1 in place of chunk 2",
            files(
                lambda run, tmp: shutil.copy(
                    run / "chunk-00001.npz", run / "chunk-00002.npz"
                )
            ),
        ),
        ("a chunk linked from elsewhere", files(link_chunk)),
        ("rows miscounted", edited(lambda m, tmp: m["chunks"][1].update(rows=4))),
        ("status code 42", edited(lambda m, tmp: m["status"].update(code=42))),
        ("negative n", edited(lambda m, tmp: m.update(n=-2))),
        ("version 1", edited(lambda m, tmp: m.update(version=1))),
        ("steps changed", edited(lambda m, tmp: m.update(steps=40))),
        ("rollout id changed", edited(lambda m, tmp: m.update(rollout="0" * 64))),
        ("manifest not JSON", files(text(b"{not json"))),
        ("manifest truncated", files(text(json.dumps(manifest).encode()[:100]))),
        ("manifest nested 100,000 deep", files(text(b"[" * 100_000 + b"]" * 100_000))),
    ]
    if hasattr(os, "mkfifo"):
        cases += [
            ("manifest a FIFO", files(fifo(io.MANIFEST))),
            ("a chunk a FIFO", files(fifo("chunk-00001.npz"))),
        ]
    return cases


class _Blocked(Exception):
    pass


def _load_guarded(path: Path):
    """pj.load(path) under a 10 s alarm (a blocking read is a failure), with the
    peak memory Python saw while it ran."""

    def alarm(signum, frame):
        raise _Blocked(f"pj.load({path}) blocked")

    old = signal.signal(signal.SIGALRM, alarm)
    signal.alarm(10)
    tracemalloc.start()
    try:
        return pj.load(path), tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def _same(a: pj.Trajectory, b: pj.Trajectory) -> bool:
    return all(
        np.asarray(getattr(a, k)).dtype == np.asarray(getattr(b, k)).dtype
        and np.array_equal(np.asarray(getattr(a, k)), np.asarray(getattr(b, k)))
        for k in ("t", "q", "v")
    )


@pytest.mark.skipif(sys.platform == "win32", reason="FIFOs, SIGALRM")
def test_adversarial_files_are_refused(tmp_path, good):
    originals = {"file": pj.load(good / "file.npz"), "dir": pj.load(good / "run")}
    figures = dict(tried=0, refused=0, accepted=0)
    for kind, cases in (("file", _file_cases(good)), ("dir", _dir_cases(good))):
        for k, (name, build) in enumerate(cases):
            work = tmp_path / f"{kind}-{k:02d}"
            work.mkdir()
            target = build(work)
            figures["tried"] += 1
            start = time.perf_counter()
            try:
                loaded, peak = _load_guarded(target)
            except pj.FileError as e:
                figures["refused"] += 1
                assert str(target) in str(e) or str(target.parent) in str(e), (name, e)
                assert time.perf_counter() - start < 5, name
            else:
                figures["accepted"] += 1
                # Only a flip nothing reads may load, and then it loads the original.
                assert name.startswith("bit flip") and _same(loaded, originals[kind]), (
                    name
                )
                assert peak < PEAK + 4 * BOMB, name
            # A hostile file is refused without inflating what it claims to hold.
    print("adversarial files:", figures)
    assert figures["tried"] >= 60 and figures["refused"] >= figures["tried"] - 16


def test_refusals_allocate_nothing_the_file_only_claims(tmp_path, good):
    """The three bombs and the 1e12-row headers: refused within PEAK bytes (was:
    a 1 GiB deflated entry inflated whole, 1.3 GB peak; a 7.28 TiB MemoryError)."""
    chosen = ("deflated", "1e12")
    for k, (name, build) in enumerate(_file_cases(good)):
        if not any(word in name for word in chosen):
            continue
        work = tmp_path / f"{k:02d}"
        work.mkdir()
        target = build(work)
        tracemalloc.start()
        try:
            with pytest.raises(pj.FileError):
                pj.load(target)
            peak = tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
        assert peak < PEAK, (name, peak)
