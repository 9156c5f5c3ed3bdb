"""A spring network without constraints against jax-md, in one process.

    python -m particlejax.bench.spring_network [--size 100] [--steps 200]
        [--repeats 5] [--dtype float64|float32] [--out FILE]

The scene: a size x size grid of unit masses in 3D (spacing 1 / (size - 1)), its
2 size (size - 1) structural springs (ks = 100, rest = the spacing; 19,800 springs
at size 100), no damping, no gravity, no constraints, every particle displaced by
a seeded random 1% of the spacing so every spring works. Both step it with dt = 1e-4
for `steps` steps and one saved state at the end:

- particlejax: `pj.simulate(..., solver=diffrax.SemiImplicitEuler())` (kick then
  drift: one force evaluation a step), jitted once;
- jax-md (optional, skipped with a note when it does not import): its own
  velocity-Verlet `simulate.nve` with `energy.simple_spring_bond` (U = ks/2
  (r - rest)^2, the same energy) on `space.free()`, stepped by `lax.fori_loop`
  (one force evaluation a step: Verlet keeps the last one).

Reported: the median wall time per step after compilation (repeats alternate the
two), the compile time of each, and the largest difference of the final positions
(the two methods differ at O(dt^2): a check that both step the same network). jax-md
needs `pip install jax-md` (a heavy tree: flax, pymatgen, ...; the `jaxmd` extra).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

KS, DT = 100.0, 1e-4


def network(size: int, seed: int = 0):
    """(q (n, 3), i (s,), j (s,), rest (s,)) of the grid, n = size^2."""
    h = 1.0 / (size - 1)
    r, c = np.meshgrid(np.arange(size), np.arange(size), indexing="ij")
    index = r * size + c
    q = np.stack([c * h, r * h, np.zeros_like(r, dtype=float)], -1).reshape(-1, 3)
    q = q + 0.01 * h * np.random.default_rng(seed).standard_normal(q.shape)
    i = np.concatenate([index[:, :-1].ravel(), index[:-1, :].ravel()])
    j = np.concatenate([index[:, 1:].ravel(), index[1:, :].ravel()])
    return q, i, j, np.full(i.shape, h)


def particlejax_run(size, steps, dtype):
    """(run: () -> final q (n, 3), compile seconds)."""
    import diffrax
    import jax
    import jax.numpy as jnp

    import particlejax as pj

    q, i, j, rest = network(size)
    scene = pj.Scene(
        jnp.ones(len(q), dtype),
        [pj.Springs(i, j, jnp.asarray(rest, dtype), jnp.asarray(KS, dtype))],
    )
    state0 = pj.State(jnp.asarray(q, dtype))
    solver = diffrax.SemiImplicitEuler()

    def run():
        traj = pj.simulate(
            scene, state0, steps * DT, DT, solver=solver, save_every=steps
        )
        return jax.block_until_ready(traj.q[-1])

    start = time.perf_counter()
    run()
    return run, time.perf_counter() - start


def jax_md_run(size, steps, dtype):
    """(run, compile seconds), or None when jax-md does not import."""
    try:
        from jax_md import energy, simulate, space
    except ImportError:
        return None
    import jax
    import jax.numpy as jnp

    q, i, j, rest = network(size)
    displacement, shift = space.free()
    bonds = jnp.stack([jnp.asarray(i), jnp.asarray(j)], 1)
    energy_fn = energy.simple_spring_bond(
        displacement,
        bonds,
        length=jnp.asarray(rest, dtype),
        epsilon=jnp.asarray(KS, dtype),
    )
    init, apply = simulate.nve(energy_fn, shift, dt=DT)
    R = jnp.asarray(q, dtype)
    mass = jnp.ones((len(q), 1), dtype)

    @jax.jit
    def rollout(R):
        state = init(jax.random.PRNGKey(0), R, mass=mass, kT=0.0)
        state = state.set(momentum=jnp.zeros_like(R))  # at rest, as particlejax
        state = jax.lax.fori_loop(0, steps, lambda _, s: apply(s), state)
        return state.position

    def run():
        return jax.block_until_ready(rollout(R))

    start = time.perf_counter()
    run()
    return run, time.perf_counter() - start


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m particlejax.bench.spring_network",
        description=__doc__.splitlines()[0],
    )
    parser.add_argument("--size", type=int, default=100)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--dtype", choices=["float64", "float32"], default="float64")
    parser.add_argument("--out", default=None, help="a JSON file for the results")
    args = parser.parse_args(argv)
    if args.size < 2 or args.steps < 1 or args.repeats < 1:
        parser.error("--size must be >= 2, --steps and --repeats >= 1")
    import jax

    jax.config.update("jax_enable_x64", args.dtype == "float64")
    dtype = np.dtype(args.dtype)
    springs = 2 * args.size * (args.size - 1)
    runs = {"particlejax": particlejax_run(args.size, args.steps, dtype)}
    md = jax_md_run(args.size, args.steps, dtype)
    if md is None:
        print("jax-md does not import: its baseline is skipped (pip install jax-md)")
    else:
        runs["jax-md"] = md
    times = {name: [] for name in runs}
    finals = {}
    for _ in range(args.repeats):  # alternating, so a change of load hits both
        for name, (run, _) in runs.items():
            start = time.perf_counter()
            finals[name] = np.asarray(run())
            times[name].append((time.perf_counter() - start) / args.steps)
    result = {
        "size": args.size,
        "springs": springs,
        "steps": args.steps,
        "dt": DT,
        "dtype": args.dtype,
        "device": str(jax.devices()[0]),
    }
    print(
        f"{args.size}x{args.size} spring network, {springs:,} springs, "
        f"{args.steps} steps of dt = {DT}, {args.dtype}, {jax.devices()[0]}"
    )
    for name, (_, compile_s) in runs.items():
        us = float(np.median(times[name])) * 1e6
        result[name] = {"us_per_step": us, "compile_s": compile_s}
        print(f"  {name:12s} {us:10.1f} us/step   compile {compile_s:6.2f} s")
    if "jax-md" in runs:
        ratio = result["particlejax"]["us_per_step"] / result["jax-md"]["us_per_step"]
        gap = float(np.abs(finals["particlejax"] - finals["jax-md"]).max())
        result["ratio_to_jax_md"], result["max_position_difference"] = ratio, gap
        print(
            f"  particlejax / jax-md: {ratio:.2f}x   final positions differ {gap:.1e}"
        )
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
