"""Closed-form Panda IK given the redundant joint q7 (after He & Liu, 2021).

He, Y. and Liu, S., "Analytical Inverse Kinematics for Franka Emika Panda - a Geometrical
Solver for 7-DOF Manipulators with Unconventional Design", ICCAR 2021. Fixing q7 removes
the redundancy; what is left has closed-form solutions, derived here from the modified-DH
chain (a3 = 0.0825, a4 = -0.0825, a6 = 0.088, d1 = 0.333, d3 = 0.316, d5 = 0.384):

1. Flange from TCP: T_F = T_tcp Trans_z(-0.1034) Rot_z(pi/4); O7 = O_F - 0.107 z_F.
2. Frame 6 from q7: R6 = R7 Rot_z(-q7) Rot_x(-pi/2), O6 = O7 - 0.088 x6.
3. q4 from the shoulder-wrist distance |O6 - S|, S = (0, 0, 0.333) (all of joints 1-3
   pass through S): |u|^2 + |v|^2 - |O6 - S|^2 = 2 (alpha cos q4 + beta sin q4).
4. q5, q6 from S seen in frame 6, S_6 = R6^T (S - O6) = (c6 P c5 + s6 Q, -s6 P c5 + c6 Q,
   P s5) with P, Q functions of q4 alone.
5. q1, q2, q3: R0_3 = R6 (R3_6)^T is a ZYZ Euler rotation Rot_z(q1) Rot_y(q2) Rot_z(q3).

Up to 2 (q4) x 2 (q5) x 2 (q2) = 8 branches per pose; branches outside the joint limits
are dropped. The result is exact up to round-off wherever the pose is reachable with the
given q7.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from viik.robot import JOINT_LOWER, JOINT_UPPER

__all__ = ["analytic_ik", "reflect_into"]

D1, D3, D5, A3, A6, D_FLANGE, TCP_OFFSET = 0.333, 0.316, 0.384, 0.0825, 0.088, 0.107, 0.1034
# Step 3 constants: u = S - O4, v = O6 - O4 in frame 3.
_U2 = A3**2 + D3**2
_V2 = A3**2 + D5**2
_ALPHA = A3**2 - D3 * D5
_BETA = A3 * D5 + D3 * A3


def analytic_ik(T_tcp: np.ndarray, q7: np.ndarray, branch: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """All closed-form solutions for TCP targets (N, 4, 4) and joint-7 angles (N,).

    Returns (N, 8, 7) joint angles and an (N, 8) mask of the branches that are real and
    within the joint limits. Branch index = 4 i4 + 2 i5 + i2 for the q4, q5 and q2 choices.
    The steps of the module docstring, per target in one compiled loop (numba: about 1.4 us
    per target and q7 on this project's machine, against 2.3 us as numpy expressions).
    ``branch`` (N,): only that branch of each row is solved (the others' mask is False and
    their angles zero, as are those of every branch that does not exist at its q7; the solved
    one's numbers are those of the full solve), for callers
    that draw (q7, branch) pairs: a quarter of the cost.

    Example:
        >>> from viik.robot import PANDA
        >>> T = PANDA.tcp_transform(PANDA.ready[None])
        >>> full, ok = analytic_ik(T, PANDA.ready[None, 6])
        >>> b = int(np.flatnonzero(ok[0])[0])
        >>> one, ok_one = analytic_ik(T, PANDA.ready[None, 6], branch=np.array([b]))
        >>> bool(ok_one[0, b] and ok_one.sum() == 1 and np.array_equal(one[0, b], full[0, b]))
        True
    """
    T = np.ascontiguousarray(np.asarray(T_tcp, float).reshape(-1, 4, 4))
    q7 = np.ascontiguousarray(np.asarray(q7, float).reshape(-1))
    only = np.full(0, -1, np.int64) if branch is None else \
        np.ascontiguousarray(np.broadcast_to(np.asarray(branch, np.int64), (len(T),)))
    return _analytic_ik(T, np.broadcast_to(q7, (len(T),)).copy() if len(q7) != len(T) else q7,
                        JOINT_LOWER.astype(float), JOINT_UPPER.astype(float), only)


@njit(cache=True, nogil=True)
def _wrap(q: float, lo: float, hi: float) -> float:
    """Shift an angle by multiples of 2 pi into [lo, hi] where possible."""
    q = (q + np.pi) % (2 * np.pi) - np.pi
    if q < lo:
        q += 2 * np.pi
    if q > hi:
        q -= 2 * np.pi
    return q


@njit(cache=True, nogil=True)
def _analytic_ik(T: np.ndarray, q7: np.ndarray, lower: np.ndarray, upper: np.ndarray, only: np.ndarray):
    n = T.shape[0]
    every = only.shape[0] == 0
    full = np.zeros((n, 8, 7))
    ok = np.zeros((n, 8), np.bool_)
    radius, phi = np.hypot(_ALPHA, _BETA), np.arctan2(_BETA, _ALPHA)
    c45, s45 = np.cos(np.pi / 4), np.sin(np.pi / 4)
    R7, R6, O6, S6 = np.empty((3, 3)), np.empty((3, 3)), np.empty(3), np.empty(3)
    for t in range(n):
        # 1. R7 = R_tcp Rot_z(pi/4); z7 = z_tcp; O7 = p_tcp - (TCP_OFFSET + D_FLANGE) z_tcp.
        for r in range(3):
            R7[r, 0] = T[t, r, 0] * c45 + T[t, r, 1] * s45
            R7[r, 1] = -T[t, r, 0] * s45 + T[t, r, 1] * c45
            R7[r, 2] = T[t, r, 2]
        # 2. R6 = R7 Rot_z(-q7) Rot_x(-pi/2): columns (c x7 - s y7, -z7, s x7 + c y7) with s = sin(-q7).
        c7, s7 = np.cos(-q7[t]), np.sin(-q7[t])
        for r in range(3):
            xr, yr = R7[r, 0] * c7 + R7[r, 1] * s7, -R7[r, 0] * s7 + R7[r, 1] * c7
            R6[r, 0], R6[r, 1], R6[r, 2] = xr, -R7[r, 2], yr
        for r in range(3):
            O7 = T[t, r, 3] - TCP_OFFSET * T[t, r, 2] - D_FLANGE * R7[r, 2]
            O6[r] = O7 - A6 * R6[r, 0]
        d0, d1, d2 = -O6[0], -O6[1], D1 - O6[2]
        L2 = d0 * d0 + d1 * d1 + d2 * d2
        for r in range(3):
            S6[r] = R6[0, r] * d0 + R6[1, r] * d1 + R6[2, r] * d2
        # 3. q4 from the shoulder-wrist distance.
        c = (_U2 + _V2 - L2) / 2 / radius
        ok4 = abs(c) <= 1
        if not ok4:
            continue    # the wrist is out of the elbow's reach at this q7: no branch (rows stay zero)
        delta = np.arccos(min(max(c, -1.0), 1.0))
        want = -1 if every else only[t]
        for i4 in range(2):
            if want >= 0 and i4 != want >> 2:
                continue
            q4 = _wrap(phi + delta if i4 == 0 else phi - delta, lower[3], upper[3])
            s4, c4 = np.sin(q4), np.cos(q4)
            P = A3 - A3 * c4 - D3 * s4
            Q = A3 * s4 - D3 * c4 - D5
            ratio = S6[2] / (1e-12 if abs(P) < 1e-12 else P)
            ok5 = abs(ratio) <= 1
            if not ok5:
                continue
            a5 = np.arcsin(min(max(ratio, -1.0), 1.0))
            for i5 in range(2):
                if want >= 0 and i5 != (want >> 1) & 1:
                    continue
                q5 = _wrap(a5 if i5 == 0 else np.pi - a5, lower[4], upper[4])
                c5, s5 = np.cos(q5), np.sin(q5)
                q6 = _wrap(np.arctan2(Q, P * c5) - np.arctan2(S6[1], S6[0]), lower[5], upper[5])
                c6, s6 = np.cos(q6), np.sin(q6)
                # 5. M = R0_3 = R6 R3_6^T: its third column and third row (module comment above).
                r00, r01, r02 = c4 * c5 * c6 - s4 * s6, -c4 * c5 * s6 - s4 * c6, c4 * s5
                r10, r11, r12 = s5 * c6, -s5 * s6, -c5
                r20, r21, r22 = s4 * c5 * c6 + c4 * s6, -s4 * c5 * s6 + c4 * c6, s4 * s5
                m02 = R6[0, 0] * r20 + R6[0, 1] * r21 + R6[0, 2] * r22
                m12 = R6[1, 0] * r20 + R6[1, 1] * r21 + R6[1, 2] * r22
                m22 = R6[2, 0] * r20 + R6[2, 1] * r21 + R6[2, 2] * r22
                m20 = R6[2, 0] * r00 + R6[2, 1] * r01 + R6[2, 2] * r02
                m21 = R6[2, 0] * r10 + R6[2, 1] * r11 + R6[2, 2] * r12
                q2p = np.arctan2(np.hypot(m02, m12), m22)
                for i2 in range(2):
                    b = 4 * i4 + 2 * i5 + i2
                    if want >= 0 and b != want:
                        continue
                    if i2 == 0:
                        q1, q2, q3 = np.arctan2(m12, m02), q2p, np.arctan2(m21, -m20)
                    else:
                        q1, q2, q3 = np.arctan2(-m12, -m02), -q2p, np.arctan2(-m21, m20)
                    row = full[t, b]
                    row[0], row[1], row[2], row[3], row[4], row[5], row[6] = q1, q2, q3, q4, q5, q6, q7[t]
                    inside = ok4 and ok5
                    for j in range(7):
                        if row[j] < lower[j] - 1e-9 or row[j] > upper[j] + 1e-9:
                            inside = False
                    ok[t, b] = inside
    return full, ok


def reflect_into(q: np.ndarray, lo: np.ndarray | float, hi: np.ndarray | float) -> np.ndarray:
    """Mirror values at the bounds into [lo, hi] (a triangle wave).

    Unlike clipping, distinct inputs stay distinct: clipping would send every
    out-of-range sample to the same limit value, and with it to the same IK solution.
    """
    span = hi - lo
    u = np.mod(q - lo, 2 * span)
    return lo + np.where(u > span, 2 * span - u, u)
