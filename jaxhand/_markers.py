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
closed form of the chains (the keypoints are markers with zero offsets at link ends).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ._fk import _finger_effective, _finger_frames, _in_wrist_frame, _thumb_frames
from ._geometry import HandGeometry, check_geometry
from ._names import FINGER_SLICES, FINGERS, LINK_NAMES
from ._trig import sincos
from ._validate import check_angles

PALM = "palm"
SEGMENTS: tuple[str, ...] = (PALM,) + LINK_NAMES
# each link's finger and the index of the DH frame (within the finger) that carries it
SEGMENT_FRAME: dict[str, tuple[int, int]] = {f"thumb_L{i}": (0, i) for i in (1, 2, 3)}
SEGMENT_FRAME.update({f"{f}_L{i}": (k + 1, j) for k, f in enumerate(FINGERS[1:])
                      for i, j in ((4, 0), (5, 2), (6, 3), (7, 4))})


def _finger_points(f, lengths, base, qf, side, frames, offsets=None):
    """Points fixed in one finger's DH frames, from its own angles ``qf (..., n_f)``:
    ``(..., len(frames), 3)`` in the wrist frame. ``frames``: the local DH frame index of
    each point (static); ``offsets``: ``(..., len(frames), 3)`` in those frames, or None
    for the frames' origins (the keypoints). One small program per finger for solvers."""
    s, c = sincos(jnp.stack(_finger_effective(f, [qf[..., i] for i in range(qf.shape[-1])]), -1))
    s, c = [s[..., i] for i in range(s.shape[-1])], [c[..., i] for i in range(c.shape[-1])]
    chain = (_thumb_frames if f == 0 else _finger_frames)(lengths, s, c)
    out = []
    for i, j in enumerate(frames):
        R, p = chain[j]
        if offsets is not None:
            o = [offsets[..., i, a] for a in range(3)]
            p = [p[r] + R[r][0] * o[0] + R[r][1] * o[1] + R[r][2] * o[2] for r in range(3)]
        out.append(jnp.stack(_in_wrist_frame(base, None, p, side)[1], -1))
    return jnp.stack(out, -2)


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

    def layout(self):
        """The static structure solvers use: ``(palm, fingers)``, ``palm`` the indices of
        the palm markers, ``fingers`` per finger a tuple of ``(marker index, local frame)``."""
        palm = tuple(i for i, s in enumerate(self.segments) if s == PALM)
        fingers = tuple(tuple((i, SEGMENT_FRAME[s][1]) for i, s in enumerate(self.segments)
                              if s != PALM and SEGMENT_FRAME[s][0] == f) for f in range(5))
        return palm, fingers


def _palm_points(offsets, side):
    """Palm markers' offsets ``(..., 3)`` -> wrist-frame points (mirrored for a left hand)."""
    if side != "left":
        return offsets
    return offsets * jnp.asarray([1.0, 1.0, -1.0], offsets.dtype).reshape((1,) * (offsets.ndim - 1) + (3,))


def _marker_positions_from_angles(thumb_lengths, finger_lengths, bases, offsets, q, side, segments):
    dtype = q.dtype
    offsets = jnp.asarray(offsets).astype(dtype)
    L = [thumb_lengths.astype(dtype)] + [finger_lengths.astype(dtype)[k] for k in range(4)]
    bases = bases.astype(dtype)
    out = [None] * len(segments)
    batch = q.shape[:-1]
    palm = _palm_points(offsets, side)
    for i, s in enumerate(segments):
        if s == PALM:
            out[i] = jnp.broadcast_to(palm[i], batch + (3,))
    for f in range(5):
        idx = [i for i, s in enumerate(segments) if s != PALM and SEGMENT_FRAME[s][0] == f]
        if not idx:
            continue
        frames = tuple(SEGMENT_FRAME[segments[i]][1] for i in idx)
        o = jnp.broadcast_to(offsets[np.asarray(idx)], batch + (len(idx), 3))
        pts = _finger_points(f, L[f], bases[f], q[..., FINGER_SLICES[FINGERS[f]]], side, frames, o)
        for n, i in enumerate(idx):
            out[i] = pts[..., n, :]
    return jnp.stack(out, -2)


_marker_positions_core = jax.jit(_marker_positions_from_angles, static_argnames=("side", "segments"))


def marker_positions(geometry: HandGeometry, q, markers: MarkerSet):
    """Where each marker of ``markers`` is, in the wrist frame.

    Args:
        geometry: a ``HandGeometry``.
        q: ``(*, 24)`` joint angles, radians.
        markers: a ``MarkerSet`` (its offsets may be traced).

    Returns:
        ``(*, M, 3)`` metres, in the dtype of ``q``, in ``markers.names`` order.
    """
    check_geometry(geometry)
    q = check_angles(q)
    if not isinstance(markers, MarkerSet):
        raise TypeError(f"markers must be a MarkerSet, got {type(markers).__name__}")
    return _marker_positions_core(geometry.thumb_lengths, geometry.finger_lengths, geometry.bases, markers.offsets, q,
                                  geometry.side, markers.segments)
