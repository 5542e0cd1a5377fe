"""Parquet: corners located on their block edges (each edge fitted along its length),
and the grain's alternation from block to block.
"""

from __future__ import annotations

import numpy as np

from .consistency import _CHECK_RADIUS, _neighbour_predictions
from .image import _orientation_field, _Pyramid, _sample
from .lattice_map import _apply, _level_for, _map
from .refined import _TUKEY_C, _inverse, _weighted_median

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
        Jm = np.empty(values.shape + (5,))
        np.negative(dz, out=Jm[..., 0])
        np.multiply(Jm[..., 0], tau[..., None], out=Jm[..., 1])
        np.multiply(-0.5 * dz, sgn[..., None], out=Jm[..., 2])
        np.multiply(Jm[..., 0], z, out=Jm[..., 3])
        Jm[..., 4] = g
        Jw = Jm * w[..., None]
        # The normal equations' blocks: Ntt sums over the rows t and offsets u (a matrix
        # product: einsum's own loops cost several times more here); Ntl (n, T, 5, 2)
        # and Nll, per row, over u; Nll (2 x 2, regularized) is inverted in closed form
        # and the rows' sum of Ntl Nll^-1 Ntl^T taken as one product over (t, a, b).
        Ntt = np.matmul(Jw.reshape(n, -1, 5).transpose(0, 2, 1), Jm.reshape(n, -1, 5))
        L = np.stack([np.ones_like(Phi), Phi], axis=-1)  # (n, T, U, 2)
        Ntl = np.matmul(Jw.transpose(0, 1, 3, 2), L)  # (n, T, 5, 2)
        Ntl0, Ntl1 = Ntl[..., 0], Ntl[..., 1]
        wPhi = w * Phi
        n00, n01, n11 = w.sum(axis=2) + 1e-9, wPhi.sum(axis=2), (wPhi * Phi).sum(axis=2) + 1e-9
        det_l = (n00 * n11 - n01 * n01)[..., None]
        M0 = (Ntl0 * n11[..., None] - Ntl1 * n01[..., None]) / det_l
        M1 = (Ntl1 * n00[..., None] - Ntl0 * n01[..., None]) / det_l
        Sm = Ntt - np.matmul(np.concatenate([M0, M1], axis=1).transpose(0, 2, 1),
                             np.concatenate([Ntl0, Ntl1], axis=1))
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


def _grain_alternation(pyr: _Pyramid, H: np.ndarray, ij: np.ndarray) -> float:
    """How much the grain direction turns from cell to cell: minus the correlation of
    the orientation field (double angle) at the centres of neighbouring cells. Near 1
    when each cell's grain is turned by a right angle from its neighbour's (parquet),
    near 0 for tiles and board squares (no grain, or the same texture everywhere)."""
    centres = ij[:400].astype(float) + 0.5
    _, J = _map(np.broadcast_to(H, (len(centres), 3, 3)), centres[:, None, :])
    level = int(np.median(_level_for(J[:, 0], 16.0, pyr)))
    F = pyr.level(level)
    o = np.dstack(_orientation_field(F, pyr.level_noise(level), tensor=pyr.structure_tensor(level)))
    scale = 2.0**-level
    # Both components of the double-angle field: a lattice turned 45 degrees in the
    # image has its grain all in the second.
    a = _sample(o, _apply(H, centres) * scale)
    b = _sample(o, _apply(H, centres + [1.0, 0.0]) * scale)
    return float(-(a * b).sum() / max(0.5 * ((a * a).sum() + (b * b).sum()), 1e-12))
