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

`fri_reference_table` is what a run's FRI client commanded as its reference, in these axes (the run folder's
fri_reference.csv where the config's [controller] kuka_axes names them and the run passed its checks;
`mapping_problem` refuses, before the run, a plant whose joints are not where the DH chain puts them): for an FRI
client of the real arm.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

ALL_AXES = ("A1", "A2", "E1", "A3", "A4", "A5", "A6")         # the LWR4+'s axes in their chain order
HELD_AXES = {"A1": 0.0, "E1": 0.0, "A4": 0.0, "A6": 0.0}   # rad, the held axes this mapping is for
AXES = ("A2", "A3", "A5")                                      # KUKA axis of plan joint 1, 2, 3
SIGNS = np.array([1.0, -1.0, 1.0])                             # d q_paper / d q_kuka per joint
OFFSETS = np.array([np.pi / 2, 0.0, 0.0])                      # q_paper at q_kuka = 0 (arm upright)


# the LWR4+ standard DH table (lwr4plus-facts.md; a = 0): the chain the mapping is for
DH_D = (0.3105, 0.0, 0.4, 0.0, 0.39, 0.0, 0.078)                                      # m
DH_ALPHA = (np.pi / 2, -np.pi / 2, -np.pi / 2, np.pi / 2, np.pi / 2, -np.pi / 2, 0.0)  # rad


def dh_origins(axes7) -> np.ndarray:
    """(7, 3): the origins of the DH frames 1..7 in the base frame at the seven axis angles ALL_AXES (standard DH):
    A2's at 2 (index 1), the elbow A3's at 3, the wrist A5's at 5, the flange at 7."""
    T = np.eye(4)
    out = []
    for th, d, al in zip(axes7, DH_D, DH_ALPHA):
        ct, st, ca, sa = np.cos(th), np.sin(th), np.cos(al), np.sin(al)
        T = T @ np.array([[ct, -st * ca, st * sa, 0.0], [st, ct * ca, -ct * sa, 0.0], [0.0, sa, ca, d],
                          [0.0, 0.0, 0.0, 1.0]])
        out.append(T[:3, 3].copy())
    return np.array(out)


def mapping_problem(points, q) -> str | None:
    """None if a plant's joints are where the LWR4+ DH chain puts A3 and A5 at the mapped axis angles, for each
    row of q (the plan's joint angles) and its joints `points` ((N, n + 1, 2): x, z of joints 1..n and the tool
    point, cosim/plan.py ChainKinematics.all_points); else what differs. A model of another arm, or of this one in
    other coordinates, would get a reference in the KUKA axes that drives the real arm elsewhere."""
    q = np.atleast_2d(np.asarray(q, dtype=float))
    if q.shape[1] != len(AXES):
        return f"the plan has {q.shape[1]} joints, the mapping {len(AXES)} ({', '.join(AXES)})"
    for k in range(q.shape[0]):
        origins = dh_origins(kuka_axis_angles(q[k]))
        for j, (axis, frame) in enumerate((("A3", 2), ("A5", 4)), start=1):
            dh = origins[frame][[0, 2]]
            off = float(np.hypot(*(np.asarray(points[k][j]) - dh)))
            if off > 1e-6:
                return (f"at the plan's joint angles {np.round(q[k], 4).tolist()} rad its joint {j + 1} is at x, z = "
                        f"{np.round(points[k][j], 4).tolist()} m, the LWR4+ DH chain's {axis} at "
                        f"{np.round(dh, 4).tolist()} m ({off:.3g} m off)")
    return None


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


def fri_reference_table(t, q_ref, dq_ref, tau_ref, holding, stiffness, damping_ratio, compliant) -> pd.DataFrame:
    """The reference an FRI client of the real arm plays, in its axes: one row per 1 kHz tick t_k of the client's
    own reference (cosim/pitch_client.py PitchClient: q_ref, dq_ref of the plan or the hold at t_k, tau_ref the
    planned torque `lookahead_ticks` ahead), converted by the mapping above:
    - `q_<axis>` [rad] for the seven axes ALL_AXES (the held ones at HELD_AXES), `dq_<axis>` [rad/s] and
      `tau_ff_<axis>` [N.m] for A2, A3, A5 (the torque the client feeds forward, tau_c of the paper's IV.A: the
      planned torque, plus the friction compensation of the run's scenario where it has one; the FRI added torque
      is computed from it and the measured state online: tau_ff - G(q_msr) + d dq_ref on a rigid joint,
      -D(xi) - G(q_msr) + tau_ff on the compliant one);
    - `stiffness_<axis>` [N.m/rad] and `damping_<axis>` (the normalised xi) of the joint impedance mode, from the
      run's [controller]; `compliant_<axis>` 1 where the joint is in the paper's pure torque mode;
    - `hold`: 1 from the tick the client holds the pose after the planned braking (a compliant joint's motor is then
      held from its measured spring torque: pitch_client.py), 0 before.
    Inputs are in the plan's joint order, shape (N, 3) per tick (stiffness, damping_ratio, compliant: (3,))."""
    q = kuka_axis_angles(q_ref)
    cols = {"t": np.asarray(t, dtype=float)}
    cols.update({f"q_{a}": q[:, i] for i, a in enumerate(ALL_AXES)})
    dq, tau = kuka_rates(dq_ref) + 0.0, kuka_rates(tau_ref) + 0.0      # + 0.0: no -0 of a sign flip
    for j, a in enumerate(AXES):
        cols[f"dq_{a}"], cols[f"tau_ff_{a}"] = dq[:, j], tau[:, j]
    for j, a in enumerate(AXES):
        cols[f"stiffness_{a}"] = np.full(len(cols["t"]), float(stiffness[j]))
        cols[f"damping_{a}"] = np.full(len(cols["t"]), float(damping_ratio[j]))
        cols[f"compliant_{a}"] = np.full(len(cols["t"]), int(bool(compliant[j])))
    cols["hold"] = np.asarray(holding, dtype=int)
    return pd.DataFrame(cols)
