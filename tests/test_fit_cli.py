"""``floorcal fit-points``: text and JSON output, the figure, one-line errors."""

import json

import numpy as np
import pytest

from floorcal import exact_map, worked_example
from floorcal.cli import main


def run(capsys, *argv):
    status = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return status, out, err


def write_points(path, xy, pq, extra=None):
    header = "x,y,p,q" + ("" if extra is None else "," + ",".join(extra))
    rows = [header, "# a comment line"]
    for k, ((x, y), (p, q)) in enumerate(zip(xy, pq)):
        values = [x, y, p, q] + ([] if extra is None else [extra[name][k] for name in extra])
        rows.append(",".join(f"{v:.10g}" for v in values))
    path.write_text("\n".join(rows) + "\n")
    return path


@pytest.fixture(scope="module")
def grid():
    example = worked_example()
    H = exact_map(example.quad, frame=example.frame)
    xy = np.array([[x, y] for x in range(50, 200, 25) for y in range(-75, 76, 25)], float)
    pq = H.to_image(xy)
    keep = (pq[:, 0] >= 0) & (pq[:, 0] <= 176) & (pq[:, 1] >= 0) & (pq[:, 1] <= 144)
    return H, xy[keep], pq[keep]


def test_json_has_the_foundation_keys_and_the_fit(tmp_path, capsys, grid):
    H, xy, pq = grid
    rng = np.random.default_rng(1)
    path = write_points(tmp_path / "points.csv", xy, pq + rng.normal(0, 0.3, pq.shape))
    status, out, err = run(capsys, "fit-points", path, "--sigma-px", "0.3", "--json")
    assert status == 0 and err == ""
    result = json.loads(out)
    assert set(result) >= {"coefficients", "matrix", "horizon", "unit", "covariance", "std",
                           "rms_residual_px", "n_points", "n_inliers"}
    assert result["n_points"] == len(xy) and result["n_inliers"] == len(xy)
    assert result["model"] == "pixel" and result["unit"] == "cm"
    covariance = np.array(result["covariance"])
    assert covariance.shape == (8, 8)
    np.testing.assert_allclose(np.sqrt(np.diag(covariance)), list(result["std"].values()))
    # Within a few standard deviations of the truth.
    fitted = np.array(list(result["coefficients"].values()))
    assert (np.abs(fitted - H.as_vector()) < 5 * np.sqrt(np.diag(covariance))).all()
    assert 0.2 < result["rms_residual_px"] < 0.6


def test_text_output_names_the_model_and_writes_the_figure(tmp_path, capsys, grid):
    H, xy, pq = grid
    rng = np.random.default_rng(2)
    noisy = pq + rng.normal(0, 0.3, pq.shape)
    noisy[3] += [30.0, -20.0]
    path = write_points(tmp_path / "points.csv", xy + rng.normal(0, 0.5, xy.shape), noisy)
    out_dir = tmp_path / "out"
    status, out, err = run(capsys, "fit-points", path, "--sigma-px", "0.3", "--sigma-floor", "0.5",
                           "--loss", "cauchy", "--frame", "176x144", "--out", out_dir)
    assert status == 0, err
    assert "errors in variables (Gold Standard)" in out
    assert f"inliers: {len(xy) - 1} of {len(xy)}" in out and "outliers (rows, from 0): 3" in out
    assert "a1 =" in out and "+-" in out and "px/cm" in out
    figure = out_dir / "uncertainty_field.png"
    assert figure.exists() and figure.stat().st_size > 10_000
    # Nothing the user made is overwritten without --force.
    status, out, err = run(capsys, "fit-points", path, "--out", out_dir)
    assert status == 2 and "--force" in err and err.count("\n") == 1


def test_per_point_sigmas_from_the_file(tmp_path, capsys, grid):
    H, xy, pq = grid
    sigmas = {"sigma_px": np.full(len(xy), 0.3), "sigma_floor": np.full(len(xy), 0.5)}
    path = write_points(tmp_path / "points.csv", xy, pq, sigmas)
    status, out, _ = run(capsys, "fit-points", path, "--json")
    result = json.loads(out)
    assert status == 0 and result["model"] == "both" and not result["scale_estimated"]
    status, out, err = run(capsys, "fit-points", path, "--sigma-px", "0.3")
    assert status == 2 and "per-point sigma_px" in err


def test_sandwich_covariance_from_the_command_line(tmp_path, capsys, grid):
    H, xy, pq = grid
    rng = np.random.default_rng(3)
    path = write_points(tmp_path / "points.csv", xy, pq + rng.normal(0, 0.3, pq.shape))
    status, out, _ = run(capsys, "fit-points", path, "--sigma-px", "0.3", "--json")
    model = json.loads(out)
    status, out, _ = run(capsys, "fit-points", path, "--sigma-px", "0.3", "--covariance", "sandwich", "--json")
    sandwich = json.loads(out)
    assert status == 0 and model["covariance_method"] == "model" and sandwich["covariance_method"] == "sandwich"
    assert model["coefficients"] == sandwich["coefficients"]
    assert all(s >= m * (1 - 1e-9) for m, s in zip(model["std"].values(), sandwich["std"].values()))
    status, out, _ = run(capsys, "fit-points", path, "--sigma-px", "0.3", "--covariance", "sandwich")
    assert status == 0 and "raised where the residuals scatter more" in out


def test_four_points_without_noise_have_no_covariance(tmp_path, capsys, grid):
    H, xy, pq = grid
    quad = [0, 5, len(xy) - 6, len(xy) - 1]
    path = write_points(tmp_path / "points.csv", xy[quad], pq[quad])
    status, out, _ = run(capsys, "fit-points", path, "--json")
    result = json.loads(out)
    assert status == 0 and result["noise_scale"] is None
    assert all(v is None for row in result["covariance"] for v in row)
    status, out, _ = run(capsys, "fit-points", path)
    assert status == 0 and "n/a (no redundant points)" in out


@pytest.mark.parametrize(
    "content, message",
    [
        ("x,y,p,q\n1,2,3,4\n5,6,7,8\n9,1,2,3\n", "at least 4"),
        ("x,y,p\n1,2,3\n", "no column q"),
        ("x,y,p,q\n1,2,3,4\n5,6,abc,8\n", "line 3: not all numbers"),
        ("x,y,p,q\n1,2,3,4\n5,6,7\n", "line 3: 3 fields"),
        ("", "is empty"),
        ("x,y,p,q\n0,0,0,0\n1,1,1,1\n2,2,2,2\n3,3,3,3\n4,4,4,4\n", "on one line"),
        ("x,y,p,q\n0,0,0,0\n1,0,10,0\n0,1,0,10\n1,1,11,12\n1,1,12,11\n", "same point"),
        ("x,y,p,q\n0,0,0,0\n1,0,10,0\n0,1,0,nan\n1,1,11,12\n", "NaN"),
    ],
)
def test_bad_input_is_one_line_and_status_2(tmp_path, capsys, content, message):
    path = tmp_path / "points.csv"
    path.write_text(content)
    status, out, err = run(capsys, "fit-points", path)
    assert status == 2 and out == ""
    assert err.count("\n") == 1 and message in err, err


@pytest.mark.parametrize("argv, message", [(["--sigma-px", "-1"], ">= 0"),
                                           (["--unit", "furlong"], "unknown floor unit"),
                                           (["--frame", "176"], "176x144")])
def test_bad_options_are_one_line_and_status_2(tmp_path, capsys, grid, argv, message):
    H, xy, pq = grid
    path = write_points(tmp_path / "points.csv", xy, pq)
    status, out, err = run(capsys, "fit-points", path, *argv)
    assert status == 2 and out == "" and message in err and err.count("\n") == 1


def test_unknown_loss_is_a_usage_error(tmp_path, capsys, grid):
    H, xy, pq = grid
    path = write_points(tmp_path / "points.csv", xy, pq)
    with pytest.raises(SystemExit) as info:
        main(["fit-points", str(path), "--loss", "l1"])
    err = capsys.readouterr().err
    assert info.value.code == 2 and "invalid choice" in err and err.count("\n") == 1
