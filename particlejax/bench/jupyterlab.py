"""pj.view in a real JupyterLab: a headless JupyterLab server on a loopback port,
driven by playwright and the system's Chromium as a user would drive it.

    python -m particlejax.bench.jupyterlab [--notebook tour|constraints]
        [--screenshot FILE] [--out FILE]

It copies the notebook into a temporary folder (adding one cell after the live
view: a cell that times itself, to run while the view plays), opens it in
JupyterLab, runs the cells up to the live view with the keyboard, waits for the
widget to draw, and then:

- presses the mouse on the scene's last particle where the canvas draws it and
  drags it; the kernel's state (read through a second client of the notebook's
  own kernel, as `jupyter console --existing` does) must follow the pointer
  while max |C| stays within the scene's tolerance;
- drags the gravity slider to its low end (-2 times gravity): the running
  scene's gravity must flip and the cloth or chain rise;
- runs the timing cell while the view plays and while it is paused: other cells
  must not wait for the stepping, and the view must keep delivering frames
  while a cell runs;
- clicks pause: the kernel must stop stepping;
- (3D) drags empty space: the camera turns;
- runs the live cell again (the old view must stop stepping) and closes the
  page (the new one must stop too);
- reports the frames per second JupyterLab's page received, and takes a
  screenshot.

Needs jupyterlab in the running interpreter (the kernel is this interpreter,
importing this checkout of particlejax), playwright and Chromium
(`particlejax.bench.browser`); without jupyterlab it says so and exits 0.
Exit status 1 when a check fails.
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

try:  # jupyterlab's own dependencies, there wherever it is installed
    import jupyter_client
    import nbformat
except ImportError:
    jupyter_client = nbformat = None

ROOT = Path(__file__).resolve().parents[2]  # the checkout holding particlejax/
TIMER = (
    "# Added by particlejax.bench.jupyterlab: a cell that times itself.\n"
    "import time as _time\n"
    "_start = _time.perf_counter()\n"
    "_sum = sum(k * k for k in range(300_000))\n"
    'print(f"cell: {_time.perf_counter() - _start:.3f} s")'
)
SLEEPER = (
    "# Added by particlejax.bench.jupyterlab: a busy cell (the kernel reads no\n"
    "# widget messages until it ends).\n"
    "_time.sleep(3.0)"
)
# Run in the kernel by the second client: the view's kernel-side state as JSON.
PROBE = r"""
def _pj_probe(w):
    import json, numpy
    from particlejax.integrate import _manifold_tolerance
    c, s = w._core, w.state
    return json.dumps({
        "frames": w.frames, "t": w.t, "running": c.running,
        "grabbed": c.grabbed,
        "target": None if c.target is None else [float(x) for x in c.target],
        "q": numpy.asarray(s.q).tolist(),
        "C": float(pj.violation(w.scene, s)[0]),
        "tol": float(_manifold_tolerance(s.q, s.v)[0]),
        "values": c.values,
        "g": numpy.asarray(w.scene.forces[0].g).tolist(),
        "thread": c.thread is not None and c.thread.is_alive(),
        "clock": __import__("time").perf_counter(),
        "latency": getattr(c, "latency", None),
    })
"""


class Failed(AssertionError):
    pass


def check(ok, what, results):
    results.append({"check": what, "ok": bool(ok)})
    print(("PASS " if ok else "FAIL ") + what, flush=True)
    return bool(ok)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def prepare(notebook: str, folder: Path) -> tuple[Path, int]:
    """A copy of notebooks/NAME.ipynb in folder with the timing and busy cells
    after the live view's cell; returns (path, index of the live cell)."""
    nb = nbformat.read(ROOT / "notebooks" / f"{notebook}.ipynb", as_version=4)
    live = next(
        k
        for k, c in enumerate(nb.cells)
        if c.cell_type == "code" and "pj.view(" in c.source
    )
    nb.cells[live + 1 : live + 1] = [
        nbformat.v4.new_code_cell(TIMER),
        nbformat.v4.new_code_cell(SLEEPER),
    ]
    for c in nb.cells:
        if c.cell_type == "code":
            c.outputs, c.execution_count = [], None
    path = folder / f"{notebook}.ipynb"
    nbformat.write(nb, path)
    return path, live


def start_server(folder: Path, port: int, token: str, log) -> subprocess.Popen:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(
        [str(ROOT)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]
    )
    for key, sub in (
        ("JUPYTER_CONFIG_DIR", "config"),
        ("JUPYTER_RUNTIME_DIR", "runtime"),
        ("JUPYTERLAB_WORKSPACES_DIR", "workspaces"),
        ("JUPYTERLAB_SETTINGS_DIR", "settings"),
        ("IPYTHONDIR", "ipython"),
    ):
        env[key] = str(folder / sub)
    # No "would you like the news?" toast over the page.
    settings = folder / "settings" / "@jupyterlab" / "apputils-extension"
    settings.mkdir(parents=True, exist_ok=True)
    (settings / "notification.jupyterlab-settings").write_text('{"fetchNews": "false"}')
    command = [
        sys.executable,
        "-m",
        "jupyterlab",
        "--no-browser",
        "--ServerApp.ip=127.0.0.1",
        f"--ServerApp.port={port}",
        "--ServerApp.port_retries=0",
        f"--IdentityProvider.token={token}",
        f"--ServerApp.root_dir={folder / 'work'}",
        "--ServerApp.allow_root=True",
        "--LabApp.news_url=",
        "--LabApp.check_for_updates_class=jupyterlab.NeverCheckForUpdate",
    ]
    return subprocess.Popen(
        command, env=env, stdout=log, stderr=subprocess.STDOUT, cwd=folder / "work"
    )


def api(port, token, path):
    url = f"http://127.0.0.1:{port}{path}"
    req = urllib.request.Request(url, headers={"Authorization": f"token {token}"})
    with urllib.request.urlopen(req, timeout=5) as r:
        return json.loads(r.read())


def wait_for(predicate, seconds, what, poll=0.2):
    end = time.monotonic() + seconds
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > end:
            raise Failed(f"timed out after {seconds:.0f} s waiting for {what}")
        time.sleep(poll)


class Kernel:
    """A second client of the notebook's kernel (its connection file)."""

    def __init__(self, connection_file: Path):
        self.client = jupyter_client.BlockingKernelClient(
            connection_file=str(connection_file)
        )
        self.client.load_connection_file()
        self.client.start_channels()
        self.client.wait_for_ready(timeout=60)
        self.run(PROBE)

    def run(self, code: str, timeout: float = 120.0) -> str:
        out = []

        def hook(msg):
            if msg["msg_type"] == "stream":
                out.append(msg["content"]["text"])
            elif msg["msg_type"] == "error":
                out.append("\n".join(msg["content"]["traceback"]))

        reply = self.client.execute_interactive(
            code, timeout=timeout, output_hook=hook, store_history=False
        )
        if reply["content"]["status"] != "ok":
            raise Failed(f"the kernel failed on {code!r}: {''.join(out)}")
        return "".join(out)

    def probe(self) -> dict:
        return json.loads(self.run("print(_pj_probe(live))"))

    def close(self):
        self.client.stop_channels()


def run_cell(page, k: int, timeout: float = 300.0) -> float:
    """Run the notebook's cell k (0-based) with the keyboard (command mode,
    Ctrl+Enter) and wait for its prompt to show a number; returns the seconds
    from the key press to that."""
    cell = page.locator(".jp-Notebook .jp-Cell").nth(k)
    cell.scroll_into_view_if_needed()
    cell.locator(".jp-InputPrompt").click()  # selects it, in command mode
    prompt = cell.locator(".jp-InputPrompt")
    before = prompt.inner_text().strip()
    start = time.perf_counter()
    page.keyboard.press("Control+Enter")
    end = time.monotonic() + timeout
    while True:
        text = prompt.inner_text().strip()
        if text != before and "*" not in text and any(ch.isdigit() for ch in text):
            return time.perf_counter() - start
        if time.monotonic() > end:
            raise Failed(f"cell {k} did not finish within {timeout:.0f} s")
        page.wait_for_timeout(5)


def canvas_map(page, widget):
    """The canvas' pixel origin on the page and its CSS pixels per canvas pixel."""
    return page.evaluate(
        """el => { const c = el.querySelector('canvas.pj-scene');
        const r = c.getBoundingClientRect();
        return { x: r.left + c.clientLeft, y: r.top + c.clientTop,
                 k: c.clientWidth / c.width, width: c.width }; }""",
        widget.element_handle(),
    )


def to_page(geometry, q, view, m):
    """Where render.js draws points q (n, d) on the page (CSS pixels)."""
    import numpy as np

    from particlejax import plot

    p = plot.to_screen(np.asarray(q), view)
    c = plot.to_screen(np.asarray(geometry["center"]), view)
    scale = m["width"] / (2 * geometry["half"])
    x = m["width"] / 2 + (p[..., 0] - c[0]) * scale
    y = m["width"] / 2 - (p[..., 1] - c[1]) * scale
    return np.stack([m["x"] + m["k"] * x, m["y"] + m["k"] * y], -1)


def arrived(page, widget) -> int:
    """Frames the page has received (its pjView's count)."""
    return page.evaluate("el => el.pj.received", widget.element_handle())


def explore(page, kernel, live_cell, results, screenshot):
    import numpy as np

    cells = page.locator(".jp-Notebook .jp-Cell")
    widget = cells.nth(live_cell).locator(".pj-view").locator("xpath=..")
    widget.wait_for(timeout=60_000)
    wait_for(lambda: arrived(page, widget) > 10, 60, "the widget's first frames")
    check(True, "the live view draws in JupyterLab (frames arrive)", results)

    # Frame rate as the page counts it, over 3 s of wall time.
    n0, t0 = arrived(page, widget), time.perf_counter()
    page.wait_for_timeout(3000)
    fps = (arrived(page, widget) - n0) / (time.perf_counter() - t0)
    print(f"frames received by JupyterLab's page: {fps:.1f} / s", flush=True)
    results.append({"fps_received": round(fps, 1)})

    # -- drag the last particle ------------------------------------------------
    widget.evaluate("el => el.scrollIntoView({ block: 'center' })")
    page.wait_for_timeout(300)
    info = page.evaluate(
        "el => ({ g: el.pj.geometry, view: el.pj.view })", widget.element_handle()
    )
    geometry, view = info["g"], info["view"]
    m = canvas_map(page, widget)
    before = kernel.probe()
    i = len(before["q"]) - 1
    # Where the page drew it last (the kernel's state then), and the same point
    # by pj.plot.to_screen's projection (the canvas' mapping, checked here).
    q, start = page.evaluate(
        f"el => [Array.from(el.pj.q), el.pj.at({i})]", widget.element_handle()
    )
    ours = to_page(geometry, np.reshape(q, (len(before["q"]), -1))[i], view, m)
    start = np.asarray(start)
    check(
        np.allclose(ours, start, atol=1.0),
        f"the page draws particle {i} where pj.plot.to_screen puts it ({ours.round(1)}"
        f" against {start.round(1)})",
        results,
    )
    # The cloth swings: press where the page drew it last, as a user would, and
    # try again when it moved away between that frame and the press.
    for attempt in range(1, 9):  # noqa: B007 (reported below)
        start = np.asarray(
            page.evaluate(f"el => el.pj.at({i})", widget.element_handle())
        )
        page.mouse.move(*start)
        page.mouse.down()
        page.wait_for_timeout(200)
        got = kernel.probe()
        if got["grabbed"] == i:
            break
        page.mouse.up()
        page.wait_for_timeout(300)
    goal = start + np.array([100.0, -80.0])
    page.mouse.move(*goal, steps=8)
    page.wait_for_timeout(200)
    pressed = kernel.probe()
    check(
        pressed["grabbed"] == i,
        f"pressing on particle {i} grabs it in the kernel (grabbed = "
        f"{pressed['grabbed']}, press {attempt})",
        results,
    )
    ok = pressed["target"] is not None
    if ok:
        target = np.asarray(pressed["target"])
        drawn = to_page(geometry, target, view, m)
        check(
            np.allclose(drawn, goal, atol=1.5),
            f"the kernel's pointer is where the mouse is (drawn at {drawn.round(1)}, "
            f"mouse at {goal.round(1)})",
            results,
        )
        far = float(np.linalg.norm(np.asarray(got["q"][i]) - target))  # pressed
        end = time.monotonic() + 30
        worst = 0.0
        while True:
            page.wait_for_timeout(250)
            now = kernel.probe()
            worst = max(worst, now["C"] / now["tol"])
            near = float(np.linalg.norm(np.asarray(now["q"][i]) - target))
            if near < 0.5 * far or time.monotonic() > end:
                break
        if screenshot:  # held, the dashed line to the pointer drawn
            widget.evaluate("el => el.scrollIntoView({ block: 'center' })")
            page.screenshot(path=screenshot, clip=_clip(page, cells.nth(live_cell)))
            print(f"wrote {screenshot}", flush=True)
        # (The drag spring holds the particle short of the pointer, against its
        # weight and the cloth's pull: the gap shrinks, it does not close.)
        check(
            far > 0.2 and near < 0.5 * far,
            f"the particle follows the pointer in the kernel's state (distance "
            f"{far:.3f} -> {near:.3f})",
            results,
        )
        check(
            worst < 1.0,
            f"max |C| stays within the tolerance while dragged (at most "
            f"{worst:.2g} of it; last {now['C']:.2g} against {now['tol']:.2g})",
            results,
        )
    page.mouse.up()
    page.wait_for_timeout(300)
    check(kernel.probe()["grabbed"] is None, "releasing lets go", results)

    # -- drag empty space: the camera turns (3D) ------------------------------------
    if geometry["d"] == 3:
        corner = np.array([m["x"] + 12 * m["k"], m["y"] + 12 * m["k"]])
        page.mouse.move(*corner)
        page.mouse.down()
        page.mouse.move(*(corner + [80.0, 30.0]), steps=5)
        page.mouse.up()
        turned = page.evaluate("el => el.pj.view", widget.element_handle())
        check(
            abs(turned[0] - view[0]) > 20 and kernel.probe()["grabbed"] is None,
            f"dragging empty space turns the camera (azimuth {view[0]:.0f} -> "
            f"{turned[0]:.0f} degrees), grabbing nothing",
            results,
        )

    # -- the gravity slider to its low end (-2 times g) ---------------------------
    slider = widget.locator(".pj-param[name=gravity]")
    slider.scroll_into_view_if_needed()
    y0 = float(np.mean(np.asarray(kernel.probe()["q"])[:, 1]))
    box = slider.bounding_box()
    page.mouse.click(box["x"] + 1, box["y"] + box["height"] / 2)
    page.wait_for_timeout(500)
    after = kernel.probe()
    g = np.asarray(after["g"])
    check(
        after["values"]["gravity"] < -1.5 and g[1] > 0,
        f"the slider reaches the running scene (gravity x "
        f"{after['values']['gravity']:.3g}: g = {g.round(2).tolist()})",
        results,
    )
    try:
        wait_for(
            lambda: np.mean(np.asarray(kernel.probe()["q"])[:, 1]) > y0 + 0.05,
            30,
            "the scene to rise",
            poll=0.25,
        )
        rose = True
    except Failed:
        rose = False
    check(rose, "with gravity flipped it rises", results)
    page.mouse.click(box["x"] + box["width"] * 0.75, box["y"] + box["height"] / 2)

    # -- other cells while it plays ----------------------------------------------
    timer = live_cell + 1
    playing = [run_cell(page, timer) for _ in range(3)]
    n0, f0 = arrived(page, widget), kernel.probe()["frames"]
    busy = run_cell(page, timer + 1)  # 3 s asleep
    during = (arrived(page, widget) - n0) / busy
    stepped = kernel.probe()["frames"] - f0

    # -- pause ---------------------------------------------------------------------
    play = widget.locator(".pj-play")
    play.click()
    page.wait_for_timeout(500)
    a = kernel.probe()
    page.wait_for_timeout(1500)
    b = kernel.probe()
    check(
        not a["running"] and a["frames"] == b["frames"] and a["t"] == b["t"],
        f"pause stops the kernel's stepping (frames {a['frames']} -> "
        f"{b['frames']}; button says {play.inner_text()!r})",
        results,
    )
    paused = [run_cell(page, timer) for _ in range(3)]
    cell_text = cells.nth(timer).locator(".jp-OutputArea-output").inner_text()
    print(
        f"the timing cell, key press to its prompt: playing "
        f"{[round(x, 3) for x in playing]} s, paused {[round(x, 3) for x in paused]} s"
        f" (its own last report: {cell_text.strip()})",
        flush=True,
    )
    results.append(
        {
            "cell_s_playing": [round(x, 3) for x in playing],
            "cell_s_paused": [round(x, 3) for x in paused],
            "fps_during_busy_cell": round(during, 1),
            "frames_during_busy_cell": stepped,
        }
    )
    check(
        min(playing) < max(1.0, 3 * min(paused)),
        "another cell runs while the view plays, not waiting for the stepping "
        f"(best {min(playing):.3f} s playing, {min(paused):.3f} s paused)",
        results,
    )
    check(
        during > 0.5 * fps,
        f"the view keeps its frame rate while a cell runs ({during:.1f} frames / s "
        f"received during a 3 s cell, {stepped} stepped; {fps:.1f} / s idle)",
        results,
    )


def rerun(page, kernel, live_cell, results):
    """Run the live cell again: the old view's output is replaced, and its thread
    must stop stepping (nobody draws it) while the new one plays."""
    play = page.locator(".pj-play")
    if play.inner_text() == "play":
        play.click()
    wait_for(lambda: kernel.probe()["running"], 10, "the view to play")
    kernel.run("_pj_old = live")
    run_cell(page, live_cell)
    widget = page.locator(".jp-Notebook .jp-Cell").nth(live_cell).locator(".pj-view")
    widget.wait_for(timeout=60_000)
    time.sleep(2.0)
    code = (
        "import time as _t; _a = (_pj_old.frames, live.frames); _t.sleep(3.0); "
        "print(_pj_old.frames - _a[0], live.frames - _a[1])"
    )
    old, new = (int(x) for x in kernel.run(code).split())
    check(
        old == 0 and new > 10,
        f"running the live cell again: the old view stops stepping ({old} frames in "
        f"3 s), the new one plays ({new})",
        results,
    )


def leave(page, kernel, results):
    """Play, then close the page: with nobody watching, the kernel must stop
    stepping (after the frames it may have in flight)."""
    play = page.locator(".pj-play")
    if play.inner_text() == "play":
        play.click()
    page.wait_for_timeout(1000)
    playing = kernel.probe()
    page.goto("about:blank")
    time.sleep(2.0)
    a = kernel.probe()
    time.sleep(3.0)
    b = kernel.probe()
    rate = (b["frames"] - a["frames"]) / (b["clock"] - a["clock"])
    check(
        playing["running"] and rate < 0.5,
        f"with the page closed the kernel stops stepping ({rate:.1f} frames / s "
        f"3 s after; running = {b['running']})",
        results,
    )


def _clip(page, cell):
    """The region of the page from the cell's code to the bottom of its widget,
    with JupyterLab's bars above it."""
    return page.evaluate(
        """c => { const a = c.getBoundingClientRect();
        const w = c.querySelector('.pj-view').getBoundingClientRect();
        const top = Math.max(0, a.top - 4);
        return { x: Math.max(0, a.left - 4), y: top, width: a.width + 8,
                 height: w.bottom + 8 - top }; }""",
        cell.element_handle(),
    )


def main(argv=None, prog="python -m particlejax.bench.jupyterlab") -> int:
    parser = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0])
    parser.add_argument("--notebook", default="tour", choices=["tour", "constraints"])
    parser.add_argument(
        "--screenshot", default=None, help="a PNG of the live cell, dragged"
    )
    parser.add_argument("--out", default=None, help="the checks as JSON")
    parser.add_argument(
        "--keep", action="store_true", help="keep the temporary folder (its log)"
    )
    args = parser.parse_args(argv)
    try:
        import jupyterlab  # noqa: F401
    except ImportError:
        jupyterlab = None
    if jupyterlab is None or jupyter_client is None or nbformat is None:
        print(
            "skipped: jupyterlab is not installed in this interpreter "
            f"({sys.executable}); in a separate environment: python -m venv ENV && "
            "ENV/bin/pip install -e '.[test]' jupyterlab, then ENV/bin/python -m "
            "particlejax.bench.jupyterlab"
        )
        return 0
    from particlejax.bench.browser import open_browser

    folder = Path(tempfile.mkdtemp(prefix="pj-lab-"))
    (folder / "work").mkdir()
    path, live_cell = prepare(args.notebook, folder / "work")
    port, token = free_port(), secrets.token_hex(16)
    log = open(folder / "server.log", "w")
    server = start_server(folder, port, token, log)
    results: list = []
    kernel = None
    try:
        wait_for(
            lambda: _alive(server) and _status(port, token), 120, "JupyterLab to start"
        )
        with open_browser() as context:
            page = context.new_page()
            page.set_viewport_size({"width": 1100, "height": 1000})
            errors = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(f"http://127.0.0.1:{port}/lab/tree/{path.name}?token={token}")
            page.locator(".jp-Notebook .jp-Cell").first.wait_for(timeout=120_000)
            sessions = wait_for(
                lambda: [
                    s
                    for s in api(port, token, "/api/sessions")
                    if s["kernel"]["execution_state"] == "idle"
                ],
                120,
                "the notebook's kernel",
            )
            kernel_id = sessions[0]["kernel"]["id"]
            code = [
                k
                for k in range(live_cell + 1)
                if "jp-CodeCell"
                in (page.locator(".jp-Notebook .jp-Cell").nth(k).get_attribute("class"))
            ]
            for k in code:
                took = run_cell(page, k)
                print(f"ran cell {k} in {took:.1f} s", flush=True)
            kernel = Kernel(folder / "runtime" / f"kernel-{kernel_id}.json")
            explore(page, kernel, live_cell, results, args.screenshot)
            check(not errors, f"no uncaught errors in the page ({errors[:3]})", results)
            rerun(page, kernel, live_cell, results)
            leave(page, kernel, results)
    except Failed as e:
        check(False, str(e), results)
    finally:
        if kernel is not None:
            kernel.close()
        server.terminate()
        try:
            server.wait(timeout=20)
        except subprocess.TimeoutExpired:
            server.kill()
        log.close()
        if args.keep:
            print(f"kept {folder}")
        else:
            shutil.rmtree(folder, ignore_errors=True)
    if args.out:
        Path(args.out).write_text(json.dumps(results, indent=1))
    failed = [r["check"] for r in results if r.get("ok") is False]
    print(f"{len(failed)} failed" if failed else "all checks passed", flush=True)
    return 1 if failed else 0


def _alive(server):
    if server.poll() is not None:
        raise Failed(f"the JupyterLab server exited ({server.returncode})")
    return True


def _status(port, token):
    try:
        return api(port, token, "/api/status")
    except OSError:
        return None


if __name__ == "__main__":
    sys.exit(main())
