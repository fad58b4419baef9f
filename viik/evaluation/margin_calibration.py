"""The environment score's margin: chosen on the calibration workcells (``viik calibrate``),
and ``collision_free_only`` without a scene judged at several request margins.

The score ``max_s r_s + margin - D(c_s)`` shifts one for one with the margin, so one pass of
refined, exactly checked solutions serves every candidate margin.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from viik.collision import CollisionChecker
from viik.evaluation.protocol import EvaluationError, draw_targets, evaluation_inputs, image_set, percent
from viik.files import atomic_write_text
from viik.inference.solve_options import SolveOptions
from viik.metrics import free_set_figures
from viik.robot import PANDA
from viik.scenes import Scene, generate_workcell
from viik.training.field_data import CALIBRATION_SEEDS
from viik.vision.rig import sample_rig

__all__ = ["calibrate_margin", "image_only_goals", "image_only_margins"]


def image_only_goals(engine, code, targets: np.ndarray, samples: int, seed: int, checker: CollisionChecker,
                      margin: float | None = None) -> tuple[list[int], list[np.ndarray], list[float], list]:
    """``collision_free_only`` with refine and no scene (predicted-free, exactly self-free) for
    each target at the request margin ``margin``: (returned counts, the exact environment flags
    of each non-empty return, seconds per target, each result's ``best_env_score``)."""
    counts, env, seconds, best = [], [], [], []
    for k, T in enumerate(targets):
        t0 = time.perf_counter()
        (s,), _ = engine.solve(code, [T], SolveOptions(n=samples, refine=True, verify=False, seed=seed + k,
                                                       collision_free_only=True, env_margin=margin))
        seconds.append(time.perf_counter() - t0)
        counts.append(len(s.configurations))
        best.append(s.best_env_score)
        if len(s.configurations):
            env.append(checker.check(s.configurations).env_collision)
    return counts, env, seconds, best


def calibrate_margin(model_dir: Path, poses: int = 10, samples: int = 500, seed: int = 4242, threads: int = 2,
                     target_collision: float = 0.025, min_kept: float = 0.7, write_card: bool = False,
                     keep_margin: float | None = None, log=print) -> dict:
    """Choose the environment score's safety margin on the calibration workcells.

    The score shifts one-for-one with the margin, so one pass of solutions (refined, checked
    exactly) serves every candidate. The chosen margin is the smallest (the one that keeps
    the most free configurations) whose collision share among predicted-free returned
    configurations is at most ``target_collision`` and at most a third of the share among
    all returned (the score must remove two thirds of the collisions, not merely ride on a
    low base rate), while keeping at least ``min_kept`` of the truly free; if none does all
    three, the largest margin that still keeps ``min_kept``. A model that takes any rig is
    calibrated on the default rig and random rigs of its envelope, workcell by workcell in turn. ``keep_margin`` (metres, on the
    sweep's 5 mm grid) keeps that margin instead: the operating point stays where it was, and
    the card records the sweep and what the rule would have picked (``rule_pick``).
    """
    from viik.inference.engine import Engine
    from viik.inference.model_card import MODEL_CARD, load_model_card

    # The card alone (its files' hashes are the engine's to check): a bad one is a ModelCardError.
    field = load_model_card(Path(model_dir), verify_hashes=False).scene_field
    trained = (getattr(field, "training", None) or {}).get("trained_workcells", [])
    seen = [i for i in CALIBRATION_SEEDS if any(a <= i < b for a, b in trained)]
    if seen:
        raise EvaluationError(f"{model_dir}: its scene field was trained on calibration workcells "
                              f"{seen[0]}..{seen[-1]} (card: scene_field.training.trained_workcells {trained}); "
                              "a margin chosen on them would be optimistic")
    margins = np.round(np.arange(-0.04, 0.0401, 0.005), 4)
    kept = None if keep_margin is None else np.flatnonzero(np.isclose(margins, keep_margin, rtol=0, atol=1e-6))
    if kept is not None and not len(kept):
        raise EvaluationError(f"keep_margin {keep_margin} m is not on the sweep's grid "
                              f"({margins[0]} to {margins[-1]} m in 0.005 m steps)")
    engine = Engine(Path(model_dir), threads=threads, cache_size=0)
    rng = np.random.default_rng(seed)
    scores, colliding = [], []
    takes_rigs = field is not None and field.rig_envelope is not None
    for n, i in enumerate(CALIBRATION_SEEDS):
        scene = generate_workcell(i)
        robot_q, targets_q = draw_targets(scene, poses, rng)
        # A model that serves any rig of its envelope is calibrated on the default rig and on
        # random rigs of the envelope, in turn: one margin has to serve both.
        rig = sample_rig(rng) if takes_rigs and n % 2 else engine.rig
        code = engine.encode_images(image_set(scene, rig, rng, robot_q), rig)
        targets = PANDA.tcp_transform(targets_q)
        for k, T in enumerate(targets):
            (sol,), _ = engine.solve(code, [T], SolveOptions(n=samples, refine=True, verify=True, scene=scene,
                                                             seed=seed + k))
            scores.append(engine.env_scores(code, sol.configurations, margin=0.0))
            colliding.append(sol.env_collision)
        log(f"calibration {scene.name}: {len(targets)} targets")
    s0, env = np.concatenate(scores), np.concatenate(colliding)
    limit = min(target_collision, float(env.mean()) / 3)
    sweep = []
    for margin in margins:
        fig = free_set_figures(s0 + margin < 0, env)
        sweep.append({"margin_m": float(margin), "collision_predicted_free_pct": percent(fig["collision_predicted_free"]),
                      "kept_free_pct": percent(fig["kept_free"])})
    good = [r for r in sweep if r["collision_predicted_free_pct"] <= 100 * limit
            and r["kept_free_pct"] >= 100 * min_kept]
    keeping = [r for r in sweep if r["kept_free_pct"] >= 100 * min_kept]
    rule_pick = good[0] if good else (keeping[-1] if keeping else sweep[0])
    chosen = rule_pick if kept is None else sweep[int(kept[0])]
    result = {"chosen": chosen, "rule_pick": rule_pick, "kept_by_request": keep_margin is not None,
              "sweep": sweep, "scenes": [f"workcell-{i}" for i in CALIBRATION_SEEDS],
              "poses": poses, "samples": samples, "target_collision_pct": 100 * limit,
              "collision_all_returned_pct": 100 * float(env.mean()),
              "min_kept_pct": 100 * min_kept}
    if write_card:
        card_path = Path(model_dir) / MODEL_CARD
        card = json.loads(card_path.read_text())
        card["scene_field"]["score"]["margin_m"] = chosen["margin_m"]
        card["scene_field"]["score"]["calibration"] = result
        atomic_write_text(card_path, json.dumps(card, indent=1) + "\n")
    return result


def image_only_margins(engine, scene: Scene, margins: list[float | None], poses: int = 20, samples: int = 1000,
                       seed: int = 12345) -> list[dict]:
    """``collision_free_only`` without a scene at several request margins (``env_margin``; None:
    the card's), on the targets and the image set :func:`evaluate_model` draws for ``scene``
    with this ``seed``: per margin, how many targets get nothing, how many get 100 or more of
    ``samples``, the mean returned, and the exact (FCL) environment-collision share among all
    returned goals, and the ``best_env_score`` of each target that got nothing (by how much
    its best candidate fell short). Every target is a collision-free configuration's TCP, so
    each has free solutions; a target that gets nothing is one whose every solution the field
    predicts within the margin of an obstacle (the inside of a shelf at the card's margin)."""
    targets_q, images = evaluation_inputs(scene, engine.rig, poses, seed)
    code = engine.encode_images(images)   # the evaluation's "own" set
    targets = engine.robot.tcp_transform(targets_q)
    checker = CollisionChecker(scene, robot=PANDA)
    rows = []
    for margin in margins:
        counts, env, seconds, best = image_only_goals(engine, code, targets, samples, seed, checker, margin)
        rows.append({"scene": scene.name, "margin_m": engine.env_margin if margin is None else float(margin),
                     "card_margin": margin is None, "targets": len(targets),
                     "none_returned": int(sum(c == 0 for c in counts)),
                     "at_least_100": int(sum(c >= 100 for c in counts)),
                     "mean_returned": float(np.mean(counts)), "returned": int(sum(counts)),
                     "env_collisions": int(np.concatenate(env).sum()) if env else 0,
                     "median_s": float(np.median(seconds)),
                     # what each empty result's best_env_score said it fell short by (metres)
                     "none_shortfall_m": [float(b) for c, b in zip(counts, best) if c == 0 and b is not None]})
    return rows
