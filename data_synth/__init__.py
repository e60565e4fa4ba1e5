"""data_synth: synthetic users, grasp recordings and a CyberGlove model with known ground truth.

Every fit in this project is shown to recover a known truth on this data first.
"""

from ._emulator import FAULTS, GloveEmulator
from jaxhand.glove import SENSORS_18, SENSORS_22, joint_to_sensor_matrix, sensor_names

from ._glove_model import CyberGloveModel
from ._markers import marker_positions
from ._session import synthesize_recording, synthesize_session
from ._trajectories import GRASP_KINDS, GraspRecording, grasp_recording
from ._users import ANSUR, SyntheticUser, sample_users

__all__ = [
    "ANSUR", "FAULTS", "GloveEmulator", "GRASP_KINDS", "SENSORS_18", "SENSORS_22", "CyberGloveModel", "GraspRecording", "SyntheticUser",
    "grasp_recording", "joint_to_sensor_matrix", "marker_positions", "sample_users", "sensor_names",
    "synthesize_recording", "synthesize_session",
]
