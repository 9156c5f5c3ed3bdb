"""The baseline a user would otherwise write: an N-link chain in plain NumPy.

The same physics and the same method as `pj.scenes.chain(n)` under `pj.RK4()`:
an immovable pivot and n unit point masses joined by rods, gravity, the multiplier
system of Witkin and Baraff with Baumgarte feedback,

    (J W J^T) lam = -Jdot v - J W Q - ks C - kd Cdot,   a = W (Q + J^T lam),

with the rods' residual C = (|q_i - q_j|^2 - L^2) / (2 L) as in `pj.Rod`, the
dense Jacobian assembled by hand and `numpy.linalg.solve`, stepped by classic RK4
in a Python loop. Vectorised over links (no Python loop over particles), the way
a careful NumPy user writes it.
"""

from __future__ import annotations

import time

import numpy as np


class NumpyChain:
    """n links of `length` from an immovable pivot (particle 0), masses `mass`.

    ks, kd: Baumgarte gains (pass the scene's, `float(scene.feedback.ks)`).
    States are q, v of shape (n + 1, 2), float64.
    """

    def __init__(self, n, *, length=1.0, mass=1.0, g=9.81, ks=100.0, kd=20.0):
        self.n, self.length, self.ks, self.kd = int(n), float(length), ks, kd
        w = np.full(n + 1, 1.0 / mass)
        w[0] = 0.0  # the pivot is immovable
        self.w = np.repeat(w, 2)  # (2 (n + 1),): W's diagonal
        Q = np.zeros((n + 1, 2))
        Q[1:, 1] = -mass * g
        self.Q = Q.reshape(-1)
        self.rows = np.arange(n)

    def initial_state(self, angle=np.pi / 2):
        """Straight out at `angle` from the downward vertical, at rest."""
        direction = np.array([np.sin(angle), -np.cos(angle)])
        q = self.length * np.arange(self.n + 1)[:, None] * direction
        return q, np.zeros_like(q)

    def acceleration(self, q, v):
        """dv/dt, shape (n + 1, 2)."""
        L, k = self.length, self.rows
        d = q[1:] - q[:-1]  # (n, 2): each rod's vector, child minus parent
        u = v[1:] - v[:-1]
        C = (np.sum(d * d, axis=1) - L**2) / (2 * L)
        Cdot = np.sum(d * u, axis=1) / L
        jdotv = np.sum(u * u, axis=1) / L
        J = np.zeros((self.n, self.n + 1, 2))
        J[k, k + 1] = d / L
        J[k, k] = -d / L
        J = J.reshape(self.n, -1)
        A = (J * self.w) @ J.T
        b = -jdotv - J @ (self.w * self.Q) - self.ks * C - self.kd * Cdot
        lam = np.linalg.solve(A, b)
        return (self.w * (self.Q + J.T @ lam)).reshape(q.shape)

    def step(self, q, v, dt):
        """One classic RK4 step of (q, v)."""
        a1 = self.acceleration(q, v)
        q2, v2 = q + 0.5 * dt * v, v + 0.5 * dt * a1
        a2 = self.acceleration(q2, v2)
        q3, v3 = q + 0.5 * dt * v2, v + 0.5 * dt * a2
        a3 = self.acceleration(q3, v3)
        q4, v4 = q + dt * v3, v + dt * a3
        a4 = self.acceleration(q4, v4)
        q = q + dt / 6 * (v + 2 * v2 + 2 * v3 + v4)
        v = v + dt / 6 * (a1 + 2 * a2 + 2 * a3 + a4)
        return q, v

    def simulate(self, q, v, dt, steps):
        """(q, v) after `steps` RK4 steps of dt."""
        for _ in range(steps):
            q, v = self.step(q, v, dt)
        return q, v


def time_per_step(n=8, dt=1e-3, steps=1000, repeats=3, *, ks=100.0, kd=20.0):
    """(median seconds per step, final q (n + 1, 2)) of the NumPy chain."""
    chain = NumpyChain(n, ks=ks, kd=kd)
    q0, v0 = chain.initial_state()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        q, _ = chain.simulate(q0, v0, dt, steps)
        times.append((time.perf_counter() - start) / steps)
    return float(np.median(times)), q
