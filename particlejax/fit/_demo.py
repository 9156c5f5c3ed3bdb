"""`particlejax fit`: a small demonstration of `pj.fit` on a damped spring."""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence

import jax
import jax.numpy as jnp

from ..integrate import simulate
from ..state import Trajectory
from ._api import fit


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

    from ..scenes import spring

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
