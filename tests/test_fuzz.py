"""Malformed inputs thrown at every public constructor and at pj.simulate.

Each bad input must raise ValueError or TypeError (exactly those, not an error from
deep inside JAX that happens to subclass one) with a message naming the argument;
each unusual but legal input (python lists, integers for floats, narrower dtypes)
must work and give the right values. A constructor that accepts a bad value is
followed into a Scene (and its dimension check), where it must be refused then:
never a silent wrong answer.

Nothing here compiles a rollout except the few simulate cases, which share one
tiny scene.
"""

from __future__ import annotations

import re

import diffrax
import jax.numpy as jnp
import numpy as np
import pytest

import particlejax as pj

N, D = 3, 2  # the scene every block is tried in

OBJECT = np.array([object()], dtype=object)
COMMON = {
    "None": None,
    "str": "x",
    "bytes": b"x",
    "dict": {},
    "complex": np.array([1j]),
    "object": OBJECT,
}
INDEX = {
    "negative": [-1],
    "float": [0.5],
    "out of range": [N],
    "huge": [2**40],
    "rank 2": [[0]],
    "rank 0": 0,
    "nan": np.nan,
    "bools": [True],
    **COMMON,
}
POSITIVE = {  # a per-element parameter > 0 (one element in the baselines)
    "zero": 0.0,
    "negative": -1.0,
    "nan": np.nan,
    "inf": np.inf,
    "-inf": -np.inf,
    "rank 2": [[1.0]],
    "too many": [1.0, 2.0],
    "empty": [],
    "bool": True,
    **COMMON,
}
NONNEGATIVE = {k: v for k, v in POSITIVE.items() if k != "zero"}
SCALAR_POSITIVE = {**POSITIVE, "vector": [1.0, 2.0]}
SCALAR_NONNEGATIVE = {k: v for k, v in SCALAR_POSITIVE.items() if k != "zero"}
POINT = {  # a point or acceleration in the 2D scene
    "scalar": 1.0,
    "one coordinate": [0.0],
    "four coordinates": [0.0, 0.0, 0.0, 0.0],
    "3D in a 2D scene": [0.0, 0.0, 1.0],
    "nan": [np.nan, 0.0],
    "inf": [np.inf, 0.0],
    "rank 3": [[[0.0, 0.0]]],
    "empty": [],
    "bools": [True, False],
    **COMMON,
}
FUNCTION = {"None": None, "int": 3, "str": "x", "array": jnp.zeros(2)}

# constructor: (baseline keyword arguments, {argument: bad values})
BLOCKS = {
    pj.Gravity: ({"g": [0.0, -9.81]}, {"g": POINT}),
    pj.Drag: (
        {"kd": 0.1},
        {
            "kd": {
                **{k: v for k, v in NONNEGATIVE.items() if k != "empty"},
                "wrong length": [1.0, 2.0],
            }
        },
    ),
    pj.Springs: (
        {"i": [0], "j": [1], "rest": 1.0, "ks": 10.0, "kd": 0.1},
        {
            "i": INDEX,
            "j": INDEX,
            "rest": NONNEGATIVE,
            "ks": NONNEGATIVE,
            "kd": NONNEGATIVE,
        },
    ),
    pj.NBodyGravity: (
        {"G": 1.0, "softening": 0.1},
        {"G": SCALAR_POSITIVE, "softening": SCALAR_NONNEGATIVE},
    ),
    pj.Potential: (
        {"U": lambda q: jnp.sum(q**2)},
        {"U": {**FUNCTION, "not a scalar": lambda q: q}},
    ),
    pj.Pin: ({"i": [0], "at": [0.0, 0.0]}, {"i": INDEX, "at": POINT}),
    pj.Rod: (
        {"i": [0], "j": [1], "length": 1.0},
        {"i": INDEX, "j": INDEX, "length": POSITIVE},
    ),
    pj.OnCircle: (
        {"i": [0], "center": [0.0, 0.0], "radius": 1.0},
        {"i": INDEX, "center": POINT, "radius": POSITIVE},
    ),
    pj.OnSurface: (
        {"i": [0], "phi": lambda x: x[1]},
        {"i": INDEX, "phi": {**FUNCTION, "not a scalar": lambda x: x}},
    ),
    pj.Implicit: (
        {"fn": lambda q: q[0, :1]},
        {"fn": {**FUNCTION, "rank 2": lambda q: q}},
    ),
    pj.Baumgarte: (
        {"ks": 100.0, "kd": 20.0},
        {"ks": SCALAR_NONNEGATIVE, "kd": SCALAR_NONNEGATIVE},
    ),
}

ARRAY = {
    "rank 1": [0.0, 0.0],
    "rank 4": np.zeros((1, 1, N, D)),
    "d = 4": np.zeros((N, 4)),
    "d = 1": np.zeros((N, 1)),
    "ragged": [[0.0, 0.0], [0.0]],
    "bools": np.zeros((N, D), bool),
    "complex": np.zeros((N, D), complex),
    "objects": np.full((N, D), None, dtype=object),
    "str": "x",
}
OTHERS = {
    pj.State: (
        {"q": np.zeros((N, D)), "v": np.zeros((N, D))},
        {
            "q": {**ARRAY, "None": None},
            "v": {**ARRAY, "other shape": np.zeros((N + 1, D))},
        },
    ),
    pj.Scene: (
        {"mass": np.ones(N)},
        {
            "mass": {
                "zero": [1.0, 0.0, 1.0],
                "negative": [1.0, -1.0, 1.0],
                "nan": [1.0, np.nan, 1.0],
                "-inf": [1.0, -np.inf, 1.0],
                "rank 0": 1.0,
                "rank 2": np.ones((N, 1)),
                "bools": np.ones(N, bool),
                **COMMON,
            },
            "forces": {
                "int": 5,
                "None": None,
                "str": "gravity",
                "a class": [pj.Gravity],
                "a function": [lambda t, q, v, m: q],
                "a constraint": [pj.Rod([0], [1], 1.0)],
            },
            "constraints": {
                "int": 5,
                "a force": [pj.Gravity()],
                "a function": [lambda q: q[0]],
            },
            "feedback": {"tuple": (100.0, 20.0), "float": 1.0, "str": "x"},
            "multipliers": {
                "str": "dense",
                "an ODE solver": diffrax.Tsit5(),
                "a class": pj.CG,
            },
        },
    ),
}

CG_BAD = {
    "rtol": {"negative": -1e-3, "nan": np.nan, "inf": np.inf},
    "atol": {"negative": -1e-3, "nan": np.nan},
    "max_steps": {"zero": 0, "negative": -1, "float": 2.5, "str": "5", "None?": 0.0},
}


def _cases(table):
    for ctor, (base, bad) in table.items():
        for arg, values in bad.items():
            for label, value in values.items():
                yield pytest.param(
                    ctor, base, arg, value, id=f"{ctor.__name__}.{arg}={label}"
                )


def _names_it(message: str, ctor, arg: str) -> bool:
    qualified = f"{ctor.__name__}.{arg}"
    if ctor in (pj.State, pj.Scene):
        # "q: ...", "mass: ...", "forces[0]: ...", "state: ... q ...".
        return re.search(rf"(^|\W){re.escape(arg)}(\W|$)", message) is not None
    return qualified in message


def _assert_refused(excinfo, ctor, arg):
    e = excinfo.value
    assert type(e) in (ValueError, TypeError), f"{type(e).__module__}.{type(e)}: {e}"
    assert _names_it(str(e), ctor, arg), f"message does not name {arg!r}: {e}"


def _in_a_scene(block):
    """Put a block into a 3-particle scene and check it against d = 2.

    A force or constraint joins the scene as one; Baumgarte feedback joins as the
    feedback of a scene with one rod.
    """
    if isinstance(block, pj.Force):
        scene = pj.Scene(jnp.ones(N), forces=[block])
    elif isinstance(block, pj.Baumgarte):
        scene = pj.Scene(jnp.ones(N), constraints=[ROD], feedback=block)
    else:
        scene = pj.Scene(jnp.ones(N), constraints=[block])
    scene.check(D)
    return scene


ROD = pj.Rod([0], [1], 1.0)
# A generic state: off every baseline's manifold (C != 0) and moving (Cdot != 0).
Q0 = jnp.array([[0.5, 0.2], [1.3, -0.5], [-0.7, 0.9]])
V0 = jnp.array([[0.1, -0.3], [0.4, 0.2], [-0.2, 0.5]])


@pytest.mark.parametrize("ctor", list(BLOCKS), ids=lambda c: c.__name__)
def test_baselines_are_legal(ctor):
    """The baselines pass and behave, so each refusal below is the bad argument's
    doing: a force's acceleration is W Q; a constraint's (or the feedback's)
    acceleration a satisfies the multiplier system's rows, J a + Jdot v =
    -ks C - kd Cdot, with the scene's gains."""
    block = ctor(**BLOCKS[ctor][0])
    scene = _in_a_scene(block)
    a = pj.acceleration(scene, 0.0, pj.State(Q0, V0))
    assert a.shape == (N, D) and bool(jnp.all(jnp.isfinite(a)))
    if isinstance(block, pj.Force):
        Q = block.force(0.0, Q0, V0, scene.mass)
        assert Q.shape == (N, D) and bool(jnp.any(Q != 0))
        np.testing.assert_allclose(a, Q / scene.mass[:, None], rtol=1e-12)
        return
    if isinstance(block, pj.Baumgarte):
        assert scene.feedback is block
    else:
        r = block.residual(Q0)
        assert r.shape == (block.size(N, D),) and bool(jnp.all(jnp.isfinite(r)))
    jac = pj.multipliers.linearize(scene.constraints, Q0, V0)
    assert bool(jnp.all(jac.C != 0)), "the state must be off the manifold"
    fb = scene.feedback
    np.testing.assert_allclose(
        jac.mv(a) + jac.jdotv, -fb.ks * jac.C - fb.kd * jac.Cdot, rtol=1e-9, atol=1e-9
    )


@pytest.mark.parametrize("ctor, base, arg, value", list(_cases(BLOCKS)))
def test_blocks_refuse_bad_arguments(ctor, base, arg, value):
    """Refused at construction, or at the latest when the block meets a scene."""
    with pytest.raises(Exception) as excinfo:  # noqa: PT011 (type asserted below)
        _in_a_scene(ctor(**{**base, arg: value}))
    _assert_refused(excinfo, ctor, arg)


@pytest.mark.parametrize("ctor, base, arg, value", list(_cases(OTHERS)))
def test_state_and_scene_refuse_bad_arguments(ctor, base, arg, value):
    with pytest.raises(Exception) as excinfo:  # noqa: PT011
        ctor(**{**base, arg: value})
    _assert_refused(excinfo, ctor, arg)


@pytest.mark.parametrize(
    "arg, value",
    [
        pytest.param(a, v, id=f"{a}={k}")
        for a, vs in CG_BAD.items()
        for k, v in vs.items()
    ],
)
def test_cg_refuses_bad_settings(arg, value):
    with pytest.raises(Exception) as excinfo:  # noqa: PT011
        pj.CG(**{arg: value})
    _assert_refused(excinfo, pj.CG, arg)


@pytest.mark.parametrize(
    "arg, value",
    [("rtol", "x"), ("atol", [1e-3, 1e-3]), ("max_steps", True)],
    ids=["rtol=str", "atol=vector", "max_steps=True"],
)
def test_cg_refuses_wrongly_typed_settings(arg, value):
    """Regression: a string, a vector tolerance or a bool step limit is refused."""
    with pytest.raises(Exception) as excinfo:  # noqa: PT011
        pj.CG(**{arg: value})
    _assert_refused(excinfo, pj.CG, arg)


def test_pin_twice_across_blocks_is_refused():
    with pytest.raises(ValueError, match=r"constraints\[0\] and constraints\[1\]"):
        pj.Scene(
            jnp.ones(N), constraints=[pj.Pin([2], [0.0, 0.0]), pj.Pin([2], [1, 1])]
        )


def test_self_joined_springs_and_rods_are_refused():
    with pytest.raises(ValueError, match="spring 1 joins particle 2 to itself"):
        pj.Scene(jnp.ones(N), [pj.Springs([0, 2], [1, 2], 1.0, 1.0)])
    with pytest.raises(ValueError, match="rod 0 joins particle 1 to itself"):
        pj.Scene(jnp.ones(N), constraints=[pj.Rod([1], [1], 1.0)])


# ---------------------------------------------------------------- legal inputs


def test_lists_and_integers_are_converted_faithfully():
    s = pj.State([[0, 1], [2, 3]], [[1, 0], [0, 1]])
    assert s.q.dtype == jnp.float64 and s.q.shape == (2, 2)
    np.testing.assert_array_equal(s.q, [[0.0, 1.0], [2.0, 3.0]])
    np.testing.assert_array_equal(pj.State([[0.5, 1.5]]).v, [[0.0, 0.0]])
    # q and v of two float widths meet at the wider.
    mixed = pj.State(np.ones((1, 2), np.float32), np.ones((1, 2)))
    assert mixed.q.dtype == mixed.v.dtype == jnp.float64

    scene = pj.Scene([1, 2, np.inf])
    assert scene.mass.dtype == jnp.float64
    np.testing.assert_array_equal(scene.inverse_mass, [1.0, 0.5, 0.0])

    springs = pj.Springs((0, 1), np.array([1, 2], np.uint8), 1, [10, 20])
    assert springs.i.dtype == springs.j.dtype == jnp.int32
    np.testing.assert_array_equal(springs.j, [1, 2])
    np.testing.assert_array_equal(springs.rest, [1.0, 1.0])
    np.testing.assert_array_equal(springs.ks, [10.0, 20.0])
    np.testing.assert_array_equal(springs.kd, [0.0, 0.0])
    assert springs.ks.dtype == jnp.float64

    pin = pj.Pin((0, 2), (1, 2))
    np.testing.assert_array_equal(pin.at, [[1.0, 2.0], [1.0, 2.0]])
    np.testing.assert_array_equal(pj.Rod([0, 1], [1, 2], 2).length, [2.0, 2.0])
    np.testing.assert_array_equal(pj.Gravity([0, -10]).g, [0.0, -10.0])
    np.testing.assert_array_equal(pj.Drag([1, 2, 3]).kd, [1.0, 2.0, 3.0])
    assert pj.NBodyGravity(2).G.dtype == jnp.float64
    circle = pj.OnCircle([1], (0, 0, 0), 3)
    np.testing.assert_array_equal(circle.center, [[0.0, 0.0, 0.0]])
    np.testing.assert_array_equal(circle.radius, [3.0])


def test_float32_inputs_stay_float32():
    rod = pj.Rod([0], [1], np.float32(1.0))
    assert rod.length.dtype == jnp.float32
    state = pj.State(np.zeros((2, 2), np.float32))
    assert state.q.dtype == state.v.dtype == jnp.float32


def test_empty_blocks_and_zero_particles_are_legal():
    springs = pj.Springs([], [], 1.0, 1.0)
    assert springs.i.shape == (0,) and springs.rest.shape == (0,)
    scene = pj.Scene(jnp.ones(2), [springs, pj.Gravity([0.0, -1.0])])
    Q = pj.applied_force(scene, 0.0, pj.State(jnp.zeros((2, 2))))
    np.testing.assert_array_equal(Q, [[0.0, -1.0], [0.0, -1.0]])
    assert pj.Scene([]).n == 0


# ---------------------------------------------------------------- simulate

SCENE = pj.Scene(jnp.ones(2), [pj.Gravity([0.0, -1.0])], [pj.Rod([0], [1], 1.0)])
STATE = pj.State(jnp.array([[0.0, 0.0], [1.0, 0.0]]))


def _sim(**kw):
    args = {"scene": SCENE, "state0": STATE, "t1": 0.5, "dt": 0.25, **kw}
    return pj.simulate(
        args.pop("scene"), args.pop("state0"), args.pop("t1"), args.pop("dt"), **args
    )


SIMULATE_BAD = {
    "scene": {"None": None, "a State": STATE, "a tuple": (jnp.ones(2),)},
    "state": {
        "a tuple": (STATE.q, STATE.v),
        "an array": STATE.q,
        "n = 3": pj.State(jnp.zeros((3, 2))),
        "a batch": pj.State(jnp.zeros((4, 2, 2))),
    },
    "Gravity.g": {"d = 3": pj.State(jnp.zeros((2, 3)))},  # the scene is 2D
    "state0.q": {"nan": pj.State(jnp.array([[0.0, 0.0], [np.nan, 0.0]]))},
    "state0.v": {"inf": pj.State(STATE.q, jnp.array([[0.0, np.inf], [0.0, 0.0]]))},
    "state0": {
        "off the manifold": pj.State(jnp.array([[0.0, 0.0], [2.0, 0.0]])),
        "off in velocity": pj.State(STATE.q, jnp.array([[0.0, 0.0], [1.0, 0.0]])),
    },
    "t1": {
        "str": "1",
        "None": None,
        "nan": np.nan,
        "inf": np.inf,
        "negative": -1.0,
        "zero": 0.0,
        "vector": jnp.array([1.0, 2.0]),
        "bool": True,
    },
    "dt": {"zero": 0.0, "negative": -0.1, "nan": np.nan, "list": [0.1], "str": "0.1"},
    "t0": {"after t1": 1.0, "nan": np.nan, "str": "0"},
    "save_every": {"zero": 0, "float": 2.0, "str": "2", "negative": -3},
}
ARG_OF = {"state": "state0"}  # the keyword a case is passed as


def _simulate_cases():
    for name, values in SIMULATE_BAD.items():
        for label, value in values.items():
            yield pytest.param(name, value, id=f"{name}={label}")


@pytest.mark.parametrize("name, value", list(_simulate_cases()))
def test_simulate_refuses_bad_arguments(name, value):
    keyword = {"Gravity.g": "state0", "state0.q": "state0", "state0.v": "state0"}
    kw = keyword.get(name, ARG_OF.get(name, name))
    with pytest.raises(Exception) as excinfo:  # noqa: PT011
        _sim(**{kw: value})
    e = excinfo.value
    assert type(e) in (ValueError, TypeError), f"{type(e)}: {e}"
    assert name in str(e), f"message does not name {name!r}: {e}"


@pytest.mark.parametrize(
    "name, value",
    [
        ("solver", pj.Dense()),
        ("solver", "rk4"),
        ("solver", diffrax.Tsit5),
        ("stepsize_controller", "pid"),
        ("max_steps", 0),
        ("max_steps", -1),
        ("max_steps", "5"),
        ("manifold_tol", "x"),
    ],
    ids=[
        "solver=Dense",
        "solver=str",
        "solver=class",
        "controller=str",
        "max_steps=0",
        "max_steps=-1",
        "max_steps=str",
        "manifold_tol=str",
    ],
)
def test_simulate_refuses_bad_solver_controller_and_limits(name, value):
    """Regression: a multiplier solver or a string as the ODE solver, a string
    controller, a non-positive or string max_steps, a string manifold_tol."""
    with pytest.raises(Exception) as excinfo:  # noqa: PT011
        _sim(**{name: value})
    e = excinfo.value
    assert type(e) in (ValueError, TypeError), f"{type(e)}: {e}"
    assert name in str(e), f"message does not name {name!r}: {e}"


def test_simulate_accepts_integers_and_lists_where_numbers_are_meant():
    """t1 = 1 (int), dt = 1/4 as numpy scalar, a state of python lists."""
    free = pj.Scene([1, 1], [pj.Gravity([0, -1])])
    traj = pj.simulate(free, pj.State([[0, 0], [1, 0]]), 1, np.float64(0.25))
    assert traj.t.dtype == jnp.float64 and traj.q.shape == (5, 2, 2)
    np.testing.assert_allclose(traj.t, [0.0, 0.25, 0.5, 0.75, 1.0], atol=1e-15)
    np.testing.assert_allclose(traj.q[-1], [[0.0, -0.5], [1.0, -0.5]], atol=1e-14)
