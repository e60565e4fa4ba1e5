"""jaxhand: a differentiable, batched 24-DoF model of the human hand in JAX.

Spec: Cobos, Ferre et al., "Efficient Human Hand Kinematics for Manipulation Tasks"
(IROS 2008). Radians and metres throughout the API.
"""

from ._fk import (
    dh_transform,
    fingertip_jacobian,
    fingertip_poses,
    fingertip_positions,
    forward_kinematics,
    skeleton_points,
)
from ._geometry import HandGeometry
from ._limits import JointLimits, joint_limits, limits_table_deg, named_posture
from ._names import FINGER_SLICES, FINGERS, JOINT_NAMES, finger_index, joint_index

__version__ = "0.1.0"

__all__ = [
    "FINGERS",
    "FINGER_SLICES",
    "JOINT_NAMES",
    "HandGeometry",
    "JointLimits",
    "dh_transform",
    "finger_index",
    "fingertip_jacobian",
    "fingertip_poses",
    "fingertip_positions",
    "forward_kinematics",
    "joint_index",
    "joint_limits",
    "limits_table_deg",
    "named_posture",
    "skeleton_points",
]
