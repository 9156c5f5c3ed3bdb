"""A catalog of scenes. Each function returns (scene, state0), minimal: 2D where 2D
suffices, on the constraint manifold, with the physical parameters as arguments.

    pendulum, double_pendulum, chain, spring, orbit      the classics
    cloth, bead_on_wire, tinkertoy, jelly, nbody         bigger and stranger
    hoop, kapitza                                         driven: constraints that move

Index arrays are built with NumPy here, once; nothing loops over elements inside a
traced function.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .constraints import OnCircle, OnSurface, Pin, Rod
from .diagnostics import project
from .forces import Drag, Floor, Gravity, NBodyGravity, Springs
from .multipliers import MultiplierSolver
from .scene import Scene
from .state import State


def pendulum(
    length: float = 1.0,
    angle: float = np.pi / 2,
    g: float = 9.81,
    mass: float = 1.0,
    *,
    how: str = "rod",
):
    """A point pendulum released at rest at `angle` from the downward vertical.

    how: "rod" (a Rod to an immovable pivot particle: 2 particles), "circle" (a bead
    on a circular wire: 1 particle) or "pin" (a Rod to a movable particle held by a
    Pin: 2 particles). All three are the same pendulum.
    """
    bob = length * jnp.array([jnp.sin(angle), -jnp.cos(angle)])
    gravity = [Gravity([0.0, -g])]
    if how == "circle":
        scene = Scene(jnp.array([mass]), gravity, [OnCircle([0], [0.0, 0.0], length)])
        return scene, State(bob[None])
    q = jnp.stack([jnp.zeros(2), bob])
    if how == "rod":
        scene = Scene(jnp.array([jnp.inf, mass]), gravity, [Rod([0], [1], length)])
    elif how == "pin":
        scene = Scene(
            jnp.array([mass, mass]),
            gravity,
            [Pin([0], [0.0, 0.0]), Rod([0], [1], length)],
        )
    else:
        raise ValueError(f"how: expected 'rod', 'circle' or 'pin', got {how!r}")
    return scene, State(q)


def _multipliers(multipliers, solver):
    """The catalog's `multipliers=`, taking the deprecated `solver=` too."""
    if solver is None:
        return multipliers
    if multipliers is not None:
        raise TypeError("pass multipliers= only (solver= is its old name)")
    warnings.warn(
        "solver= is deprecated for the multiplier solve: use multipliers=",
        DeprecationWarning,
        stacklevel=3,
    )
    return solver


def chain(
    n: int = 8,
    length: float = 1.0,
    g: float = 9.81,
    mass: float = 1.0,
    *,
    angle: float = np.pi / 2,
    multipliers: MultiplierSolver | None = None,
    solver: MultiplierSolver | None = None,
):
    """n point masses hanging from an immovable pivot by n rods of `length`, released
    at rest straight out at `angle` from the downward vertical (n + 1 particles, 2D).
    """
    if int(n) != n or n < 1:
        raise ValueError(f"n: the number of links must be an int >= 1, got {n!r}")
    direction = jnp.array([np.sin(angle), -np.cos(angle)])
    q = length * jnp.arange(n + 1, dtype=float)[:, None] * direction
    masses = jnp.concatenate([jnp.array([jnp.inf]), jnp.full(n, float(mass))])
    rods = Rod(np.arange(n), np.arange(1, n + 1), length)
    scene = Scene(
        masses,
        [Gravity([0.0, -g])],
        [rods],
        multipliers=_multipliers(multipliers, solver),
    )
    return scene, State(q)


def double_pendulum(
    lengths=(1.0, 1.0),
    masses=(1.0, 1.0),
    angles=(np.pi / 2, np.pi / 2),
    g: float = 9.81,
):
    """Two rods from an immovable pivot, released at rest at `angles` (each from the
    downward vertical), 3 particles in 2D."""
    l1, l2 = lengths
    a1, a2 = angles
    p1 = l1 * np.array([np.sin(a1), -np.cos(a1)])
    p2 = p1 + l2 * np.array([np.sin(a2), -np.cos(a2)])
    q = jnp.asarray(np.stack([np.zeros(2), p1, p2]))
    scene = Scene(
        jnp.array([jnp.inf, masses[0], masses[1]]),
        [Gravity([0.0, -g])],
        [Rod([0, 1], [1, 2], jnp.array(lengths))],
    )
    return scene, State(q)


def spring(ks: float = 100.0, kd: float = 0.0, mass: float = 1.0, stretch: float = 0.1):
    """One particle on a damped spring to an immovable anchor, stretched along x
    by `stretch` from rest length 1: a harmonic oscillator of w = sqrt(ks / m)."""
    q = jnp.array([[0.0, 0.0], [1.0 + stretch, 0.0]])
    scene = Scene(jnp.array([jnp.inf, mass]), [Springs([0], [1], 1.0, ks, kd)])
    return scene, State(q)


def orbit(
    G: float = 1.0,
    masses=(1.0, 1e-3),
    a: float = 1.0,
    e: float = 0.5,
):
    """A two-body Kepler orbit of semi-major axis `a` and eccentricity `e`, started
    at periapsis, in the centre-of-mass frame; period 2 pi sqrt(a^3 / (G M))."""
    m1, m2 = masses
    M = m1 + m2
    r = a * (1 - e)
    speed = np.sqrt(G * M * (1 + e) / r)  # vis-viva at periapsis
    rel_q, rel_v = np.array([r, 0.0]), np.array([0.0, speed])
    q = np.stack([-m2 / M * rel_q, m1 / M * rel_q])
    v = np.stack([-m2 / M * rel_v, m1 / M * rel_v])
    scene = Scene(jnp.array(masses), [NBodyGravity(G)])
    return scene, State(jnp.asarray(q), jnp.asarray(v))


# ----------------------------------------------------------------------------------
# Cloth, wires, tinkertoys, jelly and clusters.


def _check_count(name: str, value, minimum: int) -> int:
    if isinstance(value, bool) or int(value) != value or value < minimum:
        raise ValueError(f"{name}: must be an int >= {minimum}, got {value!r}")
    return int(value)


def _check_positive(name: str, value) -> float:
    value = float(value)
    if not np.isfinite(value) or value <= 0:
        raise ValueError(f"{name}: must be a finite number > 0, got {value!r}")
    return value


def grid_edges(rows: int, cols: int, *, diagonals: bool = False):
    """Index pairs (i, j), each shape (e,), of a rows x cols grid whose particle
    (r, c) has index r * cols + c: horizontal and vertical neighbours, plus both
    diagonals of every cell when `diagonals`. Edges are listed row by row, then
    column by column, so each line of edges is a run of consecutive rows (what CG's
    chain preconditioner uses). Built with NumPy, no Python loop."""
    index = np.arange(rows * cols).reshape(rows, cols)
    pairs = [
        (index[:, :-1], index[:, 1:]),  # along a row
        (index[:-1, :].T, index[1:, :].T),  # down a column, column by column
    ]
    if diagonals:
        pairs += [(index[:-1, :-1], index[1:, 1:]), (index[:-1, 1:], index[1:, :-1])]
    i = np.concatenate([a.ravel() for a, _ in pairs])
    j = np.concatenate([b.ravel() for _, b in pairs])
    return i, j


def cloth(
    rows: int = 8,
    cols: int = 8,
    *,
    links: str = "rods",
    width: float = 1.0,
    bend: float = 0.5,
    mass: float = 1.0,
    g: float = 9.81,
    ks: float = 2000.0,
    kd: float = 0.2,
    drag: float = 0.0,
    multipliers: MultiplierSolver | None = None,
    solver: MultiplierSolver | None = None,
):
    """A square-meshed cloth in 3D, pinned at the two corners of its first row and
    released at rest from nearly level, so it falls and swings down like a curtain.

    rows, cols: particles along the depth (z) and the width (x); particle (r, c) is
    index r * cols + c, so the pins are particles 0 and cols - 1.
    links: "rods" (structural Rods: an inextensible cloth, one constraint per edge)
    or "springs" (structural and shear Springs of stiffness ks, damping kd: only
    the pins are constraints).
    width: the length of a row (and the mesh spacing is width / (cols - 1)).
    bend: the angle (radians) the rows turn through, the cloth curled like a
    hammock: it gives the pinned first row slack. A taut row of rods between two
    pins cannot sag at all (the rods' Jacobian rows turn parallel and the
    multiplier system singular), so rods need bend > 0.
    mass: the total mass, shared equally. drag: a viscous Drag coefficient (0: none).
    multipliers: the multiplier solve; default pj.Auto() (CG for big cloths).
    (solver= is its old name: deprecated.)
    Returns (scene, state0), q of shape (rows * cols, 3).
    """
    rows = _check_count("rows", rows, 2)
    cols = _check_count("cols", cols, 2)
    spacing = _check_positive("width", width) / (cols - 1)
    if links not in ("rods", "springs"):
        raise ValueError(f"links: expected 'rods' or 'springs', got {links!r}")
    bend = float(bend)
    if not (0 <= bend < 2 * np.pi) or (links == "rods" and bend == 0):
        raise ValueError(
            f"bend: must be in {'(0' if links == 'rods' else '[0'}, 2 pi) for "
            f"links={links!r}, got {bend!r}"
        )
    # Columns sit on a circular arc, so each row's rods are chords of exact length
    # `spacing`: the state starts on the constraint manifold.
    step = bend / (cols - 1)
    phi = (np.arange(cols) - (cols - 1) / 2) * step
    if bend > 0:
        radius = spacing / (2 * np.sin(step / 2))
        x, y = radius * np.sin(phi), radius * (1 - np.cos(phi))
    else:
        x, y = phi * 0 + (np.arange(cols) - (cols - 1) / 2) * spacing, phi * 0
    z = np.arange(rows) * spacing
    q = np.stack([np.tile(x, rows), np.tile(y, rows), np.repeat(z, cols)], axis=-1)
    n = rows * cols
    masses = jnp.full(n, _check_positive("mass", mass) / n)
    forces = [Gravity([0.0, -g, 0.0])]
    if drag:
        forces.append(Drag(drag))
    corners = np.array([0, cols - 1])
    constraints = [Pin(corners, q[corners])]
    if links == "rods":
        i, j = grid_edges(rows, cols)
        constraints.append(Rod(i, j, np.linalg.norm(q[i] - q[j], axis=-1)))
    else:
        i, j = grid_edges(rows, cols, diagonals=True)
        forces.append(Springs(i, j, np.linalg.norm(q[i] - q[j], axis=-1), ks, kd))
    scene = Scene(
        masses, forces, constraints, multipliers=_multipliers(multipliers, solver)
    )
    return scene, State(jnp.asarray(q))


# Wires: plain eqx.Modules so their parameters are leaves `jax.grad` reaches, and so
# `pj.plot` can draw the zero set phi(x) = 0.


class Parabola(eqx.Module):
    """The wire y = curvature x^2 / 2: phi(x) = y - curvature x^2 / 2."""

    curvature: Float[Array, ""]

    def __call__(self, x: Float[Array, " 2"]) -> Float[Array, ""]:
        return x[1] - 0.5 * self.curvature * x[0] ** 2


class Wave(eqx.Module):
    """The wire y = -amplitude cos(2 pi x / wavelength)."""

    amplitude: Float[Array, ""]
    wavelength: Float[Array, ""]

    def __call__(self, x):
        return x[1] + self.amplitude * jnp.cos(2 * jnp.pi * x[0] / self.wavelength)


class Ellipse(eqx.Module):
    """The wire (x / a)^2 + (y / b)^2 = 1, written as a length (to first order)."""

    a: Float[Array, ""]
    b: Float[Array, ""]

    def __call__(self, x):
        return (
            0.5
            * jnp.sqrt(self.a * self.b)
            * ((x[0] / self.a) ** 2 + (x[1] / self.b) ** 2 - 1)
        )


class FigureEight(eqx.Module):
    """The lemniscate of Gerono (x / a)^4 - (x / a)^2 + (y / b)^2 = 0: two lobes
    side by side that cross at the origin. At the crossing grad phi = 0 and the wire
    has no normal, so a bead must not reach it."""

    a: Float[Array, ""]
    b: Float[Array, ""]

    def __call__(self, x):
        u, w = x[0] / self.a, x[1] / self.b
        return self.b * (u**4 - u**2 + w**2)


def _wire(shape: str, size: float):
    """(phi, y(x) on the branch the bead starts on) for a named wire."""
    s = jnp.asarray(size, dtype=float)
    if shape == "parabola":
        return Parabola(1 / s), lambda x: 0.5 * x**2 / size
    if shape == "wave":
        amplitude, wavelength = 0.25 * size, size
        return Wave(
            0.25 * s, s
        ), lambda x: -amplitude * np.cos(2 * np.pi * x / wavelength)
    if shape == "ellipse":
        a, b = size, 0.5 * size
        return Ellipse(
            s, 0.5 * s
        ), lambda x: -b * np.sqrt(np.maximum(1 - (x / a) ** 2, 0))
    if shape == "figure8":
        # The lower arc of the right lobe: y = -b u sqrt(1 - u^2), u = x / a.
        return FigureEight(
            s, s
        ), lambda x: -size * (x / size) * np.sqrt(np.maximum(1 - (x / size) ** 2, 0))
    raise ValueError(
        f"shape: expected one of {', '.join(map(repr, WIRES))} or a function "
        f"phi(x: (2,)) -> (), got {shape!r}"
    )


WIRES = ("parabola", "wave", "ellipse", "figure8")


def bead_on_wire(
    shape: str | Callable = "parabola",
    x0: float = 0.8,
    g: float = 9.81,
    mass: float = 1.0,
    *,
    size: float = 1.0,
    speed: float = 0.0,
):
    """One bead sliding without friction on a wire phi(x) = 0 in 2D (pj.OnSurface),
    under gravity, started at x = x0 with `speed` along the wire.

    shape: "parabola" (y = x^2 / (2 size)), "wave" (y = -size/4 cos(2 pi x / size)),
    "ellipse" (semi-axes size and size/2; the bead starts on the lower half),
    "figure8" (a lemniscate of width 2 size; the bead starts on the lower arc of the
    right lobe, 0 < x0 < size, and must not have the energy to climb to the
    crossing at the origin, where the wire has no normal), or any function
    phi(x: (2,)) -> () (an eqx.Module keeps its parameters differentiable); the
    start is then (x0, 0) projected onto the wire.
    Returns (scene, state0), q of shape (1, 2).
    """
    size = _check_positive("size", size)
    gravity = [Gravity([0.0, -g])]
    masses = jnp.array([_check_positive("mass", mass)])
    if callable(shape):
        phi = shape
        guess = State(jnp.array([[float(x0), 0.0]]))
        q = project(Scene(masses, gravity, [OnSurface([0], phi)]), guess).q
    else:
        phi, y_of_x = _wire(shape, size)
        if shape in ("ellipse", "figure8") and not 0 < x0 < size:
            raise ValueError(
                f"x0: the {shape} wire's start must lie in (0, size) = (0, {size}), "
                f"got {x0!r}"
            )
        q = jnp.array([[float(x0), float(y_of_x(float(x0)))]])
    scene = Scene(masses, gravity, [OnSurface([0], phi)])
    normal = jax.grad(phi)(q[0])
    tangent = jnp.array([normal[1], -normal[0]]) / jnp.linalg.norm(normal)
    v = float(speed) * tangent[None]
    if shape == "figure8" and 0.5 * speed**2 + g * float(q[0, 1]) >= 0:
        raise ValueError(
            f"speed: a bead started at x0 = {x0} with speed {speed} could climb to "
            "the figure eight's crossing at the origin, where the wire has no "
            "normal; start lower or slower"
        )
    return scene, State(q, v)


def tinkertoy(
    side: float = 0.5,
    mass: float = 1.0,
    angle: float = np.pi / 3,
    g: float = 9.81,
    *,
    rod_length: float = 0.6,
):
    """A rigid equilateral triangle of three point masses held by three rods, hung
    by one vertex and released at rest at `angle` from the downward vertical.

    rod_length > 0: the vertex hangs by a fourth rod from an immovable pivot, a
    hinged rigid body that swings chaotically (4 particles, the pivot first).
    rod_length = 0: the vertex is pinned (pj.Pin) at the origin, a compound
    pendulum of small-angle period 2 pi sqrt(2 side / (sqrt(3) g)) (3 particles).
    mass: each vertex's mass. Returns (scene, state0), q of shape (3 or 4, 2).
    """
    side = _check_positive("side", side)
    if rod_length < 0:
        raise ValueError(f"rod_length: must be >= 0, got {rod_length!r}")
    down = np.array([np.sin(angle), -np.cos(angle)])
    across = np.array([-down[1], down[0]])
    top = rod_length * down
    # The far edge is perpendicular to the line from the hung vertex down its middle.
    height = side * np.sqrt(3) / 2
    tri = np.stack(
        [
            top,
            top + height * down + 0.5 * side * across,
            top + height * down - 0.5 * side * across,
        ]
    )
    m = _check_positive("mass", mass)
    gravity = [Gravity([0.0, -g])]
    if rod_length == 0:
        rods = Rod([0, 1, 2], [1, 2, 0], side)
        scene = Scene(jnp.full(3, m), gravity, [Pin([0], [0.0, 0.0]), rods])
        return scene, State(jnp.asarray(tri))
    q = np.concatenate([np.zeros((1, 2)), tri])
    rods = Rod([0, 1, 2, 3], [1, 2, 3, 1], np.array([rod_length, side, side, side]))
    scene = Scene(jnp.array([jnp.inf, m, m, m]), gravity, [rods])
    return scene, State(jnp.asarray(q))


def jelly(
    rows: int = 4,
    cols: int = 4,
    *,
    width: float = 0.6,
    mass: float = 1.0,
    ks: float = 400.0,
    kd: float = 0.0,
    g: float = 9.81,
    drop: float = 0.5,
    tilt: float = 0.3,
    floor_ks: float = 5e3,
):
    """A block of rows x cols particles joined by springs along every edge and both
    diagonals of every cell (so it keeps its shape and wobbles), dropped with a
    `tilt` (radians) from `drop` above a penalty Floor at y = 0, in 2D.

    width: the block's width; cells are square. mass: the total mass.
    ks, kd: the springs' stiffness and damping (kd = 0: energy is conserved).
    floor_ks: the floor's stiffness. Returns (scene, state0), q (rows * cols, 2).
    """
    rows = _check_count("rows", rows, 2)
    cols = _check_count("cols", cols, 2)
    spacing = _check_positive("width", width) / (cols - 1)
    r, c = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    local = np.stack([c.ravel() * spacing, r.ravel() * spacing], -1)
    local = local - local.mean(axis=0)
    rot = np.array([[np.cos(tilt), -np.sin(tilt)], [np.sin(tilt), np.cos(tilt)]])
    q = local @ rot.T
    q[:, 1] += drop - q[:, 1].min()
    i, j = grid_edges(rows, cols, diagonals=True)
    n = rows * cols
    forces = [
        Gravity([0.0, -g]),
        Springs(i, j, np.linalg.norm(q[i] - q[j], axis=-1), ks, kd),
        Floor(0.0, floor_ks),
    ]
    scene = Scene(jnp.full(n, _check_positive("mass", mass) / n), forces)
    return scene, State(jnp.asarray(q))


def nbody(
    n: int = 6,
    *,
    G: float = 1.0,
    mass: float = 0.02,
    central: float = 1.0,
    radius: float = 1.0,
    softening: float = 0.05,
    jitter: float = 0.05,
    seed: int = 0,
    d: int = 2,
):
    """A small gravitating cluster: a body of mass `central` at the centre and n - 1
    bodies of `mass` scattered in a disk (d = 2) or ball (d = 3) of `radius`, each
    started on a near-circular orbit about what lies inside its radius, plus a
    random velocity of `jitter` times that speed; in the centre-of-mass frame.

    central = 0 makes it an equal-mass cluster of n bodies of `mass` (which, like
    any small cluster, in time binds a pair and flings others out).
    softening: NBodyGravity's. seed: the random layout.
    Returns (scene, state0), q and v of shape (n, d).
    """
    n = _check_count("n", n, 2)
    if d not in (2, 3):
        raise ValueError(f"d: the dimension must be 2 or 3, got {d!r}")
    if not (np.isfinite(central) and central >= 0):
        raise ValueError(f"central: must be a finite mass >= 0, got {central!r}")
    rng = np.random.default_rng(seed)
    m = np.full(n, _check_positive("mass", mass))
    direction = rng.normal(size=(n, d))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    r = _check_positive("radius", radius) * rng.uniform(0.2, 1.0, size=n) ** (1 / d)
    if central > 0:
        m[0], r[0] = central, 0.0
    q = direction * r[:, None]
    # The mass inside each body's radius, and its own (exact for two bodies: the
    # relative orbit feels G (m1 + m2)), holds it on its orbit.
    inside = (m[None, :] * (r[None, :] < r[:, None])).sum(axis=1) + m
    far = r > 0  # the central body has no orbit
    speed = np.where(far, np.sqrt(G * inside / np.where(far, r, 1.0)), 0.0)
    if d == 2:
        tangent = np.stack([-q[:, 1], q[:, 0]], -1)
    else:
        tangent = np.cross(np.array([0.0, 0.0, 1.0]), q)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-12)
    v = tangent * speed[:, None]
    v += jitter * rng.normal(size=(n, d)) * speed[:, None]
    # The centre-of-mass frame: no drift of the whole cluster.
    q -= (m[:, None] * q).sum(axis=0) / m.sum()
    v -= (m[:, None] * v).sum(axis=0) / m.sum()
    scene = Scene(jnp.asarray(m), [NBodyGravity(G, softening)])
    return scene, State(jnp.asarray(q), jnp.asarray(v))


# ----------------------------------------------------------------------------------
# Driven scenes: constraints that depend on time.


class HoopPlane(eqx.Module):
    """phi(t, x) = n(t) . x, n(t) = (-sin wt, cos wt, 0): the plane of a hoop that
    spins at angular velocity w about the vertical z axis through its centre, the
    origin. A module, so `jax.grad` reaches w."""

    w: Float[Array, ""]

    def __call__(self, t, x):
        return -jnp.sin(self.w * t) * x[0] + jnp.cos(self.w * t) * x[1]


def hoop(
    w: float = 5.0,
    radius: float = 1.0,
    angle: float = 0.5,
    g: float = 9.81,
    mass: float = 1.0,
):
    """A bead on a circular hoop of `radius` spinning at angular velocity w about
    its vertical diameter (3D, z up, centre at the origin), released at `angle`
    from the bottom, moving with the hoop.

    Two constraints: the sphere |q| = radius (`OnCircle` in 3D) and the hoop's
    moving plane (`OnSurface` with `HoopPlane`, phi(t, x)). The bead's relative
    equilibrium is the bottom for w^2 <= g / radius and cos(angle) = g / (w^2
    radius) above it.
    """
    w = jnp.asarray(w, dtype=jnp.result_type(float))
    _check_positive("radius", radius)
    scene = Scene(
        jnp.array([mass]),
        [Gravity([0.0, 0.0, -g])],
        [OnCircle([0], [0.0, 0.0, 0.0], radius), OnSurface([0], HoopPlane(w))],
    )
    s, c = np.sin(angle), np.cos(angle)
    q = radius * jnp.array([[s, 0.0, -c]])
    v = jnp.stack([jnp.zeros(()), w * radius * s, jnp.zeros(())])[None]
    return scene, State(q, v)


class ShakenPivot(eqx.Module):
    """The pivot's path (0, a cos(W t)): shaken vertically with amplitude a and
    angular frequency W. A module, so `jax.grad` reaches a and W."""

    a: Float[Array, ""]
    W: Float[Array, ""]

    def __call__(self, t):
        return jnp.stack([jnp.zeros_like(t), self.a * jnp.cos(self.W * t)])


def kapitza(
    amplitude: float = 0.05,
    frequency: float = 150.0,
    length: float = 1.0,
    angle: float = 0.1,
    g: float = 9.81,
    mass: float = 1.0,
):
    """Kapitza's pendulum: a bob on a rod of `length` whose pivot is shaken
    vertically, (0, amplitude cos(frequency t)), released at rest `angle` from the
    upward vertical. The inverted position is stable when
    (amplitude frequency)^2 > 2 g length (the default: 56 > 19.6).

    One particle on a circle whose centre moves (`OnCircle` with center(t)).
    """
    _check_positive("length", length)
    pivot = ShakenPivot(
        jnp.asarray(amplitude, dtype=jnp.result_type(float)),
        jnp.asarray(frequency, dtype=jnp.result_type(float)),
    )
    scene = Scene(
        jnp.array([mass]), [Gravity([0.0, -g])], [OnCircle([0], pivot, length)]
    )
    bob = pivot(jnp.zeros(())) + length * jnp.array([np.sin(angle), np.cos(angle)])
    return scene, State(bob[None])
