"""A planner that takes its goal states from viik and plans a path with OMPL.

1. Ask the service for verified collision-free IK solutions of the target pose
   (``collision_free_only``, ``refine``, ``verify``), from the workcell's camera images.
2. Give them all to OMPL as goal states (``ob.GoalStates``) and plan a joint-space path
   from the start configuration with RRT-Connect; the path's motion validity uses the same
   FCL checker as viik's verification.

Run against a running service (``make serve``)::

    python -m examples.planner.plan --url http://127.0.0.1:8000 --scene env-3 \
        --target 0.45 0.1 0.35 0 1 0 0 --out path.json
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
from pathlib import Path

import numpy as np

from viik.robot import PANDA

READY = PANDA.ready.tolist()


def plan(url: str, scene_id: str, target: list[float], start: list[float] = READY, goals: int = 200,
         seconds: float = 5.0, api_key: str | None = None, views_dir: Path | None = None, seed: int = 0) -> dict:
    """Goals from the service, then an OMPL path; returns a JSON-able result."""
    from ompl import base as ob
    from ompl import geometric as og
    from viik_client import Client, Pose, load_views

    from viik.collision import CollisionChecker
    from viik.scenes import load_scene

    if views_dir is None:
        from viik.cli import main as viik_main

        views_dir = Path(tempfile.mkdtemp())
        viik_main(["scenes", "render", scene_id, "--out", str(views_dir), "--config", " ".join(map(str, start))])
    pose = Pose(tuple(target[:3]), tuple(target[3:]))
    with Client(url, api_key=api_key, timeout=60) as client:
        result = client.solve(load_views(views_dir), [pose], num_solutions=goals, collision_free_only=True,
                              refine=True, verify=True, scene_id=scene_id, seed=seed)
    goal_configs = result.results[0].collision_free()
    out = {"goals_requested": goals, "goals_found": len(goal_configs), "timings_ms": result.timings_ms,
           "solved": False, "path": []}
    if not goal_configs:
        return out

    checker = CollisionChecker(load_scene(scene_id))
    space = ob.RealVectorStateSpace(7)
    bounds = ob.RealVectorBounds(7)
    for i in range(7):
        bounds.setLow(i, float(PANDA.lower[i]))
        bounds.setHigh(i, float(PANDA.upper[i]))
    space.setBounds(bounds)
    setup = og.SimpleSetup(space)

    def valid(state) -> bool:
        q = np.array([[state[i] for i in range(7)]])
        labels = checker.check(q)
        return not labels.self_collision[0] and not labels.env_collision[0]

    setup.setStateValidityChecker(valid)
    space.setup()
    si = setup.getSpaceInformation()
    si.setStateValidityCheckingResolution(0.01)
    start_state = space.allocState()
    for i, v in enumerate(start):
        start_state[i] = float(v)
    setup.setStartState(start_state)
    goal_states = ob.GoalStates(si)
    for q in goal_configs:
        s = space.allocState()
        for i, v in enumerate(q):
            s[i] = float(v)
        goal_states.addState(s)
    setup.setGoal(goal_states)
    setup.setPlanner(og.RRTConnect(si))
    if setup.solve(seconds) and setup.haveExactSolutionPath():
        setup.simplifySolution()
        path = setup.getSolutionPath()
        path.interpolate(50)
        out["solved"] = True
        out["path"] = [[path.getState(k)[i] for i in range(7)] for k in range(path.getStateCount())]
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--url", default="http://127.0.0.1:8000")
    parser.add_argument("--scene", default="env-3")
    parser.add_argument("--target", type=float, nargs=7, required=True, metavar=("X", "Y", "Z", "QW", "QX", "QY", "QZ"))
    parser.add_argument("--start", type=float, nargs=7, default=READY)
    parser.add_argument("--goals", type=int, default=200)
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--api-key", default=os.environ.get("VIIK_API_KEY"), help="default: $VIIK_API_KEY")
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    result = plan(args.url, args.scene, args.target, args.start, args.goals, args.seconds, args.api_key)
    print(f"{result['goals_found']} verified goals; path {'found' if result['solved'] else 'not found'} "
          f"({len(result['path'])} waypoints); service timings {result['timings_ms']}")
    if args.out:
        Path(args.out).write_text(json.dumps(result))
    return 0 if result["solved"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
