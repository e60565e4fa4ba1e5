"""Joint angles and wrist pose from points fixed on the hand: ``solve_keypoints`` (the
21 keypoints) and ``solve_markers`` (motion-capture markers at offsets on segments).

Per frame, minimise ``sum_i w_i |R m_i(q) + t - y_i|^2 + lambda^2 |q - q_prior|^2`` over
the wrist pose ``(R, t)`` (the rigid transform from the wrist frame to the data's frame)
and ``q`` within the joint limits; ``m_i(q)`` is point ``i`` of the model: fixed in the
wrist frame (the wrist and thumb base keypoints, markers on the back of the hand) or fixed
in one DH frame of a finger (``_markers._finger_point_columns``: a keypoint is a frame's
origin, a marker a point at an offset in it). The wrist pose is shared by all points;
each finger's joints move only its own points, so the problem is an arrow and
``_lm.solve_arrow`` solves it (6 shared parameters, blocks of 4 and 5 joints). Its
normal equations come from analytic joint velocities and sums over points in the wrist
frame (``_problem``), with the batch as the last axis (elementwise loops XLA vectorises):
forward-mode Jacobians through the chains cost 10x more here.

Seeds are closed form. Keypoints: the wrist pose from the palm points (wrist, thumb
base, the four MCPs) by a weighted Kabsch fit to the model's palm, then each finger's
angles read from its points in its base frame (the plane of the finger, then the angle
of each segment in it); most frames then need a few steps. Markers: the wrist pose by a
Kabsch fit of the palm markers, the angles at the prior (or a warm start).

Keypoints and markers on a CPU, float32 or float64, run all of it (seed, LM, residuals,
status) as one native call (``_native/solve_keypoints.inc``, the same operations on SIMD
lanes; its palm fit takes Horn's quaternion eigenvector where this file takes an SVD, the
same rotation): a new batch size compiles in milliseconds, not the XLA program's seconds,
and each block of 4 to 16 frames stops when its own frames are done (one call: the LM
restarts its damping at ``FIRST_PASS_STEPS`` as the XLA path's second pass does, so both
give a frame the same answer). Derivatives, a ``vmap`` over the geometry, and other
dtypes and platforms are the XLA program's.
"""

from __future__ import annotations

import functools
import time
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Real

from . import _native_kernel
from ._compile import jit
from ._fk import _mirror_vector, base_entries, side_sign
from ._geometry import HandGeometry, check_geometry
from ._bucket import CHUNK_ROWS, bucket_size, in_chunks, pad_rows, shaped_outputs, tail_size
from ._keypoints import (
    KEYPOINT_INDEX,
    KEYPOINT_LAYOUT,
    N_KEYPOINTS,
    _keypoint_shared_model,
    _keypoints_from_angles,
)
from ._limits import JointLimits, joint_limits, resting_prior
from ._lm import (
    HAND_GROUPS,
    INVALID_INPUT,
    MAX_STEPS,
    SUCCESS,
    UNREACHABLE,
    ArrowProblem,
    cayley,
    hand_angles,
    computed_once,
    hand_blocks,
    small_norm,
    small_sum,
    solve_arrow,
)
from ._markers import (
    MarkerSet,
    _cross,
    _finger_point_columns,
    _joint_velocities,
    _layout_points,
    _marker_layout,
    _native_layout_fits,
    _native_layout_floats,
    _native_marker_layout,
    _palm_points,
)
from ._names import FINGER_SLICES, FINGERS
from ._trig import wrap_angle
from ._validate import any_traced, as_float_array, check_angles

_SL = [FINGER_SLICES[f] for f in FINGERS]
MIN_POINTS = 6  # fewer present points cannot fix a wrist pose and a posture


# the points each block moves (keypoint seed): thumb MCP, IP, tip; each finger's MCP, PIP, DIP, tip
BLOCK_POINTS = (np.array(KEYPOINT_LAYOUT.thumb),) + tuple(np.array(f) for f in KEYPOINT_LAYOUT.fingers)
PALM_POINTS = np.array([KEYPOINT_INDEX[n] for n in
                        ("wrist", "thumb_cmc", "index_mcp", "middle_mcp", "ring_mcp", "little_mcp")])


class KeypointSolution(NamedTuple):
    """Per-frame outcome of ``solve_keypoints``.

    Attributes:
        q: ``(*, 24)`` radians, within the limits (NaN for an invalid frame).
        wrist: ``(*, 4, 4)`` the wrist frame in the data's frame (metres): model points
            ``k`` map to ``wrist[:3, :3] @ k + wrist[:3, 3]``.
        residual_mm: ``(*, 21)`` distance of each fitted keypoint to its data point,
            millimetres (NaN where the point is missing).
        result: ``(*,)`` int code (``RESULT_NAMES``): 0 converged, 1 max steps reached,
            2 unreachable (the median residual exceeds ``poor_fit_mm``: no posture of this
            hand fits, e.g. a left hand fitted as a right one), 3 invalid
            input (fewer than 6 points, or a scale that cannot be a hand in metres).
        iterations: ``(*,)`` accepted LM steps.
        cost: ``(*,)`` half the weighted sum of squares at the solution (m^2).
    """

    q: jax.Array
    wrist: jax.Array
    residual_mm: jax.Array
    result: jax.Array
    iterations: jax.Array
    cost: jax.Array


FIRST_PASS_STEPS = 12
STRAGGLER_BUCKET = 64  # the XLA program's second pass's batch (one program for every call of a process)
# a first pass of a bucket up to this size runs its second pass at that bucket: the
# program it compiled already (an XLA keypoint program takes 8-10 s to compile in
# float64), for at most this many frames of padded work
SAME_PROGRAM_BUCKET = 4 * STRAGGLER_BUCKET
# A larger first pass, up to REUSE_BUCKET frames, of a configuration (dtype, layout, seed)
# that has not compiled the stragglers' program yet runs its second pass through its own
# program too, padded to its bucket, until those padded passes have taken REUSE_BUDGET_S in
# all (about one compile of the stragglers' float64 program on 2 cores) or a first pass at
# their bucket has compiled it; then the stragglers' program is kept (ski rental: about
# twice the better choice in hindsight at worst). float64 keypoints, 1,000 frames: a first
# call of 15.8 s -> 7.2 s, later calls 0.26 s instead of 0.14 s until the budget is spent.
# Timing only: a frame's answer does not depend on what its batch is padded to.
REUSE_BUCKET = 16 * STRAGGLER_BUCKET
REUSE_BUDGET_S = 5.0
_padded_pass_s: dict = {}  # configuration -> seconds of its padded second passes; None: it uses the stragglers'
CHUNK = CHUNK_ROWS  # eager batches above it run in chunks of it (_bucket)


def _bucketed(leaves, y, w, pr, s0, qs, consts, side, layout, seed, warm, steps, restart, at_least=1, xp=np,
              native=False):
    """``_solve_jit`` with the batch padded to a bucket size (a power of two), so that a
    stream of varying batch sizes compiles a few programs, not one per size; padded
    frames are all-NaN (invalid, and cheap). ``xp``: NumPy for eager calls (the padding
    and slicing then compile nothing), ``jax.numpy`` under a trace. ``consts``: the
    arguments shared by the batch. ``warm`` (start at ``s0``, ``qs`` instead of the seed)
    ``steps`` and ``restart`` (the step at which the frames still going restart their
    damping, -1: none) are traced: one program serves cold and warm starts and both passes."""
    n = y.shape[0]
    if xp is np and n > CHUNK:  # whole chunks, the last one padded to tail_size
        last = tail_size(n, CHUNK)
        return in_chunks(lambda r: _bucketed(leaves, y[r], w[r], pr[r], s0[r], qs[r], consts, side, layout, seed, warm,
                                             steps, restart, max(at_least, last if r.stop > n else CHUNK), xp, native),
                         n, CHUNK)
    m = bucket_size(max(n, at_least))

    def pad(x):
        return pad_rows(x, m, xp=xp)

    yp = pad_rows(y, m, fill=np.nan, xp=xp)
    res = _solve_jit(*leaves, yp, pad(w), pad(pr), pad(s0), pad(qs), *consts, xp.asarray(warm), xp.asarray(steps, np.int32),
                     xp.asarray(restart, np.int32), xp.asarray(side_sign(side, y.dtype)), layout=layout, seed=seed,
                     native=native)
    if xp is np:  # the device's arrays when nothing was padded; else NumPy views, sliced
        return res if m == n else tuple(np.asarray(x)[:n] for x in res)
    return tuple(x[:n] for x in res)


def _second_pass_bucket(first_bucket: int, key) -> int:
    """The stragglers' batch after a first pass at ``first_bucket`` frames: that bucket up
    to ``SAME_PROGRAM_BUCKET``, or up to ``REUSE_BUCKET`` while configuration ``key`` has
    spent less than ``REUSE_BUDGET_S`` in such padded passes; else ``STRAGGLER_BUCKET``."""
    if first_bucket <= SAME_PROGRAM_BUCKET:
        return first_bucket
    spent = _padded_pass_s.get(key, 0.0)
    if spent is not None and first_bucket <= REUSE_BUCKET and spent < REUSE_BUDGET_S:
        return first_bucket
    _padded_pass_s[key] = None  # from now on the stragglers' program (compiled at its first use)
    return STRAGGLER_BUCKET


def _spent_on_padding(key, size: int, seconds: float) -> None:
    """A second pass at ``size`` (``_second_pass_bucket``'s) took ``seconds``: counted
    against configuration ``key``'s budget where it was a padded pass of a larger bucket."""
    spent = _padded_pass_s.get(key, 0.0)
    if size > SAME_PROGRAM_BUCKET and spent is not None:
        _padded_pass_s[key] = spent + seconds


def _rotation(s):
    """Batch last: the rotation ``(3, 3, *N)`` of shared parameters ``s (12, *N)`` (its
    rows, then the translation)."""
    return s[:9].reshape((3, 3) + s.shape[1:])


def _retract(s, ds):
    """The wrist pose moved by ``ds (6, *N)``: a rotation increment in the data's frame
    (``cayley(ds[:3]) R``), then a translation."""
    R = small_sum(cayley(ds[:3])[:, :, None] * _rotation(s)[None], 1)
    return jnp.concatenate([R.reshape((9,) + R.shape[2:]), s[9:] + ds[3:]])


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _to_wrist_frame(R, t, y):
    """Data points ``y (k, 3, *N)`` in the wrist frame: ``R^T (y - t)``, as ``[x, y, z]``
    per point."""
    d = y - t[None]
    return [[_dot([R[0, c], R[1, c], R[2, c]], [d[i, 0], d[i, 1], d[i, 2]]) for c in range(3)] for i in range(y.shape[0])]


class _Sums(NamedTuple):
    """Per-element sums over points (wrist frame) that the shared rows of the normal
    equations need: ``W = sum w``, ``m = sum w P``, ``M = sum w (|P|^2 I - P P^T)``
    (upper triangle, row-major), ``g_rot = sum w P x e``, ``g_t = sum w e``, ``cost``;
    ``e = P - y`` the residual of point ``P`` in the wrist frame."""

    W: jax.Array
    m: list
    M: list
    g_rot: list
    g_t: list
    cost: jax.Array


def _point_sums(P, e, w):
    """``_Sums`` of points ``P`` and residuals ``e`` (lists of ``[x, y, z]``), weights
    ``w`` (a list)."""
    W = sum(w)
    m = [sum(wi * p[a] for wi, p in zip(w, P)) for a in range(3)]
    pp = [_dot(p, p) for p in P]
    M = [sum(wi * ((pp_i if a == b else 0.0) - p[a] * p[b]) for wi, p, pp_i in zip(w, P, pp))
         for a in range(3) for b in range(a, 3)]
    g_rot = [sum(x) for x in zip(*[[wi * c for c in _cross(p, ei)] for wi, p, ei in zip(w, P, e)])]
    g_t = [sum(wi * ei[a] for wi, ei in zip(w, e)) for a in range(3)]
    cost = 0.5 * sum(wi * _dot(ei, ei) for wi, ei in zip(w, e))
    return _Sums(W, m, M, g_rot, g_t, cost)


def _problem(side, frames, live):
    """The arrow problem of ``_lm.solve_arrow`` (batch last): the wrist pose shared, one
    block per finger, its normal equations from analytic derivatives.

    A point ``P`` fixed in a finger's DH frame ``f`` moves with joint ``j <= f`` as ``z x
    (P - o)`` (``z``, ``o`` the axis and origin of joint ``j``: the previous frame's z
    axis and origin). Its residual in the data's frame is ``sqrt(w) (R P + t - y)``, so
    the block rows need only wrist-frame quantities (``R`` is orthogonal), and the shared
    rows (rotation increment ``dw`` in the data's frame: ``dr/dw = -[R P]x``, ``dr/dt =
    I``) are sums over points rotated by ``R`` once. ``live``: a traced true bool
    (``_lm.computed_once``: the points, residuals and velocities are computed once,
    not once per normal-equation entry that reads them)."""
    def block(group, x, d, R, t, derivatives):
        """One finger: its contribution to the shared sums, and (``derivatives``) its
        gradient, ``D`` and the wrist-frame ``B`` parts (``sum w P x dP``, ``sum w dP``)."""
        pw2 = d["prior_weight"] ** 2
        dx = x - d["prior"]
        prior_cost = 0.5 * pw2 * small_sum(dx ** 2, 0)
        n = x.shape[0]
        if not frames[group]:  # a finger without points: only the prior decides it
            zero = jnp.zeros_like(prior_cost)
            sums = _Sums(zero, [zero] * 3, [zero] * 6, [zero] * 3, [zero] * 3, prior_cost)
            if not derivatives:
                return sums
            D = jnp.stack([jnp.stack([pw2 if i == j else zero for j in range(n)]) for i in range(n)])
            z3 = jnp.zeros((n, 3) + zero.shape, zero.dtype)
            return sums, pw2[None] * dx, D, z3, z3

        def points(x, d, R, t):
            """The block's points ``P``, residuals ``e`` (wrist frame) and (``derivatives``)
            velocities ``dP[i][j]`` of point i under joint j (None: not moved)."""
            off = d.get("offsets")
            off = None if off is None else [[off[i, a] for a in range(3)] for i in range(len(frames[group]))]
            base = base_entries(d["base"])  # sliced once for every point and joint
            P, local, chain = _finger_point_columns(0 if group == 0 else 1, d["lengths"], base, list(x), side,
                                                    frames[group], off)
            yw = _to_wrist_frame(R, t, d["points"])
            e = [[P[i][a] - yw[i][a] for a in range(3)] for i in range(len(P))]
            if not derivatives:
                return P, e, None
            return P, e, [_joint_velocities(chain, p, fr, base, side) + [None] * (n - 1 - fr)
                          for fr, p in zip(frames[group], local)]

        P, e, dP = computed_once(live, points, x, d, R, t) if derivatives else points(x, d, R, t)
        w = [d["w"][i] for i in range(len(P))]
        sums = _point_sums(P, e, w)
        sums = sums._replace(cost=sums.cost + prior_cost)
        if not derivatives:
            return sums
        zero = jnp.zeros_like(x[0])

        def entries(P, e, w, dP):
            """The block's rows of J^T r, J^T J (upper triangle) and the wrist-frame B parts,
            as lists of arrays."""
            def over_points(fun, j):
                terms = [fun(i, dP[i][j]) for i in range(len(P)) if dP[i][j] is not None]
                return sum(terms) if terms else zero

            g = [over_points(lambda i, v: w[i] * _dot(v, e[i]), j) for j in range(n)]
            D = {}
            for j in range(n):
                for k in range(j, n):
                    terms = [w[i] * _dot(dP[i][j], dP[i][k]) for i in range(len(P))
                             if dP[i][j] is not None and dP[i][k] is not None]
                    D[j, k] = sum(terms) if terms else zero
            b_rot = [[over_points(lambda i, v: w[i] * _cross(P[i], v)[a], j) for a in range(3)] for j in range(n)]
            b_t = [[over_points(lambda i, v: w[i] * v[a], j) for a in range(3)] for j in range(n)]
            return g, D, b_rot, b_t

        # the entries into buffers first, then stacked: a stack of entries computed in it
        # is a concatenating fusion that XLA's CPU back end emits as scalar code (measured:
        # D alone was a fifth of a keypoint step)
        g, Dm, b_rot, b_t = computed_once(live, entries, P, e, w, dP)
        g = jnp.stack(g) + pw2[None] * dx
        D = jnp.stack([jnp.stack([Dm[min(j, k), max(j, k)] + (pw2 if j == k else 0.0) for k in range(n)])
                       for j in range(n)])
        return sums, g, D, jnp.stack([jnp.stack(b) for b in b_rot]), jnp.stack([jnp.stack(b) for b in b_t])

    def shared_sums(d, R, t):
        model = d["model"]
        if model.shape[0] == 0:
            zero = jnp.zeros_like(t[0])
            return _Sums(zero, [zero] * 3, [zero] * 6, [zero] * 3, [zero] * 3, zero)
        P = [[model[i, a] for a in range(3)] for i in range(model.shape[0])]
        yw = _to_wrist_frame(R, t, d["points"])
        e = [[P[i][a] - yw[i][a] for a in range(3)] for i in range(len(P))]
        return _point_sums(P, e, [d["w"][i] for i in range(len(P))])

    def cost(s, blocks, d):
        R, t = _rotation(s), s[9:]
        total = shared_sums(d, R, t).cost
        for g, x in enumerate(blocks):
            sums = jax.vmap(lambda xm, dm, g=g: block(g, xm, dm, R, t, False))(x, d["blocks"][g])
            total = total + small_sum(sums.cost, 0)
        return total

    def shared_rows(acc, group_sums, R):
        """The wrist pose's rows ``(g_s, A)`` as lists of ``(N,)`` entries, from the sums
        over the palm's points (``acc``) and each group's members."""
        for sums in group_sums:
            acc = jax.tree_util.tree_map(lambda a, b: a + small_sum(b, 0), acc, sums)
        Rrow = lambda v: [_dot([R[a, 0], R[a, 1], R[a, 2]], v) for a in range(3)]  # noqa: E731  R v
        M = acc.M
        Mf = [[M[0], M[1], M[2]], [M[1], M[3], M[4]], [M[2], M[4], M[5]]]
        RM = [[_dot([R[a, 0], R[a, 1], R[a, 2]], [Mf[0][b], Mf[1][b], Mf[2][b]]) for b in range(3)] for a in range(3)]
        A_rr = [[_dot(RM[a], [R[b, 0], R[b, 1], R[b, 2]]) for b in range(3)] for a in range(3)]  # R M R^T
        c = Rrow(acc.m)
        zero = jnp.zeros_like(acc.W)
        A_rt = [[zero, -c[2], c[1]], [c[2], zero, -c[0]], [-c[1], c[0], zero]]  # [R m]x
        A_tt = [[acc.W if a == b else zero for b in range(3)] for a in range(3)]
        rows = [A_rr[a] + A_rt[a] for a in range(3)] + [[A_rt[b][a] for b in range(3)] + A_tt[a] for a in range(3)]
        return Rrow(acc.g_rot) + Rrow(acc.g_t), rows

    def normal_equations(s, blocks, d):
        R, t = _rotation(s), s[9:]
        group_sums, groups = [], []
        for g, x in enumerate(blocks):
            sums, g_k, D, b_rot, b_t = jax.vmap(lambda xm, dm, g=g: block(g, xm, dm, R, t, True))(x, d["blocks"][g])
            group_sums.append(sums)
            # the block's shared rows: R (sum w P x dP) and R (sum w dP), rotation then translation
            rot = lambda v: small_sum(R[None, None] * v[:, :, None], 3)  # noqa: E731  (c, n, 3, N) -> R v
            Bk = jnp.moveaxis(jnp.concatenate([rot(b_rot), rot(b_t)], 2), 2, 1)  # (c, 6, n, N)
            groups.append((g_k, Bk, D))
        # the entries into buffers, then stacked (else each of the Schur complement's
        # entries recomputes the sums and R M R^T it reads, in scalar concatenating fusions)
        g_s, rows = computed_once(live, shared_rows, shared_sums(d, R, t), group_sums, R)
        return jnp.stack(g_s), jnp.stack([jnp.stack(r) for r in rows]), groups

    return ArrowProblem(normal_equations, cost, _retract, 6, HAND_GROUPS)


def _arrow_data(thumb_lengths, finger_lengths, bases, y, w, prior, prior_weight, layout, shared_model, offsets):
    """Per frame, each block's own slice of the data (member axis first), so the core maps
    over members instead of indexing by a traced member. An empty slot reads a zero point
    of zero weight."""
    n, m = y.shape[0], y.shape[1]
    ye = jnp.concatenate([y, jnp.zeros((n, 1, 3), y.dtype)], 1)
    we = jnp.concatenate([w, jnp.zeros((n, 1), w.dtype)], 1)
    ti = np.asarray(layout.thumb, int).reshape(-1) % (m + 1)
    fi = np.asarray(layout.fingers, int).reshape(4, -1) % (m + 1)
    pw = jnp.broadcast_to(prior_weight, (n,))
    thumb = {"lengths": jnp.broadcast_to(thumb_lengths, (n, 1, 3)), "base": jnp.broadcast_to(bases[:1], (n, 1, 4, 4)),
             "points": ye[:, None, ti], "w": we[:, None, ti], "prior": prior[:, None, :4], "prior_weight": pw[:, None]}
    fingers = {"lengths": jnp.broadcast_to(finger_lengths, (n, 4, 4)), "base": jnp.broadcast_to(bases[1:], (n, 4, 4, 4)),
               "points": ye[:, fi], "w": we[:, fi], "prior": prior[:, 4:].reshape(n, 4, 5),
               "prior_weight": jnp.broadcast_to(pw[:, None], (n, 4))}
    if offsets is not None:
        thumb["offsets"] = jnp.broadcast_to(offsets[0], (n, 1) + offsets[0].shape)
        fingers["offsets"] = jnp.broadcast_to(offsets[1], (n,) + offsets[1].shape)
    si = np.asarray(layout.shared, int).reshape(-1)
    shared = {"model": jnp.broadcast_to(shared_model, (n,) + shared_model.shape), "points": y[:, si],
              "w": w[:, si]}
    return dict(shared, blocks=(thumb, fingers))


def _kabsch(model, y, w):
    """Weighted rigid fit ``y ~ R model + t`` of ``(n, 3)`` point sets; returns (R, t)."""
    wsum = jnp.maximum(jnp.sum(w), 1e-30)
    mc = jnp.sum(w[:, None] * model, 0) / wsum
    yc = jnp.sum(w[:, None] * y, 0) / wsum
    H = ((model - mc[None]) * w[:, None]).T @ (y - yc[None])
    U, _S, Vt = jnp.linalg.svd(H)
    d = jnp.sign(jnp.linalg.det(Vt.T @ U.T))
    d = jnp.where(d == 0, 1.0, d)
    R = Vt.T @ jnp.diag(jnp.stack([jnp.ones_like(d), jnp.ones_like(d), d])) @ U.T
    return R, yc - R @ mc


def _wrist_fit(model, y, w, fixed):
    """The wrist pose ``(R, t)`` of one frame: a ``_kabsch`` fit of the points ``fixed``
    in the wrist frame (indices into ``model``, ``y (n, 3)``), or of all points where
    fewer than 3 of those are present (a rough start). One weighted fit either way: the
    other points weigh 0 (one 3x3 SVD per frame, not two)."""
    fixed = np.asarray(fixed, int).reshape(-1)
    enough = jnp.sum(w[fixed] > 0) >= 3
    return _kabsch(model, y, jnp.where(enough & ~np.isin(np.arange(y.shape[0]), fixed), 0.0, w))


def _segment_joint_angles(u, v):
    """Joint angles of a planar chain from its link ends ``(u, v)`` (from its origin): the
    first segment's absolute angle, then each segment's angle relative to the previous."""
    zero = jnp.zeros(1, u.dtype)
    absolute = jnp.arctan2(jnp.diff(jnp.concatenate([zero, v])), jnp.diff(jnp.concatenate([zero, u])))
    return jnp.concatenate([absolute[:1], wrap_angle(jnp.diff(absolute))])


def _seed(thumb_lengths, finger_lengths, bases, side, y, w, prior, lower, upper):
    """One frame: closed-form wrist pose and angles (see the module docstring)."""
    rest = _keypoints_from_angles(thumb_lengths, finger_lengths, bases, prior, side)
    present = w > 0
    R, t = _wrist_fit(rest, y, w, PALM_POINTS)  # the palm points against the resting hand's
    p_wrist = (y - t[None]) @ R  # R^T (y - t): the points in the wrist frame
    mirror = _mirror_vector(side, y.dtype)
    q = prior
    for k in range(5):
        B = bases[k]
        idx = BLOCK_POINTS[k]
        pb = (p_wrist[idx] - B[None, :3, 3]) @ B[:3, :3]  # base frame
        pb = pb * mirror[None]  # S, for a left hand
        if k == 0:
            far = pb[2]
            t1 = jnp.arctan2(far[1], far[0])
            u = jnp.cos(t1) * pb[:, 0] + jnp.sin(t1) * pb[:, 1]
            ang = jnp.concatenate([t1[None], _segment_joint_angles(u, pb[:, 2])])
        else:
            m = pb[0]
            t1 = jnp.arctan2(m[1], m[0])
            c1, s1 = jnp.cos(t1), jnp.sin(t1)
            rel = pb[1:] - m[None]
            rel = jnp.stack([c1 * rel[:, 0] + s1 * rel[:, 1], -s1 * rel[:, 0] + c1 * rel[:, 1], rel[:, 2]], -1)
            tot = jnp.sum(rel, 0)
            sg = jnp.where(tot[0] < 0, -1.0, 1.0).astype(y.dtype)  # principal branch of the abduction
            t2 = jnp.arctan2(sg * tot[2], sg * tot[0])
            u = jnp.cos(t2) * rel[:, 0] + jnp.sin(t2) * rel[:, 2]
            ang = jnp.concatenate([jnp.stack([t1, t2]), _segment_joint_angles(u, rel[:, 1])])
        full = jnp.all(present[idx])
        q = q.at[_SL[k]].set(jnp.where(full, ang, prior[_SL[k]]))
    q = jnp.clip(q, lower, upper)
    return jnp.concatenate([R.ravel(), t]), q


def _palm_seed(y, w, prior, layout, model_at_prior):
    """One frame: the wrist pose by a Kabsch fit of the points fixed in the wrist frame
    (all points against the model at the prior when fewer than 3 are present); the
    angles at the prior. ``model_at_prior``: the layout's points at the prior."""
    R, t = _wrist_fit(model_at_prior, y, w, layout.shared)
    return jnp.concatenate([R.ravel(), t]), prior


def _median_present(x, present):
    """``np.nanmedian`` of each row of ``x (N, m)`` over its ``present`` entries that are
    not NaN (NaN for a row without any), exactly, from each entry's rank among them:
    ``jnp.nanmedian`` sorts the rows (12 ms of a 350 ms keypoint solve of 8,192 frames,
    measured). The ranks come from one ``(m, m, N)`` comparison (an entry per pair, not
    per pair an operation: the unrolled form was a fifth of the solver's program)."""
    present = present & ~jnp.isnan(x)
    v = jnp.where(present, x, jnp.inf).T  # (m, N): absent entries rank last
    m = v.shape[0]
    index = np.arange(m)
    # before[i, j]: entry j comes before entry i (smaller, or equal and earlier)
    earlier = jnp.asarray(index[None, :, None] < index[:, None, None])
    before = (v[None] < v[:, None]) | ((v[None] == v[:, None]) & earlier)
    rank = jnp.sum(before, 1, dtype=jnp.int32)  # a permutation of 0..m-1 per frame
    count = jnp.sum(present, -1)

    def at_rank(r):  # the one entry of rank r (-inf where none: r < 0, a row without any)
        return jnp.max(jnp.where(rank == r[None], v, -jnp.inf), 0)

    middle = 0.5 * (at_rank((count - 1) // 2) + at_rank(count // 2))
    return jnp.where(count > 0, middle, jnp.nan)


@functools.partial(jit, static_argnames=("layout", "seed", "native"))
def _solve_jit(thumb_lengths, finger_lengths, bases, y, w, prior, s0, q0, prior_weight, lower, upper, poor_fit_mm,
               shared_model, offsets, warm, max_steps, restart_at, side, *, layout, seed, native=False):
    """``seed``: ``"keypoints"`` (the closed-form keypoint seed) or ``"palm"`` (the palm
    points' Kabsch fit), used unless ``warm`` (a traced bool: start at ``s0``, ``q0``);
    ``max_steps``, ``restart_at`` (``solve_arrow``'s) traced ints; ``side`` a traced sign
    (``side_sign``: one program for both hands). ``native``: the points through the native
    kernel (``_native_usable``: float32 or float64 keypoints, or markers of a set within
    its sizes)."""
    if native:
        params = jnp.stack([prior_weight, poor_fit_mm]).astype(y.dtype)
        flags = jnp.stack([jnp.asarray(x).astype(jnp.int32) for x in (warm, max_steps, restart_at)])
        args = (thumb_lengths, finger_lengths, bases, side, y, w, prior, q0, s0, lower, upper, params, flags)
        if layout is KEYPOINT_LAYOUT:
            return _native_kernel.on_cpu(_NATIVE_KEYPOINTS, _keypoints_xla, *args)
        kernel, fallback = _native_markers(layout)
        return _native_kernel.on_cpu(kernel, fallback, *args, shared_model, *offsets)
    return _solve_xla(thumb_lengths, finger_lengths, bases, y, w, prior, s0, q0, prior_weight, lower, upper,
                      poor_fit_mm, shared_model, offsets, warm, max_steps, restart_at, side, layout=layout, seed=seed)


def _solve_xla(thumb_lengths, finger_lengths, bases, y, w, prior, s0, q0, prior_weight, lower, upper, poor_fit_mm,
               shared_model, offsets, warm, max_steps, restart_at, side, *, layout, seed):
    """``_solve_jit``'s XLA program (every dtype, layout and platform)."""
    dtype = y.dtype
    present = jnp.all(jnp.isfinite(y), -1) & (w > 0)
    y0 = jnp.where(present[..., None], y, 0.0)
    w0 = jnp.where(present, w, 0.0)
    leaves = (thumb_lengths, finger_lengths, bases)

    def cold(_start):
        if seed == "keypoints":
            return jax.vmap(lambda a, b, c: _seed(*leaves, side, a, b, c, lower, upper))(y0, w0, prior)
        at_prior = _layout_points(*leaves, prior, side, layout, shared_model, offsets)
        s, q = jax.vmap(lambda a, b, c, d: _palm_seed(a, b, c, layout, d))(y0, w0, prior, at_prior)
        return s, jnp.clip(q, lower[None], upper[None])

    s0, q0 = jax.lax.cond(warm, lambda start: start, cold, (s0, q0))
    data = _arrow_data(*leaves, y0, w0, prior, prior_weight, layout, shared_model, offsets)
    prob = _problem(side, layout.frames, max_steps >= 0)
    sol = solve_arrow(prob, s0, hand_blocks(q0), data, hand_blocks(lower), hand_blocks(upper), max_steps=max_steps,
                      restart_at=restart_at)
    q = hand_angles(sol.blocks)
    R = sol.shared[:, :9].reshape(-1, 3, 3)
    t = sol.shared[:, 9:]
    model = jnp.einsum("nij,nkj->nki", R, _layout_points(*leaves, q, side, layout, shared_model, offsets)) + t[:, None]
    resid = jnp.where(present, small_norm(model - y0) * 1000.0, jnp.nan)
    median = _median_present(resid, present)
    # a frame that cannot be a hand in metres: too few points, or bones of implausible size
    n_present = jnp.sum(present, -1)
    # its extent: the largest distance of a point from the points' centroid (a hand: 5-25 cm)
    centroid = jnp.sum(y0, 1) / jnp.maximum(n_present, 1)[:, None].astype(dtype)
    extent = jnp.max(jnp.where(present, small_norm(y0 - centroid[:, None]), 0.0), -1)
    sane = (n_present >= MIN_POINTS) & (extent < 0.5) & (extent > 0.01)
    code = jnp.where(~sane, INVALID_INPUT,
                     jnp.where(median > poor_fit_mm, UNREACHABLE, sol.result))
    bottom = jnp.broadcast_to(jnp.asarray([0, 0, 0, 1], dtype), (q.shape[0], 1, 4))
    wrist = jnp.concatenate([jnp.concatenate([R, t[..., None]], -1), bottom], -2)
    q = jnp.where(sane[:, None], q, jnp.nan)
    wrist = jnp.where(sane[:, None, None], wrist, jnp.nan)
    return q, wrist, resid, code.astype(jnp.int32), sol.iterations, sol.cost


def _keypoints_xla(thumb_lengths, finger_lengths, bases, side, y, w, prior, q0, s0, lower, upper, params, flags):
    """The native kernel's arguments through ``_solve_xla`` (its oracle, and the path of
    other platforms and of a ``vmap`` over what the batch shares): ``params`` the prior's
    weight and the poor-fit threshold (mm), ``flags`` warm, the step count and the step of
    the restart."""
    return _solve_xla(thumb_lengths, finger_lengths, bases, y, w, prior, s0, q0, params[0], lower, upper, params[1],
                      _keypoint_shared_model(bases), None, flags[0] != 0, flags[1], flags[2], side,
                      layout=KEYPOINT_LAYOUT, seed="keypoints")


def _native_keypoints():
    """``_keypoints_xla`` through the native kernel (``_native/solve_keypoints.inc``: the
    seed, the arrow LM and the result on SIMD lanes, float32 or float64, CPU: a call
    compiles a program of one custom call, where XLA's takes seconds per batch size (7-10 s
    in float64 on 2 cores), and every 4 to 16 frames stop on their own instead of the
    batch running until its slowest frame).

    Batching: a ``vmap`` over the per-frame inputs (points, weights, priors, warm starts)
    folds into the kernel's batch; one over anything the batch shares runs the XLA
    program. Derivatives (forward mode) are the XLA program's."""

    def kernel(*args):
        _native_kernel.available()  # loaded and registered before a program names it
        y = args[4]
        target = _native_kernel.target_for(_native_kernel.KEYPOINTS_TARGET, y.dtype)
        return jax.ffi.ffi_call(target, _point_outputs(y.shape[0], N_KEYPOINTS, y.dtype))(*args)

    return _with_rules(kernel, _keypoints_xla)


def _point_outputs(n, m, dtype):
    """The point kernels' results for ``n`` frames of ``m`` points: angles, wrist frames,
    residuals (mm), result codes, accepted steps, costs (``dtype``, the codes and steps int32)."""
    i32 = jnp.int32
    return (jax.ShapeDtypeStruct((n, 24), dtype), jax.ShapeDtypeStruct((n, 4, 4), dtype),
            jax.ShapeDtypeStruct((n, m), dtype), jax.ShapeDtypeStruct((n,), i32), jax.ShapeDtypeStruct((n,), i32),
            jax.ShapeDtypeStruct((n,), dtype))


def _with_rules(kernel, fallback):
    """A point kernel with its batching rule (a ``vmap`` over the per-frame inputs, the
    arguments 4-8: points, weights, priors, the warm start, folds into its batch) and
    ``fallback``'s derivatives (forward mode)."""
    solve = jax.custom_jvp(_native_kernel.batched_kernel(kernel, fallback, per_row=slice(4, 9)))

    @solve.defjvp
    def _solve_jvp(primals, tangents):
        return jax.jvp(fallback, primals, tangents)

    return solve


_NATIVE_KEYPOINTS = _native_keypoints()


@functools.lru_cache(maxsize=64)
def _native_markers(layout):
    """``(kernel, fallback)`` of one marker layout: ``_solve_xla`` on it through the native
    kernel (``_native/solve_markers.inc``: the keypoint kernel's LM, sums and answer on the
    layout's points, read as data, and the palm seed), with ``_with_rules``' batching and
    derivatives. Their arguments: the keypoint kernel's, then the palm points in
    the wrist frame ``(n_palm, 3)`` and the slots' offsets (``_marker_layout``)."""
    ints, palm_rows, offset_rows = _native_marker_layout(layout)
    m = layout.n_points
    pad = _native_kernel.MAX_MARKERS - m

    def fallback(thumb_lengths, finger_lengths, bases, side, y, w, prior, q0, s0, lower, upper, params, flags,
                 shared_model, thumb_offsets, finger_offsets):
        return _solve_xla(thumb_lengths, finger_lengths, bases, y, w, prior, s0, q0, params[0], lower, upper, params[1],
                          shared_model, (thumb_offsets, finger_offsets), flags[0] != 0, flags[1], flags[2], side,
                          layout=layout, seed="palm")

    def kernel(*args):
        _native_kernel.available()  # loaded and registered before a program names it
        y, w, shared_model, thumb_offsets, finger_offsets = args[4], args[5], args[13], args[14], args[15]
        n, dtype = y.shape[0], y.dtype
        floats = _native_layout_floats(shared_model, thumb_offsets, finger_offsets, palm_rows, offset_rows, dtype)
        y = jnp.concatenate([y, jnp.full((n, pad, 3), jnp.nan, dtype)], 1)
        w = jnp.concatenate([w, jnp.zeros((n, pad), dtype)], 1)
        out = _point_outputs(n, _native_kernel.MAX_MARKERS, dtype)
        target = _native_kernel.target_for(_native_kernel.MARKERS_TARGET, dtype)
        res = jax.ffi.ffi_call(target, out)(*args[:4], y, w, *args[6:13], jnp.asarray(ints), floats)
        return res[:2] + (res[2][:, :m],) + res[3:]

    return _with_rules(kernel, fallback), fallback


def _native_usable(dtype, layout, offsets) -> bool:
    """Whether ``_solve_jit`` runs the native kernel: keypoints, or markers of a set within
    the marker kernel's sizes, float32 or float64."""
    if dtype not in (jnp.float32, jnp.float64) or not _native_kernel.available():
        return False
    if layout is KEYPOINT_LAYOUT:
        return offsets is None
    return offsets is not None and _native_layout_fits(layout)


_COMMON_ARGS = """weights: ``(*, M)`` or ``(M,)`` per-point weights >= 0 (a confidence, or a
            robust loss's weights; default 1). Residuals are in metres times sqrt(weight).
        q0, wrist0: ``(*, 24)`` and ``(*, 4, 4)`` a warm start (both, e.g. the previous
            frame's solution); default: the closed-form seed.
        prior: ``(*, 24)`` or ``(24,)`` posture the redundant directions are resolved
            towards (default: ``resting_prior``); ``prior_weight`` its weight, metres per
            radian (small: it only decides what the points leave open; larger values make
            it a temporal prior).
        limits: joint limits (active Table III ranges by default).
        max_steps: LM steps at most per frame.
        poor_fit_mm: a frame whose median residual exceeds this is reported as
            unreachable (result 2), converged or not."""


def solve_keypoints(geometry: HandGeometry, points: Real[ArrayLike, "*batch 21 3"], *, weights=None, q0=None,
                    wrist0=None, prior=None, prior_weight: float = 1e-5, limits: JointLimits | None = None, max_steps: int = 40,
                    poor_fit_mm: float = 15.0) -> KeypointSolution:
    """Joint angles and wrist pose of a hand from its 21 keypoints, for whole batches.

    Args:
        geometry: the hand (its ``side`` says which hand the points are).
        points: ``(*, 21, 3)`` metres, ``KEYPOINT_NAMES`` order, in any frame (camera,
            world, device); NaN marks a missing point.
        {common}

    Returns:
        ``KeypointSolution``; never raises for a frame that failed: its ``result`` says why.
    """
    return _solve_keypoints(geometry, points, weights, q0, wrist0, prior, prior_weight, limits, max_steps, poor_fit_mm)


def _solve_keypoints(geometry, points, weights=None, q0=None, wrist0=None, prior=None, prior_weight=1e-5, limits=None,
                     max_steps=40, poor_fit_mm=15.0, native=True) -> KeypointSolution:
    """``solve_keypoints``; ``native`` as ``_solve_points``."""
    check_geometry(geometry)
    y = _check_points(points, N_KEYPOINTS, "points", "KEYPOINT_NAMES order")
    xp = jnp if any_traced(y, geometry.bases) else np
    shared_model = _keypoint_shared_model(xp.asarray(geometry.bases, y.dtype), xp)
    return _solve_points(geometry, y, KEYPOINT_LAYOUT, shared_model, None, "keypoints", weights, q0, wrist0, prior,
                         prior_weight, limits, max_steps, poor_fit_mm, native)


def solve_markers(geometry: HandGeometry, markers: Real[ArrayLike, "*batch markers 3"], marker_set: MarkerSet, *,
                  weights=None, q0=None, wrist0=None, prior=None, prior_weight: float = 1e-5, limits: JointLimits | None = None, max_steps: int = 40,
                  poor_fit_mm: float = 15.0) -> KeypointSolution:
    """Joint angles and wrist pose of a hand from motion-capture markers at known
    offsets on its segments (``MarkerSet``), for whole batches.

    Args:
        geometry: the hand (its ``side`` says which hand the markers are on).
        markers: ``(*, M, 3)`` metres, in ``marker_set.names`` order, in the capture
            system's frame; NaN marks an occluded marker.
        marker_set: the markers' segments and offsets (``fitting.fit_markers`` fits the
            offsets). Palm markers fix the wrist pose; at least 3 are needed for the seed.
        {common}

    Returns:
        ``KeypointSolution`` (``residual_mm (*, M)``); never raises for a frame that
        failed: its ``result`` says why. Without a warm start the angles start at the
        prior, so a sequence is best solved with the previous frames' solution.
    """
    check_geometry(geometry)
    if not isinstance(marker_set, MarkerSet):
        raise TypeError(f"marker_set must be a MarkerSet, got {type(marker_set).__name__}")
    y = _check_points(markers, len(marker_set), "markers", "marker_set.names order")
    if not isinstance(marker_set.offsets, jax.core.Tracer) and not np.isfinite(np.asarray(marker_set.offsets)).all():
        raise ValueError("marker_set.offsets must be finite (fitting.fit_markers places unknown ones)")
    layout, palm, offsets = _marker_layout(marker_set.segments, marker_set.offsets)
    xp = jnp if any_traced(y, marker_set.offsets) else np  # eagerly NumPy up to the compiled call
    offsets = tuple(xp.asarray(o, y.dtype) for o in offsets)
    palm = _palm_points(xp.asarray(palm, y.dtype), geometry.side)
    return _solve_points(geometry, y, layout, palm, offsets, "palm", weights, q0, wrist0, prior, prior_weight, limits,
                         max_steps, poor_fit_mm)


solve_keypoints.__doc__ = solve_keypoints.__doc__.replace("{common}", _COMMON_ARGS)
solve_markers.__doc__ = solve_markers.__doc__.replace("{common}", _COMMON_ARGS)


def _check_points(points, m, name, order):
    y = as_float_array(points, name, host=True)  # NumPy stays NumPy up to the compiled call
    if y.ndim < 2 or y.shape[-2:] != (m, 3):
        raise ValueError(f"{name} must have shape (..., {m}, 3) ({order}, metres), got {tuple(y.shape)}")
    return y


def _solve_points(geometry, y, layout, shared_model, offsets, seed_kind, weights, q0, wrist0, prior, prior_weight,
                  limits, max_steps, poor_fit_mm, native=True) -> KeypointSolution:
    """The batch around ``_solve_jit``: per-frame arguments, buckets, the second pass.
    ``native`` False: the XLA program even where the native kernel would run
    (``RealTimeHand(native=False)``, comparisons)."""
    if max_steps < 1:
        raise ValueError("max_steps must be >= 1")
    m = layout.n_points
    batch = y.shape[:-2]
    n = int(np.prod(batch)) if batch else 1
    dtype = y.dtype
    leaves = (geometry.thumb_lengths, geometry.finger_lengths, geometry.bases)
    inputs = (y, weights, q0, wrist0, prior, shared_model, offsets, *leaves)
    traced = any_traced(*inputs)
    # Eagerly, everything around the compiled solver is NumPy: a JAX op on the host side
    # would compile a small program for every new batch size of a stream.
    xp = jnp if traced else np
    y = y if traced else np.asarray(y)
    limits = limits or joint_limits("active")
    lower, upper = xp.asarray(limits.lower, dtype), xp.asarray(limits.upper, dtype)

    def per_frame(x, shape, name, default):
        if x is None:
            return xp.broadcast_to(xp.asarray(default, dtype), (n,) + shape)
        x = as_float_array(x, name, host=not traced)  # eagerly NumPy: no small programs to compile
        x = x.astype(dtype) if traced else np.asarray(x).astype(dtype, copy=False)
        try:
            return xp.broadcast_to(x, batch + shape).reshape((n,) + shape)
        except ValueError:
            raise ValueError(f"{name} must have shape {shape} or (*batch, {', '.join(map(str, shape))}), "
                             f"got {tuple(x.shape)}") from None

    w = per_frame(weights, (m,), "weights", 1.0)
    if weights is not None and not traced and bool(np.any(w < 0)):
        raise ValueError("weights must be >= 0")
    pr = per_frame(None if prior is None else check_angles(prior, "prior", host=not traced), (24,), "prior",
                   resting_prior(limits))
    if n == 0:
        z = jnp.zeros(batch, dtype)
        return KeypointSolution(jnp.zeros(batch + (24,), dtype), jnp.zeros(batch + (4, 4), dtype),
                                jnp.zeros(batch + (m,), dtype), z.astype(jnp.int32), z.astype(jnp.int32), z)
    if (q0 is None) != (wrist0 is None):
        raise ValueError("a warm start needs both q0 and wrist0")
    warm = q0 is not None
    if not warm:
        s0 = xp.zeros((n, 12), dtype)
        qs = xp.zeros((n, 24), dtype)
    else:
        qs = xp.clip(per_frame(check_angles(q0, "q0", host=not traced), (24,), "q0", 0.0), lower[None], upper[None])
        W = per_frame(wrist0, (4, 4), "wrist0", 0.0)
        s0 = xp.concatenate([W[:, :3, :3].reshape(n, 9), W[:, :3, 3]], -1)
    # eagerly NumPy: the compiled call transfers them, with nothing dispatched before it
    leaves = tuple(xp.asarray(x, dtype) for x in leaves)
    y = y.reshape(n, m, 3)
    consts = (xp.asarray(prior_weight, dtype), lower, upper, xp.asarray(poor_fit_mm, dtype), shared_model, offsets)
    # In XLA every frame of a batch runs until the slowest is done, so a first pass stops
    # at FIRST_PASS_STEPS and only the frames still going continue, in batches of one size
    # (STRAGGLER_BUCKET; a first pass of up to SAME_PROGRAM_BUCKET frames: its own, so one
    # program serves both passes) (eager calls only: under a user's jit all frames run
    # the full count in one pass).
    # A batch smaller than that size runs in one pass too: a second pass would cost it a
    # second program (compiling takes seconds) and more frames of work than it has. The
    # native kernel runs one pass: each SIMD block of frames stops when its own are done.
    # A second pass starts its LM afresh (its damping at the initial value), and where the
    # points leave a direction nearly free that moves the answer (up to 0.08 rad in
    # float64), so a single pass restarts its damping at FIRST_PASS_STEPS too: a frame's
    # answer is the same however it was batched, on either path.
    # A first pass judges no frame unreachable (its threshold infinite), so that the frames
    # still going continue whatever their fit so far, as in one pass; the frames it ends
    # are judged after it, by the same rule (their median residual, _median_present's).
    native = native and _native_usable(dtype, layout, offsets)
    one_pass = native or traced or bucket_size(n) < STRAGGLER_BUCKET
    first = int(max_steps) if one_pass else min(int(max_steps), FIRST_PASS_STEPS)
    two_passes = not traced and first < max_steps
    first_consts = consts[:3] + (xp.asarray(np.inf, dtype),) + consts[4:] if two_passes else consts
    # (a two-pass run's first pass ends at that step: its second pass is the restart)
    res = _bucketed(leaves, y, w, pr, s0, qs, first_consts, geometry.side, layout, seed_kind, warm, first,
                    -1 if two_passes else FIRST_PASS_STEPS, xp=xp, native=native)
    key = (np.dtype(dtype).str, layout, seed_kind)  # the configuration (_second_pass_bucket)
    if not (native or traced) and bucket_size(n) == STRAGGLER_BUCKET:
        _padded_pass_s[key] = None  # this first pass compiled the stragglers' program
    q, wrist, resid, code, iters, cost = res
    if two_passes:
        q, wrist, resid, code, iters, cost = (np.array(x) for x in res)  # writable copies
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # a row without residuals: NaN, not unreachable
            poor = np.nanmedian(resid, 1) > np.asarray(poor_fit_mm, resid.dtype)  # the program's comparison
        code[poor & (code == SUCCESS)] = UNREACHABLE
        again = np.flatnonzero(code == MAX_STEPS)
        if again.size:
            s1 = np.concatenate([wrist[again, :3, :3].reshape(-1, 9), wrist[again, :3, 3]], -1)
            # each frame's answer is its own (the batch is elementwise), whatever it is padded to
            size = _second_pass_bucket(bucket_size(n), key)
            start = time.perf_counter()
            parts = [_bucketed(leaves, y[c], w[c], pr[c], s1[i:i + size], q[c], consts, geometry.side, layout,
                               seed_kind, True, int(max_steps) - first, -1, at_least=size, xp=np)
                     for i in range(0, again.size, size)
                     for c in [again[i:i + size]]]
            more = [np.concatenate(x) for x in zip(*parts)]
            _spent_on_padding(key, size, time.perf_counter() - start)
            for a, b in zip((q, wrist, resid, code, cost), (more[0], more[1], more[2], more[3], more[5])):
                a[again] = b
            iters[again] += more[4]
    tails = ((24,), (4, 4), (m,), (), (), ())
    if traced:
        return KeypointSolution(*(x.reshape(batch + tail) for x, tail in zip((q, wrist, resid, code, iters, cost), tails)))
    return KeypointSolution(*shaped_outputs((q, wrist, resid, code, iters, cost), n, batch, tails))
