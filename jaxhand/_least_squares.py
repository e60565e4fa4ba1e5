"""``least_squares``: a dense nonlinear least-squares fit on jaxhand's one LM core.

For fits with a few tens of parameters and many residual rows (a hand's 19 link lengths
from 10,000 frames of markers, with glove sensor gains 60-80 parameters): the problem is
``_lm.solve_arrow``'s with every parameter shared and no blocks, so its damping,
acceptance and stopping are those of ``solve_ik`` and ``solve_keypoints``. Each step
takes the Jacobian forward-mode (one JVP per parameter, vectorised: few parameters, many
rows) and solves the damped normal equations by one Cholesky of ``n x n``; each trial
point is evaluated with its Jacobian, which the next step uses if the point is kept (one
copy of the model in the compiled program). Where the Jacobian is sparse by blocks (a
calibration that fits the glove's sensors: each fingertip depends on a sixth of the
parameters), the caller may give it in row blocks with its own derivatives (``blocks``),
and ``J^T J`` is summed block by block; parameters may be held at their start by a traced
mask (``fixed``), so that a refit with some of them held reuses the fit's program.

Why not optimistix's LM, which the calibration used before: its program (linearise,
transpose, materialise ``J^T J`` through lineax inside its loop) took 1.5-2.5 s to trace
and compile for the 10,000-frame calibration on 2 cores; this one, the same fit to
3e-13 relative, 0.6-0.8 s (docs/benchmarks.md).
"""

from __future__ import annotations

from typing import Callable, Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from ._lm import DAMPING, INVALID_INPUT, ArrowProblem, Damping, solve_arrow


class LeastSquaresSolution(NamedTuple):
    """``value (n,)``; ``result`` (int32, ``RESULT_NAMES``: 0 converged, 1 out of steps,
    3 invalid input); ``steps`` (accepted steps); ``cost`` (half the sum of squares at ``value``);
    ``gradient_cosine`` (the largest cosine between the residual and a Jacobian column at
    the last step: 0 at a stationary point); with ``jacobian=True``, ``residuals (m,)``
    and ``jacobian (m, n)`` at ``value`` (else ``None``); with ``jacobian="qr"``,
    ``residuals (m,)`` and ``jacobian_r (min(m, n), n)``, the upper-triangular factor of
    ``jacobian = Q R`` (``R^T R = J^T J``: its singular values and right singular vectors
    are the Jacobian's, a covariance's, without the ``m x n`` matrix)."""

    value: Float[Array, " n"]
    result: Int[Array, ""]
    steps: Int[Array, ""]
    cost: Float[Array, ""]
    gradient_cosine: Float[Array, ""]
    residuals: Float[Array, " m"] | None = None
    jacobian: Float[Array, "m n"] | None = None
    jacobian_r: Float[Array, "k n"] | None = None


def least_squares(residuals: Callable, x0: Float[Array, " n"], args=None, *, max_steps: int = 100,
                  ftol: float | None = None, gtol: float | None = None, damping: Damping = DAMPING,
                  jacobian: bool | Literal["qr"] = False, groups: tuple[int, ...] | None = None,
                  blocks: Callable | None = None, fixed: Bool[ArrayLike, " n"] | None = None) -> LeastSquaresSolution:
    """Minimise ``0.5 |residuals(x, args)|^2`` over ``x (n,)`` from ``x0`` by
    Levenberg-Marquardt (Marquardt damping ``J^T J + mu diag(J^T J)``; a step is kept if
    it lowers the cost).

    ``residuals(x, args) -> (m,)``, traceable; ``args`` any pytree of arrays. It stops when
    a kept step lowers the cost by less than ``ftol`` of it, when the residual is
    orthogonal to every Jacobian column to ``gtol`` (a cosine), when the damping reaches
    its ceiling (no descent left), or after ``max_steps`` (``None``: 1e-9 / 1e-7 in
    float64, 1e-5 / 1e-4 in float32, ``solve_arrow``'s). Near the answer, where a step's
    predicted decrease is below the cost's rounding (one unit of the dtype's precision),
    the trial is kept if its gradient cosine is smaller and ends the run if not: the
    costs' difference there is rounding. Runs inside ``jax.jit`` (one
    ``while_loop``: compiled once, whatever the step count); unbounded; ``x0``'s dtype
    is the fit's. ``jacobian=True`` also returns the residuals and their Jacobian at the
    answer (a covariance's), from the same program; ``jacobian="qr"`` the residuals and
    the Jacobian's triangular factor ``R`` instead (``LeastSquaresSolution``), for a
    covariance of a tall Jacobian (a calibration's 150,000 x 59), its QR taken on the
    host (a callback: ``R`` has no derivatives). ``result`` is 3
    (invalid input) where the cost at ``x0`` is not finite. ``groups``: sizes of consecutive blocks of ``x``
    (summing to ``n``) whose Jacobian columns are taken apart, one forward-mode pass per
    block: the same Jacobian, cheaper where a block reaches only part of the model
    (a calibration's marker frame: its rotation's tangents then skip the lengths' model).

    ``blocks``: the residuals and their Jacobian in row blocks, for a Jacobian that is
    sparse by blocks (a calibration's fingers: each fingertip depends on its own lengths
    and sensors). ``blocks(x, args) -> [(r_b, J_b, rows_b, cols_b), ...]``: ``rows_b`` and
    ``cols_b`` static NumPy integer arrays, ``r_b (*rows_b.shape)`` the residuals
    ``residuals(x, args)[rows_b]`` and ``J_b (*rows_b.shape, len(cols_b))`` their
    derivatives with respect to ``x[cols_b]`` (every other column of those rows zero). The
    blocks' rows partition ``range(m)``. Given, ``residuals`` is not evaluated by the
    solver: each step assembles ``J^T J`` block by block (``m_b k_b^2`` products instead of
    ``m n^2``) from derivatives the caller computes its own way, and the dense Jacobian
    (``jacobian=True``) is formed once, at the answer; its ``R`` (``"qr"``) from each
    block's own QR on its columns, then one QR of those stacked (``m_b k_b^2`` products a
    block, no dense Jacobian), on the host too (NumPy's LAPACK: the sensor calibration's
    program compiles 0.27 s faster than with XLA's QRs).
    ``groups`` then does not apply.

    ``fixed``: a boolean ``(n,)`` mask of parameters held at their values in ``x0`` (the
    others fitted as if those columns were gone: their gradient and normal-equation rows
    are zeroed, with a unit diagonal, so their steps are exactly zero). A traced
    argument: one compiled program serves every choice (a calibration's refit with its
    undetermined parameters held is the first fit's program). ``jacobian`` (and its ``R``)
    stays the full ``(m, n)``'s.

    ``residuals`` and ``args`` are closed over by the loop, so call it inside a jitted
    function that takes ``args`` as an argument (as ``fitting.calibrate_geometry`` does):
    called eagerly it works, but compiles again on every call, with ``args`` as
    constants."""
    x0 = jnp.asarray(x0)
    if x0.ndim != 1:
        raise ValueError(f"least_squares: x0 must be a vector (n,), got shape {x0.shape}")
    n = x0.shape[0]
    if isinstance(jacobian, str) and jacobian == "qr":
        factor, jacobian = True, True  # the Jacobian's R, not the Jacobian
    elif isinstance(jacobian, (bool, np.bool_)):
        factor, jacobian = False, bool(jacobian)
    else:
        raise ValueError(f"least_squares: jacobian must be True, False or 'qr', got {jacobian!r}")
    if groups is not None and (sum(groups) != n or min(groups, default=0) < 1):
        raise ValueError(f"least_squares: groups must be positive block sizes summing to len(x0) = {n}, got "
                         f"{tuple(groups)}")
    if blocks is not None and groups is not None:
        raise ValueError("least_squares: groups= and blocks= are two ways of taking the Jacobian: give one")
    # solve_arrow sees a batch of one, last; the arguments stay as they are, closed over.
    # Each trial point is evaluated with its Jacobian (ArrowProblem.evaluate): one copy of
    # the model in the program, and the Jacobian at the answer comes out of the loop

    layout = []
    if fixed is not None:
        fixed = jnp.asarray(fixed)
        if fixed.shape != (n,) or fixed.dtype != bool:
            raise ValueError(f"least_squares: fixed must be a boolean mask of shape ({n},), got {fixed.shape} "
                             f"{fixed.dtype}")
        free = ~fixed

    def evaluate(s, data):
        cost, g, A, aux = normal_equations(s, data)
        if fixed is None:
            return cost, g, A, aux
        # held parameters: no gradient, no coupling, a unit diagonal (a zero step, exactly)
        both = (free[:, None] & free[None, :])[..., None]
        held_diagonal = jnp.diag(fixed.astype(A.dtype))[..., None]
        return cost, jnp.where(free[:, None], g, 0.0), jnp.where(both, A, held_diagonal), aux

    def normal_equations(s, _data):
        x = s[:, 0]
        if blocks is not None:
            parts = _check_blocks(blocks(x, args), n)
            layout[:] = [(rows, cols) for _r, _J, rows, cols in parts]  # static: the answer's dense layout
            return _evaluate_blocks(parts, n, jacobian)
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
    if not jacobian:
        return out
    if blocks is not None:  # the blocks at the answer: the dense residuals, and the Jacobian or its R
        parts = jax.tree_util.tree_map(lambda a: a[0], sol.aux)
        r, J = _dense_from_blocks(parts, layout, n, with_jacobian=not factor)
        if factor:
            return out._replace(residuals=r, jacobian_r=_r_from_blocks(parts, layout, n))
        return out._replace(residuals=r, jacobian=J)
    r, J = sol.aux
    if factor:  # the dense Jacobian as one block: its QR on the host too
        whole = [(np.arange(r.shape[1]), np.arange(n))]
        return out._replace(residuals=r[0], jacobian_r=_r_from_blocks([(r[0], J[0])], whole, n))
    return out._replace(residuals=r[0], jacobian=J[0])


def _check_blocks(parts, n):
    """``blocks``' answer as ``[(r_b, J_b, rows, cols)]`` with NumPy ``rows`` and ``cols``,
    or a ``ValueError`` naming what does not fit (checked at trace time: static)."""
    out, seen = [], []
    for k, (r_b, J_b, rows, cols) in enumerate(parts):
        rows, cols = np.asarray(rows), np.asarray(cols)
        if not (np.issubdtype(rows.dtype, np.integer) and np.issubdtype(cols.dtype, np.integer) and cols.ndim == 1):
            raise ValueError(f"least_squares: block {k}'s rows and cols must be static integer arrays (cols a vector)")
        if r_b.shape != rows.shape or J_b.shape != rows.shape + cols.shape:
            raise ValueError(f"least_squares: block {k}: r_b {r_b.shape} and J_b {J_b.shape} must have the shapes of "
                             f"rows {rows.shape} and rows + cols {rows.shape + cols.shape}")
        if cols.size and (cols.min() < 0 or cols.max() >= n or len(np.unique(cols)) != cols.size):
            raise ValueError(f"least_squares: block {k}'s cols must be distinct indices of x (0..{n - 1})")
        out.append((r_b, J_b, rows, cols))
        seen.append(rows.ravel())
    seen = np.concatenate(seen) if seen else np.zeros(0, int)
    if not np.array_equal(np.sort(seen), np.arange(seen.size)):
        raise ValueError("least_squares: the blocks' rows must partition the residuals' rows 0..m-1 (each row in "
                         "exactly one block)")
    return out


def _evaluate_blocks(parts, n, jacobian):
    """``ArrowProblem.evaluate``'s answer from checked row blocks: the cost, ``J^T r`` and
    ``J^T J`` summed block by block (batch of one, last); the blocks' residuals and
    Jacobians as ``aux`` where the answer's dense Jacobian is asked for."""
    dtype = jnp.result_type(*(r_b for r_b, *_ in parts))
    cost = jnp.zeros((), dtype)
    g_at, g_val, A_at, A_val = [], [], [], []
    for r_b, J_b, _rows, cols in parts:
        r_flat = r_b.reshape(-1)
        cost = cost + 0.5 * (r_flat @ r_flat)
        if cols.size:
            J_flat = J_b.reshape(-1, cols.size)
            g_at.append(cols)
            g_val.append(J_flat.T @ r_flat)
            A_at.append((cols[:, None] * n + cols[None]).ravel())
            A_val.append((J_flat.T @ J_flat).ravel())
    # every block's sums in one scatter-add each, not two scatters a block (each compiled
    # as kernels of their own). XLA's CPU scatter adds the updates in order, so an entry
    # two blocks share is summed as one add per block would; a backend that combines
    # duplicate indices in another order differs in rounding only
    g, A = jnp.zeros((n,), dtype), jnp.zeros((n * n,), dtype)
    if g_at:
        g = g.at[np.concatenate(g_at)].add(jnp.concatenate(g_val))
        A = A.at[np.concatenate(A_at)].add(jnp.concatenate(A_val))
    A = A.reshape(n, n)
    aux = tuple((r_b[..., None], J_b[..., None]) for r_b, J_b, _rows, _cols in parts) if jacobian else ()
    return cost[None], g[:, None], A[..., None], aux


def _dense_from_blocks(parts, layout, n, with_jacobian=True):
    """``(r (m,), J (m, n))`` with each block's ``(r_b, J_b)`` at its rows and columns
    (``J`` None unless ``with_jacobian``).

    Runs of blocks of one shape whose rows interleave along one axis (a calibration's
    fingers: rows ``15 i + 3 f + c``) are stacked on that axis, so that the rows come out
    in order without an index per row in the program; any other layout is put in order by
    one row gather."""
    pieces = []  # (rows, r, J), in block order: a run stacked along its rows, or each block as it is
    k = 0
    while k < len(parts):
        shape = layout[k][0].shape
        run = k + 1
        while run < len(parts) and layout[run][0].shape == shape:
            run += 1
        rows = np.stack([layout[b][0] for b in range(k, run)])
        dense = [(parts[b][0], _dense_block(*parts[b], layout[b][1], n)[1] if with_jacobian else None)
                 for b in range(k, run)]
        for axis in range(len(shape) + 1):
            flat = np.moveaxis(rows, 0, axis).reshape(-1)
            if flat.size and np.array_equal(flat, flat[0] + np.arange(flat.size)):
                r = jnp.moveaxis(jnp.stack([d[0] for d in dense]), 0, axis).reshape(-1)
                J = jnp.moveaxis(jnp.stack([d[1] for d in dense]), 0, axis).reshape(-1, n) if with_jacobian else None
                pieces.append((flat, r, J))
                break
        else:
            pieces += [(layout[b][0].reshape(-1), d[0].reshape(-1), d[1].reshape(-1, n) if with_jacobian else None)
                       for b, d in zip(range(k, run), dense)]
        k = run
    r = jnp.concatenate([p[1] for p in pieces])
    J = jnp.concatenate([p[2] for p in pieces]) if with_jacobian else None
    order = np.argsort(np.concatenate([p[0] for p in pieces]), kind="stable")
    if np.array_equal(order, np.arange(order.size)):
        return r, J
    order = order.astype(np.int32)
    return r[order], (J[order] if with_jacobian else None)


def _r_from_blocks(parts, layout, n):
    """``R (min(m, n), n)``, upper triangular, with ``R^T R = J^T J`` for the Jacobian
    the blocks ``(r_b, J_b)`` make (``_dense_from_blocks``'): each block's QR on its own
    columns, then one QR of their ``R_b`` stacked on all ``n`` (a tall-skinny QR, exact in
    exact arithmetic: ``J^T J = sum_b J_b^T J_b = sum_b R_b^T R_b``), on the host
    (``_stacked_blocks_r``, NumPy's LAPACK) through a callback. The glove-sensor
    calibration's dense Jacobian (150,000 x 59, 70 MB) took 70 ms of its program to
    assemble and 0.13 s to QR on the host; these QRs take 26 ms, and in the program (XLA's
    own) 37 ms and 0.27 s of its 1.3 s compile. Not differentiable (a covariance's factor
    at the answer)."""
    m = sum(rows.size for rows, _cols in layout)
    dtype = jnp.result_type(*(r_b for r_b, _J_b in parts))
    flats, colsets = [], []
    for (_r_b, J_b), (rows, cols) in zip(parts, layout):
        if rows.size and cols.size:
            flats.append(J_b.reshape(-1, cols.size))
            colsets.append(cols)
    out = jax.ShapeDtypeStruct((min(m, n), n), dtype)
    return jax.pure_callback(lambda *Js: _stacked_blocks_r(Js, colsets, n, m).astype(dtype), out, *flats,
                             vmap_method="sequential")


def _stacked_blocks_r(Js, colsets, n, m):
    """``_r_from_blocks``' factor from the blocks' Jacobians ``Js[b] (m_b, len(colsets[b]))``,
    NumPy arrays."""
    stacked = [np.zeros((0, n))]
    for J, cols in zip(Js, colsets):
        J = np.asarray(J, np.float64)
        R_b = np.linalg.qr(J, mode="r") if J.shape[0] > cols.size else J
        on_all = np.zeros((R_b.shape[0], n))
        on_all[:, cols] = R_b
        stacked.append(on_all)
    R = np.linalg.qr(np.concatenate(stacked), mode="r")  # (min(rows of S, n), n)
    # the dense Jacobian's shape: zero rows where the blocks' factors have fewer (a column no block reaches)
    return np.concatenate([R, np.zeros((min(m, n) - R.shape[0], n))]) if R.shape[0] < min(m, n) else R


def _dense_block(r_b, J_b, cols, n):
    """A block's residuals and its Jacobian rows on all ``n`` columns."""
    return r_b, jnp.zeros(J_b.shape[:-1] + (n,), J_b.dtype).at[..., cols].set(J_b, unique_indices=True)
