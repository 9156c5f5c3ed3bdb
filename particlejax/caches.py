"""What particlejax keeps between calls, and how a long-lived process lets it go.

Every entry point compiles once per structure and shape (`eqx.filter_jit` over
jax.jit) and `pj.multipliers.analyse` keeps each constraint structure it has
analysed (a bounded cache). A notebook or a sweep that builds many scenes of new
sizes holds a compiled program per size; `clear_caches()` drops them all.
"""

from __future__ import annotations

import jax


def clear_caches() -> None:
    """Drop particlejax's caches (the constraint structures of
    `pj.multipliers.analyse`) and every compiled program JAX holds
    (`jax.clear_caches()`: particlejax's and the caller's own). The next call of
    each entry point compiles again."""
    from .multipliers import structure

    structure._cache.clear()
    jax.clear_caches()
