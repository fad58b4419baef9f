"""Docstring examples of the web layer and the exporter (``viik``'s own run through
``--doctest-modules``; these two folders install as viik.service and viik.export, so they
are imported by that name here rather than collected by path)."""

import doctest
import importlib
import pkgutil

import pytest

import viik.export
import viik.service

MODULES = sorted(m.name for pkg in (viik.service, viik.export)
                 for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + "."))


def test_modules_are_found():
    assert {"viik.service.app", "viik.service.routers.solve", "viik.export.onnx_export"} <= set(MODULES)


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    result = doctest.testmod(importlib.import_module(name), optionflags=doctest.ELLIPSIS, verbose=False)
    assert result.failed == 0, f"{name}: {result.failed} of {result.attempted} examples failed"
