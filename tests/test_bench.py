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


def _drawn(ax):
    """{label: (x, y)} of the lines an Axes holds, as float arrays."""
    return {
        line.get_label(): (
            np.asarray(line.get_xdata(), float),
            np.asarray(line.get_ydata(), float),
        )
        for line in ax.lines
    }


def _assert_line(lines, label, x, y):
    assert label in lines, f"{label!r} not drawn; drawn: {sorted(lines)}"
    np.testing.assert_array_equal(lines[label][0], x)
    np.testing.assert_array_equal(lines[label][1], y)


def test_work_precision_charts_draw_the_records():
    from particlejax.bench import charts

    def rec(method, wall, evals, error, ok=True, problem="pendulum"):
        return {
            "problem": problem,
            "method": method,
            "wall_per_sim_s": wall,
            "evaluations": evals,
            "error": error,
            "ok": ok,
        }

    records = [
        rec("RK4", 0.2, 400, 1e-6),
        rec("RK4", 0.1, 200, 1e-4),  # drawn sorted by cost
        rec("RK4", 0.05, 100, 2.0),  # error above 1: left off
        rec("Euler", 0.3, 300, 1e-2),
        rec("Euler", 0.01, 10, 1e-1, ok=False),  # blew up: left off
        rec("Euler", 0.02, 20, 1e-3, problem="chain"),  # another problem
    ]
    ax = charts.work_precision(records, "pendulum").axes[0]
    lines = _drawn(ax)
    _assert_line(lines, "RK4", [0.1, 0.2], [1e-4, 1e-6])
    _assert_line(lines, "Euler", [0.3], [1e-2])
    wall, work = charts.work_precision_pair(records, "pendulum").axes
    _assert_line(_drawn(wall), "RK4", [0.1, 0.2], [1e-4, 1e-6])
    _assert_line(_drawn(work), "RK4", [200, 400], [1e-4, 1e-6])
    _assert_line(_drawn(work), "Euler", [300], [1e-2])


def test_stability_charts_draw_theory_and_measurements():
    from particlejax.bench import charts

    theory = stability.theory(["Euler", "RK4", "SemiImplicitEuler"])
    lines = _drawn(charts.amplification(theory).axes[0])
    for name in ("Euler", "RK4", "SemiImplicitEuler"):
        _assert_line(lines, name, theory["x"], theory["amplification"][name])

    rows = [
        {"method": "RK4", "w": w, "predicted_w_dt": 2.83, "measured_dt": dt}
        for w, dt in ((1.0, 2.8), (10.0, 0.27))
    ] + [{"method": "Euler", "w": 1.0, "predicted_w_dt": 0.0, "measured_dt": None}]
    ax = charts.spring_stability(rows).axes[0]
    lines = _drawn(ax)
    _assert_line(lines, "RK4 (theory w dt = 2.83)", [1.0, 10.0], [2.8, 0.27])
    _assert_line(lines, "Euler (theory w dt = 0), not measured", [], [])
    # The theory line dt = x / w, over w from half the least to twice the most.
    theory_line = ax.lines[0]
    np.testing.assert_array_equal(theory_line.get_xdata(), [0.5, 20.0])
    np.testing.assert_allclose(theory_line.get_ydata(), [2.83 / 0.5, 2.83 / 20.0])


def test_springs_vs_rods_chart_draws_the_rows():
    from particlejax.bench import charts

    cost = {"evaluations": 4000, "wall_s": 0.5}
    data = {
        "links": 4,
        "target_error": 1e-3,
        "rows": [
            {
                "ks": None,
                "rk4_largest_stable_dt": 0.05,
                "theory_dt": None,
                "cost": cost,
            },
            {"ks": 1e2, "rk4_largest_stable_dt": 0.02, "theory_dt": 0.03, "cost": cost},
            {
                "ks": 1e4,
                "rk4_largest_stable_dt": 0.002,
                "theory_dt": 0.003,
                "cost": None,
            },
        ],
    }
    stable, evals, wall = charts.springs_vs_rods(data).axes
    lines = _drawn(stable)
    _assert_line(lines, "springs", [1e2, 1e4], [0.02, 0.002])
    _assert_line(lines, "2 sqrt 2 / w_max", [1e2, 1e4], [0.03, 0.003])
    np.testing.assert_array_equal(lines["rods (pj.Rod)"][1], [0.05, 0.05])
    for ax, key in ((evals, "evaluations"), (wall, "wall_s")):
        lines = _drawn(ax)
        _assert_line(lines, "springs", [1e2], [cost[key]])  # uncosted row left off
        np.testing.assert_array_equal(lines["rods (pj.Rod)"][1], [cost[key]] * 2)


def test_drift_chart_draws_each_run_in_its_panel():
    from particlejax.bench import charts

    def run(dt, ks, kd, violation, ok=True):
        return {
            "dt": dt,
            "ks": ks,
            "kd": kd,
            "t": [0.0, 1.0, 2.0],
            "ok": ok,
            "violation": violation,
        }

    study = {
        "dts": [1e-3, 1e-2],
        "links": 8,
        "solver": "RK4",
        "default": {"ks": 100.0, "kd": 20.0},
        "rows": [
            run(1e-3, 100.0, 20.0, [0.0, 1e-8, 2e-8]),  # the zero is left off
            run(1e-3, 0.0, 0.0, [1e-9, 1e-6, 1e-3]),
            run(1e-2, 0.0, 0.0, [1e-7, 1e-4, 1e-1], ok=False),
        ],
    }
    fine, coarse = charts.drift(study).axes
    lines = _drawn(fine)
    _assert_line(lines, "ks=100, kd=20 (default)", [1.0, 2.0], [1e-8, 2e-8])
    _assert_line(lines, "ks=0, kd=0", [0.0, 1.0, 2.0], [1e-9, 1e-6, 1e-3])
    lines = _drawn(coarse)
    assert len(lines) == 1
    _assert_line(lines, "ks=0, kd=0 (blew up)", [0.0, 1.0, 2.0], [1e-7, 1e-4, 1e-1])


def test_call_overhead_bench_times_each_column(tmp_path):
    import json

    from particlejax.bench import call_overhead

    out = tmp_path / "overhead.json"
    assert call_overhead.main(["--repeats", "1", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    for case in ("chain8", "springs10"):
        row = result[case]
        for column in ("same_objects_ms", "new_state_ms", "rollout_only_ms"):
            assert 0 < row[column] < 60e3


def test_stiff_springs_gradients_agree_with_central_differences(tmp_path):
    # The bench's gradient case on a 3x3 spring cloth over 0.1 s through the
    # direct solve (CG's stopping rule at its default rtol puts a 1e-8 jitter in
    # the loss that central differences at 1e-6 do not resolve): its directional
    # derivative against central differences (a short rollout: they agree).
    from particlejax.bench import stiff_springs

    argv = [
        "--sizes",
        "3",
        "--seconds",
        "0.1",
        "--gradients",
        "--linear-solves",
        "direct",
        "--newton-steps",
        "1",
        "2",
        "--out",
        str(tmp_path),
    ]
    assert stiff_springs.main(argv) == 0
    rows = json.loads((tmp_path / "stiff_springs.json").read_text())["rows"]
    assert [r["newton_steps"] for r in rows] == [1, 2]
    for row in rows:
        assert row["forward_ms"] > 0 and row["value_and_grad_ms"] > 0
        assert row["rel_error_1e-6"] < 1e-6, row


def test_stiff_springs_sensitivity_is_the_motions_derivative(tmp_path):
    # The bench's --sensitivity rows (forward-mode tangents of the motion along
    # the gradient cases' parameter direction, max over particles, frame by
    # frame) against central differences of the same rollouts, on a 3x3 spring
    # cloth over 0.1 s, for RK4 at the fine step and the linearly implicit step.
    import particlejax as pj
    from particlejax.bench import stiff_springs

    argv = ["--sizes", "3", "--seconds", "0.1", "--rk4-dt", "5e-5", "--sensitivity"]
    assert stiff_springs.main([*argv, "--out", str(tmp_path)]) == 0
    rows = json.loads((tmp_path / "stiff_springs.json").read_text())["rows"]
    assert [r["method"] for r in rows] == [
        "RK4 dt 5.0e-05",
        "LinearlyImplicitEuler(newton_steps=1) dt 1/60",
    ]
    scene, state0 = pj.scenes.cloth(3, 3, links="springs", ks=1e5)
    theta, direction = stiff_springs._parameters()
    runs = [
        dict(dt0=1 / 60 / 333, save_every=333),
        dict(dt0=1 / 60, solver=pj.LinearlyImplicitEuler(linear_solve="direct")),
    ]
    h = 1e-6
    for row, options in zip(rows, runs, strict=True):
        dt0 = options.pop("dt0")
        q = [
            pj.simulate(
                stiff_springs._scaled(scene, theta + s * h * direction),
                state0,
                6 / 60,
                dt0,
                **options,
            ).q
            for s in (1, -1)
        ]
        fd = np.abs((np.asarray(q[0]) - np.asarray(q[1])) / (2 * h)).max(axis=(1, 2))
        assert row["frames"] == 6
        np.testing.assert_allclose(
            row["max_tangent_per_frame"], fd, rtol=1e-6, atol=1e-9
        )
        assert row["growth_per_frame"] > 0


def test_large_steps_bench_runs_in_float32(tmp_path):
    # In a fresh process (it turns x64 off): the small rod cloth through the
    # bench's FastProjection case in float32 holds the strain tolerance.
    import subprocess

    argv = ["--sizes", "4", "--seconds", "0.2", "--substeps", "2", "--no-rk4"]
    argv += ["--no-mujoco", "--float32", "--out", str(tmp_path)]
    subprocess.run(
        [sys.executable, "-m", "particlejax.bench.large_steps", *argv],
        check=True,
        capture_output=True,
    )
    result = json.loads((tmp_path / "large_steps.json").read_text())
    assert result["dtype"] == "float32"
    (row,) = result["rows"]
    assert row["completed"] and row["max_strain"] <= 1e-3 * (1 + 1e-3), row
    assert row["newton_per_frame"] >= 1


def test_gradient_bench_reports_the_best_of_fresh_processes(tmp_path):
    """`bench.gradients` with --processes 2: each mode measured in two fresh
    interpreters, the faster one reported, both recorded; a finite gradient and
    the ratio of the reported times."""
    from particlejax.bench import gradients

    out = tmp_path / "g.json"
    argv = ["--cases", "chain8", "--steps", "20", "--repeats", "1"]
    gradients.main([*argv, "--processes", "2", "--out", str(out)])
    (row,) = json.loads(out.read_text())["rows"]
    for mode in ("forward", "grad"):
        times = row[mode]["all_seconds"]
        assert len(times) == 2 and row[mode]["seconds"] == min(times)
    assert row["grad"]["finite"]
    assert row["ratio"] == row["grad"]["seconds"] / row["forward"]["seconds"]
