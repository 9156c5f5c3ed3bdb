"""The README's driven picture: Kapitza's pendulum on both sides of its threshold
(a W)^2 = 2 g L, and the rod's pull on the bob. Run: python docs/driven/kapitza.py"""

import math
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

import particlejax as pj  # noqa: E402

a, L, g = 0.05, 1.0, 9.81
fig, (top, pull) = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
for factor in (1.3, 0.75):
    W = factor * math.sqrt(2 * g * L) / a
    scene, s0 = pj.scenes.kapitza(amplitude=a, frequency=W, length=L, angle=0.1)
    traj = pj.simulate(scene, s0, 4.0, 5e-4, save_multipliers=True)
    pivot = jnp.stack([jnp.zeros_like(traj.t), a * jnp.cos(W * traj.t)], axis=-1)
    r = traj.q[:, 0] - pivot
    label = f"(a W)^2 = {factor**2:.2f} x 2 g L"
    top.plot(traj.t, jnp.degrees(jnp.arctan2(r[:, 0], r[:, 1])), label=label)
    pull.plot(traj.t, traj.multipliers[0][:, 0], lw=0.4, label=label)
top.set_ylabel("angle from upright (deg)")
top.legend(loc="lower left")
pull.set_ylabel("rod pull (N)")
pull.set_xlabel("t (s)")
fig.suptitle("Kapitza's pendulum: pj.OnCircle with center(t), save_multipliers=True")
fig.tight_layout()
fig.savefig(Path(__file__).with_name("kapitza.png"), dpi=90)
