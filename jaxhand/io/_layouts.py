"""Layouts: how the columns of another tool's joint-angle file map to jaxhand's 24 joints.

A layout names the source's columns (their order, for files without a header), the unit
of its angles, and for each jaxhand joint an affine rule over source columns::

    q[joint] = unit * (sum_c coefficient_c * source[c] + offset)      (radians)

``{"column": "I PIP", "sign": -1, "scale": 1.0, "offset": 0.0}`` is the one-column form.
A joint the source does not measure is either filled by a stated rule (``"filled"``: why,
e.g. the CMC joints from the palm-arch sensor) or left out, which sets it to 0 and flags
it. Fits treat flagged joints as unmeasured: couplings among them are reported as
undetermined, never fitted to the rule that made them. Other source angles the model has
no joint for (the wrist) are kept as ``extra`` columns.

Built in: ``west-hogan-23`` (the 23 CyberGlove columns of West and Hogan's shared data
set), ``cyberglove-22`` (a CyberGlove's 22 calibrated sensor angles, in sensor order,
through the glove rules of ``jaxhand.glove``) and ``jaxhand`` (``JOINT_NAMES`` columns,
degrees). The mappings are argued in ``docs/real-data.md``. A user's layout is a JSON
file of the same shape (``Layout.to_dict``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .._glove_rules import ARCH_WEIGHTS, SENSORS_22, sensor_to_joint_matrix
from .._names import JOINT_NAMES, joint_index
from .._typing import Side
from ._errors import RecordingError
from ._json import read_json

LAYOUT_FORMAT = "jaxhand-layout"
UNITS = {"deg": np.pi / 180.0, "rad": 1.0}


@dataclass(frozen=True)
class JointRule:
    """``q = unit * (sum(coefficients[c] * source[c]) + offset)``; ``filled`` says why a
    rule-made joint is not a measurement (empty for a measured joint)."""

    coefficients: dict
    offset: float = 0.0
    filled: str = ""

    @property
    def columns(self) -> tuple[str, ...]:
        return tuple(self.coefficients)


@dataclass(frozen=True)
class Layout:
    """Source columns -> the 24 joints (and extra angles), with units and fill rules."""

    name: str
    columns: tuple[str, ...]
    unit: str
    joints: dict  # joint name -> JointRule
    extra: dict = field(default_factory=dict)  # extra angle name -> JointRule (wrist...)
    side: Side = "right"
    notes: str = ""

    def __post_init__(self):
        if self.unit not in UNITS:
            raise ValueError(f"layout {self.name!r}: unit must be 'deg' or 'rad', got {self.unit!r}")
        if self.side not in ("right", "left"):
            raise ValueError(f"layout {self.name!r}: side must be 'right' or 'left', got {self.side!r}")
        if len(set(self.columns)) != len(self.columns):
            raise ValueError(f"layout {self.name!r}: column names repeat")
        for joint, rule in self.joints.items():
            try:
                joint_index(joint)
            except ValueError as e:
                raise ValueError(f"layout {self.name!r}: {e}") from None
        for what, rule in [*self.joints.items(), *self.extra.items()]:
            unknown = [c for c in rule.columns if self.columns and c not in self.columns]
            if unknown:
                raise ValueError(f"layout {self.name!r}: {what} uses column {unknown[0]!r}, which is not among "
                                 "its columns")
            if not all(np.isfinite(v) for v in (*rule.coefficients.values(), rule.offset)):
                raise ValueError(f"layout {self.name!r}: {what} has a coefficient or offset that is not finite")

    @property
    def used_columns(self) -> tuple[str, ...]:
        """Source columns that some joint or extra angle reads, in source order."""
        used = {c for r in [*self.joints.values(), *self.extra.values()] for c in r.columns}
        order = list(self.columns) or sorted(used)
        return tuple(c for c in order if c in used)

    @property
    def filled(self) -> dict:
        """``{joint: why}`` for every joint that is not a measurement (rule-made or absent)."""
        out = {j: r.filled for j, r in self.joints.items() if r.filled}
        out.update({j: "not in the source: set to 0" for j in JOINT_NAMES if j not in self.joints})
        return {j: out[j] for j in JOINT_NAMES if j in out}

    def matrix(self, header) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(M (24, n), b (24,), E (n_extra, n), e (n_extra,))`` radians over the columns
        ``header`` of a file, so that ``q = table @ M.T + b``."""
        header = list(header)
        col = {h: i for i, h in enumerate(header)}
        missing = [c for c in self.used_columns if c not in col]
        if missing:
            raise RecordingError(f"layout {self.name!r} needs column {missing[0]!r}, which the file lacks "
                                 f"(it has {', '.join(map(repr, header[:8]))}{'...' if len(header) > 8 else ''})")
        u = UNITS[self.unit]

        def rows(rules):
            M = np.zeros((len(rules), len(header)))
            b = np.zeros(len(rules))
            for i, rule in enumerate(rules):
                for c, k in rule.coefficients.items():
                    M[i, col[c]] += u * k
                b[i] = u * rule.offset
            return M, b

        M, b = rows([self.joints.get(j, JointRule({})) for j in JOINT_NAMES])
        E, e = rows(list(self.extra.values()))
        return M, b, E, e

    # -- files -------------------------------------------------------------------------
    def to_dict(self) -> dict:
        def rule(r: JointRule) -> dict:
            d = {"terms": dict(r.coefficients)}
            if r.offset:
                d["offset"] = r.offset
            if r.filled:
                d["filled"] = r.filled
            return d

        return {"format": LAYOUT_FORMAT, "version": 1, "name": self.name, "columns": list(self.columns),
                "unit": self.unit, "side": self.side, "joints": {j: rule(r) for j, r in self.joints.items()},
                "extra": {n: rule(r) for n, r in self.extra.items()}, "notes": self.notes}

    @classmethod
    def from_dict(cls, d, where: str = "layout") -> "Layout":
        if not isinstance(d, dict):
            raise ValueError(f"{where}: a layout is a JSON object, got {type(d).__name__}")
        if d.get("format", LAYOUT_FORMAT) != LAYOUT_FORMAT or d.get("version", 1) != 1:
            raise ValueError(f"{where}: not a version-1 {LAYOUT_FORMAT} file")

        def rule(name, spec) -> JointRule:
            if not isinstance(spec, dict):
                raise ValueError(f"{where}: {name} must map to an object such as "
                                 '{"column": "I PIP", "sign": -1}')
            try:
                if "terms" in spec:
                    terms = {str(c): float(k) for c, k in dict(spec["terms"]).items()}
                elif "column" in spec:
                    sign = float(spec.get("sign", 1.0))
                    if sign not in (1.0, -1.0):
                        raise ValueError(f"{where}: {name}: sign must be 1 or -1, got {spec.get('sign')!r}")
                    terms = {str(spec["column"]): sign * float(spec.get("scale", 1.0))}
                else:
                    raise ValueError(f"{where}: {name} needs 'column' (with sign, scale, offset) or 'terms'")
                return JointRule(terms, float(spec.get("offset", 0.0)), str(spec.get("filled", "")))
            except (TypeError, ValueError) as e:
                if str(e).startswith(where):
                    raise
                raise ValueError(f"{where}: {name}: {e}") from None

        try:
            joints = {j: rule(j, s) for j, s in dict(d.get("joints", {})).items()}
            extra = {n: rule(n, s) for n, s in dict(d.get("extra", {})).items()}
            columns = tuple(str(c) for c in d.get("columns", ()))
        except (TypeError, ValueError) as e:
            if str(e).startswith(where):
                raise
            raise ValueError(f"{where}: {e}") from None
        if not joints:
            raise ValueError(f"{where}: the layout maps no joint")
        return cls(str(d.get("name", Path(where).stem)), columns, str(d.get("unit", "deg")), joints, extra,
                   str(d.get("side", "right")), str(d.get("notes", "")))

    @classmethod
    def load(cls, path) -> "Layout":
        return cls.from_dict(read_json(path, "layout"), str(path))


def _one(column: str, sign: float = 1.0) -> JointRule:
    return JointRule({column: sign})


# Palm arch -> CMC flexion: the glove rule of jaxhand.glove (the least-norm split of the
# arch over the four CMC joints in proportion to ARCH_WEIGHTS).
_ARCH_NORM = sum(w * w for w in ARCH_WEIGHTS.values())
_ARCH_RULE = "palm-arch sensor split over the CMC joints (the glove rule, ARCH_WEIGHTS)"


def _west_hogan_23() -> Layout:
    cols = ("T Rot", "T MCP", "T IP", "T ABD", "I MCP", "I PIP", "I DIP", "I ABD", "M MCP", "M PIP", "M DIP",
            "M ABD", "R MCP", "R PIP", "R DIP", "R ABD", "L MCP", "L PIP", "L DIP", "L ABD", "PA", "W Pitch", "W Yaw")
    # Flexion reads negative in this data set (docs/real-data.md), so every flexion column,
    # the thumb's rotation across the palm and the palm arch change sign; abduction columns
    # already read positive towards the thumb (radial), as jaxhand's do.
    joints = {
        "thumb_tmc_abd": _one("T ABD", -1.0),
        "thumb_tmc_flex": _one("T Rot", -1.0),
        "thumb_mcp_flex": _one("T MCP", -1.0),
        "thumb_ip_flex": _one("T IP", -1.0),
    }
    for f, c in (("index", "I"), ("middle", "M"), ("ring", "R"), ("little", "L")):
        joints[f"{f}_cmc_flex"] = JointRule({"PA": -ARCH_WEIGHTS[f"{f}_cmc_flex"] / _ARCH_NORM}, 0.0, _ARCH_RULE)
        joints[f"{f}_mcp_abd"] = _one(f"{c} ABD", 1.0)
        joints[f"{f}_mcp_flex"] = _one(f"{c} MCP", -1.0)
        joints[f"{f}_pip_flex"] = _one(f"{c} PIP", -1.0)
        joints[f"{f}_dip_flex"] = _one(f"{c} DIP", -1.0)
    extra = {"wrist_pitch": _one("W Pitch", 1.0), "wrist_yaw": _one("W Yaw", 1.0)}
    return Layout("west-hogan-23", cols, "rad", joints, extra, "right",
                  "CyberGlove angles of West and Hogan's wire-harnessing data (radians, flexion negative); "
                  "mapping argued in docs/real-data.md")


def _cyberglove_22() -> Layout:
    W = sensor_to_joint_matrix(22, full=True)  # (26, 22): 24 joints, then wrist pitch and yaw
    filled = {}
    for f in ("index", "middle", "ring", "little"):
        filled[f"{f}_cmc_flex"] = _ARCH_RULE
    filled["middle_mcp_abd"] = "the reference finger of the relative abduction sensors: set to 0"
    # the other abductions are differences of relative sensors (measured, given the reference)
    joints = {}
    for j, name in enumerate(JOINT_NAMES):
        terms = {SENSORS_22[i]: float(W[j, i]) for i in np.flatnonzero(np.abs(W[j]) > 1e-12)}
        joints[name] = JointRule(terms, 0.0, filled.get(name, ""))
    extra = {"wrist_pitch": _one("wrist_pitch"), "wrist_yaw": _one("wrist_yaw")}
    return Layout("cyberglove-22", SENSORS_22, "deg", joints, extra, "right",
                  "a CyberGlove's 22 calibrated sensor angles (degrees, sensor order), mapped to the joints by "
                  "the glove rules of jaxhand.glove (thumb cross-coupling, relative abductions, palm arch)")


def _jaxhand() -> Layout:
    return Layout("jaxhand", JOINT_NAMES, "deg", {n: _one(n) for n in JOINT_NAMES}, {}, "right",
                  "jaxhand's own posture columns (JOINT_NAMES order, degrees)")


BUILTIN_LAYOUTS = {"west-hogan-23": _west_hogan_23, "cyberglove-22": _cyberglove_22, "jaxhand": _jaxhand}


def get_layout(layout) -> Layout:
    """A ``Layout``, a built-in name (``west-hogan-23``, ``cyberglove-22``, ``jaxhand``) or
    the path of a layout JSON file."""
    if isinstance(layout, Layout):
        return layout
    if not isinstance(layout, (str, Path)):
        raise TypeError(f"layout must be a Layout, a built-in name or a JSON file, got {type(layout).__name__}")
    if str(layout) in BUILTIN_LAYOUTS:
        return BUILTIN_LAYOUTS[str(layout)]()
    if str(layout).lower().endswith(".json") or Path(layout).exists():
        return Layout.load(layout)
    raise ValueError(f"unknown layout {str(layout)!r}; built in: {', '.join(BUILTIN_LAYOUTS)}, or a layout JSON file")
