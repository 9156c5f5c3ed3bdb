"""Argument checks shared by the constructors: convert, then fail early and clearly.

Values are only inspected when they are concrete; under `jax.jit` a constructor sees
tracers and checks shapes alone (values are then guarded inside the rollout).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def concrete(x) -> bool:
    """True when `x` holds values we can look at (not a tracer)."""
    return not isinstance(x, jax.core.Tracer)


def values(x) -> np.ndarray | None:
    """The values of `x` as NumPy (so checking them stages nothing into a trace),
    or None under a trace."""
    return np.asarray(x) if concrete(x) else None


def _kind(name: str, x) -> np.dtype:
    try:
        dtype = jnp.asarray(x).dtype if not hasattr(x, "dtype") else np.dtype(x.dtype)
    except (TypeError, ValueError) as e:
        raise TypeError(f"{name}: expected an array of numbers, got {x!r}") from e
    return dtype


def as_float(
    name: str,
    x,
    *,
    ndim: int | tuple[int, ...] | None = None,
    finite=True,
    shape: str | None = None,
):
    """`x` as a float array (default float dtype), checked for rank and finiteness.
    shape: the expected shape in words, for the message (e.g. "(n, d)")."""
    if isinstance(x, (str, bytes)) or x is None:
        raise TypeError(f"{name}: expected an array of numbers, got {x!r}")
    dtype = _kind(name, x)
    if dtype == np.bool_ or dtype.kind not in "biuf":
        raise TypeError(f"{name}: expected real numbers, got dtype {dtype}")
    float_dtype = dtype if dtype.kind == "f" else jnp.result_type(float)
    arr = _concrete_array(x, float_dtype)
    _check_ndim(name, arr, ndim, shape)
    a = values(arr)
    if finite and a is not None and not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: must be finite, got {a}")
    return arr


def as_index(name: str, x, *, ndim: int | tuple[int, ...] = 1):
    """`x` as an int32 index array; floats and bools are refused, not rounded."""
    if isinstance(x, (str, bytes)) or x is None:
        raise TypeError(f"{name}: expected an array of particle indices, got {x!r}")
    dtype = _kind(name, x)
    if dtype == np.bool_ or dtype.kind not in "iu":
        if dtype.kind == "f" and np.size(x) == 0:
            dtype = np.dtype(np.int32)  # an empty list arrives as float
        else:
            raise TypeError(f"{name}: particle indices must be integers, got {dtype}")
    raw = values(x) if not isinstance(x, jax.core.Tracer) else None
    if raw is not None and raw.size:
        # Checked before the cast to int32, which would wrap 2**32 round to 0.
        if raw.min() < 0:
            raise ValueError(f"{name}: particle indices must be >= 0, got {raw}")
        if raw.max() > np.iinfo(np.int32).max:
            raise ValueError(
                f"{name}: particle index {raw.max()} is out of range (int32)"
            )
    arr = _concrete_array(x, jnp.int32)
    if arr.ndim == 0 and ndim == 1:
        raise ValueError(
            f"{name}: expected a 1-D array of particle indices, got the single "
            f"index {x!r}; write [{x!r}]"
        )
    _check_ndim(name, arr, ndim)
    return arr


def _concrete_array(x, dtype):
    """jnp.asarray(x, dtype), concrete whenever x is (a list or NumPy array given to
    a constructor inside jax.jit stays a value, not a traced constant): indices
    and parameters that are known stay known, for the checks and for the
    multiplier system's structure."""
    if any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves(x)):
        # Traced, or a list holding a traced entry ([0.0, -g] under jax.grad).
        return jnp.asarray(x, dtype=dtype)
    if isinstance(x, jax.Array) and x.dtype == dtype:
        with jax.ensure_compile_time_eval():  # as it is (a weak type made strong)
            return jnp.asarray(x, dtype=dtype)
    return to_device(np.asarray(x).astype(dtype, copy=False))


def to_device(a: np.ndarray):
    """A NumPy array as a concrete jax array, even inside a trace: transferred, not
    computed (an eager jnp op, jnp.asarray included, compiles a small program once
    per new shape, which a scene of every new size would pay again)."""
    with jax.ensure_compile_time_eval():
        return jax.device_put(a)


def columns(*arrays):
    """The 1-D arrays side by side, shape (E, len(arrays)); in NumPy when they are
    concrete (eager jnp ops compile once per new shape, a cost a scene of a new
    size would pay at every call that reads its particles)."""
    a = [values(x) for x in arrays]
    if all(x is not None for x in a):
        return to_device(np.stack(a, axis=1))
    return jnp.stack(arrays, axis=1)


def check_range(name: str, index, n: int) -> None:
    """Indices must address one of the scene's `n` particles."""
    a = values(index)
    if a is not None and a.size and a.max() >= n:
        raise ValueError(
            f"{name}: particle index {a.max()} out of range for a scene "
            f"of {n} particles (valid: 0..{n - 1}); if the index is right, the "
            f"scene's mass has too few entries ({n})"
        )


def check_positive(name: str, x, *, allow_inf: bool = False) -> None:
    a = values(x)
    if a is None:
        return
    if np.any(np.isnan(a)):
        raise ValueError(f"{name}: must not be NaN, got {a}")
    if not allow_inf and not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: must be finite, got {a}")
    if not np.all(a > 0):
        raise ValueError(f"{name}: must be > 0, got {a}")


def check_nonnegative(name: str, x) -> None:
    a = values(x)
    if a is not None and not np.all(a >= 0):
        raise ValueError(f"{name}: must be >= 0, got {a}")


def broadcast(name: str, x, shape: tuple[int, ...], what: str):
    """Broadcast a per-element parameter to `shape`, or say which shapes would do."""
    try:
        a = values(x)
        if a is not None:  # in NumPy: an eager jnp op compiles once per shape
            return to_device(np.ascontiguousarray(np.broadcast_to(a, shape)))
        return jnp.broadcast_to(x, shape)
    except ValueError:
        raise ValueError(
            f"{name}: shape {tuple(x.shape)} does not match {what} {shape}"
        ) from None


def per_element(name: str, x, shape: tuple[int, ...], what: str, *, positive=False):
    """A parameter given once or once per element, as a float array of `shape`,
    checked >= 0 (or > 0)."""
    x = as_float(name, x, ndim=(0, len(shape)))
    x = broadcast(name, x, shape, f"the number of {what}")
    (check_positive if positive else check_nonnegative)(name, x)
    return x


def _check_ndim(name, arr, ndim, shape=None):
    if ndim is None:
        return
    allowed = (ndim,) if isinstance(ndim, int) else ndim
    if arr.ndim not in allowed:
        want = " or ".join(str(a) for a in allowed)
        what = f"shape {shape}" if shape else f"{want} dimension(s)"
        raise ValueError(f"{name}: expected {what}, got shape {tuple(arr.shape)}")


def real_output(name: str, out) -> None:
    """Refuse a user's function whose output (an array or a `jax.ShapeDtypeStruct`
    from `jax.eval_shape`) is complex: the dynamics are real."""
    if jnp.issubdtype(out.dtype, jnp.complexfloating):
        raise ValueError(
            f"{name}: returned complex values (dtype {out.dtype}); a particlejax "
            "function must return real numbers (take jnp.real or jnp.abs of what "
            "you mean)"
        )
