"""The viik CLI: scenes list/show/render, clear errors for bad arguments."""

import json

import numpy as np
import pytest
from PIL import Image

from viik.cli import main


def test_scenes_list_prints_ten_scenes_with_rates(capsys):
    assert main(["scenes", "list", "--samples", "300", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["scene"] for r in rows] == [f"env-{i}" for i in range(1, 11)]
    assert all(0.0 < r["env_collision_rate"] < 1.0 for r in rows)


def test_scenes_show_writes_one_picture(tmp_path):
    out = tmp_path / "env-3.png"
    assert main(["scenes", "show", "env-3", "--out", str(out)]) == 0
    assert Image.open(out).size == (4 * 128, 128)


def test_scenes_render_writes_views_and_index(rendered_views):
    meta = json.loads((rendered_views / "views.json").read_text())
    assert set(meta["views"]) == {"front", "left", "right", "top"}
    for file in meta["views"].values():
        assert np.asarray(Image.open(rendered_views / file)).shape == (128, 128, 3)
    assert len(meta["robot_configuration"]) == 7


@pytest.mark.parametrize("argv, message", [
    (["scenes", "show", "env-42", "--out", "x.png"], "env-42"),
    (["scenes", "render", "env-1", "--out", "d", "--config", "1 2 3"], "7 finite numbers"),
    (["scenes", "render", "env-1", "--out", "d", "--config", "0 0 0 0 0 0 0"], "outside the joint limits"),
    (["evaluate", "--model", "/nonexistent", "--out", "d"], "model.json"),
    (["scenes", "render", "env-1", "--out", "/proc/viik-views"], "No such file or directory: /proc/viik-views"),
    (["calibrate", "--model", "/nonexistent"], "model.json"),
    (["scenes", "show", "env-1", "--out", "/proc/viik.png"], "No such file or directory: /proc/viik.png"),
    (["field", "train", "--data", "/nonexistent", "--out", "d"], "no shard"),
    (["field", "condition", "--flow-checkpoint", "f.pt", "--field-checkpoint", "g.pt", "--data", "/nonexistent",
      "--out", "d"], "no shard"),
])
def test_bad_arguments_name_the_value(argv, message, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit, match=message):
        main(argv)


def test_scenes_list_reads_the_stored_rates_and_they_are_current(capsys):
    from viik.cli.scenes_cmd import _scene_rates, stored_scene_rates

    stored = stored_scene_rates()
    assert main(["scenes", "list", "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == stored["scenes"]
    # The stored numbers are what a measurement gives now (two scenes, the stored sample count).
    fresh = _scene_rates(["env-1", "env-5"], stored["samples"], stored["seed"])
    assert fresh == [r for r in stored["scenes"] if r["scene"] in ("env-1", "env-5")]


def test_every_option_has_help_and_serve_names_the_environment(capsys):
    import argparse

    from viik.cli.parser import _every_parser, build_parser

    for parser in _every_parser(build_parser()):
        for action in parser._actions:
            if action.option_strings and not isinstance(action, (argparse._HelpAction, argparse._VersionAction)):
                assert action.help, f"{parser.prog} {action.option_strings[0]} has no help text"
    with pytest.raises(SystemExit):
        main(["serve", "--help"])
    text = capsys.readouterr().out
    assert "VIIK_THREADS" in text and "VIIK_API_KEY" in text and "(default: 8000)" in text


def test_version(capsys):
    from viik import __version__

    with pytest.raises(SystemExit) as exit_info:
        main(["--version"])
    assert exit_info.value.code == 0 and capsys.readouterr().out.strip() == f"viik {__version__}"


def test_render_default_is_a_free_state_even_where_the_ready_pose_collides(tmp_path, capsys):
    from viik.collision.free_state import is_free
    from viik.robot import PANDA
    from viik.scenes import load_scene

    scene = load_scene("env-5")
    assert not is_free(scene, PANDA.ready, robot=PANDA)[0], "env-5's obstacles reach the ready pose (why this exists)"
    assert main(["scenes", "render", "env-5", "--out", str(tmp_path)]) == 0
    q = np.asarray(json.loads((tmp_path / "views.json").read_text())["robot_configuration"])
    assert is_free(scene, q, robot=PANDA)[0] and np.linalg.norm(q - PANDA.ready) < 0.5
    assert "nearest free state" in capsys.readouterr().err


def test_solve_against_a_running_server_prints_the_table(tiny_model_dir, rendered_views, tmp_path):
    import subprocess
    import sys

    from viik.server_process import ServerProcess

    with ServerProcess(tiny_model_dir, env={"VIIK_CHECK_PROCESSES": "1", "VIIK_LOG_REQUESTS": "false"}) as server:
        out = tmp_path / "r.json"
        run = subprocess.run([sys.executable, "-m", "viik.cli", "solve", "--url", server.url, "--images",
                              str(rendered_views), "--pose", "0.45", "0.1", "0.35", "0", "1", "0", "0",
                              "--pose", "3", "0", "0.5", "1", "0", "0", "0", "-n", "20", "--verify",
                              "--scene", "env-3", "--seed", "1", "--out", str(out)],
                             capture_output=True, text=True, timeout=120)
        assert run.returncode == 0, run.stderr
        lines = run.stdout.splitlines()
        assert lines[0].split()[:2] == ["pose", "status"]
        assert lines[2].split()[1] == "unreachable", run.stdout   # 3 m away
        response = json.loads(out.read_text())
        assert len(response["results"]) == 2 and len(response["results"][0]["configurations"]) == 20
        bad = subprocess.run([sys.executable, "-m", "viik.cli", "solve", "--url", server.url, "--images",
                              str(rendered_views), "--pose", "0.45", "0.1", "0.35", "0", "1", "0", "0", "-n", "0"],
                             capture_output=True, text=True, timeout=60)
        assert bad.returncode == 1 and "num_solutions" in bad.stderr and "Traceback" not in bad.stderr
        # --env-margin-m reaches the service (which bounds it at 0.2 m)
        far = subprocess.run([sys.executable, "-m", "viik.cli", "solve", "--url", server.url, "--images",
                              str(rendered_views), "--pose", "0.45", "0.1", "0.35", "0", "1", "0", "0",
                              "--env-margin-m", "0.5"], capture_output=True, text=True, timeout=60)
        assert far.returncode == 1 and "env_margin_m" in far.stderr and "Traceback" not in far.stderr
    gone = subprocess.run([sys.executable, "-m", "viik.cli", "solve", "--url", server.url, "--images",
                           str(rendered_views), "--pose", "0.45", "0.1", "0.35", "0", "1", "0", "0"],
                          capture_output=True, text=True, timeout=60)
    assert gone.returncode == 1 and "cannot reach" in gone.stderr


@pytest.mark.parametrize("argv, message", [
    (["serve", "--port", "99999"], "outside 0-65535"),
    (["serve", "--port", "http"], "not a port number"),
    (["serve", "--threads", "0"], "VIIK_THREADS"),
    (["serve", "--model", "/nonexistent"], "model.json"),
    (["solve", "--images", "/nonexistent", "--pose", "0.4", "0", "0.4", "0", "1", "0", "0"], "not a folder"),
    (["solve", "--images", "{bad_views}", "--pose", "0.4", "0", "0.4", "0", "1", "0", "0"], "views.json"),
    (["solve", "--images", "/tmp", "--pose", "0.4", "0", "0.4", "0", "1", "0", "0", "--seed", "-1"], "outside 0"),
    (["scenes", "render", "env-1", "--out", "d", "--seed", "-5"], "outside 0"),
])
def test_serve_and_solve_refuse_bad_arguments_in_one_line(argv, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "views.json").write_text("{")
    argv = [str(tmp_path) if a == "{bad_views}" else a for a in argv]
    with pytest.raises(SystemExit) as info:
        main(argv)
    text = str(info.value.code) + capsys.readouterr().err
    assert info.value.code != 0 and message in text, text
