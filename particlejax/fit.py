"""Fitting scene parameters to observed motion by gradient descent through rollouts.

    params(scene) -> leaves  --(log / scale)-->  u  --optax-->  u'  --> fitted scene

`fit` rolls the scene out from the initial state(s), compares the simulated
positions with the observed ones at the observed frames, and lets an optax optimizer
move the selected leaves. The loss is the mean squared position error,

    L = mean over frames f and particles i of |q_sim[f, i] - q_obs[f, i]|^2,

over the entries of `observed.q` that are finite (NaN marks a particle the tracker
lost in a frame). With `shooting=K` the horizon is split into K segments, each
started from its own state, and a continuity penalty ties the end of one segment to
the start of the next (multiple shooting): on chaotic scenes the gradient of one long
rollout grows like exp(lyapunov * T) and descent stalls, while K short ones stay
well conditioned.

One optimizer step is one compiled function, `_step(problem, optimizer, u, state,
data)`, at module level: the guess, the data and the scene's arrays are its traced
arguments and only the structure (shapes, frames, options, the optimizer object)
is its key, so a second fit of the same structure compiles nothing. The loop
around it runs in Python, one call a step, so that it can stop when converged
(rtol on the loss, gtol on the gradient) and show progress.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from .diagnostics import project
from .dynamics import applied_force
from .integrate import simulate
from .scene import Scene
from .state import State, Trajectory

__all__ = ["FitResult", "fit", "main"]


# ---------------------------------------------------------------------------
# The optimised variables: every selected leaf as an O(1) number.


class _Transform(eqx.Module):
    """x = exp(u) * x0 (log-space, for positive leaves) or x = x0 + scale * u.

    Both make u = 0 the initial guess and one unit of u a relative change of order
    one, so a single learning rate (or L-BFGS's first step) suits every leaf,
    whatever its physical units.
    """

    x0: jax.Array
    scale: jax.Array
    log: bool = eqx.field(static=True)

    def __call__(self, u):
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
    return _Transform(x0, scale, log)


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


def _masked_sq(sim, obs, mask):
    """sum |sim - obs|^2 over masked-in entries, with a gradient free of the NaNs
    that mark missing observations (the double-where pattern)."""
    diff = jnp.where(mask, sim - jnp.where(mask, obs, 0.0), 0.0)
    return jnp.sum(diff * diff)


def _finite_or_inf(value, *arrays):
    # A rollout that blew up (throw=False) leaves inf rows; the loss says so with
    # inf, which the fit loop and L-BFGS's line search both treat as "worse".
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
        obs, mask = data["q"], data["mask"]
        count = jnp.maximum(jnp.sum(jnp.all(mask, axis=-1)), 1).astype(sim.dtype)
        value = _masked_sq(sim, obs, mask) / count
        if self.shooting > 1 and self.continuity > 0:
            # Where segment s ends, segment s + 1 starts: positions, and velocities
            # times a segment's duration (so both read as lengths).
            tau = L * self.every * self.dt
            gap_q = q[:, :-1, -1] - q0[:, 1:]
            gap_v = tau * (v[:, :-1, -1] - v0[:, 1:])
            joins = gap_q.shape[0] * gap_q.shape[1] * gap_q.shape[2]
            value = (
                value
                + self.continuity * (jnp.sum(gap_q**2) + jnp.sum(gap_v**2)) / joins
            )
        return _finite_or_inf(value, q, v)


def _map2(fn, q, v):
    """fn over the two leading axes (b, K) of q and v. A single rollout is called
    directly: vmap turns diffrax's loops into batched ones, which compile several
    times slower inside L-BFGS's line search."""
    if q.shape[0] * q.shape[1] == 1:
        return jax.tree.map(lambda x: x[None, None], fn(q[0, 0], v[0, 0]))
    return jax.vmap(jax.vmap(fn))(q, v)


# ---------------------------------------------------------------------------


class FitResult(tuple):
    """What `pj.fit` returns: a tuple (fitted scene, loss history), or (fitted
    scene, loss history, start states) with return_states, that also says why the
    fit stopped.

    scene: the fitted `pj.Scene`.  history: the loss at each step taken, shape
    (steps run,).  states: the fitted start states, or None.
    reason: "gtol" (the gradient fell to gtol times its first norm), "rtol" (the
    loss changed by at most rtol relative to itself over a step) or "steps" (the
    step budget ran out first).  converged: reason is not "steps".
    grad_norm: the gradient's norm (in the rescaled variables) at the last step.
    """

    scene: Scene
    history: np.ndarray
    states: Any
    reason: str
    grad_norm: float

    def __new__(cls, scene, history, states, reason, grad_norm, with_states):
        items = (scene, history, states) if with_states else (scene, history)
        self = super().__new__(cls, items)
        self.scene, self.history, self.states = scene, history, states
        self.reason, self.grad_norm = reason, grad_norm
        return self

    @property
    def converged(self) -> bool:
        return self.reason != "steps"

    @property
    def steps(self) -> int:
        return len(self.history)

    def __repr__(self) -> str:
        return (
            f"FitResult(reason={self.reason!r}, steps={self.steps}, "
            f"loss={self.history.min():.3e}, grad_norm={self.grad_norm:.3e})"
        )


def fit(
    scene: Scene,
    observed: Trajectory,
    params: Callable[[Scene], Any],
    *,
    optimizer: optax.GradientTransformation | None = None,
    steps: int = 100,
    rtol: float = 1e-10,
    gtol: float = 1e-8,
    state0: State | None = None,
    fit_state0: bool | None = None,
    dt: float | None = None,
    substeps: int = 10,
    log_space: bool | None = None,
    shooting: int = 1,
    shooting_states: str = "free",
    continuity: float = 1.0,
    project_states: bool = True,
    progress: bool | None = None,
    return_states: bool = False,
    **simulate_options,
) -> FitResult:
    """Fit the leaves `params` selects so that rollouts of `scene` match `observed`.

    scene: the `pj.Scene` holding the initial guess.
    observed: a `pj.Trajectory` with t (T,), q (T, n, d), or a batch with t (b, T)
        (one time grid for all) and q (b, T, n, d). Only positions are compared; v
        is used only to start rollouts, where finite. The frames may be any subset
        of a grid of steps of dt (every k-th frame, like a tracked video), to the
        rounding of their dtype. NaN in q marks a missing observation.
    params: selects the leaves to fit, e.g. `lambda s: s.forces[0].ks` or
        `lambda s: (s.forces[0].g, s.forces[1].kd)` (as `eqx.tree_at` takes it).
    optimizer: an optax optimizer; default `optax.lbfgs()` (with its zoom line
        search), which needs no learning rate because every leaf is rescaled to
        order one (see log_space). Any optax transformation works, e.g.
        `optax.adam(0.05)`; pass the same object again to reuse its compilation.
    steps: the most optimizer iterations.
    rtol: stop when a step changes the loss by at most rtol * |loss|.
    gtol: stop when the gradient's norm falls to gtol times its norm at the first
        step. Both are checked from the second step on; 0 turns either off.
    state0: the initial state, q and v (n, d), or (b, n, d) for a batch. Default:
        the first observed frame, with observed.v where finite and otherwise a
        finite-difference estimate from the first frames.
    fit_state0: also fit the initial state; default True exactly when state0 is
        not given (it is then only an estimate).
    dt: the rollout step; default the frame spacing / `substeps`.
    log_space: fit positive leaves as log(x) (x stays > 0 and relative changes are
        uniform); default: every leaf whose values are all > 0. Other leaves are
        fitted as x0 + |x0|_max u.
    shooting: number of segments K for multiple shooting (1: single shooting).
        Frames must then be evenly spaced; K must not exceed the frame intervals.
    shooting_states: "free" (segment start states are fitted, starting from the
        observed positions, with a continuity penalty) or "observed" (segments start
        from the observed positions and estimated velocities, held fixed).
    continuity: the weight of the continuity penalty (mean over segment joins of
        |q_end - q_start|^2 + |tau (v_end - v_start)|^2, tau a segment's duration).
    project_states: project start states onto the constraint manifold of the
        current scene before each rollout (needed when the fitted leaves move it,
        e.g. rod lengths).
    progress: a progress bar with the loss (tqdm, to stderr); default on for
        steps >= 50.
    return_states: also return the fitted start states, one per segment: a
        `pj.State` with q and v of shape (K, n, d); for a batch a tuple (q, v) of
        shape (b, K, n, d) each.
    simulate_options: passed on to `pj.simulate` (solver, adjoint, ...).

    Returns a `FitResult`: it unpacks as (fitted scene, loss history of shape
    (steps run,)) and, with return_states, the start states; `.reason` says why it
    stopped. The fitted scene holds the parameters of the lowest loss seen. The
    step compiles once per structure (shapes, frames, options): a second fit of
    the same problem from another guess reuses it.
    """
    if not isinstance(scene, Scene):
        raise TypeError(f"scene: expected a pj.Scene, got {type(scene).__name__}")
    if not isinstance(observed, Trajectory):
        raise TypeError(
            f"observed: expected a pj.Trajectory, got {type(observed).__name__}"
        )
    if not isinstance(steps, (int, np.integer)) or steps < 1:
        raise ValueError(f"steps: must be an int >= 1, got {steps!r}")
    for name, tol in (("rtol", rtol), ("gtol", gtol)):
        if not (isinstance(tol, (int, float, np.floating)) and 0 <= tol < 1):
            raise ValueError(f"{name}: must be a number in [0, 1), got {tol!r}")
    if not isinstance(shooting, (int, np.integer)) or shooting < 1:
        raise ValueError(f"shooting: must be an int >= 1, got {shooting!r}")
    if shooting_states not in ("free", "observed"):
        raise ValueError(
            f"shooting_states: expected 'free' or 'observed', got {shooting_states!r}"
        )
    for bad in ("t0", "t1", "save_every", "throw"):
        if bad in simulate_options:
            raise ValueError(
                f"{bad}: fixed by the observed frames; not an option of fit"
            )

    # One layout for one trajectory or a batch: a leading batch axis b.
    q_obs = np.asarray(observed.q)
    single = q_obs.ndim == 3
    if q_obs.ndim not in (3, 4):
        raise ValueError(
            f"observed.q: expected shape (T, n, d) or (b, T, n, d), got {q_obs.shape}"
        )
    q_obs = q_obs[None] if single else q_obs
    v_obs = np.asarray(observed.v).reshape(q_obs.shape)
    t_all = np.asarray(observed.t).reshape(-1, q_obs.shape[1])
    if not np.allclose(t_all, t_all[:1]):
        raise ValueError("observed.t: every trajectory of a batch needs the same times")
    t_obs = t_all[0]
    b, T, n, d = q_obs.shape
    if n != scene.n:
        raise ValueError(f"observed.q: {n} particles, but the scene has {scene.n}")
    scene.check(d)
    dtype = jnp.asarray(observed.q).dtype
    eps = max(_eps(t_obs.dtype), _eps(dtype))
    dt, k, every = _frames(t_obs, dt, substeps, eps)
    rows = tuple(int(x) for x in k // every)
    # Auto chooses its solver (and CG its sparsity pattern) here, from concrete
    # indices: inside the compiled step the scene's index arrays are traced.
    resolved = scene.resolved(d)

    # Start states: given, or estimated from the first frames.
    v_est = np.where(
        np.isfinite(v_obs),
        v_obs,
        _velocity_estimate(q_obs.swapaxes(0, 1), t_obs).swapaxes(0, 1),
    )
    if state0 is None:
        q0, v0 = q_obs[:, 0], v_est[:, 0]
        if not (np.all(np.isfinite(q0)) and np.all(np.isfinite(v0))):
            raise ValueError(
                "state0: the first observed frame has missing (NaN) positions; "
                "pass state0"
            )
        start = (jnp.asarray(q0, dtype), jnp.asarray(v0, dtype))
        fit_state0 = True if fit_state0 is None else fit_state0
    else:
        sq = jnp.asarray(state0.q, dtype).reshape(b, n, d)
        sv = jnp.asarray(state0.v, dtype).reshape(b, n, d)
        start = (sq, sv)
        fit_state0 = False if fit_state0 is None else fit_state0

    selection = _selection(resolved, params)
    leaves = jax.tree.leaves(resolved)
    transforms = tuple(_transform(leaves[i], log_space) for i in selection)
    u = {
        "params": tuple(jnp.zeros_like(tr.x0) for tr in transforms),
        "state0": None,
        "segments": None,
    }
    q_data = jnp.asarray(q_obs, dtype)
    data = {"q": q_data, "mask": jnp.isfinite(q_data), "state0": start}

    # Free states are fitted in units of the motion's own size.
    pos_scale = float(np.nanstd(q_obs)) or 1.0
    L = rows[-1]
    if shooting > 1:
        if np.any(np.diff(rows) != 1):
            raise ValueError(
                "shooting: multiple shooting needs evenly spaced observed frames"
            )
        if shooting > T - 1:
            raise ValueError(
                f"shooting: {shooting} segments for {T - 1} frame intervals; use at "
                f"most {T - 1}"
            )
        if not _time_invariant(resolved, start):
            raise ValueError(
                "shooting: the scene has time-dependent forces; multiple shooting "
                "restarts each segment's clock, so it needs forces independent of t"
            )
        L = math.ceil((T - 1) / shooting)
        # Segment s covers frames s L .. (s + 1) L; frames past the data are
        # masked out (the last segment may run past the end).
        idx = np.arange(shooting)[:, None] * L + np.arange(L + 1)[None, :]
        inside = jnp.asarray((idx < T).reshape(-1))[None, :, None, None]
        seg_q = q_data[:, np.minimum(idx, T - 1).reshape(-1)]
        data["q"], data["mask"] = seg_q, jnp.isfinite(seg_q) & inside
        at = np.arange(1, shooting) * L
        if np.any(at >= T) or not np.all(np.isfinite(q_obs[:, at])):
            raise ValueError(
                "shooting: a segment starts past the data or at a frame with "
                "missing positions; use fewer segments"
            )
        data["segments"] = (
            jnp.asarray(q_obs[:, at], dtype),
            jnp.asarray(v_est[:, at], dtype),
        )
        if shooting_states == "free":
            u["segments"] = jax.tree.map(jnp.zeros_like, data["segments"])
        else:
            continuity = 0.0  # the segments' starts are data, not unknowns
    if fit_state0:
        u["state0"] = jax.tree.map(jnp.zeros_like, start)

    problem = _Problem(
        resolved,
        selection,
        transforms,
        jnp.asarray(pos_scale, dtype),
        jnp.asarray(pos_scale / (L * every * dt), dtype),
        dt,
        every,
        rows,
        int(shooting),
        L,
        float(continuity),
        bool(project_states),
        tuple(sorted(simulate_options.items())),
    )

    optimizer = _with_extra_args(
        _default_optimizer() if optimizer is None else optimizer
    )
    with _optax_promotion():
        opt_state = optimizer.init(u)
    opt_state = _typed(optimizer, u, opt_state, dtype)

    show = steps >= 50 if progress is None else bool(progress)
    bar = _progress(steps, show)
    history: list[float] = []
    best_u, best = u, np.inf
    reason, g0, gnorm = "steps", None, np.nan
    for _ in range(steps):
        new_u, opt_state, value, gnorm = _step(problem, optimizer, u, opt_state, data)
        value, gnorm = float(value), float(gnorm)
        # `value` is the loss at u (before this update): keep the best point seen,
        # so a diverging step never spoils the answer.
        if value < best:
            best_u, best = u, value
        bar.update(value)
        reason = _stopped(history, value, gnorm, g0, rtol, gtol)
        history.append(value)
        g0 = gnorm if g0 is None else g0
        if reason != "steps":
            break
        u = new_u
    bar.close()
    # The last update is unevaluated: L-BFGS's line search already knows its loss;
    # otherwise one more step (the same compiled function) says whether it helped.
    last = optax.tree.get(opt_state, "value")
    if last is None:
        last = _step(problem, optimizer, new_u, opt_state, data)[2]
    if float(last) < best:
        best_u = new_u
    values = [tr(x) for tr, x in zip(transforms, best_u["params"], strict=True)]
    fitted = _put(scene, _selection(scene, params), values)
    states = None
    if return_states:
        q0, v0 = problem.starts(
            problem.scene(best_u["params"]), *problem.free_states(best_u, data)
        )
        states = State(q0[0], v0[0]) if single else (q0, v0)
    return FitResult(fitted, np.asarray(history), states, reason, gnorm, return_states)


def _stopped(history, value, gnorm, g0, rtol, gtol) -> str:
    """Why the fit stops at this step: "gtol", "rtol", or "steps" (it goes on)."""
    # A loss of inf is a blown-up rollout: never a point to compare against.
    if not history or not np.isfinite([value, gnorm, history[-1]]).all():
        return "steps"
    if gnorm <= gtol * g0:
        return "gtol"
    prev = history[-1]
    if abs(prev - value) <= rtol * max(abs(prev), abs(value)):
        return "rtol"
    return "steps"


@eqx.filter_jit
def _step(problem: _Problem, optimizer, u, opt_state, data):
    """One optimizer iteration: (new u, new optimizer state, loss at u, |grad| at u).

    At module level with the problem as an argument, so its arrays are traced and
    the compiled step is reused by every fit of the same structure."""
    value_fn = lambda u: problem.objective(u, data)
    if optax.tree.get(opt_state, "value") is not None:
        # L-BFGS's line search already evaluated the loss and gradient at the
        # point it accepted; reuse them instead of recomputing.
        value, grad = optax.value_and_grad_from_state(value_fn)(u, state=opt_state)
    else:
        value, grad = jax.value_and_grad(value_fn)(u)
    with _optax_promotion():
        updates, opt_state = optimizer.update(
            grad, opt_state, u, value=value, grad=grad, value_fn=value_fn
        )
        gnorm = optax.tree.norm(grad)
    return optax.apply_updates(u, updates), _strong(opt_state), value, gnorm


def _typed(optimizer, u, opt_state, dtype):
    """The initial optimizer state with the types a step returns, or the second
    step would compile the whole rollout and its gradient again. The types come
    from one update on a stand-in loss of the same dtype: tracing the real step
    for them would cost as much as compiling it."""

    def once(u, opt_state):
        value_fn = lambda u: sum(jnp.sum(x * x) for x in jax.tree.leaves(u)).astype(
            dtype
        )
        value, grad = jax.value_and_grad(value_fn)(u)
        with _optax_promotion():
            _, opt_state = optimizer.update(
                grad, opt_state, u, value=value, grad=grad, value_fn=value_fn
            )
        return _strong(opt_state)

    shapes = jax.eval_shape(once, u, opt_state)
    return jax.tree.map(lambda x, s: jnp.asarray(x, s.dtype), opt_state, shapes)


_OPTIMIZERS: dict[int, tuple[Any, Any]] = {}
_DEFAULT: list = []


def _default_optimizer():
    # One object for every call, so the compiled step (keyed on it) is reused.
    if not _DEFAULT:
        _DEFAULT.append(optax.lbfgs())
    return _DEFAULT[0]


def _with_extra_args(optimizer):
    """optax.with_extra_args_support(optimizer), the same wrapper for the same
    optimizer (a new wrapper would be a new key of the compiled step)."""
    key = id(optimizer)
    hit = _OPTIMIZERS.get(key)
    if hit is None or hit[0] is not optimizer:
        if len(_OPTIMIZERS) > 32:
            _OPTIMIZERS.clear()
        hit = _OPTIMIZERS[key] = (optimizer, optax.with_extra_args_support(optimizer))
    return hit[1]


def _eps(dtype) -> float:
    dtype = np.dtype(dtype)
    return float(np.finfo(dtype).eps) if np.issubdtype(dtype, np.floating) else 0.0


def _strong(tree):
    # Weak types (from Python scalars in optax's updates) would make the jit cache
    # see a new signature; an explicit dtype makes every leaf strongly typed.
    return jax.tree.map(lambda x: jnp.asarray(x, x.dtype), tree)


def _optax_promotion():
    # optax mixes int32 and int64 counters under x64 (L-BFGS's memory index), which
    # strict dtype promotion refuses; the physics keeps the caller's setting.
    return jax.numpy_dtype_promotion("standard")


def _time_invariant(scene: Scene, state: State) -> bool:
    """True when the applied forces do not change with t (checked at one state)."""
    q, v = state[0][0], state[1][0]
    f = lambda t: applied_force(scene, t, State(q, v))
    with jax.ensure_compile_time_eval():
        _, dfdt = jax.jvp(f, (jnp.zeros((), q.dtype),), (jnp.ones((), q.dtype),))
    return bool(np.all(np.asarray(dfdt) == 0))


class _progress:
    """A tqdm bar showing the loss, or nothing."""

    def __init__(self, total: int, show: bool):
        self.bar = None
        if show:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=total, desc="fit", unit="step", file=sys.stderr)

    def update(self, loss: float):
        if self.bar is not None:
            self.bar.set_postfix(loss=f"{loss:.3e}", refresh=False)
            self.bar.update(1)

    def close(self):
        if self.bar is not None:
            self.bar.close()


# ---------------------------------------------------------------------------
# `particlejax fit`: a small demonstration.


def main(argv: Sequence[str] | None = None) -> int:
    """`particlejax fit`: recover a spring constant and damping from a rollout of
    `pj.scenes.spring`, starting from a wrong guess, and print the result."""
    parser = argparse.ArgumentParser(
        prog="particlejax fit",
        description="Demo: fit a damped spring's ks and kd to its observed motion.",
    )
    parser.add_argument("--ks", type=float, default=100.0, help="true stiffness")
    parser.add_argument("--kd", type=float, default=0.5, help="true damping")
    parser.add_argument("--guess", type=float, default=0.8, help="guess / true")
    parser.add_argument("--noise", type=float, default=0.0, help="position noise")
    parser.add_argument("--steps", type=int, default=30, help="most optimizer steps")
    parser.add_argument(
        "--seconds",
        type=float,
        default=1.0,
        help="observed span (a guess far off in frequency over many periods "
        "falls into a local minimum: try --shooting)",
    )
    parser.add_argument("--shooting", type=int, default=1, help="segments")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    jax.config.update("jax_enable_x64", True)  # the demo reports 1e-8 errors

    from .scenes import spring

    truth, state0 = spring(ks=args.ks, kd=args.kd)
    observed = simulate(truth, state0, args.seconds, 1e-3, save_every=20)
    key = jax.random.PRNGKey(args.seed)
    noisy = observed.q + args.noise * jax.random.normal(key, observed.q.shape)
    observed = Trajectory(observed.t, noisy, jnp.full_like(noisy, jnp.nan))
    guess, _ = spring(ks=args.ks * args.guess, kd=args.kd * args.guess)
    start = time.perf_counter()
    result = fit(
        guess,
        observed,
        lambda s: (s.forces[0].ks, s.forces[0].kd),
        state0=state0,
        dt=1e-3,
        steps=args.steps,
        shooting=args.shooting,
        progress=False,
    )
    seconds = time.perf_counter() - start
    fitted, history = result
    ks, kd = float(fitted.forces[0].ks[0]), float(fitted.forces[0].kd[0])
    print(f"observed: {len(observed)} frames over {args.seconds:g} s")
    print(f"{'':8}{'true':>12}{'guess':>12}{'fitted':>14}{'rel. error':>12}")
    for name, true, got in (("ks", args.ks, ks), ("kd", args.kd, kd)):
        print(
            f"{name:8}{true:12.6g}{true * args.guess:12.6g}{got:14.8g}"
            f"{abs(got - true) / true:12.2e}"
        )
    print(
        f"loss {history[0]:.3e} -> {history.min():.3e} in {len(history)} of "
        f"{args.steps} steps, stopped by {result.reason} ({seconds:.1f} s)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
