"""The 21 keypoints of the model (MediaPipe's order) and converters to other orders.

A keypoint is a joint centre or a fingertip, read off the one closed form of the chains
(``_markers._layout_points``: the origins of the DH frames at the link ends):

* ``wrist``: the wrist frame's origin (the wrist crease centre);
* ``thumb_cmc``: the thumb's base, on the TMC joint; ``thumb_mcp``, ``thumb_ip``,
  ``thumb_tip``: the ends of links L1, L2, L3;
* ``<finger>_mcp``: the end of the metacarpal link L4 (the MCP joint); ``_pip``, ``_dip``,
  ``_tip``: the ends of L5, L6, L7.

Other tools order and name the hand's points differently; ``KEYPOINT_ORDERS`` holds
each as a table of jaxhand keypoint names (``None`` where the model has no such point),
and ``convert_keypoints`` maps arrays between them.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Real

from ._compile import jit
from ._fk import _per_posture
from ._geometry import HandGeometry, check_geometry
from ._markers import _Layout, _layout_points, _points_of_layout
from ._names import FINGERS
from ._validate import check_angles, check_last_axes
from ._typing import KeypointOrder

KEYPOINT_NAMES: tuple[str, ...] = ("wrist", "thumb_cmc", "thumb_mcp", "thumb_ip", "thumb_tip") + tuple(
    f"{f}_{p}" for f in FINGERS[1:] for p in ("mcp", "pip", "dip", "tip"))
N_KEYPOINTS = len(KEYPOINT_NAMES)  # 21
KEYPOINT_INDEX = {name: i for i, name in enumerate(KEYPOINT_NAMES)}
# Which keypoints move with which finger's joints (the wrist and thumb_cmc move with none)
KEYPOINT_FINGER: tuple[int, ...] = (-1, -1, 0, 0, 0) + tuple(k for k in range(1, 5) for _ in range(4))

# MANO's 16 joints (wrist, then index, middle, little, ring, thumb, three each, in the
# order of the MANO layer's J_regressor) followed by the five tips in the common
# "thumb, index, middle, ring, little" convention of the MANO keypoint layers.
_MANO = (["wrist"]
         + [f"{f}_{p}" for f in ("index", "middle", "little", "ring") for p in ("mcp", "pip", "dip")]
         + ["thumb_cmc", "thumb_mcp", "thumb_ip"]
         + [f"{f}_tip" for f in FINGERS])
# Leap Motion (v2 skeletal API, the bones' joints): per finger carp, mcp, pip, dip, tip.
# Leap's thumb has a zero-length metacarpal, so its "carp" and "mcp" both lie on the TMC
# joint and its "pip" is the thumb's MCP (docs/keypoints.md argues the mapping). Leap
# gives no wrist point in its finger data; its finger "carp" points (the carpal ends of
# the metacarpals) are not model points.
_LEAP = []
for _f in FINGERS:
    if _f == "thumb":
        _LEAP += [None, "thumb_cmc", "thumb_mcp", "thumb_ip", "thumb_tip"]
    else:
        _LEAP += [None, f"{_f}_mcp", f"{_f}_pip", f"{_f}_dip", f"{_f}_tip"]

KEYPOINT_ORDERS: dict[str, tuple[str | None, ...]] = {
    "jaxhand": KEYPOINT_NAMES,
    "mediapipe": KEYPOINT_NAMES,  # the model's order is MediaPipe's
    "openpose": KEYPOINT_NAMES,  # OpenPose's 21 hand points are ordered as MediaPipe's
    "mano": tuple(_MANO),
    "leap": tuple(_LEAP),
}
LEAP_POINT_NAMES: tuple[str, ...] = tuple(f"{f}_{p}" for f in FINGERS for p in ("carp", "mcp", "pip", "dip", "tip"))


def _order(name: str) -> tuple:
    try:
        return KEYPOINT_ORDERS[name]
    except KeyError:
        raise ValueError(f"unknown keypoint order {name!r}; known: {', '.join(KEYPOINT_ORDERS)}") from None


def convert_keypoints(points: Real[ArrayLike, "*batch n_source 3"], source: KeypointOrder,
                      target: KeypointOrder = "jaxhand") -> Float[ArrayLike, "*batch n_target 3"]:
    """Reorder keypoints ``(*, n_source, 3)`` from one tool's order to another's.

    Orders are the tables of ``KEYPOINT_ORDERS`` (``"mediapipe"``, ``"openpose"``,
    ``"mano"`` (16 joints + 5 tips), ``"leap"`` (5 fingers x carp, mcp, pip, dip, tip)).
    A target point the source does not have is NaN (a missing point, which
    ``fit_keypoints`` skips); source points the target has no place for are dropped.
    Works on NumPy and JAX arrays alike; units are untouched.
    """
    src, dst = _order(source), _order(target)
    shape = np.shape(points)
    if len(shape) < 2 or shape[-2] != len(src) or shape[-1] != 3:
        raise ValueError(f"{source} keypoints must have shape (..., {len(src)}, 3), got {tuple(shape)}")
    where = {name: i for i, name in enumerate(src) if name is not None}
    xp = jnp if isinstance(points, jax.Array) else np
    points = xp.asarray(points)
    if not xp.issubdtype(points.dtype, xp.floating):
        points = points.astype(float)
    nan = xp.full(shape[:-2] + (3,), np.nan, points.dtype)
    cols = [points[..., where[name], :] if name in where else nan for name in dst]
    return xp.stack(cols, axis=-2)


# the points of the 21: the wrist and thumb base fixed in the wrist frame, then the origins
# of the DH frames at the link ends: the thumb's MCP, IP, tip (its frames 1-3), a
# finger's MCP, PIP, DIP, tip (frames 0, 2, 3, 4)
KEYPOINT_LAYOUT = _Layout((0, 1), (2, 3, 4), tuple(tuple(range(5 + 4 * k, 9 + 4 * k)) for k in range(4)),
                          ((1, 2, 3), (0, 2, 3, 4)), N_KEYPOINTS)


def _keypoint_shared_model(bases, xp=jnp):
    """``(2, 3)`` the keypoints fixed in the wrist frame: the wrist (its origin) and the
    thumb's base. ``xp``: NumPy for an eager solver call (nothing dispatched)."""
    return xp.stack([xp.zeros(3, bases.dtype), bases[0, :3, 3]])


def _keypoints_from_angles(thumb_lengths, finger_lengths, bases, q, side):
    """``(..., 24)`` -> ``(..., 21, 3)``: the closed form's link ends in the wrist frame."""
    return _layout_points(thumb_lengths, finger_lengths, bases, q, side, KEYPOINT_LAYOUT,
                          _keypoint_shared_model(bases), None)


@functools.partial(jit, static_argnames=("side",))
def _keypoints_core(thumb_lengths, finger_lengths, bases, q, side):
    """``keypoints``' program: ``_keypoints_from_angles`` (the solvers' XLA form), float32
    on CPU through the native kernel (``_markers._points_of_layout``)."""
    return _points_of_layout(thumb_lengths, finger_lengths, bases, q, side, KEYPOINT_LAYOUT,
                             _keypoint_shared_model(bases), None)


def keypoints(geometry: HandGeometry, q: Real[ArrayLike, "*batch 24"]) -> Float[Array, "*batch 21 3"]:
    """The 21 keypoints of ``KEYPOINT_NAMES`` in the wrist frame: ``q (*, 24)`` joint
    angles (radians) of the hand ``geometry`` -> ``(*, 21, 3)`` metres, in the dtype of
    ``q``. ``keypoints(g, q)[..., [4, 8, 12, 16, 20], :]`` are ``fingertip_positions(g,
    q)``.
    """
    check_geometry(geometry)
    q = check_angles(q, host=True)  # NumPy stays NumPy up to the compiled call
    return _per_posture(_keypoints_core, geometry, q)


# consecutive keypoints joined by a link of the model: (parent, child, link name)
BONES: tuple[tuple[str, str, str], ...] = (
    ("thumb_cmc", "thumb_mcp", "thumb_L1"), ("thumb_mcp", "thumb_ip", "thumb_L2"), ("thumb_ip", "thumb_tip", "thumb_L3"),
) + tuple((f"{f}_{a}", f"{f}_{b}", f"{f}_L{n}") for f in FINGERS[1:]
          for a, b, n in (("mcp", "pip", 5), ("pip", "dip", 6), ("dip", "tip", 7)))


def bone_lengths(points: Real[ArrayLike, "*batch 21 3"]) -> Float[np.ndarray, "*batch 15"]:
    """``(*, 21, 3)`` keypoints -> ``(*, 15)`` distances along ``BONES`` (same unit; NaN
    where a point is missing). For a model hand these are its link lengths."""
    points = check_last_axes(np.asarray(points, float), (21, 3), "points", "21 keypoints", host=True)
    a = np.asarray(points)
    i = [KEYPOINT_INDEX[p] for p, _c, _n in BONES]
    j = [KEYPOINT_INDEX[c] for _p, c, _n in BONES]
    return np.linalg.norm(a[..., j, :] - a[..., i, :], axis=-1)


@functools.lru_cache(maxsize=1)
def _middle_fractions() -> float:
    from ._geometry import _PHALANX_FRACTIONS

    return float(sum(_PHALANX_FRACTIONS["middle"]))


def estimate_hand_length(points: Real[ArrayLike, "*batch 21 3"]) -> float:
    """Hand length (wrist crease to middle fingertip, the unit of ``points``) from
    keypoints ``(*, 21, 3)``: the median over frames of the wrist-to-middle-MCP distance
    plus the middle finger's three phalanges, or, without a wrist point, the phalanges
    over their anthropometric fraction of hand length. NaN when neither is measurable."""
    a = np.asarray(points, float).reshape(-1, 21, 3)
    k = KEYPOINT_INDEX
    phal = (np.linalg.norm(a[:, k["middle_pip"]] - a[:, k["middle_mcp"]], axis=-1)
            + np.linalg.norm(a[:, k["middle_dip"]] - a[:, k["middle_pip"]], axis=-1)
            + np.linalg.norm(a[:, k["middle_tip"]] - a[:, k["middle_dip"]], axis=-1))
    palm = np.linalg.norm(a[:, k["middle_mcp"]] - a[:, k["wrist"]], axis=-1)
    with_wrist = palm + phal
    if np.isfinite(with_wrist).any():
        return float(np.nanmedian(with_wrist))
    if np.isfinite(phal).any():
        return float(np.nanmedian(phal) / _middle_fractions())
    return float("nan")
