"""The FRI client that plays the planned pitch: the controller side (paper section IV.A).

Discrete block, sample time h = 1 ms. Each tick it receives the robot's JointStatus (or
nothing, then it reuses the last one) and sends a JointCommand for the robot's
joint-impedance law (cosim/impedance_controller.py):

- rigid joint i:      q_ref = q_plan(t_k), k_i ([controller] stiffness, 2000 N.m/rad), xi_i, and the feed-forward
                      tau_add = tau_plan(t_k + lookahead) - G_i(q_msr) + d_i dq_plan(t_k),
                      so that the robot applies tau_plan + k (q_ref - q) + d (dq_ref - dq):
                      PD on the tracking error plus the planned torque. Without it (feedforward
                      = false) tau_add = 0 and the joint is a pure spring-damper to the reference
                      (it lags by tau_plan / k, far more than 0.5 deg on this pitch).
- compliant joint j:  k_j = 0 and tau_add = -D_j(xi) - G_j(q_msr) + tau_c(t_k + lookahead)
                      (the paper's 'pure torque' mode), so the robot applies the planned torque tau_c.
D(xi) = -d dq_msr with the same damping design as the robot (d = 2 xi sqrt(k m), zero at k = 0).
The feed-forward torque is sampled `lookahead_ticks` ahead (by default [controller] delay_ticks + 0.5 = 1.5: the known
one-tick delay plus half a zero-order-hold step), which centres each held torque on the interval it acts on.

After `hold_after` the reference is a hold of the planned pose there: q_ref = q_plan(hold_after), dq_ref = 0, and
the feed-forward torque the static gravity torque G(q_ref) of that pose, by `hold_model` (the robot model after
the release: without the ball where it left the plant, cosim/payload_release.py). `hold_after` is the end of the plan's
braking segment (braking.csv: the arm at rest, planner/braking.py), or, without one, the end of the release window:
then the hold is what the client commands after the throw, not a planned motion.

The compliant joint in the hold after a planned braking (`hold_compliant`): with stiffness 0 and the static torque
fed forward, its motor was under a constant torque, and the wrist drifted away from the hold (0.20 deg after 3 s
of hold, 39 deg 10 s after the release on the default plan): a PD on the link angle alone cannot hold it either (through the spring
the closed loop J I/Ks s^4 + (J + I) s^2 + d s + k has no s^3 term). So the client holds the motor angle instead,
told from the measured link angle and spring torque (FRI's measured joint torque), delta = q_msr + tau_msr / Ks:
                      tau_add += Ks (delta_hold - delta) - d (dq_msr + dtau_msr/dt / Ks),
with delta_hold the motor angle so measured at the hold's first tick (where the wrist is: pulling a wrist that
friction left 51 deg behind the plan back to it, in the realistic scenario, exceeded the torque limits 98
times), Ks the controller's model of the spring (RobotModel.spring_stiffness), d = 2 xi sqrt(Ks J) with the
motor's inertia J and the joint's damping ratio, and dtau_msr/dt the difference of the last two measurements over
the ticks between them (0 when a status is lost). A PD on the motor with the static torque fed forward holds an elastic joint (Tomei
1991). Without a planned braking the arm reaches the hold at speed, and the compliant joint stays in pure torque
mode there: catching it is a braking, not a hold.

Inputs:  tick k, JointStatus (q_msr, dq_msr, tau_msr) or None
Output:  JointCommand (q_ref, stiffness, damping, tau_add)
Parameters: the plan (t, q, dq, tau), stiffness, damping_ratio, compliant mask, feedforward,
            lookahead_ticks, h, hold_after, the robot model (gravity, inertias) and the one of the hold,
            hold_compliant (the compliant joints' hold above).
"""
from __future__ import annotations

import numpy as np

from .impedance_controller import damping_coefficient
from .robot_model import RobotModel
from .transport import JointCommand, JointStatus


def sample(t_plan: np.ndarray, values: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Linear interpolation of each column of `values` at times t, held at the ends."""
    return np.column_stack([np.interp(t, t_plan, values[:, i]) for i in range(values.shape[1])])


def measured_torque_rate(last: JointStatus | None, status: JointStatus, h: float) -> np.ndarray:
    """d tau_msr / dt between the last status received and this one, over the ticks between their measurements
    (seq, the tick each was measured at; h the tick): after a lost status the last one is two or more ticks old,
    and dividing by one tick had doubled the rate. 0 without an earlier status (or a repeated one)."""
    gap = status.seq - last.seq if last is not None else 0
    return (status.tau_msr - last.tau_msr) / (gap * h) if gap > 0 else np.zeros_like(status.tau_msr, dtype=float)


class PitchClient:
    def __init__(self, model: RobotModel, t_plan, q_plan, dq_plan, tau_plan, n_ticks: int, h: float,
                 stiffness, damping_ratio, compliant, feedforward: bool = True, lookahead_ticks: float = 1.5,
                 hold_after: float | None = None, hold_model: RobotModel | None = None, hold_compliant: bool = False):
        self.model = model
        self.hold_model = hold_model if hold_model is not None else model
        self.t_plan, self.hold_after, self.h = np.asarray(t_plan, dtype=float), hold_after, float(h)
        self.q_hold = None if hold_after is None else sample(self.t_plan, q_plan, np.array([hold_after]))[0]
        t = np.arange(n_ticks) * h
        self.q_ref, self.dq_ref = self.reference(q_plan, dq_plan, t)
        self.tau_ref = self.torque_reference(tau_plan, t, lookahead_ticks * h)
        self.stiffness = np.asarray(stiffness, dtype=float)
        self.damping = np.asarray(damping_ratio, dtype=float)
        self.compliant = np.asarray(compliant, dtype=bool)
        self.rigid = ~self.compliant
        self.feedforward = bool(feedforward)
        self.holding = t > hold_after if hold_after is not None else np.zeros(n_ticks, dtype=bool)
        self.hold_gains = self._hold_gains() if hold_compliant and hold_after is not None else None
        self._last_status: JointStatus | None = None
        self._motor_hold_angle = None       # delta_hold, from the hold's first tick on

    def _hold_gains(self):
        """(mask, Ks, d) of the compliant joints' motor hold (module doc): the joints that are compliant and
        elastic in the hold model, its spring Ks and the damping 2 xi sqrt(Ks J) with the motor's inertia J."""
        q = self.q_hold.copy()
        ks = self.hold_model.spring_stiffness(q)
        inertia = self.hold_model.evaluate(q)[1]
        mask = self.compliant & (ks > 0)
        return mask, np.where(mask, ks, 1.0), np.where(mask, damping_coefficient(ks, self.damping, inertia), 0.0)

    def motor_hold(self, k: int, status: JointStatus, tau_rate: np.ndarray) -> np.ndarray:
        """The compliant joints' hold torque at tick k (module doc), 0 at the other joints and before the hold."""
        if self.hold_gains is None or not self.holding[k]:
            return np.zeros(len(self.compliant))
        mask, ks, d = self.hold_gains
        delta = status.q_msr + status.tau_msr / ks
        if self._motor_hold_angle is None:
            self._motor_hold_angle = delta
        u = ks * (self._motor_hold_angle - delta) - d * (status.dq_msr + tau_rate / ks)
        return np.where(mask, u, 0.0)

    def reference(self, values: np.ndarray, rates: np.ndarray, t: np.ndarray):
        """Planned values (positions) and their rates at the times t: the plan's, and after `hold_after` the
        values at hold_after, at rest (the hold)."""
        v, r = sample(self.t_plan, values, t), sample(self.t_plan, rates, t)
        if self.hold_after is not None:
            after = t > self.hold_after
            v[after] = sample(self.t_plan, values, np.array([self.hold_after]))[0]
            r[after] = 0.0
        return v, r

    def torque_reference(self, tau: np.ndarray, t: np.ndarray, lookahead: float = 0.0) -> np.ndarray:
        """Planned torques sampled `lookahead` s after the times t; after `hold_after` the hold's feed-forward
        G(q_hold), each joint's static torque there (the compliant joint's motor holds its spring's, which is its
        link's gravity torque)."""
        out = sample(self.t_plan, tau, t + lookahead)
        if self.hold_after is not None and np.any(t > self.hold_after):
            out[t > self.hold_after] = self.hold_model.evaluate(self.q_hold.copy())[0]
        return out

    def command(self, k: int, status: JointStatus | None) -> JointCommand:
        if status is None:      # lost: the last one again, and no change of the measured torques
            status, tau_rate = self._last_status, np.zeros(len(self.compliant))
        else:
            tau_rate = measured_torque_rate(self._last_status, status, self.h)
            self._last_status = status
        gravity, inertia = self.model.evaluate(status.q_msr)
        d = damping_coefficient(self.stiffness, self.damping, inertia)
        tau_c = self.tau_ref[k]
        # compliant joints: tau_add = -D(xi) - G(q_msr) + tau_c with D(xi) = -d dq_msr
        tau_add = d * status.dq_msr - gravity + tau_c
        if self.feedforward:
            rigid_add = tau_c - gravity + d * self.dq_ref[k]
        else:
            rigid_add = np.zeros_like(tau_c)
        tau_add = np.where(self.rigid, rigid_add, tau_add) + self.motor_hold(k, status, tau_rate)
        return JointCommand(seq=k, q_ref=self.q_ref[k], stiffness=self.stiffness, damping=self.damping, tau_add=tau_add)
