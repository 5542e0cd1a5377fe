"""Grid-corner detection: floorcal.detect_grid beside OpenCV's checkerboard detectors.

On the seeded renders of floorcal.synthetic.scene_suite (patterns x difficulty x poses),
in the same process: floorcal.detect_grid, cv2.findChessboardCornersSB, and
cv2.findChessboardCorners followed by cv2.cornerSubPix. For every image and method:

- found: the fraction of the visible corners (Render.visible: on the floor, not
  occluded, grid lines at least 3 px apart) that a detection matches with the right
  index;
- wrong: detections that are not, under the single best alignment of the detector's
  lattice to the truth's (one of the 8 axis permutations / sign flips, plus a
  translation, fitted once per image), within MATCH_PX of the exact image of the lattice
  point their index names (any lattice point: a board's border corner found with its
  right index is a right correspondence, though the truth lists inner corners only);
  of them, wrong_index counts those nearer the image of another lattice point (a wrong
  index), the rest are right indices located more than MATCH_PX off;
- found_integrated: the same share of the corners an ideal line detector resolves: on
  the floor and unoccluded (the geometric test below), each line's contrast over the
  noise per pixel (Render's contrast_sigmas) times the square root of the pixels along
  one cell of it (a matched filter along the line, with independent pixel noise) at
  least INTEGRATED_SIGMAS, and no occluder's or frame's edge within 3 PSF widths.
  Render.visible asks 3 sigmas of every pixel: a detector that integrates along its lines
  (floorcal does) resolves corners it calls unresolved;
- found_geometric: the same share of the corners that pass the geometric test only
  (synthetic.ground_truth(...)["visible_geometric"]: on the floor, unoccluded, grid
  lines 3 px apart, whether or not the photo resolves them); right_not_visible: right
  detections of listed corners that Render.visible calls unresolved;
- rms: the RMS pixel error of the correct detections;
- time per image (median of --repeats runs for floorcal; one run for OpenCV).

With --photos K, each scene is photographed K times, the first as rendered and the
others with new sensor noise (render(..., noise_seed=1000 * seed + k), as
bench_calibrate does; a noise-free render once): every photo is a row, and the totals
are over all photos. One draw of the noise can make a scene look easier or harder than
it is.

OpenCV's detectors need the inner-corner count of a board. For printed boards the true
count is given (a user knows their board). A floor has no board size: the sizes tried
are the largest rectangle of lattice corners fully visible in the truth, then 7x5, 5x4,
4x3 and 3x3 (the sizes a user would try); the first that is found counts.

Planks (no lattice) must be refused: floorcal raises CornerDetectionError; OpenCV's
"found" flag is reported.

A few 12 MP renders (4000 x 3000) of the same scenes time detection at full size.

Run from the repository root: python benchmarks/bench_detect.py [--scenes 60] [--big 4]
[--only parquet] (a subset of the scenes, for quick checks)
Writes benchmarks/results/bench_detect.json. The machine is shared: timings are noisy,
medians are reported.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

RESULTS = Path(__file__).with_name("results") / "bench_detect.json"
# A detected corner matches a true one within this distance (px at 640 px width, scaled
# with the image's width): far beyond the localization error of a right match, far below
# the spacing of resolvable corners.
MATCH_PX = 3.0
MATCH_WIDTH_PX = 640.0
# An ideal detector sees a line whose contrast, integrated along one cell, stands this
# many noise sigmas above the noise (Rose's criterion for a signal among many places).
INTEGRATED_SIGMAS = 5.0


def integrated_visible(truth: dict) -> np.ndarray:
    """The corners an ideal line detector resolves (see found_integrated above)."""
    length = np.maximum(truth["step_px"], 0.0)
    snr = np.where(np.isfinite(truth["contrast_sigmas"]), truth["contrast_sigmas"], 0.0) * np.sqrt(length)
    clear = truth["clearance_px"] >= 3.0 * np.nan_to_num(truth["psf_px"], nan=np.inf)
    return truth["visible_geometric"] & (snr >= INTEGRATED_SIGMAS) & clear


def match_px(render) -> float:
    """MATCH_PX scaled to the render's width (a 12 MP render's cells are 6x larger)."""
    return MATCH_PX * max(1.0, render.camera.size[0] / MATCH_WIDTH_PX)
# The 8 symmetries of the square lattice: axis permutations and sign flips.
SYMMETRIES = [np.array(m) for m in (
    [[1, 0], [0, 1]], [[0, 1], [1, 0]], [[-1, 0], [0, 1]], [[0, -1], [1, 0]],
    [[1, 0], [0, -1]], [[0, 1], [-1, 0]], [[-1, 0], [0, -1]], [[0, -1], [-1, 0]],
)]


def align(det_ij, det_pq, true_ij, true_pq, tol_px=MATCH_PX):
    """The best alignment truth_ij = S @ det_ij + t, and the detections it makes right.

    Detections are first paired with the true corner nearest in the image (within
    tol_px); each pair votes for a (S, t); the (S, t) with most votes is the one
    alignment for the whole image. A detection is correct when the true corner at
    S @ ij + t exists and lies within tol_px of it.

    Returns (S, t, correct (N,) bool, truth index (N,) int, -1 where none).
    """
    from scipy.spatial import cKDTree

    det_ij, det_pq = np.asarray(det_ij, int), np.asarray(det_pq, float)
    n = len(det_ij)
    if n == 0 or len(true_ij) == 0:
        return np.eye(2, dtype=int), np.zeros(2, int), np.zeros(n, bool), np.full(n, -1)
    dist, near = cKDTree(true_pq).query(det_pq)
    paired = dist < tol_px
    best = (-1, np.eye(2, dtype=int), np.zeros(2, int))
    for S in SYMMETRIES:
        if not paired.any():
            break
        t = true_ij[near[paired]] - det_ij[paired] @ S.T
        values, counts = np.unique(t, axis=0, return_counts=True)
        k = int(np.argmax(counts))
        if counts[k] > best[0]:
            best = (int(counts[k]), S, values[k])
    _, S, t = best
    lookup = {tuple(v): k for k, v in enumerate(np.asarray(true_ij, int))}
    index = np.array([lookup.get(tuple(v), -1) for v in det_ij @ S.T + t])
    correct = index >= 0
    correct[correct] = np.linalg.norm(det_pq[correct] - true_pq[index[correct]], axis=1) < tol_px
    index[~correct] = -1
    return S, t, correct, index


def score(det_ij, det_pq, render, visible=None):
    """found, wrong, wrong_index, rms (px) and the alignment's symmetry of one detection.

    Each detection is compared with the exact image of the lattice point its aligned
    index names (render.floor_map), listed in the truth or not; `found` is the share of
    the truth's `visible` corners (default render.visible) that right detections hit."""
    tol = match_px(render)
    visible = np.flatnonzero(render.visible if visible is None else visible)
    det_ij, det_pq = np.asarray(det_ij, int), np.asarray(det_pq, float)
    S, t, _, _ = align(det_ij, det_pq, render.corners_ij, render.corners_pq, tol)
    named = det_ij @ S.T + t
    exact = render.floor_map.to_image(named * render.spacing) if len(named) else np.zeros((0, 2))
    err_all = np.linalg.norm(det_pq - exact, axis=1)
    correct = err_all < tol
    # The lattice point nearest each detection on the floor: another than the named one
    # is a wrong index.
    nearest = np.round(render.floor_map.to_floor(det_pq) / render.spacing).astype(int) if len(det_pq) else named
    wrong_index = ~correct & (nearest != named).any(axis=1)
    lookup = {tuple(v): k for k, v in enumerate(np.asarray(render.corners_ij, int))}
    hit = {lookup.get(tuple(v), -1) for v in named[correct]}
    found = float(np.mean([k in hit for k in visible])) if len(visible) else float("nan")
    listed = np.array([tuple(v) in lookup for v in named], bool) if len(named) else np.zeros(0, bool)
    shown = np.zeros(len(render.corners_ij), bool)
    shown[visible] = True
    hidden = np.array([k >= 0 and not shown[k] for k in (lookup.get(tuple(v), -1) for v in named)], bool)
    err = err_all[correct]
    return {
        "found": found,
        "detected": int(len(det_ij)),
        "wrong": int((~correct).sum()),
        "wrong_index": int(wrong_index.sum()),
        "unlisted_right": int((correct & ~listed).sum()),
        "right_not_visible": int((correct & hidden).sum()),
        "rms_px": float(np.sqrt(np.mean(err**2))) if len(err) else None,
        "errors_px": err,
        "symmetry": S.tolist(),
    }


def largest_visible_rectangle(render):
    """Inner-corner count (cols, rows) of the largest rectangle of visible corners."""
    ij = render.corners_ij[render.visible]
    if len(ij) == 0:
        return None
    lo = ij.min(axis=0)
    grid = np.zeros(tuple(ij.max(axis=0) - lo + 1), bool)
    grid[tuple((ij - lo).T)] = True
    best, size = 0, None
    rows, cols = grid.shape
    heights = np.zeros(cols, int)
    for r in range(rows):  # largest rectangle in a histogram, row by row
        heights = np.where(grid[r], heights + 1, 0)
        for c0 in range(cols):
            h = heights[c0]
            for c1 in range(c0, cols):
                h = min(h, heights[c1])
                if h == 0:
                    break
                area = h * (c1 - c0 + 1)
                if area > best:
                    best, size = area, (int(c1 - c0 + 1), int(h))
    return size


def opencv_sizes(render):
    if render.pattern == "checkerboard":
        nx, ny = render.options["board"]["squares"]
        return [(nx - 1, ny - 1)]
    sizes = []
    rect = largest_visible_rectangle(render) if render.has_lattice else None
    if rect and min(rect) >= 3:
        sizes.append(rect)
    sizes += [(7, 5), (5, 4), (4, 3), (3, 3)]
    out = []
    for s in sizes:
        if s not in out:
            out.append(s)
    return out


def run_opencv(gray, sizes, method):
    """(ij, pq, seconds) of the first size found, or empty arrays."""
    import cv2

    t = time.perf_counter()
    for cols, rows in sizes:
        if method == "sb":
            ok, pts = cv2.findChessboardCornersSB(gray, (cols, rows), flags=cv2.CALIB_CB_EXHAUSTIVE)
        else:
            ok, pts = cv2.findChessboardCorners(gray, (cols, rows),
                                                flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
            if ok:
                pts = cv2.cornerSubPix(gray, pts, (5, 5), (-1, -1),
                                       (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 40, 0.001))
        if ok:
            pq = pts.reshape(-1, 2).astype(float)
            jj, ii = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
            ij = np.column_stack([ii.ravel(), jj.ravel()])  # OpenCV orders row by row
            return ij, pq, time.perf_counter() - t
    return np.zeros((0, 2), int), np.zeros((0, 2)), time.perf_counter() - t


def run_floorcal(image, repeats=1):
    from floorcal import CornerDetectionError, detect_grid

    times, result, error = [], None, None
    for _ in range(repeats):
        t = time.perf_counter()
        try:
            result = detect_grid(image)
        except CornerDetectionError as exc:
            error = str(exc)
        times.append(time.perf_counter() - t)
    return result, error, float(np.median(times))


def run_photo(image, r, row, geometric, integrated, repeats):
    """Score floorcal and OpenCV's two detectors on one photo of render r (row: the
    scene's record, completed and returned); prints one line."""
    import cv2

    gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    result, error, seconds = run_floorcal(image, repeats)
    if result is None:
        fc = {"found": 0.0 if r.has_lattice else None, "detected": 0, "wrong": 0, "wrong_index": 0,
              "rms_px": None, "refused": True, "message": error,
              "found_geometric": 0.0 if r.has_lattice else None,
              "found_integrated": 0.0 if r.has_lattice else None}
    else:
        fc = score(result.grid_ij, result.image_pq, r) if r.has_lattice else {
            "found": None, "detected": len(result), "wrong": len(result), "rms_px": None}
        if r.has_lattice:
            fc["found_geometric"] = score(result.grid_ij, result.image_pq, r, geometric)["found"]
            fc["found_integrated"] = score(result.grid_ij, result.image_pq, r, integrated)["found"]
        fc["refused"] = False
        fc["kind"] = result.kind
        fc["residual_rms_px"] = result.residual_rms_px
        if r.has_lattice and len(result):
            S, t, correct, index = align(result.grid_ij, result.image_pq, r.corners_ij, r.corners_pq)
            e = result.image_pq[correct] - r.corners_pq[index[correct]]
            ci = np.linalg.inv(result.covariance[correct])
            fc["mahalanobis2_median"] = float(np.median(np.einsum("na,nab,nb->n", e, ci, e))) if len(e) else None
    fc["time_s"] = seconds
    row["floorcal"] = fc
    sizes = opencv_sizes(r)
    for method, label in (("sb", "cv2_sb"), ("classic", "cv2_subpix")):
        ij, pq, sec = run_opencv(gray, sizes, method)
        res = score(ij, pq, r) if r.has_lattice else {"found": None, "detected": len(ij), "wrong": len(ij), "rms_px": None}
        res["time_s"] = sec
        res["refused"] = len(ij) == 0
        row[label] = res

    def cell(m):
        x = row[m]
        if x.get("found") is None:
            return f"{'refused' if x['refused'] else 'FOUND A GRID'}"
        rms = "-" if x["rms_px"] is None else f"{x['rms_px']:.3f}"
        return f"{100 * x['found']:5.1f}% w{x['wrong']:<3d} {rms:>6s}px {x['time_s']:.2f}s"

    label = row["scene"] + (f" #{row['photo']}" if row["photo"] else "")
    print(f"{label:28s} {row['visible']:7d} | {cell('floorcal'):>30s} | {cell('cv2_sb'):>22s} | "
          f"{cell('cv2_subpix'):>22s}", flush=True)
    return row


def summarize(rows, key):
    out = {}
    for row in rows:
        out.setdefault(row[key], []).append(row)
    return out


def main(argv=None) -> int:
    from floorcal.synthetic import ground_truth, render, scene_suite

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", type=int, default=60)
    parser.add_argument("--big", type=int, default=4, help="12 MP renders to time")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", default=None, help="results file (default: benchmarks/results/"
                        f"{RESULTS.name}; a partial --only run writes none unless given)")
    parser.add_argument("--seed", type=int, default=0,
                        help="seed of the scene suite: 0 is the suite the detector was tuned on; "
                        "another seed is a held-out suite of new scenes (default: %(default)s)")
    parser.add_argument("--photos", type=int, default=1,
                        help="photos of each scene, each with new sensor noise (default: %(default)s)")
    parser.add_argument("--only", default="", help="run only the scenes whose name contains this "
                        "(e.g. parquet, -moderate); the 12 MP renders are skipped unless --big is given")
    args = parser.parse_args(argv)
    if args.only and "--big" not in (argv if argv is not None else sys.argv):
        args.big = 0
    if args.out is None and not args.only and args.seed == 0:
        args.out = str(RESULTS)

    rows = []
    print(f"{'scene':28s} {'visible':>7s} | {'floorcal':>30s} | {'cv2 SB':>22s} | {'cv2 + subpix':>22s}")
    for name, kwargs in scene_suite(args.scenes, seed=args.seed):
        if args.only not in name:
            continue
        r = render(**kwargs)
        # The geometric visibility (on the floor, unoccluded, lines 3 px apart), beside
        # Render.visible's "resolved by the photo".
        truth = ground_truth(**kwargs)
        geometric = truth["visible_geometric"] if r.has_lattice else r.visible
        integrated = integrated_visible(truth) if r.has_lattice else r.visible
        photos = args.photos if r.options["full_well"] is not None else 1
        for photo in range(photos):
            image = r.image if photo == 0 else render(**kwargs, noise_seed=1000 * int(kwargs["seed"]) + photo).image
            row = {"scene": name, "photo": photo, "pattern": r.pattern, "difficulty": r.difficulty,
                   "visible": int(r.visible.sum()), "visible_geometric": int(geometric.sum()),
                   "visible_integrated": int(integrated.sum()),
                   "size": list(r.camera.size)}
            rows.append(run_photo(image, r, row, geometric, integrated, args.repeats))

    summary = {}
    for pattern, group in summarize(rows, "pattern").items():
        summary[pattern] = {}
        for method in ("floorcal", "cv2_sb", "cv2_subpix"):
            per = {}
            for difficulty, g in [("all", group)] + sorted(summarize(group, "difficulty").items()):
                # (A scene with no visible corner has found NaN: it weighs nothing.)
                found = [x[method]["found"] for x in g if x[method]["found"] is not None and x["visible"]]
                errs = np.concatenate([x[method]["errors_px"] for x in g if "errors_px" in x[method]] or [np.zeros(0)])
                per[difficulty] = {
                    "images": len(g),
                    "found_mean": float(np.mean(found)) if found else None,
                    "found_total": (float(sum(x[method]["found"] * x["visible"] for x in g
                                              if x[method]["found"] is not None and x["visible"])
                                          / max(sum(x["visible"] for x in g), 1)) if found else None),
                    "wrong_total": int(sum(x[method]["wrong"] for x in g)),
                    "wrong_index_total": int(sum(x[method].get("wrong_index", 0) for x in g)),
                    "right_not_visible_total": int(sum(x[method].get("right_not_visible", 0) for x in g)),
                    "refused": int(sum(bool(x[method].get("refused")) for x in g)),
                    **{f"found_total_{v}": (float(sum(x[method][f"found_{v}"] * x[f"visible_{v}"] for x in g
                                                      if x[method].get(f"found_{v}") is not None
                                                      and x[f"visible_{v}"])
                                                  / max(sum(x[f"visible_{v}"] for x in g), 1))
                                            if method == "floorcal" and found else None)
                       for v in ("geometric", "integrated")},
                    "rms_px": float(np.sqrt(np.mean(errs**2))) if len(errs) else None,
                    "median_time_s": float(np.median([x[method]["time_s"] for x in g])),
                }
            summary[pattern][method] = per

    print("\nper pattern (found: share of all visible corners found with the right index; "
          "wrong: detections with a wrong index or > 3 px off)")
    for pattern, methods in summary.items():
        for method, per in methods.items():
            a = per["all"]
            parts = []
            for d, v in per.items():
                if d == "all":
                    continue
                rms = "-" if v["rms_px"] is None else f"{v['rms_px']:.3f}"
                parts.append(f"{d}: {100 * (v['found_total'] or 0):5.1f}% w{v['wrong_total']} rms {rms}")
            line = " ".join(parts)
            geo = "" if a.get("found_total_geometric") is None else (
                f" (integrated {100 * a['found_total_integrated']:5.1f}%, geometric {100 * a['found_total_geometric']:5.1f}%)")
            print(f"{pattern:12s} {method:10s} all {100 * (a['found_total'] or 0):5.1f}%{geo} wrong {a['wrong_total']:3d} (index {a['wrong_index_total']}) "
                  f"refused {a['refused']:2d}/{a['images']} median {a['median_time_s']:.3f}s | {line}")

    big = []
    if args.big:
        suite = scene_suite(max(args.big, 4) if args.big else 4, seed=0, size=(4000, 3000))
        for name, kwargs in suite[: args.big]:
            r = render(**kwargs)
            result, error, seconds = run_floorcal(r.image, args.repeats)
            entry = {"scene": name, "size": [4000, 3000], "time_s": seconds,
                     "corners": 0 if result is None else len(result), "refused": result is None}
            if result is not None and r.has_lattice:
                s = score(result.grid_ij, result.image_pq, r)
                entry.update({"found": s["found"], "wrong": s["wrong"], "wrong_index": s["wrong_index"],
                              "rms_px": s["rms_px"], "match_px": match_px(r)})
            big.append(entry)
            print(f"12 MP {name:28s} {entry['corners']:5d} corners, median {seconds:.2f} s"
                  + ("" if "found" not in entry else f", found {100 * entry['found']:.1f}%, wrong {entry['wrong']} "
                     f"(index {entry['wrong_index']}), rms {entry['rms_px']:.3f} px"))
    small_times = [row["floorcal"]["time_s"] for row in rows]
    out = {
        "description": __doc__.split("\n\n")[0],
        "suite_seed": args.seed,
        "match_px": MATCH_PX,
        "summary": summary,
        "median_time_640x480_s": float(np.median(small_times)) if small_times else None,
        "time_12mp": big,
        "scenes": [{k: ({kk: vv for kk, vv in v.items() if kk != "errors_px"} if isinstance(v, dict) else v)
                    for k, v in row.items()} for row in rows],
    }
    if args.out is None:
        return 0
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1, default=lambda o: None if isinstance(o, float) and not np.isfinite(o) else o) + "\n")
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
