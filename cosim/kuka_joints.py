"""The paper's planar coordinates <-> the KUKA LWR4+ axis angles (what an FRI client sends to the real arm).

The plan (planner/, trajectory.csv) and the co-simulation work in the paper's coordinates (Fig. 1, eq. (15)):
q1 of A2 from the horizontal, q2 (A3) and q3 (A5) relative, all counter-clockwise in the x-z pitch plane, x
along the pitch. The LWR4+ standard DH table (lwr4plus-facts.md: d = [0.3105, 0, 0.4, 0, 0.39, 0, 0.078] m,
alpha = [pi/2, -pi/2, -pi/2, pi/2, pi/2, -pi/2, 0]) puts the A2 and A5 axes along -y of the base and the A3
axis along +y when the held axes are at zero (A1 = E1 = A4 = A6 = 0, the pitch along the base's +x).
A positive A3 angle therefore turns the forearm clockwise in the pitch plane:

    q1 = q_A2 + 90 deg,   q2 = -q_A3,   q3 = +q_A5

and the same signs hold for velocities and torques (tau_A3 = -tau2; power tau . qd is the same in both).
Other values of the held axes (E1 = 180 deg flips A3 and A5, A4 = 180 deg flips A5) change these signs; this
module is for the zero pose of the held axes, which is what the DH table describes.

Inputs/outputs in radians (angles), rad/s, N.m; arrays of shape (..., 3) in the plan's joint order (A2, A3, A5).
"""
from __future__ import annotations

import numpy as np

HELD_AXES = {"A1": 0.0, "E1": 0.0, "A4": 0.0, "A6": 0.0}   # rad, the held axes this mapping is for
AXES = ("A2", "A3", "A5")                                      # KUKA axis of plan joint 1, 2, 3
SIGNS = np.array([1.0, -1.0, 1.0])                             # d q_paper / d q_kuka per joint
OFFSETS = np.array([np.pi / 2, 0.0, 0.0])                      # q_paper at q_kuka = 0 (arm upright)


def kuka_from_paper(q) -> np.ndarray:
    """KUKA axis angles (A2, A3, A5) [rad] of the paper's joint angles (q1, q2, q3) [rad]."""
    return SIGNS * (np.asarray(q, dtype=float) - OFFSETS)


def paper_from_kuka(q_kuka) -> np.ndarray:
    """The paper's joint angles (q1, q2, q3) [rad] of the KUKA axis angles (A2, A3, A5) [rad]."""
    return SIGNS * np.asarray(q_kuka, dtype=float) + OFFSETS


def kuka_rates(v) -> np.ndarray:
    """Velocities [rad/s] or torques [N.m] of the plan's joints in the KUKA axes' senses (A2, A3, A5)."""
    return SIGNS * np.asarray(v, dtype=float)


def kuka_axis_angles(q) -> np.ndarray:
    """All seven LWR4+ axis angles (A1, A2, E1, A3, A4, A5, A6) [rad] for the paper's (q1, q2, q3), held axes at
    HELD_AXES."""
    a2, a3, a5 = np.moveaxis(kuka_from_paper(q), -1, 0)
    zero = np.zeros_like(a2)
    return np.stack([zero + HELD_AXES["A1"], a2, zero + HELD_AXES["E1"], a3, zero + HELD_AXES["A4"], a5,
                     zero + HELD_AXES["A6"]], axis=-1)
