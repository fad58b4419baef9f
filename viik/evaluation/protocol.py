"""The evaluation protocol's fixed parts: the held-out workcells, each scene's seed, the
targets and image sets drawn for a scene, and the figures' arithmetic. :mod:`viik.evaluation.evaluate`,
the margin calibration and the benchmarks draw from here, so that each judges the same
targets and images for the same seed."""

from __future__ import annotations

import numpy as np

from viik.collision import free_configurations
from viik.robot import PANDA
from viik.scenes import Scene, generate_workcell
from viik.vision.render import SceneRenderer

__all__ = ["EvaluationError", "blank_scene", "draw_targets", "evaluation_inputs", "evaluation_seed", "finite_mean",
           "held_out_workcells", "image_set", "percent"]


class EvaluationError(RuntimeError):
    """A bad model directory or scene name; the message names it."""


def held_out_workcells(n: int = 24) -> list[Scene]:
    """n held-out workcells: the first test seeds, taken so that every family (and "open",
    no family) appears about equally often and both with and without a back wall."""
    from viik.scenes import FAMILIES, WORKCELL_TEST_SEEDS

    kinds = list(FAMILIES) + ["open"]
    per_kind = {k: 0 for k in kinds}
    walls = {k: 0 for k in kinds}
    chosen = []
    for seed in WORKCELL_TEST_SEEDS:
        scene = generate_workcell(seed)
        kind = scene.family
        has_wall = any(o.name == "back_wall" for o in scene.obstacles)
        quota = -(-n // len(kinds))
        # alternate walls within a family so that both kinds are evaluated
        if per_kind[kind] >= quota or (walls[kind] > per_kind[kind] // 2 and has_wall):
            continue
        per_kind[kind] += 1
        walls[kind] += has_wall
        chosen.append(scene)
        if len(chosen) == n:
            break
    return chosen


def _free_targets(scene: Scene, n: int, rng: np.random.Generator) -> np.ndarray:
    return free_configurations(scene, n, rng, robot=PANDA)


def evaluation_seed(group: str, index: int, seed: int = 12345) -> int:
    """The seed :func:`evaluate_model` (default ``seed``) gives the ``index``-th scene of a group
    ("builtin" or "unseen"): it fixes that scene's targets and image sets."""
    return seed + 1000 * index + (0 if group == "builtin" else 500_000)


def draw_targets(scene: Scene, poses: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(the robot's configuration in the images, ``poses`` target configurations): free ones, the first drawn first."""
    q = _free_targets(scene, poses + 1, rng)
    return q[0], q[1:]


def evaluation_inputs(scene: Scene, rig, poses: int, seed: int) -> tuple[np.ndarray, list[np.ndarray]]:
    """(``poses`` target configurations, the "own" image set) that :func:`evaluate_model` draws
    for ``scene`` with this per-scene ``seed`` (:func:`evaluation_seed`): the same draws in the
    same order, so that a benchmark judges the evaluation's own targets and images."""
    rng = np.random.default_rng(seed)
    robot_q, targets_q = draw_targets(scene, poses, rng)
    return targets_q, image_set(scene, rig, rng, robot_q)


def image_set(scene: Scene, rig, rng: np.random.Generator, robot_q: np.ndarray | None = None) -> list[np.ndarray]:
    """The views of ``scene`` from ``rig``, (3, H, W) each in rig order, the robot at ``robot_q``."""
    if robot_q is None:
        robot_q = _free_targets(scene, 1, rng)[0]
    renderer = SceneRenderer(scene, rig, robot=PANDA)
    try:
        views = renderer.render(robot_q, seed=int(rng.integers(2**31)))
    finally:
        renderer.close()
    return [views[name].transpose(2, 0, 1) for name in rig.names]


def blank_scene(scene: Scene) -> Scene:
    """The scene's own table only: what the cameras see with every obstacle removed."""
    table = [o for o in scene.obstacles if o.name == "table"] or scene.obstacles[:1]
    return Scene(name=f"{scene.name}-blank", obstacles=table)


def finite_mean(values) -> float:
    values = [v for v in values if v == v]
    return float(np.mean(values)) if values else float("nan")


def percent(x: float) -> float:
    return 100 * x if x == x else float("nan")
