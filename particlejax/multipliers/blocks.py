"""BlockTridiagonal: a direct solve for grid-like systems (cloths), by levels."""

from __future__ import annotations

import functools
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Int

from .base import Info, MultiplierSolver
from .regularisation import refined, regularisation
from .structure import Pattern


class Layout(eqx.Module):
    """Where A's entries go in its block tridiagonal form.

    The rows of A = J W J^T are split into nb blocks of at most b rows (levels of a
    breadth-first search over the rows' couplings, merged while they fit), so
    that a row couples only to rows of its own block and of the two beside it.
    With D_I, shape (b, b), the diagonal blocks and E_I = A[block I, block I + 1]
    the blocks above them, A = R^T R with R block upper bidiagonal (block
    Cholesky, a `lax.scan` over the blocks: O(nb b^3), O(nb b^2) a solve).

    slot: each row's place in the padded (nb * b) layout, shape (m,).
    target: for each ELL entry of the `Pattern`, shape (m, K), its flat index
    into the concatenated D (nb, b, b) and E (nb - 1, b, b) blocks; entries below
    the block diagonal, and padding, point one past the end (dropped).
    padded: padding rows of the layout, shape (nb * b,).
    """

    slot: Int[Array, " m"]
    target: Int[Array, "m K"]
    padded: Bool[Array, " nb_b"]
    blocks: int = eqx.field(static=True)
    size: int = eqx.field(static=True)

    @property
    def entries(self) -> int:
        return self.blocks * self.size * self.size


class BlockTridiagonal(MultiplierSolver):
    """Direct solve of A = J W J^T by block Cholesky over levels of its rows.

    For scenes whose rows form a mesh rather than a chain (a cloth: each block
    holds the rods of about one row of the grid, b ~ 2 n rows for an n x n
    cloth): cost O(nb b^3) per factorisation, O(nb b^2) per solve, against the
    sparse CG's iterations, and exact (to the shared Tikhonov regularisation
    and its refinement step, as `Dense`), however ill-conditioned A is near a
    taut row. `factorised` keeps one factorisation for several right-hand
    sides (not for several linearisations: a factorisation reused across a
    projection's Newton iterations stops converging on a taut cloth, README).

    Needs the sparsity `Pattern` of A (library blocks with concrete indices);
    refused with a ValueError otherwise. Not one of `pj.Auto()`'s candidates:
    on a CPU its factorisation costs more than the sparse CG's loose solves on
    the catalog cloths (README, "Large steps"); pass it by name
    (`multipliers=pj.BlockTridiagonal()`, CLI `--multipliers block-tridiagonal`).

    layout, pattern: attached by `prepare`; leave them None.
    """

    name: ClassVar[str] = "block-tridiagonal"

    pattern: Pattern | None = None
    layout: Layout | None = None

    def validate(self, structure):
        if structure is not None and structure.m > 0 and structure.pattern is None:
            raise ValueError(
                "multipliers: pj.BlockTridiagonal() needs the sparsity pattern of "
                "J W J^T (library constraint blocks whose rows touch few "
                "particles); use pj.Auto(), pj.Dense() or pj.CG()"
            )

    def prepare(self, structure):
        if self.layout is not None or structure is None:
            return self
        layout = _layout_of(structure)
        if layout is None:
            return self
        return BlockTridiagonal(structure.pattern, layout)

    def solve(self, jac, w, b):
        if jac.m == 0:
            return jnp.zeros_like(b), Info(jnp.array(0), jnp.array(True))
        return self.factorised(jac, w)(b), Info(jnp.array(0), jnp.array(True))

    def factorised(self, jac, w):
        """b -> lam with (J W J^T) lam = b, shape (m,), from one factorisation
        (Jacobi-scaled, regularised by eps I and refined once, as `Dense`)."""
        if self.layout is None:
            raise ValueError(
                "pj.BlockTridiagonal: not prepared for this scene's structure "
                "(its particle indices were traced before the scene was resolved); "
                "resolve the scene first (scene.resolved(d))"
            )
        pattern, layout = self.pattern, self.layout
        nb, size = layout.blocks, layout.size
        A = pattern.values(jac, w)
        diag = jnp.sum(jnp.where(pattern.diagonal, A, 0.0), axis=1)
        s = 1 / jnp.sqrt(jnp.where(diag > 0, diag, 1.0))
        dtype = A.dtype
        eps = regularisation(dtype)
        # s A s in the padded layout: rows of s_a A[a, c] s_c; padding rows get 1.
        scaled = s[:, None] * A * s[pattern.nbr]
        flat = jnp.zeros(2 * layout.entries - size * size, dtype)
        flat = flat.at[layout.target].add(scaled, mode="drop")
        D = flat[: layout.entries].reshape(nb, size, size)
        E = flat[layout.entries :].reshape(nb - 1, size, size)
        extra = jnp.where(layout.padded, 1.0, eps).reshape(nb, size)
        D = D + extra[:, :, None] * jnp.eye(size, dtype=dtype)
        L, X = _factor(D, E)

        def solve_scaled(r):
            padded = jnp.zeros(nb * size, dtype).at[layout.slot].set(r)
            return _solve(L, X, padded.reshape(nb, size)).reshape(-1)[layout.slot]

        def regularised(_, b):
            return s * refined(solve_scaled, s * b, lambda y: eps * y)

        # The matrix-free J W J^T is what is differentiated.
        product = functools.partial(jac.jwjt, w)
        # Differentiated implicitly: dlam = A^-1 (db - dA lam), the adjoint by the
        # same factorisation (A symmetric), never through the block Cholesky.
        return lambda b: jax.lax.custom_linear_solve(
            product, b, regularised, symmetric=True
        )


def _factor(D, E):
    """Block Cholesky of the block tridiagonal matrix with diagonal blocks D
    (nb, b, b) and upper blocks E (nb - 1, b, b), kept as explicit inverses so a
    solve is matrix-vector products only: Linv_I = L_I^-1 with
    L_I L_I^T = D_I - X_I^T X_I, X_I = Linv_{I-1} E_{I-1} (X_0 = 0)."""
    eye = jnp.eye(D.shape[-1], dtype=D.dtype)

    def inverse(S):
        L = jnp.linalg.cholesky(S)
        return jax.lax.linalg.triangular_solve(L, eye, left_side=True, lower=True)

    Linv0 = inverse(D[0])

    def step(Linv, blocks):
        Dk, Ek = blocks
        X = Linv @ Ek
        Linv = inverse(Dk - X.T @ X)
        return Linv, (Linv, X)

    _, (Linvs, Xs) = jax.lax.scan(step, Linv0, (D[1:], E))
    Linv = jnp.concatenate([Linv0[None], Linvs])
    X = jnp.concatenate([jnp.zeros_like(Linv0)[None], Xs])
    return Linv, X


def _solve(Linv, X, r):
    """x, shape (nb, b), with R^T R x = r for the factor of `_factor`:
    y_I = Linv_I (r_I - X_I^T y_{I-1}), then x_I = Linv_I^T (y_I - X_{I+1} x_{I+1})."""

    def forward(y, blocks):
        Li, Xk, rk = blocks
        y = Li @ (rk - Xk.T @ y)
        return y, y

    _, y = jax.lax.scan(forward, jnp.zeros_like(r[0]), (Linv, X, r))
    X_next = jnp.concatenate([X[1:], jnp.zeros_like(X[:1])])

    def backward(x, blocks):
        Li, Xk, yk = blocks
        x = Li.T @ (yk - Xk @ x)
        return x, x

    _, x = jax.lax.scan(backward, jnp.zeros_like(r[0]), (Linv, X_next, y), reverse=True)
    return x


def _layout_of(structure) -> Layout | None:
    """The `Layout` of this structure's A, kept with it (None without a
    `Pattern`)."""
    if structure is None or structure.pattern is None:
        return None
    # Kept beside Auto's choices, in the structure's own cache.
    if "block-tridiagonal" not in structure.choices:
        with jax.ensure_compile_time_eval():
            structure.choices["block-tridiagonal"] = _build_layout(structure.pattern)
    return structure.choices["block-tridiagonal"]


def _build_layout(pattern: Pattern) -> Layout:
    nbr, valid = np.asarray(pattern.nbr), np.asarray(pattern.valid)
    m, K = nbr.shape
    rows = np.repeat(np.arange(m), K)[valid.ravel()]
    cols = nbr.ravel()[valid.ravel()]
    level = _levels(m, rows, cols)
    of_level, size = _merge(np.bincount(level))
    block = of_level[level]
    nb = int(block.max()) + 1
    # Place within the block: rows in their original order, level by level.
    order = np.lexsort((np.arange(m), block))
    first = np.searchsorted(block[order], np.arange(nb))
    place = np.empty(m, np.int64)
    place[order] = np.arange(m) - first[block[order]]
    slot = block * size + place
    padded = np.ones(nb * size, bool)
    padded[slot] = False
    # ELL entry (a, t) -> D[block a, place a, place c] or E[block a, ...].
    ba, bc = block[:, None], block[nbr]
    pa, pc = place[:, None], place[nbr]
    entries = nb * size * size
    end = entries + (nb - 1) * size * size
    target = np.where(
        bc == ba,
        (ba * size + pa) * size + pc,
        entries + (ba * size + pa) * size + pc,
    )
    target = np.where(valid & (bc >= ba), target, end)
    if np.any(valid & (np.abs(bc - ba) > 1)):
        raise AssertionError("levels are not block tridiagonal")  # by construction
    as_jnp = lambda x, t: jnp.asarray(x.astype(t))
    return Layout(
        as_jnp(slot, np.int32), as_jnp(target, np.int32), jnp.asarray(padded), nb, size
    )


def _levels(m, rows, cols) -> np.ndarray:
    """Breadth-first levels of the rows' coupling graph, shape (m,): every
    coupling joins rows of the same or adjacent levels. Each connected part
    starts from a pseudo-peripheral row (the far end of a search from its
    lowest row), so levels are narrow, and follows the previous part."""
    src, dst = np.concatenate([rows, cols]), np.concatenate([cols, rows])
    level = np.zeros(m, np.int64)
    seen = np.zeros(m, bool)
    offset = 0
    while not seen.all():  # once per connected part, in NumPy
        start = int(np.argmin(seen))
        for _ in range(2):
            start = int(np.argmax(_depths(m, src, dst, start)))
        depth = _depths(m, src, dst, start)
        mine = depth >= 0
        level[mine] = offset + depth[mine]
        offset += int(depth[mine].max()) + 1
        seen |= mine
    return level


def _depths(m, src, dst, start) -> np.ndarray:
    """Edges from each row from start along the coupling graph (src -> dst, both
    directions listed), shape (m,): -1 where start's part does not reach."""
    depth = np.full(m, -1, np.int64)
    depth[start] = 0
    frontier = np.zeros(m, bool)
    frontier[start] = True
    d = 0
    while frontier.any():  # once per level
        d += 1
        reached = np.zeros(m, bool)
        reached[dst[frontier[src]]] = True
        frontier = reached & (depth < 0)
        depth[frontier] = d
    return depth


def _merge(widths) -> tuple[np.ndarray, int]:
    """Consecutive levels merged into blocks of at most max(widths) rows: the
    block of each level, shape (levels,), and the block size."""
    size = int(widths.max())
    block = np.zeros(widths.size, np.int64)
    current, filled = 0, 0
    for k, width in enumerate(widths.tolist()):
        if filled + width > size:
            current, filled = current + 1, 0
        block[k] = current
        filled += width
    return block, size
