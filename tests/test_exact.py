"""The exact four-point solution: the paper's numbers, agreement with peers, refusals."""

from fractions import Fraction

import cv2
import numpy as np
import pytest
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st

from floorcal import DegenerateGeometryError, InputError, closed_form, exact_map, four_point_map, triangular_complexes
from floorcal.exact import rectangle_corners

# Agreement asked of every solution that is not refused, as the relative error of the
# map near its data (see _map_error).
RTOL_MAP = 1e-9
# cv2.getPerspectiveTransform's accuracy on well-conditioned input: single-precision
# products (eps ~ 6e-8) times a conditioning of at most ~1e2.
RTOL_OPENCV = 1e-5


# -- the paper's worked example ---------------------------------------------------


def test_triangular_complexes_of_the_worked_example(trikol):
    # By hand from the reconciled vertices (44,-21), (44,22), (198,-83), (182,34):
    # C013 = 44*(22-34) + 44*(34+21) + 182*(-21-22) = -528 + 2420 - 7826.
    C013, C021, C032, C132 = triangular_complexes(trikol.quad)
    assert (C013, C021, C032, C132) == (-5934.0, 6622.0, -17026.0, -16338.0)


def test_reproduces_the_printed_coefficients(trikol):
    """The reconciled vertices give the paper's printed coefficients to its printed digits.

    The author's rounding is not uniform: b1 = -8.25251 is printed -8.252 and b =
    -0.00189474 as -0.00190, so each value is held to one unit of its last printed digit.
    c1 and b2 are misprinted in the text (148.980 and -0.283): they are tested against the
    values the reconciled vertices give, as recorded in data/trikol.json (149.98, -0.2728).
    """
    H = exact_map(trikol.quad, frame=trikol.frame).as_dict()
    printed = trikol.record["coefficients_printed"]
    last_digit = {"a": 1e-4, "a1": 1e-3, "b1": 1e-3, "b": 1e-5, "a2": 1e-3, "c2": 1e-3}
    for name, unit in last_digit.items():
        assert abs(H[name] - printed[name]) <= unit, name
    reconciled = trikol.record["coefficients_reconciled"]
    assert abs(H["c1"] - reconciled["c1"]) <= 0.005
    assert abs(H["b2"] - reconciled["b2"]) <= 0.00005
    # And the misprints really are misprints, not rounding.
    assert abs(H["c1"] - printed["c1"]) > 0.9
    assert abs(H["b2"] - printed["b2"]) > 0.01


def test_every_reconciled_coefficient_to_its_digits(trikol):
    """All eight against the digest's values, each to half a unit of its last digit."""
    H = exact_map(trikol.quad, frame=trikol.frame).as_dict()
    reconciled = {k: v for k, v in trikol.record["coefficients_reconciled"].items() if k != "note"}
    half_unit = {"a": 5e-5, "b": 5e-5, "a1": 5e-5, "b1": 5e-5, "c1": 5e-3, "a2": 5e-5, "b2": 5e-5, "c2": 5e-4}
    for name, value in reconciled.items():
        assert abs(H[name] - value) <= half_unit[name], name


def test_text_vertices_do_not_give_the_printed_coefficients(trikol):
    H = exact_map(trikol.quad_text, frame=trikol.frame)
    assert abs(H.a1 - trikol.record["coefficients_printed"]["a1"]) > 0.05


def test_closed_form_maps_the_vertices_to_the_frame_corners(trikol):
    form = closed_form(trikol.quad, trikol.frame)
    a1, b1, c1, a2, b2, c2, a, b = form.coefficients
    x, y = trikol.quad.T
    denominator = a * x + b * y + 1
    p = (a1 * x + b1 * y + c1) / denominator
    q = (a2 * x + b2 * y + c2) / denominator
    np.testing.assert_allclose(np.column_stack([p, q]), [[176, 144], [0, 144], [176, 0], [0, 0]], atol=1e-12)
    # The paper's factorization through kfc1, kfc2 and znam.
    np.testing.assert_allclose(form.kfc1, 176 * 6622 / (-16338 * -5934 * form.znam))
    np.testing.assert_allclose(form.kfc2, 144 * 6622 / (-16338 * -17026 * form.znam))


def test_closed_form_is_vectorized(trikol):
    quads = trikol.quad + np.random.default_rng(3).normal(0, 1, size=(5, 7, 4, 2))
    form = closed_form(quads, trikol.frame)
    assert form.coefficients.shape == (5, 7, 8)
    assert form.znam.shape == (5, 7)
    np.testing.assert_allclose(form.coefficients[2, 3], closed_form(quads[2, 3], trikol.frame).coefficients)


def test_rectangle_calibration(trikol_map):
    """The paper's shifted origin: the rectangle's corners map to its floor points."""
    rect = (40.0, 30.0, 130.0, 100.0)
    corners = rectangle_corners(rect)
    quad = trikol_map.to_floor(corners)
    H = exact_map(quad, rect=rect)
    np.testing.assert_allclose(H.to_image(quad), corners, atol=1e-10)
    # The floor points came from the full-frame map, so the two maps are the same map.
    np.testing.assert_allclose(H.as_vector(), trikol_map.as_vector(), rtol=1e-10)
    # Equivalently: the closed form on the rectangle's size, then a shift of the pixels.
    shifted = closed_form(quad, (90.0, 70.0)).coefficients
    pq = H.to_image([[100.0, 5.0]])[0] - [40.0, 30.0]
    a1, b1, c1, a2, b2, c2, a, b = shifted
    w = a * 100.0 + b * 5.0 + 1
    np.testing.assert_allclose(pq, [(a1 * 100 + b1 * 5 + c1) / w, (a2 * 100 + b2 * 5 + c2) / w], rtol=1e-10)


# -- degenerate input -------------------------------------------------------------


def test_collinear_vertices_are_named():
    with pytest.raises(DegenerateGeometryError, match="vertices 0, 1 and 3 are collinear") as info:
        exact_map([[0, 0], [0, 10], [50, -5], [0, 30]], frame=(100, 100))
    assert info.value.points == (0, 1, 3)


def test_zero_complex_is_refused():
    # Vertices 1, 2 and 3 on the line y = x: C132 = 0 exactly.
    quad = [[10, -10], [10, 10], [40, 40], [30, 30]]
    assert triangular_complexes(quad)[3] == 0
    with pytest.raises(DegenerateGeometryError, match="vertices 1, 2 and 3"):
        exact_map(quad, frame=(100, 100))


def test_swapped_vertices_fold_the_quadrilateral(trikol):
    swapped = trikol.quad[[0, 1, 3, 2]]  # far-left and far-right exchanged
    with pytest.raises(DegenerateGeometryError, match="sides cross: vertices 2 and 3") as info:
        exact_map(swapped, frame=trikol.frame)
    assert info.value.points == (2, 3)


def test_reflex_vertex_folds_the_quadrilateral(trikol):
    dented = trikol.quad.copy()
    dented[3] = [60.0, 0.0]  # far-left pulled inside the triangle of the others
    with pytest.raises(DegenerateGeometryError, match="vertex 3 lies inside") as info:
        exact_map(dented, frame=trikol.frame)
    assert info.value.points == (3,)


@pytest.mark.parametrize(
    "quad, frame, message",
    [
        ([[0, 0]] * 3, (10, 10), "exactly 4 points"),
        ([[0, 0], [0, 1], [1, 0], [np.nan, 1]], (10, 10), "NaN"),
        ([[0, 0], [0, 1], [1, 0], [1, 1]], (0, 10), "positive"),
        ([[0, 0], [0, 1], [1, 0], [1, 1]], (10, -3), "positive"),
        ([[0, 0], [0, 1], [1, 0], [1, 1]], (10,), r"\(P, Q\)"),
    ],
)
def test_bad_arguments(quad, frame, message):
    with pytest.raises(InputError, match=message):
        exact_map(quad, frame=frame)


def test_far_off_tiny_quadrilaterals_are_refused():
    quad = np.array([[44, -21], [44, 22], [198, -83], [182, 34]]) * 1e-6 + 1e3
    with pytest.raises(DegenerateGeometryError, match="far from the floor origin"):
        exact_map(quad, frame=(176, 144))


def test_rectangle_must_be_a_rectangle(trikol):
    with pytest.raises(InputError, match="bottom-right"):
        exact_map(trikol.quad, rect=(100, 10, 50, 80))


def test_general_solve_refuses_folds_and_collinear_points(trikol):
    corners = rectangle_corners((0, 0, 176, 144))
    with pytest.raises(DegenerateGeometryError, match="image points 0, 1 and 2"):
        four_point_map(trikol.quad, [[0, 0], [1, 1], [2, 2], [5, 0]])
    with pytest.raises(DegenerateGeometryError, match="folds"):
        four_point_map(trikol.quad[[0, 1, 3, 2]], corners)


# -- agreement with the 8x8 solve and OpenCV, against exact rational arithmetic ----


def _rational_solution(floor_xy, image_pq):
    """The exact map through four float32 correspondences, in rational arithmetic."""
    rows = []
    for (x, y), (p, q) in zip(floor_xy, image_pq):
        x, y, p, q = (Fraction(float(v)) for v in (x, y, p, q))
        rows.append([x, y, 1, 0, 0, 0, -p * x, -p * y, p])
        rows.append([0, 0, 0, x, y, 1, -q * x, -q * y, q])
    for col in range(8):
        pivot = next(r for r in range(col, 8) if rows[r][col] != 0)
        rows[col], rows[pivot] = rows[pivot], rows[col]
        for r in range(8):
            if r != col and rows[r][col] != 0:
                factor = rows[r][col] / rows[col][col]
                rows[r] = [a - factor * b for a, b in zip(rows[r], rows[col])]
    h = [rows[k][8] / rows[k][k] for k in range(8)] + [Fraction(1)]
    return [h[0:3], h[3:6], h[6:9]]


def _normalizer(points):
    """Exact rational similarity taking points to centroid 0, RMS distance ~1."""
    centroid = [sum(Fraction(float(v)) for v in points[:, k]) / len(points) for k in (0, 1)]
    scale = Fraction(1.0 / float(np.sqrt(np.mean(np.sum((points - points.mean(0)) ** 2, 1)))))
    return [[scale, 0, -scale * centroid[0]], [0, scale, -scale * centroid[1]], [0, 0, 1]]


def _matmul(A, B):
    return [[sum(A[i][k] * B[k][j] for k in range(3)) for j in range(3)] for i in range(3)]


def _inverse_similarity(N):
    s = N[0][0]
    return [[1 / s, 0, -N[0][2] / s], [0, 1 / s, -N[1][2] / s], [0, 0, 1]]


def _map_error(H, H_exact, floor_xy, image_pq):
    """Relative difference of two maps in coordinates normalized to the data.

    Both matrices are scaled to H[2, 2] = 1, then expressed between the normalized
    floor and image frames, where every entry is O(1); the result is the Frobenius norm
    of the difference over that of the exact map, computed without rounding.
    """
    N_img, N_floor = _normalizer(image_pq), _normalizer(floor_xy)
    back = _inverse_similarity(N_floor)
    H = [[Fraction(float(v)) / Fraction(float(H[2, 2])) for v in row] for row in H]
    exact = _matmul(_matmul(N_img, H_exact), back)
    approx = _matmul(_matmul(N_img, H), back)
    # Compare up to the free scale, fixed on the exact map's largest entry.
    k = max(((i, j) for i in range(3) for j in range(3)), key=lambda ij: abs(exact[ij[0]][ij[1]]))
    ratio = exact[k[0]][k[1]] / approx[k[0]][k[1]]
    diff = sum(float(exact[i][j] - ratio * approx[i][j]) ** 2 for i in range(3) for j in range(3))
    norm = sum(float(exact[i][j]) ** 2 for i in range(3) for j in range(3))
    return np.sqrt(diff / norm)


def _well_conditioned(quad, max_offset=1e4, min_area=1e-4):
    """No triangle smaller than `min_area` of the squared size, not 500 times longer than
    wide, not farther than `max_offset` sizes from the origin."""
    centred = quad - quad.mean(axis=0)
    size2 = np.mean(np.sum(centred**2, axis=1))
    thinnest = min(abs(c) for c in triangular_complexes(centred)) / size2
    narrow, wide = np.linalg.eigvalsh(centred.T @ centred)
    return (
        thinnest > min_area
        and narrow > wide / 500**2
        and np.abs(quad.mean(axis=0)).max() < max_offset * np.sqrt(size2)
    )


def _convex(quad):
    C013, C021, C032, C132 = triangular_complexes(quad)
    return len({np.sign(C013), np.sign(C132), np.sign(C032), -np.sign(C021)}) == 1


@st.composite
def frame_quads(draw):
    """Convex floor quadrilaterals in the paper's vertex order, float32-representable.

    Their shapes range from square-ish to needle-thin (nearly collinear vertices), their
    sizes from 1 cm to 100 m, their distance from the origin up to 10 km.
    """
    angles = np.sort(draw(st.lists(st.floats(0, 2 * np.pi, exclude_max=True), min_size=4, max_size=4, unique=True)))
    radii = np.array(draw(st.lists(st.floats(0.05, 1.0), min_size=4, max_size=4)))
    squash = draw(st.sampled_from([1.0, 0.3, 1e-2, 1e-4, 1e-6]))
    size = draw(st.sampled_from([1.0, 30.0, 1e3, 1e4]))
    offset = draw(st.sampled_from([0.0, 1.0, 1e2, 1e4, 1e6])) * np.array(
        draw(st.tuples(st.floats(-1, 1), st.floats(-1, 1)))
    )
    turn = draw(st.floats(0, np.pi))
    points = np.column_stack([radii * np.cos(angles), squash * radii * np.sin(angles)])
    rotation = np.array([[np.cos(turn), -np.sin(turn)], [np.sin(turn), np.cos(turn)]])
    points = size * points @ rotation.T + offset
    # Walking around the quadrilateral meets vertices 0, 1, 3, 2 in turn.
    quad = points[[0, 1, 3, 2]].astype(np.float32).astype(float)
    width = draw(st.integers(2, 5000))
    frame = (width, draw(st.integers(max(2, width // 100), min(5000, 100 * width))))
    return quad, frame


SQUARE = (np.array([[0, 0], [0, 1], [1, 0], [1, 1]], float), (100, 100))


@settings(max_examples=300, deadline=None)
@given(frame_quads())
@example(SQUARE)
def test_closed_form_agrees_with_the_8x8_solve_and_opencv_or_refuses(case):
    quad, frame = case
    assume(_convex(quad))  # float32 rounding can dent needle-thin shapes
    corners = rectangle_corners((0, 0, *frame))
    well_conditioned = _well_conditioned(quad)
    try:
        H = exact_map(quad, frame=frame)
    except DegenerateGeometryError:
        assert not well_conditioned, "refused a well-conditioned quadrilateral"
        with pytest.raises(DegenerateGeometryError):
            four_point_map(quad, corners)
        return
    exact = _rational_solution(quad, corners)
    assert _map_error(H.as_matrix(), exact, quad, corners) <= RTOL_MAP
    H_8x8 = four_point_map(quad, corners)
    assert _map_error(H_8x8.as_matrix(), exact, quad, corners) <= RTOL_MAP
    # OpenCV forms the products of its 8x8 system (such as -x*p) in single precision and
    # does not normalize: its map is good to ~1e-7 near the origin and worse far from it,
    # so the 1e-9 agreement is held against exact arithmetic, and OpenCV's to its own
    # precision where it has it.
    if _well_conditioned(quad, max_offset=10.0, min_area=0.05):
        H_cv = cv2.getPerspectiveTransform(quad.astype(np.float32), corners.astype(np.float32))
        assert _map_error(H_cv, exact, quad, corners) <= RTOL_OPENCV
        H_cv_exact = [[Fraction(float(v)) for v in row] for row in H_cv]
        assert _map_error(H.as_matrix(), H_cv_exact, quad, corners) <= 2 * RTOL_OPENCV


@settings(max_examples=100, deadline=None)
@given(frame_quads(), st.integers(0, 10**6))
def test_general_solve_on_random_correspondences(case, seed):
    """Any four pixels (a random convex quadrilateral of the image) and four floor points."""
    quad, _ = case
    assume(_convex(quad))
    rng = np.random.default_rng(seed)
    pixels = np.array([[640, 480], [0, 480], [640, 0], [0, 0]]) + rng.uniform(-150, 150, (4, 2))
    pixels = pixels.astype(np.float32).astype(float)
    try:
        H = four_point_map(quad, pixels)
    except DegenerateGeometryError:
        assert not _well_conditioned(quad), "refused a well-conditioned correspondence"
        return
    assert _map_error(H.as_matrix(), _rational_solution(quad, pixels), quad, pixels) <= RTOL_MAP
