"""jaxhand: a differentiable, batched 24-DoF model of the human hand in JAX.

Spec: Cobos, Ferre et al., "Efficient Human Hand Kinematics for Manipulation Tasks"
(IROS 2008). Radians and metres throughout the API.
"""

from ._fk import (
    fingertip_poses,
    fingertip_positions,
    forward_kinematics,
    skeleton_points,
)
from ._geometry import HandGeometry
from ._limits import JointLimits, joint_limits, limits_table_deg, named_posture, resting_prior
from ._names import FINGER_SLICES, FINGERS, JOINT_NAMES, LINK_NAMES, finger_index, joint_index
from ._native_kernel import NativeKernelStatus, native_kernel_status
from ._jacobian import fingertip_jacobian
from ._validate import value_checks
from ._compile import jit
from ._typing import Grasp, KeypointFormat, KeypointOrder, LimitKind, OnBadRow, Projection, Side

__version__ = "0.1.0"

__all__ = [
    "FINGERS",
    "FINGER_SLICES",
    "JOINT_NAMES",
    "LINK_NAMES",
    "HandGeometry",
    "JointLimits",
    "NativeKernelStatus",
    "finger_index",
    "fingertip_jacobian",
    "fingertip_poses",
    "fingertip_positions",
    "forward_kinematics",
    "joint_index",
    "joint_limits",
    "limits_table_deg",
    "named_posture",
    "resting_prior",
    "native_kernel_status",
    "skeleton_points",
    "value_checks",
    "jit",
]

# the mode arguments' Literal types, for annotating code that passes them on
__all__ += ["Grasp", "KeypointFormat", "KeypointOrder", "LimitKind", "OnBadRow", "Projection", "Side"]

from ._couplings import CouplingTable, Relation, coupling_table  # noqa: E402
from ._error import FingertipError, fingertip_error  # noqa: E402
from ._reduced import (  # noqa: E402
    Reconstruction,
    ReducedDescription,
    greedy_joint_order,
    reconstruct,
    reduced_description,
)

__all__ += [
    "CouplingTable",
    "FingertipError",
    "Reconstruction",
    "ReducedDescription",
    "Relation",
    "coupling_table",
    "fingertip_error",
    "greedy_joint_order",
    "reconstruct",
    "reduced_description",
]

from .io import Recording, RecordingError, load_recording, load_session, read_postures, write_recording  # noqa: E402

from ._report import PAPER_TABLE_VI  # noqa: E402

__all__ += ["PAPER_TABLE_VI"]

__all__ += ["Recording", "RecordingError", "load_recording", "load_session", "read_postures", "write_recording"]

from ._ik_analytic import AnalyticIKResult, analytic_ik  # noqa: E402
from ._ik_solve import RESULT_NAMES, IKResult, solve_ik  # noqa: E402

__all__ += ["AnalyticIKResult", "IKResult", "RESULT_NAMES", "analytic_ik", "solve_ik"]

from ._realtime import RealTimeHand  # noqa: E402

__all__ += ["RealTimeHand"]

from ._least_squares import LeastSquaresSolution, least_squares  # noqa: E402

__all__ += ["LeastSquaresSolution", "least_squares"]

from ._bucket import bucket_size  # noqa: E402
from ._ik_points import KeypointSolution, solve_keypoints, solve_markers  # noqa: E402
from ._markers import SEGMENTS, MarkerSet, marker_jacobian, marker_positions  # noqa: E402
from ._keypoints import (  # noqa: E402
    BONES,
    KEYPOINT_NAMES,
    KEYPOINT_ORDERS,
    bone_lengths,
    convert_keypoints,
    estimate_hand_length,
    keypoints,
)

__all__ += ["MarkerSet", "SEGMENTS", "marker_jacobian", "marker_positions", "solve_markers"]
__all__ += ["BONES", "bucket_size", "KEYPOINT_NAMES", "KEYPOINT_ORDERS", "KeypointSolution", "bone_lengths", "convert_keypoints",
            "estimate_hand_length", "keypoints", "solve_keypoints"]

from ._batch import IKFileSummary, ReconstructionSummary, reconstruct_file, solve_ik_file  # noqa: E402

__all__ += ["IKFileSummary", "ReconstructionSummary", "reconstruct_file", "solve_ik_file"]
