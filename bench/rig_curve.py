"""The image-only figures against training time: each kept field checkpoint of a run
(``viik field train --keep-snapshots``) exported with the model's flow and judged by
:func:`viik.evaluation.rig_evaluation.evaluate_rigs` on a few conditions, with fewer workcells than the
full evaluation (the same protocol and seeds, so the last point is comparable in kind).

Run: ``python -m bench.rig_curve --run runs/field-rigs --model runs/model [--json docs/bench/rig-curve.json]``.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import tempfile
import time
import warnings
from pathlib import Path

import torch

from viik.evaluation.rig_evaluation import CONDITIONS, evaluate_rigs

#: The rows of the curve: the default rig, random 4- and 2-view rigs.
CURVE_CONDITIONS = tuple(c for c in CONDITIONS if c.name in ("today's rig", "random 4-view rigs",
                                                              "random 2-view rigs"))


def _export(field_checkpoint: Path, model: Path, flow_checkpoint: Path, out: Path) -> None:
    """A copy of ``model`` whose encoder is this field's (the flow and the card's margin as they are)."""
    from viik.export.onnx_export import ENCODER_FILE, export_model
    from viik.files import sha256_file
    from viik.inference.model_card import MODEL_CARD
    from viik.training.field_data import FIELD_BOX
    from viik.training.train import load_checkpoint
    from viik.training.train_field import GRID_STEP, load_field_checkpoint
    from viik.vision.scene_field import GridSpec

    shutil.copytree(model, out, dirs_exist_ok=True)
    card = json.loads((model / MODEL_CARD).read_text())
    flow, _ = load_checkpoint(flow_checkpoint)
    field, _ = load_field_checkpoint(field_checkpoint)
    with tempfile.TemporaryDirectory() as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        export_model(flow, Path(tmp), field, GridSpec.over_box(*FIELD_BOX, GRID_STEP))
        shutil.copy(Path(tmp) / ENCODER_FILE, out / ENCODER_FILE)
    card["files"]["encoder"]["sha256"] = sha256_file(out / ENCODER_FILE)
    (out / MODEL_CARD).write_text(json.dumps(card, indent=1) + "\n")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", required=True, help="a field training run folder with field-checkpoint-STEP.pt files")
    parser.add_argument("--model", required=True, help="the exported model whose flow and card the points share")
    parser.add_argument("--flow", default="models/viik-panda-default/train-checkpoint.pt",
                        help="the flow checkpoint the model was exported with")
    parser.add_argument("--scenes", type=int, default=6)
    parser.add_argument("--targets", type=int, default=6)
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    torch.set_num_threads(2)
    snapshots = sorted(Path(args.run).glob("field-checkpoint-*.pt"), key=lambda p: int(re.findall(r"\d+", p.name)[-1]))
    points = []
    for path in snapshots + [Path(args.run) / "field-checkpoint.pt"]:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
        with tempfile.TemporaryDirectory() as tmp:
            _export(path, Path(args.model), Path(args.flow), Path(tmp))
            result = evaluate_rigs(Path(tmp), None, args.scenes, args.targets, conditions=CURVE_CONDITIONS,
                                   log=lambda *_: None)
        point = {"step": ckpt["step"], "wall_minutes": round(ckpt["wall_seconds"] / 60, 1),
                 **{name: entry["summary"] for name, entry in result["conditions"].items()}}
        points.append(point)
        print(json.dumps({"step": point["step"], "wall_minutes": point["wall_minutes"],
                          **{n: {k: round(v, 3) for k, v in s.items() if k in ("env_pct", "at_least_half_pct",
                                                                              "hard_auc")}
                             for n, s in point.items() if isinstance(s, dict)}}))
    result = {"date": time.strftime("%Y-%m-%d"), "run": args.run, "scenes": args.scenes, "targets": args.targets,
              "points": points}
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
