"""``viik evaluate``: paper-style tables for an exported model (what the service runs).

Protocol, per scene (the ten built-ins, plus five procedural scenes no training set
contains):

* a fresh image set: the robot drawn at a random configuration with a seed outside the
  training data, the nominal rig (no jitter);
* P test poses: TCP poses of uniformly drawn configurations that are free of self- and
  environment collision (a planner's goals are reachable), never seen in training;
* 1000 samples per pose through the exported ONNX sampler.

Reported: raw position (mm) and angular (deg) error; the refined share within 1 mm and
0.5 deg; self- and env-collision % among all samples and among predicted-free samples
(score < 0 on both flags), for the raw samples (what the scores describe) and after
refinement; the base rates of uniformly random configurations; IoU of predicted and true
colliding sets; diversity (share of distinct samples on a 0.01 rad grid), of the raw
samples and of the refined solutions (these lie on the pose's one-dimensional self-motion
manifolds, so nearby ones share grid cells); time per 1000 samples for sampling and
refinement.
"""

from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path

import numpy as np
import torch

from viik.collision import CollisionChecker
from viik.refine import refine_samples
from viik.render import SceneRenderer, stack_views
from viik.robot import panda, pose_errors, sample_configurations
from viik.scenes import Scene, builtin_scene_ids, load_scene, unseen_test_scenes

__all__ = ["evaluate_model", "EvaluationError", "diversity", "iou"]


class EvaluationError(RuntimeError):
    """A bad model directory or scene name; the message names it."""


def diversity(q: np.ndarray, grid: float = 0.01) -> float:
    """Share of distinct rows of q after rounding every joint to a ``grid`` (rad) lattice."""
    cells = np.round(q / grid).astype(np.int64)
    return len(np.unique(cells, axis=0)) / max(len(q), 1)


def iou(predicted: np.ndarray, true: np.ndarray) -> float:
    """|P and T| / |P or T| of the colliding sets (1.0 when both are empty)."""
    union = (predicted | true).sum()
    return float((predicted & true).sum() / union) if union else 1.0


def _test_targets(scene: Scene, n: int, seed: int) -> np.ndarray:
    checker = CollisionChecker(scene)
    rng = np.random.default_rng(seed)
    chosen = []
    while sum(len(c) for c in chosen) < n:
        q = sample_configurations(4 * n, rng)
        labels = checker.check(q)
        chosen.append(q[~labels.self_collision & ~labels.env_collision])
    return np.concatenate(chosen)[:n]


def _evaluate_scene(engine, scene: Scene, poses: int, samples: int, seed: int, temperature: float | None) -> dict:
    kin = panda(torch.float64)
    checker = CollisionChecker(scene)
    renderer = SceneRenderer(scene, engine.rig)
    robot_q = sample_configurations(1, np.random.default_rng([seed, 1]))[0]
    images = stack_views(renderer.render(robot_q, seed=seed), engine.rig)
    renderer.close()
    h, _ = engine.encode(images, hashlib.sha256(images.tobytes()).hexdigest())
    q_targets = _test_targets(scene, poses, seed)
    with torch.no_grad():
        targets = kin.tcp_transform(q_targets).numpy()
    base_q = sample_configurations(5000, np.random.default_rng([seed, 2]))
    base = checker.check(base_q)
    rng = np.random.default_rng([seed, 3])
    acc = {k: [] for k in ("pos", "ang", "rpos", "rang", "conv", "ps", "pe", "ts", "te", "rts", "rte", "div", "rdiv")}
    t_sample = t_refine = 0.0
    for T in targets:
        t0 = time.perf_counter()
        q, s_self, s_env = engine.sample(h, T, samples, rng, temperature)
        t_sample += time.perf_counter() - t0
        with torch.no_grad():
            pos, ang = pose_errors(kin.tcp_transform(q).numpy(), np.broadcast_to(T, (len(q), 4, 4)))
        t0 = time.perf_counter()
        refined = refine_samples(q, T)
        t_refine += time.perf_counter() - t0
        conv = (refined.position_error_m <= 1e-3) & (refined.angular_error_rad <= np.radians(0.5))
        raw_labels, ref_labels = checker.check(q), checker.check(refined.q)
        acc["pos"].append(pos)
        acc["ang"].append(ang)
        acc["rpos"].append(refined.position_error_m)
        acc["rang"].append(refined.angular_error_rad)
        acc["conv"].append(conv)
        acc["ps"].append(s_self < 0)
        acc["pe"].append(s_env < 0)
        acc["ts"].append(raw_labels.self_collision)
        acc["te"].append(raw_labels.env_collision)
        acc["rts"].append(ref_labels.self_collision)
        acc["rte"].append(ref_labels.env_collision)
        acc["div"].append(diversity(q))
        acc["rdiv"].append(diversity(refined.q))
    a = {k: np.array(v) if k in ("div", "rdiv") else np.concatenate(v) for k, v in acc.items()}
    free = a["ps"] & a["pe"]

    def pct(x):
        return float(100 * x.mean()) if len(x) else float("nan")

    return {
        "scene": scene.name,
        "family": scene.family,
        "clutter": scene.clutter,
        "poses": len(targets),
        "samples_per_pose": samples,
        "position_error_mm_mean": float(1000 * a["pos"].mean()),
        "position_error_mm_median": float(1000 * np.median(a["pos"])),
        "angular_error_deg_mean": float(np.degrees(a["ang"]).mean()),
        "angular_error_deg_median": float(np.degrees(np.median(a["ang"]))),
        "refined_within_1mm_0.5deg_pct": pct(a["conv"]),
        "refined_position_error_mm_mean": float(1000 * a["rpos"].mean()),
        "self_collision_pct": pct(a["ts"]),
        "self_collision_pred_free_pct": pct(a["ts"][free]),
        "env_collision_pct": pct(a["te"]),
        "env_collision_pred_free_pct": pct(a["te"][free]),
        "refined_self_collision_pred_free_pct": pct(a["rts"][free]),
        "refined_env_collision_pred_free_pct": pct(a["rte"][free]),
        "predicted_free_pct": pct(free),
        "base_self_collision_pct": pct(base.self_collision),
        "base_env_collision_pct": pct(base.env_collision),
        "self_iou": iou(~a["ps"], a["ts"]),
        "env_iou": iou(~a["pe"], a["te"]),
        "diversity_pct": float(100 * a["div"].mean()),
        "refined_diversity_pct": float(100 * a["rdiv"].mean()),
        "sample_ms_per_1000": 1000 * t_sample / len(targets) * (1000 / samples),
        "refine_ms_per_1000": 1000 * t_refine / len(targets) * (1000 / samples),
    }


_COLUMNS = [
    ("scene", "scene", "{}"),
    ("pos mm (mean / median)", ("position_error_mm_mean", "position_error_mm_median"), "{:.1f} / {:.1f}"),
    ("ang ° (mean)", "angular_error_deg_mean", "{:.1f}"),
    ("refined ≤1 mm & 0.5°", "refined_within_1mm_0.5deg_pct", "{:.1f} %"),
    ("self-coll. all / pred-free", ("self_collision_pct", "self_collision_pred_free_pct"), "{:.1f} / {:.1f} %"),
    ("env-coll. all / pred-free", ("env_collision_pct", "env_collision_pred_free_pct"), "{:.1f} / {:.1f} %"),
    ("env base rate", "base_env_collision_pct", "{:.1f} %"),
    ("pred-free share", "predicted_free_pct", "{:.1f} %"),
    ("IoU self / env", ("self_iou", "env_iou"), "{:.2f} / {:.2f}"),
    ("diversity raw / refined", ("diversity_pct", "refined_diversity_pct"), "{:.1f} / {:.1f} %"),
    ("sample / refine ms per 1000", ("sample_ms_per_1000", "refine_ms_per_1000"), "{:.0f} / {:.0f}"),
]


def _row(r: dict) -> str:
    cells = []
    for _, key, fmt in _COLUMNS:
        values = [r[k] for k in key] if isinstance(key, tuple) else [r[key]]
        cells.append(fmt.format(*values))
    return "| " + " | ".join(cells) + " |"


def _mean_row(rows: list[dict], name: str) -> dict:
    out = {"scene": name}
    for key in rows[0]:
        if isinstance(rows[0][key], float):
            out[key] = float(np.nanmean([r[key] for r in rows]))
    return out


def markdown_table(rows: list[dict]) -> str:
    header = "| " + " | ".join(c[0] for c in _COLUMNS) + " |"
    rule = "|" + "---|" * len(_COLUMNS)
    return "\n".join([header, rule] + [_row(r) for r in rows])


def evaluate_model(model_dir: Path, out: Path, poses: int = 20, samples: int = 1000, seed: int = 12345,
                   threads: int = 2, scenes: list[str] | None = None, unseen: bool = True,
                   write_card: bool = False, temperature: float | None = None) -> dict:
    """Run the protocol above; writes ``evaluation.json`` and ``evaluation.md`` into ``out``."""
    from export.model_card import ModelCardError
    from service.engine import Engine

    torch.set_num_threads(threads)
    try:
        engine = Engine(model_dir, threads=threads, cache_size=0)
    except (ModelCardError, FileNotFoundError) as exc:
        raise EvaluationError(str(exc)) from None
    try:
        seen = [load_scene(s) for s in (scenes or builtin_scene_ids())]
    except ValueError as exc:
        raise EvaluationError(str(exc)) from None
    rows = []
    for i, scene in enumerate(seen):
        rows.append(_evaluate_scene(engine, scene, poses, samples, seed + i, temperature))
        print(_row(rows[-1]), flush=True)
    unseen_rows = []
    if unseen:
        for i, scene in enumerate(unseen_test_scenes()):
            unseen_rows.append(_evaluate_scene(engine, scene, poses, samples, seed + 100 + i, temperature))
            print(_row(unseen_rows[-1]), flush=True)
    summary = {"seen_mean": _mean_row(rows, "mean (seen)")}
    if unseen_rows:
        summary["unseen_mean"] = _mean_row(unseen_rows, "mean (unseen)")
    t = engine.temperature if temperature is None else temperature
    summary["protocol"] = {"poses_per_scene": poses, "samples_per_pose": samples, "seed": seed, "threads": threads,
                           "temperature": t,
                           "command": f"viik evaluate --model {model_dir} --out {out} --poses {poses} "
                                      f"--samples {samples} --seed {seed} --threads {threads} --temperature {t}"}
    result = {"model": engine.model_id, "scenes": rows, "unseen_scenes": unseen_rows, "summary": summary}
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "evaluation.json").write_text(json.dumps(result, indent=1) + "\n")
    table = markdown_table(rows + [summary["seen_mean"]])
    if unseen_rows:
        table += "\n\nScenes the model never saw (procedural, one per family):\n\n"
        table += markdown_table(unseen_rows + [summary["unseen_mean"]])
    (out / "evaluation.md").write_text(f"# Evaluation of {engine.model_id}\n\n{table}\n\n"
                                       f"Reproduce: `{summary['protocol']['command']}`\n")
    print(table)
    if write_card:
        from export.model_card import MODEL_CARD

        card_path = Path(model_dir) / MODEL_CARD
        card = json.loads(card_path.read_text())
        card["evaluation"] = summary
        card_path.write_text(json.dumps(card, indent=1) + "\n")
    return result
