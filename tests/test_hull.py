import numpy as np
import pytest
from scipy.spatial import ConvexHull

from floorcal._hull import convex_hull_indices


def test_square_lattice_has_its_four_corners_as_vertices():
    i, j = np.meshgrid(np.arange(5.0), np.arange(4.0), indexing="ij")
    points = np.column_stack([i.ravel(), j.ravel()])
    hull = convex_hull_indices(points)
    # Counter-clockwise from the smallest x (then y): (0, 0), (4, 0), (4, 3), (0, 3).
    assert points[hull].tolist() == [[0, 0], [4, 0], [4, 3], [0, 3]]


@pytest.mark.parametrize("seed", range(20))
def test_same_vertices_in_the_same_order_as_qhull(seed):
    rng = np.random.default_rng(seed)
    points = rng.normal(size=(rng.integers(3, 80), 2)) * 10.0 ** rng.uniform(-2, 3)
    expected = ConvexHull(points).vertices  # counter-clockwise too
    hull = convex_hull_indices(points)
    start = int(np.flatnonzero(expected == hull[0])[0])
    assert np.array_equal(np.roll(expected, -start), hull)


def test_fewer_than_three_points():
    assert convex_hull_indices(np.array([[1.0, 2.0], [0.0, 5.0]])).tolist() == [1, 0]


def test_rows_of_a_noise_free_lattice_in_perspective_are_edges():
    # Collinear up to rounding: Qhull's tolerance merges them, and so must the hull.
    from floorcal.projective import ProjectiveMap

    i, j = np.meshgrid(np.arange(6.0), np.arange(5.0), indexing="ij")
    H = np.array([[40.0, 5.0, 100.0], [3.0, -30.0, 400.0], [0.0005, 0.004, 1.0]])
    points = ProjectiveMap.from_matrix(H).to_image(np.column_stack([i.ravel(), j.ravel()]))
    corners = {0, 4, 25, 29}  # (0, 0), (0, 4), (5, 0), (5, 4)
    assert set(convex_hull_indices(points).tolist()) == corners
    assert set(ConvexHull(points).vertices.tolist()) == corners
