"""Each of map mode's heuristics switched off, side by side with the policy as shipped.

Map mode's policy (:class:`viik.inference.map_policy.MapModePolicy`) holds every heuristic
as a field; this bench builds, for each, the policy with that heuristic off and times
``Engine.solve`` in map mode on the rows ``bench.map_mode`` reports (in one process, the
shipped model, two check processes, the workcell's own rendered views):

- K = 10 and K = 1000 verified-free goals for random targets (TCP poses of free uniform
  configurations), and K = 1000 for hard ones (solution sets 2-50 % free),
- a batch of poses x 100 goals each,

in env-1, env-5 and an unseen workcell. After one untimed pass (each workcell's first solves
build the workers' checkers), every setting runs once on every row per repeat, the order of
the settings reversed every other repeat; a row's figure is the median over repeats of the
time summed over its targets, and the candidates checked (``drawn``). The shipped policy runs
twice, as itself and as a control (which must earn nothing). A heuristic earns its place on
a row where, paired repeat by repeat, the time with it off over the time with it on has a
median of 1.05 or more and exceeds 1 in at least 80 % of the repeats.

Run: ``python -m bench.heuristics [--repeats 10] [--json docs/bench/heuristics.json]``.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from bench.map_mode import _targets
from viik.files import atomic_write_text
from viik.inference import Engine, SolveOptions
from viik.inference.map_policy import MapModePolicy
from viik.robot import PANDA
from viik.scenes import WORKCELL_TEST_SEEDS, generate_workcell, load_scene
from viik.shipped_models import DEFAULT_MODEL_DIR
from viik.vision.render import render_views

ROOT = Path(__file__).resolve().parent.parent
NEVER = 10**9
CONTROL = "as shipped (control)"

#: Setting -> the policy fields that switch one heuristic off.
OFF = {
    "direct draws for small needs": dict(small_direct=False, many_probes=NEVER),
    "probes of several targets batched": dict(many_probes=NEVER),
    "guided pool: image field": dict(guide_field=False),
    "guided pool: self screen": dict(guide_self_screen=False),
    "cells re-weighted by the checks": dict(adaptive_cells=False),
    "back to uniform where guidance misleads": dict(guide_mislead_ratio=0.0),
    "flow pool": dict(flow_try_rate=0.0),
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--targets", type=int, default=5, help="targets per row and workcell")
    parser.add_argument("--batch", type=int, default=16, help="poses of the batch row")
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--json", default=str(ROOT / "docs" / "bench" / "heuristics.json"))
    args = parser.parse_args(argv)
    shipped = MapModePolicy()
    # The control is the shipped policy again, timed as a setting of its own: how far two runs
    # of the same policy differ on a row is the noise a heuristic's figure must clear.
    settings = {"as shipped": shipped, CONTROL: replace(shipped)} | \
        {name: replace(shipped, **off) for name, off in OFF.items()}
    engine = Engine(DEFAULT_MODEL_DIR, threads=2, check_processes=2)
    engine.warm_up()
    rows = []    # (label, code, scene, targets, k)
    for label, scene in [("env-1", load_scene("env-1")), ("env-5", load_scene("env-5")),
                         ("unseen", generate_workcell(WORKCELL_TEST_SEEDS[0] + 7))]:
        rng = np.random.default_rng(0)
        robot_q, random_targets = _targets(scene, args.targets + args.batch, False, rng)
        _, hard = _targets(scene, args.targets, True, rng)
        views = render_views(scene, robot_q, engine.rig, robot=PANDA)
        code = engine.encode_images([views[n].transpose(2, 0, 1) for n in engine.rig.names])
        rows += [(f"{label} K=10", code, scene, random_targets[:args.targets], 10),
                 (f"{label} K=1000", code, scene, random_targets[:args.targets], 1000),
                 (f"{label} hard K=1000", code, scene, hard, 1000),
                 (f"{label} {args.batch} poses x 100", code, scene, random_targets[args.targets:], 100)]
    times = {s: {r[0]: [] for r in rows} for s in settings}
    drawn = {s: {r[0]: [] for r in rows} for s in settings}
    names = list(settings)

    def run_row(label, code, scene, targets, k, seed) -> tuple[float, int]:
        calls = [list(targets)] if "poses" in label else [[T] for T in targets]
        t0, spent = time.perf_counter(), 0
        for c, T in enumerate(calls):
            results, _ = engine.solve(code, T, SolveOptions(n=k, refine=True, verify=True, scene=scene, seed=seed + c,
                                                            collision_free_only=True, scores=False))
            spent += sum(r.drawn for r in results)
        return 1000 * (time.perf_counter() - t0), spent

    # Untimed first: each workcell's first solves build the workers' checkers and distance bounds.
    for row in rows:
        run_row(*row, seed=10**6)
    for repeat in range(args.repeats):
        for name in (names if repeat % 2 == 0 else names[::-1]):
            engine.policy = settings[name]
            for row in rows:
                ms, spent = run_row(*row, seed=100 * repeat)
                times[name][row[0]].append(ms)
                drawn[name][row[0]].append(spent)
        print(f"repeat {repeat + 1}/{args.repeats} done", flush=True)
    engine.checks.close()
    table = {name: {label: {"ms": float(np.median(times[name][label])), "drawn": float(np.median(drawn[name][label]))}
                    for label in times[name]} for name in names}
    verdict = {}
    for name in [CONTROL, *OFF]:
        # Paired by repeat (same seeds, neighbouring in time): the ratio of each repeat's time
        # off to the shipped policy's. A row is earned where the median ratio is 1.05 or more and
        # the heuristic's absence was slower in at least 80 % of the repeats.
        rows_earned, worst, worst_ratio = [], None, 0.0
        for label in times[name]:
            ratio = np.array(times[name][label]) / np.array(times["as shipped"][label])
            median = float(np.median(ratio))
            if median >= 1.05 and (ratio > 1).mean() >= 0.8:
                rows_earned.append(label)
            if median > worst_ratio:
                worst, worst_ratio = label, median
        verdict[name] = {"largest median slowdown when off %": round(100 * (worst_ratio - 1), 1), "on row": worst,
                         "rows it earns": rows_earned, "earns its place": bool(rows_earned)}
    report = {"command": "python -m bench.heuristics " + " ".join(argv or []), "repeats": args.repeats,
              "off": {k: {f: v for f, v in o.items()} for k, o in OFF.items()}, "table": table, "verdict": verdict,
              "ms_per_repeat": times, "drawn_per_repeat": drawn}
    print(f"{'heuristic off':45s} " + " ".join(f"{label:>20s}" for label in table["as shipped"]))
    for name in names:
        print(f"{name:45s} " + " ".join(f"{table[name][label]['ms']:14.0f} ms" for label in table["as shipped"]))
    for name, v in verdict.items():
        print(f"{name:45s} {v}")
    if args.json:
        atomic_write_text(Path(args.json), json.dumps(report, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
