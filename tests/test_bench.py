"""The benchmark harness: a tiny run writes its tables and charts, errors fall at
each method's order, and its pieces agree with particlejax and with theory
(float64, see conftest.py)."""

import csv
import json
import math
import sys

import numpy as np
import pytest

import particlejax as pj
from particlejax.bench import main, methods, numpy_chain, problems, stability


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    argv = ["--quick", "--only", "wp", "--problems", "pendulum"]
    argv += ["--methods", "Euler", "RK4", "--repeats", "1", "--out", str(out)]
    assert main(argv) == 0
    return out


def test_smoke_run_writes_tables_and_charts(smoke):
    results = json.loads((smoke / "results.json").read_text())
    records = results["work_precision"]
    assert {r["method"] for r in records} == {"Euler", "RK4"}
    with open(smoke / "work_precision.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == len(records)
    png = (smoke / "wp_pendulum.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    # The pendulum's reference: DOP853 in the angle returns to the start after the
    # exact period from the complete elliptic integral.
    assert (
        results["problems"]["pendulum"]["validation"]["dop853_vs_exact_at_period"]
        < 1e-10
    )


@pytest.mark.parametrize("name, order", [("Euler", 1), ("RK4", 4)])
def test_errors_fall_at_the_expected_order(smoke, name, order):
    records = json.loads((smoke / "results.json").read_text())["work_precision"]
    mine = sorted((r for r in records if r["method"] == name), key=lambda r: -r["dt"])
    errors = [r["error"] for r in mine]
    assert all(a > b for a, b in zip(errors[1:], errors[2:], strict=False))
    # Fit on the finer three (Euler is far from its asymptote at the coarsest).
    slope = methods.order_slope([r["dt"] for r in mine[1:]], errors[1:])
    assert slope == pytest.approx(order, abs=0.3)
    for r in mine:
        assert r["evaluations"] == r["steps"] * methods.METHODS[name].evals


def test_rollout_matches_simulate(smoke):
    # The pendulum with 65 saves, as in the smoke run: its compilation is reused.
    scene, s0 = pj.scenes.pendulum()
    t1 = 0.5
    ts = np.linspace(0.0, t1, 65)
    q, *_ = methods.rollout(scene, s0, t1, ts, methods.METHODS["RK4"], dt=t1 / 128)
    traj = pj.simulate(scene, s0, t1, t1 / 128, save_every=2)
    np.testing.assert_allclose(np.asarray(q), np.asarray(traj.q), rtol=0, atol=1e-12)


def test_evaluation_formula_matches_counting():
    scene, s0 = pj.scenes.spring()
    ts = np.linspace(0.0, 0.5, 3)
    for name in ("Tsit5",):  # 6 stages a step, first-same-as-last
        m = methods.METHODS[name]
        _, _, steps, ok = methods.rollout(scene, s0, 0.5, ts, m, dt=0.05)
        counted = methods.count_evaluations(scene, s0, 0.5, ts, m, dt=0.05)
        assert bool(ok)
        assert methods.evaluations(m, int(steps)) == counted == 10 * m.evals + m.fsal


def test_numpy_chain_is_the_same_method():
    scene, s0 = pj.scenes.chain(3)
    fb = scene.feedback
    chain = numpy_chain.NumpyChain(3, ks=float(fb.ks), kd=float(fb.kd))
    q0, v0 = chain.initial_state()
    np.testing.assert_allclose(q0, np.asarray(s0.q), atol=1e-15)
    q, v = chain.simulate(q0, v0, 1e-2, 50)
    traj = pj.simulate(scene, s0, 0.5, 1e-2, save_every=50)
    np.testing.assert_allclose(q, np.asarray(traj.q[-1]), rtol=0, atol=1e-11)
    np.testing.assert_allclose(v, np.asarray(traj.v[-1]), rtol=0, atol=1e-10)


def test_angle_reference_is_the_pendulum_period():
    # A check of the n-link angle equations nobody here tuned: one link released
    # at 90 degrees is back after 4 sqrt(L/g) K(1/2).
    from scipy.special import ellipk

    period = 4 * math.sqrt(1 / 9.81) * ellipk(0.5)
    q = problems.links_reference([1.0], [1.0], [math.pi / 2], 9.81, [0.0, period])
    np.testing.assert_allclose(q[-1], q[0], atol=1e-10)


def test_stability_theory():
    assert stability.stability_limit("RK4") == pytest.approx(2 * math.sqrt(2), abs=1e-9)
    assert stability.stability_limit("SemiImplicitEuler") == 2.0
    for name in ("Euler", "Midpoint", "Heun"):
        assert stability.stability_limit(name) == 0.0
    # Midpoint and Heun share R(z) = 1 + z + z^2 / 2: |R(ix)|^2 = 1 + x^4 / 4.
    x = np.array([0.1, 0.5, 1.0])
    for name in ("Midpoint", "Heun"):
        np.testing.assert_allclose(
            stability.amplification(name, x) ** 2, 1 + x**4 / 4, rtol=1e-12
        )
    # SemiImplicitEuler's map is area-preserving: |eigenvalues| = 1 below 2.
    np.testing.assert_allclose(stability.amplification("SemiImplicitEuler", x), 1.0)
    assert stability.amplification("SemiImplicitEuler", np.array([2.1]))[0] > 1.0
    # A-stable: Kvaerno5 never amplifies on the imaginary axis.
    assert np.all(stability.amplification("Kvaerno5", np.geomspace(1e-2, 1e3, 50)) <= 1)


def test_measured_limit_agrees_with_theory():
    x = stability.measured_limit("RK4", 1e4, iterations=6)
    assert x == pytest.approx(stability.predicted_limit("RK4"), rel=0.02)


def test_scale_dispatches(monkeypatch):
    import types

    seen = []
    fake = types.ModuleType("particlejax.bench.scale")
    fake.main = lambda argv: seen.append(argv) or 7
    monkeypatch.setitem(sys.modules, "particlejax.bench.scale", fake)
    assert main(["--scale", "--sizes", "8"]) == 7
    assert seen == [["--sizes", "8"]]


def test_scale_missing_is_a_clear_message(monkeypatch, capsys):
    # None in sys.modules makes the import fail, as if scale.py were absent.
    monkeypatch.setitem(sys.modules, "particlejax.bench.scale", None)
    assert main(["--scale"]) == 2
    assert "scale.py" in capsys.readouterr().err


def test_charts_draw_every_section():
    from particlejax.bench import charts

    theory = stability.theory(["Euler", "RK4", "SemiImplicitEuler"])
    fig = charts.amplification(theory)
    assert len(fig.axes) == 1
    rows = [
        {
            "method": "RK4",
            "ks": k,
            "w": math.sqrt(k),
            "predicted_w_dt": 2.83,
            "measured_w_dt": 2.83,
            "measured_dt": 2.83 / math.sqrt(k),
        }
        for k in (1.0, 100.0)
    ]
    assert charts.spring_stability(rows).axes
