"""The fit's fast paths against their slow references: the exact four-point fit against
the solver, the casadi evaluations of the solver's step and of the covariance against
LAPACK and numpy, the DLT system against its equations, the duplicate check's key, and
the binding of arrays to casadi buffers."""

import math
import warnings

import numpy as np
import pytest
from scipy import linalg

import floorcal.fit as fit_module
import floorcal.correspondences as correspondences_module
from floorcal import Correspondences, DegenerateGeometryError, InputError, fit_points, four_point_map
from floorcal.correspondences import _KEY
from floorcal.exact import triangular_complexes
from floorcal.synthetic import Camera

# Two computations of the same exact map or covariance in normalized coordinates
# (condition numbers ~10-100) agree to this relative error.
RTOL_SAME = 1e-9
# Residuals of an exact four-point map (normalized units ~1, squared): rounding.
ATOL_CHI2 = 1e-18


@pytest.fixture(scope="module")
def four():
    """A floor camera and four well-spread floor points it sees, with noisy pixels."""
    camera = Camera(120.0, 50.0, 600.0, (640, 480))
    H = camera.floor_map()
    pixels = np.array([[80.0, 150.0], [560.0, 170.0], [600.0, 450.0], [40.0, 430.0]])
    xy = H.to_floor(pixels)
    rng = np.random.default_rng(4)
    return xy, pixels + rng.normal(0, 0.5, pixels.shape)


def solver_only(monkeypatch):
    """Make fit_map take the solver's path for four points too."""
    monkeypatch.setattr(fit_module, "_fit_four", lambda corr, loss, estimate: None)


NOISES = [
    dict(sigma_px=0.5),
    dict(sigma_floor=0.8),
    dict(sigma_px=0.5, sigma_floor=0.8),
    dict(),
    dict(sigma_px=0.5, estimate_scale=True),
    dict(sigma_px=[0.3, 0.5, 0.7, 0.4], sigma_floor=[[[0.5, 0.1], [0.1, 0.3]]] * 4),
    dict(sigma_px=0.5, loss="cauchy"),
]


@pytest.mark.parametrize("kwargs", NOISES)
def test_exact_four_point_fit_is_the_solvers_result(four, kwargs, monkeypatch):
    xy, pq = four
    fast = fit_points(xy, pq, **kwargs)
    solver_only(monkeypatch)
    slow = fit_points(xy, pq, **kwargs)
    np.testing.assert_allclose(fast.map.as_vector(), slow.map.as_vector(), rtol=RTOL_SAME)
    assert fast.map.front == slow.map.front
    if math.isnan(slow.noise_scale):
        assert math.isnan(fast.noise_scale) and np.isnan(fast.covariance).all()
    else:
        assert fast.noise_scale == slow.noise_scale
        np.testing.assert_allclose(fast.covariance, slow.covariance, rtol=RTOL_SAME, atol=0)
        np.testing.assert_allclose(fast.floor_covariance([320.0, 300.0]), slow.floor_covariance([320.0, 300.0]),
                                   rtol=RTOL_SAME)
    np.testing.assert_allclose(fast.chi2, slow.chi2, atol=ATOL_CHI2)
    assert fast.inliers.all() and slow.inliers.all()
    np.testing.assert_allclose(fast.floor_xy_fit, slow.floor_xy_fit, rtol=RTOL_SAME)
    assert (fast.model, fast.loss, fast.scale_estimated) == (slow.model, slow.loss, slow.scale_estimated)
    assert (fast.convergence.iterations, fast.convergence.evaluations) == (1, 1)
    assert (slow.convergence.iterations, slow.convergence.evaluations) == (1, 1)


def random_fours(count, seed):
    """`count` random floor cameras (Camera.random, whole frame on the floor), each with
    four noisy pixels spread over the frame's lower part and their floor points (every
    third set far from the floor origin)."""
    rng = np.random.default_rng(seed)
    while count:
        camera = Camera.random(rng)
        H, (P, Q) = camera.floor_map(), camera.size
        if not H.sees_floor(np.array([[0, 0], [P, 0], [0, Q], [P, Q]], float)).all():
            continue
        pixels = np.column_stack([rng.uniform(0, P, 4), rng.uniform(0.4 * Q, Q, 4)])
        areas = np.abs(triangular_complexes(pixels - pixels.mean(axis=0)))
        if areas.min() < 0.05 * areas.max():  # three pixels nearly on a line: the map
            continue  # bends too fast for the finite differences
        xy = H.to_floor(pixels) + (1e4 if count % 3 == 0 else 0.0)
        count -= 1
        yield xy, pixels + rng.normal(0, 0.5, pixels.shape)


def paper_jacobian(xy, pq):
    """d(a1, ..., b) / d(floor_xy, image_pq) (8, 16) of exact.four_point_map (its own
    normalization and solve: independent of the fit's), by fourth-order central
    differences with steps of 1e-4 of each plane's spread."""
    points = np.concatenate([xy.ravel(), pq.ravel()])

    def parameters(p):
        return four_point_map(p[:8].reshape(4, 2), p[8:].reshape(4, 2)).as_vector()

    J = np.empty((8, 16))
    for k in range(16):
        step = np.zeros(16)
        step[k] = h = 1e-4 * np.ptp(xy if k < 8 else pq, axis=0).max()
        J[:, k] = (parameters(points - 2 * step) - 8 * parameters(points - step) + 8 * parameters(points + step)
                   - parameters(points + 2 * step)) / (12 * h)
    return J


# The finite-difference covariance agrees with the exact one to this, in units of the
# exact one (the whitened difference): truncation ~h^4 = 1e-16 times the map's fourth
# derivatives, and rounding ~1e-16 / h = 1e-12 (measured: below 1e-8 on these cameras).
TOL_FD_WHITENED = 1e-6


def test_four_point_fit_is_the_exact_map_and_the_first_order_propagation():
    noises = [dict(sigma_px=0.5), dict(sigma_floor=0.8), dict(sigma_px=0.5, sigma_floor=0.8),
              dict(sigma_px=[0.3, 0.5, 0.7, 0.4], sigma_floor=[[[0.5, 0.1], [0.1, 0.3]]] * 4),
              dict(sigma_px=[[0.3, 0.05], [0.05, 0.2]], loss="cauchy")]
    for xy, pq in random_fours(12, 11):
        reference = four_point_map(xy, pq)
        far = np.abs(xy).max() > 5e3  # differences lose digits to the offset: the map only
        J = None if far else paper_jacobian(xy, pq)
        for kwargs in noises:
            fit = fit_points(xy, pq, **kwargs)
            np.testing.assert_allclose(fit.map.as_vector(), reference.as_vector(), rtol=RTOL_SAME)
            assert fit.map.front == reference.front
            assert np.array_equal(fit.covariance, fit.covariance.T)
            if far:
                continue
            corr = fit.correspondences
            C = np.zeros((16, 16))
            for k in range(4):
                if corr.cov_floor is not None:
                    C[2 * k:2 * k + 2, 2 * k:2 * k + 2] = corr.cov_floor[k]
                if corr.cov_px is not None:
                    C[8 + 2 * k:10 + 2 * k, 8 + 2 * k:10 + 2 * k] = corr.cov_px[k]
            expected = J @ C @ J.T
            L = np.linalg.cholesky(fit.covariance)
            whitened = np.linalg.solve(L, np.linalg.solve(L, expected - fit.covariance).T)
            assert np.abs(whitened).max() < TOL_FD_WHITENED
            np.testing.assert_array_equal(fit.chi2, 0.0)
            assert fit.inliers.all() and fit.inliers.dtype == bool
            assert (fit.noise_scale, fit.scale_estimated, fit.loss) == (1.0, False, kwargs.get("loss", "linear"))
            c = fit.convergence
            assert (c.iterations, c.evaluations, c.cost, c.gradient_norm, c.predicted_decrease, c.robust_init) == (
                1, 1, 0.0, 0.0, 0.0, False)
            np.testing.assert_allclose(fit.residuals_px, 0.0, atol=1e-6)  # px: rounding of ~1e4 coordinates
        unknown = fit_points(xy, pq)
        assert math.isnan(unknown.noise_scale) and np.isnan(unknown.covariance).all() and unknown.scale_estimated
        np.testing.assert_allclose(unknown.map.as_vector(), reference.as_vector(), rtol=RTOL_SAME)


def test_four_point_fit_gives_the_validations_errors(four, monkeypatch):
    xy, pq = four
    cases = {
        "NaN": (np.where([[0, 0], [0, 1], [0, 0], [0, 0]], np.nan, xy), pq, {}),
        "inf pixel": (xy, np.where([[0, 0], [0, 0], [1, 0], [0, 0]], np.inf, pq), {}),
        "duplicate floor points": (xy[[0, 1, 2, 1]], pq, dict(sigma_px=0.5)),
        "duplicate pixels": (xy, pq[[0, 1, 0, 3]], dict(sigma_floor=0.5)),
        "floor points on a line": (np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 1e-9]]), pq, {}),
        "three pairs": (xy[:3], pq[:3], {}),
        "bad sigma": (xy, pq, dict(sigma_px=-1.0)),
        "indefinite covariance": (xy, pq, dict(sigma_floor=[[1.0, 2.0], [2.0, 1.0]])),
    }

    def messages():
        found = {}
        for name, (floor, pixels, kwargs) in cases.items():
            with pytest.raises((InputError, DegenerateGeometryError)) as info:
                fit_points(floor, pixels, **kwargs)
            found[name] = (type(info.value), str(info.value))
        return found

    fast = messages()
    solver_only(monkeypatch)
    assert messages() == fast
    assert "rows 1" in fast["NaN"][1] and "floor points 1 and 3 are the same point" in fast["duplicate floor points"][1]


def outcome(call):
    """The refusal's message, or "accepted"."""
    # The solver starts some of these sets from a map with a point on its horizon: numpy
    # then warns (an infinite residual) before the fit refuses them, as it always has.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        try:
            call()
        except DegenerateGeometryError as exc:
            return str(exc)
    return "accepted"


@pytest.mark.parametrize("kwargs", NOISES[:4])
def test_exact_fit_leaves_doubtful_points_to_the_solver(four, kwargs, monkeypatch):
    xy, pq = four
    line = np.array([[100.0, 0.0], [150.0, 0.0], [200.0, 0.0], [150.0, 60.0]])
    cases = {
        "three floor points on a line": (line, pq),
        "three nearly on a line": (line + [[0, 0], [0, 1e-9], [0, 0], [0, 0]], pq),
        "three pixels on a line": (xy, np.array([[0.0, 0.0], [100.0, 50.0], [200.0, 100.0], [50.0, 300.0]])),
        # The map through these is nearly singular: the solver refuses them with both
        # noises, where the exact propagation alone would not.
        "three nearly": (xy, np.array([[0.0, 0.0], [100.0, 50.0], [200.0, 100.0 + 1e-9], [50.0, 300.0]])),
        "folded": (np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]),
                   np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [0.25, 0.25]])),
    }
    fast = {name: outcome(lambda: fit_points(*points, **kwargs)) for name, points in cases.items()}
    solver_only(monkeypatch)
    slow = {name: outcome(lambda: fit_points(*points, **kwargs)) for name, points in cases.items()}
    assert fast == slow
    assert all(message != "accepted" for message in fast.values())


def test_duplicates_are_found_whatever_their_key(four, monkeypatch):
    xy, pq = four
    monkeypatch.setattr(correspondences_module, "_SMALL", 0)  # the numpy check, with keys
    # Distinct points can share the key x + _KEY * y: they are told apart exactly.
    shared = np.vstack([xy, [xy[0, 0] + _KEY * 10.0, xy[0, 1] - 10.0]])
    assert shared[0, 0] + _KEY * shared[0, 1] == shared[4, 0] + _KEY * shared[4, 1]
    pixels = np.vstack([pq, [330.0, 260.0]])
    assert Correspondences(shared, pixels).n == 5
    with pytest.raises(InputError, match="floor points 0 and 4 are the same point"):
        Correspondences(np.vstack([xy, xy[:1]]), pixels)
    with pytest.raises(InputError, match="pixels 1 and 4 are the same point"):
        Correspondences(shared, np.vstack([pq, pq[1:2]]))


def test_small_and_large_point_sets_are_checked_alike(monkeypatch):
    rng = np.random.default_rng(12)
    sets = [(rng.normal(size=(n, 2)) * 100 + 1e4, rng.normal(size=(n, 2)) * 300) for n in (4, 5, 9, 16)]
    xy, pq = rng.normal(size=(6, 2)), rng.normal(size=(6, 2))
    line = np.column_stack([np.arange(6.0), 2.0 * np.arange(6.0) + 1.0])
    refused = [(line, pq), (xy, line + np.array([0, 0, 0, 0, 0, 1e-7])[:, None] * [0, 1]), (xy[[0, 1, 2, 3, 4, 2]], pq),
               (xy, pq[[0, 5, 2, 3, 4, 5]]), (xy[[0, 1, 2, 3, 4, 2]], line)]  # the floor's error first

    def check(floor, pixels):
        try:
            return correspondences_module._check_spreads(floor, pixels)
        except (InputError, DegenerateGeometryError) as exc:
            return type(exc), str(exc)

    small = [check(*points) for points in sets + refused]
    monkeypatch.setattr(correspondences_module, "_SMALL", 0)
    large = [check(*points) for points in sets + refused]
    assert small[len(sets):] == large[len(sets):]
    assert all(isinstance(outcome[0], type) for outcome in small[len(sets):])
    for a, b in zip(small[:len(sets)], large[:len(sets)]):  # centroids and scatters: sums in another order
        np.testing.assert_allclose(np.concatenate([np.ravel(v) for plane in a for v in plane[:2]]),
                                   np.concatenate([np.ravel(v) for plane in b for v in plane[:2]]), rtol=1e-12)
    for points, planes in zip(sets, large[:len(sets)]):  # the centred rows the fit whitens
        for plane, (centroid, _, centred) in zip(points, planes):
            np.testing.assert_allclose(centred, (plane - centroid).T, rtol=0, atol=1e-12 * np.abs(plane).max())


def test_dlt_system_is_the_gram_matrix_of_the_equations():
    rng = np.random.default_rng(5)
    x, p = rng.normal(size=(30, 2)), rng.normal(size=(30, 2))
    u = np.column_stack([x, np.ones(30)])
    zero = np.zeros((30, 3))
    M = np.vstack([np.hstack([u, zero, -p[:, :1] * u]), np.hstack([zero, u, -p[:, 1:] * u])])
    np.testing.assert_allclose(fit_module._dlt_system(x, p), M.T @ M, rtol=1e-12, atol=1e-12)


def random_information(rng, n_rows=40):
    J = rng.normal(size=(n_rows, 8)) * np.logspace(-2, 2, 8)  # badly scaled columns
    return J.T @ J


def test_damped_step_is_lapacks(monkeypatch):
    rng = np.random.default_rng(6)
    A, g = random_information(rng), rng.normal(size=8)
    G = np.zeros((9, 9))
    G[:8, :8], G[:8, 8] = A, g
    for lam in (1e-8, 1e-2, 10.0):
        step, decrease, pivot = fit_module._damped_step(G, lam)
        damped = A + np.diag(lam * np.abs(np.diag(A)))
        expected = linalg.solve(damped, -g, assume_a="pos")
        np.testing.assert_allclose(step, expected, rtol=1e-9)
        assert decrease == pytest.approx(-2 * g @ expected - expected @ A @ expected, rel=1e-9)
        assert pivot > 0
    G[:8, :8] = -A  # negative definite: not even damping helps at this lam
    assert not fit_module._damped_step(G, 1e-8)[2] > 0


@pytest.mark.parametrize("inverse", [False, True])
def test_propagation_is_the_numpy_computation(four, inverse):
    xy, pq = four
    problem = fit_module._Problem(Correspondences.from_sigmas(xy, pq, 0.5))
    rng = np.random.default_rng(7)
    information = random_information(rng)
    solved = np.array([0.9, 0.1, 0.05, -0.2, 1.1, 0.02, 0.03, -0.01])
    cov_n, theta, covariance, h22, condition, theta_n = fit_module._propagate(problem, information, 2.5, solved,
                                                                              inverse)
    # Reference: numpy's inverses, and the derivatives of the inverse map and of the
    # paper's parameters (H = T_image^-1 H_n T_floor) by central differences.
    def inverted(t):
        G = np.linalg.inv(np.append(t, 1.0).reshape(3, 3))
        return (G / G[2, 2]).ravel()[:8]

    def derivative(f, t):
        return np.column_stack([(f(t + e) - f(t - e)) / 2e-6 for e in 1e-6 * np.eye(8)])

    expected_n = 2.5 * np.linalg.inv(information)
    if inverse:
        np.testing.assert_allclose(theta_n, inverted(solved), rtol=1e-12)
        Psi = derivative(inverted, solved)
        expected_n = Psi @ expected_n @ Psi.T
    else:
        np.testing.assert_array_equal(theta_n, solved)
    np.testing.assert_allclose(cov_n, expected_n, rtol=1e-5 if inverse else 1e-9)

    def paper(t):
        H = np.linalg.inv(problem.T_image) @ np.append(t, 1.0).reshape(3, 3) @ problem.T_floor
        return H.ravel()[:8] / H[2, 2]

    Phi = derivative(paper, theta_n)
    np.testing.assert_allclose(theta, paper(theta_n), rtol=1e-12)
    np.testing.assert_allclose(covariance, Phi @ expected_n @ Phi.T, rtol=1e-5)
    H = np.linalg.inv(problem.T_image) @ np.append(theta_n, 1.0).reshape(3, 3) @ problem.T_floor
    assert h22 == pytest.approx(H[2, 2], rel=1e-12)
    d = 1 / np.sqrt(np.diag(information))
    assert condition == pytest.approx(8 * np.trace(np.linalg.inv(information * np.outer(d, d))), rel=1e-9)
    # Not positive definite: no finite condition bound, so the fit refuses it.
    assert not fit_module._propagate(problem, -information, 1.0, solved)[4] < fit_module._MAX_CONDITION


def test_kernels_rebind_their_arrays_when_they_change():
    rng = np.random.default_rng(8)
    theta = np.array([1.0, 0.1, 0.2, -0.1, 0.9, 0.3, 0.05, -0.02])

    def kernel(seed):
        points = np.random.default_rng(seed).normal(size=(16, 7))
        return fit_module._Kernel(points[:, :2].copy(), points[:, 2:4].copy(), points[:, 4:].copy(), 16)

    def reference(k):
        r, J = fit_module._evaluate(theta, k.x, k.p, k.l, with_x=False)
        return np.concatenate([J, r[..., None]], axis=2)

    first, second = kernel(1), kernel(2)  # the same casadi function, one buffer
    for k in (first, second, first, first, second):
        np.testing.assert_array_equal(k(theta)[0], reference(k))
    del first
    third = kernel(3)  # may reuse the freed memory: still rebound
    np.testing.assert_array_equal(third(theta)[0], reference(third))
    moved = third(theta + rng.normal(0, 0.01, 8))[0]
    assert not np.array_equal(moved, reference(third))


def test_invert_is_numpys_inverse_with_its_derivative():
    theta = np.random.default_rng(9).normal(size=8)
    inverse, jacobian, h22 = fit_module._invert(theta)
    H = np.linalg.inv(np.append(theta, 1.0).reshape(3, 3))
    assert h22 == pytest.approx(H[2, 2], rel=1e-12)
    assert fit_module._inverse_h22(theta) == pytest.approx(H[2, 2], rel=1e-12)
    np.testing.assert_allclose(inverse, (H / H[2, 2]).ravel()[:8], rtol=1e-12)

    def normalized_inverse(t):
        G = np.linalg.inv(np.append(t, 1.0).reshape(3, 3))
        return (G / G[2, 2]).ravel()[:8]

    # Central differences: truncation ~h^2 times the third derivative and rounding
    # ~1e-16 / h, both ~1e-10 relative at h = 1e-5.
    h = 1e-5
    numeric = np.column_stack([(normalized_inverse(theta + h * e) - normalized_inverse(theta - h * e)) / (2 * h)
                               for e in np.eye(8)])
    np.testing.assert_allclose(jacobian, numeric, rtol=1e-7, atol=1e-8 * np.abs(numeric).max())
    assert fit_module._invert(inverse)[0] == pytest.approx(theta, rel=1e-12)
