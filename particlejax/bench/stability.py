"""Where explicit methods fail: theory, measurement, and stiff springs against rods.

(a) amplification: |R(i x)|, x = w dt, of each method on the undamped oscillator
    y' = i w y, from its Butcher tableau: R(z) = 1 + z b^T (I - z A)^-1 1.
(b) measured: one spring (w = sqrt(ks/m)), the largest dt whose energy stays
    bounded (max E / E0 <= ENERGY_FACTOR) over 1000 periods, against the same
    criterion applied to R.
(c) a chain of stiff springs against the same chain of rods: RK4's largest stable
    dt, and the cost of 1 s at equal accuracy.
"""

from __future__ import annotations

import math
import time

import diffrax
import jax
import jax.numpy as jnp
import numpy as np

import particlejax as pj

from .methods import METHODS, Method, evaluations, rollout
from .problems import tight_reference

PERIODS = 1000
ENERGY_FACTOR = 100.0  # "bounded": energy never above 100 x its start
STRETCH = 0.01  # x100 in energy is x10 in amplitude: still 0.1 < rest length 1

EXPLICIT = ["Euler", "SemiImplicitEuler", "Midpoint", "Heun", "RK4", "Tsit5", "Dopri8"]
# The large-step integrators on the unconstrained oscillator: RATTLE is velocity
# Verlet and FastProjection symplectic Euler (both: trace 2 - x^2, det 1, as
# SemiImplicitEuler's map); LinearlyImplicitEuler is backward Euler, R = 1/(1 - z).
LARGE_STEPS = ["RATTLE", "FastProjection", "LinearlyImplicitEuler"]
_AS_SEMI_IMPLICIT = ("RATTLE", "FastProjection")


# -- (a) theory ---------------------------------------------------------------------


def _tableau_matrices(tableau):
    s = len(tableau.c) + 1
    A = np.zeros((s, s))
    for i, row in enumerate(tableau.a_lower, start=1):
        A[i, : len(row)] = row
    diag = getattr(tableau, "a_diagonal", None)
    if diag is not None:
        A[np.diag_indices(s)] = diag
    return A, np.asarray(tableau.b_sol, float)


def stability_function(name: str, z):
    """R(z) of a Runge-Kutta method (complex array in, complex array out)."""
    z = np.asarray(z, complex)
    if name == "Euler":
        return 1 + z
    if name == "LinearlyImplicitEuler":
        return 1 / (1 - z)
    solver = METHODS[name].make() if name in METHODS else getattr(diffrax, name)()
    A, b = _tableau_matrices(solver.tableau)
    eye, ones = np.eye(A.shape[0]), np.ones(A.shape[0])
    flat = z.reshape(-1)
    out = np.array([1 + zk * b @ np.linalg.solve(eye - zk * A, ones) for zk in flat])
    return out.reshape(z.shape)


def _sie_matrix(x):
    """One SemiImplicitEuler step of q' = v, v' = -q in units where w = 1, dt = x:
    q1 = q0 + x v0, v1 = v0 - x q1. Shape (..., 2, 2)."""
    x = np.asarray(x, float)
    one = np.ones_like(x)
    return np.stack([np.stack([one, x], -1), np.stack([-x, 1 - x**2], -1)], -2).astype(
        float
    )


def amplification(name: str, x) -> np.ndarray:
    """|R(i x)| for x = w dt, shape of x; for SemiImplicitEuler the spectral radius
    of its step matrix (1 for x <= 2: it is symplectic)."""
    x = np.asarray(x, float)
    if name == "SemiImplicitEuler" or name in _AS_SEMI_IMPLICIT:
        return np.max(np.abs(np.linalg.eigvals(_sie_matrix(x))), axis=-1)
    return np.abs(stability_function(name, 1j * x))


def _rk_polynomial(name: str) -> np.ndarray:
    """Coefficients of R(z) = 1 + sum_k z^(k+1) b^T A^k 1 of an explicit method,
    lowest degree first."""
    if name == "Euler":
        return np.array([1.0, 1.0])
    A, b = _tableau_matrices(METHODS[name].make().tableau)
    coeffs, u = [1.0], np.ones(A.shape[0])
    for _ in range(A.shape[0]):
        coeffs.append(b @ u)
        u = A @ u
    return np.array(coeffs)


def stability_limit(name: str) -> float:
    """The imaginary-axis limit: the largest x with |R(i y)| <= 1 for all
    0 < y <= x; 0 when |R(i y)| > 1 for small y (the method is slowly unstable
    there, however small dt), inf for an A-stable method."""
    if name == "SemiImplicitEuler" or name in _AS_SEMI_IMPLICIT:
        return 2.0  # trace of the step matrix 2 - x^2 leaves [-2, 2] at x = 2
    if name not in EXPLICIT:
        return math.inf
    r = np.polynomial.Polynomial(
        _rk_polynomial(name) * (1j) ** np.arange(len(_rk_polynomial(name)))
    )
    # |R(i y)|^2 - 1 as a real polynomial in y; its coefficients come from floats,
    # so those the order conditions make zero are round-off: drop them.
    p = (r * np.polynomial.Polynomial(np.conj(r.coef))).coef.real
    p[0] -= 1.0
    p[np.abs(p) < 1e-12] = 0.0
    nonzero = np.flatnonzero(p)
    if nonzero.size == 0 or p[nonzero[0]] > 0:
        return 0.0
    roots = np.polynomial.Polynomial(p).roots()
    real = roots[(np.abs(roots.imag) < 1e-9) & (roots.real > 1e-6)].real
    return float(real.min()) if real.size else math.inf


def predicted_limit(name: str, periods=PERIODS, factor=ENERGY_FACTOR) -> float:
    """The largest x = w dt at which the linear recurrence keeps the energy under
    `factor` times its start over `periods` periods: the theory line of (b).

    For a Runge-Kutta method the energy, |y|^2 with y = q - i v / w, is multiplied
    by |R(i x)|^2 each step exactly; SemiImplicitEuler's map is iterated."""
    xs = np.geomspace(1e-5, 8.0, 4001)
    if name == "SemiImplicitEuler":
        ok = _sie_bounded(xs, periods, factor)
    else:
        steps = np.ceil(periods * 2 * np.pi / xs)
        growth = steps * 2 * np.log(np.maximum(amplification(name, xs), 1e-300))
        ok = growth <= np.log(factor)
    return (
        0.0 if not ok[0] else float(xs[np.argmin(ok) - 1] if not ok.all() else xs[-1])
    )


def _sie_bounded(xs, periods, factor):
    """For each x: does the SemiImplicitEuler map keep q^2 + v^2 (w = 1) under
    `factor` over `periods` periods, from q = 1, v = 0? Shape of xs."""
    M = _sie_matrix(xs)
    steps = np.ceil(periods * 2 * np.pi / xs).astype(int)
    y = np.zeros((xs.size, 2))
    y[:, 0] = 1.0
    ok = np.ones(xs.size, bool)
    # Only x > 1 can fail (spectral radius 1 below 2, and the orbit's distortion
    # is mild below 1); iterate those, each for its own number of steps.
    live = xs > 1.0
    for k in range(int(steps[live].max(initial=0))):
        active = live & (k < steps) & ok
        if not active.any():
            break
        y[active] = np.einsum("xij,xj->xi", M[active], y[active])
        ok &= ~(active & (np.sum(y * y, axis=-1) > factor))
    return ok


def theory(names=EXPLICIT + ["Kvaerno5"] + LARGE_STEPS) -> dict:
    """|R(i x)| on x in [0, 4] for the chart, the imaginary-axis limits, and the
    predicted bounded-energy limit of (b)."""
    x = np.linspace(0.0, 4.0, 801)
    return {
        "x": x.tolist(),
        "amplification": {n: amplification(n, x).tolist() for n in names},
        "limit": {n: stability_limit(n) for n in names},
        "bounded_1000_periods": {n: predicted_limit(n) for n in EXPLICIT},
    }


# -- (b) one spring, measured ---------------------------------------------------------


MAX_STEPS = 1 << 18  # one value for every run, so a method compiles once


def _spring_bounded(ks, x, method, saves=201):
    scene, s0 = pj.scenes.spring(ks=ks, stretch=STRETCH)
    w = math.sqrt(ks)
    t1 = PERIODS * 2 * math.pi / w
    ts = np.linspace(0.0, t1, saves)
    q, v, _, ok = rollout(scene, s0, t1, ts, method, dt=x / w, max_steps=MAX_STEPS)
    if not bool(ok):
        return False
    e = np.asarray(pj.energy(scene, pj.Trajectory(jnp.asarray(ts), q, v)))
    return bool(np.all(np.isfinite(e)) and e.max() <= ENERGY_FACTOR * e[0])


def measured_limit(name, ks, *, iterations=10, max_steps=MAX_STEPS):
    """The largest bounded w dt of `name` on one spring, by bisection in log x
    around the predicted limit; None when a run would exceed max_steps."""
    guess = predicted_limit(name)
    lo, hi = 0.5 * guess, 1.5 * guess
    if PERIODS * 2 * math.pi / lo > max_steps:
        return None
    method = METHODS[name]
    if not _spring_bounded(ks, lo, method) or _spring_bounded(ks, hi, method):
        raise RuntimeError(f"{name}: the limit is not within [{lo:.3g}, {hi:.3g}]")
    for _ in range(iterations):
        mid = math.sqrt(lo * hi)
        lo, hi = (mid, hi) if _spring_bounded(ks, mid, method) else (lo, mid)
    return lo


def measured(ks_values, names=EXPLICIT, log=print) -> list[dict]:
    rows = []
    for name in names:
        predicted = predicted_limit(name)
        for ks in ks_values:
            x = measured_limit(name, ks)
            w = math.sqrt(ks)
            rows.append(
                {
                    "method": name,
                    "ks": ks,
                    "w": w,
                    "predicted_w_dt": predicted,
                    "measured_w_dt": x,
                    "measured_dt": None if x is None else x / w,
                }
            )
            shown = "not measured (too many steps)" if x is None else f"{x:.4f}"
            log(
                f"  spring ks {ks:8.0e} {name:18s} w dt: {shown} "
                f"(theory {predicted:.4f})"
            )
    return rows


KVAERNO5_FIXED = Method("Kvaerno5", diffrax.Kvaerno5, False, None, False, 5)


def implicit_spring(ks=1e4, xs=(10.0, 100.0, 1000.0)) -> list[dict]:
    """Kvaerno5 at fixed steps far past every explicit limit: max E / E0 over 1000
    periods (it is A-stable, so it damps the oscillation rather than blow up)."""
    scene, s0 = pj.scenes.spring(ks=ks, stretch=STRETCH)
    w = math.sqrt(ks)
    rows = []
    for x in xs:
        # Save on steps, never between them: an implicit method's dense output
        # across a step of w dt = 100 is no state of the oscillator. So: a whole
        # number of steps per saved interval, at least 1000 periods in all.
        steps = 200 * math.ceil(PERIODS * 2 * math.pi / x / 200)
        t1 = steps * x / w
        ts = np.linspace(0.0, t1, 201)
        q, v, _, ok = rollout(
            scene, s0, t1, ts, KVAERNO5_FIXED, dt=x / w, max_steps=MAX_STEPS
        )
        e = np.asarray(pj.energy(scene, pj.Trajectory(jnp.asarray(ts), q, v)))
        rows.append(
            {
                "method": "Kvaerno5",
                "w_dt": x,
                "ok": bool(ok),
                "max_energy_ratio": float(e.max() / e[0]),
                "final_energy_ratio": float(e[-1] / e[0]),
            }
        )
    return rows


# -- (c) stiff springs against rods -------------------------------------------------


def spring_chain(links=8, ks=1e6, length=1.0, g=9.81, mass=1.0):
    """`pj.scenes.chain` with its rods replaced by springs of stiffness ks (kd = 0)."""
    rods, s0 = pj.scenes.chain(links, length=length, g=g, mass=mass)
    springs = pj.Springs(jnp.arange(links), jnp.arange(1, links + 1), length, ks)
    scene = pj.Scene(rods.mass, [pj.Gravity([0.0, -g]), springs])
    return scene, s0


def chain_highest_frequency(links, ks, mass=1.0):
    """w_max of a fixed-free chain of equal springs and masses (linearised about
    the straight chain): 2 sqrt(ks/m) sin(pi N / (2N + 1))."""
    return 2 * math.sqrt(ks / mass) * math.sin(math.pi * links / (2 * links + 1))


def _stable(scene, s0, dt, t1, method, e_scale):
    ts = np.linspace(0.0, t1, 65)
    if t1 / dt > MAX_STEPS - 8:
        raise RuntimeError(f"dt = {dt:.3g} needs more than {MAX_STEPS} steps")
    q, v, _, ok = rollout(scene, s0, t1, ts, method, dt=dt, max_steps=MAX_STEPS)
    if not bool(ok):
        return False
    e = np.asarray(pj.energy(scene, pj.Trajectory(jnp.asarray(ts), q, v)))
    return bool(np.all(np.isfinite(e)) and np.max(np.abs(e - e[0])) <= e_scale)


def largest_stable_dt(scene, s0, t1=1.0, method="RK4", start=0.25, iterations=8):
    """Halve dt from `start` until a 1 s run stays bounded (energy within one
    E_scale = sum m g depth of its start), then bisect in log dt."""
    m = METHODS[method]
    masses = np.asarray(scene.mass)
    depth = np.abs(np.asarray(s0.q)[:, 0])  # released horizontally: drop <= x
    e_scale = float(np.sum(np.where(np.isfinite(masses), masses, 0.0) * 9.81 * depth))
    hi = start
    lo = hi
    while not _stable(scene, s0, lo, t1, m, e_scale):
        hi, lo = lo, lo / 2
        if lo < 1e-7:
            return 0.0
    if lo == hi:
        return lo
    for _ in range(iterations):
        mid = math.sqrt(lo * hi)
        lo, hi = (mid, hi) if _stable(scene, s0, mid, t1, m, e_scale) else (lo, mid)
    return lo


def cost_at_accuracy(scene, s0, dt_start, target, *, t1=1.0, method="RK4", repeats=3):
    """Halve dt from `dt_start` until the final error against a Dopri8 reference
    (rtol 1e-11) is under `target`: that run's dt, evaluations and wall time."""
    ref = tight_reference(scene, s0, t1, rtol=1e-11)[-1]
    m = METHODS[method]
    ts = np.linspace(0.0, t1, 65)
    dt = dt_start
    while t1 / dt < MAX_STEPS - 64:
        steps = math.ceil(t1 / dt)
        # A whole number of steps per saved interval keeps the grid on steps.
        steps = 64 * math.ceil(steps / 64)
        dt = t1 / steps
        fn = lambda dt=dt: rollout(scene, s0, t1, ts, m, dt=dt, max_steps=MAX_STEPS)
        q, _, n, ok = jax.block_until_ready(fn())
        if bool(ok):
            err = float(np.max(np.abs(np.asarray(q)[-1] - ref)))
            if err <= target:
                times = []
                for _ in range(repeats):
                    start = time.perf_counter()
                    jax.block_until_ready(fn())
                    times.append(time.perf_counter() - start)
                return {
                    "dt": dt,
                    "error": err,
                    "evaluations": evaluations(m, int(n)),
                    "wall_s": float(np.median(times)),
                }
        dt = dt / 2
    return None


def springs_vs_rods(ks_values, *, links=8, target=1e-3, log=print) -> dict:
    rows = []
    rods, s0 = pj.scenes.chain(links)
    for label, scene, ks in [("rods", rods, None)] + [
        (f"springs ks={ks:.0e}", spring_chain(links, ks)[0], ks) for ks in ks_values
    ]:
        dt = largest_stable_dt(scene, s0)
        cost = cost_at_accuracy(scene, s0, dt, target)
        row = {
            "system": label,
            "ks": ks,
            "rk4_largest_stable_dt": dt,
            "theory_dt": None
            if ks is None
            else 2 * math.sqrt(2) / chain_highest_frequency(links, ks),
            "cost": cost,
        }
        rows.append(row)
        log(
            f"  {label:20s} RK4 largest stable dt {dt:.3e}"
            + ("" if ks is None else f" (theory {row['theory_dt']:.3e})")
            + (
                ""
                if cost is None
                else f"; error <= {target:g} at dt {cost['dt']:.2e}: "
                f"{cost['evaluations']} evals, {1e3 * cost['wall_s']:.1f} ms"
            )
        )
    return {"links": links, "target_error": target, "rows": rows}
