"""The emcee posterior: its likelihood against the fit's, agreement with the linearized
covariance in the near-linear regime, the floor posteriors and their honesty near the
horizon, diagnostics, bad input."""

import dataclasses
import json
import math

import numpy as np
import pytest

from floorcal import (
    ChainTooShortError,
    ChainTooShortWarning,
    InputError,
    Posterior,
    ProjectiveMap,
    fit_points,
    gaussian_radius,
    sample_posterior,
)
from floorcal.posterior import _floor_of_samples, _LogPosterior
from floorcal.synthetic import Camera

CAMERA = Camera(height=100.0, pitch_deg=40.0, focal_px=500.0, size=(640, 480))
FRAME = (640, 480)
# Log-likelihood differences of the pixel and floor models are the fit's own to rounding:
# both are sums of ~100 squared residuals of size ~1, in float64.
ATOL_LOGP = 1e-8
# The errors-in-variables likelihood integrates the true floor points out to first order
# at the measured points; the fit's Laplace marginal does so at the profiled points. On
# posterior draws (residuals of a few sigma) they differ by O(sigma_floor^2 * curvature)
# per point: measured 0.05 over 100 points.
ATOL_LOGP_BOTH = 0.3


def scene(n=100, sigma_px=0.5, sigma_floor=None, rng=1):
    """n floor points spread over the view of CAMERA, measured with noise."""
    rng = np.random.default_rng(rng)
    H = CAMERA.floor_map()
    xy = np.column_stack([rng.uniform(100, 400, 40 * n), rng.uniform(-150, 150, 40 * n)])
    pq = H.to_image(xy)
    inside = (pq[:, 0] > 0) & (pq[:, 0] < 640) & (pq[:, 1] > 0) & (pq[:, 1] < 480)
    xy, pq = xy[inside][:n], pq[inside][:n]
    measured_pq = pq + rng.normal(0, sigma_px or 0.0, pq.shape)
    measured_xy = xy + rng.normal(0, sigma_floor or 0.0, xy.shape)
    return H, xy, measured_xy, measured_pq


@pytest.fixture(scope="module")
def pixel_fit():
    _, _, xy, pq = scene(sigma_px=0.5)
    return fit_points(xy, pq, sigma_px=0.5)


@pytest.fixture(scope="module")
def pixel_posterior(pixel_fit):
    return sample_posterior(pixel_fit, n_steps=3000, seed=7)


# -- the likelihood ----------------------------------------------------------------------


@pytest.mark.parametrize("noise", [dict(sigma_px=0.5), dict(sigma_floor=1.0)])
def test_log_posterior_is_the_fits_log_likelihood(noise):
    _, _, xy, pq = scene(sigma_px=0.5, sigma_floor=noise.get("sigma_floor"))
    fit = fit_points(xy, pq, **noise)
    logpost = _LogPosterior(fit)
    theta = logpost.to_paper(logpost.from_whitened(np.random.default_rng(3).normal(size=(16, 8))))
    mine = logpost.of_parameters(theta)
    theirs = fit.log_likelihood(theta)
    np.testing.assert_allclose(mine - mine[0], theirs - theirs[0], atol=ATOL_LOGP)


def test_errors_in_variables_likelihood_is_the_laplace_marginal():
    _, _, xy, pq = scene(sigma_px=0.5, sigma_floor=1.0)
    fit = fit_points(xy, pq, sigma_px=0.5, sigma_floor=1.0)
    logpost = _LogPosterior(fit)
    theta = logpost.to_paper(logpost.from_whitened(np.random.default_rng(4).normal(size=(16, 8))))
    mine = logpost.of_parameters(theta)
    theirs = fit.log_likelihood(theta, nuisance="marginal")
    profile = fit.log_likelihood(theta, nuisance="profile")
    np.testing.assert_allclose(mine - mine[0], theirs - theirs[0], atol=ATOL_LOGP_BOTH)
    # The Jacobian term matters: without it the two would differ by more.
    assert np.ptp((theirs - profile) - (theirs - profile)[0]) > 2 * ATOL_LOGP_BOTH


def test_free_noise_scale_is_marginalized_with_jeffreys_prior():
    _, _, xy, pq = scene(sigma_px=0.5)
    fit = fit_points(xy, pq)  # no noise stated: one unknown pixel sigma
    assert fit.scale_estimated
    logpost = _LogPosterior(fit)
    theta = logpost.to_paper(logpost.from_whitened(np.random.default_rng(5).normal(size=(8, 8))))
    S = fit.cost(theta) * fit.noise_scale**2  # the residual sum at unit scale
    expected = -len(xy) * np.log(S)  # integral of s^-1 s^-2N exp(-S / 2 s^2) ds
    got = logpost.of_parameters(theta)
    np.testing.assert_allclose(got - got[0], expected - expected[0], atol=ATOL_LOGP)


def test_maps_that_put_points_behind_the_camera_have_zero_posterior(pixel_fit):
    logpost = _LogPosterior(pixel_fit)
    theta = pixel_fit.map.as_vector().copy()
    theta[6] = -1.0 / 150.0  # depth a*x + 1 < 0 for the points beyond x = 150
    assert logpost.of_parameters(theta[None])[0] == -np.inf


# -- agreement with the linearized covariance (near-linear regime) -------------------------


def test_posterior_agrees_with_linearized_covariance(pixel_fit, pixel_posterior):
    post = pixel_posterior
    assert post.samples.shape[1] == 8 and post.n_samples > 1000
    # 100 well-spread points, 0.5 px: the posterior is Gaussian to first order, so its
    # standard deviations are the linearized ones; Monte Carlo error with > 2000
    # effective samples is ~1.5%; the issue asks for 10%.
    np.testing.assert_allclose(post.std, pixel_fit.std, rtol=0.10)
    assert np.all(np.abs(post.mean - pixel_fit.map.as_vector()) < 0.15 * pixel_fit.std)
    pixels = np.array([[320.0, 240.0], [50.0, 450.0], [600.0, 30.0], [320.0, 10.0]])
    C_mcmc = post.floor_covariance(pixels)
    C_lin = pixel_fit.floor_covariance(pixels)
    np.testing.assert_allclose(np.sqrt(C_mcmc[:, [0, 1], [0, 1]]), np.sqrt(C_lin[:, [0, 1], [0, 1]]), rtol=0.10)


def test_field_has_the_outputs_of_the_linearized_field(pixel_fit, pixel_posterior):
    field = pixel_posterior.uncertainty_field(FRAME, step=80)
    linear = pixel_fit.uncertainty_field(FRAME, step=80)
    for name in ("grid", "covariance", "std_x", "std_y", "radius95"):
        assert getattr(field, name).shape == getattr(linear, name).shape
    np.testing.assert_array_equal(field.grid, linear.grid)
    np.testing.assert_allclose(field.std_x, linear.std_x, rtol=0.10)
    np.testing.assert_allclose(field.std_y, linear.std_y, rtol=0.10)
    # The same quantity: the 95% circle around the estimate, MCMC and Gaussian.
    np.testing.assert_allclose(field.radius95, gaussian_radius(linear.covariance), rtol=0.10)
    # The ellipse's semi-major axis bounds the circle: 1 to 1.25 times it.
    ratio = linear.radius95 / gaussian_radius(linear.covariance)
    assert np.all((ratio >= 1 - 1e-9) & (ratio <= np.sqrt(-2 * np.log(0.05)) / 1.959963984540054 + 1e-9))
    assert not field.radius95.flags.writeable


def test_radius_holds_95_percent_of_the_floor_points(pixel_posterior):
    pixels = np.array([[320.0, 240.0], [100.0, 20.0]])
    interval = pixel_posterior.floor_interval(pixels)
    points = pixel_posterior.floor_points(pixels)
    assert points.shape == (pixel_posterior.n_samples, 2, 2)
    estimate = pixel_posterior.fit.map.to_floor(pixels)
    inside = np.linalg.norm(points - estimate, axis=-1) <= interval["radius"]
    np.testing.assert_allclose(inside.mean(axis=0), 0.95, atol=1.0 / pixel_posterior.n_samples + 1e-12)
    below = points[..., 0] < interval["x_low"]
    np.testing.assert_allclose(below.mean(axis=0), 0.025, atol=1.0 / pixel_posterior.n_samples + 1e-12)


def test_intervals_and_summary(pixel_fit, pixel_posterior):
    bounds = pixel_posterior.intervals(0.95)
    assert bounds.shape == (8, 3)
    assert np.all(bounds[:, 0] < bounds[:, 1]) and np.all(bounds[:, 1] < bounds[:, 2])
    # Gaussian to first order: the 95% interval is +-1.96 sigma, to Monte Carlo error.
    np.testing.assert_allclose((bounds[:, 2] - bounds[:, 0]) / 2, 1.96 * pixel_fit.std, rtol=0.12)
    summary = pixel_posterior.summary()
    json.dumps(summary, allow_nan=False)
    assert summary["converged"] and 0.15 < summary["acceptance_fraction"] < 0.6
    assert set(summary["parameters"]) == {"a1", "b1", "c1", "a2", "b2", "c2", "a", "b"}
    assert "noise_scale" not in summary and pixel_posterior.noise == "fixed"
    text = pixel_posterior.format("cm")
    assert "px/cm" in text and "acceptance fraction" in text


def test_diagnostics(pixel_posterior):
    post = pixel_posterior
    assert post.acceptance_fraction.shape == (32,)
    assert post.autocorr_time.shape == (8,) and np.all(post.autocorr_time > 1)
    assert post.converged and post.n_steps - post.burn_in >= 50 * post.autocorr_time.max()
    assert post.burn_in == math.ceil(2 * post.autocorr_time.max())
    np.testing.assert_allclose(post.effective_samples, 32 * (3000 - post.burn_in) / post.autocorr_time)


def test_seeded_runs_repeat(pixel_fit):
    a = sample_posterior(pixel_fit, n_steps=1500, seed=11, strict=False)
    b = sample_posterior(pixel_fit, n_steps=1500, seed=11)
    c = sample_posterior(pixel_fit, n_steps=1500, seed=12)
    np.testing.assert_array_equal(a.samples, b.samples)
    assert not np.array_equal(a.samples, c.samples)


def test_adaptive_length_reaches_fifty_autocorrelation_times(pixel_fit):
    post = sample_posterior(pixel_fit, seed=3)
    assert post.converged
    assert post.n_steps - post.burn_in >= 50 * post.autocorr_time.max()
    assert post.n_steps % 500 == 0 and post.n_steps < 20_000


def test_unknown_noise_scale_has_a_posterior():
    _, _, xy, pq = scene(sigma_px=0.5, rng=8)
    fit = fit_points(xy, pq)
    post = sample_posterior(fit, n_steps=2500, seed=2)
    assert post.noise == "marginal"
    s = post.noise_scale_samples
    # 200 residuals: the noise scale is known to ~5%; its truth is 0.5 px.
    lo, hi = np.quantile(s, [0.005, 0.995])
    assert lo < 0.5 < hi and hi - lo < 0.2
    # The marginal posterior of the parameters is a Student t with 192 degrees of
    # freedom around the fit: standard deviations as linearized, within 10%.
    np.testing.assert_allclose(post.std, fit.std, rtol=0.10)


def test_robust_fit_samples_its_inliers():
    H, _, xy, pq = scene(sigma_px=0.5, rng=9)
    pq = pq.copy()
    pq[:10] += 40.0  # gross outliers
    fit = fit_points(xy, pq, sigma_px=0.5, loss="cauchy")
    assert fit.n_inliers == 90
    post = sample_posterior(fit, n_steps=2500, seed=1)
    # The Gaussian posterior of the 90 inliers: spread as the fit's covariance, which is
    # the inliers' divided by the loss's efficiency 0.95 (variance).
    np.testing.assert_allclose(post.std, fit.std * np.sqrt(0.95), rtol=0.12)


def test_a_photos_robust_fit_is_sampled_from_its_inliers_mode():
    # The bundled tiles photo: the Cauchy estimate lies 1.13 sd from the mode of its
    # inliers' Gaussian likelihood, which the mode check refused before the chain
    # started from the inliers' linear fit.
    from floorcal import calibrate_image
    from floorcal.datasets import data_path

    robust = calibrate_image(data_path("examples", "tiles.jpg"), "30cm").fit
    post = sample_posterior(robust, n_steps=1500, seed=2)
    assert post.fit.loss == "linear" and post.fit.correspondences.n == robust.n_inliers
    low, median, high = post.intervals(0.95).T
    # The chain is centred on the mode it started from (measured within 0.03 sd; the
    # medians of about 2000 independent samples scatter by 0.02), and the robust
    # estimate lies within the 95% intervals (measured 0.03-0.33 sd from the medians).
    assert np.all(np.abs(median - post.fit.map.as_vector()) < 0.1 * post.std)
    assert np.all((low <= robust.map.as_vector()) & (robust.map.as_vector() <= high))


# -- honesty near the horizon ----------------------------------------------------------


def test_floor_points_beyond_the_horizon_are_infinite():
    H = CAMERA.floor_map()
    A, B, C = H.horizon()
    p = 320.0
    q_horizon = -(A * p + C) / B
    below, above = [p, q_horizon + 5.0], [p, q_horizon - 5.0]
    x, y = _floor_of_samples(H.as_vector()[None], H.front, np.array([below, above, [300.0, 400.0]]))
    np.testing.assert_allclose(np.column_stack([x[[0, 2], 0], y[[0, 2], 0]]), H.to_floor(np.array([below, [300.0, 400.0]])),
                               rtol=1e-12)
    assert x[1, 0] == np.inf  # the floor point left for infinity forward
    # As the pixel approaches the horizon from below its floor point goes out to +inf.
    assert H.to_floor(np.array([p, q_horizon + 0.01]))[0] > 1e5


def test_near_the_horizon_the_field_counts_samples_that_see_no_floor():
    # Few points, all close by: the horizon is barely known.
    rng = np.random.default_rng(21)
    H = CAMERA.floor_map()
    xy = np.array([[x, y] for x in (100.0, 130.0, 160.0) for y in (-30.0, 0.0, 30.0)])
    pq = H.to_image(xy) + rng.normal(0, 1.0, (9, 2))
    fit = fit_points(xy, pq, sigma_px=1.0)
    post = sample_posterior(fit, n_steps=3000, seed=5)
    A, B, C = fit.map.horizon()
    q_h = -(A * 320.0 + C) / B
    pixels = np.array([[320.0, q_h + d] for d in (2.0, 10.0, 40.0, 300.0)])
    interval = post.floor_interval(pixels)
    beyond = interval["beyond_horizon"]
    assert beyond[0] > 0.05 and beyond[-1] == 0.0
    assert np.all(np.diff(beyond) <= 0)
    assert interval["radius"][0] == np.inf and interval["x_high"][0] == np.inf
    cov = post.floor_covariance(pixels)
    assert cov[0, 0, 0] == np.inf and np.isfinite(cov[-1]).all()
    # The long tail is one-sided: away from the camera the interval reaches much further.
    far_side = interval["x_high"] - interval["x"]
    near_side = interval["x"] - interval["x_low"]
    finite = np.isfinite(far_side)
    assert np.all(far_side[finite][:-1] > 1.3 * near_side[finite][:-1])
    field = post.uncertainty_field(FRAME, step=160)
    assert np.isnan(field.radius95[~fit.map.sees_floor(field.grid)]).all()


# -- bad input --------------------------------------------------------------------------


def test_bad_input(pixel_fit):
    with pytest.raises(InputError, match="needs a FitResult"):
        sample_posterior(pixel_fit.map)
    with pytest.raises(InputError, match="n_walkers must be at least 16"):
        sample_posterior(pixel_fit, n_walkers=10)
    for steps in (0, -5):
        with pytest.raises(InputError, match="n_steps must be at least 1"):
            sample_posterior(pixel_fit, n_steps=steps)
    with pytest.raises(InputError, match="whole number"):
        sample_posterior(pixel_fit, n_steps=100.5)
    with pytest.raises(InputError, match="seed must be"):
        sample_posterior(pixel_fit, n_steps=100, seed=-1)
    with pytest.raises(InputError, match="level"):
        gaussian_radius(np.eye(2), 1.5)


def test_a_fit_that_did_not_converge_is_refused(pixel_fit):
    shifted = ProjectiveMap.from_vector(pixel_fit.map.as_vector() + 3 * pixel_fit.std)
    stale = dataclasses.replace(pixel_fit, map=shifted)
    with pytest.raises(InputError, match="did not converge"):
        sample_posterior(stale, n_steps=100)


def test_four_points_with_unknown_noise_have_no_posterior():
    H = CAMERA.floor_map()
    xy = np.array([[100.0, -50.0], [100.0, 50.0], [300.0, -100.0], [300.0, 100.0]])
    fit = fit_points(xy, H.to_image(xy))
    with pytest.raises(InputError, match="no finite covariance"):
        sample_posterior(fit)


def test_short_chain_warns_or_raises(pixel_fit):
    with pytest.warns(ChainTooShortWarning, match="shorter than 50 autocorrelation times"):
        post = sample_posterior(pixel_fit, n_steps=300, seed=1)
    assert isinstance(post, Posterior) and not post.converged
    with pytest.raises(ChainTooShortError) as info:
        sample_posterior(pixel_fit, n_steps=300, seed=1, strict=True)
    assert info.value.tau.shape == (8,)


def test_progress_bar_on_request(pixel_fit, capsys):
    sample_posterior(pixel_fit, n_steps=1500, seed=1, progress=True)
    captured = capsys.readouterr()
    assert "floorcal mcmc" in captured.err and captured.out == ""


# -- the Gaussian circle -----------------------------------------------------------------


def test_gaussian_radius_against_monte_carlo():
    rng = np.random.default_rng(0)
    covs = []
    for ratio, angle in ((1.0, 0.0), (0.3, 0.4), (0.01, 1.2), (1e-6, 2.0)):
        R = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
        covs.append(R @ np.diag([4.0, 4.0 * ratio]) @ R.T)
    radius = gaussian_radius(np.array(covs))
    for C, r in zip(covs, radius):
        draws = rng.multivariate_normal([0, 0], C, size=400_000)
        # Binomial standard error of the share at 400k draws: 3.4e-4.
        assert abs(np.mean(np.linalg.norm(draws, axis=1) <= r) - 0.95) < 1.5e-3
    assert np.isnan(gaussian_radius(np.full((2, 2), np.nan)))


# -- calibration (a small version of benchmarks/bench_posterior_coverage.py) ----------------


@pytest.mark.slow
def test_credible_intervals_cover_the_truth_near_the_horizon():
    from floorcal.compare import HORIZON_CAMERA, horizon_scene

    truth = HORIZON_CAMERA.floor_map()
    # Pixels 4 and 11 rows below the horizon, seeing the floor 40 and 15 m away (the
    # calibration reaches 2.1 m): floor errors of ~20% and ~7% of the distance.
    far_floor = np.array([[4000.0, 0.0], [1500.0, 0.0]])
    pixels = truth.to_image(far_floor)
    inside, tails = [], []
    for trial in range(25):
        fit = fit_points_of(horizon_scene(rng=500 + trial))
        post = sample_posterior(fit, n_steps=2500, seed=trial)  # tau ~ 27: 90 tau
        interval = post.floor_interval(pixels)
        inside.append((interval["x_low"] <= far_floor[:, 0]) & (far_floor[:, 0] <= interval["x_high"]))
        tails.append((interval["x_high"] - interval["x"]) / (interval["x"] - interval["x_low"]))
    coverage = np.mean(inside)
    # 50 pixel-trials: a true 95% coverage falls below 84% with odds under 1e-3 (binomial,
    # 9 or more misses of 50), and under 1% counting the two pixels of a trial as one.
    assert 0.84 <= coverage <= 1.0
    # The posterior of the 40 m point is skewed away from the camera (a ratio u / w whose
    # denominator is 20% uncertain): its far reach is well beyond its near reach.
    assert np.median(np.array(tails)[:, 0]) > 1.3


def fit_points_of(scene):
    from floorcal import fit_map

    return fit_map(scene.correspondences)
