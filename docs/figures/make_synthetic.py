"""Draw the figures of docs/synthetic.md under docs/figures/synthetic/.

Run from the repository root: python docs/figures/make_synthetic.py

- patterns.jpg: one render of each pattern (rows) at each difficulty (columns), the
  first 12 scenes of floorcal.synthetic.scene_suite(), 640 x 480 px each;
- truth.jpg: a hard scene with its ground truth drawn over it.
"""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from floorcal.plotting import plot_render
from floorcal.synthetic import DIFFICULTIES, PATTERNS, render, scene_suite

OUT = Path(__file__).with_name("synthetic")
OUT.mkdir(exist_ok=True)
JPEG = {"quality": 82}

suite = {(kw["pattern"], kw["difficulty"]): (name, kw) for name, kw in scene_suite(12)}
fig, axes = plt.subplots(len(PATTERNS), len(DIFFICULTIES), figsize=(9.6, 10.0))
for row, pattern in enumerate(PATTERNS):
    for col, difficulty in enumerate(DIFFICULTIES):
        name, kwargs = suite[(pattern, difficulty)]
        r = render(**kwargs)
        ax = axes[row, col]
        ax.imshow(r.image, interpolation="antialiased")
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(f"{pattern}, {r.spacing:g} cm, {difficulty}", fontsize=9)
fig.tight_layout()
fig.savefig(OUT / "patterns.jpg", dpi=100, pil_kwargs=JPEG)
print(f"wrote {OUT / 'patterns.jpg'}")

name, kwargs = suite[("tiles", "hard")]
r = render(**kwargs)
fig = plot_render(r, title=f"{name}: the ground truth")
fig.set_size_inches(8.0, 6.2)
fig.tight_layout()
fig.savefig(OUT / "truth.jpg", dpi=100, pil_kwargs=JPEG)
print(f"wrote {OUT / 'truth.jpg'}")
