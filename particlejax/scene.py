"""A scene: masses, the forces on them, the constraints that hold them, and how
the multiplier system is solved."""

from __future__ import annotations

import warnings

import equinox as eqx
import jax
import numpy as np
from jaxtyping import Array, Float

from . import _checks
from .caches import once_per
from .constraints import Constraint, OnCircle, OnSurface, Pin, Rod
from .forces import Force
from .multipliers import Auto, Baumgarte, MultiplierSolver, Structure, analyse
from .state import State


def _blocks(name, items, kind):
    if isinstance(items, (Force, Constraint)):
        items = (items,)
    try:
        items = tuple(items)
    except TypeError:
        raise TypeError(f"{name}: expected a sequence of {kind.__name__}s") from None
    for k, item in enumerate(items):
        if not isinstance(item, kind):
            raise TypeError(
                f"{name}[{k}]: expected a pj.{kind.__name__}, got {type(item).__name__}"
            )
    return items


class Scene(eqx.Module):
    """n point masses, their forces and constraints.

    mass: masses, shape (n,); `inf` makes a particle immovable.
    forces: a sequence of `Force` blocks; their sum is Q.
    constraints: a sequence of `Constraint` blocks; stacked, they are C(q) = 0.
    feedback: Baumgarte gains that pull drift back to C = 0.
    multipliers: how the multiplier system is solved: `pj.Auto()` (the default:
    the tridiagonal solve for chains, Dense for small systems, CG for large ones),
    `pj.Dense()`, `pj.CG()`, `pj.Tridiagonal()` or any `pj.MultiplierSolver`.
    (`solver=` is the old name of `multipliers=`; it still works, with a
    DeprecationWarning, and will go in a later release.)

    The dimension d is the state's own (2 or 3); `check(d)` validates the blocks
    against it and runs whenever a state first meets the scene.
    """

    mass: Float[Array, " n"]
    forces: tuple[Force, ...]
    constraints: tuple[Constraint, ...]
    feedback: Baumgarte
    multipliers: MultiplierSolver

    def __init__(
        self,
        mass,
        forces=(),
        constraints=(),
        feedback: Baumgarte | None = None,
        multipliers: MultiplierSolver | None = None,
        *,
        solver: MultiplierSolver | None = None,
    ):
        if solver is not None:
            if multipliers is not None:
                raise TypeError(
                    "Scene: pass multipliers= only (solver= is its old name)"
                )
            warnings.warn(
                "Scene(solver=...) is deprecated: the multiplier solve is now "
                "Scene(multipliers=...); the ODE solver is pj.simulate's solver=",
                DeprecationWarning,
                stacklevel=2,
            )
            multipliers = solver
        self.mass = _checks.as_float("mass", mass, ndim=1, finite=False)
        _checks.check_positive("mass", self.mass, allow_inf=True)
        self.forces = _blocks("forces", forces, Force)
        self.constraints = _blocks("constraints", constraints, Constraint)
        self.feedback = Baumgarte() if feedback is None else feedback
        self.multipliers = Auto() if multipliers is None else multipliers
        if not isinstance(self.feedback, Baumgarte):
            raise TypeError(f"feedback: expected pj.Baumgarte, got {self.feedback!r}")
        if not isinstance(self.multipliers, MultiplierSolver):
            raise TypeError(
                "multipliers: expected a pj.MultiplierSolver such as pj.Auto(), "
                f"pj.Dense() or pj.CG(), got {self.multipliers!r}"
            )
        for block in self.forces + self.constraints:
            block.check(self.n)  # indices now; the dimension when a state arrives
        _check_pins_once(self.constraints)

    @property
    def n(self) -> int:
        """The number of particles."""
        return self.mass.shape[0]

    @property
    def solver(self) -> MultiplierSolver:
        """Deprecated: the old name of `multipliers`."""
        warnings.warn(
            "Scene.solver is deprecated: use Scene.multipliers",
            DeprecationWarning,
            stacklevel=2,
        )
        return self.multipliers

    @property
    def inverse_mass(self) -> Float[Array, " n"]:
        """w = 1/m, shape (n,); 0 for immovable particles."""
        # IEEE gives 1/inf = 0, and the derivative there is 0 too (no double where).
        return 1.0 / self.mass

    def structure(self, d: int) -> Structure | None:
        """The multiplier system's structure in d dimensions (analysed once per
        structure and cached), or None when the particle indices are traced."""
        return once_per(
            (self,), ("structure", d), lambda: analyse(self.constraints, self.mass, d)
        )

    def check(self, d: int) -> None:
        """Validate every block, and the multiplier solver, against n particles in
        d dimensions (ValueError); once per scene object and d."""

        def check():
            for block in self.forces + self.constraints:
                block.check(self.n, d)
            self.multipliers.validate(self.structure(d))

        once_per((self,), ("check", d), check)

    def resolved(self, d: int) -> Scene:
        """This scene with its multiplier solver validated and prepared for its
        structure in d dimensions: `Auto` replaced by the solver it picks, a `CG`
        given the sparsity pattern of the system. Every entry point (simulate,
        acceleration, vector_field, project, ensemble, fit) runs the scene it
        returns; resolving a resolved scene changes nothing. Once per scene object
        and d."""

        def resolve():
            structure = self.structure(d)
            self.multipliers.validate(structure)
            solver = self.multipliers.prepare(structure)
            if solver is self.multipliers:
                return self
            return eqx.tree_at(lambda s: s.multipliers, self, solver)

        return once_per((self,), ("resolved", d), resolve)

    def dimension(self) -> int | None:
        """d as the scene's blocks tell it (a gravity vector, pin points, circle
        centres), or None when no block says."""
        for block in self.forces + self.constraints:
            d = block.dimension()
            if d is not None:
                return d
        return None

    def check_state(self, state: State, t=None) -> None:
        """Shapes of `state` must fit the scene: q, v of shape (n, d), d = 2 or 3.
        t: the time, for the driven constraints' normals (skipped without it)."""
        if not isinstance(state, State):
            raise TypeError(f"state: expected a pj.State, got {type(state).__name__}")
        if state.q.ndim != 2 or state.q.shape[0] != self.n:
            raise ValueError(
                f"state: q has shape {tuple(state.q.shape)}, the scene has {self.n} "
                "particles, so q must be (n, d) = "
                f"({self.n}, {state.q.shape[-1]})"
            )
        self.check(state.d)
        normals = lambda: _check_normals(self.constraints, state, t)
        if t is None or isinstance(t, (int, float)):
            once_per((self, state), ("normals", t), normals)
        else:
            normals()  # an array t: its identity does not fix its value


def _check_pins_once(constraints) -> None:
    """A particle pinned by two Pin blocks is refused, as within one block: two
    pins at different points conflict (no state meets both, and a least-squares
    compromise would move a "fixed" point), two at one point repeat each other."""
    seen: dict[int, int] = {}
    for b, block in enumerate(constraints):
        if not isinstance(block, Pin):
            continue
        i = _checks.values(block.i)
        if i is None:
            continue  # traced indices: nothing to compare
        for particle in np.unique(i).tolist():
            if particle in seen:
                raise ValueError(
                    f"constraints: particle {particle} is pinned by constraints"
                    f"[{seen[particle]}] and constraints[{b}]; two pins of one "
                    "particle conflict (or repeat each other): pin it once"
                )
            seen[particle] = b


@eqx.filter_jit
def _linearize(block, q, v, t):
    # One small program per block and shape, cheaper than op-by-op dispatch.
    return block.linearize(q, v, t) if block.depends_on_time else block.linearize(q, v)


def _check_normals(constraints, state: State, t=None) -> None:
    """Refuse a state at which a constraint row has no gradient (grad phi = 0 on a
    wire, an Implicit whose Jacobian row vanishes): there the constraint exerts no
    force, so the particle would leave it silently."""
    q = _checks.values(state.q)
    if q is None or q.ndim != 2 or q.shape[0] == 0:
        return
    tiny = 100 * np.finfo(q.dtype).eps
    for b, block in enumerate(constraints):
        if isinstance(block, (Pin, Rod, OnCircle)):
            # Their gradients vanish only where C != 0 (a rod of length 0, a bead
            # at a circle's centre), which the manifold check refuses anyway.
            continue
        if block.depends_on_time and t is None:
            continue  # a driven block's normals need the time
        with jax.ensure_compile_time_eval():
            rows = _linearize(block, state.q, state.v, t)
        G = _checks.values(rows.G)
        if G is None or G.shape[0] == 0:
            continue  # a traced parameter (e.g. a wire's, under jax.grad): no values
        norm = np.sqrt(np.sum(G.reshape(G.shape[0], -1) ** 2, axis=1))
        # Library residuals are lengths (gradients of order 1), a user's may have
        # any unit: relative to the largest row, only a true zero is refused.
        flat = norm <= tiny * max(1.0, float(norm.max()))
        if not flat.any():
            continue
        r = int(np.argmax(flat))
        where = np.asarray(rows.index)[r]
        if isinstance(block, OnSurface):
            raise ValueError(
                f"state: grad phi = 0 at bead {r} of constraints[{b}] (OnSurface, "
                f"particle {int(where[0])} at {q[int(where[0])]}): the wire has no "
                "normal there, so it cannot hold the bead; start it elsewhere or "
                "write phi so that grad phi is nonzero on phi = 0"
            )
        raise ValueError(
            f"state: row {r} of constraints[{b}] ({type(block).__name__}) has a zero "
            "gradient dC/dq at this state: the constraint exerts no force there, so "
            "it cannot be enforced; move the particles off the singular point or "
            "write C with a nonzero gradient where C = 0"
        )
