"""What a corner refinement returns (_Refined), and the robust statistics its models
share.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from .lattice_map import _map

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
    #                               covariance from the pixels' noise (_pixel_sandwich)
    foreign: np.ndarray = None  # (N, 2) point model, final refinement: the mean squared
    #                             symmetry residual of all pairs (before Tukey's weights)
    #                             over twice the noise variance, over the window and over
    #                             its inner half (_residual_energy)

    def put(self, rows, other: _Refined, which=slice(None)) -> None:
        """Replace the entries `rows` of every field both have with other's entries
        `which` (a second refinement of some of the same corners)."""
        for name in _REFINED_FIELDS:
            mine, theirs = getattr(self, name), getattr(other, name)
            if mine is not None and theirs is not None:
                mine[rows] = theirs[which]


# Tukey's biweight constant (95 % efficiency for Gaussian residuals).
_TUKEY_C = 4.685


def _weighted_median(values: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Row-wise weighted median of (N, K) values."""
    order = np.argsort(values, axis=1)
    rows = np.arange(len(values))
    c = np.cumsum(weights[rows[:, None], order], axis=1)  # (take_along_axis, without its overhead)
    half = 0.5 * c[:, -1:]
    k = np.minimum((c < half).sum(axis=1), values.shape[1] - 1)
    return values[rows, order[rows, k]]  # the value ranked k, not all of them sorted


def _inverse(A: np.ndarray) -> np.ndarray:
    """Inverses of a stack of matrices; the pseudo-inverse for the singular ones."""
    try:
        return np.linalg.inv(A)
    except np.linalg.LinAlgError:
        return np.linalg.pinv(A)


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
        # The correlation along each axis of two of their pixels, by the difference of
        # the pixels' offsets (-1, 0 or 1; the lags are integers: the same as from the
        # pixels themselves).
        d = ip - im_
        tx = {s: tab[np.minimum(np.abs(d[:, 0] + s), 3)] for s in (-1, 0, 1)}
        ty = {s: tab[np.minimum(np.abs(d[:, 1] + s), 3)] for s in (-1, 0, 1)}
        for (ax, ay), ba in zip(offs, wp):
            for (bx, by), bb in zip(offs, wm):
                cross += ba * bb * tx[ax - bx] * ty[ay - by]
        q.reshape(-1)[near] -= 2.0 * float(sign) * cross
    wsum = w.sum(axis=1)
    k_eff = wsum**2 / np.maximum((w**2).sum(axis=1), 1e-30)
    s2 = (w * e**2).sum(axis=1) / np.maximum((w * q).sum(axis=1), 1e-30) * k_eff / np.maximum(k_eff - npar, 1.0)
    return s2[:, None, None] * meat


_REFINED_FIELDS = ("pq", "cov", "asymmetry", "contrast", "snr", "crossing", "valid", "ok", "x", "offsets",
                   "line_sigma", "cov_pixels", "foreign")
