"""Forces: vectorised blocks, one object for any number of springs or bodies.

A force gives `force(t, q, v, mass) -> (n, d)`; a conservative one also gives
`potential(q, mass) -> ()`, so `pj.energy` can add the potentials up (a driven
one, whose potential moves with time, `potential_at(t, q, mass)` and
`depends_on_time`). Every numeric field is an array leaf, so `jax.grad` reaches
it.
"""

from __future__ import annotations

import abc
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from . import _checks
from ._util import as_callable, finite_mass, safe_norm, small_sum, takes_time


class Force(eqx.Module):
    """Base class. Subclasses implement `force` and, if conservative, `potential`."""

    @abc.abstractmethod
    def force(self, t, q, v, mass) -> Float[Array, "n d"]:
        """The generalised force on every particle.

        t: time, shape (). q, v: positions and velocities, shape (n, d).
        mass: shape (n,), `inf` for immovable particles.
        """

    def potential(self, q, mass) -> Float[Array, ""] | None:
        """Potential energy, shape (); None for forces without one (drag)."""
        return None

    @property
    def depends_on_time(self) -> bool:
        """Whether the force's potential depends on t explicitly (a Python bool,
        fixed at construction)."""
        return False

    def potential_at(self, t, q, mass) -> Float[Array, ""] | None:
        """Potential energy at time t, shape (); `potential(q, mass)` for a force
        fixed in time."""
        return self.potential(q, mass)

    def check(self, n: int, d: int | None = None) -> None:
        """Raise ValueError if the block does not fit a scene of n particles in d
        dimensions (d = None: before the dimension is known, indices only)."""

    def dimension(self) -> int | None:
        """The dimension d its arrays fix, or None when they fix none."""
        return None

    def work_bytes(self, n: int, d: int, itemsize: int) -> int:
        """The memory one evaluation of the force holds at once beyond q, v and the
        result, in bytes (an O(n^2) pass's pair arrays), for n particles in d
        dimensions of itemsize bytes; what `pj.simulate` checks before compiling."""
        return 0


class Gravity(Force):
    """Uniform gravitational acceleration: F_i = m_i g, U = -sum_i m_i g . q_i.

    g: acceleration, shape (d,). Immovable particles feel none.
    """

    g: Float[Array, " d"]

    def __init__(self, g=(0.0, -9.81)):
        self.g = _checks.as_float("Gravity.g", g, ndim=1)
        if self.g.shape[0] not in (2, 3):
            raise ValueError(
                f"Gravity.g: expected an acceleration of 2 or 3 components, got "
                f"shape {tuple(self.g.shape)}"
            )

    def force(self, t, q, v, mass):
        return finite_mass(mass)[:, None] * self.g

    def dimension(self):
        return self.g.shape[-1]

    def potential(self, q, mass):
        return -jnp.sum(finite_mass(mass) * (q @ self.g))

    def check(self, n, d=None):
        if d is not None and self.g.shape != (d,):
            raise ValueError(
                f"Gravity.g: shape {tuple(self.g.shape)} does not match the scene's "
                f"dimension d = {d}"
            )


class Drag(Force):
    """Viscous drag F_i = -kd v_i.

    kd: drag coefficient >= 0, shape () or (n,).
    """

    kd: Float[Array, "*n"]

    def __init__(self, kd=0.1):
        self.kd = _checks.as_float("Drag.kd", kd, ndim=(0, 1))
        _checks.check_nonnegative("Drag.kd", self.kd)

    def force(self, t, q, v, mass):
        kd = self.kd if self.kd.ndim == 0 else self.kd[:, None]
        return -kd * v

    def check(self, n, d=None):
        if self.kd.ndim == 1 and self.kd.shape != (n,):
            raise ValueError(
                f"Drag.kd: shape {tuple(self.kd.shape)} must be () or ({n},)"
            )


class Springs(Force):
    """Damped springs between particles i[k] and j[k] (Witkin and Baraff):

        l = q_i - q_j,  F_i = -[ks (|l| - rest) + kd (l_dot . l) / |l|] l / |l|,
        F_j = -F_i,     U = sum_k ks/2 (|l| - rest)^2.

    i, j: particle indices, shape (s,). rest: rest lengths >= 0, shape (s,) or ().
    ks: stiffness >= 0, shape (s,) or (). kd: damping >= 0, shape (s,) or ().
    A spring whose ends coincide has no direction and pushes nothing (finite, and
    so is its derivative).

    incidence: built from i and j at construction, shape (degree, m) with m =
    max(i, j) + 1: column p lists the spring ends at particle p (k for spring k's
    i end, s + k for its j end, 2 s for an empty slot), so the forces are summed
    per particle by `degree` gathers instead of a scatter-add, which XLA's CPU
    back end runs serially. None (the scatter-add) when i or j are traced at
    construction, or when the table would pad the 2 s ends by more than about 2x
    (one particle with many springs). Rebuild a Springs (do not `eqx.tree_at` its
    i or j) to change its topology: `check` refuses a table that no longer
    matches.
    """

    i: Int[Array, " s"]
    j: Int[Array, " s"]
    rest: Float[Array, " s"]
    ks: Float[Array, " s"]
    kd: Float[Array, " s"]
    incidence: Int[Array, "degree m"] | None

    def __init__(self, i, j, rest, ks, kd=0.0):
        self.i = _checks.as_index("Springs.i", i)
        self.j = _checks.as_index("Springs.j", j)
        s = (self.i.shape[0],)
        if self.j.shape != s:
            raise ValueError(
                f"Springs.j: shape {tuple(self.j.shape)} must match Springs.i {s}"
            )
        self.rest = _checks.per_element("Springs.rest", rest, s, "springs")
        self.ks = _checks.per_element("Springs.ks", ks, s, "springs")
        self.kd = _checks.per_element("Springs.kd", kd, s, "springs")
        table = _incidence(_checks.values(self.i), _checks.values(self.j))
        self.incidence = None if table is None else _checks.to_device(table)

    def _extension(self, q):
        l = q[self.i] - q[self.j]
        length = safe_norm(l)
        unit = l / jnp.where(length > 0, length, 1.0)[:, None]
        return l, length, unit

    def force(self, t, q, v, mass):
        n, d = q.shape
        # Gathered apart: XLA drops the gathers of a v of zeros, which
        # SemiImplicitEuler passes (the forces of its position half).
        l, l_dot = q[self.i] - q[self.j], v[self.i] - v[self.j]
        length = safe_norm(l)
        unit = l * (1.0 / jnp.where(length > 0, length, 1.0))[:, None]
        rate = small_sum(l_dot * unit)
        f = -(self.ks * (length - self.rest) + self.kd * rate)[:, None] * unit
        if self.incidence is None:
            return jnp.zeros_like(q).at[self.i].add(f).at[self.j].add(-f)
        m = self.incidence.shape[1]
        if m > n:
            raise ValueError(
                f"Springs.i: particle index {m - 1} out of range for a scene of "
                f"{n} particles"
            )
        by_end = jnp.concatenate([f, -f, jnp.zeros((1, d), f.dtype)])
        total = by_end[self.incidence[0]]
        for slot in self.incidence[1:]:  # the table's rows: the largest degree
            total = total + by_end[slot]
        return jnp.concatenate([total, jnp.zeros((n - m, d), f.dtype)])

    def potential(self, q, mass):
        _, length, _ = self._extension(q)
        return 0.5 * jnp.sum(self.ks * (length - self.rest) ** 2)

    def check(self, n, d=None):
        _checks.check_range("Springs.i", self.i, n)
        _checks.check_range("Springs.j", self.j, n)
        i, j = _checks.values(self.i), _checks.values(self.j)
        same = None if i is None or j is None else i == j
        if same is not None and same.any():
            k = int(np.argmax(same))
            raise ValueError(
                f"Springs: spring {k} joins particle {int(self.i[k])} to itself"
            )
        table = None if self.incidence is None else _checks.values(self.incidence)
        if i is not None and j is not None and table is not None:
            if not _lists_ends(table, i, j):
                raise ValueError(
                    "Springs.incidence: does not match Springs.i and Springs.j (were "
                    "they replaced with eqx.tree_at?); build a new pj.Springs(i, j, "
                    "...) for a new topology"
                )


def _incidence(i: np.ndarray | None, j: np.ndarray | None) -> np.ndarray | None:
    """The spring ends at each particle, shape (degree, max(i, j) + 1): entry
    [r, p] is k for spring k's i end at p, s + k for its j end, 2 s when p has
    fewer than r + 1 ends. None when i or j are traced (no values to build from)
    or when the table would be more than about twice the 2 s ends it lists."""
    if i is None or j is None or i.size == 0:
        return None
    s = i.size
    ends = np.concatenate([i, j]).astype(np.int64)
    order = np.argsort(ends, kind="stable")
    sorted_ends = ends[order]
    m = int(sorted_ends[-1]) + 1
    counts = np.bincount(sorted_ends, minlength=m)
    degree = int(counts.max())
    if degree * m > 2 * (2 * s + m):
        return None
    first = np.cumsum(counts) - counts  # where each particle's ends begin
    rank = np.arange(2 * s) - first[sorted_ends]
    table = np.full((degree, m), 2 * s, np.int32)
    table[rank, sorted_ends] = order
    return table


def _lists_ends(table: np.ndarray, i: np.ndarray, j: np.ndarray) -> bool:
    """Whether `table` (an `_incidence`) lists every end of springs (i, j) once, in
    its particle's column."""
    ends = np.concatenate([i, j])
    listed = table < ends.size
    entries = table[listed]
    column = np.broadcast_to(np.arange(table.shape[1]), table.shape)[listed]
    return (
        entries.size == ends.size
        and np.array_equal(np.sort(entries), np.arange(ends.size))
        and np.array_equal(ends[entries], column)
    )


class NBodyGravity(Force):
    """Newtonian attraction between every pair of particles, O(n^2):

        F_i = sum_j G m_i m_j (q_j - q_i) / (|q_j - q_i|^2 + softening^2)^(3/2),
        U = -sum_{i<j} G m_i m_j / sqrt(|q_j - q_i|^2 + softening^2).

    G: gravitational constant > 0, shape (). softening: length >= 0, shape ().
    Immovable (infinite-mass) particles neither attract nor are attracted; give a
    fixed attractor a large finite mass instead.
    """

    G: Float[Array, ""]
    softening: Float[Array, ""]

    def __init__(self, G=1.0, softening=0.0):
        self.G = _checks.as_float("NBodyGravity.G", G, ndim=0)
        self.softening = _checks.as_float("NBodyGravity.softening", softening, ndim=0)
        _checks.check_positive("NBodyGravity.G", self.G)
        _checks.check_nonnegative("NBodyGravity.softening", self.softening)

    def _pairs(self, q, mass):
        m = finite_mass(mass)
        r = q[None, :, :] - q[:, None, :]  # r[i, j] = q_j - q_i
        n = q.shape[0]
        other = ~jnp.eye(n, dtype=bool)
        d2 = jnp.sum(r * r, axis=-1) + self.softening**2
        d2 = jnp.where(other, d2, 1.0)  # the self-pair never divides by zero
        mm = jnp.where(other, self.G * m[:, None] * m[None, :], 0.0)
        return r, d2, mm

    def work_bytes(self, n, d, itemsize):
        # r (n, n, d), d2, mm and the weights (n, n) each, and the mask (n, n).
        return n * n * ((d + 3) * itemsize + 1)

    def force(self, t, q, v, mass):
        r, d2, mm = self._pairs(q, mass)
        return jnp.sum((mm / (d2 * jnp.sqrt(d2)))[..., None] * r, axis=1)

    def potential(self, q, mass):
        _, d2, mm = self._pairs(q, mass)
        return -0.5 * jnp.sum(mm / jnp.sqrt(d2))


class Potential(Force):
    """A force from any energy: F = -grad U(q), U: (n, d) -> scalar; or from an
    energy that moves with time, U(t, q) (F = -grad_q U(t, q)).

    U: a jnp function; to let `jax.grad` reach its parameters, make U an
    `eqx.Module` with those parameters as fields (a closure hides them).
    U(q) and U(t, q) are told apart once, here, by the number of required
    positional arguments (one or two); depends_on_time=True or False says it where
    the signature cannot.
    """

    U: Callable
    time: bool = eqx.field(static=True)

    def __init__(self, U, *, depends_on_time: bool | None = None):
        self.U = as_callable("Potential.U", U)
        self.time = takes_time("Potential.U", U, depends_on_time)

    @property
    def depends_on_time(self):
        return self.time

    def _U(self, t, q):
        return self.U(jnp.asarray(t, q.dtype), q) if self.time else self.U(q)

    def force(self, t, q, v, mass):
        return -jax.grad(lambda q: self._U(t, q))(q)

    def potential(self, q, mass):
        if self.time:
            raise ValueError("Potential.U depends on time: call potential_at(t, q, m)")
        return self.U(q)

    def potential_at(self, t, q, mass):
        return self._U(t, q)

    def check(self, n, d=None):
        if d is None:
            return
        q = jax.ShapeDtypeStruct((n, d), jnp.result_type(float))
        t = jax.ShapeDtypeStruct((), jnp.result_type(float))
        out = jax.eval_shape(self.U, t, q) if self.time else jax.eval_shape(self.U, q)
        _checks.real_output("Potential.U", out)
        shape = out.shape
        if shape != ():
            raise ValueError(f"Potential.U must return a scalar, got shape {shape}")


def _is_drive(x) -> bool:
    return callable(x) and not isinstance(x, jax.Array)


class Tether(Force):
    """Zero-length damped springs from particles i[k] to points target[k] that may
    move: how a mouse pulls a particle.

        F_i = -ks (q_i - p) - kd (v_i - p'),   U = sum_k ks/2 |q_i - p|^2,

    with p = target(t) and its velocity p' from autodiff.
    i: particle indices, shape (k,) (a particle may have several tethers).
    target: points, shape (k, d) or (d,), or a function of time target(t) ->
    (k, d) or (d,) (make it an `eqx.Module` for `jax.grad` to reach its
    parameters). ks: stiffness >= 0, kd: damping >= 0, each shape (k,) or ().
    The damper acts on the velocity relative to the target; its power is not the
    drive's (`pj.drive_power` counts dU/dt only), it is a non-conservative force.
    """

    i: Int[Array, " k"]
    target: Float[Array, "k d"] | Callable
    ks: Float[Array, " k"]
    kd: Float[Array, " k"]

    def __init__(self, i, target, ks, kd=0.0):
        self.i = _checks.as_index("Tether.i", i)
        k = self.i.shape[0]
        if _is_drive(target):
            self.target = as_callable("Tether.target", target)
            t = jax.ShapeDtypeStruct((), jnp.result_type(float))
            try:
                out = jax.eval_shape(self.target, t)
            except Exception as e:
                raise ValueError(
                    f"Tether.target: calling it with a time t failed: {e}"
                ) from e
            _checks.real_output("Tether.target", out)
            shape = out.shape
        else:
            self.target = _checks.as_float("Tether.target", target, ndim=(1, 2))
            shape = self.target.shape
        if len(shape) not in (1, 2) or (len(shape) == 2 and shape[0] != k):
            raise ValueError(
                f"Tether.target: expected points of shape ({k}, d) or (d,), got {shape}"
            )
        if shape[-1] not in (2, 3):
            raise ValueError(
                f"Tether.target: points must have 2 or 3 coordinates, got {shape}"
            )
        self.ks = _checks.per_element("Tether.ks", ks, (k,), "tethers")
        self.kd = _checks.per_element("Tether.kd", kd, (k,), "tethers")

    @property
    def depends_on_time(self):
        return _is_drive(self.target)

    def _points(self, t, dtype):
        """(p, p'), shape (k, d) each."""
        k = self.i.shape[0]
        if not self.depends_on_time:
            p = jnp.broadcast_to(self.target, (k, self.target.shape[-1]))
            return p, jnp.zeros_like(p)
        t = jnp.asarray(t, dtype)
        p, dp = jax.jvp(self.target, (t,), (jnp.ones_like(t),))
        shape = (k, p.shape[-1])
        return jnp.broadcast_to(p, shape), jnp.broadcast_to(dp, shape)

    def force(self, t, q, v, mass):
        p, dp = self._points(t, q.dtype)
        f = -self.ks[:, None] * (q[self.i] - p) - self.kd[:, None] * (v[self.i] - dp)
        return jnp.zeros_like(q).at[self.i].add(f)

    def potential(self, q, mass):
        if self.depends_on_time:
            raise ValueError("Tether.target depends on time: call potential_at(t, ...)")
        return self.potential_at(0.0, q, mass)

    def potential_at(self, t, q, mass):
        p, _ = self._points(t, q.dtype)
        return 0.5 * jnp.sum(self.ks * jnp.sum((q[self.i] - p) ** 2, axis=-1))

    def dimension(self):
        if self.depends_on_time:
            t = jax.ShapeDtypeStruct((), jnp.result_type(float))
            return jax.eval_shape(self.target, t).shape[-1]
        return self.target.shape[-1]

    def check(self, n, d=None):
        _checks.check_range("Tether.i", self.i, n)
        if d is not None and self.dimension() != d:
            raise ValueError(
                f"Tether.target: points of dimension {self.dimension()} in a scene "
                f"of dimension d = {d}"
            )


class Floor(Force):
    """A penalty floor y = height (axis 1): a one-sided spring of stiffness ks that
    pushes particles up out of y < height,

        U = ks / 2 sum_i min(y_i - height, 0)^2,   F_i = -ks min(y_i - height, 0) e_y.

    height: shape (); ks: stiffness >= 0, shape ().
    """

    height: Float[Array, ""]
    ks: Float[Array, ""]

    def __init__(self, height=0.0, ks=5e3):
        self.height = _checks.as_float("Floor.height", height, ndim=0)
        self.ks = _checks.as_float("Floor.ks", ks, ndim=0)
        _checks.check_nonnegative("Floor.ks", self.ks)

    def force(self, t, q, v, mass):
        depth = jnp.minimum(q[:, 1] - self.height, 0.0)
        return jnp.zeros_like(q).at[:, 1].set(-self.ks * depth)

    def potential(self, q, mass):
        depth = jnp.minimum(q[:, 1] - self.height, 0.0)
        return 0.5 * self.ks * jnp.sum(depth**2)
