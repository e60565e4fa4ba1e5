"""The main job: synthetic (or a user's) session -> calibrated hand, fitted couplings with
uncertainty, reconstruction report. Run by ``jaxhand demo``."""

from __future__ import annotations

import json
import time
import warnings
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from ._couplings import SIX_DOF_RELATIONS, coupling_table
from ._names import JOINT_NAMES
from ._reduced import ReducedDescription, reduced_description

REFERENCE_FRACTION = 0.25  # frames per recording treated as calibration (reference) frames


def _reference_frames(recs, field: str, missing: str):
    """(values of ``field``, reference angles) over the first REFERENCE_FRACTION of each recording."""
    vals, qs = [], []
    for r in recs.values():
        v = getattr(r, field)
        if v is None or r.q is None:
            continue
        k = max(int(len(r.q) * REFERENCE_FRACTION), 50)
        vals.append(v[:k])
        qs.append(r.q[:k])
    if not qs:
        raise ValueError(missing)
    return np.concatenate(vals), np.concatenate(qs)


class _Steps:
    def __init__(self, quiet: bool):
        self.quiet = quiet
        self.times: dict[str, float] = {}

    @contextmanager
    def step(self, name: str):
        if not self.quiet:
            print(f"  {name} ...", end="", flush=True)
        t = time.perf_counter()
        yield
        dt = time.perf_counter() - t
        self.times[name] = dt
        if not self.quiet:
            print(f" {dt:.1f} s", flush=True)


def run_demo(out, session=None, user_seed: int = 0, frames: int = 3000, walkers: int = 32, steps: int = 3000,
             quiet: bool = False, seed: int = 0) -> dict:
    """Run the whole pipeline; figures and ``report.json`` go to ``out``. Returns the report."""
    import data_synth
    import fitting

    from ._geometry import HandGeometry
    from .io import load_recording
    from ._report import PAPER_TABLE_VI, error_versus_k, evaluate_description
    from .plot import plot_postures

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    S = _Steps(quiet)
    truth = None
    with S.step("1/8 session: synthesise a user (circular, prismatic, pinch; 22-sensor glove; markers)" if session is None
                else f"1/8 session: load {session}"):
        if session is None:
            session = out / "session"
            if not (session / "session.json").exists():
                data_synth.synthesize_session(session, user_seed=user_seed, frames=frames)
        session = Path(session)
        recs = {p.name: load_recording(p) for p in sorted(session.iterdir()) if (p / "meta.json").exists()}
        if not recs:
            raise ValueError(f"{session}: no recordings")
        meta = json.loads((session / "session.json").read_text()) if (session / "session.json").exists() else {}
        gt = meta.get("ground_truth")
        if gt:
            truth = HandGeometry.from_dict(gt["user"]["geometry"])
            truth_glove = gt["glove_model"]
    first = next(iter(recs.values()))
    n_sensors = first.raw.shape[1] if first.raw is not None else None
    side = truth.side if truth is not None else first.meta.get("glove", {}).get("side", "right")

    # 2. glove calibration from reference frames (known angles)
    with S.step("2/8 glove calibration from reference frames"):
        ref_raw, ref_q = _reference_frames(recs, "raw", "no recording holds both raw glove values and reference angles")
        sfit = fitting.fit_sensor_calibration(ref_raw, ref_q, side=side)
        cal = sfit.calibration
        cal.save(out / "glove_calibration.json")
        glove_q = {name: np.clip(cal.apply(r.raw), -np.pi, np.pi) for name, r in recs.items()}

    # 3. link lengths from markers on the reference frames (known angles). Angles from the
    # glove would not do: its rule-filled joints (CMC from the palm arch, abduction relative
    # to the middle finger) carry errors that a marker fit turns into wrong lengths.
    with S.step("3/8 link-length calibration from fingertip markers (reference frames)"):
        ms, qs = _reference_frames(recs, "markers", "no recording holds reference angles with fingertip markers")
        hold = len(qs) // 5
        idx = np.random.default_rng(seed).permutation(len(qs))
        tr, te = idx[hold:], idx[:hold]
        # start from the measured hand size (ruler: length and breadth), which also places the bases
        size = (meta.get("measured_hand_size_mm") or {}) if meta else {}
        if size:
            initial = HandGeometry.from_hand_size(size["length"] / 1000, size["breadth"] / 1000, side)
        else:
            initial = HandGeometry.default(side)
        with warnings.catch_warnings(record=True) as geo_warnings:
            warnings.simplefilter("always")
            gfit = fitting.calibrate_geometry(qs[tr], markers=ms[tr], initial=initial)
        held = gfit.evaluate(qs[te], ms[te], initial)
        held["baseline_is"] = "anthropometric hand of the measured size" if size else "average hand"
        (out / "user.json").write_text(json.dumps({"geometry": gfit.geometry.to_dict(), "stderr_mm": gfit.stderr_mm,
                                                   "undetermined": gfit.undetermined}, indent=2, default=float))

    # 4-5. couplings with emcee, per grasp
    posts, ls_fits = {}, {}
    for grasp in ("circular", "prismatic"):
        if grasp not in recs:
            continue
        with S.step(f"4/8 couplings of the {grasp} grasp: least squares and emcee ({walkers} walkers x {steps} steps)"):
            from ._couplings import CouplingTable
            from .glove import measured_joints

            measured = set(measured_joints(n_sensors)) if n_sensors else set(JOINT_NAMES)
            full = coupling_table(grasp)
            sub = CouplingTable([r for r in full if r.dependent in measured and r.independent in measured], grasp)
            ls_fits[grasp] = fitting.fit_couplings(glove_q[grasp], sub)
            posts[grasp] = fitting.sample_couplings(glove_q[grasp], sub, walkers=walkers, steps=steps, seed=seed,
                                                    progress=False, chain_path=out / f"chain_{grasp}.npz")
            posts[grasp].not_measured = [r.pair for r in full if r.pair not in sub.pairs()]
    # 6. descriptions and reconstruction (Table VI)
    table_vi = {}
    with S.step("5/8 reconstruction with the paper's and the fitted 9/6-DoF descriptions"):
        g = gfit.geometry
        for grasp, post in posts.items():
            q = recs[grasp].q if recs[grasp].q is not None else glove_q[grasp]
            fitted_table = coupling_table(grasp).with_ratios(post.mean, name=f"{grasp}-fitted")
            descs = {
                "9 paper": reduced_description(f"{grasp}-9"),
                "9 fitted": ReducedDescription.from_table(fitted_table, f"{grasp}-9-fitted"),
                "6 paper": reduced_description(f"{grasp}-6"),
                "6 fitted": ReducedDescription.from_table(fitted_table + SIX_DOF_RELATIONS, f"{grasp}-6-fitted"),
            }
            for label, d in descs.items():
                pct, mm, outside = evaluate_description(g, d, q)
                table_vi[(label, grasp)] = {"percent": pct, "mm": mm, "out_of_limits": outside}
    with S.step("6/8 error versus number of independent joints (fitted maps)"):
        q_all = np.concatenate([recs[g_].q if recs[g_].q is not None else glove_q[g_] for g_ in posts])
        perm = np.random.default_rng(seed + 1).permutation(len(q_all))
        half = len(q_all) // 2
        curve = error_versus_k(gfit.geometry, q_all[perm[:half]], q_all[perm[half:]], 24)
    with S.step("7/8 figures"):
        figs = _figures(out, gfit.geometry, recs, posts, curve, plot_postures)
    report = _report(out, gfit, held, truth, sfit, truth_glove if truth is not None else None, posts, ls_fits,
                     table_vi, curve, PAPER_TABLE_VI, S, figs, geo_warnings, session)
    with S.step("8/8 report"):
        (out / "report.json").write_text(json.dumps(report["json"], indent=2, default=float))
        (out / "report.txt").write_text(report["text"])
    report["json"]["timings_s"] = S.times
    return report


def _figures(out, geometry, recs, posts, curve, plot_postures):
    import matplotlib

    matplotlib.use("Agg", force=False)
    from fitting.plots import corner_plot

    from ._report import plot_error_versus_k

    figs = []
    frames = []
    titles = []
    for name, r in recs.items():
        if r.q is None:
            continue
        k = int(np.argmax(np.sum(np.abs(r.q), 1)))
        frames.append(r.q[k])
        titles.append(f"{name} (frame {k})")
    if frames:
        p = out / "hands.png"
        plot_postures(geometry, np.stack(frames), titles, path=p)
        figs.append(p)
    for grasp, post in posts.items():
        figs.append(corner_plot(post, out / f"corner_{grasp}.png"))
    p = plot_error_versus_k(curve, out / "error_vs_k.png")
    figs.append(p)
    return figs


def _report(out, gfit, held, truth, sfit, truth_glove, posts, ls_fits, table_vi, curve, paper_vi, S, figs, warns,
            session):

    lines = [f"jaxhand demo: session {session}", ""]
    lines.append("== Hand model: link lengths (mm) ==")
    tv = truth.link_lengths_mm() if truth is not None else {}
    lines.append(f"{'link':12s} {'fitted':>8s} {'2 SE':>6s}" + (f" {'truth':>8s} {'error':>7s}" if tv else ""))
    worst = 0.0
    for n in gfit.names:
        v, s = gfit.values_mm[n], gfit.stderr_mm[n]
        row = f"{n:12s} {'undetermined':>15s}" if n in gfit.undetermined else f"{n:12s} {v:8.2f} {2 * s:6.2f}"
        if tv and n not in gfit.undetermined:
            row += f" {tv[n]:8.2f} {v - tv[n]:7.2f}"
            worst = max(worst, abs(v - tv[n]))
        lines.append(row)
    lines.append(f"held-out fingertip error: {held['fitted']:.2f} mm fitted vs {held['baseline']:.2f} mm with the "
                 f"{held.get('baseline_is', 'average hand')} ({held['improvement_percent']:.0f} % better)")
    for w in warns:
        lines.append(f"note: {w.message}")
    glove_err = None
    if truth_glove is not None and sfit.gains_deg is not None:
        g_true = np.array(truth_glove["gains_deg_per_count"])
        o_true = np.array(truth_glove["offsets_counts"])
        glove_err = {"max_gain_error_percent": float(100 * np.nanmax(np.abs(sfit.gains_deg / g_true - 1))),
                     "max_offset_error_counts": float(np.nanmax(np.abs(sfit.offsets - o_true))),
                     "uncalibrated": list(sfit.uncalibrated)}
        lines.append(f"glove calibration: gains within {glove_err['max_gain_error_percent']:.2f} % and offsets within "
                     f"{glove_err['max_offset_error_counts']:.2f} counts of the truth"
                     + (f" (not calibrated, no references: {', '.join(sfit.uncalibrated)})" if sfit.uncalibrated else ""))
    lines.append("")
    for grasp, post in posts.items():
        lines.append(f"== Table {'IV' if grasp == 'circular' else 'V'} ({grasp} grasp): fitted coupling ratios ==")
        lines.append(post.summary())
        nm = getattr(post, "not_measured", [])
        if nm:
            lines.append("not measured by the glove (CMC from the palm arch, abduction relative to the middle "
                         "finger): kept at the paper's value: " + ", ".join(f"{d}/{i}" for d, i in nm))
        lines.append("")
    lines.append("== Table VI: reconstruction error (mean fingertip error, % of finger length) ==")
    lines.append(f"{'description':22s} {'circular':>18s} {'prismatic':>18s}")
    for label in ("9 paper", "9 fitted", "6 paper", "6 fitted"):
        cells = []
        for grasp in ("circular", "prismatic"):
            v = table_vi.get((label, grasp))
            if v is None:
                cells.append(f"{'-':>18s}")
                continue
            pv = paper_vi.get((label[0], grasp))
            cells.append(f"{v['percent']:6.2f} %" + (f" [{pv:5.2f} %]" if label.endswith("paper") else f" {'':8s}"))
        lines.append(f"{label[0] + '-DoF ' + label[2:]:22s} {cells[0]:>18s} {cells[1]:>18s}")
    lines.append("[paper's Table VI value]")
    k_needed = next((c["k"] for c in curve if c["error_percent"] < 5.0), None)
    lines.append(f"error versus k (fitted maps): k = 1: {curve[0]['error_percent']:.1f} %, k = 9: "
                 f"{curve[min(8, len(curve) - 1)]['error_percent']:.1f} %; under 5 % from k = {k_needed}")
    lines.append("")
    lines.append("== Time per step ==")
    for k, v in S.times.items():
        lines.append(f"{v:7.1f} s  {k}")
    lines.append("")
    lines.append(f"figures and report in {out}: " + ", ".join(Path(f).name for f in figs))
    js = {"lengths_mm": gfit.values_mm, "stderr_mm": gfit.stderr_mm, "undetermined": gfit.undetermined,
          "truth_lengths_mm": tv, "max_length_error_mm": worst if tv else None, "held_out": held,
          "glove_calibration": glove_err,
          "couplings": {g: p.to_dict() for g, p in posts.items()},
          "table_vi": {f"{k[0]}|{k[1]}": v for k, v in table_vi.items()}, "error_versus_k": curve,
          "figures": [str(f) for f in figs], "timings_s": S.times}
    return {"text": "\n".join(lines), "json": js}
