"""The runtime: a model card, the engine, refinement and verification.

Shared by the web service (:mod:`viik.service`), evaluation (:mod:`viik.evaluation.evaluate`), the
benchmarks and the planner example; it imports neither the web layer nor torch, MuJoCo or
the training code.

Example:
    >>> from viik.inference import Engine, load_model_card
    >>> callable(Engine.solve)
    True
"""

from viik.ik.refine import RefineResult, refine_samples
from viik.inference.engine import (
    SOLUTION_ANGULAR_TOLERANCE_RAD,
    SOLUTION_POSITION_TOLERANCE_M,
    Engine,
    FeatureCache,
    ImageCode,
    PoseSolution,
)
from viik.inference.model_card import MODEL_CARD, ModelCard, ModelCardError, load_model_card, write_model_card
from viik.inference.solve_options import SolveOptions
from viik.inference.verify import Verification, checker_for, checker_lock, verify_configurations

__all__ = [
    "Engine",
    "SolveOptions",
    "FeatureCache",
    "ImageCode",
    "PoseSolution",
    "SOLUTION_POSITION_TOLERANCE_M",
    "SOLUTION_ANGULAR_TOLERANCE_RAD",
    "MODEL_CARD",
    "ModelCard",
    "ModelCardError",
    "load_model_card",
    "write_model_card",
    "Verification",
    "verify_configurations",
    "checker_for",
    "checker_lock",
    "RefineResult",
    "refine_samples",
]
