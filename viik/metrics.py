"""Scores of predictions against exact labels: ROC-AUC, and the free-set figures.

``roc_auc`` is the Mann-Whitney statistic: the probability that a random colliding
configuration scores higher than a random free one, ties counting one half (Hanley &
McNeil, 1982). 0.5 is a score that does not rank; 1.0 a perfect ranking.

Example:
    >>> roc_auc(np.array([0.1, 0.4, 0.35, 0.8]), np.array([False, False, True, True]))
    0.75
"""

from __future__ import annotations

import numpy as np
from scipy.stats import rankdata

__all__ = ["roc_auc", "free_set_figures"]


def roc_auc(scores: np.ndarray, positive: np.ndarray) -> float:
    """ROC-AUC of ``scores`` (higher = more likely positive) for boolean labels; NaN if one class is empty."""
    scores, positive = np.asarray(scores, float), np.asarray(positive, bool)
    n_pos, n_neg = int(positive.sum()), int((~positive).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    ranks = rankdata(scores)
    return float((ranks[positive].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def free_set_figures(predicted_free: np.ndarray, colliding: np.ndarray) -> dict[str, float]:
    """Collision share among all and among predicted-free, and the recall of the truly free.

    ``kept_free`` is the share of truly free configurations that the prediction keeps.
    """
    predicted_free, colliding = np.asarray(predicted_free, bool), np.asarray(colliding, bool)
    free = ~colliding
    return {
        "collision_all": float(colliding.mean()) if len(colliding) else float("nan"),
        "collision_predicted_free": float(colliding[predicted_free].mean()) if predicted_free.any() else float("nan"),
        "predicted_free_share": float(predicted_free.mean()) if len(colliding) else float("nan"),
        "kept_free": float(predicted_free[free].mean()) if free.any() else float("nan"),
    }
