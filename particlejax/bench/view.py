"""The live view's frame rate: frames per second that `pj.view` delivers to a
browser (headless Chromium, `particlejax.bench.browser`), and where the time of
a frame goes.

    python -m particlejax.bench.view [--seconds S] [--only NAME ...] [--out FILE]
    python -m particlejax.bench.view --screenshot docs/view.png   # the README's

For each case (a scene, its step dt and solver) it opens a view at 30 frames a
second of real time (speed 1: each frame advances 1/30 s of simulated time),
plays it for S seconds and counts the frames the page acknowledged (float64
unless --float32); separately
it times the kernel's frame (the compiled call of round(1 / (30 dt)) steps) in
the calling thread. A case the machine cannot keep up with delivers fewer than
30 frames a second and its simulated time runs slower than real time.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

FPS = 30.0


def cases():
    """name -> (make the scene, dt, make the solver)."""
    import particlejax as pj

    def fast(size):  # a rod strain of 5e-4, as particlejax.bench.large_steps
        return lambda: pj.FastProjection(tol=5e-4 / (size - 1), max_iters=200)

    return {
        "chain8-rk4": (lambda: pj.scenes.chain(8), 1e-3, pj.RK4),
        "cloth10-rk4": (lambda: pj.scenes.cloth(10, 10), 2e-3, pj.RK4),
        "cloth10-fastproj": (lambda: pj.scenes.cloth(10, 10), 1 / 60, fast(10)),
        "cloth32-rk4": (lambda: pj.scenes.cloth(32, 32), 1e-3, pj.RK4),
        "cloth32-fastproj": (lambda: pj.scenes.cloth(32, 32), 1 / 60, fast(32)),
    }


def measure(name, make, dt, make_solver, seconds, context):
    import particlejax as pj
    from particlejax.bench.browser import Frontend

    scene, state0 = make()
    solver = make_solver()
    start = time.perf_counter()
    w = pj.view(scene, state0, dt=dt, solver=solver, fps=FPS, play=False)
    first = time.perf_counter() - start  # compiling and the first frame
    try:
        count, t = 0, time.perf_counter()
        while count < 3 or (time.perf_counter() - t < 2.0 and count < 30):
            w.step(1)
            count += 1
        compute = (time.perf_counter() - t) / count
        w.reset()
        page = context.new_page()
        front = Frontend(page, w)
        w.play()
        front.pump(1.0)  # settle
        frames, t0, wall = w.frames, w.t, time.perf_counter()
        front.pump(seconds)
        wall = time.perf_counter() - wall
        delivered = (w.frames - frames) / wall
        simulated = (w.t - t0) / wall
        status = w.status
        latency = w._core.latency
        page.close()
    finally:
        w.close()
    n = int(state0.q.shape[0])
    return {
        "case": name,
        "particles": n,
        "solver": type(solver).__name__,
        "dt": dt,
        "steps_per_frame": w._core.steps,
        "first_frame_s": round(first, 2),
        "frame_compute_ms": round(1e3 * compute, 2),
        "fps_delivered": round(delivered, 1),
        "simulated_per_wall_s": round(simulated, 3),
        "ack_ms": None if latency is None else round(1e3 * latency, 1),
        "status": status,
    }


def screenshot(path: str, seconds: float = 1.0) -> None:
    """A PNG of the live view of a 10x10 rod cloth with its free corner held by the
    mouse and pulled aside (the README's picture): the browser and front end of
    the tests."""
    import numpy as np

    import particlejax as pj
    from particlejax import plot
    from particlejax.bench.browser import Frontend, open_browser

    scene, state0 = pj.scenes.cloth(10, 10)
    w = pj.view(
        scene,
        state0,
        dt=1e-3,
        params={"gravity": lambda s: s.forces[0].g},
        play=False,
    )
    try:
        with open_browser() as context:
            page = context.new_page()
            front = Frontend(page, w)

            def until(t, wall=60.0):  # in simulated time: the machine may lag
                end = time.perf_counter() + wall
                while w.t < t and not w.status and time.perf_counter() < end:
                    front.pump(0.1)
                if w.status or w.t < t:
                    raise RuntimeError(f"the view stopped at t = {w.t}: {w.status}")

            w.play()
            until(1.5)  # let it fall
            page.click(".pj-play")
            front.pump(0.3)
            g = w.geometry
            box = page.locator(".pj-scene").bounding_box()
            i = 99  # the corner opposite the pins' row
            p = plot.to_screen(np.asarray(w.state.q[i]), g["view"])
            c = plot.to_screen(np.asarray(g["center"]), g["view"])
            scale = w.width / (2 * g["half"])
            x = box["x"] + 1 + w.width / 2 + (p[0] - c[0]) * scale
            y = box["y"] + 1 + w.width / 2 - (p[1] - c[1]) * scale
            page.mouse.move(x, y)
            page.mouse.down()
            w.play()
            page.mouse.move(x + 60, y - 30, steps=8)
            until(w.t + seconds)
            page.screenshot(
                path=path, clip={"x": 0, "y": 0, "width": 500, "height": 560}
            )
            page.mouse.up()
    finally:
        w.close()


def main(argv=None, prog="python -m particlejax.bench.view") -> int:
    parser = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--only", nargs="*", default=None, help="case names")
    parser.add_argument("--out", default=None, help="write the rows as JSON here")
    parser.add_argument(
        "--screenshot", default=None, help="write the README's picture (a PNG) only"
    )
    parser.add_argument(
        "--float32", action="store_true", help="JAX's default dtype (else float64)"
    )
    args = parser.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", not args.float32)
    from particlejax.bench.browser import open_browser

    if args.screenshot:
        screenshot(args.screenshot)
        return 0
    table = cases()
    chosen = args.only or list(table)
    unknown = [c for c in chosen if c not in table]
    if unknown:
        parser.error(f"--only: unknown case(s) {unknown}; choose from {list(table)}")
    rows = []
    with open_browser() as context:
        for name in chosen:
            make, dt, solver = table[name]
            try:
                row = measure(name, make, dt, solver, args.seconds, context)
            except FloatingPointError as e:  # the step failed: say so, go on
                row = {"case": name, "dt": dt, "status": str(e)}
            row["load"] = round(os.getloadavg()[0], 1)  # the 1-minute load
            rows.append(row)
            print(json.dumps(row), flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(rows, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
