"""End to end: floorcal fit on seeded renders, against their ground truth.

For each render of floorcal.synthetic.scene_suite with a grid, calibrate_image (detection,
robust fit, cross-validation) is run on the image alone and compared with the truth:

- the floor error of the fitted map: the distance between the floor point it sees and
  the true one, at 15 x 15 pixels over the lower 70% of the frame (those that see the
  floor plane), in floor units;
- the Cramer-Rao bound for the same corners with the true corner noise: each render with
  sensor noise is photographed --realizations times (the same scene, new noise:
  render(..., noise_seed=...)) and calibrated each time. The corners' true errors set
  the noise's level, their stated covariances its shape: each corner's covariance is
  s^2 times its mean stated covariance, with s^2 the median squared Mahalanobis distance
  of the true errors over all corners and photos, over that of a 2-D Gaussian (s is
  reported: 1 for honest covariances). The bound for the true corners with those covariances
  (floorcal.cramer_rao_bound) is the smallest RMS floor error an unbiased fit of such
  corners could reach at the same pixels; the floor error is the RMS over the photos.
  (Each corner's own second moment over a few photos is too noisy a weight: the few
  corners that happen to land near the truth would make the bound far too small.)
  Noise-free renders (easy) are photographed once. A corner's error is partly fixed by
  the scene (texture, aliasing: on 06-checkerboard-moderate as much as its noise), and
  the same in every photo, so one scene's ratio is one draw: beside it, "chance95" is
  the 95th percentile of the ratio of --simulations fits (the same fit_points call) to
  the true corners plus Gaussian noise of exactly those covariances, the spread a fit
  that reaches the bound would show;
- beside it, the bound for one photo with an isotropic sigma, the RMS of its corners'
  true errors (the yardstick of earlier versions: it ignores that far corners are less
  certain than near ones, and that the fit knows it);
- the coverage of the reported 95% radius: how often the true floor point lies within
  the calibration's stated 95% error radius at those pixels, over all photos; and what
  its sandwich-bounded covariance costs: that radius over the one of the model
  covariance (fit_points(..., covariance="model")), median over pixels and photos;
- the time of detection + fit, and of the whole job (with cross-validation), on the
  first photo.

The renders without a grid (planks) must be refused. Run from the repository root:

    python benchmarks/bench_calibrate.py [--scenes 60] [--size 640x480] [--realizations 6]
        [--seed 0] [--only tiles]

Writes benchmarks/results/bench_calibrate.json (--seed N: a held-out suite, written to
bench_calibrate_seedN.json).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from floorcal import CornerDetectionError, calibrate_image, cramer_rao_bound, detect_grid, fit_points
from floorcal.fit import error_ellipse
from floorcal.synthetic import render, scene_suite

RESULTS = Path(__file__).with_name("results") / "bench_calibrate.json"
SYMMETRIES = [np.array(m) for m in ([[1, 0], [0, 1]], [[0, -1], [1, 0]], [[-1, 0], [0, -1]], [[0, 1], [-1, 0]],
                                    [[1, 0], [0, -1]], [[0, 1], [1, 0]], [[-1, 0], [0, 1]], [[0, -1], [-1, 0]])]
# A detection is right when it lies within this distance (px) of the exact image of the
# lattice point its index names: far beyond the localization error of a right corner,
# far below the spacing of resolvable corners (as in bench_detect.py).
MATCH_PX = 3.0
# The median of a chi-square with 2 degrees of freedom, 2 ln 2.
CHI2_2_MEDIAN = 2.0 * np.log(2.0)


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


def bound_rms(truth, floor_xy, sigma_px, pq):
    """RMS over the pixels pq of the Cramer-Rao floor error (floor units)."""
    C = cramer_rao_bound(truth.floor_map, floor_xy, sigma_px=sigma_px).floor_covariance(pq)
    return float(np.sqrt(np.mean(C[:, 0, 0] + C[:, 1, 1])))


def chance95(truth, floor_xy, covariance, stated, pq, xy_true, bound, simulations, seed):
    """95th percentile of floor RMS / bound over fits of simulated corners: the true
    corners plus Gaussian noise of `covariance`, fitted as calibrate_image does (Cauchy
    loss, weighted by the `stated` covariances, scale estimated)."""
    rng = np.random.default_rng(seed)
    exact = truth.floor_map.to_image(floor_xy)
    L = np.linalg.cholesky(covariance)
    ratios = []
    for _ in range(simulations):
        noisy = exact + np.einsum("nab,nb->na", L, rng.standard_normal(exact.shape))
        fit = fit_points(floor_xy, noisy, sigma_px=stated, loss="cauchy", estimate_scale=True, rng=rng)
        error = np.linalg.norm(fit.map.to_floor(pq) - xy_true, axis=1)
        ratios.append(np.sqrt(np.mean(error**2)) / bound)
    # A simulated fit that sees a pixel beyond its horizon (error NaN) counts as the worst.
    return float(np.percentile(np.nan_to_num(ratios, nan=np.inf), 95, method="higher"))


def photograph(truth, corners, calibration, pq, xy_true):
    """One calibrated photo against the truth: None for a wrong index, else its floor
    errors at pq, their coverage by the stated 95% radius, and each corner's true
    lattice index and pixel error."""
    A, true_pq = align(corners, truth)
    if A is None:
        return None
    ours = calibration.map.to_floor(pq) @ A[:2, :2].T + A[:2, 2]
    error = np.linalg.norm(ours - xy_true, axis=1)
    radius = calibration.fit.uncertainty_field(calibration.frame, step=1.0)
    stated = radius.radius95[np.clip(np.round(pq[:, 1]).astype(int), 0, None),
                             np.clip(np.round(pq[:, 0]).astype(int), 0, None)]
    true_ij = np.rint((corners.floor_xy(truth.spacing) @ A[:2, :2].T + A[:2, 2]) / truth.spacing).astype(int)
    e = corners.image_pq - true_pq
    mahalanobis2 = np.einsum("na,nab,nb->n", e, np.linalg.inv(corners.covariance), e)
    # What the sandwich-bounded covariance costs: its 95% radius over the model's.
    model = fit_points(corners.floor_xy(truth.spacing), corners.image_pq, sigma_px=corners.covariance,
                       loss="cauchy", estimate_scale=True)
    radius_ratio = (error_ellipse(calibration.fit.floor_covariance(pq), 0.95)[0]
                    / error_ellipse(model.floor_covariance(pq), 0.95)[0])
    return {"error": error, "covered": error <= stated, "ij": true_ij, "pixel_error": e,
            "covariance": corners.covariance, "mahalanobis2": mahalanobis2, "radius_ratio": radius_ratio}


def run_scene(name, kwargs, realizations, simulations):
    truth = render(**kwargs)
    record = {"scene": name, "pattern": truth.pattern, "difficulty": truth.difficulty}
    grid = f"{truth.spacing}{truth.unit}"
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
    calibration = calibrate_image(truth.image, grid)
    record["time_job_s"] = time.perf_counter() - start
    pq, xy_true = test_pixels(truth)
    first = photograph(truth, corners, calibration, pq, xy_true)
    record["wrong_indices"] = first is None
    if first is None:
        return record
    # The yardstick of one photo: an isotropic sigma, the RMS of its corners' true errors.
    sigma = float(np.sqrt(np.mean(first["pixel_error"] ** 2)))
    true_floor = first["ij"] * truth.spacing
    record["corner_rms_px"] = sigma
    record["bound_isotropic_rms"] = bound_rms(truth, true_floor, sigma, pq)
    record["floor_rms_first"] = float(np.sqrt(np.mean(first["error"] ** 2)))
    # More photos of the same scene, new noise each (none for a noise-free render).
    photos = [first]
    noisy = truth.options["full_well"] is not None
    for r in range(1, realizations if noisy else 1):
        image = render(**kwargs, noise_seed=1000 * int(kwargs["seed"]) + r).image
        try:
            c = detect_grid(image)
            one = photograph(truth, c, calibrate_image(image, grid), pq, xy_true)
        except CornerDetectionError:
            record["refused_photos"] = record.get("refused_photos", 0) + 1
            continue
        if one is None:
            record["wrong_index_photos"] = record.get("wrong_index_photos", 0) + 1
            continue
        photos.append(one)
    # The corners found in at least half the photos, their mean stated covariance, scaled
    # to the true errors' level.
    stated = {}
    for one in photos:
        for ij, c in zip(map(tuple, one["ij"]), one["covariance"]):
            stated.setdefault(ij, []).append(c)
    keep = [ij for ij, c in stated.items() if len(c) >= max(1, len(photos) // 2)]
    # (Robustly: the median over the median of a chi-square with 2 degrees of freedom.)
    scale2 = float(np.median(np.concatenate([one["mahalanobis2"] for one in photos])) / CHI2_2_MEDIAN)
    covariance = scale2 * np.array([np.mean(stated[ij], axis=0) for ij in keep])
    error = np.concatenate([one["error"] for one in photos])
    keep_xy = np.array(keep, float) * truth.spacing
    bound = bound_rms(truth, keep_xy, covariance, pq)
    record.update({
        "corners": len(corners),
        "photos": len(photos),
        "covariance_scale": float(np.sqrt(scale2)),
        "floor_rms": float(np.sqrt(np.mean(error**2))),
        "bound_rms": bound,
        "chance95": chance95(truth, keep_xy, covariance, np.array([np.mean(stated[ij], axis=0) for ij in keep]),
                             pq, xy_true, bound, simulations, seed=int(kwargs["seed"])),
        "covered": float(np.mean(np.concatenate([one["covered"] for one in photos]))),
        "radius_over_model": float(np.median(np.concatenate([one["radius_ratio"] for one in photos]))),
        "pixels": int(len(pq)),
        "unit": truth.unit,
    })
    return record


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", type=int, default=60)
    parser.add_argument("--size", default="640x480")
    parser.add_argument("--realizations", type=int, default=6,
                        help="photos of each noisy render, with new noise (default 6)")
    parser.add_argument("--simulations", type=int, default=100,
                        help="simulated fits per scene for the ratio's chance spread (default 100)")
    parser.add_argument("--out", default=None, help=f"results file (default: {RESULTS}; a partial --only "
                        "run writes none unless given)")
    parser.add_argument("--only", default="", help="run only the scenes whose name contains this (e.g. tiles)")
    parser.add_argument("--seed", type=int, default=0,
                        help="seed of the scene suite: 0 is the suite the detector was tuned on; "
                        "another seed is a held-out suite of new scenes (default: %(default)s)")
    args = parser.parse_args(argv)
    if args.out is None and not args.only:
        args.out = str(RESULTS if args.seed == 0 else RESULTS.with_name(f"bench_calibrate_seed{args.seed}.json"))
    size = tuple(int(v) for v in args.size.split("x"))
    rows = []
    for name, kwargs in scene_suite(args.scenes, seed=args.seed, size=size):
        if args.only not in name:
            continue
        rows.append(run_scene(name, kwargs, args.realizations, args.simulations))
        print(name, "refused" if rows[-1]["refused"] else "", flush=True)
    grid = [r for r in rows if r["pattern"] != "planks"]
    done = [r for r in grid if not r["refused"] and not r.get("wrong_indices")]
    print(f"{'scene':<28} {'corners':>7} {'photos':>6} {'noise px':>8} {'s':>5} {'floor rms':>9} {'bound':>8} "
          f"{'ratio':>6} {'chance95':>8} {'isotropic':>9} {'cover':>6} {'t fit s':>7}")
    for r in done:
        r["ratio"] = r["floor_rms"] / r["bound_rms"]
        r["ratio_isotropic"] = r["floor_rms_first"] / r["bound_isotropic_rms"]
        print(f"{r['scene']:<28} {r['corners']:>7} {r['photos']:>6} {r['corner_rms_px']:>8.3f} "
              f"{r['covariance_scale']:>5.2f} {r['floor_rms']:>9.4f} "
              f"{r['bound_rms']:>8.4f} {r['ratio']:>6.2f} {r['chance95']:>8.2f} {r['ratio_isotropic']:>9.2f} {r['covered']:>6.2f} "
              f"{r['time_detect_fit_s']:>7.3f}")
    ratios = np.array([r["ratio"] for r in done])
    summary = {
        "grid_scenes": len(grid),
        "refused_grid_scenes": sum(r["refused"] for r in grid),
        "wrong_index_scenes": sum(bool(r.get("wrong_indices")) for r in grid),
        "planks_refused": sum(r["refused"] for r in rows if r["pattern"] == "planks"),
        "planks": sum(r["pattern"] == "planks" for r in rows),
        # Each scene weighs the same (a pooled RMS would be the near-horizon scenes').
        "rms_ratio": float(np.sqrt(np.mean(ratios**2))),
        "median_ratio": float(np.median(ratios)),
        "p90_ratio": float(np.percentile(ratios, 90)),
        "max_ratio": float(ratios.max()),
        "scenes_over_1_5": [r["scene"] for r in done if r["ratio"] > 1.5],
        # Scenes whose ratio is beyond what chance gives a fit that reaches the bound.
        "scenes_over_chance95": [r["scene"] for r in done if r["ratio"] > r["chance95"]],
        "median_ratio_isotropic": float(np.median([r["ratio_isotropic"] for r in done])),
        "max_ratio_isotropic": float(max(r["ratio_isotropic"] for r in done)),
        "wrong_index_photos": sum(r.get("wrong_index_photos", 0) for r in done),
        "refused_photos": sum(r.get("refused_photos", 0) for r in done),
        "coverage_95": float(np.mean([r["covered"] for r in done])),
        # The stated 95% radius (sandwich-bounded) over the model covariance's, median over
        # the scenes of their medians over pixels and photos.
        "radius_over_model_median": float(np.median([r["radius_over_model"] for r in done])),
        "median_time_detect_fit_s": float(np.median([r["time_detect_fit_s"] for r in done])),
        "median_time_job_s": float(np.median([r["time_job_s"] for r in done])),
    }
    print(json.dumps(summary, indent=2))
    if args.out is None:
        return 0
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"description": __doc__, "suite_seed": args.seed, "size": size, "summary": summary,
                               "rows": rows}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
