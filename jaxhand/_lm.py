"""A batched, bounded Levenberg-Marquardt core for hand problems.

Hand fits share a structure: a few *shared* parameters per element (a wrist pose, or
none) and independent *blocks* (one per finger) that meet only through them. The normal
equations are then an arrow: ``[[A, B], [B^T, D]]`` with ``D`` block-diagonal, solved by
the Schur complement on the shared part, so a step costs a 6x6 and five 4x4/5x5
factorisations instead of one 30x30. Small systems are factorised unrolled (elementwise
over the batch: no per-element LAPACK call).

Per element, independently (``jax.vmap`` over the batch; a ``while_loop``, so the
program is compiled once whatever the iteration count):

* Marquardt damping ``H + mu diag(H)``, a step accepted if it lowers the cost, ``mu``
  divided by 3 on success, multiplied by 8 on failure;
* bounds on the block parameters by projection with an active set (a parameter at a
  bound whose gradient points outwards is frozen for the step): limits hold by
  construction;
* shared parameters move through a ``retract`` (a rotation stays a rotation);
* it stops when converged (a step lowered the cost by less than ``ftol`` of it, or the
  free gradient is orthogonal to the residual to ``gtol``), or after ``max_steps``; the
  result code says which.
"""

from __future__ import annotations

from typing import Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp

# result codes of every jaxhand solver (as optimistix: an integer per element)
SUCCESS, MAX_STEPS, UNREACHABLE, INVALID_INPUT = 0, 1, 2, 3


def cholesky_rows(A):
    """Unrolled Cholesky factor of an SPD matrix given as nested lists ``A[i][j]`` of
    equal-shape arrays; returns the lower factor as nested lists (``None`` above)."""
    n = len(A)
    L = [[None] * n for _ in range(n)]
    for i in range(n):
        for j in range(i + 1):
            acc = A[i][j]
            for k in range(j):
                acc = acc - L[i][k] * L[j][k]
            L[i][j] = jnp.sqrt(jnp.maximum(acc, 1e-30)) if i == j else acc / L[j][j]
    return L


def cholesky_solve_rows(L, b):
    """Solve ``L L^T x = b`` (``cholesky_rows``' factor), ``b`` a list of arrays."""
    n = len(b)
    y = []
    for i in range(n):
        acc = b[i]
        for k in range(i):
            acc = acc - L[i][k] * y[k]
        y.append(acc / L[i][i])
    x = [None] * n
    for i in reversed(range(n)):
        acc = y[i]
        for k in range(i + 1, n):
            acc = acc - L[k][i] * x[k]
        x[i] = acc / L[i][i]
    return x


def chol_solve_rows(A, b):
    """Unrolled Cholesky solve on nested lists of equal-shape arrays: ``A[i][j]``, ``b[i]``."""
    return cholesky_solve_rows(cholesky_rows(A), b)


def _mtm(a, b):
    """``a^T b`` over the second-to-last axis, ``(..., m, p), (..., m, q) -> (..., p, q)``."""
    return jnp.einsum("...mp,...mq->...pq", a, b)


def _mv(a, v):
    """``a^T v``: ``(..., m, p), (..., m) -> (..., p)``."""
    return jnp.einsum("...mp,...m->...p", a, v)


def _matvec(a, v):
    """``a v``: ``(..., p, q), (..., q) -> (..., p)``."""
    return jnp.einsum("...pq,...q->...p", a, v)


def _rows(M):
    return [[M[..., i, j] for j in range(M.shape[-1])] for i in range(M.shape[-2])]


def _solve_spd(M, B):
    """``M (n, n)`` SPD, ``B (n, k)`` -> ``M^-1 B``, unrolled (one factorisation; no
    per-element LAPACK call)."""
    L = cholesky_rows(_rows(M))
    cols = [cholesky_solve_rows(L, [B[i, j] for i in range(B.shape[0])]) for j in range(B.shape[1])]
    return jnp.stack([jnp.stack(c) for c in cols], -1)


class ArrowProblem(NamedTuple):
    """A least-squares problem of shared parameters and independent blocks, one element.

    Blocks come in groups of identical structure (the four fingers are one group of 4
    blocks of 5 joints, the thumb a group of 1 block of 4), so each group is traced once
    and mapped over its members.

    ``shared_residual(s, ds, data) -> (m0,)``: rows that depend on the shared parameters
    only (``ds`` the shared increment, evaluated at 0 for the Jacobian; ``m0`` may be 0).
    ``block_residual(group, s, ds, x, block_data) -> (m_g,)``: rows of one block
    (``x (n_g,)``; ``block_data`` the block's slice of ``data["blocks"][group]``, whose
    leaves carry the group's member axis first: mapped, never indexed by a tracer).
    ``retract(s, ds) -> s``: the shared parameters moved by an increment of size
    ``n_shared`` (``lambda s, ds: s + ds`` for a vector).
    ``groups``: ``((count, size), ...)`` of the block groups.
    """

    shared_residual: Callable
    block_residual: Callable
    retract: Callable
    n_shared: int
    groups: tuple


class LMSolution(NamedTuple):
    """Per element: ``shared``, ``blocks`` (a tuple, per group ``(N, count, size)``),
    ``cost`` (half the sum of squares), ``iterations`` (accepted steps), ``result`` (0
    converged, 1 max steps), ``gradient_cosine`` (largest cosine between the residual and
    a free Jacobian column: 0 at a stationary point)."""

    shared: jax.Array
    blocks: tuple
    cost: jax.Array
    iterations: jax.Array
    result: jax.Array
    gradient_cosine: jax.Array


def _group_residuals(prob, g, s, ds, x, data):
    """Residuals ``(count, m_g)`` of every block of group ``g``."""
    return jax.vmap(lambda xm, dm: prob.block_residual(g, s, ds, xm, dm))(x, data["blocks"][g])


def _terms(prob: ArrowProblem, s, blocks, data):
    """Residuals and Jacobians at ``(s, blocks)`` for one element."""
    zero = jnp.zeros((prob.n_shared,), s.dtype)
    r0 = prob.shared_residual(s, zero, data)
    J0 = jax.jacfwd(lambda ds: prob.shared_residual(s, ds, data))(zero)
    out = []
    for g, x in enumerate(blocks):
        def one(xm, dm, g=g):
            fk = lambda ds, xx: prob.block_residual(g, s, ds, xx, dm)  # noqa: E731
            return (fk(zero, xm),) + tuple(jax.jacfwd(fk, argnums=(0, 1))(zero, xm))

        out.append(jax.vmap(one)(x, data["blocks"][g]))  # (count, m), (count, m, p), (count, m, n)
    return r0, J0, out


def _cost(prob: ArrowProblem, s, blocks, data):
    zero = jnp.zeros((prob.n_shared,), s.dtype)
    total = 0.5 * jnp.sum(prob.shared_residual(s, zero, data) ** 2)
    for g, x in enumerate(blocks):
        total = total + 0.5 * jnp.sum(_group_residuals(prob, g, s, zero, x, data) ** 2)
    return total


def _normal_equations(prob, s, blocks, data, lower, upper):
    """Gradient and arrow blocks (per group, leading axis ``count``) with free masks."""
    r0, J0, terms = _terms(prob, s, blocks, data)
    g_s = _mv(J0, r0)
    A = _mtm(J0, J0)
    col2_s = jnp.sum(J0 ** 2, 0)
    r2 = jnp.sum(r0 ** 2)
    parts = []
    for (rk, Js, Jx), x, lo, hi in zip(terms, blocks, lower, upper):
        g_s = g_s + jnp.sum(_mv(Js, rk), 0)
        A = A + jnp.sum(_mtm(Js, Js), 0)
        g_k = _mv(Jx, rk)
        active = ((x <= lo) & (g_k > 0)) | ((x >= hi) & (g_k < 0))
        free = (~active).astype(x.dtype)
        parts.append((g_k, _mtm(Js, Jx), _mtm(Jx, Jx), free, jnp.sum(Jx ** 2, 1)))
        col2_s = col2_s + jnp.sum(Js ** 2, (0, 1))
        r2 = r2 + jnp.sum(rk ** 2)
    return g_s, A, parts, col2_s, r2


def _gradient_cosine(g_s, parts, col2_s, r2):
    """Largest |J_i . r| / (|J_i| |r|) over free columns: 0 at a stationary point."""
    tiny = 1e-300 if g_s.dtype == jnp.float64 else 1e-30
    cos = jnp.max(jnp.abs(g_s) / jnp.sqrt(col2_s * r2 + tiny))
    for g_k, _B, _D, free, col2 in parts:
        cos = jnp.maximum(cos, jnp.max(jnp.abs(g_k) * free / jnp.sqrt(col2 * r2 + tiny)))
    return cos


def _step(g_s, A, parts, mu):
    """The damped Schur-complement step ``(ds, [dx_g])``."""
    dtype = g_s.dtype
    p = g_s.shape[0]
    eps = jnp.asarray(1e-12 if dtype == jnp.float64 else 1e-7, dtype)
    S = A + jnp.diag(mu * (jnp.diagonal(A) + eps))
    rhs = g_s
    ys = []
    for g_k, B, D, free, _c in parts:
        n = g_k.shape[-1]
        eye = jnp.eye(n, dtype=dtype)
        Dd = (D * free[:, :, None] * free[:, None, :]
              + eye[None] * (free * mu * (jnp.diagonal(D, axis1=-2, axis2=-1) + eps) + (1 - free))[:, None, :])
        Bf = B * free[:, None, :]
        rhs_k = jnp.concatenate([jnp.swapaxes(Bf, -1, -2), (g_k * free)[..., None]], -1)  # (count, n, p + 1)
        sol = jax.vmap(_solve_spd)(Dd, rhs_k)
        Y, y = sol[..., :p], sol[..., p]
        S = S - jnp.sum(_mtm(jnp.swapaxes(Bf, -1, -2), Y), 0)
        rhs = rhs - jnp.sum(_matvec(Bf, y), 0)
        ys.append((Y, y, free))
    if p:
        ds = -_solve_spd(0.5 * (S + S.T), rhs[:, None])[:, 0]
    else:
        ds = jnp.zeros((0,), dtype)
    dx = [-(y + _matvec(Y, ds[None])) * free for Y, y, free in ys]
    return ds, dx


def solve_arrow(prob: ArrowProblem, s0, blocks0: Sequence, data, lower: Sequence, upper: Sequence, *,
                max_steps: int = 30, ftol: float | None = None, gtol: float | None = None) -> LMSolution:
    """Solve a batch of arrow problems: ``s0 (N, ...)``, ``blocks0[g] (N, count_g, n_g)``,
    ``data`` a pytree of ``(N, ...)`` leaves; ``lower[g]``, ``upper[g]``
    ``(count_g, n_g)`` bounds shared by the batch (the starts must lie within them).
    Returns an ``LMSolution``."""
    dtype = jnp.result_type(s0)
    f32 = dtype == jnp.float32
    # a step that lowers the cost by less than ftol of it ends the run (fits of real data
    # creep on by tiny decrements long after the answer is settled); gtol: stationarity
    ftol = (1e-5 if f32 else 1e-9) if ftol is None else ftol
    gtol = (1e-4 if f32 else 1e-7) if gtol is None else gtol
    lower = [jnp.asarray(x, dtype) for x in lower]
    upper = [jnp.asarray(x, dtype) for x in upper]

    def one(s, blocks, d):
        cost0 = _cost(prob, s, blocks, d)

        def cond(st):
            return (~st[5]) & (st[4] < max_steps)

        def body(st):
            s, blocks, mu, cost, it, done, n_acc, _cos = st
            g_s, A, parts, c2, r2 = _normal_equations(prob, s, blocks, d, lower, upper)
            cosine = _gradient_cosine(g_s, parts, c2, r2)
            ds, dx = _step(g_s, A, parts, mu)
            s_try = prob.retract(s, ds)
            b_try = tuple(jnp.clip(x + dxk, lo, hi) for x, dxk, lo, hi in zip(blocks, dx, lower, upper))
            cost_try = _cost(prob, s_try, b_try, d)
            accept = jnp.isfinite(cost_try) & (cost_try < cost)
            small = accept & (cost - cost_try <= ftol * cost)
            s = jnp.where(accept, s_try, s)
            blocks = tuple(jnp.where(accept, a, b) for a, b in zip(b_try, blocks))
            mu = jnp.where(accept, jnp.maximum(mu / 3.0, 1e-12), mu * 8.0)
            cost = jnp.where(accept, cost_try, cost)
            done = small | (cosine <= gtol) | (mu > 1e10)
            return s, blocks, mu, cost, it + 1, done, n_acc + accept.astype(jnp.int32), cosine

        st0 = (s, tuple(blocks), jnp.asarray(1e-3, dtype), cost0, jnp.asarray(0, jnp.int32),
               jnp.asarray(False), jnp.asarray(0, jnp.int32), jnp.asarray(jnp.inf, dtype))
        s, blocks, mu, cost, it, done, n_acc, cosine = jax.lax.while_loop(cond, body, st0)
        # the cosine is the last iterate's before its step: a converged run's is small
        ok = done & ((cosine <= 1e3 * gtol) | (cost <= 0))
        return s, blocks, cost, n_acc, jnp.where(ok, SUCCESS, MAX_STEPS).astype(jnp.int32), cosine

    s, blocks, cost, iters, result, cosine = jax.vmap(one)(s0, tuple(blocks0), data)
    return LMSolution(s, blocks, cost, iters, result, cosine)


def cayley(w):
    """The rotation ``(I - [w/2]x)^-1 (I + [w/2]x)`` of ``w (3,)``: smooth everywhere
    (no singularity at 0, unlike the exponential's usual formula), first-order equal to
    ``exp([w]x)``, so a fine retraction for rotation increments."""
    a = 0.5 * w
    K = jnp.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]], dtype=w.dtype)
    return jnp.eye(3, dtype=w.dtype) + (2.0 / (1.0 + jnp.sum(a * a))) * (K + K @ K)
