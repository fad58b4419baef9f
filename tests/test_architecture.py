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


@pytest.mark.parametrize("path", sorted(p for p in (REPO / "viik").rglob("*.py") if "cli" not in p.relative_to(REPO).parts),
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


# --- the import graph, lazy imports included -------------------------------------------------

#: What serving must never reach, however deep or late the import.
TRAINING_STACK = ("torch", "mujoco", "pytorch_kinematics", "onnx", "onnxscript", "tqdm")


def _module_name(path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[0] in ("service", "export"):
        parts = ["viik", *parts]
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _runtime_imports(path) -> set[str]:
    """Every module a file may import when it is imported or its functions run: module level
    and inside functions alike, but not under ``if TYPE_CHECKING:`` (annotations only) or
    ``if __name__ == "__main__":`` (the file run as a tool)."""

    def skipped(node) -> bool:
        if not isinstance(node, ast.If):
            return False
        test = ast.unparse(node.test)
        return test in ("TYPE_CHECKING", "typing.TYPE_CHECKING") or test.replace("'", '"') == '__name__ == "__main__"'

    out: set[str] = set()
    stack = [ast.parse(path.read_text())]
    while stack:
        node = stack.pop()
        for child in ast.iter_child_nodes(node):
            if skipped(child):
                stack.extend(child.orelse)
                continue
            if isinstance(child, ast.Import):
                out |= {a.name for a in child.names}
            elif isinstance(child, ast.ImportFrom) and child.module and child.level == 0:
                out |= {child.module} | {f"{child.module}.{a.name}" for a in child.names}
            stack.append(child)
    return out


def _graph() -> dict[str, set[str]]:
    files = [p for root in ("viik", "service", "export") for p in (REPO / root).rglob("*.py")
             if "__pycache__" not in p.parts]
    modules = {_module_name(p): p for p in files}
    graph = {}
    for name, path in modules.items():
        deps = set()
        for imported in _runtime_imports(path):
            parts = imported.split(".")
            known = next((".".join(parts[:k]) for k in range(len(parts), 0, -1) if ".".join(parts[:k]) in modules),
                         None)
            deps.add(known or parts[0])
        deps.discard(name)
        graph[name] = deps - {"viik"}          # the package root only sets the environment
    return graph


def _reach(graph: dict[str, set[str]], start: str) -> set[str]:
    seen, stack = set(), [start]
    while stack:
        for dep in graph.get(stack.pop(), ()):
            if dep not in seen:
                seen.add(dep)
                stack.append(dep)
    return seen


def test_no_module_defines_a_module_getattr():
    # A module __getattr__ hides an import from every static check (it was how serving reached torch).
    for path in (REPO / "viik").rglob("*.py"):
        tree = ast.parse(path.read_text())
        assert not any(isinstance(n, ast.FunctionDef) and n.name == "__getattr__" for n in tree.body), path


def test_the_import_graph_has_no_cycle():
    graph = _graph()
    cycles = sorted(m for m in graph if not m.startswith("viik.cli") and m in _reach(graph, m))
    assert not cycles, f"modules on an import cycle: {cycles}"


@pytest.mark.parametrize("root", ["viik.inference", "viik.service.app"])
def test_serving_cannot_reach_the_training_stack_even_lazily(root):
    graph = _graph()
    reached = _reach(graph, root)
    bad = sorted(m for m in reached if m.split(".")[0] in TRAINING_STACK)
    culprits = sorted(m for m in reached if graph.get(m, set()) & set(bad))
    assert not bad, f"{root} reaches {bad} through {culprits}"


def test_the_graph_check_sees_lazy_imports(tmp_path):
    # The checker itself: an import inside a function counts, one under TYPE_CHECKING does not.
    path = tmp_path / "m.py"
    path.write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import torch\n"
                    "def f():\n    import mujoco\n")
    assert _runtime_imports(path) == {"typing", "typing.TYPE_CHECKING", "mujoco"}


def test_the_layer_packages_depend_on_each_other_without_a_cycle():
    """viik.robot, viik.collision, ... (README, "Layout"): the package graph is a hierarchy."""
    graph = _graph()

    def package(module: str) -> str:
        return ".".join(module.split(".")[:2])

    packages: dict[str, set[str]] = {}
    for module, deps in graph.items():
        if module.startswith("viik.") and not module.startswith("viik.cli"):
            packages.setdefault(package(module), set()).update(
                package(d) for d in deps if d.startswith("viik.") and package(d) != package(module))
    cycles = sorted(p for p in packages if p in _reach(packages, p))
    assert not cycles, f"packages on a dependency cycle: {cycles}"
    # The runtime sits below everything that needs torch.
    assert not _reach(packages, "viik.inference") & {"viik.sampler", "viik.training", "viik.evaluation",
                                                     "viik.service", "viik.export"}
