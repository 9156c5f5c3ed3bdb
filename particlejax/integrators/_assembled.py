"""The linearly implicit step's matrix, assembled from its matrix-free product
and solved directly: the direct path of `pj.LinearlyImplicitEuler`.

The matrix A, shape (n d, n d), couples two particles only where a force does
(a spring's ends; gravity, drag, tethers and floors couple none), so it is
known from the forces' particle indices before any trace. Then:

- assembly by coloured probing (Curtis, Powell and Reid 1974): particles
  coloured so that no particle touches two of one colour (a distance-2
  colouring of the coupling graph, 9 colours for a cloth with shear springs);
  one product A p per colour and coordinate gives every entry, so A costs
  (colours x d) products of the autodiff matvec, vmapped, and nothing is
  differentiated by hand;
- a block tridiagonal layout: particles in consecutive blocks of their index
  order (as wide as the couplings' bandwidth) or in breadth-first levels of
  the coupling graph (`pj.BlockTridiagonal`'s), whichever factorises cheaper;
- block Cholesky (`multipliers.blocks`), one iterative-refinement step.

Everything structural is NumPy, built once per structure and cached.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .. import _checks
from ..forces import Drag, Floor, Gravity, Springs, Tether
from ..multipliers import blocks

# Forces that act on each particle alone (no coupling between particles).
UNCOUPLED = (Gravity, Drag, Tether, Floor)


class Assembly(eqx.Module):
    """Where the entries of A go, for a scene of n particles in d dimensions.

    probes: one per colour and coordinate, shape (colours d, n, d).
    row: the row particle of each of A's nonzero d x d blocks (pairs of
    particles, P of them), shape (P,); colour: the colour of each pair's column
    particle, shape (P,).
    target: for each pair, the flat index of each of its d x d entries into the
    concatenated D (nb, b, b) and E (nb - 1, b, b) blocks, shape (P, d, d);
    entries below the block diagonal point one past the end (dropped).
    slot: each degree of freedom's place in the padded (nb b) layout, (n d,).
    padded: padding places of the layout, shape (nb, b).
    """

    probes: Float[Array, "cd n d"]
    row: Int[Array, " P"]
    colour: Int[Array, " P"]
    target: Int[Array, "P d d"]
    slot: Int[Array, " nd"]
    padded: Bool[Array, "nb b"]
    colours: int = eqx.field(static=True)
    blocks: int = eqx.field(static=True)
    size: int = eqx.field(static=True)


def couplings(scene) -> np.ndarray | None:
    """The particle pairs (i, j), shape (k, 2), that the scene's forces couple,
    or None when a force's coupling is unknown (a `Potential`, `NBodyGravity`,
    a user's force) or its indices are traced."""
    pairs = [np.zeros((0, 2), np.int64)]
    for force in scene.forces:
        if type(force) in UNCOUPLED:
            continue
        if type(force) is not Springs:
            return None
        i, j = _checks.values(force.i), _checks.values(force.j)
        if i is None or j is None:
            return None
        pairs.append(np.stack([i, j], axis=1).astype(np.int64))
    return np.concatenate(pairs)


_cache: dict = {}


def assembly(pairs: np.ndarray, n: int, d: int) -> Assembly:
    """The `Assembly` for A with nonzero blocks at `pairs` (both ways) and on
    the diagonal, cached by structure."""
    key = (n, d, pairs.tobytes())
    if key not in _cache:
        if len(_cache) > 32:
            _cache.clear()
        with jax.ensure_compile_time_eval():
            _cache[key] = _build(pairs, n, d)
    return _cache[key]


def _build(pairs, n, d) -> Assembly:
    self_pairs = np.repeat(np.arange(n), 2).reshape(n, 2)
    both = np.concatenate([pairs, pairs[:, ::-1], self_pairs])
    both = np.unique(both, axis=0)  # sorted by row, then column
    row, col = both[:, 0], both[:, 1]
    colour = _colouring(n, row, col)
    colours = int(colour.max()) + 1
    probes = np.zeros((colours, d, n, d))
    for k in range(d):
        probes[colour, k, np.arange(n), k] = 1.0
    block, place, size_p = _layout(n, row, col)
    nb = int(block.max()) + 1
    size = size_p * d
    entries = nb * size * size
    end = entries + (nb - 1) * size * size
    a = np.arange(d)
    r = (place[row] * d)[:, None, None] + a[None, :, None]
    c = (place[col] * d)[:, None, None] + a[None, None, :]
    br, bc = block[row][:, None, None], block[col][:, None, None]
    target = np.where(
        bc == br, (br * size + r) * size + c, entries + (br * size + r) * size + c
    )
    target = np.where(bc >= br, target, end)
    slot = ((block * size_p + place)[:, None] * d + a[None, :]).reshape(-1)
    padded = np.ones(nb * size, bool)
    padded[slot] = False
    return Assembly(
        jnp.asarray(probes.reshape(colours * d, n, d)),
        jnp.asarray(row.astype(np.int32)),
        jnp.asarray(colour[col].astype(np.int32)),
        jnp.asarray(target.astype(np.int32)),
        jnp.asarray(slot.astype(np.int32)),
        jnp.asarray(padded.reshape(nb, size)),
        colours,
        nb,
        size,
    )


def _colouring(n, row, col) -> np.ndarray:
    """Greedy distance-2 colouring, shape (n,): no particle is coupled to two
    particles of one colour, so one probe per colour reads each entry once."""
    order = np.argsort(row, kind="stable")
    starts = np.searchsorted(row[order], np.arange(n + 1))
    neighbours = [col[order[starts[p] : starts[p + 1]]] for p in range(n)]
    colour = np.full(n, -1, np.int64)
    for p in range(n):  # NumPy, once per structure
        near = np.unique(np.concatenate([neighbours[a] for a in neighbours[p]]))
        used = np.unique(colour[near])
        free = np.setdiff1d(np.arange(used.size + 1), used)
        colour[p] = free[0]
    return colour


def _layout(n, row, col):
    """(block, place, size) of each particle: consecutive index blocks as wide
    as the couplings' bandwidth, or breadth-first levels merged
    (`blocks._levels`), whichever costs less to factorise (blocks x size^3)."""
    width = max(int(np.max(np.abs(row - col), initial=0)), 1)
    by_index = np.arange(n) // width
    level = blocks._levels(n, row, col)
    of_level, size = blocks._merge(np.bincount(level))
    by_level = of_level[level]
    cost = lambda block, size: (int(block.max()) + 1) * size**3
    block, size = (
        (by_index, width)
        if cost(by_index, width) <= cost(by_level, size)
        else (by_level, size)
    )
    order = np.lexsort((np.arange(n), block))
    first = np.searchsorted(block[order], np.arange(int(block.max()) + 1))
    place = np.empty(n, np.int64)
    place[order] = np.arange(n) - first[block[order]]
    return block, place, size


def solve(asm: Assembly, matvec, rhs: Float[Array, "n d"]) -> Float[Array, "n d"]:
    """u, shape (n, d), with A u = rhs for the symmetric positive definite A
    that `matvec` applies: assembled by probing, factorised by block Cholesky,
    refined once. Not finite where A is not positive definite. (Reusing one
    factorisation across Newton steps, a chord iteration, diverged on the
    spring cloths.)"""
    n, d = rhs.shape
    nb, size, dtype = asm.blocks, asm.size, rhs.dtype
    columns = jax.vmap(matvec)(asm.probes.astype(dtype))  # (colours d, n, d)
    columns = columns.reshape(asm.colours, d, n, d)
    # The pair (i, j): entry (a, b) of block A[i, j] is column (colour j, b) at
    # (i, a), since i is coupled to no other particle of j's colour.
    values = jnp.swapaxes(columns[asm.colour, :, asm.row, :], 1, 2)
    entries = nb * size * size
    flat = jnp.zeros(2 * entries - size * size, dtype)
    flat = flat.at[asm.target].add(values, mode="drop")
    D = flat[:entries].reshape(nb, size, size)
    E = flat[entries:].reshape(nb - 1, size, size)
    D = D + jnp.where(asm.padded, 1.0, 0.0).astype(dtype)[:, :, None] * jnp.eye(
        size, dtype=dtype
    )
    Linv, X = blocks._factor(D, E)

    def direct(r):
        padded = jnp.zeros(nb * size, dtype).at[asm.slot].set(r.reshape(-1))
        x = blocks._solve(Linv, X, padded.reshape(nb, size))
        return x.reshape(-1)[asm.slot].reshape(n, d)

    def refined(matvec, r):  # one step of iterative refinement
        u = direct(r)
        return u + direct(r - matvec(u))

    # Differentiated implicitly: A du = db - dA u, the adjoint by the same
    # factorisation (A is symmetric), never through the probes or the factor.
    return jax.lax.custom_linear_solve(matvec, rhs, refined, symmetric=True)
