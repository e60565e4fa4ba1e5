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

from jaxhand import JOINT_NAMES, Side

from jaxhand.glove import (  # noqa: E402  (the glove's sensor layout is glove knowledge)
    ARCH_WEIGHTS,
    calibration_from_gains,
    joint_to_sensor_matrix,
    sensor_names,
)


@dataclass
class CyberGloveModel:
    """Joint angles -> raw CyberGlove bytes, with ground-truth parameters.

    Attributes:
        n_sensors: 18 or 22.
        gains: ``(n_sensors,)`` degrees per count (signed).
        offsets: ``(n_sensors,)`` counts at zero sensor angle.
        thumb_cross: how much thumb abduction the thumb-rotation sensor reads.
        noise_counts: SD of sensor noise before quantisation, counts.
        drop_prob, corrupt_prob: per-record probabilities used by ``to_records``.
    """

    n_sensors: int = 22
    gains: np.ndarray = None
    offsets: np.ndarray = None
    thumb_cross: float = 0.3
    noise_counts: float = 0.3
    drop_prob: float = 0.0
    corrupt_prob: float = 0.0
    side: Side = "right"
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

    def to_records(self, raw, head: str = "S", timestamps=None, status: bool = False, seed: int = 0):
        """The byte stream a glove would send for ``raw (N, n)``, with this model's
        ``drop_prob`` (record missing) and ``corrupt_prob`` (a 0 inside the record, which
        a correct reader drops). Returns ``(bytes, kept)``: ``kept (N,)`` marks the records
        a reader must deliver."""
        from jaxhand.glove import encode_record

        rng = np.random.default_rng(seed)
        out = bytearray()
        kept = np.zeros(len(raw), bool)
        for i, r in enumerate(np.asarray(raw)):
            if rng.random() < self.drop_prob:
                continue
            rec = bytearray(encode_record(r, head, None if timestamps is None else int(timestamps[i]),
                                          0x01 if status else None))
            if rng.random() < self.corrupt_prob:
                rec[1 + int(rng.integers(self.n_sensors))] = 0
            else:
                kept[i] = True
            out += rec
        return bytes(out), kept

    def raw_to_sensor_angles_deg(self, raw) -> np.ndarray:
        return self.gains * (np.asarray(raw, float) - self.offsets)

    def affine_inverse(self, dip_ratio: float = 2 / 3, middle_abd_fraction: float = 0.0):
        """``(K (26, n), b (26,))`` radians: joints (then wrist) ``= K raw + b``.

        Exact for every joint the glove measures; the rest follow the rules of
        ``jaxhand.glove.calibration_from_gains`` (CMC joints share the palm arch in
        proportion to the arch weights, middle abduction is the reference, on 18-sensor
        gloves DIP = ``dip_ratio`` * PIP).
        """
        return calibration_from_gains(self.n_sensors, self.gains, self.offsets, self.thumb_cross, self.side,
                                      dip_ratio, middle_abd_fraction, full=True)

    def to_angles(self, raw, **rules):
        """``(q (N, 24), wrist (N, 2))`` radians from raw values, by ``affine_inverse``."""
        K, b = self.affine_inverse(**rules)
        x = np.asarray(raw, float) @ K.T + b
        return x[..., :24], x[..., 24:]

    def representable(self, q, dip_ratio: float = 2 / 3, middle_abd_fraction: float = 0.0) -> np.ndarray:
        """``q (..., 24)`` as this glove reports it with exact sensors: the joints it does not
        measure follow its rules (CMC joints from the palm arch, abductions relative to the
        middle finger, DIPs from PIPs on 18 sensors). Data made this way fit the glove's
        model exactly, so a fit of its sensors has no rule error to absorb."""
        from jaxhand.glove import sensor_to_joint_matrix

        W = sensor_to_joint_matrix(self.n_sensors, self.thumb_cross, self.side, dip_ratio, middle_abd_fraction)
        return np.asarray(q, float) @ (W @ self._M[:, :24]).T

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
