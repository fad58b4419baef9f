"""Batched refinement of IK samples: closed-form projection, then Levenberg-Marquardt.

:func:`refine_samples` is what the service and ``viik evaluate`` call: each sample is
first projected onto the exact solution set with its own q7 (:mod:`viik.ik.analytic_ik`,
nearest branch), and the samples for which that has no solution, or whose result misses
the tolerance, go to damped least squares, the general fallback.

Damped least squares / Levenberg-Marquardt:

For every sample at once (no per-sample Python loop, numpy only), with e the 6-vector TCP error
[p* - p; log(R* R^T)] in the base frame and J the (6, 7) geometric Jacobian:

    dq = J^T (J J^T + lambda I)^-1 W e,        q <- clip(q + dq, q_lo, q_hi)

(Wampler 1986; Buss 2004). The damping is adaptive per sample (Levenberg-Marquardt): a
step that lowers the weighted error is kept and lambda shrinks; otherwise it is rejected
and lambda grows. A sample stops changing once it is within tolerance. The orientation
error is weighted by ``rotation_weight`` (metres per radian) so that 1 mm and 0.5 deg
count about alike.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from viik.ik.closed_form import reflect_into
from viik.robot import Robot
from viik.robot.geometry import pose_errors

__all__ = ["RefineResult", "refine_configurations", "refine_samples", "pose_error_vectors", "rotation_log"]


@dataclass
class RefineResult:
    q: np.ndarray                 # (N, dof) refined configurations, radians
    position_error_m: np.ndarray  # (N,)
    angular_error_rad: np.ndarray  # (N,)
    converged: np.ndarray         # (N,) within both tolerances
    iterations: int


def rotation_log(R: np.ndarray) -> np.ndarray:
    """Axis-angle vectors (N, 3) of rotations (N, 3, 3) (the SO(3) logarithm)."""
    cos = (np.trace(R, axis1=1, axis2=2) - 1) / 2
    axis = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], axis=-1)
    angle = np.arctan2(np.linalg.norm(axis, axis=-1) / 2, cos)
    sin = np.sin(angle)
    small = np.abs(sin) < 1e-6
    scale = np.where(small, 0.5 + angle**2 / 12, angle / (2 * np.where(small, 1.0, sin)))
    vec = axis * scale[:, None]
    # Near 180 deg the antisymmetric part vanishes: take the axis from R + I instead.
    near_pi = angle > np.pi - 1e-3
    if near_pi.any():
        M = (R[near_pi] + np.eye(3)) / 2
        col = M.diagonal(axis1=1, axis2=2).argmax(-1)
        axis_pi = M[np.arange(len(col)), :, col]
        axis_pi = axis_pi / np.maximum(np.linalg.norm(axis_pi, axis=-1, keepdims=True), 1e-12)
        vec[near_pi] = axis_pi * angle[near_pi][:, None]
    return vec


def pose_error_vectors(T: np.ndarray, T_target: np.ndarray) -> np.ndarray:
    """(N, 6) [dp; dtheta] taking T to T_target, in the base frame."""
    dp = T_target[:, :3, 3] - T[:, :3, 3]
    dr = rotation_log(T_target[:, :3, :3] @ np.swapaxes(T[:, :3, :3], 1, 2))
    return np.concatenate([dp, dr], axis=-1)


def refine_configurations(q: np.ndarray, target: np.ndarray, iterations: int = 10,
                          position_tolerance: float = 1e-4, angular_tolerance: float = np.radians(0.05),
                          rotation_weight: float = 0.1, damping: float = 1e-3, *, robot: Robot) -> RefineResult:
    """Levenberg-Marquardt on configurations (N, dof) towards target TCP transforms (N, 4, 4) or one (4, 4).

    Returns the refined configurations with their final errors; ``converged`` uses the
    tolerances (defaults 0.1 mm, 0.05 deg: well inside the service's 1 mm / 0.5 deg claim).
    """
    qt = np.clip(np.asarray(q, float).reshape(-1, robot.dof).copy(), robot.lower, robot.upper)
    Tt = np.asarray(target, float)
    Tt = np.broadcast_to(Tt, (len(qt), 4, 4)) if Tt.ndim == 2 else Tt
    weights = np.array([1, 1, 1, rotation_weight, rotation_weight, rotation_weight])
    lam = np.full(len(qt), damping)
    eye = np.eye(6)
    T, J = robot.tcp_jacobian(qt)
    err = pose_error_vectors(T, Tt)
    cost = ((err * weights) ** 2).sum(-1)
    done_iters = 0
    for _ in range(iterations):
        active = (np.linalg.norm(err[:, :3], axis=-1) > position_tolerance) | \
            (np.linalg.norm(err[:, 3:], axis=-1) > angular_tolerance)
        if not active.any():
            break
        done_iters += 1
        idx = np.flatnonzero(active)
        Jw = J[idx] * weights[None, :, None]
        ew = err[idx] * weights
        A = Jw @ np.swapaxes(Jw, 1, 2) + lam[idx, None, None] * eye
        dq = (np.swapaxes(Jw, 1, 2) @ np.linalg.solve(A, ew[..., None]))[..., 0]
        q_new = np.clip(qt[idx] + dq, robot.lower, robot.upper)
        T_new, J_new = robot.tcp_jacobian(q_new)
        err_new = pose_error_vectors(T_new, Tt[idx])
        cost_new = ((err_new * weights) ** 2).sum(-1)
        better = cost_new < cost[idx]
        keep = idx[better]
        qt[keep], T[keep], J[keep], err[keep], cost[keep] = (
            q_new[better], T_new[better], J_new[better], err_new[better], cost_new[better])
        lam[keep] = np.maximum(lam[keep] * 0.3, 1e-6)
        lam[idx[~better]] = np.minimum(lam[idx[~better]] * 10, 1e3)
    pos = np.linalg.norm(err[:, :3], axis=-1)
    ang = np.linalg.norm(err[:, 3:], axis=-1)
    return RefineResult(qt, pos, ang, (pos <= position_tolerance) & (ang <= angular_tolerance), done_iters)


def refine_samples(q: np.ndarray, target: np.ndarray, lm_iterations: int = 10, position_tolerance: float = 1e-4,
                   angular_tolerance: float = np.radians(0.05), use_analytic: bool = True,
                   *, robot: Robot) -> RefineResult:
    """Refine flow samples (N, dof) to target TCP transforms (N, 4, 4) or one (4, 4).

    The robot's closed-form projection with each sample's redundant joint first (exact,
    about 10 ms per 1000 for the Panda), then LM from the original sample for whatever that
    left outside the tolerances; a robot without a closed form gets LM alone.
    """
    q = np.asarray(q, float).reshape(-1, robot.dof)
    T = np.asarray(target, float)
    T = np.broadcast_to(T, (len(q), 4, 4)) if T.ndim == 2 else T
    out = reflect_into(q, robot.lower, robot.upper)
    closed_form = robot.closed_form() if use_analytic else None
    if closed_form is not None:
        out, found = closed_form(T, out)
    else:
        found = np.zeros(len(q), bool)
    pos, ang = pose_errors(robot.tcp_transform(out), T)
    ok = found & (pos <= position_tolerance) & (ang <= angular_tolerance)
    iterations = 0
    if not ok.all():
        rest = np.flatnonzero(~ok)
        lm = refine_configurations(q[rest], T[rest], lm_iterations, position_tolerance, angular_tolerance, robot=robot)
        out[rest], pos[rest], ang[rest] = lm.q, lm.position_error_m, lm.angular_error_rad
        iterations = lm.iterations
    return RefineResult(out, pos, ang, (pos <= position_tolerance) & (ang <= angular_tolerance), iterations)
