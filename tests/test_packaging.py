"""A wheel of the project, installed (not editable) in a bare virtualenv, serves the shipped model.

The wheel's third-party dependencies are borrowed from this virtualenv through a path file
(the test must not download); viik itself comes only from the wheel, run from a directory
outside the repository.
"""

import json
import site
import subprocess
import sys
import sysconfig
import urllib.request
import zipfile
from pathlib import Path

import pytest

from tests.conftest import REPO
from viik.server_process import ServerProcess


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", str(out),
                    str(REPO)], check=True, capture_output=True)
    return next(out.glob("viik-*.whl"))


def _bare_venv(tmp_path: Path, wheel: Path, borrowed: list[str]) -> tuple[Path, Path, Path]:
    """(venv, its python, its site-packages): a virtualenv without pip holding only ``wheel``,
    its dependencies borrowed from the ``borrowed`` folders through a path file (no download)."""
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    python = venv / "bin" / "python"
    subprocess.run([sys.executable, "-m", "pip", "--python", str(python), "install", "-q", "--no-deps", str(wheel)],
                   check=True, capture_output=True)
    target = Path(subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                                 check=True, capture_output=True, text=True).stdout.strip())
    (target / "borrowed-deps.pth").write_text("\n".join(dict.fromkeys(borrowed)) + "\n")
    return venv, python, target


def test_wheel_has_one_import_root_and_the_model(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    roots = {n.split("/")[0] for n in names}
    assert roots == {"viik", wheel.name.split("-py3")[0] + ".dist-info"}, roots
    for needed in ("viik/service/app.py", "viik/service/routers/solve.py", "viik/export/onnx_export.py",
                   "viik/inference/engine.py", "viik/assets/panda.urdf", "viik/scenes_data/env-1.json",
                   "viik/shipped_models/viik-panda-default/model.json",
                   "viik/shipped_models/viik-panda-default/encoder.onnx",
                   "viik/shipped_models/viik-panda-default/sampler.onnx"):
        assert needed in names, needed
    assert not [n for n in names if n.endswith(".pt")], "training checkpoints stay out of the wheel"
    metadata = zipfile.ZipFile(wheel).read(next(n for n in names if n.endswith("METADATA"))).decode()
    assert 'extra == "serve"' in metadata and 'extra == "train"' in metadata
    assert not any(line.startswith("Requires-Dist: torch") and "extra" not in line for line in metadata.splitlines())


def test_installed_wheel_serves_the_shipped_model(wheel, tmp_path):
    ours = [p for p in site.getsitepackages() + [sysconfig.get_paths()["purelib"]] if Path(p).is_dir()]
    venv, python, target = _bare_venv(tmp_path, wheel, ours)
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    probe = subprocess.run([str(python), "-c", "import viik.service, viik.inference, json, importlib.util as u; "
                            "print(json.dumps([viik.service.__file__, u.find_spec('service') is None, "
                            "u.find_spec('export') is None]))"], cwd=outside, capture_output=True, text=True, check=True)
    where, no_service, no_export = json.loads(probe.stdout)
    assert where.startswith(str(target)) and no_service and no_export
    # no explicit model setting: the packaged model must be found
    env = {"VIIK_MODEL_DIR": None, "VIIK_LOG_REQUESTS": "false", "VIIK_THREADS": "1"}
    with ServerProcess(command=[str(venv / "bin" / "viik")], cwd=outside, env=env) as srv:
        with urllib.request.urlopen(f"{srv.url}/v1/model", timeout=10) as r:
            card = json.load(r)
    assert card["model_id"] == "viik-panda-default" and card["robot"]["name"] == "franka_panda"


def test_sdk_wheel_in_a_bare_virtualenv_talks_to_the_service(tmp_path, tiny_model_dir):
    out = tmp_path / "wheel"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", str(out),
                    str(REPO / "client")], check=True, capture_output=True)
    sdk_wheel = next(out.glob("viik_client-*.whl"))
    names = zipfile.ZipFile(sdk_wheel).namelist()
    assert "viik_client/py.typed" in names and not any(n.startswith("viik/") for n in names)
    # httpx and pydantic borrowed from here (no download); viik_client only from its wheel.
    import httpx
    import pydantic

    deps = sorted({str(Path(m.__file__).parent.parent) for m in (httpx, pydantic)})
    _, python, target = _bare_venv(tmp_path, sdk_wheel, deps)
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    with ServerProcess(tiny_model_dir, env={"VIIK_LOG_REQUESTS": "false", "VIIK_CHECK_PROCESSES": "1"}) as srv:
        script = ("import json, viik_client as v\n"
                  "from viik_client import Client, Pose\n"
                  f"with Client({srv.url!r}) as c:\n"
                  "    card = c.model()\n"
                  "print(json.dumps([v.__file__, v.__version__, card.model_id, Pose.from_xyzw((0.4, 0, 0.4), (1, 0, 0, 0))"
                  ".orientation]))\n")
        probe = subprocess.run([str(python), "-c", script], cwd=outside, capture_output=True, text=True, timeout=60)
    assert probe.returncode == 0, probe.stderr
    where, version, model_id, orientation = json.loads(probe.stdout)
    assert where.startswith(str(target)) and model_id == "tiny-test-model" and orientation == [0.0, 1.0, 0.0, 0.0]
    assert version == sdk_wheel.name.split("-")[1]
