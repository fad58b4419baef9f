"""Training data: labelled configurations and image sets per scene, as resumable shards.

Layout of a dataset directory::

    manifest.json                    sizes, seeds, scene hashes, base rates, shard sha256s
    scenes/<scene>.json              the scene each shard was labelled against
    labels/<scene>-<k>.npz           q (n, 7) float32 radians, pose (n, 7) float32
                                     [x, y, z, qw, qx, qy, qz], self (n,) bool, env (n,) bool
    images/<scene>.npz               images (K, V, 3, H, W) uint8, robot_q (K, 7), seeds (K,)

Every shard's content is fixed by (dataset seed, scene index, shard index), so a killed
run resumes by skipping the shards already written (verified by their sha256) and the
result is byte-identical to an uninterrupted run.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from viik.files import atomic_write, atomic_write_text, sha256_file
from viik.robot import PANDA
from viik.robot.geometry import pose7
from viik.scenes import Scene, scene_hash
from viik.vision.render import DEFAULT_RIG, TRAINING_AUGMENTATION, CameraRig, SceneRenderer, stack_views

__all__ = ["DatasetSpec", "generate_dataset", "TrainingData", "load_dataset", "DatasetError", "sha256_file"]

MANIFEST = "manifest.json"


class DatasetError(RuntimeError):
    """A dataset file is missing, corrupt or inconsistent; the message names the file."""


@dataclass
class DatasetSpec:
    scenes: list[Scene]
    configs_per_scene: int = 200_000
    image_sets_per_scene: int = 16
    shard_size: int = 50_000
    seed: int = 0
    processes: int = 2


def tcp_poses(q: np.ndarray) -> np.ndarray:
    """(N, 7) float64 [x, y, z, qw, qx, qy, qz] TCP poses of (N, 7) configurations."""
    out = [pose7(PANDA.tcp_transform(q[i:i + 20000])) for i in range(0, len(q), 20000)]
    return np.concatenate(out) if out else np.zeros((0, 7))


def _atomic_save(path: Path, **arrays) -> None:
    atomic_write(path, lambda tmp: np.savez(tmp, **arrays), suffix=".tmp.npz")


def _progress(total: int, desc: str):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="cfg", smoothing=0.1, dynamic_ncols=True, mininterval=2)


def generate_dataset(out: Path, spec: DatasetSpec, rig: CameraRig = DEFAULT_RIG) -> dict:
    """Generate (or resume) a dataset; returns the manifest. See the module docstring."""
    from viik.collision import CollisionLabels
    from viik.inference.check_pool import CheckPool

    out = Path(out)
    for sub in ("labels", "images", "scenes"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    manifest_path = out / MANIFEST
    manifest = json.loads(manifest_path.read_text()) if manifest_path.exists() else {}
    header = {
        "format": 1,
        "seed": spec.seed,
        "configs_per_scene": spec.configs_per_scene,
        "image_sets_per_scene": spec.image_sets_per_scene,
        "shard_size": spec.shard_size,
        "rig": rig.to_json(),
        "scenes": [s.name for s in spec.scenes],
    }
    header = json.loads(json.dumps(header))  # compare as stored (tuples become lists)
    if manifest and manifest.get("header") != header:
        raise DatasetError(f"{manifest_path}: exists with other settings; use a new directory to change them")
    manifest.setdefault("header", header)
    manifest.setdefault("shards", {})
    manifest.setdefault("scenes", {})
    n_shards = -(-spec.configs_per_scene // spec.shard_size)
    progress = _progress(spec.configs_per_scene * len(spec.scenes), "labelling")
    started, labelled, rendered = time.time(), 0, 0
    for si, scene in enumerate(spec.scenes):
        (out / "scenes" / f"{scene.name}.json").write_text(scene.model_dump_json(indent=1))
        pool = None
        for k in range(n_shards):
            rel = f"labels/{scene.name}-{k:03d}.npz"
            n = min(spec.shard_size, spec.configs_per_scene - k * spec.shard_size)
            known = manifest["shards"].get(rel)
            if known and (out / rel).exists() and sha256_file(out / rel) == known["sha256"]:
                progress.update(n)
                continue
            rng = np.random.default_rng([spec.seed, si, k])
            q = PANDA.sample_configurations(n, rng)
            pool = pool or CheckPool(spec.processes)        # the runtime's pool, labelling here
            labels = CollisionLabels(*pool.check(q, scene, env=True, robot=PANDA))
            pose = tcp_poses(q)
            _atomic_save(out / rel, q=q.astype(np.float32), pose=pose.astype(np.float32),
                         self=labels.self_collision, env=labels.env_collision)
            manifest["shards"][rel] = {"scene": scene.name, "n": n, "sha256": sha256_file(out / rel),
                                       "self_rate": float(labels.self_collision.mean()),
                                       "env_rate": float(labels.env_collision.mean())}
            labelled += n
            _write_json(manifest_path, manifest)
            progress.update(n)
        if pool is not None:
            pool.close()
        rel = f"images/{scene.name}.npz"
        known = manifest["shards"].get(rel)
        if not (known and (out / rel).exists() and sha256_file(out / rel) == known["sha256"]):
            rng = np.random.default_rng([spec.seed, si, 10_000])
            robot_q = PANDA.sample_configurations(spec.image_sets_per_scene, rng)
            seeds = rng.integers(0, 2**31, spec.image_sets_per_scene)
            renderer = SceneRenderer(scene, rig, robot=PANDA)
            images = np.stack([stack_views(renderer.render(qi, TRAINING_AUGMENTATION, int(s)), rig)
                               for qi, s in zip(robot_q, seeds)])
            renderer.close()
            _atomic_save(out / rel, images=images, robot_q=robot_q.astype(np.float32), seeds=seeds)
            manifest["shards"][rel] = {"scene": scene.name, "n": len(images), "sha256": sha256_file(out / rel)}
            rendered += len(images)
        shards = [v for v in manifest["shards"].values() if v["scene"] == scene.name and "env_rate" in v]
        total = sum(v["n"] for v in shards)
        manifest["scenes"][scene.name] = {
            "hash": scene_hash(scene),
            "family": scene.family,
            "clutter": scene.clutter,
            "configs": total,
            "self_rate": sum(v["self_rate"] * v["n"] for v in shards) / max(total, 1),
            "env_rate": sum(v["env_rate"] * v["n"] for v in shards) / max(total, 1),
        }
        _write_json(manifest_path, manifest)
    progress.close()
    elapsed = time.time() - started
    manifest["last_run"] = {"seconds": round(elapsed, 1), "configs_labelled": labelled, "image_sets_rendered": rendered,
                            "configs_per_second": round(labelled / elapsed, 1) if labelled else None}
    _write_json(manifest_path, manifest)
    return manifest


def _write_json(path: Path, data: dict) -> None:
    atomic_write_text(path, json.dumps(data, indent=1))


@dataclass
class TrainingData:
    """All shards of a dataset in memory, grouped by scene."""

    scene_names: list[str]
    q: list[np.ndarray]          # per scene (n, 7) float32
    pose: list[np.ndarray]       # per scene (n, 7) float32
    self_flag: list[np.ndarray]  # per scene (n,) bool
    env_flag: list[np.ndarray]   # per scene (n,) bool
    images: list[np.ndarray]     # per scene (K, V, 3, H, W) uint8
    rig: CameraRig
    manifest: dict


def _load_npz(path: Path, keys: tuple[str, ...]) -> dict[str, np.ndarray]:
    if not path.exists():
        raise DatasetError(f"{path}: shard listed in the manifest is missing")
    try:
        with np.load(path) as data:
            return {k: data[k] for k in keys}
    except Exception as exc:
        raise DatasetError(f"{path}: corrupt shard ({exc})") from None


def load_dataset(root: Path, scenes: list[str] | None = None, verify: bool = True) -> TrainingData:
    """Load a dataset directory; every shard is checked against the manifest's sha256."""
    root = Path(root)
    manifest_path = root / MANIFEST
    if not manifest_path.exists():
        raise DatasetError(f"{manifest_path}: no manifest; is {root} a dataset made by `viik data generate`?")
    try:
        manifest = json.loads(manifest_path.read_text())
        names = scenes or manifest["header"]["scenes"]
        rig = CameraRig.from_json(manifest["header"]["rig"])
    except (json.JSONDecodeError, KeyError) as exc:
        raise DatasetError(f"{manifest_path}: corrupt manifest ({exc})") from None
    out = TrainingData(list(names), [], [], [], [], [], rig, manifest)
    for name in names:
        label_shards = sorted(r for r, v in manifest["shards"].items() if v["scene"] == name and r.startswith("labels/"))
        image_rel = f"images/{name}.npz"
        if not label_shards or image_rel not in manifest["shards"]:
            raise DatasetError(f"{manifest_path}: scene {name!r} is not complete in this dataset")
        parts = []
        for rel in label_shards + [image_rel]:
            if verify and (root / rel).exists() and sha256_file(root / rel) != manifest["shards"][rel]["sha256"]:
                raise DatasetError(f"{root / rel}: sha256 does not match the manifest (corrupt or changed shard)")
        for rel in label_shards:
            parts.append(_load_npz(root / rel, ("q", "pose", "self", "env")))
        out.q.append(np.concatenate([p["q"] for p in parts]))
        out.pose.append(np.concatenate([p["pose"] for p in parts]))
        out.self_flag.append(np.concatenate([p["self"] for p in parts]))
        out.env_flag.append(np.concatenate([p["env"] for p in parts]))
        out.images.append(_load_npz(root / image_rel, ("images",))["images"])
    return out
