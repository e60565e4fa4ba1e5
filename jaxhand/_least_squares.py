"""``least_squares``: a dense nonlinear least-squares fit on jaxhand's one LM core.

For fits with a few tens of parameters and many residual rows (a hand's 19 link lengths
from 10,000 frames of markers, with glove sensor gains 60-80 parameters): the problem is
``_lm.solve_arrow``'s with every parameter shared and no blocks, so its damping,
acceptance and stopping are those of ``solve_ik`` and ``solve_keypoints``. Each step
takes the Jacobian forward-mode (one JVP per parameter, vectorised: few parameters, many
rows) and solves the damped normal equations by one Cholesky of ``n x n``; each trial
point is evaluated with its Jacobian, which the next step uses if the point is kept (one
copy of the model in the compiled program).

Why not optimistix's LM, which the calibration used before: its program (linearise,
transpose, materialise ``J^T J`` through lineax inside its loop) took 1.5-2.5 s to trace
and compile for the 10,000-frame calibration on 2 cores; this one, the same fit to
3e-13 relative, 0.6-0.8 s (docs/benchmarks.md).
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from ._lm import DAMPING, INVALID_INPUT, ArrowProblem, Damping, solve_arrow


class LeastSquaresSolution(NamedTuple):
    """``value (n,)``; ``result`` (int32, ``RESULT_NAMES``: 0 converged, 1 out of steps,
    3 invalid input); ``steps`` (accepted steps); ``cost`` (half the sum of squares at ``value``);
    ``gradient_cosine`` (the largest cosine between the residual and a Jacobian column at
    the last step: 0 at a stationary point); with ``jacobian=True``, ``residuals (m,)``
    and ``jacobian (m, n)`` at ``value`` (else ``None``)."""

    value: Float[Array, " n"]
    result: Int[Array, ""]
    steps: Int[Array, ""]
    cost: Float[Array, ""]
    gradient_cosine: Float[Array, ""]
    residuals: Float[Array, " m"] | None = None
    jacobian: Float[Array, "m n"] | None = None


def least_squares(residuals: Callable, x0: Float[Array, " n"], args=None, *, max_steps: int = 100,
                  ftol: float | None = None, gtol: float | None = None, damping: Damping = DAMPING,
                  jacobian: bool = False, groups: tuple[int, ...] | None = None) -> LeastSquaresSolution:
    """Minimise ``0.5 |residuals(x, args)|^2`` over ``x (n,)`` from ``x0`` by
    Levenberg-Marquardt (Marquardt damping ``J^T J + mu diag(J^T J)``; a step is kept if
    it lowers the cost).

    ``residuals(x, args) -> (m,)``, traceable; ``args`` any pytree of arrays. It stops when
    a kept step lowers the cost by less than ``ftol`` of it, when the residual is
    orthogonal to every Jacobian column to ``gtol`` (a cosine), when the damping reaches
    its ceiling (no descent left), or after ``max_steps`` (``None``: 1e-9 / 1e-7 in
    float64, 1e-5 / 1e-4 in float32, ``solve_arrow``'s). Runs inside ``jax.jit`` (one
    ``while_loop``: compiled once, whatever the step count); unbounded; ``x0``'s dtype
    is the fit's. ``jacobian=True`` also returns the residuals and their Jacobian at the
    answer (a covariance's), from the same program. ``result`` is 3 (invalid input) where
    the cost at ``x0`` is not finite. ``groups``: sizes of consecutive blocks of ``x``
    (summing to ``n``) whose Jacobian columns are taken apart, one forward-mode pass per
    block: the same Jacobian, cheaper where a block reaches only part of the model
    (a calibration's marker frame: its rotation's tangents then skip the lengths' model).

    ``residuals`` and ``args`` are closed over by the loop, so call it inside a jitted
    function that takes ``args`` as an argument (as ``fitting.calibrate_geometry`` does):
    called eagerly it works, but compiles again on every call, with ``args`` as
    constants."""
    x0 = jnp.asarray(x0)
    if x0.ndim != 1:
        raise ValueError(f"least_squares: x0 must be a vector (n,), got shape {x0.shape}")
    n = x0.shape[0]
    if groups is not None and (sum(groups) != n or min(groups, default=0) < 1):
        raise ValueError(f"least_squares: groups must be positive block sizes summing to len(x0) = {n}, got "
                         f"{tuple(groups)}")
    # solve_arrow sees a batch of one, last; the arguments stay as they are, closed over.
    # Each trial point is evaluated with its Jacobian (ArrowProblem.evaluate): one copy of
    # the model in the program, and the Jacobian at the answer comes out of the loop

    def evaluate(s, _data):
        x = s[:, 0]
        if groups is None:
            # the residuals as jacfwd's aux: one copy of the model in the traced program
            J, r = jax.jacfwd(lambda y: (residuals(y, args),) * 2, has_aux=True)(x)
        else:
            cols, start = [], 0
            for size in groups:
                part = slice(start, start + size)
                Jg, r = jax.jacfwd(lambda y: (residuals(x.at[part].set(y), args),) * 2, has_aux=True)(x[part])
                cols.append(Jg)
                start += size
            J = jnp.concatenate(cols, 1)
        aux = (r[:, None], J[..., None]) if jacobian else ()
        return (0.5 * (r @ r))[None], (J.T @ r)[:, None], (J.T @ J)[..., None], aux

    prob = ArrowProblem(None, None, lambda s, ds: s + ds, n, (), evaluate=evaluate)
    sol = solve_arrow(prob, x0[None], (), (), (), (), max_steps=max_steps, ftol=ftol, gtol=gtol, damping=damping)
    # a start whose cost is not finite: no step is ever kept, and the answer is no answer
    result = jnp.where(jnp.isfinite(sol.cost[0]), sol.result[0], INVALID_INPUT).astype(jnp.int32)
    out = LeastSquaresSolution(sol.shared[0], result, sol.iterations[0], sol.cost[0], sol.gradient_cosine[0])
    if jacobian:
        r, J = sol.aux
        out = out._replace(residuals=r[0], jacobian=J[0])
    return out
