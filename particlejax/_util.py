"""Small numerical pieces with safe derivatives."""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax.numpy as jnp


def safe_norm(x, axis=-1, keepdims=False):
    """|x| along `axis`, with a zero (not NaN) derivative where x = 0."""
    sq = jnp.sum(x * x, axis=axis, keepdims=keepdims)
    nonzero = sq > 0
    # The double where keeps the backward pass of sqrt away from 0.
    return jnp.where(nonzero, jnp.sqrt(jnp.where(nonzero, sq, 1.0)), 0.0)


def finite_mass(mass):
    """Masses with immovable (infinite) particles set to 0, for forces that scale
    with mass: an immovable particle feels no force worth computing."""
    finite = jnp.isfinite(mass)
    return jnp.where(finite, mass, 0.0)


class Fn(eqx.Module):
    """A user's plain function held as a static field, so a module holding it stays a
    valid argument of `jax.jit`. An `eqx.Module` callable is kept as it is instead,
    so the parameters inside it stay leaves that `jax.grad` reaches."""

    fn: Callable = eqx.field(static=True)

    def __call__(self, *args):
        return self.fn(*args)


def as_callable(name: str, f) -> Callable:
    if not callable(f):
        raise TypeError(f"{name}: expected a function, got {f!r}")
    return f if isinstance(f, eqx.Module) else Fn(f)
