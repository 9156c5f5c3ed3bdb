"""Ensembles across processes and hosts with `jax.distributed`, and a launcher for
local processes.

Every process runs the same script (JAX's multi-controller model): it calls
`initialize()` before any other JAX work, builds the same inputs and makes the
same `pj.ensemble` call; `jax.devices()` then lists every process's devices and
the batch is sharded over all of them. The trajectory that comes back is one
global `jax.Array` per field: each process holds only its own members
(`local_members`), and `gather` fetches the whole batch onto every process;
`save_members` has each process write its own members to files, and `pj.load`
of the directory reads the batch back.

    python -m particlejax.distributed --processes 2 --devices-per-process 2 \\
        -- python sweep.py

starts the processes on this machine, each with its own forced host (CPU)
devices, the coordinator on the loopback address, and the environment
`initialize()` reads. Under SLURM (or Open MPI, Kubernetes, Cloud TPU) no launcher
is needed: `srun python sweep.py` and `initialize()` calls
`jax.distributed.initialize()`, which reads the cluster's own environment.
"""

from __future__ import annotations

import argparse
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

# jax is imported inside the functions that use it: the launcher never loads it.

# What the launcher sets in each process's environment; JAX itself reads
# JAX_COORDINATOR_ADDRESS and JAX_COORDINATOR_BIND_ADDRESS, not the other two.
NUM_PROCESSES = "PARTICLEJAX_NUM_PROCESSES"
PROCESS_ID = "PARTICLEJAX_PROCESS_ID"
COORDINATOR = "JAX_COORDINATOR_ADDRESS"
BIND = "JAX_COORDINATOR_BIND_ADDRESS"
DEVICES_FLAG = "--xla_force_host_platform_device_count"


def initialize() -> None:
    """Join this process to the others: `jax.distributed.initialize` with what the
    launcher set (coordinator address, number of processes, this process's index),
    or, without the launcher, with no arguments, so JAX detects a SLURM, Open MPI,
    Kubernetes or Cloud TPU allocation itself. With neither (`python sweep.py`) it
    does nothing: the script runs as one process. Call it first, before any other
    JAX computation. On CPU the processes exchange data with gloo, JAX's default
    CPU collectives (`jax_cpu_collectives_implementation`), which needs no
    setting."""
    import jax

    if PROCESS_ID not in os.environ:
        try:
            jax.distributed.initialize()
        except ValueError as e:
            # JAX found no cluster and no coordinator: one process. Anything else
            # (a cluster it found but could not join) is the user's to see.
            if COORDINATOR in os.environ or "coordinator_address" not in str(e):
                raise
        return
    jax.distributed.initialize(
        coordinator_address=os.environ[COORDINATOR],
        num_processes=int(os.environ[NUM_PROCESSES]),
        process_id=int(os.environ[PROCESS_ID]),
        coordinator_bind_address=os.environ.get(BIND),
    )


def _fetch(x):
    """`x` as a NumPy array on this process. An array that spans other processes'
    devices is all-gathered: a collective, so every process must call it."""
    import jax

    if not isinstance(x, jax.Array) or x.is_fully_addressable:
        return np.asarray(x)
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.process_allgather(x, tiled=True))


def gather(tree):
    """Every array leaf of `tree` (a `pj.Trajectory` from `pj.ensemble`, say) as a
    whole NumPy array on every process, e.g. q of shape (b, T, n, d) with all b
    members. A collective when the leaves span several processes: call it in every
    process, in the same order. Leaves on this process's devices are copied as
    they are."""
    import jax

    return jax.tree_util.tree_map(_fetch, tree)


def local_members(tree) -> tuple[np.ndarray, object]:
    """The batch members this process holds, without communication: (indices,
    the tree with each leaf cut to those members as a NumPy array). `indices` are
    positions in the leading (batch) axis of the global arrays, in increasing
    order; over all processes they cover the batch (a member held by two
    processes, as after padding, is listed by both)."""
    import jax

    leaves, treedef = jax.tree_util.tree_flatten(tree)
    arrays = [x for x in leaves if isinstance(x, jax.Array) and x.ndim > 0]
    if not arrays:
        raise ValueError("tree: no batched arrays")
    b = arrays[0].shape[0]

    def rows(shard):  # the batch rows of one shard, sharded along b only
        if any(i != slice(None) for i in shard.index[1:]):
            raise ValueError("tree: a leaf is sharded along more than the batch axis")
        return np.arange(b)[shard.index[0]]

    def held(x):
        mask = np.zeros(b, bool)
        for shard in x.addressable_shards:
            mask[rows(shard)] = True
        return mask

    mask = held(arrays[0])
    indices = np.flatnonzero(mask)

    def cut(x):  # only this process's rows are allocated
        if not isinstance(x, jax.Array) or x.ndim == 0:
            return x
        if x.shape[0] != b or not np.array_equal(held(x), mask):
            raise ValueError("tree: leaves are not sharded alike over the batch axis")
        out = np.empty((len(indices), *x.shape[1:]), x.dtype)
        for shard in x.addressable_shards:
            out[np.searchsorted(indices, rows(shard))] = np.asarray(shard.data)
        return out

    return indices, jax.tree_util.tree_unflatten(treedef, [cut(x) for x in leaves])


ENSEMBLE = "ensemble.json"
ENSEMBLE_FORMAT = "particlejax.ensemble"
# pj.ensemble_to_file's record of the chunks written so far (removed when complete).
PROGRESS = "ensemble-progress.json"
PROGRESS_FORMAT = "particlejax.ensemble-progress"


def _member_name(k: int) -> str:
    return f"member-{k:06d}.npz"


def member_files(directory) -> list[str]:
    """The paths of the member files in `directory` and of their temporary files
    (a writer killed mid-file leaves one: `.member-000000.npz.<hex>.tmp`)."""
    name = re.compile(r"\.?member-\d{6,}\.npz(\.[0-9a-f]+\.tmp)?")
    return [e.path for e in os.scandir(directory) if name.fullmatch(e.name)]


def _writers(x) -> np.ndarray:
    """For each member of the batch axis of `x`, the lowest process index holding
    it (so a member held by several processes is written once)."""
    import jax

    b = x.shape[0]
    if not isinstance(x, jax.Array):
        return np.full(b, jax.process_index())
    writer = np.full(b, np.iinfo(np.int64).max)
    for device, index in x.sharding.devices_indices_map(x.shape).items():
        rows = np.arange(b)[index[0]]
        writer[rows] = np.minimum(writer[rows], device.process_index)
    return writer


def _barrier(name: str) -> None:
    import jax

    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def write_members(directory, trajectory, scene=None, offset: int = 0, count=None):
    """Write the members of `trajectory` (t (b, T), q and v (b, T, n, d)) this
    process holds, among its first `count` (default all b), member k to the file
    of member offset + k (one atomic `pj.save` each; a member held by several
    processes is written by the lowest). `scene` goes with member 0 of the
    batch. No manifest, no barrier: `save_members` and `pj.ensemble_to_file`
    build on it."""
    import jax

    from . import io

    directory = Path(directory)
    writer = _writers(trajectory.q)
    count = len(writer) if count is None else count
    indices, mine = local_members(trajectory)
    s, lams = mine.status, mine.multipliers
    for row, k in enumerate(indices):
        if k >= count or writer[k] != jax.process_index():
            continue
        status = None if s is None else type(s)(s.code[row], s.t[row], s.steps[row])
        multipliers = None if lams is None else tuple(lam[row] for lam in lams)
        one = type(mine)(
            mine.t[row], mine.q[row], mine.v[row], status, multipliers=multipliers
        )
        io.save(directory / _member_name(offset + k), one, scene if k == 0 else None)


def save_members(directory, trajectory, scene=None) -> None:
    """Write a batch of rollouts (a `pj.ensemble` result, t (b, T), q and v
    (b, T, n, d)) to `directory`, each process writing the members it holds,
    one `pj.save` file each (`member-000000.npz`, ..., atomic), so no process
    ever holds the whole batch. Call it in every process. Process 0 writes
    `ensemble.json` (format "particlejax.ensemble", version 1: {"format",
    "version", "members": b}) once every process has written its files, and
    removes an earlier one before any is written, so a directory with a manifest
    is complete. `scene` is stored with member 0. `pj.load(directory)` reads the
    batch back. Several hosts need a file system they share."""
    import jax

    from . import io

    directory = Path(directory)
    lead = jax.process_index() == 0
    if lead:
        directory.mkdir(parents=True, exist_ok=True)
        (directory / ENSEMBLE).unlink(missing_ok=True)
    _barrier("particlejax.save_members: start")
    write_members(directory, trajectory, scene)
    _barrier("particlejax.save_members: written")
    if lead:
        meta = {
            "format": ENSEMBLE_FORMAT,
            "version": 1,
            "members": int(trajectory.q.shape[0]),
        }
        io._write_json(directory / ENSEMBLE, meta)
    _barrier("particlejax.save_members: done")


def load_members(directory):
    """The batch `save_members` wrote to `directory`, read on this process: a
    `pj.Trajectory` with t (b, T), q and v (b, T, n, d) and a batched status (when
    saved). Every member file is read as `pj.load` reads one (trusting nothing);
    a missing member or members of different shapes raise `pj.FileError`."""
    import jax
    import jax.numpy as jnp

    from . import io

    directory = Path(directory)
    manifest = io._read_json(directory / ENSEMBLE)
    ok = (
        isinstance(manifest, dict)
        and manifest.get("format") == ENSEMBLE_FORMAT
        and manifest.get("version") == 1
        and io._is_int(manifest.get("members"))
        and manifest["members"] >= 0
    )
    io._expect(directory / ENSEMBLE, ok, "not a particlejax ensemble manifest")
    members = []
    for k in range(manifest["members"]):
        file = directory / _member_name(k)
        io._expect(file, file.exists(), f"member {k} is missing")
        members.append(io.load(file))
    io._expect(directory, bool(members), "an ensemble of no members")
    like = members[0]
    lams = lambda m: None if m.multipliers is None else [x.shape for x in m.multipliers]
    for k, m in enumerate(members):
        same = (m.q.shape, m.q.dtype, m.status is None, lams(m)) == (
            like.q.shape,
            like.q.dtype,
            like.status is None,
            lams(like),
        )
        io._expect(directory / _member_name(k), same, "not shaped as member 0")
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *members)


def free_port() -> int:
    """A TCP port free on the loopback address now (the system's choice)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def environment(process_id: int, processes: int, port: int, devices: int | None):
    """The environment of local process `process_id` of `processes`: the
    coordinator on 127.0.0.1:`port` (bound there only, not on every interface as
    JAX's default bind address would be) and, when `devices` is given, that many
    forced host devices on the CPU."""
    env = dict(os.environ)
    address = f"127.0.0.1:{port}"
    env.update(
        {
            COORDINATOR: address,
            BIND: address,
            NUM_PROCESSES: str(processes),
            PROCESS_ID: str(process_id),
        }
    )
    if devices is not None:
        flags = [f for f in env.get("XLA_FLAGS", "").split() if DEVICES_FLAG not in f]
        env["XLA_FLAGS"] = " ".join([*flags, f"{DEVICES_FLAG}={devices}"])
        env["JAX_PLATFORMS"] = "cpu"
    return env


def _stop(procs) -> None:
    for p in procs:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    for p in procs:
        p.wait()


def launch(command, processes, devices=None, port=None, timeout=None) -> int:
    """Run `command` (a list of arguments) as `processes` local processes, each
    with `environment(k, ...)`, and wait for them. When one fails (or `timeout`
    seconds pass) the others are killed, rather than left waiting on a collective
    for the failed one. Returns 0 when every process succeeded, else the first
    failure's exit status (124 for the timeout)."""
    if processes < 1:
        raise ValueError(f"processes: expected at least 1, got {processes}")
    if devices is not None and devices < 1:
        raise ValueError(f"devices: expected at least 1, got {devices}")
    if not command:
        raise ValueError("command: nothing to run")
    port = free_port() if port is None else port
    procs = [
        subprocess.Popen(
            command,
            env=environment(k, processes, port, devices),
            start_new_session=True,  # its own process group: killed with its children
        )
        for k in range(processes)
    ]
    deadline = None if timeout is None else time.monotonic() + timeout
    try:
        while True:
            codes = [p.poll() for p in procs]
            failed = [c for c in codes if c not in (None, 0)]
            if failed:
                return failed[0] if failed[0] > 0 else 128 - failed[0]
            if all(c == 0 for c in codes):
                return 0
            if deadline is not None and time.monotonic() > deadline:
                print(
                    f"particlejax.distributed: killed after {timeout:g} s",
                    file=sys.stderr,
                )
                return 124
            time.sleep(0.05)
    finally:
        _stop(procs)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m particlejax.distributed",
        description="Run COMMAND as several local JAX processes joined by "
        "jax.distributed (coordinator on 127.0.0.1); the script calls "
        "pj.distributed.initialize() first.",
        epilog="example: python -m particlejax.distributed --processes 2 "
        "--devices-per-process 2 -- python sweep.py",
    )
    parser.add_argument("--processes", type=int, required=True, metavar="N")
    parser.add_argument(
        "--devices-per-process",
        type=int,
        metavar="D",
        help="D forced host (CPU) devices in each process; default: each "
        "process's own devices",
    )
    parser.add_argument(
        "--port", type=int, help="coordinator port; default: a free one"
    )
    parser.add_argument("--timeout", type=float, metavar="SECONDS")
    parser.add_argument("command", nargs=argparse.REMAINDER, metavar="-- COMMAND")
    args = parser.parse_args(argv)
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    for name in ("processes", "devices_per_process"):
        value = getattr(args, name)
        if value is not None and value < 1:
            parser.error(
                f"--{name.replace('_', '-')}: expected at least 1, got {value}"
            )
    if not command:
        parser.error("no command to run (give it after --)")
    # A SIGTERM to the launcher (a scheduler's, a test's timeout) ends its
    # processes too, as `launch` kills them on the way out: each runs in a session
    # of its own, out of reach of a signal to the launcher's process group.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(128 + signal.SIGTERM))
    return launch(
        command, args.processes, args.devices_per_process, args.port, args.timeout
    )


if __name__ == "__main__":
    sys.exit(main())
