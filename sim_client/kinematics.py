"""UR5 forward and closed-form inverse kinematics from the standard DH table.

The closed form follows the usual UR derivation (wrist centre -> q1, tool axis
-> q5, q6, then a planar 3R chain for q2..q4); docs/sim.md shows the steps.
All angles are in radians, lengths in metres, poses are 4x4 homogeneous
matrices in the robot base frame.
"""

from __future__ import annotations

import math
from typing import Final

import numpy as np
from numpy.typing import NDArray

D1: Final = 0.089159
A2: Final = -0.425
A3: Final = -0.39225
D4: Final = 0.10915
D5: Final = 0.09465
D6: Final = 0.0823
DH_D: Final = (D1, 0.0, 0.0, D4, D5, D6)
DH_A: Final = (0.0, A2, A3, 0.0, 0.0, 0.0)
DH_ALPHA: Final = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)

#: Tool centre point along the flange z axis (centre of the jaw pads).
TCP_OFFSET: Final = 0.17

#: Joint ranges: the UR5 datasheet's +-360 deg on every joint. The article gives
#: +-180 deg for all but the base, which would stop wrist 3 from following a part's
#: yaw through the half turn (docs/sim.md).
JOINT_LOWER: Final = np.full(6, -2 * math.pi)
JOINT_UPPER: Final = -JOINT_LOWER

Mat = NDArray[np.float64]


def dh_transform(theta: float, d: float, a: float, alpha: float) -> Mat:
    """Standard DH link transform Rz(theta) Tz(d) Tx(a) Rx(alpha)."""
    ct, st = math.cos(theta), math.sin(theta)
    ca, sa = math.cos(alpha), math.sin(alpha)
    return np.array(
        [
            [ct, -st * ca, st * sa, a * ct],
            [st, ct * ca, -ct * sa, a * st],
            [0.0, sa, ca, d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def forward(q: NDArray[np.float64], tcp: bool = True) -> Mat:
    """Flange (or TCP) pose in the base frame for joint angles q."""
    t = np.eye(4)
    for i in range(6):
        t = t @ dh_transform(float(q[i]), DH_D[i], DH_A[i], DH_ALPHA[i])
    if tcp:
        t = t @ _tz(TCP_OFFSET)
    return t


def tcp_positions(qs: NDArray[np.float64]) -> NDArray[np.float64]:
    """TCP positions (n, 3) in the base frame for n joint vectors (n, 6): `forward` in one batch."""
    qs = np.atleast_2d(np.asarray(qs, dtype=np.float64))
    n = len(qs)
    t = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
    for i in range(6):
        ct, st = np.cos(qs[:, i]), np.sin(qs[:, i])
        ca, sa = math.cos(DH_ALPHA[i]), math.sin(DH_ALPHA[i])
        link = np.zeros((n, 4, 4))
        link[:, 0, 0], link[:, 0, 1], link[:, 0, 2], link[:, 0, 3] = ct, -st * ca, st * sa, DH_A[i] * ct
        link[:, 1, 0], link[:, 1, 1], link[:, 1, 2], link[:, 1, 3] = st, ct * ca, -ct * sa, DH_A[i] * st
        link[:, 2, 1], link[:, 2, 2], link[:, 2, 3] = sa, ca, DH_D[i]
        link[:, 3, 3] = 1.0
        t = t @ link
    return t[:, :3, 3] + TCP_OFFSET * t[:, :3, 2]


def _tz(d: float) -> Mat:
    t = np.eye(4)
    t[2, 3] = d
    return t


def jacobian(q: NDArray[np.float64]) -> Mat:
    """Geometric TCP Jacobian (rows: linear velocity, then angular velocity) at q."""
    t = np.eye(4)
    origins = np.zeros((6, 3))
    axes = np.zeros((6, 3))
    for i in range(6):
        origins[i] = t[:3, 3]
        axes[i] = t[:3, 2]
        t = t @ dh_transform(float(q[i]), DH_D[i], DH_A[i], DH_ALPHA[i])
    p_tcp = t[:3, 3] + TCP_OFFSET * t[:3, 2]
    jac = np.zeros((6, 6))
    jac[:3] = np.cross(axes, p_tcp - origins).T
    jac[3:] = axes.T
    return jac


def tool_down_pose(pos: NDArray[np.float64], yaw: float) -> Mat:
    """TCP pose with the tool axis pointing down and the jaw axis at `yaw`."""
    c, s = math.cos(yaw), math.sin(yaw)
    x, y, z = (float(v) for v in pos)
    return np.array([[c, s, 0.0, x], [s, -c, 0.0, y], [0.0, 0.0, -1.0, z], [0.0, 0.0, 0.0, 1.0]])


Branch = tuple[int, int, int]


def inverse_branches(tcp_pose: Mat, only: Branch | None = None) -> list[tuple[Branch, NDArray[np.float64]]]:
    """IK solutions with their branch (shoulder, wrist, elbow) indices, each 0 or 1.

    Scalar arithmetic throughout: this runs several times per control tick.
    """
    t = tcp_pose.tolist()
    xx, xy, xz = t[0][0], t[1][0], t[2][0]
    yx, yy, yz = t[0][1], t[1][1], t[2][1]
    zx, zy, zz = t[0][2], t[1][2], t[2][2]
    # Flange (frame 6) origin, then the wrist centre (frame 5 origin).
    px, py, pz = t[0][3] - TCP_OFFSET * zx, t[1][3] - TCP_OFFSET * zy, t[2][3] - TCP_OFFSET * zz
    wx, wy, wz = px - D6 * zx, py - D6 * zy, pz - D6 * zz
    r = math.hypot(wx, wy)
    if r < abs(D4) + 1e-9:
        return []
    psi = math.atan2(wy, wx)
    phi = math.asin(D4 / r)
    sols: list[tuple[Branch, NDArray[np.float64]]] = []
    for b1, q1 in enumerate((psi + phi, psi + math.pi - phi)):
        if only is not None and b1 != only[0]:
            continue
        s1, c1 = math.sin(q1), math.cos(q1)
        c5 = (px * s1 - py * c1 - D4) / D6
        if abs(c5) > 1.0 + 1e-9:
            continue
        c5 = max(-1.0, min(1.0, c5))
        for b5, q5 in enumerate((math.acos(c5), -math.acos(c5))):
            if only is not None and b5 != only[1]:
                continue
            s5 = math.sin(q5)
            # q6 from the joint-2 axis z1 = (s1, -c1, 0) seen from the flange.
            ux = xx * s1 - xy * c1
            uy = yx * s1 - yy * c1
            q6 = 0.0 if abs(s5) < 1e-9 else math.atan2(-uy / s5, ux / s5)
            s6, c6 = math.sin(q6), math.cos(q6)
            # Joint-5 axis z4 = -s6 x6 - c6 y6; frame 4 origin sits d5 behind the wrist centre.
            z4x, z4y, z4z = -s6 * xx - c6 * yx, -s6 * xy - c6 * yy, -s6 * xz - c6 * yz
            vx, vy, vz = wx - D5 * z4x, wy - D5 * z4y, wz - D5 * z4z - D1
            p14x, p14y = c1 * vx + s1 * vy, vz
            # x4 = c5 c6 x6 - c5 s6 y6 - s5 z6 gives q2 + q3 + q4 in frame 1.
            ax = c5 * c6 * xx - c5 * s6 * yx - s5 * zx
            ay = c5 * c6 * xy - c5 * s6 * yy - s5 * zy
            az = c5 * c6 * xz - c5 * s6 * yz - s5 * zz
            q234 = math.atan2(az, c1 * ax + s1 * ay)
            c3 = (p14x * p14x + p14y * p14y - A2 * A2 - A3 * A3) / (2 * A2 * A3)
            if abs(c3) > 1.0 + 1e-9:
                continue
            c3 = max(-1.0, min(1.0, c3))
            for b3, q3 in enumerate((math.acos(c3), -math.acos(c3))):
                if only is not None and b3 != only[2]:
                    continue
                q2 = math.atan2(p14y, p14x) - math.atan2(A3 * math.sin(q3), A2 + A3 * math.cos(q3))
                q4 = q234 - q2 - q3
                sols.append(((b1, b5, b3), _wrap(np.array([q1, q2, q3, q4, q5, q6]))))
    return sols


def _wrap(q: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.remainder(q + math.pi, 2 * math.pi) - math.pi


def nearest_solution(
    sols: list[NDArray[np.float64]],
    q_ref: NDArray[np.float64],
    weights: NDArray[np.float64] | None = None,
    limits: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None,
) -> NDArray[np.float64] | None:
    """The solution closest to q_ref, unwrapping each joint by 2*pi within its limits."""
    two_pi = 2 * math.pi
    ref = q_ref.tolist()
    w = [1.0] * 6 if weights is None else weights.tolist()
    lo, hi = (
        (JOINT_LOWER.tolist(), JOINT_UPPER.tolist()) if limits is None else (limits[0].tolist(), limits[1].tolist())
    )
    best: list[float] | None = None
    best_cost = math.inf
    for sol in sols:
        q = sol.tolist()
        cost = 0.0
        for j in range(6):
            v = q[j] + two_pi * round((ref[j] - q[j]) / two_pi)
            if v > hi[j]:
                v -= two_pi
            if v < lo[j]:
                v += two_pi
            if not lo[j] <= v <= hi[j]:
                cost = math.inf
                break
            q[j] = v
            cost += w[j] * (v - ref[j]) ** 2
        if cost < best_cost:
            best, best_cost = q, cost
    return None if best is None else np.array(best)


def inverse(
    tcp_pose: Mat,
    q_ref: NDArray[np.float64],
    weights: NDArray[np.float64] | None = None,
    branch: Branch | None = None,
    limits: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None,
) -> NDArray[np.float64] | None:
    """The IK solution nearest to q_ref (on `branch`, within `limits`), or None when out of reach."""
    sols = [q for _, q in inverse_branches(tcp_pose, branch)]
    return nearest_solution(sols, q_ref, weights, limits)


def branch_of(q: NDArray[np.float64]) -> Branch:
    """The IK branch that configuration q lies on."""
    best: Branch = (0, 0, 0)
    best_err = math.inf
    for b, sol in inverse_branches(forward(q)):
        err = float(np.max(np.abs(np.angle(np.exp(1j * (sol - q))))))
        if err < best_err:
            best, best_err = b, err
    return best
