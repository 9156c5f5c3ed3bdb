"""A catalog of scenes. Each function returns (scene, state0), minimal: 2D where 2D
suffices, with the physical parameters as arguments."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .constraints import OnCircle, Pin, Rod
from .forces import Gravity, NBodyGravity, Springs
from .multipliers import Dense, MultiplierSolver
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


def chain(
    n: int = 8,
    length: float = 1.0,
    g: float = 9.81,
    mass: float = 1.0,
    *,
    angle: float = np.pi / 2,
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
    rods = Rod(jnp.arange(n), jnp.arange(1, n + 1), length)
    scene = Scene(masses, [Gravity([0.0, -g])], [rods], solver=solver or Dense())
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
