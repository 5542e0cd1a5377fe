"""Tests of floorcal.corners: detect_grid on renders with exact ground truth.

The renders come from floorcal.synthetic; a detection is compared with the truth up to
one symmetry of the lattice (axis permutation and sign flips) and a translation, fitted
once per image by benchmarks/bench_detect.py's `align`.
"""

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from floorcal import CornerDetectionError, GridCorners, InputError, detect_grid
from floorcal.synthetic import Camera, render

_BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_detect.py"
_spec = importlib.util.spec_from_file_location("bench_detect", _BENCH)
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)

# Localization bounds, px. Clean renders are exact to the renderer's prefiltering; the
# symmetry fit then lands within a few hundredths of a pixel (interpolation, aliasing).
RMS_CHECKERBOARD_PX = 0.05
RMS_TILES_PX = 0.1
# Parquet corners are located where their two block edges cross, each edge a step whose
# height changes slat by slat; the grain along the edge pulls it by a tenth or two of a
# pixel (docs/detection.md): 0.205 px on this render (0.277 from the grain's field alone).
RMS_PARQUET_PX = 0.25


def _camera(pitch=50.0, yaw=5.0, height=120.0):
    return Camera(height=height, pitch_deg=pitch, focal_px=480.0, size=(640, 480), yaw_deg=yaw,
                  roll_deg=2.0, x=7.0, y=11.0)


@pytest.fixture(scope="module")
def checkerboard():
    return render(_camera(55.0, 5.0), "checkerboard", 4.0, difficulty="easy", seed=3)


@pytest.fixture(scope="module")
def tiles():
    return render(_camera(45.0, 25.0, 140.0), "tiles", 30.0, difficulty="easy", seed=5)


@pytest.fixture(scope="module")
def parquet():
    return render(_camera(50.0, 10.0, 110.0), "parquet", 25.0, difficulty="easy", seed=2)


@pytest.fixture(scope="module")
def found(checkerboard, tiles, parquet):
    return {name: detect_grid(r.image) for name, r in
            (("checkerboard", checkerboard), ("tiles", tiles), ("parquet", parquet))}


@pytest.mark.parametrize("name, min_found, rms_px", [
    ("checkerboard", 0.98, RMS_CHECKERBOARD_PX),
    ("tiles", 0.95, RMS_TILES_PX),  # 98.6 % found (73 of 74 visible)
    ("parquet", 0.7, RMS_PARQUET_PX),
])
def test_corners_found_with_right_indices(request, found, name, min_found, rms_px):
    r = request.getfixturevalue(name)
    corners = found[name]
    assert corners.kind == name
    s = bench.score(corners.grid_ij, corners.image_pq, r)
    assert s["wrong"] == 0
    assert s["found"] >= min_found
    assert s["rms_px"] <= rms_px


def test_frame_convention(checkerboard, found):
    corners = found["checkerboard"]
    height, width = checkerboard.image.shape[:2]
    bottom = np.array([(width - 1) / 2.0, height - 1.0])
    origin = np.flatnonzero((corners.grid_ij == 0).all(axis=1))
    assert len(origin) == 1
    distances = np.linalg.norm(corners.image_pq - bottom, axis=1)
    assert distances[origin[0]] == pytest.approx(distances.min())
    # x forward: the camera looks along the floor's x (yaw 5 degrees), so the grid's x
    # is the truth's +x and y its +y: the best alignment is the identity.
    S, _, correct, _ = bench.align(corners.grid_ij, corners.image_pq, checkerboard.corners_ij,
                                   checkerboard.corners_pq)
    assert correct.all()
    np.testing.assert_array_equal(S, np.eye(2))
    # The map from the grid frame flips orientation, as every floor camera's does.
    J = np.column_stack([corners.grid_map.to_image([1.0, 0.0]), corners.grid_map.to_image([0.0, 1.0])])
    J = J - corners.grid_map.to_image([0.0, 0.0])[:, None]
    assert np.linalg.det(J) < 0


def test_grid_map_predicts_the_corners(found):
    corners = found["checkerboard"]
    predicted = corners.grid_map.to_image(corners.grid_ij.astype(float))
    rms = np.sqrt(np.mean(np.sum((predicted - corners.image_pq) ** 2, axis=1)))
    assert rms == pytest.approx(corners.residual_rms_px, rel=0.05, abs=1e-3)
    assert corners.residual_rms_px < 0.05  # a distortion-free render: a homography fits


def test_covariances_are_positive_definite(found):
    for corners in found.values():
        eig = np.linalg.eigvalsh(corners.covariance)
        assert (eig > 0).all()
        assert np.all(corners.sigma_px < 2.0)


def test_result_is_frozen_and_serializable(found):
    corners = found["tiles"]
    assert isinstance(corners, GridCorners)
    with pytest.raises(ValueError):
        corners.image_pq[0, 0] = 0.0
    record = json.loads(json.dumps(corners.as_dict()))
    assert record["corners"] == len(corners)
    assert record["frame"].startswith("grid frame: x forward")
    assert corners.image_shape == (480, 640, 3)


def test_path_input(tmp_path, checkerboard, found):
    import cv2

    path = tmp_path / "board.png"
    cv2.imwrite(str(path), cv2.cvtColor(checkerboard.image, cv2.COLOR_RGB2BGR))
    corners = detect_grid(path)
    assert corners.source == str(path)
    np.testing.assert_allclose(corners.image_pq, found["checkerboard"].image_pq, atol=0.05)


def test_gray_and_float_input(checkerboard, found):
    gray = checkerboard.image.mean(axis=2)
    corners = detect_grid(gray / 255.0)
    assert len(corners) == len(found["checkerboard"])
    np.testing.assert_allclose(corners.image_pq, found["checkerboard"].image_pq, atol=0.02)


# -- refusals ---------------------------------------------------------------------------


def test_planks_are_refused():
    r = render(_camera(45.0, 5.0), "planks", 15.0, difficulty="easy", seed=1)
    with pytest.raises(CornerDetectionError) as info:
        detect_grid(r.image)
    assert "no floor grid" in str(info.value)
    assert info.value.expected >= 12


@pytest.mark.parametrize("make", [
    lambda rng: rng.integers(0, 256, (480, 640), dtype=np.uint8),  # noise
    lambda rng: np.tile(np.linspace(0, 255, 640), (480, 1)).astype(np.uint8),  # a gradient
    lambda rng: np.full((480, 640), 128, np.uint8),  # blank
])
def test_images_without_a_grid_are_refused(make):
    with pytest.raises(CornerDetectionError):
        detect_grid(make(np.random.default_rng(0)))


# -- bad input --------------------------------------------------------------------------


def test_not_an_image_file(tmp_path):
    path = tmp_path / "notes.png"
    path.write_text("not an image")
    with pytest.raises(InputError, match="cannot read"):
        detect_grid(path)


def test_missing_file(tmp_path):
    with pytest.raises(InputError, match="no such image file"):
        detect_grid(tmp_path / "missing.jpg")


@pytest.mark.parametrize("array, message", [
    (np.zeros((0, 0), np.uint8), "too small"),
    (np.zeros((1, 1), np.uint8), "too small"),
    (np.zeros((10, 10, 2), np.uint8), "shape"),
    (np.zeros((64, 64), bool), "dtype"),
    (np.full((64, 64), np.nan), "NaN"),
    (np.full((64, 64), -1, np.int32), "0..255 or 0..65535"),
])
def test_bad_arrays(array, message):
    with pytest.raises(InputError, match=message):
        detect_grid(array)


def test_an_integer_array_of_other_type_reads_as_8_or_16_bit():
    # np.array of a list of 0..255 values is int64: once scaled by int64's largest value
    # (no grid found); it is the uint8 image.
    from floorcal.datasets import data_path
    from floorcal.images import read_image

    photo = read_image(data_path("examples", "tiles.jpg"))
    as_uint8 = detect_grid(photo)
    for array in (photo.astype(np.int64), photo.astype(np.uint16) * 257, (photo.astype(np.int32) * 257)):
        corners = detect_grid(array)
        assert np.array_equal(corners.grid_ij, as_uint8.grid_ij)
        assert np.allclose(corners.image_pq, as_uint8.image_pq, atol=1e-3)


@pytest.fixture(scope="module")
def suite():
    from floorcal.synthetic import scene_suite

    return dict(scene_suite(60, seed=0))


@pytest.mark.parametrize("scene, min_found", [
    # A hall whose ceiling lights share the floor's vanishing points: their segments,
    # beyond the horizon, once broke the line family of the receding grout lines.
    ("44-tiles-hard", 0.5),
    # Parquet whose plank seams make a wrong period of the block lines score best: the
    # second-best period gives the lattice.
    ("13-parquet-easy", 0.9),
    # A row of corners a few px from the skirting's foot, whose arms cross it: 0.676
    # of the visible corners before the final refinement cut out foreign edges, 0.716
    # with the cut, 0.635 since the line search keeps the lattice's polarity (the 8
    # corners it no longer accepts were 0.14-1.6 px off; see the test below).
    ("52-tiles-moderate", 0.6),
    # Parquet whose gray image's lines give the lattice, but whose block corners only
    # the grain locates (the orientation image's lines give half its period): refused
    # until the gray hypotheses were verified on the grain, last (0.815 found; 0.926
    # since growth on the gray image accepts block corners of lower contrast).
    ("29-parquet-moderate", 0.9),
])
def test_suite_scenes_that_once_failed(suite, scene, min_found):
    r = render(**suite[scene])
    corners = detect_grid(r.image)
    s = bench.score(corners.grid_ij, corners.image_pq, r)
    assert s["wrong"] == 0
    assert s["found"] >= min_found


@pytest.mark.parametrize("seed, scene, min_found", [
    # A grazing view (pitch 15 degrees) of a hall whose ceiling lights, nearly parallel
    # to the receding cross lines but not of them, moved those lines' far vanishing
    # point across infinity: the horizon was 4 degrees off, no period fitted, refused
    # until each pair of vanishing points was re-estimated on the floor's side of the
    # horizon through them (0.436 found).
    (1, "56-tiles-hard", 0.4),
    # Refused while only the plain vanishing points were tried (reflections of the
    # ceiling lights and a rug's border along the grout lines put them degrees off, the
    # lattices' seed centres 0.6-1.2 cells): 0.317 and 0.56 found with the robust ones
    # (0.32 and 0.56 given the true vanishing points).
    (2, "32-tiles-hard", 0.25),
    (2, "56-tiles-hard", 0.5),
    # Growth on the gray image's block corners stalled where their contrast fell under 4
    # noise sigmas (0.690 found; 0.853 accepting them down to 3).
    (2, "41-parquet-moderate", 0.8),
    # 212 visible corners, refused: the orientation image's points were degrees off (a
    # rug's texture, small far cells) and one family's lines fitted twice their period
    # best; found (0.811) on the hypotheses refined on their lattice lines, last.
    (1, "05-parquet-moderate", 0.75),
])
def test_held_out_scenes_that_once_failed(seed, scene, min_found):
    # The suites of seeds 1 and 2: scenes the detector was not tuned on.
    from floorcal.synthetic import scene_suite

    r = render(**dict(scene_suite(60, seed=seed))[scene])
    corners = detect_grid(r.image)
    s = bench.score(corners.grid_ij, corners.image_pq, r)
    assert s["wrong"] == 0
    assert s["found"] >= min_found


def _suite_scene_score(seed: int, name: str) -> dict:
    """bench_detect's score of detect_grid on one scene of the suite of `seed`."""
    from floorcal.synthetic import scene_suite

    r = render(**dict(scene_suite(60, seed=seed))[name])
    corners = detect_grid(r.image)
    return bench.score(corners.grid_ij, corners.image_pq, r)


def test_the_grain_vouches_for_block_corners_where_it_is_resolved(monkeypatch):
    # Seed 1's 05-parquet-moderate grows from a grain seed, again on the gray image; in
    # the near half (cells of 30-55 px) the slats' grain breaks the gray window's
    # symmetry (asymmetries 0.36-0.49, offsets 1.6-2.4) and growth turned the block
    # corners down there (172 of 212 visible found). Where the grain's field, refined
    # from the same prediction, agrees within 0.1 cell, they are accepted: 192, 0 wrong.
    import floorcal._detect.growth as growth

    s = _suite_scene_score(1, "05-parquet-moderate")
    assert s["wrong"] == 0
    assert s["found"] >= 0.88
    assert s["rms_px"] <= 0.55
    # Without the agreement (the grain vouching for nothing), the near half stays out.
    monkeypatch.setattr(growth, "_GRAIN_AGREE_CELLS", 0.0)
    assert _suite_scene_score(1, "05-parquet-moderate")["found"] <= 0.85


def test_the_grain_vouches_for_block_corners_grown_from_a_gray_seed(monkeypatch):
    # Seed 0's 05-parquet-moderate grows from a gray candidate's seed, with no grain
    # seed and no second growth; block corners that fail the gray image's symmetry
    # (offsets of 1.4-2.1 between opposite blocks) are vouched for by the grain's field
    # in that seed's lattice frame: 531 -> 538 of 555 visible corners, 0 wrong.
    import floorcal._detect.growth as growth

    s = _suite_scene_score(0, "05-parquet-moderate")
    assert s["wrong"] == 0
    assert s["found"] >= 0.965
    assert s["rms_px"] <= 0.35
    # Without the grain at a first growth, as before.
    init = growth._Search.__init__
    monkeypatch.setattr(growth._Search, "__init__", lambda self, pyr, shape, settings, gray, orientation=None:
                        init(self, pyr, shape, settings, gray))
    assert _suite_scene_score(0, "05-parquet-moderate")["found"] <= 0.96


def test_faint_far_lines_are_fitted_on_longer_arms():
    # Seed 2's 24-tiles-easy: the far rows' grout lines, thin at a grazing angle, show
    # 1.1-2.5 times the tiles' texture on a corner's own arms (half a cell each), and
    # growth turned 22 of their corners down (0.763 found, RMS 0.130 px); on arms
    # through the neighbouring corners they show, and fit there within 0.01-0.3 px
    # where their own arms put them up to 1.6 px off (0.931 found, RMS 0.142 px).
    s = _suite_scene_score(2, "24-tiles-easy")
    assert s["wrong"] == 0
    assert s["found"] >= 0.9
    assert s["rms_px"] <= 0.16
    assert np.max(s["errors_px"]) <= 1.0


def test_an_arm_under_a_rug_is_left_out_on_all_its_samples():
    # Seed 2's 16-tiles-moderate: a rug's border passes 0.6 px from corner (-2, 1) and
    # covers two of its arms. The Tukey weights left the arm under it only the samples
    # that happened to fit (40 times worse than the clean arm on all of them), it was
    # kept, and the corner was 0.76 px off (RMS 0.193 px over 16 corners); judged on
    # all its samples it is left out: 0.47 px (RMS 0.122 px).
    s = _suite_scene_score(2, "16-tiles-moderate")
    assert s["wrong"] == 0
    assert s["found"] >= 0.8
    assert s["rms_px"] <= 0.15
    assert np.max(s["errors_px"]) <= 0.6


def test_the_leap_frontier_is_one_step_beyond_turned_down_nodes():
    from floorcal._detect.growth import _ACCEPTED, _OUT, _REJECTED, _Grid, _leap_frontier

    grid = _Grid(radius=8)
    ij = np.array([(i, j) for i in range(-2, 3) for j in range(-2, 3)])
    grid.set(ij, _ACCEPTED, np.zeros((len(ij), 2)))
    assert len(_leap_frontier(grid)) == 0  # nothing turned down: no leap
    # Row j = 3 turned down beside the accepted block, the rest of the frontier out of
    # the frame.
    grid.set(np.array([(i, 3) for i in range(-3, 4)]), _REJECTED)
    grid.set(grid.frontier(), _OUT)
    leap = {tuple(v) for v in _leap_frontier(grid).tolist()}
    # The unseen nodes beside the turned-down row, all within Chebyshev distance 2 of
    # an accepted node: the row beyond it, and beside its two ends.
    assert leap == {(i, 4) for i in range(-4, 5)} | {(-4, 2), (-4, 3), (4, 2), (4, 3)}


def test_corners_walled_off_by_turned_down_nodes_are_reached():
    # Seed 2's 16-tiles-moderate: a rug covers a row of five corners beside the
    # lattice (turned down: asymmetric, no lines), and the three visible corners beyond
    # it were never reached (0.833 found); growth goes on one step beyond the turned-
    # down row once its frontier is exhausted, and finds them 0.01-0.05 px off.
    s = _suite_scene_score(2, "16-tiles-moderate")
    assert s["wrong"] == 0
    assert s["found"] == 1.0
    assert s["rms_px"] <= 0.13


@pytest.mark.parametrize("seed, min_found", [(1, 0.65), (2, 0.6)])
def test_a_seed_of_eight_grows_where_no_seed_has_nine(seed, min_found):
    # 20-tiles-hard of the held-out suites: a table over the near cells, far lines
    # faint. Every seed centre of the right line hypothesis has one node of its 3 x 3
    # that fails (under the table's edge, or a line that does not show); refused while
    # a seed needed nine (0.688 and 0.658 of the visible corners found from eight).
    from floorcal.synthetic import scene_suite

    r = render(**dict(scene_suite(60, seed=seed))["20-tiles-hard"])
    corners = detect_grid(r.image)
    s = bench.score(corners.grid_ij, corners.image_pq, r)
    assert s["wrong"] == 0
    assert s["found"] >= min_found
    assert corners.diagnostics["seeds"][-1].endswith("eight of nine")


@pytest.mark.parametrize("photo", [1, 2])
def test_a_parquet_seed_of_eight_on_the_grain_grows_where_no_seed_has_nine(photo):
    # Seed 0's 17-parquet-moderate, re-noised (bench_calibrate's second and third
    # photos): the right hypothesis of the orientation lines (nodes within 0.06 cell of
    # the truth) has, at every seed centre, one to five far nodes under the contrast
    # (3 noise sigmas of it, not 4) or the crossing test; refused while a point-model
    # seed needed nine (0.88 and 0.92 of the visible corners found from eight).
    corners = _parquet_photo_found(0, "17-parquet-moderate", photo, 0.8)
    assert corners.diagnostics["seeds"][-1].endswith("orientation point, eight of nine")


@pytest.mark.parametrize("scene, photo, min_found", [
    # The lattice grown on the grain stopped at a change of light (146 corners, 0.261 of
    # the visible found); grown again from its seed on the gray image's block corners,
    # 0.660.
    ("41-parquet-moderate", 1, 0.6),
    # Growth on the gray image accepts parquet's block corners from 3 noise sigmas of
    # contrast (not 4) if they correlate with the lattice's mean patch as closely as a
    # printed board's corners must: without that condition a faint corner 17 px off,
    # correlating at 0.53, steered the predictions, and 0.429 were found, not 0.630.
    ("29-parquet-moderate", 3, 0.6),
])
def test_parquet_photos_that_once_failed(scene, photo, min_found):
    # Other photos of held-out scenes (seed 2), with the noise bench_calibrate gives its
    # second and fourth photos.
    _parquet_photo_found(2, scene, photo, min_found)


def _parquet_photo_found(suite, scene, photo, min_found):
    """The corners of a re-noised photo of a parquet scene of the suite of seed `suite`
    (photo r has bench_calibrate's noise seed 1000 seed + r), asserted parquet, with no
    wrong index and at least `min_found` of the visible corners found."""
    from floorcal.synthetic import scene_suite

    kwargs = dict(scene_suite(60, seed=suite))[scene]
    truth = render(**kwargs)
    image = render(**kwargs, noise_seed=1000 * kwargs["seed"] + photo).image
    corners = detect_grid(image)
    s = bench.score(corners.grid_ij, corners.image_pq, truth)
    assert corners.kind == "parquet"
    assert s["wrong"] == 0
    assert s["found"] >= min_found
    return corners


# Tile corners within this of the exact image of their lattice point (px): the row at
# the skirting's foot of 52-tiles-moderate was up to 1.6 px off (RMS 0.44 px over all),
# when the line search took the bright strip between the last grout line and the
# skirting's foot for the grout line; the worst corner left is 0.65 px off, one of the
# far corners whose receding lines the image barely resolves (RMS 0.24 px).
WALL_FOOT_MAX_PX = 1.0
WALL_FOOT_RMS_PX = 0.3


@pytest.mark.parametrize("invert", [False, True])
def test_line_search_keeps_the_grout_polarity_at_a_wall_foot(suite, invert):
    # Inverted, the grout lines are bright: the polarity is the lattice's own, and the
    # same corners are found.
    r = render(**suite["52-tiles-moderate"])
    image = 255 - r.image if invert else r.image
    corners = detect_grid(image)
    s = bench.score(corners.grid_ij, corners.image_pq, r)
    assert s["wrong"] == 0 and s["found"] >= 0.6
    lattice = np.round(r.floor_map.to_floor(corners.image_pq) / r.spacing)
    error = np.linalg.norm(corners.image_pq - r.floor_map.to_image(lattice * r.spacing), axis=1)
    assert error.max() <= WALL_FOOT_MAX_PX
    assert np.sqrt(np.mean(error**2)) <= WALL_FOOT_RMS_PX


# The row at a wall's foot: its last grout line runs 1.5-2 px from a 30-level step (the
# skirting), which the high-passed image turns into a ridge of each sign; the line is
# fitted on the plain gray image, the step a nuisance (_detect/wall_foot). On this render
# its 11 corners came out 0.03-0.5 px off, squared Mahalanobis distances 0.0-1.8.
WALL_ROW_MIN = 10
WALL_ROW_MAX_M2 = 9.0  # (3 standard deviations)


def test_the_row_at_a_wall_foot_is_found_within_its_stated_sigmas(suite):
    r = render(**suite["40-tiles-moderate"])
    corners = detect_grid(r.image)
    s = bench.score(corners.grid_ij, corners.image_pq, r)
    assert s["wrong"] == 0
    S, t, _, _ = bench.align(corners.grid_ij, corners.image_pq, r.corners_ij, r.corners_pq)
    named = corners.grid_ij @ S.T + t
    # The visible row nearest the wall (the wall's normal is a lattice axis here).
    normal = np.asarray(r.options["wall"]["normal"])
    visible = r.corners_ij[r.visible]
    row = {tuple(ij) for ij in visible[visible @ normal == (visible @ normal).max()]}
    on_row = np.array([tuple(ij) in row for ij in named.astype(int)])
    assert len(row) == 11 and on_row.sum() >= WALL_ROW_MIN
    e = corners.image_pq[on_row] - r.floor_map.to_image(named[on_row] * r.spacing)
    m2 = np.einsum("na,nab,nb->n", e, np.linalg.inv(corners.covariance[on_row]), e)
    assert (m2 <= WALL_ROW_MAX_M2).all(), m2


def test_parquet_corners_on_their_block_edges(suite):
    # 0.324 px from the grain's field alone; the block edges take it to 0.145.
    r = render(**suite["25-parquet-easy"])
    corners = detect_grid(r.image)
    s = bench.score(corners.grid_ij, corners.image_pq, r)
    assert corners.kind == "parquet"
    assert s["wrong"] == 0 and s["found"] >= 0.97
    assert s["rms_px"] <= 0.2
    assert corners.diagnostics["edge_corners"] >= 0.9 * len(corners)


# The median squared Mahalanobis distance of an exact 2-D Gaussian covariance is 1.39;
# the bounds allow a covariance up to 4 times too large or 3 times too small.
MAHALANOBIS2_MEDIAN_RANGE = (1.39 / 4.0, 1.39 * 3.0)


def _lattice_image(size):
    """The nodes ij (size^2, 2) of a size x size lattice and their exact pixels (px) under a
    fixed homography."""
    H = np.array([[30.0, 4.0, 100.0], [2.0, 25.0, 80.0], [0.002, 0.004, 1.0]])
    ii, jj = np.meshgrid(np.arange(size), np.arange(size), indexing="ij")
    ij = np.column_stack([ii.ravel(), jj.ravel()])
    hom = np.column_stack([ij, np.ones(len(ij))]) @ H.T
    return ij, hom[:, :2] / hom[:, 2:]


def test_turned_down_edges_come_back_where_the_lattice_prefers_them():
    from floorcal._detect.parquet import _rescue_edges

    ij, exact = _lattice_image(9)
    rng = np.random.default_rng(4)
    sigma_px = 0.05
    pq_e = exact + rng.normal(0.0, sigma_px, exact.shape)
    cov_e = np.broadcast_to(sigma_px**2 * np.eye(2), (len(ij), 2, 2)).copy()
    pq, cov = pq_e.copy(), cov_e.copy()
    chosen = np.ones(len(ij), bool)
    # (2, 3): the edges turned down (a large stated deviation), the start a pixel off;
    # (6, 5): the edges 0.8 px off, the start right; (4, 7): the edges failed (not ok).
    up, right, failed = (ij == (2, 3)).all(axis=1), (ij == (6, 5)).all(axis=1), (ij == (4, 7)).all(axis=1)
    pq[up] = exact[up] + [1.0, 0.3]
    cov_e[up] = 1.6**2 * np.eye(2)
    pq[right] = exact[right]
    pq_e[right] = exact[right] + [0.0, 0.8]
    pq[failed] = exact[failed] + [1.0, 0.0]
    start_cov = 0.2**2 * np.eye(2)
    cov[up | right | failed] = start_cov
    chosen[up | right | failed] = False
    ok_e = ~failed
    out_pq, out_cov, out_chosen = _rescue_edges(ij, pq, cov, chosen, pq_e, cov_e, ok_e, 3.0)
    assert out_chosen[up] and not out_chosen[right] and not out_chosen[failed]
    # Edges stated to more than the limit stay turned down.
    assert not _rescue_edges(ij, pq, cov, chosen, pq_e, cov_e, ok_e, 1.5)[2][up]
    assert np.allclose(out_pq[up], pq_e[up]) and np.allclose(out_cov[up], cov_e[up])
    assert np.allclose(out_pq[right | failed], pq[right | failed])
    assert np.allclose(out_cov[right | failed], start_cov)
    others = ~(up | right | failed)
    assert np.array_equal(out_pq[others], pq[others]) and out_chosen[others].all()


def test_close_parquet_corners_whose_edges_were_turned_down(suite):
    # 72 px cells: 3 of 34 corners kept the grain field's estimate (1.4 px RMS, stated to
    # 0.5 to 1.5 px); their neighbours' homography prefers the edges of 2 (0.3 px off).
    # RMS 0.539 px before, 0.460 with them.
    r = render(**suite["13-parquet-easy"])
    corners = detect_grid(r.image)
    s = bench.score(corners.grid_ij, corners.image_pq, r)
    assert s["wrong"] == 0 and s["found"] >= 0.97
    assert s["rms_px"] <= 0.5
    assert corners.diagnostics["edge_corners"] >= len(corners) - 1
    lattice = np.round(r.floor_map.to_floor(corners.image_pq) / r.spacing)
    e = corners.image_pq - r.floor_map.to_image(lattice * r.spacing)
    m2 = np.einsum("na,nab,nb->n", e, np.linalg.inv(corners.covariance), e)
    assert MAHALANOBIS2_MEDIAN_RANGE[0] <= np.median(m2) <= MAHALANOBIS2_MEDIAN_RANGE[1]


@pytest.mark.slow
def test_parquet_whose_sheen_alone_alternates_is_parquet(suite):
    # 11 px cells whose grain the image does not resolve: the lattice grows on the gray
    # image's alternating tones, without X-corners. It was called a checkerboard, kept
    # the symmetry's covariances (median squared Mahalanobis distance 27.7) and had no
    # block-edge refinement.
    r = render(**suite["05-parquet-moderate"])
    corners = detect_grid(r.image)
    assert corners.kind == "parquet"
    assert not corners.diagnostics["x_corners"]
    s = bench.score(corners.grid_ij, corners.image_pq, r)
    assert s["wrong"] == 0 and s["found"] >= 0.85
    assert corners.diagnostics["edge_corners"] >= 0.8 * len(corners)
    lattice = np.round(r.floor_map.to_floor(corners.image_pq) / r.spacing)
    e = corners.image_pq - r.floor_map.to_image(lattice * r.spacing)
    m2 = np.einsum("na,nab,nb->n", e, np.linalg.inv(corners.covariance), e)
    assert MAHALANOBIS2_MEDIAN_RANGE[0] <= np.median(m2) <= MAHALANOBIS2_MEDIAN_RANGE[1]


def _block_corner(angle_deg, corner, rng, cell=30.0, slats=5, size=96, noise=0.004):
    """A parquet corner (blocks of `slats` slats, each block and slat its own random tone,
    the two grain directions a sheen apart), rendered at 4 x 4 samples a pixel and
    blurred; returns the image and the lattice-to-pixel homography."""
    import cv2

    k = 4
    q, p = (np.mgrid[0:size * k, 0:size * k] + 0.5) / k - 0.5
    a = np.deg2rad(angle_deg)
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]) * cell
    i, j = np.linalg.solve(R, np.stack([p.ravel() - corner[0], q.ravel() - corner[1]])).reshape(2, *p.shape)
    bi, bj = np.floor(i).astype(int) + 4, np.floor(j).astype(int) + 4
    along_i = (bi + bj) % 2 == 0
    slat = np.floor(np.where(along_i, j % 1.0, i % 1.0) * slats).astype(int)
    tone = (rng.uniform(-0.04, 0.04, (8, 8))[bi, bj] + rng.uniform(-0.03, 0.03, (8, 8, slats))[bi, bj, slat]
            + np.where(along_i, 0.06, -0.06))
    img = cv2.resize((0.5 * (1.0 + tone)).astype(np.float32), (size, size), interpolation=cv2.INTER_AREA)
    img = cv2.GaussianBlur(img, (0, 0), 0.7) + rng.normal(0.0, noise, (size, size)).astype(np.float32)
    H = np.array([[R[0, 0], R[0, 1], corner[0]], [R[1, 0], R[1, 1], corner[1]], [0.0, 0.0, 1.0]])
    return img, H


def test_block_edges_locate_a_corner_whatever_the_slat_tones():
    from floorcal._detect.image import _Pyramid, _noise_sigma
    from floorcal._detect.parquet import _edge_corners

    rng = np.random.default_rng(7)
    errors, m2 = [], []
    for _ in range(8):
        corner = 48.0 + rng.uniform(-0.5, 0.5, 2)
        img, H = _block_corner(rng.uniform(0.0, 90.0), corner, rng)
        start = rng.uniform(-0.02, 0.02, (1, 2))  # up to 0.85 px off
        pq, cov, ok = _edge_corners(_Pyramid(img, _noise_sigma(img)), H, start, 0)
        assert ok.all()
        e = pq[0] - corner
        errors.append(e @ e)
        m2.append(e @ np.linalg.solve(cov[0], e))
    # A tenth of a pixel (0.082 px measured), and a covariance that is not too small
    # (median 1.39 for an exact one; 0.21 measured: its scale is set for the grain of the
    # benchmark's renders, which these blocks lack, so here it errs large).
    assert np.sqrt(np.mean(errors)) <= 0.12
    assert 0.1 <= np.median(m2) <= 4.0


def test_board_border_corner_is_a_right_correspondence(suite):
    # A table leg beside the board's border makes its outer corner (28, 30) an X-corner:
    # it is the image of its lattice point (the truth lists inner corners only), and the
    # score counts it right. (The detector found it 0.14 px off; it now drops it, as the
    # leg's edge reaches its window: test_corners_along_a_table_legs_edge_are_dropped.)
    r = render(**suite["10-checkerboard-hard"])
    corners = detect_grid(r.image)
    S, t, _, _ = bench.align(corners.grid_ij, corners.image_pq, r.corners_ij, r.corners_pq, bench.match_px(r))
    border = np.array([28, 30])
    assert not (np.asarray(r.corners_ij) == border).all(axis=1).any()
    ij = np.vstack([corners.grid_ij, np.rint(np.linalg.solve(S, border - t)).astype(int)])
    pq = np.vstack([corners.image_pq, r.floor_map.to_image(border[None, :] * r.spacing)])
    s = bench.score(ij, pq, r)
    assert s["wrong"] == 0 and s["wrong_index"] == 0
    assert s["unlisted_right"] >= 1


def test_consistency_drops_bad_corners_and_keeps_their_neighbours():
    from floorcal._detect.consistency import _consistent

    ij, pq = _lattice_image(10)
    rng = np.random.default_rng(1)
    sigma_px = 0.03
    pq = pq + rng.normal(0.0, sigma_px, pq.shape)
    # A cluster of corners 3 px off (slid along a line, pulled by a chair leg): each
    # predicts its neighbours badly, and only they must go.
    bad = np.isin(ij[:, 0], (4, 5)) & np.isin(ij[:, 1], (4, 5))
    pq[bad] += [3.0, -1.0]
    cov = np.broadcast_to(sigma_px**2 * np.eye(2), (len(ij), 2, 2)).copy()
    alive = _consistent(ij, pq, cov)
    assert not alive[bad].any()
    assert alive[~bad].all()


def test_a_lattice_of_every_other_grout_line_is_no_seed(tiles):
    # Every node of the lattice of every other line is a true grout crossing: the
    # arms' tests pass at each, and its indices would be half the floor's.
    from floorcal._detect.corner_tests import _Settings
    from floorcal._detect.image import _Feature, _Pyramid, _load_gray, _noise_sigma
    from floorcal._detect.lattice_map import _translated
    from floorcal._detect.seeds import _verify_seed

    gray, _, _ = _load_gray(tiles.image)
    pyr = _Pyramid(gray, _noise_sigma(gray))
    feat = _Feature(pyr, "gray").with_model("ridge")
    Ht = tiles.floor_map.as_matrix() @ np.diag([tiles.spacing, tiles.spacing, 1.0])
    centre = np.array([320.0, 300.0])
    node = tiles.corners_ij[np.argmin(np.linalg.norm(tiles.corners_pq - centre, axis=1))]
    H1 = _translated(Ht, node)
    H2 = H1 @ np.diag([2.0, 2.0, 1.0])
    settings = _Settings()
    assert _verify_seed(feat, H1, settings, first_uncertainty_cells=0.04) is not None
    assert _verify_seed(feat, H2, settings, first_uncertainty_cells=0.04) is None


def _bent_board(seed):
    """A 12 x 12 printed board's corners as a real photo gives them: cells of 20-22 px,
    rim rows bent up to ~1 px from the homography of all (lens, a sheet not quite flat),
    and heavy-tailed errors (Student t, 3 dof: median ~0.1 px, a few 0.4 px)."""
    H = np.array([[22.0, 3.0, 300.0], [1.5, 20.0, 1100.0], [0.0008, 0.002, 1.0]])
    ii, jj = np.meshgrid(np.arange(12), np.arange(12), indexing="ij")
    ij = np.column_stack([ii.ravel(), jj.ravel()])
    hom = np.column_stack([ij, np.ones(len(ij))]) @ H.T
    pq = hom[:, :2] / hom[:, 2:]
    d = pq - pq.mean(axis=0)
    rho = np.linalg.norm(d, axis=1)
    bend_px = 3.0 * (rho / rho.max()) ** 2  # radial, barrel-like
    pq = pq + bend_px[:, None] * d / rho[:, None]
    pq = pq + 0.07 * np.random.default_rng(seed).standard_t(3, pq.shape)
    # The refinement's stated covariance on such photos: far below the real errors.
    cov = np.broadcast_to(2.5e-4 * np.eye(2), (len(ij), 2, 2)).copy()
    return ij, pq, cov


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_consistency_keeps_a_bent_board_with_heavy_tailed_errors(seed):
    # The photos IMG_0214/0215/0217 (a printed 12 x 12 board): the check once dropped
    # 5-7 right corners of each, rim corners 1-1.5 px off the homography of all and
    # corners 0.4-0.6 px off their neighbours' prediction.
    from floorcal._detect.consistency import _consistent

    ij, pq, cov = _bent_board(seed)
    assert _consistent(ij, pq, cov).all()


def test_consistency_drops_a_rim_row_slid_a_fifth_of_a_cell():
    # A row slid onto a wall's foot: on the same bent, noisy board it still goes.
    from floorcal._detect.consistency import _consistent

    ij, pq, cov = _bent_board(2)
    row = ij[:, 0] == 0
    pq[row] += [0.2 * 22.0, 0.0]
    assert not _consistent(ij, pq, cov)[row].any()


@pytest.mark.parametrize("shift_px, good_lost", [(2.0, 0), (3.0, 0), (5.0, 1)])
def test_consistency_drops_a_slid_edge_row_alone(shift_px, good_lost):
    # An edge row slid by a few pixels (a wall's foot): its own corners do not vouch for
    # each other, so it goes, and the good row beside it (whose prediction it bends)
    # stays. (The check once dropped the two good rows beside it as well.) At 5 px one
    # good corner of that row goes too: the slid corners go one at a time (each is the
    # worst only among its own neighbours), and the good one they bend most, predicted
    # by interpolation, is for a moment the worst of all.
    from floorcal._detect.consistency import _consistent

    H = np.array([[30.0, 4.0, 100.0], [2.0, 25.0, 80.0], [0.002, 0.004, 1.0]])
    ii, jj = np.meshgrid(np.arange(10), np.arange(10), indexing="ij")
    ij = np.column_stack([ii.ravel(), jj.ravel()])
    hom = np.column_stack([ij, np.ones(len(ij))]) @ H.T
    sigma_px = 0.03
    pq = hom[:, :2] / hom[:, 2:] + np.random.default_rng(0).normal(0.0, sigma_px, (len(ij), 2))
    row = ij[:, 0] == 9
    pq[row] += [shift_px, 0.0]
    cov = np.broadcast_to(sigma_px**2 * np.eye(2), (len(ij), 2, 2)).copy()
    alive = _consistent(ij, pq, cov)
    assert not alive[row].any()
    assert (~alive[~row]).sum() <= good_lost


def test_foreign_edge_cuts_the_arm_beyond_it_and_the_pairs_beside_the_line():
    from floorcal._detect.arms import _ARM_ALONG, _ARM_PAIRS, _CUT_KEEP, _CUT_KEEP_ACROSS, _cut_foreign_edges

    T, P = _ARM_ALONG, _ARM_PAIRS
    rng = np.random.default_rng(4)
    noise = 0.01
    shape = (1, 4, T, P)  # corner, arm (arms 0 and 1 are line i's), stretch along, pair across
    e = rng.normal(0.0, noise, shape)
    value = rng.normal(0.0, 0.2, shape)  # the profile's variance sets the scale of a fit
    f0 = np.repeat([True, True, False, False], T * P)
    inside = np.ones(shape, bool)
    w = np.ones(shape)
    flat = lambda a: a.reshape(1, -1)  # noqa: E731
    var_a = value.reshape(1, 4, -1).var(axis=2) + (2 * noise) ** 2
    args = (flat(value), flat(inside).astype(float), f0, var_a, noise)
    # Clean arms keep every sample.
    assert (_cut_foreign_edges(flat(w), flat(e), *args) == 1.0).all()
    # A chair leg across arm 2 from its 6th stretch on: the arm ends there, but for
    # a bad stretch in the middle of arm 3 (the line goes on beyond it).
    bad = e.copy()
    bad[0, 2, 5:] += 1.0
    bad[0, 3, 4] += 1.0
    # A wall's foot beside line i, along it: its outer two offsets on both of its arms.
    bad[0, :2, :, 4:] += 1.0
    out = _cut_foreign_edges(flat(w), flat(bad), *args).reshape(shape)
    assert (out[0, 2, 5:] == 0).all() and (out[0, 2, :5] == 1).all()
    assert (out[0, 3] == 1).all()
    assert (out[0, :2, :, 4:] == 0).all() and (out[0, :2, :, :4] == 1).all()
    assert _CUT_KEEP <= 5 and _CUT_KEEP_ACROSS <= 4



def test_pixel_correlation_of_the_pyramid_levels():
    import cv2

    from floorcal._detect.refined import _pixel_correlation

    assert _pixel_correlation(0) == (1.0, 0.0, 0.0)
    # pyrDown's taps (1 4 6 4 1)/16 against themselves two apart: 28/70 and 1/70.
    np.testing.assert_allclose(_pixel_correlation(1), (1.0, 0.4, 1.0 / 70.0), atol=1e-12)
    # Against white noise taken down two levels (512 x 512 px: the estimate's standard
    # deviation is about 1/128 = 0.008).
    noise = np.random.default_rng(0).standard_normal((2048, 2048)).astype(np.float32)
    level2 = cv2.pyrDown(cv2.pyrDown(noise))[8:-8, 8:-8].astype(float)
    for lag in (1, 2):
        measured = (level2[:, lag:] * level2[:, :-lag]).mean() / level2.var()
        assert abs(measured - _pixel_correlation(2)[lag]) < 0.03


# The median squared Mahalanobis distance of the true corner errors under the stated
# covariances, for a 2-D Gaussian 2 ln 2 = 1.39; the bounds allow for 3 photos of ~46
# corners (the median's spread) and the bias that no noise explains (interpolation,
# blur; about a third of the total here). With the refinement's samples (0.25 px apart
# on these 7 px cells) taken as independent, it was 27.
M2_MEDIAN_BOUNDS = (0.7, 3.0)


@pytest.mark.slow
def test_stated_covariances_are_honest_on_a_hard_board_of_small_cells(suite):
    kwargs = suite["10-checkerboard-hard"]
    truth = render(**kwargs)
    m2 = []
    for k in range(3):
        image = truth.image if k == 0 else render(**kwargs, noise_seed=1000 * kwargs["seed"] + k).image
        corners = detect_grid(image)
        S, t, _, _ = bench.align(corners.grid_ij, corners.image_pq, truth.corners_ij, truth.corners_pq)
        # Against the exact image of the lattice point each index names (a board's
        # border corner is one too, listed in the truth or not).
        e = corners.image_pq - truth.floor_map.to_image((corners.grid_ij @ S.T + t) * truth.spacing)
        assert (np.linalg.norm(e, axis=1) < bench.MATCH_PX).all()
        m2.append(np.einsum("na,nab,nb->n", e, np.linalg.inv(corners.covariance), e))
    median = float(np.median(np.concatenate(m2)))
    assert M2_MEDIAN_BOUNDS[0] <= median <= M2_MEDIAN_BOUNDS[1], median


def _grain_blocks(angle_deg, alternate=True, cell=24.0, size=160, period=5.0, noise=0.02, seed=0):
    """Blocks of a lattice turned angle_deg in the image, each striped along one lattice
    direction (the other one in the next block if `alternate`): chessboard parquet's
    grain. Returns the image and the lattice's homography (cell, px)."""
    q, p = np.mgrid[0:size, 0:size].astype(float)
    a = np.deg2rad(angle_deg)
    u, v = np.cos(a), np.sin(a)
    i = ((p - size / 2) * u + (q - size / 2) * v) / cell
    j = (-(p - size / 2) * v + (q - size / 2) * u) / cell
    along_i = ((np.floor(i) + np.floor(j)) % 2 == 0) if alternate else np.ones_like(i, bool)
    img = 0.5 + 0.1 * np.sin(2 * np.pi * np.where(along_i, j, i) * cell / period)
    img = img + np.random.default_rng(seed).normal(0.0, noise, img.shape)
    H = np.array([[u * cell, -v * cell, size / 2], [v * cell, u * cell, size / 2], [0.0, 0.0, 1.0]])
    return img.astype(np.float32), H


@pytest.mark.parametrize("angle_deg", [0.0, 22.5, 45.0, 80.0])
def test_grain_alternation_whatever_the_lattice_angle(angle_deg):
    # A lattice turned 45 degrees in the image has its grain's double angle all in the
    # orientation field's second component: it once read -0.16 there, not parquet.
    from floorcal.corners import _PARQUET_ALTERNATION
    from floorcal._detect.image import _Pyramid, _noise_sigma
    from floorcal._detect.parquet import _grain_alternation

    ii, jj = np.meshgrid(np.arange(-2, 2), np.arange(-2, 2), indexing="ij")
    ij = np.column_stack([ii.ravel(), jj.ravel()])
    for alternate in (True, False):
        img, H = _grain_blocks(angle_deg, alternate)
        value = _grain_alternation(_Pyramid(img, _noise_sigma(img)), H, ij)
        if alternate:
            assert value > 0.9
        else:
            assert value < -0.9 < _PARQUET_ALTERNATION


# -- speed-only rewrites: the same numbers as the plain formulas ----------------------


def test_map_is_the_homography_and_its_jacobian():
    """_map and _project (contiguous columns, in place) against the plain broadcast
    formulas, bit for bit, and the Jacobian against central differences."""
    from floorcal._detect.lattice_map import _map, _project

    rng = np.random.default_rng(4)
    H = rng.normal(size=(7, 3, 3))
    H[:, 2, :2] *= 0.2  # w = 1 + 0.2 (...) stays near 1 for |x| of a few
    H[:, 2, 2] = 1.0
    x = rng.normal(size=(7, 50, 2))
    h = H[:, None, :, :]
    u, v = x[..., 0], x[..., 1]
    w = h[..., 2, 0] * u + h[..., 2, 1] * v + h[..., 2, 2]
    p = (h[..., 0, 0] * u + h[..., 0, 1] * v + h[..., 0, 2]) / w
    q = (h[..., 1, 0] * u + h[..., 1, 1] * v + h[..., 1, 2]) / w
    pq, J = _map(H, x)
    assert np.array_equal(pq, np.stack([p, q], axis=-1))
    assert np.array_equal(_project(H, x), pq)
    assert np.array_equal(J[..., 0, 1], (h[..., 0, 1] - p * h[..., 2, 1]) / w)
    assert np.array_equal(J[..., 1, 0], (h[..., 1, 0] - q * h[..., 2, 0]) / w)
    # Central differences: relative error ~ (step / w)^2 (w ~ 0.1 at worst here: 1e-6),
    # plus rounding ~ 1e-16 / step.
    step = 1e-4
    for b in range(2):
        dx = np.zeros(2)
        dx[b] = step
        numeric = (_map(H, x + dx)[0] - _map(H, x - dx)[0]) / (2 * step)
        np.testing.assert_allclose(J[..., :, b], numeric, rtol=1e-5, atol=1e-9)


def test_column_forms_are_map_project_and_sample():
    """_map_columns, _project_columns (from H, its _entries or its _entries_repeated) and
    _sample_columns on the coordinates apart give _map's, _project's and _sample's numbers bit for bit, and
    _sample reads the image's own pixels at integer points (bilinear, 3 channels)."""
    from floorcal._detect.image import _sample, _sample_columns
    from floorcal._detect.lattice_map import (_entries, _entries_repeated, _map, _map_columns, _project,
                                              _project_columns)

    rng = np.random.default_rng(5)
    H = rng.normal(size=(6, 3, 3))
    H[:, 2, :2] *= 0.2
    H[:, 2, 2] = 1.0
    x = rng.normal(size=(6, 40, 2))
    pq, J = _map(H, x)
    for h in (H, _entries(H), _entries_repeated(H, 40)):
        (p, q), Jab = _map_columns(h, x[..., 0], x[..., 1])
        assert np.array_equal(p, pq[..., 0]) and np.array_equal(q, pq[..., 1])
        assert all(np.array_equal(Jab[a][b], J[..., a, b]) for a in range(2) for b in range(2))
    assert all(np.array_equal(c, pq[..., k]) for k, c in enumerate(_project_columns(H, x[..., 0], x[..., 1])))
    assert np.array_equal(_project(H, x), pq)
    image = rng.random((30, 40, 3)).astype(np.float32)
    pts = rng.uniform([0, 0], [39, 29], (5, 300, 2))  # 1500 points: two rows of remap's map
    assert np.array_equal(_sample_columns(image, pts[..., 0], pts[..., 1]), _sample(image, pts))
    ij = rng.integers(0, [40, 30], (2000, 2))
    np.testing.assert_array_equal(_sample(image, ij.astype(float)), image[ij[:, 1], ij[:, 0]])


def test_lattice_orientation_in_blocks_is_the_whole_image_computation(parquet, monkeypatch):
    """_lattice_orientation row block by row block (and with the pyramid's cached
    structure tensor) gives the whole image's computation bit for bit, and the field
    is the checkerboard of the two grains: opposite signs in neighbouring blocks."""
    import floorcal._detect.image as image

    gray = parquet.image.astype(np.float32)
    gray = gray.mean(axis=2).astype(np.float32) if gray.ndim == 3 else gray
    pyr = image._Pyramid(np.ascontiguousarray(gray), image._noise_sigma(gray))
    H = parquet.floor_map.as_matrix() @ np.diag([parquet.spacing, parquet.spacing, 1.0])
    tensor = pyr.structure_tensor(0)
    assert not tensor[0].flags.writeable and pyr.structure_tensor(0) is tensor
    blocks = image._lattice_orientation(pyr.level(0), pyr.level_noise(0), H, 1.0, tensor=tensor)
    monkeypatch.setattr(image, "_ORIENTATION_BLOCK_PX", 10**9)
    whole = image._lattice_orientation(pyr.level(0), pyr.level_noise(0), H, 1.0)
    assert np.array_equal(blocks, whole)
    # Block centres (i + 1/2, j + 1/2) near the image centre: the parity of i + j sets the sign.
    ij = np.array([(i, j) for i in range(-8, 9) for j in range(-8, 9)], float) + 0.5
    pq = np.array([np.asarray(parquet.floor_map.to_image(c * parquet.spacing)) for c in ij])
    inside = (pq[:, 0] > 20) & (pq[:, 0] < 620) & (pq[:, 1] > 20) & (pq[:, 1] < 460)
    value = image._sample(blocks, pq[inside])[:, 0]
    parity = (np.floor(ij[inside]).sum(axis=1) % 2) * 2 - 1
    strong = np.abs(value) > 0.1
    assert strong.sum() >= 20
    agree = np.mean(np.sign(value[strong]) == np.sign(value[strong][0]) * parity[strong] * parity[strong][0])
    assert agree >= 0.9


def test_vp_angle_is_the_plain_formula_and_the_sine_of_the_angle():
    """_vp_angle (coordinates apart, in place) against the (K, N, 2) formula it
    replaces, bit for bit, and against the angle between each segment and the
    direction from its midpoint to the point."""
    from floorcal._detect.line_families import _vp_angle

    rng = np.random.default_rng(7)
    v = rng.normal(size=(30, 3))
    mid = rng.normal(size=(40, 2))
    a = rng.uniform(0, np.pi, 40)
    d = np.column_stack([np.cos(a), np.sin(a)])
    u = v[:, None, :2] - mid[None] * v[:, None, 2:3]
    plain = np.abs(u[..., 0] * d[None, :, 1] - u[..., 1] * d[None, :, 0]) / np.maximum(np.linalg.norm(u, axis=2), 1e-300)
    got = _vp_angle(v, mid, d)
    assert np.array_equal(got, plain)
    # The point's direction from the midpoint (sign of v[2] irrelevant: a sine of a line angle).
    to = v[:, None, :2] / v[:, None, 2:3] - mid[None]
    angle = np.arctan2(to[..., 1], to[..., 0]) - a[None]
    np.testing.assert_allclose(got, np.abs(np.sin(angle)), atol=1e-12)


def test_profile_kernels_are_the_gaussian_derivatives():
    """_line_profiles' cached filters: the first derivative of the unit Gaussian (sum
    0, first moment 1), the second derivative (sum 0, second moment 2), both truncated at
    the largest scale's 3 sigmas (the largest scale loses a few % of its moments), the
    same bits as made in place, and the noise floors from their norms."""
    from floorcal._detect.arms import _profile_kernels

    for sigma in (1.0, 2.0, 3.0):
        pad = int(np.ceil(3.0 * 3.0 / 0.5))
        k1, k2, floor1, floor2, reach = _profile_kernels(sigma, pad, 0.5)
        assert _profile_kernels(sigma, pad, 0.5)[0] is k1 and not k1.flags.writeable
        k = np.arange(-pad, pad + 1) * 0.5
        g = np.exp(-0.5 * (k / sigma) ** 2)
        g /= g.sum()
        assert np.array_equal(k1, (-k / sigma**2 * g)[None, ::-1].astype(np.float32))
        # (Reversed for cv2.filter2D: k1[0, i] is the filter at offset k[i].)
        taps1, taps2 = k1[0].astype(float), k2[0].astype(float)
        tol = 1e-3 if sigma < 3.0 else 0.15  # (truncation)
        assert abs(taps1.sum()) < 1e-6 and abs((taps1 * k).sum() - 1.0) < tol
        assert abs(taps2.sum()) < tol and abs((taps2 * k**2).sum() - 2.0) < 2 * tol
        assert floor1 == pytest.approx(0.8 * np.linalg.norm(taps1), rel=1e-6)
        assert reach.shape == (1, 2 * int(np.ceil(3 * sigma / 0.5)) + 1)


def test_point_model_sums_are_the_plain_sums():
    """_projected and _row_sum (channel by channel) give the reductions they replace bit
    for bit, on values spread over many orders of magnitude."""
    from floorcal._detect.refine import _projected, _row_sum

    rng = np.random.default_rng(3)
    samples = (rng.normal(size=(9, 50, 3, 2)) * np.exp(4 * rng.normal(size=(9, 50, 3, 2)))).astype(np.float32)
    project = rng.normal(size=(9, 1, 1, 2))
    assert np.array_equal(_projected(samples, project), (samples * project).sum(-1))
    rows = rng.normal(size=(9, 50, 6)) * np.exp(4 * rng.normal(size=(9, 50, 6)))
    theta = rng.normal(size=(9, 6))
    assert np.array_equal(_row_sum(rows, theta, 2), (rows[..., 2:] * theta[:, None, 2:]).sum(axis=2))


# A synthetic board's corners, refined by point symmetry from 0.05 cells off, land
# within this of the truth (px; measured 0.045 px at most, 0.013 px median: the image's
# noise of 0.01 and its 0.7 px blur).
BOARD_REFINE_MAX_PX = 0.08


def test_point_model_refines_a_board_to_its_true_corners():
    """The point-symmetry refinement (_refine, one level) of the corners of a board
    drawn through a known homography (4 x 4 supersampled, area-averaged, blurred, with
    noise), from starts 0.05 cells off: every corner within BOARD_REFINE_MAX_PX of its
    true position (the area average shifts the pixel grid by 3/8 px)."""
    import cv2

    from floorcal._detect.image import _Feature, _noise_sigma, _Pyramid
    from floorcal._detect.lattice_map import _apply
    from floorcal._detect.refine import _refine, _symmetric_window, _window_design

    H = np.array([[30.0, 6.0, 300.0], [-4.0, 26.0, 220.0], [2e-4, 6e-4, 1.0]])
    hgt, wid, ss = 480, 640, 4
    qq, pp = np.mgrid[0:hgt * ss, 0:wid * ss].astype(float) / ss
    X = np.stack([pp, qq, np.ones_like(pp)], -1) @ np.linalg.inv(H).T
    board = (np.floor(X[..., 0] / X[..., 2]) + np.floor(X[..., 1] / X[..., 2])) % 2
    img = cv2.resize(board.astype(np.float32), (wid, hgt), interpolation=cv2.INTER_AREA) * 0.6 + 0.2
    img = cv2.GaussianBlur(img, (0, 0), 0.7) + np.random.default_rng(1).normal(0, 0.01, img.shape).astype(np.float32)
    img = np.ascontiguousarray(img, np.float32)
    ij = np.array([(a, b) for a in range(-7, 8) for b in range(-6, 7)], float)
    pq = _apply(H, ij) - (ss - 1) / (2 * ss)
    inside = (pq[:, 0] > 30) & (pq[:, 0] < wid - 30) & (pq[:, 1] > 30) & (pq[:, 1] < hgt - 30)
    ij, pq = ij[inside], pq[inside]
    assert len(ij) > 100
    ref = _refine(_Feature(_Pyramid(img, _noise_sigma(img)), "gray"), H,
                  ij + np.random.default_rng(0).uniform(-0.05, 0.05, ij.shape))
    assert ref.ok.all()
    assert np.linalg.norm(ref.pq - pq, axis=1).max() < BOARD_REFINE_MAX_PX
    # The window, made once per size: one of each symmetric pair, read-only.
    delta, weight, quadrant = _symmetric_window(24)
    assert _symmetric_window(24)[0] is delta and not delta.flags.writeable
    assert delta.shape == (288, 2) and (delta[:, 0] > 0).all() and len(np.unique(delta, axis=0)) == 288
    # The design's nuisance columns and delta's coordinates, made once from it: the same numbers.
    nuisance, du, dv = _window_design(24)
    assert _window_design(24)[0] is nuisance and not nuisance.flags.writeable
    assert np.array_equal(nuisance, np.column_stack([-quadrant, quadrant - 1.0, -2.0 * delta]))
    assert np.array_equal(du, delta[:, 0]) and np.array_equal(dv, delta[:, 1]) and du.flags.c_contiguous


def test_sample_in_one_row_is_the_block_of_rows(monkeypatch):
    """_sample_columns's one row of maps (up to _REMAP_ROW_MAX points) and its block of
    rows of 1024 give the same samples bit for bit, of 1, 3 and 6 channels, strided or
    not, and both read the image's pixels at integer points."""
    import floorcal._detect.image as image

    rng = np.random.default_rng(11)
    for channels in (1, 3, 6):
        img = rng.random((48, 64, channels)).astype(np.float32)
        img = img[:, :, 0] if channels == 1 else img
        for shape in [(7,), (9, 576), (3, 16, 101), (1, image._REMAP_ROW_MAX)]:
            p, q = rng.uniform(-3, 66, shape), rng.uniform(-3, 50, shape)
            if len(shape) == 2:
                p = np.asfortranarray(p)  # a strided layout
            one = image._sample_columns(img, p, q)
            with monkeypatch.context() as m:
                m.setattr(image, "_REMAP_ROW_MAX", 0)
                block = image._sample_columns(img, p, q)
            assert one.shape == shape + (channels,) and np.array_equal(one, block)
        ij = rng.integers(0, [64, 48], (500, 2))
        got = image._sample_columns(img, ij[:, 0].astype(float), ij[:, 1].astype(float))
        np.testing.assert_array_equal(got.reshape(500, channels), img[ij[:, 1], ij[:, 0]].reshape(500, channels))


def test_masked_median_is_numpys():
    """_masked_median, all rows at once, is np.median of each row's masked values bit
    for bit (odd and even counts, ties), 0 for a row with none, NaN where one is."""
    from floorcal._detect.corner_tests import _masked_median

    rng = np.random.default_rng(2)
    for trial in range(300):
        n, k = rng.integers(1, 12), rng.integers(1, 40)
        values = np.abs(rng.normal(size=(n, k)))
        if trial % 2:
            values = np.round(values, 1)
        mask = rng.random((n, k)) < rng.random()
        plain = np.array([np.median(v[m]) if m.any() else 0.0 for v, m in zip(values, mask)])
        assert np.array_equal(_masked_median(values, mask), plain)
    values = np.array([[1.0, np.nan, 3.0], [1.0, np.nan, 3.0]])
    got = _masked_median(values, np.array([[True, True, True], [True, False, True]]))
    assert np.isnan(got[0]) and got[1] == 2.0


def test_periodic_fit_finds_the_period_of_lines_with_gaps_and_a_stray():
    """_periodic_fit on line positions every 0.7 (from 0.3, a few missing, 0.004 of
    jitter, one stray line between): the best period is 0.7 at one of the lines'
    phases, its score is the weight on it times the square of the share of the lines it
    predicts that are there (n lines of weight 50 on, of the span's), and a second
    period, if any, differs from it by more than a tenth."""
    from floorcal._detect.line_families import _periodic_fit

    rng = np.random.default_rng(4)
    k = np.array([0, 1, 2, 4, 5, 6, 7, 9])
    U = np.sort(np.concatenate([0.3 + 0.7 * k + rng.normal(0, 0.004, len(k)), [0.3 + 0.7 * 2.5]]))
    W = np.full(len(U), 50.0)
    S = np.full(len(U), 0.01)  # u per px: cells of 70 px
    fits = _periodic_fit(U, W, S)
    T, phase, score = fits[0]
    assert T == pytest.approx(0.7, abs=0.01)
    assert np.min(np.abs((U - phase) / 0.7 - np.round((U - phase) / 0.7))) < 0.02
    z = (U - phase) / T
    on = np.abs(z - np.round(z)) * T < 0.01 * 2.0 + 0.06 * T
    span = np.ptp(np.round(z[on])) + 1
    assert on.sum() >= 7 and score == pytest.approx(50.0 * on.sum() * (len(np.unique(np.round(z[on]))) / span) ** 2)
    assert all(abs(t - T) > 0.1 * T for t, _, _ in fits[1:])


def test_board_candidates_x_corner_tests_in_one_batch(checkerboard):
    """The board stage's X-corner tests of the strongest saddles in one batch are each
    candidate's test alone, and the board's corners among them pass."""
    from floorcal._detect.growth import _x_corner_candidates
    from floorcal._detect.image import _Feature, _Pyramid, _load_gray, _noise_sigma
    from floorcal._detect.seeds import _candidates, _cached_directions

    gray, _, _ = _load_gray(checkerboard.image)
    pyr = _Pyramid(gray, _noise_sigma(gray))
    cand = _candidates(pyr, 0, 4, per_level=200, kinds=(0,))
    ranked = np.lexsort((-cand.level, cand.rank))[:30]
    dirs = _cached_directions(_Feature(pyr, "gray"), cand, ranked)
    has = ~np.isnan(dirs).any(axis=(1, 2))
    batch = _x_corner_candidates(pyr, cand, ranked[has], dirs[has])
    alone = [bool(_x_corner_candidates(pyr, cand, ranked[has][k:k + 1], dirs[has][k:k + 1])[0])
             for k in range(has.sum())]
    assert batch.tolist() == alone
    # Candidates within 1.5 px of a true corner of the board are X-corners.
    near = np.min(np.linalg.norm(cand.pq[ranked[has]][:, None] - checkerboard.corners_pq[None], axis=2), axis=1) < 1.5
    assert near.sum() >= 10 and batch[near].mean() >= 0.9


def test_seed_pretests_refuse_block_seams_early_and_keep_true_seeds(tiles, parquet, monkeypatch):
    """The seeds' cheap tests before the finer refinements: a parquet's block seams in the
    gray image, taken for grout lines, stop at the coarse level (one refinement level,
    no line presence at the end); a true tile seed and a true parquet seed on the grain
    still verify."""
    import floorcal._detect.seeds as seeds
    from floorcal._detect.corner_tests import _Settings
    from floorcal._detect.image import _Feature, _Pyramid, _load_gray, _noise_sigma
    from floorcal._detect.lattice_map import _translated

    def setup(r):
        gray, _, _ = _load_gray(r.image)
        pyr = _Pyramid(gray, _noise_sigma(gray))
        H = r.floor_map.as_matrix() @ np.diag([r.spacing, r.spacing, 1.0])
        node = r.corners_ij[np.argmin(np.linalg.norm(r.corners_pq - [320.0, 300.0], axis=1))]
        return pyr, _translated(H, node)

    settings = _Settings()
    pyr, H = setup(parquet)
    calls = []
    refine_fine = seeds._refine_fine


    def recorded(*a, **k):
        out = refine_fine(*a, **k)
        calls.append(out is None)
        return out

    monkeypatch.setattr(seeds, "_refine_fine", recorded)
    gray_ridge = _Feature(pyr, "gray").with_model("ridge")
    assert seeds._verify_seed(gray_ridge, H, settings, first_uncertainty_cells=0.04) is None
    # Its nodes pass the other coarse tests (they did refine on, before the presence
    # there); the coarse test says no: the refinement stopped there.
    assert calls == [True]
    assert seeds._verify_seed(_Feature(pyr, "orientation"), H, settings, first_uncertainty_cells=0.04) is not None
    pyr, H = setup(tiles)
    assert seeds._verify_seed(_Feature(pyr, "gray").with_model("ridge"), H, settings,
                              first_uncertainty_cells=0.04) is not None


# A parquet corner is where four blocks meet: across every half-arm the block changes
# (tone or grain). On the true lattice of a render every visible corner shows it
# (measured: all of 01-parquet-easy's 104, 553 of 05-parquet-moderate's 555); slid a
# quarter of a cell along a block's edge (its crossing line inside a block, where a plank
# seam may pass for the edge), 81 % and 92 % of a quarter of 01's corners no longer do.
# (05's cells, 11 px, are too small: the grain's field, smoothed over 2.5 px, does not
# resolve a quarter of one, under the 3 px that makes a corner wrong.)
BLOCKS_KEPT_TRUE = 0.97
BLOCKS_DROPPED_SLID = 0.6


@pytest.mark.parametrize("scene, slides", [
    ("01-parquet-easy", ([0.25, 0.0], [0.0, -0.25])),
    ("05-parquet-moderate", ()),
])
def test_a_parquet_corner_slid_along_a_block_edge_is_not_where_blocks_meet(suite, scene, slides):
    from floorcal._detect.corner_tests import _blocks_meet
    from floorcal._detect.image import _Pyramid, _load_gray, _noise_sigma
    from floorcal._detect.lattice_map import _fit_lattice

    r = render(**suite[scene])
    gray, _, _ = _load_gray(r.image)
    pyr = _Pyramid(gray, _noise_sigma(gray))
    ij, pq = r.corners_ij[r.visible], r.corners_pq[r.visible]
    H = _fit_lattice(ij, pq)
    x = ij.astype(float)
    assert _blocks_meet(pyr, H, x).mean() >= BLOCKS_KEPT_TRUE
    # A quarter of the corners slid (the lattice's median change, the unit of the test,
    # stays that of its right corners).
    slid = np.arange(len(x)) % 4 == 0
    for shift in slides:
        meet = _blocks_meet(pyr, H, x + np.where(slid[:, None], shift, 0.0))
        assert meet[~slid].mean() >= BLOCKS_KEPT_TRUE
        assert (~meet[slid]).mean() >= BLOCKS_DROPPED_SLID


@pytest.mark.parametrize("scene, photo", [
    # A photo of seed 2's whose corner came out with the right index but 5-13 px off
    # (slid along a block's edge, its crossing line a plank seam): 1 of 19. (Its 41-
    # parquet-moderate, photo 2, had 7 of 24 so, on a lattice grown on the grain that
    # stalled; grown again on the gray image it has 350 corners, none off.)
    ("53-parquet-moderate", 1),
])
def test_parquet_corners_slid_onto_a_plank_seam_are_dropped(scene, photo):
    from floorcal.synthetic import scene_suite

    kw = dict(scene_suite(60, seed=2))[scene]
    truth = render(**kw)
    corners = detect_grid(render(**kw, noise_seed=1000 * int(kw["seed"]) + photo).image)
    s = bench.score(corners.grid_ij, corners.image_pq, truth)
    assert corners.kind == "parquet"
    assert s["wrong"] == 0
    assert corners.diagnostics["dropped_blocks"] >= 1


@pytest.mark.parametrize("scene", ["01-parquet-easy", "05-parquet-moderate"])
def test_a_lattice_of_every_third_parquet_line_is_told_from_the_floors(suite, scene):
    # The true lattice of a render, and the lattice of every third of its lines of one
    # family (its nodes are true corners too, and its cells alternate).
    from floorcal._detect.corner_tests import _every_third_line
    from floorcal._detect.image import _Pyramid, _load_gray, _noise_sigma
    from floorcal._detect.lattice_map import _fit_lattice

    r = render(**suite[scene])
    gray, _, _ = _load_gray(r.image)
    pyr = _Pyramid(gray, _noise_sigma(gray))
    ij, pq = r.corners_ij[r.visible], r.corners_pq[r.visible]
    H = _fit_lattice(ij, pq)
    assert not _every_third_line(pyr, H, ij)
    for family in (0, 1):
        on = ij[:, family] % 3 == 0
        stretch = np.diag([1.0, 1.0, 1.0])
        stretch[family, family] = 3.0
        sub = ij[on].astype(float)
        sub[:, family] /= 3.0
        assert _every_third_line(pyr, H @ stretch, sub)


def test_a_photo_whose_lattice_is_every_third_parquet_line_is_refused():
    # Seed 1's 17-parquet-moderate, the noise of bench_calibrate's fourth photo: a line
    # hypothesis of the alternative period grew 15 corners on every third block line of
    # one family, 12 of them 28-300 px from the place their index names.
    from floorcal.synthetic import scene_suite

    kwargs = dict(scene_suite(60, seed=1))["17-parquet-moderate"]
    with pytest.raises(CornerDetectionError, match="a third of a cell"):
        detect_grid(render(**kwargs, noise_seed=1000 * kwargs["seed"] + 3).image)


def test_a_grout_seed_that_stops_at_its_coarse_level_says_so(tiles, parquet):
    """_verify_seed's `stopped`: a gray-line hypothesis whose first seed centre stops at
    its coarse level is abandoned (growth._find_lattice). A lattice of the tiles' period
    half a cell off (its nodes at the tiles' centres) stops there, for want of crossings;
    the true tile seed, and a parquet's block seams taken for grout (they stop later, at
    the lines' presence), do not say so."""
    import floorcal._detect.seeds as seeds
    from floorcal._detect.corner_tests import _Settings
    from floorcal._detect.image import _Feature, _Pyramid, _load_gray, _noise_sigma
    from floorcal._detect.lattice_map import _translated

    def verify(r, offset):
        gray, _, _ = _load_gray(r.image)
        pyr = _Pyramid(gray, _noise_sigma(gray))
        H = r.floor_map.as_matrix() @ np.diag([r.spacing, r.spacing, 1.0])
        node = r.corners_ij[np.argmin(np.linalg.norm(r.corners_pq - [320.0, 300.0], axis=1))]
        stopped: list = []
        seed = seeds._verify_seed(_Feature(pyr, "gray").with_model("ridge"), _translated(H, node + offset),
                                  _Settings(), first_uncertainty_cells=0.04, stopped=stopped)
        return seed, stopped

    seed, stopped = verify(tiles, np.array([0.5, 0.5]))
    assert seed is None and stopped == [True]
    seed, stopped = verify(tiles, np.zeros(2))
    assert seed is not None and stopped == []
    seed, stopped = verify(parquet, np.zeros(2))
    assert seed is None and stopped == []


def test_parquet_corners_are_stated_with_their_edges_covariance_alone(suite, monkeypatch):
    """A parquet lattice grown on the gray image (05-parquet-moderate: its grain is not
    resolved) is stated with its block edges' covariances: the pixels' covariance of the
    final refinement (_pixel_sandwich), which the gray image's tiles and boards state, is
    not made for it; its corners are right."""
    import floorcal._detect.refined as refined

    calls = []
    sandwich = refined._pixel_sandwich

    def counted(*a, **k):
        calls.append(1)
        return sandwich(*a, **k)

    monkeypatch.setattr(refined, "_pixel_sandwich", counted)
    r = render(**suite["05-parquet-moderate"])
    corners = detect_grid(r.image)
    assert corners.kind == "parquet" and corners.diagnostics["feature"] == "gray"
    assert calls == []
    s = bench.score(corners.grid_ij, corners.image_pq, r)
    assert s["wrong"] == 0 and s["found"] >= 0.9
    assert corners.diagnostics["edge_corners"] >= 0.8 * len(corners)


def test_line_normal_is_the_inverse_jacobians_row():
    """_line_normal: the unit gradient of lattice coordinate `family` in the image (row
    `family` of the inverse Jacobian), up to sign, perpendicular to the line's own image
    direction (column 1 - family of the Jacobian)."""
    from floorcal._detect.corner_tests import _line_normal

    J = np.random.default_rng(4).normal(size=(50, 3, 2, 2)) * [[30.0, 5.0], [2.0, 20.0]]
    for family in (0, 1):
        n = _line_normal(J, family)
        row = np.linalg.inv(J)[..., family, :]
        row /= np.linalg.norm(row, axis=-1, keepdims=True)
        assert np.allclose(np.abs((n * row).sum(axis=-1)), 1.0, atol=1e-12)
        assert np.allclose((n * J[..., :, 1 - family]).sum(axis=-1), 0.0, atol=1e-9)
        assert np.allclose(np.linalg.norm(n, axis=-1), 1.0, atol=1e-12)


@pytest.mark.parametrize("step", [-0.12, 0.3, 0.0])
def test_a_grout_line_beside_a_step_is_fitted_with_the_step_as_nuisance(step):
    # A dark line 0.04 deep (blur 0.8 px) at p = 100.3, a step `step` high 2 px beyond
    # it (blur 0.9 px), pixel noise 0.005: the line is found where it is, within its
    # stated standard deviation; without a step, no step is recognized.
    from scipy.special import ndtr

    from floorcal._detect.image import _Pyramid
    from floorcal._detect.wall_foot import _wall_line_fit

    p = np.arange(200.0)[None, :] * np.ones((200, 1))
    image = 0.5 - 0.04 * np.exp(-0.5 * ((p - 100.3) / 0.8) ** 2) + step * ndtr((p - 102.3) / 0.9)
    image = image + np.random.default_rng(4).normal(0.0, 0.005, image.shape)
    H = np.array([[[40.0, 0.0, 20.0], [0.0, 40.0, 20.0], [0.0, 0.0, 1.0]]])  # lattice (2, 2) at (100, 100)
    offset, sigma, found, side, height, depth = _wall_line_fit(
        _Pyramid(image.astype(np.float32), 0.005), H, np.array([[2.0, 2.0]]), 0, 0, 1.0)
    assert found[0] == (step != 0.0)
    if step:
        assert side[0] == 1.0 and abs(height[0] - abs(step)) < 0.02 and abs(depth[0] - 0.04) < 0.01
        assert abs(offset[0] * 40.0 - 0.3) <= 3.0 * sigma[0] * 40.0
        assert sigma[0] * 40.0 < 0.25


def test_a_foreign_edge_along_corners_drops_them_and_one_beside_them_does_not():
    from floorcal._detect.refine import _foreign_edge, _residual_energy, _symmetric_window

    # Pairs of the symmetric window (+-0.42 cell), residuals of noise 1 (over twice its variance: 1
    # on average), and a foreign edge along v = c: where one end of a pair lies beyond
    # it (|v| > c) the pair's residual is the edge's step, 8 noise sigmas. 40 corners
    # on a 5 x 8 lattice.
    delta, weight, _ = _symmetric_window(24)
    rng = np.random.default_rng(1)
    ij = np.stack(np.meshgrid(np.arange(5), np.arange(8), indexing="ij"), axis=-1).reshape(-1, 2)
    n = len(ij)
    e = rng.normal(0.0, np.sqrt(2.0), (n, len(delta)))
    w0 = np.broadcast_to(weight, e.shape)
    # An edge 0.05 cell from two neighbouring corners (an occluder's, along a column),
    # 0.3 cell from a third, and 0.05 cell from a lone fourth far from them.
    along, beside, lone = [0, 1], 20, 38
    for k, c in [(k, 0.05) for k in along] + [(beside, 0.3), (lone, 0.05)]:
        e[k] += np.where(np.abs(delta[:, 1]) > c, 8.0, 0.0)
    energy = _residual_energy(e, w0, delta, 1.0)
    assert np.allclose(np.median(energy, axis=0), 1.0, atol=0.2)
    # Beside the corner the edge raises the whole window's energy, not its inner half's:
    # Tukey's weights keep the clean pairs there, and the corner stays.
    assert energy[beside, 0] > 4.0 and energy[beside, 1] < 1.5
    drop = _foreign_edge(energy, ij)
    assert drop[along].all() and drop.sum() == 2
    # A lone corner over both ratios stays: an occluder's edge passes several.
    assert energy[lone, 1] > 4.0 and not drop[lone]
    # Too few corners to have a median: none goes; nor one whose energy is not finite.
    assert not _foreign_edge(energy[:1], ij[:1]).any()
    energy[along[0]] = np.nan
    assert not _foreign_edge(energy, ij)[along].any()


def test_corners_along_a_table_legs_edge_are_dropped(suite):
    # Seed 0's 10-checkerboard-hard: a small far board (7 px cells) whose column of
    # corners at the rim of the visible part lies 0.1-1.3 px from a table leg's edge; they
    # were 0.4-0.9 px off at 4-8 of their stated sigmas (RMS 0.246 px over 47 corners,
    # floor error 4.0 times its Cramer-Rao bound). Their symmetry residual is 3.4-6.6
    # times the lattice's median: they go (RMS 0.110 px over 40).
    r = render(**suite["10-checkerboard-hard"])
    corners = detect_grid(r.image)
    s = bench.score(corners.grid_ij, corners.image_pq, r)
    assert s["wrong"] == 0
    assert s["found"] >= 0.95
    assert np.max(s["errors_px"]) <= 0.35
    assert s["rms_px"] <= 0.15


def test_parquet_tries_the_grain_before_the_gray_images_other_seeds():
    # Seed 0's 17-parquet-moderate: the gray image's first seed (its block seams, steps
    # and not ridges: the lines of one node of nine show at the coarse level) stops, and
    # the orientation image's hypotheses come before the gray image's other 15 seeds,
    # which all fail (20 seeds were verified before, 0.6 s; now 5). The lattice is the
    # one found before (0.92 of the visible corners, 0 wrong, RMS 0.414 px).
    from floorcal.synthetic import scene_suite

    r = render(**dict(scene_suite(60, seed=0))["17-parquet-moderate"])
    corners = detect_grid(r.image)
    assert corners.diagnostics["seeds"] == ["orientation lines: hypothesis 0, node 3, orientation point"]
    assert corners.diagnostics["seeds_tried"] <= 6
    s = bench.score(corners.grid_ij, corners.image_pq, r)
    assert s["wrong"] == 0
    assert s["found"] >= 0.9
    assert s["rms_px"] <= 0.45


def test_frame_nodes_count_the_lattices_nodes_in_the_frame():
    from floorcal._detect.corner_tests import _Settings
    from floorcal._detect.growth import _ACCEPTED, _REJECTED, _Grid, _more_frame_nodes

    # 20 px cells, node (0, 0) at (10, 10): 32 x 24 = 768 nodes in a 640 x 480 frame.
    grid = _Grid(radius=8)
    ij = np.array([(i, j) for i in range(3, 8) for j in range(3, 8)])
    grid.set(ij, _ACCEPTED, ij * 20.0 + 10.0)
    assert _more_frame_nodes(grid, (480, 640), _Settings(), 767)
    assert not _more_frame_nodes(grid, (480, 640), _Settings(), 768)
    # The accepted and turned-down nodes alone may already be more than the limit.
    grid.set(np.array([(i, 2) for i in range(3, 8)]), _REJECTED)
    assert _more_frame_nodes(grid, (480, 640), _Settings(), 29)
    # A lattice whose lines are under settings.min_spacing_px apart has no nodes there.
    fine = _Grid(radius=8)
    fine.set(ij, _ACCEPTED, ij * 2.0 + 10.0)
    assert not _more_frame_nodes(fine, (480, 640), _Settings(), 0)


@pytest.mark.parametrize("scene, second, feature", [("25-parquet-easy", False, "orientation"),
                                                    ("29-parquet-moderate", True, "gray")])
def test_a_grain_lattice_covering_the_frame_is_not_grown_again_on_the_gray_image(scene, second, feature,
                                                                                 monkeypatch):
    # Seed 0's 25-parquet-easy: the grain's lattice has 49 of the 53 nodes it puts in
    # the frame; the gray image's growth (17 corners, 37 ms) cannot reach 1.1 times as
    # many and is not made. 29-parquet-moderate's (41 of 232) is, and kept (49 corners).
    import floorcal._detect.growth as growth
    from floorcal.synthetic import scene_suite

    kinds = []
    grow = growth._grow

    def counted(feat, *args, **kwargs):
        kinds.append(feat.kind)
        return grow(feat, *args, **kwargs)

    monkeypatch.setattr(growth, "_grow", counted)
    r = render(**dict(scene_suite(60, seed=0))[scene])
    corners = detect_grid(r.image)
    assert kinds == (["orientation", "gray"] if second else ["orientation"])
    assert corners.diagnostics["feature"] == feature
    assert bench.score(corners.grid_ij, corners.image_pq, r)["wrong"] == 0


def test_a_grain_seed_counts_its_coarse_nodes(parquet):
    """_verify_seed's `coarse_nodes`: the nodes that count at the coarsest level. A grain
    hypothesis whose first seed centre counts _GRAIN_FIRST_COARSE_MAX or fewer is
    abandoned (growth._find_lattice): a lattice of the parquet's period half a cell off
    (its nodes at the blocks' centres) counts so; the true seed counts all nine."""
    import floorcal._detect.seeds as seeds
    from floorcal._detect.corner_tests import _Settings
    from floorcal._detect.growth import _GRAIN_FIRST_COARSE_MAX
    from floorcal._detect.image import _Feature, _Pyramid, _load_gray, _noise_sigma
    from floorcal._detect.lattice_map import _translated

    gray, _, _ = _load_gray(parquet.image)
    pyr = _Pyramid(gray, _noise_sigma(gray))
    H = parquet.floor_map.as_matrix() @ np.diag([parquet.spacing, parquet.spacing, 1.0])
    node = parquet.corners_ij[np.argmin(np.linalg.norm(parquet.corners_pq - [320.0, 300.0], axis=1))]

    def verify(offset):
        coarse: list = []
        seed = seeds._verify_seed(_Feature(pyr, "orientation"), _translated(H, node + offset), _Settings(),
                                  first_uncertainty_cells=0.04, coarse_nodes=coarse)
        return seed, coarse

    seed, coarse = verify(np.zeros(2))
    assert seed is not None and coarse == [9]
    seed, coarse = verify(np.array([0.5, 0.5]))
    assert seed is None and len(coarse) == 1 and coarse[0] <= _GRAIN_FIRST_COARSE_MAX


def test_line_directions_are_the_plain_computation(parquet):
    """_directions_batch's shortcuts (the bins without numpy's remainder, the cosine only
    where a sample's bin leaves it in doubt) give the plain computation's directions, to
    the bit, on both features."""
    from floorcal._detect.image import _Feature, _Pyramid, _load_gray, _noise_sigma, _sample
    from floorcal._detect.seeds import _candidates, _directions_batch

    def plain(feat, pq, level, radius):
        n, S, C, scale = len(pq), feat.sampler(level), feat.channels, 2.0**-level
        r = np.linspace(0.3, 1.0, 4)[:, None] * radius * scale
        angle = np.linspace(0.0, 2 * np.pi, 64, endpoint=False)[None, :]
        ring = np.stack([r * np.cos(angle), r * np.sin(angle)], axis=-1).reshape(-1, 2)
        g = _sample(S, pq[:, None, :] * scale + ring[None])
        gp, gq = g[..., C:2 * C].reshape(n, -1), g[..., 2 * C:].reshape(n, -1)
        weight = gp**2 + gq**2
        double = np.arctan2(2 * gp * gq, gp**2 - gq**2)
        k = ((double % (2 * np.pi)) / (2 * np.pi) * 72).astype(int) % 72
        hist = np.bincount((np.arange(n)[:, None] * 72 + k).ravel(), weight.ravel(), n * 72).reshape(n, 72)
        hist = hist + 0.5 * np.roll(hist, 1, axis=1) + 0.5 * np.roll(hist, -1, axis=1)
        first = np.argmax(hist, axis=1)
        masked = hist.copy()
        masked[np.arange(n)[:, None], (first[:, None] + np.arange(-9, 10)[None]) % 72] = 0.0
        second = np.argmax(masked, axis=1)
        weak = masked[np.arange(n), second] < 0.2 * hist[np.arange(n), first]
        normals = np.zeros((n, 2))
        for col, peak in enumerate((first, second)):
            near = np.cos(double - ((peak + 0.5) * 2 * np.pi / 72)[:, None]) > np.cos(np.radians(24))
            wn = weight * near
            normals[:, col] = 0.5 * np.arctan2((wn * np.sin(double)).sum(axis=1), (wn * np.cos(double)).sum(axis=1))
        dirs = np.stack([-np.sin(normals), np.cos(normals)], axis=-1)
        dirs[weak] = np.nan
        return dirs

    gray, _, _ = _load_gray(parquet.image)
    pyr = _Pyramid(gray, _noise_sigma(gray))
    cand = _candidates(pyr, 0, 2, per_level=200)
    for feat in (_Feature(pyr, "gray"), _Feature(pyr, "orientation")):
        for l in np.unique(cand.level):
            pq = cand.pq[cand.level == l]
            dirs, _ = _directions_batch(feat, pq, int(l), 8.0 * 2.0**l)
            assert np.array_equal(dirs, plain(feat, pq, int(l), 8.0 * 2.0**l), equal_nan=True)
            assert np.isfinite(dirs).all(axis=(1, 2)).mean() > 0.3
