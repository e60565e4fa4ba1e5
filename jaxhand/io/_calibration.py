"""Glove calibration files: ``q = K raw + b``, read, written and applied in one place.

``SensorCalibration`` holds ``K (24, n)`` and ``b (24,)`` (radians per count, radians) so
that ``q = K raw + b``: the most general map (cross-coupled abduction and thumb sensors
included). A per-sensor calibration (``angle = gain * (raw - offset)``, gains in degrees
per count as glove calibration files give them) is the special case whose ``K`` routes
each sensor to its joint(s) (``jaxhand.glove.calibration_from_gains``). Recordings, glove
sessions and the recorder apply a calibration through ``apply_calibration`` only.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .._names import JOINT_NAMES, N_JOINTS
from ._atomic import atomic_output
from ._errors import RecordingError
from ._json import read_json

CALIBRATION_FORMAT = "jaxhand-glove-calibration"


@dataclass
class SensorCalibration:
    """``q = K raw + b`` (radians), for a glove with ``n`` sensors.

    Attributes:
        K: ``(24, n)`` radians per count.
        b: ``(24,)`` radians.
        sensor_names: the glove's sensor order.
        gains_deg, offsets: per-sensor values when the calibration came from them (else None).
        rules: the glove rules ``calibration_from_gains`` used with them (else None).
    """

    K: np.ndarray
    b: np.ndarray
    sensor_names: tuple[str, ...]
    gains_deg: np.ndarray | None = None
    offsets: np.ndarray | None = None
    rules: dict | None = None  # thumb_cross, side, dip_ratio, middle_abd_fraction of a per-sensor map

    def __post_init__(self):
        self.K = np.asarray(self.K, float)
        self.b = np.asarray(self.b, float)
        n = len(self.sensor_names)
        if self.K.shape != (N_JOINTS, n) or self.b.shape != (N_JOINTS,):
            raise ValueError(f"K must be (24, {n}) and b (24,), got {self.K.shape} and {self.b.shape}")
        if not (np.all(np.isfinite(self.K)) and np.all(np.isfinite(self.b))):
            raise ValueError("calibration contains NaN or inf")
        if self.rules is not None:
            keys = {"thumb_cross", "side", "dip_ratio", "middle_abd_fraction"}
            if set(self.rules) != keys or self.rules["side"] not in ("right", "left"):
                raise ValueError(f"calibration rules must be {sorted(keys)} with side 'right' or 'left', "
                                 f"got {self.rules}")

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
        if self.rules is not None:
            d["rules"] = dict(self.rules)
        return d

    @classmethod
    def from_dict(cls, d) -> "SensorCalibration":
        if d.get("format") != CALIBRATION_FORMAT or d.get("version") != 1:
            raise ValueError(f"not a version-1 {CALIBRATION_FORMAT} file")
        if list(d.get("joint_names", JOINT_NAMES)) != list(JOINT_NAMES):
            raise ValueError("calibration joint order differs from JOINT_NAMES")
        gains = d.get("gains_deg_per_count")
        return cls(np.radians(d["K_deg_per_count"]), np.radians(d["b_deg"]), tuple(d["sensor_names"]),
                   None if gains is None else np.asarray(gains), None if gains is None else np.asarray(d["offsets_counts"]),
                   d.get("rules"))

    def save(self, path) -> None:
        with atomic_output(path) as fh:
            json.dump(self.to_dict(), fh, indent=2)

    @classmethod
    def load(cls, path) -> "SensorCalibration":
        try:
            return cls.from_dict(read_json(path, "calibration"))
        except ValueError as e:
            text = str(e) if str(path) in str(e) else f"{path}: {e}"
            raise ValueError(f"cannot read calibration: {text}") from None


def find_calibration(calibration, directory):
    """``calibration`` as a ``SensorCalibration`` (an object or the path of its file), or by
    default ``directory/calibration.json`` if there is one, else None."""
    if calibration is None and (Path(directory) / "calibration.json").exists():
        calibration = Path(directory) / "calibration.json"
    if calibration is not None and not isinstance(calibration, SensorCalibration):
        calibration = SensorCalibration.load(calibration)
    return calibration


def apply_calibration(calibration, raw, directory, where) -> tuple[object, np.ndarray | None]:
    """The one place raw counts become angles when a file is loaded.

    ``calibration``: a ``SensorCalibration``, its file, or None for ``directory``'s own
    ``calibration.json`` (if any). ``raw (N, n)`` counts (or None); ``where`` names the
    file in errors. Returns ``(calibration or None, q (N, 24) radians or None)``.
    """
    try:
        calibration = find_calibration(calibration, directory)
    except ValueError as e:
        raise RecordingError(str(e)) from None
    if calibration is None:
        return None, None
    if raw is None:
        raise RecordingError(f"{where}: a glove calibration was given but the file has no raw_ columns")
    if calibration.n_sensors != raw.shape[1]:
        raise RecordingError(f"{where}: the calibration is for {calibration.n_sensors} sensors, the file has {raw.shape[1]}")
    return calibration, calibration.apply(raw)
