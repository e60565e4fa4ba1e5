"""The closed-form seed of ``solve_ik`` for fingertip positions: each finger a planar
chain whose last joint follows the previous by a coupling ratio, solved by bisection on
its reach, for a few ratios and CMC values; the best candidate per finger starts the LM."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ._fk import _may_mirror, _mirror_vector
from ._lm import computed_once
from ._names import FINGER_SLICES, FINGERS
from ._trig import atan2, sincos, wrap_angle

_SL = [FINGER_SLICES[f] for f in FINGERS]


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
    return atan2(py, px) - atan2(y, x), b, jnp.abs(jnp.sqrt(x * x + y * y) - jnp.sqrt(r2))


_SEED_RATIOS = (0.2, 1.2)  # tried beside the table's ratio; the best-scoring seed wins
_SEED_CMC = (0.0, 0.5, 1.0)  # CMC candidates, as fractions of its range


def _seed_from_positions(geo, targets, lower, upper, side, ratios, live):
    """(N, 5, 3) targets -> (N, 24) seed posture in the box. ``live``: a traced true
    bool (``_lm.computed_once``: each finger's candidates and scores computed once, not
    again in each of the selections that read them).

    Each finger is solved in closed form as a planar chain whose last joint follows the
    previous one by a ratio k, for several k (and CMC values); per finger, the candidate
    with the smallest limit violation plus reach mismatch is kept (ties: the first, the
    table's ratio). Candidates are computed as ``(C, N)`` arrays, the batch minor: with
    the nine candidates minor, the bisection, the stacks and the reductions over them ran
    at a fraction of the speed (measured: the seed took as long as the LM steps).
    """
    thumb_l, finger_l, bases = geo
    mirror = _mirror_vector(side, targets.dtype)
    ps = []
    for f in range(5):
        B = bases[f]
        p = (targets[:, f] - B[None, :3, 3]) @ B[:3, :3]  # base frame (R^T (t - o))
        if _may_mirror(side):
            p = p * mirror[None]
        ps.append([p[:, a][None] for a in range(3)])

    def all_candidates(ps, thumb_l, finger_l, lower, upper):
        return [_finger_candidates(f, ratios[f], p, thumb_l, finger_l, lower, upper) for f, p in enumerate(ps)]

    columns = []
    for cand, score in computed_once(live, all_candidates, ps, thumb_l, finger_l, lower, upper):
        best, chosen = score[0], [c[0] for c in cand]
        for i in range(1, score.shape[0]):  # the first of the lowest scores
            better = score[i] < best
            best = jnp.where(better, score[i], best)
            chosen = [jnp.where(better, c[i], x) for c, x in zip(cand, chosen)]
        columns += chosen
    return jnp.clip(jnp.stack(columns, -1), lower[None], upper[None])


def _finger_candidates(f, ratio, p, thumb_l, finger_l, lower, upper):
    """Finger ``f``'s candidate angles (a list over its joints of ``(C, N)``) and their
    scores ``(C, N)``, for its target ``p`` in its base frame (a list of ``(1, N)``);
    ``ratio``: its last joint's coupling ratio, the first candidate's."""
    dtype = p[0].dtype
    sl = _SL[f]
    ks = (ratio,) + _SEED_RATIOS
    if f == 0:
        L = thumb_l
        k = jnp.asarray(ks, dtype)[:, None]  # (C, 1)
        # principal branch: a thumb curled back has a negative planar reach
        sg = jnp.where(p[0] < 0, -1.0, 1.0).astype(dtype)
        t1 = atan2(sg * p[1], sg * p[0])
        px = sg * jnp.sqrt(p[0] ** 2 + p[1] ** 2)
        a, b, gap = _planar_coupled(px, p[2], L[0], L[1], L[2], k, upper[2])
        cand = [jnp.broadcast_to(t1, a.shape), wrap_angle(a), b, k * b]  # (C, N) each
    else:
        L = finger_l[f - 1]
        kk, uu = np.meshgrid(np.asarray(ks), np.asarray(_SEED_CMC), indexing="ij")
        k = jnp.asarray(kk.ravel(), dtype)[:, None]
        t1 = (lower[sl.start] + jnp.asarray(uu.ravel(), dtype) * (upper[sl.start] - lower[sl.start]))[:, None]
        c1, s1 = jnp.cos(t1), jnp.sin(t1)
        x0 = c1 * p[0] + s1 * p[1] - L[0]
        y0 = -s1 * p[0] + c1 * p[1]
        z0 = jnp.broadcast_to(p[2], x0.shape)
        # principal branch (|abduction| < 90 deg); a finger curled past its MCP has px < 0
        sg = jnp.where(x0 < 0, -1.0, 1.0).astype(dtype)
        t2 = atan2(sg * z0, sg * x0)
        px = sg * jnp.sqrt(x0 * x0 + z0 * z0)
        a, b, gap = _planar_coupled(px, y0, L[1], L[2], L[3], k, upper[sl.start + 3])
        cand = [jnp.broadcast_to(t1, a.shape), t2, wrap_angle(a), b, k * b]
    # score: radians outside the limits plus reach mismatch (as radians of a 5 cm link)
    score = sum(jnp.maximum(lower[j] - c, 0) + jnp.maximum(c - upper[j], 0)
                for j, c in zip(range(sl.start, sl.stop), cand)) + gap / 0.05
    return cand, score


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
