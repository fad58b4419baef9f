"""The dependency direction and the package layout (README, "Layout").

The core (``viik``) never imports the web layer; the runtime (``viik.inference``) and the
web layer import neither torch nor MuJoCo; only ``viik.cli`` imports everything.
"""

import ast
import json
import subprocess
import sys

import pytest

from tests.conftest import REPO

WEB = ("viik.service", "viik.export", "fastapi", "starlette", "uvicorn")


def _imports(path) -> set[str]:
    """Every module a file imports, at any depth (lazy imports inside functions count too)."""
    tree = ast.parse(path.read_text())
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
    return out


@pytest.mark.parametrize("path", sorted(p for p in (REPO / "viik").rglob("*.py") if p.name != "cli.py"),
                         ids=lambda p: str(p.relative_to(REPO)))
def test_core_never_imports_the_web_layer(path):
    bad = {m for m in _imports(path) if m.startswith(WEB)}
    assert not bad, f"{path.relative_to(REPO)} imports {sorted(bad)}"


@pytest.mark.parametrize("path", sorted((REPO / "bench").glob("*.py")) + sorted((REPO / "examples").rglob("*.py")),
                         ids=lambda p: str(p.relative_to(REPO)))
def test_benchmarks_and_examples_use_the_runtime_not_the_web_app(path):
    bad = {m for m in _imports(path) if m.startswith(("viik.service", "service", "export"))}
    assert not bad, f"{path.relative_to(REPO)} imports {sorted(bad)}"


def test_serving_loads_no_training_stack():
    # Importing the app and the runtime, and building an app, must not pull torch or MuJoCo in.
    code = ("import sys, json; import viik.inference, viik.service.app; viik.service.app.create_app(); "
            "print(json.dumps(sorted({m.split('.')[0] for m in sys.modules})))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd="/")
    loaded = set(json.loads(out.stdout))
    assert not loaded & {"torch", "mujoco", "pytorch_kinematics", "onnx", "onnxscript", "tqdm"}, sorted(loaded)
    assert "viik" in loaded and not loaded & {"service", "export"}


def test_one_import_root():
    import viik.export
    import viik.service

    assert viik.service.__file__ == str(REPO / "service" / "__init__.py")
    assert viik.export.__file__ == str(REPO / "export" / "__init__.py")
    # outside the repository no generic top-level package is importable
    for name in ("service", "export"):
        r = subprocess.run([sys.executable, "-c", f"import {name}"], capture_output=True, text=True, cwd="/")
        assert r.returncode != 0 and "ModuleNotFoundError" in r.stderr
