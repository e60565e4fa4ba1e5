"""Build the native kernels (float32: fingertip poses, closed-form IK, the solvers; float64:
the solvers): run by ``setup.py`` when jaxhand is installed, never at run time (it
imports neither jax nor jaxhand).

``fingertip_poses.cc`` is compiled twice per instruction set (on x86-64: generic SSE2,
avx2 with FMA, avx512f), its float32 kernels and (``JAXHAND_F64``) the float64 solvers
(solve_ik's LM and seeds, the keypoint and marker fits), and once as the XLA FFI
handler, which picks the widest variant the running CPU supports; the objects are
linked into one shared library. The build record (a JSON file beside the library) says
whether it was built, with what, and if not, why; ``jaxhand._native_kernel`` reads it to
say which path the kernel's calls take.

Environment: ``CXX`` names the compiler (else the first of c++, g++, clang++ on PATH).
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

SOURCE = Path(__file__).with_name("fingertip_poses.cc")
FLAGS = ("-O3", "-std=c++17", "-fPIC", "-w")
# name -> extra flags; x86-64 builds carry all three and choose at run time
X86_VARIANTS = {"generic": (), "avx2": ("-mavx2", "-mfma"), "avx512f": ("-mavx512f", "-mavx2", "-mfma")}


class BuildError(RuntimeError):
    """The kernel could not be built; the message says why, in one line."""


def find_compiler(environ=os.environ) -> str:
    """The C++ compiler to use: ``CXX``, else the first of c++, g++, clang++ on PATH."""
    cxx = environ.get("CXX")
    if cxx:
        found = shutil.which(cxx) or (cxx if os.path.isfile(cxx) else None)
        if found is None:
            raise BuildError(f"no C++ compiler: CXX={cxx!r} is not a program")
        return found
    for name in ("c++", "g++", "clang++"):
        found = shutil.which(name)
        if found:
            return found
    raise BuildError("no C++ compiler found (install g++ or set CXX)")


def _variants() -> dict[str, tuple[str, ...]]:
    if platform.machine().lower() in ("x86_64", "amd64"):
        return X86_VARIANTS
    return {"generic": ()}


def _first_error(stderr: str, returncode: int) -> str:
    lines = stderr.strip().splitlines()
    return next((x for x in lines if "error" in x), lines[-1] if lines else f"exit status {returncode}")


def build(out: Path, include_dir: Path, compiler: str | None = None) -> dict:
    """Compile the kernel into ``out`` (written whole or not at all) and return its build
    record. Raises ``BuildError`` with the reason when it cannot be built."""
    out = Path(out)
    t0 = time.perf_counter()
    compiler = compiler or find_compiler()
    if not (Path(include_dir) / "xla" / "ffi" / "api" / "ffi.h").is_file():
        raise BuildError(f"the XLA FFI headers are not in {include_dir} (is jaxlib installed?)")
    variants = _variants()
    defines = ["-DJAXHAND_X86_VARIANTS"] if len(variants) > 1 else []
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="jaxhand-kernel-") as tmp:
        jobs = {}  # the objects compile in parallel: the handler (the FFI headers) dominates
        # each variant twice: its float32 kernels, and the solvers in float64, unfused
        # (fused multiply-adds rounded the float64 poses seed away from XLA's: 9e-9 rad of the fixtures' 1e-8)
        f64 = ["-DJAXHAND_F64", "-ffp-contract=off"]
        roles = [(f"{name}{suffix}", flags, [f"-DJAXHAND_VARIANT={name}", *extra])
                 for name, flags in variants.items() for suffix, extra in (("", []), ("_f64", f64))]
        for name, flags, role in [*roles, ("handler", (), ["-I", str(include_dir), *defines])]:
            obj = Path(tmp) / f"{name}.o"
            cmd = [compiler, *FLAGS, *flags, *role, "-c", str(SOURCE), "-o", str(obj)]
            try:
                jobs[obj] = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
            except OSError as e:
                raise BuildError(f"{compiler} could not be run: {e}") from None
        failed = None
        for obj, job in jobs.items():
            _, err = job.communicate(timeout=600)
            if job.returncode != 0 and failed is None:
                failed = f"{compiler} failed on {obj.stem}: {_first_error(err, job.returncode)}"
        if failed:
            raise BuildError(failed)
        partial = Path(tmp) / out.name
        link = subprocess.run([compiler, "-shared", "-o", str(partial), *map(str, jobs)],
                              capture_output=True, text=True, timeout=600)
        if link.returncode != 0:
            raise BuildError(f"{compiler} failed to link: {_first_error(link.stderr, link.returncode)}")
        # a rename within the target folder: no process ever sees half a library
        staged = out.with_name(out.name + ".part")
        shutil.copyfile(partial, staged)
        os.replace(staged, out)
    version = subprocess.run([compiler, "--version"], capture_output=True, text=True, timeout=60).stdout
    return {"built": True, "compiler": compiler, "compiler_version": (version.splitlines() or [""])[0],
            "variants": list(variants), "seconds": round(time.perf_counter() - t0, 2)}


def record_path(library: Path) -> Path:
    """The build record beside the library (the same name with ``.json``)."""
    library = Path(library)
    return library.with_name(library.name.split(".", 1)[0] + ".json")


def write_record(path: Path, record: dict) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    staged = path.with_name(path.name + ".part")
    staged.write_text(json.dumps(record, indent=1) + "\n")
    os.replace(staged, path)
