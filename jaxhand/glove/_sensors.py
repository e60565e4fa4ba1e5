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

from .._names import JOINT_NAMES, N_JOINTS, joint_index

CALIBRATION_FORMAT = "jaxhand-glove-calibration"

SENSORS_22 = (
    "thumb_rotation", "thumb_mcp", "thumb_ip", "thumb_abduction",
    "index_mcp", "index_pip", "index_dip",
    "middle_mcp", "middle_pip", "middle_dip", "middle_index_abduction",
    "ring_mcp", "ring_pip", "ring_dip", "ring_middle_abduction",
    "little_mcp", "little_pip", "little_dip", "little_ring_abduction",
    "palm_arch", "wrist_pitch", "wrist_yaw",
)
SENSORS_18 = tuple(s for s in SENSORS_22 if not s.endswith("_dip"))
# Which joints a sensor measures exactly (given the others), for the round-trip check.
WRIST = ("wrist_pitch", "wrist_yaw")
ARCH_WEIGHTS = {"index_cmc_flex": 0.2, "middle_cmc_flex": 0.3, "ring_cmc_flex": 0.8, "little_cmc_flex": 1.0}


def sensor_names(n_sensors: int) -> tuple[str, ...]:
    if n_sensors not in (18, 22):
        raise ValueError(f"a CyberGlove has 18 or 22 sensors, got {n_sensors}")
    return SENSORS_22 if n_sensors == 22 else SENSORS_18


def joint_to_sensor_matrix(n_sensors: int, thumb_cross: float = 0.3, side: str = "right") -> np.ndarray:
    """``(n_sensors, 26)``: sensor angles from the 24 joints then wrist pitch and yaw."""
    names = sensor_names(n_sensors)
    M = np.zeros((len(names), 26))
    j = joint_index
    abd_sign = -1.0 if side == "left" else 1.0
    for i, s in enumerate(names):
        if s == "thumb_rotation":
            M[i, j("thumb_tmc_flex")], M[i, j("thumb_tmc_abd")] = 1.0, thumb_cross
        elif s == "thumb_abduction":
            M[i, j("thumb_tmc_abd")] = -1.0 * abd_sign  # angle between thumb and index opens
        elif s == "thumb_mcp":
            M[i, j("thumb_mcp_flex")] = 1.0
        elif s == "thumb_ip":
            M[i, j("thumb_ip_flex")] = 1.0
        elif s.endswith("_abduction"):
            a, b = s.split("_")[:2]  # e.g. middle_index: angle between index and middle
            # radial finger minus ulnar finger (positive abduction is radial)
            radial, ulnar = {"middle_index": ("index", "middle"), "ring_middle": ("middle", "ring"),
                             "little_ring": ("ring", "little")}[f"{a}_{b}"]
            M[i, j(f"{radial}_mcp_abd")], M[i, j(f"{ulnar}_mcp_abd")] = abd_sign, -abd_sign
        elif s == "palm_arch":
            for name, w in ARCH_WEIGHTS.items():
                M[i, j(name)] = w
        elif s in WRIST:
            M[i, 24 + WRIST.index(s)] = abd_sign if s == "wrist_yaw" else 1.0
        else:
            finger, joint = s.split("_")
            M[i, j(f"{finger}_{joint}_flex")] = 1.0
    return M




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

    def with_gains(self, gains_deg, offsets) -> "SensorCalibration":
        """The same glove rules with new per-sensor gains and offsets."""
        if self.rules is None:
            raise ValueError("this calibration is a general affine map, not per-sensor gains and offsets")
        return calibration_from_gains(self.n_sensors, gains_deg, offsets, **self.rules)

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


def find_calibration(calibration, directory):
    """``calibration`` as a ``SensorCalibration`` (an object or the path of its file), or by
    default ``directory/calibration.json`` if there is one, else None."""
    if calibration is None and (Path(directory) / "calibration.json").exists():
        calibration = Path(directory) / "calibration.json"
    if calibration is not None and not isinstance(calibration, SensorCalibration):
        calibration = SensorCalibration.load(calibration)
    return calibration


def sensor_to_joint_matrix(n_sensors, thumb_cross=0.3, side="right", dip_ratio=2 / 3, middle_abd_fraction=0.0,
                           full=False) -> np.ndarray:
    """``W (24, n)`` radians of joint per radian of sensor angle: ``q = W a``.

    Inverts the joint-to-sensor map, completed by rules for what the glove does not
    measure: the CMC joints share the palm arch in proportion to ``ARCH_WEIGHTS`` (the
    least-norm split), middle MCP abduction is ``middle_abd_fraction`` times the
    middle-index sensor (the middle finger is the reference), and on 18-sensor gloves
    DIP = ``dip_ratio`` * PIP. With ``full``, ``(26, n)``: the two wrist angles too.
    """
    names = sensor_names(n_sensors)
    M = joint_to_sensor_matrix(n_sensors, thumb_cross, side)
    j = joint_index
    rows, rhs = [], []
    row = np.zeros(26)
    row[j("middle_mcp_abd")] = 1.0
    rows.append(row)
    rhs.append((names.index("middle_index_abduction"), middle_abd_fraction))
    arch = list(ARCH_WEIGHTS)
    for a, b_ in zip(arch[:-1], arch[1:]):
        row = np.zeros(26)
        row[j(a)], row[j(b_)] = 1.0 / ARCH_WEIGHTS[a], -1.0 / ARCH_WEIGHTS[b_]
        rows.append(row)
        rhs.append(None)
    if n_sensors == 18:
        for f in ("index", "middle", "ring", "little"):
            row = np.zeros(26)
            row[j(f"{f}_dip_flex")], row[j(f"{f}_pip_flex")] = 1.0, -dip_ratio
            rows.append(row)
            rhs.append(None)
    S = np.vstack([M, np.array(rows)])
    n = len(names)
    E = np.zeros((26, n))  # sensor angles -> right-hand side of S x = E a
    E[:n] = np.eye(n)
    for r, spec in enumerate(rhs):
        if spec is not None:
            idx, frac = spec
            E[n + r, idx] = frac
    W = np.linalg.solve(S, E)
    return W if full else W[:24]


def calibration_from_gains(n_sensors, gains_deg, offsets, thumb_cross=0.3, side="right", dip_ratio=2 / 3,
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


def measured_joints(n_sensors: int) -> tuple[str, ...]:
    """Joints a glove determines from its own sensors, without a rule: the thumb and the
    finger flexions (DIPs only on the 22-sensor glove). CMC joints come from the palm
    arch by a fixed split and absolute MCP abductions from relative sensors with the
    middle finger as reference, so couplings among them cannot be measured by the glove."""
    sensor_names(n_sensors)
    out = [n for n in JOINT_NAMES if n.startswith("thumb_")]
    for f in ("index", "middle", "ring", "little"):
        out += [f"{f}_mcp_flex", f"{f}_pip_flex"] + ([f"{f}_dip_flex"] if n_sensors == 22 else [])
    return tuple(n for n in JOINT_NAMES if n in out)
