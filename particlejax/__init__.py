"""particlejax: a differentiable particle system with constraints, in JAX.

Point masses moved by forces and held by constraints enforced with Lagrange
multipliers (Witkin and Baraff, "Physically Based Modeling"), integrated by diffrax.
"""

from . import plot, scenes
from .constraints import (
    Constraint,
    Implicit,
    LocalConstraint,
    OnCircle,
    OnSurface,
    Pin,
    Rod,
)
from .diagnostics import energy, kinetic_energy, potential_energy, project, violation
from .dynamics import (
    acceleration,
    applied_force,
    constraint_force,
    solve_info,
    vector_field,
)
from .ensemble import ensemble
from .fit import fit
from .forces import Drag, Force, Gravity, NBodyGravity, Potential, Springs
from .integrate import RK4, SimulationError, simulate
from .integrators import RATTLE, FastProjection
from .io import load, save, simulate_to_file
from .multipliers import CG, Auto, Baumgarte, Dense, MultiplierSolver, Tridiagonal
from .scene import Scene
from .state import State, Status, Trajectory

__version__ = "0.1.0"

__all__ = [
    "CG",
    "Auto",
    "Tridiagonal",
    "RK4",
    "RATTLE",
    "Baumgarte",
    "Constraint",
    "Dense",
    "Drag",
    "FastProjection",
    "Force",
    "Gravity",
    "Implicit",
    "LocalConstraint",
    "MultiplierSolver",
    "NBodyGravity",
    "OnCircle",
    "OnSurface",
    "Pin",
    "Potential",
    "Rod",
    "Scene",
    "SimulationError",
    "Springs",
    "State",
    "Status",
    "Trajectory",
    "acceleration",
    "applied_force",
    "constraint_force",
    "energy",
    "ensemble",
    "fit",
    "kinetic_energy",
    "load",
    "potential_energy",
    "project",
    "save",
    "plot",
    "scenes",
    "simulate",
    "simulate_to_file",
    "solve_info",
    "vector_field",
    "violation",
]
