"""Draw docs/figures/conventions.png: the worked example's floor quadrilateral and frame.

Run from the repository root: python docs/figures/make_conventions.py
"""

from pathlib import Path

from floorcal import exact_map, worked_example
from floorcal.plotting import plot_conventions

example = worked_example()
H = exact_map(example.quad, frame=example.frame)
figure = plot_conventions(H, example.quad, example.frame, unit=example.unit)
out = Path(__file__).with_name("conventions.png")
figure.savefig(out, dpi=110)
print(f"wrote {out}")
