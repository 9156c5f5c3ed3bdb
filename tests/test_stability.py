"""Where methods fail, and where they do not (float64, see conftest.py).

An undamped spring of w = sqrt(ks/m) tests each explicit method against its
stability function R (energy is multiplied by |R(i w dt)|^2 a step, exactly, for
a linear oscillator); a chain of stiff springs against the same chain of rods
shows what constraints buy; the Baumgarte defaults keep drift under the bound the
drift study of `particlejax.bench` measured. No timing asserts.
"""

import math

import diffrax
import numpy as np
import pytest

import particlejax as pj
from particlejax.bench import stability

KS = 1e4  # w = 100
W = math.sqrt(KS)
STRETCH = 0.01  # small, so even a x1e3 energy keeps the spring on its linear side


def spring_energy(solver, w_dt, *, periods=None, steps=None, throw=True):
    """Energies along a rollout of the undamped spring, shape (T,)."""
    scene, s0 = pj.scenes.spring(ks=KS, stretch=STRETCH)
    dt = w_dt / W
    if steps is None:
        steps = math.ceil(periods * 2 * math.pi / w_dt)
    traj = pj.simulate(scene, s0, steps * dt, dt, solver=solver, throw=throw)
    return np.asarray(pj.energy(scene, traj))


@pytest.mark.parametrize("w_dt", [1e-2, 0.1, 1.0])
def test_euler_energy_grows_at_any_dt(w_dt):
    # Exactly (1 + (w dt)^2) a step for the linear oscillator: growth at every dt.
    # Steps enough for x100 at most, so the spring stays on its linear side.
    steps = min(200, int(math.log(100) / math.log(1 + w_dt**2)))
    e = spring_energy(diffrax.Euler(), w_dt, steps=steps)
    assert np.all(np.diff(e) > 0)
    predicted = (1 + w_dt**2) ** steps
    assert e[-1] / e[0] == pytest.approx(predicted, rel=1e-8)


def test_rk4_bounded_at_2_7():
    e = spring_energy(pj.RK4(), 2.7, periods=1000)
    assert np.all(np.isfinite(e))
    # |R(2.7 i)| < 1: RK4 damps, never gains.
    assert e.max() <= e[0] * (1 + 1e-12)
    assert e[-1] / e[0] == pytest.approx(
        abs(complex(stability.stability_function("RK4", 2.7j))) ** (2 * (len(e) - 1)),
        rel=1e-6,
    )


def test_rk4_blows_up_at_2_9():
    try:
        e = spring_energy(pj.RK4(), 2.9, periods=1000)
    except pj.SimulationError as err:
        assert "non-finite" in str(err)
    else:
        assert e.max() > 1e3 * e[0]


def test_semi_implicit_euler_bounded_at_1_9():
    e = spring_energy(diffrax.SemiImplicitEuler(), 1.9, periods=1000)
    assert np.all(np.isfinite(e))
    # Symplectic: the energy oscillates (widely this close to w dt = 2) but does
    # not grow: the last tenth of the run peaks where the first tenth did.
    tenth = len(e) // 10
    assert e.max() < 100 * e[0]
    assert e[-tenth:].max() == pytest.approx(e[:tenth].max(), rel=1e-2)


def test_semi_implicit_euler_unstable_past_2():
    e = spring_energy(diffrax.SemiImplicitEuler(), 2.05, steps=400, throw=False)
    assert not np.isfinite(e).all() or e.max() > 1e3 * e[0]


def test_kvaerno5_stable_at_100():
    # A-stable: 200 steps of w dt = 100 (over 3000 periods) damp the spring
    # rather than blow it up.
    e = spring_energy(diffrax.Kvaerno5(), 100.0, steps=200)
    assert np.all(np.isfinite(e))
    assert e.max() <= e[0] * (1 + 1e-9)
    assert e[-1] < e[0]


def test_linearly_implicit_euler_stable_at_100_where_rk4_fails():
    # Backward Euler on the undamped oscillator: |R(i x)|^2 = 1 / (1 + x^2) a
    # step, exactly (one Newton step solves the linear spring), so 50 steps of
    # w dt = 100 damp the energy by (1 + 1e4)^-50 -- to round-off of the spring's
    # rest state, never up.
    e = spring_energy(pj.LinearlyImplicitEuler(rtol=1e-14), 100.0, steps=3)
    assert np.all(np.diff(e) < 0)
    np.testing.assert_allclose(e[1:] / e[:-1], 1 / (1 + 100.0**2), rtol=1e-6)
    e = spring_energy(pj.LinearlyImplicitEuler(), 2.9, periods=100)
    assert np.all(np.isfinite(e)) and e.max() <= e[0]


def test_rod_chain_stable_where_stiff_spring_chain_explodes():
    links, dt, t1 = 8, 2e-3, 0.5
    # The springs' fastest mode puts RK4 at w_max dt = 3.98 > 2 sqrt 2; its
    # amplitude starts at round-off-sized sag, so it needs a few hundred steps.
    assert stability.chain_highest_frequency(links, 1e6) * dt > 2 * math.sqrt(2)
    springs, s0 = stability.spring_chain(links, 1e6)
    traj = pj.simulate(springs, s0, t1, dt, throw=False)
    assert not bool(traj.status.ok)
    assert "non-finite" in traj.status.reason

    rods, s0 = pj.scenes.chain(links)
    traj = pj.simulate(rods, s0, t1, dt)
    e = np.asarray(pj.energy(rods, traj))
    assert np.all(np.isfinite(e))
    assert np.max(np.abs(e - e[0])) < 1e-3  # of a 350 J drop scale
    assert float(pj.violation(rods, traj)[0].max()) < 1e-6


# The drift study (python -m particlejax.bench, 8-link chain, RK4, dt = 1e-3, 100 s)
# measured max |C| = 2.7e-8 with the defaults ks = 1000, kd = 2 sqrt(ks); the bound
# leaves room for round-off across platforms.
DRIFT_BOUND = 1e-7


def chain_violation(feedback, t1=5.0, dt=1e-3):
    scene, s0 = pj.scenes.chain(8)
    scene = pj.Scene(scene.mass, scene.forces, scene.constraints, feedback=feedback)
    traj = pj.simulate(scene, s0, t1, dt, save_every=50)
    return np.asarray(pj.violation(scene, traj)[0])


def test_drift_grows_without_feedback_and_is_bounded_with_defaults():
    none = chain_violation(pj.Baumgarte(0.0, 0.0))
    half = len(none) // 2
    # Without feedback the drift accumulates (about x15 from 2.5 s to 5 s) and
    # passes the bound within 5 s; with the defaults it stays well under it.
    assert none.max() > DRIFT_BOUND
    assert none[half:].max() > 3 * none[:half].max()

    default = chain_violation(pj.Baumgarte())
    assert default.max() < DRIFT_BOUND
    assert default.max() < none.max() / 10
