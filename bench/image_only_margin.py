"""``collision_free_only`` without a scene (images only) at several request margins.

The service's image-only mode keeps a goal when the field predicts every link sphere at least
``env_margin_m`` clear of the workcell (default: the model card's calibrated margin, +20 mm). Per margin,
over the evaluation's own targets and image sets (``viik evaluate``'s seeds: the same targets
as docs/evaluation), built-in scenes and unseen workcells: the share of targets that get no
goal (and by how much their best candidate fell short: their ``best_env_score``), that get
100 or more of 1000, and the exact (FCL) collision share of what is returned.
In-process, shipped model, 2 threads.

Run: ``python -m bench.image_only_margin [--json docs/bench/image-only-margin.json]``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from viik.evaluation.margin_calibration import image_only_margins
from viik.evaluation.protocol import evaluation_seed, held_out_workcells
from viik.inference import Engine
from viik.scenes import builtin_scene_ids, load_scene
from viik.shipped_models import DEFAULT_MODEL_DIR


def summary(rows: list[dict]) -> list[dict]:
    """Per (group, margin): the rows' targets, returns and collisions pooled."""
    out = []
    for key in sorted({(r["group"], r["margin_m"], r["card_margin"]) for r in rows}, key=lambda k: (k[0], -k[1])):
        group = [r for r in rows if (r["group"], r["margin_m"], r["card_margin"]) == key]
        targets = sum(r["targets"] for r in group)
        returned = sum(r["returned"] for r in group)
        out.append({"group": key[0], "margin_m": key[1], "card_margin": key[2], "scenes": len(group),
                    "targets": targets,
                    "none_returned_pct": 100 * sum(r["none_returned"] for r in group) / targets,
                    "at_least_100_pct": 100 * sum(r["at_least_100"] for r in group) / targets,
                    "mean_returned": returned / targets,
                    "env_collision_pct": 100 * sum(r["env_collisions"] for r in group) / max(returned, 1),
                    "none_shortfall_mm": _quartiles([1000 * b for r in group for b in r["none_shortfall_m"]])})
    return out


def _quartiles(values: list[float]) -> list[float] | None:
    """[min, 25 %, median, 75 %, max] of the values, or None when there are none."""
    return [float(v) for v in np.percentile(values, [0, 25, 50, 75, 100])] if values else None


def markdown(rows: list[dict]) -> str:
    lines = ["| group | env_margin_m | targets with no goal | their shortfall (best_env_score): min / median / max | "
             "targets with >= 100 | mean returned | env collisions among returned |",
             "|---|---:|---:|---|---:|---:|---:|"]
    for r in summary(rows):
        margin = f"{1000 * r['margin_m']:+.0f} mm" + (" (card)" if r["card_margin"] else "")
        q = r["none_shortfall_mm"]
        shortfall = "-" if q is None else f"{q[0]:+.1f} / {q[2]:+.1f} / {q[4]:+.1f} mm"
        lines.append(f"| {r['group']} ({r['scenes']} scenes, {r['targets']} targets) | {margin} | "
                     f"{r['none_returned_pct']:.1f} % | {shortfall} | {r['at_least_100_pct']:.1f} % | "
                     f"{r['mean_returned']:.0f} | {r['env_collision_pct']:.2f} % |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default=str(DEFAULT_MODEL_DIR))
    parser.add_argument("--margins", type=float, nargs="+", default=[0.01, 0.0, -0.01],
                        help="request margins (m) besides the card's")
    parser.add_argument("--poses", type=int, default=20)
    parser.add_argument("--samples", type=int, default=1000)
    parser.add_argument("--unseen", type=int, default=24, help="held-out workcells (viik evaluate's)")
    parser.add_argument("--scenes", nargs="*", default=None, help="built-in scenes (default all)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--json", default=None, help="write the rows and the summary here")
    args = parser.parse_args(argv)
    engine = Engine(Path(args.model), threads=args.threads, cache_size=0)
    margins = [None, *args.margins]
    groups = [("builtin", [load_scene(s) for s in (args.scenes if args.scenes is not None else builtin_scene_ids())]),
              ("unseen", held_out_workcells(args.unseen) if args.unseen else [])]
    rows, started = [], time.time()
    for group, scenes in groups:
        for i, scene in enumerate(scenes):
            # viik evaluate's seed for this scene (by its place in the evaluation's list): the same
            # targets and images as docs/evaluation.
            place = builtin_scene_ids().index(scene.name) if group == "builtin" else i
            seed = evaluation_seed(group, place)
            for row in image_only_margins(engine, scene, margins, args.poses, args.samples, seed):
                rows.append({"group": group, **row})
                print(f"{group} {scene.name} {1000 * row['margin_m']:+.0f} mm: none {row['none_returned']}, "
                      f"mean {row['mean_returned']:.0f}, collisions {row['env_collisions']} of {row['returned']} "
                      f"({time.time() - started:.0f} s)", flush=True)
    print(markdown(rows))
    if args.json:
        command = " ".join(["python -m bench.image_only_margin", *(sys.argv[1:] if argv is None else argv)])
        Path(args.json).write_text(json.dumps({"command": command,
                                               "rows": rows, "summary": summary(rows)}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
