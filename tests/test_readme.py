"""The README's commands run as written: every sh/python block is marked `snippet: run` or
`snippet: skip (why)`; the ones to run are executed in order, in one shell, against a server
this test starts (the only change: its port in place of 8000), and must write only into
scratch/."""

from __future__ import annotations

import json
import re
import subprocess

import pytest

from tests.conftest import REPO
from viik.server_process import ServerProcess

BLOCK = re.compile(r"(?:<!-- snippet: (?P<marker>[^\n]*?) -->\n)?```(?P<lang>[a-z]*)\n(?P<body>.*?)```", re.S)


def _blocks() -> list[dict]:
    text = (REPO / "README.md").read_text()
    return [{"marker": m["marker"], "lang": m["lang"], "body": m["body"], "line": text[:m.start()].count("\n") + 1}
            for m in BLOCK.finditer(text)]


def test_every_command_block_is_marked():
    for b in _blocks():
        if b["lang"] in ("sh", "bash", "python", "console"):
            assert b["marker"], f"README.md:{b['line']}: a {b['lang']} block with no '<!-- snippet: run|skip -->'"
            assert b["marker"].startswith("run") or re.match(r"skip \(.+\)", b["marker"]), \
                f"README.md:{b['line']}: a skipped block says why: {b['marker']!r}"
    assert sum(b["marker"].startswith("run") for b in _blocks() if b["marker"]) >= 5


def _script(port: int) -> str:
    lines = ["set -euo pipefail"]
    for b in _blocks():
        if not (b["marker"] or "").startswith("run"):
            continue
        options = dict(o.split("=", 1) for o in b["marker"].split()[1:])
        body = b["body"].replace("127.0.0.1:8000", f"127.0.0.1:{port}")
        if options.get("cwd") == "repo":
            lines.append(f"cd {REPO}")
        if b["lang"] == "python":
            name = options["file"]
            lines += [f"cat > {name} <<'VIIK_README_SNIPPET'", body.rstrip("\n"), "VIIK_README_SNIPPET",
                      f"python {name}"]
        else:
            lines.append(body)
    return "\n".join(lines) + "\n"


def _untracked_outside_scratch() -> set[str]:
    r = subprocess.run(["git", "status", "--porcelain", "--untracked-files=all"], cwd=REPO, capture_output=True,
                       text=True, check=True)
    return {line[3:] for line in r.stdout.splitlines() if not line[3:].startswith("scratch/")}


@pytest.mark.skipif(not (REPO / ".venv" / "bin" / "activate").exists(), reason="the README uses make's .venv")
def test_readme_commands_run_as_written():
    before = _untracked_outside_scratch()
    with ServerProcess(env={"VIIK_LOG_REQUESTS": "false"}) as server:
        run = subprocess.run(["bash", "-c", _script(server.port)], cwd=REPO, capture_output=True, text=True,
                             timeout=600)
    assert run.returncode == 0, f"stdout:\n{run.stdout[-3000:]}\nstderr:\n{run.stderr[-3000:]}"
    scratch = REPO / "scratch"
    result = json.loads((scratch / "result.json").read_text())
    assert result["results"][0]["status"] in ("ok", "partial") and result["results"][0]["found"] > 0
    assert json.loads((scratch / "multipart.json").read_text())["results"][0]["found"] > 0
    assert "goals; the nearest is" in run.stdout and "valid:" in run.stdout
    assert (scratch / "demo" / "path-env-5.png").exists()
    assert json.loads((scratch / "path-env-2.json").read_text())["solved"]
    assert _untracked_outside_scratch() == before, "the README's commands wrote outside scratch/"
