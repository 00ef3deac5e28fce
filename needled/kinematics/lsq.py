"""Gauss-Newton for the small settling fits (a needle through two guides: three passive
joints, six residuals), on a forward-difference Jacobian as scipy's ``least_squares`` takes
it: a few hundred microseconds a fit where least_squares' trust region took ~3 ms for the
same one. Written here rather than imported: scipy.optimize is 0.6 s of a process's start,
and the simulator, whose start every test with a daemon waits for, needs only this of it."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

Vec = NDArray[np.float64]

# Converged when a step is below this (rad or m: a tenth of a nanometre; the settling fits'
# steps fall 6e-3, 3e-7, 2e-11, then round-off at 1e-12).
STEP_TOL = 1e-10
ITERATIONS = 12
FD_STEP = float(np.sqrt(np.finfo(float).eps))


def gauss_newton(
    residual: Callable[[Vec], Vec],
    x0: Vec,
    lo: Vec | float = -np.inf,
    hi: Vec | float = np.inf,
    iterations: int = ITERATIONS,
) -> Vec | None:
    """The least-squares minimum of ``residual`` from ``x0`` if it lies strictly inside
    ``lo``-``hi`` and Gauss-Newton reaches it in ``iterations``; None otherwise (the
    caller's bounded or trust-region solver then decides: an active limit, or a start far
    from the minimum, is its case, not this one's)."""
    x = np.array(x0, dtype=np.float64)
    jac = np.empty((0, 0))
    for _ in range(iterations):
        r = residual(x)
        if jac.shape != (r.size, x.size):
            jac = np.empty((r.size, x.size))
        for k in range(x.size):
            h = FD_STEP * max(1.0, abs(float(x[k])))
            xh = x.copy()
            xh[k] += h
            jac[:, k] = (residual(xh) - r) / h
        step = np.linalg.lstsq(jac, -r, rcond=None)[0]
        x = x + step
        if np.any(x <= lo) or np.any(x >= hi) or not np.all(np.isfinite(x)):
            return None
        if float(np.linalg.norm(step)) <= STEP_TOL:
            return x
    return None
