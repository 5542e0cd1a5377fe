"""Per-pixel fields over a frame: the pixel grid, and the summaries every report uses.

A field is an array of values (floor errors, standard deviations, ...) over the pixels
of :func:`frame_grid`. The paper's frame P x Q has pixels p = 0..P and q = 0..Q (177 x 145
for its 176 x 144 camera).
"""

from __future__ import annotations

import numpy as np

from ._arrays import as_positive
from .errors import InputError


def frame_grid(frame, step: float = 1.0) -> np.ndarray:
    """Pixels (p, q) of the frame every `step` px, corners included.

    Parameters
    ----------
    frame : (P, Q)
        Frame width and height, pixels.
    step : float
        Spacing of the grid, pixels.

    Returns
    -------
    (nq, np, 2) ndarray
        ``grid[i, j] = (p_j, q_i)``: rows run down the frame, as in an image.
    """
    P, Q = as_positive(frame[0], "frame width"), as_positive(frame[1], "frame height")
    step = as_positive(step, "step")
    # Multiples of step up to the edge; the tolerance keeps the edge when step divides it.
    p = step * np.arange(np.floor(P / step * (1 + 1e-12)) + 1)
    q = step * np.arange(np.floor(Q / step * (1 + 1e-12)) + 1)
    return np.stack(np.meshgrid(p, q), axis=-1)


def lower_region(grid: np.ndarray, frame, fraction: float = 0.8) -> np.ndarray:
    """True for the pixels of `grid` in the lower `fraction` of the frame (q >= (1-f)*Q)."""
    if not 0 < fraction <= 1:
        raise InputError(f"fraction must be in (0, 1], got {fraction!r}")
    return grid[..., 1] >= (1.0 - fraction) * frame[1]


def value_at(values: np.ndarray, grid: np.ndarray, pixel) -> float:
    """The field's value at the grid pixel nearest `pixel` (p, q)."""
    distance = np.sum((grid - np.asarray(pixel, dtype=float)) ** 2, axis=-1)
    return float(values[np.unravel_index(np.argmin(distance), distance.shape)])


def summarize(values: np.ndarray, grid: np.ndarray, frame, *, threshold: float = 1.0) -> dict:
    """The numbers floorcal reports for an error field.

    Parameters
    ----------
    values : (nq, np) ndarray
        Floor errors, floor units; NaN or inf where there is no floor point.
    grid : (nq, np, 2) ndarray
        Pixels of `values` (:func:`frame_grid`).
    frame : (P, Q)
    threshold : float
        Error size, floor units, for ``area_below``.

    Returns
    -------
    dict
        ``max_error`` and ``median_error`` over the lower 80% of the frame,
        ``center_error`` at the frame centre, ``area_below`` the fraction of the whole
        frame where the error is under `threshold` (pixels with no floor point count as
        above it).
    """
    values = np.asarray(values, dtype=float)
    if values.shape != grid.shape[:-1]:
        raise InputError(f"values have shape {values.shape}, the grid {grid.shape[:-1]}")
    finite = np.where(np.isfinite(values), values, np.inf)
    lower = finite[lower_region(grid, frame)]
    return {
        "max_error": float(np.max(lower)),
        "median_error": float(np.median(lower)),
        "center_error": value_at(finite, grid, (frame[0] / 2, frame[1] / 2)),
        "area_below": float(np.mean(finite < threshold)),
    }
