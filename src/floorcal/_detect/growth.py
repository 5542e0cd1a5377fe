"""Growing a lattice from a seed, and the search over seeds and hypotheses that finds
the image's lattice (_find_lattice).
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass, replace

import numpy as np

from . import MIN_CORNERS
from .arms import (
    _FAINT_ARM_CELLS,
    _FAINT_MAX_MOVE_PX,
    _FAINT_MIN_VALID,
    _MIN_PRESENCE,
    _line_presence,
    _refine_arms,
    _ridge_polarity,
)
from .corner_tests import (
    _BOARD_STEP,
    _blocks_meet,
    _correlate,
    _is_board,
    _local_tests,
    _patches,
    _Settings,
    _Templates,
    _x_corners,
)
from .image import _Feature, _final_level, _first_level, _noise_sigma, _Pyramid
from .lattice_map import _apply, _cell_px, _fit_lattice, _jacobian, _line_spacing_px, _to_lattice, _translated
from .line_families import _SEED_CENTRES, _SEED_CENTRES_ALTERNATIVE, _line_hypotheses, _segments
from .refine import _refine, _refine_fine
from .seeds import (
    _DIRECTIONS_AHEAD,
    _SEED_IJ,
    _cached_directions,
    _Candidates,
    _candidates,
    _Seed,
    _seed_rays,
    _verify_seed,
)
from .wall_foot import _wall_foot

_UNSEEN, _ACCEPTED, _REJECTED, _OUT = 0, 1, 2, 3


class _Grid:
    """Dense storage of lattice nodes (i, j), growing as needed."""

    def __init__(self, radius: int = 32):
        self.offset = np.array([radius, radius])
        size = 2 * radius + 1
        self.state = np.zeros((size, size), np.int8)
        self.pq = np.full((size, size, 2), np.nan)
        self.faint = np.zeros((size, size), bool)  # accepted on long arms (_faint_lines)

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
            faint = np.zeros(state.shape, bool)
            faint[grow:grow + size[0], grow:grow + size[1]] = self.faint
            self.state, self.pq, self.faint, self.offset = state, pq, faint, self.offset + grow

    def set(self, ij: np.ndarray, state: int, pq: np.ndarray | None = None) -> None:
        if len(ij) == 0:
            return
        self.ensure(ij)
        k = ij + self.offset
        self.state[k[:, 0], k[:, 1]] = state
        if pq is not None:
            self.pq[k[:, 0], k[:, 1]] = pq

    def set_faint(self, ij: np.ndarray) -> None:
        if len(ij):
            k = ij + self.offset
            self.faint[k[:, 0], k[:, 1]] = True

    def accepted_faint(self) -> np.ndarray:
        """Whether each accepted node (in the order of accepted()) was accepted on long arms."""
        return self.faint[self.state == _ACCEPTED]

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


def _grow(feat: _Feature, shape, seed: _Seed, settings: _Settings, max_rounds: int = 100_000,
          grain: _Feature | None = None, retry: bool = False):
    """Grow the lattice ring by ring from a seed; returns the grid and the round count.
    On parquet's gray image, `grain` (the orientation feature, in the seed's lattice
    frame) vouches for block corners that fail the symmetry tests (_grain_vouches); with
    `retry`, the nodes turned down are refined again once the frontier is exhausted, from
    predictions that have moved since (_RETRY_CELLS)."""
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
    correlations = [1.0] * len(seed.ij)  # (the arms models' corners are not compared to a template)
    if feat.model == "point":
        patches, mask = _patches(feat, seed.H, seed.ij.astype(float))
        correlations = list(_correlate(patches, mask, templates.get(seed.ij.sum(axis=1) % 2)))
    rounds = 0
    wall_nodes = set()  # accepted beside a wall's foot (_wall_foot)
    turned_down = {}  # with `retry`: node -> the prediction (px) it was turned down at
    while rounds < max_rounds:
        rounds += 1
        acc_ij, acc_pq = grid.accepted()
        H = _fit_lattice(acc_ij, acc_pq)
        front = grid.frontier()
        if len(front) == 0 and turned_down:
            # Once: the nodes turned down from predictions the grown lattice moved (_RETRY_CELLS).
            front = np.array(list(turned_down), int)
            moved = (np.linalg.norm(_apply(H, front) + grid.correction(H, front) - np.array(list(turned_down.values())),
                                    axis=1) > _RETRY_CELLS * _cell_px(_jacobian(H, front)))
            turned_down = {}
            grid.set(front[moved], _UNSEEN)
            front = grid.frontier()
        # (A printed board ends at its border: nothing lies beyond the nodes turned down
        # around it.)
        leap = len(front) == 0 and not x_corners  # (_leap_frontier)
        if leap:
            front = _leap_frontier(grid)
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
        if leap:
            uncertainty = _LEAP_UNCERTAINTY_CELLS * _cell_px(J[inside])
        faint_found = np.zeros((0, 2), int)
        ref = _refine_fine(feat, H, x0, uncertainty_px=uncertainty, polarity=polarity,
                           final_level=max(settings.growth_level, _final_level(feat)), presence=False)
        # Look like the corners found so far: as symmetric (within a factor), as
        # contrasted (within a factor), as alike the template (within a margin).
        min_contrast = settings.min_contrast_ratio * float(np.median(contrasts))  # (once a round)
        local = replace(settings, max_asymmetry=float(np.clip(
            settings.asymmetry_factor * np.median(asymmetries), settings.min_asymmetry_bound,
            settings.max_asymmetry)), max_shift_cells=settings.max_growth_shift_cells)
        if feat.model != "point":
            # The arms models' test of the lines' presence last, on the nodes that pass
            # the others only (a fifth of the refinement's cost; a frontier has many
            # nodes on no corner).
            ok = _local_tests(replace(ref, lines=np.full(len(x0), np.inf)), x0, local)
            ok &= ref.contrast >= min_contrast
            ref.lines = _line_presence(feat, H, ref.x, only=ok).min(axis=1)
            weak = ok & (ref.lines < _MIN_PRESENCE)
            ok &= ref.lines >= _MIN_PRESENCE
            if weak.any():
                # A line too faint on the corner's own arms may show along the cell
                # beyond (_faint_lines).
                found = _faint_lines(feat, H, x0, np.flatnonzero(weak), uncertainty, _cell_px(J[inside]),
                                     max(settings.growth_level, _final_level(feat)), local, ref,
                                     min_contrast)
                ok[found] = True
                faint_found = front[found]
            # A row at a wall's foot: its last grout line, cancelled in the high-passed
            # image by the step beside it, located on the plain one (_wall_foot), where
            # the arms fit moved the node too far; the node must pass every test but
            # that line's presence (the other line's stands in for it).
            moved = ~ok & (np.linalg.norm(ref.x - x0, axis=1) > local.max_shift_cells)
            wall, family = _wall_foot(feat, H, x0, ref, np.flatnonzero(moved), max(settings.growth_level, _final_level(feat)),
                                      polarity, prior_cells=uncertainty / np.maximum(_cell_px(J[inside]), 1e-9),
                                      taken=lambda ij: grid.get(ij) == _ACCEPTED)
            if len(wall):
                ref.lines[wall] = _line_presence(feat, H, ref.x[wall])[np.arange(len(wall)), 1 - family]
                ok[wall] = (_local_tests(ref, x0, local)[wall]
                            & (ref.contrast[wall] >= min_contrast))
                wall_nodes.update(map(tuple, front[wall[ok[wall]]]))
        else:
            ok = _local_tests(ref, x0, local)
            ok &= ref.contrast >= min_contrast
        faint = None
        if feat.kind == "gray" and feat.model == "point" and not x_corners:
            # Parquet's block corners in the gray image: faint ones too (_block_corner_tests).
            faint = ~ok & _local_tests(ref, x0, _block_corner_tests(local))
            faint &= ref.contrast >= min_contrast
        parity = front.sum(axis=1) % 2
        corr, med = np.ones(len(front)), 1.0
        if feat.model == "point":
            # Like the corners found so far. (Crossings of grout lines, seen on their
            # arms, vary too much for a template: a T junction, a tile's texture.)
            patches, mask = _patches(feat, H, ref.x)
            corr = _correlate(patches, mask, templates.get(parity))
            med = float(np.median(correlations))
            ok &= corr >= max(settings.min_correlation, med - margin)
            if faint is not None:
                ok |= faint & (corr >= max(settings.min_correlation, med - settings.correlation_margin))
        if faint is not None and grain is not None:
            # Block corners where the grain is resolved, vouched for by it (_grain_vouches).
            rest = ~ok & _local_tests(ref, x0, _grain_vouched_tests(local))
            rest &= (ref.contrast >= min_contrast) & (corr >= max(settings.min_correlation, med - margin))
            if rest.any():
                idx = np.flatnonzero(rest)
                u = np.broadcast_to(np.asarray(uncertainty, float), (len(x0),))[idx]
                ok[idx] = _grain_vouches(grain, H, x0[idx], ref.pq[idx], u, _cell_px(J[inside][idx]),
                                         replace(settings, max_shift_cells=settings.max_growth_shift_cells),
                                         acc_ij[::max(1, len(acc_ij) // _GRAIN_REFERENCE_CORNERS)])
        if x_corners and ok.any():
            ok[ok] = _x_corners(feat.pyr, H, ref.x[ok])
        if leap:
            ok &= _leap_tests(ref, x0, settings)
        grid.set(front[ok], _ACCEPTED, ref.pq[ok])
        grid.set(front[~ok], _REJECTED)
        if retry and not leap:
            turned_down.update(zip(map(tuple, front[~ok]), pred[~ok]))
        grid.set_faint(faint_found)
        if feat.model == "point":
            templates.add(patches[ok], parity[ok])
        contrasts.extend(ref.contrast[ok][:100])
        correlations.extend(corr[ok][:100])
        asymmetries.extend(ref.asymmetry[ok][:100])
        if ok.any():
            moves = list(np.linalg.norm(ref.pq[ok] - pred[ok], axis=1)[:200]) + moves[:200]
    grid.x_corners = x_corners
    grid.wall_nodes = wall_nodes
    return grid, rounds


# Growth's frontier exhausted, it goes on from the unseen nodes one step beyond the
# nodes it turned down (_leap_frontier): refined from the lattice's prediction with an
# uncertainty of _LEAP_UNCERTAINTY_CELLS (growth's floor; the predictions there were
# 0.03-1.8 px off on the three suites' hard tile renders, where growth's own uncertainty
# had grown to 0.8-2.4 px and the nodes slid 2-19 px, onto the highlights beside them:
# pinned, most still land 0.8-9 px off, the arms' fit pulled, not the search), and kept if
# they pass growth's tests, move at most _LEAP_MAX_SHIFT_CELLS and stand out of the
# noise _LEAP_SNR times as clearly as growth asks (settings.min_snr): no accepted
# neighbour vouches for them. Seed 2's 16-tiles-moderate: a rug covers the row of five
# corners beside the lattice, and the three visible corners beyond it (snr 23, 0.01-0.05
# px off) were never reached. Without the snr condition the hard tiles' far rows were
# reached across rows that slid (seed 2's 56-tiles-hard 56.0 -> 61.9 % found, its RMS
# 0.252 -> 0.344 px; seed 1's 0.368 -> 0.398 px and its floor error 7.6 -> 12.4 cm
# end to end): the nodes opening them stood 5-9 noise sigmas out, 0.2-1.5 px off.
_LEAP_UNCERTAINTY_CELLS = 0.03
_LEAP_MAX_SHIFT_CELLS = 0.05
_LEAP_SNR = 2.5


def _leap_frontier(grid: _Grid) -> np.ndarray:
    """The unseen nodes (K, 2) one step beyond the turned-down nodes beside the accepted
    ones: a turned-down node's unseen 8-neighbours within Chebyshev distance 2 of an
    accepted node. A row of nodes that slid onto a highlight, or whose line does not
    show, otherwise walls off every corner beyond it."""
    import cv2

    box = np.ones((3, 3), np.uint8)
    near = cv2.dilate((grid.state == _ACCEPTED).astype(np.uint8), box)
    between = cv2.dilate(((grid.state == _REJECTED) & near.astype(bool)).astype(np.uint8), box)
    return np.argwhere(between.astype(bool) & (grid.state == _UNSEEN)) - grid.offset


def _leap_tests(ref, x0: np.ndarray, settings: _Settings) -> np.ndarray:
    """Whether each node of a leap (_leap_frontier; refined `ref`, predictions x0 (N, 2),
    lattice units) moved at most _LEAP_MAX_SHIFT_CELLS and stands _LEAP_SNR times
    settings.min_snr out of the noise, as an (N,) bool array (on top of growth's tests)."""
    return (np.linalg.norm(ref.x - x0, axis=1) <= _LEAP_MAX_SHIFT_CELLS) & (ref.snr >= _LEAP_SNR * settings.min_snr)


def _faint_lines(feat: _Feature, H: np.ndarray, x0: np.ndarray, idx: np.ndarray, uncertainty,
                 cell_px: np.ndarray, level: int, local: _Settings, ref, min_contrast: float) -> np.ndarray:
    """The nodes `idx` of a growth round (predictions x0 (N, 2), lattice units) whose
    lines do not show on their own arms, fitted again on arms of _FAINT_ARM_CELLS at
    `level`, from their predictions with the prediction's uncertainty (level-0 px,
    scalar or (N,)) as a prior (cell_px (N,) px per cell). The far lines of a row seen
    at a grazing angle are thin and faint, and the tiles' texture over half a cell
    answers as strongly (seed 2's 24-tiles-easy: 22 of its far corners, presence
    1.1-2.5, predicted to 0.02-0.2 px, fitted 0.03-1.5 px off on their own arms). Those
    that pass every test of growth there (`local`, `min_contrast`, the presence on the
    long arms), with _FAINT_MIN_VALID of the samples in the frame and within
    _FAINT_MAX_MOVE_PX of the prediction, replace their entries in `ref` (_Refined, N);
    returns them (indices into N)."""
    u = np.broadcast_to(np.asarray(uncertainty, float), (len(x0),))[idx]
    long = _refine_arms(feat, H, x0[idx], level=level, iterations=3, prior_cells=u / np.maximum(cell_px[idx], 1e-9),
                        prior_x=x0[idx], arm_end_cells=_FAINT_ARM_CELLS)
    # The lines' presence last, on the nodes that pass the rest (as in _grow).
    keep = (_local_tests(replace(long, lines=np.full(len(idx), np.inf)), x0[idx], local)
            & (long.contrast >= min_contrast) & (long.valid >= _FAINT_MIN_VALID)
            & (np.linalg.norm(long.pq - _apply(H, x0[idx]), axis=1) <= _FAINT_MAX_MOVE_PX))
    long.lines = _line_presence(feat, H, long.x, only=keep, arm_end_cells=_FAINT_ARM_CELLS).min(axis=1)
    keep &= long.lines >= _MIN_PRESENCE
    ref.put(idx[keep], long, keep)
    return idx[keep]


# Parquet's block corners in the gray image (the point model, not a printed board's
# X-corners): where the grain is not resolved, the sheen that changes with it is the
# corners' only contrast, a few hundredths of the gray range, and the slats' random
# tones make opposite blocks differ. Growth accepts them down to this contrast over the
# noise and up to this offset between opposite quadrants (settings.min_snr and
# settings.max_offset are 4 and 1.2): on the three suites (seeds 0, 1, 2), 95 % of the
# nodes growth turned down on parquet's gray image (191 of 202 on seed 2's
# 41-parquet-moderate, 153 of 159 on seed 0's 05-parquet-moderate) were located within
# 1 px of the truth; most failed the contrast test alone (141 and 50; contrast 2.7-4)
# or the offset test alone (16 and 65), and growth stalled behind them. A corner that
# passes only these looser tests must look like the lattice's corners as closely as a
# printed board's must (correlation within settings.correlation_margin of the median,
# not correlation_margin_loose): on a photo of seed 2's 29-parquet-moderate, a faint
# one 17 px off (correlation 0.53, median 0.85) steered the predictions, and growth
# stopped at 37 corners instead of 111. The seed's tests, and every test after growth,
# stay as they are. (An offset bound of 2.2 found more, and made the map worse:
# docs/detection.md, "What was tried".)
_BLOCK_MIN_SNR = 3.0
_BLOCK_MAX_OFFSET = 1.6


def _block_corner_tests(local: _Settings) -> _Settings:
    """The growth tests `local` for parquet's block corners in the gray image."""
    return replace(local, min_snr=min(local.min_snr, _BLOCK_MIN_SNR),
                   max_offset=max(local.max_offset, _BLOCK_MAX_OFFSET))


# Parquet's block corners in the gray image where the grain is resolved (near cells of
# 30-55 px): the slats' grain breaks the window's point symmetry, and growth turned them
# down at asymmetries of 0.36-0.49 (bound 0.35) and offsets of 1.6-2.4 (1.6), located
# 0.1-0.7 px from the truth (seed 1's 05-parquet-moderate). Where a seed found on the
# grain grows again on the gray image, such a node (within these bounds, the block
# corners' contrast of _BLOCK_MIN_SNR, correlating as growth asks) is accepted if the
# grain's field, refined from the same prediction, passes growth's tests there and lands
# within _GRAIN_AGREE_CELLS of the gray image's estimate: two features agree on it. (The
# grain alone is no locator there: 0.3-3.7 px from the truth.) Four blocks must meet at
# it too (_blocks_meet): on a photo of seed 2's 29-parquet-moderate a node 15 px off had
# both estimates within 0.05 cell of each other. Seed 1's 05-parquet-moderate 172 -> 192
# of 212 visible corners, 0 wrong, the new ones 0.61 px RMS against 0.49 px
# (docs/detection.md, step 4). The same where the gray image's growth is a first one,
# from a candidate's seed (the grain's field in that seed's lattice frame): seed 0's
# 05-parquet-moderate 531 -> 538 of 555, seed 2's 29- 127 -> 129 of 154, 41- 261 -> 264
# of 306, 0 wrong, every other render of the three suites bit-identical. (The far rows
# those miss, cells of 3-11 px, are not resolved in the grain: its field moves 0.13-0.3
# cell or stands under 4 noise sigmas there.)
_GRAIN_MAX_ASYMMETRY = 0.5
_GRAIN_MAX_OFFSET = 2.5
_GRAIN_AGREE_CELLS = 0.1
# ... and, its frontier exhausted, growth refines once more the nodes it turned down
# whose prediction has since moved by more than this (cells): the seed's nine corners
# predicted its first ring 2-5 px off (cells of 35-55 px), and nodes whose gray and
# grain estimates were within reach of the truth moved too far from it.
_RETRY_CELLS = 0.05
# The accepted nodes (about this many) whose block changes set the units of a vouched
# node's (_grain_vouches).
_GRAIN_REFERENCE_CORNERS = 32


def _grain_vouched_tests(local: _Settings) -> _Settings:
    """The gray image's tests `local` for the block corners the grain may vouch for."""
    return replace(_block_corner_tests(local), max_asymmetry=max(local.max_asymmetry, _GRAIN_MAX_ASYMMETRY),
                   max_offset=max(local.max_offset, _GRAIN_MAX_OFFSET))


def _grain_vouches(grain: _Feature, H: np.ndarray, x0: np.ndarray, pq: np.ndarray, uncertainty: np.ndarray,
                   cell_px: np.ndarray, local: _Settings, reference: np.ndarray) -> np.ndarray:
    """Whether the grain's field (`grain`, the orientation feature), refined from the
    predictions x0 (N, 2; lattice units) with growth's uncertainty (N,) px, finds a
    corner passing `local` within _GRAIN_AGREE_CELLS (cells of cell_px (N,) px) of the
    gray image's estimates pq (N, 2) px, and four blocks meet there (_blocks_meet, its
    changes in units of theirs at the lattice's `reference` nodes (K, 2) too), as an
    (N,) bool array."""
    ref = _refine_fine(grain, H, x0, uncertainty_px=uncertainty, final_level=_final_level(grain), presence=False)
    ok = (_local_tests(ref, x0, local)
          & (np.linalg.norm(ref.pq - pq, axis=1) <= _GRAIN_AGREE_CELLS * cell_px))
    if ok.any():
        x = np.concatenate([_to_lattice(H, pq[ok]), np.asarray(reference, float)])
        ok[ok] = _blocks_meet(grain.pyr, H, x)[:ok.sum()]
    return ok


@dataclass
class _Lattice:
    feature: _Feature
    ij: np.ndarray
    pq: np.ndarray
    H: np.ndarray
    rounds: int
    templates: _Templates
    x_corners: bool = False
    # (N,) bool: corners whose lines showed on long arms only (_faint_lines).
    faint: np.ndarray | None = None
    # (N,) bool: corners accepted beside a wall's foot (_wall_foot).
    wall: np.ndarray | None = None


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


# A seed's second growth, on the gray image, replaces the lattice grown on the grain only
# with this many times its corners: a few more at the frame's edge are not worth the
# grain's estimates where it is resolved (seed 0's 49-parquet-easy, cells of 90-130 px:
# 16 corners on the gray image against 15 on the grain, one 3.1 px off at the frame's
# edge, RMS 1.09 px against 0.57 px).
_SECOND_GROWTH_GAIN = 1.1
# ... and is not made where the grain's lattice puts no more than that many nodes in the
# frame (grown by _FRAME_MARGIN_PX; growth's tests of a node's place, _more_frame_nodes):
# the gray image's growth takes only nodes it predicts in the frame, of a lattice fitted
# to the same block corners, and could not gain enough (the grain's covers the floor in
# view). On the three suites (seeds 0, 1, 2) the second growth was made 29 times on
# parquet and kept 3 times (the grain's lattices in the frame 5.6, 10 and 38 times the
# corners found); it is left out 6 times (1.03-1.10 times; those gray growths found 9-46
# corners, 0.35-1.03 times the grain's, in 19-47 ms). With 2 px of margin 3 of the 6
# would be made again.
_FRAME_MARGIN_PX = 1.0


def _more_frame_nodes(grid: _Grid, shape, settings: _Settings, limit: float, step_px: float = 8.0) -> bool:
    """Whether more than `limit` nodes of the lattice fitted to `grid`'s accepted nodes
    are ones growth would take for in the frame (image `shape`, grown by
    _FRAME_MARGIN_PX): in front of the camera, predicted there, their lines
    settings.min_spacing_px apart or more (_grow's tests, without the local correction).
    The grid's accepted and turned-down nodes first (most often enough); then the nodes
    over the lattice box of the frame's points every `step_px` px (those in front with
    lines half that spacing apart or more: nearer the horizon the box is unbounded), and
    3 nodes around it."""
    ij, pq = grid.accepted()
    H = _fit_lattice(ij, pq)
    height, width = shape[:2]
    lo_px, hi_px = -0.5 - _FRAME_MARGIN_PX, np.array([width, height]) - 0.5 + _FRAME_MARGIN_PX
    sign = np.sign(np.median(ij @ H[2, :2] + H[2, 2]))

    def count(nodes):
        nodes = nodes[sign * (nodes @ H[2, :2] + H[2, 2]) > 0]
        x = _apply(H, nodes)
        return int((np.isfinite(x).all(axis=1) & (x >= lo_px).all(axis=1) & (x <= hi_px).all(axis=1)
                    & (_line_spacing_px(_jacobian(H, nodes)) >= settings.min_spacing_px)).sum())

    if count(np.argwhere((grid.state == _ACCEPTED) | (grid.state == _REJECTED)) - grid.offset) > limit:
        return True
    p, q = np.meshgrid(np.arange(lo_px, hi_px[0] + step_px, step_px), np.arange(lo_px, hi_px[1] + step_px, step_px))
    u = _to_lattice(H, np.column_stack([np.minimum(p.ravel(), hi_px[0]), np.minimum(q.ravel(), hi_px[1])]))
    u = u[np.isfinite(u).all(axis=1) & (sign * (u @ H[2, :2] + H[2, 2]) > 0)]
    u = u[_line_spacing_px(_jacobian(H, u)) >= 0.5 * settings.min_spacing_px]
    if len(u) == 0:
        return False
    lo, hi = np.floor(u.min(axis=0)).astype(int) - 3, np.ceil(u.max(axis=0)).astype(int) + 3
    i, j = np.meshgrid(np.arange(lo[0], hi[0] + 1), np.arange(lo[1], hi[1] + 1), indexing="ij")
    return count(np.column_stack([i.ravel(), j.ravel()])) > limit


class _Search:
    """The lattices grown so far, and the best. A seed on the grain (`orientation`
    feature) grows a second time on the plain gray image (`gray`, point model): the
    grain's field stalls where the light or the slats' sheen changes, and the blocks'
    corners in the gray image often carry the lattice on (seed 2's 41-parquet-moderate,
    second photo: 146 corners on the grain, 348 on the gray image). The larger is kept
    (the gray image's, with _SECOND_GROWTH_GAIN times the grain's corners)."""

    def __init__(self, pyr, shape, settings, gray: _Feature, orientation: _Feature | None = None):
        self.pyr, self.shape, self.settings, self.gray = pyr, shape, settings, gray
        self.orientation = orientation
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
        # The gray image's block corners grown from their own seed (a candidate's) have
        # the grain vouch for them too (_grain_vouches). The retry of the nodes turned
        # down stays the second growth's: on a first growth it changes no parquet render
        # of the three suites (and one hard printed board).
        grain = None
        if feat.kind == "gray" and feat.model == "point" and self.orientation is not None:
            grain = self.orientation.with_lattice(seed.H)
        grid, grown_on = self._grow(feat, seed, grain=grain)
        if feat.kind == "orientation" and _more_frame_nodes(grid, self.shape, self.settings,
                                                            _SECOND_GROWTH_GAIN * len(self.best.ij)):
            self._grow(self.gray, _Seed(seed.ij, seed.pq, seed.H, _Templates()), measure=True,
                       grain=grown_on, retry=True)
        self.grown += 1

    def _grow(self, feat: _Feature, seed: _Seed, measure: bool = False,
              grain: _Feature | None = None, retry: bool = False) -> tuple[_Grid, _Feature]:
        """Grow `seed` on `feat` (in the lattice frame the seed defines), keeping the
        result if it is the best so far; returns the grid and the feature it grew on."""
        growing = feat.with_lattice(seed.H)
        if measure or growing is not feat:
            # Re-measure the seed on the feature (in the lattice frame it defines).
            patches, _ = _patches(growing, seed.H, seed.ij.astype(float))
            seed.templates = _Templates()
            seed.templates.add(patches, seed.ij.sum(axis=1) % 2)
        grid, rounds = _grow(growing, self.shape, seed, self.settings, grain=grain, retry=retry)
        ij, pq = grid.accepted()
        if self.best is None or len(ij) > (_SECOND_GROWTH_GAIN if measure else 1.0) * len(self.best.ij):
            self.best = _Lattice(growing, ij, pq, _fit_lattice(ij, pq), rounds, seed.templates,
                                 grid.x_corners, grid.accepted_faint(),
                                 np.array([tuple(k) in grid.wall_nodes for k in ij], bool))
        return grid, growing

    def done(self) -> bool:
        return (self.best is not None and len(self.best.ij) >= MIN_CORNERS) or self.grown >= 3


# A line hypothesis of grout crossings (the arms models) whose first seed centre tried
# (most lines seen, the largest cells) stops at its coarsest level for want of
# _SEED_COARSE_MIN nodes (or of nodes whose lines show, seeds._SEED_COARSE_SHOWN_MAX)
# is abandoned: its other centres are not tried (its lattice is
# not the floor's, or not there: the gray image's lines of a parquet, whose block seams
# are steps, not ridges, a period that is off, planks). On the three suites (seeds 0, 1,
# 2) no seed of nine or of eight follows such a first centre in its hypothesis; 146 of
# the parquet renders' 541 gray-line seeds and 110 of the planks' 374 did, and are not
# verified now (about 15 ms of a parquet render's 0.4 s). (The point model's seeds have
# a looser rule, _GRAIN_FIRST_COARSE_MAX: seed 0's 17-parquet-moderate grows from its
# hypothesis's fourth centre, after a first with 5 of 9 at its coarse level.)
# A line hypothesis verified on the grain (the orientation feature, point model) whose
# first seed centre tried has no more than this many of its nine nodes passing at its
# coarsest level (or out of the frame: seeds._SEED_COARSE_MIN) is abandoned too. On the
# three suites (seeds 0, 1, 2) and seed 0's photos 2 and 3, 1000 such hypotheses were
# tried; in 5 a later centre gave a seed of nine or of eight, their first centres
# counting 4 (seed 0's 17-parquet-moderate, photo 2: an eight), 5, 5, 7 and 9; of the
# others, 676 have a first centre with 3 or fewer, 609 of them other centres too (all
# failing: a median 29 ms of a refused parquet render, 23 ms of planks; at 2, 18 and
# 21 ms).
_GRAIN_FIRST_COARSE_MAX = 3
# Line hypotheses tried, and the uncertainty of their nodes (cells) when refined as seeds.
_MAX_HYPOTHESES = 4
_HYPOTHESIS_UNCERTAINTY_CELLS = 0.04
# Seeds of eight (_find_lattice, last) grown at most.
_EIGHT_SEEDS = 3
# The orientation image's hypotheses refined on their lattice lines tried at most (last,
# where nothing grew: a refused image pays for their seeds, 5 ms each).
_ON_LATTICE_HYPOTHESES = 2


def _x_corner_candidates(pyr: _Pyramid, cand: _Candidates, cs: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Whether each of candidates `cs` (K,) is an X-corner of a printed board in the
    plain gray image (_x_corners, on a cell of _BOARD_PROBE_PX level px along its two
    line directions `dirs` (K, 2, 2)), as a (K,) bool array: in one batch (each
    candidate's test depends on it alone)."""
    H = np.zeros((len(cs), 3, 3))
    size = _BOARD_PROBE_PX * 2.0 ** cand.level[cs]
    H[:, :2, 0], H[:, :2, 1], H[:, :2, 2] = dirs[:, 0] * size[:, None], dirs[:, 1] * size[:, None], cand.pq[cs]
    H[:, 2, 2] = 1.0
    passing, step = _x_corners(pyr, H, np.zeros((len(cs), 2)), with_step=True)
    return passing & (step >= _BOARD_STEP)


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
    pyr = _Pyramid(gray, _noise_sigma(gray))
    first = _first_level(pyr)
    # The grain is measured at the candidates' finest level: finer levels of a 12 MP photo
    # would cost more than they show.
    features = {"gray": _Feature(pyr, "gray"), "orientation": _Feature(pyr, "orientation", base=first)}
    search = _Search(pyr, gray.shape, settings, features["gray"], features["orientation"])
    rng = np.random.default_rng(0)
    diagnostics["hypotheses"] = 0
    diagnostics["candidates"] = 0

    t = time.perf_counter()

    def candidates(kinds):
        cand = _candidates(pyr, first, first + 4, per_level=200, kinds=kinds)
        by_level = {l: np.flatnonzero(cand.level == l) for l in np.unique(cand.level)}
        return cand, by_level, np.lexsort((-cand.level, cand.rank))

    cand, by_level, ranked = candidates((0,))
    tried_candidates = set()
    board = ranked[:_BOARD_CANDIDATES]
    board_dirs = _cached_directions(features["gray"], cand, board)  # in one batch
    # (Their X-corner tests too, for those with line directions.)
    has_dirs = ~np.isnan(board_dirs).any(axis=(1, 2))
    x_corner = dict(zip(board[has_dirs].tolist(), _x_corner_candidates(
        pyr, cand, board[has_dirs], board_dirs[has_dirs]).tolist() if has_dirs.any() else []))
    for c in [int(k) for k in ranked][:_BOARD_CANDIDATES]:
        if search.done():
            break
        tried_candidates.add(("gray", int(cand.level[c]), *np.round(cand.pq[c]).astype(int)))
        if search.covered(cand.pq[c]) or np.isnan(_cached_directions(features["gray"], cand, c)).any():
            continue
        if not x_corner[c]:
            continue  # not a board's X-corner itself: no board seed around it
        search.tried += 1
        seed = _seed_rays(features["gray"], cand, by_level, c, settings, board_only=True)
        if seed is not None and _is_board(pyr, seed.H, seed.ij):
            search.grow(features["gray"], seed)
            diagnostics.setdefault("seeds", []).append("board among the strongest saddles")
    diagnostics["time_board_seeds_s"] = time.perf_counter() - t

    # Seeds of eight grout crossings whose ninth fails (_verify_seed's `eight`), with
    # their features and labels: grown last, where no seed of nine has grown a lattice.
    eights: list = []

    def seed_from_lines(hypotheses, label, feature_for, centres, done=search.done, found_eights=eights,
                        pause=False, start=0):
        """The first hypotheses' seed centres (centres(hyp) of each) verified in turn on
        feature_for(hyp, H), from hypothesis `start` on; each seed found grows, and ends
        its hypothesis; seeds of eight go to `found_eights`; until done(). With `pause`,
        a first seed verified that stops (grout crossings: `stopped`) ends the search
        too, and the rank of the hypothesis to go on from is returned (else None)."""
        # (Lazily: a hypothesis's lattice is made when reached.)
        tried_before = search.tried
        for rank, hyp in enumerate(itertools.islice(hypotheses, _MAX_HYPOTHESES)):
            if rank < start:
                continue
            verified = 0
            for node_rank, node in enumerate(hyp.nodes[:centres(hyp)]):
                if search.covered(_apply(hyp.H, node[None].astype(float))[0]):
                    continue
                search.tried += 1
                H = _translated(hyp.H, node)
                feat = feature_for(hyp, H)
                eight: list = []
                stopped: list = []
                coarse_nodes: list = []
                seed = _verify_seed(feat, H, settings, one_may_fail=True, eight=eight, stopped=stopped,
                                    coarse_nodes=coarse_nodes, first_uncertainty_cells=_HYPOTHESIS_UNCERTAINTY_CELLS)
                verified += 1
                found_eights.extend((feat, s, f"{label}: hypothesis {rank}, node {node_rank}, {feat.kind} {feat.model}, "
                                     "eight of nine") for s in eight)
                if seed is not None:
                    search.grow(feat, seed)
                    diagnostics.setdefault("seeds", []).append(
                        f"{label}: hypothesis {rank}{' (alternative period)' if hyp.alternative else ''}, "
                        f"node {node_rank}, {feat.kind} {feat.model}")
                    break
                if stopped and verified == 1 and feat.model != "point":
                    # Grout crossings (see _MAX_HYPOTHESES): the first seed centre
                    # stopped at its coarse level ends the hypothesis.
                    if pause and search.tried == tried_before + 1:
                        return rank + 1
                    break
                if (not eight and verified == 1 and feat.kind == "orientation" and feat.model == "point"
                        and coarse_nodes and coarse_nodes[0] <= _GRAIN_FIRST_COARSE_MAX):
                    break  # the grain's first seed centre far from any lattice (_GRAIN_FIRST_COARSE_MAX)
            if done():
                break
        return None

    def own_feature(hyp, H):
        feat = features[hyp.kind]
        if feat.kind == "gray":
            # X-corners (a printed board) are located by point symmetry; crossing lines
            # (grout), each on its own arms.
            feat = feat.with_model("point" if _is_board(pyr, H, _SEED_IJ) else "ridge")
        return feat

    def line_centres(hyp):
        return _SEED_CENTRES_ALTERNATIVE if hyp.alternative else _SEED_CENTRES

    line_hypotheses: dict = {}
    line_eights: dict = {"gray": [], "orientation": []}
    resume = None
    for kind in ("gray", "orientation"):
        if search.done():
            break
        t = time.perf_counter()
        hypotheses = line_hypotheses[kind] = _hypotheses(pyr, first, kind, rng, features["orientation"])
        # Where the gray image's first seed stops (no lattice of lines there: a parquet's
        # block seams are steps, planks), the orientation image's hypotheses are tried
        # before the gray image's others. On the three suites the first seed stops on 29
        # of the 43 parquet renders with gray lines, 26 of 33 planks and one tile floor
        # (seed 2's 08-tiles-hard, refused either way); the gray image's other seeds of a
        # parquet render (4-8 ms each) all fail, and one found on the grain skips them.
        paused = seed_from_lines(hypotheses, f"{kind} lines", own_feature, line_centres,
                                 found_eights=line_eights[kind], pause=kind == "gray")
        resume = paused if kind == "gray" else resume
        diagnostics[f"time_{kind}_lines_s"] = time.perf_counter() - t
    if resume is not None and not search.done():
        t = time.perf_counter()
        seed_from_lines(line_hypotheses["gray"], "gray lines", own_feature, line_centres,
                        found_eights=line_eights["gray"], start=resume)
        diagnostics["time_gray_lines_s"] += time.perf_counter() - t
    # (In the order of the stages, as if the gray image's had all come first.)
    eights.extend(line_eights["gray"] + line_eights["orientation"])

    if not search.done():
        # Seeds around the other corner candidates: a floor whose lines LSD does not
        # find. The strongest of each level first, coarse levels first, the two
        # features taking turns.
        t = time.perf_counter()
        cand, by_level, ranked = candidates((0, 1))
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
            seed = _seed_rays(feat, cand, by_level, c, settings)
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
    if search.best is None or len(search.best.ij) < MIN_CORNERS:
        # Last: seeds of eight grout crossings on a line hypothesis, the ninth failing (a
        # table's top over the near cells, a faint far line: seed 1's and 2's
        # 20-tiles-hard, refused for want of nine, 69 % and 66 % found from eight). The
        # lattice's lines vouch for the eight; a seed of nine is the stronger evidence
        # and is grown first wherever there is one.
        for feat, seed, label in eights[:_EIGHT_SEEDS]:
            if search.covered(_apply(seed.H, np.zeros((1, 2)))[0]):
                continue
            search.grow(feat, seed)
            diagnostics.setdefault("seeds", []).append(label)
            if len(search.best.ij) >= MIN_CORNERS:
                break
    if (search.best is None or len(search.best.ij) < MIN_CORNERS) and line_hypotheses.get("orientation"):
        # Last, where nothing has grown a lattice: the orientation image's hypotheses
        # with their vanishing points refined on their lattice lines (_on_lattice_point;
        # seed 1's 05-parquet-moderate, whose grain's points are degrees off), the first
        # _ON_LATTICE_HYPOTHESES, as many seed centres each as theirs.
        t = time.perf_counter()
        on_lattice = line_hypotheses["orientation"].on_lattice_hypotheses()
        seed_from_lines(itertools.islice(on_lattice, _ON_LATTICE_HYPOTHESES),
                        "orientation lines on their lattice", own_feature,
                        lambda hyp: _SEED_CENTRES_ALTERNATIVE if hyp.alternative else _SEED_CENTRES,
                        done=lambda: search.best is not None and len(search.best.ij) >= MIN_CORNERS)
        diagnostics["time_orientation_on_lattice_s"] = time.perf_counter() - t
    # The hypotheses whose lattices were made (in the frame or not, tried or not).
    diagnostics["hypotheses"] = sum(h.examined for h in line_hypotheses.values())
    diagnostics["seeds_tried"] = search.tried
    diagnostics["lattices_grown"] = search.grown
    return pyr, search.best
