"""fitting: per-user calibration, coupling-ratio regression and emcee uncertainty.

Every fit here is shown to recover a known truth on ``data_synth`` data (tests/).
"""

from ._bounded import BoundedResult, minimize_bounded
from ._couplings_fit import (
    CouplingFit,
    RelationFit,
    fit_couplings,
    fit_grouped_couplings,
    integrated_autocorr_time,
    score_autocorr_time,
)
from ._description_fit import DescriptionFit, fit_description, table_vi_index
from ._geometry_fit import GeometryFit, calibrate_geometry, sized_to_markers
from ._keypoint_file import KeypointFileSummary, fit_keypoint_file
from ._marker_fit import MarkerFit, fit_markers, glove_markers
from ._keypoint_fit import CALIBRATED_LINKS, KeypointFit, bone_length_table, fit_keypoints
from ._geometry_posterior import GeometryPosterior, sample_geometry
from ._posterior import (
    CouplingPosterior,
    HierarchicalPosterior,
    sample_couplings,
    sample_grouped_couplings,
    sample_hierarchical,
)
from ._sensor_fit import SensorFit, fit_sensor_calibration
from ._session_fits import (
    SessionCalibration,
    SessionCouplings,
    SessionDescription,
    calibrate_session,
    fit_session_couplings,
    fit_session_description,
)
from ._warnings import IdentifiabilityWarning

__all__ = [
    "BoundedResult", "CALIBRATED_LINKS", "bone_length_table", "CouplingFit", "CouplingPosterior", "DescriptionFit", "HierarchicalPosterior", "GeometryFit", "GeometryPosterior", "IdentifiabilityWarning", "KeypointFileSummary", "KeypointFit", "MarkerFit", "fit_markers", "glove_markers", "RelationFit",
    "SensorFit", "SessionCalibration", "SessionCouplings", "SessionDescription", "calibrate_session", "fit_session_couplings", "fit_session_description", "calibrate_geometry", "sized_to_markers", "fit_couplings", "fit_grouped_couplings", "fit_description", "fit_keypoint_file", "fit_keypoints", "fit_sensor_calibration", "integrated_autocorr_time",
    "minimize_bounded", "sample_couplings", "sample_grouped_couplings", "sample_geometry", "sample_hierarchical", "score_autocorr_time", "table_vi_index",
]
