"""The least-squares map over many point pairs, with casadi, and its covariance.

:func:`fit_points` fits the eight parameters to N >= 4 pairs of floor points and pixels
under the noise model the caller states and returns a :class:`FitResult`: the map, the
8x8 covariance, residuals, outlier flags, and the propagation of the covariance to the
floor point seen at any pixel. :func:`cramer_rao_bound` gives the smallest covariance any
unbiased fit can reach on given points, for planning a calibration.

How it works. Both planes are whitened (an affine map giving the points centroid 0 and
covariance I) and the map is solved in those coordinates, with the normalized matrix's
last entry fixed to 1 (the depth of the points' centroid, never 0 for points a camera
sees). Residuals and their exact derivatives come from one symbolic casadi function of a
point, expanded once over a block of points and mapped over as many blocks as a fit
needs; they are evaluated through casadi's buffer interface, so a call costs about a
microsecond plus the arithmetic. Noise on the floor only is fitted as the inverse map
(image to floor), with the same function. A Levenberg-Marquardt loop forms the normal
equations with numpy; with noise on both planes the point function also eliminates the
true floor points (2x2 blocks, Schur complement), so every step is an 8x8 solve. The
step, and at the end the covariance and its propagation to the paper's parameters, are
casadi functions too: a fit is ~150 numpy and casadi calls, whose overhead (a
microsecond each) is most of its time. Four points are interpolated exactly, and their
covariance is the first-order propagation of the noise through the exact solve: two
casadi calls and one 8x8 LU solve (:func:`_fit_four`, ~30 us with its result).
"""

from __future__ import annotations

import itertools
import math
import threading
import weakref
from dataclasses import dataclass, field
from functools import cached_property, lru_cache

import numpy as np

from .correspondences import Correspondences, _broadcast_2x2
from .errors import ConvergenceError, DegenerateGeometryError, InputError
from .fields import frame_grid
from .projective import ProjectiveMap, _as_coordinates


@lru_cache(maxsize=None)
def _lapack():
    """scipy's LAPACK wrappers (imported on first use: scipy.linalg takes ~0.2 s to load)."""
    from scipy.linalg import lapack

    return lapack


def _chi2_2dof(probability: float) -> float:
    """Quantile of the chi-square distribution with 2 degrees of freedom (exact)."""
    return -2.0 * math.log1p(-probability)


#: Losses, applied to each point's squared normalized residual z (chi-square with 2
#: degrees of freedom for a correct model): see :func:`fit_points`.
LOSSES = ("linear", "huber", "cauchy")
#: How a fit's covariance is made (:func:`fit_points`): from the stated noise alone, or
#: never less than what the residuals' own scatter shows.
COVARIANCES = ("model", "sandwich")

#: Loss constants, in units of the noise scale: the radial Huber and Cauchy losses with
#: these keep 95% of the least-squares efficiency on 2-D Gaussian residuals
#: (tests/test_fit.py recomputes the efficiency by quadrature).
HUBER_K = 1.50114
CAUCHY_C = 2.54864
_EFFICIENCY = {"linear": 1.0, "huber": 0.95, "cauchy": 0.95}

#: A point is an inlier when its squared normalized residual is at most this: the 99.9%
#: quantile of chi-square with 2 degrees of freedom (13.8: a 3.7-sigma circle).
OUTLIER_CHI2 = _chi2_2dof(0.999)
# The robust initialization's inlier bound (the 99% quantile, 9.21).
_RANSAC_CHI2 = _chi2_2dof(0.99)
#: chi-square quantile (2 dof) of the 95% error ellipses, 5.99.
CHI2_95 = _chi2_2dof(0.95)

#: Convergence: the solver stops when its next step would lower the cost by less than
#: this many noise variances. Such a step moves the estimate by under 1% of a standard
#: deviation, far below anything the data can tell.
STEP_TOL = 1e-4
# When the noise scale is estimated from the residuals, the stopping rule's unit is
# floored at this (px^2, or the stated noise's variance), so exact data stop once the
# residuals are ~1e-9 px rather than chase rounding errors.
_TINY_SCALE2 = 1e-18
MAX_ITERATIONS = 100
_LAMBDA0, _LAMBDA_MIN, _LAMBDA_MAX = 1e-8, 1e-12, 1e12

# The points must determine the map. In whitened coordinates the DLT matrix M^T M has a
# second-smallest eigenvalue below this fraction of its largest only when a family of
# maps fits the points (all but one on a line, say); likewise an information matrix
# (Jacobi-scaled) with a larger condition number is singular to rounding.
_DLT_GAP_TOL = 1e-14
_MAX_CONDITION = 1e14

#: Robust initialization (RANSAC over 4-point samples): it stops once a sample free of
#: outliers has been drawn with this confidence, given the best consensus so far.
RANSAC_CONFIDENCE = 0.9999
_RANSAC_MIN_SAMPLES, _RANSAC_MAX_SAMPLES, _RANSAC_BATCH = 64, 4000, 64
# Samples with a triangle this small (whitened coordinates: the points have unit
# spread) are too close to collinear to give a useful map.
_MIN_SAMPLE_AREA = 1e-3
_LO_ROUNDS = 3
# Gauss-Newton steps per round of local optimization: enough to settle the inliers; the
# final fit converges from there.
_LO_STEPS = 2

# casadi evaluates the residuals over blocks of this many points (a block's function is
# expanded to scalar operations once; blocks are mapped), and fields over at most this
# many points per call (memory).
_BLOCK = 16
_CHUNK = 16384


# Constants of the hot path (fits take ~100 us: creating even these costs a little).
_EYE2, _ONE = np.eye(2), np.ones(1)
_EYE2.flags.writeable = _ONE.flags.writeable = False

# -- casadi: the model, built once ---------------------------------------------------


def _sx_residual(theta, x, p, l):
    """SX: the whitened residual r = L (f(theta, x) - p) of one point (2,), of the
    projective map f = ((a1 x + b1 y + c1) / (a x + b y + 1), (a2 x + b2 y + c2) /
    (a x + b y + 1)), L = [[l0, 0], [l1, l2]] the whitening of the point's noise."""
    import casadi as ca

    depth = theta[6] * x[0] + theta[7] * x[1] + 1
    f = ca.vertcat(theta[0] * x[0] + theta[1] * x[1] + theta[2],
                   theta[3] * x[0] + theta[4] * x[1] + theta[5]) / depth
    e = f - p
    return ca.vertcat(l[0] * e[0], l[1] * e[0] + l[2] * e[1])


# The kinds of point function: residuals and their derivatives in theta ("reduced"),
# also in the floor point ("with_x"), or the Gold Standard's per-point pieces ("gold");
# their inputs beyond theta: (name, rows per point).
_INPUTS = {"reduced": (("x", 2), ("p", 2), ("l", 3)),
           "with_x": (("x", 2), ("p", 2), ("l", 3)),
           "gold": (("X", 2), ("p", 2), ("l", 3), ("x", 2), ("lf", 3))}


@lru_cache(maxsize=None)
def _point_function(kind: str):
    """casadi function of one point: (theta, x, p, l) -> [J r]^T and, "with_x",
    A^T; "gold": (theta, X, p, l, x, lf) -> [J r]^T, [E^T c]^T, [W^T g_x]^T, z.

    r is :func:`_sx_residual`, J = dr/dtheta (2x8) and A = dr/dx (2x2). [J r] is 2x9,
    so that one matrix product of the stacked rows gives J^T J, J^T r and r^T r
    together. The outputs are transposed so that, read in casadi's column-major order,
    they come out row by row.

    The Gold Standard's point has residuals r at its true floor point X and
    r_f = L_f (X - x) at its measured one x (L_f = [[lf0, 0], [lf1, lf2]]); with
    A = dr/dX, V = A^T A + L_f^T L_f, W^T = A^T J, g_x = A^T r + L_f^T r_f, E^T = V^-1 W^T
    and c = V^-1 g_x, eliminating dX leaves J^T J - W V^-1 W^T and J^T r - W V^-1 g_x
    for the eight parameters: the [J r] rows' product less that of [E^T c] and
    [W^T g_x]; dX = -c - E^T dtheta. z = |r|^2 + |r_f|^2.
    """
    import casadi as ca

    theta = ca.SX.sym("theta", 8)
    inputs = [ca.SX.sym(name, size) for name, size in _INPUTS[kind]]
    x, p, l = inputs[:3]
    r = _sx_residual(theta, x, p, l)
    J = ca.jacobian(r, theta)
    outputs = [ca.horzcat(J, r).T]
    if kind == "with_x":
        outputs.append(ca.jacobian(r, x).T)
    if kind == "gold":
        measured, lf = inputs[3:]
        A = ca.jacobian(r, x)
        Lf = ca.vertcat(ca.horzcat(lf[0], 0), ca.horzcat(lf[1], lf[2]))
        r_f = ca.mtimes(Lf, x - measured)
        V = ca.mtimes(A.T, A) + ca.mtimes(Lf.T, Lf)
        V_inv = ca.vertcat(ca.horzcat(V[1, 1], -V[0, 1]), ca.horzcat(-V[1, 0], V[0, 0])) / ca.det(V)
        WT, g_x = ca.mtimes(A.T, J), ca.mtimes(A.T, r) + ca.mtimes(Lf.T, r_f)
        outputs += [ca.horzcat(ca.mtimes(V_inv, WT), ca.mtimes(V_inv, g_x)).T, ca.horzcat(WT, g_x).T,
                    ca.dot(r, r) + ca.dot(r_f, r_f)]
    return ca.Function(f"point_{kind}", [theta, *inputs], [ca.densify(o) for o in outputs])


@lru_cache(maxsize=None)
def _block_function(kind: str, shared: bool):
    """The point function over _BLOCK points (theta shared or one per point), expanded."""
    import casadi as ca

    point = _point_function(kind)
    theta = ca.SX.sym("theta", 8, 1 if shared else _BLOCK)
    inputs = [ca.SX.sym(name, size, _BLOCK) for name, size in _INPUTS[kind]]
    outputs = point.map(_BLOCK).call([ca.repmat(theta, 1, _BLOCK) if shared else theta, *inputs])
    return ca.Function("block", [theta, *inputs], [ca.densify(o) for o in outputs])


@lru_cache(maxsize=128)
def _mapped_function(kind: str, shared: bool, blocks: int):
    """The block function mapped over `blocks` blocks."""
    return _block_function(kind, shared).map(
        f"blocks_{blocks}", "serial", blocks, [0] if shared else [], [])


@lru_cache(maxsize=None)
def _propagation_function(inverse: bool):
    """casadi function: a fit's information matrix -> its covariances, in one call.

    (information M (8x8) of the solved map's normalized parameters theta at noise scale
    1, factor (1,) (the noise scale^2, over the loss's efficiency), theta (8), T_image,
    T_floor (3x3)) -> one vector: cov_n (8x8), the paper's parameters (8), their
    covariance (8x8), h22, the condition bound of M, and theta_n (8), the normalized
    floor -> image parameters: theta, or with `inverse` (the solved map goes from the
    image to the floor) those of its inverse map.

    cov_n = factor Psi M^-1 Psi^T (Psi = d theta_n / d theta, I or the inverse's
    derivative), with M^-1 from the Cholesky factor of M (its lower triangle)
    Jacobi-scaled to a unit diagonal S: n trace(S^-1) bounds the condition number from
    above (by at most a factor of n^2), and is NaN or inf where M is not positive
    definite to rounding. The paper's parameters are vec(H)[:8] / vec(H)[8] with
    H = T_image^-1 H_n T_floor (h22 = vec(H)[8] is the factor between normalized and
    paper depths), and their covariance Phi cov_n Phi^T with Phi their derivative. One
    evaluation (~2000-4000 instructions, a few microseconds) replaces ~30 small numpy
    calls that cost several times as much.
    """
    import casadi as ca

    # casadi reads the (row-major) numpy matrices column by column: transpose them.
    M = ca.SX.sym("information", 8, 8).T
    factor = ca.SX.sym("factor")
    theta, theta_n = ca.SX.sym("theta", 8), ca.SX.sym("theta_n", 8)
    T_image, T_floor = ca.SX.sym("T_image", 3, 3).T, ca.SX.sym("T_floor", 3, 3).T
    Z, condition = _sx_inverse_factor(M)  # M^-1 = Z^T Z
    Z = Z * ca.sqrt(factor)
    if inverse:
        inverse_n, _ = _sx_inverse(theta)
        Z = ca.mtimes(Z, ca.jacobian(inverse_n, theta).T)
    paper, h22, Phi = _sx_paper_parameters(theta_n, T_image, T_floor)
    Y = ca.mtimes(Z, Phi.T)
    output = ca.vertcat(ca.vec(_sx_gram(Z)), paper, ca.vec(_sx_gram(Y)), h22, condition, theta_n)
    if inverse:
        output = ca.substitute(output, theta_n, inverse_n)
    else:
        output = ca.substitute(output, theta_n, theta)
    return ca.Function("propagation", [M.T, factor, theta, T_image.T, T_floor.T], [output])


def _sx_paper_parameters(theta_n, T_image, T_floor):
    """SX: the paper's parameters vec(H)[:8] / vec(H)[8] of normalized floor -> image
    parameters theta_n (8), H = T_image^-1 H_n T_floor (3x3 SX, affine: their last rows are
    not read); h22 = vec(H)[8] (the
    factor between normalized and paper depths); and Phi (8x8), their derivative."""
    import casadi as ca

    matrix = ca.vertcat(ca.horzcat(theta_n[0], theta_n[1], theta_n[2]),
                        ca.horzcat(theta_n[3], theta_n[4], theta_n[5]),
                        ca.horzcat(theta_n[6], theta_n[7], 1))
    T_image, T_floor = (ca.vertcat(T[:2, :], ca.horzcat(0, 0, 1)) for T in (T_image, T_floor))  # affine
    h = ca.reshape(ca.mtimes([ca.inv(T_image), matrix, T_floor]).T, 9, 1)  # row by row
    theta = h[:8] / h[8]
    return theta, h[8], ca.jacobian(theta, theta_n)


def _sx_gram(A):
    """SX: A^T A, exactly symmetric."""
    import casadi as ca

    return ca.tril2symm(ca.tril(ca.mtimes(A.T, A)))


# The exact fit through four pairs (:func:`_fit_four`): the system's casadi function
# writes one vector of T_floor, T_image (3x3, row by row), the normalized floor points and
# pixels (4x2, row by row) (together, the "frame" the propagation reads), the DLT matrix
# A (8x8) and [b | I] (8x9) (both column by column, as LAPACK reads them).
_WORK = {"T_floor": 0, "T_image": 9, "xy": 18, "pq": 26, "A": 34, "rhs": 98, "size": 170}


@lru_cache(maxsize=None)
def _four_point_system():
    """casadi function: four pairs -> the exact fit's work vector (_WORK).

    (floor_xy, image_pq (4x2, row by row)) -> the work vector: both planes whitened as :func:`_whiten`
    does, and the DLT equations A theta = b of the normalized points: the rows
    (x, y, 1, 0, 0, 0, -p x, -p y) and (0, 0, 0, x, y, 1, -q x, -q y), b = (p, q) per
    point.
    """
    import casadi as ca

    floor, image = ca.SX.sym("floor_xy", 2, 4), ca.SX.sym("image_pq", 2, 4)  # column k: point k
    (T_floor, xy), (T_image, pq) = _sx_whiten(floor), _sx_whiten(image)
    A = ca.SX(8, 8)
    for k in range(4):
        (x, y), (p, q) = xy[:, k].nz, pq[:, k].nz
        A[2 * k, :] = ca.horzcat(x, y, 1, 0, 0, 0, -p * x, -p * y)
        A[2 * k + 1, :] = ca.horzcat(0, 0, 0, x, y, 1, -q * x, -q * y)
    rhs = ca.horzcat(ca.vec(pq), ca.SX.eye(8))
    output = ca.vertcat(ca.vec(T_floor.T), ca.vec(T_image.T), ca.vec(xy), ca.vec(pq), ca.vec(A), ca.vec(rhs))
    return ca.Function("four_point_system", [floor, image], [ca.densify(output)])


def _sx_whiten(points):
    """SX: :func:`_whiten` of four points (2x4, a point per column): T (3x3) and the
    whitened points (2x4)."""
    import casadi as ca

    n = points.shape[1]
    centroid = ca.sum2(points) / n
    centred = points - ca.repmat(centroid, 1, n)
    (s00, s01), (_, s11) = [[ca.dot(centred[i, :], centred[j, :]) for j in range(2)] for i in range(2)]
    l00 = 1 / ca.sqrt(s00 / n)
    l11 = 1 / ca.sqrt((s11 - s01 * s01 / s00) / n)
    l10 = -s01 / s00 * l11
    cx, cy = centroid[0], centroid[1]
    T = ca.vertcat(ca.horzcat(l00, 0, -l00 * cx), ca.horzcat(l10, l11, -l10 * cx - l11 * cy), ca.horzcat(0, 0, 1))
    return T, ca.mtimes(T[:2, :2], centred)


@lru_cache(maxsize=None)
def _four_point_propagation():
    """casadi function: the solved equations and the noise -> the exact fit's covariances,
    in one call.

    (frame (the work vector's first 34 entries, _WORK), [theta_n | A^-1] (8x9, column by
    column), cov_px, cov_floor (4x2x2 each, zero for no noise), factor (1,)) -> one
    vector: cov_n (8x8), the paper's parameters (8), their covariance (8x8), h22, the
    condition bound of the information, and the normalized depths of the four floor
    points (4).

    The DLT's equations F = A theta - b = 0 (row pair k: depth_k (f(theta, x_k) - p_k))
    give d theta = A^-1 (depth dp - B dx), B = depth df/dx, so cov_n = factor A^-1 M A^-T,
    M = blocks depth^2 C_px + B C_floor B^T (noise in normalized coordinates), computed
    as Z Z^T with Z = A^-1 L, L the blocks' Cholesky factors. Its inverse A^T M^-1 A is the
    Gauss-Newton information of every noise model at an exact fit (the Gold Standard's
    true floor points are then the measured ones), and the condition bound
    8 trace(S^-1) of :func:`_propagation_function` is 8 sum_j M_jj (M^-1)_jj of it.
    """
    import casadi as ca

    frame, solution = ca.SX.sym("frame", _WORK["A"]), ca.SX.sym("solution", 8, 9)
    covariances = [ca.SX.sym("cov_px", 16), ca.SX.sym("cov_floor", 16)]
    factor = ca.SX.sym("factor")

    def block(start, rows, columns):  # a row-major block of the frame
        return ca.reshape(frame[start:start + rows * columns], columns, rows).T

    T_floor, T_image = block(_WORK["T_floor"], 3, 3), block(_WORK["T_image"], 3, 3)
    xy, pq = block(_WORK["xy"], 4, 2), block(_WORK["pq"], 4, 2)
    theta_n, A_inv = solution[:, 0], solution[:, 1:]
    a, b = theta_n[6], theta_n[7]
    Z = ca.SX(8, 8)
    information_diagonal = ca.SX(8, 1)
    depths = []
    for k in range(4):
        (x, y), (p, q) = xy[k, :].nz, pq[k, :].nz
        depth = a * x + b * y + 1
        B = ca.vertcat(ca.horzcat(theta_n[0] - p * a, theta_n[1] - p * b),
                       ca.horzcat(theta_n[3] - q * a, theta_n[4] - q * b))
        C_px, C_floor = (ca.reshape(c[4 * k:4 * k + 4], 2, 2) for c in covariances)  # symmetric
        W_image, W_floor = (ca.vertcat(ca.horzcat(T[0, 0], 0), T[1, :2]) for T in (T_image, T_floor))
        M = (depth * depth * ca.mtimes([W_image, C_px, W_image.T])
             + ca.mtimes([B, W_floor, C_floor, W_floor.T, B.T]))
        l00 = ca.sqrt(M[0, 0])
        l10 = M[1, 0] / l00
        l11 = ca.sqrt(M[1, 1] - l10 * l10)
        u, v = A_inv[:, 2 * k], A_inv[:, 2 * k + 1]
        Z[:, 2 * k], Z[:, 2 * k + 1] = u * l00 + v * l10, v * l11
        # The information's diagonal: the squared columns of L^-1 A's row pair.
        first = ca.horzcat(x, y, 1, 0, 0, 0, -p * x, -p * y).T / l00
        second = (ca.horzcat(0, 0, 0, x, y, 1, -q * x, -q * y).T - l10 * first) / l11
        information_diagonal += first * first + second * second
        depths.append(depth)
    cov_unit = _sx_gram(Z.T)  # Z Z^T
    condition = 8 * ca.dot(information_diagonal, ca.diag(cov_unit))
    theta, h22, Phi = _sx_paper_parameters(theta_n, T_image, T_floor)
    Y = ca.mtimes(Phi, Z)
    output = ca.vertcat(ca.vec(factor * cov_unit), theta, ca.vec(factor * _sx_gram(Y.T)), h22, condition, *depths)
    return ca.Function("four_point_propagation", [frame, solution, *covariances, factor], [ca.densify(output)])


@lru_cache(maxsize=None)
def _step_function():
    """casadi function of one Levenberg-Marquardt step, the ~10 small numpy calls of a
    solver iteration in one evaluation.

    (G (9x9): the Gauss-Newton matrix A in G[:8, :8] and the gradient g in G[:8, 8];
    lam (1,)) -> (the step s solving (A + lam diag(|A_ii| + 1e-300)) s = -g (8), the
    predicted decrease -2 g.s - s.A s, the smallest Cholesky pivot of the damped matrix,
    > 0 when it is positive definite to rounding). The Cholesky factor reads the lower
    triangle.
    """
    import casadi as ca

    G = ca.SX.sym("G", 9, 9).T  # column-major read: transpose
    lam = ca.SX.sym("lam")
    A, g = G[:8, :8], G[:8, 8]
    L, pivots = _sx_cholesky(lambda i, j: A[i, j] + lam * (ca.fabs(A[i, i]) + 1e-300) if i == j else A[i, j])
    y = [None] * 8  # L y = -g, then L^T s = y
    for i in range(8):
        y[i] = (-g[i] - _sx_sum(L[i][k] * y[k] for k in range(i))) / L[i][i]
    step = [None] * 8
    for i in reversed(range(8)):
        step[i] = (y[i] - _sx_sum(L[k][i] * step[k] for k in range(i + 1, 8))) / L[i][i]
    s = ca.vertcat(*step)
    decrease = -2.0 * ca.dot(g, s) - ca.dot(s, ca.mtimes(A, s))
    return ca.Function("step", [G.T, lam], [ca.vertcat(s, decrease, ca.mmin(ca.vertcat(*pivots)))])


def _sx_cholesky(entry, n: int = 8):
    """SX: the lower Cholesky factor L (lists, n x n) of the symmetric matrix whose
    lower-triangle entries are entry(i, j) (i >= j), and its pivots (the squares of L's
    diagonal: all > 0 where the matrix is positive definite to rounding, else L holds
    NaN)."""
    import casadi as ca

    L = [[None] * n for _ in range(n)]
    pivots = []
    for j in range(n):
        pivots.append(entry(j, j) - _sx_sum(L[j][k] * L[j][k] for k in range(j)))
        L[j][j] = ca.sqrt(pivots[-1])
        for i in range(j + 1, n):
            L[i][j] = (entry(i, j) - _sx_sum(L[i][k] * L[j][k] for k in range(j))) / L[j][j]
    return L, pivots


def _sx_sum(terms):
    """Sum of SX terms (0 for none)."""
    import casadi as ca

    return sum(terms, ca.SX(0))


def _sx_inverse_factor(M):
    """Z (8x8, SX) with M^-1 = Z^T Z for a symmetric positive definite SX matrix M (its
    lower triangle read), and the condition bound 8 trace(S^-1) of M Jacobi-scaled to a
    unit diagonal S = D M D: with S = L L^T, Z = L^-1 D."""
    import casadi as ca

    n = M.shape[0]
    d = [1 / ca.sqrt(ca.fabs(M[i, i]) + 1e-300) for i in range(n)]
    L, _ = _sx_cholesky(lambda i, j: M[i, j] * d[i] * d[j], n)
    X = ca.SX(n, n)  # L^-1, lower triangular
    for i in range(n):
        X[i, i] = 1 / L[i][i]
        for j in range(i):
            X[i, j] = -_sx_sum(L[i][k] * X[k, j] for k in range(j, i)) * X[i, i]
    trace = ca.sum1(ca.sum2(X * X))  # trace(S^-1) = trace(X^T X)
    return ca.mtimes(X, ca.diag(ca.vertcat(*d))), n * trace


_BUFFERS = threading.local()


class _Slot:
    """This thread's casadi buffer for one function, and what is bound to it.

    Arguments and results are bound to the buffer before each evaluation, so a call
    costs about a microsecond. Binding costs ~0.7 us an array, so an argument still
    bound from the last call (the same array object: a fit's points, between its
    iterations) is not bound again; weak references make sure it is the same object.
    Scalar arguments are written into arrays of the slot's own, bound once.
    """

    __slots__ = ("function", "buffer", "evaluate", "bound", "scalars", "owned")

    def __init__(self, function):
        self.function = function
        self.buffer, self.evaluate = function.buffer()
        self.bound = [None] * function.n_in()
        self.scalars = [np.empty(1) for _ in range(function.n_in())]
        self.owned = None  # (arguments, result) of _call


def _slot(function) -> _Slot:
    cache = _BUFFERS.__dict__.setdefault("slots", {})
    slot = cache.get(id(function))
    if slot is None or slot.function is not function:
        if len(cache) >= 256:  # bounded: a process may fit many sizes of point sets
            cache.clear()
        slot = cache[id(function)] = _Slot(function)
    return slot


def _run(function, arguments, outputs) -> None:
    """Evaluate a casadi function on C-contiguous float64 arrays (or Python floats, for
    scalar arguments), into the arrays `outputs`."""
    slot = _slot(function)
    bound, set_arg = slot.bound, slot.buffer.set_arg
    for i, array in enumerate(arguments):
        if type(array) is float:
            slot.scalars[i][0] = array
            array = slot.scalars[i]
        reference = bound[i]
        if reference is None or reference() is not array:
            set_arg(i, memoryview(array))
            bound[i] = weakref.ref(array)
    set_res = slot.buffer.set_res
    for i, array in enumerate(outputs):
        set_res(i, memoryview(array))
    slot.evaluate()


def _call(function, *arguments) -> np.ndarray:
    """Evaluate a casadi function of one output on small arguments (arrays, or floats for
    scalars), copied into arrays of this thread's own that stay bound: copying a few
    dozen numbers costs a third of binding a fresh array. Returns the output, an array of
    this thread's own too: valid until the function's next call."""
    slot = _slot(function)
    if slot.owned is None:
        owned = [np.empty(1 if type(a) is float else np.shape(a)) for a in arguments], np.empty(function.nnz_out(0))
        for i, array in enumerate(owned[0]):
            slot.buffer.set_arg(i, memoryview(array))
        slot.buffer.set_res(0, memoryview(owned[1]))
        slot.owned = owned
    owned, result = slot.owned
    for target, argument in zip(owned, arguments):
        target[...] = argument
    slot.evaluate()
    return result


def _pad(array: np.ndarray, padded: int, fill=None) -> np.ndarray:
    """`array` (N, k) extended to `padded` rows: copies of its first row, or `fill`."""
    out = np.empty((padded,) + array.shape[1:])
    out[: len(array)] = array
    out[len(array):] = array[0] if fill is None else fill
    return out


def _padded_size(n: int) -> int:
    """Number of rows of N points padded to whole blocks."""
    return -(-n // _BLOCK) * _BLOCK


class _Kernel:
    """The residual function prepared for one fit's N points (padded to whole blocks).

    x, p (P, 2) and l (P, 3) are the padded points and whitenings: padding rows repeat
    the first point with zero whitening, so their residuals and derivatives are exactly
    zero and every sum over the padded arrays is a sum over the points. The Gold
    Standard's kernel (`floor`: the measured floor points (P, 2) and their whitenings
    (P, 3), any invertible one in the padding) gives its per-point pieces.
    """

    def __init__(self, x: np.ndarray, p: np.ndarray, l: np.ndarray, n: int, floor: tuple = ()):
        self.n, self.padded = n, len(x)
        self.kind = "gold" if floor else "reduced"
        self.function = _mapped_function(self.kind, True, self.padded // _BLOCK)
        self.x, self.p, self.l, self.floor = x, p, l, floor

    def masked(self, mask: np.ndarray) -> _Kernel:
        """The same kernel with the points outside `mask` (N,) given zero weight."""
        other = object.__new__(_Kernel)
        other.__dict__.update(self.__dict__)
        other.l = self.l.copy()
        other.l[: self.n][~mask] = 0.0
        return other

    def __call__(self, theta: np.ndarray, x: np.ndarray | None = None):
        """[J r] (P, 2, 9) at `theta`, for points `x` (P, 2) if given; the Gold Standard's
        also [E^T c], [W^T g_x] (P, 2, 9) and z (P,) (:func:`_point_function`)."""
        P = self.padded
        outputs = [np.empty((P, 2, 9))]
        if self.floor:
            outputs += [np.empty((P, 2, 9)), np.empty((P, 2, 9)), np.empty(P)]
        x = self.x if x is None else np.ascontiguousarray(x)
        _run(self.function, (np.ascontiguousarray(theta), x, self.p, self.l, *self.floor), outputs)
        return outputs


def _evaluate(theta: np.ndarray, x: np.ndarray, p: np.ndarray, l: np.ndarray, with_x: bool = True):
    """Residuals and derivatives of any number of points, in chunks.

    theta is (8,) (shared) or (N, 8) (one vector per point); x, p are (N, 2), l (N, 3).
    Returns r (N, 2), J (N, 2, 8) and, with `with_x`, A (N, 2, 2).
    """
    n = len(x)
    shared = theta.ndim == 1
    Jr = np.empty((n, 2, 9))
    A = np.empty((n, 2, 2)) if with_x else None
    for start in range(0, n, _CHUNK):
        stop = min(start + _CHUNK, n)
        blocks = -(-(stop - start) // _BLOCK)
        padded = blocks * _BLOCK
        parts = [_pad(x[start:stop], padded), _pad(p[start:stop], padded),
                 _pad(np.asarray(l[start:stop]), padded, 0.0)]
        head = np.ascontiguousarray(theta, dtype=float) if shared else _pad(theta[start:stop], padded)
        outputs = [np.empty((padded, 2, 9))]
        if with_x:
            outputs.append(np.empty((padded, 2, 2)))
        _run(_mapped_function("with_x" if with_x else "reduced", shared, blocks), [head, *parts], outputs)
        Jr[start:stop] = outputs[0][: stop - start]
        if with_x:
            A[start:stop] = outputs[1][: stop - start]
    r, J = Jr[..., 8], Jr[..., :8]
    return (r, J, A) if with_x else (r, J)


# -- small numpy helpers -------------------------------------------------------------


def _whiten(points: np.ndarray, spread, padded: int) -> tuple[np.ndarray, np.ndarray]:
    """Affine whitening of N points (N, 2): T (3, 3) and the points after it, padded to
    `padded` rows with copies of the first (the layout the casadi kernel reads).

    `spread` is (centroid, scatter (s00, s01, s11), the centred points (2, N) or None),
    as the validation of the correspondences computed it. W is the inverse Cholesky
    factor of the points' covariance (W C W^T = I): the conditioning of
    :func:`floorcal.exact.normalize_points` (which differs from it by a rotation) in
    closed form, at a fraction of its cost. Centring first keeps the digits that
    W @ x - W @ centroid would cancel.
    """
    (cx, cy), (s00, s01, s11), centred = spread
    n = len(points)
    l00 = 1.0 / math.sqrt(s00 / n)
    l11 = 1.0 / math.sqrt((s11 - s01 * s01 / s00) / n)
    l10 = -s01 / s00 * l11
    T = np.array([[l00, 0.0, -l00 * cx], [l10, l11, -l10 * cx - l11 * cy], [0.0, 0.0, 1.0]])
    whitened = np.empty((padded, 2))
    centred = points - np.array([cx, cy]) if centred is None else centred.T
    np.matmul(centred, T[:2, :2].T, out=whitened[:n])
    whitened[n:] = whitened[0]
    return T, whitened


def _affine_inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of an affine 3x3 matrix (last row 0, 0, 1), closed form."""
    (a, b, c), (d, e, f) = T[:2].tolist()
    det = a * e - b * d
    ia, ib, id_, ie = e / det, -b / det, -d / det, a / det
    return np.array([[ia, ib, -ia * c - ib * f], [id_, ie, -id_ * c - ie * f], [0.0, 0.0, 1.0]])


def _whitening(cov: np.ndarray) -> np.ndarray:
    """(N, 3) lower-triangular L = (l00, l10, l11) with L cov L^T = I, for (N, 2, 2) cov."""
    c00 = np.sqrt(cov[:, 0, 0])
    c10 = cov[:, 1, 0] / c00
    c11 = np.sqrt(cov[:, 1, 1] - c10**2)
    return np.column_stack([1.0 / c00, -c10 / (c00 * c11), 1.0 / c11])


def _whitening_row(s00: float, s01: float, s11: float) -> tuple[float, float, float]:
    """:func:`_whitening` of one 2x2 covariance [[s00, s01], [s01, s11]], in floats."""
    c00 = math.sqrt(s00)
    c10 = s01 / c00
    c11 = math.sqrt(s11 - c10 * c10)
    return 1.0 / c00, -c10 / (c00 * c11), 1.0 / c11


def _inverse_2x2(M: np.ndarray) -> np.ndarray:
    """Inverses of (..., 2, 2) matrices, closed form."""
    det = M[..., 0, 0] * M[..., 1, 1] - M[..., 0, 1] * M[..., 1, 0]
    inverse = np.empty_like(M)
    inverse[..., 0, 0] = M[..., 1, 1] / det
    inverse[..., 1, 1] = M[..., 0, 0] / det
    inverse[..., 0, 1] = -M[..., 0, 1] / det
    inverse[..., 1, 0] = -M[..., 1, 0] / det
    return inverse


def _propagate(problem: _Problem, information: np.ndarray, factor: float, theta: np.ndarray,
               inverse: bool = False):
    """The covariances of a fit from its information (:func:`_propagation_function`).

    Returns cov_n (8, 8), the paper's parameters (8,), their covariance (8, 8), h22, the
    condition bound of `information` (compare with _MAX_CONDITION) and theta_n (8,)."""
    out = _call(_propagation_function(inverse), information, float(factor), theta, problem.T_image,
                problem.T_floor).copy()
    return (out[:64].reshape(8, 8), out[64:72], out[72:136].reshape(8, 8), float(out[136]), float(out[137]),
            out[138:])


def _rho(loss: str, z: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """The loss of squared normalized residuals z, and its derivative (the IRLS weight;
    None for the linear loss, whose weight is 1)."""
    if loss == "linear":
        return z, None
    if loss == "huber":
        root = np.sqrt(z)
        big = root > HUBER_K
        return (np.where(big, 2.0 * HUBER_K * root - HUBER_K**2, z),
                np.where(big, HUBER_K / np.where(big, root, 1.0), 1.0))
    c2 = CAUCHY_C**2
    return c2 * np.log1p(z / c2), 1.0 / (1.0 + z / c2)


def _truncated_chi2_mean(t: float) -> float:
    """E[z | z <= t] / E[z] for z ~ chi-square with 2 degrees of freedom."""
    tail = math.exp(-t / 2)
    return (1.0 - tail * (1.0 + t / 2)) / (1.0 - tail)


def _dlt_system(x: np.ndarray, p: np.ndarray) -> np.ndarray:
    """M^T M of the DLT equations M h = 0 (h the 3x3 matrix, row by row)."""
    # The rows are (u, 0, -p u) and (0, u, -q u) with u = (x, y, 1), so M^T M is made of
    # the sums S_k = sum w_k u u^T for the weights w = 1, p, q, p^2 + q^2 (3x3 blocks
    # [[S_0, 0, -S_1], [0, S_0, -S_2], [-S_1, -S_2, S_3]]). They are one product of
    # the rows w_k u_i (12, N) with u (N, 3); rows of N numbers keep numpy's loops long.
    n = len(x)
    u = np.empty((3, n))
    u[:2], u[2] = x.T, 1.0
    w = np.empty((4, n))
    w[0], w[1:3] = 1.0, p.T
    np.add(w[1] * w[1], w[2] * w[2], out=w[3])
    S = (w[:, None, :] * u).reshape(12, n) @ u.T
    return S.ravel()[_DLT_FROM_SUMS] * _DLT_SIGNS


def _dlt_from_sums():
    """Index table into the 36 entries of the sums S (4 x 3x3, :func:`_dlt_system`) that
    assembles M^T M (9x9), and the signs (0 where M^T M is 0)."""
    index, sign = np.zeros((9, 9), dtype=int), np.zeros((9, 9))
    a, b = np.indices((3, 3))
    for (i, j), (k, s) in {(0, 0): (0, 1), (1, 1): (0, 1), (0, 2): (1, -1), (2, 0): (1, -1),
                           (1, 2): (2, -1), (2, 1): (2, -1), (2, 2): (3, 1)}.items():
        index[3 * i + a, 3 * j + b] = 9 * k + 3 * a + b
        sign[3 * i + a, 3 * j + b] = s
    return index, sign


_DLT_FROM_SUMS, _DLT_SIGNS = _dlt_from_sums()


_UNDETERMINED = (
    "the points do not determine the map (a family of maps fits them, e.g. all but one "
    "on a line): use points spread over an area, four of them with no three on a line"
)
_ALL_IN_FRONT = (
    "no map sees all the points in front of the camera: check the pairing of floor "
    "points and pixels, or use a robust loss"
)
# A normalized map with a parameter this large (h22 below 1e-8 of the matrix) sends the
# points' centroid to infinity: the horizon crosses the points.
_MAX_PARAMETER = 1e8


def _dlt(x: np.ndarray, p: np.ndarray) -> np.ndarray:
    """The normalized DLT: parameters (8,) of the algebraic least-squares map x -> p."""
    values, vectors, _ = _lapack().dsyevd(_dlt_system(x, p))
    values = values.tolist()
    if values[1] <= _DLT_GAP_TOL * values[-1]:
        raise DegenerateGeometryError(_UNDETERMINED)
    h = vectors[:, 0]
    entries = h.tolist()
    if abs(entries[8]) * _MAX_PARAMETER <= max(map(abs, entries)):
        raise DegenerateGeometryError(_ALL_IN_FRONT)
    return h[:8] / entries[8]


def _invert(theta: np.ndarray):
    """Parameters of the inverse map (both normalized so H[2, 2] = 1), with the Jacobian,
    and H[2, 2] of the inverse matrix before the normalization (:func:`_inverse_function`)."""
    out = _call(_inverse_function(), theta)
    out = out.copy()  # the buffer is the next call's
    return out[:8], out[8:72].reshape(8, 8), float(out[72])


@lru_cache(maxsize=None)
def _inverse_function():
    """casadi function: normalized parameters theta (8) -> one vector: those of the inverse
    map (8), their derivative d inverse / d theta (8x8, row by row) and H[2, 2] of the
    inverse matrix before the normalization (:func:`_sx_inverse`). One evaluation
    replaces ~15 small numpy calls."""
    import casadi as ca

    theta = ca.SX.sym("theta", 8)
    inverse, h22 = _sx_inverse(theta)
    return ca.Function("inverse", [theta], [ca.vertcat(inverse, ca.vec(ca.jacobian(inverse, theta).T), h22)])


def _sx_inverse(theta):
    """SX: the normalized parameters (8) of the inverse map of normalized parameters theta
    (8), and H[2, 2] of the inverse matrix H = G^-1 before the normalization (G = [theta,
    1] as 3x3). H is the adjugate over the determinant: the fit's matrices are
    normalized, so the adjugate loses no digits."""
    import casadi as ca

    (a, b, c), (d, e, f), (g, h) = (theta[0], theta[1], theta[2]), (theta[3], theta[4], theta[5]), (theta[6], theta[7])
    A, B, C = e - f * h, f * g - d, d * h - e * g
    det = a * A + b * B + c * C
    H = ca.vertcat(A, c * h - b, b * f - c * e, B, a - c * g, c * d - a * f,
                   C, b * g - a * h, a * e - b * d) / det  # row by row
    return H[:8] / H[8], H[8]


def _inverse_h22(theta: np.ndarray) -> float:
    """H[2, 2] of the inverse matrix of normalized parameters theta (:func:`_sx_inverse`),
    in floats."""
    a, b, c, d, e, f, g, h = theta.tolist()
    return (a * e - b * d) / (a * (e - f * h) + b * (f * g - d) + c * (d * h - e * g))


def _batch_apply(theta: np.ndarray, points: np.ndarray):
    """Maps (K, 8) applied to points (N, 2): images (K, N, 2) and depths (K, N)."""
    x, y = points[:, 0], points[:, 1]
    depth = theta[:, 6, None] * x + theta[:, 7, None] * y + 1.0
    with np.errstate(divide="ignore", invalid="ignore"):
        p = (theta[:, 0, None] * x + theta[:, 1, None] * y + theta[:, 2, None]) / depth
        q = (theta[:, 3, None] * x + theta[:, 4, None] * y + theta[:, 5, None]) / depth
    return np.stack([p, q], axis=-1), depth


def _batch_invert(theta: np.ndarray) -> np.ndarray:
    """Parameters (K, 8) of the inverse maps of (K, 8); NaN where singular."""
    G = np.concatenate([theta, np.ones((len(theta), 1))], axis=1).reshape(-1, 3, 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        det = np.linalg.det(G)
        good = np.isfinite(det) & (det != 0)
        H = np.full_like(G, np.nan)
        H[good] = np.linalg.inv(G[good])
        return (H.reshape(-1, 9) / H[:, 2, 2, None])[:, :8]


# -- the problem in normalized coordinates -----------------------------------------


class _Problem:
    """A fit's data in normalized coordinates, with the whitening of its noise.

    The solved map goes from `src` to `dst`: floor to image for pixel noise and for both
    noises (the Gold Standard, whose unknown true floor points live in the floor plane),
    image to floor for floor noise alone. ``forward`` says which.
    """

    def __init__(self, corr: Correspondences):
        n = self.n = corr.n
        padded = _padded_size(n)
        self.T_floor, xy = _whiten(corr.floor_xy, corr._spread[0], padded)
        self.T_image, pq = _whiten(corr.image_pq, corr._spread[1], padded)
        self.xy_padded, self.pq_padded = xy, pq
        self.xy, self.pq = xy[:n], pq[:n]
        # The stated noise (pixel noise of an unknown scale if none is stated).
        self.noise_px, self.noise_floor = corr.cov_px, corr.cov_floor
        if corr.cov_px is None and corr.cov_floor is None:
            self.noise_px = _broadcast_2x2(_EYE2, n)
        if self.noise_floor is None:
            self.model, self.forward = "pixel", True
        elif self.noise_px is None:
            self.model, self.forward = "floor", False
        else:
            self.model, self.forward = "both", True

    @cached_property
    def cov_px(self) -> np.ndarray | None:
        """Pixel noise covariances (N, 2, 2) in whitened coordinates."""
        return _whitened_covariance(self.noise_px, self.T_image)

    @cached_property
    def cov_floor(self) -> np.ndarray | None:
        """Floor noise covariances (N, 2, 2) in whitened coordinates."""
        return _whitened_covariance(self.noise_floor, self.T_floor)

    @cached_property
    def kernel(self) -> _Kernel:
        """The residual function of the solved map (made when first needed)."""
        n, padded = self.n, len(self.xy_padded)
        if not self.forward:
            l_floor = _whitening_rows(self.noise_floor, self.T_floor, padded, 0.0)
            return _Kernel(self.pq_padded, self.xy_padded, l_floor, n)
        l_px = _whitening_rows(self.noise_px, self.T_image, padded, 0.0)
        floor = (self.xy_padded, self.l_floor) if self.model == "both" else ()
        return _Kernel(self.xy_padded, self.pq_padded, l_px, n, floor)

    @cached_property
    def l_floor(self) -> np.ndarray:
        """Whitenings (P, 3) of the floor noise (Gold Standard); padding: any invertible one."""
        return _whitening_rows(self.noise_floor, self.T_floor, len(self.xy_padded), (1.0, 0.0, 1.0))

    @property
    def L_floor(self) -> np.ndarray:
        """The floor whitenings as (P, 2, 2) lower-triangular matrices (Gold Standard)."""
        L = np.zeros((len(self.l_floor), 2, 2))
        L[:, 0, 0], L[:, 1, 0], L[:, 1, 1] = self.l_floor.T
        return L

    @property
    def src(self) -> np.ndarray:
        return self.xy if self.forward else self.pq

    @property
    def dst(self) -> np.ndarray:
        return self.pq if self.forward else self.xy

    def to_forward(self, theta: np.ndarray) -> np.ndarray:
        """Normalized floor -> image parameters of the solved map's parameters."""
        return theta if self.forward else _invert(theta)[0]

    def from_forward(self, theta: np.ndarray) -> np.ndarray:
        return theta if self.forward else _invert(theta)[0]

    def score(self, H: np.ndarray) -> np.ndarray:
        """Squared normalized residuals (K, N) of K candidate floor -> image maps (K, 8).

        e = H(x) - p weighed by the pixel's covariance plus the floor noise carried into
        the image (cov_px + A cov_floor A^T, A = dH(x)/dx): exact for pixel noise, the
        first-order (Sampson) distance otherwise. Points behind the camera of a map (depth
        of the other sign than most of them) get infinity.
        """
        image, depth = _batch_apply(H, self.xy)
        e0, e1 = image[..., 0] - self.pq[:, 0], image[..., 1] - self.pq[:, 1]
        c00 = c01 = c11 = 0.0
        if self.cov_px is not None:
            c00, c01, c11 = self.cov_px[:, 0, 0], self.cov_px[:, 0, 1], self.cov_px[:, 1, 1]
        if self.cov_floor is not None:
            # A = dH(x)/dx = [[a, b], [c, d]], and C += A cov_floor A^T, elementwise.
            with np.errstate(divide="ignore", invalid="ignore"):
                a = (H[:, 0, None] - image[..., 0] * H[:, 6, None]) / depth
                b = (H[:, 1, None] - image[..., 0] * H[:, 7, None]) / depth
                c = (H[:, 3, None] - image[..., 1] * H[:, 6, None]) / depth
                d = (H[:, 4, None] - image[..., 1] * H[:, 7, None]) / depth
            f00, f01, f11 = self.cov_floor[:, 0, 0], self.cov_floor[:, 0, 1], self.cov_floor[:, 1, 1]
            c00 = c00 + a * a * f00 + 2 * a * b * f01 + b * b * f11
            c01 = c01 + a * c * f00 + (a * d + b * c) * f01 + b * d * f11
            c11 = c11 + c * c * f00 + 2 * c * d * f01 + d * d * f11
        with np.errstate(divide="ignore", invalid="ignore"):
            z = (c11 * e0 * e0 - 2 * c01 * e0 * e1 + c00 * e1 * e1) / (c00 * c11 - c01 * c01)
        sign = np.where(depth.sum(axis=1, keepdims=True) >= 0, 1.0, -1.0)
        z[~(depth * sign > 0) | ~np.isfinite(z)] = np.inf
        return z


def _whitened_covariance(cov: np.ndarray | None, T: np.ndarray) -> np.ndarray | None:
    """Noise covariances (N, 2, 2) in whitened coordinates: W cov W^T with W = T[:2, :2]
    (one 2x2 product when all the covariances are one, a zero-stride view)."""
    if cov is None:
        return None
    W = T[:2, :2]
    if cov.strides[0] == 0:
        return _broadcast_2x2(W @ cov[0] @ W.T, len(cov))
    return W @ cov @ W.T


def _whitening_rows(cov: np.ndarray, T: np.ndarray, padded: int, padding) -> np.ndarray:
    """:func:`_whitening` of noise covariances (N, 2, 2) in whitened coordinates
    (:func:`_whitened_covariance`), padded to `padded` rows with `padding` (in floats,
    once, when all the covariances are one)."""
    n = len(cov)
    l = np.empty((padded, 3))
    if cov.strides[0] == 0:
        (w00, _), (w10, w11) = T[:2, :2].tolist()  # lower triangular
        (c00, c01), (_, c11) = cov[0].tolist()
        u = w10 * c00 + w11 * c01
        l[:n] = _whitening_row(w00 * w00 * c00, w00 * u, w10 * u + w11 * (w10 * c01 + w11 * c11))
    else:
        l[:n] = _whitening(_whitened_covariance(cov, T))
    l[n:] = padding
    return l


# -- Levenberg-Marquardt ---------------------------------------------------------------


@dataclass
class _State:
    """The solver's state: parameters (the solved map's, normalized), true floor points X
    (Gold Standard, padded), z (padded, units of the noise scale), the cost, the reduced
    gradient and Gauss-Newton matrix (with the loss's weights), and per-point pieces."""

    theta: np.ndarray
    X: np.ndarray | None
    z: np.ndarray | None
    cost: float
    G: np.ndarray  # (9, 9): the Gauss-Newton matrix in G[:8, :8], the gradient in G[:8, 8]
    pieces: tuple
    iterations: int = 0
    evaluations: int = 1
    decrease: float = math.inf  # predicted by the last step computed

    @property
    def information(self) -> np.ndarray:
        return self.G[:8, :8]

    @property
    def gradient(self) -> np.ndarray:
        return self.G[:8, 8]


def _reduced_terms(kernel: _Kernel, theta, loss, scale2):
    """(z or None, cost, G (the Gauss-Newton matrix and gradient, :class:`_State`),
    pieces) of a reduced model.

    For the linear loss one product of the stacked [J r] rows gives J^T J, J^T r and the
    cost r^T r; the per-point z are left to the caller (None)."""
    (Jr,) = kernel(theta)
    M = Jr.reshape(-1, 9)
    if loss == "linear":
        G = M.T @ M
        if scale2 != 1.0:
            G = G / scale2
        return None, float(G[8, 8]), G, (Jr,)
    r = Jr[..., 8]
    z = (r[:, 0] ** 2 + r[:, 1] ** 2) / scale2
    rho, w = _rho(loss, z)
    G = (M * np.repeat(w, 2)[:, None]).T @ M
    if scale2 != 1.0:
        G = G / scale2
    return z, float(rho.sum()), G, (Jr,)


def _gold_terms(problem: _Problem, kernel: _Kernel, theta, X, loss, scale2):
    """(z, cost, G, pieces) of the Gold Standard at `theta` and true floor points X:
    its Schur complement for the eight parameters (:func:`_point_function`), summed with
    the loss's weights, as :func:`_reduced_terms` (G's row 8 is not used). Pieces:
    [J r], [E^T c], [W^T g_x] (P, 2, 9)."""
    Jr, EC, WG, z = kernel(theta, X)
    if scale2 != 1.0:
        z = z / scale2
    rho, w = _rho(loss, z)
    M, E, W = Jr.reshape(-1, 9), EC.reshape(-1, 9), WG.reshape(-1, 9)
    if w is None:
        G = M.T @ M - E.T @ W
    else:
        w2 = np.repeat(w, 2)[:, None]
        G = (M * w2).T @ M - (E * w2).T @ W
    if scale2 != 1.0:
        G = G / scale2
    return z, float(rho.sum()), G, (Jr, EC, WG)


def _solve(problem: _Problem, theta: np.ndarray, loss: str, scale2: float, relative: bool,
           kernel: _Kernel | None = None, X: np.ndarray | None = None,
           steps: int | None = None) -> _State:
    """Minimize sum_i rho(z_i) from `theta` (and, Gold Standard, true floor points X).

    Gauss-Newton steps of the weighted problem (IRLS weights rho'(z)) with Marquardt
    damping of the eight parameters; the Gold Standard's true floor points are
    eliminated from each step exactly and updated by back-substitution. Stops when the
    next step would lower the cost by less than STEP_TOL noise variances (`relative`:
    the noise variance is the current residual variance, for an unknown noise scale), or
    after `steps` accepted steps if given (a refinement that need not converge).
    """
    kernel = problem.kernel if kernel is None else kernel
    gold = problem.model == "both"
    dof = max(2 * kernel.n - 8, 1)
    if gold:
        X = problem.xy_padded.copy() if X is None else X

        def terms(theta, X):
            return _gold_terms(problem, kernel, theta, X, loss, scale2)
    else:
        def terms(theta, X):
            return _reduced_terms(kernel, theta, loss, scale2)

    state = _State(theta, X, *terms(theta, X))
    lam = _LAMBDA0
    while True:
        tolerance = STEP_TOL * (max(state.cost / dof, _TINY_SCALE2) if relative else 1.0)
        accepted = False
        while lam <= _LAMBDA_MAX:
            step, decrease, pivot = _damped_step(state.G, lam)
            if not pivot > 0:  # not positive definite to rounding: damp more
                lam *= 10.0
                continue
            state.decrease = decrease
            if not decrease > tolerance:  # also stops on NaN
                break
            trial_X = None
            if gold:  # dX = -V^-1 (g_x + W^T dtheta) = -c - E^T dtheta
                trial_X = X - state.pieces[1] @ np.concatenate((step, _ONE))
            trial_theta = theta + step
            trial = terms(trial_theta, trial_X)
            state.evaluations += 1
            if trial[1] < state.cost:
                theta, X = trial_theta, trial_X
                state = _State(theta, X, *trial, iterations=state.iterations, evaluations=state.evaluations)
                lam = max(lam / 10.0, _LAMBDA_MIN)
                accepted = True
                break
            lam *= 10.0
        state.iterations += 1
        if not accepted or (steps is not None and state.iterations >= steps):
            return _with_z(state, scale2)
        if state.iterations >= MAX_ITERATIONS:
            advice = "try loss='cauchy'" if loss == "linear" else "check the points' pairing"
            raise ConvergenceError(
                f"the fit did not converge in {MAX_ITERATIONS} iterations (cost "
                f"{state.cost:.6g}); the data may hold gross outliers: {advice}", state
            )


def _damped_step(G: np.ndarray, lam: float) -> tuple[np.ndarray, float, float]:
    """The Marquardt step at damping `lam`, its predicted decrease of the cost, and the
    smallest pivot of the damped matrix's Cholesky factorization
    (:func:`_step_function`)."""
    out = _call(_step_function(), G, lam)
    return out[:8].copy(), float(out[8]), float(out[9])


def _with_z(state: _State, scale2: float) -> _State:
    """`state` with its z, which the linear loss's terms leave to the end."""
    if state.z is None:
        r = state.pieces[0][..., 8]
        state.z = r[:, 0] ** 2 + r[:, 1] ** 2
        if scale2 != 1.0:
            state.z /= scale2
    return state


# -- robust initialization -------------------------------------------------------------


def _sample_maps(problem: _Problem, samples: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact floor -> image maps (K, 8) through 4-point samples (K, 4), and which are usable.

    A sample is unusable when three of its points are (nearly) collinear on either plane,
    or when it folds: its four floor points lie on different sides of the horizon of the
    map through them, so no camera sees them all. Orientation plays no part: the floor
    (right-handed) to image (left-handed) map always reverses it.
    """
    xy, pq = problem.xy[samples], problem.pq[samples]  # (K, 4, 2)
    usable = np.ones(len(samples), dtype=bool)
    for points in (xy, pq):
        for i, j, k in ((0, 1, 2), (0, 1, 3), (0, 2, 3), (1, 2, 3)):
            u, v = points[:, j] - points[:, i], points[:, k] - points[:, i]
            usable &= np.abs(u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]) > _MIN_SAMPLE_AREA
    K = len(samples)
    system = np.zeros((K, 8, 8))
    x, y, p, q = xy[..., 0], xy[..., 1], pq[..., 0], pq[..., 1]
    system[:, 0::2, 0], system[:, 0::2, 1], system[:, 0::2, 2] = x, y, 1.0
    system[:, 1::2, 3], system[:, 1::2, 4], system[:, 1::2, 5] = x, y, 1.0
    system[:, 0::2, 6], system[:, 0::2, 7] = -p * x, -p * y
    system[:, 1::2, 6], system[:, 1::2, 7] = -q * x, -q * y
    rhs = np.stack([p, q], axis=-1).reshape(K, 8)
    theta = np.full((K, 8), np.nan)
    good = np.flatnonzero(usable)
    if good.size:
        try:
            theta[good] = np.linalg.solve(system[good], rhs[good][..., None])[..., 0]
        except np.linalg.LinAlgError:
            for k in good:
                theta[k] = np.linalg.lstsq(system[k], rhs[k], rcond=None)[0]
    depth = theta[:, 6, None] * x + theta[:, 7, None] * y + 1.0
    usable &= np.isfinite(theta).all(axis=1)
    usable &= (depth > 0).all(axis=1) | (depth < 0).all(axis=1)
    return theta, usable


def _draw_samples(n: int, count: int, rng: np.random.Generator) -> np.ndarray:
    """`count` random samples of four different points out of n."""
    samples = rng.integers(0, n, size=(2 * count + 8, 4))
    distinct = (np.diff(np.sort(samples, axis=1), axis=1) > 0).all(axis=1)
    return samples[distinct][:count]


def _lmeds_scale2(z: np.ndarray, n: int) -> float:
    """Noise scale^2 from the median squared residual (chi-square 2 dof: median ln 4),
    with Rousseeuw's small-sample factor."""
    finite = z[np.isfinite(z)]
    if finite.size == 0:
        return _TINY_SCALE2
    return max(float(np.median(finite)) / math.log(4.0) * (1.0 + 5.0 / max(n - 4, 1)) ** 2,
               _TINY_SCALE2)


def _ransac(problem: _Problem, scale2: float | None, rng: np.random.Generator):
    """Robust start: RANSAC over exact 4-point maps, then local optimization (LO).

    Scores are MSAC (sum of min(z, bound)) when the noise scale is known, else the
    median of z (least median of squares, valid below 50% outliers), which also gives
    the scale. Sampling stops once an outlier-free sample has been drawn with
    RANSAC_CONFIDENCE given the best consensus so far; small sets are enumerated. The
    best map is refined by least squares on its inliers until they settle.

    Returns the solved map's normalized parameters, and the noise scale^2 (given or
    estimated).
    """
    n = problem.n
    exhaustive = math.comb(n, 4) <= _RANSAC_MAX_SAMPLES // 4
    every = np.array(list(itertools.combinations(range(n), 4))) if exhaustive else None
    best_score, best = np.inf, None
    drawn, needed = 0, (len(every) if exhaustive else _RANSAC_MIN_SAMPLES)
    while drawn < needed:
        samples = every[drawn: drawn + 4 * _RANSAC_BATCH] if exhaustive else _draw_samples(n, _RANSAC_BATCH, rng)
        drawn += len(samples)
        H, usable = _sample_maps(problem, samples)
        if not usable.any():
            continue
        H = H[usable]
        z = problem.score(H)
        if scale2 is None:
            h = (n + 5) // 2  # Rousseeuw's h for least median of squares
            scores = np.partition(z, h - 1, axis=1)[:, h - 1]
        else:
            scores = np.minimum(z / scale2, _RANSAC_CHI2).sum(axis=1)
        k = int(np.argmin(scores))
        if scores[k] < best_score:
            best_score, best = scores[k], (H[k], z[k])
            if not exhaustive:
                bound = _RANSAC_CHI2 * (scale2 if scale2 is not None else _lmeds_scale2(z[k], n))
                clean = (np.count_nonzero(z[k] <= bound) / n) ** 4
                trials = math.log(1 - RANSAC_CONFIDENCE) / math.log1p(-min(max(clean, 1e-12), 1 - 1e-12))
                needed = min(_RANSAC_MAX_SAMPLES, max(_RANSAC_MIN_SAMPLES, math.ceil(trials)))
    if best is None:
        raise DegenerateGeometryError(
            "no four of the points (with no three on a line) give a map that sees them "
            "all: the points do not determine the map"
        )
    H, z = best
    estimated = scale2 is None
    s2 = _lmeds_scale2(z, n) if estimated else scale2
    theta = problem.from_forward(H)
    inliers = z <= _RANSAC_CHI2 * s2
    for _ in range(_LO_ROUNDS):
        if inliers.sum() < 5:
            break
        state = _solve(problem, theta, "linear", s2, False, kernel=problem.kernel.masked(inliers),
                       steps=_LO_STEPS)
        theta = state.theta
        z = problem.score(problem.to_forward(theta)[None])[0]
        if estimated:
            within = z <= _RANSAC_CHI2 * s2
            dof = 2 * within.sum() - 8
            if dof > 0:
                s2 = max(float(z[within].sum()) / dof / _truncated_chi2_mean(_RANSAC_CHI2), _TINY_SCALE2)
        new = z <= _RANSAC_CHI2 * s2
        if (new == inliers).all():
            break
        inliers = new
    return theta, s2


# -- results -------------------------------------------------------------------------


def error_ellipse(covariance, level: float = 0.95):
    """Axes and orientation of the error ellipses of 2x2 covariances.

    Parameters
    ----------
    covariance : (..., 2, 2) array_like, floor units^2
    level : float
        Probability that the ellipse holds a Gaussian error.

    Returns
    -------
    semi_major, semi_minor : (...) ndarray, floor units
        ``sqrt(chi2_2(level) * eigenvalue)``; a circle of radius ``semi_major`` holds the
        ellipse, hence the error with probability at least `level`.
    angle : (...) ndarray, radians
        Direction of the major axis, from the floor's x axis towards y.

    Examples
    --------
    >>> major, minor, angle = error_ellipse([[4.0, 0.0], [0.0, 1.0]])
    >>> round(float(major), 3), round(float(minor), 3), float(angle)
    (4.895, 2.448, 0.0)
    """
    if not 0 < level < 1:
        raise InputError(f"level must be a probability in (0, 1), got {level!r}")
    C = np.asarray(covariance, dtype=float)
    if C.shape[-2:] != (2, 2):
        raise InputError(f"covariance must have shape (..., 2, 2), got {C.shape}")
    a, b, c = C[..., 0, 0], 0.5 * (C[..., 0, 1] + C[..., 1, 0]), C[..., 1, 1]
    mean, half = 0.5 * (a + c), np.hypot(0.5 * (a - c), b)
    k = _chi2_2dof(level)
    return (np.sqrt(k * (mean + half)), np.sqrt(k * np.maximum(mean - half, 0.0)),
            0.5 * np.arctan2(2 * b, a - c))


@dataclass(frozen=True, eq=False)
class UncertaintyField:
    """The floor-coordinate uncertainty of a calibration at every pixel of a frame.

    Attributes
    ----------
    frame : (P, Q)
        Frame width and height, pixels.
    step : float
        Grid spacing, pixels.
    grid : (nq, np, 2) ndarray, pixels
        :func:`floorcal.fields.frame_grid` of the frame.
    covariance : (nq, np, 2, 2) ndarray, floor units^2
        Covariance of the floor point seen at each pixel.
    std_x, std_y : (nq, np) ndarray, floor units
        Standard deviations of x and y.
    radius95 : (nq, np) ndarray, floor units
        Semi-major axis of the 95% error ellipse: the true floor point lies within this
        distance with probability at least 95%.

    All are NaN where a pixel sees no floor.
    """

    frame: tuple[float, float]
    step: float
    grid: np.ndarray
    covariance: np.ndarray
    std_x: np.ndarray
    std_y: np.ndarray
    radius95: np.ndarray

    def __post_init__(self):
        for name in ("grid", "covariance", "std_x", "std_y", "radius95"):
            getattr(self, name).flags.writeable = False

    @classmethod
    def of(cls, floor_covariance, frame, step: float = 1.0) -> "UncertaintyField":
        """The field of `floor_covariance` (pixels (..., 2) -> (..., 2, 2) floor
        units^2) over a frame (P, Q), every `step` pixels."""
        grid = frame_grid(frame, step)
        covariance = floor_covariance(grid)
        radius, _, _ = error_ellipse(covariance, 0.95)
        return cls((float(frame[0]), float(frame[1])), float(step), grid, covariance,
                   np.sqrt(covariance[..., 0, 0]), np.sqrt(covariance[..., 1, 1]), radius)


class _PropagatesCovariance:
    """Propagation of the parameters' covariance to the floor points seen at pixels.

    Uses ``map``, ``_theta_n`` and ``_cov_n`` (normalized floor -> image parameters and
    their covariance), ``_T_floor`` and ``_T_image``.
    """

    def floor_covariance(self, image_pq) -> np.ndarray:
        """Covariance of the floor point seen at each pixel, from the map's uncertainty.

        The pixels are taken as exact: this is the calibration's share of the error of a
        floor point found from a pixel.

        Parameters
        ----------
        image_pq : (..., 2) array_like, pixels

        Returns
        -------
        (..., 2, 2) ndarray, floor units^2
            NaN for pixels that see no floor point.

        Notes
        -----
        The floor point x(theta, p) solves f(theta, x) = p, so its derivative is
        G = -A^-1 J with A = df/dx and J = df/dtheta (implicit function theorem), and its
        covariance G Cov G^T. It is computed in the fit's normalized coordinates, where
        Cov is well conditioned, and carried back to floor units.
        """
        pq = _as_coordinates(image_pq, "image_pq")
        shape = pq.shape[:-1]
        flat = pq.reshape(-1, 2)
        seen = self.map.sees_floor(flat) & np.isfinite(flat).all(axis=1)
        result = np.full((len(flat), 2, 2), np.nan)
        if seen.any():
            pq_n = flat[seen] @ self._T_image[:2, :2].T + self._T_image[:2, 2]
            G_n = _invert(self._theta_n)[0]
            xy_n, _ = _batch_apply(G_n[None], pq_n)
            identity = np.broadcast_to([1.0, 0.0, 1.0], (len(pq_n), 3))
            _, J, A = _evaluate(self._theta_n, xy_n[0], pq_n, identity)
            G = -_inverse_2x2(A) @ J
            C_n = G @ self._cov_n @ np.swapaxes(G, -1, -2)
            W_inv = np.linalg.inv(self._T_floor[:2, :2])
            result[seen] = W_inv @ C_n @ W_inv.T
        return result.reshape(shape + (2, 2))

    def uncertainty_field(self, frame, step: float = 1.0) -> UncertaintyField:
        """Standard deviations and the 95% error radius of the floor point at every pixel.

        Parameters
        ----------
        frame : (P, Q)
            Frame width and height, pixels.
        step : float
            Grid spacing, pixels.
        """
        return UncertaintyField.of(self.floor_covariance, frame, step)


@dataclass(frozen=True, eq=False)
class Convergence:
    """How the solver ended.

    Attributes
    ----------
    iterations : int
        Gauss-Newton steps computed (linearizations).
    evaluations : int
        Evaluations of the residuals and their derivatives.
    cost : float
        The final cost: the sum over the points of the loss of their squared normalized
        residuals, in units of the noise scale (about 2N - 8 for a correct model and
        the linear loss).
    gradient_norm : float
        Norm of the cost's gradient with respect to the solver's normalized parameters
        (dimensionless), at the end.
    predicted_decrease : float
        How much one more Gauss-Newton step would lower the cost (in noise variances):
        below STEP_TOL at convergence, i.e. the estimate is within about
        sqrt(STEP_TOL) = 1% of a standard deviation of the minimum.
    robust_init : bool
        Whether the start came from the robust initialization (RANSAC) rather than the
        normalized DLT.
    """

    iterations: int
    evaluations: int
    cost: float
    gradient_norm: float
    predicted_decrease: float
    robust_init: bool


@dataclass(frozen=True, eq=False)
class FitResult(_PropagatesCovariance):
    """The least-squares map, its covariance, and everything that produced them.

    Attributes
    ----------
    map : ProjectiveMap
        The fitted floor -> image map.
    covariance : (8, 8) ndarray
        Covariance of the parameters, order a1, b1, c1, a2, b2, c2, a, b (units: the
        products of the parameters' units, :func:`floorcal.report.parameter_units`). NaN
        when the noise scale had to be estimated and no pair is redundant (N = 4).
    chi2 : (N,) ndarray
        Each point's squared normalized residual (the argument of the loss), in units of
        the noise scale: chi-square with 2 degrees of freedom for an inlier.
    inliers : (N,) bool ndarray
        ``chi2 <= OUTLIER_CHI2`` (the 99.9% quantile) and the point in front of the
        camera.
    correspondences : Correspondences
        The inputs: the points and their noise covariances.
    model : {"pixel", "floor", "both"}
        Where the noise is: pixels, floor points, or both (errors in variables).
    loss : {"linear", "huber", "cauchy"}
    noise_scale : float
        Factor on the stated noise's standard deviations (1 when it was given and
        trusted); with no noise stated, the estimated pixel noise, px.
    scale_estimated : bool
        Whether `noise_scale` was estimated from the residuals.
    convergence : Convergence
    covariance_method : {"model", "sandwich"}
        How `covariance` was made (:func:`fit_points`' `covariance`).

    The residuals, the fitted points and ``std`` are computed when first asked for.
    """

    map: ProjectiveMap
    covariance: np.ndarray
    chi2: np.ndarray
    inliers: np.ndarray
    correspondences: Correspondences
    model: str
    loss: str
    noise_scale: float
    scale_estimated: bool
    convergence: Convergence
    _theta_n: np.ndarray = field(repr=False)
    _cov_n: np.ndarray = field(repr=False)
    _T_floor: np.ndarray = field(repr=False)
    _T_image: np.ndarray = field(repr=False)
    _front_n: float = field(repr=False)
    _X_n: np.ndarray | None = field(repr=False)
    covariance_method: str = "model"

    def __post_init__(self):
        for name in ("covariance", "chi2", "inliers", "_theta_n", "_cov_n", "_T_floor", "_T_image"):
            getattr(self, name).setflags(write=False)

    @staticmethod
    def _frozen(array: np.ndarray) -> np.ndarray:
        array.flags.writeable = False
        return array

    @cached_property
    def std(self) -> np.ndarray:
        """Standard deviations of the eight parameters, (8,), order a1, b1, ..., a, b."""
        return self._frozen(np.sqrt(np.diag(self.covariance)))

    @cached_property
    def residuals_px(self) -> np.ndarray:
        """(N, 2) px: ``map.to_image(floor_xy) - image_pq``, where each measured floor
        point lands in the image relative to its pixel."""
        return self._frozen(self.map.to_image(self.correspondences.floor_xy) - self.correspondences.image_pq)

    @cached_property
    def residuals_floor(self) -> np.ndarray:
        """(N, 2) floor units: ``map.to_floor(image_pq) - floor_xy``."""
        return self._frozen(self.map.to_floor(self.correspondences.image_pq) - self.correspondences.floor_xy)

    @cached_property
    def floor_xy_fit(self) -> np.ndarray:
        """(N, 2) floor units: the fit's estimate of the true floor points (the measured
        ones for pixel noise, those seen at the pixels for floor noise, the Gold
        Standard's estimates for both)."""
        corr = self.correspondences
        if self.model == "pixel":
            return corr.floor_xy
        if self.model == "floor":
            return self.map.to_floor(corr.image_pq)
        W_inv = np.linalg.inv(self._T_floor[:2, :2])
        return self._frozen((self._X_n - self._T_floor[:2, 2]) @ W_inv.T)

    @cached_property
    def image_pq_fit(self) -> np.ndarray:
        """(N, 2) px: the images of ``floor_xy_fit``, the fit's estimate of the true pixels."""
        if self.model == "floor":
            return self.correspondences.image_pq
        return self._frozen(self.map.to_image(self.floor_xy_fit))

    @property
    def n_inliers(self) -> int:
        """Number of inliers."""
        return int(np.count_nonzero(self.inliers))

    @property
    def rms_residual_px(self) -> float:
        """Root mean square length of ``residuals_px`` over the inliers, px."""
        r = self.residuals_px[self.inliers]
        return float(np.sqrt(np.mean(np.sum(r**2, axis=1)))) if len(r) else math.nan

    # -- for samplers: the cost and likelihood at other parameters ----------------------

    def cost(self, parameters, *, nuisance: str = "profile") -> np.ndarray:
        """The fit's cost at a batch of other parameter vectors.

        Parameters
        ----------
        parameters : (..., 8) array_like
            a1, b1, c1, a2, b2, c2, a, b.
        nuisance : {"profile", "marginal"}
            With noise on both planes: the true floor points are profiled out (minimized
            over: the cost the fit minimizes) or integrated out under their Gaussian
            prior, which adds ``sum_i log(det V_i / det V_i0)`` (V_i the 2x2 curvature of
            point i's cost in its true floor point, V_i0 that of its prior alone; the
            Laplace approximation, exact for a map linear near the point). Ignored
            otherwise.

        Returns
        -------
        (...) ndarray
            ``sum_i rho(z_i)`` with the fit's loss and noise scale; +inf where an inlier
            lies behind the camera of the map. Its minimum is at ``map``; ``-0.5 *
            cost`` is the log-likelihood up to a constant (:meth:`log_likelihood`).
        """
        if nuisance not in ("profile", "marginal"):
            raise InputError(f"nuisance must be 'profile' or 'marginal', got {nuisance!r}")
        theta = np.asarray(parameters, dtype=float)
        if theta.shape[-1:] != (8,):
            raise InputError(f"parameters must have shape (..., 8), got {theta.shape}")
        shape = theta.shape[:-1]
        flat = theta.reshape(-1, 8)
        problem = _Problem(self.correspondences)
        H = _to_normalized(flat, self._T_image, self._T_floor)
        k, n = len(H), problem.n
        scale2 = self.noise_scale**2
        if problem.model == "floor":
            solved, src, dst = _batch_invert(H), problem.pq, problem.xy
        else:
            solved, src, dst = H, problem.xy, problem.pq
        finite = np.isfinite(solved).all(axis=1)
        solved = np.where(finite[:, None], solved, 0.0)
        per_point = np.repeat(solved, n, axis=0)
        l = problem.kernel.l[:n]
        if problem.model == "both":
            s, floor_points, logdet = _profile_floor_points(per_point, problem, k)
        else:
            r, _ = _evaluate(per_point, np.tile(src, (k, 1)), np.tile(dst, (k, 1)), np.tile(l, (k, 1)), False)
            s, logdet = r[:, 0] ** 2 + r[:, 1] ** 2, 0.0
            floor_points = np.tile(problem.xy, (k, 1)) if problem.model == "pixel" else None
        total, _ = _rho(self.loss, s / scale2)
        if nuisance == "marginal":
            total = total + logdet
        if floor_points is None:  # floor model: the floor points seen at the pixels
            floor_points = _batch_apply(solved, problem.pq)[0].reshape(-1, 2)
        depth = np.repeat(H[:, 6], n) * floor_points[:, 0] + np.repeat(H[:, 7], n) * floor_points[:, 1] + 1.0
        behind = ~(self._front_n * depth > 0) & np.tile(self.inliers, k)
        result = np.where(behind, np.inf, total).reshape(k, n).sum(axis=1)
        result[~finite] = np.inf
        return result.reshape(shape)

    def log_likelihood(self, parameters, *, nuisance: str = "profile") -> np.ndarray:
        """``-0.5 * cost(parameters)``: the log-likelihood, up to an additive constant.

        For the linear loss it is the Gaussian log-likelihood of the stated noise model
        (with the noise scale fixed at ``noise_scale``); for the robust losses the
        matching pseudo-likelihood. See :meth:`cost`.
        """
        return -0.5 * self.cost(parameters, nuisance=nuisance)


def _to_normalized(parameters: np.ndarray, T_image: np.ndarray, T_floor: np.ndarray) -> np.ndarray:
    """Paper parameters (K, 8) -> normalized floor -> image parameters (K, 8)."""
    H = np.concatenate([parameters, np.ones((len(parameters), 1))], axis=1).reshape(-1, 3, 3)
    H_n = T_image @ H @ _affine_inverse(T_floor)
    with np.errstate(divide="ignore", invalid="ignore"):
        return (H_n.reshape(-1, 9) / H_n[:, 2, 2, None])[:, :8]


def _profile_floor_points(theta: np.ndarray, problem: _Problem, k: int, iterations: int = 30):
    """The Gold Standard's inner problem for fixed maps: the true floor points.

    Minimizes |L_p (f(theta, X) - p)|^2 + |L_f (X - x)|^2 over each X by Gauss-Newton
    from the measured point (2x2 steps); the floor prior makes each problem convex near
    its minimum, and a few steps reach rounding level.

    Returns each point's minimum, the points, and log(det V / det L_f^T L_f).
    """
    n = problem.n
    xy, pq = np.tile(problem.xy, (k, 1)), np.tile(problem.pq, (k, 1))
    l_px = np.tile(problem.kernel.l[:n], (k, 1))
    L = np.tile(problem.L_floor[:n], (k, 1, 1))
    LtL = np.swapaxes(L, -1, -2) @ L
    X = xy.copy()
    for _ in range(iterations + 1):
        r, _, A = _evaluate(theta, X, pq, l_px)
        r_f = (L @ (X - xy)[..., None])[..., 0]
        V = np.swapaxes(A, -1, -2) @ A + LtL
        g = (np.swapaxes(A, -1, -2) @ r[..., None] + np.swapaxes(L, -1, -2) @ r_f[..., None])[..., 0]
        with np.errstate(invalid="ignore", divide="ignore"):
            step = -(_inverse_2x2(V) @ g[..., None])[..., 0]
        decrease = -np.einsum("ni,ni->n", step, g)
        if not (decrease > 1e-24).any():
            break
        X = X + np.where(np.isfinite(step), step, 0.0)
    s = r[:, 0] ** 2 + r[:, 1] ** 2 + r_f[:, 0] ** 2 + r_f[:, 1] ** 2
    return s, X, np.log(np.linalg.det(V) / np.linalg.det(LtL))


# -- the fit ---------------------------------------------------------------------------


def fit_points(floor_xy, image_pq, *, sigma_px=None, sigma_floor=None, loss: str = "linear",
               estimate_scale: bool | None = None, covariance: str = "model", rng=0) -> FitResult:
    """Fit the map to N >= 4 pairs of floor points and pixels, with its covariance.

    Parameters
    ----------
    floor_xy : (N, 2) array_like, floor units
        Floor points (x forward, y to the left), e.g. grid corners.
    image_pq : (N, 2) array_like, pixels
        The pixels that see them (p right, q down).
    sigma_px : float, (N,), (2, 2) or (N, 2, 2) array_like, optional
        Pixel noise: a standard deviation per coordinate (px), for all points or per
        point, or 2x2 covariances (px^2, e.g. from a corner detector).
    sigma_floor : same forms, optional
        Floor noise (floor units, or floor units^2 for covariances), e.g. tape
        measurements. 0 means exact, as does None.
    loss : {"linear", "huber", "cauchy"}
        "linear" is least squares. "huber" and "cauchy" are robust: they act on each
        point's squared normalized residual z (in units of the noise scale) with the
        constants HUBER_K = 1.50 and CAUCHY_C = 2.55 (95% efficiency on Gaussian data),
        and start from a robust initialization (RANSAC with local optimization; with
        30% gross outliers it found the right map in every benchmark trial). Prefer
        "cauchy" for gross outliers: its influence falls off, Huber's only stops growing,
        so Huber suits heavy-tailed noise rather than wrong matches.
    estimate_scale : bool, optional
        Multiply the stated noise by a factor estimated from the residuals. Default:
        only when no noise is stated (the pixels then share an unknown sigma).
    covariance : {"model", "sandwich"}
        "model": the stated noise's (times the estimated scale). "sandwich": never less
        than that, and more in the directions where the residuals scatter more than the
        stated noise says (see Notes); for corners whose errors the stated covariances
        do not fully describe (a detector's). Noise on the pixels or on the floor
        points, not both.
    rng : numpy.random.Generator or int, optional
        Seed of the robust initialization's sampling (default 0: reproducible).

    Returns
    -------
    FitResult

    Notes
    -----
    What each setting minimizes (z_i is point i's squared Mahalanobis distance under
    the stated covariances Cp_i, Cf_i; rho the loss, rho(z) = z for "linear"):

    - no noise stated, or ``sigma_px`` alone: the reprojection error in the image,
      ``sum_i rho(|map(x_i) - p_i|^2_Cp)``: the maximum-likelihood ("geometric") fit for
      noisy pixels and exact floor points;
    - ``sigma_floor`` alone: the error on the floor,
      ``sum_i rho(|map^-1(p_i) - x_i|^2_Cf)``: maximum likelihood for noisy floor points
      and exact pixels (the paper's error model);
    - both: errors in variables, the Gold Standard: the true floor points X_i are
      unknowns too, ``sum_i rho(|map(X_i) - p_i|^2_Cp + |X_i - x_i|^2_Cf)`` over the map
      and all X_i, each step eliminating the X_i exactly (Schur complement).

    The start is the normalized DLT (linear loss) or the robust initialization. The
    covariance is the Gauss-Newton (Laplace) one: the inverse of the information of the
    eight parameters with the true floor points eliminated,
    ``sum_i J_i^T (Cp_i + A_i Cf_i A_i^T)^-1 J_i`` at the estimate (J_i = dp/dtheta,
    A_i = dp/dx), times the estimated noise scale^2 if any (the residual sum over
    2N - 8). For the robust losses it is that of the inliers divided by the loss's
    efficiency (0.95): the M-estimator's asymptotic covariance when the outliers carry no
    information.

    The sandwich (Huber-White) covariance ``M^-1 B M^-1`` (M the information of the
    (inlier) points at noise scale 1, ``B = sum_i s_i s_i^T`` their scores
    ``s_i = J_i^T r_i`` with r_i the residual whitened by the stated noise, times
    2N/(2N - 8)) is consistent whatever the points' true covariances, but noisy with a
    few dozen points: ``covariance="sandwich"`` takes, in the model covariance's own
    metric, the larger of the two along each principal direction of their ratio. When
    the stated covariances are honest it is the model's to within the sandwich's noise;
    when some points' errors exceed what is stated where they carry weight (far corners,
    a textured floor), it grows there and the residuals say so.

    Raises
    ------
    InputError
        Fewer than 4 pairs, NaN, duplicate points, mismatched lengths, bad noise.
    DegenerateGeometryError
        The points do not determine the map (all on a line, or all but one), or the
        least-squares map puts some of them behind the camera.
    ConvergenceError
        The solver did not converge (its ``result`` holds the last iterate).

    Examples
    --------
    >>> from floorcal import exact_map, worked_example
    >>> truth = exact_map(worked_example().quad, frame=(176, 144))
    >>> xy = np.array([[x, y] for x in range(50, 200, 30) for y in range(-60, 61, 30)], float)
    >>> fit = fit_points(xy, truth.to_image(xy), sigma_px=0.5)
    >>> np.allclose(fit.map.as_vector(), truth.as_vector(), rtol=1e-8)
    True
    >>> fit.floor_covariance([88.0, 72.0]).shape
    (2, 2)
    """
    corr = Correspondences.from_sigmas(floor_xy, image_pq, sigma_px, sigma_floor)
    return fit_map(corr, loss=loss, estimate_scale=estimate_scale, covariance=covariance, rng=rng)


def fit_map(correspondences: Correspondences, *, loss: str = "linear",
            estimate_scale: bool | None = None, covariance: str = "model", rng=0) -> FitResult:
    """:func:`fit_points` for ready-made :class:`~floorcal.correspondences.Correspondences`."""
    if not isinstance(correspondences, Correspondences):
        raise InputError(f"correspondences must be a Correspondences, got {type(correspondences).__name__}")
    if loss not in LOSSES:
        raise InputError(f"loss must be one of {', '.join(LOSSES)}, got {loss!r}")
    if covariance not in COVARIANCES:
        raise InputError(f"covariance must be one of {', '.join(COVARIANCES)}, got {covariance!r}")
    corr = correspondences
    if covariance == "sandwich" and corr.cov_px is not None and corr.cov_floor is not None:
        raise InputError("covariance='sandwich' takes noise on the pixels or on the floor points, "
                         "not both: use covariance='model'")
    stated = corr.cov_px is not None or corr.cov_floor is not None
    estimate = (not stated) if estimate_scale is None else bool(estimate_scale)
    n = corr.n
    if n == 4:  # the map interpolates: no loss, noise scale or solver changes it
        exact = _fit_four(corr, loss, estimate)
        if exact is not None:  # else the points are (nearly) degenerate: the solver says how
            return exact
    problem = _Problem(corr)
    robust = loss != "linear" and n > 4
    if robust:
        values = _lapack().dsyevd(_dlt_system(problem.src, problem.dst), compute_v=0)[0]
        if values[1] <= _DLT_GAP_TOL * values[-1]:
            raise DegenerateGeometryError(_UNDETERMINED)
        theta, scale2 = _ransac(problem, None if estimate else 1.0, np.random.default_rng(rng))
    else:
        theta, scale2 = _dlt(problem.src, problem.dst), 1.0
    X = None
    rounds = 3 if robust and estimate else 1
    for k in range(rounds):
        solver_scale2 = scale2
        # A round before the last need not converge: under the robust start's scale (the
        # LMedS of a minimal sample's fit) the loss may crawl where a lens bends the
        # corners (seed 0's 29-parquet-moderate at k1 = -0.04: over 100 steps), and the
        # next round resumes from its estimate at the inliers' scale.
        steps = MAX_ITERATIONS if k < rounds - 1 else None
        state = _solve(problem, theta, loss, scale2, estimate and not robust, X=X, steps=steps)
        theta, X = state.theta, state.X
        if not (robust and estimate):
            break
        # Re-estimate the scale from the inliers (z is in units of the current scale).
        inliers = state.z[:n] <= OUTLIER_CHI2
        dof = 2 * int(inliers.sum()) - 8
        if dof <= 0:
            break
        scale2 = max(scale2 * float(state.z[:n][inliers].sum()) / dof
                     / _truncated_chi2_mean(OUTLIER_CHI2), _TINY_SCALE2)
        if abs(scale2 / solver_scale2 - 1.0) < 0.01:
            break
    if estimate and not robust:
        scale2 = state.cost / (2 * n - 8) if n > 4 else math.nan  # the cost is sum(z)
    return _result(corr, problem, state, loss, solver_scale2, scale2, estimate, robust, covariance)


def _result(corr, problem, state, loss, solver_scale2, scale2, estimate, robust, method) -> FitResult:
    """Assemble the FitResult. The solver's z are in units of `solver_scale2`; the
    result's are in units of the final noise scale^2 `scale2`."""
    n = corr.n
    rescale = solver_scale2 / max(scale2, _TINY_SCALE2) if math.isfinite(scale2) else 1.0
    z = state.z[:n] * rescale if rescale != 1.0 else state.z[:n]
    X_n = state.X[:n] if problem.model == "both" else problem.xy  # the true floor points
    if problem.forward:
        depth = X_n @ state.theta[6:] + 1.0
    else:
        # The floor points seen at the pixels, x = g(p), have the depths 1 / (h22 w(p)),
        # w the solved map g's depth at the pixel: the same signs as h22 w(p).
        depth = (problem.pq @ state.theta[6:] + 1.0) * _inverse_h22(state.theta)
    front_n, in_front, every = _in_front(depth)
    if not (robust or every):
        _refuse_points_behind(in_front)
    inliers = z <= OUTLIER_CHI2 if every else (z <= OUTLIER_CHI2) & in_front
    information, factor = _information(problem, state, inliers, loss, solver_scale2, scale2, robust)
    if method == "sandwich":
        used = inliers if robust else np.ones(n, bool)
        information, factor = _sandwich_bounded(state, used, loss, information, factor)
    *propagated, theta_f = _propagate(problem, information, factor, state.theta, not problem.forward)
    if not propagated[-1] < _MAX_CONDITION:
        raise DegenerateGeometryError(_UNDETERMINED)
    convergence = Convergence(state.iterations, state.evaluations, state.cost * rescale,
                              math.sqrt(state.gradient @ state.gradient) * 2.0 * rescale,
                              max(float(state.decrease), 0.0) * rescale, robust)
    return _assemble(corr, problem, theta_f, propagated, z, inliers, front_n, X_n, loss, scale2, estimate,
                     convergence, method)


def _assemble(corr, problem, theta_n, propagated, chi2, inliers, front_n, X_n, loss, scale2, estimate,
              convergence, method) -> FitResult:
    """The FitResult of normalized floor -> image parameters and their propagation."""
    cov_n, theta, covariance, h22, _ = propagated
    # Normalized depths are h22 times the paper's depths a*x + b*y + 1.
    front = 1 if front_n * h22 > 0 else -1
    return FitResult(
        map=ProjectiveMap(*theta.tolist(), front=front), covariance=covariance,
        chi2=chi2, inliers=inliers, correspondences=corr, model=problem.model, loss=loss,
        noise_scale=math.sqrt(scale2) if math.isfinite(scale2) else math.nan,
        scale_estimated=estimate, convergence=convergence,
        _theta_n=theta_n, _cov_n=cov_n, _T_floor=problem.T_floor,
        _T_image=problem.T_image, _front_n=front_n, _X_n=X_n if problem.model == "both" else None,
        covariance_method=method,
    )


def _in_front(depth: np.ndarray) -> tuple[float, np.ndarray, bool]:
    """The sign of the normalized depth in front of the camera (that of most points),
    which points (N,) are in front, and whether all are."""
    positive = depth > 0
    count = np.count_nonzero(positive)
    if 2 * count >= len(depth):
        return 1.0, positive, count == len(depth)
    negative = depth < 0
    return -1.0, negative, bool(negative.all())


def _refuse_points_behind(in_front: np.ndarray) -> None:
    """Raise DegenerateGeometryError if a least-squares map puts points behind the camera."""
    if not in_front.all():
        behind = tuple(int(i) for i in np.flatnonzero(~in_front)[:5])
        raise DegenerateGeometryError(
            f"the least-squares map puts points {', '.join(map(str, behind))} behind the "
            "camera: the data hold gross outliers or mispaired points; use loss='cauchy'",
            behind,
        )


def _information(problem, state, inliers, loss, solver_scale2, scale2, robust):
    """The information of the solved map's normalized parameters at noise scale 1 (the
    solver's own matrix, or for the robust losses that of the inliers alone), and the
    factor that makes its inverse their covariance: the noise scale^2 (over the loss's
    efficiency)."""
    if robust:
        weight = np.zeros(state.z.shape)
        weight[: problem.n] = inliers
        w2 = np.repeat(weight, 2)[:, None]
        J = state.pieces[0][..., :8].reshape(-1, 8)
        information = (J * w2).T @ J
        if problem.model == "both":
            ET, WT = state.pieces[1][..., :8].reshape(-1, 8), state.pieces[2][..., :8].reshape(-1, 8)
            information = information - (ET * w2).T @ WT
        return information, scale2 / _EFFICIENCY[loss]
    information = state.information if solver_scale2 == 1.0 else state.information * solver_scale2
    return information, scale2


def _sandwich_bounded(state, used, loss, information, factor):
    """The information (and factor 1) of the larger, direction by direction, of the model
    covariance ``factor * information^-1`` and the points' sandwich (fit_points, Notes).

    `used` (N,) bool: the points the information sums. In the model's whitening K
    (``information / factor = K K^T``) the sandwich is S = K^T C_s K, whose eigenvalues
    are its variances over the model's along its principal directions; those under 1
    are raised to 1."""
    Jr = state.pieces[0][: len(used)][used]  # (the pieces are padded)
    J, r = Jr[..., :8], Jr[..., 8]
    m = 2 * len(J)
    if m <= 8:  # no redundant pair: no scatter to measure
        return information, factor
    score = np.einsum("nka,nk->na", J, r)
    B = (score.T @ score) * (m / (m - 8))
    try:
        M_inv = np.linalg.inv(information)
        C_s = M_inv @ B @ M_inv / _EFFICIENCY[loss]
        K = np.linalg.cholesky(information / factor)
        ratio, V = np.linalg.eigh(K.T @ C_s @ K)
    except np.linalg.LinAlgError:  # undetermined: the caller's condition test says so
        return information, factor
    KV = K @ V
    return (KV / np.maximum(ratio, 1.0)) @ KV.T, 1.0


# -- four points: the exact map -------------------------------------------------------


def _fit_four(corr: Correspondences, loss: str, estimate: bool) -> FitResult | None:
    """The exact map through four pairs, and the first-order propagation of their noise.

    One casadi call whitens both planes and writes the DLT's equations, one LU solve
    gives the normalized parameters and A^-1, and one casadi call propagates the noise
    (:func:`_four_point_propagation`). The covariance is that of the stated noise (NaN
    when the noise scale is to be estimated: no pair is redundant); the residuals are
    zero and every pair is an inlier.

    Returns None when anything is amiss (singular equations, a point behind the camera,
    conditioning short of a wide margin, a map close to singular): the solver then
    refuses the points as it always has.
    """
    work = _call(_four_point_system(), corr.floor_xy, corr.image_pq)
    _, _, solution, info = _lapack().dgesv(work[_WORK["A"]:_WORK["rhs"]].reshape(8, 8, order="F"),
                                           work[_WORK["rhs"]:].reshape(8, 9, order="F"))
    theta_n = solution[:, 0]
    t = theta_n.tolist()
    if info != 0 or not all(abs(value) < _MAX_PARAMETER for value in t) or _nearly_singular(t):
        return None
    scale2 = math.nan if estimate else 1.0
    no_noise = corr.cov_px is None and corr.cov_floor is None
    out = _call(_four_point_propagation(), work[:_WORK["A"]], solution.T,  # .T: column by column
                _FOUR_IDENTITIES if no_noise else _four_covariances(corr.cov_px), _four_covariances(corr.cov_floor),
                scale2)
    depth = out[138:].tolist()
    front_n = 1.0 if depth[0] > 0 else -1.0
    if not (out[137] < _EXACT_MAX_CONDITION and all(d * front_n > 0 for d in depth)):
        return None
    model = "pixel" if corr.cov_floor is None else "floor" if corr.cov_px is None else "both"
    out, frame, chi2 = out.copy(), work[:_WORK["A"]].copy(), np.zeros(4)
    # Normalized depths are h22 times the paper's depths a*x + b*y + 1.
    front = 1 if front_n * out[136] > 0 else -1
    return FitResult(
        map=ProjectiveMap(*out[64:72].tolist(), front=front), covariance=out[72:136].reshape(8, 8),
        chi2=chi2, inliers=chi2 <= OUTLIER_CHI2, correspondences=corr, model=model, loss=loss,
        noise_scale=math.sqrt(scale2), scale_estimated=estimate, convergence=_EXACT_CONVERGENCE,
        _theta_n=theta_n, _cov_n=out[:64].reshape(8, 8), _T_floor=frame[:9].reshape(3, 3),
        _T_image=frame[9:18].reshape(3, 3), _front_n=front_n,
        # The true floor points are the measured ones.
        _X_n=frame[_WORK["xy"]:_WORK["pq"]].reshape(4, 2) if model == "both" else None,
    )


def _four_covariances(cov: np.ndarray | None) -> np.ndarray:
    """Four points' noise covariances (4, 2, 2), zeros for no noise."""
    return _FOUR_ZEROS if cov is None else cov


# The exact fit's convergence report (the same for every one: it is immutable).
_EXACT_CONVERGENCE = Convergence(1, 1, 0.0, 0.0, 0.0, False)
_FOUR_ZEROS, _FOUR_IDENTITIES = np.zeros((4, 2, 2)), np.array([np.eye(2)] * 4)
_FOUR_ZEROS.flags.writeable = _FOUR_IDENTITIES.flags.writeable = False


def _nearly_singular(theta) -> bool:
    """Whether a normalized map (8 floats) is close to singular (sends the plane nearly
    onto a line): |det H| below _EXACT_MIN_DET |H|^3 (Frobenius norm; also true for NaN)."""
    t0, t1, t2, t3, t4, t5, t6, t7 = theta
    det = t0 * (t4 - t5 * t7) - t1 * (t3 - t5 * t6) + t2 * (t3 * t7 - t4 * t6)
    norm2 = t0 * t0 + t1 * t1 + t2 * t2 + t3 * t3 + t4 * t4 + t5 * t5 + t6 * t6 + t7 * t7 + 1.0
    return not abs(det) >= _EXACT_MIN_DET * norm2 ** 1.5


# The exact fit's information must be this well conditioned, far inside what the
# solver accepts (_MAX_CONDITION, and the DLT's test of the same degeneracy), so that
# every set of points the solver would refuse goes to the solver. Likewise the map must
# be far from singular: |det H| / |H|^3 was above 0.09 for the well-spread quadrilaterals
# of 500 random floor cameras, and is below 1e-10 for three pixels (nearly) on a line.
_EXACT_MAX_CONDITION = 1e10
_EXACT_MIN_DET = 1e-6


# -- the Cramer-Rao bound -------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class CramerRaoBound(_PropagatesCovariance):
    """The smallest covariance an unbiased fit of a map can have, on given points.

    Attributes
    ----------
    map : ProjectiveMap
        The true map.
    floor_xy : (N, 2) ndarray, floor units
        The true floor points; their pixels are ``map.to_image(floor_xy)``.
    covariance : (8, 8) ndarray
        The bound on the covariance of the parameters a1, b1, ..., a, b.
    """

    map: ProjectiveMap
    floor_xy: np.ndarray
    covariance: np.ndarray
    _theta_n: np.ndarray = field(repr=False)
    _cov_n: np.ndarray = field(repr=False)
    _T_floor: np.ndarray = field(repr=False)
    _T_image: np.ndarray = field(repr=False)

    def __post_init__(self):
        for name in ("floor_xy", "covariance", "_theta_n", "_cov_n", "_T_floor", "_T_image"):
            getattr(self, name).flags.writeable = False

    @property
    def std(self) -> np.ndarray:
        """Standard deviations of the eight parameters, (8,)."""
        return np.sqrt(np.diag(self.covariance))


def cramer_rao_bound(true_map: ProjectiveMap, floor_xy, *, sigma_px=None, sigma_floor=None) -> CramerRaoBound:
    """The Cramer-Rao bound of the eight parameters, for given points and noise.

    Parameters
    ----------
    true_map : ProjectiveMap
    floor_xy : (N, 2) array_like, floor units
        True floor points (N >= 4), all in front of the camera.
    sigma_px, sigma_floor :
        The noise, in any form :func:`fit_points` accepts; at least one of them.

    Returns
    -------
    CramerRaoBound
        Its ``floor_covariance`` and ``uncertainty_field`` give the bound for the floor
        point seen at any pixel.

    Raises
    ------
    DegenerateGeometryError
        The points do not determine the map (e.g. four with three on a line).

    Notes
    -----
    With independent Gaussian noise Cp_i on the pixels and Cf_i on the floor points,
    and the true floor points as nuisance parameters, the information of the eight
    parameters is ``F = sum_i J_i^T (Cp_i + A_i Cf_i A_i^T)^-1 J_i`` with J_i = dp/dtheta
    and A_i = dp/dx at the truth; the bound is F^-1. It is evaluated in normalized
    coordinates and carried to the paper's parameters.

    Examples
    --------
    >>> from floorcal import exact_map, worked_example
    >>> example = worked_example()
    >>> truth = exact_map(example.quad, frame=example.frame)
    >>> bound = cramer_rao_bound(truth, example.quad, sigma_floor=1.0)  # the paper's 4 vertices
    >>> bool(bound.uncertainty_field(example.frame, step=8).std_x.max() > 1.0)
    True
    """
    if not isinstance(true_map, ProjectiveMap):
        raise InputError(f"true_map must be a ProjectiveMap, got {type(true_map).__name__}")
    floor = np.asarray(floor_xy, dtype=float)
    if floor.ndim != 2 or floor.shape[-1] != 2:
        raise InputError(f"floor_xy must have shape (N, 2), got {floor.shape}")
    if not true_map.in_front(floor).all():
        raise InputError("some floor points are behind the camera of true_map: they have no image")
    corr = Correspondences.from_sigmas(floor, true_map.to_image(floor), sigma_px, sigma_floor)
    if corr.cov_px is None and corr.cov_floor is None:
        raise InputError("state the noise: give sigma_px, sigma_floor or both")
    problem = _Problem(corr)
    theta_n = _to_normalized(true_map.as_vector()[None], problem.T_image, problem.T_floor)[0]
    identity = np.broadcast_to([1.0, 0.0, 1.0], (corr.n, 3))
    _, J, A = _evaluate(theta_n, problem.xy, problem.pq, identity)
    C = np.zeros((corr.n, 2, 2))
    if corr.cov_px is not None:
        C = C + problem.cov_px
    if problem.cov_floor is not None:
        C = C + A @ problem.cov_floor @ np.swapaxes(A, -1, -2)
    information = (np.swapaxes(J, -1, -2) @ _inverse_2x2(C) @ J).sum(axis=0)
    cov_n, _, covariance, _, condition, _ = _propagate(problem, information, 1.0, theta_n)
    if not condition < _MAX_CONDITION:
        raise DegenerateGeometryError(_UNDETERMINED)
    return CramerRaoBound(true_map, corr.floor_xy, covariance, theta_n, cov_n, problem.T_floor, problem.T_image)
