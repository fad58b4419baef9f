"""The service on a read-only root filesystem, as the Kubernetes manifest runs it
(``readOnlyRootFilesystem: true``, an ``emptyDir`` on /tmp): bubblewrap mounts / read-only and
a fresh tmpfs on /tmp, and a real ``viik serve`` must load, solve, verify and inspect."""

from __future__ import annotations

import base64
import subprocess
import sys
from pathlib import Path

import httpx
from viik_client import Client, Pose

from bench.replicas import workcell_images
from viik.inference import load_model_card
from viik.server_process import ServerProcess
from viik.shipped_models import DEFAULT_MODEL_DIR


def _scratch_mount() -> str:
    """The writable directory of the sandbox (the pod's emptyDir): /tmp, unless this checkout or
    its Python lives there (a CI clone under /tmp), then another existing directory."""
    used = (Path(__file__).resolve().parents[1], Path(sys.executable), Path(sys.executable).resolve())
    for candidate in ("/tmp", "/var/tmp", "/mnt", "/srv", "/opt"):
        if Path(candidate).is_dir() and not any(str(p).startswith(candidate + "/") for p in used):
            return candidate
    raise RuntimeError("no directory to mount the sandbox's tmpfs on")


SCRATCH = _scratch_mount()
READ_ONLY = ["bwrap", "--ro-bind", "/", "/", "--dev", "/dev", "--proc", "/proc", "--tmpfs", SCRATCH,
             "--setenv", "TMPDIR", SCRATCH]


def test_the_sandbox_is_read_only_outside_tmp(tmp_path):
    target = DEFAULT_MODEL_DIR / "written-by-test"
    denied = subprocess.run(READ_ONLY + ["touch", str(target)], capture_output=True, text=True)
    assert denied.returncode != 0 and "Read-only" in denied.stderr and not target.exists()
    assert subprocess.run(READ_ONLY + ["touch", f"{SCRATCH}/x"]).returncode == 0


def test_the_service_serves_solve_verify_and_inspect_on_a_read_only_root():
    names = [v.name for v in load_model_card(DEFAULT_MODEL_DIR).camera_rig().views]
    env = {"VIIK_THREADS": "1", "VIIK_CHECK_PROCESSES": "1", "NUMBA_CACHE_DIR": None}
    # numba compiles into the scratch directory here (nothing to seed from): slower to start than usual.
    with ServerProcess(env=env, command=READ_ONLY + [sys.executable, "-m", "viik.cli"], timeout_s=240) as server:
        images = workcell_images(3, names)
        pose = Pose(position=(0.45, 0.1, 0.35), orientation=(0.0, 1.0, 0.0, 0.0))
        with Client(server.url) as client:
            result = client.solve(images, [pose], num_solutions=200, refine=True, verify=True, scene_id="env-3",
                                  seed=0)
        assert len(result.results[0].configurations) == 200
        assert result.results[0].env_collision is not None    # FCL, in a check worker process
        picture = httpx.post(f"{server.url}/v1/inspect", headers={"Accept": "image/png"}, timeout=60,
                             json={"images": {k: base64.b64encode(v).decode() for k, v in images.items()},
                                   "pose": {"position": [0.45, 0.1, 0.35],
                                            "orientation": {"w": 0.0, "x": 1.0, "y": 0.0, "z": 0.0}},
                                   "scene_id": "env-3"})
        assert picture.status_code == 200 and picture.content[:8] == b"\x89PNG\r\n\x1a\n", picture.text[:300]
        assert "Read-only file system" not in server.log()
