"""Floor lengths with their units: parsing "30cm", "0.3m", "300mm", "12in"."""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

from .errors import InputError

#: Metres per unit, for the floor units floorcal accepts.
METRES_PER_UNIT = {"mm": 1e-3, "cm": 1e-2, "m": 1.0, "in": 0.0254, "ft": 0.3048}

_LENGTH = re.compile(r"^\s*([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)\s*([a-zA-Z]+)\s*$")


@dataclass(frozen=True)
class Length:
    """A positive length in a named unit; floorcal reports floor coordinates in that unit."""

    value: float
    unit: str

    @property
    def metres(self) -> float:
        return self.value * METRES_PER_UNIT[self.unit]

    def __str__(self) -> str:
        return f"{self.value:g} {self.unit}"


def check_unit(unit: str) -> str:
    """Return `unit` if floorcal knows it, else raise InputError listing the known ones."""
    if unit not in METRES_PER_UNIT:
        raise InputError(f"unknown floor unit {unit!r}; use one of {', '.join(METRES_PER_UNIT)}")
    return unit


def parse_length(text: str) -> Length:
    """Parse a length such as "30cm", "0.3m", "300mm" or "12in".

    >>> parse_length("30cm")
    Length(value=30.0, unit='cm')
    >>> parse_length("0.3m").metres
    0.3
    """
    match = _LENGTH.match(str(text))
    if not match:
        raise InputError(
            f"cannot read the length {text!r}: write a positive number and a unit, "
            f"e.g. 30cm, 0.3m, 300mm or 12in (units: {', '.join(METRES_PER_UNIT)})"
        )
    value, unit = float(match.group(1)), match.group(2).lower()
    if unit not in METRES_PER_UNIT:
        raise InputError(
            f"cannot read the length {text!r}: unknown unit {unit!r}; use one of "
            f"{', '.join(METRES_PER_UNIT)} (e.g. 30cm, 0.3m, 300mm, 12in)"
        )
    if not math.isfinite(value):  # (1e400 reads as infinity)
        raise InputError(f"the length {text!r} is too large to be a number")
    if value <= 0:
        raise InputError(f"the length {text!r} must be positive")
    return Length(value, unit)
