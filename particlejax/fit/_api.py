"""`pj.fit`: its checks, the problem it builds, and the loop that runs a method."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.flatten_util import ravel_pytree

from ..integrate import _prepared_solver
from ..scene import Scene
from ..state import State, Trajectory
from . import _methods
from ._methods import (
    _default_optimizer,
    _eps,
    _optax_promotion,
    _progress,
    _step,
    _stopped,
    _typed,
    _with_extra_args,
)
from ._problem import (
    _frames,
    _Problem,
    _put,
    _selection,
    _time_invariant,
    _transform,
    _velocity_estimate,
)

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
    method: what moved the unknowns: "levenberg-marquardt", "lbfgs" (the default
    optax.lbfgs()) or "optax" (the optimizer given).  jacobian: how the
    derivatives were taken: "forward" (one jvp per unknown) or "reverse" (vjps).
    unknowns: how many numbers were fitted (parameters and free states).
    preconditioned: whether the unknowns were rescaled by their sensitivities
    (see `pj.fit`'s precondition).
    """

    scene: Scene
    history: np.ndarray
    states: Any
    reason: str
    grad_norm: float
    method: str
    jacobian: str
    unknowns: int
    preconditioned: bool

    def __new__(
        cls,
        scene,
        history,
        states,
        reason,
        grad_norm,
        with_states,
        method="lbfgs",
        jacobian="reverse",
        unknowns=0,
        preconditioned=False,
    ):
        items = (scene, history, states) if with_states else (scene, history)
        self = super().__new__(cls, items)
        self.scene, self.history, self.states = scene, history, states
        self.reason, self.grad_norm = reason, grad_norm
        self.method, self.jacobian, self.unknowns = method, jacobian, unknowns
        self.preconditioned = preconditioned
        return self

    @property
    def converged(self) -> bool:
        return self.reason != "steps"

    @property
    def steps(self) -> int:
        return len(self.history)

    def __repr__(self) -> str:
        return (
            f"FitResult(method={self.method!r}, jacobian={self.jacobian!r}, "
            f"preconditioned={self.preconditioned}, "
            f"reason={self.reason!r}, steps={self.steps}, "
            f"loss={self.history.min():.3e}, grad_norm={self.grad_norm:.3e})"
        )


def fit(
    scene: Scene,
    observed: Trajectory,
    params: Callable[[Scene], Any],
    *,
    optimizer: optax.GradientTransformation | None = None,
    method: str = "auto",
    jacobian: str = "auto",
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
    independent: bool = False,
    callback: Callable[[int, Scene, float], Any] | None = None,
    precondition: bool | None = None,
    **simulate_options,
) -> FitResult | list[FitResult]:
    """Fit the leaves `params` selects so that rollouts of `scene` match `observed`.

    scene: the `pj.Scene` holding the initial guess.
    observed: a `pj.Trajectory` with t (T,), q (T, n, d), or a batch with t (b, T)
        (one time grid for all) and q (b, T, n, d). Only positions are compared; v
        is used only to start rollouts, where finite. The frames may be any subset
        of a grid of steps of dt (every k-th frame, like a tracked video), to the
        rounding of their dtype. NaN in q marks a missing observation.
    params: selects the leaves to fit, e.g. `lambda s: s.forces[0].ks` or
        `lambda s: (s.forces[0].g, s.forces[1].kd)` (as `eqx.tree_at` takes it).
    optimizer: an optax optimizer (then method is "optax"), e.g. `optax.adam(0.05)`;
        pass the same object again to reuse its compilation. Default: none, and
        `method` chooses.
    method: "levenberg-marquardt" (Gauss-Newton steps damped by a trust region,
        on the residuals and their Jacobian: a handful of iterations on a
        least-squares fit, each costing a Jacobian of p columns), "lbfgs"
        (`optax.lbfgs()` with its zoom line search, on the loss and its gradient:
        more iterations, each costing a gradient whatever p), or "auto" (default):
        Levenberg-Marquardt for up to 64 unknowns (parameters plus free states),
        L-BFGS above. Neither needs a learning rate: every leaf is rescaled to
        order one (see log_space). `FitResult.method` says which ran.
    jacobian: how derivatives go through the rollouts: "forward" (one jvp per
        unknown, vmapped; diffrax.ForwardMode() unless an adjoint is given),
        "reverse" (one vjp per output: one for a loss's gradient, one per residual
        for a Jacobian), or "auto" (default): forward for a Jacobian with fewer
        unknowns than residuals and for a gradient of up to 8 unknowns, reverse
        otherwise. `FitResult.jacobian` says which ran.
    steps: the most iterations (each evaluates one gradient or one Jacobian;
        L-BFGS's line search may add evaluations within a step).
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
    independent: with a batch of b trajectories, give each its own parameters:
        b independent fits of one structure, run at once (each Levenberg-Marquardt
        step vmapped over the fits; each fit stops on its own), returned as a list
        of b `FitResult`s. Default False: one set of parameters for the whole
        batch, one loss over all its trajectories (their rollouts vmapped).
    callback: called on the host after each iteration as callback(k, scene, loss):
        k the iteration (0, 1, ...), scene the `pj.Scene` at the point whose loss
        was just evaluated (Levenberg-Marquardt: the accepted point), loss that
        point's loss; e.g. to record the fitted values' error against a known
        truth as the fit goes. Its return value is ignored. Not with independent.
    precondition: for L-BFGS or an optax optimizer, rescale each fitted number by
        its own sensitivity before the first step: the diagonal of J^T J
        (Hutchinson's estimate, a few vjps of the residuals at the guess), so that
        numbers the data see strongly and weakly (a cloth's taut and slack springs)
        converge together. Default: on for the default L-BFGS with more than 64
        unknowns (`method` "auto" or "lbfgs"), off otherwise. Levenberg-Marquardt
        scales by J^T J itself: precondition=True with it (or with independent) is
        a ValueError. `FitResult.preconditioned` says whether it ran.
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
    if method not in _methods.METHODS:
        raise ValueError(f"method: expected one of {_methods.METHODS}, got {method!r}")
    if jacobian not in _methods.JACOBIANS:
        raise ValueError(
            f"jacobian: expected one of {_methods.JACOBIANS}, got {jacobian!r}"
        )
    if not isinstance(independent, bool):
        raise TypeError(f"independent: expected True or False, got {independent!r}")
    if callback is not None and not callable(callback):
        raise TypeError(f"callback: expected a function or None, got {callback!r}")
    if precondition and independent:
        raise ValueError(
            "precondition: independent fits run Levenberg-Marquardt, which scales "
            "each unknown by J^T J already; pass precondition=None"
        )
    if callback is not None and independent:
        raise ValueError(
            "callback: not available with independent=True; fit the trajectories "
            "one at a time to follow each fit"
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
                "shooting: the scene has time-dependent forces or constraints; "
                "multiple shooting restarts each segment's clock, so it needs a "
                "scene independent of t"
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

    # A solver that builds something from the concrete scene (the linearly
    # implicit step's direct solve) is prepared here, before the scene is traced.
    options = dict(simulate_options)
    solver = options.get("solver")
    prepared = _prepared_solver(solver, resolved, State(start[0][0], start[1][0]))
    if prepared is not solver:
        del options["solver"]
    else:
        prepared = None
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
        tuple(sorted(options.items(), key=lambda kv: kv[0])),
        prepared,
    )
    if independent:
        if single:
            raise ValueError(
                "independent: needs a batch of trajectories, observed.q of shape "
                "(b, T, n, d)"
            )
        return _fit_each(
            scene,
            params,
            problem,
            transforms,
            u,
            data,
            b,
            optimizer,
            method,
            jacobian,
            steps,
            rtol,
            gtol,
            progress,
            return_states,
        )
    p = sum(int(np.size(x)) for x in jax.tree.leaves(u))
    R = jax.eval_shape(
        lambda: problem.residuals(u["params"], *problem.free_states(u, data), data)
    ).shape[0]
    method, jacobian = _methods.choose(method, jacobian, optimizer, p, R)
    problem = _methods.in_mode(problem, jacobian)
    if precondition is None:
        precondition = method == "lbfgs" and p > _methods.LM_MAX
    elif not isinstance(precondition, bool):
        raise TypeError(
            f"precondition: expected True, False or None, got {precondition!r}"
        )
    elif precondition and method == "levenberg-marquardt":
        raise ValueError(
            "precondition: Levenberg-Marquardt scales each unknown by J^T J "
            "already; pass precondition=None or use method='lbfgs'"
        )
    if precondition:
        problem = _methods.precondition(problem, u, data)
    transforms = problem.transforms
    show = steps >= 50 if progress is None else bool(progress)
    bar = _progress(steps, show)
    if callback is None:
        report = None
    else:
        where = _selection(scene, params)

        def report(k, u_k, value):
            values = [tr(x) for tr, x in zip(transforms, u_k["params"], strict=True)]
            callback(k, _put(scene, where, values), value)

    if method == "levenberg-marquardt":
        run = _run_least_squares(
            problem, u, data, steps, rtol, gtol, jacobian, bar, report
        )
    else:
        run = _run_optax(
            problem, optimizer, u, data, dtype, steps, rtol, gtol, jacobian, bar, report
        )
    bar.close()
    best_u, history, reason, gnorm = run
    values = [tr(x) for tr, x in zip(transforms, best_u["params"], strict=True)]
    fitted = _put(scene, _selection(scene, params), values)
    states = None
    if return_states:
        q0, v0 = problem.starts(
            problem.scene(best_u["params"]), *problem.free_states(best_u, data)
        )
        states = State(q0[0], v0[0]) if single else (q0, v0)
    return FitResult(
        fitted,
        np.asarray(history),
        states,
        reason,
        gnorm,
        return_states,
        method,
        jacobian,
        p,
        precondition,
    )


def _run_optax(
    problem, optimizer, u, data, dtype, steps, rtol, gtol, jacobian, bar, report=None
):
    """The optax loop: (best u, loss history, reason, last |grad|). report: None
    or report(k, u, loss) after iteration k."""

    forward = jacobian == "forward"
    optimizer = _with_extra_args(
        _default_optimizer() if optimizer is None else optimizer
    )
    with _optax_promotion():
        opt_state = optimizer.init(u)
    opt_state = _typed(optimizer, u, opt_state, dtype)

    history: list[float] = []
    best_u, best = u, np.inf
    reason, g0, gnorm = "steps", None, np.nan
    for _ in range(steps):
        new_u, opt_state, value, gnorm = _step(
            problem, optimizer, u, opt_state, data, forward
        )
        value, gnorm = float(value), float(gnorm)
        # `value` is the loss at u (before this update): keep the best point seen,
        # so a diverging step never spoils the answer.
        if value < best:
            best_u, best = u, value
        bar.update(value)
        if report is not None:
            report(len(history), u, value)
        reason = _stopped(history, value, gnorm, g0, rtol, gtol)
        history.append(value)
        g0 = gnorm if g0 is None else g0
        if reason != "steps":
            break
        u = new_u
    # The last update is unevaluated: L-BFGS's line search already knows its loss;
    # otherwise one more step (the same compiled function) says whether it helped.
    last = optax.tree.get(opt_state, "value")
    if last is None:
        last = _step(problem, optimizer, new_u, opt_state, data, forward)[2]
    if float(last) < best:
        best_u = new_u
    return best_u, history, reason, gnorm


def _run_least_squares(problem, u, data, steps, rtol, gtol, jacobian, bar, report=None):
    """The Levenberg-Marquardt loop: (best u, loss history, reason, last |grad|).
    report: None or report(k, u, loss) after iteration k (u the accepted point).

    The history holds the loss at the accepted point after each step (a rejected
    trial leaves it unchanged), so it never rises."""
    state = _methods.lm_init(problem, u, data)
    unravel = ravel_pytree(u)[1]
    history: list[float] = []
    reason, g0, gnorm = "steps", None, np.nan
    for _ in range(steps):
        state, value, gnorm, decrease = _methods.lm_step(
            problem, u, state, data, jacobian
        )
        value, gnorm, decrease = float(value), float(gnorm), float(decrease)
        bar.update(value)
        accepted = not history or value < history[-1]
        if accepted:
            reason = _stopped(history, value, gnorm, g0, rtol, gtol)
        # Nothing left to gain by the model's own account: converged to rtol.
        if np.isfinite(value) and decrease <= rtol * value:
            reason = "rtol" if reason == "steps" else reason
        if report is not None:
            report(len(history), unravel(state.y), value)
        history.append(value)
        g0 = gnorm if g0 is None else g0
        if reason != "steps":
            break
    return unravel(state.y), history, reason, gnorm


def _fit_each(
    scene,
    params,
    problem,
    transforms,
    u,
    data,
    b,
    optimizer,
    method,
    jacobian,
    steps,
    rtol,
    gtol,
    progress,
    return_states,
) -> list[FitResult]:
    """b independent fits at once: the batch axis of u and data becomes an axis of
    fits, each fit's own problem has one trajectory, and one vmapped
    Levenberg-Marquardt step advances them all. A fit that has stopped keeps its
    state while the others go on."""
    each = lambda x: None if x is None else jax.tree.map(lambda a: a[:, None], x)
    data = {key: each(value) for key, value in data.items()}
    u = {
        "params": tuple(jnp.broadcast_to(x, (b, *x.shape)) for x in u["params"]),
        "state0": each(u["state0"]),
        "segments": each(u["segments"]),
    }
    one = jax.tree.map(lambda a: a[0], u)
    p = sum(int(np.size(x)) for x in jax.tree.leaves(one))
    R = jax.eval_shape(
        lambda: problem.residuals(
            one["params"],
            *problem.free_states(one, jax.tree.map(lambda a: a[0], data)),
            jax.tree.map(lambda a: a[0], data),
        )
    ).shape[0]
    method, jacobian = _methods.choose(method, jacobian, optimizer, p, R)
    if method != "levenberg-marquardt":
        raise ValueError(
            f"independent: runs Levenberg-Marquardt fits ({p} unknowns each here; "
            f"method {method!r} was chosen); pass method='levenberg-marquardt' or fit "
            "the trajectories one at a time"
        )
    problem = _methods.in_mode(problem, jacobian)
    state = _methods.lm_init_each(problem, u, data)
    unravel = ravel_pytree(one)[1]
    histories = [[] for _ in range(b)]
    reasons, g0, gnorms = ["steps"] * b, [None] * b, [np.nan] * b
    done = np.zeros(b, bool)
    bar = _progress(steps, steps >= 50 if progress is None else bool(progress))
    for _ in range(steps):
        new, values, norms, decreases = _methods.lm_step_each(
            problem, u, state, data, jacobian
        )
        keep = jnp.asarray(done)
        state = jax.tree.map(
            lambda old, x, keep=keep: jnp.where(
                keep.reshape(-1, *[1] * (x.ndim - 1)), old, x
            ),
            state,
            new,
        )
        for i in np.flatnonzero(~done):
            value, gnorm, decrease = (
                float(values[i]),
                float(norms[i]),
                float(decreases[i]),
            )
            history = histories[i]
            if not history or value < history[-1]:
                reasons[i] = _stopped(history, value, gnorm, g0[i], rtol, gtol)
            if (
                np.isfinite(value)
                and decrease <= rtol * value
                and reasons[i] == "steps"
            ):
                reasons[i] = "rtol"
            history.append(value)
            g0[i] = gnorm if g0[i] is None else g0[i]
            gnorms[i] = gnorm
            done[i] = reasons[i] != "steps"
        bar.update(float(np.min(values)))
        if done.all():
            break
    bar.close()
    results = []
    for i in range(b):
        best = unravel(state.y[i])
        values = [tr(x) for tr, x in zip(transforms, best["params"], strict=True)]
        fitted = _put(scene, _selection(scene, params), values)
        states = None
        if return_states:
            data_i = jax.tree.map(lambda a, i=i: a[i], data)
            q0, v0 = problem.starts(
                problem.scene(best["params"]), *problem.free_states(best, data_i)
            )
            states = State(q0[0], v0[0])
        results.append(
            FitResult(
                fitted,
                np.asarray(histories[i]),
                states,
                reasons[i],
                gnorms[i],
                return_states,
                method,
                jacobian,
                p,
            )
        )
    return results
