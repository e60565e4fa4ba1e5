"""Closed-form inverse kinematics of Tables I-II (the paper's Eqs. 3-18, re-derived).

Per finger, in its base frame (left hands unmirrored first: ``S B^-1 T S``):

* index..little, ``T = Rz(t1) Tx(L4) Ry(-t2) [Rz(phi), (px, py, 0)]``. The tip's approach
  vector is ``a = (-c1 s2, -s1 s2, c2)``, so ``t1 = atan(a_y / a_x)`` (Eq. 3) and
  ``t2 = atan2(-(c1 a_x + s1 a_y), a_z)`` (Eq. 4 prints the opposite sign and loses the
  quadrant). Then ``Ry(t2) Rz(-t1)`` strips CMC and abduction, leaving a planar
  three-link chain: ``J = P - L7 n`` (Eq. 5), the two-link triangle with PIP >= 0 gives
  PIP and MCP flexion with atan2 (both quadrants, MCP hyperextension included, so the
  paper's separate Eq. 11 branch is not needed), DIP = phi - MCP - PIP (instead of Eq. 14).
* the redundant case (MCP abduction 0, Fig. 2): the orientation no longer fixes the CMC.
  Rule: the CMC takes the value nearest to ``cmc_prior`` (0 by default) for which the
  DIP joint is reachable, a choice that always exists for a reachable pose. For
  ``|sin t2| < 1e-6`` the CMC blends smoothly from the orientation's value to the rule's,
  so the answer is continuous in the pose (the pose is then reproduced to ~1e-7).
* thumb, ``T = Rz(t1) Rx(pi/2) [Rz(phi), (px, py, 0)]``: the third axis is
  ``(s1, -c1, 0)``, so ``t1 = atan2(a_x, -a_y)`` (Eq. 15 uses the position and fails when
  the thumb points back); ``x1 = (r1^2 - L1^2 - L2^2) / (2 L1 L2)`` (Eq. 16 prints ``r1``);
  IP = phi - TMC - MCP with phi from the full rotation (Eq. 18's ``atan2(n_z, ...)`` loses
  the quadrant beyond 90 degrees).

Each result is checked by forward kinematics: ``valid`` is False where the pose is not
reproduced (a target the finger cannot reach).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from ._fk import _fingertip_poses_core
from ._geometry import MIRROR, HandGeometry
from ._validate import check_finite, check_geometry, check_last_axes

REDUNDANCY_EPS = 1e-6  # |sin(MCP abduction)| below this: CMC blends towards the redundancy rule


def _inv_rigid(T):
    R = T[..., :3, :3]
    Rt = jnp.swapaxes(R, -1, -2)
    p = -jnp.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    top = jnp.concatenate([Rt, p[..., None]], -1)
    bottom = jnp.broadcast_to(jnp.asarray([0, 0, 0, 1], T.dtype), T.shape[:-2] + (1, 4))
    return jnp.concatenate([top, bottom], -2)


def _two_link(jx, jy, La, Lb):
    """Planar two-link IK with the second angle >= 0. Returns (first, second, reach_ok)."""
    r2 = jx * jx + jy * jy
    c = (r2 - La * La - Lb * Lb) / (2 * La * Lb)
    ok = jnp.abs(c) <= 1 + 1e-6  # the forward-kinematics check below is the real test
    second = jnp.arccos(jnp.clip(c, -1.0, 1.0))
    first = jnp.arctan2(jy, jx) - jnp.arctan2(Lb * jnp.sin(second), La + Lb * jnp.cos(second))
    return first, second, ok


def _wrap(a):
    return jnp.arctan2(jnp.sin(a), jnp.cos(a))


def _finger_ik(T, L, cmc_prior):
    """T (..., 4, 4) in the finger's base frame; L (4,). Returns q (..., 5), reach_ok (...)."""
    R, p = T[..., :3, :3], T[..., :3, 3]
    ax, ay, az = R[..., 0, 2], R[..., 1, 2], R[..., 2, 2]
    sab = jnp.sqrt(ax * ax + ay * ay)  # = |sin(t2)|
    redundant = sab < REDUNDANCY_EPS
    # Eq. 3 with the quadrant kept in (-pi/2, pi/2]: sign of a_x folds into the sine of t2
    sgn = jnp.where(ax < 0, -1.0, 1.0).astype(T.dtype)
    exact_zero = sab == 0
    t1_orient = jnp.arctan2(sgn * jnp.where(exact_zero, 0.0, ay), sgn * jnp.where(exact_zero, 1.0, ax))
    # redundant case: nearest CMC to the prior for which the DIP joint is reachable
    L4, L5, L6, L7 = L[0], L[1], L[2], L[3]
    phi_tot = jnp.arctan2(R[..., 1, 0], R[..., 0, 0])  # t1 + flexions when t2 = 0
    jx, jy = p[..., 0] - L7 * jnp.cos(phi_tot), p[..., 1] - L7 * jnp.sin(phi_tot)
    rho = jnp.sqrt(jx * jx + jy * jy)
    psi = jnp.arctan2(jy, jx)
    denom = jnp.maximum(2 * rho * L4, 1e-30)
    c_far = (rho * rho + L4 * L4 - (L5 + L6) ** 2) / denom  # cos(psi - t1) >= c_far
    c_near = (rho * rho + L4 * L4 - (L5 - L6) ** 2) / denom  # cos(psi - t1) <= c_near
    d_min = jnp.arccos(jnp.clip(c_near, -1.0, 1.0))
    d_max = jnp.arccos(jnp.clip(c_far, -1.0, 1.0))
    delta = _wrap(cmc_prior - psi)
    mag = jnp.clip(jnp.abs(delta), d_min, d_max)
    t1_red = psi + jnp.where(delta < 0, -mag, mag)
    # blend over |sin t2| < REDUNDANCY_EPS so the answer is continuous in the pose
    wgt = jnp.clip(sab / REDUNDANCY_EPS, 0.0, 1.0) ** 2
    t1 = jnp.where(redundant, t1_orient + (1 - wgt) * _wrap(t1_red - t1_orient), t1_orient)
    c1, s1 = jnp.cos(t1), jnp.sin(t1)
    t2 = jnp.arctan2(-(c1 * ax + s1 * ay), az)
    c2, s2 = jnp.cos(t2), jnp.sin(t2)
    # strip CMC and abduction: p' = Ry(t2) (Rz(-t1) p - [L4, 0, 0])
    x0, y0 = c1 * p[..., 0] + s1 * p[..., 1] - L4, -s1 * p[..., 0] + c1 * p[..., 1]
    z0 = p[..., 2]
    px, py = c2 * x0 + s2 * z0, y0
    # planar orientation: first column of Ry(t2) Rz(-t1) R
    n0x = c1 * R[..., 0, 0] + s1 * R[..., 1, 0]
    n0y = -s1 * R[..., 0, 0] + c1 * R[..., 1, 0]
    n0z = R[..., 2, 0]
    phi = jnp.arctan2(n0y, c2 * n0x + s2 * n0z)
    t3, t4, ok = _two_link(px - L7 * jnp.cos(phi), py - L7 * jnp.sin(phi), L5, L6)
    t5 = _wrap(phi - t3 - t4)
    return jnp.stack([t1, t2, _wrap(t3), t4, t5], -1), ok


def _thumb_ik(T, L):
    R, p = T[..., :3, :3], T[..., :3, 3]
    t1 = jnp.arctan2(R[..., 0, 2], -R[..., 1, 2])
    c1, s1 = jnp.cos(t1), jnp.sin(t1)
    # Rx(-pi/2) Rz(-t1): (x, y, z) -> (c1 x + s1 y, z, -(-s1 x + c1 y))
    px, py = c1 * p[..., 0] + s1 * p[..., 1], p[..., 2]
    nx, ny = c1 * R[..., 0, 0] + s1 * R[..., 1, 0], R[..., 2, 0]
    phi = jnp.arctan2(ny, nx)
    L1, L2, L3 = L[0], L[1], L[2]
    t2, t3, ok = _two_link(px - L3 * jnp.cos(phi), py - L3 * jnp.sin(phi), L1, L2)
    t4 = _wrap(phi - t2 - t3)
    return jnp.stack([t1, _wrap(t2), t3, t4], -1), ok


@functools.partial(jax.jit, static_argnames=("side",))
def _analytic_core(thumb_lengths, finger_lengths, bases, tips, cmc_prior, side):
    dtype = tips.dtype
    bases = bases.astype(dtype)
    S = jnp.asarray(MIRROR, dtype)
    local = []
    for f in range(5):
        Binv = _inv_rigid(bases[f])
        Tl = Binv @ tips[..., f, :, :]
        if side == "left":
            Tl = S @ Tl @ S
        local.append(Tl)
    qt, ok_t = _thumb_ik(local[0], thumb_lengths.astype(dtype))
    qs, oks = [qt], [ok_t]
    for k in range(4):
        qf, okf = _finger_ik(local[k + 1], finger_lengths[k].astype(dtype), cmc_prior[..., k].astype(dtype))
        qs.append(qf)
        oks.append(okf)
    q = jnp.concatenate(qs, -1)
    # verify by forward kinematics: a pose the chain cannot produce is flagged invalid
    back = _fingertip_poses_core(thumb_lengths, finger_lengths, bases, q, side)
    tol = 1e-6 if dtype == jnp.float64 else 2e-3  # relative to finger length; radians
    scale = jnp.concatenate([jnp.sum(thumb_lengths, keepdims=True), jnp.sum(finger_lengths, -1)]).astype(dtype)
    scale = jnp.reshape(scale, (1,) * (q.ndim - 1) + (5,))
    pos_err = jnp.linalg.norm(back[..., :3, 3] - tips[..., :3, 3], axis=-1)
    rot_err = jnp.max(jnp.abs(back[..., :3, :3] - tips[..., :3, :3]), axis=(-1, -2))
    valid = (pos_err <= tol * scale) & (rot_err <= tol) & jnp.stack(oks, -1)
    return q, valid


def analytic_ik(geometry: HandGeometry, tip_poses, cmc_prior=None):
    """Closed-form IK from fingertip poses.

    Args:
        geometry: the hand.
        tip_poses: ``(*, 5, 4, 4)`` fingertip poses in the wrist frame (metres).
        cmc_prior: ``(*, 4)`` or ``(4,)`` radians, the CMC values used where the finger is
            redundant (MCP abduction 0); default 0.

    Returns:
        ``(q, valid)``: ``q (*, 24)`` radians, ``valid (*, 5)`` per finger: True where the
        angles reproduce the pose (1e-6 of the finger length in float64).
    """
    check_geometry(geometry)
    tips = check_last_axes(tip_poses, (5, 4, 4), "tip_poses", "five 4x4 fingertip poses")
    check_finite(tips, "tip_poses")
    prior = jnp.zeros(tips.shape[:-3] + (4,), tips.dtype) if cmc_prior is None else jnp.broadcast_to(
        jnp.asarray(cmc_prior, tips.dtype), tips.shape[:-3] + (4,))
    return _analytic_core(geometry.thumb_lengths, geometry.finger_lengths, geometry.bases, tips, prior, geometry.side)
