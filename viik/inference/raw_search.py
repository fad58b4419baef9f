"""The search without ``collision_free_only``: n flow samples per target, every one returned.

One round: the samples of all targets together, refined where asked, scored by the image
field, and every one checked exactly (self-collision always, the environment with a scene
and ``verify``), the checks of a chunk running in the workers while the next is sampled.
"""

from __future__ import annotations

import time

import numpy as np

from viik.inference.search_run import SearchRun

__all__ = ["raw_search"]


def raw_search(run: SearchRun) -> None:
    """Fill ``run``'s targets with n samples each (fewer where the deadline cut a chunk)."""
    todo = run.todo()
    if not todo:
        return
    if run.stop_if_expired():
        return
    n = run.options.n
    part, owner, pendings = run.flow_rows(todo, [n - run.states[i].have for i in todo], check=True)
    t0 = time.perf_counter()
    checked = [p["checks"].result() for p in pendings]
    all_self = np.concatenate([c[0] for c in checked])
    all_env = np.concatenate([c[1] for c in checked]) if run.exact_env else None
    run.timings["verify" if run.exact_env else "score"] += time.perf_counter() - t0
    for j, i in enumerate(todo):
        rows, sub, on_target = run.target_rows(part, owner, j)
        sub.self_collision = all_self[rows]
        sub.env_collision = all_env[rows] if all_env is not None else None
        run.keep(run.states[i], sub, on_target, len(rows), len(rows))
