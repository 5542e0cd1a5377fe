"""Is the projective map enough? A test of the corners for radial lens distortion.

The floor-to-image map is exact for a pinhole camera. A real lens also bends straight
lines about the image centre, which no projective map can follow: the fit then spreads
the bend over its residuals, and floor points away from the grid come out wrong by more
than the stated uncertainty says. :func:`check_distortion` fits the corners again with
one radial term and says whether it explains them. :func:`read_intrinsics` reads a camera's
calibration from OpenCV, and :func:`radial_intrinsics` makes one of the test's radial term
(for a camera without a calibration); :meth:`Intrinsics.undistort` makes the photo a
pinhole's, and :func:`moved_corners` moves corners found on one photo to where another
undistortion shows them.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ._detect.lattice_map import _apply, _fit_homography
from .errors import InputError
from .exact import normalize_points
from .projective import ProjectiveMap

#: False-alarm probability of the F test for the radial term, were the corners' errors
#: independent and Gaussian with the shapes of their covariances.
ALPHA = 1e-3

#: The share of the residuals' weighted squared sum the radial term must explain.
#: Detector errors that run along the grid's lines (texture, JPEG) pass the F test alone
#: on some pinhole renders (2 of the benchmark suites' 231 photos, the term explaining
#: at most 26% on any); a lens's bend is most of the residuals (83-98% on real photos).
MIN_EXPLAINED = 0.5

#: Fewer corners than this leave too few redundant coordinates to test (2N - 9 of them).
MIN_CORNERS = 9


def distort(image_pq, k1: float, frame) -> np.ndarray:
    """Where a lens with radial coefficient k1 shows the pinhole's pixels.

    Parameters
    ----------
    image_pq : (..., 2) array_like, px
        Pixels of the pinhole image (the projective map's).
    k1 : float
        The radial coefficient: ``c + (u - c) (1 + k1 |u - c|^2 / R^2)``, c the centre of
        the frame and R its half-diagonal, so that the frame's corners move by |k1| R px.
    frame : (P, Q)
        The image's extent in pixel centres, (width - 1, height - 1), px.

    Returns
    -------
    (..., 2) ndarray, px
    """
    centre = 0.5 * np.asarray(frame, float)
    return centre + (np.asarray(image_pq, float) - centre) * radial_factor(image_pq, k1, frame)


def undistort(image_pq, k1: float, frame) -> np.ndarray:
    """The pinhole's pixels of pixels a lens of radial coefficient k1 shows: the inverse
    of :func:`distort` (fixed-point iteration), (..., 2) px."""
    centre = 0.5 * np.asarray(frame, float)
    seen = np.asarray(image_pq, float)
    u = seen.copy()
    # u = c + (seen - c) / radial_factor(u): a contraction for |k1| well under 1.
    for _ in range(_UNDISTORT_ITERATIONS):
        u = centre + (seen - centre) / radial_factor(u, k1, frame)
    return u


# Fixed-point steps of undistort: each shrinks the error by at most about 2 |k1| (to
# 1e-12 px after 20 steps at |k1| = 0.1).
_UNDISTORT_ITERATIONS = 20


def radial_factor(image_pq, k1: float, frame) -> np.ndarray:
    """``1 + k1 |u - c|^2 / R^2`` at pinhole pixels u (..., 2): :func:`distort`'s
    stretch, (..., 1)."""
    centre = 0.5 * np.asarray(frame, float)
    d = np.asarray(image_pq, float) - centre
    return 1.0 + k1 * (d**2).sum(axis=-1, keepdims=True) / (centre**2).sum()


@dataclass(frozen=True, eq=False)
class DistortionCheck:
    """The corners fitted with and without one radial distortion term.

    The radial model (:func:`distort`): the pinhole sees a floor point at pixel u (the
    projective map), the lens moves it to ``c + (u - c) (1 + k1 |u - c|^2 / R^2)``, with
    c the image centre and R the half-diagonal of the frame (px).

    Attributes
    ----------
    k1 : float
        The radial coefficient (negative for barrel distortion, positive for pincushion).
    k1_std : float
        Its standard deviation, from the fit's residuals.
    frame_shift_px : float
        How far the term moves the frame's corners, ``|k1| R``, px.
    corner_shift_px : float
        How far it moves the grid corner farthest from the centre, px.
    rms_px : (float, float)
        RMS pixel residual of the corners without and with the term, px.
    explained : float
        The share of the weighted squared residuals the term removes (0 to 1).
    p_value : float
        Of the F test that the term explains nothing.
    n_corners : int
        Corners the test used (the fit's inliers).
    significant : bool
        ``p_value < ALPHA`` and ``explained >= MIN_EXPLAINED``: the photo needs
        undistorting.
    """

    k1: float
    k1_std: float
    frame_shift_px: float
    corner_shift_px: float
    rms_px: tuple[float, float]
    explained: float
    p_value: float
    n_corners: int
    significant: bool

    def message(self) -> str:
        """One line for the user: what the test found, and what to do if it matters."""
        before, after = self.rms_px
        if not self.significant:
            return (f"no lens distortion shows in the corners (a radial term, k1 = {self.k1:.2g}, "
                    f"explains {100 * self.explained:.0f}% of their residuals)")
        return (f"the corners bend as a lens does: radial distortion k1 = {self.k1:.3g} +- "
                f"{self.k1_std:.2g} (it moves the frame's corners by {self.frame_shift_px:.3g} px) "
                f"explains {100 * self.explained:.0f}% of the residuals (RMS {before:.3g} -> "
                f"{after:.3g} px). A projective map cannot follow it, so floor points away from "
                f"the grid are off by more than stated: undistort the photo with the camera's "
                f"calibration first (floorcal fit --intrinsics FILE, or cv2.undistort) and fit again, "
                f"or let floorcal fit --lens radial undistort it with this term")

    def summary(self) -> dict:
        """JSON-ready: every attribute, with units in the names."""
        return {
            "k1": self.k1,
            "k1_std": self.k1_std,
            "frame_shift_px": self.frame_shift_px,
            "corner_shift_px": self.corner_shift_px,
            "rms_px_without": self.rms_px[0],
            "rms_px_with": self.rms_px[1],
            "explained": self.explained,
            "p_value": self.p_value,
            "n_corners": self.n_corners,
            "significant": self.significant,
        }


def check_distortion(fit, frame) -> DistortionCheck | None:
    """Test whether one radial distortion term explains a fit's residuals.

    Parameters
    ----------
    fit : FitResult
        A map fitted to points and their pixels (:func:`floorcal.fit_points`); its inliers
        are tested, each weighted by its stated pixel covariance (the shapes matter: their
        common scale is estimated).
    frame : (P, Q)
        The image's extent in pixel centres, (width - 1, height - 1), px: the term is
        centred on the frame.

    Returns
    -------
    DistortionCheck, or None with fewer than MIN_CORNERS inliers.
    """
    from scipy.optimize import least_squares
    from scipy.special import fdtrc  # (scipy.stats takes a second to import)

    corr, used = fit.correspondences, fit.inliers
    x, p = corr.floor_xy[used], corr.image_pq[used]
    n = len(x)
    if n < MIN_CORNERS:
        return None
    covariance = np.broadcast_to(np.eye(2), (n, 2, 2)) if corr.cov_px is None else corr.cov_px[used]
    centre = 0.5 * np.asarray(frame, float)
    R = float(np.hypot(*centre))
    # Whitened residuals: each corner's error in units of its own covariance.
    W = np.linalg.inv(np.linalg.cholesky(covariance))
    # Both sides normalized for a well-scaled fit.
    T_floor, x_n = normalize_points(x)
    T_image, _ = normalize_points(p)
    xh = np.column_stack([x_n, np.ones(n)])
    M = T_image @ fit.map.as_matrix() @ np.linalg.inv(T_floor)
    start = (M / M[2, 2]).ravel()[:8]
    image_from_n = np.linalg.inv(T_image)

    def misfit(theta):  # (n, 2) px: where the map (and the lens, given k1) put the corners
        Hn = np.append(theta[:8], 1.0).reshape(3, 3)
        u = xh @ Hn.T
        u = u[:, :2] / u[:, 2:]
        u = u @ image_from_n[:2, :2].T + image_from_n[:2, 2]
        return (distort(u, theta[8], frame) if len(theta) > 8 else u) - p

    def residuals(theta):
        return np.einsum("nab,nb->na", W, misfit(theta)).ravel()

    plain = least_squares(residuals, start, method="lm", x_scale="jac")
    bent = least_squares(residuals, np.append(plain.x, 0.0), method="lm", x_scale="jac")
    chi2_plain, chi2_bent = 2.0 * plain.cost, 2.0 * bent.cost
    dof = 2 * n - 9
    k1 = float(bent.x[8])
    # The term's standard deviation: its diagonal entry of the inverse information,
    # the noise scale from the residuals.
    JtJ = bent.jac.T @ bent.jac
    k1_var = np.linalg.pinv(JtJ)[8, 8] * chi2_bent / dof
    explained = 1.0 - chi2_bent / chi2_plain if chi2_plain > 0 else 0.0
    statistic = (chi2_plain - chi2_bent) / (chi2_bent / dof) if chi2_bent > 0 else np.inf
    p_value = float(fdtrc(1, dof, max(statistic, 0.0)))

    def rms(theta):  # of the pixel residuals, px
        return float(np.sqrt(np.mean(np.sum(misfit(theta) ** 2, axis=1))))

    r_max = float(np.max(np.linalg.norm(p - centre, axis=1)))
    return DistortionCheck(
        k1=k1,
        k1_std=float(np.sqrt(max(k1_var, 0.0))),
        frame_shift_px=abs(k1) * R,
        corner_shift_px=abs(k1) * r_max**3 / R**2,
        rms_px=(rms(plain.x), rms(bent.x)),
        explained=float(explained),
        p_value=p_value,
        n_corners=n,
        significant=bool(p_value < ALPHA and explained >= MIN_EXPLAINED),
    )


def radial_sensitivity(fit, k1: float, frame, image_pq, step: float = 1e-3) -> np.ndarray:
    """How the floor point seen at a pixel moves with the radial term a photo was
    undistorted with, the map refitted to the corners: floor units per unit of k1.

    `fit` is a map fitted to corners of the photo undistorted with k1 (pixels of that
    undistorted photo). Were the lens k1 + dk, every pixel would be undistorted
    differently, the corners too, and the refitted map would follow them: the floor
    point of `image_pq` changes by ``dk * radial_sensitivity(...)``. With the term's
    standard deviation s, ``s^2 g g^T`` is its share of the floor covariance (the rest,
    the map's given the term, is independent of it: the Schur complement of the joint
    least squares).

    Parameters
    ----------
    fit : FitResult
        The map of the undistorted photo; its inlier corners are refitted (linear loss,
        their stated covariances as weights).
    k1 : float
        The radial term the photo was undistorted with.
    frame : (P, Q)
        The image's extent in pixel centres, px.
    image_pq : (..., 2) array_like, px
        Pixels of the undistorted photo.
    step : float
        Half the central difference's span in k1 (the floor point is smooth in k1).

    Returns
    -------
    (..., 2) ndarray, floor units per unit k1
    """
    from .fit import fit_points

    corr, used = fit.correspondences, fit.inliers
    covariance = None if corr.cov_px is None else corr.cov_px[used]
    photo = distort(corr.image_pq[used], k1, frame)
    seen = distort(np.asarray(image_pq, float), k1, frame)

    def floor(dk):  # the floor points of `image_pq` with the lens k1 + dk, the map refitted
        refit = fit_points(corr.floor_xy[used], undistort(photo, k1 + dk, frame), sigma_px=covariance)
        return refit.map.to_floor(undistort(seen, k1 + dk, frame))

    return (floor(step) - floor(-step)) / (2.0 * step)


def radial_jacobian(image_pq, k1: float, frame) -> np.ndarray:
    """(..., 2, 2) derivative of :func:`distort` at pinhole pixels u (..., 2):
    ``f I + 2 k1 (u - c)(u - c)^T / R^2``, f the :func:`radial_factor`."""
    centre = 0.5 * np.asarray(frame, float)
    d = np.asarray(image_pq, float) - centre
    f = radial_factor(image_pq, k1, frame)[..., None]
    return f * np.eye(2) + (2.0 * k1 / (centre**2).sum()) * d[..., :, None] * d[..., None, :]


def moved_corners(corners, k1_from: float, k1_to: float):
    """The corners of a photo undistorted with the radial term k1_from, where the photo
    undistorted with k1_to shows them: positions and covariances (a term of 0: the photo
    as it is).

    For a photo whose undistorted version the detector refuses: its corners, found where
    the lens bends the grid, are then moved by the lens instead of found again.

    Parameters
    ----------
    corners : GridCorners
    k1_from, k1_to : float
        The radial terms (:func:`distort`'s), of the frame of `corners.image_shape`.

    Returns
    -------
    GridCorners
        The same lattice indices; the grid's homography refitted to the moved positions.
    """
    height, width = corners.image_shape[:2]
    frame = (width - 1.0, height - 1.0)
    seen = distort(corners.image_pq, k1_from, frame)
    pq = undistort(seen, k1_to, frame)
    # Through the photo's own pixels: undistort's derivative is distort's inverse.
    J = np.linalg.solve(radial_jacobian(pq, k1_to, frame), radial_jacobian(corners.image_pq, k1_from, frame))
    covariance = J @ corners.covariance @ np.swapaxes(J, -1, -2)
    H = _fit_homography(corners.grid_ij.astype(float), pq)
    residual = float(np.sqrt(np.mean(np.sum((_apply(H, corners.grid_ij) - pq) ** 2, axis=1))))
    return replace(
        corners, image_pq=pq, covariance=covariance, grid_map=ProjectiveMap.from_matrix(H),
        residual_rms_px=residual,
        diagnostics={**corners.diagnostics, "moved_from_k1": float(k1_from), "moved_to_k1": float(k1_to)})


@dataclass(frozen=True, eq=False)
class Intrinsics:
    """A camera's intrinsics from OpenCV's calibration, to undistort its photos with.

    Attributes
    ----------
    matrix : (3, 3) ndarray, px
        The camera matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]].
    distortion : (K,) ndarray
        OpenCV's distortion coefficients (k1, k2, p1, p2[, k3, ...]).
    size : (width, height) or None
        The image size the calibration was made at, px, if the file states it.
    source : str or None
        The file it was read from.
    """

    matrix: np.ndarray
    distortion: np.ndarray
    size: tuple[int, int] | None = None
    source: str | None = None

    def __post_init__(self):
        self.matrix.flags.writeable = False
        self.distortion.flags.writeable = False

    def undistort(self, image: np.ndarray) -> np.ndarray:
        """The photo as a pinhole with the same camera matrix would show it (the pixels
        keep their scale and centre), for the projective map to hold; black where the
        pinhole sees beyond the photo.

        Raises InputError where the photo's size is not the calibration's.
        """
        import cv2

        height, width = image.shape[:2]
        if self.size is not None and tuple(self.size) != (width, height):
            raise InputError(
                f"the camera was calibrated at {self.size[0]} x {self.size[1]} px and the photo is "
                f"{width} x {height}: use a calibration of this resolution and orientation (a "
                f"portrait photo needs a portrait calibration)")
        maps = cv2.initUndistortRectifyMap(self.matrix, self.distortion, None, self.matrix,
                                           (width, height), cv2.CV_32FC1)
        # Bicubic, not cv2.undistort's bilinear: linear interpolation moves a corner by a
        # share of a pixel that depends on its sub-pixel phase. On the benchmark renders
        # bent by k1 = -0.02 and +0.02, the radial term fitted after undistorting came out
        # 3 times closer (median error 0.00020 against 0.00059).
        return cv2.remap(image, maps[0], maps[1], cv2.INTER_CUBIC)

    def summary(self) -> dict:
        """JSON-ready: the file, the matrix, the coefficients, the size."""
        return {"source": self.source, "matrix": self.matrix.tolist(),
                "distortion": self.distortion.tolist(),
                "size": None if self.size is None else list(self.size)}


def radial_intrinsics(k1: float, frame) -> Intrinsics:
    """The camera of :func:`distort`'s radial model in OpenCV's terms, to undistort with.

    OpenCV measures the radius in focal lengths; with the focal length set to R (the
    frame's half-diagonal) and the principal point at the frame's centre, its k1 is ours,
    and ``Intrinsics.undistort`` moves every pixel back to where the pinhole saw it.

    Parameters
    ----------
    k1 : float
        The radial coefficient (e.g. ``DistortionCheck.k1``).
    frame : (P, Q)
        The image's extent in pixel centres, (width - 1, height - 1), px.

    Returns
    -------
    Intrinsics
        Its focal length is a unit of the model, not the camera's: only the bend is known.
    """
    k1 = float(k1)
    if not np.isfinite(k1):
        raise InputError(f"k1 must be a finite number, got {k1!r}")
    centre = 0.5 * np.asarray(frame, float)
    R = float(np.hypot(*centre))
    matrix = np.array([[R, 0.0, centre[0]], [0.0, R, centre[1]], [0.0, 0.0, 1.0]])
    size = (int(round(frame[0])) + 1, int(round(frame[1])) + 1)
    return Intrinsics(matrix, np.array([k1, 0.0, 0.0, 0.0, 0.0]), size,
                      f"floorcal's radial term k1 = {k1:.4g}")


def read_intrinsics(path) -> Intrinsics:
    """Read a camera calibration saved by OpenCV (cv2.FileStorage, XML or YAML) with the
    nodes ``camera_matrix`` and ``distortion_coefficients`` (and optionally
    ``image_width``, ``image_height``), as OpenCV's calibration samples write it.

    Raises InputError for a missing file or one without those nodes.
    """
    import os

    import cv2

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise InputError(f"no such camera file: {path}")
    what = "an OpenCV calibration file (XML or YAML with camera_matrix and distortion_coefficients)"
    try:
        storage = cv2.FileStorage(path, cv2.FILE_STORAGE_READ)
    except Exception:  # (a parse error surfaces as cv2.error or SystemError)
        raise InputError(f"cannot read {path} as {what}") from None
    try:
        matrix = storage.getNode("camera_matrix").mat()
        distortion = storage.getNode("distortion_coefficients").mat()
        width, height = storage.getNode("image_width").real(), storage.getNode("image_height").real()
    finally:
        storage.release()
    if matrix is None or distortion is None:
        raise InputError(f"{path} is not {what}")
    matrix, distortion = np.asarray(matrix, float), np.asarray(distortion, float).ravel()
    if matrix.shape != (3, 3) or distortion.size not in (4, 5, 8, 12, 14) or not (
            np.isfinite(matrix).all() and np.isfinite(distortion).all()) or not (
            matrix[0, 0] > 0 and matrix[1, 1] > 0):
        raise InputError(f"{path}: camera_matrix must be 3 x 3 with positive focal lengths and "
                         f"distortion_coefficients 4, 5, 8, 12 or 14 finite numbers")
    size = (int(width), int(height)) if width > 0 and height > 0 else None
    return Intrinsics(matrix, distortion, size, path)
