"""Lengths with units, as --grid takes them."""

import pytest

from floorcal import InputError, Length, parse_length


@pytest.mark.parametrize(
    "text, value, unit, metres",
    [("30cm", 30.0, "cm", 0.30), ("0.3m", 0.3, "m", 0.3), ("300mm", 300.0, "mm", 0.3),
     ("12in", 12.0, "in", 0.3048), (" 1.5 ft ", 1.5, "ft", 0.4572), ("30CM", 30.0, "cm", 0.3)],
)
def test_parse_length(text, value, unit, metres):
    length = parse_length(text)
    assert length == Length(value, unit)
    assert length.metres == pytest.approx(metres, rel=1e-12)


@pytest.mark.parametrize("text", ["30", "cm", "30 furlongs", "-30cm", "0cm", "30cm20", "", "3e", "1,5cm", "1e400m"])
def test_malformed_lengths_are_refused(text):
    with pytest.raises(InputError):
        parse_length(text)
