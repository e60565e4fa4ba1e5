"""Coupling relations (Tables IV and V) as data: ``dependent = ratio * independent + offset``.

The paper's tables are kept with their exact fractions. A user can build a
``CouplingTable`` from fitted ratios (``CouplingTable.from_dict`` or ``from_relations``) and
use it wherever a paper table is accepted.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from fractions import Fraction

import numpy as np

from ._names import JOINT_NAMES, joint_index
from ._typing import Grasp

GRASPS = ("circular", "prismatic")
_FINGERS4 = ("index", "middle", "ring", "little")


@dataclass(frozen=True)
class Relation:
    """``q[dependent] = ratio * q[independent] + offset`` (radians)."""

    dependent: str
    independent: str
    ratio: float
    offset: float = 0.0
    fraction: Fraction | None = field(default=None, compare=False)

    def __post_init__(self):
        joint_index(self.dependent)
        joint_index(self.independent)
        if self.dependent == self.independent:
            raise ValueError(f"relation makes {self.dependent} depend on itself")
        if not (np.isfinite(self.ratio) and np.isfinite(self.offset)):
            raise ValueError(f"relation {self.dependent} <- {self.independent}: ratio and offset must be finite")

    @property
    def pair(self) -> tuple[str, str]:
        return (self.dependent, self.independent)

    def __str__(self) -> str:
        r = str(self.fraction) if self.fraction is not None else f"{self.ratio:.4g}"
        off = f" {'+' if self.offset >= 0 else '-'} {abs(self.offset):.4g} rad" if self.offset else ""
        return f"{self.dependent} = {r} * {self.independent}{off}"


def _rel(dep: str, frac: Fraction | int, ind: str) -> Relation:
    frac = Fraction(frac)
    return Relation(dep, ind, float(frac), 0.0, frac)


class CouplingTable(Sequence):
    """An ordered, validated sequence of ``Relation``s.

    Rejected: unknown joint names, a joint defined (as dependent) twice, cycles.
    """

    def __init__(self, relations: Iterable[Relation], name: str = "custom"):
        self._relations = tuple(relations)
        self.name = name
        seen: dict[str, Relation] = {}
        for r in self._relations:
            if not isinstance(r, Relation):
                raise TypeError(f"a coupling table holds Relation objects, got {type(r).__name__}")
            if r.dependent in seen:
                raise ValueError(f"coupling table defines {r.dependent} twice ({seen[r.dependent]}; {r})")
            seen[r.dependent] = r
        # cycle check: follow each dependent's chain
        for start in seen:
            path, j = [start], start
            while j in seen:
                j = seen[j].independent
                if j in path:
                    raise ValueError(f"coupling table has a cycle: {' -> '.join(path + [j])}")
                path.append(j)
        self._by_dependent = seen

    def __getitem__(self, i):
        return self._relations[i]

    def __len__(self) -> int:
        return len(self._relations)

    def __repr__(self) -> str:
        return f"CouplingTable({self.name!r}, {len(self)} relations)"

    def __add__(self, other: Iterable[Relation]) -> "CouplingTable":
        return CouplingTable([*self, *other], f"{self.name}+")

    def relation_for(self, dependent: str) -> Relation | None:
        return self._by_dependent.get(dependent)

    @property
    def dependents(self) -> tuple[str, ...]:
        return tuple(n for n in JOINT_NAMES if n in self._by_dependent)

    @property
    def independents(self) -> tuple[str, ...]:
        """Joints not driven by any relation, in ``JOINT_NAMES`` order."""
        return tuple(n for n in JOINT_NAMES if n not in self._by_dependent)

    def pairs(self) -> list[tuple[str, str]]:
        return [r.pair for r in self]

    def with_ratios(self, ratios: Mapping[tuple[str, str], float], offsets: Mapping | None = None, name: str | None = None) -> "CouplingTable":
        """Same structure, ratios (and offsets) replaced where given (e.g. fitted ones)."""
        offsets = offsets or {}
        for pair in ratios:
            if pair not in self.pairs():
                raise ValueError(f"{pair} is not a relation of table {self.name!r}")
        rels = [
            Relation(r.dependent, r.independent, float(ratios.get(r.pair, r.ratio)), float(offsets.get(r.pair, r.offset)),
                     r.fraction if r.pair not in ratios else None)
            for r in self
        ]
        return CouplingTable(rels, name or f"{self.name}-fitted")

    def to_dict(self) -> dict:
        return {"name": self.name, "relations": [
            {"dependent": r.dependent, "independent": r.independent, "ratio": r.ratio, "offset_rad": r.offset,
             **({"fraction": str(r.fraction)} if r.fraction is not None else {})} for r in self]}

    @classmethod
    def from_dict(cls, d: Mapping) -> "CouplingTable":
        try:
            rels = [Relation(r["dependent"], r["independent"], float(r["ratio"]), float(r.get("offset_rad", 0.0)),
                             Fraction(r["fraction"]) if "fraction" in r else None) for r in d["relations"]]
        except KeyError as e:
            raise ValueError(f"coupling table entry lacks the field {e}") from None
        return cls(rels, d.get("name", "custom"))

    def residuals(self, q) -> np.ndarray:
        """``(..., len(self))``: dependent - (ratio * independent + offset), radians."""
        q = np.asarray(q, dtype=float)
        dep = np.array([joint_index(r.dependent) for r in self])
        ind = np.array([joint_index(r.independent) for r in self])
        ratio = np.array([r.ratio for r in self])
        off = np.array([r.offset for r in self])
        return q[..., dep] - (ratio * q[..., ind] + off)


def _paper_table(grasp: str) -> CouplingTable:
    F = Fraction
    if grasp == "circular":
        thumb = (F(11, 10), F(4, 3))  # TMC f/e = 11/10 MCP; MCP = 4/3 IP
        mcp_pip, pip_dip = F(4, 3), F(3, 2)
    else:
        thumb = (F(10, 11), F(6, 5))
        mcp_pip, pip_dip = F(3, 2), F(2)
    rels = [
        _rel("thumb_tmc_flex", thumb[0], "thumb_mcp_flex"),
        _rel("thumb_mcp_flex", thumb[1], "thumb_ip_flex"),
        # inter-finger: CMC (palm arch) and MCP abduction chains
        _rel("index_cmc_flex", F(4, 3), "middle_cmc_flex"),
        _rel("middle_cmc_flex", F(1, 2), "ring_cmc_flex"),
        _rel("ring_cmc_flex", F(2, 3), "little_cmc_flex"),
        _rel("middle_mcp_abd", F(1, 2), "index_mcp_abd"),
        _rel("ring_mcp_abd", F(1, 2), "little_mcp_abd"),
    ]
    for f in _FINGERS4:
        rels.append(_rel(f"{f}_mcp_flex", mcp_pip, f"{f}_pip_flex"))
        rels.append(_rel(f"{f}_pip_flex", pip_dip, f"{f}_dip_flex"))
    return CouplingTable(rels, grasp)


def coupling_table(grasp: Grasp = "circular") -> CouplingTable:
    """Table IV (``"circular"``) or Table V (``"prismatic"``) of the paper."""
    if grasp not in GRASPS:
        raise ValueError(f"unknown grasp {grasp!r}; expected one of {', '.join(GRASPS)}")
    return _paper_table(grasp)


# The 6-DoF description (Section IV) keeps one flexion input for the four fingers,
# index DIP: middle follows the index, the ring interpolates middle and little, and the
# little has no flexion input of its own, so all four DIPs equal the index DIP
# (docs/paper-notes.md argues this reading).
SIX_DOF_RELATIONS = (
    _rel("middle_dip_flex", 1, "index_dip_flex"),
    _rel("ring_dip_flex", 1, "index_dip_flex"),
    _rel("little_dip_flex", 1, "index_dip_flex"),
)

NINE_DOF_NAMES = ("thumb_tmc_abd", "thumb_ip_flex", "index_mcp_abd", "index_dip_flex", "middle_dip_flex",
                  "ring_dip_flex", "little_cmc_flex", "little_mcp_abd", "little_dip_flex")
SIX_DOF_NAMES = ("thumb_tmc_abd", "thumb_ip_flex", "index_mcp_abd", "index_dip_flex", "little_cmc_flex",
                 "little_mcp_abd")
