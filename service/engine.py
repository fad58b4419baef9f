"""The inference engine: ONNX sessions, the image-feature cache, sampling, refine, verify.

Plain functions and one class, no web framework: the routes in :mod:`service.app` are
thin wrappers, and tests call the engine directly.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnxruntime as ort
import torch

from export.model_card import load_model_card
from service.verify import verify_configurations
from viik.analytic_ik import reflect_into
from viik.dequantize import FLOW_DIM
from viik.refine import refine_samples
from viik.render import CameraRig
from viik.robot import JOINT_LOWER, JOINT_UPPER, quaternion_to_matrix
from viik.scenes import Scene

__all__ = ["Engine", "PoseSolution", "FeatureCache"]


class FeatureCache:
    """A bounded, thread-safe LRU of image features keyed by sha256 of the image bytes."""

    def __init__(self, size: int) -> None:
        self.size = size
        self._items: OrderedDict[str, np.ndarray] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key: str) -> np.ndarray | None:
        with self._lock:
            value = self._items.get(key)
            if value is not None:
                self._items.move_to_end(key)
            return value

    def put(self, key: str, value: np.ndarray) -> None:
        if self.size == 0:
            return
        with self._lock:
            self._items[key] = value
            self._items.move_to_end(key)
            while len(self._items) > self.size:
                self._items.popitem(last=False)

    def __len__(self) -> int:
        return len(self._items)


@dataclass
class PoseSolution:
    configurations: np.ndarray          # (n, 7)
    self_score: np.ndarray              # (n,)
    env_score: np.ndarray               # (n,)
    position_error_m: np.ndarray | None = None
    angular_error_rad: np.ndarray | None = None
    self_collision: np.ndarray | None = None
    env_collision: np.ndarray | None = None
    requested: int = 0


def pose_matrix(position, wxyz) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = quaternion_to_matrix(np.asarray(wxyz, float)[None])[0]
    out[:3, 3] = position
    return out


class Engine:
    """A loaded model: ``encode`` images once, ``solve`` poses many times."""

    def __init__(self, model_dir: Path, threads: int = 2, cache_size: int = 64, max_rounds: int = 8) -> None:
        self.model_dir = Path(model_dir)
        self.card = load_model_card(self.model_dir)
        self.model_id = self.card["model_id"]
        self.rig = CameraRig.from_json(self.card["rig"])
        self.latent_dim = int(self.card["onnx"]["latent_dim"])
        self.max_rounds = max_rounds
        # Scale of the flow's base noise z ~ N(0, T^2 I): lower T trades diversity for
        # raw accuracy (IKFlow's latent-scale knob). The model card sets the default.
        self.temperature = float(self.card.get("sampling", {}).get("temperature", 1.0))
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        files = self.card["files"]
        self._encoder = ort.InferenceSession(str(self.model_dir / files["encoder"]["path"]), options,
                                             providers=["CPUExecutionProvider"])
        self._sampler = ort.InferenceSession(str(self.model_dir / files["sampler"]["path"]), options,
                                             providers=["CPUExecutionProvider"])
        torch.set_num_threads(threads)
        self.cache = FeatureCache(cache_size)
        self.ready = False

    def warm_up(self) -> None:
        """One encode and one full solve, so the first request pays no lazy initialisation."""
        images = np.zeros((len(self.rig.views), 3, self.rig.height, self.rig.width), np.uint8)
        h = self._encoder.run(None, {"images": images[None]})[0]
        T = pose_matrix([0.4, 0.0, 0.4], [0.0, 1.0, 0.0, 0.0])
        self.solve(h, [T], 16, refine=True, verify=True, scene=None, seed=0)
        self.ready = True

    # -- images --------------------------------------------------------------------------
    def has_feature(self, key: str) -> bool:
        return self.cache.get(key) is not None

    def encode(self, images, key: str) -> tuple[np.ndarray, bool]:
        """(V, 3, H, W) uint8, or a callable returning it (decoded only on a cache miss),
        -> (1, F) feature; returns (feature, cache_hit). ``key`` names the image set in the
        cache (:func:`service.images.cache_key`)."""
        cached = self.cache.get(key)
        if cached is not None:
            return cached, True
        if callable(images):
            images = images()
        h = self._encoder.run(None, {"images": images[None]})[0]
        self.cache.put(key, h)
        return h, False

    # -- sampling ------------------------------------------------------------------------
    def sample(self, h: np.ndarray, T: np.ndarray, n: int, rng: np.random.Generator,
               temperature: float | None = None):
        """n samples for one target transform (4, 4): (q (n, 7), self score, env score)."""
        from viik.robot import matrix_to_quaternion

        pose = np.concatenate([T[:3, 3], matrix_to_quaternion(T[None, :3, :3])[0]]).astype(np.float32)
        scale = self.temperature if temperature is None else temperature
        z = rng.standard_normal((n, FLOW_DIM), dtype=np.float32) * np.float32(scale)
        eps = rng.standard_normal((n, self.latent_dim), dtype=np.float32)
        q, s_self, s_env = self._sampler.run(None, {"image_feature": h.astype(np.float32),
                                                    "pose": np.broadcast_to(pose, (n, 7)).copy(), "z": z, "eps": eps})
        # A flow can map tail noise outside the joint box: mirror it back inside (clipping
        # would collapse all such samples onto the limit, one solution), and read a
        # non-finite score as "colliding".
        q = reflect_into(np.nan_to_num(q.astype(np.float64)), JOINT_LOWER, JOINT_UPPER)
        s_self = np.nan_to_num(s_self.astype(np.float64), nan=1.0, posinf=1.0, neginf=-1.0)
        s_env = np.nan_to_num(s_env.astype(np.float64), nan=1.0, posinf=1.0, neginf=-1.0)
        return q, s_self, s_env

    def solve(self, h: np.ndarray, targets: list[np.ndarray], n: int, refine: bool, verify: bool,
              scene: Scene | None, seed: int | None, collision_free_only: bool = False,
              temperature: float | None = None) -> tuple[list[PoseSolution], dict]:
        """Sample (and refine / verify) n solutions for each target transform.

        With ``collision_free_only`` the engine samples in rounds and keeps predicted-free
        samples (score < 0 on both flags; with ``verify``, verified-free ones) until n are
        found or ``max_rounds`` rounds are spent; each round draws twice the shortfall
        divided by the acceptance rate seen so far (at least n, at most 10000).
        """
        rng = np.random.default_rng(seed)
        timings = {"sample": 0.0, "refine": 0.0, "verify": 0.0}
        out = []
        for T in targets:
            kept: list[PoseSolution] = []
            have, drawn, accepted = 0, 0, 0
            rounds = self.max_rounds if collision_free_only else 1
            for _ in range(rounds):
                shortfall = n - have
                if shortfall <= 0:
                    break
                rate = accepted / drawn if drawn else 1.0
                m = shortfall if not collision_free_only else int(min(10000, max(n, 2 * shortfall / max(rate, 0.02))))
                t0 = time.perf_counter()
                q, s_self, s_env = self.sample(h, T, m, rng, temperature)
                timings["sample"] += time.perf_counter() - t0
                part = PoseSolution(q, s_self, s_env)
                if refine:
                    t0 = time.perf_counter()
                    r = refine_samples(q, T)
                    part.configurations, part.position_error_m, part.angular_error_rad = r.q, r.position_error_m, \
                        r.angular_error_rad
                    timings["refine"] += time.perf_counter() - t0
                keep = np.ones(m, bool)
                if collision_free_only:
                    keep = (s_self < 0) & (s_env < 0)
                if verify:
                    t0 = time.perf_counter()
                    v = verify_configurations(part.configurations, T, scene, only=keep)
                    timings["verify"] += time.perf_counter() - t0
                    part.position_error_m, part.angular_error_rad = v.position_error_m, v.angular_error_rad
                    part.self_collision, part.env_collision = v.self_collision, v.env_collision
                    if collision_free_only:
                        keep &= ~v.self_collision & (~v.env_collision if v.env_collision is not None else True)
                drawn += m
                accepted += int(keep.sum())
                idx = np.flatnonzero(keep)[:shortfall]
                kept.append(_select(part, idx))
                have += len(idx)
            result = _concat(kept)
            result.requested = n
            out.append(result)
        return out, {k: v * 1000 for k, v in timings.items()}


def _select(p: PoseSolution, idx: np.ndarray) -> PoseSolution:
    def pick(a):
        return None if a is None else a[idx]

    return PoseSolution(p.configurations[idx], p.self_score[idx], p.env_score[idx], pick(p.position_error_m),
                        pick(p.angular_error_rad), pick(p.self_collision), pick(p.env_collision))


def _concat(parts: list[PoseSolution]) -> PoseSolution:
    def cat(name):
        values = [getattr(p, name) for p in parts]
        return None if any(v is None for v in values) else np.concatenate(values)

    return PoseSolution(cat("configurations"), cat("self_score"), cat("env_score"), cat("position_error_m"),
                        cat("angular_error_rad"), cat("self_collision"), cat("env_collision"))
