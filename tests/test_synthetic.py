"""The synthetic floor renderer: its ground truth checked against its own images."""

import dataclasses

import cv2
import numpy as np
import pytest
from scipy import ndimage, optimize

from floorcal import InputError
from floorcal.synthetic import (
    DIFFICULTIES,
    PATTERNS,
    Camera,
    Render,
    ground_truth,
    render,
    scene_suite,
)

# The map is evaluated in float64 on values up to ~1e4 px: agreement to 1e-9 px leaves
# six orders of magnitude of headroom.
ATOL_MAP_PX = 1e-9
# The point-symmetry centre of an easy checkerboard corner (8-bit image, no noise) lies
# this close to the truth: quantization moves it by ~0.005 px, perspective by less.
ATOL_SYMMETRY_PX = 0.02
# cv2.cornerSubPix interpolates the image bilinearly, which biases it on sharp edges by
# up to ~0.05 px; with 0.9 px of optical blur its error falls to ~0.025 px.
ATOL_SUBPIX_PX = 0.05

CAMERA = Camera(
    height=60.0,
    pitch_deg=58.0,
    focal_px=420.0,
    size=(320, 240),
    yaw_deg=23.0,
    roll_deg=4.0,
    x=1.3,
    y=0.7,
)


def symmetry_centre(gray, start, radius=3.0):
    """The point c near `start` about which the image is most point-symmetric.

    Minimizes sum (I(c + d) - I(c - d))^2 over offsets |d| <= radius (cubic-spline
    interpolation), within 1 px of `start`. An X-corner filtered by any symmetric PSF is
    point-symmetric about its true position.
    """
    coef = ndimage.spline_filter(np.asarray(gray, dtype=float), order=3)
    d = np.mgrid[-radius : radius + 0.01 : 0.5, -radius : radius + 0.01 : 0.5].reshape(2, -1).T
    d = d[(np.hypot(*d.T) <= radius) & ((d[:, 0] > 0) | ((d[:, 0] == 0) & (d[:, 1] > 0)))]

    def cost(c):
        a = ndimage.map_coordinates(
            coef, [c[1] + d[:, 1], c[0] + d[:, 0]], order=3, prefilter=False
        )
        b = ndimage.map_coordinates(
            coef, [c[1] - d[:, 1], c[0] - d[:, 0]], order=3, prefilter=False
        )
        return np.sum((a - b) ** 2)

    bounds = [(start[0] - 1, start[0] + 1), (start[1] - 1, start[1] + 1)]
    return optimize.minimize(
        cost, start, method="L-BFGS-B", bounds=bounds, options={"ftol": 1e-15, "gtol": 1e-12}
    ).x


def gray(r):
    return cv2.cvtColor(np.ascontiguousarray(r.image), cv2.COLOR_RGB2GRAY).astype(np.float64)


@pytest.fixture(scope="module")
def easy_board():
    return render(CAMERA, "checkerboard", 3.0, difficulty="easy", seed=5, wall=None)


# -- the image and the truth agree -------------------------------------------------------


def test_checkerboard_corners_are_the_symmetry_centres(easy_board):
    r = easy_board
    chosen = r.visible & (r.clearance_px > 6)
    assert chosen.sum() >= 20
    image = gray(r)
    rng = np.random.default_rng(1)
    found = np.array(
        [symmetry_centre(image, pq + rng.uniform(-0.5, 0.5, 2)) for pq in r.corners_pq[chosen]]
    )
    error = np.linalg.norm(found - r.corners_pq[chosen], axis=1)
    assert error.max() < ATOL_SYMMETRY_PX


def test_corner_subpix_lands_on_the_truth():
    r = render(
        CAMERA, "checkerboard", 3.0, difficulty="easy", seed=5, wall=None, optics_blur_px=0.9
    )
    chosen = r.visible & (r.clearance_px > 6)
    start = (r.corners_pq[chosen] + 0.4).astype(np.float32).reshape(-1, 1, 2)
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 200, 1e-5)
    found = cv2.cornerSubPix(gray(r).astype(np.float32), start, (5, 5), (-1, -1), criteria).reshape(
        -1, 2
    )
    assert np.abs(found - r.corners_pq[chosen]).max() < ATOL_SUBPIX_PX


def test_grout_crosses_are_centred_on_the_truth():
    r = render(
        CAMERA,
        "tiles",
        12.0,
        difficulty="easy",
        seed=2,
        wall=None,
        tile_variation=0.0,
        grout_width=0.8,
    )
    chosen = r.visible & (r.clearance_px > 6)
    assert chosen.sum() >= 10
    image = gray(r)
    found = np.array([symmetry_centre(image, pq + 0.3, radius=4.0) for pq in r.corners_pq[chosen]])
    # The tiles' faint texture (2 % of their albedo) is not point-symmetric, and a thin
    # grout cross holds less signal than a board's corner: a looser bound.
    assert np.linalg.norm(found - r.corners_pq[chosen], axis=1).max() < 0.06


def test_supersampled_reference_agrees(easy_board):
    """The analytic prefilter against 3 x 3 supersampling of the same scene."""
    reference = render(
        CAMERA, "checkerboard", 3.0, difficulty="easy", seed=5, wall=None, supersample=3
    )
    difference = np.abs(reference.image.astype(float) - easy_board.image.astype(float))
    assert difference.mean() < 0.1  # DN
    assert difference.max() <= 8  # DN, at the board's corners where the two filters differ most


def test_truth_map_is_the_camera_map(easy_board):
    r = easy_board
    assert np.allclose(r.floor_map.as_matrix(), CAMERA.floor_map().as_matrix(), rtol=1e-12, atol=0)
    xyz = np.column_stack([r.corners_xy, np.zeros(len(r.corners_xy))])
    assert np.abs(CAMERA.project(xyz) - r.corners_pq).max() < ATOL_MAP_PX
    assert np.abs(r.floor_map.to_image(r.corners_xy) - r.corners_pq).max() < ATOL_MAP_PX
    assert np.array_equal(r.corners_ij * r.spacing, r.corners_xy)


def test_every_corner_in_the_frame_is_listed():
    r = render(CAMERA, "tiles", 10.0, difficulty="easy", seed=3, wall=None)
    i, j = np.meshgrid(np.arange(-200, 201), np.arange(-200, 201), indexing="ij")
    ij = np.column_stack([i.ravel(), j.ravel()])
    pq = CAMERA.floor_map().to_image(ij * 10.0)
    width, height = CAMERA.size
    inside = (pq[:, 0] >= 0) & (pq[:, 0] <= width - 1) & (pq[:, 1] >= 0) & (pq[:, 1] <= height - 1)
    assert {tuple(v) for v in ij[inside]} == {tuple(v) for v in r.corners_ij}
    assert (r.step_px >= 1.0).all() and (r.step_px[r.visible] >= r.options["min_step_px"]).all()


def test_board_lists_its_inner_corners(easy_board):
    board = easy_board.options["board"]
    (nx, ny), (i0, j0) = board["squares"], board["origin"]
    i, j = easy_board.corners_ij.T
    assert (i > i0).all() and (i < i0 + nx).all() and (j > j0).all() and (j < j0 + ny).all()


def test_planks_have_no_lattice():
    r = render(CAMERA, "planks", 15.0, difficulty="moderate", seed=4)
    assert not r.has_lattice
    assert r.corners_pq.shape == (0, 2) and r.corners_ij.shape == (0, 2) and r.visible.shape == (0,)
    # The planks show: the image is not flat.
    assert gray(r).std() > 3.0


# -- the scene: wall, horizon, occluders ---------------------------------------------------


def test_corners_beyond_the_wall_are_hidden_and_show_the_wall():
    blue = [0.1, 0.2, 0.9]
    camera = Camera(height=100.0, pitch_deg=35.0, focal_px=300.0, size=(320, 240), yaw_deg=10.0)
    r = render(
        camera,
        "tiles",
        30.0,
        difficulty="easy",
        seed=1,
        wall={"normal": [1, 0], "offset": 350.0, "paint": blue},
        resolvable_sigmas=0.0,  # the geometry alone
    )
    beyond = r.corners_xy[:, 0] >= 350.0
    assert beyond.sum() >= 5 and (~beyond).sum() >= 5
    assert not r.visible[beyond].any()
    assert r.visible[~beyond & (r.step_px >= 3)].all()
    inside = beyond & (r.clearance_px < -3)
    p, q = np.round(r.corners_pq[inside]).astype(int).T
    rgb = r.image[q, p].astype(int)
    assert (rgb[:, 2] > rgb[:, 0] + 60).all()  # blue paint


def test_occluded_corners_are_covered():
    green, red = [0.05, 0.8, 0.1], [0.85, 0.05, 0.05]
    camera = Camera(height=110.0, pitch_deg=60.0, focal_px=300.0, size=(320, 240), x=3.0, y=-4.0)
    chair = {
        "kind": "chair",
        "centre": [150.0, 0.0],
        "angle_deg": 20.0,
        "width": 45.0,
        "depth": 45.0,
        "height": 45.0,
        "leg_width": 4.0,
        "round": False,
        "colour": green,
    }
    rug = {
        "centre": [90.0, -50.0],
        "size": [80.0, 50.0],
        "angle_deg": 30.0,
        "colour": red,
        "border_colour": red,
    }
    r = render(
        camera, "tiles", 20.0, difficulty="easy", seed=2, wall=None, furniture=[chair], rug=rug
    )
    deep = r.occluded & (r.clearance_px < -3)
    assert deep.sum() >= 4
    assert not r.visible[r.occluded].any()
    p, q = np.round(r.corners_pq[deep]).astype(int).T
    rgb = r.image[q, p].astype(int)
    coloured = (rgb[:, 1] > rgb[:, 0] + 50) | (rgb[:, 0] > rgb[:, 1] + 50)  # green chair or red rug
    assert coloured.all()
    # Under the rug: the floor rectangle itself.
    angle = np.radians(30.0)
    local = (r.corners_xy - [90.0, -50.0]) @ np.array(
        [[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]]
    )
    under = (np.abs(local[:, 0]) < 40.0) & (np.abs(local[:, 1]) < 25.0)
    assert under.any() and r.occluded[under].all()
    # Nothing is occluded without them.
    bare = ground_truth(
        camera, "tiles", 20.0, difficulty="easy", seed=2, wall=None, furniture=[], rug=False
    )
    assert not bare["occluded"].any()


def test_horizon_in_view():
    camera = Camera(height=40.0, pitch_deg=12.0, focal_px=250.0, size=(320, 240), yaw_deg=30.0)
    r = render(camera, "parquet", 20.0, difficulty="hard", seed=6, wall=None, resolvable_sigmas=0.0)
    A, B, C = r.floor_map.horizon()
    q_horizon = -(A * 160.0 + C) / B
    assert 5 < q_horizon < 235  # the horizon crosses the frame
    assert (r.corners_pq[:, 1] > q_horizon).all()
    assert r.step_px.min() >= 1.0 and (~r.visible).any() and r.visible.sum() >= 10


def test_blurred_away_corners_are_not_visible():
    """A corner is visible only where both its lines show above the noise: the far grout
    under 4 px of defocus does not, the same floor in focus does, and the near floor
    shows either way."""
    camera = Camera(height=60.0, pitch_deg=20.0, focal_px=320.0, size=(320, 240), yaw_deg=12.0)
    options = dict(wall=None, furniture=[], rug=False, missing_grout=0.0, grout_width=0.6,
                   tile_colour=[0.85, 0.85, 0.82], grout_colour=[0.4, 0.4, 0.4])
    sharp = ground_truth(camera, "tiles", 30.0, difficulty="moderate", seed=4, defocus_px=0.0, **options)
    blurred = ground_truth(camera, "tiles", 30.0, difficulty="moderate", seed=4, defocus_px=4.0, **options)
    np.testing.assert_array_equal(sharp["visible_geometric"], blurred["visible_geometric"])
    geometric = sharp["visible_geometric"]
    assert geometric.sum() >= 50
    assert sharp["visible"].sum() >= 0.95 * geometric.sum()
    assert blurred["visible"].sum() <= 0.5 * sharp["visible"].sum()
    far = geometric & (sharp["pq"][:, 1] < 80)
    near = geometric & (sharp["pq"][:, 1] > 160) & (sharp["clearance_px"] > 15)  # (3 PSF widths)
    assert far.sum() >= 20 and near.sum() >= 3
    assert (blurred["contrast_sigmas"][far] < sharp["contrast_sigmas"][far]).all()
    assert blurred["visible"][far].mean() < 0.4 and blurred["visible"][near].all()
    # The test can be switched off: the geometric definition.
    off = ground_truth(camera, "tiles", 30.0, difficulty="moderate", seed=4, defocus_px=4.0,
                       resolvable_sigmas=0.0, **options)
    np.testing.assert_array_equal(off["visible"], geometric)


def test_noise_sets_visibility():
    """Same scene, more noise: fewer corners resolved; none without noise are lost."""
    camera = Camera(height=80.0, pitch_deg=30.0, focal_px=320.0, size=(320, 240), yaw_deg=5.0)
    options = dict(wall=None, furniture=[], rug=False, defocus_px=1.0)
    quiet = ground_truth(camera, "parquet", 20.0, difficulty="moderate", seed=3, full_well=1e6, **options)
    noisy = ground_truth(camera, "parquet", 20.0, difficulty="moderate", seed=3, full_well=200.0,
                         read_noise=20.0, **options)
    assert noisy["visible"].sum() < quiet["visible"].sum()
    assert not (noisy["visible"] & ~quiet["visible"]).any()


# -- reproducibility, files, options ---------------------------------------------------------


def test_seeds_reproduce_bit_for_bit():
    a = render(CAMERA, "parquet", 20.0, difficulty="moderate", seed=11)
    b = render(CAMERA, "parquet", 20.0, difficulty="moderate", seed=11)
    c = render(CAMERA, "parquet", 20.0, difficulty="moderate", seed=12)
    assert np.array_equal(a.image, b.image) and a.encoded == b.encoded
    assert not np.array_equal(a.image, c.image)
    again = render(CAMERA, "parquet", 20.0, difficulty="moderate", seed=11, **a.options)
    assert np.array_equal(a.image, again.image)


def test_noise_seed_photographs_the_same_scene_again():
    a = render(CAMERA, "tiles", 20.0, difficulty="moderate", seed=11)
    b = render(CAMERA, "tiles", 20.0, difficulty="moderate", seed=11, noise_seed=11)
    c = render(CAMERA, "tiles", 20.0, difficulty="moderate", seed=11, noise_seed=12)
    assert np.array_equal(a.image, b.image)
    assert np.array_equal(a.corners_pq, c.corners_pq) and np.array_equal(a.visible, c.visible)
    # New noise only: the images differ by about the noise, pixel by pixel.
    diff = a.image.astype(float) - c.image.astype(float)
    assert 0.3 < diff.std() < 10.0 and abs(diff.mean()) < 0.2


def test_fixing_one_part_keeps_the_others():
    a = render(CAMERA, "tiles", 20.0, difficulty="hard", seed=3)
    b = render(CAMERA, "tiles", 20.0, difficulty="hard", seed=3, jpeg_quality=95)
    assert (
        a.options["furniture"] == b.options["furniture"]
        and a.options["lights"] == b.options["lights"]
    )


@pytest.mark.parametrize("pattern", PATTERNS)
@pytest.mark.parametrize("difficulty", DIFFICULTIES)
def test_image_type_and_shape(pattern, difficulty):
    camera = Camera(height=80.0, pitch_deg=45.0, focal_px=120.0, size=(96, 64), yaw_deg=33.0)
    r = render(
        camera, pattern, 4.0 if pattern == "checkerboard" else 25.0, difficulty=difficulty, seed=0
    )
    assert r.image.shape == (64, 96, 3) and r.image.dtype == np.uint8
    assert not r.image.flags.writeable and not r.corners_pq.flags.writeable
    assert r.corners_ij.dtype.kind == "i" and r.visible.dtype == bool and r.occluded.dtype == bool
    assert (r.encoded is None) == (r.options["jpeg_quality"] is None)


def test_grey_images():
    r = render(CAMERA, "tiles", 20.0, difficulty="moderate", seed=1, color=False)
    assert r.image.shape == (240, 320) and r.image.dtype == np.uint8


def test_difficulty_degrades_the_image(easy_board):
    """Hard renders are darker and noisier than easy ones of the same scene."""
    hard = render(CAMERA, "checkerboard", 3.0, difficulty="hard", seed=5, wall=None, furniture=0)
    flat = gray(easy_board) - ndimage.gaussian_filter(gray(easy_board), 2)
    noisy = gray(hard) - ndimage.gaussian_filter(gray(hard), 2)
    assert gray(hard).mean() < gray(easy_board).mean()
    assert np.median(np.abs(noisy)) > 2 * np.median(np.abs(flat))


@pytest.mark.parametrize("suffix", [".jpg", ".png"])
def test_save_and_load(tmp_path, suffix):
    r = render(
        CAMERA,
        "checkerboard",
        3.0,
        difficulty="moderate",
        seed=8,
        jpeg_quality=None if suffix == ".png" else 90,
    )
    path = tmp_path / f"board{suffix}"
    sidecar = r.save(path)
    assert sidecar == tmp_path / "board.json"
    back = Render.load(path)
    assert np.array_equal(back.image, r.image)
    for name in ("corners_pq", "corners_ij", "visible", "occluded", "step_px", "clearance_px"):
        assert np.array_equal(getattr(back, name), getattr(r, name)), name
    assert back.camera == r.camera and back.options == r.options and back.spacing == r.spacing
    assert np.array_equal(back.floor_map.as_vector(), r.floor_map.as_vector())
    with pytest.raises(InputError, match="exists"):
        r.save(path)
    r.save(path, overwrite=True)


def test_load_refuses_a_changed_image(tmp_path):
    r = render(CAMERA, "tiles", 20.0, difficulty="easy", seed=8)
    r.save(tmp_path / "a.png")
    other = render(CAMERA, "tiles", 20.0, difficulty="easy", seed=9)
    other.save(tmp_path / "b.png")
    (tmp_path / "a.png").write_bytes((tmp_path / "b.png").read_bytes())
    with pytest.raises(InputError, match="does not match"):
        Render.load(tmp_path / "a.png")


def test_save_refuses_jpeg_without_compression(tmp_path):
    r = render(CAMERA, "tiles", 20.0, difficulty="easy", seed=8)
    with pytest.raises(InputError, match="not JPEG-compressed"):
        r.save(tmp_path / "a.jpg")


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"pattern": "herringbone"}, "unknown pattern"),
        ({"spacing": 0.0}, "spacing"),
        ({"spacing": -3.0}, "spacing"),
        ({"spacing": float("nan")}, "spacing"),
        ({"difficulty": "extreme"}, "unknown difficulty"),
        ({"unit": "furlong"}, "unknown floor unit"),
        ({"seed": -1}, "seed"),
        ({"seed": 1.5}, "seed"),
        ({"sparkle": True}, "unknown option"),
        ({"slats": 4}, "unknown option"),  # a parquet option given to tiles
        ({"jpeg_quality": 0}, "jpeg_quality"),
        ({"supersample": 0}, "supersample"),
        ({"noise_seed": -2}, "noise_seed"),
        ({"noise_seed": 0.5}, "noise_seed"),
        ({"defocus_px": -1.0}, "defocus_px"),
        ({"tile_colour": [2, 0, 0]}, "tile_colour"),
        ({"wall": {"normal": [1, 0], "offset": -50.0}}, "behind the camera"),
        ({"furniture": [{"kind": "sofa", "centre": [100, 0]}]}, "unknown furniture kind"),
    ],
)
def test_bad_arguments(kwargs, message):
    args = {"camera": CAMERA, "pattern": "tiles", "spacing": 20.0, **kwargs}
    with pytest.raises(InputError, match=message):
        render(**args)


def test_camera_must_be_a_camera():
    with pytest.raises(InputError, match="Camera"):
        render("camera", "tiles", 20.0)


# -- the suite ---------------------------------------------------------------------------


def test_scene_suite_spread_and_reproducible():
    suite = scene_suite(60, seed=0)
    assert len(suite) == 60 and len({name for name, _ in suite}) == 60
    pairs = [(kw["pattern"], kw["difficulty"]) for _, kw in suite]
    assert all(pairs.count((p, d)) == 5 for p in PATTERNS for d in DIFFICULTIES)
    assert scene_suite(60, seed=0)[17][1]["camera"] == suite[17][1]["camera"]
    large = scene_suite(12, seed=0, size=(4000, 3000))
    for (_, small_kw), (_, large_kw) in zip(suite[:12], large):
        assert large_kw["camera"].size == (4000, 3000)
        assert large_kw["camera"].pitch_deg == small_kw["camera"].pitch_deg
        assert large_kw["seed"] == small_kw["seed"]
    yaws = [kw["camera"].yaw_deg for _, kw in suite]
    assert np.ptp(yaws) > 180  # cameras face every way over the lattice
    for _, kw in suite[:12]:
        if kw["pattern"] != "planks":
            assert ground_truth(**kw)["visible_geometric"].sum() >= 16  # the rule it is drawn by


def test_scene_suite_bad_arguments():
    with pytest.raises(InputError):
        scene_suite(0)
    with pytest.raises(InputError):
        scene_suite(5, size=(640,))


# -- the bundled examples ----------------------------------------------------------------


@pytest.fixture(scope="module")
def make_examples():
    import importlib.util

    from floorcal.datasets import data_path

    spec = importlib.util.spec_from_file_location(
        "make_examples", data_path("examples", "make_examples.py")
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("name", ["tiles", "parquet", "checkerboard", "planks"])
def test_bundled_examples_regenerate(make_examples, name):
    from floorcal.datasets import data_path

    path = data_path("examples", f"{name}.jpg")
    bundled = Render.load(path)
    fresh = make_examples.make(name)
    assert path.stat().st_size < 150_000
    assert bundled.options == fresh.options and bundled.camera == fresh.camera
    for field in ("corners_pq", "corners_ij", "visible", "occluded", "step_px", "clearance_px"):
        assert np.array_equal(getattr(bundled, field), getattr(fresh, field)), field
    # Another OpenCV build may encode JPEG differently; the pixels must still agree closely.
    assert np.abs(bundled.image.astype(float) - fresh.image.astype(float)).mean() < 0.5
    assert (len(bundled.corners_pq) == 0) == (name == "planks")


def test_the_unit_scales_the_whole_scene():
    """The same scene in metres and in centimetres: the same photo, the same corners."""
    in_m = dataclasses.replace(CAMERA, height=0.6, x=0.013, y=0.007)
    cm = render(CAMERA, "parquet", 20.0, unit="cm", difficulty="hard", seed=4)
    m = render(in_m, "parquet", 0.2, unit="m", difficulty="hard", seed=4)
    assert np.array_equal(cm.corners_ij, m.corners_ij) and np.allclose(
        cm.corners_pq, m.corners_pq, atol=1e-9
    )
    assert np.abs(cm.image.astype(float) - m.image.astype(float)).mean() < 0.5


def test_plot_render(easy_board):
    import matplotlib.pyplot as plt

    from floorcal.plotting import plot_render

    fig = plot_render(easy_board)
    ax = fig.axes[0]
    labels = ax.get_legend_handles_labels()[1]
    assert labels == [f"visible ({int(easy_board.visible.sum())})"]
    assert ax.get_title() == "checkerboard, 3 cm, easy"
    plt.close(fig)


def test_missing_grout_segments():
    """Missing grout leaves plain tile where a segment should be, and corners without
    two of their four segments are not visible."""
    camera = Camera(height=100.0, pitch_deg=89.0, focal_px=300.0, size=(320, 240), yaw_deg=0.0)
    full = render(camera, "tiles", 20.0, difficulty="easy", seed=3, wall=None, furniture=[])
    gappy = render(
        camera, "tiles", 20.0, difficulty="easy", seed=3, wall=None, furniture=[], missing_grout=0.6
    )
    assert np.array_equal(full.corners_ij, gappy.corners_ij) and full.visible.all()
    assert 0 < gappy.visible.sum() < full.visible.sum()
    # Midpoints of the segments x = i*s between corners (i, j) and (i, j + 1): grout or tile.
    difference = np.abs(gray(full) - gray(gappy))
    ij = {tuple(v): pq for v, pq in zip(full.corners_ij, full.corners_pq)}
    changed = []
    for (i, j), pq in ij.items():
        if (i, j + 1) in ij:
            p, q = np.round((pq + ij[(i, j + 1)]) / 2).astype(int)
            changed.append(difference[q, p] > 20)
    assert 0.3 < np.mean(changed) < 0.9  # about 60 % of the segments are gone
