"""The Docker engine cannot run here: check what the Dockerfile relies on instead."""

import re
import tomllib

from tests.conftest import REPO


def _dockerfile() -> str:
    return (REPO / "Dockerfile").read_text()


def test_every_copied_path_exists():
    sources = []
    for line in _dockerfile().splitlines():
        if line.startswith("COPY") and "--from=" not in line:
            sources += line.split()[1:-1]
    assert sources
    for src in sources:
        assert (REPO / src).exists(), f"Dockerfile copies {src}, which is missing"


def test_image_contract():
    text = _dockerfile()
    assert "EXPOSE 8000" in text and "/readyz" in text and re.search(r"^USER (?!root)\w+", text, re.M)
    assert text.count("FROM ") >= 2, "multi-stage build"


def test_serving_image_installs_serve_extra_only():
    # The serving image carries no training stack: viik[serve], never torch or MuJoCo.
    installs = [line for line in _dockerfile().splitlines() if "pip install" in line]
    assert any("'.[serve]'" in line for line in installs), installs
    assert not any(word in line for line in installs for word in ("torch", "mujoco", "[train]")), installs


def test_torch_pin_matches_pyproject_and_makefile():
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    assert not any(d.startswith("torch") for d in project["dependencies"]), "torch belongs to viik[train]"
    torch_pin = next(d for d in project["optional-dependencies"]["train"] if d.startswith("torch=="))
    assert torch_pin in (REPO / "Makefile").read_text()


def test_default_model_is_shipped():
    model = REPO / "models" / "viik-panda-default"
    assert (model / "model.json").exists(), "the default model must be committed under models/"
