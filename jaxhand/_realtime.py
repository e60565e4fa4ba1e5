"""One hand at a time, in microseconds: ``RealTimeHand``.

A teleoperation or haptics loop runs at 100 Hz to 1 kHz and asks for one hand per
frame, from NumPy. Every public function pays its checks, its conversions and JAX's
dispatch on every call: on the project's 2-core machine 45-115 us for fingertip poses,
0.1 ms for ``analytic_ik`` and 0.5-0.6 ms for ``solve_ik`` at batch 1, most of it around
the compiled work (docs/benchmarks.md). ``RealTimeHand`` pays them once per hand:

* fingertip poses and positions, and ``analytic_ik`` (with the CMC prior 0), call the
  native kernel (``native_kernel_status``) as plain C functions on preallocated float32
  buffers, on the calling thread; where the kernel is not in use (or ``native=False``),
  ahead-of-time compiled XLA programs of the closed forms (the kernel's oracles);
* ``solve_ik`` is the public function traced once per input shape and compiled ahead of
  time (``jax.jit(...).lower(...).compile()``), so a call is the compiled program alone
  (around the native kernel's seed and LM steps, where it is in use), its inputs
  value-checked on the host, without re-checking the geometry or JAX's cache lookups
  (``solve_ik``'s program takes whether ``q0`` is the start as an argument: a loop's
  cold first frame and its warm-started rest run one program);
* ``solve_keypoints`` likewise (one frame of a camera tracker, warm-started from the last;
  float32 keypoints run the native kernel's seed, LM and result, where it is in use);
* ``project`` and ``expand`` (a reduced description) are its affine maps in NumPy (the
  same code as the public methods', run on NumPy arrays).

Inputs are NumPy (or anything ``numpy.asarray`` takes), float32, one hand ``(24,)`` or a
batch ``(n, 24)``; outputs are NumPy float32, fresh arrays. The value checks (NaN,
degrees) are the public functions' (``value_checks``), read on the host. Results agree
with the public functions in float32 (tests/test_realtime.py).
"""

from __future__ import annotations

import ctypes
import inspect
import threading

import jax
import numpy as np
from jaxtyping import ArrayLike, Real

from ._compile import jit
from ._fk import _poses_closed_form, side_sign
from ._geometry import HandGeometry, check_geometry
from ._ik_analytic import AnalyticIKResult
from ._ik_analytic import _closed_form as _ik_closed_form
from ._ik_points import KeypointSolution, _solve_keypoints
from ._ik_solve import IKResult, _solve_ik, solve_ik
from ._keypoints import N_KEYPOINTS
from ._keypoints import keypoints as keypoints_of
from ._names import N_JOINTS
from ._reduced import ReducedDescription, _expand_affine, _project_affine
from ._native_kernel import analytic_ik_native, kernel_geometry, native_kernel_status, poses_checked
from ._validate import check_angle_values, check_angles, check_positions, value_checks, value_checks_enabled

_DTYPE = np.float32
# solve_ik's options and their defaults (q0 is a call's argument)
_SOLVE_IK_DEFAULTS = {name: p.default for name, p in inspect.signature(solve_ik).parameters.items()
                      if p.kind is inspect.Parameter.KEYWORD_ONLY and name != "q0"}


class _OneHandBuffers:
    """One thread's float32 buffers for a single hand, with their addresses as ctypes
    arguments (reading ``ndarray.ctypes`` costs 2 us a call)."""

    def __init__(self):
        self.q = np.empty(N_JOINTS, _DTYPE)
        self.out = np.empty((5, 4, 4), _DTYPE)
        self.q_ptr = ctypes.c_void_p(self.q.ctypes.data)
        self.out_ptr = ctypes.c_void_p(self.out.ctypes.data)
        # analytic IK: poses in, a zero CMC prior, angles and flags out
        self.tips = np.empty((5, 4, 4), _DTYPE)
        self.prior = np.zeros(4, _DTYPE)
        self.angles = np.empty(N_JOINTS, _DTYPE)
        self.valid = np.empty(5, np.bool_)
        self.ik_ptrs = tuple(ctypes.c_void_p(a.ctypes.data) for a in (self.tips, self.prior, self.angles, self.valid))


def _description(d) -> ReducedDescription:
    if not isinstance(d, ReducedDescription):
        raise TypeError(f"description must be a ReducedDescription (jaxhand.reduced_description), got {type(d).__name__}")
    return d


def _hands(x, tail: tuple, name: str, what: str) -> np.ndarray:
    """``x`` as a float32 NumPy array of shape ``tail`` or ``(n, *tail)``."""
    a = np.asarray(x)
    if a.dtype.kind not in "fiu":
        raise TypeError(f"{name} must be real numbers, got dtype {a.dtype}")
    if a.shape[-len(tail):] != tail or a.ndim not in (len(tail), len(tail) + 1):
        shape = ", ".join(map(str, tail))
        raise ValueError(f"{name} must have shape ({shape}) or (n, {shape}) ({what}), got {a.shape}")
    return a.astype(_DTYPE, copy=False)


class RealTimeHand:
    """One hand, one frame at a time: fingertip poses in microseconds, and IK programs
    compiled once.

    Args:
        geometry: the hand.
        native: False to compute fingertip poses and ``analytic_ik`` with compiled XLA
            programs of their closed forms, and ``solve_ik``'s seed and steps and
            ``solve_keypoints`` in XLA, even where the native kernel is in use (for
            comparison).
        solve_ik_options: keyword arguments of ``solve_ik`` (``limits``, ``iterations``,
            ``prior``, ``couplings``...) fixed for this hand's IK calls.

    Attributes:
        path: ``"native"`` (the kernel, as a C call) or ``"xla"`` (a compiled XLA
            program): how fingertip poses are computed here, and
            ``native_kernel_status()`` says why.

    Each method takes one hand (``(24,)``, ``(5, 4, 4)``, ``(5, 3)``) or a batch of them
    (a leading axis) and returns NumPy float32 arrays of the same leading shape. IK
    programs are compiled at the first call of each input shape (a few seconds), or
    ahead of a loop by ``warm_up``. Inputs are value-checked on the host before a program
    runs (NumPy, the ``value_checks`` setting in force at the call; inside a program a
    check is a conditional that cost a one-hand ``solve_ik`` 140 us), with the public
    functions' messages. Thread-safe: each call writes its own buffers.
    """

    def __init__(self, geometry: HandGeometry, *, native: bool = True, **solve_ik_options):
        check_geometry(geometry)
        self.geometry = geometry
        unknown = sorted(set(solve_ik_options) - set(_SOLVE_IK_DEFAULTS) | {"q0"} & set(solve_ik_options))
        if unknown:
            raise TypeError(f"RealTimeHand: {unknown} are not options of solve_ik (q0 is solve_ik's call argument here)")
        self._ik_options = {**_SOLVE_IK_DEFAULTS, **solve_ik_options}
        # the options' checks here, once: the programs trace them with the targets (traced,
        # so solve_ik's eager checks of its other arguments do not run) and without value checks
        if self._ik_options["prior"] is not None:
            self._ik_options["prior"] = check_angles(self._ik_options["prior"], "prior", host=True)
        if self._ik_options["weights"] is not None and np.any(np.asarray(self._ik_options["weights"]) < 0):
            raise ValueError("weights must be >= 0")
        self._compiled: dict = {}
        self._lock = threading.Lock()
        self._local = threading.local()
        self._native = native
        self._kernel = poses_checked() if native and jax.default_backend() == "cpu" else None
        self._analytic_kernel = analytic_ik_native() if self._kernel is not None else None
        if self._kernel is not None:
            self._kernel_geometry = kernel_geometry(geometry.thumb_lengths, geometry.finger_lengths, geometry.bases,
                                                    geometry.side == "left")
            self._geometry_ref = ctypes.byref(self._kernel_geometry)
        self.path = "native" if self._kernel is not None else "xla"

    def __repr__(self) -> str:
        return f"RealTimeHand({self.geometry.side} hand, fingertip poses on the {self.path} path)"

    @staticmethod
    def status() -> str:
        """Why fingertip poses take the path they take (``native_kernel_status().reason``)."""
        return native_kernel_status().reason

    # --- compiled programs ----------------------------------------------------------

    def _program(self, name, fun, *shapes):
        """``fun`` traced and compiled for inputs of ``shapes`` (float32, or ``(shape,
        dtype)``), once per shape."""
        key = (name,) + shapes
        prog = self._compiled.get(key)
        if prog is None:
            with self._lock:
                prog = self._compiled.get(key)
                if prog is None:
                    specs = [jax.ShapeDtypeStruct(*s) if isinstance(s[0], tuple) else jax.ShapeDtypeStruct(s, _DTYPE)
                             for s in shapes]
                    prog = jit(fun).lower(*specs).compile()
                    self._compiled[key] = prog
        return prog

    def warm_up(self, batch: int | None = None, *, ik: bool = True, keypoints: bool = False) -> RealTimeHand:
        """Compile the programs for one hand (``batch`` None) or batches of ``batch``
        hands now, instead of at the first call in a loop: the IK programs (``ik``) and
        the keypoint solver's, cold and warm (``keypoints``: a fraction of a second more
        on the native kernel, about 10 s for XLA's programs). Returns ``self``."""
        lead = () if batch is None else (int(batch),)
        q = np.zeros(lead + (N_JOINTS,), _DTYPE)
        poses = self.fingertip_poses(q)
        if ik:
            self.analytic_ik(poses)
            self.solve_ik(poses[..., :3, 3])  # its one program serves warm starts too
        if keypoints:
            points = np.asarray(keypoints_of(self.geometry, q), _DTYPE)
            sol = self.solve_keypoints(points)
            self.solve_keypoints(points, q0=sol.q, wrist0=sol.wrist)
        return self

    # --- forward kinematics ---------------------------------------------------------

    def _closed_form_poses(self, q):
        """The XLA closed form in float32 (traced once per shape, by ``_program``)."""
        g = self.geometry.astype(_DTYPE)
        return _poses_closed_form(g.thumb_lengths, g.finger_lengths, g.bases, q, g.side)

    def _closed_form_ik(self, poses):
        """The XLA closed form of ``analytic_ik`` in float32, the CMC prior 0 (traced once
        per shape, by ``_program``): without the kernel, as ``_closed_form_poses``."""
        g = self.geometry.astype(_DTYPE)
        return _ik_closed_form(g.thumb_lengths, g.finger_lengths, g.bases, poses,
                               np.zeros(poses.shape[:-3] + (4,), _DTYPE), side_sign(g.side, _DTYPE))

    def fingertip_poses(self, q: Real[ArrayLike, "*#batch 24"]) -> np.ndarray:
        """``q (24,)`` or ``(n, 24)`` radians -> fingertip poses ``(5, 4, 4)`` or ``(n, 5,
        4, 4)`` in the wrist frame (metres), float32."""
        q = _hands(q, (N_JOINTS,), "q", "one angle per joint, radians")
        if self._kernel is None:
            check_angle_values(q)
            prog = self._program("poses", self._closed_form_poses, q.shape)
            return np.array(prog(q))
        limit = np.pi if value_checks_enabled() else -1.0  # negative: the kernel checks nothing
        if q.ndim == 1:  # one hand: this thread's buffers, their pointers made once
            bufs = self._buffers()
            np.copyto(bufs.q, q)
            bad = self._kernel(bufs.q_ptr, bufs.out_ptr, 1, self._geometry_ref, limit)
            out = bufs.out.copy()
        else:
            q = np.ascontiguousarray(q)
            out = np.empty(q.shape[:-1] + (5, 4, 4), _DTYPE)
            bad = self._kernel(q.ctypes.data, out.ctypes.data, q.shape[0], self._geometry_ref, limit)
        if bad >= 0:
            check_angle_values(q)  # raises the public functions' message
            raise ValueError(f"q[{np.unravel_index(bad, q.shape)}] is NaN or beyond pi")  # pragma: no cover
        return out

    def _buffers(self) -> _OneHandBuffers:
        bufs = getattr(self._local, "bufs", None)
        if bufs is None:
            bufs = self._local.bufs = _OneHandBuffers()
        return bufs

    def fingertip_positions(self, q: Real[ArrayLike, "*#batch 24"]) -> np.ndarray:
        """``q (24,)`` or ``(n, 24)`` -> fingertip positions ``(5, 3)`` or ``(n, 5, 3)``,
        metres, float32 (the poses' translations)."""
        return np.ascontiguousarray(self.fingertip_poses(q)[..., :3, 3])

    # --- reduced descriptions ------------------------------------------------------

    def project(self, q: Real[ArrayLike, "*#batch 24"], description: ReducedDescription) -> np.ndarray:
        """``description.project(q)`` (least squares) in NumPy float32: ``q (24,)`` or
        ``(n, 24)`` -> ``z (k,)`` or ``(n, k)``."""
        q = check_angle_values(_hands(q, (N_JOINTS,), "q", "one angle per joint, radians"))
        return _project_affine(_description(description), q, np)

    def expand(self, z: Real[ArrayLike, "*#batch k"], description: ReducedDescription) -> np.ndarray:
        """``description.expand(z)`` in NumPy float32: ``z (k,)`` or ``(n, k)`` -> ``q (24,)``
        or ``(n, 24)``."""
        desc = _description(description)
        return _expand_affine(desc, _hands(z, (desc.k,), "z", f"the {desc.k} angles of {desc.name}"), np)

    # --- inverse kinematics ---------------------------------------------------------

    def analytic_ik(self, tip_poses: Real[ArrayLike, "*#batch 5 4 4"]) -> AnalyticIKResult:
        """``analytic_ik`` of fingertip poses ``(5, 4, 4)`` or ``(n, 5, 4, 4)`` (the CMC prior
        0): the native kernel as a C call, or a program compiled once per shape; the
        result's fields as NumPy arrays."""
        poses = _hands(tip_poses, (5, 4, 4), "tip_poses", "five 4x4 fingertip poses")
        if self._analytic_kernel is None:
            prog = self._program("analytic_ik", self._closed_form_ik, poses.shape)
            return AnalyticIKResult(*(np.asarray(x) for x in prog(poses)))
        if poses.ndim == 3:
            bufs = self._buffers()
            np.copyto(bufs.tips, poses)
            self._analytic_kernel(*bufs.ik_ptrs, 1, self._geometry_ref)
            return AnalyticIKResult(bufs.angles.copy(), bufs.valid.copy())
        poses = np.ascontiguousarray(poses)
        n = poses.shape[0]
        prior = np.zeros((n, 4), _DTYPE)
        q, valid = np.empty((n, N_JOINTS), _DTYPE), np.empty((n, 5), np.bool_)
        self._analytic_kernel(poses.ctypes.data, prior.ctypes.data, q.ctypes.data, valid.ctypes.data, n,
                              self._geometry_ref)
        return AnalyticIKResult(q, valid)

    def solve_ik(self, targets: Real[ArrayLike, "*#batch 5 3"],
                 q0: Real[ArrayLike, "*#batch 24"] | None = None) -> IKResult:
        """``solve_ik`` of fingertip positions ``(5, 3)`` or ``(n, 5, 3)`` metres (NaN: a
        finger without a target), from ``q0`` (a warm start, e.g. the previous frame's
        answer) or the closed-form seed, with this hand's ``solve_ik_options``; compiled
        once per shape; the result's fields as NumPy arrays."""
        pos = _hands(targets, (5, 3), "targets", "five fingertip positions, metres")
        check_positions(pos, "targets")
        given = q0 is not None
        if given:
            q0 = _hands(q0, (N_JOINTS,), "q0", "one angle per joint, radians")
            check_angle_values(q0, "q0")
            if q0.shape[:-1] != pos.shape[:-2]:
                raise ValueError(f"q0 must have one posture per hand: {pos.shape[:-2] + (N_JOINTS,)}, got {q0.shape}")
        else:
            q0 = np.zeros(pos.shape[:-2] + (N_JOINTS,), _DTYPE)
        # one program for cold and warm calls: whether q0 is the start is traced
        prog = self._program("solve_ik", self._solve_ik_program, pos.shape, q0.shape, ((), np.bool_))
        return IKResult(*(np.asarray(x) for x in prog(pos, q0, np.asarray(given))))

    def _solve_ik_program(self, targets, q0, given):
        # the value checks ran on the host (NumPy: microseconds); in the program they are
        # conditionals that cost a one-hand call 140 us (measured)
        with value_checks(False):
            return _solve_ik(self.geometry, targets, given, **self._ik_options, q0=q0, native=self._native)

    # --- keypoints ------------------------------------------------------------------

    def solve_keypoints(self, points: Real[ArrayLike, "*#batch 21 3"], q0: Real[ArrayLike, "*#batch 24"] | None = None,
                        wrist0: Real[ArrayLike, "*#batch 4 4"] | None = None) -> KeypointSolution:
        """``solve_keypoints`` of the 21 keypoints ``(21, 3)`` or ``(n, 21, 3)`` metres (any
        frame; NaN: a missing point), from a warm start (``q0`` and ``wrist0``, both: e.g.
        the previous frame's solution) or the closed-form seed; compiled once per shape;
        the solution's fields as NumPy arrays. The default options of ``solve_keypoints``."""
        y = _hands(points, (N_KEYPOINTS, 3), "points", "the 21 keypoints, KEYPOINT_NAMES order, metres")
        if (q0 is None) != (wrist0 is None):
            raise ValueError("a warm start needs both q0 and wrist0")
        if q0 is None:
            prog = self._program("solve_keypoints", lambda p: _solve_keypoints(self.geometry, p, native=self._native),
                                 y.shape)
            return KeypointSolution(*(np.asarray(x) for x in prog(y)))
        q0 = check_angle_values(_hands(q0, (N_JOINTS,), "q0", "one angle per joint, radians"), "q0")
        wrist0 = _hands(wrist0, (4, 4), "wrist0", "the wrist frame's 4x4 pose")
        if q0.shape[:-1] != y.shape[:-2] or wrist0.shape[:-2] != y.shape[:-2]:
            raise ValueError(f"q0 and wrist0 must have one entry per frame: {y.shape[:-2]}, got {q0.shape[:-1]} "
                             f"and {wrist0.shape[:-2]}")
        prog = self._program("solve_keypoints_warm", self._warm_keypoints_program, y.shape, q0.shape, wrist0.shape)
        return KeypointSolution(*(np.asarray(x) for x in prog(y, q0, wrist0)))

    def _warm_keypoints_program(self, points, q0, wrist0):
        with value_checks(False):  # checked on the host, as solve_ik's
            return _solve_keypoints(self.geometry, points, q0=q0, wrist0=wrist0, native=self._native)
