"""floorcal: calibrate a floor-facing camera from one photo of a floor pattern.

The floor-to-image map is the 8-parameter projective map of the plane (Platonov 2007):
solved exactly from four points, fitted over many, with its uncertainty.
"""

from .bounds import (
    BoxWorstCase,
    ErrorField,
    Majorant,
    RectangleScan,
    Variations,
    box_worst_case,
    error_field,
    first_order_variations,
    floor_sensitivity,
    majorant,
    rectangle_scan,
    sign_vectors,
)
from .calibrate import Calibration, CrossValidation, calibrate_image
from .corners import GridCorners, detect_grid
from .correspondences import Correspondences
from .datasets import worked_example
from .errors import (
    ChainTooShortError,
    ChainTooShortWarning,
    ConvergenceError,
    CornerDetectionError,
    DegenerateGeometryError,
    FloorcalError,
    InputError,
)
from .exact import closed_form, exact_map, four_point_map, triangular_complexes
from .fit import CramerRaoBound, FitResult, UncertaintyField, cramer_rao_bound, fit_map, fit_points
from .lens import DistortionCheck, Intrinsics, check_distortion, radial_intrinsics, read_intrinsics
from .posterior import Posterior, PosteriorField, gaussian_radius, sample_posterior
from .projective import PARAMETER_NAMES, LineMap, ProjectiveMap, cross_ratio
from .units import Length, parse_length

__version__ = "0.1.0"

__all__ = [
    "PARAMETER_NAMES",
    "BoxWorstCase",
    "Calibration",
    "ChainTooShortError",
    "ChainTooShortWarning",
    "ConvergenceError",
    "CornerDetectionError",
    "Correspondences",
    "CramerRaoBound",
    "CrossValidation",
    "DegenerateGeometryError",
    "DistortionCheck",
    "ErrorField",
    "FitResult",
    "FloorcalError",
    "GridCorners",
    "InputError",
    "Intrinsics",
    "Length",
    "LineMap",
    "Majorant",
    "Posterior",
    "PosteriorField",
    "ProjectiveMap",
    "RectangleScan",
    "UncertaintyField",
    "Variations",
    "box_worst_case",
    "calibrate_image",
    "check_distortion",
    "closed_form",
    "cramer_rao_bound",
    "cross_ratio",
    "detect_grid",
    "error_field",
    "exact_map",
    "first_order_variations",
    "fit_map",
    "fit_points",
    "floor_sensitivity",
    "four_point_map",
    "gaussian_radius",
    "majorant",
    "parse_length",
    "radial_intrinsics",
    "read_intrinsics",
    "rectangle_scan",
    "sample_posterior",
    "sign_vectors",
    "triangular_complexes",
    "worked_example",
]
