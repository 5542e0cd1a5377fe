"""Validation of array arguments, done once at the public entry points."""

from __future__ import annotations

import numpy as np

from .errors import InputError


def as_points(values, name: str, *, n: int | None = None, min_n: int | None = None) -> np.ndarray:
    """Return `values` as a float (N, 2) array, or raise InputError saying what arrived.

    Parameters
    ----------
    values : array_like
        Points, one per row.
    name : str
        The argument's name, for the message.
    n : int, optional
        Exact number of points required.
    min_n : int, optional
        Smallest number of points accepted.
    """
    try:
        points = np.array(values, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name} must be numbers, got {values!r:.80}") from exc
    if points.ndim != 2 or points.shape[1] != 2:
        raise InputError(f"{name} must have shape (N, 2), got {points.shape}")
    if n is not None and points.shape[0] != n:
        raise InputError(f"{name} must hold exactly {n} points, got {points.shape[0]}")
    if min_n is not None and points.shape[0] < min_n:
        raise InputError(f"{name} needs at least {min_n} points, got {points.shape[0]}")
    if not np.isfinite(points).all():
        bad = ~np.isfinite(points).all(axis=1)
        rows = ", ".join(str(i) for i in np.flatnonzero(bad)[:5])
        raise InputError(f"{name} has NaN or infinite coordinates (rows {rows})")
    return points


def as_positive(value, name: str) -> float:
    """Return `value` as a finite float > 0, or raise InputError."""
    try:
        number = float(value)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name} must be a number, got {value!r}") from exc
    if not np.isfinite(number) or number <= 0:
        raise InputError(f"{name} must be positive and finite, got {value!r}")
    return number
