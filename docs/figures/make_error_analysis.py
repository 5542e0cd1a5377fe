"""Draw the figures of docs/error_analysis.md and print (and save) the numbers it quotes.

Run from the repository root: python docs/figures/make_error_analysis.py
Writes PNGs and numbers.json into docs/figures/error_analysis/.
"""

import json
from pathlib import Path

import numpy as np

from floorcal import box_worst_case, error_field, first_order_variations, majorant, rectangle_scan, sign_vectors
from floorcal import worked_example
from floorcal.fields import frame_grid
from floorcal.plotting import plot_error_field, plot_error_histograms, plot_rectangle_scan

OUT = Path(__file__).with_name("error_analysis")
DPI = 90
# The calibration rectangles of the docs page (pixels p3, q3, p0, q0).
RECTANGLES = {
    "quarter_centre": (66.0, 54.0, 110.0, 90.0),  # 1/4 of the width and height, centred
    "half_centre": (44.0, 36.0, 132.0, 108.0),  # 1/2 x 1/2, centred
    "bottom_strip": (0.0, 100.0, 176.0, 144.0),  # full width, the nearest 44 rows
}

example = worked_example()
quad, frame = example.quad, example.frame
numbers = {}


def save(figure, name):
    figure.savefig(OUT / f"{name}.png", dpi=DPI)
    print(f"wrote {OUT / name}.png")


def describe(field):
    s = field.summary()
    keep = ("max_error_x", "max_error_y", "max_finite_error_x", "max_finite_error_y", "argmax_pixel_x",
            "argmax_pixel_y", "worst_vector_x", "worst_vector_y", "center_error", "unbounded_fraction")
    return {k: s[k] for k in keep} | {"median_lower80": [s["summary_x"]["median_error"], s["summary_y"]["median_error"]]}


# The majorant and the first-order variations of the widening vector.
m = majorant(quad, frame, 1.0)
v = first_order_variations(quad, frame, sign_vectors()[[39, 216]])
numbers["majorant"] = {"D": m.D, "D_tight": m.D_tight, "R": m.R, "coefficient_bounds": m.coefficient_bounds.tolist()}
all_vectors = first_order_variations(quad, frame, sign_vectors())
numbers["largest_first_order_dcoefficients"] = np.abs(all_vectors.dcoefficients).max(axis=0).tolist()
numbers["widening"] = {name: getattr(v, name).tolist() for name in ("dC013", "dC021", "dC032", "dC132", "dznam")}

# Full-frame calibration: exact, linear, majorant.
fields = {method: error_field(quad, frame, method=method) for method in ("exact", "linear", "majorant")}
for method, field in fields.items():
    numbers[f"full_frame_{method}"] = describe(field)
numbers["exact_minus_linear_max"] = [float(np.max(fields["exact"].max_dx - fields["linear"].max_dx)),
                                     float(np.max(fields["exact"].max_dy - fields["linear"].max_dy))]
save(plot_error_field(fields["exact"]), "full_frame_exact")
save(plot_error_histograms(fields["exact"]), "full_frame_histogram")
save(plot_error_field(fields["linear"]), "full_frame_linear")
save(plot_error_field(fields["majorant"]), "full_frame_majorant")

# Calibration rectangles.
for name, rect in RECTANGLES.items():
    field = error_field(quad, frame, rect=rect)
    numbers[f"rect_{name}"] = {"rect": list(rect)} | describe(field)
    save(plot_error_field(field), f"rect_{name}")
    if name == "quarter_centre":
        save(plot_error_histograms(field), f"rect_{name}_histogram")

# The scan over sizes and places.
scan = rectangle_scan(quad, frame, fractions=(1.0, 0.75, 0.5, 0.25), positions=3)
numbers["scan"] = [
    {"layout": layout.tolist(), "rect": rect.tolist(), "max_error": [None if not np.isfinite(e) else e for e in worst],
     "center_error": centre.tolist(), "unbounded_fraction": float(u)}
    for layout, rect, worst, centre, u in zip(scan.layout, scan.rects, scan.max_error.tolist(),
                                               scan.center_error, scan.unbounded_fraction)
]
save(plot_rectangle_scan(scan), "rectangle_scan")

# Beyond the paper: the box, on a coarse grid of the full frame and of the small rectangle.
for name, rect in (("full_frame", None), ("quarter_centre", RECTANGLES["quarter_centre"])):
    pixels = frame_grid(frame, 16.0).reshape(-1, 2)
    box = box_worst_case(quad, frame, pixels, rect=rect, rng=2007)
    bounded = box.certified
    numbers[f"box_{name}"] = {
        "pixels": int(len(pixels)), "certified": int(bounded.sum()),
        "beats_vertex": int((~box.at_vertex).sum()),
        "largest_excess": float(box.excess[bounded].max(initial=0.0)),
        "largest_relative_excess": float((box.excess[bounded] / box.vertex_max[bounded]).max(initial=0.0)),
    }
    if rect is not None:
        save(plot_error_field(error_field(quad, frame, rect=rect), box=box), f"box_{name}")



def rounded(value):
    """Six significant digits: what the page quotes, without rounding noise in the diffs."""
    if isinstance(value, float):
        return float(f"{value:.6g}")
    if isinstance(value, dict):
        return {k: rounded(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [rounded(v) for v in value]
    return value


numbers = rounded(numbers)
(OUT / "numbers.json").write_text(json.dumps(numbers, indent=1) + "\n")
print(json.dumps({k: v for k, v in numbers.items() if k != "scan"}, indent=1))
