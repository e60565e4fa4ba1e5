"""The native float32 fingertip-poses kernel: built at first use, cached, registered with XLA.

``jaxhand/_native/fingertip_poses.cc`` is the closed form of ``_fk.py`` written on SIMD
vector types, as an XLA FFI custom call on CPU (why: docs/benchmarks.md). The first
float32 ``fingertip_poses`` call on a machine compiles it with the machine's C++ compiler
(about 5 s, once) into a cache keyed on the source, compiler, jaxlib and CPU; later
processes load it in milliseconds. Where there is no compiler, or the build fails,
jaxhand uses the XLA closed form (same results to float32 rounding, slower) and
``native_kernel_status()`` says why.

Environment: ``JAXHAND_NATIVE=0`` turns the kernel off; ``CXX`` names the compiler;
``JAXHAND_CACHE_DIR`` (default ``$XDG_CACHE_HOME/jaxhand`` or ``~/.cache/jaxhand``) is where
the built library goes.
"""

from __future__ import annotations

import ctypes
import dataclasses
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import threading
import time
from pathlib import Path

import jax

SOURCE = Path(__file__).parent / "_native" / "fingertip_poses.cc"
TARGET = "jaxhand_fingertip_poses_f32"
_SYMBOL = "JaxhandFingertipPosesF32"
_FLAGS = ("-O3", "-std=c++17", "-shared", "-fPIC", "-w")


@dataclasses.dataclass(frozen=True)
class NativeKernelStatus:
    """Whether float32 ``fingertip_poses`` runs the native kernel on CPU, and why (not).

    ``library``: the shared library's path; ``build_seconds``: the compile time in this
    process (0 when it came from the cache).
    """

    available: bool
    reason: str
    library: str | None = None
    build_seconds: float = 0.0


_lock = threading.Lock()
_status: NativeKernelStatus | None = None


def cache_dir() -> Path:
    if os.environ.get("JAXHAND_CACHE_DIR"):
        return Path(os.environ["JAXHAND_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "jaxhand"


def _compiler() -> str | None:
    cxx = os.environ.get("CXX")
    if cxx:
        return shutil.which(cxx) or (cxx if os.path.isfile(cxx) else None)
    for name in ("c++", "g++", "clang++"):
        found = shutil.which(name)
        if found:
            return found
    return None


def _cpu_signature() -> str:
    """What a ``-march=native`` build depends on: the instruction-set flags of this CPU."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                return line
    except OSError:
        pass
    return platform.processor()


def _library_path(compiler: str, compiler_version: str) -> Path:
    import jaxlib

    h = hashlib.sha256()
    for part in (SOURCE.read_bytes(), compiler.encode(), compiler_version.encode(), jaxlib.__version__.encode(),
                 " ".join(_FLAGS).encode(), platform.machine().encode(), _cpu_signature().encode()):
        h.update(part)
        h.update(b"\0")
    return cache_dir() / f"fingertip_poses-{h.hexdigest()[:20]}.so"


def _compile(compiler: str, out: Path) -> None:
    """Compile into a temporary file next to ``out`` and rename it (atomic, so parallel
    processes never load a half-written library)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=out.stem, suffix=".so.tmp", dir=out.parent)
    os.close(fd)
    base = [compiler, *_FLAGS, "-I", jax.ffi.include_dir(), str(SOURCE), "-o", tmp]
    try:
        errors = []
        for extra in (["-march=native"], []):  # not every compiler knows -march=native
            r = subprocess.run(base[:1] + extra + base[1:], capture_output=True, text=True, timeout=600)
            if r.returncode == 0:
                os.replace(tmp, out)
                return
            lines = r.stderr.strip().splitlines()
            errors.append(next((x for x in lines if "error" in x), lines[-1] if lines else f"exit {r.returncode}"))
        raise RuntimeError(f"{compiler} failed: {errors[-1]}")
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _timed_compile(compiler: str, out: Path) -> float:
    t0 = time.perf_counter()
    _compile(compiler, out)
    return time.perf_counter() - t0


def _load() -> NativeKernelStatus:
    if os.environ.get("JAXHAND_NATIVE", "1").strip().lower() in ("0", "false", "no", "off"):
        return NativeKernelStatus(False, "turned off by JAXHAND_NATIVE")
    if not SOURCE.is_file():
        return NativeKernelStatus(False, f"kernel source missing ({SOURCE})")
    compiler = _compiler()
    if compiler is None:
        return NativeKernelStatus(False, "no C++ compiler found (install g++ or set CXX)")
    try:
        version = subprocess.run([compiler, "--version"], capture_output=True, text=True, timeout=60).stdout
        lib_path = _library_path(compiler, version.splitlines()[0] if version else "")
        seconds = None  # the build time, where this process built it
        if not lib_path.is_file():
            seconds = _timed_compile(compiler, lib_path)
        try:
            lib = ctypes.CDLL(str(lib_path))
        except OSError:
            if seconds is not None:
                raise
            lib_path.unlink(missing_ok=True)  # a damaged cache entry: build it again, once
            seconds = _timed_compile(compiler, lib_path)
            lib = ctypes.CDLL(str(lib_path))
        jax.ffi.register_ffi_target(TARGET, jax.ffi.pycapsule(getattr(lib, _SYMBOL)), platform="cpu")
    except Exception as e:  # any failure leaves jaxhand on its XLA path, with the reason kept
        return NativeKernelStatus(False, f"build or load failed: {type(e).__name__}: {e}")
    if seconds is None:
        return NativeKernelStatus(True, "loaded from the cache", str(lib_path))
    return NativeKernelStatus(True, f"built with {compiler} in {seconds:.1f} s", str(lib_path), seconds)


def native_kernel_status() -> NativeKernelStatus:
    """Build or load the native kernel (once per process) and say whether it is in use."""
    global _status
    with _lock:
        if _status is None:
            _status = _load()
        return _status


def available() -> bool:
    return native_kernel_status().available
