"""A planner that takes its goal states from viik and plans a path with OMPL.

1. Check the start state against the scene; where it collides (the ready pose does in
   env-5), start from the nearest free state instead and say so, or stop and say why.
2. Take the workcell's camera images with the robot at the start (here: render them).
3. Ask the service for verified collision-free IK solutions of the target pose
   (``collision_free_only``, ``refine``, ``verify``, ordered nearest to the start).
4. Give them all to OMPL as goal states (``ob.GoalStates``) and plan a joint-space path
   with RRT-Connect; motion validity uses the same FCL checker as viik's verification.
5. Write the path as JSON and, with ``--picture``, the front and left views at five
   waypoints.

Without ``--target`` the planner picks a reachable one for the scene: the first of a list
of top-down grasp poses over the table whose closed-form solution set has free
configurations in the scene.

Run against a running service (``make serve``; ``make demo`` does both)::

    .venv/bin/python -m examples.planner.plan --url http://127.0.0.1:8000 --scene env-5 \
        --out scratch/path.json --picture scratch/path.png
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from viik.collision.free_state import free_configuration, is_free
from viik.robot import PANDA
from viik.scenes import BUILTIN_SCENES, Scene, load_scene

#: Top-down grasp poses over the table (x, y, z, qw, qx, qy, qz), tried in this order.
CANDIDATE_TARGETS = [(x, y, z, 0.0, 1.0, 0.0, 0.0) for z in (0.35, 0.45, 0.25, 0.55)
                     for x in (0.45, 0.55, 0.4, 0.6) for y in (0.1, -0.1, 0.0, 0.2, -0.2)]


def free_goal_count(scene: Scene, target: list[float]) -> int:
    """Free configurations among the closed form's dense q7 sweep of ``target`` (0: unreachable or blocked)."""
    from viik.ik.analytic_ik import feasible_q7
    from viik.robot.geometry import Pose

    T = Pose(position=list(target[:3]), orientation=dict(zip("wxyz", target[3:]))).matrix()
    _, solutions, valid = feasible_q7(T)
    q = solutions[valid]
    return int(is_free(scene, q, robot=PANDA).sum()) if len(q) else 0


def pick_target(scene: Scene, min_free: int = 20) -> list[float] | None:
    """The first of :data:`CANDIDATE_TARGETS` with at least ``min_free`` free solutions."""
    for target in CANDIDATE_TARGETS:
        if free_goal_count(scene, list(target)) >= min_free:
            return list(target)
    return None


def plan(url: str, scene_id: str, target: list[float] | None = None, start: list[float] | None = None,
         goals: int = 200, seconds: float = 5.0, api_key: str | None = None, views_dir: Path | None = None,
         seed: int = 0, picture: Path | None = None) -> dict:
    """Goals from the service, then an OMPL path; returns a JSON-able result.

    ``result["solved"]`` says whether a path was found; ``result["reason"]`` says why not.
    """
    from viik_client import Client, Pose, load_views

    scene = load_scene(scene_id)
    out: dict = {"scene": scene_id, "solved": False, "path": [], "reason": None}
    wanted = np.asarray(PANDA.ready if start is None else start, float)
    q_start = free_configuration(scene, wanted, robot=PANDA)
    if q_start is None:
        out["reason"] = "the start state collides with the scene and no free state was found near it"
        return out
    out["start"] = q_start.tolist()
    out["start_adjusted"] = not np.array_equal(q_start, wanted)
    if out["start_adjusted"]:
        print(f"start state {np.round(wanted, 3).tolist()} collides with {scene_id}; "
              f"starting from the nearest free state {np.round(q_start, 3).tolist()}")
    if target is None:
        target = pick_target(scene)
        if target is None:
            out["reason"] = f"none of the candidate targets has free IK solutions in {scene_id}"
            return out
    out["target"] = list(target)

    with tempfile.TemporaryDirectory(prefix="viik-views-") as tmp:
        if views_dir is None:
            # The cameras see the robot where it stands: render the views at the start state.
            from viik.cli import main as viik_main

            views_dir = Path(tmp)
            viik_main(["scenes", "render", scene_id, "--out", str(views_dir), "--config",
                       " ".join(map(str, q_start))])
        pose = Pose.from_wxyz(tuple(target[:3]), tuple(target[3:]))
        with Client(url, api_key=api_key, timeout=60) as client:
            result = client.solve(load_views(views_dir), [pose], num_solutions=goals, collision_free_only=True,
                                  refine=True, verify=True, scene_id=scene_id, seed=seed,
                                  seed_configuration=q_start.tolist())
    res = result.results[0]
    goal_configs = res.collision_free()
    out.update(goals_requested=goals, goals_found=len(goal_configs), goal_status=res.status,
               timings_ms=result.timings_ms.model_dump())
    if not goal_configs:
        out["reason"] = f"the service found no verified-free goal ({res.status})"
        return out

    t0 = time.perf_counter()
    path = _rrt_connect(scene, q_start, goal_configs, seconds)
    out["planning_s"] = round(time.perf_counter() - t0, 3)
    if path is None:
        out["reason"] = f"OMPL found no path in {seconds:g} s"
        return out
    out["solved"], out["path"] = True, path
    if picture is not None:
        write_path_picture(scene, np.asarray(path), Path(picture))
        out["picture"] = str(picture)
    return out


def _rrt_connect(scene: Scene, start: np.ndarray, goals: list[list[float]], seconds: float) -> list | None:
    from ompl import base as ob
    from ompl import geometric as og
    from ompl import util as ou

    from viik.collision import CollisionChecker

    ou.setLogLevel(ou.LOG_WARN)   # OMPL's info lines would bury the result

    checker = CollisionChecker(scene, robot=PANDA)
    space = ob.RealVectorStateSpace(PANDA.dof)
    bounds = ob.RealVectorBounds(PANDA.dof)
    for i in range(PANDA.dof):
        bounds.setLow(i, float(PANDA.lower[i]))
        bounds.setHigh(i, float(PANDA.upper[i]))
    space.setBounds(bounds)
    setup = og.SimpleSetup(space)

    def valid(state) -> bool:
        labels = checker.check(np.array([[state[i] for i in range(PANDA.dof)]]))
        return not labels.self_collision[0] and not labels.env_collision[0]

    setup.setStateValidityChecker(valid)
    space.setup()
    si = setup.getSpaceInformation()
    si.setStateValidityCheckingResolution(0.01)

    def state(q):
        s = space.allocState()
        for i, v in enumerate(q):
            s[i] = float(v)
        return s

    setup.setStartState(state(start))
    goal_states = ob.GoalStates(si)
    for q in goals:
        goal_states.addState(state(q))
    setup.setGoal(goal_states)
    setup.setPlanner(og.RRTConnect(si))
    if not (setup.solve(seconds) and setup.haveExactSolutionPath()):
        return None
    setup.simplifySolution()
    path = setup.getSolutionPath()
    path.interpolate(50)
    return [[path.getState(k)[i] for i in range(PANDA.dof)] for k in range(path.getStateCount())]


def write_path_picture(scene: Scene, path: np.ndarray, out: Path, frames: int = 5, size: int = 256) -> None:
    """The front (top row) and left (bottom row) views at ``frames`` waypoints, start to goal."""
    from PIL import Image

    from viik.vision.render import DEFAULT_RIG, SceneRenderer

    rig = DEFAULT_RIG.subset(["front", "left"]).resampled(size, size)
    renderer = SceneRenderer(scene, rig, robot=PANDA)
    try:
        picks = np.linspace(0, len(path) - 1, frames).round().astype(int)
        shots = [renderer.render(path[k]) for k in picks]
    finally:
        renderer.close()
    rows = [np.concatenate([s[name] for s in shots], axis=1) for name in ("front", "left")]
    out.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.concatenate(rows, axis=0)).save(out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--url", default="http://127.0.0.1:8000", help="the viik service")
    parser.add_argument("--scene", default="env-3", choices=list(BUILTIN_SCENES), help="built-in scene")
    parser.add_argument("--target", type=float, nargs=7, default=None, metavar=("X", "Y", "Z", "QW", "QX", "QY", "QZ"),
                        help="TCP target (default: a reachable one picked for the scene)")
    parser.add_argument("--start", type=float, nargs=7, default=None, metavar="Q",
                        help="start configuration (default: the ready pose, or the nearest free state)")
    parser.add_argument("--goals", type=int, default=200, help="goal states asked from the service")
    parser.add_argument("--seconds", type=float, default=5.0, help="OMPL's planning time")
    parser.add_argument("--api-key", default=None, help="bearer key (default: $VIIK_API_KEY)")
    parser.add_argument("--out", default=None, help="write the result (path included) here as JSON")
    parser.add_argument("--picture", default=None, help="write a PNG of the path here")
    args = parser.parse_args(argv)
    result = plan(args.url, args.scene, args.target, args.start, args.goals, args.seconds,
                  args.api_key or os.environ.get("VIIK_API_KEY"), picture=args.picture)
    if result["solved"]:
        print(f"{args.scene}: {result['goals_found']} verified goals from viik "
              f"({result['timings_ms']['total']:.0f} ms); path found in {result['planning_s']} s "
              f"({len(result['path'])} waypoints)")
    else:
        print(f"{args.scene}: no path: {result['reason']}")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(result))
    return 0 if result["solved"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
