"""Fitting scene parameters to observed motion through rollouts.

    params(scene) -> leaves  --(log / scale)-->  u  --method-->  u'  --> fitted scene

`fit` rolls the scene out from the initial state(s), compares the simulated
positions with the observed ones at the observed frames, and moves the selected
leaves by Levenberg-Marquardt (on the residuals and their Jacobian) or by an optax
optimizer (L-BFGS by default, on the loss and its gradient), with derivatives in
forward or reverse mode. The loss is the mean squared position error,

    L = mean over frames f and particles i of |q_sim[f, i] - q_obs[f, i]|^2,

over the entries of `observed.q` that are finite (NaN marks a particle the tracker
lost in a frame). With `shooting=K` the horizon is split into K segments, each
started from its own state, and a continuity penalty ties the end of one segment to
the start of the next (multiple shooting): on chaotic scenes the gradient of one long
rollout grows like exp(lyapunov * T) and descent stalls, while K short ones stay
well conditioned.

One step is one compiled function at module level (`_methods._step` for optax,
`_methods.lm_step` for Levenberg-Marquardt): the guess, the data and the scene's
arrays are its traced arguments and only the structure (shapes, frames, options,
the optimizer object) is its key, so a second fit of the same structure compiles
nothing. The loop around it runs in Python, one call a step, so that it can stop
when converged (rtol on the loss, gtol on the gradient) and show progress.

The pieces, one module each: `_problem` (the unknowns, the frames, the loss as
residuals), `_methods` (L-BFGS and Levenberg-Marquardt steps, forward- and
reverse-mode derivatives, and the rule that picks them), `_api` (`fit` itself and
`FitResult`), `_demo` (`particlejax fit`).
"""

from ._api import FitResult, fit
from ._demo import main
from ._problem import _frames  # noqa: F401 (the tests read the frame rule)

__all__ = ["FitResult", "fit", "main"]
