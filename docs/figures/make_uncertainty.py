"""Draw the figures of docs/uncertainty.md and save the numbers it quotes.

Run from the repository root: python docs/figures/make_uncertainty.py
Writes PNGs and numbers.json into docs/figures/uncertainty/. The coverage figure reads
benchmarks/results/bench_posterior_coverage.json (python benchmarks/bench_posterior_coverage.py).
"""

import json
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from floorcal import fit_map, gaussian_radius, sample_posterior
from floorcal.compare import compare_worked_example, horizon_scene
from floorcal.plotting import (
    plot_comparison,
    plot_corner,
    plot_coverage,
    plot_interval_tails,
    plot_posterior_field,
)

OUT = Path(__file__).with_name("uncertainty")
COVERAGE = Path(__file__).parents[2] / "benchmarks" / "results" / "bench_posterior_coverage.json"
DPI = 80
numbers = {}


def save(figure, name, dpi=DPI):
    figure.savefig(OUT / f"{name}.png", dpi=dpi)
    plt.close(figure)
    print(f"wrote {OUT / name}.png")


def rounded(value, digits=4):
    if isinstance(value, dict):
        return {k: rounded(v, digits) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [rounded(v, digits) for v in value]
    if isinstance(value, float):
        return float(f"{value:.{digits}g}")
    return value


OUT.mkdir(exist_ok=True)

# 1. The worked example, three ways.
comparison = compare_worked_example(step=2.0, seed=0)
save(plot_comparison(comparison), "compare")
save(plot_corner(comparison.posterior), "posterior_corner", dpi=60)
save(plot_posterior_field(comparison.posterior_field, comparison.fit), "posterior_field")
ratio = comparison.mcmc / comparison.linearized
numbers["worked_example"] = {
    "description": comparison.description,
    "summaries": comparison.summaries(),
    "mcmc_over_linearized": {"min": float(np.nanmin(ratio)), "median": float(np.nanmedian(ratio)),
                             "max": float(np.nanmax(ratio))},
    "ellipse_over_circle": float(np.nanmax(comparison.fit.uncertainty_field(comparison.frame, 2.0).radius95
                                           / comparison.linearized)),
    "posterior": {k: comparison.posterior.summary()[k] for k in
                  ("n_steps", "burn_in", "thin", "n_samples", "acceptance_fraction", "autocorr_time", "converged")},
    "parameters": comparison.posterior.summary()["parameters"],
    "tail_ratio_x": {"min": float(np.nanmin(comparison.posterior_field.dx_plus / comparison.posterior_field.dx_minus)),
                     "max": float(np.nanmax(comparison.posterior_field.dx_plus / comparison.posterior_field.dx_minus))},
}

# 2. Near the horizon: a robot camera whose horizon crosses the frame.
scene = horizon_scene()
fit = fit_map(scene.correspondences)
post = sample_posterior(fit, seed=0)
distances = np.array([200.0, 400.0, 800.0, 1500.0, 2500.0, 4000.0, 6000.0])
pixels = scene.truth.to_image(np.column_stack([distances, np.zeros_like(distances)]))
interval = post.floor_interval(pixels)
C = fit.floor_covariance(pixels)
half = 1.959963984540054 * np.sqrt(C[:, 0, 0])
figure = plot_interval_tails(distances, interval["x"], half, interval["x_low"], interval["x_high"],
                             title=f"near the horizon: {scene.correspondences.n} floor points out to 2.1 m;\n"
                             "pixels of the centre column, q = 235 px up to 3 px below the horizon")
save(figure, "horizon_tails")
numbers["near_horizon"] = {
    "description": scene.description,
    "pixels_q": pixels[:, 1].tolist(),
    "distance": distances.tolist(),
    "estimate_x": interval["x"].tolist(),
    "mcmc_x_low": interval["x_low"].tolist(),
    "mcmc_x_high": [v if np.isfinite(v) else None for v in interval["x_high"]],
    "mcmc_near_reach": (interval["x"] - interval["x_low"]).tolist(),
    "mcmc_far_reach": [v if np.isfinite(v) else None for v in interval["x_high"] - interval["x"]],
    "beyond_horizon": interval["beyond_horizon"].tolist(),
    "linearized_halfwidth_x": half.tolist(),
    "mcmc_radius": [v if np.isfinite(v) else None for v in interval["radius"]],
    "linearized_radius": gaussian_radius(C).tolist(),
    "posterior": {k: post.summary()[k] for k in ("n_steps", "acceptance_fraction", "converged")},
}

# 3. Coverage, from the benchmark.
if COVERAGE.exists():
    document = json.loads(COVERAGE.read_text())
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for ax, (name, kind) in zip(axes, (("worked example", "circle"), ("near horizon", "x"))):
        s = document["scenes"][name]
        rows = [(label, row[f"linearized_{kind}"], row[f"mcmc_{kind}"], s["trials"])
                for label, row in s["pixels"].items()]
        plot_coverage(rows, ax=ax, title=f"{name}: {s['trials']} trials, "
                      + ("95% circle" if kind == "circle" else "95% interval of x"))
    fig.tight_layout()
    save(fig, "coverage")
    numbers["coverage"] = {name: {k: s[k] for k in ("overall", "near_horizon") if k in s}
                           for name, s in document["scenes"].items()}

(OUT / "numbers.json").write_text(json.dumps(rounded(numbers), indent=1) + "\n")
print(f"wrote {OUT / 'numbers.json'}")
