"""Position-level constrained integrators: a step, then a projection onto C(q) = 0
and J v = 0, for `pj.simulate(..., solver=...)`."""

from .fast_projection import FastProjection
from .rattle import RATTLE

__all__ = ["FastProjection", "RATTLE"]
