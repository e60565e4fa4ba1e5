"""Markers on the hand's segments: where each one is, for a posture.

A motion-capture marker sits on the skin or a glove, not at a joint centre: it is a point
fixed in one segment's frame. The segments are the palm (the wrist frame itself) and the
links of ``LINK_NAMES``; a link's frame is the DH frame that carries it
(``forward_kinematics``): origin at the link's distal end, ``x`` along the link towards
the fingertip, ``y`` the direction the link moves when its joint flexes (palmar, so a
marker on the back of a finger has ``y < 0``), ``z = x cross y``. A left hand's offsets
are the right hand's mirrored (the same anatomical place).

``MarkerSet`` names the markers, their segments and their offsets (metres);
``marker_positions(g, q, markers)`` gives them in the wrist frame, read off the one
closed form of the chains (the keypoints are markers with zero offsets at link ends); in
float32 on CPU through the native kernel (``_points_of_layout``), the solvers' programs
through the XLA form (``_layout_points``).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Real

from . import _native_kernel
from ._bucket import call_bucketed
from ._compile import jit
from ._fk import (_finger_effective, _finger_frames, _in_wrist_frame, _mirror_vector, _mirror_z, _thumb_frames,
                  base_entries)
from ._geometry import HandGeometry, check_geometry
from ._names import FINGER_SLICES, FINGERS, LINK_NAMES, N_JOINTS
from ._trig import sincos
from ._validate import any_traced, check_angles

PALM = "palm"
SEGMENTS: tuple[str, ...] = (PALM,) + LINK_NAMES
# each link's finger and the index of the DH frame (within the finger) that carries it
SEGMENT_FRAME: dict[str, tuple[int, int]] = {f"thumb_L{i}": (0, i) for i in (1, 2, 3)}
SEGMENT_FRAME.update({f"{f}_L{i}": (k + 1, j) for k, f in enumerate(FINGERS[1:])
                      for i, j in ((4, 0), (5, 2), (6, 3), (7, 4))})


def _finger_point_columns(f, lengths, base, qf, side, frames, offsets=None):
    """Points fixed in one finger's DH frames, as columns: ``qf`` a sequence of its
    ``n_f`` angle arrays (any equal shapes), ``lengths[i]``, ``base[r, c]`` and
    ``offsets[i][a]`` scalars or arrays of that shape. ``frames``: the local DH frame
    index of each point (static); ``offsets``: per point its offset in that frame, or None
    for the frames' origins (the keypoints). Nothing is stacked, so it serves batch-first
    and batch-last callers.

    Returns ``(points, local, chain)``: per point ``[x, y, z]`` in the wrist frame, the
    same in the finger's chain coordinates (before its base and the mirror), and the
    chain's DH frames in those coordinates (``_finger_frames``: solvers read the joint
    axes off them)."""
    s, c = sincos(jnp.stack(_finger_effective(f, list(qf))))  # one sin/cos of the finger's angles
    chain = (_thumb_frames if f == 0 else _finger_frames)(lengths, list(s), list(c))
    local = []
    for i, j in enumerate(frames):
        R, p = chain[j]
        if offsets is not None:
            o = offsets[i]
            p = [p[r] + R[r][0] * o[0] + R[r][1] * o[1] + R[r][2] * o[2] for r in range(3)]
        local.append(p)
    return [_in_wrist_frame(base, None, p, side)[1] for p in local], local, chain


def _cross(a, b):
    """``a x b`` of two 3-lists of arrays."""
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


def _joint_velocities(chain, point, upto, base, side):
    """Per joint ``j <= upto``, the wrist-frame velocity ``[x, y, z]`` of a point fixed in
    DH frame ``upto`` of a finger (``point``: its chain coordinates, ``chain``: the
    finger's frames, as ``_finger_point_columns`` returns them) per unit rate of that
    joint: joint ``j`` turns about the z axis of frame ``j - 1`` (the base's for ``j = 0``)
    through its origin, so ``z x (P - o)``, then the mirror and the base's rotation
    (``base[r, c]``). The Jacobian columns of every jaxhand solver."""
    out = []
    for j in range(upto + 1):
        axis, origin = _joint_axis(chain, j, jnp.zeros_like(point[0]))
        v = _cross(axis, [point[a] - origin[a] for a in range(3)])
        out.append(_base_rotated(base, [v[0], v[1], _mirror_z(v[2], side)]))  # B S v
    return out


def _joint_axis(chain, j, zero):
    """Joint ``j``'s axis and a point on it in chain coordinates: the z axis and origin of
    DH frame ``j - 1`` (the base's for ``j = 0``), as 3-lists."""
    if j == 0:
        return [zero, zero, zero + 1], [zero, zero, zero]
    return [chain[j - 1][0][r][2] for r in range(3)], chain[j - 1][1]


def _base_rotated(base, v):
    """``v`` (a 3-list) rotated by the base's rotation ``base[r, c]``."""
    return [base[r, 0] * v[0] + base[r, 1] * v[1] + base[r, 2] * v[2] for r in range(3)]


def _finger_points(f, lengths, base, qf, side, frames, offsets=None):
    """``_finger_point_columns`` batch first: ``qf (..., n_f)``, ``offsets (...,
    len(frames), 3)`` or None -> ``(..., len(frames), 3)`` in the wrist frame."""
    o = None if offsets is None else [[offsets[..., i, a] for a in range(3)] for i in range(len(frames))]
    cols, _local, _chain = _finger_point_columns(f, lengths, base_entries(base),
                                                 [qf[..., i] for i in range(qf.shape[-1])], side, frames, o)
    return jnp.stack([jnp.stack(p, -1) for p in cols], -2)


@jax.tree_util.register_pytree_node_class
class MarkerSet:
    """Markers fixed on the hand's segments.

    Attributes:
        names: ``(M,)`` marker names.
        segments: ``(M,)`` each marker's segment: ``"palm"`` or a ``LINK_NAMES`` entry.
        offsets: ``(M, 3)`` metres, each in its segment's frame (module docstring); a
            pytree leaf, so it can be traced and differentiated.
    """

    def __init__(self, names, segments, offsets):
        names, segments = tuple(str(n) for n in names), tuple(str(s) for s in segments)
        if len(names) != len(segments) or len(set(names)) != len(names):
            raise ValueError("a MarkerSet needs one segment per marker and unique names")
        bad = [s for s in segments if s not in SEGMENTS]
        if bad:
            raise ValueError(f"unknown segment(s) {bad}; segments are 'palm' or one of LINK_NAMES")
        if not isinstance(offsets, jax.core.Tracer) and np.shape(offsets) != (len(names), 3):
            raise ValueError(f"offsets must have shape ({len(names)}, 3) (metres), got {np.shape(offsets)}")
        self.names, self.segments, self.offsets = names, segments, offsets

    def tree_flatten(self):
        return (self.offsets,), (self.names, self.segments)

    @classmethod
    def tree_unflatten(cls, aux, children):
        obj = object.__new__(cls)
        obj.names, obj.segments = aux
        (obj.offsets,) = children
        return obj

    def with_offsets(self, offsets) -> MarkerSet:
        """The same markers at other offsets ``(M, 3)`` metres."""
        return MarkerSet.tree_unflatten((self.names, self.segments), (offsets,))

    def __len__(self) -> int:
        return len(self.names)

    def __repr__(self) -> str:
        return f"MarkerSet({len(self)} markers: " + ", ".join(f"{n}@{s}" for n, s in zip(self.names, self.segments)) + ")"


def _palm_points(offsets, side):
    """Palm markers' offsets ``(..., 3)`` -> wrist-frame points (mirrored for a left hand)."""
    if isinstance(side, str) and side != "left":
        return offsets
    return offsets * _mirror_vector(side, offsets.dtype).reshape((1,) * (offsets.ndim - 1) + (3,))


class _Layout(NamedTuple):
    """Which point is which model point (static: part of a compiled program).

    ``shared``: the points fixed in the wrist frame; ``thumb``: the thumb's points;
    ``fingers``: per finger (4) its points, as many slots each (``-1``: an empty slot, a
    finger with fewer points); ``frames``: the local DH frame of each slot, for the thumb
    and for the fingers' slots; ``n_points``: how many points there are."""

    shared: tuple
    thumb: tuple
    fingers: tuple
    frames: tuple
    n_points: int


def _marker_layout(segments, offsets):
    """Markers' ``_Layout`` and their offsets as ``_layout_points`` takes them: ``(layout,
    palm (n_palm, 3), (thumb (n_t, 3), fingers (4, n_f, 3)))``. The fingers share one slot
    structure (solvers map them as one group): the union of their frames' markers."""
    palm = tuple(i for i, s in enumerate(segments) if s == PALM)
    per_finger = [[(i, SEGMENT_FRAME[s][1]) for i, s in enumerate(segments) if s != PALM and SEGMENT_FRAME[s][0] == f]
                  for f in range(5)]
    counts = {}
    for f in range(1, 5):
        for j in {j for _i, j in per_finger[f]}:
            counts[j] = max(counts.get(j, 0), sum(1 for _i, jj in per_finger[f] if jj == j))
    finger_frames = tuple(j for j in sorted(counts) for _ in range(counts[j]))
    fingers = []
    for f in range(1, 5):
        left = list(per_finger[f])
        slots = []
        for j in finger_frames:
            hit = next((m for m in left if m[1] == j), None)
            slots.append(-1 if hit is None else hit[0])
            if hit is not None:
                left.remove(hit)
        fingers.append(tuple(slots))
    thumb = tuple(i for i, _j in per_finger[0])
    layout = _Layout(palm, thumb, tuple(fingers), (tuple(j for _i, j in per_finger[0]), finger_frames), len(segments))
    xp = jnp if any_traced(offsets) else np  # eagerly NumPy: no small programs dispatched per call
    off = xp.concatenate([xp.asarray(offsets), xp.zeros((1, 3), xp.asarray(offsets).dtype)])
    return layout, off[np.asarray(palm, int).reshape(-1)], (off[np.asarray(thumb, int).reshape(-1)],
                                                           off[np.asarray(fingers, int).reshape(4, -1)])


def _layout_points(thumb_lengths, finger_lengths, bases, q, side, layout, shared_model, offsets):
    """The model's points ``(..., n_points, 3)`` in the wrist frame at ``q (..., 24)``, in
    the dtype of ``q``: ``shared_model (n_shared, 3)`` wrist-frame points, and per finger
    its slots' frame origins (``offsets`` None: the keypoints) or points at ``offsets``
    (``_marker_layout``) in those frames. Keypoints, markers and the solvers all read it."""
    dtype = q.dtype
    batch = q.shape[:-1]
    thumb_lengths, finger_lengths, bases = thumb_lengths.astype(dtype), finger_lengths.astype(dtype), bases.astype(dtype)
    out = [None] * layout.n_points
    for k, i in enumerate(layout.shared):
        out[i] = jnp.broadcast_to(shared_model[k].astype(dtype), batch + (3,))
    if layout.frames[0]:
        o = None if offsets is None else jnp.broadcast_to(offsets[0].astype(dtype), batch + offsets[0].shape)
        pts = _finger_points(0, thumb_lengths, bases[0], q[..., FINGER_SLICES["thumb"]], side, layout.frames[0], o)
        for slot, i in enumerate(layout.thumb):
            if i >= 0:
                out[i] = pts[..., slot, :]
    if layout.frames[1]:
        # the four fingers share one structure: one traced program mapped over them
        qf = jnp.stack([q[..., FINGER_SLICES[f]] for f in FINGERS[1:]])  # (4, ..., 5)
        if offsets is None:
            pts = jax.vmap(lambda L, B, x: _finger_points(1, L, B, x, side, layout.frames[1]))(
                finger_lengths, bases[1:], qf)
        else:
            o = jnp.moveaxis(jnp.broadcast_to(offsets[1].astype(dtype), batch + offsets[1].shape), -3, 0)
            pts = jax.vmap(lambda L, B, x, oo: _finger_points(1, L, B, x, side, layout.frames[1], oo))(
                finger_lengths, bases[1:], qf, o)
        for k, idx in enumerate(layout.fingers):
            for slot, i in enumerate(idx):
                if i >= 0:
                    out[i] = pts[k, ..., slot, :]
    return jnp.stack(out, -2)


def _native_marker_layout(layout):
    """A marker ``_Layout`` as the kernel reads it (``JaxhandMarkerLayout``): its integers
    (palm flags per point, each finger's count, its points' indices and DH frames, padded
    to ``MAX_FINGER_MARKERS``), and the rows of the palm points ``(n_palm + 1, 3)`` and of
    the slots' offsets (thumb's, then the fingers' flattened, then a zero row) that fill
    its floats (the palm points per point, the offsets per finger and slot)."""
    mm, mf = _native_kernel.MAX_MARKERS, _native_kernel.MAX_FINGER_MARKERS
    palm = np.zeros(mm, np.int32)
    palm_rows = np.full(mm, len(layout.shared), np.int32)  # the zero row
    for k, i in enumerate(layout.shared):
        palm[i], palm_rows[i] = 1, k
    n_thumb, n_slots = len(layout.thumb), len(layout.frames[1])
    zero_row = n_thumb + 4 * n_slots
    count = np.zeros(5, np.int32)
    index, frame = np.zeros((5, mf), np.int32), np.zeros((5, mf), np.int32)
    offset_rows = np.full((5, mf), zero_row, np.int32)
    per_finger = [[(i, j, k) for k, (i, j) in enumerate(zip(layout.thumb, layout.frames[0]))]]
    per_finger += [[(i, j, n_thumb + f * n_slots + k) for k, (i, j) in enumerate(zip(slots, layout.frames[1]))
                    if i >= 0] for f, slots in enumerate(layout.fingers)]
    for f, points in enumerate(per_finger):
        count[f] = len(points)
        for k, (i, j, row) in enumerate(points):
            index[f, k], frame[f, k], offset_rows[f, k] = i, j, row
    ints = np.concatenate([palm, count, index.ravel(), frame.ravel()])
    return ints, palm_rows, offset_rows


def _native_layout_fits(layout) -> bool:
    """Whether a layout is within the native kernel's sizes (``MAX_MARKERS`` points,
    ``MAX_FINGER_MARKERS`` on a finger)."""
    slots = [len(layout.thumb)] + [sum(1 for i in slots if i >= 0) for slots in layout.fingers]
    return layout.n_points <= _native_kernel.MAX_MARKERS and max(slots) <= _native_kernel.MAX_FINGER_MARKERS


def _native_layout_floats(shared_model, thumb_offsets, finger_offsets, palm_rows, offset_rows, dtype=jnp.float32):
    """The floats of a ``JaxhandMarkerLayout`` (``_native_marker_layout``' rows): the palm
    points per point, then the offsets per finger and slot, in ``dtype`` (the kernel's)."""
    zero = jnp.zeros((1, 3), dtype)
    return jnp.concatenate([jnp.concatenate([shared_model.astype(dtype), zero])[palm_rows].reshape(-1),
                            jnp.concatenate([thumb_offsets.reshape(-1, 3).astype(dtype),
                                             finger_offsets.reshape(-1, 3).astype(dtype), zero])[offset_rows]
                            .reshape(-1)])


@functools.lru_cache(maxsize=64)
def _native_points(layout, side, with_offsets: bool, jacobian: bool = False, dtype=jnp.float32):
    """``_layout_points`` of one layout and side in float32 through the native kernel
    (``layout_points_block``: the marker solver's ``finger_markers`` on SIMD lanes), as
    ``f(thumb_lengths, finger_lengths, bases, q, shared_model, thumb_offsets,
    finger_offsets)`` (without offsets, the keypoints: zeros in their place), and that XLA
    program (``fallback``); with ``jacobian``, the points' Jacobian in the angles instead
    (``finger_markers``' velocities, the solvers' columns; ``_layout_jacobian``), in
    float32 or (``dtype``) float64. A ``vmap`` over ``q`` alone folds into the kernel's
    batch; derivatives and other batching are the XLA program's."""
    ints, palm_rows, offset_rows = _native_marker_layout(layout)
    m = layout.n_points

    def fallback(thumb_lengths, finger_lengths, bases, q, shared_model, thumb_offsets, finger_offsets):
        offsets = (thumb_offsets, finger_offsets) if with_offsets or jacobian else None
        return _layout_program(thumb_lengths, finger_lengths, bases, q, side, layout, shared_model, offsets, jacobian)

    if jacobian:
        target = _native_kernel.target_for(_native_kernel.POINTS_JACOBIAN_TARGET, np.dtype(dtype))
    else:
        target = _native_kernel.POINTS_TARGET
    per_point = (3, N_JOINTS) if jacobian else (3,)

    def kernel(thumb_lengths, finger_lengths, bases, q, shared_model, thumb_offsets, finger_offsets):
        _native_kernel.available()  # loaded and registered before a program names it
        floats = _native_layout_floats(shared_model, thumb_offsets, finger_offsets, palm_rows, offset_rows, dtype)
        out = jax.ShapeDtypeStruct(q.shape[:-1] + (m,) + per_point, dtype)
        return jax.ffi.ffi_call(target, out)(thumb_lengths, finger_lengths, bases, q, jnp.asarray(ints), floats,
                                             left=np.int32(side == "left"))

    return _native_kernel.with_rules(kernel, fallback, per_row=slice(3, 4), any_lead=True), fallback


def _layout_program(thumb_lengths, finger_lengths, bases, q, side, layout, shared_model, offsets, jacobian: bool):
    """The XLA program of a layout: its points (``_layout_points``) or, with ``jacobian``,
    their Jacobian in the angles (``_layout_jacobian``, which needs the slots' ``offsets``)."""
    if jacobian:
        return _layout_jacobian(thumb_lengths, finger_lengths, bases, q, side, layout, offsets)
    return _layout_points(thumb_lengths, finger_lengths, bases, q, side, layout, shared_model, offsets)


def _points_of_layout(thumb_lengths, finger_lengths, bases, q, side, layout, shared_model, offsets,
                      jacobian: bool = False):
    """``_layout_points`` for the public functions (``keypoints``, ``marker_positions``),
    or with ``jacobian`` ``_layout_jacobian`` (``marker_jacobian``): on CPU through the
    native kernel where the layout fits it (``_native_points``: the points in float32, the
    Jacobian in float32 and float64), else the XLA program."""
    dtypes = (jnp.float32, jnp.float64) if jacobian else (jnp.float32,)
    if q.dtype not in dtypes or not _native_kernel.available() or not _native_layout_fits(layout):
        return _layout_program(thumb_lengths, finger_lengths, bases, q, side, layout, shared_model, offsets, jacobian)
    dtype = q.dtype
    if offsets is None:  # the keypoints: the frames' origins
        offsets = (jnp.zeros((len(layout.thumb), 3), dtype), jnp.zeros((4, len(layout.frames[1]), 3), dtype))
        with_offsets = False
    else:
        with_offsets = True
    args = (thumb_lengths.astype(dtype), finger_lengths.astype(dtype), bases.astype(dtype), q,
            shared_model.astype(dtype), offsets[0].astype(dtype), offsets[1].astype(dtype))
    return _native_kernel.on_cpu(*_native_points(layout, side, with_offsets, jacobian, np.dtype(dtype)), *args)


def _marker_positions_from_angles(thumb_lengths, finger_lengths, bases, offsets, q, side, segments):
    layout, palm, slot_offsets = _marker_layout(segments, offsets)
    return _points_of_layout(thumb_lengths, finger_lengths, bases, q, side, layout, _palm_points(palm, side),
                             slot_offsets)


_marker_positions_core = jit(_marker_positions_from_angles, static_argnames=("side", "segments"))


def _finger_marker_jacobian(f, lengths, base, qf, side, frames, offsets):
    """One finger's markers' Jacobian ``(..., n, 3, n_f)`` in its own joints: ``qf (...,
    n_f)``, ``frames`` the local DH frame of each marker (static), ``offsets (n, 3)``. The
    rule of the solvers' analytic columns (``_joint_velocities``: joint ``j`` turns about
    the z axis of DH frame ``j - 1`` through its origin, so ``z x (P - o)``, then the mirror
    and the base's rotation) written over arrays of the markers and joints at once, not
    called per marker: through ``_joint_velocities`` one marker at a time, 40 markers took
    2-4 s to compile, this form 0.4-0.6 s (tests: against ``jax.jacfwd``)."""
    nj = qf.shape[-1]
    zero = jnp.zeros(qf.shape[:-1], qf.dtype)

    def stacked(v3):  # a 3-list of arrays or scalars -> (..., 3)
        return jnp.stack(jnp.broadcast_arrays(*v3, zero), -1)[..., :3]

    _points, local, chain = _finger_point_columns(f, lengths, base_entries(base), [qf[..., k] for k in range(nj)],
                                                  side, frames, [[offsets[i, a] for a in range(3)]
                                                                 for i in range(len(frames))])
    points = jnp.stack([stacked(p) for p in local], -2)[..., :, None, :]  # (..., n, 1, 3) chain coordinates
    axes = [_joint_axis(chain, j, zero) for j in range(nj)]
    z = jnp.stack([stacked(a) for a, _o in axes], -2)[..., None, :, :]  # (..., 1, nj, 3)
    o = jnp.stack([stacked(o) for _a, o in axes], -2)[..., None, :, :]
    lead = (1,) * (qf.ndim - 1)  # explicit broadcasts (rank promotion may be an error)
    proximal = np.array([[k <= j for k in range(nj)] for j in frames]).reshape(lead + (len(frames), nj, 1))
    mirror = _mirror_vector(side, qf.dtype).reshape(lead + (1, 1, 3))
    v = (jnp.cross(z, points - o) * proximal * mirror) @ base[:3, :3].T.reshape(lead + (1, 3, 3))
    return jnp.swapaxes(v, -1, -2)  # B S v, (..., n, 3, nj)


def _layout_jacobian(thumb_lengths, finger_lengths, bases, q, side, layout, offsets):
    """``(..., 24) -> (..., M, 3, 24)``: each point's velocity per unit rate of each joint
    proximal to its segment, zero elsewhere (a palm point's: everywhere), for a layout
    (``_marker_layout``) and its slots' ``offsets = (thumb (n_thumb, 3), fingers (4,
    slots, 3))``. The fingers share one slot structure, so one traced program is mapped
    over them, as ``_layout_points`` does for the points."""
    dtype = q.dtype
    batch = q.shape[:-1]
    thumb_lengths, finger_lengths, bases = (x.astype(dtype) for x in (thumb_lengths, finger_lengths, bases))
    thumb_offsets, finger_offsets = offsets
    rows, order = [], []
    if layout.frames[0]:
        thumb = FINGER_SLICES["thumb"]
        J = _finger_marker_jacobian(0, thumb_lengths, bases[0], q[..., thumb], side, layout.frames[0],
                                    thumb_offsets.astype(dtype))
        rows.append(jnp.pad(J, [(0, 0)] * (J.ndim - 1) + [(thumb.start, N_JOINTS - thumb.stop)]))
        order += list(layout.thumb)
    if layout.frames[1]:
        qf = jnp.stack([q[..., FINGER_SLICES[f]] for f in FINGERS[1:]])  # (4, ..., 5)
        J = jax.vmap(lambda L, B, x, o: _finger_marker_jacobian(1, L, B, x, side, layout.frames[1], o))(
            finger_lengths, bases[1:], qf, finger_offsets.astype(dtype))  # (4, ..., slots, 3, 5)
        for k, finger in enumerate(FINGERS[1:]):
            sl, used = FINGER_SLICES[finger], [slot for slot, i in enumerate(layout.fingers[k]) if i >= 0]
            rows.append(jnp.pad(J[k][..., np.asarray(used, int), :, :],
                                [(0, 0)] * (J.ndim - 2) + [(sl.start, N_JOINTS - sl.stop)]))
            order += [layout.fingers[k][slot] for slot in used]
    rows.append(jnp.zeros(batch + (len(layout.shared), 3, N_JOINTS), dtype))  # the palm's points
    order += list(layout.shared)
    return jnp.concatenate(rows, -3)[..., np.argsort(np.asarray(order, int)), :, :]  # in the points' order


def _marker_jacobian_from_angles(thumb_lengths, finger_lengths, bases, offsets, q, side, segments):
    layout, palm, slot_offsets = _marker_layout(segments, offsets)
    return _points_of_layout(thumb_lengths, finger_lengths, bases, q, side, layout, _palm_points(palm, side),
                             slot_offsets, jacobian=True)


_marker_jacobian_core = jit(_marker_jacobian_from_angles, static_argnames=("side", "segments"))


def _per_posture_of_markers(core, geometry, q, markers):
    """``core(thumb_lengths, finger_lengths, bases, offsets, q, side, segments)`` of the
    checked inputs, the batch padded to a bucket eagerly (``_fk._per_posture`` with the
    markers)."""
    check_geometry(geometry)
    q = check_angles(q, host=True)  # NumPy stays NumPy up to the compiled call
    if not isinstance(markers, MarkerSet):
        raise TypeError(f"markers must be a MarkerSet, got {type(markers).__name__}")
    leaves = (geometry.thumb_lengths, geometry.finger_lengths, geometry.bases, markers.offsets)
    return call_bucketed(lambda flat: core(*leaves, flat, geometry.side, markers.segments), (q,), ((N_JOINTS,),),
                         any_traced(q, *leaves))


def marker_jacobian(geometry: HandGeometry, q: Real[ArrayLike, "*batch 24"],
                    markers: MarkerSet) -> Float[Array, "*batch markers 3 24"]:
    """Jacobian of ``marker_positions`` with respect to ``q``.

    Args:
        geometry: a ``HandGeometry``.
        q: ``(*, 24)`` joint angles, radians.
        markers: a ``MarkerSet`` (keypoints are markers with zero offsets at link ends).

    Returns:
        ``(*, M, 3, 24)`` metres per radian in the wrist frame, in the dtype of ``q``;
        a marker's row is non-zero only in the columns of the joints proximal to its
        segment (a palm marker's is zero). The rule of every jaxhand solver's analytic
        columns (tests: against ``jax.jacfwd`` of ``marker_positions`` and finite
        differences of a plain DH product). On CPU it runs the native kernel (the marker
        solvers' velocities, float32 and float64) where the set fits it; derivatives of the
        Jacobian are the XLA program's.
    """
    return _per_posture_of_markers(_marker_jacobian_core, geometry, q, markers)


def marker_positions(geometry: HandGeometry, q: Real[ArrayLike, "*batch 24"],
                     markers: MarkerSet) -> Float[Array, "*batch markers 3"]:
    """Where each marker of ``markers`` is, in the wrist frame.

    Args:
        geometry: a ``HandGeometry``.
        q: ``(*, 24)`` joint angles, radians.
        markers: a ``MarkerSet`` (its offsets may be traced).

    Returns:
        ``(*, M, 3)`` metres, in the dtype of ``q``, in ``markers.names`` order.
    """
    return _per_posture_of_markers(_marker_positions_core, geometry, q, markers)
