"""``floorcal bounds``: worst-case floor errors of a four-point calibration (the paper's error field)."""

from __future__ import annotations

from ._common import VertexHelpFormatter, parse_frame, parse_numbers, prepare_out_dir, print_json

EPILOG = """\
vertex order (--quad x0,y0,x1,y1,x2,y2,x3,y3, floor units), the floor points seen at
the corners of the whole frame (they fix the true map):
  0 near-right -> frame corner (P, Q), bottom-right
  1 near-left  -> frame corner (0, Q), bottom-left
  2 far-right  -> frame corner (P, 0), top-right
  3 far-left   -> frame corner (0, 0), top-left

With --rect the calibration uses that rectangle instead, and the floor points of its
corners follow from the full-frame map (the paper's steps 1-4; unlike `floorcal exact
--rect`, --quad stays the frame's). Every calibration coordinate is wrong by +-delta;
sign vector n has bit i set where coordinate i (dx0, dy0, dx1, dy1, dx2, dy2, dx3, dy3)
is negative. An error reported as unbounded means that some perturbed calibration sees
no floor at that pixel (its horizon has moved into the frame).

methods:
  exact     the map solved again for each of the 256 perturbed quadrilaterals
  linear    first-order errors: delta times the L1 norm of each pixel's sensitivities
  box       largest error over the whole box of errors (IPOPT from several starts;
            slow, so the grid defaults to every 16 px)
  majorant  the bound implied by the paper's crude majorant

example (the paper's worked example, 1 cm errors):
  floorcal bounds --frame 176x144 --quad 44,-21,44,22,198,-83,182,34 --delta 1
"""

FILES = ["error_field.npz", "error_field.png", "error_histogram.png"]


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "bounds",
        help="worst-case floor errors of a four-point calibration, per pixel",
        description="For calibration coordinates each wrong by +-delta, the largest floor-coordinate\n"
        "error |dx|, |dy| of every pixel (the paper's MaxErX, MaxErY), and the sign vector\n"
        "attaining it.",
        epilog=EPILOG,
        formatter_class=VertexHelpFormatter,
    )
    parser.add_argument("--frame", required=True, metavar="PxQ",
                        help="frame width x height in pixels, e.g. 176x144")
    parser.add_argument("--quad", required=True, metavar="x0,y0,...,x3,y3",
                        help="the 8 floor coordinates of vertices 0..3 of the full frame")
    parser.add_argument("--delta", default="1", metavar="SIZE",
                        help="size of every coordinate's error, in --unit (e.g. 1) or with its "
                        "own unit (e.g. 5mm); default: 1")
    parser.add_argument("--unit", default="cm", help="floor unit of --quad and of the results "
                        "(default: cm)")
    parser.add_argument("--rect", metavar="p3,q3,p0,q0",
                        help="calibrate on this rectangle of the frame: top-left (p3, q3) and "
                        "bottom-right (p0, q0) corners, pixels (default: the whole frame)")
    parser.add_argument("--method", default="exact", choices=("exact", "linear", "box", "majorant"),
                        help="how the worst case is found (default: exact; see below)")
    parser.add_argument("--step", type=float, metavar="PX",
                        help="grid spacing in pixels (default: 1, or 16 for --method box)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the box method's random starts")
    parser.add_argument("--out", metavar="DIR",
                        help="write the field (error_field.npz) and figures (PNG) into DIR")
    parser.add_argument("--force", action="store_true", help="overwrite files in --out")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.set_defaults(run=run)


def _delta(text: str, unit: str) -> float:
    """--delta as a number in `unit`: "1" or a length such as "5mm"."""
    from ..errors import InputError
    from ..units import METRES_PER_UNIT, parse_length

    try:
        value = float(text)
    except ValueError:
        length = parse_length(text)
        value = length.metres / METRES_PER_UNIT[unit]
    if not value > 0 or value == float("inf"):
        raise InputError(f"--delta must be a positive size, got {text!r}")
    return value


def _format(value: float, unit: str) -> str:
    return f"{value:.4g} {unit}"


def run(args) -> int:
    import numpy as np

    from ..bounds import error_field
    from ..units import check_unit

    unit = check_unit(args.unit)
    frame = parse_frame(args.frame)
    quad = np.reshape(parse_numbers(args.quad, 8, "--quad"), (4, 2))
    rect = None if args.rect is None else tuple(parse_numbers(args.rect, 4, "--rect"))
    delta = _delta(args.delta, unit)
    step = args.step if args.step is not None else (16.0 if args.method == "box" else 1.0)
    out = prepare_out_dir(args.out, FILES, args.force)
    field = error_field(quad, frame, delta=delta, rect=rect, method=args.method, step=step, unit=unit,
                        rng=args.seed)
    summary = field.summary()
    summary["step"] = step
    if out is not None:
        _write(field, out)
        summary["files"] = [str(out / name) for name in FILES]
    if args.json:
        print_json(summary)
        return 0
    p3, q3, p0, q0 = field.rect
    nq, npix = field.grid.shape[:2]
    print(f"worst-case floor errors for calibration errors of +-{_format(delta, unit)} "
          f"(method {field.method})")
    print(f"frame {frame[0]:g} x {frame[1]:g} px, calibration rectangle ({p3:g}, {q3:g})-({p0:g}, {q0:g}), "
          f"grid every {step:g} px ({npix} x {nq} pixels)")
    for c in ("x", "y"):
        p, q = summary[f"argmax_pixel_{c}"]
        vector = summary[f"worst_vector_{c}"]
        by = f", sign vector {vector}" if vector >= 0 else ""
        if summary[f"max_error_{c}"] is None:
            print(f"  max |d{c}| unbounded (first at pixel ({p:g}, {q:g})); largest finite "
                  f"{_format(summary[f'max_finite_error_{c}'], unit)}")
        else:
            print(f"  max |d{c}| = {_format(summary[f'max_error_{c}'], unit)} at pixel ({p:g}, {q:g}){by}")
    ex, ey = summary["center_error"]
    print(f"  at the frame centre ({frame[0] / 2:g}, {frame[1] / 2:g}): |dx| = {_format(ex, unit)}, "
          f"|dy| = {_format(ey, unit)}")
    if summary["unbounded_fraction"] > 0:
        print(f"  no finite bound at {100 * summary['unbounded_fraction']:.1f}% of the pixels: some "
              "perturbed calibration puts the horizon into the frame")
    for c in ("x", "y"):
        s = summary[f"summary_{c}"]
        largest = "unbounded" if s["max_error"] is None else _format(s["max_error"], unit)
        print(f"  lower 80% of the frame, |d{c}|: max {largest}, median {_format(s['median_error'], unit)}; "
              f"{100 * s['area_below']:.0f}% of the frame below {_format(summary['threshold'], unit)}")
    if field.method == "box":
        notes = field.notes
        print(f"  box: {notes['box_exceeds']} of {2 * notes['box_pixels']} pixel coordinates beat the best "
              f"vertex (largest excess {_format(notes['box_largest_excess'], unit)}); at "
              f"{notes['box_pixels_certified']} of {notes['box_pixels']} pixels every vertex sees the floor, "
              "which proves the vertex maximum is the box maximum")
    if out is not None:
        print(f"wrote {', '.join(summary['files'])}")
    return 0


def _write(field, out) -> None:
    import json

    import numpy as np

    from ..plotting import plot_error_field, plot_error_histograms

    meta = {k: v for k, v in field.summary().items() if not k.startswith("summary")}
    np.savez_compressed(
        out / "error_field.npz", grid=field.grid, max_dx=field.max_dx, max_dy=field.max_dy,
        worst_vector_x=field.worst_vector_x, worst_vector_y=field.worst_vector_y,
        quad=field.quad, calibration_quad=field.calibration_quad, rect=np.array(field.rect),
        meta=json.dumps(meta),
    )  # fmt: skip
    figure = plot_error_field(field)
    figure.savefig(out / "error_field.png", dpi=90)
    figure = plot_error_histograms(field)
    figure.savefig(out / "error_histogram.png", dpi=90)
