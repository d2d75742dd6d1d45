"""Examples in docstrings run and print what they show."""

import doctest
import importlib
import pkgutil

import pytest

import wtfg

MODULES = sorted(m.name for m in pkgutil.iter_modules(wtfg.__path__, "wtfg.") if not m.ispkg
                 and m.name != "wtfg.__main__")  # importing it runs the command line


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    result = doctest.testmod(importlib.import_module(name), optionflags=doctest.ELLIPSIS)
    assert result.failed == 0


def test_the_graph_builder_has_a_runnable_example():
    assert doctest.testmod(importlib.import_module("wtfg.graph")).attempted > 0
