"""J = dC/dq of the constraint blocks, as rows of local entries, and its products.

Every product costs O(nnz): J u gathers, J^T lam scatter-adds, the diagonal and the
superdiagonal of J W J^T come from the local entries alone.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._util import small_sum
from ..constraints import Rows


class Jacobian(eqx.Module):
    """J = dC/dq of all constraint blocks, as rows of local entries.

    rows: one `Rows` per block (blocks of no rows left out).
    n: number of particles (static).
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
    def C(self) -> Float[Array, " m"]:
        """C(q), shape (m,)."""
        return self._cat("C")

    @property
    def Cdot(self) -> Float[Array, " m"]:
        """dC/dt = J v (+ the explicit dC/dt of driven blocks), shape (m,)."""
        return self._cat("Cdot")

    @property
    def jdotv(self) -> Float[Array, " m"]:
        """Jdot v (+ 2 (dJ/dt) v + d2C/dt2 of driven blocks), shape (m,): the
        second total derivative of C less J a."""
        return self._cat("jdotv")

    def mv(self, u: Float[Array, "n d"]) -> Float[Array, " m"]:
        """J u for u of shape (n, d)."""
        return jnp.concatenate([small_sum(r.G * u[r.index], (1, 2)) for r in self.rows])

    def rmv(self, lam: Float[Array, " m"]) -> Float[Array, "n d"]:
        """J^T lam, shape (n, d): a scatter-add of each row's entries."""
        d = self.rows[0].G.shape[-1]
        out = jnp.zeros((self.n, d), lam.dtype)
        for r, part in zip(
            self.rows, jnp.split(lam, np.cumsum(self.sizes)[:-1]), strict=True
        ):
            out = out.at[r.index].add(r.G * part[:, None, None])
        return out

    def jwjt(
        self, w: Float[Array, " n"], lam: Float[Array, " m"]
    ) -> Float[Array, " m"]:
        """J W J^T lam, shape (m,), matrix-free: a scatter-add and a gather, with
        W = diag(w) the inverse masses, shape (n,)."""
        return self.mv(w[:, None] * self.rmv(lam))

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

        Exact when an element touches each particle once, the rule every
        `LocalConstraint` keeps (checked by `pj.multipliers.analyse`); the general
        path's index lists every particle once too.
        """
        return jnp.concatenate(
            [small_sum(w[r.index][..., None] * r.G**2, (1, 2)) for r in self.rows]
        )

    def superdiagonal(self, w: Float[Array, " n"]) -> Float[Array, " m-1"]:
        """A[a, a + 1] of A = J W J^T, shape (m - 1,), in O(m k^2)."""
        parts = []
        previous = None
        for r in self.rows:
            if previous is not None:  # the pair across two blocks
                parts.append(
                    _coupling(
                        w, previous.index[-1:], previous.G[-1:], r.index[:1], r.G[:1]
                    )
                )
            parts.append(_coupling(w, r.index[:-1], r.G[:-1], r.index[1:], r.G[1:]))
            previous = r
        return jnp.concatenate(parts)


def _coupling(w, index_a, G_a, index_b, G_b):
    """A[a, b] = sum over shared particles p of w_p G_a[p] . G_b[p], row by row.

    index_*: shape (r, k_*); G_*: shape (r, k_*, d). Returns shape (r,).
    """
    same = index_a[:, :, None] == index_b[:, None, :]  # (r, k_a, k_b)
    # Products summed over d, not an einsum: XLA's CPU backend runs a batched
    # dot_general as a kernel of its own, where these fuse with their neighbours.
    dots = small_sum(G_a[:, :, None, :] * G_b[:, None, :, :])
    return jnp.sum(jnp.where(same, w[index_a][:, :, None] * dots, 0.0), axis=(1, 2))


def block_rows(constraints, q, v, t=None) -> list:
    """Each block's `Rows` at (q, v), and time t for the driven ones (a block fixed
    in time never sees t, so a scene without drives compiles as if t did not
    exist). A driven block with t = None raises ValueError."""
    return [
        c.linearize(q, v, t) if c.depends_on_time else c.linearize(q, v)
        for c in constraints
    ]


def linearize(constraints, q, v, t=None) -> Jacobian:
    """Linearise every constraint block at (q, v) (and time t, which driven blocks
    need); blocks of no rows are left out."""
    rows = block_rows(constraints, q, v, t)
    return Jacobian(tuple(r for r in rows if r.C.shape[0] > 0), q.shape[0])
