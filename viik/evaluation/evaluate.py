"""``viik evaluate``: what the service returns, judged against the exact scene.

Protocol, per scene (the ten built-in scenes, then randomised workcells from
:data:`viik.scenes.WORKCELL_TEST_SEEDS`, which no training set contains, every family and
some without a back wall):

* a fresh image set: the robot drawn at a random collision-free configuration with a seed
  outside the training data, the nominal rig (no jitter);
* P collision-free target poses: TCP poses of uniformly drawn configurations free of self-
  and environment collision;
* per target, ``POST /solve``'s work through the exported model (:class:`Engine`): 1000
  solutions, refined, every returned configuration scored from the images and checked
  exactly (FCL) against the true scene.

Reported per scene, on the **returned** configurations: per-pose ROC-AUC of the
environment score; the environment-collision share among all returned and among those
predicted free (score < 0), the share of truly free ones kept (recall); the uniform base
rate; self-collision among returned predicted-free (exact: the service checks it on every
configuration); the paper's flow flag (the flow's env output for the raw sample) judged the
same way; the ablation — the same targets with another scene's images and with a blank
(table-only) image set, judged against the true scene; ``collision_free_only`` without a
scene (how many of 1000 come back, and how many of those truly collide); hard targets
(10-90 % of returned solutions free); the cost of the image pathway per image set and of
the scores per 1000 configurations.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from viik.collision import CollisionChecker, free_configurations
from viik.files import atomic_write_text
from viik.inference.solve_options import SolveOptions
from viik.metrics import free_set_figures, roc_auc
from viik.robot import PANDA, sample_configurations
from viik.scenes import Scene, builtin_scene_ids, generate_workcell, load_scene
from viik.training.field_data import CALIBRATION_SEEDS
from viik.vision.render import SceneRenderer
from viik.vision.rig import sample_rig

__all__ = ["evaluate_model", "EvaluationError", "diversity", "held_out_workcells", "markdown_tables", "evaluation_inputs",
           "calibrate_margin", "CALIBRATION_SEEDS"]



class EvaluationError(RuntimeError):
    """A bad model directory or scene name; the message names it."""


def diversity(q: np.ndarray, grid: float = 0.01) -> float:
    """Share of distinct rows of q after rounding every joint to a ``grid`` (rad) lattice."""
    cells = np.round(q / grid).astype(np.int64)
    return len(np.unique(cells, axis=0)) / max(len(q), 1)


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
    return free_configurations(scene, n, rng)


def evaluation_seed(group: str, index: int, seed: int = 12345) -> int:
    """The seed :func:`evaluate_model` (default ``seed``) gives the ``index``-th scene of a group
    ("builtin" or "unseen"): it fixes that scene's targets and image sets."""
    return seed + 1000 * index + (0 if group == "builtin" else 500_000)


def _draw_targets(scene: Scene, poses: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(the robot's configuration in the images, ``poses`` target configurations): free ones, the first drawn first."""
    q = _free_targets(scene, poses + 1, rng)
    return q[0], q[1:]


def evaluation_inputs(scene: Scene, rig, poses: int, seed: int) -> tuple[np.ndarray, list[np.ndarray]]:
    """(``poses`` target configurations, the "own" image set) that :func:`evaluate_model` draws
    for ``scene`` with this per-scene ``seed`` (:func:`evaluation_seed`): the same draws in the
    same order, so that a benchmark judges the evaluation's own targets and images."""
    rng = np.random.default_rng(seed)
    robot_q, targets_q = _draw_targets(scene, poses, rng)
    return targets_q, _image_set(scene, rig, rng, robot_q)


def _image_only_goals(engine, code, targets: np.ndarray, samples: int, seed: int, checker: CollisionChecker,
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


def _image_set(scene: Scene, rig, rng: np.random.Generator, robot_q: np.ndarray | None = None) -> list[np.ndarray]:
    """The views of ``scene`` from ``rig``, (3, H, W) each in rig order, the robot at ``robot_q``."""
    if robot_q is None:
        robot_q = _free_targets(scene, 1, rng)[0]
    renderer = SceneRenderer(scene, rig)
    try:
        views = renderer.render(robot_q, seed=int(rng.integers(2**31)))
    finally:
        renderer.close()
    return [views[name].transpose(2, 0, 1) for name in rig.names]


def _blank_scene(scene: Scene) -> Scene:
    """The scene's own table only: what the cameras see with every obstacle removed."""
    table = [o for o in scene.obstacles if o.name == "table"] or scene.obstacles[:1]
    return Scene(name=f"{scene.name}-blank", obstacles=table)


def _mean(values) -> float:
    values = [v for v in values if v == v]
    return float(np.mean(values)) if values else float("nan")


def _pct(x: float) -> float:
    return 100 * x if x == x else float("nan")


def _variant(engine, code, scene: Scene, targets: np.ndarray, samples: int, seed: int) -> dict:
    """Solve every target with one image code; judge the returned configurations exactly."""
    aucs, flow_aucs, env_scores, env, self_c, flow_env, ok, free_share, divs = [], [], [], [], [], [], [], [], []
    for k, T in enumerate(targets):
        (s,), _ = engine.solve(code, [T], SolveOptions(n=samples, refine=True, verify=True, scene=scene, seed=seed + k))
        aucs.append(roc_auc(s.env_score, s.env_collision))
        flow_aucs.append(roc_auc(s.flow_env_score, s.env_collision))
        env_scores.append(s.env_score)
        env.append(s.env_collision)
        self_c.append(s.self_collision)
        flow_env.append(s.flow_env_score)
        ok.append((s.position_error_m <= 1e-3) & (s.angular_error_rad <= np.radians(0.5)))
        free_share.append(float((~s.env_collision & ~s.self_collision).mean()))
        divs.append(diversity(s.configurations))
    return {"auc": aucs, "flow_auc": flow_aucs, "score": env_scores, "env": env, "self": self_c, "flow_env": flow_env,
            "ok": ok, "free_share": free_share, "diversity": divs}


def _figures(v: dict, mask: list[bool] | None = None) -> dict:
    idx = [i for i in range(len(v["env"])) if mask is None or mask[i]]
    if not idx:
        return {}
    env = np.concatenate([v["env"][i] for i in idx])
    score = np.concatenate([v["score"][i] for i in idx])
    selfc = np.concatenate([v["self"][i] for i in idx])
    flow = np.concatenate([v["flow_env"][i] for i in idx])
    predicted_free = (score < 0) & ~selfc
    fig = free_set_figures(predicted_free, env | selfc)
    flow_fig = free_set_figures(flow < 0, env)
    colliding = env | selfc
    return {
        "targets": len(idx),
        "auc_mean": _mean([v["auc"][i] for i in idx]),
        "auc_median": float(np.nanmedian([v["auc"][i] for i in idx])) if any(v["auc"][i] == v["auc"][i] for i in idx)
        else float("nan"),
        "env_all_pct": _pct(float(env.mean())),
        "env_pred_free_pct": _pct(float(env[predicted_free].mean())) if predicted_free.any() else float("nan"),
        "self_pred_free_pct": _pct(float(selfc[predicted_free].mean())) if predicted_free.any() else float("nan"),
        "self_all_pct": _pct(float(selfc.mean())),
        "kept_free_pct": _pct(fig["kept_free"]),
        "predicted_free_pct": _pct(fig["predicted_free_share"]),
        "collisions_removed_pct": _pct(float((~predicted_free[colliding]).mean())) if colliding.any() else float("nan"),
        "flow_auc_mean": _mean([v["flow_auc"][i] for i in idx]),
        "flow_env_pred_free_pct": _pct(flow_fig["collision_predicted_free"]),
        "flow_kept_free_pct": _pct(flow_fig["kept_free"]),
        "refined_ok_pct": _pct(float(np.concatenate([v["ok"][i] for i in idx]).mean())),
        "diversity_pct": _pct(_mean([v["diversity"][i] for i in idx])),
    }


def _evaluate_scene(engine, scene: Scene, other: Scene, poses: int, samples: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    rig = engine.rig
    robot_q, targets_q = _draw_targets(scene, poses, rng)
    images = {"own": _image_set(scene, rig, rng, robot_q), "other": _image_set(other, rig, rng),
              "blank": _image_set(_blank_scene(scene), rig, rng, robot_q)}
    t0 = time.perf_counter()
    codes = {"own": engine.encode_images(images["own"])}
    encode_ms = 1000 * (time.perf_counter() - t0)
    codes["other"], codes["blank"] = engine.encode_images(images["other"]), engine.encode_images(images["blank"])
    targets = engine.robot.tcp_transform(targets_q)
    checker = CollisionChecker(scene)
    base = checker.check(sample_configurations(5000, rng))
    variants = {name: _variant(engine, code, scene, targets, samples, seed) for name, code in codes.items()}
    own = variants["own"]
    hard = [0.1 <= f <= 0.9 for f in own["free_share"]]

    # collision_free_only without a scene: predicted-free and exactly self-free.
    cfo_counts, cfo_env, _, _ = _image_only_goals(engine, codes["own"], targets, samples, seed, checker)

    # The cost of the scores alone, beyond the FK the engine does anyway.
    q = sample_configurations(1000, rng)
    t0 = time.perf_counter()
    frames = engine.link_frames(q)
    t1 = time.perf_counter()
    engine.env_scores(codes["own"], q, frames)
    t2 = time.perf_counter()
    row = {
        "scene": scene.name, "family": scene.family, "clutter": scene.clutter,
        "back_wall": any(o.name == "back_wall" for o in scene.obstacles),
        "poses": len(targets), "samples_per_pose": samples,
        "base_env_pct": _pct(float(base.env_collision.mean())),
        **_figures(own),
        "hard_targets": int(sum(hard)),
        "hard": _figures(own, hard),
        "other_images": other.name,
        "other_auc_mean": _mean(variants["other"]["auc"]),
        "other_env_pred_free_pct": _figures(variants["other"])["env_pred_free_pct"],
        "blank_auc_mean": _mean(variants["blank"]["auc"]),
        "blank_env_pred_free_pct": _figures(variants["blank"])["env_pred_free_pct"],
        "cfo_min_returned": int(min(cfo_counts)),
        "cfo_at_least_100_pct": _pct(float(np.mean([c >= 100 for c in cfo_counts]))),
        "cfo_mean_returned": float(np.mean(cfo_counts)),
        "cfo_env_pct": _pct(float(np.concatenate(cfo_env).mean())) if cfo_env else float("nan"),
        "encode_ms": encode_ms,
        "fk_ms_per_1000": 1000 * (t1 - t0),
        "score_ms_per_1000": 1000 * (t2 - t1),
    }
    return row


_KEYS = ("auc_mean", "auc_median", "env_all_pct", "env_pred_free_pct", "self_pred_free_pct", "kept_free_pct",
         "base_env_pct", "flow_auc_mean", "flow_env_pred_free_pct", "other_auc_mean", "other_env_pred_free_pct",
         "blank_auc_mean", "blank_env_pred_free_pct", "cfo_mean_returned", "cfo_env_pct", "refined_ok_pct",
         "diversity_pct", "encode_ms", "fk_ms_per_1000", "score_ms_per_1000", "collisions_removed_pct",
         "cfo_at_least_100_pct")


def _summary(rows: list[dict]) -> dict:
    out = {k: _mean([r.get(k, float("nan")) for r in rows]) for k in _KEYS}
    out["scenes"] = len(rows)
    out["cfo_min_returned"] = int(min(r["cfo_min_returned"] for r in rows))
    out["own_at_most_half_of_other"] = int(sum(
        r["env_pred_free_pct"] <= 0.5 * r["other_env_pred_free_pct"] for r in rows
        if r["other_env_pred_free_pct"] == r["other_env_pred_free_pct"]))
    hard = [r["hard"] for r in rows if r["hard"]]
    out["hard_targets"] = int(sum(r["hard_targets"] for r in rows))
    for k in ("auc_mean", "env_all_pct", "env_pred_free_pct", "kept_free_pct", "collisions_removed_pct"):
        values = [(h[k], h["targets"]) for h in hard if h.get(k) == h.get(k)]
        out[f"hard_{k}"] = float(np.average([v for v, _ in values], weights=[w for _, w in values])) if values \
            else float("nan")
    return out


def _fmt(v, pattern="{:.1f}") -> str:
    if isinstance(v, float) and v != v:
        return "—"
    return pattern.format(v)


def markdown_tables(result: dict) -> str:
    """The README's evaluation and ablation tables from an evaluation result."""
    lines = []
    header = ("| scene | env AUC mean / median | env-coll. returned: all / pred-free | free kept | base rate | "
              "self-coll. pred-free | flow flag: AUC / pred-free coll. | hard targets: n, coll. removed | "
              "cfo no scene: min / mean returned, targets ≥ 100, coll. |")
    for group, title in (("builtin", "Built-in scenes"), ("unseen", "Unseen workcells")):
        rows = result[group]
        if not rows:
            continue
        lines += [f"**{title}**", "", header, "|" + "---|" * 9]
        for r in rows + [{"scene": "**mean**", **result["summary"][group]}]:
            hard_removed = r["hard"].get("collisions_removed_pct", float("nan")) if "hard" in r else \
                r.get("hard_collisions_removed_pct", float("nan"))
            lines.append(
                f"| {r['scene']} | {_fmt(r['auc_mean'], '{:.3f}')} / {_fmt(r['auc_median'], '{:.3f}')} | "
                f"{_fmt(r['env_all_pct'])} / {_fmt(r['env_pred_free_pct'])} % | {_fmt(r['kept_free_pct'])} % | "
                f"{_fmt(r['base_env_pct'])} % | {_fmt(r['self_pred_free_pct'])} % | "
                f"{_fmt(r['flow_auc_mean'], '{:.3f}')} / {_fmt(r['flow_env_pred_free_pct'])} % | "
                f"{r.get('hard_targets', '')}, {_fmt(hard_removed)} % | "
                f"{r['cfo_min_returned']} / {_fmt(r['cfo_mean_returned'], '{:.0f}')}, "
                f"{_fmt(r['cfo_at_least_100_pct'], '{:.0f}')} %, {_fmt(r['cfo_env_pct'])} % |")
        lines.append("")
    lines += ["**Ablation** (same targets, judged against the true scene: env-collision share among returned "
              "predicted-free, and mean per-pose AUC)", "",
              "| group | own images | another scene's images | blank (table-only) images | scenes where own ≤ ½ other |",
              "|---|---|---|---|---|"]
    for group in ("builtin", "unseen"):
        s = result["summary"].get(group)
        if not s:
            continue
        lines.append(f"| {group} | {_fmt(s['env_pred_free_pct'])} % (AUC {_fmt(s['auc_mean'], '{:.3f}')}) | "
                     f"{_fmt(s['other_env_pred_free_pct'])} % (AUC {_fmt(s['other_auc_mean'], '{:.3f}')}) | "
                     f"{_fmt(s['blank_env_pred_free_pct'])} % (AUC {_fmt(s['blank_auc_mean'], '{:.3f}')}) | "
                     f"{s['own_at_most_half_of_other']} of {s['scenes']} |")
    lines += ["", "**Cost** (onnxruntime / numpy on this machine's threads)", "",
              "| group | image pathway per image set | FK per 1000 | env scores per 1000 beyond FK |", "|---|---|---|---|"]
    for group in ("builtin", "unseen"):
        s = result["summary"].get(group)
        if s:
            lines.append(f"| {group} | {_fmt(s['encode_ms'], '{:.0f}')} ms | {_fmt(s['fk_ms_per_1000'])} ms | "
                         f"{_fmt(s['score_ms_per_1000'])} ms |")
    return "\n".join(lines) + "\n"


def evaluate_model(model_dir: Path, out: Path, poses: int = 20, samples: int = 1000, seed: int = 12345,
                   threads: int = 2, scenes: list[str] | None = None, unseen: int = 24, write_card: bool = False,
                   log=print) -> dict:
    """Run the protocol of the module docstring; writes evaluation.json and evaluation.md into ``out``."""
    from viik.inference.engine import Engine
    from viik.inference.model_card import MODEL_CARD, ModelCardError

    try:
        engine = Engine(Path(model_dir), threads=threads, cache_size=0)
    except ModelCardError as exc:
        raise EvaluationError(str(exc)) from None
    if not engine.has_scene_field:
        raise EvaluationError(f"{model_dir}: the model has no scene field; this evaluation judges its env scores")
    try:
        builtin = [load_scene(s) for s in (scenes if scenes is not None else builtin_scene_ids())]
    except ValueError as exc:
        raise EvaluationError(str(exc)) from None
    workcells = held_out_workcells(unseen) if unseen else []
    result: dict = {"model": engine.model_id, "protocol": {"poses": poses, "samples": samples, "seed": seed,
                                                         "threads": threads}, "builtin": [], "unseen": []}
    started = time.time()
    for group, group_scenes in (("builtin", builtin), ("unseen", workcells)):
        for i, scene in enumerate(group_scenes):
            pool = group_scenes if len(group_scenes) > 1 else builtin + workcells
            other = pool[(pool.index(scene) + 1) % len(pool)] if len(pool) > 1 else _blank_scene(scene)
            row = _evaluate_scene(engine, scene, other, poses, samples, evaluation_seed(group, i, seed))
            result[group].append(row)
            log(f"{group} {scene.name}: AUC {row['auc_mean']:.3f}, pred-free coll. {row['env_pred_free_pct']:.1f} % "
                f"(other {row['other_env_pred_free_pct']:.1f} %, blank {row['blank_env_pred_free_pct']:.1f} %), kept "
                f"{row['kept_free_pct']:.1f} %, cfo min {row['cfo_min_returned']} ({time.time() - started:.0f} s)")
    result["summary"] = {g: _summary(result[g]) for g in ("builtin", "unseen") if result[g]}
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "evaluation.json").write_text(json.dumps(result, indent=1, allow_nan=True) + "\n")
    (out / "evaluation.md").write_text(f"# Evaluation of {engine.model_id}\n\n"
                                       f"`viik evaluate --model {model_dir} --out {out}` ({poses} targets per scene, "
                                       f"{samples} solutions each, {threads} threads)\n\n" + markdown_tables(result))
    if write_card:
        card_path = Path(model_dir) / MODEL_CARD
        card = json.loads(card_path.read_text())
        card["evaluation"] = result["summary"]
        atomic_write_text(card_path, json.dumps(card, indent=1) + "\n")
    return result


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
        robot_q, targets_q = _draw_targets(scene, poses, rng)
        # A model that serves any rig of its envelope is calibrated on the default rig and on
        # random rigs of the envelope, in turn: one margin has to serve both.
        rig = sample_rig(rng) if takes_rigs and n % 2 else engine.rig
        code = engine.encode_images(_image_set(scene, rig, rng, robot_q), rig)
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
        sweep.append({"margin_m": float(margin), "collision_predicted_free_pct": _pct(fig["collision_predicted_free"]),
                      "kept_free_pct": _pct(fig["kept_free"])})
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
    checker = CollisionChecker(scene)
    rows = []
    for margin in margins:
        counts, env, seconds, best = _image_only_goals(engine, code, targets, samples, seed, checker, margin)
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
