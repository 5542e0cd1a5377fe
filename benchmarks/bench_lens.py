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
  flagged and both RMS errors;
- the floor error of the map, as a user of each would get it, at 15 x 15 pixels over the
  lower 70% of the frame that see the floor (as in bench_calibrate.py): the pinhole fit
  of the bent photo, and calibrate_image(lens="radial") (one radial term fitted to the
  corners, the photo undistorted with it and fitted again; a pixel of the photo is
  undistorted with that term before the map is applied). Per k1 the median over photos
  of the RMS floor error over the pinhole render's, and the share of pixels whose true
  floor point lies within the stated 95% radius; for lens="radial" also the k1 error and
  the share within 2 stated sigmas, the corners found over the pinhole render's, and
  "moved": the fits whose undistorted photo showed no grid, made from the bent photo's
  corners moved by the lens (floorcal.lens.moved_corners).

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
from floorcal.fit import error_ellipse
from floorcal.lens import distort, undistort
from floorcal.synthetic import bend_image, render, scene_suite

from bench_calibrate import MATCH_PX, SYMMETRIES, test_pixels  # (the script's folder is on the path)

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


def undistorted(pixels, calibration):
    """Photo pixels (N, 2) as the calibration's map sees them: undistorted with its
    fitted radial term, if any."""
    camera = calibration.intrinsics
    return pixels if camera is None else undistort(pixels, camera.distortion[0], calibration.frame)


def floor_errors(calibration, truth, k1):
    """Floor error (floor units) of the calibration at the test pixels of the bent photo,
    and whether the stated 95% radius covers it; None for a wrong lattice index.

    The detector's floor frame is aligned with the lattice's by the symmetry and shift
    that put most corners within MATCH_PX of the lattice point they name."""
    frame = calibration.frame
    pinhole, xy_true = test_pixels(truth)
    seen = distort(pinhole, k1, frame)
    ij = calibration.corners.grid_ij
    # Where the photo shows the corners (a fitted radial term bends them back).
    camera = calibration.intrinsics
    photo = calibration.corners.image_pq if camera is None else distort(
        calibration.corners.image_pq, camera.distortion[0], frame)
    lattice = truth.floor_map.to_floor(undistort(photo, k1, frame)) / truth.spacing
    best = None
    for S in SYMMETRIES:
        shift = np.median(np.rint(lattice) - ij @ S.T, axis=0).round()
        exact = distort(truth.floor_map.to_image((ij @ S.T + shift) * truth.spacing), k1, frame)
        right = np.count_nonzero(np.linalg.norm(photo - exact, axis=1) < MATCH_PX)
        if best is None or right > best[0]:
            best = (right, S, shift)
    right, S, shift = best
    if right < len(ij):
        return None
    pixels = undistorted(seen, calibration)
    ours = calibration.map.to_floor(pixels) @ S.T + shift * truth.spacing
    error = np.linalg.norm(ours - xy_true, axis=1)
    radius, _, _ = error_ellipse(calibration.floor_covariance(pixels), 0.95)
    return error, error <= radius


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
        row.update(floor_row("pinhole", calibration, truth, k1))
        try:
            fitted = calibrate_image(image, f"{truth.spacing}{truth.unit}", lens="radial")
        except CornerDetectionError:
            fitted = None
        if fitted is not None:
            row.update({"radial_corners": len(fitted.corners), "radial_fitted": fitted.lens_fitted,
                        "radial_k1": float(fitted.intrinsics.distortion[0]) if fitted.lens_fitted else None,
                        "radial_k1_std": None if fitted.distortion is None else fitted.distortion.k1_std,
                        # No grid in the undistorted photo: the bent photo's corners, moved.
                        "radial_moved": "moved_to_k1" in fitted.corners.diagnostics})
            row.update(floor_row("radial", fitted, truth, k1))
        rows.append(row)
    return rows


def floor_row(prefix, calibration, truth, k1):
    """The floor error's RMS and coverage of one calibration, keyed by prefix."""
    errors = floor_errors(calibration, truth, k1)
    if errors is None:
        return {f"{prefix}_wrong_index": True}
    error, covered = errors
    rms = float(np.sqrt(np.mean(error**2)))
    # A map that puts a test pixel beyond its horizon (error NaN) counts as the worst.
    return {f"{prefix}_floor_rms": rms if np.isfinite(rms) else None,
            f"{prefix}_covered": float(np.mean(covered)), f"{prefix}_pixels": int(len(error))}


def summarize_floor(rows, k1):
    """The floor-error columns of one k1: both fits against the pinhole render's fit."""
    pinhole = {r["scene"]: r.get("pinhole_floor_rms") for r in rows if r["k1"] == 0}
    these = [r for r in rows if r["k1"] == k1 and pinhole.get(r["scene"])]
    out = {}
    for prefix in ("pinhole", "radial"):
        done = [r for r in these if f"{prefix}_floor_rms" in r]
        ratio = [np.inf if r[f"{prefix}_floor_rms"] is None else r[f"{prefix}_floor_rms"] / pinhole[r["scene"]]
                 for r in done]
        pixels = sum(r[f"{prefix}_pixels"] for r in done)
        out[prefix] = {
            "photos": len(done),
            "wrong_index": sum(bool(r.get(f"{prefix}_wrong_index")) for r in these),
            "floor_rms_over_pinhole_median": float(np.median(ratio)) if ratio else None,
            "floor_rms_over_pinhole_p90": float(np.percentile(ratio, 90, method="higher")) if ratio else None,
            "covered": float(sum(r[f"{prefix}_covered"] * r[f"{prefix}_pixels"] for r in done) / pixels)
            if pixels else None,
        }
    radial = [r for r in these if "radial_corners" in r]
    fitted = [r for r in radial if r["radial_fitted"]]
    pin_corners = {r["scene"]: r.get("corners", 0) for r in rows if r["k1"] == 0}
    error = np.array([r["radial_k1"] - k1 for r in fitted])
    z = [abs(r["radial_k1"] - k1) / r["radial_k1_std"] for r in fitted if r["radial_k1_std"]]
    out["radial"].update({
        "refused": len(these) - len(radial),
        "fitted": float(len(fitted) / len(radial)) if radial else None,
        "moved": sum(bool(r.get("radial_moved")) for r in fitted),
        "corners_vs_pinhole": float(sum(r["radial_corners"] for r in radial)
                                    / sum(pin_corners[r["scene"]] for r in radial)) if radial else None,
        "k1_error_median": float(np.median(np.abs(error))) if len(error) else None,
        "k1_within_2_std": float(np.mean(np.array(z) <= 2.0)) if z else None,
    })
    return out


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
            "floor": summarize_floor(rows, k1),
        }
    return out


def fmt(value, spec):
    """A number in the table, or a dash where there is none."""
    return format(value, spec) if value is not None else format("-", f">{spec.split('.')[0]}")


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
    lines += ["", "floor error over the pinhole render's fit (median, p90), coverage of the stated 95% radius:",
              f"{'k1':>6} {'pinhole fit: median':>19} {'p90':>6} {'covered':>7} {'wrong':>5}   "
              f"{'lens=radial: median':>19} {'p90':>6} {'covered':>7} {'wrong':>5} {'refused':>7} "
              f"{'corners':>7} {'fitted':>6} {'moved':>5} {'|dk1|':>8} {'in 2 std':>8}"]
    for k1, s in summary.items():
        a, b = s["floor"]["pinhole"], s["floor"]["radial"]
        lines.append(
            f"{float(k1):>+6.2f} {fmt(a['floor_rms_over_pinhole_median'], '19.3f')} "
            f"{fmt(a['floor_rms_over_pinhole_p90'], '6.2f')} {fmt(a['covered'], '7.3f')} {a['wrong_index']:>5}   "
            f"{fmt(b['floor_rms_over_pinhole_median'], '19.3f')} {fmt(b['floor_rms_over_pinhole_p90'], '6.2f')} "
            f"{fmt(b['covered'], '7.3f')} {b['wrong_index']:>5} {b['refused']:>7} "
            f"{fmt(b['corners_vs_pinhole'], '7.3f')} {fmt(b['fitted'], '6.3f')} {b['moved']:>5} "
            f"{fmt(b['k1_error_median'], '8.5f')} "
            f"{fmt(b['k1_within_2_std'], '8.3f')}")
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
