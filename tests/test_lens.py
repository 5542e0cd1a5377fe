"""The lens-distortion test: found where a lens bends the grid, silent on a pinhole's."""

import json
from functools import lru_cache

import cv2
import numpy as np
import pytest

from floorcal import calibrate_image, detect_grid
from floorcal.cli import main
from floorcal.datasets import data_path
from floorcal.fit import fit_points
from floorcal.errors import InputError
from floorcal.lens import (ALPHA, MIN_CORNERS, check_distortion, distort, moved_corners,
                           radial_intrinsics, radial_sensitivity, read_intrinsics, undistort)
from floorcal.synthetic import Render, bend_image, render, scene_suite

SIGMA_PX = 0.05  # corner noise of the point-level tests, px


@lru_cache(maxsize=None)
def tiles():
    path = data_path("examples", "tiles.jpg")
    return path, Render.load(path)


def frame_of(shape):
    return (shape[1] - 1.0, shape[0] - 1.0)


def fit_seen(k1, rng, n=None):
    """The robust fit (as calibrate_image makes it) to the bundled tiles render's visible
    corners (the first n) seen through a lens k1, with noise; and the frame."""
    _, truth = tiles()
    xy = truth.corners_ij[truth.visible][:n] * truth.spacing
    frame = frame_of(truth.image.shape)
    pq = distort(truth.floor_map.to_image(xy), k1, frame) + SIGMA_PX * rng.standard_normal((len(xy), 2))
    return fit_points(xy, pq, sigma_px=SIGMA_PX, loss="cauchy", estimate_scale=True), frame


def test_the_bend_of_a_lens_is_found_and_measured():
    rng = np.random.default_rng(1)
    k1 = -0.05  # 20 px at the frame's corners (R = 399.3 px, half the diagonal)
    check = check_distortion(*fit_seen(k1, rng))
    assert check.significant and check.p_value < 1e-12
    assert abs(check.k1 - k1) < 4 * check.k1_std
    assert check.frame_shift_px == pytest.approx(abs(check.k1) * np.hypot(639, 479) / 2, rel=1e-12)
    # With the term, the residuals are the noise: RMS of a 2-D Gaussian, sqrt(2) sigma.
    assert check.rms_px[1] == pytest.approx(np.sqrt(2) * SIGMA_PX, rel=0.25)
    assert check.rms_px[0] > 3 * check.rms_px[1]
    assert check.explained > 0.9


def test_a_pinhole_raises_false_alarms_at_the_stated_rate_or_less():
    rng = np.random.default_rng(2)
    p_values, alarms = [], 0
    for _ in range(100):
        check = check_distortion(*fit_seen(0.0, rng))
        p_values.append(check.p_value)
        alarms += check.significant
    # ALPHA = 1e-3 over 100 draws: 0.1 alarms expected, 3 or more has probability 2e-4.
    assert ALPHA == 1e-3 and alarms <= 2
    # Under the null hypothesis the p-value is uniform: 5 of 100 under 0.05 expected (sd 2.2).
    assert 0 <= np.sum(np.array(p_values) < 0.05) <= 12
    assert np.sum(np.array(p_values) > 0.5) >= 35


def test_too_few_corners_are_not_tested():
    rng = np.random.default_rng(3)
    assert check_distortion(*fit_seen(-0.05, rng, n=MIN_CORNERS - 1)) is None
    assert check_distortion(*fit_seen(-0.05, rng, n=MIN_CORNERS)) is not None


@pytest.mark.parametrize("k1, rel", [(-0.04, 0.03), (0.04, 0.03), (-0.08, 0.1)])
def test_a_photo_through_a_wide_lens_is_flagged_and_its_bend_measured(k1, rel):
    path, truth = tiles()
    # k1 = -0.04: barrel, 16 px at the frame's corners; the far rows' grout bends most.
    check = calibrate_image(bend_image(truth.image, k1), "30cm").distortion
    assert check.significant
    # (The detector's errors are not independent: a tolerance of a few per cent, not 4
    # of the stated sigmas. Measured: -0.0399, +0.0400, -0.0785.)
    assert check.k1 == pytest.approx(k1, rel=rel)
    assert check.rms_px[1] < 0.5 * check.rms_px[0]


def test_the_pinhole_render_is_not_flagged():
    path, truth = tiles()
    check = calibrate_image(path, "30cm").distortion
    assert not check.significant
    assert abs(check.k1) < 10 * check.k1_std + 1e-3


def test_cli_warns_of_a_bent_photo_and_says_what_to_do(tmp_path, capsys):
    _, truth = tiles()
    bent = tmp_path / "wide.png"
    cv2.imwrite(str(bent), bend_image(truth.image, -0.08))
    assert main(["fit", str(bent), "--grid", "30cm"]) == 0
    out = capsys.readouterr().out
    warning = [line for line in out.splitlines() if line.startswith("warning:")]
    assert len(warning) == 1 and "cv2.undistort" in warning[0] and "k1 = -0.0" in warning[0]
    assert main(["fit", str(tiles()[0]), "--grid", "30cm"]) == 0
    out = capsys.readouterr().out
    assert "warning:" not in out and "lens: no lens distortion shows" in out


def test_json_states_the_lens_test():
    fit, frame = fit_seen(-0.05, np.random.default_rng(4))
    summary = check_distortion(fit, frame).summary()
    assert summary["significant"] is True and summary["n_corners"] == fit.n_inliers
    assert summary["rms_px_with"] < summary["rms_px_without"]


def test_the_radial_model_moves_the_frame_corners_by_k1_R_and_bend_image_inverts_it():
    frame = (639.0, 479.0)
    R = np.hypot(*frame) / 2
    corner = np.array([0.0, 0.0])
    assert np.linalg.norm(distort(corner, -0.05, frame) - corner) == pytest.approx(0.05 * R, rel=1e-12)
    assert np.array_equal(distort(np.array(frame) / 2, 0.3, frame), np.array(frame) / 2)
    _, truth = tiles()
    assert np.array_equal(bend_image(truth.image, 0.0), truth.image)


def test_the_radial_term_in_opencvs_terms_undoes_the_bend():
    frame = (639.0, 479.0)
    u = np.random.default_rng(5).uniform((0, 0), frame, (200, 2))
    for k1 in (-0.08, 0.04):
        camera = radial_intrinsics(k1, frame)
        assert camera.size == (640, 480)
        seen = distort(u, k1, frame).reshape(-1, 1, 2)
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
        back = cv2.undistortPoints(seen, camera.matrix, camera.distortion, P=camera.matrix,
                                   criteria=criteria).reshape(-1, 2)
        # OpenCV's iteration converges to round-off (measured 1e-12 px).
        assert np.abs(back - u).max() < 1e-9
    with pytest.raises(InputError):
        radial_intrinsics(float("nan"), frame)


@pytest.mark.slow
def test_a_fitted_lens_term_makes_a_bent_photo_the_pinholes():
    path, truth = tiles()
    pinhole = calibrate_image(path, "30cm")
    bent = calibrate_image(bend_image(truth.image, -0.05), "30cm", lens="radial")
    k1 = bent.intrinsics.distortion[0]
    # Measured -0.04982 +- 0.00008 (three fits: the first, on the bent corners, gives -0.0484).
    assert k1 == pytest.approx(-0.05, abs=max(4 * bent.distortion.k1_std, 3e-4))
    assert not bent.distortion.significant
    # Undistorted, the detector finds the pinhole's 78 corners (70 on the bent photo) and
    # they fit as the pinhole's do (0.035 px; bent 1.40 px).
    assert len(bent.corners) >= len(pinhole.corners) - 2
    assert bent.fit.rms_residual_px < 2 * pinhole.fit.rms_residual_px
    # The same floor frame and map: the corners' pixels agree to a fraction of a pixel
    # (resampling twice blurs the photo; measured 0.03 px).
    xy = pinhole.floor_xy[pinhole.fit.inliers]
    assert np.abs(bent.map.to_image(xy) - pinhole.map.to_image(xy)).max() < 0.3
    # A pinhole photo shows no bend: it is calibrated as it is.
    again = calibrate_image(path, "30cm", lens="radial")
    assert again.intrinsics is None and not again.lens_fitted
    assert np.array_equal(again.map.as_matrix(), pinhole.map.as_matrix())
    # The term's uncertainty widens the floor's most where the grid does not reach (the
    # frame's lower corners; measured 30-40%), little at the grid's centre.
    pq = np.array([[0.0, 479.0], [639.0, 479.0], [320.0, 240.0]])
    ratio = np.sqrt(np.trace(bent.floor_covariance(pq), axis1=1, axis2=2)
                    / np.trace(bent.fit.floor_covariance(pq), axis1=1, axis2=2))
    assert (ratio[:2] > 1.15).all() and ratio[2] < 1.05
    assert bent.summary()["lens_fitted"] and not pinhole.summary()["lens_fitted"]


@pytest.mark.slow
def test_the_floor_moves_with_the_lens_term_as_its_sensitivity_says():
    # Undistort the bent photo with a term 0.005 off and calibrate it again from scratch
    # (detection too): the floor points move as radial_sensitivity predicts.
    _, truth = tiles()
    photo = bend_image(truth.image, -0.05)
    base = calibrate_image(radial_intrinsics(-0.05, frame_of(photo.shape)).undistort(photo), "30cm")
    moved = calibrate_image(radial_intrinsics(-0.045, frame_of(photo.shape)).undistort(photo), "30cm")
    pq = np.array([[0.0, 479.0], [639.0, 479.0], [0.0, 300.0], [639.0, 300.0]])
    seen = distort(pq, -0.05, frame_of(photo.shape))
    change = (moved.map.to_floor(undistort(seen, -0.045, frame_of(photo.shape)))
              - base.map.to_floor(pq)) / 0.005
    predicted = radial_sensitivity(base.fit, -0.05, frame_of(photo.shape), pq)
    # The re-detected corners differ by their noise (0.04 px RMS) besides the term's
    # effect (2 px at the frame's corners), which moves these floor points by 0.2-0.4 cm
    # against the floor's 0.005 cm uncertainty there: agreement to a fifth.
    assert (np.linalg.norm(change - predicted, axis=1) < 0.2 * np.linalg.norm(predicted, axis=1)).all()


def test_cli_fits_the_lens_and_says_so(tmp_path, capsys):
    _, truth = tiles()
    bent = tmp_path / "wide.png"
    cv2.imwrite(str(bent), bend_image(truth.image, -0.05))
    assert main(["fit", str(bent), "--grid", "30cm", "--lens", "radial", "--json"]) == 0
    document = json.loads(capsys.readouterr().out)
    assert "radial term" in document["intrinsics"]["source"]
    assert document["intrinsics"]["distortion"][0] == pytest.approx(-0.05, abs=1e-3)
    assert not document["lens_distortion"]["significant"] and document["rms_residual_px"] < 0.1
    assert main(["fit", str(bent), "--grid", "30cm", "--lens", "radial"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert any(line.startswith("lens: radial distortion k1 = -0.0") for line in lines)
    assert any(line.startswith("lens: after undistorting, no lens distortion shows") for line in lines)
    assert main(["fit", str(tiles()[0]), "--grid", "30cm", "--lens", "radial"]) == 0
    assert "--lens radial left the photo as it is" in capsys.readouterr().out
    camera = write_camera(tmp_path / "camera.yml", -0.05, truth.image.shape)
    assert main(["fit", str(bent), "--grid", "30cm", "--lens", "radial", "--intrinsics", str(camera)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "use one" in err[0]
    with pytest.raises(InputError, match="lens must be"):
        calibrate_image(bent, "30cm", lens="fisheye")


def write_camera(path, k1, shape, focal_px=500.0, size=True):
    """An OpenCV calibration file of a lens bending as distort(., k1, frame) does: OpenCV's
    k1 is ours times (f / R)^2, its radius being in focal lengths."""
    frame = frame_of(shape)
    centre = np.array(frame) / 2
    R2 = (centre**2).sum()
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    if size:
        storage.write("image_width", shape[1])
        storage.write("image_height", shape[0])
    storage.write("camera_matrix", np.array([[focal_px, 0, centre[0]], [0, focal_px, centre[1]], [0, 0, 1.0]]))
    storage.write("distortion_coefficients", np.array([[k1 * focal_px**2 / R2, 0, 0, 0, 0]]))
    storage.release()
    return path


def test_a_camera_file_undistorts_the_photo_before_the_fit(tmp_path, capsys):
    _, truth = tiles()
    k1 = -0.05
    bent = tmp_path / "wide.png"
    cv2.imwrite(str(bent), bend_image(truth.image, k1))
    camera = write_camera(tmp_path / "camera.yml", k1, truth.image.shape)
    assert read_intrinsics(camera).size == (640, 480)
    assert main(["fit", str(bent), "--grid", "30cm", "--json"]) == 0
    plain = json.loads(capsys.readouterr().out)
    assert main(["fit", str(bent), "--grid", "30cm", "--intrinsics", str(camera), "--json"]) == 0
    undistorted = json.loads(capsys.readouterr().out)
    assert plain["lens_distortion"]["significant"] and not undistorted["lens_distortion"]["significant"]
    assert undistorted["intrinsics"]["source"] == str(camera)
    # Undistorted, the corners fit the map as the pinhole render's do (0.035 px there).
    assert undistorted["rms_residual_px"] < 0.1 < plain["rms_residual_px"]
    assert main(["fit", str(bent), "--grid", "30cm", "--intrinsics", str(camera)]) == 0
    text = capsys.readouterr().out
    assert "intrinsics: the photo undistorted with" in text and "warning:" not in text


@pytest.mark.parametrize("content, message", [
    (None, "no such camera file"),
    ("not a calibration at all", "cannot read"),
    ("%YAML:1.0\n---\nfocal: 3\n", "is not an OpenCV calibration file"),
])
def test_a_bad_camera_file_is_one_clear_line(tmp_path, capsys, content, message):
    path = tmp_path / "camera.yml"
    if content is not None:
        path.write_text(content)
    assert main(["fit", str(tiles()[0]), "--grid", "30cm", "--intrinsics", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]


def test_a_camera_calibrated_at_another_size_is_refused(tmp_path, capsys):
    camera = write_camera(tmp_path / "camera.xml", -0.05, (1200, 1600))
    assert main(["fit", str(tiles()[0]), "--grid", "30cm", "--intrinsics", str(camera)]) == 2
    err = capsys.readouterr().err
    assert "calibrated at 1600 x 1200 px and the photo is 640 x 480" in err


def test_a_bent_parquet_photo_is_fitted_and_flagged():
    # Seed 0's 29-parquet-moderate through k1 = -0.04: the robust fit's first round, at
    # the robust start's scale, once crawled past its step limit (ConvergenceError).
    kwargs = dict(scene_suite(60, seed=0))["29-parquet-moderate"]
    truth = render(**kwargs)
    calibration = calibrate_image(bend_image(truth.image, -0.04), f"{truth.spacing}{truth.unit}")
    assert calibration.fit.n_inliers >= 30
    check = calibration.distortion
    assert check.significant and check.k1 == pytest.approx(-0.04, rel=0.1)  # measured -0.0412


def test_a_bend_the_f_test_finds_is_fitted_though_it_explains_under_half():
    # Seed 0's 42-checkerboard-moderate through k1 = +0.02: the corners determine the
    # bend (measured k1 = 0.0170 +- 0.0017, p = 2e-17), but the map absorbs most of it
    # and it explains 47% of the residuals, under the warning's MIN_EXPLAINED. Left as
    # it is, the floor over the lower frame was off by 0.51 cm RMS and the stated 95%
    # radius held 1% of it; undistorted, 0.006 cm and all of it (measured).
    kwargs = dict(scene_suite(60, seed=0))["42-checkerboard-moderate"]
    truth, k1 = render(**kwargs), 0.02
    grid, photo = f"{truth.spacing}{truth.unit}", bend_image(truth.image, k1)
    plain = calibrate_image(photo, grid)
    assert plain.distortion.p_value < ALPHA and not plain.distortion.significant
    fitted = calibrate_image(photo, grid, lens="radial")
    assert fitted.lens_fitted
    assert fitted.intrinsics.distortion[0] == pytest.approx(k1, abs=4 * fitted.distortion.k1_std)
    # The reference: the pinhole render's own calibration (the same floor frame), at the
    # pinhole pixels the bent photo's pixels show.
    pinhole = calibrate_image(truth.image, grid)
    frame = pinhole.frame
    p, q = np.meshgrid(np.linspace(0, frame[0], 15), np.linspace(0.3 * frame[1], frame[1], 15))
    seen = np.column_stack([p.ravel(), q.ravel()])
    reference = pinhole.map.to_floor(undistort(seen, k1, frame))
    from floorcal.fit import error_ellipse

    def error_and_coverage(calibration, pixels):
        error = np.linalg.norm(calibration.map.to_floor(pixels) - reference, axis=1)
        radius, _, _ = error_ellipse(calibration.floor_covariance(pixels), 0.95)
        return np.sqrt(np.mean(error**2)), np.mean(error <= radius)

    rms_plain, covered_plain = error_and_coverage(plain, seen)
    rms_fitted, covered_fitted = error_and_coverage(
        fitted, undistort(seen, fitted.intrinsics.distortion[0], frame))
    assert rms_fitted < 0.05 * rms_plain and covered_plain < 0.1 and covered_fitted > 0.9


def test_moved_corners_follow_the_lens_both_ways_with_their_covariances():
    _, truth = tiles()
    bent = detect_grid(bend_image(truth.image, -0.05))
    frame = frame_of(truth.image.shape)
    moved = moved_corners(bent, 0.0, -0.05)
    # Back where the pinhole saw them: the bent photo's corners, moved, lie about as near
    # the true ones as the pinhole photo's own (median and 90th percentile 0.026 and
    # 0.074 px, the pinhole's 0.023 and 0.062; 3 of the 70, at the frame's edge where the
    # bend is strongest, are 1.7-3.7 px off: the robust fit sets such corners aside).
    shift = np.rint(np.median(truth.floor_map.to_floor(moved.image_pq) / truth.spacing - moved.grid_ij, axis=0))
    exact = truth.floor_map.to_image((moved.grid_ij + shift) * truth.spacing)
    error = np.linalg.norm(moved.image_pq - exact, axis=1)
    assert np.median(error) < 0.04 and np.percentile(error, 90) < 0.1
    assert np.median(np.linalg.norm(bent.image_pq - exact, axis=1)) > 1.0
    assert moved.residual_rms_px < 0.5 * bent.residual_rms_px  # measured 0.56 against 1.52 px
    # Moves compose, and the way back is the identity (to round-off).
    halfway = moved_corners(moved_corners(bent, 0.0, -0.02), -0.02, -0.05)
    assert np.abs(halfway.image_pq - moved.image_pq).max() < 1e-9
    assert np.abs(halfway.covariance - moved.covariance).max() < 1e-12
    back = moved_corners(moved, -0.05, 0.0)
    assert np.abs(back.image_pq - bent.image_pq).max() < 1e-9
    assert np.abs(back.covariance - bent.covariance).max() < 1e-12
    # The covariance moves with the map's derivative (central differences).
    J = np.empty((len(bent), 2, 2))
    for axis in range(2):
        step = np.zeros(2)
        step[axis] = 1e-4
        J[:, :, axis] = (undistort(distort(bent.image_pq + step, 0.0, frame), -0.05, frame)
                         - undistort(distort(bent.image_pq - step, 0.0, frame), -0.05, frame)) / 2e-4
    assert np.abs(J @ bent.covariance @ np.swapaxes(J, 1, 2) - moved.covariance).max() < 1e-8 * bent.covariance.max()
    assert np.array_equal(moved.grid_ij, bent.grid_ij) and moved.diagnostics["moved_to_k1"] == -0.05


def test_a_bent_photo_whose_undistorted_one_shows_no_grid_is_fitted_with_moved_corners(
        tmp_path, capsys, monkeypatch):
    # Where no grid is found in the undistorted photo (seed 0's 17- and 29-parquet-
    # moderate through k1 = +0.02: a seed held by a thread), the bent photo's corners are
    # moved by the lens: there the floor error fell 4 and 5 times (0.22 -> 0.056 and 0.57
    # -> 0.11 cm RMS). Here the detector is made to refuse every photo but the first.
    import floorcal.calibrate as calibrate
    from floorcal.errors import CornerDetectionError

    _, truth = tiles()
    bent = tmp_path / "wide.png"
    cv2.imwrite(str(bent), bend_image(truth.image, -0.05))
    pinhole = calibrate_image(truth.image, "30cm")
    detect, calls = calibrate.detect_grid, []

    def detect_once(image):
        calls.append(1)
        if len(calls) > 1:
            raise CornerDetectionError("no floor grid found (test)")
        return detect(image)

    monkeypatch.setattr(calibrate, "detect_grid", detect_once)
    fitted = calibrate_image(bent, "30cm", lens="radial")
    assert fitted.lens_fitted and len(calls) >= 2
    assert fitted.intrinsics.distortion[0] == pytest.approx(-0.05, abs=max(4 * fitted.distortion.k1_std, 1e-3))
    assert not fitted.distortion.significant
    xy = pinhole.floor_xy[pinhole.fit.inliers]
    assert np.abs(fitted.map.to_image(xy) - pinhole.map.to_image(xy)).max() < 0.5
    calls.clear()
    assert main(["fit", str(bent), "--grid", "30cm", "--lens", "radial"]) == 0
    lens = [line for line in capsys.readouterr().out.splitlines() if line.startswith("lens: radial")]
    assert len(lens) == 1 and "the corners are the bent photo's, moved by the lens" in lens[0]


@pytest.mark.slow
def test_cli_samples_the_posterior_of_a_fitted_lens(tmp_path, capsys):
    # The robust fit's estimate on the undistorted tiles lies 1.07 of its standard
    # deviations from the Gaussian likelihood's mode; sampling starts from the linear fit
    # to the inliers, the mode.
    _, truth = tiles()
    bent = tmp_path / "wide.png"
    cv2.imwrite(str(bent), bend_image(truth.image, -0.05))
    status = main(["fit", str(bent), "--grid", "30cm", "--lens", "radial", "--mcmc", "--json",
                   "--out", str(tmp_path / "out")])
    captured = capsys.readouterr()
    assert status == 0, captured.err
    document = json.loads(captured.out)
    assert document["lens_fitted"]
    for name, interval in document["posterior"]["parameters"].items():
        assert interval["low"] <= document["coefficients"][name] <= interval["high"], name
    assert (tmp_path / "out" / "posterior_field.png").stat().st_size > 0
