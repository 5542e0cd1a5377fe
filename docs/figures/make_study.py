"""Draw the figures of docs/study_exact_vs_lsq.md into docs/figures/study/.

Run from the repository root: python docs/figures/make_study.py
(the numbers come from the same functions as benchmarks/study_exact_vs_lsq.py).
"""

import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "benchmarks"))
from study_exact_vs_lsq import (  # noqa: E402
    RESULTS,
    exact_fields,
    frame_corners,
    grid_field,
    patch,
    random_camera,
    whole_grid,
)

from floorcal import exact_map, worked_example  # noqa: E402
from floorcal.plotting import plot_error_growth, plot_study_panels  # noqa: E402

OUT = Path(__file__).with_name("study")
OUT.mkdir(exist_ok=True)
DPI = 90
LABEL = "floor error, worse coordinate"


def save(figure, name):
    figure.savefig(OUT / name, dpi=DPI)
    print(f"wrote {OUT / name}")


example = worked_example()
frame = tuple(float(v) for v in example.frame)
H = exact_map(example.quad, frame=frame)
worst, statistical, grid, quad = exact_fields(H, frame, step=1.0)
corners = frame_corners(frame)
grids = {s: whole_grid(H, frame, s) for s in (30.0, 15.0, 7.5)}

save(plot_study_panels(
    [worst, statistical, grid_field(H, frame, grids[30.0], grid), grid_field(H, frame, grids[15.0], grid)],
    grid, frame,
    ["4 frame corners: worst case, 1 cm errors", "4 frame corners: 95% bound, 1 cm errors",
     f"least squares, 30 cm grid ({len(grids[30.0])} points)",
     f"least squares, 15 cm grid ({len(grids[15.0])} points)"],
    [corners, corners, H.to_image(grids[30.0]), H.to_image(grids[15.0])], label=LABEL, H=H),
    "exact_vs_lsq.png")

patches = {"3x3 patch, 15 cm": patch(H, frame, 15.0, 3), "5x5 patch, 7.5 cm": patch(H, frame, 7.5, 5)}
save(plot_study_panels(
    [statistical] + [grid_field(H, frame, xy, grid) for xy in patches.values()]
    + [grid_field(H, frame, grids[30.0], grid)],
    grid, frame,
    ["4 frame corners: 95% bound"] + [f"{name} ({len(xy)} points)" for name, xy in patches.items()]
    + [f"whole 30 cm grid ({len(grids[30.0])} points)"],
    [corners] + [H.to_image(xy) for xy in patches.values()] + [H.to_image(grids[30.0])],
    label=LABEL, H=H),
    "spread.png")

if RESULTS.exists():
    study = json.loads(RESULTS.read_text())
    rows = [r for r in study["worked_example"]["rows"] if "spacing" in r]
    exact = {r["kind"]: r for r in study["worked_example"]["rows"] if "spacing" not in r}
    references = {
        "4 frame corners, worst case (paper)": (exact["exact worst case"]["max_error"],
                                                exact["exact worst case"]["center_error"]),
        "4 frame corners, 95% bound": (exact["exact statistical"]["max_error"],
                                       exact["exact statistical"]["center_error"]),
    }
    save(plot_error_growth(rows, references), "growth.png")
else:
    print(f"{RESULTS} not found: run benchmarks/study_exact_vs_lsq.py first for growth.png")

rng = np.random.default_rng(5)
H2, frame2 = random_camera(rng)
worst2, statistical2, grid2, _ = exact_fields(H2, frame2, step=4.0)
grid30 = whole_grid(H2, frame2, 30.0)
patch15 = patch(H2, frame2, 15.0, 3)
corners2 = frame_corners(frame2)
save(plot_study_panels(
    [statistical2, grid_field(H2, frame2, grid30, grid2), grid_field(H2, frame2, patch15, grid2)],
    grid2, frame2,
    ["4 frame corners: 95% bound, 1 cm errors", f"whole 30 cm grid ({len(grid30)} points)",
     "3x3 patch, 15 cm (9 points)"],
    [corners2, H2.to_image(grid30), H2.to_image(patch15)], label=LABEL, H=H2),
    "random_camera.png")
