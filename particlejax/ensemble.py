"""Batches of rollouts: `jax.vmap` over initial states (and optionally over one
scene parameter), sharded over every visible device with `jax.sharding`.

The same code runs on one CPU, on several CPU devices
(XLA_FLAGS=--xla_force_host_platform_device_count=N) or on several GPUs; across
processes and hosts, every process calls `pj.distributed.initialize()` first and
then the same `ensemble`: `jax.devices()` spans them all and the result is a
global array that `pj.distributed.gather` fetches whole.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from .distributed import gather
from .integrate import SimulationError, _prepared_solver, simulate
from .scene import Scene
from .state import OK, REASONS, State, Status, Trajectory


def _batch_size(states: State, values) -> int:
    sizes = set()
    if states.q.ndim == 3:
        sizes.add(states.q.shape[0])
    if values is not None:
        sizes.update(leaf.shape[0] for leaf in jax.tree_util.tree_leaves(values))
    if not sizes:
        raise ValueError(
            "states: expected a batch, q of shape (b, n, d), or a batch of `values`"
        )
    if len(sizes) > 1:
        raise ValueError(f"states / values: batch sizes differ: {sorted(sizes)}")
    return sizes.pop()


# On a CPU a vmapped step of a small scene is a few hundred kernels, each reading
# and writing whole (b, ...) buffers: past a few dozen members those leave the
# caches and the step turns memory-bound (README, "Scale", has the
# figures). So on CPU the batch runs as lax.map over groups of `ENSEMBLE_GROUP`
# members, vmapped within a group; other back ends vmap the whole batch. None:
# always the whole batch.
ENSEMBLE_GROUP: int | None = 32


def group_size(b: int, devices: int) -> int:
    """Members vmapped together: ENSEMBLE_GROUP rounded up to a multiple of the
    number of devices (each device gets its share of every group), or the whole
    batch b off CPU, without a group size, or when the batch is no larger. A
    grouped batch is padded to a multiple of the group (and the padding dropped)."""
    if ENSEMBLE_GROUP is None or jax.default_backend() != "cpu":
        return b
    group = -(-max(ENSEMBLE_GROUP, devices) // devices) * devices
    return b if b <= group else group


@eqx.filter_jit
def _batched(scene, states, values, vary, batched_states, t1, dt, options, group):
    """The vmapped rollouts, compiled once per scene structure, batch shape, t1, dt
    and options (a closure made per call would compile on every call). The batch
    b, a multiple of `group`, is laid out as (group, b / group): axis 0, which the
    sharding splits over the devices, is vmapped, and axis 1 is a lax.map, so
    each iteration of the map steps `group` members together (group None: one
    vmap over the whole batch)."""

    def one(state, value):
        member = scene if vary is None else eqx.tree_at(vary, scene, value)
        return simulate(member, state, t1, dt, throw=False, **options)

    axes = (0 if batched_states else None, None if values is None else 0)
    if group is None:
        return jax.vmap(one, in_axes=axes)(states, values)
    b = states.q.shape[0] if batched_states else jax.tree.leaves(values)[0].shape[0]
    fold = lambda x: x.reshape((group, b // group) + x.shape[1:])
    states = jax.tree.map(fold, states) if batched_states else states
    values = None if values is None else jax.tree.map(fold, values)

    def column(states, values):  # one row of the fold, its members one by one
        body = lambda sv: one(sv[0] if batched_states else states, sv[1])
        return jax.lax.map(body, (states if batched_states else None, values))

    traj = jax.vmap(column, in_axes=axes)(states, values)
    return jax.tree.map(lambda x: x.reshape((b,) + x.shape[2:]), traj)


def ensemble(
    scene: Scene,
    states: State,
    t1: float,
    dt: float,
    *,
    vary: Callable[[Scene], object] | None = None,
    values=None,
    devices=None,
    throw: bool = True,
    **simulate_options,
) -> Trajectory:
    """Run a batch of rollouts in one compiled program.

    scene: the `pj.Scene` shared by the batch.
    states: initial states with a leading batch axis, q and v of shape (b, n, d),
    or one State of shape (n, d) shared by every member when `values` is given.
    vary, values: an optional sweep of one scene parameter: `vary` selects it (as
    for `eqx.tree_at`, e.g. `lambda s: s.forces[0].ks`) and `values` holds one
    value per member, leading axis b.
    devices: the devices to shard the batch over; default all of `jax.devices()`,
    which after `pj.distributed.initialize()` are every process's devices (then
    every process must make the same call with the same inputs). The batch is
    padded to a multiple of their number and the padding dropped.
    throw: raise `SimulationError` naming the failed members (across processes,
    every process raises the same error); with throw=False each member's `status`
    says how it ended.
    simulate_options: as for `pj.simulate` (solver, save_every, ...).

    Returns a `pj.Trajectory` whose every field has the leading batch axis b:
    t (b, T), q and v (b, T, n, d), sharded over `devices` along b. When those
    span several processes each field is a global `jax.Array` of which a process
    holds only its own members (`pj.distributed.local_members`);
    `pj.distributed.gather(traj)` gives every process the whole batch.
    """
    if not isinstance(states, State):
        raise TypeError(f"states: expected a pj.State, got {type(states).__name__}")
    if (vary is None) != (values is None):
        raise ValueError("vary and values: give both (a parameter sweep) or neither")
    b = _batch_size(states, values)
    d = states.q.shape[-1]
    scene = scene.resolved(d)  # pick Auto's solver once, on the concrete scene
    if simulate_options.get("solver") is not None:  # and the ODE solver, too
        first = jax.tree_util.tree_map(lambda x: x[0], states)
        member = first if states.q.ndim == 3 else states
        solver = _prepared_solver(simulate_options["solver"], scene, member)
        simulate_options = {**simulate_options, "solver": solver}
    batched_states = states.q.ndim == 3
    if values is not None:
        values = jax.tree_util.tree_map(jnp.asarray, values)

    devices = list(jax.devices() if devices is None else devices)
    group = group_size(b, len(devices))
    group = None if group >= b else group  # None: vmap the whole batch
    pad = -b % (len(devices) if group is None else group)

    def padded(x):
        return jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)]) if pad else x

    if batched_states:
        states = jax.tree_util.tree_map(padded, states)
    if values is not None:
        values = jax.tree_util.tree_map(padded, values)
    mesh = Mesh(np.array(devices), ("batch",))
    sharding = NamedSharding(mesh, PartitionSpec("batch"))
    put = lambda tree: jax.tree_util.tree_map(
        lambda x: jax.device_put(x, sharding), tree
    )

    traj = _batched(
        scene,
        put(states) if batched_states else states,
        None if values is None else put(values),
        vary,
        batched_states,
        t1,
        dt,
        simulate_options,
        group,
    )
    if pad:
        traj = jax.tree_util.tree_map(lambda x: x[:b], traj)
    if throw:
        # Gathered (a collective, when the batch spans processes): every process
        # sees every member's status, so all raise the same error or none does.
        status = gather(traj.status)
        codes = status.code
        failed = np.flatnonzero(codes != OK)
        if failed.size:
            k = int(failed[0])
            raise SimulationError(
                f"particlejax.ensemble: {failed.size} of {b} rollouts failed; the "
                f"first, member {k}, at t = {float(status.t[k]):.6g}: "
                f"{REASONS[int(codes[k])]}. Pass throw=False to keep every "
                "trajectory with its status."
            )
    return traj


def _broadcast(x: np.ndarray) -> np.ndarray:
    """Process 0's `x` on every process (a collective when there are several)."""
    if jax.process_count() == 1:
        return x
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.broadcast_one_to_all(x))


def ensemble_to_file(
    scene: Scene,
    states: State,
    t1: float,
    dt: float,
    path,
    *,
    chunk_members: int,
    vary: Callable[[Scene], object] | None = None,
    values=None,
    devices=None,
    resume: bool = True,
    throw: bool = True,
    **simulate_options,
) -> Status:
    """`pj.ensemble` written to the directory `path` `chunk_members` members at a
    time, so a batch larger than memory streams through: each chunk is one
    `pj.ensemble` call (sharded over `devices`; across processes after
    `pj.distributed.initialize()`, every process making the same call), each
    process writes the members of it that it holds, one atomic `pj.save` file per
    member, and memory holds one chunk's rows at a time. The last chunk is padded
    to the chunk's size (one compiled program for all chunks). `pj.load(path)`
    reads the batch back, t (b, T), q and v (b, T, n, d), member for member equal
    to `pj.ensemble` of the same call; `ensemble.json` is written last, so a
    directory with it is complete. Several hosts need a file system they share.

    states, vary, values, devices, simulate_options: as for `pj.ensemble`.
    chunk_members: members per chunk, an int >= 1.
    resume: continue a directory holding part of the same run (same scene,
    states, values, vary, t1, dt, chunk_members, solver and options) after its
    last complete chunk; a directory holding another run is refused with a
    ValueError. resume=False starts afresh (removing the member files there).
    throw: raise `SimulationError` naming the first failed member once every
    member is on disk; with throw=False the returned status tells.

    Returns the batch's `pj.Status`: code, t and steps, each of shape (b,).
    """
    from . import io
    from .distributed import (
        ENSEMBLE,
        ENSEMBLE_FORMAT,
        PROGRESS,
        PROGRESS_FORMAT,
        _barrier,
        member_files,
        write_members,
    )
    from .integrate import RK4, _number

    if not isinstance(scene, Scene):
        raise TypeError(f"scene: expected a pj.Scene, got {type(scene).__name__}")
    if not isinstance(states, State):
        raise TypeError(f"states: expected a pj.State, got {type(states).__name__}")
    if not isinstance(chunk_members, (int, np.integer)) or isinstance(
        chunk_members, bool
    ):
        raise TypeError(f"chunk_members: expected an int, got {chunk_members!r}")
    if chunk_members < 1:
        raise ValueError(f"chunk_members: must be >= 1, got {chunk_members}")
    if (vary is None) != (values is None):
        raise ValueError("vary and values: give both (a parameter sweep) or neither")
    # Before they are digested below: a bad t1 or dt gets pj.simulate's error.
    t1, dt = _number("t1", t1, positive=False), _number("dt", dt)
    b = _batch_size(states, values)
    k = min(int(chunk_members), b)
    batched_states = states.q.ndim == 3
    host = lambda tree: jax.tree_util.tree_map(np.asarray, tree)
    states = host(states)
    values = None if values is None else host(values)

    options = dict(simulate_options)
    solver = options.pop("solver", None)
    run = io._digest(
        {
            "format": PROGRESS_FORMAT,
            "scene": scene,
            "states": (states.q, states.v),
            "values": values,
            "vary": vary,
            "t1": t1,
            "dt": dt,
            "chunk_members": k,
            "solver": RK4() if solver is None else solver,
            "options": {
                key: value
                for key, value in sorted(options.items())
                if key not in io._NOT_ROLLOUT
            },
        }
    )

    directory = Path(path)
    lead = jax.process_index() == 0
    if lead:
        directory.mkdir(parents=True, exist_ok=True)
    _barrier("particlejax.ensemble_to_file: start")
    code = np.zeros(b, np.int64)
    t_end = np.zeros(b, np.float64)
    steps = np.zeros(b, np.int64)
    with io._Lock(directory) if lead else contextlib.nullcontext():
        done, other = 0, 0
        if lead:
            found = None
            for name in (ENSEMBLE, PROGRESS):
                if (directory / name).exists():
                    found = io._read_json(directory / name)
                    break
            if resume and isinstance(found, dict) and found.get("run") == run:
                done = int(found.get("done", b))
                s = found["status"]
                code[:done], t_end[:done], steps[:done] = s["code"], s["t"], s["steps"]
            elif resume and found is not None:
                other = 1
            else:
                (directory / ENSEMBLE).unlink(missing_ok=True)
                (directory / PROGRESS).unlink(missing_ok=True)
                for file in member_files(directory):
                    os.unlink(file)
        flags = _broadcast(np.array([done, other], np.int64))
        if flags[1]:
            raise ValueError(
                f"path: {directory} holds another ensemble (or one `save_members` "
                "wrote); pass resume=False to overwrite it or choose another path"
            )
        done = int(flags[0])
        if done:
            code, t_end, steps = (
                _broadcast(x).astype(x.dtype) for x in (code, t_end, steps)
            )

        def record(file, name, n, **extra):
            status = {"code": code[:n].tolist(), "t": t_end[:n].tolist()}
            status["steps"] = steps[:n].tolist()
            meta = {"format": name, "version": 1, "members": b, "run": run, **extra}
            io._write_json(directory / file, {**meta, "status": status})

        for lo in range(done, b, k):
            hi = min(b, lo + k)
            idx = np.minimum(np.arange(lo, lo + k), b - 1)  # padded: one program
            cut = lambda tree, idx=idx: jax.tree_util.tree_map(lambda x: x[idx], tree)
            traj = ensemble(
                scene,
                cut(states) if batched_states else states,
                t1,
                dt,
                vary=vary,
                values=None if values is None else cut(values),
                devices=devices,
                throw=False,
                **simulate_options,
            )
            s = gather(traj.status)
            code[lo:hi] = s.code[: hi - lo]
            t_end[lo:hi] = s.t[: hi - lo]
            steps[lo:hi] = s.steps[: hi - lo]
            write_members(directory, traj, scene, offset=lo, count=hi - lo)
            del traj
            _barrier(f"particlejax.ensemble_to_file: chunk at {lo}")
            if lead:
                record(PROGRESS, PROGRESS_FORMAT, hi, done=hi)
        if lead and not (directory / ENSEMBLE).exists():
            record(ENSEMBLE, ENSEMBLE_FORMAT, b)
            (directory / PROGRESS).unlink(missing_ok=True)
        _barrier("particlejax.ensemble_to_file: done")
    status = Status(jnp.asarray(code), jnp.asarray(t_end), jnp.asarray(steps))
    failed = np.flatnonzero(code != OK)
    if throw and failed.size:
        first = int(failed[0])
        raise SimulationError(
            f"particlejax.ensemble_to_file: {failed.size} of {b} rollouts failed; "
            f"the first, member {first}, at t = {t_end[first]:.6g}: "
            f"{REASONS[int(code[first])]}. Every member's rows are in {directory} "
            "(pj.load)."
        )
    return status
