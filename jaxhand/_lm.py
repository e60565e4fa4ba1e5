"""A batched, bounded Levenberg-Marquardt core for hand problems.

Hand fits share a structure: a few *shared* parameters per element (a wrist pose, or
none) and independent *blocks* (one per finger) that meet only through them. The normal
equations are then an arrow: ``[[A, B], [B^T, D]]`` with ``D`` block-diagonal, solved by
the Schur complement on the shared part, so a step costs a 6x6 and five 4x4/5x5
factorisations instead of one 30x30. Small systems are factorised unrolled (elementwise
over the batch: no per-element LAPACK call); a problem of many shared parameters and no
blocks (``least_squares``: a calibration's 19-80) by one batched Cholesky.

Per element, independently (the batch is the last axis of every array, so the
per-element arithmetic runs as vectorised loops over the batch; a ``while_loop``, so the
program is compiled once whatever the iteration count):

* Marquardt damping ``H + mu diag(H)``, a step accepted if it lowers the cost, ``mu``
  divided by 3 on success, multiplied by 8 on failure (``DAMPING``); where the step's
  predicted decrease is below the cost's rounding (``least_squares``' mode, whose trial
  carries its gradient), accepted if it is more stationary, else the end;
* bounds on the block parameters by projection with an active set (a parameter at a
  bound whose gradient points outwards is frozen for the step): limits hold by
  construction;
* shared parameters move through a ``retract`` (a rotation stays a rotation);
* it stops when converged (a step lowered the cost by less than ``ftol`` of it, or the
  free gradient is orthogonal to the residual to ``gtol``), or after ``max_steps``; the
  result code says which.

A problem without shared parameters whose blocks meet only through soft terms (inverse
kinematics: five fingers tied by optional coupling rows) may instead be solved
block-Jacobi (``ArrowProblem.trial_costs``): every block takes its own damped step,
accepted or rejected on its own cost with the other blocks held, for a fixed number of
steps, so one finger that needs damping never holds back the others. The damping, the
active set, the step and the stationarity measure are the same code in both modes.
"""

from __future__ import annotations

from typing import Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
from jax.extend.core import jaxpr_as_fun

# result codes of every jaxhand solver (as optimistix: an integer per element)
SUCCESS, MAX_STEPS, UNREACHABLE, INVALID_INPUT = 0, 1, 2, 3


class Damping(NamedTuple):
    """Marquardt damping: ``mu`` starts at ``initial``, is divided by ``decrease`` after an
    accepted step and multiplied by ``increase`` after a rejected one, within ``[floor,
    ceiling]``; an element whose damping reaches the ceiling has no descent left (done).
    ``eps`` (``None``: 1e-12 in float64, 1e-7 in float32) keeps a zero diagonal damped."""

    initial: float = 1e-3
    decrease: float = 3.0
    increase: float = 8.0
    floor: float = 1e-12
    ceiling: float = 1e10
    eps: float | None = None


DAMPING = Damping()

# a hand's joints as the core's blocks: the thumb (a group of one chain of 4 joints) and
# index..little (a group of 4 chains of 5), in JOINT_NAMES order
HAND_GROUPS = ((1, 4), (4, 5))


def hand_blocks(x):
    """Angles ``(..., 24)`` (or bounds ``(24,)``) -> the hand's blocks ``(..., 1, 4)``,
    ``(..., 4, 5)`` (``HAND_GROUPS``)."""
    return x[..., None, :4], x[..., 4:].reshape(x.shape[:-1] + (4, 5))


def hand_angles(blocks):
    """The inverse of ``hand_blocks``: ``(..., 1, 4)``, ``(..., 4, 5)`` -> ``(..., 24)``."""
    thumb, fingers = blocks
    return jnp.concatenate([thumb[..., 0, :], fingers.reshape(fingers.shape[:-2] + (20,))], -1)


def small_sum(x, axis):
    """``jnp.sum(x, axis)`` over short axes (an int or a tuple), as unrolled adds of
    slices. XLA 0.10's CPU back end hands a reduction over a short, non-minor axis to
    YNNPACK, which runs it 10-50x slower than the elementwise loop these adds fuse into
    (measured in the keypoint solver: a third of its step time)."""
    axes = sorted((axis,) if isinstance(axis, int) else tuple(axis), reverse=True)
    for a in axes:
        a = a % x.ndim
        if x.shape[a] == 0:
            x = jnp.sum(x, a)
            continue
        parts = [jax.lax.index_in_dim(x, i, a, keepdims=False) for i in range(x.shape[a])]
        x = parts[0]
        for p in parts[1:]:
            x = x + p
    return x


def small_norm(x):
    """``|x|`` over a short last axis (a point's 3 coordinates): ``small_sum`` of the
    squares (``jnp.linalg.norm`` reduces it through YNNPACK, slower)."""
    return jnp.sqrt(small_sum(x * x, -1))


def computed_once(live, fn, *args):
    """``fn(*args)`` (a pytree of arrays) computed once, into memory; ``live`` is a traced
    bool that is true. XLA's CPU fusion copies cheap elementwise producers into every
    consumer, so an unrolled solve whose entries feed many outputs ran once per output
    element (the Schur step 36 times per element, the trial cost once per parameter); a
    conditional's branch is a computation of its own, whose results are buffers that
    every consumer reads. (``optimization_barrier`` does not stop this fusion on the CPU:
    measured.) ``fn`` is traced once (tracing the hand's chains under vmap and jvp takes
    a good part of a first call): its jaxpr is the branch."""
    closed, shapes = jax.make_jaxpr(fn, return_shape=True)(*args)
    leaves = jax.tree_util.tree_leaves(shapes)
    outs = jax.lax.cond(live, jaxpr_as_fun(closed), lambda *a: [jnp.zeros(x.shape, x.dtype) for x in leaves],
                        *jax.tree_util.tree_leaves(args))
    return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(shapes), outs)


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
    """Unrolled Cholesky solve on nested lists of equal-shape arrays: ``A[i][j]`` (only its
    lower triangle, ``j <= i``, is read: it may be given alone), ``b[i]``."""
    return cholesky_solve_rows(cholesky_rows(A), b)


def _member_gram_lower(a, b):
    """The lower triangle of ``sum_members a^T b`` per element, batch last: ``(c, p, m,
    N), (c, p, m, N) ->`` nested lists ``[i][j <= i]`` of ``(N,)``, summed over the
    members and the rows (for a symmetric product such as ``B^T D^-1 B``).

    One product and one unrolled sum per entry, kept as lists: XLA vectorises each over the
    batch, where a stacked ``(p, p, N)`` is a concatenating fusion that it emits as scalar
    code (measured: a tenth of a keypoint step). (The broadcast form, ``a[:, None] *
    b[None]`` reduced over ``m``, measured 5x slower, and XLA 0.10's CPU back end
    miscompiled it for ``a^T a`` with a unit member axis at batch 16 in float32: garbage,
    different from run to run.)"""
    return [[small_sum(a[:, i] * b[:, j], (0, 1)) for j in range(i + 1)] for i in range(a.shape[1])]


def _member_gram_vec(a, v):
    """``sum_members a^T v`` per element, batch last: ``(c, p, m, N), (c, m, N) ->`` ``p``
    arrays ``(N,)``."""
    return [small_sum(a[:, i] * v, (0, 1)) for i in range(a.shape[1])]


def _diag(M):
    """The diagonal ``(n, *N)`` of ``M (n, n, *N)`` (batch last): one strided slice of
    the flattened rows (a stack of ``n`` slices compiled as ``n`` kernels of their own:
    59 of a glove-sensor calibration's 240)."""
    n = M.shape[0]
    return M.reshape((n * n,) + M.shape[2:])[::n + 1]


def _with_diag(M, d):
    """``M (n, n, *N)`` plus ``diag(d)``, ``d (n, *N)``."""
    n = M.shape[0]
    eye = jnp.eye(n, dtype=M.dtype).reshape((n, n) + (1,) * (M.ndim - 2))
    return M + eye * d[None]


def _spd_solve_columns(M, B):
    """``M^-1 B`` per element, unrolled: ``M (n, n, *N)`` SPD, ``B (k, n, *N)`` (k
    right-hand sides) -> ``(k, n, *N)``. One factorisation; elementwise over the batch."""
    n = M.shape[0]
    L = cholesky_rows([[M[i, j] for j in range(n)] for i in range(n)])
    return jnp.stack([jnp.stack(cholesky_solve_rows(L, [b[i] for i in range(n)])) for b in B])


class ArrowProblem(NamedTuple):
    """A least-squares problem of shared parameters and independent blocks, for a batch.

    Every array the callbacks see or return carries the batch as its **last** axis
    (``N``), so that the problem's code runs as elementwise loops over the batch, which
    XLA's CPU back end vectorises (a leading batch axis leaves the small per-element axes
    innermost). Blocks come in groups of identical structure (the four fingers are one
    group of 4 blocks of 5 joints, the thumb a group of 1 block of 4).

    ``normal_equations(s, blocks, data) -> (g_s, A, [(g, B, D) per group])``: at the
    shared parameters ``s (p_s, N)`` and ``blocks[k] (count_k, n_k, N)``, the gradient
    ``J^T r`` and Gauss-Newton matrix ``J^T J`` of half the sum of squares, as the arrow's
    parts: ``g_s (n_shared, N)``, ``A (n_shared, n_shared, N)``, per group ``g (count, n,
    N)``, ``B (count, n_shared, n, N)`` (shared x block), ``D (count, n, n, N)``. The
    problem assembles them from its own (analytic) derivatives.
    ``cost(s, blocks, data) -> (N,)``: half the sum of squares.
    ``retract(s, ds) -> s``: the shared parameters moved by an increment ``ds (n_shared,
    N)`` (``lambda s, ds: s + ds`` for a vector).
    ``groups``: ``((count, size), ...)`` of the block groups.
    ``trial_costs`` (optional, block-Jacobi; ``n_shared`` 0): ``(s, blocks, trials, data) ->
    [(count, N) per group]``, each block's cost with that block alone at its trial value;
    given, ``normal_equations``' groups carry each block's current cost as a fourth part
    ``(g, B, D, cost)``, and ``cost`` is not called.
    ``evaluate`` (optional, no blocks): ``(s, data) -> (cost, g_s, A, aux)``, the cost and
    the normal equations at one point together (``aux``: a pytree, batch last, that the
    solution carries at its answer, e.g. the residuals and Jacobian); given, each trial
    point is evaluated with its derivatives, kept for the next step if accepted, and
    ``normal_equations`` and ``cost`` are not called. The program then holds one copy of
    the model (not the cost's and the derivatives'): a dense fit of 10,000 frames
    compiled in 0.5 s instead of 0.9 s. A rejected trial costs a Jacobian, not a cost.
    """

    normal_equations: Callable | None
    cost: Callable | None
    retract: Callable
    n_shared: int
    groups: tuple
    trial_costs: Callable | None = None
    evaluate: Callable | None = None


class LMSolution(NamedTuple):
    """Per element: ``shared``, ``blocks`` (a tuple, per group ``(N, count, size)``),
    ``cost`` (half the sum of squares; block-Jacobi: the sum of the blocks' costs),
    ``iterations`` (steps that changed the solution), ``result`` (0 converged, 1 max
    steps; block-Jacobi runs its fixed step count, so 1, and the caller judges the answer
    by its own tolerance), ``gradient_cosine`` (largest cosine between the residual and a free Jacobian
    column: 0 at a stationary point; the last iterate's before its step), and
    block-Jacobi only, ``block_cosine`` (per group ``(N, count)``, each block's cosine at
    the final iterate; ``None`` otherwise); with ``ArrowProblem.evaluate``, ``aux`` at
    the answer (batch first)."""

    shared: jax.Array
    blocks: tuple
    cost: jax.Array
    iterations: jax.Array
    result: jax.Array
    gradient_cosine: jax.Array
    block_cosine: tuple | None = None
    aux: object = None


def _normal_equations(prob, s, blocks, data, lower, upper):
    """The problem's arrow parts with free masks and column norms: ``(g_s, A, [(g, B, D,
    free, |J_col|^2)], block costs or None)``; a parameter at a bound whose gradient points
    outwards is not free."""
    g_s, A, groups = prob.normal_equations(s, blocks, data)
    parts, costs = [], []
    for group, x, lo, hi in zip(groups, blocks, lower, upper):
        g_k, B, D = group[:3]
        costs.append(group[3] if len(group) > 3 else None)
        active = ((x <= lo) & (g_k > 0)) | ((x >= hi) & (g_k < 0))
        parts.append((g_k, B, D, (~active).astype(x.dtype), jax.vmap(_diag)(D)))
    return g_s, A, parts, (costs if prob.trial_costs is not None else None)


def _tiny(dtype):
    return 1e-300 if dtype == jnp.float64 else 1e-30


def _block_cosines(parts, block_costs):
    """Per group ``(count, N)``: each block's largest |J_i . r| / (|J_i| |r|) over its free
    columns, ``r`` the block's own residual (``block_costs``: half its square)."""
    return [jnp.max(jnp.abs(g_k) * free / jnp.sqrt(col2 * (2.0 * c)[:, None] + _tiny(g_k.dtype)), 1)
            for (g_k, _B, _D, free, col2), c in zip(parts, block_costs)]


def _gradient_cosine(g_s, A, parts, cost):
    """Largest |J_i . r| / (|J_i| |r|) over free columns, ``(N,)``: 0 at a stationary point
    (``|J_i|^2`` is the diagonal of ``J^T J``, ``|r|^2`` twice the cost)."""
    r2 = 2.0 * cost
    cos = jnp.zeros_like(cost)
    if g_s.shape[0]:
        cos = jnp.max(jnp.abs(g_s) / jnp.sqrt(_diag(A) * r2[None] + _tiny(g_s.dtype)), 0)
    for c in _block_cosines(parts, [jnp.broadcast_to(cost, p[0].shape[:1] + cost.shape) for p in parts]):
        cos = jnp.maximum(cos, jnp.max(c, 0))
    return cos


# the evaluate mode (``least_squares``) ranks a trial by its gradient cosine, not its cost,
# where the step's predicted decrease is at most this many units of the dtype's precision
# of the cost: the cost's difference is then rounding (of the sum, and of residuals that
# cancel their data). A calibration's Gauss-Newton step at the answer changed its cost by
# +-1 unit, kept or rejected by that rounding; rejected (XLA's legacy CPU emitters,
# ``jaxhand.jit``), the fit spent 18 more steps raising the damping to its ceiling (0.35 s
# of the glove-sensor fit's 0.63 s), its answer a cosine of 5e-10 from stationarity, 1e-11 kept
FLAT_PREDICTED_EPS = 1.0

# shared parts up to this size are factorised unrolled (a wrist pose: 6); a larger one
# without blocks (a dense fit's tens of parameters, ``least_squares``) by one batched
# Cholesky: an unrolled n x n factor is n^3 / 6 operations to trace and compile (19
# lengths: 1,100; with glove sensors, 60-80 parameters: 40,000-90,000)
UNROLLED_MAX = 8


def _dense_spd_solve(M, b):
    """``M^-1 b`` per element: ``M (p, p, N)`` SPD, ``b (p, N)`` -> ``(p, N)``."""
    factor = jnp.linalg.cholesky(jnp.moveaxis(M, -1, 0))
    return jax.scipy.linalg.cho_solve((factor, True), b.T[..., None])[..., 0].T


def _step(g_s, A, parts, mu, mu_blocks, eps, live):
    """The damped Schur-complement step ``(ds (p, N), [dx_g (c, n, N)])``; ``mu (N,)`` the
    shared parameters' damping, ``mu_blocks[g] (c, N)`` each block's."""
    dtype = g_s.dtype
    p = g_s.shape[0]
    eps = jnp.asarray((1e-12 if dtype == jnp.float64 else 1e-7) if eps is None else eps, dtype)
    S = _with_diag(A, mu[None] * (_diag(A) + eps)) if p else A
    if p > UNROLLED_MAX and not parts:
        return -computed_once(live, _dense_spd_solve, S, g_s), []
    S = [[S[i, j] for j in range(i + 1)] for i in range(p)]  # lower triangle, as lists
    rhs = [g_s[i] for i in range(p)]
    ys = []
    for (g_k, B, D, free, diag_D), mu_k in zip(parts, mu_blocks):
        # per member (axis 0): frozen parameters get a unit row and column
        Dd = jax.vmap(lambda Dm, fm, dm, mm: _with_diag(Dm * fm[:, None] * fm[None], fm * mm[None] * (dm + eps) + (1 - fm)))(
            D, free, diag_D, mu_k)
        Bf = B * free[:, None]  # (c, p, n, N)
        sol = computed_once(live, jax.vmap(_spd_solve_columns), Dd, jnp.concatenate([Bf, (g_k * free)[:, None]], 1))  # (c, p + 1, n, N)
        Y, y = sol[:, :p], sol[:, p]
        if p:
            gram, gv = _member_gram_lower(Bf, Y), _member_gram_vec(Bf, y)  # over members and block parameters
            S = [[S[i][j] - gram[i][j] for j in range(i + 1)] for i in range(p)]
            rhs = [rhs[i] - gv[i] for i in range(p)]
        ys.append((Y, y, free))
    if not p:  # independent blocks
        return g_s, [-y * free for _Y, y, free in ys]
    ds = computed_once(live, lambda S, rhs: -jnp.stack(chol_solve_rows(S, rhs)), S, rhs)
    dx = [-(y + small_sum(Y * ds[None, :, None], 1)) * free for Y, y, free in ys]
    return ds, dx


def solve_arrow(prob: ArrowProblem, s0, blocks0: Sequence, data, lower: Sequence, upper: Sequence, *,
                max_steps: int = 30, ftol: float | None = None, gtol: float | None = None,
                damping: Damping = DAMPING, restart_at=None) -> LMSolution:
    """Solve a batch of arrow problems: ``s0 (N, ...)``, ``blocks0[g] (N, count_g, n_g)``,
    ``data`` a pytree of ``(N, ...)`` leaves; ``lower[g]``, ``upper[g]``
    ``(count_g, n_g)`` bounds shared by the batch (the starts must lie within them).
    Returns an ``LMSolution`` (batch first). The problem's callbacks see the batch last
    (``ArrowProblem``).

    Every element runs on its own (its damping, acceptance and stopping); the loop runs
    until every element is done or ``max_steps`` (a traced int is fine) is reached, and an
    element that is done no longer changes. Block-Jacobi (``prob.trial_costs``): every
    block of every element is damped and accepted on its own, for exactly ``max_steps``
    steps (``ftol``, ``gtol`` unused), and the solution carries each block's final
    ``block_cosine``. ``restart_at`` (a traced int; None or negative: never; the arrow steps
    only): at that step every element not done, and every one done short of convergence
    (``result_code``'s test), goes on with its damping at ``damping.initial``, as a second
    solve from where they stopped would (the point solvers' second pass)."""
    per_block = prob.trial_costs is not None
    if per_block and prob.n_shared:
        raise ValueError("block-Jacobi steps need a problem without shared parameters")
    at_trial = prob.evaluate is not None
    if at_trial and (prob.groups or per_block):
        raise ValueError("derivatives at the trial point (evaluate) need a problem without blocks")
    # one trace of the evaluation: the carry's shapes (eval_shape, before the loop) and the
    # loop body's call share it through jit's trace cache (the sensor calibration's
    # evaluation traced 0.17 s, half of its program's tracing); XLA inlines the call
    evaluate = jax.jit(prob.evaluate) if at_trial else None
    dtype = jnp.result_type(s0)
    f32 = dtype == jnp.float32
    # a step that lowers the cost by less than ftol of it ends the run (fits of real data
    # creep on by tiny decrements long after the answer is settled); gtol: stationarity
    ftol = (1e-5 if f32 else 1e-9) if ftol is None else ftol
    gtol = (1e-4 if f32 else 1e-7) if gtol is None else gtol
    last = lambda x: jnp.moveaxis(x, 0, -1)  # noqa: E731
    lower = [jnp.asarray(x, dtype)[..., None] for x in lower]
    upper = [jnp.asarray(x, dtype)[..., None] for x in upper]
    s = last(s0)
    blocks = tuple(last(b) for b in blocks0)
    d = jax.tree_util.tree_map(last, data)
    n = s.shape[-1]

    def keep(active, new, old):  # per element: the batch is the last axis
        return jnp.where(active.reshape((1,) * (new.ndim - 1) + active.shape), new, old)

    def damped(accept, mu):
        return jnp.where(accept, jnp.maximum(mu / damping.decrease, damping.floor),
                         jnp.minimum(mu * damping.increase, damping.ceiling))

    def first(x):  # the batch back in front
        return jnp.moveaxis(x, -1, 0)

    def converged(cosine, cost):
        # the cosine is the last iterate's before its step: a converged run's is small
        return (cosine <= 1e3 * gtol) | (cost <= 0)

    def result_code(done, cosine, cost):
        return jnp.where(done & converged(cosine, cost), SUCCESS, MAX_STEPS).astype(jnp.int32)

    def judged(cost, cost_try, mu, done, cosine, start=None, flat=None, cosine_try=None):
        """A trial's verdict per element, ``(take, mu, cost, done)``: kept if finite and
        lower; the damping eased or raised; done on a small decrease, stationarity or the
        damping's ceiling. ``start`` (the evaluate mode's first pass) takes the start as
        it is and judges nothing. ``flat`` (the evaluate mode: the step's predicted
        decrease is below the cost's resolution, ``FLAT_PREDICTED_EPS``) ranks the trial
        by its own gradient cosine ``cosine_try`` instead of its cost, whose difference is
        rounding there: kept if more stationary (and its cost at most ``sqrt(eps)`` above),
        else done (no further reduction is possible at this precision: MINPACK's ``info =
        6``)."""
        active = ~done
        better = cost_try < cost
        if flat is not None:  # never a cost more than sqrt(eps) of it above (1.5e-8 in float64)
            near = cost_try <= cost * (1.0 + jnp.sqrt(jnp.finfo(dtype).eps))
            better = jnp.where(flat, (cosine_try < cosine) & near, better)
        if start is not None:
            better = better | start
        accept = jnp.isfinite(cost_try) & better
        small = accept & (cost_try < cost) & (cost - cost_try <= ftol * cost)
        mu_next = keep(active, damped(accept, mu), mu)
        stop = small | (cosine <= gtol) | (mu_next >= damping.ceiling)
        if flat is not None:
            stop = stop | (flat & ~accept)
        if start is not None:
            mu_next, stop = jnp.where(start, mu, mu_next), stop & ~start
        return active & accept, mu_next, keep(active & accept, cost_try, cost), done | stop

    def cond(st):
        if per_block:  # max_steps steps, then a pass that only evaluates where they ended
            return st[4] <= max_steps
        going = jnp.any(~st[5])
        if restart_at is not None:  # an element done short of convergence goes on at the restart
            going = going | ((st[4] <= restart_at) & jnp.any(st[5] & ~converged(st[7], st[3])))
        return (st[4] < max_steps) & going

    def body(st):
        s, blocks, mu, cost, it, done, n_acc, cos_prev = st
        if restart_at is not None and not per_block:
            restart = it == restart_at
            done = done & ~(restart & ~converged(cos_prev, cost))
            mu = jnp.where(restart & ~done, jnp.asarray(damping.initial, dtype), mu)
        active = ~done
        g_s, A, parts, block_costs = _normal_equations(prob, s, blocks, d, lower, upper)
        if per_block:  # mu: per group (count, N)
            # each block's cost and stationarity here: after the last step, the answer's
            # (evaluated in the loop, not again after it: one copy of the normal equations
            # in the program, which compiles faster)
            cost = sum(jnp.sum(c, 0) for c in block_costs)
            block_cos = tuple(_block_cosines(parts, block_costs))

            def try_step(_):
                ds, dx = _step(g_s, A, parts, jnp.zeros_like(cost), mu, damping.eps, it >= 0)
                b_try = tuple(jnp.clip(x + dxk, lo, hi) for x, dxk, lo, hi in zip(blocks, dx, lower, upper))
                return b_try, tuple(jnp.isfinite(c_try) & (c_try < c_now)
                                    for c_try, c_now in zip(prob.trial_costs(s, blocks, b_try, d), block_costs))

            def evaluate_only(_):
                return blocks, tuple(jnp.zeros(c.shape, bool) for c in block_costs)

            b_try, accept = jax.lax.cond(it < max_steps, try_step, evaluate_only, None)
            moved = jnp.zeros(cost.shape, bool)
            new_blocks = []
            for a, x, x_try in zip(accept, blocks, b_try):
                new_blocks.append(jnp.where(a[:, None], x_try, x))
                moved = moved | jnp.any(a & jnp.any(x_try != x, 1), 0)
            mu = tuple(damped(a, m) for a, m in zip(accept, mu))
            return (s, tuple(new_blocks), mu, cost, it + 1, done, n_acc + moved.astype(jnp.int32), block_cos)
        cosine = _gradient_cosine(g_s, A, parts, cost)
        ds, dx = _step(g_s, A, parts, mu, [jnp.broadcast_to(mu, x.shape[:1] + mu.shape) for x in blocks], damping.eps,
                       it >= 0)
        s_try = prob.retract(s, ds)
        b_try = tuple(jnp.clip(x + dxk, lo, hi) for x, dxk, lo, hi in zip(blocks, dx, lower, upper))
        cost_try = computed_once(it >= 0, prob.cost, s_try, b_try, d)
        take, mu, cost, done = judged(cost, cost_try, mu, done, cosine)
        s = keep(take, s_try, s)
        blocks = tuple(keep(take, a, b) for a, b in zip(b_try, blocks))
        return (s, blocks, mu, cost, it + 1, done, n_acc + take.astype(jnp.int32), keep(active, cosine, cos_prev))

    def body_at_trial(st):  # ArrowProblem.evaluate: the point's derivatives are carried
        s, mu, cost, it, done, n_acc, cos_prev, (g_s, A, aux) = st
        start = it == 0  # the first pass evaluates the start itself (one evaluate in the program)
        active = ~done
        cosine = jnp.where(start, jnp.inf, _gradient_cosine(g_s, A, [], cost))
        ds, _ = _step(g_s, A, [], mu, [], damping.eps, it >= 0)
        s_try = jnp.where(start, s, prob.retract(s, ds))
        cost_try, *ev_try = evaluate(s_try, d)
        # the Gauss-Newton model's decrease for this step: -(g.ds + ds.A ds / 2)
        predicted = -jnp.sum(g_s * ds + 0.5 * ds * jnp.sum(A * ds[None], 1), 0)
        flat = ~start & (predicted <= FLAT_PREDICTED_EPS * jnp.finfo(dtype).eps * cost)
        cosine_try = _gradient_cosine(ev_try[0], ev_try[1], [], cost_try)
        take, mu, cost, done = judged(cost, cost_try, mu, done, cosine, start, flat, cosine_try)
        s = keep(take, s_try, s)
        ev = jax.tree_util.tree_map(lambda a, b: keep(take, a, b), tuple(ev_try), (g_s, A, aux))
        return (s, mu, cost, it + 1, done, n_acc + (take & ~start).astype(jnp.int32), keep(active, cosine, cos_prev), ev)

    mu0 = jnp.full((n,), damping.initial, dtype)
    cos0 = jnp.full((n,), jnp.inf, dtype)
    if at_trial:
        shapes = jax.eval_shape(evaluate, s, d)[1:]
        ev0 = jax.tree_util.tree_map(lambda x: jnp.zeros(x.shape, x.dtype), tuple(shapes))
        st0 = (s, mu0, jnp.full((n,), jnp.inf, dtype), jnp.asarray(0, jnp.int32), jnp.zeros((n,), bool),
               jnp.zeros((n,), jnp.int32), cos0, ev0)
        # max_steps steps after the start's evaluation
        s, mu, cost, it, done, n_acc, cosine, (_g, _A, aux) = jax.lax.while_loop(
            lambda st: (st[3] <= max_steps) & jnp.any(~st[4]), body_at_trial, st0)
        return LMSolution(first(s), (), cost, n_acc, result_code(done, cosine, cost), cosine,
                          aux=jax.tree_util.tree_map(first, aux))
    if per_block:  # the cost and cosines are the loop's last evaluation (its final pass)
        mu0 = tuple(jnp.full((count, n), damping.initial, dtype) for count, _size in prob.groups)
        cost0 = jnp.zeros((n,), dtype)
        cos0 = tuple(jnp.full((count, n), jnp.inf, dtype) for count, _size in prob.groups)
    else:
        cost0 = prob.cost(s, blocks, d)
    st0 = (s, blocks, mu0, cost0, jnp.asarray(0, jnp.int32), jnp.zeros((n,), bool), jnp.zeros((n,), jnp.int32), cos0)
    s, blocks, mu, cost, it, done, n_acc, cosine = jax.lax.while_loop(cond, body, st0)
    if per_block:  # cosine: each group's block cosines at the final iterate
        return LMSolution(first(s), tuple(first(b) for b in blocks), cost, n_acc,
                          jnp.full((n,), MAX_STEPS, jnp.int32), jnp.max(jnp.concatenate(cosine, 0), 0),
                          tuple(first(c) for c in cosine))
    return LMSolution(first(s), tuple(first(b) for b in blocks), cost, n_acc, result_code(done, cosine, cost), cosine)


def cayley(w):
    """The rotation ``(I - [w/2]x)^-1 (I + [w/2]x)`` of ``w (3, *N)`` (batch last), ``(3,
    3, *N)``: smooth everywhere (no singularity at 0, unlike the exponential's usual
    formula), first-order equal to ``exp([w]x)``, so a fine retraction for rotation
    increments."""
    a = 0.5 * w
    z = jnp.zeros_like(a[0])
    K = jnp.stack([jnp.stack([z, -a[2], a[1]]), jnp.stack([a[2], z, -a[0]]), jnp.stack([-a[1], a[0], z])])
    eye = jnp.eye(3, dtype=w.dtype).reshape((3, 3) + (1,) * (w.ndim - 1))
    scale = (2.0 / (1.0 + small_sum(a * a, 0)))[None, None]
    return eye + scale * (K + small_sum(K[:, :, None] * K[None], 1))
