"""The main job: one photo of a floor grid and its spacing in, the calibrated map out.

:func:`calibrate_image` detects the grid's corners (:mod:`floorcal.corners`), gives each
the floor point its lattice index and the spacing say, fits the map robustly with every
corner weighted by its own covariance (:mod:`floorcal.fit`), and cross-validates the fit
against the paper's exact four-corner calibration from the same photo.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math
import os
from dataclasses import dataclass

import numpy as np

from ._hull import convex_hull_indices
from .corners import GridCorners, detect_grid
from .errors import CornerDetectionError, DegenerateGeometryError, InputError
from .exact import four_point_map
from .fit import FitResult, UncertaintyField, fit_points
from .lens import (ALPHA, DistortionCheck, Intrinsics, check_distortion, moved_corners,
                   radial_intrinsics, radial_sensitivity)
from .projective import ProjectiveMap
from .units import Length, parse_length

#: At most this many corners are left out in turn for the cross-validation (evenly
#: spread over the lattice when there are more): enough for a stable RMS, cheap enough
#: to run on every photo.
MAX_LEFT_OUT = 60

#: The grid spacings calibrate_image takes, m: a floor pattern's lie well within them, and
#: far beyond (1e300 m, 1e-33 m) the fit's arithmetic over- or underflows.
MIN_GRID_M, MAX_GRID_M = 1e-4, 1e3

#: Fits of calibrate_image(lens="radial") after the first, at most: each undistorts the
#: photo with the radial term found so far and adds the term its corners still show,
#: until that is within its own standard deviation (the first fit's corners, detected
#: on the bent photo, understate the bend: on the bundled tiles bent by k1 = -0.05 the
#: first term is -0.0484, the second adds -0.0015).
LENS_ROUNDS = 3


@dataclass(frozen=True, eq=False)
class CrossValidation:
    """Floor errors at corners left out of the calibration, one at a time.

    For each left-out corner, both calibrations are redone without it and its floor
    point is predicted from its pixel; the error is the distance from the lattice's
    floor point, in floor units.

    Attributes
    ----------
    left_out : (K,) int ndarray
        Indices (into the calibration's corners) of the corners left out.
    fit_error : (K,) ndarray, floor units
        The least-squares fit over all the other inlier corners.
    exact_error : (K,) ndarray, floor units
        The paper's exact solution from four well-spread corners among the others (see
        :func:`well_spread_four`).
    """

    left_out: np.ndarray
    fit_error: np.ndarray
    exact_error: np.ndarray

    def __post_init__(self):
        for name in ("left_out", "fit_error", "exact_error"):
            getattr(self, name).flags.writeable = False

    @staticmethod
    def _stats(errors: np.ndarray) -> dict:
        return {
            "rms": float(np.sqrt(np.mean(errors**2))),
            "median": float(np.median(errors)),
            "max": float(np.max(errors)),
        }

    def summary(self) -> dict:
        """RMS, median and max of both errors, and the count (JSON-ready)."""
        return {
            "n_left_out": int(len(self.left_out)),
            "least_squares": self._stats(self.fit_error),
            "exact_four_corners": self._stats(self.exact_error),
        }


@dataclass(frozen=True, eq=False)
class Calibration:
    """A camera calibrated from one photo of a floor grid.

    Attributes
    ----------
    corners : GridCorners
        The detected corners (pixels, lattice indices, covariances) and the image's shape
        and path.
    grid : Length
        The grid's spacing; floor coordinates are in its unit.
    fit : FitResult
        The robust least-squares map over the corners, with its covariance.
    exact_corners : (4,) int ndarray
        The four well-spread corners of the exact solution.
    exact_map : ProjectiveMap
        The paper's exact solution through those four corners.
    cross_validation : CrossValidation
        Made when first asked for: its fits without each corner in turn cost most of
        what calibrate_image spends after the detection (16 ms of 18 on the suite's
        renders), which a caller of the map alone need not pay.
    distortion : DistortionCheck or None
        Whether one radial lens-distortion term explains the inlier corners' residuals
        (:func:`floorcal.lens.check_distortion`; None with too few corners to test).
        Made when first asked for.
    intrinsics : Intrinsics or None
        The lens the photo was undistorted with before the corners were detected (given,
        or fitted with ``lens="radial"``); every pixel is then the undistorted photo's
        (``intrinsics.undistort(photo)``). None: the photo as it is.
    lens_fitted : bool
        True when `intrinsics` is a radial term fitted to the photo's corners
        (``lens="radial"``): its uncertainty is then part of :meth:`floor_covariance`.

    The floor frame is the grid frame of :mod:`floorcal.corners`: x forward (the grid
    direction closest to the viewing direction), y to the left, origin at the detected
    corner nearest the bottom centre of the image, in the unit of `grid`.
    """

    corners: GridCorners
    grid: Length
    fit: FitResult
    exact_corners: np.ndarray
    exact_map: ProjectiveMap
    intrinsics: Intrinsics | None = None
    lens_fitted: bool = False

    @functools.cached_property
    def cross_validation(self) -> CrossValidation:
        """Floor errors at the inlier corners left out in turn (:func:`cross_validate`)."""
        return cross_validate(self.floor_xy, self.corners.image_pq, self.corners.covariance, self.fit.inliers)

    @functools.cached_property
    def distortion(self) -> DistortionCheck | None:
        """The lens-distortion test of the fit's inlier corners (:func:`check_distortion`)."""
        return check_distortion(self.fit, self.frame)

    @property
    def map(self) -> ProjectiveMap:
        """The calibrated floor -> image map."""
        return self.fit.map

    @property
    def unit(self) -> str:
        return self.grid.unit

    @property
    def floor_xy(self) -> np.ndarray:
        """(N, 2) floor points of the corners, floor units."""
        return self.corners.floor_xy(self.grid.value)

    @property
    def frame(self) -> tuple[float, float]:
        """The image's extent in pixel centres, (width - 1, height - 1), px."""
        height, width = self.corners.image_shape[:2]
        return float(width - 1), float(height - 1)

    def floor_covariance(self, image_pq) -> np.ndarray:
        """Covariance of the floor point seen at each pixel (..., 2), (..., 2, 2) floor
        units^2: the map's (:meth:`FitResult.floor_covariance`) and, with a fitted lens
        term, the term's (:func:`floorcal.lens.radial_sensitivity`, scaled by the
        variance the corners leave it)."""
        covariance = self.fit.floor_covariance(image_pq)
        if self.lens_fitted and self.distortion is not None:
            g = radial_sensitivity(self.fit, self.intrinsics.distortion[0], self.frame, image_pq)
            covariance = covariance + self.distortion.k1_std**2 * g[..., :, None] * g[..., None, :]
        return covariance

    def uncertainty_field(self, step: float | None = None):
        """The uncertainty (:meth:`floor_covariance`) at every pixel, every `step` px
        (default: about 200 steps across the longer side): an UncertaintyField."""
        step = max(self.frame) / 200.0 if step is None else step
        return UncertaintyField.of(self.floor_covariance, self.frame, step)

    def birdseye(self, image: np.ndarray, *, size_px: int = 800, margin: float = 1.0):
        """The floor under the detected grid seen from straight above.

        Parameters
        ----------
        image : (H, W[, C]) ndarray
            The photo the corners were detected in: with `intrinsics`, the undistorted
            photo (``calibration.intrinsics.undistort(photo)``), whose pixels the map's
            are.
        size_px : int
            Length of the top view's longer side, pixels.
        margin : float
            Extra floor around the corners' extent, in grid spacings.

        Returns
        -------
        top : ndarray
            The rectified image: up is x (forward), left is y (left), north-up map style.
        per_pixel : float
            Floor units per top-view pixel.
        extent : (x_min, x_max, y_min, y_max)
            The floor rectangle shown, floor units.
        """
        import cv2

        if image.shape[:2] != tuple(self.corners.image_shape[:2]):
            raise InputError(
                f"image has shape {image.shape[:2]}, the calibration was made on "
                f"{tuple(self.corners.image_shape[:2])}"
            )
        xy = self.floor_xy[self.fit.inliers]
        pad = margin * self.grid.value
        x_min, y_min = xy.min(axis=0) - pad
        x_max, y_max = xy.max(axis=0) + pad
        per_pixel = max(x_max - x_min, y_max - y_min) / size_px
        width = int(math.ceil((y_max - y_min) / per_pixel))
        height = int(math.ceil((x_max - x_min) / per_pixel))
        # Top-view pixel (u, v): u grows to the right (towards -y), v down (towards -x).
        H_top_floor = np.array([[0.0, -1.0 / per_pixel, y_max / per_pixel],
                                [-1.0 / per_pixel, 0.0, x_max / per_pixel],
                                [0.0, 0.0, 1.0]])
        H_top_image = H_top_floor @ np.linalg.inv(self.map.as_matrix())
        top = cv2.warpPerspective(image, H_top_image, (width, height), flags=cv2.INTER_LINEAR)
        return top, per_pixel, (x_min, x_max, y_min, y_max)

    def summary(self) -> dict:
        """The JSON-ready result: map, covariance, corners, cross-validation, the lens
        test, units."""
        from .report import fit_summary

        corners = self.corners
        sigma = corners.sigma_px
        return {
            **fit_summary(self.fit, self.unit),
            "grid_spacing": self.grid.value,
            "unit": self.unit,
            "floor_frame": corners.frame,
            "source": corners.source,
            "image_size": [int(corners.image_shape[1]), int(corners.image_shape[0])],
            "pattern": corners.kind,
            "n_corners": len(corners),
            "corners": [
                {"p": float(p), "q": float(q), "i": int(i), "j": int(j), "sigma_px": float(s),
                 "covariance_px2": [[float(c[0, 0]), float(c[0, 1])], [float(c[1, 0]), float(c[1, 1])]],
                 "inlier": bool(inlier)}
                for (p, q), (i, j), s, c, inlier in zip(corners.image_pq, corners.grid_ij, sigma,
                                                        corners.covariance, self.fit.inliers)
            ],
            "exact_four_corners": {
                "corners": self.exact_corners.tolist(),
                "coefficients": self.exact_map.as_dict(),
            },
            "cross_validation": self.cross_validation.summary(),
            "lens_distortion": None if self.distortion is None else self.distortion.summary(),
            "intrinsics": None if self.intrinsics is None else self.intrinsics.summary(),
            "lens_fitted": self.lens_fitted,
        }


def well_spread_four(image_pq: np.ndarray) -> np.ndarray:
    """Indices of four well-spread points: the paper's calibration corners, taken from a
    detected grid.

    Among quadruples of convex hull vertices, the largest whose every triangle (of its
    four) has at least _MIN_TRIANGLE of its area: spread over the grid and no three near
    a line, which the exact solution needs (for a grid seen as a rectangle, its four
    outer corners; for one cut to a triangle by the frame or a wall, not three corners
    and a point on an edge). If no quadruple is that even, the one whose smallest
    triangle is largest.
    With more than 24 hull vertices, 24 evenly spaced ones are tried, counted from the
    hull vertex listed first in `image_pq`: the choice depends on the hull alone, so
    leaving out a point inside it changes nothing (cross_validate relies on that).
    """
    hull = _hull(image_pq)
    if len(hull) < 4:
        raise DegenerateGeometryError("the corners do not span a quadrilateral", tuple(hull))
    if len(hull) > _HULL_TRIED:
        hull = hull[np.linspace(0, len(hull), _HULL_TRIED, endpoint=False).astype(int)]
    quads = hull[_quadruples(len(hull))]
    p = image_pq[quads]  # (Q, 4, 2)

    def area(a, b, c):
        return 0.5 * np.abs((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]))

    triangles = np.array([area(p[:, a], p[:, b], p[:, c]) for a, b, c in itertools.combinations(range(4), 3)])
    smallest = triangles.min(axis=0)
    # A convex quadrilateral's area is that of two of its triangles on either diagonal.
    whole = 0.5 * triangles.sum(axis=0)
    even = smallest >= _MIN_TRIANGLE * whole
    if not even.any():
        return quads[np.argmax(smallest)]
    return quads[np.flatnonzero(even)[np.argmax(whole[even])]]


# Hull vertices tried by well_spread_four (every quadruple: 10626 of them), and the
# least share of the quadrilateral's area each of its triangles must have (a rectangle's
# have half; three corners and a point a tenth of the way along an edge, a tenth).
_HULL_TRIED = 24
_MIN_TRIANGLE = 0.1


@functools.lru_cache(maxsize=_HULL_TRIED + 1)
def _quadruples(m: int) -> np.ndarray:
    """All quadruples (Q, 4) of range(m), in the order of itertools.combinations: made
    once per hull size (building the 10626 of 24 vertices costs a millisecond)."""
    quads = np.array(list(itertools.combinations(range(m), 4)), dtype=np.intp).reshape(-1, 4)
    quads.flags.writeable = False
    return quads


def _hull(image_pq: np.ndarray) -> np.ndarray:
    """Indices of the convex hull's vertices, counter-clockwise from the lowest index."""
    hull = convex_hull_indices(image_pq)
    return np.roll(hull, -int(np.argmin(hull)))


def _left_out(floor_xy: np.ndarray, candidates: np.ndarray) -> np.ndarray:
    """Up to MAX_LEFT_OUT of `candidates`, evenly spread over the lattice."""
    if len(candidates) <= MAX_LEFT_OUT:
        return candidates
    order = np.lexsort((floor_xy[candidates, 1], floor_xy[candidates, 0]))
    picks = np.linspace(0, len(candidates) - 1, MAX_LEFT_OUT).round().astype(int)
    return candidates[order[picks]]


def cross_validate(floor_xy, image_pq, covariance, inliers) -> CrossValidation:
    """Leave each (of up to MAX_LEFT_OUT) inlier corner out in turn: see CrossValidation."""
    used = np.flatnonzero(inliers)
    chosen = _left_out(floor_xy, used)
    # Leaving out a corner inside the hull leaves the four corners, and their exact map,
    # as they are.
    hull = set(used[_hull(image_pq[used])].tolist())
    four_all = used[well_spread_four(image_pq[used])]
    exact_all = four_point_map(floor_xy[four_all], image_pq[four_all])
    # Leaving out a hull vertex that is not one of the four most often leaves the same
    # four: their exact map is made once per quadruple.
    exact_of = {tuple(four_all.tolist()): exact_all}
    left_out, fit_error, exact_error = [], [], []
    for k in chosen:
        rest = used[used != k]
        if k in hull:
            try:
                four = rest[well_spread_four(image_pq[rest])]
                exact = exact_of.get(tuple(four.tolist()))
                if exact is None:
                    exact = exact_of[tuple(four.tolist())] = four_point_map(floor_xy[four], image_pq[four])
            except DegenerateGeometryError:
                # Without it the others' hull is a triangle (a corner on an edge of it):
                # no four of them give an exact map, and it is not left out.
                continue
        else:
            exact = exact_all
        fit = fit_points(floor_xy[rest], image_pq[rest], sigma_px=covariance[rest], estimate_scale=True)
        left_out.append(k)
        fit_error.append(np.linalg.norm(fit.map.to_floor(image_pq[k]) - floor_xy[k]))
        exact_error.append(np.linalg.norm(exact.to_floor(image_pq[k]) - floor_xy[k]))
    return CrossValidation(np.asarray(left_out, int), np.asarray(fit_error), np.asarray(exact_error))


def calibrate_image(image, grid, *, loss: str = "cauchy", rng=0, progress=None,
                    source: str | None = None, intrinsics: Intrinsics | None = None,
                    lens: str = "pinhole") -> Calibration:
    """Calibrate the camera from one photo of a floor grid.

    Parameters
    ----------
    image : array_like or path
        The photo: (H, W) gray or (H, W, 3|4) colour, or an image file.
    grid : str or Length
        The grid's spacing, e.g. "30cm", "0.3m", "300mm", "12in"; floor coordinates come
        out in its unit.
    loss : {"cauchy", "huber", "linear"}
        Loss of the fit; the robust default sets corners that do not fit aside.
    rng : numpy.random.Generator or int, optional
        Seed of the robust initialization.
    progress : callable, optional
        Called with a short message as each stage starts (the CLI prints them).
    source : str, optional
        The file `image` was read from, when it is given as an array, for the record.
    intrinsics : Intrinsics, optional
        The camera's calibration (:func:`floorcal.read_intrinsics`): the photo is
        undistorted with it first.
    lens : {"pinhole", "radial"}
        "radial": for a camera without a calibration. Where the corners show a bend
        (the F test of :func:`floorcal.check_distortion`, ``p_value < ALPHA``: the
        term need not explain most of the residuals, as the warning asks), the photo is
        undistorted with the radial term fitted to them and calibrated again, up to
        LENS_ROUNDS times while the corners still show a bend beyond its noise; the
        result's ``intrinsics`` holds the term and ``lens_fitted`` is True. Where no
        grid is found in the undistorted photo, the corners found before are moved by
        the lens instead (:func:`floorcal.lens.moved_corners`). Where they show no bend
        (a term the corners do not determine would only add its noise), the photo is
        calibrated as it is.

    Returns
    -------
    Calibration

    Raises
    ------
    InputError
        Not an image, a malformed `grid`, or both `intrinsics` and ``lens="radial"``.
    CornerDetectionError
        No floor grid in the image.

    Notes
    -----
    The corners are weighted by their covariances from the detector, scaled by a factor
    estimated from the residuals: the covariance of the map then reflects how well the
    corners really fit (lens distortion, a warped floor), not only the detector's view.
    It is the sandwich-bounded one (``fit_points(..., covariance="sandwich")``): where
    the corners that carry the map's weight scatter more than their stated covariances
    say (parquet's grain, far corners), the map's covariance grows there
    (docs/calibrate.md, "Measured end to end").
    With a fitted lens term, the map's covariance is the undistorted photo's, given the
    term; :meth:`Calibration.floor_covariance` adds the term's own uncertainty.
    """
    if lens not in ("pinhole", "radial"):
        raise InputError(f"lens must be 'pinhole' or 'radial', got {lens!r}")
    if lens == "radial" and intrinsics is not None:
        raise InputError("intrinsics give the lens and lens='radial' fits it to the corners: use one")
    grid = grid if isinstance(grid, Length) else parse_length(grid)
    if not MIN_GRID_M <= grid.metres <= MAX_GRID_M:
        raise InputError(f"a grid spacing of {grid} is no floor pattern's: give the spacing of "
                         f"its lines, between {MIN_GRID_M * 1e3:g} mm and {MAX_GRID_M / 1e3:g} km (e.g. 30cm)")
    say = progress or (lambda message: None)
    photo = image
    if intrinsics is not None or lens == "radial":  # the pixels themselves, to undistort
        if isinstance(image, (str, os.PathLike)):
            from .images import read_image

            source, photo = source or str(image), read_image(image)
        else:
            photo = np.asarray(image)
    calibration = _calibrate(photo if intrinsics is None else intrinsics.undistort(photo),
                             grid, loss, rng, say, source, intrinsics)
    if lens == "radial":
        k1 = 0.0
        for round_ in range(LENS_ROUNDS):
            check = calibration.distortion
            if check is None:  # too few inliers to test: no bend shows
                break
            # The first round asks the F test alone, not the warning's share explained
            # (MIN_EXPLAINED): a bend the corners determine but that explains less than
            # half of their residuals (a far or small grid: the map absorbs most of it)
            # still biases the floor away from the grid beyond the stated uncertainty,
            # while a fitted term carries its own uncertainty into floor_covariance.
            settled = abs(check.k1) <= check.k1_std if round_ else check.p_value >= ALPHA
            if settled:
                break
            say(f"undistorting the photo with the radial term k1 = {k1 + check.k1:.4g}")
            fitted = radial_intrinsics(k1 + check.k1, calibration.frame)
            try:
                corners = _detect(fitted.undistort(photo), say, source)
            except CornerDetectionError:
                # The detector holds some grids by a thread (a parquet seed found on one
                # photo, not on the next): the corners found are moved by the lens instead.
                say("no grid found in the undistorted photo: moving the corners found through the lens")
                corners = moved_corners(calibration.corners, k1, k1 + check.k1)
            calibration = _fit(corners, grid, loss, rng, say, fitted, lens_fitted=True)
            k1 += check.k1
    return calibration


def _calibrate(image, grid, loss, rng, say, source, intrinsics) -> Calibration:
    """calibrate_image on the photo as given (undistorted with `intrinsics`, if any)."""
    return _fit(_detect(image, say, source), grid, loss, rng, say, intrinsics)


def _detect(image, say, source) -> GridCorners:
    say("detecting the grid's corners")
    corners = detect_grid(image)
    return corners if source is None else dataclasses.replace(corners, source=str(source))


def _fit(corners, grid, loss, rng, say, intrinsics, lens_fitted=False) -> Calibration:
    """The calibration from the corners found."""
    floor_xy = corners.floor_xy(grid.value)
    say(f"fitting the map to {len(corners)} corners")
    fit = fit_points(floor_xy, corners.image_pq, sigma_px=corners.covariance, loss=loss,
                     estimate_scale=True, covariance="sandwich", rng=rng)
    inliers = np.flatnonzero(fit.inliers)
    four = inliers[well_spread_four(corners.image_pq[inliers])]
    exact = four_point_map(floor_xy[four], corners.image_pq[four])
    return Calibration(corners, grid, fit, four, exact, intrinsics, lens_fitted)
