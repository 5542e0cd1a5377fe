"""Floor-grid corners in one photo: ``detect_grid(image) -> GridCorners``.

The floor is a plane and its pattern a square lattice, so the whole grid is one
projective map of the lattice; floorcal finds it in five steps (docs/detection.md says
why these, what else was tried, and what was measured):

1. **Seeds**, in turn, until a lattice of MIN_CORNERS has grown: a printed board around
   the strongest saddles of the gray image that are X-corners themselves; lattice
   hypotheses from line families (LSD segments vote for two vanishing points; in the
   affine view they leave, a periodic fit of each family's lines, its two best periods,
   and a one-dimensional projective line map), in the gray image and in the grain's
   orientation image; seeds around other corner candidates (saddles of the gray image
   and of its orientation field). A seed is a 3 x 3 patch whose corners pass the local
   tests and lie on one homography.
2. **Corner models.** X-corners and parquet blocks are centres of symmetry: the
   pattern at x + d equals the pattern at x - d, with the pairs placed by the
   lattice's homography (Gauss-Newton, robust weights, coarse to fine). Grout crossings
   are located on their arms: each line is fitted to the profile across it on both
   arms (an arm that fits far worse, at a wall's foot, is dropped), and both lines must
   show against the structure beside them.
3. **Growth.** A homography fitted to the lattice found so far, corrected by the
   residuals of the nearest corners, predicts the next ring of nodes; each is refined
   from there and accepted only if it passes the local tests, near its prediction.
4. **Refinement** of every corner from the final lattice, at full resolution (12 MP
   photos: on level 1, the grain's field computed in windows around the corners).
5. **Consistency.** Each corner is checked against the homography of its neighbours
   (fitted without it) and of the whole lattice; a doubtful one is dropped, never kept.

Pixels follow OpenCV: integer coordinates are pixel centres, p to the right, q down.
"""

from __future__ import annotations

import functools
import os
import time
from dataclasses import dataclass, field, replace

import numpy as np

from .errors import CornerDetectionError, InputError
from .images import read_image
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
        array = read_image(source)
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


def _lattice_orientation(F: np.ndarray, noise: float, H: np.ndarray, scale: float,
                         origin=(0, 0)) -> np.ndarray:
    """Orientation in the lattice frame: (T_ii - T_jj) / (T_ii + T_jj + floor), where T is
    the structure tensor of the gradient with respect to lattice coordinates (i, j).

    A parquet block whose grain runs along i gives +coherence, one along j -coherence,
    whatever the perspective: the field is a checkerboard symmetric about each corner.
    `H` maps the lattice to level-0 px; F is at a level whose px are `scale` level-0 px,
    and its pixel (0, 0) is that level's pixel `origin` (p, q) (F may be a crop).
    """
    jpp, jpq, jqq = _structure_tensor(F, noise)
    hgt, wid = F.shape
    # The pixels' level-0 coordinates as a row of p and a column of q: what depends on
    # one of them alone is computed once per column or row. The rest is computed in
    # place (float64 images, a few MB each: allocating them cost as much as the
    # arithmetic), in the same order of operations as the formulas in the comments.
    p = np.arange(wid, dtype=np.float32)[None, :]
    q = np.arange(hgt, dtype=np.float32)[:, None]
    p += origin[0]
    q += origin[1]
    p *= scale
    q *= scale
    Hi = np.linalg.inv(H)
    # (x, y) = Hi (p, q), and back: (pp, qq) = H (x, y).
    w = Hi[2, 0] * p + Hi[2, 1] * q + Hi[2, 2]
    x = Hi[0, 0] * p + Hi[0, 1] * q + Hi[0, 2]
    x /= w
    y = Hi[1, 0] * p + Hi[1, 1] * q + Hi[1, 2]
    y /= w
    d = H[2, 0] * x
    d += H[2, 1] * y
    d += H[2, 2]

    def image_of(row):  # (H[row, 0] x + H[row, 1] y + H[row, 2]) / d
        out = H[row, 0] * x
        out += H[row, 1] * y
        out += H[row, 2]
        out /= d
        return out

    pp, qq = image_of(0), image_of(1)

    def derivative(h_num, h_den, r):  # (h_num - r h_den) / d / scale
        out = r * h_den
        np.subtract(h_num, out, out=out)
        out /= d
        out /= scale
        return out

    # d(p, q)/d(i, j) in level px: the gradient with respect to i is J[:, 0] . grad.
    a, b = derivative(H[0, 0], H[2, 0], pp), derivative(H[0, 1], H[2, 1], pp)
    c, e = derivative(H[1, 0], H[2, 0], qq), derivative(H[1, 1], H[2, 1], qq)

    def along(u, v):  # u u jpp + 2 u v jpq + v v jqq
        t = u * u
        t *= jpp
        uv = 2 * u
        uv *= v
        uv *= jpq
        t += uv
        vv = v * v
        vv *= jqq
        t += vv
        return t

    t_ii, t_jj = along(a, c), along(b, e)
    # The trace of the unit-gradient tensor is the fraction of textured pixels (<= 1):
    # normalizing by a constant keeps the field linear in the areas of the two grains.
    # (t_ii - t_jj) / (t_ii + t_jj + 1e-30) * (jpp + jqq):
    out = t_ii - t_jj
    t_ii += t_jj
    t_ii += 1e-30
    out /= t_ii
    out *= jpp + jqq
    return out.astype(np.float32)


class _Feature:
    """What refinement and patches look at, level by level: the high-passed gray image
    ("gray": edges and grout lines) or the orientation field ("orientation": the grain
    direction of parquet, where a block's edge may not show).

    The orientation has two channels (the double angle in the image) until a lattice
    homography `H` is given; then it is one channel, the orientation in the lattice frame.

    `model` says how a corner is located in it (see _refine): "point", the centre of
    point symmetry of a window (X-corners); "ridge", the crossing of two lines each
    located on its own arms as the axis of a symmetric profile (grout lines); "edge",
    the same with an antisymmetric profile (the boundaries of parquet blocks).
    """

    def __init__(self, pyr: _Pyramid, kind: str, H: np.ndarray | None = None, base: int = 0,
                 model: str = "point"):
        self.pyr, self.kind, self.H, self.base, self.model = pyr, kind, H, base, model
        self.channels = 2 if (kind == "orientation" and H is None) else 1
        self._images: dict[int, np.ndarray] = {}
        self._samplers: dict[int, np.ndarray] = {}
        self._values: dict[int, np.ndarray] = {}

    def with_lattice(self, H: np.ndarray) -> _Feature:
        """The same feature, in the frame of lattice H where that matters."""
        if self.kind == "gray":
            return self
        return _Feature(self.pyr, self.kind, H, self.base, self.model)

    def with_model(self, model: str) -> _Feature:
        """The same feature (sharing its images), located with another corner model."""
        if model == self.model:
            return self
        other = _Feature(self.pyr, self.kind, self.H, self.base, model)
        other._images, other._samplers, other._values = self._images, self._samplers, self._values
        return other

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

    def with_windows(self, l: int, pq: np.ndarray, radius: float) -> _Feature:
        """The same feature, with level `l` (finer than its base) computed only in
        windows of `radius` level px around the level-0 points `pq` (N, 2): a 12 MP
        photo's grain at its fine levels, where the corners are, not everywhere."""
        other = _Feature(self.pyr, self.kind, self.H, self.base, self.model)
        other._images, other._samplers = dict(self._images), dict(self._samplers)
        other._samplers.pop(l, None)
        other._values = {k: v for k, v in self._values.items() if k != l}
        other._windows = (l, np.asarray(pq, float) * 2.0**-l, float(radius))
        return other

    def _windowed_sampler(self, l: int) -> np.ndarray:
        """The sampler of level l inside the windows (zero elsewhere); see with_windows."""
        import cv2

        _, centres, radius = self._windows
        F = self.pyr.level(l)
        hgt, wid = F.shape[:2]
        C = self.channels
        out = np.zeros((hgt, wid, 3 * C), np.float32)
        # The structure tensor's smoothing needs this margin to be exact in the window.
        margin = int(np.ceil(4.0 * (_GRAD_PX + _RHO_PX))) + 2
        r = int(np.ceil(radius))
        for p, q in np.round(centres).astype(int):
            x0, x1 = max(p - r - margin, 0), min(p + r + margin + 1, wid)
            y0, y1 = max(q - r - margin, 0), min(q + r + margin + 1, hgt)
            if x1 - x0 < 8 or y1 - y0 < 8:
                continue
            crop = np.ascontiguousarray(F[y0:y1, x0:x1])
            if self.H is None:
                chans = list(_orientation_field(crop, self.pyr.level_noise(l)))
            else:
                chans = [_lattice_orientation(crop, self.pyr.level_noise(l), self.H, 2.0**l, (x0, y0))]
            gp = [cv2.Scharr(c, cv2.CV_32F, 1, 0, scale=1.0 / 32.0) for c in chans]
            gq = [cv2.Scharr(c, cv2.CV_32F, 0, 1, scale=1.0 / 32.0) for c in chans]
            block = cv2.merge(chans + gp + gq).reshape(y1 - y0, x1 - x0, 3 * C)
            ix0, iy0 = max(p - r, 0) - x0, max(q - r, 0) - y0
            ix1, iy1 = min(p + r + 1, wid) - x0, min(q + r + 1, hgt) - y0
            out[y0 + iy0:y0 + iy1, x0 + ix0:x0 + ix1] = block[iy0:iy1, ix0:ix1]
        return out

    def sampler(self, l: int) -> np.ndarray:
        """(H, W, 3C) float32: the C channels, their p derivatives, their q derivatives."""
        import cv2

        if l not in self._samplers:
            windows = getattr(self, "_windows", None)
            if windows is not None and windows[0] == l:
                self._samplers[l] = self._windowed_sampler(l)
                return self._samplers[l]
            F = self.image(l)
            # Scharr's derivative: nearly free of the orientation bias that central
            # differences show on sharp edges (the line directions of seeds use it).
            gp = [cv2.Scharr(F[:, :, c], cv2.CV_32F, 1, 0, scale=1.0 / 32.0) for c in range(self.channels)]
            gq = [cv2.Scharr(F[:, :, c], cv2.CV_32F, 0, 1, scale=1.0 / 32.0) for c in range(self.channels)]
            self._samplers[l] = cv2.merge([F[:, :, c] for c in range(self.channels)] + gp + gq)
        return self._samplers[l]

    def values(self, l: int) -> np.ndarray:
        """(H, W) float32: the sampler's first channel alone, contiguous (sampling one
        channel costs half of sampling three)."""
        if l not in self._values:
            self._values[l] = np.ascontiguousarray(self.sampler(l)[:, :, 0])
        return self._values[l]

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


def _candidates(pyr: _Pyramid, first: int, last: int, per_level: int, kinds=(0, 1)) -> _Candidates:
    """Local maxima of the saddle responses (`kinds`, see _Candidates) at pyramid levels
    first..last: at most one per 300 level px^2 (a lattice cell is larger) and at least
    5 % of the level's strongest response."""
    pqs, levels, kinds_out, ranks = [], [], [], []
    for l in range(first, last + 1):
        F = pyr.level(l)
        if min(F.shape) < 24:
            break
        count = int(min(per_level, F.size / 300.0))
        for kind in kinds:
            if kind == 0:
                R = _saddle_response((F,), sigma=1.5)
            else:
                R = _saddle_response(_orientation_field(F, pyr.level_noise(l), rho=1.5), sigma=1.5)
            pq, strength = _peaks(R, count)
            pq = pq[strength >= 0.05 * strength.max()] if len(pq) else pq
            pqs.append(pq * 2.0**l)
            levels.append(np.full(len(pq), l))
            kinds_out.append(np.full(len(pq), kind))
            ranks.append(np.arange(len(pq)))
    if not pqs:
        return _Candidates(np.zeros((0, 2)), np.zeros(0, int), np.zeros(0, int), np.zeros(0, int))
    return _Candidates(np.concatenate(pqs), np.concatenate(levels), np.concatenate(kinds_out),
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
        if not (np.abs(x[:, 2]) > 1e-12).all():
            break  # a point on the line at infinity: keep the algebraic solution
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
        try:
            step = np.linalg.lstsq(J, -r.reshape(-1), rcond=None)[0]
        except np.linalg.LinAlgError:
            break
        if not np.isfinite(step).all():
            break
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
    lines: np.ndarray = None  # (N,) for the arms models: the weaker family's edge energy
    #                           on its lattice line over that half a cell away
    line_sigma: np.ndarray = None  # (N, 2) arms models: standard deviation of each
    #                                line's position across it, level-0 px
    cov_pixels: np.ndarray = None  # (N, 2, 2) level-0 px^2, with pixel_noise: the
    #                                covariance from the pixels' noise (_pixel_sandwich)


def _cell_px(J: np.ndarray) -> np.ndarray:
    """Smaller of the two lattice steps, px."""
    return np.minimum(np.linalg.norm(J[:, :, 0], axis=1), np.linalg.norm(J[:, :, 1], axis=1))


def _crossing_ratio(J: np.ndarray) -> np.ndarray:
    """(N,) the eigenvalue ratio of the structure of two crossing lines whose lattice
    steps are J's columns (N, 2, 2): (1 - |cos|) / (1 + |cos|) of the angle between them,
    what _fit_summary's ratio is at a true corner."""
    di = J[:, :, 0] / np.linalg.norm(J[:, :, 0], axis=1, keepdims=True)
    dj = J[:, :, 1] / np.linalg.norm(J[:, :, 1], axis=1, keepdims=True)
    cos = np.abs((di * dj).sum(axis=1))
    return (1.0 - cos) / (1.0 + cos)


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


def _project(H: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Images (N, K, 2) of lattice points x (N, K, 2) under per-corner homographies H
    (N, 3, 3): _map without the Jacobians."""
    h = H[:, None, :, :]
    u, v = x[..., 0], x[..., 1]
    w = h[..., 2, 0] * u + h[..., 2, 1] * v + h[..., 2, 2]
    out = np.empty(x.shape)
    out[..., 0] = (h[..., 0, 0] * u + h[..., 0, 1] * v + h[..., 0, 2]) / w
    out[..., 1] = (h[..., 1, 0] * u + h[..., 1, 1] * v + h[..., 1, 2]) / w
    return out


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
    c = np.cumsum(np.take_along_axis(weights, order, axis=1), axis=1)
    half = 0.5 * c[:, -1:]
    k = np.minimum((c < half).sum(axis=1), values.shape[1] - 1)
    rows = np.arange(len(values))
    return values[rows, order[rows, k]]  # the value ranked k, not all of them sorted


def _inverse(A: np.ndarray) -> np.ndarray:
    """Inverses of a stack of matrices; the pseudo-inverse for the singular ones."""
    try:
        return np.linalg.inv(A)
    except np.linalg.LinAlgError:
        return np.linalg.pinv(A)


def _refine(feat: _Feature, H: np.ndarray, x0: np.ndarray, *,
            target: float = 12.0, samples: int = 24, iterations: int = 4,
            level: int | None = None, max_radius_px: float = np.inf,
            prior_cells=None, prior_x=None, line_scale_px=None, foreign_edges: bool = False,
            pixel_noise: bool = False) -> _Refined:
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
    prior_cells, prior_x : (N,) and (N, 2) arrays, optional
        For the arms models: a Gaussian prior on the corner, centred on prior_x (default
        x0) with this standard deviation (cells).
    line_scale_px : (N, 2) array, optional
        For the arms models: each line's scale (level-0 px), which sets the profile's
        extent across it.
    foreign_edges : bool
        For the arms models: leave out the samples beyond an edge that is not one of
        the corner's lines (_cut_foreign_edges). The final refinement only: during
        growth the predictions are a cell's tenth off, and a stretch that fits badly
        is as often the line not yet found as an occluder.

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
    if feat.model != "point":
        return _refine_arms(feat, H, x0, target=target, iterations=iterations, level=level,
                            max_radius_px=max_radius_px, prior_cells=prior_cells, prior_x=prior_x,
                            line_scale_px=line_scale_px, foreign_edges=foreign_edges, pixel_noise=pixel_noise)
    n = len(x0)
    out = _Refined(np.full((n, 2), np.nan), np.full((n, 2, 2), np.nan), np.full(n, np.inf),
                   np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n, bool))
    out.x = np.array(x0, float)
    out.offsets = np.zeros(n)
    if pixel_noise:
        out.cov_pixels = np.full((n, 2, 2), np.nan)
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
    expected_ratio = _crossing_ratio(J0)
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
            # Both ends of the pairs in one call (the calls' overhead is much of their cost).
            ends, J_ends = _map(Hl, np.concatenate([xl[:, None, :] + dl, xl[:, None, :] - dl], axis=1))
            plus, minus, Jp, Jm = ends[:, :K], ends[:, K:], J_ends[:, :K], J_ends[:, K:]
            inside = (
                (plus[..., 0] >= 0) & (plus[..., 0] <= wid - 1) & (plus[..., 1] >= 0)
                & (plus[..., 1] <= hgt - 1) & (minus[..., 0] >= 0) & (minus[..., 0] <= wid - 1)
                & (minus[..., 1] >= 0) & (minus[..., 1] <= hgt - 1)
            )
            samples_pm = _sample(S, ends)
            sp, sm = samples_pm[:, :K], samples_pm[:, K:]
            if C > 1:
                if project is None:
                    # The feature's principal direction over the window (the axis
                    # between the two kinds of parquet block, for the orientation).
                    v = np.concatenate([sp[..., :C], sm[..., :C]], axis=1)
                    v = v - v.mean(axis=1, keepdims=True)
                    cov = np.matmul(v.transpose(0, 2, 1), v)
                    project = np.linalg.eigh(cov)[1][:, :, -1]  # (m, C)
                # (Value, d/dp, d/dq, each C channels: (m, K, 3 C) is (m, K, 3, C).)
                pr = project[:, None, None, :]
                sp = (sp.reshape(m, K, 3, C) * pr).sum(-1)
                sm = (sm.reshape(m, K, 3, C) * pr).sum(-1)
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
        wsum, rss, var, cov_x, pq, cov, det, ratio, *cov_pixels = _fit_summary(
            w, e, sp[..., 0], sm[..., 0], rows, Ainv, Hl, xl, 6,
            (plus, minus, 1.0, _pixel_correlation(int(l))) if pixel_noise else None)
        if pixel_noise:
            out.cov_pixels[idx] = cov_pixels[0] / scale**2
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


def _fit_summary(w, e, plus, minus, rows, Ainv, Hl, xl, npar, pixels=None):
    """What a corner's weighted least-squares refinement reports of its final fit.

    w, e (m, n): the pairs' weights and residuals; plus, minus (m, n): the feature at the
    pairs' two ends; rows (m, n, npar) and Ainv (m, npar, npar): the fit's design and
    inverse normal matrix; Hl, xl: the lattice-to-level homography and the corners. Returns
    wsum, rss (m,); var (m,), the weighted variance of the feature over the window (its
    contrast squared); cov_x (m, 2, 2), the sandwich covariance of the lattice position;
    pq (m, 2) and cov (m, 2, 2), the corner and its covariance in level px; det and ratio
    (m,), the determinant and eigenvalue ratio of the position's information (without
    the residual scale: the shape of the crossing).
    """
    wsum = w.sum(axis=1)
    values = np.concatenate([plus, minus], axis=1)
    w2 = np.concatenate([w, w], axis=1)
    mean = (w2 * values).sum(axis=1) / np.maximum(w2.sum(axis=1), 1e-12)
    var = (w2 * (values - mean[:, None]) ** 2).sum(axis=1) / np.maximum(w2.sum(axis=1), 1e-12)
    rss = (w * e**2).sum(axis=1)
    # Residual variance per pair, then the sandwich covariance of the weighted fit.
    k_eff = wsum**2 / np.maximum((w**2).sum(axis=1), 1e-30)
    s2 = rss / np.maximum(wsum, 1e-30) * k_eff / np.maximum(k_eff - npar, 1.0)
    B = np.matmul((rows * (w**2)[..., None]).transpose(0, 2, 1), rows)
    cov_x = s2[:, None, None] * np.matmul(np.matmul(Ainv, B), Ainv)[:, :2, :2]
    pq, Jc = _map(Hl, xl[:, None, :])
    pq, Jc = pq[:, 0], Jc[:, 0]
    cov = np.matmul(np.matmul(Jc, cov_x), Jc.transpose(0, 2, 1))
    if pixels is not None:
        # The covariance the caller states (see _pixel_sandwich); cov_x, the one the
        # detector's own tests were tuned on, stays as it is.
        cov_p = _pixel_sandwich(w, e, rows, Ainv, *pixels, npar)
        cov_pixels = np.matmul(np.matmul(Jc, cov_p), Jc.transpose(0, 2, 1))
    info = _inverse(np.matmul(np.matmul(Jc, Ainv[:, :2, :2]), Jc.transpose(0, 2, 1))
                    + 1e-30 * np.eye(2))
    tr = info[:, 0, 0] + info[:, 1, 1]
    det = info[:, 0, 0] * info[:, 1, 1] - info[:, 0, 1] * info[:, 1, 0]
    disc = np.sqrt(np.maximum(tr**2 / 4 - det, 0.0))
    ratio = (tr / 2 - disc) / np.maximum(tr / 2 + disc, 1e-30)
    if pixels is not None:
        return wsum, rss, var, cov_x, pq, cov, det, ratio, cov_pixels
    return wsum, rss, var, cov_x, pq, cov, det, ratio


@functools.lru_cache(maxsize=None)
def _pixel_correlation(level: int) -> tuple[float, float, float]:
    """The correlation (3,) of the noise of pyramid level `level`'s pixels 0, 1 and 2
    px apart along an axis, for independent noise in the image's pixels: pyrDown's
    5-tap kernel, composed `level` times, against itself at steps of 2**level (level 1:
    1, 0.4, 0.014; it tends to 1, 0.49, 0.05)."""
    kernel = np.ones(1)
    for l in range(level):
        up = np.zeros(4 * 2**l + 1)
        up[:: 2**l] = _PYRDOWN_TAPS
        kernel = np.convolve(kernel, up)
    step = 2**level
    auto = [float(np.dot(kernel[: len(kernel) - lag * step], kernel[lag * step:])) for lag in range(3)]
    return tuple(a / auto[0] for a in auto)


# cv2.pyrDown's kernel along each axis.
_PYRDOWN_TAPS = np.array([1.0, 4.0, 6.0, 4.0, 1.0]) / 16.0


def _pixel_sandwich(w, e, rows, Ainv, plus, minus, sign, taps, npar):
    """The sandwich covariance (m, 2, 2) of a corner's lattice position, lattice units^2,
    for residuals e = F(plus) - sign F(minus) + ... whose noise is that of the pixels the
    bilinear samples read, not of independent samples.

    w, e (m, K): the pairs' weights and residuals; rows (m, K, npar), Ainv (m, npar,
    npar): the fit's design and inverse normal matrix; plus, minus (m, K, 2): the pairs'
    ends, level px; sign: +1 (a difference) or -1 (a sum); taps (3,): the noise's
    correlation between pixels 0, 1 and 2 apart along each axis (separable). Each
    sample's error is the bilinear blend of its four pixels' errors; the position's
    error is then a linear function of the pixels' errors, Sum_i g_i n_i with g_i (2,)
    each pixel's share of the weighted rows, and its covariance Sum_ij g_i c_ij g_j^T
    s2, with s2 the pixel variance that explains the residuals: Sum w e^2 over
    Sum w Var(e)/s2 (Var(e)/s2 the samples' own blend of the pixel correlations).
    """
    m, K = w.shape
    taps = np.asarray(taps, float)
    z = w[..., None] * np.matmul(rows, Ainv[:, :, :2])  # (m, K, 2): the samples' influence
    pts = np.concatenate([plus, minus], axis=1)  # (m, 2K, 2)
    # Samples of no weight (outside the image, cut, or not finite) are moved onto one
    # that has weight, so that they do not widen the corner's box of pixels.
    used = np.concatenate([w, w], axis=1)[..., None] > 0
    used &= np.isfinite(pts).all(axis=-1, keepdims=True)
    anchor = np.where(used, pts, 0.0)[np.arange(m), np.argmax(used[..., 0], axis=1)]  # (m, 2)
    pts = np.where(used, pts, anchor[:, None, :])
    hsign = np.concatenate([np.ones(K), -float(sign) * np.ones(K)])
    base = np.floor(pts)
    frac = pts - base
    ib = base.astype(np.int64)
    corner = np.floor(pts.reshape(m, -1, 2).min(axis=1)).astype(np.int64) - 2  # (m, 2) box origin
    side = int((ib.max(axis=1) - corner).max()) + 4
    loc = ib - corner[:, None, :]  # (m, 2K, 2), >= 2
    # The four pixels of each sample: offsets (dx, dy) and bilinear weights.
    offs = ((0, 0), (1, 0), (0, 1), (1, 1))
    bw = [((1 - frac[..., 0]) if dx == 0 else frac[..., 0]) * ((1 - frac[..., 1]) if dy == 0 else frac[..., 1])
          for dx, dy in offs]
    zz = np.concatenate([z, z], axis=1) * hsign[None, :, None]
    cell0 = (np.arange(m)[:, None] * side + loc[..., 1]) * side + loc[..., 0]  # (m, 2K) flat pixel
    flat = np.concatenate([(cell0 + dy * side + dx).ravel() for dx, dy in offs])
    G = np.stack([np.bincount(flat, np.concatenate([(zz[..., c] * b).ravel() for b in bw]),
                              minlength=m * side * side) for c in range(2)], axis=-1).reshape(m, side, side, 2)
    # c * G, separably.
    def smooth(X, axis):
        out = taps[0] * X
        for lag in (1, 2):
            if taps[lag] != 0.0:
                sh = np.zeros_like(X)
                sl_a = [slice(None)] * 4; sl_b = [slice(None)] * 4
                sl_a[axis], sl_b[axis] = slice(lag, None), slice(None, -lag)
                sh[tuple(sl_a)] += X[tuple(sl_b)]
                sh[tuple(sl_b)] += X[tuple(sl_a)]
                out = out + taps[lag] * sh
        return out
    CG = smooth(smooth(G, 1), 2)
    meat = np.einsum("mxya,mxyb->mab", G, CG)
    # Var(e_k)/s2: each end's blend of its four pixels (separable), less twice the
    # covariance of the two ends where they are near enough to share correlated pixels.
    tab = np.concatenate([taps, np.zeros(1)])
    ends = ((1 - frac) ** 2 + frac**2 + 2 * frac * (1 - frac) * taps[1]).prod(axis=-1)  # (m, 2K)
    q = ends[:, :K] + ends[:, K:]
    near = np.flatnonzero((np.abs(ib[:, :K] - ib[:, K:]) <= 3).all(axis=-1).ravel())
    if len(near):
        ip, im_ = ib[:, :K].reshape(-1, 2)[near], ib[:, K:].reshape(-1, 2)[near]
        wp = [b[:, :K].ravel()[near] for b in bw]
        wm = [b[:, K:].ravel()[near] for b in bw]
        cross = np.zeros(len(near))
        for (ax, ay), ba in zip(offs, wp):
            for (bx, by), bb in zip(offs, wm):
                lag = np.minimum(np.abs(ip + (ax, ay) - im_ - (bx, by)), 3)
                cross += ba * bb * tab[lag[:, 0]] * tab[lag[:, 1]]
        q.reshape(-1)[near] -= 2.0 * float(sign) * cross
    wsum = w.sum(axis=1)
    k_eff = wsum**2 / np.maximum((w**2).sum(axis=1), 1e-30)
    s2 = (w * e**2).sum(axis=1) / np.maximum((w * q).sum(axis=1), 1e-30) * k_eff / np.maximum(k_eff - npar, 1.0)
    return s2[:, None, None] * meat


# -- refinement on the arms of a corner ----------------------------------------------
#
# A grout line's corner may lack one of its four arms (a segment not drawn, worn off, a
# wall beside it), and point symmetry then holds along one line only: the corner slides
# along it. Each of the two lattice lines through the corner is located here on its
# own arms (the half-segments towards the neighbouring corners, up to half a cell, so
# that neighbours share no pixels) as the axis of the profile across it, and the corner
# is where the two lines cross.

# Arms run from this far from the corner (level px) to _ARM_END_CELLS along the line.
# They may cross the other line: its profile along them is the same on both sides of
# theirs (it runs across them), so it neither adds to nor biases their residuals.
_ARM_GAP_PX = 1.0
_ARM_END_CELLS = 0.45
# The profile across a line spans +-_ARM_ACROSS_CELLS of a cell, within
# [_ARM_ACROSS_MIN_PX, _ARM_ACROSS_MAX_PX] level px (thin grout at coarse levels needs
# a few px of room; a wide one near the camera, more).
_ARM_ACROSS_CELLS = 0.1
_ARM_ACROSS_MIN_PX = 4.0
_ARM_ACROSS_MAX_PX = 10.0
# ... or three times the line's scale, when a search found it, but at least this (px).
_ARM_ACROSS_MIN_PX_SCALED = 2.0
_ARM_ACROSS_SCALES = 2.0
_ARM_ALONG = 8
_ARM_PAIRS = 6
# Prior on each line's turn about the corner, relative to the lattice homography (cells
# of across offset per cell along): a line seen on one arm only takes its direction
# from the lattice, within this.
_ARM_TURN_SIGMA = 0.05
# An arm fitting this many times worse than the other arm of its line (residual over
# profile variance, and at least _ARM_DROP_MIN) is left out.
_ARM_DROP_RATIO = 3.0
_ARM_DROP_MIN = 0.1
# Foreign edges (the final refinement only): where a stretch of an arm (one of its
# _ARM_ALONG rows of pairs) and every stretch beyond it fits _CUT_RATIO times worse than
# the arm's median stretch (and above _ARM_DROP_MIN), the arm ends there; the
# _CUT_KEEP innermost stretches stay. Across a line, the pairs from the first offset
# that fits _CUT_RATIO_ACROSS times worse than the median offset (over both arms)
# outwards are left out; the _CUT_KEEP_ACROSS innermost offsets stay.
_CUT_RATIO = 4.0
_CUT_KEEP = 3
_CUT_RATIO_ACROSS = 3.0
_CUT_KEEP_ACROSS = 2
# Arms: (family, sign); family 0 is the line i = const (its across coordinate is i).
_ARMS = ((0, 1.0), (0, -1.0), (1, 1.0), (1, -1.0))


def _cut_foreign_edges(w, e, value, inside, f0, var_a, noise_l):
    """The weights `w` (m, K) of _refine_arms with the samples beyond a foreign edge
    set to 0.

    A skirting's foot where a line ends, a chair leg or a rug's border that crosses an
    arm spoils the arm from there on (the line's two sides no longer match): the arm
    ends at the first stretch from which every stretch outwards fits _CUT_RATIO times
    worse than the arm's median one. An edge beside a line and along it (a wall's foot
    a few px from the last grout line) spoils the outer pairs across the line on both
    arms alike: they go from the first offset that fits _CUT_RATIO_ACROSS times worse
    than the median offset. Fit: the mean squared residual over the profile's variance
    (and the noise's), as for the arms' drop. Fewer samples leave the corner a larger
    covariance (the sandwich form), rather than a smaller one pulled off.
    """
    m, K = w.shape
    T, P = _ARM_ALONG, _ARM_PAIRS
    for f in (0, 1):
        sel = f0 if f == 0 else ~f0
        ef = (inside[:, sel] * e[:, sel] ** 2).reshape(m, 2 * T, P).sum(axis=1)
        nf = inside[:, sel].reshape(m, 2 * T, P).sum(axis=1)
        var_f = value[:, sel].var(axis=1) + (2.0 * noise_l) ** 2
        fit = ef / np.maximum(nf, 1.0) / var_f[:, None]  # (m, P)
        bad = (fit > _CUT_RATIO_ACROSS * np.median(fit, axis=1, keepdims=True)) & (fit > _ARM_DROP_MIN)
        bad[:, :_CUT_KEEP_ACROSS] = False
        bad = np.maximum.accumulate(bad, axis=1)
        cut = np.zeros((m, K), bool)
        cut[:, sel] = np.broadcast_to(bad[:, None, :], (m, 2 * T, P)).reshape(m, -1)
        w = np.where(cut, 0.0, w)
    ek = (inside * e**2).reshape(m, 4, T, P).sum(axis=3)
    nk = inside.reshape(m, 4, T, P).sum(axis=3)
    fit = ek / np.maximum(nk, 1.0) / var_a[:, :, None]  # (m, arm, T)
    bad = (fit > _CUT_RATIO * np.median(fit, axis=2, keepdims=True)) & (fit > _ARM_DROP_MIN)
    bad[:, :, :_CUT_KEEP] = False
    bad = np.flip(np.minimum.accumulate(np.flip(bad, axis=2), axis=2), axis=2)  # to the arm's end
    return np.where(np.broadcast_to(bad[..., None], (m, 4, T, P)).reshape(m, K), 0.0, w)


def _refine_arms(feat: _Feature, H: np.ndarray, x0: np.ndarray, *, target: float = 12.0,
                 iterations: int = 4, level: int | None = None,
                 max_radius_px: float = np.inf, prior_cells=None, prior_x=None,
                 line_scale_px=None, foreign_edges: bool = False, pixel_noise: bool = False) -> _Refined:
    """Locate each corner as the crossing of its two lattice lines, each fitted to the
    profile across it on its arms (see _refine for the parameters and the result).

    Notes
    -----
    Line i = c_i + a_i (j - c_j) and line j = c_j + a_j (i - c_i) pass through the corner
    (c_i, c_j), in lattice coordinates mapped to the image by H. On an arm of the first,
    samples at (c_i + a_i t +- s, c_j + t) pair up across it; the residual is
    ``F(+) - F(-) - nu`` for a symmetric profile ("ridge": a grout line, nu the tone
    difference of the tiles either side) or ``F(+) + F(-) - nu`` for an antisymmetric
    one ("edge": a block boundary, nu twice its mid level), one nu per arm. Gauss-Newton
    solves for (c_i, c_j, a_i, a_j, nu) with Tukey weights and a Gaussian prior on the
    turns a_i, a_j, and on (c_i, c_j) about `prior_x` (default x0) with standard deviation `prior_cells`
    (cells, per corner; none if None), which keeps a line that shows nowhere near its
    prediction from wandering off; the covariance of the corner is the sandwich form of
    its 2 x 2 block, from the data alone.
    """
    n = len(x0)
    out = _Refined(np.full((n, 2), np.nan), np.full((n, 2, 2), np.nan), np.full(n, np.inf),
                   np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n, bool))
    out.x = np.array(x0, float)
    out.offsets = np.zeros(n)
    out.line_sigma = np.full((n, 2), np.inf)
    if pixel_noise:
        out.cov_pixels = np.full((n, 2, 2), np.nan)
    if n == 0:
        return out
    symmetric = feat.model == "ridge"
    H = np.broadcast_to(np.asarray(H, float), (n, 3, 3))
    x = np.array(x0, float)
    _, J0 = _map(H, x[:, None, :])
    J0 = J0[:, 0]
    levels = _level_for(J0, target, feat) if level is None else np.full(n, level)
    area = np.abs(J0[:, 0, 0] * J0[:, 1, 1] - J0[:, 0, 1] * J0[:, 1, 0])
    along = np.stack([np.linalg.norm(J0[:, :, 1], axis=1), np.linalg.norm(J0[:, :, 0], axis=1)], axis=1)
    across = area[:, None] / np.maximum(along, 1e-12)  # (n, family): px between lines
    expected_ratio = _crossing_ratio(J0)
    frac_t = np.linspace(0.0, 1.0, _ARM_ALONG)
    frac_s = (np.arange(_ARM_PAIRS) + 0.5) / _ARM_PAIRS
    for l in np.unique(levels):
        idx = np.flatnonzero(levels == l)
        m = len(idx)
        S = feat.sampler(int(l))
        C = feat.channels
        hgt, wid = S.shape[:2]
        scale = 2.0**-l
        noise_l = feat.noise(int(l))
        Hl = H[idx].copy()
        Hl[:, :2, :] *= scale
        acr_px, alo_px = across[idx] * scale, along[idx] * scale
        if line_scale_px is None:
            half = np.clip(_ARM_ACROSS_CELLS * acr_px, _ARM_ACROSS_MIN_PX, _ARM_ACROSS_MAX_PX)
        else:
            # Twice the line's own scale (the search's, level-0 px, widened by the
            # pyramid's smoothing at this level): room for the line, not for what is
            # beside it (a wall's foot, a rug's border).
            width = np.sqrt((np.asarray(line_scale_px, float)[idx] * scale) ** 2 + 0.5**2)
            half = np.clip(_ARM_ACROSS_SCALES * width + 0.5, _ARM_ACROSS_MIN_PX_SCALED, _ARM_ACROSS_MAX_PX)
        half = np.minimum(half, 0.5 * max_radius_px * scale)
        start = np.full((m, 2), _ARM_GAP_PX)
        end = np.minimum(_ARM_END_CELLS * alo_px, max_radius_px * scale)
        usable = (end - start >= 2.0).all(axis=1)
        t_cells = (start[:, :, None] + (end - start)[:, :, None] * frac_t) / alo_px[:, :, None]  # (m, 2, T)
        s_cells = half[:, :, None] * frac_s / acr_px[:, :, None]  # (m, 2, P)
        # Sample layout (m, arm, T, P); lattice points of the pairs at the current fit.
        fam = np.array([a[0] for a in _ARMS])
        sgn = np.array([a[1] for a in _ARMS])
        t = sgn[None, :, None, None] * t_cells[:, fam, :, None] * np.ones((1, 1, 1, _ARM_PAIRS))
        s = s_cells[:, fam, None, :] * np.ones((1, 1, _ARM_ALONG, 1))
        K = 4 * _ARM_ALONG * _ARM_PAIRS
        t, s = t.reshape(m, K), s.reshape(m, K)
        arm = np.repeat(np.arange(4), _ARM_ALONG * _ARM_PAIRS)
        f0 = fam[arm] == 0  # (K,) samples on line i = const
        xl = x[idx].copy()
        x_prior = (xl if prior_x is None else np.asarray(prior_x, float)[idx]).copy()
        turn = np.zeros((m, 2))
        # Nuisance terms (m, K, q): per arm, a ridge's tone difference (the two tiles
        # beside it) or an edge's mid level.
        D = np.broadcast_to((arm[:, None] == np.arange(4)[None]).astype(float), (m, K, 4))
        q = D.shape[2]
        npar = 4 + q
        nu = np.zeros((m, q))
        prior = 1.0 / _ARM_TURN_SIGMA**2
        pos_prior = (np.zeros(m) if prior_cells is None else
                     1.0 / np.maximum(np.broadcast_to(np.asarray(prior_cells, float), (n,))[idx], 1e-6) ** 2)
        spread = np.full(m, 2.0 * noise_l)
        # What the iterations do not change: the pairs' offsets across their lines, and
        # the nuisance terms' columns of the design.
        shift = np.zeros((m, K, 2))
        shift[..., 0] = np.where(f0[None], s, 0.0)
        shift[..., 1] = np.where(f0[None], 0.0, s)
        rows = np.zeros((m, K, npar))
        rows[..., 4:] = -D
        for it in range(iterations + 1):
            # Lattice points: along family 0's arms, i = c_i + a_i t +- s, j = c_j + t.
            off = np.where(f0[None], turn[:, :1] * t, turn[:, 1:] * t)
            base = np.empty((m, K, 2))
            base[..., 0] = xl[:, :1] + np.where(f0[None], off, t)
            base[..., 1] = xl[:, 1:] + np.where(f0[None], t, off)
            # Both ends of the pairs in one call (the calls' overhead is much of their cost).
            ends, J_ends = _map(Hl, np.concatenate([base + shift, base - shift], axis=1))
            plus, minus, Jp, Jm = ends[:, :K], ends[:, K:], J_ends[:, :K], J_ends[:, K:]
            inside = ((plus[..., 0] >= 0) & (plus[..., 0] <= wid - 1) & (plus[..., 1] >= 0)
                      & (plus[..., 1] <= hgt - 1) & (minus[..., 0] >= 0) & (minus[..., 0] <= wid - 1)
                      & (minus[..., 1] >= 0) & (minus[..., 1] <= hgt - 1))
            samples_pm = _sample(S, ends)
            sp, sm = samples_pm[:, :K], samples_pm[:, K:]
            if C > 1:
                sp, sm = sp[..., ::C], sm[..., ::C]
            # Lattice gradients of F at both points: (grad F) . J[:, b].
            gp = sp[..., 1:2] * Jp[..., 0, :] + sp[..., 2:3] * Jp[..., 1, :]  # (m, K, 2)
            gm = sm[..., 1:2] * Jm[..., 0, :] + sm[..., 2:3] * Jm[..., 1, :]
            g = gp - gm if symmetric else gp + gm
            value = sp[..., 0] - sm[..., 0] if symmetric else sp[..., 0] + sm[..., 0]
            rows[..., 0] = g[..., 0]
            rows[..., 1] = g[..., 1]
            rows[..., 2] = np.where(f0[None], g[..., 0] * t, 0.0)
            rows[..., 3] = np.where(f0[None], 0.0, g[..., 1] * t)
            e = value - np.matmul(D, nu[..., None])[..., 0]
            w = inside.astype(float)
            if it > 0:
                spread = np.sqrt(_weighted_median(e**2, w) / 0.455 + (2.0 * noise_l) ** 2)
                u = e / (_TUKEY_C * spread[:, None])
                w = w * np.where(np.abs(u) < 1.0, (1.0 - u**2) ** 2, 0.0)
                # An arm that reaches a wall's foot, a chair leg or a rug's edge is not
                # symmetric about the line: when one arm of a line fits far worse than
                # the other, the line is taken from the other (and the lattice's turn).
                # (The samples are laid out arm by arm: (m, K) is (m, 4 arms, T*P).)
                vals, ea, wa = (v.reshape(m, 4, -1) for v in (value, e, w))
                var_a = vals.var(axis=2) + (2.0 * noise_l) ** 2
                fit_a = (wa * ea**2).sum(axis=2) / np.maximum(wa.sum(axis=2), 1e-12) / var_a
                for a, b in ((0, 1), (2, 3)):
                    worse = np.where(fit_a[:, a] > fit_a[:, b], a, b)
                    ratio = np.maximum(fit_a[:, a], fit_a[:, b]) / np.maximum(np.minimum(fit_a[:, a], fit_a[:, b]), 1e-12)
                    drop = (ratio > _ARM_DROP_RATIO) & (np.maximum(fit_a[:, a], fit_a[:, b]) > _ARM_DROP_MIN)
                    w = np.where(drop[:, None] & (arm[None] == worse[:, None]), 0.0, w)
                if foreign_edges:
                    w = _cut_foreign_edges(w, e, value, inside, f0, var_a, noise_l)
            Rw = rows * w[..., None]
            A = np.matmul(Rw.transpose(0, 2, 1), rows)
            lam = prior * spread**2
            A[:, 2, 2] += lam
            A[:, 3, 3] += lam
            A += np.eye(npar) * (1e-9 * np.trace(A, axis1=1, axis2=2)[:, None, None] + 1e-30)
            Ainv = _inverse(A)  # the data and the turns' prior: the covariance's
            if it == iterations:
                break
            lam_pos = pos_prior * spread**2
            Ap = A.copy()
            Ap[:, 0, 0] += lam_pos
            Ap[:, 1, 1] += lam_pos
            grad = np.matmul(Rw.transpose(0, 2, 1), e[..., None])[..., 0]
            grad[:, 2:4] += lam[:, None] * turn
            grad[:, :2] += lam_pos[:, None] * (xl - x_prior)
            step = -np.matmul(_inverse(Ap), grad[..., None])[..., 0]
            step[inside.mean(axis=1) < 0.15] = 0.0
            norm = np.linalg.norm(step[:, :2], axis=1)
            step[:, :2] *= np.minimum(1.0, 0.1 / np.maximum(norm, 1e-12))[:, None]
            step[:, 2:4] = np.clip(step[:, 2:4], -0.05, 0.05)
            xl = xl + step[:, :2]
            turn = turn + step[:, 2:4]
            nu = nu + step[:, 4:]
        wsum, rss, var, cov_x, pq, cov, det, ratio, *cov_pixels = _fit_summary(
            w, e, sp[..., 0], sm[..., 0], rows, Ainv, Hl, xl, npar,
            (plus, minus, 1.0 if symmetric else -1.0, _pixel_correlation(int(l))) if pixel_noise else None)
        if pixel_noise:
            out.cov_pixels[idx] = cov_pixels[0] / scale**2
        out.x[idx] = xl
        out.line_sigma[idx] = np.sqrt(np.maximum(np.diagonal(cov_x, axis1=1, axis2=2), 0.0)) * acr_px / scale
        out.pq[idx] = pq / scale
        out.cov[idx] = cov / scale**2
        out.asymmetry[idx] = rss / np.maximum(wsum * 2.0 * var, 1e-30)
        out.contrast[idx] = np.sqrt(var)
        out.snr[idx] = np.sqrt(var) / max(noise_l, 1e-6)
        out.crossing[idx] = ratio / np.maximum(expected_ratio[idx], 1e-3)
        out.valid[idx] = inside.mean(axis=1)
        out.ok[idx] = (usable & np.isfinite(xl).all(axis=1) & (det > 0)
                       & np.isfinite(cov).all(axis=(1, 2)))
    return out


def _line_profiles(feat: _Feature, H: np.ndarray, x: np.ndarray, level: int, reach_px: float,
                   max_radius_px: float = np.inf, families=(0, 1)):
    """The response of each arm of each corner's two lines across +-`reach_px` (level-0
    px) of the line: the profile across it, averaged along the arm, filtered for a
    ridge (the scale-normalized second derivative at each of _SEARCH_SIGMAS_PX, signed)
    or an edge (|d/du| at the smallest scale). Returns the responses (N, 2 families,
    2 arms, scales, G), the offsets they are at (G,) in level px, and the line spacings
    (N, 2) in level px. Only the `families` asked for are filled in."""
    import cv2

    n = len(x)
    ridge = feat.model == "ridge"
    H = np.broadcast_to(np.asarray(H, float), (n, 3, 3))
    scale = 2.0**-level
    S = feat.values(level)
    Hl = H.copy()
    Hl[:, :2, :] *= scale
    _, J = _map(Hl, x[:, None, :])
    J = J[:, 0]
    area = np.abs(J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0])
    along = np.stack([np.linalg.norm(J[:, :, 1], axis=1), np.linalg.norm(J[:, :, 0], axis=1)], axis=1)
    across = area[:, None] / np.maximum(along, 1e-12)
    step_px = 0.5
    nd = int(np.ceil(reach_px * scale / step_px))
    sigmas = _SEARCH_SIGMAS_PX if ridge else _SEARCH_SIGMAS_PX[:1]
    pad = int(np.ceil(3.0 * max(sigmas) / step_px))
    grid = np.arange(-(nd + pad), nd + pad + 1) * step_px  # across, level px
    frac_t = np.linspace(0.0, 1.0, _ARM_ALONG)
    k = np.arange(-pad, pad + 1) * step_px
    out = np.zeros((n, 2, 2, len(sigmas), 2 * nd + 1))
    structure = np.zeros_like(out)
    floor = np.zeros(len(sigmas))
    for family in families:
        other = 1 - family
        end = np.minimum(_ARM_END_CELLS * along[:, family], max_radius_px * scale)
        t = (_ARM_GAP_PX + (end - _ARM_GAP_PX)[:, None] * frac_t) / along[:, family:family + 1]
        t = np.concatenate([t, -t], axis=1)  # (n, 2 T) cells, both arms
        u = grid[None, :] / across[:, family:family + 1]  # (n, G) cells across
        pts = np.empty((n, t.shape[1], len(grid), 2))
        pts[..., family] = x[:, family, None, None] + u[:, None, :]
        pts[..., other] = x[:, other, None, None] + t[:, :, None]
        p = _project(Hl, pts.reshape(n, -1, 2))
        hgt, wid = S.shape[:2]
        inside = ((p[..., 0] >= 0) & (p[..., 0] <= wid - 1) & (p[..., 1] >= 0) & (p[..., 1] <= hgt - 1))
        inside = inside.reshape(n, 2, _ARM_ALONG, len(grid))
        # The profile along the part of the arm inside the frame; none where under half is.
        count = inside.sum(axis=2)
        v = (_sample(S, p).reshape(n, 2, _ARM_ALONG, len(grid)) * inside).sum(axis=2) / np.maximum(count, 1)
        outside = (count < _ARM_ALONG / 2).astype(np.float32)
        flat = v.reshape(2 * n, -1).astype(np.float32)
        for b, sigma in enumerate(sigmas):
            g = np.exp(-0.5 * (k / sigma) ** 2)
            g /= g.sum()
            d1 = cv2.filter2D(flat, -1, (-k / sigma**2 * g)[None, ::-1].astype(np.float32),
                              borderType=cv2.BORDER_REPLICATE).reshape(n, 2, -1)
            k1 = -k / sigma**2 * g
            if ridge:
                # Scale-normalized second derivative (Lindeberg's ridge strength, gamma
                # 3/4): a wide grout line answers at its centre, at its own scale. Less
                # the first derivative at the same scale: an edge's flanks (a wall's
                # foot, a rug's border) answer to the second derivative as well, but a
                # ridge's centre has no slope.
                k2 = (k**2 / sigma**4 - 1.0 / sigma**2) * g
                d2 = cv2.filter2D(flat, -1, k2[None, ::-1].astype(np.float32),
                                  borderType=cv2.BORDER_REPLICATE).reshape(n, 2, -1)
                r = np.sign(d2) * np.maximum(np.abs(d2) * sigma**1.5 - np.abs(d1) * sigma**0.5, 0.0)
                st = np.abs(d2) * sigma**1.5 + np.abs(d1) * sigma**0.5
                # What the pixel noise alone gives (mean |.| of a Gaussian of that
                # standard deviation, the profile averaged over _ARM_ALONG samples).
                floor[b] = 0.8 * (np.linalg.norm(k2) * sigma**1.5 + np.linalg.norm(k1) * sigma**0.5)
            else:
                r = st = np.abs(d1)
                floor[b] = 0.8 * np.linalg.norm(k1)
            # No response where the filter reaches beyond the frame (the border's
            # replicated pixels make edges of their own).
            reach_out = cv2.dilate(outside.reshape(2 * n, -1), np.ones((1, 2 * int(np.ceil(3 * sigma / step_px)) + 1),
                                                                        np.uint8)).reshape(n, 2, -1) > 0
            r = np.where(reach_out, 0.0, r)
            out[:, family, :, b] = r[:, :, pad:pad + 2 * nd + 1]
            structure[:, family, :, b] = st[:, :, pad:pad + 2 * nd + 1]
    floor *= feat.noise(level) / np.sqrt(_ARM_ALONG)
    return out, np.arange(-nd, nd + 1) * step_px, across, structure, floor


def _search_lines(feat: _Feature, H: np.ndarray, x0: np.ndarray, level: int, reach_px: float,
                  max_radius_px: float = np.inf, polarity: float | None = None) -> np.ndarray:
    """Each corner's two lines found within +-`reach_px` (level-0 px) of their predicted
    positions: the offsets of the strongest responses over both arms (_line_profiles:
    a ridge keeps its sign along a line, an edge may not). Gauss-Newton's reach is about
    the width of a line; a search reaches as far as asked. Returns the corrected lattice
    positions (N, 2) and each line's scale (N, 2), level-0 px.

    Given the lattice's `polarity` (ridges: +1 dark lines, -1 bright ones; see
    _ridge_polarity), only ridges of that sign count: a grout line keeps its sign. The
    high-passed gray turns a skirting's foot into a ridge of each sign, one to three px
    either side of its step, where the last grout line lies; the line's own response
    there is cancelled by the step's slope. Of either sign, the search took the bright
    one on the floor side (a row 1-3 px off, with sigmas of a tenth of that); of the
    lattice's sign, it takes the dark one beyond the step, the corner moves more than
    growth allows and the row is not accepted (docs/detection.md, Limits)."""
    x = np.array(x0, float)
    width = np.full((len(x), 2), _SEARCH_SIGMAS_PX[0] * 2.0**level)
    if len(x) == 0:
        return x, width
    signed = polarity is not None and feat.model == "ridge"
    for family in (0, 1):
        response, offsets, across, _, _ = _line_profiles(feat, H, x, level, reach_px, max_radius_px,
                                                         families=(family,))
        total = response[:, family].sum(axis=1)  # (n, scale, G)
        # A ridge of the lattice's sign, or (none given, or edges) of either.
        total = np.maximum(polarity * total, 0.0) if signed else np.abs(total)
        flat = total.reshape(len(x), -1).argmax(axis=1)
        best_scale, best_offset = np.unravel_index(flat, total.shape[1:])
        x[:, family] += offsets[best_offset] / across[:, family]
        width[:, family] = np.asarray(_SEARCH_SIGMAS_PX)[best_scale] * 2.0**level
    return x, width


def _ridge_polarity(feat: _Feature, H: np.ndarray, x: np.ndarray) -> float | None:
    """The sign of the lattice's ridges (+1 dark grout lines, -1 bright ones) from the
    corners `x` (N, 2) (lattice units) it has: the sign of the summed responses of their
    lines at the corners (_line_profiles, at the finest level). None for other models
    or without corners."""
    if feat.model != "ridge" or len(x) == 0:
        return None
    response, offsets, _, _, _ = _line_profiles(feat, H, np.asarray(x, float), _final_level(feat), 1.0)
    total = float(response[..., len(offsets) // 2].sum())
    return None if total == 0.0 else float(np.sign(total))


def _line_presence(feat: _Feature, H: np.ndarray, x: np.ndarray, only: np.ndarray | None = None) -> np.ndarray:
    """(N, 2) how strongly each corner's two lines show: on the arm where it shows best,
    the response at the line over the median of the responses farther than
    _PRESENCE_AWAY_CELLS of a cell (and 3 px) away, within +-_PRESENCE_REACH_CELLS
    (_line_profiles). A line that ends at the corner (a T junction) shows on one arm.
    With `only` (N,) bool, only those corners are measured (the others get 0), each as
    it would be among all N (the reach is set by all of its group)."""
    n = len(x)
    out = np.zeros((n, 2))
    if n == 0:
        return out
    only = np.ones(n, bool) if only is None else np.asarray(only, bool)
    H = np.broadcast_to(np.asarray(H, float), (n, 3, 3))
    _, J = _map(H, x[:, None, :])
    # At the finest level the feature has (a thin line is faint at coarse ones), in
    # groups of similar reach.
    finest = _final_level(feat)
    spacing = _line_spacing_px(J[:, 0])
    levels = np.full(n, finest) + 100 * np.floor(np.log2(np.maximum(spacing, 1.0))).astype(int)
    for l in np.unique(levels):
        idx = np.flatnonzero(levels == l)
        reach = min(_PRESENCE_REACH_CELLS * float(np.max(spacing[idx])), _PRESENCE_REACH_MAX_PX)
        # (Each corner's profiles depend on it and the reach alone.)
        idx = idx[only[idx]]
        if len(idx) == 0:
            continue
        response, offsets, across, structure, floor = _line_profiles(feat, H[idx], x[idx], finest, reach)
        response = np.abs(response)  # (m, family, arm, scale, G)
        c = len(offsets) // 2
        at = response[..., c - 1:c + 2].max(axis=4)  # (m, family, arm, scale)
        # Away: beyond the line's own flanks at each scale, too (3 sigmas).
        sig = np.asarray(_SEARCH_SIGMAS_PX[:response.shape[3]])[None, None, None, :, None]
        away = np.abs(offsets)[None, None, None, None, :] >= np.maximum(np.maximum(
            _PRESENCE_AWAY_CELLS * across[:, :, None, None, None], 3.0), _PRESENCE_AWAY_SIGMAS * sig)
        away = np.broadcast_to(away, response.shape)
        # The median of all structure away from the line (ridges, edges), and at least
        # the noise's.
        far = np.sort(np.where(away, structure, np.inf), axis=4)
        count = away.sum(axis=4)
        middle = np.take_along_axis(far, np.maximum(count - 1, 0)[..., None] // 2, axis=4)[..., 0]
        level_away = np.maximum(np.where(count > 0, middle, 0.0), floor)
        # At the scale the line answers best on that arm (a highlight's smooth edge
        # answers at the largest scale, a thin line at the smallest).
        ratio = at / np.maximum(level_away, 1e-12)
        best = np.argmax(at, axis=3)[..., None]
        out[idx] = np.take_along_axis(ratio, best, axis=3)[..., 0].max(axis=2)
    return out


# A line shows at a corner when its response there is this many times the median of
# the responses from _PRESENCE_AWAY_CELLS to _PRESENCE_REACH_CELLS of a cell away
# (texture, highlights, the tiles' tone steps; the median, not a high percentile: a
# wall or a rug's edge beside the line is no reason to miss it). On the moderate tile
# renders, 95 % of the true corners reach 2 and their median is 17; nodes midway along
# a line (one line only) stay under 6 but for the edges of rugs.
_PRESENCE_AWAY_CELLS = 0.08
_PRESENCE_AWAY_SIGMAS = 3.0
_PRESENCE_REACH_CELLS = 0.3
_PRESENCE_REACH_MAX_PX = 16.0
_MIN_PRESENCE = 2.5


# Line searches reach at most this far (level px) at the level they run, with cells of
# at least _SEARCH_CELL_PX there; ridges are sought at _SEARCH_SIGMAS_PX (level px),
# from a thin line's width after the optics to a wide grout line near the camera.
_SEARCH_SIGMAS_PX = (1.0, 2.0, 3.0)
_SEARCH_REACH_PX = 6.0
_SEARCH_CELL_PX = 16.0


def _refine_fine(feat: _Feature, H: np.ndarray, x0: np.ndarray, *, target: float = 12.0,
                 final_level: int = 0, radius: float = 8.0, samples: int = 24,
                 iterations: int = 3, uncertainty_px=None, foreign_edges: bool = False,
                 polarity: float | None = None, presence: bool = True,
                 coarse_test=None, pixel_noise: bool = False) -> _Refined | None:
    """Coarse to fine: refine at a coarse level, then at every finer level down to
    `final_level`, in windows of at most `radius` px of that level.

    The coarse level is where the cells span target..2*target px, or, given the
    uncertainty of the starting positions (level-0 px), the finest level where that
    uncertainty is about a pixel. Thin lines (grout) carry their position in a pixel
    or two, and texture and clutter weigh more in a larger window: the coarse level
    brings each corner within reach, the fine ones use the lines where they are sharp.
    `polarity` is the lattice's ridge sign for the line search (_search_lines). Without
    `presence`, the arms models leave `lines` (_line_presence) to the caller. Given
    `coarse_test` (a function of the _Refined at the coarsest level, before the finer
    ones), the refinement stops there, returning None, if it says False.
    """
    n = len(x0)
    H = np.broadcast_to(np.asarray(H, float), (n, 3, 3))
    x0 = np.asarray(x0, float)
    x_prior = x0
    _, J = _map(H, x0[:, None, :])
    start = _level_for(J[:, 0], target, feat)
    if uncertainty_px is not None:
        u = np.broadcast_to(np.asarray(uncertainty_px, float), (n,))
        start = np.minimum(start, np.maximum(0, np.ceil(np.log2(np.maximum(u, 1e-9)))).astype(int))
        if feat.model != "point" and n:
            # Lines are first found by a search over +-2 uncertainties, at the finest
            # level where that is at most _SEARCH_REACH_PX level px (and the cells at
            # least _SEARCH_CELL_PX): Gauss-Newton reaches only about a line's width.
            reach = 2.0 * u
            start = np.ceil(np.log2(np.maximum(reach / _SEARCH_REACH_PX, 1.0))).astype(int)
            start = np.maximum(np.minimum(start, _level_for(J[:, 0], _SEARCH_CELL_PX, feat)), final_level)
            x0 = x0.copy()
            widths = np.zeros((n, 2))
            for l in np.unique(start):
                idx = np.flatnonzero(start == l)
                x0[idx], widths[idx] = _search_lines(feat, H[idx], x0[idx], int(l), float(reach[idx].max()),
                                                     max_radius_px=radius * 2.0 ** (int(l) + 1),
                                                     polarity=polarity)
    start = np.maximum(start, final_level)
    prior = {}
    if feat.model != "point" and uncertainty_px is not None and n:
        prior = {"prior_cells": u / np.maximum(_cell_px(J[:, 0]), 1e-9), "prior_x": x_prior,
                 "line_scale_px": widths}
    ref = _refine(feat, H, x0, iterations=iterations, samples=samples, foreign_edges=foreign_edges, **prior,
                  pixel_noise=pixel_noise,
                  level=None if uncertainty_px is None else int(start.max()),
                  target=target, max_radius_px=np.inf if uncertainty_px is None else radius * 2.0 ** start.max())
    if coarse_test is not None and not coarse_test(ref):
        return None
    if uncertainty_px is not None:
        # Corners that start finer than the coarsest start are redone at their own level.
        for l in np.unique(start):
            idx = np.flatnonzero(start == l)
            if l == start.max() or len(idx) == 0:
                continue
            sub = _refine(feat, H[idx], np.asarray(x0, float)[idx], iterations=iterations, level=int(l),
                          foreign_edges=foreign_edges, pixel_noise=pixel_noise,
                          samples=samples, max_radius_px=radius * 2.0**l,
                          **{k: v[idx] for k, v in prior.items()})
            for name in _REFINED_FIELDS:
                if getattr(sub, name) is not None:
                    getattr(ref, name)[idx] = getattr(sub, name)
    for l in range(int(start.max()) - 1, final_level - 1, -1):
        idx = np.flatnonzero(start > l)
        if len(idx) == 0:
            continue
        sub = _refine(feat, H[idx], ref.x[idx], iterations=iterations, level=l, foreign_edges=foreign_edges,
                      pixel_noise=pixel_noise, samples=samples, max_radius_px=radius * 2.0**l,
                      **{k: v[idx] for k, v in prior.items()})
        for name in _REFINED_FIELDS:
            if getattr(sub, name) is not None:
                getattr(ref, name)[idx] = getattr(sub, name)
    if feat.model != "point" and n and presence:
        # Both lines must show at the corner (a line crossed by nothing gives no corner).
        ref.lines = _line_presence(feat, H, ref.x).min(axis=1)
    return ref


_REFINED_FIELDS = ("pq", "cov", "asymmetry", "contrast", "snr", "crossing", "valid", "ok", "x", "offsets",
                   "line_sigma", "cov_pixels")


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
    # Seeds around corner candidates tried, after the other seeds, before the image is
    # declared gridless.
    max_seed_attempts: int = 60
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
    # Two crossing lines: from the point symmetry fit's information, or (arms models)
    # from the edge energy of each family on its line.
    crossing = (ref.crossing >= settings.min_crossing) if ref.lines is None else (
        ref.lines >= _MIN_PRESENCE)
    return (
        ref.ok
        & (ref.valid >= settings.min_valid)
        & (ref.asymmetry <= settings.max_asymmetry)
        & crossing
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


def _cached_directions(feat: _Feature, cand: _Candidates, ks, ahead=None) -> np.ndarray:
    """The line directions at candidates `ks` (an index, or an array of them; see
    _directions_batch), computed once per feature and candidate, and only for those
    asked for (the board stage looks at 30 of a level's 200), in one batch per level;
    when some are missing, the candidates `ahead` (indices: those to be asked for next)
    are computed in the same batch. Each candidate's directions depend on it alone, so
    the batching does not change them."""
    dirs, done = cand.__dict__.setdefault("_dirs", {}).setdefault(
        id(feat), (np.full((len(cand.pq), 2, 2), np.nan), np.zeros(len(cand.pq), bool)))
    ks = np.asarray(ks, int)
    if done[ks].all():
        return dirs[ks]
    want = np.unique(np.concatenate([np.ravel(ks), [] if ahead is None else np.ravel(ahead)]).astype(int))
    want = want[~done[want]]
    for l in np.unique(cand.level[want]):
        sel = want[cand.level[want] == l]
        dirs[sel], _ = _directions_batch(feat, cand.pq[sel], int(l), 8.0 * 2.0**l)
        done[sel] = True
    return dirs[ks]


# The candidate stage computes candidates' line directions this many at a time, in the
# order it tries them (it tries a few dozen of each feature's 1000).
_DIRECTIONS_AHEAD = 32


def _seed_rays(feat: _Feature, cand: _Candidates, trees: dict, c: int, settings: _Settings,
               board_only: bool = False) -> _Seed | None:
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
    nears = []
    for axis in (0, 1):
        d = dirs[axis]
        along = w @ d
        lateral = np.abs(w @ np.array([-d[1], d[0]]))
        for sign in (1.0, -1.0):
            ok = (sign * along > max(1.5 * settings.min_spacing_px, 4.0 * 2.0**level)) & (lateral < np.maximum(2.5 * 2.0**level, 0.12 * dist))
            near = np.flatnonzero(ok)[np.argsort(dist[ok])][:6]
            if len(near) == 0:
                return None
            nears.append((axis, sign, near))
    # The neighbours' line directions in one batch (a batch costs about as much as one).
    _cached_directions(feat, cand, sel[np.concatenate([near for _, _, near in nears])])
    rays = []
    for axis, sign, near in nears:
        near_dirs = _cached_directions(feat, cand, sel[near])
        same = [m for m, nd in zip(near, near_dirs) if _same_lines(dirs, nd, 10.0)]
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
    # Too skewed or too unequal steps on the two sides: not a lattice.
    a1, a2 = pts[:, 1] - pts[:, 0], pts[:, 0] - pts[:, 2]
    b1, b2 = pts[:, 3] - pts[:, 0], pts[:, 0] - pts[:, 4]
    la1, la2, lb1, lb2 = (np.linalg.norm(v, axis=1) for v in (a1, a2, b1, b2))
    plausible = (np.maximum(la1, la2) < 2.0 * np.minimum(la1, la2)) & (np.maximum(lb1, lb2) < 2.0 * np.minimum(lb1, lb2))
    area = np.abs((a1 + a2)[:, 0] * (b1 + b2)[:, 1] - (a1 + a2)[:, 1] * (b1 + b2)[:, 0])
    # Smallest cell first; each hypothesis is refined only when its turn comes (the
    # first that verifies ends the search).
    for h in np.flatnonzero(plausible)[np.argsort(area[plausible])]:
        Hh = _fit_homography(five_ij, pts[h])
        ref = _refine(feat, Hh, five_ij, iterations=4, target=12.0)
        if not _local_tests(ref, five_ij, settings).all():
            continue
        H = _fit_homography(five_ij, ref.pq)
        if board_only and not _is_board(feat.pyr, H, _SEED_IJ):
            continue
        seed = _verify_seed(feat, H, settings, first_uncertainty_cells=0.06)
        if seed is not None:
            return seed
    return None


def _verify_seed(feat: _Feature, H: np.ndarray, settings: _Settings, *,
                 first_uncertainty_cells: float, one_may_fail: bool = False) -> _Seed | None:
    """The 3 x 3 patch of lattice nodes around node (0, 0) of the lattice H (lattice ->
    level-0 px), refined and tested, or None.

    The nine nodes are refined twice (from H, good to `first_uncertainty_cells` of a cell,
    then from the homography through the refined ones); the patch is a seed if all nine
    pass the local tests (eight when the ninth is out of the frame), lie on one
    homography to 8 % of a cell, have the pattern on their lattice lines rather than half
    a cell away, look alike, and, for a printed board, are X-corners throughout (the
    last three for the point model; the arms models test each line at each corner).
    With `one_may_fail` (a lattice that line families already support), the ninth may
    also be a faint corner: every test passed but the contrast over the noise, which
    reaches _FAINT_SNR of settings.min_snr.
    """
    x1 = _SEED_IJ.copy()
    cell = _cell_px(_jacobian(H, x1))
    final = _final_level(feat)

    def hopeful(ref: _Refined) -> bool:
        # Most hypotheses are no lattice (the gray image's lines on parquet, periods
        # that are off): their nodes fail already at the coarsest level, and stop there.
        # A node counts if it passes the tests but the lines' presence (measured at the
        # finest level only), or is out of the frame; on the 60 suite scenes every
        # seed that verifies has all nine, most that fail have under _SEED_COARSE_MIN.
        passing = _local_tests(ref if feat.model == "point" else replace(ref, lines=np.full(len(x1), np.inf)),
                               x1, settings)
        return int((passing | (ref.valid < settings.min_valid)).sum()) >= _SEED_COARSE_MIN

    ref2 = _refine_fine(feat, H, x1, uncertainty_px=first_uncertainty_cells * cell, final_level=final,
                        presence=False, coarse_test=hopeful)
    if ref2 is None or not np.isfinite(ref2.pq).all():
        return None
    if feat.model != "point":
        # The lines' presence costs a fifth of the refinement and can only fail more
        # nodes: it is measured only when the other tests leave eight (most failing
        # hypotheses fail there already).
        if _local_tests(replace(ref2, lines=np.full(len(x1), np.inf)), x1, settings).sum() < 8:
            return None
        ref2.lines = _line_presence(feat, H, ref2.x).min(axis=1)
    if _local_tests(ref2, x1, settings).sum() < 8:
        return None
    H = _fit_homography(_SEED_IJ, ref2.pq)
    ref2 = _refine_fine(feat, H, x1, uncertainty_px=0.02 * cell, final_level=final)
    ok2 = _local_tests(ref2, x1, settings)
    # All nine, or eight when the ninth is out of the frame (or faint, if it may fail).
    faint = one_may_fail & _local_tests(ref2, x1, replace(settings, min_snr=_FAINT_SNR * settings.min_snr))
    if ok2.sum() < 8 or (not ok2.all() and not (ref2.valid[~ok2] < settings.min_valid).all()
                         and not faint[~ok2].all()):
        return None
    ij9, pq9 = _SEED_IJ[ok2], ref2.pq[ok2]
    H = _fit_homography(ij9, pq9)
    cell = _cell_px(_jacobian(H, ij9)).min()
    if np.linalg.norm(_apply(H, ij9) - pq9, axis=1).max() > 0.08 * cell:
        return None
    patches, mask = _patches(feat, H, ij9)
    templates = _Templates()
    parity = (ij9.sum(axis=1) % 2).astype(int)
    templates.add(patches, parity)
    if feat.model != "point":
        # Lines of the pattern midway between the lattice's (grout as strong as at the
        # corners): a lattice of every other line, whose nodes are all corners and
        # pass every test of the arms.
        n9 = len(ij9)
        shown = _line_presence(feat, H, np.vstack([ij9, ij9 + [0.5, 0.0], ij9 + [0.0, 0.5]]))
        for family in (0, 1):
            at = np.median(shown[:n9, family])
            mid = np.median(shown[(1 + family) * n9:(2 + family) * n9, family])
            if mid >= max(_MIN_PRESENCE, _MIDLINE_RATIO * at):
                return None
    if feat.model == "point":
        # (The arms models have tested each line at each corner already.)
        e = _line_energy(feat, H, ij9).sum(axis=0)
        contrast = e[:, 0] / np.maximum(e[:, 1], 1e-30)
        if contrast.min() < settings.min_line_contrast:
            return None
        if _correlate(patches, mask, templates.get(parity)).min() < settings.min_correlation:
            return None
    if templates.alternating() and feat.kind == "gray":
        # A printed board: a seed across its border has corners that are not X-corners.
        passing, step = _x_corners(feat.pyr, H, ij9, with_step=True)
        if float(np.max(step)) >= _BOARD_STEP and not passing.all():
            return None
    return _Seed(ij9.astype(int), pq9, H, templates)


# A seed's ninth corner on a line hypothesis may be this faint (fraction of min_snr).
_FAINT_SNR = 0.75
# A seed's refinement goes on past its coarsest level only with this many of its nine
# nodes passing there (or out of the frame): eight must pass at the end.
_SEED_COARSE_MIN = 6
# Lines midway between a seed's show at most this fraction of its own lines' presence
# (a tile's own pattern may show there, faintly; another grout line shows as strongly).
_MIDLINE_RATIO = 0.3


# -- seeds from line families --------------------------------------------------------
#
# A floor lattice is two families of equally spaced lines, each family meeting at a
# vanishing point (at infinity when the lines are parallel in the image). Line segments
# (cv2's LSD) vote for the two points; mapping the line through both (the lattice's
# horizon) to infinity leaves the image an affine view of the floor, where the lines of
# each family are parallel and equally spaced: a periodic fit of their positions gives the
# spacing and phase, and a one-dimensional projective map (the cross-ratio of equally
# spaced lines, floorcal.LineMap) absorbs what the estimated horizon is off by. The
# lattice hypotheses then name the nodes to verify as seeds: every node at once, not
# only those where corner candidates happen to cluster.

# Segments shorter than this (px of the level they are found at) give no direction.
_MIN_SEGMENT_PX = 6.0
# A segment points at a vanishing point when the angle between them is under 1 degree,
# or under 1.5 px over its length (short segments), and is an inlier within twice that.
_VP_TOL_DEG = 1.0
_VP_TOL_PX = 1.5
_VP_SAMPLES = 200
# At most this many segments (the longest) take part.
_MAX_SEGMENTS = 400
_VP_COUNT = 3
# A pair of families' vanishing points is re-estimated, at most this many times, from
# their segments on the floor's side of the horizon through them.
_HORIZON_ROUNDS = 2
# The two lattice families must cross at 15 degrees or more at the image centre.
_MIN_FAMILY_ANGLE_DEG = 15.0
# Segments of a family closer than this (px, across the lines) are one line: the two
# edges of a grout line, or of a parquet's seam in the orientation field.
_MERGE_LINES_PX = 4.0
# A line lies on a lattice hypothesis within this (px), plus a fraction of the period for
# the error of the estimated horizon (which makes the periods drift slowly).
_PERIOD_TOL_PX = 2.0
_PERIOD_SLACK = 0.06
# Once the line map is fitted, lines are on it within _PERIOD_TOL_PX and this fraction of
# a period (a grout line's two edges either side of its centre).
_LINE_MAP_SLACK = 0.03
# Periods are tried from the differences of the positions of the strongest lines, over
# 1 to 3 cells; the phases at the strongest lines.
_PERIOD_LINES = 16
_PERIOD_PHASES = 8
_PERIOD_MAX_CELLS = 3
# Cells narrower than this (px) do not count as support: seeds need room.
_MIN_SUPPORT_CELL_PX = 8.0
# Nodes tried as the centre of a seed, per hypothesis (of the best periods, of an
# alternative period).
_SEED_CENTRES = 4
_SEED_CENTRES_ALTERNATIVE = 2
# The smallest cell of a seed, level-0 px.
_MIN_SEED_CELL_PX = 12.0


@dataclass
class _Hypothesis:
    H: np.ndarray  # (3, 3) lattice -> level-0 px
    score: float  # weight (segment px) of the lines on it, penalized for gaps
    kind: str  # the feature whose segments made it ("gray" or "orientation")
    nodes: np.ndarray  # (K, 2) lattice nodes ranked as seed centres, best first
    alternative: bool = False  # made with a family's second-best period


def _segments(image: np.ndarray, scale: float) -> np.ndarray:
    """LSD segments (N, 4) of a float image, as level-0 px (x0, y0, x1, y1).

    The image is stretched to 8 bits between its 0.5 and 99.5 percentiles (LSD's gradient
    thresholds are in gray levels); `scale` is the level's pixel size in level-0 px."""
    import cv2

    lo, hi = np.percentile(image, [0.5, 99.5])
    u8 = np.clip((image - lo) * (255.0 / max(hi - lo, 1e-12)), 0, 255).astype(np.uint8)
    found = cv2.createLineSegmentDetector(cv2.LSD_REFINE_NONE).detect(u8)[0]
    if found is None:
        return np.zeros((0, 4))
    seg = found.reshape(-1, 4).astype(float)
    length = np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1])
    order = np.argsort(-length)[:_MAX_SEGMENTS]
    return seg[order[length[order] >= _MIN_SEGMENT_PX]] * scale


def _vp_angle(v: np.ndarray, mid: np.ndarray, d: np.ndarray) -> np.ndarray:
    """(K, N) sine of the angle between segments (midpoints mid, unit directions d, both
    (N, 2) normalized image coordinates) and the directions to points v (K, 3), homogeneous."""
    u = v[:, None, :2] - mid[None] * v[:, None, 2:3]
    cross = np.abs(u[..., 0] * d[None, :, 1] - u[..., 1] * d[None, :, 0])
    return cross / np.maximum(np.linalg.norm(u, axis=2), 1e-300)


def _line_hypotheses(seg: np.ndarray, shape, kind: str, rng) -> list:
    """Lattice hypotheses from segments (N, 4) in an image of `shape`, best first."""
    hgt, wid = shape[:2]
    centre = np.array([(wid - 1) / 2.0, (hgt - 1) / 2.0])
    f = max(wid, hgt) / 2.0
    if len(seg) < 8:
        return []
    # Normalized coordinates (centre at 0, about +-1 over the image): the homogeneous
    # lines and points below stay well scaled, vanishing points at infinity included.
    a = np.column_stack([(seg[:, :2] - centre) / f, np.ones(len(seg))])
    b = np.column_stack([(seg[:, 2:] - centre) / f, np.ones(len(seg))])
    lines = np.cross(a, b)
    lines /= np.linalg.norm(lines[:, :2], axis=1, keepdims=True)
    mid = 0.5 * (a[:, :2] + b[:, :2])
    d = b[:, :2] - a[:, :2]
    length_px = np.linalg.norm(d, axis=1) * f
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    tol = np.maximum(np.sin(np.radians(_VP_TOL_DEG)), _VP_TOL_PX / length_px)
    # Vanishing points: RANSAC over pairs of segments drawn by length, then the
    # least-squares point of the inliers' lines; the inliers leave, the next is sought.
    alive = np.ones(len(seg), bool)
    points = []
    for _ in range(_VP_COUNT):
        idx = np.flatnonzero(alive)
        if len(idx) < 4:
            break
        p = length_px[idx] / length_px[idx].sum()
        pairs = rng.choice(idx, (_VP_SAMPLES, 2), p=p)
        v = np.cross(lines[pairs[:, 0]], lines[pairs[:, 1]])
        norm = np.linalg.norm(v, axis=1)
        good = (pairs[:, 0] != pairs[:, 1]) & (norm > 1e-12)
        if not good.any():
            break
        v = v[good] / norm[good, None]
        score = ((_vp_angle(v, mid[idx], d[idx]) < tol[idx]) * length_px[idx]).sum(axis=1)
        best = v[np.argmax(score)]
        for _ in range(3):
            inl = alive & (_vp_angle(best[None], mid, d)[0] < 2.0 * tol)
            if inl.sum() < 2:
                break
            best = _meeting_point(lines[inl], length_px[inl])
        inl = alive & (_vp_angle(best[None], mid, d)[0] < 2.0 * tol)
        if inl.sum() < 4:
            break
        points.append((best, inl))
        alive &= ~inl
    out = []
    for ka in range(len(points)):
        for kb in range(ka + 1, len(points)):
            out.extend(_lattice_from_families(points[ka], points[kb], lines, mid, length_px, f, centre, shape, kind))
    # The best periods first: the alternatives only where those fail.
    out.sort(key=lambda h: (h.alternative, -h.score))
    return out


def _meeting_point(lines: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """The point (3,), homogeneous, unit norm, nearest to the lines (N, 3) in the
    weighted least-squares sense: a family's vanishing point."""
    return np.linalg.eigh((lines * weights[:, None]).T @ lines)[1][:, 0]


def _family_direction(v: np.ndarray) -> np.ndarray:
    """Direction (2,) of the lines through vanishing point v near the image centre."""
    return v[:2] if abs(v[2]) < 1e-12 else v[:2] * np.sign(v[2])


def _lattice_from_families(fa, fb, lines, mid, length_px, f, centre, shape, kind) -> list:
    """The lattice hypotheses of two families of segments (vanishing point, inlier
    mask; of all segments' lines (N, 3), midpoints (N, 2), lengths (N,)): one per pair
    of the families' periodic fits (the best two periods of each)."""
    (va, ia), (vb, ib) = fa, fb
    for rounds in range(_HORIZON_ROUNDS + 1):
        da, db = _family_direction(va), _family_direction(vb)
        cos = abs(da @ db) / max(np.linalg.norm(da) * np.linalg.norm(db), 1e-300)
        if cos > np.cos(np.radians(_MIN_FAMILY_ANGLE_DEG)):
            return []
        h = np.cross(va, vb)
        # The floor is on the side of the horizon where its segments are.
        side = np.sign(((mid @ h[:2] + h[2]) * length_px).sum())
        h = h * side / np.linalg.norm(h)
        floor = mid @ h[:2] + h[2] > 0
        if rounds == _HORIZON_ROUNDS or (floor[ia].all() and floor[ib].all()):
            break
        # The vanishing points again from the segments on the floor's side of this
        # horizon: a ceiling's lights or a wall beyond it, nearly parallel to a family
        # but not of it, move a far vanishing point across infinity and turn the
        # horizon by degrees (56-tiles-hard of the suite of seed 1: 4 degrees).
        if (ia & floor).sum() < 4 or (ib & floor).sum() < 4:
            break
        va = _meeting_point(lines[ia & floor], length_px[ia & floor])
        vb = _meeting_point(lines[ib & floor], length_px[ib & floor])
    fits = [_family_fit(v, h, mid[inl], length_px[inl], f) for v, inl in ((va, ia), (vb, ib))]
    out = []
    for ka, a in enumerate(fits[0]):
        for kb, b in enumerate(fits[1]):
            H, nodes = _lattice_homography(h, (a, b), f, centre, shape)
            if H is not None:
                out.append(_Hypothesis(H, min(a[3], b[3]), kind, nodes, alternative=ka + kb > 0))
    return out


def _family_fit(v, h, mid, length_px, f) -> list:
    """Spacings of one family in the affine view, best first: a list of (line map
    (a1, c1, a), normal (2,), inlier lines as (index k, u) rows, score), one per period of
    _periodic_fit that gives a line map (none, if none does).

    The family's lines through v map to parallel lines u = n . x' = const in the affine
    view x' = x / (h . x); their positions are u_k = (a1 k + c1) / (a k + 1).
    """
    n = np.array([-v[1], v[0]])
    n /= max(np.linalg.norm(n), 1e-300)
    w = mid @ h[:2] + h[2]
    # Segments beyond the horizon (a ceiling's lights and beams, which share the floor's
    # vanishing points) are not on the floor.
    floor = w > 0
    mid, length_px, w = mid[floor], length_px[floor], w[floor]
    nm = mid @ n
    u = nm / w
    # u per px at each segment: the gradient of u over the normalized coordinates, / f.
    grad = n[None] / w[:, None] - nm[:, None] * h[None, :2] / w[:, None] ** 2
    per_px = np.linalg.norm(grad, axis=1) / f
    # Lines: segments within _MERGE_LINES_PX across the family are one.
    order = np.argsort(u)
    U, W, S = [], [], []
    for k in order:
        if U and u[k] - U[-1][-1] < _MERGE_LINES_PX * max(per_px[k], S[-1]):
            U[-1].append(u[k])
            W[-1].append(length_px[k])
            S[-1] = min(S[-1], per_px[k])
        else:
            U.append([u[k]])
            W.append([length_px[k]])
            S.append(per_px[k])
    if len(U) < MIN_LINES:
        return []
    U = np.array([np.average(x, weights=y) for x, y in zip(U, W)])
    W = np.array([np.sum(y) for y in W])
    S = np.array(S)
    out = []
    for T, phase, score in _periodic_fit(U, W, S):
        fit = _line_map_fit(U, W, S, T, phase)
        if fit is not None:
            out.append((fit[0], n, fit[1], score))
    return out


# The periodic fits kept per family: the best, and the best whose period differs from it
# by more than _PERIOD_DISTINCT (a parquet's plank seams, or lines inside its blocks, can
# make a wrong period score best).
_PERIODS = 2
_PERIOD_DISTINCT = 0.1


def _periodic_fit(U, W, S) -> list:
    """The best _PERIODS (period, phase, score) of line positions U (L,) with weights W
    and u-per-px S, with periods _PERIOD_DISTINCT apart, best first (maybe none).

    A line is on (T, phase) when within _PERIOD_TOL_PX (+ _PERIOD_SLACK of T) of a
    multiple and the cells there are at least _MIN_SUPPORT_CELL_PX wide. The score is the
    weight on it times the square of the share of the lines it predicts (between its
    first and last supported ones) that are there: half the period would find the same
    lines but predict twice as many.
    """
    top = U[np.argsort(-W)[:_PERIOD_LINES]]
    iu = np.triu_indices(len(top), 1)
    diff = np.abs(top[:, None] - top[None, :])[iu]
    T = np.concatenate([diff / k for k in range(1, _PERIOD_MAX_CELLS + 1)])
    T = T[T > 0]
    if len(T) == 0:
        return []
    phases = top[:_PERIOD_PHASES]
    Tc = T[:, None, None]
    z = (U[None, None, :] - phases[None, :, None]) / Tc
    k = np.round(z)
    r = np.abs(z - k) * Tc
    on = (r < _PERIOD_TOL_PX * S + _PERIOD_SLACK * Tc) & (Tc / S >= _MIN_SUPPORT_CELL_PX)
    total = (on * W).sum(axis=2)
    big = 1e12
    ks = np.sort(np.where(on, k, big), axis=2)
    distinct = ((np.diff(ks, axis=2) != 0) & (ks[..., 1:] < big)).sum(axis=2) + (ks[..., 0] < big)
    span = np.max(np.where(on, k, -big), axis=2) - ks[..., 0] + 1
    score = np.where(distinct >= MIN_LINES, total * (distinct / np.maximum(span, 1)) ** 2, 0.0)
    best = score.max(axis=1)
    phase = phases[np.argmax(score, axis=1)]
    out = []
    for a in np.argsort(-best):
        if best[a] <= 0 or len(out) == _PERIODS:
            break
        if all(abs(T[a] - t) > _PERIOD_DISTINCT * t for t, _, _ in out):
            out.append((float(T[a]), float(phase[a]), float(best[a])))
    return out


def _line_map_fit(U, W, S, T, phase):
    """The line map u_k = (a1 k + c1) / (a k + 1) through the lines on (T, phase):
    ((a1, c1, a), (K, 2) rows of (k, u) of the lattice lines seen), or None.

    The lines near each k (the two edges of a grout line, a seam's two sides) are merged
    into their weighted mean before the fit; lines are on the map within _PERIOD_TOL_PX
    plus _LINE_MAP_SLACK of a period."""
    a1, c1, a = T, phase, 0.0
    k = np.round((U - phase) / T)
    # Lines where the cells are narrower than _MIN_SUPPORT_CELL_PX (near the horizon,
    # where a small error of u is many cells) do not count, as in _periodic_fit.
    support = T / S >= _MIN_SUPPORT_CELL_PX
    on = (np.abs(U - phase - k * T) < _PERIOD_TOL_PX * S + _PERIOD_SLACK * T) & support
    rows = None
    for _ in range(4):
        # The lines on each k, in their order (a stable sort of the k of those on).
        sel = np.flatnonzero(on)
        sel = sel[np.argsort(k[sel], kind="stable")]
        ks, starts = np.unique(k[sel], return_index=True)
        if len(ks) < MIN_LINES:
            return None
        groups = np.split(sel, starts[1:])
        Uk = np.array([np.average(U[g], weights=W[g]) for g in groups])
        Wk = np.array([W[g].sum() for g in groups])
        Sk = np.array([S[g].min() for g in groups])
        rows = np.column_stack([ks, Uk])
        # Linear in (a1, c1, a): u (a k + 1) = a1 k + c1, weighted by length / px size.
        w = np.sqrt(Wk) / Sk
        A = np.column_stack([ks, np.ones_like(ks), -ks * Uk]) * w[:, None]
        sol = np.linalg.lstsq(A, Uk * w, rcond=None)[0]
        if not np.isfinite(sol).all() or np.any(sol[2] * ks + 1.0 <= 0.2):
            break
        a1, c1, a = sol
        with np.errstate(divide="ignore", invalid="ignore"):
            k = np.round((U - c1) / (a1 - a * U))
            pred = (a1 * k + c1) / (a * k + 1.0)
            on = (np.isfinite(pred) & (a * k + 1.0 > 0.2) & support
                  & (np.abs(pred - U) < _PERIOD_TOL_PX * S + _LINE_MAP_SLACK * abs(a1)))
    if rows is None or len(rows) < MIN_LINES or np.ptp(rows[:, 0]) > 400:
        return None
    return (a1, c1, a), rows


def _lattice_homography(h, fits, f, centre, shape):
    """The homography lattice -> level-0 px through the intersections of the two fitted
    families, and the lattice nodes ranked as seed centres; (None, None) if degenerate."""
    (ma, na, la, _), (mb, nb, lb, _) = fits
    ka = np.arange(la[:, 0].min(), la[:, 0].max() + 1)
    kb = np.arange(lb[:, 0].min(), lb[:, 0].max() + 1)
    I, J = (g.ravel() for g in np.meshgrid(ka, kb, indexing="ij"))
    ua = (ma[0] * I + ma[1]) / (ma[2] * I + 1.0)
    ub = (mb[0] * J + mb[1]) / (mb[2] * J + 1.0)
    N = np.array([na, nb])
    if abs(np.linalg.det(N)) < 1e-9:
        return None, None
    xa = np.column_stack([ua, ub]) @ np.linalg.inv(N).T  # affine view
    # Back from the affine view: x = h2 x' / (1 - h01 . x').
    den = 1.0 - xa @ h[:2]
    with np.errstate(divide="ignore", invalid="ignore"):
        px = h[2] * xa / den[:, None] * f + centre
    hgt, wid = shape[:2]
    inside = (np.isfinite(px).all(axis=1) & (den * h[2] > 0) & (px[:, 0] >= 0) & (px[:, 0] <= wid - 1)
              & (px[:, 1] >= 0) & (px[:, 1] <= hgt - 1))
    ij = np.column_stack([I, J])[inside]
    if len(np.unique(ij[:, 0])) < 2 or len(np.unique(ij[:, 1])) < 2:
        return None, None
    H = _fit_homography(ij, px[inside])
    if not np.isfinite(H).all() or abs(np.linalg.det(H[:2, :2])) < 1e-12 * np.abs(H).max() ** 2:
        return None, None
    # Seed centres: nodes whose 3 x 3 lies in the frame with cells of _MIN_SEED_CELL_PX,
    # ranked by how many of the 6 lines through the 3 x 3 were seen, then by cell size.
    seen_a = np.isin(ij[:, 0:1] + np.array([-1, 0, 1]), la[:, 0]).sum(axis=1)
    seen_b = np.isin(ij[:, 1:2] + np.array([-1, 0, 1]), lb[:, 0]).sum(axis=1)
    nb9 = (ij[:, None, :] + _SEED_IJ[None].astype(int)).reshape(-1, 2)
    p9 = _apply(H, nb9).reshape(-1, 9, 2)
    cell = _cell_px(_jacobian(H, ij))
    fits_frame = ((p9[..., 0] >= 0) & (p9[..., 0] <= wid - 1) & (p9[..., 1] >= 0)
                  & (p9[..., 1] <= hgt - 1)).all(axis=1) & (cell >= _MIN_SEED_CELL_PX)
    order = np.lexsort((-cell, -(seen_a + seen_b)))
    order = order[fits_frame[order]]
    return H, ij[order]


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


def _final_level(feat: _Feature) -> int:
    """The finest level corners are refined at: one finer than the candidates' level of
    an image over 1024 px (a 12 MP photo's level 1 locates a corner to hundredths of its
    pixels; level 0 would cost seconds for the whole image's derivatives); the
    orientation field's base level (where the grain is measured: at 12 MP a block is
    100 px wide or more there)."""
    return feat.base if feat.kind == "orientation" else max(_first_level(feat.pyr) - 1, 0)


def _first_level(pyr: _Pyramid) -> int:
    """The finest level seeds are sought at: the image at most 1024 px wide."""
    return max(0, int(np.ceil(np.log2(max(pyr.shape(0)) / 1024.0))))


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
    polarity = _ridge_polarity(feat, seed.H, first.x)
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
        ref = _refine_fine(feat, H, x0, uncertainty_px=uncertainty, polarity=polarity,
                           final_level=max(settings.growth_level, _final_level(feat)), presence=False)
        # Look like the corners found so far: as symmetric (within a factor), as
        # contrasted (within a factor), as alike the template (within a margin).
        local = replace(settings, max_asymmetry=float(np.clip(
            settings.asymmetry_factor * np.median(asymmetries), settings.min_asymmetry_bound,
            settings.max_asymmetry)), max_shift_cells=settings.max_growth_shift_cells)
        if feat.model != "point":
            # The arms models' test of the lines' presence last, on the nodes that pass
            # the others only (a fifth of the refinement's cost; a frontier has many
            # nodes on no corner).
            ok = _local_tests(replace(ref, lines=np.full(len(x0), np.inf)), x0, local)
            ok &= ref.contrast >= settings.min_contrast_ratio * float(np.median(contrasts))
            ref.lines = _line_presence(feat, H, ref.x, only=ok).min(axis=1)
            ok &= ref.lines >= _MIN_PRESENCE
        else:
            ok = _local_tests(ref, x0, local)
            ok &= ref.contrast >= settings.min_contrast_ratio * float(np.median(contrasts))
        parity = front.sum(axis=1) % 2
        corr, med = np.ones(len(front)), 1.0
        if feat.model == "point":
            # Like the corners found so far. (Crossings of grout lines, seen on their
            # arms, vary too much for a template: a T junction, a tile's texture.)
            patches, mask = _patches(feat, H, ref.x)
            corr = _correlate(patches, mask, templates.get(parity))
            med = float(np.median(correlations))
            ok &= corr >= max(settings.min_correlation, med - margin)
        if x_corners and ok.any():
            ok[ok] = _x_corners(feat.pyr, H, ref.x[ok])
        grid.set(front[ok], _ACCEPTED, ref.pq[ok])
        grid.set(front[~ok], _REJECTED)
        if feat.model == "point":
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


def _orientation_image(feat: _Feature, level: int) -> np.ndarray:
    """The grain orientation at `level` (of the orientation feature `feat`, whose field
    at its base level the seeds use too), one level coarser, projected on its principal
    axis over the image: the two kinds of parquet block come out light and dark, like a
    checkerboard."""
    import cv2

    field = feat.image(level)
    o1, o2 = (cv2.pyrDown(np.ascontiguousarray(field[:, :, c])) for c in (0, 1))
    v = np.stack([o1.ravel(), o2.ravel()], axis=1).astype(float)
    axis = np.linalg.eigh(v.T @ v)[1][:, -1]
    return (o1 * axis[0] + o2 * axis[1]).astype(np.float32)


def _hypotheses(pyr: _Pyramid, first: int, kind: str, rng, orientation: _Feature) -> list:
    """Lattice hypotheses from the segments of the gray image at level `first`
    (kind "gray") or of the orientation image one level coarser ("orientation", of the
    feature `orientation`: the grain is resolved at `first`, the blocks' edges are
    smoother one level up)."""
    if kind == "gray":
        seg = _segments(pyr.level(first), 2.0**first)
    else:
        seg = _segments(_orientation_image(orientation, first), 2.0 ** (first + 1))
    return _line_hypotheses(seg, pyr.shape(0), kind, rng)


def _translated(H: np.ndarray, node) -> np.ndarray:
    """H with its lattice origin moved to `node`."""
    T = np.eye(3)
    T[:2, 2] = node
    return H @ T


class _Search:
    """The lattices grown so far, and the best."""

    def __init__(self, pyr, shape, settings):
        self.pyr, self.shape, self.settings = pyr, shape, settings
        self.best: _Lattice | None = None
        self.grown = 0
        self.tried = 0

    def covered(self, pq: np.ndarray) -> bool:
        """Whether image point pq (2,) is within a node of the best lattice's corners."""
        if self.best is None:
            return False
        u = np.round(_to_lattice(self.best.H, np.asarray(pq, float)[None])).astype(int)
        return bool((np.abs(u - self.best.ij).sum(axis=1) <= 1).any())

    def grow(self, feat: _Feature, seed: _Seed) -> None:
        growing = feat.with_lattice(seed.H)
        if growing is not feat:
            # Re-measure the seed in the lattice frame it defines.
            patches, _ = _patches(growing, seed.H, seed.ij.astype(float))
            seed.templates = _Templates()
            seed.templates.add(patches, seed.ij.sum(axis=1) % 2)
        grid, rounds = _grow(growing, self.shape, seed, self.settings)
        self.grown += 1
        ij, pq = grid.accepted()
        if self.best is None or len(ij) > len(self.best.ij):
            self.best = _Lattice(growing, ij, pq, _fit_lattice(ij, pq), rounds, seed.templates,
                                 grid.x_corners)

    def done(self) -> bool:
        return (self.best is not None and len(self.best.ij) >= MIN_CORNERS) or self.grown >= 3


# Line hypotheses tried, and the uncertainty of their nodes (cells) when refined as seeds.
_MAX_HYPOTHESES = 4
_HYPOTHESIS_UNCERTAINTY_CELLS = 0.04


def _is_board(pyr: _Pyramid, H: np.ndarray, ij: np.ndarray) -> bool:
    """Whether the nodes are a printed board's X-corners (in the plain gray image)."""
    passing, step = _x_corners(pyr, H, np.asarray(ij, float), with_step=True)
    return bool(passing.mean() >= 0.75 and float(np.median(step)) >= _BOARD_STEP)


def _x_corner_candidate(pyr: _Pyramid, cand: _Candidates, c: int, dirs: np.ndarray) -> bool:
    """Whether candidate c is an X-corner of a printed board in the plain gray image
    (_x_corners, on a cell of _BOARD_PROBE_PX level px along its two line directions)."""
    H = np.eye(3)
    size = _BOARD_PROBE_PX * 2.0 ** cand.level[c]
    H[:2, 0], H[:2, 1], H[:2, 2] = dirs[0] * size, dirs[1] * size, cand.pq[c]
    passing, step = _x_corners(pyr, H, np.zeros((1, 2)), with_step=True)
    return bool(passing[0] and step[0] >= _BOARD_STEP)


# A candidate is probed for a board's X-corner over cells of this size (px of its level).
_BOARD_PROBE_PX = 12.0
# Printed boards are sought first among this many of the strongest saddles of the gray
# image (their X-corners are the strongest there); a board among other lines (a floor's
# own) seldom makes line hypotheses of its own.
_BOARD_CANDIDATES = 30


def _find_lattice(gray: np.ndarray, settings: _Settings, diagnostics: dict) -> tuple[_Pyramid, _Lattice | None]:
    """Seeds, and the lattice grown from the best. In turn, until a lattice of
    MIN_CORNERS is grown: a printed board among the strongest saddles; the line
    hypotheses of the gray image (tiles, boards); those of the orientation image
    (parquet); seeds around the other corner candidates; the gray image's line
    hypotheses verified on the grain (parquet whose corners the gray image does not
    locate)."""
    from scipy.spatial import cKDTree

    pyr = _Pyramid(gray, _noise_sigma(gray))
    first = _first_level(pyr)
    # The grain is measured at the candidates' finest level: finer levels of a 12 MP photo
    # would cost more than they show.
    features = {"gray": _Feature(pyr, "gray"), "orientation": _Feature(pyr, "orientation", base=first)}
    search = _Search(pyr, gray.shape, settings)
    rng = np.random.default_rng(0)
    diagnostics["hypotheses"] = 0
    diagnostics["candidates"] = 0

    t = time.perf_counter()

    def candidates(kinds):
        cand = _candidates(pyr, first, first + 4, per_level=200, kinds=kinds)
        trees = {}
        for l in np.unique(cand.level):
            sel = np.flatnonzero(cand.level == l)
            trees[l] = (cKDTree(cand.pq[sel]), sel)
        return cand, trees, np.lexsort((-cand.level, cand.rank))

    cand, trees, ranked = candidates((0,))
    tried_candidates = set()
    _cached_directions(features["gray"], cand, ranked[:_BOARD_CANDIDATES])  # in one batch
    for c in [int(k) for k in ranked][:_BOARD_CANDIDATES]:
        if search.done():
            break
        tried_candidates.add(("gray", int(cand.level[c]), *np.round(cand.pq[c]).astype(int)))
        if search.covered(cand.pq[c]) or np.isnan(_cached_directions(features["gray"], cand, c)).any():
            continue
        if not _x_corner_candidate(pyr, cand, c, _cached_directions(features["gray"], cand, c)):
            continue  # not a board's X-corner itself: no board seed around it
        search.tried += 1
        seed = _seed_rays(features["gray"], cand, trees, c, settings, board_only=True)
        if seed is not None and _is_board(pyr, seed.H, seed.ij):
            search.grow(features["gray"], seed)
            diagnostics.setdefault("seeds", []).append("board among the strongest saddles")
    diagnostics["time_board_seeds_s"] = time.perf_counter() - t

    def seed_from_lines(hypotheses, label, feature_for, centres):
        """The first hypotheses' seed centres (centres(hyp) of each) verified in turn on
        feature_for(hyp, H); each seed found grows, and ends its hypothesis."""
        for rank, hyp in enumerate(hypotheses[:_MAX_HYPOTHESES]):
            for node_rank, node in enumerate(hyp.nodes[:centres(hyp)]):
                if search.covered(_apply(hyp.H, node[None].astype(float))[0]):
                    continue
                search.tried += 1
                H = _translated(hyp.H, node)
                feat = feature_for(hyp, H)
                seed = _verify_seed(feat, H, settings, one_may_fail=True,
                                    first_uncertainty_cells=_HYPOTHESIS_UNCERTAINTY_CELLS)
                if seed is not None:
                    search.grow(feat, seed)
                    diagnostics.setdefault("seeds", []).append(
                        f"{label}: hypothesis {rank}{' (alternative period)' if hyp.alternative else ''}, "
                        f"node {node_rank}, {feat.kind} {feat.model}")
                    break
            if search.done():
                break

    def own_feature(hyp, H):
        feat = features[hyp.kind]
        if feat.kind == "gray":
            # X-corners (a printed board) are located by point symmetry; crossing lines
            # (grout), each on its own arms.
            feat = feat.with_model("point" if _is_board(pyr, H, _SEED_IJ) else "ridge")
        return feat

    line_hypotheses: dict = {}
    for kind in ("gray", "orientation"):
        if search.done():
            break
        t = time.perf_counter()
        hypotheses = line_hypotheses[kind] = _hypotheses(pyr, first, kind, rng, features["orientation"])
        diagnostics["hypotheses"] += len(hypotheses)
        seed_from_lines(hypotheses, f"{kind} lines", own_feature,
                        lambda hyp: _SEED_CENTRES_ALTERNATIVE if hyp.alternative else _SEED_CENTRES)
        diagnostics[f"time_{kind}_lines_s"] = time.perf_counter() - t

    if not search.done():
        # Seeds around the other corner candidates: a floor whose lines LSD does not
        # find. The strongest of each level first, coarse levels first, the two
        # features taking turns.
        t = time.perf_counter()
        cand, trees, ranked = candidates((0, 1))
        diagnostics["candidates"] = len(cand.pq)
        queues = [[(feat, int(k)) for k in ranked] for feat in features.values()]
        position = np.empty(len(ranked), int)
        position[ranked] = np.arange(len(ranked))
        attempts = [item for pair in zip(*queues) for item in pair]
        budget = search.tried + settings.max_seed_attempts
        for feat, c in attempts:
            if search.tried >= budget or search.done():
                break
            key = (feat.kind, int(cand.level[c]), *np.round(cand.pq[c]).astype(int))
            if key in tried_candidates or search.covered(cand.pq[c]):
                continue
            ahead = ranked[position[c]:position[c] + _DIRECTIONS_AHEAD]
            if np.isnan(_cached_directions(feat, cand, c, ahead=ahead)).any():
                continue  # no two line directions around it: not a corner
            search.tried += 1
            seed = _seed_rays(feat, cand, trees, c, settings)
            if seed is not None and feat.kind == "gray" and not _is_board(pyr, seed.H, seed.ij):
                # Not a printed board: crossing lines are located on their arms (a
                # parquet's block corners, by their symmetry, if they are not lines).
                ridge = _verify_seed(feat.with_model("ridge"), seed.H, settings,
                                     first_uncertainty_cells=0.02)
                if ridge is not None:
                    feat, seed = feat.with_model("ridge"), ridge
            if seed is not None:
                search.grow(feat, seed)
                diagnostics.setdefault("seeds", []).append(f"candidate corner, {feat.kind} {feat.model}")
        diagnostics["time_candidate_seeds_s"] = time.perf_counter() - t

    if not search.done() and line_hypotheses.get("gray"):
        # Last: the gray image's line hypotheses verified on the grain, a parquet whose
        # block seams give the lattice in the gray image but whose block corners are
        # neither grout crossings nor X-corners there, and whose orientation image's
        # lines give half its period (29-parquet-moderate).
        # Two seed centres each: a refused image pays for them too.
        t = time.perf_counter()
        seed_from_lines(line_hypotheses["gray"], "gray lines on the grain",
                        lambda hyp, H: features["orientation"], lambda hyp: _SEED_CENTRES_ALTERNATIVE)
        diagnostics["time_gray_lines_on_grain_s"] = time.perf_counter() - t
    diagnostics["seeds_tried"] = search.tried
    diagnostics["lattices_grown"] = search.grown
    return pyr, search.best


# -- consistency ------------------------------------------------------------------
#
# A corner with a wrong index (a grout corner slid to a neighbouring crossing, a corner
# found on a wall's foot instead of the row hidden under it) bends a calibration
# silently. Before they are returned, every corner is checked against the homography of
# its neighbours on the lattice (fitted without it, so that a lens's distortion, smooth
# over a few cells, stays in the model), and against the homography of the whole
# lattice (a region whose indices slipped by a cell is locally consistent, but not
# globally). A doubtful corner is dropped rather than kept.

# Neighbours: the corners within this many cells (Chebyshev distance), at least
# _CHECK_MIN_NEIGHBOURS of them on three lines of each family; first those off the
# corner's own two lines (a row slid by a few pixels would support its own corners,
# and bend the prediction of the good row beside it more than its own), the window
# widened once where they are too few; then, at a narrow strip of lattice, with its own
# lines too; else the corner goes.
_CHECK_RADIUS = 2
_CHECK_MIN_NEIGHBOURS = 8
_CHECK_WINDOWS = ((False, _CHECK_RADIUS), (False, _CHECK_RADIUS + 1),
                  (True, _CHECK_RADIUS), (True, _CHECK_RADIUS + 1))
# A corner goes when its squared Mahalanobis distance from its neighbours' prediction
# exceeds this (chi-square with 2 dof: p = 3e-4), in units of the median over the
# lattice when the stated covariances turn out too small (JPEG's correlated noise).
_CHECK_CHI2 = 16.0
# ... and only when it is also this far (px) from that prediction: real corners'
# errors have heavier tails than a Gaussian (JPEG blocks, print texture: 0.3-0.6 px
# beside a median of 0.1 px on photos of a printed board), while a corner misplaced
# onto another feature, or pulled by an occluder, is pixels off.
_CHECK_NEIGHBOUR_MIN_PX = 1.0
# ... or when it is too far from the whole lattice's homography: beyond 5 robust
# standard deviations of the corners' distances from it (chi-square, 2 dof: p = 4e-6)
# and beyond 3 % of a cell and 2 px (a slipped index is a cell off, a row slid onto a
# wall's foot a fifth of one; a real lens bends a board's rim rows 1-1.5 px from the
# homography of all).
_CHECK_GLOBAL_SIGMAS = 5.0
_CHECK_GLOBAL_CELLS = 0.03
_CHECK_GLOBAL_MIN_PX = 2.0


def _neighbour_predictions(ij: np.ndarray, pq: np.ndarray, cov: np.ndarray, alive: np.ndarray,
                           radius: int, which: np.ndarray | None = None, own_lines: bool = True):
    """Each corner's position (N, 2) predicted by the homography of its alive neighbours
    within `radius` cells (weighted least squares on their pixel errors: a DLT, then two
    Gauss-Newton steps), and the prediction's covariance (N, 2, 2) from that fit; NaN
    where there are fewer than _CHECK_MIN_NEIGHBOURS, and for the corners not in
    `which` (N,) bool (default all). Without `own_lines`, the neighbours on the corner's
    own two lattice lines are left out (a slid row does not support its own corners)."""
    n = len(ij)
    pred = np.full((n, 2), np.nan)
    pcov = np.full((n, 2, 2), np.nan)
    lo = ij.min(axis=0) - radius
    size = ij.max(axis=0) - lo + radius + 1
    table = np.full(tuple(size), -1)
    table[tuple((ij[alive] - lo).T)] = np.flatnonzero(alive)
    d = np.array([(a, b) for a in range(-radius, radius + 1) for b in range(-radius, radius + 1)
                  if (a, b) != (0, 0) and (own_lines or (a != 0 and b != 0))], float)
    k = ij[:, None, :] - lo + d[None].astype(int)
    nb = table[k[..., 0], k[..., 1]]  # (n, K) neighbour index or -1
    have = nb >= 0
    # At least _CHECK_MIN_NEIGHBOURS, on three lines of each family at least (two rows
    # of points do not fix a homography).
    spans = [np.stack([(have & (d[None, :, axis] == v)).any(axis=1) for v in range(-radius, radius + 1)],
                      axis=1).sum(axis=1) for axis in (0, 1)]
    enough = (have.sum(axis=1) >= _CHECK_MIN_NEIGHBOURS) & (spans[0] >= 3) & (spans[1] >= 3)
    sel = np.flatnonzero(enough if which is None else enough & which)
    if len(sel) == 0:
        return pred, pcov
    have, nb = have[sel], np.where(have[sel], nb[sel], 0)
    m, K = have.shape
    var = np.trace(cov, axis1=1, axis2=2) / 2.0  # isotropic weights, px^2
    P = pq[nb]  # (m, K, 2)
    w = np.where(have, 1.0 / np.maximum(var[nb], 1e-12), 0.0)
    # Pixels relative to the neighbours' centroid, over their spread: well conditioned.
    wsum = w.sum(axis=1, keepdims=True)
    c = (w[..., None] * P).sum(axis=1) / wsum
    s = np.sqrt((w * ((P - c[:, None]) ** 2).sum(axis=2)).sum(axis=1) / wsum[:, 0]) + 1e-12
    b = (P - c[:, None]) / s[:, None, None]
    wn = w * s[:, None] ** 2  # weights in those units
    a = np.broadcast_to(d, b.shape)
    sw = np.sqrt(wn)
    A = np.zeros((m, 2 * K, 9))
    A[:, 0::2, 0:2], A[:, 0::2, 2] = a, 1.0
    A[:, 0::2, 6:8], A[:, 0::2, 8] = -b[..., :1] * a, -b[..., 0]
    A[:, 1::2, 3:5], A[:, 1::2, 5] = a, 1.0
    A[:, 1::2, 6:8], A[:, 1::2, 8] = -b[..., 1:] * a, -b[..., 1]
    A *= np.repeat(sw, 2, axis=1)[..., None]
    h = np.linalg.svd(A, full_matrices=False)[2][:, -1]
    h = h / np.where(np.abs(h[:, 8:]) > 1e-12, h[:, 8:], 1e-12)
    theta = h[:, :8]
    for it in range(3):
        u = theta[:, None, 0] * a[..., 0] + theta[:, None, 1] * a[..., 1] + theta[:, None, 2]
        v = theta[:, None, 3] * a[..., 0] + theta[:, None, 4] * a[..., 1] + theta[:, None, 5]
        q = theta[:, None, 6] * a[..., 0] + theta[:, None, 7] * a[..., 1] + 1.0
        q = np.where(np.abs(q) > 1e-9, q, 1e-9)
        pu, pv = u / q, v / q
        J = np.zeros((m, K, 2, 8))
        J[..., 0, 0], J[..., 0, 1], J[..., 0, 2] = a[..., 0] / q, a[..., 1] / q, 1.0 / q
        J[..., 1, 3], J[..., 1, 4], J[..., 1, 5] = a[..., 0] / q, a[..., 1] / q, 1.0 / q
        J[..., 0, 6], J[..., 0, 7] = -pu * a[..., 0] / q, -pu * a[..., 1] / q
        J[..., 1, 6], J[..., 1, 7] = -pv * a[..., 0] / q, -pv * a[..., 1] / q
        Jw = (J * sw[..., None, None]).reshape(m, 2 * K, 8)
        N = np.matmul(Jw.transpose(0, 2, 1), Jw) + 1e-12 * np.eye(8)
        if it == 2:
            break
        e = (np.stack([pu, pv], axis=-1) - b) * sw[..., None]
        theta = theta - np.matmul(_inverse(N), np.matmul(Jw.transpose(0, 2, 1), e.reshape(m, -1, 1)))[..., 0]
    # At lattice offset (0, 0): (theta2, theta5); its Jacobian picks those parameters.
    g = np.zeros((m, 2, 8))
    g[:, 0, 2] = g[:, 1, 5] = 1.0
    C = np.matmul(np.matmul(g, _inverse(N)), g.transpose(0, 2, 1))
    pred[sel] = c + theta[:, [2, 5]] * s[:, None]
    pcov[sel] = C * s[:, None, None] ** 2
    return pred, pcov


def _worst_nearby(ij: np.ndarray, z: np.ndarray) -> np.ndarray:
    """(N,) whether each corner's z is the largest within _CHECK_RADIUS cells."""
    import cv2

    lo = ij.min(axis=0)
    table = np.zeros(tuple(ij.max(axis=0) - lo + 1), np.float32)
    table[tuple((ij - lo).T)] = z
    side = 2 * _CHECK_RADIUS + 1
    top = cv2.dilate(table, np.ones((side, side), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=0)
    return z >= top[tuple((ij - lo).T)]


def _consistent(ij: np.ndarray, pq: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """(N,) which corners agree with their neighbours and with the whole lattice."""
    n = len(ij)
    alive = np.ones(n, bool)
    if n == 0:
        return alive
    def whole_lattice():
        # The whole lattice: the worst corner too far from the homography of all goes,
        # until none is (a slipped edge row, or a corner at the lattice's rim, bends a
        # homography of its own few neighbours, not that of all). Too far: beyond
        # _CHECK_GLOBAL_SIGMAS robust standard deviations of all the corners' distances
        # (lens distortion makes them a pixel or more on real photos), and beyond
        # _CHECK_GLOBAL_CELLS of a cell and _CHECK_GLOBAL_MIN_PX.
        while alive.sum() > 4:
            sel = np.flatnonzero(alive)
            H = _fit_lattice(ij[sel], pq[sel])
            cell = _cell_px(_jacobian(H, ij[sel].astype(float)))
            off = np.linalg.norm(_apply(H, ij[sel]) - pq[sel], axis=1)
            sigma = np.sqrt(np.median(off**2) / 1.386)
            bound = np.maximum(np.maximum(_CHECK_GLOBAL_SIGMAS * sigma, _CHECK_GLOBAL_CELLS * cell),
                               _CHECK_GLOBAL_MIN_PX)
            if (off <= bound).all():
                break
            alive[sel[np.argmax(off / bound)]] = False

    pred, pcov = np.full((n, 2), np.nan), np.full((n, 2, 2), np.nan)
    stale = alive.copy()

    def judged():
        """z2 (N,) of every alive corner against its alive neighbours, which corners had
        enough of them (the window widens once where they are too few), and the distance
        (px) from the prediction. Only the `stale` predictions are computed again (those
        with a corner gone within reach)."""
        fresh, fcov = np.full((n, 2), np.nan), np.full((n, 2, 2), np.nan)
        for own_lines, radius in _CHECK_WINDOWS:
            missing = stale & alive & ~np.isfinite(fresh).all(axis=1)
            if not missing.any():
                break
            more, mcov = _neighbour_predictions(ij, pq, cov, alive, radius, missing, own_lines)
            fresh[missing], fcov[missing] = more[missing], mcov[missing]
        pred[stale], pcov[stale] = fresh[stale], fcov[stale]
        checked = alive & np.isfinite(pred).all(axis=1)
        r = np.where(checked[:, None], pq - pred, 0.0)
        total = np.where(checked[:, None, None], cov + pcov, np.eye(2))
        return np.einsum("na,nab,nb->n", r, _inverse(total), r), checked, np.linalg.norm(r, axis=1)

    while alive.sum() > 0:
        z2, checked, off = judged()
        alone = alive & ~checked
        scale = max(1.0, float(np.median(z2[checked])) / 1.386) if checked.any() else 1.0
        bad = checked & (z2 > _CHECK_CHI2 * scale) & (off > _CHECK_NEIGHBOUR_MIN_PX)
        # Far beyond the bound, several go at once, but only each the worst among its
        # neighbours: a good corner beside bad ones is predicted from them, and is judged
        # again once they are gone.
        drop = alone | (bad & (z2 > 4.0 * _CHECK_CHI2 * scale) & _worst_nearby(ij, np.where(checked, z2, 0.0)))
        if bad.any():
            drop[np.argmax(np.where(bad, z2, -np.inf))] = True
        if not drop.any():
            break
        alive &= ~drop
        # A prediction reaches _CHECK_RADIUS + 1 cells (the widened window).
        reach = np.abs(ij[:, None, :] - ij[drop][None]).max(axis=2) <= _CHECK_RADIUS + 1
        stale = alive & reach.any(axis=1)
    whole_lattice()
    return alive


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


# -- parquet: the block edges ---------------------------------------------------------

# A parquet corner is where two lattice lines cross, and each line is a block edge from
# the neighbouring corner on one side to the one on the other: a step in tone (the two
# grain directions reflect differently) with a faint dark joint on it. The step varies
# along the edge, slat by slat: each row of samples across the edge gets its own
# brightness and step (so random slat tones do not pull the line), the line one offset,
# slope, blur and joint depth. The profile is sampled +-_EDGE_ACROSS_PX across the edge
# (level px: the step's blur and a little more; wider, the grain of the slat that runs
# along the edge weighs more), in _EDGE_ROWS rows per arm from _EDGE_GAP_PX beyond the
# crossing line to as far short of the neighbouring corner.
_EDGE_ACROSS_PX = 2.0
_EDGE_SAMPLE_PX = 0.5
_EDGE_ROWS = 12
_EDGE_GAP_PX = 3.0
_EDGE_ITERATIONS = 5
# Starting blur of a step (Gaussian sigma, level px) and the range it may take.
_EDGE_BLUR_PX = 0.7
_EDGE_BLUR_RANGE_PX = (0.3, 3.0)
# A line is kept when its offset stays within this of the starting corner (level px)
# and at least half its rows lie wholly inside the image.
_EDGE_MAX_SHIFT_PX = 1.5
_EDGE_MIN_ROWS = 0.5
# The edges' estimate replaces the starting one where they agree within this many
# combined standard deviations (chi-square, 2 dof) or this many px of the level used.
_EDGE_AGREE_CHI2 = 16.0
_EDGE_AGREE_PX = 1.0
# ... where the edges' standard deviation is at most this in every direction (px of that
# level): a line that fits worse has lost its step.
_EDGE_MAX_SIGMA_PX = 1.5
# The fit's covariance (with the arms' check on the grain) is scaled by this: the median
# squared Mahalanobis distance of the benchmark's easy and moderate parquet corners was
# 2.6 without it (1.39 expected for a 2-D Gaussian): the samples are half a pixel apart,
# and the grain biases both arms of a line alike in part.
_EDGE_COVARIANCE_SCALE = 2.0
_SQRT_2PI = np.sqrt(2.0 * np.pi)


def _edge_lines(image: np.ndarray, H: np.ndarray, x: np.ndarray, family: int, noise: float) -> dict:
    """Fit the block edge of lattice line `family` (the line where coordinate `family`
    equals x's) through each corner, on the gray level image `image` (H, W) float32.

    H (N, 3, 3) maps the lattice to that level's px. The model of a row t of samples at
    offsets u across the edge (level px, along its image normal):

        I(t, u) = a_t + b_t Phi(z) + c g(z),  z = (u - d - k tau - delta sign(tau) / 2) / s

    with Phi the normal CDF (a blurred step), g = exp(-z^2 / 2) (the joint), tau the row's
    distance along the line from the corner (px). a_t and b_t are solved per row (and
    marginalized out of the covariance); d, k, delta, s and c by Gauss-Newton with
    Tukey weights. delta, the offset between the two arms, is the check on the grain:
    each arm has its own slats along the edge, and their grain pulls each arm its own
    way. Returns d, k, delta (N,), cov (N, 2, 2) of (d, k) and var_delta (N,), both from
    the residuals only, the image normal and tangent (N, 2), and ok (N,).
    """
    from scipy.special import ndtr

    n = len(x)
    other = 1 - family
    c0, J = _map(H, x[:, None, :])
    c0, J = c0[:, 0], J[:, 0]
    step = np.linalg.norm(J[:, :, other], axis=1)  # px per cell along the line
    tan = J[:, :, other] / np.maximum(step, 1e-12)[:, None]
    nrm = np.stack([-tan[:, 1], tan[:, 0]], axis=1)
    gap = np.minimum(_EDGE_GAP_PX / np.maximum(step, 1e-12), 0.3)
    frac = (np.arange(_EDGE_ROWS) + 0.5) / _EDGE_ROWS
    t = gap[:, None] + (1.0 - 2.0 * gap[:, None]) * frac[None, :]
    t = np.concatenate([t, -t], axis=1)  # (n, T) cells, both arms
    T = t.shape[1]
    pts = np.repeat(x[:, None, :], T, axis=1)
    pts[..., other] += t
    P, _ = _map(H, pts)
    tau = ((P - c0[:, None, :]) * tan[:, None, :]).sum(axis=2)  # (n, T) px along the line
    sgn = np.sign(t)
    u = np.arange(-_EDGE_ACROSS_PX, _EDGE_ACROSS_PX + 1e-9, _EDGE_SAMPLE_PX)
    base = c0[:, None, :] + tau[..., None] * tan[:, None, :]
    S = base[:, :, None, :] + u[None, None, :, None] * nrm[:, None, None, :]  # (n, T, U, 2)
    hgt, wid = image.shape[:2]
    inside = ((S[..., 0] >= 0) & (S[..., 0] <= wid - 1)
              & (S[..., 1] >= 0) & (S[..., 1] <= hgt - 1)).all(axis=2)  # whole rows
    values = _sample(image, S)[..., 0].astype(float)  # (n, T, U)
    w0 = np.broadcast_to(inside[..., None], values.shape).astype(float)
    w = w0
    theta = np.zeros((n, 5))  # d, k, delta, s, c
    theta[:, 3] = _EDGE_BLUR_PX
    for it in range(_EDGE_ITERATIONS + 1):
        d, k, dl, s, c = (theta[:, i, None, None] for i in range(5))
        z = (u[None, None, :] - d - k * tau[..., None] - 0.5 * dl * sgn[..., None]) / s
        g = np.exp(-0.5 * z * z)
        Phi = ndtr(z)
        # The rows' brightness and step for this theta (weighted least squares).
        r = values - c * g
        s0, s1, s11 = w.sum(axis=2), (w * Phi).sum(axis=2), (w * Phi * Phi).sum(axis=2)
        y0, y1 = (w * r).sum(axis=2), (w * Phi * r).sum(axis=2)
        det = s0 * s11 - s1 * s1
        det = np.where(det > 1e-12 * np.maximum(s0 * s11, 1e-30), det, np.inf)
        a = ((s11 * y0 - s1 * y1) / det)[..., None]
        b = ((s0 * y1 - s1 * y0) / det)[..., None]
        e = values - a - b * Phi - c * g
        if it > 0:
            # Tukey's biweight: rows crossing a skirting, a chair leg or another block's
            # edge lose their weight.
            e2 = _weighted_median((e * e).reshape(n, -1), w0.reshape(n, -1))
            spread = np.sqrt(e2 / 0.455 + (2.0 * noise) ** 2)
            q = e / (_TUKEY_C * spread[:, None, None])
            w = w0 * np.where(np.abs(q) < 1.0, (1.0 - q * q) ** 2, 0.0)
        # d model / d z, then the model's derivatives in theta.
        dz = (b * g / _SQRT_2PI - c * z * g) / s
        Jm = np.stack([-dz, -dz * tau[..., None], -0.5 * dz * sgn[..., None], -dz * z, g], axis=-1)
        L = np.stack([np.ones_like(Phi), Phi], axis=-1)  # (n, T, U, 2)
        Jw = Jm * w[..., None]
        # The normal equations' blocks as matrix products (einsum's own loops cost
        # several times more here): Ntt sums over the rows t and offsets u, Ntl and
        # Nll over u, per row.
        Ntt = np.matmul(Jw.reshape(n, -1, 5).transpose(0, 2, 1), Jm.reshape(n, -1, 5))
        Ntl = np.matmul(Jw.transpose(0, 1, 3, 2), L)  # (n, T, 5, 2)
        Nll = np.matmul((L * w[..., None]).transpose(0, 1, 3, 2), L)  # (n, T, 2, 2)
        Nll += np.eye(2) * 1e-9
        Ninv = np.linalg.inv(Nll)
        Sm = Ntt - np.matmul(np.matmul(Ntl, Ninv), Ntl.transpose(0, 1, 3, 2)).sum(axis=1)
        Sm += np.eye(5) * (1e-9 * np.trace(Sm, axis1=1, axis2=2)[:, None, None] + 1e-30)
        Sinv = _inverse(Sm)
        if it == _EDGE_ITERATIONS:
            break
        gradient = np.matmul(Jw.reshape(n, -1, 5).transpose(0, 2, 1), e.reshape(n, -1, 1))
        delta = np.matmul(Sinv, gradient)[..., 0]
        delta[:, :3] = np.clip(delta[:, :3], -0.5, 0.5)
        delta[:, 1] = np.clip(delta[:, 1], -0.05, 0.05)
        delta[:, 3] = np.clip(delta[:, 3], -0.3, 0.3)
        theta += delta
        theta[:, 3] = np.clip(theta[:, 3], *_EDGE_BLUR_RANGE_PX)
    # The residual variance per sample (the rows' two parameters and theta's five used up).
    dof = np.maximum(w.sum(axis=(1, 2)) - 2.0 * (w.sum(axis=2) > 0).sum(axis=1) - 5.0, 1.0)
    var = (w * e * e).sum(axis=(1, 2)) / dof
    finite = np.isfinite(theta).all(axis=1) & np.isfinite(Sm).all(axis=(1, 2))
    smallest = np.zeros(n)
    smallest[finite] = np.linalg.eigvalsh(Sm[finite, :3, :3])[:, 0]
    ok = (finite & (inside.mean(axis=1) >= _EDGE_MIN_ROWS) & (np.abs(theta[:, 0]) <= _EDGE_MAX_SHIFT_PX)
          & (smallest > 0))
    return {"d": theta[:, 0], "k": theta[:, 1], "delta": theta[:, 2], "blur": theta[:, 3],
            "cov": Sinv[:, :2, :2] * var[:, None, None], "var_delta": Sinv[:, 2, 2] * var,
            "normal": nrm, "tangent": tan, "corner": c0, "ok": ok}


def _edge_corners(pyr: _Pyramid, H: np.ndarray, x: np.ndarray,
                  level: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Parquet corners where their two block edges cross (_edge_lines on each), on
    pyramid level `level` of the plain gray image; H (N, 3, 3) or (3, 3) maps the
    lattice to level-0 px, x (N, 2) are the starting lattice positions.

    Returns pq (N, 2) and cov (N, 2, 2) in level-0 px, and ok (N,). The grain along an
    edge pulls its two arms apart about as much as it pulls the line, so the arms'
    offset delta sets the covariance: the fit's, times the image's median of
    delta^2 / var(delta) over the median of a chi-square of 1 dof (0.455, at least 1);
    plus, for each line, a quarter of its own delta^2 beyond that (averaged with the
    image's mean of the same), all times _EDGE_COVARIANCE_SCALE.
    """
    n = len(x)
    if n == 0:
        return np.zeros((0, 2)), np.zeros((0, 2, 2)), np.zeros(0, bool)
    scale = 2.0**-level
    Hl = np.broadcast_to(np.asarray(H, float), (n, 3, 3)).copy()
    Hl[:, :2, :] *= scale
    image = pyr.level(level)
    lines = [_edge_lines(image, Hl, x, f, pyr.level_noise(level)) for f in (0, 1)]
    c0 = lines[0]["corner"]
    # Line f: n_f . (p - c0) = d_f + k_f t_f . (p - c0); the corner solves both.
    A = np.stack([ln["normal"] - ln["k"][:, None] * ln["tangent"] for ln in lines], axis=1)
    ok = lines[0]["ok"] & lines[1]["ok"] & (np.abs(np.linalg.det(A)) > 0.1)
    A[~ok] = np.eye(2)
    Ainv = np.linalg.inv(A)
    shift = np.einsum("nab,nb->na", Ainv, np.stack([ln["d"] for ln in lines], axis=1))
    z2 = np.concatenate([ln["delta"][ok] ** 2 / np.maximum(ln["var_delta"][ok], 1e-30) for ln in lines])
    inflation = max(float(np.median(z2)) / 0.455, 1.0) if len(z2) else 1.0
    cov = np.zeros((n, 2, 2))
    for f, ln in enumerate(lines):
        col = Ainv[:, :, f]
        along = (ln["tangent"] * shift).sum(axis=1)
        Jf = np.stack([col, col * along[:, None]], axis=2)  # d corner / d (d_f, k_f)
        cov += inflation * (Jf @ ln["cov"] @ Jf.transpose(0, 2, 1))
        excess = np.maximum(ln["delta"] ** 2 - inflation * ln["var_delta"], 0.0)
        pooled = float(np.median(excess[ok])) / 0.455 if ok.any() else 0.0
        cov += col[:, :, None] * col[:, None, :] * (0.125 * (excess + pooled))[:, None, None]
    return (c0 + shift) / scale, cov * (_EDGE_COVARIANCE_SCALE / scale**2), ok & np.isfinite(shift).all(axis=1)


def _choose_edges(pq_e, cov_e, ok_e, pq, cov, agree_px, max_sigma_px):
    """Each parquet corner's edge estimate (_edge_corners: pq_e (N, 2), cov_e (N, 2, 2),
    ok_e (N,), level-0 px) where it was fitted, states a standard deviation under
    `max_sigma_px` in every direction (an edge that fits worse has lost its step) and
    agrees with the starting estimate (pq, cov): within _EDGE_AGREE_CHI2 of their
    combined covariance, or within `agree_px` (the grain's covariance is too small by a
    factor of a few where the grain is coarse). Else the starting estimate. Returns pq,
    cov and which corners took the edges' (N,)."""
    diff = pq_e - pq
    finite = ok_e & np.isfinite(diff).all(axis=1) & np.isfinite(cov_e).all(axis=(1, 2))
    chi2 = np.full(len(pq), np.inf)
    largest = np.full(len(pq), np.inf)
    chi2[finite] = np.einsum("na,nab,nb->n", diff[finite], _inverse(cov_e[finite] + cov[finite]), diff[finite])
    largest[finite] = np.linalg.eigvalsh(cov_e[finite])[:, 1]
    use = (finite & ((chi2 <= _EDGE_AGREE_CHI2) | (np.linalg.norm(diff, axis=1) <= agree_px))
           & (largest <= max_sigma_px**2))
    pq, cov = pq.copy(), cov.copy()
    pq[use], cov[use] = pq_e[use], cov_e[use]
    return pq, cov, use


# An edge estimate turned down by _choose_edges may still come back (_rescue_edges)
# if its standard deviation is at most this in every direction (px of the level used):
# four times _EDGE_MAX_SIGMA_PX. Those the suite's parquet renders bring back state 1.5
# to 5.4 px (their arms disagree by a pixel or two); beyond, the lines have lost their
# step (01-parquet-easy: 25 px, a corner 5 px from the frame, one arm left), and an
# estimate stated to tens of px would only take the corner out of the fit.
_EDGE_RESCUE_MAX_SIGMA_PX = 6.0


def _rescue_edges(ij, pq, cov, chosen, pq_e, cov_e, ok_e, max_sigma_px):
    """The edge estimates _choose_edges turned down (standard deviation over its limit,
    or too far from the starting estimate) that the lattice prefers: where the
    homography of the neighbours that took theirs (_neighbour_predictions) predicts the
    corner nearer the edges' estimate than the starting one, the edges' estimate and
    its own covariance replace the starting ones (a choice between the corner's own
    two estimates: the neighbours' positions are not mixed into it). On
    13-parquet-easy the two corners brought back had starting estimates (the grain's
    field) 1.0 and 1.4 px off, stated to 0.5 and 1.5 px; their edges' are 0.3 px off,
    stated to 1.6 and 2.7 px (the arms disagree). ij (N, 2) lattice nodes; pq, cov,
    chosen as _choose_edges returns them; pq_e, cov_e, ok_e as _edge_corners does
    (level-0 px); only edges whose standard deviation is under `max_sigma_px` (level-0
    px) in every direction come back. Returns pq, cov, chosen."""
    rest = ~chosen & ok_e & np.isfinite(pq_e).all(axis=1) & np.isfinite(cov_e).all(axis=(1, 2))
    rest[rest] = np.linalg.eigvalsh(cov_e[rest])[:, 1] <= max_sigma_px**2
    if not rest.any():
        return pq, cov, chosen
    pred, _ = _neighbour_predictions(ij, pq, cov, chosen, _CHECK_RADIUS, which=rest)
    take = rest & np.isfinite(pred).all(axis=1)
    take[take] = np.linalg.norm(pq_e[take] - pred[take], axis=1) < np.linalg.norm(pq[take] - pred[take], axis=1)
    pq, cov = pq.copy(), cov.copy()
    pq[take], cov[take] = pq_e[take], cov_e[take]
    return pq, cov, chosen | take


def _start_inflation(ij: np.ndarray, pq: np.ndarray, cov: np.ndarray) -> float:
    """The factor (at least 1) that the corners' covariances (pq (N, 2), cov (N, 2, 2),
    level-0 px, at lattice nodes ij (N, 2)) need for their distances from their
    neighbours' predictions (_neighbour_predictions, off their own lines) to have the
    median squared Mahalanobis distance of a 2-D Gaussian. On parquet the gray image's
    symmetry is biased by the slats' random tones, which its fit's residuals do not show
    (05-parquet-moderate: 20 times too confident); the parquet edges' covariances, set on
    their own arms, replace most of them, and a corner that keeps the symmetry's must
    not claim to be 20 times better than its neighbours."""
    pred, pcov = _neighbour_predictions(ij, pq, cov, np.ones(len(ij), bool), _CHECK_RADIUS, own_lines=False)
    checked = np.isfinite(pred).all(axis=1)
    if checked.sum() < MIN_CORNERS:
        return 1.0
    r = pq[checked] - pred[checked]
    z2 = np.einsum("na,nab,nb->n", r, _inverse(cov[checked] + pcov[checked]), r)
    return max(1.0, float(np.median(z2)) / _CHI2_2_MEDIAN)


# The median of a chi-square of 2 degrees of freedom.
_CHI2_2_MEDIAN = 1.386


# Covariances from the symmetry fit are scaled by this and get this floor (px^2) added:
# interpolation and aliasing leave errors of about a hundredth of a pixel that no
# residual shows, and the samples of the orientation field are far from independent
# (it is smoothed over a few px, the samples are half a px apart): its scale makes the
# median squared Mahalanobis distance of parquet corners near that of a 2-D Gaussian on
# the benchmark's renders (benchmarks/bench_detect.py; 1.39 expected, 30 to 200 before).
# The gray feature's scaled covariance is the one detect_grid's tests use; the one it
# states counts the pixels the samples read (_pixel_sandwich): with the samples taken for
# independent, "hard" corners were 2 to 4 times more scattered than it said.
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
    # Both components of the double-angle field: a lattice turned 45 degrees in the
    # image has its grain all in the second.
    a = _sample(o, _apply(H, centres) * scale)
    b = _sample(o, _apply(H, centres + [1.0, 0.0]) * scale)
    return float(-(a * b).sum() / max(0.5 * ((a * a).sum() + (b * b).sum()), 1e-12))


# A grid whose neighbouring cells' orientations anticorrelate by more than this is
# parquet; tile and board squares have no grain.
_PARQUET_ALTERNATION = 0.3


def _kind(pyr, lattice: _Lattice, H, ij) -> str:
    """"checkerboard" for a printed board's X-corners, "parquet" where the grain turns
    from cell to cell or the cells alternate in tone without X-corners, "tiles"
    otherwise."""
    if lattice.x_corners:
        return "checkerboard"
    if lattice.feature.kind == "orientation" or _grain_alternation(pyr, H, ij) > _PARQUET_ALTERNATION:
        return "parquet"
    if lattice.feature.model == "ridge":
        return "tiles"
    # Cells that alternate in tone without being a printed board's X-corners (_grow:
    # their step under _BOARD_STEP, or not X-corners throughout): a parquet whose
    # grain the image does not resolve but whose sheen alternates with it.
    return "parquet" if lattice.templates.alternating() else "tiles"


# Refinement windows reach at most this far (level px) at each level.
_WINDOW_RADIUS_PX = 8.0
# Corners nearer the frame's edge than this (px) are left out.
_EDGE_PX = 1.5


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
            + f" ({diagnostics.get('hypotheses', 0)} line-family hypotheses and "
            f"{diagnostics.get('candidates', 0)} candidate corners examined; "
            f"at least {MIN_CORNERS} corners in a lattice of {MIN_LINES} x {MIN_LINES} lines are needed)",
            found=found, expected=MIN_CORNERS,
        )
    t = time.perf_counter()
    feat = best.feature.with_lattice(best.H)
    x0 = _to_lattice(best.H, best.pq)
    # The orientation field exists from its base level up (finer levels of a large
    # photo would cost seconds for a grain the base level already resolves).
    final = _final_level(feat)
    if feat.kind == "orientation" and feat.base > 0:
        # A large photo's grain was measured on a coarser level; the corners are
        # finished one level finer, that level's field computed around them only.
        final = feat.base - 1
        feat = feat.with_windows(final, best.pq, radius=_WINDOW_RADIUS_PX + 2.0)
    # (The lines' presence, a test of growth, is not asked for here.)
    ref = _refine_fine(feat, best.H, x0, uncertainty_px=1.0, final_level=final, radius=_WINDOW_RADIUS_PX,
                       foreign_edges=True, polarity=_ridge_polarity(feat, best.H, x0), presence=False,
                       pixel_noise=feat.kind == "gray")
    keep = ref.ok & np.isfinite(ref.pq).all(axis=1) & (np.linalg.norm(ref.x - x0, axis=1) <= settings.max_growth_shift_cells)
    if best.x_corners:
        keep &= _x_corners(pyr, best.H, x0)
    # A corner at the frame's edge has its window cut in half, and may be one whose true
    # place is just outside.
    height, width = shape[:2]
    keep &= ((ref.pq[:, 0] >= _EDGE_PX) & (ref.pq[:, 0] <= width - 1 - _EDGE_PX)
             & (ref.pq[:, 1] >= _EDGE_PX) & (ref.pq[:, 1] <= height - 1 - _EDGE_PX))
    ij, pq, cov = best.ij[keep], ref.pq[keep], ref.cov[keep] * _COVARIANCE_SCALE[feat.kind]
    cov = cov + _COVARIANCE_FLOOR_PX2 * np.eye(2)
    # The covariances stated: from the pixels' noise (_pixel_sandwich) for the gray
    # feature's corners; the tests below keep the fit's own (they were tuned on it).
    stated = None
    if feat.kind == "gray":
        stated = ref.cov_pixels[keep] + _COVARIANCE_FLOOR_PX2 * np.eye(2)
        stated = np.where(np.isfinite(stated).all(axis=(1, 2))[:, None, None], stated, cov)
    chosen = np.zeros(len(ij), bool)
    if _kind(pyr, best, best.H, best.ij) == "parquet":
        stated = None  # (the parquet's edge covariances and inflation are tuned as they are)
        # Parquet: its block edges locate the corners better than the grain's field
        # (smoothed over a few px) or the gray image's symmetry (biased by the random
        # tones of the slats); the edges' estimate replaces the other where they agree.
        pq_e, cov_e, ok_e = _edge_corners(pyr, best.H, ref.x[keep], final)
        cov_e = cov_e + _COVARIANCE_FLOOR_PX2 * np.eye(2)
        cov = cov * _start_inflation(ij, pq, cov)
        start_pq, start_cov = pq, cov
        pq, cov, chosen = _choose_edges(pq_e, cov_e, ok_e, pq, cov,
                                        _EDGE_AGREE_PX * 2.0**final, _EDGE_MAX_SIGMA_PX * 2.0**final)
        pq, cov, chosen = _rescue_edges(ij, pq, cov, chosen, pq_e, cov_e, ok_e,
                                        _EDGE_RESCUE_MAX_SIGMA_PX * 2.0**final)
    consistent = _consistent(ij, pq, cov)
    back = chosen & ~consistent
    if back.any():
        # An edge estimate its neighbours reject (a line that locked onto a slat's joint
        # or lost its step) gives way to the starting estimate, which is checked again.
        pq, cov = pq.copy(), cov.copy()
        pq[back], cov[back] = start_pq[back], start_cov[back]
        chosen &= ~back
        consistent = _consistent(ij, pq, cov)
    diagnostics["edge_corners"] = int((chosen & consistent).sum())
    diagnostics["dropped_inconsistent"] = int((~consistent).sum())
    ij, pq, cov = ij[consistent], pq[consistent], (cov if stated is None else stated)[consistent]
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
    kind = _kind(pyr, best, H, ij)
    diagnostics.update({"corners": len(ij), "feature": feat.kind, "rounds": int(best.rounds),
                        "x_corners": bool(best.x_corners),
                        "time_total_s": time.perf_counter() - start})
    return GridCorners(
        image_shape=shape, source=source, image_pq=pq[order], grid_ij=grid_ij[order],
        covariance=cov[order], kind=kind, grid_map=ProjectiveMap.from_matrix(H_grid),
        residual_rms_px=residual, diagnostics=diagnostics,
    )
