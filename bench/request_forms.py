"""What a map-mode request's form costs: everything inline against keys and a sparse response.

A planner in a static workcell sends the same images and scene with every request. This
starts one ``viik serve`` (VIIK_THREADS=2, VIIK_CHECK_PROCESSES=2, VIIK_PIN_CHECK_WORKERS=true)
and sends it 1000-goal map-mode requests (``collision_free_only``, ``refine``, ``verify``)
through the SDK in three forms, in turn on the same targets (the order rotated per repeat):

- **inline**: the images and the scene in every body, every response field
  (``Client(reuse_images=False)``, ``scene=...``);
- **keys**: the images by ``image_key`` (the SDK's default) and the scene by ``scene_key``,
  every response field;
- **keys + fields=[]**: the same, asking for the goals alone (``fields=[]``): a third of the
  bytes, and in map mode the closed-form goals are not scored.

Scenes: env-1 (5 random and 5 hard targets of :mod:`bench.map_mode`) and env-1 with one
mesh obstacle of 20 480 faces (an icosphere, 5 random targets), as a perceived object would be
sent. Each figure is the median over targets of the per-target median client-side latency.

Run: ``python -m bench.request_forms [--repeats 3] [--json docs/bench/request_forms.json]``.
"""

from __future__ import annotations

import argparse
import base64
import gc
import itertools
import json
import time
from pathlib import Path

import numpy as np

from bench.map_mode import _png_views, _targets
from viik.files import atomic_write_text
from viik.robot.geometry import matrix_to_quaternion
from viik.scenes import Scene, load_scene
from viik.server_process import ServerProcess

FORMS = ("inline", "keys", "keys + fields=[]")
ROOT = Path(__file__).resolve().parent.parent


def _mesh_scene() -> Scene:
    import trimesh

    ball = trimesh.creation.icosphere(subdivisions=5, radius=0.12)
    obstacles = load_scene("env-1").model_dump(mode="json")["obstacles"]
    obstacles.append({"type": "mesh", "vertices": ball.vertices.tolist(), "faces": ball.faces.tolist(),
                      "position": [0.45, -0.35, 0.35]})
    return Scene(name="env-1 + mesh", obstacles=obstacles)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default=None)
    parser.add_argument("--targets", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", default=str(ROOT / "docs" / "bench" / "request_forms.json"))
    args = parser.parse_args(argv)
    from viik_client import Client, Pose

    env = {"VIIK_THREADS": "2", "VIIK_CHECK_PROCESSES": "2", "VIIK_PIN_CHECK_WORKERS": "true",
           "VIIK_LOG_REQUESTS": "false", "VIIK_API_KEY": None, "VIIK_MAX_BODY_BYTES": str(64 * 2**20)}
    cases = [("env-1", load_scene("env-1"), False), ("env-1, hard", load_scene("env-1"), True),
             ("env-1 + 20 480-face mesh", _mesh_scene(), False)]
    moved = itertools.count(1)
    rows = []
    with ServerProcess(args.model, env=env) as server, Client(server.url, timeout=120) as keyed, \
            Client(server.url, timeout=120, reuse_images=False) as inline:
        for label, scene, hard in cases:
            robot_q, targets = _targets(scene, args.targets, hard, np.random.default_rng(0))
            views = {name: base64.b64decode(text) for name, text in _png_views(load_scene("env-1"), robot_q).items()}
            scene_json = scene.model_dump(mode="json")
            scene_key = [None]

            def solve(T, form, scene_json=scene_json, views=views, scene_key=scene_key):
                p = T[:3, 3].tolist()
                p[0] += next(moved) * 1e-10        # a new target every time, as in bench.map_mode
                pose = Pose(tuple(p), tuple(matrix_to_quaternion(T[None, :3, :3])[0].tolist()))
                client = inline if form == "inline" else keyed
                by = {"scene": scene_json} if form == "inline" or scene_key[0] is None else {"scene_key": scene_key[0]}
                gc.collect()
                gc.disable()
                try:
                    t0 = time.perf_counter()
                    answer = client.solve(views, [pose], num_solutions=1000, collision_free_only=True, refine=True,
                                          verify=True, seed=0, fields=[] if form.endswith("[]") else None, **by)
                    elapsed = time.perf_counter() - t0
                finally:
                    gc.enable()
                scene_key[0] = answer.scene_key
                assert answer.results[0].found == 1000, answer.results[0].status
                return elapsed

            for form in FORMS:                     # warm: the images' code, the scene's checkers
                solve(targets[0], form)
            times = {form: [[] for _ in targets] for form in FORMS}
            for r in range(args.repeats):
                order = FORMS[r % len(FORMS):] + FORMS[:r % len(FORMS)]
                for t, T in enumerate(targets):
                    for form in order:
                        times[form][t].append(solve(T, form))
            row = {"case": label, "targets": len(targets), "repeats": args.repeats,
                   **{f"{form}_ms": 1000 * float(np.median([np.median(v) for v in times[form]])) for form in FORMS},
                   "times_s": {form: [[round(x, 5) for x in v] for v in times[form]] for form in FORMS}}
            rows.append(row)
            print(f"{label:26s} " + "  ".join(f"{form}: {row[f'{form}_ms']:.1f} ms" for form in FORMS), flush=True)
    atomic_write_text(Path(args.json), json.dumps({"rows": rows}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
