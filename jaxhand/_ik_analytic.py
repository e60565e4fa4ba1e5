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

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Real

from . import _native_kernel
from ._bucket import call_bucketed
from ._compile import jit
from ._fk import _chains_from_columns, _in_wrist_frame, _may_mirror, _mirror_chain, base_entries, side_sign
from ._geometry import HandGeometry, check_geometry
from ._trig import arccos, atan2, safe_sqrt, sincos, wrap_angle
from ._validate import any_traced, check_last_axes
from ._lm import INVALID_INPUT, SUCCESS, UNREACHABLE


class AnalyticIKResult(NamedTuple):
    """Per-element outcome of ``analytic_ik`` (unpacks as ``q, valid``).

    Attributes:
        q: ``(*, 24)`` radians (NaN for a finger whose pose is missing).
        valid: ``(*, 5)`` per finger: the angles reproduce the pose (1e-6 of the finger
            length in float64).

    ``result`` gives ``(*,)`` codes as ``solve_ik``'s (``RESULT_NAMES``): 0 every finger
    reproduced, 3 a finger's pose missing (NaN), 2 a finite pose the chain cannot take.
    """

    q: jax.Array
    valid: jax.Array

    @property
    def result(self) -> jax.Array:
        missing = jnp.isnan(self.q).any(-1)
        return jnp.where(jnp.all(self.valid, -1), SUCCESS, jnp.where(missing, INVALID_INPUT, UNREACHABLE))

REDUNDANCY_EPS = 1e-6  # |sin(MCP abduction)| below this: CMC blends towards the redundancy rule


def _two_link(jx, jy, La, Lb):
    """Planar two-link IK with the second angle >= 0. Returns (first, second, reach_ok)."""
    r2 = jx * jx + jy * jy
    c = (r2 - La * La - Lb * Lb) / (2 * La * Lb)
    # the forward-kinematics check is the real test. float32 relies on it alone: a pose
    # at the reach boundary (the redundancy rule's straight PIP) gives |c| up to 1.03,
    # and answers 0.06 mm from the pose (c is a difference of squares)
    ok = jnp.abs(c) <= 1 + 1e-6 if c.dtype == jnp.float64 else ~jnp.isnan(c)
    c = jnp.clip(c, -1.0, 1.0)
    s = safe_sqrt((1 - c) * (1 + c))  # sin(second) >= 0
    second = atan2(s, c)  # arccos(c), sharing the square root
    first = atan2(jy, jx) - atan2(Lb * s, La + Lb * c)
    return first, second, ok


def _finger_ik(R, p, L, cmc_prior):
    """Tip pose in the finger's base frame as ``R`` (3x3 nested list) and ``p`` (3 list) of
    ``(...,)`` arrays; L (4,). Returns the 5 joint angles (a list) and reach_ok (...)."""
    ax, ay, az = R[0][2], R[1][2], R[2][2]
    sab = safe_sqrt(ax * ax + ay * ay)  # = |sin(t2)|
    redundant = sab < REDUNDANCY_EPS
    # Eq. 3 with the quadrant kept in (-pi/2, pi/2]: sign of a_x folds into the sine of t2
    sgn = jnp.where(ax < 0, -1.0, 1.0).astype(ax.dtype)
    exact_zero = sab == 0
    t1_orient = atan2(sgn * jnp.where(exact_zero, 0.0, ay), sgn * jnp.where(exact_zero, 1.0, ax))
    # redundant case: nearest CMC to the prior for which the DIP joint is reachable
    L4, L5, L6, L7 = L[0], L[1], L[2], L[3]
    # t1 + flexions when t2 = 0: its cosine and sine are R[0, 0] and R[1, 0]
    nrm = safe_sqrt(R[0][0] ** 2 + R[1][0] ** 2)
    nrm = jnp.where(nrm > 0, nrm, 1.0)
    jx, jy = p[0] - L7 * R[0][0] / nrm, p[1] - L7 * R[1][0] / nrm
    rho = safe_sqrt(jx * jx + jy * jy)
    psi = atan2(jy, jx)
    denom = jnp.maximum(2 * rho * L4, 1e-30)
    c_far = (rho * rho + L4 * L4 - (L5 + L6) ** 2) / denom  # cos(psi - t1) >= c_far
    c_near = (rho * rho + L4 * L4 - (L5 - L6) ** 2) / denom  # cos(psi - t1) <= c_near
    d_min = arccos(jnp.clip(c_near, -1.0, 1.0))
    d_max = arccos(jnp.clip(c_far, -1.0, 1.0))
    delta = wrap_angle(cmc_prior - psi)
    mag = jnp.clip(jnp.abs(delta), d_min, d_max)
    t1_red = psi + jnp.where(delta < 0, -mag, mag)
    # blend over |sin t2| < REDUNDANCY_EPS so the answer is continuous in the pose
    wgt = jnp.clip(sab / REDUNDANCY_EPS, 0.0, 1.0) ** 2
    t1 = jnp.where(redundant, t1_orient + (1 - wgt) * wrap_angle(t1_red - t1_orient), t1_orient)
    # materialise the chain's intermediate angles: XLA would otherwise recompute each
    # one inside every later fusion that uses it (5x slower here)
    t1 = jax.lax.optimization_barrier(t1)
    s1, c1 = sincos(t1)
    t2 = jax.lax.optimization_barrier(atan2(-(c1 * ax + s1 * ay), az))
    s2, c2 = sincos(t2)
    # strip CMC and abduction: p' = Ry(t2) (Rz(-t1) p - [L4, 0, 0])
    x0, y0 = c1 * p[0] + s1 * p[1] - L4, -s1 * p[0] + c1 * p[1]
    z0 = p[2]
    px, py = c2 * x0 + s2 * z0, y0
    # planar orientation: first column of Ry(t2) Rz(-t1) R
    n0x = c1 * R[0][0] + s1 * R[1][0]
    n0y = -s1 * R[0][0] + c1 * R[1][0]
    n0z = R[2][0]
    phi = jax.lax.optimization_barrier(atan2(n0y, c2 * n0x + s2 * n0z))
    sp, cp = sincos(phi)
    t3, t4, ok = _two_link(px - L7 * cp, py - L7 * sp, L5, L6)
    t5 = wrap_angle(phi - t3 - t4)
    return [t1, t2, wrap_angle(t3), t4, t5], ok


def _thumb_ik(R, p, L):
    t1 = atan2(R[0][2], -R[1][2])
    s1, c1 = sincos(t1)
    # Rx(-pi/2) Rz(-t1): (x, y, z) -> (c1 x + s1 y, z, -(-s1 x + c1 y))
    px, py = c1 * p[0] + s1 * p[1], p[2]
    nx, ny = c1 * R[0][0] + s1 * R[1][0], R[2][0]
    phi = atan2(ny, nx)
    sp, cp = sincos(phi)
    L1, L2, L3 = L[0], L[1], L[2]
    t2, t3, ok = _two_link(px - L3 * cp, py - L3 * sp, L1, L2)
    t4 = wrap_angle(phi - t2 - t3)
    return [t1, wrap_angle(t2), t3, t4], ok


def _local_frames(bases, tips, f, side):
    """Finger ``f``'s tip pose in its base frame, ``B^-1 T`` (mirrored for a left hand),
    as (R 3x3 nested list, p 3 list) of ``(...,)`` arrays: no batched 4x4 products."""
    B = base_entries(bases[f])
    Rt = [[tips[..., f, i, j] for j in range(3)] for i in range(3)]
    d = [tips[..., f, i, 3] - B[i, 3] for i in range(3)]
    R = [[sum(B[k, i] * Rt[k][j] for k in range(3)) for j in range(3)] for i in range(3)]
    p = [sum(B[k, i] * d[k] for k in range(3)) for i in range(3)]
    if _may_mirror(side):
        R, p = _mirror_chain(R, p, side)
    return R, p


@jit
def _analytic_columns(thumb_lengths, finger_lengths, bases, tips, cmc_prior, side):
    """The 24 joint angles as separate ``(...,)`` arrays, and ``valid (..., 5)``.

    Columns stay separate so XLA emits each as a vectorised loop; stacking them inside
    the same computation fused the whole solution into one scalar concatenate loop,
    8x slower (docs/benchmarks.md, inverse kinematics).
    """
    dtype = tips.dtype
    bases = bases.astype(dtype)
    L_t, L_f = thumb_lengths.astype(dtype), finger_lengths.astype(dtype)
    cols, oks = [], []
    finite = []  # a finger whose pose (its top three rows) holds NaN or inf: NaN angles, invalid
    for f in range(5):
        qf, ok = (_thumb_ik(*_local_frames(bases, tips, 0, side), L_t) if f == 0 else
                  _finger_ik(*_local_frames(bases, tips, f, side), L_f[f - 1], cmc_prior[..., f - 1].astype(dtype)))
        finite.append(jnp.all(jnp.isfinite(tips[..., f, :3, :]), (-2, -1)))
        cols += [jnp.where(finite[f], a, jnp.nan) for a in qf]
        oks.append(ok & finite[f])
    # verify by forward kinematics: a pose the chain cannot produce is flagged invalid
    chains = _chains_from_columns(L_t, L_f, cols)
    tol = 1e-6 if dtype == jnp.float64 else 2e-3  # relative to finger length; radians
    valid = []
    for f, (R, p) in enumerate(chains):
        R_w, p_w = _in_wrist_frame(base_entries(bases[f]), R, p, side)
        scale = jnp.sum(L_t) if f == 0 else jnp.sum(L_f[f - 1])
        pos2, rot = 0.0, 0.0
        for r in range(3):
            pos2 = pos2 + (p_w[r] - tips[..., f, r, 3]) ** 2
            for j in range(3):
                rot = jnp.maximum(rot, jnp.abs(R_w[r][j] - tips[..., f, r, j]))
        valid.append((jnp.sqrt(pos2) <= tol * scale) & (rot <= tol) & oks[f])
    return tuple(cols), tuple(valid)


@jit
def _stack_last(cols, valid):
    return jnp.stack(cols, -1), jnp.stack(valid, -1)


def _closed_form(thumb_lengths, finger_lengths, bases, tips, cmc_prior, side):
    """The XLA closed form: ``(q (..., 24), valid (..., 5))``, two compiled steps (see
    ``_analytic_columns``); the native kernel's oracle and derivatives."""
    return _stack_last(*_analytic_columns(thumb_lengths, finger_lengths, bases, tips, cmc_prior, side))


def _native_analytic():
    """float32 analytic IK, and float64 ``solve_ik``'s poses seed, through the native kernel
    (``_native/fingertip_poses.cc``, the same operations as ``_analytic_columns`` on SIMD
    lanes; XLA's CPU code for them is ~300 small loops that read the (N, 5, 4, 4) poses with
    an 80-float stride, and its float64 program was 1.4 s of float64 solve_ik's first call).

    Batching: a ``vmap`` over the poses and priors folds into the kernel's batch; one
    over the geometry or the side falls back to the XLA closed form. Derivatives: the
    kernel gives the primal, the XLA closed form the tangents.
    """

    @jax.custom_batching.custom_vmap
    def call(thumb_lengths, finger_lengths, bases, tips, cmc_prior, side):
        lead = tips.shape[:-3]
        out = (jax.ShapeDtypeStruct(lead + (24,), tips.dtype), jax.ShapeDtypeStruct(lead + (5,), jnp.bool_))
        target = _native_kernel.target_for(_native_kernel.ANALYTIC_TARGET, tips.dtype)
        return jax.ffi.ffi_call(target, out)(thumb_lengths, finger_lengths, bases, side, tips, cmc_prior)

    @call.def_vmap
    def _call_vmap(axis_size, in_batched, thumb_lengths, finger_lengths, bases, tips, cmc_prior, side):
        geometry_batched = in_batched[:3] + in_batched[5:]
        if not any(geometry_batched):  # the batch axis in front of the poses and priors: one kernel call
            tips, cmc_prior = (x if b else jnp.broadcast_to(x, (axis_size,) + x.shape)
                               for x, b in zip((tips, cmc_prior), in_batched[3:5]))
            return call(thumb_lengths, finger_lengths, bases, tips, cmc_prior, side), (True, True)
        args = (thumb_lengths, finger_lengths, bases, tips, cmc_prior, side)
        axes = tuple(0 if b else None for b in in_batched)
        return jax.vmap(_closed_form, in_axes=axes)(*args), (True, True)

    @jax.custom_jvp
    def analytic(thumb_lengths, finger_lengths, bases, tips, cmc_prior, side):
        return call(thumb_lengths, finger_lengths, bases, tips, cmc_prior, side)

    @analytic.defjvp
    def _analytic_jvp(primals, tangents):
        return analytic(*primals), jax.jvp(_closed_form, primals, tangents)[1]

    return analytic


_NATIVE_ANALYTIC = _native_analytic()


@jit
def _native_core(thumb_lengths, finger_lengths, bases, tips, cmc_prior, side):
    args = (thumb_lengths.astype(tips.dtype), finger_lengths.astype(tips.dtype), bases.astype(tips.dtype), tips,
            cmc_prior.astype(tips.dtype), jnp.asarray(side, tips.dtype))
    # the kernel is registered for CPU; other platforms lower the closed form
    return _native_kernel.on_cpu(_NATIVE_ANALYTIC, _closed_form, *args)


def _analytic_core(thumb_lengths, finger_lengths, bases, tips, cmc_prior, side, float64_kernel=False):
    """``(q (..., 24), valid (..., 5))`` of tip poses ``(..., 5, 4, 4)`` and CMC priors
    ``(..., 4)`` (the same leading shape), ``side`` the side's sign (``side_sign``).
    float32 on CPU runs the native kernel where it is in use, float64 too with
    ``float64_kernel`` (``solve_ik``'s poses seed: a start needs the closed form to rounding;
    the public ``analytic_ik`` keeps the XLA program's float64 answers, from which the
    kernel's, its own order of roundings, differ by up to 1.4e-12 rad on the regression
    fixtures' poses); else the XLA closed form."""
    dtypes = (jnp.float32, jnp.float64) if float64_kernel else (jnp.float32,)
    if tips.dtype in dtypes and _native_kernel.available():
        return _native_core(thumb_lengths, finger_lengths, bases, tips, cmc_prior, side)
    return _closed_form(thumb_lengths, finger_lengths, bases, tips, cmc_prior, side)


def analytic_ik(geometry: HandGeometry, tip_poses: Real[ArrayLike, "*batch 5 4 4"],
                cmc_prior: Real[ArrayLike, "*#batch 4"] | None = None) -> AnalyticIKResult:
    """Closed-form IK from fingertip poses.

    Args:
        geometry: the hand.
        tip_poses: ``(*, 5, 4, 4)`` fingertip poses in the wrist frame (metres).
        cmc_prior: ``(*, 4)`` or ``(4,)`` radians, the CMC values used where the finger is
            redundant (MCP abduction 0); default 0.

    Returns:
        ``AnalyticIKResult(q, valid)``: ``q (*, 24)`` radians, ``valid (*, 5)`` per finger:
        True where the angles reproduce the pose (1e-6 of the finger length and radians in
        float64, 2e-3 in float32); a finger whose pose holds NaN (missing) or inf in its
        top three rows gets NaN angles and ``valid`` False, the others are solved;
        ``.result`` the per-element codes of ``RESULT_NAMES``.

    float32 on CPU runs the native kernel (``native_kernel_status``: the same operations
    in C++ on SIMD lanes, the XLA closed form's values to float32 rounding); its
    derivatives are the closed form's.
    """
    check_geometry(geometry)
    # NumPy stays NumPy up to the compiled call, and the prior is made in NumPy: no eager
    # JAX operations around it (each costs a one-hand call tens of microseconds)
    tips = check_last_axes(tip_poses, (5, 4, 4), "tip_poses", "five 4x4 fingertip poses", host=True)
    xp = jnp if any_traced(tips, cmc_prior) else np
    # a NaN pose (a missing fingertip) gives that finger NaN angles and valid False, per element
    prior = xp.zeros(tips.shape[:-3] + (4,), tips.dtype) if cmc_prior is None else xp.broadcast_to(
        xp.asarray(cmc_prior, tips.dtype), tips.shape[:-3] + (4,))
    leaves = (geometry.thumb_lengths, geometry.finger_lengths, geometry.bases)
    sign = side_sign(geometry.side, tips.dtype)
    return AnalyticIKResult(*call_bucketed(lambda t, p: _analytic_core(*leaves, t, p, sign), (tips, prior),
                                           ((5, 4, 4), (4,)), xp is jnp or any_traced(*leaves)))
