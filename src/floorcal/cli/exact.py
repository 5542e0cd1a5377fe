"""``floorcal exact``: the paper's exact map from the four floor vertices of the frame."""

from __future__ import annotations

from ._common import VertexHelpFormatter, parse_frame, parse_numbers, print_json

EPILOG = """\
vertex order (--quad x0,y0,x1,y1,x2,y2,x3,y3, floor units):
  0 near-right -> frame corner (P, Q), bottom-right      or (p0, q0) of --rect
  1 near-left  -> frame corner (0, Q), bottom-left       or (p3, q0)
  2 far-right  -> frame corner (P, 0), top-right         or (p0, q3)
  3 far-left   -> frame corner (0, 0), top-left          or (p3, q3)

example (the paper's worked example, cm):
  floorcal exact --frame 176x144 --quad 44,-21,44,22,198,-83,182,34
"""


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "exact",
        help="the exact map from four floor vertices (the paper's closed form)",
        description="Solve the 8 parameters exactly from the floor points seen at the four "
        "corners of the frame, or of a calibration rectangle inside it.",
        epilog=EPILOG,
        formatter_class=VertexHelpFormatter,
    )
    parser.add_argument("--frame", required=True, metavar="PxQ",
                        help="frame width x height in pixels, e.g. 176x144")
    parser.add_argument("--quad", required=True, metavar="x0,y0,...,x3,y3",
                        help="the 8 floor coordinates of vertices 0..3 (order below)")
    parser.add_argument("--rect", metavar="p3,q3,p0,q0",
                        help="calibrate on this rectangle of the frame instead of the whole "
                        "frame: top-left (p3, q3) and bottom-right (p0, q0) corners, pixels")
    parser.add_argument("--unit", default="cm", help="floor unit of --quad (default: cm)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.set_defaults(run=run)


def run(args) -> int:
    import numpy as np

    from ..errors import InputError
    from ..exact import exact_map, rectangle_corners
    from ..report import format_map, map_summary
    from ..units import check_unit

    unit = check_unit(args.unit)
    frame = parse_frame(args.frame)
    quad = np.reshape(parse_numbers(args.quad, 8, "--quad"), (4, 2))
    if args.rect is None:
        rect = (0.0, 0.0, *frame)
    else:
        rect = tuple(parse_numbers(args.rect, 4, "--rect"))
        p3, q3, p0, q0 = rect
        if not (0 <= p3 < p0 <= frame[0] and 0 <= q3 < q0 <= frame[1]):
            raise InputError(
                f"--rect {args.rect} must lie inside the frame 0..{frame[0]:g} x 0..{frame[1]:g} "
                "with p3 < p0 and q3 < q0"
            )
    H = exact_map(quad, rect=rect)

    if args.json:
        print_json({**map_summary(H, unit), "frame": list(frame), "rect": list(rect),
                    "quad": quad.tolist()})
        return 0
    corners = rectangle_corners(rect)
    print(f"exact map: floor ({unit}) -> image (px), frame {frame[0]:g} x {frame[1]:g} px, "
          f"calibration rectangle ({rect[0]:g}, {rect[1]:g})-({rect[2]:g}, {rect[3]:g})")
    roles = ("near-right", "near-left", "far-right", "far-left")
    for k, ((x, y), (p, q)) in enumerate(zip(quad, corners)):
        print(f"  vertex {k} {roles[k]:<10} ({x:g}, {y:g}) {unit} -> ({p:g}, {q:g}) px")
    print(format_map(H, unit, frame=frame))
    return 0

