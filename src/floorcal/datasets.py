"""The bundled data: the paper's worked example and the example photos.

The files live in the checkout's ``data/`` folder; an installed wheel carries a copy
inside the package (``floorcal/_data``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from .errors import InputError


def data_path(*parts: str) -> Path:
    """Path of a bundled data file, e.g. ``data_path("trikol.json")``."""
    here = Path(__file__).resolve().parent
    for root in (here / "_data", here.parents[1] / "data"):
        candidate = root.joinpath(*parts)
        if candidate.exists():
            return candidate
    raise InputError(f"bundled data file {'/'.join(parts)!r} not found; reinstall floorcal")


@dataclass(frozen=True, eq=False)
class WorkedExample:
    """The paper's worked example (data/trikol.json).

    Attributes
    ----------
    frame : (P, Q)
        Frame size, pixels.
    quad : (4, 2) ndarray, cm
        The reconciled floor vertices 0..3, which reproduce the printed numbers.
    quad_text : (4, 2) ndarray, cm
        The vertices as printed in the text (they do not give the printed coefficients).
    unit : str
        Floor unit of the example ("cm").
    record : dict
        Everything in the JSON file, notes included.
    """

    frame: tuple[int, int]
    quad: np.ndarray
    quad_text: np.ndarray
    unit: str
    record: dict


@lru_cache(maxsize=1)
def worked_example() -> WorkedExample:
    """Load the paper's worked example."""
    record = json.loads(data_path("trikol.json").read_text())

    def vertices(key: str) -> np.ndarray:
        quad = np.column_stack([record[key]["x"], record[key]["y"]]).astype(float)
        quad.flags.writeable = False
        return quad

    frame = (record["frame"]["P"], record["frame"]["Q"])
    return WorkedExample(frame, vertices("vertices"), vertices("vertices_text"), record["unit"], record)
