"""Consistency: each corner against the homography of its neighbours (fitted without
it) and of the whole lattice; a doubtful corner is dropped.
"""

from __future__ import annotations

import numpy as np

from . import MIN_CORNERS
from .lattice_map import _apply, _cell_px, _fit_lattice, _jacobian
from .refined import _inverse

# A corner with a wrong index (a grout corner slid to a neighbouring crossing, a corner
# found on a wall's foot instead of the row hidden under it) bends a calibration
# silently. Before they are returned, every corner is checked against the homography of
# its neighbours on the lattice (fitted without it, so that a lens's distortion, smooth
# over a few cells, stays in the model), and against the homography of the whole
# lattice (a region whose indices slipped by a cell is locally consistent, but not
# globally). A doubtful corner is dropped rather than kept.

# Neighbours: the corners within this many cells (Chebyshev distance), at least
# _CHECK_MIN_NEIGHBOURS of them on three lines of each family; first those off the
# corner's own two lines (a row slid by a few pixels would support its own corners,
# and bend the prediction of the good row beside it more than its own), the window
# widened once where they are too few; then, at a narrow strip of lattice, with its own
# lines too; else the corner goes.
_CHECK_RADIUS = 2
_CHECK_MIN_NEIGHBOURS = 8
_CHECK_WINDOWS = ((False, _CHECK_RADIUS), (False, _CHECK_RADIUS + 1),
                  (True, _CHECK_RADIUS), (True, _CHECK_RADIUS + 1))
# A corner goes when its squared Mahalanobis distance from its neighbours' prediction
# exceeds this (chi-square with 2 dof: p = 3e-4), in units of the median over the
# lattice when the stated covariances turn out too small (JPEG's correlated noise).
_CHECK_CHI2 = 16.0
# ... and only when it is also this far (px) from that prediction: real corners'
# errors have heavier tails than a Gaussian (JPEG blocks, print texture: 0.3-0.6 px
# beside a median of 0.1 px on photos of a printed board), while a corner misplaced
# onto another feature, or pulled by an occluder, is pixels off.
_CHECK_NEIGHBOUR_MIN_PX = 1.0
# ... or when it is too far from the whole lattice's homography: beyond 5 robust
# standard deviations of the corners' distances from it (chi-square, 2 dof: p = 4e-6)
# and beyond 3 % of a cell and 2 px (a slipped index is a cell off, a row slid onto a
# wall's foot a fifth of one; a real lens bends a board's rim rows 1-1.5 px from the
# homography of all).
_CHECK_GLOBAL_SIGMAS = 5.0
_CHECK_GLOBAL_CELLS = 0.03
_CHECK_GLOBAL_MIN_PX = 2.0


def _neighbour_predictions(ij: np.ndarray, pq: np.ndarray, cov: np.ndarray, alive: np.ndarray,
                           radius: int, which: np.ndarray | None = None, own_lines: bool = True):
    """Each corner's position (N, 2) predicted by the homography of its alive neighbours
    within `radius` cells (weighted least squares on their pixel errors: a DLT, then two
    Gauss-Newton steps), and the prediction's covariance (N, 2, 2) from that fit; NaN
    where there are fewer than _CHECK_MIN_NEIGHBOURS, and for the corners not in
    `which` (N,) bool (default all). Without `own_lines`, the neighbours on the corner's
    own two lattice lines are left out (a slid row does not support its own corners)."""
    n = len(ij)
    pred = np.full((n, 2), np.nan)
    pcov = np.full((n, 2, 2), np.nan)
    lo = ij.min(axis=0) - radius
    size = ij.max(axis=0) - lo + radius + 1
    table = np.full(tuple(size), -1)
    table[tuple((ij[alive] - lo).T)] = np.flatnonzero(alive)
    d = np.array([(a, b) for a in range(-radius, radius + 1) for b in range(-radius, radius + 1)
                  if (a, b) != (0, 0) and (own_lines or (a != 0 and b != 0))], float)
    k = ij[:, None, :] - lo + d[None].astype(int)
    nb = table[k[..., 0], k[..., 1]]  # (n, K) neighbour index or -1
    have = nb >= 0
    # At least _CHECK_MIN_NEIGHBOURS, on three lines of each family at least (two rows
    # of points do not fix a homography).
    spans = [np.stack([(have & (d[None, :, axis] == v)).any(axis=1) for v in range(-radius, radius + 1)],
                      axis=1).sum(axis=1) for axis in (0, 1)]
    enough = (have.sum(axis=1) >= _CHECK_MIN_NEIGHBOURS) & (spans[0] >= 3) & (spans[1] >= 3)
    sel = np.flatnonzero(enough if which is None else enough & which)
    if len(sel) == 0:
        return pred, pcov
    have, nb = have[sel], np.where(have[sel], nb[sel], 0)
    m, K = have.shape
    var = np.trace(cov, axis1=1, axis2=2) / 2.0  # isotropic weights, px^2
    P = pq[nb]  # (m, K, 2)
    w = np.where(have, 1.0 / np.maximum(var[nb], 1e-12), 0.0)
    # Pixels relative to the neighbours' centroid, over their spread: well conditioned.
    wsum = w.sum(axis=1, keepdims=True)
    c = (w[..., None] * P).sum(axis=1) / wsum
    s = np.sqrt((w * ((P - c[:, None]) ** 2).sum(axis=2)).sum(axis=1) / wsum[:, 0]) + 1e-12
    b = (P - c[:, None]) / s[:, None, None]
    wn = w * s[:, None] ** 2  # weights in those units
    a = np.broadcast_to(d, b.shape)
    sw = np.sqrt(wn)
    A = np.zeros((m, 2 * K, 9))
    A[:, 0::2, 0:2], A[:, 0::2, 2] = a, 1.0
    A[:, 0::2, 6:8], A[:, 0::2, 8] = -b[..., :1] * a, -b[..., 0]
    A[:, 1::2, 3:5], A[:, 1::2, 5] = a, 1.0
    A[:, 1::2, 6:8], A[:, 1::2, 8] = -b[..., 1:] * a, -b[..., 1]
    A *= np.repeat(sw, 2, axis=1)[..., None]
    h = np.linalg.svd(A, full_matrices=False)[2][:, -1]
    h = h / np.where(np.abs(h[:, 8:]) > 1e-12, h[:, 8:], 1e-12)
    theta = h[:, :8]
    for it in range(3):
        u = theta[:, None, 0] * a[..., 0] + theta[:, None, 1] * a[..., 1] + theta[:, None, 2]
        v = theta[:, None, 3] * a[..., 0] + theta[:, None, 4] * a[..., 1] + theta[:, None, 5]
        q = theta[:, None, 6] * a[..., 0] + theta[:, None, 7] * a[..., 1] + 1.0
        q = np.where(np.abs(q) > 1e-9, q, 1e-9)
        pu, pv = u / q, v / q
        J = np.zeros((m, K, 2, 8))
        J[..., 0, 0], J[..., 0, 1], J[..., 0, 2] = a[..., 0] / q, a[..., 1] / q, 1.0 / q
        J[..., 1, 3], J[..., 1, 4], J[..., 1, 5] = a[..., 0] / q, a[..., 1] / q, 1.0 / q
        J[..., 0, 6], J[..., 0, 7] = -pu * a[..., 0] / q, -pu * a[..., 1] / q
        J[..., 1, 6], J[..., 1, 7] = -pv * a[..., 0] / q, -pv * a[..., 1] / q
        Jw = (J * sw[..., None, None]).reshape(m, 2 * K, 8)
        N = np.matmul(Jw.transpose(0, 2, 1), Jw) + 1e-12 * np.eye(8)
        if it == 2:
            break
        e = (np.stack([pu, pv], axis=-1) - b) * sw[..., None]
        theta = theta - np.matmul(_inverse(N), np.matmul(Jw.transpose(0, 2, 1), e.reshape(m, -1, 1)))[..., 0]
    # At lattice offset (0, 0): (theta2, theta5); its Jacobian picks those parameters.
    g = np.zeros((m, 2, 8))
    g[:, 0, 2] = g[:, 1, 5] = 1.0
    C = np.matmul(np.matmul(g, _inverse(N)), g.transpose(0, 2, 1))
    pred[sel] = c + theta[:, [2, 5]] * s[:, None]
    pcov[sel] = C * s[:, None, None] ** 2
    return pred, pcov


def _worst_nearby(ij: np.ndarray, z: np.ndarray) -> np.ndarray:
    """(N,) whether each corner's z is the largest within _CHECK_RADIUS cells."""
    import cv2

    lo = ij.min(axis=0)
    table = np.zeros(tuple(ij.max(axis=0) - lo + 1), np.float32)
    table[tuple((ij - lo).T)] = z
    side = 2 * _CHECK_RADIUS + 1
    top = cv2.dilate(table, np.ones((side, side), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=0)
    return z >= top[tuple((ij - lo).T)]


def _consistent(ij: np.ndarray, pq: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """(N,) which corners agree with their neighbours and with the whole lattice."""
    n = len(ij)
    alive = np.ones(n, bool)
    if n == 0:
        return alive
    def whole_lattice():
        # The whole lattice: the worst corner too far from the homography of all goes,
        # until none is (a slipped edge row, or a corner at the lattice's rim, bends a
        # homography of its own few neighbours, not that of all). Too far: beyond
        # _CHECK_GLOBAL_SIGMAS robust standard deviations of all the corners' distances
        # (lens distortion makes them a pixel or more on real photos), and beyond
        # _CHECK_GLOBAL_CELLS of a cell and _CHECK_GLOBAL_MIN_PX.
        while alive.sum() > 4:
            sel = np.flatnonzero(alive)
            H = _fit_lattice(ij[sel], pq[sel])
            cell = _cell_px(_jacobian(H, ij[sel].astype(float)))
            off = np.linalg.norm(_apply(H, ij[sel]) - pq[sel], axis=1)
            sigma = np.sqrt(np.median(off**2) / 1.386)
            bound = np.maximum(np.maximum(_CHECK_GLOBAL_SIGMAS * sigma, _CHECK_GLOBAL_CELLS * cell),
                               _CHECK_GLOBAL_MIN_PX)
            if (off <= bound).all():
                break
            alive[sel[np.argmax(off / bound)]] = False

    pred, pcov = np.full((n, 2), np.nan), np.full((n, 2, 2), np.nan)
    stale = alive.copy()

    def judged():
        """z2 (N,) of every alive corner against its alive neighbours, which corners had
        enough of them (the window widens once where they are too few), and the distance
        (px) from the prediction. Only the `stale` predictions are computed again (those
        with a corner gone within reach)."""
        fresh, fcov = np.full((n, 2), np.nan), np.full((n, 2, 2), np.nan)
        for own_lines, radius in _CHECK_WINDOWS:
            missing = stale & alive & ~np.isfinite(fresh).all(axis=1)
            if not missing.any():
                break
            more, mcov = _neighbour_predictions(ij, pq, cov, alive, radius, missing, own_lines)
            fresh[missing], fcov[missing] = more[missing], mcov[missing]
        pred[stale], pcov[stale] = fresh[stale], fcov[stale]
        checked = alive & np.isfinite(pred).all(axis=1)
        r = np.where(checked[:, None], pq - pred, 0.0)
        total = np.where(checked[:, None, None], cov + pcov, np.eye(2))
        return np.einsum("na,nab,nb->n", r, _inverse(total), r), checked, np.linalg.norm(r, axis=1)

    while alive.sum() > 0:
        z2, checked, off = judged()
        alone = alive & ~checked
        scale = max(1.0, float(np.median(z2[checked])) / 1.386) if checked.any() else 1.0
        bad = checked & (z2 > _CHECK_CHI2 * scale) & (off > _CHECK_NEIGHBOUR_MIN_PX)
        # Far beyond the bound, several go at once, but only each the worst among its
        # neighbours: a good corner beside bad ones is predicted from them, and is judged
        # again once they are gone.
        drop = alone | (bad & (z2 > 4.0 * _CHECK_CHI2 * scale) & _worst_nearby(ij, np.where(checked, z2, 0.0)))
        if bad.any():
            drop[np.argmax(np.where(bad, z2, -np.inf))] = True
        if not drop.any():
            break
        alive &= ~drop
        # A prediction reaches _CHECK_RADIUS + 1 cells (the widened window).
        reach = np.abs(ij[:, None, :] - ij[drop][None]).max(axis=2) <= _CHECK_RADIUS + 1
        stale = alive & reach.any(axis=1)
    whole_lattice()
    return alive


def _start_inflation(ij: np.ndarray, pq: np.ndarray, cov: np.ndarray) -> float:
    """The factor (at least 1) that the corners' covariances (pq (N, 2), cov (N, 2, 2),
    level-0 px, at lattice nodes ij (N, 2)) need for their distances from their
    neighbours' predictions (_neighbour_predictions, off their own lines) to have the
    median squared Mahalanobis distance of a 2-D Gaussian. On parquet the gray image's
    symmetry is biased by the slats' random tones, which its fit's residuals do not show
    (05-parquet-moderate: 20 times too confident); the parquet edges' covariances, set on
    their own arms, replace most of them, and a corner that keeps the symmetry's must
    not claim to be 20 times better than its neighbours."""
    pred, pcov = _neighbour_predictions(ij, pq, cov, np.ones(len(ij), bool), _CHECK_RADIUS, own_lines=False)
    checked = np.isfinite(pred).all(axis=1)
    if checked.sum() < MIN_CORNERS:
        return 1.0
    r = pq[checked] - pred[checked]
    z2 = np.einsum("na,nab,nb->n", r, _inverse(cov[checked] + pcov[checked]), r)
    return max(1.0, float(np.median(z2)) / _CHI2_2_MEDIAN)


# The median of a chi-square of 2 degrees of freedom.
_CHI2_2_MEDIAN = 1.386
