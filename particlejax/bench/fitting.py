"""`python -m particlejax.bench.fitting`: the fitting methods on the same fits.

For each case (the rod lengths of an n-link chain from its noisy motion, every
length 40% off at the start) it runs `pj.fit` with Levenberg-Marquardt (forward-mode
Jacobian), L-BFGS (reverse-mode gradient) and L-BFGS (forward-mode gradient), each
twice: the first call compiles, the second is the fit's own time. It prints the
iterations, the stop reason, both times and the median relative error of the
fitted lengths; with --json PATH it writes them too.
"""

from __future__ import annotations

import argparse
import json
import os
import time

METHODS = (
    ("levenberg-marquardt", "forward"),
    ("lbfgs", "reverse"),
    ("lbfgs", "forward"),
)


def chain_case(links: int, seconds: float = 1.0, sigma: float = 1e-3, seed: int = 0):
    """(guess, observed, start, lengths): a chain of `links` rods, each its own
    length in [0.8, 1.2] / links, released straight out, observed every 0.02 s
    with noise sigma; the guess has every length 40% off."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp
    import numpy as np

    import particlejax as pj

    rng = np.random.default_rng(seed)
    lengths = rng.uniform(0.8, 1.2, links) / links
    chain, _ = pj.scenes.chain(links, length=1.0 / links)
    truth = eqx.tree_at(lambda s: s.constraints[0].length, chain, jnp.asarray(lengths))
    rods = jnp.stack([lengths, 0 * lengths], -1)
    q0 = jnp.concatenate([jnp.zeros((1, 2)), jnp.cumsum(rods, 0)])
    start = pj.State(q0, jnp.zeros_like(q0))
    clean = pj.simulate(truth, start, seconds, 1e-3, save_every=20)
    noise = sigma * jax.random.normal(jax.random.PRNGKey(seed + 1), clean.q.shape)
    noisy = (clean.q + noise).at[:, 0].set(clean.q[:, 0])
    observed = pj.Trajectory(clean.t, noisy, jnp.full_like(noisy, jnp.nan))
    off = lengths * rng.choice([0.6, 1.4], links)
    guess = eqx.tree_at(lambda s: s.constraints[0].length, chain, jnp.asarray(off))
    return guess, observed, start, lengths


def run(links: int, steps: int) -> list[dict]:
    import numpy as np

    import particlejax as pj

    guess, observed, start, lengths = chain_case(links)
    rows = []
    for method, jacobian in METHODS:
        times = []
        for _ in range(2):
            t = time.perf_counter()
            result = pj.fit(
                guess,
                observed,
                lambda s: s.constraints[0].length,
                state0=start,
                dt=1e-3,
                steps=steps,
                method=method,
                jacobian=jacobian,
                progress=False,
            )
            times.append(time.perf_counter() - t)
        fitted = np.asarray(result.scene.constraints[0].length)
        err = np.abs(fitted - lengths) / lengths
        rows.append(
            {
                "case": f"chain({links}) lengths",
                "method": result.method,
                "jacobian": result.jacobian,
                "iterations": result.steps,
                "reason": result.reason,
                "first_s": round(times[0], 2),
                "again_s": round(times[1], 2),
                "median_rel_error": float(np.median(err)),
                "loss": float(result.history.min()),
            }
        )
        print(
            f"{rows[-1]['case']:18s} {method:>20s} {jacobian:>8s} "
            f"{result.steps:4d} it ({result.reason:5s}) first {times[0]:7.1f} s, "
            f"again {times[1]:7.1f} s, median error {np.median(err):.2e}",
            flush=True,
        )
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m particlejax.bench.fitting")
    parser.add_argument("--links", type=int, nargs="+", default=[4, 16])
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--json", default=None, help="write the rows here")
    args = parser.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    print(f"load {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores", flush=True)
    rows = [row for links in args.links for row in run(links, args.steps)]
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
