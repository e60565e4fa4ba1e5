"""A small adapter over jaxopt's box-constrained L-BFGS-B (jaxopt is unmaintained upstream:
the least-squares fits use jaxhand's LM core or optimistix; this is the one thing jaxopt
adds)."""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np


class BoundedResult(NamedTuple):
    x: np.ndarray
    value: float
    iterations: int
    converged: bool
    at_bound: np.ndarray  # (p,) bool


def minimize_bounded(fun, x0, lower, upper, maxiter: int = 500, tol: float = 1e-10) -> BoundedResult:
    """Minimise a JAX scalar function within ``lower <= x <= upper`` (jaxopt.LBFGSB)."""
    import jaxopt

    x0 = jnp.clip(jnp.asarray(x0), jnp.asarray(lower), jnp.asarray(upper))
    solver = jaxopt.LBFGSB(fun=fun, maxiter=maxiter, tol=tol)
    res = solver.run(x0, bounds=(jnp.asarray(lower), jnp.asarray(upper)))
    x = np.asarray(res.params)
    lo, hi = np.asarray(lower), np.asarray(upper)
    span = np.maximum(hi - lo, 1e-12)
    at = (np.abs(x - lo) < 1e-9 * span) | (np.abs(x - hi) < 1e-9 * span)
    it = int(res.state.iter_num)
    return BoundedResult(x, float(fun(res.params)), it, bool(it < maxiter), at)
