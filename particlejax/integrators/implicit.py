"""The linearly implicit Euler step of Baraff and Witkin (1998, "Large steps in
cloth simulation"): backward Euler with one Newton step, for stiff springs and
dissipative forces, pins held exactly and other constraints by a projection."""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx

from ..constraints import Pin
from ..forces import Drag, Springs
from ..state import State
from . import _assembled, _base
from .fast_projection import _no_reverse


class LinearlyImplicitEuler(_base.AbstractProjection):
    """Backward Euler linearised once a step (Baraff and Witkin 1998); first order,
    stable at any step for stiff springs and dampers, and dissipative.

    With M = diag(m) on the free degrees of freedom, f(t, q, v) the scene's
    forces, K = df/dq and D = df/dv at (t1, q0, v0):

        (M - h D - h^2 K) dv = h (f + h K v0)
        v1 = v0 + dv,      q1 = q0 + h v1

    the first Newton step of backward Euler's M (v1 - v0) = h f(t1, q1, v1),
    q1 = q0 + h v1. `newton_steps=k` takes k - 1 more Newton steps on that
    equation, each linearised at its iterate (k times the cost a step; closer
    to backward Euler's solution: a single step's linearisation holds a cloth
    that turns within the step back, `newton_steps=2` or 3 much less: README,
    "Stiff springs"). Nothing is written by hand: K u and D u are Jacobian-
    vector products of the forces (`jax.linearize`), and each step's system is
    solved one of two ways (`linear_solve`):

    - "direct" (the default where the forces' couplings are known: every force
      a `Gravity`, `Drag`, `Tether`, `Floor` or `Springs` with concrete
      indices, and jacobian="potential"): the matrix is assembled from its
      matrix-free product by coloured probing (one product per colour of a
      distance-2 colouring of the springs' graph and coordinate, 27 for a 3-D
      cloth with shear springs) and factorised by block Cholesky over blocks of
      particles (`pj.BlockTridiagonal`'s factorisation), refined once. Exact,
      and on the catalog's spring cloths many times faster than CG, whose
      iterations grow as h w_max (README, "Stiff springs"). `pj.simulate`,
      `pj.ensemble` and `pj.fit` prepare it on the concrete scene
      (`prepared`); where the scene's indices are traced (a scene passed into
      `jax.jit`) or the step is called outside them, it solves iteratively.
    - "iterative": lineax's CG (jacobian="potential", warm-started from the
      last step's solution) or GMRES ("full"), matrix-free, to rtol and atol.
      Taken by default where the couplings are unknown (a `Potential`,
      `NBodyGravity`, a force of your own) or where rtol, atol or max_steps
      is given.

    - jacobian="potential" (the default when every force is a `Drag` or has a
      potential, as in the catalog's cloths and jelly): K = -Hess U of the
      scene's potential energy, D the full df/dv; the position derivative of
      the damping is left out, as Baraff and Witkin leave it. A `Springs`
      block's Hessian, G^T ks G + ks g Hess |l| with g = |l| - rest and G its
      Jacobian, is taken with its geometric part ks g Hess |l| clamped at
      g >= 0: kept across a stretched spring (the stiffness against turning
      it; without it a taut spring that turns within a step stretches, as
      the frame-rate spring cloths did: README, "Stiff springs"),
      left out across a compressed one, where it is negative and would make
      the matrix indefinite (a falling cloth's shear springs: CG then fails).
      The matrix M + h^2 H - h D is then symmetric positive definite, solved
      for u = M^(1/2) dv (the masses precondition it).
    - jacobian="full" (the default otherwise: a force without a potential that
      may depend on q): K and D are the whole Jacobian of the forces, which is
      not symmetric (a damper's direction turns with q, a non-conservative
      force); `lineax.GMRES` solves it (iteratively always). It is the exact
      first Newton step, but it fails where the matrix turns indefinite
      (compressed springs).

    Constraints: `Pin` blocks (fixed in time) are kept exactly: their particles'
    dv is 0 (the system is solved on the other degrees of freedom, Baraff and
    Witkin's filtered solve), so a pinned particle does not move by a single
    bit. Any other constraint block is met afterwards by `pj.FastProjection`'s
    projection of q1 onto C(q) = 0 (Newton steps along W J^T at the current
    iterate, line-searched) and v1 by the M-orthogonal projection onto J v = 0,
    to `tol`. The scene's Baumgarte feedback is not used. Driven constraints,
    C(t, q), are refused.

    When to pick it: scenes whose forces are stiff (a spring cloth, a jelly,
    stiff penalty floors) at animation frame rates, where an explicit step must
    stay under w dt < 2.8 (RK4). The price: first order, and it damps every mode
    with w dt >~ 1 (the amplification of an undamped oscillator is
    1 / sqrt(1 + (w dt)^2) a step), so energy is lost; prefer `pj.RK4()` where
    the step resolves the motion, `pj.RATTLE()` where the stiffness is a rod.

    Gradients: both solves are differentiated implicitly (the adjoint solves
    the transposed system: lineax's for the iterative one; for the direct one
    `lax.custom_linear_solve` with the same factorisation, so neither the
    probing nor the block Cholesky is differentiated); the Newton steps (a
    fixed number) are differentiated as taken.
    Scenes with constraints other than pins are not differentiable (the fast
    projection's derivative raises a ValueError that says why, as in
    `pj.FastProjection`).

    jacobian: "potential", "full", or None (chosen from the forces, above).
    linear_solve: "direct", "iterative", or None (chosen as above).
    newton_steps: Newton steps a step, k >= 1 (1: Baraff and Witkin's step).
    rtol, atol: the iterative solve's tolerances (lineax's: each residual component
    within atol + rtol |b_i|); None means eps**0.5 of the dtype for rtol and
    rtol max |b| for atol. max_steps: the iterative solver's iteration cap (None:
    lineax's, 10 times the unknowns).
    tol, max_iters: the projection's max |C| (None: eps**0.75 times
    (1 + max |q|)) and its Newton iterations per step.
    A linear solve or a projection that does not converge (or a direct solve
    that is not finite: a matrix that is not positive definite) ends the
    rollout with a solver failure (`pj.simulate` raises, naming the time).
    """

    jacobian: str | None = eqx.field(static=True, default=None)
    linear_solve: str | None = eqx.field(static=True, default=None)
    newton_steps: int = eqx.field(static=True, default=1)
    rtol: float | None = eqx.field(static=True, default=None)
    atol: float | None = eqx.field(static=True, default=None)
    max_steps: int | None = eqx.field(static=True, default=None)
    tol: float | None = eqx.field(static=True, default=None)
    max_iters: int = eqx.field(static=True, default=50)
    assembly: _assembled.Assembly | None = None

    def __check_init__(self):
        name = "LinearlyImplicitEuler"
        if self.jacobian not in (None, "potential", "full"):
            raise ValueError(
                f"{name}.jacobian: expected 'potential', 'full' or None, got "
                f"{self.jacobian!r}"
            )
        if self.linear_solve not in (None, "direct", "iterative"):
            raise ValueError(
                f"{name}.linear_solve: expected 'direct', 'iterative' or None, got "
                f"{self.linear_solve!r}"
            )
        if self.linear_solve == "direct" and self._iterative_options:
            raise ValueError(
                f"{name}: rtol, atol and max_steps are the iterative solve's; "
                "linear_solve='direct' takes none of them"
            )
        for field in ("rtol", "atol"):
            x = getattr(self, field)
            if x is not None and (
                isinstance(x, bool) or not isinstance(x, (int, float)) or not x >= 0
            ):
                raise ValueError(f"{name}.{field}: must be a number >= 0 or None")
        if self.max_steps is not None and (
            isinstance(self.max_steps, bool)
            or not isinstance(self.max_steps, int)
            or self.max_steps < 1
        ):
            raise ValueError(f"{name}.max_steps: must be an int >= 1 or None")
        _base.check_options(name, self.tol, self.max_iters)
        _base._count(name, "newton_steps", self.newton_steps)

    @property
    def _iterative_options(self) -> bool:
        """Whether rtol, atol or max_steps (the iterative solve's) is given."""
        return (self.rtol, self.atol, self.max_steps) != (None, None, None)

    def order(self, terms):
        return 1

    def init(self, terms, t0, t1, y0, args):
        scene = _base.scene_of(terms, "LinearlyImplicitEuler")
        if any(c.depends_on_time for c in scene.constraints):
            raise ValueError(
                "solver: pj.LinearlyImplicitEuler() holds pins and projects onto "
                "constraints fixed in time, C(q) = 0, and this scene has a driven "
                "one, C(t, q); use pj.RK4() or another diffrax solver"
            )
        return jnp.zeros_like(y0.q)  # the last step's solution: the next's guess

    def prepared(self, scene, state0):
        """This step with the direct solve's `Assembly` attached where it is
        used (`_assembled`): from the forces' particle indices, concrete here."""
        if self.assembly is not None or self.linear_solve == "iterative":
            return self
        if self.linear_solve is None and self._iterative_options:
            return self  # CG's or GMRES's options given: the iterative solve
        jacobian = self.jacobian or _default_jacobian(scene, state0.q)
        pairs = _assembled.couplings(scene) if jacobian == "potential" else None
        if pairs is None:
            if self.linear_solve == "direct":
                raise ValueError(
                    "solver: pj.LinearlyImplicitEuler(linear_solve='direct') "
                    "assembles the step's matrix from the forces' couplings, known "
                    "for Gravity, Drag, Tether, Floor and Springs (concrete "
                    'indices) with jacobian="potential"; this scene has '
                    + _unknown_coupling(scene, jacobian)
                    + ". Use linear_solve='iterative' (CG or GMRES)"
                )
            return self
        n, d = state0.q.shape
        return eqx.tree_at(
            lambda s: s.assembly,
            self,
            _assembled.assembly(pairs, n, d),
            is_leaf=lambda x: x is None,
        )

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        del made_jump, args
        scene = _base.scene_of(terms, "LinearlyImplicitEuler")
        h = t1 - t0
        q0, v0 = y0.q, y0.v
        free = _free(scene, q0)  # (n, 1): 1 where a particle may move
        # Solved for u = M^(1/2) dv: the matrix I + M^-1/2 (h^2 Hess U - h D)
        # M^-1/2 keeps the symmetry, the mass is preconditioned away, and u and the
        # residual share one unit, so one tolerance fits both of lineax's tests.
        root_m = jnp.sqrt(jnp.where(free > 0, scene.mass[:, None], 1.0))
        jacobian = self.jacobian or _default_jacobian(scene, q0)
        matvec, rhs, _ = _linearised(scene, jacobian, t1, q0, v0, h, free, root_m)
        # Warm-started from the last step's u (dv changes slowly from frame to
        # frame); the guess carries no derivative, the solution's is implicit.
        symmetric = jacobian == "potential"
        guess = jax.lax.stop_gradient(solver_state)
        u, result = self._linear(matvec, rhs, guess, symmetric)
        dv = free * u / root_m
        mass = jnp.where(free > 0, scene.mass[:, None], 0.0)
        for _ in range(self.newton_steps - 1):
            # Newton on backward Euler's R(v) = M (v - v0) - h f(t1, q0 + h v, v),
            # linearised at the iterate.
            v = v0 + dv
            matvec, _, f = _linearised(
                scene, jacobian, t1, q0 + h * v, v, h, free, root_m
            )
            residual = free * (h * f - mass * (v - v0)) / root_m
            du, more = self._linear(
                matvec, residual, jnp.zeros_like(residual), symmetric
            )
            dv = dv + free * du / root_m
            result = diffrax.RESULTS.where(
                result == diffrax.RESULTS.successful, more, result
            )
        v1 = v0 + dv
        q1 = q0 + h * v1
        if _projected(scene):
            # The fast projection's end-of-step direction (a direction fixed at
            # the predictor diverges on taut cloths at frame rates).
            tol = _base.default_tol(q0) if self.tol is None else self.tol
            q_proj, error = _no_reverse(scene, q1, tol, self.max_iters)
            v1 = _base.project_velocity(scene, q_proj, v1 + (q_proj - q1) / h)
            q1 = q_proj
            result = diffrax.RESULTS.where(
                result == diffrax.RESULTS.successful, _base.outcome(error, tol), result
            )
        y1 = State(q1, v1)
        return y1, None, dict(y0=y0, y1=y1), u, result

    def _linear(self, matvec, rhs, guess, symmetric):
        """(u, result): u, shape (n, d), with A u = rhs for the A that `matvec`
        applies, by the assembled block Cholesky where this step has an
        `assembly`, else CG (symmetric A) or GMRES from `guess`; result:
        diffrax's, a failure where the solve did not converge (or, direct, was
        not finite: A not positive definite)."""
        if self.assembly is not None:
            u = _assembled.solve(self.assembly, matvec, rhs)
            ok = jnp.all(jnp.isfinite(u))
            return u, diffrax.RESULTS.where(
                ok, diffrax.RESULTS.successful, diffrax.RESULTS.nonlinear_divergence
            )
        dtype = rhs.dtype
        eps = float(jnp.finfo(dtype).eps)
        rtol = eps**0.5 if self.rtol is None else self.rtol
        # An absolute floor on the scale of the right-hand side: lineax tests each
        # component against atol + rtol |b_i|, and components of b may be 0.
        scale = jax.lax.stop_gradient(jnp.max(jnp.abs(rhs), initial=0.0))
        atol = (rtol + eps) * scale if self.atol is None else self.atol
        structure = jax.ShapeDtypeStruct(rhs.shape, dtype)
        if symmetric:
            tags = (lx.symmetric_tag, lx.positive_semidefinite_tag)
            solver = lx.CG(rtol=rtol, atol=atol, max_steps=self.max_steps)
        else:
            tags = ()
            solver = lx.GMRES(rtol=rtol, atol=atol, max_steps=self.max_steps)
        operator = lx.FunctionLinearOperator(matvec, structure, tags)
        sol = lx.linear_solve(operator, rhs, solver, options={"y0": guess}, throw=False)
        # A solve that did not converge is this step's failure, not the
        # rollout's step cap (diffrax's max_steps_reached).
        return sol.value, diffrax.RESULTS.where(
            sol.result == lx.RESULTS.successful,
            diffrax.RESULTS.successful,
            diffrax.RESULTS.nonlinear_max_steps_reached,
        )


def _free(scene, q):
    """1 for a particle that may move, 0 for one held by a `Pin` block or of
    infinite mass; shape (n, 1)."""
    fixed = scene.inverse_mass == 0
    for c in scene.constraints:
        if isinstance(c, Pin):
            fixed = fixed.at[c.i].set(True)
    return jnp.where(fixed, 0.0, 1.0).astype(q.dtype)[:, None]


def _unknown_coupling(scene, jacobian) -> str:
    """What keeps the direct solve from this scene, in words."""
    if jacobian != "potential":
        return f'jacobian="{jacobian}"'
    for force in scene.forces:
        if type(force) not in (*_assembled.UNCOUPLED, Springs):
            return f"a {type(force).__name__} force"
    return "a Springs block with traced particle indices"


def _projected(scene) -> bool:
    """Whether any constraint other than the pins (held in the solve) is left."""
    return any(not isinstance(c, Pin) for c in scene.constraints)


def _default_jacobian(scene, q) -> str:
    """ "potential" when every force is a Drag or has a potential, else "full"."""
    for force in scene.forces:
        if isinstance(force, Drag):
            continue
        u = jax.eval_shape(lambda q, f=force: f.potential_at(0.0, q, scene.mass), q)
        if u is None:
            return "full"
    return "potential"


def _gauss_newton(springs, q0):
    """(ks, u -> G u, y -> G^T y) of a Springs block at q0, with G = dg/dq the
    Jacobian of its extensions g = |q_i - q_j| - rest, shape (s, n d)."""
    extension = lambda q: springs._extension(q)[1] - springs.rest
    _, jvp = jax.linearize(extension, q0)
    return springs.ks, jvp, jax.linear_transpose(jvp, q0)


def _forces(scene, t, q, v):
    f = jnp.zeros_like(q)
    for force in scene.forces:
        f = f + force.force(t, q, v, scene.mass)
    return f


def _linearised(scene, jacobian, t, q0, v0, h, free, root_m):
    """(matvec, rhs) of the step's system for u = M^(1/2) dv, shape (n, d) each:
    u -> M^-1/2 (M - h D - h^2 K) M^-1/2 u and M^-1/2 h (f + h K v0), on the free
    degrees of freedom (the identity on the held ones)."""
    if jacobian == "potential":
        springs = [f for f in scene.forces if isinstance(f, Springs)]

        # Springs, U = sum ks/2 g^2 with g = |l| - rest: Hess U = G^T ks G +
        # ks g Hess |l|, G = dg/dq. The Gauss-Newton part is a jvp and its
        # transpose (`_gauss_newton`); the geometric part is kept where the
        # spring is stretched (g > 0: it resists turning the spring, which
        # otherwise stretches it within a step) and left out where it is
        # compressed (g < 0: negative, the matrix indefinite, CG broken, as on a
        # falling cloth's shear springs): the Hessian of sum c |l| at q0 with
        # c = ks max(g(q0), 0) held fixed.
        tension = [
            f.ks * jnp.maximum(f._extension(q0)[1] - f.rest, 0.0) for f in springs
        ]

        def energy(q):  # the other potentials, and the springs' geometric part
            total = jnp.zeros((), q.dtype)
            for force in scene.forces:
                skip = any(force is s for s in springs)
                u = None if skip else force.potential_at(t, q, scene.mass)
                if u is not None:
                    total = total + u
            for f, c in zip(springs, tension, strict=True):
                total = total + jnp.sum(c * f._extension(q)[1])
            return total

        _, hessian = jax.linearize(jax.grad(energy), q0)
        extensions = [_gauss_newton(f, q0) for f in springs]
        f0, damping = jax.linearize(lambda v: _forces(scene, t, q0, v), v0)

        def response(dq, dv):  # K dq + D dv, with K = -(Hess U)
            stiff = hessian(dq)
            for ks, jvp, vjp in extensions:
                stiff = stiff + vjp(ks * jvp(dq))[0]
            return damping(dv) - stiff

    else:
        f0, linear = jax.linearize(lambda q, v: _forces(scene, t, q, v), q0, v0)
        response = linear

    def matvec(u):
        dv = free * u / root_m
        return free * (u - response(h * h * dv, h * dv) / root_m) + (1 - free) * u

    rhs = free * (h * (f0 + response(h * v0, jnp.zeros_like(v0)))) / root_m
    return matvec, rhs, f0
