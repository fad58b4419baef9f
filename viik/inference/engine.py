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
together (in chunks of at most :data:`ROW_CHUNK` rows, ``Engine.row_chunk``).
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import onnxruntime as ort

from viik.ik.closed_form import reflect_into
from viik.ik.refine import refine_samples
from viik.inference.check_pool import shared_pool
from viik.inference.closed_form_pool import ClosedFormPool
from viik.inference.image_code import _CODE_SERIALS, FeatureCache, ImageCode
from viik.inference.image_only_search import FlowRounds
from viik.inference.map_policy import MapModePolicy
from viik.inference.map_search import MapModeSearch
from viik.inference.model_card import load_model_card
from viik.inference.predicted_scores import PredictedScores
from viik.inference.prepared_scene import PreparedScene, SceneCache
from viik.inference.raw_search import raw_search
from viik.inference.search_run import SearchRun
from viik.inference.solutions import (
    SOLUTION_ANGULAR_TOLERANCE_RAD,
    SOLUTION_POSITION_TOLERANCE_M,
    PoseSolution,
)
from viik.inference.solve_options import SolveOptions
from viik.robot.geometry import pose7, pose_matrix
from viik.robot.spheres import SphereModel
from viik.vision.grid import MIN_VIEWS_OBSERVED
from viik.vision.photometric import resample
from viik.vision.rig import CameraRig, RigError

__all__ = ["Engine", "SolveOptions", "ROW_CHUNK", "PoseSolution", "FeatureCache", "ImageCode", "SOLUTION_POSITION_TOLERANCE_M",
           "SOLUTION_ANGULAR_TOLERANCE_RAD", "pose_matrix"]

#: Rows per batch (ONNX run, refinement, scoring; ``Engine.row_chunk``): bounds memory for
#: requests of many poses x solutions, and how far past its deadline a request can run (about
#: 0.1 s of work per batch).
ROW_CHUNK = 2048


class Engine(ClosedFormPool, PredictedScores):
    """A loaded model: ``encode`` images once, ``solve`` poses many times."""

    def __init__(self, model_dir: Path, threads: int = 2, cache_size: int = 64, max_rounds: int = 8,
                 check_processes: int = 1, cache_bytes: int = 256 * 1024 * 1024,
                 pin_check_workers: bool = False, providers: tuple[str, ...] = ("CPUExecutionProvider",),
                 policy: MapModePolicy | None = None, row_chunk: int = ROW_CHUNK) -> None:
        self.model_dir = Path(model_dir)
        #: Rows per batch of the flow's stages (:data:`ROW_CHUNK`).
        self.row_chunk = int(row_chunk)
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
        self.solve(code, [T], SolveOptions(n=16, refine=True, verify=True, seed=0))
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

    # -- sampling ------------------------------------------------------------------------
    def sample(self, code: ImageCode | np.ndarray, T: np.ndarray, n: int, rng: np.random.Generator,
               temperature: float | None = None):
        """n flow samples for one target transform (4, 4): (q (n, dof), flow self score, flow env score)."""
        code = code if isinstance(code, ImageCode) else ImageCode(np.asarray(code))
        return self._sample_rows(code, np.broadcast_to(np.asarray(T, float), (n, 4, 4)), rng, temperature)

    def reachable(self, T: np.ndarray) -> bool | None:
        """Whether the TCP can reach T at all: the closed form's dense sweep of the redundant joint
        (milliseconds); None for a robot without a closed-form reachability test."""
        test = self.robot.reachability()
        return None if test is None else bool(test(T))

    # -- batched stages --------------------------------------------------------------
    def _sample_rows(self, code: ImageCode, T_rows: np.ndarray, rng, temperature) -> tuple[np.ndarray, ...]:
        """Flow samples for per-row targets (B, 4, 4), in chunks of ``row_chunk`` rows."""
        h = code.feature.astype(np.float32)
        scale = np.float32(self.temperature if temperature is None else temperature)
        poses = pose7(T_rows).astype(np.float32)
        out = []
        for i in range(0, len(T_rows), self.row_chunk):
            rows = poses[i:i + self.row_chunk]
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


    def solve(self, code: ImageCode | np.ndarray, targets: list[np.ndarray],
              options: SolveOptions) -> tuple[list[PoseSolution], dict]:
        """Sample (and refine / score / verify) ``options.n`` solutions for each target transform;
        returns the results and the stages' timings (ms).

        All targets of a call are sampled, refined and scored together. Each returned
        configuration gets ``valid``: within 1 mm / 0.5 deg of its target, exactly free of
        self-collision and, where checked (a scene and ``verify``), of the environment, and
        every joint ``joint_limit_margin`` inside its limits; a result's ``found`` counts the
        valid ones and its ``status`` is ``ok`` (n valid), ``partial``, ``deadline`` (stopped
        by the deadline or a cancel, at the next batch boundary) or ``unreachable`` (the closed
        form's sweep finds no solution at all: no sampling is spent on it with
        ``collision_free_only``, no refinement without).

        The search follows from the options:

        - without ``collision_free_only``, :func:`viik.inference.raw_search.raw_search`: n flow
          samples, every one returned and checked;
        - map mode (``collision_free_only`` with ``refine``, ``verify``, a scene and a closed
          form), :class:`viik.inference.map_search.MapModeSearch`: the exact checks decide and
          the predictions only guide them, over the flow's and the closed form's candidates;
        - else :class:`viik.inference.image_only_search.FlowRounds`: rounds of flow samples,
          kept by the image field's predictions (no scene or no verify) or exact checks.

        ``seed_configuration`` orders each result: valid configurations first, each group by
        joint-space distance ``||q - seed||_2`` to it, nearest first (``distance_to_seed``).
        ``scores=False``: map mode's closed-form candidates are not scored (their scores are
        placeholders; they are only reported, never used to pick them). ``target_scores=False``:
        no result's ``target_env_score`` is computed. ``best_env_score`` (``collision_free_only``
        judged by the predictions) is the lowest predicted score of any on-target candidate
        drawn, kept or not: on a short result, by how much ``env_margin`` would have to drop for
        it to be called free. ``env_margin`` (metres; None: the model card's) is the clearance
        each predicted score ``max_s r_s + env_margin - D(c_s)`` demands of every link sphere.
        """
        o = options
        if not isinstance(code, ImageCode):
            code = ImageCode(np.asarray(code))
        if o.env_margin is not None:
            if code.grid is None:
                raise ValueError("env_margin: this model has no scene field, so its environment scores (the flow's "
                                 "flag outputs) have no margin to set")
            code = replace(code, env_margin=float(o.env_margin))
        P = self.policy
        map_mode = o.collision_free_only and o.refine and o.exact_env and self.robot.closed_form() is not None
        if map_mode:
            # The exact checks decide and the predictions only guide them, so they read the
            # field's own guess where no two views see (treating it as obstacle would only
            # misguide the search).
            code = self.trusting_unobserved(code)
        plain_margin = o.joint_limit_margin <= 0 and P.small_direct and self.has_sweep
        # A map-mode need the probe alone meets (or is likely to: several targets' small needs,
        # probed all at once in the workers) draws q7 directly (robot.uniform_solutions, which
        # sweeps only where the draws find too little): no sweep first. Its reachability is then
        # what the probe finds.
        small = o.n <= P.probe_size
        many = len(targets) >= P.many_probes and o.n <= P.many_probes_need and self.checks.processes > 1
        direct = map_mode and plain_margin and (small or many)
        reach = [None if direct else self.reachable(T) for T in targets]
        run = SearchRun(self, code, targets, o, PreparedScene.of(o.scene), reach)
        if o.collision_free_only:
            for s in run.states:
                s.stop = s.reach is False     # no sampling spent on an unreachable target
        if not o.collision_free_only:
            raw_search(run)
        elif map_mode:
            MapModeSearch(run, direct=direct, many=map_mode and plain_margin and many).search()
        else:
            FlowRounds(run).search()
        return run.results(direct), {k: v * 1000 for k, v in run.timings.items()}
