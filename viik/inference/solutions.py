"""What a solve returns per target: :class:`PoseSolution`, its tolerances and the row
operations the searches share."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["PoseSolution", "PROPOSALS", "SOLUTION_POSITION_TOLERANCE_M", "SOLUTION_ANGULAR_TOLERANCE_RAD"]


#: What counts as a solution of the target after refinement (the service's 1 mm / 0.5° claim).
SOLUTION_POSITION_TOLERANCE_M = 1e-3


SOLUTION_ANGULAR_TOLERANCE_RAD = float(np.radians(0.5))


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
    valid: np.ndarray | None = None            # (n,) on target, self-free and, where checked, env-free
    distance_to_seed: np.ndarray | None = None  # (n,) ||q - seed||_2 when a seed configuration was given
    proposal: np.ndarray | None = None         # (n,) map mode: PROPOSALS index (flow, uniform_q7, guided_q7)
    unobserved_fraction: np.ndarray | None = None  # (n,) share of the arm's spheres in space no two views see
    requested: int = 0
    target_env_score: float | None = None      # the hand and fingers at the target, predicted
    best_env_score: float | None = None        # collision_free_only by prediction: the best candidate's score
    drawn: int = 0                             # samples drawn over all rounds
    found: int = 0                             # valid configurations
    status: str = "partial"                    # "ok", "partial" or "unreachable"


#: The per-solution ``proposal`` values, by PoseSolution.proposal index.
PROPOSALS = ("flow", "uniform_q7", "guided_q7")


_FIELDS = ("configurations", "self_score", "env_score", "flow_env_score", "env_probability", "position_error_m",
           "angular_error_rad", "self_collision", "env_collision", "arm_env_score", "valid", "proposal")


def _order_by_seed(p: PoseSolution, seed: np.ndarray) -> PoseSolution:
    """``p`` reordered: valid first, then by ``||q - seed||_2`` (nearest first); distances kept."""
    distance = np.linalg.norm(p.configurations - seed, axis=1)
    order = np.lexsort((distance, ~p.valid))
    out = _select(p, order)
    for name in ("requested", "target_env_score", "best_env_score", "drawn", "found", "status"):
        setattr(out, name, getattr(p, name))
    out.distance_to_seed = distance[order]
    return out


def _select(p: PoseSolution, idx: np.ndarray) -> PoseSolution:
    return PoseSolution(**{f: None if getattr(p, f) is None else getattr(p, f)[idx] for f in _FIELDS})


def _concat(parts: list[PoseSolution]) -> PoseSolution:
    def cat(name):
        values = [getattr(p, name) for p in parts]
        return None if any(v is None for v in values) else np.concatenate(values)

    return PoseSolution(**{f: cat(f) for f in _FIELDS})


def _empty(dof: int) -> PoseSolution:
    z = np.zeros(0)
    return PoseSolution(np.zeros((0, dof)), z, z, flow_env_score=z, env_probability=z, position_error_m=z,
                        angular_error_rad=z, self_collision=np.zeros(0, bool), env_collision=None, arm_env_score=z,
                        valid=np.zeros(0, bool))
