"""The image as detection sees it: gray input, its pyramid, the features refined on
(gray, ridge, the grain's orientation field) and bilinear sampling.
"""

from __future__ import annotations

import os

import numpy as np

from ..errors import InputError
from ..images import read_image
from . import MIN_IMAGE_SIDE_PX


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
        gray = array.astype(np.float32) * np.float32(1.0 / _integer_white(array))
    else:
        gray = array.astype(np.float32)
        if not np.isfinite(gray).all():
            raise InputError("image has NaN or infinite pixel values")
    if gray.ndim == 3:
        # Equal channel weights: the result does not depend on RGB or BGR order.
        gray = cv2.transform(gray[:, :, :3], np.full((1, 3), 1.0 / 3.0, np.float32))
    return np.ascontiguousarray(gray), shape, source


def _integer_white(array: np.ndarray) -> float:
    """White of an integer image: its type's largest value for uint8 and uint16 (what
    image files hold); for other integer types (an array built from a list is int64),
    255 or 65535, whichever holds the values, as 8- or 16-bit data."""
    if array.dtype in (np.uint8, np.uint16):
        return float(np.iinfo(array.dtype).max)
    low, high = int(array.min()), int(array.max())
    if low < 0 or high > 65535:
        raise InputError(f"integer pixel values must lie in 0..255 or 0..65535, got {low}..{high}")
    return 255.0 if high <= 255 else 65535.0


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
        self._tensors: dict = {}
        # What several steps of one detection compute from the pyramid alike (the
        # saddles of the gray image, _candidates), by key.
        self.shared: dict = {}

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

    def structure_tensor(self, l: int, rho: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """_structure_tensor of level l (at its noise), computed once per level and rho
        (the orientation field, and the lattice frame's of every lattice tried, share
        it); read-only float32 images."""
        rho = _RHO_PX if rho is None else rho
        if (l, rho) not in self._tensors:
            self._tensors[l, rho] = _structure_tensor(self.level(l), self.level_noise(l), rho)
            for a in self._tensors[l, rho]:
                a.setflags(write=False)
        return self._tensors[l, rho]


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


def _orientation_field(F: np.ndarray, noise: float, rho: float = _RHO_PX,
                       tensor=None) -> tuple[np.ndarray, np.ndarray]:
    """The double-angle orientation field (o1, o2) = (j_pp - j_qq, 2 j_pq) of the unit
    gradients: coherence times (cos 2t, sin 2t), times the textured fraction. `tensor`:
    F's _structure_tensor at rho, if already computed."""
    jpp, jpq, jqq = _structure_tensor(F, noise, rho) if tensor is None else tensor
    return jpp - jqq, 2.0 * jpq


def _lattice_orientation(F: np.ndarray, noise: float, H: np.ndarray, scale: float,
                         origin=(0, 0), tensor=None) -> np.ndarray:
    """Orientation in the lattice frame: (T_ii - T_jj) / (T_ii + T_jj + floor), where T is
    the structure tensor of the gradient with respect to lattice coordinates (i, j).

    A parquet block whose grain runs along i gives +coherence, one along j -coherence,
    whatever the perspective: the field is a checkerboard symmetric about each corner.
    `H` maps the lattice to level-0 px; F is at a level whose px are `scale` level-0 px,
    and its pixel (0, 0) is that level's pixel `origin` (p, q) (F may be a crop);
    `tensor`: F's _structure_tensor, if already computed.
    """
    jpp, jpq, jqq = _structure_tensor(F, noise) if tensor is None else tensor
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
    # Every step below is per pixel: computed in blocks of rows, whose temporaries stay
    # in the cache (the whole image's are float64, a few MB each), with the same result.
    rows = max(1, _ORIENTATION_BLOCK_PX // wid)
    out = np.empty((hgt, wid), np.float32)
    for r0 in range(0, hgt, rows):
        r1 = min(r0 + rows, hgt)
        out[r0:r1] = _lattice_orientation_rows(jpp[r0:r1], jpq[r0:r1], jqq[r0:r1], p, q[r0:r1], H, Hi, scale)
    return out


# _lattice_orientation's blocks of rows hold about this many pixels.
_ORIENTATION_BLOCK_PX = 16384


def _lattice_orientation_rows(jpp, jpq, jqq, p, q, H, Hi, scale) -> np.ndarray:
    """_lattice_orientation of a block of rows: jpp, jpq, jqq (h, W) the structure
    tensor there, p (1, W) and q (h, 1) the pixels' level-0 coordinates, Hi = H^-1."""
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
                tensor = self.pyr.structure_tensor(l)
                if self.H is None:
                    out = np.dstack(_orientation_field(F, self.pyr.level_noise(l), tensor=tensor))
                else:
                    out = _lattice_orientation(F, self.pyr.level_noise(l), self.H, 2.0**l,
                                               tensor=tensor)[:, :, None]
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
    return _sample_columns(image, pq[..., 0], pq[..., 1])


def _sample_columns(image: np.ndarray, p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """_sample at the points whose coordinates are p and q (...), apart; the result has
    shape (..., channels)."""
    import cv2

    shape = p.shape
    n = p.size
    if 0 < n <= _REMAP_ROW_MAX:
        # One row of maps: no padding to fill, and no threads to start for a few
        # thousand samples (remap spreads rows over threads); the same samples.
        out = cv2.remap(image, p.reshape(1, n).astype(np.float32), q.reshape(1, n).astype(np.float32),
                        cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return out.reshape(*shape, 1 if out.ndim == 2 else out.shape[2])
    # cv2.remap takes maps of at most 32767 columns: sample a (rows, 1024) block.
    cols = 1024
    rows = -(-n // cols)
    maps = np.zeros((2, rows * cols), np.float32)
    maps[0, :n] = p.ravel()
    maps[1, :n] = q.ravel()
    out = cv2.remap(
        image,
        maps[0].reshape(rows, cols),
        maps[1].reshape(rows, cols),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )
    channels = 1 if out.ndim == 2 else out.shape[2]
    return out.reshape(rows * cols, channels)[:n].reshape(*shape, channels)


# _sample_columns samples up to this many points in one row of maps (cv2.remap takes
# maps of at most 32767 columns).
_REMAP_ROW_MAX = 16384


def _final_level(feat: _Feature) -> int:
    """The finest level corners are refined at: one finer than the candidates' level of
    an image over 1024 px (a 12 MP photo's level 1 locates a corner to hundredths of its
    pixels; level 0 would cost seconds for the whole image's derivatives); the
    orientation field's base level (where the grain is measured: at 12 MP a block is
    100 px wide or more there)."""
    return feat.base if feat.kind == "orientation" else max(_first_level(feat.pyr) - 1, 0)


# Seeds are sought at the finest level at most this many px wide and high.
_SEED_IMAGE_PX = 1024.0


def _first_level_of(shape) -> int:
    """The finest level, of an image of `shape`, at most _SEED_IMAGE_PX wide and high."""
    return max(0, int(np.ceil(np.log2(max(shape[:2]) / _SEED_IMAGE_PX))))


def _first_level(pyr: _Pyramid) -> int:
    """The finest level seeds are sought at (_first_level_of)."""
    return _first_level_of(pyr.shape(0))
