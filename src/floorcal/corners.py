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

The steps live in the private package floorcal._detect, one module each (the table in
docs/detection.md); this module holds the result and runs them.

Pixels follow OpenCV: integer coordinates are pixel centres, p to the right, q down.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ._detect import MIN_CORNERS, MIN_LINES
from ._detect.arms import _ridge_polarity
from ._detect.consistency import _consistent, _start_inflation
from ._detect.corner_tests import _blocks_meet, _every_third_line, _Settings, _x_corners
from ._detect.growth import _find_lattice, _Lattice
from ._detect.image import _final_level, _load_gray
from ._detect.lattice_map import _apply, _cell_px, _fit_lattice, _jacobian, _to_lattice
from ._detect.parquet import (
    _EDGE_AGREE_PX,
    _EDGE_MAX_SIGMA_PX,
    _EDGE_RESCUE_MAX_SIGMA_PX,
    _choose_edges,
    _edge_corners,
    _grain_alternation,
    _rescue_edges,
)
from ._detect.refine import _foreign_edge, _refine_fine
from ._detect.wall_foot import _wall_foot
from .errors import CornerDetectionError
from .projective import ProjectiveMap

#: Corner models floorcal recognizes, by the look of the image at a lattice corner.
KINDS = ("checkerboard", "tiles", "parquet")

FRAME_CONVENTION = (
    "grid frame: x forward (the lattice direction closest to the camera's viewing "
    "direction on the floor), y to the left (right-handed, z up), origin at the detected "
    "corner nearest the bottom centre of the image, one unit per grid spacing; "
    "image pixels: p right, q down, integer values at pixel centres"
)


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
# The gray feature's scaled covariance is the one detect_grid's tests use; the one it
# states counts the pixels the samples read (_pixel_sandwich): with the samples taken for
# independent, "hard" corners were 2 to 4 times more scattered than it said.
_COVARIANCE_SCALE = {"gray": 1.0, "orientation": 100.0}
_COVARIANCE_FLOOR_PX2 = 0.01**2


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
    # Parquet's corners are stated with their block edges' covariances (below): the
    # pixels' covariance of the gray image's corners is made for the others only.
    parquet = _kind(pyr, best, best.H, best.ij) == "parquet"
    # (The lines' presence, a test of growth, is not asked for here.)
    polarity = _ridge_polarity(feat, best.H, x0)
    ref = _refine_fine(feat, best.H, x0, uncertainty_px=1.0, final_level=final, radius=_WINDOW_RADIUS_PX,
                       foreign_edges=True, polarity=polarity, presence=False,
                       pixel_noise=feat.kind == "gray" and not parquet, faint_lines=best.faint)
    def located():  # (N,) located, within growth's move bound
        return (ref.ok & np.isfinite(ref.pq).all(axis=1)
                & (np.linalg.norm(ref.x - x0, axis=1) <= settings.max_growth_shift_cells))

    # Corners growth found beside a wall's foot (_wall_foot: the last grout line located
    # on the plain gray image, the step a nuisance: the arms fit, from a good start,
    # stays within reach but 0.3-1 px off), and those the arms fit moves too far.
    moved = ~located()
    if best.wall is not None:
        moved |= best.wall
    if moved.any() and not parquet:
        _wall_foot(feat, best.H, x0, ref, np.flatnonzero(moved), final, polarity,
                   prior_cells=1.0 / np.maximum(_cell_px(_jacobian(best.H, best.ij)), 1e-9),
                   pixel_noise=feat.kind == "gray", foreign_edges=True,
                   taken=lambda ij: np.isin(ij @ [1 << 20, 1], best.ij @ [1 << 20, 1]))
    keep = located()  # (again: _wall_foot replaced some of ref's entries)
    if best.x_corners:
        keep &= _x_corners(pyr, best.H, x0)
    if feat.model == "point" and not parquet and ref.foreign is not None:
        # A corner whose window a foreign edge reaches (a table leg's) is biased by it.
        keep &= ~_foreign_edge(ref.foreign, best.ij)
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
    if feat.kind == "gray" and not parquet:
        stated = ref.cov_pixels[keep] + _COVARIANCE_FLOOR_PX2 * np.eye(2)
        stated = np.where(np.isfinite(stated).all(axis=(1, 2))[:, None, None], stated, cov)
    chosen = np.zeros(len(ij), bool)
    if parquet:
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
    if parquet:
        # Four blocks meet at a parquet corner: one whose blocks do not change across
        # one of its half-arms (slid along a block's edge onto a plank seam) goes.
        meet = _blocks_meet(pyr, best.H, _to_lattice(best.H, pq))
        diagnostics["dropped_blocks"] = int((~meet).sum())
        ij, pq, cov = ij[meet], pq[meet], cov[meet]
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
    if parquet and _every_third_line(pyr, H, ij):
        raise CornerDetectionError(
            f"no floor grid found in the {shape[1]} x {shape[0]} px image: the best lattice "
            f"({len(ij)} corners) has the floor's lines a third of a cell off its own, so its "
            "period is not the pattern's; a photo from nearer or sharper may resolve it",
            found=0, expected=MIN_CORNERS,
        )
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
