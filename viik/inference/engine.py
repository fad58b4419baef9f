"""The inference engine: ONNX sessions, the image cache, sampling, refine, scores, verify.

Plain functions and one class, no web framework: the routes of :mod:`viik.service` are
thin wrappers, evaluation and the benchmarks call the engine directly, and none of it
needs torch. Everything robot-specific comes from the model card's robot description.

Per image set the encoder gives an :class:`ImageCode`: the flow's image feature and, for
models with a scene field, the workcell's predicted distance grid; both are cached by a
hash of the image bytes. Per target pose the engine then

1. samples the flow (configurations and the paper's two flag scores),
2. refines on request (closed-form projection, LM fallback),
3. computes every returned configuration's link frames once (numpy FK) and from them
   - ``env_score``: the predicted environment score of *that* configuration (the refined
     one when refined), from the distance grid and the link spheres (:mod:`viik.env_score`),
   - ``self_collision``: exact FCL self-collision, in every mode (it needs no map),
4. with a scene and ``verify``: FK pose errors and exact FCL environment collisions.

``collision_free_only`` keeps, without a scene, configurations predicted env-free and
exactly self-free; with a scene and ``verify``, exactly free ones: predictions then only
order the candidates (lowest score first), they never exclude a verifiably free one.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnxruntime as ort

from viik.analytic_ik import reflect_into
from viik.env_score import environment_scores, sphere_penetrations
from viik.geometry import pose7, pose_matrix
from viik.inference.model_card import load_model_card
from viik.inference.verify import checker_for, checker_lock, verify_configurations
from viik.refine import refine_samples
from viik.scenes import Scene
from viik.spheres import SphereModel

__all__ = ["Engine", "PoseSolution", "FeatureCache", "ImageCode", "SOLUTION_POSITION_TOLERANCE_M",
           "SOLUTION_ANGULAR_TOLERANCE_RAD", "pose_matrix"]

#: What counts as a solution of the target after refinement (the service's 1 mm / 0.5° claim).
SOLUTION_POSITION_TOLERANCE_M = 1e-3
SOLUTION_ANGULAR_TOLERANCE_RAD = float(np.radians(0.5))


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


@dataclass(frozen=True)
class ImageCode:
    """What the encoder makes of one image set: the flow's feature (1, F) and the distance grid (X, Y, Z) or None."""

    feature: np.ndarray
    grid: np.ndarray | None = None


@dataclass
class PoseSolution:
    configurations: np.ndarray          # (n, dof)
    self_score: np.ndarray              # (n,) the flow's self-collision flag output (paper)
    env_score: np.ndarray               # (n,) predicted env score of the returned configuration
    flow_env_score: np.ndarray | None = None   # (n,) the flow's env flag output (paper), of the raw sample
    env_probability: np.ndarray | None = None  # (n,) sigmoid(env_score / scale)
    position_error_m: np.ndarray | None = None
    angular_error_rad: np.ndarray | None = None
    self_collision: np.ndarray | None = None   # (n,) exact (FCL), always
    env_collision: np.ndarray | None = None    # (n,) exact (FCL), with a scene and verify
    arm_env_score: np.ndarray | None = None    # (n,) the env score of links 1-6 alone
    requested: int = 0
    target_env_score: float | None = None      # the hand and fingers at the target, predicted
    drawn: int = 0                             # samples drawn over all rounds


class Engine:
    """A loaded model: ``encode`` images once, ``solve`` poses many times."""

    def __init__(self, model_dir: Path, threads: int = 2, cache_size: int = 64, max_rounds: int = 8) -> None:
        self.model_dir = Path(model_dir)
        self.card = load_model_card(self.model_dir)
        self.model_id = self.card.model_id
        # The robot and its limits are the model's (the card's), never a module constant.
        self.robot = self.card.robot_description(self.model_dir)
        if self.card.flow_dim != self.robot.dof + 3:
            raise ValueError(f"{self.model_dir}: flow_dim {self.card.flow_dim} does not fit {self.robot.dof} joints")
        self.rig = self.card.camera_rig()
        self.latent_dim = self.card.onnx.latent_dim
        self.max_rounds = max_rounds
        # Scale of the flow's base noise z ~ N(0, T^2 I): lower T trades diversity for
        # raw accuracy (IKFlow's latent-scale knob). The model card sets the default.
        self.temperature = self.card.sampling.temperature
        field = self.card.scene_field
        self.field_spec = self.card.grid_spec()
        self.env_margin = field.score.margin_m if field else 0.0
        self.env_probability_scale = field.score.probability_scale_m if field else 0.01
        self.field_truncation = field.truncation_m if field else 0.15
        self.spheres = SphereModel.from_json(field.spheres) if field and field.spheres else \
            self.robot.sphere_model(scoring=True)
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        files = self.card.files
        self._encoder = ort.InferenceSession(str(self.model_dir / files["encoder"].path), options,
                                             providers=["CPUExecutionProvider"])
        self._sampler = ort.InferenceSession(str(self.model_dir / files["sampler"].path), options,
                                             providers=["CPUExecutionProvider"])
        self.cache = FeatureCache(cache_size)
        self._n_links = len(self.robot.link_names)
        self.ready = False

    @property
    def has_scene_field(self) -> bool:
        return self.field_spec is not None

    def warm_up(self) -> None:
        """One encode and one full solve, so the first request pays no lazy initialisation."""
        images = np.zeros((len(self.rig.views), 3, self.rig.height, self.rig.width), np.uint8)
        code = self.encode_images(images)
        T = self.robot.tcp_transform(self.robot.ready[None])[0]
        self.solve(code, [T], 16, refine=True, verify=True, scene=None, seed=0)
        self.ready = True

    # -- images --------------------------------------------------------------------------
    def has_feature(self, key: str) -> bool:
        return self.cache.get(key) is not None

    def encode_images(self, images: np.ndarray) -> ImageCode:
        """(V, 3, H, W) uint8 -> :class:`ImageCode` (no cache)."""
        outputs = self._encoder.run(None, {"images": images[None]})
        grid = outputs[1][0] if len(outputs) > 1 else None
        return ImageCode(outputs[0], grid)

    def encode(self, images, key: str) -> tuple[ImageCode, bool]:
        """(V, 3, H, W) uint8, or a callable returning it (decoded only on a cache miss),
        -> (:class:`ImageCode`, cache_hit). ``key`` names the image set in the cache
        (:func:`service.images.cache_key`)."""
        cached = self.cache.get(key)
        if cached is not None:
            return cached, True
        if callable(images):
            images = images()
        code = self.encode_images(images)
        self.cache.put(key, code)
        return code, False

    # -- sampling ------------------------------------------------------------------------
    def sample(self, code: ImageCode | np.ndarray, T: np.ndarray, n: int, rng: np.random.Generator,
               temperature: float | None = None):
        """n flow samples for one target transform (4, 4): (q (n, dof), flow self score, flow env score)."""
        h = code.feature if isinstance(code, ImageCode) else code
        pose = pose7(T).astype(np.float32)
        scale = self.temperature if temperature is None else temperature
        z = rng.standard_normal((n, self.card.flow_dim), dtype=np.float32) * np.float32(scale)
        eps = rng.standard_normal((n, self.latent_dim), dtype=np.float32)
        q, s_self, s_env = self._sampler.run(None, {"image_feature": h.astype(np.float32),
                                                    "pose": np.broadcast_to(pose, (n, 7)).copy(), "z": z, "eps": eps})
        # A flow can map tail noise outside the joint box: mirror it back inside (clipping
        # would collapse all such samples onto the limit, one solution), and read a
        # non-finite score as "colliding".
        q = reflect_into(np.nan_to_num(q.astype(np.float64)), self.robot.lower, self.robot.upper)
        s_self = np.nan_to_num(s_self.astype(np.float64), nan=1.0, posinf=1.0, neginf=-1.0)
        s_env = np.nan_to_num(s_env.astype(np.float64), nan=1.0, posinf=1.0, neginf=-1.0)
        return q, s_self, s_env

    def link_frames(self, q: np.ndarray) -> np.ndarray:
        """(N, L + 1, 4, 4): the robot's links, then the TCP."""
        return self.robot.frames(q)

    def env_scores(self, code: ImageCode, q: np.ndarray, frames: np.ndarray | None = None,
                   margin: float | None = None, links: tuple[int, ...] | None = None) -> np.ndarray | None:
        """Predicted environment scores (N,) of configurations (N, dof) from the code's grid; None without a field."""
        if code.grid is None:
            return None
        frames = self.link_frames(q) if frames is None else frames
        return environment_scores(code.grid, self.field_spec, q, self.env_margin if margin is None else margin,
                                  self.spheres, self.field_truncation, transforms=frames[:, :self._n_links],
                                  links=self.robot.env_links if links is None else links, robot=self.robot)

    def target_score(self, code: ImageCode, T: np.ndarray) -> float:
        """Predicted env score (m) of the TCP-rigid links (the Panda's link 7, hand and fingers)
        with the TCP at T: common to every solution."""
        q0 = self.robot.ready[None]
        frames = self.link_frames(q0)
        # Those links are rigid with the TCP: move them from where the ready pose puts them to T.
        frames[0] = T @ np.linalg.inv(frames[0, self._n_links]) @ frames[0]
        return float(self.env_scores(code, q0, frames, links=self.robot.tcp_rigid_links)[0])

    def _candidates(self, code: ImageCode, T: np.ndarray, m: int, rng, temperature, refine: bool, verify: bool,
                    scene: Scene | None, timings: dict) -> PoseSolution:
        t0 = time.perf_counter()
        q, s_self, s_env = self.sample(code, T, m, rng, temperature)
        timings["sample"] += time.perf_counter() - t0
        part = PoseSolution(q, s_self, s_env, flow_env_score=s_env)
        if refine:
            t0 = time.perf_counter()
            r = refine_samples(q, T, robot=self.robot)
            part.configurations, part.position_error_m, part.angular_error_rad = r.q, r.position_error_m, \
                r.angular_error_rad
            timings["refine"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        frames = self.link_frames(part.configurations)
        if code.grid is not None:
            pen, link = sphere_penetrations(code.grid, self.field_spec, frames[:, :self._n_links], self.env_margin,
                                            self.spheres, self.field_truncation, links=self.robot.env_links)
            part.env_score = pen.max(1)
            arm = np.isin(link, self.robot.arm_links)
            part.arm_env_score = pen[:, arm].max(1) if arm.any() else np.full(len(pen), -np.inf)
        part.env_probability = 1 / (1 + np.exp(-np.clip(part.env_score / self.env_probability_scale, -50, 50)))
        checker = checker_for(None, self.robot)
        with checker_lock(checker):
            part.self_collision = checker.self_collision_from_transforms(frames[:, :self._n_links],
                                                                         part.configurations)
        timings["score"] += time.perf_counter() - t0
        if verify:
            t0 = time.perf_counter()
            v = verify_configurations(part.configurations, T, scene, frames=frames, self_collision=part.self_collision,
                                      robot=self.robot)
            timings["verify"] += time.perf_counter() - t0
            part.position_error_m, part.angular_error_rad = v.position_error_m, v.angular_error_rad
            part.env_collision = v.env_collision
        return part

    def solve(self, code: ImageCode | np.ndarray, targets: list[np.ndarray], n: int, refine: bool, verify: bool,
              scene: Scene | None, seed: int | None, collision_free_only: bool = False,
              temperature: float | None = None) -> tuple[list[PoseSolution], dict]:
        """Sample (and refine / score / verify) n solutions for each target transform.

        With ``collision_free_only`` the engine samples in rounds and keeps the free ones
        (see the module docstring) until n are found or ``max_rounds`` rounds are spent;
        each round draws twice the shortfall divided by the acceptance rate seen so far
        (at least n, at most 10000).
        """
        if not isinstance(code, ImageCode):
            code = ImageCode(np.asarray(code))
        rng = np.random.default_rng(seed)
        timings = {"sample": 0.0, "refine": 0.0, "score": 0.0, "verify": 0.0}
        exact_env = verify and scene is not None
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
                part = self._candidates(code, T, m, rng, temperature, refine, verify, scene, timings)
                order = np.arange(m)
                keep = np.ones(m, bool)
                on_target = None
                if part.position_error_m is not None:
                    on_target = (part.position_error_m <= SOLUTION_POSITION_TOLERANCE_M) & \
                        (part.angular_error_rad <= SOLUTION_ANGULAR_TOLERANCE_RAD)
                if collision_free_only:
                    keep = ~part.self_collision
                    if exact_env:
                        keep &= ~part.env_collision
                        order = np.argsort(part.env_score, kind="stable")
                    elif refine and part.arm_env_score is not None:
                        # Refined solutions share the hand's pose (the target's): the hand is
                        # judged once per target (target_env_score), the arm per solution.
                        keep &= part.arm_env_score < 0
                    else:
                        keep &= part.env_score < 0
                    if on_target is not None:
                        keep &= on_target   # a free configuration off the target is no solution
                drawn += m
                accepted += int(keep.sum())
                idx = order[keep[order]][:shortfall]
                kept.append(_select(part, idx))
                have += len(idx)
                if collision_free_only and on_target is not None and not on_target.any():
                    break   # refinement reached the target nowhere: the pose is unreachable, more rounds cannot help
            result = _concat(kept)
            result.requested, result.drawn = n, drawn
            if code.grid is not None:
                result.target_env_score = self.target_score(code, T)
            out.append(result)
        return out, {k: v * 1000 for k, v in timings.items()}


_FIELDS = ("configurations", "self_score", "env_score", "flow_env_score", "env_probability", "position_error_m",
           "angular_error_rad", "self_collision", "env_collision", "arm_env_score")


def _select(p: PoseSolution, idx: np.ndarray) -> PoseSolution:
    return PoseSolution(**{f: None if getattr(p, f) is None else getattr(p, f)[idx] for f in _FIELDS})


def _concat(parts: list[PoseSolution]) -> PoseSolution:
    def cat(name):
        values = [getattr(p, name) for p in parts]
        return None if any(v is None for v in values) else np.concatenate(values)

    return PoseSolution(**{f: cat(f) for f in _FIELDS})
