"""Large-step integrators for `pj.simulate(..., solver=...)`: position-level
constrained steps (a step, then a projection onto C(q) = 0 and J v = 0) and the
linearly implicit step for stiff springs."""

from .fast_projection import FastProjection
from .implicit import LinearlyImplicitEuler
from .rattle import RATTLE

__all__ = ["FastProjection", "LinearlyImplicitEuler", "RATTLE"]
