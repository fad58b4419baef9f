"""``viik evaluate-rigs``: image-only goals under the user's cameras, judged exactly.

For each condition (a kind of rig, a calibration error, a colour response, a kind of
obstacle) and each held-out workcell (:data:`viik.scenes.WORKCELL_TEST_SEEDS`, never trained
on): a fresh image set is rendered from the condition's true cameras with the robot at a
random free configuration; the engine is given the images (through the condition's colour
response) and the rig as the user's calibration states it. Then, per collision-free target
pose, ``collision_free_only`` with refinement and **no scene** (what a user without a map
gets, :meth:`viik.inference.engine.Engine.solve`) for ``samples`` goals; every returned
goal is checked exactly with FCL against the true workcell. Reported per condition:

- ``env_pct``: environment collisions among all returned image-only goals;
- ``at_least_half_pct``: share of targets that get at least half of the goals asked for;
- ``hard_auc``: per-pose ROC-AUC of the predicted score on the refined solution set
  (``samples`` per target, all returned), over hard targets, those with 10-90 % of it free;
- per workcell: the same two figures, so a miss can be traced to a kind of cell.

Conditions (:data:`CONDITIONS`): the default rig; random rigs of 4, 3 and 2 views from
:data:`viik.vision.rig.ENVELOPE`; the default rig with a calibration error of 2 cm / 1 deg and of
5 cm / 2 deg; with per-channel gains and gamma in 0.8-1.25; four views at 640 x 480; and
workcells with mesh obstacles seen from the default rig.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from viik.collision import CollisionChecker, free_configurations
from viik.files import atomic_write_text
from viik.inference.solve_options import SolveOptions
from viik.metrics import roc_auc
from viik.robot import PANDA
from viik.scenes import WORKCELL_TEST_SEEDS, Scene, generate_workcell
from viik.vision.render import SceneRenderer
from viik.vision.rig import DEFAULT_RIG, ENVELOPE, CameraRig, RigEnvelope, perturb_rig, sample_rig

__all__ = ["Condition", "CONDITIONS", "evaluate_rigs", "markdown_table", "colour_response", "evaluation_workcells"]


@dataclass(frozen=True)
class Condition:
    """One row of the table: which cameras, what the user's calibration and colours do to them."""

    name: str
    views: int | None = None               # random rigs of this many views; None: the default rig
    resolution: tuple[int, int] | None = None
    calibration_m: float = 0.0
    calibration_deg: float = 0.0
    colour: bool = False
    meshes: bool = False


CONDITIONS = (
    Condition("today's rig"),
    Condition("random 4-view rigs", views=4),
    Condition("random 3-view rigs", views=3),
    Condition("random 2-view rigs", views=2),
    Condition("calibration error 2 cm / 1 deg", calibration_m=0.02, calibration_deg=1.0),
    Condition("calibration error 5 cm / 2 deg", calibration_m=0.05, calibration_deg=2.0),
    Condition("per-channel gains and gamma 0.8-1.25", colour=True),
    Condition("4 views at 640x480", views=4, resolution=(640, 480)),
    Condition("mesh obstacles, today's rig", meshes=True),
)


def colour_response(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Another camera's colours: a gain per channel and a gamma, each uniform in 0.8-1.25,
    ``255 (g_c I / 255)^gamma``."""
    gain = rng.uniform(0.8, 1.25, 3)
    gamma = rng.uniform(0.8, 1.25)
    x = np.clip(image.astype(np.float64) / 255 * gain, 0, 1) ** gamma
    return np.round(255 * x).astype(np.uint8)


def evaluation_workcells(n: int, meshes: bool) -> list[Scene]:
    """The first ``n`` held-out workcells (with at least one mesh obstacle where ``meshes``)."""
    out = []
    for seed in WORKCELL_TEST_SEEDS:
        scene = generate_workcell(seed)
        if meshes and not any(o.type == "mesh" for o in scene.obstacles):
            continue
        out.append(scene)
        if len(out) == n:
            return out
    return out


def _true_rig(condition: Condition, rng: np.random.Generator, envelope: RigEnvelope) -> CameraRig:
    if condition.views is None:
        return DEFAULT_RIG
    if condition.resolution is not None:
        envelope = RigEnvelope(**{**envelope.__dict__, "resolutions": (condition.resolution,)})
    return sample_rig(rng, condition.views, envelope)


def _scene_figures(engine, scene: Scene, condition: Condition, targets: int, samples: int, seed: int,
                   margin: float | None = None) -> dict:
    rng = np.random.default_rng(seed)
    q = free_configurations(scene, targets + 1, rng, robot=PANDA)
    robot_q, target_q = q[0], q[1:]
    rig = _true_rig(condition, rng, ENVELOPE)
    renderer = SceneRenderer(scene, rig, robot=PANDA)
    try:
        views = renderer.render(robot_q, seed=int(rng.integers(2**31)))
    finally:
        renderer.close()
    images = [views[v.name] for v in rig.views]
    if condition.colour:
        images = [colour_response(image, rng) for image in images]
    given = perturb_rig(rig, rng, condition.calibration_m, condition.calibration_deg) \
        if condition.calibration_m or condition.calibration_deg else rig
    t0 = time.perf_counter()
    code = engine.encode_images([image.transpose(2, 0, 1) for image in images], given)
    encode_ms = 1000 * (time.perf_counter() - t0)
    checker = CollisionChecker(scene, robot=PANDA)
    T_targets = engine.robot.tcp_transform(target_q)
    counts, collide, aucs = [], [], []
    for k, T in enumerate(T_targets):
        (goals,), _ = engine.solve(code, [T], SolveOptions(n=samples, refine=True, verify=False, seed=seed + k,
                                                           collision_free_only=True, env_margin=margin))
        counts.append(len(goals.configurations))
        if len(goals.configurations):
            collide.append(checker.check(goals.configurations).env_collision)
        (everything,), _ = engine.solve(code, [T], SolveOptions(n=samples, refine=True, verify=False, seed=seed + k))
        env = checker.check(everything.configurations).env_collision
        if 0.1 <= 1 - env.mean() <= 0.9:
            aucs.append(roc_auc(everything.env_score, env))
    returned = np.concatenate(collide) if collide else np.zeros(0, bool)
    return {"scene": scene.name, "views": len(rig.views), "goals": int(len(returned)),
            "colliding_goals": int(returned.sum()), "targets": targets,
            "targets_at_least_half": int(sum(c >= samples / 2 for c in counts)), "hard_aucs": aucs,
            "encode_ms": encode_ms}


def _summary(rows: list[dict]) -> dict:
    goals = sum(r["goals"] for r in rows)
    aucs = [a for r in rows for a in r["hard_aucs"]]
    return {"env_pct": 100 * sum(r["colliding_goals"] for r in rows) / max(goals, 1),
            "at_least_half_pct": 100 * sum(r["targets_at_least_half"] for r in rows) / max(sum(r["targets"] for r in rows), 1),
            "hard_auc": float(np.nanmean(aucs)) if aucs else float("nan"), "hard_targets": len(aucs),
            "goals": goals, "encode_ms_median": float(np.median([r["encode_ms"] for r in rows]))}


def evaluate_rigs(model_dir: Path, out: Path | None = None, scenes: int = 12, targets: int = 8, samples: int = 200,
                  seed: int = 2026, conditions: tuple[Condition, ...] = CONDITIONS, threads: int = 2,
                  log=print, margin: float | None = None) -> dict:
    """Every condition's figures (module docstring) for the model in ``model_dir``; written to
    ``out``/rigs.json and rigs.md when given. ``margin``: the request's ``env_margin_m`` (None:
    the model card's)."""
    from viik.inference.engine import Engine

    engine = Engine(Path(model_dir), threads=threads, check_processes=1)
    result = {"model": engine.model_id, "scenes": scenes, "targets_per_scene": targets, "samples": samples,
              "seed": seed, "margin_m": engine.env_margin if margin is None else margin, "conditions": {}}
    started = time.time()
    for c_index, condition in enumerate(conditions):
        rows = [_scene_figures(engine, scene, condition, targets, samples, seed + 1000 * c_index + i, margin)
                for i, scene in enumerate(evaluation_workcells(scenes, condition.meshes))]
        summary = _summary(rows)
        result["conditions"][condition.name] = {"summary": summary, "workcells": rows}
        log(f"{condition.name}: env {summary['env_pct']:.2f} %, >= half {summary['at_least_half_pct']:.0f} %, "
            f"hard AUC {summary['hard_auc']:.3f} ({summary['hard_targets']} targets), "
            f"{time.time() - started:.0f} s")
    engine.checks.close()
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_text(out / "rigs.json", json.dumps(result, indent=1))
        atomic_write_text(out / "rigs.md", markdown_table(result))
    return result


def markdown_table(result: dict) -> str:
    """The conditions as the README's table."""
    lines = ["| rig / condition | env collisions among image-only goals | targets with ≥ half the goals | "
             "hard-target AUC | goals |", "|---|---|---|---|---|"]
    for name, entry in result["conditions"].items():
        s = entry["summary"]
        lines.append(f"| {name} | {s['env_pct']:.2f} % | {s['at_least_half_pct']:.0f} % | {s['hard_auc']:.3f} "
                     f"({s['hard_targets']}) | {s['goals']} |")
    lines += ["", "Per workcell: colliding / returned image-only goals, targets with at least half the goals "
              f"asked for (of {result['targets_per_scene']}).", ""]
    names = list(result["conditions"])
    scenes = [row["scene"] for row in result["conditions"][names[0]]["workcells"]]
    lines += ["| workcell | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
    for i, scene in enumerate(scenes):
        cells = []
        for name in names:
            rows = result["conditions"][name]["workcells"]
            r = rows[i] if i < len(rows) else None
            label = "" if r is None or r["scene"] == scene else f"{r['scene']}: "
            cells.append("" if r is None else f"{label}{r['colliding_goals']}/{r['goals']}, {r['targets_at_least_half']}")
        lines.append(f"| {scene} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
