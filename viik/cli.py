"""The ``viik`` command line: scenes, data, train, evaluate, export, serve."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

__all__ = ["main"]


def _scene_rates(scene_ids: list[str], samples: int, seed: int) -> list[dict]:
    from viik.collision import CollisionChecker
    from viik.robot import PANDA
    from viik.scenes import load_scene

    q = PANDA.sample_configurations(samples, seed)
    transforms = PANDA.link_transforms(q)
    rows = []
    self_flags = CollisionChecker(None).self_collision_from_transforms(transforms, q)
    for sid in scene_ids:
        scene = load_scene(sid)
        env = CollisionChecker(scene).env_collision_from_transforms(transforms)
        rows.append({"scene": sid, "family": scene.family, "clutter": scene.clutter,
                     "obstacles": len(scene.obstacles), "env_collision_rate": float(env.mean()),
                     "self_collision_rate": float(self_flags.mean())})
    return rows


def cmd_scenes_list(args) -> int:
    from viik.scenes import builtin_scene_ids

    rows = _scene_rates(builtin_scene_ids(), args.samples, args.seed)
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    print(f"{'scene':8} {'family':10} {'clutter':8} {'obstacles':>9} {'env-collision':>14}")
    for r in rows:
        print(f"{r['scene']:8} {r['family']:10} {r['clutter']:8} {r['obstacles']:>9} {100 * r['env_collision_rate']:>13.1f}%")
    mean = np.mean([r["env_collision_rate"] for r in rows])
    print(f"mean env-collision {100 * mean:.1f}%, self-collision {100 * rows[0]['self_collision_rate']:.1f}% "
          f"({args.samples} uniform configurations, seed {args.seed})")
    return 0


def _parse_config(text: str | None) -> np.ndarray:
    from viik.robot import JOINT_LOWER, JOINT_UPPER

    if text is None:
        return np.array([0.0, -0.4, 0.0, -2.2, 0.0, 1.9, 0.8])
    try:
        q = np.array([float(v) for v in text.replace(",", " ").split()])
    except ValueError:
        raise SystemExit(f"--config: expected 7 numbers (radians), got {text!r}") from None
    if q.shape != (7,) or not np.isfinite(q).all():
        raise SystemExit(f"--config: expected 7 finite numbers (radians), got {text!r}")
    if (q < JOINT_LOWER - 1e-9).any() or (q > JOINT_UPPER + 1e-9).any():
        raise SystemExit(f"--config: {q.tolist()} is outside the joint limits {JOINT_LOWER.tolist()} .. "
                         f"{JOINT_UPPER.tolist()}")
    return q


def _scene_arg(name: str):
    from viik.scenes import load_scene

    try:
        return load_scene(name)
    except ValueError as exc:
        raise SystemExit(str(exc)) from None


def cmd_scenes_show(args) -> int:
    from PIL import Image

    from viik.render import contact_sheet, render_views

    views = render_views(_scene_arg(args.scene), _parse_config(args.config), seed=args.seed)
    sheet = contact_sheet(views)
    if args.scale != 1:
        sheet = np.asarray(Image.fromarray(sheet).resize((sheet.shape[1] * args.scale, sheet.shape[0] * args.scale),
                                                         Image.NEAREST))
    Image.fromarray(sheet).save(args.out)
    print(f"wrote {args.out} (views {', '.join(views)})")
    return 0


def cmd_scenes_render(args) -> int:
    from PIL import Image

    from viik.render import DEFAULT_RIG, render_views

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    q = _parse_config(args.config)
    views = render_views(_scene_arg(args.scene), q, seed=args.seed)
    files = {}
    for name, image in views.items():
        Image.fromarray(image).save(out / f"{name}.png")
        files[name] = f"{name}.png"
    meta = {"scene": args.scene, "seed": args.seed, "robot_configuration": q.tolist(), "views": files,
            "rig": DEFAULT_RIG.to_json()}
    (out / "views.json").write_text(json.dumps(meta, indent=1))
    print(f"wrote {len(files)} views and views.json to {out}")
    return 0


def cmd_data_generate(args) -> int:
    from viik.dataset import DatasetSpec, generate_dataset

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
    from viik.dataset import DatasetError
    from viik.train import CheckpointError, TrainConfig, train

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
    from viik.field_data import FieldDataSpec, generate_field_data

    spec = FieldDataSpec(scenes=args.scenes, builtin_image_sets=args.builtin_image_sets, image_sets=args.image_sets,
                         points=args.points, n_labels=args.labels, seed=args.seed, processes=args.processes)
    try:
        manifest = generate_field_data(Path(args.out), spec)
    except ValueError as exc:
        raise SystemExit(f"error: {exc}") from None
    print(json.dumps(manifest))
    return 0


def cmd_field_train(args) -> int:
    from viik.train_field import FieldTrainConfig, train_field

    cfg = FieldTrainConfig(data=args.data, out=args.out, minutes=args.minutes, total_steps=args.total_steps,
                           sets=args.sets, points=args.points, lr=args.lr, seed=args.seed, threads=args.threads,
                           device=args.device, validate_every=args.validate_every,
                           model=json.loads(args.model) if args.model else {})
    try:
        train_field(cfg)
    except FileNotFoundError as exc:
        raise SystemExit(f"error: {exc}") from None
    return 0


def cmd_field_condition(args) -> int:
    from viik.finetune import FinetuneConfig, condition_on_field
    from viik.train import CheckpointError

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
    from viik.train import CheckpointError

    try:
        card = export_checkpoint(Path(args.checkpoint), Path(args.out), args.model_id, args.evaluation,
                                 args.temperature, Path(args.field_checkpoint) if args.field_checkpoint else None,
                                 args.env_margin)
    except CheckpointError as exc:
        raise SystemExit(f"error: {exc}") from None
    print(json.dumps({"model_id": card["model_id"], "parity": card["parity"], "files": card["files"]}, indent=1))
    return 0


def cmd_evaluate(args) -> int:
    from viik.evaluate import EvaluationError, evaluate_model

    try:
        evaluate_model(Path(args.model), Path(args.out), poses=args.poses, samples=args.samples, seed=args.seed,
                       threads=args.threads, scenes=args.scenes.split(",") if args.scenes is not None else None,
                       unseen=args.unseen, write_card=args.write_card)
    except EvaluationError as exc:
        raise SystemExit(f"error: {exc}") from None
    return 0


def cmd_calibrate(args) -> int:
    from viik.evaluate import calibrate_margin

    result = calibrate_margin(Path(args.model), poses=args.poses, samples=args.samples, threads=args.threads,
                              write_card=args.write_card)
    for row in result["sweep"]:
        mark = "  <- chosen" if row == result["chosen"] else ""
        print(f"margin {1000 * row['margin_m']:+5.0f} mm: {row['collision_predicted_free_pct']:5.1f} % colliding "
              f"among predicted-free, {row['kept_free_pct']:5.1f} % of the free kept{mark}")
    return 0


def _port_free_or_exit(host: str, port: int) -> None:
    import socket

    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError as exc:
            raise SystemExit(f"error: cannot listen on {host}:{port}: {exc.strerror or exc} "
                             "(another server there? choose --port)") from None


def cmd_serve(args) -> int:
    import uvicorn

    from viik.inference import ModelCardError, load_model_card
    from viik.service import create_app
    from viik.service.settings import SettingsError, load_settings, unknown_variables

    overrides = {"model_dir": Path(args.model)} if args.model else {}
    try:
        settings = load_settings(**overrides)
    except SettingsError as exc:
        raise SystemExit(f"error: {exc}") from None
    for name in unknown_variables():
        print(f"warning: {name} names no setting and is ignored (misspelt?)", file=sys.stderr)
    _port_free_or_exit(args.host, args.port)   # before the model loads, not after
    try:
        load_model_card(settings.model_dir).robot_description(settings.model_dir)
    except ModelCardError as exc:
        raise SystemExit(f"error: {exc}") from None
    # Bounded connections, idle keep-alive, header size and a drain on SIGTERM (README, Settings).
    uvicorn.run(create_app(settings), host=args.host, port=args.port, log_level="warning", access_log=False,
                limit_concurrency=settings.max_connections, timeout_keep_alive=max(1, round(settings.keep_alive_s)),
                timeout_graceful_shutdown=max(1, round(settings.shutdown_timeout_s)), h11_max_incomplete_event_size=64 * 1024)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="viik", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    scenes = sub.add_parser("scenes", help="built-in scenes").add_subparsers(dest="action", required=True)
    p = scenes.add_parser("list", help="the built-in scenes with their measured collision rates")
    p.add_argument("--samples", type=int, default=5000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_scenes_list)
    for name, func, help_text in (("show", cmd_scenes_show, "one PNG with all views"),
                                  ("render", cmd_scenes_render, "one PNG per view + views.json")):
        p = scenes.add_parser(name, help=help_text)
        p.add_argument("scene", help="built-in id (env-1 .. env-10) or a scene .json file")
        p.add_argument("--out", required=True)
        p.add_argument("--seed", type=int, default=0)
        p.add_argument("--config", help="robot configuration: 7 joint angles in radians")
        if name == "show":
            p.add_argument("--scale", type=int, default=1)
        p.set_defaults(func=func)

    data = sub.add_parser("data", help="training data").add_subparsers(dest="action", required=True)
    p = data.add_parser("generate", help="label configurations and render image sets (resumable)")
    p.add_argument("--out", required=True)
    p.add_argument("--scenes", default="default", help="'default' or comma-separated scene ids/files")
    p.add_argument("--procedural", type=int, default=20, help="procedural scenes added by 'default'")
    p.add_argument("--configs", type=int, default=200_000, help="configurations per scene")
    p.add_argument("--images", type=int, default=16, help="image sets per scene")
    p.add_argument("--shard-size", type=int, default=100_000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--processes", type=int, default=2)
    p.set_defaults(func=cmd_data_generate)

    p = sub.add_parser("train", help="train VisionFlow (resumes from OUT/checkpoint.pt)")
    p.add_argument("--data", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--minutes", type=float, default=60.0, help="wall-clock budget of this run")
    p.add_argument("--total-steps", type=int, default=200_000, help="length of the cosine schedule")
    p.add_argument("--batch", type=int, default=1024)
    p.add_argument("--lr", type=float, default=5e-4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--device", choices=["cpu", "cuda"], default="cpu")
    p.add_argument("--validate-every", type=int, default=1000)
    p.add_argument("--model", help='architecture overrides as JSON, e.g. \'{"blocks": 8, "hidden": 192}\'')
    p.set_defaults(func=cmd_train)

    field = sub.add_parser("field", help="the scene field: distances from images").add_subparsers(
        dest="action", required=True)
    p = field.add_parser("data", help="randomised workcells: image sets, query points, exact distances, labels")
    p.add_argument("--out", required=True)
    p.add_argument("--scenes", type=int, default=1000, help="randomised workcells (seeds 0..N-1)")
    p.add_argument("--builtin-image-sets", type=int, default=8, help="image sets per built-in scene (0: none)")
    p.add_argument("--image-sets", type=int, default=2, help="image sets per workcell")
    p.add_argument("--points", type=int, default=6144, help="query points per image set")
    p.add_argument("--labels", type=int, default=4000, help="FCL-labelled configurations per scene")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--processes", type=int, default=2)
    p.set_defaults(func=cmd_field_data)
    p = field.add_parser("train", help="train the scene field (resumes from OUT/field-checkpoint.pt)")
    p.add_argument("--data", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--minutes", type=float, default=60.0, help="wall-clock budget of this run")
    p.add_argument("--total-steps", type=int, default=12_000, help="length of the cosine schedule")
    p.add_argument("--sets", type=int, default=4, help="image sets per step")
    p.add_argument("--points", type=int, default=2048, help="query points per image set and step")
    p.add_argument("--lr", type=float, default=1.5e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--device", choices=["cpu", "cuda"], default="cpu")
    p.add_argument("--validate-every", type=int, default=1000)
    p.add_argument("--model", help='architecture overrides as JSON, e.g. \'{"width": 32}\'')
    p.set_defaults(func=cmd_field_train)

    p = field.add_parser("condition", help="condition a trained flow on the scene field (warm start, resumable)")
    p.add_argument("--flow-checkpoint", required=True, help="the flow to start from (viik train's checkpoint)")
    p.add_argument("--field-checkpoint", required=True, help="the trained scene field")
    p.add_argument("--data", required=True, help="the scene-field dataset (its labelled configurations)")
    p.add_argument("--out", required=True)
    p.add_argument("--minutes", type=float, default=30.0)
    p.add_argument("--total-steps", type=int, default=6000)
    p.add_argument("--batch", type=int, default=512)
    p.add_argument("--lr", type=float, default=1e-4)
    p.add_argument("--free-weight", type=float, default=1.0,
                   help="draw collision-free configurations this many times as often (tilts the proposals)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.set_defaults(func=cmd_field_condition)

    p = sub.add_parser("export", help="checkpoint -> ONNX encoder + sampler and model.json")
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--model-id", default=None, help="defaults to the output directory's name")
    p.add_argument("--evaluation", default=None, help="evaluation.json to put into the model card")
    p.add_argument("--temperature", type=float, default=1.0, help="default sampling temperature in the card")
    p.add_argument("--field-checkpoint", default=None,
                   help="scene field checkpoint (default: the one the flow was conditioned on)")
    p.add_argument("--env-margin", type=float, default=0.0,
                   help="safety margin (m) of the environment score: larger keeps fewer, safer configurations")
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("evaluate", help="paper-style evaluation of an exported model")
    p.add_argument("--model", required=True, help="model directory (model.json + ONNX)")
    p.add_argument("--out", required=True, help="directory for evaluation.json and evaluation.md")
    p.add_argument("--poses", type=int, default=20, help="test poses per scene")
    p.add_argument("--samples", type=int, default=1000, help="samples per pose")
    p.add_argument("--seed", type=int, default=12345)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--scenes", default=None, help="comma-separated built-in scene ids (default: all ten; '' for none)")
    p.add_argument("--unseen", type=int, default=24, help="held-out randomised workcells (every family, 0: none)")
    p.add_argument("--write-card", action="store_true", help="store the summary in the model's model.json")
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("calibrate", help="choose the env score's safety margin on the calibration workcells")
    p.add_argument("--model", required=True, help="model directory (model.json + ONNX)")
    p.add_argument("--poses", type=int, default=10, help="targets per calibration workcell")
    p.add_argument("--samples", type=int, default=500, help="solutions per target")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--write-card", action="store_true", help="store the chosen margin in the model's model.json")
    p.set_defaults(func=cmd_calibrate)

    p = sub.add_parser("serve", help="serve a model over HTTP (POST /solve)")
    p.add_argument("--model", default=None, help="model directory (default: VIIK_MODEL_DIR or the shipped model)")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.set_defaults(func=cmd_serve)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
