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
     one when refined), from the distance grid and the link spheres (:mod:`viik.vision.env_score`),
   - ``self_collision``: exact FCL self-collision, in every mode (it needs no map),
4. with a scene and ``verify``: FK pose errors and exact FCL environment collisions.

``collision_free_only`` keeps, without a scene, configurations predicted env-free and
exactly self-free; with a scene and ``verify``, exactly free ones: predictions then only
order the candidates (lowest score first), they never exclude a verifiably free one, and
only as many are checked as the shortfall needs.

Every returned configuration carries ``valid`` (on target within 1 mm / 0.5 deg, exactly
self-free, and env-free where checked); ``found`` counts the valid ones and ``status`` says
``ok``, ``partial`` or ``unreachable``. Samples of all target poses go through each stage
together (in chunks of at most :data:`ROW_CHUNK` rows).
"""

from __future__ import annotations

import os
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import onnxruntime as ort

from viik.ik.analytic_ik import Q7_SWEEP_STEP, reflect_into
from viik.ik.refine import refine_samples
from viik.inference.cell_posterior import CellPosterior
from viik.inference.check_pool import shared_pool
from viik.inference.image_code import _CODE_SERIALS, FeatureCache, ImageCode
from viik.inference.map_policy import MapModePolicy
from viik.inference.map_search import MapSearch, _collect, _Picked
from viik.inference.model_card import load_model_card
from viik.inference.prepared_scene import PreparedScene, SceneCache
from viik.inference.solutions import (
    SOLUTION_ANGULAR_TOLERANCE_RAD,
    SOLUTION_POSITION_TOLERANCE_M,
    PoseSolution,
    _concat,
    _empty,
    _order_by_seed,
    _select,
)
from viik.inference.uniform_draws import UniformBatch
from viik.robot.geometry import pose7, pose_errors, pose_matrix
from viik.robot.spheres import SphereModel
from viik.scenes import Scene
from viik.vision.env_score import FieldScorer, environment_scores
from viik.vision.grid import MIN_VIEWS_OBSERVED
from viik.vision.photometric import resample
from viik.vision.rig import CameraRig, RigError

__all__ = ["Engine", "PoseSolution", "FeatureCache", "ImageCode", "SOLUTION_POSITION_TOLERANCE_M",
           "SOLUTION_ANGULAR_TOLERANCE_RAD", "pose_matrix"]













class Engine(MapSearch):
    """A loaded model: ``encode`` images once, ``solve`` poses many times."""

    def __init__(self, model_dir: Path, threads: int = 2, cache_size: int = 64, max_rounds: int = 8,
                 check_processes: int = 1, cache_bytes: int = 256 * 1024 * 1024,
                 pin_check_workers: bool = False, providers: tuple[str, ...] = ("CPUExecutionProvider",),
                 policy: MapModePolicy | None = None) -> None:
        self.model_dir = Path(model_dir)
        #: Map mode's search policy (:mod:`viik.inference.map_policy`): every tuning constant.
        self.policy = policy or MapModePolicy()
        self.card = load_model_card(self.model_dir)
        self.model_id = self.card.model_id
        # The robot and its limits are the model's (the card's), never a module constant.
        self.robot = self.card.robot_description(self.model_dir)
        if self.card.flow_dim != self.robot.dof + 3:
            raise ValueError(f"{self.model_dir}: flow_dim {self.card.flow_dim} does not fit {self.robot.dof} joints")
        self.rig = self.card.camera_rig()
        #: The working resolution the field takes every view at (square).
        self.image_size = int((self.card.scene_field.architecture or {}).get("image_size", 128)) \
            if self.card.scene_field else self.rig.width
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
        if "CUDAExecutionProvider" in providers and hasattr(ort, "preload_dlls"):
            # onnxruntime-gpu with its [cuda,cudnn] extras (the GPU image): CUDA and cuDNN come
            # from the nvidia-* wheels, which onnxruntime finds only when asked to load them.
            ort.preload_dlls()
        missing = [p for p in providers if p not in ort.get_available_providers()]
        if missing or not providers:
            raise ValueError(f"onnxruntime execution providers {missing or list(providers)} are not available here; "
                             f"this onnxruntime has {ort.get_available_providers()}")
        self._encoder = ort.InferenceSession(str(self.model_dir / files["encoder"].path), options,
                                             providers=list(providers))
        self._takes_calibration = {i.name for i in self._encoder.get_inputs()} >= {"intrinsics", "T_camera_base"}
        self._sampler = ort.InferenceSession(str(self.model_dir / files["sampler"].path), options,
                                             providers=list(providers))
        #: The execution providers the sessions use, in order (GET /v1/model, /metrics).
        self.providers = self._sampler.get_providers()
        self.cache = FeatureCache(cache_size, cache_bytes)
        #: The scenes of recent requests, prepared, by key (``scene_key``).
        self.scenes = SceneCache()
        self._n_links = len(self.robot.link_names)
        self._env_spheres = self.spheres.subset(self.robot.env_links)
        # Exact checks of large batches run in worker processes (FCL holds the GIL).
        self.checks = shared_pool(check_processes, pin_check_workers)
        self.ready = False

    @property
    def has_sweep(self) -> bool:
        """Whether the robot's closed form is the Panda's, with its q7 sweep and cells."""
        return self.robot.closed_form_sampler == "viik.ik.analytic_ik:uniform_solutions"

    @property
    def has_scene_field(self) -> bool:
        return self.field_spec is not None

    def warm_up(self) -> None:
        """One encode and one full solve, so the first request pays no lazy initialisation."""
        from viik.inference.check_worker import warm_paths

        warm_paths()       # the kernels and every check path, in this process (the workers do their own)
        code = self.encode_images([np.zeros((3, v.height, v.width), np.uint8) for v in self.rig.views])
        T = self.robot.tcp_transform(self.robot.ready[None])[0]
        self.solve(code, [T], 16, refine=True, verify=True, scene=None, seed=0)
        self.checks.warm_up()
        self.ready = True

    # -- images --------------------------------------------------------------------------
    def has_feature(self, key: str) -> bool:
        return self.cached_code(key) is not None

    def cached_code(self, key: str) -> ImageCode | None:
        """The cached :class:`ImageCode` of the image set ``key``, or None."""
        return self.cache.get(key)

    def encode_images(self, images, rig: CameraRig | None = None) -> ImageCode:
        """Images of every view of ``rig`` (default: :attr:`rig`), in its order — a (V, 3, H, W)
        uint8 array or a list of (3, H_v, W_v) — -> :class:`ImageCode` (no cache).

        Each view is resampled to the field's working resolution with its intrinsics scaled to
        match (:meth:`viik.vision.rig.CameraView.resampled`), so the rig's views may differ in size."""
        rig = self.rig if rig is None else rig
        if not self._takes_calibration:   # a model of one fixed rig: its images as they are
            outputs = self._encoder.run(None, {"images": np.stack(list(images))[None]})
            return ImageCode(outputs[0], outputs[1][0] if len(outputs) > 1 else None)
        size = self.image_size
        views = [resample(np.ascontiguousarray(np.asarray(image).transpose(1, 2, 0)), size, size).transpose(2, 0, 1)
                 for image in images]
        K, T = rig.resampled(size, size).arrays()
        outputs = self._encoder.run(None, {"images": np.stack(views)[None], "intrinsics": K[None],
                                           "T_camera_base": T[None]})
        if len(outputs) < 3:
            return ImageCode(outputs[0], outputs[1][0] if len(outputs) > 1 else None)
        grid, observed = outputs[1][0], outputs[2][0] >= MIN_VIEWS_OBSERVED
        conservative = np.where(observed, grid, -self.field_truncation).astype(grid.dtype)
        return ImageCode(outputs[0], conservative, observed=observed, predicted_grid=grid)

    def encode(self, images, key: str, rig: CameraRig | None = None) -> tuple[ImageCode, bool]:
        """Images as :meth:`encode_images` takes them, or a callable returning them (decoded only on
        a cache miss), -> (:class:`ImageCode`, cache_hit). ``key`` names the image set and its
        rig in the cache (:func:`viik.inference.images.cache_key`)."""
        cached = self.cache.get(key)
        if cached is not None:
            return cached, True
        if callable(images):
            images = images()
        code = self.encode_images(images, rig)
        self.cache.put(key, code)
        return code, False

    @property
    def rig_envelope(self) -> dict | None:
        """The rigs the model was trained for (the card's ``scene_field.rig_envelope``), None for one rig."""
        return self.card.scene_field.rig_envelope if self.card.scene_field else None

    @property
    def max_views(self) -> int:
        return int(self.rig_envelope["views"][1]) if self.rig_envelope else len(self.rig.views)

    def accept_rig(self, data: dict) -> CameraRig:
        """A request's rig, checked (:meth:`viik.vision.rig.CameraRig.from_json`); raises
        :class:`viik.vision.rig.RigError`. A model trained on one rig only takes that rig."""
        rig = CameraRig.from_json(data, self.max_views)
        if self.rig_envelope is None and rig != self.rig:
            raise RigError("rig", f"model {self.model_id} was trained on one rig only and takes no other; leave rig "
                                  "out")
        return rig

    def use_default_rig(self, path: Path) -> None:
        """Take the rig file at ``path`` as the rig of requests that send none (``viik serve --rig``)."""
        import json

        try:
            data = json.loads(Path(path).read_text())
        except (OSError, ValueError) as exc:
            raise RigError("rig", f"{path}: not a readable JSON rig file ({exc})") from None
        self.rig = self.accept_rig(data)

    def trusting_unobserved(self, code: ImageCode) -> ImageCode:
        """``code`` with unobserved space scored as the field predicts it (``unobserved="free"``)."""
        if code.predicted_grid is None:
            return code
        return replace(code, grid=code.predicted_grid, serial=next(_CODE_SERIALS))

    def unobserved_fraction(self, code: ImageCode, q: np.ndarray) -> np.ndarray | None:
        """(N,) share of each configuration's link spheres (those scored against the environment)
        whose centre lies in space no two views see; None where the model has no visibility."""
        if code.observed is None or not len(q):
            return None if code.observed is None else np.zeros(0)
        frames = self.link_frames(q)[:, :self._n_links]
        centres = self.spheres.world_centres_from_transforms(frames, self.robot.env_links)[:, self._env_spheres]
        spec = self.field_spec
        shape = np.asarray(spec.shape)
        rel = (centres - np.asarray(spec.lo)) * (1.0 / spec.step) + 0.5      # nearest node: floor(rel)
        inside = ((rel >= 0) & (rel < shape)).all(-1)
        index = np.minimum(np.maximum(rel.astype(np.int32), 0), shape - 1)
        flat = (index[..., 0] * shape[1] + index[..., 1]) * shape[2] + index[..., 2]
        seen = code.observed.reshape(-1)[flat] & inside
        return 1.0 - seen.mean(axis=1)

    # -- sampling ------------------------------------------------------------------------
    def sample(self, code: ImageCode | np.ndarray, T: np.ndarray, n: int, rng: np.random.Generator,
               temperature: float | None = None):
        """n flow samples for one target transform (4, 4): (q (n, dof), flow self score, flow env score)."""
        code = code if isinstance(code, ImageCode) else ImageCode(np.asarray(code))
        return self._sample_rows(code, np.broadcast_to(np.asarray(T, float), (n, 4, 4)), rng, temperature)

    def link_frames(self, q: np.ndarray) -> np.ndarray:
        """(N, L + 1, 4, 4): the robot's links, then the TCP."""
        return self.robot.frames(q)

    def env_scores(self, code: ImageCode, q: np.ndarray, frames: np.ndarray | None = None,
                   margin: float | None = None, links: tuple[int, ...] | None = None) -> np.ndarray | None:
        """Predicted environment scores (N,) of configurations (N, dof) from the code's grid; None without a field."""
        if code.grid is None:
            return None
        frames = self.link_frames(q) if frames is None else frames
        return environment_scores(code.grid, self.field_spec, q, self.margin_of(code) if margin is None else margin,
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

    def reachable(self, T: np.ndarray) -> bool | None:
        """Whether the TCP can reach T at all: the closed form's dense sweep of the redundant joint
        (milliseconds); None for a robot without a closed-form reachability test."""
        test = self.robot.reachability()
        return None if test is None else bool(test(T))

    # -- batched stages --------------------------------------------------------------
    def _sample_rows(self, code: ImageCode, T_rows: np.ndarray, rng, temperature) -> tuple[np.ndarray, ...]:
        """Flow samples for per-row targets (B, 4, 4), in chunks of :data:`ROW_CHUNK` rows."""
        h = code.feature.astype(np.float32)
        scale = np.float32(self.temperature if temperature is None else temperature)
        poses = pose7(T_rows).astype(np.float32)
        out = []
        for i in range(0, len(T_rows), ROW_CHUNK):
            rows = poses[i:i + ROW_CHUNK]
            z = rng.standard_normal((len(rows), self.card.flow_dim), dtype=np.float32) * scale
            eps = rng.standard_normal((len(rows), self.latent_dim), dtype=np.float32)
            out.append(self._sampler.run(None, {"image_feature": h, "pose": rows, "z": z, "eps": eps}))
        q, s_self, s_env = (np.concatenate([o[k] for o in out]) for k in range(3))
        # A flow can map tail noise outside the joint box: mirror it back inside (clipping
        # would collapse all such samples onto the limit, one solution), and read a
        # non-finite score as "colliding".
        q = reflect_into(np.nan_to_num(q.astype(np.float64)), self.robot.lower, self.robot.upper)
        s_self = np.nan_to_num(s_self.astype(np.float64), nan=1.0, posinf=1.0, neginf=-1.0)
        s_env = np.nan_to_num(s_env.astype(np.float64), nan=1.0, posinf=1.0, neginf=-1.0)
        return q, s_self, s_env

    def _cheap_stage(self, code: ImageCode, T_rows: np.ndarray, refine_rows: np.ndarray, rng, temperature,
                     timings: dict, on_final=None) -> PoseSolution:
        """Everything but the exact collision checks, for all rows of all targets at once:
        sampling, refinement (of ``refine_rows``), pose errors and predicted scores.

        ``on_final(configurations)`` is called once the configurations are final, before the
        scores: the exact checks can start there and run in the workers meanwhile.
        """
        t0 = time.perf_counter()
        q, s_self, s_env = self._sample_rows(code, T_rows, rng, temperature)
        timings["sample"] += time.perf_counter() - t0
        part = PoseSolution(q, s_self, s_env, flow_env_score=s_env)
        if refine_rows.any():
            t0 = time.perf_counter()
            idx = np.flatnonzero(refine_rows)
            r = refine_samples(q[idx], T_rows[idx], robot=self.robot)
            part.configurations = q.copy()
            part.configurations[idx] = r.q
            timings["refine"] += time.perf_counter() - t0
        if on_final is not None:
            on_final(part.configurations)
        self._score(code, part, T_rows, s_env, timings)
        return part

    def margin_of(self, code: ImageCode) -> float:
        """The clearance (m) ``code``'s scores demand: its request's own, else the model card's."""
        return self.env_margin if code.env_margin is None else code.env_margin

    def scorer(self, code: ImageCode) -> FieldScorer | None:
        """The image set's field scorer (None for a model without a scene field)."""
        if code.grid is None:
            return None
        margin = self.margin_of(code)
        # The workers keep scorers by token: one per image code and margin.
        return FieldScorer(code.grid, self.field_spec, margin, self.spheres, self.field_truncation,
                           self.robot.env_links, self.robot.arm_links, token=f"{os.getpid()}:{code.serial}:{margin!r}")

    def _score(self, code: ImageCode, part: PoseSolution, T_rows: np.ndarray, fallback_env: np.ndarray,
               timings: dict) -> None:
        """Pose errors and predicted environment scores (whole robot and arm) of ``part``'s
        configurations against their targets; ``fallback_env`` where the model has no grid."""
        t0 = time.perf_counter()
        q = part.configurations
        n_links = self._n_links
        pos, ang = np.empty(len(q)), np.empty(len(q))
        env, arm_env = np.array(fallback_env, float), np.array(fallback_env, float)
        scorer = self.scorer(code)
        for i in range(0, len(q), ROW_CHUNK):
            frames = self.link_frames(q[i:i + ROW_CHUNK])
            pos[i:i + ROW_CHUNK], ang[i:i + ROW_CHUNK] = pose_errors(frames[:, n_links], T_rows[i:i + ROW_CHUNK])
            if scorer is not None:
                env[i:i + ROW_CHUNK], arm_env[i:i + ROW_CHUNK] = scorer.scores(frames[:, :n_links])
        part.env_score, part.arm_env_score = env, arm_env
        part.position_error_m, part.angular_error_rad = pos, ang
        part.env_probability = self._probability(env)
        timings["score"] += time.perf_counter() - t0

    def _probability(self, env: np.ndarray) -> np.ndarray:
        return 1 / (1 + np.exp(-np.clip(env / self.env_probability_scale, -50, 50)))














    def solve(self, code: ImageCode | np.ndarray, targets: list[np.ndarray], n: int, refine: bool, verify: bool,
              scene: Scene | None, seed: int | None, collision_free_only: bool = False,
              temperature: float | None = None, deadline: float | None = None,
              cancel: threading.Event | None = None, joint_limit_margin: float = 0.0,
              seed_configuration: np.ndarray | None = None, scores: bool = True,
              target_scores: bool = True, env_margin: float | None = None) -> tuple[list[PoseSolution], dict]:
        """Sample (and refine / score / verify) n solutions for each target transform.

        All targets of a call are sampled, refined and scored together. Each returned
        configuration gets ``valid``: within 1 mm / 0.5 deg of its target, exactly free of
        self-collision and, where checked (a scene and ``verify``), of the environment; a
        result's ``found`` counts the valid ones and its ``status`` is ``ok`` (n valid),
        ``partial`` or ``unreachable`` (the closed form's sweep finds no solution at all: no
        sampling is spent on it with ``collision_free_only``, no refinement without).

        With ``collision_free_only`` the engine samples in rounds until n free ones are found
        or ``max_rounds`` rounds are spent; each round draws 1.25 times the shortfall divided
        by the acceptance rate seen so far (at most 10000). Within a round the
        candidates are taken in the order of their predicted score and checked exactly in
        chunks only until the shortfall is met: the learned prior decides what is checked
        first, the exact checks what is kept.

        Map mode (``collision_free_only`` with ``refine``, ``verify``, a scene and a closed
        form): a second pool of candidates comes from the closed form alone, drawn uniformly
        over the target's feasible (q7, branch) set (the robot's ``uniform_solutions``, else
        uniform seeds projected), at about 1.5 us each to draw against about 45 us for a flow candidate
        (sampling, refinement, scores). Uniform candidates are drawn, checked and, the free
        ones, scored in the check workers (:meth:`CheckPool.submit_uniform`), a chunk at a
        time as the checks ask for them; one chunk starts before the flow samples, so the
        workers check while this process samples. A probe of ``policy.probe_size`` uniform candidates
        is checked first (:meth:`_probe`): at ``policy.probe_all_free`` or more free, the closed-form pool
        stays uniform and the flow is not run for that target (a prior has nothing to save);
        closed-form chunks are drawn generously and checked only until the need is met
        (:func:`viik.inference.uniform_draws.uniform_batch`). Otherwise the
        closed-form pool is guided (:meth:`_guided_cells`) and, after each chunk, its cells
        are re-weighted by what their exact checks found (:class:`CellPosterior`, the
        probe's checks included; chunks of at most ``cell_posterior.FIRST_CHUNK`` draws until
        that many were checked). The flow is tried only where that pool proves poor (under
        ``policy.flow_try_rate`` free), and then gets 90 % of a round's need while its checked
        candidates are the more often free per cost (Laplace-smoothed ``(free + 1) /
        (checked + 2)``), a tenth when they are not. Each chunk of exact checks is taken from
        the pool more often free so far (each pool once first), and a round ends when the
        better pool is used up, so the next draws more of it. A kept uniform candidate has no
        raw flow sample: its flow-flag fields hold -1, its exact label, and ``proposal`` says
        which pool it came from. A target none of whose draws was ever free stops (``partial``)
        once its whole solution set has been drawn ``policy.blocked_draws_per_rad`` densely; judged by the
        predictions instead (no scene or no verify), once ``policy.predicted_give_up_draws`` samples gave
        not one keepable goal.

        ``deadline`` (a ``time.monotonic()`` instant) and ``cancel`` (set when the client has
        gone) stop the search at the next batch boundary (a round, a chunk of checks, and in
        map mode a stage of a closed-form chunk's checks, each cut to what fits before the
        deadline: :func:`viik.inference.uniform_draws.uniform_batches`): what was found is
        returned, and the targets left short get ``status = "deadline"``. (Measured, one hard
        pose, 1000 and 5000 goals, env-5 and an unseen workcell: deadlines of 20 / 50 / 100 ms
        answered in 21-62 / 36-151 / 39-357 ms before the chunks' stages looked at the
        deadline, 22-32 / 50-76 / 39-112 ms after.)

        ``joint_limit_margin`` (radians) makes a configuration valid only when every joint is
        at least that far inside its limits (with ``collision_free_only`` the others are never
        kept). ``seed_configuration`` (the robot's current state, as MoveIt and cuRobo take it)
        orders each result: valid configurations first, each group by joint-space distance
        ``||q - seed||_2`` to it, nearest first; ``distance_to_seed`` holds that distance.

        ``scores=False`` (the caller returns no predicted environment scores): map mode's
        closed-form candidates are not scored (a third of their workers' time on nearly free
        sets: the scores are only reported, never used to pick them); their ``env_score``,
        ``arm_env_score`` and ``env_probability`` are then placeholders. Flow samples are
        scored as always (their scores order their checks). ``target_scores=False``: no
        result's ``target_env_score`` (the field's score of the hand at the target, 0.3-0.45 ms
        a target, only reported) is computed; it stays None.

        ``best_env_score`` (``collision_free_only`` judged by the predictions: no scene or no
        verify) is the lowest predicted score among every on-target candidate the search drew
        for the target, kept or not: the arm's where refined (the hand's is
        ``target_env_score``), the whole robot's otherwise, at the request's margin. On a short
        result a positive value says by how much ``env_margin`` would have to drop for that
        candidate to be called free (its exact self-collision then still decides). None in
        the other modes.

        ``env_margin`` (metres; None: the model card's calibrated margin) is the clearance the
        image field's predicted scores demand of every link sphere: each predicted score is
        ``max_s r_s + env_margin - D(c_s)``, so a lower margin shifts every score down one for
        one and, without a scene, ``collision_free_only`` keeps the solutions of a target in a
        tight space (a shelf) that the card's margin predicts all colliding, at a higher share
        of predicted-free collisions (the card's calibration sweep; README, "image-only goals in
        tight spaces"). With a scene the exact checks decide either way; the margin moves only
        the scores and the guidance.
        """
        if not isinstance(code, ImageCode):
            code = ImageCode(np.asarray(code))
        if env_margin is not None:
            if code.grid is None:
                raise ValueError("env_margin: this model has no scene field, so its environment scores (the flow's "
                                 "flag outputs) have no margin to set")
            code = replace(code, env_margin=float(env_margin))
        P = self.policy
        rng = np.random.default_rng(seed)
        timings = {"sample": 0.0, "refine": 0.0, "score": 0.0, "verify": 0.0}
        exact_env = verify and scene is not None
        if exact_env and collision_free_only:
            # Map mode: the exact checks decide and the predictions only guide them, so they read
            # the field's own guess where no two views see (treating it as obstacle would only
            # misguide the search).
            code = self.trusting_unobserved(code)
        # Hashed and dumped once for every check task of this call.
        scene = PreparedScene.of(scene)
        on_target_needed = refine or verify
        margin = float(joint_limit_margin)
        inner_lower, inner_upper = self.robot.lower + margin, self.robot.upper - margin

        def inside_margin(q: np.ndarray) -> np.ndarray:
            if margin <= 0:
                return np.ones(len(q), bool)
            return ((q >= inner_lower) & (q <= inner_upper)).all(axis=1)
        map_small = collision_free_only and refine and exact_env and self.has_sweep and n <= P.probe_size and \
            margin <= 0 and P.small_direct
        # Several targets with a small need each: probed all at once in the workers (policy.many_probes).
        map_many = collision_free_only and refine and exact_env and self.has_sweep and margin <= 0 and \
            P.small_direct and len(targets) >= P.many_probes and n <= P.many_probes_need and self.checks.processes > 1
        # A map-mode need the probe alone meets (or is likely to, several targets' small needs)
        # draws q7 directly (robot.uniform_solutions, which sweeps only where the draws find too
        # little): no sweep first. Its reachability is then what the probe finds (status below).
        map_direct = map_small or map_many
        reach = [None if map_direct else self.reachable(T) for T in targets]
        kept: list[list[PoseSolution]] = [[] for _ in targets]
        have, drawn, accepted = [0] * len(targets), [0] * len(targets), [0] * len(targets)
        best_score = [np.inf] * len(targets)    # collision_free_only by prediction: its lowest candidate score
        stop = [collision_free_only and r is False for r in reach]
        # Map mode: candidates from the flow (best predicted first) and from the closed form at
        # uniform q7 (cheap: no sampling, refinement or scores until kept); the exact checks
        # take each next chunk from the kind whose checked candidates were more often free.
        map_mode = collision_free_only and refine and exact_env and self.robot.closed_form() is not None
        arm_checked, arm_free = np.zeros((len(targets), 2)), np.zeros((len(targets), 2))
        probe_counts: dict[int, tuple[int, int]] = {}    # (free, checked) of each target's probe

        def probe_rate(i: int) -> float:
            free_u, checked_u = probe_counts.get(i, (1, 1))   # no probe yet: as if all free
            return free_u / max(checked_u, 1)
        guided: dict[int, tuple | None] = {}
        plain: dict[int, tuple | None] = {}
        # Per target: what the exact checks showed of each cell, re-weighting the closed-form
        # pool's next draws (viik.inference.cell_posterior).
        posterior: dict[int, CellPosterior] = {}
        predicted: dict[int, np.ndarray | None] = {}     # per target, the field's per-cell free chance

        def pool_cells(i: int) -> tuple | None:
            return posterior[i].cells() if i in posterior else (guided.get(i) or plain.get(i))

        def learn(i: int, batch: UniformBatch) -> None:
            if i in posterior and batch.cell_checked is not None:
                posterior[i].update(batch.cell_checked, batch.cell_free)

        # Per target: the solutions found free so far (closed-form draws and refined flow
        # samples). Two draws, or two flow samples projected onto a narrow band, can give the
        # same configuration (the band's grid point, where every jitter leaves the band): the
        # second is dropped, so that no goal is returned twice.
        found_free: dict[int, set[bytes]] = {}

        def fresh_rows(i: int, q: np.ndarray) -> np.ndarray | None:
            """Rows of q (k, dof) not found before for target i (now marked found); None: all of them."""
            seen = found_free.setdefault(i, set())
            q = np.ascontiguousarray(q)
            # Each row's bytes as one bytes object (a void view's tolist), the common case (no
            # repeat at all) decided by set operations.
            keys = q.view(np.dtype((np.void, q.dtype.itemsize * q.shape[1]))).ravel().tolist() if q.size else []
            fresh = set(keys)
            if len(fresh) == len(keys) and seen.isdisjoint(fresh):
                seen |= fresh
                return None
            rows = []
            for r, key in enumerate(keys):
                if key not in seen:
                    seen.add(key)
                    rows.append(r)
            return np.array(rows, int)

        def distinct(i: int, batch: UniformBatch) -> UniformBatch:
            rows = fresh_rows(i, batch.q)
            return batch if rows is None else batch.select(rows)
        # A flow candidate costs policy.flow_cost_ratio closed-form ones: the flow is the better
        # pool only when its candidates are that many times as often free.
        cost = np.array([P.flow_cost_ratio, 1.0])

        def expired() -> bool:
            return (deadline is not None and time.monotonic() >= deadline) or (cancel is not None and cancel.is_set())

        def chunk_size(i: int, k: int, need: int) -> int:
            """Candidates of pool k (0 flow, 1 closed form) the next chunk of target i checks for ``need``."""
            rate = arm_free[i][k] / arm_checked[i][k] if arm_checked[i][k] else P.unseen_rate
            if k == 1 and i in posterior:
                rate = posterior[i].expected_rate()   # what the re-weighted draws should give
            return max(P.min_chunk, int(P.need_slack * need / max(rate, P.chunk_rate_floor)))

        def uniform_draws(i: int, size: int, budget: int) -> int:
            """Closed-form draws of target i's next chunk of ``size`` checks, within ``budget``."""
            m = min(budget, P.uniform_chunk, int(P.chunk_draw_slack * size))
            if guided.get(i) is not None and i in posterior:
                m = posterior[i].chunk(m)   # small first chunks: the re-weighting starts sooner
            return m

        screens: dict = {}    # target -> its guided self screen, started with its probe
        to_guide: list[int] = []

        def guide(i: int, cells: tuple | None) -> None:
            guided[i] = cells
            if cells is not None:
                arm_checked[i][1] = arm_free[i][1] = 0
                if i in posterior:
                    posterior[i].set_prior(cells[3] / posterior[i].width)
        stopped_early = False
        for round_index in range(self.max_rounds if collision_free_only else 1):
            if collision_free_only and not exact_env:
                for i in range(len(targets)):
                    if accepted[i] == 0 and drawn[i] >= P.predicted_give_up_draws:
                        # Judged by the predictions: after this many samples none of them was
                        # predicted free (and self-free), so the flow's further rounds, drawn from
                        # the same distribution, would only repeat it (1000 goals inside a shelf:
                        # 71 250 draws and 1.5 s before, 21 250 and about 0.45 s now).
                        stop[i] = True
            todo = [i for i in range(len(targets)) if not stop[i] and have[i] < n]
            if not todo:
                break
            if expired():
                stopped_early = True
                break
            if map_mode:
                for i in self._probe(code, targets, [i for i in todo if not arm_checked[i].any()], n, scene, rng,
                                     timings, margin, arm_checked, arm_free, kept, have, drawn, accepted,
                                     probe_counts, plain, posterior, predicted, distinct, expired, screens,
                                     scores, map_direct, map_many, deadline):
                    stop[i] = True   # no solution inside the joint-limit margin
                    if map_direct:
                        reach[i] = False   # drawn directly: not even the sweep behind the draws found one
                for i in todo:
                    if round_index and accepted[i] == 0 and i in posterior and (posterior[i].checked >= (
                            P.blocked_draws_per_rad * Q7_SWEEP_STEP * posterior[i].width)).all():
                        # The whole solution set drawn this densely and not one draw free (flow or
                        # closed form): it is blocked, and more rounds would only repeat it (a box
                        # around the robot, 1000 goals asked: 110 344 draws and 2.0 s before).
                        stop[i] = True
                todo = [i for i in todo if have[i] < n and not stop[i]]
                if not todo:
                    break
                for i in todo:
                    if guided.get(i) is not None and arm_checked[i][1] >= P.flow_try_after:
                        free_u, checked_u = probe_counts[i]
                        if (arm_free[i][1] + 1) / (arm_checked[i][1] + 2) < \
                                P.guide_mislead_ratio * (free_u + 1) / (checked_u + 2):
                            guided[i] = None   # the predictions mislead here: back to uniform draws
                            if i in posterior:
                                posterior[i].set_prior((free_u + 1) / (checked_u + 2))
                    if i in guided or i not in probe_counts:
                        continue     # guided already, or its probe stopped by the deadline
                    if expired():
                        break
                    if probe_rate(i) < P.probe_all_free and map_many:
                        to_guide.append(i)    # below, all of them at once
                    elif probe_rate(i) < P.probe_all_free:
                        # Not all free: the closed-form pool is guided from now on, measured afresh.
                        guide(i, self._guided_cells(code, targets[i], timings, margin=margin,
                                                    field_free=predicted.get(i), started_screen=screens.pop(i, None)))
                    else:
                        guided[i] = None
                        _collect(screens.pop(i, None))   # unused: read, so that its worker takes the next task at once
                if to_guide:
                    for i, cells in zip(to_guide, self._guided_cells_many(code, [targets[i] for i in to_guide], timings,
                                                                          margin, [predicted.get(i) for i in to_guide])):
                        guide(i, cells)
                    to_guide.clear()
            sizes, uniform_sizes = [], []
            for i in todo:
                shortfall = n - have[i]
                rate = accepted[i] / drawn[i] if drawn[i] else 1.0
                # Exact checks are lazy (only as many as the shortfall needs), so a surplus of
                # candidates costs only the cheap stages: a quarter more than the expected need.
                size = shortfall if not collision_free_only else \
                    int(min(P.round_max, max(shortfall + P.round_extra,
                                             P.round_slack * shortfall / max(rate, P.round_rate_floor))))
                if map_mode:
                    # Flow candidates cost ~45 us each here, closed-form ones ~1.5 us to draw in the workers: the
                    # flow, once tried, gets most of the need while its checked candidates are the more
                    # often free per cost (Laplace-smoothed rates), only a tenth to explore once they
                    # are not, and none where the probe found the solution set (nearly) all free.
                    # Closed-form candidates are drawn as the checks ask, so their budget is the whole need.
                    rates = (arm_free[i] + 1) / (arm_checked[i] + 2)
                    seen = np.where(arm_checked[i] > 0, arm_free[i] / np.maximum(arm_checked[i], 1),
                                    [1.0, probe_rate(i)])
                    if arm_checked[i][0] == 0:
                        # The flow is tried only once the closed-form pool (guided where the probe found
                        # collisions) has shown itself poor: below policy.flow_try_rate free.
                        poor = arm_checked[i][1] > 0 and seen[1] < P.flow_try_rate
                        size = int(P.flow_first_share * P.round_slack * shortfall) if poor and \
                            probe_rate(i) < P.probe_all_free else 0
                    elif rates[0] >= cost[0] * rates[1]:
                        size = int(min(P.round_max, P.round_slack * shortfall * P.flow_share /
                                       max(seen[0], P.chunk_rate_floor)))
                    else:
                        size = max(P.flow_explore_min, int(P.flow_explore_share * shortfall))
                    # Twice the expected need, and at least 256: chunks are sized to the need, so the
                    # slack costs nothing where the rate holds, and a small shortfall at a low rate
                    # (a few goals at 5 % free) is not left to the luck of one chunk per round.
                    uniform_sizes.append(int(min(P.round_max, P.closed_form_base +
                                                 P.closed_form_slack * shortfall / max(seen[1], P.round_rate_floor))))
                sizes.append(size)
            prefetch: dict = {}
            if map_mode:
                # While this process samples the flow, the workers would idle: start a uniform
                # chunk for each target the flow runs for (its free ones are kept like any other),
                # about as long for the workers as the flow's candidates take here (~40 us each),
                # so that it fills idle time rather than taking a core from the flow.
                for j, i in enumerate(todo):
                    rate_u = arm_free[i][1] / max(arm_checked[i][1], 1)
                    m = int(min(uniform_sizes[j], ROW_CHUNK, sizes[j],
                                P.prefetch_share * P.need_slack * (n - have[i]) / max(rate_u, P.chunk_rate_floor)))
                    rates = (arm_free[i] + 1) / (arm_checked[i] + 2) / cost
                    # Not where the flow has already shown itself the better pool: the chunk would be wasted.
                    if sizes[j] > 0 and m >= P.min_prefetch and (arm_checked[i][0] == 0 or rates[1] >= rates[0]):
                        prefetch[i] = (self._uniform(code, targets[i], m, scene, rng, margin, timings,
                                                    pool_cells(i), scored=scores, deadline=deadline), m)
                        uniform_sizes[j] -= m
            if map_many:
                # Several targets with small needs: each one's first closed-form chunk of the round
                # (sized as the chunks below are), all in one task per worker, where the targets
                # would each wait for their own chunk in turn.
                jobs = []
                for j, i in enumerate(todo):
                    if sizes[j] > 0 or i in prefetch:
                        continue
                    need = n - have[i]
                    m = uniform_draws(i, chunk_size(i, 1, need), uniform_sizes[j])
                    if m > 0:
                        jobs.append((j, i, m, need))
                if len(jobs) >= P.many_probes:
                    t0 = time.perf_counter()
                    batched = self.checks.submit_uniform_many(
                        [(targets[i], m, int(rng.integers(2**62)), pool_cells(i), need) for _, i, m, need in jobs],
                        scene, self.robot, margin, self.scorer(code) if scores else None, deadline)
                    timings["verify"] += time.perf_counter() - t0
                    for index, (j, i, m, _) in enumerate(jobs):
                        prefetch[i] = (_Picked(batched, index), m)
                        uniform_sizes[j] -= m
            owner = np.repeat(np.arange(len(todo)), sizes)
            T_rows = np.stack([targets[i] for i in todo])[owner]
            refine_rows = np.array([refine and reach[i] is not False for i in todo])[owner]
            # The round in chunks of ROW_CHUNK rows, the deadline checked between them: no batch
            # is larger than one chunk. Without collision_free_only every row is checked, so the
            # exact checks of a chunk start as soon as its rows are final and run in the workers
            # while this process scores.
            parts, pendings = [], []
            for c0 in range(0, len(owner), ROW_CHUNK):
                if c0 and expired():
                    stopped_early = True
                    break
                rows_c = slice(c0, c0 + ROW_CHUNK)
                pending: dict = {}

                def start(q, pending=pending):
                    pending["checks"] = self.checks.submit(q, scene, exact_env, self.robot)

                parts.append(self._cheap_stage(
                    code, T_rows[rows_c], refine_rows[rows_c], rng, temperature, timings,
                    on_final=None if collision_free_only else start))
                pendings.append(pending)
            if not parts:
                part = _empty(self.robot.dof)   # map mode, every target's flow share 0 this round
            else:
                part = parts[0] if len(parts) == 1 else _concat(parts)
            owner = owner[:len(part.configurations)]
            if not collision_free_only:
                t0 = time.perf_counter()
                checked = [p["checks"].result() for p in pendings]
                all_self = np.concatenate([c[0] for c in checked])
                all_env = np.concatenate([c[1] for c in checked]) if exact_env else None
                timings["verify" if exact_env else "score"] += time.perf_counter() - t0
            for j, i in enumerate(todo):
                rows = np.flatnonzero(owner == j)
                sub = _select(part, rows)
                shortfall = n - have[i]
                on_target = (sub.position_error_m <= SOLUTION_POSITION_TOLERANCE_M) & \
                    (sub.angular_error_rad <= SOLUTION_ANGULAR_TOLERANCE_RAD)
                any_on_target = bool(on_target.any())
                if not collision_free_only:
                    sub.self_collision = all_self[rows]
                    sub.env_collision = all_env[rows] if all_env is not None else None
                    take = rows
                else:
                    # Candidates that can be kept, best predicted first; exact checks in chunks.
                    if exact_env:
                        possible, score = np.ones(len(rows), bool), sub.env_score
                    elif refine and sub.arm_env_score is not None and code.grid is not None:
                        # Refined solutions share the hand's pose (the target's): the hand is judged
                        # once per target (target_env_score), the arm per solution.
                        possible, score = sub.arm_env_score < 0, sub.arm_env_score
                    else:
                        possible, score = sub.env_score < 0, sub.env_score
                    eligible = inside_margin(sub.configurations)
                    if on_target_needed:
                        eligible &= on_target
                    possible &= eligible
                    if not exact_env and eligible.any():
                        best_score[i] = min(best_score[i], float(score[eligible].min()))
                    order = np.flatnonzero(possible)[np.argsort(score[possible], kind="stable")]
                    # Two pools in map mode: the flow's candidates (indices into sub, best predicted
                    # first) and uniform ones, drawn, checked and scored in the workers as asked for.
                    budget = uniform_sizes[j] if map_mode else 0
                    flow_free: list[int] = []
                    uniform_kept: list[UniformBatch] = []
                    used, checked, n_uniform, uniform_drawn = 0, 0, 0, 0
                    batch = self._wait(prefetch.pop(i)[0], timings) if i in prefetch else None
                    if batch is not None:    # None: a batched chunk the deadline left unstarted
                        learn(i, batch)
                        arm_free[i][1] += len(batch.q)
                        batch = distinct(i, batch)
                        uniform_kept.append(batch)
                        uniform_drawn += batch.drawn
                        n_uniform += len(batch.q)
                        checked += batch.checked
                        arm_checked[i][1] += batch.checked

                    while len(flow_free) + n_uniform < shortfall:
                        left = ([0] if used < len(order) else []) + ([1] if budget > 0 else [])
                        if not left:
                            break
                        if expired():   # also before a target's first chunk: no target starts late
                            stopped_early = True
                            break
                        # The next chunk's pool: each once, then the one more often free so far (per cost).
                        rates = (arm_free[i] + 1) / (arm_checked[i] + 2) / cost
                        unseen = [k for k in left if arm_checked[i][k] == 0]
                        k = unseen[0] if unseen else max(left, key=lambda a: rates[a])
                        if map_mode and not unseen and rates[k] < P.round_end_ratio * rates[arm_checked[i] > 0].max() and \
                                round_index < self.max_rounds - 1:
                            # The better pool is used up: end the round, the next one draws more of it.
                            # (Only a pool already drawn from counts: an untried flow's prior rate is
                            # no reason to end a round that will not try it.)
                            break
                        if map_mode and k == 1 and arm_checked[i][0] == 0 and arm_checked[i][1] >= P.flow_try_after \
                                and arm_free[i][1] < P.flow_try_rate * arm_checked[i][1] and \
                                round_index < self.max_rounds - 1:
                            # The closed form's pool is poor here and the flow untried: the next round tries it.
                            break
                        # Best predicted first: most of the first chunk is free, so ask for little more
                        # than the shortfall; later chunks grow with what the first ones showed.
                        need = shortfall - len(flow_free) - n_uniform
                        size = chunk_size(i, k, need)
                        if k == 0:
                            chunk = order[used:used + min(ROW_CHUNK, size)]   # a bounded batch
                            used += len(chunk)
                            pending = self.checks.submit_free(sub.configurations[chunk], scene, exact_env, self.robot)
                            free = self._wait(pending, timings)
                            kept_free = chunk[free]
                            new = fresh_rows(i, sub.configurations[kept_free])
                            flow_free += list(kept_free if new is None else kept_free[new])
                            n_checked, n_free = len(chunk), int(free.sum())
                        else:
                            # Closed-form draws: bounded by policy.uniform_chunk, not ROW_CHUNK (no flow rows),
                            # so a pool measured poor needs fewer round trips (measured: 5 % less time
                            # summed over the 15 hard targets than at 2048, an A/B in one process).
                            # Drawn generously (policy.chunk_draw_slack) and checked only until the need is
                            # met (staged checks in the workers): a rate a little lower than the one
                            # measured so far costs no further round trip.
                            m = uniform_draws(i, size, budget)
                            batch = self._wait(self._uniform(code, targets[i], m, scene, rng, margin, timings,
                                                             pool_cells(i), want=need, scored=scores,
                                                             deadline=deadline), timings)
                            budget -= max(batch.drawn, 1)
                            learn(i, batch)
                            n_checked, n_free = batch.checked, len(batch.q)
                            batch = distinct(i, batch)
                            uniform_kept.append(batch)
                            uniform_drawn += batch.drawn      # what the need took of the m asked for
                            n_uniform += len(batch.q)
                        checked += n_checked
                        arm_checked[i][k] += n_checked
                        arm_free[i][k] += n_free
                    # The round's keepable count, estimated from the share of the checked that were free.
                    total = len(order) + uniform_drawn
                    found_now = len(flow_free) + n_uniform
                    accepted[i] += int(round(total * found_now / checked)) if checked else 0
                    take_flow = np.array(flow_free[:shortfall], int)
                    sub = _select(sub, take_flow)
                    on_target = on_target[take_flow]
                    sub.self_collision = np.zeros(len(take_flow), bool)
                    sub.env_collision = np.zeros(len(take_flow), bool) if exact_env else None
                    if map_mode:
                        sub.proposal = np.zeros(len(take_flow), np.int8)
                        extra = min(n_uniform, shortfall - len(take_flow))
                        if extra > 0:
                            kind = 2 if guided.get(i) is not None else 1
                            kept_uniform = _select(self._uniform_part(UniformBatch.concat(uniform_kept), kind),
                                                   np.arange(extra))
                            sub = _concat([sub, kept_uniform])
                            on_target = np.concatenate([on_target, kept_uniform.valid])
                        drawn[i] += uniform_drawn
                    take = np.arange(len(sub.configurations))
                    if on_target_needed and len(rows) and not any_on_target:
                        stop[i] = True   # refinement reached the target nowhere: more rounds cannot help
                drawn[i] += len(rows)
                sub.valid = on_target & ~sub.self_collision & inside_margin(sub.configurations)
                if sub.env_collision is not None:
                    sub.valid &= ~sub.env_collision
                kept[i].append(sub)
                have[i] += len(take) if collision_free_only else len(rows)
        for screen in screens.values():    # started but not used (a deadline): read, as above
            _collect(screen)
        out = []
        for i, T in enumerate(targets):
            result = _concat(kept[i]) if kept[i] else _empty(self.robot.dof)
            result.requested, result.drawn = n, drawn[i]
            result.found = int(result.valid.sum())
            # A small map-mode need's reachability is what its probe found (above): one that a
            # deadline stopped before its probe is not thereby unreachable.
            if reach[i] is False or (reach[i] is None and not map_direct and refine and result.found == 0 and
                                     not (result.position_error_m <= SOLUTION_POSITION_TOLERANCE_M).any()):
                result.status = "unreachable"
            elif result.found >= n:
                result.status = "ok"
            else:
                result.status = "deadline" if stopped_early and not stop[i] else "partial"
            if code.grid is not None and target_scores:
                result.target_env_score = self.target_score(code, T)
            if np.isfinite(best_score[i]):     # set only where collision_free_only judged by the predictions
                result.best_env_score = best_score[i]
            if not (refine or verify):
                result.position_error_m = result.angular_error_rad = None   # raw mode reports no errors
            if seed_configuration is not None:
                result = _order_by_seed(result, np.asarray(seed_configuration, float))
            out.append(result)
        return out, {k: v * 1000 for k, v in timings.items()}











#: Rows per batch (ONNX run, refinement, scoring): bounds memory for requests of many poses x
#: solutions, and how far past its deadline a request can run (about 0.1 s of work per batch).
ROW_CHUNK = 2048









