"""The state of a particle system, and a trajectory of states."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from ._checks import as_float, concrete, to_device


def _zeros_like(q):
    # Made in NumPy when q is concrete: an eager jnp.zeros_like compiles once per
    # new shape.
    if concrete(q):
        return to_device(np.zeros(q.shape, q.dtype))
    return jnp.zeros_like(q)


class State(eqx.Module):
    """Positions and velocities of `n` particles in `d` = 2 or 3 dimensions.

    q: positions, shape (n, d).
    v: velocities, shape (n, d); zeros when omitted.

    A leading batch axis, (b, n, d), is allowed for `pj.ensemble`.
    """

    q: Float[Array, "*b n d"]
    v: Float[Array, "*b n d"]

    def __init__(self, q, v=None):
        # Finiteness is `simulate`'s to check: a State also carries a blown-up
        # result back to the caller.
        shape = "(n, d) with d = 2 or 3 (or (b, n, d) for a batch)"
        q = as_float("q", q, ndim=(2, 3), finite=False, shape=shape)
        v = (
            _zeros_like(q)
            if v is None
            else as_float("v", v, ndim=(2, 3), finite=False, shape=shape)
        )
        if q.shape != v.shape:
            raise ValueError(
                f"v: shape {tuple(v.shape)} must equal the shape of q {tuple(q.shape)}"
            )
        if q.shape[-1] not in (2, 3):
            raise ValueError(
                f"q: the last axis is the dimension and must be 2 or 3, "
                f"got shape {tuple(q.shape)}"
            )
        # numpy's promotion: q and v of two float widths meet at the wider, even
        # under jax's strict promotion.
        dtype = np.promote_types(q.dtype, v.dtype)
        self.q = q.astype(dtype)
        self.v = v.astype(dtype)

    @property
    def n(self) -> int:
        return self.q.shape[-2]

    @property
    def d(self) -> int:
        return self.q.shape[-1]


class Outcome(eqx.Enumeration):
    """How a rollout ended, each outcome with its message (as diffrax's RESULTS).
    `Status.code` holds the outcome's number, an int array (it batches, saves to a
    file and crosses jax.vmap as one), and `Status.outcome` the member."""

    completed = "completed"
    nonfinite = "the state became non-finite (the integration blew up)"
    max_steps = "the solver reached max_steps before t1"
    solver_failed = (
        "the ODE solver failed (step size collapsed or a nonlinear solve did not "
        "converge)"
    )


# The outcomes in the order of their numbers, the codes of `Status.code`.
OUTCOMES = (
    Outcome.completed,
    Outcome.nonfinite,
    Outcome.max_steps,
    Outcome.solver_failed,
)
OK, NONFINITE, MAX_STEPS, SOLVER_FAILED = range(len(OUTCOMES))
REASONS = {code: Outcome[item] for code, item in enumerate(OUTCOMES)}


class Status(eqx.Module):
    """How a rollout ended.

    code: the number of an `Outcome`: OK, NONFINITE, MAX_STEPS or SOLVER_FAILED
    (messages in `REASONS`), shape ().
    t: the time the solver reached, shape ().
    steps: the number of solver steps taken, shape ().
    """

    code: Int[Array, ""]
    t: Float[Array, ""]
    steps: Int[Array, ""]

    @property
    def ok(self):
        return self.code == OK

    @property
    def outcome(self) -> Outcome:
        """The `Outcome` member (for a concrete, unbatched status)."""
        return OUTCOMES[int(self.code)]

    @property
    def reason(self) -> str:
        """A sentence for a concrete (unbatched) status."""
        return REASONS[int(self.code)]

    def describe(self, dt: float | None = None, where: str = "particlejax.simulate"):
        """The failure as one message naming the time, the step and what to try
        (a concrete, unbatched status that is not OK); `where` names the caller."""
        t, steps, code = float(self.t), int(self.steps), int(self.code)
        smaller = "a smaller dt" if dt is None else f"a smaller dt than {dt:g}"
        what = {
            NONFINITE: "the state became non-finite (NaN, inf or beyond the dtype's "
            f"max**(1/3)) at t = {t:.6g} (step {steps}): the integration blew up. "
            f"Try {smaller} or an implicit solver such as diffrax.Kvaerno5()",
            MAX_STEPS: f"the solver took max_steps = {steps} steps and stopped at "
            f"t = {t:.6g} before t1; raise max_steps or loosen the tolerances",
            SOLVER_FAILED: f"the ODE solver failed at t = {t:.6g} (step {steps}): "
            "the step size collapsed or a nonlinear solve did not converge; try "
            f"{smaller}, looser tolerances or an implicit solver",
        }.get(code, REASONS.get(code, f"unknown outcome {code}"))
        return f"{where}: {what}"


def in_range(x):
    """Elementwise: finite and below max**(1/3) of the dtype (5.6e102 in float64,
    7.0e12 in float32), beyond which products of state values overflow. A rollout
    stops at the first state out of range (reported as non-finite), before any inf
    or NaN is formed, which keeps the reverse pass of a blown-up rollout finite."""
    return jnp.abs(x) <= jnp.finfo(x.dtype).max ** (1 / 3)


class Trajectory(eqx.Module):
    """States saved along a rollout.

    t: times, shape (T,).
    q: positions, shape (T, n, d).
    v: velocities, shape (T, n, d).
    status: how the rollout ended; None for trajectories built by hand.
    multipliers: the constraint forces at every row (`pj.constraint_multipliers`,
    a tuple per constraint block, each with a leading axis T) when
    `pj.simulate(..., save_multipliers=True)` recorded them; else None.

    After a failure, the row of the failing step may hold a non-finite state at a
    finite time and later rows hold `inf`; `valid` marks the finite rows and
    `completed()` keeps the rows before the first bad one. A batch of trajectories
    has a leading axis on every field.
    """

    t: Float[Array, "*b T"]
    q: Float[Array, "*b T n d"]
    v: Float[Array, "*b T n d"]
    status: Status | None = None
    multipliers: tuple | None = None

    @property
    def valid(self):
        """Rows whose time is finite and state in range (`in_range`), shape (T,)."""
        finite = in_range(self.q).all(axis=(-1, -2)) & in_range(self.v).all(
            axis=(-1, -2)
        )
        return finite & jnp.isfinite(self.t)

    def completed(self) -> Trajectory:
        """The rows computed before any failure (outside jit: the length varies)."""
        keep = np.asarray(self.valid)
        if keep.ndim != 1:
            raise ValueError("completed() works on one trajectory, not a batch")
        # Keep the prefix up to the first bad row, not every finite row after it.
        stop = int(np.argmin(keep)) if not keep.all() else keep.size
        multipliers = (
            None
            if self.multipliers is None
            else tuple(x[:stop] for x in self.multipliers)
        )
        return Trajectory(
            self.t[:stop],
            self.q[:stop],
            self.v[:stop],
            status=self.status,
            multipliers=multipliers,
        )

    def state(self, k: int = -1) -> State:
        """The saved state at row `k`."""
        return State(self.q[..., k, :, :], self.v[..., k, :, :])

    def __len__(self) -> int:
        return self.t.shape[-1]
