"""Reduced descriptions chosen from a user's data, checked on data they were not fitted to.

``fit_description`` picks ``k`` independent joints by the greedy order (each new joint the
one that leaves the least joint-space residual), fits the linear map to all 24 joints by
least squares, and reports the Table VI index (mean fingertip error, % of finger length)
on held-out data: leave one group out (a subject) when groups are given, else five
contiguous blocks of frames (consecutive frames are correlated, so a random split would
flatter the fit). Beside it, the paper's description with the same ``k`` (9 or 6) is
evaluated on the same held-out frames, both ways the paper's descriptions are used:
reading the independent joints (``select``) and the least-squares projection.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from jaxhand import (
    PAPER_TABLE_VI,
    Grasp,
    HandGeometry,
    ReducedDescription,
    fingertip_error,
    greedy_joint_order,
    reduced_description,
)

from ._couplings_fit import _check_postures


def _bucket(n: int) -> int:
    """Pad batches to powers of two (at least 1024) so that one compiled error function
    serves every fold and every k."""
    return max(1024, 1 << int(np.ceil(np.log2(max(n, 1)))))


def table_vi_index(geometry: HandGeometry, q_ref: np.ndarray, q_rec: np.ndarray) -> tuple[float, np.ndarray]:
    """(Table VI index in %, per-finger mean % (5,)) of ``q_rec`` against ``q_ref (N, 24)``."""
    n = len(q_ref)
    m = _bucket(n)
    a = np.zeros((m, 24))
    b = np.zeros((m, 24))
    a[:n], b[:n] = q_ref, q_rec
    pct = np.asarray(fingertip_error(geometry, a, b).percent)[:n]
    per_finger = pct.mean(0)
    return float(per_finger.mean()), per_finger


def _reconstruct_np(desc: ReducedDescription, q: np.ndarray, method: str) -> np.ndarray:
    A, b = np.asarray(desc.matrix), np.asarray(desc.offset)
    if method == "select":
        z = q[:, desc.indices]
    else:
        z = (q - b) @ np.asarray(desc.pinv).T
    return z @ A.T + b


@dataclass
class DescriptionFit:
    """A fitted k-DoF description and its held-out Table VI index beside the paper's.

    ``fitted_percent`` / ``paper_percent``: held-out index reading the independent joints;
    ``*_lstsq_percent`` the same with the least-squares projection. ``folds`` has one
    entry per held-out group or block; ``curve`` the held-out index of fitted maps for
    k = 1..k_max (``paper_points`` marks the paper's descriptions on it).
    """

    description: ReducedDescription
    k: int
    grasp: str
    cross_validated_by: str
    folds: list
    fitted_percent: float
    fitted_lstsq_percent: float
    paper_percent: float | None
    paper_lstsq_percent: float | None
    paper_description: str | None
    curve: list
    paper_points: dict
    frames: int
    notes: list = field(default_factory=list)

    @property
    def names(self) -> tuple[str, ...]:
        return self.description.names

    def to_dict(self) -> dict:
        return {"k": self.k, "names": list(self.names), "grasp": self.grasp,
                "cross_validated_by": self.cross_validated_by, "frames": self.frames,
                "fitted_percent": self.fitted_percent, "fitted_lstsq_percent": self.fitted_lstsq_percent,
                "paper_description": self.paper_description, "paper_percent": self.paper_percent,
                "paper_lstsq_percent": self.paper_lstsq_percent,
                "paper_table_vi_percent": PAPER_TABLE_VI.get((str(self.k), self.grasp)),
                "folds": self.folds, "error_versus_k": self.curve, "paper_points": self.paper_points,
                "notes": self.notes}

    def report(self) -> str:
        """Table VI in kind: held-out error index of the fitted and the paper's description."""
        pub = PAPER_TABLE_VI.get((str(self.k), self.grasp))
        rows = [f"Table VI (held out by {self.cross_validated_by}; error index: mean fingertip error, % of finger "
                f"length; {self.frames} frames)",
                f"{'description':34s} {'reading the joints':>19s} {'least squares':>14s}",
                f"{'fitted ' + str(self.k) + '-DoF (this data)':34s} {self.fitted_percent:17.2f} % "
                f"{self.fitted_lstsq_percent:12.2f} %"]
        if self.paper_description:
            rows.append(f"{'paper ' + self.paper_description:34s} {self.paper_percent:17.2f} % "
                        f"{self.paper_lstsq_percent:12.2f} %" + (f"   (paper's Table VI: {pub:.2f} %)" if pub else ""))
        rows.append(f"fitted joints: {', '.join(self.names)}")
        rows.append(f"{'held out':16s} {'frames':>7s} {'fitted %':>9s} {'paper %':>8s}  joints chosen without it")
        for f in self.folds:
            pp = f"{f['paper_percent']:8.2f}" if f.get("paper_percent") is not None else "       -"
            rows.append(f"{str(f['held_out']):16s} {f['frames']:7d} {f['fitted_percent']:9.2f} {pp}  "
                        f"{', '.join(f['names'])}")
        rows += [f"note: {n}" for n in self.notes]
        return "\n".join(rows)


def _folds(n: int, groups, by: str):
    if groups is not None:
        groups = np.asarray(groups)
        labels = list(dict.fromkeys(groups.tolist()))
        if len(labels) < 2:
            raise ValueError(f"cross-validation by {by} needs at least 2 groups, got {len(labels)}")
        return [(g, groups == g) for g in labels]
    edges = np.linspace(0, n, 6).astype(int)
    out = []
    for i in range(5):
        mask = np.zeros(n, bool)
        mask[edges[i]:edges[i + 1]] = True
        out.append((f"block {i + 1}", mask))
    return out


def fit_description(postures, k: int, groups=None, *, geometry: HandGeometry | None = None, grasp: Grasp = "circular",
                    by: str | None = None, k_max: int = 12, candidates=None, name: str | None = None) -> DescriptionFit:
    """Choose ``k`` independent joints from ``postures (N, 24)`` radians, fit the map, and
    report its held-out Table VI index beside the paper's ``k``-joint description.

    Args:
        groups: ``(N,)`` labels (subjects) for leave-one-group-out; default five blocks.
        geometry: the hand whose fingertips define the error (default: the average hand).
        grasp: which of the paper's descriptions to compare (``circular``/``prismatic``).
        by: the groups' name for reports (``"subject"``).
        k_max: the error-versus-k curve runs k = 1..k_max.
        candidates: joints the greedy order may choose (default: all that move).
    """
    if grasp not in ("circular", "prismatic"):
        raise ValueError(f"grasp must be 'circular' or 'prismatic', got {grasp!r}")
    q = _check_postures(postures)  # (N, 24), radians (the fits' degrees test)
    if not isinstance(k, (int, np.integer)) or not 1 <= k <= 24:
        raise ValueError(f"k must be an integer from 1 to 24, got {k!r}")
    finite = np.all(np.isfinite(q), axis=1)
    ok = finite & np.all(np.abs(np.where(finite[:, None], q, 0.0)) <= np.pi, axis=1)
    notes = []
    if not finite.all():
        notes.append(f"{int((~finite).sum())} frames with NaN left out")
    if (finite & ~ok).any():
        notes.append(f"{int((finite & ~ok).sum())} frames with a joint beyond 180 deg (a glove glitch) left out")
    q = q[ok]
    if groups is not None:
        groups = np.asarray(groups)
        if len(groups) != len(ok):
            raise ValueError("groups must label every frame")
        groups = groups[ok]
    if len(q) < 10 * (k + 2):
        raise ValueError(f"{len(q)} frames are too few to fit and check a {k}-DoF description")
    geometry = geometry or HandGeometry.default()
    paper_name = f"{grasp}-{k}" if k in (6, 9) else None
    paper = reduced_description(paper_name) if paper_name else None
    k_max = max(min(int(k_max), 24), k)
    folds, curve_sum, curve_n = [], np.zeros(k_max), 0
    paper_curve = {}
    for label, test in _folds(len(q), groups, by or "block"):
        train = ~test
        order = greedy_joint_order(q[train], k_max, candidates)
        if len(order) < k:
            raise ValueError(f"only {len(order)} joints move in the data without {label}; cannot choose {k}")
        q_te = q[test]
        for kk in range(1, len(order) + 1):
            d = ReducedDescription.fit(q[train], order[:kk])
            curve_sum[kk - 1] += table_vi_index(geometry, q_te, _reconstruct_np(d, q_te, "select"))[0] * len(q_te)
        curve_n += len(q_te)
        d = ReducedDescription.fit(q[train], order[:k])
        entry = {"held_out": label if not isinstance(label, np.generic) else label.item(), "frames": int(len(q_te)),
                 "names": list(d.names),
                 "fitted_percent": table_vi_index(geometry, q_te, _reconstruct_np(d, q_te, "select"))[0],
                 "fitted_lstsq_percent": table_vi_index(geometry, q_te, _reconstruct_np(d, q_te, "lstsq"))[0]}
        if paper is not None:
            entry["paper_percent"] = table_vi_index(geometry, q_te, _reconstruct_np(paper, q_te, "select"))[0]
            entry["paper_lstsq_percent"] = table_vi_index(geometry, q_te, _reconstruct_np(paper, q_te, "lstsq"))[0]
        folds.append(entry)
    for kk, pname in ((9, f"{grasp}-9"), (6, f"{grasp}-6")):
        pd = reduced_description(pname)
        paper_curve[pname] = {"k": kk, "percent": table_vi_index(geometry, q, _reconstruct_np(pd, q, "select"))[0],
                              "lstsq_percent": table_vi_index(geometry, q, _reconstruct_np(pd, q, "lstsq"))[0],
                              "paper_table_vi_percent": PAPER_TABLE_VI[(str(kk), grasp)]}

    def wmean(key):
        return float(sum(f[key] * f["frames"] for f in folds) / sum(f["frames"] for f in folds))

    final = ReducedDescription.fit(q, greedy_joint_order(q, k, candidates)[:k], name=name or f"fitted-{k}")
    curve = [{"k": i + 1, "error_percent": float(curve_sum[i] / curve_n)} for i in range(k_max) if curve_sum[i] > 0]
    by_name = by or "5 contiguous blocks of frames"
    return DescriptionFit(final, k, grasp, by_name, folds, wmean("fitted_percent"), wmean("fitted_lstsq_percent"),
                          wmean("paper_percent") if paper else None, wmean("paper_lstsq_percent") if paper else None,
                          paper_name, curve, paper_curve, int(len(q)), notes)


__all__ = ["DescriptionFit", "fit_description", "table_vi_index"]
