"""The native kernels (float32: fingertip poses, joint frames, keypoints and markers,
fingertip errors, closed-form IK, ``solve_ik``'s LM, the keypoint and marker solvers;
float64: the solvers): built when jaxhand is installed, loaded and registered with XLA at
the first call that uses one on a CPU backend.

``jaxhand/_native/fingertip_poses.cc`` is the closed form of ``_fk.py`` (fingertip poses,
every joint frame, the points of ``_markers._layout_points``, the fingertip distances of
``_error.py``), that of
``_ik_analytic.py``, ``solve_ik``'s seed for positions (``_ik_seed.py``) and its
block-Jacobi LM steps (``_lm.py`` on ``_ik_problems.py``'s problem), and
``solve_keypoints`` whole (``_native/solve_keypoints.inc``: ``_ik_points.py``'s seed,
arrow LM and per-frame result), written on SIMD vector types, as XLA FFI custom calls
on CPU (why: docs/benchmarks.md); ``solve_ik``'s seeds and LM, the analytic IK (as its
poses seed) and the keypoint and marker solvers also in float64 (the same source on
double lanes, unfused; the float64 XLA programs took 1-2 s to compile, the point
solvers' 7-10 s).
``setup.py`` compiles it at install (``jaxhand/_native/build.py``),
with one variant per instruction set that the library chooses between on the running CPU. Nothing is compiled at run time:
where the install could not build it (no compiler, a failed build, another jaxlib than
it was built against), jaxhand uses the XLA closed form (same results to float32
rounding, slower), warns once, and ``native_kernel_status()`` says why. Reinstalling
(``pip install -e .``) builds it again.

Environment: ``JAXHAND_NATIVE=0`` turns the kernel off; ``JAXHAND_NATIVE_VARIANT=generic``
(or ``avx2``) runs a narrower instruction set than the widest this CPU has (for
comparisons and tests).
"""

from __future__ import annotations

import ctypes
import dataclasses
import importlib.machinery
import json
import os
import threading
import warnings
from pathlib import Path

import jax
import numpy as np

NATIVE_DIR = Path(__file__).parent / "_native"
LIBRARY_STEM = "_fingertip_poses"
TARGET = "jaxhand_fingertip_poses_f32"
_SYMBOL = "JaxhandFingertipPosesF32"
# the same with the angles checked (a second result): the eager public calls' value checks
CHECKED_TARGET = "jaxhand_fingertip_poses_checked_f32"
_CHECKED_FK_SYMBOL = "JaxhandFingertipPosesCheckedF32"
# every joint frame (forward_kinematics, skeleton_points)
FRAMES_TARGET = "jaxhand_joint_frames_f32"
_FRAMES_SYMBOL = "JaxhandJointFramesF32"
# a layout's points (keypoints, marker_positions)
POINTS_TARGET = "jaxhand_layout_points_f32"
_POINTS_SYMBOL = "JaxhandLayoutPointsF32"
# their Jacobian in the angles (marker_jacobian), float32 and float64
POINTS_JACOBIAN_TARGET = "jaxhand_layout_jacobian_f32"
_POINTS_JACOBIAN_SYMBOL = "JaxhandLayoutJacobianF32"
POINTS_JACOBIAN_F64_TARGET = "jaxhand_layout_jacobian_f64"
_POINTS_JACOBIAN_F64_SYMBOL = "JaxhandLayoutJacobianF64"
# fingertip distances between two postures (fingertip_error, reconstruct)
TIP_ERRORS_TARGET = "jaxhand_tip_errors_f32"
_TIP_ERRORS_SYMBOL = "JaxhandTipErrorsF32"
ANALYTIC_TARGET = "jaxhand_analytic_ik_f32"
_ANALYTIC_SYMBOL = "JaxhandAnalyticIKF32"
_ANALYTIC_CHECKED_SYMBOL = "JaxhandAnalyticIK"
LM_TARGET = "jaxhand_lm_f32"
_LM_SYMBOL = "JaxhandLMF32"
SEED_POSITIONS_TARGET = "jaxhand_seed_positions_f32"
_SEED_POSITIONS_SYMBOL = "JaxhandSeedPositionsF32"
# the same two, the analytic IK and the keypoint and marker solvers in float64 (the kernel's double build)
ANALYTIC_F64_TARGET = "jaxhand_analytic_ik_f64"
_ANALYTIC_F64_SYMBOL = "JaxhandAnalyticIKF64"
KEYPOINTS_F64_TARGET = "jaxhand_keypoints_f64"
_KEYPOINTS_F64_SYMBOL = "JaxhandKeypointsF64"
MARKERS_F64_TARGET = "jaxhand_markers_f64"
_MARKERS_F64_SYMBOL = "JaxhandMarkersF64"
LM_F64_TARGET = "jaxhand_lm_f64"
_LM_F64_SYMBOL = "JaxhandLMF64"
SEED_POSITIONS_F64_TARGET = "jaxhand_seed_positions_f64"
_SEED_POSITIONS_F64_SYMBOL = "JaxhandSeedPositionsF64"
KEYPOINTS_TARGET = "jaxhand_keypoints_f32"
_KEYPOINTS_SYMBOL = "JaxhandKeypointsF32"
MARKERS_TARGET = "jaxhand_markers_f32"
_MARKERS_SYMBOL = "JaxhandMarkersF32"
_F64_TARGETS = {LM_TARGET: LM_F64_TARGET, SEED_POSITIONS_TARGET: SEED_POSITIONS_F64_TARGET,
                ANALYTIC_TARGET: ANALYTIC_F64_TARGET, KEYPOINTS_TARGET: KEYPOINTS_F64_TARGET,
                MARKERS_TARGET: MARKERS_F64_TARGET, POINTS_JACOBIAN_TARGET: POINTS_JACOBIAN_F64_TARGET}


def target_for(target: str, dtype) -> str:
    """The FFI target of float32 kernel ``target`` for arrays of ``dtype``: its float64
    build's twin for float64, else ``target`` itself."""
    return _F64_TARGETS[target] if dtype == np.float64 else target


# the marker kernel's sizes (kMaxMarkers, kMaxFingerMarkers): a larger set runs the XLA path
MAX_MARKERS = 32
MAX_FINGER_MARKERS = 8
# coupling rows the LM kernel takes (kMaxCouplingRows): a larger table runs the XLA path
LM_MAX_COUPLING_ROWS = 64
_VARIANT_SYMBOL = "JaxhandFingertipPosesVariant"
_CHECKED_SYMBOL = "JaxhandPosesChecked"


@dataclasses.dataclass(frozen=True)
class NativeKernelStatus:
    """Whether float32 ``fingertip_poses`` runs the native kernel on CPU, and why (not).

    ``library``: the shared library's path; ``variant``: the instruction set it runs on
    this CPU (``"avx512f"``, ``"avx2"`` or ``"generic"``).
    """

    available: bool
    reason: str
    library: str | None = None
    variant: str | None = None


_lock = threading.Lock()
_status: NativeKernelStatus | None = None
_library: ctypes.CDLL | None = None  # the loaded kernel, when available


def library_path() -> Path:
    """Where the install put the kernel (the extension-module name setuptools gives it)."""
    return NATIVE_DIR / (LIBRARY_STEM + importlib.machinery.EXTENSION_SUFFIXES[0])


def _record(library: Path) -> dict | None:
    path = library.with_name(LIBRARY_STEM + ".json")
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _load(library: Path) -> NativeKernelStatus:
    if os.environ.get("JAXHAND_NATIVE", "1").strip().lower() in ("0", "false", "no", "off"):
        return NativeKernelStatus(False, "turned off by JAXHAND_NATIVE")
    backend = jax.default_backend()
    if backend != "cpu":  # the kernel is CPU-only: never registered beside another default backend
        return NativeKernelStatus(False, f"the default backend is {backend}; the kernel is for CPU only")
    record = _record(library)
    if record is None:
        return NativeKernelStatus(False, "no build record: jaxhand was not installed with its build step "
                                         "(pip install -e . builds the kernel)")
    if not record.get("built"):
        return NativeKernelStatus(False, f"not built at install: {record.get('reason', 'no reason recorded')}")
    import jaxlib

    if record.get("jaxlib") != jaxlib.__version__:
        return NativeKernelStatus(False, f"built against jaxlib {record.get('jaxlib')}, running jaxlib "
                                         f"{jaxlib.__version__}: reinstall jaxhand to rebuild it")
    try:
        lib = ctypes.CDLL(str(library))
        variant_of = getattr(lib, _VARIANT_SYMBOL)
        variant_of.restype = ctypes.c_char_p
        variant = variant_of().decode()
        # the FFI targets' handlers, and the plain C entry points (poses_checked, analytic_ik_native)
        handlers = {TARGET: _SYMBOL, CHECKED_TARGET: _CHECKED_FK_SYMBOL, FRAMES_TARGET: _FRAMES_SYMBOL,
                    POINTS_TARGET: _POINTS_SYMBOL, POINTS_JACOBIAN_TARGET: _POINTS_JACOBIAN_SYMBOL,
                    TIP_ERRORS_TARGET: _TIP_ERRORS_SYMBOL,
                    ANALYTIC_TARGET: _ANALYTIC_SYMBOL, LM_TARGET: _LM_SYMBOL,
                    SEED_POSITIONS_TARGET: _SEED_POSITIONS_SYMBOL, KEYPOINTS_TARGET: _KEYPOINTS_SYMBOL,
                    MARKERS_TARGET: _MARKERS_SYMBOL, LM_F64_TARGET: _LM_F64_SYMBOL,
                    SEED_POSITIONS_F64_TARGET: _SEED_POSITIONS_F64_SYMBOL, ANALYTIC_F64_TARGET: _ANALYTIC_F64_SYMBOL,
                    KEYPOINTS_F64_TARGET: _KEYPOINTS_F64_SYMBOL, MARKERS_F64_TARGET: _MARKERS_F64_SYMBOL,
                    POINTS_JACOBIAN_F64_TARGET: _POINTS_JACOBIAN_F64_SYMBOL}
        missing = [name for name in (*handlers.values(), _CHECKED_SYMBOL, _ANALYTIC_CHECKED_SYMBOL)
                   if not hasattr(lib, name)]
        if missing:  # e.g. an editable install whose source moved on since it was built
            return NativeKernelStatus(False, f"the library predates this jaxhand (it lacks {', '.join(missing)}): "
                                             "reinstall jaxhand to rebuild it")
        for target, name in handlers.items():
            jax.ffi.register_ffi_target(target, jax.ffi.pycapsule(getattr(lib, name)), platform="cpu")
        global _library
        _library = lib
    except (OSError, AttributeError) as e:  # a damaged or foreign file: the XLA path, with the reason
        return NativeKernelStatus(False, f"load failed: {type(e).__name__}: {e}")
    built = f"built at install with {record.get('compiler_version') or record.get('compiler')}"
    return NativeKernelStatus(True, f"{built}; {variant} code on this CPU", str(library), variant)


def native_kernel_status() -> NativeKernelStatus:
    """Load the native kernel (once per process) and say whether it is in use.

    When it is not (other than turned off or another backend), this warns once.
    """
    global _status
    with _lock:
        if _status is None:
            _status = _load(library_path())
            quiet = _status.reason.startswith(("turned off", "the default backend"))
            if not _status.available and not quiet:
                warnings.warn(f"jaxhand: float32 fingertip poses use the XLA path (slower; the joint frames, "
                              f"keypoints, fingertip errors, analytic_ik, solve_ik and the keypoint and marker "
                              f"solvers too): {_status.reason}",
                              RuntimeWarning, stacklevel=2)
        return _status


def available() -> bool:
    return native_kernel_status().available


def on_cpu(kernel, other, *args):
    """``kernel(*args)`` where the program runs on a CPU, ``other(*args)`` on other
    platforms (the kernel is registered for CPU only). In a process whose only backend is
    the CPU (the usual case) ``other`` is not traced at all: ``lax.platform_dependent``
    traces every branch, and tracing the XLA LM steps took a first ``solve_ik`` 4.5 s."""
    if cpu_only():
        return kernel(*args)
    return jax.lax.platform_dependent(*args, cpu=kernel, default=other)


def cpu_only() -> bool:
    """Whether this process's only backend is the CPU (then every program runs there)."""
    import jax.extend.backend

    return set(jax.extend.backend.backends()) <= {"cpu"}


def batched_kernel(kernel, fallback, per_row: slice, any_lead: bool = False):
    """``kernel`` (one FFI call, its arguments ``per_row`` carrying the batch on their
    first axis, the others shared by the batch) with a batching rule: a ``vmap`` over
    those rows alone folds the mapped axis into the kernel's batch (one call over
    ``axis_size * n`` rows); one over any shared argument maps ``fallback`` (the XLA
    program of the same arguments and outputs). ``any_lead``: a kernel whose rows may
    have any leading shape, its outputs' following it (the closed forms'): the mapped
    axis is left in front, so that rows of one element (``(24,)``) fold too."""
    import jax.numpy as jnp

    call = jax.custom_batching.custom_vmap(kernel)

    @call.def_vmap
    def _call_vmap(axis_size, in_batched, *args):
        if any(in_batched[:per_row.start] + in_batched[per_row.stop:]):
            out = jax.vmap(fallback, in_axes=tuple(0 if b else None for b in in_batched))(*args)
        else:
            args = list(args)
            for k in range(per_row.start, per_row.stop):  # the mapped axis in front of the rows
                x = args[k] if in_batched[k] else jnp.broadcast_to(args[k], (axis_size,) + args[k].shape)
                args[k] = x if any_lead else x.reshape((x.shape[0] * x.shape[1],) + x.shape[2:])  # (a row may be empty)
            out = call(*args)
            if not any_lead:
                out = jax.tree.map(lambda x: x.reshape((axis_size, -1) + x.shape[1:]), out)
        return out, jax.tree.map(lambda _: True, out)

    return call


def with_rules(kernel, fallback, per_row: slice, any_lead: bool = False):
    """``batched_kernel(kernel, fallback, per_row, any_lead)`` with derivatives: the kernel
    gives the primal, ``fallback`` the tangents (forward mode; reverse mode transposes
    them), so gradients are those of the XLA program's formulas whichever path ran."""
    call = jax.custom_jvp(batched_kernel(kernel, fallback, per_row, any_lead))

    @call.defjvp
    def _call_jvp(primals, tangents):
        return call(*primals), jax.jvp(fallback, primals, tangents)[1]

    return call


class KernelGeometry(ctypes.Structure):
    """The kernel's ``JaxhandGeometry``: float32 link lengths, the top three rows of the
    five base transforms, and the side."""

    _fields_ = [("thumb", ctypes.c_float * 3), ("fingers", ctypes.c_float * 16), ("bases", ctypes.c_float * 60),
                ("left", ctypes.c_bool)]


def kernel_geometry(thumb_lengths, finger_lengths, bases, left: bool) -> KernelGeometry:
    """A ``KernelGeometry`` from ``(3,)``, ``(4, 4)`` and ``(5, 4, 4)`` arrays (metres)."""
    import numpy as np

    g = KernelGeometry()
    g.thumb[:] = np.asarray(thumb_lengths, np.float32).ravel().tolist()
    g.fingers[:] = np.asarray(finger_lengths, np.float32).ravel().tolist()
    g.bases[:] = np.asarray(bases, np.float32)[:, :3, :].ravel().tolist()
    g.left = bool(left)
    return g


def poses_checked():
    """The kernel as a plain C function for callers outside XLA, ``f(q, out, n,
    geometry, limit) -> int``: ``n`` hands from float32 ``(n, 24)`` to ``(n, 5, 4, 4)``
    buffers (pointers), a ``KernelGeometry``, on the calling thread; it returns the flat
    index of the first angle that is NaN or beyond ``limit`` (then computes nothing), else
    -1; a negative ``limit`` checks nothing. None where the kernel is not in use (``native_kernel_status`` says why)."""
    if not available() or _library is None:
        return None
    fn = getattr(_library, _CHECKED_SYMBOL)  # present: _load checks every entry point
    fn.restype = ctypes.c_int64
    fn.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int64, ctypes.POINTER(KernelGeometry), ctypes.c_float]
    return fn


def analytic_ik_native():
    """The kernel's closed-form IK as a plain C function for callers outside XLA, ``f(tips,
    prior, q, valid, n, geometry)``: ``n`` hands from float32 ``(n, 5, 4, 4)`` poses and
    ``(n, 4)`` CMC priors to ``(n, 24)`` float32 and ``(n, 5)`` bool buffers (pointers), a
    ``KernelGeometry`` (its ``left`` the side), on the calling thread. None where the
    kernel is not in use."""
    if not available() or _library is None:
        return None
    fn = getattr(_library, _ANALYTIC_CHECKED_SYMBOL)  # present: _load checks every entry point
    fn.restype = None
    fn.argtypes = [ctypes.c_void_p] * 4 + [ctypes.c_int64, ctypes.POINTER(KernelGeometry)]
    return fn
