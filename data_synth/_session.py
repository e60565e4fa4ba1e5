"""Synthetic sessions written in the project's recording format, ground truth alongside."""

from __future__ import annotations

import json
from pathlib import Path


from jaxhand import CouplingTable
from jaxhand.io import Recording, atomic_output, write_recording

from ._glove_model import CyberGloveModel
from ._markers import marker_positions
from ._trajectories import grasp_recording
from ._users import sample_users

SESSION_FORMAT = "jaxhand-session"


def synthesize_recording(out, user, grasp="circular", frames=2000, rate_hz=100.0, seed=0, n_sensors=22,
                         couplings: CouplingTable | None = None, deviation_deg=2.0, markers=True,
                         marker_noise_mm=1.0, occlusion_rate=0.0, glove: CyberGloveModel | None = None) -> Path:
    """Generate one recording of ``user`` and write it to ``out`` (a directory)."""
    rec = grasp_recording(user.geometry, grasp, frames, rate_hz, seed, couplings, deviation_deg)
    glove = glove or CyberGloveModel(n_sensors, side=user.side, seed=user.seed % 100_000)
    raw = glove.to_raw(rec.q, rec.wrist, seed=seed + 17)
    m = None
    if markers:
        m, _ = marker_positions(user.geometry, rec.q, seed=seed + 29, noise_mm=marker_noise_mm,
                                occlusion_rate=occlusion_rate)
    labels = {"phase": rec.phase}
    if rec.pinch_finger is not None:
        labels["pinch_finger"] = rec.pinch_finger
    meta = {
        "source": "data_synth", "grasp": grasp, "rate_hz": rate_hz, "seed": seed,
        "glove": {"model": "CyberGlove (synthetic)", "n_sensors": n_sensors, "side": user.side},
        "ground_truth": {
            "user": user.to_dict(), "glove_model": glove.to_dict(),
            "couplings": rec.table.to_dict() if rec.table is not None else None,
            "deviation_deg": deviation_deg, "marker_noise_mm": marker_noise_mm if markers else None,
            **rec.info,
        },
    }
    return write_recording(out, Recording(rec.time, rec.q, raw, m, meta, None, labels))


def synthesize_session(out, user_seed=0, grasps=("circular", "prismatic", "pinch"), frames=2000, rate_hz=100.0,
                       n_sensors=22, deviation_deg=2.0, markers=True, couplings: dict | None = None) -> Path:
    """One synthetic user, one recording per grasp under ``out/<grasp>/``, and ``out/session.json``."""
    out = Path(out)
    user = sample_users(1, user_seed)[0]
    glove = CyberGloveModel(n_sensors, side=user.side, seed=user.seed % 100_000)
    for k, g in enumerate(grasps):
        synthesize_recording(out / g, user, g, frames, rate_hz, seed=user_seed * 1000 + k, n_sensors=n_sensors,
                             couplings=(couplings or {}).get(g), deviation_deg=deviation_deg, markers=markers,
                             glove=glove)
    with atomic_output(out / "session.json") as fh:
        json.dump({"format": SESSION_FORMAT, "version": 1, "recordings": list(grasps), "user_seed": user_seed,
                   "measured_hand_size_mm": {"length": round(user.hand_length * 1000, 1),
                                             "breadth": round(user.hand_breadth * 1000, 1)},
                   "ground_truth": {"user": user.to_dict(), "glove_model": glove.to_dict()}}, fh, indent=2)
    return out
