"""The plug-in API's examples run: the doctests of Problem, Progress, register and ConformanceChecks."""

import doctest
import importlib

import pytest

PLUG_IN_API = ("optimizers.problem", "optimizers.progress", "optimizers.registry", "optimizers.testing")


@pytest.mark.parametrize("module", PLUG_IN_API)
def test_the_examples_of_the_plug_in_api_run(module):
    results = doctest.testmod(importlib.import_module(module), optionflags=doctest.NORMALIZE_WHITESPACE)
    assert results.attempted > 0 and results.failed == 0, results


def test_the_register_example_leaves_the_registry_as_it_was():
    from optimizers import available

    doctest.testmod(importlib.import_module("optimizers.registry"))
    assert "doctest-start" not in available()
