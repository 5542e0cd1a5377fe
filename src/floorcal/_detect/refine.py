"""Corner refinement by point symmetry (one level), and coarse to fine over the
pyramid for both corner models (symmetry, and arms: arms.py).
"""

from __future__ import annotations

import functools

import numpy as np

from .arms import (
    _FAINT_ARM_CELLS,
    _FAINT_MAX_MOVE_PX,
    _FAINT_MIN_VALID,
    _MIN_PRESENCE,
    _SEARCH_CELL_PX,
    _SEARCH_REACH_PX,
    _line_presence,
    _refine_arms,
    _search_lines,
)
from .image import _Feature, _sample_columns
from .lattice_map import _cell_px, _crossing_ratio, _entries_repeated, _level_for, _map, _map_columns
from .refined import (
    _REFINED_FIELDS,
    _TUKEY_C,
    _WEIGHT_CELLS,
    _WINDOW_CELLS,
    _fit_summary,
    _inverse,
    _pixel_correlation,
    _Refined,
    _weighted_median,
)


# (Made once: np.eye's cost is a fifth of _refine's regularization.)
_EYE6 = np.eye(6)
_EYE6.setflags(write=False)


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
        is as often the line not yet found as an occluder. For the point model: report
        the residual's energy (`foreign`, _residual_energy) for _foreign_edge.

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
    delta, weight, _ = _symmetric_window(samples)
    nuisance, du, dv = _window_design(samples)
    K = len(delta)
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
        rows = np.empty((m, K, 6))
        rows[..., 2:] = nuisance
        theta = np.zeros((m, 6))
        # The lattice-to-level map's entries (repeated along the pairs) and the window's
        # offsets per coordinate (contiguous): _map_columns's arithmetic on them is
        # _map's on (m, 2K, 2) points, without gathering its images and Jacobians into
        # arrays and taking them apart.
        h = _entries_repeated(Hl, 2 * K)
        du_l, dv_l = du[None, :] * shrink[idx, 0:1], dv[None, :] * shrink[idx, 1:2]  # (m, K) cells
        u_pm, v_pm = np.empty((m, 2 * K)), np.empty((m, 2 * K))  # the pairs' + ends, then - ends
        for it in range(iterations + 1):
            # Both ends of the pairs in one call (the calls' overhead is much of their cost).
            np.add(xl[:, 0:1], du_l, out=u_pm[:, :K])
            np.subtract(xl[:, 0:1], du_l, out=u_pm[:, K:])
            np.add(xl[:, 1:2], dv_l, out=v_pm[:, :K])
            np.subtract(xl[:, 1:2], dv_l, out=v_pm[:, K:])
            (p, q), Je = _map_columns(h, u_pm, v_pm)
            in_frame = (p >= 0) & (p <= wid - 1) & (q >= 0) & (q <= hgt - 1)  # (m, 2K)
            inside = in_frame[:, :K] & in_frame[:, K:]
            samples_pm = _sample_columns(S, p, q)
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
                sp, sm = _projected(sp.reshape(m, K, 3, C), pr), _projected(sm.reshape(m, K, 3, C), pr)
            # d r / d x: image gradients pulled back through the homography.
            rows[..., 0] = (sp[..., 1] * Je[0][0][:, :K] + sp[..., 2] * Je[1][0][:, :K]
                            - sm[..., 1] * Je[0][0][:, K:] - sm[..., 2] * Je[1][0][:, K:])
            rows[..., 1] = (sp[..., 1] * Je[0][1][:, :K] + sp[..., 2] * Je[1][1][:, :K]
                            - sm[..., 1] * Je[0][1][:, K:] - sm[..., 2] * Je[1][1][:, K:])
            e = sp[..., 0] - sm[..., 0] + _row_sum(rows, theta, 2)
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
            A += _EYE6 * (1e-9 * np.trace(A, axis1=1, axis2=2)[:, None, None] + 1e-30)
            Ainv = _inverse(A)
            if it == iterations:
                break
            step = -np.matmul(Ainv, np.matmul(Rw.transpose(0, 2, 1), e[..., None]))[..., 0]
            step[np.count_nonzero(inside, axis=1) / K < 0.15] = 0.0  # too little of the window in the image
            # Half turns about the corner also map cell centres and edge midpoints onto
            # themselves; a step longer than a tenth of a cell would head there.
            norm = np.linalg.norm(step[:, :2], axis=1)
            step[:, :2] *= np.minimum(1.0, 0.1 / np.maximum(norm, 1e-12))[:, None]
            xl = xl + step[:, :2]
            theta[:, 2:] += step[:, 2:]
        wsum, rss, var, cov_x, pq, cov, det, ratio, *cov_pixels = _fit_summary(
            w, e, sp[..., 0], sm[..., 0], rows, Ainv, Hl, xl, 6,
            (np.stack([p[:, :K], q[:, :K]], axis=-1), np.stack([p[:, K:], q[:, K:]], axis=-1), 1.0,
             _pixel_correlation(int(l))) if pixel_noise else None)
        if pixel_noise:
            out.cov_pixels[idx] = cov_pixels[0] / scale**2
        if foreign_edges:
            if out.foreign is None:
                out.foreign = np.full((n, 2), np.nan)
            out.foreign[idx] = _residual_energy(e, weight[None, :] * inside, delta, noise_l)
        out.x[idx] = xl
        out.offsets[idx] = np.abs(theta[:, 2:4]).max(axis=1) / np.maximum(np.sqrt(var), 1e-12)
        out.pq[idx] = pq / scale
        out.cov[idx] = cov / scale**2
        out.asymmetry[idx] = rss / np.maximum(wsum * 2.0 * var, 1e-30)
        out.contrast[idx] = np.sqrt(var)
        out.snr[idx] = np.sqrt(var) / max(feat.noise(int(l)), 1e-6)
        out.crossing[idx] = ratio / np.maximum(expected_ratio[idx], 1e-3)
        out.valid[idx] = np.count_nonzero(inside, axis=1) / K  # (inside.mean(axis=1), exactly)
        out.ok[idx] = np.isfinite(xl).all(axis=1) & (det > 0) & np.isfinite(cov).all(axis=(1, 2))
    return out


# A point-model corner is beside a foreign edge (_foreign_edge) where its symmetry
# residual, over all pairs of the window, is _FOREIGN_RATIO times the lattice's median
# and, over the window's inner half, _FOREIGN_INNER_RATIO times. (Seed 0's
# 10-checkerboard-hard: a table leg's edge 0.1-1.3 px from a column of corners, 7 px
# cells, put them 0.4-0.9 px off at 4-8 of their stated sigmas; their ratios were
# 3.4-6.6 and 1.55-4.2. Of the three suites' other checkerboard corners (two photos
# each, 3840), 0.3 % are above 3 on the whole window, and 7 on both: the board's border
# corner beside that leg (0.14-0.17 px off), seed 1's 42-checkerboard-moderate's corner
# 4 px from an occluder (0.25 px, at 29 squared sigmas) twice each, and 3 within 0.15 px
# of the truth. An edge in the
# window's outer half only (seed 1's 42-checkerboard-moderate, 4-8 px off, 0.02-0.05 px
# errors: whole-window ratios 3.6-15, inner 0.6-1.6) is Tukey's weights' to cut.)
_FOREIGN_RATIO = 3.0
_FOREIGN_INNER_RATIO = 1.5


def _residual_energy(e: np.ndarray, w0: np.ndarray, delta: np.ndarray, noise: float) -> np.ndarray:
    """The mean squared symmetry residual (m, 2) of _refine's pairs, e (m, K) with their
    window's weights w0 (m, K) (before Tukey's), over twice the noise variance `noise`**2:
    over the whole window, and over its inner half (delta (K, 2) cells, within half of
    _WINDOW_CELLS along both directions). A foreign edge (an occluder's, a rug's) that
    reaches the corner's own neighbourhood leaves no pairs clean for Tukey's weights to
    keep: it raises both."""
    inner = w0 * (np.abs(delta).max(axis=1) < 0.5 * _WINDOW_CELLS)[None, :]
    out = np.empty((len(e), 2))
    for c, wc in enumerate((w0, inner)):
        out[:, c] = (wc * e**2).sum(axis=1) / np.maximum(wc.sum(axis=1), 1e-30) / max(2.0 * noise**2, 1e-30)
    return out


def _foreign_edge(foreign: np.ndarray, ij: np.ndarray) -> np.ndarray:
    """Which point-model corners (N,) bool have a foreign edge in their window that
    reaches their own neighbourhood: `foreign` (N, 2) (_Refined.foreign, one level) is
    _FOREIGN_RATIO times the corners' median on the whole window and _FOREIGN_INNER_RATIO
    times on its inner half, and so is it at one of the corner's eight lattice
    neighbours (ij (N, 2)): an occluder's straight edge passes several corners, while
    a lone corner over the ratios is as often a good one (seed 1's 50-checkerboard-easy:
    0.02 px off at 3.3 and 2.5). Their residuals do not tell how far such a corner is
    off (Tukey's weights keep the pairs that fit), so they go."""
    foreign = np.asarray(foreign, float)
    finite = np.isfinite(foreign).all(axis=1)
    if finite.sum() < 2:
        return np.zeros(len(foreign), bool)
    median = np.median(foreign[finite], axis=0)
    over = finite & (foreign[:, 0] > _FOREIGN_RATIO * median[0]) & (foreign[:, 1] > _FOREIGN_INNER_RATIO * median[1])
    flagged = {tuple(node) for node in np.asarray(ij)[over].tolist()}
    steps = [(di, dj) for di in (-1, 0, 1) for dj in (-1, 0, 1) if di or dj]
    beside = np.array([any((i + di, j + dj) in flagged for di, dj in steps) for i, j in np.asarray(ij).tolist()],
                      bool)
    return over & beside


@functools.lru_cache(maxsize=None)
def _symmetric_window(samples: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """_refine's window of `samples` x `samples` points over +-_WINDOW_CELLS, one of each
    symmetric pair: their offsets delta (K, 2) (cells), Gaussian weights (K,) and
    quadrant flags (K,) (1 where delta's coordinates have one sign); read-only, made
    once per size (every refinement uses the same)."""
    u = (np.arange(samples) + 0.5) / samples * 2 * _WINDOW_CELLS - _WINDOW_CELLS
    du, dv = np.meshgrid(u, u, indexing="ij")
    half = du > 0  # one of each symmetric pair
    delta = np.column_stack([du[half], dv[half]])  # (K, 2) cells
    weight = np.exp(-0.5 * (delta**2).sum(axis=1) / _WEIGHT_CELLS**2)
    quadrant = (delta[:, 0] * delta[:, 1] > 0).astype(float)
    for a in (delta, weight, quadrant):
        a.setflags(write=False)
    return delta, weight, quadrant


@functools.lru_cache(maxsize=None)
def _window_design(samples: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What _refine's design and window take from _symmetric_window(samples), made once:
    the nuisance columns (K, 4) of the design (-quadrant, quadrant - 1, -2 delta) and
    delta's two coordinates (K,) apart, contiguous; read-only."""
    delta, _, quadrant = _symmetric_window(samples)
    nuisance = np.column_stack([-quadrant, quadrant - 1.0, -2.0 * delta])
    du, dv = np.ascontiguousarray(delta[:, 0]), np.ascontiguousarray(delta[:, 1])
    for a in (nuisance, du, dv):
        a.setflags(write=False)
    return nuisance, du, dv


def _projected(samples: np.ndarray, project: np.ndarray) -> np.ndarray:
    """(samples * project).sum(-1) of samples (m, K, 3, C) and project (m, 1, 1, C),
    channel by channel: the same sums in the same order, without the (m, K, 3, C)
    products and the reduction over their short last axis (several times faster)."""
    out = samples[..., 0] * project[..., 0]
    for c in range(1, samples.shape[-1]):
        out = out + samples[..., c] * project[..., c]
    return out


def _row_sum(rows: np.ndarray, theta: np.ndarray, first: int) -> np.ndarray:
    """(rows[..., first:] * theta[:, None, first:]).sum(axis=2) of rows (m, K, q) and
    theta (m, q), column by column (the same sums in the same order, faster)."""
    out = rows[..., first] * theta[:, None, first]
    for c in range(first + 1, rows.shape[2]):
        out += rows[..., c] * theta[:, None, c]
    return out


def _spread(ref: _Refined, rows: np.ndarray, n: int) -> _Refined:
    """The _Refined of corners `rows` (indices into n) as one of n corners, the others'
    entries zero (for the caller to fill in)."""
    out = _Refined(*(None,) * 8)
    for name in _REFINED_FIELDS:
        value = getattr(ref, name)
        if value is not None:
            full = np.zeros((n,) + value.shape[1:], value.dtype)
            full[rows] = value
            setattr(out, name, full)
    return out


def _refine_fine(feat: _Feature, H: np.ndarray, x0: np.ndarray, *, target: float = 12.0,
                 final_level: int = 0, radius: float = 8.0, samples: int = 24,
                 iterations: int = 3, uncertainty_px=None, foreign_edges: bool = False,
                 polarity: float | None = None, presence: bool = True,
                 coarse_test=None, pixel_noise: bool = False, faint_lines=None) -> _Refined | None:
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
    ones), the refinement stops there, returning None, if it says False. The corners
    `faint_lines` ((N,) bool, arms models) names, accepted by growth on long arms, are
    fitted again at `final_level` on long arms where their lines do not show on their
    own (_faint_arms).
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
    first = None
    if uncertainty_px is not None and coarse_test is None and not pixel_noise and (start < start.max()).any():
        # The corners that start finer than the coarsest start are redone at their own
        # level below: the coarsest level refines those that start there alone (each
        # corner's refinement depends on it alone, given the level and the window; the
        # pixels' covariance and a coarse test look at the whole batch).
        first = np.flatnonzero(start == start.max())
    if first is None:
        ref = _refine(feat, H, x0, iterations=iterations, samples=samples, foreign_edges=foreign_edges, **prior,
                      pixel_noise=pixel_noise,
                      level=None if uncertainty_px is None else int(start.max()),
                      target=target, max_radius_px=np.inf if uncertainty_px is None else radius * 2.0 ** start.max())
    else:
        ref = _spread(_refine(feat, H[first], x0[first], iterations=iterations, samples=samples,
                              foreign_edges=foreign_edges, **{k: v[first] for k, v in prior.items()},
                              level=int(start.max()), target=target, max_radius_px=radius * 2.0 ** start.max()),
                      first, n)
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
            ref.put(idx, sub)
    for l in range(int(start.max()) - 1, final_level - 1, -1):
        idx = np.flatnonzero(start > l)
        if len(idx) == 0:
            continue
        sub = _refine(feat, H[idx], ref.x[idx], iterations=iterations, level=l, foreign_edges=foreign_edges,
                      pixel_noise=pixel_noise, samples=samples, max_radius_px=radius * 2.0**l,
                      **{k: v[idx] for k, v in prior.items()})
        ref.put(idx, sub)
    if faint_lines is not None and feat.model != "point" and np.any(faint_lines):
        _faint_arms(feat, H, x_prior, ref, np.asarray(faint_lines, bool), final_level, iterations, foreign_edges,
                    pixel_noise, prior.get("prior_cells"))
    if feat.model != "point" and n and presence:
        # Both lines must show at the corner (a line crossed by nothing gives no corner).
        ref.lines = _line_presence(feat, H, ref.x).min(axis=1)
    return ref


def _faint_arms(feat: _Feature, H: np.ndarray, x0: np.ndarray, ref: _Refined, which: np.ndarray, level: int,
                iterations: int, foreign_edges: bool, pixel_noise: bool, prior_cells) -> None:
    """The corners `which` (N,) bool of `ref` (from starts x0 (N, 2), lattice units)
    whose lines do not show on their own arms, fitted again from x0 at `level` on arms
    of _FAINT_ARM_CELLS (as growth accepted them: growth._faint_lines); where the lines
    show there, that fit replaces theirs in `ref` (elsewhere their own stays, for the
    consistency check to judge: dropping them lost 2 right corners of seed 2's
    24-tiles-easy, its RMS the same). (Only the corners growth accepted on long arms: on
    seed 0's 52-tiles-moderate, corners whose own arms showed in growth but not here
    came out 1.7-2 px off on long arms.)"""
    short = _line_presence(feat, H, ref.x, only=which).min(axis=1)
    idx = np.flatnonzero(which & (short < _MIN_PRESENCE))
    if len(idx) == 0:
        return
    prior = {} if prior_cells is None else {"prior_cells": np.asarray(prior_cells)[idx], "prior_x": x0[idx]}
    long = _refine_arms(feat, H[idx], x0[idx], level=level, iterations=iterations, foreign_edges=foreign_edges,
                        pixel_noise=pixel_noise, arm_end_cells=_FAINT_ARM_CELLS, **prior)
    start = _map(H[idx], x0[idx, None, :])[0][:, 0]
    shows = long.ok & (long.valid >= _FAINT_MIN_VALID) & (np.linalg.norm(long.pq - start, axis=1) <= _FAINT_MAX_MOVE_PX)
    # (The presence last, on those that pass the rest.)
    shows &= (_line_presence(feat, H[idx], long.x, only=shows, arm_end_cells=_FAINT_ARM_CELLS).min(axis=1)
              >= _MIN_PRESENCE)
    ref.put(idx[shows], long, shows)
