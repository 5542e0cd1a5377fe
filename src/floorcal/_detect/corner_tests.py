"""The tests a corner must pass: its own (_local_tests, _Settings), its patch against
the lattice's templates, the lines' edge energy, and a printed board's X-corners.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .arms import _MIN_PRESENCE
from .image import _Feature, _orientation_field, _Pyramid, _sample
from .lattice_map import _cell_px, _level_for, _map
from .refined import _Refined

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
    step = _cell_px(J0[:, 0]) * 2.0 ** -levels.astype(float)  # (each corner's own: row by row)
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
    spread = _masked_median(resid, mask) / 0.6745
    keep = mask & (resid <= 3.0 * spread[:, None] + 1e-12)
    return np.maximum(corr, once(keep)[0])


def _masked_median(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Each row's median of `values` (N, K) where `mask` (N, K) holds, 0 where it holds
    nowhere: np.median's (the middle value, or the mean of the middle two) for all rows
    at once."""
    n = len(values)
    count = mask.sum(axis=1)
    ordered = np.sort(np.where(mask, values, np.inf), axis=1)
    rows = np.arange(n)
    lo = ordered[rows, np.maximum(count - 1, 0) // 2]
    hi = ordered[rows, np.maximum(count, 1) // 2 - (count == 0)]
    middle = np.where(count % 2 == 1, lo, (lo + hi) / 2.0)
    middle = np.where((np.isnan(values) & mask).any(axis=1), np.nan, middle)  # (as np.median)
    return np.where(count > 0, middle, 0.0)


def _line_energy(feat: _Feature, H: np.ndarray, x: np.ndarray,
                 offsets: tuple = ((0.0,), (-0.5, 0.5))) -> np.ndarray:
    """Edge energy along the lattice lines through each node and along the parallels
    half a cell away (through the cell centres).

    For each node x (N, 2) and family of lines (0: the line i = x_i, 1: j = x_j), the
    mean squared derivative of the feature across the line, over a band a few px wide
    and one cell long, on the line through x and on the two lines half a cell to either
    side (or, for each tuple of `offsets`, the mean over the lines that many cells off).
    Returns (N, 2, len(offsets)): [node, family, (on the lattice line, half a cell away)].
    A lattice corner has its lines where the pattern is (grout, edges, joints); a cell
    centre, an edge midpoint or a patch of texture has not.
    """
    n = len(x)
    out = np.zeros((n, 2, len(offsets)))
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
            for k, lines in enumerate(offsets):
                total = np.zeros(m)
                for offset in lines:
                    y = np.zeros((m, len(t), 7, 2))
                    y[..., family] = x[idx, family, None, None] + offset + s[:, None, :]
                    y[..., 1 - family] = x[idx, 1 - family, None, None] + t[None, :, None]
                    pts, Jp = _map(H[idx], y.reshape(m, -1, 2))
                    g = _sample(S, pts * scale)
                    # Image normal of the line (its sign squares away below).
                    normal = _line_normal(Jp, family)
                    d = g[..., C:2 * C] * normal[..., :1] + g[..., 2 * C:] * normal[..., 1:]
                    total += (d**2).mean(axis=(1, 2)) / len(lines)
                out[idx, family, k] = total
    return out


def _line_normal(J: np.ndarray, family: int) -> np.ndarray:
    """Unit image normals (..., 2) of the lattice lines of `family` (coordinate `family`
    constant) where the lattice-to-image Jacobian is J (..., 2, 2): the gradient of that
    coordinate, row `family` of J's inverse, up to the sign of J's determinant (the
    adjugate's row: no inverse of the stack)."""
    if family == 0:
        normal = np.stack([J[..., 1, 1], -J[..., 0, 1]], axis=-1)
    else:
        normal = np.stack([-J[..., 1, 0], J[..., 0, 0]], axis=-1)
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    return normal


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


def _is_board(pyr: _Pyramid, H: np.ndarray, ij: np.ndarray) -> bool:
    """Whether the nodes are a printed board's X-corners (in the plain gray image)."""
    passing, step = _x_corners(pyr, H, np.asarray(ij, float), with_step=True)
    return bool(passing.mean() >= 0.75 and float(np.median(step)) >= _BOARD_STEP)


# -- a parquet corner: four blocks meet ------------------------------------------------

# Where four parquet blocks meet, the block changes across each of the corner's four
# half-arms (the half-lines towards its neighbours): in tone (the sheen turns with the
# grain) or in the grain's direction, or both. A node slid along a block's edge, its
# crossing line a plank seam inside a block, has a half-arm with one block on both
# sides, where neither changes, yet locates as a corner and fits the lattice's
# homography about as well as the right ones (a small lattice's neighbours cannot vouch
# against it). Samples _BLOCK_SIDE_CELLS either side of each half-arm, at
# _BLOCK_ALONG_CELLS along it, on the level where a cell is about _BLOCK_CELL_PX wide;
# each change in units of the lattice's median change.
_BLOCK_SIDE_CELLS = 0.1
_BLOCK_ALONG_CELLS = (0.15, 0.25, 0.35)
_BLOCK_CELL_PX = 32.0
# A half-arm shows its blocks when the larger of its two changes is at least this (in
# units of the lattice's median: 1 on a typical corner, -1 where the blocks either
# side are alike and the lattice's typical neighbours are not).
_MIN_BLOCK_CHANGE = 0.0
# A measure is left out where the lattice's median change is under this: tone (gray
# units; the sheen's step is 0.01-0.02 on the benchmark's renders) and grain (the
# product of two double-angle vectors, coherence squared: grain the level resolves
# gives 0.05-0.8).
_BLOCK_TONE_MIN = 0.002
_BLOCK_GRAIN_MIN = 0.01
# Half-arms: (family, sign along the line), family 0 is the line i = const.
_HALF_ARMS = ((0, 1.0), (0, -1.0), (1, 1.0), (1, -1.0))


def _block_changes(pyr: _Pyramid, H: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """How much the block changes across each half-arm of each corner.

    Parameters
    ----------
    H : (3, 3), lattice to level-0 px.
    x : (N, 2), lattice coordinates of the corners.

    Returns the tone change and the grain change (N, 4) across the half-arms
    _HALF_ARMS, each in units of its median over the corners (NaN where that median is
    under its floor, _BLOCK_TONE_MIN, _BLOCK_GRAIN_MIN), and whether each half-arm's
    samples are in the frame (N, 4). The tone change is signed by the corner's parity
    (the cells of a parquet alternate), the grain change is minus the product of the
    double-angle orientations either side (positive where the grain turns).
    """
    n = len(x)
    H = np.broadcast_to(np.asarray(H, float), (n, 3, 3))
    along = np.asarray(_BLOCK_ALONG_CELLS)
    T = len(along)
    delta = np.zeros((4, T, 2, 2))  # half-arm, along, side (+, -), (i, j)
    for a, (family, sign) in enumerate(_HALF_ARMS):
        delta[a, :, :, family] = np.array([_BLOCK_SIDE_CELLS, -_BLOCK_SIDE_CELLS])[None, :]
        delta[a, :, :, 1 - family] = sign * along[:, None]
    _, J = _map(H, x[:, None, :])
    levels = _level_for(J[:, 0], _BLOCK_CELL_PX, pyr)
    tone = np.zeros((n, 4))
    grain = np.zeros((n, 4))
    inside = np.zeros((n, 4), bool)
    for l in np.unique(levels):
        idx = np.flatnonzero(levels == l)
        m = len(idx)
        pts, _ = _map(H[idx], x[idx, None, :] + delta.reshape(1, -1, 2))
        pts = pts * 2.0**-l
        hgt, wid = pyr.shape(int(l))
        ok = (pts[..., 0] >= 0) & (pts[..., 0] <= wid - 1) & (pts[..., 1] >= 0) & (pts[..., 1] <= hgt - 1)
        inside[idx] = ok.reshape(m, 4, -1).all(axis=2)
        v = _sample(pyr.level(int(l)), pts)[..., 0].reshape(m, 4, T, 2).mean(axis=2)
        tone[idx] = 0.5 * (v[..., 0] - v[..., 1])
        o1, o2 = _orientation_field(None, 0.0, tensor=pyr.structure_tensor(int(l)))
        o = np.stack([_sample(o1, pts)[..., 0], _sample(o2, pts)[..., 0]], axis=-1)
        o = o.reshape(m, 4, T, 2, 2).mean(axis=2)  # (m, half-arm, side, 2)
        grain[idx] = -(o[:, :, 0] * o[:, :, 1]).sum(axis=-1)
    # Q(a, b), the tone of the quadrant (a, b), is c (-1)^(i + j) a b on a parquet: the
    # change across half-arm (family, sign) is then c (-1)^(i + j) sign.
    parity = np.where(np.round(x).astype(int).sum(axis=1) % 2 == 0, 1.0, -1.0)
    tone *= parity[:, None] * np.array([s for _, s in _HALF_ARMS])[None, :]

    def scaled(change, floor):
        typical = float(np.median(change[inside.all(axis=1)].mean(axis=1))) if inside.all(axis=1).any() else 0.0
        return change / typical if abs(typical) >= floor else np.full_like(change, np.nan)

    return scaled(tone, _BLOCK_TONE_MIN), scaled(grain, _BLOCK_GRAIN_MIN), inside


def _blocks_meet(pyr: _Pyramid, H: np.ndarray, x: np.ndarray) -> np.ndarray:
    """(N,) bool: whether the block changes (in tone or grain, _block_changes) across
    every half-arm of each corner that is in the frame. Where neither measure is
    available for the lattice, every corner passes."""
    tone, grain, inside = _block_changes(pyr, H, x)
    change = np.fmax(tone, grain)  # NaN only where both are
    return ((change >= _MIN_BLOCK_CHANGE) | ~inside | np.isnan(change)).all(axis=1)


# A parquet lattice of every third block line of one family (an alternative period of
# the line families: seed 1's 17-parquet-moderate, photo 3) passes the tests of a
# corner: its nodes are the floor's corners, its cells alternate (3 is odd) and its
# lines half a cell off run mid-block. The lines a third of a cell off are then the
# floor's own block edges: the gray image's edge energy there was 0.92 of the lattice
# lines' (median over the corners, the larger family), where the parquet lattices of the
# three suites (two photos each) have at most 0.37.
_MAX_THIRD_ENERGY = 0.6


def _every_third_line(pyr: _Pyramid, H: np.ndarray, x: np.ndarray) -> bool:
    """Whether the lattice H (lattice -> level-0 px), at its corners x (N, 2), has the
    gray image's edges a third of a cell off its lines of either family as strongly as
    on them: a lattice of every third line of the floor's."""
    e = _line_energy(_Feature(pyr, "gray"), H, np.asarray(x, float), offsets=((0.0,), (-1.0 / 3.0, 1.0 / 3.0)))
    ratio = np.median(e[:, :, 1] / np.maximum(e[:, :, 0], 1e-30), axis=0)
    return bool(ratio.max() >= _MAX_THIRD_ENERGY)
