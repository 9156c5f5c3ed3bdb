"""Gradients through pj.simulate: every numeric scene parameter against central
finite differences (float64), float32 against float64, and degenerate points
(coincident ends, rest, zero-length intervals) that must not leak NaN.

The reference is the finite difference of the forward rollout: it shares no code
with reverse mode (no adjoint, no implicit differentiation of the solves).
"""

import functools
import warnings

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import particlejax as pj

PARAMS = ("ks", "kd", "rest", "drag", "g", "m", "length", "radius", "q0", "v0", "w0")


def _unit(angle):
    return jnp.stack([jnp.sin(angle), -jnp.cos(angle)])


def _perp(u):
    return jnp.stack([-u[1], u[0]])


def build(p, solver):
    """A scene with one of every parameterised block, and its initial state.

    Particles: 0 an immovable pivot at q0[0]; 1, 2 a double pendulum of Rods; 3 a
    bead on an OnCircle wire; 4 a free particle starting at q0[1] with velocity v0.
    Springs join 2-3, 1-4, 3-4; Drag and Gravity act on all. The constrained
    particles start on the constraint manifold by construction, at fixed angles with
    angular rates w0 (3,), so length and radius also move the initial state.
    """
    mass = jnp.concatenate([jnp.array([jnp.inf]), p["m"]])
    center = jnp.array([2.0, 0.0])
    L, R, w = p["length"], p["radius"], p["w0"]
    u1, u2, u3 = _unit(0.9), _unit(2.0), _unit(0.3)
    pivot = p["q0"][0]
    q1 = pivot + L[0] * u1
    q2 = q1 + L[1] * u2
    q3 = center + R * u3
    v1 = w[0] * L[0] * _perp(u1)
    v2 = v1 + w[1] * L[1] * _perp(u2)
    v3 = w[2] * R * _perp(u3)
    q = jnp.stack([pivot, q1, q2, q3, p["q0"][1]])
    v = jnp.stack([jnp.zeros_like(v1), v1, v2, v3, p["v0"]])
    scene = pj.Scene(
        mass,
        [
            pj.Gravity(p["g"]),
            pj.Drag(p["drag"]),
            pj.Springs([2, 1, 3], [3, 4, 4], p["rest"], p["ks"], p["kd"]),
        ],
        [pj.Rod([0, 1], [1, 2], L), pj.OnCircle([3], center, R)],
        solver=solver,
    )
    return scene, pj.State(q, v)


def parameters(dtype=jnp.float64):
    p = {
        "ks": [20.0, 10.0, 15.0],
        "kd": [0.3, 0.2, 0.1],
        "rest": [1.0, 1.5, 1.2],
        "drag": 0.2,
        "g": [0.5, -9.81],
        "m": [1.0, 2.0, 0.5, 1.5],
        "length": [1.0, 0.7],
        "radius": 0.8,
        "q0": [[0.1, -0.05], [1.5, 0.5]],
        "v0": [-0.3, 0.2],
        "w0": [0.4, -0.3, 0.5],
    }
    return {k: jnp.asarray(v, dtype) for k, v in p.items()}


# A fixed random functional of the whole trajectory, so every parameter matters.
_rng = np.random.default_rng(0)
WEIGHTS_Q = _rng.normal(size=(11, 5, 2))
WEIGHTS_V = _rng.normal(size=(11, 5, 2))


def loss(p, solver):
    scene, state0 = build(p, solver)
    traj = pj.simulate(scene, state0, 0.5, 0.01, save_every=5)  # 50 RK4 steps
    wq = jnp.asarray(WEIGHTS_Q, traj.q.dtype)
    wv = jnp.asarray(WEIGHTS_V, traj.q.dtype)
    return (
        jnp.sum(wq * traj.q)
        + 0.1 * jnp.sum(wv * traj.v)
        + 0.5 * jnp.sum(traj.q[-1] ** 2)
    )


def central_differences(f, p, key, rel_step=1e-5):
    """df/dp[key] by central differences, one coordinate at a time."""
    x = np.asarray(p[key])
    out = np.zeros(x.shape)
    for idx in np.ndindex(x.shape):
        h = rel_step * max(1.0, abs(float(x[idx])))
        values = []
        for sign in (1.0, -1.0):
            xp = x.copy()
            xp[idx] += sign * h
            values.append(float(f({**p, key: jnp.asarray(xp)})))
        out[idx] = (values[0] - values[1]) / (2 * h)
    return out


SOLVERS = [pytest.param(pj.Dense(), id="Dense"), pytest.param(pj.CG(), id="CG")]


@pytest.mark.parametrize("solver", SOLVERS)
def test_gradients_match_central_differences_and_float32(solver):
    p = parameters()
    f = jax.jit(lambda p: loss(p, solver))
    value, grad = jax.jit(jax.value_and_grad(lambda p: loss(p, solver)))(p)
    assert float(value) == pytest.approx(float(f(p)), rel=1e-12)
    for key in PARAMS:
        fd = central_differences(f, p, key)
        g = np.asarray(grad[key])
        # Norm-wise per parameter: a coordinate whose derivative is ~0 is judged
        # against the parameter's whole gradient.
        assert np.max(np.abs(fd)) > 0, key
        err = np.max(np.abs(g - fd)) / np.max(np.abs(fd))
        assert err <= 1e-6, f"{key}: relative error {err:.2e}\n{g}\n{fd}"

    # float32: the same rollout, every value in single precision.
    with jax.enable_x64(False):
        g32 = jax.jit(jax.grad(lambda p: loss(p, solver)))(parameters(jnp.float32))
        g32 = jax.tree.map(np.asarray, g32)
    for key in PARAMS:
        assert g32[key].dtype == np.float32, key
        assert np.all(np.isfinite(g32[key])), key
        ref = np.asarray(grad[key])
        err = np.max(np.abs(g32[key] - ref)) / np.max(np.abs(ref))
        assert err <= 1e-3, f"{key}: float32 relative error {err:.2e}"


def central(f, x, h=1e-6):
    return (float(f(x + h)) - float(f(x - h))) / (2 * h)


def test_gradient_with_respect_to_rod_length_from_a_fixed_state():
    """A traced length with a fixed start: the derivative of that problem (a start
    a hair off the manifold, which the feedback pulls back), equal to its central
    differences, and a warning that names the route that differentiates the
    problem a user usually means (scene and state built together)."""
    scene, state0 = pj.scenes.pendulum()

    def f(length):
        sc = eqx.tree_at(lambda s: s.constraints[0].length, scene, length)
        return pj.simulate(sc, state0, 0.05, 0.01).q[-1, 1, 0]

    with pytest.warns(UserWarning, match="build the scene and its state together"):
        g = float(jax.jit(jax.grad(f))(jnp.array([1.0]))[0])
    fd = central(lambda L: f(jnp.array([L])), 1.0)
    assert abs(g - fd) <= 1e-6 * abs(fd), (g, fd)

    # Built together, the start moves with the length: no warning, and the
    # derivative of the pendulum of that length (its own central differences).
    together = lambda L: (lambda sc, s0: pj.simulate(sc, s0, 0.05, 0.01))(
        *pj.scenes.pendulum(length=L)
    ).q[-1, 1, 0]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        g = float(jax.jit(jax.grad(together))(jnp.array(1.0)))
    fd = central(together, 1.0)
    assert abs(g - fd) <= 1e-6 * abs(fd), (g, fd)


class Circle(eqx.Module):
    """phi(x) = |x|^2 - radius^2, a wire with a parameter jax.grad reaches."""

    radius: jax.Array

    def __call__(self, x):
        return jnp.sum(x * x) - self.radius**2


def test_gradient_with_respect_to_a_wire_parameter_from_a_fixed_state():
    scene = pj.Scene(
        jnp.array([1.0]),
        [pj.Gravity([0.0, -9.81])],
        [pj.OnSurface([0], Circle(jnp.array(1.0)))],
    )
    state0 = pj.State(jnp.array([[1.0, 0.0]]))

    def f(radius):
        sc = eqx.tree_at(lambda s: s.constraints[0].phi.radius, scene, radius)
        return pj.simulate(sc, state0, 0.05, 0.01).q[-1, 0, 1]

    with pytest.warns(UserWarning, match="constraints' parameters are traced"):
        g = float(jax.jit(jax.grad(f))(jnp.array(1.0)))
    fd = central(f, 1.0)
    assert abs(g - fd) <= 1e-6 * abs(fd), (g, fd)


# ---------------------------------------------------------------------------
# Degenerate points: values and gradients finite.


def _all_finite(tree):
    return all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(tree))


def test_spring_with_coincident_ends_is_finite():
    # Two free particles on top of each other: the spring has no direction.
    def f(ks, rest, kd, q0, v0):
        scene = pj.Scene(
            jnp.array([1.0, 2.0]),
            [pj.Gravity([0.0, -1.0]), pj.Springs([0], [1], rest, ks, kd)],
        )
        traj = pj.simulate(scene, pj.State(q0, v0), 0.1, 0.01)
        w = jnp.asarray(WEIGHTS_Q[:, :2], traj.q.dtype)
        return jnp.sum(w * traj.q) + jnp.sum(w * traj.v)

    q0 = jnp.array([[0.3, 0.2], [0.3, 0.2]])
    v0 = jnp.zeros((2, 2))
    args = (jnp.array(10.0), jnp.array(1.0), jnp.array(0.5), q0, v0)
    value, grads = jax.jit(jax.value_and_grad(f, argnums=range(5)))(*args)
    assert np.isfinite(float(value))
    assert _all_finite(grads)
    # Gravity still moves them: the gradient is not trivially zero.
    assert np.any(np.asarray(grads[3]) != 0)


def test_rod_with_coincident_ends_is_finite():
    # A rod whose ends coincide has no direction (J = 0): the multiplier system is
    # singular. The state is off the manifold, so only the core functions see it.
    def f(length, q, v):
        scene = pj.Scene(
            jnp.array([1.0, 3.0]),
            [pj.Gravity([0.0, -1.0])],
            [pj.Rod([0], [1], length)],
        )
        state = pj.State(q, v)
        a = pj.acceleration(scene, 0.0, state)
        w = jnp.asarray(WEIGHTS_Q[0, :2], a.dtype)
        return jnp.sum(w * a)

    q = jnp.array([[0.5, -0.5], [0.5, -0.5]])
    v = jnp.zeros((2, 2))
    value, grads = jax.value_and_grad(f, argnums=(0, 1, 2))(jnp.array(1.0), q, v)
    assert np.isfinite(float(value))
    assert _all_finite(grads)
    # With moving coincident ends too.
    v = jnp.array([[0.1, 0.0], [-0.2, 0.3]])
    value, grads = jax.value_and_grad(f, argnums=(0, 1, 2))(jnp.array(1.0), q, v)
    assert np.isfinite(float(value)) and _all_finite(grads)


def test_particle_at_rest_is_finite():
    # A pendulum hanging at rest under drag: v = 0, so J v, Jdot v and the drag
    # force all vanish, and the bob's velocity norm is 0.
    def f(v0, g, drag, length):
        scene = pj.Scene(
            jnp.array([jnp.inf, 1.0]),
            [pj.Gravity(g), pj.Drag(drag)],
            [pj.Rod([0], [1], length)],
        )
        q = jnp.stack([jnp.zeros(2), jnp.array([0.0, -1.0]) * length])
        traj = pj.simulate(scene, pj.State(q, v0), 0.1, 0.01)
        return jnp.sum(traj.q**2) + jnp.sum(traj.v)

    args = (jnp.zeros((2, 2)), jnp.array([0.0, -9.81]), 0.3, 1.0)
    value, grads = jax.jit(jax.value_and_grad(f, argnums=range(4)))(
        *[jnp.asarray(a) for a in args]
    )
    assert np.isfinite(float(value))
    assert _all_finite(grads)
    assert np.any(np.asarray(grads[0]) != 0)  # a push would move it


def test_zero_length_save_intervals_are_finite():
    scene, state0 = pj.scenes.spring(kd=0.1)
    ref = pj.simulate(scene, state0, 0.1, 0.01, save_every=10)

    def f(ks, rows, **kw):
        sc = eqx.tree_at(lambda s: s.forces[0].ks, scene, ks)
        traj = pj.simulate(sc, state0, **kw)
        # Rows picked twice (a fit's observed frames may repeat a time): an
        # interval of zero length between two compared frames.
        return jnp.sum((traj.q[rows] - ref.q[rows]) ** 2) + jnp.sum(traj.v[rows])

    ks = jnp.array([90.0])
    rows = jnp.array([0, 1, 1])
    # save_every equal to the number of steps: the last step's row and t1's row
    # coincide (kept once); and one step of 1e-12 (a horizon shorter than dt is
    # refused now: fixed steps are the steps asked for).
    for kw in (dict(t1=0.1, dt=0.01, save_every=10), dict(t1=1e-12, dt=1e-12)):
        traj = pj.simulate(scene, state0, **kw)
        assert len(traj) == 2, kw
        assert np.all(np.diff(np.asarray(traj.t)) > 0), kw
        vg = jax.jit(jax.value_and_grad(lambda k, kw=kw: f(k, rows, **kw)))
        value, grad = vg(ks)
        assert np.isfinite(float(value)) and _all_finite(grad), kw
        assert np.all(np.asarray(grad) != 0), kw
    # An empty interval is refused, not integrated.
    with pytest.raises(ValueError, match="t1"):
        pj.simulate(scene, state0, 0.0, 0.01)


def test_forward_mode_through_diffrax_loop_names_the_adjoint():
    # jax.jvp through a rollout that goes through diffrax's loop (RATTLE here)
    # with the default, reverse-only adjoint: a TypeError that names
    # adjoint=diffrax.ForwardMode(); with it, the tangent is central differences'.
    scene, state0 = pj.scenes.chain(3)

    def tip(g, **options):
        moved = eqx.tree_at(lambda s: s.forces[0].g, scene, g * scene.forces[0].g)
        return pj.simulate(moved, state0, 0.1, 1e-2, solver=pj.RATTLE(), **options).q[
            -1, -1, 1
        ]

    with pytest.raises(TypeError, match=r"adjoint=diffrax\.ForwardMode\(\)"):
        jax.jvp(tip, (1.0,), (1.0,))
    forward = functools.partial(tip, adjoint=diffrax.ForwardMode())
    _, tangent = jax.jit(lambda g: jax.jvp(forward, (g,), (1.0,)))(1.0)
    h = 1e-6
    fd = (forward(1.0 + h) - forward(1.0 - h)) / (2 * h)
    np.testing.assert_allclose(tangent, fd, rtol=1e-7)
    assert abs(float(tangent)) > 1e-3  # the tip falls: not a vacuous zero
