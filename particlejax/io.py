"""Trajectory files: atomic `.npz` files that load without ever unpickling, and
rollouts streamed to disk chunk by chunk, resumable from the last complete chunk.

Trajectory file (format "particlejax.trajectory", version 1): a NumPy `.npz` (a zip
of `.npy` arrays, uncompressed), holding only numeric arrays:

    meta           uint8, UTF-8 JSON: {"format", "version", "particlejax",
                   "shapes": {"t": [T], "q": [T, n, d], "v": [T, n, d]}, "dtype",
                   "status": {"code", "reason", "t", "steps"} or null,
                   "scene": null or {"blocks", "structure", "leaves": [{"key",
                   "path", "shape", "dtype"}]}}; a chunk of a streamed rollout
                   adds "rollout" (its manifest's id), "chunk" (its index) and
                   "steps" ([first, last] step of the global time grid)
    t              times, shape (T,), float32 or float64
    q, v           positions and velocities, shape (T, n, d), the dtype of t
    status.code    int, shape () (absent when the trajectory has no status)
    status.t       float, shape ()
    status.steps   int, shape ()
    scene.000 ...  the scene's numeric leaves, in `jax.tree_util` order; "path" in
                   the metadata names each (".forces[2].ks"), "blocks" lists the
                   block types and "structure" is the pytree's structure as text.
                   Functions (`Potential.U`, `OnSurface.phi`) are not stored.

`load` trusts nothing it reads. It opens regular files only (a FIFO or a device is
refused without blocking), reads only the entries the metadata declares (an extra
or missing entry is refused), parses every `.npy` header itself and checks its
dtype and shape against the metadata, and the entry's declared size against that
shape, before reading a byte of data; so a file cannot make it unpickle, inflate a
hidden entry or allocate what the file does not hold. Every defect raises
`FileError` (a ValueError) naming the file and what is wrong.

Every file is written to a temporary file in the destination's directory (created
with the user's umask), flushed to disk and moved over the destination with
`os.replace`, so a crash mid-write leaves the previous file (or none), never half
of one.

Streamed rollout (format "particlejax.rollout", version 2): a directory with

    manifest.json        what was run (t0, t1, dt, steps, chunk_steps, save_every,
                         n, d, dtype, digests of the scene, state0, ODE solver and
                         simulate options, and "rollout", the digest of it all),
                         the complete chunks in order, and the status
    chunk-00000.npz ...  one trajectory file per complete chunk; chunk k runs steps
                         k * chunk_steps to (k + 1) * chunk_steps of the global
                         time grid; chunk 0 holds the initial row and the scene,
                         later chunks start one saved row after the previous
                         chunk's last
    .lock                held (an OS file lock, released when its process ends,
                         however it ends) by the one process writing the directory

Each chunk file is written atomically before the manifest that lists it, so the
manifest only ever names complete chunks; a chunk file it does not name (a crash
between the two writes) and temporary files of a killed writer are removed on
resume.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import os
import re
import secrets
import stat
import struct
import zipfile
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .integrate import RK4, SimulationError, simulate, time_grid
from .scene import Scene
from .state import OK, REASONS, State, Status, Trajectory

FORMAT = "particlejax.trajectory"
ROLLOUT_FORMAT = "particlejax.rollout"
VERSION = 1
ROLLOUT_VERSION = 2
MANIFEST = "manifest.json"
LOCK = ".lock"

# The largest metadata (JSON) a file may hold: a scene of 100,000 leaves fits.
MAX_META_BYTES = 1 << 24

PathLike = str | os.PathLike


class FileError(ValueError):
    """A file or directory that is not a well-formed particlejax trajectory or
    rollout (or a rollout directory another process is writing). The message names
    the file and what is wrong with it."""


# ---------------------------------------------------------------- atomic writes


def _atomic_write(path: Path, write: Callable[[Any], None]) -> None:
    """Write a file through `write(fileobj)` into a temporary file beside `path`,
    then move it over `path`: readers see the old file or the new, never a part.

    The temporary file is created with mode 0o666 less the umask (as `open` would
    create `path`), not tempfile's 0o600."""
    path = Path(path)
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0)
    while True:
        tmp = path.parent / f".{path.name}.{secrets.token_hex(6)}.tmp"
        try:
            fd = os.open(tmp, flags, 0o666)
            break
        except FileExistsError:
            continue
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        # The destination was never touched; only the temporary file goes.
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    _fsync_dir(path.parent)


def _fsync_dir(directory: Path) -> None:
    # Makes the rename itself durable; not every platform can open a directory.
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _write_json(path: Path, obj) -> None:
    text = json.dumps(obj, indent=1, allow_nan=True).encode()
    _atomic_write(path, lambda f: f.write(text))


# ---------------------------------------------------------------- encoding


def _json_bytes(obj) -> np.ndarray:
    return np.frombuffer(json.dumps(obj, allow_nan=True).encode(), dtype=np.uint8)


def _version() -> str:
    from . import __version__

    return __version__


def _scene_arrays(scene: Scene) -> tuple[dict, dict[str, np.ndarray]]:
    """The scene's description and its numeric leaves, keyed scene.000, ..."""
    if not isinstance(scene, Scene):
        raise TypeError(f"scene: expected a pj.Scene or None, got {type(scene)!r}")
    flat, treedef = jax.tree_util.tree_flatten_with_path(scene)
    arrays, leaves = {}, []
    for path, leaf in flat:
        if not eqx.is_array(leaf):
            continue  # a function or a Python setting: described, not stored
        key = f"scene.{len(arrays):03d}"
        a = np.asarray(leaf)
        arrays[key] = a
        leaves.append(
            {
                "key": key,
                "path": jax.tree_util.keystr(path),
                "shape": list(a.shape),
                "dtype": str(a.dtype),
            }
        )
    blocks = {
        "forces": [type(f).__name__ for f in scene.forces],
        "constraints": [type(c).__name__ for c in scene.constraints],
        "feedback": type(scene.feedback).__name__,
        "solver": type(scene.multipliers).__name__,
    }
    return {"blocks": blocks, "structure": str(treedef), "leaves": leaves}, arrays


def _trajectory_arrays(trajectory: Trajectory) -> tuple[dict, dict[str, np.ndarray]]:
    if not isinstance(trajectory, Trajectory):
        raise TypeError(
            f"trajectory: expected a pj.Trajectory, got {type(trajectory).__name__}"
        )
    t, q, v = (np.asarray(x) for x in (trajectory.t, trajectory.q, trajectory.v))
    if t.ndim != 1 or q.ndim != 3 or q.shape != v.shape or q.shape[0] != t.shape[0]:
        raise ValueError(
            "trajectory: expected t (T,), q and v (T, n, d) of one rollout, got "
            f"t {t.shape}, q {q.shape}, v {v.shape} (save a batch one by one)"
        )
    arrays = {"t": t, "q": q, "v": v}
    status = None
    s = trajectory.status
    if s is not None:
        code, st, steps = (np.asarray(x) for x in (s.code, s.t, s.steps))
        arrays.update({"status.code": code, "status.t": st, "status.steps": steps})
        status = {
            "code": int(code),
            "reason": REASONS.get(int(code), "unknown"),
            "t": float(st),
            "steps": int(steps),
        }
    meta = {
        "shapes": {k: list(arrays[k].shape) for k in ("t", "q", "v")},
        "dtype": str(q.dtype),
        "status": status,
    }
    if trajectory.multipliers is not None:
        lams = [np.asarray(lam) for lam in trajectory.multipliers]
        for k, lam in enumerate(lams):
            if lam.ndim < 1 or lam.shape[0] != t.shape[0]:
                raise ValueError(
                    f"trajectory: multipliers[{k}] of shape {lam.shape} has no row "
                    f"per saved time (t {t.shape})"
                )
            arrays[f"multipliers.{k}"] = lam
        meta["multipliers"] = [list(lam.shape) for lam in lams]
    return meta, arrays


def _write_npz(f, arrays: dict[str, np.ndarray]) -> None:
    np.savez(f, **arrays)


def _save(path: Path, trajectory: Trajectory, scene: Scene | None, **extra) -> None:
    meta, arrays = _trajectory_arrays(trajectory)
    meta = {"format": FORMAT, "version": VERSION, "particlejax": _version(), **meta}
    meta["scene"] = None
    if scene is not None:
        meta["scene"], scene_arrays = _scene_arrays(scene)
        arrays.update(scene_arrays)
    meta.update(extra)
    arrays = {"meta": _json_bytes(meta), **arrays}
    _atomic_write(Path(path), lambda f: _write_npz(f, arrays))


def save(path: PathLike, trajectory: Trajectory, scene: Scene | None = None) -> None:
    """Write `trajectory` (and the numeric leaves of `scene`) to the `.npz` file
    `path`, atomically: the file is complete or it is the previous one.

    trajectory: one rollout, t (T,), q and v (T, n, d), with or without a status.
    scene: optional; its array leaves and a description of its structure are kept
    (functions such as `Potential.U` are not). The format is the module docstring's.
    The name is used as given (no ".npz" is appended).
    """
    _save(Path(path), trajectory, scene)


# ---------------------------------------------------------------- reading


def _open_regular(path: Path, *, follow: bool = True):
    """`path` opened for reading if it is a regular file; a FIFO, device or
    directory is refused without blocking (O_NONBLOCK), and with follow=False so
    is a symbolic link."""
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_BINARY", 0)
    if not follow:
        flags |= getattr(os, "O_NOFOLLOW", 0)
    try:
        fd = os.open(path, flags)
    except OSError as e:
        raise FileError(f"{path}: cannot open it ({e.strerror or e})") from e
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise FileError(f"{path}: not a regular file (a FIFO, device or directory)")
    return os.fdopen(fd, "rb")


def _read_json(path: Path, *, follow: bool = True):
    with _open_regular(path, follow=follow) as f:
        text = f.read(MAX_META_BYTES + 1)
    if len(text) > MAX_META_BYTES:
        raise FileError(f"{path}: larger than {MAX_META_BYTES} bytes: not a manifest")
    return _parse_json(path, text)


def _parse_json(path, text: bytes):
    try:
        return json.loads(text.decode())
    except (ValueError, RecursionError) as e:  # JSON and UTF-8 errors are both
        raise FileError(f"{path}: the metadata is not valid JSON ({e})") from None


def _expect(path, ok: bool, what: str) -> None:
    if not ok:
        raise FileError(f"{path}: {what}")


def _is_int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _is_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _is_shape(x, ndim: int | None = None) -> bool:
    return (
        isinstance(x, list)
        and (ndim is None or len(x) == ndim)
        and all(_is_int(k) and k >= 0 for k in x)
    )


def _check_status_meta(path, s) -> None:
    _expect(path, s is None or isinstance(s, dict), "status: not an object")
    if s is None:
        return
    _expect(
        path,
        _is_int(s.get("code")) and s["code"] in REASONS,
        f"status code {s.get('code')!r} is not one of {sorted(REASONS)}",
    )
    _expect(path, _is_number(s.get("t")), f"status t {s.get('t')!r} is not a number")
    _expect(
        path,
        _is_int(s.get("steps")) and s["steps"] >= 0,
        f"status steps {s.get('steps')!r} is not an int >= 0",
    )


_FLOATS = ("float32", "float64")
_SCENE_KEY = re.compile(r"scene\.\d{3,}")
MAX_BLOCKS = 10_000  # constraint blocks whose multipliers a file may hold


def _entries(path, meta) -> dict[str, tuple[tuple, str]]:
    """Check a trajectory file's metadata; return the entries it declares, each
    as (shape, dtype kinds allowed)."""
    _expect(path, isinstance(meta, dict), "the metadata is not a JSON object")
    _expect(path, meta.get("format") == FORMAT, f"not a {FORMAT} file")
    _expect(
        path,
        meta.get("version") == VERSION,
        f"format version {meta.get('version')!r}; this particlejax reads version "
        f"{VERSION}",
    )
    shapes = meta.get("shapes")
    _expect(path, isinstance(shapes, dict), "the metadata has no shapes")
    t, q, v = shapes.get("t"), shapes.get("q"), shapes.get("v")
    _expect(
        path,
        _is_shape(t, 1) and _is_shape(q, 3) and q == v and q[0] == t[0],
        f"shapes must be t (T,), q and v (T, n, d) alike, got t {t}, q {q}, v {v}",
    )
    _expect(path, q[1] >= 1, f"no particles: q {q}")
    _expect(path, q[2] in (2, 3), f"the dimension d must be 2 or 3, got q {q}")
    _expect(
        path,
        meta.get("dtype") in _FLOATS,
        f"dtype {meta.get('dtype')!r} is not one of {', '.join(_FLOATS)}",
    )
    entries = {"t": (tuple(t), "f"), "q": (tuple(q), "f"), "v": (tuple(v), "f")}
    _check_status_meta(path, meta.get("status"))
    lams = meta.get("multipliers")
    _expect(
        path,
        lams is None
        or (
            isinstance(lams, list)
            and len(lams) <= MAX_BLOCKS
            and all(_is_shape(x) and len(x) >= 1 and x[0] == t[0] for x in lams)
        ),
        f"multipliers: expected a list of shapes (T, ...) with T = {t[0]}, got "
        f"{lams!r:.200}",
    )
    for k, shape in enumerate(lams or []):
        entries[f"multipliers.{k}"] = (tuple(shape), "f")
    if meta.get("status") is not None:
        entries.update(
            {
                "status.code": ((), "iu"),
                "status.t": ((), "f"),
                "status.steps": ((), "iu"),
            }
        )
    scene = meta.get("scene")
    _expect(path, scene is None or isinstance(scene, dict), "scene: not an object")
    if scene is not None:
        leaves = scene.get("leaves")
        _expect(path, isinstance(leaves, list), "scene: no list of leaves")
        for leaf in leaves:
            ok = (
                isinstance(leaf, dict)
                and isinstance(leaf.get("key"), str)
                and _SCENE_KEY.fullmatch(leaf["key"])
                and leaf["key"] not in entries
                and isinstance(leaf.get("path"), str)
                and _is_shape(leaf.get("shape"))
            )
            _expect(path, bool(ok), f"scene: malformed leaf description {leaf!r:.200}")
            entries[leaf["key"]] = (tuple(leaf["shape"]), "biuf")
    return entries


def _read_header(path, key, f):
    """(shape, fortran_order, dtype) of a `.npy` stream, parsed without pickle."""
    major, minor = np.lib.format.read_magic(f)
    if (major, minor) == (1, 0):
        return np.lib.format.read_array_header_1_0(f)
    if (major, minor) == (2, 0):
        return np.lib.format.read_array_header_2_0(f)
    raise FileError(f"{path}: entry {key!r}: .npy format version {major}.{minor}")


def _read_entry(path, z: zipfile.ZipFile, info, key, shape, kinds) -> np.ndarray:
    """One `.npy` entry, its header checked against `shape` and `kinds` and its
    declared size against the header before any data is read or inflated."""
    _expect(
        path,
        info.compress_type in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED)
        and not info.flag_bits & 0x1,
        f"entry {key!r} is encrypted or compressed in an unsupported way",
    )
    with z.open(info) as f:
        header_shape, fortran, dtype = _read_header(path, key, f)
        if dtype.hasobject or dtype.fields is not None or dtype.subdtype is not None:
            raise FileError(
                f"{path}: entry {key!r} is not a plain numeric array (object arrays "
                "would need unpickling, which particlejax never does)"
            )
        _expect(
            path,
            dtype.kind in kinds,
            f"entry {key!r} has dtype {dtype}, expected a kind in {kinds!r}",
        )
        if key in ("t", "q", "v"):
            _expect(
                path,
                dtype.name in _FLOATS,
                f"entry {key!r} has dtype {dtype}, expected float32 or float64",
            )
        _expect(
            path,
            header_shape == shape,
            f"entry {key!r} has shape {header_shape}, the metadata says {shape}",
        )
        nbytes = math.prod(shape) * dtype.itemsize
        _expect(
            path,
            info.file_size == f.tell() + nbytes,
            f"entry {key!r} declares {info.file_size} bytes; its header (shape "
            f"{shape}, {dtype}) needs {f.tell() + nbytes}",
        )
        data = f.read(nbytes)
        _expect(path, len(data) == nbytes and f.read(1) == b"", f"{key!r} truncated")
    a = np.frombuffer(data, dtype=dtype).reshape(shape, order="F" if fortran else "C")
    return a.astype(dtype.newbyteorder("="), copy=False)


def _read_zip(path: Path, f) -> tuple[dict, dict[str, np.ndarray]]:
    _expect(path, f.read(4) == b"PK\x03\x04", "not a readable trajectory file (.npz)")
    f.seek(0)
    with zipfile.ZipFile(f) as z:
        infos = z.infolist()
        names = [i.filename for i in infos]
        _expect(path, len(set(names)) == len(names), "duplicated entries")
        by_name = {i.filename: i for i in infos}
        info = by_name.get("meta.npy")
        _expect(path, info is not None, "no particlejax metadata (entry 'meta')")
        _expect(
            path,
            info.file_size <= MAX_META_BYTES,
            f"entry 'meta' declares {info.file_size} bytes (at most "
            f"{MAX_META_BYTES} are read)",
        )
        with z.open(info) as g:
            shape, _, dtype = _read_header(path, "meta", g)
        _expect(
            path,
            dtype == np.uint8 and len(shape) == 1,
            "no particlejax metadata (entry 'meta' is not bytes)",
        )
        raw = _read_entry(path, z, info, "meta", shape, "u")
        meta = _parse_json(path, raw.tobytes())
        entries = _entries(path, meta)
        wanted = {f"{key}.npy" for key in entries} | {"meta.npy"}
        extra, missing = set(names) - wanted, wanted - set(names)
        _expect(path, not extra, f"unexpected entries {sorted(extra)[:5]}")
        _expect(path, not missing, f"entries {sorted(missing)[:5]} are missing")
        arrays = {
            key: _read_entry(path, z, by_name[f"{key}.npy"], key, shape, kinds)
            for key, (shape, kinds) in entries.items()
        }
    return meta, arrays


def _check_arrays(path, meta, arrays) -> None:
    t, q, v = arrays["t"], arrays["q"], arrays["v"]
    _expect(
        path,
        t.dtype == q.dtype == v.dtype and q.dtype.name == meta["dtype"],
        f"dtypes t {t.dtype}, q {q.dtype}, v {v.dtype}, metadata {meta['dtype']}",
    )
    # The finite times increase strictly; after a failure the later rows are +inf.
    finite = np.isfinite(t)
    stop = int(np.argmin(finite)) if not finite.all() else t.size
    _expect(
        path,
        bool(np.all(np.diff(t[:stop]) > 0)) and bool(np.all(t[stop:] == np.inf)),
        "the times t do not increase",
    )
    for k in range(len(meta.get("multipliers") or [])):
        lam = arrays[f"multipliers.{k}"]
        _expect(
            path,
            lam.dtype == q.dtype,
            f"multipliers.{k} has dtype {lam.dtype}, q has {q.dtype}",
        )
    if "status.code" in arrays:
        code = arrays["status.code"]
        _expect(
            path,
            int(code) in REASONS and int(code) == meta["status"]["code"],
            f"status code {int(code)} is not one of {sorted(REASONS)} or differs "
            "from the metadata's",
        )
        _expect(path, int(arrays["status.steps"]) >= 0, "negative status steps")
    for leaf in (meta["scene"] or {}).get("leaves", []):
        a = arrays[leaf["key"]]
        _expect(
            path,
            str(a.dtype) == leaf.get("dtype"),
            f"scene leaf {leaf['path']} has dtype {a.dtype}, the metadata says "
            f"{leaf.get('dtype')!r}",
        )


# What a library under the reader raises on a malformed file; all become FileError.
_MALFORMED = (
    zipfile.BadZipFile,
    zipfile.LargeZipFile,
    OSError,
    EOFError,
    ValueError,
    struct.error,
    zlib.error,
    RecursionError,
    NotImplementedError,
    OverflowError,
    KeyError,
    TypeError,
)


def _read_npz(path: Path, *, follow: bool = True) -> tuple[dict, dict[str, np.ndarray]]:
    """Metadata and arrays of a trajectory file, all checked; never unpickles."""
    with _open_regular(path, follow=follow) as f:
        try:
            meta, arrays = _read_zip(path, f)
            _check_arrays(path, meta, arrays)
        except FileError:
            raise
        except _MALFORMED as e:
            raise FileError(
                f"{path}: not a readable particlejax trajectory file "
                f"({type(e).__name__}: {e})"
            ) from e
    return meta, arrays


def _status(arrays) -> Status | None:
    if "status.code" not in arrays:
        return None
    return Status(
        code=jnp.asarray(arrays["status.code"]),
        t=jnp.asarray(arrays["status.t"]),
        steps=jnp.asarray(arrays["status.steps"]),
    )


def _multipliers(arrays) -> tuple | None:
    keys = sorted(
        (k for k in arrays if k.startswith("multipliers.")),
        key=lambda k: int(k.split(".")[1]),
    )
    return tuple(jnp.asarray(arrays[k]) for k in keys) if keys else None


def _trajectory(arrays) -> Trajectory:
    t, q, v = (jnp.asarray(arrays[k]) for k in ("t", "q", "v"))
    return Trajectory(t, q, v, status=_status(arrays), multipliers=_multipliers(arrays))


def load(path: PathLike) -> Trajectory:
    """Read a trajectory file written by `save`, a directory written by
    `simulate_to_file` (its complete chunks joined into one trajectory), or one
    written by `pj.distributed.save_members` or `pj.ensemble_to_file` (its members
    stacked: a batch, every field with a leading axis b).

    Returns a `pj.Trajectory`: t (T,), q and v (T, n, d), and the status if one was
    saved. Raises `pj.FileError` (a ValueError) naming the file and the defect for
    anything that is not such a file: a foreign or truncated file, a bit flip, an
    entry the metadata does not declare or of another shape or dtype, times that do
    not increase, a status code outside `pj.state.REASONS`, a chunk that is not its
    manifest's (another rollout, out of order, missing), a path outside the
    directory, or anything but a regular file.
    """
    from .distributed import ENSEMBLE, PROGRESS, load_members  # ensembles

    path = Path(path)
    if path.is_dir() and (path / ENSEMBLE).exists():
        return load_members(path)
    if path.is_dir() and (path / PROGRESS).exists():
        progress = _read_json(path / PROGRESS)
        done = progress.get("done") if isinstance(progress, dict) else None
        members = progress.get("members") if isinstance(progress, dict) else None
        raise FileError(
            f"{path}: an incomplete ensemble: {done} of {members} members written "
            "(pj.ensemble_to_file with the same arguments resumes it)"
        )
    if path.is_dir():
        return _load_rollout(path)
    _, arrays = _read_npz(path)
    return _trajectory(arrays)


def read_metadata(path: PathLike) -> dict:
    """The metadata of a trajectory file (a directory: its manifest), with the
    scene's stored leaves added under "scene_leaves" as {path: np.ndarray}."""
    path = Path(path)
    if path.is_dir():
        manifest = _read_manifest(path)
        if manifest is None:
            raise FileError(f"{path}: no {MANIFEST}: not a streamed rollout")
        if manifest["chunks"]:
            first, _ = _read_chunk(path, manifest, 0)
            manifest["scene"] = first["scene"]
            manifest["scene_leaves"] = first["scene_leaves"]
        return manifest
    meta, arrays = _read_npz(path)
    return _with_leaves(meta, arrays)


def _with_leaves(meta, arrays) -> dict:
    leaves = (meta.get("scene") or {}).get("leaves", [])
    meta["scene_leaves"] = {leaf["path"]: arrays[leaf["key"]] for leaf in leaves}
    return meta


def load_scene(path: PathLike, like: Scene) -> Scene:
    """`like` with its numeric leaves replaced by those stored in `path`.

    like: a scene of the same structure (same blocks, same shapes), which supplies
    what a file does not hold (functions, solver settings). Raises ValueError if
    the stored leaves do not match it.
    """
    stored = read_metadata(path)["scene_leaves"]
    flat, treedef = jax.tree_util.tree_flatten_with_path(like)
    leaves = []
    for p, leaf in flat:
        if not eqx.is_array(leaf):
            leaves.append(leaf)
            continue
        key = jax.tree_util.keystr(p)
        if key not in stored or stored[key].shape != np.shape(leaf):
            raise ValueError(
                f"like: the scene in {path} has no leaf {key} of shape "
                f"{tuple(np.shape(leaf))}; pass a scene built the same way"
            )
        leaves.append(jnp.asarray(stored[key], dtype=leaf.dtype))
    return jax.tree_util.tree_unflatten(treedef, leaves)


# ---------------------------------------------------------------- rollouts


def _chunk_name(k: int) -> str:
    return f"chunk-{k:05d}.npz"


_CHUNK = re.compile(r"chunk-\d{5,}\.npz")
_TMP = re.compile(r"\.(chunk-\d{5,}\.npz|manifest\.json)\.[0-9a-f]+\.tmp")


def _chunk_span(manifest: dict, k: int) -> tuple[int, int]:
    """The steps [a, b] of the global time grid that chunk k runs."""
    a = k * manifest["chunk_steps"]
    return a, min(a + manifest["chunk_steps"], manifest["steps"])


def _chunk_rows(manifest: dict, k: int) -> int:
    """The rows chunk k holds when it completes: every save_every-th step of
    [a, b] and b itself, less the first (the previous chunk's last) after chunk 0."""
    a, b = _chunk_span(manifest, k)
    return math.ceil((b - a) / manifest["save_every"]) + (k == 0)


def _check_manifest(file: Path, m) -> None:
    _expect(file, isinstance(m, dict), "not a JSON object")
    _expect(file, m.get("format") == ROLLOUT_FORMAT, f"not a {ROLLOUT_FORMAT} manifest")
    _expect(
        file,
        m.get("version") == ROLLOUT_VERSION,
        f"format version {m.get('version')!r}; this particlejax reads version "
        f"{ROLLOUT_VERSION}",
    )
    for key in ("t0", "t1", "dt"):
        _expect(
            file,
            _is_number(m.get(key)) and math.isfinite(m[key]),
            f"{key} {m.get(key)!r} is not a finite number",
        )
    for key in ("steps", "chunk_steps", "save_every", "n", "d"):
        _expect(file, _is_int(m.get(key)) and m[key] >= 1, f"{key} {m.get(key)!r} < 1")
    _expect(file, m["d"] in (2, 3), f"d {m['d']} is not 2 or 3")
    _expect(file, m.get("dtype") in _FLOATS, f"dtype {m.get('dtype')!r}")
    _expect(file, isinstance(m.get("rollout"), str), "no rollout id")
    _expect(
        file,
        round((m["t1"] - m["t0"]) / m["dt"]) == m["steps"],
        f"steps {m['steps']} is not (t1 - t0) / dt",
    )
    _expect(
        file,
        m["rollout"] == _rollout_id({k: m.get(k) for k in _SETTINGS}),
        "the settings differ from those its rollout id was made of",
    )
    _check_status_meta(file, m.get("status"))
    chunks = m.get("chunks")
    _expect(file, isinstance(chunks, list), "no list of chunks")
    most = math.ceil(m["steps"] / m["chunk_steps"])
    _expect(file, len(chunks) <= most, f"{len(chunks)} chunks for {most} at most")
    for k, c in enumerate(chunks):
        # The name is fixed by the index: no path (absolute, "..") can come in.
        _expect(
            file,
            isinstance(c, dict) and c.get("file") == _chunk_name(k),
            f"chunk {k} must be the file {_chunk_name(k)!r}, got {c!r:.200}",
        )
        rows, end = c.get("rows"), c.get("end_step")
        _expect(
            file,
            end == _chunk_span(m, k)[1],
            f"chunk {k} ends at step {end!r}, not {_chunk_span(m, k)[1]}",
        )
        last_failed = k == len(chunks) - 1 and (m["status"] or {}).get("code") != OK
        full = _chunk_rows(m, k)
        _expect(
            file,
            _is_int(rows) and (rows == full or (last_failed and 0 <= rows < full)),
            f"chunk {k} lists {rows!r} rows, not {full}",
        )
    _expect(
        file,
        bool(chunks) == (m["status"] is not None),
        "a status without chunks, or chunks without a status",
    )
    if chunks and m["status"]["code"] == OK:  # a failed rollout stops earlier
        _expect(
            file,
            m["status"]["steps"] == chunks[-1]["end_step"],
            f"status steps {m['status']['steps']} differ from the last chunk's end",
        )


def _read_manifest(directory: Path) -> dict | None:
    file = directory / MANIFEST
    if not os.path.lexists(file):
        return None
    manifest = _read_json(file, follow=False)
    _check_manifest(file, manifest)
    return manifest


def _read_chunk(directory: Path, manifest: dict, k: int) -> tuple[dict, dict]:
    """Chunk k's metadata (with "scene_leaves") and arrays, checked against the
    manifest: its rollout id, index, steps, rows, dtype and shape."""
    file = directory / manifest["chunks"][k]["file"]
    meta, arrays = _read_npz(file, follow=False)
    a, b = _chunk_span(manifest, k)
    _expect(
        file,
        meta.get("rollout") == manifest["rollout"] and meta.get("chunk") == k,
        f"not chunk {k} of the rollout in {directory / MANIFEST} (rollout "
        f"{str(meta.get('rollout'))[:12]!r}, chunk {meta.get('chunk')!r})",
    )
    _expect(file, meta.get("steps") == [a, b], f"steps {meta.get('steps')}, not {a, b}")
    rows, (n, d) = len(arrays["t"]), arrays["q"].shape[1:]
    _expect(
        file,
        rows == manifest["chunks"][k]["rows"],
        f"{rows} rows; the manifest says {manifest['chunks'][k]['rows']}",
    )
    _expect(
        file,
        (n, d) == (manifest["n"], manifest["d"]) and meta["dtype"] == manifest["dtype"],
        f"q of shape (T, {n}, {d}) and dtype {meta['dtype']}; the manifest says "
        f"(T, {manifest['n']}, {manifest['d']}) and {manifest['dtype']}",
    )
    _expect(file, (k == 0) == (meta["scene"] is not None), "the scene is in chunk 0")
    return _with_leaves(meta, arrays), arrays


def _load_rollout(directory: Path) -> Trajectory:
    manifest = _read_manifest(directory)
    if manifest is None:
        raise FileError(f"{directory}: no {MANIFEST}: not a streamed rollout")
    dtype = np.dtype(manifest["dtype"])
    n, d = manifest["n"], manifest["d"]
    parts = [
        _read_chunk(directory, manifest, k)[1] for k in range(len(manifest["chunks"]))
    ]
    if parts:
        t, q, v = (np.concatenate([p[key] for p in parts]) for key in ("t", "q", "v"))
    else:
        t, q, v = (
            np.zeros((0,), dtype),
            np.zeros((0, n, d), dtype),
            np.zeros((0, n, d), dtype),
        )
    # Each chunk's times increase; across chunks too, from t0 (a chunk out of place
    # or the wrong chunk would show here).
    _expect(
        directory,
        t.size == 0 or (t[0] == dtype.type(manifest["t0"]) and np.all(np.diff(t) > 0)),
        "the chunks' times do not increase from t0",
    )
    lams = [_multipliers(p) for p in parts]
    _expect(
        directory,
        len({None if x is None else len(x) for x in lams}) <= 1,
        "the chunks do not all hold the same constraint multipliers",
    )
    if lams and lams[0] is not None:
        lams = tuple(jnp.concatenate(blocks) for blocks in zip(*lams, strict=True))
    else:
        lams = None
    return Trajectory(
        jnp.asarray(t),
        jnp.asarray(q),
        jnp.asarray(v),
        multipliers=lams,
        status=_status_of(manifest["status"]),
    )


def _status_of(s: dict | None) -> Status | None:
    if s is None:
        return None
    return Status(
        code=jnp.asarray(s["code"]),
        t=jnp.asarray(s["t"], dtype=jnp.result_type(float)),
        steps=jnp.asarray(s["steps"]),
    )


# ---------------------------------------------------------------- what a rollout is

# Memory addresses in reprs ("<function f at 0x7f...>") differ from run to run.
_ADDRESS = re.compile(r" at 0x[0-9a-fA-F]+")


def _update(h, x, depth: int = 0) -> None:
    """Feed `x` to the hash `h` by value: a module's (or dataclass's) type and
    every field, static ones included; containers item by item; an array's dtype,
    shape and bytes; a function's module, name and code, and what it closes over
    (code that calls another function counts that function by name)."""
    put = lambda text: h.update(f"|{text}|".encode())
    if depth > 64:
        put("...")
    elif dataclasses.is_dataclass(x) and not isinstance(x, type):
        put(f"{type(x).__module__}.{type(x).__qualname__}")
        for field in dataclasses.fields(x):
            put(field.name)
            _update(h, getattr(x, field.name, None), depth + 1)
    elif isinstance(x, (list, tuple)):
        put(f"{type(x).__name__} {len(x)}")
        for item in x:
            _update(h, item, depth + 1)
    elif isinstance(x, dict):
        put(f"dict {len(x)}")
        for key in sorted(x, key=repr):
            put(repr(key))
            _update(h, x[key], depth + 1)
    elif eqx.is_array(x) or isinstance(x, (np.ndarray, np.generic)):
        a = np.asarray(x)
        put(f"{a.dtype}{a.shape}")
        h.update(np.ascontiguousarray(a).tobytes())
    elif isinstance(x, (str, bytes, int, float, complex, type(None), type)):
        put(repr(x))
    elif isinstance(x, functools.partial):
        put("partial")
        _update(h, (x.func, x.args, x.keywords), depth + 1)
    elif callable(x):
        put(f"{getattr(x, '__module__', '')}.{getattr(x, '__qualname__', '')}")
        code = getattr(x, "__code__", None)
        if code is not None:
            h.update(code.co_code)
            put(_ADDRESS.sub("", repr(code.co_consts)))
            cells = [c.cell_contents for c in x.__closure__ or () if _full(c)]
            _update(h, (cells, x.__defaults__, x.__kwdefaults__), depth + 1)
        _update(h, getattr(x, "__self__", None), depth + 1)  # a bound method's
    else:
        put(f"{type(x).__qualname__} {_ADDRESS.sub('', repr(x))}")


def _full(cell) -> bool:
    try:
        return cell.cell_contents is not cell  # read it: an empty cell raises
    except ValueError:
        return False


def _digest(x) -> str:
    h = hashlib.sha256()
    _update(h, x)
    return h.hexdigest()


# simulate's options that do not change the rows: not part of what a rollout is.
_NOT_ROLLOUT = ("progress", "adjoint", "manifold_tol")


def _settings(scene, state0, t0, t1, dt, steps, chunk_steps, save_every, kwargs):
    """Everything that determines the rows of a streamed rollout, by value; the
    digest of it all is the rollout's id, which every chunk file carries."""
    kwargs = dict(kwargs)
    solver = kwargs.pop("solver", None)
    solver = RK4() if solver is None else solver  # as simulate's default
    options = {k: v for k, v in kwargs.items() if k not in _NOT_ROLLOUT}
    q = np.asarray(state0.q)
    settings = {
        "format": ROLLOUT_FORMAT,
        "version": ROLLOUT_VERSION,
        "t0": t0,
        "t1": t1,
        "dt": dt,
        "steps": steps,
        "chunk_steps": chunk_steps,
        "save_every": save_every,
        "n": int(q.shape[0]),
        "d": int(q.shape[1]),
        "dtype": str(q.dtype),
        "scene": _digest(scene),
        "state0": _digest((state0.q, state0.v)),
        "solver": _digest(solver),
        "options": _digest(dict(sorted(options.items()))),
    }
    settings["rollout"] = _rollout_id(settings)
    return settings


_SETTINGS = (
    "format", "version", "t0", "t1", "dt", "steps", "chunk_steps", "save_every",
    "n", "d", "dtype", "scene", "state0", "solver", "options",
)  # fmt: skip


def _rollout_id(settings: dict) -> str:
    """The digest of a rollout's settings (all but "rollout" itself)."""
    text = json.dumps({k: settings[k] for k in _SETTINGS}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


# ---------------------------------------------------------------- one writer


class _Lock:
    """An exclusive OS lock on `directory/.lock`, held while one process writes
    the directory. The OS drops it when its process ends, however it ends (a
    SIGKILL included), so it is never left stale; the file keeps the pid of the
    last holder for the message a second writer gets."""

    def __init__(self, directory: Path):
        self.file = directory / LOCK
        self.fd = None

    def __enter__(self):
        fd = os.open(self.file, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            _try_lock(fd)
        except OSError:
            try:
                holder = os.pread(fd, 64, 0).decode(errors="replace").strip()
            finally:
                os.close(fd)
            raise FileError(
                f"{self.file.parent}: another process (pid {holder or '?'}) is "
                "writing this rollout; wait for it to finish, or choose another path"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self.fd = fd
        return self

    def __exit__(self, *exc):
        os.close(self.fd)  # closing the descriptor releases the lock


def _try_lock(fd: int) -> None:
    """Lock `fd` exclusively without waiting; OSError if another holds it."""
    try:
        import fcntl
    except ImportError:  # Windows
        import msvcrt

        msvcrt.locking(fd, msvcrt.LK_NBLCK, 1)
    else:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)


def _clean(directory: Path, keep: int) -> None:
    """Remove what a killed writer left: temporary files, and chunk files beyond
    the `keep` the manifest lists. Only called while holding the lock."""
    for entry in os.scandir(directory):
        name = entry.name
        stale = _TMP.fullmatch(name) or (
            _CHUNK.fullmatch(name) and int(name[6:-4]) >= keep
        )
        if stale:
            os.unlink(entry.path)


# ---------------------------------------------------------------- streaming


def simulate_to_file(
    scene: Scene,
    state0: State,
    t1: float,
    dt: float,
    path: PathLike,
    *,
    chunk_steps: int,
    resume: bool = True,
    t0: float = 0.0,
    save_every: int = 1,
    throw: bool = True,
    **simulate_kwargs,
) -> Status:
    """`pj.simulate` streamed to the directory `path`, `chunk_steps` steps at a time.

    The rollout's times are those of `pj.simulate` with the same t0, t1, dt (one
    global grid, `particlejax.integrate.time_grid`; t1 - t0 must be a whole number
    of steps of dt, as there). Each chunk is one `pj.simulate` call taking fixed
    steps to its slice of that grid (`diffrax.StepTo`; all full chunks share one
    compiled program), written atomically as a chunk file, then recorded in the
    manifest; memory holds one chunk at a time. `pj.load(path)` equals
    `pj.simulate(scene, state0, t1, dt, t0=t0, save_every=save_every, ...)` bit for
    bit.

    resume=True continues a directory holding part of the same rollout from its last
    complete chunk. The same rollout means the same t0, t1, dt, chunk_steps,
    save_every, scene (every leaf and setting, the multiplier solver included),
    state0, ODE solver (omitted and `pj.RK4()` are the same) and simulate options;
    anything else is refused with a ValueError naming what differs. resume=False
    starts afresh. One process writes a directory at a time: a second is refused
    with `pj.FileError` (the lock dies with its process, so a killed writer never
    blocks a resume).

    chunk_steps: steps per chunk, a multiple of save_every.
    throw: as in `pj.simulate`: raise `SimulationError` on a blow-up, after the
    rows computed before it are on disk (with throw=False the returned status
    tells). Later chunk starts are not re-checked against the constraint manifold
    (drift there is the rollout's own, not a bad input).
    simulate_kwargs: passed on to each `pj.simulate` call (solver, ...); not
    stepsize_controller or max_steps (the chunks fix both).

    Returns the rollout's `pj.Status`: code, the time reached and the total steps.
    """
    if not isinstance(scene, Scene):
        raise TypeError(f"scene: expected a pj.Scene, got {type(scene).__name__}")
    scene.check_state(state0)
    for name in ("t0", "t1", "dt"):
        value = locals()[name]
        if isinstance(value, jax.core.Tracer) or not isinstance(
            value, (int, float, np.integer, np.floating)
        ):
            raise TypeError(f"{name}: expected a number, got {value!r}")
    t0, t1, dt = float(t0), float(t1), float(dt)
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt: must be a finite number > 0, got {dt!r}")
    if not (math.isfinite(t0) and math.isfinite(t1) and t1 > t0):
        raise ValueError(f"t1: must be finite and > t0 = {t0}, got {t1!r}")
    for name, value in (("chunk_steps", chunk_steps), ("save_every", save_every)):
        if not isinstance(value, (int, np.integer)) or isinstance(value, bool):
            raise TypeError(f"{name}: expected an int, got {value!r}")
        if value < 1:
            raise ValueError(f"{name}: must be >= 1, got {value!r}")
    if chunk_steps % save_every:
        raise ValueError(
            f"chunk_steps: must be a multiple of save_every = {save_every}, got "
            f"{chunk_steps} (so every chunk starts on a saved row)"
        )
    if "max_steps" in simulate_kwargs or "stepsize_controller" in simulate_kwargs:
        raise ValueError(
            "simulate_to_file runs fixed steps of dt; max_steps and "
            "stepsize_controller are not supported"
        )
    # One global grid, as simulate's (its ValueError for a t1 that is not a whole
    # number of steps); every chunk steps to a slice of it, so the rows are those
    # of one run whatever t1 is.
    grid = time_grid(t0, t1, dt)
    total = len(grid) - 1
    settings = _settings(
        scene,
        state0,
        t0,
        t1,
        dt,
        total,
        int(chunk_steps),
        int(save_every),
        simulate_kwargs,
    )
    directory = Path(path)
    directory.mkdir(parents=True, exist_ok=True)
    with _Lock(directory):
        manifest = _start(directory, settings, resume)
        status = _run(directory, manifest, scene, state0, grid, dt, simulate_kwargs)
    final = _status_of(status)
    if throw and status["code"] != OK:
        raise SimulationError(
            f"{final.describe(dt, 'particlejax.simulate_to_file')}. The rows before "
            f"it are in {directory} (pj.load)."
        )
    return final


def _start(directory: Path, settings: dict, resume: bool) -> dict:
    """The manifest to continue: the directory's own when it holds this rollout
    (resume=True), else a fresh one; what a killed writer left is removed."""
    manifest = _read_manifest(directory) if resume else None
    if manifest is not None:
        differs = [k for k in settings if manifest.get(k) != settings[k]]
        if differs:
            raise ValueError(
                f"path: {directory} holds another rollout (differs in "
                f"{', '.join(k for k in differs if k != 'rollout')}); pass "
                "resume=False to overwrite it or choose another path"
            )
        _clean(directory, keep=len(manifest["chunks"]))
        return manifest
    _clean(directory, keep=0)
    manifest = {**settings, "particlejax": _version(), "chunks": [], "status": None}
    _write_json(directory / MANIFEST, manifest)
    return manifest


def _run(directory, manifest, scene, state0, grid, dt, simulate_kwargs) -> dict:
    """Run and write the chunks the manifest does not list yet; the final status."""
    chunks, status = manifest["chunks"], manifest["status"]
    total, save_every = manifest["steps"], manifest["save_every"]
    done = chunks[-1]["end_step"] if chunks else 0
    if chunks:
        _, arrays = _read_chunk(directory, manifest, len(chunks) - 1)
        state = State(arrays["q"][-1], arrays["v"][-1])
    else:
        state = state0
    while (status is None or status["code"] == OK) and done < total:
        k = len(chunks)
        a, b = _chunk_span(manifest, k)
        kwargs = dict(simulate_kwargs)
        if k > 0:
            kwargs["manifold_tol"] = math.inf
        controller = diffrax.StepTo(grid[a : b + 1])
        # The ends as the controller holds them (float32 without x64), as one
        # whole run holds its grid.
        ts = np.asarray(controller.ts)
        part = simulate(
            scene,
            state,
            float(ts[-1]),
            dt,
            t0=float(ts[0]),
            stepsize_controller=controller,
            save_every=save_every,
            throw=False,
            **kwargs,
        )
        code = int(part.status.code)
        # The rows go to disk as NumPy: one transfer, no small JAX ops per chunk.
        # A completed chunk is valid throughout (simulate stops at the first state
        # out of range); after a failure keep the rows before it.
        rows = part if code == OK else part.completed()
        t, q, v = (np.asarray(x) for x in (rows.t, rows.q, rows.v))
        first = 0 if k == 0 else 1  # a chunk's first row is the previous one's last
        status = {
            "code": code,
            "reason": REASONS.get(code, "unknown"),
            "t": float(part.status.t),
            "steps": a + int(part.status.steps),
        }
        file = _chunk_name(k)
        meta = {"rollout": manifest["rollout"], "chunk": k, "steps": [a, b]}
        lams = rows.multipliers
        if lams is not None:
            lams = tuple(np.asarray(lam)[first:] for lam in lams)
        rows = Trajectory(t[first:], q[first:], v[first:], multipliers=lams)
        _save(directory / file, rows, scene if k == 0 else None, **meta)
        done = b
        chunks.append({"file": file, "rows": len(rows), "end_step": b})
        manifest["status"] = status
        _write_json(directory / MANIFEST, manifest)
        state = State(q[-1], v[-1])
    return status


__all__ = [
    "FileError",
    "load",
    "load_scene",
    "read_metadata",
    "save",
    "simulate_to_file",
]
