"""The command line: output, JSON, help and one-line errors with exit status 2."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from floorcal.cli import main

TRIKOL = ["--frame", "176x144", "--quad", "44,-21,44,22,198,-83,182,34"]


def run(capsys, *argv):
    status = main(list(argv))
    out, err = capsys.readouterr()
    return status, out, err


def test_exact_prints_coefficients_with_units_matrix_and_horizon(capsys):
    status, out, err = run(capsys, "exact", *TRIKOL)
    assert status == 0 and err == ""
    assert "a1 =       0.717609  px/cm" in out
    assert "c2 =        372.395  px" in out
    assert "a  =       0.022192  1/cm" in out
    assert "matrix H" in out
    assert "horizon: A*p + B*q + C = 0" in out
    assert "q = -91.7 px at p = 0" in out


def test_exact_json(capsys):
    status, out, _ = run(capsys, "exact", *TRIKOL, "--json", "--unit", "cm")
    assert status == 0
    result = json.loads(out)
    assert set(result) >= {"coefficients", "matrix", "horizon", "unit"}
    assert set(result["coefficients"]) == {"a1", "b1", "c1", "a2", "b2", "c2", "a", "b"}
    assert result["unit"] == "cm"
    assert abs(result["coefficients"]["c2"] - 372.395) < 5e-4
    H = np.array(result["matrix"])
    assert H.shape == (3, 3) and H[2, 2] == 1.0
    A, B, C = result["horizon"]
    assert abs(-C / B - (-91.654)) < 1e-3


def test_exact_on_a_rectangle(capsys):
    # The floor points of the rectangle (40, 30)-(130, 100) under the full-frame map.
    from floorcal import exact_map, worked_example
    from floorcal.exact import rectangle_corners

    example = worked_example()
    full = exact_map(example.quad, frame=example.frame)
    quad = full.to_floor(rectangle_corners((40, 30, 130, 100)))
    text = ",".join(f"{v:.12g}" for v in quad.ravel())
    status, out, _ = run(capsys, "exact", "--frame", "176x144", "--quad", text, "--rect", "40,30,130,100", "--json")
    assert status == 0
    np.testing.assert_allclose(json.loads(out)["matrix"], full.as_matrix(), rtol=1e-9)


def test_negative_first_coordinate_is_not_an_option(capsys):
    status, out, _ = run(capsys, "exact", "--frame", "176x144", "--quad", "-44,-21,-44,22,-198,-83,-182,34", "--json")
    # Mirrored in x: the map exists (the camera looks backwards) and the parser took it.
    assert status == 0
    assert json.loads(out)["coefficients"]["a1"] == pytest.approx(-0.717609, abs=1e-6)


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--frame", "176x144", "--quad", "44,-21,44,22,182,34,198,-83"], "folds"),
        (["--frame", "176x144", "--quad", "44,-21,44,22,44,0,198,-83"], "collinear"),
        (["--frame", "176x144", "--quad", "44,-21,44,22,198,-83"], "needs 8"),
        (["--frame", "176x144", "--quad", "44,-21,44,22,198,-83,182,abc"], "must be numbers"),
        (["--frame", "176x0", "--quad", "44,-21,44,22,198,-83,182,34"], "positive"),
        (["--frame", "-176x144", "--quad", "44,-21,44,22,198,-83,182,34"], "positive"),
        (["--frame", "176", "--quad", "44,-21,44,22,198,-83,182,34"], "176x144"),
        ([*TRIKOL, "--rect", "10,10,100,200"], "inside the frame"),
        ([*TRIKOL, "--unit", "furlong"], "unknown floor unit"),
    ],
)
def test_bad_input_is_one_line_and_status_2(capsys, argv, message):
    status, out, err = run(capsys, "exact", *argv)
    assert status == 2
    assert out == ""
    assert err.count("\n") == 1 and message in err


def test_missing_argument_is_one_line_and_status_2(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["exact", "--quad", "44,-21,44,22,198,-83,182,34"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "required: --frame" in err


def test_help_explains_the_vertex_order():
    for argv in (["--help"], ["exact", "--help"]):
        done = subprocess.run([sys.executable, "-m", "floorcal", *argv], capture_output=True, text=True)
        assert done.returncode == 0
        for line in ("0 near-right", "1 near-left", "2 far-right", "3 far-left"):
            assert line in done.stdout
        assert "(P, Q)" in done.stdout and "(0, 0)" in done.stdout


def test_a_closed_pipe_stops_the_output_quietly():
    # `floorcal exact ... | head -1`: the reader goes away before everything is written.
    read_end, write_end = os.pipe()
    os.close(read_end)
    try:
        done = subprocess.run([sys.executable, "-m", "floorcal", "exact", "--quad", "44,-21,44,22,198,-83,182,34",
                               "--frame", "176x144"], stdout=write_end, stderr=subprocess.PIPE, text=True)
    finally:
        os.close(write_end)
    assert done.returncode == 1 and done.stderr == ""


def test_usage_error_from_the_shell_is_one_line():
    done = subprocess.run([sys.executable, "-m", "floorcal", "exact", "--frame"], capture_output=True, text=True)
    assert done.returncode == 2
    assert done.stderr.count("\n") == 1 and "Traceback" not in done.stderr
