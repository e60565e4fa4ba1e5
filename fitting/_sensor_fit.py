"""Fitting a glove's raw-to-angle map from reference frames with known angles.

Reference frames are what glove users record for calibration: held postures (flat hand,
fist, thumb positions) and movements through them, for which the joint angles are known
(by instruction or from a reference system). Two models:

* ``"per-sensor"``: each sensor's ``raw = offset + sensor_angle / gain`` (the glove's own
  linear model), the thumb-rotation sensor with its cross-coupling to thumb abduction;
  the result is the affine map ``jaxhand.glove.calibration_from_gains`` builds from it.
* ``"affine"``: the most general ``q = K raw + b`` for all 24 joints, by ridge least squares.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from jaxhand import joint_index
from jaxhand.glove import SensorCalibration, calibration_from_gains, joint_to_sensor_matrix, sensor_names


@dataclass
class SensorFit:
    calibration: SensorCalibration
    gains_deg: np.ndarray | None
    offsets: np.ndarray | None
    thumb_cross: float | None
    residual_counts: np.ndarray  # RMS per sensor
    model: str
    uncalibrated: tuple[str, ...] = ()  # sensors left out (e.g. wrist, without wrist references)


def fit_sensor_calibration(raw, q_ref, wrist=None, model: str = "per-sensor", side: str = "right",
                           ridge: float = 1e-6, dip_ratio: float = 2 / 3) -> SensorFit:
    """Fit a calibration from ``raw (N, n)`` counts and known ``q_ref (N, 24)`` radians.

    Raises ``ValueError`` when a sensor's joint never moves in the reference data (its
    gain is then undetermined) or inputs are malformed.
    """
    raw = np.asarray(raw, float)
    q = np.asarray(q_ref, float)
    if raw.ndim != 2 or q.shape != (len(raw), 24):
        raise ValueError(f"raw must be (N, n) and q_ref (N, 24), got {raw.shape} and {q.shape}")
    n = raw.shape[1]
    names = sensor_names(n)
    if len(raw) < 10:
        raise ValueError(f"{len(raw)} reference frames are too few to calibrate a glove")
    if not (np.all(np.isfinite(raw)) and np.all(np.isfinite(q))):
        raise ValueError("reference data contain NaN or inf")
    skip = set()
    if wrist is None:
        # the wrist is not part of the 24-DoF model: without wrist references its two
        # sensors stay uncalibrated (they do not enter any finger joint)
        skip = {s for s in names if s.startswith("wrist")}
        wrist = np.zeros((len(q), 2))
    else:
        wrist = np.asarray(wrist, float)
    x = np.hstack([q, wrist])
    if model == "affine":
        X = np.hstack([raw, np.ones((len(raw), 1))])
        A = X.T @ X + ridge * np.eye(n + 1) * np.trace(X.T @ X) / (n + 1)
        W = np.linalg.solve(A, X.T @ q)
        pred = X @ W
        cal = SensorCalibration(W[:n].T, W[n], names)
        resid = np.sqrt(np.mean((pred - q) ** 2, 0))
        return SensorFit(cal, None, None, None, np.degrees(resid), "affine")
    if model != "per-sensor":
        raise ValueError(f"model must be 'per-sensor' or 'affine', got {model!r}")
    M = joint_to_sensor_matrix(n, 0.0, side)
    gains, offsets = np.zeros(n), np.zeros(n)
    resid = np.zeros(n)
    cross = None
    for i, s in enumerate(names):
        if s in skip:
            gains[i], offsets[i] = 1.0, 128.0
            continue
        a_deg = np.degrees(x @ M[i])
        if s == "thumb_rotation":
            abd = np.degrees(q[:, joint_index("thumb_tmc_abd")])
            X = np.column_stack([np.ones(len(q)), a_deg, abd])
        else:
            X = np.column_stack([np.ones(len(q)), a_deg])
        if np.ptp(a_deg) < 2.0:
            raise ValueError(f"sensor {s}: its joint moves less than 2 degrees in the reference data; "
                             "the gain is not determined (record a posture that moves it)")
        beta, *_ = np.linalg.lstsq(X, raw[:, i], rcond=None)
        if abs(beta[1]) < 1e-9:
            raise ValueError(f"sensor {s} does not respond to its joint")
        gains[i] = 1.0 / beta[1]
        offsets[i] = beta[0]
        if s == "thumb_rotation":
            cross = float(beta[2] / beta[1])
        resid[i] = np.sqrt(np.mean((X @ beta - raw[:, i]) ** 2))
    cal = calibration_from_gains(n, gains, offsets, cross or 0.0, side, dip_ratio)
    keep = np.array([s not in skip for s in names])
    gains = np.where(keep, gains, np.nan)
    offsets = np.where(keep, offsets, np.nan)
    return SensorFit(cal, gains, offsets, cross, resid, "per-sensor", tuple(sorted(skip)))
