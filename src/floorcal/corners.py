"""Floor-grid corners in one photo: ``detect_grid(image) -> GridCorners``.

The floor is a plane and its pattern a square lattice, so the whole grid is one
projective map of the lattice; floorcal finds it in four steps (docs/detection.md says
why these and what else was tried):

1. **Candidates.** The local orientation of the image (the structure tensor's double
   angle, weighted by its coherence) turns every grid kind into the same picture: a
   checkerboard's edges, a tile floor's grout lines and a parquet's grain all change
   direction at a lattice corner, where the orientation field has a saddle. The
   saddles' strength, ``-det`` of the field's Hessian summed over its two channels, is
   computed on a small image pyramid.
2. **Seed.** Around a strong candidate, two neighbour vectors that predict the other
   candidates of a 3 x 3 patch of lattice give a first local lattice, which is
   verified in the image.
3. **Growth.** A homography fitted to the lattice found so far, corrected by the
   residuals of the nearest corners, predicts the next ring of lattice nodes; each is
   refined in the image and accepted only if it looks like the corners already found.
   Growth stops at the frame's edges, behind occluders and where the cells become too
   small to resolve.
4. **Refinement.** Every corner is the centre of point symmetry of the image near it:
   the two lattice lines through it are straight, so the image is symmetric under a
   half turn about the corner, whatever the pattern, blur or perspective. The position
   minimizes the differences of the image at pairs of points placed symmetrically about
   it (Gauss-Newton, at the pyramid level that suits the local cell size), and the
   residuals of that fit give each corner its 2 x 2 covariance.

Pixels follow OpenCV: integer coordinates are pixel centres, p to the right, q down.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field

import numpy as np

from .errors import CornerDetectionError, InputError
from .projective import ProjectiveMap

#: Corner models floorcal recognizes, by the look of the image at a lattice corner.
KINDS = ("checkerboard", "tiles", "parquet")

FRAME_CONVENTION = (
    "grid frame: x forward (the lattice direction closest to the camera's viewing "
    "direction on the floor), y to the left (right-handed, z up), origin at the detected "
    "corner nearest the bottom centre of the image, one unit per grid spacing; "
    "image pixels: p right, q down, integer values at pixel centres"
)

# Smallest image side accepted: a 3 x 3 patch of resolvable corners needs at least this.
MIN_IMAGE_SIDE_PX = 16
# Smallest lattice floorcal reports as a grid: fewer corners, or fewer rows or columns,
# fit too many false lattices of texture to be trusted.
MIN_CORNERS = 12
MIN_LINES = 3


# -- input ---------------------------------------------------------------------------


def _load_gray(image) -> tuple[np.ndarray, tuple[int, ...], str | None]:
    """The image as float32 gray in [0, 1], its original shape, and its path if any."""
    import cv2

    source = None
    if isinstance(image, (str, os.PathLike)):
        source = os.fspath(image)
        if not os.path.exists(source):
            raise InputError(f"no such image file: {source}")
        if os.path.isdir(source):
            raise InputError(f"{source} is a folder, not an image file")
        array = cv2.imread(source, cv2.IMREAD_ANYDEPTH | cv2.IMREAD_ANYCOLOR)
        if array is None:
            raise InputError(
                f"cannot read {source} as an image (OpenCV reads PNG, JPEG, TIFF, BMP, ...)"
            )
    else:
        try:
            array = np.asarray(image)
        except (TypeError, ValueError) as exc:
            raise InputError(f"image must be an array or a path, got {type(image).__name__}") from exc
    if array.dtype == bool or not (
        np.issubdtype(array.dtype, np.integer) or np.issubdtype(array.dtype, np.floating)
    ):
        raise InputError(f"image must hold numbers (uint8, uint16 or float), got dtype {array.dtype}")
    if array.ndim == 3 and array.shape[2] == 1:
        array = array[:, :, 0]
    if array.ndim not in (2, 3) or (array.ndim == 3 and array.shape[2] not in (3, 4)):
        raise InputError(
            f"image must be (H, W) gray or (H, W, 3|4) colour, got shape {array.shape}"
        )
    shape = tuple(int(s) for s in array.shape)
    if min(shape[:2]) < MIN_IMAGE_SIDE_PX:
        raise InputError(
            f"image is {shape[1]} x {shape[0]} px: too small to show a floor grid "
            f"(at least {MIN_IMAGE_SIDE_PX} x {MIN_IMAGE_SIDE_PX} px needed)"
        )
    if np.issubdtype(array.dtype, np.integer):
        scale = 1.0 / max(float(np.iinfo(array.dtype).max), 1.0)
        gray = array.astype(np.float32) * np.float32(scale)
    else:
        gray = array.astype(np.float32)
        if not np.isfinite(gray).all():
            raise InputError("image has NaN or infinite pixel values")
    if gray.ndim == 3:
        # Equal channel weights: the result does not depend on RGB or BGR order.
        gray = cv2.transform(gray[:, :, :3], np.full((1, 3), 1.0 / 3.0, np.float32))
    return np.ascontiguousarray(gray), shape, source


def _noise_sigma(gray: np.ndarray) -> float:
    """Robust estimate of the pixel noise (Immerkaer 1996, with a median for robustness)."""
    import cv2

    kernel = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float32)
    response = cv2.filter2D(gray, cv2.CV_32F, kernel)[1:-1, 1:-1]
    # For white noise the kernel's output has standard deviation 6 sigma; the median of
    # its absolute value is 0.6745 of that.
    return float(np.median(np.abs(response))) / (6.0 * 0.6745)


# -- the image pyramid ---------------------------------------------------------------


class _Pyramid:
    """Gaussian pyramid (``cv2.pyrDown``): a level-l pixel u sits at level-0 ``2**l * u``."""

    def __init__(self, gray: np.ndarray):
        self.levels = [gray]
        self._samplers: dict[int, np.ndarray] = {}

    def level(self, l: int) -> np.ndarray:
        import cv2

        while len(self.levels) <= l:
            self.levels.append(cv2.pyrDown(self.levels[-1]))
        return self.levels[l]

    def sampler(self, l: int) -> np.ndarray:
        """(H, W, 3) float32: the level's values and their p and q derivatives."""
        import cv2

        if l not in self._samplers:
            F = self.level(l)
            gp = cv2.Sobel(F, cv2.CV_32F, 1, 0, ksize=1, scale=0.5)
            gq = cv2.Sobel(F, cv2.CV_32F, 0, 1, ksize=1, scale=0.5)
            self._samplers[l] = cv2.merge([F, gp, gq])
        return self._samplers[l]

    def shape(self, l: int) -> tuple[int, int]:
        return self.level(l).shape[:2]


def _sample(image: np.ndarray, pq: np.ndarray) -> np.ndarray:
    """Bilinear samples of `image` at `pq` (..., 2); the result has shape (..., channels)."""
    import cv2

    shape = pq.shape[:-1]
    flat = pq.reshape(-1, 2).astype(np.float32)
    # cv2.remap takes maps of at most 32767 columns: sample a (rows, 1024) block.
    n = flat.shape[0]
    cols = 1024
    rows = -(-n // cols)
    padded = np.zeros((rows * cols, 2), np.float32)
    padded[:n] = flat
    out = cv2.remap(
        image,
        padded[:, 0].reshape(rows, cols),
        padded[:, 1].reshape(rows, cols),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )
    channels = 1 if out.ndim == 2 else out.shape[2]
    return out.reshape(rows * cols, channels)[:n].reshape(*shape, channels)


# -- candidates ----------------------------------------------------------------------


def _orientation_field(F: np.ndarray, noise: float, rho: float) -> tuple[np.ndarray, np.ndarray]:
    """The double-angle orientation field (o1, o2) = coherence * (cos 2t, sin 2t)."""
    import cv2

    gp = cv2.Sobel(F, cv2.CV_32F, 1, 0, ksize=3, scale=0.125)
    gq = cv2.Sobel(F, cv2.CV_32F, 0, 1, ksize=3, scale=0.125)
    jpp = cv2.GaussianBlur(gp * gp, (0, 0), rho)
    jqq = cv2.GaussianBlur(gq * gq, (0, 0), rho)
    jpq = cv2.GaussianBlur(gp * gq, (0, 0), rho)
    # Regions whose gradient energy is at the noise level get no orientation: the
    # Sobel gradient of white noise sigma has variance about 0.19 sigma^2 per component.
    floor = np.float32(2.0 * 0.19 * noise**2 + 1e-12)
    energy = jpp + jqq + floor
    return (jpp - jqq) / energy, 2.0 * jpq / energy


def _saddle_response(channels, sigma: float) -> np.ndarray:
    """-sum over channels of det(Hessian) at scale `sigma`, scale-normalized."""
    import cv2

    total = None
    for C in channels:
        G = cv2.GaussianBlur(C, (0, 0), sigma)
        dpp = cv2.Sobel(G, cv2.CV_32F, 2, 0, ksize=3, scale=0.25)
        dqq = cv2.Sobel(G, cv2.CV_32F, 0, 2, ksize=3, scale=0.25)
        dpq = cv2.Sobel(G, cv2.CV_32F, 1, 1, ksize=3, scale=0.25)
        det = dpp * dqq - dpq * dpq
        total = -det if total is None else total - det
    return total * np.float32(sigma**4)


# Candidate kinds: saddles of the gray image (checkerboards) and saddles of its
# orientation field (any grid whose lines change direction at the corners).
_CANDIDATE_TYPES = ("gray saddle", "orientation saddle")


@dataclass
class _Candidates:
    pq: np.ndarray  # (N, 2) level-0 px
    level: np.ndarray  # (N,) pyramid level they were found at
    kind: np.ndarray  # (N,) index into _CANDIDATE_TYPES
    rank: np.ndarray  # (N,) rank by strength within its level and kind (0 strongest)


def _peaks(R: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray]:
    """The `count` strongest 5 x 5 local maxima of R, away from the border."""
    import cv2

    peaks = (R == cv2.dilate(R, np.ones((5, 5), np.uint8))) & (R > 0)
    peaks[:3, :] = peaks[-3:, :] = False
    peaks[:, :3] = peaks[:, -3:] = False
    q, p = np.nonzero(peaks)
    s = R[q, p]
    order = np.argsort(-s)[:count]
    return np.column_stack([p[order], q[order]]).astype(float), s[order]


def _candidates(pyr: _Pyramid, noise: float, first: int, last: int, per_level: int) -> _Candidates:
    import cv2

    pqs, levels, kinds, ranks = [], [], [], []
    for l in range(first, last + 1):
        F = pyr.level(l)
        if min(F.shape) < 24:
            break
        responses = (
            _saddle_response((F,), sigma=1.5),
            _saddle_response(_orientation_field(F, _level_noise(noise, l), rho=1.5), sigma=1.5),
        )
        for kind, R in enumerate(responses):
            pq, _ = _peaks(R, per_level)
            pqs.append(pq * 2.0**l)
            levels.append(np.full(len(pq), l))
            kinds.append(np.full(len(pq), kind))
            ranks.append(np.arange(len(pq)))
    if not pqs:
        return _Candidates(np.zeros((0, 2)), np.zeros(0, int), np.zeros(0, int), np.zeros(0, int))
    return _Candidates(np.concatenate(pqs), np.concatenate(levels), np.concatenate(kinds),
                       np.concatenate(ranks))


def _level_noise(noise: float, level: int) -> float:
    """Pixel noise at a pyramid level: pyrDown's 5 x 5 kernel passes 70/256 of white noise."""
    return noise * (70.0 / 256.0) ** level


# -- homographies of the lattice -----------------------------------------------------


def _fit_homography(ij: np.ndarray, pq: np.ndarray, weights=None) -> np.ndarray:
    """Least-squares H (3 x 3) with pq ~ H(ij): normalized DLT, then Gauss-Newton."""
    ij = np.asarray(ij, float)
    pq = np.asarray(pq, float)

    def normalizer(x):
        m = x.mean(axis=0)
        s = np.sqrt(2.0) / max(np.sqrt(((x - m) ** 2).sum(axis=1).mean()), 1e-12)
        return np.array([[s, 0, -s * m[0]], [0, s, -s * m[1]], [0, 0, 1.0]])

    Ta, Tb = normalizer(ij), normalizer(pq)
    a = ij * Ta[0, 0] + Ta[:2, 2]
    b = pq * Tb[0, 0] + Tb[:2, 2]
    n = len(a)
    w = np.ones(n) if weights is None else np.sqrt(np.asarray(weights, float))
    A = np.zeros((2 * n, 9))
    A[0::2, 0:2], A[0::2, 2] = a, 1
    A[0::2, 6:8] = -b[:, :1] * a
    A[0::2, 8] = -b[:, 0]
    A[1::2, 3:5], A[1::2, 5] = a, 1
    A[1::2, 6:8] = -b[:, 1:] * a
    A[1::2, 8] = -b[:, 1]
    A *= np.repeat(w, 2)[:, None]
    h = np.linalg.svd(A, full_matrices=False)[2][-1]
    Hn = h.reshape(3, 3)
    # A few Gauss-Newton steps on the geometric (pixel) error, in normalized coordinates.
    for _ in range(3):
        x = np.column_stack([a, np.ones(n)]) @ Hn.T
        proj = x[:, :2] / x[:, 2:]
        r = (proj - b) * w[:, None]
        J = np.zeros((n, 2, 9))
        inv = 1.0 / x[:, 2]
        J[:, 0, 0:2], J[:, 0, 2] = a * inv[:, None], inv
        J[:, 1, 3:5], J[:, 1, 5] = a * inv[:, None], inv
        J[:, 0, 6:8] = -(proj[:, :1] * a) * inv[:, None]
        J[:, 0, 8] = -proj[:, 0] * inv
        J[:, 1, 6:8] = -(proj[:, 1:] * a) * inv[:, None]
        J[:, 1, 8] = -proj[:, 1] * inv
        J = (J * w[:, None, None]).reshape(2 * n, 9)
        step = np.linalg.lstsq(J, -r.reshape(-1), rcond=None)[0]
        Hn = Hn + step.reshape(3, 3)
        Hn /= np.linalg.norm(Hn)
    H = np.linalg.inv(Tb) @ Hn @ Ta
    return H / np.linalg.norm(H)


def _apply(H: np.ndarray, ij: np.ndarray) -> np.ndarray:
    x = np.asarray(ij, float) @ H[:, :2].T + H[:, 2]
    return x[..., :2] / x[..., 2:]


def _jacobian(H: np.ndarray, ij: np.ndarray) -> np.ndarray:
    """(N, 2, 2): column 0 is d(pq)/di, column 1 d(pq)/dj, in px per cell."""
    x = np.asarray(ij, float) @ H[:, :2].T + H[:, 2]
    w = x[..., 2:3]
    pq = x[..., :2] / w
    # d(pq)/d(ij) = (H[:2, :2] - pq * H[2, :2]) / w
    return (H[None, :2, :2] - pq[..., :, None] * H[None, 2:3, :2]) / w[..., None]


# -- refinement by point symmetry ----------------------------------------------------

# Half-size of the symmetric window, in cells: the lattice lines through the corner fill
# it, the neighbouring parallel lines (one cell away) stay out of it.
_WINDOW_CELLS = 0.42
# Gaussian weight of the window, in cells.
_WEIGHT_CELLS = 0.25


@dataclass
class _Refined:
    pq: np.ndarray  # (N, 2) level-0 px
    cov: np.ndarray  # (N, 2, 2) level-0 px^2
    asymmetry: np.ndarray  # (N,) weighted sum of r^2 over twice the weighted variance
    contrast: np.ndarray  # (N,) weighted standard deviation of the window, gray units
    snr: np.ndarray  # (N,) contrast over the pixel noise of the level used
    crossing: np.ndarray  # (N,) eigenvalue ratio of the fit's normal matrix over the
    #                       ratio two lines along the lattice directions would give
    valid: np.ndarray  # (N,) fraction of sample pairs inside the image
    ok: np.ndarray  # (N,) the fit converged with enough data
    x: np.ndarray = None  # (N, 2) lattice coordinates of the refined corners


def _cell_px(J: np.ndarray) -> np.ndarray:
    """Smaller of the two lattice steps, px."""
    return np.minimum(np.linalg.norm(J[:, :, 0], axis=1), np.linalg.norm(J[:, :, 1], axis=1))


def _level_for(J: np.ndarray, target: float, pyr: _Pyramid) -> np.ndarray:
    """Pyramid level where the longer lattice step (level-0 px) spans target..2*target
    px, or a finer one if the shorter step would fall below 3 px there."""
    long_ = np.maximum(np.linalg.norm(J[:, :, 0], axis=1), np.linalg.norm(J[:, :, 1], axis=1))
    short = _cell_px(J)
    top = max(0, int(np.log2(max(min(pyr.shape(0)), 2) / 16.0)))
    with np.errstate(divide="ignore"):
        by_long = np.floor(np.log2(np.maximum(long_, 1e-9) / target))
        by_short = np.floor(np.log2(np.maximum(short, 1e-9) / 3.0))
    return np.clip(np.minimum(by_long, by_short), 0, top).astype(int)


def _map(H: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Images (N, K, 2) and Jacobians (N, K, 2, 2) of lattice points x (N, K, 2) under
    per-corner homographies H (N, 3, 3)."""
    h = np.einsum("nab,nkb->nka", H[:, :, :2], x) + H[:, None, :, 2]
    w = h[..., 2:3]
    pq = h[..., :2] / w
    J = (H[:, None, :2, :2] - pq[..., :, None] * H[:, None, 2:3, :2]) / w[..., None]
    return pq, J


def _refine(pyr: _Pyramid, H: np.ndarray, x0: np.ndarray, noise: float, *,
            target: float = 12.0, samples: int = 24, iterations: int = 4,
            level: int | None = None, max_radius_px: float = np.inf) -> _Refined:
    """Move each corner to the centre of symmetry of the floor pattern around it.

    The floor pattern is symmetric under a half turn about each lattice corner x: the
    image at H(x + delta) equals the image at H(x - delta). Pairs of such points over a
    window of the lattice, mapped by the homography of the lattice, give residuals whose
    least-squares zero is the corner (Gauss-Newton in lattice coordinates).

    Parameters
    ----------
    H : (N, 3, 3) or (3, 3) array
        Lattice (i, j) to level-0 pixels, per corner or shared.
    x0 : (N, 2) array, lattice units
        Starting positions.
    noise : float
        Pixel noise of level 0, gray units.
    target : float
        Longer lattice step, level px, at the pyramid level used (target..2*target).
    samples : int
        Sample points per side of the window (even); with the default target they are
        0.4 to 0.8 px apart, dense enough for a sharp edge.
    level : int, optional
        Pyramid level to use for all corners, instead of one chosen by `target`.
    max_radius_px : float
        The window spans at most this (level-0 px) from the corner along either
        lattice direction.

    Notes
    -----
    The residual of a pair is ``I(H(x + d)) - I(H(x - d)) - beta[quadrant] - 2 gamma.d``:
    the two offsets beta absorb a difference in brightness between opposite cells
    (tiles of two shades), gamma a linear gradient of the lighting. The pairs follow the
    homography, not a point reflection in the image: under perspective a grout line of
    constant width narrows with distance, and only the projective pairing keeps it
    symmetric. Gauss-Newton solves for x, beta and gamma together; the covariance of x
    is the 2 x 2 block of the inverse normal matrix (the nuisance parameters
    marginalized), scaled by the residual variance, in sandwich form for the window's
    weights, and mapped to pixels by the Jacobian of H.
    """
    n = len(x0)
    out = _Refined(np.full((n, 2), np.nan), np.full((n, 2, 2), np.nan), np.full(n, np.inf),
                   np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n, bool))
    out.x = np.array(x0, float)
    if n == 0:
        return out
    H = np.broadcast_to(np.asarray(H, float), (n, 3, 3))
    x = np.array(x0, float)
    pq0, J0 = _map(H, x[:, None, :])
    pq0, J0 = pq0[:, 0], J0[:, 0]
    levels = _level_for(J0, target, pyr) if level is None else np.full(n, level)
    long_ = np.maximum(np.linalg.norm(J0[:, :, 0], axis=1), np.linalg.norm(J0[:, :, 1], axis=1))
    shrink = np.minimum(1.0, max_radius_px / (_WINDOW_CELLS * long_))
    u = (np.arange(samples) + 0.5) / samples * 2 * _WINDOW_CELLS - _WINDOW_CELLS
    du, dv = np.meshgrid(u, u, indexing="ij")
    half = du > 0  # one of each symmetric pair
    delta = np.column_stack([du[half], dv[half]])  # (K, 2) cells
    K = len(delta)
    weight = np.exp(-0.5 * (delta**2).sum(axis=1) / _WEIGHT_CELLS**2)
    quadrant = (delta[:, 0] * delta[:, 1] > 0).astype(float)
    di = J0[:, :, 0] / np.linalg.norm(J0[:, :, 0], axis=1, keepdims=True)
    dj = J0[:, :, 1] / np.linalg.norm(J0[:, :, 1], axis=1, keepdims=True)
    cos = np.abs((di * dj).sum(axis=1))
    expected_ratio = (1.0 - cos) / (1.0 + cos)
    for l in np.unique(levels):
        idx = np.flatnonzero(levels == l)
        m = len(idx)
        S = pyr.sampler(int(l))
        hgt, wid = S.shape[:2]
        scale = 2.0**-l
        Hl = H[idx].copy()
        Hl[:, :2, :] *= scale
        xl = x[idx]
        dl = delta[None, :, :] * shrink[idx, None, None]  # (m, K, 2) cells
        rows = np.empty((m, K, 6))
        rows[..., 2] = -quadrant
        rows[..., 3] = quadrant - 1.0
        rows[..., 4:] = -2.0 * delta
        theta = np.zeros((m, 6))
        for it in range(iterations + 1):
            plus, Jp = _map(Hl, xl[:, None, :] + dl)
            minus, Jm = _map(Hl, xl[:, None, :] - dl)
            inside = (
                (plus[..., 0] >= 0) & (plus[..., 0] <= wid - 1) & (plus[..., 1] >= 0)
                & (plus[..., 1] <= hgt - 1) & (minus[..., 0] >= 0) & (minus[..., 0] <= wid - 1)
                & (minus[..., 1] >= 0) & (minus[..., 1] <= hgt - 1)
            )
            sp, sm = _sample(S, plus), _sample(S, minus)
            # d r / d x: image gradients pulled back through the homography.
            rows[..., :2] = (np.einsum("nka,nkab->nkb", sp[..., 1:], Jp)
                             - np.einsum("nka,nkab->nkb", sm[..., 1:], Jm))
            e = sp[..., 0] - sm[..., 0] + (rows[..., 2:] * theta[:, None, 2:]).sum(axis=2)
            w = weight[None, :] * inside
            Rw = rows * w[..., None]
            A = np.matmul(Rw.transpose(0, 2, 1), rows)  # (m, 6, 6)
            A += np.eye(6) * (1e-9 * np.trace(A, axis1=1, axis2=2)[:, None, None] + 1e-30)
            Ainv = np.linalg.inv(A)
            if it == iterations:
                break
            step = -np.einsum("nab,nb->na", Ainv, np.einsum("nka,nk->na", Rw, e))
            # Half turns about the corner also map cell centres and edge midpoints onto
            # themselves; a step longer than a tenth of a cell would head there.
            norm = np.linalg.norm(step[:, :2], axis=1)
            step[:, :2] *= np.minimum(1.0, 0.1 / np.maximum(norm, 1e-12))[:, None]
            xl = xl + step[:, :2]
            theta[:, 2:] += step[:, 2:]
        wsum = w.sum(axis=1)
        values = np.concatenate([sp[..., 0], sm[..., 0]], axis=1)
        w2 = np.concatenate([w, w], axis=1)
        mean = (w2 * values).sum(axis=1) / np.maximum(w2.sum(axis=1), 1e-12)
        var = (w2 * (values - mean[:, None]) ** 2).sum(axis=1) / np.maximum(w2.sum(axis=1), 1e-12)
        rss = (w * e**2).sum(axis=1)
        # Residual variance per pair, then the sandwich covariance of the weighted fit.
        k_eff = wsum**2 / np.maximum((w**2).sum(axis=1), 1e-30)
        s2 = rss / np.maximum(wsum, 1e-30) * k_eff / np.maximum(k_eff - 6.0, 1.0)
        B = np.matmul((rows * (w**2)[..., None]).transpose(0, 2, 1), rows)
        cov_x = s2[:, None, None] * np.matmul(np.matmul(Ainv, B), Ainv)[:, :2, :2]
        pq, Jc = _map(Hl, xl[:, None, :])
        pq, Jc = pq[:, 0], Jc[:, 0]
        cov = np.matmul(np.matmul(Jc, cov_x), Jc.transpose(0, 2, 1))
        # Information about the position alone (in pixels): the inverse of its covariance
        # block, without the residual scale.
        info = np.linalg.inv(np.matmul(np.matmul(Jc, Ainv[:, :2, :2]), Jc.transpose(0, 2, 1))
                             + 1e-30 * np.eye(2))
        tr = info[:, 0, 0] + info[:, 1, 1]
        det = info[:, 0, 0] * info[:, 1, 1] - info[:, 0, 1] * info[:, 1, 0]
        disc = np.sqrt(np.maximum(tr**2 / 4 - det, 0.0))
        ratio = (tr / 2 - disc) / np.maximum(tr / 2 + disc, 1e-30)
        out.x[idx] = xl
        out.pq[idx] = pq / scale
        out.cov[idx] = cov / scale**2
        out.asymmetry[idx] = rss / np.maximum(wsum * 2.0 * var, 1e-30)
        out.contrast[idx] = np.sqrt(var)
        out.snr[idx] = np.sqrt(var) / max(_level_noise(noise, int(l)), 1e-6)
        out.crossing[idx] = ratio / np.maximum(expected_ratio[idx], 1e-3)
        out.valid[idx] = inside.mean(axis=1)
        out.ok[idx] = np.isfinite(xl).all(axis=1) & (det > 0) & np.isfinite(cov).all(axis=(1, 2))
    return out


def _refine_fine(pyr: _Pyramid, H: np.ndarray, x0: np.ndarray, noise: float, *,
                 final_level: int = 0, max_radius_px: float = 16.0, samples: int = 32,
                 iterations: int = 3) -> _Refined:
    """Coarse to fine: refine at the level suited to the cell size, then at every finer
    level down to `final_level` with a window of at most `max_radius_px`.

    Thin lines (grout) carry their position in a pixel or two; the coarse levels bring
    each corner within that reach, the fine ones use it.
    """
    n = len(x0)
    H = np.broadcast_to(np.asarray(H, float), (n, 3, 3))
    ref = _refine(pyr, H, x0, noise, iterations=iterations)
    _, J = _map(H, np.asarray(x0, float)[:, None, :])
    start = _level_for(J[:, 0], 12.0, pyr)
    for l in range(int(start.max()) - 1, final_level - 1, -1):
        idx = np.flatnonzero(start > l)
        if len(idx) == 0:
            continue
        sub = _refine(pyr, H[idx], ref.x[idx], noise, iterations=iterations, level=l,
                      samples=samples, max_radius_px=max_radius_px)
        for name in ("pq", "cov", "asymmetry", "contrast", "snr", "crossing", "valid", "ok", "x"):
            getattr(ref, name)[idx] = getattr(sub, name)
    return ref


_PATCH = 10  # rectified patches are _PATCH x _PATCH samples over one cell


def _patches(pyr: _Pyramid, pq0: np.ndarray, J0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rectified patches of the image over one cell centred on each corner.

    Returns the patches (N, m*m), each normalized to zero mean and unit norm over its
    valid samples, and the mask of samples inside the image (N, m*m).
    """
    m = _PATCH
    n = len(pq0)
    out = np.zeros((n, m * m))
    mask = np.zeros((n, m * m), bool)
    if n == 0:
        return out, mask
    levels = _level_for(J0, float(m), pyr)
    u = (np.arange(m) + 0.5) / m - 0.5
    du, dv = np.meshgrid(u, u, indexing="ij")
    delta = np.column_stack([du.ravel(), dv.ravel()])
    for l in np.unique(levels):
        idx = np.flatnonzero(levels == l)
        F = pyr.level(int(l))
        hgt, wid = F.shape
        scale = 2.0**-l
        pts = pq0[idx, None, :] * scale + np.einsum("nab,kb->nka", J0[idx] * scale, delta)
        out[idx] = _sample(F, pts)[..., 0]
        mask[idx] = (pts[..., 0] >= 0) & (pts[..., 0] <= wid - 1) & (pts[..., 1] >= 0) & (pts[..., 1] <= hgt - 1)
    cnt = np.maximum(mask.sum(axis=1, keepdims=True), 1)
    out = np.where(mask, out - (out * mask).sum(axis=1, keepdims=True) / cnt, 0.0)
    out /= np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)
    return out, mask


def _correlate(patches: np.ndarray, mask: np.ndarray, templates: np.ndarray) -> np.ndarray:
    """Correlation of each patch with its template (N, m*m) over the patch's valid samples."""
    T = np.where(mask, templates, 0.0)
    cnt = np.maximum(mask.sum(axis=1, keepdims=True), 1)
    T = np.where(mask, T - T.sum(axis=1, keepdims=True) / cnt, 0.0)
    T /= np.maximum(np.linalg.norm(T, axis=1, keepdims=True), 1e-12)
    return (patches * T).sum(axis=1)


# -- tests of a corner ---------------------------------------------------------------


@dataclass(frozen=True)
class _Settings:
    # Growth stops where the smaller lattice step is below this (level-0 px): the
    # symmetric window is then under 4 px wide and the image no longer resolves it.
    min_cell_px: float = 4.0
    # A corner's window must be this point-symmetric: sum r^2 / (2 sum var) (0 perfect,
    # 1 for unrelated halves).
    max_asymmetry: float = 0.35
    # Its structure must be two crossing lines, not one: the eigenvalue ratio of the
    # symmetric fit, relative to that of two lines along the lattice directions.
    min_crossing: float = 0.2
    # Its contrast over the pixel noise.
    min_snr: float = 4.0
    # Its contrast, relative to the median of the corners found so far.
    min_contrast_ratio: float = 0.2
    # Correlation of its rectified patch with the template learned from the lattice.
    min_correlation: float = 0.5
    # How far refinement may move a predicted corner, in cells.
    max_shift_cells: float = 0.25
    # Smallest fraction of the window's sample pairs inside the image.
    min_valid: float = 0.25


class _Templates:
    """Mean rectified patch of the accepted corners, one per lattice parity (i + j)."""

    def __init__(self):
        self.sums = np.zeros((2, _PATCH * _PATCH))

    def add(self, patches: np.ndarray, parity: np.ndarray) -> None:
        for k in (0, 1):
            self.sums[k] += patches[parity == k].sum(axis=0)

    def get(self, parity: np.ndarray) -> np.ndarray:
        T = self.sums / np.maximum(np.linalg.norm(self.sums, axis=1, keepdims=True), 1e-12)
        return T[parity]


def _local_tests(ref: _Refined, start: np.ndarray, J: np.ndarray, settings: _Settings) -> np.ndarray:
    shift = np.linalg.norm(ref.pq - start, axis=1) / _cell_px(J)
    return (
        ref.ok
        & (ref.valid >= settings.min_valid)
        & (ref.asymmetry <= settings.max_asymmetry)
        & (ref.crossing >= settings.min_crossing)
        & (ref.snr >= settings.min_snr)
        & (shift <= settings.max_shift_cells)
    )


# -- seeds ---------------------------------------------------------------------------

_NEIGHBOURS_3x3 = np.array([(m, n) for m in (-1, 0, 1) for n in (-1, 0, 1) if (m, n) != (0, 0)])
_SEED_IJ = np.vstack([[0, 0], _NEIGHBOURS_3x3])
_DEBUG = False


def _seed_at(pyr, noise, cand, trees, c, settings, k: int = 8):
    """A verified 3 x 3 patch of lattice around candidate `c`, or None.

    Every pair of vectors to two of the k nearest candidates of the same level and kind
    is a hypothesis for the two lattice steps; the hypotheses that predict other
    candidates are refined in the image, and the smallest cell whose nine corners all
    pass the local tests and look alike wins.
    """
    tree, sel = trees[(cand.level[c], cand.kind[c])]
    if len(sel) < 5:
        return None
    _, nb = tree.query(cand.pq[c], k=min(k + 1, len(sel)))
    vec = cand.pq[sel[nb[1:]]] - cand.pq[c]
    length = np.linalg.norm(vec, axis=1)
    keep = length >= 6.0 * 2.0 ** cand.level[c]
    vec, length = vec[keep], length[keep]
    x, y = np.triu_indices(len(vec), 1)
    a, b = vec[x], vec[y]
    cross = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    short, long_ = np.minimum(length[x], length[y]), np.maximum(length[x], length[y])
    good = (np.abs(cross) >= 0.35 * length[x] * length[y]) & (long_ <= 2.5 * short)
    a, b, short, cross = a[good], b[good], short[good], cross[good]
    if len(a) == 0:
        return None
    pts = cand.pq[c] + _SEED_IJ[None, :, :1] * a[:, None, :] + _SEED_IJ[None, :, 1:] * b[:, None, :]
    d, _ = tree.query(pts[:, 1:].reshape(-1, 2))
    votes = (d.reshape(len(a), 8) < 0.25 * short[:, None]).sum(axis=1)
    hyp = np.flatnonzero(votes >= 3)
    if len(hyp) == 0:
        return None
    hyp = hyp[np.lexsort((np.abs(cross[hyp]), -votes[hyp]))][:12]
    J = np.stack([a[hyp], b[hyp]], axis=-1)  # (P, 2, 2)
    Jr = np.repeat(J, 9, axis=0)
    start = pts[hyp].reshape(-1, 2)
    ref = _refine(pyr, start, Jr, noise)
    ok = _local_tests(ref, start, Jr, settings).reshape(len(hyp), 9)
    if _DEBUG:
        print("seed", c, cand.level[c], cand.kind[c], ok.sum(axis=1))
    for h in np.flatnonzero(ok.all(axis=1))[np.argsort(np.abs(cross[hyp][ok.all(axis=1)]))]:
        pq = ref.pq.reshape(len(hyp), 9, 2)[h]
        H = _fit_homography(_SEED_IJ, pq)
        Jh = _jacobian(H, _SEED_IJ)
        if np.linalg.norm(_apply(H, _SEED_IJ) - pq, axis=1).max() > 0.08 * _cell_px(Jh).min():
            continue
        patches, mask = _patches(pyr, pq, Jh)
        templates = _Templates()
        parity = _SEED_IJ.sum(axis=1) % 2
        templates.add(patches, parity)
        corr = _correlate(patches, mask, templates.get(parity))
        if _DEBUG:
            print("  corr", np.round(corr, 2))
        if corr.min() < settings.min_correlation:
            continue
        return _SEED_IJ.copy(), pq, templates
    return None


# -- the lattice ---------------------------------------------------------------------

_UNSEEN, _ACCEPTED, _REJECTED, _OUT = 0, 1, 2, 3


class _Grid:
    """Dense storage of lattice nodes (i, j), growing as needed."""

    def __init__(self, radius: int = 32):
        self.offset = np.array([radius, radius])
        size = 2 * radius + 1
        self.state = np.zeros((size, size), np.int8)
        self.pq = np.full((size, size, 2), np.nan)

    def ensure(self, ij: np.ndarray) -> None:
        while True:
            lo = (ij + self.offset).min(axis=0)
            hi = (ij + self.offset).max(axis=0)
            size = np.array(self.state.shape)
            if (lo >= 3).all() and (hi < size - 3).all():
                return
            grow = int(max(size.max() // 2, 16))
            state = np.zeros(tuple(size + 2 * grow), np.int8)
            pq = np.full(tuple(size + 2 * grow) + (2,), np.nan)
            state[grow:grow + size[0], grow:grow + size[1]] = self.state
            pq[grow:grow + size[0], grow:grow + size[1]] = self.pq
            self.state, self.pq, self.offset = state, pq, self.offset + grow

    def set(self, ij: np.ndarray, state: int, pq: np.ndarray | None = None) -> None:
        if len(ij) == 0:
            return
        self.ensure(ij)
        k = ij + self.offset
        self.state[k[:, 0], k[:, 1]] = state
        if pq is not None:
            self.pq[k[:, 0], k[:, 1]] = pq

    def get(self, ij: np.ndarray) -> np.ndarray:
        """State of nodes (N, 2); nodes outside the storage are unseen."""
        k = ij + self.offset
        inside = (k >= 0).all(axis=1) & (k < np.array(self.state.shape)).all(axis=1)
        out = np.full(len(ij), _UNSEEN, np.int8)
        out[inside] = self.state[k[inside, 0], k[inside, 1]]
        return out

    def accepted(self) -> tuple[np.ndarray, np.ndarray]:
        k = np.argwhere(self.state == _ACCEPTED)
        return k - self.offset, self.pq[k[:, 0], k[:, 1]]

    def frontier(self) -> np.ndarray:
        import cv2

        acc = (self.state == _ACCEPTED).astype(np.uint8)
        near = cv2.dilate(acc, np.ones((3, 3), np.uint8)).astype(bool)
        return np.argwhere(near & (self.state == _UNSEEN)) - self.offset

    def correction(self, H: np.ndarray, ij: np.ndarray) -> np.ndarray:
        """Mean residual pq - H(ij) of the accepted nodes in the 5 x 5 around each node."""
        import cv2

        acc = self.state == _ACCEPTED
        k = np.argwhere(acc)
        res = np.zeros(self.pq.shape, np.float32)
        res[acc] = self.pq[acc] - _apply(H, k - self.offset)
        cnt = cv2.boxFilter(acc.astype(np.float32), -1, (5, 5), normalize=False,
                            borderType=cv2.BORDER_CONSTANT)
        s = cv2.boxFilter(res, -1, (5, 5), normalize=False, borderType=cv2.BORDER_CONSTANT)
        q = ij + self.offset
        c = cnt[q[:, 0], q[:, 1]]
        return s[q[:, 0], q[:, 1]] / np.maximum(c, 1.0)[:, None]


def _subsample(n: int, limit: int = 200) -> np.ndarray:
    return np.arange(n) if n <= limit else np.linspace(0, n - 1, limit).round().astype(int)


def _fit_lattice(ij: np.ndarray, pq: np.ndarray) -> np.ndarray:
    sub = _subsample(len(ij))
    return _fit_homography(ij[sub], pq[sub])


def _grow(pyr, noise, shape, ij, pq, templates, settings, max_rounds: int = 100_000):
    grid = _Grid()
    grid.set(ij, _ACCEPTED, pq)
    height, width = shape[:2]
    contrasts = list(_refine(pyr, pq, _jacobian(_fit_lattice(ij, pq), ij), noise).contrast)
    rounds = 0
    while rounds < max_rounds:
        rounds += 1
        acc_ij, acc_pq = grid.accepted()
        H = _fit_lattice(acc_ij, acc_pq)
        front = grid.frontier()
        if len(front) == 0:
            break
        sign = np.sign(np.median(acc_ij @ H[2, :2] + H[2, 2]))
        infront = sign * (front @ H[2, :2] + H[2, 2]) > 0
        pred = _apply(H, front) + grid.correction(H, front)
        J = _jacobian(H, front)
        inside = (
            infront & np.isfinite(pred).all(axis=1)
            & (pred[:, 0] >= -0.5) & (pred[:, 0] <= width - 0.5)
            & (pred[:, 1] >= -0.5) & (pred[:, 1] <= height - 0.5)
            & (_cell_px(J) >= settings.min_cell_px)
        )
        grid.set(front[~inside], _OUT)
        front, pred, J = front[inside], pred[inside], J[inside]
        if len(front) == 0:
            continue
        ref = _refine(pyr, pred, J, noise)
        ok = _local_tests(ref, pred, J, settings)
        ok &= ref.contrast >= settings.min_contrast_ratio * float(np.median(contrasts))
        patches, mask = _patches(pyr, ref.pq, J)
        parity = front.sum(axis=1) % 2
        corr = _correlate(patches, mask, templates.get(parity))
        ok &= corr >= settings.min_correlation
        grid.set(front[ok], _ACCEPTED, ref.pq[ok])
        grid.set(front[~ok], _REJECTED)
        templates.add(patches[ok], parity[ok])
        contrasts.extend(ref.contrast[ok][:100])
    return grid, rounds


def _find_lattice(gray, settings, diagnostics):
    from scipy.spatial import cKDTree

    noise = _noise_sigma(gray)
    pyr = _Pyramid(gray)
    first = max(0, int(np.ceil(np.log2(max(gray.shape) / 1024.0))))
    t = time.perf_counter()
    cand = _candidates(pyr, noise, first, first + 3, per_level=300)
    diagnostics["candidates"] = int(len(cand.pq))
    diagnostics["time_candidates_s"] = time.perf_counter() - t
    trees = {}
    for key in set(zip(cand.level.tolist(), cand.kind.tolist())):
        sel = np.flatnonzero((cand.level == key[0]) & (cand.kind == key[1]))
        trees[key] = (cKDTree(cand.pq[sel]), sel)
    order = np.lexsort((cand.level, cand.rank))
    order = order[cand.rank[order] < 40]
    best = None
    tried = grown = 0
    t = time.perf_counter()
    for c in order:
        if best is not None:
            u = np.round(_apply(np.linalg.inv(best[2]), cand.pq[c][None])).astype(int)
            if best[0].get(u)[0] != _UNSEEN:
                continue
        tried += 1
        seed = _seed_at(pyr, noise, cand, trees, c, settings)
        if seed is None:
            if tried >= 60:
                break
            continue
        grid, rounds = _grow(pyr, noise, gray.shape, *seed, settings)
        grown += 1
        ij, pq = grid.accepted()
        if best is None or len(ij) > len(best[1]):
            best = (grid, ij, _fit_lattice(ij, pq), pq, rounds)
        if grown >= 3 or tried >= 60:
            break
    diagnostics["seeds_tried"] = tried
    diagnostics["lattices_grown"] = grown
    diagnostics["time_growth_s"] = time.perf_counter() - t
    return pyr, noise, best
