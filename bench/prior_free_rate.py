"""How much the learned prior lifts the free rate of map-mode candidates over uniform q7.

For each hard target of ``bench.map_mode --hard`` (solution sets 2-50 % free; env-1, env-5
and the unseen workcell, 5 targets each): the free rate (FCL, self + environment) of 2000
each of
- closed-form solutions at uniform q7 (route (b), no learning);
- closed-form solutions from the sweep's cells weighted by exact self-collision at their
  centres alone (no map, no learning: route (b3));
- map mode's guided pool: the same cells weighted by the image field's predicted arm score
  as well (:meth:`viik.inference.Engine._guided_cells`);
- the guided pool's weights with the field alone (no self-collision screen);
- flow samples projected by the closed form, and their best-scored half (by the predicted
  environment score from the images).
In-process, shipped model. docs/benchmarks.md, "Where the prior helps".

Run: ``python -m bench.prior_free_rate [--json docs/bench/prior_free_rate.json]`` (``make bench``).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from bench.map_mode import _targets
from viik.collision.free_state import is_free
from viik.ik.analytic_ik import cell_solutions
from viik.ik.closed_form import analytic_ik
from viik.ik.refine import refine_samples
from viik.inference import Engine
from viik.robot import PANDA
from viik.scenes import WORKCELL_TEST_SEEDS, generate_workcell, load_scene
from viik.shipped_models import DEFAULT_MODEL_DIR
from viik.vision.render import render_views

COLUMNS = ("uniform_q7", "self_screened", "guided", "field_only", "flow", "flow_best_half")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default=str(DEFAULT_MODEL_DIR), help="model folder (default: the shipped one)")
    parser.add_argument("--json", default=None, help="also write the rates to this file")
    args = parser.parse_args(argv)
    table = []
    engine = Engine(args.model, threads=2, check_processes=1)
    scenes = (("env-1", load_scene("env-1")), ("env-5", load_scene("env-5")),
              ("unseen workcell", generate_workcell(WORKCELL_TEST_SEEDS[0] + 7)))
    print(f"{'scene':16} {'target':>6} {'uniform q7':>11} {'self-screened':>14} {'guided':>7} {'field only':>11} "
          f"{'flow':>6} {'flow, best half':>16}")
    for label, scene in scenes:
        robot_q, targets = _targets(scene, 5, True, np.random.default_rng(0))
        views = render_views(scene, robot_q, robot=PANDA)
        code, _ = engine.encode(np.stack([views[n] for n in engine.rig.names]).transpose(0, 3, 1, 2), label)
        for j, T in enumerate(targets):
            rows = np.broadcast_to(T, (2000, 4, 4))
            q, _, _ = engine._sample_rows(code, rows, np.random.default_rng(1), None)
            flow = refine_samples(q, rows, robot=PANDA).q
            flow_free = is_free(scene, flow, robot=PANDA)
            best = np.argsort(engine.env_scores(code, flow))[:1000]
            q7 = np.random.default_rng(2).uniform(engine.robot.lower[6], engine.robot.upper[6], 4000)
            solutions, valid = analytic_ik(np.broadcast_to(T, (4000, 4, 4)), q7)
            uniform_free = is_free(scene, solutions[valid][:2000], robot=PANDA)
            variants = []
            default = engine.policy
            for f, sc in ((False, True), (True, True), (True, False)):
                engine.policy = replace(default, guide_field=f, guide_self_screen=sc)
                variants.append(engine._guided_cells(code, T, {"score": 0.0}))
            engine.policy = default
            rates = [is_free(scene, cell_solutions(T, 2000, np.random.default_rng(3), *cells), robot=PANDA).mean()
                     for cells in variants]
            print(f"{label:16} {j:>6} {uniform_free.mean():>11.2f} {rates[0]:>14.2f} {rates[1]:>7.2f} {rates[2]:>11.2f} "
                  f"{flow_free.mean():>6.2f} {flow_free[best].mean():>16.2f}", flush=True)
            values = (uniform_free.mean(), *rates, flow_free.mean(), flow_free[best].mean())
            table.append({"scene": label, "target": j, **{c: round(float(v), 4) for c, v in zip(COLUMNS, values)}})
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": table}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
