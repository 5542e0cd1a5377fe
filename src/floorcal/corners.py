"""Floor-grid corners in one photo: ``detect_grid(image) -> GridCorners``.

The floor is a plane and its pattern a square lattice, so the whole grid is one
projective map of the lattice; floorcal finds it in four steps (docs/detection.md says
why these, what else was tried, and what was measured):

1. **Candidates.** Saddles of the gray image (a checkerboard's X-corners) and of its
   orientation field (the double angle of the gradients: grout lines, edges and a
   parquet's grain all change direction at a lattice corner), as local maxima of
   ``-det`` of the Hessian on a small image pyramid.
2. **Seed.** Around a candidate, the two line directions (from the gradients around
   it); along each line, in both directions, the nearest candidate corner of the same
   two lines is refined as a corner; a homography through the five points predicts the
   diagonal corners; the 3 x 3 patch is kept if its corners pass the local tests below,
   look alike, and have the pattern on their lattice lines rather than half a cell away.
3. **Growth.** A homography fitted to the lattice found so far, corrected by the
   residuals of the nearest corners, predicts the next ring of lattice nodes; each is
   refined from there and accepted only if it is a centre of symmetry, of two crossing
   lines, with contrast above the noise, near its prediction, and like the corners
   already found. Growth stops at the frame's edges, behind occluders and where the
   grid lines come closer than 3 px.
4. **Refinement.** A lattice corner is a centre of symmetry of the floor pattern: the
   pattern at x + d equals the pattern at x - d. Pairs of points placed so about the
   corner and mapped by the lattice's homography give residuals (less two brightness
   offsets between opposite cells and a linear lighting gradient) whose Gauss-Newton
   zero is the corner, coarse to fine on the image pyramid, with robust weights; their
   spread gives each corner its 2 x 2 covariance. Tiles and checkerboards are refined on
   the gray image, high-passed; parquet on its grain orientation in the lattice frame.

Pixels follow OpenCV: integer coordinates are pixel centres, p to the right, q down.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field, replace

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

    def __init__(self, gray: np.ndarray, noise: float):
        self.levels = [gray]
        self.noise = noise

    def level(self, l: int) -> np.ndarray:
        import cv2

        while len(self.levels) <= l:
            self.levels.append(cv2.pyrDown(self.levels[-1]))
        return self.levels[l]

    def shape(self, l: int) -> tuple[int, int]:
        return self.level(l).shape[:2]

    def level_noise(self, l: int) -> float:
        """Pixel noise at level l: pyrDown's 5 x 5 kernel passes 70/256 of white noise."""
        return self.noise * (70.0 / 256.0) ** l


# The gray feature is high-passed: a Gaussian of this width (level px) is subtracted,
# which removes lighting, highlights and the tone of whole tiles, not lines and edges.
_HIGHPASS_PX = 3.0
# The orientation feature: gradients of the gray smoothed by _GRAD_PX, the structure
# tensor averaged over _RHO_PX (level px).
_GRAD_PX = 1.0
_RHO_PX = 2.5
# The gradient energy of white noise of unit variance after that smoothing (measured:
# 0.041); regions with less than _ENERGY_FLOOR times this get no orientation.
_NOISE_GRADIENT_ENERGY = 0.041
_ENERGY_FLOOR = 4.0
# Standard deviation of the orientation field of white noise at the estimated level.
_ORIENTATION_NOISE = 0.036


def _structure_tensor(F: np.ndarray, noise: float, rho: float = _RHO_PX):
    """The structure tensor (jpp, jpq, jqq) of the gradient directions of F.

    The gradients (of F smoothed by _GRAD_PX) are scaled to unit length where they stand
    well above the noise (weight |g|^2 / (|g|^2 + tau^2), tau a few times the noise's
    gradient): every textured region then weighs the same, whatever its contrast, and
    the border between two grain directions lies where their areas balance, on the
    true block edge.
    """
    import cv2

    G = cv2.GaussianBlur(F, (0, 0), _GRAD_PX)
    gp = cv2.Sobel(G, cv2.CV_32F, 1, 0, ksize=3, scale=0.125)
    gq = cv2.Sobel(G, cv2.CV_32F, 0, 1, ksize=3, scale=0.125)
    g2 = gp * gp + gq * gq
    tau2 = np.float32(_ENERGY_FLOOR * _NOISE_GRADIENT_ENERGY * noise**2 + 1e-12)
    scale = 1.0 / (g2 + tau2)
    return (cv2.GaussianBlur(gp * gp * scale, (0, 0), rho), cv2.GaussianBlur(gp * gq * scale, (0, 0), rho),
            cv2.GaussianBlur(gq * gq * scale, (0, 0), rho))


def _orientation_field(F: np.ndarray, noise: float, rho: float = _RHO_PX) -> tuple[np.ndarray, np.ndarray]:
    """The double-angle orientation field (o1, o2) = (j_pp - j_qq, 2 j_pq) of the unit
    gradients: coherence times (cos 2t, sin 2t), times the textured fraction."""
    jpp, jpq, jqq = _structure_tensor(F, noise, rho)
    return jpp - jqq, 2.0 * jpq


def _lattice_orientation(F: np.ndarray, noise: float, H: np.ndarray, scale: float) -> np.ndarray:
    """Orientation in the lattice frame: (T_ii - T_jj) / (T_ii + T_jj + floor), where T is
    the structure tensor of the gradient with respect to lattice coordinates (i, j).

    A parquet block whose grain runs along i gives +coherence, one along j -coherence,
    whatever the perspective: the field is a checkerboard symmetric about each corner.
    `H` maps the lattice to level-0 px; F is at a level whose px are `scale` level-0 px.
    """
    jpp, jpq, jqq = _structure_tensor(F, noise)
    hgt, wid = F.shape
    q, p = np.mgrid[0:hgt, 0:wid].astype(np.float32)
    p *= scale
    q *= scale
    Hi = np.linalg.inv(H)
    w = Hi[2, 0] * p + Hi[2, 1] * q + Hi[2, 2]
    x = (Hi[0, 0] * p + Hi[0, 1] * q + Hi[0, 2]) / w
    y = (Hi[1, 0] * p + Hi[1, 1] * q + Hi[1, 2]) / w
    d = H[2, 0] * x + H[2, 1] * y + H[2, 2]
    pp, qq = (H[0, 0] * x + H[0, 1] * y + H[0, 2]) / d, (H[1, 0] * x + H[1, 1] * y + H[1, 2]) / d
    # d(p, q)/d(i, j) in level px: the gradient with respect to i is J[:, 0] . grad.
    a, b = (H[0, 0] - pp * H[2, 0]) / d / scale, (H[0, 1] - pp * H[2, 1]) / d / scale
    c, e = (H[1, 0] - qq * H[2, 0]) / d / scale, (H[1, 1] - qq * H[2, 1]) / d / scale
    t_ii = a * a * jpp + 2 * a * c * jpq + c * c * jqq
    t_jj = b * b * jpp + 2 * b * e * jpq + e * e * jqq
    # The trace of the unit-gradient tensor is the fraction of textured pixels (<= 1):
    # normalizing by a constant keeps the field linear in the areas of the two grains.
    return ((t_ii - t_jj) / (t_ii + t_jj + 1e-30) * (jpp + jqq)).astype(np.float32)


class _Feature:
    """What refinement and patches look at, level by level: the high-passed gray image
    ("gray": edges and grout lines) or the orientation field ("orientation": the grain
    direction of parquet, where a block's edge may not show).

    The orientation has two channels (the double angle in the image) until a lattice
    homography `H` is given; then it is one channel, the orientation in the lattice frame.
    """

    def __init__(self, pyr: _Pyramid, kind: str, H: np.ndarray | None = None, base: int = 0):
        self.pyr, self.kind, self.H, self.base = pyr, kind, H, base
        self.channels = 2 if (kind == "orientation" and H is None) else 1
        self._images: dict[int, np.ndarray] = {}
        self._samplers: dict[int, np.ndarray] = {}

    def with_lattice(self, H: np.ndarray) -> _Feature:
        """The same feature, in the frame of lattice H where that matters."""
        if self.kind == "gray":
            return self
        return _Feature(self.pyr, self.kind, H, self.base)

    def image(self, l: int) -> np.ndarray:
        """(H, W, C) float32."""
        import cv2

        if l not in self._images:
            if self.kind == "gray":
                F = self.pyr.level(l)
                out = (F - cv2.GaussianBlur(F, (0, 0), _HIGHPASS_PX))[:, :, None]
            elif l > self.base:
                # The orientation of the grain is measured where the grain shows, then
                # averaged down the pyramid: coarse levels see blocks, not grain.
                finer = self.image(l - 1)
                out = np.dstack([cv2.pyrDown(finer[:, :, c]) for c in range(self.channels)])
                out = out.reshape(out.shape[0], out.shape[1], self.channels)
            else:
                F = self.pyr.level(l)
                if self.H is None:
                    out = np.dstack(_orientation_field(F, self.pyr.level_noise(l)))
                else:
                    out = _lattice_orientation(F, self.pyr.level_noise(l), self.H, 2.0**l)[:, :, None]
            self._images[l] = np.ascontiguousarray(out)
        return self._images[l]

    def sampler(self, l: int) -> np.ndarray:
        """(H, W, 3C) float32: the C channels, their p derivatives, their q derivatives."""
        import cv2

        if l not in self._samplers:
            F = self.image(l)
            # Scharr's derivative: nearly free of the orientation bias that central
            # differences show on sharp edges (the line directions of seeds use it).
            gp = [cv2.Scharr(F[:, :, c], cv2.CV_32F, 1, 0, scale=1.0 / 32.0) for c in range(self.channels)]
            gq = [cv2.Scharr(F[:, :, c], cv2.CV_32F, 0, 1, scale=1.0 / 32.0) for c in range(self.channels)]
            self._samplers[l] = cv2.merge([F[:, :, c] for c in range(self.channels)] + gp + gq)
        return self._samplers[l]

    def noise(self, l: int) -> float:
        """Noise of the feature at level l: gray units, or for the orientation the
        standard deviation of the field over pixel noise alone (measured: 0.036)."""
        if self.kind == "gray":
            return self.pyr.level_noise(l)
        return _ORIENTATION_NOISE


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


# Candidate kinds: 0, saddles of the gray image (checkerboards); 1, saddles of its
# orientation field (any grid whose lines change direction at the corners).


@dataclass
class _Candidates:
    pq: np.ndarray  # (N, 2) level-0 px
    level: np.ndarray  # (N,) pyramid level they were found at
    kind: np.ndarray  # (N,) 0: gray saddle, 1: orientation saddle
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


def _candidates(pyr: _Pyramid, first: int, last: int, per_level: int) -> _Candidates:
    """Local maxima of the two saddle responses at pyramid levels first..last: at most
    one per 300 level px^2 (a lattice cell is larger) and at least 5 % of the level's
    strongest response."""
    pqs, levels, kinds, ranks = [], [], [], []
    for l in range(first, last + 1):
        F = pyr.level(l)
        if min(F.shape) < 24:
            break
        count = int(min(per_level, F.size / 300.0))
        responses = (
            _saddle_response((F,), sigma=1.5),
            _saddle_response(_orientation_field(F, pyr.level_noise(l), rho=1.5), sigma=1.5),
        )
        for kind, R in enumerate(responses):
            pq, strength = _peaks(R, count)
            pq = pq[strength >= 0.05 * strength.max()] if len(pq) else pq
            pqs.append(pq * 2.0**l)
            levels.append(np.full(len(pq), l))
            kinds.append(np.full(len(pq), kind))
            ranks.append(np.arange(len(pq)))
    if not pqs:
        return _Candidates(np.zeros((0, 2)), np.zeros(0, int), np.zeros(0, int), np.zeros(0, int))
    return _Candidates(np.concatenate(pqs), np.concatenate(levels), np.concatenate(kinds),
                       np.concatenate(ranks))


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
    offsets: np.ndarray = None  # (N,) largest brightness offset between opposite
    #                             quadrants, over the window's standard deviation


def _cell_px(J: np.ndarray) -> np.ndarray:
    """Smaller of the two lattice steps, px."""
    return np.minimum(np.linalg.norm(J[:, :, 0], axis=1), np.linalg.norm(J[:, :, 1], axis=1))


def _line_spacing_px(J: np.ndarray) -> np.ndarray:
    """Distance between neighbouring grid lines near each corner, the smaller of the
    two families (px): the cell's area over its longer side."""
    area = np.abs(J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0])
    longest = np.maximum(np.linalg.norm(J[:, :, 0], axis=1), np.linalg.norm(J[:, :, 1], axis=1))
    return area / np.maximum(longest, 1e-12)


def _level_for(J: np.ndarray, target: float, pyr) -> np.ndarray:
    """Pyramid level where the shorter lattice step (level-0 px) spans target..2*target
    px (or level 0 if it is shorter)."""
    short = _cell_px(J)
    pyr = getattr(pyr, "pyr", pyr)
    top = max(0, int(np.log2(max(min(pyr.shape(0)), 2) / 16.0)))
    with np.errstate(divide="ignore"):
        level = np.floor(np.log2(np.maximum(short, 1e-9) / target))
    return np.clip(level, 0, top).astype(int)


def _map(H: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Images (N, K, 2) and Jacobians (N, K, 2, 2) of lattice points x (N, K, 2) under
    per-corner homographies H (N, 3, 3); the Jacobian's column b is d(pq)/d(x_b)."""
    h = H[:, None, :, :]
    u, v = x[..., 0], x[..., 1]
    w = h[..., 2, 0] * u + h[..., 2, 1] * v + h[..., 2, 2]
    p = (h[..., 0, 0] * u + h[..., 0, 1] * v + h[..., 0, 2]) / w
    q = (h[..., 1, 0] * u + h[..., 1, 1] * v + h[..., 1, 2]) / w
    J = np.empty(x.shape[:-1] + (2, 2))
    J[..., 0, 0] = (h[..., 0, 0] - p * h[..., 2, 0]) / w
    J[..., 0, 1] = (h[..., 0, 1] - p * h[..., 2, 1]) / w
    J[..., 1, 0] = (h[..., 1, 0] - q * h[..., 2, 0]) / w
    J[..., 1, 1] = (h[..., 1, 1] - q * h[..., 2, 1]) / w
    return np.stack([p, q], axis=-1), J


# Tukey's biweight constant (95 % efficiency for Gaussian residuals).
_TUKEY_C = 4.685


def _weighted_median(values: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Row-wise weighted median of (N, K) values."""
    order = np.argsort(values, axis=1)
    v = np.take_along_axis(values, order, axis=1)
    w = np.take_along_axis(weights, order, axis=1)
    c = np.cumsum(w, axis=1)
    half = 0.5 * c[:, -1:]
    k = np.minimum((c < half).sum(axis=1), values.shape[1] - 1)
    return v[np.arange(len(v)), k]


def _inverse(A: np.ndarray) -> np.ndarray:
    """Inverses of a stack of matrices; the pseudo-inverse for the singular ones."""
    try:
        return np.linalg.inv(A)
    except np.linalg.LinAlgError:
        return np.linalg.pinv(A)


def _refine(feat: _Feature, H: np.ndarray, x0: np.ndarray, *,
            target: float = 12.0, samples: int = 24, iterations: int = 4,
            level: int | None = None, max_radius_px: float = np.inf) -> _Refined:
    """Move each corner to the centre of symmetry of the floor pattern around it.

    The floor pattern is symmetric under a half turn about each lattice corner x: the
    image at H(x + delta) equals the image at H(x - delta). Pairs of such points over a
    window of the lattice, mapped by the homography of the lattice, give residuals whose
    least-squares zero is the corner (Gauss-Newton in lattice coordinates).

    Parameters
    ----------
    feat : _Feature
        The image feature to make symmetric (its channels are projected, per corner, on
        their principal direction over the window).
    H : (N, 3, 3) or (3, 3) array
        Lattice (i, j) to level-0 pixels, per corner or shared.
    x0 : (N, 2) array, lattice units
        Starting positions.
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
    out.offsets = np.zeros(n)
    if n == 0:
        return out
    H = np.broadcast_to(np.asarray(H, float), (n, 3, 3))
    x = np.array(x0, float)
    pq0, J0 = _map(H, x[:, None, :])
    pq0, J0 = pq0[:, 0], J0[:, 0]
    levels = _level_for(J0, target, feat) if level is None else np.full(n, level)
    # The window spans +-_WINDOW_CELLS cells along each lattice direction, but at most
    # max_radius_px and at most twice the extent along the shorter step: the samples
    # then stay about as dense along both directions.
    steps = np.stack([np.linalg.norm(J0[:, :, 0], axis=1), np.linalg.norm(J0[:, :, 1], axis=1)], axis=1)
    reach = np.minimum(max_radius_px, 2.0 * steps.min(axis=1, keepdims=True) * _WINDOW_CELLS)
    shrink = np.minimum(1.0, reach / (_WINDOW_CELLS * steps))  # (n, 2)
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
        S = feat.sampler(int(l))
        C = feat.channels
        hgt, wid = S.shape[:2]
        project = None
        noise_l = feat.noise(int(l))
        scale = 2.0**-l
        Hl = H[idx].copy()
        Hl[:, :2, :] *= scale
        xl = x[idx]
        dl = delta[None, :, :] * shrink[idx, None, :]  # (m, K, 2) cells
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
            if C > 1:
                if project is None:
                    # The feature's principal direction over the window (the axis
                    # between the two kinds of parquet block, for the orientation).
                    v = np.concatenate([sp[..., :C], sm[..., :C]], axis=1)
                    v = v - v.mean(axis=1, keepdims=True)
                    cov = np.matmul(v.transpose(0, 2, 1), v)
                    project = np.linalg.eigh(cov)[1][:, :, -1]  # (m, C)
                pr = project[:, None, :]
                sp = np.stack([(sp[..., k * C:(k + 1) * C] * pr).sum(-1) for k in range(3)], axis=-1)
                sm = np.stack([(sm[..., k * C:(k + 1) * C] * pr).sum(-1) for k in range(3)], axis=-1)
            # d r / d x: image gradients pulled back through the homography.
            rows[..., 0] = (sp[..., 1] * Jp[..., 0, 0] + sp[..., 2] * Jp[..., 1, 0]
                            - sm[..., 1] * Jm[..., 0, 0] - sm[..., 2] * Jm[..., 1, 0])
            rows[..., 1] = (sp[..., 1] * Jp[..., 0, 1] + sp[..., 2] * Jp[..., 1, 1]
                            - sm[..., 1] * Jm[..., 0, 1] - sm[..., 2] * Jm[..., 1, 1])
            e = sp[..., 0] - sm[..., 0] + (rows[..., 2:] * theta[:, None, 2:]).sum(axis=2)
            w = weight[None, :] * inside
            if it > 0:
                # Tukey's biweight on the residuals, scaled by their robust spread and
                # the noise: pairs that reach a wall, a chair leg or a highlight lose
                # their weight instead of pulling the corner.
                spread = np.sqrt(_weighted_median(e**2, w) / 0.455 + (2.0 * noise_l) ** 2)
                u = e / (_TUKEY_C * spread[:, None])
                w = w * np.where(np.abs(u) < 1.0, (1.0 - u**2) ** 2, 0.0)
            Rw = rows * w[..., None]
            A = np.matmul(Rw.transpose(0, 2, 1), rows)  # (m, 6, 6)
            A += np.eye(6) * (1e-9 * np.trace(A, axis1=1, axis2=2)[:, None, None] + 1e-30)
            Ainv = _inverse(A)
            if it == iterations:
                break
            step = -np.matmul(Ainv, np.matmul(Rw.transpose(0, 2, 1), e[..., None]))[..., 0]
            step[inside.mean(axis=1) < 0.15] = 0.0  # too little of the window in the image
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
        info = _inverse(np.matmul(np.matmul(Jc, Ainv[:, :2, :2]), Jc.transpose(0, 2, 1))
                        + 1e-30 * np.eye(2))
        tr = info[:, 0, 0] + info[:, 1, 1]
        det = info[:, 0, 0] * info[:, 1, 1] - info[:, 0, 1] * info[:, 1, 0]
        disc = np.sqrt(np.maximum(tr**2 / 4 - det, 0.0))
        ratio = (tr / 2 - disc) / np.maximum(tr / 2 + disc, 1e-30)
        out.x[idx] = xl
        out.offsets[idx] = np.abs(theta[:, 2:4]).max(axis=1) / np.maximum(np.sqrt(var), 1e-12)
        out.pq[idx] = pq / scale
        out.cov[idx] = cov / scale**2
        out.asymmetry[idx] = rss / np.maximum(wsum * 2.0 * var, 1e-30)
        out.contrast[idx] = np.sqrt(var)
        out.snr[idx] = np.sqrt(var) / max(feat.noise(int(l)), 1e-6)
        out.crossing[idx] = ratio / np.maximum(expected_ratio[idx], 1e-3)
        out.valid[idx] = inside.mean(axis=1)
        out.ok[idx] = np.isfinite(xl).all(axis=1) & (det > 0) & np.isfinite(cov).all(axis=(1, 2))
    return out


def _refine_fine(feat: _Feature, H: np.ndarray, x0: np.ndarray, *, target: float = 12.0,
                 final_level: int = 0, radius: float = 8.0, samples: int = 24,
                 iterations: int = 3, uncertainty_px=None) -> _Refined:
    """Coarse to fine: refine at a coarse level, then at every finer level down to
    `final_level`, in windows of at most `radius` px of that level.

    The coarse level is where the cells span target..2*target px, or, given the
    uncertainty of the starting positions (level-0 px), the finest level where that
    uncertainty is about a pixel. Thin lines (grout) carry their position in a pixel
    or two, and texture and clutter weigh more in a larger window: the coarse level
    brings each corner within reach, the fine ones use the lines where they are sharp.
    """
    n = len(x0)
    H = np.broadcast_to(np.asarray(H, float), (n, 3, 3))
    _, J = _map(H, np.asarray(x0, float)[:, None, :])
    start = _level_for(J[:, 0], target, feat)
    if uncertainty_px is not None:
        u = np.broadcast_to(np.asarray(uncertainty_px, float), (n,))
        start = np.minimum(start, np.maximum(0, np.ceil(np.log2(np.maximum(u, 1e-9)))).astype(int))
    start = np.maximum(start, final_level)
    ref = _refine(feat, H, x0, iterations=iterations, samples=samples,
                  level=None if uncertainty_px is None else int(start.max()),
                  target=target, max_radius_px=np.inf if uncertainty_px is None else radius * 2.0 ** start.max())
    if uncertainty_px is not None:
        # Corners that start finer than the coarsest start are redone at their own level.
        for l in np.unique(start):
            idx = np.flatnonzero(start == l)
            if l == start.max() or len(idx) == 0:
                continue
            sub = _refine(feat, H[idx], np.asarray(x0, float)[idx], iterations=iterations, level=int(l),
                          samples=samples, max_radius_px=radius * 2.0**l)
            for name in ("pq", "cov", "asymmetry", "contrast", "snr", "crossing", "valid", "ok", "x", "offsets"):
                getattr(ref, name)[idx] = getattr(sub, name)
    for l in range(int(start.max()) - 1, final_level - 1, -1):
        idx = np.flatnonzero(start > l)
        if len(idx) == 0:
            continue
        sub = _refine(feat, H[idx], ref.x[idx], iterations=iterations, level=l,
                      samples=samples, max_radius_px=radius * 2.0**l)
        for name in ("pq", "cov", "asymmetry", "contrast", "snr", "crossing", "valid", "ok", "x", "offsets"):
            getattr(ref, name)[idx] = getattr(sub, name)
    return ref


_PATCH = 10  # rectified patches are _PATCH x _PATCH samples over one cell
# Patches are compared at this blur (Gaussian sigma, cells); a level px is taken to be
# blurred by _PIXEL_BLUR_PX already (the pixel box, the optics, the pyramid).
_PATCH_BLUR_CELLS = 0.12
_PATCH_U = (np.arange(_PATCH) + 0.5) / _PATCH - 0.5
# The samples within 0.3 cells of the corner (the patch is flattened as (u, v, channel)).
_PATCH_CENTRE = ((np.abs(_PATCH_U)[:, None] <= 0.3) & (np.abs(_PATCH_U)[None, :] <= 0.3)).ravel()
_PIXEL_BLUR_PX = 0.8


def _patches(feat: _Feature, H: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rectified patches of the feature over one cell centred on each corner.

    Parameters
    ----------
    H : (N, 3, 3) or (3, 3), lattice to level-0 px.
    x : (N, 2), lattice coordinates of the corners.

    Returns the patches (N, m*m*C), each normalized to zero mean (per channel) and unit
    norm over its valid samples, and the mask of samples inside the image.
    """
    m, C = _PATCH, feat.channels
    n = len(x)
    out = np.zeros((n, m * m, C))
    mask = np.zeros((n, m * m), bool)
    if n == 0:
        return out.reshape(n, -1), np.zeros((n, m * m * C), bool)
    H = np.broadcast_to(np.asarray(H, float), (n, 3, 3))
    _, J0 = _map(H, np.asarray(x, float)[:, None, :])
    levels = _level_for(J0[:, 0], float(m), feat)
    u = (np.arange(m) + 0.5) / m - 0.5
    du, dv = np.meshgrid(u, u, indexing="ij")
    delta = np.column_stack([du.ravel(), dv.ravel()])
    for l in np.unique(levels):
        idx = np.flatnonzero(levels == l)
        F = feat.image(int(l))
        hgt, wid = F.shape[:2]
        pts, _ = _map(H[idx], x[idx, None, :] + delta[None])
        pts = pts * 2.0**-l
        out[idx] = _sample(F, pts)
        mask[idx] = (pts[..., 0] >= 0) & (pts[..., 0] <= wid - 1) & (pts[..., 1] >= 0) & (pts[..., 1] <= hgt - 1)
    # Bring every patch to the same blur in cell units, _PATCH_BLUR_CELLS: a far corner,
    # seen a few px wide, is already that blurred; a near one is smoothed to match.
    step = np.array([_cell_px(J0[k:k + 1, 0])[0] * 2.0 ** -levels[k] for k in range(n)])
    have = _PIXEL_BLUR_PX / np.maximum(step, 1e-9)
    extra = np.sqrt(np.maximum(_PATCH_BLUR_CELLS**2 - have**2, 0.0)) * m  # patch samples
    grid_k = np.arange(m)
    G = np.exp(-0.5 * (grid_k[None, :, None] - grid_k[None, None, :]) ** 2
               / np.maximum(extra, 1e-3)[:, None, None] ** 2)
    G /= G.sum(axis=2, keepdims=True)
    w = mask.reshape(n, m, m).astype(float)
    for c in range(C):
        P = out[:, :, c].reshape(n, m, m) * w
        out[:, :, c] = (G @ P @ G.transpose(0, 2, 1)).reshape(n, -1)
    wsm = (G @ w @ G.transpose(0, 2, 1)).reshape(n, -1)
    out = np.where(mask[..., None], out / np.maximum(wsm, 1e-9)[..., None], 0.0)
    cnt = np.maximum(mask.sum(axis=1), 1)[:, None]
    mean = (out * mask[..., None]).sum(axis=1) / cnt
    out = np.where(mask[..., None], out - mean[:, None, :], 0.0).reshape(n, -1)
    out /= np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)
    return out, np.repeat(mask[:, :, None], C, axis=2).reshape(n, -1)


def _correlate(patches: np.ndarray, mask: np.ndarray, templates: np.ndarray) -> np.ndarray:
    """Correlation of each patch with its template (N, m*m*C) over the patch's valid
    samples, robust to a part of the patch that something else covers (a wall, a leg):
    samples the template explains worst (beyond 3 robust standard deviations) are left
    out of a second pass."""
    def once(valid):
        cnt = np.maximum(valid.sum(axis=1, keepdims=True), 1)
        P = np.where(valid, patches, 0.0)
        P = np.where(valid, P - P.sum(axis=1, keepdims=True) / cnt, 0.0)
        T = np.where(valid, templates, 0.0)
        T = np.where(valid, T - T.sum(axis=1, keepdims=True) / cnt, 0.0)
        P /= np.maximum(np.linalg.norm(P, axis=1, keepdims=True), 1e-12)
        T /= np.maximum(np.linalg.norm(T, axis=1, keepdims=True), 1e-12)
        return (P * T).sum(axis=1), P, T

    # The central part of the cell only: a wall or a skirting board beside the corner
    # covers the rim of the patch first.
    mask = mask & np.repeat(_PATCH_CENTRE, mask.shape[1] // _PATCH_CENTRE.size)[None, :]
    corr, P, T = once(mask)
    resid = np.abs(P - corr[:, None] * T)
    spread = np.array([np.median(r[m]) if m.any() else 0.0 for r, m in zip(resid, mask)]) / 0.6745
    keep = mask & (resid <= 3.0 * spread[:, None] + 1e-12)
    return np.maximum(corr, once(keep)[0])


def _line_energy(feat: _Feature, H: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Edge energy along the lattice lines through each node and along the parallels
    half a cell away (through the cell centres).

    For each node x (N, 2) and family of lines (0: the line i = x_i, 1: j = x_j), the
    mean squared derivative of the feature across the line, over a band a few px wide
    and one cell long, on the line through x and on the two lines half a cell to either
    side. Returns (N, 2, 2): [node, family, (on the lattice line, half a cell away)].
    A lattice corner has its lines where the pattern is (grout, edges, joints); a cell
    centre, an edge midpoint or a patch of texture has not.
    """
    n = len(x)
    out = np.zeros((n, 2, 2))
    if n == 0:
        return out
    H = np.broadcast_to(np.asarray(H, float), (n, 3, 3))
    _, J0 = _map(H, x[:, None, :].astype(float))
    levels = _level_for(J0[:, 0], 12.0, feat)
    t = np.linspace(-0.4, 0.4, 9)
    C = feat.channels
    for l in np.unique(levels):
        idx = np.flatnonzero(levels == l)
        m = len(idx)
        S = feat.sampler(int(l))
        scale = 2.0**-l
        cell_l = _cell_px(J0[idx, 0]) * scale
        # Band across the line: +-0.06 cells, at least +-1.5 level px.
        half = np.maximum(0.06, 1.5 / np.maximum(cell_l, 1e-9))
        s = np.linspace(-1.0, 1.0, 7)[None, :] * half[:, None]  # (m, 7) cells
        for family in (0, 1):
            for k, offsets in enumerate(((0.0,), (-0.5, 0.5))):
                total = np.zeros(m)
                for offset in offsets:
                    y = np.zeros((m, len(t), 7, 2))
                    y[..., family] = x[idx, family, None, None] + offset + s[:, None, :]
                    y[..., 1 - family] = x[idx, 1 - family, None, None] + t[None, :, None]
                    pts, Jp = _map(H[idx], y.reshape(m, -1, 2))
                    g = _sample(S, pts * scale)
                    # Image normal of the line: the gradient of the lattice coordinate.
                    normal = _inverse(Jp * scale)[..., family, :]
                    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
                    d = g[..., C:2 * C] * normal[..., :1] + g[..., 2 * C:] * normal[..., 1:]
                    total += (d**2).mean(axis=(1, 2)) / len(offsets)
                out[idx, family, k] = total
    return out


# -- tests of a corner ---------------------------------------------------------------


@dataclass(frozen=True)
class _Settings:
    # Growth stops where neighbouring grid lines come closer than this (px): the
    # symmetric window is then under 3 px wide and the image no longer resolves it.
    min_spacing_px: float = 3.0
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
    # Correlation of its rectified patch with the template learned from the lattice: at
    # least this, and at least the median of the corners found so far less
    # correlation_margin for X-corners (a printed board's border corners correlate at
    # 0.65-0.7 with a template its inner corners all match at 0.95-1), or less
    # correlation_margin_loose for others (tile corners spread from 0.3 to 0.95).
    min_correlation: float = 0.3
    correlation_margin: float = 0.2
    correlation_margin_loose: float = 0.5
    # During growth the asymmetry bound is this factor times the median of the corners
    # found so far, within [min_asymmetry_bound, max_asymmetry]: a printed board's
    # corners are symmetric to 0.02, its border corners only to 0.1.
    asymmetry_factor: float = 5.0
    min_asymmetry_bound: float = 0.05
    # Growth refines down to this pyramid level (0: full resolution).
    growth_level: int = 0
    # Seeds tried before the image is declared gridless.
    max_seed_attempts: int = 150
    # Largest brightness offset between opposite quadrants, over the window's standard
    # deviation: a lattice corner has its opposite cells alike (up to tile shades); the
    # corner of a board's border, a black square against a white margin, has not.
    max_offset: float = 1.2
    # How far refinement may move a seed's corner from its first guess, in cells, and a
    # corner predicted by the lattice during growth (the prediction, corrected by the
    # neighbours' residuals, is good to a few hundredths of a cell; a corner that moves
    # farther slides along a line whose crossing line does not show).
    max_shift_cells: float = 0.25
    max_growth_shift_cells: float = 0.1
    # Smallest fraction of the window's sample pairs inside the image.
    min_valid: float = 0.25
    # A seed's lattice lines must carry this many times the edge energy of the lines
    # half a cell away (each family).
    min_line_contrast: float = 2.0


class _Templates:
    """Mean rectified patch of the accepted corners, one per lattice parity (i + j)."""

    def __init__(self):
        self.sums = None

    def add(self, patches: np.ndarray, parity: np.ndarray) -> None:
        if self.sums is None:
            self.sums = np.zeros((2, patches.shape[1]))
        for k in (0, 1):
            self.sums[k] += patches[parity == k].sum(axis=0)

    def alternating(self) -> bool:
        """Whether the two parities look like negatives of each other (X-corners)."""
        T = self.get(np.array([0, 1]))
        return bool(T[0] @ T[1] < -0.5)

    def get(self, parity: np.ndarray) -> np.ndarray:
        T = self.sums / np.maximum(np.linalg.norm(self.sums, axis=1, keepdims=True), 1e-12)
        return T[parity]


def _local_tests(ref: _Refined, x_start: np.ndarray, settings: _Settings) -> np.ndarray:
    """The tests a refined corner must pass on its own (see _Settings)."""
    shift = np.linalg.norm(ref.x - x_start, axis=1)
    return (
        ref.ok
        & (ref.valid >= settings.min_valid)
        & (ref.asymmetry <= settings.max_asymmetry)
        & (ref.crossing >= settings.min_crossing)
        & (ref.snr >= settings.min_snr)
        & (shift <= settings.max_shift_cells)
        & (ref.offsets <= settings.max_offset)
    )


# -- seeds ---------------------------------------------------------------------------

_NEIGHBOURS_3x3 = np.array([(m, n) for m in (-1, 0, 1) for n in (-1, 0, 1) if (m, n) != (0, 0)])
_SEED_IJ = np.vstack([[0, 0], _NEIGHBOURS_3x3]).astype(float)


@dataclass
class _Seed:
    ij: np.ndarray  # (9, 2) lattice indices
    pq: np.ndarray  # (9, 2) level-0 px
    H: np.ndarray  # (3, 3) lattice -> level-0 px
    templates: _Templates


def _directions_batch(feat: _Feature, pq: np.ndarray, level: int, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """The two line directions through corners at `pq` (N, 2), level-0 px: the two
    strongest orientations of the feature's gradients in an annulus of `radius` around
    each (a histogram of their double angle, then the weighted mean direction near each
    peak). Returns the directions (N, 2, 2), NaN where there is no second peak, and the
    share of the gradient energy within the two peaks (N,)."""
    n = len(pq)
    S = feat.sampler(level)
    C = feat.channels
    scale = 2.0**-level
    r = np.linspace(0.3, 1.0, 4)[:, None] * radius * scale
    angle = np.linspace(0.0, 2 * np.pi, 64, endpoint=False)[None, :]
    ring = np.stack([r * np.cos(angle), r * np.sin(angle)], axis=-1).reshape(-1, 2)
    g = _sample(S, pq[:, None, :] * scale + ring[None])
    gp, gq = g[..., C:2 * C].reshape(n, -1), g[..., 2 * C:].reshape(n, -1)
    weight = gp**2 + gq**2
    double = np.arctan2(2 * gp * gq, gp**2 - gq**2)  # twice the gradient angle
    bins = 72
    k = ((double % (2 * np.pi)) / (2 * np.pi) * bins).astype(int) % bins
    flat = (np.arange(n)[:, None] * bins + k).ravel()
    hist = np.bincount(flat, weight.ravel(), n * bins).reshape(n, bins)
    hist = hist + 0.5 * np.roll(hist, 1, axis=1) + 0.5 * np.roll(hist, -1, axis=1)
    first = np.argmax(hist, axis=1)
    masked = hist.copy()
    offsets = np.arange(-9, 10)  # the second peak at least 25 degrees (of line angle) away
    masked[np.arange(n)[:, None], (first[:, None] + offsets[None]) % bins] = 0.0
    second = np.argmax(masked, axis=1)
    weak = masked[np.arange(n), second] < 0.2 * hist[np.arange(n), first]
    normals = np.zeros((n, 2))
    share = np.zeros(n)
    total = np.maximum(weight.sum(axis=1), 1e-30)
    for col, peak in enumerate((first, second)):
        centre = (peak + 0.5) * 2 * np.pi / bins
        near = np.cos(double - centre[:, None]) > np.cos(np.radians(24))
        wn = weight * near
        normals[:, col] = 0.5 * np.arctan2((wn * np.sin(double)).sum(axis=1), (wn * np.cos(double)).sum(axis=1))
        share += (weight * near).sum(axis=1) / total
    # A line runs perpendicular to its gradients.
    dirs = np.stack([-np.sin(normals), np.cos(normals)], axis=-1)  # (n, 2 lines, 2)
    dirs[weak] = np.nan
    return dirs, share


def _directions(feat: _Feature, pq: np.ndarray, level: int, radius: float) -> np.ndarray | None:
    """The two line directions (2, 2) through one corner (see _directions_batch)."""
    dirs, _ = _directions_batch(feat, np.asarray(pq, float)[None], level, radius)
    return None if np.isnan(dirs).any() else dirs[0]


def _same_lines(a: np.ndarray, b: np.ndarray, tol_deg: float) -> bool:
    """Whether two pairs of line directions (2, 2) agree, in some order, up to sign."""
    if not (np.isfinite(a).all() and np.isfinite(b).all()):
        return False
    cos = np.abs(a @ b.T)
    tol = np.cos(np.radians(tol_deg))
    return bool((cos[0, 0] > tol and cos[1, 1] > tol) or (cos[0, 1] > tol and cos[1, 0] > tol))


def _cached_directions(feat: _Feature, cand: _Candidates, k: int) -> np.ndarray:
    """The line directions at candidate k (see _directions_batch), computed for all the
    candidates of its level at once, once per feature."""
    cache = cand.__dict__.setdefault("_dirs", {})
    key = (id(feat), int(cand.level[k]))
    if key not in cache:
        sel = np.flatnonzero(cand.level == cand.level[k])
        dirs, share = _directions_batch(feat, cand.pq[sel], int(cand.level[k]), 8.0 * 2.0 ** cand.level[k])
        full = np.full((len(cand.pq), 2, 2), np.nan)
        full[sel] = dirs
        cache[key] = full
        shares = cand.__dict__.setdefault("_share", {}).setdefault(id(feat), np.zeros(len(cand.pq)))
        shares[sel] = share
    return cache[key][k]


def _seed_rays(feat: _Feature, cand: _Candidates, trees: dict, c: int, settings: _Settings) -> _Seed | None:
    """A verified 3 x 3 patch of lattice around candidate `c`, or None.

    The two line directions through the candidate come from the gradients around it.
    Along each line, in both directions, the two nearest candidates of the same level
    near the line are the possible neighbours; each combination is a hypothesis for the
    five points on the two lines. Those whose five points pass the local tests give a
    homography that predicts the four diagonal corners, and the smallest cell whose nine
    corners pass, look alike and have their lines where the pattern is wins.
    """
    import itertools

    level = int(cand.level[c])
    dirs = _cached_directions(feat, cand, c)
    if np.isnan(dirs).any():
        return None
    _, sel = trees[cand.level[c]]
    w = cand.pq[sel] - cand.pq[c]
    dist = np.linalg.norm(w, axis=1)
    rays = []
    for axis in (0, 1):
        d = dirs[axis]
        along = w @ d
        lateral = np.abs(w @ np.array([-d[1], d[0]]))
        for sign in (1.0, -1.0):
            ok = (sign * along > max(1.5 * settings.min_spacing_px, 4.0 * 2.0**level)) & (lateral < np.maximum(2.5 * 2.0**level, 0.12 * dist))
            near = np.flatnonzero(ok)[np.argsort(dist[ok])][:6]
            if len(near) == 0:
                return None
            same = [m for m in near if _same_lines(dirs, _cached_directions(feat, cand, int(sel[m])), 10.0)]
            if not same:
                return None  # no corner of the same two lines along this line
            rays.append((axis, sign, cand.pq[sel[np.array(same[:3])]]))
    # Refine every possible neighbour as a corner, in a window shaped by the two lines
    # and the hop's length: the candidates clustered around a corner all move onto it.
    hops = np.vstack([pts for _, _, pts in rays])
    owner = np.concatenate([np.full(len(pts), k) for k, (_, _, pts) in enumerate(rays)])
    length = np.linalg.norm(hops - cand.pq[c], axis=1)
    Hh = np.zeros((len(hops), 3, 3))
    for k, (axis, _, _) in enumerate(rays):
        m = owner == k
        Hh[m, :2, 0] = dirs[axis] * length[m, None]
        Hh[m, :2, 1] = dirs[1 - axis] * length[m, None]
    Hh[:, :2, 2], Hh[:, 2, 2] = hops, 1.0
    hop_ref = _refine(feat, Hh, np.zeros((len(hops), 2)), iterations=4, target=12.0)
    hop_ok = _local_tests(hop_ref, np.zeros((len(hops), 2)), settings)
    options = []
    for k in range(4):
        m = np.flatnonzero((owner == k) & hop_ok)
        if len(m) == 0:
            return None
        unique: list[np.ndarray] = []
        for q in hop_ref.pq[m][np.argsort(length[m])]:
            if all(np.hypot(*(q - u)) > 0.08 * np.hypot(*(q - cand.pq[c])) for u in unique):
                unique.append(q)
        options.append(np.array(unique[:2]))
    combos = list(itertools.product(*options))
    five_ij = np.array([[0, 0], [1, 0], [-1, 0], [0, 1], [0, -1]], float)
    pts = np.array([np.vstack([cand.pq[c], *combo]) for combo in combos])  # (P, 5, 2)
    P = len(pts)
    Hs = np.array([_fit_homography(five_ij, q) for q in pts])
    # Too skewed or too unequal steps on the two sides: not a lattice.
    a1, a2 = pts[:, 1] - pts[:, 0], pts[:, 0] - pts[:, 2]
    b1, b2 = pts[:, 3] - pts[:, 0], pts[:, 0] - pts[:, 4]
    la1, la2, lb1, lb2 = (np.linalg.norm(v, axis=1) for v in (a1, a2, b1, b2))
    plausible = (np.maximum(la1, la2) < 2.0 * np.minimum(la1, la2)) & (np.maximum(lb1, lb2) < 2.0 * np.minimum(lb1, lb2))
    area = np.abs((a1 + a2)[:, 0] * (b1 + b2)[:, 1] - (a1 + a2)[:, 1] * (b1 + b2)[:, 0])
    x5 = np.tile(five_ij, (P, 1))
    ref = _refine(feat, np.repeat(Hs, 5, axis=0), x5, iterations=4, target=12.0)
    ok5 = _local_tests(ref, x5, settings).reshape(P, 5).all(axis=1) & plausible
    for h in np.flatnonzero(ok5)[np.argsort(area[ok5])]:
        H = _fit_homography(five_ij, ref.pq.reshape(P, 5, 2)[h])
        x1 = _SEED_IJ.copy()
        cell = _cell_px(_jacobian(H, x1))
        ref2 = _refine_fine(feat, H, x1, uncertainty_px=0.06 * cell)
        if not np.isfinite(ref2.pq).all():
            continue
        H = _fit_homography(_SEED_IJ, ref2.pq)
        ref2 = _refine_fine(feat, H, x1, uncertainty_px=0.02 * cell)
        ok2 = _local_tests(ref2, x1, settings)
        # All nine, or eight when the ninth is out of the frame.
        if ok2.sum() < 8 or (not ok2.all() and ref2.valid[~ok2].max() >= settings.min_valid):
            continue
        ij9, pq9 = _SEED_IJ[ok2], ref2.pq[ok2]
        H = _fit_homography(ij9, pq9)
        cell = _cell_px(_jacobian(H, ij9)).min()
        if np.linalg.norm(_apply(H, ij9) - pq9, axis=1).max() > 0.08 * cell:
            continue
        e = _line_energy(feat, H, ij9).sum(axis=0)
        contrast = e[:, 0] / np.maximum(e[:, 1], 1e-30)
        if contrast.min() < settings.min_line_contrast:
            continue
        patches, mask = _patches(feat, H, ij9)
        templates = _Templates()
        parity = (ij9.sum(axis=1) % 2).astype(int)
        templates.add(patches, parity)
        if _correlate(patches, mask, templates.get(parity)).min() < settings.min_correlation:
            continue
        if templates.alternating() and feat.kind == "gray":
            # A printed board: a seed across its border has corners that are not X-corners.
            passing, step = _x_corners(feat.pyr, H, ij9, with_step=True)
            if float(np.max(step)) >= _BOARD_STEP and not passing.all():
                continue
        return _Seed(ij9.astype(int), pq9, H, templates)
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


def _x_corners(pyr: _Pyramid, H: np.ndarray, x: np.ndarray, *, with_step: bool = False):
    """Whether each node is an X-corner in the plain gray image: the cells diagonal to
    each other alike, the neighbouring ones opposite (a board's border corner, a black
    square against the white margin, is not). With `with_step`, also the difference
    between the two pairs of cells (gray units)."""
    n = len(x)
    H = np.broadcast_to(np.asarray(H, float), (n, 3, 3))
    quadrants = np.array([[0.25, 0.25], [-0.25, -0.25], [0.25, -0.25], [-0.25, 0.25]])
    _, J = _map(H, x[:, None, :])
    out = np.zeros(n, bool)
    steps = np.zeros(n)
    levels = _level_for(J[:, 0], 8.0, pyr)
    for l in np.unique(levels):
        idx = np.flatnonzero(levels == l)
        pts, _ = _map(H[idx], x[idx, None, :] + quadrants[None])
        v = _sample(pyr.level(int(l)), pts * 2.0**-l)[..., 0]  # (m, 4)
        v = v - v.mean(axis=1, keepdims=True)
        diagonal = (v[:, 0] * v[:, 1] > 0) & (v[:, 2] * v[:, 3] > 0) & (v[:, 0] * v[:, 2] < 0)
        step = 0.5 * np.abs(v[:, 0] + v[:, 1] - v[:, 2] - v[:, 3])
        alike = (np.abs(v[:, 0] - v[:, 1]) < 0.5 * step) & (np.abs(v[:, 2] - v[:, 3]) < 0.5 * step)
        out[idx] = diagonal & alike
        steps[idx] = step
    return (out, steps) if with_step else out


# A printed board's black and white squares differ by this much gray at least (a
# parquet's alternating sheen, which also makes X-corners, by a few hundredths).
_BOARD_STEP = 0.1


def _subsample(n: int, limit: int = 200) -> np.ndarray:
    return np.arange(n) if n <= limit else np.linspace(0, n - 1, limit).round().astype(int)


def _fit_lattice(ij: np.ndarray, pq: np.ndarray) -> np.ndarray:
    sub = _subsample(len(ij))
    return _fit_homography(ij[sub], pq[sub])


def _to_lattice(H: np.ndarray, pq: np.ndarray) -> np.ndarray:
    return _apply(np.linalg.inv(H), pq)


def _grow(feat: _Feature, shape, seed: _Seed, settings: _Settings, max_rounds: int = 100_000):
    """Grow the lattice ring by ring from a seed; returns the grid and the round count."""
    grid = _Grid()
    grid.set(seed.ij, _ACCEPTED, seed.pq)
    templates = seed.templates
    height, width = shape[:2]
    # X-corners (a checkerboard: the two parities are negatives of each other) all look
    # alike; line crossings and grain changes vary with texture and distance.
    # Printed boards: X-corners in the plain gray image too (parquet whose sheen
    # alternates looks alike in the high-passed image, but its cells vary in tone).
    x_corners = False
    if templates.alternating() and feat.kind == "gray":
        passing, step = _x_corners(feat.pyr, seed.H, seed.ij.astype(float), with_step=True)
        x_corners = passing.mean() >= 0.75 and float(np.median(step)) >= _BOARD_STEP
    margin = settings.correlation_margin if x_corners else settings.correlation_margin_loose
    first = _refine(feat, seed.H, seed.ij.astype(float), iterations=0)
    contrasts, asymmetries = list(first.contrast), list(first.asymmetry)
    # How far refinement moved the predictions lately (px): sets the coarsest level.
    moves = [0.5]
    patches, mask = _patches(feat, seed.H, seed.ij.astype(float))
    correlations = list(_correlate(patches, mask, templates.get(seed.ij.sum(axis=1) % 2)))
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
            & (_line_spacing_px(J) >= settings.min_spacing_px)
        )
        grid.set(front[~inside], _OUT)
        front, pred = front[inside], pred[inside]
        if len(front) == 0:
            continue
        x0 = _to_lattice(H, pred)
        # Prediction uncertainty: twice the recent moves, and at least 3 % of a cell.
        uncertainty = np.maximum(2.0 * float(np.sqrt(np.mean(np.square(moves)))), 0.03 * _cell_px(J[inside]))
        ref = _refine_fine(feat, H, x0, uncertainty_px=uncertainty,
                           final_level=max(settings.growth_level, feat.base if feat.kind == "orientation" else 0))
        # Look like the corners found so far: as symmetric (within a factor), as
        # contrasted (within a factor), as alike the template (within a margin).
        local = replace(settings, max_asymmetry=float(np.clip(
            settings.asymmetry_factor * np.median(asymmetries), settings.min_asymmetry_bound,
            settings.max_asymmetry)), max_shift_cells=settings.max_growth_shift_cells)
        ok = _local_tests(ref, x0, local)
        ok &= ref.contrast >= settings.min_contrast_ratio * float(np.median(contrasts))
        patches, mask = _patches(feat, H, ref.x)
        parity = front.sum(axis=1) % 2
        corr = _correlate(patches, mask, templates.get(parity))
        med = float(np.median(correlations))
        ok &= corr >= max(settings.min_correlation, med - margin)
        if x_corners and ok.any():
            ok[ok] = _x_corners(feat.pyr, H, ref.x[ok])
        grid.set(front[ok], _ACCEPTED, ref.pq[ok])
        grid.set(front[~ok], _REJECTED)
        templates.add(patches[ok], parity[ok])
        contrasts.extend(ref.contrast[ok][:100])
        correlations.extend(corr[ok][:100])
        asymmetries.extend(ref.asymmetry[ok][:100])
        if ok.any():
            moves = list(np.linalg.norm(ref.pq[ok] - pred[ok], axis=1)[:200]) + moves[:200]
    grid.x_corners = x_corners
    return grid, rounds


@dataclass
class _Lattice:
    feature: _Feature
    ij: np.ndarray
    pq: np.ndarray
    H: np.ndarray
    rounds: int
    templates: _Templates
    x_corners: bool = False


def _find_lattice(gray: np.ndarray, settings: _Settings, diagnostics: dict) -> tuple[_Pyramid, _Lattice | None]:
    from scipy.spatial import cKDTree

    pyr = _Pyramid(gray, _noise_sigma(gray))
    first = max(0, int(np.ceil(np.log2(max(gray.shape) / 1024.0))))
    t = time.perf_counter()
    cand = _candidates(pyr, first, first + 4, per_level=200)
    diagnostics["candidates"] = int(len(cand.pq))
    diagnostics["time_candidates_s"] = time.perf_counter() - t
    trees = {}
    for l in np.unique(cand.level):
        sel = np.flatnonzero(cand.level == l)
        trees[l] = (cKDTree(cand.pq[sel]), sel)
    best: _Lattice | None = None
    tried = grown = 0
    t = time.perf_counter()
    # The grain is measured at the candidates' finest level: finer levels of a 12 MP photo
    # would cost more than they show.
    features = [_Feature(pyr, "gray"), _Feature(pyr, "orientation", base=first)]
    # The strongest candidates of each level first, coarse levels first, the two
    # features taking turns.
    queues = []
    ranked = np.lexsort((-cand.level, cand.rank))
    for feat in features:
        queues.append([(feat, int(k)) for k in ranked])
    attempts = [item for pair in zip(*queues) for item in pair]
    for feat, c in attempts:
        if tried >= settings.max_seed_attempts:
            break
        if best is not None:
            u = np.round(_to_lattice(best.H, cand.pq[c][None])).astype(int)
            if (np.abs(u - best.ij).sum(axis=1) <= 1).any():
                continue
        if np.isnan(_cached_directions(feat, cand, c)).any():
            continue  # no two line directions around it: not a corner
        tried += 1
        seed = _seed_rays(feat, cand, trees, c, settings)
        if seed is None:
            continue
        growing = feat.with_lattice(seed.H)
        if growing is not feat:
            # Re-measure the seed in the lattice frame it defines.
            patches, _ = _patches(growing, seed.H, seed.ij.astype(float))
            seed.templates = _Templates()
            seed.templates.add(patches, seed.ij.sum(axis=1) % 2)
        grid, rounds = _grow(growing, gray.shape, seed, settings)
        grown += 1
        ij, pq = grid.accepted()
        if best is None or len(ij) > len(best.ij):
            best = _Lattice(growing, ij, pq, _fit_lattice(ij, pq), rounds, seed.templates, grid.x_corners)
        if len(best.ij) >= MIN_CORNERS or grown >= 3:
            break
    diagnostics["seeds_tried"] = tried
    diagnostics["lattices_grown"] = grown
    diagnostics["time_growth_s"] = time.perf_counter() - t
    return pyr, best


# -- the floor frame -----------------------------------------------------------------


def _floor_frame(ij: np.ndarray, pq: np.ndarray, H: np.ndarray, shape) -> tuple[np.ndarray, np.ndarray]:
    """The lattice indices in floorcal's floor frame, and the map from that frame.

    x runs along the lattice direction closest to the camera's viewing direction on the
    floor: the floor direction whose vanishing point is the point of the horizon nearest
    the image centre (the principal point of a camera whose axis crosses the image
    centre), oriented away from the camera. y is x turned to the left, so that (x, y, z
    up) is right-handed; the image of such a frame flips orientation (the Jacobian of
    floor -> pixels has a negative determinant). The origin is the detected corner
    nearest the bottom centre of the image.

    Returns (grid_ij (N, 2) int, H_image_grid (3, 3)).
    """
    height, width = shape[:2]
    centre = np.array([(width - 1) / 2.0, (height - 1) / 2.0])
    bottom = np.array([(width - 1) / 2.0, height - 1.0])
    origin = ij[np.argmin(np.linalg.norm(pq - bottom, axis=1))]
    horizon = np.linalg.inv(H).T @ np.array([0.0, 0.0, 1.0])  # image line of the lattice's line at infinity
    a, b, c = horizon
    n2 = a * a + b * b
    Hi = np.linalg.inv(H)
    x0 = origin.astype(float)
    if n2 > 1e-12 * c * c:
        # Foot of the perpendicular from the centre to the horizon, homogeneous.
        s = a * centre[0] + b * centre[1] + c
        vanishing = np.array([centre[0] * n2 - s * a, centre[1] * n2 - s * b, n2])
        d = Hi @ vanishing
        direction = d[:2] if abs(d[2]) < 1e-9 * np.linalg.norm(d[:2]) else d[:2] / d[2] - x0
    else:
        # The horizon at infinity: a camera looking straight down; forward is up the image.
        d = _apply(Hi, _apply(H, x0[None])[0][None] + np.array([[0.0, -1.0]]))[0] - x0
        direction = d
    direction = direction / np.linalg.norm(direction)
    # Forward recedes: the image of x0 + t d approaches the horizon.
    def distance_to_horizon(x):
        p = _apply(H, x[None])[0]
        return abs(a * p[0] + b * p[1] + c) / np.sqrt(max(n2, 1e-300))

    if n2 > 1e-12 * c * c and distance_to_horizon(x0 + 0.1 * direction) > distance_to_horizon(x0):
        direction = -direction
    axes = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]])
    ex = axes[int(np.argmax(axes @ direction))]
    ey = np.array([-ex[1], ex[0]])
    # Right-handed on the floor: the map (x, y) -> image must flip orientation.
    J = _jacobian(H, x0[None])[0] @ np.column_stack([ex, ey])
    if np.linalg.det(J) > 0:
        ey = -ey
    R = np.column_stack([ex, ey])  # lattice = origin + R @ floor
    floor_ij = (ij - origin) @ R  # R is orthogonal: floor = R^T (lattice - origin)
    T = np.eye(3)
    T[:2, :2] = R
    T[:2, 2] = origin
    return floor_ij.astype(int), H @ T


# -- the result ----------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class GridCorners:
    """The floor grid's corners found in one image.

    Attributes
    ----------
    image_shape : tuple of int
        Shape of the input image, (H, W) or (H, W, channels); the pixels are not kept.
    source : str or None
        The image file's path, when the input was a path.
    image_pq : (N, 2) ndarray, pixels
        Corner positions, OpenCV convention (integer values at pixel centres).
    grid_ij : (N, 2) int ndarray
        Lattice index of each corner in the grid frame (see `frame`): corner (i, j) is
        the floor point (i * spacing, j * spacing).
    covariance : (N, 2, 2) ndarray, px^2
        Covariance of each position, from the residuals of its symmetry fit.
    kind : str
        The corner model that fitted: "checkerboard" (X-corners), "tiles" (crossing
        grout lines) or "parquet" (a change of grain direction).
    grid_map : ProjectiveMap
        The homography fitted to all corners, grid frame (in spacings) to pixels.
    residual_rms_px : float
        RMS distance of the corners from that homography, px (lens distortion, and
        the localization noise, show here).
    frame : str
        The grid frame convention, in words (FRAME_CONVENTION).
    diagnostics : dict
        Counts and timings (s) of the stages.
    """

    image_shape: tuple
    source: str | None
    image_pq: np.ndarray
    grid_ij: np.ndarray
    covariance: np.ndarray
    kind: str
    grid_map: ProjectiveMap
    residual_rms_px: float
    frame: str = FRAME_CONVENTION
    diagnostics: dict = field(default_factory=dict)

    def __post_init__(self):
        for name in ("image_pq", "grid_ij", "covariance"):
            array = np.array(getattr(self, name))
            array.flags.writeable = False
            object.__setattr__(self, name, array)

    def __len__(self) -> int:
        return len(self.image_pq)

    @property
    def sigma_px(self) -> np.ndarray:
        """(N,) standard deviation along each corner's least certain direction, px."""
        return np.sqrt(np.linalg.eigvalsh(self.covariance)[:, 1])

    def floor_xy(self, spacing: float) -> np.ndarray:
        """(N, 2) floor points of the corners, in the unit of `spacing`."""
        return self.grid_ij * float(spacing)

    def as_dict(self) -> dict:
        """A JSON-ready summary."""
        return {
            "frame": self.frame,
            "image_shape": list(self.image_shape),
            "source": self.source,
            "kind": self.kind,
            "corners": len(self),
            "image_pq_px": self.image_pq.round(4).tolist(),
            "grid_ij": self.grid_ij.tolist(),
            "sigma_px": self.sigma_px.round(4).tolist(),
            "residual_rms_px": round(float(self.residual_rms_px), 4),
            "diagnostics": {k: (round(v, 4) if isinstance(v, float) else v) for k, v in self.diagnostics.items()},
        }


# Covariances from the symmetry fit are scaled by this and get this floor (px^2) added:
# interpolation and aliasing leave errors of about a hundredth of a pixel that no
# residual shows, and the samples of the orientation field are far from independent
# (it is smoothed over a few px, the samples are half a px apart): its scale makes the
# median squared Mahalanobis distance of parquet corners near that of a 2-D Gaussian on
# the benchmark's renders (benchmarks/bench_detect.py; 1.39 expected, 30 to 200 before).
# JPEG at quality 75 correlates the noise too: "hard" corners remain 2 to 4 times more
# scattered than their covariance says (docs/detection.md).
_COVARIANCE_SCALE = {"gray": 1.0, "orientation": 100.0}
_COVARIANCE_FLOOR_PX2 = 0.01**2


def _grain_alternation(pyr: _Pyramid, H: np.ndarray, ij: np.ndarray) -> float:
    """How much the grain direction turns from cell to cell: minus the correlation of
    the orientation field (double angle) at the centres of neighbouring cells. Near 1
    when each cell's grain is turned by a right angle from its neighbour's (parquet),
    near 0 for tiles and board squares (no grain, or the same texture everywhere)."""
    centres = ij[:400].astype(float) + 0.5
    _, J = _map(np.broadcast_to(H, (len(centres), 3, 3)), centres[:, None, :])
    level = int(np.median(_level_for(J[:, 0], 16.0, pyr)))
    F = pyr.level(level)
    o = np.dstack(_orientation_field(F, pyr.level_noise(level)))
    scale = 2.0**-level
    a = _sample(o, _apply(H, centres) * scale)[:, 0]
    b = _sample(o, _apply(H, centres + [1.0, 0.0]) * scale)[:, 0]
    return float(-(a * b).sum() / max(0.5 * ((a * a).sum() + (b * b).sum()), 1e-12))


# A grid whose neighbouring cells' orientations anticorrelate by more than this is
# parquet; tile and board squares have no grain.
_PARQUET_ALTERNATION = 0.3


def _kind(pyr, feat, templates, H, ij) -> str:
    if feat.kind == "orientation" or _grain_alternation(pyr, H, ij) > _PARQUET_ALTERNATION:
        return "parquet"
    return "checkerboard" if templates.alternating() else "tiles"


def detect_grid(image, *, settings: _Settings | None = None) -> GridCorners:
    """Find the floor grid's corners and their lattice indices in one photo.

    Parameters
    ----------
    image : array_like or path
        (H, W) gray or (H, W, 3|4) colour, uint8, uint16 or float; or the path of an
        image file OpenCV reads. Colour channels are averaged (their order does not
        matter).

    Returns
    -------
    GridCorners
        Every corner found, with its pixel position, its index (i, j) in the grid frame
        (x forward, y to the left, origin at the corner nearest the bottom centre of the
        image, unit one spacing: see GridCorners.frame) and its covariance.

    Raises
    ------
    InputError
        The input is not an image, or is empty or too small.
    CornerDetectionError
        No grid: too few corners in a consistent lattice (planks, a road, a wall, a
        blank image); ``.found`` and ``.expected`` give the counts.

    Examples
    --------
    >>> from floorcal.synthetic import Camera, render
    >>> r = render(Camera(height=120, pitch_deg=55, focal_px=500, size=(640, 480)),
    ...            "checkerboard", 4.0, difficulty="easy", seed=3)
    >>> corners = detect_grid(r.image)
    >>> corners.kind, len(corners) > 20
    ('checkerboard', True)
    """
    settings = _Settings() if settings is None else settings
    start = time.perf_counter()
    gray, shape, source = _load_gray(image)
    diagnostics: dict = {"time_load_s": time.perf_counter() - start}
    pyr, best = _find_lattice(gray, settings, diagnostics)
    found = 0 if best is None else len(best.ij)
    if best is None or found < MIN_CORNERS:
        raise CornerDetectionError(
            f"no floor grid found in the {shape[1]} x {shape[0]} px image: "
            + ("no 3 x 3 patch of lattice corners anywhere" if best is None else
               f"the best lattice has only {found} corners")
            + f" ({diagnostics.get('candidates', 0)} candidate corners examined; "
            f"at least {MIN_CORNERS} corners in a lattice of {MIN_LINES} x {MIN_LINES} lines are needed)",
            found=found, expected=MIN_CORNERS,
        )
    t = time.perf_counter()
    feat = best.feature.with_lattice(best.H)
    x0 = _to_lattice(best.H, best.pq)
    # The orientation field exists from its base level up (finer levels of a large
    # photo would cost seconds for a grain the base level already resolves).
    ref = _refine_fine(feat, best.H, x0, uncertainty_px=1.0,
                       final_level=max(feat.base - 1, 0) if feat.kind == "orientation" else 0)
    keep = ref.ok & np.isfinite(ref.pq).all(axis=1) & (np.linalg.norm(ref.x - x0, axis=1) <= settings.max_growth_shift_cells)
    if best.x_corners:
        keep &= _x_corners(pyr, best.H, x0)
    ij, pq, cov = best.ij[keep], ref.pq[keep], ref.cov[keep]
    diagnostics["time_refine_s"] = time.perf_counter() - t
    lines = min(len(np.unique(ij[:, 0])), len(np.unique(ij[:, 1]))) if len(ij) else 0
    if len(ij) < MIN_CORNERS or lines < MIN_LINES:
        raise CornerDetectionError(
            f"no floor grid found in the {shape[1]} x {shape[0]} px image: the best lattice "
            f"keeps {len(ij)} corners on {lines} lines after refinement (at least "
            f"{MIN_CORNERS} corners on {MIN_LINES} lines of each family are needed)",
            found=len(ij), expected=MIN_CORNERS,
        )
    H = _fit_lattice(ij, pq)
    residual = float(np.sqrt(np.mean(np.sum((_apply(H, ij) - pq) ** 2, axis=1))))
    grid_ij, H_grid = _floor_frame(ij, pq, H, shape)
    order = np.lexsort((grid_ij[:, 1], grid_ij[:, 0]))
    cov = cov * _COVARIANCE_SCALE[feat.kind] + _COVARIANCE_FLOOR_PX2 * np.eye(2)
    kind = _kind(pyr, feat, best.templates, H, ij)
    diagnostics.update({"corners": int(len(ij)), "feature": feat.kind, "rounds": int(best.rounds),
                        "x_corners": bool(best.x_corners),
                        "time_total_s": time.perf_counter() - start})
    return GridCorners(
        image_shape=shape, source=source, image_pq=pq[order], grid_ij=grid_ij[order],
        covariance=cov[order], kind=kind, grid_map=ProjectiveMap.from_matrix(H_grid),
        residual_rms_px=residual, diagnostics=diagnostics,
    )
