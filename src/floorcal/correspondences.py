"""Point pairs for a fit: floor points, the pixels that see them, and their noise.

A :class:`Correspondences` holds N >= 4 validated pairs (floor_xy[i], image_pq[i]) and,
when the caller knows them, the 2x2 covariance of each pixel (px^2) and of each floor
point (floor units^2). Validation happens once, here: shapes, NaN, duplicates, points all
on one line, covariances that are not positive definite.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ._arrays import as_points
from .errors import DegenerateGeometryError, InputError

#: Fewest pairs that determine the eight parameters.
MIN_POINTS = 4

# Point sets thinner than this (smallest over largest standard deviation of their
# coordinates) lie on one line as far as a projective map can tell: the map across the
# line is not determined. The same ratio the exact solver uses (exact.MIN_ASPECT).
MIN_ASPECT = 1e-3

# The duplicate check's key x + _KEY * y: an irrational factor, so that distinct points
# of a grid do not share a key.
_KEY = (math.sqrt(5.0) - 1.0) / 2.0

# A covariance is symmetric if its off-diagonal entries agree to this, relative to the
# diagonal: tolerates the rounding of a text file written with ~8 significant digits.
SYMMETRY_RTOL = 1e-6


def _floats(values, name: str) -> np.ndarray:
    """`values` as a float array, or InputError naming the argument."""
    try:
        return np.asarray(values, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name} must be a number or an array of numbers, got {values!r:.60}") from exc


def _broadcast_2x2(one: np.ndarray, n: int) -> np.ndarray:
    """A read-only (n, 2, 2) view repeating one 2x2 matrix (a zero stride: the fit
    recognizes it and works with the one matrix).

    The view is built directly: numpy.broadcast_to costs ~2 us, a tenth of what
    validating a small set of pairs costs."""
    view = np.ndarray((n, 2, 2), float, np.ascontiguousarray(one, dtype=float), 0, (0, 16, 8))
    view.flags.writeable = False
    return view


def _sigma_as_covariance(sigma, n: int, name: str, unit: str):
    """The covariance a noise argument stands for: None (exact), a scalar or (N,) standard
    deviations (turned into sigma^2 * I: one 2x2 matrix for a scalar, which the
    constructor repeats), or 2x2 / (N, 2, 2) covariances (passed on)."""
    if sigma is None:
        return None
    values = _floats(sigma, name)
    if values.ndim == 0:
        value = float(values)
        if value == 0:
            return None
        if not (value > 0 and math.isfinite(value)):
            raise InputError(f"{name} must be positive and finite ({unit}), got {value!r}")
        variance = value * value
        return np.array([[variance, 0.0], [0.0, variance]])
    if values.shape == (n,):
        if not (np.isfinite(values).all() and (values > 0).all()):
            rows = ", ".join(str(i) for i in np.flatnonzero(~(values > 0) | ~np.isfinite(values))[:5])
            raise InputError(f"{name} must be positive for every point ({unit}); rows {rows} are not")
        return values[:, None, None] ** 2 * np.eye(2)
    return values


def _checked_covariance(values, n: int, name: str, unit: str) -> np.ndarray | None:
    """`values` as read-only (N, 2, 2) symmetric positive definite covariances, or None."""
    if values is None:
        return None
    values = _floats(values, name)
    one = values if values.shape == (2, 2) else None
    if one is None and values.shape != (n, 2, 2):
        raise InputError(
            f"{name} must be a number, {n} numbers, a 2x2 covariance or {n} of them "
            f"(shape ({n}, 2, 2)), got shape {values.shape}"
        )
    if one is None and values.strides[0] == 0:
        one = values[0]
    if one is not None:  # one covariance for every point: check it once
        (s00, s01), (s10, s11) = one.tolist()
        if not all(map(math.isfinite, (s00, s01, s10, s11))):
            raise InputError(f"{name} has NaN or infinite entries")
        if abs(s01 - s10) > SYMMETRY_RTOL * (abs(s00) + abs(s11)):
            raise InputError(f"{name}: the covariances of rows 0, 1, 2, 3, 4 are not symmetric ({unit}^2)")
        if s00 <= 0 or s00 * s11 - s01 * s10 <= 0:
            raise InputError(f"{name}: the covariances of rows 0, 1, 2, 3, 4 are not positive definite ({unit}^2)")
        s01 = 0.5 * (s01 + s10)
        return _broadcast_2x2(np.array([[s00, s01], [s01, s11]]), n)
    if not np.isfinite(values).all():
        raise InputError(f"{name} has NaN or infinite entries")
    s00, s01, s10, s11 = values[:, 0, 0], values[:, 0, 1], values[:, 1, 0], values[:, 1, 1]
    asymmetric = np.abs(s01 - s10) > SYMMETRY_RTOL * (np.abs(s00) + np.abs(s11))
    indefinite = (s00 <= 0) | (s00 * s11 - s01 * s10 <= 0)
    for bad, what in ((asymmetric, "not symmetric"), (indefinite, "not positive definite")):
        if bad.any():
            rows = ", ".join(str(i) for i in np.flatnonzero(bad)[:5])
            raise InputError(f"{name}: the covariances of rows {rows} are {what} ({unit}^2)")
    if (s01 != s10).any():
        values = values.copy()
        values[:, 0, 1] = values[:, 1, 0] = 0.5 * (s01 + s10)
    elif values.flags.writeable:
        values = values.copy()
    values.flags.writeable = False
    return values


def _check_spreads(floor_xy: np.ndarray, image_pq: np.ndarray):
    """Raise if two floor points or two pixels coincide, or all of either lie (nearly)
    on one line.

    Returns, for each plane, the centroid (cx, cy) and the scatter (s00, s01, s11) of the
    points about it, floats, and the centred points as rows (2, N) (None for small
    sets), which the fit's normalization reuses. Up to _SMALL pairs are checked in
    Python floats, more with numpy.
    """
    if len(floor_xy) <= _SMALL:
        planes = [_small_spread(floor_xy), _small_spread(image_pq)]
    else:
        planes = _large_spreads(floor_xy, image_pq)
    spreads = []
    for (repeated, centroid, scatter, centred), points, what in zip(planes, (floor_xy, image_pq),
                                                                   ("floor points", "pixels")):
        if repeated:
            _refuse_duplicates(points, what)
        a, b, c = scatter
        half = math.hypot(0.5 * (a - c), b)
        # Smallest over largest eigenvalue of the scatter matrix, in closed form.
        if 0.5 * (a + c) - half <= MIN_ASPECT**2 * (0.5 * (a + c) + half):
            raise DegenerateGeometryError(
                f"all {what} lie on one line (or nearly): a projective map is not determined "
                "across it; use points spread over an area, four of them with no three on a line"
            )
        spreads.append((centroid, scatter, centred))
    return tuple(spreads)


# Sets of up to this many pairs are checked in Python floats: a numpy call costs as much
# as a few dozen float operations, and the two ways take the same time at ~25 pairs.
_SMALL = 16


def _small_spread(points: np.ndarray):
    """(whether two points may coincide, centroid, scatter, None) of (N, 2) points, in
    floats."""
    rows = points.tolist()
    n = len(rows)
    cx = cy = 0.0
    for x, y in rows:
        cx += x
        cy += y
    cx, cy = cx / n, cy / n
    a = b = c = 0.0
    for x, y in rows:
        dx, dy = x - cx, y - cy
        a += dx * dx
        b += dx * dy
        c += dy * dy
    return len(set(map(tuple, rows))) < n, (cx, cy), (a, b, c), None


def _large_spreads(floor_xy: np.ndarray, image_pq: np.ndarray):
    """:func:`_small_spread` of both planes with numpy (whether two points may coincide:
    an exact test follows), with the centred points (2, N) of each. The planes'
    coordinates are the rows of one (4, N) array: half the numpy calls, each on rows of
    N numbers."""
    n = len(floor_xy)
    both = np.empty((4, n))
    both[:2], both[2:] = floor_xy.T, image_pq.T
    # Points that coincide have the same key x + _KEY * y; others rarely do, and those
    # few are told apart exactly. (Sorting the keys costs half as much as sorting the
    # points lexicographically.)
    keys = both[0::2] + _KEY * both[1::2]
    keys.sort(axis=1)
    repeated = keys[:, 1:] == keys[:, :-1]
    # The plane only if any at all: the reduction along an axis costs three times as much.
    candidates = repeated.any(axis=1).tolist() if repeated.any() else (False, False)
    centroid = both @ np.full(n, 1.0 / n)  # faster than both.mean(axis=1)
    centred = both - centroid[:, None]
    scatter = (centred @ centred.T).tolist()
    centroid = centroid.tolist()
    return [(candidates[k], tuple(centroid[2 * k: 2 * k + 2]),
             (scatter[2 * k][2 * k], scatter[2 * k][2 * k + 1], scatter[2 * k + 1][2 * k + 1]),
             centred[2 * k: 2 * k + 2]) for k in range(2)]


def _refuse_duplicates(points: np.ndarray, what: str) -> None:
    """Raise InputError naming two rows of `points` that are the same point, if any."""
    order = np.lexsort((points[:, 1], points[:, 0]))
    same = np.flatnonzero((points[order][1:] == points[order][:-1]).all(axis=1))
    if not same.size:
        return
    i, j = sorted((int(order[same[0]]), int(order[same[0] + 1])))
    x, y = points[i]
    raise InputError(
        f"{what} {i} and {j} are the same point ({x:g}, {y:g}): remove the duplicate "
        "(each pair must be a different point)"
    )


@dataclass(frozen=True, eq=False)
class Correspondences:
    """N pairs of a floor point and the pixel that sees it, with their noise.

    Parameters
    ----------
    floor_xy : (N, 2) array_like, floor units
        Measured floor points (x forward, y to the left).
    image_pq : (N, 2) array_like, pixels
        Their pixels (p right, q down).
    cov_px : (N, 2, 2) or (2, 2) array_like, px^2, or None
        Covariance of each pixel; None when no pixel noise is stated.
    cov_floor : (N, 2, 2) or (2, 2) array_like, floor units^2, or None
        Covariance of each floor point; None when the floor points are exact.

    Use :meth:`from_sigmas` to build one from standard deviations.

    Raises
    ------
    InputError
        Fewer than 4 pairs, mismatched lengths, NaN, duplicate points, bad covariances.
    DegenerateGeometryError
        All floor points, or all pixels, on one line.
    """

    floor_xy: np.ndarray
    image_pq: np.ndarray
    cov_px: np.ndarray | None = None
    cov_floor: np.ndarray | None = None

    def __post_init__(self):
        floor_xy = as_points(self.floor_xy, "floor_xy")
        image_pq = as_points(self.image_pq, "image_pq")
        if len(floor_xy) != len(image_pq):
            raise InputError(
                f"floor_xy and image_pq must hold the same number of points, got "
                f"{len(floor_xy)} and {len(image_pq)}"
            )
        n = len(floor_xy)
        if n < MIN_POINTS:
            raise InputError(f"a fit needs at least {MIN_POINTS} point pairs, got {n}")
        # Kept for the fit's normalization (not part of the value).
        object.__setattr__(self, "_spread", _check_spreads(floor_xy, image_pq))
        cov_px = _checked_covariance(self.cov_px, n, "cov_px", "px")
        cov_floor = _checked_covariance(self.cov_floor, n, "cov_floor", "floor units")
        floor_xy.setflags(write=False)
        image_pq.setflags(write=False)
        for name, value in (("floor_xy", floor_xy), ("image_pq", image_pq),
                            ("cov_px", cov_px), ("cov_floor", cov_floor)):
            object.__setattr__(self, name, value)

    @classmethod
    def from_sigmas(cls, floor_xy, image_pq, sigma_px=None, sigma_floor=None) -> Correspondences:
        """Pairs with noise given as standard deviations or covariances.

        Parameters
        ----------
        floor_xy : (N, 2) array_like, floor units
        image_pq : (N, 2) array_like, pixels
        sigma_px : float, (N,) or (N, 2, 2) array_like, optional
            Pixel noise: a standard deviation per coordinate (px), for all points or
            each one, or 2x2 covariances (px^2), e.g. from a corner detector. None or 0
            for none stated.
        sigma_floor : float, (N,) or (N, 2, 2) array_like, optional
            Floor noise likewise, floor units (covariances in floor units^2).
        """
        try:
            n = len(floor_xy)
        except TypeError:
            n = 0  # not a sequence: the constructor says what is wrong
        return cls(floor_xy, image_pq, _sigma_as_covariance(sigma_px, n, "sigma_px", "px"),
                   _sigma_as_covariance(sigma_floor, n, "sigma_floor", "floor units"))

    @property
    def n(self) -> int:
        """Number of pairs."""
        return len(self.floor_xy)


#: CSV columns: required, and the optional noise columns with their meaning.
CSV_REQUIRED = ("x", "y", "p", "q")
CSV_OPTIONAL = {
    "sigma_px": "pixel standard deviation per coordinate, px",
    "sigma_floor": "floor standard deviation per coordinate, floor units",
    "cov_pp": "pixel covariance (with cov_pq, cov_qq), px^2",
    "cov_xx": "floor covariance (with cov_xy, cov_yy), floor units^2",
}


def read_csv(path) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Read point pairs from a CSV file with a header row.

    Columns x, y (floor units) and p, q (px) are required; optional per-point noise:
    ``sigma_px`` or ``cov_pp, cov_pq, cov_qq``, and ``sigma_floor`` or
    ``cov_xx, cov_xy, cov_yy``. Lines starting with ``#`` and blank lines are skipped.

    Returns
    -------
    floor_xy : (N, 2) ndarray, floor units
    image_pq : (N, 2) ndarray, px
    sigma_px : (N,) or (N, 2, 2) ndarray, or None
    sigma_floor : (N,) or (N, 2, 2) ndarray, or None
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise InputError(f"cannot read {str(path)!r}: {exc.strerror or exc}") from None
    lines = [line for line in text.splitlines() if line.strip() and not line.lstrip().startswith("#")]
    if not lines:
        raise InputError(f"{str(path)!r} is empty: it needs a header x,y,p,q and one row per point")
    reader = csv.reader(lines)
    header = [name.strip().lower() for name in next(reader)]
    missing = [name for name in CSV_REQUIRED if name not in header]
    if missing:
        raise InputError(
            f"{str(path)!r} has no column {', '.join(missing)}: the header must name x, y, p, q "
            f"(got {', '.join(header) or 'nothing'})"
        )
    rows = []
    for number, row in enumerate(reader, start=2):
        if len(row) != len(header):
            raise InputError(f"{str(path)!r} line {number}: {len(row)} fields, the header has {len(header)}")
        try:
            rows.append([float(value) for value in row])
        except ValueError:
            raise InputError(f"{str(path)!r} line {number}: not all numbers: {','.join(row)!r}") from None
    table = np.array(rows, dtype=float).reshape(-1, len(header))
    column = {name: table[:, k] for k, name in enumerate(header)}

    def noise(sigma: str, cov: tuple[str, str, str]):
        have = [name for name in cov if name in column]
        if sigma in column and have:
            raise InputError(f"{str(path)!r} has both {sigma} and {have[0]}: give one kind of noise")
        if sigma in column:
            return column[sigma]
        if not have:
            return None
        if len(have) != 3:
            raise InputError(f"{str(path)!r}: covariance columns {', '.join(cov)} go together")
        a, b, c = (column[name] for name in cov)
        return np.stack([np.stack([a, b], -1), np.stack([b, c], -1)], -2)

    floor_xy = np.column_stack([column["x"], column["y"]])
    image_pq = np.column_stack([column["p"], column["q"]])
    return (floor_xy, image_pq, noise("sigma_px", ("cov_pp", "cov_pq", "cov_qq")),
            noise("sigma_floor", ("cov_xx", "cov_xy", "cov_yy")))
