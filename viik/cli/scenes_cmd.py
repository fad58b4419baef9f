"""``viik scenes ...`` and ``viik rig``: the built-in scenes, rendering them, rig files."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from viik.cli.arguments import _position_wxyz, _rig_arg, _scene_arg


def _scene_rates(scene_ids: list[str], samples: int, seed: int) -> list[dict]:
    from viik.collision import CollisionChecker
    from viik.robot import PANDA
    from viik.scenes import load_scene

    q = PANDA.sample_configurations(samples, seed)
    transforms = PANDA.link_transforms(q)
    rows = []
    self_flags = CollisionChecker(None, robot=PANDA).self_collision_from_transforms(transforms, q)
    for sid in scene_ids:
        scene = load_scene(sid)
        env = CollisionChecker(scene, robot=PANDA).env_collision_from_transforms(transforms)
        rows.append({"scene": sid, "family": scene.family, "clutter": scene.clutter,
                     "obstacles": len(scene.obstacles), "env_collision_rate": float(env.mean()),
                     "self_collision_rate": float(self_flags.mean())})
    return rows


RATES_FILE = Path(__file__).parents[1] / "scenes_data" / "rates.json"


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

        q = free_configuration(scene, robot=PANDA)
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

    from viik.robot import PANDA
    from viik.vision.render import contact_sheet, render_views

    scene = _scene_arg(args.scene)
    rig = _rig_arg(args.rig)
    views = render_views(scene, _parse_config(args.config, scene), rig, seed=args.seed, robot=PANDA)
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

    from viik.robot import PANDA
    from viik.vision.render import render_views

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    scene = _scene_arg(args.scene)
    rig = _rig_arg(args.rig)
    q = _parse_config(args.config, scene)
    views = render_views(scene, q, rig, seed=args.seed, robot=PANDA)
    files = {}
    for name, image in views.items():
        Image.fromarray(image).save(out / f"{name}.png")
        files[name] = f"{name}.png"
    meta = {"scene": args.scene, "seed": args.seed, "robot_configuration": q.tolist(), "views": files,
            "rig": rig.to_json()}
    (out / "views.json").write_text(json.dumps(meta, indent=1))
    print(f"wrote {len(files)} views and views.json to {out}")
    return 0
