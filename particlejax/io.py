"""Trajectory files: atomic `.npz` files that load without ever unpickling, and
rollouts streamed to disk chunk by chunk, resumable from the last complete chunk.

Trajectory file (format "particlejax.trajectory", version 1): a NumPy `.npz` (a zip
of `.npy` arrays, uncompressed), holding only numeric arrays:

    meta           uint8, UTF-8 JSON: {"format", "version", "particlejax",
                   "shapes": {"t": [T], "q": [T, n, d], "v": [T, n, d]}, "dtype",
                   "status": {"code", "reason", "t", "steps"} or null,
                   "scene": null or {"blocks", "structure", "leaves": [{"key",
                   "path", "shape", "dtype"}]}}
    t              times, shape (T,)
    q, v           positions and velocities, shape (T, n, d)
    status.code    int, shape () (absent when the trajectory has no status)
    status.t       float, shape ()
    status.steps   int, shape ()
    scene.000 ...  the scene's numeric leaves, in `jax.tree_util` order; "path" in
                   the metadata names each (".forces[2].ks"), "blocks" lists the
                   block types and "structure" is the pytree's structure as text.
                   Functions (`Potential.U`, `OnSurface.phi`) are not stored.

`load` reads with `np.load(allow_pickle=False)`, so a file from someone else can
hold no code that runs: an object array is refused with a ValueError.

Every file is written to a temporary file in the destination's directory, flushed
to disk and moved over the destination with `os.replace`, so a crash mid-write
leaves the previous file (or none), never half of one.

Streamed rollout (format "particlejax.rollout", version 1): a directory with

    manifest.json        what was run (t0, t1, dt, chunk_steps, save_every, n, d,
                         dtype), the complete chunks in order, and the status
    chunk-00000.npz ...  one trajectory file per complete chunk; chunk 0 holds the
                         initial row and the scene, later chunks start one saved
                         row after the previous chunk's last

Each chunk file is written atomically before the manifest that lists it, so the
manifest only ever names complete chunks; a chunk file it does not name (a crash
between the two writes) is ignored and rewritten on resume.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .forces import Force
from .integrate import SimulationError, simulate
from .scene import Scene
from .state import OK, REASONS, State, Status, Trajectory

FORMAT = "particlejax.trajectory"
ROLLOUT_FORMAT = "particlejax.rollout"
VERSION = 1
MANIFEST = "manifest.json"

PathLike = str | os.PathLike


# ---------------------------------------------------------------- atomic writes


def _atomic_write(path: Path, write: Callable[[Any], None]) -> None:
    """Write a file through `write(fileobj)` into a temporary file beside `path`,
    then move it over `path`: readers see the old file or the new, never a part."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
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
    return meta, arrays


def _write_npz(f, arrays: dict[str, np.ndarray]) -> None:
    np.savez(f, **arrays)


def save(path: PathLike, trajectory: Trajectory, scene: Scene | None = None) -> None:
    """Write `trajectory` (and the numeric leaves of `scene`) to the `.npz` file
    `path`, atomically: the file is complete or it is the previous one.

    trajectory: one rollout, t (T,), q and v (T, n, d), with or without a status.
    scene: optional; its array leaves and a description of its structure are kept
    (functions such as `Potential.U` are not). The format is the module docstring's.
    The name is used as given (no ".npz" is appended).
    """
    meta, arrays = _trajectory_arrays(trajectory)
    meta = {"format": FORMAT, "version": VERSION, "particlejax": _version(), **meta}
    meta["scene"] = None
    if scene is not None:
        meta["scene"], scene_arrays = _scene_arrays(scene)
        arrays.update(scene_arrays)
    arrays = {"meta": _json_bytes(meta), **arrays}
    _atomic_write(Path(path), lambda f: _write_npz(f, arrays))


# ---------------------------------------------------------------- decoding


def _read_npz(path: Path) -> tuple[dict, dict[str, np.ndarray]]:
    """Metadata and arrays of a trajectory file, never unpickling anything."""
    try:
        with open(path, "rb") as f:
            magic = f.read(4)
    except OSError as e:
        raise ValueError(f"{path}: cannot read it ({e})") from e
    if magic != b"PK\x03\x04":
        # np.load would take anything else for a .npy or a pickle.
        raise ValueError(f"{path}: not a readable particlejax trajectory file")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {}
            for key in z.files:
                try:
                    arrays[key] = z[key]
                except ValueError as e:  # an object array needs pickle: refused
                    raise ValueError(
                        f"{path}: entry {key!r} is not a plain numeric array "
                        "(object arrays would need unpickling, which particlejax "
                        "never does)"
                    ) from e
    except (OSError, EOFError) as e:
        raise ValueError(f"{path}: not a readable particlejax trajectory file") from e
    if "meta" not in arrays or arrays["meta"].dtype != np.uint8:
        raise ValueError(f"{path}: no particlejax metadata (entry 'meta')")
    try:
        meta = json.loads(arrays.pop("meta").tobytes().decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: the metadata is not valid JSON") from e
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise ValueError(f"{path}: not a {FORMAT} file")
    if meta.get("version") != VERSION:
        raise ValueError(
            f"{path}: format version {meta.get('version')!r}; this particlejax "
            f"reads version {VERSION}"
        )
    for key, a in arrays.items():
        if a.dtype.kind not in "biuf":
            raise ValueError(f"{path}: entry {key!r} has non-numeric dtype {a.dtype}")
    for key in ("t", "q", "v"):
        if key not in arrays:
            raise ValueError(f"{path}: entry {key!r} is missing")
        if list(arrays[key].shape) != meta["shapes"][key]:
            raise ValueError(
                f"{path}: entry {key!r} has shape {arrays[key].shape}, the metadata "
                f"says {meta['shapes'][key]}"
            )
    return meta, arrays


def _status(arrays) -> Status | None:
    if "status.code" not in arrays:
        return None
    return Status(
        code=jnp.asarray(arrays["status.code"]),
        t=jnp.asarray(arrays["status.t"]),
        steps=jnp.asarray(arrays["status.steps"]),
    )


def load(path: PathLike) -> Trajectory:
    """Read a trajectory file written by `save`, or a directory written by
    `simulate_to_file` (its complete chunks joined into one trajectory).

    Returns a `pj.Trajectory`: t (T,), q and v (T, n, d), and the status if one was
    saved. Raises ValueError for anything that is not such a file, including files
    whose arrays would need unpickling.
    """
    path = Path(path)
    if path.is_dir():
        return _load_rollout(path)
    _, arrays = _read_npz(path)
    return Trajectory(
        jnp.asarray(arrays["t"]),
        jnp.asarray(arrays["q"]),
        jnp.asarray(arrays["v"]),
        status=_status(arrays),
    )


def read_metadata(path: PathLike) -> dict:
    """The metadata of a trajectory file (a directory: its manifest), with the
    scene's stored leaves added under "scene_leaves" as {path: np.ndarray}."""
    path = Path(path)
    if path.is_dir():
        manifest = _read_manifest(path)
        if manifest is None:
            raise ValueError(f"{path}: no {MANIFEST}: not a streamed rollout")
        if manifest["chunks"]:
            first = read_metadata(path / manifest["chunks"][0]["file"])
            manifest["scene"] = first["scene"]
            manifest["scene_leaves"] = first["scene_leaves"]
        return manifest
    meta, arrays = _read_npz(path)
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


# ---------------------------------------------------------------- streaming


class _Shifted(Force):
    """A force seen at time t + offset. Every chunk integrates from local time 0,
    so its times (which `simulate` holds static) are the same for every chunk and
    the chunks share one compiled program; the offset is a leaf and only tells a
    time-dependent force the true time."""

    inner: Force
    offset: jax.Array

    def force(self, t, q, v, mass):
        return self.inner.force(t + self.offset, q, v, mass)

    def potential(self, q, mass):
        return self.inner.potential(q, mass)

    def check(self, n, d=None):
        self.inner.check(n, d)


def _shifted(scene: Scene, offset: float) -> Scene:
    offset = jnp.asarray(offset, dtype=jnp.result_type(float))
    forces = tuple(_Shifted(f, offset) for f in scene.forces)
    return eqx.tree_at(lambda s: s.forces, scene, forces)


def _chunk_name(k: int) -> str:
    return f"chunk-{k:05d}.npz"


def _read_manifest(directory: Path) -> dict | None:
    file = directory / MANIFEST
    if not file.exists():
        return None
    try:
        manifest = json.loads(file.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{file}: not valid JSON") from e
    if not isinstance(manifest, dict) or manifest.get("format") != ROLLOUT_FORMAT:
        raise ValueError(f"{file}: not a {ROLLOUT_FORMAT} manifest")
    if manifest.get("version") != VERSION:
        raise ValueError(
            f"{file}: format version {manifest.get('version')!r}; this particlejax "
            f"reads version {VERSION}"
        )
    return manifest


def _load_rollout(directory: Path) -> Trajectory:
    manifest = _read_manifest(directory)
    if manifest is None:
        raise ValueError(f"{directory}: no {MANIFEST}: not a streamed rollout")
    parts = [load(directory / c["file"]) for c in manifest["chunks"]]
    n, d = manifest["n"], manifest["d"]
    dtype = jnp.dtype(manifest["dtype"])
    if parts:
        t = jnp.concatenate([p.t for p in parts])
        q = jnp.concatenate([p.q for p in parts])
        v = jnp.concatenate([p.v for p in parts])
    else:
        t, q = jnp.zeros((0,), dtype), jnp.zeros((0, n, d), dtype)
        v = jnp.zeros((0, n, d), dtype)
    return Trajectory(t, q, v, status=_status_of(manifest["status"]))


def _status_of(s: dict | None) -> Status | None:
    if s is None:
        return None
    return Status(
        code=jnp.asarray(s["code"]),
        t=jnp.asarray(s["t"], dtype=jnp.result_type(float)),
        steps=jnp.asarray(s["steps"]),
    )


def _settings(scene, state0, t0, t1, dt, chunk_steps, save_every, simulate_kwargs):
    q = np.asarray(state0.q)
    return {
        "format": ROLLOUT_FORMAT,
        "version": VERSION,
        "particlejax": _version(),
        "t0": t0,
        "t1": t1,
        "dt": dt,
        "chunk_steps": chunk_steps,
        "save_every": save_every,
        "n": int(q.shape[0]),
        "d": int(q.shape[1]),
        "dtype": str(q.dtype),
        "options": sorted(simulate_kwargs),
    }


def _same_scene(directory: Path, scene: Scene) -> bool:
    meta = read_metadata(directory)
    if "scene_leaves" not in meta:
        return True  # no chunk written yet: nothing to compare
    stored = meta["scene_leaves"]
    desc, arrays = _scene_arrays(scene)
    now = {leaf["path"]: arrays[leaf["key"]] for leaf in desc["leaves"]}
    return stored.keys() == now.keys() and all(
        stored[k].shape == now[k].shape and np.array_equal(stored[k], now[k])
        for k in now
    )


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

    Each chunk is one `pj.simulate` call of `chunk_steps` steps of `dt` (all chunks
    but a shorter last one share one compiled program), written atomically as a
    chunk file, then recorded in the manifest; memory holds one chunk at a time.
    With resume=True a directory that holds part of the same rollout (same scene
    leaves, t0, t1, dt, chunk_steps, save_every) is continued from its last complete
    chunk, and the rows come out identical to an uninterrupted run; resume=False
    starts afresh. `pj.load(path)` reads the rollout back as one trajectory.

    chunk_steps: steps per chunk, a multiple of save_every.
    throw: as in `pj.simulate`: raise `SimulationError` on a blow-up, after the
    rows computed before it are on disk (with throw=False the returned status
    tells). Later chunk starts are not re-checked against the constraint manifold
    (drift there is the rollout's own, not a bad input).
    simulate_kwargs: passed on to each `pj.simulate` call (solver, ...).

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
    directory = Path(path)
    directory.mkdir(parents=True, exist_ok=True)
    settings = _settings(
        scene, state0, t0, t1, dt, int(chunk_steps), int(save_every), simulate_kwargs
    )

    # As `simulate` counts steps, so the rows match one uninterrupted run.
    total = math.ceil((t1 - t0) / np.nextafter(dt, np.inf))
    manifest = _read_manifest(directory) if resume else None
    if manifest is not None:
        differs = [
            k for k in settings if k != "particlejax" and manifest[k] != settings[k]
        ]
        if differs or not _same_scene(directory, scene):
            raise ValueError(
                f"path: {directory} holds another rollout (differs in "
                f"{', '.join(differs) or 'the scene'}); pass resume=False to "
                "overwrite it or choose another path"
            )
    if manifest is None:
        manifest = {**settings, "chunks": [], "status": None}
        for stale in directory.glob("chunk-*.npz"):
            stale.unlink()
        _write_json(directory / MANIFEST, manifest)

    chunks = manifest["chunks"]
    done = chunks[-1]["end_step"] if chunks else 0
    status = manifest["status"]
    if chunks:
        state = load(directory / chunks[-1]["file"]).state(-1)
    else:
        state = state0
    while (status is None or status["code"] == OK) and done < total:
        k = len(chunks)
        steps = min(chunk_steps, total - done)
        offset = t0 + done * dt
        # A short last chunk ends at t1 itself, as one uninterrupted run does; a
        # full one keeps the chunks' span (one ulp from t1 at most), so it reuses
        # their compiled program.
        span = steps * dt if steps == chunk_steps else (t1 - t0) - done * dt
        kwargs = dict(simulate_kwargs)
        if k > 0:
            kwargs["manifold_tol"] = math.inf
        part = simulate(
            _shifted(scene, offset),
            state,
            span,
            dt,
            save_every=save_every,
            throw=False,
            **kwargs,
        )
        part = part.completed()
        code = int(part.status.code)
        rows = part if k == 0 else _drop_first(part)
        rows = Trajectory(rows.t + offset, rows.q, rows.v)
        status = {
            "code": code,
            "reason": REASONS.get(code, "unknown"),
            "t": offset + float(part.status.t),
            "steps": done + int(part.status.steps),
        }
        file = _chunk_name(k)
        save(directory / file, rows, scene if k == 0 else None)
        done += steps
        chunks.append({"file": file, "rows": len(rows), "end_step": done})
        manifest["status"] = status
        _write_json(directory / MANIFEST, manifest)
        if code == OK:
            state = part.state(-1)
    final = _status_of(status)
    if throw and status["code"] != OK:
        raise SimulationError(
            f"particlejax.simulate_to_file: {status['reason']} at t = "
            f"{status['t']:.6g} (step {status['steps']}); the rows before it are in "
            f"{directory} (pj.load). Try a smaller dt than {dt:g} or an implicit "
            "solver such as diffrax.Kvaerno5()"
        )
    return final


def _drop_first(traj: Trajectory) -> Trajectory:
    # A chunk's first row is the previous chunk's last.
    return Trajectory(traj.t[1:], traj.q[1:], traj.v[1:], status=traj.status)


__all__ = ["load", "load_scene", "read_metadata", "save", "simulate_to_file"]
