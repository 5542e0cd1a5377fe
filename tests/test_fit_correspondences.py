"""Point pairs for the fit: validation once, noise forms, the CSV reader."""

import numpy as np
import pytest

from floorcal import Correspondences, DegenerateGeometryError, InputError
from floorcal.correspondences import read_csv

XY = np.array([[0.0, 0.0], [100.0, 0.0], [0.0, 100.0], [100.0, 100.0], [50.0, 40.0]])
PQ = np.array([[10.0, 200.0], [300.0, 210.0], [40.0, 20.0], [280.0, 30.0], [150.0, 120.0]])


def test_noise_forms_become_covariances():
    plain = Correspondences.from_sigmas(XY, PQ)
    assert plain.cov_px is None and plain.cov_floor is None and plain.n == 5
    scalar = Correspondences.from_sigmas(XY, PQ, sigma_px=0.5, sigma_floor=0)
    np.testing.assert_allclose(scalar.cov_px, np.broadcast_to(0.25 * np.eye(2), (5, 2, 2)))
    assert scalar.cov_floor is None  # 0 means exact
    per_point = Correspondences.from_sigmas(XY, PQ, sigma_floor=[1.0, 2.0, 1.0, 1.0, 3.0])
    np.testing.assert_allclose(per_point.cov_floor[[1, 4], 0, 0], [4.0, 9.0])
    full = np.array([[2.0, 0.5], [0.5, 1.0]])
    one = Correspondences.from_sigmas(XY, PQ, sigma_px=full)
    np.testing.assert_allclose(one.cov_px[3], full)
    # Slightly asymmetric input (rounded text) is symmetrized.
    rounded = np.broadcast_to(full, (5, 2, 2)).copy()
    rounded[:, 0, 1] += 1e-9
    sym = Correspondences(XY, PQ, cov_px=rounded)
    assert (sym.cov_px[:, 0, 1] == sym.cov_px[:, 1, 0]).all()


def test_arrays_are_copies_and_read_only():
    xy = XY.copy()
    corr = Correspondences(xy, PQ, cov_px=np.broadcast_to(np.eye(2), (5, 2, 2)).copy())
    xy[0, 0] = 99.0
    assert corr.floor_xy[0, 0] == 0.0
    for array in (corr.floor_xy, corr.image_pq, corr.cov_px):
        assert not array.flags.writeable


@pytest.mark.parametrize(
    "kwargs, error, message",
    [
        (dict(floor_xy=XY[:3], image_pq=PQ[:3]), InputError, "at least 4 point pairs, got 3"),
        (dict(floor_xy=XY, image_pq=PQ[:4]), InputError, "same number of points, got 5 and 4"),
        (dict(floor_xy=XY[:, :1], image_pq=PQ), InputError, r"shape \(N, 2\)"),
        (dict(floor_xy=[[0, 0], [1, 1], [2, 2], [3, 3], [4, 4.0001]], image_pq=PQ),
         DegenerateGeometryError, "floor points lie on one line"),
        (dict(floor_xy=XY, image_pq=[[0, 0], [1, 2], [2, 4], [3, 6], [4, 8]]),
         DegenerateGeometryError, "pixels lie on one line"),
        (dict(floor_xy=np.vstack([XY[:4], XY[1:2]]), image_pq=PQ), InputError,
         "floor points 1 and 4 are the same point"),
        (dict(floor_xy=XY, image_pq=PQ, cov_px=np.ones((5, 2, 2))), InputError, "not positive definite"),
        (dict(floor_xy=XY, image_pq=PQ, cov_px=np.tile([[1.0, 0.5], [0.0, 1.0]], (5, 1, 1))), InputError,
         "not symmetric"),
        (dict(floor_xy=XY, image_pq=PQ, cov_floor=np.ones((4, 2, 2))), InputError, r"shape \(5, 2, 2\)"),
        (dict(floor_xy=XY, image_pq=PQ, cov_floor=np.full((5, 2, 2), np.nan)), InputError, "NaN"),
    ],
)
def test_bad_pairs_are_refused(kwargs, error, message):
    with pytest.raises(error, match=message):
        Correspondences(**kwargs)


@pytest.mark.parametrize("sigma, message", [(-1.0, "positive"), (np.inf, "positive and finite"),
                                            ([1, 2, 0, 1, 1], "rows 2"), ("abc", "numbers")])
def test_bad_sigmas_are_refused(sigma, message):
    with pytest.raises(InputError, match=message):
        Correspondences.from_sigmas(XY, PQ, sigma_px=sigma)


def test_read_csv_with_noise_columns(tmp_path):
    path = tmp_path / "points.csv"
    rows = ["# floor grid", "X, Y, p, q, sigma_px, cov_xx, cov_xy, cov_yy", ""]
    rows += [f"{x},{y},{p},{q},0.5,1.0,0.1,2.0" for (x, y), (p, q) in zip(XY, PQ)]
    path.write_text("\n".join(rows))
    floor_xy, image_pq, sigma_px, sigma_floor = read_csv(path)
    np.testing.assert_array_equal(floor_xy, XY)
    np.testing.assert_array_equal(image_pq, PQ)
    np.testing.assert_array_equal(sigma_px, np.full(5, 0.5))
    assert sigma_floor.shape == (5, 2, 2) and sigma_floor[2, 1, 0] == 0.1 and sigma_floor[0, 1, 1] == 2.0
    corr = Correspondences.from_sigmas(floor_xy, image_pq, sigma_px, sigma_floor)
    assert corr.cov_floor[0, 0, 1] == 0.1


@pytest.mark.parametrize(
    "text, message",
    [
        ("x,y,p,q,sigma_px,cov_pp,cov_pq,cov_qq\n", "both sigma_px and cov_pp"),
        ("x,y,p,q,cov_xx\n", "go together"),
    ],
)
def test_read_csv_refuses_ambiguous_noise(tmp_path, text, message):
    path = tmp_path / "points.csv"
    path.write_text(text)
    with pytest.raises(InputError, match=message):
        read_csv(path)
