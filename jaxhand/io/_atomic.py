"""The one output policy of every writer: a file appears whole at its path, or not at all,
and nothing that is already there is destroyed by accident.

* ``check_output`` decides whether a path may be written: never a directory, a device,
  a pipe or a socket (``/dev/full`` stays a device); never one of the inputs; an existing
  file only with ``force``. A symlink is followed: its target is replaced and the link
  kept.
* ``atomic_output`` writes ``NAME.PID-RANDOM.part`` beside the target, fsyncs it, gives it
  the mode the umask asks for (or the mode of the file it replaces) and renames it into
  place; on any exception (Ctrl-C and SIGTERM in the CLI included) the part file is
  removed. Part files left by a writer that was killed (its PID no longer runs) are
  removed by the next write to the same target.
"""

from __future__ import annotations

import os
import stat
import tempfile
from collections.abc import Iterable
from contextlib import contextmanager
from pathlib import Path


class OutputError(ValueError):
    """An output path that must not be written; the message names it and why."""


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_parts(target: Path) -> list[Path]:
    """Remove ``target``'s part files whose writer is no longer running; returns them."""
    removed = []
    prefix = target.name + "."
    try:
        entries = list(target.parent.iterdir())
    except OSError:
        return removed
    for p in entries:
        if not (p.name.startswith(prefix) and p.name.endswith(".part")):
            continue
        pid_text = p.name[len(prefix):-len(".part")].split("-", 1)[0]
        if pid_text.isdigit() and int(pid_text) != os.getpid() and not _alive(int(pid_text)):
            try:
                p.unlink()
                removed.append(p)
            except OSError:
                pass
    return removed


def check_output(path, force: bool = False, inputs: Iterable = ()) -> Path:
    """The file an output at ``path`` will replace (a symlink's target), after the policy;
    ``OutputError`` naming the path otherwise."""
    path = Path(path)
    target = Path(os.path.realpath(path)) if path.is_symlink() else path
    if target.exists():
        st = target.stat()
        if stat.S_ISDIR(st.st_mode):
            raise OutputError(f"{path}: is a directory; give a file name")
        if not stat.S_ISREG(st.st_mode):
            raise OutputError(f"{path}: exists and is not a regular file (a device, pipe or socket); "
                              "refusing to replace it")
        for i in inputs:
            try:
                if i is not None and Path(i).exists() and os.path.samefile(i, target):
                    raise OutputError(f"{path}: is the input {i}; write the output elsewhere")
            except OSError:
                pass
        if not force:
            raise OutputError(f"{path}: exists (use --force to overwrite it)")
    parent = target.parent
    if parent.exists() and not parent.is_dir():
        raise OutputError(f"{path}: {parent} is not a directory")
    return target


@contextmanager
def atomic_output(path, mode: str = "w", newline: str | None = "", *, force: bool = True, inputs: Iterable = ()):
    """Open a part file beside ``path``'s target for writing; it replaces the target only
    if the block succeeds (see the module docstring). ``force=False`` refuses an existing
    file; the library's writers overwrite by default, the CLI asks for ``--force``."""
    path = Path(path)
    target = check_output(path, force=force, inputs=inputs)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(f"{path}: cannot create its folder ({e.strerror or e})") from None
    remove_stale_parts(target)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f"{target.name}.{os.getpid()}-", suffix=".part", dir=target.parent)
    except OSError as e:
        raise OutputError(f"{path}: cannot write in {target.parent} ({e.strerror or e})") from None
    os.close(fd)
    kwargs = {} if "b" in mode else {"newline": newline}
    try:
        with open(tmp, mode, **kwargs) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        keep = stat.S_IMODE(target.stat().st_mode) if target.exists() else 0o666 & ~_umask()
        os.chmod(tmp, keep)
        os.replace(tmp, target)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def save_figure(fig, path, **kwargs) -> Path:
    """``fig.savefig`` through ``atomic_output`` (format from the suffix, PNG without one)."""
    path = Path(path)
    fmt = path.suffix.lstrip(".").lower() or "png"
    with atomic_output(path, "wb") as fh:
        fig.savefig(fh, format=fmt, **kwargs)
    return path
