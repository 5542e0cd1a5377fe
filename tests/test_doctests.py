"""The examples in the docstrings run and give what they say."""

import doctest
import importlib
import pkgutil

import pytest

import floorcal

MODULES = sorted(
    name for _, name, _ in pkgutil.walk_packages(floorcal.__path__, "floorcal.") if ".cli" not in name
)


@pytest.mark.parametrize("name", [m for m in MODULES if m != "floorcal.__main__"])
def test_docstring_examples(name):
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.NORMALIZE_WHITESPACE, extraglobs={"np": __import__("numpy")})
    assert result.failed == 0
