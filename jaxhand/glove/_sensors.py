"""Raw glove values -> joint angles: per-sensor gain/offset, or the general affine map.

``SensorCalibration`` holds ``K (24, n)`` and ``b (24,)`` (radians per count, radians) so
that ``q = K raw + b``: the most general map (cross-coupled abduction and thumb sensors
included). A per-sensor calibration (``angle = gain * (raw - offset)``, gains in degrees
per count as glove calibration files give them) is the special case whose ``K`` routes
each sensor to its joint(s). Calibrations are fitted by ``fitting`` and saved as JSON.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .._names import JOINT_NAMES, N_JOINTS

CALIBRATION_FORMAT = "jaxhand-glove-calibration"


@dataclass
class SensorCalibration:
    """``q = K raw + b`` (radians), for a glove with ``n`` sensors.

    Attributes:
        K: ``(24, n)`` radians per count.
        b: ``(24,)`` radians.
        sensor_names: the glove's sensor order.
        gains_deg, offsets: per-sensor values when the calibration came from them (else None).
    """

    K: np.ndarray
    b: np.ndarray
    sensor_names: tuple[str, ...]
    gains_deg: np.ndarray | None = None
    offsets: np.ndarray | None = None

    def __post_init__(self):
        self.K = np.asarray(self.K, float)
        self.b = np.asarray(self.b, float)
        n = len(self.sensor_names)
        if self.K.shape != (N_JOINTS, n) or self.b.shape != (N_JOINTS,):
            raise ValueError(f"K must be (24, {n}) and b (24,), got {self.K.shape} and {self.b.shape}")
        if not (np.all(np.isfinite(self.K)) and np.all(np.isfinite(self.b))):
            raise ValueError("calibration contains NaN or inf")

    @property
    def n_sensors(self) -> int:
        return len(self.sensor_names)

    @classmethod
    def from_gains(cls, gains_deg, offsets, sensor_to_joints: np.ndarray, sensor_names) -> "SensorCalibration":
        """Per-sensor ``angle = gain * (raw - offset)`` (degrees), then ``q = W angles``.

        ``sensor_to_joints`` is ``(24, n)``: how each sensor angle reaches the joints
        (the pseudo-inverse of the joint-to-sensor map, fixed rules for what the glove
        does not measure).
        """
        g = np.radians(np.asarray(gains_deg, float))
        o = np.asarray(offsets, float)
        W = np.asarray(sensor_to_joints, float)
        K = W * g[None, :]
        b = -K @ o
        return cls(K, b, tuple(sensor_names), np.asarray(gains_deg, float), o)

    def apply(self, raw) -> np.ndarray:
        """``raw (..., n)`` counts -> ``q (..., 24)`` radians."""
        raw = np.asarray(raw, float)
        if raw.shape[-1] != self.n_sensors:
            raise ValueError(f"raw must have {self.n_sensors} sensor values per record, got {raw.shape[-1]}")
        return raw @ self.K.T + self.b

    def to_dict(self) -> dict:
        d = {"format": CALIBRATION_FORMAT, "version": 1, "sensor_names": list(self.sensor_names),
             "joint_names": list(JOINT_NAMES), "K_deg_per_count": np.degrees(self.K).tolist(),
             "b_deg": np.degrees(self.b).tolist()}
        if self.gains_deg is not None:
            d["gains_deg_per_count"] = self.gains_deg.tolist()
            d["offsets_counts"] = self.offsets.tolist()
        return d

    @classmethod
    def from_dict(cls, d) -> "SensorCalibration":
        if d.get("format") != CALIBRATION_FORMAT or d.get("version") != 1:
            raise ValueError(f"not a version-1 {CALIBRATION_FORMAT} file")
        if list(d.get("joint_names", JOINT_NAMES)) != list(JOINT_NAMES):
            raise ValueError("calibration joint order differs from JOINT_NAMES")
        gains = d.get("gains_deg_per_count")
        return cls(np.radians(d["K_deg_per_count"]), np.radians(d["b_deg"]), tuple(d["sensor_names"]),
                   None if gains is None else np.asarray(gains), None if gains is None else np.asarray(d["offsets_counts"]))

    def save(self, path) -> None:
        from .._recording import atomic_output

        with atomic_output(path) as fh:
            json.dump(self.to_dict(), fh, indent=2)

    @classmethod
    def load(cls, path) -> "SensorCalibration":
        try:
            return cls.from_dict(json.loads(Path(path).read_text()))
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"cannot read calibration {path}: {e}") from None
