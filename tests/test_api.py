"""The public API: every name of ``usvs`` loads, is documented in numpydoc form, and its docstring
example runs and prints what it says."""
import doctest
import inspect

import pytest

import usvs

#: records and settings are documented by their attributes, not by an example
RECORDS = {"Measurement", "Prediction", "DetectorConfig", "TrackerConfig", "Probe"}


@pytest.mark.parametrize("name", sorted(usvs._API))
def test_every_api_name_is_documented(name):
    obj = getattr(usvs, name)
    doc = inspect.getdoc(obj) or ""
    assert len(doc.splitlines()) > 3, f"usvs.{name} has no docstring to speak of"
    if name in RECORDS:
        assert "Attributes" in doc or "Parameters" in doc, f"usvs.{name}: no Attributes/Parameters section"
        return
    assert "Parameters" in doc or not inspect.signature(obj).parameters, f"usvs.{name}: no Parameters section"
    assert "Example" in doc, f"usvs.{name}: no Example section"
    if inspect.isfunction(obj):
        assert "Returns" in doc, f"usvs.{name}: no Returns section"


@pytest.mark.parametrize("name", sorted(set(usvs._API) - RECORDS))
def test_api_examples_run(name):
    obj = getattr(usvs, name)
    tests = doctest.DocTestFinder(recurse=False).find(obj, f"usvs.{name}", globs={})
    assert tests and tests[0].examples, f"usvs.{name}: its example has no >>> lines"
    runner = doctest.DocTestRunner(optionflags=doctest.NORMALIZE_WHITESPACE | doctest.ELLIPSIS)
    for t in tests:
        runner.run(t)
    assert runner.failures == 0, f"usvs.{name}: its docstring example fails (run pytest -rA for doctest's report)"


def test_unknown_name_is_an_attribute_error():
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        usvs.nope  # noqa: B018


def test_dir_lists_the_api():
    assert set(usvs._API) <= set(dir(usvs))
