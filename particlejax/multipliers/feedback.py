"""Baumgarte feedback and the right-hand side of the multiplier system,

b = -Jdot v - J W Q - ks C - kd Cdot.

For a driven block (C(t, q)) `jac.jdotv` and `jac.Cdot` hold the total time
derivatives (with the mixed and dt-dt terms), so the same b makes
d2C/dt2 = -ks C - kd Cdot hold for it too.
"""

from __future__ import annotations

import equinox as eqx
from jaxtyping import Array, Float

from .. import _checks
from .jacobian import Jacobian


class Baumgarte(eqx.Module):
    """Baumgarte feedback: the terms -ks C - kd Cdot of the multiplier system pull
    numerical drift back to C = 0.

    ks: stiffness (1/time^2) >= 0, shape (). kd: damping (1/time) >= 0, shape ().
    Defaults: ks = 1000, kd = 2 sqrt(ks), critically damped with a time constant
    1/sqrt(ks) ~ 0.03 s, chosen by the drift study of `particlejax.bench` (an
    8-link chain, RK4, 100 s; figures in README, "Drift and the Baumgarte
    defaults"): the least drift at dt = 1e-3 and 1e-2 of the gains tried. Stiffer
    gains do worse and blow up at dt = 1e-2: the feedback's own rate sqrt(ks) must
    stay well inside the step's stability limit, sqrt(ks) dt <~ 0.3.
    """

    ks: Float[Array, ""]
    kd: Float[Array, ""]

    def __init__(self, ks=1000.0, kd=2 * 1000.0**0.5):
        self.ks = _checks.as_float("Baumgarte.ks", ks, ndim=0)
        self.kd = _checks.as_float("Baumgarte.kd", kd, ndim=0)
        _checks.check_nonnegative("Baumgarte.ks", self.ks)
        _checks.check_nonnegative("Baumgarte.kd", self.kd)


def rhs(jac: Jacobian, w, Q, feedback: Baumgarte) -> Float[Array, " m"]:
    """b = -Jdot v - J W Q - ks C - kd Cdot, shape (m,).

    w: inverse masses, shape (n,); Q: applied forces, shape (n, d).
    """
    return (
        -jac.jdotv
        - jac.mv(w[:, None] * Q)
        - feedback.ks * jac.C
        - feedback.kd * jac.Cdot
    )
