"""The Panda's closed-form IK as the runtime uses it: the dense q7 sweep of a target, its cells,
uniform draws over its solution set, reachability and projection onto it.

The closed form itself (He & Liu, 2021: given q7, up to eight branches) is
:mod:`viik.ik.closed_form`. The robot description names the functions here
(``closed_form_ik``, ``reachability_test``, ``closed_form_sampler``).
"""

from __future__ import annotations

import functools

import numpy as np
from numba import njit

from viik.ik.closed_form import analytic_ik, reflect_into
from viik.robot import JOINT_LOWER, JOINT_UPPER

__all__ = ["nearest_analytic_solution", "feasible_q7", "reachable", "uniform_solutions",
           "sweep_grid", "sweep_cells", "cell_solutions", "clear_caches", "Q7_SWEEP_STEP"]


#: Spacing (rad) of the dense sweep over joint 7: a pose's feasible q7 set is a union of
#: intervals, some only a few hundredths of a radian wide; this grid lands in each of them.
Q7_SWEEP_STEP = 0.004
#: Targets whose sweeps (0.65 MB each) and cells stay cached: every pose of one request (at most
#: 64) and a few more. A request's stages visit each of its targets' sweeps several times (the
#: reachability test, the cells, their centres); with fewer kept than it has targets, a
#: 64-pose map-mode request swept each one three times (391 against 290 ms in-process, 64 x 100).
SWEEP_CACHE_TARGETS = 80


def feasible_q7(T_tcp: np.ndarray, step: float = Q7_SWEEP_STEP) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Dense sweep of joint 7's whole range for one TCP target (4, 4).

    Returns the q7 grid (K,), the solutions (K, 8, 7) and their validity (K, 8): the
    feasible (q7, branch) set at the grid's resolution. No valid entry: the pose is
    unreachable (to within the grid spacing). The last few targets' sweeps are cached
    (a request tests reachability, then projects onto the same sweep).
    """
    T = np.ascontiguousarray(T_tcp, dtype=float)
    return _sweep(T.tobytes(), float(step))


def sweep_grid(step: float = Q7_SWEEP_STEP) -> np.ndarray:
    """The q7 values of the dense sweep (:func:`feasible_q7`): joint 7's range, ``step`` apart."""
    lo, hi = JOINT_LOWER[6], JOINT_UPPER[6]
    return np.linspace(lo, hi, int(np.ceil((hi - lo) / step)) + 1)


@functools.lru_cache(maxsize=SWEEP_CACHE_TARGETS)
def _sweep(T_bytes: bytes, step: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    T_tcp = np.frombuffer(T_bytes, dtype=float).reshape(4, 4)
    q7 = sweep_grid(step)
    solutions, valid = analytic_ik(np.broadcast_to(np.asarray(T_tcp, float), (len(q7), 4, 4)), q7)
    for a in (q7, solutions, valid):
        a.setflags(write=False)   # shared through the cache
    return q7, solutions, valid


def uniform_solutions(T_tcp: np.ndarray, m: int, rng: np.random.Generator) -> np.ndarray:
    """(m, 7) exact solutions of one TCP target (4, 4), uniform over its feasible (q7, branch) set.

    First as route (b) of the map-mode benchmark does it: q7 drawn uniformly over joint 7's
    range, every branch that reaches the target kept, in random order; about 3 us per
    solution and no sweep. Where those draws rarely land (a narrow feasible q7 band), the
    rest comes from the dense sweep (:func:`feasible_q7`, cached): :func:`cell_solutions` over
    its cells weighted by width, i.e. a feasible sweep point drawn uniformly, its q7 jittered
    within the grid step and solved in closed form on that branch (the grid point's own
    solution where the jittered q7 leaves the band). Both
    are uniform over the same set, so their union is too. No valid cell (an unreachable
    pose): fewer than m, possibly none.

    Example:
        >>> from viik.robot import PANDA
        >>> T = PANDA.tcp_transform(PANDA.ready[None])[0]
        >>> q = uniform_solutions(T, 50, np.random.default_rng(0))
        >>> q.shape, bool(np.abs(PANDA.tcp_transform(q) - T).max() < 1e-6)
        ((50, 7), True)
    """
    if m <= 0:
        return np.zeros((0, 7))
    T = np.asarray(T_tcp, float)
    found, drawn = [], 0
    draws = max(16, m // 2)     # a reachable pose has about two to four branches at a q7
    while drawn < 2 * m:
        solutions, valid = analytic_ik(np.broadcast_to(T, (draws, 4, 4)), rng.uniform(JOINT_LOWER[6], JOINT_UPPER[6],
                                                                                        draws))
        found.append(solutions[valid])
        drawn += draws
        have = sum(map(len, found))
        if have >= m or have < drawn / 4:
            break   # enough, or so few per draw (a narrow band, or none) that the sweep is cheaper
        draws = int(min(2 * m - drawn, max(16, 1.2 * (m - have) * drawn / have)))
    direct = np.concatenate(found)
    rng.shuffle(direct)
    if len(direct) >= m:
        return direct[:m]
    first, last, branch = sweep_cells(T)
    widths = (last - first + 1).astype(float)          # cells by width: uniform over the sweep's points
    return np.concatenate([direct, cell_solutions(T, m - len(direct), rng, first, last, branch, widths)])


def sweep_cells(T_tcp: np.ndarray, width: float = 0.05, margin: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cells tiling one target's feasible (q7, branch) set: each branch's runs of feasible
    points of the dense sweep (:func:`feasible_q7`) cut into pieces at most ``width`` rad wide.
    Returns (first sweep index, last sweep index, branch), one entry per cell; a narrow band
    is one cell of its own, so every feasible band has at least one. With ``margin``
    (radians), only sweep points whose every joint is that far inside its limits count.
    The last few targets' cells are cached with their sweeps (read-only arrays).

    Example:
        >>> from viik.robot import PANDA
        >>> lo, hi, branch = sweep_cells(PANDA.tcp_transform(PANDA.ready[None])[0])
        >>> bool(len(lo) > 0 and (hi >= lo).all() and ((hi - lo) * Q7_SWEEP_STEP <= 0.05).all())
        True
    """
    T = np.ascontiguousarray(T_tcp, dtype=float)
    return _cells(T.tobytes(), float(width), float(margin))


@functools.lru_cache(maxsize=SWEEP_CACHE_TARGETS)
def _cells(T_bytes: bytes, width: float, margin: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    T_tcp = np.frombuffer(T_bytes, dtype=float).reshape(4, 4)
    _, solutions, valid = feasible_q7(T_tcp)
    if margin > 0:
        valid = valid & ((solutions >= JOINT_LOWER + margin) & (solutions <= JOINT_UPPER - margin)).all(-1)
    out = _cell_runs(np.ascontiguousarray(valid), max(1, int(width / Q7_SWEEP_STEP)))
    for a in out:
        a.setflags(write=False)   # shared through the cache
    return out


@njit(cache=True, nogil=True)
def _cell_runs(valid: np.ndarray, per_cell: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(first, last, branch) of the cells of a (K, B) feasibility grid: each branch's runs of
    feasible points cut into pieces of ``per_cell`` points from the run's start, branch by
    branch, in q7 order. One compiled pass (the numpy form took 0.6-0.7 ms a target after
    idle, every map-mode request)."""
    n_q7, n_branches = valid.shape
    first = np.empty(n_q7 * n_branches, np.int64)
    last = np.empty(n_q7 * n_branches, np.int64)
    branch = np.empty(n_q7 * n_branches, np.int64)
    n = 0
    for b in range(n_branches):
        k = 0
        while k < n_q7:
            if not valid[k, b]:
                k += 1
                continue
            cell_start = k
            while k < n_q7 and valid[k, b]:
                if k - cell_start == per_cell:
                    first[n], last[n], branch[n] = cell_start, k - 1, b
                    n += 1
                    cell_start = k
                k += 1
            first[n], last[n], branch[n] = cell_start, k - 1, b
            n += 1
    return first[:n], last[:n], branch[:n]


def clear_caches() -> None:
    """Forget the cached sweeps and cells (benchmarks that make a route pay for its own)."""
    _sweep.cache_clear()
    _cells.cache_clear()


def cell_solutions(T_tcp: np.ndarray, m: int, rng: np.random.Generator, first: np.ndarray, last: np.ndarray,
                   branch: np.ndarray, p: np.ndarray, return_cells: bool = False):
    """(m, 7) exact solutions of one TCP target (4, 4) drawn from :func:`sweep_cells` cells with
    probabilities ``p``: a sweep point drawn uniformly in the cell, its q7 jittered within the
    grid step and solved on the cell's branch (a jitter that leaves the band is halved, twice;
    then the grid point's own solution is taken). With ``p`` proportional to the cells' widths this is
    :func:`uniform_solutions`' distribution; map mode weights it by predictions and by what
    the exact checks of earlier draws found (:class:`viik.inference.cell_posterior.CellPosterior`).
    ``return_cells``: also each solution's cell index, (m,).

    Example:
        >>> from viik.robot import PANDA
        >>> T = PANDA.tcp_transform(PANDA.ready[None])[0]
        >>> first, last, branch = sweep_cells(T)
        >>> q, cell = cell_solutions(T, 20, np.random.default_rng(0), first, last, branch,
        ...                          (last - first + 1.0), return_cells=True)
        >>> q.shape, bool(np.abs(PANDA.tcp_transform(q) - T).max() < 1e-6), bool((branch[cell] >= 0).all())
        ((20, 7), True, True)
    """
    if m <= 0 or not len(p):
        return (np.zeros((0, 7)), np.zeros(0, int)) if return_cells else np.zeros((0, 7))
    T = np.asarray(T_tcp, float)
    q7 = sweep_grid()
    step = q7[1] - q7[0]
    pick = rng.choice(len(p), size=m, p=p / p.sum())
    k = rng.integers(first[pick], last[pick] + 1)
    b = branch[pick]
    rows = np.arange(m)
    offset = rng.uniform(-step / 2, step / 2, m)
    exact, ok = analytic_ik(np.broadcast_to(T, (m, 4, 4)), np.clip(q7[k] + offset, JOINT_LOWER[6], JOINT_UPPER[6]),
                            branch=b)
    out = exact[rows, b]
    bad = np.flatnonzero(~ok[rows, b])
    # A jitter that left the band is halved towards its (feasible) grid point, twice, before
    # the grid point's own solution is taken: two draws of one grid point that both fell back
    # would be the same configuration twice.
    for _ in range(2):
        if not len(bad):
            break
        offset[bad] /= 2
        again, ok = analytic_ik(np.broadcast_to(T, (len(bad), 4, 4)),
                                np.clip(q7[k[bad]] + offset[bad], JOINT_LOWER[6], JOINT_UPPER[6]), branch=b[bad])
        hit = ok[np.arange(len(bad)), b[bad]]
        out[bad[hit]] = again[np.flatnonzero(hit), b[bad[hit]]]
        bad = bad[~hit]
    if len(bad):
        grid, _ = analytic_ik(np.broadcast_to(T, (len(bad), 4, 4)), q7[k[bad]], branch=b[bad])
        out[bad] = grid[np.arange(len(bad)), b[bad]]
    return (out, pick) if return_cells else out


def reachable(T_tcp: np.ndarray) -> bool:
    """Whether any (q7, branch) of the dense sweep reaches the TCP target (4, 4): about 4 ms.

    Example:
        >>> from viik.robot import PANDA
        >>> T = PANDA.tcp_transform(PANDA.ready[None])[0]
        >>> far = T.copy()
        >>> far[2, 3] += 3.0
        >>> reachable(T), reachable(far)
        (True, False)
    """
    return bool(feasible_q7(T_tcp)[2].any())


@njit(cache=True, nogil=True)
def _nearest_rows(seeds: np.ndarray, candidates: np.ndarray) -> np.ndarray:
    """(M,) index of each seed's L1-nearest row of ``candidates`` (C, D), by exhaustive search:
    each candidate's distance is summed joint by joint and dropped once it reaches the best
    so far, so most of the C candidates cost one or two joints."""
    m, c, dof = seeds.shape[0], candidates.shape[0], seeds.shape[1]
    out = np.zeros(m, np.int64)
    for i in range(m):
        best = np.inf
        for j in range(c):
            d = 0.0
            for k in range(dof):
                d += abs(seeds[i, k] - candidates[j, k])
                if d >= best:
                    break
            if d < best:
                best = d
                out[i] = j
    return out


def _project_by_sweep(T: np.ndarray, seeds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Seeds (M, 7) whose own q7 has no solution for one target T: the solution of the dense
    sweep nearest to the seed (L1 in joint space, over every feasible (q7, branch) pair), then
    moved within its grid cell by the seed's own sub-cell offset so that distinct seeds stay
    distinct (mirrored at joint 7's limits; the cell's q7 if that leaves the band).

    Nearest over the whole sweep, not only the feasible q7 nearest to the seed's on each branch:
    a seed whose q7 lies outside the band keeps the rest of its joints' information, and seeds
    do not pile up at the band's edge (the refined samples' distinct share at 0.01 rad, builtin
    scenes: 60.1 % with the edge-only search, 62.7 % with this). Exhaustive search with an early
    exit (:func:`_nearest_rows`): about 0.8 ms for 250 seeds against 1700 sweep solutions."""
    q7, solutions, valid = feasible_q7(T)
    if not valid.any():
        return seeds.copy(), np.zeros(len(seeds), bool)
    m = len(seeds)
    k_idx, b_idx = np.nonzero(valid)
    best = _nearest_rows(np.ascontiguousarray(seeds, dtype=float), np.ascontiguousarray(solutions[k_idx, b_idx]))
    k_best, b_best = k_idx[best], b_idx[best]
    out = solutions[k_best, b_best].copy()
    step = q7[1] - q7[0]
    frac = np.mod((seeds[:, 6] - JOINT_LOWER[6]) / step, 1.0) - 0.5        # in [-0.5, 0.5)
    pending = np.ones(m, bool)
    # At a band's edge half the cell is infeasible: try the offset mirrored, then smaller.
    for scale in (1.0, -1.0, 0.25, -0.25, 0.05, -0.05, 0.01, -0.01):
        idx = np.flatnonzero(pending)
        if len(idx) == 0:
            break
        # Reflected at joint 7's limits, not clipped: a clip would put every seed whose offset
        # points outward onto the limit itself, the same configuration for all of them.
        shifted = reflect_into(q7[k_best[idx]] + scale * frac[idx] * step, JOINT_LOWER[6], JOINT_UPPER[6])
        moved, ok = analytic_ik(np.broadcast_to(T, (len(idx), 4, 4)), shifted)
        branch = b_best[idx]
        same = ok[np.arange(len(idx)), branch]
        out[idx[same]] = moved[np.arange(len(idx)), branch][same]
        pending[idx[same]] = False
    return out, np.ones(m, bool)


def _float32_dither(q: np.ndarray) -> np.ndarray:
    """Per row of q (N, 7), a q7 shift within [-1/2, 1/2) of float32's spacing at q7, drawn
    from the row's other joints (the same row always gets the same shift)."""
    mix = q[:, :6] @ np.array([12.9898, 78.233, 37.719, 4.1414, 93.989, 24.681])
    frac = np.mod(np.sin(mix) * 43758.5453, 1.0) - 0.5
    return frac * np.spacing(np.abs(q[:, 6]).astype(np.float32)).astype(float)


def nearest_analytic_solution(T_tcp: np.ndarray, q_seed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each seed (N, 7): a closed-form solution near the seed, for targets (N, 4, 4) or one (4, 4).

    The seed's own q7 is tried first, nearest branch (L1 in joint space); it keeps the
    sampler's diversity. A pose is reachable only on part of joint 7's range, so a seed
    whose q7 has no solution is projected onto the pose's feasible (q7, branch) set found by
    a dense sweep of joint 7's whole range (:func:`feasible_q7`), one sweep per distinct
    target. Returns (N, 7) configurations (the seed itself where the pose has no solution)
    and an (N,) mask of the seeds that got an analytic solution.
    """
    q_seed = np.asarray(q_seed, float).reshape(-1, 7)
    T = np.asarray(T_tcp, float)
    if T.ndim == 2:
        T = np.broadcast_to(T, (len(q_seed), 4, 4))
    out = q_seed.copy()
    # The flow's samples come as float32: two of them can share q7 to the bit (about one target
    # in fifty among 500 samples), and then the same branch gives the same configuration. Each
    # q7 is moved within its own float32 rounding interval by an amount drawn from the sample's
    # other joints, so that distinct samples stay distinct (the shift is below 2.4e-7 rad).
    q_seed = q_seed.copy()
    q_seed[:, 6] += _float32_dither(q_seed)
    solutions, valid = analytic_ik(T, q_seed[:, 6])
    dist = np.where(valid, np.abs(solutions - q_seed[:, None]).sum(-1), np.inf)
    best = dist.argmin(1)
    found = np.isfinite(dist[np.arange(len(q_seed)), best])
    out[found] = solutions[np.arange(len(q_seed)), best][found]
    rest = np.flatnonzero(~found)
    if len(rest):
        targets, inverse = np.unique(T[rest].reshape(len(rest), 16), axis=0, return_inverse=True)
        for t, target in enumerate(targets):
            members = rest[inverse.reshape(-1) == t]
            out[members], found[members] = _project_by_sweep(target.reshape(4, 4), q_seed[members])
    return out, found
