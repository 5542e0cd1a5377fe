"""Text and JSON summaries of maps and results, with their units."""

from __future__ import annotations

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
