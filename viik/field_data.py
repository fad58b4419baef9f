"""Training data of the scene field: image sets, query points with exact distances, labels.

For each workcell (randomised by :func:`viik.scenes.generate_workcell`, plus the built-in
scenes) a shard holds, per image set (the robot drawn at a random collision-free
configuration, camera and light jittered):

- ``points`` (P, 3): where the service will ask, mixed from four sources: uniform in the
  field's box; near obstacle surfaces (|d| < 6 cm); the link-sphere centres of random
  configurations, weighted towards those close to an obstacle; and the sphere centres of
  the robot drawn in the images (it is not an obstacle, and the field must learn that);
- ``distance`` (P,): the exact signed distance to the obstacles (:mod:`viik.sdf`);

and per workcell ``n_labels`` uniform configurations with their TCP pose and exact FCL
self- and environment-collision flags (for the flow and for evaluation).

A shard's content is fixed by (seed, shard index), so generation resumes by skipping
finished shards and two runs give identical files. Shards are written by a pool of
worker processes (one renderer and one collision checker each).

Layout: ``<out>/manifest.json`` and ``<out>/shard-<k>.npz`` with ``images`` (S*K, V, 3,
H, W) uint8, ``points`` (S*K, P, 3) float16, ``distance`` (S*K, P) float16, ``image_scene``
(S*K,), ``robot_q`` (S*K, 7), ``q`` (S*n, 7) float32, ``pose`` (S*n, 7) float32, ``self``
and ``env`` (S*n,) bool, ``label_scene`` (S*n,), and ``scenes`` (S,) their JSON.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from viik.files import atomic_write

__all__ = ["FieldDataSpec", "FIELD_BOX", "generate_field_data", "load_field_data", "FieldData", "sample_query_points"]

#: The axis-aligned box (base frame, metres) the scene field covers: every link sphere of
#: every configuration of the Panda lies inside it.
FIELD_BOX = (np.array([-1.05, -1.05, -0.10]), np.array([1.05, 1.05, 1.40]))


@dataclass
class FieldDataSpec:
    scenes: int = 1000                 # randomised training workcells (seeds 0..scenes-1)
    builtin_image_sets: int = 8        # image sets of each built-in scene (0: leave them out)
    image_sets: int = 2                # image sets per workcell
    points: int = 6144                 # query points per image set
    n_labels: int = 4000               # FCL-labelled configurations per scene
    scenes_per_shard: int = 20
    seed: int = 0
    processes: int = 2
    extra: dict = field(default_factory=dict)


def sample_query_points(scene, rng: np.random.Generator, n: int, robot_q: np.ndarray | None = None) -> np.ndarray:
    """(n, 3) query points of the four kinds in the module docstring (fractions 1/4, 1/4, 5/12, 1/12)."""
    from viik.robot import sample_configurations
    from viik.sdf import scene_distance
    from viik.spheres import load_sphere_model

    lo, hi = FIELD_BOX
    n_uniform, n_surface = n // 4, n // 4
    n_drawn = n // 12 if robot_q is not None else 0
    n_links = n - n_uniform - n_surface - n_drawn
    uniform = rng.uniform(lo, hi, (n_uniform, 3))
    candidates = rng.uniform(lo, hi, (40 * n_surface, 3))
    near = candidates[np.abs(scene_distance(scene, candidates)) < 0.06]
    if len(near) < n_surface:
        near = np.concatenate([near, rng.uniform(lo, hi, (n_surface - len(near), 3))])
    surface = near[rng.choice(len(near), n_surface, replace=False)] + rng.normal(0, 0.005, (n_surface, 3))
    spheres = load_sphere_model()
    env = spheres.subset(tuple(range(1, len(spheres.links))))
    centres = spheres.world_centres(sample_configurations(max(8, 3 * n_links // len(env)), rng))[:, env].reshape(-1, 3)
    d = scene_distance(scene, centres)
    weight = np.exp(-np.clip(d, 0, None) / 0.08)
    links = centres[rng.choice(len(centres), n_links, replace=len(centres) < n_links, p=weight / weight.sum())]
    parts = [uniform, surface, links + rng.normal(0, 0.01, links.shape)]
    if n_drawn:
        drawn = spheres.world_centres(robot_q[None])[0, env]
        parts.append(drawn[rng.integers(len(drawn), size=n_drawn)] + rng.normal(0, 0.03, (n_drawn, 3)))
    return np.clip(np.concatenate(parts), lo, hi)


def _free_robot_pose(scene, rng: np.random.Generator) -> np.ndarray:
    """A random configuration whose spheres are clear of the obstacles (the robot in the images)."""
    from viik.robot import sample_configurations
    from viik.sdf import scene_distance
    from viik.spheres import load_sphere_model

    spheres = load_sphere_model()
    env = spheres.subset(tuple(range(1, len(spheres.links))))
    q = sample_configurations(32, rng)
    c = spheres.world_centres(q)[:, env]
    clearance = (scene_distance(scene, c.reshape(-1, 3)).reshape(len(q), -1) - spheres.radii[env]).min(1)
    return q[int(np.argmax(clearance))]


def _scenes_of_shard(spec: FieldDataSpec, k: int):
    from viik.scenes import builtin_scene_ids, generate_workcell, load_scene

    start = k * spec.scenes_per_shard
    out = []
    for i in range(start, min(start + spec.scenes_per_shard, _n_scenes(spec))):
        if i < spec.scenes:
            out.append((generate_workcell(i), spec.image_sets))
        else:
            out.append((load_scene(builtin_scene_ids()[i - spec.scenes]), spec.builtin_image_sets))
    return out


def _n_scenes(spec: FieldDataSpec) -> int:
    return spec.scenes + (10 if spec.builtin_image_sets > 0 else 0)


def _make_shard(args: tuple[dict, int, str]) -> str:
    spec_dict, k, out = args
    import torch

    torch.set_num_threads(1)
    from viik.collision import CollisionChecker
    from viik.dataset import tcp_poses
    from viik.render import DEFAULT_RIG, TRAINING_AUGMENTATION, SceneRenderer, stack_views
    from viik.robot import sample_configurations
    from viik.sdf import scene_distance

    spec = FieldDataSpec(**spec_dict)
    path = Path(out) / f"shard-{k:04d}.npz"
    if path.exists():
        return path.name
    rng = np.random.default_rng([spec.seed, k])
    arrays: dict[str, list] = {key: [] for key in ("images", "points", "distance", "image_scene", "robot_q", "q",
                                                   "pose", "self", "env", "label_scene")}
    scenes_json = []
    for local, (scene, image_sets) in enumerate(_scenes_of_shard(spec, k)):
        scenes_json.append(scene.model_dump_json())
        renderer = SceneRenderer(scene, DEFAULT_RIG)
        for _ in range(image_sets):
            robot_q = _free_robot_pose(scene, rng)
            views = renderer.render(robot_q, TRAINING_AUGMENTATION, int(rng.integers(2**31)))
            points = sample_query_points(scene, rng, spec.points, robot_q)
            arrays["images"].append(stack_views(views, DEFAULT_RIG))
            arrays["points"].append(points.astype(np.float16))
            arrays["distance"].append(np.clip(scene_distance(scene, points), -0.5, 0.5).astype(np.float16))
            arrays["image_scene"].append(local)
            arrays["robot_q"].append(robot_q.astype(np.float32))
        renderer.close()
        q = sample_configurations(spec.n_labels, rng)
        labels = CollisionChecker(scene).check(q)
        arrays["q"].append(q.astype(np.float32))
        arrays["pose"].append(tcp_poses(q).astype(np.float32))
        arrays["self"].append(labels.self_collision)
        arrays["env"].append(labels.env_collision)
        arrays["label_scene"].append(np.full(spec.n_labels, local, np.int32))
    stacked = {key: (np.stack(v) if key in ("images", "points", "distance", "robot_q") else
                     np.asarray(v) if key == "image_scene" else np.concatenate(v)) for key, v in arrays.items()}
    atomic_write(path, lambda tmp: np.savez(tmp, scenes=np.array(scenes_json), **stacked), suffix=".tmp.npz")
    return path.name


def generate_field_data(out: Path, spec: FieldDataSpec, log=print) -> dict:
    """Generate (or resume) the scene-field dataset into ``out``; returns the manifest."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    manifest_path = out / "manifest.json"
    header = asdict(spec)
    header.pop("processes")
    if manifest_path.exists():
        old = json.loads(manifest_path.read_text())
        if old["spec"] != header:
            raise ValueError(f"{manifest_path}: exists with other settings; use a new directory to change them")
    manifest_path.write_text(json.dumps({"spec": header, "complete": False}, indent=1))
    n_shards = -(-_n_scenes(spec) // spec.scenes_per_shard)
    todo = [k for k in range(n_shards) if not (out / f"shard-{k:04d}.npz").exists()]
    started = time.time()
    log(f"{n_shards} shards, {len(todo)} to make, {spec.processes} processes")
    jobs = [(asdict(spec), k, str(out)) for k in todo]
    if spec.processes > 1:
        with mp.get_context("spawn").Pool(spec.processes) as pool:
            for i, name in enumerate(pool.imap_unordered(_make_shard, jobs)):
                log(f"{name} ({i + 1}/{len(todo)}, {time.time() - started:.0f} s)")
    else:
        for i, job in enumerate(jobs):
            log(f"{_make_shard(job)} ({i + 1}/{len(todo)}, {time.time() - started:.0f} s)")
    manifest = {"spec": header, "complete": True, "shards": n_shards, "seconds_last_run": round(time.time() - started, 1)}
    manifest_path.write_text(json.dumps(manifest, indent=1))
    return manifest


@dataclass
class FieldData:
    """A scene-field dataset in memory; image sets and labels indexed by a global scene id."""

    images: np.ndarray        # (I, V, 3, H, W) uint8
    points: np.ndarray        # (I, P, 3) float16
    distance: np.ndarray      # (I, P) float16
    image_scene: np.ndarray   # (I,) global scene index
    robot_q: np.ndarray       # (I, 7)
    q: np.ndarray             # (N, 7) float32
    pose: np.ndarray          # (N, 7) float32
    self_flag: np.ndarray     # (N,) bool
    env_flag: np.ndarray      # (N,) bool
    label_scene: np.ndarray   # (N,) global scene index
    scenes: list[str]         # scene JSON per global index


def load_field_data(root: Path, max_shards: int | None = None) -> FieldData:
    """Load every finished shard of a scene-field dataset (in shard order)."""
    shards = sorted(Path(root).glob("shard-*.npz"))[:max_shards]
    if not shards:
        raise FileNotFoundError(f"{root}: no shard-*.npz; run `viik field data` first")
    parts: dict[str, list] = {}
    offset = 0
    for path in shards:
        with np.load(path) as z:
            for key in ("images", "points", "distance", "robot_q", "q", "pose", "self", "env"):
                parts.setdefault(key, []).append(z[key])
            parts.setdefault("image_scene", []).append(z["image_scene"] + offset)
            parts.setdefault("label_scene", []).append(z["label_scene"] + offset)
            parts.setdefault("scenes", []).extend(z["scenes"].tolist())
            offset += len(z["scenes"])
    cat = {k: np.concatenate(v) for k, v in parts.items() if k != "scenes"}
    return FieldData(cat["images"], cat["points"], cat["distance"], cat["image_scene"], cat["robot_q"], cat["q"],
                     cat["pose"], cat["self"], cat["env"], cat["label_scene"], parts["scenes"])
