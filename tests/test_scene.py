"""Bad input fails at construction (or when a state first meets the scene) with a
ValueError naming the argument."""

import jax.numpy as jnp
import pytest

import particlejax as pj

G = [pj.Gravity([0.0, -9.81])]


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: pj.Scene([1.0, -1.0]), "mass.*> 0"),
        (lambda: pj.Scene([1.0, 0.0]), "mass.*> 0"),
        (lambda: pj.Scene([1.0, float("nan")]), "mass.*NaN"),
        (lambda: pj.Scene([[1.0]]), "mass.*dimension"),
        (
            lambda: pj.Scene([1.0, 1.0], constraints=[pj.Rod([0], [2], 1.0)]),
            "Rod.j.*out of range",
        ),
        (
            lambda: pj.Scene([1.0, 1.0], [pj.Springs([0], [5], 1.0, 1.0)]),
            "Springs.j.*out of range",
        ),
        (lambda: pj.Rod([-1], [0], 1.0), "Rod.i.*>= 0"),
        (lambda: pj.Rod([0], [1], -1.0), "Rod.length.*> 0"),
        (lambda: pj.Rod([0], [1], 0.0), "Rod.length.*> 0"),
        (lambda: pj.Rod([0], [1], float("inf")), "Rod.length.*finite"),
        (lambda: pj.Rod([0, 1], [1], 1.0), "Rod.j.*shape"),
        (lambda: pj.Rod([0.5], [1], 1.0), "Rod.i.*integers"),
        (lambda: pj.OnCircle([0], [0.0, 0.0], -2.0), "OnCircle.radius.*> 0"),
        (lambda: pj.Springs([0], [1], 1.0, -3.0), "Springs.ks.*>= 0"),
        (lambda: pj.Springs([0], [1], [1.0, 2.0], 1.0), "Springs.rest.*shape"),
        (lambda: pj.Gravity([0.0, float("nan")]), "g.*finite"),
        (lambda: pj.Drag(-1.0), "Drag.kd.*>= 0"),
        (
            lambda: pj.Scene([1.0], constraints=[pj.Pin([0, 0], [0.0, 0.0])]),
            "pinned twice",
        ),
        (lambda: pj.Baumgarte(-1.0, 1.0), "Baumgarte.ks"),
        (lambda: pj.CG(rtol=-1.0), "CG.rtol"),
        (lambda: pj.State(jnp.zeros((3, 4))), "q.*2 or 3"),
        (lambda: pj.State(jnp.zeros((3, 2)), jnp.zeros((2, 2))), "v.*shape"),
        (lambda: pj.Scene([1.0], forces=[pj.Rod([0], [0], 1.0)]), r"forces\[0\]"),
        (lambda: pj.Scene([1.0], multipliers="cg"), "multipliers"),
    ],
)
def test_bad_construction_raises_a_clear_error(make, match):
    with pytest.raises((ValueError, TypeError), match=match):
        make()


def test_dimension_mismatch_is_caught_when_a_state_arrives():
    scene = pj.Scene([1.0], [pj.Gravity([0.0, 0.0, -9.81])])
    with pytest.raises(ValueError, match="Gravity.g.*dimension"):
        pj.simulate(scene, pj.State(jnp.zeros((1, 2))), 1.0, 1e-2)
    scene = pj.Scene([1.0, 1.0], G)
    with pytest.raises(ValueError, match="2 particles"):
        pj.simulate(scene, pj.State(jnp.zeros((3, 2))), 1.0, 1e-2)


def test_non_finite_initial_state_is_refused():
    scene = pj.Scene([1.0], G)
    with pytest.raises(ValueError, match="state0.q.*finite"):
        pj.simulate(scene, pj.State(jnp.array([[0.0, jnp.nan]])), 1.0, 1e-2)


def test_integers_where_floats_are_expected_work():
    scene = pj.Scene(
        [1, 2], [pj.Springs([0], [1], 1, 10)], constraints=[pj.Rod([0], [1], 2)]
    )
    assert scene.mass.dtype == jnp.float64
    assert scene.constraints[0].length.dtype == jnp.float64


def test_the_old_solver_keyword_still_works_with_a_deprecation_warning():
    """`Scene(solver=...)` and the catalog's `solver=` are the old names of
    `multipliers=`: same scene, and a DeprecationWarning that says the new name."""
    with pytest.warns(DeprecationWarning, match="multipliers"):
        old = pj.Scene(jnp.ones(2), solver=pj.Dense())
    assert isinstance(old.multipliers, pj.Dense)
    with pytest.warns(DeprecationWarning, match="multipliers"):
        assert isinstance(old.solver, pj.Dense)
    with pytest.warns(DeprecationWarning, match="multipliers"):
        scene, _ = pj.scenes.chain(3, solver=pj.CG())
    assert isinstance(scene.multipliers, pj.CG)
    with pytest.raises(TypeError, match="multipliers= only"):
        pj.Scene(jnp.ones(2), multipliers=pj.Dense(), solver=pj.CG())


@pytest.mark.parametrize(
    "make, words",
    [
        (
            lambda: pj.State(jnp.zeros(12)),
            r"q: expected shape \(n, d\) with d = 2 or 3",
        ),
        (lambda: pj.Pin(0, [0.0, 0.0]), r"Pin\.i: .*single index 0; write \[0\]"),
        (
            lambda: pj.Scene(
                jnp.ones(3), constraints=[pj.Rod([0, 1, 2], [1, 2, 3], 1.0)]
            ),
            r"Rod\.j: particle index 3 .* the scene's mass has too few entries",
        ),
    ],
)
def test_messages_say_what_to_write(make, words):
    """Issue 11: messages that could say more (the shape in words, the fix for a
    single index, the mass as the other suspect of an index out of range)."""
    with pytest.raises(ValueError, match=words):
        make()
