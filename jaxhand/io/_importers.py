"""Joint angles from files written by other tools: CSV/TSV, NumPy, MATLAB (v5 and v7.3).

One reader per format turns a file into *cells*: 2-D tables ``(frames, columns)`` with
the labels of the grouping axes they came from. A numeric array ``(frames, columns, g1,
g2, ...)`` has one cell per index of its trailing axes; a MATLAB cell array of
``(frames, columns)`` tables has one cell per element. A layout (``jaxhand.io.Layout``)
maps each cell's columns to the 24 joints; ``import_angles`` writes one recording per
cell into a session directory that every command taking recordings reads.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .._limits import joint_limits
from .._names import JOINT_NAMES
from .._validate import looks_like_degrees
from ._atomic import _umask, atomic_output
from ._errors import RecordingError
from ._layouts import UNITS, Layout, get_layout
from ._recording import Recording, write_recording

SESSION_FORMAT = "jaxhand-session"
DEFAULT_RATE_HZ = 100.0  # assumed (and said so) when neither the file nor the user gives a rate


@dataclass
class Cell:
    """One table of a source file: ``data (frames, columns)`` in the source's unit."""

    data: np.ndarray
    header: tuple[str, ...]
    labels: dict  # grouping axis name -> 1-based index
    where: str  # how to name this cell in messages, e.g. "X.mat:X_Manipulation{3,2}"


@dataclass
class ImportedRecording:
    """Angles of one cell, mapped by the layout: ``q (N, 24)`` radians."""

    name: str
    labels: dict
    q: np.ndarray
    frame: np.ndarray  # (N,) row of each frame in the source cell (rows with NaN are left out)
    extra: dict  # name -> (N,) radians
    dropped: int
    out_of_range: dict  # joint -> frames outside the active Table III range
    beyond_pi: dict  # joint -> frames with |angle| > pi (implausible for a hand)


@dataclass
class ImportSummary:
    source: str
    layout: str
    out: str | None
    recordings: list[ImportedRecording]
    filled: dict
    rate_hz: float
    rate_assumed: bool
    notes: list[str] = field(default_factory=list)

    @property
    def frames(self) -> int:
        return int(sum(len(r.q) for r in self.recordings))

    def out_of_range_total(self) -> dict:
        tot: dict = {}
        for r in self.recordings:
            for j, n in r.out_of_range.items():
                tot[j] = tot.get(j, 0) + n
        return {j: tot[j] for j in JOINT_NAMES if tot.get(j)}

    def to_dict(self) -> dict:
        return {"source": self.source, "layout": self.layout, "out": self.out, "frames": self.frames,
                "rate_hz": self.rate_hz, "rate_assumed": self.rate_assumed,
                "recordings": [{"name": r.name, "labels": r.labels, "frames": int(len(r.q)), "dropped_frames": r.dropped}
                               for r in self.recordings],
                "filled_joints": self.filled, "out_of_range_frames": self.out_of_range_total(), "notes": self.notes}

    def report(self) -> str:
        rows = [f"imported {self.frames} frames in {len(self.recordings)} recording(s) from {self.source} "
                f"(layout {self.layout}, {self.rate_hz:g} Hz{' assumed' if self.rate_assumed else ''})"]
        dropped = sum(r.dropped for r in self.recordings)
        if dropped:
            rows.append(f"  {dropped} frames with a missing (NaN) value in a used column were left out")
        if self.filled:
            rows.append("  joints not measured by the source (flagged; fits treat them as unmeasured):")
            for j, why in self.filled.items():
                rows.append(f"    {j}: {why}")
        oor = self.out_of_range_total()
        if oor:
            rows.append(f"  frames outside the active Table III range, per joint (of {self.frames}): "
                        + ", ".join(f"{j} {n}" for j, n in oor.items()))
        for n in self.notes:
            rows.append(f"  note: {n}")
        return "\n".join(rows)


# --- readers: one per format --------------------------------------------------------------

def _is_number(text: str) -> bool:
    try:
        float(text)
        return True
    except ValueError:
        return False


def _read_text_table(path: Path, layout: Layout) -> list[Cell]:
    raw = path.read_bytes()
    if raw.startswith(b"\xef\xbb\xbf"):
        raw = raw[3:]  # a UTF-8 byte-order mark from spreadsheet exports
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        line = raw[: e.start].count(b"\n") + 1
        raise RecordingError(f"{path}:{line}: not UTF-8 text") from None
    lines = text.splitlines()
    if not lines or not lines[0].strip():
        raise RecordingError(f"{path}:1: empty file")
    first = lines[0]
    delim = "\t" if path.suffix.lower() == ".tsv" or ("\t" in first and "," not in first) else \
        (";" if ";" in first and "," not in first else ",")
    rows = list(csv.reader(lines, delimiter=delim))
    head = [h.strip() for h in rows[0]]
    if all(_is_number(h) for h in head if h):
        header, body, start = tuple(layout.columns), rows, 1
        if not header:
            raise RecordingError(f"{path}:1: no header, and layout {layout.name!r} lists no column order")
    else:
        header, body, start = tuple(head), rows[1:], 2
    data = np.full((len(body), len(header)), np.nan)
    keep = np.ones(len(body), bool)
    for k, row in enumerate(body):
        if not any(c.strip() for c in row):
            keep[k] = False
            continue
        if len(row) != len(header):
            raise RecordingError(f"{path}:{start + k}: expected {len(header)} values, got {len(row)}")
        for c, cell in enumerate(row):
            cell = cell.strip()
            if cell == "" or cell.lower() in ("nan", "na"):
                continue
            try:
                data[k, c] = float(cell)
            except ValueError:
                raise RecordingError(f"{path}:{start + k}: {header[c]!r} is not a number ({cell[:20]!r})") from None
    return [Cell(data[keep], header, {}, str(path))]


def _numeric(a, where: str) -> np.ndarray:
    a = np.asarray(a)
    if a.dtype == object or not (np.issubdtype(a.dtype, np.number) or a.dtype == bool):
        raise RecordingError(f"{where}: not a numeric array (dtype {a.dtype})")
    if np.iscomplexobj(a):
        raise RecordingError(f"{where}: complex values; joint angles are real")
    return np.asarray(a, float)


def _group_names(shape, groups, where) -> list[str]:
    """A name for every grouping axis: the ones given, then ``group2``, ``group3``...
    Names beyond the axes there are label a singleton axis (index 1)."""
    groups = list(groups or [])
    if not groups and len(shape):
        raise RecordingError(f"{where}: it has {len(shape)} grouping axis/axes (shape {tuple(shape)}); "
                             "name them with --groups, e.g. --groups subject")
    return groups + [f"group{k + 1}" for k in range(len(groups), len(shape))]


def _labels(names, key) -> dict:
    """Labels of one table; names beyond its index path label singleton axes (index 1)."""
    return {g: (key[i] if i < len(key) else 1) for i, g in enumerate(names)}


def _leaves(a: np.ndarray, where: str, squeeze: bool):
    """``(index path, where, table)`` of every non-empty leaf of a (possibly nested) cell
    array. The path holds the 1-based indices along the non-singleton axes of each level
    (``data{3}{2}`` and ``data{3,2}`` both give ``(3, 2)``)."""
    axes = [k for k, s in enumerate(a.shape) if s != 1] if squeeze else list(range(a.ndim))
    for idx in np.ndindex(*a.shape):
        item = a[idx]
        cw = f"{where}{{{','.join(str(i + 1) for i in idx)}}}"  # MATLAB's own 1-based index
        if item is None or np.size(item) == 0:
            continue
        key = tuple(idx[k] + 1 for k in axes)
        if isinstance(item, np.ndarray) and item.dtype == object:  # a cell of cells
            for sub, sub_where, table in _leaves(item, cw, True):
                yield key + sub, sub_where, table
        else:
            yield key, cw, item


def _table(item, n: int, layout: Layout, where: str) -> np.ndarray:
    t = _numeric(item, where)
    if t.ndim != 2:
        raise RecordingError(f"{where}: a cell must be a (frames, {n}) table, got shape {t.shape}")
    if t.shape[1] != n and t.shape[0] == n:
        t = t.T  # stored (columns, frames)
    if t.shape[1] != n:
        raise RecordingError(f"{where}: has {t.shape[1]} columns; layout {layout.name!r} needs {n}")
    return t


def _fits_layout(a, n: int) -> bool:
    """Whether a file variable could be a table (or tables) for a layout of ``n`` columns."""
    a = np.asarray(a) if not isinstance(a, np.ndarray) else a
    if a.dtype == object:
        return any(_fits_layout(item, n) for _, _, item in _leaves(a, "", True))
    if not (np.issubdtype(a.dtype, np.number) and a.ndim >= 2):
        return False
    return a.shape[1] == n or (a.ndim == 2 and a.shape[0] == n)


def _cells_from_array(a: np.ndarray, layout: Layout, groups, where: str) -> list[Cell]:
    """A numeric array ``(frames, columns, g1, ...)`` or a (nested) cell array of tables."""
    header = tuple(layout.columns)
    n = len(header)
    if a.dtype == object:  # a cell array: its non-singleton axes, level by level, are the groups
        leaves = list(_leaves(a, where, squeeze=True))
        if not leaves:
            raise RecordingError(f"{where}: every cell is empty")
        depth = max(len(k) for k, _, _ in leaves)
        sizes = tuple(max((k[i] for k, _, _ in leaves if len(k) > i), default=1) for i in range(depth))
        names = _group_names(sizes, groups, where)
        return [Cell(_table(item, n, layout, cw), header, _labels(names, key), cw) for key, cw, item in leaves]
    a = _numeric(a, where)
    if a.ndim < 2:
        raise RecordingError(f"{where}: expected a (frames, {n}, ...) array, got shape {a.shape}")
    if a.ndim == 2 and a.shape[1] != n and a.shape[0] == n:
        a = a.T
    if a.shape[1] != n:
        raise RecordingError(f"{where}: axis 1 has {a.shape[1]} columns; layout {layout.name!r} needs {n} "
                             f"(array shape {a.shape}: frames, columns, then grouping axes)")
    names = _group_names(a.shape[2:], groups, where)
    out = []
    for idx in np.ndindex(*a.shape[2:]):
        label = "[" + ",".join([":", ":"] + [str(i) for i in idx]) + "]"
        out.append(Cell(a[(slice(None), slice(None), *idx)], header, _labels(names, tuple(i + 1 for i in idx)),
                        f"{where}{label}"))
    return out


def _pick(names: list[str], variable, path, what="variable", fits=None) -> list[str]:
    """The variables to read: the one named, the only one, or every one whose shape fits
    the layout (``fits(name)``; several are imported side by side, labelled ``variable``)."""
    if variable is not None:
        if variable not in names:
            raise RecordingError(f"{path}: no {what} named {variable!r} (it has {', '.join(names) or 'none'})")
        return [variable]
    if len(names) == 1:
        return names
    usable = [v for v in names if fits is not None and fits(v)]
    if not usable:
        raise RecordingError(f"{path}: none of its {len(names)} {what}s ({', '.join(names)}) is a table of the "
                             "layout's columns; choose one with --variable")
    return usable


def _cells_of(values: dict, layout, groups, path) -> list[Cell]:
    """Cells of each chosen variable; with several, each cell also carries its variable."""
    out = []
    for var, value in values.items():
        cells = _cells_from_array(value, layout, groups, f"{path}:{var}")
        if len(values) > 1:
            for c in cells:
                c.labels = {"variable": var, **c.labels}
        out += cells
    return out


def _read_mat(path: Path, variable, layout, groups) -> list[Cell]:
    import scipy.io

    with open(path, "rb") as fh:
        head = fh.read(128)
    if b"MATLAB 7.3" in head or _is_hdf5(path):
        return _read_mat73(path, variable, layout, groups)
    try:
        d = scipy.io.loadmat(path, squeeze_me=False, struct_as_record=True)
    except NotImplementedError:  # v7.3: an HDF5 file
        return _read_mat73(path, variable, layout, groups)
    except (ValueError, TypeError, OSError) as e:
        raise RecordingError(f"{path}: not a MATLAB file scipy can read ({e})") from None
    names = [k for k in d if not k.startswith("__")]
    chosen = _pick(names, variable, path, fits=lambda v: _fits_layout(d[v], len(layout.columns)))
    return _cells_of({v: d[v] for v in chosen}, layout, groups, path)


def _is_hdf5(path) -> bool:
    try:
        import h5py
    except ImportError:  # pragma: no cover - h5py is a dependency
        return False
    return bool(h5py.is_hdf5(path))


def _read_mat73(path: Path, variable, layout, groups) -> list[Cell]:
    try:
        import h5py
    except ImportError:  # pragma: no cover - h5py is a dependency
        raise RecordingError(f"{path}: a MATLAB v7.3 (HDF5) file needs h5py") from None
    def load(ds):  # MATLAB stores column-major: reverse the axes
        return np.asarray(ds[()]).T

    def value(f, node):
        """A dataset as an array, or a cell array (object references) as nested object arrays."""
        if not isinstance(node, h5py.Dataset):
            return None  # a struct or group: not a table
        if node.attrs.get("MATLAB_empty", 0):
            return None
        if node.dtype == h5py.ref_dtype:
            refs = load(node)
            cells = np.empty(refs.shape, dtype=object)
            for idx in np.ndindex(*refs.shape):
                cells[idx] = value(f, f[refs[idx]])
            return cells
        return load(node)

    with h5py.File(path, "r") as f:
        names = [k for k in f.keys() if not k.startswith("#")]
        values = {}

        def get(v):
            if v not in values:
                values[v] = value(f, f[v])
            return values[v]

        chosen = _pick(names, variable, path, fits=lambda v: get(v) is not None and _fits_layout(get(v),
                                                                                                len(layout.columns)))
        for var in chosen:
            if get(var) is None:
                raise RecordingError(f"{path}:{var}: a MATLAB struct or empty value, not an array or cell array")
        values = {v: get(v) for v in chosen}
    return _cells_of(values, layout, groups, path)


def _read_numpy(path: Path, variable, layout, groups) -> list[Cell]:
    try:
        if path.suffix.lower() == ".npy":
            return _cells_from_array(np.load(path, allow_pickle=False), layout, groups, str(path))
        with np.load(path, allow_pickle=False) as z:
            chosen = _pick(list(z.files), variable, path, "array",
                           fits=lambda v: _fits_layout(z[v], len(layout.columns)))
            return _cells_of({v: z[v] for v in chosen}, layout, groups, path)
    except ValueError as e:  # object arrays need pickle, which is never used
        if isinstance(e, RecordingError):
            raise
        raise RecordingError(f"{path}: not a plain NumPy array file ({e})") from None


READERS = {".csv": "text", ".tsv": "text", ".txt": "text", ".npy": "numpy", ".npz": "numpy", ".mat": "mat"}


def read_cells(source, layout, variable=None, groups=None) -> list[Cell]:
    """The tables of ``source`` (by its suffix: .csv/.tsv/.txt, .npy/.npz, .mat)."""
    path = Path(source)
    layout = get_layout(layout)
    if not path.exists():
        raise RecordingError(f"{path}: no such file")
    if path.is_dir():
        raise RecordingError(f"{path}: is a directory, not a file of joint angles")
    kind = READERS.get(path.suffix.lower())
    if kind is None:
        raise RecordingError(f"{path}: unknown file type {path.suffix!r}; expected one of {', '.join(READERS)}")
    groups = [g.strip() for g in groups.split(",")] if isinstance(groups, str) else list(groups or [])
    if any(not g for g in groups):
        raise RecordingError(f"--groups must be names separated by commas, got {','.join(groups)!r}")
    if kind == "text":
        if groups:
            raise RecordingError(f"{path}: a text table has no grouping axes; --groups applies to arrays")
        return _read_text_table(path, layout)
    if kind == "numpy":
        return _read_numpy(path, variable, layout, groups)
    return _read_mat(path, variable, layout, groups)


# --- mapping and writing ------------------------------------------------------------------

def _cell_name(labels: dict, k: int) -> str:
    return "_".join(f"{g}-{v}" for g, v in labels.items()) if labels else f"recording-{k + 1}"


def read_angles(source, layout, variable=None, groups=None, unit: str | None = None) -> tuple[Layout, list[ImportedRecording], list[str]]:
    """Map every table of ``source`` to joint angles with ``layout``, without writing.

    Returns ``(layout, recordings, notes)``; each recording's ``q (N, 24)`` is radians.
    Frames with a missing value in a column the layout reads are left out (counted);
    frames outside the joint ranges are kept and counted per joint.
    """
    layout = get_layout(layout)
    if unit is not None:
        if unit not in UNITS:
            raise ValueError(f"unit must be 'deg' or 'rad', got {unit!r}")
        layout = Layout(layout.name, layout.columns, unit, layout.joints, layout.extra, layout.side, layout.notes)
    cells = read_cells(source, layout, variable, groups)
    limits = joint_limits("active")
    notes, out = [], []
    for k, cell in enumerate(cells):
        M, b, E, e = layout.matrix(cell.header)
        used = [cell.header.index(c) for c in layout.used_columns]
        vals = cell.data[:, used]
        ok = np.all(np.isfinite(vals), axis=1)
        if layout.unit == "rad" and looks_like_degrees(vals[ok]):
            raise RecordingError(f"{cell.where}: values up to {np.max(np.abs(vals[ok])):.3g} look like degrees, "
                                 f"but layout {layout.name!r} reads radians (use --unit deg)")
        if layout.unit == "deg" and ok.sum() > 10 and np.max(np.abs(vals[ok])) < np.pi:
            notes.append(f"{cell.where}: every value is below 3.14 although layout {layout.name!r} reads degrees; "
                         "if the file holds radians, use --unit rad")
        table = np.where(np.isfinite(cell.data), cell.data, 0.0)[ok]
        q = table @ M.T + b[None, :]
        extra = {n: table @ E[i] + e[i] for i, n in enumerate(layout.extra)}
        oor = limits.outside_counts(q)
        bp = {j: int(n) for j, n in zip(JOINT_NAMES, np.sum(np.abs(q) > np.pi, 0)) if n}
        if not ok.any():
            notes.append(f"{cell.where}: no frame has every column the layout reads; left out")
            continue
        out.append(ImportedRecording(_cell_name(cell.labels, k), dict(cell.labels), q, np.flatnonzero(ok), extra,
                                     int((~ok).sum()), oor, bp))
    if not out:
        raise RecordingError(f"{source}: no frame could be imported")
    return layout, out, notes


def _check_rate(rate_hz):
    if rate_hz is None:
        return DEFAULT_RATE_HZ, True
    rate = float(rate_hz)
    if not np.isfinite(rate) or rate <= 0:
        raise ValueError(f"--rate-hz must be a positive number of frames per second, got {rate_hz!r}")
    return rate, False


def import_angles(source, out_dir, layout, variable=None, groups=None, rate_hz: float | None = None,
                  unit: str | None = None, force: bool = False, grasp: str | None = None) -> ImportSummary:
    """Import another tool's joint-angle file as a jaxhand session directory.

    ``out_dir`` becomes a session: one recording per table (group cell), named by its
    labels (``subject-3``, ``subject-3_object-2``), with the labels, the layout, the
    flagged joints and the out-of-range counts in each ``meta.json``. The session is
    built beside ``out_dir`` and renamed into place, so a stopped import leaves nothing
    half-written; an existing non-empty ``out_dir`` is refused unless ``force`` (and then
    only replaced if it is a jaxhand session).
    """
    rate, assumed = _check_rate(rate_hz)
    layout, recs, notes = read_angles(source, layout, variable, groups, unit)
    if assumed:
        notes.append(f"no --rate-hz given: time_s assumes {DEFAULT_RATE_HZ:g} Hz")
    out = Path(out_dir)
    if out.exists():
        if not out.is_dir():
            raise RecordingError(f"{out}: exists and is not a directory")
        if any(out.iterdir()):
            if not force:
                raise RecordingError(f"{out}: exists and is not empty (use --force to replace a jaxhand session)")
            if not (out / "session.json").exists():
                raise RecordingError(f"{out}: not a jaxhand session (no session.json); refusing to replace it")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".part", dir=out.parent))
    summary = ImportSummary(str(source), layout.name, str(out), recs, layout.filled, rate, assumed, notes)
    try:
        for r in recs:
            meta = {"source": str(Path(source).resolve()), "layout": layout.to_dict(), "labels": r.labels,
                    "rate_hz": rate, "rate_assumed": assumed, "side": layout.side, "filled_joints": layout.filled,
                    "out_of_range_frames": r.out_of_range, "beyond_pi_frames": r.beyond_pi,
                    "dropped_frames": r.dropped, "variable": variable}
            if grasp:
                meta["grasp"] = grasp
            write_recording(tmp / r.name, Recording(r.frame / rate, r.q, None, None, meta, None,
                                                    {"frame": r.frame}, extra=r.extra or None))
        with atomic_output(tmp / "session.json") as fh:
            json.dump({"format": SESSION_FORMAT, "version": 1, **summary.to_dict()}, fh, indent=2)
        os.chmod(tmp, 0o777 & ~_umask())
        if out.exists():
            old = out.with_name(f".{out.name}.replaced")
            os.replace(out, old)
            os.replace(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return summary
