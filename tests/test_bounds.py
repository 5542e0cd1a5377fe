"""The paper's error analysis: majorant, first-order variations, error fields, the box."""

import numpy as np
import pytest

from floorcal import (
    DegenerateGeometryError,
    InputError,
    ProjectiveMap,
    closed_form,
    error_field,
    exact_map,
    first_order_variations,
    floor_sensitivity,
    majorant,
    sign_vectors,
)
from floorcal.bounds import (
    LINEAR_RTOL,
    NARROWING_VECTOR,
    SCAN_RTOL,
    WIDENING_VECTOR,
    box_worst_case,
    rectangle_scan,
    vector_number,
)
from floorcal.fields import frame_grid

# casadi's derivatives are exact up to rounding; the paper's chain of formulas divides
# by complexes and znam, which costs a few digits: 1e-8 relative, as the task asks.
RTOL_AD = 1e-8
# The paper's printed values are rounded to two decimals (cm).
ATOL_PRINTED_CM = 0.005
# A quarter of the frame's width and height, centred: the documented small rectangle
# of docs/error_analysis.md.
SMALL_RECT = (66.0, 54.0, 110.0, 90.0)


@pytest.fixture(scope="module")
def exact(trikol):
    return error_field(trikol.quad, trikol.frame, delta=1.0)


@pytest.fixture(scope="module")
def linear(trikol):
    return error_field(trikol.quad, trikol.frame, delta=1.0, method="linear")


# -- sign vectors -----------------------------------------------------------------


def test_sign_vector_numbering():
    signs = sign_vectors()
    assert signs.shape == (256, 8)
    assert all(vector_number(signs[n]) == n for n in range(256))
    # 39 = 0b00100111: dx0, dy0, dx1 and dy2 negative.
    np.testing.assert_array_equal(signs[WIDENING_VECTOR], [-1, -1, -1, 1, 1, -1, 1, 1])
    np.testing.assert_array_equal(signs[NARROWING_VECTOR], -signs[WIDENING_VECTOR])
    assert NARROWING_VECTOR == 255 - WIDENING_VECTOR


def test_vector_39_widens_the_field_of_view(trikol):
    """Near edge closer (x0, x1 smaller), far edge farther, both sides outward."""
    moved = trikol.quad + sign_vectors()[WIDENING_VECTOR].reshape(4, 2)
    near, far = [0, 1], [2, 3]
    assert (moved[near, 0] < trikol.quad[near, 0]).all() and (moved[far, 0] > trikol.quad[far, 0]).all()
    right, left = [0, 2], [1, 3]  # y to the left: the right side has the smaller y
    assert (moved[right, 1] < trikol.quad[right, 1]).all() and (moved[left, 1] > trikol.quad[left, 1]).all()


# -- the crude majorant -------------------------------------------------------------


def test_majorant_values_of_the_text(trikol):
    m = majorant(trikol.quad, trikol.frame, 1.0)
    assert m.D == trikol.record["error_analysis"]["majorant_D"]
    # The tight first-order bounds, by hand for C013: |22-34| + |34+21| + |-21-22|
    # + |182-44| + |44-182| + |44-44| = 110 + 276.
    assert m.D_tight == {"D013": 386.0, "D021": 518.0, "D032": 542.0, "D132": 542.0}


def test_tight_D_is_the_largest_first_order_variation(trikol):
    v = first_order_variations(trikol.quad, trikol.frame, sign_vectors())
    m = majorant(trikol.quad, trikol.frame, 1.0)
    for name in ("013", "021", "032", "132"):
        largest = np.abs(getattr(v, "dC" + name)).max()
        assert largest == pytest.approx(m.D_tight["D" + name], rel=1e-12)
        assert m.D["D" + name] >= largest


def test_literal_majorant_is_no_bound_when_x_changes_sign(trikol):
    """2|x0+x1+x3| is not a bound once the floor origin lies among the vertices."""
    quad = trikol.quad - [120.0, 0.0]  # the same quadrilateral, origin moved forward
    m = majorant(quad, trikol.frame, 1.0)
    v = first_order_variations(quad, trikol.frame, sign_vectors())
    assert m.D["D013"] < np.abs(v.dC013).max()
    # The tight bound does not depend on the origin.
    assert m.D_tight == majorant(trikol.quad, trikol.frame, 1.0).D_tight


def test_majorant_bounds_every_coefficient_variation(trikol):
    m = majorant(trikol.quad, trikol.frame, 1.0)
    v = first_order_variations(trikol.quad, trikol.frame, sign_vectors())
    largest = np.abs(v.dcoefficients).max(axis=0)
    assert (m.coefficient_bounds >= largest).all()
    # ... and overshoots each by a factor of 1.5 to 30.
    ratio = m.coefficient_bounds / largest
    assert (ratio > 1.5).all() and (ratio < 30).all()


def test_majorant_field_is_metres_where_the_truth_is_centimetres(trikol, linear, exact):
    """The paper: 1 cm errors give about 1 m by the majorant."""
    crude = error_field(trikol.quad, trikol.frame, method="majorant")
    assert np.all(crude.max_dx >= linear.max_dx) and np.all(crude.max_dy >= linear.max_dy)
    centre = crude.center_error
    assert 50 < centre[0] < 500 and 20 < centre[1] < 500
    assert crude.max_error("x") / exact.max_error("x") > 50
    assert crude.worst_vector("x") == -1


# -- first-order variations -----------------------------------------------------------


def test_first_order_variations_of_the_widening_vector(trikol):
    expected = trikol.record["error_analysis"]["widening_dC"]
    signs = sign_vectors()
    v = first_order_variations(trikol.quad, trikol.frame, signs[[WIDENING_VECTOR, NARROWING_VECTOR]])
    for name, value in expected.items():
        if name.startswith("dC"):
            np.testing.assert_array_equal(getattr(v, name), [value, -value])
    # To first order the opposite vector gives exactly the opposite variations.
    np.testing.assert_array_equal(v.dcoefficients[0], -v.dcoefficients[1])


def test_finite_differences_with_1_cm_steps(trikol):
    """The author's check: the widening vector's variations of the floor points.

    Central differences with 1 cm steps agree with the first-order variations to 3
    decimal places (cm) over the whole frame; one-sided differences only to 2, because
    the second-order term of a 1 cm step is ~1e-2 cm here.
    """
    grid = frame_grid(trikol.frame)
    d = sign_vectors()[WIDENING_VECTOR]
    v = first_order_variations(trikol.quad, trikol.frame, d, pixels=grid)
    H0 = exact_map(trikol.quad, frame=trikol.frame)
    plus = exact_map(trikol.quad + d.reshape(4, 2), frame=trikol.frame).to_floor(grid)
    minus = exact_map(trikol.quad - d.reshape(4, 2), frame=trikol.frame).to_floor(grid)
    central = np.abs((plus - minus) / 2 - v.dfloor).max()
    forward = np.abs(plus - H0.to_floor(grid) - v.dfloor).max()
    assert central < 1e-3
    assert 5e-3 < forward < 5e-2
    # And with steps of 1e-6 cm the first-order variations are the derivative itself.
    h = 1e-6
    step = closed_form(trikol.quad + h * d.reshape(4, 2), trikol.frame).coefficients
    nominal = closed_form(trikol.quad, trikol.frame).coefficients
    np.testing.assert_allclose((step - nominal) / h, v.dcoefficients, rtol=1e-4, atol=1e-9)


def _casadi_model(quad, size):
    """Coefficients by casadi's symbolic 8x8 solve, floor points by Cramer's rule."""
    import casadi as ca

    theta = ca.SX.sym("theta", 8)
    pixel = ca.SX.sym("pixel", 2)
    P, Q = size
    rows, rhs = [], []
    for k, (pk, qk) in enumerate(((P, Q), (0, Q), (P, 0), (0, 0))):
        x, y = quad[k, 0] + theta[2 * k], quad[k, 1] + theta[2 * k + 1]
        rows += [ca.horzcat(x, y, 1, 0, 0, 0, -pk * x, -pk * y), ca.horzcat(0, 0, 0, x, y, 1, -qk * x, -qk * y)]
        rhs += [pk, qk]
    h = ca.solve(ca.vertcat(*rows), ca.vertcat(*rhs))
    a1, b1, c1, a2, b2, c2, a, b = (h[i] for i in range(8))
    p, q = pixel[0], pixel[1]
    m11, m12, r1, m21, m22, r2 = a1 - a * p, b1 - b * p, p - c1, a2 - a * q, b2 - b * q, q - c2
    det = m11 * m22 - m12 * m21
    floor = ca.vertcat((r1 * m22 - m12 * r2) / det, (m11 * r2 - r1 * m21) / det)
    return ca.Function("model", [theta, pixel], [ca.jacobian(h, theta), ca.jacobian(floor, theta)])


@pytest.mark.parametrize("rect", [None, (30.0, 20.0, 150.0, 130.0)])
def test_variations_against_automatic_differentiation(trikol, rect):
    v = first_order_variations(trikol.quad, trikol.frame, np.eye(8), rect=rect)
    p3, q3, p0, q0 = v.rect
    model = _casadi_model(v.calibration_quad, (p0 - p3, q0 - q3))
    pixels = np.array([[0.0, 0.0], [88.0, 72.0], [0.0, 39.0], [170.0, 5.0], [13.0, 140.0]])
    sensitivity = floor_sensitivity(trikol.quad, trikol.frame, pixels, rect=rect)
    paper = first_order_variations(trikol.quad, trikol.frame, np.eye(8), rect=rect, pixels=pixels).dfloor
    for k, (p, q) in enumerate(pixels):
        d_coefficients, d_floor = (np.array(m) for m in model(np.zeros(8), [p - p3, q - q3]))
        # Relative to each coefficient's (each floor coordinate's) largest derivative.
        _assert_relative(v.dcoefficients, d_coefficients.T, axis=0)
        _assert_relative(sensitivity[k], d_floor, axis=1)
        _assert_relative(paper[:, k].T, d_floor, axis=1)


def _assert_relative(actual, expected, axis):
    scale = np.abs(expected).max(axis=axis, keepdims=True)
    assert np.all(np.abs(actual - expected) <= RTOL_AD * scale), np.abs(actual - expected).max()


# -- the error field ------------------------------------------------------------------


def test_exact_field_of_the_worked_example(trikol, exact):
    printed = trikol.record["error_analysis"]["max_error_exact_cm"]
    assert exact.max_error("x") == pytest.approx(printed["x"], abs=ATOL_PRINTED_CM)
    assert exact.max_error("y") == pytest.approx(printed["y"], abs=ATOL_PRINTED_CM)
    assert exact.grid.shape == (145, 177, 2)
    assert exact.argmax_pixel("x") == (0.0, 39.0)
    # The paper's vector of the largest error, "No 124" (its label 11111100 is one bit off).
    assert exact.worst_vector("x") == 124
    # The text's 3.9 cm, and more than the 1 cm calibration error ("interpolation").
    assert round(exact.max_error("x"), 1) == trikol.record["error_analysis"]["max_error_text_cm"]
    assert exact.unbounded_fraction == 0.0
    # At the frame's corners the error is the vertex's own: exactly delta.
    for p, q in ((0, 0), (-1, 0), (0, -1), (-1, -1)):
        assert exact.max_dx[q, p] == pytest.approx(1.0, abs=1e-12)


def test_exact_field_against_solving_every_map(trikol, exact):
    """The lead's convention: closed_form for each quad, to_floor, max over the 256."""
    quads = trikol.quad[None] + sign_vectors().reshape(256, 4, 2)
    coefficients = closed_form(quads, trikol.frame).coefficients
    nominal = exact_map(trikol.quad, frame=trikol.frame).to_floor(exact.grid)
    errors = np.stack([np.abs(ProjectiveMap.from_vector(c).to_floor(exact.grid) - nominal) for c in coefficients])
    np.testing.assert_allclose(exact.max_dx, errors[..., 0].max(axis=0), rtol=SCAN_RTOL)
    np.testing.assert_allclose(exact.max_dy, errors[..., 1].max(axis=0), rtol=SCAN_RTOL)
    # The vector reported attains the error reported.
    picked = np.take_along_axis(errors[..., 0], exact.worst_vector_x[None].astype(int), axis=0)[0]
    np.testing.assert_allclose(picked, exact.max_dx, rtol=1e-12)


def test_linear_field_of_the_worked_example(trikol, linear, exact):
    printed = trikol.record["error_analysis"]["max_error_linear_cm"]
    assert linear.max_error("x") == pytest.approx(printed["x"], abs=ATOL_PRINTED_CM)
    assert linear.max_error("y") == pytest.approx(printed["y"], abs=ATOL_PRINTED_CM)
    # First order is close to exact for 1 cm errors: the second-order term is ~0.1 cm.
    assert np.abs(linear.max_dx - exact.max_dx).max() < 0.15
    assert np.abs(linear.max_dy - exact.max_dy).max() < 0.15


def test_l1_closed_form_equals_the_enumeration(trikol, linear):
    """max over the 256 vertices of the paper's first-order dx = delta * |J|_1."""
    signs = sign_vectors()
    v = first_order_variations(trikol.quad, trikol.frame, 1.0 * signs, pixels=linear.grid)
    enumerated = np.abs(v.dfloor).max(axis=0)
    np.testing.assert_allclose(linear.max_dx, enumerated[..., 0], rtol=LINEAR_RTOL)
    np.testing.assert_allclose(linear.max_dy, enumerated[..., 1], rtol=LINEAR_RTOL)
    # The same vector, wherever the best one is not a near-tie (np.argmax takes the
    # smaller of a vector and its opposite, as the closed form does).
    for c, vectors in ((0, linear.worst_vector_x), (1, linear.worst_vector_y)):
        values = np.abs(v.dfloor[..., c])
        first = values.argmax(axis=0)
        top2 = np.sort(values, axis=0)[-3]  # [-1] and [-2] are a vector and its opposite
        clear = (values.max(axis=0) - top2) > LINEAR_RTOL * values.max(axis=0)
        np.testing.assert_array_equal(vectors[clear], first[clear])


def test_sensitivity_row_gives_the_linear_error_of_any_vector(trikol):
    pixels = np.array([[88.0, 72.0], [0.0, 40.0]])
    J = floor_sensitivity(trikol.quad, trikol.frame, pixels)
    signs = sign_vectors()
    v = first_order_variations(trikol.quad, trikol.frame, 0.5 * signs, pixels=pixels)
    np.testing.assert_allclose(0.5 * np.einsum("mci,ki->kmc", J, signs), v.dfloor, atol=1e-12)


def test_error_field_is_linear_in_delta_to_first_order(trikol, linear):
    half = error_field(trikol.quad, trikol.frame, delta=0.5, method="linear")
    np.testing.assert_allclose(half.max_dx, linear.max_dx / 2, rtol=LINEAR_RTOL)


def test_error_field_result_keeps_its_inputs_and_is_read_only(trikol, exact):
    assert exact.method == "exact" and exact.delta == 1.0 and exact.unit == "cm"
    assert exact.rect == (0.0, 0.0, 176.0, 144.0)
    np.testing.assert_array_equal(exact.quad, trikol.quad)
    np.testing.assert_array_equal(exact.calibration_quad, trikol.quad)
    with pytest.raises(ValueError):
        exact.max_dx[0, 0] = 0.0
    summary = exact.summary()
    assert summary["worst_vector_x"] == 124 and summary["argmax_pixel_x"] == [0.0, 39.0]
    assert summary["center_error"] == pytest.approx([2.8512, 1.5030], abs=1e-4)


def test_a_step_gives_a_coarser_grid(trikol, exact):
    coarse = error_field(trikol.quad, trikol.frame, step=4.0)
    assert coarse.grid.shape == (37, 45, 2)
    np.testing.assert_allclose(coarse.max_dx, exact.max_dx[::4, ::4], rtol=SCAN_RTOL)


@pytest.mark.slow
@pytest.mark.parametrize("camera, delta", [(3, 0.5), (11, 0.1)])
def test_float32_scan_on_a_large_frame(camera_maps, camera, delta):
    """A 640 x 480 frame of a random camera, 5 mm and 1 mm errors, against float64."""
    _, H = camera_maps[camera]
    frame = (640, 480)
    corners = np.array([[640, 480], [0, 480], [640, 0], [0, 0]], dtype=float)
    quad = H.inverse().to_image(corners)  # floor points of the frame's corners
    field = error_field(quad, frame, delta=delta, step=4.0)
    quads = quad[None] + delta * sign_vectors().reshape(256, 4, 2)
    coefficients = closed_form(quads, frame).coefficients
    nominal = exact_map(quad, frame=frame).to_floor(field.grid)
    largest = np.zeros(field.grid.shape)
    for c in coefficients:
        largest = np.maximum(largest, np.abs(ProjectiveMap.from_vector(c).to_floor(field.grid) - nominal))
    np.testing.assert_allclose(field.max_dx, largest[..., 0], rtol=SCAN_RTOL)
    np.testing.assert_allclose(field.max_dy, largest[..., 1], rtol=SCAN_RTOL)


# -- calibration rectangles -------------------------------------------------------------


def test_full_frame_rectangle_is_the_full_frame(trikol, exact):
    same = error_field(trikol.quad, trikol.frame, rect=(0, 0, 176, 144))
    np.testing.assert_allclose(same.max_dx, exact.max_dx, rtol=1e-12)


def test_small_rectangle_gives_kilometres_at_the_top_and_centimetres_at_the_centre(trikol):
    """The paper's "extrapolation" errors, on the documented rectangle SMALL_RECT."""
    field = error_field(trikol.quad, trikol.frame, rect=SMALL_RECT)
    np.testing.assert_allclose(field.calibration_quad,
                               exact_map(trikol.quad, frame=trikol.frame).to_floor(
                                   [[110, 90], [66, 90], [110, 54], [66, 54]]))
    centre = field.center_error
    assert 1.0 < centre[0] < 10.0 and 1.0 < centre[1] < 10.0
    top = field.max_dx[:10]
    # Some perturbed calibrations put the horizon into the top of the frame: no bound.
    assert 0.01 < field.unbounded_fraction < 0.2
    assert np.isinf(top).any() and not np.isinf(field.max_dx[72:]).any()
    # Elsewhere in the top rows: kilometres (1 km = 1e5 cm) to tens of kilometres.
    assert 1e5 < top[np.isfinite(top)].max() < 1e7
    # The lower half of the frame stays within metres.
    assert field.max_dx[72:].max() < 100.0


def test_rectangle_scan_shows_the_papers_conclusion(trikol):
    scan = rectangle_scan(trikol.quad, trikol.frame, fractions=(1.0, 0.5), positions=3, step=4.0)
    rows = {(round(w, 3), round(h, 3), i, j): k for k, (w, h, i, j) in enumerate(scan.layout)}
    full = scan.max_error[rows[(1.0, 1.0, 1, 1)]]
    # Smaller rectangles, wherever they are, give larger worst errors.
    half = scan.max_error[[rows[(0.5, 0.5, i, j)] for i in range(3) for j in range(3)]]
    assert (half[:, 0] > 2 * full[0]).all()
    # Wider is better: at each height, the full-width strip beats the centred half-width
    # rectangle, in x and in y.
    for j in range(3):
        assert (scan.max_error[rows[(1.0, 0.5, 1, j)]] < scan.max_error[rows[(0.5, 0.5, 1, j)]]).all()
    # A rectangle at the bottom of the frame extrapolates worse than one in the middle.
    assert scan.max_error[rows[(0.5, 0.5, 1, 2)], 0] > scan.max_error[rows[(0.5, 0.5, 1, 1)], 0]


# -- beyond the paper: the box ------------------------------------------------------------


def test_error_is_linear_fractional_in_each_coordinate(trikol):
    """The reason the vertices suffice: along one coordinate, x(t) = (a + b t)/(c + t).

    A linear-fractional function keeps the cross-ratio of four points; test it for
    every coordinate at a few pixels, with the map solved by the closed form.
    """
    from floorcal.projective import cross_ratio

    t = np.array([-1.0, -0.3, 0.4, 1.0])
    grid = np.array([[0.0, 39.0], [88.0, 72.0], [170.0, 3.0]])
    for i in range(8):
        thetas = np.zeros((4, 8))
        thetas[:, i] = t
        quads = trikol.quad[None] + thetas.reshape(4, 4, 2)
        maps = [ProjectiveMap.from_vector(c) for c in closed_form(quads, trikol.frame).coefficients]
        floor = np.stack([H.to_floor(grid) for H in maps])  # (4 t, pixels, 2)
        for c in (0, 1):
            np.testing.assert_allclose(cross_ratio(floor[..., c].T), cross_ratio(t), rtol=1e-6)


def test_box_maximum_is_a_vertex(trikol, exact):
    pixels = np.array([[0.0, 39.0], [92.0, 0.0], [88.0, 72.0], [37.0, 111.0]])
    box = box_worst_case(trikol.quad, trikol.frame, pixels, rng=7)
    assert box.certified.all()
    assert box.at_vertex.all()
    np.testing.assert_allclose(box.box_max, box.vertex_max, rtol=1e-9)
    assert box.box_max[0, 0] == pytest.approx(exact.max_error("x"), rel=1e-12)
    assert box.vertex_vector[0, 0] == 124
    assert np.all(np.abs(box.box_errors) <= 1.0)


def test_box_near_the_horizon_of_a_small_rectangle(trikol):
    # (164, 11): 32 km; (0, 0): some vertex loses the floor (unbounded).
    box = box_worst_case(trikol.quad, trikol.frame, [[164.0, 11.0], [0.0, 0.0]], rect=SMALL_RECT, rng=3)
    assert box.certified.tolist() == [True, False]
    assert 1e6 < box.vertex_max[0, 0] < 1e7
    assert box.at_vertex[0].all()
    assert np.isinf(box.vertex_max[1]).all() and np.isinf(box.box_max[1]).all()


def test_box_method_over_a_coarse_grid(trikol, exact):
    field = error_field(trikol.quad, trikol.frame, method="box", step=44.0, rng=5)
    assert field.grid.shape == (4, 5, 2)
    np.testing.assert_allclose(field.max_dx, exact.max_dx[::44, ::44], rtol=1e-9)
    assert field.notes["box_exceeds"] == 0
    assert field.notes["box_pixels_certified"] == 20
    assert (field.worst_vector_x >= 0).all()


# -- refusals ----------------------------------------------------------------------------


@pytest.mark.parametrize("delta", [0.0, -1.0, float("nan"), "x"])
def test_bad_delta(trikol, delta):
    with pytest.raises(InputError, match="delta"):
        error_field(trikol.quad, trikol.frame, delta=delta)


def test_delta_too_large_for_the_quadrilateral(trikol):
    with pytest.raises(InputError, match="too large"):
        error_field(trikol.quad, trikol.frame, delta=30.0)


@pytest.mark.parametrize("rect", [(-1, 0, 100, 100), (0, 0, 177, 100), (50, 50, 40, 60)])
def test_rectangle_outside_the_frame(trikol, rect):
    with pytest.raises(InputError):
        error_field(trikol.quad, trikol.frame, rect=rect)


def test_degenerate_quadrilateral(trikol):
    with pytest.raises(DegenerateGeometryError, match="collinear"):
        error_field([[0, 0], [0, 10], [0, 20], [30, 5]], trikol.frame)


def test_unknown_method(trikol):
    with pytest.raises(InputError, match="method"):
        error_field(trikol.quad, trikol.frame, method="monte-carlo")


def test_majorant_pixel_error_terms(trikol):
    """The text's dP/P and dQ/Q terms add |coefficient| * dP/P to a1, b1, c1 (and Q to row 2)."""
    exact_corners = majorant(trikol.quad, trikol.frame, 1.0)
    moved = majorant(trikol.quad, trikol.frame, 1.0, pixel_error=(1.0, 2.0))
    H = exact_map(trikol.quad, frame=trikol.frame).as_vector()
    expected = np.abs(H[:6]) * np.repeat([1.0 / 176, 2.0 / 144], 3)
    np.testing.assert_allclose(moved.coefficient_bounds[:6] - exact_corners.coefficient_bounds[:6], expected, rtol=1e-9)
    np.testing.assert_array_equal(moved.coefficient_bounds[6:], exact_corners.coefficient_bounds[6:])
