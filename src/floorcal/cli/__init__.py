"""The ``floorcal`` command: a thin layer over the library.

Each subcommand lives in a module of this package with ``add_parser(subparsers)`` and
``run(args) -> int``. Arguments are parsed before the heavy libraries are imported,
so ``--help`` is instant.
"""

from __future__ import annotations

import os
import sys

from ..errors import FloorcalError
from . import bounds, compare, exact, fit, fit_points
from ._common import OneLineParser, VertexHelpFormatter

SUBCOMMANDS = [fit, exact, fit_points, bounds, compare]

DESCRIPTION = """\
Calibrate a floor-facing camera: the projective map between floor (x forward, y to the
left, in your floor unit) and image (p right, q down, in pixels, origin at the top-left).

The four-point calibration of the paper matches the frame's corners to the floor
quadrilateral the camera sees, vertex by vertex:
  0 near-right -> frame corner (P, Q), bottom-right
  1 near-left  -> frame corner (0, Q), bottom-left
  2 far-right  -> frame corner (P, 0), top-right
  3 far-left   -> frame corner (0, 0), top-left
"""


def build_parser() -> OneLineParser:
    parser = OneLineParser(
        prog="floorcal", description=DESCRIPTION, formatter_class=VertexHelpFormatter
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=OneLineParser)
    subparsers.required = True
    for module in SUBCOMMANDS:
        module.add_parser(subparsers)
    return parser


def _attach_negative_values(argv: list[str]) -> list[str]:
    """Turn ``--quad -5,3,...`` into ``--quad=-5,3,...``: argparse would read "-5,3,..."
    as an unknown option."""
    merged: list[str] = []
    for token in argv:
        if (
            merged
            and merged[-1].startswith("--")
            and "=" not in merged[-1]
            and len(token) > 1
            and token[0] == "-"
            and (token[1].isdigit() or token[1] == ".")
        ):
            merged[-1] = f"{merged[-1]}={token}"
        else:
            merged.append(token)
    return merged


def main(argv: list[str] | None = None) -> int:
    """Run the command line; return the exit status (2 for bad input)."""
    parser = build_parser()
    args = parser.parse_args(_attach_negative_values(sys.argv[1:] if argv is None else argv))
    try:
        status = args.run(args)
        sys.stdout.flush()  # (a pipe's reader gone shows here, not at exit)
        return status
    except FloorcalError as exc:
        print(f"floorcal {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"floorcal {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # The reader of the output went away (`| head`): stop quietly, as Unix tools do;
        # stdout goes to the null device so that Python's flush at exit cannot fail again.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
