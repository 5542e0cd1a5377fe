"""Speed of floorcal.sample_posterior: 100 correspondences, 32 walkers, 5000 steps.

The scene: a seeded floor camera (100 cm high, pitched 40 degrees, 640 x 480 px) and 100
floor points spread over its view, with 0.5 px pixel noise (and 1 cm floor noise for the
floor and errors-in-variables models). Measured, in one process:

1. The log-probability of one batch of 32 parameter vectors (what emcee calls 10 000
   times in a run: twice per step, 16 walkers each, with its red-blue moves): floorcal's
   vectorized kernel against the fit's batched ``FitResult.log_likelihood`` and against
   the hand-made way, one walker at a time in a Python loop (emcee's default,
   ``vectorize=False``) over the same numpy kernel.
2. Whole runs of sample_posterior(n_steps=5000, n_walkers=32): wall time, the
   integrated autocorrelation time, the effective samples (walkers x steps after burn-in
   / tau) and effective samples per second, with emcee's stretch move and with the
   default differential-evolution move.

The machine is shared with other work: every timing is the median over repeats, and the
CPU time of the process is given beside the wall time.

Run from the repository root: python benchmarks/bench_posterior.py [--repeats 5]
Writes benchmarks/results/bench_posterior.json.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

import emcee  # noqa: E402
import numpy as np  # noqa: E402

from floorcal import ChainTooShortWarning, fit_points, sample_posterior  # noqa: E402
from floorcal.posterior import _LogPosterior  # noqa: E402
from floorcal.synthetic import Camera  # noqa: E402

RESULTS = Path(__file__).with_name("results") / "bench_posterior.json"
CAMERA = Camera(height=100.0, pitch_deg=40.0, focal_px=500.0, size=(640, 480))
MODELS = {"pixel": dict(sigma_px=0.5), "floor": dict(sigma_floor=1.0),
          "both": dict(sigma_px=0.5, sigma_floor=1.0)}


def scene(n: int = 100, rng=1):
    rng = np.random.default_rng(rng)
    H = CAMERA.floor_map()
    xy = np.column_stack([rng.uniform(100, 400, 40 * n), rng.uniform(-150, 150, 40 * n)])
    pq = H.to_image(xy)
    inside = (pq[:, 0] > 0) & (pq[:, 0] < 640) & (pq[:, 1] > 0) & (pq[:, 1] < 480)
    xy, pq = xy[inside][:n], pq[inside][:n]
    return xy + rng.normal(0, 1.0, xy.shape), pq + rng.normal(0, 0.5, pq.shape), xy


def per_call(function, number: int, repeats: int) -> float:
    """Median seconds per call over `repeats` rounds of `number` calls."""
    times = []
    for _ in range(repeats):
        began = time.perf_counter()
        for _ in range(number):
            function()
        times.append((time.perf_counter() - began) / number)
    return float(np.median(times))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", default=str(RESULTS))
    args = parser.parse_args(argv)
    measured_xy, measured_pq, true_xy = scene()
    document = {"n_points": len(measured_xy), "n_walkers": 32, "n_steps": 5000, "repeats": args.repeats,
                "log_prob_batch_us": {}, "runs": {}}

    print("log-probability of a batch of 32 parameter vectors, 100 points (median us per batch)")
    print(f"  {'model':<7} {'floorcal':>9} {'fit.log_likelihood':>19} {'per-walker loop':>16} {'ratios':>14}")
    for model, noise in MODELS.items():
        xy = measured_xy if "sigma_floor" in noise else true_xy
        fit = fit_points(xy, measured_pq, **noise)
        logpost = _LogPosterior(fit)
        u = np.random.default_rng(0).normal(size=(32, 8))
        theta = logpost.to_paper(logpost.from_whitened(u))
        ours = per_call(lambda: logpost(u), 300, 7)
        theirs = per_call(lambda: fit.log_likelihood(theta), 30, 7)
        loop = per_call(lambda: [logpost(row[None]) for row in u], 30, 7)
        document["log_prob_batch_us"][model] = {"floorcal": 1e6 * ours, "fit.log_likelihood": 1e6 * theirs,
                                                "per_walker_loop": 1e6 * loop}
        print(f"  {model:<7} {1e6 * ours:>9.0f} {1e6 * theirs:>19.0f} {1e6 * loop:>16.0f} "
              f"{theirs / ours:>6.1f}x {loop / ours:>6.1f}x")

    print("\nsample_posterior, 32 walkers x 5000 steps, 100 points (median over repeats)")
    print(f"  {'model':<7} {'move':<8} {'wall s':>7} {'cpu s':>6} {'tau max':>8} {'accept':>7} "
          f"{'ESS min':>8} {'ESS/s':>7}")
    for model, noise in MODELS.items():
        xy = measured_xy if "sigma_floor" in noise else true_xy
        fit = fit_points(xy, measured_pq, **noise)
        for move_name, moves in (("DE", None), ("stretch", emcee.moves.StretchMove())):
            rows = []
            for repeat in range(args.repeats):
                cpu = time.process_time()
                with warnings.catch_warnings():  # a short chain is recorded, not printed
                    warnings.simplefilter("ignore", ChainTooShortWarning)
                    post = sample_posterior(fit, n_walkers=32, n_steps=5000, seed=repeat, moves=moves)
                cpu = time.process_time() - cpu
                ess = float(post.effective_samples.min())
                rows.append({"wall_s": post.elapsed_s, "cpu_s": cpu, "tau_max": float(post.autocorr_time.max()),
                             "acceptance": float(np.mean(post.acceptance_fraction)), "ess_min": ess,
                             "ess_per_s": ess / post.elapsed_s, "converged": post.converged})
            median = {k: float(np.median([r[k] for r in rows])) for k in rows[0] if k != "converged"}
            median["all_converged"] = all(r["converged"] for r in rows)
            document["runs"][f"{model}, {move_name}"] = {"median": median, "repeats": rows}
            print(f"  {model:<7} {move_name:<8} {median['wall_s']:>7.2f} {median['cpu_s']:>6.2f} "
                  f"{median['tau_max']:>8.1f} {median['acceptance']:>7.3f} {median['ess_min']:>8.0f} "
                  f"{median['ess_per_s']:>7.0f}{'' if median['all_converged'] else '  (chain < 50 tau)'}")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(document, indent=1) + "\n")
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
