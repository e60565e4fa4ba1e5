"""Raw glove values -> joint angles: per-sensor gains and offsets through the glove rules.

The sensor layout and rules live in ``jaxhand._glove_rules``; the calibration file format
(``SensorCalibration``) in ``jaxhand.io``. This module builds per-sensor calibrations.
"""

from __future__ import annotations

import numpy as np

from .._glove_rules import (  # noqa: F401  (re-exported by jaxhand.glove)
    ARCH_WEIGHTS,
    SENSORS_18,
    SENSORS_22,
    WRIST,
    joint_to_sensor_matrix,
    measured_joints,
    sensor_names,
    sensor_to_joint_matrix,
)
from ..io._calibration import SensorCalibration
from .._typing import Side


def calibration_from_gains(n_sensors, gains_deg, offsets, thumb_cross=0.3, side: Side = "right", dip_ratio=2 / 3,
                           middle_abd_fraction=0.0, full=False):
    """Joint angles from per-sensor gains and offsets, as an affine map of the raw values.

    Sensor angles are ``gain * (raw - offset)``; joints follow by
    ``sensor_to_joint_matrix`` (its rules fill in what the glove does not measure).

    Returns a ``SensorCalibration`` that remembers its gains, offsets and rules (so a
    fit can refine them), or, with ``full``, ``(K (26, n), b (26,))`` including the two
    wrist angles.
    """
    names = sensor_names(n_sensors)
    gains_deg = np.asarray(gains_deg, float)
    offsets = np.asarray(offsets, float)
    W = sensor_to_joint_matrix(n_sensors, thumb_cross, side, dip_ratio, middle_abd_fraction, full=True)
    K = W * np.radians(gains_deg)[None, :]
    b = -K @ offsets
    if full:
        return K, b
    rules = {"thumb_cross": float(thumb_cross), "side": side, "dip_ratio": float(dip_ratio),
             "middle_abd_fraction": float(middle_abd_fraction)}
    return SensorCalibration(K[:24], b[:24], names, gains_deg, offsets, rules)


def with_gains(calibration: SensorCalibration, gains_deg, offsets) -> SensorCalibration:
    """The same glove rules as ``calibration`` with new per-sensor gains and offsets."""
    if calibration.rules is None:
        raise ValueError("this calibration is a general affine map, not per-sensor gains and offsets")
    return calibration_from_gains(calibration.n_sensors, gains_deg, offsets, **calibration.rules)
