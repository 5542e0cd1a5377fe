"""What every subcommand shares: one-line errors, number parsing, output folders."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from ..errors import InputError


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line on stderr and exit status 2."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


class VertexHelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Keeps the hand-made layout of descriptions and epilogs."""


def parse_numbers(text: str, count: int, what: str) -> list[float]:
    """Split "1,2,3" into `count` floats, or raise InputError naming `what`."""
    parts = [part for part in text.replace(" ", "").split(",") if part != ""]
    if len(parts) != count:
        raise InputError(f"{what} needs {count} comma-separated numbers, got {len(parts)} in {text!r}")
    try:
        return [float(part) for part in parts]
    except ValueError:
        raise InputError(f"{what} must be numbers, got {text!r}") from None


def parse_frame(text: str) -> tuple[float, float]:
    """Read a frame size "176x144" (width x height, pixels)."""
    parts = text.lower().split("x")
    if len(parts) != 2:
        raise InputError(f"--frame must look like 176x144 (width x height in px), got {text!r}")
    try:
        P, Q = float(parts[0]), float(parts[1])
    except ValueError:
        raise InputError(f"--frame must look like 176x144 (width x height in px), got {text!r}") from None
    if not (0 < P < math.inf and 0 < Q < math.inf):
        raise InputError(f"--frame width and height must be positive, got {text!r}")
    return P, Q


def print_json(document: dict) -> None:
    """Print one JSON object on stdout."""
    json.dump(document, sys.stdout, indent=2, allow_nan=False)
    sys.stdout.write("\n")


def prepare_out_dir(path: str | None, names: list[str], force: bool, *, create: bool = True) -> Path | None:
    """Check the output folder: refuse to overwrite any of `names` unless `force`.

    The folder is made now if `create`, else left for the caller to make once it has
    something to write (so that a failed run leaves nothing behind).
    """
    if path is None:
        return None
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {path!r} exists and is not a folder")
    clash = [name for name in names if (out / name).exists()]
    if clash and not force:
        raise InputError(
            f"--out {path!r} already holds {', '.join(clash)}; pass --force to overwrite"
        )
    if create:
        out.mkdir(parents=True, exist_ok=True)
    return out


class DelayedProgress:
    """Stage messages on stderr, shown only for stages still running after `delay` s.

    Quick runs (and quick failures) print nothing but their result or their one-line
    error; a long stage says what it is doing. Use as ``progress(message)`` at the start
    of each stage, and ``close()`` at the end.
    """

    def __init__(self, prog: str, delay: float = 1.0):
        self.prog, self.delay = prog, delay
        self._timer = None

    def __call__(self, message: str) -> None:
        import threading

        self.close()
        self._timer = threading.Timer(self.delay, self._show, (message,))
        self._timer.daemon = True
        self._timer.start()

    def _show(self, message: str) -> None:
        sys.stderr.write(f"{self.prog}: {message} ...\n")
        sys.stderr.flush()

    def close(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None


def load_correspondences(args):
    """The Correspondences of ``args.points`` (a fit-points CSV), with ``--sigma-px`` and
    ``--sigma-floor`` applied where the file has no per-point columns for them."""
    from ..correspondences import Correspondences, read_csv

    floor_xy, image_pq, column_px, column_floor = read_csv(args.points)
    for flag, value, column, name in (("--sigma-px", args.sigma_px, column_px, "sigma_px"),
                                      ("--sigma-floor", args.sigma_floor, column_floor, "sigma_floor")):
        if value is not None and column is not None:
            raise InputError(f"{args.points!r} has per-point {name} columns: do not give {flag} too")
        if value is not None and not (value >= 0 and math.isfinite(value)):
            raise InputError(f"{flag} must be a number >= 0, got {value!r}")
    return Correspondences.from_sigmas(
        floor_xy, image_pq,
        column_px if column_px is not None else args.sigma_px,
        column_floor if column_floor is not None else args.sigma_floor,
    )


def frame_of(args, image_pq):
    """``--frame``, or the smallest frame from (0, 0) holding all the pixels."""
    import numpy as np

    if args.frame:
        return parse_frame(args.frame)
    return float(np.ceil(image_pq[:, 0].max())), float(np.ceil(image_pq[:, 1].max()))
