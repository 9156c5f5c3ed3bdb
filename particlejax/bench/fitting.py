"""`python -m particlejax.bench.fitting`: the fitting methods on the same fits.

For each chain case (the rod lengths of an n-link chain from its noisy motion,
every length 40% off at the start) it runs `pj.fit` with Levenberg-Marquardt
(forward-mode Jacobian), L-BFGS (reverse-mode gradient) and L-BFGS (forward-mode
gradient), each twice: the first call compiles, the second is the fit's own time.
For each cloth case (`--cloth N`: every structural spring constant of an N x N
spring cloth, from noisy positions; see `cloth_case`) it runs the default fit
(L-BFGS, reverse mode, preconditioned) once and reports the time per iteration and
the iterations: to the stop test (rtol or gtol) and to a median relative error of
1% in the fitted constants. It prints the iterations, the stop reason, the times
and the median relative error; with --json PATH it writes them too.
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


def cloth_case(
    n: int,
    *,
    ks: float = 20.0,
    stretch: float = 1.12,
    seconds: float = 1.0,
    dt: float = 2e-3,
    frame: float = 2e-3,
    sigma: float = 1e-3,
    spread: float = 0.3,
    gravity: float = 0.0,
    corners: int = 4,
    seed: int = 0,
):
    """(guess, observed, start, ks_true, options): every structural spring of an
    n x n spring cloth (`pj.scenes.cloth(n, n, links="springs")`, width 1, mass 1,
    no gravity) its own constant, ks (1 +- spread) uniformly at random, 2 n (n - 1)
    of them in one leaf (`scene.forces[1].ks`; the shear springs, `forces[2]`, keep
    ks). The four corners (or with corners=2 the first row's two) are held
    (infinite mass) and the cloth is released at rest stretched by `stretch` about
    its centre, so every spring starts strained and the cloth rings as it
    contracts; gravity (m/s^2, along -y) is off by default. Observed every `frame`
    s for `seconds` with Gaussian noise sigma (of the cloth's size, 1) on every
    coordinate; rolled out by diffrax.SemiImplicitEuler at dt (options: what
    `pj.fit` needs to roll out the same way: dt and solver). The guess has every
    structural constant equal to the truth's mean."""
    import diffrax
    import jax
    import jax.numpy as jnp
    import numpy as np

    import particlejax as pj

    cloth, state = pj.scenes.cloth(n, n, links="springs", bend=0.0, ks=ks, g=gravity)
    gravity, springs = cloth.forces
    s = 2 * n * (n - 1)  # structural springs come first (pj.scenes.grid_edges)
    corners = jnp.asarray([0, n - 1, n * n - n, n * n - 1][:corners])
    mass = cloth.mass.at[corners].set(jnp.inf)

    def scene(k):
        structural = pj.Springs(springs.i[:s], springs.j[:s], springs.rest[:s], k)
        shear = pj.Springs(springs.i[s:], springs.j[s:], springs.rest[s:], ks)
        return pj.Scene(mass, [gravity, structural, shear])

    rng = np.random.default_rng(seed)
    ks_true = ks * rng.uniform(1 - spread, 1 + spread, s)
    centre = state.q.mean(axis=0)
    start = pj.State(centre + stretch * (state.q - centre), state.v)
    options = {"dt": dt, "solver": diffrax.SemiImplicitEuler()}
    every = round(frame / dt)
    clean = pj.simulate(
        scene(jnp.asarray(ks_true)),
        start,
        seconds,
        dt,
        save_every=every,
        solver=options["solver"],
    )
    noise = sigma * jax.random.normal(jax.random.PRNGKey(seed + 1), clean.q.shape)
    noisy = clean.q + noise.astype(clean.q.dtype)
    observed = pj.Trajectory(clean.t, noisy, jnp.full_like(noisy, jnp.nan))
    guess = scene(jnp.full(s, ks_true.mean()))
    return guess, observed, start, ks_true, options


def run_cloth(n: int, steps: int) -> list[dict]:
    """The default fit of `cloth_case(n)`: one run (it compiles on the way; the
    time per iteration is taken after the first)."""
    import numpy as np

    import particlejax as pj

    guess, observed, start, ks_true, options = cloth_case(n)
    errors, stamps = [], []

    def record(k, scene, loss):
        fitted = np.asarray(scene.forces[1].ks)
        errors.append(float(np.median(np.abs(fitted - ks_true) / ks_true)))
        stamps.append(time.perf_counter())

    t = time.perf_counter()
    cpu = time.process_time()
    result = pj.fit(
        guess,
        observed,
        lambda s: s.forces[1].ks,
        state0=start,
        steps=steps,
        progress=False,
        callback=record,
        **options,
    )
    wall, cpu = time.perf_counter() - t, time.process_time() - cpu
    per_iteration = (stamps[-1] - stamps[0]) / max(len(stamps) - 1, 1)
    fitted = np.asarray(result.scene.forces[1].ks)
    err = np.abs(fitted - ks_true) / ks_true
    to_1pct = next((k for k, e in enumerate(errors) if e <= 0.01), None)
    row = {
        "case": f"cloth({n}x{n}) {ks_true.size} ks",
        "method": result.method,
        "jacobian": result.jacobian,
        "preconditioned": result.preconditioned,
        "iterations": result.steps,
        "iterations_to_1pct": to_1pct,
        "reason": result.reason,
        "first_s": round(stamps[0] - t, 2),
        "per_iteration_s": round(per_iteration, 3),
        "wall_s": round(wall, 1),
        "cpu_s": round(cpu, 1),
        "median_rel_error": float(np.median(err)),
        "p90_rel_error": float(np.percentile(err, 90)),
        "loss": float(result.history.min()),
    }
    print(
        f"{row['case']:18s} {result.method:>20s} {result.jacobian:>8s} "
        f"{result.steps:4d} it ({result.reason:5s}; 1% at {to_1pct}), first "
        f"{row['first_s']:.1f} s, {per_iteration:.2f} s/it, {wall:.0f} s wall, "
        f"{cpu:.0f} s CPU, median error {row['median_rel_error']:.2e}",
        flush=True,
    )
    return [row]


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
    parser.add_argument("--links", type=int, nargs="*", default=[4, 16])
    parser.add_argument("--cloth", type=int, nargs="*", default=[32])
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--cloth-steps", type=int, default=300)
    parser.add_argument("--json", default=None, help="write the rows here")
    args = parser.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    print(f"load {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores", flush=True)
    rows = [row for links in args.links for row in run(links, args.steps)]
    rows += [row for n in args.cloth for row in run_cloth(n, args.cloth_steps)]
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
