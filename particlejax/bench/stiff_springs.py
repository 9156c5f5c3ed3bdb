"""Stiff springs at frame rate: pj.LinearlyImplicitEuler against RK4.

    python -m particlejax.bench.stiff_springs [--sizes 32] [--ks 1e5] [--seconds 2]
        [--linear-solves direct iterative] [--newton-steps 1 2 3] [--gradients]

The spring cloth (`pj.scenes.cloth(n, n, links="springs", ks=...)`: structural
and shear springs, two pinned corners) with ks high enough that RK4 needs
dt <= 1e-4 (its largest rest frequency w_max, measured here by power iteration
on M^-1 Hess U, puts RK4's limit at 2.83 / w_max), and `pj.scenes.jelly`, each
at dt = 1/60 s with the linearly implicit step: wall time per frame (median of
repeats after compiling), max spring strain over every frame, and the error
against RK4 at a step well inside its limit (the reference), at the frame times;
and MuJoCo's flex cloth of the same points, masses and pins (elastic stretch,
young 1e7, its discrete integrator at 1/60 s; `bench.large_steps.mujoco_flex`),
when mujoco imports: ms per frame and max edge strain, in the same run.
With --gradients, instead: the cloths' value-and-grad of a loss over the
rollout (a fixed random weighting of every frame's positions) with respect to
the five parameter classes (ks, kd, rest, mass, g) against the forward rollout
and against central differences (issue 13's gradient target). With
--sensitivity: how fast the motion's derivative along those parameters grows,
frame by frame, resolved (RK4 at --rk4-dt) and through the step.
Writes OUT/stiff_springs.json. float64.
"""

from __future__ import annotations

import argparse
import functools
import itertools
import json
import math
import os
import time

import jax
import jax.numpy as jnp
import numpy as np


def highest_frequency(scene, state, iterations=200):
    """w_max of M^-1 Hess U at `state` (power iteration), rad/s."""
    import particlejax as pj  # noqa: F401

    def energy(q):
        return sum(
            f.potential(q, scene.mass)
            for f in scene.forces
            if f.potential(q, scene.mass) is not None
        )

    w = jnp.where(jnp.isfinite(scene.mass), 1.0 / scene.mass, 0.0)[:, None]
    hv = jax.jit(lambda u: w * jax.jvp(jax.grad(energy), (state.q,), (u,))[1])
    u = jax.random.normal(jax.random.key(0), state.q.shape, state.q.dtype)
    lam = 0.0
    for _ in range(iterations):
        u = hv(u)
        lam = float(jnp.linalg.norm(u))
        u = u / lam
    return math.sqrt(lam)


def _timed(fn, repeats):
    out = jax.block_until_ready(fn())
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - start)
    return out, float(np.median(times))


def strain(scene, q):
    """max |(|q_i - q_j| - rest) / rest| over the Springs block, all rows."""
    import particlejax as pj

    s = next(f for f in scene.forces if isinstance(f, pj.Springs))
    length = jnp.linalg.norm(q[..., s.i, :] - q[..., s.j, :], axis=-1)
    return float(jnp.max(jnp.abs(length / s.rest - 1)))


def case(
    name,
    scene,
    state0,
    seconds,
    *,
    repeats,
    rk4_dt,
    linear_solves=("direct",),
    newton_steps=(1,),
    log=print,
):
    """One row per linear solve of the step ("direct", "iterative") and number
    of Newton steps, each against the same RK4 reference, and RK4 at 0.9 of its
    stability limit (its cost where it is cheapest), measured in this process."""
    import particlejax as pj

    dt = 1 / 60
    frames = round(seconds / dt)
    t1 = frames * dt
    w_max = highest_frequency(scene, state0)
    every = round(dt / rk4_dt)
    rk4_dt = dt / every
    ref, rk4_wall = _timed(
        lambda: pj.simulate(scene, state0, t1, rk4_dt, save_every=every), 1
    )
    fell = np.abs(np.asarray(ref.q) - np.asarray(state0.q)).max(axis=(1, 2))
    limit_every = math.ceil(dt / (0.9 * 2.83 / w_max))
    limit, limit_wall = _timed(
        lambda: pj.simulate(
            scene, state0, t1, dt / limit_every, save_every=limit_every, throw=False
        ),
        repeats,
    )
    limit_row = {
        "rk4_limit_dt": dt / limit_every,
        "rk4_limit_ok": bool(limit.status.ok),
        "rk4_limit_ms_per_frame": 1e3 * limit_wall / frames,
    }
    log(
        f"  {name}: RK4 at dt {dt / limit_every:.2e} (0.9 of its limit): "
        f"{'ok' if limit_row['rk4_limit_ok'] else 'FAILED'}, "
        f"{limit_row['rk4_limit_ms_per_frame']:.1f} ms/frame"
    )
    rows = []
    for linear_solve, steps in itertools.product(linear_solves, newton_steps):
        solver = pj.LinearlyImplicitEuler(linear_solve=linear_solve, newton_steps=steps)
        traj, wall = _timed(
            lambda s=solver: pj.simulate(scene, state0, t1, dt, solver=s, throw=False),
            repeats,
        )
        ok = bool(traj.status.ok)
        error = np.abs(np.asarray(traj.q) - np.asarray(ref.q)).max(axis=(1, 2))
        row = {
            "scene": name,
            "linear_solve": linear_solve,
            "newton_steps": steps,
            "particles": int(state0.q.shape[0]),
            "w_max": w_max,
            "rk4_dt_limit": 2.83 / w_max,
            "frames": frames,
            "ok": ok,
            "ms_per_frame": 1e3 * wall / frames,
            "max_strain": strain(scene, traj.q),
            "max_error": float(error.max()),
            "final_error": float(error[-1]),
            "max_displacement": float(fell.max()),
            "reference_dt": rk4_dt,
            "reference_ms_per_frame": 1e3 * rk4_wall / frames,
            "reference_max_strain": strain(scene, ref.q),
            **limit_row,
        }
        log(
            f"  {name}: w_max {w_max:.0f} rad/s (RK4 needs dt <= "
            f"{row['rk4_dt_limit']:.2e}); LinearlyImplicitEuler({linear_solve}, "
            f"newton_steps={steps}) dt "
            f"1/60: {'ok' if ok else 'FAILED'}, {row['ms_per_frame']:.1f} ms/frame, "
            f"strain {row['max_strain']:.2e}, error vs RK4 dt {rk4_dt:.1e}: max "
            f"{row['max_error']:.3g} (motion {row['max_displacement']:.3g}); RK4 "
            f"{row['reference_ms_per_frame']:.1f} ms/frame, strain "
            f"{row['reference_max_strain']:.2e}"
        )
        rows.append(row)
    return rows


def _scaled(scene, theta):
    """The scene with its parameter classes scaled by theta, shape (5,): every
    spring's ks, kd and rest length, every mass, and g."""
    import equinox as eqx

    import particlejax as pj

    def force(f):
        if isinstance(f, pj.Springs):
            return eqx.tree_at(
                lambda f: (f.ks, f.kd, f.rest),
                f,
                (theta[0] * f.ks, theta[1] * f.kd, theta[2] * f.rest),
            )
        if isinstance(f, pj.Gravity):
            return eqx.tree_at(lambda f: f.g, f, theta[4] * f.g)
        return f

    scene = eqx.tree_at(lambda s: s.forces, scene, tuple(map(force, scene.forces)))
    return eqx.tree_at(lambda s: s.mass, scene, theta[3] * scene.mass)


def _parameters():
    """(theta, direction), shape (5,) each: the scale factors of ks, kd, rest,
    mass and g where the gradient cases are taken, and a fixed random direction
    in them. Rest lengths 1% short, so the cloth starts stretched: at theta = 1
    every spring starts at g = 0, on the kink of the geometric part's clamp,
    where the loss has no derivative in the rest lengths."""
    direction = jnp.asarray(np.random.default_rng(1).normal(size=5))
    return jnp.asarray([1.0, 1.0, 0.99, 1.0, 1.0]), direction


def sensitivity_case(name, scene, state0, seconds, *, rk4_dt, newton_steps, log=print):
    """How fast the motion's derivative grows: the tangent dq/dtheta along the
    gradient cases' direction (`jax.jvp` through the rollout, with
    diffrax.ForwardMode(): exact for the discrete map), max over the particles
    at each frame (1/60 s), for RK4 at rk4_dt (the physics, resolved) and for
    pj.LinearlyImplicitEuler at 1/60 s. Where the resolved motion's tangent
    grows by orders of magnitude a frame, a loss over it has no derivative that
    central differences can check."""
    import diffrax

    import particlejax as pj

    dt = 1 / 60
    frames = round(seconds / dt)
    every = round(dt / rk4_dt)
    theta, direction = _parameters()
    # label: (the step, pj.simulate's other options)
    runs = {f"RK4 dt {dt / every:.1e}": (dt / every, dict(save_every=every))}
    for k in newton_steps:
        solver = pj.LinearlyImplicitEuler(linear_solve="direct", newton_steps=k)
        runs[f"LinearlyImplicitEuler(newton_steps={k}) dt 1/60"] = (
            dt,
            dict(solver=solver),
        )
    rows = []
    for label, (dt0, options) in runs.items():

        def motion(theta, dt0=dt0, options=options):
            scaled = _scaled(scene, theta)
            forward = diffrax.ForwardMode()  # the checkpointed adjoint: reverse only
            return pj.simulate(
                scaled, state0, frames * dt, dt0, adjoint=forward, **options
            ).q

        _, tangent = jax.jit(lambda t, f=motion: jax.jvp(f, (t,), (direction,)))(theta)
        size = np.abs(np.asarray(tangent)).reshape(frames + 1, -1).max(axis=1)
        growth = float((size[-1] / size[1]) ** (1 / max(frames - 1, 1)))
        row = {
            "scene": name,
            "method": label,
            "frames": frames,
            "max_tangent_per_frame": size.tolist(),
            "growth_per_frame": growth,
        }
        log(
            f"  {name}: {label}: max |dq/dtheta . d| at frames 1, {frames // 2}, "
            f"{frames}: {size[1]:.1e}, {size[frames // 2]:.1e}, {size[-1]:.1e} "
            f"(x{growth:.3g} a frame)"
        )
        rows.append(row)
    return rows


def gradient_case(
    name, scene, state0, seconds, *, repeats, linear_solves, newton_steps, log=print
):
    """Value-and-grad of a loss over the rollout at dt = 1/60 s against the
    forward rollout (medians after compiling, this process), and against
    central differences along a random direction of the five parameter classes
    (ks, kd, rest, mass, g: scale factors theta) at two steps, whose own
    disagreement says how far differences resolve this loss."""
    import particlejax as pj

    dt = 1 / 60
    frames = round(seconds / dt)
    weights = np.random.default_rng(0).normal(size=(frames + 1, *state0.q.shape))
    weights = jnp.asarray(weights / weights.size)
    theta, direction = _parameters()
    rows = []
    for linear_solve, steps in itertools.product(linear_solves, newton_steps):
        solver = pj.LinearlyImplicitEuler(linear_solve=linear_solve, newton_steps=steps)

        def loss(theta, solver=solver):
            traj = pj.simulate(
                _scaled(scene, theta), state0, frames * dt, dt, solver=solver
            )
            return jnp.sum(weights * traj.q)

        forward = jax.jit(loss)
        both = jax.jit(jax.value_and_grad(loss))
        _, forward_wall = _timed(functools.partial(forward, theta), repeats)
        (_, grad), grad_wall = _timed(functools.partial(both, theta), repeats)
        exact = float(grad @ direction)
        fd = {}
        for e in (1e-5, 1e-6):
            up, down = forward(theta + e * direction), forward(theta - e * direction)
            fd[e] = float(up - down) / (2 * e)
        row = {
            "scene": name,
            "linear_solve": linear_solve,
            "newton_steps": steps,
            "frames": frames,
            "forward_ms": 1e3 * forward_wall,
            "value_and_grad_ms": 1e3 * grad_wall,
            "ratio": grad_wall / forward_wall,
            "directional_derivative": exact,
            "central_differences": {f"{e:g}": v for e, v in fd.items()},
            "rel_error_1e-6": abs(exact - fd[1e-6]) / abs(fd[1e-6]),
            "rel_error_1e-5": abs(exact - fd[1e-5]) / abs(fd[1e-5]),
            "differences_rel_spread": abs(fd[1e-5] - fd[1e-6]) / abs(fd[1e-6]),
        }
        log(
            f"  {name}: gradient through LinearlyImplicitEuler({linear_solve}, "
            f"newton_steps={steps}), {frames} frames: forward "
            f"{row['forward_ms']:.0f} ms, value and grad {row['value_and_grad_ms']:.0f}"
            f" ms, ratio {row['ratio']:.2f}; vs central differences: "
            f"{row['rel_error_1e-6']:.1e} (step 1e-6), {row['rel_error_1e-5']:.1e} "
            f"(1e-5); the differences' own spread {row['differences_rel_spread']:.1e}"
        )
        rows.append(row)
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m particlejax.bench.stiff_springs")
    p.add_argument("--sizes", type=int, nargs="+", default=[32])
    p.add_argument("--ks", type=float, default=1e5)
    p.add_argument("--seconds", type=float, default=2.0)
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--rk4-dt", type=float, default=2e-5)
    p.add_argument("--no-jelly", action="store_true")
    p.add_argument(
        "--no-mujoco",
        action="store_true",
        help="leave out MuJoCo's flex cloth (same points, masses and pins; elastic "
        "stretch, its discrete integrator at 1/60 s; run when mujoco imports)",
    )
    p.add_argument(
        "--linear-solves",
        nargs="+",
        choices=["direct", "iterative"],
        default=["direct", "iterative"],
        help="the step's linear solve: the assembled block Cholesky (the default "
        "where the couplings are known) and CG, each timed in this run",
    )
    p.add_argument("--newton-steps", type=int, nargs="+", default=[1])
    p.add_argument(
        "--gradients",
        action="store_true",
        help="instead of the rollouts against RK4: value-and-grad of a loss over "
        "each cloth's rollout against the forward rollout and central differences",
    )
    p.add_argument(
        "--sensitivity",
        action="store_true",
        help="instead: the growth of the motion's derivative along the gradient "
        "cases' parameter direction, frame by frame, for RK4 at --rk4-dt and the "
        "linearly implicit step (forward-mode tangents)",
    )
    p.add_argument("--out", default="bench-results")
    args = p.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    import particlejax as pj

    rows = []
    common = dict(
        repeats=args.repeats,
        linear_solves=args.linear_solves,
        newton_steps=args.newton_steps,
    )
    for n in args.sizes:
        scene, s0 = pj.scenes.cloth(n, n, links="springs", ks=args.ks)
        name = f"spring cloth {n}x{n} ks={args.ks:g}"
        if args.gradients:
            rows += gradient_case(name, scene, s0, args.seconds, **common)
            continue
        if args.sensitivity:
            rows += sensitivity_case(
                name,
                scene,
                s0,
                args.seconds,
                rk4_dt=args.rk4_dt,
                newton_steps=args.newton_steps,
            )
            continue
        rows += case(name, scene, s0, args.seconds, rk4_dt=args.rk4_dt, **common)
        if not args.no_mujoco:
            from .large_steps import mujoco_flex

            flex = mujoco_flex(n, args.seconds)  # None without mujoco
            if flex is not None:
                rows.append({"scene": name, **flex})
    if not (args.no_jelly or args.gradients or args.sensitivity):
        scene, s0 = pj.scenes.jelly()
        rows += case("jelly 4x4", scene, s0, 3.0, rk4_dt=1e-4, **common)
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "stiff_springs.json"), "w") as f:
        json.dump({"load": os.getloadavg(), "rows": rows}, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
