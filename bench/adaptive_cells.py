"""What re-weighting the cells by the exact checks buys map mode, and what the image field
still adds to it (ablations).

For each hard target of ``bench.map_mode --hard`` (solution sets 2-50 % free; env-1, env-5
and the unseen workcell, 5 targets each): ``Engine.solve`` in map mode (1000 verified-free
goals, shipped model, the workcell's own rendered images, two check processes), with the
closed-form pool's cells re-weighted after each chunk by what their checks found
(:mod:`viik.inference.cell_posterior`, the default) and without (the policy's ``adaptive_cells`` off: the cells drawn
from the fixed prior, as before 2026-12-14), and re-weighted but with the
image field left out of the prior (the exact self-collision screen alone: the learned part's
ablation). The settings alternate per repeat in one process (the order reversed every other
repeat). Per target: the median time,
candidates checked (``drawn``) and coverage of the free (q7, branch) cells (the reference of
``bench.map_mode``).

Run: ``python -m bench.adaptive_cells [--repeats 4] [--json docs/bench/adaptive_cells.json]`` (``make bench``);
``--sharpness`` sets the policy's ``posterior_sharpness`` for the run.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from bench.map_mode import _cells, _reference_cells, _targets
from viik.collision import CollisionChecker
from viik.files import atomic_write_text
from viik.ik import analytic_ik
from viik.inference import Engine
from viik.inference.map_policy import MapModePolicy
from viik.inference.solve_options import SolveOptions
from viik.robot import PANDA
from viik.scenes import WORKCELL_TEST_SEEDS, generate_workcell, load_scene
from viik.shipped_models import DEFAULT_MODEL_DIR
from viik.vision.render import render_views

#: name -> (the policy's adaptive_cells, guide_field, guide_self_screen)
SETTINGS = {"fixed prior": (False, True, True), "re-weighted by the checks": (True, True, True),
            "re-weighted, no image field": (True, False, True), "re-weighted, no self screen": (True, True, False)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=4)
    parser.add_argument("--model", default=str(DEFAULT_MODEL_DIR), help="model folder (default: the shipped one)")
    parser.add_argument("--json", default=None, help="also write the table to this file")
    parser.add_argument("--sharpness", type=float, default=None,
                        help="the policy's posterior_sharpness for this run (the draw weights' power of r)")
    args = parser.parse_args(argv)
    policy = MapModePolicy()
    if args.sharpness is not None:
        policy = replace(policy, posterior_sharpness=args.sharpness)
    engine = Engine(args.model, threads=2, check_processes=2, policy=policy)
    engine.warm_up()
    scenes = (("env-1", load_scene("env-1")), ("env-5", load_scene("env-5")),
              ("unseen workcell", generate_workcell(WORKCELL_TEST_SEEDS[0] + 7)))
    jobs = []
    for label, scene in scenes:
        robot_q, targets = _targets(scene, 5, True, np.random.default_rng(0))
        views = render_views(scene, robot_q, robot=PANDA)
        code, _ = engine.encode(np.stack([views[n] for n in engine.rig.names]).transpose(0, 3, 1, 2), label)
        engine.solve(code, [targets[0]], SolveOptions(n=1000, refine=True, verify=True, scene=scene, seed=0,
                                                      collision_free_only=True))     # warm: the workers' checkers
        checker = CollisionChecker(scene, robot=PANDA)
        jobs += [(label, j, code, T, scene, _reference_cells(T, checker)) for j, T in enumerate(targets)]
    runs: dict[str, dict[tuple[str, int], list]] = {name: {} for name in SETTINGS}
    names = list(SETTINGS)
    default = engine.policy
    try:
        for r in range(args.repeats):
            for name in names if r % 2 == 0 else names[::-1]:
                adaptive, field, screen = SETTINGS[name]
                # The ablations of the prior's two parts: without the image field (the learned
                # part: what route (b3) of bench.map_mode uses), without the exact self screen.
                engine.policy = replace(default, adaptive_cells=adaptive, guide_field=field, guide_self_screen=screen)
                for label, j, code, T, scene, reference in jobs:
                    analytic_ik.clear_caches()        # each call pays for its own sweep and cells
                    t0 = time.perf_counter()
                    [res], _ = engine.solve(code, [T], SolveOptions(n=1000, refine=True, verify=True, scene=scene,
                                                                    seed=r, collision_free_only=True))
                    seconds = time.perf_counter() - t0
                    coverage = len(_cells(T, res.configurations) & reference) / len(reference)
                    runs[name].setdefault((label, j), []).append((seconds, res.drawn, coverage, res.status))
    finally:
        engine.policy = default
    rows = []
    print(f"{'scene':16} {'target':>6} " + " ".join(f"{name + ': ms, checked, coverage':>44}" for name in names))
    for label, j, *_ in jobs:
        row = {"scene": label, "target": j}
        for name in names:
            values = runs[name][(label, j)]
            row[name] = {"ms": 1000 * float(np.median([v[0] for v in values])),
                         "checked": int(np.median([v[1] for v in values])),
                         "coverage": float(np.median([v[2] for v in values])),
                         "statuses": sorted({v[3] for v in values})}
        rows.append(row)
        print(f"{label:16} {j:6d} " + " ".join(
            f"{row[n]['ms']:27.1f} {row[n]['checked']:7d} {100 * row[n]['coverage']:7.1f} %" for n in names))
    summary = {name: {"ms_sum": sum(row[name]["ms"] for row in rows),
                      "checked_sum": sum(row[name]["checked"] for row in rows),
                      "coverage_min": min(row[name]["coverage"] for row in rows),
                      "scene_median_ms": {label: float(np.median([row[name]["ms"] for row in rows
                                                                  if row["scene"] == label])) for label, _ in scenes},
                      "all_ok": all(row[name]["statuses"] == ["ok"] for row in rows)} for name in names}
    print(json.dumps(summary, indent=1))
    if args.json:
        atomic_write_text(Path(args.json), json.dumps({"repeats": args.repeats, "rows": rows, "summary": summary},
                                                      indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
