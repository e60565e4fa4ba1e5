"""The mode arguments of the public API as ``Literal`` types (what a type checker and a
reader see; the functions still check the value at run time and name the choices)."""

from typing import Literal

Side = Literal["right", "left"]
LimitKind = Literal["active", "passive"]
Grasp = Literal["circular", "prismatic"]
Projection = Literal["lstsq", "select"]
OnBadRow = Literal["stop", "skip"]
KeypointFormat = Literal["mediapipe", "leap", "csv", "npy"]
KeypointOrder = Literal["jaxhand", "mediapipe", "openpose", "mano", "leap"]
