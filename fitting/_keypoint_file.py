"""A keypoint file in, joint angles out: what ``jaxhand fit-keypoints`` runs.

Each hand of the file (``jaxhand.io.read_keypoints``) is fitted on its own. With
``calibrate``, the hand is calibrated on up to ``calibration_frames`` frames spread over
the sequence, then every frame is fitted with that hand in chunks (so a long file needs
memory for one chunk, and a progress bar can follow it). Outputs, written atomically:

* ``OUT.csv``: one row per frame: ``sequence, frame, time_s, status, residual_median_mm``,
  the wrist pose (``wrist_{x,y,z}_mm``, rotation vector ``wrist_r{x,y,z}_deg``), each
  keypoint's residual (``<keypoint>_residual_mm``), each angle's standard error
  (``<joint>_se_deg``) and the 24 angles in degrees (``JOINT_NAMES`` columns, so
  ``jaxhand reconstruct`` reads the file);
* ``OUT.json``: per sequence its label, side, frame and status counts, residuals, the
  hand (``HandGeometry.to_dict``, usable as ``--hand``) and the calibration report;
* ``OUT.png``: fitted skeletons over the keypoints for a few frames.
"""

from __future__ import annotations

import json
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from jaxhand import JOINT_NAMES, KEYPOINT_NAMES, RESULT_NAMES, HandGeometry, KeypointFormat, Side, estimate_hand_length
from jaxhand.io import atomic_output, read_keypoints

from ._keypoint_fit import CALIBRATED_LINKS, KeypointFit, average_hand, fit_keypoints
from ._outputs import check_outputs

CHUNK_FRAMES = 8192


@dataclass
class KeypointFileSummary:
    """What ``fit_keypoint_file`` did: one entry per sequence, and the files written."""

    source: str
    sequences: list = field(default_factory=list)
    written: list = field(default_factory=list)

    def to_dict(self) -> dict:
        return {"source": self.source, "sequences": self.sequences, "written": [str(p) for p in self.written]}

    def report(self) -> str:
        lines = []
        for s in self.sequences:
            counts = ", ".join(f"{v} {k}" for k, v in s["status"].items())
            lines.append(f"{s['label']} ({s['side']} hand, {s['frames']} frames): {counts}; "
                         f"median residual {s['residual_median_mm']:.2f} mm")
            cal = s.get("calibration")
            if cal:
                lengths = ", ".join(f"{n} {cal['values_mm'][n]:.1f}+-{cal['stderr_mm'][n]:.1f}"
                                    for n in CALIBRATED_LINKS[:6])
                lines.append(f"  calibrated (mm): {lengths} ...")
            for note in s.get("notes", []):
                lines.append(f"  {note}")
        return "\n".join(lines)


def _rotvec_deg(R):
    from scipy.spatial.transform import Rotation

    out = np.full(R.shape[:-2] + (3,), np.nan)
    ok = np.isfinite(R).all((-1, -2))
    if ok.any():
        out[ok] = np.degrees(Rotation.from_matrix(R[ok]).as_rotvec())
    return out


def _columns() -> list[str]:
    cols = ["sequence", "frame", "time_s", "status", "residual_median_mm", "wrist_x_mm", "wrist_y_mm", "wrist_z_mm",
            "wrist_rx_deg", "wrist_ry_deg", "wrist_rz_deg"]
    cols += [f"{k}_residual_mm" for k in KEYPOINT_NAMES]
    cols += [f"{j}_se_deg" for j in JOINT_NAMES]
    return cols + list(JOINT_NAMES)


def _rows(index: int, fit: KeypointFit, time_s) -> np.ndarray:
    n = len(fit.q)
    t = np.full(n, np.nan) if time_s is None else np.asarray(time_s, float)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN rows of invalid frames
        med = np.nanmedian(fit.residual_mm, axis=1)
    return np.column_stack([np.full(n, index), np.arange(n), t, fit.status, med, fit.wrist[:, :3, 3] * 1000.0,
                            _rotvec_deg(fit.wrist[:, :3, :3]), fit.residual_mm, np.degrees(fit.q_stderr),
                            np.degrees(fit.q)])


def _fit_sequence(points, side, calibrate, hand_length, geometry, calibration_frames, progress, **options):
    n = len(points)
    if hand_length is not None and not calibrate and n > CHUNK_FRAMES:
        # one scale for the whole sequence, not one per chunk
        scale = hand_length / estimate_hand_length(points)
        points = points * scale
        geometry = geometry or average_hand(hand_length, side)
        hand_length = None
    if calibrate and n > calibration_frames:
        pick = np.unique(np.linspace(0, n - 1, calibration_frames).round().astype(int))
        cal = fit_keypoints(points[pick], geometry=geometry, calibrate=True, side=side, hand_length=hand_length,
                            **options)
        geometry = cal.geometry
        scale = cal.scale
    else:
        cal, scale = None, 1.0
    if cal is None and (calibrate or n <= CHUNK_FRAMES):
        return fit_keypoints(points, geometry=geometry, calibrate=calibrate, side=side, hand_length=hand_length,
                             **options)
    parts = []
    for start in range(0, n, CHUNK_FRAMES):
        parts.append(fit_keypoints(points[start:start + CHUNK_FRAMES] * scale, geometry=geometry, side=side,
                                   **options))
        if progress is not None:
            progress(min(start + CHUNK_FRAMES, n))
    cat = {k: np.concatenate([getattr(p, k) for p in parts]) for k in
           ("q", "wrist", "residual_mm", "status", "q_stderr", "weights")}
    notes = list(cal.notes) if cal is not None else list(parts[0].notes)
    if cal is not None:
        notes.append(f"calibrated on {len(cal.q)} of {n} frames, then every frame fitted with that hand")
    return KeypointFit(geometry=geometry, noise_mm=float(np.mean([p.noise_mm for p in parts])), scale=scale,
                       calibration=None if cal is None else cal.calibration, notes=notes, **cat)


def fit_keypoint_file(source, output, *, format: KeypointFormat | None = None, calibrate: bool = False,
                      hand_length: float | None = None, side: Side | None = None,
                      geometry: HandGeometry | None = None, figure=None, force: bool = False,
                      calibration_frames: int = 2000, progress: bool = False, **options) -> KeypointFileSummary:
    """Fit every hand of a keypoint file and write the CSV and JSON (and ``figure``).

    ``side`` overrides the file's (MediaPipe's handedness label, Leap's ``side``);
    without either, right. ``hand_length`` (metres) rescales points of arbitrary scale.
    ``options`` go to ``fit_keypoints`` (``loss``, ``temporal_weight``...).
    """
    source, output = Path(source), Path(output)
    meta = output.with_suffix(".json")
    check_outputs([output, meta, figure], force, inputs=[source])
    seqs = read_keypoints(source, format)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=sum(len(s.points) for s in seqs), unit="frames", desc="fit-keypoints", leave=False)
    summary = KeypointFileSummary(str(source))
    tables, fits = [], []
    done = 0
    for i, seq in enumerate(seqs):
        s_side = side or seq.side or (geometry.side if geometry is not None else "right")
        g = geometry if geometry is None or geometry.side == s_side else geometry.mirrored()

        def tick(k, base=done):
            if bar is not None:
                bar.n = base + k
                bar.refresh()

        fit = _fit_sequence(seq.points, s_side, calibrate, hand_length, g, calibration_frames, tick, **options)
        done += len(seq.points)
        tick(0, done)
        fits.append((seq, fit))
        tables.append(_rows(i, fit, seq.time_s))
        counts = {RESULT_NAMES[int(c)]: int(np.sum(fit.status == c)) for c in np.unique(fit.status)}
        entry = {"index": i, "label": seq.label, "side": s_side, "side_from": "option" if side else
                 ("file" if seq.side else "default"), "frames": len(seq.points), "status": counts,
                 "residual_median_mm": float(np.nanmedian(fit.residual_mm)) if np.isfinite(fit.residual_mm).any()
                 else float("nan"), "noise_mm": fit.noise_mm, "scale": fit.scale,
                 "hand": fit.geometry.to_dict(), "notes": fit.notes}
        if fit.calibration:
            entry["calibration"] = {k: v for k, v in fit.calibration.items() if k != "correlation"}
        summary.sequences.append(entry)
    if bar is not None:
        bar.close()
    with atomic_output(output, force=force, inputs=[source]) as fh:
        fh.write(",".join(_columns()) + "\n")
        np.savetxt(fh, np.concatenate(tables), delimiter=",", fmt="%.8g")
    with atomic_output(meta, force=force, inputs=[source]) as fh:
        json.dump({"format": "jaxhand-keypoint-fit", "units": {"angles": "deg", "lengths": "mm"},
                   **summary.to_dict()}, fh, indent=1, default=float)
    summary.written += [output, meta]
    if figure:
        from jaxhand.plot import plot_keypoint_fit

        seq, fit = fits[0]
        shown = np.unique(np.linspace(0, len(fit.q) - 1, min(4, len(fit.q))).round().astype(int))
        if len(fits) > 1 and len(fit.q) == 1:  # single frames (MediaPipe images): one per sequence
            picks = [(s, f, 0) for s, f in fits[:4]]
        else:
            picks = [(seq, fit, k) for k in shown]
        plot_keypoint_fit([f.geometry for _s, f, _k in picks], [f.q[k] for _s, f, k in picks],
                          [f.wrist[k] for _s, f, k in picks], [f.scale * s.points[k] for s, f, k in picks],
                          [f"{s.label} frame {k} ({RESULT_NAMES[int(f.status[k])]})" for s, f, k in picks],
                          path=figure)
        summary.written.append(Path(figure))
    return summary
