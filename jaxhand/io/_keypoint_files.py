"""Keypoint files from cameras and trackers -> ``(N, 21, 3)`` metres in ``KEYPOINT_NAMES`` order.

One reader per format (``read_keypoints``, chosen by ``format`` or the file's name):

* ``mediapipe``: MediaPipe Hands results as protobuf text (``.pbtxt``, what its test
  data and ``text_format`` write) or JSON (``MessageToJson`` of the result, or a list of
  them, one per frame): the ``world_landmarks`` (metres) and the handedness label;
* ``leap``: the Leap Motion CSV of the shared data (``recording, frame, time_s, hand_id,
  side, ... <finger>_<point>_{x,y,z}_mm``), one sequence per recording and hand. Leap's
  thumb ``mcp`` is its CMC end (a zero-length metacarpal), so its thumb points shift by
  one (``KEYPOINT_ORDERS["leap"]``, docs/keypoints.md);
* ``csv``: ``<keypoint>_{x,y,z}_mm`` columns in ``KEYPOINT_NAMES`` (optional ``time_s``,
  ``side``, ``<keypoint>_confidence``), empty cells for missing points;
* ``npy``: an ``(N, 21, 3)`` array in metres (``allow_pickle=False``).

Files may be gzip-compressed (``.gz``). Nothing is loaded with pickle.
"""

from __future__ import annotations

import csv
import gzip
import io
import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .._keypoints import KEYPOINT_NAMES, LEAP_POINT_NAMES, convert_keypoints
from ._errors import RecordingError
from .._typing import KeypointFormat

FORMATS = ("mediapipe", "leap", "csv", "npy")


@dataclass
class KeypointSequence:
    """One hand's keypoints over time.

    Attributes:
        points: ``(N, 21, 3)`` metres, ``KEYPOINT_NAMES`` order, NaN where missing.
        side: ``"right"``, ``"left"`` or None (unknown).
        time_s: ``(N,)`` seconds, or None.
        label: what the sequence is (recording name and hand, or the file's name).
        confidence: ``(N, 21)`` or None.
        source: the file it came from.
    """

    points: np.ndarray
    side: str | None
    time_s: np.ndarray | None
    label: str
    confidence: np.ndarray | None = None
    source: str = ""


def _open_text(path: Path):
    if path.suffix == ".gz":
        return io.TextIOWrapper(gzip.open(path, "rb"), encoding="utf-8-sig", newline="")
    return open(path, encoding="utf-8-sig", newline="")


def _base_suffix(path: Path) -> str:
    return Path(path.stem).suffix.lower() if path.suffix == ".gz" else path.suffix.lower()


def guess_format(path) -> str:
    """The reader for a file, from its name and, for CSV, its header."""
    path = Path(path)
    suffix = _base_suffix(path)
    if suffix in (".pbtxt", ".textproto", ".json"):
        return "mediapipe"
    if suffix == ".npy":
        return "npy"
    if suffix in (".csv", ".txt", ".tsv"):
        with _open_text(path) as fh:
            header = fh.readline()
        if "palm_normal_x" in header or "thumb_pip_x_mm" in header:
            return "leap"
        return "csv"
    raise RecordingError(f"{path}: cannot tell the keypoint format from the name; pass format= one of "
                         f"{', '.join(FORMATS)}")


# --- protobuf text ----------------------------------------------------------------------

_TOKEN = re.compile(r'\s*(?:(#[^\n]*)|([A-Za-z_][A-Za-z0-9_]*)\s*:\s*("(?:[^"\\]|\\.)*"|[^\s{}]+)|'
                    r'([A-Za-z_][A-Za-z0-9_]*)\s*:?\s*\{|(\}))')


def parse_pbtxt(text: str, where: str = "text") -> dict:
    """Protobuf text format -> nested ``{field: [values or dicts]}`` (every field a list)."""
    stack = [{}]
    pos = 0
    while pos < len(text):
        if text[pos:].strip() == "":
            break
        m = _TOKEN.match(text, pos)
        if not m:
            raise RecordingError(f"{where}:{text.count(chr(10), 0, pos) + 1}: cannot parse protobuf text near "
                                 f"{text[pos:pos + 30].strip()!r}")
        comment, key, value, block, close = m.groups()
        if key:
            v = value[1:-1] if value.startswith('"') else _number(value)
            stack[-1].setdefault(key, []).append(v)
        elif block:
            child = {}
            stack[-1].setdefault(block, []).append(child)
            stack.append(child)
        elif close:
            if len(stack) == 1:
                raise RecordingError(f"{where}:{text.count(chr(10), 0, pos) + 1}: unmatched '}}'")
            stack.pop()
        pos = m.end()
    if len(stack) != 1:
        raise RecordingError(f"{where}: unterminated block (a '{{' without its '}}')")
    return stack[0]


def _number(v: str):
    try:
        return float(v)
    except ValueError:
        return v


def _landmarks(block, where) -> np.ndarray:
    pts = block.get("landmark", []) if isinstance(block, dict) else block
    if len(pts) != 21:
        raise RecordingError(f"{where}: a hand has 21 landmarks, found {len(pts)}")
    out = np.full((21, 3), np.nan)
    for i, p in enumerate(pts):
        for j, axis in enumerate("xyz"):
            v = p.get(axis, [np.nan]) if isinstance(p, dict) else np.nan
            v = v[0] if isinstance(v, list) else v
            out[i, j] = float(v) if isinstance(v, (int, float)) else np.nan
    return out


def _find(d, *names):
    """The first of ``names`` present in dict ``d`` (protobuf text and JSON spell them differently)."""
    for n in names:
        if isinstance(d, dict) and n in d:
            return d[n]
    return None


def _mediapipe_frames(obj, where) -> list[tuple[np.ndarray, str | None]]:
    """Hands of one MediaPipe result (dict from pbtxt or JSON): ``[(points, side)]``."""
    world = _find(obj, "world_landmarks", "worldLandmarks", "hand_world_landmarks", "handWorldLandmarks")
    if world is None:
        if _find(obj, "landmarks", "landmark") is not None:
            raise RecordingError(f"{where}: only normalised image landmarks, no world_landmarks: their scale is "
                                 "not metric (pass hand_length to fit them)")
        raise RecordingError(f"{where}: no world_landmarks in this MediaPipe result")
    hands = world if isinstance(world, list) else [world]
    if hands and isinstance(hands[0], dict) and "x" in hands[0]:
        hands = [hands]  # a single hand given as a bare list of points
    labels = _find(obj, "classifications", "handedness", "multi_handedness")
    labels = labels if isinstance(labels, list) else ([labels] if labels else [])
    out = []
    for i, h in enumerate(hands):
        side = None
        if i < len(labels):
            lab = labels[i]
            c = _find(lab, "classification", "categories")
            c = c[0] if isinstance(c, list) and c else (c or lab)
            name = _find(c, "label", "categoryName", "category_name")
            name = name[0] if isinstance(name, list) else name
            if isinstance(name, str) and name.lower() in ("left", "right"):
                side = name.lower()
        out.append((_landmarks(h, f"{where} hand {i}"), side))
    return out


def _read_mediapipe(path: Path) -> list[KeypointSequence]:
    with _open_text(path) as fh:
        text = fh.read()
    if _base_suffix(path) == ".json":
        try:
            obj = json.loads(text)
        except json.JSONDecodeError as e:
            raise RecordingError(f"{path}:{e.lineno}: not JSON ({e.msg})") from None
        frames = obj if isinstance(obj, list) else [obj]
    else:
        frames = [parse_pbtxt(text, str(path))]
    hands: dict[int, list] = {}
    for k, fr in enumerate(frames):
        for i, (pts, side) in enumerate(_mediapipe_frames(fr, f"{path} frame {k}")):
            hands.setdefault(i, []).append((pts, side))
    out = []
    for i, items in hands.items():
        sides = {s for _p, s in items if s}
        out.append(KeypointSequence(np.stack([p for p, _s in items]), sides.pop() if len(sides) == 1 else None, None,
                                    f"{path.name} hand {i}" if len(hands) > 1 else path.name, None, str(path)))
    return out


# --- tables -------------------------------------------------------------------------------

def _read_rows(path: Path):
    with _open_text(path) as fh:
        reader = csv.reader(fh)
        try:
            header = [h.strip() for h in next(reader)]
        except StopIteration:
            raise RecordingError(f"{path}: empty file") from None
        rows = list(reader)
    return header, rows


def _column(header, rows, name, path, numeric=True):
    if name not in header:
        raise RecordingError(f"{path}:1: missing column {name}")
    j = header.index(name)
    vals = []
    for i, r in enumerate(rows, start=2):
        cell = r[j].strip() if j < len(r) else ""
        if not numeric:
            vals.append(cell)
            continue
        if cell == "":
            vals.append(np.nan)
            continue
        try:
            vals.append(float(cell))
        except ValueError:
            raise RecordingError(f"{path}:{i}: column {name}: not a number: {cell!r}") from None
    return np.asarray(vals, dtype=float if numeric else object)


def _read_leap(path: Path) -> list[KeypointSequence]:
    header, rows = _read_rows(path)
    if not rows:
        raise RecordingError(f"{path}: no rows")
    rec = _column(header, rows, "recording", path, numeric=False)
    hand = _column(header, rows, "hand_id", path, numeric=False)
    side = _column(header, rows, "side", path, numeric=False)
    t = _column(header, rows, "time_s", path) if "time_s" in header else None
    leap = np.full((len(rows), len(LEAP_POINT_NAMES), 3), np.nan)
    for k, name in enumerate(LEAP_POINT_NAMES):
        if f"{name}_x_mm" in header:
            for a, axis in enumerate("xyz"):
                leap[:, k, a] = _column(header, rows, f"{name}_{axis}_mm", path) / 1000.0
    points = convert_keypoints(leap, "leap")
    out = []
    keys = list(dict.fromkeys(zip(rec, hand)))
    for r, h in keys:
        sel = (rec == r) & (hand == h)
        sides = set(side[sel]) - {""}
        s = sides.pop().lower() if len(sides) == 1 else None
        label = f"{r} hand {h}" if sum(1 for rr, _ in keys if rr == r) > 1 else str(r)
        out.append(KeypointSequence(points[sel], s if s in ("left", "right") else None,
                                    None if t is None else t[sel], label, None, str(path)))
    return out


def _read_csv(path: Path) -> list[KeypointSequence]:
    header, rows = _read_rows(path)
    missing = [f"{n}_{a}_mm" for n in KEYPOINT_NAMES for a in "xyz" if f"{n}_{a}_mm" not in header]
    if len(missing) == 63:
        raise RecordingError(f"{path}:1: no <keypoint>_{{x,y,z}}_mm columns (e.g. wrist_x_mm); "
                             f"keypoints are {', '.join(KEYPOINT_NAMES[:3])}...")
    points = np.full((len(rows), 21, 3), np.nan)
    conf = None
    for k, n in enumerate(KEYPOINT_NAMES):
        for a, axis in enumerate("xyz"):
            if f"{n}_{axis}_mm" in header:
                points[:, k, a] = _column(header, rows, f"{n}_{axis}_mm", path) / 1000.0
        if f"{n}_confidence" in header:
            conf = np.ones((len(rows), 21)) if conf is None else conf
            conf[:, k] = _column(header, rows, f"{n}_confidence", path)
    t = _column(header, rows, "time_s", path) if "time_s" in header else None
    side = None
    if "side" in header:
        sides = set(_column(header, rows, "side", path, numeric=False)) - {""}
        side = sides.pop().lower() if len(sides) == 1 else None
    return [KeypointSequence(points, side, t, path.name, conf, str(path))]


def _read_npy(path: Path) -> list[KeypointSequence]:
    try:
        a = np.load(path, allow_pickle=False)
    except ValueError as e:
        raise RecordingError(f"{path}: not a plain NumPy array ({e})") from None
    if a.ndim == 2 and a.shape == (21, 3):
        a = a[None]
    if a.ndim != 3 or a.shape[1:] != (21, 3):
        raise RecordingError(f"{path}: keypoints must be an (N, 21, 3) array in metres, got shape {a.shape}")
    return [KeypointSequence(np.asarray(a, float), None, None, path.name, None, str(path))]


_READERS = {"mediapipe": _read_mediapipe, "leap": _read_leap, "csv": _read_csv, "npy": _read_npy}


def read_keypoints(path, format: KeypointFormat | None = None) -> list[KeypointSequence]:
    """Read a keypoint file (see the module docstring) -> one ``KeypointSequence`` per hand.

    Raises ``RecordingError`` naming the file (and line) for anything it cannot read.
    """
    path = Path(path)
    if not path.exists():
        raise RecordingError(f"{path}: no such file")
    if path.is_dir():
        raise RecordingError(f"{path}: a directory, not a keypoint file")
    fmt = format or guess_format(path)
    if fmt not in _READERS:
        raise RecordingError(f"unknown keypoint format {fmt!r}; known: {', '.join(FORMATS)}")
    return _READERS[fmt](path)
