"""Batched refinement of IK samples: closed-form projection, then Levenberg-Marquardt.

:func:`refine_samples` is what the service and ``viik evaluate`` call: each sample is
first projected onto the exact solution set with its own q7 (:mod:`viik.analytic_ik`,
nearest branch), and the samples for which that has no solution, or whose result misses
the tolerance, go to damped least squares, the general fallback.

Damped least squares / Levenberg-Marquardt:

For every sample at once (no per-sample Python loop), with e the 6-vector TCP error
[p* - p; log(R* R^T)] in the base frame and J the (6, 7) geometric Jacobian:

    dq = J^T (J J^T + lambda I)^-1 W e,        q <- clip(q + dq, q_lo, q_hi)

(Wampler 1986; Buss 2004). The damping is adaptive per sample (Levenberg-Marquardt): a
step that lowers the weighted error is kept and lambda shrinks; otherwise it is rejected
and lambda grows. A sample stops changing once it is within tolerance. The orientation
error is weighted by ``rotation_weight`` (metres per radian) so that 1 mm and 0.5 deg
count about alike.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import torch

from viik.analytic_ik import nearest_analytic_solution, reflect_into
from viik.robot import JOINT_LOWER, JOINT_UPPER, TCP_LINK, URDF_PATH, PandaKinematics, panda, pose_errors

__all__ = ["RefineResult", "refine_configurations", "refine_samples", "pose_error_vectors"]


@dataclass
class RefineResult:
    q: np.ndarray                 # (N, 7) refined configurations, radians
    position_error_m: np.ndarray  # (N,)
    angular_error_rad: np.ndarray  # (N,)
    converged: np.ndarray         # (N,) within both tolerances
    iterations: int


@functools.cache
def _tcp_chain():
    from viik.chain import UrdfChain

    return UrdfChain.from_file(URDF_PATH)


def _rotation_log(R: torch.Tensor) -> torch.Tensor:
    """Axis-angle vectors (N, 3) of rotations (N, 3, 3) (the SO(3) logarithm)."""
    cos = (R.diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2
    axis = torch.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], dim=-1)
    angle = torch.atan2(axis.norm(dim=-1) / 2, cos)
    sin = torch.sin(angle)
    small = sin.abs() < 1e-6
    scale = torch.where(small, 0.5 + angle**2 / 12, angle / (2 * torch.where(small, torch.ones_like(sin), sin)))
    vec = axis * scale[:, None]
    # Near 180 deg the antisymmetric part vanishes: take the axis from R + I instead.
    near_pi = (angle > np.pi - 1e-3)
    if near_pi.any():
        M = (R[near_pi] + torch.eye(3, dtype=R.dtype)) / 2
        col = M.diagonal(dim1=1, dim2=2).argmax(-1)
        axis_pi = M[torch.arange(len(col)), :, col]
        axis_pi = axis_pi / axis_pi.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        vec[near_pi] = axis_pi * angle[near_pi][:, None]
    return vec


def pose_error_vectors(T: torch.Tensor, T_target: torch.Tensor) -> torch.Tensor:
    """(N, 6) [dp; dtheta] taking T to T_target, in the base frame."""
    dp = T_target[:, :3, 3] - T[:, :3, 3]
    dr = _rotation_log(T_target[:, :3, :3] @ T[:, :3, :3].transpose(1, 2))
    return torch.cat([dp, dr], dim=-1)


def refine_configurations(q: np.ndarray, target: np.ndarray, iterations: int = 10,
                          position_tolerance: float = 1e-4, angular_tolerance: float = np.radians(0.05),
                          rotation_weight: float = 0.1, damping: float = 1e-3,
                          kinematics: PandaKinematics | None = None) -> RefineResult:
    """Refine configurations (N, 7) towards target TCP transforms (N, 4, 4) or one (4, 4).

    Returns the refined configurations with their final errors; ``converged`` uses the
    tolerances (defaults 0.1 mm, 0.05 deg: well inside the service's 1 mm / 0.5 deg claim).
    """
    kin = kinematics or panda(torch.float64)
    dtype = kin.dtype
    qt = torch.as_tensor(np.asarray(q), dtype=dtype).reshape(-1, 7).clone()
    Tt = torch.as_tensor(np.asarray(target), dtype=dtype)
    if Tt.ndim == 2:
        Tt = Tt.expand(len(qt), 4, 4)
    lo = torch.as_tensor(JOINT_LOWER, dtype=dtype)
    hi = torch.as_tensor(JOINT_UPPER, dtype=dtype)
    qt = torch.maximum(torch.minimum(qt, hi), lo)
    weights = torch.tensor([1, 1, 1, rotation_weight, rotation_weight, rotation_weight], dtype=dtype)
    lam = torch.full((len(qt),), damping, dtype=dtype)
    eye = torch.eye(6, dtype=dtype)
    with torch.no_grad():
        T, J = kin.tcp_pose_and_jacobian(qt)
        err = pose_error_vectors(T, Tt)
        cost = ((err * weights) ** 2).sum(-1)
        done_iters = 0
        for _ in range(iterations):
            active = (err[:, :3].norm(dim=-1) > position_tolerance) | (err[:, 3:].norm(dim=-1) > angular_tolerance)
            if not active.any():
                break
            done_iters += 1
            idx = torch.nonzero(active).squeeze(1)
            Jw = J[idx] * weights[None, :, None]
            ew = err[idx] * weights
            A = Jw @ Jw.transpose(1, 2) + lam[idx, None, None] * eye
            dq = (Jw.transpose(1, 2) @ torch.linalg.solve(A, ew.unsqueeze(-1))).squeeze(-1)
            q_new = torch.maximum(torch.minimum(qt[idx] + dq, hi), lo)
            T_new, J_new = kin.tcp_pose_and_jacobian(q_new)
            err_new = pose_error_vectors(T_new, Tt[idx])
            cost_new = ((err_new * weights) ** 2).sum(-1)
            better = cost_new < cost[idx]
            keep = idx[better]
            qt[keep], T[keep], J[keep], err[keep], cost[keep] = (
                q_new[better], T_new[better], J_new[better], err_new[better], cost_new[better])
            lam[keep] = (lam[keep] * 0.3).clamp_min(1e-6)
            lam[idx[~better]] = (lam[idx[~better]] * 10).clamp_max(1e3)
        pos = err[:, :3].norm(dim=-1).numpy()
        ang = err[:, 3:].norm(dim=-1).numpy()
    return RefineResult(qt.numpy(), pos, ang, (pos <= position_tolerance) & (ang <= angular_tolerance), done_iters)


def refine_samples(q: np.ndarray, target: np.ndarray, lm_iterations: int = 10, position_tolerance: float = 1e-4,
                   angular_tolerance: float = np.radians(0.05), use_analytic: bool = True) -> RefineResult:
    """Refine flow samples (N, 7) to target TCP transforms (N, 4, 4) or one (4, 4).

    Closed-form projection with each sample's q7 first (exact, about 10 ms per 1000), then
    LM from the original sample for whatever that left outside the tolerances.
    """
    q = np.asarray(q, float).reshape(-1, 7)
    T = np.asarray(target, float)
    T = np.broadcast_to(T, (len(q), 4, 4)) if T.ndim == 2 else T
    kin = panda(torch.float64)
    out = reflect_into(q, JOINT_LOWER, JOINT_UPPER)
    if use_analytic:
        out, found = nearest_analytic_solution(T, out)
    else:
        found = np.zeros(len(q), bool)
    pos, ang = pose_errors(_tcp_chain().link_transforms(out, (TCP_LINK,))[:, 0], T)
    ok = found & (pos <= position_tolerance) & (ang <= angular_tolerance)
    iterations = 0
    if not ok.all():
        rest = np.flatnonzero(~ok)
        lm = refine_configurations(q[rest], T[rest], lm_iterations, position_tolerance, angular_tolerance,
                                   kinematics=kin)
        out[rest], pos[rest], ang[rest] = lm.q, lm.position_error_m, lm.angular_error_rad
        iterations = lm.iterations
    return RefineResult(out, pos, ang, (pos <= position_tolerance) & (ang <= angular_tolerance), iterations)
