"""Draw the detection overlays of docs/detection.md: one render of each grid pattern.

Run from the repository root: python docs/figures/make_detection.py
Writes docs/figures/detection/{checkerboard,tiles,parquet}.png.
"""

from __future__ import annotations

from pathlib import Path

from floorcal import detect_grid
from floorcal.plotting import plot_grid_corners
from floorcal.synthetic import Camera, render

OUT = Path(__file__).with_name("detection")

# (pattern, spacing cm, camera height cm, pitch deg, yaw deg, render seed): the scenes
# of tests/test_corners.py, moderate difficulty (a decent phone photo).
SCENES = [
    ("checkerboard", 4.0, 120.0, 55.0, 5.0, 3),
    ("tiles", 30.0, 140.0, 45.0, 25.0, 5),
    ("parquet", 25.0, 110.0, 50.0, 10.0, 2),
]


def main() -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    for pattern, spacing, height, pitch, yaw, seed in SCENES:
        camera = Camera(height=height, pitch_deg=pitch, focal_px=480.0, size=(640, 480),
                        yaw_deg=yaw, roll_deg=2.0, x=7.0, y=11.0)
        r = render(camera, pattern, spacing, difficulty="moderate", seed=seed)
        corners = detect_grid(r.image)
        fig = plot_grid_corners(r.image, corners, truth_pq=r.corners_pq[r.visible], label_every=2,
                                title=f"{pattern} (moderate): {len(corners)} corners, "
                                      f"{r.visible.sum()} visible in the truth")
        fig.savefig(OUT / f"{pattern}.png", dpi=60, bbox_inches="tight")
        print(f"wrote {OUT / f'{pattern}.png'}")


if __name__ == "__main__":
    main()
