"""Constraints C(q) = 0: vectorised blocks, met exactly when every row is zero.

A constraint gives `residual(q) -> (m,)`. Everything else the multiplier system
needs (J, J v, J^T lam, Jdot v) is derived once, here, by autodiff: nobody writes
a Jacobian by hand.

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
from ._util import as_callable


class Rows(eqx.Module):
    """Constraint rows linearised at (q, v).

    C: residuals, shape (m,).  Cdot = J v, shape (m,).  jdotv = Jdot v, shape (m,).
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


class Constraint(eqx.Module):
    """Base class: a block of constraint rows C(q) = 0, shape (m,)."""

    @abc.abstractmethod
    def residual(self, q: Float[Array, "n d"]) -> Float[Array, " m"]:
        """C(q), shape (m,), from positions of shape (n, d)."""

    def linearize(self, q, v) -> Rows:
        """The rows at (q, v), by differentiating the residual of all of q."""
        C, Cdot, jdotv = _second_derivative(self.residual, q, v)
        G = jax.jacfwd(self.residual)(q)
        n = q.shape[0]
        index = jnp.broadcast_to(jnp.arange(n), (C.shape[0], n))
        return Rows(C, Cdot, jdotv, index, G)

    def dimension(self) -> int | None:
        """The dimension d its arrays fix (pin points, circle centres), or None."""
        return None

    def size(self, n: int, d: int) -> int:
        """The number of rows m for a scene of n particles in d dimensions."""
        q = jax.ShapeDtypeStruct((n, d), jnp.result_type(float))
        return jax.eval_shape(self.residual, q).shape[0]

    def check(self, n: int, d: int | None = None) -> None:
        """Raise ValueError if the block does not fit a scene of n particles in d
        dimensions (d = None: before the dimension is known, indices only)."""
        if d is None:
            return
        q = jax.ShapeDtypeStruct((n, d), jnp.result_type(float))
        out = jax.eval_shape(self.residual, q)
        if out.ndim != 1:
            raise ValueError(
                f"{type(self).__name__}: the residual must have shape (m,), "
                f"got {out.shape}"
            )


class LocalConstraint(Constraint):
    """A block of E elements, each touching k particles and giving r rows.

    Subclasses give `particles() -> (E, k)`, `params()` (a pytree with leading axis
    E, or None) and `local(x, p) -> (r,)` on the gathered positions x, shape (k, d).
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

    def rows_per_element(self, d: int) -> int:
        """r, the residuals of one element (found by tracing `local` once)."""
        k = self.particles().shape[1]
        x = jax.ShapeDtypeStruct((k, d), jnp.result_type(float))
        p = jax.tree_util.tree_map(
            lambda a: jax.ShapeDtypeStruct(a.shape[1:], a.dtype), self.params()
        )
        return jax.eval_shape(self.local, x, p).shape[0]

    def size(self, n, d):
        return self.particles().shape[0] * self.rows_per_element(d)

    def residual(self, q):
        return jax.vmap(self.local)(q[self.particles()], self.params()).reshape(-1)

    def linearize(self, q, v) -> Rows:
        index = self.particles()

        def element(x, u, p):
            f = lambda x: self.local(x, p)
            C, Cdot, jdotv = _second_derivative(f, x, u)
            return C, Cdot, jdotv, jax.jacfwd(f)(x)

        C, Cdot, jdotv, G = jax.vmap(element)(q[index], v[index], self.params())
        E, r = C.shape
        k, d = G.shape[-2:]
        return Rows(
            C.reshape(E * r),
            Cdot.reshape(E * r),
            jdotv.reshape(E * r),
            jnp.repeat(index, r, axis=0),
            G.reshape(E * r, k, d),
        )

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
    return (jnp.sum(offset * offset) - length**2) / (2 * length)


class Pin(LocalConstraint):
    """Particle i[k] held at the point at[k]: C = q_i - at, d rows per pin.

    i: particle indices, shape (p,). at: points, shape (p, d) or (d,).
    """

    i: Int[Array, " p"]
    at: Float[Array, "p d"]

    def __init__(self, i, at):
        self.i = _checks.as_index("Pin.i", i)
        at = _checks.as_float("Pin.at", at, ndim=(1, 2))
        if at.ndim == 1:
            at = jnp.broadcast_to(at, (self.i.shape[0], at.shape[0]))
        if at.shape[0] != self.i.shape[0]:
            raise ValueError(
                f"Pin.at: shape {tuple(at.shape)} does not match Pin.i's "
                f"{self.i.shape[0]} particles"
            )
        _check_points("Pin.at", at)
        self.at = at

    def rows_per_element(self, d):
        return d

    def dimension(self):
        return self.at.shape[-1]

    def particles(self):
        return self.i[:, None]

    def params(self):
        return self.at

    def local(self, x, at):
        return x[0] - at

    def check(self, n, d=None):
        super().check(n, d)
        if d is not None and self.at.shape[-1] != d:
            raise ValueError(
                f"Pin.at: points of dimension {self.at.shape[-1]} in a scene of "
                f"dimension d = {d}"
            )
        i = _checks.values(self.i)
        if i is not None and np.unique(i).size != i.size:
            raise ValueError(
                "Pin.i: a particle is pinned twice; two pins of one particle "
                "conflict (or repeat each other): pin it once"
            )


class Rod(LocalConstraint):
    """A rigid rod |q_i - q_j| = length between particles i[k] and j[k].

    i, j: particle indices, shape (r,). length: lengths > 0, shape (r,) or ().
    The residual is (|q_i - q_j|^2 - length^2) / (2 length), |q_i - q_j| - length to
    first order.
    """

    i: Int[Array, " r"]
    j: Int[Array, " r"]
    length: Float[Array, " r"]

    def __init__(self, i, j, length):
        self.i = _checks.as_index("Rod.i", i)
        self.j = _checks.as_index("Rod.j", j)
        if self.j.shape != self.i.shape:
            raise ValueError(
                f"Rod.j: shape {tuple(self.j.shape)} must match Rod.i "
                f"{tuple(self.i.shape)}"
            )
        self.length = _checks.per_element(
            "Rod.length", length, self.i.shape, "rods", positive=True
        )

    def rows_per_element(self, d):
        return 1

    def particles(self):
        return jnp.stack([self.i, self.j], axis=1)

    def params(self):
        return self.length

    def local(self, x, length):
        return _squared_residual(x[0] - x[1], length)[None]

    def check(self, n, d=None):
        _checks.check_range("Rod.i", self.i, n)
        _checks.check_range("Rod.j", self.j, n)
        same = _checks.values(self.i == self.j)
        if same is not None and same.any():
            k = int(np.argmax(same))
            raise ValueError(f"Rod: rod {k} joins particle {int(self.i[k])} to itself")


class OnCircle(LocalConstraint):
    """A bead i[k] on a circular wire (a sphere in 3D): |q_i - center| = radius.

    i: particle indices, shape (b,). center: shape (b, d) or (d,).
    radius: radii > 0, shape (b,) or ().
    """

    i: Int[Array, " b"]
    center: Float[Array, "b d"]
    radius: Float[Array, " b"]

    def __init__(self, i, center, radius):
        self.i = _checks.as_index("OnCircle.i", i)
        center = _checks.as_float("OnCircle.center", center, ndim=(1, 2))
        b = self.i.shape[0]
        if center.ndim == 1:
            center = jnp.broadcast_to(center, (b, center.shape[0]))
        if center.shape[0] != b:
            raise ValueError(
                f"OnCircle.center: shape {tuple(center.shape)} does not match "
                f"OnCircle.i's {b} beads"
            )
        _check_points("OnCircle.center", center)
        self.center = center
        self.radius = _checks.per_element(
            "OnCircle.radius", radius, (b,), "beads", positive=True
        )

    def rows_per_element(self, d):
        return 1

    def particles(self):
        return self.i[:, None]

    def params(self):
        return self.center, self.radius

    def dimension(self):
        return self.center.shape[-1]

    def local(self, x, p):
        center, radius = p
        return _squared_residual(x[0] - center, radius)[None]

    def check(self, n, d=None):
        super().check(n, d)
        if d is not None and self.center.shape[-1] != d:
            raise ValueError(
                f"OnCircle.center: dimension {self.center.shape[-1]} in a scene of "
                f"dimension d = {d}"
            )


class OnSurface(LocalConstraint):
    """Beads i[k] on the wire (2D) or surface (3D) phi(x) = 0.

    i: particle indices, shape (b,). phi: a jnp function (d,) -> scalar, shared by
    the beads; make it an `eqx.Module` for `jax.grad` to reach its parameters.
    grad phi must not vanish on the surface (there the wire has no normal).
    """

    i: Int[Array, " b"]
    phi: Callable

    def __init__(self, i, phi):
        self.i = _checks.as_index("OnSurface.i", i)
        self.phi = as_callable("OnSurface.phi", phi)

    def rows_per_element(self, d):
        return 1

    def particles(self):
        return self.i[:, None]

    def local(self, x, p):
        return jnp.reshape(self.phi(x[0]), (1,))

    def check(self, n, d=None):
        super().check(n, d)
        if d is None:
            return
        x = jax.ShapeDtypeStruct((d,), jnp.result_type(float))
        if jax.eval_shape(self.phi, x).shape not in ((), (1,)):
            raise ValueError("OnSurface.phi must map a point of shape (d,) to a scalar")


class Implicit(Constraint):
    """Any constraint C = fn(q) = 0, fn: (n, d) -> (m,), a plain jnp function.

    Takes the general path (a dense Jacobian over all of q); prefer a library block
    or a `LocalConstraint` subclass for large scenes.
    """

    fn: Callable

    def __init__(self, fn):
        self.fn = as_callable("Implicit.fn", fn)

    def residual(self, q):
        return jnp.reshape(self.fn(q), (-1,))

    def check(self, n, d=None):
        if d is None:
            return
        q = jax.ShapeDtypeStruct((n, d), jnp.result_type(float))
        out = jax.eval_shape(self.fn, q)
        if out.ndim > 1:
            raise ValueError(
                f"Implicit.fn must return shape (m,) (or a scalar), got {out.shape}"
            )
