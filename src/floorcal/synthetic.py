"""Synthetic floor photos with exact ground truth: cameras, floor patterns, scenes.

The floor frame is floorcal's (x forward, y to the left, z up, in floor units); the
camera frame is OpenCV's (X right, Y down, Z along the optical axis); pixels follow
OpenCV (integer values are pixel centres, p to the right, q down).

:func:`render` draws what a phone or robot camera would save when it looks at a floor
laid in a lattice of `spacing` (square tiles with grout lines, chessboard parquet, a
printed checkerboard lying on another floor, or planks with staggered joints, which
have no lattice), and returns it with its exact ground truth: the floor-to-image map and
every lattice corner in the frame with its index, visibility and occlusion.

How the image is made
---------------------
*Geometry.* Every surface is a plane: the floor, a wall, the ceiling, the faces of the
furniture. For a plane with homography ``H`` (plane coordinates to pixels, scaled so that
its third row gives the depth), each pixel centre (p, q) is mapped back by ``H^-1`` to the
plane point it sees, and the pattern is evaluated there analytically. Nothing is
resampled, so the image is geometrically exact: a lattice corner lies where
``floor_map.to_image`` puts it, to floating-point precision.

*Antialiasing by exact prefiltering.* A camera pixel integrates light over its area
through an optical point-spread function (PSF). The renderer models the PSF as one
Gaussian per pixel whose variance is the pixel box's (1/12 px^2), the lens blur's and
the defocus at the depth the pixel sees. Each pattern is a sum and product of
piecewise-constant functions of floor-linear coordinates (x = i*spacing lines, board
and rug edges) and sinusoids (wood grain, texture). At each pixel the map is linearized
(its Jacobian takes the PSF to a Gaussian footprint on the floor), and each ingredient is
filtered in closed form: an edge becomes Phi(d / sigma) with d its floor distance and
sigma the footprint's width across it, a band the difference of two, a sinusoid is
attenuated by exp(-2 pi^2 f^2 sigma^2). The edge's 50 % level lies exactly on the true
line, and the filtered pattern keeps the point symmetry of an X-corner, so saddle
detectors centre on the truth. Where lattice lines come closer than the footprint (far
rows near the horizon) the filtered pattern fades to its mean instead of aliasing.
Phi is approximated to 2e-4 by an odd-symmetric tanh formula in float32 (many times
faster than ``scipy.special.ndtr``). ``supersample=k`` also averages k x k sub-pixel
samples, each filtered with the sub-pixel box; it serves as a brute-force reference.

*Photometry.* Surfaces are Lambertian, lit by a smooth gradient (a window) and a lamp
pool, with soft shadows under furniture; glossy floors also mirror the ceiling's light
panels, blurred by the surface's roughness and weighted by Schlick's Fresnel term, so
highlights grow at grazing angles and may saturate. The linear radiance then goes
through vignetting (cos^4-like falloff), exposure, sensor noise (Gaussian approximation
of shot noise plus read noise, in electrons), the sRGB curve, 8-bit quantization and,
optionally, JPEG compression by OpenCV. The presets named in :data:`DIFFICULTIES` set these:
"easy" is clean, "moderate" a decent phone photo, "hard" dim, noisy, blurred and
strongly compressed; :func:`scene_suite` also gives "hard" scenes low, grazing views.

*Scene.* An optional wall (with a skirting board) stands on a floor line; the ceiling
is above; furniture (chairs: four legs and a seat; poles with a round foot) are convex
vertical prisms projected with the 3-D camera; a rug is a textured floor rectangle.
Everything not given in ``**options`` is drawn from `seed`, one independent random
stream per part of the scene, and the resolved values are kept in ``Render.options``,
so that ``render(camera, pattern, spacing, seed=seed, **r.options)`` draws the same
image.
"""

from __future__ import annotations

import copy
import hashlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ._arrays import as_positive
from ._hull import convex_hull_indices
from .errors import InputError
from .projective import ProjectiveMap
from .units import METRES_PER_UNIT, check_unit

# Floor axes expressed in the camera frame of a level camera looking along +x:
# camera X (right) = -floor y, camera Y (down) = -floor z, camera Z = floor x.
_LEVEL = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


def _rotation(axis: int, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    i, j = [k for k in range(3) if k != axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


@dataclass(frozen=True)
class Camera:
    """A distortion-free pinhole camera above the floor.

    Parameters
    ----------
    height : float
        Height of the projection centre above the floor, floor units.
    pitch_deg : float
        Angle of the optical axis below the horizontal, degrees (0 looks level,
        90 straight down).
    focal_px : float
        Focal length, pixels.
    size : (width, height)
        Image size, pixels.
    yaw_deg : float
        Turn of the optical axis to the left of the floor's x axis, degrees.
    roll_deg : float
        Rotation of the image about the optical axis, degrees (positive turns the
        image content counter-clockwise).
    x, y : float
        Floor point below the projection centre, floor units.
    """

    height: float
    pitch_deg: float
    focal_px: float
    size: tuple[int, int]
    yaw_deg: float = 0.0
    roll_deg: float = 0.0
    x: float = 0.0
    y: float = 0.0

    @property
    def K(self) -> np.ndarray:
        """Intrinsic matrix, principal point at the image centre."""
        width, height = self.size
        return np.array(
            [
                [self.focal_px, 0.0, (width - 1) / 2.0],
                [0.0, self.focal_px, (height - 1) / 2.0],
                [0.0, 0.0, 1.0],
            ]
        )

    @property
    def R_camera_floor(self) -> np.ndarray:
        """Rotation taking floor-frame vectors to camera-frame vectors."""
        yaw = _rotation(2, np.radians(self.yaw_deg))  # about floor z (up): turn left
        pitch = _rotation(0, np.radians(self.pitch_deg))  # about camera X: tilt down
        roll = _rotation(2, -np.radians(self.roll_deg))  # about camera Z
        return roll @ pitch @ _LEVEL @ yaw.T

    @property
    def centre(self) -> np.ndarray:
        """Projection centre in the floor frame."""
        return np.array([self.x, self.y, self.height])

    def floor_map(self) -> ProjectiveMap:
        """The exact floor-to-image map of this camera."""
        R = self.R_camera_floor
        t = -R @ self.centre
        H = self.K @ np.column_stack([R[:, 0], R[:, 1], t])
        return ProjectiveMap.from_matrix(H)

    def project(self, points_xyz) -> np.ndarray:
        """Pixels of 3-D points (..., 3) in the floor frame; NaN behind the camera."""
        X = np.asarray(points_xyz, dtype=float)
        camera = (X - self.centre) @ self.R_camera_floor.T
        with np.errstate(divide="ignore", invalid="ignore"):
            pq = (camera @ self.K.T)[..., :2] / camera[..., 2:3]
        pq[camera[..., 2] <= 0] = np.nan
        return pq

    @classmethod
    def random(cls, rng=None, size=(640, 480), unit_per_metre: float = 100.0) -> Camera:
        """A realistic floor camera: a robot's or a hand-held phone's.

        Height 0.2 to 1.6 m, pitch 25 to 70 degrees down, horizontal field of view 50 to
        90 degrees, yaw within +-10 and roll within +-5 degrees.

        Parameters
        ----------
        rng : numpy.random.Generator or int, optional
        size : (width, height), pixels
        unit_per_metre : float
            Floor units per metre (100 for cm).
        """
        rng = np.random.default_rng(rng)
        fov = np.radians(rng.uniform(50.0, 90.0))
        return cls(
            height=rng.uniform(0.2, 1.6) * unit_per_metre,
            pitch_deg=rng.uniform(25.0, 70.0),
            focal_px=size[0] / 2.0 / np.tan(fov / 2.0),
            size=tuple(size),
            yaw_deg=rng.uniform(-10.0, 10.0),
            roll_deg=rng.uniform(-5.0, 5.0),
        )


# ---------------------------------------------------------------------------------------
# The renderer
# ---------------------------------------------------------------------------------------

#: The floor patterns :func:`render` draws. "planks" has no lattice (a case to refuse).
PATTERNS = ("tiles", "parquet", "checkerboard", "planks")

#: The difficulty presets, from clean to dim, noisy and blurred.
DIFFICULTIES = ("easy", "moderate", "hard")

# Photometric presets, every entry an option of render(). Blur in px (standard deviations
# of Gaussians; defocus_px is the defocus at infinite depth), lighting and highlights
# are dimensionless strengths, full_well is the electrons a white surface collects at
# exposure 1 (None: no sensor noise), read_noise is in electrons.
_PHOTOMETRY = {
    "easy": {
        "optics_blur_px": 0.3,
        "defocus_px": 0.0,
        "vignetting": 0.0,
        "lighting": 0.05,
        "highlights": 0.0,
        "exposure": 1.0,
        "full_well": None,
        "read_noise": 0.0,
        "jpeg_quality": None,
    },
    "moderate": {
        "optics_blur_px": 0.45,
        "defocus_px": 0.6,
        "vignetting": 0.3,
        "lighting": 0.3,
        "highlights": 0.6,
        "exposure": 0.85,
        "full_well": 2500.0,
        "read_noise": 3.0,
        "jpeg_quality": 90,
    },
    "hard": {
        "optics_blur_px": 0.6,
        "defocus_px": 1.4,
        "vignetting": 0.6,
        "lighting": 0.5,
        "highlights": 1.0,
        "exposure": 0.45,
        "full_well": 600.0,
        "read_noise": 5.0,
        "jpeg_quality": 75,
    },
}

# Scene presets by difficulty: chance of a wall, chance of a rug, furniture count range.
_SCENE_PRESETS = {
    "easy": (0.5, 0.0, (0, 0)),
    "moderate": (0.5, 0.35, (0, 1)),
    "hard": (0.5, 0.5, (1, 2)),
}

_GENERAL_OPTIONS = {"color": True, "supersample": 1, "min_step_px": 3.0, "resolvable_sigmas": 3.0,
                    "noise_seed": None}
_SCENE_OPTIONS = ("wall", "furniture", "rug", "lights")
_MATERIAL_OPTIONS = {
    "tiles": (
        "grout_width",
        "tile_colour",
        "grout_colour",
        "tile_variation",
        "missing_grout",
        "gloss",
    ),
    "parquet": (
        "slats",
        "joint_width",
        "joint_darkness",
        "wood_colour",
        "block_contrast",
        "sheen",
        "gloss",
    ),
    "checkerboard": ("board", "gloss"),
    "planks": ("plank_length", "joint_width", "joint_darkness", "wood_colour", "gloss"),
}

# Independent random streams, one per part of the scene: fixing one part in **options
# leaves the others as they were.
_STREAMS = {
    "material": 1,
    "wall": 2,
    "furniture": 3,
    "rug": 4,
    "lights": 5,
    "noise": 6,
    "texture": 7,
}

# Lattice corners whose neighbouring grid lines come closer than this in the image are
# not listed at all (near the horizon there are infinitely many).
_MIN_LISTED_STEP_PX = 1.0
# Pixels are shaded in blocks of about this many, to bound memory on 12 MP images.
_BLOCK_PIXELS = 1 << 17
# Footprint width (in lattice cells) up to which lattice patterns are filtered term by
# term; wider footprints fade the pattern towards its mean (see _fade).
_SIG_MAX = 0.35
# A layer whose coverage is below this at a pixel is not evaluated there.
_ALPHA_EPS = 1e-6
# A surface's specular reflectance at normal incidence (Schlick's F0 for n = 1.5).
_F0 = 0.04


def _rng(seed: int, stream: str) -> np.random.Generator:
    return np.random.default_rng([seed, _STREAMS[stream]])


# -- small numerical tools -----------------------------------------------------------


def _phi(z):
    """The standard normal CDF to 2e-4, odd-symmetric: _phi(-z) == 1 - _phi(z).

    A tanh formula in float32 (float64 tanh is slower than the rest of a render).
    """
    z = np.asarray(z, dtype=np.float32)
    return 0.5 + 0.5 * np.tanh(
        np.float32(0.7978845608028654) * (z + np.float32(0.044715) * z * z * z)
    )


def _fade(sig, frequency):
    """Extra attenuation of a pattern component once the footprint exceeds _SIG_MAX.

    Lattice patterns are filtered exactly with the footprint clipped to _SIG_MAX cells;
    the rest of the blur is applied as the Gaussian's attenuation of the pattern's
    fundamental `frequency` (cycles per cell), exp(-2 pi^2 f^2 (sig^2 - _SIG_MAX^2)).
    """
    extra = np.maximum(np.square(sig) - _SIG_MAX**2, 0.0)
    return np.exp(-2.0 * np.pi**2 * frequency**2 * extra)


def _box(t, lo, hi, sig):
    """The indicator of lo <= t < hi filtered by a Gaussian of width sig (exact)."""
    return _phi((t - lo) / sig) - _phi((t - hi) / sig)


def _bands(t, sig, half_width):
    """Periodic bands |t - k| < half_width around every integer k, filtered.

    Parameters
    ----------
    t, sig : (N,) arrays, lattice cells
        Position and footprint width.
    half_width : float or (N,) array, cells
    """
    sc = np.minimum(sig, _SIG_MAX)
    d = t - np.round(t)
    value = np.zeros_like(d)
    for line in (-1.0, 0.0, 1.0):  # with sc <= 0.35 lines two cells away add < 1e-4
        value += _phi((d - line + half_width) / sc) - _phi((d - line - half_width) / sc)
    mean = 2.0 * half_width
    return mean + (value - mean) * _fade(sig, 1.0)


def _alternating(t, sig, lo, hi):
    """The windowed square wave (-1)^i on cells lo <= i < hi (0 outside), filtered.

    Sums the nearest five cells, each a filtered box; with the footprint clipped to
    _SIG_MAX the cells left out weigh less than 1e-8.
    """
    sc = np.minimum(sig, _SIG_MAX)
    i0 = np.floor(t)
    steps = [_phi((t - (i0 + k)) / sc) for k in range(-2, 4)]
    value = np.zeros_like(t)
    for n, k in enumerate(range(-2, 3)):
        i = i0 + k
        sign = np.where((i >= lo) & (i < hi), 1.0 - 2.0 * np.mod(i, 2.0), 0.0)
        value += sign * (steps[n] - steps[n + 1])
    return value * _fade(sig, 0.5)


def _split(t, sig):
    """The lattice line nearest to t and the filtered weight of the cell above it.

    A value v(i) per cell i becomes ``(1 - w) * v(k - 1) + w * v(k)``, exact while the
    footprint is narrower than a cell.
    """
    k = np.round(t)
    return k.astype(np.int64), _phi((t - k) / np.minimum(sig, _SIG_MAX))


_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)


def _hash01(key: int, *indices) -> np.ndarray:
    """A reproducible pseudo-random number in [0, 1) per integer index tuple (splitmix64)."""
    shape = np.broadcast_shapes(*(np.shape(i) for i in indices))
    h = np.full((int(np.prod(shape)),), np.uint64(key % (1 << 64)), dtype=np.uint64)
    for index in indices:
        h ^= np.broadcast_to(np.asarray(index, dtype=np.int64), shape).ravel().astype(np.uint64)
        h += _GOLDEN
        h = (h ^ (h >> np.uint64(30))) * _MIX1
        h = (h ^ (h >> np.uint64(27))) * _MIX2
        h ^= h >> np.uint64(31)
    return ((h >> np.uint64(11)).astype(np.float64) * 2.0**-53).reshape(shape)


def _linear(srgb) -> np.ndarray:
    """sRGB values in [0, 1] to linear reflectance."""
    c = np.clip(np.asarray(srgb, dtype=np.float64), 0.0, 1.0)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def _srgb(linear) -> np.ndarray:
    """Linear values in [0, 1] to the sRGB curve."""
    c = np.clip(linear, 0.0, 1.0)
    return np.where(c <= 0.0031308, 12.92 * c, 1.055 * np.power(c, 1.0 / 2.4) - 0.055)


class _Coords:
    """Plane coordinates seen by pixel samples, with the PSF's footprint on the plane.

    x, y : (N,) plane coordinates, plane units.
    cxx, cxy, cyy : (N,) covariance of the Gaussian footprint, plane units squared.
    """

    __slots__ = ("x", "y", "cxx", "cxy", "cyy")

    def __init__(self, x, y, cxx, cxy, cyy):
        self.x, self.y, self.cxx, self.cxy, self.cyy = x, y, cxx, cxy, cyy

    def sig(self, nx: float, ny: float) -> np.ndarray:
        """Footprint width across lines nx*x + ny*y = const (n a unit vector)."""
        return np.sqrt(nx * nx * self.cxx + 2.0 * nx * ny * self.cxy + ny * ny * self.cyy)

    def frame(self, origin, angle_deg: float) -> _Coords:
        """The same samples in a frame at `origin` turned by `angle_deg` (counter-clockwise)."""
        c, s = np.cos(np.radians(angle_deg)), np.sin(np.radians(angle_deg))
        dx, dy = self.x - origin[0], self.y - origin[1]
        cxx = c * c * self.cxx + 2 * c * s * self.cxy + s * s * self.cyy
        cyy = s * s * self.cxx - 2 * c * s * self.cxy + c * c * self.cyy
        cxy = (c * c - s * s) * self.cxy + c * s * (self.cyy - self.cxx)
        return _Coords(c * dx + s * dy, -s * dx + c * dy, cxx, cxy, cyy)

    def take(self, index) -> _Coords:
        return _Coords(*(getattr(self, k)[index] for k in self.__slots__))


class _View:
    """What pixel samples (p, q) see of one plane, given the plane's inverse homography.

    The plane's homography H maps plane coordinates (u, v, 1) to depth * (p, q, 1), so the
    third coordinate of H^-1 (p, q, 1) is 1 / depth: positive where the plane is in front.
    The footprint is the PSF (variance `var_px` plus the defocus at that depth) carried
    to the plane by the Jacobian of the inverse map.
    """

    def __init__(self, Hi, p, q, var_px: float, defocus_px: float, w_focus: float):
        X = Hi[0, 0] * p + Hi[0, 1] * q + Hi[0, 2]
        Y = Hi[1, 0] * p + Hi[1, 1] * q + Hi[1, 2]
        self.w = Hi[2, 0] * p + Hi[2, 1] * q + Hi[2, 2]
        self.front = self.w > 0
        inv = np.zeros_like(self.w)
        np.divide(1.0, self.w, out=inv, where=self.front)
        x, y = X * inv, Y * inv
        xp, xq = (Hi[0, 0] - x * Hi[2, 0]) * inv, (Hi[0, 1] - x * Hi[2, 1]) * inv
        yp, yq = (Hi[1, 0] - y * Hi[2, 0]) * inv, (Hi[1, 1] - y * Hi[2, 1]) * inv
        # Thin-lens defocus: blur proportional to |1/depth - 1/focus depth|, defocus_px at
        # infinite depth; nearer than half the focus depth it is held at defocus_px too
        # (phones stop down or refocus rather than blur the near floor further).
        defocus = defocus_px * np.minimum(np.abs(1.0 - self.w / w_focus), 1.0)
        self.var = var_px + defocus * defocus
        self.sigma = np.sqrt(self.var)
        big = np.where(self.front, 0.0, 1e30)  # behind the camera: a footprint so wide
        self.coords = _Coords(  # that every pattern takes its mean value
            x,
            y,
            self.var * (xp * xp + xq * xq) + big,
            self.var * (xp * yp + xq * yq),
            self.var * (yp * yp + yq * yq) + big,
        )


def _image_line(Hi, line_plane) -> np.ndarray:
    """Image line (a, b, c), a^2 + b^2 = 1, of the plane line l . (u, v, 1) = 0.

    a*p + b*q + c has the sign of l . (u, v, 1) at pixels that see the plane in front.
    """
    line = Hi.T @ np.asarray(line_plane, dtype=float)
    return line / np.hypot(line[0], line[1])


def _polygon_edges(poly) -> np.ndarray:
    """(M, 3) lines (a, b, c) of a convex polygon's edges, a*p + b*q + c > 0 inside."""
    poly = np.asarray(poly, dtype=float)
    centre = poly.mean(axis=0)
    lines = []
    for a, b in zip(poly, np.roll(poly, -1, axis=0)):
        normal = np.array([a[1] - b[1], b[0] - a[0]])
        length = np.hypot(*normal)
        if length < 1e-12:
            continue
        normal /= length
        c = -normal @ a
        if normal @ centre + c < 0:
            normal, c = -normal, -c
        lines.append([normal[0], normal[1], c])
    return np.array(lines)


def _signed_distance(points, poly) -> np.ndarray:
    """Distance of (N, 2) points to a convex polygon's boundary: negative inside."""
    points = np.asarray(points, dtype=float).reshape(-1, 2)
    poly = np.asarray(poly, dtype=float)
    if len(poly) < 3:
        return np.full(len(points), np.inf)
    inside_depth = (points @ _polygon_edges(poly)[:, :2].T + _polygon_edges(poly)[:, 2]).min(axis=1)
    a, b = poly, np.roll(poly, -1, axis=0)
    ab = b - a
    t = np.clip(
        np.einsum("nmk,mk->nm", points[:, None, :] - a[None], ab) / np.einsum("mk,mk->m", ab, ab),
        0.0,
        1.0,
    )
    nearest = a[None] + t[..., None] * ab[None]
    outside = np.linalg.norm(points[:, None, :] - nearest, axis=2).min(axis=1)
    return np.where(inside_depth > 0, -inside_depth, outside)


def _clip_polygon(poly, line) -> np.ndarray:
    """Sutherland-Hodgman: the part of a polygon where a*x + b*y + c >= 0."""
    a, b, c = line
    out = []
    poly = np.asarray(poly, dtype=float)
    for u, v in zip(poly, np.roll(poly, -1, axis=0)):
        fu, fv = a * u[0] + b * u[1] + c, a * v[0] + b * v[1] + c
        if fu >= 0:
            out.append(u)
        if (fu >= 0) != (fv >= 0):
            out.append(u + (v - u) * (fu / (fu - fv)))
    return np.array(out).reshape(-1, 2)


# -- materials -------------------------------------------------------------------------


def _waves(coords: _Coords, key: int, salt: int, count: int, wavelengths, amplitude: float):
    """Band-limited texture: a sum of `count` sinusoids with random directions, each
    attenuated by the footprint (exp(-2 pi^2 f^2 sigma^2)). Relative units, mean 0."""
    rng = np.random.default_rng([key % (1 << 63), salt])
    value = np.zeros_like(coords.x)
    for _ in range(count):
        angle = rng.uniform(0.0, np.pi)
        nx, ny = np.cos(angle), np.sin(angle)
        f = 1.0 / rng.uniform(*wavelengths)
        sig = coords.sig(nx, ny)
        phase = rng.uniform(0.0, 1.0)
        value += _wave(f * (nx * coords.x + ny * coords.y) + phase) * np.exp(
            -2 * np.pi**2 * f * f * sig * sig
        )
    return amplitude * value / np.sqrt(count / 2.0)


def _wave(phase_cycles):
    """sin(2 pi phase) evaluated in float32 after reducing the phase (float64) mod 1."""
    return np.sin((2.0 * np.pi) * np.mod(phase_cycles, 1.0).astype(np.float32))


def _grain(across, along, sig_across, phase_key, upm: float):
    """Wood grain across `across` (floor units), wobbling along `along`; relative, mean 0.

    Growth rings about 4 mm apart whose spacing wanders (a frequency-modulated sinusoid),
    a broader figure 1.7 cm across, and a slow wobble of the rings along the board; each
    board has its own phases (phase_key, (N,) floats in [0, 1)). Both components are
    attenuated by the footprint at their mean frequency.
    """
    u = across / upm  # metres
    sig = sig_across / upm
    wobble = 0.003 * _wave(along / (0.4 * upm) + 7.0 * phase_key)
    rings = (u + wobble) / 0.004 + 0.8 * _wave(u / 0.013 + 5.0 * phase_key) + 31.0 * phase_key
    figure = (u + 0.5 * wobble) / 0.017 + 11.0 * phase_key
    return 0.05 * _wave(rings) * np.exp(-2.0 * np.pi**2 * (sig / 0.004) ** 2) + 0.04 * _wave(
        figure
    ) * np.exp(-2.0 * np.pi**2 * (sig / 0.017) ** 2)


def _grout_drawn(key: int, line, cell, axis: int, missing: float) -> np.ndarray:
    """1.0 where the grout segment of lattice line `line` (x = line*s for axis 0, y = line*s
    for axis 1) along cell `cell` is drawn, 0.0 where it is missing."""
    if missing <= 0:
        return np.ones(np.shape(line))
    return (_hash01(key, line, cell, 17 + axis) >= missing).astype(float)


def _tiles(c: _Coords, s: float, m: dict, key: int, upm: float):
    """Square tiles of side s centred on the cells, grout lines on the lattice lines.

    A fraction ``missing_grout`` of the grout segments (one tile side each) is not drawn,
    as where tiles were refilled or the grout wore off; a segment fades in and out over
    the footprint at its ends.
    """
    t, u = c.x / s, c.y / s
    st, su = c.sig(1.0, 0.0) / s, c.sig(0.0, 1.0) / s
    half = m["grout_width"] / (2.0 * s)
    ki, wi = _split(t, st)
    kj, wj = _split(u, su)
    band_x, band_y = _bands(t, st, half), _bands(u, su, half)
    missing = m.get("missing_grout", 0.0)
    if missing > 0:
        line_x, line_y = np.round(t).astype(np.int64), np.round(u).astype(np.int64)
        band_x *= (1 - wj) * _grout_drawn(key, line_x, kj - 1, 0, missing) + wj * _grout_drawn(
            key, line_x, kj, 0, missing
        )
        band_y *= (1 - wi) * _grout_drawn(key, line_y, ki - 1, 1, missing) + wi * _grout_drawn(
            key, line_y, ki, 1, missing
        )
    grout = 1.0 - (1.0 - band_x) * (1.0 - band_y)
    tone = np.zeros_like(t)
    for di, wti in ((-1, 1.0 - wi), (0, wi)):
        for dj, wtj in ((-1, 1.0 - wj), (0, wj)):
            tone += wti * wtj * (_hash01(key, ki + di, kj + dj) - 0.5)
    tone = 1.0 + 2.0 * m["tile_variation"] * tone * _fade(np.maximum(st, su), 0.5)
    tone *= 1.0 + _waves(c, key, 11, 6, (0.01 * upm, 0.08 * upm), 0.02)
    tile, grout_rgb = _linear(m["tile_colour"]), _linear(m["grout_colour"])
    albedo = (tone * (1.0 - grout))[:, None] * tile + grout[:, None] * grout_rgb
    return albedo, m["gloss"] * (1.0 - 0.8 * grout)


def _parquet(c: _Coords, s: float, m: dict, key: int, upm: float):
    """Chessboard parquet: square blocks of `slats` parallel slats, the grain turning
    90 degrees from block to block (along x where i + j is even); joints faintly dark.

    Blocks differ in tone by +-block_contrast at random, and by +-sheen with the grain's
    direction (wood reflects differently along and across its grain): from afar that
    sheen is what shows the chessboard.

    Each of the (up to) four blocks and two slats around a sample is evaluated only
    where its filtered weight is not negligible.
    """
    n = int(m["slats"])
    t, u = c.x / s, c.y / s
    st, su = c.sig(1.0, 0.0) / s, c.sig(0.0, 1.0) / s
    half = m["joint_width"] / (2.0 * s)
    lattice_x, lattice_y = _bands(t, st, half), _bands(u, su, half)
    # Slat joints inside the blocks: bands every s/n, less the lattice lines among them.
    slat_x = np.maximum(_bands(t * n, st * n, half * n) - lattice_x, 0.0)
    slat_y = np.maximum(_bands(u * n, su * n, half * n) - lattice_y, 0.0)
    ki, wi = _split(t, st)
    kj, wj = _split(u, su)
    value = np.zeros_like(t)
    joints = np.zeros_like(t)
    contrast = m["block_contrast"]
    for di, wti in ((-1, 1.0 - wi), (0, wi)):
        for dj, wtj in ((-1, 1.0 - wj), (0, wj)):
            idx = np.flatnonzero(wti * wtj > _ALPHA_EPS)
            weight = (wti * wtj)[idx]
            i, j = ki[idx] + di, kj[idx] + dj
            along_x = ((i + j) % 2) == 0  # grain along x: slats stacked in y
            x, y = c.x[idx], c.y[idx]
            across, along = np.where(along_x, y, x), np.where(along_x, x, y)
            sig_across = np.where(along_x, su[idx], st[idx]) * s
            w = (across - np.where(along_x, j, i) * s) * (n / s)  # slat coordinate 0..n
            kb, wb = _split(w, sig_across * (n / s))
            inner = np.clip(kb, 1, n - 1)
            wb = np.where(kb == inner, wb, (w > inner).astype(float))
            block = np.zeros_like(w)
            for dk, wtk in ((-1, 1.0 - wb), (0, wb)):
                sub = np.flatnonzero(wtk > _ALPHA_EPS)
                phase = _hash01(key, i[sub], j[sub], inner[sub] + dk, 5)
                tone = (
                    1.0
                    + contrast * (2.0 * _hash01(key, i[sub], j[sub], 3) - 1.0)
                    + 0.5 * contrast * (2 * phase - 1)
                )
                grain = _grain(across[sub], along[sub], sig_across[sub], phase, upm)
                block[sub] += wtk[sub] * tone * (1.0 + grain)
            sheen = 1.0 + np.where(along_x, 1.0, -1.0) * m["sheen"]
            value[idx] += weight * block * sheen
            joints[idx] += weight * np.where(along_x, slat_y[idx], slat_x[idx])
    value = 1.0 + (value - 1.0) * _fade(np.maximum(st, su), 0.5)
    joint = 1.0 - (1.0 - lattice_x) * (1.0 - lattice_y) * (1.0 - joints)
    value *= 1.0 - m["joint_darkness"] * joint
    return value[:, None] * _linear(m["wood_colour"]), np.full_like(t, m["gloss"])


def _planks(c: _Coords, s: float, m: dict, key: int, upm: float):
    """Boards s wide along x, with end joints at a random offset in each row: no lattice."""
    length = m["plank_length"]
    u = c.y / s
    su = c.sig(0.0, 1.0) / s
    sx = c.sig(1.0, 0.0)
    half = m["joint_width"] / 2.0
    long_joints = _bands(u, su, half / s)
    kj, wj = _split(u, su)
    value = np.zeros_like(u)
    for dj, wtj in ((-1, 1.0 - wj), (0, wj)):
        idx = np.flatnonzero(wtj > _ALPHA_EPS)
        j = kj[idx] + dj
        x, y, sxi = c.x[idx], c.y[idx], sx[idx]
        w = (x - _hash01(key, j, 1) * length) / length
        kk, wk = _split(w, sxi / length)
        row = np.zeros_like(w)
        for dk, wtk in ((-1, 1.0 - wk), (0, wk)):
            sub = np.flatnonzero(wtk > _ALPHA_EPS)
            phase = _hash01(key, j[sub], kk[sub] + dk, 2)
            tone = 1.0 + 0.16 * (phase - 0.5)
            row[sub] += (
                wtk[sub] * tone * (1.0 + _grain(y[sub], x[sub], su[idx][sub] * s, phase, upm))
            )
        row *= 1.0 - m["joint_darkness"] * _bands(w, sxi / length, half / length)
        value[idx] += wtj[idx] * row
    value = 1.0 + (value - 1.0) * _fade(su, 0.5)
    value *= 1.0 - m["joint_darkness"] * long_joints
    return value[:, None] * _linear(m["wood_colour"]), np.full_like(u, m["gloss"])


def _concrete(c: _Coords, m: dict, key: int, upm: float):
    """A plain floor (concrete, linoleum): fine band-limited mottling."""
    value = (
        1.0
        + _waves(c, key, 21, 8, (0.002 * upm, 0.05 * upm), 0.05)
        + _waves(c, key, 22, 3, (0.2 * upm, 0.6 * upm), 0.03)
    )
    return value[:, None] * _linear(m["colour"]), np.full_like(c.x, m["gloss"])


def _checkerboard(c: _Coords, s: float, m: dict, key: int, upm: float):
    """A printed board of squares (black where i + j is odd) on a white sheet with a
    margin, lying on another floor (planks, tiles or concrete, turned at any angle)."""
    board = m["board"]
    (nx, ny), (i0, j0), margin = board["squares"], board["origin"], board["margin"] / s
    t, u = c.x / s, c.y / s
    st, su = c.sig(1.0, 0.0) / s, c.sig(0.0, 1.0) / s
    # Black = (in_x in_y - a_x a_y) / 2 with a the windowed square waves: both terms are
    # separable, so each factor is filtered on its own.
    in_x, in_y = _box(t, i0, i0 + nx, st), _box(u, j0, j0 + ny, su)
    black = np.zeros_like(t)
    on = np.flatnonzero(in_x * in_y > _ALPHA_EPS)  # the squares, most often a small part
    black[on] = 0.5 * (
        in_x[on] * in_y[on]
        - _alternating(t[on], st[on], i0, i0 + nx) * _alternating(u[on], su[on], j0, j0 + ny)
    )
    sheet = _box(t, i0 - margin, i0 + nx + margin, st) * _box(u, j0 - margin, j0 + ny + margin, su)
    floor = board["background"]
    bg, bg_gloss = np.zeros((t.size, 3)), np.zeros_like(t)
    idx = np.flatnonzero(sheet < 1.0 - _ALPHA_EPS)
    local = c.take(idx).frame(floor.get("origin", (0.0, 0.0)), floor["angle_deg"])
    if floor["kind"] == "concrete":
        bg[idx], bg_gloss[idx] = _concrete(local, floor, key ^ 0x5A5A, upm)
    else:
        bg[idx], bg_gloss[idx] = _MATERIALS[floor["kind"]](
            local, floor["spacing"], floor, key ^ 0x5A5A, upm
        )
    paper, ink = _linear(board["paper_colour"]), _linear(board["ink_colour"])
    albedo = (1.0 - sheet)[:, None] * bg + (sheet - black)[:, None] * paper + black[:, None] * ink
    return albedo, (1.0 - sheet) * bg_gloss + sheet * m["gloss"]


_MATERIALS = {
    "tiles": _tiles,
    "parquet": _parquet,
    "checkerboard": _checkerboard,
    "planks": _planks,
}
# The glossy reflections blur by the room's roughness times this, per floor.
_ROUGHNESS = {"tiles": 1.0, "parquet": 3.0, "planks": 3.0, "checkerboard": 2.0}


def _rug_albedo(c: _Coords, rug: dict, key: int, upm: float):
    """Coverage (N,) and albedo (N, 3) of a rug: a woven field inside a border band."""
    local = c.frame(rug["centre"], rug["angle_deg"])
    a, b = rug["size"]
    su, sv = local.sig(1.0, 0.0), local.sig(0.0, 1.0)
    cover = _box(local.x, -a / 2, a / 2, su) * _box(local.y, -b / 2, b / 2, sv)
    albedo = np.zeros((c.x.size, 3))
    on = np.flatnonzero(cover > _ALPHA_EPS)
    local, su, sv = local.take(on), su[on], sv[on]
    e = 0.09 * min(a, b)
    inner = _box(local.x, -a / 2 + e, a / 2 - e, su) * _box(local.y, -b / 2 + e, b / 2 - e, sv)
    weave = 1.0 + _waves(local, key, 31, 6, (0.003 * upm, 0.2 * upm), 0.12)
    albedo[on] = (cover[on] - inner)[:, None] * _linear(rug["border_colour"]) + (inner * weave)[
        :, None
    ] * _linear(rug["colour"])
    return cover, albedo


# -- the scene -------------------------------------------------------------------------


def _lattice_axis(camera: Camera) -> np.ndarray:
    """The floor axis (+-x or +-y) nearest to the camera's viewing direction."""
    yaw = np.radians(camera.yaw_deg)
    forward = np.array([np.cos(yaw), np.sin(yaw)])
    axes = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
    return axes[np.argmax(axes @ forward)]


def _floor_homography(camera: Camera, z: float = 0.0) -> np.ndarray:
    """H with depth * (p, q, 1) = H (x, y, 1) for points (x, y, z) of a horizontal plane."""
    R = camera.R_camera_floor
    return camera.K @ np.column_stack(
        [R[:, 0], R[:, 1], R @ (np.array([0.0, 0.0, z]) - camera.centre)]
    )


def _view_samples(
    camera: Camera, max_depth: float, rows=(0.0, 1.0), columns=(0.05, 0.95)
) -> np.ndarray:
    """Floor points seen at a grid of pixels (fractions `rows`, `columns` of the frame),
    nearer than max_depth."""
    width, height = camera.size
    p, q = np.meshgrid(
        np.linspace(*columns, 15) * (width - 1), np.linspace(*rows, 12) * (height - 1)
    )
    Hi = np.linalg.inv(_floor_homography(camera))
    hom = np.stack([p.ravel(), q.ravel(), np.ones(p.size)]).T @ Hi.T
    ok = hom[:, 2] > 1.0 / max_depth
    return hom[ok, :2] / hom[ok, 2:3]


def _wall_spec(camera: Camera, value, rng, upm: float):
    if value is None or value is False:
        return None
    n = _lattice_axis(camera)
    foot = np.array([camera.x, camera.y])
    if isinstance(value, dict):
        try:
            wall = {
                "normal": [float(v) for v in value["normal"]],
                "offset": float(value["offset"]),
                "skirting": float(value.get("skirting", 0.08 * upm)),
                "paint": [float(v) for v in value.get("paint", (0.86, 0.84, 0.76))],
                "skirting_colour": [
                    float(v) for v in value.get("skirting_colour", (0.93, 0.93, 0.9))
                ],
            }
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(
                f"wall must be a distance or a dict with 'normal' and 'offset': {exc}"
            ) from exc
        normal = np.array(wall["normal"])
        if normal.shape != (2,) or not np.isfinite(normal).all() or np.hypot(*normal) == 0:
            raise InputError(
                f"wall normal must be two finite numbers, not both zero, got {wall['normal']}"
            )
        wall["normal"] = list(normal / np.hypot(*normal))
        if np.dot(wall["normal"], foot) >= wall["offset"]:
            raise InputError(
                "the wall stands behind the camera: the camera must be on the side normal . xy < offset"
            )
        return wall
    distance = as_positive(value, "wall distance")
    return {
        "normal": [float(v) for v in n],
        "offset": float(n @ foot + distance),
        "skirting": float(rng.uniform(0.05, 0.12) * upm),
        "paint": _tinted(rng, 0.75, 0.95),
        "skirting_colour": _tinted(rng, 0.3, 0.95),
    }


def _draw_wall(camera: Camera, rng, upm: float, chance: float):
    """A wall facing the camera whose foot crosses the image 3 to 45 % from the top."""
    if rng.random() >= chance:
        return None
    n = _lattice_axis(camera)
    foot = np.array([camera.x, camera.y])
    width, height = camera.size
    Hi = np.linalg.inv(_floor_homography(camera))
    for fraction in np.linspace(rng.uniform(0.03, 0.45), 0.95, 20):
        hom = Hi @ [rng.uniform(0.3, 0.7) * (width - 1), fraction * (height - 1), 1.0]
        if hom[2] <= 0:
            continue
        distance = n @ (hom[:2] / hom[2]) - n @ foot
        if distance > 0.5 * upm:
            return _wall_spec(camera, distance, rng, upm)
    return None


def _draw_furniture(camera: Camera, rng, upm: float, count_range, samples) -> list:
    pieces = []
    if len(samples) == 0:
        return pieces
    for _ in range(rng.integers(count_range[0], count_range[1] + 1)):
        centre = samples[rng.integers(len(samples))]
        colour = [
            float(v)
            for v in rng.choice(
                [[0.25, 0.16, 0.1], [0.12, 0.12, 0.13], [0.9, 0.9, 0.88], [0.55, 0.4, 0.26]]
            )
        ]
        if rng.random() < 0.7:
            size = rng.uniform(0.38, 0.48) * upm
            pieces.append(
                {
                    "kind": "chair",
                    "centre": [float(v) for v in centre],
                    "angle_deg": float(rng.uniform(0, 90)),
                    "width": float(size),
                    "depth": float(size * rng.uniform(0.9, 1.1)),
                    "height": float(rng.uniform(0.42, 0.48) * upm),
                    "leg_width": float(rng.uniform(0.025, 0.045) * upm),
                    "round": bool(rng.random() < 0.5),
                    "colour": colour,
                }
            )
        else:
            pieces.append(
                {
                    "kind": "pole",
                    "centre": [float(v) for v in centre],
                    "radius": float(rng.uniform(0.012, 0.02) * upm),
                    "height": float(1.5 * upm),
                    "foot_radius": float(rng.uniform(0.12, 0.16) * upm),
                    "colour": colour,
                }
            )
    return pieces


def _draw_rug(camera: Camera, rng, upm: float, chance: float, samples):
    if rng.random() >= chance or len(samples) == 0:
        return None
    colours = rng.choice(
        [
            [[0.55, 0.12, 0.1], [0.88, 0.8, 0.62]],
            [[0.2, 0.28, 0.45], [0.75, 0.72, 0.66]],
            [[0.45, 0.45, 0.42], [0.2, 0.2, 0.2]],
        ]
    )
    return {
        "centre": [float(v) for v in samples[rng.integers(len(samples))]],
        "size": [float(rng.uniform(0.6, 1.4) * upm), float(rng.uniform(0.4, 0.9) * upm)],
        "angle_deg": float(rng.uniform(0.0, 180.0)),
        "colour": [float(v) for v in colours[0]],
        "border_colour": [float(v) for v in colours[1]],
    }


def _draw_lights(camera: Camera, rng, upm: float, samples) -> dict:
    centre = samples.mean(axis=0) if len(samples) else np.array([camera.x, camera.y])
    angle = rng.uniform(0, 2 * np.pi)
    reach = max(np.ptp(samples, axis=0).max() if len(samples) else 0.0, 0.5 * upm)
    pool = centre + rng.normal(0.0, 0.3, 2) * reach
    return {
        "ceiling": float(max(2.6 * upm, camera.height + 0.6 * upm)),
        "panel_period": float(rng.uniform(2.5, 5.0) * upm),
        "panel_size": float(rng.uniform(0.3, 0.6) * upm),
        "panel_offset": [float(v) for v in rng.uniform(0, 5.0 * upm, 2)],
        "panel_radiance": float(rng.uniform(6.0, 12.0)),
        "roughness": float(rng.uniform(0.005, 0.03)),
        "view_centre": [float(v) for v in centre],
        "ramp": [float(np.cos(angle) / reach), float(np.sin(angle) / reach)],
        "pool": [float(pool[0]), float(pool[1]), float(rng.uniform(0.4, 1.0) * reach)],
    }


# Largest fraction of grout segments missing, by difficulty (half the scenes have none).
_MISSING_GROUT = {"easy": 0.0, "moderate": 0.08, "hard": 0.2}
_TINTS = np.array([[1.0, 0.97, 0.9], [1.0, 1.0, 1.0], [0.95, 0.97, 1.0], [1.0, 0.96, 0.82]])
_WOODS = np.array(
    [[0.74, 0.55, 0.36], [0.62, 0.42, 0.25], [0.8, 0.66, 0.48], [0.45, 0.3, 0.19], [0.7, 0.6, 0.5]]
)


def _tinted(rng, lo: float, hi: float) -> list:
    """An sRGB colour of grey level in [lo, hi] with one of a few natural tints."""
    colour = rng.uniform(lo, hi) * _TINTS[rng.integers(len(_TINTS))]
    return [float(v) for v in np.clip(colour, 0.0, 1.0)]


def _wood(rng) -> list:
    return [
        float(v)
        for v in np.clip(_WOODS[rng.integers(len(_WOODS))] * rng.uniform(0.9, 1.1), 0.0, 1.0)
    ]


def _tile_material(rng, spacing: float, upm: float, difficulty: str = "easy") -> dict:
    """Light tiles with darker grout (sometimes nearly as light), or dark tiles with light grout."""
    if rng.random() < 0.75:
        tile = _tinted(rng, 0.72, 0.95)
        grout = [float(v) for v in np.array(tile) * rng.uniform(0.45, 0.85)]
    else:
        tile = _tinted(rng, 0.2, 0.42)
        grout = _tinted(rng, 0.62, 0.85)
    return {
        "grout_width": float(max(0.002 * upm, spacing * rng.uniform(0.012, 0.03))),
        "tile_colour": tile,
        "grout_colour": grout,
        "tile_variation": float(rng.uniform(0.01, 0.05)),
        "gloss": float(rng.uniform(0.5, 1.0)),
        "missing_grout": float(
            _MISSING_GROUT[difficulty] * rng.uniform(0.2, 1.0) * (rng.random() < 0.5)
        ),
    }


def _plank_material(rng, spacing: float, upm: float) -> dict:
    return {
        "plank_length": float(spacing * rng.uniform(5.0, 9.0)),
        "joint_width": float(rng.uniform(0.0008, 0.002) * upm),
        "joint_darkness": float(rng.uniform(0.2, 0.5)),
        "wood_colour": _wood(rng),
        "gloss": float(rng.uniform(0.2, 0.6)),
    }


def _draw_material(
    pattern: str, spacing: float, rng, upm: float, camera: Camera, difficulty: str
) -> dict:
    """The pattern's material options, drawn at random (realistic colours and sizes)."""
    if pattern == "tiles":
        return _tile_material(rng, spacing, upm, difficulty)
    if pattern == "planks":
        return _plank_material(rng, spacing, upm)
    if pattern == "parquet":
        return {
            "slats": int(rng.integers(3, 6)),
            "joint_width": float(rng.uniform(0.0005, 0.0015) * upm),
            "joint_darkness": float(rng.uniform(0.0, 0.25)),
            "wood_colour": _wood(rng),
            "block_contrast": float(rng.uniform(0.02, 0.06)),
            "sheen": float(rng.uniform(0.03, 0.1) * rng.choice([-1.0, 1.0])),
            "gloss": float(rng.uniform(0.2, 0.6)),
        }
    # checkerboard: a board around a floor point seen in the middle of the image
    nx, ny = int(rng.integers(7, 13)), int(rng.integers(5, 10))
    middle = _view_samples(camera, 50.0 * camera.height, rows=(0.45, 0.9), columns=(0.2, 0.8))
    if len(middle) == 0:
        middle = np.array([[camera.x, camera.y]])
    centre = middle[rng.integers(len(middle))]
    kind = ("planks", "tiles", "concrete")[rng.integers(3)]
    if kind == "planks":
        size = rng.uniform(0.1, 0.2) * upm
        background = {**_plank_material(rng, size, upm), "spacing": float(size)}
    elif kind == "tiles":  # large, low-contrast tiles, like vinyl or stone
        size = rng.uniform(0.25, 0.5) * upm
        background = {**_tile_material(rng, size, upm), "spacing": float(size)}
        background["grout_colour"] = [
            float(v) for v in np.array(background["tile_colour"]) * rng.uniform(0.7, 0.9)
        ]
    else:
        background = {"colour": _tinted(rng, 0.4, 0.7), "gloss": float(rng.uniform(0.1, 0.5))}
    background.update(
        {
            "kind": kind,
            "angle_deg": float(rng.uniform(0.0, 180.0)),
            "origin": [float(v) for v in rng.uniform(0.0, upm, 2)],
        }
    )
    return {
        "board": {
            "squares": [nx, ny],
            "origin": [
                int(np.round(centre[0] / spacing - nx / 2)),
                int(np.round(centre[1] / spacing - ny / 2)),
            ],
            "margin": float(spacing * rng.uniform(0.5, 1.2)),
            "paper_colour": _tinted(rng, 0.9, 0.97),
            "ink_colour": [float(v) for v in rng.uniform([0.04, 0.04, 0.06], [0.12, 0.12, 0.16])],
            "background": background,
        },
        "gloss": float(rng.uniform(0.05, 0.2)),
    }


@dataclass(frozen=True)
class _Prism:
    """A vertical convex prism: its silhouette in the image and how it looks."""

    hull: np.ndarray  # (M, 2) image polygon, px
    edges: np.ndarray  # (M, 3) lines, positive inside
    depth: float  # depth of its centre, floor units
    colour: np.ndarray  # linear RGB radiance


def _prism(camera: Camera, footprint, z0: float, z1: float, colour, shade: float):
    """The silhouette of the prism footprint x [z0, z1], clipped to the camera's front."""
    footprint = np.asarray(footprint, dtype=float)
    R, C = camera.R_camera_floor, camera.centre
    near = 1e-3 * camera.height
    bottom = np.column_stack([footprint, np.full(len(footprint), z0)])
    top = np.column_stack([footprint, np.full(len(footprint), z1)])
    edges = [(bottom[k], bottom[k - 1]) for k in range(len(bottom))]
    edges += [(top[k], top[k - 1]) for k in range(len(top))]
    edges += list(zip(bottom, top))
    points = []
    for a, b in edges:
        da, db = R[2] @ (a - C), R[2] @ (b - C)
        if da >= near:
            points.append(a)
        if (da >= near) != (db >= near):
            points.append(a + (b - a) * (da - near) / (da - db))
    if len(points) < 3:
        return None
    projected = camera.project(np.array(points))
    # (Without a tolerance: the suite was rendered so, and a vertex more on an edge draws
    # the same outline.)
    hull = projected[convex_hull_indices(projected, collinear=0.0)]
    if len(hull) < 3:
        return None
    centre = np.array([*footprint.mean(axis=0), 0.5 * (z0 + z1)])
    return _Prism(hull, _polygon_edges(hull), float(R[2] @ (centre - C)), _linear(colour) * shade)


def _furniture_prisms(camera: Camera, pieces: list, lighting: float) -> list:
    """Prisms of every piece, in drawing order: far pieces first; within a chair the
    legs far to near, and the seat last if the camera looks down on it, else first."""
    drawn = []
    for piece in pieces:
        centre = np.asarray(piece["centre"], dtype=float)
        if piece["kind"] == "pole":
            disc = centre + piece["foot_radius"] * _circle(24)
            rod = centre + piece["radius"] * _circle(16)
            parts = [
                ("leg", disc, 0.0, 0.02 * piece["height"] / 1.5, 0.8),
                ("leg", rod, 0.0, piece["height"], 1.0),
            ]
            seat_first = False
        elif piece["kind"] == "chair":
            angle = np.radians(piece["angle_deg"])
            rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
            half = 0.5 * np.array([piece["width"], piece["depth"]])
            lw = piece["leg_width"]
            square = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1.0]])
            shape = 0.5 * lw * (_circle(16) if piece["round"] else square)
            seat_z = piece["height"]
            parts = []
            for corner in square:
                foot = centre + rot @ (corner * (half - 0.5 * lw))
                parts.append(("leg", foot + shape @ rot.T, 0.0, seat_z, 0.9))
            seat = centre + (square * (half + 0.01 * seat_z)) @ rot.T
            parts.append(("seat", seat, seat_z, 1.06 * seat_z, 1.1))
            seat_first = camera.height < seat_z
        else:
            raise InputError(f"unknown furniture kind {piece['kind']!r}; use 'chair' or 'pole'")
        legs, seats = [], []
        for role, footprint, z0, z1, shade in parts:
            prism = _prism(
                camera, footprint, z0, z1, piece["colour"], shade * (1.0 - 0.3 * lighting)
            )
            if prism is not None:
                (legs if role == "leg" else seats).append(prism)
        if piece["kind"] == "chair":
            legs.sort(key=lambda pr: -pr.depth)
        prisms = seats + legs if seat_first else legs + seats
        if prisms:
            drawn.append((max(pr.depth for pr in prisms), prisms))
    drawn.sort(key=lambda item: -item[0])
    return [prism for _, prisms in drawn for prism in prisms]


def _circle(n: int) -> np.ndarray:
    angles = 2 * np.pi * (np.arange(n) + 0.5) / n
    return np.column_stack([np.cos(angles), np.sin(angles)])


class _Scene:
    """Everything :func:`render` needs, precomputed from the camera and the options."""

    def __init__(
        self, camera: Camera, pattern: str, spacing: float, unit: str, seed: int, opts: dict
    ):
        self.camera, self.pattern, self.spacing, self.opts = camera, pattern, spacing, opts
        self.upm = 1.0 / METRES_PER_UNIT[unit]
        self.key = int(_rng(seed, "texture").integers(1 << 62))
        self.H = _floor_homography(camera)
        self.Hi = np.linalg.inv(self.H)
        self.lights = opts["lights"]
        self.Hi_ceiling = np.linalg.inv(_floor_homography(camera, self.lights["ceiling"]))
        self.horizon = self.Hi[2] / np.hypot(self.Hi[2, 0], self.Hi[2, 1])
        width, height = camera.size
        w_focus = self.Hi[2] @ [(width - 1) / 2.0, 0.7 * (height - 1), 1.0]
        self.w_focus = w_focus if w_focus > 0 else 1.0 / (3.0 * camera.height)
        self.wall = opts["wall"]
        if self.wall is not None:
            n, c = np.array(self.wall["normal"]), self.wall["offset"]
            self.wall_line = _image_line(self.Hi, [-n[0], -n[1], c])
            R = camera.R_camera_floor
            origin = np.array([c * n[0], c * n[1], 0.0])
            along = np.array([-n[1], n[0], 0.0])
            H_wall = camera.K @ np.column_stack([R @ along, R[:, 2], R @ (origin - camera.centre)])
            self.Hi_wall = np.linalg.inv(H_wall)
            self.wall_origin, self.wall_along = origin[:2], along[:2]
        self.prisms = _furniture_prisms(camera, opts["furniture"], opts["lighting"])

    # -- shading -------------------------------------------------------------------

    def _defocus_var(self, depth: float) -> float:
        blur = self.opts["defocus_px"] * min(abs(1.0 - 1.0 / (depth * self.w_focus)), 1.0)
        return blur * blur

    def _light(self, x, y) -> np.ndarray:
        """Relative irradiance of floor points: a window's gradient and a lamp's pool."""
        lights, strength = self.lights, self.opts["lighting"]
        cx, cy = lights["view_centre"]
        gx, gy = lights["ramp"]
        px, py, pr = lights["pool"]
        ramp = np.clip(gx * (x - cx) + gy * (y - cy), -1.5, 1.5)
        pool = np.exp(-((x - px) ** 2 + (y - py) ** 2) / (2.0 * pr * pr))
        return np.maximum(1.0 + strength * (0.6 * ramp + 1.2 * (pool - 0.4)), 0.05)

    def _shadows(self, x, y) -> np.ndarray:
        """Soft contact shadows under the furniture (a factor in (0, 1])."""
        factor = np.ones_like(x)
        depth = 0.3 + self.opts["lighting"]
        for piece in self.opts["furniture"]:
            cx, cy = piece["centre"]
            r2 = (x - cx) ** 2 + (y - cy) ** 2
            radius = 0.45 * piece["width"] if piece["kind"] == "chair" else piece["foot_radius"]
            factor *= 1.0 - 0.5 * depth * np.exp(-r2 / (2.0 * radius * radius))
        return np.maximum(factor, 0.05)

    def _panels(self, x, y, sx, sy) -> np.ndarray:
        """Coverage of the ceiling's light panels at ceiling points (x, y)."""
        lights = self.lights
        period, half = lights["panel_period"], 0.5 * lights["panel_size"] / lights["panel_period"]
        ox, oy = lights["panel_offset"]
        return _bands((x - ox) / period, sx / period, half) * _bands(
            (y - oy) / period, sy / period, half
        )

    def _reflection(self, c: _Coords) -> np.ndarray:
        """Radiance of the ceiling panels mirrored by a glossy floor, per unit gloss.

        The floor point (x, y) reflects the ceiling point Q = P + (P - C) * ceiling / h
        (C the camera's foot point, h its height); the footprint grows by the same factor
        and by the roughness times the reflected ray's length. Schlick's Fresnel term
        makes grazing views shine.
        """
        h, ceiling = self.camera.height, self.lights["ceiling"]
        dx, dy = c.x - self.camera.x, c.y - self.camera.y
        distance = np.sqrt(dx * dx + dy * dy + h * h)
        fresnel = _F0 + (1.0 - _F0) * (1.0 - h / distance) ** 5
        k = ceiling / h
        spread = (self.lights["roughness"] * _ROUGHNESS[self.pattern] * k * distance) ** 2
        sx = np.sqrt((1 + k) ** 2 * c.cxx + spread)
        sy = np.sqrt((1 + k) ** 2 * c.cyy + spread)
        cover = self._panels(c.x + k * dx, c.y + k * dy, sx, sy)
        return fresnel * self.lights["panel_radiance"] * cover

    def _floor(self, c: _Coords) -> np.ndarray:
        albedo, gloss = _MATERIALS[self.pattern](c, self.spacing, self.opts, self.key, self.upm)
        if self.opts["rug"] is not None:
            cover, rug = _rug_albedo(c, self.opts["rug"], self.key, self.upm)
            albedo = albedo * (1.0 - cover)[:, None] + rug
            gloss = gloss * (1.0 - cover)
        radiance = albedo * (self._light(c.x, c.y) * self._shadows(c.x, c.y))[:, None]
        if self.opts["highlights"] > 0:
            radiance += (self.opts["highlights"] * gloss * self._reflection(c))[:, None]
        return radiance

    def _wall(self, c: _Coords):
        """Coverage (below the ceiling) and radiance of the wall at wall points (w, z)."""
        wall, z, sz = self.wall, c.y, c.sig(0.0, 1.0)
        skirting = _phi((wall["skirting"] - z) / sz)
        albedo = (1.0 - skirting)[:, None] * _linear(wall["paint"]) + skirting[:, None] * _linear(
            wall["skirting_colour"]
        )
        albedo *= (1.0 + _waves(c, self.key, 41, 4, (0.05 * self.upm, 0.6 * self.upm), 0.015))[
            :, None
        ]
        xy = self.wall_origin[:, None] + self.wall_along[:, None] * c.x
        light = (
            0.8
            * self._light(xy[0], xy[1])
            * (1.0 - 0.15 * np.clip(z / self.lights["ceiling"], 0, 1))
        )
        return _phi((self.lights["ceiling"] - z) / sz), albedo * light[:, None]

    def _ceiling(self, c: _Coords) -> np.ndarray:
        panels = self._panels(c.x, c.y, c.sig(1.0, 0.0), c.sig(0.0, 1.0))
        return (0.45 + (self.lights["panel_radiance"] - 0.45) * panels)[:, None] * np.array(
            [0.62, 0.62, 0.6]
        )

    def _shade(self, p, q, var_px: float) -> np.ndarray:
        """Linear radiance (N, 3) seen at pixel samples (N,) through a PSF of var_px."""
        opts = self.opts
        floor = _View(self.Hi, p, q, var_px, opts["defocus_px"], self.w_focus)
        a_floor = _phi((self.horizon[0] * p + self.horizon[1] * q + self.horizon[2]) / floor.sigma)
        if self.wall is not None:
            line = self.wall_line
            a_floor *= _phi((line[0] * p + line[1] * q + line[2]) / floor.sigma)
        radiance = np.full((p.size, 3), 0.3)
        a_wall = np.zeros_like(p)
        if self.wall is not None:
            index = np.flatnonzero(a_floor < 1.0 - _ALPHA_EPS)
            wall = _View(self.Hi_wall, p[index], q[index], var_px, opts["defocus_px"], self.w_focus)
            index = index[wall.front]
            a_wall[index], wall_radiance = self._wall(wall.coords.take(wall.front))
        index_c = np.flatnonzero((1.0 - a_floor) * (1.0 - a_wall) > _ALPHA_EPS)
        if index_c.size:
            ceiling = _View(
                self.Hi_ceiling, p[index_c], q[index_c], var_px, opts["defocus_px"], self.w_focus
            )
            front = ceiling.front
            radiance[index_c[front]] = self._ceiling(ceiling.coords.take(front))
        if self.wall is not None and index.size:
            alpha = a_wall[index, None]
            radiance[index] = (1.0 - alpha) * radiance[index] + alpha * wall_radiance
        index_f = np.flatnonzero(a_floor > _ALPHA_EPS)
        if index_f.size:
            alpha = a_floor[index_f, None]
            radiance[index_f] = (1.0 - alpha) * radiance[index_f] + alpha * self._floor(
                floor.coords.take(index_f)
            )
        for prism in self.prisms:
            sigma = np.sqrt(var_px + self._defocus_var(prism.depth))
            lo, hi = prism.hull.min(axis=0) - 5 * sigma, prism.hull.max(axis=0) + 5 * sigma
            index = np.flatnonzero((p >= lo[0]) & (p <= hi[0]) & (q >= lo[1]) & (q <= hi[1]))
            if index.size == 0:
                continue
            alpha = np.ones(index.size)
            for a, b, c in prism.edges:
                alpha *= _phi((a * p[index] + b * q[index] + c) / sigma)
            radiance[index] = (1.0 - alpha[:, None]) * radiance[index] + alpha[
                :, None
            ] * prism.colour
        return radiance

    def radiance(self) -> np.ndarray:
        """The linear radiance image (H, W, 3), float32, before vignetting and the sensor."""
        width, height = self.camera.size
        k = int(self.opts["supersample"])
        var_px = 1.0 / (12.0 * k * k) + self.opts["optics_blur_px"] ** 2
        offsets = (np.arange(k) + 0.5) / k - 0.5
        out = np.empty((height, width, 3), dtype=np.float32)
        rows = max(1, _BLOCK_PIXELS // width)
        cx, cy = (width - 1) / 2.0, (height - 1) / 2.0
        for r0 in range(0, height, rows):
            r1 = min(height, r0 + rows)
            q, p = np.mgrid[r0:r1, 0:width].astype(np.float64)
            p, q = p.ravel(), q.ravel()
            acc = np.zeros((p.size, 3))
            for dq in offsets:
                for dp in offsets:
                    acc += self._shade(p + dp, q + dq, var_px)
            r2 = ((p - cx) ** 2 + (q - cy) ** 2) / self.camera.focal_px**2
            acc *= ((1.0 + r2) ** (-2.0 * self.opts["vignetting"]) / (k * k))[:, None]
            out[r0:r1] = acc.reshape(r1 - r0, width, 3)
        return out

    # -- ground truth --------------------------------------------------------------

    def truth(self) -> dict:
        """Every listed lattice corner: index, pixel, visibility, occlusion, step, clearance."""
        camera, s = self.camera, self.spacing
        width, height = camera.size
        empty = {
            "ij": np.zeros((0, 2), dtype=np.int64),
            "pq": np.zeros((0, 2)),
            "visible": np.zeros(0, dtype=bool),
            "occluded": np.zeros(0, dtype=bool),
            "step_px": np.zeros(0),
            "clearance_px": np.zeros(0),
            "visible_geometric": np.zeros(0, dtype=bool),
            "contrast_sigmas": np.zeros(0),
            "psf_px": np.zeros(0),
        }
        if self.pattern == "planks":
            return empty
        # A lattice cell's image has area f^2 h s^2 / depth^3 px^2, and the two families of
        # grid lines can be step_px apart only where that area is >= step_px^2.
        max_depth = (camera.focal_px**2 * camera.height * s * s / _MIN_LISTED_STEP_PX**2) ** (
            1.0 / 3.0
        )
        frame = np.array(
            [[0.0, 0.0], [width - 1.0, 0.0], [width - 1.0, height - 1.0], [0.0, height - 1.0]]
        )
        region = _clip_polygon(frame, self.Hi[2] - np.array([0.0, 0.0, 1.0 / max_depth]))
        if len(region) < 3:
            return empty
        hom = np.column_stack([region, np.ones(len(region))]) @ self.Hi.T
        floor = hom[:, :2] / hom[:, 2:3]
        lo = np.floor(floor.min(axis=0) / s).astype(int) - 1
        hi = np.ceil(floor.max(axis=0) / s).astype(int) + 1
        if self.pattern == "checkerboard":
            (nx, ny), (i0, j0) = self.opts["board"]["squares"], self.opts["board"]["origin"]
            lo = np.maximum(lo, [i0 + 1, j0 + 1])
            hi = np.minimum(hi, [i0 + nx - 1, j0 + ny - 1])
        if np.any(hi < lo):
            return empty
        count = int(np.prod(hi - lo + 1))
        if count > 50_000_000:
            raise InputError(
                f"the frame sees about {count} lattice corners; use a larger spacing or a smaller image"
            )
        ii, jj = np.meshgrid(
            np.arange(lo[0], hi[0] + 1), np.arange(lo[1], hi[1] + 1), indexing="ij"
        )
        ij = np.column_stack([ii.ravel(), jj.ravel()])
        xy = ij * s
        hom = np.column_stack([xy, np.ones(len(xy))]) @ self.H.T
        depth = hom[:, 2]
        ok = depth > 0
        pq = np.full((len(xy), 2), -1.0)
        pq[ok] = hom[ok, :2] / depth[ok, None]
        ok &= (pq[:, 0] >= 0) & (pq[:, 0] <= width - 1) & (pq[:, 1] >= 0) & (pq[:, 1] <= height - 1)
        ij, xy, pq = ij[ok], xy[ok], pq[ok]
        # Distance to the images of the four neighbouring grid lines (x = (i +- 1) s and
        # y = (j +- 1) s): the image line of x = a is (H^-1)[0] - a (H^-1)[2].
        step = np.full(len(ij), np.inf)
        hom_pq = np.column_stack([pq, np.ones(len(pq))])
        for axis in (0, 1):
            for sign in (-1, 1):
                a = (xy[:, axis] + sign * s)[:, None]
                lines = self.Hi[axis][None, :] - a * self.Hi[2][None, :]
                dist = np.abs(np.sum(lines * hom_pq, axis=1)) / np.hypot(lines[:, 0], lines[:, 1])
                step = np.minimum(step, dist)
        keep = step >= _MIN_LISTED_STEP_PX
        ij, xy, pq, step = ij[keep], xy[keep], pq[keep], step[keep]
        hom_pq = np.column_stack([pq, np.ones(len(pq))])
        clearance = np.minimum.reduce(
            [pq[:, 0], width - 1 - pq[:, 0], pq[:, 1], height - 1 - pq[:, 1]]
        )
        clearance = np.minimum(clearance, hom_pq @ self.horizon)
        beyond = np.zeros(len(ij), dtype=bool)
        if self.wall is not None:
            n, c = np.array(self.wall["normal"]), self.wall["offset"]
            beyond = xy @ n >= c
            clearance = np.minimum(clearance, hom_pq @ self.wall_line)
        occluded = np.zeros(len(ij), dtype=bool)
        for prism in self.prisms:
            distance = _signed_distance(pq, prism.hull)
            occluded |= distance < 0
            clearance = np.minimum(clearance, distance)
        rug = self.opts["rug"]
        if rug is not None:
            angle = np.radians(rug["angle_deg"])
            rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
            local = (xy - rug["centre"]) @ rot
            a, b = rug["size"]
            occluded |= (np.abs(local[:, 0]) < a / 2) & (np.abs(local[:, 1]) < b / 2)
            outline = (
                rug["centre"]
                + (np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]) * [a / 2, b / 2]) @ rot.T
            )
            near = 1e-3 * camera.height
            outline = _clip_polygon(outline, self.H[2] - np.array([0.0, 0.0, near]))
            if len(outline) >= 3:
                hom_rug = np.column_stack([outline, np.ones(len(outline))]) @ self.H.T
                clearance = np.minimum(
                    clearance, _signed_distance(pq, hom_rug[:, :2] / hom_rug[:, 2:3])
                )
        visible = ~beyond & ~occluded & (step >= self.opts["min_step_px"])
        missing = self.opts.get("missing_grout", 0.0) if self.pattern == "tiles" else 0.0
        if missing > 0:  # a corner needs two of its four grout segments to be seen
            i, j = ij.T
            drawn = sum(
                _grout_drawn(self.key, line, cell, axis, missing)
                for line, cell, axis in ((i, j - 1, 0), (i, j, 0), (j, i - 1, 1), (j, i, 1))
            )
            visible &= drawn >= 2
        geometric = visible.copy()
        contrast = np.full(len(ij), np.inf)
        psf_px = np.full(len(ij), np.nan)
        k = self.opts["resolvable_sigmas"]
        if k > 0 and visible.any():
            index = np.flatnonzero(visible)
            contrast[index], psf = self._resolvability(xy[index], pq[index])
            psf_px[index] = psf
            contrast[~visible] = 0.0
            # Resolved: each of the two lines shows at k noise standard deviations, and
            # no occluder's or frame's edge comes within 3 PSF widths of the corner.
            visible[index] &= (contrast[index] >= k) & (clearance[index] >= 3.0 * psf)
        return {
            "ij": ij.astype(np.int64),
            "pq": pq,
            "visible": visible,
            "visible_geometric": geometric,
            "contrast_sigmas": contrast,
            "occluded": occluded,
            "step_px": step,
            "clearance_px": clearance,
            "psf_px": psf_px,
        }

    def _resolvability(self, xy: np.ndarray, pq: np.ndarray):
        """How well each corner's two lattice lines show in the photo, in units of the
        photo's noise, and the PSF's width there (px).

        On each line, a quarter of a cell along it on either side of the corner, the
        noise-free radiance the renderer would draw (its own prefilter: the pixel, the
        lens blur, the defocus at that depth, the lighting, vignetting, exposure) is
        compared with that 1, 2, 3 and 5 px across it on both sides: the line's contrast
        is the larger of a ridge's (the line against its sides' mean) and an edge's (half
        the difference of its sides), the best offset and side. A corner's is that of
        the fainter of its two lines (for parquet, or the amplitude of its grain if that
        is larger), over the standard deviation of the gray value (the
        mean of the channels, as detectors see it) at that radiance: shot and read noise
        of the sensor and the 8-bit rounding of the sRGB values, each carried to linear
        radiance (JPEG's error is not modelled).
        """
        opts, s = self.opts, self.spacing
        width, height = self.camera.size
        var_px = 1.0 / 12.0 + opts["optics_blur_px"] ** 2
        n = len(xy)
        offsets_px = np.array([1.0, 2.0, 3.0, 5.0])
        best = np.full((n, 2), 0.0)
        level = np.zeros((n, 2))
        for axis in (0, 1):
            along = np.zeros(2)
            along[1 - axis] = 0.25 * s
            for sign in (-1.0, 1.0):
                P = xy + sign * along  # on the line
                hom = np.column_stack([P, np.ones(n)]) @ self.H.T
                p0 = hom[:, :2] / hom[:, 2:3]
                # px per floor unit across the line: the image of a unit step along axis.
                e = np.zeros(2)
                e[axis] = 1e-3 * s
                hom1 = np.column_stack([P + e, np.ones(n)]) @ self.H.T
                per_unit = np.linalg.norm(hom1[:, :2] / hom1[:, 2:3] - p0, axis=1) / (1e-3 * s)
                pts = [P]
                for d in offsets_px:
                    shift = np.zeros((n, 2))
                    shift[:, axis] = d / np.maximum(per_unit, 1e-12)
                    pts += [P + shift, P - shift]
                floor = np.concatenate(pts)
                homf = np.column_stack([floor, np.ones(len(floor))]) @ self.H.T
                ok = homf[:, 2] > 0
                pix = np.where(ok[:, None], homf[:, :2] / np.where(ok, homf[:, 2], 1.0)[:, None], 0.0)
                radiance = self._shade(pix[:, 0], pix[:, 1], var_px).mean(axis=1)
                cx, cy = (width - 1) / 2.0, (height - 1) / 2.0
                r2 = ((pix[:, 0] - cx) ** 2 + (pix[:, 1] - cy) ** 2) / self.camera.focal_px**2
                radiance = radiance * (1.0 + r2) ** (-2.0 * opts["vignetting"]) * opts["exposure"]
                values = radiance.reshape(1 + 2 * len(offsets_px), n)
                on, plus, minus = values[0], values[1::2], values[2::2]
                ridge = np.abs(on[None] - 0.5 * (plus + minus))
                edge = 0.5 * np.abs(plus - minus)
                c = np.maximum(ridge, edge).max(axis=0)
                better = c > best[:, axis]
                best[better, axis] = c[better]
                level[better, axis] = values[:, better].mean(axis=0)
        weakest = np.argmin(best, axis=1)
        contrast = best[np.arange(n), weakest]
        signal = np.clip(level[np.arange(n), weakest], 1e-6, 1.0)
        view = _View(self.Hi, pq[:, 0], pq[:, 1], var_px, opts["defocus_px"], self.w_focus)
        if self.pattern == "parquet":
            # A parquet's blocks show by their grain as much as by their edges: the
            # amplitude of the grain's rings and figure (see _grain) after the blur, on
            # the finer-resolved of the two grain directions at the corner.
            hom = np.column_stack([xy, np.ones(n)]) @ self.H.T
            p0 = hom[:, :2] / hom[:, 2:3]
            per_metre = []
            for axis in (0, 1):
                e = np.zeros(2)
                e[axis] = 1e-3 * s
                hom1 = np.column_stack([xy + e, np.ones(n)]) @ self.H.T
                per_metre.append(np.linalg.norm(hom1[:, :2] / hom1[:, 2:3] - p0, axis=1) / (1e-3 * s) * self.upm)
            sig_m = view.sigma / np.maximum(np.maximum(per_metre[0], per_metre[1]), 1e-12)
            grain = 0.05 * np.exp(-2.0 * np.pi**2 * (sig_m / 0.004) ** 2) + 0.04 * np.exp(
                -2.0 * np.pi**2 * (sig_m / 0.017) ** 2)
            contrast = np.maximum(contrast, grain * signal)
        channels = 3.0 if opts["color"] else 1.0
        var = np.zeros(n)
        if opts["full_well"] is not None:
            var += (signal * opts["full_well"] + opts["read_noise"] ** 2) / opts["full_well"] ** 2
        # 8-bit rounding: 1/sqrt(12) DN, over the slope of the sRGB curve (DN per linear unit).
        slope = 255.0 * np.where(signal <= 0.0031308, 12.92, 1.055 / 2.4 * signal ** (1.0 / 2.4 - 1.0))
        var += (1.0 / np.sqrt(12.0) / slope) ** 2
        sigma = np.sqrt(var / channels)
        return contrast / sigma, view.sigma


def _photograph(radiance: np.ndarray, opts: dict, rng: np.random.Generator):
    """Sensor and camera pipeline: linear radiance -> saved 8-bit image (and its JPEG).

    Exposure scales the radiance; the sensor collects ``full_well`` electrons from a
    white surface at exposure 1, with shot noise (Gaussian, variance = signal) and read
    noise (``read_noise`` electrons); the sRGB curve and 8-bit rounding follow (from a
    table over 2^16 linear levels: its own rounding moves no value by 0.03 DN).
    """
    signal = radiance * np.float32(opts["exposure"])
    if not opts["color"]:
        signal = signal @ np.array([0.2126, 0.7152, 0.0722], dtype=np.float32)
    if opts["full_well"] is not None:  # in place: fresh 12 MP arrays cost more than the arithmetic
        full_well = np.float32(opts["full_well"])
        np.maximum(signal, np.float32(0.0), out=signal)
        signal *= full_well  # electrons
        noise = rng.standard_normal(signal.shape, dtype=np.float32)
        spread = signal + np.float32(opts["read_noise"]) ** 2
        np.sqrt(spread, out=spread)
        noise *= spread
        signal += noise
        signal /= full_well
    signal *= np.float32(_LUT_SIZE - 1)
    signal += np.float32(0.5)
    np.clip(signal, 0.0, _LUT_SIZE - 1, out=signal)
    image = _SRGB_LUT[signal.astype(np.uint16)]
    if opts["jpeg_quality"] is None:
        return image, None
    import cv2

    bgr = image if image.ndim == 2 else np.ascontiguousarray(image[..., ::-1])
    ok, encoded = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(opts["jpeg_quality"])])
    if not ok:  # pragma: no cover - OpenCV fails only on broken builds
        raise InputError("OpenCV could not encode the image as JPEG")
    return _decode(encoded.tobytes(), color=image.ndim == 3), encoded.tobytes()


_LUT_SIZE = 1 << 16
_SRGB_LUT = np.round(_srgb(np.arange(_LUT_SIZE) / (_LUT_SIZE - 1.0)) * 255.0).astype(np.uint8)


def _decode(data: bytes, color: bool) -> np.ndarray:
    import cv2

    flag = cv2.IMREAD_COLOR if color else cv2.IMREAD_GRAYSCALE
    image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flag)
    if image is None:
        raise InputError("the image data cannot be decoded")
    return image[..., ::-1].copy() if color else image


# -- options -----------------------------------------------------------------------------


def _check_colour(value, name: str) -> list:
    try:
        colour = [float(v) for v in value]
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name} must be three sRGB numbers in [0, 1], got {value!r}") from exc
    if len(colour) != 3 or not all(0.0 <= v <= 1.0 for v in colour):
        raise InputError(f"{name} must be three sRGB numbers in [0, 1], got {value!r}")
    return colour


def _check_options(opts: dict, pattern: str) -> None:
    """Refuse option values that cannot work, naming the option."""
    if not isinstance(opts["color"], (bool, np.bool_)):
        raise InputError(f"color must be True or False, got {opts['color']!r}")
    supersample = opts["supersample"]
    if (
        isinstance(supersample, bool)
        or not isinstance(supersample, (int, np.integer))
        or not 1 <= supersample <= 16
    ):
        raise InputError(f"supersample must be an integer from 1 to 16, got {supersample!r}")
    noise_seed = opts["noise_seed"]
    if noise_seed is not None and (isinstance(noise_seed, bool) or not isinstance(noise_seed, (int, np.integer))
                                   or noise_seed < 0):
        raise InputError(f"noise_seed must be None or an integer >= 0, got {noise_seed!r}")
    for name in (
        "min_step_px",
        "resolvable_sigmas",
        "optics_blur_px",
        "defocus_px",
        "vignetting",
        "lighting",
        "highlights",
        "read_noise",
    ):
        value = opts[name]
        if (
            isinstance(value, bool)
            or not isinstance(value, (int, float, np.number))
            or not np.isfinite(value)
            or value < 0
        ):
            raise InputError(f"{name} must be a finite number >= 0, got {value!r}")
    opts["exposure"] = as_positive(opts["exposure"], "exposure")
    if opts["full_well"] is not None:
        opts["full_well"] = as_positive(opts["full_well"], "full_well")
    quality = opts["jpeg_quality"]
    if quality is not None and (
        isinstance(quality, bool)
        or not isinstance(quality, (int, np.integer))
        or not 1 <= quality <= 100
    ):
        raise InputError(
            f"jpeg_quality must be None (no JPEG) or an integer from 1 to 100, got {quality!r}"
        )
    for name in ("tile_colour", "grout_colour", "wood_colour"):
        if name in opts:
            opts[name] = _check_colour(opts[name], name)
    if "missing_grout" in opts:
        value = opts["missing_grout"]
        if (
            isinstance(value, bool)
            or not isinstance(value, (int, float, np.number))
            or not 0 <= value < 1
        ):
            raise InputError(f"missing_grout must be a fraction in [0, 1), got {value!r}")
    for name in ("grout_width", "joint_width", "plank_length"):
        if name in opts:
            opts[name] = as_positive(opts[name], name)
    if pattern == "parquet" and (
        not isinstance(opts["slats"], (int, np.integer)) or opts["slats"] < 2
    ):
        raise InputError(f"slats must be an integer >= 2, got {opts['slats']!r}")
    if pattern == "checkerboard":
        try:
            nx, ny = (int(v) for v in opts["board"]["squares"])
            i0, j0 = (int(v) for v in opts["board"]["origin"])
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(
                f"board must give 'squares' (nx, ny) and 'origin' (i0, j0): {exc}"
            ) from exc
        if nx < 2 or ny < 2:
            raise InputError(f"the board needs at least 2 x 2 squares, got {nx} x {ny}")
    if opts["rug"] is not None:
        if not isinstance(opts["rug"], dict) or not {"centre", "size", "angle_deg"} <= set(
            opts["rug"]
        ):
            raise InputError(
                "rug must be None, True, False or a dict with 'centre', 'size' and 'angle_deg'"
            )
    if not isinstance(opts["furniture"], list):
        raise InputError("furniture must be a number of pieces or a list of piece dicts")


def _resolve(
    camera: Camera, pattern: str, spacing: float, unit: str, difficulty: str, seed: int, given: dict
) -> dict:
    """Every option of a render, from `given` or else drawn from the seed."""
    known = (
        set(_GENERAL_OPTIONS)
        | set(_PHOTOMETRY[difficulty])
        | set(_SCENE_OPTIONS)
        | set(_MATERIAL_OPTIONS[pattern])
    )
    unknown = sorted(set(given) - known)
    if unknown:
        raise InputError(
            f"unknown option(s) {', '.join(unknown)} for pattern {pattern!r}; "
            f"known: {', '.join(sorted(known))}"
        )
    given = copy.deepcopy(given)
    upm = 1.0 / METRES_PER_UNIT[unit]
    wall_chance, rug_chance, furniture_range = _SCENE_PRESETS[difficulty]
    opts = {**_GENERAL_OPTIONS, **_PHOTOMETRY[difficulty]}
    for name in opts:
        if name in given:
            opts[name] = given[name]

    samples = _view_samples(camera, 30.0 * camera.height, rows=(0.05, 1.0))
    material = _draw_material(pattern, spacing, _rng(seed, "material"), upm, camera, difficulty)
    for name in _MATERIAL_OPTIONS[pattern]:
        opts[name] = given.get(name, material[name])
    if pattern == "checkerboard" and isinstance(
        given.get("board"), dict
    ):  # a partial board: the rest drawn
        opts["board"] = {**material["board"], **given["board"]}

    rng = _rng(seed, "wall")
    if "wall" in given:
        opts["wall"] = _wall_spec(camera, given["wall"], rng, upm)
    else:
        opts["wall"] = _draw_wall(camera, rng, upm, wall_chance)
        if (
            opts["wall"] is not None and pattern == "checkerboard"
        ):  # a drawn wall stands behind the board
            board = opts["board"]
            (nx, ny), (i0, j0), margin = board["squares"], board["origin"], board["margin"]
            sheet = np.array([[i0, j0], [i0 + nx, j0], [i0, j0 + ny], [i0 + nx, j0 + ny]]) * spacing
            sheet = sheet + np.array([[-1, -1], [1, -1], [-1, 1], [1, 1]]) * margin
            reach = float((sheet @ np.array(opts["wall"]["normal"])).max() + 0.3 * upm)
            opts["wall"]["offset"] = max(opts["wall"]["offset"], reach)
    if opts["wall"] is not None and len(samples):
        wall_n, wall_c = np.array(opts["wall"]["normal"]), opts["wall"]["offset"]
        samples = samples[samples @ wall_n < wall_c - 0.3 * upm]

    rng = _rng(seed, "furniture")
    furniture = given.get("furniture", None)
    if furniture is None or isinstance(furniture, (bool, int, np.integer)):
        count = furniture_range if furniture is None else (int(furniture), int(furniture))
        if count[0] < 0:
            raise InputError(
                f"furniture must be a number of pieces >= 0 or a list of pieces, got {furniture!r}"
            )
        furniture = _draw_furniture(camera, rng, upm, count, samples)
    opts["furniture"] = furniture

    rng = _rng(seed, "rug")
    rug = given.get("rug", None)
    if rug is None or isinstance(rug, bool):
        chance = rug_chance if rug is None else float(rug)
        rug = _draw_rug(
            camera, rng, upm, 0.0 if pattern == "checkerboard" and rug is None else chance, samples
        )
    elif rug is False:
        rug = None
    opts["rug"] = rug

    opts["lights"] = (
        given["lights"]
        if "lights" in given
        else _draw_lights(camera, _rng(seed, "lights"), upm, samples)
    )
    _check_options(opts, pattern)
    return opts


def _check_scene(camera, pattern, spacing, unit, difficulty, seed) -> tuple:
    if not isinstance(camera, Camera):
        raise InputError(f"camera must be a floorcal.synthetic.Camera, got {type(camera).__name__}")
    if pattern not in PATTERNS:
        raise InputError(f"unknown pattern {pattern!r}; use one of {', '.join(PATTERNS)}")
    if difficulty not in DIFFICULTIES:
        raise InputError(f"unknown difficulty {difficulty!r}; use one of {', '.join(DIFFICULTIES)}")
    spacing = as_positive(spacing, "spacing")
    unit = check_unit(unit)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(f"seed must be an integer >= 0, got {seed!r}")
    width, height = camera.size
    if not (
        isinstance(width, (int, np.integer))
        and isinstance(height, (int, np.integer))
        and width >= 8
        and height >= 8
    ):
        raise InputError(
            f"camera size must be two integers >= 8 (width, height), got {camera.size!r}"
        )
    for name in ("height", "focal_px"):
        as_positive(getattr(camera, name), f"camera {name}")
    return spacing, unit, int(seed)


# -- the result --------------------------------------------------------------------------


def _json_value(value):
    """NumPy scalars and arrays in user-given options, for json.dumps."""
    if isinstance(value, (np.ndarray, np.generic)):
        return value.tolist()
    raise TypeError(f"options hold a {type(value).__name__}, which JSON cannot store")


_FORMAT = "floorcal-render-1"


@dataclass(frozen=True, eq=False)
class Render:
    """A synthetic floor photo and its exact ground truth.

    Attributes
    ----------
    image : (H, W, 3) or (H, W) uint8 ndarray
        What the camera saves: RGB (or grey with ``color=False``), JPEG-decoded when
        ``jpeg_quality`` is set.
    floor_map : ProjectiveMap
        The exact map floor (lattice frame, `unit`) -> pixels, OpenCV convention
        (integer values are pixel centres, p right, q down); ``camera.floor_map()``.
    camera : Camera
    pattern, unit, difficulty : str
    spacing : float
        The lattice spacing, `unit` (tile, block or square side; plank width).
    seed : int
    options : dict
        Every option, resolved: ``render(camera, pattern, spacing, unit=unit,
        difficulty=difficulty, seed=seed, **options)`` draws the same image.
    corners_pq : (N, 2) float ndarray, pixels
        Image positions of the lattice corners inside the frame (0 <= p <= W - 1,
        0 <= q <= H - 1) and in front of the camera whose neighbouring grid lines are at
        least 1 px away in the image (nearer the horizon they are infinitely many).
        Tiles and parquet: every such lattice point; checkerboard: the board's inner
        corners (where four squares meet); planks: none (N = 0: no lattice).
        Sorted by i, then j.
    corners_ij : (N, 2) int ndarray
        Lattice index; corner (i, j) is the floor point (i*spacing, j*spacing).
    visible : (N,) bool ndarray
        On the floor before the wall, not occluded, with its neighbouring grid lines at
        least ``options["min_step_px"]`` away in the image, for tiles at least two of its
        four grout segments drawn (the geometric test), and resolved by the photo: both
        its lines show at ``options["resolvable_sigmas"]`` (3) noise standard deviations
        per pixel after the render's own blur, defocus, lighting and exposure (for
        parquet, its lines or its grain), and no occluder's or frame's edge within three
        PSF widths. ``ground_truth(..., resolvable_sigmas=0)`` gives the geometric test
        alone.
    occluded : (N,) bool ndarray
        Covered by furniture (inside its silhouette) or under the rug.
    step_px : (N,) float ndarray, pixels
        Distance from the corner to the images of its four neighbouring grid lines
        (the smallest): how far apart the grid lines are there.
    clearance_px : (N,) float ndarray, pixels
        Distance to the nearest frame edge, horizon, wall foot, furniture silhouette or
        rug edge; negative inside an occluder or beyond the wall.
    encoded : bytes or None
        The JPEG file, when the render is JPEG-compressed.
    """

    image: np.ndarray
    floor_map: ProjectiveMap
    camera: Camera
    pattern: str
    spacing: float
    unit: str
    difficulty: str
    seed: int
    options: dict
    corners_pq: np.ndarray
    corners_ij: np.ndarray
    visible: np.ndarray
    occluded: np.ndarray
    step_px: np.ndarray
    clearance_px: np.ndarray
    encoded: bytes | None = None

    def __post_init__(self):
        for name in (
            "image",
            "corners_pq",
            "corners_ij",
            "visible",
            "occluded",
            "step_px",
            "clearance_px",
        ):
            array = np.array(getattr(self, name))
            array.flags.writeable = False
            object.__setattr__(self, name, array)
        object.__setattr__(self, "options", copy.deepcopy(self.options))

    @property
    def has_lattice(self) -> bool:
        """False for "planks", whose joints form no lattice."""
        return self.pattern != "planks"

    @property
    def corners_xy(self) -> np.ndarray:
        """(N, 2) floor points of the corners, `unit`."""
        return self.corners_ij * self.spacing

    def truth(self) -> dict:
        """The ground truth as a JSON-ready dict (what :meth:`save` writes beside the image)."""
        return {
            "format": _FORMAT,
            "note": (
                "corner (i, j) is the floor point (i*spacing, j*spacing) in `unit`; pq in px, "
                "OpenCV convention (integer values are pixel centres, p right, q down)"
            ),
            "image_sha256": hashlib.sha256(np.ascontiguousarray(self.image).tobytes()).hexdigest(),
            "image_shape": list(self.image.shape),
            "pattern": self.pattern,
            "spacing": self.spacing,
            "unit": self.unit,
            "difficulty": self.difficulty,
            "seed": self.seed,
            "camera": {**asdict(self.camera), "size": list(self.camera.size)},
            "floor_map": {**self.floor_map.as_dict(), "front": self.floor_map.front},
            "options": self.options,
            "corners": {
                "ij": self.corners_ij.tolist(),
                "pq": self.corners_pq.tolist(),
                "visible": self.visible.tolist(),
                "occluded": self.occluded.tolist(),
                "step_px": self.step_px.tolist(),
                "clearance_px": self.clearance_px.tolist(),
            },
        }

    def save(self, path, *, overwrite: bool = False) -> Path:
        """Write the image (PNG, or JPEG by suffix) and its ground truth beside it.

        A ``.jpg``/``.jpeg`` path takes the render's own JPEG bytes (so the file holds
        exactly :attr:`image`); a render made without JPEG must be saved as ``.png``.
        The truth goes to the same path with suffix ``.json``. Returns that path.
        """
        path = Path(path)
        sidecar = path.with_suffix(".json")
        suffix = path.suffix.lower()
        if suffix not in (".png", ".jpg", ".jpeg"):
            raise InputError(f"save as .png, .jpg or .jpeg, not {path.name!r}")
        if suffix != ".png" and self.encoded is None:
            raise InputError(
                "this render is not JPEG-compressed: save it as .png, or render with jpeg_quality=..."
            )
        for target in (path, sidecar):
            if target.exists() and not overwrite:
                raise InputError(f"{target} exists; pass overwrite=True to replace it")
        if suffix == ".png":
            import cv2

            ok, data = cv2.imencode(
                ".png", self.image if self.image.ndim == 2 else self.image[..., ::-1]
            )
            if not ok:  # pragma: no cover
                raise InputError("OpenCV could not encode the image as PNG")
            path.write_bytes(data.tobytes())
        else:
            path.write_bytes(self.encoded)
        sidecar.write_text(json.dumps(self.truth(), indent=1, default=_json_value) + "\n")
        return sidecar

    @classmethod
    def load(cls, path) -> Render:
        """Read an image saved by :meth:`save` and its ground truth (``.json`` beside it)."""
        path = Path(path)
        sidecar = path.with_suffix(".json")
        if not path.exists() or not sidecar.exists():
            raise InputError(f"{path} and its ground truth {sidecar.name} must both exist")
        try:
            record = json.loads(sidecar.read_text())
        except json.JSONDecodeError as exc:
            raise InputError(f"{sidecar} is not valid JSON: {exc}") from exc
        if record.get("format") != _FORMAT:
            raise InputError(
                f"{sidecar} is not a floorcal render ground truth (format {_FORMAT!r})"
            )
        data = path.read_bytes()
        image = _decode(data, color=len(record["image_shape"]) == 3)
        if (
            hashlib.sha256(np.ascontiguousarray(image).tobytes()).hexdigest()
            != record["image_sha256"]
        ):
            raise InputError(
                f"{path.name} does not match its ground truth {sidecar.name} (pixels differ)"
            )
        camera = Camera(**{**record["camera"], "size": tuple(record["camera"]["size"])})
        corners = record["corners"]
        return cls(
            image=image,
            floor_map=ProjectiveMap(**record["floor_map"]),
            camera=camera,
            pattern=record["pattern"],
            spacing=record["spacing"],
            unit=record["unit"],
            difficulty=record["difficulty"],
            seed=record["seed"],
            options=record["options"],
            encoded=data if path.suffix.lower() in (".jpg", ".jpeg") else None,
            **_corner_fields(
                {
                    "pq": np.array(corners["pq"], dtype=float).reshape(-1, 2),
                    "ij": np.array(corners["ij"], dtype=np.int64).reshape(-1, 2),
                    **{key: np.array(corners[key], dtype=bool) for key in ("visible", "occluded")},
                    **{
                        key: np.array(corners[key], dtype=float)
                        for key in ("step_px", "clearance_px")
                    },
                }
            ),
        )


def _corner_fields(truth: dict) -> dict:
    """Render's corner attributes from a truth dict (keys as _Scene.truth returns them)."""
    return {
        "corners_pq": truth["pq"],
        "corners_ij": truth["ij"],
        "visible": truth["visible"],
        "occluded": truth["occluded"],
        "step_px": truth["step_px"],
        "clearance_px": truth["clearance_px"],
    }


# -- the public functions ----------------------------------------------------------------


def render(
    camera: Camera,
    pattern: str = "tiles",
    spacing: float = 30.0,
    *,
    unit: str = "cm",
    difficulty: str = "moderate",
    seed: int = 0,
    **options,
) -> Render:
    """Render a floor photo with its exact ground truth.

    Parameters
    ----------
    camera : Camera
        The pinhole camera; its ``size`` is the image size. It may stand anywhere over
        the lattice (``x``, ``y``, ``yaw_deg``): the lattice is generally not aligned
        with the image.
    pattern : {"tiles", "parquet", "checkerboard", "planks"}
        Square tiles with grout lines; chessboard parquet (square blocks of slats whose
        grain turns 90 degrees from block to block, low contrast, faint joints); a
        printed checkerboard lying on another floor; planks with staggered end joints
        (no lattice: a case a detector must refuse).
    spacing : float
        Lattice spacing in `unit`: the tile, block or board square side; the plank width.
    unit : str
        Floor unit ("cm", "mm", "m", "in", "ft"); physical sizes (grain, grout,
        furniture, the room) follow from it.
    difficulty : {"easy", "moderate", "hard"}
        Preset photometry and scene clutter (see :data:`DIFFICULTIES` and the module
        docstring); any preset value can be overridden in `options`.
    seed : int
        Seeds everything not given in `options`, one independent stream per part.
    **options
        Overrides, each kept in ``Render.options``:

        - ``color`` (True): RGB, or grey (H, W) if False.
        - ``supersample`` (1): k x k sub-pixel samples per pixel (slower reference).
        - ``noise_seed`` (None: `seed`): the seed of the sensor noise alone; other values
          photograph the same scene again, with new noise.
        - ``min_step_px`` (3.0): grid lines nearer than this make a corner not visible.
        - ``resolvable_sigmas`` (3.0): a corner is visible only where both its lines
          show at this many noise standard deviations (0: no such test; see
          ``Render.visible``).
        - ``optics_blur_px``, ``defocus_px``: lens blur and defocus at infinite depth
          (Gaussian standard deviations, px); ``vignetting`` (0: none, 1: cos^4);
          ``lighting`` (strength of uneven light), ``highlights`` (0: no reflections of
          the ceiling lights); ``exposure``; ``full_well`` (electrons at white, None:
          no noise) and ``read_noise`` (electrons); ``jpeg_quality`` (None: no JPEG).
        - ``wall``: None/False (open floor to the horizon), a distance (a wall facing the
          camera that far ahead, along the lattice axis nearest the view), or a dict
          ``{"normal": (nx, ny), "offset": c, ...}`` for the wall on the floor line
          nx*x + ny*y = c, the camera on the side below c.
        - ``furniture``: a number of pieces placed at random, or a list of piece dicts
          (``{"kind": "chair", "centre", "angle_deg", "width", "depth", "height",
          "leg_width", "round", "colour"}`` or ``{"kind": "pole", "centre", "radius",
          "height", "foot_radius", "colour"}``, lengths in `unit`).
        - ``rug``: True/False, or ``{"centre", "size", "angle_deg", "colour",
          "border_colour"}``.
        - ``lights``: the room's lighting (see a resolved ``Render.options``).
        - Pattern materials (a partial ``board`` dict keeps the drawn values of the rest):

          - tiles: ``grout_width``, ``tile_colour``, ``grout_colour`` (sRGB in [0, 1]),
            ``tile_variation``, ``missing_grout`` (the fraction of grout segments, one
            tile side each, not drawn), ``gloss``;
          - parquet: ``slats``, ``joint_width``, ``joint_darkness``, ``wood_colour``,
            ``block_contrast``, ``sheen`` (the relative tone difference of the two grain
            directions), ``gloss``;
          - checkerboard: ``board`` (``{"squares": (nx, ny), "origin": (i0, j0),
            "margin", "paper_colour", "ink_colour", "background"}``: squares
            i0 <= i < i0 + nx, j0 <= j < j0 + ny, black where i + j is odd), ``gloss``;
          - planks: ``plank_length``, ``joint_width``, ``joint_darkness``,
            ``wood_colour``, ``gloss``.

    Returns
    -------
    Render

    Raises
    ------
    InputError
        For an unknown pattern, difficulty, unit or option, a non-positive spacing, a
        seed that is not a non-negative integer, or option values that cannot work.

    Examples
    --------
    >>> camera = Camera(height=120.0, pitch_deg=50.0, focal_px=300.0, size=(160, 120), yaw_deg=20.0)
    >>> r = render(camera, "checkerboard", 5.0, difficulty="easy", seed=1)
    >>> r.image.shape, r.image.dtype.name
    ((120, 160, 3), 'uint8')
    >>> bool(np.allclose(r.floor_map.to_image(r.corners_xy), r.corners_pq))
    True
    """
    spacing, unit, seed = _check_scene(camera, pattern, spacing, unit, difficulty, seed)
    opts = _resolve(camera, pattern, spacing, unit, difficulty, seed, options)
    scene = _Scene(camera, pattern, spacing, unit, seed, opts)
    truth = scene.truth()
    noise_seed = seed if opts["noise_seed"] is None else int(opts["noise_seed"])
    image, encoded = _photograph(scene.radiance(), opts, _rng(noise_seed, "noise"))
    return Render(
        image=image,
        floor_map=camera.floor_map(),
        camera=camera,
        pattern=pattern,
        spacing=spacing,
        unit=unit,
        difficulty=difficulty,
        seed=seed,
        options=opts,
        encoded=encoded,
        **_corner_fields(truth),
    )


def ground_truth(
    camera: Camera,
    pattern: str = "tiles",
    spacing: float = 30.0,
    *,
    unit: str = "cm",
    difficulty: str = "moderate",
    seed: int = 0,
    **options,
) -> dict:
    """The corners :func:`render` would list, without drawing the image (fast).

    Returns a dict with "ij", "pq", "visible", "occluded", "step_px", "clearance_px"
    (as in :class:`Render`), "visible_geometric" (on the floor, unoccluded, lines
    ``min_step_px`` apart), "contrast_sigmas" (the fainter line's contrast over the
    noise, per pixel), "psf_px" (the blur's width at the corner; NaN where not
    computed) and "options" (resolved).
    """
    spacing, unit, seed = _check_scene(camera, pattern, spacing, unit, difficulty, seed)
    opts = _resolve(camera, pattern, spacing, unit, difficulty, seed, options)
    return {**_Scene(camera, pattern, spacing, unit, seed, opts).truth(), "options": opts}


# Spacings (cm; checkerboard squares follow the camera height) and camera poses of the
# scene suite. Poses: height (cm), pitch below the
# horizontal (deg), horizontal field of view (deg), largest roll (deg); "hard" looks low
# and far, with the horizon often in view.
_SUITE_SPACINGS = {
    "tiles": (20.0, 30.0, 40.0, 60.0),
    "parquet": (15.0, 20.0, 25.0, 30.0),
    "planks": (10.0, 15.0, 20.0),
}
_SUITE_POSES = {
    "easy": ((60.0, 150.0), (45.0, 80.0), (50.0, 70.0), 3.0),
    "moderate": ((30.0, 150.0), (30.0, 70.0), (50.0, 80.0), 5.0),
    "hard": ((20.0, 100.0), (12.0, 35.0), (60.0, 90.0), 8.0),
}
# A grid scene of the suite shows at least this many visible corners (at 640 px wide).
_SUITE_MIN_VISIBLE = 16


def scene_suite(n: int = 60, seed: int = 0, size=(640, 480)) -> list:
    """Seeded scenes for benchmarks and tests, spread over patterns, difficulty and poses.

    Scene k has pattern ``PATTERNS[k % 4]`` and difficulty ``DIFFICULTIES[(k // 4) % 3]``,
    so any 12 consecutive scenes cover every pair. Each camera stands anywhere over the
    lattice (position within a cell, any yaw), at a height, pitch and field of view
    drawn for its difficulty; grid scenes are drawn again until they show at least 16
    visible corners. The same `n` and `seed` give the same scenes at every `size` (the
    focal length scales with the width; the check is made at 640 px wide).

    Parameters
    ----------
    n : int
        Number of scenes.
    seed : int
    size : (width, height), pixels

    Returns
    -------
    list of (name, kwargs)
        ``render(**kwargs)`` draws scene `name` (e.g. "07-checkerboard-moderate").
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise InputError(f"n must be a positive integer, got {n!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(f"seed must be an integer >= 0, got {seed!r}")
    try:
        width, height = (int(v) for v in size)
    except (TypeError, ValueError) as exc:
        raise InputError(f"size must be (width, height) in pixels, got {size!r}") from exc
    if width < 8 or height < 8 or (width, height) != tuple(size):
        raise InputError(f"size must be two integers >= 8, got {size!r}")
    reference = (640, max(8, int(round(640 * height / width))))
    rng = np.random.default_rng([int(seed), 99])
    suite = []
    for k in range(n):
        pattern, difficulty = PATTERNS[k % 4], DIFFICULTIES[(k // 4) % 3]
        heights, pitches, fovs, roll = _SUITE_POSES[difficulty]
        while True:
            camera_height = float(rng.uniform(*heights))
            if (
                pattern == "checkerboard"
            ):  # a board sized for the camera's height: 2 to 8 cm squares
                spacing = float(
                    np.clip(np.round(2.0 * camera_height / rng.uniform(20.0, 35.0)) / 2.0, 2.0, 8.0)
                )
            else:
                spacing = float(rng.choice(_SUITE_SPACINGS[pattern]))
            fov = np.radians(rng.uniform(*fovs))
            pose = {
                "height": camera_height,
                "pitch_deg": float(rng.uniform(*pitches)),
                "yaw_deg": float(rng.uniform(0.0, 360.0)),
                "roll_deg": float(rng.uniform(-roll, roll)),
                "x": float(rng.uniform(0.0, spacing)),
                "y": float(rng.uniform(0.0, spacing)),
            }
            scene_seed = int(rng.integers(1 << 31))
            check = Camera(focal_px=reference[0] / 2.0 / np.tan(fov / 2.0), size=reference, **pose)
            if pattern == "planks":
                break
            truth = ground_truth(check, pattern, spacing, difficulty=difficulty, seed=scene_seed)
            # (The geometric test the suite was drawn with: the scenes do not depend on
            # the photometric one.)
            if truth["visible_geometric"].sum() >= _SUITE_MIN_VISIBLE:
                break
        camera = Camera(focal_px=width / 2.0 / np.tan(fov / 2.0), size=(width, height), **pose)
        kwargs = {
            "camera": camera,
            "pattern": pattern,
            "spacing": spacing,
            "unit": "cm",
            "difficulty": difficulty,
            "seed": scene_seed,
        }
        suite.append((f"{k:02d}-{pattern}-{difficulty}", kwargs))
    return suite


def bend_image(image: np.ndarray, k1: float) -> np.ndarray:
    """The photo as a lens with radial coefficient k1 would show it (for tests of what a
    real lens does to the detector and the fit).

    Each pixel takes the value of the pinhole pixel that :func:`floorcal.lens.distort`
    moves onto it (the model inverted by fixed-point iteration; bicubic interpolation,
    the border reflected). A corner at pinhole pixel u of a render is at
    ``distort(u, k1, frame)`` in the result.

    Parameters
    ----------
    image : (H, W[, C]) ndarray
    k1 : float
        Radial coefficient (negative: barrel), see :func:`floorcal.lens.distort`.
    """
    import cv2

    from .lens import undistort

    frame = (image.shape[1] - 1.0, image.shape[0] - 1.0)
    q, p = np.mgrid[0 : image.shape[0], 0 : image.shape[1]].astype(float)
    u = undistort(np.stack([p, q], axis=-1), k1, frame)
    return cv2.remap(image, u[..., 0].astype(np.float32), u[..., 1].astype(np.float32),
                     cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
