"""VLPSA safety filter: CLF tracking of VLA action chunks under joint limits and CBF barriers."""

from services.filter.config import FilterConfig, JointLimitsConfig, QPConfig, TrackingConfig
from services.filter.diagnostics import FilterDiagnostics, FilterOutput, FilterStatus
from services.filter.filter_qp import FilterQP, build_filter_qp
from services.filter.safety_filter import SafetyFilter, brake_command
from services.filter.trajectory import DesiredState, DesiredTrajectory, TrajectoryError

__all__ = [
    "DesiredState",
    "DesiredTrajectory",
    "FilterConfig",
    "FilterDiagnostics",
    "FilterOutput",
    "FilterQP",
    "FilterStatus",
    "JointLimitsConfig",
    "QPConfig",
    "SafetyFilter",
    "TrackingConfig",
    "TrajectoryError",
    "brake_command",
    "build_filter_qp",
]
