"""What particlejax keeps between calls, and how a long-lived process lets it go.

Every entry point compiles once per structure and shape (`eqx.filter_jit` over
jax.jit) and `pj.multipliers.analyse` keeps each constraint structure it has
analysed (a bounded cache); `once_per` keeps the checks of the scene and state
objects an entry point has seen, for as long as those objects live. A notebook
or a sweep that builds many scenes of new sizes holds a compiled program per
size; `clear_caches()` drops them all.
"""

from __future__ import annotations

import weakref
from collections.abc import Callable
from typing import TypeVar

import jax

T = TypeVar("T")

# (ids of the objects, key) -> (weak references to the objects, value); an entry
# goes when any of its objects does (weakref.finalize), or with clear_caches.
_seen: dict = {}


def _traced(x) -> bool:
    return any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves(x))


def once_per(objects: tuple, key, compute: Callable[[], T]) -> T:
    """compute(), remembered for as long as every one of `objects` lives, by
    identity: the checks and preparations of an entry point's arguments (a scene's
    validation and resolved solver, a start state's manifold check) run once per
    scene or state object, not at every call with the same ones. Their values may
    not be kept otherwise (a value that is one of `objects` is returned as it is
    but held weakly). Objects holding tracers are never remembered (nor is an
    exception: it is raised again on the next call). particlejax's blocks and
    states are frozen pytrees of jax arrays, so an object's identity fixes its
    values.
    """
    k = (tuple(id(o) for o in objects), key)
    hit = _seen.get(k)
    if hit is not None and all(r() is o for r, o in zip(hit[0], objects, strict=True)):
        value = hit[1]
        return value() if isinstance(value, weakref.ref) else value
    value = compute()
    if _traced(objects) or _traced(value):
        return value
    try:
        refs = tuple(weakref.ref(o) for o in objects)
    except TypeError:  # an object that takes no weak reference: not remembered
        return value
    held = weakref.ref(value) if any(value is o for o in objects) else value
    _seen[k] = (refs, held)
    for o in objects:
        weakref.finalize(o, _seen.pop, k, None)
    return value


def clear_caches() -> None:
    """Drop particlejax's caches (the constraint structures of
    `pj.multipliers.analyse`) and every compiled program JAX holds
    (`jax.clear_caches()`: particlejax's and the caller's own). The next call of
    each entry point compiles again."""
    from .multipliers import structure

    structure._cache.clear()
    _seen.clear()
    jax.clear_caches()
