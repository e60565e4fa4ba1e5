"""Synthetic users: hand geometries drawn from published anthropometry.

Hand length and breadth: ANSUR II (2012), bivariate normal per sex with the measured
correlation. Segment lengths: Buchholz et al. fractions of hand length, each scaled by an
individual factor (SD ``segment_sd``, 3 % by default).
"""

from __future__ import annotations

from typing import Literal

from dataclasses import dataclass

import numpy as np

from jaxhand import HandGeometry

# mm: mean length, SD, mean breadth, SD, correlation
ANSUR = {"men": (193.3, 9.9, 88.3, 4.4, 0.58), "women": (181.1, 10.1, 78.2, 3.8, 0.57)}
POPULATIONS = ("adult", "men", "women")


@dataclass(frozen=True)
class SyntheticUser:
    """A synthetic person and their hand. Lengths in metres."""

    user_id: int
    sex: str
    side: str
    hand_length: float
    hand_breadth: float
    geometry: HandGeometry
    seed: int

    def to_dict(self) -> dict:
        return {"user_id": self.user_id, "sex": self.sex, "side": self.side, "seed": self.seed,
                "hand_length_mm": self.hand_length * 1000, "hand_breadth_mm": self.hand_breadth * 1000,
                "geometry": self.geometry.to_dict()}


def sample_users(n: int, seed: int, population: Literal["adult", "men", "women"] = "adult", left_fraction: float = 0.5,
                 segment_sd: float = 0.03) -> list[SyntheticUser]:
    """``n`` users; ``population`` is ``"adult"`` (men and women, half each), ``"men"`` or ``"women"``.

    Same seed, same users. Each user's geometry differs from the anthropometric scaling
    of their hand size by an individual factor per segment.
    """
    if population not in POPULATIONS:
        raise ValueError(f"population must be one of {', '.join(POPULATIONS)}, got {population!r}")
    if n < 0:
        raise ValueError("n must be >= 0")
    rng = np.random.default_rng(seed)
    users = []
    for i in range(n):
        sex = population if population != "adult" else ("men" if rng.random() < 0.5 else "women")
        mL, sL, mB, sB, r = ANSUR[sex]
        cov = [[sL**2, r * sL * sB], [r * sL * sB, sB**2]]
        L, B = rng.multivariate_normal([mL, mB], cov)
        side = "left" if rng.random() < left_fraction else "right"
        base = HandGeometry.from_hand_size(L / 1000, B / 1000, side)
        thumb = np.asarray(base.thumb_lengths) * (1 + segment_sd * rng.standard_normal(3))
        fingers = np.asarray(base.finger_lengths) * (1 + segment_sd * rng.standard_normal((4, 4)))
        g = HandGeometry(thumb, fingers, np.asarray(base.bases), side)
        users.append(SyntheticUser(i, sex, side, L / 1000, B / 1000, g, int(rng.integers(2**31))))
    return users
