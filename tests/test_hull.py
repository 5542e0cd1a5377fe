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
