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
    assert "whl/cpu" in text, "CPU-only torch"


def test_torch_pin_matches_pyproject_and_makefile():
    deps = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"]
    torch_pin = next(d for d in deps if d.startswith("torch=="))
    assert torch_pin in _dockerfile() and torch_pin in (REPO / "Makefile").read_text()


def test_default_model_is_shipped():
    model = REPO / "models" / "viik-panda-default"
    assert (model / "model.json").exists(), "the default model must be committed under models/"
