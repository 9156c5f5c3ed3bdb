"""pj.view's kernel side without a browser: its checks, the drag spring, the
sliders, reset, a blow-up, and that none of them recompiles. (The browser drives
it in tests/test_browser.py.)"""

import importlib

import jax.numpy as jnp
import numpy as np
import pytest

import particlejax as pj
from particlejax import scenes

view_module = importlib.import_module("particlejax.view")  # pj.view: the function


@pytest.fixture(scope="module")
def chain():
    return scenes.chain(3)


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"dt": 0.0}, ValueError, "dt"),
        ({"fps": -1.0}, ValueError, "fps"),
        ({"drag_ks": -1.0}, ValueError, "drag_ks"),
        ({"solver": "rk4"}, TypeError, "solver"),
        ({"params": {"g": 3.0}}, ValueError, r"params\['g'\]"),
        ({"params": {"m": lambda s: s.forces}}, ValueError, r"params\['m'\]: must"),
        (
            {"params": {"g": (lambda s: s.forces[0].g, 2.0, 1.0)}},
            ValueError,
            "low < high",
        ),
    ],
)
def test_bad_arguments_are_refused_by_name(chain, kwargs, error, match):
    scene, s0 = chain
    with pytest.raises(error, match=match):
        pj.view(scene, s0, play=False, **kwargs)


def test_the_kernel_side_drag_sliders_and_reset(chain):
    scene, s0 = chain
    w = pj.view(
        scene,
        s0,
        dt=1e-3,
        params={"g": lambda s: s.forces[0].g, "ks": lambda s: s.feedback.ks},
        play=False,
    )
    try:
        assert w.frames == 1 and w._core.steps == 33
        assert w.t == pytest.approx(0.033)
        with pytest.raises(ValueError, match="not a movable"):
            w.grab(0, [0.0, 0.0])  # the pivot
        with pytest.raises(ValueError, match="name: 'G' is not a parameter"):
            w.set("G", 1.0)
        # The frame's compiled programs (one per scene structure and solver).
        programs = view_module._advance._cached._cache_size()
        # Drag the end of the chain to a point it can reach, above the pivot's level.
        target = np.array([1.5, 1.0])
        w.grab(3, target)
        w.step(45)  # 1.5 s
        end = np.asarray(w.state.q[3])
        # a spring of DRAG_HZ holds its weight g / w^2 below the pointer
        sag = 9.81 / (2 * np.pi * view_module.DRAG_HZ) ** 2
        assert np.linalg.norm(end - target) < 1.5 * sag
        c = float(pj.violation(w.scene, w.state)[0])
        assert c < 1e-6
        w.release()
        # A slider: gravity times -1 points up, and the chain rises.
        w.set("g", -1.0)
        np.testing.assert_allclose(np.asarray(w.scene.forces[0].g), [0.0, 9.81])
        w.set("ks", 500.0)
        assert float(w.scene.feedback.ks) == 500.0
        w.reset()
        assert w.t == 0.0
        w.step(30)
        assert float(jnp.mean(w.state.q[1:, 1])) > float(jnp.mean(s0.q[1:, 1])) + 0.1
        assert view_module._advance._cached._cache_size() == programs, (
            "the drag, a slider or reset recompiled the step"
        )
    finally:
        w.close()


def test_a_blow_up_says_when_and_what_to_try(chain):
    scene, s0 = chain
    with pytest.raises(FloatingPointError, match=r"between t = [\d.]+ and .*dt"):
        w = pj.view(scene, s0, dt=0.2, fps=5, play=False)  # the first frame may fail
        w.step(20)


def test_the_thread_waits_for_a_page_and_goes_on_while_a_cell_runs(chain, monkeypatch):
    """Unwatched, the view computes the frames it may have in flight and waits. A
    page that was answering when a cell began holds it up for STALL_S at most
    while the cell runs (a kernel may read acknowledgements only between cells);
    one silent for longer (closed: nobody draws the frames) holds it up for good,
    the kernel idle or not."""
    import time

    from IPython.core.interactiveshell import InteractiveShell

    scene, s0 = chain
    monkeypatch.setattr(view_module, "STALL_S", 0.1)  # (0.5 s: a slower test)
    monkeypatch.setattr(view_module, "DRAWING_S", 0.5)
    shell = InteractiveShell.instance()  # what get_ipython() returns in a kernel
    try:
        w = pj.view(scene, s0, play=True)  # no page: nobody acknowledges
        try:
            time.sleep(1.0)
            alone = w.frames
            assert alone <= 1 + view_module.IN_FLIGHT
            w._core.handle({"type": "hello"})  # a page appeared, then went quiet
            time.sleep(1.0)  # the kernel idle: the page would have answered
            quiet = w.frames
            assert quiet <= alone + view_module.IN_FLIGHT
            shell.run_cell("import time; time.sleep(0.5)")  # silent too long ago
            assert w.frames <= quiet + view_module.IN_FLIGHT
            w._core.handle({"type": "ack"})  # drawing until the cell below began
            quiet = w.frames
            start = time.perf_counter()
            shell.run_cell("import time; time.sleep(1.0)")
            assert time.perf_counter() - start < 1.5  # nothing waits for the view
            assert w.frames >= quiet + 3
            time.sleep(0.5)  # the cell over, the page still silent: it waits again
            after = w.frames
            time.sleep(0.5)
            assert w.frames <= after + view_module.IN_FLIGHT
            w._core.handle({"type": "hello"})
            w.pause()
            time.sleep(0.3)
            paused = w.frames
            time.sleep(0.5)
            assert w.frames == paused
        finally:
            w.close()
        for event in ("pre_execute", "post_execute"):  # close() unregisters
            assert all(
                getattr(f, "__self__", None) is not w._core
                for f in shell.events.callbacks[event]
            )
    finally:
        InteractiveShell.clear_instance()


def test_drag_by_a_moving_pin(chain):
    scene, s0 = chain
    with pytest.raises(ValueError, match="drag: 'pin' holds"):
        pj.view(scene, s0, drag="pin", solver=pj.RATTLE(), play=False)
    with pytest.raises(ValueError, match="drag: expected"):
        pj.view(scene, s0, drag="rope", play=False)
    w = pj.view(scene, s0, dt=1e-3, drag="pin", play=False)
    try:
        start, target = np.asarray(w.state.q[3]), np.array([1.5, 1.0])
        w.grab(3, start)
        for k in range(1, 31):  # the pointer moves there over a second
            w.move(start + k / 30 * (target - start))
            w.step(1)
        w.step(10)
        # the pin holds it at the pointer (the spring would leave it g / w^2 below)
        assert np.linalg.norm(np.asarray(w.state.q[3]) - target) < 1e-3
        assert float(pj.violation(w.scene, w.state)[0]) < 1e-6  # the rods too
        w.release()
        w.step(5)
        assert np.linalg.norm(np.asarray(w.state.q[3]) - target) > 1e-2  # it falls
    finally:
        w.close()
