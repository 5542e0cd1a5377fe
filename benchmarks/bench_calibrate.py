"""End to end: floorcal fit on seeded renders, against their ground truth.

For each render of floorcal.synthetic.scene_suite with a grid, calibrate_image (detection,
robust fit, cross-validation) is run on the image alone and compared with the truth:

- the floor error of the fitted map: the distance between the floor point it sees and
  the true one, at 15 x 15 pixels over the lower 70% of the frame (those that see the
  floor plane), in floor units;
- the Cramer-Rao bound for the same corners with the true corner noise: the detected
  corners' errors against the true corners give an isotropic pixel sigma per render; the
  bound for those true corners and that sigma (floorcal.cramer_rao_bound) gives the
  smallest RMS floor error any unbiased fit could reach at the same pixels;
- the coverage of the reported 95% radius: how often the true floor point lies within
  the calibration's stated 95% error radius at those pixels;
- the time of detection + fit, and of the whole job (with cross-validation).

The renders without a grid (planks) must be refused. Run from the repository root:

    python benchmarks/bench_calibrate.py [--scenes 60] [--size 640x480]

Writes benchmarks/results/bench_calibrate.json.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from floorcal import CornerDetectionError, calibrate_image, cramer_rao_bound, detect_grid, fit_points
from floorcal.synthetic import render, scene_suite

RESULTS = Path(__file__).with_name("results") / "bench_calibrate.json"
SYMMETRIES = [np.array(m) for m in ([[1, 0], [0, 1]], [[0, -1], [1, 0]], [[-1, 0], [0, -1]], [[0, 1], [-1, 0]],
                                    [[1, 0], [0, -1]], [[0, 1], [1, 0]], [[-1, 0], [0, 1]], [[0, -1], [-1, 0]])]
# A detection is right when it lies within this distance (px) of the exact image of the
# lattice point its index names: far beyond the localization error of a right corner,
# far below the spacing of resolvable corners (as in bench_detect.py).
MATCH_PX = 3.0


def align(corners, truth):
    """Affine map (3x3) from the detector's floor frame to the render's lattice frame, and
    the exact pixel of the lattice point each detected corner's index names; None if any
    detection lies more than MATCH_PX from that pixel (a wrong index).

    The lattice symmetry and shift are voted by pairing each detection with the nearest
    listed true corner; the check is against the exact image of the named point, listed
    or not (a board's border corner is a lattice point too)."""
    pq, ij = corners.image_pq, corners.grid_ij
    near = np.argmin(np.linalg.norm(pq[:, None] - truth.corners_pq[None], axis=2), axis=1)
    truth_ij = truth.corners_ij[near]
    best = max(((np.count_nonzero((ij @ R.T + np.median(truth_ij - ij @ R.T, 0).round() == truth_ij).all(1)),
                 R, np.median(truth_ij - ij @ R.T, 0).round()) for R in SYMMETRIES), key=lambda t: t[0])
    _, R, shift = best
    exact = truth.floor_map.to_image((ij @ R.T + shift) * truth.spacing)
    if not (np.linalg.norm(pq - exact, axis=1) < MATCH_PX).all():
        return None, None
    A = np.eye(3)
    A[:2, :2], A[:2, 2] = R, shift * truth.spacing
    return A, exact


def test_pixels(truth, n=15):
    """Pixels over the lower 70% of the frame that see the floor plane, and the true
    floor points they see (the map is the plane's: a wall or a chair in front of the
    floor does not change it)."""
    height, width = truth.image.shape[:2]
    p, q = np.meshgrid(np.linspace(0, width - 1, n), np.linspace(0.3 * height, height - 1, n))
    pq = np.stack([p.ravel(), q.ravel()], axis=-1)
    xy = truth.floor_map.to_floor(pq)
    keep = np.isfinite(xy).all(axis=1)
    return pq[keep], xy[keep]


def run_scene(name, kwargs):
    truth = render(**kwargs)
    record = {"scene": name, "pattern": truth.pattern, "difficulty": truth.difficulty}
    start = time.perf_counter()
    try:
        corners = detect_grid(truth.image)
    except CornerDetectionError:
        record["refused"] = True
        return record
    record["refused"] = False
    floor_xy = corners.floor_xy(truth.spacing)
    fit_points(floor_xy, corners.image_pq, sigma_px=corners.covariance, loss="cauchy", estimate_scale=True)
    record["time_detect_fit_s"] = time.perf_counter() - start
    start = time.perf_counter()
    calibration = calibrate_image(truth.image, f"{truth.spacing}{truth.unit}")
    record["time_job_s"] = time.perf_counter() - start
    A, true_pq = align(corners, truth)
    if A is None:
        record["wrong_indices"] = True
        return record
    record["wrong_indices"] = False
    pq, xy_true = test_pixels(truth)
    ours = calibration.map.to_floor(pq) @ A[:2, :2].T + A[:2, 2]
    error = np.linalg.norm(ours - xy_true, axis=1)
    # The true corner noise of this render, and the bound it implies at the same pixels.
    noise = corners.image_pq - true_pq
    sigma = float(np.sqrt(np.mean(noise**2)))
    true_floor = floor_xy @ A[:2, :2].T + A[:2, 2]
    bound = cramer_rao_bound(truth.floor_map, true_floor, sigma_px=sigma)
    C = bound.floor_covariance(pq)
    radius = calibration.fit.uncertainty_field(calibration.frame, step=1.0)
    stated = radius.radius95[np.clip(np.round(pq[:, 1]).astype(int), 0, None),
                             np.clip(np.round(pq[:, 0]).astype(int), 0, None)]
    record.update({
        "corners": len(corners),
        "corner_rms_px": sigma,
        "floor_rms": float(np.sqrt(np.mean(error**2))),
        "bound_rms": float(np.sqrt(np.mean(C[:, 0, 0] + C[:, 1, 1]))),
        "covered": float(np.mean(error <= stated)),
        "pixels": int(len(pq)),
        "unit": truth.unit,
    })
    return record


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", type=int, default=60)
    parser.add_argument("--size", default="640x480")
    args = parser.parse_args(argv)
    size = tuple(int(v) for v in args.size.split("x"))
    rows = [run_scene(name, kwargs) for name, kwargs in scene_suite(args.scenes, seed=0, size=size)]
    grid = [r for r in rows if r["pattern"] != "planks"]
    done = [r for r in grid if not r["refused"] and not r.get("wrong_indices")]
    print(f"{'scene':<28} {'corners':>7} {'noise px':>8} {'floor rms':>9} {'bound':>8} {'ratio':>6} {'cover':>6} {'t fit s':>7}")
    for r in done:
        print(f"{r['scene']:<28} {r['corners']:>7} {r['corner_rms_px']:>8.3f} {r['floor_rms']:>9.4f} "
              f"{r['bound_rms']:>8.4f} {r['floor_rms'] / r['bound_rms']:>6.2f} {r['covered']:>6.2f} "
              f"{r['time_detect_fit_s']:>7.3f}")
    ratio = np.sqrt(np.mean([r["floor_rms"] ** 2 for r in done]) / np.mean([r["bound_rms"] ** 2 for r in done]))
    summary = {
        "grid_scenes": len(grid),
        "refused_grid_scenes": sum(r["refused"] for r in grid),
        "wrong_index_scenes": sum(bool(r.get("wrong_indices")) for r in grid),
        "planks_refused": sum(r["refused"] for r in rows if r["pattern"] == "planks"),
        "planks": sum(r["pattern"] == "planks" for r in rows),
        "rms_floor_over_bound": float(ratio),
        "median_ratio": float(np.median([r["floor_rms"] / r["bound_rms"] for r in done])),
        "coverage_95": float(np.mean([r["covered"] for r in done])),
        "median_time_detect_fit_s": float(np.median([r["time_detect_fit_s"] for r in done])),
        "median_time_job_s": float(np.median([r["time_job_s"] for r in done])),
    }
    print(json.dumps(summary, indent=2))
    RESULTS.parent.mkdir(exist_ok=True)
    RESULTS.write_text(json.dumps({"description": __doc__, "size": size, "summary": summary, "rows": rows},
                                  indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
