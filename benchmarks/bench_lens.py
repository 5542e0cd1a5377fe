"""The lens test: seeded renders seen through a radial lens, floorcal beside OpenCV.

Every grid render of floorcal.synthetic.scene_suite is bent by a radial lens of
coefficient k1 (floorcal.synthetic.bend_image; k1 = 0 is the pinhole render itself), and
the main job is run on it (calibrate_image). Per k1:

- refused: photos where no grid was found; corners: the corners found, over the
  pinhole render's;
- flagged: the share of photos whose lens test (Calibration.distortion) says the photo
  needs undistorting (at k1 = 0 a false alarm);
- k1 error of floorcal's estimate (the test's radial term, fitted with the map to the
  corners, each weighted by its covariance) and of OpenCV's cv2.calibrateCamera on the
  same corners (one view; the true focal length as its start, the principal point fixed
  at the centre, square pixels, k1 only), converted to floorcal's units (k1 (R / f)^2,
  R the half-diagonal, f the focal length it fitted): the median error, and the ratio
  of the medians (OpenCV over floorcal: above 1, floorcal is the closer); the share of
  floorcal's errors within 2 of its stated sigmas; and over the "measurable" photos
  (stated sigma under MEASURABLE_K1_STD: grids over much of the frame), the share
  flagged and both RMS errors.

Run from the repository root: python benchmarks/bench_lens.py [--seed 0] [--only tiles]
Writes benchmarks/results/bench_lens.json (--seed N: bench_lens_seedN.json).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

from floorcal import CornerDetectionError, calibrate_image
from floorcal.synthetic import bend_image, render, scene_suite

RESULTS = Path(__file__).with_name("results") / "bench_lens.json"
K1S = (0.0, -0.02, -0.04, 0.02)
# A photo whose stated k1 sigma is under this is "measurable" (the bend at the frame's
# corners known to 0.002 R, about a pixel at 640 x 480).
MEASURABLE_K1_STD = 0.002


def opencv_k1(calibration, focal_px):
    """k1 from cv2.calibrateCamera on the calibration's inlier corners, in floorcal's
    units (frame half-diagonal R instead of the focal length)."""
    used = calibration.fit.inliers
    floor = calibration.floor_xy[used]
    objects = np.column_stack([floor, np.zeros(len(floor))]).astype(np.float32)
    pixels = calibration.corners.image_pq[used].astype(np.float32)
    width, height = calibration.corners.image_shape[1], calibration.corners.image_shape[0]
    centre = np.array([(width - 1) / 2.0, (height - 1) / 2.0])
    K = np.array([[focal_px, 0, centre[0]], [0, focal_px, centre[1]], [0, 0, 1]], float)
    flags = (cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_PRINCIPAL_POINT | cv2.CALIB_FIX_ASPECT_RATIO
             | cv2.CALIB_ZERO_TANGENT_DIST | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3)
    _, K, dist, _, _ = cv2.calibrateCamera([objects], [pixels], (width, height), K, np.zeros(5), flags=flags)
    R = float(np.hypot(*centre))
    return float(dist.ravel()[0]) * (R / K[0, 0]) ** 2


def run_scene(name, kwargs):
    truth = render(**kwargs)
    rows = []
    for k1 in K1S:
        image = truth.image if k1 == 0 else bend_image(truth.image, k1)
        row = {"scene": name, "pattern": truth.pattern, "k1": k1}
        try:
            calibration = calibrate_image(image, f"{truth.spacing}{truth.unit}")
        except CornerDetectionError:
            rows.append({**row, "refused": True})
            continue
        check = calibration.distortion
        row.update({"refused": False, "corners": len(calibration.corners)})
        if check is not None:
            row.update({"flagged": check.significant, "k1_floorcal": check.k1, "k1_std": check.k1_std,
                        "explained": check.explained,
                        "k1_opencv": opencv_k1(calibration, kwargs["camera"].focal_px)})
        rows.append(row)
    return rows


def summarize(rows):
    pinhole = {r["scene"]: r.get("corners", 0) for r in rows if r["k1"] == 0}
    out = {}
    for k1 in K1S:
        these = [r for r in rows if r["k1"] == k1 and pinhole[r["scene"]]]
        tested = [r for r in these if "flagged" in r]
        ours = np.array([r["k1_floorcal"] - k1 for r in tested])
        theirs = np.array([r["k1_opencv"] - k1 for r in tested])
        z = ours / np.array([r["k1_std"] for r in tested])
        # Where the corners determine k1 at all (a grid over much of the frame).
        measurable = np.array([r["k1_std"] < MEASURABLE_K1_STD for r in tested])
        out[str(k1)] = {
            "photos": len(these),
            "refused": sum(r["refused"] for r in these),
            "corners_vs_pinhole": float(sum(r.get("corners", 0) for r in these)
                                        / sum(pinhole[r["scene"]] for r in these)),
            "tested": len(tested),
            "flagged": float(np.mean([r["flagged"] for r in tested])),
            "k1_error_median_floorcal": float(np.median(np.abs(ours))),
            "k1_error_median_opencv": float(np.median(np.abs(theirs))),
            "median_ratio_opencv_over_floorcal": float(np.median(np.abs(theirs)) / np.median(np.abs(ours))),
            "within_2_std": float(np.mean(np.abs(z) <= 2.0)),
            "measurable": int(measurable.sum()),
            "flagged_measurable": float(np.mean([r["flagged"] for r, m in zip(tested, measurable) if m])),
            "k1_error_rms_measurable_floorcal": float(np.sqrt(np.mean(ours[measurable] ** 2))),
            "k1_error_rms_measurable_opencv": float(np.sqrt(np.mean(theirs[measurable] ** 2))),
        }
    return out


def table(summary) -> str:
    lines = [f"{'k1':>6} {'photos':>6} {'refused':>7} {'corners':>7} {'flagged':>7} {'median |dk1| floorcal':>21} "
             f"{'opencv':>7} {'ratio':>6} {'in 2 std':>8} {'measurable':>10} {'flagged':>7} "
             f"{'rms floorcal':>12} {'opencv':>7}"]
    for k1, s in summary.items():
        lines.append(
            f"{float(k1):>+6.2f} {s['photos']:>6} {s['refused']:>7} {s['corners_vs_pinhole']:>7.3f} "
            f"{s['flagged']:>7.3f} {s['k1_error_median_floorcal']:>21.5f} {s['k1_error_median_opencv']:>7.5f} "
            f"{s['median_ratio_opencv_over_floorcal']:>6.2f} {s['within_2_std']:>8.3f} {s['measurable']:>10} "
            f"{s['flagged_measurable']:>7.3f} {s['k1_error_rms_measurable_floorcal']:>12.5f} "
            f"{s['k1_error_rms_measurable_opencv']:>7.5f}")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=60)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--only", default="", help="scenes whose name contains this")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    rows = []
    for name, kwargs in scene_suite(args.scenes, seed=args.seed):
        if "planks" in name or args.only not in name:
            continue
        rows += run_scene(name, kwargs)
        print(name, " ".join(f"{r['k1']:+.2f}:" + ("refused" if r["refused"] else
                             f"{r['corners']}" + (f" {'F' if r['flagged'] else '-'} {r['k1_floorcal']:+.4f}"
                                                  f"/{r['k1_opencv']:+.4f}" if "flagged" in r else ""))
                             for r in rows[-len(K1S):]), flush=True)
    summary = summarize(rows)
    print(table(summary))
    out = args.out or (RESULTS if args.seed == 0 else RESULTS.with_name(f"bench_lens_seed{args.seed}.json"))
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"description": __doc__.splitlines()[0], "suite_seed": args.seed,
                               "k1": list(K1S), "summary": summary, "rows": rows}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
