"""Batched, bounded, damped least-squares IK: ``solve_ik``.

Per hand, minimise
``sum_f w_f^2 |p_f(q) - t_f|^2 (+ rotation terms for pose targets)
 + lambda^2 |q - q_prior|^2 + mu^2 |C q - o|^2``
over the active joint ranges. Structure used for speed: the five fingers are separate
problems (4 or 5 unknowns each) tied only by the inter-finger coupling terms, which are
handled block-Jacobi (other fingers held at the current iterate). Both modes are problems
of jaxhand's one Levenberg-Marquardt core (``_lm.solve_arrow``, block-Jacobi: the same
damping, active set for joints at a limit, unrolled Cholesky step and stationarity
measure as the keypoint and marker solvers): each iteration is a damped step per finger,
accepted or rejected per finger, limits held by construction (projection, never clamping
afterwards); a fixed number of iterations, all elementwise over the batch, so one slow
element never holds up the others. Positions bring analytic Jacobians, batch last;
poses forward-mode ones per finger. A finger off target whose gradient is orthogonal to
its residual (``STATIONARY_COSINE``) is stationary: the element is then unreachable, in
both modes alike. A closed-form seed (the planar chain under the coupling ratio, or
analytic IK for poses) starts it close.

Derivatives of the solution with respect to targets, geometry, prior and weights come
from the implicit function theorem at the optimum (``jax.custom_jvp``), free joints only.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Real

from ._compile import jit
from ._couplings import CouplingTable, coupling_table
from ._fk import (_finger_effective, _finger_frames, _in_wrist_frame, _may_mirror, _mirror_vector, _thumb_frames,
                  side_sign)
from ._geometry import HandGeometry, check_geometry
from ._limits import JointLimits, joint_limits, resting_prior
from ._markers import _finger_point_columns, _joint_velocities
from ._bucket import bucket_size, pad_rows
from ._lm import INVALID_INPUT, MAX_STEPS, SUCCESS, UNREACHABLE, ArrowProblem, Damping, solve_arrow
from ._names import FINGER_SLICES, FINGERS, joint_index
from ._trig import sincos, wrap_angle
from ._validate import any_traced, as_float_array, check_angles, check_positions

RESULT_NAMES = {SUCCESS: "converged", MAX_STEPS: "max_steps_reached", UNREACHABLE: "unreachable",
                INVALID_INPUT: "invalid_input"}
_SL = [FINGER_SLICES[f] for f in FINGERS]
_N = [s.stop - s.start for s in _SL]


class IKResult(NamedTuple):
    """Per-element outcome of ``solve_ik``.

    Attributes:
        q: ``(*, 24)`` radians, inside the limits (NaN for an invalid element).
        converged: ``(*,)`` every targeted finger within ``tol_mm``.
        result: ``(*,)`` int code: 0 converged, 1 max steps reached, 2 unreachable
            (a target beyond the finger's reach, or stationary but off target: ``q`` is
            the nearest reachable posture), 3 invalid input (no finite target at all).
        iterations: ``(*,)`` iterations that changed the solution.
        residual_mm: ``(*, 5)`` fingertip distance to the target, millimetres (NaN for
            a finger whose target is missing).
    """

    q: jax.Array
    converged: jax.Array
    result: jax.Array
    iterations: jax.Array
    residual_mm: jax.Array


# --- per-finger kinematics (single hand; vmapped) -------------------------------------

def _finger_world(f, L, B, qf, side):
    """Tip pose of finger ``f`` in the wrist frame, ``(R (3, 3), p (3,))``, from the joint
    angles ``qf`` of that finger alone: the one closed form of the chains
    (``_fk._thumb_frames`` / ``_finger_frames``, then the base and mirror)."""
    s, c = sincos(jnp.stack(_finger_effective(f, [qf[i] for i in range(qf.shape[-1])])))
    frames = (_thumb_frames if f == 0 else _finger_frames)(L, [s[i] for i in range(s.shape[0])],
                                                            [c[i] for i in range(c.shape[0])])
    R, p = _in_wrist_frame(B, *frames[-1], side)
    return jnp.stack([jnp.stack(row) for row in R]), jnp.stack(p)


def _lengths(geo, f):
    thumb_l, finger_l, _ = geo
    return thumb_l if f == 0 else finger_l[f - 1]


def _rot_residual(R, Rt):
    """Rotation error as a 3-vector (radians for small errors): vee(Rt^T R - R^T Rt) / 2."""
    E = Rt.T @ R
    return 0.5 * jnp.stack([E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]])


def _finger_residual(f, geo, qf, target, rot_target, side, w, w_rot, pose_mode):
    B = geo[2][f]
    R, p = _finger_world(f, _lengths(geo, f), B, qf, side)
    r = w * (p - target)
    if pose_mode:
        r = jnp.concatenate([r, w_rot * _rot_residual(R, rot_target)])
    return r


# --- the solver ---------------------------------------------------------------------

def _coupling_rows(table: CouplingTable | None, dtype, xp=jnp):
    if table is None or len(table) == 0:
        return xp.zeros((1, 24), dtype), xp.zeros((1,), dtype)
    C = np.zeros((len(table), 24))
    off = np.zeros(len(table))
    for i, r in enumerate(table):
        C[i, joint_index(r.dependent)] += 1.0
        C[i, joint_index(r.independent)] -= r.ratio
        off[i] = r.offset
    return xp.asarray(C, dtype), xp.asarray(off, dtype)


def _hand_cost(q, geo, targets, rot_targets, weights, prior, prior_weight, rot_weight, C, c_off, c_weight, side, pose_mode):
    """Total cost of one hand (used for the implicit derivative)."""
    total = prior_weight**2 * jnp.sum((q - prior) ** 2)
    res_c = C @ q - c_off
    total = total + c_weight**2 * jnp.sum(res_c**2)
    for f in range(5):
        r = _finger_residual(f, geo, q[_SL[f]], targets[f], rot_targets[f], side, weights[f], rot_weight * weights[f], pose_mode)
        total = total + jnp.sum(r**2)
    return 0.5 * total


# --- position mode's kinematics, batch last ("structure of arrays") -------------------
# Two groups of identical chains: the thumb (1 chain, 4 joints) and index..little (4 chains,
# 5 joints). Every quantity is an (F, N) array, F the chains of the group, N the batch.

_GROUPS = ((0, (0,), 4), (1, (1, 2, 3, 4), 5))  # (kind, fingers, joints per chain)


def _col(x):
    return x[:, None]


def _tip_and_jacobian_group(kind, L, B, rows, side):
    """Fingertip positions (3 x (F, N)) and Jacobian (3 x nj x (F, N)) in the wrist frame,
    from the one closed form of the chains and its joint axes (``_markers``: the tip is
    the point at the origin of the last DH frame).

    L: (F, n_links); B: (F, 4, 4); rows: joint angles, nj arrays (F, N).
    """
    nj = len(rows)
    lengths = [_col(L[:, k]) for k in range(L.shape[1])]
    base = jnp.moveaxis(B, 0, -1)[..., None]  # (4, 4, F, 1): base[r, c] broadcasts over the batch
    tips, local, chain = _finger_point_columns(kind, lengths, base, rows, side, (nj - 1,))
    cols = _joint_velocities(chain, local[0], nj - 1, base, side)
    return tips[0], [[cols[j][m] for j in range(nj)] for m in range(3)]


def _group_geometry(geo, kind, fingers):
    thumb_l, finger_l, bases = geo
    L = thumb_l[None] if kind == 0 else finger_l
    return L, bases[np.asarray(fingers)]


# --- the two modes as problems of the one LM core --------------------------------------
# ``_lm.solve_arrow`` without shared parameters, block-Jacobi: the thumb (a group of one
# chain of 4 joints) and index..little (4 chains of 5), each finger damped and accepted on
# its own with the others held (they meet only in the coupling rows). Batch last.

# the prior keeps every diagonal positive, so the damping needs no regulariser of its own
IK_DAMPING = Damping(eps=1e-12)
# a finger is stationary (no descent left: the nearest reachable posture) when no free
# column of its Jacobian is within this cosine of its residual
STATIONARY_COSINE = 1e-3


def _q_rows(blocks):
    """Blocks ``(1, 4, N)``, ``(4, 5, N)`` -> ``q (24, N)`` (the thumb's joints, then the fingers')."""
    return jnp.concatenate([blocks[0].reshape((4,) + blocks[0].shape[2:]),
                            blocks[1].reshape((20,) + blocks[1].shape[2:])], 0)


def _half_squares(r, prior_term, coupling_term, pw2, cw2):
    """Half the sum of squares of a block's rows: its residual, prior and coupling terms."""
    return 0.5 * (r + pw2 * prior_term + cw2 * coupling_term)


def _positions_problem(geo, pw, C, c_off, cw, side):
    """Fingertip positions, ``w_f (p_f(q) - t_f)``, with analytic Jacobians. Data (batch
    last): targets ``(5, 3, N)``, weights ``(5, N)``, prior ``(24, N)``."""
    pw2, cw2 = pw * pw, cw * cw
    CtC = C.T @ C
    off = c_off[:, None]
    groups = []
    for kind, fingers, nj in _GROUPS:
        idx = np.array([[_SL[f].start + i for i in range(nj)] for f in fingers])  # (F, nj)
        L, B = _group_geometry(geo, kind, fingers)
        # which coupling rows each chain's cost carries: those that touch its joints
        touch = (jnp.abs(C[:, idx.ravel()]).reshape(C.shape[0], len(fingers), nj).sum(-1) > 0).astype(C.dtype).T  # (F, m)
        groups.append((kind, np.asarray(fingers), nj, idx, L, B, touch, C[:, idx]))

    def evaluate(g, rows, d):
        kind, fi, nj, idx, L, B, touch, Cg = g
        pos, w, _prior = d
        p, J = _tip_and_jacobian_group(kind, L, B, rows, side)
        wf = w[fi]
        return [wf * (p[m] - pos[fi, m]) for m in range(3)], [[wf * J[m][i] for i in range(nj)] for m in range(3)]

    def block_cost(g, r, rows, cres, d):  # (F, N); cres (F, m, N): the coupling rows seen by each chain
        kind, fi, nj, idx, L, B, touch, Cg = g
        prior = d[2]
        return _half_squares(sum(x * x for x in r), sum((rows[i] - prior[idx[:, i]]) ** 2 for i in range(nj)),
                             jnp.einsum("fm,fmn->fn", touch, cres * cres), pw2, cw2)

    def normal_equations(s, blocks, d):
        prior = d[2]
        cres = C @ _q_rows(blocks) - off  # (m, N)
        ctg = C.T @ cres  # (24, N)
        out = []
        for g, x in zip(groups, blocks):
            kind, fi, nj, idx, L, B, touch, Cg = g
            rows = [x[:, i] for i in range(nj)]
            r, J = evaluate(g, rows, d)
            grad = [sum(J[m][i] * r[m] for m in range(3)) + pw2 * (rows[i] - prior[idx[:, i]]) + cw2 * ctg[idx[:, i]]
                    for i in range(nj)]
            H = [[sum(J[m][i] * J[m][j] for m in range(3)) + cw2 * _col(CtC[idx[:, i], idx[:, j]])
                  + (pw2 if i == j else 0.0) for j in range(nj)] for i in range(nj)]
            cost = block_cost(g, r, rows, jnp.broadcast_to(cres[None], (len(fi),) + cres.shape), d)
            out.append((jnp.stack(grad, 1), jnp.zeros(x.shape[:1] + (0,) + x.shape[1:], x.dtype),
                        jnp.stack([jnp.stack(h, 1) for h in H], 1), cost))
        n = blocks[0].shape[-1]
        return jnp.zeros((0, n), C.dtype), jnp.zeros((0, 0, n), C.dtype), out

    def trial_costs(s, blocks, trials, d):
        cres = C @ _q_rows(blocks) - off
        out = []
        for g, x, xt in zip(groups, blocks, trials):
            kind, fi, nj, idx, L, B, touch, Cg = g
            rows = [xt[:, i] for i in range(nj)]
            r, _J = evaluate(g, rows, d)
            out.append(block_cost(g, r, rows, cres[None] + jnp.einsum("mfi,fin->fmn", Cg, xt - x), d))
        return out

    return ArrowProblem(normal_equations, None, None, 0, ((1, 4), (4, 5)), trial_costs)


def _poses_problem(geo, pw, rw, C, c_off, cw, side, pos, rot, w, prior):
    """Fingertip poses, ``w_f (p_f - t_f)`` and ``w_f rw vee(R_t^T R_f - R_f^T R_t) / 2``,
    Jacobians by forward-mode autodiff per finger (vmapped over a leading batch: the
    problem holds its data batch first, targets ``(N, 5, 3)``, target rotations ``(N, 5,
    3, 3)``, weights ``(N, 5)``, prior ``(N, 24)``, and takes none from the core)."""
    pw2, cw2 = pw * pw, cw * cw
    first = lambda x: jnp.moveaxis(x, -1, 0)  # noqa: E731

    def unpack(blocks, d):
        return first(_q_rows(blocks)), pos, rot, w, prior

    def residual(f, qf, t, rt, w):
        return _finger_residual(f, geo, qf, t, rt, side, w, rw * w, True)

    def finger_cost(f, q, r, prior):  # (N,)
        sl = _SL[f]
        cpl = (q @ C.T - c_off[None]) * (jnp.abs(C[:, sl]).sum(-1) > 0)[None].astype(q.dtype)
        return _half_squares(jnp.sum(r ** 2, -1), jnp.sum((q[:, sl] - prior[:, sl]) ** 2, -1), jnp.sum(cpl ** 2, -1),
                             pw2, cw2)

    def to_groups(per_finger):  # five (N, ...) -> the thumb's (1, ..., N), the fingers' (4, ..., N)
        last = [jnp.moveaxis(x, 0, -1) for x in per_finger]
        return [last[0][None], jnp.stack(last[1:])]

    def normal_equations(s, blocks, d):
        q, pos, rot, w, prior = unpack(blocks, d)
        cres = q @ C.T - c_off[None]
        gs, Hs, costs = [], [], []
        for f in range(5):
            sl, nf = _SL[f], _N[f]
            fn = lambda x, t, rt, ww, f=f: residual(f, x, t, rt, ww)  # noqa: E731
            args = (q[:, sl], pos[:, f], rot[:, f], w[:, f])
            r, J = jax.vmap(fn)(*args), jax.vmap(jax.jacfwd(fn))(*args)
            Cf = C[:, sl]
            gs.append(jnp.einsum("nmi,nm->ni", J, r) + pw2 * (q[:, sl] - prior[:, sl]) + cw2 * cres @ Cf)
            Hs.append(jnp.einsum("nmi,nmj->nij", J, J) + pw2 * jnp.eye(nf, dtype=q.dtype)[None] + cw2 * (Cf.T @ Cf)[None])
            costs.append(finger_cost(f, q, r, prior))
        out = [(g, jnp.zeros(g.shape[:1] + (0,) + g.shape[1:], q.dtype), H, c)
               for g, H, c in zip(to_groups(gs), to_groups(Hs), to_groups(costs))]
        return jnp.zeros((0, q.shape[0]), q.dtype), jnp.zeros((0, 0, q.shape[0]), q.dtype), out

    def trial_costs(s, blocks, trials, d):
        q, pos, rot, w, prior = unpack(blocks, d)
        q_trial = first(_q_rows(trials))
        costs = []
        for f in range(5):
            sl = _SL[f]
            r = jax.vmap(lambda x, t, rt, ww, f=f: residual(f, x, t, rt, ww))(q_trial[:, sl], pos[:, f], rot[:, f], w[:, f])
            costs.append(finger_cost(f, q.at[:, sl].set(q_trial[:, sl]), r, prior))
        return to_groups(costs)

    return ArrowProblem(normal_equations, None, None, 0, ((1, 4), (4, 5)), trial_costs)


def _lm(prob, data, q_init, lower, upper, iterations):
    """``iterations`` block-Jacobi LM steps from ``q_init (N, 24)``: ``(q (N, 24),
    iterations that changed it (N,), stationary fingers (N, 5))``."""
    n = q_init.shape[0]
    blocks0 = (q_init[:, None, :4], q_init[:, 4:].reshape(n, 4, 5))
    lo = [lower[None, :4], lower[4:].reshape(4, 5)]
    hi = [upper[None, :4], upper[4:].reshape(4, 5)]
    sol = solve_arrow(prob, jnp.zeros((n, 0), q_init.dtype), blocks0, data, lo, hi, max_steps=iterations,
                      damping=IK_DAMPING)
    q = jnp.concatenate([sol.blocks[0][:, 0], sol.blocks[1].reshape(n, 20)], -1)
    return q, sol.iterations, jnp.concatenate(sol.block_cosine, -1) <= STATIONARY_COSINE


# --- the closed-form seed ------------------------------------------------------------

def _planar_coupled(px, py, La, Lb, Lc, k, amax, steps=14):
    """Planar 3-link chain, third angle = k * second: reach (px, py). Any broadcastable shapes.

    Bisection on the (monotone) reach; 14 steps give ~1e-4 rad, which the LM refines.
    Returns (first, second, reach_gap): reach_gap > 0 where this coupled chain cannot
    reach the target (the closest reach is used).
    """
    r2 = px * px + py * py

    def chain(b):
        s1, c1 = sincos(b)
        s2, c2 = sincos((1 + k) * b)
        return La + Lb * c1 + Lc * c2, Lb * s1 + Lc * s2

    def bisect(_, lohi):
        lo, hi = lohi
        mid = 0.5 * (lo + hi)
        x, y = chain(mid)
        too_far = x * x + y * y > r2
        return jnp.where(too_far, mid, lo), jnp.where(too_far, hi, mid)

    shape = jnp.broadcast_shapes(r2.shape, jnp.shape(k))
    lo, hi = jax.lax.fori_loop(0, steps, bisect, (jnp.zeros(shape, r2.dtype), jnp.full(shape, amax, r2.dtype)))
    b = 0.5 * (lo + hi)
    x, y = chain(b)
    return jnp.arctan2(py, px) - jnp.arctan2(y, x), b, jnp.abs(jnp.sqrt(x * x + y * y) - jnp.sqrt(r2))


_SEED_RATIOS = (0.2, 1.2)  # tried beside the table's ratio; the best-scoring seed wins
_SEED_CMC = (0.0, 0.5, 1.0)  # CMC candidates, as fractions of its range


def _seed_from_positions(geo, targets, prior, lower, upper, side, ratios):
    """(N, 5, 3) targets -> (N, 24) seed posture in the box.

    Each finger is solved in closed form as a planar chain whose last joint follows the
    previous one by a ratio k, for several k (and CMC values); per finger, the candidate
    with the smallest limit violation plus reach mismatch is kept.
    """
    thumb_l, finger_l, bases = geo
    dtype = targets.dtype
    mirror = _mirror_vector(side, dtype)
    q = prior
    for f in range(5):
        B = bases[f]
        p = (targets[:, f] - B[None, :3, 3]) @ B[:3, :3]  # base frame (R^T (t - o))
        if _may_mirror(side):
            p = p * mirror[None]
        sl = _SL[f]
        ks = (ratios[f],) + _SEED_RATIOS
        if f == 0:
            L = thumb_l
            k = jnp.asarray(ks, dtype)[None, :]  # (1, C)
            # principal branch: a thumb curled back has a negative planar reach
            sg = jnp.where(p[:, 0] < 0, -1.0, 1.0).astype(dtype)
            t1 = jnp.arctan2(sg * p[:, 1], sg * p[:, 0])[:, None]
            px = (sg * jnp.sqrt(p[:, 0] ** 2 + p[:, 1] ** 2))[:, None]
            py = p[:, 2][:, None]
            a, b, gap = _planar_coupled(px, py, L[0], L[1], L[2], k, upper[2])
            t1 = jnp.broadcast_to(t1, a.shape)
            cand = jnp.stack([t1, wrap_angle(a), b, k * b], -1)  # (N, C, 4)
        else:
            L = finger_l[f - 1]
            kk, uu = np.meshgrid(np.asarray(ks), np.asarray(_SEED_CMC), indexing="ij")
            k = jnp.asarray(kk.ravel(), dtype)[None, :]
            t1 = (lower[sl.start] + jnp.asarray(uu.ravel(), dtype) * (upper[sl.start] - lower[sl.start]))[None, :]
            c1, s1 = jnp.cos(t1), jnp.sin(t1)
            x0 = c1 * p[:, 0:1] + s1 * p[:, 1:2] - L[0]
            y0 = -s1 * p[:, 0:1] + c1 * p[:, 1:2]
            z0 = jnp.broadcast_to(p[:, 2:3], x0.shape)
            # principal branch (|abduction| < 90 deg); a finger curled past its MCP has px < 0
            sg = jnp.where(x0 < 0, -1.0, 1.0).astype(dtype)
            t2 = jnp.arctan2(sg * z0, sg * x0)
            px = sg * jnp.sqrt(x0 * x0 + z0 * z0)
            a, b, gap = _planar_coupled(px, y0, L[1], L[2], L[3], k, upper[sl.start + 3])
            cand = jnp.stack([jnp.broadcast_to(t1, a.shape), t2, wrap_angle(a), b, k * b], -1)  # (N, C, 5)
        lo, hi = lower[sl][None, None], upper[sl][None, None]
        # score: radians outside the limits plus reach mismatch (as radians of a 5 cm link)
        score = jnp.sum(jnp.maximum(lo - cand, 0) + jnp.maximum(cand - hi, 0), -1) + gap / 0.05
        best = jnp.argmin(score, axis=1)  # ties -> first candidate (the table's ratio)
        q = q.at[:, sl].set(jnp.take_along_axis(cand, best[:, None, None], axis=1)[:, 0])
    return jnp.clip(q, lower[None], upper[None])


# --- implicit differentiation ---------------------------------------------------------

@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1))
def _optimum(pose_mode, solver, theta, q_start, iterations):
    """(q, iterations, stationary) at the optimum; q differentiable by the implicit function
    theorem. ``iterations``: the traced step count, and the side's sign (``theta``'s last
    entry), are arguments, not closures: a custom_jvp function must not close over tracers."""
    return solver(theta, q_start, iterations)


@_optimum.defjvp
def _optimum_jvp(pose_mode, solver, primals, tangents):
    theta, q_start, iterations = primals
    dtheta = tangents[0]
    q, iters, stationary = _optimum(pose_mode, solver, theta, q_start, iterations)

    def grad_q(qh, th):
        g_, t_, rt_, w_, pr_, pw_, rw_, C_, co_, cw_, _, _, side = th
        return jax.grad(_hand_cost)(qh, g_, t_, rt_, w_, pr_, pw_, rw_, C_, co_, cw_, side, pose_mode)

    def one(qh, th, dth):
        H = jax.hessian(lambda x: _hand_cost(x, *th[:10], th[12], pose_mode))(qh)
        _, dg = jax.jvp(lambda t: grad_q(qh, t), (th,), (dth,))
        lo, hi = th[10], th[11]
        free = ((qh > lo + 1e-9) & (qh < hi - 1e-9)).astype(qh.dtype)
        Hf = H * free[:, None] * free[None, :] + jnp.diag(1 - free)
        return -jnp.linalg.solve(Hf, dg * free) * free

    # geometry, prior weight etc. are shared by the batch; per-element entries are mapped
    in_axes = ((None, None, None), 0, 0, 0, 0, None, None, None, None, None, None, None, None)
    dq = jax.vmap(one, in_axes=(0, in_axes, in_axes))(q, theta, dtheta)
    zero_i = np.zeros(iters.shape, dtype=jax.dtypes.float0)
    zero_b = np.zeros(stationary.shape, dtype=jax.dtypes.float0)
    return (q, iters, stationary), (dq, zero_i, zero_b)


# --- public API -----------------------------------------------------------------------

def _default_ratios(table):
    """DIP/PIP (fingers) and IP/MCP (thumb) ratios for the seed, from a table or 2/3."""
    ks = [0.75, 2 / 3, 2 / 3, 2 / 3, 2 / 3]
    if table is not None:
        r = table.relation_for("thumb_mcp_flex")
        if r is not None and r.independent == "thumb_ip_flex" and r.ratio != 0:
            ks[0] = 1.0 / r.ratio
        for i, f in enumerate(FINGERS[1:], start=1):
            r = table.relation_for(f"{f}_pip_flex")
            if r is not None and r.independent == f"{f}_dip_flex" and r.ratio != 0:
                ks[i] = 1.0 / r.ratio
    return ks


def solve_ik(geometry: HandGeometry, targets: Real[ArrayLike, "*batch 5 3"] | Real[ArrayLike, "*batch 5 4 4"], *,
             mask=None, weights=None, q0: Real[ArrayLike, "*#batch 24"] | None = None,
             prior: Real[ArrayLike, "*#batch 24"] | None = None,
             prior_weight: float = 1e-4, couplings: CouplingTable | str | None = None, coupling_weight: float = 1e-3,
             rotation_weight: float = 0.02, limits: JointLimits | None = None, iterations: int = 8,
             tol_mm: float = 0.1) -> IKResult:
    """Inverse kinematics for whole batches of hands, within the joint limits.

    Args:
        geometry: the hand.
        targets: fingertip positions ``(*, 5, 3)`` (metres, wrist frame) or poses
            ``(*, 5, 4, 4)``.
        mask: ``(5,)`` or ``(*, 5)`` bool, which fingers have targets (others follow the prior).
        weights: ``(5,)`` or ``(*, 5)`` per-finger weights (default 1).
        q0: ``(*, 24)`` warm start (e.g. the previous frame's solution); default: a
            closed-form seed (analytic IK for poses, the coupled planar chain for positions).
        prior: ``(*, 24)`` posture the redundancy is resolved towards (default: the
            midpoint of each joint's range, clipped so a straight finger is preferred).
        prior_weight: metres per radian of the prior term (small: it only decides the
            redundant directions).
        couplings: a coupling table (or ``"circular"``/``"prismatic"``) added as soft terms.
        rotation_weight: metres per radian of orientation error in pose mode.
        iterations: fixed number of LM iterations (warm starts need few).
        tol_mm: a finger counts as converged within this distance.

    Returns:
        ``IKResult`` with ``q (*, 24)`` and per-element status; never raises for an
        element that failed.
    """
    check_geometry(geometry)
    targets = as_float_array(targets, "targets")
    if targets.ndim >= 3 and targets.shape[-3:] == (5, 4, 4):
        pose_mode = True
        batch = targets.shape[:-3]
    elif targets.ndim >= 2 and targets.shape[-2:] == (5, 3):
        pose_mode = False
        batch = targets.shape[:-2]
    else:
        raise ValueError(f"targets must be fingertip positions (..., 5, 3) or poses (..., 5, 4, 4), got {tuple(targets.shape)}")
    targets = check_positions(targets, "targets")
    if iterations < 1:
        raise ValueError("iterations must be >= 1")
    dtype = targets.dtype
    n = int(np.prod(batch)) if batch else 1
    if n == 0:  # an empty batch: an empty result
        z = jnp.zeros(batch, dtype)
        return IKResult(jnp.zeros(batch + (24,), dtype), z.astype(bool), z.astype(jnp.int32), z.astype(jnp.int32),
                        jnp.zeros(batch + (5,), dtype))
    traced = any_traced(geometry, targets, mask, weights, q0, prior, prior_weight, coupling_weight, rotation_weight,
                        limits)
    # Eagerly everything around the compiled solver is NumPy, the batch padded to a
    # bucket size (copies of its first element): a stream of batch sizes compiles one
    # program per bucket, not one (and a few small eager ones) per size, and a call pays
    # no eager JAX dispatches (2 ms of a one-hand call when it did)
    xp = jnp if traced else np
    m = n if traced else bucket_size(n)
    if not traced:
        targets = np.asarray(targets)

    def per_elem(x, shape, name, default):
        """``x`` of ``shape`` or ``(*batch, *shape)`` (``None``: ``default``) -> ``(m, *shape)``."""
        x = xp.asarray(default if x is None else x, dtype)
        try:
            x = xp.broadcast_to(x, batch + shape).reshape((n,) + shape)
        except ValueError:
            raise ValueError(f"{name} must have shape {shape} or (*batch, {', '.join(map(str, shape))})") from None
        return pad_rows(x, m, xp=xp)

    flat_t = per_elem(targets, targets.shape[len(batch):], "targets", None)
    # a fingertip with a NaN (occluded, missing) is a finger without a target, per element:
    # the same eagerly and under jit; an element with no finite target is invalid input
    present = xp.all(xp.isfinite(flat_t.reshape(m, 5, -1)), -1)
    flat_t = xp.where(present.reshape((m, 5) + (1,) * (flat_t.ndim - 2)), flat_t,
                      xp.eye(4, dtype=dtype)[:flat_t.shape[-2], :flat_t.shape[-1]] if pose_mode else 0.0).astype(dtype)
    if pose_mode:
        pos, rot = flat_t[:, :, :3, 3], flat_t[:, :, :3, :3]
    else:
        pos, rot = flat_t, xp.broadcast_to(xp.eye(3, dtype=dtype), (m, 5, 3, 3))
    limits = limits or joint_limits("active")
    lower, upper = xp.asarray(limits.lower, dtype), xp.asarray(limits.upper, dtype)

    w = per_elem(weights, (5,), "weights", 1.0) * present.astype(dtype)
    if mask is not None:
        w = w * per_elem(mask, (5,), "mask", 1.0)
    if weights is not None and not traced and np.any(np.asarray(weights) < 0):
        raise ValueError("weights must be >= 0")
    default_prior = resting_prior(limits)
    if prior is not None:
        prior = check_angles(prior, "prior")
    pr = per_elem(prior, (24,), "prior", default_prior)
    if isinstance(couplings, str):
        couplings = coupling_table(couplings)
    C, c_off = _coupling_rows(couplings, dtype, xp)
    cw = xp.asarray(coupling_weight if couplings is not None else 0.0, dtype)
    geo = tuple(xp.asarray(x).astype(dtype) for x in (geometry.thumb_lengths, geometry.finger_lengths, geometry.bases))
    theta = (geo, pos, rot, w, pr, xp.asarray(prior_weight, dtype), xp.asarray(rotation_weight, dtype), C, c_off, cw,
             lower, upper, xp.asarray(side_sign(geometry.side, dtype)))
    if q0 is not None:
        q0 = check_angles(q0, "q0")
        q_start = xp.clip(per_elem(q0 if traced else np.asarray(q0), (24,), "q0", 0.0), lower[None], upper[None])
        seed_kind = "given"
    else:
        q_start = xp.zeros((m, 24), dtype)
        seed_kind = "pose" if pose_mode else "position"
    ratios = tuple(_default_ratios(couplings))
    res = _solve_jit(theta, q_start, present, pose_mode, seed_kind, ratios, np.asarray(int(iterations), np.int32),
                     np.asarray(tol_mm, dtype))
    out = zip(res, ((24,), (), (), (), (5,)))
    if traced or m == n:  # the device's arrays as they are (a NumPy round trip costs 40 us an array)
        return IKResult(*(x.reshape(batch + tail) for x, tail in out))
    return IKResult(*(jnp.asarray(np.asarray(x)[:n].reshape(batch + tail)) for x, tail in out))


@functools.partial(jit, static_argnames=("pose_mode", "seed_kind", "ratios"))
def _solve_jit(theta, q_start, present, pose_mode, seed_kind, ratios, iterations, tol_mm):
    """``iterations`` (int32), ``tol_mm`` and the side's sign (``theta``'s last entry,
    ``side_sign``) are traced: one program per bucket and mode, for both hands.
    ``present (N, 5)``: which fingers have a finite target (an element without any is
    invalid input: NaN angles)."""
    geo, pos, rot, w, pr, pw, rw, C, c_off, cw, lower, upper, side = theta
    if seed_kind == "position":
        q_start = _seed_from_positions(geo, pos, pr, lower, upper, side, ratios)
    elif seed_kind == "pose":
        from ._ik_analytic import _analytic_core

        poses = jnp.concatenate([jnp.concatenate([rot, pos[..., None]], -1),
                                 jnp.broadcast_to(jnp.asarray([0, 0, 0, 1], pos.dtype), pos.shape[:-1] + (1, 4))], -2)
        qa, _ = _analytic_core(geo[0], geo[1], geo[2], poses, pr[:, [4, 9, 14, 19]], side)
        q_start = jnp.clip(jnp.where(jnp.isfinite(qa), qa, pr), lower[None], upper[None])

    def solver(th, q0, n_steps):
        g_, p_, r_, w_, pr_, pw_, rw_, C_, co_, cw_, lo_, hi_, side_ = th
        if pose_mode:
            return _lm(_poses_problem(g_, pw_, rw_, C_, co_, cw_, side_, p_, r_, w_, pr_), (), q0, lo_, hi_, n_steps)
        return _lm(_positions_problem(g_, pw_, C_, co_, cw_, side_), (p_, w_, pr_), q0, lo_, hi_, n_steps)

    q, iters, stationary = _optimum(pose_mode, solver, theta, q_start, iterations)
    # residuals
    resid = []
    for f in range(5):
        fn = lambda x, L=_lengths(geo, f), B=geo[2][f], f=f: _finger_world(f, L, B, x, side)[1]  # noqa: E731
        p = jax.vmap(fn)(jax.lax.stop_gradient(q)[:, _SL[f]])
        resid.append(jnp.linalg.norm(p - pos[:, f], axis=-1) * 1000.0)
    resid = jnp.stack(resid, -1)
    targeted = w > 0
    finger_ok = (resid <= tol_mm) | ~targeted
    ok = jnp.all(finger_ok, -1)
    stationary = jnp.broadcast_to(stationary.reshape(stationary.shape[0], -1), finger_ok.shape)
    # unreachable, decided from the target: beyond the finger's reach (the sum of its links
    # from its base), whatever the step count; or every finger off target stationary
    reach = jnp.stack([jnp.sum(geo[0])] + [jnp.sum(geo[1][k]) for k in range(4)])
    dist = jnp.linalg.norm(pos - geo[2][None, :, :3, 3], axis=-1)
    beyond = targeted & (dist > reach[None] + tol_mm / 1000.0)
    unreachable = jnp.any(beyond & ~finger_ok, -1) | jnp.all(finger_ok | stationary, -1)
    code = jnp.where(ok, SUCCESS, jnp.where(unreachable, UNREACHABLE, MAX_STEPS))
    valid = jnp.any(present, -1)
    q = jnp.where(valid[:, None], q, jnp.nan)
    code = jnp.where(valid, code, INVALID_INPUT).astype(jnp.int32)
    return q, ok & valid, code, iters, jnp.where(present, resid, jnp.nan)
