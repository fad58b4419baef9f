"""``viik data``, ``viik train``, ``viik field ...``, ``viik export``, ``viik evaluate*`` and
``viik calibrate``: the recipe's commands (they import torch and MuJoCo when run)."""

from __future__ import annotations

import json
from pathlib import Path

from viik.cli.arguments import _scene_arg


def cmd_data_generate(args) -> int:
    from viik.training.dataset import DatasetSpec, generate_dataset

    if args.scenes == "default":
        from viik.scenes import default_training_scenes

        scenes = default_training_scenes(args.procedural)
    else:
        scenes = [_scene_arg(s) for s in args.scenes.split(",")]
    spec = DatasetSpec(scenes, args.configs, args.images, args.shard_size, args.seed, args.processes)
    manifest = generate_dataset(Path(args.out), spec)
    print(json.dumps(manifest["last_run"]))
    return 0


def cmd_train(args) -> int:
    from viik.training.dataset import DatasetError
    from viik.training.train import CheckpointError, TrainConfig, train

    model = json.loads(args.model) if args.model else {}
    cfg = TrainConfig(data=args.data, out=args.out, minutes=args.minutes, total_steps=args.total_steps,
                      batch=args.batch, lr=args.lr, seed=args.seed, threads=args.threads, device=args.device,
                      validate_every=args.validate_every, model=model)
    try:
        train(cfg)
    except (DatasetError, CheckpointError) as exc:
        raise SystemExit(f"error: {exc}") from None
    return 0


def cmd_field_data(args) -> int:
    from viik.training.field_data import FieldDataSpec, generate_field_data

    spec = FieldDataSpec(scenes=args.scenes, builtin_image_sets=args.builtin_image_sets, image_sets=args.image_sets,
                         points=args.points, n_labels=args.labels, seed=args.seed, processes=args.processes,
                         scenes_per_shard=args.scenes_per_shard, default_rig_fraction=args.default_rig_fraction)
    try:
        manifest = generate_field_data(Path(args.out), spec, first_scene=args.first_scene, shards=args.shards)
    except ValueError as exc:
        raise SystemExit(f"error: {exc}") from None
    print(json.dumps(manifest))
    return 0


def cmd_field_train(args) -> int:
    from viik.training.train_field import FieldTrainConfig, train_field

    cfg = FieldTrainConfig(data=args.data, out=args.out, minutes=args.minutes, total_steps=args.total_steps,
                           sets=args.sets, points=args.points, lr=args.lr, seed=args.seed, threads=args.threads,
                           device=args.device, validate_every=args.validate_every, quantile=args.quantile,
                           warmup_steps=args.warmup_steps, val_scenes=args.val_scenes, log_every=args.log_every,
                           checkpoint_minutes=args.checkpoint_minutes,
                           calibration_m=args.calibration_m, calibration_deg=args.calibration_deg,
                           view_dropout=args.view_dropout, init_from=args.init_from,
                           keep_snapshots=args.keep_snapshots,
                           model=json.loads(args.model) if args.model else {})
    try:
        train_field(cfg)
    except FileNotFoundError as exc:
        raise SystemExit(f"error: {exc}") from None
    return 0


def cmd_field_validate(args) -> int:
    import torch

    from viik.training.field_data import load_field_data
    from viik.training.train_field import load_field_checkpoint, split_image_sets, validate

    torch.set_num_threads(args.threads)
    try:
        model, ckpt = load_field_checkpoint(Path(args.checkpoint))    # first: the dataset is the large read
        data = load_field_data(Path(args.data))
    except FileNotFoundError as exc:
        raise SystemExit(f"error: {exc}") from None
    _, val_sets = split_image_sets(data, args.val_scenes)
    if not len(val_sets):
        raise SystemExit(f"error: {args.data}: no validation workcells (--val-scenes {args.val_scenes})")
    print(json.dumps({"checkpoint": args.checkpoint, "step": ckpt["step"], "data": args.data,
                      **validate(model, data, val_sets, max_grids=args.grids)}))
    return 0


def cmd_field_condition(args) -> int:
    from viik.training.finetune import FinetuneConfig, condition_on_field
    from viik.training.train import CheckpointError

    cfg = FinetuneConfig(flow_checkpoint=args.flow_checkpoint, field_checkpoint=args.field_checkpoint, data=args.data,
                         out=args.out, minutes=args.minutes, total_steps=args.total_steps, batch=args.batch, lr=args.lr,
                         seed=args.seed, threads=args.threads, free_weight=args.free_weight)
    try:
        condition_on_field(cfg)
    except (FileNotFoundError, CheckpointError) as exc:
        raise SystemExit(f"error: {exc}") from None
    return 0


def cmd_export(args) -> int:
    from viik.export.cli import export_checkpoint
    from viik.training.train import CheckpointError

    try:
        card = export_checkpoint(Path(args.checkpoint), Path(args.out), args.model_id, args.evaluation,
                                 args.temperature, Path(args.field_checkpoint) if args.field_checkpoint else None,
                                 args.env_margin)
    except CheckpointError as exc:
        raise SystemExit(f"error: {exc}") from None
    print(json.dumps({"model_id": card["model_id"], "parity": card["parity"], "files": card["files"]}, indent=1))
    return 0


def cmd_evaluate_rigs(args) -> int:
    from viik.evaluation.rig_evaluation import evaluate_rigs, markdown_table

    result = evaluate_rigs(Path(args.model), Path(args.out), args.scenes, args.targets, args.samples, args.seed,
                           threads=args.threads, margin=args.env_margin_m)
    print(markdown_table(result))
    return 0


def cmd_evaluate(args) -> int:
    from viik.evaluation.evaluate import evaluate_model
    from viik.evaluation.protocol import EvaluationError

    try:
        evaluate_model(Path(args.model), Path(args.out), poses=args.poses, samples=args.samples, seed=args.seed,
                       threads=args.threads, scenes=args.scenes.split(",") if args.scenes is not None else None,
                       unseen=args.unseen, write_card=args.write_card)
    except EvaluationError as exc:
        raise SystemExit(f"error: {exc}") from None
    return 0


def cmd_calibrate(args) -> int:
    from viik.evaluation.margin_calibration import calibrate_margin
    from viik.evaluation.protocol import EvaluationError
    from viik.inference.model_card import ModelCardError

    try:
        result = calibrate_margin(Path(args.model), poses=args.poses, samples=args.samples, threads=args.threads,
                                  write_card=args.write_card, keep_margin=args.keep_margin,
                                  target_collision=args.target_collision, min_kept=args.min_kept)
    except (ModelCardError, EvaluationError) as exc:
        raise SystemExit(f"error: {exc}") from None
    for row in result["sweep"]:
        mark = ("  <- chosen" if row == result["chosen"] else "") + \
            ("  <- the rule's pick" if result["kept_by_request"] and row == result["rule_pick"] else "")
        print(f"margin {1000 * row['margin_m']:+5.0f} mm: {row['collision_predicted_free_pct']:5.1f} % colliding "
              f"among predicted-free, {row['kept_free_pct']:5.1f} % of the free kept{mark}")
    return 0
