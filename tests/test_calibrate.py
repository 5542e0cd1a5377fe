"""The main job: calibration from one photo, against the renders' ground truth."""

import itertools
import json
from functools import lru_cache

import numpy as np
import pytest

from floorcal import CornerDetectionError, InputError, calibrate_image
from floorcal.calibrate import MAX_LEFT_OUT, cross_validate, well_spread_four
from floorcal.exact import four_point_map
from floorcal.fit import fit_points
from floorcal.cli import main
from floorcal.datasets import data_path
from floorcal.synthetic import Render

# The 4 signed permutations of a lattice's axes and their mirror images: the detector's
# frame differs from the renderer's by one of them and a shift of the origin.
SYMMETRIES = [np.array(m) for m in ([[1, 0], [0, 1]], [[0, -1], [1, 0]], [[-1, 0], [0, -1]], [[0, 1], [-1, 0]],
                                    [[1, 0], [0, -1]], [[0, 1], [1, 0]], [[-1, 0], [0, 1]], [[0, -1], [-1, 0]])]


@lru_cache(maxsize=None)
def example(name):
    path = data_path("examples", f"{name}.jpg")
    return path, Render.load(path)


def floor_in_truth_frame(calibration, truth):
    """The affine map (3x3) from the calibration's floor frame to the render's lattice
    frame, fitted on the corners: the symmetry and shift that match most indices."""
    pq, ij = calibration.corners.image_pq, calibration.corners.grid_ij
    near = np.argmin(np.linalg.norm(pq[:, None] - truth.corners_pq[None], axis=2), axis=1)
    truth_ij = truth.corners_ij[near]
    best = None
    for R in SYMMETRIES:
        shift = np.median(truth_ij - ij @ R.T, axis=0).round()
        matches = np.count_nonzero((ij @ R.T + shift == truth_ij).all(axis=1))
        if best is None or matches > best[0]:
            best = (matches, R, shift)
    matches, R, shift = best
    assert matches == len(ij), "every detected corner has the true lattice index"
    A = np.eye(3)
    A[:2, :2], A[:2, 2] = R, shift * truth.spacing
    return A


def floor_error(calibration, truth, pixels):
    """Distance between the floor point the calibration sees at each pixel and the true one."""
    A = floor_in_truth_frame(calibration, truth)
    ours = calibration.map.to_floor(pixels) @ A[:2, :2].T + A[:2, 2]
    return np.linalg.norm(ours - truth.floor_map.to_floor(pixels), axis=-1)


def lower_pixels(shape, n=15):
    height, width = shape[:2]
    p, q = np.meshgrid(np.linspace(0, width - 1, n), np.linspace(0.3 * height, height - 1, n))
    return np.stack([p.ravel(), q.ravel()], axis=-1)


@pytest.fixture(scope="module")
def tiles():
    path, truth = example("tiles")
    return calibrate_image(path, "30cm"), truth


def test_tiles_example_end_to_end(tiles):
    calibration, truth = tiles
    assert calibration.unit == "cm" and calibration.grid.value == 30.0
    assert len(calibration.corners) >= 40
    pixels = lower_pixels(truth.image.shape)
    error = floor_error(calibration, truth, pixels)
    radius = calibration.fit.uncertainty_field(calibration.frame).radius95
    # The floor seen over the lower 70% of the photo is right to a few millimetres...
    assert np.max(error) < 0.5
    # ...and the stated 95% radius is honest there: at most a few pixels' errors exceed it
    # (one photo is one draw of the corners' noise, correlated over the frame).
    from floorcal.fields import frame_grid, value_at

    grid = frame_grid(calibration.frame)
    stated = np.array([value_at(radius, grid, pq) for pq in pixels])
    assert np.mean(error <= stated) >= 0.8


def test_floor_frame_convention(tiles):
    calibration, _ = tiles
    corners = calibration.corners
    height, width = corners.image_shape[:2]
    origin = corners.image_pq[(corners.grid_ij == 0).all(axis=1)][0]
    bottom_centre = np.array([(width - 1) / 2, height - 1])
    assert np.linalg.norm(origin - bottom_centre) == pytest.approx(
        np.min(np.linalg.norm(corners.image_pq - bottom_centre, axis=1)))
    H = calibration.map
    # Forward is up the image, left is left.
    ahead = H.to_floor(origin - [0, 100])
    left = H.to_floor(origin - [100, 0])
    assert ahead[0] > 10 and abs(ahead[1]) < ahead[0]
    assert left[1] > 10 and abs(left[0]) < left[1]


def test_cross_validation_shows_least_squares_beats_four_corners(tiles):
    calibration, _ = tiles
    cv = calibration.cross_validation
    assert len(cv.left_out) == min(MAX_LEFT_OUT, calibration.fit.n_inliers)
    summary = cv.summary()
    assert summary["least_squares"]["rms"] < summary["exact_four_corners"]["rms"]
    assert (cv.fit_error >= 0).all() and np.isfinite(cv.exact_error).all()


def test_cross_validation_is_made_when_asked_for(tiles):
    calibration, _ = tiles
    again = calibrate_image(example("tiles")[0], "30cm")
    assert "cross_validation" not in vars(again)  # calibrate_image did not pay for it
    direct = cross_validate(again.floor_xy, again.corners.image_pq, again.corners.covariance, again.fit.inliers)
    cv = again.cross_validation
    assert cv is again.cross_validation  # made once
    for name in ("left_out", "fit_error", "exact_error"):
        assert np.array_equal(getattr(cv, name), getattr(direct, name))
        assert np.array_equal(getattr(cv, name), getattr(calibration.cross_validation, name))


def test_cross_validation_is_plain_leave_one_out():
    """The shortcuts (the exact map made once per quadruple of corners) give the errors of
    redoing both calibrations without each corner, to the bit."""
    rng = np.random.default_rng(3)
    i, j = np.meshgrid(np.arange(7), np.arange(5))
    xy = np.column_stack([i.ravel(), j.ravel()]).astype(float)
    w = 1.0 + 0.08 * xy[:, 0] + 0.03 * xy[:, 1]
    pq = np.column_stack([40.0 * xy[:, 0] + 9.0 * xy[:, 1] + 15.0, 30.0 * xy[:, 1] + 20.0]) / w[:, None]
    pq += rng.normal(0.0, 0.3, pq.shape)
    cov = np.broadcast_to(0.09 * np.eye(2), (len(xy), 2, 2)).copy()
    inliers = np.ones(len(xy), bool)
    inliers[[3, 17]] = False
    cv = cross_validate(xy, pq, cov, inliers)
    used = np.flatnonzero(inliers)
    assert np.array_equal(cv.left_out, used)
    for k, fit_error, exact_error in zip(cv.left_out, cv.fit_error, cv.exact_error):
        rest = used[used != k]
        fit = fit_points(xy[rest], pq[rest], sigma_px=cov[rest], estimate_scale=True)
        four = rest[well_spread_four(pq[rest])]
        exact = four_point_map(xy[four], pq[four])
        assert fit_error == np.linalg.norm(fit.map.to_floor(pq[k]) - xy[k])
        assert exact_error == np.linalg.norm(exact.to_floor(pq[k]) - xy[k])
    assert 0.0 < np.sqrt(np.mean(cv.fit_error**2)) < np.sqrt(np.mean(cv.exact_error**2))


def test_well_spread_four_is_the_best_quadruple_of_the_hull():
    """Against a plain search of every quadruple of hull vertices (in combinations'
    order, so ties go the same way)."""
    from scipy.spatial import ConvexHull

    pq = np.random.default_rng(5).uniform(0.0, 100.0, (40, 2))
    hull = ConvexHull(pq).vertices
    hull = np.roll(hull, -int(np.argmin(hull)))
    best = None
    for quad in itertools.combinations(hull, 4):
        tri = [0.5 * abs((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))
               for a, b, c in itertools.combinations(pq[list(quad)], 3)]
        whole = 0.5 * sum(tri)
        if min(tri) >= 0.1 * whole and (best is None or whole > best[0]):
            best = (whole, quad)
    assert tuple(well_spread_four(pq)) == best[1]


def test_well_spread_four_takes_the_extreme_corners():
    i, j = np.meshgrid(np.arange(6), np.arange(4))
    pq = np.column_stack([i.ravel() * 10.0, j.ravel() * 7.0]) + [[0.3, -0.2]]
    four = well_spread_four(pq)
    assert sorted(map(tuple, pq[four].round(1))) == [(0.3, -0.2), (0.3, 20.8), (50.3, -0.2), (50.3, 20.8)]


def test_well_spread_four_keeps_off_a_line():
    """A grid cut to a triangle (by the frame or a wall): not its three corners and a
    point on an edge, whose exact map would be nearly degenerate."""
    i, j = np.meshgrid(np.arange(12), np.arange(12))
    keep = (i + j) <= 11
    pq = np.column_stack([i[keep] * 20.0, j[keep] * 15.0])
    pq += np.random.default_rng(0).normal(0.0, 0.05, pq.shape)
    q = pq[well_spread_four(pq)]
    hull_area = 0.5 * 11 * 20.0 * 11 * 15.0
    smallest = min(0.5 * abs((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))
                   for a, b, c in itertools.combinations(q, 3))
    assert smallest > 0.1 * hull_area  # 0.116; the largest quadrilateral had 0.0006


def test_no_grid_is_refused():
    path, _ = example("planks")
    with pytest.raises(CornerDetectionError):
        calibrate_image(path, "15cm")


def test_malformed_grid_is_refused():
    path, _ = example("tiles")
    with pytest.raises(InputError, match="30 furlongs"):
        calibrate_image(path, "30 furlongs")


def test_birdseye_rectifies_the_grid(tiles):
    from floorcal.images import read_image

    calibration, _ = tiles
    image = read_image(calibration.corners.source)
    top, per_pixel, (x_min, x_max, y_min, y_max) = calibration.birdseye(image, size_px=400)
    assert max(top.shape[:2]) in (400, 401)
    assert top.shape[0] * per_pixel == pytest.approx(x_max - x_min, abs=per_pixel)
    with pytest.raises(InputError, match="shape"):
        calibration.birdseye(image[:100])


# -- the command line ---------------------------------------------------------------------


def run(capsys, *argv):
    status = main(list(argv))
    out, err = capsys.readouterr()
    return status, out, err


def test_fit_json(capsys):
    path, truth = example("checkerboard")
    status, out, err = run(capsys, "fit", str(path), "--grid", "40mm", "--json")
    assert status == 0, err
    result = json.loads(out)
    for key in ("coefficients", "matrix", "horizon", "unit", "covariance", "std", "rms_residual_px",
                "n_points", "n_inliers", "grid_spacing", "n_corners", "corners", "cross_validation"):
        assert key in result, key
    assert result["unit"] == "mm" and result["grid_spacing"] == 40.0
    assert result["covariance_method"] == "sandwich"
    assert result["n_corners"] == len(result["corners"]) >= 40
    corner = result["corners"][0]
    assert set(corner) >= {"p", "q", "i", "j", "sigma_px"}
    # Every detected corner is one of the board's inner corners, to a small fraction of a pixel.
    pq = np.array([[c["p"], c["q"]] for c in result["corners"]])
    distance = np.min(np.linalg.norm(pq[:, None] - truth.corners_pq[None], axis=2), axis=1)
    assert distance.max() < 0.2


def test_fit_text_and_out_dir(capsys, tmp_path):
    path, _ = example("checkerboard")
    out_dir = tmp_path / "calib"
    status, out, _ = run(capsys, "fit", str(path), "--grid", "4cm", "--out", str(out_dir))
    assert status == 0
    assert "+-" in out and "px/cm" in out and "horizon" in out and "cross-validated" in out
    for name in ("result.json", "overlay.png", "uncertainty.png", "birdseye.png"):
        assert (out_dir / name).stat().st_size > 0
    # A second run does not overwrite without --force.
    status, out, err = run(capsys, "fit", str(path), "--grid", "4cm", "--out", str(out_dir))
    assert status == 2 and err.count("\n") == 1 and "--force" in err
    status, _, _ = run(capsys, "fit", str(path), "--grid", "4cm", "--out", str(out_dir), "--force")
    assert status == 0


@pytest.mark.parametrize("grid", ["30", "30 furlongs", "-30cm", "cm", "1e400m", "1e300m", "1e-30mm", "0.05mm"])
def test_fit_malformed_grid(capsys, grid):
    path, _ = example("tiles")
    status, out, err = run(capsys, "fit", str(path), "--grid", grid)
    assert status == 2 and out == "" and err.count("\n") == 1
    assert "length" in err or "grid spacing" in err


def test_grid_spacings_of_any_floor_are_taken():
    path, _ = example("tiles")
    small, large = calibrate_image(path, "0.1mm"), calibrate_image(path, "1000m")
    # The same map in other units: the coefficients of x and y scale with the unit.
    assert np.allclose(small.map.to_image([[1e-1, 2e-1]]), large.map.to_image([[1e3, 2e3]]), atol=1e-6)


def test_fit_bad_images(capsys, tmp_path):
    import cv2

    not_image = tmp_path / "notes.png"
    not_image.write_text("not an image")
    tiny = tmp_path / "tiny.png"
    cv2.imwrite(str(tiny), np.zeros((1, 1), np.uint8))
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((480, 640), 128, np.uint8))
    planks, _ = example("planks")
    # Half a JPEG (OpenCV would decode it, grey below where it stops) and one with bytes
    # after its end (a phone's appended data): only the first is refused.
    data = example("tiles")[0].read_bytes()
    truncated, trailing = tmp_path / "half.jpg", tmp_path / "trailing.jpg"
    truncated.write_bytes(data[: len(data) // 2])
    trailing.write_bytes(data + b"\0" * 100)
    cases = {tmp_path / "missing.jpg": "no such image", not_image: "cannot read", tiny: "too small",
             tmp_path: "folder", blank: "no floor grid", planks: "no floor grid", truncated: "truncated"}
    for path, message in cases.items():
        status, out, err = run(capsys, "fit", str(path), "--grid", "30cm")
        assert status == 2 and out == "", path
        # One line says what is wrong; on a slow machine a stage's progress line
        # ("... ...") may come before it.
        lines = err.splitlines()
        said = [line for line in lines if not line.endswith(" ...")]
        assert said == lines[-1:] and message in said[0], (path, err)
    assert run(capsys, "fit", str(trailing), "--grid", "30cm")[0] == 0
    # A failed run leaves no output folder behind.
    status, _, _ = run(capsys, "fit", str(blank), "--grid", "30cm", "--out", str(tmp_path / "never"))
    assert status == 2 and not (tmp_path / "never").exists()


@pytest.mark.slow
def test_fit_with_mcmc(capsys, tmp_path):
    path, _ = example("checkerboard")
    status, out, err = run(capsys, "fit", str(path), "--grid", "4cm", "--mcmc", "--json",
                           "--out", str(tmp_path))
    assert status == 0, err
    result = json.loads(out)
    posterior = result["posterior"]
    # The least-squares value lies inside each 95% credible interval.
    for name, interval in posterior["parameters"].items():
        assert interval["low"] <= result["coefficients"][name] <= interval["high"], name
    assert (tmp_path / "posterior.png").stat().st_size > 0
    assert (tmp_path / "posterior_field.png").stat().st_size > 0
    assert json.loads((tmp_path / "result.json").read_text())["posterior"] == posterior


@pytest.mark.slow
def test_compare_on_a_photo(capsys):
    path, _ = example("checkerboard")
    status, out, err = run(capsys, "compare", "--image", str(path), "--grid", "4cm", "--json")
    assert status == 0, err
    result = json.loads(out)
    assert result["unit"] == "cm"
    for key in ("worst_case", "linearized", "mcmc"):
        assert set(result[key]) >= {"max_error", "median_error", "center_error", "area_below_1"}
    # Many corners beat the paper's four: the worst case of the four-corner calibration
    # with 1 cm vertex errors is far above the fit's 95% error at the centre.
    assert result["worst_case"]["center_error"] > 10 * result["linearized"]["center_error"]
    status, _, err = run(capsys, "compare", "--image", str(path))
    assert status == 2 and "--grid" in err and err.count("\n") == 1


def test_cross_validation_skips_a_corner_whose_absence_leaves_a_triangle():
    """36-tiles-easy once crashed here: without one hull corner, the other inliers' hull
    is a triangle with corners on its edges, and no four of them give an exact map."""
    from floorcal.calibrate import cross_validate
    from floorcal.projective import ProjectiveMap

    ij = np.array([(i, j) for i in range(5) for j in range(5) if i + j <= 4] + [(3, 3)], float)
    H = np.array([[40.0, 5.0, 100.0], [3.0, -30.0, 400.0], [0.0005, 0.004, 1.0]])
    pq = ProjectiveMap.from_matrix(H).to_image(ij)
    cov = np.tile(0.01 * np.eye(2), (len(ij), 1, 1))
    cv = cross_validate(ij, pq, cov, np.ones(len(ij), bool))
    apex = len(ij) - 1
    assert apex not in cv.left_out
    assert len(ij) <= MAX_LEFT_OUT and sorted(cv.left_out) == list(range(apex))  # all the others
    # Noise-free corners: both maps predict each left-out corner exactly.
    assert np.max(cv.exact_error) < 1e-6 and np.max(cv.fit_error) < 1e-6
