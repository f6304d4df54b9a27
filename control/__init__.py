"""usvs.control: the brain.  Features, interaction matrices, control laws, estimators.

Pure functions and small classes over numpy arrays (rigid-body algebra through pinocchio); it never
imports ``render`` or ``pipeline``.
"""
from usvs.control.estimation import LineRLS
from usvs.control.features import metric_from_pixel, pixel_from_metric, point_interaction, stacked_interaction
from usvs.control.law import LawResult, pinv_rank, redundancy_law, theta_u
from usvs.control.robot import Robot, RobotStep, integration_rate, ur5_urdf_path
from usvs.control.safety import SafetyLimits, Watchdog, saturate_twist, twist_speeds
from usvs.control.screw import ee_screw_from_probe_screw

__all__ = ["LineRLS", "metric_from_pixel", "pixel_from_metric", "point_interaction", "stacked_interaction",
           "LawResult", "pinv_rank", "redundancy_law", "theta_u", "ee_screw_from_probe_screw", "Robot", "RobotStep",
           "integration_rate", "ur5_urdf_path", "SafetyLimits", "Watchdog", "saturate_twist", "twist_speeds"]
