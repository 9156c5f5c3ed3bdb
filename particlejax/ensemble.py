"""Batches of rollouts: `jax.vmap` over initial states (and optionally over one
scene parameter), sharded over every visible device with `jax.sharding`.

The same code runs on one CPU, on several CPU devices
(XLA_FLAGS=--xla_force_host_platform_device_count=N) or on several GPUs; across
processes and hosts, every process calls `pj.distributed.initialize()` first and
then the same `ensemble`: `jax.devices()` spans them all and the result is a
global array that `pj.distributed.gather` fetches whole.
"""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from .distributed import gather
from .integrate import SimulationError, simulate
from .scene import Scene
from .state import OK, REASONS, State, Trajectory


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
