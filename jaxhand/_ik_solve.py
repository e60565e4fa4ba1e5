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
element never holds up the others. Both modes are one problem with analytic Jacobians,
batch last: the tip's velocity under each joint (the chain's joint axes) and, for poses,
the rotation rows from the joints' angular velocities (``_ik_problems._fingertip_problem``).
A finger off target whose gradient is orthogonal to
its residual (``STATIONARY_COSINE``) is stationary: the element is then unreachable, in
both modes alike. A closed-form seed (the planar chain under the coupling ratio, or
analytic IK for poses) starts it close.

Derivatives of the solution with respect to targets, geometry, prior and weights come
from the implicit function theorem at the optimum (``jax.custom_jvp``), free joints only.

By concern: the seed (``_ik_seed``), the two modes' problems for the LM core
(``_ik_problems``), the implicit derivative (``_ik_implicit``); here the public call,
its checks, the per-element status, and the native path (float32 and float64 on CPU: the
positions seed and both modes' steps as custom calls of ``_native/fingertip_poses.cc``,
whose oracles are ``_seed_from_positions`` and ``_lm_steps``).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Real

from . import _native_kernel
from ._compile import jit
from ._couplings import CouplingTable, coupling_table
from ._fk import _positions_closed_form, side_sign
from ._geometry import HandGeometry, check_geometry
from ._ik_implicit import _optimum
from ._ik_problems import _coupling_rows, _fingertip_problem, _lm
from ._ik_seed import _default_ratios, _seed_from_positions
from ._limits import JointLimits, joint_limits, resting_prior
from ._bucket import CHUNK_ROWS, in_chunks, pad_rows, padded_size, shaped_outputs
from ._lm import INVALID_INPUT, MAX_STEPS, SUCCESS, UNREACHABLE, small_norm
from ._validate import any_traced, as_float_array, check_angles, check_positions

RESULT_NAMES = {SUCCESS: "converged", MAX_STEPS: "max_steps_reached", UNREACHABLE: "unreachable",
                INVALID_INPUT: "invalid_input"}


# the entries of _solve_jit's theta that hold one row per element (targets, rotations,
# weights, prior); the rest are shared by the batch
_PER_ELEMENT = (1, 2, 3, 4)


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


# --- public API -----------------------------------------------------------------------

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

    On CPU the LM steps (both modes) and the positions seed run in the native kernel
    (``native_kernel_status``: the same operations in C++ on SIMD lanes; float32 as
    accurate as the XLA steps, float64 the XLA steps' to rounding; coupling tables up to
    64 rows; the poses seed is ``analytic_ik``'s kernel); other platforms run them in XLA.
    Derivatives are the implicit ones either way.
    """
    return _solve_ik(geometry, targets, None, mask=mask, weights=weights, q0=q0, prior=prior, prior_weight=prior_weight,
                     couplings=couplings, coupling_weight=coupling_weight, rotation_weight=rotation_weight,
                     limits=limits, iterations=iterations, tol_mm=tol_mm)


def _solve_ik(geometry, targets, start_given, *, mask, weights, q0, prior, prior_weight, couplings, coupling_weight,
              rotation_weight, limits, iterations, tol_mm, native=True) -> IKResult:
    """``solve_ik``; ``start_given`` None (start at ``q0`` where given, else the seed) or
    a (traced) bool with ``q0`` given: ``RealTimeHand`` runs its cold and warm calls
    through one compiled program. ``native`` False: the XLA steps even where the native
    kernel would run them (``RealTimeHand(native=False)``)."""
    check_geometry(geometry)
    targets = as_float_array(targets, "targets", host=True)  # NumPy stays NumPy (jnp.asarray compiles per shape)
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
    m = n if traced else padded_size(n)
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
    # a start given or the closed-form seed: a traced flag, so that cold and warm calls
    # (a tracker's first frame and the rest) run one program
    if q0 is not None:
        q0 = check_angles(q0, "q0")
        q_start = xp.clip(per_elem(q0 if traced else np.asarray(q0), (24,), "q0", 0.0), lower[None], upper[None])
    else:
        q_start = xp.zeros((m, 24), dtype)
    ratios = tuple(_default_ratios(couplings))
    given = np.asarray(q0 is not None) if start_given is None else start_given
    scalars = (np.asarray(int(iterations), np.int32), np.asarray(tol_mm, dtype))
    if m <= CHUNK_ROWS:
        res = _solve_jit(theta, q_start, given, present, pose_mode, ratios, *scalars, native=native)
    else:  # eagerly, chunks of CHUNK_ROWS, the last one a bucket (the elements are independent)
        res = in_chunks(lambda rows: _solve_jit(tuple(x[rows] if k in _PER_ELEMENT else x for k, x in enumerate(theta)),
                                                q_start[rows], given, present[rows], pose_mode, ratios, *scalars,
                                                native=native), m)
    tails = ((24,), (), (), (), (5,))
    if traced:
        return IKResult(*(x.reshape(batch + tail) for x, tail in zip(res, tails)))
    return IKResult(*shaped_outputs(res, n, batch, tails))


def _lm_steps(thumb_lengths, finger_lengths, bases, side, pos, rot, w, prior, q_start, lower, upper, C, c_off,
              term_weights, steps):
    """Both modes' LM steps in XLA: ``(q (N, 24), iterations (N,), stationary (N, 5),
    fingertips at q (N, 5, 3))`` from target positions ``(N, 5, 3)``, their rotations
    ``(N, 5, 3, 3)`` (poses) or ``(N, 0)`` (positions), weights ``(N, 5)``, priors and
    starts ``(N, 24)``; ``term_weights`` ``(3,)`` the prior's, the coupling rows' and the
    rotations' weights, ``steps`` the (traced) step count. The native kernel's oracle."""
    pose_mode = rot.ndim == 4
    problem = _fingertip_problem((thumb_lengths, finger_lengths, bases), term_weights[0], C, c_off, term_weights[1],
                                 side, term_weights[2] if pose_mode else None, steps >= 0)
    data = (pos, w, prior, rot) if pose_mode else (pos, w, prior)
    q, iters, stationary = _lm(problem, data, q_start, lower, upper, steps)
    return q, iters, stationary, _positions_closed_form(thumb_lengths, finger_lengths, bases, q, side)


def _native_lm():
    """``_lm_steps`` through the native kernel (``_native/fingertip_poses.cc``: the same
    block-Jacobi steps on SIMD lanes, float32 or float64, CPU; in XLA a step is some
    twenty loops over the batch, one per entry of the normal equations, each reading the
    iterate again, and float64's program took 1-2 s to compile).

    Batching: a ``vmap`` over the per-hand inputs (targets, rotations, weights, priors,
    starts) folds into the kernel's batch; one over anything the batch shares falls back
    to the XLA steps. Derivatives are ``_ik_implicit``'s, at the answer, whichever path
    made it.
    """

    def call(*args):
        _native_kernel.available()  # loaded and registered before a program names it
        n, dtype = args[8].shape[0], args[8].dtype
        out = (jax.ShapeDtypeStruct((n, 24), dtype), jax.ShapeDtypeStruct((n,), jnp.int32),
               jax.ShapeDtypeStruct((n, 5), jnp.bool_), jax.ShapeDtypeStruct((n, 5, 3), dtype))
        target = _native_kernel.target_for(_native_kernel.LM_TARGET, dtype)
        return jax.ffi.ffi_call(target, out)(*args[:-1], args[-1].astype(jnp.int32))

    return _native_kernel.batched_kernel(call, _lm_steps, per_row=slice(4, 9))  # the per-hand inputs


_NATIVE_LM = _native_lm()


def _native_positions_seed(ratios):
    """``_seed_from_positions`` of targets ``(N, 5, 3)`` through the native kernel (the
    same candidates and scores on SIMD lanes; in XLA a hundred small loops over the
    candidates, and 2-3 s of a first call's compilation), for the seed's static
    ``ratios``. Batching as ``_native_lm`` (the targets alone fold into the
    kernel's batch). Not differentiated: the start of the LM has no derivative."""
    def xla(thumb_lengths, finger_lengths, bases, side, pos, lower, upper):
        return _seed_from_positions((thumb_lengths, finger_lengths, bases), pos, lower, upper, side, ratios,
                                    jnp.asarray(True))

    def kernel(thumb_lengths, finger_lengths, bases, side, pos, lower, upper):
        _native_kernel.available()
        out = jax.ShapeDtypeStruct(pos.shape[:-2] + (24,), pos.dtype)
        target = _native_kernel.target_for(_native_kernel.SEED_POSITIONS_TARGET, pos.dtype)
        return jax.ffi.ffi_call(target, out)(thumb_lengths, finger_lengths, bases, side, pos, lower, upper,
                                             np.asarray(ratios, pos.dtype))

    call = _native_kernel.batched_kernel(kernel, xla, per_row=slice(4, 5))  # the targets

    def seed(*args):
        args = jax.lax.stop_gradient(args)
        return _native_kernel.on_cpu(call, xla, *args)

    return seed


def _native_lm_usable(dtype, coupling_rows: int) -> bool:
    return (dtype in (jnp.float32, jnp.float64) and coupling_rows <= _native_kernel.LM_MAX_COUPLING_ROWS
            and _native_kernel.available())


@functools.partial(jit, static_argnames=("pose_mode", "ratios", "native"))
def _solve_jit(theta, q_given, given, present, pose_mode, ratios, iterations, tol_mm, native=True):
    """``given`` (a traced bool: start at ``q_given``, else at the closed-form seed),
    ``iterations`` (int32), ``tol_mm`` and the side's sign (``theta``'s last entry,
    ``side_sign``) are traced: one program per bucket and mode, for both hands, cold or
    warm. ``present (N, 5)``: which fingers have a finite target (an element without any
    is invalid input: NaN angles)."""
    geo, pos, rot, w, pr, pw, rw, C, c_off, cw, lower, upper, side = theta

    def seed(_):
        if not pose_mode:
            if native and _native_lm_usable(pos.dtype, 0):
                return _native_positions_seed(ratios)(*geo, side, pos, lower, upper)
            return _seed_from_positions(geo, pos, lower, upper, side, ratios, iterations >= 0)
        from ._ik_analytic import _analytic_core

        poses = jnp.concatenate([jnp.concatenate([rot, pos[..., None]], -1),
                                 jnp.broadcast_to(jnp.asarray([0, 0, 0, 1], pos.dtype), pos.shape[:-1] + (1, 4))], -2)
        qa, _ = _analytic_core(geo[0], geo[1], geo[2], poses, pr[:, [4, 9, 14, 19]], side, float64_kernel=native)
        return jnp.clip(jnp.where(jnp.isfinite(qa), qa, pr), lower[None], upper[None])

    q_start = jax.lax.cond(given, lambda _: q_given, seed, None)

    def solver(th, q0, n_steps):
        g_, p_, r_, w_, pr_, pw_, rw_, C_, co_, cw_, lo_, hi_, side_ = th
        rot = r_ if pose_mode else jnp.zeros((p_.shape[0], 0), p_.dtype)  # positions: no rotations
        args = (*g_, side_, p_, rot, w_, pr_, q0, lo_, hi_, C_, co_, jnp.stack([pw_, cw_, rw_]), n_steps)
        if native and _native_lm_usable(q0.dtype, C_.shape[0]):
            return _native_kernel.on_cpu(_NATIVE_LM, _lm_steps, *args)
        return _lm_steps(*args)

    # tips: the fingertips at q, from the solver's last evaluation (the kernel's; not differentiated)
    q, iters, stationary, tips = _optimum(pose_mode, solver, theta, q_start, iterations)
    resid = small_norm(tips - pos) * 1000.0  # each fingertip's distance from its target, mm
    targeted = w > 0
    finger_ok = (resid <= tol_mm) | ~targeted
    ok = jnp.all(finger_ok, -1)
    stationary = jnp.broadcast_to(stationary.reshape(stationary.shape[0], -1), finger_ok.shape)
    # unreachable, decided from the target: beyond the finger's reach (the sum of its links
    # from its base), whatever the step count; or every finger off target stationary
    reach = jnp.stack([jnp.sum(geo[0])] + [jnp.sum(geo[1][k]) for k in range(4)])
    dist = small_norm(pos - geo[2][None, :, :3, 3])
    beyond = targeted & (dist > reach[None] + tol_mm / 1000.0)
    unreachable = jnp.any(beyond & ~finger_ok, -1) | jnp.all(finger_ok | stationary, -1)
    code = jnp.where(ok, SUCCESS, jnp.where(unreachable, UNREACHABLE, MAX_STEPS))
    valid = jnp.any(present, -1)
    q = jnp.where(valid[:, None], q, jnp.nan)
    code = jnp.where(valid, code, INVALID_INPUT).astype(jnp.int32)
    return q, ok & valid, code, iters, jnp.where(present, resid, jnp.nan)
