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
equations with numpy; with noise on both planes it eliminates the true floor points
(2x2 blocks, Schur complement), so every step is an 8x8 solve.
"""

from __future__ import annotations

import itertools
import math
import threading
from dataclasses import dataclass, field
from functools import cached_property, lru_cache

import numpy as np

from .correspondences import Correspondences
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


# -- casadi: the model, built once ---------------------------------------------------


@lru_cache(maxsize=None)
def _point_function(with_x: bool):
    """casadi function of one point: (theta, x, p, l) -> ([J r]^T[, A^T]).

    r = L (f(theta, x) - p) is the whitened residual of the projective map
    f = ((a1 x + b1 y + c1) / (a x + b y + 1), (a2 x + b2 y + c2) / (a x + b y + 1)),
    L = [[l0, 0], [l1, l2]] the whitening of the point's noise, J = dr/dtheta (2x8) and
    A = dr/dx (2x2). [J r] is 2x9, so that one matrix product of the stacked rows gives
    J^T J, J^T r and r^T r together. The outputs are transposed so that, read in casadi's
    column-major order, they come out row by row.
    """
    import casadi as ca

    theta = ca.SX.sym("theta", 8)
    x = ca.SX.sym("x", 2)
    p = ca.SX.sym("p", 2)
    l = ca.SX.sym("l", 3)
    depth = theta[6] * x[0] + theta[7] * x[1] + 1
    f = ca.vertcat(theta[0] * x[0] + theta[1] * x[1] + theta[2],
                   theta[3] * x[0] + theta[4] * x[1] + theta[5]) / depth
    e = f - p
    r = ca.vertcat(l[0] * e[0], l[1] * e[0] + l[2] * e[1])
    outputs = [ca.horzcat(ca.jacobian(r, theta), r).T]
    if with_x:
        outputs.append(ca.jacobian(r, x).T)
    return ca.Function("point_x" if with_x else "point", [theta, x, p, l],
                       [ca.densify(o) for o in outputs])


@lru_cache(maxsize=None)
def _block_function(with_x: bool, shared: bool):
    """The point function over _BLOCK points (theta shared or one per point), expanded."""
    import casadi as ca

    point = _point_function(with_x)
    theta = ca.SX.sym("theta", 8, 1 if shared else _BLOCK)
    inputs = [ca.SX.sym(name, size, _BLOCK) for name, size in (("x", 2), ("p", 2), ("l", 3))]
    outputs = point.map(_BLOCK).call([ca.repmat(theta, 1, _BLOCK) if shared else theta, *inputs])
    return ca.Function("block", [theta, *inputs], [ca.densify(o) for o in outputs])


@lru_cache(maxsize=128)
def _mapped_function(with_x: bool, shared: bool, blocks: int):
    """The block function mapped over `blocks` blocks."""
    return _block_function(with_x, shared).map(
        f"blocks_{blocks}", "serial", blocks, [0] if shared else [], [])


_BUFFERS = threading.local()


def _buffer(function):
    """This thread's casadi buffer for `function` (buffer, evaluate): arguments and
    results are bound to it before each evaluation, so a call costs about a microsecond."""
    cache = _BUFFERS.__dict__.setdefault("buffers", {})
    entry = cache.get(id(function))
    if entry is None or entry[0] is not function:
        if len(cache) >= 256:  # bounded: a process may fit many sizes of point sets
            cache.clear()
        entry = cache[id(function)] = (function, *function.buffer())
    return entry[1], entry[2]


def _run(function, arguments, outputs) -> None:
    """Evaluate a casadi function on C-contiguous float64 arrays, into `outputs`."""
    buffer, evaluate = _buffer(function)
    for i, array in enumerate(arguments):
        buffer.set_arg(i, memoryview(array))
    for i, array in enumerate(outputs):
        buffer.set_res(i, memoryview(array))
    evaluate()


def _pad(array: np.ndarray, padded: int, fill=None) -> np.ndarray:
    """`array` (N, k) extended to `padded` rows: copies of its first row, or `fill`."""
    out = np.empty((padded,) + array.shape[1:])
    out[: len(array)] = array
    out[len(array):] = array[0] if fill is None else fill
    return out


class _Kernel:
    """The residual function prepared for one fit's N points (padded to whole blocks).

    Padding rows repeat the first point with zero whitening, so their residuals and
    derivatives are exactly zero and every sum over the padded arrays is a sum over
    the points.
    """

    def __init__(self, x: np.ndarray, p: np.ndarray, l: np.ndarray, with_x: bool = False):
        self.n = len(x)
        blocks = -(-self.n // _BLOCK)
        self.padded = blocks * _BLOCK
        self.with_x = with_x
        self.function = _mapped_function(with_x, True, blocks)
        self.x, self.p = _pad(x, self.padded), _pad(p, self.padded)
        self.l = _pad(l, self.padded, 0.0)

    def masked(self, mask: np.ndarray) -> _Kernel:
        """The same kernel with the points outside `mask` (N,) given zero weight."""
        other = object.__new__(_Kernel)
        other.__dict__.update(self.__dict__)
        other.l = self.l.copy()
        other.l[: self.n][~mask] = 0.0
        return other

    def __call__(self, theta: np.ndarray, x: np.ndarray | None = None):
        """[J r] (P, 2, 9)[, A (P, 2, 2)] at `theta`, for points `x` (P, 2) if given."""
        buffer, evaluate = _buffer(self.function)
        Jr = np.empty((self.padded, 2, 9))
        buffer.set_arg(0, memoryview(np.ascontiguousarray(theta)))
        buffer.set_arg(1, memoryview(self.x if x is None else np.ascontiguousarray(x)))
        buffer.set_arg(2, memoryview(self.p))
        buffer.set_arg(3, memoryview(self.l))
        buffer.set_res(0, memoryview(Jr))
        if self.with_x:
            A = np.empty((self.padded, 2, 2))
            buffer.set_res(1, memoryview(A))
            evaluate()
            return Jr, A
        evaluate()
        return (Jr,)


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
        _run(_mapped_function(with_x, shared, blocks), [head, *parts], outputs)
        Jr[start:stop] = outputs[0][: stop - start]
        if with_x:
            A[start:stop] = outputs[1][: stop - start]
    r, J = Jr[..., 8], Jr[..., :8]
    return (r, J, A) if with_x else (r, J)


# -- small numpy helpers -------------------------------------------------------------


def _whiten(spread) -> tuple[np.ndarray, np.ndarray]:
    """Affine whitening of N points: T (3, 3) and the points after it.

    `spread` is (centroid, centred points, scatter (s00, s01, s11)), as the validation of
    the correspondences computed it. W is the inverse Cholesky factor of the points'
    covariance (W C W^T = I): the conditioning of :func:`floorcal.exact.normalize_points`
    (which differs from it by a rotation) in closed form, at a fraction of its cost.
    Centring first keeps the digits that W @ x - W @ centroid would cancel.
    """
    centroid, centred, (s00, s01, s11) = spread
    n = len(centred)
    l00 = 1.0 / math.sqrt(s00 / n)
    l11 = 1.0 / math.sqrt((s11 - s01 * s01 / s00) / n)
    l10 = -s01 / s00 * l11
    cx, cy = centroid.tolist()
    T = np.array([[l00, 0.0, -l00 * cx], [l10, l11, -l10 * cx - l11 * cy], [0.0, 0.0, 1.0]])
    return T, centred @ T[:2, :2].T


def _affine_inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of an affine 3x3 matrix (last row 0, 0, 1), closed form."""
    (a, b, c), (d, e, f) = T[:2].tolist()
    det = a * e - b * d
    ia, ib, id_, ie = e / det, -b / det, -d / det, a / det
    return np.array([[ia, ib, -ia * c - ib * f], [id_, ie, -id_ * c - ie * f], [0.0, 0.0, 1.0]])


def _kron3(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Kronecker product of two 3x3 matrices (numpy.kron, without its overhead)."""
    return (A[:, None, :, None] * B[None, :, None, :]).reshape(9, 9)


def _whitening(cov: np.ndarray) -> np.ndarray:
    """(N, 3) lower-triangular L = (l00, l10, l11) with L cov L^T = I, for (N, 2, 2) cov."""
    c00 = np.sqrt(cov[:, 0, 0])
    c10 = cov[:, 1, 0] / c00
    c11 = np.sqrt(cov[:, 1, 1] - c10**2)
    return np.column_stack([1.0 / c00, -c10 / (c00 * c11), 1.0 / c11])


def _inverse_2x2(M: np.ndarray) -> np.ndarray:
    """Inverses of (..., 2, 2) matrices, closed form."""
    det = M[..., 0, 0] * M[..., 1, 1] - M[..., 0, 1] * M[..., 1, 0]
    inverse = np.empty_like(M)
    inverse[..., 0, 0] = M[..., 1, 1] / det
    inverse[..., 1, 1] = M[..., 0, 0] / det
    inverse[..., 0, 1] = -M[..., 0, 1] / det
    inverse[..., 1, 0] = -M[..., 1, 0] / det
    return inverse


def _inverse_spd(M: np.ndarray) -> np.ndarray:
    """Inverse of a symmetric positive definite 8x8 information matrix.

    Raises DegenerateGeometryError when it is singular to rounding: Jacobi-scaled to a
    unit diagonal, trace(M) * trace(M^-1) bounds its condition number from above (by at
    most a factor of 8^2), and must stay below _MAX_CONDITION.
    """
    scale = 1.0 / np.sqrt(np.abs(np.diagonal(M)) + 1e-300)
    scaled = M * np.outer(scale, scale)  # only its lower triangle is read
    # Cholesky solve against the identity: LAPACK's dpotri would be as exact, but
    # OpenBLAS runs it on worker threads that take milliseconds to wake on a busy machine.
    _, inverse, info = _lapack().dposv(scaled, np.eye(8), lower=1)
    if info != 0 or not 8.0 * np.trace(inverse) < _MAX_CONDITION:
        raise DegenerateGeometryError(_UNDETERMINED)
    return 0.5 * (inverse + inverse.T) * np.outer(scale, scale)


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
    # The rows are (u, 0, -p u) and (0, u, -q u) with u = (x, y, 1): all of M^T M
    # follows from the Gram matrix of (u, p u, q u).
    U = np.empty((len(x), 9))
    U[:, :2] = x
    U[:, 2] = 1.0
    U[:, 3:6] = U[:, :3] * p[:, :1]
    U[:, 6:9] = U[:, :3] * p[:, 1:]
    G = U.T @ U
    S = np.zeros((9, 9))
    S[:3, :3] = S[3:6, 3:6] = G[:3, :3]
    S[:3, 6:] = -G[:3, 3:6]
    S[3:6, 6:] = -G[:3, 6:9]
    S[6:, :3] = S[:3, 6:].T
    S[6:, 3:6] = S[3:6, 6:].T
    S[6:, 6:] = G[3:6, 3:6] + G[6:9, 6:9]
    return S


_UNDETERMINED = (
    "the points do not determine the map (a family of maps fits them, e.g. all but one "
    "on a line): use points spread over an area, four of them with no three on a line"
)


def _dlt(x: np.ndarray, p: np.ndarray) -> np.ndarray:
    """The normalized DLT: parameters (8,) of the algebraic least-squares map x -> p."""
    values, vectors, _ = _lapack().dsyevd(_dlt_system(x, p))
    if values[1] <= _DLT_GAP_TOL * values[-1]:
        raise DegenerateGeometryError(_UNDETERMINED)
    h = vectors[:, 0]
    if abs(h[8]) <= 1e-8 * np.abs(h).max():
        raise DegenerateGeometryError(
            "no map sees all the points in front of the camera: check the pairing of "
            "floor points and pixels, or use a robust loss"
        )
    return h[:8] / h[8]


def _to_paper(theta_n: np.ndarray, T_image: np.ndarray, T_floor: np.ndarray):
    """Normalized parameters -> the paper's: (theta (8,), d theta / d theta_n (8, 8), h22).

    H = T_image^-1 @ H_n @ T_floor is linear in H_n: vec(H) = K vec(H_n) with
    K = T_image^-1 (x) T_floor^T (row-major vec); theta = vec(H)[:8] / vec(H)[8], and h22
    = vec(H)[8] is the factor between normalized and paper depths.
    """
    K = _kron3(_affine_inverse(T_image), T_floor.T)
    v = K @ np.append(theta_n, 1.0)
    theta = v[:8] / v[8]
    return theta, (K[:8, :8] - np.outer(theta, K[8, :8])) / v[8], float(v[8])


def _invert(theta: np.ndarray):
    """Parameters of the inverse map (both normalized so H[2, 2] = 1), with the Jacobian.

    d(G^-1) = -G^-1 dG G^-1, i.e. vec(dH) = -(H (x) H^T) vec(dG); then the scaling.
    """
    H = np.linalg.inv(np.append(theta, 1.0).reshape(3, 3))
    D = -_kron3(H, H.T)[:, :8]
    h22 = H[2, 2]
    inverse = H.reshape(9)[:8] / h22
    return inverse, (D[:8] - np.outer(inverse, D[8])) / h22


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
        self.n = corr.n
        self.T_floor, self.xy = _whiten(corr._spread[0])
        self.T_image, self.pq = _whiten(corr._spread[1])
        Wf, Wi = self.T_floor[:2, :2], self.T_image[:2, :2]
        cov_px = corr.cov_px
        if cov_px is None and corr.cov_floor is None:
            cov_px = np.broadcast_to(np.eye(2), (self.n, 2, 2))
        self.cov_px = None if cov_px is None else _transform(cov_px, Wi)
        self.cov_floor = None if corr.cov_floor is None else _transform(corr.cov_floor, Wf)
        if self.cov_floor is None:
            self.model, self.forward = "pixel", True
        elif self.cov_px is None:
            self.model, self.forward = "floor", False
        else:
            self.model, self.forward = "both", True
        if self.forward:
            self.kernel = _Kernel(self.xy, self.pq, _whitening_of(self.cov_px), with_x=self.model == "both")
        else:
            self.kernel = _Kernel(self.pq, self.xy, _whitening_of(self.cov_floor))
        if self.model == "both":
            padded = self.kernel.padded
            l_floor = _whitening_of(self.cov_floor)
            self.L_floor = np.zeros((padded, 2, 2))
            self.L_floor[:, 0, 0] = self.L_floor[:, 1, 1] = 1.0  # padding: any invertible L
            self.L_floor[: self.n, 0, 0] = l_floor[:, 0]
            self.L_floor[: self.n, 1, 0] = l_floor[:, 1]
            self.L_floor[: self.n, 1, 1] = l_floor[:, 2]
            self.xy_padded = _pad(self.xy, padded)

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


def _transform(cov: np.ndarray, W: np.ndarray) -> np.ndarray:
    """W cov W^T for (N, 2, 2) covariances (one matrix product if they are all equal)."""
    if cov.strides[0] == 0:
        return np.broadcast_to(W @ cov[0] @ W.T, cov.shape)
    return W @ cov @ W.T


def _whitening_of(cov: np.ndarray) -> np.ndarray:
    """:func:`_whitening`, computed once when all the covariances are one (broadcast)."""
    if cov.strides[0] == 0:
        (s00, s01), (_, s11) = cov[0].tolist()
        c00 = math.sqrt(s00)
        c10 = s01 / c00
        c11 = math.sqrt(s11 - c10 * c10)
        return np.broadcast_to(np.array([1.0 / c00, -c10 / (c00 * c11), 1.0 / c11]), (len(cov), 3))
    return _whitening(cov)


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
    gradient: np.ndarray
    information: np.ndarray
    pieces: tuple
    iterations: int = 0
    evaluations: int = 1
    decrease: float = math.inf  # predicted by the last step computed


def _reduced_terms(kernel: _Kernel, theta, loss, scale2):
    """(z or None, cost, gradient, Gauss-Newton matrix, pieces) of a reduced model.

    For the linear loss one product of the stacked [J r] rows gives J^T J, J^T r and the
    cost r^T r; the per-point z are left to the caller (None)."""
    (Jr,) = kernel(theta)
    M = Jr.reshape(-1, 9)
    if loss == "linear":
        G = M.T @ M
        return None, float(G[8, 8]) / scale2, G[:8, 8] / scale2, G[:8, :8] / scale2, (Jr,)
    r = Jr[..., 8]
    z = (r[:, 0] ** 2 + r[:, 1] ** 2) / scale2
    rho, w = _rho(loss, z)
    G = (M * np.repeat(w, 2)[:, None]).T @ M
    return z, float(rho.sum()), G[:8, 8] / scale2, G[:8, :8] / scale2, (Jr,)


def _gold_terms(problem: _Problem, kernel: _Kernel, theta, X, loss, scale2):
    """Per-point blocks of the Gold Standard and their Schur complement.

    Residuals of point i: r = L_p (f(theta, X_i) - p_i) and r_f = L_f (X_i - x_i). With
    A = dr/dX, V = A^T A + L_f^T L_f (2x2), W^T = A^T J (2x8) and g_x = A^T r + L_f^T r_f,
    eliminating dX_i leaves S = sum w (J^T J - W V^-1 W^T) and
    g = sum w (J^T r - W V^-1 g_x) for the eight parameters.
    """
    Jr, A = kernel(theta, X)
    r, J = Jr[..., 8], Jr[..., :8]
    L = problem.L_floor
    d = X - problem.xy_padded
    rf0 = L[:, 0, 0] * d[:, 0]
    rf1 = L[:, 1, 0] * d[:, 0] + L[:, 1, 1] * d[:, 1]
    z = (r[:, 0] ** 2 + r[:, 1] ** 2 + rf0**2 + rf1**2) / scale2
    rho, w = _rho(loss, z)
    a00, a01, a10, a11 = A[:, 0, 0], A[:, 0, 1], A[:, 1, 0], A[:, 1, 1]
    l00, l10, l11 = L[:, 0, 0], L[:, 1, 0], L[:, 1, 1]
    v00 = a00 * a00 + a10 * a10 + l00 * l00 + l10 * l10
    v01 = a00 * a01 + a10 * a11 + l10 * l11
    v11 = a01 * a01 + a11 * a11 + l11 * l11
    det = v00 * v11 - v01 * v01
    i00, i01, i11 = v11 / det, -v01 / det, v00 / det
    J0, J1 = J[:, 0], J[:, 1]
    WT = np.empty_like(J)
    WT[:, 0] = a00[:, None] * J0 + a10[:, None] * J1
    WT[:, 1] = a01[:, None] * J0 + a11[:, None] * J1
    gx0 = a00 * r[:, 0] + a10 * r[:, 1] + l00 * rf0 + l10 * rf1
    gx1 = a01 * r[:, 0] + a11 * r[:, 1] + l11 * rf1
    ET = np.empty_like(J)
    ET[:, 0] = i00[:, None] * WT[:, 0] + i01[:, None] * WT[:, 1]
    ET[:, 1] = i01[:, None] * WT[:, 0] + i11[:, None] * WT[:, 1]
    c = np.column_stack([i00 * gx0 + i01 * gx1, i01 * gx0 + i11 * gx1])  # V^-1 g_x
    g_x = np.column_stack([gx0, gx1])
    Jf, ETf, WTf = J.reshape(-1, 8), ET.reshape(-1, 8), WT.reshape(-1, 8)
    if w is not None:
        w2 = np.repeat(w, 2)[:, None]
        Jw, ETw = Jf * w2, ETf * w2
    else:
        Jw, ETw = Jf, ETf
    information = (Jw.T @ Jf - ETw.T @ WTf) / scale2
    gradient = (Jw.T @ r.reshape(-1) - ETw.T @ g_x.reshape(-1)) / scale2
    return z, float(rho.sum()), gradient, information, (J, ET, WT, c)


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
        information, gradient = state.information, state.gradient
        diagonal = np.abs(np.diagonal(information)) + 1e-300
        accepted = False
        while lam <= _LAMBDA_MAX:
            damped = information.copy()
            damped.flat[::9] += lam * diagonal
            _, step, info = _lapack().dposv(damped, -gradient)
            if info != 0:  # not positive definite to rounding: damp more
                lam *= 10.0
                continue
            decrease = -2.0 * (gradient @ step) - step @ (information @ step)
            state.decrease = decrease
            if not decrease > tolerance:  # also stops on NaN
                break
            trial_X = None
            if gold:  # dX = -V^-1 (g_x + W^T dtheta) = -c - E^T dtheta
                _, ET, _, c = state.pieces
                trial_X = X - c - np.column_stack([ET[:, 0] @ step, ET[:, 1] @ step])
            trial = terms(theta + step, trial_X)
            state.evaluations += 1
            if trial[1] < state.cost:
                theta, X = theta + step, trial_X
                state = _State(theta, X, *trial, iterations=state.iterations, evaluations=state.evaluations)
                lam = max(lam / 10.0, _LAMBDA_MIN)
                accepted = True
                break
            lam *= 10.0
        state.iterations += 1
        if not accepted or (steps is not None and state.iterations >= steps):
            if state.z is None:  # the linear loss's terms leave z to the end
                r = state.pieces[0][..., 8]
                state.z = (r[:, 0] ** 2 + r[:, 1] ** 2) / scale2
            return state
        if state.iterations >= MAX_ITERATIONS:
            raise ConvergenceError(
                f"the fit did not converge in {MAX_ITERATIONS} iterations (cost "
                f"{state.cost:.6g}); the data may hold gross outliers: try loss='cauchy'", state
            )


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
        grid = frame_grid(frame, step)
        covariance = self.floor_covariance(grid)
        std_x = np.sqrt(covariance[..., 0, 0])
        std_y = np.sqrt(covariance[..., 1, 1])
        radius, _, _ = error_ellipse(covariance, 0.95)
        return UncertaintyField((float(frame[0]), float(frame[1])), float(step), grid,
                                covariance, std_x, std_y, radius)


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

    def __post_init__(self):
        for name in ("covariance", "chi2", "inliers", "_theta_n", "_cov_n", "_T_floor", "_T_image"):
            getattr(self, name).flags.writeable = False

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
               estimate_scale: bool | None = None, rng=0) -> FitResult:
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
    return fit_map(corr, loss=loss, estimate_scale=estimate_scale, rng=rng)


def fit_map(correspondences: Correspondences, *, loss: str = "linear",
            estimate_scale: bool | None = None, rng=0) -> FitResult:
    """:func:`fit_points` for ready-made :class:`~floorcal.correspondences.Correspondences`."""
    if not isinstance(correspondences, Correspondences):
        raise InputError(f"correspondences must be a Correspondences, got {type(correspondences).__name__}")
    if loss not in LOSSES:
        raise InputError(f"loss must be one of {', '.join(LOSSES)}, got {loss!r}")
    corr = correspondences
    stated = corr.cov_px is not None or corr.cov_floor is not None
    estimate = (not stated) if estimate_scale is None else bool(estimate_scale)
    problem = _Problem(corr)
    n = corr.n
    robust = loss != "linear" and n > 4
    if robust:
        values = _lapack().dsyevd(_dlt_system(problem.src, problem.dst), compute_v=0)[0]
        if values[1] <= _DLT_GAP_TOL * values[-1]:
            raise DegenerateGeometryError(_UNDETERMINED)
        theta, scale2 = _ransac(problem, None if estimate else 1.0, np.random.default_rng(rng))
    else:
        theta, scale2 = _dlt(problem.src, problem.dst), 1.0
    X = None
    for _ in range(3 if robust and estimate else 1):
        solver_scale2 = scale2
        state = _solve(problem, theta, loss, scale2, estimate and not robust, X=X)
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
        scale2 = float(state.z[:n].sum()) / (2 * n - 8) if n > 4 else math.nan
    return _result(corr, problem, state, loss, solver_scale2, scale2, estimate, robust)


def _result(corr, problem, state, loss, solver_scale2, scale2, estimate, robust) -> FitResult:
    """Assemble the FitResult. The solver's z are in units of `solver_scale2`; the
    result's are in units of the final noise scale^2 `scale2`."""
    n = corr.n
    rescale = solver_scale2 / max(scale2, _TINY_SCALE2) if math.isfinite(scale2) else 1.0
    z = state.z[:n] * rescale
    theta_f = problem.to_forward(state.theta)
    # Where the true floor points are, in normalized coordinates, and their depths.
    if problem.model == "pixel":
        X_n = problem.xy
    elif problem.model == "floor":
        X_n = _batch_apply(state.theta[None], problem.pq)[0][0]
    else:
        X_n = state.X[:n]
    depth = theta_f[6] * X_n[:, 0] + theta_f[7] * X_n[:, 1] + 1.0
    front_n = 1.0 if np.count_nonzero(depth > 0) * 2 >= n else -1.0
    in_front = front_n * depth > 0
    if not robust and not in_front.all():
        behind = tuple(int(i) for i in np.flatnonzero(~in_front)[:5])
        raise DegenerateGeometryError(
            f"the least-squares map puts points {', '.join(map(str, behind))} behind the "
            "camera: the data hold gross outliers or mispaired points; use loss='cauchy'",
            behind,
        )
    inliers = (z <= OUTLIER_CHI2) & in_front

    # Information of the solved map's parameters at noise scale 1, from the used points.
    if robust:
        weight = np.zeros(state.z.shape)
        weight[:n] = inliers
        w2 = np.repeat(weight, 2)[:, None]
        J = state.pieces[0][..., :8].reshape(-1, 8)
        information = (J * w2).T @ J
        if problem.model == "both":
            ET, WT = state.pieces[1].reshape(-1, 8), state.pieces[2].reshape(-1, 8)
            information = information - (ET * w2).T @ WT
    else:  # all points, weight 1: the solver's own matrix
        information = state.information * solver_scale2
    factor = scale2 / _EFFICIENCY[loss] if robust else scale2
    cov_solved = _inverse_spd(information) * factor
    if problem.forward:
        cov_n = cov_solved
    else:
        Psi = _invert(state.theta)[1]
        cov_n = Psi @ cov_solved @ Psi.T
    theta, Phi, h22 = _to_paper(theta_f, problem.T_image, problem.T_floor)
    covariance = Phi @ cov_n @ Phi.T
    # Normalized depths are h22 times the paper's depths a*x + b*y + 1.
    front = 1 if front_n * h22 > 0 else -1
    return FitResult(
        map=ProjectiveMap(*theta, front=front), covariance=0.5 * (covariance + covariance.T),
        chi2=z, inliers=inliers, correspondences=corr, model=problem.model, loss=loss,
        noise_scale=math.sqrt(scale2) if math.isfinite(scale2) else math.nan,
        scale_estimated=estimate,
        convergence=Convergence(state.iterations, state.evaluations, state.cost * rescale,
                                math.sqrt(state.gradient @ state.gradient) * 2.0 * rescale,
                                max(float(state.decrease), 0.0) * rescale, robust),
        _theta_n=theta_f, _cov_n=cov_n, _T_floor=problem.T_floor,
        _T_image=problem.T_image, _front_n=front_n, _X_n=X_n if problem.model == "both" else None,
    )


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
    cov_n = _inverse_spd(0.5 * (information + information.T))
    _, Phi, _ = _to_paper(theta_n, problem.T_image, problem.T_floor)
    covariance = Phi @ cov_n @ Phi.T
    return CramerRaoBound(true_map, corr.floor_xy, 0.5 * (covariance + covariance.T),
                          theta_n, 0.5 * (cov_n + cov_n.T), problem.T_floor, problem.T_image)
