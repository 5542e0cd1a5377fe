"""Text and JSON summaries of maps and results, with their units."""

from __future__ import annotations

import math

import numpy as np

from .projective import PARAMETER_NAMES, ProjectiveMap


def parameter_units(unit: str) -> dict[str, str]:
    """The unit of each of the eight parameters for floor coordinates in `unit`."""
    slope, offset, perspective = f"px/{unit}", "px", f"1/{unit}"
    return {
        "a1": slope, "b1": slope, "c1": offset,
        "a2": slope, "b2": slope, "c2": offset,
        "a": perspective, "b": perspective,
    }  # fmt: skip


def map_summary(H: ProjectiveMap, unit: str) -> dict:
    """JSON-ready summary: coefficients (by name), 3x3 matrix, horizon [A, B, C], unit."""
    return {
        "coefficients": H.as_dict(),
        "matrix": H.as_matrix().tolist(),
        "horizon": H.horizon().tolist(),
        "unit": unit,
    }


def horizon_text(H: ProjectiveMap, frame=None) -> str:
    """Where the horizon line A*p + B*q + C = 0 lies, in words."""
    A, B, C = H.horizon()
    line = f"A*p + B*q + C = 0 with A = {A:.6g}, B = {B:.6g}, C = {C:.6g}"
    if frame is None:
        return line
    P, Q = frame
    if abs(B) > abs(A) * 1e-12:
        left, right = -C / B, -(A * P + C) / B
        where = f"q = {left:.1f} px at p = 0 and q = {right:.1f} px at p = {P:g}"
    else:
        where = f"the vertical line p = {-C / A:.1f} px"
    corners = np.array([[0, 0], [P, 0], [0, Q], [P, Q]], dtype=float)
    seen = H.sees_floor(corners)
    if seen.all():
        side = "outside the frame: every pixel sees the floor"
    elif not seen.any():
        side = "the whole frame is beyond it: no pixel sees the floor"
    else:
        side = "it crosses the frame: pixels beyond it see no floor"
    return f"{line}\n  {where}; {side}"


def format_map(H: ProjectiveMap, unit: str, *, frame=None, std=None) -> str:
    """The eight coefficients with units (and standard deviations), the matrix, the horizon."""
    units = parameter_units(unit)
    lines = ["coefficients:"]
    for k, name in enumerate(PARAMETER_NAMES):
        value = getattr(H, name)
        spread = "" if std is None else f" +- {std[k]:.3g}"
        lines.append(f"  {name:<2} = {value:>14.6g}{spread}  {units[name]}")
    lines.append(f"matrix H (floor [x, y, 1] in {unit} -> image [p, q, 1] in px, up to scale):")
    for row in H.as_matrix():
        lines.append("  [" + "  ".join(f"{v:>13.6g}" for v in row) + " ]")
    lines.append("horizon: " + horizon_text(H, frame))
    return "\n".join(lines)


def _finite_or_none(value):
    """JSON has no NaN or infinity: None stands for them."""
    if isinstance(value, (list, tuple)):
        return [_finite_or_none(v) for v in value]
    value = float(value)
    return value if math.isfinite(value) else None


def fit_summary(fit, unit: str) -> dict:
    """JSON-ready summary of a least-squares fit (floorcal.fit.FitResult): the map's
    summary, the 8x8 covariance and standard deviations (None where undetermined), the
    residuals, inliers, noise model, how the covariance was made, and convergence."""
    convergence = fit.convergence
    return {
        **map_summary(fit.map, unit),
        "covariance": _finite_or_none(fit.covariance.tolist()),
        "std": {name: _finite_or_none(s) for name, s in zip(PARAMETER_NAMES, fit.std)},
        "rms_residual_px": _finite_or_none(fit.rms_residual_px),
        "n_points": int(fit.correspondences.n),
        "n_inliers": fit.n_inliers,
        "inliers": fit.inliers.tolist(),
        "model": fit.model,
        "loss": fit.loss,
        "noise_scale": _finite_or_none(fit.noise_scale),
        "scale_estimated": fit.scale_estimated,
        "covariance_method": fit.covariance_method,
        "convergence": {
            "iterations": convergence.iterations,
            "cost": convergence.cost,
            "gradient_norm": convergence.gradient_norm,
            "predicted_decrease": convergence.predicted_decrease,
        },
    }
