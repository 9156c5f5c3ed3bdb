"""The fitting problem: the unknowns, the frames, and the loss as residuals.

    params(scene) -> leaves  --(log / scale)-->  u  -->  rollouts  -->  residuals r(u)

The loss is the mean squared position error over the observed entries (plus, with
multiple shooting, a continuity penalty), written as a sum of squares of one flat
residual vector, loss = sum r^2, so that the quasi-Newton methods use the loss and
Gauss-Newton methods use r and its Jacobian from the same code.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..diagnostics import project
from ..dynamics import applied_force
from ..integrate import simulate
from ..scene import Scene
from ..state import State

# ---------------------------------------------------------------------------
# The optimised variables: every selected leaf as an O(1) number.


class _Transform(eqx.Module):
    """x = exp(unit u) x0 (log-space, for positive leaves) or x = x0 + scale unit u.

    Both make u = 0 the initial guess and one unit of u a relative change of order
    one, so a single learning rate (or L-BFGS's first step) suits every leaf,
    whatever its physical units. unit (x0's shape, ones unless preconditioned)
    rescales each number by its own sensitivity, so that the loss curves about
    as much along every u (a diagonal preconditioner, see `_methods.precondition`).
    """

    x0: jax.Array
    scale: jax.Array
    log: bool = eqx.field(static=True)
    unit: jax.Array

    def __call__(self, u):
        u = self.unit * u
        if self.log:
            return self.x0 * jnp.exp(u)
        return self.x0 + self.scale * u


def _transform(x0, log: bool | None) -> _Transform:
    x0 = jnp.asarray(x0)
    if not jnp.issubdtype(x0.dtype, jnp.floating):
        raise TypeError(
            f"params: selected a leaf of dtype {x0.dtype}; only float leaves can be "
            "fitted"
        )
    positive = bool(np.all(np.asarray(x0) > 0))
    if log is None:
        log = positive
    elif log and not positive:
        raise ValueError(
            "log_space=True: every selected leaf must be > 0 to be fitted in log "
            f"space, got {np.asarray(x0)}"
        )
    peak = float(np.max(np.abs(np.asarray(x0)), initial=0.0))
    scale = jnp.full(x0.shape, peak if peak > 0 else 1.0, x0.dtype)
    return _Transform(x0, scale, log, jnp.ones_like(x0))


# ---------------------------------------------------------------------------
# Frames: where the observed rows fall on the rollout's grid of steps.


def _steps(span: float, dt: float) -> int:
    # As pj.simulate counts fixed steps.
    return math.ceil(span / np.nextafter(dt, np.inf))


def _t1_for(t0: float, k: int, dt: float) -> float:
    """An end time that pj.simulate turns into exactly k steps of dt."""
    t1 = t0 + k * dt
    while _steps(t1 - t0, dt) > k:
        t1 = float(np.nextafter(t1, -np.inf))
    while _steps(t1 - t0, dt) < k:
        t1 = float(np.nextafter(t1, np.inf))
    return t1


def _frames(t: np.ndarray, dt: float | None, substeps: int, eps: float):
    """(dt, k, every): the step, the observed frames as step numbers k (T,), and the
    stride of a rollout that saves every frame (the gcd of the gaps).

    eps: the resolution of the frame times' dtype. Float32 times are never exact
    multiples of dt, so a frame matches step k when |t - t0 - k dt| is within a few
    ulps of the latest time: 16 eps max|t| (at least 1e-6 dt, at most 0.05 dt).
    """
    if t.ndim != 1 or t.size < 2:
        raise ValueError(
            f"observed.t: needs at least 2 frames, got shape {tuple(t.shape)}"
        )
    t = t.astype(np.float64)
    if not np.all(np.isfinite(t)):
        raise ValueError("observed.t: frame times must be finite")
    gaps = np.diff(t)
    if np.any(gaps < 0):
        raise ValueError("observed.t: frame times must not decrease")
    scale = float(np.max(np.abs(t)))
    tol = lambda dt: min(0.05, max(1e-6, 16 * eps * scale / dt))
    if dt is None:
        spacing = float(np.min(gaps[gaps > 0])) if np.any(gaps > 0) else 0.0
        if spacing <= 0:
            raise ValueError("observed.t: all frames are at one time")
        dt = spacing / substeps
        # One gap carries the rounding of two times; the grid step that fits every
        # frame (least squares over the step numbers) carries it once over the span.
        k = np.rint((t - t[0]) / dt)
        if np.max(np.abs((t - t[0]) / dt - k)) <= tol(dt):
            dt = float(np.sum(k * (t - t[0])) / np.sum(k * k))
    dt = float(dt)
    k_float = (t - t[0]) / dt
    k = np.rint(k_float).astype(np.int64)
    off = float(np.max(np.abs(k_float - k)))
    if off > tol(dt):
        raise ValueError(
            f"dt: the observed frame times are not whole multiples of dt = {dt:g} "
            f"after the first frame (a frame falls {off:.3g} steps off the grid); "
            "pass a dt that divides the frame spacing"
        )
    every = int(np.gcd.reduce(np.diff(k)[np.diff(k) > 0]))
    return dt, k, every


def _velocity_estimate(q: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Velocities from positions by second-order finite differences, (T, n, d)."""
    return np.gradient(q, t, axis=0, edge_order=2)


# ---------------------------------------------------------------------------
# The loss.


def _finite_or_inf(value, *arrays):
    # A rollout that blew up (throw=False) leaves inf rows; the loss says so with
    # inf, which the fit loop, L-BFGS's line search and Levenberg-Marquardt's
    # acceptance test all treat as "worse".
    ok = jnp.all(jnp.stack([jnp.all(jnp.isfinite(a)) for a in arrays]))
    return jnp.where(ok, value, jnp.inf)


class _Leaf:
    """A stand-in for the scene's leaf number `index`, to see which ones a user's
    `params` picks."""

    def __init__(self, index: int):
        self.index = index


def _selection(scene: Scene, params: Callable[[Scene], Any]) -> tuple[int, ...]:
    """The positions, in `jax.tree.leaves(scene)`, of the leaves `params` selects
    (in the order it selects them). The problem keeps these numbers, not the
    callable: a lambda is a new object at every call, and as part of the compiled
    step's key it would recompile every fit."""
    leaves, treedef = jax.tree.flatten(scene)
    marked = jax.tree.unflatten(treedef, [_Leaf(i) for i in range(len(leaves))])
    try:
        picked = jax.tree.leaves(params(marked), is_leaf=lambda x: isinstance(x, _Leaf))
    except Exception as error:
        raise ValueError(
            "params: must select leaves of the scene by attribute access, as "
            f"eqx.tree_at takes it (e.g. lambda s: s.forces[0].ks); got {error!r}"
        ) from error
    if not all(isinstance(x, _Leaf) for x in picked):
        raise ValueError(
            "params: must return leaves of the scene it is given (e.g. "
            "lambda s: s.forces[0].ks), not values computed from them"
        )
    if not picked:
        raise ValueError("params: selected no leaves of the scene")
    return tuple(dict.fromkeys(x.index for x in picked))


def _put(scene: Scene, selection: tuple[int, ...], values) -> Scene:
    """scene with its leaves number `selection` replaced by `values`."""
    leaves, treedef = jax.tree.flatten(scene)
    for i, x in zip(selection, values, strict=True):
        leaves[i] = x
    return jax.tree.unflatten(treedef, leaves)


class _Problem(eqx.Module):
    """The loss of a fit: the scene from u, rollouts from the start states, and the
    comparison with the observed frames. Everything that is an array is a leaf
    (the guess, the scales, the scene's own arrays), so a second fit of the same
    structure reuses the compiled step; the static fields are the structure.

    u: {"params": one array per selected leaf, "state0": (q, v) offsets of the
    start state or None, "segments": (q, v) offsets of the segments' starts or
    None}, offsets in units of the motion's size (pos_scale, vel_scale).
    """

    scene0: Scene  # resolved: Auto's choice made on concrete indices
    selection: tuple[int, ...] = eqx.field(static=True)
    transforms: tuple[_Transform, ...]
    pos_scale: jax.Array
    vel_scale: jax.Array
    dt: float = eqx.field(static=True)
    every: int = eqx.field(static=True)
    rows: tuple[int, ...] = eqx.field(static=True)
    shooting: int = eqx.field(static=True)
    seg_frames: int = eqx.field(static=True)
    continuity: float = eqx.field(static=True)
    project_states: bool = eqx.field(static=True)
    sim_options: tuple = eqx.field(static=True)
    # The solver where preparing it on the concrete scene built arrays (the
    # linearly implicit step's direct-solve assembly): a leaf, so the rollouts
    # on the traced scene keep it; else None and the solver is in sim_options.
    solver: Any = None

    def scene(self, u_params) -> Scene:
        values = [tr(u) for tr, u in zip(self.transforms, u_params, strict=True)]
        return _put(self.scene0, self.selection, values)

    def free_states(self, u, data):
        """The start states before projection, q and v (b, K, n, d) each."""

        def free(s, du):
            # A free state is its initial estimate plus du in units of the motion.
            if du is None:
                return s
            return s[0] + self.pos_scale * du[0], s[1] + self.vel_scale * du[1]

        q0, v0 = free(data["state0"], u["state0"])
        if self.shooting == 1:
            return q0[:, None], v0[:, None]
        q, v = free(data["segments"], u["segments"])
        return (
            jnp.concatenate([q0[:, None], q], axis=1),
            jnp.concatenate([v0[:, None], v], axis=1),
        )

    def objective(self, u, data) -> jax.Array:
        """The loss at u, shape ()."""
        return self.loss(u["params"], *self.free_states(u, data), data)

    def rollout(self, scene: Scene, state: State, n_frames: int):
        """q and v at n_frames + 1 frames, (n_frames + 1, n, d) each."""
        t1 = _t1_for(0.0, n_frames * self.every, self.dt)
        traj = simulate(
            scene,
            state,
            t1,
            self.dt,
            save_every=self.every,
            throw=False,
            **dict(self.sim_options),
            **({} if self.solver is None else {"solver": self.solver}),
        )
        return traj.q, traj.v

    def starts(self, scene: Scene, q0, v0):
        """The start states (projected onto C = 0 if asked), (b, K, n, d) each."""
        if not (self.project_states and scene.constraints):
            return q0, v0

        def one(q, v):
            s = project(scene, State(q, v))
            return s.q, s.v

        return _map2(one, q0, v0)

    def loss(self, u_params, q0, v0, data) -> jax.Array:
        """Mean squared position error (+ continuity penalty), shape ().

        q0, v0: the start states, (b, K, n, d) each, K = self.shooting.
        """
        r = self.residuals(u_params, q0, v0, data)
        return _finite_or_inf(jnp.sum(r * r), r)

    def residuals(self, u_params, q0, v0, data) -> jax.Array:
        """The flat residual vector r, shape (R,), with sum r^2 = the loss: the
        position errors of every observed entry over sqrt(count), then (multiple
        shooting) the continuity gaps times sqrt(continuity / joins). A rollout that
        blew up leaves inf in r."""
        scene = self.scene(u_params)
        q0, v0 = self.starts(scene, q0, v0)
        L = self.rows[-1] if self.shooting == 1 else self.seg_frames
        one = lambda q, v: self.rollout(scene, State(q, v), L)
        q, v = _map2(one, q0, v0)  # (b, K, L + 1, n, d)
        if self.shooting == 1:
            sim = q[:, 0, jnp.asarray(self.rows)]
        else:
            # Segment s covers frames s L .. (s + 1) L; they sit end to end.
            sim = q.reshape(q.shape[0], -1, *q.shape[3:])
        parts = [_position_residuals(sim, data["q"], data["mask"])]
        if self.shooting > 1 and self.continuity > 0:
            tau = L * self.every * self.dt
            parts += _continuity_residuals(q, v, q0, v0, tau, self.continuity)
        return jnp.concatenate(parts)


def _position_residuals(sim, obs, mask):
    """(sim - obs) / sqrt(count) over the observed entries, 0 elsewhere, flat.

    sim, obs, mask: (b, F, n, d); count: the observed particle-frames. The
    double-where keeps the gradient free of the NaNs that mark missing
    observations; a non-finite simulated row stays non-finite (the loss turns inf).
    """
    count = jnp.maximum(jnp.sum(jnp.all(mask, axis=-1)), 1).astype(sim.dtype)
    diff = jnp.where(mask, sim - jnp.where(mask, obs, 0.0), 0.0)
    bad = ~jnp.isfinite(sim)
    diff = jnp.where(bad, jnp.inf, diff)
    return (diff / jnp.sqrt(count)).reshape(-1)


def _continuity_residuals(q, v, q0, v0, tau, weight):
    """Where segment s ends, segment s + 1 starts: the gaps in positions and in
    velocities times a segment's duration tau (so both read as lengths), times
    sqrt(weight / joins); two flat arrays.

    q, v: the segments' rollouts (b, K, L + 1, n, d); q0, v0: their starts
    (b, K, n, d)."""
    gap_q = q[:, :-1, -1] - q0[:, 1:]
    gap_v = tau * (v[:, :-1, -1] - v0[:, 1:])
    joins = gap_q.shape[0] * gap_q.shape[1] * gap_q.shape[2]
    w = jnp.sqrt(jnp.asarray(weight / joins, gap_q.dtype))
    return [(w * gap_q).reshape(-1), (w * gap_v).reshape(-1)]


def _map2(fn, q, v):
    """fn over the two leading axes (b, K) of q and v. A single rollout is called
    directly: vmap turns diffrax's loops into batched ones, which compile several
    times slower inside L-BFGS's line search."""
    if q.shape[0] * q.shape[1] == 1:
        return jax.tree.map(lambda x: x[None, None], fn(q[0, 0], v[0, 0]))
    return jax.vmap(jax.vmap(fn))(q, v)


def _time_invariant(scene: Scene, state: State) -> bool:
    """True when neither a constraint nor an applied force changes with t (the
    forces checked at one state)."""
    if any(c.depends_on_time for c in scene.constraints):
        return False
    q, v = state[0][0], state[1][0]
    f = lambda t: applied_force(scene, t, State(q, v))
    with jax.ensure_compile_time_eval():
        _, dfdt = jax.jvp(f, (jnp.zeros((), q.dtype),), (jnp.ones((), q.dtype),))
    return bool(np.all(np.asarray(dfdt) == 0))
