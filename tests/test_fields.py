"""Pixel grids and the summaries of error fields."""

import numpy as np
import pytest

from floorcal import InputError
from floorcal.fields import frame_grid, lower_region, summarize, value_at


def test_frame_grid_of_the_paper_frame():
    grid = frame_grid((176, 144))
    assert grid.shape == (145, 177, 2)
    np.testing.assert_array_equal(grid[0, 0], [0, 0])
    np.testing.assert_array_equal(grid[-1, -1], [176, 144])
    np.testing.assert_array_equal(grid[3, 5], [5, 3])
    assert frame_grid((176, 144), step=4).shape == (37, 45, 2)
    # A step that does not divide the frame stops short of the edge, never past it.
    grid = frame_grid((176, 144), step=88)
    np.testing.assert_array_equal(grid[:, 0, 1], [0, 88])
    np.testing.assert_array_equal(grid[0, :, 0], [0, 88, 176])


def test_summaries_of_a_known_field():
    frame = (100, 50)
    grid = frame_grid(frame)
    values = grid[..., 1] / 10.0  # 0 at the top row, 5 at the bottom
    values[0, 0] = np.nan  # no floor point there
    summary = summarize(values, grid, frame)
    lower = grid[..., 1] >= 10
    assert summary["max_error"] == 5.0
    assert summary["median_error"] == pytest.approx(np.median(values[lower]))
    assert summary["center_error"] == 2.5
    # Rows q = 0..9 are below 1, less the NaN pixel.
    assert summary["area_below"] == pytest.approx((10 * 101 - 1) / (51 * 101))
    assert lower_region(grid, frame).sum() == 41 * 101
    assert value_at(values, grid, (50.4, 20.2)) == 2.0


def test_bad_field_shapes_are_refused():
    grid = frame_grid((10, 10))
    with pytest.raises(InputError, match="shape"):
        summarize(np.zeros((3, 3)), grid, (10, 10))
    with pytest.raises(InputError, match="positive"):
        frame_grid((10, 0))
