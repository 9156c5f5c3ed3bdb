"""Auto: the solver the scene's structure calls for."""

from __future__ import annotations

import warnings
from typing import ClassVar

from .base import MultiplierSolver, solvers
from .cg import CG
from .dense import Dense


class Auto(MultiplierSolver):
    """Picks a solver from the scene's structure: of the registered solvers with an
    `auto_priority` (by default `Tridiagonal` 0, `Dense` 10, `CG` 20), the first,
    in ascending priority, that `suits` the structure: the tridiagonal solve for
    chains, Dense for small systems, the sparse CG beyond.

    The choice is made once per structure, when a rollout or an acceleration first
    meets the concrete scene (`Scene.resolved`), and then replaces Auto in the
    scene that is run.
    """

    name: ClassVar[str] = "auto"

    def prepare(self, structure):
        if structure is None:
            return self  # solve() falls back, and says so
        candidates = tuple(
            sorted(
                (cls.auto_priority, name, cls)
                for name, cls in solvers().items()
                if cls.auto_priority is not None
            )
        )
        # The choice is kept with the structure, for this set of candidates.
        if candidates not in structure.choices:
            structure.choices[candidates] = _choose(candidates, structure)
        return structure.choices[candidates]

    def solve(self, jac, w, b):
        # Reached only when the scene's indices were traced before it was ever
        # resolved (the scene passed through jax.jit as an argument): the
        # structure is unknown, so no chain solve and no sparsity pattern.
        warnings.warn(
            "pj.Auto(): the scene's particle indices are traced, so its structure "
            "cannot be analysed and the multiplier solve falls back to Dense or a "
            "matrix-free CG; resolve the scene before the trace "
            "(scene = scene.resolved(d)) or close over it instead of passing it "
            "through jax.jit",
            stacklevel=2,
        )
        solver = Dense() if jac.m <= Dense.AUTO_MAX_ROWS else CG()
        return solver.solve(jac, w, b)


def _choose(candidates, structure) -> MultiplierSolver:
    for _, _, cls in candidates:
        candidate = cls()
        if candidate.suits(structure):
            candidate.validate(structure)
            return candidate.prepare(structure)
    return CG().prepare(structure)
