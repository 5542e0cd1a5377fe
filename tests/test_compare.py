"""The three-way comparison (worst case, linearized, MCMC) and ``floorcal compare``."""

import json

import numpy as np
import pytest

from floorcal import InputError, error_field, exact_map, fit_map
from floorcal.bounds import SCAN_RTOL
from floorcal.cli import main
from floorcal.compare import (
    METHODS,
    compare_uncertainty,
    compare_worked_example,
    corner_quad,
    horizon_scene,
    worked_example_scene,
    worst_case_errors,
)

# The worst case is computed from the same 256 closed-form maps as bounds.error_field
# (here with exact_map, there in float32 with a float64 re-evaluation): they agree to
# rounding of float64 floor coordinates of ~200 cm.
ATOL_CM = 1e-9


def run(capsys, *argv):
    status = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return status, out, err


@pytest.fixture(scope="module")
def comparison():
    return compare_worked_example(step=8.0, n_steps=3000, seed=1)


def test_worst_case_is_the_papers_error_field(trikol):
    grid, radius, max_dx, max_dy = worst_case_errors(trikol.quad, trikol.frame, delta=1.0, step=4.0)
    field = error_field(trikol.quad, trikol.frame, delta=1.0, step=4.0)
    np.testing.assert_array_equal(grid, field.grid)
    # The field's float32 scan may pick a vector whose error ties to SCAN_RTOL.
    np.testing.assert_allclose(field.max_dx, max_dx, rtol=SCAN_RTOL, atol=ATOL_CM)
    np.testing.assert_allclose(field.max_dy, max_dy, rtol=SCAN_RTOL, atol=ATOL_CM)
    # The largest displacement lies between the larger coordinate and their hypotenuse.
    assert np.all(radius >= np.maximum(max_dx, max_dy) - ATOL_CM)
    assert np.all(radius <= np.hypot(max_dx, max_dy) + ATOL_CM)
    # The paper's worst |dx|, 3.89 cm at (0, 39) for the full frame: on this grid the
    # nearest pixel (0, 40) is within rounding of it.
    assert 3.8 < max_dx.max() < 3.89


def test_corner_quad_round_trip(trikol, trikol_map):
    np.testing.assert_allclose(corner_quad(trikol_map, trikol.frame), trikol.quad, atol=1e-9)
    scene = horizon_scene()
    with pytest.raises(InputError, match="horizon crosses the frame"):
        corner_quad(scene.truth, scene.frame)
    assert np.isnan(scene.quad).all()


def test_worked_example_scene_is_seeded_and_in_frame(trikol):
    a, b = worked_example_scene(), worked_example_scene()
    np.testing.assert_array_equal(a.correspondences.floor_xy, b.correspondences.floor_xy)
    assert a.correspondences.n == 13
    pq = a.truth.to_image(a.floor_xy_true)
    assert np.all((pq >= 0) & (pq <= np.array(trikol.frame)))
    # The noise is what the description says: 1 cm floor, 0.5 px pixels (26 values each;
    # the sample standard deviation of 26 Gaussian values is within 30% with odds 99%).
    floor_noise = a.correspondences.floor_xy - a.floor_xy_true
    pixel_noise = a.correspondences.image_pq - pq
    assert 0.7 < floor_noise.std() < 1.3 and 0.35 < pixel_noise.std() < 0.65
    assert "13 floor points" in a.description and "seed 2007" in a.description
    c = worked_example_scene(rng=1)
    assert not np.array_equal(a.correspondences.floor_xy, c.correspondences.floor_xy)


def test_comparison_of_the_worked_example(comparison):
    s = comparison.summaries()
    assert set(s) == set(METHODS)
    for row in s.values():
        assert set(row) == {"max_error", "median_error", "center_error", "area_below_1"}
        assert row["median_error"] <= row["max_error"]
    # The paper's worst case at the centre: |dx| 2.85 cm, |dy| 1.50 cm, so a displacement
    # of at least 2.85 cm; the least-squares fit's 95% error there is about half of that.
    assert s["worst_case"]["center_error"] >= 2.85
    assert s["mcmc"]["center_error"] < 0.6 * s["worst_case"]["center_error"]
    # Here the posterior of the floor points is close to Gaussian: the linearized and
    # MCMC fields agree within 10% everywhere (they would not with a flat prior in the
    # paper's own parameters: see docs/uncertainty.md).
    ratio = comparison.mcmc / comparison.linearized
    assert np.all(np.abs(ratio - 1) < 0.10)
    doc = comparison.as_dict()
    json.dumps(doc, allow_nan=False)
    assert doc["unit"] == "cm" and doc["n_points"] == 13 and doc["model"] == "both"


def test_comparison_needs_a_fit(trikol_map):
    with pytest.raises(InputError, match="needs a FitResult"):
        compare_uncertainty(trikol_map, (176, 144))


def test_worst_case_rejects_bad_delta(trikol):
    with pytest.raises(InputError, match="delta"):
        worst_case_errors(trikol.quad, trikol.frame, delta=-1.0)


# -- the command line -------------------------------------------------------------------


def write_points(path, xy, pq, sigma_px, sigma_floor):
    rows = ["x,y,p,q,sigma_px,sigma_floor"]
    rows += [f"{x:.10g},{y:.10g},{p:.10g},{q:.10g},{sigma_px:g},{sigma_floor:g}" for (x, y), (p, q) in zip(xy, pq)]
    path.write_text("\n".join(rows) + "\n")
    return path


@pytest.mark.slow
def test_cli_json_default(capsys):
    status, out, err = run(capsys, "compare", "--json", "--step", "8", "--steps", "3000")
    assert status == 0, err
    doc = json.loads(out)
    for name in ("worst_case", "linearized", "mcmc"):
        assert set(doc[name]) >= {"max_error", "median_error", "center_error", "area_below_1"}
    assert doc["unit"] == "cm" and "conclusion" in doc
    assert doc["posterior"]["n_steps"] == 3000


@pytest.mark.slow
def test_cli_points_text_and_figures(tmp_path, capsys):
    scene = worked_example_scene(rng=5)
    corr = scene.correspondences
    points = write_points(tmp_path / "points.csv", corr.floor_xy, corr.image_pq, 0.5, 1.0)
    out = tmp_path / "cmp"
    status, text, err = run(capsys, "compare", "--points", points, "--frame", "176x144", "--step", "16",
                            "--steps", "3000", "--out", out)
    assert status == 0, err
    assert "worst case" in text and "linearized" in text and "mcmc" in text
    assert "credible intervals" in text and "px/cm" in text
    for name in ("compare.png", "posterior.png", "posterior_field.png"):
        assert (out / name).stat().st_size > 10_000
    # Nothing is overwritten without --force.
    status, _, err = run(capsys, "compare", "--points", points, "--frame", "176x144", "--out", out)
    assert status == 2 and "--force" in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("argv, message", [
    (["--delta", "-1"], "--delta must be a positive"),
    (["--walkers", "8"], "n_walkers must be at least 16"),
    (["--steps", "0"], "n_steps must be at least 1"),
    (["--sigma-px", "0.5"], "--sigma-px goes with --points"),
    (["--step", "0"], "--step must be a positive"),
])
def test_cli_bad_input_one_line(capsys, argv, message):
    status, out, err = run(capsys, "compare", *argv)
    assert status == 2
    assert message in err and len(err.strip().splitlines()) == 1


def test_fit_of_the_scene_sees_its_points(trikol):
    scene = worked_example_scene()
    fit = fit_map(scene.correspondences)
    truth = exact_map(trikol.quad, frame=trikol.frame)
    # 13 points with 1 cm and 0.5 px noise: the fitted map is within a few pixels of the
    # truth at the points.
    assert np.abs(fit.map.to_image(scene.floor_xy_true) - truth.to_image(scene.floor_xy_true)).max() < 3.0
