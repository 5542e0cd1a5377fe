"""The last grout line before a wall's foot: located on the plain gray image, with the
skirting's step beside it as a nuisance.

The high-passed gray (the feature the arms fit reads) turns a skirting's foot into a
ridge of each sign 1-3 px either side of its step, and cancels the grout line that
runs 1-2 px from it: the line search reaches the ridge beyond the step and the row is
refused (docs/detection.md, Limits). The plain gray image still shows both: across the
line, its profile is a blurred step plus a blurred line, and a fit of that model gives
the line's offset with the step's position, height and blur as nuisance parameters.
"""

from __future__ import annotations

import numpy as np

from .image import _Pyramid, _sample_columns
from .lattice_map import _map, _project_columns
from .refined import _pixel_correlation

# The profile across the line: +-_WALL_REACH_PX level px at steps of _WALL_STEP_PX,
# averaged over _WALL_ALONG places on each of its two arms from _WALL_ARM_CELLS[0] to
# [1] of a cell along it (away from the crossing line, whose own dip ends at the step).
_WALL_REACH_PX = 6.0
_WALL_STEP_PX = 0.25
_WALL_ALONG = 8
_WALL_ARM_CELLS = (0.1, 0.45)
_WALL_ITERATIONS = 4
# A step is recognized (and the line taken from the model) when the fit puts it this
# far from the line (level px), higher than the line is deep by this factor, with the
# line as deep as this many of its standard deviations, of the lattice's polarity, and
# both blurs within this range (level px): a grout line a few px from a wall's foot.
_WALL_GAP_PX = (0.75, 5.0)
_WALL_MIN_STEP_RATIO = 2.5
_WALL_MIN_SIGNIFICANCE = 5.0
_WALL_BLUR_PX = (0.3, 2.5)
# The residuals' autocovariance is summed over lags up to this (level px) for the
# misfit's share of the offset's variance.
_WALL_MISFIT_LAG_PX = 2.0
# The model's error that its residuals do not show (level px, added in square to the
# offset's standard deviation): the line's and the step's shapes trade off against
# the offset. On the wall rows of seed 0's 40- and 52-tiles-moderate and seed 1's
# 00-tiles-easy, the lines came out 0.02-0.3 px off (RMS 0.07, 0.19 and 0.16 px),
# with standard deviations of 0.02-0.1 px from the pixels and the misfit.
_WALL_MODEL_PX = 0.15
# Beyond the step, the other line must not show this deep (a share of its depth on
# the floor): a wall's foot ends it (on 40-tiles-moderate's skirting, a dip of a
# tenth to a third of the line's depth remains).
_WALL_BEYOND_DEPTH = 0.5
# ... on each arm at least this share of its height.
_WALL_ARM_STEP_SHARE = 0.5
# The profile is fitted up to this far beyond the step (level px).
_WALL_BEYOND_PX = 2.0
# ... and the line within this of where the fit started (level px).
_WALL_MAX_MOVE_PX = 2.5


def _phi(z):
    return np.exp(-0.5 * z * z) / np.sqrt(2.0 * np.pi)


def _big_phi(z):
    from scipy.special import ndtr

    return ndtr(z)


def _model(u, theta, polarity):
    """The profile (m, G) at offsets u (G,) of the parameters theta (m, 7): level a,
    step height h, line depth d, step position us and blur ss, line position ul and
    width sl; and its Jacobian (m, G, 7)."""
    a, h, d, us, ss, ul, sl = (theta[:, k:k + 1] for k in range(7))
    zs = (u[None] - us) / ss
    zl = (u[None] - ul) / sl
    ps, g = _phi(zs), np.exp(-0.5 * zl * zl)
    f = a + h * _big_phi(zs) - polarity * d * g
    J = np.stack([np.ones_like(f), _big_phi(zs), -polarity * g, -h * ps / ss, -h * ps * zs / ss,
                  -polarity * d * g * zl / sl, -polarity * d * g * zl * zl / sl], axis=2)
    return f, J


def _wall_line_fit(pyr: _Pyramid, H: np.ndarray, x: np.ndarray, family, level: int, polarity: float,
                   with_step: bool = True, arm=None):
    """Fit a grout line beside a step to the plain gray profile across line `family`
    (0 or 1, or one for each corner (m,)) of each corner x (m, 2) (lattice units; H (m, 3, 3) lattice -> level-0 px) at pyramid
    `level`, from the line at x. Returns the line's offset from x (m,) and its standard
    deviation (m,), both in cells across the line, whether a step beside the line was
    recognized (m,) bool (_WALL_GAP_PX ...), the side of the line the step is on
    (m,) (+1: towards larger lattice coordinates), the step's height and the line's
    depth (m,), gray. Without `with_step`, a line alone (and
    found where it shows: _WALL_MIN_SIGNIFICANCE, _WALL_BLUR_PX, _WALL_MAX_MOVE_PX);
    given `arm` (m,) of +1 or -1, on that arm of the line only.

    The standard deviation is the pixels' (the offset is a function of the profile,
    the profile a bilinear average of pixels: the gradient of the offset with respect
    to each pixel, summed in square, at the pixel variance that explains the
    residuals, and at least the image's noise), with the step's and the line's other
    parameters free: a step close to the line widens it."""
    m = len(x)
    offset, sigma, found = np.zeros(m), np.full(m, np.inf), np.zeros(m, bool)
    if m == 0:
        return offset, sigma, found, offset.copy(), offset.copy(), offset.copy()
    # Without a step, its height, place and blur stay fixed (at 0, 0 and 1).
    free = np.array([1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]) if with_step else np.array([1.0, 0.0, 1.0, 0.0, 0.0, 1.0, 1.0])
    fixed = np.diag(1.0 - free)
    H = np.asarray(H, float)
    scale = 2.0**-level
    Hl = H.copy()
    Hl[:, :2, :] *= scale
    image = pyr.level(level)
    hgt, wid = image.shape[:2]
    family = np.broadcast_to(np.asarray(family, int), (m,))
    other = 1 - family
    rows = np.arange(m)
    _, J = _map(Hl, x[:, None, :])
    J = J[:, 0]
    area = np.abs(J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0])
    along = np.linalg.norm(J[rows, :, other], axis=1)
    across = area / np.maximum(along, 1e-12)  # level px per cell across the line
    u = np.arange(-_WALL_REACH_PX, _WALL_REACH_PX + 1e-9, _WALL_STEP_PX)  # level px
    G = len(u)
    t = np.linspace(*_WALL_ARM_CELLS, _WALL_ALONG)
    t = np.concatenate([t, -t])[None, :] if arm is None else np.asarray(arm, float)[:, None] * t[None, :]
    T = t.shape[1]
    # The lattice points: across the line, and along it.
    u_pts = np.broadcast_to(x[rows, family, None, None] + (u[None, :] / across[:, None])[:, None, :], (m, T, G))
    t_pts = np.broadcast_to(x[rows, other, None, None] + t[:, :, None], (m, T, G))
    first = (family == 0)[:, None, None]
    p, q = _project_columns(Hl, np.where(first, u_pts, t_pts).reshape(m, -1), np.where(first, t_pts, u_pts).reshape(m, -1))
    inside = ((p >= 0) & (p <= wid - 1) & (q >= 0) & (q <= hgt - 1)).reshape(m, T, G).all(axis=2)  # (m, T)
    count = inside.sum(axis=1)
    values = _sample_columns(image, p, q)[..., 0].reshape(m, T, G)
    v = (values * inside[:, :, None]).sum(axis=1) / np.maximum(count, 1)[:, None]  # (m, G)
    # Start: the step where the profile's slope is largest (a step's slope over a px or
    # two is many times a thin line's flanks'), the line at x, both blurs a px; the
    # linear parameters by least squares.
    slope = np.abs(np.gradient(v, axis=1))
    theta = np.zeros((m, 7))
    theta[:, 3] = u[np.argmax(slope, axis=1)] if with_step else 0.0
    theta[:, 4] = 1.0
    theta[:, 6] = 1.0
    # The profile only up to _WALL_BEYOND_PX beyond the step: a skirting seen from
    # afar is a few px tall, and its top edge, a second step, is no part of the model.
    wu = np.ones((m, G))
    if with_step:
        wu = ((u[None] - theta[:, 3:4]) * np.sign(theta[:, 3:4]) <= _WALL_BEYOND_PX).astype(float)
    _, Jm = _model(u, theta, polarity)
    lin = Jm[:, :, :3] * free[:3] * wu[..., None]
    theta[:, :3] = np.linalg.solve(np.matmul(lin.transpose(0, 2, 1), lin) + np.diag(1.0 - free[:3]) + 1e-12 * np.eye(3),
                                   np.matmul(lin.transpose(0, 2, 1), (v * wu)[..., None]))[..., 0]
    damping = np.full(m, 1e-3)
    f, Jm = _model(u, theta, polarity)
    Jm = Jm * free * wu[..., None]
    rss = (wu * (v - f) ** 2).sum(axis=1)
    for _ in range(_WALL_ITERATIONS):
        A = np.matmul(Jm.transpose(0, 2, 1), Jm)
        grad = np.matmul(Jm.transpose(0, 2, 1), (wu * (v - f))[..., None])[..., 0]
        Ad = A + damping[:, None, None] * (np.diagonal(A, axis1=1, axis2=2)[:, :, None] * np.eye(7) + 1e-12 * np.eye(7)) + fixed
        step = np.linalg.solve(Ad, grad[..., None])[..., 0]
        trial = theta + step
        trial[:, 4] = np.clip(trial[:, 4], 0.1, 5.0)
        trial[:, 6] = np.clip(trial[:, 6], 0.1, 5.0)
        ft, Jt = _model(u, trial, polarity)
        Jt = Jt * free * wu[..., None]
        rss_t = (wu * (v - ft) ** 2).sum(axis=1)
        better = rss_t < rss
        theta = np.where(better[:, None], trial, theta)
        f = np.where(better[:, None], ft, f)
        Jm = np.where(better[:, None, None], Jt, Jm)
        rss = np.where(better, rss_t, rss)
        damping = np.where(better, damping * 0.3, damping * 10.0)
    _, h, d, us, ss, ul, sl = theta.T
    # The offset's gradient with respect to the profile, then to the pixels.
    A = np.matmul(Jm.transpose(0, 2, 1), Jm) + 1e-12 * np.eye(7) + fixed
    try:
        gain = np.matmul(np.linalg.inv(A), Jm.transpose(0, 2, 1))  # (m, 7, G)
    except np.linalg.LinAlgError:
        return offset, sigma, found, offset.copy(), offset.copy(), offset.copy()
    # The model's misfit (a grout line is no Gaussian, nor a skirting's foot a blurred
    # step) is no white noise: its share of the offset's variance from the residuals'
    # autocovariance over _WALL_MISFIT_LAG_PX (Newey and West's estimate, Bartlett
    # weights), where it exceeds the pixels'.
    noise = pyr.level_noise(level)
    resid = wu * (v - f)
    gl = gain[:, 5, :]
    lags = round(_WALL_MISFIT_LAG_PX / _WALL_STEP_PX)
    misfit = np.zeros(m)
    for lag in range(lags + 1):
        gamma = (resid[:, :G - lag] * resid[:, lag:]).sum(axis=1) / np.maximum(wu.sum(axis=1), 1.0)
        weight = (1.0 if lag == 0 else 2.0) * (1.0 - lag / (lags + 1.0))
        misfit += weight * gamma * (gl[:, :G - lag] * gl[:, lag:]).sum(axis=1)
    rms = np.sqrt(np.maximum(noise**2, rss / np.maximum(wu.sum(axis=1) - free.sum(), 1)))
    # (The lines beside must lie beyond the profile: the model has one line.)
    found = ((count >= T // 2) & (across >= 2.0 * _WALL_REACH_PX) & np.isfinite(theta).all(axis=1)
             & (d > 0) & (d >= _WALL_MIN_SIGNIFICANCE * rms)
             & (sl >= _WALL_BLUR_PX[0]) & (sl <= _WALL_BLUR_PX[1])
             & (np.abs(ul) <= _WALL_MAX_MOVE_PX))
    if with_step:
        gap = np.abs(us - ul)
        found &= ((gap >= _WALL_GAP_PX[0]) & (gap <= _WALL_GAP_PX[1])
                  & (np.abs(h) >= _WALL_MIN_STEP_RATIO * np.abs(d))
                  & (ss >= _WALL_BLUR_PX[0]) & (ss <= _WALL_BLUR_PX[1]))
        if arm is None:
            # A wall's foot runs along the line: the step shows on both arms, where the
            # joint fit put it (each arm's level, step and line alone refitted), at
            # _WALL_ARM_STEP_SHARE of its height at least. (A skirting across the
            # lattice's diagonal, a rug's corner or a lamp's foot shows on one arm.)
            half = T // 2
            for a_ in (slice(0, half), slice(half, T)):
                n_a = inside[:, a_].sum(axis=1)
                v_a = (values[:, a_] * inside[:, a_, None]).sum(axis=1) / np.maximum(n_a, 1)[:, None]
                X = Jm[:, :, :3]  # (wu-weighted)
                theta_a = np.linalg.solve(np.matmul(X.transpose(0, 2, 1), X) + 1e-12 * np.eye(3),
                                          np.matmul(X.transpose(0, 2, 1), (wu * v_a)[..., None]))[..., 0]
                found &= (n_a > 0) & (theta_a[:, 1] * h > 0) & (np.abs(theta_a[:, 1]) >= _WALL_ARM_STEP_SHARE * np.abs(h))
    # The offset's variance from the pixels' noise, for the lines found.
    rho = _pixel_correlation(level)
    correlated = (1.0 + 2.0 * rho[1] + 2.0 * rho[2]) ** 2
    var = np.full(m, np.inf)
    for k in np.flatnonzero(found):
        pk, qk = p[k].reshape(T, G)[inside[k]], q[k].reshape(T, G)[inside[k]]
        p0, q0 = np.floor(pk).astype(int), np.floor(qk).astype(int)
        fp, fq = pk - p0, qk - q0
        taps = []
        for dp, dq, wgt in ((0, 0, (1 - fp) * (1 - fq)), (1, 0, fp * (1 - fq)), (0, 1, (1 - fp) * fq), (1, 1, fp * fq)):
            taps.append((np.minimum(q0 + dq, hgt - 1) * wid + np.minimum(p0 + dp, wid - 1), wgt / count[k]))
        flat = np.concatenate([r[0] for r in taps]).ravel()
        weights = np.concatenate([r[1] for r in taps]).ravel()  # (4 T' G,) pixel weights of the profile
        column = np.tile(np.arange(G), 4 * int(inside[k].sum()))
        # Each profile point's own sum of squared pixel weights (its noise), and the
        # offset's gradient over the pixels.
        keys, inverse = np.unique(flat, return_inverse=True)
        c_k = np.bincount(column, weights**2, minlength=G)
        used = wu[k] > 0
        pixel_var = max(noise**2, float(rss[k]) / max(used.sum() - free.sum(), 1) / max(float(c_k[used].mean()), 1e-30))
        g = np.bincount(inverse, weights * gain[k, 5, column], minlength=len(keys))
        var[k] = pixel_var * correlated * float(g @ g)
    sig_l = np.sqrt(np.maximum(var, misfit) + _WALL_MODEL_PX**2)
    found &= np.isfinite(sig_l)
    return ul / across, sig_l / across, found, np.sign(us - ul), np.abs(h), d


def _wall_foot(feat, H: np.ndarray, x0: np.ndarray, ref, idx: np.ndarray, level: int, polarity: float | None,
               prior_cells=None, pixel_noise: bool = False, foreign_edges: bool = False, taken=None):
    """The nodes `idx` (indices into the N starts x0 (N, 2), lattice units, of a
    refinement `ref`, _Refined) whose arms fit failed, tried as corners beside a wall's
    foot: where the plain gray profile across one of a node's lines, at its start,
    shows a step beside a grout line (_wall_line_fit; the higher step where both do),
    that line is taken from the fit, the other from a fit of the plain profile across
    it on its arm away from the step (a line alone, which must show there and not on
    the arm beyond), and the corner is where they cross (along the lattice's
    directions). Its covariance is the two lines' variances across them. Replaces
    those nodes' entries of `ref` (the tests' measures from the arms fit, _refine_arms
    at `level`, started at the wall line) and returns them (indices into N) and the
    family (0 or 1) of each one's wall line.
    `taken`, a function of lattice nodes (M, 2) int, says which the lattice has: a
    wall's foot row is its last on the step's side (the node beyond is on the wall).
    """
    from .arms import _refine_arms
    from .image import _final_level

    idx = np.asarray(idx, int)
    if polarity is None or feat.kind != "gray" or feat.model != "ridge" or len(idx) == 0:
        return idx[:0], idx[:0]
    H = np.broadcast_to(np.asarray(H, float), (len(x0), 3, 3))
    if taken is not None:
        # Only nodes at the lattice's edge (a neighbour missing) can be a wall's foot's.
        nodes = np.rint(np.asarray(x0, float)[idx]).astype(int)
        steps = np.array([[1, 0], [-1, 0], [0, 1], [0, -1]])
        edge = np.zeros(len(idx), bool)
        for e in steps:
            edge |= ~np.asarray(taken(nodes + e), bool)
        idx = idx[edge]
        if len(idx) == 0:
            return idx, idx
    start = np.asarray(x0, float)[idx]
    fine = _final_level(feat)
    n = len(idx)
    both = _wall_line_fit(feat.pyr, np.concatenate([H[idx], H[idx]]), np.concatenate([start, start]),
                          np.repeat([0, 1], n), fine, polarity)
    fits = [[c[:n] for c in both], [c[n:] for c in both]]
    found = np.stack([fits[0][2], fits[1][2]], axis=1)
    one = found.any(axis=1)
    if not one.any():
        return idx[:0], idx[:0]
    # (Where both lines show a step, the wall's is the higher.)
    height = np.where(found, np.stack([fits[0][4], fits[1][4]], axis=1), -1.0)
    sel, family = idx[one], np.argmax(height[one], axis=1)
    k = np.flatnonzero(one)
    offset, sigma, _, side = (np.where(family == 0, fits[0][c][k], fits[1][c][k]) for c in range(4))
    x1 = start[one].copy()
    rows = np.arange(len(sel))
    x1[rows, family] += offset
    wall_side = np.ones(len(sel), bool)
    if taken is not None:
        nodes = np.rint(start[one]).astype(int)
        nodes[rows, family] += side.astype(int)
        wall_side = ~np.asarray(taken(nodes), bool)
    other = 1 - family
    x = x1.copy()
    # The other line on the plain image too, on its arm away from the step (beside a
    # 140-level step, the arms fit of a 7-level line is pulled 1-2 px along the wall),
    # where it must show; and on the arm beyond the step, where a wall's foot ends it
    # (a highlight's edge, also a step beside a grout line and along it, does not): no
    # line there _WALL_BEYOND_DEPTH as deep as on the floor.
    g = np.concatenate([rows, rows])
    off_o, sig_o, ok_o, _, _, depth = _wall_line_fit(feat.pyr, H[sel[g]], x1[g], other[g], fine, polarity,
                                                     with_step=False, arm=np.concatenate([-side, side]))
    n_s = len(sel)
    beyond = ok_o[n_s:] & (depth[n_s:] >= _WALL_BEYOND_DEPTH * np.maximum(depth[:n_s], 0.0))
    cross_sigma = sig_o[:n_s]
    x[rows, other] += np.where(ok_o[:n_s], off_o[:n_s], 0.0)
    keep = ok_o[:n_s] & ~beyond & wall_side
    if not keep.any():
        return idx[:0], idx[:0]
    sel, family, other, sigma, cross_sigma, x, x1 = (v[keep] for v in (sel, family, other, sigma, cross_sigma, x, x1))
    rows = np.arange(len(sel))
    # The tests' measures from the arms fit started there.
    prior = {} if prior_cells is None else {"prior_cells": np.broadcast_to(np.asarray(prior_cells, float), (len(x0),))[sel],
                                            "prior_x": x1}
    arms = _refine_arms(feat, H[sel], x1, level=level, iterations=3, pixel_noise=pixel_noise,
                        foreign_edges=foreign_edges, **prior)
    pq, J = _map(H[sel], x[:, None, :])
    pq, J = pq[:, 0], J[:, 0]
    # The lines' offset variances (cells^2), each from its own fit; they cross along
    # the lattice's directions.
    var = np.zeros((len(sel), 2))
    var[rows, family] = sigma**2
    var[rows, other] = cross_sigma**2
    arms.x, arms.pq = x, pq
    arms.cov = np.matmul(J * var[:, None, :], J.transpose(0, 2, 1))
    if pixel_noise:
        arms.cov_pixels = arms.cov.copy()
    # (Across each line, px: cells times the spacing of its neighbours.)
    spacing = np.abs(np.linalg.det(J))[:, None] / np.maximum(np.linalg.norm(J[:, :, ::-1], axis=1), 1e-12)
    arms.line_sigma = np.sqrt(var) * spacing
    arms.ok &= np.isfinite(arms.cov).all(axis=(1, 2))
    ref.put(sel, arms)
    return sel, family
