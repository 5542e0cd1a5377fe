"""Do the 95% intervals contain the truth 95% of the time? Linearized against MCMC.

Two seeded synthetic scenes (floorcal.compare), each re-measured with fresh noise in
every trial, fitted by least squares (errors in variables: 1 cm floor noise, 0.5 px
pixel noise), and sampled with floorcal.sample_posterior (adaptive length, 32 walkers):

- "worked example": the paper's 176 x 144 px camera, 13 floor points on a 30 cm grid;
  pixels at the frame's centre, bottom corners and edges.
- "near horizon": a robot camera whose horizon crosses the 640 x 480 frame at q = 154 px,
  44 floor points out to 2.1 m; pixels in the centre column seeing the floor at 2, 8, 15,
  25, 40 and 60 m, and one to the side at 25 m. Those at 15 m and beyond are "near the
  horizon" (3 to 11 rows below it; the floor error is 7 to 30% of the distance).

For each pixel: whether the true floor point lies in the 95% interval of x, of y, and in
the 95% circle around the estimate; linearized (x_hat +- 1.96 sigma, the Gaussian's 95%
circle, floorcal.gaussian_radius) and MCMC (equal-tailed posterior quantiles, the
posterior's 95% circle). With T trials a coverage of 95% has a binomial standard error
of sqrt(0.95 * 0.05 / T): 1.5% for T = 200 per pixel, less for pooled pixels (which are
correlated within a trial, so the pooled error is between the two).

Run from the repository root: python benchmarks/bench_posterior_coverage.py [--trials 200]
Writes benchmarks/results/bench_posterior_coverage.json. Uses two worker processes.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from concurrent.futures import ProcessPoolExecutor  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from floorcal import ChainTooShortWarning, fit_map, gaussian_radius, sample_posterior  # noqa: E402
from floorcal.compare import HORIZON_CAMERA, horizon_scene, worked_example_scene  # noqa: E402

RESULTS = Path(__file__).with_name("results") / "bench_posterior_coverage.json"
Z95 = 1.959963984540054


def pixels_of(name: str) -> tuple[np.ndarray, list[str], np.ndarray]:
    """Test pixels of a scene, their labels, and which are near the horizon."""
    if name == "worked example":
        pixels = np.array([[88.0, 72.0], [0.0, 144.0], [176.0, 144.0], [88.0, 144.0], [88.0, 0.0], [176.0, 0.0]])
        labels = ["centre", "bottom-left", "bottom-right", "bottom", "top", "top-right"]
        return pixels, labels, np.zeros(len(pixels), bool)
    truth = HORIZON_CAMERA.floor_map()
    floor = np.array([[200.0, 0.0], [800.0, 0.0], [1500.0, 0.0], [2500.0, 0.0], [4000.0, 0.0], [6000.0, 0.0],
                      [2500.0, 500.0]])
    labels = ["x 2 m", "x 8 m", "x 15 m", "x 25 m", "x 40 m", "x 60 m", "x 25 m, y 5 m"]
    return truth.to_image(floor), labels, floor[:, 0] >= 1500.0


SCENES = {"worked example": worked_example_scene, "near horizon": horizon_scene}


def trial(name: str, index: int) -> dict:
    scene = SCENES[name](rng=10_000 + index)
    pixels, _, _ = pixels_of(name)
    true_xy = scene.truth.to_floor(pixels)
    fit = fit_map(scene.correspondences)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ChainTooShortWarning)
        post = sample_posterior(fit, seed=index)
    # Linearized: Gaussian intervals around the estimate.
    C = fit.floor_covariance(pixels)
    estimate = fit.map.to_floor(pixels)
    sx, sy = np.sqrt(C[:, 0, 0]), np.sqrt(C[:, 1, 1])
    error = true_xy - estimate
    lin = {"x": np.abs(error[:, 0]) <= Z95 * sx, "y": np.abs(error[:, 1]) <= Z95 * sy,
           "circle": np.hypot(*error.T) <= gaussian_radius(C)}
    iv = post.floor_interval(pixels)
    mc = {"x": (iv["x_low"] <= true_xy[:, 0]) & (true_xy[:, 0] <= iv["x_high"]),
          "y": (iv["y_low"] <= true_xy[:, 1]) & (true_xy[:, 1] <= iv["y_high"]),
          "circle": np.hypot(*error.T) <= iv["radius"]}
    far = iv["x_high"] - estimate[:, 0]
    near = estimate[:, 0] - iv["x_low"]
    return {"linearized": {k: v.tolist() for k, v in lin.items()},
            "mcmc": {k: v.tolist() for k, v in mc.items()},
            "tail_ratio": (far / near).tolist(), "beyond_horizon": iv["beyond_horizon"].tolist(),
            "relative_std_x": (sx / np.abs(true_xy[:, 0])).tolist(),
            "n_steps": post.n_steps, "tau_max": float(post.autocorr_time.max()),
            "acceptance": float(np.mean(post.acceptance_fraction)), "short_chain": bool(caught),
            "elapsed_s": post.elapsed_s}


def _share(values) -> float:
    return float(np.mean(np.asarray(values, dtype=float)))


def summarize(name: str, results: list[dict]) -> dict:
    pixels, labels, near = pixels_of(name)
    out = {"pixels": {}, "trials": len(results)}
    for method in ("linearized", "mcmc"):
        for kind in ("x", "y", "circle"):
            table = np.array([r[method][kind] for r in results], dtype=float)  # (T, pixels)
            for j, label in enumerate(labels):
                out["pixels"].setdefault(label, {"pixel": pixels[j].tolist(), "near_horizon": bool(near[j])})
                out["pixels"][label][f"{method}_{kind}"] = float(table[:, j].mean())
            out.setdefault("overall", {})[f"{method}_{kind}"] = float(table.mean())
            if near.any():
                out.setdefault("near_horizon", {})[f"{method}_{kind}"] = float(table[:, near].mean())
                out.setdefault("away_from_horizon", {})[f"{method}_{kind}"] = float(table[:, ~near].mean())
    tails = np.array([r["tail_ratio"] for r in results])
    rel = np.array([r["relative_std_x"] for r in results])
    for j, label in enumerate(labels):
        out["pixels"][label]["median_tail_ratio_x"] = float(np.median(tails[:, j]))
        out["pixels"][label]["median_relative_std_x"] = float(np.median(rel[:, j]))
    out["median_steps"] = float(np.median([r["n_steps"] for r in results]))
    out["median_tau_max"] = float(np.median([r["tau_max"] for r in results]))
    out["median_acceptance"] = float(np.median([r["acceptance"] for r in results]))
    out["short_chains"] = int(sum(r["short_chain"] for r in results))
    out["median_sampling_s"] = float(np.median([r["elapsed_s"] for r in results]))
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--trials", type=int, default=200)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", default=str(RESULTS))
    args = parser.parse_args(argv)
    began = time.perf_counter()
    document = {"trials": args.trials, "scenes": {}, "notes": __doc__}
    with ProcessPoolExecutor(args.workers) as pool:
        for name in SCENES:
            results = list(pool.map(trial, [name] * args.trials, range(args.trials), chunksize=4))
            document["scenes"][name] = summary = summarize(name, results)
            document["scenes"][name]["description"] = SCENES[name](rng=10_000).description
            se = np.sqrt(0.95 * 0.05 / args.trials)
            print(f"\n{name}: {args.trials} trials (binomial standard error per pixel {100 * se:.1f}%), "
                  f"median {summary['median_steps']:.0f} steps, tau {summary['median_tau_max']:.0f}, "
                  f"{summary['short_chains']} short chains")
            print(f"  {'pixel':<16} {'lin x':>7} {'mcmc x':>7} {'lin y':>7} {'mcmc y':>7} {'lin o':>7} "
                  f"{'mcmc o':>7} {'tail':>6} {'rel sd':>7}")
            rows = list(summary["pixels"].items()) + [("overall", summary["overall"])]
            if "near_horizon" in summary:
                rows += [("near horizon", summary["near_horizon"]), ("away", summary["away_from_horizon"])]
            for label, row in rows:
                cells = " ".join(f"{100 * row[f'{m}_{k}']:>6.1f}%" for k in ("x", "y", "circle")
                                 for m in ("linearized", "mcmc"))
                extra = (f" {row['median_tail_ratio_x']:>6.2f} {100 * row['median_relative_std_x']:>6.1f}%"
                         if "median_tail_ratio_x" in row else "")
                print(f"  {label:<16} {cells}{extra}")
    document["elapsed_s"] = time.perf_counter() - began
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(document, indent=1) + "\n")
    print(f"\nwrote {args.out} ({document['elapsed_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
