"""Speed of floorcal.fit_points beside cv2.findHomography and scikit-image, same process.

For each N, one seeded random floor camera and a floor grid of about N corners with
0.5 px pixel noise and 0.5 cm floor noise. Each round calls every method BLOCK times in a
row on the same data, method after method, so that a busy machine slows all of them
alike (rounds interleave the methods; calls within a block keep a method's data in the
caches, which one call of scikit-image's large SVD would otherwise flush for the next
method); the table gives the median time per call over all rounds, and the ratio of
floorcal's median to cv2.findHomography method 0's (the JSON also has the median of the
per-round ratios). The
machine is shared with other work: timings are noisy, medians are reported for that
reason. floorcal's time includes validation, the covariance and the result object; the
first call of a new N builds its casadi function (not timed: a warm-up call precedes).

Run from the repository root: python benchmarks/bench_fit_speed.py [--repeats 400]
Writes benchmarks/results/bench_fit_speed.json.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # see bench_fit_accuracy.py

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402
from skimage.transform import ProjectiveTransform  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from bench_fit_accuracy import grid_of_about, random_camera, save_json  # noqa: E402

from floorcal import fit_points  # noqa: E402

RESULTS = Path(__file__).with_name("results") / "bench_fit_speed.json"
SIZES = (4, 9, 16, 25, 50, 100, 200, 500)
BLOCK = 10


def methods(sigma_px, sigma_floor):
    return {
        "cv2 method 0": lambda xy, pq: cv2.findHomography(xy, pq, 0),
        "cv2 RANSAC": lambda xy, pq: cv2.findHomography(xy, pq, cv2.RANSAC, 3.0),
        "skimage": lambda xy, pq: ProjectiveTransform.from_estimate(xy, pq),
        "floorcal (no noise stated)": lambda xy, pq: fit_points(xy, pq),
        "floorcal sigma_px": lambda xy, pq: fit_points(xy, pq, sigma_px=sigma_px),
        "floorcal sigma_floor": lambda xy, pq: fit_points(xy, pq, sigma_floor=sigma_floor),
        "floorcal both": lambda xy, pq: fit_points(xy, pq, sigma_px=sigma_px, sigma_floor=sigma_floor),
        "floorcal both, cauchy": lambda xy, pq: fit_points(xy, pq, sigma_px=sigma_px, sigma_floor=sigma_floor,
                                                           loss="cauchy"),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=400)
    parser.add_argument("--out", default=str(RESULTS))
    args = parser.parse_args(argv)
    rng = np.random.default_rng(2007)
    H, frame = random_camera(rng)
    rows = []
    names = list(methods(0.5, 0.5))
    print(f"median time per call, microseconds ({args.repeats} calls per method, in rounds of "
          f"{BLOCK}); ratio = method / cv2 method 0")
    print(f"{'N':>4} " + " ".join(f"{name[:22]:>22}" for name in names))
    for count in SIZES:
        xy_true = grid_of_about(H, frame, count, rng)
        pq = H.to_image(xy_true) + rng.normal(0, 0.5, xy_true.shape)
        xy = xy_true + rng.normal(0, 0.5, xy_true.shape)
        calls = methods(0.5, 0.5)
        for call in calls.values():
            call(xy, pq)  # warm-up: builds the casadi function for this N
        rounds = max(args.repeats // BLOCK, 1)
        times = {name: np.empty((rounds, BLOCK)) for name in calls}
        for k in range(rounds):
            for name, call in calls.items():
                for j in range(BLOCK):
                    start = time.perf_counter()
                    call(xy, pq)
                    times[name][k, j] = time.perf_counter() - start
        times = {name: np.median(t, axis=1) for name, t in times.items()}  # per round
        base = times["cv2 method 0"]
        row = {"n": len(xy), "times_us": {}, "ratio_to_cv2_method0": {}, "median_of_ratios": {}}
        for name, t in times.items():
            row["times_us"][name] = float(np.median(t) * 1e6)
            row["ratio_to_cv2_method0"][name] = float(np.median(t) / np.median(base))
            row["median_of_ratios"][name] = float(np.median(t / base))
        rows.append(row)
        print(f"{len(xy):4d} " + " ".join(
            f"{row['times_us'][name]:9.0f} ({row['ratio_to_cv2_method0'][name]:5.2f}x)  " for name in names), flush=True)
    document = {"description": __doc__.split("\n\n")[1].replace("\n", " "), "frame": list(frame),
                "opencv": cv2.__version__, "repeats": args.repeats, "rows": rows}
    save_json(args.out, document)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
