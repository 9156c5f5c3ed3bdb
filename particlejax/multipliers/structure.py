"""The structure of a scene's multiplier system, analysed once in NumPy.

What a multiplier solver may need to know before it solves: the number of rows m,
which particles each row touches, which particles are immovable, whether
A = J W J^T is tridiagonal (a chain), and A's sparsity pattern. All of it depends
on the constraint blocks' types and particle indices and on which masses are
infinite, never on positions, so `analyse` computes it once per structure (cached
by `Structure.key`) from concrete values, and a solver prepares itself from it
(`MultiplierSolver.prepare`) before any trace.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .. import _checks
from ..constraints import LocalConstraint
from .jacobian import Jacobian

# Rows of A with more entries than this (a hub particle many rows share) make the
# ELL form wasteful: such scenes keep the matrix-free J (W (J^T x)) products.
PATTERN_MAX_WIDTH = 64


class Pattern(eqx.Module):
    """The sparsity of A = J W J^T in ELL form: row a of A has K entries, each the
    product over one shared particle p of two Jacobian entries,

        A[a, nbr[a, t]] += w[part[a, t]] G[left[a, t]] . G[right[a, t]],

    with G the Jacobian entries of every block flattened to shape (nnz, d). A CG
    iteration is then one gather and a sum, O(m K), with no scatter.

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
    # The longest chain run (rows linked by `upper`): how many doubling levels
    # the chain preconditioner needs (`cg.chain_factor`); None: unknown (m).
    longest_run: int | None = eqx.field(static=True, default=None)

    def values(self, jac: Jacobian, w) -> Float[Array, "m K"]:
        """The K entries of every row of A at this linearisation."""
        return jnp.stack(self.columns(jac, w), axis=1)

    def columns(self, jac: Jacobian, w) -> list[Float[Array, " m"]]:
        """`values` as its K columns, each shape (m,).

        Gathers of one index column at a time and per coordinate: on a CPU,
        XLA's gathers over (m, K) index arrays fused into a reduction cost
        several times as much as K one-dimensional gathers summed elementwise.
        """
        d = jac.rows[0].G.shape[-1]
        G = jnp.concatenate([r.G.reshape(-1, d) for r in jac.rows])
        coords = [G[:, c] for c in range(d)]
        out = []
        for k in range(self.nbr.shape[1]):
            left, right = self.left[:, k], self.right[:, k]
            dot = sum(g[left] * g[right] for g in coords)
            out.append(jnp.where(self.valid[:, k], w[self.part[:, k]] * dot, 0.0))
        return out

    def neighbours(self) -> Int[Array, "K m"]:
        """nbr transposed, shape (K, m): taken once before an iterative solve,
        so that each product's gather lays out x[nbr] by columns."""
        return self.nbr.T

    def product(self, columns, x: Float[Array, " m"], neighbours=None):
        """A x, shape (m,), from A's `columns` (and `neighbours()`, if taken).

        One gather of x by column (not K gathers: at 100x100-cloth sizes a CPU
        runs those several times slower) and a sum of K elementwise products
        (not a reduction over K, several times slower at 32x32 sizes)."""
        g = x[self.neighbours() if neighbours is None else neighbours]
        return sum(a * g[k] for k, a in enumerate(columns))

    def pick(self, columns, mask) -> Float[Array, " m"]:
        """Per row, the sum of the entries of `columns` where mask (m, K) holds
        (`diagonal`: A's diagonal; `upper`: its chain superdiagonal)."""
        return sum(jnp.where(mask[:, k], a, 0.0) for k, a in enumerate(columns))


class Structure:
    """The structure of a multiplier system (NumPy, no tracers).

    n, d: particles and dimension.  sizes: rows of each constraint block (0 for an
    empty block), so m = sum(sizes).  local: every block with rows is a
    `LocalConstraint` (else some rows touch every particle).
    rows, particles: the (row, particle) pair of every Jacobian entry, in the order
    of `Jacobian`'s flattened entries, shape (P,) each.
    movable: finite-mass particles, shape (n,); all True when the masses are traced
    (a superset of the real couplings: still correct).
    key: hashable, equal exactly for structures that are the same.

    Built by `analyse`; `tridiagonal` and `pattern` are computed on first use and
    kept with the structure, which `analyse` caches by key.
    """

    def __init__(self, n, d, sizes, local, rows, particles, movable, key):
        self.n, self.d, self.sizes, self.local = n, d, tuple(sizes), local
        self.rows, self.particles, self.movable, self.key = (
            rows,
            particles,
            movable,
            key,
        )
        self.choices: dict = {}  # Auto's choice, by its candidates

    @property
    def m(self) -> int:
        return sum(self.sizes)

    @functools.cached_property
    def tridiagonal(self) -> bool:
        """Whether A = J W J^T is tridiagonal: each movable particle's rows are at
        most two, and consecutive."""
        keep = self.movable[self.particles]
        rows, particles = self.rows[keep], self.particles[keep]
        if rows.size == 0:
            return True
        lo = np.full(self.n, np.iinfo(np.int64).max)
        hi = np.full(self.n, -1)
        np.minimum.at(lo, particles, rows)
        np.maximum.at(hi, particles, rows)
        touched = hi >= 0
        count = np.bincount(particles, minlength=self.n)
        return bool(np.all((hi - lo)[touched] <= 1) and np.all(count[touched] <= 2))

    @functools.cached_property
    def pattern(self) -> Pattern | None:
        """The `Pattern` of A, or None (rows on the general path touch every
        particle, or a row of A would have more than PATTERN_MAX_WIDTH entries)."""
        if not self.local or self.m == 0:
            return None
        with jax.ensure_compile_time_eval():  # concrete arrays, even in a trace
            return _build_pattern(self)


_cache: dict = {}


def analyse(constraints, mass, d: int) -> Structure | None:
    """The `Structure` of these constraint blocks over particles of `mass` (n,) in
    d dimensions; None when a block's particle indices are traced (the structure
    cannot be known then: prepare the solver on the concrete scene first, as
    `Scene.resolved` does). Cached by structure.

    Raises ValueError if a `LocalConstraint` element touches a particle twice
    (its rows' Jacobian entries would overlap, which the O(nnz) products assume
    they never do).
    """
    with jax.ensure_compile_time_eval():  # a closed-over scene is still concrete
        masses = _checks.values(mass)
        n = int(np.shape(mass)[0])
        parts, indices = [], []
        for c in constraints:
            if isinstance(c, LocalConstraint):
                index = _checks.values(c.particles())
                if index is None:
                    return None
                shapes = tuple(np.shape(x) for x in jax.tree.leaves(c.params()))
                parts.append(
                    (type(c), c.size(n, d), index.shape, index.tobytes(), shapes)
                )
            else:
                index = None
                parts.append((type(c), c.size(n, d)))
            indices.append(index)
        movable = np.ones(n, bool) if masses is None else np.isfinite(masses)
        key = (n, d, movable.tobytes(), tuple(parts))
        if key not in _cache:
            if len(_cache) > 64:
                _cache.clear()
            _cache[key] = _build(constraints, indices, movable, n, d, key)
    return _cache[key]


def _build(constraints, indices, movable, n, d, key) -> Structure:
    rows, particles, sizes, start, local = [], [], [], 0, True
    for b, (block, index) in enumerate(zip(constraints, indices, strict=True)):
        m = block.size(n, d)
        sizes.append(m)
        if m == 0:
            continue
        if index is None:
            local = False
            index = np.broadcast_to(np.arange(n), (m, n))
        else:
            _check_touches_once(b, block, index)
            index = np.repeat(index, m // max(len(index), 1), axis=0)
        r = np.broadcast_to(start + np.arange(m)[:, None], index.shape)
        rows.append(r.ravel())
        particles.append(index.ravel())
        start += m
    cat = lambda xs: np.concatenate(xs) if xs else np.zeros(0, np.int64)
    return Structure(n, d, sizes, local, cat(rows), cat(particles), movable, key)


def _check_touches_once(b: int, block, index: np.ndarray) -> None:
    if index.shape[1] < 2:
        return
    s = np.sort(index, axis=1)
    twice = np.any(s[:, 1:] == s[:, :-1], axis=1)
    if twice.any():
        e = int(np.argmax(twice))
        raise ValueError(
            f"constraints[{b}] ({type(block).__name__}): element {e} touches "
            f"particle(s) {index[e].tolist()} more than once; an element of a "
            "LocalConstraint must touch each particle once"
        )


def _build_pattern(structure: Structure) -> Pattern | None:
    # The (row, particle) pair of every Jacobian entry, in the order of
    # Jacobian's flattened G.
    row, particle, m, n = structure.rows, structure.particles, structure.m, structure.n
    entry = np.arange(row.size)
    keep = structure.movable[particle]  # an immovable particle adds nothing to A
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
    upper[:-1] &= _chain_runs(valid, nbr, upper)[:, None]
    upper[-1] = False
    as_jnp = lambda x: jnp.asarray(x)
    arrays = map(as_jnp, (nbr, left, right, part, valid, diagonal, upper))
    return Pattern(*arrays, longest_run=_longest_run(upper.any(axis=1)[:-1]))


def _longest_run(links) -> int:
    """The longest run of rows joined by links (shape (m - 1,)), in rows."""
    if links.size == 0:
        return 1
    edges = np.flatnonzero(np.diff(np.concatenate([[0], links.astype(int), [0]])))
    return int(np.max(edges[1::2] - edges[::2], initial=0)) + 1


def _chain_runs(valid, nbr, upper) -> np.ndarray:
    """links[c - 1]: rows c - 1 and c lie in one chain run, found greedily: row c
    joins the run of row c - 1 when they couple and c couples with no earlier row
    of the run. Shape (m - 1,). (A loop over rows, in NumPy, once per structure.)"""
    m = valid.shape[0]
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
    return links
