"""A CyberGlove sensor model with known parameters: joint angles -> raw sensor bytes.

Sensor order and facts: ``../shared/docs/cyberglove-protocol.md``. Each sensor reads a
*sensor angle* (degrees) that is a linear combination of joint angles: most are one
joint; abduction sensors read the difference between neighbouring fingers; the thumb
rotation sensor is cross-coupled with thumb abduction; the palm-arch sensor reads a
weighted sum of the CMC joints. Then ``raw = offset + sensor_angle / gain`` (so
``angle = gain * (raw - offset)``, gain in degrees per count, sign per sensor), noise,
rounding, saturation to 1..254. The parameters are the ground truth calibration must find.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from jaxhand import JOINT_NAMES, joint_index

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
class CyberGloveModel:
    """Joint angles -> raw CyberGlove bytes, with ground-truth parameters.

    Attributes:
        n_sensors: 18 or 22.
        gains: ``(n_sensors,)`` degrees per count (signed).
        offsets: ``(n_sensors,)`` counts at zero sensor angle.
        thumb_cross: how much thumb abduction the thumb-rotation sensor reads.
        noise_counts: SD of sensor noise before quantisation, counts.
        drop_prob, corrupt_prob: per-record probabilities used by ``records``.
    """

    n_sensors: int = 22
    gains: np.ndarray = None
    offsets: np.ndarray = None
    thumb_cross: float = 0.3
    noise_counts: float = 0.3
    drop_prob: float = 0.0
    corrupt_prob: float = 0.0
    side: str = "right"
    seed: int = 0
    _M: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        names = sensor_names(self.n_sensors)
        rng = np.random.default_rng(self.seed)
        if self.gains is None:
            mag = rng.uniform(0.7, 1.8, len(names))
            sign = np.where(rng.random(len(names)) < 0.25, -1.0, 1.0)
            self.gains = mag * sign
        if self.offsets is None:
            # keep the expected angle range inside 1..254 for the gain's sign
            self.offsets = np.where(self.gains > 0, rng.uniform(60, 100, len(names)), rng.uniform(160, 200, len(names)))
        self.gains = np.asarray(self.gains, float)
        self.offsets = np.asarray(self.offsets, float)
        if self.gains.shape != (len(names),) or self.offsets.shape != (len(names),):
            raise ValueError(f"gains and offsets must have shape ({len(names)},)")
        if np.any(np.abs(self.gains) < 1e-6):
            raise ValueError("a sensor gain is zero")
        self._M = joint_to_sensor_matrix(self.n_sensors, self.thumb_cross, self.side)

    @property
    def sensor_names(self) -> tuple[str, ...]:
        return sensor_names(self.n_sensors)

    def sensor_angles_deg(self, q, wrist=None) -> np.ndarray:
        """``(N, n_sensors)`` sensor angles, degrees, from ``q (N, 24)`` and wrist ``(N, 2)`` radians."""
        q = np.atleast_2d(np.asarray(q, float))
        wrist = np.zeros((len(q), 2)) if wrist is None else np.atleast_2d(np.asarray(wrist, float))
        return np.degrees(np.hstack([q, wrist]) @ self._M.T)

    def to_raw(self, q, wrist=None, seed: int | None = None, noise: bool = True) -> np.ndarray:
        """``(N, n_sensors)`` uint8 raw values in 1..254 (noise, rounding, saturation)."""
        a = self.sensor_angles_deg(q, wrist)
        raw = self.offsets + a / self.gains
        if noise and self.noise_counts > 0:
            rng = np.random.default_rng(self.seed + 1 if seed is None else seed)
            raw = raw + self.noise_counts * rng.standard_normal(raw.shape)
        return np.clip(np.round(raw), 1, 254).astype(np.uint8)

    def raw_to_sensor_angles_deg(self, raw) -> np.ndarray:
        return self.gains * (np.asarray(raw, float) - self.offsets)

    def affine_inverse(self, dip_ratio: float = 2 / 3, middle_abd_fraction: float = 0.0):
        """``(K (26, n), b (26,))`` radians: joints (then wrist) ``= K raw + b``.

        Exact for every joint the glove measures; the rest follow stated rules: the
        CMC joints share the palm arch in proportion to the arch weights (the
        least-norm split); middle MCP abduction is ``middle_abd_fraction`` times the
        middle-index sensor (the middle is the reference finger); on 18-sensor gloves
        DIP = ``dip_ratio`` * PIP.
        """
        M = self._M.copy()
        names = self.sensor_names
        # Add rows that fix what the sensors leave free, then solve the square system.
        extra_rows, extra_rhs = [], []
        j = joint_index
        row = np.zeros(26)
        row[j("middle_mcp_abd")] = 1.0
        extra_rows.append(row)
        extra_rhs.append(("sensor", names.index("middle_index_abduction"), middle_abd_fraction))
        arch_names = list(ARCH_WEIGHTS)
        w = np.array([ARCH_WEIGHTS[n] for n in arch_names])
        # least-norm split: cmc = w * arch / |w|^2  -> constraints cmc_i / w_i equal
        for a, b_ in zip(arch_names[:-1], arch_names[1:]):
            row = np.zeros(26)
            row[j(a)], row[j(b_)] = 1.0 / ARCH_WEIGHTS[a], -1.0 / ARCH_WEIGHTS[b_]
            extra_rows.append(row)
            extra_rhs.append(None)
        if self.n_sensors == 18:
            for f in ("index", "middle", "ring", "little"):
                row = np.zeros(26)
                row[j(f"{f}_dip_flex")], row[j(f"{f}_pip_flex")] = 1.0, -dip_ratio
                extra_rows.append(row)
                extra_rhs.append(None)
        S = np.vstack([M, np.array(extra_rows)])  # (26, 26)
        if S.shape != (26, 26) or abs(np.linalg.det(S)) < 1e-9:
            raise AssertionError("sensor model is not invertible")
        Sinv = np.linalg.inv(S)
        n = len(names)
        # sensor angles (rad) = radians(gain * (raw - offset)); rhs of extra rows:
        G = np.zeros((26, n))
        G[:n] = np.diag(np.radians(self.gains))
        for r, spec in enumerate(extra_rhs):
            if spec is not None:
                _, idx, frac = spec
                G[n + r, idx] = frac * np.radians(self.gains[idx])
        K = Sinv @ G
        b = -K @ self.offsets
        return K, b

    def to_angles(self, raw, **rules):
        """``(q (N, 24), wrist (N, 2))`` radians from raw values, by ``affine_inverse``."""
        K, b = self.affine_inverse(**rules)
        x = np.asarray(raw, float) @ K.T + b
        return x[..., :24], x[..., 24:]

    def measured_joints(self) -> tuple[str, ...]:
        """Joints the glove determines without a rule (abductions: relative to middle)."""
        skip = {"middle_mcp_abd", "index_mcp_abd", "ring_mcp_abd", "little_mcp_abd"} | set(ARCH_WEIGHTS)
        if self.n_sensors == 18:
            skip |= {f"{f}_dip_flex" for f in ("index", "middle", "ring", "little")}
        return tuple(n for n in JOINT_NAMES if n not in skip)

    def to_dict(self) -> dict:
        return {"n_sensors": self.n_sensors, "sensor_names": list(self.sensor_names),
                "gains_deg_per_count": self.gains.tolist(), "offsets_counts": self.offsets.tolist(),
                "thumb_cross": self.thumb_cross, "noise_counts": self.noise_counts, "side": self.side,
                "drop_prob": self.drop_prob, "corrupt_prob": self.corrupt_prob, "seed": self.seed}

    @classmethod
    def from_dict(cls, d) -> "CyberGloveModel":
        return cls(d["n_sensors"], np.array(d["gains_deg_per_count"]), np.array(d["offsets_counts"]),
                   d["thumb_cross"], d["noise_counts"], d.get("drop_prob", 0.0), d.get("corrupt_prob", 0.0),
                   d.get("side", "right"), d.get("seed", 0))
