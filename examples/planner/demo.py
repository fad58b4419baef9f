"""``make demo``: the service and the planner end to end, on loopback.

Starts ``viik serve`` with the shipped model on a free port, plans in each scene asked for
(default env-5, whose ready pose collides with the cage: the planner starts from the
nearest free state), writes ``path-<scene>.json`` and ``path-<scene>.png`` into ``--out``
and stops the service. Exit status 0 when every scene got a path.

    .venv/bin/python -m examples.planner.demo --scene env-5 --out scratch/demo
    .venv/bin/python -m examples.planner.demo --scene all --out scratch/demo
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from examples.planner.plan import plan
from viik.scenes import BUILTIN_SCENES
from viik.server_process import ServerProcess


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scene", default="env-5", help="a built-in scene id, or 'all'")
    parser.add_argument("--out", default="scratch/demo", help="folder for the paths and pictures")
    parser.add_argument("--seconds", type=float, default=5.0, help="OMPL's planning time per scene")
    args = parser.parse_args(argv)
    scenes = list(BUILTIN_SCENES) if args.scene == "all" else [args.scene]
    unknown = [s for s in scenes if s not in BUILTIN_SCENES]
    if unknown:
        parser.error(f"unknown scene {unknown[0]!r}; built-in scenes are {', '.join(BUILTIN_SCENES)} (or 'all')")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    solved = 0
    with ServerProcess(env={"VIIK_LOG_REQUESTS": "false"}) as server:
        print(f"viik serve is up at {server.url} (shipped model)")
        for scene in scenes:
            result = plan(server.url, scene, seconds=args.seconds, picture=out / f"path-{scene}.png")
            (out / f"path-{scene}.json").write_text(json.dumps(result))
            if result["solved"]:
                solved += 1
                print(f"{scene}: start {'moved to a free state' if result['start_adjusted'] else 'as given'}, "
                      f"target {result['target'][:3]}, {result['goals_found']} verified goals in "
                      f"{result['timings_ms']['total']:.0f} ms, path of {len(result['path'])} waypoints in "
                      f"{result['planning_s']} s -> {out / f'path-{scene}.png'}")
            else:
                print(f"{scene}: no path: {result['reason']}")
    print(f"{solved} of {len(scenes)} scenes planned; results in {out}/")
    return 0 if solved == len(scenes) else 1


if __name__ == "__main__":
    raise SystemExit(main())
