"""Batch reconstruction of recordings of any length, in chunks, over every JAX device.

Chunks have one fixed size (padded), so the computation compiles once; when JAX sees
several devices (GPUs, hosts joined with ``jax.distributed``, or CPU devices from
``--xla_force_host_platform_device_count``) each chunk's batch axis is sharded over all
of them with ``jax.sharding``. Memory stays flat: only running sums are kept.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from ._geometry import HandGeometry
from ._limits import JointLimits, joint_limits
from ._names import FINGERS, JOINT_NAMES
from .io import BadLine, atomic_output, iter_posture_chunks
from .io._postures import posture_source
from ._reduced import ReducedDescription, _reconstruct_jit, reduced_description
from ._typing import OnBadRow, Projection


@dataclass
class ReconstructionSummary:
    """Running totals of a batch reconstruction (Table VI-style)."""

    description: str
    frames: int = 0
    out_of_limits: int = 0
    sum_mm: np.ndarray = field(default_factory=lambda: np.zeros(5))
    sum_pct: np.ndarray = field(default_factory=lambda: np.zeros(5))
    max_mm: np.ndarray = field(default_factory=lambda: np.zeros(5))
    bad_lines: list[BadLine] = field(default_factory=list)

    def add(self, err_mm, err_pct, within):
        self.frames += len(err_mm)
        self.sum_mm += err_mm.sum(0)
        self.sum_pct += err_pct.sum(0)
        if len(err_mm):
            self.max_mm = np.maximum(self.max_mm, err_mm.max(0))
        self.out_of_limits += int(np.count_nonzero(~within))

    @property
    def mean_mm(self) -> np.ndarray:
        return self.sum_mm / max(self.frames, 1)

    @property
    def mean_percent(self) -> np.ndarray:
        return self.sum_pct / max(self.frames, 1)

    @property
    def index_percent(self) -> float:
        """Table VI's error index: mean percentage over fingers and frames."""
        return float(self.mean_percent.mean())

    def to_dict(self) -> dict:
        return {
            "description": self.description, "frames": self.frames, "out_of_limits": self.out_of_limits,
            "mean_error_mm": dict(zip(FINGERS, self.mean_mm.round(4).tolist())),
            "mean_error_percent": dict(zip(FINGERS, self.mean_percent.round(4).tolist())),
            "max_error_mm": dict(zip(FINGERS, self.max_mm.round(4).tolist())),
            "error_index_percent": round(self.index_percent, 4),
            "bad_lines": [{"line": b.line, "reason": b.reason} for b in self.bad_lines[:100]],
            "bad_line_count": len(self.bad_lines),
        }

    def table(self) -> str:
        rows = [f"reconstruction with {self.description}: {self.frames} frames, "
                f"{self.out_of_limits} reconstructed postures outside the joint limits, {len(self.bad_lines)} bad lines",
                f"{'finger':8s} {'mean (mm)':>10s} {'mean (%)':>9s} {'max (mm)':>9s}"]
        for i, f in enumerate(FINGERS):
            rows.append(f"{f:8s} {self.mean_mm[i]:10.2f} {self.mean_percent[i]:9.2f} {self.max_mm[i]:9.2f}")
        rows.append(f"{'all':8s} {self.mean_mm.mean():10.2f} {self.index_percent:9.2f}   (Table VI index)")
        return "\n".join(rows)


class ChunkReconstructor:
    """Compiled, sharded reconstruction of fixed-size chunks (pads the last one)."""

    def __init__(self, geometry: HandGeometry, description: ReducedDescription, chunk_rows: int = 65536,
                 method: Projection = "select", limits: JointLimits | None = None, dtype=jnp.float32, devices=None):
        self.devices = list(devices or jax.devices())
        n = len(self.devices)
        self.chunk_rows = int(np.ceil(chunk_rows / n) * n)
        self.geometry, self.description, self.method, self.dtype = geometry.astype(dtype), description, method, dtype
        limits = limits or joint_limits("active")
        self.lower, self.upper = jnp.asarray(limits.lower, dtype), jnp.asarray(limits.upper, dtype)
        if n > 1:
            mesh = jax.sharding.Mesh(np.array(self.devices), ("batch",))
            self.sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch"))
        else:
            self.sharding = None

    def __call__(self, q_rad: np.ndarray):
        """``(n, 24)`` radians, n <= chunk_rows -> (q_rec (n, 24), err_mm (n, 5), err_pct (n, 5), within (n,))."""
        n = len(q_rad)
        pad = np.zeros((self.chunk_rows, len(JOINT_NAMES)), dtype=np.dtype(self.dtype))
        pad[:n] = q_rad
        x = jax.device_put(pad, self.sharding) if self.sharding is not None else jnp.asarray(pad)
        g = self.geometry
        r = _reconstruct_jit(g.thumb_lengths, g.finger_lengths, g.bases, self.description, self.lower, self.upper,
                             x, g.side, self.method)
        return (np.asarray(r.q)[:n], np.asarray(r.error.mm)[:n], np.asarray(r.error.percent)[:n],
                np.asarray(r.within_limits)[:n])


def reconstruct_file(geometry: HandGeometry, description, src, dst=None, chunk_rows: int = 65536,
                     method: Projection = "select", on_error: OnBadRow = "skip", progress: bool = False,
                     limits: JointLimits | None = None) -> ReconstructionSummary:
    """Reconstruct a posture file (CSV/NPY/NPZ, degrees) in chunks; write a CSV if ``dst``.

    The output holds, per input row it kept, that row's position in the input
    (``source_row``: its CSV line, header = 1, or array index), so skipped rows never
    misalign the rest; the reconstructed angles (``JOINT_NAMES`` columns, degrees), each
    finger's error (``<finger>_err_mm``), the frame's mean percentage error and whether
    it is within the joint limits. It is written to a temporary file and renamed at the
    end, so a stopped run leaves no half-written output. Returns the summary.
    """
    src = posture_source(src)  # a missing input fails before anything starts
    if not isinstance(description, ReducedDescription):
        description = reduced_description(description)
    rec = ChunkReconstructor(geometry, description, chunk_rows, method, limits)
    summary = ReconstructionSummary(description.name)
    bar = None
    if progress:
        from tqdm import tqdm

        total = src.stat().st_size if src.suffix.lower() == ".csv" else None
        bar = tqdm(total=total, unit="B" if total else "rows", unit_scale=True, desc="reconstruct", leave=False)
    header = ["source_row", *JOINT_NAMES, *(f"{f}_err_mm" for f in FINGERS), "mean_err_percent", "within_limits"]

    def run(out):
        if out is not None:
            out.write(",".join(header) + "\n")
        for rows, bad, where in iter_posture_chunks(src, rec.chunk_rows, on_error, positions=True,
                                                    progress=bar.update if bar is not None else None):
            summary.bad_lines.extend(bad)
            if not len(rows):
                continue
            q = np.radians(rows)
            beyond = np.any(np.abs(q) > np.pi, axis=1)
            if beyond.all() and len(q) > 10:
                raise ValueError(f"{src}: every angle row reads beyond 180 degrees; the angle columns must be in "
                                 "degrees")
            if beyond.any():  # a glitch past 180 deg: that row is reported and skipped, like a malformed one
                bad_rows = [BadLine(int(where[i]), "an angle beyond 180 degrees") for i in np.flatnonzero(beyond)]
                if on_error == "stop":
                    raise ValueError(f"{src}: row {bad_rows[0].line}: {bad_rows[0].reason}")
                summary.bad_lines.extend(bad_rows)
                q, where = q[~beyond], where[~beyond]
                if not len(q):
                    continue
            q_rec, mm, pct, within = rec(q)
            summary.add(mm, pct, within)
            if out is not None:
                data = np.column_stack([where, np.degrees(q_rec), mm, pct.mean(1), within.astype(int)])
                np.savetxt(out, data, delimiter=",", fmt=["%d"] + ["%.6f"] * 24 + ["%.4f"] * 6 + ["%d"])

    try:
        if dst is None:
            run(None)
        else:
            with atomic_output(dst) as out:
                run(out)
    finally:
        if bar is not None:
            bar.close()
    return summary
