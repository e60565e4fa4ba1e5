"""Every file jaxhand reads or writes, in one layer: atomic output, posture tables, the
recording format, glove calibration files, and importers for other tools' files.

Files hold degrees and millimetres (the unit in each column or field name); arrays in the
API are radians and metres. Nothing is loaded with pickle. The glove package builds on
this layer, never the other way round.
"""

from .._validate import looks_like_degrees
from ._atomic import OutputError, atomic_output, check_output, remove_stale_parts, save_figure
from ._calibration import CALIBRATION_FORMAT, SensorCalibration, apply_calibration, find_calibration
from ._errors import BadLine, RecordingError
from ._importers import ImportedRecording, ImportSummary, import_angles, read_angles, read_cells
from ._json import read_json
from ._keypoint_files import KeypointSequence, parse_pbtxt, read_keypoints
from ._markers_tsv import MarkerSequence, read_qualisys_tsv
from ._layouts import BUILTIN_LAYOUTS, JointRule, Layout, get_layout
from ._postures import iter_posture_chunks, read_postures, write_postures_csv
from ._recording import (FORMAT_NAME, FORMAT_VERSION, Recording, SessionPostures, load_recording, load_session,
                         session_postures, write_recording)

__all__ = [
    "BUILTIN_LAYOUTS", "BadLine", "OutputError", "check_output", "remove_stale_parts", "save_figure", "CALIBRATION_FORMAT", "FORMAT_NAME", "FORMAT_VERSION", "ImportSummary",
    "ImportedRecording", "JointRule", "KeypointSequence", "MarkerSequence", "read_qualisys_tsv", "parse_pbtxt", "read_keypoints", "Layout", "Recording", "RecordingError", "SensorCalibration",
    "apply_calibration", "atomic_output", "find_calibration", "get_layout", "import_angles", "iter_posture_chunks",
    "load_recording", "load_session", "SessionPostures", "session_postures", "looks_like_degrees", "read_angles", "read_cells", "read_json", "read_postures", "write_postures_csv",
    "write_recording",
]
