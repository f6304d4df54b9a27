"""The public API of ``usvs.control``, ``usvs.render``, ``usvs.pipeline.io``, ``usvs.pipeline.calib``
and ``usvs.image_plane`` is documented in numpydoc form: every public callable that takes
parameters has a ``Parameters`` section (classes: ``Parameters`` or ``Attributes`` for their
constructor), every function that returns a value a ``Returns`` (or ``Yields``) section, and
every function (or constructor) that raises an exception itself a ``Raises`` section.

Public: listed in a module's ``__all__`` (modules of these packages, and what their ``__init__``
re-exports), with the public methods of public classes defined there. ``python tests/test_docstrings.py``
prints the count.
"""
from __future__ import annotations

import ast
import doctest
import importlib
import inspect
import pkgutil
import sys
import textwrap

import pytest

#: the packages whose public API is checked here (pipeline.vision, .servo, .bench are documented apart)
PACKAGES = ("usvs.control", "usvs.render", "usvs.pipeline.io", "usvs.pipeline.calib")
#: single modules checked besides (the top-level package's own module)
MODULES = ("usvs.image_plane",)

#: a file schema's docstring is its one-line description in docs/file-formats.md, which is
#: generated from the schema's fields (type, range, unit, default: tests/test_hardening.py checks it)
_FILE_SCHEMA = "file schema: its fields are documented in docs/file-formats.md, generated from them"
#: named exclusions, {qualified name: reason}
EXCLUDED: dict[str, str] = {
    "usvs.render.scene_file.SceneFile": _FILE_SCHEMA,
    "usvs.render.scene_file.ProbeTable": _FILE_SCHEMA,
    "usvs.pipeline.io.sequence.SequenceHeader": _FILE_SCHEMA,
    "usvs.pipeline.io.sequence.FrameRecord": _FILE_SCHEMA,
    "usvs.pipeline.io.sequence.TruthRecord": _FILE_SCHEMA,
}


def _modules():
    names = list(MODULES)
    for pkg in PACKAGES:
        mod = importlib.import_module(pkg)
        names.append(pkg)
        names += [info.name for info in pkgutil.walk_packages(mod.__path__, pkg + ".")]
    return [importlib.import_module(n) for n in names]


def _public_methods(cls):
    for name, member in vars(cls).items():
        if name.startswith("_"):
            continue
        if isinstance(member, (staticmethod, classmethod)):
            member = member.__func__
        if inspect.isfunction(member):
            yield f"{cls.__qualname__}.{name}", member


def public_callables():
    """``{qualified name: object}`` of every public function, class and public method in scope."""
    found = {}
    for mod in _modules():
        for name in getattr(mod, "__all__", ()):
            obj = getattr(mod, name)
            obj = getattr(obj, "py_func", obj)  # a numba kernel: its Python function
            if not (inspect.isfunction(obj) or inspect.isclass(obj)) or not obj.__module__.startswith("usvs"):
                continue
            key = f"{obj.__module__}.{obj.__qualname__}"
            found[key] = obj
            if inspect.isclass(obj):
                for qual, meth in _public_methods(obj):
                    found[f"{obj.__module__}.{qual}"] = meth
    return dict(sorted(found.items()))


def _takes_parameters(obj) -> bool:
    try:
        sig = inspect.signature(obj)
    except (TypeError, ValueError):
        return False
    params = [p for p in sig.parameters.values() if p.name not in ("self", "cls")]
    return bool(params)


def _returns_value(fn) -> bool:
    """The function's own body has a ``return <value>`` (not ``None``) or a ``yield``."""
    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(fn)))
    except (OSError, TypeError, SyntaxError):
        return False
    body = tree.body[0]
    todo = list(body.body)
    while todo:
        node = todo.pop()
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda, ast.ClassDef)):
            continue  # nested scopes return for themselves
        if isinstance(node, (ast.Yield, ast.YieldFrom)):
            return True
        if isinstance(node, ast.Return) and node.value is not None and not (
                isinstance(node.value, ast.Constant) and node.value.value is None):
            return True
        todo.extend(ast.iter_child_nodes(node))
    return False


def _raises(fn) -> bool:
    """The function's own body raises an exception by name (``raise X(...)``; a bare re-raise is not one)."""
    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(fn)))
    except (OSError, TypeError, SyntaxError):
        return False
    todo = list(tree.body[0].body)
    while todo:
        node = todo.pop()
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda, ast.ClassDef)):
            continue
        if isinstance(node, ast.Raise) and node.exc is not None:
            return True
        todo.extend(ast.iter_child_nodes(node))
    return False


def problems(name, obj) -> list[str]:
    doc = inspect.getdoc(obj) if inspect.isclass(obj) else obj.__doc__
    doc = inspect.cleandoc(doc) if doc else ""
    if inspect.isclass(obj) and obj.__doc__ is None:
        doc = ""
    out = []
    if not doc:
        return ["no docstring"]
    if inspect.isclass(obj):
        if _takes_parameters(obj) and "\nParameters\n---" not in doc and "\nAttributes\n---" not in doc:
            out.append("no Parameters/Attributes section")
        init = vars(obj).get("__init__")
        if init is not None and _raises(init) and "\nRaises\n---" not in doc:
            out.append("no Raises section")
        return out
    if _takes_parameters(obj) and "\nParameters\n---" not in doc:
        out.append("no Parameters section")
    if _returns_value(obj) and "\nReturns\n---" not in doc and "\nYields\n---" not in doc:
        out.append("no Returns section")
    if _raises(obj) and "\nRaises\n---" not in doc:
        out.append("no Raises section")
    return out


_ALL = public_callables()


@pytest.mark.parametrize("name", sorted(set(_ALL) - set(EXCLUDED)))
def test_public_callable_has_numpydoc_sections(name):
    bad = problems(name, _ALL[name])
    assert not bad, f"{name}: {', '.join(bad)}"


def _examples():
    """Docstring examples of the modules in scope, but those of ``usvs``'s names (tests/test_api.py runs them)."""
    import usvs

    facade = {id(getattr(usvs, name)) for name in usvs._API}
    found = {}
    for mod in _modules():
        for t in doctest.DocTestFinder().find(mod):
            obj = mod
            for part in t.name.split(".")[len(mod.__name__.split(".")):]:
                obj = getattr(obj, part)
            if t.examples and id(obj) not in facade and t.name not in found:
                found[t.name] = t
    return found


_EXAMPLES = _examples()


@pytest.mark.parametrize("name", sorted(_EXAMPLES))
def test_docstring_examples_run(name):
    runner = doctest.DocTestRunner(optionflags=doctest.NORMALIZE_WHITESPACE | doctest.ELLIPSIS)
    runner.run(_EXAMPLES[name])
    assert runner.failures == 0, f"{name}: its docstring example fails (pytest -rA shows doctest's report)"


def test_exclusions_are_public_names():
    assert set(EXCLUDED) <= set(_ALL), sorted(set(EXCLUDED) - set(_ALL))


if __name__ == "__main__":
    by_pkg = {}
    for name, obj in _ALL.items():
        pkg = next((p for p in (*PACKAGES, *MODULES) if name.startswith(p + ".")), "?")
        row = by_pkg.setdefault(pkg, [0, 0, 0])
        row[0] += 1
        bad = problems(name, obj)
        row[1] += not any("Parameters" in b or "docstring" in b for b in bad)
        row[2] += not bad
        if bad and "-v" in sys.argv:
            print(f"  {name}: {', '.join(bad)}")
    print(f"{'package':24} {'public':>6} {'Params ok':>9} {'all ok':>6}")
    for pkg, (n, p, ok) in by_pkg.items():
        print(f"{pkg:24} {n:6} {p:9} {ok:6}")
    tot = [sum(r[i] for r in by_pkg.values()) for i in range(3)]
    print(f"{'total':24} {tot[0]:6} {tot[1]:9} {tot[2]:6}")
    print(f"named exclusions ({len(EXCLUDED)}): " + ", ".join(sorted(EXCLUDED)))
