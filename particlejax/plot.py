"""Pictures of scenes: draw a state, plot energy and constraint violation over time,
and animate a trajectory to GIF, MP4 or HTML.

    draw(scene, state)              particles sized by mass, springs as zigzags or
                                    thin lines, rods as thick lines, wires and pins
    energy(scene, traj)             E(t) - E(0): the drift of the conserved energy
    violation(scene, traj)          max |C| and max |J v| on a log scale
    diagnostics(scene, traj)        both, side by side, in one figure
    animate(scene, traj, path)      a movie at a target frame rate (frames are
                                    picked from the trajectory, not one per step)

matplotlib (and Pillow, for GIFs) are dependencies of particlejax, imported inside
the functions, so `import particlejax` does not load them. A 3D scene is drawn in an
orthographic projection from `view = (azimuth, elevation)` in degrees.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from .constraints import OnCircle, OnSurface, Pin, Rod
from .diagnostics import energy as _energy
from .diagnostics import violation as _violation
from .forces import Floor, Springs
from .scene import Scene
from .state import State, Trajectory

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

VIEW = (-30.0, 25.0)  # azimuth, elevation (degrees) for 3D scenes
ZIGZAG_MAX = 40  # more springs than this are drawn as plain thin lines
FORMATS = (".gif", ".mp4", ".html")

_ROD = dict(color="#333333", linewidth=2.6, zorder=2, capstyle="round")
_SPRING = dict(color="#d9822b", linewidth=1.0, zorder=1)
_WIRE = dict(color="#8a8a8a", linewidth=1.2, zorder=0)
_PARTICLE = "#2b6cb0"


def _pyplot():
    try:
        import matplotlib.pyplot as plt
    except ImportError as e:  # pragma: no cover - a broken install
        raise ImportError(
            f"particlejax.plot needs matplotlib, a dependency of particlejax, and it "
            f"does not import ({e}): pip install --force-reinstall particlejax"
        ) from None
    return plt


def to_screen(q, view=None) -> np.ndarray:
    """Screen coordinates of points q, shape (..., d) -> (..., 2).

    d = 2: q itself. d = 3: an orthographic view from `view` = (azimuth,
    elevation) in degrees, y up: azimuth turns about y, elevation tilts the view
    down onto the x-z plane.
    """
    q = np.asarray(q, dtype=float)
    if q.shape[-1] == 2:
        return q
    az, el = np.radians(VIEW if view is None else view)
    x, y, z = q[..., 0], q[..., 1], q[..., 2]
    across = x * np.cos(az) + z * np.sin(az)
    depth = -x * np.sin(az) + z * np.cos(az)
    up = y * np.cos(el) + depth * np.sin(el)
    return np.stack([across, up], axis=-1)


def project(q, view=None) -> np.ndarray:
    """Deprecated: the old name of `to_screen` (it collided with `pj.project`, the
    projection onto the constraint manifold)."""
    import warnings

    warnings.warn(
        "pj.plot.project is deprecated: use pj.plot.to_screen (pj.project is the "
        "projection onto the constraint manifold)",
        DeprecationWarning,
        stacklevel=2,
    )
    return to_screen(q, view)


def _zigzag(a, b, turns: int = 6, width: float = 0.06):
    """Zigzag polylines from a to b, shapes (s, 2) -> (s, 2 turns + 3, 2): straight
    lead-ins at both ends, `turns` teeth of half-width `width` times the length."""
    seg = b - a
    length = np.linalg.norm(seg, axis=-1, keepdims=True)
    normal = np.stack([-seg[:, 1], seg[:, 0]], -1) / np.maximum(length, 1e-12)
    s = np.concatenate([[0.0], np.linspace(0.15, 0.85, 2 * turns + 1), [1.0]])
    side = np.zeros_like(s)
    side[2:-2] = np.where(np.arange(2 * turns - 1) % 2 == 0, 1.0, -1.0)
    return (
        a[:, None, :]
        + s[None, :, None] * seg[:, None, :]
        + (width * side)[None, :, None] * length[:, None, :] * normal[:, None, :]
    )


def _floors(scene: Scene):
    """Heights of the scene's penalty floors (`pj.Floor`), for d = 2."""
    return [float(f.height) for f in scene.forces if isinstance(f, Floor)]


def _limits(scene: Scene, points: np.ndarray, view):
    """Square axis limits ((x0, x1), (y0, y1)) holding points (..., 2), the pins
    and the circular wires, with a margin."""
    pts = [points.reshape(-1, 2)]
    for c in scene.constraints:
        if isinstance(c, Pin):
            pts.append(to_screen(c.at, view))
        elif isinstance(c, OnCircle) and c.center.shape[-1] == 2:
            center, r = np.asarray(c.center), np.asarray(c.radius)[:, None]
            pts += [center - r, center + r]
    if any(isinstance(c, OnSurface) for c in scene.constraints):
        # A wire runs beyond the bead: show it symmetric about the origin, where
        # the catalog's wires are centred.
        pts.append(-pts[0])
    pts = np.concatenate(pts)
    pts = pts[np.all(np.isfinite(pts), axis=-1)]
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    for h in _floors(scene):
        lo[1] = min(lo[1], h)
    mid, half = (lo + hi) / 2, (hi - lo).max() / 2
    half = 1.15 * half + 0.1 * max(half, 1e-3) + 0.05
    return (mid[0] - half, mid[0] + half), (mid[1] - half, mid[1] + half)


class _Painter:
    """The artists of one scene on one Axes, updated in place frame by frame."""

    def __init__(self, scene: Scene, ax, d: int, view, limits, *, zigzag, trail):
        from matplotlib.collections import LineCollection
        from matplotlib.patches import Circle

        self.scene, self.ax, self.view, self.trail = scene, ax, view, trail
        (x0, x1), (y0, y1) = limits
        ax.set_xlim(x0, x1)
        ax.set_ylim(y0, y1)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])

        # Static furniture: wires, pins, floors.
        for c in scene.constraints:
            if isinstance(c, OnCircle) and d == 2:
                for center, r in zip(
                    np.asarray(c.center), np.asarray(c.radius), strict=True
                ):
                    ax.add_patch(Circle(center, r, fill=False, **_WIRE))
            elif isinstance(c, OnSurface) and d == 2:
                self._contour(c.phi, limits)
            elif isinstance(c, Pin):
                at = to_screen(c.at, view)
                ax.scatter(*at.T, s=110, marker="^", c="#666666", zorder=0.5)
        for h in _floors(scene):
            ax.axhspan(y0, h, color="#e2e2e2", zorder=-1)
            ax.axhline(h, **_WIRE)

        self.rods = [c for c in scene.constraints if isinstance(c, Rod)]
        self.springs = [f for f in scene.forces if isinstance(f, Springs)]
        count = sum(int(f.i.shape[0]) for f in self.springs)
        self.zigzag = count <= ZIGZAG_MAX if zigzag is None else zigzag
        self.spring_lines = LineCollection([], **_SPRING)
        rods = sum(int(r.i.shape[0]) for r in self.rods)
        # Thick rods, but not so thick that a cloth of them turns into a blot.
        self.rod_lines = LineCollection(
            [], **{**_ROD, "linewidth": 2.6 if rods <= 30 else 1.5}
        )
        ax.add_collection(self.spring_lines)
        ax.add_collection(self.rod_lines)
        self.trail_lines = LineCollection([], color=_PARTICLE, alpha=0.35, lw=1)
        ax.add_collection(self.trail_lines)

        mass = np.asarray(scene.mass)
        self.fixed = ~np.isfinite(mass)
        free = mass[~self.fixed]
        base = max(8.0, 90.0 / np.sqrt(max(free.size, 1)))
        ref = np.median(free) if free.size else 1.0
        self.sizes = np.clip(base * free / ref, 4.0, 400.0)
        self.free_dots = ax.scatter([], [], s=[], c=_PARTICLE, zorder=3)
        self.fixed_dots = ax.scatter([], [], s=60, marker="s", c="k", zorder=3)
        self.clock = ax.text(
            0.03, 0.96, "", transform=ax.transAxes, va="top", fontsize=9
        )

    def _contour(self, phi, limits):
        (x0, x1), (y0, y1) = limits
        x, y = np.meshgrid(np.linspace(x0, x1, 240), np.linspace(y0, y1, 240))
        grid = jnp.asarray(np.stack([x, y], -1))
        values = np.asarray(jax.vmap(jax.vmap(phi))(grid))
        self.ax.contour(
            x, y, values, levels=[0.0], colors=_WIRE["color"], linewidths=1.2
        )

    def update(self, q, t=None, history=None):
        """Move every artist to positions q, shape (n, d); history: earlier
        positions for the trails, shape (k, n, d)."""
        p = to_screen(q, self.view)
        segments = [np.stack([p[r.i], p[r.j]], axis=1) for r in self.rods]
        self.rod_lines.set_segments(
            np.concatenate(segments) if segments else np.zeros((0, 2, 2))
        )
        springs = []
        for f in self.springs:
            a, b = p[np.asarray(f.i)], p[np.asarray(f.j)]
            springs.append(_zigzag(a, b) if self.zigzag else np.stack([a, b], 1))
        self.spring_lines.set_segments(
            [s for block in springs for s in block] if springs else []
        )
        self.free_dots.set_offsets(p[~self.fixed])
        self.free_dots.set_sizes(self.sizes)
        self.fixed_dots.set_offsets(
            p[self.fixed] if self.fixed.any() else np.zeros((0, 2))
        )
        if history is not None and len(history) > 1:
            h = to_screen(history, self.view)[:, ~self.fixed]  # (k, n, 2)
            self.trail_lines.set_segments(list(np.swapaxes(h, 0, 1)))
        if t is not None:
            self.clock.set_text(f"t = {t:.2f} s")
        return [self.rod_lines, self.spring_lines, self.free_dots, self.fixed_dots]


def _axes(ax, size):
    if ax is not None:
        return ax.figure, ax
    fig, ax = _pyplot().subplots(figsize=size)
    return fig, ax


def draw(
    scene: Scene,
    state: State,
    ax: Axes | None = None,
    *,
    view=None,
    zigzag: bool | None = None,
    t: float | None = None,
    size=(4.0, 4.0),
) -> Axes:
    """Draw one state of `scene`: particles as dots of area proportional to mass
    (immovable ones as black squares), rods thick, springs as zigzags (or thin lines
    when there are more than ZIGZAG_MAX), pins as triangles, circular wires and 2D
    OnSurface wires (the zero set of phi) in grey, penalty floors shaded.

    state: a pj.State, q of shape (n, d). ax: an Axes to draw on (a new figure of
    `size` inches otherwise). view: (azimuth, elevation) in degrees for d = 3.
    zigzag: force springs drawn as zigzags (True) or lines (False).
    t: a time to print in the corner. Returns the Axes.
    """
    scene.check_state(state)
    _, ax = _axes(ax, size)
    q = np.asarray(state.q)
    painter = _Painter(
        scene,
        ax,
        q.shape[-1],
        view,
        _limits(scene, to_screen(q, view), view),
        zigzag=zigzag,
        trail=0,
    )
    painter.update(q, t)
    return ax


def _times(traj: Trajectory):
    if not isinstance(traj, Trajectory):
        raise TypeError(f"traj: expected a pj.Trajectory, got {type(traj).__name__}")
    if traj.t.ndim != 1:
        raise ValueError("traj: expected one trajectory, not a batch")
    return traj.completed() if traj.status is not None else traj


def energy(
    scene: Scene, traj: Trajectory, ax: Axes | None = None, *, relative: bool = True
) -> Axes:
    """Plot the energy drift E(t) - E(0) of a trajectory (divided by |E(0)| when
    `relative` and E(0) != 0). Undamped scenes should stay near zero; drag and
    spring damping make it fall. Returns the Axes."""
    traj = _times(traj)
    _, ax = _axes(ax, (5.0, 3.0))
    e = np.asarray(_energy(scene, traj))
    scale = abs(e[0]) if relative and e[0] != 0 else 1.0
    ax.plot(np.asarray(traj.t), (e - e[0]) / scale, color=_PARTICLE)
    ax.set_xlabel("t")
    ax.set_ylabel("(E - E0) / |E0|" if scale != 1.0 else "E - E0")
    ax.axhline(0.0, color="#999999", lw=0.8)
    ax.set_title("energy drift")
    return ax


def violation(scene: Scene, traj: Trajectory, ax: Axes | None = None) -> Axes:
    """Plot max |C| and max |J v| over the rows of a trajectory, log scale (zeros,
    say exact pins in float64, are left out of the log axis). Returns the Axes."""
    traj = _times(traj)
    _, ax = _axes(ax, (5.0, 3.0))
    t = np.asarray(traj.t)
    c, cdot = (np.asarray(x) for x in _violation(scene, traj))
    for y, label in ((c, "max |C|"), (cdot, "max |J v|")):
        ax.semilogy(t, np.where(y > 0, y, np.nan), label=label)
    ax.set_xlabel("t")
    ax.set_title("constraint violation")
    ax.legend(loc="best", fontsize=8)
    return ax


def diagnostics(scene: Scene, traj: Trajectory) -> Figure:
    """One figure with `energy` and `violation` side by side; `energy` alone for a
    scene without constraints (there is no violation to show)."""
    if not scene.constraints:
        fig, ax = _pyplot().subplots(figsize=(5.0, 3.2))
        energy(scene, traj, ax)
        fig.tight_layout()
        return fig
    fig, (left, right) = _pyplot().subplots(1, 2, figsize=(9.0, 3.2))
    energy(scene, traj, left)
    violation(scene, traj, right)
    fig.tight_layout()
    return fig


WEB = Path(__file__).parent / "web"  # the JavaScript of the player and the view


def web_script(*names: str) -> str:
    """The text of particlejax/web/NAME.js files, joined: the drawing code the HTML
    player and the live view share."""
    return "\n".join((WEB / f"{name}.js").read_text() for name in names)


def _static_pins(scene: Scene) -> np.ndarray:
    """Pin points fixed in time, shape (p, d) (moving pins are drawn where their
    particle is)."""
    pins = [
        np.asarray(c.at, dtype=float).reshape(-1, np.shape(c.at)[-1])
        for c in scene.constraints
        if isinstance(c, Pin) and not c.depends_on_time
    ]
    return np.concatenate(pins) if pins else np.zeros((0, 2))


def _pairs(blocks) -> list[list[int]]:
    """[[i...], [j...]] of the rods or springs of `blocks`."""
    i = [int(x) for b in blocks for x in np.asarray(b.i)]
    j = [int(x) for b in blocks for x in np.asarray(b.j)]
    return [i, j]


def _wires(scene: Scene, limits) -> list:
    """The 2D OnSurface wires as polylines [[[x, y]...]...]: the zero set of phi."""
    from matplotlib.figure import Figure

    (x0, x1), (y0, y1) = limits
    x, y = np.meshgrid(np.linspace(x0, x1, 200), np.linspace(y0, y1, 200))
    lines = []
    for c in scene.constraints:
        if isinstance(c, OnSurface):
            grid = jnp.asarray(np.stack([x, y], -1))
            values = np.asarray(jax.vmap(jax.vmap(c.phi))(grid), dtype=float)
            found = Figure().add_subplot().contour(x, y, values, levels=[0.0])
            lines += [np.round(line, 4).tolist() for line in found.allsegs[0]]
    return lines


def geometry(scene: Scene, q, view=None, *, zigzag: bool | None = None) -> dict:
    """What the HTML player and the live view draw, as JSON-ready lists.

    q: every position to keep in the picture, shape (..., n, d). The square shown
    is centred on `center` (shape (d,)) and reaches `half` (a length) to each side;
    in 3D it holds the points from every direction, so the camera can turn.
    Returns d, fixed (n,), size (n,) dot radii in pixels, rods and springs
    [[i...], [j...]], pins (p, d), circles [[cx, cy, r]...], floors, wires,
    center, half, view (azimuth, elevation) and zigzag.
    """
    q = np.asarray(q, dtype=float)
    d = q.shape[-1]
    points = q.reshape(-1, d)
    points = points[np.all(np.isfinite(points), axis=-1)]
    pins = _static_pins(scene) if d == 3 else None
    view = tuple(float(a) for a in (VIEW if view is None else view))
    if d == 2:
        (x0, x1), (y0, y1) = limits = _limits(scene, points, None)
        center, half = [(x0 + x1) / 2, (y0 + y1) / 2], (x1 - x0) / 2
    else:
        everything = np.concatenate([points, pins]) if len(pins) else points
        lo, hi = everything.min(axis=0), everything.max(axis=0)
        mid = (lo + hi) / 2
        reach = float(np.max(np.linalg.norm(everything - mid, axis=-1)))
        center, half = mid.tolist(), 1.1 * reach + 0.05
    mass = np.asarray(scene.mass)
    fixed = ~np.isfinite(mass)
    free = mass[~fixed]
    # matplotlib's marker areas (draw's), as radii in pixels
    base = max(8.0, 90.0 / np.sqrt(max(free.size, 1)))
    ref = np.median(free) if free.size else 1.0
    area = np.clip(base * np.where(fixed, ref, mass) / ref, 4.0, 400.0)
    springs = [f for f in scene.forces if isinstance(f, Springs)]
    count = sum(int(f.i.shape[0]) for f in springs)
    circles = [
        [float(a), float(b), float(r)]
        for c in scene.constraints
        if isinstance(c, OnCircle) and d == 2
        for (a, b), r in zip(np.asarray(c.center), np.asarray(c.radius), strict=True)
    ]
    return {
        "d": d,
        "fixed": fixed.tolist(),
        "size": np.round(np.clip(0.75 * np.sqrt(area), 1.5, 14.0), 2).tolist(),
        "rods": _pairs([c for c in scene.constraints if isinstance(c, Rod)]),
        "springs": _pairs(springs),
        "pins": (_static_pins(scene) if pins is None else pins).tolist(),
        "circles": circles,
        "floors": _floors(scene) if d == 2 else [],
        "wires": _wires(scene, limits) if d == 2 else [],
        "center": [float(c) for c in center],
        "half": float(half),
        "view": list(view),
        "zigzag": bool(count <= ZIGZAG_MAX if zigzag is None else zigzag),
    }


def _floats(x) -> str:
    """Base64 of x as little-endian float32 (what render.js's pjFloats reads)."""
    import base64

    return base64.b64encode(np.asarray(x, dtype="<f4").tobytes()).decode("ascii")


def _curve_rows(count: int, limit: int = 1000) -> np.ndarray:
    return np.unique(np.linspace(0, count - 1, min(count, limit)).round().astype(int))


def player_html(
    scene: Scene,
    traj: Trajectory,
    rows,
    *,
    speed,
    trail,
    view,
    zigzag,
    width: int,
    page: bool,
) -> str:
    """The HTML player of `animate`: the frames `rows` of traj, the curves of every
    row (at most a thousand), the drawing code inlined. page: a whole document
    (else a fragment for a notebook's output)."""
    import json
    import uuid

    q = np.asarray(traj.q)
    t = np.asarray(traj.t, dtype=float)
    curve = _curve_rows(len(t))
    sub = Trajectory(traj.t[curve], traj.q[curve], traj.v[curve])
    e = np.asarray(_energy(scene, sub), dtype=float)
    c = (
        np.asarray(_violation(scene, sub)[0], dtype=float)
        if scene.constraints
        else None
    )
    finite = lambda x: [float(v) if np.isfinite(v) else None for v in x]
    data = {
        "geometry": geometry(scene, q[rows], view, zigzag=zigzag),
        "t": np.round(t[rows], 9).tolist(),
        "q": _floats(q[rows]),
        "curves": {
            "t": t[curve].tolist(),
            "energy": finite(e),
            "violation": None if c is None else finite(c),
        },
        "speed": float(speed),
        "trail": int(trail),
        "width": int(width),
    }
    uid = f"pj-player-{uuid.uuid4().hex[:8]}"
    text = json.dumps(data, separators=(",", ":")).replace("</", "<\\/")
    script = (
        f'<div id="{uid}" class="pj-player"></div>\n<script>\n(function () {{\n'
        f"{web_script('render', 'player')}\n"
        f'pjPlayer(document.getElementById("{uid}"), {text});\n}})();\n</script>\n'
    )
    if not page:
        return script
    return (
        '<!DOCTYPE html>\n<html>\n<head>\n<meta charset="utf-8">\n'
        "<title>particlejax</title>\n</head>\n<body>\n" + script + "</body>\n</html>\n"
    )


def frame_indices(
    t, fps: float = 25.0, speed: float = 1.0, max_frames: int | None = None
) -> np.ndarray:
    """The rows of a trajectory to show at `fps` frames per second of movie, when one
    second of movie is `speed` seconds of simulated time.

    t: saved times, shape (T,), increasing. Returns row indices, shape (F,): the
    saved row nearest each frame's time, first and last rows included, no repeats.
    With max_frames, the frame rate drops until F <= max_frames.
    """
    t = np.asarray(t, dtype=float)
    if fps <= 0 or speed <= 0:
        raise ValueError(f"fps and speed must be > 0, got fps={fps}, speed={speed}")
    span = t[-1] - t[0]
    count = int(np.floor(span * fps / speed + 1e-9)) + 1
    if max_frames is not None:
        count = max(2, min(count, int(max_frames)))
    targets = t[0] + np.linspace(0.0, span, count) if count > 1 else t[:1]
    rows = np.clip(np.searchsorted(t, targets), 1, len(t) - 1)
    nearer_left = (targets - t[rows - 1]) < (t[rows] - targets)
    rows = np.where(nearer_left, rows - 1, rows)
    if len(t) == 1:
        rows = np.zeros(1, dtype=int)
    return np.unique(rows)


def animate(
    scene: Scene,
    traj: Trajectory,
    path: str | Path | None = None,
    *,
    fps: float = 25.0,
    speed: float = 1.0,
    max_frames: int | None = 400,
    view=None,
    trail: int = 0,
    zigzag: bool | None = None,
    size=(4.0, 4.0),
    dpi: int = 80,
):
    """Animate a trajectory, `fps` frames per second of movie, one second of movie
    showing `speed` seconds of simulated time (see `frame_indices`).

    path: where to write; the suffix picks the format: ".gif" (Pillow), ".mp4"
    (needs ffmpeg on the PATH) or ".html": a self-contained player, one file with
    the positions and its scripts inlined, nothing loaded from the network. It
    draws in the browser: play / pause, a scrubber, a speed menu, the energy drift
    and the constraint violation under the scene with a cursor at the shown frame,
    and in 3D the camera turns when the scene is dragged.
    path=None returns that player for a notebook (an IPython HTML object when
    IPython is there, else the HTML string).
    trail: draw each particle's path over the last `trail` frames.
    view, zigzag: as in `draw`. size, dpi: the movie's size in inches and pixels
    per inch (the player's width is size[0] * dpi pixels).
    Returns the path written (a Path), or the HTML.
    """
    traj = _times(traj)
    if len(traj) == 0:
        raise ValueError("traj: the trajectory has no rows to animate")
    suffix = None if path is None else Path(path).suffix.lower()
    if suffix is not None and suffix not in FORMATS:
        raise ValueError(
            f"path: the suffix picks the format, one of {', '.join(FORMATS)}; "
            f"got {str(path)!r}"
        )
    rows = frame_indices(traj.t, fps, speed, max_frames)
    if suffix is None or suffix == ".html":
        html = player_html(
            scene,
            traj,
            rows,
            speed=speed,
            trail=trail,
            view=view,
            zigzag=zigzag,
            width=int(round(size[0] * dpi)),
            page=suffix == ".html",
        )
        if suffix == ".html":
            Path(path).write_text(html)
            return Path(path)
        try:
            from IPython.display import HTML
        except ImportError:
            return html
        return HTML(html)
    plt = _pyplot()
    from matplotlib import animation

    if suffix == ".mp4" and not animation.writers.is_available("ffmpeg"):
        raise RuntimeError(
            "path: writing .mp4 needs ffmpeg on the PATH, and it is not there; "
            "write a .gif or .html instead"
        )
    t = np.asarray(traj.t)
    q = np.asarray(traj.q)
    fig, ax = plt.subplots(figsize=size, dpi=dpi)
    fig.subplots_adjust(0.01, 0.01, 0.99, 0.99)
    painter = _Painter(
        scene,
        ax,
        q.shape[-1],
        view,
        _limits(scene, to_screen(q, view), view),
        zigzag=zigzag,
        trail=trail,
    )

    def frame(k):
        history = q[rows[max(0, k - trail) : k + 1]] if trail else None
        return painter.update(q[rows[k]], t[rows[k]], history)

    # The movie's own rate follows the frames actually kept.
    rate = fps if len(rows) <= 1 else (len(rows) - 1) * speed / (t[-1] - t[0])
    movie = animation.FuncAnimation(
        fig, frame, frames=len(rows), interval=1000.0 / rate, blit=False
    )
    try:
        writer = (
            animation.PillowWriter(fps=rate)
            if suffix == ".gif"
            else animation.FFMpegWriter(fps=rate)
        )
        movie.save(str(path), writer=writer, dpi=dpi)
        return Path(path)
    finally:
        plt.close(fig)
