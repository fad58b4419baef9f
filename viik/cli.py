"""The ``viik`` command line: scenes, data, train, evaluate, export, serve."""

from __future__ import annotations

import argparse
import json
import os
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


RATES_FILE = Path(__file__).parent / "scenes_data" / "rates.json"


def stored_scene_rates() -> dict:
    """The built-in scenes' collision rates as ``viik scenes list --measure --write`` stored them."""
    return json.loads(RATES_FILE.read_text())


def cmd_scenes_list(args) -> int:
    from viik.scenes import builtin_scene_ids

    stored = stored_scene_rates() if RATES_FILE.exists() else None
    if args.measure or stored is None or (stored["samples"], stored["seed"]) != (args.samples, args.seed):
        # Measured now: FK and FCL of every sample in every scene (about 9 s for 5000).
        rates = {"samples": args.samples, "seed": args.seed,
                 "scenes": _scene_rates(builtin_scene_ids(), args.samples, args.seed)}
        if args.write:
            from viik.files import atomic_write_text

            atomic_write_text(RATES_FILE, json.dumps(rates, indent=1) + "\n")
    else:
        rates = stored
    rows = rates["scenes"]
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    print(f"{'scene':8} {'family':10} {'clutter':8} {'obstacles':>9} {'env-collision':>14}")
    for r in rows:
        print(f"{r['scene']:8} {r['family']:10} {r['clutter']:8} {r['obstacles']:>9} {100 * r['env_collision_rate']:>13.1f}%")
    mean = np.mean([r["env_collision_rate"] for r in rows])
    print(f"mean env-collision {100 * mean:.1f}%, self-collision {100 * rows[0]['self_collision_rate']:.1f}% "
          f"({rates['samples']} uniform configurations, seed {rates['seed']}"
          f"{'' if rates is not stored else '; stored, --measure measures again'})")
    return 0


def _parse_config(text: str | None, scene=None) -> np.ndarray:
    """``--config`` as 7 angles; without it the ready pose, or the nearest free state where the
    ready pose collides with the scene (a camera never sees the robot inside an obstacle)."""
    from viik.robot import JOINT_LOWER, JOINT_UPPER

    if text is None:
        from viik.collision.free_state import free_configuration
        from viik.robot import PANDA

        q = free_configuration(scene)
        if q is None:
            raise SystemExit("error: the ready pose collides with this scene and no free state was found near it; "
                             "give --config")
        if not np.array_equal(q, PANDA.ready):
            print(f"the ready pose collides with this scene; using the nearest free state {np.round(q, 4).tolist()}",
                  file=sys.stderr)
        return q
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


def _rig_arg(path: str | None):
    """The rig of ``--rig FILE``, or the default rig."""
    from viik.vision.rig import DEFAULT_RIG, CameraRig

    return DEFAULT_RIG if path is None else CameraRig.from_json(_rig_file(path))


def cmd_rig(args) -> int:
    """Add (or replace) one camera in a rig file from a ROS camera_info YAML and the camera's pose."""
    import yaml

    from viik.robot.geometry import pose_matrix
    from viik.vision.rig import CameraRig, RigError, rig_from_camera_info

    out = Path(args.out)
    try:
        info = yaml.safe_load(Path(args.camera_info).read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise SystemExit(f"error: --camera-info {args.camera_info}: {exc}") from None
    T = pose_matrix(*_position_wxyz(args.pose, args.xyzw))
    views = json.loads(out.read_text())["views"] if out.exists() else []
    try:
        view = rig_from_camera_info(info if isinstance(info, dict) else {}, T, args.name, args.frame)
        views = [v for v in views if v.get("name") != args.name] + [view.to_json()]
        rig = CameraRig.from_json({"views": views})
    except RigError as exc:
        raise SystemExit(f"error: {exc}") from None
    out.write_text(json.dumps(rig.to_json(), indent=1) + "\n")
    print(f"wrote {out}: views {', '.join(rig.names)} ({view.width}x{view.height}, fovy {view.fovy_deg:.1f} deg)")
    return 0


def cmd_scenes_show(args) -> int:
    from PIL import Image

    from viik.vision.render import contact_sheet, render_views

    scene = _scene_arg(args.scene)
    rig = _rig_arg(args.rig)
    views = render_views(scene, _parse_config(args.config, scene), rig, seed=args.seed)
    height = max(v.shape[0] for v in views.values())
    sheet = contact_sheet({k: np.pad(v, ((0, height - v.shape[0]), (0, 0), (0, 0))) for k, v in views.items()})
    if args.scale != 1:
        sheet = np.asarray(Image.fromarray(sheet).resize((sheet.shape[1] * args.scale, sheet.shape[0] * args.scale),
                                                         Image.NEAREST))
    Image.fromarray(sheet).save(args.out)
    print(f"wrote {args.out} (views {', '.join(views)})")
    return 0


def cmd_scenes_render(args) -> int:
    from PIL import Image

    from viik.vision.render import render_views

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    scene = _scene_arg(args.scene)
    rig = _rig_arg(args.rig)
    q = _parse_config(args.config, scene)
    views = render_views(scene, q, rig, seed=args.seed)
    files = {}
    for name, image in views.items():
        Image.fromarray(image).save(out / f"{name}.png")
        files[name] = f"{name}.png"
    meta = {"scene": args.scene, "seed": args.seed, "robot_configuration": q.tolist(), "views": files,
            "rig": rig.to_json()}
    (out / "views.json").write_text(json.dumps(meta, indent=1))
    print(f"wrote {len(files)} views and views.json to {out}")
    return 0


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
    from viik.evaluation.evaluate import EvaluationError, evaluate_model

    try:
        evaluate_model(Path(args.model), Path(args.out), poses=args.poses, samples=args.samples, seed=args.seed,
                       threads=args.threads, scenes=args.scenes.split(",") if args.scenes is not None else None,
                       unseen=args.unseen, write_card=args.write_card)
    except EvaluationError as exc:
        raise SystemExit(f"error: {exc}") from None
    return 0


def cmd_calibrate(args) -> int:
    from viik.evaluation.evaluate import EvaluationError, calibrate_margin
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


def _read_views(folder: Path) -> dict[str, bytes]:
    """View name -> image bytes: the ``views.json`` map of a ``viik scenes render`` folder, else
    every PNG/JPEG in the folder named by its stem (front.png -> front)."""
    if not folder.is_dir():
        raise SystemExit(f"error: --images {folder}: not a folder")
    meta = folder / "views.json"
    if meta.exists():
        try:
            files = {name: folder / f for name, f in json.loads(meta.read_text())["views"].items()}
        except (ValueError, KeyError, TypeError, AttributeError) as exc:
            raise SystemExit(f"error: --images {meta}: not the views.json of `viik scenes render` "
                             f"({type(exc).__name__}: {exc})") from None
    else:
        files = {f.stem: f for f in sorted(folder.iterdir()) if f.suffix.lower() in (".png", ".jpg", ".jpeg")}
    if not files:
        raise SystemExit(f"error: --images {folder}: no PNG or JPEG views (or views.json) in it")
    missing = [str(f) for f in files.values() if not f.exists()]
    if missing:
        raise SystemExit(f"error: --images {folder}: missing {', '.join(missing)}")
    return {name: f.read_bytes() for name, f in files.items()}


def cmd_inspect(args) -> int:
    """Draw what the model sees in a folder of views (in-process: the model, no server)."""
    from PIL import Image

    from viik.inference import Engine
    from viik.inference.images import ImageError, decode_views
    from viik.inference.inspect import inspect_images
    from viik.robot.geometry import pose_matrix
    from viik.shipped_models import DEFAULT_MODEL_DIR
    from viik.vision.rig import RigError

    folder = Path(args.images)
    files = _read_views(folder)
    meta = json.loads((folder / "views.json").read_text()) if (folder / "views.json").is_file() else {}
    engine = Engine(Path(args.model) if args.model else DEFAULT_MODEL_DIR, threads=args.threads, check_processes=1)
    try:
        rig_json = _rig_file(args.rig) if args.rig else meta.get("rig")
        rig = engine.accept_rig(rig_json) if rig_json else engine.rig
        images = decode_views(files, rig)
    except (RigError, ImageError) as exc:
        raise SystemExit(f"error: {getattr(exc, 'field', '')}: {getattr(exc, 'message', exc)}") from None
    joints = args.joint_state if args.joint_state is not None else meta.get("robot_configuration")
    target = None
    if args.pose:
        target = pose_matrix(*_position_wxyz(args.pose, args.xyzw))
    scene = _scene_arg(args.scene) if args.scene else None
    code = engine.encode_images(images, rig)
    result = inspect_images(engine, code, rig, images, None if joints is None else np.asarray(joints, float), target,
                            scene, args.goals, args.seed)
    engine.checks.close()
    Image.fromarray(result.picture).save(args.out)
    if args.json:
        Path(args.json).write_text(json.dumps(result.to_json(), indent=1))
    agreement = result.calibration_agreement
    print(f"wrote {args.out}: {len(rig.views)} views, calibration agreement "
          f"{'-' if agreement is None else f'{agreement:.2f}'}, {100 * result.unobserved_share:.1f} % of the grid "
          f"unobserved, {len(result.goals)} goals drawn")
    return 0


def _position_wxyz(values, xyzw: bool) -> tuple[tuple, tuple]:
    """A ``--pose`` (x, y, z and a quaternion, w first or, with ``--xyzw``, last) as (position, (w, x, y, z)).

    >>> _position_wxyz([1, 2, 3, 0, 0, 0, 1], xyzw=True)
    ((1, 2, 3), (1, 0, 0, 0))
    """
    x, y, z, a, b, c, d = values
    return (x, y, z), ((d, a, b, c) if xyzw else (a, b, c, d))


def _rig_file(path: str) -> dict:
    """A rig file's JSON, checked here so that a bad file fails before any request."""
    from viik.vision.rig import CameraRig, RigError

    try:
        data = json.loads(Path(path).read_text())
        CameraRig.from_json(data)
    except (OSError, ValueError) as exc:
        raise SystemExit(f"error: --rig {path}: {exc}") from None
    except RigError as exc:
        raise SystemExit(f"error: --rig {path}: {exc}") from None
    return data


def _rendered_rig(folder: Path) -> dict | None:
    """The rig a `viik scenes render` folder's views.json names (the cameras of its images)."""
    meta = folder / "views.json"
    if not meta.is_file():
        return None
    return json.loads(meta.read_text()).get("rig")


def _solve_call(args) -> tuple[dict[str, bytes], list, dict]:
    """(images, poses, options) of the SDK's ``Client.solve`` for a ``viik solve`` command line."""
    from viik_client import Pose

    images = _read_views(Path(args.images))           # first: a bad views.json is named before its rig is read
    poses = [Pose(*_position_wxyz(values, args.xyzw)) for values in args.pose]
    options: dict = {"num_solutions": args.num_solutions, "refine": args.refine, "verify": args.verify,
                     "collision_free_only": args.collision_free_only}
    if args.scene:
        scene_file = Path(args.scene)
        if scene_file.suffix == ".json" and scene_file.exists():
            options["scene"] = json.loads(scene_file.read_text())
        else:
            options["scene_id"] = args.scene
    rig = _rig_file(args.rig) if args.rig else _rendered_rig(Path(args.images))
    optional = {"rig": rig, "seed": args.seed, "seed_configuration": args.seed_configuration,
                "joint_limit_margin": args.joint_limit_margin, "env_margin_m": args.env_margin_m}
    options.update({k: v for k, v in optional.items() if v is not None})
    return images, poses, options


def solve_summary(response: dict) -> str:
    """The summary table ``viik solve`` prints: one row per pose.

    Example:
        >>> r = {"model": "m", "timings_ms": {"total": 41.5}, "results": [{"status": "ok", "requested": 2,
        ...      "found": 2, "configurations": [[0] * 7] * 2, "position_error_m": [1e-5, 2e-5],
        ...      "angular_error_rad": [0.0, 1e-4], "self_collision": [False, False]}]}
        >>> print(solve_summary(r))  # doctest: +NORMALIZE_WHITESPACE
        pose  status       valid/requested  returned  self-free  env-free (FCL)  median pos err  median ang err
        0     ok                     2/2           2          2               -          15.0 um       0.0029 deg
        model m, server total 41.5 ms

    A short image-only result names its best candidate's shortfall (``best_env_score``):

        >>> r["results"][0].update(status="partial", found=0, requested=5, best_env_score=0.006)
        >>> print(solve_summary(r).splitlines()[-2])
        pose 0: best candidate predicted 6.0 mm short of the clearance asked (lower --env-margin-m by more)
    """
    head = (f"{'pose':5} {'status':12} {'valid/requested':>16} {'returned':>9} {'self-free':>10} {'env-free (FCL)':>15} "
            f"{'median pos err':>15} {'median ang err':>15}")
    rows = [head]
    for i, r in enumerate(response["results"]):
        n = len(r["configurations"])
        self_free = sum(not v for v in r.get("self_collision") or [])
        env = r.get("env_collision")
        env_free = "-" if env is None else str(sum(not s and not e for s, e in zip(r["self_collision"], env)))
        pos, ang = r.get("position_error_m"), r.get("angular_error_rad")
        pos_text = "-" if not pos else f"{1e6 * float(np.median(pos)):.1f} um"
        ang_text = "-" if not ang else f"{np.degrees(float(np.median(ang))):.4f} deg"
        rows.append(f"{i:<5} {r['status']:12} {str(r['found']) + '/' + str(r['requested']):>16} {n:>9} "
                    f"{self_free:>10} {env_free:>15} {pos_text:>15} {ang_text:>15}")
    for i, r in enumerate(response["results"]):
        best = r.get("best_env_score")
        if best is not None and best > 0 and r["found"] < r["requested"]:
            rows.append(f"pose {i}: best candidate predicted {1000 * best:.1f} mm short of the clearance asked "
                        "(lower --env-margin-m by more)")
    rows.append(f"model {response['model']}, server total {response['timings_ms']['total']:.1f} ms")
    return "\n".join(rows)


def cmd_solve(args) -> int:
    """POST /v1/solve through the SDK (its retries, its errors) and print the summary table."""
    if args.scene and not Path(args.scene).exists():
        from viik.scenes import BUILTIN_SCENES

        if args.scene not in BUILTIN_SCENES:
            raise SystemExit(f"error: --scene {args.scene!r}: neither a scene .json file nor a built-in id "
                             f"({', '.join(BUILTIN_SCENES)})")
    try:
        from viik_client import Client, ViikError
    except ImportError:
        raise SystemExit("error: viik solve needs the SDK: pip install ./client (make install does)") from None
    url = args.url.rstrip("/")
    images, poses, options = _solve_call(args)
    try:
        with Client(url, api_key=args.api_key or os.environ.get("VIIK_API_KEY"), timeout=args.timeout) as client:
            response = client.solve(images, poses, **options).model_dump(mode="json", exclude_unset=True)
    except ViikError as exc:
        if exc.status == 0:
            raise SystemExit(f"error: cannot reach {url}: {exc.error} (is `viik serve` running?)") from None
        detail = "; ".join(f"{d.get('field')}: {d.get('message')}" for d in exc.detail)
        raise SystemExit(f"error: {url}/v1/solve answered {exc.status}: {exc.error}: {detail}") from None
    print(solve_summary(response))
    if args.out:
        from viik.files import atomic_write_text

        atomic_write_text(Path(args.out), json.dumps(response))
        print(f"wrote {args.out}")
    return 0   # the service answered; per-pose status (partial, unreachable) is in the table


def _quantile(text: str) -> float:
    """An argparse type: a quantile strictly between 0 and 1."""
    try:
        tau = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not 0.0 < tau < 1.0:
        raise argparse.ArgumentTypeError(f"{tau} is outside (0, 1)")
    return tau


def _seed(text: str) -> int:
    """An argparse type: a seed, an integer 0 .. 2^63 - 1 (numpy's and the service's range)."""
    try:
        seed = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if not 0 <= seed <= 2**63 - 1:
        raise argparse.ArgumentTypeError(f"{seed} is outside 0 .. 2^63 - 1")
    return seed


def _port(text: str) -> int:
    """An argparse type: a TCP port number, 0-65535."""
    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port number") from None
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"{port} is outside 0-65535")
    return port


def _listen_or_exit(host: str, port: int):
    """A listening socket on host:port, bound before anything slow happens, or one error line."""
    import socket

    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise SystemExit(f"error: cannot listen on {host}:{port}: {exc.strerror or exc} "
                         "(another server there? choose --port)") from None
    # Accepted connections inherit it (Linux): a response's headers and body go out at once
    # instead of the body waiting ~40 ms on Nagle and the client's delayed ACK.
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    sock.listen(2048)
    sock.set_inheritable(True)
    return sock


def cmd_serve(args) -> int:
    import logging

    import uvicorn

    from viik.inference import ModelCardError, load_model_card
    from viik.service import create_app
    from viik.service.draining import DrainingServer
    from viik.service.settings import SettingsError, load_settings, unknown_variables

    flags = {"model_dir": Path(args.model) if args.model else None, "threads": args.threads,
             "check_processes": args.check_processes, "api_key": args.api_key, "allowed_hosts": args.allowed_hosts,
             "max_in_flight": args.max_in_flight, "rig": Path(args.rig) if args.rig else None}
    try:
        settings = load_settings(**{k: v for k, v in flags.items() if v is not None})
    except SettingsError as exc:
        raise SystemExit(f"error: {exc}") from None
    for name in unknown_variables():
        print(f"warning: {name} names no setting and is ignored (misspelt?)", file=sys.stderr)
    try:   # the card and the robot in a moment, so a wrong --model fails here, not in the background
        card = load_model_card(settings.model_dir)
        card.robot_description(settings.model_dir)
    except ModelCardError as exc:
        raise SystemExit(f"error: {exc}") from None
    level = getattr(logging, args.log_level.upper())
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    logging.getLogger("viik").setLevel(level)
    # The port is bound before the model loads: /v1/readyz answers 503 until it is ready.
    sock = _listen_or_exit(args.host, args.port)
    shown = f"[{args.host}]" if ":" in args.host else args.host
    print(f"viik {_version()}: listening on http://{shown}:{sock.getsockname()[1]} (model {card.model_id} loading; "
          f"ready when GET /v1/readyz is 200){'; bearer key required' if settings.api_key else ''}",
          file=sys.stderr, flush=True)
    app = create_app(settings)
    # Bounded connections, idle keep-alive, header size and a drain on SIGTERM (README, Settings).
    # h11 named, not left to uvicorn's choice: httptools, where installed, would be picked instead
    # and has no header-size cap (a request with 200 KB of headers was served).
    config = uvicorn.Config(app, log_level=args.log_level if args.log_level != "info" else "warning", access_log=False,
                            http="h11",
                            limit_concurrency=settings.max_connections,
                            timeout_keep_alive=max(1, round(settings.keep_alive_s)),
                            timeout_graceful_shutdown=max(1, round(settings.shutdown_timeout_s)),
                            h11_max_incomplete_event_size=64 * 1024)
    server = DrainingServer(config, app.state, settings.drain_s)
    app.state.stop_server = lambda: setattr(server, "should_exit", True)
    server.run(sockets=[sock])
    if app.state.load_error:
        print(f"error: the model did not load: {app.state.load_error}", file=sys.stderr)
        return 1
    return 0


def _version() -> str:
    from viik import __version__ as version

    return version


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="viik", description=__doc__, formatter_class=_Help)
    parser.add_argument("--version", action="version", version=f"viik {_version()}")
    sub = parser.add_subparsers(dest="command", required=True)

    scenes = sub.add_parser("scenes", help="built-in scenes").add_subparsers(dest="action", required=True)
    p = scenes.add_parser("list", help="the built-in scenes with their measured collision rates")
    p.add_argument("--samples", type=int, default=5000, help="uniform configurations per scene")
    p.add_argument("--seed", type=_seed, default=0, help="seed of those configurations")
    p.add_argument("--measure", action="store_true",
                   help="measure the rates now instead of reading the stored ones (other --samples/--seed do too)")
    p.add_argument("--write", action="store_true", help="with a measurement: store it as the rates to show")
    p.add_argument("--json", action="store_true", help="print the rows as JSON")
    p.set_defaults(func=cmd_scenes_list)
    for name, func, help_text in (("show", cmd_scenes_show, "one PNG with all views"),
                                  ("render", cmd_scenes_render, "one PNG per view + views.json")):
        p = scenes.add_parser(name, help=help_text)
        p.add_argument("scene", help="built-in id (env-1 .. env-10) or a scene .json file")
        p.add_argument("--out", required=True, help="the PNG to write" if name == "show" else "folder for the views")
        p.add_argument("--seed", type=_seed, default=0, help="seed of the lighting and colour jitter")
        p.add_argument("--config", help="robot configuration: 7 joint angles in radians (default: the ready pose, "
                                        "or the nearest collision-free state where it collides)")
        p.add_argument("--rig", default=None, help="a rig file (`viik rig` makes one from ROS camera_info): render "
                                                   "what those cameras would see (default: the model's rig)")
        if name == "show":
            p.add_argument("--scale", type=int, default=1, help="enlarge the sheet this many times")
        p.set_defaults(func=func)

    data = sub.add_parser("data", help="training data").add_subparsers(dest="action", required=True)
    p = data.add_parser("generate", help="label configurations and render image sets (resumable)")
    p.add_argument("--out", required=True)
    p.add_argument("--scenes", default="default", help="'default' or comma-separated scene ids/files")
    p.add_argument("--procedural", type=int, default=20, help="procedural scenes added by 'default'")
    p.add_argument("--configs", type=int, default=200_000, help="configurations per scene")
    p.add_argument("--images", type=int, default=16, help="image sets per scene")
    p.add_argument("--shard-size", type=int, default=100_000)
    p.add_argument("--seed", type=_seed, default=0)
    p.add_argument("--processes", type=int, default=2)
    p.set_defaults(func=cmd_data_generate)

    p = sub.add_parser("train", help="train VisionFlow (resumes from OUT/checkpoint.pt)")
    p.add_argument("--data", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--minutes", type=float, default=60.0, help="wall-clock budget of this run")
    p.add_argument("--total-steps", type=int, default=200_000, help="length of the cosine schedule")
    p.add_argument("--batch", type=int, default=1024)
    p.add_argument("--lr", type=float, default=5e-4)
    p.add_argument("--seed", type=_seed, default=0)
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
    p.add_argument("--seed", type=_seed, default=0)
    p.add_argument("--processes", type=int, default=2)
    p.add_argument("--first-scene", type=int, default=0,
                   help="leave out the workcells before this one (a multiple of --scenes-per-shard): shards identical "
                        "to the whole dataset's, for a stage on workcells the earlier stages never saw")
    p.add_argument("--scenes-per-shard", type=int, default=20, help="workcells per shard file")
    p.add_argument("--shards", type=int, default=None,
                   help="make only this many shards from --first-scene on: one worker's part of a sharded job "
                        "(e.g. a Kubernetes Indexed Job, --first-scene = index x shards x scenes-per-shard)")
    p.add_argument("--default-rig-fraction", type=float, default=0.25,
                   help="share of image sets from the default rig; the others from random rigs of the envelope")
    p.set_defaults(func=cmd_field_data)
    p = field.add_parser("train", help="train the scene field (resumes from OUT/field-checkpoint.pt)")
    p.add_argument("--data", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--minutes", type=float, default=60.0, help="wall-clock budget of this run")
    p.add_argument("--total-steps", type=int, default=12_000, help="length of the cosine schedule")
    p.add_argument("--sets", type=int, default=4,
                   help="image sets per step: the global batch (under torchrun each of N processes takes sets/N)")
    p.add_argument("--points", type=int, default=2048, help="query points per image set and step")
    p.add_argument("--lr", type=float, default=1.5e-3)
    p.add_argument("--warmup-steps", type=int, default=300, help="steps of linear warm-up before the cosine decay")
    p.add_argument("--seed", type=_seed, default=0)
    p.add_argument("--threads", type=int, default=2, help="torch threads per process")
    p.add_argument("--device", choices=["cpu", "cuda"], default="cpu")
    p.add_argument("--validate-every", type=int, default=1000)
    p.add_argument("--val-scenes", type=int, default=40,
                   help="validation workcells: the calibration ones where the dataset has them, else its last N")
    p.add_argument("--log-every", type=int, default=100, help="steps between loss lines")
    p.add_argument("--checkpoint-minutes", type=float, default=3.0, help="minutes between checkpoints")
    p.add_argument("--model", help='architecture overrides as JSON, e.g. \'{"width": 32}\'')
    p.add_argument("--quantile", type=_quantile, default=0.5,
                   help="tau of the pinball loss: 0.5 the median distance (weighted L1); lower predicts a lower "
                        "quantile, conservative where the images leave an obstacle's place uncertain")
    p.add_argument("--calibration-m", type=float, default=0.02,
                   help="calibration error given to the network: each camera moved by up to this (metres)")
    p.add_argument("--calibration-deg", type=float, default=1.0, help="... and turned by up to this (degrees)")
    p.add_argument("--view-dropout", type=float, default=0.3,
                   help="chance that a rig of three or more views loses some of them in a step (never below two)")
    p.add_argument("--init-from", default=None,
                   help="a field checkpoint whose image trunk a fresh run starts from (the fusion starts anew)")
    p.add_argument("--keep-snapshots", action="store_true",
                   help="keep each validation's checkpoint as OUT/field-checkpoint-STEP.pt (for a training curve)")
    p.set_defaults(func=cmd_field_train)
    p = field.add_parser("validate", help="a field checkpoint's L1, IoU and sphere-score AUC on a dataset's "
                                          "validation workcells (its last --val-scenes)")
    p.add_argument("--checkpoint", required=True, help="a scene field checkpoint (field-checkpoint.pt)")
    p.add_argument("--data", required=True, help="the scene-field dataset")
    p.add_argument("--val-scenes", type=int, default=40,
                   help="validation workcells: the calibration ones where the dataset has them, else its last N")
    p.add_argument("--grids", type=int, default=40, help="workcells whose grid scores their labels (AUC)")
    p.add_argument("--threads", type=int, default=2)
    p.set_defaults(func=cmd_field_validate)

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
    p.add_argument("--seed", type=_seed, default=0)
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
    p.add_argument("--seed", type=_seed, default=12345)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--scenes", default=None, help="comma-separated built-in scene ids (default: all ten; '' for none)")
    p.add_argument("--unseen", type=int, default=24, help="held-out randomised workcells (every family, 0: none)")
    p.add_argument("--write-card", action="store_true", help="store the summary in the model's model.json")
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("evaluate-rigs", help="image-only goals under random rigs, calibration error, colour response "
                                             "and mesh obstacles, judged with FCL (viik.evaluation.rig_evaluation)")
    p.add_argument("--model", required=True, help="model directory (model.json + ONNX)")
    p.add_argument("--out", required=True, help="directory for rigs.json and rigs.md")
    p.add_argument("--scenes", type=int, default=12, help="held-out workcells per condition")
    p.add_argument("--targets", type=int, default=8, help="free target poses per workcell")
    p.add_argument("--samples", type=int, default=200, help="goals asked for per target")
    p.add_argument("--seed", type=_seed, default=2026)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--env-margin-m", type=float, default=None, help="the requests' margin (default: the card's)")
    p.set_defaults(func=cmd_evaluate_rigs)

    p = sub.add_parser("calibrate", help="choose the env score's safety margin on the calibration workcells")
    p.add_argument("--model", required=True, help="model directory (model.json + ONNX)")
    p.add_argument("--poses", type=int, default=10, help="targets per calibration workcell")
    p.add_argument("--samples", type=int, default=500, help="solutions per target")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--write-card", action="store_true", help="store the chosen margin in the model's model.json")
    p.add_argument("--keep-margin", type=float, default=None,
                   help="keep this margin (metres, a multiple of 0.005) instead of the rule's pick; the sweep and "
                        "the pick are still recorded")
    p.add_argument("--target-collision", type=float, default=0.025,
                   help="the rule: the smallest margin whose predicted-free goals collide at most this often ...")
    p.add_argument("--min-kept", type=float, default=0.7, help="... while keeping at least this share of the free")
    p.set_defaults(func=cmd_calibrate)

    p = sub.add_parser("serve", help="serve a model over HTTP (POST /v1/solve)", formatter_class=_Help,
                       description="Serve a model over HTTP. Every setting is also a VIIK_* environment variable "
                                   "(README, 'Settings'): VIIK_MODEL_DIR, VIIK_THREADS, VIIK_CHECK_PROCESSES, "
                                   "VIIK_API_KEY, VIIK_ALLOWED_HOSTS, VIIK_MAX_IN_FLIGHT, VIIK_MAX_QUEUE, "
                                   "VIIK_CACHE_SIZE, VIIK_MAX_BODY_BYTES, VIIK_DEFAULT_DEADLINE_MS, ...; a flag "
                                   "given here overrides its variable. The port is bound at once; GET /v1/readyz "
                                   "answers 503 until the model is loaded and warmed up.")
    p.add_argument("--model", default=None, help="model directory (model.json + ONNX) [VIIK_MODEL_DIR; default: the "
                                                 "shipped model]")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (0.0.0.0: every interface)")
    p.add_argument("--port", type=_port, default=8000, help="TCP port (0: any free one)")
    p.add_argument("--threads", type=int, default=None, help="onnxruntime threads [VIIK_THREADS, default 2]")
    p.add_argument("--check-processes", type=int, default=None,
                   help="worker processes for the exact FCL checks [VIIK_CHECK_PROCESSES, default 2]")
    p.add_argument("--api-key", default=None,
                   help="require 'Authorization: Bearer KEY' [VIIK_API_KEY, default: none]; the variable keeps the "
                        "key out of the process list")
    p.add_argument("--allowed-hosts", default=None,
                   help="accepted Host headers, comma-separated [VIIK_ALLOWED_HOSTS, default localhost,127.0.0.1,::1]")
    p.add_argument("--max-in-flight", type=int, default=None,
                   help="solve requests computed at once [VIIK_MAX_IN_FLIGHT, default 2]")
    p.add_argument("--rig", default=None,
                   help="rig file of the cameras of requests that send no rig [VIIK_RIG, default: the model's]")
    p.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"],
                   help="log level of the service (the access log is VIIK_LOG_REQUESTS)")
    p.set_defaults(func=cmd_serve)

    p = sub.add_parser("solve", help="ask a running service for IK solutions and print a summary table",
                       formatter_class=_Help,
                       description="POST /v1/solve with the views in --images (a `viik scenes render` folder, or "
                                   "one PNG/JPEG per view named by the view) for each --pose; prints one summary "
                                   "row per pose and, with --out, writes the full response as JSON.")
    p.add_argument("--url", default="http://127.0.0.1:8000", help="the service")
    p.add_argument("--images", required=True, help="folder with one image per view (front.png, left.png, ...)")
    p.add_argument("--pose", type=float, nargs=7, action="append", required=True,
                   metavar=("X", "Y", "Z", "QW", "QX", "QY", "QZ"),
                   help="target TCP pose in the robot base frame: metres and a (w, x, y, z) quaternion; repeat "
                        "for several poses")
    p.add_argument("--xyzw", action="store_true", help="read each --pose quaternion as (x, y, z, w), ROS order")
    p.add_argument("-n", "--n", type=int, default=1000, dest="num_solutions", help="solutions per pose")
    p.add_argument("--refine", action=argparse.BooleanOptionalAction, default=True,
                   help="project onto the exact pose (closed form, LM fallback)")
    p.add_argument("--verify", action="store_true", help="FK errors and, with --scene, exact FCL environment checks")
    p.add_argument("--scene", default=None, help="built-in scene id (env-1 .. env-10) or a scene .json file")
    p.add_argument("--collision-free-only", action="store_true", help="return only collision-free solutions")
    p.add_argument("--seed-configuration", type=float, nargs=7, default=None, metavar="Q",
                   help="the robot's current joint state: results ordered valid first, then nearest to it")
    p.add_argument("--joint-limit-margin", type=float, default=None, help="radians kept from every joint limit")
    p.add_argument("--env-margin-m", type=float, default=None,
                   help="metres of clearance the image prediction demands (default: the model card's)")
    p.add_argument("--seed", type=_seed, default=None, help="makes the sampling reproducible")
    p.add_argument("--timeout", type=float, default=60.0, help="seconds to wait for the response")
    p.add_argument("--api-key", default=None, help="bearer key [default: $VIIK_API_KEY]")
    p.add_argument("--out", default=None, help="write the whole response here as JSON")
    p.add_argument("--rig", default=None, help="rig file of the cameras (default: the views.json of --images where "
                                               "it names one, else the server's rig)")
    p.set_defaults(func=cmd_solve)

    p = sub.add_parser("inspect", help="a picture of what the model sees in a folder of views (no server needed)",
                       description="Draws, per view, the image, the robot's outline at --joint-state through the "
                                   "calibration, the predicted obstacle surface coloured by depth, unobserved space "
                                   "shaded and, with --pose, a handful of goals; below, top-down and side maps of "
                                   "the predicted occupancy (against the exact one with --scene).")
    p.add_argument("--images", required=True, help="a `viik scenes render` folder or one image per view")
    p.add_argument("--rig", default=None, help="rig file (default: the folder's views.json rig, else the model's)")
    p.add_argument("--joint-state", type=float, nargs=7, default=None, metavar="Q",
                   help="the robot's joint state in the images (default: the folder's views.json one)")
    p.add_argument("--pose", type=float, nargs=7, default=None, metavar=("X", "Y", "Z", "QW", "QX", "QY", "QZ"),
                   help="a target whose goals are drawn")
    p.add_argument("--xyzw", action="store_true", help="read the --pose quaternion as (x, y, z, w)")
    p.add_argument("--scene", default=None, help="built-in id or scene .json: exact verdicts and occupancy")
    p.add_argument("--goals", type=int, default=6, help="goals of the target to draw")
    p.add_argument("--seed", type=_seed, default=0)
    p.add_argument("--model", default=None, help="model directory (default: the shipped model)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out", required=True, help="the PNG to write")
    p.add_argument("--json", default=None, help="also write the data behind the picture here")
    p.set_defaults(func=cmd_inspect)

    p = sub.add_parser("rig", help="add a camera to a rig file from a ROS camera_info YAML and its pose",
                       description="Adds (or replaces, by name) one view in the rig file --out, creating it: the "
                                   "rectified camera of a ROS camera_info YAML (its projection matrix P, else K) "
                                   "and the camera's pose in the robot base frame. Images sent with the rig must be "
                                   "rectified, at camera_info's width and height.")
    p.add_argument("--out", required=True, help="the rig file (JSON) to write or extend")
    p.add_argument("--name", required=True, help="the view's name (the image of this camera is sent under it)")
    p.add_argument("--camera-info", required=True, help="ROS camera_info YAML (camera_calibration's output)")
    p.add_argument("--pose", type=float, nargs=7, required=True, metavar=("X", "Y", "Z", "QW", "QX", "QY", "QZ"),
                   help="T_base_camera: the camera's position (m) and orientation (w, x, y, z) in the base frame")
    p.add_argument("--xyzw", action="store_true", help="read the --pose quaternion as (x, y, z, w), ROS order")
    p.add_argument("--frame", choices=["opencv", "opengl"], default="opencv",
                   help="axes of the camera frame in --pose: opencv (x right, y down, z forward: ROS optical "
                        "frames) or opengl (x right, y up, looking along -z)")
    p.set_defaults(func=cmd_rig)
    for p in _every_parser(parser):
        p.formatter_class = _Help
        for action in p._actions:
            if action.option_strings and not action.help:
                action.help = _COMMON_HELP.get(action.dest)
    return parser


#: Help of the options many commands share.
_COMMON_HELP = {
    "out": "output directory (created; a rerun resumes or overwrites what it wrote)",
    "data": "dataset directory",
    "seed": "random seed (the whole run is reproducible from it)",
    "processes": "worker processes",
    "threads": "torch / onnxruntime threads",
    "device": "where to train",
    "batch": "samples per optimiser step",
    "lr": "peak learning rate (AdamW, warm-up then cosine)",
    "validate_every": "steps between validations (and the log lines)",
    "minutes": "wall-clock budget of this run (a checkpoint is kept; rerun to resume)",
    "total_steps": "length of the cosine schedule",
    "shard_size": "configurations per data shard",
    "checkpoint": "the checkpoint to export",
}


class _Help(argparse.ArgumentDefaultsHelpFormatter):
    """Help that shows every option's default (where it has one: None and False say nothing)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        if action.default in (None, False) or action.default is argparse.SUPPRESS:
            return action.help or ""
        return super()._get_help_string(action)


def _every_parser(parser: argparse.ArgumentParser):
    yield parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                yield from _every_parser(sub)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except OSError as exc:
        # A path given that cannot be read or written (an --out in a folder that does not exist
        # or may not be written): one line that names it, not a traceback.
        where = f": {exc.filename}" if exc.filename else ""
        raise SystemExit(f"error: {exc.strerror or exc}{where}") from None


if __name__ == "__main__":
    sys.exit(main())
