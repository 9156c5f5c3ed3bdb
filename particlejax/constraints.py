"""Constraints C(q) = 0, or C(t, q) = 0 for a driven scene: vectorised blocks, met
exactly when every row is zero.

A constraint gives `residual(q) -> (m,)` (a driven one `residual_at(t, q)`).
Everything else the multiplier system needs (J, dC/dt, J^T lam, the second
derivative's terms) is derived once, here, by autodiff: nobody writes a Jacobian
or a time derivative by hand.

Two paths:
- the general one (`Implicit`, or any subclass of `Constraint`) differentiates the
  residual of all of q: a dense (m, n, d) Jacobian;
- a `LocalConstraint` (every library block) evaluates each element on the k
  particles it touches, gathered by index, so its Jacobian rows come from a vmapped
  local derivative over k*d coordinates and every product costs O(nnz).
Both linearise to the same `Rows`, so the solve never tells them apart.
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
from ._util import as_callable, small_sum, takes_time


class Rows(eqx.Module):
    """Constraint rows linearised at (q, v) (and t, for a driven block).

    C: residuals, shape (m,).
    Cdot: dC/dt = J v + dC/dt|_q, shape (m,) (J v for a block fixed in time).
    jdotv: the second total derivative less J a, d2C/dt2 - J a =
    Jdot v + 2 (dJ/dt) v + d2C/dt2|_q, shape (m,) (Jdot v for a fixed block).
    index: the particles each row touches, shape (m, k).
    G: the nonzero Jacobian entries, dC[a] / dq[index[a, c]], shape (m, k, d).
    """

    C: Float[Array, " m"]
    Cdot: Float[Array, " m"]
    jdotv: Float[Array, " m"]
    index: Int[Array, "m k"]
    G: Float[Array, "m k d"]


def _second_derivative(f, x, u):
    """(f(x), J u, Jdot u) with Jdot u = d/ds [J(x + s u) u] at s = 0: one jvp over
    another, so a user's residual needs no hand-written derivative."""

    def rate(x):
        return jax.jvp(f, (x,), (u,))

    (C, Cdot), (_, jdotv) = jax.jvp(rate, (x,), (u,))
    return C, Cdot, jdotv


def _second_total_derivative(f, t, x, u):
    """(f(t, x), dC/dt, d2C/dt2 - J a) along the motion (x + s u, t + s): the same
    nested jvp as `_second_derivative`, in (t, x) space along the direction (1, u),
    so the mixed term 2 (dJ/dt) u and the dt-dt term come out with Jdot u."""
    one = jnp.ones_like(t)

    def rate(t, x):
        return jax.jvp(f, (t, x), (one, u))

    (C, Cdot), (_, jdotv) = jax.jvp(rate, (t, x), (one, u))
    return C, Cdot, jdotv


def _time(block, t, dtype):
    """t as a scalar of the positions' dtype; a driven block needs it."""
    if t is None:
        raise ValueError(
            f"t: {type(block).__name__} depends on time, so its rows need the time t "
            "(pass t=...)"
        )
    return jnp.asarray(t, dtype)


class Constraint(eqx.Module):
    """Base class: a block of constraint rows C(q) = 0, shape (m,).

    A block fixed in time gives `residual(q)`. A driven one (C(t, q) = 0: a moving
    pin, a spinning wire) returns True from `depends_on_time` and gives
    `residual_at(t, q)`; its time derivatives come from autodiff like the rest.
    """

    @abc.abstractmethod
    def residual(self, q: Float[Array, "n d"]) -> Float[Array, " m"]:
        """C(q), shape (m,), from positions of shape (n, d)."""

    @property
    def depends_on_time(self) -> bool:
        """Whether C depends on t explicitly (a Python bool, fixed at construction)."""
        return False

    def residual_at(self, t, q: Float[Array, "n d"]) -> Float[Array, " m"]:
        """C(t, q), shape (m,); `residual(q)` for a block fixed in time."""
        return self.residual(q)

    def reaction(self, lam: Float[Array, " m"]):
        """What `pj.constraint_multipliers` reports for this block, from its
        multipliers lam, shape (m,): the block's constraint force is J^T lam. The
        general block reports lam itself; library blocks report forces (a pin's
        force on its particle, a rod's tension)."""
        return lam

    def linearize(self, q, v, t=None) -> Rows:
        """The rows at (q, v) (and time t, for a driven block), by differentiating
        the residual of all of q."""
        if self.depends_on_time:
            t = _time(self, t, q.dtype)
            C, Cdot, jdotv = _second_total_derivative(self.residual_at, t, q, v)
            G = jax.jacfwd(lambda q: self.residual_at(t, q))(q)
        else:
            C, Cdot, jdotv = _second_derivative(self.residual, q, v)
            G = jax.jacfwd(self.residual)(q)
        n = q.shape[0]
        index = jnp.broadcast_to(jnp.arange(n), (C.shape[0], n))
        return Rows(C, Cdot, jdotv, index, G)

    def _shape(self, n, d):
        q = jax.ShapeDtypeStruct((n, d), jnp.result_type(float))
        t = jax.ShapeDtypeStruct((), jnp.result_type(float))
        return jax.eval_shape(self.residual_at, t, q).shape

    def dimension(self) -> int | None:
        """The dimension d its arrays fix (pin points, circle centres), or None."""
        return None

    def size(self, n: int, d: int) -> int:
        """The number of rows m for a scene of n particles in d dimensions."""
        return self._shape(n, d)[0]

    def check(self, n: int, d: int | None = None) -> None:
        """Raise ValueError if the block does not fit a scene of n particles in d
        dimensions (d = None: before the dimension is known, indices only)."""
        if d is None:
            return
        shape = self._shape(n, d)
        if len(shape) != 1:
            raise ValueError(
                f"{type(self).__name__}: the residual must have shape (m,), got {shape}"
            )


def _element_rows(C, Cdot, jdotv, index, G) -> Rows:
    """Rows from per-element results: C, Cdot, jdotv of shape (E, r), index (E, k),
    G (E, r, k, d); element e's r rows follow one another."""
    E, r = C.shape
    k, d = G.shape[-2:]
    return Rows(
        C.reshape(E * r),
        Cdot.reshape(E * r),
        jdotv.reshape(E * r),
        jnp.repeat(index, r, axis=0),
        G.reshape(E * r, k, d),
    )


class LocalConstraint(Constraint):
    """A block of E elements, each touching k particles and giving r rows.

    Subclasses give `particles() -> (E, k)`, `params()` (a pytree with leading axis
    E, or None) and `local(x, p) -> (r,)` on the gathered positions x, shape (k, d).
    A driven block's parameters follow the time instead: it gives `params_at(t)`
    and `depends_on_time`; they are evaluated once per block, not per element.
    """

    @abc.abstractmethod
    def particles(self) -> Int[Array, "E k"]:
        """The particles of each element, shape (E, k)."""

    @abc.abstractmethod
    def local(self, x: Float[Array, "k d"], p) -> Float[Array, " r"]:
        """The r residuals of one element from its k particles' positions."""

    def params(self):
        """Per-element parameters, a pytree with leading axis E (or None)."""
        return None

    def params_at(self, t):
        """Per-element parameters at time t; `params()` for a block fixed in time."""
        return self.params()

    def rows_per_element(self, d: int) -> int:
        """r, the residuals of one element (found by tracing `local` once)."""
        k = self.particles().shape[1]
        x = jax.ShapeDtypeStruct((k, d), jnp.result_type(float))
        t = jax.ShapeDtypeStruct((), jnp.result_type(float))
        p = jax.tree_util.tree_map(
            lambda a: jax.ShapeDtypeStruct(a.shape[1:], a.dtype),
            jax.eval_shape(self.params_at, t),
        )
        return jax.eval_shape(self.local, x, p).shape[0]

    def size(self, n, d):
        return self.particles().shape[0] * self.rows_per_element(d)

    def residual(self, q):
        if self.depends_on_time:
            raise ValueError(
                f"{type(self).__name__} depends on time: call residual_at(t, q)"
            )
        return jax.vmap(self.local)(q[self.particles()], self.params()).reshape(-1)

    def residual_at(self, t, q):
        if not self.depends_on_time:
            return self.residual(q)
        p = self.params_at(jnp.asarray(t, q.dtype))
        return jax.vmap(self.local)(q[self.particles()], p).reshape(-1)

    def linearize(self, q, v, t=None) -> Rows:
        if self.depends_on_time:
            return self._linearize_driven(q, v, _time(self, t, q.dtype))
        index = self.particles()

        def element(x, u, p):
            f = lambda x: self.local(x, p)
            C, Cdot, jdotv = _second_derivative(f, x, u)
            return C, Cdot, jdotv, jax.jacfwd(f)(x)

        C, Cdot, jdotv, G = jax.vmap(element)(q[index], v[index], self.params())
        return _element_rows(C, Cdot, jdotv, index, G)

    def _linearize_driven(self, q, v, t) -> Rows:
        # The nested jvp runs over the whole block in (t, x): the parameters'
        # time derivatives are taken once, not once per element.
        index = self.particles()
        block = lambda t, x: jax.vmap(self.local)(x, self.params_at(t))
        C, Cdot, jdotv = _second_total_derivative(block, t, q[index], v[index])
        G = jax.vmap(jax.jacfwd(self.local))(q[index], self.params_at(t))
        return _element_rows(C, Cdot, jdotv, index, G)

    def check(self, n, d=None):
        _checks.check_range(f"{type(self).__name__}.i", self.particles(), n)


def _check_points(name: str, points) -> None:
    # The scene's dimension is checked when a state arrives; a point of any
    # dimension but 2 or 3 can never fit one.
    if points.shape[-1] not in (2, 3):
        raise ValueError(
            f"{name}: points must have 2 or 3 coordinates, got shape "
            f"{tuple(points.shape)}"
        )


def _squared_residual(offset, length):
    # (|x|^2 - L^2) / (2 L): equal to |x| - L to first order, so |C| reads as a length,
    # yet smooth everywhere (no sqrt, hence no NaN where |x| = 0).
    # Coordinate by coordinate (`small_sum`): vmapped over a cloth's rods, a
    # reduction over the size-d axis costs several times as much.
    return (small_sum(offset * offset) - length**2) / (2 * length)


def _schedule_shape(name, f):
    """The shape f(t) returns, for a drive given as a function of time."""
    t = jax.ShapeDtypeStruct((), jnp.result_type(float))
    try:
        out = jax.eval_shape(f, t)
    except Exception as e:  # the user's function: say which argument failed
        raise ValueError(f"{name}: calling it with a time t failed: {e}") from e
    _checks.real_output(name, out)
    return out.shape


def _is_drive(x) -> bool:
    return callable(x) and not isinstance(x, jax.Array)


class Pin(LocalConstraint):
    """Particle i[k] held at the point at[k]: C = q_i - at, d rows per pin.

    i: particle indices, shape (p,). at: points, shape (p, d) or (d,); or a
    function of time, at(t) -> (p, d) or (d,): a moving pin, C = q_i - at(t), whose
    velocity and acceleration come from autodiff (make `at` an `eqx.Module` for
    `jax.grad` to reach its parameters).
    Reaction (`pj.constraint_multipliers`): the force the pin exerts on each
    particle, shape (p, d), in newtons (lam itself, as J = I).
    """

    i: Int[Array, " p"]
    at: Float[Array, "p d"] | Callable

    def __init__(self, i, at):
        self.i = _checks.as_index("Pin.i", i)
        if _is_drive(at):
            self.at = as_callable("Pin.at", at)
            shape = _schedule_shape("Pin.at", self.at)
            if len(shape) not in (1, 2) or (
                len(shape) == 2 and shape[0] != self.i.shape[0]
            ):
                raise ValueError(
                    f"Pin.at: at(t) must return shape ({self.i.shape[0]}, d) or "
                    f"(d,), got {shape}"
                )
            if shape[-1] not in (2, 3):
                raise ValueError(
                    f"Pin.at: points must have 2 or 3 coordinates, got shape {shape}"
                )
            return
        at = _checks.as_float("Pin.at", at, ndim=(1, 2))
        if at.ndim == 1:
            at = _checks.broadcast(
                "Pin.at", at, (self.i.shape[0], at.shape[0]), "the pins"
            )
        if at.shape[0] != self.i.shape[0]:
            raise ValueError(
                f"Pin.at: shape {tuple(at.shape)} does not match Pin.i's "
                f"{self.i.shape[0]} particles"
            )
        _check_points("Pin.at", at)
        self.at = at

    @property
    def depends_on_time(self):
        return _is_drive(self.at)

    def rows_per_element(self, d):
        return d

    def dimension(self):
        if self.depends_on_time:
            return _schedule_shape("Pin.at", self.at)[-1]
        return self.at.shape[-1]

    def particles(self):
        return _checks.columns(self.i)

    def params(self):
        return None if self.depends_on_time else self.at

    def params_at(self, t):
        if not self.depends_on_time:
            return self.at
        at = self.at(t)
        return jnp.broadcast_to(at, (self.i.shape[0], at.shape[-1]))

    def local(self, x, at):
        return x[0] - at

    def reaction(self, lam):
        return lam.reshape(self.i.shape[0], self.dimension())

    def check(self, n, d=None):
        super().check(n, d)
        if d is not None and self.dimension() != d:
            raise ValueError(
                f"Pin.at: points of dimension {self.dimension()} in a scene of "
                f"dimension d = {d}"
            )
        i = _checks.values(self.i)
        if i is not None and np.unique(i).size != i.size:
            raise ValueError(
                "Pin.i: a particle is pinned twice; two pins of one particle "
                "conflict (or repeat each other): pin it once"
            )


def _per_element_schedule(name, f, shape, what):
    """Check at construction that a schedule f(t) returns () or `shape`."""
    out = _schedule_shape(name, f)
    if out not in ((), shape):
        raise ValueError(
            f"{name}: {name.split('.')[-1]}(t) must return shape () or {shape} "
            f"(one per {what}), got {out}"
        )
    return f


class Rod(LocalConstraint):
    """A rigid rod |q_i - q_j| = length between particles i[k] and j[k].

    i, j: particle indices, shape (r,). length: lengths > 0, shape (r,) or (); or
    a schedule length(t) -> (r,) or () (a rod that extends or retracts; it must
    stay > 0, which is the caller's to keep).
    The residual is (|q_i - q_j|^2 - length^2) / (2 length), |q_i - q_j| - length to
    first order.
    Reaction (`pj.constraint_multipliers`): each rod's tension in newtons, shape
    (r,), positive when the rod pulls its ends together (-lam: the force on q_i is
    lam (q_i - q_j) / length), negative when it pushes them apart.
    """

    i: Int[Array, " r"]
    j: Int[Array, " r"]
    length: Float[Array, " r"] | Callable

    def __init__(self, i, j, length):
        self.i = _checks.as_index("Rod.i", i)
        self.j = _checks.as_index("Rod.j", j)
        if self.j.shape != self.i.shape:
            raise ValueError(
                f"Rod.j: shape {tuple(self.j.shape)} must match Rod.i "
                f"{tuple(self.i.shape)}"
            )
        if _is_drive(length):
            self.length = _per_element_schedule(
                "Rod.length", as_callable("Rod.length", length), self.i.shape, "rod"
            )
        else:
            self.length = _checks.per_element(
                "Rod.length", length, self.i.shape, "rods", positive=True
            )

    @property
    def depends_on_time(self):
        return _is_drive(self.length)

    def rows_per_element(self, d):
        return 1

    def particles(self):
        return _checks.columns(self.i, self.j)

    def params(self):
        return None if self.depends_on_time else self.length

    def params_at(self, t):
        if not self.depends_on_time:
            return self.length
        return jnp.broadcast_to(self.length(t), self.i.shape)

    def local(self, x, length):
        return _squared_residual(x[0] - x[1], length)[None]

    def reaction(self, lam):
        return -lam

    def check(self, n, d=None):
        _checks.check_range("Rod.i", self.i, n)
        _checks.check_range("Rod.j", self.j, n)
        i, j = _checks.values(self.i), _checks.values(self.j)
        same = None if i is None or j is None else i == j
        if same is not None and same.any():
            k = int(np.argmax(same))
            raise ValueError(f"Rod: rod {k} joins particle {int(self.i[k])} to itself")


class OnCircle(LocalConstraint):
    """A bead i[k] on a circular wire (a sphere in 3D): |q_i - center| = radius.

    i: particle indices, shape (b,). center: shape (b, d) or (d,).
    radius: radii > 0, shape (b,) or ().
    Either may be a function of time instead, center(t) -> (b, d) or (d,),
    radius(t) -> (b,) or (): a wire that moves or breathes.
    Reaction (`pj.constraint_multipliers`): the wire's pull on each bead towards
    the centre, in newtons, shape (b,) (-lam, as for a rod to the centre; negative
    when the wire pushes the bead outward).
    """

    i: Int[Array, " b"]
    center: Float[Array, "b d"] | Callable
    radius: Float[Array, " b"] | Callable

    def __init__(self, i, center, radius):
        self.i = _checks.as_index("OnCircle.i", i)
        b = self.i.shape[0]
        if _is_drive(center):
            self.center = as_callable("OnCircle.center", center)
            shape = _schedule_shape("OnCircle.center", self.center)
            if len(shape) not in (1, 2) or (len(shape) == 2 and shape[0] != b):
                raise ValueError(
                    f"OnCircle.center: center(t) must return shape ({b}, d) or "
                    f"(d,), got {shape}"
                )
            if shape[-1] not in (2, 3):
                raise ValueError(
                    "OnCircle.center: points must have 2 or 3 coordinates, got "
                    f"shape {shape}"
                )
        else:
            center = _checks.as_float("OnCircle.center", center, ndim=(1, 2))
            if center.ndim == 1:
                center = _checks.broadcast(
                    "OnCircle.center", center, (b, center.shape[0]), "the beads"
                )
            if center.shape[0] != b:
                raise ValueError(
                    f"OnCircle.center: shape {tuple(center.shape)} does not match "
                    f"OnCircle.i's {b} beads"
                )
            _check_points("OnCircle.center", center)
            self.center = center
        if _is_drive(radius):
            self.radius = _per_element_schedule(
                "OnCircle.radius", as_callable("OnCircle.radius", radius), (b,), "bead"
            )
        else:
            self.radius = _checks.per_element(
                "OnCircle.radius", radius, (b,), "beads", positive=True
            )

    @property
    def depends_on_time(self):
        return _is_drive(self.center) or _is_drive(self.radius)

    def rows_per_element(self, d):
        return 1

    def particles(self):
        return _checks.columns(self.i)

    def params(self):
        return None if self.depends_on_time else (self.center, self.radius)

    def params_at(self, t):
        if not self.depends_on_time:
            return self.center, self.radius
        b = self.i.shape[0]
        center, radius = self.center, self.radius
        if _is_drive(center):
            c = center(t)
            center = jnp.broadcast_to(c, (b, c.shape[-1]))
        if _is_drive(radius):
            radius = jnp.broadcast_to(radius(t), (b,))
        return center, radius

    def dimension(self):
        if _is_drive(self.center):
            return _schedule_shape("OnCircle.center", self.center)[-1]
        return self.center.shape[-1]

    def local(self, x, p):
        center, radius = p
        return _squared_residual(x[0] - center, radius)[None]

    def reaction(self, lam):
        return -lam

    def check(self, n, d=None):
        super().check(n, d)
        if d is not None and self.dimension() != d:
            raise ValueError(
                f"OnCircle.center: dimension {self.dimension()} in a scene of "
                f"dimension d = {d}"
            )


class OnSurface(LocalConstraint):
    """Beads i[k] on the wire (2D) or surface (3D) phi(x) = 0, or phi(t, x) = 0 for
    a wire that moves (a spinning hoop, a shaken plate).

    i: particle indices, shape (b,). phi: a jnp function (d,) -> scalar, or
    (t, (d,)) -> scalar, shared by the beads; make it an `eqx.Module` for
    `jax.grad` to reach its parameters. phi(x) and phi(t, x) are told apart once,
    here, by the number of required positional arguments (one or two);
    depends_on_time=True or False says it where the signature cannot.
    grad phi must not vanish on the surface (there the wire has no normal).
    Reaction (`pj.constraint_multipliers`): lam, shape (b,): the force on bead k
    is lam[k] grad phi(q_i), so lam is in newtons per unit of |grad phi|.
    """

    i: Int[Array, " b"]
    phi: Callable
    time: bool = eqx.field(static=True)

    def __init__(self, i, phi, *, depends_on_time: bool | None = None):
        self.i = _checks.as_index("OnSurface.i", i)
        self.phi = as_callable("OnSurface.phi", phi)
        self.time = takes_time("OnSurface.phi", phi, depends_on_time)

    @property
    def depends_on_time(self):
        return self.time

    def rows_per_element(self, d):
        return 1

    def particles(self):
        return _checks.columns(self.i)

    def params_at(self, t):
        return jnp.broadcast_to(t, self.i.shape) if self.time else None

    def local(self, x, t):
        value = self.phi(t, x[0]) if self.time else self.phi(x[0])
        return jnp.reshape(value, (1,))

    def check(self, n, d=None):
        super().check(n, d)
        if d is None:
            return
        x = jax.ShapeDtypeStruct((d,), jnp.result_type(float))
        t = jax.ShapeDtypeStruct((), jnp.result_type(float))
        out = (
            jax.eval_shape(self.phi, t, x) if self.time else jax.eval_shape(self.phi, x)
        )
        _checks.real_output("OnSurface.phi", out)
        shape = out.shape
        if shape not in ((), (1,)):
            raise ValueError("OnSurface.phi must map a point of shape (d,) to a scalar")


class Implicit(Constraint):
    """Any constraint C = fn(q) = 0, or C = fn(t, q) = 0 (driven), fn: (n, d) -> (m,),
    a plain jnp function.

    fn(q) and fn(t, q) are told apart once, here, by the number of required
    positional arguments (one or two); depends_on_time=True or False says it
    where the signature cannot (`*args`, a callable without a readable signature).
    Takes the general path (a dense Jacobian over all of q); prefer a library block
    or a `LocalConstraint` subclass for large scenes.
    Reaction (`pj.constraint_multipliers`): lam, shape (m,); the force is J^T lam.
    """

    fn: Callable
    time: bool = eqx.field(static=True)

    def __init__(self, fn, *, depends_on_time: bool | None = None):
        self.fn = as_callable("Implicit.fn", fn)
        self.time = takes_time("Implicit.fn", fn, depends_on_time)

    @property
    def depends_on_time(self):
        return self.time

    def residual(self, q):
        if self.time:
            raise ValueError("Implicit.fn depends on time: call residual_at(t, q)")
        return jnp.reshape(self.fn(q), (-1,))

    def residual_at(self, t, q):
        if not self.time:
            return self.residual(q)
        return jnp.reshape(self.fn(jnp.asarray(t, q.dtype), q), (-1,))

    def check(self, n, d=None):
        if d is None:
            return
        q = jax.ShapeDtypeStruct((n, d), jnp.result_type(float))
        t = jax.ShapeDtypeStruct((), jnp.result_type(float))
        out = jax.eval_shape(self.fn, t, q) if self.time else jax.eval_shape(self.fn, q)
        _checks.real_output("Implicit.fn", out)
        if out.ndim > 1:
            raise ValueError(
                f"Implicit.fn must return shape (m,) (or a scalar), got {out.shape}"
            )
