"""The base of the multiplier solvers, and their family.

A solver of (J W J^T) lam = b joins the family by subclassing `MultiplierSolver`
in one file: it gives `solve`, and optionally a `name` (its name in the CLI and in
`pj.multipliers.solvers()`), `validate` (refuse a structure it cannot solve),
`prepare` (attach what it precomputes from the structure) and, to be one of
`pj.Auto()`'s candidates, an `auto_priority` and `suits`. `Scene` calls `validate`
and `prepare` once on the concrete scene (`Scene.resolved`); nothing outside the
family branches on a solver's type.
"""

from __future__ import annotations

import abc
from typing import ClassVar

import equinox as eqx
from jaxtyping import Array, Bool, Float, Int

from .jacobian import Jacobian
from .structure import Structure

_registry: dict[str, type[MultiplierSolver]] = {}


class Info(eqx.Module):
    """What a multiplier solve reports.

    iterations: iterations of an iterative solve (0 for a direct one), shape ().
    converged: whether the tolerance was met, shape ().
    """

    iterations: Int[Array, ""]
    converged: Bool[Array, ""]


class MultiplierSolver(eqx.Module):
    """Solves the multiplier system (J W J^T) lam = b. Subclasses implement
    `solve`; the other hooks have defaults that suit any solver.

    name: its name in the CLI (`--multipliers NAME`) and in
    `pj.multipliers.solvers()`; a subclass that sets it is registered.
    auto_priority: `pj.Auto()` tries the registered solvers with a priority in
    ascending order and takes the first that `suits` the scene (built with no
    arguments); None (the default) keeps a solver out of Auto's choice.
    """

    name: ClassVar[str | None] = None
    auto_priority: ClassVar[float | None] = None

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        name = cls.__dict__.get("name")
        if name is not None:
            _registry[name] = cls

    @abc.abstractmethod
    def solve(
        self, jac: Jacobian, w: Float[Array, " n"], b: Float[Array, " m"]
    ) -> tuple[Float[Array, " m"], Info]:
        """lam, shape (m,), and an `Info`. w: inverse masses, shape (n,)."""

    def validate(self, structure: Structure | None) -> None:
        """Raise ValueError if this solver cannot solve a system of this structure
        (None: unknown, under a trace with traced indices)."""

    def prepare(self, structure: Structure | None) -> MultiplierSolver:
        """This solver, ready for systems of this structure (e.g. with a sparsity
        pattern attached); itself by default. Must return a prepared solver
        unchanged."""
        return self

    def loosened(self, rtol: float) -> MultiplierSolver:
        """This solver for systems that need only a relative residual `rtol`
        (the Newton directions of a projection, corrected by the next
        iteration): an iterative solver stops earlier; a direct one (the
        default) returns itself."""
        return self

    def suits(self, structure: Structure) -> bool:
        """Whether `pj.Auto()` should pick this solver for this structure (asked
        only of solvers with an `auto_priority`)."""
        return True


def solvers() -> dict[str, type[MultiplierSolver]]:
    """The registered multiplier solvers by name (the CLI's choices)."""
    return dict(_registry)
