"""Draw the figures of docs/calibrate.md: floorcal fit on the bundled tiles photo.

Run from the repository root: python docs/figures/make_calibrate.py
"""

from pathlib import Path

import matplotlib.pyplot as plt

from floorcal import calibrate_image
from floorcal.datasets import data_path
from floorcal.images import read_image
from floorcal.plotting import plot_birdseye, plot_calibration_overlay, plot_uncertainty_field

OUT = Path(__file__).with_name("calibrate")
OUT.mkdir(exist_ok=True)
path = data_path("examples", "tiles.jpg")
image = read_image(path)
calibration = calibrate_image(image, "30cm", source=str(path))
top, per_pixel, extent = calibration.birdseye(image, size_px=500)
# Photos as JPEG (a tenth of the PNG's size), the contour plot as PNG.
figures = {
    "overlay.jpg": plot_calibration_overlay(image, calibration),
    "uncertainty.png": plot_uncertainty_field(calibration.uncertainty_field(), calibration.fit, unit="cm"),
    "birdseye.jpg": plot_birdseye(top, per_pixel, extent, unit="cm"),
}
for name, figure in figures.items():
    options = {"pil_kwargs": {"quality": 85}} if name.endswith(".jpg") else {}
    figure.savefig(OUT / name, dpi=80, **options)
    plt.close(figure)
    print(f"wrote {OUT / name}")
