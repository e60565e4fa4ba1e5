"""Files of any length, in chunks: reconstruction over every JAX device, and IK.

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
from ._reduced import ReducedDescription, _map_structure, _reconstruct_jit, reduced_description
from ._ik_solve import RESULT_NAMES, solve_ik
from ._lm import INVALID_INPUT, SUCCESS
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
        self.structure = _map_structure(description)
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
        r, _ = _reconstruct_jit(g.thumb_lengths, g.finger_lengths, g.bases, self.description, self.lower, self.upper,
                                x, g.side, self.method, self.structure)
        return (np.asarray(r.q)[:n], np.asarray(r.error.mm)[:n], np.asarray(r.error.percent)[:n],
                np.asarray(r.within_limits)[:n])


def _stream(run, dst, bar) -> None:
    """``run(out)`` into ``dst`` written atomically (``run(None)`` without one), closing
    the progress bar however it ends."""
    try:
        if dst is None:
            run(None)
        else:
            with atomic_output(dst) as out:
                run(out)
    finally:
        if bar is not None:
            bar.close()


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

    _stream(run, dst, bar)
    return summary


@dataclass
class IKFileSummary:
    """What ``solve_ik_file`` did: frames, status counts, and the warm-start retries."""

    source: str
    output: str | None
    frames: int = 0
    status_counts: dict = field(default_factory=lambda: {name: 0 for name in RESULT_NAMES.values()})
    retried: int = 0
    rescued: int = 0

    @property
    def all_converged(self) -> bool:
        return self.status_counts["converged"] == self.frames

    def to_dict(self) -> dict:
        return {"frames": self.frames, "source": self.source, "output": self.output,
                "status_counts": dict(self.status_counts),
                "status_codes": {str(k): v for k, v in RESULT_NAMES.items()},
                "retried_from_previous_frame": self.retried, "rescued_by_previous_frame": self.rescued}

    def line(self) -> str:
        counts = ", ".join(f"{k}: {v}" for k, v in self.status_counts.items())
        retry = (f"; {self.retried} retried from the previous frame's answer, {self.rescued} better for it"
                 if self.retried else "")
        return f"solved {self.frames} frames" + (f" -> {self.output} (degrees)" if self.output else "") + \
            f"; {counts}{retry}"


RETRY_ROWS = 256  # the batch of warm-start retries
TIP_COLUMNS = tuple(f"{f}_{a}_mm" for f in FINGERS for a in "xyz")


def _retry_from_previous(geometry, tips, q, codes, resid, carried, iterations, dtype):
    """Re-solve the frames of one chunk that did not converge, each from the answer of
    the nearest earlier frame that did (``carried``: the last one of the chunks before).
    A retry replaces a frame's answer only where it converged or left a smaller worst
    residual. Returns (q, codes, resid, retried, rescued)."""
    ok = codes == SUCCESS
    retry = np.flatnonzero((codes != SUCCESS) & (codes != INVALID_INPUT))
    # the index of the last converged frame at or before each frame (-1: none in this chunk)
    last_ok = np.maximum.accumulate(np.where(ok, np.arange(len(q)), -1))
    before = np.where(retry > 0, last_ok[np.maximum(retry - 1, 0)], -1)
    have = (before >= 0) | (carried is not None)
    retry, before = retry[have], before[have]
    if not len(retry):
        return q, codes, resid, 0, 0
    start = np.where((before >= 0)[:, None], q[np.maximum(before, 0)],
                     carried if carried is not None else 0.0)
    # in pieces of one size, padded with copies of a row: one compiled program for every file
    pad = -len(retry) % RETRY_ROWS
    targets = np.concatenate([tips[retry], np.repeat(tips[retry[-1:]], pad, 0)]).astype(dtype)
    start = np.concatenate([start, np.repeat(start[-1:], pad, 0)]).astype(dtype)
    pieces = [solve_ik(geometry, targets[k:k + RETRY_ROWS], q0=start[k:k + RETRY_ROWS], iterations=iterations)
              for k in range(0, len(targets), RETRY_ROWS)]
    q2, codes2, resid2 = (np.concatenate([np.asarray(getattr(r, f)) for r in pieces])[:len(retry)]
                          for f in ("q", "result", "residual_mm"))
    better = (codes2 == SUCCESS) | (np.nanmax(resid2, 1) < np.nanmax(resid[retry], 1))
    q, codes, resid = q.copy(), codes.copy(), resid.copy()
    q[retry[better]], codes[retry[better]], resid[retry[better]] = q2[better], codes2[better], resid2[better]
    return q, codes, resid, len(retry), int(np.count_nonzero(better))


def solve_ik_file(geometry: HandGeometry, src, dst=None, *, chunk_rows: int = 4096, iterations: int = 8,
                  warm_start: bool = True, progress: bool = False, dtype=np.float32) -> IKFileSummary:
    """Joint angles from a fingertip file, streamed in chunks; write a CSV if ``dst``.

    ``src`` is a CSV with columns ``<finger>_{x,y,z}_mm`` (the wrist frame, millimetres;
    an empty cell is an occluded fingertip, which then has no target in that row; any
    other malformed row stops with a ``RecordingError`` naming its line). Each chunk is
    one batched ``solve_ik`` call (padded to its bucket, so a file compiles one program).
    With ``warm_start``, frames that did not converge from the closed-form seed are solved
    again from the answer of the nearest earlier frame that did (consecutive frames of a
    recording are close); the retry is kept only where it is better. The output (written
    to a temporary file, renamed at the end) has one row per input row: the 24 angles
    (``JOINT_NAMES`` columns, degrees), the ``status`` code (``RESULT_NAMES``) and the
    frame's worst fingertip residual ``max_residual_mm`` (empty where no finger had a
    target). The solves run in ``dtype`` (float32 by default: the throughput; pass
    ``np.float64`` with ``jax_enable_x64`` for the last digits).
    """
    if chunk_rows < 1 or iterations < 1:
        raise ValueError(f"chunk_rows and iterations must be >= 1, got {chunk_rows} and {iterations}")
    src = posture_source(src)
    summary = IKFileSummary(str(src), None if dst is None else str(dst))
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=src.stat().st_size, unit="B", unit_scale=True, desc="ik", leave=False)
    carried = None  # the last converged answer so far: the first retries of a chunk start from it

    def run(out):
        nonlocal carried
        if out is not None:
            out.write(",".join([*JOINT_NAMES, "status", "max_residual_mm"]) + "\n")
        for rows, _ in iter_posture_chunks(src, chunk_rows, "stop", columns=TIP_COLUMNS, nan_ok=TIP_COLUMNS,
                                           progress=bar.update if bar is not None else None):
            if not len(rows):
                continue
            tips = rows.reshape(-1, 5, 3) / 1000.0
            r = solve_ik(geometry, tips.astype(dtype), iterations=iterations)
            q, codes, resid = np.asarray(r.q), np.asarray(r.result), np.asarray(r.residual_mm)
            if warm_start:
                q, codes, resid, retried, rescued = _retry_from_previous(geometry, tips, q, codes, resid, carried,
                                                                         iterations, dtype)
                summary.retried += retried
                summary.rescued += rescued
                ok = np.flatnonzero(codes == SUCCESS)
                if len(ok):
                    carried = q[ok[-1]]
            summary.frames += len(q)
            for code, count in zip(*np.unique(codes, return_counts=True)):
                summary.status_counts[RESULT_NAMES[int(code)]] += int(count)
            if out is not None:
                finite = np.isfinite(resid)
                worst = np.where(finite.any(1), np.max(np.where(finite, resid, -np.inf), 1), np.nan)
                np.savetxt(out, np.column_stack([np.degrees(q), codes, worst]), delimiter=",",
                           fmt=["%.6f"] * 24 + ["%d", "%.4f"])

    _stream(run, dst, bar)
    return summary
