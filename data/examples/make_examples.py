"""Regenerate the bundled example photos and their ground truth, bit for bit.

    python data/examples/make_examples.py           # rewrite the files
    python data/examples/make_examples.py --check   # compare with the files, change nothing

Each example is a 640 x 480 phone-quality render ("moderate": sensor noise, defocus,
uneven light, JPEG quality 90) of a floor seen from a fixed pose with a fixed seed; the
JSON beside each image is its exact ground truth (see floorcal.synthetic.Render).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

from floorcal.synthetic import Camera, Render, render

HERE = Path(__file__).resolve().parent

# name: (pattern, spacing in cm, camera pose, seed, options)
EXAMPLES = {
    # 30 cm tiles seen by a phone held at chest height, a wall ahead.
    "tiles": (
        "tiles",
        30.0,
        dict(height=135.0, pitch_deg=48.0, yaw_deg=17.0, roll_deg=-2.0, x=11.0, y=-7.0),
        7,
        dict(wall=320.0, furniture=0, rug=False),
    ),
    # 20 cm chessboard parquet, a chair's legs in view.
    "parquet": (
        "parquet",
        20.0,
        dict(height=120.0, pitch_deg=55.0, yaw_deg=-31.0, roll_deg=1.5, x=4.0, y=9.0),
        3,
        dict(wall=None, furniture=1, rug=False),
    ),
    # A board of 9 x 7 squares of 4 cm lying on another floor, all in view.
    "checkerboard": (
        "checkerboard",
        4.0,
        dict(height=95.0, pitch_deg=58.0, yaw_deg=12.0, roll_deg=-3.0, x=1.0, y=2.5),
        5,
        dict(wall=None, furniture=0, board={"squares": [9, 7], "origin": [10, 0]}),
    ),
    # 15 cm planks with staggered joints: no grid, floorcal must refuse.
    "planks": (
        "planks",
        15.0,
        dict(height=130.0, pitch_deg=50.0, yaw_deg=8.0, roll_deg=0.5, x=0.0, y=4.0),
        2,
        dict(wall=380.0, furniture=0, rug=False),
    ),
}
SIZE = (640, 480)
FOCAL_PX = 500.0  # a 65 degree horizontal field of view


def make(name: str) -> Render:
    pattern, spacing, pose, seed, options = EXAMPLES[name]
    camera = Camera(focal_px=FOCAL_PX, size=SIZE, **pose)
    return render(camera, pattern, spacing, unit="cm", difficulty="moderate", seed=seed, **options)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--check", action="store_true", help="compare with the bundled files instead of writing"
    )
    args = parser.parse_args(argv)
    status = 0
    for name in EXAMPLES:
        r = make(name)
        path = HERE / f"{name}.jpg"
        if args.check:
            with tempfile.TemporaryDirectory() as tmp:
                fresh = Path(tmp) / path.name
                r.save(fresh)
                same = (
                    fresh.read_bytes() == path.read_bytes()
                    and fresh.with_suffix(".json").read_text()
                    == path.with_suffix(".json").read_text()
                )
            print(f"{name}: {'identical' if same else 'DIFFERENT'}")
            status |= not same
        else:
            r.save(path, overwrite=True)
            print(
                f"{path.name}: {path.stat().st_size / 1024:.0f} KB, {len(r.corners_pq)} corners, "
                f"{int(np.sum(r.visible))} visible, {int(np.sum(r.occluded))} occluded"
            )
    return status


if __name__ == "__main__":
    sys.exit(main())
