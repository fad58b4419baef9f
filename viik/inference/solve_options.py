"""What one :meth:`viik.inference.engine.Engine.solve` call asks for, as one value.

The route, the CLI, evaluation and the benchmarks build a :class:`SolveOptions` and hand it
to the engine, which picks the search it implies (raw, image-only or map mode).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np

from viik.scenes import Scene

__all__ = ["SolveOptions"]


@dataclass(frozen=True, kw_only=True)
class SolveOptions:
    """One solve request, per target pose.

    >>> SolveOptions(n=100, refine=True).collision_free_only
    False
    >>> SolveOptions(n=10, refine=True, verify=True, scene=Scene(obstacles=[]), collision_free_only=True).exact_env
    True
    """

    #: Configurations asked for per target.
    n: int
    #: Project each sample onto the target (closed form, LM fallback).
    refine: bool = False
    #: FK pose errors and, with ``scene``, exact FCL environment checks.
    verify: bool = False
    #: The workcell's obstacles (a map); None: the images alone judge the environment.
    scene: Scene | None = None
    #: The random stream's seed (same seed, same answer); None: fresh entropy.
    seed: int | None = None
    #: Keep only configurations free of collision (exactly where checked, else as predicted).
    collision_free_only: bool = False
    #: The flow's latent scale; None: the model card's.
    temperature: float | None = None
    #: A ``time.monotonic()`` instant after which no new batch starts.
    deadline: float | None = None
    #: Set when the client has gone: stop at the next batch boundary.
    cancel: threading.Event | None = None
    #: Radians every joint must stay inside its limits for a configuration to be valid.
    joint_limit_margin: float = 0.0
    #: The robot's current state: results are ordered by joint-space distance to it.
    seed_configuration: np.ndarray | None = None
    #: Whether the caller returns predicted environment scores (map mode skips them if not).
    scores: bool = True
    #: Whether the field's score of the hand at each target is computed.
    target_scores: bool = True
    #: Clearance (m) the predicted scores demand; None: the model card's calibrated margin.
    env_margin: float | None = None

    @property
    def exact_env(self) -> bool:
        """Whether the environment is checked exactly (a scene and ``verify``)."""
        return self.verify and self.scene is not None

    @property
    def on_target_needed(self) -> bool:
        """Whether a configuration must reach its target to be kept (refined or verified)."""
        return self.refine or self.verify
