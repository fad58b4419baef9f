"""The runtime at two commits side by side: ``Engine.solve`` timings, passes alternated.

Each pass runs ``Engine.solve`` in a fresh process whose working directory is one tree (a
checkout or ``git worktree`` of a commit), so that tree's ``viik`` is the one imported: the
same six rows (raw 1 x 1000 and 64 x 100; refined and verified 1 x 1000; map mode 1000 in
env-3 and env-5, 64 x 100 in env-3) on env-3's rendered views and the hand poses of free
configurations there. Passes alternate (before, after, after, before, ...); the report
holds each row's median over all calls.

Run: ``git worktree add /tmp/before <commit>`` then
``python -m bench.ab /tmp/before . --json docs/bench/refactor-ab.json``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

#: What a pass runs, as source, so that any tree (even one without this file) can run it.
WORKER = r'''# One pass: the runtime alone, in this process; run with the working directory a tree.
import json, sys, time
import numpy as np


def main():
    try:
        from viik.robot.geometry import pose_matrix
    except ImportError:
        from viik.geometry import pose_matrix
    from viik.inference import Engine
    from viik.inference.images import decode_views
    from viik.scenes import load_scene
    from viik.shipped_models import DEFAULT_MODEL_DIR
    views = {k: bytes.fromhex(v) for k, v in json.loads(open(sys.argv[1]).read())["views"].items()}
    poses = json.loads(open(sys.argv[1]).read())["poses"]
    targets = [pose_matrix(p[0], p[1]) for p in poses]
    engine = Engine(DEFAULT_MODEL_DIR, threads=2, check_processes=2)
    engine.warm_up()
    code = engine.encode_images(decode_views(views, engine.rig), engine.rig)
    env3, env5 = load_scene("env-3"), load_scene("env-5")
    rows = {
        "raw 1x1000": (targets[:1], dict(n=1000, refine=False, verify=False, scene=None)),
        "refine+verify 1x1000 env-3": (targets[:1], dict(n=1000, refine=True, verify=True, scene=env3)),
        "raw 64x100": (targets, dict(n=100, refine=False, verify=False, scene=None)),
        "map mode 1000 env-3": (targets[1:2], dict(n=1000, refine=True, verify=True, scene=env3,
                                                  collision_free_only=True)),
        "map mode 1000 env-5": (targets[2:3], dict(n=1000, refine=True, verify=True, scene=env5,
                                                  collision_free_only=True)),
        "map mode 64x100 env-3": (targets, dict(n=100, refine=True, verify=True, scene=env3, collision_free_only=True)),
    }
    try:
        from viik.inference import SolveOptions

        def solve(T, **kw):
            return engine.solve(code, T, SolveOptions(**kw))
    except ImportError:     # a tree from before the options value
        def solve(T, **kw):
            return engine.solve(code, T, **kw)
    out = {}
    for name, (T, kw) in rows.items():
        solve(T, seed=0, scores=False, **kw)
        times = []
        for r in range(int(sys.argv[2])):
            t0 = time.perf_counter()
            solve(T, seed=r, scores=False, **kw)
            times.append(1000 * (time.perf_counter() - t0))
        out[name] = times
    engine.checks.close()
    print("RESULT " + json.dumps(out))


if __name__ == "__main__":
    main()
'''


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("before", help="the tree of the earlier commit")
    parser.add_argument("after", help="the tree of the later commit")
    parser.add_argument("--passes", type=int, default=4)
    parser.add_argument("--calls", type=int, default=5, help="timed calls per row and pass")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    from bench.gpu import _poses, _views

    views, poses = _views(), _poses(64)
    with tempfile.NamedTemporaryFile("w", suffix=".json", delete=False) as spec:
        json.dump({"views": {k: v.hex() for k, v in views.items()},
                   "poses": [[list(p.position), list(p.orientation)] for p in poses]}, spec)
    order = [("before", args.before), ("after", args.after)]
    runs: dict[str, dict[str, list[float]]] = {"before": {}, "after": {}}
    for k in range(args.passes):
        for label, tree in (order if k % 2 == 0 else order[::-1]):
            r = subprocess.run([sys.executable, "-c", WORKER, spec.name, str(args.calls)], cwd=tree,
                               capture_output=True, text=True, timeout=900)
            line = next((x for x in r.stdout.splitlines() if x.startswith("RESULT ")), None)
            if line is None:
                raise SystemExit(f"{tree}: the pass failed:\n{r.stderr[-2000:]}")
            for name, t in json.loads(line[7:]).items():
                runs[label].setdefault(name, []).extend(t)
            print(label, k, flush=True)
    commits = {label: subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=tree, capture_output=True,
                                     text=True).stdout.strip() for label, tree in order}
    report = {"date": time.strftime("%Y-%m-%d"), "commits": commits,
              "protocol": f"Engine.solve in-process (2 onnxruntime threads, 2 check processes, scores=False); "
                          f"{args.calls} calls a row per pass, {args.passes} passes alternated; median",
              "rows": {name: {"before_ms": round(float(np.median(runs["before"][name])), 1),
                              "after_ms": round(float(np.median(runs["after"][name])), 1)} for name in runs["before"]}}
    if args.json:
        args.json.write_text(json.dumps(report, indent=1) + "\n")
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
