"""Where the image-only score goes wrong: the scene field's distance near obstacles, and what it
costs in free goals at an equal collision rate.

The image-only score of a configuration is ``max_s (r_s + m - D(c_s))`` over its link spheres
(:mod:`viik.vision.env_score`), D the distance the service reads at sphere centre c_s. Three sources
of D, on the same configurations:

- each ``--model``'s field on its grid, named by the model's folder (what the service reads:
  the encoder's output, trilinear between nodes);
- ``exact_grid``: the exact signed distance (:func:`viik.collision.sdf.scene_distance`) on the same
  grid, clipped to the same truncation (what a perfect field would give at this grid);
- ``exact``: the exact distance at the centre itself.

Configurations: for each of ``viik evaluate``'s targets (its seeds: the same targets and image
sets as docs/evaluation), ``--per-target`` closed-form solutions at uniform q7 over every
branch (:func:`viik.ik.analytic_ik.uniform_solutions`), the exactly self-colliding ones left
out (the service never returns them), each judged by FCL against the true scene.

Figures per model and group (built-in scenes, unseen workcells):

- the error ``D - exact`` at arm sphere centres within ``--near`` (6 cm) of an obstacle:
  mean absolute, p10, median, p90 (mm);
- the free configurations kept when the margin m is set so that a given share of the kept
  ones collide (0.5, 1, 2 %; the margin that keeps the most at that rate, found exactly from
  the sorted scores), and at the card's margin;
- per scene, the error and the free kept at 1 % (``per_scene`` in the JSON).

Several ``--model`` directories are judged on identical configurations and images; ``exact``
and ``exact_grid`` do not depend on the model. In-process, 2 threads.

Run: ``python -m bench.field_error [--model DIR ...] [--json docs/bench/field-error.json]``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from viik.collision import CollisionChecker
from viik.collision.sdf import scene_distance
from viik.evaluation.protocol import evaluation_inputs, evaluation_seed, held_out_workcells
from viik.ik.analytic_ik import uniform_solutions
from viik.inference import Engine
from viik.robot import PANDA
from viik.scenes import builtin_scene_ids, load_scene
from viik.shipped_models import DEFAULT_MODEL_DIR
from viik.vision.env_score import FieldScorer, interpolate_grid
from viik.vision.grid import grid_points

#: Collision shares among the kept configurations at which the free kept are compared.
RATES = (0.005, 0.01, 0.02)


def kept_at_rates(score0: np.ndarray, env: np.ndarray, rates=RATES) -> dict:
    """Free share kept (%) when the margin is chosen so that ``rate`` of the kept collide.

    ``score0`` are the scores at margin 0, so a configuration is kept at margin m when
    ``score0 + m < 0``: sorted by score, the kept set at any margin is a prefix. The largest
    prefix whose collision share is at most ``rate`` gives the free kept at that rate.

    >>> s = np.array([-3.0, -2.0, -1.0, 0.5, 1.0])
    >>> kept_at_rates(s, np.array([False, False, True, False, True]), (0.0, 0.5))
    {'0.0': 66.66666666666667, '0.5': 100.0}
    """
    order = np.argsort(score0, kind="stable")
    hits = np.cumsum(env[order])
    share = hits / np.arange(1, len(order) + 1)
    free_cum = np.cumsum(~env[order])
    out = {}
    for rate in rates:
        ok = np.flatnonzero(share <= rate + 1e-12)
        out[str(rate)] = 100.0 * float(free_cum[ok[-1]] if len(ok) else 0) / max(int((~env).sum()), 1)
    return out


def _error_figures(err: np.ndarray) -> dict:
    e = 1000 * err
    return {"mae_mm": float(np.abs(e).mean()), "p10_mm": float(np.percentile(e, 10)),
            "median_mm": float(np.median(e)), "p90_mm": float(np.percentile(e, 90)), "centres": int(e.size)}


def scene_rows(engines: dict[str, Engine], scene, group: str, index: int, poses: int, per_target: int,
               near: float) -> dict:
    """One scene: the exact and field distances at the arm's sphere centres, the FCL labels."""
    any_engine = next(iter(engines.values()))
    targets_q, images = evaluation_inputs(scene, any_engine.rig, poses, evaluation_seed(group, index))
    targets = any_engine.robot.tcp_transform(targets_q)
    q = np.concatenate([uniform_solutions(T, per_target, np.random.default_rng([index, k, 7]))
                        for k, T in enumerate(targets)])
    labels = CollisionChecker(scene, robot=PANDA).check(q)
    q, env = q[~labels.self_collision], labels.env_collision[~labels.self_collision]
    frames = any_engine.link_frames(q)
    spec, T = any_engine.field_spec, any_engine.field_truncation
    exact_grid = np.clip(scene_distance(scene, grid_points(spec)), -T, T).reshape(spec.shape).astype(np.float32)
    # the scoring spheres and links every engine's scorer uses (Engine.scorer)
    spheres, env_links, arm_links = any_engine.spheres, any_engine.robot.env_links, any_engine.robot.arm_links
    arm, scored = np.isin(spheres.link, arm_links), spheres.subset(env_links)
    centres = spheres.world_centres_from_transforms(frames)                       # (N, S, 3)
    exact = scene_distance(scene, centres.reshape(-1, 3)).reshape(centres.shape[:2])
    score_exact = (spheres.radii[None, scored] - np.clip(exact[:, scored], -T, T)).max(1)
    close = (np.abs(exact) < near) & arm[None]

    def read(grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        scorer = FieldScorer(grid, spec, 0.0, spheres, T, env_links, arm_links)
        d = interpolate_grid(grid, spec, centres, T)
        return d, scorer.scores(frames)[0]

    d_exact_grid, score_exact_grid = read(exact_grid)
    row = {"scene": scene.name, "group": group, "configurations": int(len(q)), "env_collision_pct": 100 * float(env.mean()),
           "env": env, "close_exact": exact[close], "score": {"exact": score_exact, "exact_grid": score_exact_grid},
           "d": {"exact_grid": d_exact_grid[close]}}
    for name, engine in engines.items():
        code = engine.encode_images(images)
        d_field, score_field = read(np.asarray(code.grid, np.float32))
        row["score"][name] = score_field
        row["d"][name] = d_field[close]
        row.setdefault("card_margin", {})[name] = float(engine.env_margin)
    return row


def summarise(rows: list[dict], names: list[str]) -> dict:
    """Per group and source: the near-surface error and the free kept at equal collision rates."""
    out = {}
    for group in sorted({r["group"] for r in rows}):
        rs = [r for r in rows if r["group"] == group]
        env = np.concatenate([r["env"] for r in rs])
        exact = np.concatenate([r["close_exact"] for r in rs])
        g = {"scenes": len(rs), "configurations": int(len(env)), "env_collision_pct": 100 * float(env.mean()),
             "sources": {}}
        for source in ["exact", "exact_grid", *names]:
            score0 = np.concatenate([r["score"][source] for r in rs])
            entry = {"free_kept_pct_at_collision_rate": kept_at_rates(score0, env)}
            for label, margin in (("0 mm", 0.0), ("card", rs[0]["card_margin"].get(source))):
                if margin is None:
                    continue
                kept = score0 + margin < 0
                entry[f"at_{label.replace(' ', '_')}"] = {
                    "margin_m": margin, "free_kept_pct": 100 * float(kept[~env].mean()),
                    "collision_among_kept_pct": 100 * float(env[kept].mean()) if kept.any() else float("nan")}
            if source != "exact":
                entry["near_error"] = _error_figures(np.concatenate([r["d"][source] for r in rs]) - exact)
            g["sources"][source] = entry
        out[group] = g
    out["per_scene"] = [{"scene": r["scene"], "group": r["group"], "configurations": r["configurations"],
                         "env_collision_pct": r["env_collision_pct"],
                         "near_mae_mm": {s: 1000 * float(np.abs(r["d"][s] - r["close_exact"]).mean())
                                         if len(r["close_exact"]) else None for s in ["exact_grid", *names]},
                         "free_kept_pct_at_1pct": {s: kept_at_rates(r["score"][s], r["env"], (0.01,))["0.01"]
                                                   for s in ["exact", "exact_grid", *names]}} for r in rows]
    return out


def markdown(summary: dict) -> str:
    lines = ["| group | distance from | error near obstacles: MAE / p10 / p90 | free kept at 0.5 / 1 / 2 % collisions | "
             "at the card's margin: free kept, collisions |", "|---|---|---:|---:|---:|"]
    for group, g in summary.items():
        if group == "per_scene":
            continue
        for source, e in g["sources"].items():
            err = e.get("near_error")
            err_s = "-" if err is None else f"{err['mae_mm']:.1f} / {err['p10_mm']:+.1f} / {err['p90_mm']:+.1f} mm"
            k = e["free_kept_pct_at_collision_rate"]
            kept_s = " / ".join(f"{k[str(r)]:.1f}" for r in RATES) + " %"
            card = e.get("at_card")
            card_s = "-" if card is None else f"{card['free_kept_pct']:.1f} %, {card['collision_among_kept_pct']:.2f} %"
            lines.append(f"| {group} ({g['scenes']} scenes, {g['configurations']} configurations) | {source} | "
                         f"{err_s} | {kept_s} | {card_s} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", nargs="+", default=[str(DEFAULT_MODEL_DIR)],
                        help="model directories, judged on the same configurations (named by their folder)")
    parser.add_argument("--poses", type=int, default=20, help="targets per scene (viik evaluate's)")
    parser.add_argument("--per-target", type=int, default=240, help="closed-form solutions per target")
    parser.add_argument("--near", type=float, default=0.06, help="metres: centres this close to an obstacle")
    parser.add_argument("--unseen", type=int, default=24, help="held-out workcells (viik evaluate's)")
    parser.add_argument("--scenes", nargs="*", default=None, help="built-in scenes (default all)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--json", default=None, help="write the summary here")
    args = parser.parse_args(argv)
    engines = {}
    for m in args.model:
        name = Path(m).name if Path(m).name not in engines else m
        engines[name] = Engine(Path(m), threads=args.threads, cache_size=0)
    scenes = [("builtin", i, load_scene(s)) for i, s in enumerate(args.scenes or builtin_scene_ids())]
    scenes += [("unseen", i, s) for i, s in enumerate(held_out_workcells(args.unseen) if args.unseen else [])]
    rows, started = [], time.time()
    for group, i, scene in scenes:
        rows.append(scene_rows(engines, scene, group, i, args.poses, args.per_target, args.near))
        print(f"{group} {scene.name}: {rows[-1]['configurations']} configurations ({time.time() - started:.0f} s)",
              file=sys.stderr)
    summary = summarise(rows, list(engines))
    print(markdown(summary))
    if args.json:
        out = {"command": "python -m bench.field_error " + " ".join(argv if argv is not None else sys.argv[1:]),
               "models": {name: str(m) for name, m in zip(engines, args.model)},
               "protocol": {"poses": args.poses, "per_target": args.per_target, "near_m": args.near,
                            "rates": list(RATES), "threads": args.threads},
               "summary": summary}
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
