"""Joint ranges (Table III of Cobos et al. 2008) as data, and reference postures.

Reading of the printed table (argued in docs/paper-notes.md):

* A cell "a - b" gives the active value a and the passive value b; a single value is
  both. Flexion is the upper limit, extension the (negative) lower limit.
* The abduction/adduction column is the whole sweep. For the fingers it is split evenly
  about the straight finger: index 60 deg -> [-30, +30] deg; positive abduction turns a
  finger towards the thumb (radially). For the thumb it is measured from the spread
  thumb (q = 0) across the palm towards the index: [0, 45] active, [0, 60] passive.
* MCP and PIP flexion are kept as printed (PIP 110-135 deg > MCP 90 deg, as Kapandji
  measured), not swapped.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ._names import JOINT_NAMES, N_JOINTS, joint_index
from ._typing import LimitKind

# name: (active lower, active upper, passive lower, passive upper), degrees
_TABLE_III_DEG: dict[str, tuple[float, float, float, float]] = {
    "thumb_tmc_abd": (0.0, 45.0, 0.0, 60.0),
    "thumb_tmc_flex": (-15.0, 50.0, -15.0, 90.0),
    "thumb_mcp_flex": (0.0, 75.0, 0.0, 80.0),
    "thumb_ip_flex": (-5.0, 75.0, -10.0, 80.0),
}
_CMC = {"index": 5.0, "middle": 5.0, "ring": 10.0, "little": 15.0}
_ABD = {"index": 60.0, "middle": 45.0, "ring": 45.0, "little": 50.0}
_PIP = {"index": 110.0, "middle": 110.0, "ring": 120.0, "little": 135.0}
_DIP = {"index": (80.0, 90.0), "middle": (80.0, 90.0), "ring": (80.0, 90.0), "little": (90.0, 90.0)}
for _f in ("index", "middle", "ring", "little"):
    _TABLE_III_DEG[f"{_f}_cmc_flex"] = (0.0, _CMC[_f], 0.0, _CMC[_f])
    _TABLE_III_DEG[f"{_f}_mcp_abd"] = (-_ABD[_f] / 2, _ABD[_f] / 2, -_ABD[_f] / 2, _ABD[_f] / 2)
    _TABLE_III_DEG[f"{_f}_mcp_flex"] = (-30.0, 90.0, -40.0, 90.0)
    _TABLE_III_DEG[f"{_f}_pip_flex"] = (0.0, _PIP[_f], 0.0, _PIP[_f])
    _TABLE_III_DEG[f"{_f}_dip_flex"] = (-5.0, _DIP[_f][0], -5.0, _DIP[_f][1])

KINDS = ("active", "passive")


class JointLimits(NamedTuple):
    """Lower and upper joint limits, each ``(24,)`` radians in ``JOINT_NAMES`` order."""

    lower: np.ndarray
    upper: np.ndarray

    @classmethod
    def from_arrays(cls, lower, upper) -> "JointLimits":
        """Validated limits: finite, shape (24,), radians, lower < upper for every joint."""
        lower = np.asarray(lower, dtype=float)
        upper = np.asarray(upper, dtype=float)
        if lower.shape != (N_JOINTS,) or upper.shape != (N_JOINTS,):
            raise ValueError(f"limits must have shape (24,), got {lower.shape} and {upper.shape}")
        if not (np.all(np.isfinite(lower)) and np.all(np.isfinite(upper))):
            raise ValueError("limits contain NaN or inf")
        bad = [JOINT_NAMES[i] for i in np.flatnonzero(lower >= upper)]
        if bad:
            raise ValueError(f"limit table has lower >= upper for: {', '.join(bad)}")
        if np.max(np.abs(np.concatenate([lower, upper]))) > np.pi:
            raise ValueError("limits outside [-pi, pi]: they look like degrees, not radians")
        return cls(lower, upper)

    def contains(self, q, atol: float = 1e-9) -> np.ndarray:
        """``(...,)`` bool: whether each posture ``q (..., 24)`` lies within the limits."""
        q = np.asarray(q)
        return np.all((q >= self.lower - atol) & (q <= self.upper + atol), axis=-1)

    def violations(self, q, atol: float = 1e-9) -> np.ndarray:
        """``(..., 24)`` radians by which each joint lies outside its range (0 inside)."""
        q = np.asarray(q)
        v = np.maximum(self.lower - q, 0.0) + np.maximum(q - self.upper, 0.0)
        return np.where(v > atol, v, 0.0)

    def outside_counts(self, q, atol: float = 1e-9) -> dict:
        """``{joint: frames}`` of ``q (N, 24)`` outside the limits, for the joints with any
        (NaN counts as inside: a missing value is not out of range)."""
        with np.errstate(invalid="ignore"):
            n = np.count_nonzero(self.violations(q, atol), axis=0)
        return {j: int(k) for j, k in zip(JOINT_NAMES, np.atleast_1d(n)) if k}

    def clip(self, q):
        return np.clip(q, self.lower, self.upper)


def joint_limits(kind: LimitKind = "active") -> JointLimits:
    """Table III ranges, ``(lower, upper)`` each ``(24,)`` radians, ``JOINT_NAMES`` order.

    ``kind`` is ``"active"`` (voluntary range, the default) or ``"passive"``.
    """
    if kind not in KINDS:
        raise ValueError(f"kind must be 'active' or 'passive', got {kind!r}")
    lo, hi = _TABLE_III_RAD[kind]
    return JointLimits(lo.copy(), hi.copy())  # fresh arrays: a caller may change them


def _table_iii_radians(kind):
    col = 0 if kind == "active" else 2
    lo = np.radians([_TABLE_III_DEG[n][col] for n in JOINT_NAMES])
    hi = np.radians([_TABLE_III_DEG[n][col + 1] for n in JOINT_NAMES])
    return JointLimits.from_arrays(lo, hi)  # validated once


# every solver call without limits of its own reads these (a one-hand call: 20 us saved)
_TABLE_III_RAD = {kind: _table_iii_radians(kind) for kind in KINDS}


def limits_table_deg() -> dict[str, tuple[float, float, float, float]]:
    """The Table III reading used here, degrees: name -> (act lo, act hi, pas lo, pas hi)."""
    return dict(_TABLE_III_DEG)


def _posture(**deg) -> np.ndarray:
    q = np.zeros(N_JOINTS)
    for name, v in deg.items():
        q[joint_index(name)] = np.radians(v)
    return q


def _fist() -> np.ndarray:
    d = dict(thumb_tmc_abd=20.0, thumb_tmc_flex=40.0, thumb_mcp_flex=50.0, thumb_ip_flex=60.0)
    for f, cmc in zip(("index", "middle", "ring", "little"), (2.0, 3.0, 6.0, 10.0)):
        d.update({f"{f}_cmc_flex": cmc, f"{f}_mcp_flex": 85.0, f"{f}_pip_flex": 100.0, f"{f}_dip_flex": 70.0})
    return _posture(**d)


def _spread() -> np.ndarray:
    return _posture(thumb_tmc_abd=0.0, index_mcp_abd=20.0, middle_mcp_abd=5.0,
                    ring_mcp_abd=-10.0, little_mcp_abd=-20.0)


def _pinch() -> np.ndarray:
    return _posture(thumb_tmc_abd=15.0, thumb_tmc_flex=30.0, thumb_mcp_flex=25.0, thumb_ip_flex=20.0,
                    index_mcp_flex=45.0, index_pip_flex=45.0, index_dip_flex=30.0)


POSTURES = {"flat": lambda: np.zeros(N_JOINTS), "fist": _fist, "spread": _spread, "pinch": _pinch}


def named_posture(name: str) -> np.ndarray:
    """A reference posture ``(24,)`` radians: ``flat``, ``fist``, ``spread`` or ``pinch``."""
    try:
        return POSTURES[name]()
    except KeyError:
        raise ValueError(f"unknown posture {name!r}; expected one of {', '.join(POSTURES)}") from None


def _check_at_import() -> None:
    for kind in KINDS:
        lim = joint_limits(kind)
        for p in ("flat", "fist"):
            if not lim.contains(named_posture(p)):
                raise AssertionError(f"the {p} posture lies outside the {kind} limits")
    act, pas = joint_limits("active"), joint_limits("passive")
    assert np.all(pas.lower <= act.lower) and np.all(pas.upper >= act.upper)


_check_at_import()


def resting_prior(limits: JointLimits) -> np.ndarray:
    """``(24,)`` the posture solvers resolve redundancy towards: 0.3 of each range's
    midpoint, within the limits (a nearly straight, relaxed hand)."""
    return np.clip(0.5 * (np.asarray(limits.lower) + np.asarray(limits.upper)) * 0.3, limits.lower, limits.upper)
