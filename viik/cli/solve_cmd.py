"""``viik solve`` (through the SDK) and ``viik inspect`` (in-process)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from viik.cli.arguments import _position_wxyz, _read_views, _rendered_rig, _rig_file, _scene_arg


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
