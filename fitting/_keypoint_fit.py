"""Fit the hand to 21 keypoints per frame: wrist pose, joint angles and, optionally, the
person's link lengths and palm, with standard errors.

Per frame the work is ``jaxhand.solve_keypoints`` (the LM core). Around it:

* **weights**: a confidence per point (``confidence``), times a robust loss's weights
  (Huber, by iteratively reweighted least squares: points far off the fitted hand count
  less), zero for missing (NaN) points;
* **calibration** (``calibrate=True``): the 15 phalanx lengths (thumb L1-L3, each
  finger's L5-L7) and the 5 finger bases' positions (the palm) shared by all frames.
  Each outer step is a Gauss-Newton step on these parameters in which every frame's pose
  and angles are eliminated (the Schur complement of the frames' normal equations, as in
  bundle adjustment), then the frames are solved again; a step is kept only if the total
  cost falls. The metacarpal lengths L4 are not separable from the base positions by
  keypoints (only the MCP is seen) and are kept; without a wrist point, the palm's
  position in the wrist frame is not observable either, and the middle finger's base is
  kept as the anchor;
* **standard errors** of every angle per frame, from the frame's Jacobian and the
  keypoint noise (estimated from the residuals, or given), and of the calibrated
  lengths from the Schur complement (the frames' own uncertainty integrated out);
* an optional **temporal prior**: each frame's angles drawn towards the mean of its
  neighbours' (a second pass), for sequences.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxhand import (
    BONES,
    KEYPOINT_NAMES,
    LINK_NAMES,
    RESULT_NAMES,
    HandGeometry,
    JointLimits,
    MarkerSet,
    Side,
    bone_lengths,
    estimate_hand_length,
    joint_limits,
    keypoints,
    marker_jacobian,
    solve_keypoints,
)

from ._warnings import IdentifiabilityWarning

_BREADTH_PER_LENGTH = 0.0850 / 0.1893  # the average hand's breadth / length (HandGeometry.default)
CALIBRATED_LINKS = ("thumb_L1", "thumb_L2", "thumb_L3") + tuple(
    f"{f}_L{i}" for f in ("index", "middle", "ring", "little") for i in (5, 6, 7))
BASE_NAMES = tuple(f"{f}_base_{a}" for f in ("thumb", "index", "middle", "ring", "little") for a in "xyz")
_LENGTH_SLOTS = [LINK_NAMES.index(n) for n in CALIBRATED_LINKS]


@dataclass
class KeypointFit:
    """Result of ``fit_keypoints``.

    Attributes:
        q: ``(N, 24)`` radians, within the limits (NaN for an invalid frame).
        wrist: ``(N, 4, 4)`` the wrist frame in the data's frame (metres).
        geometry: the hand used (calibrated with ``calibrate=True``).
        residual_mm: ``(N, 21)`` fitted-to-data distance per keypoint (NaN where missing).
        status: ``(N,)`` per-frame result codes (``jaxhand.RESULT_NAMES``).
        q_stderr: ``(N, 24)`` standard error of each angle, radians (from the frame's
            Jacobian and ``noise_mm``).
        noise_mm: the keypoint noise used for the errors (per axis), estimated from the
            residuals unless given.
        weights: ``(N, 21)`` the final per-point weights (confidence x robust loss).
        scale: factor the points were multiplied by (1 unless ``hand_length`` rescaled them).
        calibration: with ``calibrate=True``: ``values_mm``, ``stderr_mm``,
            ``undetermined`` (names), ``kept`` (parameters not fitted, and why),
            ``steps``, ``converged``; else None.
        notes: what the fit decided and why.
    """

    q: np.ndarray
    wrist: np.ndarray
    geometry: HandGeometry
    residual_mm: np.ndarray
    status: np.ndarray
    q_stderr: np.ndarray
    noise_mm: float
    weights: np.ndarray
    scale: float = 1.0
    calibration: dict | None = None
    notes: list = field(default_factory=list)

    @property
    def status_names(self) -> list[str]:
        return [RESULT_NAMES[int(c)] for c in self.status]

    def summary(self) -> str:
        counts = {RESULT_NAMES[c]: int(np.sum(self.status == c)) for c in np.unique(self.status)}
        med = np.nanmedian(self.residual_mm) if np.isfinite(self.residual_mm).any() else float("nan")
        lines = [f"{len(self.q)} frames: " + ", ".join(f"{v} {k}" for k, v in counts.items()),
                 f"median keypoint residual {med:.2f} mm; noise {self.noise_mm:.2f} mm per axis"]
        if self.calibration:
            c = self.calibration
            lines.append(f"calibrated in {c['steps']} steps (converged: {c['converged']}):")
            for name in CALIBRATED_LINKS:
                lines.append(f"  {name:14s} {c['values_mm'][name]:7.2f} +- {c['stderr_mm'][name]:.2f} mm")
        lines += self.notes
        return "\n".join(lines)


def average_hand(length: float, side: str) -> HandGeometry:
    """The average hand's proportions scaled to a hand length of ``length`` metres."""
    return HandGeometry.from_hand_size(length, length * _BREADTH_PER_LENGTH, side)


def check_point_frames(points, m, what, item, order, hint=""):
    """Points ``(N, m, 3)`` (or one frame ``(m, 3)``) in metres, NaN where missing, as a
    float array; a clear error for the wrong shape, inf, nothing seen, or a spread (the
    median over frames of the largest distance from the frame's centroid) that cannot be
    a hand in metres. ``what`` names them (``"points"``), ``item`` one (``"keypoint"``),
    ``order`` their order, ``hint`` what else the caller accepts."""
    y = np.asarray(points, dtype=float)
    if y.ndim == 2 and y.shape == (m, 3):
        y = y[None]
    if y.ndim != 3 or y.shape[1:] != (m, 3):
        raise ValueError(f"{what} must have shape (N, {m}, 3) ({order}, metres), got {y.shape}")
    if np.isinf(y).any():
        raise ValueError(f"{what} contain inf (a missing point is NaN)")
    present = np.isfinite(y).all(-1)
    if not present.any():
        raise ValueError(f"no point is finite: every {item} is missing")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # frames with no point at all
        c = np.nanmean(np.where(present[..., None], y, np.nan), axis=1, keepdims=True)
        med = float(np.nanmedian(np.nanmax(np.linalg.norm(y - c, axis=-1), axis=1)))
    if med > 0.5:
        raise ValueError(f"the hand spans {med:.3g} units from its centre: {what} look like millimetres or pixels; "
                         f"pass metres{hint}")
    if med < 0.01:
        raise ValueError(f"the hand spans only {med:.3g} units from its centre: {what} look normalised; "
                         f"pass metres{hint}")
    return y


def _check_points(points):
    return check_point_frames(points, 21, "points", "keypoint", "KEYPOINT_NAMES order", " (or state hand_length to rescale)")


def _huber_weights(residual_mm, scale_mm):
    r = np.nan_to_num(residual_mm, nan=0.0)
    return np.where(r > scale_mm, scale_mm / np.maximum(r, 1e-12), 1.0)


def _geometry(theta_mm, leaves, side, fit_bases):
    """Calibration parameters (mm) over a start geometry's leaves -> a geometry: NumPy
    when concrete (each step's geometry, no small programs compiled), JAX when traced
    (differentiating through it: the tests' oracle of ``keypoint_theta_jacobian``).
    ``fit_bases``: the fingers whose base position is fitted. The parameters go to their
    slots by one-hot matrices, exact (one product by 1 plus zeros), so that one expression
    serves both."""
    xp = jnp if any(isinstance(x, jax.core.Tracer) for x in (theta_mm, *leaves)) else np
    thumb0, fingers0, bases0 = (xp.asarray(x) for x in leaves)
    th = xp.asarray(theta_mm) / 1000.0
    put = np.eye(19, dtype=th.dtype)[_LENGTH_SLOTS]  # (15, 19): parameter -> link slot
    lengths = xp.concatenate([thumb0, fingers0.ravel()]) * (1.0 - put.sum(0)) + th[:15] @ put
    bases = bases0
    if fit_bases:
        offsets = np.eye(5, dtype=th.dtype)[np.asarray(fit_bases)].T @ th[15:].reshape(-1, 3)  # (5, 3)
        moved = offsets[:, :, None] * np.eye(4, dtype=th.dtype)[3][None, None]  # (5, 3, 4): the offset in column 3
        bases = bases0 + xp.concatenate([moved, xp.zeros((5, 1, 4), th.dtype)], 1)
    return HandGeometry.from_arrays(lengths[:3], lengths[3:].reshape(4, 4), bases, side)


def _skew(v):
    """``(..., 3) -> (..., 3, 3)``: ``[v]x``."""
    z = np.zeros_like(v[..., 0])
    return np.stack([np.stack([z, -v[..., 2], v[..., 1]], -1), np.stack([v[..., 2], z, -v[..., 0]], -1),
                     np.stack([-v[..., 1], v[..., 0], z], -1)], -2)


# the 21 keypoints as markers at their links' ends (the wrist and the thumb's base are fixed
# in the wrist frame: palm rows, no joint moves them), for their Jacobian in the angles
_KEYPOINT_SEGMENTS = ("palm", "palm", "thumb_L1", "thumb_L2", "thumb_L3") + tuple(
    f"{f}_L{i}" for f in ("index", "middle", "ring", "little") for i in (4, 5, 6, 7))
_KEYPOINT_MARKERS = MarkerSet(KEYPOINT_NAMES, _KEYPOINT_SEGMENTS, np.zeros((21, 3)))

# per calibrated link: its bone's (parent, child) keypoints and the last keypoint of its finger
_CALIBRATED_BONES = [(KEYPOINT_NAMES.index(p), KEYPOINT_NAMES.index(c), 4 + 4 * ((KEYPOINT_NAMES.index(c) - 1) // 4))
                     for name in CALIBRATED_LINKS for p, c, link in BONES if link == name]


def keypoint_theta_jacobian(points, fit_bases=()):
    """The keypoints' derivatives in a calibration's parameters ``(N, 21, 3, P)`` (m per
    mm), from the model's keypoints ``points (N, 21, 3)`` (wrist frame): a phalanx's length
    moves every point distal to it along the phalanx (its bone's unit vector; keypoints sit
    at the chain's link ends), a finger base's offset moves the finger's four points with it."""
    J = np.zeros(points.shape + (15 + 3 * len(fit_bases),))
    for col, (parent, child, last) in enumerate(_CALIBRATED_BONES):
        bone = points[:, child] - points[:, parent]
        J[:, child:last + 1, :, col] = (bone / np.linalg.norm(bone, axis=-1, keepdims=True))[:, None] / 1000.0
    for k, b in enumerate(fit_bases):
        J[:, 1 + 4 * b:5 + 4 * b, :, 15 + 3 * k:18 + 3 * k] = np.eye(3) / 1000.0
    return J


class PointModel(NamedTuple):
    """What a frame's residuals are made of, at the shared parameters ``theta`` (mm):
    ``positions(q) -> (N, M, 3)`` the model's points in the wrist frame at angles ``q (N,
    24)``, ``jacobian(q) -> (N, M, 3, 24)`` their derivatives in the angles (m per rad),
    and ``theta_jacobian(q, points) -> (N, M, 3, P)`` in ``theta`` (m per mm), given the
    points: the shared parameters enter the points linearly given the frames (lengths
    along their bones, offsets in their segments' frames). Public jaxhand calls (the native
    kernel's points, ``marker_jacobian``'s analytic columns) and NumPy: no compiled program
    of the fit's own (``jax.jacfwd`` through the kinematics is the tests' oracle)."""

    positions: Callable
    jacobian: Callable
    theta: np.ndarray
    theta_jacobian: Callable


def _frame_jacobians(pm: PointModel, q, wrist, y, sw, limits, fit_theta: bool, fix_limits: bool = True):
    """Per frame: residual ``r (3M,)``, ``J_x (3M, 30)`` (wrist rotation, translation,
    angles; with ``fix_limits``, joints at a limit are held: zero columns), the joints
    held free ``(24,)`` and, if ``fit_theta``, ``J_theta (3M, P)`` (else ``(3M, 0)``);
    NumPy float64. ``sw``: each point's weight's square root."""
    n = len(q)
    q = np.asarray(q, jax.dtypes.canonicalize_dtype(np.float64))  # the default float dtype, as the solvers' answers
    points = np.asarray(pm.positions(q), float)  # (N, M, 3) wrist frame
    R, t = np.asarray(wrist, float)[:, :3, :3], np.asarray(wrist, float)[:, :3, 3]
    sw = np.asarray(sw, float)[:, :, None]
    v = points @ np.swapaxes(R, 1, 2)  # R k: the points about the wrist origin
    r = (sw * (v + t[:, None] - np.where(np.isfinite(y), y, 0.0))).reshape(n, -1)
    J_rot = -(sw[..., None] * _skew(v)).reshape(n, -1, 3)  # d((I + [w]x) R k)/dw
    J_t = (sw[..., None] * np.eye(3)).reshape(n, -1, 3)
    # in q's dtype: a float32 answer clipped to its limit is the float32 limit, 6e-8 rad from
    # float64's (held joints taken as free leave the Schur complement's gradient wrong)
    at_limit = (q <= np.asarray(limits.lower, q.dtype) + 1e-9) | (q >= np.asarray(limits.upper, q.dtype) - 1e-9)
    free = ~at_limit if fix_limits else np.ones(q.shape, bool)
    Jq = sw[..., None] * (R[:, None] @ np.asarray(pm.jacobian(q), float))  # (N, M, 3, 24) in the data's frame
    Jx = np.concatenate([J_rot, J_t, Jq.reshape(n, -1, 24) * free[:, None]], -1)
    if not fit_theta:
        return r, Jx, free, np.zeros(r.shape + (0,))
    Jth = sw[..., None] * (R[:, None] @ pm.theta_jacobian(q, points))
    return r, Jx, free, Jth.reshape(n, -1, Jth.shape[-1])


FRAME_CHUNK = 8192  # frames whose Jacobians are held at once (keypoints: about 0.5 GB of float64)


def _frame_chunks(n):
    """Slices of at most ``FRAME_CHUNK`` of ``n`` frames: the fits' per-frame algebra in
    bounded memory (one chunk, one call, up to 8,192 frames)."""
    return [slice(lo, lo + FRAME_CHUNK) for lo in range(0, max(n, 1), FRAME_CHUNK)]


PRIOR_WEIGHT = 1e-5  # the per-frame solvers' default prior weight (m/rad): part of each frame's curvature


def _frame_information(Jx, free):
    """``J_x^T J_x (N, 30, 30)`` plus the solvers' weak prior on the angles (so that a
    posture the points leave open, a finger with one marker, is still a regular system),
    with fixed (limit) joints' rows and columns replaced by identity; NumPy, float64."""
    Jx = np.asarray(Jx, float)
    H = np.matmul(np.swapaxes(Jx, 1, 2), Jx)
    n = H.shape[-1]
    H = H + np.diag(np.concatenate([np.zeros(6), np.full(n - 6, PRIOR_WEIGHT ** 2)]))[None]
    fixed = np.concatenate([np.zeros(free.shape[:1] + (6,), bool), ~free], -1)
    return H + np.eye(n)[None] * (fixed[:, None, :] | (np.diagonal(H, axis1=1, axis2=2) <= 0)[:, None, :])


def fit_keypoints(points, confidence=None, geometry: HandGeometry | None = None, calibrate: bool = False, *,
                  side: Side | None = None, hand_length: float | None = None, loss: Literal["huber", "l2"] = "huber",
                  loss_scale_mm: float = 10.0, noise_mm: float | None = None, temporal_weight: float = 0.0,
                  limits: JointLimits | None = None, max_steps: int = 40, robust_rounds: int = 2,
                  calibration_steps: int = 12, prior_sd: float = 0.3, base_prior_sd_mm: float = 10.0) -> KeypointFit:
    """Fit wrist pose and joint angles (and, with ``calibrate``, the hand) to keypoints.

    Args:
        points: ``(N, 21, 3)`` metres, ``jaxhand.KEYPOINT_NAMES`` (MediaPipe) order, any
            frame; NaN for a missing point (``jaxhand.convert_keypoints`` reorders other
            tools' points).
        confidence: ``(N, 21)`` or ``(21,)`` per-point confidence in [0, 1] (a weight).
        geometry: the hand; default: the average hand scaled to the points' hand length
            (``jaxhand.estimate_hand_length``), on ``side``.
        calibrate: also fit the phalanx lengths and finger bases shared by all frames.
        side: ``"right"`` or ``"left"`` (default: the geometry's, else right).
        hand_length: metres; states the hand's length, and the points are rescaled to it
            (for keypoints whose scale is arbitrary, e.g. normalised).
        loss: ``"huber"`` (robust: points further than ``loss_scale_mm`` from the fitted
            hand count less) or ``"l2"``.
        noise_mm: the keypoints' noise per axis for the standard errors (default:
            estimated from the residuals, pooled over frames).
        temporal_weight: metres per radian pulling each frame's angles towards the mean of
            its neighbours' (0: frames are independent).
        limits: joint limits (active Table III ranges by default).
        prior_sd, base_prior_sd_mm: the calibration's weak priors: each length's relative
            sd about its start, each base's offset sd (they matter only for few frames).

    Returns:
        ``KeypointFit``. Frames that fail keep their place, with their status.
    """
    y = _check_points(points)
    n = y.shape[0]
    notes = []
    if loss not in ("huber", "l2"):
        raise ValueError(f"loss must be 'huber' or 'l2', got {loss!r}")
    if side is not None and side not in ("right", "left"):
        raise ValueError(f"side must be 'right' or 'left', got {side!r}")
    scale = 1.0
    estimated = estimate_hand_length(y)
    if hand_length is not None:
        hand_length = float(hand_length)
        if not 0.05 < hand_length < 0.4:
            raise ValueError(f"hand_length is metres (wrist crease to middle fingertip), got {hand_length}")
        if not np.isfinite(estimated):
            raise ValueError("hand_length needs the middle finger's points to rescale the keypoints")
        scale = hand_length / estimated
        y = y * scale
        notes.append(f"points rescaled by {scale:.4g} to a hand length of {hand_length * 1000:.1f} mm")
        estimated = hand_length
    if geometry is None:
        if not np.isfinite(estimated):
            raise ValueError("cannot estimate the hand's size (no middle finger points): pass geometry or hand_length")
        geometry = average_hand(estimated, side or "right")
        notes.append(f"geometry: the average hand scaled to {estimated * 1000:.1f} mm (estimated from the points)")
    elif side is not None and geometry.side != side:
        geometry = geometry.mirrored()
    limits = limits or joint_limits("active")
    present = np.isfinite(y).all(-1)
    conf = np.ones((n, 21)) if confidence is None else np.broadcast_to(np.asarray(confidence, float), (n, 21)).copy()
    if np.any(~np.isfinite(conf) & present) or np.any(conf < 0):
        raise ValueError("confidence must be finite and >= 0")
    base_w = np.where(present, conf, 0.0)
    weights = base_w.copy()

    def solve(g, w, warm=None, prior=None, prior_weight=1e-5):
        kw = {} if warm is None else {"q0": warm[0], "wrist0": warm[1]}
        return solve_keypoints(g, y, weights=w, prior=prior, prior_weight=prior_weight, limits=limits,
                               max_steps=max_steps, **kw)

    sol = solve(geometry, weights)
    for _ in range(robust_rounds if loss == "huber" else 0):
        weights = base_w * _huber_weights(np.asarray(sol.residual_mm), loss_scale_mm)
        sol = solve(geometry, weights, _warm(sol))

    calibration = None
    shared = (_keypoint_point_model(geometry), None)  # the angles' errors: the hand as given
    if calibrate:
        geometry, sol, weights, calibration, shared = _calibrate(y, geometry, sol, base_w, weights, solve, limits,
                                                                 loss, loss_scale_mm, prior_sd, base_prior_sd_mm,
                                                                 notes, calibration_steps)
    if temporal_weight > 0 and n > 2:
        q = np.asarray(sol.q)
        neighbours = np.copy(q)
        neighbours[1:-1] = 0.5 * (q[:-2] + q[2:])
        ok = np.isfinite(neighbours).all(-1)
        neighbours[~ok] = np.asarray(sol.q)[~ok]
        prior = np.where(np.isfinite(neighbours), neighbours, 0.0)
        sol = solve(geometry, weights, _warm(sol), prior=np.clip(prior, limits.lower, limits.upper),
                    prior_weight=temporal_weight)
        notes.append(f"temporal prior: {temporal_weight:g} m/rad towards the neighbours' mean")

    q = np.asarray(sol.q)
    status = np.asarray(sol.result)
    # calibrated: the lengths' and bases' uncertainty in the angles' errors too
    stderr, noise = _angle_stderr(shared[0], sol, y, weights, limits, noise_mm, shared[1])
    if (status != 0).any():
        notes.append("frames not converged: " + ", ".join(
            f"{int(np.sum(status == c))} {RESULT_NAMES[int(c)]}" for c in np.unique(status) if c != 0))
    return KeypointFit(q, np.asarray(sol.wrist), geometry, np.asarray(sol.residual_mm), status, stderr, noise,
                       weights, scale, calibration, notes)


def _concrete(g) -> HandGeometry:
    """A validated geometry with NumPy leaves (from a fit's arrays)."""
    return HandGeometry(np.asarray(g.thumb_lengths), np.asarray(g.finger_lengths), np.asarray(g.bases), g.side)


def _warm(sol):
    ok = np.isfinite(np.asarray(sol.q)).all(-1)
    if not ok.any():
        return None
    q = np.where(ok[:, None], np.asarray(sol.q), 0.0)
    W = np.where(ok[:, None, None], np.asarray(sol.wrist), np.eye(4))
    return q, W


def _keypoint_point_model(g: HandGeometry, fit_bases=(), theta=None) -> PointModel:
    """The keypoints of ``g`` as a ``PointModel`` of the calibrated lengths and the bases
    ``fit_bases``' offsets, at ``theta`` (default: ``g``'s own lengths, no offsets)."""
    leaves = (np.asarray(g.thumb_lengths), np.asarray(g.finger_lengths), np.asarray(g.bases))
    if theta is None:
        lengths = np.concatenate([leaves[0], leaves[1].ravel()])
        theta = np.concatenate([lengths[_LENGTH_SLOTS] * 1000.0, np.zeros(3 * len(fit_bases))])
        at = g
    else:
        at = _geometry(np.asarray(theta, float), leaves, g.side, fit_bases)
    fit_bases = tuple(fit_bases)
    return PointModel(lambda q: keypoints(at, q), lambda q: marker_jacobian(at, q, _KEYPOINT_MARKERS),
                      np.asarray(theta, float), lambda q, points: keypoint_theta_jacobian(points, fit_bases))


def _angle_stderr(pm: PointModel, sol, y, weights, limits, noise_mm, theta_cov=None):
    """Per-frame angle standard errors: ``sigma^2 (J^T W J)^-1``, the frame's 30 unknowns;
    with ``theta_cov`` (the shared parameters' covariance, mm^2, of ``pm``'s ``theta``)
    also what their uncertainty moves each frame's answer, ``G C G^T`` with ``G = -H^-1
    J_x^T J_theta`` the answer's derivative in them: a last phalanx's angle is only as
    well known as where its markers sit on the arc about its joint (``shared_errors``)."""
    ok = np.asarray(sol.result) != 3
    q = np.where(ok[:, None], np.asarray(sol.q), 0.0)
    W = np.where(ok[:, None, None], np.asarray(sol.wrist), np.eye(4))
    sw = np.sqrt(np.where(ok[:, None], weights, 0.0))
    # joints at a limit: their errors from the same curvature as if free (a held joint would
    # claim no uncertainty at all)
    rss, var, shared = [], [], []
    for part in _frame_chunks(len(q)):
        r, Jx, free, Jt = _frame_jacobians(pm, q[part], W[part], y[part], sw[part], limits, theta_cov is not None,
                                           fix_limits=False)
        H = _frame_information(Jx, free)
        ridge = 1e-12 * np.trace(H, axis1=1, axis2=2)[:, None, None] * np.eye(30)[None]
        H_inv = np.linalg.inv(H + ridge)
        var.append(np.diagonal(H_inv, axis1=1, axis2=2)[:, 6:])
        rss.append(np.sum(r ** 2, -1))
        if theta_cov is not None:
            G = H_inv[:, 6:] @ (np.swapaxes(Jx, 1, 2) @ Jt)  # (N, 24, P): the angles', rad per mm, sign aside
            shared.append(np.sum((G @ np.asarray(theta_cov, float)) * G, -1))
    rss, var = np.concatenate(rss), np.concatenate(var)
    if noise_mm is None:
        present = (weights > 0) & ok[:, None]
        dof = 3 * present.sum(-1) - 30
        use = dof > 0
        sigma2 = float(np.sum(rss[use]) / max(np.sum(dof[use]), 1)) if use.any() else float("nan")
        noise_mm = float(np.sqrt(sigma2) * 1000.0)
    sigma = noise_mm / 1000.0
    total = sigma ** 2 * np.maximum(var, 0.0) + (np.maximum(np.concatenate(shared), 0.0) if shared else 0.0)
    se = np.sqrt(total)
    se[~ok] = np.nan
    return se, float(noise_mm)


def _reduced_system(pm: PointModel, sol, y, weights, limits, fix_limits: bool = True):
    """The calibration's normal equations with every frame's unknowns eliminated:
    ``(S, g, r, ok, weights)``: ``S = sum_n J_t^T (I - J_x H_n^-1 J_x^T) J_t`` and the
    reduced gradient, over the frames ``ok`` (not invalid), at the frames' solutions.
    ``fix_limits``: joints at a limit held (the step's system: the frames' solutions keep
    them there), else free like the others (``shared_errors``)."""
    ok = np.asarray(sol.result) != 3
    q = np.where(ok[:, None], np.asarray(sol.q), 0.0)
    Wr = np.where(ok[:, None, None], np.asarray(sol.wrist), np.eye(4))
    weights = np.where(ok[:, None], weights, 0.0)
    S, g, rs = 0.0, 0.0, []
    for part in _frame_chunks(len(q)):
        r, Jx, free, Jt = _frame_jacobians(pm, q[part], Wr[part], y[part], np.sqrt(weights[part]), limits, True,
                                           fix_limits)
        H = _frame_information(Jx, free)
        n_theta = Jt.shape[-1]
        JxT = np.swapaxes(Jx, 1, 2)
        A = JxT @ Jt  # (N, 30, P): each frame's unknowns against the shared parameters
        X = np.linalg.solve(H, np.concatenate([A, JxT @ r[..., None]], -1))  # H_n^-1 [A_n, J_x^T r_n]
        # the sums over frames (and rows) as single products: S = sum J_t^T J_t - A^T H^-1 A
        Jt_rows, A_rows = Jt.reshape(-1, n_theta), A.reshape(-1, n_theta)
        S = S + Jt_rows.T @ Jt_rows - A_rows.T @ X[..., :n_theta].reshape(-1, n_theta)
        g = g + Jt_rows.T @ r.reshape(-1) - A_rows.T @ X[..., n_theta].reshape(-1)
        rs.append(r)
    r = np.concatenate(rs)
    return S, g, r, ok, weights


def shared_gauss_newton(theta0, P, sol, point_model, solve_at, y, weights, limits, max_steps, valid=None):
    """Levenberg-Marquardt on parameters shared by all frames (mm), every frame's pose
    and angles eliminated (the Schur complement, as in bundle adjustment); after each
    step the frames are solved again, and the step is kept only if the total cost (data
    plus the Gaussian prior ``P (mm^-2)`` about ``theta0``) falls. The weights stay fixed
    within it (the cost compared must be one function).

    ``point_model(theta) -> PointModel``; ``solve_at(theta, weights, warm) -> solution``
    of the frames; ``valid(theta) -> bool`` rejects a step outside the parameters' domain.
    Returns ``(theta, sol, steps, converged)``."""

    def total_cost(s, th):
        c = np.asarray(s.cost)
        return float(np.sum(c[np.isfinite(c)]) + 0.5e-6 * np.sum(P * (th - theta0) ** 2))

    theta = np.asarray(theta0, float).copy()
    cost = total_cost(sol, theta)
    lam = 1e-3
    steps, converged = 0, False
    for steps in range(1, max_steps + 1):
        S, g, _r, _ok, _w = _reduced_system(point_model(theta), sol, y, weights, limits)
        S_post = S + 1e-6 * np.diag(P)
        g_post = g + 1e-6 * P * (theta - theta0)
        accepted, rel = False, 0.0
        for _ in range(8):
            step = -np.linalg.solve(S_post + lam * np.diag(np.diag(S_post)), g_post)
            trial = theta + step
            if not np.all(np.isfinite(trial)) or (valid is not None and not valid(trial)):
                lam *= 8
                continue
            s_try = solve_at(trial, weights, _warm(sol))
            c_try = total_cost(s_try, trial)
            if c_try < cost:
                rel = (cost - c_try) / max(cost, 1e-300)
                theta, sol, cost = trial, s_try, c_try
                lam = max(lam / 3, 1e-9)
                accepted = True
                break
            lam *= 8
        if not accepted or rel < 1e-7 or np.max(np.abs(step)) < 1e-4:
            converged = True
            break
    return theta, sol, steps, converged


def shared_errors(pm: PointModel, sol, y, weights, limits, P, names):
    """Standard errors (mm) of the shared parameters from the reduced information (the
    frames' own uncertainty integrated out) plus the prior ``P``; the noise is estimated
    from the residuals. Returns ``(se, cov, undetermined, ok)``: ``undetermined`` the names
    whose data information is below the prior's (their values follow the prior), counted
    marginally: their variance above half the prior's.

    The frames' joints at a limit count as free here, as in the angles' errors: held, a
    joint claims to pin what only its limit bounds. A marker on a finger's last phalanx
    moves along the arc about the last joint's axis exactly as that joint turns, so the
    markers alone never fix where on the arc it sits; holding the frames that reach the
    limit claimed that they did (95 % intervals covered half the true offsets on a
    synthetic glove, against 92 % counted free: tests/test_markers.py)."""
    S, _g, r, ok, weights = _reduced_system(pm, sol, y, weights, limits, fix_limits=False)
    present = (weights > 0) & ok[:, None]
    dof = max(int(3 * present.sum() - 30 * ok.sum() - len(pm.theta)), 1)
    sigma2 = float(np.sum(np.asarray(r) ** 2) / dof)  # m^2 per weighted coordinate
    info = S / sigma2 + np.diag(P)  # mm^-2: data (J in m per mm) plus prior
    cov = np.linalg.inv(info)
    se = np.sqrt(np.maximum(np.diag(cov), 0))
    # marginally (the others free): the data's information below the prior's leaves more than
    # half the prior's variance (a parameter the data fix only together with others, or
    # along a direction they never see, counted as undetermined)
    undetermined = [nm for nm, v, p in zip(names, np.diag(cov), P) if v * p > 0.5]
    return se, cov, undetermined, ok


def _calibrate(y, g0, sol, base_w, weights, solve, limits, loss, loss_scale_mm, prior_sd, base_prior_sd_mm, notes,
               calibration_steps):
    """Gauss-Newton on the shared lengths and bases, frames eliminated (Schur complement)."""
    has_wrist = bool(np.isfinite(y[:, 0]).all(-1).any())
    fit_bases = [0, 1, 2, 3, 4] if has_wrist else [0, 1, 3, 4]
    names = list(CALIBRATED_LINKS) + [BASE_NAMES[3 * b + a] for b in fit_bases for a in range(3)]
    kept = {f"{f}_L4": "not separable from the finger's base position by keypoints (only its MCP is seen)"
            for f in ("index", "middle", "ring", "little")}
    if not has_wrist:
        kept.update({f"middle_base_{a}": "no wrist point: the palm's place in the wrist frame is not observed; "
                     "the middle finger's base anchors it" for a in "xyz"})
    lengths0 = np.concatenate([np.asarray(g0.thumb_lengths), np.asarray(g0.finger_lengths).ravel()])[_LENGTH_SLOTS]
    theta0 = np.concatenate([lengths0 * 1000.0, np.zeros(3 * len(fit_bases))])
    prior_sd_v = np.concatenate([prior_sd * lengths0 * 1000.0, np.full(3 * len(fit_bases), base_prior_sd_mm)])
    P = 1.0 / prior_sd_v ** 2  # per parameter (mm^-2), scaled below to the data's units (m)

    leaves = (np.asarray(g0.thumb_lengths), np.asarray(g0.finger_lengths), np.asarray(g0.bases))

    def geometry_of(th):
        return _geometry(th, leaves, g0.side, fit_bases)

    def point_model(th):
        return _keypoint_point_model(g0, fit_bases, th)

    def solve_at(th, w, warm):
        return solve(_concrete(geometry_of(th)), w, warm)

    theta, sol, steps, converged = shared_gauss_newton(theta0, P, sol, point_model, solve_at, y, weights, limits,
                                                       calibration_steps, valid=lambda th: bool(np.all(th[:15] > 1.0)))
    if loss == "huber":
        weights = base_w * _huber_weights(np.asarray(sol.residual_mm), loss_scale_mm)
        sol = solve_at(theta, weights, _warm(sol))
    se, cov, undetermined, ok = shared_errors(point_model(theta), sol, y, weights, limits, P, names)
    weights = np.where(ok[:, None], weights, 0.0)
    if undetermined:
        warnings.warn("keypoints barely determine " + ", ".join(undetermined) + " (their values follow the prior)",
                      IdentifiabilityWarning, stacklevel=3)
    geometry = _concrete(geometry_of(theta))
    values = dict(zip(names, theta.tolist()))
    for b in fit_bases:  # report base positions, not offsets
        for a in range(3):
            values[BASE_NAMES[3 * b + a]] = float(np.asarray(geometry.bases)[b, a, 3] * 1000.0)
    calibration = {"values_mm": values, "stderr_mm": dict(zip(names, se.tolist())), "undetermined": undetermined,
                   "kept": kept, "steps": steps, "converged": converged, "names": names,
                   "correlation": cov / np.outer(se, se)}
    notes.append(f"calibrated {len(names)} parameters over {int(ok.sum())} frames; kept: "
                 + ", ".join(sorted(kept)))
    return geometry, sol, weights, calibration, (point_model(theta), cov)


def bone_length_table(points) -> dict:
    """Median length of each model bone in keypoints ``(N, 21, 3)`` (metres), by link name."""
    med = np.nanmedian(bone_lengths(points).reshape(-1, len(BONES)), axis=0)
    return {name: float(v) for (_p, _c, name), v in zip(BONES, med)}

