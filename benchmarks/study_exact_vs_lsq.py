"""Exact four-corner calibration versus least squares over floor grids: how well is the
floor point seen at a pixel known?

(a) The paper's calibration: the floor points seen at the frame's four corners, measured
    with 1 cm errors. Worst case over the 256 sign vectors (floorcal.error_field, exact)
    and the statistical field for independent Gaussian errors of the same size (1 cm per
    coordinate; first-order covariance = floorcal.cramer_rao_bound with those 4 points).
(b) Least squares (floorcal.fit_points, both noises) over floor grids with 1 cm floor
    noise and 0.3 px pixel noise: square patches of k x k corners centred on the floor
    point at the frame centre (growing extent), and the whole grid the frame sees, for
    30, 15 and 7.5 cm spacing. The statistical field is the fit's covariance, which is
    the Cramer-Rao bound (the fit reaches it: benchmarks/bench_fit_accuracy.py).

The measure at each pixel is the error bound of the worse floor coordinate, as in the
paper's MaxErX and MaxErY: the worst case max(MaxErX, MaxErY) for (a), and the 95% bound
1.96 * max(std_x, std_y) for the statistical fields. Summaries: max and median over the lower 80% of the frame and the
value at the frame centre (floorcal.fields.summarize). A Monte Carlo check simulates
every calibration of the worked example (noisy vertices through floorcal.exact_map, noisy
grids through floorcal.fit_points) and measures the 95th percentiles of |dx| and |dy|: the worse
coordinate's 95% bound at the frame centre and at 63 test pixels in the lower 80% (the
largest of them), to set beside the predicted values. Random realistic floor cameras
(640 x 480, floorcal.synthetic.Camera.random, whole frame on the floor) repeat the
comparison; the table gives medians over the cameras.

Run from the repository root: python benchmarks/study_exact_vs_lsq.py [--quick]
Writes benchmarks/results/study_exact_vs_lsq.json; docs/figures/make_study.py draws the
figures of docs/study_exact_vs_lsq.md from the same functions.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # see bench_fit_accuracy.py

import argparse  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from bench_fit_accuracy import random_camera, save_json, test_pixels  # noqa: E402

from floorcal import (  # noqa: E402
    DegenerateGeometryError,
    cramer_rao_bound,
    error_field,
    exact_map,
    fit_points,
    worked_example,
)
from floorcal.fields import summarize  # noqa: E402

RESULTS = Path(__file__).with_name("results") / "study_exact_vs_lsq.json"
DELTA = 1.0  # vertex error of the exact calibration, and floor noise of the grids, cm
SIGMA_PX = 0.3  # pixel noise of the grid corners, px
Z95 = 1.959964  # two-sided 95% quantile of one Gaussian coordinate
SPACINGS = (30.0, 15.0, 7.5)


def frame_corners(frame) -> np.ndarray:
    """Pixels of the frame's corners in the paper's vertex order 0..3."""
    P, Q = frame
    return np.array([[P, Q], [0, Q], [P, 0], [0, 0]], float)


def visible(H, frame, xy: np.ndarray) -> np.ndarray:
    """Which floor points the frame sees."""
    P, Q = frame
    pq = H.to_image(xy)
    with np.errstate(invalid="ignore"):
        return (pq[:, 0] >= 0) & (pq[:, 0] <= P) & (pq[:, 1] >= 0) & (pq[:, 1] <= Q)


def whole_grid(H, frame, spacing: float) -> np.ndarray:
    """Every corner of the floor grid (lines at multiples of `spacing`) the frame sees."""
    quad = H.to_floor(frame_corners(frame))
    lo, hi = quad.min(axis=0), quad.max(axis=0)
    xs = np.arange(math.floor(lo[0] / spacing), math.ceil(hi[0] / spacing) + 1) * spacing
    ys = np.arange(math.floor(lo[1] / spacing), math.ceil(hi[1] / spacing) + 1) * spacing
    xy = np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2)
    return xy[visible(H, frame, xy)]


def patch(H, frame, spacing: float, k: int) -> np.ndarray | None:
    """k x k corners of a grid of `spacing`, centred on the floor point at the frame
    centre; None unless the frame sees all of them."""
    centre = H.to_floor([frame[0] / 2, frame[1] / 2])
    steps = (np.arange(k) - (k - 1) / 2) * spacing
    xy = np.stack(np.meshgrid(centre[0] + steps, centre[1] + steps), -1).reshape(-1, 2)
    return xy if visible(H, frame, xy).all() else None


def worse_coordinate_95(bound, grid) -> np.ndarray:
    """1.96 * max(std_x, std_y) of a CramerRaoBound (or FitResult) over a pixel grid."""
    C = bound.floor_covariance(grid)
    return Z95 * np.sqrt(np.maximum(C[..., 0, 0], C[..., 1, 1]))


def exact_fields(H, frame, step: float):
    """(worst-case field, statistical field) of the four-corner calibration, and the grid."""
    quad = H.to_floor(frame_corners(frame))
    worst = error_field(quad, frame, delta=DELTA, method="exact", step=step)
    values_worst = np.maximum(worst.max_dx, worst.max_dy)
    statistical = worse_coordinate_95(cramer_rao_bound(H, quad, sigma_floor=DELTA), worst.grid)
    return values_worst, statistical, worst.grid, quad


def grid_field(H, frame, xy, grid) -> np.ndarray:
    return worse_coordinate_95(cramer_rao_bound(H, xy, sigma_px=SIGMA_PX, sigma_floor=DELTA), grid)


def configurations(H, frame):
    """(name, spacing, kind, floor points) of the least-squares calibrations."""
    for spacing in SPACINGS:
        for k in range(2, 40):
            xy = patch(H, frame, spacing, k)
            if xy is None:
                break
            yield f"{k}x{k} patch, {spacing:g} cm", spacing, f"patch {k}x{k}", xy
        xy = whole_grid(H, frame, spacing)
        if len(xy) >= 4:
            yield f"whole grid, {spacing:g} cm", spacing, "whole grid", xy


def summary(values, grid, frame) -> dict:
    s = summarize(values, grid, frame)
    return {key: s[key] for key in ("max_error", "median_error", "center_error")}


# -- Monte Carlo check ------------------------------------------------------------------


def monte_carlo(H, frame, xy, trials: int, rng, exact: bool) -> dict:
    """Measured 95% bounds of the floor error (the 95th percentile of |dx| and of |dy|, the
    larger of the two): at the frame centre, and the largest over the test pixels of the
    lower 80% of the frame."""
    pixels = np.vstack([[frame[0] / 2, frame[1] / 2], test_pixels(frame)])
    truth = H.to_floor(pixels)
    pq = H.to_image(xy)
    errors = np.empty((trials, len(pixels), 2))
    for t in range(trials):
        noisy_xy = xy + rng.normal(0, DELTA, xy.shape)
        if exact:
            fitted = exact_map(noisy_xy, frame=frame)
        else:
            fitted = fit_points(noisy_xy, pq + rng.normal(0, SIGMA_PX, pq.shape),
                                sigma_px=SIGMA_PX, sigma_floor=DELTA).map
        e = np.abs(fitted.to_floor(pixels) - truth)
        errors[t] = np.where(np.isfinite(e), e, np.inf)  # a pixel beyond the fitted horizon
    # The 95% bound of each coordinate's error, the worse of the two (no interpolation
    # between order statistics, which may be infinite).
    p95 = np.percentile(errors, 95, axis=0, method="inverted_cdf").max(axis=1)
    # Infinite (null in the JSON) when in over 5% of the trials the fitted horizon came
    # below a test pixel.
    return {"center": float(p95[0]), "max_test_pixels": float(p95[1:].max()), "trials": trials}


def predicted_at_test_pixels(bound, frame) -> dict:
    pixels = np.vstack([[frame[0] / 2, frame[1] / 2], test_pixels(frame)])
    values = worse_coordinate_95(bound, pixels)
    return {"center": float(values[0]), "max_test_pixels": float(values[1:].max())}


# -- the study ----------------------------------------------------------------------------


def worked_example_study(trials: int, rng) -> dict:
    example = worked_example()
    frame = tuple(float(v) for v in example.frame)
    H = exact_map(example.quad, frame=frame)
    values_worst, statistical, grid, quad = exact_fields(H, frame, step=1.0)
    rows = [
        {"name": "4 frame corners, worst case (paper)", "n": 4, "kind": "exact worst case",
         **summary(values_worst, grid, frame)},
        {"name": "4 frame corners, statistical", "n": 4, "kind": "exact statistical",
         **summary(statistical, grid, frame),
         "predicted": predicted_at_test_pixels(cramer_rao_bound(H, quad, sigma_floor=DELTA), frame),
         "monte_carlo": monte_carlo(H, frame, quad, trials, rng, exact=True)},
    ]
    for row in rows:
        print_row(row)
    for name, spacing, kind, xy in configurations(H, frame):
        bound = cramer_rao_bound(H, xy, sigma_px=SIGMA_PX, sigma_floor=DELTA)
        extent = xy.max(axis=0) - xy.min(axis=0)
        row = {"name": name, "n": len(xy), "kind": kind, "spacing": spacing,
               "extent_cm": extent.tolist(),
               **summary(worse_coordinate_95(bound, grid), grid, frame),
               "predicted": predicted_at_test_pixels(bound, frame)}
        if kind in ("whole grid", "patch 3x3", "patch 5x5"):
            row["monte_carlo"] = monte_carlo(H, frame, xy, trials, rng, exact=False)
        rows.append(row)
        print_row(row)
    return {"frame": list(frame), "quad": quad.tolist(), "rows": rows}


def print_row(row) -> None:
    check = ""
    if "monte_carlo" in row:
        mc, pr = row["monte_carlo"], row["predicted"]
        check = (f"  measured/predicted: centre {mc['center']:.3f}/{pr['center']:.3f}, "
                 f"test pixels {mc['max_test_pixels']:.3f}/{pr['max_test_pixels']:.3f}")
    print(f"  {row['name']:<36} N={row['n']:4d} max {row['max_error']:8.3f} median "
          f"{row['median_error']:7.3f} centre {row['center_error']:6.3f}{check}", flush=True)


RANDOM_CONFIGS = ("whole grid, 30 cm", "whole grid, 15 cm", "3x3 patch, 15 cm", "3x3 patch, 30 cm",
                  "5x5 patch, 15 cm")


def random_camera_study(cameras: int, rng, step: float = 4.0) -> dict:
    results = {name: [] for name in ("exact worst case", "exact statistical", *RANDOM_CONFIGS)}
    counts = {name: [] for name in RANDOM_CONFIGS}
    beats = {name: 0 for name in RANDOM_CONFIGS}
    for _ in range(cameras):
        H, frame = random_camera(rng)
        values_worst, statistical, grid, quad = exact_fields(H, frame, step)
        results["exact worst case"].append(summary(values_worst, grid, frame))
        exact = summary(statistical, grid, frame)
        results["exact statistical"].append(exact)
        configs = {name: xy for name, _, _, xy in configurations(H, frame)}
        for name in RANDOM_CONFIGS:
            xy = configs.get(name)
            if xy is None or len(xy) < 4:
                continue
            try:
                s = summary(grid_field(H, frame, xy, grid), grid, frame)
            except DegenerateGeometryError:  # e.g. four corners, three on one grid line
                continue
            results[name].append(s)
            counts[name].append(len(xy))
            beats[name] += s["max_error"] < exact["max_error"]
    table = {}
    for name, entries in results.items():
        if not entries:
            continue
        table[name] = {key: float(np.median([e[key] for e in entries]))
                       for key in ("max_error", "median_error", "center_error")}
        table[name]["cameras"] = len(entries)
        if name in counts:
            table[name]["n_median"] = float(np.median(counts[name]))
            table[name]["beats_exact_statistical_max"] = beats[name] / len(entries)
    return {"cameras": cameras, "frame": [640, 480], "step_px": step, "table": table}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer trials and cameras")
    parser.add_argument("--out", default=str(RESULTS))
    args = parser.parse_args(argv)
    rng = np.random.default_rng(39)
    started = time.perf_counter()
    print("worked example (176 x 144 px): floor error of the worse coordinate, cm "
          "(worst case, or 95% bound), lower 80% of the frame")
    example = worked_example_study(200 if args.quick else 1000, rng)
    print("random floor cameras (640 x 480), medians over cameras")
    cameras = random_camera_study(10 if args.quick else 60, rng)
    for name, entry in cameras["table"].items():
        extra = (f" N~{entry['n_median']:.0f}, beats the exact calibration's max on "
                 f"{100 * entry['beats_exact_statistical_max']:.0f}% of cameras" if "n_median" in entry else "")
        print(f"  {name:<22} max {entry['max_error']:8.3f} median {entry['median_error']:7.3f} "
              f"centre {entry['center_error']:7.3f} ({entry['cameras']} cameras){extra}")
    document = {
        "description": " ".join(__doc__.split("\n\n")[1:4]).replace("\n", " "),
        "delta_cm": DELTA, "sigma_px": SIGMA_PX, "unit": "cm",
        "worked_example": example, "random_cameras": cameras,
        "seconds": time.perf_counter() - started,
    }
    save_json(args.out, document)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
