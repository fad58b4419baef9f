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

from viik.collision import CollisionChecker
from viik.evaluation.margin_calibration import image_only_goals
from viik.evaluation.protocol import (
    EvaluationError,
    blank_scene,
    draw_targets,
    evaluation_seed,
    finite_mean,
    held_out_workcells,
    image_set,
    percent,
)
from viik.files import atomic_write_text
from viik.inference.solve_options import SolveOptions
from viik.metrics import free_set_figures, roc_auc
from viik.robot import PANDA
from viik.scenes import Scene, builtin_scene_ids, load_scene

__all__ = ["evaluate_model", "diversity", "markdown_tables"]


def diversity(q: np.ndarray, grid: float = 0.01) -> float:
    """Share of distinct rows of q after rounding every joint to a ``grid`` (rad) lattice."""
    cells = np.round(q / grid).astype(np.int64)
    return len(np.unique(cells, axis=0)) / max(len(q), 1)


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
        "auc_mean": finite_mean([v["auc"][i] for i in idx]),
        "auc_median": float(np.nanmedian([v["auc"][i] for i in idx])) if any(v["auc"][i] == v["auc"][i] for i in idx)
        else float("nan"),
        "env_all_pct": percent(float(env.mean())),
        "env_pred_free_pct": percent(float(env[predicted_free].mean())) if predicted_free.any() else float("nan"),
        "self_pred_free_pct": percent(float(selfc[predicted_free].mean())) if predicted_free.any() else float("nan"),
        "self_all_pct": percent(float(selfc.mean())),
        "kept_free_pct": percent(fig["kept_free"]),
        "predicted_free_pct": percent(fig["predicted_free_share"]),
        "collisions_removed_pct": percent(float((~predicted_free[colliding]).mean())) if colliding.any() else float("nan"),
        "flow_auc_mean": finite_mean([v["flow_auc"][i] for i in idx]),
        "flow_env_pred_free_pct": percent(flow_fig["collision_predicted_free"]),
        "flow_kept_free_pct": percent(flow_fig["kept_free"]),
        "refined_ok_pct": percent(float(np.concatenate([v["ok"][i] for i in idx]).mean())),
        "diversity_pct": percent(finite_mean([v["diversity"][i] for i in idx])),
    }


def _evaluate_scene(engine, scene: Scene, other: Scene, poses: int, samples: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    rig = engine.rig
    robot_q, targets_q = draw_targets(scene, poses, rng)
    images = {"own": image_set(scene, rig, rng, robot_q), "other": image_set(other, rig, rng),
              "blank": image_set(blank_scene(scene), rig, rng, robot_q)}
    t0 = time.perf_counter()
    codes = {"own": engine.encode_images(images["own"])}
    encode_ms = 1000 * (time.perf_counter() - t0)
    codes["other"], codes["blank"] = engine.encode_images(images["other"]), engine.encode_images(images["blank"])
    targets = engine.robot.tcp_transform(targets_q)
    checker = CollisionChecker(scene, robot=PANDA)
    base = checker.check(PANDA.sample_configurations(5000, rng))
    variants = {name: _variant(engine, code, scene, targets, samples, seed) for name, code in codes.items()}
    own = variants["own"]
    hard = [0.1 <= f <= 0.9 for f in own["free_share"]]

    # collision_free_only without a scene: predicted-free and exactly self-free.
    cfo_counts, cfo_env, _, _ = image_only_goals(engine, codes["own"], targets, samples, seed, checker)

    # The cost of the scores alone, beyond the FK the engine does anyway.
    q = PANDA.sample_configurations(1000, rng)
    t0 = time.perf_counter()
    frames = engine.link_frames(q)
    t1 = time.perf_counter()
    engine.env_scores(codes["own"], q, frames)
    t2 = time.perf_counter()
    row = {
        "scene": scene.name, "family": scene.family, "clutter": scene.clutter,
        "back_wall": any(o.name == "back_wall" for o in scene.obstacles),
        "poses": len(targets), "samples_per_pose": samples,
        "base_env_pct": percent(float(base.env_collision.mean())),
        **_figures(own),
        "hard_targets": int(sum(hard)),
        "hard": _figures(own, hard),
        "other_images": other.name,
        "other_auc_mean": finite_mean(variants["other"]["auc"]),
        "other_env_pred_free_pct": _figures(variants["other"])["env_pred_free_pct"],
        "blank_auc_mean": finite_mean(variants["blank"]["auc"]),
        "blank_env_pred_free_pct": _figures(variants["blank"])["env_pred_free_pct"],
        "cfo_min_returned": int(min(cfo_counts)),
        "cfo_at_least_100_pct": percent(float(np.mean([c >= 100 for c in cfo_counts]))),
        "cfo_mean_returned": float(np.mean(cfo_counts)),
        "cfo_env_pct": percent(float(np.concatenate(cfo_env).mean())) if cfo_env else float("nan"),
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
    out = {k: finite_mean([r.get(k, float("nan")) for r in rows]) for k in _KEYS}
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
            other = pool[(pool.index(scene) + 1) % len(pool)] if len(pool) > 1 else blank_scene(scene)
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


