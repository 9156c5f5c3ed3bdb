"""Property-based tests over random scenes (hypothesis), float64 (conftest).

A random scene: 1..40 particles in d = 2 or 3, masses over six orders of magnitude
(1e-3..1e3), some immovable, some pinned, a random graph of rods and damped springs
(a spanning tree or scattered pairs, duplicates allowed), gravity, drag. Its state
is on the constraint manifold: rods as long as their ends are apart, pins where
their particles are, velocities projected onto J v = 0 (NumPy, mass-weighted).

Compile once: every scene of one dimension is padded to the same shapes
(NT particles, R rods, S springs, P pins). Unused slots are immovable particles far
away; unused rods and springs join two of them (springs with ks = kd = 0), unused
pins hold one of them where it is. So all examples of a dimension share one
compiled program per entry point, and hypothesis pays for physics, not for XLA.

Safe dt: a light bead between heavy ones is a stiff oscillator, so no fixed dt is
safe for every draw. Each scene's fastest rate w is estimated (springs, damping,
feedback, rod rotation and rod load) and the scene is slowed down by time rescaling
(v -> s v, forces -> s^2 forces, damping and Baumgarte kd -> s kd, Baumgarte ks ->
s^2 ks) until w dt <= 0.02: the same paths, traversed in time t / s.

CI runs the "particlejax-ci" profile (derandomize=True: a fixed sequence of
examples, no example database); PARTICLEJAX_HYPOTHESIS=particlejax-dev gives
random examples and five times as many. The profile is applied per test (as the
parent of each test's settings), so loading it does not change other modules'.
"""

from __future__ import annotations

import dataclasses
import os

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import particlejax as pj

settings.register_profile(
    "particlejax-ci",
    derandomize=True,
    deadline=None,
    database=None,
    print_blob=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
settings.register_profile(
    "particlejax-dev",
    deadline=None,
    print_blob=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
PROFILE = os.environ.get("PARTICLEJAX_HYPOTHESIS", "particlejax-ci")
FACTOR = 1 if PROFILE == "particlejax-ci" else 5


def examples(n: int):
    return settings(settings.get_profile(PROFILE), max_examples=n * FACTOR)


N_MAX, R, S, P = 40, 24, 24, 3  # real particles, rod, spring and pin slots
NT = N_MAX + P + 2  # + pinned spares + the two ends of the spare rods and springs
DT, STEPS = 1e-3, 200
W_DT = 0.02  # the fastest rate times dt, after rescaling


@dataclasses.dataclass(frozen=True)
class Spec:
    """What hypothesis draws; NumPy builds the rest from `seed`."""

    d: int
    n: int
    rods: int
    springs: int
    pins: int
    immovable: float
    tree: bool
    damped: bool
    seed: int


@st.composite
def specs(draw, d=None):
    n = draw(st.integers(1, N_MAX))
    return Spec(
        d=draw(st.sampled_from([2, 3])) if d is None else d,
        n=n,
        rods=draw(st.integers(0, R)),
        springs=draw(st.integers(0, S)),
        pins=draw(st.integers(0, min(P, n))),
        immovable=draw(st.sampled_from([0.0, 0.1, 0.3])),
        tree=draw(st.booleans()),
        damped=draw(st.booleans()),
        seed=draw(st.integers(0, 2**32 - 1)),
    )


@dataclasses.dataclass
class Built:
    """A padded scene as NumPy arrays, so it can be permuted or moved, then made."""

    d: int
    mass: np.ndarray  # (NT,)
    q: np.ndarray  # (NT, d)
    v: np.ndarray  # (NT, d)
    g: np.ndarray  # (d,)
    drag: float
    rods: np.ndarray  # (R, 2) int
    length: np.ndarray  # (R,)
    springs: np.ndarray  # (S, 2) int
    rest: np.ndarray  # (S,)
    ks: np.ndarray  # (S,)
    kd: np.ndarray  # (S,)
    pins: np.ndarray  # (P,) int
    baumgarte: tuple[float, float] = (1000.0, 2 * 1000.0**0.5)

    def scene(self, solver=None) -> pj.Scene:
        return pj.Scene(
            jnp.asarray(self.mass),
            [
                pj.Gravity(jnp.asarray(self.g)),
                pj.Drag(jnp.asarray(self.drag)),
                pj.Springs(
                    self.springs[:, 0],
                    self.springs[:, 1],
                    jnp.asarray(self.rest),
                    jnp.asarray(self.ks),
                    jnp.asarray(self.kd),
                ),
            ],
            [
                pj.Pin(self.pins, jnp.asarray(self.q[self.pins])),
                pj.Rod(self.rods[:, 0], self.rods[:, 1], jnp.asarray(self.length)),
            ],
            feedback=pj.Baumgarte(*self.baumgarte),
            solver=solver or pj.Dense(),
        )

    def state(self) -> pj.State:
        return pj.State(jnp.asarray(self.q), jnp.asarray(self.v))


def _grid(d: int) -> np.ndarray:
    shape = (7, 6) if d == 2 else (4, 4, 3)
    cells = np.stack(np.meshgrid(*[np.arange(k) for k in shape]), -1).reshape(-1, d)
    return cells.astype(float)


def _jacobian(q, rods, pins) -> np.ndarray:
    """J of the rods and pins, shape (m, n d): rows (q_i - q_j) / L, and identity."""
    n, d = q.shape
    rows = []
    for i, j in rods:
        r = np.zeros((n, d))
        x = (q[i] - q[j]) / np.linalg.norm(q[i] - q[j])
        r[i], r[j] = x, -x
        rows.append(r.reshape(-1))
    for i in pins:
        for a in range(d):
            r = np.zeros((n, d))
            r[i, a] = 1.0
            rows.append(r.reshape(-1))
    return np.array(rows).reshape(-1, n * d)


def _project_velocity(mass, q, v, rods, pins):
    """v - W J^T (J W J^T)^+ J v: the mass-weighted nearest v with J v = 0."""
    n, d = q.shape
    J = _jacobian(q, rods, pins)
    if J.shape[0] == 0:
        return v
    w = np.repeat(1.0 / mass, d)
    pinv = np.linalg.pinv((J * w) @ J.T, rcond=1e-12)
    v = v.reshape(-1)
    for _ in range(3):  # refined: with masses 1e6 apart one pass leaves J v ~ 1e-10
        v = v - w * (J.T @ (pinv @ (J @ v)))
    return v.reshape(n, d)


def conditioning(b: Built) -> float:
    """The smallest nonzero eigenvalue of the Jacobi-scaled J W J^T (1 is perfect)."""
    J = _jacobian(b.q, b.rods, b.pins)
    w = np.repeat(np.where(np.isfinite(b.mass), 1.0 / b.mass, 0.0), b.d)
    A = (J * w) @ J.T
    s = 1 / np.sqrt(np.where(np.diag(A) > 0, np.diag(A), 1.0))
    ev = np.linalg.eigvalsh(s[:, None] * A * s[None, :])
    ev = ev[ev > 1e-12]
    return float(ev.min()) if ev.size else 1.0


def build(spec: Spec) -> Built:
    rng = np.random.default_rng(spec.seed)
    d, n = spec.d, spec.n
    cells = _grid(d)
    q = np.zeros((NT, d))
    q[:n] = cells[rng.choice(len(cells), n, replace=False)]
    q[:n] += rng.uniform(-0.25, 0.25, (n, d))
    far = np.zeros(d)
    far[0] = 1.0
    q[n:] = 50.0 + 3.0 * np.arange(NT - n)[:, None] * far  # spares, far apart

    mass = np.full(NT, np.inf)
    mass[:n] = 10.0 ** rng.uniform(-3, 3, n)
    mass[:n][rng.random(n) < spec.immovable] = np.inf

    def pairs(k, tree):
        out = []
        if tree:  # a random spanning tree first: one connected body
            out = [(i, int(rng.integers(0, i))) for i in range(1, n)][:k]
        while len(out) < k and n > 1:
            i, j = rng.choice(n, 2, replace=False)
            out.append((int(i), int(j)))  # repeats allowed: redundant rows
        return out

    a, b = NT - 2, NT - 1  # the spare rod's and springs' ends
    rods = np.array(pairs(spec.rods, spec.tree) + [(a, b)] * R, dtype=np.int32)[:R]
    springs = np.array(pairs(spec.springs, False) + [(a, b)] * S, dtype=np.int32)[:S]
    live = np.arange(S) < min(spec.springs, S if n > 1 else 0)
    pinned = rng.choice(n, spec.pins, replace=False).astype(np.int32)
    pins = np.concatenate([pinned, np.arange(N_MAX, N_MAX + P - spec.pins)]).astype(
        np.int32
    )

    length = np.linalg.norm(q[rods[:, 0]] - q[rods[:, 1]], axis=1)
    rest = np.linalg.norm(q[springs[:, 0]] - q[springs[:, 1]], axis=1)
    rest = rest * np.where(live, rng.uniform(0.7, 1.3, S), 1.0)
    # Each particle's springs add up to a rate <= 10: ks w summed over its springs.
    w = 1.0 / mass
    degree = np.bincount(springs[live].reshape(-1), minlength=NT)
    load = (
        w[springs[:, 0]] * degree[springs[:, 0]]
        + w[springs[:, 1]] * degree[springs[:, 1]]
    )
    ks = np.where(live, 100.0 * rng.uniform(0.1, 1.0, S) / np.maximum(load, 1e-12), 0.0)
    ks = np.minimum(ks, 1e6)  # springs between immovable particles
    kd = np.where(live & spec.damped, 0.05 * np.sqrt(ks) * rng.uniform(0, 1, S), 0.0)
    # ... scaled to each spring's mass: kd ~ sqrt(ks m), at most critical.
    m_pair = 1.0 / np.maximum(w[springs[:, 0]] + w[springs[:, 1]], 1e-12)
    kd = kd * np.sqrt(np.minimum(m_pair, 1e6))

    v = np.zeros((NT, d))
    movable = np.isfinite(mass)
    v[movable] = 0.3 * rng.normal(size=(movable.sum(), d))
    v = _project_velocity(mass, q, v, rods, pinned)
    v[~movable] = 0.0
    g = np.zeros(d)
    g[1] = -9.81
    return Built(
        d=d,
        mass=mass,
        q=q,
        v=v,
        g=g,
        drag=0.2 if spec.damped else 0.0,
        rods=rods,
        length=length,
        springs=springs,
        rest=rest,
        ks=ks,
        kd=kd,
        pins=pins,
    )


# ---------------------------------------------------------------- compiled once

acceleration = eqx.filter_jit(pj.acceleration)


def fastest_rate(b: Built) -> float:
    """An upper estimate of the scene's fastest rate w (1/time), from NumPy and one
    acceleration (compiled already):

    springs: sqrt(2 sum ks w) at each particle; damping: kd w (spring and drag);
    Baumgarte: sqrt(ks), kd; rods: the rotation rate |v_i - v_j| / L, and the
    geometric stiffness of a loaded rod (a bead between heavy loads), sqrt(|a_c| /
    L) with a_c the constraint acceleration and L the particle's shortest rod.
    """
    w = np.where(np.isfinite(b.mass), 1.0 / b.mass, 0.0)
    i, j = b.springs[:, 0], b.springs[:, 1]
    stiff = np.zeros(len(b.mass))
    np.add.at(stiff, i, b.ks * w[i])
    np.add.at(stiff, j, b.ks * w[j])
    rates = [np.sqrt(2 * stiff.max()), (b.kd * (w[i] + w[j])).max(), b.drag * w.max()]
    rates += [np.sqrt(b.baumgarte[0]), b.baumgarte[1]]

    ri, rj = b.rods[:, 0], b.rods[:, 1]
    rates.append((np.linalg.norm(b.v[ri] - b.v[rj], axis=1) / b.length).max())
    a = np.asarray(acceleration(b.scene(), 0.0, b.state()))
    x = b.q[i] - b.q[j]
    L = np.linalg.norm(x, axis=1)
    stretch = b.ks * (L - b.rest)
    F = np.zeros_like(b.q)  # spring force on each particle (damping left out)
    unit = x / np.where(L > 0, L, 1.0)[:, None]
    np.add.at(F, i, -stretch[:, None] * unit)
    np.add.at(F, j, stretch[:, None] * unit)
    free = b.g - b.drag * b.v * w[:, None] + w[:, None] * F
    shortest = np.full(len(b.mass), np.inf)
    np.minimum.at(shortest, ri, b.length)
    np.minimum.at(shortest, rj, b.length)
    a_c = np.linalg.norm(a - np.where(w[:, None] > 0, free, 0.0), axis=1)
    rates.append(np.sqrt((a_c / shortest).max()))
    return float(max(rates))


def slow_down(b: Built) -> Built:
    """Rescale time so that the fastest rate w has w dt <= W_DT."""
    s = min(1.0, W_DT / (fastest_rate(b) * DT))
    ks, kd = b.baumgarte
    return dataclasses.replace(
        b,
        v=s * b.v,
        g=s**2 * b.g,
        ks=s**2 * b.ks,
        kd=s * b.kd,
        drag=s * b.drag,
        baumgarte=(s**2 * ks, s * kd),
    )


def rollout(b: Built, solver=None) -> pj.Trajectory:
    return pj.simulate(b.scene(solver), b.state(), STEPS * DT, DT, save_every=20)


def _scale(b: Built, traj: pj.Trajectory, scene: pj.Scene) -> float:
    """The energy drift is measured against: what moves around in the rollout
    (kinetic energy, potential exchanged) plus the work of lifting every particle
    one grid cell (a nearly still scene of heavy masses has little of the first)."""
    K = pj.kinetic_energy(scene, traj)
    U = pj.potential_energy(scene, traj)
    lift = np.sum(np.where(np.isfinite(b.mass), b.mass, 0.0)) * np.linalg.norm(b.g)
    return float(K.max() + jnp.abs(U - U[0]).max()) + lift + 1e-12


# ---------------------------------------------------------------- properties


@examples(12)
@given(specs())
def test_accelerations_are_finite_and_dense_and_cg_agree(spec):
    b = build(spec)
    state = b.state()
    a = np.asarray(acceleration(b.scene(pj.Dense()), 0.0, state))
    assert np.isfinite(a).all()
    np.testing.assert_array_equal(a[~np.isfinite(b.mass)], 0.0)  # immovable stay
    a_cg = np.asarray(acceleration(b.scene(pj.CG()), 0.0, state))
    scale = np.abs(a).max() + 9.81
    np.testing.assert_allclose(a_cg, a, rtol=0, atol=1e-7 * scale)


@examples(10)
@given(specs(), st.randoms(use_true_random=False))
def test_order_of_rods_springs_and_pins_does_not_matter(spec, random):
    b = build(spec)
    a = np.asarray(acceleration(b.scene(), 0.0, b.state()))

    def shuffled(x):
        k = list(range(len(x)))
        random.shuffle(k)
        return x[k], k

    rods, _ = shuffled(b.rods[:, ::-1] if random.random() < 0.5 else b.rods)
    springs, k = shuffled(b.springs)
    pins, _ = shuffled(b.pins)
    c = dataclasses.replace(
        b,
        rods=rods,
        length=np.linalg.norm(b.q[rods[:, 0]] - b.q[rods[:, 1]], axis=1),
        springs=springs,
        rest=b.rest[k],
        ks=b.ks[k],
        kd=b.kd[k],
        pins=pins,
    )
    a2 = np.asarray(acceleration(c.scene(), 0.0, c.state()))
    np.testing.assert_allclose(a2, a, rtol=0, atol=1e-8 * (np.abs(a).max() + 9.81))


def _rotation(rng, d):
    if d == 2:
        t = rng.uniform(0, 2 * np.pi)
        return np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    Q, Rm = np.linalg.qr(rng.normal(size=(3, 3)))
    Q = Q * np.sign(np.diag(Rm))
    return Q if np.linalg.det(Q) > 0 else -Q


@examples(6)
@given(specs(), st.integers(0, 2**32 - 1))
def test_moving_the_whole_scene_moves_the_result(spec, seed):
    """Rotate by R and translate by c: positions, velocities, pins and gravity.
    The accelerations rotate, and so does the whole rollout."""
    rng = np.random.default_rng(seed)
    b = slow_down(build(spec))
    R = _rotation(rng, spec.d)
    c = rng.uniform(-10, 10, spec.d)
    moved = dataclasses.replace(b, q=b.q @ R.T + c, v=b.v @ R.T, g=R @ b.g)

    a = np.asarray(acceleration(b.scene(), 0.0, b.state()))
    a_moved = np.asarray(acceleration(moved.scene(), 0.0, moved.state()))
    scale = np.abs(a).max() + 9.81
    np.testing.assert_allclose(a_moved, a @ R.T, rtol=0, atol=1e-7 * scale)

    traj, traj_moved = rollout(b), rollout(moved)
    np.testing.assert_allclose(traj_moved.q, traj.q @ R.T + c, rtol=0, atol=1e-8)
    np.testing.assert_allclose(traj_moved.v, traj.v @ R.T, rtol=0, atol=1e-7)


@examples(8)
@given(specs())
def test_energy_and_constraints_over_a_rollout(spec):
    """Undamped: energy drift stays small. Damped: energy never rises. Either way
    the constraints hold, at the safe dt."""
    b = slow_down(build(spec))
    scene = b.scene()
    traj = rollout(b)
    assert bool(traj.valid.all())
    c, cdot = (np.asarray(x) for x in pj.violation(scene, traj))
    if conditioning(b) < WELL_CONDITIONED:
        # Known core issue (see test_ill_conditioned_multipliers_are_accurate):
        # the regularised solve loses accuracy here; only bound the damage.
        assert c.max() < 1e-4
        return
    E = np.asarray(pj.energy(scene, traj))
    scale = _scale(b, traj, scene)
    if spec.damped:
        assert (np.diff(E) <= 1e-7 * scale).all(), np.diff(E) / scale
    else:
        # RK4 at w dt = 0.02 alone gives ~1e-13; the floor is the multiplier
        # solve's: its regularisation leaves J a + Jdot v ~ 1e-8 |b| where mass
        # ratios of 1e6 make J W J^T ill-conditioned (drift ~1e-9, any dt).
        assert np.abs(E - E[0]).max() <= 1e-7 * scale, np.abs(E - E[0]).max() / scale
    assert c.max() < 1e-6 and cdot.max() < 1e-4, (c.max(), cdot.max())


WELL_CONDITIONED = 1e-4  # smallest nonzero eigenvalue of the scaled J W J^T


@pytest.mark.xfail(
    strict=True,
    reason="known limit (multipliers.py): the Tikhonov term eps = sqrt(dtype eps) "
    "with one refinement step leaves a relative error (eps / lambda)^2 in a mode of "
    "eigenvalue lambda; nearly collinear rods with masses 1e6 apart give lambda ~ "
    "4e-7 and J a + Jdot v off by 1.4e-4 |b| (NumPy pinv: 2e-10). More refinement "
    "steps fix this but make a kicked taut row blow up (see multipliers.REFINEMENTS)",
)
def test_ill_conditioned_multipliers_are_accurate():
    """A draw hypothesis found: accelerations must satisfy J a = -Jdot v - ... to
    working precision, as the least-squares reference (NumPy) does."""
    spec = Spec(3, 20, 19, 2, 2, 0.1, False, False, 507)
    b = dataclasses.replace(build(spec), baumgarte=(0.0, 0.0))
    assert conditioning(b) < 1e-6
    a = np.asarray(acceleration(b.scene(), 0.0, b.state()))
    J = _jacobian(b.q, b.rods, b.pins)
    # Jdot v of a rod row is |v_i - v_j|^2 / L (pins: 0); at v = 0 only J a = -J W Q.
    jdotv = [
        np.sum((b.v[i] - b.v[j]) ** 2) / np.linalg.norm(b.q[i] - b.q[j])
        for i, j in b.rods
    ]
    jdotv = np.concatenate([jdotv, np.zeros(len(b.pins) * b.d)])
    residual = J @ a.reshape(-1) + jdotv
    assert np.abs(residual).max() < 1e-8 * (np.abs(jdotv).max() + 9.81)


@pytest.mark.parametrize("d", [2, 3])
def test_the_padded_scene_compiles_once(d):
    """All draws of a dimension share one program: the padding's whole point."""
    counted = eqx.debug.assert_max_traces(pj.acceleration, max_traces=1)
    run = eqx.filter_jit(counted)
    for seed in range(3):
        spec = Spec(
            d, 1 + 13 * seed, 5 * seed, 7 * seed, seed, 0.1, bool(seed % 2), True, seed
        )
        b = build(spec)
        assert np.isfinite(np.asarray(run(b.scene(), 0.0, b.state()))).all()
