"""``floorcal bounds``: text, JSON, files and one-line refusals with exit status 2."""

import json

import numpy as np
import pytest

from floorcal.cli import main

TRIKOL = ["--frame", "176x144", "--quad", "44,-21,44,22,198,-83,182,34"]


def run(capsys, *argv):
    status = main(list(argv))
    out, err = capsys.readouterr()
    return status, out, err


def test_bounds_json_of_the_worked_example(capsys):
    status, out, err = run(capsys, "bounds", *TRIKOL, "--delta", "1", "--json")
    assert status == 0 and err == ""
    result = json.loads(out)
    assert result["max_error_x"] == pytest.approx(3.8866, abs=1e-4)
    assert result["max_error_y"] == pytest.approx(2.5322, abs=1e-4)
    assert result["argmax_pixel_x"] == [0.0, 39.0]
    assert result["worst_vector_x"] == 124
    assert result["center_error"] == pytest.approx([2.8512, 1.5030], abs=1e-4)
    assert result["method"] == "exact" and result["unit"] == "cm" and result["delta"] == 1.0


def test_bounds_text(capsys):
    status, out, _ = run(capsys, "bounds", *TRIKOL)
    assert status == 0
    assert "max |dx| = 3.887 cm at pixel (0, 39), sign vector 124" in out
    assert "at the frame centre (88, 72)" in out


def test_bounds_linear_with_a_delta_in_millimetres(capsys):
    status, out, _ = run(capsys, "bounds", *TRIKOL, "--method", "linear", "--delta", "10mm", "--json")
    result = json.loads(out)
    assert status == 0 and result["method"] == "linear" and result["delta"] == pytest.approx(1.0)
    assert result["max_error_x"] == pytest.approx(3.78, abs=0.005)


def test_bounds_on_a_small_rectangle_reports_no_bound(capsys):
    status, out, _ = run(capsys, "bounds", *TRIKOL, "--rect", "66,54,110,90", "--json")
    result = json.loads(out)
    assert status == 0
    assert result["max_error_x"] is None and result["max_finite_error_x"] > 1e5
    assert 0 < result["unbounded_fraction"] < 0.2
    assert result["rect"] == [66, 54, 110, 90]
    status, out, _ = run(capsys, "bounds", *TRIKOL, "--rect", "66,54,110,90")
    assert "max |dx| unbounded" in out and "no finite bound at 5.8% of the pixels" in out


def test_bounds_box_on_a_coarse_grid(capsys):
    status, out, _ = run(capsys, "bounds", *TRIKOL, "--method", "box", "--step", "88", "--json")
    result = json.loads(out)
    assert status == 0 and result["method"] == "box" and result["step"] == 88
    assert result["box_exceeds"] == 0 and result["box_pixels"] == 6


@pytest.mark.slow
def test_bounds_writes_figures_and_the_field(capsys, tmp_path):
    out_dir = tmp_path / "field"
    status, out, _ = run(capsys, "bounds", *TRIKOL, "--out", str(out_dir))
    assert status == 0
    for name in ("error_field.npz", "error_field.png", "error_histogram.png"):
        assert (out_dir / name).stat().st_size > 1000
    saved = np.load(out_dir / "error_field.npz")
    assert saved["max_dx"].shape == (145, 177)
    assert saved["max_dx"].max() == pytest.approx(3.8866, abs=1e-4)
    assert json.loads(str(saved["meta"]))["worst_vector_x"] == 124
    # Nothing is overwritten without --force.
    status, _, err = run(capsys, "bounds", *TRIKOL, "--out", str(out_dir))
    assert status == 2 and "--force" in err
    assert run(capsys, "bounds", *TRIKOL, "--out", str(out_dir), "--force")[0] == 0


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--frame", "176x144", "--quad", "0,0,0,10,0,20,30,5"], "collinear"),
        ([*TRIKOL, "--rect", "0,0,200,100"], "leaves the frame"),
        ([*TRIKOL, "--rect", "10,10,5,20"], "bottom-right"),
        ([*TRIKOL, "--delta", "0"], "--delta must be a positive"),
        ([*TRIKOL, "--delta", "-1"], "--delta must be a positive"),
        ([*TRIKOL, "--delta", "abc"], "cannot read the length"),
        ([*TRIKOL, "--delta", "40"], "too large"),
    ],
)
def test_bounds_refuses_bad_input_in_one_line(capsys, argv, message):
    status, out, err = run(capsys, "bounds", *argv)
    assert status == 2 and out == ""
    assert err.count("\n") == 1 and message in err and err.startswith("floorcal bounds: error:")
