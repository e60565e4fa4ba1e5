"""Reduced hand descriptions: k independent joints and a linear map to all 24.

``q = A z + b``: ``A`` is ``(24, k)``, ``b`` ``(24,)``; rows of independent joints are
unit rows. Built from a coupling table (relations resolved transitively, e.g.
``thumb_tmc_flex = 11/10 * 4/3 * thumb_ip_flex``) or fitted to recordings by least squares.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Real

from ._bucket import call_bucketed
from ._compile import jit
from ._couplings import NINE_DOF_NAMES, SIX_DOF_NAMES, SIX_DOF_RELATIONS, CouplingTable, coupling_table
from ._error import FingertipError, _error_assemble, _error_columns, native_errors
from ._geometry import HandGeometry, check_geometry
from ._limits import JointLimits, joint_limits
from ._names import JOINT_NAMES, N_JOINTS, joint_index
from ._validate import any_traced, as_float_array, check_angle_maxima, check_angles, largest_abs_angle
from ._typing import Projection

PRESETS = ("circular-9", "prismatic-9", "circular-6", "prismatic-6")
DESCRIPTION_FORMAT = "jaxhand-description"


@jax.tree_util.register_pytree_node_class
class ReducedDescription:
    """A k-DoF description of the 24-DoF hand.

    Attributes:
        names: the k independent joint names, in ``JOINT_NAMES`` order.
        matrix: ``(24, k)`` map from ``z`` to ``q``.
        offset: ``(24,)`` radians.
        name: a label (``"circular-9"``, ``"fitted-5"``...).
    """

    def __init__(self, names: Sequence[str], matrix, offset=None, name: str = "custom"):
        names = tuple(names)
        idx = [joint_index(n) for n in names]
        if len(set(idx)) != len(idx):
            raise ValueError("independent joint names repeat")
        if idx != sorted(idx):
            raise ValueError("independent joint names must be in JOINT_NAMES order")
        A = np.asarray(matrix, dtype=float)
        if A.shape != (N_JOINTS, len(names)):
            raise ValueError(f"matrix must be (24, {len(names)}), got {A.shape}")
        b = np.zeros(N_JOINTS) if offset is None else np.asarray(offset, dtype=float)
        if b.shape != (N_JOINTS,) or not np.all(np.isfinite(A)) or not np.all(np.isfinite(b)):
            raise ValueError("offset must be (24,) and everything finite")
        if not np.allclose(A[idx], np.eye(len(idx))) or not np.allclose(b[idx], 0.0):
            raise ValueError("rows of the independent joints must be unit rows with zero offset")
        self.names, self.name = names, name
        self.matrix, self.offset = jnp.asarray(A), jnp.asarray(b)
        self.pinv = jnp.asarray(np.linalg.pinv(A))
        self.indices = np.asarray(idx)

    def tree_flatten(self):
        return (self.matrix, self.offset, self.pinv), (self.names, self.name)

    @classmethod
    def tree_unflatten(cls, aux, leaves):
        obj = object.__new__(cls)
        obj.matrix, obj.offset, obj.pinv = leaves
        obj.names, obj.name = aux
        obj.indices = np.asarray([joint_index(n) for n in obj.names])
        return obj

    @property
    def k(self) -> int:
        return len(self.names)

    def __repr__(self) -> str:
        return f"ReducedDescription({self.name!r}, k={self.k}, names={list(self.names)})"

    # -- construction ---------------------------------------------------------------
    @classmethod
    def from_table(cls, table: CouplingTable, name: str | None = None) -> "ReducedDescription":
        """Independent joints: those no relation drives. Chains are resolved transitively."""
        names = table.independents
        col = {n: i for i, n in enumerate(names)}
        A = np.zeros((N_JOINTS, len(names)))
        b = np.zeros(N_JOINTS)
        for j, joint in enumerate(JOINT_NAMES):
            ratio, off, cur = 1.0, 0.0, joint
            while (r := table.relation_for(cur)) is not None:
                off += ratio * r.offset
                ratio *= r.ratio
                cur = r.independent
            A[j, col[cur]] = ratio
            b[j] = off
        return cls(names, A, b, name or table.name)

    @classmethod
    def fit(cls, q, names: Sequence[str], offset: bool = True, name: str | None = None) -> "ReducedDescription":
        """Least-squares map from the chosen independent joints to the rest.

        ``q`` is ``(N, 24)`` radians (frames with NaN are left out). A chosen joint that
        never moves in the data, or one that is a linear function of the others, adds
        nothing to the map: its column is left at zero for the other joints (the
        minimum-norm solution) and a warning names it, instead of refusing the whole
        description. Raises on too few frames or an unknown name.
        """
        import warnings

        q = np.asarray(q, dtype=float).reshape(-1, N_JOINTS)
        wanted = set(names)
        for n in wanted:
            joint_index(n)
        names = tuple(n for n in JOINT_NAMES if n in wanted)
        idx = [joint_index(n) for n in names]
        q = q[np.all(np.isfinite(q), axis=1)]
        k = len(idx)
        if q.shape[0] < k + 2:
            raise ValueError(f"need more than {k + 1} frames with every joint finite to fit a {k}-DoF map, "
                             f"got {q.shape[0]}")
        Z = q[:, idx]
        still = [i for i in range(k) if np.std(Z[:, i]) < 1e-9]
        if still:
            warnings.warn(f"independent joint(s) never move in the data: {', '.join(names[i] for i in still)}; "
                          "they map to themselves only", UserWarning, stacklevel=2)
        moving = [i for i in range(k) if i not in still]
        X = np.hstack([Z[:, moving], np.ones((len(q), 1))]) if offset else Z[:, moving]
        if np.linalg.matrix_rank(X) < X.shape[1]:
            warnings.warn("independent joints are linearly dependent in the data: the map uses the minimum-norm "
                          "solution", UserWarning, stacklevel=2)
        W, *_ = np.linalg.lstsq(X, q, rcond=None)
        A = np.zeros((N_JOINTS, k))
        A[:, moving] = W[: len(moving)].T
        b = W[len(moving)].copy() if offset else np.zeros(N_JOINTS)
        A[idx], b[idx] = np.eye(k), 0.0
        return cls(names, A, b, name or f"fitted-{k}")

    # -- files ---------------------------------------------------------------------
    def to_dict(self) -> dict:
        """JSON-ready: the matrix is unitless, the offset in degrees."""
        return {"format": DESCRIPTION_FORMAT, "version": 1, "name": self.name, "names": list(self.names),
                "joint_names": list(JOINT_NAMES), "matrix": np.asarray(self.matrix).tolist(),
                "offset_deg": np.degrees(np.asarray(self.offset)).tolist()}

    @classmethod
    def from_dict(cls, d) -> "ReducedDescription":
        if not isinstance(d, dict) or d.get("format") != DESCRIPTION_FORMAT or d.get("version") != 1:
            raise ValueError(f"not a version-1 {DESCRIPTION_FORMAT}")
        if list(d.get("joint_names", JOINT_NAMES)) != list(JOINT_NAMES):
            raise ValueError("description joint order differs from JOINT_NAMES")
        try:
            return cls(d["names"], d["matrix"], np.radians(np.asarray(d["offset_deg"], float)), str(d.get("name", "custom")))
        except KeyError as e:
            raise ValueError(f"description lacks the field {e}") from None

    def save(self, path, extra: dict | None = None) -> None:
        """Write the description (and ``extra`` fields, e.g. a fit report) atomically."""
        import json

        from .io import atomic_output

        with atomic_output(path) as fh:
            json.dump({**self.to_dict(), **(extra or {})}, fh, indent=2, default=float)

    @classmethod
    def load(cls, path) -> "ReducedDescription":
        """A description file, or a ``jaxhand fit-couplings`` output (its fitted table)."""
        from .io import read_json

        d = read_json(path, "description")
        if isinstance(d, dict) and d.get("format") == DESCRIPTION_FORMAT:
            try:
                return cls.from_dict(d)
            except ValueError as e:
                raise ValueError(f"{path}: {e}") from None
        if isinstance(d, dict) and isinstance(d.get("table"), dict) and "relations" in d["table"]:
            try:
                table = CouplingTable.from_dict(d["table"])
            except (TypeError, ValueError) as e:
                raise ValueError(f"{path}: its coupling table is invalid ({e})") from None
            return cls.from_table(table, table.name)
        raise ValueError(f"{path}: neither a {DESCRIPTION_FORMAT} file nor a fit-couplings output (no 'table')")

    # -- maps -----------------------------------------------------------------------
    def expand(self, z: Real[ArrayLike, "*batch k"]) -> Float[Array, "*batch 24"]:
        """``z (*, k)`` radians -> ``q (*, 24)`` radians."""
        z = as_float_array(z, "z", host=True)  # NumPy stays NumPy up to the compiled call
        if z.ndim == 0 or z.shape[-1] != self.k:
            raise ValueError(f"z must have shape (..., {self.k}) for {self.name}, got {tuple(z.shape)}")
        # a stream of batch sizes compiles one program per bucket (call_bucketed)
        return call_bucketed(lambda x: _expand(self, x), (z,), ((self.k,),), any_traced(z, self.matrix))

    def project(self, q: Real[ArrayLike, "*batch 24"], method: Projection = "lstsq") -> Float[Array, "*batch k"]:
        """``q (*, 24)`` -> ``z (*, k)``: least-squares inverse, or ``"select"`` (read the joints)."""
        q = check_angles(q, host=True)
        if method not in ("lstsq", "select"):
            raise ValueError(f"method must be 'lstsq' or 'select', got {method!r}")
        return call_bucketed(lambda x: _project(self, x, method), (q,), ((N_JOINTS,),), any_traced(q, self.matrix))


def _expand_affine(desc, z, xp=jnp):
    """``q = A z + offset`` in the dtype of ``z``; ``xp`` NumPy for NumPy arrays
    (``RealTimeHand``), ``jax.numpy`` otherwise."""
    A = xp.asarray(desc.matrix).astype(z.dtype)
    return z @ A.T + xp.asarray(desc.offset).astype(z.dtype).reshape((1,) * (z.ndim - 1) + (-1,))


def _project_affine(desc, q, xp=jnp):
    """``z = pinv(A) (q - offset)``, the least-squares inverse of ``_expand_affine``."""
    offset = xp.asarray(desc.offset).astype(q.dtype).reshape((1,) * (q.ndim - 1) + (-1,))
    return (q - offset) @ xp.asarray(desc.pinv).astype(q.dtype).T


_expand = jit(_expand_affine, static_argnames="xp")
_project_lstsq = jit(_project_affine, static_argnames="xp")


_select = jit(lambda desc, q: q[..., desc.indices])


def _project(desc, q, method):
    return _select(desc, q) if method == "select" else _project_lstsq(desc, q)


def reduced_description(name) -> ReducedDescription:
    """A preset (``"circular-9"``, ``"prismatic-9"``, ``"circular-6"``, ``"prismatic-6"``), or
    the path of a description file (``jaxhand fit-description``, ``ReducedDescription.save``)
    or of a ``jaxhand fit-couplings`` output, whose fitted table gives the description."""
    if isinstance(name, ReducedDescription):
        return name
    if str(name) in PRESETS:
        grasp, k = str(name).split("-")
        table = coupling_table(grasp)
        if k == "6":
            table = table + SIX_DOF_RELATIONS
        desc = ReducedDescription.from_table(table, str(name))
        expected = NINE_DOF_NAMES if k == "9" else SIX_DOF_NAMES
        assert desc.names == expected, (desc.names, expected)
        return desc
    from pathlib import Path

    if str(name).lower().endswith(".json") or Path(name).is_file():
        return ReducedDescription.load(name)
    raise ValueError(f"unknown description {str(name)!r}; expected one of {', '.join(PRESETS)} or a description "
                     "JSON file")


def greedy_joint_order(q, k_max: int = N_JOINTS, candidates: Sequence[str] | None = None) -> list[str]:
    """Independent joints chosen one at a time, each minimising the joint-space residual
    (sum of squares, radians) of the fitted map: the order behind an error-versus-k curve.

    Works on the ``24 x 24`` covariance (``RSS(S) = tr C - tr(C_.S C_SS^-1 C_S.)``), so
    its cost does not grow with the number of frames. Frames with NaN are left out;
    ``candidates`` restricts the joints it may choose (default: every joint that moves).
    """
    q = np.asarray(q, dtype=float).reshape(-1, N_JOINTS)
    q = q[np.all(np.isfinite(q), axis=1)]
    qc = q - q.mean(0)
    C = qc.T @ qc
    allowed = set(range(N_JOINTS)) if candidates is None else {joint_index(n) for n in candidates}
    moving = [j for j in range(N_JOINTS) if j in allowed and np.std(q[:, j]) > 1e-9]
    chosen: list[int] = []
    for _ in range(min(k_max, len(moving))):
        best, best_rss = None, np.inf
        for j in moving:
            if j in chosen:
                continue
            S = chosen + [j]
            Css = C[np.ix_(S, S)]
            if np.linalg.matrix_rank(Css) < len(S):
                continue  # a linear function of joints already chosen adds nothing
            rss = float(np.trace(C) - np.trace(C[:, S] @ np.linalg.solve(Css, C[S, :])))
            if rss < best_rss:
                best, best_rss = j, rss
        if best is None:
            break
        chosen.append(best)
    return [JOINT_NAMES[j] for j in chosen]


class Reconstruction(NamedTuple):
    """Result of ``reconstruct``: ``q (*, 24)``, ``error`` (FingertipError), ``within_limits (*,)``
    and ``valid (*,)`` (the input posture was finite; a NaN posture, e.g. a frame a glove
    dropped, gives NaN outputs and ``valid`` False without failing the batch)."""

    q: jax.Array
    error: FingertipError
    within_limits: jax.Array
    valid: jax.Array


def _map_structure(desc: ReducedDescription):
    """The static structure of a description's map where each joint follows at most one
    independent joint (a coupling table's description, every preset's): per joint row,
    ``"unit"`` for an exact unit row with zero offset (an independent joint), else the
    column of its one nonzero entry, ``(k,)``, or ``()`` for a constant joint. ``None``
    for any other map (a fitted one's rows are dense: the products are as fast) and
    under a trace."""
    if any_traced(desc.matrix, desc.offset):
        return None
    kept = getattr(desc, "_structure", None)  # (matrix, offset, structure) of an earlier call
    if kept is not None and kept[0] is desc.matrix and kept[1] is desc.offset:
        return kept[2]
    A, b = np.asarray(desc.matrix), np.asarray(desc.offset)
    nonzero = A != 0
    if (nonzero.sum(1) > 1).any():
        structure = None
    else:
        col = np.where(nonzero.any(1), nonzero.argmax(1), -1)
        k = np.arange(len(desc.indices))
        unit = np.zeros(N_JOINTS, bool)
        unit[desc.indices] = (col[desc.indices] == k) & (A[desc.indices, k] == 1.0) & (b[desc.indices] == 0.0)
        structure = tuple("unit" if unit[j] else ((int(col[j]),) if col[j] >= 0 else ()) for j in range(N_JOINTS))
    desc._structure = (desc.matrix, desc.offset, structure)
    return structure


@functools.partial(jit, static_argnames=("side", "method", "structure"))
def _reconstruct_step(thumb_lengths, finger_lengths, bases, desc, lower, upper, q, side, method, structure=None):
    """Everything per element, on contiguous joint rows ``(24, N)``; the per-finger errors
    come back unstacked (``_error_assemble`` stacks them in a second compiled step).

    ``structure``: ``_map_structure(desc)``, or ``None`` (dense products). With it, the
    same numbers in less time (docs/benchmarks.md): each joint's reconstruction is one
    scaled column (the dense rows add exact zeros), the joint-major one for the chain
    row by row and the frame-major one a gather instead of a matrix product, and under
    ``"select"`` an independent joint's is its input column itself, whose sines and
    cosines the chain shares with the input's."""
    lead = q.shape[:-1]
    dtype = q.dtype
    flat = q.reshape(-1, N_JOINTS)
    A, off = desc.matrix.astype(dtype), desc.offset.astype(dtype)
    refT = flat.T
    select = method == "select"
    z = flat[:, desc.indices] if select else _project_affine(desc, flat)
    if structure is None:
        q_rec = z @ A.T + off[None, :]
        recT = A @ z.T + off[:, None]  # the same numbers, joint-major for the chain
        rec_cols = [recT[i] for i in range(N_JOINTS)]
    else:
        zT = [refT[j] for j in desc.indices] if select else list(z.T)
        own = {int(j): k for k, j in enumerate(desc.indices)}
        # under "select" zT holds the input's own rows: an independent joint's is its input
        rec_cols = [zT[own[j]] if row == "unit"
                    else (A[j, row[0]] * zT[row[0]] + off[j] if row else jnp.full(flat.shape[:1], off[j]))
                    for j, row in enumerate(structure)]
        one, zero = jnp.ones((), dtype), jnp.zeros((), dtype)
        src = np.asarray([own[j] if row == "unit" else (row[0] if row else 0) for j, row in enumerate(structure)])
        scale = jnp.stack([one if row == "unit" else (A[j, row[0]] if row else zero) for j, row in enumerate(structure)])
        picked = flat[:, desc.indices[src]] if select else z[:, src]
        q_rec = picked * scale[None, :] + off[None, :]
    tol = 1e-6
    lo, hi = lower.astype(dtype) - tol, upper.astype(dtype) + tol
    within = functools.reduce(jnp.logical_and, [(c >= lo[j]) & (c <= hi[j]) for j, c in enumerate(rec_cols)])
    native = native_errors(dtype)
    if structure is not None:
        # The dense product's zero entries meet a missing (NaN) or, checks off, infinite
        # independent value as 0 * nan = nan: every other joint of the frame is NaN there,
        # and then every fingertip error and the limit check. The same here, so that both
        # paths give the same numbers for any input (a traced map takes the dense one).
        n_bad = functools.reduce(jnp.add, [(~jnp.isfinite(c)).astype(jnp.int32) for c in zT])
        own_bad = ~jnp.isfinite(picked) & np.asarray([row != () for row in structure])[None, :]
        nan = jnp.asarray(jnp.nan, dtype)
        q_rec = jnp.where(n_bad[:, None] - own_bad.astype(jnp.int32) > 0, nan, q_rec)
        within = within & (n_bad == 0)
    # the native kernel reads the rows (q_rec masked: its fingers are NaN where the map's
    # are); the XLA chain the columns, the errors masked after it (else XLA recomputes
    # the mask, through a transpose of q, in each of the ten outputs' loops)
    mm, pct = _error_columns(thumb_lengths, finger_lengths, bases, [refT[i] for i in range(N_JOINTS)], rec_cols,
                             side, rows=(flat, q_rec) if native else None)
    if structure is not None and not native:
        mm, pct = (tuple(jnp.where(n_bad > 0, nan, x) for x in xs) for xs in (mm, pct))
    # the input's finiteness from the chain's columns: fused with it, not a second pass over q
    valid = functools.reduce(jnp.logical_and, [jnp.isfinite(refT[i]) for i in range(N_JOINTS)])
    abs_max = largest_abs_angle([refT[i] for i in range(N_JOINTS)])  # the input checks' figure, the same pass
    return (q_rec.reshape(lead + (N_JOINTS,)), tuple(m.reshape(lead) for m in mm), tuple(x.reshape(lead) for x in pct),
            (within & valid).reshape(lead), valid.reshape(lead), abs_max.reshape(lead))


def _reconstruct_jit(thumb_lengths, finger_lengths, bases, desc, lower, upper, q, side, method, structure=None):
    """``(Reconstruction, each posture's largest |angle| (check_angle_maxima))``."""
    q_rec, mm, pct, within, valid, abs_max = _reconstruct_step(thumb_lengths, finger_lengths, bases, desc, lower,
                                                               upper, q, side, method, structure)
    # the errors stacked in a second compiled step (``_error_assemble``); the other outputs
    # stay out of it: an array a program passes through is copied (q_rec: 1 ms at 1e5)
    return Reconstruction(q_rec, _error_assemble(mm, pct), within, valid), abs_max


def reconstruct(geometry: HandGeometry, description: ReducedDescription | str, q: Real[ArrayLike, "*batch 24"],
                method: Projection = "select",
                limits: JointLimits | None = None) -> Reconstruction:
    """Reduce postures ``q (*, 24)`` to a description and expand them back.

    ``method="select"`` reads the independent joints (what a reduced sensor set gives);
    ``"lstsq"`` uses the least-squares projection. Returns the reconstruction, its
    fingertip error against ``q`` and whether each reconstructed posture is within
    ``limits`` (active Table III ranges by default): out-of-range results are reported,
    not clipped. float32 on CPU: the errors are the native kernel's (``fingertip_error``).
    """
    check_geometry(geometry)
    if isinstance(description, str):
        description = reduced_description(description)
    if method not in ("lstsq", "select"):
        raise ValueError(f"method must be 'lstsq' or 'select', got {method!r}")
    traced = any_traced(q, geometry.thumb_lengths, geometry.finger_lengths, geometry.bases, description.matrix)
    # eagerly the value checks read each posture's largest |angle| from the compiled step
    # (0.5-0.6 ms of a pass over q at 1e5 saved); traced, they are the usual error_if
    q = check_angles(q, allow_missing=True, host=True, values=traced)
    limits = limits or joint_limits("active")
    args = (geometry.thumb_lengths, geometry.finger_lengths, geometry.bases, description, limits.lower, limits.upper)
    structure = _map_structure(description)
    out, abs_max = call_bucketed(lambda flat: _reconstruct_jit(*args, flat, geometry.side, method, structure), (q,),
                                 ((N_JOINTS,),), traced)
    if not traced:
        check_angle_maxima(abs_max)
    return out
