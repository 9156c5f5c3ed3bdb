"""The multiplier system of Witkin and Baraff.

With W = diag(1/m), J = dC/dq and Q the applied force, the constraint force
Qc = J^T lam keeps C(q) = 0 when

    (J W J^T) lam = -Jdot v - J W Q - ks C - kd Cdot.

Laid out as lineax lays out its solvers: the Jacobian and its products
(`jacobian`), the feedback and right-hand side (`feedback`), the structure of the
system analysed once (`structure`), the shared regularisation (`regularisation`),
the `MultiplierSolver` base and its family (`base`), and one module per solver
(`dense`, `tridiagonal`, `blocks`, `cg`, `auto`).
"""

from .auto import Auto
from .base import Info, MultiplierSolver, solvers
from .blocks import BlockTridiagonal
from .cg import CG
from .dense import Dense
from .feedback import Baumgarte, rhs
from .jacobian import Jacobian, linearize
from .regularisation import REFINEMENTS
from .structure import PATTERN_MAX_WIDTH, Pattern, Structure, analyse
from .tridiagonal import Tridiagonal

__all__ = [
    "CG",
    "PATTERN_MAX_WIDTH",
    "REFINEMENTS",
    "Auto",
    "Baumgarte",
    "BlockTridiagonal",
    "Dense",
    "Info",
    "Jacobian",
    "MultiplierSolver",
    "Pattern",
    "Structure",
    "Tridiagonal",
    "analyse",
    "linearize",
    "rhs",
    "solvers",
]
