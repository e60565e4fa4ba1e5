"""The ``jaxhand`` command line. Degrees and millimetres here, radians and metres inside.

Every subcommand prints one clear line and exits non-zero on bad input.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

import numpy as np


class CliError(Exception):
    """An error reported to the user as one line, exit status 2."""


def _geometry(args):
    from ._geometry import HandGeometry

    if getattr(args, "hand", None):
        try:
            d = json.loads(Path(args.hand).read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise CliError(f"cannot read hand file {args.hand}: {e}") from None
        return HandGeometry.from_dict(d.get("geometry", d))
    if getattr(args, "hand_length", None):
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
    """A CSV with ``JOINT_NAMES`` columns in degrees -> ``(n, 24)`` degrees."""
    from ._names import JOINT_NAMES

    try:
        with open(path, newline="") as fh:
            reader = csv.reader(fh)
            header = next(reader, None)
            if header is None:
                raise CliError(f"{path}: empty file")
            header = [h.strip() for h in header]
            missing = [n for n in JOINT_NAMES if n not in header]
            if missing:
                raise CliError(f"{path}: missing columns {', '.join(missing[:4])}{'...' if len(missing) > 4 else ''}")
            cols = [header.index(n) for n in JOINT_NAMES]
            rows = []
            for lineno, row in enumerate(reader, start=2):
                if not row:
                    continue
                if len(row) != len(header):
                    raise CliError(f"{path}:{lineno}: expected {len(header)} values, got {len(row)}")
                try:
                    vals = [float(row[c]) for c in cols]
                except ValueError:
                    raise CliError(f"{path}:{lineno}: not a number") from None
                if not np.all(np.isfinite(vals)):
                    raise CliError(f"{path}:{lineno}: NaN or inf")
                rows.append(vals)
    except OSError as e:
        raise CliError(f"cannot read {path}: {e.strerror}") from None
    return np.array(rows).reshape(-1, len(JOINT_NAMES))


def _tips_mm(geometry, q_deg: np.ndarray) -> np.ndarray:
    from ._fk import fingertip_positions

    try:
        return np.asarray(fingertip_positions(geometry, np.radians(q_deg))) * 1000.0
    except ValueError as e:
        raise CliError(str(e)) from None


def _tip_columns():
    from ._names import FINGERS

    return [f"{f}_{a}_mm" for f in FINGERS for a in "xyz"]


def cmd_fk(args) -> int:
    from ._names import FINGERS

    geometry = _geometry(args)
    q_deg = read_angles_csv(args.csv) if args.csv else parse_angles_deg(args.angles)[None]
    tips = _tips_mm(geometry, q_deg)
    if args.output:
        tmp = Path(str(args.output) + ".part")
        with open(tmp, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(_tip_columns())
            w.writerows(np.round(tips.reshape(len(tips), -1), 6).tolist())
        tmp.replace(args.output)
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
    print(f"wrote {args.output} ({len(postures)} postures)")
    return 0


def cmd_demo(args) -> int:
    from ._fk import fingertip_positions
    from ._geometry import HandGeometry
    from ._limits import named_posture
    from ._names import FINGERS
    from .plot import plot_postures

    t0 = time.perf_counter()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    geometry = HandGeometry.default(args.side)
    names = ["flat", "spread", "pinch", "fist"]
    qs = np.stack([named_posture(n) for n in names])
    tips = np.asarray(fingertip_positions(geometry, qs)) * 1000.0
    fig_path = out / "hand_postures.png"
    plot_postures(geometry, qs, names, path=fig_path)
    report = {"geometry": geometry.to_dict(), "fingertips_mm": {
        n: {f: tips[i, k].round(3).tolist() for k, f in enumerate(FINGERS)} for i, n in enumerate(names)}}
    (out / "report.json").write_text(json.dumps(report, indent=2))
    if args.json:
        print(json.dumps(report))
        return 0
    print(f"jaxhand demo: default {args.side} hand (length 189.3 mm, breadth 85.0 mm)")
    print("link lengths (mm):")
    for f in FINGERS:
        print(f"  {f:7s} " + "  ".join(f"{v:6.1f}" for v in np.asarray(geometry.lengths(f)) * 1000))
    for i, n in enumerate(names):
        print(f"fingertip positions, {n} posture (wrist frame, mm):")
        for k, f in enumerate(FINGERS):
            x, y, z = tips[i, k]
            print(f"  {f:7s} x {x:8.2f}  y {y:8.2f}  z {z:8.2f}")
    print(f"figure: {fig_path}")
    print(f"report: {out / 'report.json'}")
    print(f"done in {time.perf_counter() - t0:.1f} s")
    return 0


def _add_hand_options(p):
    p.add_argument("--side", choices=("right", "left"), default="right", help="hand side (default right)")
    p.add_argument("--hand", metavar="JSON", help="hand geometry file (from `jaxhand calibrate` or HandGeometry.to_dict)")
    p.add_argument("--hand-length", type=float, metavar="MM", help="hand length in mm (wrist crease to middle tip)")
    p.add_argument("--hand-breadth", type=float, metavar="MM", default=85.0, help="hand breadth in mm (default 85)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="jaxhand",
        description="24-DoF human hand kinematics (Cobos et al. 2008). Angles in degrees and lengths in mm on the command line.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("demo", help="run the main job on built-in default data and print a report")
    p.add_argument("--out", default="jaxhand-demo", help="output folder for figures and the report (default ./jaxhand-demo)")
    p.add_argument("--side", choices=("right", "left"), default="right", help="hand side (default right)")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("fk", help="fingertip positions (mm) from joint angles (degrees)")
    p.add_argument("angles", nargs="*", help="24 angles in degrees (JOINT_NAMES order) or name=value pairs")
    p.add_argument("--csv", help="CSV file with JOINT_NAMES columns in degrees, one posture a row")
    p.add_argument("-o", "--output", help="write a CSV of fingertip positions (mm) instead of printing")
    p.add_argument("--json", action="store_true", help="print JSON")
    _add_hand_options(p)
    p.set_defaults(func=cmd_fk)

    p = sub.add_parser("plot", help="draw postures as 3-D skeletons to a PNG")
    p.add_argument("angles", nargs="*", help="24 angles in degrees or name=value pairs")
    p.add_argument("--posture", action="append", help="a named posture (flat, fist, spread, pinch); repeatable")
    p.add_argument("--csv", help="CSV file with JOINT_NAMES columns in degrees, one posture a row")
    p.add_argument("-o", "--output", default="hand.png", help="PNG path (default hand.png)")
    _add_hand_options(p)
    p.set_defaults(func=cmd_plot)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return args.func(args)
    except CliError as e:
        print(f"jaxhand {args.command}: error: {e}", file=sys.stderr)
        return 2
    except ValueError as e:  # validation errors from the library, already one clear line
        print(f"jaxhand {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"jaxhand {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
