"""Tridiagonal: the O(m) direct solve for chains."""

from __future__ import annotations

from typing import ClassVar

import lineax as lx

from .base import MultiplierSolver
from .dense import direct


class Tridiagonal(MultiplierSolver):
    """O(m) direct solve (lineax's tridiagonal LAPACK solve) for scenes whose rows
    couple only to their neighbours: every movable particle is touched by at most
    two rows, and those consecutive. A chain of rods listed in order is one; so is
    any rope. Refused, with a ValueError, for any other structure.
    """

    name: ClassVar[str] = "tridiagonal"
    auto_priority: ClassVar[float] = 0.0

    def suits(self, structure):
        return structure.tridiagonal

    def validate(self, structure):
        if structure is not None and not structure.tridiagonal:
            raise ValueError(
                "multipliers: pj.Tridiagonal() needs rows that couple only to their "
                "neighbours (a chain of rods listed in order); use pj.Auto(), "
                "pj.Dense() or pj.CG()"
            )

    def solve(self, jac, w, b):
        def operator(s, eps):
            diag = jac.diagonal(w) * s * s + eps
            off = jac.superdiagonal(w) * s[:-1] * s[1:]
            return lx.TridiagonalLinearOperator(diag, off, off)

        return direct(jac, w, b, operator, lx.Tridiagonal())
