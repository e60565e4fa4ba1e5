"""The ``jaxhand`` command line. Degrees and millimetres here, radians and metres inside.

Every subcommand prints one clear line and exits non-zero on bad input.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np


class CliError(Exception):
    """An error reported to the user as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (``jaxhand CMD: error: ...``), as every other error."""

    def error(self, message):
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        sys.exit(2)


def _number(kind, lo=None, hi=None, lo_open=False, what="a number"):
    """An argparse type: ``kind`` (int/float), finite, within ``[lo, hi]`` (``lo`` open if asked)."""

    def parse(text):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {what}") from None
        if kind is float and not np.isfinite(v):
            raise argparse.ArgumentTypeError(f"{text!r} is not {what}")
        if lo is not None and (v < lo or (lo_open and v == lo)) or hi is not None and v > hi:
            raise argparse.ArgumentTypeError(f"{text} is out of range: expected {what}")
        return v

    return parse


COUNT = _number(int, 1, what="a whole number >= 1")
POSITIVE = _number(float, 0.0, lo_open=True, what="a positive number")
NONNEGATIVE = _number(float, 0.0, what="a number >= 0")
FRACTION = _number(float, 0.0, 0.5, lo_open=True, what="a fraction in (0, 0.5]")
WALKERS = _number(int, 4, what="a whole number >= 4")


def _hand_mm(what, lo, hi):
    def parse(text):
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a length in mm") from None
        if not np.isfinite(v) or v <= 0:
            raise argparse.ArgumentTypeError(f"{text}: the {what} must be a positive length in mm")
        if v < 1.0:
            raise argparse.ArgumentTypeError(f"{text} looks like metres; give the {what} in millimetres "
                                             f"(e.g. {v * 1000:g})")
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"{text} mm is not a human {what} (expected {lo:g}-{hi:g} mm)")
        return v

    return parse


HAND_LENGTH = _hand_mm("hand length", 80, 300)
HAND_BREADTH = _hand_mm("hand breadth", 40, 160)


def _claim(args, *paths, inputs=()):
    """The output policy for this command's outputs, checked before any work: never an
    input, a directory or a device; an existing file only with ``--force``."""
    from .io import check_output

    for p in paths:
        if p is not None:
            check_output(p, force=getattr(args, "force", False), inputs=[i for i in inputs if i is not None])


def _geometry(args):
    from ._geometry import HandGeometry
    from .io import read_json

    if getattr(args, "hand", None):
        d = read_json(args.hand, "hand file")
        if isinstance(d, dict) and isinstance(d.get("geometry"), dict):
            d = d["geometry"]
        if not isinstance(d, dict):
            raise CliError(f"{args.hand}: a hand file holds a JSON object (from jaxhand calibrate or "
                           f"HandGeometry.to_dict), got a {type(d).__name__}")
        try:
            return HandGeometry.from_dict(d)
        except ValueError as e:
            raise CliError(f"{args.hand}: {e}") from None
    if getattr(args, "hand_length", None) is not None:
        return HandGeometry.from_hand_size(args.hand_length / 1000.0, args.hand_breadth / 1000.0, args.side)
    return HandGeometry.default(args.side)


def parse_angles_deg(tokens: list[str]) -> np.ndarray:
    """24 numbers, or ``name=value`` pairs (others 0), degrees -> ``(24,)`` degrees."""
    from ._names import JOINT_NAMES, joint_index

    text = " ".join(tokens).replace(",", " ").split()
    if not text:
        return np.zeros(len(JOINT_NAMES))
    if all("=" in t for t in text):
        q = np.zeros(len(JOINT_NAMES))
        for t in text:
            name, _, v = t.partition("=")
            try:
                q[joint_index(name.strip())] = float(v)
            except ValueError as e:
                raise CliError(str(e) if "joint" in str(e) else f"not a number for {name}: {v!r}") from None
        return q
    if any("=" in t for t in text):
        raise CliError("give either 24 numbers or name=value pairs, not a mix")
    try:
        vals = np.array([float(t) for t in text])
    except ValueError as e:
        raise CliError(f"angles must be numbers (degrees): {e}") from None
    if vals.size != len(JOINT_NAMES):
        raise CliError(f"expected 24 angles (degrees, JOINT_NAMES order), got {vals.size}")
    return vals


def read_angles_csv(path) -> np.ndarray:
    """A CSV with ``JOINT_NAMES`` columns in degrees -> ``(n, 24)`` degrees (stops at a bad row)."""
    from .io import RecordingError, iter_posture_chunks

    try:
        blocks = [rows for rows, _ in iter_posture_chunks(path, on_error="stop")]
    except RecordingError as e:
        raise CliError(f"cannot read {e}") from None
    return np.concatenate(blocks) if blocks else np.zeros((0, 24))


def _tips_mm(geometry, q_deg: np.ndarray) -> np.ndarray:
    from ._fk import fingertip_positions

    try:
        return np.asarray(fingertip_positions(geometry, np.radians(q_deg))) * 1000.0
    except ValueError as e:
        raise CliError(str(e)) from None


def cmd_fk(args) -> int:
    from ._batch import TIP_COLUMNS
    from ._names import FINGERS

    from .io import atomic_output

    _claim(args, args.output, inputs=[args.csv])
    geometry = _geometry(args)
    q_deg = read_angles_csv(args.csv) if args.csv else parse_angles_deg(args.angles)[None]
    tips = _tips_mm(geometry, q_deg)
    if args.output:
        with atomic_output(args.output) as fh:
            w = csv.writer(fh)
            w.writerow(TIP_COLUMNS)
            w.writerows(np.round(tips.reshape(len(tips), -1), 6).tolist())
        print(f"wrote {len(tips)} rows of fingertip positions (mm) to {args.output}")
    elif args.json:
        print(json.dumps({"units": "mm", "frame": "wrist", "fingertips": [
            {f: tips[i, k].round(4).tolist() for k, f in enumerate(FINGERS)} for i in range(len(tips))]}))
    else:
        for i in range(len(tips)):
            if len(tips) > 1:
                print(f"frame {i}")
            print(f"{'finger':8s} {'x (mm)':>9s} {'y (mm)':>9s} {'z (mm)':>9s}")
            for k, f in enumerate(FINGERS):
                x, y, z = tips[i, k]
                print(f"{f:8s} {x:9.2f} {y:9.2f} {z:9.2f}")
    return 0


def cmd_plot(args) -> int:
    from ._limits import POSTURES, named_posture
    from .plot import plot_postures

    out = Path(args.output)
    if not out.suffix:
        out = out.with_suffix(".png")  # what matplotlib would write: say so, and check that path
    if out.suffix.lower() not in (".png", ".pdf", ".svg", ".jpg", ".jpeg"):
        raise CliError(f"{args.output}: a figure is .png, .pdf, .svg or .jpg, not {out.suffix}")
    args.output = str(out)
    _claim(args, out, inputs=[args.csv])
    geometry = _geometry(args)
    postures, titles = [], []
    for p in args.posture or []:
        if p not in POSTURES:
            raise CliError(f"unknown posture {p!r}; expected one of {', '.join(POSTURES)}")
        postures.append(named_posture(p))
        titles.append(p)
    if args.csv:
        q = np.radians(read_angles_csv(args.csv))
        postures += list(q)
        titles += [f"row {i + 1}" for i in range(len(q))]
    if args.angles:
        postures.append(np.radians(parse_angles_deg(args.angles)))
        titles.append("angles")
    if not postures:
        postures, titles = [named_posture("flat"), named_posture("fist")], ["flat", "fist"]
    if len(postures) > 12:
        raise CliError(f"{len(postures)} postures to draw; at most 12 fit side by side")
    try:
        plot_postures(geometry, postures, titles, path=args.output)
    except ValueError as e:
        raise CliError(str(e)) from None
    if getattr(args, "json", False):
        print(json.dumps({"output": str(args.output), "postures": titles}))
    else:
        print(f"wrote {args.output} ({len(postures)} postures)")
    return 0


def cmd_demo(args) -> int:
    from ._demo import run_demo

    t0 = time.perf_counter()
    if not args.json:
        print(f"jaxhand demo: the whole pipeline on {'built-in synthetic data' if args.session is None else args.session}"
              f" -> {args.out}/")
    try:
        rep = run_demo(args.out, session=args.session, user_seed=args.user_seed, frames=args.frames,
                       walkers=args.walkers, steps=args.steps, quiet=args.json, seed=args.seed)
    except (ValueError, OSError) as e:
        raise CliError(str(e)) from None
    if args.json:
        print(json.dumps(rep["json"], default=float))
        return 0
    print()
    print(rep["text"])
    print(f"done in {time.perf_counter() - t0:.1f} s; report: {Path(args.out) / 'report.txt'}")
    return 0


def _progress_enabled(args) -> bool:
    """A progress bar on a terminal only (never in a pipe, a log or with --json)."""
    return not getattr(args, "no_progress", False) and not getattr(args, "json", False) and sys.stderr.isatty()


def cmd_synth(args) -> int:
    try:
        import data_synth
    except ImportError:  # pragma: no cover
        raise CliError("data_synth is not installed (pip install -e .)") from None
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise CliError(f"{out}: exists and is not a directory")
    if out.exists() and any(out.iterdir()) and not args.force:
        raise CliError(f"{out} exists and is not empty (use --force to overwrite)")
    user = data_synth.sample_users(1, args.user_seed)[0]
    data_synth.synthesize_recording(out, user, args.grasp, args.frames, args.rate, seed=args.seed,
                                    n_sensors=args.sensors, deviation_deg=args.deviation,
                                    markers=not args.no_markers, marker_noise_mm=args.marker_noise)
    info = {"out": str(out), "grasp": args.grasp, "frames": args.frames, "user": user.to_dict()}
    if args.json:
        print(json.dumps(info))
    else:
        print(f"wrote {args.frames} frames of a {args.grasp} grasp by synthetic user {args.user_seed} "
              f"({user.sex}, {user.side} hand, {user.hand_length * 1000:.1f} mm) to {out}")
    return 0


def cmd_ik(args) -> int:
    from ._batch import solve_ik_file

    _claim(args, args.output, inputs=[args.input])
    # a RecordingError (a malformed row, missing columns) is a ValueError: main() prints it as one line
    summary = solve_ik_file(_geometry(args), args.input, args.output, chunk_rows=args.chunk,
                            iterations=args.iterations, warm_start=not args.no_warm_start,
                            progress=_progress_enabled(args))
    print(json.dumps(summary.to_dict()) if args.json else summary.line())
    return 0 if summary.all_converged else 1


def cmd_reconstruct(args) -> int:
    from ._batch import reconstruct_file
    from .io import RecordingError

    _claim(args, args.output, inputs=[args.input, Path(args.input) / "recording.csv"])
    geometry = _geometry(args)
    try:
        summary = reconstruct_file(geometry, args.description, args.input, args.output, chunk_rows=args.chunk,
                                   method=args.method, on_error=args.on_error, progress=_progress_enabled(args))
    except RecordingError as e:
        raise CliError(str(e)) from None
    if args.json:
        print(json.dumps(summary.to_dict()))
    else:
        print(summary.table())
        for b in summary.bad_lines[:10]:
            print(f"  skipped {args.input}:{b.line}: {b.reason}")
        if len(summary.bad_lines) > 10:
            print(f"  ... {len(summary.bad_lines) - 10} more bad lines")
        if args.output:
            print(f"wrote {args.output}")
    return 0


def cmd_report(args) -> int:
    from ._report import error_versus_k, format_table_vi, table_vi

    if args.what != "table-vi":
        raise CliError(f"unknown report {args.what!r}")
    _claim(args, args.plot)
    import data_synth

    user = data_synth.sample_users(1, args.user_seed)[0]
    geometry = user.geometry
    postures = {}
    for k, grasp in enumerate(("circular", "prismatic")):
        rec = data_synth.grasp_recording(geometry, grasp, args.frames, seed=args.user_seed * 10 + k,
                                         deviation_deg=args.deviation)
        postures[grasp] = rec.q
    res = table_vi(geometry, postures)
    q_all = np.concatenate([postures["circular"], postures["prismatic"]])
    half = len(q_all) // 2
    idx = np.random.default_rng(args.user_seed).permutation(len(q_all))
    curve = error_versus_k(geometry, q_all[idx[:half]], q_all[idx[half:]], args.k_max)
    if args.json:
        print(json.dumps({"table_vi": {f"{k}-dof-{g}": v for (k, g), v in res.items()}, "error_versus_k": curve,
                          "data": f"synthetic user {args.user_seed}, deviation {args.deviation} deg"}))
        return 0
    print(f"data: synthetic user {args.user_seed} ({user.sex}, {user.hand_length * 1000:.1f} mm hand), "
          f"{args.frames} frames per grasp, deviations from the couplings {args.deviation} deg")
    print(format_table_vi(res))
    print("\nerror versus number of independent joints (fitted maps, greedy joint order, held-out frames):")
    print(f"{'k':>3s} {'added joint':18s} {'error %':>8s} {'error mm':>9s}")
    for row in curve:
        print(f"{row['k']:3d} {row['added']:18s} {row['error_percent']:8.2f} {row['error_mm']:9.2f}")
    if args.plot:
        from ._report import plot_error_versus_k

        plot_error_versus_k(curve, args.plot)
        print(f"figure: {args.plot}")
    return 0


def _live_fingertips(args, calibration):
    """``record --live``: per frame, the record's angles (the calibration) and its
    fingertips (``RealTimeHand``), shown as the index and thumb tips in mm and the time
    the frame took to compute."""
    from ._realtime import RealTimeHand

    rt = RealTimeHand(_geometry(args))
    cost = []

    def show(rec):
        t0 = time.perf_counter()
        # clipped for the display only: a wrapped sensor's angle past pi would stop it
        tips = rt.fingertip_positions(np.clip(calibration.apply(rec.raw), -np.pi, np.pi)) * 1000.0
        cost.append(time.perf_counter() - t0)
        del cost[:-100]
        return (f"thumb tip ({tips[0, 0]:.0f}, {tips[0, 1]:.0f}, {tips[0, 2]:.0f}) mm, index tip ({tips[1, 0]:.0f}, "
                f"{tips[1, 1]:.0f}, {tips[1, 2]:.0f}) mm, {np.median(cost) * 1e6:.0f} us/frame")

    return show


def cmd_record(args) -> int:
    from .glove import GloveError, record
    from .io import SensorCalibration

    live, calibration = None, args.calibration
    if args.live:
        if args.calibration is None:
            raise CliError("--live needs --calibration (raw counts -> joint angles)")
        if args.json:
            raise CliError("--live shows the fingertips on the status line, which --json turns off")
        try:  # loaded once: the recorder takes the object as it is
            calibration = SensorCalibration.load(args.calibration)
        except ValueError as e:
            raise CliError(str(e)) from None
        live = _live_fingertips(args, calibration)
    try:
        summary = record(args.port, args.out, rate=args.rate, minutes=args.minutes, max_frames=args.max_frames,
                         timestamp=not args.no_timestamp, status=not args.no_status, reconnect=not args.no_reconnect,
                         baudrate=args.baud, timeout=args.timeout, status_line=not args.json,
                         calibration=calibration, on_frame=live)
    except GloveError as e:
        raise CliError(f"{args.port}: {e}") from None
    except ValueError as e:  # an unreadable calibration file
        raise CliError(str(e)) from None
    print(json.dumps(summary.to_dict()) if args.json else summary.line())
    return 0


def cmd_emulate_glove(args) -> int:
    import signal
    import threading

    import data_synth

    user = data_synth.sample_users(1, args.user_seed)[0]
    rec = data_synth.grasp_recording(user.geometry, args.grasp, args.frames, seed=args.user_seed)
    model = data_synth.CyberGloveModel(args.sensors, side=user.side, seed=user.seed % 100_000)
    raw = model.to_raw(rec.q, rec.wrist)
    emu = data_synth.GloveEmulator(raw, args.sensors, right_handed=user.side == "right", speed=args.speed,
                                   link=args.link)
    done = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: done.set())
    with emu:
        print(f"emulated {args.sensors}-sensor CyberGlove ({user.side} hand, {args.grasp} grasp, "
              f"{args.frames} frames looped) on {emu.port}; Ctrl-C to stop", flush=True)
        if args.seconds:
            done.wait(args.seconds)
        else:
            while not done.is_set():
                done.wait(0.5)
    print(f"sent {len(emu.sent)} records")
    return 0


def cmd_import(args) -> int:
    from .io import import_angles

    # a RecordingError is a ValueError: main() prints it as one line
    summary = import_angles(args.source, args.out, args.layout, variable=args.variable, groups=args.groups,
                            rate_hz=args.rate_hz, unit=args.unit, force=args.force, grasp=args.grasp)
    if args.json:
        print(json.dumps(summary.to_dict()))
    else:
        print(summary.report())
        print(f"wrote session {args.out} ({len(summary.recordings)} recordings: "
              f"{', '.join(r.name for r in summary.recordings[:8])}{' ...' if len(summary.recordings) > 8 else ''})")
    return 0


def _print_session_result(args, result, as_json) -> int:
    """A fit's output (a session fit's, ``fit-keypoints``'): its JSON (``as_json()``) with
    ``--json``, else its report and the files it wrote."""
    if args.json:
        print(json.dumps(as_json(), default=float))
        return 0
    print(result.report())
    for path in result.written:
        print(f"wrote {path}")
    return 0


def cmd_calibrate(args) -> int:
    import fitting

    if args.fit_sensors and not args.glove_calibration:
        raise CliError("--fit-sensors refines a glove calibration: give the starting one with --glove-calibration")
    # library errors (a session without markers, both hands, a bad calibration file) are ValueErrors: one line
    result = fitting.calibrate_session(
        args.session, args.output, glove_calibration=args.glove_calibration, fit_sensors=args.fit_sensors,
        side=args.side, hand_length=None if args.hand_length is None else args.hand_length / 1000.0,
        hand_breadth=args.hand_breadth / 1000.0, holdout=args.holdout, marker_sd_mm=args.marker_sd,
        fit_marker_frame=args.fit_marker_frame, posterior_steps=args.posterior_steps, seed=args.seed,
        progress=not args.json, force=args.force)
    return _print_session_result(args, result, lambda: result.to_dict()["fit"])


def cmd_fit_couplings(args) -> int:
    import fitting

    result = fitting.fit_session_couplings(
        args.sessions, args.output, grasp=args.grasp, by=args.by, walkers=args.walkers, steps=args.steps,
        max_steps=args.max_steps, seed=args.seed, offset=args.offset, plots=not args.no_plots,
        progress=not args.json, force=args.force)
    return _print_session_result(args, result, lambda: result.posterior.to_dict())


def cmd_fit_description(args) -> int:
    import fitting

    result = fitting.fit_session_description(
        args.sessions, args.k, args.output, geometry=_geometry(args), grasp=args.grasp,
        cross_validate=args.cross_validate, k_max=args.k_max, plots=not args.no_plots, force=args.force)
    return _print_session_result(args, result, lambda: result.to_dict())


def cmd_fit_keypoints(args) -> int:
    import fitting

    out = Path(args.output)
    if out.suffix.lower() != ".csv":
        raise CliError(f"{args.output}: the output is a CSV table (OUT.csv; OUT.json and OUT.png go beside it)")
    figure = None if args.no_plots else out.with_suffix(".png")
    wanted = args.hand or (args.hand_length is not None and not args.rescale)
    geometry = _geometry(argparse.Namespace(**{**vars(args), "side": args.side or "right"})) if wanted else None
    summary = fitting.fit_keypoint_file(
        args.input, out, format=args.format, calibrate=args.calibrate, side=args.side, geometry=geometry,
        hand_length=args.hand_length / 1000.0 if args.rescale and args.hand_length is not None else None,
        figure=figure, force=args.force, progress=_progress_enabled(args), temporal_weight=args.temporal_weight)
    return _print_session_result(args, summary, lambda: summary.to_dict())


def cmd_export(args) -> int:
    from .io import atomic_output
    from ._reduced import reduced_description
    from .export import to_mjcf, to_urdf

    _claim(args, args.output, inputs=[args.hand])
    geometry = _geometry(argparse.Namespace(hand=args.hand, hand_length=None, side="right"))
    desc = reduced_description(args.description) if args.description else None
    text = (to_mjcf if args.format == "mjcf" else to_urdf)(geometry, description=desc)
    with atomic_output(args.output) as fh:
        fh.write(text)
    if args.json:
        print(json.dumps({"output": str(args.output), "format": args.format, "side": geometry.side,
                          "description": args.description}))
    else:
        print(f"wrote {args.output} ({args.format.upper()}, {geometry.side} hand"
              + (f", couplings of {args.description}" if desc else "") + ")")
    return 0


def cmd_info(args) -> int:
    """Versions, the JAX backend, and whether float32 FK runs the native kernel (and why)."""
    import jax

    from . import __version__
    from ._native_kernel import native_kernel_status

    with warnings.catch_warnings():  # the fallback's warning: said below, in full
        warnings.simplefilter("ignore", RuntimeWarning)
        status = native_kernel_status()  # built at install; this loads it, or says why not
    info = {"jaxhand": __version__, "jax": jax.__version__, "backend": jax.default_backend(),
            "devices": [str(d) for d in jax.devices()],
            "native_fk_kernel": {"available": status.available, "reason": status.reason, "library": status.library,
                                 "variant": status.variant}}
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    print(f"jaxhand {info['jaxhand']}, jax {info['jax']}, backend {info['backend']} ({', '.join(info['devices'])})")
    print(f"native float32 FK kernel: {'in use' if status.available else 'not in use'} ({status.reason})"
          + (f"\n  {status.library}" if status.library else ""))
    return 0


def _add_hand_options(p, side_default="right"):
    p.add_argument("--side", choices=("right", "left"), default=side_default,
                   help="hand side (default right)" if side_default else
                   "hand side (default: the side the recordings store, else right)")
    p.add_argument("--hand", metavar="JSON", help="hand geometry file (from `jaxhand calibrate` or HandGeometry.to_dict)")
    p.add_argument("--hand-length", type=HAND_LENGTH, metavar="MM", help="hand length in mm (wrist crease to middle tip)")
    p.add_argument("--hand-breadth", type=HAND_BREADTH, metavar="MM", default=85.0,
                   help="hand breadth in mm (default 85)")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="jaxhand",
        description="24-DoF human hand kinematics (Cobos et al. 2008). Angles in degrees and lengths in mm on the command line.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    def force(p):
        p.add_argument("--force", action="store_true", help="overwrite existing output files")

    p = sub.add_parser("demo", help="run the main job (calibrate, fit couplings, reconstruct) on built-in data")
    p.add_argument("--out", default="jaxhand-demo", help="output folder for figures and the report (default ./jaxhand-demo)")
    p.add_argument("--session", help="run on this session directory (recordings with raw glove values, "
                                     "reference angles and markers) instead of the built-in synthetic one")
    p.add_argument("--user-seed", type=int, default=0, help="which synthetic user (default 0)")
    p.add_argument("--frames", type=COUNT, default=3000, help="frames per synthetic recording (default 3000)")
    p.add_argument("--walkers", type=WALKERS, default=32, help="emcee walkers (default 32)")
    p.add_argument("--steps", type=COUNT, default=3000, help="emcee steps per grasp (default 3000)")
    p.add_argument("--seed", type=int, default=0, help="random seed of the fits")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("fk", help="fingertip positions (mm) from joint angles (degrees)")
    p.add_argument("angles", nargs="*", help="24 angles in degrees (JOINT_NAMES order) or name=value pairs")
    p.add_argument("--csv", help="CSV file with JOINT_NAMES columns in degrees, one posture a row")
    p.add_argument("-o", "--output", help="write a CSV of fingertip positions (mm) instead of printing")
    p.add_argument("--json", action="store_true", help="print JSON")
    force(p)
    _add_hand_options(p)
    p.set_defaults(func=cmd_fk)

    p = sub.add_parser("plot", help="draw postures as 3-D skeletons to a PNG")
    p.add_argument("angles", nargs="*", help="24 angles in degrees or name=value pairs")
    p.add_argument("--posture", action="append", help="a named posture (flat, fist, spread, pinch); repeatable")
    p.add_argument("--csv", help="CSV file with JOINT_NAMES columns in degrees, one posture a row")
    p.add_argument("-o", "--output", default="hand.png", help="figure path, .png (default hand.png), .pdf or .svg")
    p.add_argument("--json", action="store_true", help="print a JSON summary")
    force(p)
    _add_hand_options(p)
    p.set_defaults(func=cmd_plot)

    p = sub.add_parser("synth", help="write a synthetic recording (ground truth in meta.json)")
    p.add_argument("out", help="output recording directory")
    p.add_argument("--user-seed", type=int, default=0, help="which synthetic user (default 0)")
    p.add_argument("--grasp", choices=("circular", "prismatic", "pinch", "free"), default="circular")
    p.add_argument("--frames", type=COUNT, default=2000, help="number of frames (default 2000)")
    p.add_argument("--rate", type=POSITIVE, default=100.0, help="frame rate in Hz (default 100)")
    p.add_argument("--seed", type=int, default=0, help="trajectory seed (default 0)")
    p.add_argument("--sensors", type=int, choices=(18, 22), default=22, help="glove sensors (default 22)")
    p.add_argument("--deviation", type=NONNEGATIVE, default=2.0, help="SD of deviations from the couplings, degrees")
    p.add_argument("--marker-noise", type=NONNEGATIVE, default=1.0, help="marker noise SD, mm (default 1)")
    p.add_argument("--no-markers", action="store_true", help="leave out the marker columns")
    p.add_argument("--force", action="store_true", help="overwrite a non-empty output directory")
    p.add_argument("--json", action="store_true", help="print a JSON summary")
    p.set_defaults(func=cmd_synth)

    p = sub.add_parser("ik", help="joint angles (degrees) from fingertip positions (CSV, mm)")
    p.add_argument("input", help="CSV with columns <finger>_x_mm, <finger>_y_mm, <finger>_z_mm (wrist frame)")
    p.add_argument("output", help="CSV of JOINT_NAMES columns (degrees), status code and max residual (mm)")
    p.add_argument("--iterations", type=COUNT, default=8, help="LM iterations per frame (default 8)")
    p.add_argument("--chunk", type=COUNT, default=4096, help="frames solved together (default 4096)")
    force(p)
    p.add_argument("--no-warm-start", action="store_true",
                   help="do not retry the frames that did not converge from the previous frame's answer")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print a JSON summary")
    _add_hand_options(p)
    p.set_defaults(func=cmd_ik)

    p = sub.add_parser("reconstruct", help="reduce postures to a 9- or 6-DoF description and back, with errors")
    p.add_argument("input", help="postures: CSV with JOINT_NAMES (or <joint>_deg) columns in degrees, .npy (N, 24), "
                                 ".npz with q_deg, or a recording directory")
    p.add_argument("output", nargs="?", help="output CSV (reconstructed degrees, errors in mm); omit for a summary only")
    p.add_argument("--description", default="circular-9", metavar="NAME|FILE",
                   help="circular-9 (default), prismatic-9, circular-6, prismatic-6, or a description JSON "
                        "(from fit-description) or a fit-couplings output")
    p.add_argument("--method", choices=("select", "lstsq"), default="select",
                   help="read the independent joints (select) or least-squares projection")
    p.add_argument("--chunk", type=COUNT, default=65536, help="rows per chunk (default 65536)")
    force(p)
    p.add_argument("--on-error", choices=("skip", "stop"), default="skip", help="malformed rows: report and skip, or stop")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    _add_hand_options(p)
    p.set_defaults(func=cmd_reconstruct)

    p = sub.add_parser("report", help="reports: table-vi (the paper's Table VI on synthetic data)")
    p.add_argument("what", choices=("table-vi",), help="which report")
    p.add_argument("--user-seed", type=int, default=0, help="synthetic user (default 0)")
    p.add_argument("--frames", type=COUNT, default=3000, help="frames per grasp (default 3000)")
    p.add_argument("--deviation", type=NONNEGATIVE, default=4.0, help="deviation from the couplings, degrees (default 4)")
    p.add_argument("--k-max", type=_number(int, 1, 24, what="a whole number from 1 to 24"), default=24,
                   help="largest k in the error-versus-k curve")
    p.add_argument("--plot", help="write the error-versus-k curve to this PNG")
    force(p)
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("record", help="record a CyberGlove session to disk (crash-safe)")
    p.add_argument("--port", required=True, help="serial port or pyserial URL (e.g. /dev/ttyUSB0)")
    p.add_argument("--out", required=True, help="session directory (a new name is chosen if it exists)")
    p.add_argument("--rate", type=POSITIVE, default=100.0, help="sample rate in Hz (default 100)")
    p.add_argument("--minutes", type=POSITIVE, help="stop after this many minutes")
    p.add_argument("--max-frames", type=COUNT, help="stop after this many frames")
    p.add_argument("--baud", type=_number(int, 300, 1_000_000, what="a baud rate from 300 to 1000000"), default=115200,
                   help="baud rate (default 115200)")
    p.add_argument("--timeout", type=POSITIVE, default=1.0, help="seconds of silence before the glove counts as gone")
    p.add_argument("--no-timestamp", action="store_true", help="do not ask the glove for time stamps")
    p.add_argument("--no-status", action="store_true", help="do not ask the glove for status bytes")
    p.add_argument("--no-reconnect", action="store_true", help="stop at a disconnect instead of reconnecting")
    p.add_argument("--calibration", metavar="JSON", help="glove calibration (raw -> angles) saved into the session "
                   "and applied when it is loaded")
    p.add_argument("--live", action="store_true", help="show the fingertips on the status line as the glove moves "
                   "(needs --calibration; the hand from --hand / --hand-length)")
    _add_hand_options(p)
    p.add_argument("--json", action="store_true", help="print the summary as JSON (no live status line)")
    p.set_defaults(func=cmd_record)

    p = sub.add_parser("emulate-glove", help="run an emulated CyberGlove on a pseudo-terminal")
    p.add_argument("--sensors", type=int, choices=(18, 22), default=22, help="sensor count (default 22)")
    p.add_argument("--user-seed", type=int, default=0, help="synthetic user whose data it plays")
    p.add_argument("--grasp", choices=("circular", "prismatic", "pinch", "free"), default="circular")
    p.add_argument("--frames", type=COUNT, default=2000, help="frames of synthetic data, looped")
    p.add_argument("--speed", type=POSITIVE, default=1.0, help="emulated time per wall second (default 1)")
    p.add_argument("--link", help="also expose the port as this symlink (stable across reconnects)")
    p.add_argument("--seconds", type=POSITIVE, help="stop after this many seconds")
    p.set_defaults(func=cmd_emulate_glove)

    p = sub.add_parser("import", help="import another tool's joint-angle file (CSV/TSV, NPY/NPZ, MATLAB) as a session")
    p.add_argument("source", help="joint-angle file: .csv/.tsv/.txt (header or the layout's column order), "
                                  ".npy/.npz (frames, columns, group axes...), .mat (v5 or v7.3; arrays or cell arrays)")
    p.add_argument("out", help="session directory to create (one recording per group cell)")
    p.add_argument("--layout", required=True, metavar="LAYOUT",
                   help="column mapping: west-hogan-23, cyberglove-22, jaxhand, or a layout JSON file "
                        "(docs/real-data.md)")
    p.add_argument("--variable", metavar="NAME", help="the array or MATLAB variable to read (default: the only one)")
    p.add_argument("--groups", metavar="NAME[,NAME...]", help="names of the grouping axes: an array's trailing axes "
                   "after (frames, columns), or a MATLAB cell array's axes (e.g. subject or subject,object)")
    p.add_argument("--rate-hz", type=POSITIVE, metavar="HZ", help="frame rate (default: 100 Hz, assumed and said so)")
    p.add_argument("--unit", choices=("deg", "rad"), help="override the layout's angle unit")
    p.add_argument("--grasp", choices=("circular", "prismatic"), help="label the recordings with this grasp")
    p.add_argument("--force", action="store_true", help="replace an existing jaxhand session at OUT")
    p.add_argument("--json", action="store_true", help="print a JSON summary")
    p.set_defaults(func=cmd_import)

    p = sub.add_parser("calibrate", help="fit a user's link lengths from a session with markers")
    p.add_argument("session", help="a recording directory or a session of recordings")
    p.add_argument("-o", "--output", required=True, help="hand file to write (JSON, lengths in mm)")
    p.add_argument("--marker-sd", type=POSITIVE, default=1.0, help="marker noise SD in mm (default 1)")
    p.add_argument("--fit-marker-frame", action="store_true", help="also fit the marker-to-wrist transform")
    p.add_argument("--holdout", type=FRACTION, default=0.2, help="fraction of frames held out to check the fit")
    p.add_argument("--glove-calibration", metavar="JSON", help="read the angles from the raw glove counts through this "
                   "calibration (instead of the angle columns)")
    p.add_argument("--fit-sensors", action="store_true", help="refine the glove's gains and offsets jointly with the "
                   "lengths; writes OUTPUT.glove.json beside the hand file")
    p.add_argument("--posterior-steps", type=_number(int, 0, what="a whole number >= 0"), default=0, metavar="N",
                   help="also sample the posterior with emcee for N steps (chain in OUTPUT.chain.npz)")
    p.add_argument("--seed", type=int, default=0, help="emcee seed (default 0)")
    p.add_argument("--json", action="store_true", help="print JSON")
    force(p)
    _add_hand_options(p, side_default=None)
    p.set_defaults(func=cmd_calibrate)

    p = sub.add_parser("fit-couplings", help="coupling ratios with emcee uncertainty from recordings")
    p.add_argument("sessions", nargs="+", help="recording or session directories (from record, synth or import)")
    p.add_argument("--grasp", choices=("circular", "prismatic"), default="circular",
                   help="table to fit (recordings that declare another grasp are left out)")
    p.add_argument("-o", "--output", required=True, help="JSON output (tables, figures and chain are written beside it)")
    p.add_argument("--by", metavar="LABEL", help="fit per group of this label (e.g. subject) and pool the groups "
                   "hierarchically (population ratio and spread between groups)")
    p.add_argument("--walkers", type=WALKERS, default=32, help="emcee walkers per relation (default 32)")
    p.add_argument("--steps", type=COUNT, default=500, help="emcee steps per relation (default 500; about 100 autocorrelation times)")
    p.add_argument("--max-steps", type=COUNT, default=20000,
                   help="keep going up to this many steps until 50 autocorrelation times (default 20000)")
    p.add_argument("--seed", type=int, default=0, help="random seed")
    p.add_argument("--offset", action="store_true", help="fit an offset per relation too")
    p.add_argument("--no-plots", action="store_true", help="skip the corner and scatter plots")
    p.add_argument("--json", action="store_true", help="print JSON")
    force(p)
    p.set_defaults(func=cmd_fit_couplings)

    p = sub.add_parser("fit-description", help="choose K independent joints from recordings and fit the map to all 24")
    p.add_argument("sessions", nargs="+", help="recording or session directories")
    p.add_argument("-k", type=_number(int, 1, 24, what="a whole number from 1 to 24"), required=True,
                   help="number of independent joints (9 and 6 compare with the paper)")
    p.add_argument("--cross-validate", metavar="LABEL", help="hold out one group of this label at a time "
                   "(e.g. subject); default: 5 contiguous blocks of frames")
    p.add_argument("--grasp", choices=("circular", "prismatic"), default="circular",
                   help="which of the paper's descriptions to compare (default circular)")
    p.add_argument("--k-max", type=_number(int, 1, 24, what="a whole number from 1 to 24"), default=12,
                   help="error-versus-k curve up to this k (default 12)")
    p.add_argument("-o", "--output", required=True, help="description JSON (usable as --description FILE)")
    p.add_argument("--no-plots", action="store_true", help="skip the error-versus-k figure")
    p.add_argument("--json", action="store_true", help="print JSON")
    force(p)
    _add_hand_options(p)
    p.set_defaults(func=cmd_fit_description)

    p = sub.add_parser("fit-keypoints", help="joint angles and wrist pose from 21 keypoints per frame "
                       "(MediaPipe, Leap Motion, CSV, NPY), optionally calibrating the hand")
    p.add_argument("input", help="keypoint file: MediaPipe .pbtxt/.json, Leap CSV, <keypoint>_{x,y,z}_mm CSV, "
                   "or .npy (N, 21, 3) metres")
    p.add_argument("output", help="OUT.csv (angles in degrees, one row per frame); OUT.json and OUT.png beside it")
    p.add_argument("--format", choices=("mediapipe", "leap", "csv", "npy"), help="default: from the file")
    p.add_argument("--calibrate", action="store_true", help="also fit the hand's link lengths and palm")
    p.add_argument("--side", choices=("right", "left"), help="which hand (default: what the file says, else right)")
    p.add_argument("--hand", metavar="JSON", help="hand geometry file (from `jaxhand calibrate` or HandGeometry.to_dict)")
    p.add_argument("--hand-length", type=HAND_LENGTH, metavar="MM",
                   help="hand length in mm: the starting hand's size (default: estimated from the points)")
    p.add_argument("--hand-breadth", type=HAND_BREADTH, metavar="MM", default=85.0, help="hand breadth in mm")
    p.add_argument("--rescale", action="store_true", help="the points' scale is arbitrary: rescale them so the "
                   "hand measures --hand-length")
    p.add_argument("--temporal-weight", type=_number(float, 0.0, what="a number >= 0"), default=0.0,
                   metavar="M_PER_RAD", help="smoothness prior across frames (default 0: frames independent)")
    p.add_argument("--no-plots", action="store_true", help="skip the figure")
    p.add_argument("--json", action="store_true", help="print JSON")
    force(p)
    p.set_defaults(func=cmd_fit_keypoints)

    p = sub.add_parser("info", help="versions, backend, and whether the native float32 FK kernel is in use")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("export", help="write the hand as MJCF (MuJoCo) or URDF")
    p.add_argument("hand", help="hand file (from jaxhand calibrate, or HandGeometry.to_dict JSON)")
    p.add_argument("--format", choices=("mjcf", "urdf"), required=True, help="output format")
    p.add_argument("-o", "--output", required=True, help="output file")
    p.add_argument("--description", metavar="NAME|FILE",
                   help="add this description's couplings (MuJoCo equality constraints / URDF mimic joints): a "
                        "preset, a description JSON or a fit-couplings output")
    p.add_argument("--json", action="store_true", help="print a JSON summary")
    force(p)
    p.set_defaults(func=cmd_export)
    return parser


class _Interrupts:
    """Ctrl-C and SIGTERM raise ``KeyboardInterrupt`` in the main thread, and none is lost.

    Python runs a signal's handler wherever the main thread is, a garbage collector's
    callback included (JAX registers one), and an exception raised in such a callback is
    printed and dropped: half the SIGTERMs sent to a running ``jaxhand reconstruct`` were
    lost that way, the command ending 0 with its whole output written. So collections are
    bracketed by a callback that runs before every other one and one after every other one
    (of those that exist when the command starts), and a signal handled inside a collection
    is not raised there: a thread sends it again 10 ms later (the main thread handles it
    outside the collector; one simulated from the callback, ``_thread.interrupt_main``, is
    handled inside it)."""

    RESEND_S = 0.01

    def __init__(self):
        self.collecting = False

    def before(self, phase, _info):
        if phase == "start":
            self.collecting = True

    def after(self, phase, _info):
        if phase == "stop":
            self.collecting = False

    def handler(self, signum, frame):
        if self.collecting or (frame is not None and frame.f_code in (self.before.__code__, self.after.__code__)):
            import threading

            threading.Thread(target=self._resend, args=(signum,), daemon=True).start()
            return
        raise KeyboardInterrupt

    def _resend(self, signum):
        import os
        import time

        time.sleep(self.RESEND_S)
        os.kill(os.getpid(), signum)

    def install(self):
        import gc
        import signal
        import threading

        if threading.current_thread() is not threading.main_thread():  # pragma: no cover - embedded use
            return
        try:
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, self.handler)
        except ValueError:  # pragma: no cover - not the main interpreter thread
            return
        if self.before not in gc.callbacks:
            gc.callbacks.insert(0, self.before)
            gc.callbacks.append(self.after)


_INTERRUPTS = _Interrupts()


def _sigterm_as_interrupt():
    """SIGTERM stops a command the way Ctrl-C does (outputs are cleaned up, never
    half-written), and neither is lost to a garbage collection (``_Interrupts``)."""
    _INTERRUPTS.install()


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    _sigterm_as_interrupt()
    try:
        return args.func(args)
    except BrokenPipeError:  # the reader went away (``jaxhand synth --json | head``): stop quietly
        import os

        try:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
        except OSError:
            pass
        return 141
    except OSError as e:  # a file or device the system refused: one line, never a traceback
        where = f"{e.filename}: " if getattr(e, "filename", None) else ""
        print(f"jaxhand {args.command}: error: {where}{e.strerror or e}", file=sys.stderr)
        return 2
    except CliError as e:
        print(f"jaxhand {args.command}: error: {e}", file=sys.stderr)
        return 2
    except ValueError as e:  # validation errors from the library, already one clear line
        print(f"jaxhand {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"jaxhand {args.command}: interrupted", file=sys.stderr)
        return 130


def _persistent_compilation_cache() -> str | None:
    """The command is an application: it keeps XLA's compiled programs on disk, so that a
    second process starts warm (``JAXHAND_XLA_CACHE`` moves the folder, ``0`` turns it off).
    The library never does this; a user's own program turns it on the same way
    (``jax.config.update("jax_compilation_cache_dir", path)``, docs/benchmarks.md)."""
    import os

    where = os.environ.get("JAXHAND_XLA_CACHE")
    if where == "0":
        return None
    if not where:
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        where = os.path.join(base, "jaxhand", "xla")
    try:
        os.makedirs(where, exist_ok=True)
        import jax

        jax.config.update("jax_compilation_cache_dir", where)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.1)
    except (OSError, AttributeError):  # a read-only home or an old jax: compile as before
        return None
    return where


def console(argv: list[str] | None = None) -> None:
    """The ``jaxhand`` command: ``main`` (with the persistent compilation cache), then exit
    with its status. After an interrupt (Ctrl-C, SIGTERM; outputs already cleaned up) the
    process ends at once: interpreter teardown can crash in XLA's thread pool while a
    computation is still in flight."""
    _persistent_compilation_cache()
    code = main(argv)
    if code == 130:
        import os

        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(130)
    sys.exit(code)


if __name__ == "__main__":
    console()
