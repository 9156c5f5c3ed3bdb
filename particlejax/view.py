"""The live notebook view: `pj.view(scene, state0)` steps a scene in the kernel and
draws it in the browser (an anywidget, so JupyterLab, Notebook 7 and VS Code show
it), with play / pause / reset, readouts of t, max |C| and the energy, sliders
for named parameters, and the mouse: press on a particle and it follows the
pointer on a spring (a `pj.Tether` to a moving point), the constraints holding.

The stepping runs in a background thread, a frame at a time: one compiled call
advances the state by `steps` fixed steps of dt and returns the readouts; the
positions go to the browser as float32 bytes. JAX releases the interpreter while
it computes, so the notebook's other cells run meanwhile. The thread waits for the
browser to acknowledge frames (at most two in flight), so a view nobody watches
costs nothing. A slider changes an array leaf of the scene, and the tether's
particle, stiffness and target are leaves too: nothing recompiles while it runs.
"""

from __future__ import annotations

import functools
import math
import threading
import time
from collections.abc import Callable

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import plot
from .constraints import Pin
from .diagnostics import energy as _energy
from .diagnostics import violation as _violation
from .dynamics import vector_field
from .forces import Tether
from .integrate import RK4, _check_driven, _with_tolerances
from .integrators import _base
from .scene import Scene
from .state import State

IN_FLIGHT = 2  # frames sent and not yet drawn before the stepping waits
# A kernel may read the browser's acknowledgements only between cells (ipykernel
# 6 does): while a cell runs (IPython's pre_execute and post_execute events say
# when), a page that answered within DRAWING_S before the cell began is taken to
# be drawing still, and the stepping goes on after waiting STALL_S for it. Any
# other unanswered frames mean that nobody draws them (the page closed, the
# output cleared, the cell run again): the stepping waits, as it does for a page
# never seen.
STALL_S = 0.5
DRAWING_S = 1.0
DRAG_HZ = 2.0  # the drag spring's frequency on the whole scene's mass, at most


class _Pointer(eqx.Module):
    """The pointer's path over one frame: from `a` at time t0 to `b` at t1, then
    still; shape (d,) each. A drive of `pj.Tether` (a function of time)."""

    a: jax.Array
    b: jax.Array
    t0: jax.Array
    t1: jax.Array

    def __call__(self, t):
        s = jnp.clip((t - self.t0) / jnp.maximum(self.t1 - self.t0, 1e-30), 0.0, 1.0)
        return self.a + s * (self.b - self.a)


def _slider(name, spec, scene: Scene):
    """(selector, kind, the leaf at the start, low, high, value): kind "value" sets
    every entry of the leaf to the slider's value; "scale" (a leaf whose entries
    differ, a gravity vector) multiplies the starting leaf by it."""
    if callable(spec):
        where, bounds = spec, None
    elif isinstance(spec, tuple) and len(spec) == 3:
        where, bounds = spec[0], spec[1:]
    else:
        where, bounds = None, None
    if not callable(where):
        raise ValueError(
            f"params[{name!r}]: expected a function selecting a leaf of the scene, "
            f"lambda s: s.forces[0].ks, or (function, low, high); got {spec!r}"
        )
    try:
        leaf = where(scene)
    except Exception as e:
        raise ValueError(
            f"params[{name!r}]: selecting from the scene failed: {e}"
        ) from None
    if not (isinstance(leaf, jax.Array) and jnp.issubdtype(leaf.dtype, jnp.inexact)):
        raise ValueError(
            f"params[{name!r}]: must select a float array of the scene (a leaf such "
            f"as a force's ks), got {type(leaf).__name__}"
        )
    flat = np.asarray(leaf).ravel()
    kind = "value" if flat.size and np.all(flat == flat[0]) else "scale"
    value = float(flat[0]) if kind == "value" else 1.0
    if bounds is not None:
        lo, hi = (float(b) for b in bounds)
    elif kind == "scale":
        lo, hi = -2.0, 2.0
    elif value == 0.0:
        lo, hi = -1.0, 1.0
    else:
        lo, hi = sorted((0.0, 3.0 * value))
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise ValueError(f"params[{name!r}]: bounds must be finite with low < high")
    return where, kind, np.asarray(leaf), lo, hi, value


def _reach(scene: Scene, state0: State) -> np.ndarray:
    """Points whose bounding square holds where the scene can swing to: the start
    and its mirror image through the anchors (pins, immovable particles), or
    through the centroid when nothing is anchored. Shape (2, n, d)."""
    q = np.asarray(state0.q, dtype=float)
    fixed = ~np.isfinite(np.asarray(scene.mass))
    anchors = [q[fixed]] + [
        np.asarray(c.at, dtype=float).reshape(-1, q.shape[-1])
        for c in scene.constraints
        if type(c).__name__ == "Pin" and not c.depends_on_time
    ]
    anchors = np.concatenate(anchors)
    center = anchors.mean(axis=0) if len(anchors) else q.mean(axis=0)
    return np.stack([q, 2 * center - q])


@eqx.filter_jit
def _advance(live: Scene, scene: Scene, solver, y: State, t0, dt, steps):
    """`steps` steps of dt from (t0, y) under `live` (the scene and the drag's
    tether); returns (state, t, max |C|, energy, finite) with the readouts taken
    on `scene`, the user's own; ok: every step succeeded and the state is
    finite."""
    term = diffrax.ODETerm(vector_field(live, y.d))

    def body(k, carry):
        y, ok = carry
        t = t0 + k * dt
        s = solver.init(term, t, t + dt, y, None)
        y1, _, _, _, result = solver.step(term, t, t + dt, y, None, s, False)
        return y1, ok & (result == diffrax.RESULTS.successful)

    y, ok = jax.lax.fori_loop(0, steps, body, (y, jnp.asarray(True)))
    t = t0 + steps * dt
    c = _violation(scene, y, t)[0]
    e = _energy(scene, y, t)
    ok = ok & jnp.all(jnp.isfinite(y.q)) & jnp.all(jnp.isfinite(y.v))
    return y, t, c, e, ok


def _ipython():
    """The IPython shell this runs in (a notebook's kernel), or None."""
    try:
        from IPython import get_ipython
    except ImportError:
        return None
    return get_ipython()


@functools.cache
def _widget_class():
    try:
        import anywidget
        import traitlets
    except ImportError as e:  # pragma: no cover - a broken install
        raise ImportError(
            f"pj.view needs anywidget, a dependency of particlejax, and it does not "
            f"import ({e}): pip install --force-reinstall particlejax"
        ) from None

    class View(anywidget.AnyWidget):
        """A live scene in the notebook; made by `pj.view`. Methods: play(),
        pause(), reset(), set(name, value), grab(i, point), move(point),
        release(), step(frames), close(); properties state, t, scene."""

        _esm = (
            plot.web_script("render", "view") + "\nexport default { render: pjView };\n"
        )
        geometry = traitlets.Dict().tag(sync=True)
        q0 = traitlets.Unicode().tag(sync=True)
        sliders = traitlets.List().tag(sync=True)
        running = traitlets.Bool(False).tag(sync=True)
        status = traitlets.Unicode("").tag(sync=True)
        width = traitlets.Int(480).tag(sync=True)

        def __init__(self, core: _Core, width: int):
            self._core = core
            super().__init__(
                geometry=core.geometry,
                q0=plot._floats(core.state.q),
                sliders=core.slider_specs(),
                width=width,
            )
            core.widget = self
            self.on_msg(self._on_msg)

        def _on_msg(self, widget, content, buffers):
            self._core.handle(content)

        def play(self):
            self._core.play()

        def pause(self):
            self._core.pause()

        def reset(self):
            self._core.reset()

        def set(self, name: str, value: float):
            self._core.set(name, value)

        def grab(self, i: int, point):
            self._core.grab(i, point)

        def move(self, point):
            self._core.move(point)

        def release(self):
            self._core.release()

        def step(self, frames: int = 1):
            """Advance `frames` frames now, in this thread (paused or not)."""
            for _ in range(frames):
                self._core.frame()

        def close(self):
            self._core.stop()
            super().close()

        @property
        def state(self) -> State:
            return self._core.state

        @property
        def t(self) -> float:
            return self._core.t

        @property
        def scene(self) -> Scene:
            return self._core.scene

        @property
        def frames(self) -> int:
            """Frames computed so far."""
            return self._core.frames

    return View


class _Core:
    """The kernel side of a view: the scene, its state, the thread that steps."""

    def __init__(
        self,
        scene,
        state0,
        *,
        dt,
        solver,
        params,
        fps,
        speed,
        drag,
        drag_ks,
        drag_kd,
        view,
    ):
        scene.check_state(state0)
        self.d = state0.d
        self.scene = scene.resolved(self.d)
        self.state0 = state0
        self.dt, self.solver = dt, solver
        self.steps = max(1, round(speed / (fps * dt)))
        self.period = 1.0 / fps
        mass = np.asarray(scene.mass)
        self.mass = mass
        self.free_mass = float(np.sum(mass[np.isfinite(mass)]))
        self.drag_ks, self.drag_kd = drag_ks, drag_kd
        dtype = state0.q.dtype
        zero = jnp.zeros(self.d, dtype)
        self.pointer = _Pointer(zero, zero, jnp.zeros((), dtype), jnp.zeros((), dtype))
        tether = Tether(
            jnp.zeros(1, jnp.int32),
            self.pointer,
            jnp.zeros(1, dtype),
            jnp.zeros(1, dtype),
        )
        self.live = Scene(
            scene.mass,
            scene.forces + (tether,),
            scene.constraints,
            scene.feedback,
            multipliers=self.scene.multipliers,
        )
        self.drag = drag
        self.pinned = None
        if drag == "pin":  # the same scene and a pin that follows the pointer
            movable = int(np.flatnonzero(np.isfinite(mass))[0])
            pin = Pin(jnp.asarray([movable], jnp.int32), self.pointer)
            self.pinned = Scene(
                scene.mass,
                scene.forces,
                scene.constraints + (pin,),
                scene.feedback,
                multipliers=scene.multipliers,
            ).resolved(self.d)
        self.sliders = {
            name: _slider(name, spec, scene) for name, spec in params.items()
        }
        self.values = {name: s[5] for name, s in self.sliders.items()}
        self.geometry = plot.geometry(scene, _reach(scene, state0), view)
        self.state, self.t = state0, 0.0
        self.grabbed: int | None = None
        self.target = None  # where the pointer is, shape (d,)
        self.frames = 0
        self.readouts = (0.0, 0.0)
        self.widget = None
        self.lock = threading.RLock()
        self.wake = threading.Condition(self.lock)
        self.running = False
        self.in_flight = 0
        self.sent: dict[int, float] = {}  # frame -> when it was sent
        self.latency: float | None = None  # send to acknowledgement, seconds
        self.answered = -math.inf  # when a page last said hello or acknowledged
        self.busy = False  # a cell is running (its acknowledgements queue unread)
        self.cell_began = 0.0
        self.stopped = False
        self.thread: threading.Thread | None = None
        self.shell = _ipython()
        if self.shell is not None:
            self.shell.events.register("pre_execute", self._cell_starts)
            self.shell.events.register("post_execute", self._cell_ends)

    def _cell_starts(self):
        self.cell_began = time.perf_counter()
        self.busy = True

    def _cell_ends(self):
        with self.lock:
            self.busy = False
            self.wake.notify_all()

    # -- what the browser and the Python methods ask for ---------------------------

    def slider_specs(self):
        return [
            {
                "name": name,
                "lo": lo,
                "hi": hi,
                "value": self.values[name],
                "label": name + (" \u00d7" if kind == "scale" else ""),
            }
            for name, (_, kind, _, lo, hi, _) in self.sliders.items()
        ]

    def handle(self, msg):
        kind = msg.get("type")
        if kind == "ack":
            with self.lock:
                self.in_flight = max(0, self.in_flight - 1)
                self.answered = time.perf_counter()
                sent = self.sent.pop(msg.get("frame"), None)
                if sent is not None:  # a moving average of the round trip
                    rtt = time.perf_counter() - sent
                    self.latency = (
                        rtt
                        if self.latency is None
                        else (0.8 * self.latency + 0.2 * rtt)
                    )
                self.wake.notify_all()
        elif kind == "hello":  # a (new) page: nothing of ours is in flight there
            with self.lock:
                self.in_flight = 0
                self.answered = time.perf_counter()
                self.wake.notify_all()
            self.send()
        elif kind == "play":
            self.play()
        elif kind == "pause":
            self.pause()
        elif kind == "reset":
            self.reset()
        elif kind == "param":
            self.set(msg["name"], msg["value"])
        elif kind == "grab":
            self.grab(msg["i"], msg["point"])
        elif kind == "move":
            self.move(msg["point"])
        elif kind == "release":
            self.release()

    def play(self):
        with self.lock:
            self.running = True
            if self.widget is not None:
                self.widget.running = True
                self.widget.status = ""
            if self.thread is None or not self.thread.is_alive():
                self.thread = threading.Thread(
                    target=self.loop, name="particlejax-view", daemon=True
                )
                self.thread.start()
            self.wake.notify_all()

    def pause(self):
        with self.lock:
            self.running = False
            if self.widget is not None:
                self.widget.running = False

    def stop(self):
        with self.lock:
            self.stopped, self.running = True, False
            self.wake.notify_all()
        if self.shell is not None:
            for event, f in (
                ("pre_execute", self._cell_starts),
                ("post_execute", self._cell_ends),
            ):
                if f in self.shell.events.callbacks[event]:
                    self.shell.events.unregister(event, f)
            self.shell = None
        if self.thread is not None and self.thread is not threading.current_thread():
            self.thread.join(timeout=10)

    def reset(self):
        with self.lock:
            self.state, self.t = self.state0, 0.0
            self.grabbed = None
        self.send()

    def set(self, name, value):
        if name not in self.sliders:
            raise ValueError(
                f"name: {name!r} is not a parameter of this view; it has "
                f"{', '.join(map(repr, self.sliders)) or 'none'}"
            )
        where, kind, leaf0, _, _, _ = self.sliders[name]
        value = float(value)
        new = np.full_like(leaf0, value) if kind == "value" else leaf0 * value
        with self.lock:
            self.values[name] = value
            self.scene = eqx.tree_at(where, self.scene, jnp.asarray(new))
            self.live = eqx.tree_at(where, self.live, jnp.asarray(new))
            if self.pinned is not None:
                self.pinned = eqx.tree_at(where, self.pinned, jnp.asarray(new))

    def _point(self, point):
        p = np.asarray(point, dtype=float).reshape(-1)
        if p.shape != (self.d,) or not np.all(np.isfinite(p)):
            raise ValueError(
                f"point: expected {self.d} finite coordinates, got {point!r}"
            )
        return p

    def grab(self, i, point):
        i = int(i)
        if not 0 <= i < len(self.mass) or not np.isfinite(self.mass[i]):
            raise ValueError(f"i: {i} is not a movable particle of the scene")
        with self.lock:
            self.grabbed = i
            self.target = self._point(point)
            self.start = None  # the pointer's path starts at the particle itself

    def move(self, point):
        with self.lock:
            self.target = self._point(point)

    def release(self):
        with self.lock:
            self.grabbed = None

    # -- stepping ------------------------------------------------------------------

    def _tether(self, t0, t1):
        """The drag's tether over the frame [t0, t1]: stiffness zero when nothing
        is held; else a spring of the drag_ks (default: DRAG_HZ on the whole mass,
        slowed so that the held particle alone stays within the step's stability,
        w dt <= 1/2) and a critical damper on that particle."""
        dtype = self.state.q.dtype
        tether = self.live.forces[-1]
        if self.grabbed is None:
            ks = kd = 0.0
            a = b = np.zeros(self.d)
            i = 0
        else:
            i = self.grabbed
            m = float(self.mass[i])
            M = max(self.free_mass, m)
            w = min(2 * math.pi * DRAG_HZ, 0.5 / (self.dt * math.sqrt(M / m)))
            ks = M * w * w if self.drag_ks is None else self.drag_ks
            kd = 2 * math.sqrt(ks * m) if self.drag_kd is None else self.drag_kd
            b = self.target
            a = np.asarray(self.state.q[i]) if self.start is None else self.start
            self.start = b
        pointer = _Pointer(
            jnp.asarray(a, dtype),
            jnp.asarray(b, dtype),
            jnp.asarray(t0, dtype),
            jnp.asarray(t1, dtype),
        )
        # New leaves in the same tether (its constructor's checks trace target)
        return eqx.tree_at(
            lambda f: (f.i, f.target, f.ks, f.kd),
            tether,
            (
                jnp.asarray([i], tether.i.dtype),
                pointer,
                jnp.asarray([ks], dtype),
                jnp.asarray([kd], dtype),
            ),
        )

    def _pin(self, t0, t1):
        """The pinned scene, its pin on the held particle and along the pointer's
        path over the frame [t0, t1]."""
        i = self.grabbed
        a = np.asarray(self.state.q[i]) if self.start is None else self.start
        b, self.start = self.target, self.target
        dtype = self.state.q.dtype
        pointer = _Pointer(
            jnp.asarray(a, dtype),
            jnp.asarray(b, dtype),
            jnp.asarray(t0, dtype),
            jnp.asarray(t1, dtype),
        )
        pin = self.pinned.constraints[-1]
        return eqx.tree_at(
            lambda s: (s.constraints[-1].i, s.constraints[-1].at),
            self.pinned,
            (jnp.asarray([i], pin.i.dtype), pointer),
        )

    def frame(self):
        """One frame: `steps` steps of dt, then the positions to the browser."""
        with self.lock:
            t0, span = self.t, self.steps * self.dt
            if self.pinned is not None and self.grabbed is not None:
                live = self._pin(t0, t0 + span)
            else:
                live = eqx.tree_at(
                    lambda s: s.forces[-1], self.live, self._tether(t0, t0 + span)
                )
            scene, y = self.scene, self.state
        dtype = y.q.dtype  # arrays, not Python numbers: nothing recompiles
        y, t, c, e, finite = _advance(
            live,
            scene,
            self.solver,
            y,
            jnp.asarray(t0, dtype),
            jnp.asarray(self.dt, dtype),
            jnp.asarray(self.steps),
        )
        if not bool(finite):
            with self.lock:
                self.running = False
            message = (
                f"the step failed between t = {t0:.4g} and {t0 + span:.4g} (the "
                "state left the finite numbers, or the solver's projection did not "
                "converge): try a smaller dt, or another solver (solver=...)"
            )
            if self.widget is not None:
                self.widget.running = False
                self.widget.status = message
            raise FloatingPointError(message)
        with self.lock:
            self.state, self.t = y, float(t0 + span)
            self.readouts = (float(c), float(e))
            self.frames += 1
        self.send()

    def send(self):
        if self.widget is None:
            return
        with self.lock:
            with np.errstate(over="ignore"):  # a state running away: inf is fine
                q = np.asarray(self.state.q, dtype="<f4")
            c, e = self.readouts
            message = {
                "type": "frame",
                "frame": self.frames,
                "t": self.t,
                "C": c,
                "E": e,
                "grabbed": -1 if self.grabbed is None else self.grabbed,
                "target": None
                if self.grabbed is None
                else list(map(float, self.target)),
            }
            self.in_flight += 1
            self.sent[self.frames] = time.perf_counter()
            while len(self.sent) > 64:  # frames never acknowledged
                del self.sent[next(iter(self.sent))]
        self.widget.send(message, [q.tobytes()])

    def loop(self):
        deadline = time.perf_counter()
        while True:
            with self.lock:
                waited = time.perf_counter()
                while not self.stopped and (
                    not self.running or self.in_flight >= IN_FLIGHT
                ):
                    self.wake.wait(0.1)
                    deadline = time.perf_counter()
                    if not self.running:
                        waited = deadline
                    elif (
                        self.busy
                        and self.answered > self.cell_began - DRAWING_S
                        and deadline - waited > STALL_S
                    ):
                        self.in_flight = 0  # a busy kernel: its acks are queued
                        waited = deadline
                if self.stopped:
                    return
            try:
                self.frame()
            except FloatingPointError:
                continue  # paused; the status says why
            deadline += self.period
            pause = deadline - time.perf_counter()
            if pause > 0:
                time.sleep(pause)
            else:  # behind: show frames as fast as they come, no catching up
                deadline = time.perf_counter()


def view(
    scene: Scene,
    state0: State,
    *,
    dt: float = 1e-3,
    solver=None,
    params: dict[str, Callable | tuple] | None = None,
    fps: float = 30.0,
    speed: float = 1.0,
    drag: str = "spring",
    drag_ks: float | None = None,
    drag_kd: float | None = None,
    view=None,
    width: int = 480,
    play: bool = True,
):
    """A live view of `scene` from `state0`, stepped in the kernel and drawn in the
    notebook (an anywidget; display it as a cell's last value).

    Each frame advances the state by round(speed / (fps dt)) fixed steps of `dt`
    with `solver` (a fixed-step diffrax solver over `pj.State`: pj.RK4() by
    default; pj.RATTLE() or pj.FastProjection() take larger steps), and the view
    shows `fps` frames a second when the machine keeps up (slower when not: the
    simulated time then runs slower than real time, never skipping frames).

    params: sliders, name -> a function selecting a float leaf of the scene,
    `{"ks": lambda s: s.forces[1].ks}`, or (function, low, high). A leaf whose
    entries are all equal is set to the slider's value (range 0 to 3 times the
    start by default); any other (a gravity vector) is multiplied by it (-2 to 2:
    -1 flips gravity). A slider changes the running scene without recompiling.
    Dragging: press on a particle and it follows the pointer on a zero-length
    spring, `pj.Tether` to the pointer's path over the frame, of stiffness drag_ks
    and damping drag_kd (defaults: a spring of DRAG_HZ on the scene's movable mass
    at most, within the held particle's step stability, critically damped on that
    particle). drag="pin" holds it by a moving `pj.Pin` instead (exactly at the
    pointer, the constraints permitting: a pin dragged out of a chain's reach
    makes the constraints contradict each other; for RK4-like solvers only, a
    moving pin being a driven constraint). In 3D the pointer moves in the plane
    through the particle facing the camera; dragging empty space turns the camera.
    view: (azimuth, elevation) in degrees for d = 3. width: pixels.
    play: start stepping at once. The first frame is computed before this returns
    (the step compiles then, and a bad scene fails here, not in the thread).
    Returns the widget: play(), pause(), reset(), set(name, value), step(frames),
    state, t, scene.
    """
    if not isinstance(scene, Scene):
        raise TypeError(f"scene: expected a pj.Scene, got {type(scene).__name__}")
    if not isinstance(state0, State):
        raise TypeError(f"state0: expected a pj.State, got {type(state0).__name__}")
    for name, x in (("dt", dt), ("fps", fps), ("speed", speed)):
        if not (isinstance(x, (int, float)) and math.isfinite(x) and x > 0):
            raise ValueError(f"{name}: expected a number > 0, got {x!r}")
    if drag not in ("spring", "pin"):
        raise ValueError(f"drag: expected 'spring' or 'pin', got {drag!r}")
    for name, x in (("drag_ks", drag_ks), ("drag_kd", drag_kd)):
        if x is not None and not (math.isfinite(x) and x >= 0):
            raise ValueError(f"{name}: expected a number >= 0, got {x!r}")
    solver = RK4() if solver is None else solver
    if not isinstance(solver, diffrax.AbstractSolver):
        raise TypeError(
            f"solver: expected a diffrax solver (pj.RK4(), pj.RATTLE(), "
            f"pj.FastProjection(), diffrax.Midpoint(), ...), got {solver!r}"
        )
    if isinstance(solver, diffrax.SemiImplicitEuler):
        raise ValueError(
            "solver: diffrax.SemiImplicitEuler steps q and v as two terms, and the "
            "view steps one pj.State; use pj.RK4(), pj.RATTLE() or another solver"
        )
    _check_driven(scene, solver)  # as pj.simulate does
    if drag == "pin" and isinstance(solver, _base.AbstractProjection):
        raise ValueError(
            f"drag: 'pin' holds the particle by a moving pin, a driven constraint, "
            f"and pj.{type(solver).__name__}() projects onto constraints fixed in "
            "time; use drag='spring' or solver=pj.RK4()"
        )
    # Implicit solvers get Newton tolerances of the dtype at fixed steps, as in
    # pj.simulate.
    solver = _with_tolerances(solver, diffrax.ConstantStepSize(), state0.q.dtype)
    core = _Core(
        scene,
        state0,
        dt=float(dt),
        solver=solver,
        params=dict(params or {}),
        fps=float(fps),
        speed=float(speed),
        drag=drag,
        drag_ks=drag_ks,
        drag_kd=drag_kd,
        view=view,
    )
    widget = _widget_class()(core, int(width))
    core.frame()  # compile now, in the caller's cell
    if play:
        widget.play()
    return widget
