"""The image field's predicted scores of configurations, for :class:`viik.inference.engine.Engine`.

Each configuration's predicted environment score is ``max_s r_s + margin - D(c_s)`` over its
link spheres (:mod:`viik.vision.env_score`): the whole robot's, the arm's (links 1-6) and, per
target, the TCP-rigid links' at the target; its probability is a logistic of the score. The
engine provides ``robot``, ``field_spec``, ``spheres``, ``field_truncation``, ``env_margin``,
``env_probability_scale`` and ``row_chunk``.
"""

from __future__ import annotations

import os
import time

import numpy as np

from viik.inference.image_code import ImageCode
from viik.inference.solutions import PoseSolution
from viik.robot.geometry import pose_errors
from viik.vision.env_score import FieldScorer, environment_scores

__all__ = ["PredictedScores"]


class PredictedScores:
    """Predicted environment scores of configurations from an image set's distance grid."""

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
        for i in range(0, len(q), self.row_chunk):
            frames = self.link_frames(q[i:i + self.row_chunk])
            pos[i:i + self.row_chunk], ang[i:i + self.row_chunk] = pose_errors(frames[:, n_links], T_rows[i:i + self.row_chunk])
            if scorer is not None:
                env[i:i + self.row_chunk], arm_env[i:i + self.row_chunk] = scorer.scores(frames[:, :n_links])
        part.env_score, part.arm_env_score = env, arm_env
        part.position_error_m, part.angular_error_rad = pos, ang
        part.env_probability = self._probability(env)
        timings["score"] += time.perf_counter() - t0

    def _probability(self, env: np.ndarray) -> np.ndarray:
        return 1 / (1 + np.exp(-np.clip(env / self.env_probability_scale, -50, 50)))
