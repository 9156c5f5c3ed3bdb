"""particlejax: a differentiable particle system with constraints, in JAX.

Point masses moved by forces and held by constraints enforced with Lagrange
multipliers (Witkin and Baraff, "Physically Based Modeling"), integrated by diffrax.

The names below are imported when first used (`pj.simulate`, `from particlejax
import Scene`), not by `import particlejax`: the `particlejax` command answers
`--help` and bad arguments without loading JAX, and `import particlejax` never
loads matplotlib or scipy.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
import types
from typing import TYPE_CHECKING

__version__ = "0.1.0"

# Each public name and the module that defines it.
_EXPORTS = {
    "clear_caches": "caches",
    "Constraint": "constraints",
    "Implicit": "constraints",
    "LocalConstraint": "constraints",
    "OnCircle": "constraints",
    "OnSurface": "constraints",
    "Pin": "constraints",
    "Rod": "constraints",
    "Rows": "constraints",
    "drive_power": "diagnostics",
    "drive_work": "diagnostics",
    "energy": "diagnostics",
    "kinetic_energy": "diagnostics",
    "potential_energy": "diagnostics",
    "project": "diagnostics",
    "trajectory_loss": "diagnostics",
    "violation": "diagnostics",
    "acceleration": "dynamics",
    "applied_force": "dynamics",
    "constraint_force": "dynamics",
    "constraint_multipliers": "dynamics",
    "solve_info": "dynamics",
    "vector_field": "dynamics",
    "ensemble": "ensemble",
    "ensemble_to_file": "ensemble",
    "fit": "fit",
    "Drag": "forces",
    "Floor": "forces",
    "Force": "forces",
    "Gravity": "forces",
    "NBodyGravity": "forces",
    "Potential": "forces",
    "Springs": "forces",
    "Tether": "forces",
    "RK4": "integrate",
    "SimulationError": "integrate",
    "simulate": "integrate",
    "FastProjection": "integrators",
    "LinearlyImplicitEuler": "integrators",
    "RATTLE": "integrators",
    "FileError": "io",
    "load": "io",
    "save": "io",
    "simulate_to_file": "io",
    "CG": "multipliers",
    "Auto": "multipliers",
    "Baumgarte": "multipliers",
    "BlockTridiagonal": "multipliers",
    "Dense": "multipliers",
    "Info": "multipliers",
    "Jacobian": "multipliers",
    "MultiplierSolver": "multipliers",
    "Tridiagonal": "multipliers",
    "Scene": "scene",
    "State": "state",
    "Status": "state",
    "Trajectory": "state",
    "view": "view",
}
_SUBMODULES = ("plot", "scenes")

__all__ = sorted([*_EXPORTS, *_SUBMODULES])


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is not None:
        value = getattr(importlib.import_module(f".{module}", __name__), name)
        globals()[name] = value
        return value
    if not name.startswith("__") and importlib.util.find_spec(f"{__name__}.{name}"):
        return importlib.import_module(f".{name}", __name__)  # pj.plot, pj.scenes
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted({*globals(), *__all__})


class _Package(types.ModuleType):
    # Importing a submodule binds it as an attribute of its package: importing
    # particlejax.fit (the module) must not replace pj.fit (the function).
    def __setattr__(self, name, value):
        if isinstance(value, types.ModuleType) and _EXPORTS.get(name) == name:
            return
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package

if TYPE_CHECKING:  # the same names, for type checkers and editors
    from . import plot, scenes
    from .caches import clear_caches
    from .constraints import (
        Constraint,
        Implicit,
        LocalConstraint,
        OnCircle,
        OnSurface,
        Pin,
        Rod,
        Rows,
    )
    from .diagnostics import (
        drive_power,
        drive_work,
        energy,
        kinetic_energy,
        potential_energy,
        project,
        trajectory_loss,
        violation,
    )
    from .dynamics import (
        acceleration,
        applied_force,
        constraint_force,
        constraint_multipliers,
        solve_info,
        vector_field,
    )
    from .ensemble import ensemble, ensemble_to_file
    from .fit import fit
    from .forces import (
        Drag,
        Floor,
        Force,
        Gravity,
        NBodyGravity,
        Potential,
        Springs,
        Tether,
    )
    from .integrate import RK4, SimulationError, simulate
    from .integrators import RATTLE, FastProjection, LinearlyImplicitEuler
    from .io import FileError, load, save, simulate_to_file
    from .multipliers import (
        CG,
        Auto,
        Baumgarte,
        BlockTridiagonal,
        Dense,
        Info,
        Jacobian,
        MultiplierSolver,
        Tridiagonal,
    )
    from .scene import Scene
    from .state import State, Status, Trajectory
    from .view import view
