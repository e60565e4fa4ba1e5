"""Forward kinematics of Tables I and II (standard DH, ``T = Rz(th) Tz(d) Tx(a) Rx(al)``).

``fingertip_poses`` is the hot path. It uses the structure of the chains instead of
multiplying 4x4 matrices:

* index..little: ``Rx(pi/2) Rz(th2) Rx(-pi/2) = Ry(-th2)``, and MCP flexion, PIP and DIP
  turn about parallel axes, so the tip pose is
  ``B Rz(th1) Tx(L4) Ry(-th2) P(th3; th3+th4; th3+th4+th5)``, ``P`` a planar 3-link chain;
* thumb: ``B Rz(th1) Rx(pi/2) P(th2; th2+th3; th2+th3+th4)``.

so each hand needs 24 sin/cos pairs and ~300 multiply-adds. A left hand is the chain
conjugated by the mirror ``S = diag(1, 1, -1)``: ``B S chain(q) S``.

In float32 on CPU the same closed form runs as a native kernel (``_native_kernel``,
``_native/fingertip_poses.cc``) when it could be built, for fingertip poses and for
fingertip positions: XLA's CPU back end writes the ``(..., 5, 4, 4)`` and ``(..., 5, 3)``
outputs through scalar interleaving loops (positions of 1e5 hands: 16 ms in XLA, 4 ms in
the kernel, on the project's 2-core machine). Its derivatives are those
of the XLA closed form (a custom JVP), so gradients do not depend on which ran.

``forward_kinematics`` returns every joint frame (plots, exports, the sensor calibration's
derivatives) from the same factors, composed from the wrist frame outwards
(``_finger_frames_in_wrist``: one small product per factor instead of the base applied to
each chain frame); the plain DH product lives in the tests, as their oracle. In float32
on CPU the native kernel writes them (the solvers' chain frames, ``finger_frames_lanes``,
through each base: 1.5 KB a hand, which XLA's program wrote at 0.3-0.7 M hands/s).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Real

from . import _native_kernel
from ._bucket import call_bucketed
from ._compile import jit
from ._geometry import HandGeometry, check_geometry
from ._names import N_JOINTS
from ._trig import sincos
from ._validate import any_traced, check_angle_values, check_angles, value_checks_enabled


def _effective_angles(q):
    """(..., 24) joint angles -> (..., 24) angles whose sin/cos the closed form needs."""
    return jnp.stack(_effective_columns([q[..., i] for i in range(N_JOINTS)]), axis=-1)


def _effective_columns(q):
    """A sequence of 24 joint-angle arrays -> the 24 effective angles, as a list."""
    out = _finger_effective(0, q[0:4])
    for k in range(4):
        o = 4 + 5 * k
        out += _finger_effective(k + 1, q[o:o + 5])
    return out


def _finger_effective(f, q):
    """One finger's joint angles (a sequence) -> the angles its chain takes sin/cos of:
    the planar joints as running sums (thumb: from its 2nd joint, others from the 3rd)."""
    if f == 0:
        return [q[0], q[1], q[1] + q[2], q[1] + q[2] + q[3]]
    a3 = q[2]
    a4 = a3 + q[3]
    return [q[0], q[1], a3, a4, a4 + q[4]]


def _planar_ends(L, cs, ss):
    """Running sums of a planar chain: the end ``(px, py)`` of each link."""
    px, py, ends = None, None, []
    for length, ck, sk in zip(L, cs, ss):
        px = length * ck if px is None else px + length * ck
        py = length * sk if py is None else py + length * sk
        ends.append((px, py))
    return ends


def _thumb_frames(L, s, c):
    """The thumb's 4 DH frames in its base frame from the sines and cosines of its 4
    effective angles: a list of ``(R, p)`` (nested lists of arrays). Frame 0 (after the
    TMC abduction) ``Rz(t1) Rx(pi/2)`` at the base; frames 1-3 ``Rz(t1) Rx(pi/2) Rz(phi_j)``
    at the ends of L1, L2, L3."""
    c1, s1 = c[0], s[0]
    zero = jnp.zeros_like(c1)
    frames = [([[c1, zero, s1], [s1, zero, -c1], [zero, zero + 1, zero]], [zero, zero, zero])]
    ends = _planar_ends([L[0], L[1], L[2]], c[1:4], s[1:4])
    for (px, py), cp, sp in zip(ends, c[1:4], s[1:4]):
        R = [[c1 * cp, -c1 * sp, s1], [s1 * cp, -s1 * sp, -c1], [sp, cp, zero]]
        frames.append((R, [c1 * px, s1 * px, py]))
    return frames


def _finger_frames(L, s, c):
    """An index..little finger's 5 DH frames in its base frame from its 5 effective
    angles' sines and cosines: a list of ``(R, p)``. Frame 0 (after the CMC joint)
    ``Rz(t1) Rx(pi/2)`` at the end of L4 (the MCP); frame 1 (after the abduction)
    ``Rz(t1) Ry(-t2)`` there too; frames 2-4 ``Rz(t1) Ry(-t2) Rz(phi_j)`` at the ends of
    L5, L6, L7. ``Rz(t1) Tx(L4) Ry(-t2) [Rz(phi), (px, py, 0)]``."""
    c1, s1, c2, s2 = c[0], s[0], c[1], s[1]
    zero = jnp.zeros_like(c1)

    def rz1(M):  # Rz(t1) M, M nested 3x3
        return [[c1 * M[0][j] - s1 * M[1][j] for j in range(3)], [s1 * M[0][j] + c1 * M[1][j] for j in range(3)], M[2]]

    mcp = [c1 * L[0], s1 * L[0], zero]  # the end of the metacarpal
    frames = [([[c1, zero, s1], [s1, zero, -c1], [zero, zero + 1, zero]], mcp),
              (rz1([[c2, zero, -s2], [zero, zero + 1, zero], [s2, zero, c2]]), mcp)]
    for (px, py), ck, sk in zip(_planar_ends([L[1], L[2], L[3]], c[2:5], s[2:5]), c[2:5], s[2:5]):
        M = [[c2 * ck, -c2 * sk, -s2], [sk, ck, zero], [s2 * ck, -s2 * sk, c2]]  # Ry(-t2) Rz(phi)
        pm = [L[0] + c2 * px, py, s2 * px]
        frames.append((rz1(M), [c1 * pm[0] - s1 * pm[1], s1 * pm[0] + c1 * pm[1], pm[2]]))
    return frames


def _chain_closed_form(L_thumb, L_fingers, s, c):
    """Per finger, the tip pose in its base frame as ``(R: 3x3 nested list, p: 3 list)``
    of ``(...,)`` arrays: the last of its frames (``_thumb_frames``, ``_finger_frames``).

    ``s``, ``c``: sequences of 24 ``(...,)`` arrays, the sines and cosines of the
    effective angles (``_effective_angles``). This is the one closed form of the chains:
    fingertip poses and positions read it, keypoints and markers read its other frames.
    """
    out = [_thumb_frames(L_thumb, s[0:4], c[0:4])[-1]]
    for k in range(4):
        o = 4 + 5 * k
        out.append(_finger_frames(L_fingers[k], s[o:o + 5], c[o:o + 5])[-1])
    return out


def _chains_from_columns(L_thumb, L_fingers, cols):
    """``_chain_closed_form`` of 24 joint-angle arrays ``(...,)``, each sin/cos taken
    on its own column (nothing stacked: XLA emits vectorised elementwise loops)."""
    sc = [sincos(a) for a in _effective_columns(cols)]
    return _chain_closed_form(L_thumb, L_fingers, [x[0] for x in sc], [x[1] for x in sc])


def _chains_from_angles(L_thumb, L_fingers, q):
    """``_chain_closed_form`` of ``q (..., 24)``: one stacked sin/cos, materialised once
    (otherwise XLA recomputes it inside each output fusion)."""
    s, c = jax.lax.optimization_barrier(sincos(_effective_angles(q)))
    return _chain_closed_form(L_thumb, L_fingers, [s[..., i] for i in range(N_JOINTS)],
                              [c[..., i] for i in range(N_JOINTS)])


def _tip_positions_from_columns(L_thumb, L_fingers, bases, cols, side):
    """Fingertip positions in the wrist frame from 24 joint-angle arrays ``(...,)``:
    a list of 5 ``[x, y, z]`` lists of ``(...,)`` arrays. Nothing is stacked, so XLA
    emits the whole chain as vectorised elementwise loops (docs/benchmarks.md)."""
    chains = _chains_from_columns(L_thumb, L_fingers, cols)
    return [_in_wrist_frame(bases[f], None, p, side)[1] for f, (_R, p) in enumerate(chains)]


def side_sign(side, dtype):
    """A side as a traced sign, ``+1`` right, ``-1`` left (the mirror ``S = diag(1, 1, -1)``
    acts on z): solvers take it as an argument, so that one program serves both hands."""
    return np.asarray(-1.0 if side == "left" else 1.0, dtype)


def _mirror_z(v, side):
    """``v`` negated for a left hand. ``side``: ``"right"``/``"left"`` (static), or a
    traced sign (``side_sign``); a product by +-1 is exact, so both give the same numbers."""
    if isinstance(side, str):
        return -v if side == "left" else v
    return v * side


def _mirror_vector(side, dtype):
    """The diagonal of the mirror ``S``, ``(3,)``: ``[1, 1, -1]`` for a left hand, ones for
    a right one (``side`` as ``_mirror_z``); ``x * v`` is ``x @ S`` for rows ``x``."""
    one = jnp.ones((), dtype)
    return jnp.stack([one, one, _mirror_z(one, side)])


def _may_mirror(side) -> bool:
    """False only for a static right hand: nothing to mirror."""
    return not (isinstance(side, str) and side == "right")


def _mirror_chain(R, p, side="left"):
    """S R S and S p for S = diag(1, 1, -1) (for a left hand; ``side`` as ``_mirror_z``)."""
    R = [[(_mirror_z(R[i][j], side) if (i == 2) != (j == 2) else R[i][j]) for j in range(3)] for i in range(3)]
    return R, [p[0], p[1], _mirror_z(p[2], side)]


class BaseEntries:
    """A base ``B (4, 4, ...)``'s upper ``3 x 4`` entries (each ``(...)``: the IK problems'
    bases carry their fingers and a batch axis behind), each sliced once, read as
    ``E[r, c]`` like ``B`` itself. ``_in_wrist_frame`` reads 39 entries a frame, and a traced
    ``B[r, c]`` is two operations each time: the program of ``forward_kinematics``' 24
    frames had 4,357 operations, 2,567 with the entries sliced once per finger (tracing
    0.9 -> 0.4 s); XLA's result is the same."""

    __slots__ = ("rows",)

    def __init__(self, B):
        self.rows = [[B[r, c] for c in range(4)] for r in range(3)]

    def __getitem__(self, rc):
        return self.rows[rc[0]][rc[1]]


def base_entries(B):
    """``B`` as ``BaseEntries`` (itself if it is one already): a chain's callers slice
    it once and hand the entries to every frame and joint that reads it."""
    return B if isinstance(B, BaseEntries) else BaseEntries(B)


def _in_wrist_frame(B, R, p, side):
    """A chain pose in its finger's base frame -> the wrist frame: ``B S chain S`` (the
    mirror ``S`` for a left hand only; ``side`` as ``_mirror_z``). ``R``: 3x3 nested list
    of ``(...,)`` arrays, or None for positions only; ``p``: 3 list. Returns
    ``(R_w or None, p_w)``."""
    if _may_mirror(side):
        R, p = _mirror_chain(R, p, side) if R is not None else (None, [p[0], p[1], _mirror_z(p[2], side)])
    p_w = [B[r, 3] + B[r, 0] * p[0] + B[r, 1] * p[1] + B[r, 2] * p[2] for r in range(3)]
    if R is None:
        return None, p_w
    return [[B[r, 0] * R[0][j] + B[r, 1] * R[1][j] + B[r, 2] * R[2][j] for j in range(3)] for r in range(3)], p_w


def _homogeneous(frames, zero):
    """A list of ``(R, p)`` (nested lists of arrays shaped like ``zero``, or of constants
    where no angle reaches them: a base's entries) -> ``(*zero.shape, len(frames), 4, 4)``."""
    bottom = jnp.stack([zero, zero, zero, jnp.ones_like(zero)], -1)

    def row(entries):
        return jnp.stack([x if jnp.shape(x) == zero.shape else x + zero for x in entries], -1)

    return jnp.stack([jnp.stack([row(R[r] + [p[r]]) for r in range(3)] + [bottom], -2) for R, p in frames], -3)


def _poses_closed_form(thumb_lengths, finger_lengths, bases, q, side):
    """The XLA closed form: geometry in the dtype of ``q`` -> ``(..., 5, 4, 4)``."""
    chains = _chains_from_angles(thumb_lengths, finger_lengths, q)
    return _homogeneous([_in_wrist_frame(base_entries(bases[f]), R, p, side) for f, (R, p) in enumerate(chains)],
                        jnp.zeros_like(q[..., 0]))


def _native_fk(side, positions):
    """float32 fingertip poses (``positions``: their positions) through the native kernel
    (``_native_kernel``), for one side (``_native_chain``)."""
    attrs = {"left": np.int32(side == "left"), "positions": np.int32(positions)}
    return _native_chain(_native_kernel.TARGET, attrs, (5, 3) if positions else (5, 4, 4),
                         _closed_form_of(side, positions))


def _native_chain(target, attrs, tail, closed_form):
    """The native kernel's FFI ``target`` (attributes ``attrs``) as ``f(thumb_lengths,
    finger_lengths, bases, q (..., 24)) -> (..., *tail)``, float32, with
    ``_native_kernel.with_rules``: a ``vmap`` over ``q`` alone folds into the kernel's
    batch, one over the geometry maps ``closed_form`` (the XLA program of the same
    arguments), whose tangents are the derivatives."""

    def call(thumb_lengths, finger_lengths, bases, q):
        out = jax.ShapeDtypeStruct(q.shape[:-1] + tail, q.dtype)
        return jax.ffi.ffi_call(target, out)(thumb_lengths, finger_lengths, bases, q, **attrs)

    return _native_kernel.with_rules(call, closed_form, per_row=slice(3, 4), any_lead=True)


def _closed_form_of(side, positions):
    """The XLA closed form of poses (or positions), ``f(thumb_lengths, finger_lengths,
    bases, q)``, for one side: the kernel's oracle and derivatives."""
    return functools.partial(_positions_closed_form if positions else _poses_closed_form, side=side)


def _native_or_closed_form(thumb_lengths, finger_lengths, bases, q, side, positions):
    """Poses (or positions) of ``q``: the native kernel for float32 where it is in use,
    else (float64, other platforms) the XLA closed form."""
    dtype = q.dtype
    args = (thumb_lengths.astype(dtype), finger_lengths.astype(dtype), bases.astype(dtype), q)
    closed_form = _closed_form_of(side, positions)
    if dtype == jnp.float32 and _native_kernel.available():
        # the kernel is registered for CPU; other platforms lower the closed form
        return _native_kernel.on_cpu(_NATIVE_FK[side, positions], closed_form, *args)
    return closed_form(*args)


@functools.partial(jit, static_argnames=("side",))
def _fingertip_poses_core(thumb_lengths, finger_lengths, bases, q, side):
    return _native_or_closed_form(thumb_lengths, finger_lengths, bases, q, side, positions=False)


def _per_posture(core, geometry, q, out=None, into=None, tail=()):
    """``core(thumb_lengths, finger_lengths, bases, q, side)`` of angles ``q (*, 24)``, the
    batch padded to a bucket eagerly (one program per bucket in a stream of sizes). With
    ``out`` (an answer's ``(*, *tail)`` buffer), ``into`` (``core`` with ``out`` donated)
    writes the answer into its memory, at ``q``'s exact shape."""
    leaves = (geometry.thumb_lengths, geometry.finger_lengths, geometry.bases)
    traced = any_traced(q, out, *leaves)
    if out is not None:
        _check_out(out, q.shape[:-1] + tail, jax.dtypes.canonicalize_dtype(q.dtype), traced)
        # under a trace there is no buffer to give: the caller's program owns its memory
        return core(*leaves, q, geometry.side) if traced else into(*leaves, q, out, geometry.side)
    return call_bucketed(lambda flat: core(*leaves, flat, geometry.side), (q,), ((N_JOINTS,),), traced)


def _check_out(out, shape, dtype, traced):
    """``out`` is a JAX array of the answer's ``shape`` and ``dtype`` that can be given
    (not given to an earlier call already), or an error naming what is wrong."""
    if not isinstance(out, jax.Array):
        raise TypeError(f"out must be a JAX array (the answer of an earlier call, or jnp.empty({shape}, "
                        f"{jnp.dtype(dtype).name})): a NumPy array's memory cannot be given to XLA; got "
                        f"{type(out).__name__}")
    if tuple(out.shape) != tuple(shape) or out.dtype != dtype:
        raise ValueError(f"out must have the answer's shape {tuple(shape)} and dtype {jnp.dtype(dtype).name}, got "
                         f"{tuple(out.shape)} {out.dtype}")
    if not traced and out.is_deleted():
        raise ValueError("out was given to an earlier call already (its memory now holds that call's answer): "
                         "pass the array that call returned")


def _written_into(core):
    """``core`` as a program that writes its answer into a donated ``out`` of the same
    shape and dtype (kept although unused, so that XLA can alias it to the answer)."""

    def into(thumb_lengths, finger_lengths, bases, q, out, side):
        del out  # its buffer becomes the answer's
        return core(thumb_lengths, finger_lengths, bases, q, side)

    return jit(into, static_argnames=("side",), donate_argnames=("out",), keep_unused=True)


_fingertip_poses_into = _written_into(_fingertip_poses_core.__wrapped__)


def fingertip_poses(geometry: HandGeometry, q: Real[ArrayLike, "*batch 24"], *,
                    out: Float[Array, "*batch 5 4 4"] | None = None) -> Float[Array, "*batch 5 4 4"]:
    """Pose of each fingertip in the wrist frame.

    Args:
        geometry: a ``HandGeometry`` (unbatched; use ``jax.vmap`` for many geometries).
        q: ``(*, 24)`` joint angles, radians, ``JOINT_NAMES`` order; float32 or float64.
        out: optional ``(*, 5, 4, 4)`` JAX array of the answer's dtype whose memory the
            answer is written into. It is given away (donated: use the returned array,
            which occupies its buffer; ``out`` itself is deleted). A loop over batches of
            one size that passes each answer back as the next ``out`` writes into
            memory already touched instead of fresh pages: at 1e6 hands in float32
            about twice the speed (docs/benchmarks.md). One program per
            shape (no bucket padding). Under a trace it is only checked.

    Returns:
        ``(*, 5, 4, 4)`` homogeneous transforms, fingers in ``FINGERS`` order, metres,
        in the dtype of ``q``.

    float32 on CPU runs a native kernel where one could be built (see
    ``native_kernel_status``); its values equal the XLA closed form's to float32 rounding
    and its derivatives are the closed form's. Eagerly (without ``out``) it also checks
    the angles as it reads them: NaN, inf or degrees raise the usual ``ValueError`` once
    it has run (no pass over ``q`` of their own: at 1e5 hands a fifth of the call).

    Raises:
        ValueError: ``q`` of another shape, or (value checks on: ``value_checks``) with
            NaN, inf, or angles beyond pi (degrees).
    """
    return _fingertips(geometry, q, out, positions=False)


def _rot_z_right(A, c, s):
    """``A Rz(t)`` of a nested 3x3 ``A`` from ``c, s = cos t, sin t``: the columns
    ``(A0 c + A1 s, A1 c - A0 s, A2)``."""
    return [[A[r][0] * c + A[r][1] * s, A[r][1] * c - A[r][0] * s, A[r][2]] for r in range(3)]


def _finger_frames_in_wrist(f, L, B, s, c, side):
    """Finger ``f``'s DH frames in the wrist frame, ``B S chain S``, composed from the
    base outwards: ``A = B S Rz(t1)`` once, then each factor of the chain
    (``_thumb_frames`` / ``_finger_frames``: ``Rx(pi/2)``, ``Ry(-t2)``, the planar
    joints) as one product with the frame before. The same frames as the base applied to
    each chain frame, to rounding, in half the operations (tracing and compiling
    ``forward_kinematics``: docs/benchmarks.md). ``S`` commutes with ``Rz``, so the
    mirror is ``B``'s third column and each rotation's (a left hand only).

    ``L``: the finger's lengths; ``B``: ``BaseEntries``; ``s``, ``c``: its effective
    angles' sines and cosines (``_finger_effective``). Returns a list of ``(R, p)``. Any
    entries that broadcast: the four fingers at once, each along a last axis."""
    BS = [[B[r, 0], B[r, 1], _mirror_z(B[r, 2], side)] for r in range(3)]
    A = _rot_z_right(BS, c[0], s[0])
    b = [B[r, 3] for r in range(3)]

    def mirrored(R):  # R S
        return [[R[r][0], R[r][1], _mirror_z(R[r][2], side)] for r in range(3)]

    X = [[A[r][0], A[r][2], -A[r][1]] for r in range(3)]  # A Rx(pi/2)
    if f == 0:  # Rz(t1) Rx(pi/2) Rz(phi_j) at the ends of L1..L3
        C, origin, planar, links = X, b, 1, [L[0], L[1], L[2]]
        frames = [(mirrored(X), b)]
    else:  # Rz(t1) Tx(L4) Ry(-t2) Rz(phi_j) at the ends of L5..L7
        c2, s2 = c[1], s[1]
        C = [[A[r][0] * c2 + A[r][2] * s2, A[r][1], A[r][2] * c2 - A[r][0] * s2] for r in range(3)]  # A Ry(-t2)
        origin, planar, links = [b[r] + A[r][0] * L[0] for r in range(3)], 2, [L[1], L[2], L[3]]
        frames = [(mirrored(X), origin), (mirrored(C), origin)]
    cs, ss = c[planar:planar + 3], s[planar:planar + 3]
    for (px, py), ck, sk in zip(_planar_ends(links, cs, ss), cs, ss):
        frames.append((mirrored(_rot_z_right(C, ck, sk)), [origin[r] + C[r][0] * px + C[r][1] * py for r in range(3)]))
    return frames


def _frames_closed_form(thumb_lengths, finger_lengths, bases, q, side):
    """Every DH frame of every finger in the wrist frame: ``(..., 24, 4, 4)``
    (``_finger_frames_in_wrist``). Index..little share one chain, so they are traced once,
    on arrays with the four fingers on a last axis (their lengths and bases along it): a
    third of the program of five chains, the same numbers."""
    dtype = q.dtype
    thumb_lengths, finger_lengths, bases = thumb_lengths.astype(dtype), finger_lengths.astype(dtype), bases.astype(dtype)
    s, c = sincos(_effective_angles(q))
    thumb = _finger_frames_in_wrist(0, thumb_lengths, base_entries(bases[0]), [s[..., i] for i in range(4)],
                                    [c[..., i] for i in range(4)], side)
    s4, c4 = s[..., 4:].reshape(q.shape[:-1] + (4, 5)), c[..., 4:].reshape(q.shape[:-1] + (4, 5))
    per_finger = (1,) * (q.ndim - 1) + (4,)  # the angles' rank: no rank promotion
    B4 = BaseEntries(jnp.moveaxis(bases[1:], 0, -1).reshape((4, 4) + per_finger))
    fingers = _finger_frames_in_wrist(1, [L.reshape(per_finger) for L in finger_lengths.T], B4,
                                      [s4[..., j] for j in range(5)], [c4[..., j] for j in range(5)], side)
    fingers = _homogeneous(fingers, jnp.zeros_like(s4[..., 0]))  # (..., 4 fingers, 5 frames, 4, 4)
    return jnp.concatenate([_homogeneous(thumb, jnp.zeros_like(q[..., 0])), fingers.reshape(q.shape[:-1] + (20, 4, 4))],
                           -3)


def _native_frames(side):
    """Every joint frame of one side through the native kernel, and its XLA program
    (other platforms): ``(native, fallback)``."""
    fallback = functools.partial(_frames_closed_form, side=side)
    return _native_chain(_native_kernel.FRAMES_TARGET, {"left": np.int32(side == "left")}, (24, 4, 4),
                         fallback), fallback


_NATIVE_FRAMES = {side: _native_frames(side) for side in ("right", "left")}


def _frames(thumb_lengths, finger_lengths, bases, q, side):
    """Every joint frame of ``q (..., 24)``: the native kernel for float32 where it is in
    use (the XLA program's output, 1.5 KB a hand, is written at a tenth of the memory's
    speed: docs/benchmarks.md), else the XLA closed form."""
    if q.dtype == jnp.float32 and _native_kernel.available():
        args = (thumb_lengths.astype(q.dtype), finger_lengths.astype(q.dtype), bases.astype(q.dtype), q)
        return _native_kernel.on_cpu(*_NATIVE_FRAMES[side], *args)
    return _frames_closed_form(thumb_lengths, finger_lengths, bases, q, side)


_frames_core = jit(_frames, static_argnames=("side",))


def forward_kinematics(geometry: HandGeometry, q: Real[ArrayLike, "*batch 24"]) -> Float[Array, "*batch 24 4 4"]:
    """Every joint frame of every finger, in the wrist frame.

    Args:
        geometry: a ``HandGeometry``.
        q: ``(*, 24)`` joint angles, radians.

    Returns:
        ``(*, 24, 4, 4)``: frame ``j`` is DH frame ``j`` of its finger (Tables I, II: the
        frame carried by the link after joint ``j``, its origin at that link's distal
        end, ``x`` along the link), in ``JOINT_NAMES`` order. The last frame of each
        finger is its fingertip pose; the origin of the frame before joint ``j`` (the
        finger's base for its first joint) lies on joint ``j``'s axis. The same closed
        form as ``fingertip_poses`` (tests check it against a plain DH product).
    """
    check_geometry(geometry)
    q = check_angles(q, host=True)  # NumPy stays NumPy up to the compiled call
    return _per_posture(_frames_core, geometry, q)


def skeleton_points(geometry: HandGeometry, q: Real[ArrayLike, "*batch 24"]) -> Float[Array, "*batch 5 6 3"]:
    """``(*, 5, 6, 3)`` joint centres of each finger for drawing: base, then each link end.

    Thumb rows hold base, TMC (=base), MCP, IP, tip, tip; other fingers base, MCP, MCP,
    PIP, DIP, tip (repeated points draw as zero-length segments).
    """
    check_geometry(geometry)
    q = check_angles(q, host=True)
    return _per_posture(_skeleton_core, geometry, q)


@functools.partial(jit, static_argnames=("side",))
def _skeleton_core(thumb_lengths, finger_lengths, bases, q, side):
    frames = _frames(thumb_lengths, finger_lengths, bases, q, side)[..., :3, 3]
    bases = jnp.broadcast_to(bases[:, :3, 3].astype(frames.dtype), q.shape[:-1] + (5, 3))
    rows = []
    thumb = jnp.concatenate([bases[..., 0:1, :], frames[..., 0:4, :], frames[..., 3:4, :]], -2)
    rows.append(thumb)
    for k in range(4):
        o = 4 + 5 * k
        rows.append(jnp.concatenate([bases[..., k + 1:k + 2, :], frames[..., o:o + 5, :]], -2))
    return jnp.stack(rows, -3)


def _positions_closed_form(thumb_lengths, finger_lengths, bases, q, side):
    """(..., 24) -> (..., 5, 3) fingertip positions; the cheap half of the closed form."""
    dtype = q.dtype
    chains = _chains_from_angles(thumb_lengths.astype(dtype), finger_lengths.astype(dtype), q)
    bases = bases.astype(dtype)
    # the rotations are never used, so XLA drops them: only the positions are computed
    return jnp.stack([jnp.stack(_in_wrist_frame(bases[f], None, p, side)[1], -1) for f, (_R, p) in enumerate(chains)],
                     -2)


# built once both closed forms are defined above
_NATIVE_FK = {(side, positions): _native_fk(side, positions) for side in ("right", "left") for positions in (False, True)}


@functools.partial(jit, static_argnames=("side",))
def _positions_core(thumb_lengths, finger_lengths, bases, q, side):
    return _native_or_closed_form(thumb_lengths, finger_lengths, bases, q, side, positions=True)


_positions_into = _written_into(_positions_core.__wrapped__)


def _checked_kernel(thumb_lengths, finger_lengths, bases, q, side, positions):
    """float32 poses (or positions) through the native kernel with the angles checked:
    ``(answer, bad)``, ``bad`` a () int32, 1 where an angle is NaN or beyond pi. For the
    eager public calls alone (no batching or derivative rules): their value checks read
    from the kernel's own pass over ``q`` instead of a NumPy pass before it (0.37 ms of
    a 2.0 ms call at 1e5 hands: docs/benchmarks.md)."""
    tail = (5, 3) if positions else (5, 4, 4)
    shapes = (jax.ShapeDtypeStruct(q.shape[:-1] + tail, q.dtype), jax.ShapeDtypeStruct((), jnp.int32))
    # float32(pi) rounds up: the NumPy checks' own bound for float32 angles (|q| <= pi in float32)
    return jax.ffi.ffi_call(_native_kernel.CHECKED_TARGET, shapes)(
        thumb_lengths.astype(q.dtype), finger_lengths.astype(q.dtype), bases.astype(q.dtype), q,
        left=np.int32(side == "left"), positions=np.int32(positions), limit=np.float32(np.pi))


_CHECKED_CORE = {positions: jit(functools.partial(_checked_kernel, positions=positions), static_argnames=("side",))
                 for positions in (False, True)}


def _fingertips(geometry, q, out, positions):
    """``fingertip_poses`` / ``fingertip_positions`` (``positions``) of ``q (*, 24)``. An
    eager float32 call without ``out`` on a CPU-only process checks the angles in the
    native kernel (``_checked_kernel``), raising the same errors once it has run; the
    others check them first (with ``out``, so that a bad call leaves ``out`` alone)."""
    check_geometry(geometry)
    q = check_angles(q, host=True, values=False)  # NumPy stays NumPy up to the compiled call
    core, into, tail = ((_positions_core, _positions_into, (5, 3)) if positions else
                        (_fingertip_poses_core, _fingertip_poses_into, (5, 4, 4)))
    leaves = (geometry.thumb_lengths, geometry.finger_lengths, geometry.bases)
    if (out is not None or q.dtype != np.float32 or not value_checks_enabled() or any_traced(q, *leaves)
            or not _native_kernel.available() or not _native_kernel.cpu_only()):
        q = check_angle_values(q)  # traced: the checked array (its error rides with it)
        return _per_posture(core, geometry, q, out, into, tail)
    flags = []

    def checked(*args):
        answer, bad = _CHECKED_CORE[positions](*args)
        flags.append(bad)
        return answer

    answer = _per_posture(checked, geometry, q, tail=tail)
    if any(int(bad) for bad in flags):
        check_angle_values(q)  # raises the checks' own message
        raise ValueError("q has an angle that is NaN or beyond pi")  # pragma: no cover (the line above raises)
    return answer


def fingertip_positions(geometry: HandGeometry, q: Real[ArrayLike, "*batch 24"], *,
                        out: Float[Array, "*batch 5 3"] | None = None) -> Float[Array, "*batch 5 3"]:
    """``(*, 5, 3)`` fingertip positions in the wrist frame, metres, from ``q (*, 24)``
    radians (the poses' translations; float32 on CPU: the native kernel, as
    ``fingertip_poses``). ``out``: a ``(*, 5, 3)`` buffer to write into, given away, as
    ``fingertip_poses``'."""
    return _fingertips(geometry, q, out, positions=True)
