"""docker-compose.yml's flow as processes: the service (as the viik container runs it), then
the planner container's exact command (its image's ENTRYPOINT + compose's command), with
only the service's address and the output folder put in their place."""

import json
import os
import re
import subprocess
import sys

import numpy as np
import yaml
from PIL import Image

from tests.conftest import REPO
from viik.robot import PANDA
from viik.server_process import ServerProcess


def test_the_planner_container_command_plans_against_the_service(tmp_path):
    compose = yaml.safe_load((REPO / "docker-compose.yml").read_text())
    entry = re.search(r"^ENTRYPOINT (.+)$", (REPO / "Dockerfile").read_text(), re.M).group(1)
    command = json.loads(entry) + compose["services"]["planner"]["command"]
    key = "compose-test-key"
    env = {"VIIK_API_KEY": key, "VIIK_ALLOWED_HOSTS": compose["services"]["viik"]["environment"]["VIIK_ALLOWED_HOSTS"],
           "VIIK_LOG_REQUESTS": "false"}
    with ServerProcess(env=env) as server:          # the shipped model, as the image serves it
        argv = [server.url if a == "http://viik:8000" else a.replace("/out/", f"{tmp_path}/") for a in command]
        assert argv[0] == "python"
        run = subprocess.run([sys.executable] + argv[1:], cwd=REPO, capture_output=True, text=True, timeout=300,
                             env={**os.environ, "VIIK_API_KEY": key})
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-3000:]
    result = json.loads((tmp_path / "path.json").read_text())
    assert result["scene"] == "env-5" and result["solved"] and len(result["path"]) >= 2
    assert result["start_adjusted"], "env-5's cage reaches the ready pose: the planner moved the start"
    assert Image.open(tmp_path / "path.png").size == (5 * 256, 2 * 256)


def test_the_planner_plans_in_every_builtin_scene():
    import tempfile
    from pathlib import Path

    from examples.planner.plan import plan
    from viik.collision.free_state import is_free
    from viik.scenes import BUILTIN_SCENES, load_scene

    def views_dirs() -> set:
        return set(Path(tempfile.gettempdir()).glob("viik-views-*"))

    before = views_dirs()
    with ServerProcess(env={"VIIK_LOG_REQUESTS": "false"}) as server:
        for scene_id in BUILTIN_SCENES:
            result = plan(server.url, scene_id, seconds=10, goals=100)
            assert result["solved"], (scene_id, result["reason"])
            scene = load_scene(scene_id)
            ends = np.stack([result["path"][0], result["path"][-1]])
            assert is_free(scene, ends, robot=PANDA).all(), scene_id
    assert views_dirs() == before, "the rendered views are not left behind"
