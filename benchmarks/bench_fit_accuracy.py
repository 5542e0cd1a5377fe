"""Accuracy of floorcal.fit_points against ground truth and the Cramer-Rao bound, beside
cv2.findHomography and scikit-image, on seeded synthetic floor grids.

Every trial draws a floor grid seen by a camera (the paper's worked example, or a new
random realistic floor camera), adds Gaussian noise to the pixels and to the floor
points, fits the map with each method on the same data, and measures the floor error of
the points seen at a fixed set of test pixels: a 9 x 7 grid over the lower 80% of the
frame (q from 0.2 Q to Q). Per trial, the mean squared error over the test pixels is
divided by the Cramer-Rao bound's mean squared error at the same pixels (its trace,
averaged); "RMS / CRB" is the square root of the mean of that ratio over the trials, with
a 95% confidence interval from the trial-to-trial spread (the test pixels of one trial
are strongly correlated, so the trial is the unit of the error estimate).

A second, less noisy measure of efficiency uses all eight parameters: per trial the
squared Mahalanobis distance of the estimated parameters from the truth under the bound,
d = (theta - theta0)^T CRB^-1 (theta - theta0), which is chi-square with 8 degrees of
freedom for an efficient estimator; "param eff" is sqrt(mean(d) / 8) (1 = efficient).
floorcal and cv2 method 0 are also compared trial by trial (paired, bootstrap CI).

scikit-image's estimator takes a full SVD of the 2N x 9 system (tens of ms at N = 100),
so it runs on the first SKIMAGE_TRIALS trials of each setting only.

Coverage: the share of test pixels whose true floor point lies in floorcal's predicted
95% error ellipse (stated noise), averaged over trials (95% CI from the trial spread).

Outliers: a fraction of the pixels is replaced by uniform random pixels of the frame.
The ratio is then taken against the outlier-free bound (all N points good). A "wrong
model" is a trial whose worst test-pixel error exceeds 10 standard deviations of the
bound (the bound's largest axis at that pixel), or where a method returns nothing.

Run from the repository root:

    python benchmarks/bench_fit_accuracy.py            # the full run (~15 min)
    python benchmarks/bench_fit_accuracy.py --quick    # 200 trials per setting

Writes benchmarks/results/bench_fit_accuracy.json.
"""

from __future__ import annotations

import os

# One BLAS thread: on a shared machine, OpenBLAS worker threads that have gone to sleep
# take milliseconds to wake, which would time the scheduler instead of the methods.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import re  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402
from skimage.measure import ransac  # noqa: E402
from skimage.transform import ProjectiveTransform  # noqa: E402

from floorcal import ProjectiveMap, cramer_rao_bound, exact_map, fit_points, worked_example  # noqa: E402
from floorcal.fit import CHI2_95  # noqa: E402
from floorcal.synthetic import Camera  # noqa: E402

RESULTS = Path(__file__).with_name("results") / "bench_fit_accuracy.json"
WRONG_MODEL_SIGMAS = 10.0
SKIMAGE_TRIALS = 200


# -- scenes ------------------------------------------------------------------------------


def worked_example_camera():
    example = worked_example()
    return exact_map(example.quad, frame=example.frame), tuple(float(v) for v in example.frame)


def random_camera(rng):
    """A random realistic floor camera (floorcal.synthetic.Camera.random) whose whole frame
    sees the floor (redrawn otherwise: some see the horizon)."""
    while True:
        camera = Camera.random(rng)
        H, (P, Q) = camera.floor_map(), camera.size
        if H.sees_floor(np.array([[0, 0], [P, 0], [0, Q], [P, Q]], float)).all():
            return H, (float(P), float(Q))


def grid_points(H: ProjectiveMap, frame, spacing: float, offset=(0.0, 0.0), top: float = 0.2):
    """Corners of a square floor grid (spacing, phase `offset`) seen in the frame's lower
    (1 - top) part."""
    P, Q = frame
    corners = H.to_floor(np.array([[0, Q * top], [P, Q * top], [P, Q], [0, Q]], float))
    lo, hi = corners.min(axis=0), corners.max(axis=0)
    xs = np.arange(math.floor((lo[0] - offset[0]) / spacing), math.ceil((hi[0] - offset[0]) / spacing) + 1)
    ys = np.arange(math.floor((lo[1] - offset[1]) / spacing), math.ceil((hi[1] - offset[1]) / spacing) + 1)
    xy = np.stack(np.meshgrid(xs * spacing + offset[0], ys * spacing + offset[1]), -1).reshape(-1, 2)
    pq = H.to_image(xy)
    seen = (pq[:, 0] >= 0) & (pq[:, 0] <= P) & (pq[:, 1] >= Q * top) & (pq[:, 1] <= Q)
    return xy[seen]


def grid_of_about(H, frame, count: int, rng=None):
    """The floor grid (square, random phase if `rng`) whose count of seen corners is
    closest to `count`: the spacing found by bisection on its logarithm."""
    P, Q = frame
    corners = H.to_floor(np.array([[0, Q * 0.2], [P, Q * 0.2], [P, Q], [0, Q]], float))
    x, y = corners.T
    area = 0.5 * abs(np.dot(x, np.roll(y, 1)) - np.dot(y, np.roll(x, 1)))
    unit = math.sqrt(area / count)
    phase = (0.0, 0.0) if rng is None else tuple(rng.uniform(0, 1, 2))
    best = None
    lo, hi = math.log(unit / 3), math.log(unit * 3)
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        spacing = math.exp(mid)
        xy = grid_points(H, frame, spacing, (phase[0] * spacing, phase[1] * spacing))
        if best is None or abs(len(xy) - count) < abs(len(best) - count):
            best = xy
        if len(xy) > count:
            lo = mid
        elif len(xy) < count:
            hi = mid
        else:
            break
    return best


def test_pixels(frame):
    P, Q = frame
    p, q = np.linspace(0, P, 9), np.linspace(0.2 * Q, Q, 7)
    return np.stack(np.meshgrid(p, q), -1).reshape(-1, 2)


# -- the methods -------------------------------------------------------------------------


def peer_map(M, xy) -> ProjectiveMap | None:
    """A peer's 3x3 matrix (any scale and sign) as a ProjectiveMap whose calibration points
    are in front of the camera; None if there is no usable matrix."""
    if M is None:
        return None
    M = np.asarray(M, dtype=float)
    if M.shape != (3, 3) or not np.isfinite(M).all():
        return None
    depth = xy @ M[2, :2] + M[2, 2]
    try:
        return ProjectiveMap.from_matrix(np.sign(np.median(depth)) * M)
    except Exception:  # noqa: BLE001 - a peer's degenerate answer counts as a failure
        return None


MIRROR = np.diag([1.0, -1.0, 1.0])


def opencv(method: int, threshold: float = 3.0, mirror: bool = False):
    def run(xy, pq, **_):
        src = xy * [1.0, -1.0] if mirror else xy
        M, _ = cv2.findHomography(src, pq, method, threshold, maxIters=2000, confidence=0.999)
        if M is None:
            return None
        return peer_map(M @ MIRROR if mirror else M, xy)

    return run


def skimage_plain(xy, pq, **_):
    transform = ProjectiveTransform.from_estimate(xy, pq)
    return peer_map(transform.params, xy) if transform else None


def skimage_ransac(threshold: float):
    def run(xy, pq, rng=None, **_):
        model, _ = ransac((xy, pq), ProjectiveTransform, min_samples=4, residual_threshold=threshold,
                          max_trials=1000, stop_probability=0.999, rng=rng)
        return None if model is None else peer_map(model.params, xy)

    return run


def floorcal_fit(loss: str = "linear"):
    def run(xy, pq, sigma_px=None, sigma_floor=None, rng=None):
        return fit_points(xy, pq, sigma_px=sigma_px, sigma_floor=sigma_floor, loss=loss, rng=rng)

    return run


# -- one setting -------------------------------------------------------------------------


def effective_pixel_sigma(H, xy, sigma_px, sigma_floor) -> float:
    """Pixel noise plus the floor noise seen in the image (median over the points)."""
    if not sigma_floor:
        return sigma_px
    h = 1e-3 * max(1.0, float(np.abs(xy).max()))
    A = np.stack([(H.to_image(xy + [h, 0]) - H.to_image(xy - [h, 0])) / (2 * h),
                  (H.to_image(xy + [0, h]) - H.to_image(xy - [0, h])) / (2 * h)], axis=-1)
    spread = np.sqrt(np.einsum("nij,nij->n", A, A) / 2) * sigma_floor
    return float(math.sqrt(sigma_px**2 + np.median(spread) ** 2))


def run_setting(camera: str, count: int, sigma_px: float, sigma_floor: float, outliers: float,
                trials: int, seed: int, methods: dict) -> dict:
    rng = np.random.default_rng(seed)
    fixed = camera == "worked example"
    if fixed:
        H, frame = worked_example_camera()
        xy_true = grid_of_about(H, frame, count)
        test = test_pixels(frame)
    sq = {name: np.full(trials, np.nan) for name in methods}
    mahalanobis = {name: np.full(trials, np.nan) for name in methods}
    wrong = {name: 0 for name in methods}
    bound_ms = np.empty(trials)
    coverage = np.full(trials, np.nan)
    sizes = np.empty(trials)
    started = time.perf_counter()
    cached = None
    for t in range(trials):
        if not fixed:
            H, frame = random_camera(rng)
            xy_true = grid_of_about(H, frame, count, rng)
            test = test_pixels(frame)
        sizes[t] = len(xy_true)
        if cached is None or not fixed:
            bound = cramer_rao_bound(H, xy_true, sigma_px=sigma_px, sigma_floor=sigma_floor or None)
            C = bound.floor_covariance(test)
            scale = bound.std
            information = np.linalg.inv(bound.covariance / np.outer(scale, scale))
            cached = (np.trace(C, axis1=1, axis2=2).mean(), np.sqrt(np.linalg.eigvalsh(C)[:, -1]),
                      effective_pixel_sigma(H, xy_true, sigma_px, sigma_floor), scale, information)
        bound_ms[t], bound_major, sigma_eff, scale, information = cached
        theta_true = H.as_vector()
        truth = H.to_floor(test)
        pq = H.to_image(xy_true) + rng.normal(0, sigma_px, xy_true.shape)
        xy = xy_true + (rng.normal(0, sigma_floor, xy_true.shape) if sigma_floor else 0.0)
        if outliers:
            bad = rng.choice(len(xy), int(round(outliers * len(xy))), replace=False)
            pq[bad] = rng.uniform([0, 0], frame, (len(bad), 2))
        for name, (method, kind) in methods.items():
            if name.startswith("skimage") and t >= SKIMAGE_TRIALS:
                continue
            try:
                kwargs = dict(sigma_px=sigma_px, sigma_floor=sigma_floor or None, rng=int(rng.integers(2**31)))
                if kind == "peer_threshold":
                    result = method(sigma_eff)(xy, pq, **kwargs)
                else:
                    result = method(xy, pq, **kwargs)
            except Exception:  # noqa: BLE001 - a method that fails on a trial counts as wrong
                result = None
            fitted = getattr(result, "map", result)
            if fitted is None:
                wrong[name] += 1
                continue
            e = fitted.to_floor(test) - truth
            if not np.isfinite(e).all() or (np.linalg.norm(e, axis=1) / bound_major).max() > WRONG_MODEL_SIGMAS:
                wrong[name] += 1
                if not np.isfinite(e).all():
                    continue
            sq[name][t] = np.mean(np.sum(e**2, axis=1))
            u = (fitted.as_vector() - theta_true) / scale
            mahalanobis[name][t] = u @ information @ u
            if name == "floorcal" and hasattr(result, "floor_covariance"):
                Cf = result.floor_covariance(test)
                m = np.einsum("ni,nij,nj->n", e, np.linalg.inv(Cf), e)
                coverage[t] = np.mean(m <= CHI2_95)
    report = {
        "camera": camera, "n_target": count, "n_mean": float(sizes.mean()),
        "n_range": [int(sizes.min()), int(sizes.max())], "sigma_px": sigma_px,
        "sigma_floor": sigma_floor, "outliers": outliers, "trials": trials,
        "bound_rms": float(math.sqrt(bound_ms.mean())), "seconds": time.perf_counter() - started,
        "methods": {},
    }
    for name in methods:
        ratio = sq[name] / bound_ms
        good = np.isfinite(ratio)
        entry = {"wrong_models": wrong[name], "trials_used": int(good.sum())}
        if good.sum() >= 10:
            mean, se = ratio[good].mean(), ratio[good].std(ddof=1) / math.sqrt(good.sum())
            d = mahalanobis[name][good] / 8.0
            d_se = d.std(ddof=1) / math.sqrt(good.sum())
            entry.update(rms_over_crb=math.sqrt(mean),
                         ci95=[math.sqrt(max(mean - 1.96 * se, 0.0)), math.sqrt(mean + 1.96 * se)],
                         rms=float(math.sqrt(np.mean(sq[name][good]))),
                         param_efficiency=math.sqrt(d.mean()),
                         param_efficiency_ci95=[math.sqrt(max(d.mean() - 1.96 * d_se, 0.0)),
                                                math.sqrt(d.mean() + 1.96 * d_se)])
        report["methods"][name] = entry
    if "cv2 method 0" in methods:
        both = np.isfinite(sq["floorcal"]) & np.isfinite(sq["cv2 method 0"])
        a, b = sq["floorcal"][both] / bound_ms[both], sq["cv2 method 0"][both] / bound_ms[both]
        boot = np.random.default_rng(seed).integers(0, len(a), (1000, len(a)))
        ratios = np.sqrt(a[boot].mean(axis=1) / b[boot].mean(axis=1))
        report["floorcal_over_cv2"] = {"ratio": math.sqrt(a.mean() / b.mean()),
                                       "ci95": [float(np.percentile(ratios, 2.5)), float(np.percentile(ratios, 97.5))]}
    if np.isfinite(coverage).any():
        c = coverage[np.isfinite(coverage)]
        report["coverage95"] = {"mean": float(c.mean()), "ci95_halfwidth": float(1.96 * c.std(ddof=1) / math.sqrt(len(c)))}
    return report


CLEAN_METHODS = {
    "floorcal": (floorcal_fit("linear"), "fit"),
    "cv2 method 0": (opencv(0), "peer"),
    "skimage": (skimage_plain, "peer"),
}


def outlier_methods():
    return {
        "floorcal": (floorcal_fit("cauchy"), "fit"),
        "floorcal huber": (floorcal_fit("huber"), "fit"),
        "cv2 RANSAC": (lambda thr: opencv(cv2.RANSAC, 3 * thr), "peer_threshold"),
        "cv2 LMEDS": (opencv(cv2.LMEDS), "peer"),
        "cv2 RHO mirrored": (lambda thr: opencv(cv2.RHO, 3 * thr, mirror=True), "peer_threshold"),
        "cv2 USAC_MAGSAC mirrored": (lambda thr: opencv(cv2.USAC_MAGSAC, 3 * thr, mirror=True), "peer_threshold"),
        "cv2 USAC_MAGSAC as is": (lambda thr: opencv(cv2.USAC_MAGSAC, 3 * thr), "peer_threshold"),
        "skimage ransac": (lambda thr: skimage_ransac(3 * thr), "peer_threshold"),
    }


def settings(quick: bool):
    """(camera, N, sigma_px, sigma_floor, outliers, trials) of the run."""
    clean_trials = 200 if quick else 2000
    dirty_trials = 200 if quick else 500
    for camera in ("worked example", "random cameras"):
        for count in (9, 25, 100, 500):
            for sigma_px, sigma_floor in ((0.1, 0.0), (1.0, 0.0), (0.3, 0.3), (0.1, 1.0), (1.0, 1.0)):
                yield camera, count, sigma_px, sigma_floor, 0.0, clean_trials
    for camera in ("worked example", "random cameras"):
        for count in (25, 100, 500):
            for sigma_px, sigma_floor in ((0.3, 0.0), (0.3, 1.0)):
                yield camera, count, sigma_px, sigma_floor, 0.1, dirty_trials
            yield camera, count, 0.3, 0.0, 0.3, dirty_trials


def fmt(entry):
    if "rms_over_crb" not in entry:
        return f"{'-':>21}"
    lo, hi = entry["ci95"]
    lo2, hi2 = entry["param_efficiency_ci95"]
    return (f"{entry['rms_over_crb']:6.3f} [{lo:5.3f},{hi:5.3f}] "
            f"(param eff {entry['param_efficiency']:5.3f} [{lo2:5.3f},{hi2:5.3f}])")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="200 trials per setting")
    parser.add_argument("--out", default=str(RESULTS), help="where to write the JSON")
    args = parser.parse_args(argv)
    reports = []
    print("RMS floor error over the Cramer-Rao bound (test pixels in the lower 80% of the frame),"
          " 95% CI; coverage of floorcal's 95% ellipses; wrong models")
    for k, (camera, count, sp, sf, out, trials) in enumerate(settings(args.quick)):
        methods = CLEAN_METHODS if out == 0 else outlier_methods()
        report = run_setting(camera, count, sp, sf, out, trials, seed=1000 + k, methods=methods)
        reports.append(report)
        write(args.out, reports)
        cover = report.get("coverage95", {})
        line = (f"{camera:>14} N~{report['n_mean']:5.0f} px {sp:3.1f} floor {sf:3.1f} out {out:3.1f} "
                f"T={trials:4d} crb {report['bound_rms']:.3g} | "
                + " | ".join(f"{name} {fmt(e)} w{e['wrong_models']}" for name, e in report["methods"].items())
                + (f" | cover {cover['mean']:.3f}+-{cover['ci95_halfwidth']:.3f}" if cover else "")
                + (f" | fc/cv2 {report['floorcal_over_cv2']['ratio']:.3f}" if "floorcal_over_cv2" in report else ""))
        print(line, flush=True)
    print(f"wrote {args.out}")
    return 0


def _finite(value):
    """`value` with floats rounded to 6 significant digits and every non-finite one
    replaced by None (JSON has no inf or NaN)."""
    if isinstance(value, dict):
        return {key: _finite(v) for key, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    if isinstance(value, float):
        return float(f"{value:.6g}") if math.isfinite(value) else None
    return value


def save_json(path, document: dict) -> None:
    """Write a benchmark's results (the folder made if need be); non-finite numbers
    become null."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(_finite(document), indent=1, allow_nan=False)
    # Short lists (intervals, ranges) on one line each.
    text = re.sub(r"\[\s+([^\[\]{}]*?)\s+\]", lambda m: "[" + " ".join(m.group(1).split()) + "]", text)
    Path(path).write_text(text + "\n")


def write(path, reports) -> None:
    save_json(path, {
        "description": " ".join(__doc__.split("\n\n")[1:5]).replace("\n", " "),
        "wrong_model_sigmas": WRONG_MODEL_SIGMAS,
        "skimage_trials": SKIMAGE_TRIALS,
        "python": sys.version.split()[0], "opencv": cv2.__version__,
        "settings": reports,
    })


if __name__ == "__main__":
    sys.exit(main())
