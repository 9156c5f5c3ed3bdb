"""What a short `pj.simulate` call costs beyond its steps, in one process.

    python -m particlejax.bench.call_overhead [--repeats 50] [--out FILE]

Two short rollouts, each called as a notebook or a sweep calls it, timed after the
first call (medians, ms per call):

- `chain8`: `pj.scenes.chain(8)`, RK4, 10 steps of 1e-3;
- `springs10`: a 10x10 spring network (bench.spring_network's, 180 springs),
  `diffrax.SemiImplicitEuler()`, 20 steps of 1e-4.

Columns: `same objects` (the same scene and state each call: their checks are
remembered, `particlejax.caches.once_per`); `new state` (a new State object each
call: the start-state checks run again); `rollout only` (the compiled rollout
called directly with the call's resolved arguments: the floor a call cannot go
below); and, for the spring network when jax-md imports, jax-md's own jitted
20-step `simulate.nve` loop in the same process.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def _median_ms(call, repeats: int) -> float:
    import jax

    jax.block_until_ready(call())
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(call())
        times.append(time.perf_counter() - start)
    return float(np.median(times)) * 1e3


def _cases():
    import diffrax
    import jax.numpy as jnp

    import particlejax as pj

    from .spring_network import DT, KS, network

    chain, chain0 = pj.scenes.chain(8)
    q, i, j, rest = network(10)
    springs = pj.Scene(jnp.ones(len(q)), [pj.Springs(i, j, rest, KS)])
    springs0 = pj.State(jnp.asarray(q))
    return {
        "chain8": (chain, chain0, 10e-3, 1e-3, {}),
        "springs10": (
            springs,
            springs0,
            20 * DT,
            DT,
            {"solver": diffrax.SemiImplicitEuler(), "save_every": 20},
        ),
    }


def _rollout_only(scene, state0, t1, dt, options):
    """The compiled rollout of this call, with its plan made once."""
    import diffrax

    from particlejax import integrate

    plan = integrate._plan(scene, state0, 0.0, t1, dt, **options)
    args = (
        plan.scene,
        plan.state0,
        *plan.times,
        plan.solver,
        plan.controller,
        plan.save_every,
        plan.n_save,
        plan.max_steps,
        None,
        diffrax.NoProgressMeter(),
        {},
    )
    return lambda: integrate._rollout(*args).q


def _jax_md(steps: int):
    try:
        from jax_md import energy, simulate, space
    except ImportError:
        return None
    import jax
    import jax.numpy as jnp

    from .spring_network import DT, KS, network

    q, i, j, rest = network(10)
    displacement, shift = space.free()
    energy_fn = energy.simple_spring_bond(
        displacement, jnp.stack([jnp.asarray(i), jnp.asarray(j)], 1),
        length=jnp.asarray(rest), epsilon=KS,
    )  # fmt: skip
    init, apply = simulate.nve(energy_fn, shift, dt=DT)

    @jax.jit
    def rollout(R):
        state = init(jax.random.PRNGKey(0), R, mass=1.0, kT=0.0)
        state = state.set(momentum=jnp.zeros_like(R))
        return jax.lax.fori_loop(0, steps, lambda _, s: apply(s), state).position

    R = jnp.asarray(q)
    return lambda: rollout(R)


def _row(pj, scene, state0, t1, dt, options, repeats) -> dict:
    same = lambda: pj.simulate(scene, state0, t1, dt, **options).q
    fresh = lambda: (
        pj.simulate(scene, pj.State(state0.q + 0, state0.v + 0), t1, dt, **options).q
    )
    return {
        "same_objects_ms": _median_ms(same, repeats),
        "new_state_ms": _median_ms(fresh, repeats),
        "rollout_only_ms": _median_ms(
            _rollout_only(scene, state0, t1, dt, options), repeats
        ),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m particlejax.bench.call_overhead",
        description=__doc__.splitlines()[0],
    )
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--out", default=None, help="a JSON file for the results")
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error("--repeats must be >= 1")
    import os

    import jax

    jax.config.update("jax_enable_x64", True)
    import particlejax as pj

    load = os.getloadavg()[0]
    print(f"call overhead: ms per pj.simulate call, float64, load average {load:.1f}")
    result = {"load": load, "device": str(jax.devices()[0])}
    for name, case in _cases().items():
        row = _row(pj, *case, args.repeats)
        if name == "springs10":
            md = _jax_md(20)
            if md is None:
                print("  jax-md does not import: its baseline is skipped")
            else:
                row["jax_md_ms"] = _median_ms(md, args.repeats)
        result[name] = row
        cells = "  ".join(f"{k[:-3]} {v:7.3f}" for k, v in row.items())
        print(f"  {name:10s} {cells}")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
