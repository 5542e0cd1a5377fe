"""The least-squares fit: exact data, the covariance against the Cramer-Rao bound and
against Monte Carlo, the three noise models, robustness, bad input."""

import math

import numpy as np
import pytest
from scipy import integrate

from floorcal import (
    ConvergenceError,
    DegenerateGeometryError,
    InputError,
    ProjectiveMap,
    exact_map,
    four_point_map,
)
from floorcal.correspondences import Correspondences
from floorcal.fields import frame_grid
from floorcal.fit import (
    CAUCHY_C,
    CHI2_95,
    HUBER_K,
    OUTLIER_CHI2,
    STEP_TOL,
    FitResult,
    _Problem,
    _sample_maps,
    cramer_rao_bound,
    error_ellipse,
    fit_map,
    fit_points,
)
from floorcal.synthetic import Camera

# Exact data give the map to rounding: parameters agree to this relative error
# (normalized coordinates keep ~1e-12 of the 1e-16 digits over N = 25..200 points).
RTOL_EXACT = 1e-8
# Covariances computed two ways (fit at the truth, the bound) agree to rounding.
RTOL_COV = 1e-6
# Finite-difference derivatives with relative steps of 1e-6 are good to ~1e-6.
RTOL_FD = 1e-4

SETTINGS = [
    dict(sigma_px=0.5),
    dict(sigma_floor=1.0),
    dict(sigma_px=0.5, sigma_floor=1.0),
]


def parameter_derivative(theta: np.ndarray, function) -> np.ndarray:
    """d function(map) / d theta (rows: the function's outputs) by central differences."""
    columns = []
    for k in range(8):
        h = 1e-6 * max(abs(theta[k]), 1e-3)
        up, down = theta.copy(), theta.copy()
        up[k] += h
        down[k] -= h
        columns.append((function(ProjectiveMap.from_vector(up)) - function(ProjectiveMap.from_vector(down))) / (2 * h))
    return np.column_stack(columns)


def floor_grid(H: ProjectiveMap, frame, spacing: float | None = None, margin: float = 0.1,
               count: int = 40):
    """A square floor grid of `spacing` (default: about `count` points), the points the
    frame sees (lower 90%)."""
    P, Q = frame
    corners = H.to_floor(np.array([[0, Q * margin], [P, Q * margin], [P, Q], [0, Q]], float))
    if spacing is None:
        x, y = corners.T
        area = 0.5 * abs(np.dot(x, np.roll(y, 1)) - np.dot(y, np.roll(x, 1)))
        spacing = math.sqrt(area / count)
    lo, hi = corners.min(axis=0), corners.max(axis=0)
    xs = np.arange(np.floor(lo[0] / spacing) * spacing, hi[0] + spacing, spacing)
    ys = np.arange(np.floor(lo[1] / spacing) * spacing, hi[1] + spacing, spacing)
    xy = np.array([[x, y] for x in xs for y in ys])
    pq = H.to_image(xy)
    inside = (pq[:, 0] >= 0) & (pq[:, 0] <= P) & (pq[:, 1] >= Q * margin) & (pq[:, 1] <= Q)
    return xy[inside]


@pytest.fixture(scope="module")
def scene(trikol_map, trikol):
    """The worked example's camera and a 15 cm floor grid in its view (~70 points)."""
    xy = floor_grid(trikol_map, trikol.frame, 15.0)
    return trikol_map, xy, trikol_map.to_image(xy), trikol.frame


def test_exact_data_give_the_map_for_every_model_and_loss(camera_maps):
    for camera, H in camera_maps[:6]:
        xy = floor_grid(H, camera.size)
        pq = H.to_image(xy)
        for kwargs in [{}, *SETTINGS]:
            for loss in ("linear", "huber", "cauchy"):
                fit = fit_points(xy, pq, loss=loss, **kwargs)
                np.testing.assert_allclose(fit.map.as_vector(), H.as_vector(), rtol=RTOL_EXACT,
                                           atol=1e-12)
                assert fit.map.front == H.front
                assert fit.inliers.all()
                np.testing.assert_allclose(fit.residuals_px, 0.0, atol=1e-6)


def test_four_points_are_interpolated_and_the_covariance_is_the_exact_propagation(trikol, trikol_map):
    quad, frame = trikol.quad, trikol.frame
    pixels = trikol_map.to_image(quad)
    fit = fit_points(quad, pixels, sigma_floor=1.0)
    np.testing.assert_allclose(fit.map.as_vector(), four_point_map(quad, pixels).as_vector(), rtol=1e-10)
    # With four points the map is a function of the eight vertex coordinates: its
    # covariance is J^-1 Cov J^-T, J the finite-difference Jacobian of that function.
    J = np.empty((8, 8))
    step = 1e-4
    for k in range(8):
        delta = np.zeros(8)
        delta[k] = step
        plus = exact_map(quad + delta.reshape(4, 2), frame=frame).as_vector()
        minus = exact_map(quad - delta.reshape(4, 2), frame=frame).as_vector()
        J[:, k] = (plus - minus) / (2 * step)
    np.testing.assert_allclose(fit.covariance, J @ J.T, rtol=RTOL_FD, atol=1e-14)
    # With no noise stated and no redundancy, the scale is unknown: no covariance.
    unknown = fit_points(quad, pixels)
    assert math.isnan(unknown.noise_scale) and np.isnan(unknown.covariance).all()


@pytest.mark.parametrize("kwargs", SETTINGS)
def test_covariance_at_the_truth_is_the_cramer_rao_bound(scene, kwargs):
    H, xy, pq, frame = scene
    fit = fit_points(xy, pq, **kwargs)
    bound = cramer_rao_bound(H, xy, **kwargs)
    np.testing.assert_allclose(fit.covariance, bound.covariance, rtol=RTOL_COV,
                               atol=RTOL_COV * np.sqrt(np.outer(bound.std, bound.std)).min())
    pixels = np.array([[10.0, 30.0], [88.0, 72.0], [170.0, 140.0]])
    np.testing.assert_allclose(fit.floor_covariance(pixels), bound.floor_covariance(pixels), rtol=RTOL_COV)


def test_cramer_rao_bound_against_finite_differences(scene):
    """F = sum J^T (Cp + A Cf A^T)^-1 J with J, A by finite differences of to_image."""
    H, xy, pq, frame = scene
    sp, sf = 0.5, 1.0
    theta = H.as_vector()
    F = np.zeros((8, 8))
    for x, p in zip(xy, pq):
        J = parameter_derivative(theta, lambda H_: H_.to_image(x))
        A = np.column_stack([(H.to_image(x + d) - H.to_image(x - d)) / 2e-4 for d in np.eye(2) * 1e-4])
        F += J.T @ np.linalg.inv(sp**2 * np.eye(2) + sf**2 * A @ A.T) @ J
    bound = cramer_rao_bound(H, xy, sigma_px=sp, sigma_floor=sf)
    np.testing.assert_allclose(bound.covariance, np.linalg.inv(F), rtol=RTOL_FD, atol=1e-14)


def test_floor_covariance_is_the_propagation_of_the_parameter_covariance(scene):
    H, xy, pq, frame = scene
    rng = np.random.default_rng(3)
    fit = fit_points(xy + rng.normal(0, 1.0, xy.shape), pq + rng.normal(0, 0.5, pq.shape),
                     sigma_px=0.5, sigma_floor=1.0)
    theta = fit.map.as_vector()
    pixels = np.array([[20.0, 40.0], [88.0, 72.0], [150.0, 130.0]])
    for pixel, C in zip(pixels, fit.floor_covariance(pixels)):
        G = parameter_derivative(theta, lambda H_: H_.to_floor(pixel))
        np.testing.assert_allclose(C, G @ fit.covariance @ G.T, rtol=RTOL_FD)
    # Beyond the horizon there is no floor point, hence no covariance.
    assert np.isnan(fit.floor_covariance([88.0, -200.0])).all()


def test_fit_is_invariant_to_the_floor_unit_and_origin(scene):
    """Metres instead of cm, origin moved: the same map, the covariance carried along."""
    H, xy, pq, frame = scene
    rng = np.random.default_rng(11)
    noisy_xy = xy + rng.normal(0, 1.0, xy.shape)
    noisy_pq = pq + rng.normal(0, 0.5, pq.shape)
    pixels = np.array([[30.0, 50.0], [120.0, 100.0]])
    cm = fit_points(noisy_xy, noisy_pq, sigma_px=0.5, sigma_floor=1.0)
    shift = np.array([300.0, -50.0])
    m = fit_points((noisy_xy + shift) / 100.0, noisy_pq, sigma_px=0.5, sigma_floor=0.01)
    np.testing.assert_allclose(m.map.to_floor(pixels) * 100.0 - shift, cm.map.to_floor(pixels), atol=1e-8)
    np.testing.assert_allclose(m.floor_covariance(pixels) * 1e4, cm.floor_covariance(pixels), rtol=1e-7)


def test_scaled_noise_scales_the_covariance_not_the_map(scene):
    H, xy, pq, frame = scene
    rng = np.random.default_rng(12)
    noisy = pq + rng.normal(0, 0.5, pq.shape)
    one = fit_points(xy, noisy, sigma_px=0.5)
    two = fit_points(xy, noisy, sigma_px=1.0)
    np.testing.assert_allclose(two.map.as_vector(), one.map.as_vector(), rtol=1e-9)
    np.testing.assert_allclose(two.covariance, 4 * one.covariance, rtol=1e-9)
    # The unknown-scale fit gives the same map and estimates sigma.
    free = fit_points(xy, noisy)
    np.testing.assert_allclose(free.map.as_vector(), one.map.as_vector(), rtol=1e-9)
    assert free.scale_estimated and 0.4 < free.noise_scale < 0.6
    np.testing.assert_allclose(free.covariance, one.covariance * (free.noise_scale / 0.5) ** 2, rtol=1e-9)
    assert free.convergence.cost == pytest.approx(2 * len(xy) - 8)


def test_per_point_covariances_weigh_the_points(scene):
    """A point with a huge covariance barely counts; 2x2 covariances equal sigmas."""
    H, xy, pq, frame = scene
    rng = np.random.default_rng(13)
    noisy = pq + rng.normal(0, 0.5, pq.shape)
    noisy[0] += [40.0, -30.0]  # a gross error on point 0...
    sigma = np.full(len(xy), 0.5)
    sigma[0] = 1e4  # ...declared as such
    weighted = fit_points(xy, noisy, sigma_px=sigma)
    without = fit_points(xy[1:], noisy[1:], sigma_px=0.5)
    # Equal to the solver's tolerance (a step of 1% of a standard deviation).
    std = np.sqrt(np.diagonal(without.floor_covariance([88.0, 72.0]))).min()
    difference = weighted.map.to_floor([[88.0, 72.0]]) - without.map.to_floor([[88.0, 72.0]])
    assert np.abs(difference).max() < 0.02 * std
    covariances = np.broadcast_to(0.25 * np.eye(2), (len(xy), 2, 2))
    a = fit_points(xy, noisy, sigma_px=covariances)
    b = fit_points(xy, noisy, sigma_px=0.5)
    np.testing.assert_allclose(a.map.as_vector(), b.map.as_vector(), rtol=1e-10)


def test_models_meet_at_their_limits(scene):
    """Both noises with one of them negligible is the fit with the other alone."""
    H, xy, pq, frame = scene
    rng = np.random.default_rng(14)
    noisy_xy, noisy_pq = xy + rng.normal(0, 1.0, xy.shape), pq + rng.normal(0, 0.5, pq.shape)
    pixel = fit_points(noisy_xy, noisy_pq, sigma_px=0.5)
    floor = fit_points(noisy_xy, noisy_pq, sigma_floor=1.0)
    both_px = fit_points(noisy_xy, noisy_pq, sigma_px=0.5, sigma_floor=1e-5)
    both_floor = fit_points(noisy_xy, noisy_pq, sigma_px=1e-6, sigma_floor=1.0)
    centre = [[88.0, 72.0]]
    std = np.sqrt(np.diagonal(pixel.floor_covariance(centre)[0])).min()
    assert np.abs(both_px.map.to_floor(centre) - pixel.map.to_floor(centre)).max() < 0.02 * std
    std = np.sqrt(np.diagonal(floor.floor_covariance(centre)[0])).min()
    assert np.abs(both_floor.map.to_floor(centre) - floor.map.to_floor(centre)).max() < 0.02 * std
    assert pixel.model == "pixel" and floor.model == "floor" and both_px.model == "both"


def test_cost_and_likelihood_are_minimal_at_the_fit(scene):
    H, xy, pq, frame = scene
    rng = np.random.default_rng(15)
    noisy_xy, noisy_pq = xy + rng.normal(0, 1.0, xy.shape), pq + rng.normal(0, 0.5, pq.shape)
    for kwargs in SETTINGS:
        fit = fit_points(noisy_xy, noisy_pq, **kwargs)
        theta = fit.map.as_vector()
        # The fit stops once a step would gain less than STEP_TOL: its cost (and, for the
        # Gold Standard, its true floor points) are that close to the minimum.
        assert abs(fit.cost(theta) - fit.convergence.cost) <= STEP_TOL
        steps = rng.normal(size=(6, 8)) * fit.std
        batch = np.vstack([theta, theta + 0.3 * steps, theta - 0.3 * steps])
        costs = fit.cost(batch)
        assert costs.shape == (13,) and (costs[1:] > costs[0]).all()
        # Along one standard deviation of parameter a single dimension, the cost rises by
        # about 1 (it is chi-square): the covariance and the cost agree.
        e = np.zeros(8)
        e[0] = fit.std[0]
        rise = fit.cost(np.stack([theta + e, theta - e])) - fit.cost(theta)
        # The marginal std of one parameter: the rise of the profile over the others is 1;
        # moving one parameter alone rises by at least that.
        assert (rise >= 0.9).all()
        np.testing.assert_allclose(fit.log_likelihood(batch), -0.5 * costs)
        assert fit.cost(batch.reshape(13, 1, 8)).shape == (13, 1)
    both = fit_points(noisy_xy, noisy_pq, sigma_px=0.5, sigma_floor=1.0)
    marginal = both.cost(both.map.as_vector(), nuisance="marginal")
    assert np.isfinite(marginal) and marginal != both.convergence.cost
    # Maps that put inliers behind the camera have no likelihood.
    behind = both.map.as_vector().copy()
    behind[6] = -1.0 / xy[:, 0].max() * 2
    assert both.cost(behind) == np.inf
    with pytest.raises(InputError, match="nuisance"):
        both.cost(theta, nuisance="other")
    with pytest.raises(InputError, match=r"\(\.\.\., 8\)"):
        both.cost(theta[:7])


def test_huber_and_cauchy_constants_keep_95_percent_efficiency():
    """Asymptotic efficiency of a radial M-estimator on 2-D Gaussian residuals:
    (E[w] + E[w' d]/2)^2 / (E[w^2 d^2]/2), d Rayleigh-distributed, w = rho'(d^2)."""

    def efficiency(w, dw):
        pdf = lambda d: d * np.exp(-d * d / 2)  # noqa: E731
        Ew = integrate.quad(lambda d: w(d) * pdf(d), 0, np.inf)[0]
        Ewd = integrate.quad(lambda d: dw(d) * d * pdf(d), 0, np.inf)[0]
        Ew2 = integrate.quad(lambda d: w(d) ** 2 * d * d * pdf(d), 0, np.inf)[0]
        return (Ew + Ewd / 2) ** 2 / (Ew2 / 2)

    k, c = HUBER_K, CAUCHY_C
    huber = efficiency(lambda d: 1.0 if d <= k else k / d, lambda d: 0.0 if d <= k else -k / d**2)
    cauchy = efficiency(lambda d: 1 / (1 + d * d / c / c), lambda d: -2 * d / c / c / (1 + d * d / c / c) ** 2)
    assert huber == pytest.approx(0.95, abs=1e-5)
    assert cauchy == pytest.approx(0.95, abs=1e-5)
    assert OUTLIER_CHI2 == pytest.approx(13.8155, abs=1e-4) and CHI2_95 == pytest.approx(5.9915, abs=1e-4)


@pytest.mark.parametrize("kwargs", [{}, *SETTINGS])
def test_thirty_percent_gross_outliers_do_not_fool_the_robust_fit(scene, kwargs):
    H, xy, pq, frame = scene
    rng = np.random.default_rng(16)
    centre = [[88.0, 72.0]]
    for trial in range(5):
        noisy_xy = xy + (rng.normal(0, 1.0, xy.shape) if "sigma_floor" in kwargs else 0.0)
        noisy_pq = pq + rng.normal(0, 0.5, pq.shape)
        bad = rng.choice(len(xy), int(0.3 * len(xy)), replace=False)
        noisy_pq[bad] = rng.uniform([0, 0], frame, (len(bad), 2))
        fit = fit_points(noisy_xy, noisy_pq, loss="cauchy", rng=trial, **kwargs)
        error = np.linalg.norm(fit.map.to_floor(centre) - H.to_floor(centre))
        radius, _, _ = error_ellipse(fit.floor_covariance(centre), 0.999)
        assert error < radius[0]
        truly_good = np.ones(len(xy), dtype=bool)
        truly_good[bad] = False
        # Gross outliers that land near their own true pixel are inliers in effect.
        far = np.linalg.norm(noisy_pq - pq, axis=1) > 15.0
        assert not fit.inliers[far & ~truly_good].any()
        assert fit.inliers[truly_good].mean() > 0.97
        assert fit.convergence.robust_init


def test_huber_gives_the_least_squares_answer_without_outliers(scene):
    H, xy, pq, frame = scene
    rng = np.random.default_rng(17)
    noisy = pq + rng.normal(0, 0.5, pq.shape)
    linear = fit_points(xy, noisy, sigma_px=0.5)
    huber = fit_points(xy, noisy, sigma_px=0.5, loss="huber")
    # Two estimators with relative efficiency 0.95 differ by about sqrt(1/0.95 - 1) =
    # 0.23 of a standard deviation per coordinate; four times that is a safe bound.
    difference = huber.map.to_floor([[88.0, 72.0]]) - linear.map.to_floor([[88.0, 72.0]])
    assert np.linalg.norm(difference) < np.sqrt(np.trace(linear.floor_covariance([88.0, 72.0])))
    np.testing.assert_allclose(huber.covariance, linear.covariance / 0.95, rtol=0.1)


def test_orientation_never_rejects_a_sample_but_folding_does(scene):
    """Floor (right-handed) to image (left-handed) always flips orientation; mirrored
    pixels do not. Both must fit; a sample whose points straddle the horizon folds."""
    H, xy, pq, frame = scene
    rng = np.random.default_rng(18)
    mirrored = pq * [-1.0, 1.0]
    for pixels in (pq, mirrored):
        noisy = pixels + rng.normal(0, 0.5, pixels.shape)
        bad = rng.choice(len(xy), 10, replace=False)
        noisy[bad] += rng.uniform(-80, 80, (10, 2))
        fit = fit_points(xy, noisy, sigma_px=0.5, loss="cauchy")
        assert fit.n_inliers >= len(xy) - 10
        assert np.abs(fit.residuals_px[fit.inliers]).max() < 5
    # The four outermost points, with the image as it is (orientation flipped) or mirrored.
    corners = [int(np.argmin(xy.sum(1))), int(np.argmax(xy.sum(1))),
               int(np.argmin(xy[:, 0] - xy[:, 1])), int(np.argmax(xy[:, 0] - xy[:, 1]))]
    for pixels in (pq, mirrored):
        _, usable = _sample_maps(_Problem(Correspondences(xy, pixels, np.eye(2))), np.array([corners]))
        assert usable.all()
    # Four points that no camera sees together: one behind the horizon of the map
    # through them (a concave quadrilateral paired with a convex one).
    quad = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0], [3.0, 3.0]])
    pixels = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [0.25, 0.25], [5.0, 2.0]])
    folded = _Problem(Correspondences(quad, pixels, np.eye(2)))
    _, usable = _sample_maps(folded, np.array([[0, 1, 2, 3]]))
    assert not usable.any()


def test_bad_input_raises_clear_errors(scene):
    H, xy, pq, frame = scene
    with pytest.raises(InputError, match="at least 4"):
        fit_points(xy[:3], pq[:3])
    with pytest.raises(InputError, match="same number"):
        fit_points(xy, pq[:-1])
    bad = xy.copy()
    bad[4, 1] = np.nan
    with pytest.raises(InputError, match="NaN"):
        fit_points(bad, pq)
    with pytest.raises(InputError, match="same point"):
        fit_points(np.vstack([xy, xy[:1]]), np.vstack([pq, pq[:1] + 1.0]))
    with pytest.raises(InputError, match="pixels 2 and 9 are the same point"):
        duplicate = pq.copy()
        duplicate[9] = duplicate[2]
        fit_points(xy, duplicate)
    line = np.column_stack([np.linspace(0, 100, 10), np.full(10, 5.0)])
    with pytest.raises(DegenerateGeometryError, match="on one line"):
        fit_points(line, np.column_stack([np.arange(10.0), np.arange(10.0) ** 2]))
    with pytest.raises(DegenerateGeometryError, match="on one line"):
        fit_points(xy[:10], np.column_stack([np.arange(10.0), 2 * np.arange(10.0)]))
    # All but one point on a line: every other point is a family of maps.
    almost = np.vstack([line, [[50.0, 40.0]]])
    for loss in ("linear", "cauchy"):
        with pytest.raises(DegenerateGeometryError, match="do not determine"):
            fit_points(almost, H.to_image(almost + [60.0, 0.0]), sigma_px=0.5, loss=loss)
    with pytest.raises(InputError, match="sigma_px must be positive"):
        fit_points(xy, pq, sigma_px=-1.0)
    with pytest.raises(InputError, match="positive definite"):
        fit_points(xy, pq, sigma_px=np.broadcast_to([[1.0, 2.0], [2.0, 1.0]], (len(xy), 2, 2)))
    with pytest.raises(InputError, match="shape"):
        fit_points(xy, pq, sigma_floor=np.ones(3))
    with pytest.raises(InputError, match="loss must be one of"):
        fit_points(xy, pq, loss="l1")
    with pytest.raises(InputError, match="Correspondences"):
        fit_map((xy, pq))


def test_mispaired_points_are_never_reported_as_a_good_fit(scene):
    """Shuffled pairs: least squares either refuses (a point behind the camera) or flags
    the nonsense (residuals far beyond the stated noise)."""
    H, xy, pq, frame = scene
    rng = np.random.default_rng(21)
    for _ in range(5):
        shuffled = pq[rng.permutation(len(pq))]
        try:
            fit = fit_points(xy, shuffled, sigma_px=0.5)
        except DegenerateGeometryError as error:
            assert "behind the camera" in str(error)
            continue
        assert fit.n_inliers < len(xy) / 2
        assert fit.convergence.cost > 100 * (2 * len(xy) - 8)


def test_result_is_frozen_and_keeps_its_inputs(scene):
    H, xy, pq, frame = scene
    fit = fit_points(xy, pq, sigma_px=0.5)
    assert isinstance(fit, FitResult)
    for array in (fit.covariance, fit.chi2, fit.inliers, fit.residuals_px, fit.residuals_floor,
                  fit.std, fit.correspondences.floor_xy, fit.correspondences.image_pq):
        assert not array.flags.writeable
    with pytest.raises(AttributeError):
        fit.loss = "cauchy"
    np.testing.assert_array_equal(fit.correspondences.floor_xy, xy)
    assert fit.correspondences.cov_px.shape == (len(xy), 2, 2)
    assert fit.convergence.iterations >= 1 and fit.convergence.evaluations >= 1
    assert 0 <= fit.convergence.predicted_decrease <= STEP_TOL
    assert fit.rms_residual_px < 1e-6 and fit.n_inliers == len(xy)


def test_uncertainty_field_over_the_frame(scene):
    H, xy, pq, frame = scene
    fit = fit_points(xy, pq, sigma_px=0.5, sigma_floor=1.0)
    field = fit.uncertainty_field(frame, step=4.0)
    grid = frame_grid(frame, 4.0)
    assert field.std_x.shape == grid.shape[:2] and field.covariance.shape == grid.shape[:2] + (2, 2)
    np.testing.assert_array_equal(field.grid, grid)
    i, j = 10, 20
    C = fit.floor_covariance(grid[i, j])
    assert field.std_x[i, j] == pytest.approx(math.sqrt(C[0, 0]))
    assert field.std_y[i, j] == pytest.approx(math.sqrt(C[1, 1]))
    major, _, _ = error_ellipse(C, 0.95)
    assert field.radius95[i, j] == pytest.approx(float(major))
    assert (field.radius95 >= np.maximum(field.std_x, field.std_y) * math.sqrt(CHI2_95) - 1e-12).all()
    # Uncertainty grows towards the horizon (the top of the frame).
    assert field.radius95[0].min() > field.radius95[-1].max()
    assert not field.std_x.flags.writeable


def test_error_ellipse():
    major, minor, angle = error_ellipse(np.array([[[4.0, 0.0], [0.0, 1.0]], [[1.0, 0.0], [0.0, 9.0]]]))
    np.testing.assert_allclose(major, np.sqrt(CHI2_95) * np.array([2.0, 3.0]))
    np.testing.assert_allclose(minor, np.sqrt(CHI2_95) * np.array([1.0, 1.0]))
    np.testing.assert_allclose(np.abs(angle), [0.0, np.pi / 2])
    rotated = error_ellipse([[2.0, 1.0], [1.0, 2.0]], level=1 - math.exp(-0.5))
    np.testing.assert_allclose(rotated, (math.sqrt(3.0), 1.0, math.pi / 4))
    with pytest.raises(InputError, match="level"):
        error_ellipse(np.eye(2), level=1.5)


def test_cramer_rao_bound_input():
    H = Camera(100.0, 45.0, 500.0, (640, 480)).floor_map()
    with pytest.raises(InputError, match="state the noise"):
        cramer_rao_bound(H, [[200, 0], [300, 50], [250, -60], [400, 10]])
    with pytest.raises(InputError, match="behind the camera"):
        cramer_rao_bound(H, [[200, 0], [300, 50], [250, -60], [-400, 10]], sigma_px=1.0)
    # Four corners of a grid, three on one line: no bound (the map is not determined).
    with pytest.raises(DegenerateGeometryError, match="do not determine"):
        cramer_rao_bound(H, [[200, 0], [200, 30], [200, 60], [230, 0]], sigma_px=1.0, sigma_floor=1.0)


def test_convergence_error_carries_the_last_iterate(scene, monkeypatch):
    import floorcal.fit as fit_module

    H, xy, pq, frame = scene
    rng = np.random.default_rng(19)
    monkeypatch.setattr(fit_module, "MAX_ITERATIONS", 1)
    with pytest.raises(ConvergenceError, match="did not converge") as info:
        fit_points(xy, pq + rng.normal(0, 2.0, pq.shape), sigma_px=0.5, sigma_floor=1.0)
    assert info.value.result is not None


@pytest.mark.slow
@pytest.mark.parametrize("kwargs", SETTINGS)
def test_monte_carlo_accuracy_and_coverage(scene, kwargs):
    """Over seeded trials the fit's floor errors at test pixels are as small as the
    Cramer-Rao bound allows and its 95% ellipses hold the truth 95% of the time."""
    H, xy, pq, frame = scene
    grid = frame_grid(frame, 22.0).reshape(-1, 2)
    test = grid[grid[:, 1] >= 0.2 * frame[1]]
    truth = H.to_floor(test)
    bound = cramer_rao_bound(H, xy, **kwargs).floor_covariance(test)
    rng = np.random.default_rng(20)
    trials = 400
    squared, covered = np.empty(trials), np.empty(trials)
    for t in range(trials):
        noisy_xy = xy + rng.normal(0, kwargs.get("sigma_floor", 0.0) or 0.0, xy.shape)
        noisy_pq = pq + rng.normal(0, kwargs.get("sigma_px", 0.0) or 0.0, pq.shape)
        fit = fit_points(noisy_xy, noisy_pq, **kwargs)
        e = fit.map.to_floor(test) - truth
        squared[t] = np.mean(np.sum(e**2, axis=1))
        C = fit.floor_covariance(test)
        covered[t] = np.mean(np.einsum("ni,nij,nj->n", e, np.linalg.inv(C), e) <= CHI2_95)
    ratio = math.sqrt(squared.mean() / np.trace(bound, axis1=1, axis2=2).mean())
    # 400 trials: the trial-to-trial spread of the squared error gives the standard error
    # of the ratio (~2.5%); four of them is far from a chance failure.
    spread = 0.5 * squared.std() / squared.mean() / math.sqrt(trials)
    assert abs(ratio - 1.0) < 4 * spread + 0.01
    assert abs(covered.mean() - 0.95) < 4 * covered.std() / math.sqrt(trials) + 0.005


def test_sandwich_covariance_is_never_under_the_model_and_near_it_when_the_noise_is_as_stated(scene):
    """With the noise as stated, covariance="sandwich" is the model's covariance raised
    by the sandwich's own noise only: never below it (Loewner order, to rounding), about
    a fifth more variance on the 36 points of the worked example's view."""
    H, xy, pq, frame = scene
    grid = frame_grid(frame, 22.0).reshape(-1, 2)
    test = grid[grid[:, 1] >= 0.2 * frame[1]]
    rng = np.random.default_rng(22)
    ratios, lowest = [], []
    for _ in range(50):
        noisy = pq + 0.3 * rng.standard_normal(pq.shape)
        model = fit_points(xy, noisy, sigma_px=0.3, estimate_scale=True)
        sandwich = fit_points(xy, noisy, sigma_px=0.3, estimate_scale=True, covariance="sandwich")
        assert sandwich.covariance_method == "sandwich" and model.covariance_method == "model"
        np.testing.assert_array_equal(sandwich.map.as_vector(), model.map.as_vector())
        L_inv = np.linalg.inv(np.linalg.cholesky(model.covariance))
        lowest.append(np.linalg.eigvalsh(L_inv @ sandwich.covariance @ L_inv.T).min())
        ratios.append(np.trace(sandwich.floor_covariance(test), axis1=1, axis2=2).mean()
                      / np.trace(model.floor_covariance(test), axis1=1, axis2=2).mean())
    assert min(lowest) > 1.0 - 1e-9
    assert 1.0 < np.median(ratios) < 1.4


def test_sandwich_covariance_covers_points_noisier_than_stated_where_they_carry_weight(scene):
    """The farthest eighth of the points have 5 times the stated noise: the model's
    covariance (scaled by the residuals, as one factor for all) holds the truth at some
    pixels only ~80% of the time; the sandwich's, at least 92% everywhere (300 seeded
    trials: a pixel's coverage has a standard error of ~1.3% at 95%)."""
    H, xy, pq, frame = scene
    far = xy[:, 0] >= np.sort(xy[:, 0])[-len(xy) // 8]
    sigma = np.where(far, 1.5, 0.3)[:, None]
    grid = frame_grid(frame, 22.0).reshape(-1, 2)
    test = grid[grid[:, 1] >= 0.2 * frame[1]]
    truth = H.to_floor(test)
    rng = np.random.default_rng(21)
    covered = {"model": [], "sandwich": []}
    for _ in range(300):
        noisy = pq + sigma * rng.standard_normal(pq.shape)
        for method, hits in covered.items():
            fit = fit_points(xy, noisy, sigma_px=0.3, estimate_scale=True, covariance=method)
            e = fit.map.to_floor(test) - truth
            hits.append(np.einsum("ni,nij,nj->n", e, np.linalg.inv(fit.floor_covariance(test)), e) <= CHI2_95)
    model, sandwich = (np.mean(covered[m], axis=0) for m in ("model", "sandwich"))
    assert model.min() < 0.85
    assert sandwich.min() >= 0.92


def test_sandwich_covariance_input():
    xy = np.array([[x, y] for x in range(3) for y in range(3)], float) * 30 + [60, -30]
    pq = xy * [2.0, -1.5] + [300, 400]
    with pytest.raises(InputError, match="covariance must be one of"):
        fit_points(xy, pq, covariance="robust")
    with pytest.raises(InputError, match="not both"):
        fit_points(xy, pq, sigma_px=0.3, sigma_floor=0.1, covariance="sandwich")
    # Four points leave no scatter to measure: the model's covariance.
    four = fit_points(xy[[0, 2, 6, 8]], pq[[0, 2, 6, 8]], sigma_px=0.3, covariance="sandwich")
    model = fit_points(xy[[0, 2, 6, 8]], pq[[0, 2, 6, 8]], sigma_px=0.3)
    np.testing.assert_allclose(four.covariance, model.covariance)
    assert four.covariance_method == "model"
