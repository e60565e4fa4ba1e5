"""CyberGlove I/O: the protocol parser, a pyserial driver, a crash-safe recorder, raw -> angles."""

from ._driver import (
    BadNumber,
    CyberGlove,
    GloveDisconnected,
    GloveError,
    GloveTimeout,
    GloveUnplugged,
    SampleRateTooFast,
    UnknownCommand,
)
from ._recorder import GloveSession, RecordingSummary, load_glove_session, new_session_dir, record
from ..io import SensorCalibration
from ._sensors import ARCH_WEIGHTS, SENSORS_18, SENSORS_22, calibration_from_gains, joint_to_sensor_matrix, measured_joints, sensor_names, sensor_to_joint_matrix, with_gains
from ._protocol import (
    STATUS_ALWAYS,
    STATUS_LIGHT,
    STATUS_PLUGGED,
    STATUS_WRIST_SWITCH,
    Dropped,
    GloveErrorEvent,
    ProtocolError,
    Record,
    RecordParser,
    encode_record,
    encode_timestamp,
)

__all__ = [
    "ARCH_WEIGHTS", "BadNumber", "STATUS_ALWAYS", "STATUS_LIGHT", "STATUS_PLUGGED", "STATUS_WRIST_SWITCH", "SENSORS_18", "SENSORS_22", "SensorCalibration", "calibration_from_gains", "joint_to_sensor_matrix", "measured_joints", "sensor_names", "sensor_to_joint_matrix", "with_gains", "GloveSession", "RecordingSummary", "load_glove_session", "new_session_dir", "record", "CyberGlove", "Dropped", "GloveDisconnected", "GloveError", "GloveErrorEvent", "GloveTimeout",
    "GloveUnplugged", "ProtocolError", "Record", "RecordParser", "SampleRateTooFast", "UnknownCommand",
    "encode_record", "encode_timestamp",
]
