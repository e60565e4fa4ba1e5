"""``solve_ik``'s two modes as one problem of jaxhand's one LM core (``_lm.solve_arrow``,
block-Jacobi: ``_fingertip_problem``), and the cost of one hand that the implicit
derivative differentiates by autodiff (``_hand_cost``, also the tests' oracle for the
problem's analytic normal equations).

Both read the one closed form of the chains (``_fk``'s frames; the Jacobian columns by
``_markers._joint_velocities``, the rotation rows from the same joint axes)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ._couplings import CouplingTable
from ._fk import _in_wrist_frame, _mirror_z, base_entries
from ._lm import HAND_GROUPS, ArrowProblem, Damping, computed_once, hand_angles, hand_blocks, solve_arrow
from ._markers import _base_rotated, _cross, _finger_point_columns, _joint_axis, _joint_velocities
from ._names import FINGER_SLICES, FINGERS, joint_index

_SL = [FINGER_SLICES[f] for f in FINGERS]
_N = [s.stop - s.start for s in _SL]


def _finger_world(f, L, B, qf, side):
    """Tip pose of finger ``f`` in the wrist frame, ``(R (3, 3), p (3,))``, from the joint
    angles ``qf`` of that finger alone: the one closed form of the chains
    (``_fk._thumb_frames`` / ``_finger_frames``, then the base and mirror)."""
    B = base_entries(B)
    _points, _local, chain = _finger_point_columns(f, L, B, [qf[i] for i in range(qf.shape[-1])], side, ())
    R, p = _in_wrist_frame(B, *chain[-1], side)
    return jnp.stack([jnp.stack(row) for row in R]), jnp.stack(p)


def _lengths(geo, f):
    thumb_l, finger_l, _ = geo
    return thumb_l if f == 0 else finger_l[f - 1]


def _rot_residual(R, Rt):
    """Rotation error as a 3-vector (radians for small errors): vee(Rt^T R - R^T Rt) / 2."""
    # E[a, b] = sum_k Rt[k, a] R[k, b], written out: a 3 x 3 matmul under vmap is a batched
    # dot (with layout copies) on the CPU, and these are three entries of it
    def E(a, b):
        return Rt[0, a] * R[0, b] + Rt[1, a] * R[1, b] + Rt[2, a] * R[2, b]

    return 0.5 * jnp.stack([E(2, 1) - E(1, 2), E(0, 2) - E(2, 0), E(1, 0) - E(0, 1)])


def _finger_residual(f, geo, qf, target, rot_target, side, w, w_rot, pose_mode):
    B = geo[2][f]
    R, p = _finger_world(f, _lengths(geo, f), B, qf, side)
    r = w * (p - target)
    if pose_mode:
        r = jnp.concatenate([r, w_rot * _rot_residual(R, rot_target)])
    return r


# --- soft terms and the hand's cost ----------------------------------------------------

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


def _tip_and_jacobian_group(kind, L, B, rows, side, rotations=False):
    """Fingertip positions (3 x (F, N)) and Jacobian (3 x nj x (F, N)) in the wrist frame,
    from the one closed form of the chains and its joint axes (``_markers``: the tip is
    the point at the origin of the last DH frame); with ``rotations``, also the tip's
    rotation (3 x 3 nested lists of (F, N)) and each joint's angular velocity (nj x 3).

    Joint ``j`` turns the chain about its axis ``a_j`` (chain coordinates), so ``dR_w/dq_j
    = [w_j]x R_w`` with ``w_j = side B S a_j`` in the wrist frame (``R_w = B S R S``, and
    ``S [a]x S = det(S) [S a]x`` for the mirror ``S``).

    L: (F, n_links); B: (F, 4, 4); rows: joint angles, nj arrays (F, N).
    """
    nj = len(rows)
    lengths = [_col(L[:, k]) for k in range(L.shape[1])]
    base = base_entries(jnp.moveaxis(B, 0, -1)[..., None])  # base[r, c] (F, 1) broadcasts over the batch
    tips, local, chain = _finger_point_columns(kind, lengths, base, rows, side, (nj - 1,))
    cols = _joint_velocities(chain, local[0], nj - 1, base, side)
    J = [[cols[j][m] for j in range(nj)] for m in range(3)]
    if not rotations:
        return tips[0], J
    R, _p = _in_wrist_frame(base, chain[nj - 1][0], chain[nj - 1][1], side)
    omega = []
    for j in range(nj):
        a, _origin = _joint_axis(chain, j, jnp.zeros_like(rows[0]))
        omega.append(_base_rotated(base, [_mirror_z(a[0], side), _mirror_z(a[1], side), a[2]]))  # B (side S a)
    return tips[0], J, R, omega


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


def _fingertip_problem(geo, pw, C, c_off, cw, side, rw=None, live=True):
    """Fingertip positions, ``w_f (p_f(q) - t_f)``, and with a rotation weight ``rw``
    (poses) ``w_f rw vee(R_t^T R_f - R_f^T R_t) / 2``, with analytic Jacobians. Data (batch
    last): targets ``(5, 3, N)``, weights ``(5, N)``, prior ``(24, N)``, and for poses the
    target rotations ``(5, 3, 3, N)``.

    The rotation rows' derivative: ``dE/dq_j = R_t^T [w_j]x R`` (``E = R_t^T R``, ``w_j``
    the joint's angular velocity), whose entry ``(a, b)`` is ``w_j . (R_b x T_a)``
    (columns of ``R`` and ``R_t``): three vectors per finger, dotted with each ``w_j``.
    ``live``: a traced true bool (``_lm.computed_once``: each group's entries are computed
    into buffers, then stacked)."""
    pose_mode = rw is not None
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
        pos, w = d[0], d[1]
        wf = w[fi]
        p, J, *rotation = _tip_and_jacobian_group(kind, L, B, rows, side, rotations=pose_mode)
        r = [wf * (p[m] - pos[fi, m]) for m in range(3)]
        Jr = [[wf * J[m][i] for i in range(nj)] for m in range(3)]
        if not pose_mode:
            return r, Jr
        R, omega = rotation
        T = d[3][fi]  # (F, 3, 3, N)
        half = 0.5 * rw * wf
        Rc = [[R[k][b] for k in range(3)] for b in range(3)]  # columns
        Tc = [[T[:, k, a] for k in range(3)] for a in range(3)]

        def E(a, b):  # (R_t^T R)[a, b]
            return Tc[a][0] * Rc[b][0] + Tc[a][1] * Rc[b][1] + Tc[a][2] * Rc[b][2]

        def V(a, b):  # d(E[a, b] - E[b, a]) / dq_j = w_j . V(a, b)
            u, v = _cross(Rc[b], Tc[a]), _cross(Rc[a], Tc[b])
            return [half * (u[k] - v[k]) for k in range(3)]

        pairs = ((2, 1), (0, 2), (1, 0))  # vee(E - E^T) / 2
        r += [half * (E(a, b) - E(b, a)) for a, b in pairs]
        Jr += [[v[0] * om[0] + v[1] * om[1] + v[2] * om[2] for om in omega] for v in (V(a, b) for a, b in pairs)]
        return r, Jr

    def block_cost(g, r, rows, cres, d):  # (F, N); cres (F, m, N): the coupling rows seen by each chain
        kind, fi, nj, idx, L, B, touch, Cg = g
        prior = d[2]
        return _half_squares(sum(x * x for x in r), sum((rows[i] - prior[idx[:, i]]) ** 2 for i in range(nj)),
                             jnp.einsum("fm,fmn->fn", touch, cres * cres), pw2, cw2)

    def normal_equations(s, blocks, d):
        cres = C @ _q_rows(blocks) - off  # (m, N)
        ctg = C.T @ cres  # (24, N)
        out = []

        def entries(g, x, d, cres, ctg):  # J^T r, the upper triangle of J^T J, the cost: lists
            kind, fi, nj, idx, L, B, touch, Cg = g
            prior = d[2]
            rows = [x[:, i] for i in range(nj)]
            r, J = evaluate(g, rows, d)
            grad = [sum(J[m][i] * r[m] for m in range(len(r))) + pw2 * (rows[i] - prior[idx[:, i]]) + cw2 * ctg[idx[:, i]]
                    for i in range(nj)]
            H = {(i, j): sum(J[m][i] * J[m][j] for m in range(len(r))) for i in range(nj) for j in range(i, nj)}
            return grad, H, block_cost(g, r, rows, jnp.broadcast_to(cres[None], (len(fi),) + cres.shape), d)

        for g, x in zip(groups, blocks):
            idx, nj = g[3], g[2]
            # computed into buffers, then stacked: a stack of entries computed in it is a
            # concatenating fusion that XLA's CPU back end emits as scalar code
            grad, H, cost = computed_once(live, lambda x, d, cres, ctg, g=g: entries(g, x, d, cres, ctg), x, d, cres, ctg)
            H = [[H[min(i, j), max(i, j)] + cw2 * _col(CtC[idx[:, i], idx[:, j]]) + (pw2 if i == j else 0.0)
                  for j in range(nj)] for i in range(nj)]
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

    return ArrowProblem(normal_equations, None, None, 0, HAND_GROUPS, trial_costs)


def _lm(prob, data, q_init, lower, upper, iterations):
    """``iterations`` block-Jacobi LM steps from ``q_init (N, 24)``: ``(q (N, 24),
    iterations that changed it (N,), stationary fingers (N, 5))``."""
    sol = solve_arrow(prob, jnp.zeros((q_init.shape[0], 0), q_init.dtype), hand_blocks(q_init), data,
                      hand_blocks(lower), hand_blocks(upper), max_steps=iterations, damping=IK_DAMPING)
    return hand_angles(sol.blocks), sol.iterations, jnp.concatenate(sol.block_cosine, -1) <= STATIONARY_COSINE
