"""Refinement: closed-form IK given q7, and batched Levenberg-Marquardt."""

import numpy as np
import torch

from tests.test_robot import reference_tcp
from viik.analytic_ik import analytic_ik, nearest_analytic_solution
from viik.refine import refine_configurations, refine_samples
from viik.robot import JOINT_LOWER, JOINT_UPPER, panda, pose_errors, sample_configurations


def _targets(q):
    return np.stack([reference_tcp(qi) for qi in q])


def test_closed_form_recovers_the_configuration_and_every_branch_is_exact():
    q = sample_configurations(300, 0)
    T = _targets(q)
    solutions, valid = analytic_ik(T, q[:, 6])
    assert valid.any(1).mean() > 0.99
    dist = np.where(valid, np.abs(solutions - q[:, None]).max(-1), np.inf).min(1)
    assert (dist < 0.05).mean() > 0.99 and np.median(dist) < 1e-5
    ok = solutions[valid]
    pos, ang = pose_errors(np.stack([reference_tcp(s) for s in ok]), np.repeat(T[:, None], 8, 1)[valid])
    assert pos.max() < 1e-5 and ang.max() < 1e-4
    assert (ok >= JOINT_LOWER - 1e-9).all() and (ok <= JOINT_UPPER + 1e-9).all()


def test_nearest_solution_keeps_q7():
    q = sample_configurations(50, 1)
    noisy = q + np.random.default_rng(0).normal(0, 0.1, q.shape)
    out, found = nearest_analytic_solution(_targets(q), noisy, q7_offsets=(0.0,), sweep=0)
    assert found.mean() > 0.8
    np.testing.assert_allclose(out[found, 6], np.clip(noisy[found, 6], JOINT_LOWER[6], JOINT_UPPER[6]))
    # Retrying at nearby q7 values finds a solution for (nearly) every reachable pose.
    _, found_all = nearest_analytic_solution(_targets(q), noisy)
    assert found_all.mean() > 0.97 and (found_all >= found).all()


def test_levenberg_marquardt_converges_from_nearby_seeds():
    q = sample_configurations(200, 2)
    T = _targets(q)
    seeds = q + np.random.default_rng(1).normal(0, 0.05, q.shape)
    result = refine_configurations(seeds, T, iterations=15)
    assert result.converged.mean() > 0.95
    pos, _ = pose_errors(np.stack([reference_tcp(s) for s in result.q[result.converged]]), T[result.converged])
    assert pos.max() < 2e-4
    assert (result.q >= JOINT_LOWER).all() and (result.q <= JOINT_UPPER).all()


def test_refine_samples_uses_analytic_then_lm():
    q = sample_configurations(200, 3)
    T = _targets(q)
    far = q + np.random.default_rng(2).normal(0, 0.3, q.shape)
    result = refine_samples(far, T)
    assert result.converged.mean() > 0.97
    with torch.no_grad():
        T_out = panda(torch.float64).tcp_transform(result.q).numpy()
    pos, ang = pose_errors(T_out, T)
    assert (pos[result.converged] <= 1e-4 + 1e-9).all() and (ang[result.converged] <= np.radians(0.05) + 1e-9).all()
