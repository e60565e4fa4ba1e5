"""``HandGeometry``: link lengths and wrist-to-finger transforms as a JAX pytree.

Frames (right hand; a left hand is the mirror image through the wrist's x-y plane):

* wrist frame: origin at the wrist crease centre, ``x`` distal (towards the middle
  fingertip), ``y`` palmar (out of the palm), ``z = x cross y`` radial (towards the thumb).
* each finger's base frame (the paper's ``T(u_i)``) sits at its CMC joint (the TMC joint
  for the thumb). Index..little: ``x`` along the metacarpal, ``y`` palmar, so flexion
  about ``z`` curls the finger towards the palm. Thumb: ``x`` along the resting thumb
  metacarpal, ``z`` palmar, so TMC flexion (about the rotated axis ``-y``) moves the
  thumb into the palm.

All numbers are array leaves (metres); ``side`` is static (aux data), so a fit can
differentiate through lengths and bases, and ``jax.vmap`` maps over batched geometries.
"""

from __future__ import annotations

from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from ._names import FINGERS, LINK_NAMES, N_LINKS, finger_index
from ._validate import is_traced
from ._typing import Side

SIDES = ("right", "left")
# Reflection through the wrist x-y plane: turns a right hand into a left one.
MIRROR = np.diag([1.0, 1.0, -1.0, 1.0])

# Average adult hand (ANSUR II, men and women pooled by count), metres.
DEFAULT_HAND_LENGTH = 0.1893
DEFAULT_HAND_BREADTH = 0.0850

# Segment fractions of hand length (Buchholz et al. 1992, ../shared/docs/hand-facts.md).
_PHALANX_FRACTIONS = {
    "thumb": (0.251, 0.196, 0.158),
    "index": (0.245, 0.143, 0.097),
    "middle": (0.266, 0.170, 0.108),
    "ring": (0.244, 0.165, 0.107),
    "little": (0.204, 0.117, 0.093),
}
# Metacarpal vectors (along hand length in HL, across breadth in HB; + radial).
_METACARPAL = {
    "index": (0.374, 0.126),
    "middle": (0.373, 0.0),
    "ring": (0.336, -0.077),
    "little": (0.295, -0.179),
}
_CMC_ROW = 0.073  # HL distal of the wrist
# Lateral position of each CMC joint on the CMC row, in HB (+ radial). Not in the
# sources: chosen so that the MCP heads span ~0.65 HB, as across the knuckles of a
# real hand (drawn and checked; see docs/paper-notes.md).
_CMC_ACROSS = {"index": 0.12, "middle": 0.0, "ring": -0.11, "little": -0.20}
_THUMB_CMC = (0.073, 0.196)  # (HL distal, HB radial)
# Thumb metacarpal direction at q = 0 (thumb spread, fully abducted): 45 deg radial of the
# hand axis, tilted 35 deg palmar (the TMC joint lets the thumb rest in front of the palm
# plane). Chosen so that pinches with index and middle are reachable within Table III
# (docs/paper-notes.md); TMC abduction then sweeps 0..45 deg towards the index.
_THUMB_SPLAY_DEG = 45.0
_THUMB_PALMAR_DEG = 35.0


def _across_palm_normal(x):
    """The unit component of the palm normal (the wrist frame's ``y``) perpendicular to
    the unit vectors ``x (..., 3)``: the second axis of a base frame whose ``x`` is ``x``."""
    palm = np.array([0.0, 1.0, 0.0])
    h = palm - x * (x @ palm)[..., None]
    return h / np.linalg.norm(h, axis=-1, keepdims=True)


def _frames(x, y, z, origin):
    """Transforms ``(..., 4, 4)`` with axes ``x, y, z`` at ``origin``, each ``(..., 3)``."""
    shape = np.broadcast_shapes(x.shape, y.shape, z.shape, np.shape(origin))[:-1]
    T = np.zeros(shape + (4, 4))
    T[..., :3, 0], T[..., :3, 1], T[..., :3, 2], T[..., :3, 3] = x, y, z, origin
    T[..., 3, 3] = 1.0
    return T


def _finger_bases(origin, direction):
    """Index..little base frames ``(..., 4, 4)``: ``x`` along the metacarpal ``direction``,
    ``y`` palmar, at ``origin`` (both ``(..., 3)``)."""
    d = direction / np.linalg.norm(direction, axis=-1, keepdims=True)
    y = _across_palm_normal(d)
    return _frames(d, y, np.cross(d, y), origin)


def _thumb_bases(origin):
    """Thumb base frames ``(..., 4, 4)`` at ``origin (..., 3)``: the same rotation for
    every hand size."""
    a, b = np.radians(_THUMB_SPLAY_DEG), np.radians(_THUMB_PALMAR_DEG)
    x = np.array([np.cos(a) * np.cos(b), np.sin(b), np.sin(a) * np.cos(b)])
    # z is palmar-ish (perpendicular to x, in the plane of x and the palm normal), so
    # that positive TMC flexion moves the thumb towards the palm.
    z = _across_palm_normal(x)
    return _frames(x, np.cross(z, x), z, origin)


def _hand_size_leaves(HL, HB, side):
    """The anthropometric hands of lengths ``HL`` and breadths ``HB`` (``(C,)``, metres,
    checked by the caller): thumb ``(C, 3)``, fingers ``(C, 4, 4)``, bases ``(C, 5, 4,
    4)``, NumPy. One code for one hand and for a search over hundreds."""
    zero = np.zeros_like(HL)
    thumb = np.array(_PHALANX_FRACTIONS["thumb"]) * HL[:, None]
    fingers = []
    bases = [_thumb_bases(np.stack([_THUMB_CMC[0] * HL, zero, _THUMB_CMC[1] * HB], -1))]
    for f in FINGERS[1:]:
        along, across = _METACARPAL[f]
        vec = np.stack([along * HL, zero, across * HB], -1)
        fingers.append(np.concatenate([np.linalg.norm(vec, axis=-1, keepdims=True),
                                       np.array(_PHALANX_FRACTIONS[f]) * HL[:, None]], -1))
        bases.append(_finger_bases(np.stack([_CMC_ROW * HL, zero, _CMC_ACROSS[f] * HB], -1), vec))
    bases = np.stack(bases, 1)
    if side == "left":
        bases = MIRROR @ bases @ MIRROR
    return thumb, np.stack(fingers, 1), bases


def _hand_sizes(length, breadth):
    """``length``, ``breadth`` as float arrays ``(C,)``, or a ``ValueError``."""
    length = np.atleast_1d(np.asarray(length, float))
    breadth = np.atleast_1d(np.asarray(breadth, float))
    if length.ndim != 1 or length.shape != breadth.shape:
        raise ValueError(f"hand lengths and breadths must be (C,) each, got shapes {length.shape} and {breadth.shape}")
    bad = ~(np.isfinite(length) & np.isfinite(breadth)) | (length <= 0) | (breadth <= 0)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"hand length and breadth must be positive, got {length[i]}, {breadth[i]}")
    big = (length > 0.5) | (breadth > 0.3)
    if big.any():
        i = int(np.flatnonzero(big)[0])
        raise ValueError(f"hand size looks like millimetres, not metres: {length[i]}, {breadth[i]}")
    return length, breadth


def _check_rigid(T, what: str) -> None:
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4):
        raise ValueError(f"{what} must be a 4x4 transform, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{what} contains NaN or inf")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-5) or np.linalg.det(R) < 0:
        raise ValueError(f"{what} is not a proper rigid transform (rotation part is not orthonormal with det +1)")
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise ValueError(f"{what} must have bottom row [0, 0, 0, 1], got {T[3]}")


def _rigid(T) -> np.ndarray:
    """Per transform of ``T (k, 4, 4)`` (finite floats or not), whether ``_check_rigid``
    passes it: the same tests, all at once (a geometry's five bases one by one took most
    of building it, about 1 ms; a hand-size search builds hundreds)."""
    with np.errstate(invalid="ignore"):
        R = T[:, :3, :3]
        ortho = np.all(np.isclose(np.einsum("kji,kjl->kil", R, R), np.eye(3), atol=1e-5), axis=(1, 2))
        bottom = np.all(np.isclose(T[:, 3], [0.0, 0.0, 0.0, 1.0], atol=1e-9), axis=1)
        return np.all(np.isfinite(T), axis=(1, 2)) & ortho & ~(np.linalg.det(R) < 0) & bottom


@jax.tree_util.register_pytree_node_class
class HandGeometry:
    """Link lengths and base transforms of a 24-DoF hand.

    Attributes:
        thumb_lengths: ``(3,)`` thumb L1-L3 (Table II), metres.
        finger_lengths: ``(4, 4)`` index..little, each L4-L7 (Table I), metres.
        bases: ``(5, 4, 4)`` wrist-to-base transforms, fingers in ``FINGERS`` order.
        side: ``"right"`` or ``"left"`` (static).

    Build with ``default``, ``from_hand_size`` or ``from_lengths``. Leaves may carry
    leading batch axes when the geometry is used under ``jax.vmap``.
    """

    __slots__ = ("thumb_lengths", "finger_lengths", "bases", "side")

    def __init__(self, thumb_lengths, finger_lengths, bases, side: Side = "right"):
        if side not in SIDES:
            raise ValueError(f"side must be 'right' or 'left', got {side!r}")
        leaves = (thumb_lengths, finger_lengths, bases)
        if not any(is_traced(x) for x in leaves):
            tl = np.asarray(thumb_lengths, dtype=float)
            fl = np.asarray(finger_lengths, dtype=float)
            bs = np.asarray(bases, dtype=float)
            if tl.shape != (3,) or fl.shape != (4, 4) or bs.shape != (5, 4, 4):
                raise ValueError(
                    "HandGeometry needs thumb_lengths (3,), finger_lengths (4, 4), bases (5, 4, 4); "
                    f"got {tl.shape}, {fl.shape}, {bs.shape}"
                )
            for finger, L in zip(FINGERS, [tl, *fl]):
                if not np.all(np.isfinite(L)) or np.any(L <= 0):
                    raise ValueError(f"link lengths of the {finger} must be positive and finite (metres), got {L}")
                if np.any(L > 0.5):
                    raise ValueError(f"link lengths of the {finger} look like millimetres, not metres: {L}")
            for finger, T, ok in zip(FINGERS, bs, _rigid(bs)):
                if not ok:  # the message names what is wrong
                    _check_rigid(T, f"base transform of the {finger}")
        self.thumb_lengths = jnp.asarray(thumb_lengths)
        self.finger_lengths = jnp.asarray(finger_lengths)
        self.bases = jnp.asarray(bases)
        self.side = side

    # -- pytree --------------------------------------------------------------------
    def tree_flatten(self):
        return (self.thumb_lengths, self.finger_lengths, self.bases), self.side

    @classmethod
    def tree_unflatten(cls, side, leaves):
        obj = object.__new__(cls)  # no validation: leaves may be tracers or sentinels
        obj.thumb_lengths, obj.finger_lengths, obj.bases = leaves
        obj.side = side
        return obj

    # -- constructors --------------------------------------------------------------
    @classmethod
    def from_hand_size(cls, length: float, breadth: float, side: Side = "right") -> "HandGeometry":
        """Geometry from hand length (wrist crease to middle tip) and breadth, metres."""
        thumb, fingers, bases = _hand_size_leaves(*_hand_sizes(float(length), float(breadth)), side)
        return cls(thumb[0], fingers[0], bases[0], side)  # checks the side (and the rest)

    @classmethod
    def from_hand_sizes(cls, lengths, breadths, side: Side = "right") -> "HandGeometry":
        """A batch of ``C`` anthropometric hands (``from_hand_size`` of each length and
        breadth, ``(C,)`` metres): a geometry whose NumPy leaves carry a leading axis,
        ``(C, 3)``, ``(C, 4, 4)``, ``(C, 5, 4, 4)``, for ``jax.vmap`` or NumPy over
        candidate hands (a hand-size search). Built at once (one hand at a time, with
        its checks, costs about 0.5 ms); valid by construction, so not checked again."""
        return cls.from_arrays(*_hand_size_leaves(*_hand_sizes(lengths, breadths), side), side)  # checks the side

    @classmethod
    def default(cls, side: Side = "right") -> "HandGeometry":
        """An average adult hand (length 189.3 mm, breadth 85.0 mm)."""
        return cls.from_hand_size(DEFAULT_HAND_LENGTH, DEFAULT_HAND_BREADTH, side)

    @classmethod
    def from_hand_length(cls, length: float, side: Side = "right") -> "HandGeometry":
        """The average hand's proportions at hand ``length`` (metres): ``from_hand_size``
        with the breadth scaled by the same factor."""
        return cls.from_hand_size(length, float(length) * DEFAULT_HAND_BREADTH / DEFAULT_HAND_LENGTH, side)

    @classmethod
    def from_lengths(cls, lengths: Mapping, bases: Mapping | None = None, side: Side = "right") -> "HandGeometry":
        """Geometry from ``{finger: lengths}`` (3 for the thumb, 4 otherwise), metres.

        ``bases`` maps finger names to 4x4 wrist-to-base transforms; fingers not named
        keep the average hand's base (mirrored for a left hand).
        """
        if side not in SIDES:
            raise ValueError(f"side must be 'right' or 'left', got {side!r}")
        for name in lengths:
            finger_index(name)
        missing = [f for f in FINGERS if f not in lengths]
        if missing:
            raise ValueError(f"lengths are missing for: {', '.join(missing)}")
        for f in FINGERS:
            n = len(np.atleast_1d(lengths[f]))
            if n != N_LINKS[f]:
                raise ValueError(f"the {f} needs {N_LINKS[f]} link lengths, got {n}")
        default = np.asarray(cls.default(side).bases)
        base_arr = default.copy()
        for name, T in (bases or {}).items():
            T = np.asarray(T, dtype=float)
            _check_rigid(T, f"base transform of the {name}")
            base_arr[finger_index(name)] = T
        return cls(
            np.asarray(lengths["thumb"], dtype=float),
            np.stack([np.asarray(lengths[f], dtype=float) for f in FINGERS[1:]]),
            base_arr,
            side,
        )

    # -- accessors -----------------------------------------------------------------
    @classmethod
    def from_arrays(cls, thumb_lengths, finger_lengths, bases, side: Side = "right") -> "HandGeometry":
        """A geometry from its three leaves as they are (``(3,)``, ``(4, 4)``, ``(5, 4, 4)``,
        metres): no validation, so the values may be traced (a fit differentiating through
        the kinematics in its parameters)."""
        if side not in SIDES:
            raise ValueError(f"side must be 'right' or 'left', got {side!r}")
        return cls.tree_unflatten(side, (thumb_lengths, finger_lengths, bases))

    def link_lengths_mm(self) -> dict:
        """``{name: millimetres}`` for the 19 links, in ``LINK_NAMES`` order (concrete values)."""
        v = np.concatenate([np.asarray(self.thumb_lengths), np.asarray(self.finger_lengths).ravel()]) * 1000.0
        return dict(zip(LINK_NAMES, v.tolist()))

    def lengths(self, finger: str):
        """Link lengths of ``finger``: ``(3,)`` for the thumb, ``(4,)`` otherwise, metres."""
        i = finger_index(finger)
        return self.thumb_lengths if i == 0 else self.finger_lengths[..., i - 1, :]

    def base(self, finger: str):
        """Wrist-to-base transform of ``finger``, ``(4, 4)``."""
        return self.bases[..., finger_index(finger), :, :]

    def finger_length(self, finger: str):
        """Sum of the finger's link lengths (the unit of Table VI's percentage), metres."""
        return jnp.sum(self.lengths(finger), axis=-1)

    def finger_lengths_total(self):
        """``(5,)`` sum of link lengths per finger, ``FINGERS`` order, metres."""
        return jnp.concatenate(
            [jnp.sum(self.thumb_lengths, -1, keepdims=True), jnp.sum(self.finger_lengths, -1)], -1
        )

    def astype(self, dtype) -> "HandGeometry":
        """The same geometry with leaves cast to ``dtype`` (e.g. ``jnp.float32``)."""
        return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), self)

    def mirrored(self) -> "HandGeometry":
        """The mirror-image hand (right <-> left)."""
        M = jnp.asarray(MIRROR, self.bases.dtype)
        return HandGeometry.tree_unflatten(
            "left" if self.side == "right" else "right",
            (self.thumb_lengths, self.finger_lengths, M @ self.bases @ M),
        )

    # -- files (millimetres at the edge) -----------------------------------------
    def to_dict(self) -> dict:
        """JSON-ready dict; lengths and base translations in millimetres (labelled)."""
        bases = np.asarray(self.bases, dtype=float).copy()
        bases[:, :3, 3] *= 1000.0
        return {
            "side": self.side,
            "lengths_mm": {f: (np.asarray(self.lengths(f), float) * 1000.0).tolist() for f in FINGERS},
            "bases_translation_mm": {f: bases[i].tolist() for i, f in enumerate(FINGERS)},
        }

    @classmethod
    def from_dict(cls, d: Mapping) -> "HandGeometry":
        """Inverse of ``to_dict``; validates everything (units included: millimetres)."""
        if not isinstance(d, Mapping):
            raise ValueError(f"a hand geometry is a mapping with lengths_mm, got {type(d).__name__}")
        try:
            if not isinstance(d["lengths_mm"], Mapping):
                raise ValueError("lengths_mm must map each finger to its link lengths in mm")
            lengths = {}
            for f, v in d["lengths_mm"].items():
                try:
                    mm = np.asarray(v, float)
                except (TypeError, ValueError):
                    raise ValueError(f"lengths_mm[{f!r}] must be numbers (mm), got {v!r}") from None
                if mm.ndim != 1 or not np.all(np.isfinite(mm)) or np.any(mm < 0):
                    raise ValueError(f"lengths_mm[{f!r}] must be non-negative link lengths in mm, got {v!r}")
                if mm.max(initial=0.0) < 1.0:
                    raise ValueError(f"lengths_mm[{f!r}] = {mm.tolist()} look like metres; lengths_mm holds millimetres")
                if mm.max() > 300.0:
                    raise ValueError(f"lengths_mm[{f!r}] = {mm.tolist()} is no human finger (mm)")
                lengths[f] = mm / 1000.0
            bases = {}
            for f, T in d.get("bases_translation_mm", {}).items():
                T = np.asarray(T, float).copy()
                T[:3, 3] /= 1000.0
                bases[f] = T
            return cls.from_lengths(lengths, bases, d.get("side", "right"))
        except KeyError as e:
            raise ValueError(f"hand geometry file lacks the field {e}") from None

    def __repr__(self) -> str:
        try:
            mm = {f: np.round(np.asarray(self.lengths(f)) * 1000, 1).tolist() for f in FINGERS}
        except Exception:  # traced leaves
            mm = "traced"
        return f"HandGeometry(side={self.side!r}, lengths_mm={mm})"


def check_geometry(geometry) -> HandGeometry:
    """``geometry`` if it is a ``HandGeometry``; a clear ``TypeError`` otherwise."""
    if not isinstance(geometry, HandGeometry):
        raise TypeError(f"geometry must be a jaxhand.HandGeometry, got {type(geometry).__name__}")
    return geometry
