"""Map mode's first look at each new target: the probe (docs/map-mode.md).

``policy.probe_size`` closed-form candidates, checked exactly and the free ones scored (fewer
where a small need is met first); their free rate says whether the flow is worth running
and whether the closed-form pool is guided, the free ones are kept, and its per-cell results
start the target's :class:`viik.inference.cell_posterior.CellPosterior`.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

import numpy as np

from viik.inference.cell_posterior import CellPosterior
from viik.inference.solutions import _select
from viik.inference.target_state import CLOSED_FORM
from viik.inference.uniform_draws import UniformBatch

if TYPE_CHECKING:
    from viik.inference.map_search import MapModeSearch

__all__ = ["probe_targets"]


def probe_targets(search: MapModeSearch, probe: list[int]) -> list[int]:
    """Probe the targets ``probe`` (indices into the run's states); returns those whose sweep
    has no feasible point inside the joint-limit margin: nothing can be found for them.

    The deadline stops before the next target's probe.

    With ``search.direct`` a target whose need is at most ``policy.probe_size`` (and no
    joint-limit margin) draws its probe's q7 directly (``robot.uniform_solutions``, no cells, no
    sweep unless the draws find too little): K = 10 in-process, 6 targets a scene, alternated,
    summed: random 21 -> 14, 29 -> 19, 23 -> 15 ms; hard 54 -> 50, 50 -> 33, 43 -> 34 ms; K = 64
    random 38 -> 28, 57 -> 48, 29 -> 22 ms. Nothing found at all means unreachable. With
    ``search.many`` (several targets needing at most ``policy.many_probes_need`` goals each)
    every target is probed for its whole need, drawn directly, all in one task per worker.
    """
    run, engine, P = search.run, search.engine, search.policy
    n, margin, states = run.options.n, run.margin, run.states
    direct = set()
    for i in probe:
        s = states[i]
        if search.direct and n - s.have <= (P.many_probes_need if search.many else P.probe_size) and margin <= 0:
            direct.add(i)        # drawn directly: no cells (a later round sweeps if it needs them)
            continue
        # Drawn from the sweep's cells (the reachability test's sweep, already made here), so
        # that no worker repeats the sweep.
        s.plain = engine._uniform_cells(s.T, margin)
    empty = [i for i in probe if engine.has_sweep and i not in direct and states[i].plain is None]
    probe = [i for i in probe if i not in empty]
    # Several targets with a small need each: every probe is sized first, then all go to the
    # workers in one task each (:meth:`CheckPool.submit_uniform_many`): one round trip, both
    # cores checking, where each probe would run here in turn (see policy.many_probes).
    jobs: list[tuple] = []
    for i in probe:
        if run.expired():
            break
        s = states[i]
        # policy.probe_size draws run in this process (measured: on hard targets those 64 checks here
        # cost less than a round trip to the workers), ending early where a small need is met.
        need, size = n - s.have, P.probe_size
        if search.many:
            # With many probes in the workers' tasks, a probe of the whole need costs no round
            # trip of its own, and a set all but free is then done in one. Checked only until
            # the need is met, so the slack costs nothing where the set is free.
            size = max(P.probe_size, int(min(P.round_max, P.chunk_draw_slack * P.need_slack * need +
                                             P.round_extra)))
        if search.many:
            jobs.append((i, (s.T, size, int(run.rng.integers(2**62)), s.plain, need)))
            continue
        batch = engine._wait(search.uniform(s, size, s.plain, want=need), run.timings)
        if batch.drawn == 0:
            continue    # the deadline came before its probe started: not probed (nor unreachable)
        _probed(search, i, batch, i in direct, empty)
    if jobs:
        t0 = time.perf_counter()
        pending = engine.checks.submit_uniform_many([job for _, job in jobs], run.scene, engine.robot, margin,
                                                    search.scorer, run.options.deadline)
        run.timings["verify"] += time.perf_counter() - t0
        for (i, _), batch in zip(jobs, engine._wait(pending, run.timings)):
            if batch is not None:       # None: the deadline came before its probe (not probed)
                _probed(search, i, batch, i in direct, empty)
    return empty


def _probed(search: MapModeSearch, i: int, batch: UniformBatch, direct: bool, empty: list[int]) -> None:
    """What target ``i``'s probe (``batch``) found, taken into its state."""
    s = search.run.states[i]
    P, n = search.policy, search.run.options.n
    if direct:
        s.plain = None   # later rounds take the sweep's cells
        if batch.checked == 0:
            empty.append(i)  # not even the sweep behind the direct draws found a solution
            return
    s.checked[CLOSED_FORM] += batch.checked
    s.free[CLOSED_FORM] += len(batch.q)
    s.probe = (len(batch.q), batch.checked)
    if P.adaptive_cells and batch.cell_checked is not None and len(batch.q) < P.probe_all_free * batch.checked:
        # Not where the set is (nearly) all free: nothing to learn, and small chunks would cost round trips.
        s.posterior = CellPosterior(*s.plain[:3], prior=(len(batch.q) + 1) / (batch.checked + 2), policy=P)
        s.posterior.update(batch.cell_checked, batch.cell_free)
    s.drawn += batch.checked
    s.accepted += len(batch.q)
    batch = s.distinct(batch)
    keep = min(len(batch.q), n - s.have)
    if keep:
        s.kept.append(_select(search.engine._uniform_part(batch), np.arange(keep)))
        s.have += keep
