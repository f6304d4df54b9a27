"""usvs installs as one namespace: ``usvs.render``, ``usvs.control``, ``usvs.pipeline``."""
import ast
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

import usvs

REPO = Path(__file__).resolve().parents[1]
#: the folders a built wheel is made from
SOURCES = ("usvs", "render", "control", "pipeline", "pyproject.toml", "README.md", "LICENSE")


def _run(code: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, capture_output=True, text=True)


def test_generic_names_are_not_top_level_modules(tmp_path):
    # from a folder other than the checkout, only the usvs namespace is importable
    for name in ("render", "control", "pipeline"):
        r = _run(f"import {name}", tmp_path)
        assert r.returncode != 0 and "ModuleNotFoundError" in r.stderr, name
    r = _run("import usvs.render, usvs.control, usvs.pipeline.cli; print(usvs.__version__)", tmp_path)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == usvs.__version__


def test_usvs_works_beside_a_module_named_control(tmp_path):
    # python-control imports as ``control``; a user's own pipeline/ folder shadows the same way
    (tmp_path / "control").mkdir()
    (tmp_path / "control" / "__init__.py").write_text("NOT_USVS = True\n")
    (tmp_path / "pipeline.py").write_text("NOT_USVS = True\n")
    code = ("import control, pipeline\nassert control.NOT_USVS and pipeline.NOT_USVS\n"
            "from usvs.control import LineRLS\nfrom usvs.pipeline.servo.probe import run_probe_servo\nprint('ok')")
    r = _run(code, tmp_path)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr


def test_the_wheel_holds_only_the_usvs_namespace(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    for name in SOURCES:
        item = REPO / name
        if item.is_dir():
            shutil.copytree(item, src / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        else:
            shutil.copy2(item, src / name)
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w",
                        str(tmp_path / "dist"), str(src)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    (wheel,) = (tmp_path / "dist").glob("usvs-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    top = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert top == {"usvs"}
    for needed in ("usvs/py.typed", "usvs/render/scenes/strings.toml", "usvs/pipeline/servo/scenarios/paper-1.toml",
                   "usvs/pipeline/servo/scenarios/instrument/heartbeat.toml", "usvs/pipeline/cli/__init__.py"):
        assert needed in names, needed
    entry = next(n for n in names if n.endswith("entry_points.txt"))
    assert "usvs = usvs.pipeline.cli:main" in zipfile.ZipFile(wheel).read(entry).decode()


def test_version_option(capsys):
    from usvs.pipeline.cli import main

    with pytest.raises(SystemExit) as stop:
        main(["--version"])
    assert stop.value.code == 0
    assert capsys.readouterr().out.strip() == f"usvs {usvs.__version__}"


def _imports(folder: Path) -> set[str]:
    """Every module name imported (absolutely) by the Python files under ``folder``."""
    out = set()
    for f in folder.rglob("*.py"):
        for node in ast.walk(ast.parse(f.read_text(), str(f))):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                out.add(node.module)
            elif isinstance(node, ast.Import):
                out.update(a.name for a in node.names)
    return out


@pytest.mark.parametrize("folder, forbidden", [
    ("control", ("usvs.render", "usvs.pipeline")),
    ("render", ("usvs.control", "usvs.pipeline")),
    ("pipeline/vision", ("usvs.render", "usvs.control", "usvs.pipeline.servo", "usvs.pipeline.io",
                         "usvs.pipeline.bench", "usvs.pipeline.cli")),
    ("pipeline/servo", ("usvs.pipeline.io", "usvs.pipeline.bench", "usvs.pipeline.cli")),
    ("pipeline/io", ("usvs.pipeline.servo", "usvs.pipeline.bench", "usvs.pipeline.cli")),
    ("pipeline/bench", ("usvs.pipeline.cli",)),
])
def test_layers_import_only_downwards(folder, forbidden):
    bad = sorted(m for m in _imports(REPO / folder) if m.startswith(forbidden))
    assert not bad, f"{folder} imports {bad}"


def test_no_relative_import_leaves_its_package():
    # relative imports beyond the package would bypass the usvs namespace
    for folder in ("render", "control", "pipeline", "usvs"):
        for f in (REPO / folder).rglob("*.py"):
            for node in ast.walk(ast.parse(f.read_text(), str(f))):
                if isinstance(node, ast.ImportFrom) and node.level > 1:
                    pytest.fail(f"{f.relative_to(REPO)}: relative import of level {node.level}")


#: a function fits on a screen
MAX_FUNCTION_LINES = 80


def test_functions_fit_on_a_screen():
    long = []
    for folder in ("usvs", "render", "control", "pipeline"):
        for f in (REPO / folder).rglob("*.py"):
            for node in ast.walk(ast.parse(f.read_text(), str(f))):
                if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    n = node.end_lineno - node.lineno + 1
                    if n > MAX_FUNCTION_LINES:
                        long.append(f"{f.relative_to(REPO)}:{node.lineno} {node.name} ({n} lines)")
    assert not long, long
