"""The HTML player (pj.plot.animate) and the live view (pj.view) in a real browser:
headless Chromium driven by playwright. Without a browser these tests fail, saying
how to install one (CI installs it: .ci/run)."""

import base64
import time

import numpy as np
import pytest

import particlejax as pj
from particlejax import plot, scenes
from particlejax.bench import browser
from particlejax.integrate import _manifold_tolerance

BLUE = np.array([43, 108, 176])  # render.js's particle colour
RED = np.array([229, 62, 62])  # the cursor's and the pointer's


@pytest.fixture(scope="module")
def chrome():
    try:
        with browser.open_browser() as context:
            yield context
    except RuntimeError as e:
        pytest.fail(str(e), pytrace=False)


def test_without_a_browser_the_message_says_how_to_install_one(monkeypatch, tmp_path):
    monkeypatch.setenv("PARTICLEJAX_CHROMIUM", str(tmp_path / "none"))
    monkeypatch.setenv("PATH", str(tmp_path))
    with pytest.raises(RuntimeError, match="apt-get install -y chromium"):
        browser.chromium()


def test_the_jupyterlab_check_without_jupyterlab_says_so(monkeypatch, capsys, tmp_path):
    """particlejax.bench.jupyterlab (the live view in a real JupyterLab, run by
    hand: README) skips with a message where jupyterlab is not installed; its
    notebook copy gets the timing cells right after the live view's."""
    import sys

    import nbformat

    from particlejax.bench import jupyterlab

    monkeypatch.setitem(sys.modules, "jupyterlab", None)  # import fails
    assert jupyterlab.main([]) == 0
    assert "skipped: jupyterlab is not installed" in capsys.readouterr().out
    path, live = jupyterlab.prepare("tour", tmp_path)
    cells = nbformat.read(path, as_version=4).cells
    assert "pj.view(" in cells[live].source
    assert cells[live + 1].source == jupyterlab.TIMER
    assert all(not c.get("outputs") for c in cells)


def watch(page):
    """Console errors and uncaught exceptions of a page, as they come."""
    errors = []
    page.on("console", lambda m: m.type == "error" and errors.append(m.text))
    page.on("pageerror", lambda e: errors.append(str(e)))
    return errors


def pixels(page, selector):
    """The canvas' RGB pixels, shape (h, w, 3). (They cross from the page as
    base64 bytes: a JSON list of a million numbers takes seconds.)"""
    data, w, h = page.evaluate(
        """s => { const c = document.querySelector(s);
        const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
        let text = '';
        for (let k = 0; k < d.length; k += 0x8000)
          text += String.fromCharCode.apply(null, d.subarray(k, k + 0x8000));
        return [btoa(text), c.width, c.height]; }""",
        selector,
    )
    rgba = np.frombuffer(base64.b64decode(data), dtype=np.uint8)
    return rgba.reshape(h, w, 4)[..., :3].astype(int)


def to_pixels(geometry, q, view, width):
    """Where render.js draws points q (n, d): pj.plot.to_screen's projection, the
    projected centre in the middle, `half` to each edge."""
    p = plot.to_screen(q, view)
    c = plot.to_screen(np.asarray(geometry["center"]), view)
    scale = width / (2 * geometry["half"])
    return np.stack(
        [width / 2 + (p[:, 0] - c[0]) * scale, width / 2 - (p[:, 1] - c[1]) * scale],
        -1,
    )


def blue_at(image, xy, reach=2):
    x, y = np.round(xy).astype(int)
    patch = image[y - reach : y + reach + 1, x - reach : x + reach + 1]
    return bool(np.any(np.abs(patch - BLUE).sum(-1) < 60))


def test_the_html_player(chrome, tmp_path):
    scene, s0 = scenes.cloth(3, 3)
    # A made-up motion (the player draws whatever it is given): the free rows
    # slide down and sideways, the pinned corners stay.
    t = np.linspace(0.0, 2.0, 41)
    q = np.asarray(s0.q)[None] + t[:, None, None] * np.array([0.3, -0.4, 0.1])
    q[:, [0, 2]] = np.asarray(s0.q)[[0, 2]]
    traj = pj.Trajectory(t, q, np.zeros_like(q))
    view = (-30.0, 25.0)
    path = plot.animate(scene, traj, tmp_path / "p.html", fps=10, view=view)
    rows = plot.frame_indices(t, 10.0, 1.0, 400)
    page = chrome.new_page()
    errors = watch(page)
    page.goto(path.as_uri())
    page.wait_for_function("document.querySelector('.pj-player').pj !== undefined")
    a = pixels(page, ".pj-scene")
    page.wait_for_timeout(400)
    b = pixels(page, ".pj-scene")
    assert np.any(a != b), "the picture does not change while playing"

    page.click(".pj-play")  # pause
    assert page.evaluate("document.querySelector('.pj-player').pj.playing") is False
    a = pixels(page, ".pj-scene")
    page.wait_for_timeout(400)
    assert np.array_equal(a, pixels(page, ".pj-scene")), "it moves while paused"

    geometry = page.evaluate("document.querySelector('.pj-player').pj.geometry")
    width = page.evaluate("document.querySelector('.pj-scene').width")
    box = page.locator(".pj-scrub").bounding_box()
    cursors = []
    for fraction in (0.2, 0.9):  # scrub: click along the slider
        page.mouse.click(
            box["x"] + fraction * box["width"], box["y"] + box["height"] / 2
        )
        k = page.evaluate("document.querySelector('.pj-player').pj.frame")
        assert 0 < k < len(rows)
        image = pixels(page, ".pj-scene")
        free = [i for i in range(9) if i not in (0, 2)]
        here = to_pixels(geometry, q[rows[k]], view, width)
        assert all(blue_at(image, here[i]) for i in free), f"frame {k} not drawn"
        other = to_pixels(
            geometry, q[rows[(k + len(rows) // 2) % len(rows)]], view, width
        )
        assert not any(blue_at(image, other[i]) for i in free)
        # the curves' cursor: a red column at the frame's time
        curves = pixels(page, ".pj-curves")
        red = np.nonzero(np.abs(curves[5] - RED).sum(-1) < 60)[0]
        expected = 44 + (t[rows[k]] - t[0]) / (t[-1] - t[0]) * (curves.shape[1] - 52)
        assert red.size and abs(red.mean() - expected) < 2.0
        cursors.append(red.mean())
    assert cursors[1] > cursors[0] + 100
    assert errors == []


def test_the_live_view(chrome, tmp_path):
    """Drag a particle of a 3D cloth with the mouse, flip gravity with a slider,
    pause: each reaches the kernel-side scene, stepping in its thread."""
    scene, s0 = scenes.cloth(3, 3)
    w = pj.view(scene, s0, dt=2e-3, params={"g": lambda s: s.forces[0].g}, play=False)
    page = chrome.new_page()
    errors = watch(page)
    front = browser.Frontend(page, w)
    try:
        w.play()
        front.pump(0.5)
        assert w.frames >= 5
        geometry = page.evaluate(
            "document.querySelector('.pj-view').parentNode.pj.geometry"
        )
        width = page.evaluate("document.querySelector('.pj-scene').width")
        box = page.locator(".pj-scene").bounding_box()
        border = page.evaluate("document.querySelector('.pj-scene').clientLeft")
        origin = {"x": box["x"] + border, "y": box["y"] + border}
        i = 7  # the middle of the free edge
        page.click(".pj-play")  # pause, to press on the particle where it is drawn
        front.pump(0.3)
        assert w._core.running is False
        held = np.asarray(w.state.q[i])
        start = to_pixels(geometry, np.asarray(w.state.q), geometry["view"], width)[i]
        page.mouse.move(origin["x"] + start[0], origin["y"] + start[1])
        page.mouse.down()
        w.play()
        goal = start + np.array([60.0, -50.0])
        page.mouse.move(origin["x"] + goal[0], origin["y"] + goal[1], steps=5)
        front.pump(0.3)
        target = np.asarray(w._core.target)
        assert w._core.grabbed == i
        # the pointer's point lies in the plane through the particle facing us
        drawn = to_pixels(geometry, target[None], geometry["view"], width)[0]
        assert np.allclose(drawn, goal, atol=1.0)
        far = np.linalg.norm(held - target)  # where it was pressed
        # Frames arrive as fast as the machine allows: wait for the pull (up to
        # 20 s of wall time on a loaded machine), not for a fixed time.
        deadline = time.monotonic() + 20.0
        while True:
            front.pump(0.25)
            near = np.linalg.norm(np.asarray(w.state.q[i]) - target)
            if near < 0.1 * far or time.monotonic() > deadline:
                break
        assert far > 0.1 and near < 0.1 * far, (far, near)
        c = float(pj.violation(w.scene, w.state)[0])
        tol, _ = _manifold_tolerance(w.state.q, w.state.v)
        assert c < float(tol)
        page.mouse.up()
        front.pump(0.2)
        assert w._core.grabbed is None

        page.click(".pj-reset")
        front.pump(0.2)
        low = float(np.mean(np.asarray(w.state.q)[:, 1]))
        page.focus(".pj-param[name=g]")
        page.keyboard.press("Home")  # the slider's low end: g times -2
        front.pump(0.5)
        assert w._core.values["g"] == -2.0
        assert float(w.scene.forces[0].g[1]) == pytest.approx(2 * 9.81)
        deadline = time.monotonic() + 20.0  # it rises, as fast as frames arrive
        while float(np.mean(np.asarray(w.state.q)[:, 1])) <= low + 0.05:
            assert time.monotonic() < deadline, "the cloth did not rise"
            front.pump(0.25)

        page.click(".pj-play")  # pause
        front.pump(0.2)
        frames, t = w.frames, w.t
        front.pump(0.5)
        assert (w.frames, w.t) == (frames, t) and w._core.running is False
        assert page.inner_text(".pj-play") == "play"
        if path := __import__("os").environ.get("PARTICLEJAX_SCREENSHOT"):
            page.screenshot(path=path)
    finally:
        w.close()
    assert errors == []
