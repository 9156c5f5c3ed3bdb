"""Small numerical pieces with safe derivatives."""

from __future__ import annotations

import contextlib
import contextvars
import functools
import inspect
import operator
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

# Axes of at most this many entries are summed elementwise (`small_sum`).
UNROLLED_SUM = 16
# Set while a small scene's rollout is traced (`summed_by_reduction`).
_BY_REDUCTION = contextvars.ContextVar("particlejax_by_reduction", default=False)


@contextlib.contextmanager
def summed_by_reduction(on: bool = True):
    """Within it (while tracing), `small_sum` reduces: for a small scene's rollout
    (`integrate.ISOLATED_MAX_SIZE`), where one reduction is cheaper than the
    slices, whose transposes (pads) slowed value-and-grad of an 8-link chain's
    rollout (README, "Gradients through a rollout")."""
    token = _BY_REDUCTION.set(on)
    try:
        yield
    finally:
        _BY_REDUCTION.reset(token)


def small_sum(x, axes=(-1,)):
    """The sum of x over `axes`: entry by entry when they hold at most
    UNROLLED_SUM entries together (a vector's few coordinates, a constraint row's
    k x d Jacobian entries), else by a reduction.

    Why: vmapped over many rods or springs, XLA's CPU reduction over a size-3 axis
    (an (m, 3) array summed over its last axis) costs several times the sum of its
    three columns, and such sums sit in every step of a cloth. Within
    `summed_by_reduction` (a small scene's steps), always by a reduction."""
    axes = sorted(a % x.ndim for a in axes)
    few = 0 < int(np.prod([x.shape[a] for a in axes])) <= UNROLLED_SUM
    if not few or _BY_REDUCTION.get():
        return jnp.sum(x, axis=tuple(axes))
    for a in reversed(axes):
        # Static slices (their transposes are pads), not jnp.take's gathers
        # (whose transposes are scatter-adds).
        parts = [
            jax.lax.index_in_dim(x, c, a, keepdims=False) for c in range(x.shape[a])
        ]
        x = functools.reduce(operator.add, parts)
    return x


def safe_norm(x, axis=-1, keepdims=False):
    """|x| along `axis`, with a zero (not NaN) derivative where x = 0."""
    sq = small_sum(x * x, (axis,))
    if keepdims:
        sq = jnp.expand_dims(sq, axis)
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


def takes_time(name: str, f, depends_on_time: bool | None = None) -> bool:
    """Whether the user's function f is f(t, x) (True) or f(x) (False), told apart
    once, at construction, by its required positional parameters: one means f(x),
    two mean f(t, x). `depends_on_time` overrides the count; it is needed where the
    signature says neither (`*args`, or a callable whose signature cannot be read).
    """
    if depends_on_time is not None:
        if not isinstance(depends_on_time, bool):
            raise TypeError(
                "depends_on_time: expected True, False or None, got "
                f"{depends_on_time!r}"
            )
        return depends_on_time
    try:
        signature = inspect.signature(f)
    except (TypeError, ValueError):
        signature = None
    if signature is not None:
        params = list(signature.parameters.values())
        positional = (
            inspect.Parameter.POSITIONAL_ONLY,
            inspect.Parameter.POSITIONAL_OR_KEYWORD,
        )
        required = sum(p.kind in positional and p.default is p.empty for p in params)
        varargs = any(p.kind is inspect.Parameter.VAR_POSITIONAL for p in params)
        if required == 2 or (required == 1 and not varargs):
            return required == 2
    raise ValueError(
        f"{name}: cannot tell f(x) from f(t, x) by its signature "
        f"({signature if signature is not None else 'unreadable'}); write it with "
        "one required argument (x) or two (t, x), or pass depends_on_time=True "
        "or False"
    )
