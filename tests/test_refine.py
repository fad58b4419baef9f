"""Refinement: closed-form IK given q7, and batched Levenberg-Marquardt."""

import numpy as np
import torch

from tests.test_robot import reference_tcp
from viik.ik.analytic_ik import feasible_q7, nearest_analytic_solution, sweep_cells
from viik.ik.closed_form import analytic_ik
from viik.ik.refine import refine_configurations, refine_samples
from viik.robot import JOINT_LOWER, JOINT_UPPER, PANDA, pose_errors
from viik.robot.torch_kinematics import kinematics


def _targets(q):
    return np.stack([reference_tcp(qi) for qi in q])


def test_closed_form_recovers_the_configuration_and_every_branch_is_exact():
    q = PANDA.sample_configurations(300, 0)
    T = _targets(q)
    solutions, valid = analytic_ik(T, q[:, 6])
    assert valid.any(1).mean() > 0.99
    dist = np.where(valid, np.abs(solutions - q[:, None]).max(-1), np.inf).min(1)
    assert (dist < 0.05).mean() > 0.99 and np.median(dist) < 1e-5
    ok = solutions[valid]
    pos, ang = pose_errors(np.stack([reference_tcp(s) for s in ok]), np.repeat(T[:, None], 8, 1)[valid])
    assert pos.max() < 1e-5 and ang.max() < 1e-4
    assert (ok >= JOINT_LOWER - 1e-9).all() and (ok <= JOINT_UPPER + 1e-9).all()


def test_one_branch_solve_equals_that_branch_of_the_full_solve():
    q = PANDA.sample_configurations(500, 5)
    T, q7 = _targets(q), np.random.default_rng(0).uniform(JOINT_LOWER[6], JOINT_UPPER[6], 500)
    full, ok = analytic_ik(T, q7)
    branch = np.random.default_rng(1).integers(0, 8, 500)
    one, ok_one = analytic_ik(T, q7, branch=branch)
    rows = np.arange(500)
    assert np.array_equal(ok_one[rows, branch], ok[rows, branch]) and ok_one.sum() == ok[rows, branch].sum() > 20
    assert np.array_equal(one[rows, branch][ok[rows, branch]], full[rows, branch][ok[rows, branch]])


def test_nearest_solution_keeps_q7_where_it_can():
    q = PANDA.sample_configurations(50, 1)
    noisy = q + np.random.default_rng(0).normal(0, 0.1, q.shape)
    noisy[:, 6] = np.clip(noisy[:, 6], JOINT_LOWER[6], JOINT_UPPER[6])
    out, found = nearest_analytic_solution(_targets(q), noisy)
    assert found.all()
    solutions, valid = analytic_ik(_targets(q), noisy[:, 6])
    own = valid.any(1)
    assert own.mean() > 0.8
    np.testing.assert_allclose(out[own, 6], noisy[own, 6])


def test_samples_sharing_q7_to_the_bit_stay_distinct():
    """The flow's samples are float32: two can share q7 exactly, and the closed form at the
    same q7 and branch would make them one configuration. Projected, they stay distinct (q7
    moved within its float32 rounding interval), and still exact; samples whose q7 has no
    solution, projected onto the sweep, stay distinct too."""
    q = PANDA.sample_configurations(40, 2)
    T = _targets(q[:1])[0]
    rng = np.random.default_rng(4)
    seeds = np.repeat(q[:1], 200, axis=0) + rng.normal(0, 0.2, (200, 7))
    seeds[:, 6] = np.float32(q[0, 6] + 0.01)           # one q7, bit for bit, for all of them
    seeds[100:, 6] = np.float32(JOINT_UPPER[6] - 1e-3)  # and another, likely outside the pose's band
    out, found = nearest_analytic_solution(T, seeds)
    assert found.all()
    assert len({row.tobytes() for row in out}) == len(out), "two samples became one configuration"
    pos, ang = pose_errors(np.stack([reference_tcp(s) for s in out]), np.broadcast_to(T, (200, 4, 4)))
    assert pos.max() < 1e-6 and ang.max() < 1e-6
    assert np.abs(out[:100, 6] - seeds[:100, 6]).max() < 2.5e-7, "q7 kept within float32's rounding"


def test_seeds_outside_the_band_go_to_their_nearest_sweep_solution_not_its_edge():
    """A seed whose q7 has no solution goes to the L1-nearest solution of the whole sweep (then
    within its grid cell): seeds do not pile up at the band's edge. Against a brute-force
    search; the edge-only search (the feasible q7 nearest to the seed's, per branch) misses
    the nearest by far for most of these seeds."""
    rng = np.random.default_rng(11)
    gaps, edge_gaps = [], []
    for T in _targets(PANDA.sample_configurations(12, 12)):
        q7, solutions, valid = feasible_q7(T)
        seeds = PANDA.sample_configurations(400, rng)
        _, own = analytic_ik(np.broadcast_to(T, (len(seeds), 4, 4)), seeds[:, 6])
        seeds = seeds[~own.any(1)]                         # only seeds whose own q7 has no solution
        if len(seeds) < 10:
            continue
        out, found = nearest_analytic_solution(T, seeds)
        assert found.all()
        k, b = np.nonzero(valid)
        dist = np.abs(seeds[:, None] - solutions[k, b][None]).sum(-1)        # (M, C)
        gaps.append(np.abs(out - seeds).sum(1) - dist.min(1))
        # The edge-only candidates: per branch, the feasible q7 on either side of the seed's.
        edge = np.full(len(seeds), np.inf)
        for branch in np.unique(b):
            ks = k[b == branch]
            pos = np.searchsorted(q7[ks], seeds[:, 6])
            for side in (pos - 1, pos):
                kk = ks[np.clip(side, 0, len(ks) - 1)]
                edge = np.minimum(edge, np.abs(solutions[kk, branch] - seeds).sum(1))
        edge_gaps.append(edge - dist.min(1))
    gaps, edge_gaps = np.concatenate(gaps), np.concatenate(edge_gaps)
    assert len(gaps) > 200
    # Within its grid cell of the nearest (the sub-cell move keeps distinct seeds distinct).
    assert np.quantile(gaps, 0.99) < 0.05, np.quantile(gaps, [0.5, 0.99])
    assert (edge_gaps > 0.1).mean() > 0.3, "the case is not one where the edge-only search differs"


def test_seeds_projected_onto_joint_7s_limit_stay_distinct():
    """Seeds nearest the sweep's end at joint 7's limit: their sub-cell offsets are mirrored
    back inside the range, not clipped onto the limit (where every seed whose offset points
    outward became the same configuration: 1121 repeats in 360 hard poses x 500 samples)."""
    rng = np.random.default_rng(5)
    tried = 0
    for T in _targets(PANDA.sample_configurations(40, 21)):
        q7, solutions, valid = feasible_q7(T)
        for end, sign in ((len(q7) - 1, 1.0), (0, -1.0)):
            for b in np.flatnonzero(valid[end]):
                seeds = np.repeat(solutions[end, b][None], 200, 0)
                seeds[:, :6] += rng.normal(0, 0.002, (200, 6))
                seeds[:, 6] = q7[end] + sign * rng.uniform(1e-4, 0.02, 200)   # beyond the limit: no solution
                out, found = nearest_analytic_solution(T, seeds)
                assert found.all()
                assert len({row.tobytes() for row in out}) == len(out), "two seeds became one configuration"
                assert (out[:, 6] >= JOINT_LOWER[6]).all() and (out[:, 6] <= JOINT_UPPER[6]).all()
                tried += 1
    assert tried >= 5


def _hard_reachable_configurations(n: int, seed: int) -> np.ndarray:
    """Uniform configurations plus stretched arms (workspace boundary), poses behind and above."""
    rng = np.random.default_rng(seed)
    q = PANDA.sample_configurations(n, rng)
    q[: n // 4, 3] = rng.uniform(JOINT_UPPER[3] - 0.15, JOINT_UPPER[3], n // 4)       # elbow straight: boundary
    q[n // 4: n // 2, 0] = rng.choice([-1, 1], n // 4) * rng.uniform(2.4, 2.89, n // 4)  # behind the robot
    q[n // 2: 3 * n // 4, 1] = rng.uniform(-0.3, 0.3, n // 4)                            # above the shoulder
    q[n // 2: 3 * n // 4, 3] = rng.uniform(-0.6, -0.07, n // 4)
    return q


def test_every_reachable_pose_is_projected_exactly():
    """Issue 9's target: 100 % of samples within 1 mm / 0.5 deg for every reachable pose, even
    from seeds drawn uniformly (most with a q7 at which the pose is unreachable)."""
    from viik.ik.refine import refine_samples

    q = _hard_reachable_configurations(120, 4)
    targets = _targets(q)
    rng = np.random.default_rng(5)
    for T in targets:
        seeds = PANDA.sample_configurations(60, rng)
        r = refine_samples(seeds, T, lm_iterations=0, robot=PANDA)
        ok = (r.position_error_m <= 1e-3) & (r.angular_error_rad <= np.radians(0.5))
        assert ok.all(), f"{(~ok).sum()} of 60 seeds missed a reachable pose"
        assert len(np.unique(np.round(r.q, 6), axis=0)) >= 55      # distinct seeds stay distinct


def test_narrow_q7_band_is_found():
    from viik.ik.analytic_ik import feasible_q7

    q = _hard_reachable_configurations(200, 6)
    bands = []
    for T in _targets(q):
        _, _, valid = feasible_q7(T)
        bands.append(valid.any(1).mean())
    assert min(bands) > 0      # each of these reachable poses has a feasible q7 on the sweep
    far = np.eye(4)
    far[:3, 3] = [3.0, 0.0, 0.5]
    assert not feasible_q7(far)[2].any()


def test_levenberg_marquardt_converges_from_nearby_seeds():
    q = PANDA.sample_configurations(200, 2)
    T = _targets(q)
    seeds = q + np.random.default_rng(1).normal(0, 0.05, q.shape)
    result = refine_configurations(seeds, T, iterations=15, robot=PANDA)
    assert result.converged.mean() > 0.95
    pos, _ = pose_errors(np.stack([reference_tcp(s) for s in result.q[result.converged]]), T[result.converged])
    assert pos.max() < 2e-4
    assert (result.q >= JOINT_LOWER).all() and (result.q <= JOINT_UPPER).all()


def test_refine_samples_uses_analytic_then_lm():
    q = PANDA.sample_configurations(200, 3)
    T = _targets(q)
    far = q + np.random.default_rng(2).normal(0, 0.3, q.shape)
    result = refine_samples(far, T, robot=PANDA)
    assert result.converged.mean() > 0.97
    with torch.no_grad():
        T_out = kinematics(PANDA, torch.float64).tcp_transform(result.q).numpy()
    pos, ang = pose_errors(T_out, T)
    assert (pos[result.converged] <= 1e-4 + 1e-9).all() and (ang[result.converged] <= np.radians(0.05) + 1e-9).all()


def test_sweep_cells_tile_every_feasible_run_in_pieces_of_at_most_the_width():
    """The compiled cell tiling against its definition, on random feasibility grids with runs of
    every length (one point, exactly a cell, a cell and one, the whole range) and on a sweep."""
    from viik.ik.analytic_ik import Q7_SWEEP_STEP, _cell_runs

    def by_definition(valid, per_cell):
        cells = []
        for b in range(valid.shape[1]):
            k = 0
            while k < len(valid):
                if not valid[k, b]:
                    k += 1
                    continue
                end = k
                while end + 1 < len(valid) and valid[end + 1, b]:
                    end += 1
                cells += [(s, min(s + per_cell - 1, end), b) for s in range(k, end + 1, per_cell)]
                k = end + 1
        return cells
    rng = np.random.default_rng(0)
    grids = [rng.random((200, 8)) < p for p in (0.05, 0.5, 0.95)] + [np.ones((37, 2), bool), np.zeros((9, 8), bool)]
    grids.append(np.repeat(rng.random((20, 8)) < 0.5, rng.integers(1, 26, 20), axis=0))
    for valid in grids:
        for per_cell in (1, 12, 13):
            first, last, branch = _cell_runs(valid, per_cell)
            assert list(zip(first.tolist(), last.tolist(), branch.tolist())) == by_definition(valid, per_cell)
    T = PANDA.tcp_transform(PANDA.ready[None])[0]
    _, _, valid = feasible_q7(T)
    first, last, branch = sweep_cells(T)
    assert valid[np.concatenate([np.arange(f, e + 1) for f, e in zip(first, last)]),
                 np.repeat(branch, last - first + 1)].all()
    assert ((last - first + 1) * Q7_SWEEP_STEP <= 0.05 + 1e-9).all() and (last - first + 1).sum() == valid.sum()
