"""The Bayesian posterior of the eight parameters, sampled with emcee.

:func:`sample_posterior` takes a :class:`~floorcal.fit.FitResult` and samples the
posterior of the map's parameters a1, b1, c1, a2, b2, c2, a, b given the fit's
correspondences and noise model, with emcee's affine-invariant ensemble sampler. The
:class:`Posterior` it returns holds the samples and the sampler's diagnostics, and
carries them to the floor: the posterior of the floor point seen at any pixel, its
covariance, and a per-pixel field of the 95% credible floor error
(:class:`PosteriorField`) with the outputs of the least-squares
:class:`~floorcal.fit.UncertaintyField`, so that the two compare pixel by pixel.

Near the horizon the floor point of a pixel is a ratio u/w whose denominator is barely
determined: its posterior has a long tail away from the camera, and some samples see no
floor at all there. Every summary here keeps those samples (as an infinitely distant
floor point) rather than drop them, and the intervals are quantiles, not +- one number.
"""

from __future__ import annotations

import math
import sys
import time
import warnings
from dataclasses import dataclass, field

import numpy as np

from .errors import ChainTooShortError, ChainTooShortWarning, InputError
from .fields import frame_grid
from .fit import FitResult
from .projective import PARAMETER_NAMES, ProjectiveMap, _as_coordinates

#: Number of parameters.
NDIM = 8

#: The chain must be at least this many integrated autocorrelation times long (after
#: burn-in) for its estimate of tau, and so its intervals, to be trusted (emcee's rule).
MIN_TAU_MULTIPLE = 50
#: Burn-in, in autocorrelation times (the longest over the parameters).
BURN_IN_TAUS = 2.0
#: Thinning, in autocorrelation times (the shortest): keeps samples nearly independent.
THIN_TAUS = 0.5

# The adaptive run (n_steps=None) checks tau every this many steps, stops once the chain
# is long enough and tau moved by less than TAU_RTOL since the last check, and gives up
# (with a warning) after max_steps.
_CHECK_EVERY = 500
_TAU_RTOL = 0.05
MAX_STEPS = 50_000

# A progress bar is shown (progress=None) when the run is expected to last longer than
# this, in seconds, and stderr is a terminal.
_PROGRESS_AFTER_S = 5.0

# The fit's estimate must sit near the posterior's mode: in whitened parameters (unit
# Laplace covariance) the mode lies at about |gradient| standard deviations from it.
# Beyond this many the fit did not converge (a converged fit is within ~0.01; the
# errors-in-variables model's Jacobian term moves the mode by a few hundredths).
_MAX_MODE_OFFSET = 1.0
# Finite-difference step of that gradient, in standard deviations (the error is ~h^2
# times the third derivative, negligible against the threshold).
_GRADIENT_STEP = 1e-2

# Fields are computed over chunks of pixels holding at most this many floor points: the
# work is memory-bound, and chunks that stay in the cache (0.5 MB per array) run about
# three times faster than chunks of millions.
_FIELD_CHUNK = 65_536
#: At most this many samples feed a field, evenly spaced through the chain: the 95%
#: radius from 2000 samples is its quantile to within +-0.5% in probability (binomial
#: standard error sqrt(0.05 * 0.95 / 2000)), about 1% in radius.
FIELD_SAMPLES = 2000


# -- the log-posterior ---------------------------------------------------------------


def _inverse_2x2_entries(cov: np.ndarray):
    """(i00, i01, i11): entries of the inverses of (N, 2, 2) covariances."""
    a, b, c = cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 1]
    det = a * c - b * b
    return c / det, -b / det, a / det


def _normalization(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Centroid and isotropic scale that give points a mean distance sqrt(2) from 0."""
    centre = points.mean(axis=0)
    spread = float(np.mean(np.hypot(*(points - centre).T)))
    return centre, math.sqrt(2.0) / spread


def _matrices(theta: np.ndarray) -> np.ndarray:
    """(K, 3, 3) matrices of (K, 8) parameter vectors, last entry 1."""
    M = np.empty((len(theta), 9))
    M[:, :8] = theta
    M[:, 8] = 1.0
    return M.reshape(-1, 3, 3)


class _LogPosterior:
    """The log-posterior of the eight parameters, vectorized over walkers.

    The model is the fit's (see :func:`sample_posterior`, Notes). It is evaluated in
    normalized coordinates: floor points and pixels moved to their centroids and scaled
    to unit spread, the map's matrix there scaled so that the depth of the floor
    centroid is 1 (its parameters theta_n; the prior is flat in them). The walkers see
    theta_n whitened, theta_n = theta_n_hat + B u with B B^T the fit's covariance
    carried to theta_n, a problem of unit scale in every direction.
    """

    def __init__(self, fit: FitResult):
        corr = fit.correspondences
        use = np.asarray(fit.inliers, dtype=bool) if fit.loss != "linear" else np.ones(corr.n, bool)
        self.n = int(use.sum())
        self.model = fit.model
        self.front = float(fit.map.front)
        self.free_scale = bool(fit.scale_estimated)
        self.scale2 = 1.0 if self.free_scale else float(fit.noise_scale) ** 2
        x, p = corr.floor_xy[use], corr.image_pq[use]
        self.floor_centre, self.floor_scale = _normalization(x)
        self.image_centre, self.image_scale = _normalization(p)
        x = (x - self.floor_centre) * self.floor_scale
        p = (p - self.image_centre) * self.image_scale
        # Homogeneous floor points and pixels (3, N), for matrix products.
        self.xh = np.column_stack([x, np.ones(self.n)]).T.copy()
        self.ph = np.column_stack([p, np.ones(self.n)]).T.copy()
        self.p, self.q = p[:, 0].copy(), p[:, 1].copy()
        self.x, self.y = x[:, 0].copy(), x[:, 1].copy()
        cov_px = corr.cov_px
        if cov_px is None and corr.cov_floor is None:
            cov_px = np.broadcast_to(np.eye(2), (corr.n, 2, 2))
        self.cov_px = None if cov_px is None else np.asarray(cov_px)[use] * self.image_scale**2
        self.cov_floor = None if corr.cov_floor is None else np.asarray(corr.cov_floor)[use] * self.floor_scale**2
        if self.model == "pixel":
            self.i00, self.i01, self.i11 = _inverse_2x2_entries(self.cov_px)
        elif self.model == "floor":
            self.i00, self.i01, self.i11 = _inverse_2x2_entries(self.cov_floor)
        else:
            cp, cf = self.cov_px, self.cov_floor
            self.cp00, self.cp01, self.cp11 = cp[:, 0, 0], cp[:, 0, 1], cp[:, 1, 1]
            self.cf00, self.cf01, self.cf11 = cf[:, 0, 0], cf[:, 0, 1], cf[:, 1, 1]
        theta_hat = fit.map.as_vector()
        cov = 0.5 * (fit.covariance + fit.covariance.T)
        if not np.isfinite(cov).all():
            raise InputError(
                "the fit has no finite covariance (4 points with an estimated noise scale: no "
                "pair is redundant, and the posterior of an unknown noise scale is improper); "
                "give more points or state the noise"
            )
        try:
            L = np.linalg.cholesky(cov)
        except np.linalg.LinAlgError:
            raise InputError("the fit's covariance is not positive definite: its points do not "
                             "determine the map") from None
        self.theta_n_hat = self.to_normalized(theta_hat[None])[0]
        # B = d theta_n / d theta @ L by central differences along L's columns (steps of
        # 1e-4 standard deviations: the error is ~1e-8 relative, the map being smooth).
        h = 1e-4
        plus = self.to_normalized(theta_hat + h * L.T)
        minus = self.to_normalized(theta_hat - h * L.T)
        self.B = ((plus - minus) / (2 * h)).T

    # -- parametrizations -----------------------------------------------------------------

    def _transforms(self):
        cf, sf, ci, si = self.floor_centre, self.floor_scale, self.image_centre, self.image_scale
        T_floor = np.array([[sf, 0.0, -sf * cf[0]], [0.0, sf, -sf * cf[1]], [0.0, 0.0, 1.0]])
        T_image = np.array([[si, 0.0, -si * ci[0]], [0.0, si, -si * ci[1]], [0.0, 0.0, 1.0]])
        return T_floor, T_image

    def to_normalized(self, theta: np.ndarray) -> np.ndarray:
        """The paper's parameters (K, 8) -> normalized (K, 8) (depth of the floor centroid 1)."""
        T_floor, T_image = self._transforms()
        M = T_image @ (self.front * _matrices(theta)) @ np.linalg.inv(T_floor)
        with np.errstate(divide="ignore", invalid="ignore"):
            return (M.reshape(-1, 9) / M[:, 2, 2, None])[:, :8]

    def to_paper(self, theta_n: np.ndarray) -> np.ndarray:
        """Normalized parameters (K, 8) -> the paper's (K, 8), H[2, 2] = 1."""
        T_floor, T_image = self._transforms()
        M = np.linalg.inv(T_image) @ _matrices(theta_n) @ T_floor
        with np.errstate(divide="ignore", invalid="ignore"):
            return (M.reshape(-1, 9) / M[:, 2, 2, None])[:, :8]

    def from_whitened(self, u: np.ndarray) -> np.ndarray:
        """Whitened (K, 8) -> normalized parameters (K, 8)."""
        return self.theta_n_hat + u @ self.B.T

    def floor_xy(self, theta_n: np.ndarray, pq: np.ndarray):
        """Floor points x, y (M, K), floor units, of pixels (M, 2) under maps (K, 8)."""
        x, y = _floor_of_samples(theta_n, 1, (pq - self.image_centre) * self.image_scale)
        return x / self.floor_scale + self.floor_centre[0], y / self.floor_scale + self.floor_centre[1]

    def __call__(self, u: np.ndarray) -> np.ndarray:
        return self.of_normalized(self.from_whitened(np.atleast_2d(u)))

    def of_parameters(self, theta: np.ndarray) -> np.ndarray:
        """The log-posterior (K,) at the paper's parameters (K, 8), up to a constant."""
        return self.of_normalized(self.to_normalized(theta))

    def chi2(self, theta: np.ndarray):
        """(S, logdet): the sum of squared normalized residuals (K,) at noise scale 1 and
        the sum of the log-determinants of the effective covariances (K,) (0 unless the
        noise is on both planes); +inf where a point is behind the camera."""
        k = len(theta)
        M = _matrices(theta)  # normalized: depth > 0 in front
        logdet = 0.0
        with np.errstate(divide="ignore", invalid="ignore"):
            if self.model == "floor":
                # The floor points seen at the pixels: adj(M) @ (p, q, 1), whose last
                # entry has the sign of det(M) where the pixel sees the floor.
                (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = M.transpose(1, 2, 0)
                adjugate = np.stack([
                    m11 * m22 - m12 * m21, m02 * m21 - m01 * m22, m01 * m12 - m02 * m11,
                    m12 * m20 - m10 * m22, m00 * m22 - m02 * m20, m02 * m10 - m00 * m12,
                    m10 * m21 - m11 * m20, m01 * m20 - m00 * m21, m00 * m11 - m01 * m10,
                ], axis=-1).reshape(k, 3, 3)
                det = m00 * adjugate[:, 0, 0] + m01 * adjugate[:, 1, 0] + m02 * adjugate[:, 2, 0]
                u = (adjugate.reshape(3 * k, 3) @ self.ph).reshape(k, 3, -1)  # (K, 3, N)
                e0 = u[:, 0] / u[:, 2] - self.x
                e1 = u[:, 1] / u[:, 2] - self.y
                visible = u[:, 2] * det[:, None] > 0
            else:
                u = (M.reshape(3 * k, 3) @ self.xh).reshape(k, 3, -1)  # depth * (p, q, 1)
                depth = u[:, 2]
                fp, fq = u[:, 0] / depth, u[:, 1] / depth
                e0, e1 = fp - self.p, fq - self.q
                visible = depth > 0
            if self.model == "both":
                # p_i ~ N(f(theta, x_i), Cp_i + A_i Cf_i A_i^T), A_i = df/dx at the measured
                # floor point: the true floor points integrated out to first order.
                a, b = M[:, 2, :1], M[:, 2, 1:2]
                A00, A01 = (M[:, 0, :1] - fp * a) / depth, (M[:, 0, 1:2] - fp * b) / depth
                A10, A11 = (M[:, 1, :1] - fq * a) / depth, (M[:, 1, 1:2] - fq * b) / depth
                t00 = A00 * self.cf00 + A01 * self.cf01
                t01 = A00 * self.cf01 + A01 * self.cf11
                C00 = self.cp00 + t00 * A00 + t01 * A01
                C01 = self.cp01 + t00 * A10 + t01 * A11
                C11 = self.cp11 + (A10 * self.cf00 + A11 * self.cf01) * A10 + (A10 * self.cf01 + A11 * self.cf11) * A11
                det = C00 * C11 - C01 * C01
                z = (C11 * e0 * e0 - 2.0 * C01 * e0 * e1 + C00 * e1 * e1) / det
                logdet = np.log(det).sum(axis=1)
            else:
                z = self.i00 * e0 * e0 + 2.0 * self.i01 * e0 * e1 + self.i11 * e1 * e1
        S = z.sum(axis=1)
        bad = ~visible.all(axis=1) | ~np.isfinite(S)
        S[bad] = np.inf
        if self.model == "both":
            logdet = np.where(bad, 0.0, logdet)
        return S, logdet

    def of_normalized(self, theta_n: np.ndarray) -> np.ndarray:
        """The log-posterior (K,) at normalized parameters (K, 8), up to a constant."""
        S, logdet = self.chi2(theta_n)
        with np.errstate(divide="ignore"):
            if self.free_scale:
                lp = -self.n * np.log(S) - 0.5 * logdet
            else:
                lp = -0.5 * S / self.scale2 - 0.5 * logdet
        return np.where(np.isfinite(S), lp, -np.inf)


def _check_fit(fit) -> None:
    if not isinstance(fit, FitResult):
        hint = ""
        if type(fit).__name__ == "_State":
            hint = (": this looks like the last iterate of a fit that did not converge "
                    "(ConvergenceError.result); fix the fit first")
        raise InputError(f"sample_posterior needs a FitResult from fit_points or fit_map, got "
                         f"{type(fit).__name__}{hint}")


def _gaussian_fit(fit: FitResult) -> FitResult:
    """The fit the chain starts from: a robust fit's likelihood here is Gaussian over its
    inliers, whose mode is the linear fit to them. The robust estimate weighs the points
    by their residuals and lies up to a standard deviation or more from that mode (1.13
    on the bundled tiles photo), which the mode check would refuse as unconverged."""
    if fit.loss == "linear":
        return fit
    from .fit import fit_points

    corr, used = fit.correspondences, np.asarray(fit.inliers, dtype=bool)
    # (The stated covariances are (N, 2, 2) or None.)
    return fit_points(corr.floor_xy[used], corr.image_pq[used],
                      sigma_px=None if corr.cov_px is None else corr.cov_px[used],
                      sigma_floor=None if corr.cov_floor is None else corr.cov_floor[used],
                      estimate_scale=fit.scale_estimated)


def _mode_offset(logpost: _LogPosterior) -> float:
    """How far the fit's estimate is from the posterior's mode, in standard deviations.

    One Newton step in whitened parameters (where the Laplace Hessian is the identity):
    the length of the log-posterior's gradient, by central differences.
    """
    h = _GRADIENT_STEP
    u = np.concatenate([np.eye(NDIM) * h, -np.eye(NDIM) * h])
    lp = logpost(u)
    if not np.isfinite(lp).all():
        return math.inf
    gradient = (lp[:NDIM] - lp[NDIM:]) / (2 * h)
    return float(np.linalg.norm(gradient))


# -- diagnostics ----------------------------------------------------------------------


def _autocorr_time(chain: np.ndarray) -> np.ndarray:
    """Integrated autocorrelation time (8,) of a chain (steps, walkers, 8), in steps
    (emcee's estimator, without its length check: the caller judges the length)."""
    import emcee

    return np.asarray(emcee.autocorr.integrated_time(chain, tol=0, quiet=True), dtype=float)


def _burn_and_thin(tau: np.ndarray) -> tuple[int, int]:
    tau_max = float(np.max(tau)) if np.isfinite(tau).all() else math.inf
    if not math.isfinite(tau_max):
        return 0, 1
    return int(math.ceil(BURN_IN_TAUS * tau_max)), max(1, int(THIN_TAUS * float(np.min(tau))))


# -- the result ------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class PosteriorField:
    """The posterior floor error at every pixel of a frame.

    The outputs of :class:`~floorcal.fit.UncertaintyField` (``frame``, ``step``,
    ``grid``, ``covariance``, ``std_x``, ``std_y``, ``radius95``), from the posterior
    samples, plus the asymmetric intervals that show long tails.

    Attributes
    ----------
    frame : (P, Q)
        Frame width and height, pixels.
    step : float
        Grid spacing, pixels.
    grid : (nq, np, 2) ndarray, pixels
        :func:`floorcal.fields.frame_grid` of the frame.
    floor_xy : (nq, np, 2) ndarray, floor units
        The point estimate: the floor point the fitted map sees at each pixel (NaN
        where it sees no floor).
    covariance : (nq, np, 2, 2) ndarray, floor units^2
        Posterior covariance of the floor point; inf on the diagonal (NaN off it) where
        some sample sees no floor at the pixel.
    std_x, std_y : (nq, np) ndarray, floor units
        Posterior standard deviations (inf where some sample sees no floor).
    radius95 : (nq, np) ndarray, floor units
        The 95% credible floor error: the radius of the circle around the point
        estimate holding 95% of the posterior floor points (inf where more than 5% of
        the samples see no floor there). Compare it with
        :func:`gaussian_radius` of the linearized covariance, the same quantity for a
        Gaussian (``UncertaintyField.radius95``, the 95% ellipse's semi-major axis, is
        a bound: 1 to 1.25 times it).
    x_low, x_high, y_low, y_high : (nq, np) ndarray, floor units
        Equal-tailed credible intervals of x and of y (2.5% and 97.5% quantiles at
        ``level=0.95``); -inf or +inf where that share of the samples sees no floor
        (their floor point left for infinity in that direction).
    beyond_horizon : (nq, np) ndarray
        Share of the samples that see no floor at the pixel.
    level : float
        The credibility level (0.95).

    All are NaN where the fitted map sees no floor.
    """

    frame: tuple[float, float]
    step: float
    grid: np.ndarray
    floor_xy: np.ndarray
    covariance: np.ndarray
    std_x: np.ndarray
    std_y: np.ndarray
    radius95: np.ndarray
    x_low: np.ndarray
    x_high: np.ndarray
    y_low: np.ndarray
    y_high: np.ndarray
    beyond_horizon: np.ndarray
    level: float = 0.95

    def __post_init__(self):
        for name in ("grid", "floor_xy", "covariance", "std_x", "std_y", "radius95", "x_low",
                     "x_high", "y_low", "y_high", "beyond_horizon"):
            getattr(self, name).flags.writeable = False

    @property
    def dx_minus(self) -> np.ndarray:
        """How far the interval of x reaches below the estimate, floor units."""
        return self.floor_xy[..., 0] - self.x_low

    @property
    def dx_plus(self) -> np.ndarray:
        """How far the interval of x reaches above the estimate, floor units."""
        return self.x_high - self.floor_xy[..., 0]

    @property
    def dy_minus(self) -> np.ndarray:
        return self.floor_xy[..., 1] - self.y_low

    @property
    def dy_plus(self) -> np.ndarray:
        return self.y_high - self.floor_xy[..., 1]


@dataclass(frozen=True, eq=False)
class Posterior:
    """Posterior samples of the eight parameters, with the sampler's diagnostics.

    Attributes
    ----------
    fit : FitResult
        The least-squares fit the posterior was sampled for (its inputs and model).
    samples : (n, 8) ndarray
        Samples after burn-in and thinning, order a1, b1, c1, a2, b2, c2, a, b (units:
        :func:`floorcal.report.parameter_units`), each normalized so that H[2, 2] = 1 as
        in :class:`~floorcal.ProjectiveMap`.
    log_prob : (n,) ndarray
        Log-posterior of each sample, up to a constant.
    noise_scale_samples : (n,) ndarray or None
        When the noise scale is free: a draw of it for each sample from its conditional
        posterior (the same units as ``fit.noise_scale``). None when it is fixed.
    acceptance_fraction : (n_walkers,) ndarray
        Share of accepted proposals of each walker (0.2 to 0.5 is healthy).
    autocorr_time : (8,) ndarray, steps
        Integrated autocorrelation time of each parameter's chain (emcee's estimator).
    n_walkers, n_steps, burn_in, thin : int
        The run: walkers, steps per walker, steps discarded, keep every thin-th step.
    converged : bool
        Whether the chain after burn-in is at least ``MIN_TAU_MULTIPLE`` (50)
        autocorrelation times long; if not, a :class:`ChainTooShortWarning` was issued.
    noise : str
        "fixed" or "marginal" (see :func:`sample_posterior`).
    seed : int
        The seed the run was made from.
    elapsed_s : float
        Wall time of the sampling, seconds.
    """

    fit: FitResult
    samples: np.ndarray
    log_prob: np.ndarray
    noise_scale_samples: np.ndarray | None
    acceptance_fraction: np.ndarray
    autocorr_time: np.ndarray
    n_walkers: int
    n_steps: int
    burn_in: int
    thin: int
    converged: bool
    noise: str
    seed: int
    elapsed_s: float
    _logpost: _LogPosterior = field(repr=False)
    _samples_n: np.ndarray = field(repr=False)

    def __post_init__(self):
        for name in ("samples", "log_prob", "noise_scale_samples", "acceptance_fraction", "autocorr_time",
                     "_samples_n"):
            value = getattr(self, name)
            if value is not None:
                value.flags.writeable = False

    # -- the parameters --------------------------------------------------------------

    @property
    def n_samples(self) -> int:
        """Number of samples kept."""
        return len(self.samples)

    @property
    def effective_samples(self) -> np.ndarray:
        """Effective number of independent samples of each parameter (8,):
        walkers x steps after burn-in / autocorrelation time."""
        return self.n_walkers * (self.n_steps - self.burn_in) / self.autocorr_time

    @property
    def mean(self) -> np.ndarray:
        """Posterior mean of the parameters (8,)."""
        return self.samples.mean(axis=0)

    @property
    def covariance(self) -> np.ndarray:
        """Posterior covariance of the parameters (8, 8)."""
        return np.cov(self.samples, rowvar=False)

    @property
    def std(self) -> np.ndarray:
        """Posterior standard deviations of the parameters (8,)."""
        return self.samples.std(axis=0, ddof=1)

    def intervals(self, level: float = 0.95) -> np.ndarray:
        """Equal-tailed credible intervals of the parameters.

        Returns
        -------
        (8, 3) ndarray
            Per parameter: the lower bound, the median, the upper bound.
        """
        alpha = _check_level(level)
        return np.quantile(self.samples, [alpha / 2, 0.5, 1 - alpha / 2], axis=0).T

    # -- the floor ---------------------------------------------------------------------

    def floor_points(self, image_pq, *, max_samples: int | None = None) -> np.ndarray:
        """The posterior samples of the floor point seen at each pixel.

        Parameters
        ----------
        image_pq : (..., 2) array_like, pixels
        max_samples : int, optional
            Use at most this many samples (evenly spaced through the chain).

        Returns
        -------
        (n, ..., 2) ndarray, floor units
            Where a sample sees no floor at a pixel (the pixel is beyond its horizon),
            its floor point has left for infinity: +-inf in each coordinate, with the
            sign of the direction it left in.
        """
        pq = _as_coordinates(image_pq, "image_pq")
        flat = pq.reshape(-1, 2)
        x, y = self._logpost.floor_xy(self._field_samples(max_samples), flat)
        return np.stack([x.T, y.T], axis=-1).reshape((x.shape[1],) + pq.shape)

    def floor_covariance(self, image_pq) -> np.ndarray:
        """Posterior covariance of the floor point seen at each pixel.

        Parameters
        ----------
        image_pq : (..., 2) array_like, pixels

        Returns
        -------
        (..., 2, 2) ndarray, floor units^2
            inf on the diagonal and NaN off it where some sample sees no floor at the
            pixel; NaN where the fitted map sees none.
        """
        pq = _as_coordinates(image_pq, "image_pq")
        flat = pq.reshape(-1, 2)
        x, y = self._logpost.floor_xy(self._samples_n, flat)
        cov = _covariance_of(x, y)
        cov[~self.fit.map.sees_floor(flat)] = np.nan
        return cov.reshape(pq.shape[:-1] + (2, 2))

    def floor_interval(self, image_pq, level: float = 0.95) -> dict:
        """Credible intervals of the floor point seen at each pixel.

        Returns
        -------
        dict of (...) ndarrays, floor units
            ``x``, ``y``: the point estimate (the fitted map's floor point);
            ``x_low``, ``x_high``, ``y_low``, ``y_high``: equal-tailed intervals;
            ``radius``: the circle around the estimate holding `level` of the posterior;
            ``beyond_horizon``: the share of samples that see no floor there.
        """
        pq = _as_coordinates(image_pq, "image_pq")
        alpha = _check_level(level)
        flat = pq.reshape(-1, 2)
        values = _interval_stats(*self._logpost.floor_xy(self._samples_n, flat), self.fit.map, flat, alpha)
        return {k: v.reshape(pq.shape[:-1]) for k, v in values.items()}

    def uncertainty_field(self, frame, step: float = 1.0, *, level: float = 0.95,
                          max_samples: int = FIELD_SAMPLES) -> PosteriorField:
        """The posterior floor error at every pixel of the frame.

        Parameters
        ----------
        frame : (P, Q)
            Frame width and height, pixels.
        step : float
            Grid spacing, pixels.
        level : float
            Credibility of the intervals and of ``radius95`` (named for 0.95).
        max_samples : int
            Samples used, at most (evenly spaced through the chain).

        Returns
        -------
        PosteriorField
        """
        alpha = _check_level(level)
        grid = frame_grid(frame, step)
        flat = grid.reshape(-1, 2)
        samples = self._field_samples(max_samples)
        per_chunk = max(1, _FIELD_CHUNK // len(samples))
        parts = []
        for i in range(0, len(flat), per_chunk):
            chunk = flat[i:i + per_chunk]
            parts.append(_interval_stats(*self._logpost.floor_xy(samples, chunk), self.fit.map, chunk, alpha,
                                         covariance=True))
        values = {k: np.concatenate([part[k] for part in parts]) for k in parts[0]}
        shape = grid.shape[:-1]
        cov = values["covariance"].reshape(shape + (2, 2))
        return PosteriorField(
            (float(frame[0]), float(frame[1])), float(step), grid,
            np.stack([values["x"], values["y"]], -1).reshape(shape + (2,)), cov,
            np.sqrt(cov[..., 0, 0]), np.sqrt(cov[..., 1, 1]), values["radius"].reshape(shape),
            values["x_low"].reshape(shape), values["x_high"].reshape(shape),
            values["y_low"].reshape(shape), values["y_high"].reshape(shape),
            values["beyond_horizon"].reshape(shape), float(level))

    def _field_samples(self, max_samples: int | None) -> np.ndarray:
        """Normalized parameters of at most `max_samples` samples, evenly spaced."""
        if max_samples is None or max_samples >= len(self.samples):
            return self._samples_n
        if not (isinstance(max_samples, (int, np.integer)) and max_samples >= 2):
            raise InputError(f"max_samples must be an integer >= 2, got {max_samples!r}")
        index = np.linspace(0, len(self.samples) - 1, int(max_samples)).round().astype(int)
        return self._samples_n[index]

    # -- reports -----------------------------------------------------------------------

    def summary(self, level: float = 0.95) -> dict:
        """JSON-ready summary: intervals of the parameters, the noise, the diagnostics."""
        bounds = self.intervals(level)
        parameters = {
            name: {"median": float(m), "low": float(lo), "high": float(hi),
                   "mean": float(mu), "std": float(s), "least_squares": float(ls)}
            for name, (lo, m, hi), mu, s, ls in zip(PARAMETER_NAMES, bounds, self.mean, self.std,
                                                     self.fit.map.as_vector())
        }
        out = {
            "level": float(level),
            "parameters": parameters,
            "noise": self.noise,
            "n_samples": self.n_samples,
            "n_walkers": self.n_walkers,
            "n_steps": self.n_steps,
            "burn_in": self.burn_in,
            "thin": self.thin,
            "acceptance_fraction": float(np.mean(self.acceptance_fraction)),
            "autocorr_time": {n: float(t) for n, t in zip(PARAMETER_NAMES, self.autocorr_time)},
            "effective_samples": {n: float(e) for n, e in zip(PARAMETER_NAMES, self.effective_samples)},
            "converged": self.converged,
            "seed": self.seed,
            "elapsed_s": self.elapsed_s,
        }
        if self.noise_scale_samples is not None:
            alpha = 1 - level
            lo, m, hi = np.quantile(self.noise_scale_samples, [alpha / 2, 0.5, 1 - alpha / 2])
            out["noise_scale"] = {"median": float(m), "low": float(lo), "high": float(hi)}
        return out

    def format(self, unit: str = "cm", level: float = 0.95) -> str:
        """The intervals and diagnostics as text."""
        from .report import parameter_units

        units = parameter_units(unit)
        bounds = self.intervals(level)
        noise = "fixed" if self.noise == "fixed" else "free, Jeffreys prior, marginalized"
        lines = [(f"posterior (emcee, {self.n_walkers} walkers x {self.n_steps} steps, burn-in "
                  f"{self.burn_in}, thin {self.thin}: {self.n_samples} samples; noise scale {noise}):"),
                 f"  {100 * level:g}% credible intervals (median [low, high]):"]
        for name, ls, (lo, m, hi) in zip(PARAMETER_NAMES, self.fit.map.as_vector(), bounds):
            lines.append(f"  {name:<2} = {m:>14.6g}  [{lo:.6g}, {hi:.6g}]  {units[name]}"
                         f"  (least squares {ls:.6g})")
        if self.noise_scale_samples is not None:
            lo, m, hi = np.quantile(self.noise_scale_samples, [(1 - level) / 2, 0.5, (1 + level) / 2])
            lines.append(f"  noise scale {m:.4g} [{lo:.4g}, {hi:.4g}]")
        tau = self.autocorr_time
        lines.append(f"  acceptance fraction {np.mean(self.acceptance_fraction):.3f}; autocorrelation "
                     f"time {tau.min():.1f} to {tau.max():.1f} steps; chain after burn-in "
                     f"{(self.n_steps - self.burn_in) / tau.max():.0f} x tau"
                     + ("" if self.converged else f" (too short: want >= {MIN_TAU_MULTIPLE})"))
        return "\n".join(lines)


def _check_level(level) -> float:
    if not (isinstance(level, (float, int)) and 0 < level < 1):
        raise InputError(f"level must be a probability in (0, 1), got {level!r}")
    return 1.0 - float(level)


def _floor_of_samples(samples: np.ndarray, front: int, pq: np.ndarray):
    """Floor points (M, K) x and y of pixels (M, 2) under K parameter vectors (K, 8).

    adj(front * H) @ (p, q, 1) = (X, Y, W) * det / depth, so a pixel sees the floor
    where W det > 0; elsewhere its point is at +-inf, signed as it left.
    """
    k = len(samples)
    M = np.empty((k, 9))
    M[:, :8] = samples
    M[:, 8] = 1.0
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = (front * M).reshape(k, 3, 3).transpose(1, 2, 0)
    det = m00 * (m11 * m22 - m12 * m21) - m01 * (m10 * m22 - m12 * m20) + m02 * (m10 * m21 - m11 * m20)
    sign = np.sign(det)
    # Rows of adj(M) times sign(det), as columns (3, K) for one matrix product each.
    rows = [np.stack([m11 * m22 - m12 * m21, m02 * m21 - m01 * m22, m01 * m12 - m02 * m11]) * sign,
            np.stack([m12 * m20 - m10 * m22, m00 * m22 - m02 * m20, m02 * m10 - m00 * m12]) * sign,
            np.stack([m10 * m21 - m11 * m20, m01 * m20 - m00 * m21, m00 * m11 - m01 * m10]) * sign]
    homogeneous = np.column_stack([pq, np.ones(len(pq))])
    X, Y, W = (homogeneous @ r for r in rows)
    with np.errstate(divide="ignore", invalid="ignore"):
        x, y = X / W, Y / W
    unseen = ~(W > 0)
    if unseen.any():
        x[unseen] = np.copysign(np.inf, X[unseen])
        y[unseen] = np.copysign(np.inf, Y[unseen])
    return x, y


def _covariance_of(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(M, 2, 2) covariance of floor samples x, y (M, K); inf/NaN where not all finite."""
    finite = np.isfinite(x).all(axis=1) & np.isfinite(y).all(axis=1)
    cov = np.empty((len(x), 2, 2))
    xc = x[finite] - x[finite].mean(axis=1, keepdims=True)
    yc = y[finite] - y[finite].mean(axis=1, keepdims=True)
    scale = 1.0 / (x.shape[1] - 1)
    cov[finite, 0, 0] = np.einsum("mk,mk->m", xc, xc) * scale
    cov[finite, 1, 1] = np.einsum("mk,mk->m", yc, yc) * scale
    cov[finite, 0, 1] = cov[finite, 1, 0] = np.einsum("mk,mk->m", xc, yc) * scale
    cov[~finite] = np.array([[np.inf, np.nan], [np.nan, np.inf]])
    return cov


def _interval_stats(x: np.ndarray, y: np.ndarray, fitted: ProjectiveMap, pq: np.ndarray, alpha: float,
                    covariance: bool = False) -> dict:
    """Quantile summaries of the floor points x, y (M, K) of pixels (M, 2) (overwritten)."""
    estimate = fitted.to_floor(pq)
    k = x.shape[1]
    # Order statistics without interpolation (the inverse empirical CDF), so infinite
    # samples give infinite bounds rather than NaN.
    lo = max(0, math.ceil(alpha / 2 * k) - 1)
    hi = min(k - 1, math.ceil((1 - alpha / 2) * k) - 1)
    mid = min(k - 1, math.ceil((1 - alpha) * k) - 1)
    out = {"x": estimate[:, 0], "y": estimate[:, 1]}
    if covariance:
        out["covariance"] = _covariance_of(x, y)
    beyond = ~np.isfinite(x)
    out["beyond_horizon"] = beyond.mean(axis=1)
    with np.errstate(invalid="ignore"):
        d = np.hypot(x - estimate[:, :1], y - estimate[:, 1:])
    if beyond.any():
        d[beyond] = np.inf
    out["radius"] = np.partition(d, mid, axis=1)[:, mid]
    del d
    x.partition((lo, hi), axis=1)
    y.partition((lo, hi), axis=1)
    out.update(x_low=x[:, lo], x_high=x[:, hi], y_low=y[:, lo], y_high=y[:, hi])
    seen = fitted.sees_floor(pq)
    for name in out:
        if name not in ("x", "y"):
            out[name] = np.where(seen if name != "covariance" else seen[:, None, None], out[name], np.nan)
    return out


# -- Gaussian counterparts --------------------------------------------------------------


def gaussian_radius(covariance, level: float = 0.95, *, nodes: int = 96) -> np.ndarray:
    """Radius of the circle around the mean that holds `level` of a 2-D Gaussian.

    The linearized counterpart of :attr:`PosteriorField.radius95` (the error ellipse's
    semi-major axis, ``UncertaintyField.radius95``, is a bound on it).

    Parameters
    ----------
    covariance : (..., 2, 2) array_like, floor units^2
    level : float
    nodes : int
        Quadrature nodes over a quarter turn.

    Returns
    -------
    (...) ndarray, floor units
        NaN where the covariance is not finite.

    Notes
    -----
    With eigenvalues l1 >= l2 and whitened polar coordinates (rho, phi), the circle
    |x| <= r is rho <= R(phi) = r / sqrt(l1 cos^2 phi + l2 sin^2 phi), so
    P(r) = 1 - (2/pi) * int_0^{pi/2} exp(-R(phi)^2 / 2) dphi: a smooth periodic
    integrand, for which the midpoint rule converges exponentially. P(r) = level is
    solved by Newton's method from the bound sqrt(chi2_2(level) * l1), between
    which and sqrt(chi2_1(level) * l1) the root lies.

    Examples
    --------
    >>> round(float(gaussian_radius(np.eye(2))), 4)  # sqrt(chi2_2(0.95))
    2.4477
    >>> round(float(gaussian_radius(np.diag([1.0, 1e-12]))), 3)  # 1-D: 1.96
    1.96
    """
    alpha = _check_level(level)
    C = np.asarray(covariance, dtype=float)
    if C.shape[-2:] != (2, 2):
        raise InputError(f"covariance must have shape (..., 2, 2), got {C.shape}")
    a, b, c = C[..., 0, 0], 0.5 * (C[..., 0, 1] + C[..., 1, 0]), C[..., 1, 1]
    finite = np.isfinite(a) & np.isfinite(b) & np.isfinite(c)
    a, b, c = (np.where(finite, v, 1.0) for v in (a, b, c))
    mean, half = 0.5 * (a + c), np.hypot(0.5 * (a - c), b)
    l1, l2 = mean + half, np.maximum(mean - half, 0.0)
    l1 = np.where(l1 > 0, l1, 1.0)
    phi = (np.arange(nodes) + 0.5) * (0.5 * np.pi / nodes)
    # R^2 = r^2 / l1 * g(phi), g = 1 / (cos^2 + (l2/l1) sin^2); work in s = r^2 / l1.
    ratio = (l2 / l1)[..., None]
    g = 1.0 / (np.cos(phi) ** 2 + ratio * np.sin(phi) ** 2)
    s = np.full(l1.shape, -2.0 * math.log(alpha))  # chi2_2 quantile: the upper end
    for _ in range(30):
        e = np.exp(-0.5 * s[..., None] * g)
        tail = e.mean(axis=-1)  # (2/pi) * integral = mean over the nodes
        slope = 0.5 * (g * e).mean(axis=-1)  # -d tail / d s
        step = (tail - alpha) / slope
        s = s + step
        if np.all(np.abs(step) <= 1e-13 * s):
            break
    radius = np.sqrt(s * l1)
    return np.where(finite, radius, np.nan)[()]


# -- sampling ----------------------------------------------------------------------------


def _check_count(value, name: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise InputError(f"{name} must be a whole number, got {value!r}")
    if value < minimum:
        raise InputError(f"{name} must be at least {minimum}, got {value}")
    return int(value)


def sample_posterior(fit: FitResult, *, n_walkers: int = 32, n_steps: int | None = None,
                     seed=0, max_steps: int = MAX_STEPS, progress: bool | None = None,
                     strict: bool = False, moves=None) -> Posterior:
    """Sample the posterior of the eight parameters with emcee.

    Parameters
    ----------
    fit : FitResult
        A converged least-squares fit (:func:`floorcal.fit_points`); its
        correspondences and noise model define the likelihood, its estimate and
        covariance start the walkers.
    n_walkers : int
        Walkers of the ensemble, at least 16 (twice the number of parameters).
    n_steps : int, optional
        Steps per walker. Default: run until the chain after burn-in is at least 50
        autocorrelation times long and their estimate has settled (checked every 500
        steps), at most `max_steps`.
    seed : {int, numpy.random.Generator}
        Seeds the walkers' start and the sampler: the same seed, the same samples.
    max_steps : int
        Cap on the steps of the adaptive run.
    progress : bool, optional
        A progress bar on stderr. Default: only when the run looks like taking more than
        5 s and stderr is a terminal.
    strict : bool
        Raise :class:`~floorcal.ChainTooShortError` instead of warning when the chain is
        shorter than 50 autocorrelation times.
    moves : emcee move(s), optional
        emcee's proposal moves. Default: differential evolution (``emcee.moves.DEMove``),
        whose autocorrelation time on these posteriors is about a third of the stretch
        move's (benchmarks/bench_posterior.py).

    Returns
    -------
    Posterior

    Notes
    -----
    The likelihood is the fit's noise model with Gaussian noise:

    - pixel noise (``fit.model == "pixel"``): p_i ~ N(f(theta, x_i), s^2 Cp_i);
    - floor noise: x_i ~ N(f^-1(theta, p_i), s^2 Cf_i);
    - both: p_i ~ N(f(theta, x_i), s^2 (Cp_i + A_i Cf_i A_i^T)) with A_i = df/dx at
      x_i: the unknown true floor points integrated out to first order (their
      log-determinant term is kept, so this is a marginal likelihood, not the fit's
      profile one; the two differ by O(sigma_floor^2 * curvature) per point).

    Robust fits (Huber, Cauchy) use this Gaussian likelihood on their inliers (the
    outliers they flag are left out, as in their covariance), and the chain starts from
    its mode, the linear fit to the inliers (the returned posterior's ``fit``).

    The prior is flat in the normalized parameters theta_n: the entries of the map's
    matrix in coordinates where the floor points and the pixels have their centroid at 0
    and a mean distance sqrt(2) from it (Hartley's normalization), scaled so that the
    depth of the floor points' centroid is 1; it is restricted to the maps that keep
    every used floor point in front of the camera (and, for floor noise, every pixel on
    the floor's side of the horizon). A prior flat in the paper's own a1 .. b instead
    would be improper whenever the floor origin lies far from the points (a robot's
    origin under its camera): the likelihood stays nearly constant as the matrix entry
    fixed to 1 becomes negligible (H[2, 2] -> 0 relative to the rest), and the walkers
    drift off to infinity along it. Normalized, every direction is bounded by the data.
    The two priors agree to first order where the posterior is Gaussian.

    When the fit fixed the noise (``fit.scale_estimated`` False), s is
    ``fit.noise_scale``. When it estimated it, s is free with Jeffreys' prior 1/s,
    integrated out analytically: the posterior is proportional to S(theta)^(-N) for N
    points with 2N residuals (S the sum of squared normalized residuals at s = 1), and a
    draw of s given each sample is returned (s^2 = S / chi-square with 2N degrees of
    freedom).

    The walkers start from the Laplace approximation of the fit (its estimate and
    covariance, carried to theta_n) and move in whitened parameters u, theta_n =
    theta_n_hat + B u with B B^T that covariance. Burn-in is 2 autocorrelation times
    (the longest over the parameters), thinning half the shortest. A chain shorter than
    50 autocorrelation times after
    burn-in warns with :class:`~floorcal.ChainTooShortWarning`.

    Raises
    ------
    InputError
        Not a FitResult; a fit that did not converge (its estimate is more than a
        standard deviation from the posterior's mode) or has no finite covariance;
        fewer than 16 walkers; zero or negative steps.
    ChainTooShortError
        With ``strict=True``, when the chain is too short.

    Examples
    --------
    >>> from floorcal import exact_map, fit_points, worked_example
    >>> truth = exact_map(worked_example().quad, frame=(176, 144))
    >>> xy = np.array([[x, y] for x in range(50, 200, 30) for y in range(-60, 61, 30)], float)
    >>> pq = truth.to_image(xy) + np.random.default_rng(0).normal(0, 0.5, (len(xy), 2))
    >>> post = sample_posterior(fit_points(xy, pq, sigma_px=0.5), n_steps=3000, seed=1)
    >>> post.samples.shape[1], post.converged
    (8, True)
    >>> bool(np.all(np.abs(post.std / post.fit.std - 1) < 0.15))
    True
    """
    import emcee

    _check_fit(fit)
    fit = _gaussian_fit(fit)
    n_walkers = _check_count(n_walkers, "n_walkers", 2 * NDIM)
    if n_steps is not None:
        n_steps = _check_count(n_steps, "n_steps", 1)
    max_steps = _check_count(max_steps, "max_steps", 1)
    logpost = _LogPosterior(fit)
    offset = _mode_offset(logpost)
    if not offset <= _MAX_MODE_OFFSET:
        raise InputError(
            f"the fit did not converge: its estimate lies {offset:.3g} standard deviations from "
            "the likelihood's maximum (after "
            f"{fit.convergence.iterations} iterations); refit before sampling"
        )
    if isinstance(seed, np.random.Generator):
        seed_value = int(seed.integers(2**32 - 1))
    elif isinstance(seed, (int, np.integer)) and not isinstance(seed, bool) and seed >= 0:
        seed_value = int(seed)
    else:
        raise InputError(f"seed must be an integer >= 0 or a numpy.random.Generator, got {seed!r}")
    init_rng = np.random.default_rng(seed_value)
    start = init_rng.standard_normal((n_walkers, NDIM))
    lp0 = logpost(start)
    for _ in range(100):
        bad = ~np.isfinite(lp0)
        if not bad.any():
            break
        start[bad] = 0.5 * init_rng.standard_normal((int(bad.sum()), NDIM))
        lp0[bad] = logpost(start[bad])
    if moves is None:
        moves = emcee.moves.DEMove()
    sampler = emcee.EnsembleSampler(n_walkers, NDIM, logpost, vectorize=True, moves=moves)
    sampler.random_state = np.random.RandomState(seed_value % 2**32).get_state()

    total = n_steps if n_steps is not None else max_steps
    began = time.perf_counter()
    bar = None
    show = progress
    start_state = emcee.State(start, log_prob=lp0)
    done = 0
    old_tau = None
    try:
        if show:
            bar = _progress_bar(total)
        for _ in sampler.sample(start_state, iterations=total, store=True):
            done += 1
            if bar is not None:
                bar.update(1)
            if done == 100 and show is None and sys.stderr.isatty():
                expected = (time.perf_counter() - began) / 100 * min(total, 20 * _CHECK_EVERY)
                if expected > _PROGRESS_AFTER_S:
                    bar = _progress_bar(total, initial=done)
            if n_steps is None and done % _CHECK_EVERY == 0:
                tau = _autocorr_time(sampler.get_chain())
                burn, _ = _burn_and_thin(tau)
                enough = done - burn >= MIN_TAU_MULTIPLE * np.max(tau)
                settled = old_tau is not None and np.all(np.abs(old_tau - tau) < _TAU_RTOL * tau)
                old_tau = tau
                if enough and settled:
                    break
    finally:
        if bar is not None:
            bar.close()
    elapsed = time.perf_counter() - began

    chain = sampler.get_chain()
    steps = chain.shape[0]
    tau = _autocorr_time(chain)
    burn, thin = _burn_and_thin(tau)
    burn = min(burn, steps - 1)
    converged = bool(np.isfinite(tau).all() and steps - burn >= MIN_TAU_MULTIPLE * np.max(tau))
    if not converged:
        needed = int(math.ceil((MIN_TAU_MULTIPLE + BURN_IN_TAUS) * np.max(tau))) if np.isfinite(tau).all() else None
        message = (f"the chain ({steps} steps) is shorter than {MIN_TAU_MULTIPLE} autocorrelation times "
                   f"after burn-in (tau up to {np.max(tau):.1f} steps): its intervals are unreliable; "
                   + (f"run at least {needed} steps" if needed else "run a longer chain"))
        if strict:
            raise ChainTooShortError(message, tau)
        warnings.warn(message, ChainTooShortWarning, stacklevel=2)
    u = sampler.get_chain(discard=burn, thin=thin, flat=True)
    log_prob = sampler.get_log_prob(discard=burn, thin=thin, flat=True)
    samples_n = logpost.from_whitened(u)
    samples = logpost.to_paper(samples_n)
    noise_samples = None
    if logpost.free_scale:
        S, _ = logpost.chi2(samples_n)
        chi2 = np.random.default_rng(seed_value + 1).chisquare(2 * logpost.n, size=len(S))
        noise_samples = np.sqrt(S / chi2)
    return Posterior(fit, samples, log_prob, noise_samples, sampler.acceptance_fraction.copy(), tau,
                     n_walkers, steps, burn, thin, converged,
                     "marginal" if logpost.free_scale else "fixed", seed_value, elapsed, logpost, samples_n)


def _progress_bar(total: int, initial: int = 0):
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc="floorcal mcmc", unit="step", file=sys.stderr,
                leave=False)


