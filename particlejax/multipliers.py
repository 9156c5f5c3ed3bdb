"""The multiplier system of Witkin and Baraff.

With W = diag(1/m), J = dC/dq and Q the applied force, the constraint force
Qc = J^T lam keeps C(q) = 0 when

    (J W J^T) lam = -Jdot v - J W Q - ks C - kd Cdot.

`Jacobian` holds the linearised rows of every constraint block and gives the
products J u, J^T lam, the dense J and the diagonal of J W J^T, each costing
O(nnz). `Dense` and `CG` solve the system behind one interface.

Redundant constraints make J W J^T singular (a rigid triangle with an extra rod, a
rod between two immovable particles), and a taut straight row of rods under a
transverse load makes it singular with b outside its range. Every solver therefore
solves the Tikhonov-regularised system M = A + eps D, D = diag(A) (ones for rows
that touch only immovable particles), eps = sqrt(dtype epsilon), refined by
iterated Tikhonov:

    lam_0 = M^-1 b,   lam_k+1 = lam_0 + M^-1 (eps D lam_k)

(k = REFINEMENTS = 1 step). M is positive definite always. In a mode of A of
(Jacobi-scaled) eigenvalue lambda the error is (eps / lambda)^(k + 1): working
precision for well-posed systems, but 1e-3 relative at lambda = 4e-7 (nearly
collinear rods with masses 1e6 apart: a known limit, tests/test_properties.py).
In the null space of A, lam grows only like (k + 1) b / eps, where J^T of it
vanishes (a null vector x of A has W^(1/2) J^T x = 0), so the accelerations are
those of the least-squares answer (in the Jacobi-scaled norm) and nothing
overflows.
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from . import _checks
from .constraints import LocalConstraint, Rows


class Jacobian(eqx.Module):
    """J = dC/dq of all constraint blocks, as rows of local entries.

    rows: one `Rows` per block.  n: number of particles (static).
    """

    rows: tuple[Rows, ...]
    n: int = eqx.field(static=True)

    @property
    def sizes(self) -> list[int]:
        return [r.C.shape[0] for r in self.rows]

    @property
    def m(self) -> int:
        return sum(self.sizes)

    def _cat(self, name):
        return jnp.concatenate([getattr(r, name) for r in self.rows])

    @property
    def C(self):
        """C(q), shape (m,)."""
        return self._cat("C")

    @property
    def Cdot(self):
        """J v, shape (m,)."""
        return self._cat("Cdot")

    @property
    def jdotv(self):
        """Jdot v, shape (m,)."""
        return self._cat("jdotv")

    def mv(self, u: Float[Array, "n d"]) -> Float[Array, " m"]:
        """J u for u of shape (n, d)."""
        return jnp.concatenate(
            [jnp.sum(r.G * u[r.index], axis=(1, 2)) for r in self.rows]
        )

    def rmv(self, lam: Float[Array, " m"]) -> Float[Array, "n d"]:
        """J^T lam, shape (n, d): a scatter-add of each row's entries."""
        d = self.rows[0].G.shape[-1]
        out = jnp.zeros((self.n, d), lam.dtype)
        for r, part in zip(
            self.rows, jnp.split(lam, np.cumsum(self.sizes)[:-1]), strict=True
        ):
            out = out.at[r.index].add(r.G * part[:, None, None])
        return out

    def dense(self) -> Float[Array, "m n d"]:
        """The full Jacobian, shape (m, n, d), for small systems."""
        blocks = []
        for r in self.rows:
            m = r.C.shape[0]
            full = jnp.zeros((m, self.n, r.G.shape[-1]), r.G.dtype)
            blocks.append(full.at[jnp.arange(m)[:, None], r.index].add(r.G))
        return jnp.concatenate(blocks)

    def diagonal(self, w: Float[Array, " n"]) -> Float[Array, " m"]:
        """diag(J W J^T), shape (m,), from the local entries alone.

        Exact when an element touches each particle once, as every library block
        does (the general path's index lists every particle once too).
        """
        return jnp.concatenate(
            [jnp.sum(w[r.index][..., None] * r.G**2, axis=(1, 2)) for r in self.rows]
        )


def _coupling(w, index_a, G_a, index_b, G_b):
    """A[a, b] = sum over shared particles p of w_p G_a[p] . G_b[p], row by row.

    index_*: shape (r, k_*); G_*: shape (r, k_*, d). Returns shape (r,).
    """
    same = index_a[:, :, None] == index_b[:, None, :]  # (r, k_a, k_b)
    dots = jnp.einsum("rad,rbd->rab", G_a, G_b)
    return jnp.sum(jnp.where(same, w[index_a][:, :, None] * dots, 0.0), axis=(1, 2))


def superdiagonal(jac: Jacobian, w) -> Float[Array, " m-1"]:
    """A[a, a + 1] of A = J W J^T, shape (m - 1,), in O(m k^2)."""
    parts = []
    previous = None
    for r in jac.rows:
        if previous is not None:  # the pair across two blocks
            parts.append(
                _coupling(w, previous.index[-1:], previous.G[-1:], r.index[:1], r.G[:1])
            )
        parts.append(_coupling(w, r.index[:-1], r.G[:-1], r.index[1:], r.G[1:]))
        previous = r
    return jnp.concatenate(parts)


def linearize(constraints, q, v) -> Jacobian:
    """Linearise every constraint block at (q, v); blocks of no rows are left out."""
    rows = (c.linearize(q, v) for c in constraints)
    return Jacobian(tuple(r for r in rows if r.C.shape[0] > 0), q.shape[0])


# One step. More would shrink the bias in nearly singular modes ((eps/lambda)^(k+1))
# but grow the null-space part of lam of a singular, inconsistent system (k b / eps),
# whose rounding then drives a kicked taut row of rods unstable (measured: k = 2 or
# 3 blow up at t = 0.68 where k = 1 runs; tests/test_degenerate.py).
REFINEMENTS = 1


def _refined(solve, r, eps_r):
    """Iterated Tikhonov: x0 = M^-1 r, x_k+1 = x0 + M^-1 (eps D x_k), k = REFINEMENTS.

    `eps_r(x)` gives eps D x in the solve's own scaling. After k steps the error in
    a mode of eigenvalue lambda is (eps / lambda)^(k + 1)."""
    x0 = solve(r)
    x = x0
    for _ in range(REFINEMENTS):
        x = x0 + solve(eps_r(x))
    return x


def _regularisation(dtype):
    # sqrt(eps): 1.5e-8 in float64, 3.5e-4 in float32. Smaller lets the null space
    # of a singular, inconsistent system (lam ~ b / eps) lose accelerations to
    # rounding, and makes CG on stiff cloths stall; after the refinement step the
    # bias on a well-posed system is (eps / lambda)^2.
    return float(jnp.finfo(dtype).eps) ** 0.5


def _scale(jac: Jacobian, w):
    """diag(A), with rows that touch only immovable particles set to 1."""
    D = jac.diagonal(w)
    return jnp.where(D > 0, D, 1.0)


class Info(eqx.Module):
    """What a multiplier solve reports.

    iterations: CG iterations (0 for a direct solve), shape ().
    converged: whether the tolerance was met, shape ().
    """

    iterations: Int[Array, ""]
    converged: Bool[Array, ""]


class MultiplierSolver(eqx.Module):
    """Solves (J W J^T) lam = b. Subclasses implement `solve`."""

    @abc.abstractmethod
    def solve(
        self, jac: Jacobian, w: Float[Array, " n"], b: Float[Array, " m"]
    ) -> tuple[Float[Array, " m"], Info]:
        """lam, shape (m,), and an `Info`. w: inverse masses, shape (n,)."""


def _direct(jac: Jacobian, w, b, operator, solver):
    """The regularised direct solve shared by `Dense` and `Tridiagonal`.

    Jacobi scaling s = diag(A)^-1/2 makes the diagonal one, so eps is relative to
    every row however its masses compare with the others'. `operator(s, eps)` builds
    M = s A s + eps I in the solver's format; it is factorised once and reused by
    every refinement step.
    """
    s = 1 / jnp.sqrt(_scale(jac, w))
    eps = _regularisation(b.dtype)
    op = operator(s, eps)
    state = solver.init(op, {})
    # throw=False: a blown-up state must reach simulate's non-finite check, which
    # names the time, rather than stop here inside lineax.
    solve = lambda r: lx.linear_solve(op, r, solver, state=state, throw=False).value
    y = _refined(solve, s * b, lambda y: eps * y)
    return s * y, Info(jnp.array(0), jnp.array(True))


class Dense(MultiplierSolver):
    """Assemble A = J W J^T, shape (m, m), and solve by Cholesky (lineax).

    Best for small m; its cost grows as m^3.
    """

    def solve(self, jac, w, b):
        J = jac.dense().reshape(jac.m, -1)
        A = (J * jnp.repeat(w, J.shape[1] // w.shape[0])) @ J.T

        def operator(s, eps):
            M = s[:, None] * A * s[None, :] + eps * jnp.eye(jac.m, dtype=A.dtype)
            return lx.MatrixLinearOperator(M, lx.positive_semidefinite_tag)

        return _direct(jac, w, b, operator, lx.Cholesky())


class Tridiagonal(MultiplierSolver):
    """O(m) direct solve (lineax's tridiagonal LAPACK solve) for scenes whose rows
    couple only to their neighbours: every movable particle is touched by at most
    two rows, and those consecutive. A chain of rods listed in order is one; so is
    any rope. `Scene` refuses it for other topologies (see `tridiagonal_ok`).
    """

    def solve(self, jac, w, b):
        def operator(s, eps):
            diag = jac.diagonal(w) * s * s + eps
            off = superdiagonal(jac, w) * s[:-1] * s[1:]
            return lx.TridiagonalLinearOperator(diag, off, off)

        return _direct(jac, w, b, operator, lx.Tridiagonal())


def rows_by_particle(constraints, n: int, d: int):
    """(row, particle) pairs of every constraint row, as NumPy arrays, or None if an
    index array is traced. The general path (`Implicit`) touches every particle."""
    rows, particles, start = [], [], 0
    for block in constraints:
        m = block.size(n, d)
        if isinstance(block, LocalConstraint):
            index = _checks.values(block.particles())
            if index is None:
                return None
            index = np.repeat(index, m // max(len(index), 1), axis=0)
        else:
            index = np.broadcast_to(np.arange(n), (m, n))
        r = np.broadcast_to(start + np.arange(m)[:, None], index.shape)
        rows.append(r.ravel())
        particles.append(index.ravel())
        start += m
    if not rows:
        return np.zeros(0, int), np.zeros(0, int)
    return np.concatenate(rows), np.concatenate(particles)


def tridiagonal_ok(constraints, mass, d: int) -> bool | None:
    """Whether J W J^T is tridiagonal: each movable particle's rows are at most two,
    and consecutive. None when it cannot be told (traced indices or masses)."""
    with jax.ensure_compile_time_eval():  # a closed-over scene is still concrete
        mass = _checks.values(mass)
        pairs = None if mass is None else rows_by_particle(constraints, len(mass), d)
    if pairs is None:
        return None
    rows, particles = pairs
    movable = np.isfinite(mass)[particles]
    rows, particles = rows[movable], particles[movable]
    if rows.size == 0:
        return True
    lo = np.full(len(mass), np.iinfo(np.int64).max)
    hi = np.full(len(mass), -1)
    np.minimum.at(lo, particles, rows)
    np.maximum.at(hi, particles, rows)
    touched = hi >= 0
    count = np.bincount(particles, minlength=len(mass))
    return bool(np.all((hi - lo)[touched] <= 1) and np.all(count[touched] <= 2))


class Pattern(eqx.Module):
    """The sparsity of A = J W J^T, found once (NumPy) from the particle indices of
    `LocalConstraint` blocks, in ELL form: row a of A has K entries, each the
    product over one shared particle p of two Jacobian entries,

        A[a, nbr[a, t]] += w[part[a, t]] G[left[a, t]] . G[right[a, t]],

    with G the Jacobian entries of every block flattened to shape (nnz, d). A CG
    iteration is then one gather and a sum, O(m K), with no scatter: 24 against
    44 us for J (W (J^T x)) on a 32x32 cloth (m = 1990, K = 8) on this CPU.

    All fields have shape (m, K); padding has valid = False. diagonal marks the
    entries of A[a, a]; upper those of A[a, a + 1] where rows a and a + 1 lie in
    one chain run (a maximal run of rows each coupled only to its neighbours in
    the run). The tridiagonal part of A over the runs is then block diagonal with
    principal blocks of A, so positive definite: CG's preconditioner (exact for a
    chain, a line relaxation over a cloth's rows and columns).
    """

    nbr: Int[Array, "m K"]
    left: Int[Array, "m K"]
    right: Int[Array, "m K"]
    part: Int[Array, "m K"]
    valid: Bool[Array, "m K"]
    diagonal: Bool[Array, "m K"]
    upper: Bool[Array, "m K"]

    def values(self, jac: Jacobian, w) -> Float[Array, "m K"]:
        """The K entries of every row of A at this linearisation."""
        d = jac.rows[0].G.shape[-1]
        G = jnp.concatenate([r.G.reshape(-1, d) for r in jac.rows])
        products = jnp.sum(G[self.left] * G[self.right], axis=-1)
        return jnp.where(self.valid, w[self.part] * products, 0.0)


# Rows of A with more entries than this (a hub particle many rows share) make the
# ELL form wasteful: such scenes keep the matrix-free J (W (J^T x)) products.
PATTERN_MAX_WIDTH = 64

_pattern_cache: dict = {}
_choice_cache: dict = {}


def _cached(cache: dict, key, make):
    if key is None:
        return make()
    if key not in cache:
        if len(cache) > 64:
            cache.clear()
        cache[key] = make()
    return cache[key]


def structure_key(constraints, mass, d: int):
    """What the solver's choice and the sparsity depend on, hashable: each block's
    type, particle indices and parameter shapes, which particles are immovable, d.
    None when an index is traced or a block is on the general path. (It spares
    `simulate` the structure analysis on every call: 8-link chain, 1.32 -> 1.2 ms
    per call.)"""
    with jax.ensure_compile_time_eval():
        mass = _checks.values(mass)
        parts = []
        for c in constraints:
            if not isinstance(c, LocalConstraint):
                return None
            index = _checks.values(c.particles())
            if index is None:
                return None
            shapes = tuple(np.shape(x) for x in jax.tree_util.tree_leaves(c.params()))
            parts.append((type(c), index.shape, index.tobytes(), shapes))
    movable = "traced" if mass is None else np.isfinite(mass).tobytes()
    return d, movable, tuple(parts)


def sparsity(constraints, mass, n: int, d: int) -> Pattern | None:
    """The `Pattern` of A for these blocks, or None when it cannot be found (traced
    indices, or a block on the general path, whose rows touch every particle)."""
    blocks = [c for c in constraints if c.size(n, d) > 0]
    if not blocks or not all(isinstance(c, LocalConstraint) for c in blocks):
        return None
    key = structure_key(blocks, mass, d)
    if key is None:
        return None
    with jax.ensure_compile_time_eval():
        mass = _checks.values(mass)
    fixed = np.zeros(n, bool) if mass is None else ~np.isfinite(mass)
    return _cached(_pattern_cache, key, lambda: _build_pattern(blocks, fixed, n, d))


def _build_pattern(blocks, fixed, n, d):
    # The (row, particle) pair of every Jacobian entry, in the order of
    # Jacobian's flattened G.
    row, particle = rows_by_particle(blocks, n, d)
    m = sum(block.size(n, d) for block in blocks)
    entry = np.arange(row.size)
    keep = ~fixed[particle]  # an immovable particle adds nothing to A
    row, particle, entry = row[keep], particle[keep], entry[keep]
    # Every pair of entries that share a particle is one term of A.
    order = np.argsort(particle, kind="stable")
    row, particle, entry = row[order], particle[order], entry[order]
    count = np.bincount(particle, minlength=n)
    first = np.cumsum(count) - count
    rep = count[particle]
    a = np.repeat(np.arange(row.size), rep)
    b = first[particle[a]] + np.arange(a.size) - np.repeat(np.cumsum(rep) - rep, rep)
    pa, pb = row[a], row[b]
    # ELL layout: the terms of row a side by side.
    order = np.argsort(pa, kind="stable")
    a, b, pa, pb = a[order], b[order], pa[order], pb[order]
    width = np.bincount(pa, minlength=m)
    K = max(int(width.max(initial=0)), 1)
    if K > PATTERN_MAX_WIDTH:
        return None
    slot = np.arange(pa.size) - np.repeat(np.cumsum(width) - width, width)
    full = lambda fill: np.full((m, K), fill, dtype=np.int32)
    nbr, left, right, part = (
        np.repeat(np.arange(m, dtype=np.int32)[:, None], K, 1),
        full(0),
        full(0),
        full(0),
    )
    valid = np.zeros((m, K), bool)
    nbr[pa, slot], left[pa, slot], right[pa, slot] = pb, entry[a], entry[b]
    part[pa, slot], valid[pa, slot] = particle[a], True
    diagonal = valid & (nbr == np.arange(m)[:, None])
    upper = valid & (nbr == np.arange(m)[:, None] + 1)
    # Chain runs, greedily: row c joins the run of row c - 1 when they couple and c
    # couples with no earlier row of the run.
    coupled = upper.any(axis=1)[:-1]
    far = np.where(valid & (nbr < np.arange(m)[:, None] - 1), nbr, -1).max(axis=1)
    links = np.zeros(max(m - 1, 0), bool)
    run = 0
    for c, (joins, back) in enumerate(
        zip(coupled.tolist(), far[1:].tolist(), strict=True), 1
    ):
        if joins and back < run:
            links[c - 1] = True
        else:
            run = c
    upper[:-1] &= links[:, None]
    upper[-1] = False
    as_jnp = lambda x: jnp.asarray(x)
    return Pattern(*map(as_jnp, (nbr, left, right, part, valid, diagonal, upper)))


class Auto(MultiplierSolver):
    """Picks a solver by the scene's structure and size: `Tridiagonal` when the
    rows form a chain, `Dense` for up to `dense_max` rows, `CG` beyond.

    The choice is made once, when a rollout or an acceleration first meets the
    scene (`resolve`); traced indices fall back to the size rule.
    """

    # Measured crossover with the sparse CG (RK4 on pj.scenes.cloth, float64, this
    # 2-core CPU, ms per step): m = 46 rows Dense 0.13, CG 0.32; m = 90 Dense 0.55,
    # CG 0.52; m = 118 Dense 0.99, CG 0.65.
    dense_max: int = eqx.field(static=True, default=90)

    def choose(self, constraints, mass, n: int, d: int) -> MultiplierSolver:
        key = structure_key(constraints, mass, d)
        key = None if key is None else (self.dense_max, key)
        return _cached(
            _choice_cache, key, lambda: self._choose(constraints, mass, n, d)
        )

    def _choose(self, constraints, mass, n, d):
        if tridiagonal_ok(constraints, mass, d) is True:
            return Tridiagonal()
        m = sum(block.size(n, d) for block in constraints)
        if m <= self.dense_max:
            return Dense()
        return CG().prepared(constraints, mass, n, d)

    def solve(self, jac, w, b):
        # Reached only under a trace that could not resolve the structure.
        solver = Dense() if jac.m <= self.dense_max else CG()
        return solver.solve(jac, w, b)


class CG(MultiplierSolver):
    """Matrix-free conjugate gradients (lineax): A x = J (W (J^T x)) by jvp/vjp-
    shaped products, Jacobi preconditioner from the local Jacobians, O(nnz) per
    iteration. Reverse mode goes through lineax's implicit differentiation, not
    through the iterations.

    With a `Pattern` (attached by `Scene.resolved` for library blocks) each
    iteration is a gather over the sparse rows of A and the preconditioner is the
    tridiagonal solve of A's chain runs (exact for a rope, a line relaxation over a
    cloth's rows and columns); without one, J (W (J^T x)) and Jacobi.

    rtol, atol: stopping tolerances, each relative to the largest entry of the
    right-hand side; None means eps**(5/8) of the dtype (about 1.6e-10 in
    float64, 4.8e-5 in float32).
    max_steps: iteration cap per solve; None means 10 m. Reaching it does not
    raise: `Info.converged` (see `pj.solve_info`) reports it.
    sparse: False keeps the matrix-free products and Jacobi even where a
    `Pattern` could be found.
    pattern: attached by `prepared`; leave it None.
    """

    rtol: float | None = eqx.field(static=True, default=None)
    atol: float | None = eqx.field(static=True, default=None)
    max_steps: int | None = eqx.field(static=True, default=None)
    sparse: bool = eqx.field(static=True, default=True)
    pattern: Pattern | None = None

    def __check_init__(self):
        for name in ("rtol", "atol"):
            value = getattr(self, name)
            if value is None:
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise TypeError(f"CG.{name}: expected a number, got {value!r}")
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(
                    f"CG.{name}: must be a finite number >= 0, got {value}"
                )
        if self.max_steps is not None and not (
            isinstance(self.max_steps, int)
            and not isinstance(self.max_steps, bool)
            and self.max_steps > 0
        ):
            raise ValueError(f"CG.max_steps: must be an int > 0, got {self.max_steps}")

    def prepared(self, constraints, mass, n: int, d: int) -> CG:
        """This CG with the sparsity `Pattern` of A attached when it can be found
        (library blocks with concrete indices); `Scene.resolved` calls it."""
        if self.pattern is not None or not self.sparse:
            return self
        pattern = sparsity(constraints, mass, n, d)
        if pattern is None:
            return self
        return eqx.tree_at(
            lambda s: s.pattern, self, pattern, is_leaf=lambda x: x is None
        )

    def solve(self, jac, w, b):
        eps = _regularisation(b.dtype)
        struct = jax.ShapeDtypeStruct(b.shape, b.dtype)
        if self.pattern is None:
            # Matrix-free: J (W (J^T x)), a scatter and a gather per iteration.
            D = _scale(jac, w)
            product = lambda x: jac.mv(w[:, None] * jac.rmv(x))
            # It shapes the iterations, not the answer: no gradient through it.
            preconditioner = lx.DiagonalLinearOperator(
                jax.lax.stop_gradient(1 / ((1 + eps) * D))
            )
        else:
            pattern = self.pattern
            A = pattern.values(jac, w)
            diag = jnp.sum(jnp.where(pattern.diagonal, A, 0.0), axis=1)
            D = jnp.where(diag > 0, diag, 1.0)
            product = lambda x: jnp.sum(A * x[pattern.nbr], axis=1)
            # The chain runs of A (tridiagonal, positive definite) + eps D.
            upper = jnp.sum(jnp.where(pattern.upper, A, 0.0), axis=1)[:-1]
            zero = jnp.zeros(1, b.dtype)
            lower, main, upper = jax.lax.stop_gradient(
                (
                    jnp.concatenate([zero, upper]),
                    (1 + eps) * D,
                    jnp.concatenate([upper, zero]),
                )
            )
            preconditioner = lx.FunctionLinearOperator(
                lambda r: jax.lax.linalg.tridiagonal_solve(
                    lower, main, upper, r[:, None]
                )[:, 0],
                struct,
            )

        op = lx.FunctionLinearOperator(
            lambda x: product(x) + eps * D * x, struct, lx.positive_semidefinite_tag
        )
        # eps^(5/8); tighter stalls at round-off on ill-conditioned cloths.
        tol = float(jnp.finfo(b.dtype).eps) ** 0.625
        rtol = tol if self.rtol is None else self.rtol
        atol = rtol if self.atol is None else self.atol
        solver = lx.CG(rtol=rtol, atol=atol, max_steps=self.max_steps)
        options = {
            "preconditioner": lx.TaggedLinearOperator(
                preconditioner, lx.positive_semidefinite_tag
            )
        }
        # lineax tests the residual against atol + rtol |r|; solving for r / max|b|
        # makes atol relative to the largest entry of b, so rows with b_i = 0 do
        # not demand the impossible, and the refinement step (whose right-hand side
        # is ~eps smaller) is solved to the same absolute residual as the first
        # solve, not to a relative one it would spend as many iterations on.
        scale = jnp.max(jnp.abs(b), initial=0.0)
        scale = jnp.where(scale > 0, scale, 1.0)

        def solve(r):
            # throw=False: a singular system with b outside the range of A (a taut
            # row of rods under a transverse load) cannot meet the tolerance, yet
            # its iterate gives the least-squares accelerations; Info says so.
            sol = lx.linear_solve(op, r / scale, solver, options=options, throw=False)
            return sol.value * scale, sol

        x1, first = solve(b)
        dx, refine = solve(eps * D * x1)
        steps = first.stats["num_steps"] + refine.stats["num_steps"]
        ok = (first.result == lx.RESULTS.successful) & (
            refine.result == lx.RESULTS.successful
        )
        return x1 + dx, Info(steps, ok)


class Baumgarte(eqx.Module):
    """Baumgarte feedback: the terms -ks C - kd Cdot of the multiplier system pull
    numerical drift back to C = 0.

    ks: stiffness (1/time^2) >= 0, shape (). kd: damping (1/time) >= 0, shape ().
    Defaults: ks = 1000, kd = 2 sqrt(ks) ~ 63.2, critically damped with a time
    constant 1/sqrt(ks) ~ 0.03 s, chosen by the drift study of `particlejax.bench`
    (8-link chain, RK4, 100 s; `python -m particlejax.bench`): at dt = 1e-3 it
    gave max |C| 2.7e-8, ten times less than ks = 100, kd = 20 (2.6e-7), against
    2.1e-3 with no feedback, and ten times less energy drift; at dt = 1e-2 it
    still had the least drift (2.3e-4). Stiffer gains did worse (ks = 1e4 doubles
    the drift, ks = 1e5 blows up at dt = 1e-2): the feedback's own rate sqrt(ks)
    must stay well inside the step's stability limit, sqrt(ks) dt <~ 0.3.
    """

    ks: Float[Array, ""]
    kd: Float[Array, ""]

    # Critically damped: kd = 2 sqrt(ks). See the docstring for the measurement.
    def __init__(self, ks=1000.0, kd=2 * 1000.0**0.5):
        self.ks = _checks.as_float("Baumgarte.ks", ks, ndim=0)
        self.kd = _checks.as_float("Baumgarte.kd", kd, ndim=0)
        _checks.check_nonnegative("Baumgarte.ks", self.ks)
        _checks.check_nonnegative("Baumgarte.kd", self.kd)


def rhs(jac: Jacobian, w, Q, feedback: Baumgarte) -> Float[Array, " m"]:
    """b = -Jdot v - J W Q - ks C - kd Cdot, shape (m,)."""
    return (
        -jac.jdotv
        - jac.mv(w[:, None] * Q)
        - feedback.ks * jac.C
        - feedback.kd * jac.Cdot
    )
