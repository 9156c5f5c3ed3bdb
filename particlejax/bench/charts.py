"""Charts of speed against accuracy and of stability, from the records that
`particlejax.bench` writes (its results.json holds them all).

Each function returns a `matplotlib.figure.Figure` (object API, no pyplot, so no
display or global state is touched); save it with `fig.savefig(path)`. matplotlib
is imported inside the functions: particlejax does not need it to simulate.
"""

from __future__ import annotations

import math

_MARKERS = "os^vD<>ph*XP"


def _figure(ncols=1, width=6.0, height=4.5):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width * ncols, height), layout="constrained")
    axes = [fig.add_subplot(1, ncols, k + 1) for k in range(ncols)]
    return fig, axes


def _style(methods):
    """A fixed colour and marker for each method name, the same on every chart."""
    from matplotlib import colormaps

    cmap = colormaps["tab10"]
    return {
        m: {"color": cmap(k % 10), "marker": _MARKERS[k % len(_MARKERS)]}
        for k, m in enumerate(methods)
    }


def _finite(x):
    return x is not None and math.isfinite(x) and x > 0


def work_precision(
    records, problem: str, *, x: str = "wall_per_sim_s", ax=None, floor=None
):
    """Final-time error against cost for one problem, log-log, one line per method.

    records: the work-precision records (dicts with problem, method, error and the
    cost column `x`: "wall_per_sim_s" (seconds of wall time per simulated second)
    or "evaluations" (vector-field evaluations)). Runs that blew up, or ended with
    an error above 1, are left out. floor: how far the reference itself was
    checked (drawn as a band: errors below it are not resolved).
    """
    if ax is None:
        fig, (ax,) = _figure()
    else:
        fig = ax.figure
    rows = [r for r in records if r["problem"] == problem]
    methods = list(dict.fromkeys(r["method"] for r in rows))
    style = _style(methods)
    for m in methods:
        # An error above 1 (a length scale of every problem) has no digit right:
        # left off, so one wild run does not squash the chart.
        pts = sorted(
            (r[x], r["error"])
            for r in rows
            if r["method"] == m
            and r["ok"]
            and _finite(r[x])
            and _finite(r["error"])
            and r["error"] <= 1.0
        )
        if not pts:
            continue
        xs, ys = zip(*pts, strict=True)
        dashed = "PID" in m
        ax.plot(
            xs, ys, label=m, linestyle="--" if dashed else "-", markersize=4, **style[m]
        )
    from matplotlib.ticker import NullFormatter

    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.xaxis.set_minor_formatter(NullFormatter())  # crowded labels on short ranges
    ax.set_xlabel(
        "wall time per simulated second (s)"
        if x == "wall_per_sim_s"
        else "vector-field evaluations"
    )
    if floor:
        ax.axhspan(
            ax.get_ylim()[0],
            floor,
            color="0.85",
            zorder=0,
            label="reference checked to",
        )
    ax.set_ylabel("final-time error, max |q - q_ref|")
    ax.set_title(f"{problem}: error against {'time' if x != 'evaluations' else 'work'}")
    ax.grid(True, which="major", alpha=0.3)
    ax.legend(fontsize=7, ncols=2)
    return fig


def work_precision_pair(records, problem: str, floor=None):
    """Error against wall time and against evaluations, side by side."""
    fig, (a, b) = _figure(2)
    work_precision(records, problem, x="wall_per_sim_s", ax=a, floor=floor)
    work_precision(records, problem, x="evaluations", ax=b, floor=floor)
    return fig


def amplification(theory: dict):
    """|R(i w dt)| of each method against w dt, with the imaginary-axis limits
    marked. theory: `particlejax.bench.stability.theory()`."""
    fig, (ax,) = _figure(width=7.0)
    x = theory["x"]
    style = _style(list(theory["amplification"]))
    for name, amp in theory["amplification"].items():
        if name == "Heun":
            continue  # R(z) = 1 + z + z^2 / 2 for both: one line
        label = "Midpoint = Heun" if name == "Midpoint" else name
        ax.plot(x, amp, label=label, color=style[name]["color"])
    ax.axhline(1.0, color="k", linewidth=0.8)
    notes = {
        "RK4": "RK4: 2 sqrt 2",
        "SemiImplicitEuler": "SemiImplicitEuler: 2",
    }
    for name, label in notes.items():
        limit = theory["limit"].get(name)
        if limit:
            ax.axvline(limit, color=style[name]["color"], linestyle=":", linewidth=1)
            ax.annotate(
                label,
                (limit, 0.2),
                rotation=90,
                fontsize=7,
                color=style[name]["color"],
                ha="right",
            )
    ax.set_ylim(0.0, 2.0)
    ax.set_xlim(0.0, x[-1])
    ax.set_xlabel("w dt")
    ax.set_ylabel("|R(i w dt)| (energy grows where > 1)")
    ax.set_title(
        "Undamped oscillator: amplification per step\n"
        "Euler > 1 for every dt; Midpoint/Heun 1 + (w dt)^4 / 8: slowly unstable"
    )
    ax.legend(fontsize=7)
    return fig


def spring_stability(rows, theory: dict | None = None):
    """Largest dt with bounded energy over 1000 periods against w = sqrt(ks/m):
    measured points and the theory lines dt = x_limit / w. rows: records of
    `stability.measured`."""
    fig, (ax,) = _figure(width=6.5)
    methods = list(dict.fromkeys(r["method"] for r in rows))
    style = _style(methods)
    ws = sorted({r["w"] for r in rows})
    line = [min(ws) / 2, max(ws) * 2]
    for m in methods:
        mine = [r for r in rows if r["method"] == m]
        x = mine[0]["predicted_w_dt"]
        ax.plot(line, [x / w for w in line], color=style[m]["color"], linewidth=1)
        pts = [(r["w"], r["measured_dt"]) for r in mine if r["measured_dt"]]
        label = f"{m} (theory w dt = {x:.3g})"
        if pts:
            ax.plot(*zip(*pts, strict=True), linestyle="none", label=label, **style[m])
        else:
            ax.plot([], [], color=style[m]["color"], label=label + ", not measured")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("w = sqrt(ks / m)")
    ax.set_ylabel("largest dt with energy bounded over 1000 periods")
    ax.set_title("One spring: measured (points) against theory (lines)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    return fig


def springs_vs_rods(data: dict):
    """Stiff springs against rods, against the springs' ks, with the rod chain as a
    horizontal line: RK4's largest stable dt, then the vector-field evaluations and
    the wall time to simulate 1 s at equal accuracy (final error under the target
    against each system's own tight reference). data: `stability.springs_vs_rods`.
    """
    fig, (a, b, c) = _figure(3, width=4.6)
    rows = data["rows"]
    rod = next(r for r in rows if r["ks"] is None)
    springs = [r for r in rows if r["ks"] is not None]
    ks = [r["ks"] for r in springs]
    a.plot(ks, [r["rk4_largest_stable_dt"] for r in springs], "o-", label="springs")
    a.plot(ks, [r["theory_dt"] for r in springs], "k:", label="2 sqrt 2 / w_max")
    a.axhline(rod["rk4_largest_stable_dt"], color="C3", label="rods (pj.Rod)")
    a.set_ylabel("RK4 largest stable dt (s)")
    a.set_title(f"{data['links']}-link chain: RK4 stability")
    costed = [r for r in springs if r["cost"]]
    for ax, key, label in (
        (b, "evaluations", "vector-field evaluations for 1 s"),
        (c, "wall_s", "wall time for 1 s (s)"),
    ):
        ax.plot(
            [r["ks"] for r in costed],
            [r["cost"][key] for r in costed],
            "o-",
            label="springs",
        )
        if rod["cost"]:
            ax.axhline(rod["cost"][key], color="C3", label="rods (pj.Rod)")
        ax.set_ylabel(label)
        ax.set_title(f"cost at final error <= {data['target_error']:g} (RK4)")
    for ax in (a, b, c):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("spring stiffness ks")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    return fig


def drift(study: dict):
    """Constraint violation max |C| against time for each Baumgarte (ks, kd), one
    panel per dt. study: `particlejax.bench.drift.study(...)`."""
    dts = study["dts"]
    fig, axes = _figure(len(dts), width=6.0)
    labels = list(
        dict.fromkeys(f"ks={r['ks']:g}, kd={r['kd']:.3g}" for r in study["rows"])
    )
    style = _style(labels)
    default = study["default"]
    for ax, dt in zip(axes, dts, strict=True):
        for r in (r for r in study["rows"] if r["dt"] == dt):
            label = f"ks={r['ks']:g}, kd={r['kd']:.3g}"
            chosen = math.isclose(r["ks"], default["ks"]) and math.isclose(
                r["kd"], default["kd"]
            )
            pts = [(t, c) for t, c in zip(r["t"], r["violation"], strict=True) if c > 0]
            if not pts:
                continue
            ax.plot(
                *zip(*pts, strict=True),
                label=label
                + (" (default)" if chosen else "")
                + ("" if r["ok"] else " (blew up)"),
                color=style[label]["color"],
                linewidth=2.2 if chosen else 1.0,
            )
        ax.set_yscale("log")
        ax.set_xlabel("t (s)")
        ax.set_ylabel("max |C| (m)")
        ax.set_title(
            f"{study['links']}-link chain, {study['solver']} dt = {dt:g}: drift"
        )
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=6, ncols=2)
    return fig
