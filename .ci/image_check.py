#!/usr/bin/env python3
"""Build the Dockerfile's stages without a Docker engine, run the compose flow, check it.

This machine has no Docker engine, so the image was never built here. This script carries
out the Dockerfile's own instructions (parsed from the file, not copied from it) in chroot
root filesystems: ``FROM`` a Debian bookworm root made by debootstrap (python3.11, venv,
``python`` on PATH: what the ``python:3.11-slim-bookworm`` image provides, with Debian's
3.11.2 instead of the image's own build of 3.11), or a copy of an earlier stage; ``COPY`` from
the build context (.dockerignore applied) or ``--from`` a stage, with ``--chown``; ``ENV``,
``WORKDIR``, ``USER`` and ``RUN`` in the stage's root with /proc, /sys and /dev mounted and the
host's network (pip and apt reach their registries as on the host).

Then docker-compose.yml's flow: the runtime stage's ``CMD`` (as its ``USER``, with compose's
environment for the service) in a private network namespace, its ``HEALTHCHECK`` command
polled until it passes, no torch, MuJoCo or checkpoint in the runtime stage, one ``POST
/v1/solve`` through the host's SDK in that namespace, and
with ``--planner`` the planner stage's ``ENTRYPOINT`` + compose's ``command`` against the
service under the name ``viik``, its path JSON read back from ``/out``.

    sudo python3 .ci/image_check.py [--planner] [--work build/image-check]

Needs root, debootstrap and the package registries; not part of ``make test``. The base root
is kept in the work folder and reused; stages are rebuilt every run.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import time
from fnmatch import fnmatch
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MIRROR = "http://deb.debian.org/debian"
BASE_PACKAGES = "python3,python3-venv,python-is-python3,ca-certificates,libgomp1"
API_KEY = "image-check-key"
SOLVE = f"""
import base64, numpy as np
from bench.map_mode import _png_views
from viik.collision import free_configurations
from viik.robot import PANDA
from viik.scenes import load_scene
from viik_client import Client, Pose
from viik.robot.geometry import matrix_to_quaternion
scene = load_scene("env-1")
q = free_configurations(scene, 2, np.random.default_rng(0))
views = {{name: base64.b64decode(text) for name, text in _png_views(scene, q[0]).items()}}
T = PANDA.tcp_transform(q[1:])[0]
pose = Pose(tuple(T[:3, 3].tolist()), tuple(matrix_to_quaternion(T[None, :3, :3])[0].tolist()))
with Client("http://127.0.0.1:8000", api_key={API_KEY!r}) as client:
    answer = client.solve(views, [pose], num_solutions=100, collision_free_only=True, refine=True,
                          verify=True, scene_id="env-1", seed=0)
result = answer.results[0]
print("solve:", result.status, result.found, "valid", sum(result.valid), "timings", answer.timings_ms)
assert result.status == "ok" and result.found == 100 and all(result.valid), result
"""


def run(cmd: list[str], **kwargs) -> subprocess.CompletedProcess:
    print("+", " ".join(shlex.quote(c) for c in cmd), flush=True)
    return subprocess.run(cmd, check=True, **kwargs)


def parse_dockerfile(text: str) -> tuple[dict[str, str], dict[str, dict]]:
    """(ARG defaults before the first FROM, stage name -> {"from": base, "steps": [(op, arg)]})."""
    text = re.sub(r"\\\n", " ", text)
    args, stages, current = {}, {}, None
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        op, _, rest = line.partition(" ")
        op, rest = op.upper(), rest.strip()
        if op == "ARG" and current is None:
            name, _, default = rest.partition("=")
            args[name] = default
        elif op == "FROM":
            m = re.match(r"(\S+)(?:\s+AS\s+(\S+))?$", rest, re.I)
            base = re.sub(r"\$\{(\w+)\}", lambda g: args[g.group(1)], m.group(1))
            current = m.group(2) or f"stage{len(stages)}"
            stages[current] = {"from": base, "steps": []}
        else:
            stages[current]["steps"].append((op, rest))
    return args, stages


def dockerignored(rel: str, patterns: list[str]) -> bool:
    """Whether a context path is excluded by .dockerignore (the patterns this project uses:
    names, globs and ``**/`` prefixes; a path under an excluded folder is excluded)."""
    parts = rel.split("/")
    for pattern in patterns:
        pattern = pattern.rstrip("/")
        core = pattern[3:] if pattern.startswith("**/") else pattern
        for i in range(len(parts)):
            head = "/".join(parts[: i + 1])
            if fnmatch(head, pattern) or (pattern.startswith("**/") and fnmatch(parts[i], core)):
                return True
    return False


def release(root: Path) -> None:
    """Unmount whatever a crashed run left mounted under ``root``, then remove it: a removal
    through a live bind mount would delete the host's own /dev or /sys."""
    if not root.exists():
        return
    prefix = str(root.resolve()) + "/"

    def mounted() -> list[str]:
        points = [line.split()[1] for line in Path("/proc/mounts").read_text().splitlines()]
        return sorted((p for p in points if p.startswith(prefix)), key=len, reverse=True)   # deepest first

    for _ in range(2):
        for point in mounted():
            subprocess.run(["umount", "-l", point], check=False)
    if mounted():
        raise SystemExit(f"{root}: still has mounts under it; not removing it")
    shutil.rmtree(root)


def copy_tree(src: Path, dest: Path) -> None:
    """``cp -a`` of a folder's contents (symbolic links stay links: a venv's python points into
    its own root, not the host's)."""
    dest.mkdir(parents=True, exist_ok=True)
    run(["cp", "-a", f"{src}/.", str(dest)])


class Builder:
    """Builds the Dockerfile's stages as root folders under ``work``, each once per run: a
    stage starts as a copy of its FROM (the debootstrap base or an earlier stage's folder) and
    carries out its instructions in order."""

    def __init__(self, work: Path, stages: dict[str, dict]) -> None:
        self.work, self.stages, self.built = work, stages, {}
        ignore = ROOT / ".dockerignore"
        self.ignore = [p.strip() for p in ignore.read_text().splitlines()
                       if p.strip() and not p.startswith("#")] if ignore.exists() else []

    def base_root(self) -> Path:
        base = self.work / "base"
        if not (base / "usr/bin/python").exists():
            release(base)
            run(["debootstrap", "--variant=minbase", f"--include={BASE_PACKAGES}", "bookworm", str(base), MIRROR])
            # What the slim image sets up: a home for root; the host's CA bundle (the registries'
            # proxy may present its own certificate) and resolver.
            shutil.copy("/etc/ssl/certs/ca-certificates.crt", base / "etc/ssl/certs/ca-certificates.crt")
        shutil.copy("/etc/resolv.conf", base / "etc/resolv.conf")
        return base

    def build(self, name: str) -> tuple[Path, dict]:
        """The stage's root folder and its final state (env, workdir, user, cmd, ...)."""
        if name in self.built:
            return self.built[name]
        stage = self.stages[name]
        if stage["from"] in self.stages:
            parent_root, parent_state = self.build(stage["from"])
        else:
            parent_root, parent_state = self.base_root(), {"env": {"PATH": "/usr/local/sbin:/usr/local/bin:"
                                                                         "/usr/sbin:/usr/bin:/sbin:/bin"},
                                                            "workdir": "/", "user": None}
        root = self.work / name
        release(root)
        copy_tree(parent_root, root)
        state = json.loads(json.dumps(parent_state))
        for op, arg in stage["steps"]:
            print(f"[{name}] {op} {arg}", flush=True)
            if op == "ENV":
                for key, value in re.findall(r"(\w+)=(\S+)", arg):
                    state["env"][key] = re.sub(r"\$(\w+)", lambda g: state["env"].get(g.group(1), ""), value)
            elif op == "WORKDIR":
                state["workdir"] = arg
                (root / arg.lstrip("/")).mkdir(parents=True, exist_ok=True)
            elif op == "USER":
                state["user"] = arg
            elif op == "RUN":
                self.chroot(root, state, ["/bin/sh", "-c", arg])
            elif op == "COPY":
                self.copy(root, state, arg)
            elif op in ("CMD", "ENTRYPOINT", "HEALTHCHECK", "EXPOSE", "VOLUME"):
                state[op.lower()] = arg
            else:
                raise SystemExit(f"{name}: instruction {op} is not handled by this check")
        self.built[name] = (root, state)
        return root, state

    def copy(self, root: Path, state: dict, arg: str) -> None:
        words = shlex.split(arg)
        flags = {w.split("=", 1)[0]: w.split("=", 1)[1] for w in words if w.startswith("--")}
        *sources, dest = [w for w in words if not w.startswith("--")]
        src_root = self.build(flags["--from"])[0] if "--from" in flags else ROOT
        dest_path = root / (dest if dest.startswith("/") else f"{state['workdir']}/{dest}").lstrip("/")
        into_folder = dest.endswith("/") or len(sources) > 1
        for source in sources:
            src = src_root / source.lstrip("/")
            target = dest_path / src.name if into_folder and not src.is_dir() else dest_path
            if src.is_dir() and "--from" in flags:
                copy_tree(src, target)
            elif src.is_dir():
                for path in sorted(src.rglob("*")):
                    if dockerignored(path.relative_to(src_root).as_posix(), self.ignore):
                        continue
                    out = target / path.relative_to(src)
                    out.parent.mkdir(parents=True, exist_ok=True)
                    if path.is_symlink():
                        os.symlink(os.readlink(path), out)
                    elif path.is_dir():
                        out.mkdir(exist_ok=True)
                    else:
                        shutil.copy2(path, out)
            else:
                target.parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(src, target, follow_symlinks=False)
            if "--chown" in flags:
                run(["chroot", str(root), "chown", "-R", flags["--chown"],
                     "/" + target.relative_to(root).as_posix()])

    def command(self, root: Path, state: dict, argv: list[str], env: dict | None = None,
                netns: str | None = None) -> list[str]:
        uid, gid, home = user_entry(root, state["user"])
        environment = {"HOME": home, **state["env"], **(env or {})}
        inner = ["/usr/bin/env", "-i", *[f"{k}={v}" for k, v in environment.items()],
                 "/bin/sh", "-c", f"cd {shlex.quote(state['workdir'])} && exec \"$@\"", "sh", *argv]
        user = ["--userspec", f"{uid}:{gid}"] if state["user"] else []
        prefix = ["ip", "netns", "exec", netns] if netns else []
        return [*prefix, "chroot", *user, str(root), *inner]

    def chroot(self, root: Path, state: dict, argv: list[str], **kwargs) -> None:
        with Mounts(root):
            run(self.command(root, state, argv, **kwargs))


def user_entry(root: Path, user: str | None) -> tuple[int, int, str]:
    """(uid, gid, home) of a stage's USER (a name or a uid) from its root's /etc/passwd, as the
    engine resolves it; an unknown uid runs with gid 0 and home /."""
    if user is None:
        return 0, 0, "/root"
    for line in (root / "etc/passwd").read_text().splitlines():
        name, _, uid, gid, _, home, _ = line.split(":")
        if user in (name, uid):
            return int(uid), int(gid), home
    return int(user), 0, "/"


class Mounts:
    """/proc, /sys and /dev of the host, mounted into a stage's root while a command runs."""

    def __init__(self, root: Path) -> None:
        self.root, self.done = root, []

    def __enter__(self):
        for path in ("proc", "sys", "dev"):
            target = self.root / path
            target.mkdir(exist_ok=True)
            subprocess.run(["mount", "--rbind", f"/{path}", str(target)], check=True)
            subprocess.run(["mount", "--make-rslave", str(target)], check=True)
            self.done.append(target)
        return self

    def __exit__(self, *exc) -> None:
        for target in reversed(self.done):
            subprocess.run(["umount", "-R", str(target)], check=False)


def exec_form(value: str) -> list[str]:
    value = value.strip()
    return json.loads(value) if value.startswith("[") else ["/bin/sh", "-c", value]


def check_flow(builder: Builder, runtime_root: Path, runtime: dict, compose: dict, server: subprocess.Popen,
               netns: str, work: Path, t0: float, planner_too: bool) -> None:
    """The service healthy by the image's own HEALTHCHECK, one solve, then (``planner_too``) the
    planner stage's entry point with compose's command against it."""
    # The image's HEALTHCHECK command, in the image, until it passes (start period 60 s, 3 retries).
    health = exec_form(runtime["healthcheck"].split(" CMD ", 1)[1])
    deadline = time.time() + 120
    while True:
        probe = subprocess.run(builder.command(runtime_root, runtime, health, netns=netns), capture_output=True)
        if probe.returncode == 0:
            break
        if server.poll() is not None or time.time() > deadline:
            print((work / "service.log").read_text()[-4000:])
            raise SystemExit("the service did not become healthy")
        time.sleep(2)
    print(f"healthy after {time.time() - t0:.0f} s", flush=True)
    # What the serving image must not carry: torch, MuJoCo, training checkpoints.
    lean = ("import importlib.util, pathlib, sys; heavy = [m for m in ('torch', 'mujoco') if importlib.util.find_spec(m)];"
            "pts = [str(p) for p in pathlib.Path('/opt/venv').rglob('*.pt')]; print('heavy', heavy, 'checkpoints', pts);"
            "sys.exit(1 if heavy or pts else 0)")
    run(builder.command(runtime_root, runtime, ["python", "-c", lean], netns=netns))
    # One map-mode solve from the host's SDK (the views rendered on the host), in the
    # service's network namespace: every returned goal valid.
    run(["ip", "netns", "exec", netns, sys.executable, "-c", SOLVE], env={**os.environ, "PYTHONPATH": str(ROOT)})
    if planner_too:
        planner_root, planner = builder.build(compose["services"]["planner"]["build"]["target"])
        with open(planner_root / "etc/hosts", "a") as hosts:
            hosts.write("127.0.0.1 viik\n")
        argv_planner = exec_form(planner["entrypoint"]) + compose["services"]["planner"]["command"]
        with Mounts(planner_root):
            run(builder.command(planner_root, planner, argv_planner, netns=netns, env={"VIIK_API_KEY": API_KEY}))
        path = json.loads((planner_root / "out/path.json").read_text())
        assert path["solved"] and path["goal_status"] == "ok", path
        print("planner path:", {k: (v if not isinstance(v, list) else f"{len(v)} items") for k, v in path.items()})


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work", default=str(ROOT / "build" / "image-check"))
    parser.add_argument("--planner", action="store_true", help="also build the planner stage and run it")
    args = parser.parse_args(argv)
    if os.geteuid() != 0 or not shutil.which("debootstrap"):
        raise SystemExit("image_check needs root and debootstrap (apt-get install debootstrap)")
    import yaml

    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    _, stages = parse_dockerfile((ROOT / "Dockerfile").read_text())
    compose = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    builder = Builder(work, stages)
    t0 = time.time()
    runtime_root, runtime = builder.build(compose["services"]["viik"]["build"]["target"])
    print(f"runtime stage built in {time.time() - t0:.0f} s", flush=True)

    service_env = {k: str(v) for k, v in compose["services"]["viik"]["environment"].items()}
    service_env["VIIK_API_KEY"] = API_KEY
    netns = "viik-image-check"
    subprocess.run(["ip", "netns", "del", netns], check=False, stderr=subprocess.DEVNULL)
    run(["ip", "netns", "add", netns])
    run(["ip", "netns", "exec", netns, "ip", "link", "set", "lo", "up"])
    try:
        with Mounts(runtime_root):
            cmd = builder.command(runtime_root, runtime, exec_form(runtime["cmd"]), env=service_env, netns=netns)
            print("+", " ".join(cmd), flush=True)
            log = open(work / "service.log", "w")
            server = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
            try:
                check_flow(builder, runtime_root, runtime, compose, server, netns, work, t0, args.planner)
            finally:
                # Stopped before its root's mounts go: a live process keeps them busy.
                server.terminate()
                try:
                    server.wait(30)
                except subprocess.TimeoutExpired:
                    server.kill()
    finally:
        subprocess.run(["ip", "netns", "del", netns], check=False)
    print(f"image check passed in {time.time() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
