"""Refinement of a grout crossing on its arms: each line fitted to the profile across
it, the line search that brings a corner within reach, and the lines' presence.
"""

from __future__ import annotations

import functools

import numpy as np

from .image import _Feature, _final_level, _sample_columns
from .lattice_map import _crossing_ratio, _entries_repeated, _level_for, _line_spacing_px, _map, _map_columns, _project_columns
from .refined import _TUKEY_C, _fit_summary, _inverse, _pixel_correlation, _Refined, _weighted_median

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
# The rows' places along an arm, from its start (0) to its end (1); made once.
_ARM_FRACTIONS = np.linspace(0.0, 1.0, _ARM_ALONG)
_ARM_FRACTIONS.flags.writeable = False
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
                 line_scale_px=None, foreign_edges: bool = False, pixel_noise: bool = False,
                 arm_end_cells: float = _ARM_END_CELLS) -> _Refined:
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
    frac_t = _ARM_FRACTIONS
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
        end = np.minimum(arm_end_cells * alo_px, max_radius_px * scale)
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
        line = fam[arm]  # (K,) the line (family) of each sample's arm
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
        shift_i = np.where(f0[None], s, 0.0)
        shift_j = np.where(f0[None], 0.0, s)
        ends_i, ends_j = np.empty((m, 2 * K)), np.empty((m, 2 * K))  # the pairs' + ends, then - ends
        h_l = _entries_repeated(Hl, 2 * K)
        rows = np.zeros((m, K, npar))
        rows[..., 4:] = -D
        for it in range(iterations + 1):
            # Lattice points: along family 0's arms, i = c_i + a_i t +- s, j = c_j + t.
            off = np.where(f0[None], turn[:, :1] * t, turn[:, 1:] * t)
            base_i = xl[:, :1] + np.where(f0[None], off, t)
            base_j = xl[:, 1:] + np.where(f0[None], t, off)
            # Both ends of the pairs in one call (the calls' overhead is much of their
            # cost), on each coordinate apart (no (m, 2K, 2) arrays to take apart).
            np.add(base_i, shift_i, out=ends_i[:, :K])
            np.subtract(base_i, shift_i, out=ends_i[:, K:])
            np.add(base_j, shift_j, out=ends_j[:, :K])
            np.subtract(base_j, shift_j, out=ends_j[:, K:])
            (p, q), Je = _map_columns(h_l, ends_i, ends_j)
            inside = (p >= 0) & (p <= wid - 1) & (q >= 0) & (q <= hgt - 1)
            inside = inside[:, :K] & inside[:, K:]
            samples_pm = _sample_columns(S, p, q)
            sp, sm = samples_pm[:, :K], samples_pm[:, K:]
            if C > 1:
                sp, sm = sp[..., ::C], sm[..., ::C]
            # Lattice gradients of F at both points: (grad F) . J[:, b], b = 0, 1.
            gp = [sp[..., 1] * Je[0][b][:, :K] + sp[..., 2] * Je[1][b][:, :K] for b in range(2)]
            gm = [sm[..., 1] * Je[0][b][:, K:] + sm[..., 2] * Je[1][b][:, K:] for b in range(2)]
            g = [a - b for a, b in zip(gp, gm)] if symmetric else [a + b for a, b in zip(gp, gm)]
            value = sp[..., 0] - sm[..., 0] if symmetric else sp[..., 0] + sm[..., 0]
            rows[..., 0] = g[0]
            rows[..., 1] = g[1]
            rows[..., 2] = np.where(f0[None], g[0] * t, 0.0)
            rows[..., 3] = np.where(f0[None], 0.0, g[1] * t)
            e = value - nu[:, arm]  # (D nu: each sample's arm's tone, D being one-hot)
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
                if foreign_edges:
                    # The final refinement judges each arm on all its samples in the
                    # frame: the Tukey weights leave an arm under a rug or a table only
                    # the few samples that happen to fit, and it then fits as well as
                    # the clean arm (seed 2's 16-tiles-moderate: an arm 40 times worse
                    # on all its samples, kept, the corner 0.76 px off).
                    wa = inside.reshape(m, 4, -1).astype(float)
                fit_a = (wa * ea**2).sum(axis=2) / np.maximum(wa.sum(axis=2), 1e-12) / var_a
                # (Both lines at once: arms a = 0, 2 against b = 1, 3.)
                fa, fb = fit_a[:, 0::2], fit_a[:, 1::2]
                worse = np.where(fa > fb, [0, 2], [1, 3])  # (m, line)
                ratio = np.maximum(fa, fb) / np.maximum(np.minimum(fa, fb), 1e-12)
                drop = (ratio > _ARM_DROP_RATIO) & (np.maximum(fa, fb) > _ARM_DROP_MIN)
                dropped = (drop[:, line] & (arm[None] == worse[:, line]))  # (m, K)
                w = np.where(dropped, 0.0, w)
                if foreign_edges:
                    w = _cut_foreign_edges(w, e, value, inside, f0, var_a, noise_l)
            Rw = rows * w[..., None]
            A = np.matmul(Rw.transpose(0, 2, 1), rows)
            lam = prior * spread**2
            A[:, 2, 2] += lam
            A[:, 3, 3] += lam
            A += np.eye(npar) * (1e-9 * np.trace(A, axis1=1, axis2=2)[:, None, None] + 1e-30)
            if it == iterations:
                Ainv = _inverse(A)  # the data and the turns' prior: the covariance's
                break
            lam_pos = pos_prior * spread**2
            Ap = A.copy()
            Ap[:, 0, 0] += lam_pos
            Ap[:, 1, 1] += lam_pos
            grad = np.matmul(Rw.transpose(0, 2, 1), e[..., None])[..., 0]
            grad[:, 2:4] += lam[:, None] * turn
            grad[:, :2] += lam_pos[:, None] * (xl - x_prior)
            step = -np.matmul(_inverse(Ap), grad[..., None])[..., 0]
            step[np.count_nonzero(inside, axis=1) / K < 0.15] = 0.0  # (inside.mean(axis=1), exactly)
            norm = np.linalg.norm(step[:, :2], axis=1)
            step[:, :2] *= np.minimum(1.0, 0.1 / np.maximum(norm, 1e-12))[:, None]
            step[:, 2:4] = np.clip(step[:, 2:4], -0.05, 0.05)
            xl = xl + step[:, :2]
            turn = turn + step[:, 2:4]
            nu = nu + step[:, 4:]
        if pixel_noise:
            ends = np.stack([p, q], axis=-1)
            pixels = (ends[:, :K], ends[:, K:], 1.0 if symmetric else -1.0, _pixel_correlation(int(l)))
        wsum, rss, var, cov_x, pq, cov, det, ratio, *cov_pixels = _fit_summary(
            w, e, sp[..., 0], sm[..., 0], rows, Ainv, Hl, xl, npar, pixels if pixel_noise else None)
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
        out.valid[idx] = np.count_nonzero(inside, axis=1) / K
        out.ok[idx] = (usable & np.isfinite(xl).all(axis=1) & (det > 0)
                       & np.isfinite(cov).all(axis=(1, 2)))
    return out


def _line_profiles(feat: _Feature, H: np.ndarray, x: np.ndarray, level: int, reach_px: float,
                   max_radius_px: float = np.inf, families=(0, 1), arm_end_cells: float = _ARM_END_CELLS):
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
    frac_t = _ARM_FRACTIONS
    out = np.zeros((n, 2, 2, len(sigmas), 2 * nd + 1))
    structure = np.zeros_like(out)
    floor = np.zeros(len(sigmas))
    for family in families:
        other = 1 - family
        end = np.minimum(arm_end_cells * along[:, family], max_radius_px * scale)
        t = (_ARM_GAP_PX + (end - _ARM_GAP_PX)[:, None] * frac_t) / along[:, family:family + 1]
        t = np.concatenate([t, -t], axis=1)  # (n, 2 T) cells, both arms
        u = grid[None, :] / across[:, family:family + 1]  # (n, G) cells across
        pts = [None, None]  # the lattice points' coordinates (n, 2 T G), each apart
        pts[family] = np.broadcast_to(x[:, family, None, None] + u[:, None, :], (n, t.shape[1], len(grid)))
        pts[other] = np.broadcast_to(x[:, other, None, None] + t[:, :, None], (n, t.shape[1], len(grid)))
        p, q = _project_columns(Hl, pts[0].reshape(n, -1), pts[1].reshape(n, -1))
        hgt, wid = S.shape[:2]
        inside = (p >= 0) & (p <= wid - 1) & (q >= 0) & (q <= hgt - 1)
        inside = inside.reshape(n, 2, _ARM_ALONG, len(grid))
        # The profile along the part of the arm inside the frame; none where under half is.
        count = inside.sum(axis=2)
        v = (_sample_columns(S, p, q).reshape(n, 2, _ARM_ALONG, len(grid)) * inside).sum(axis=2) / np.maximum(count, 1)
        outside = (count < _ARM_ALONG / 2).astype(np.float32)
        flat = v.reshape(2 * n, -1).astype(np.float32)
        for b, sigma in enumerate(sigmas):
            k1_f32, k2_f32, floor1, floor2, reach_kernel = _profile_kernels(sigma, pad, step_px)
            d1 = cv2.filter2D(flat, -1, k1_f32, borderType=cv2.BORDER_REPLICATE).reshape(n, 2, -1)
            if ridge:
                # Scale-normalized second derivative (Lindeberg's ridge strength, gamma
                # 3/4): a wide grout line answers at its centre, at its own scale. Less
                # the first derivative at the same scale: an edge's flanks (a wall's
                # foot, a rug's border) answer to the second derivative as well, but a
                # ridge's centre has no slope.
                d2 = cv2.filter2D(flat, -1, k2_f32, borderType=cv2.BORDER_REPLICATE).reshape(n, 2, -1)
                r = np.sign(d2) * np.maximum(np.abs(d2) * sigma**1.5 - np.abs(d1) * sigma**0.5, 0.0)
                st = np.abs(d2) * sigma**1.5 + np.abs(d1) * sigma**0.5
                # What the pixel noise alone gives (mean |.| of a Gaussian of that
                # standard deviation, the profile averaged over _ARM_ALONG samples).
                floor[b] = floor2
            else:
                r = st = np.abs(d1)
                floor[b] = floor1
            # No response where the filter reaches beyond the frame (the border's
            # replicated pixels make edges of their own).
            reach_out = cv2.dilate(outside.reshape(2 * n, -1), reach_kernel).reshape(n, 2, -1) > 0
            r = np.where(reach_out, 0.0, r)
            out[:, family, :, b] = r[:, :, pad:pad + 2 * nd + 1]
            structure[:, family, :, b] = st[:, :, pad:pad + 2 * nd + 1]
    floor *= feat.noise(level) / np.sqrt(_ARM_ALONG)
    return out, np.arange(-nd, nd + 1) * step_px, across, structure, floor


@functools.lru_cache(maxsize=None)
def _profile_kernels(sigma: float, pad: int, step_px: float):
    """_line_profiles' filters at scale `sigma` (level px) over offsets of +-`pad` steps of
    `step_px`: the first and second derivative of the normalized Gaussian, reversed for
    cv2.filter2D (1, 2 pad + 1) float32; the noise floor of the edge response (first
    derivative) and of the ridge response; and the dilation kernel (1, K) uint8 of the
    filter's reach. The same for every call: made once (read-only)."""
    k = np.arange(-pad, pad + 1) * step_px
    g = np.exp(-0.5 * (k / sigma) ** 2)
    g /= g.sum()
    k1 = -k / sigma**2 * g
    k2 = (k**2 / sigma**4 - 1.0 / sigma**2) * g
    k1_f32 = k1[None, ::-1].astype(np.float32)
    k2_f32 = k2[None, ::-1].astype(np.float32)
    floor1 = 0.8 * np.linalg.norm(k1)
    floor2 = 0.8 * (np.linalg.norm(k2) * sigma**1.5 + np.linalg.norm(k1) * sigma**0.5)
    reach_kernel = np.ones((1, 2 * int(np.ceil(3 * sigma / step_px)) + 1), np.uint8)
    for a in (k1_f32, k2_f32, reach_kernel):
        a.flags.writeable = False
    return k1_f32, k2_f32, floor1, floor2, reach_kernel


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


def _line_presence(feat: _Feature, H: np.ndarray, x: np.ndarray, only: np.ndarray | None = None,
                   arm_end_cells: float = _ARM_END_CELLS) -> np.ndarray:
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
        response, offsets, across, structure, floor = _line_profiles(feat, H[idx], x[idx], finest, reach,
                                                                     arm_end_cells=arm_end_cells)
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
# A grout crossing whose lines do not show on its own arms (_MIN_PRESENCE) is fitted
# again on arms this long (cells: through the neighbouring corners, to the middle of the
# next cells), and kept if its lines show there (growth._faint_lines, and the final
# refinement: refine._faint_arms), with at least this share of its samples in the
# frame (at the frame's edge a long arm is a short one, and the line is taken from the
# other arm alone: seed 2's 24-tiles-easy, 0.4-1.3 px off at 0.61-0.71).
_FAINT_ARM_CELLS = 1.45
_FAINT_MIN_VALID = 0.85
# ... and only where the long fit stays within this (px) of its start (growth's
# prediction; the final refinement's, growth's corner): a faint line gives a good
# prediction little to move by, and a fit that moves it farther has found something
# else along the long arms (a rug's border, a highlight). On seed 0's 32-, 44-tiles-hard
# and 52-tiles-moderate and seed 2's 24-tiles-easy and 56-tiles-hard, the long fits
# within it were 0.01-0.5 px off; most of those beyond, 0.5-2 px.
_FAINT_MAX_MOVE_PX = 0.4


# Line searches reach at most this far (level px) at the level they run, with cells of
# at least _SEARCH_CELL_PX there; ridges are sought at _SEARCH_SIGMAS_PX (level px),
# from a thin line's width after the optics to a wide grout line near the camera.
_SEARCH_SIGMAS_PX = (1.0, 2.0, 3.0)
_SEARCH_REACH_PX = 6.0
_SEARCH_CELL_PX = 16.0
