"""ProjectiveMap and LineMap: maps, inverse, horizon, group laws, peers' conventions."""

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from skimage.transform import ProjectiveTransform

from floorcal import DegenerateGeometryError, InputError, LineMap, ProjectiveMap, cross_ratio

# Round trips lose a few ulps per operation, times the map's conditioning on these
# realistic cameras (at most ~1e4): 1e-9 relative leaves a wide margin.
RTOL_ROUND_TRIP = 1e-9


def _horizon(camera, H):
    """The horizon as a point on it and its unit normal pointing to the floor's side."""
    A, B, C = H.horizon()
    normal = np.array([A, B]) / np.hypot(A, B)
    on_line = -C * np.array([A, B]) / (A * A + B * B)
    centre = (np.array(camera.size) - 1) / 2.0  # sees the floor whenever the camera looks down
    if (centre - on_line) @ normal < 0:
        normal = -normal
    return on_line, normal


def _frame_pixels(camera, H, n=25, margin=20.0):
    """A grid of pixels over the frame, keeping those at least `margin` px below the horizon."""
    width, height = camera.size
    p, q = np.meshgrid(np.linspace(0, width - 1, n), np.linspace(0, height - 1, n))
    pq = np.stack([p.ravel(), q.ravel()], axis=-1)
    on_line, normal = _horizon(camera, H)
    return pq[(pq - on_line) @ normal > margin]


def test_fields_carry_the_paper_names(trikol_map):
    assert set(trikol_map.as_dict()) == {"a1", "b1", "c1", "a2", "b2", "c2", "a", "b"}
    np.testing.assert_array_equal(
        trikol_map.as_vector(), [getattr(trikol_map, n) for n in ("a1", "b1", "c1", "a2", "b2", "c2", "a", "b")]
    )


def test_map_is_immutable(trikol_map):
    with pytest.raises(AttributeError):
        trikol_map.a1 = 1.0
    matrix = trikol_map.as_matrix()
    matrix[0, 0] = 99.0
    assert trikol_map.a1 != 99.0


def test_matrix_and_vector_round_trip(trikol_map):
    assert ProjectiveMap.from_matrix(trikol_map.as_matrix()) == trikol_map
    assert ProjectiveMap.from_matrix(8.0 * trikol_map.as_matrix()) == trikol_map  # exact scaling
    np.testing.assert_allclose(
        ProjectiveMap.from_matrix(7.3 * trikol_map.as_matrix()).as_vector(), trikol_map.as_vector(), rtol=1e-15
    )
    assert ProjectiveMap.from_vector(trikol_map.as_vector()) == trikol_map


def test_from_matrix_keeps_the_side_of_the_camera(trikol_map):
    flipped = ProjectiveMap.from_matrix(-trikol_map.as_matrix())
    assert flipped.front == -1
    np.testing.assert_array_equal(flipped.as_vector(), trikol_map.as_vector())
    assert ProjectiveMap.from_matrix(flipped.as_matrix()) == flipped
    # Same eight numbers, but the floor in front of this camera is the other half-plane.
    seen = np.array([[100.0, 0.0]])
    assert trikol_map.in_front(seen).all() and not flipped.in_front(seen).any()
    assert np.isnan(flipped.to_image(seen)).all()
    assert not flipped.sees_floor(trikol_map.to_image(seen)).any()


def test_vectorized_over_any_leading_shape(trikol_map):
    xy = np.random.default_rng(1).uniform([50, -40], [180, 30], size=(3, 4, 5, 2))
    pq = trikol_map.to_image(xy)
    assert pq.shape == xy.shape
    np.testing.assert_allclose(pq[1, 2, 3], trikol_map.to_image(xy[1, 2, 3]))
    assert trikol_map.to_image([100.0, 0.0]).shape == (2,)


def test_agrees_with_opencv_and_scikit_image(camera_maps):
    for camera, H in camera_maps[:10]:
        xy = H.to_floor(_frame_pixels(camera, H))
        expected = H.to_image(xy)
        by_opencv = cv2.perspectiveTransform(xy[None], H.as_matrix())[0]
        by_skimage = ProjectiveTransform(matrix=H.as_matrix())(xy)
        atol = RTOL_ROUND_TRIP * camera.size[0]
        np.testing.assert_allclose(by_opencv, expected, rtol=RTOL_ROUND_TRIP, atol=atol)
        np.testing.assert_allclose(by_skimage, expected, rtol=RTOL_ROUND_TRIP, atol=atol)


def test_usable_with_warp_perspective(camera_maps):
    """A bright spot on a top-view floor image lands where to_image puts it."""
    camera, H_image_floor = camera_maps[0]
    spot_xy = H_image_floor.to_floor([[300.0, 300.0]])[0]
    # Top view: 1 px per cm, floor point (x, y) at pixel (col, row) = (y0 - y, x0 - x).
    x0, y0 = spot_xy[0] + 40, spot_xy[1] + 40
    H_top_floor = np.array([[0.0, -1.0, y0], [-1.0, 0.0, x0], [0.0, 0.0, 1.0]])
    top = np.zeros((81, 81), np.float32)
    top[40, 40] = 1.0
    top = cv2.GaussianBlur(top, (0, 0), 3.0)
    H_image_top = H_image_floor.as_matrix() @ np.linalg.inv(H_top_floor)
    frame = cv2.warpPerspective(top, H_image_top, camera.size, flags=cv2.INTER_LINEAR)
    q, p = np.unravel_index(np.argmax(frame), frame.shape)
    assert abs(p - 300) <= 1 and abs(q - 300) <= 1


def test_round_trips(camera_maps):
    for camera, H in camera_maps:
        pq = _frame_pixels(camera, H)
        xy = H.to_floor(pq)
        assert np.isfinite(xy).all()
        np.testing.assert_allclose(H.to_image(xy), pq, rtol=RTOL_ROUND_TRIP, atol=1e-9 * camera.size[0])
        scale = np.abs(xy).max()
        np.testing.assert_allclose(H.to_floor(H.to_image(xy)), xy, rtol=RTOL_ROUND_TRIP, atol=1e-9 * scale)


def test_inverse_map_is_the_paper_formula(camera_maps):
    for camera, H in camera_maps[:10]:
        pq = _frame_pixels(camera, H)
        np.testing.assert_allclose(H.inverse().to_image(pq), H.to_floor(pq), rtol=RTOL_ROUND_TRIP)


def test_group_laws(camera_maps):
    (_, A), (_, B), (_, C) = camera_maps[:3]
    # A floor-to-floor map to compose with: a rotation and shift of the floor frame.
    angle = 0.3
    M = ProjectiveMap(np.cos(angle), -np.sin(angle), 12.0, np.sin(angle), np.cos(angle), -5.0, 0.0, 0.0)
    identity = ProjectiveMap.identity()

    def close(F, G):
        np.testing.assert_allclose(F.as_matrix(), G.as_matrix(), rtol=1e-9, atol=1e-12)

    close(A @ identity, A)
    close(identity @ A, A)
    close(A @ A.inverse(), identity)
    close(A.inverse() @ A, identity)
    close((A @ M).inverse(), M.inverse() @ A.inverse())
    close((B.inverse() @ A) @ (M @ C.inverse()), B.inverse() @ (A @ M) @ C.inverse())
    xy = np.array([[150.0, 20.0], [300.0, -40.0]])
    np.testing.assert_allclose((A @ M).to_image(xy), A.to_image(M.to_image(xy)), rtol=1e-12)


def test_horizon_is_where_w_vanishes(camera_maps):
    for camera, H in camera_maps:
        A, B, C = H.horizon()
        width = camera.size[0]
        p = np.linspace(0, width - 1, 7)
        q = -(A * p + C) / B
        on_horizon = np.stack([p, q], axis=-1)
        w = A * p + B * q + C
        assert np.all(np.abs(w) <= 1e-12 * (abs(A) * width + abs(B) * np.abs(q) + abs(C)))
        # On the horizon up to rounding: no floor point, or one absurdly far away.
        xy = H.to_floor(on_horizon)
        assert np.all(np.isnan(xy) | (np.abs(xy) > 1e10))
        # The horizon is where floor points far away in every direction land.
        far = H.to_image(np.array([[1e9, 0.0], [1e9, 1e8], [1e9, -1e8]]))
        distance = np.abs(A * far[:, 0] + B * far[:, 1] + C) / np.hypot(A, B)
        assert distance.max() < 1e-3


def test_pixels_exactly_on_the_horizon_have_no_floor_point():
    # w = -0.01*q + 1: the horizon is the row q = 100, exactly representable.
    H = ProjectiveMap(1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.01)
    np.testing.assert_array_equal(H.horizon(), [0.0, -0.01, 1.0])
    pq = np.array([[5.0, 100.0], [50.0, 100.0], [5.0, 200.0], [5.0, 50.0]])
    assert H.sees_floor(pq).tolist() == [False, False, False, True]
    xy = H.to_floor(pq)
    assert np.isnan(xy[:3]).all()
    np.testing.assert_allclose(xy[3], [10.0, 100.0])


def test_pixels_below_the_horizon_see_the_floor_in_front(camera_maps):
    for camera, H in camera_maps:
        pq = _frame_pixels(camera, H)
        assert H.sees_floor(pq).all()
        xy = H.to_floor(pq)
        assert H.in_front(xy).all()
        # In front of the camera in the 3-D sense: positive depth along the optical axis.
        xyz = np.column_stack([xy, np.zeros(len(xy))])
        depth = (xyz - camera.centre) @ camera.R_camera_floor[2]
        assert (depth > 0).all()
        # Their mirror images beyond the horizon see nothing, and say so.
        on_line, normal = _horizon(camera, H)
        beyond = pq - 2 * np.outer((pq - on_line) @ normal, normal)
        assert not H.sees_floor(beyond).any()
        assert np.isnan(H.to_floor(beyond)).all()


def test_points_behind_the_camera_have_no_image(camera_maps):
    camera, H = camera_maps[0]
    behind = np.array([[-1e5, 0.0], [camera.x - 1e4, camera.y]])
    assert not H.in_front(behind).any()
    assert np.isnan(H.to_image(behind)).all()


def test_bad_values_are_refused():
    with pytest.raises(InputError, match="finite"):
        ProjectiveMap(np.nan, 0, 0, 0, 1, 0, 0, 0)
    with pytest.raises(DegenerateGeometryError, match="singular"):
        ProjectiveMap(1, 2, 0, 2, 4, 0, 0, 0)
    with pytest.raises(DegenerateGeometryError, match="origin maps to infinity"):
        ProjectiveMap.from_matrix([[1, 0, 0], [0, 1, 0], [1, 0, 0]])
    with pytest.raises(InputError, match=r"shape \(3, 3\)"):
        ProjectiveMap.from_matrix(np.eye(2))
    with pytest.raises(InputError, match=r"shape \(\.\.\., 2\)"):
        ProjectiveMap.identity().to_floor([1.0, 2.0, 3.0])


# -- the one-dimensional map ------------------------------------------------------

finite = st.floats(-1e3, 1e3, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(st.lists(finite, min_size=3, max_size=3, unique=True), st.floats(-0.01, 0.01), st.floats(0.1, 10), finite)
def test_line_map_reproduces_its_points_and_the_cross_ratio(x, a, a1, c1):
    truth = LineMap(a1, c1, a)
    x = np.array(x)
    p = truth.to_image(x)
    if np.any(np.abs(a * x + 1) < 0.05) or np.min(np.abs(np.subtract.outer(p, p)) + np.eye(3)) < 1e-3:
        return  # a point near the map's pole, or two images too close to separate
    fitted = LineMap.from_points(x, p)
    np.testing.assert_allclose(fitted.to_image(x), p, rtol=1e-8, atol=1e-8 * np.abs(p).max())
    np.testing.assert_allclose(fitted.to_floor(p), x, rtol=1e-7, atol=1e-7 * np.abs(x).max())
    # A fourth point keeps its cross-ratio with the three.
    x4 = np.append(x, x.mean() + 0.37)
    if abs(a * x4[3] + 1) > 0.05:
        np.testing.assert_allclose(cross_ratio(fitted.to_image(x4)), cross_ratio(x4), rtol=1e-6)


def test_line_map_of_equally_spaced_grid_lines():
    """Grid lines every 30 cm seen along a transversal: three fix all the others."""
    truth = LineMap(4.0, 700.0, 0.004)
    x = 30.0 * np.arange(10)
    p = truth.to_image(x)
    fitted = LineMap.from_points(x[[0, 4, 9]], p[[0, 4, 9]])
    np.testing.assert_allclose(fitted.to_image(x), p, rtol=1e-12)
    np.testing.assert_allclose(fitted.to_floor(p), x, atol=1e-9)


def test_line_map_refuses_coincident_points():
    with pytest.raises(DegenerateGeometryError, match="x0 and x2 coincide"):
        LineMap.from_points([1.0, 2.0, 1.0], [3.0, 4.0, 5.0])
    with pytest.raises(InputError, match="3 numbers"):
        LineMap.from_points([1.0, 2.0], [3.0, 4.0])
