"""LWR4+ FRI joint-impedance law, the robot side of the controller (paper section IV.A).

Discrete block, sample time h (1 ms, the fastest FRI cycle), zero-order hold on its output.

    tau_cmd = k (q_ref - q_msr) + D(xi) + f_dyn + tau_add,     saturated at +-tau_max

- D(xi) = -d dq_msr, with the published DLR damping design in a decoupled, joint-by-joint form
  (Albu-Schaeffer 2003 factorise the whole mass matrix; KUKA does not document its own):  d = 2 xi sqrt(k m),
  m the apparent inertia of the joint's drive from the robot's own model
  (`RobotModel`). With k = 0 (the paper's compliant joint) d = 0.
- f_dyn = G(q_msr), the gravity vector of the robot's own model (the only
  dynamics compensation of the mode the paper used).

Inputs (per tick):  JointCommand (q_ref, stiffness k, normalized damping xi, tau_add = the
                    paper's delta_tau), measured q_msr, dq_msr [rad, rad/s]
Output:             tau_cmd [N.m] per joint, after saturation, plus the unsaturated value
Parameters:         tau_max (per joint, from plan.json), the robot model, h
Timing (who applies tau_cmd when) is the master's business: see cosim/loop.py.
A command that is not finite is not saturated but stops the run (`TorqueCommandNotFinite`, raised by the loops).
"""
from __future__ import annotations

import numpy as np

from .robot_model import RobotModel
from .transport import JointCommand


def damping_coefficient(stiffness: np.ndarray, xi: np.ndarray, inertia: np.ndarray) -> np.ndarray:
    """DLR single-joint damping design d = 2 xi sqrt(k m) [N.m.s/rad]."""
    return 2.0 * xi * np.sqrt(np.maximum(stiffness, 0.0) * inertia)


class TorqueCommandNotFinite(RuntimeError):
    """The law's torque command is NaN or infinite (a robot model or a plan gone wrong): the run stops at that
    tick, before the command is applied. Why: saturating it would not help; C's fmin/fmax (the compiled tick)
    turn a NaN into -tau_max, a full torque on a real arm, and the FMUs refuse a NaN input and keep the last."""


def non_finite_command(raw: np.ndarray, t: float) -> TorqueCommandNotFinite:
    """The error for torque command `raw` computed at time t, naming its joints."""
    joints = [int(i) + 1 for i in np.flatnonzero(~np.isfinite(raw))]
    return TorqueCommandNotFinite(
        f"the controller's torque command of joint {', '.join(map(str, joints))} is not finite at t = {t:.4f} s "
        f"(tau_raw = {np.asarray(raw).tolist()} N m), so the run stops before applying it: check the controller's "
        "robot model (cosim [controller] and the plant's parameters) and the plan's torques (trajectory.csv)")


class JointImpedanceLaw:
    """tau_cmd = k (q_ref - q_msr) - d(xi) dq_msr + G(q_msr) + tau_add, saturated (module docstring)."""

    def __init__(self, model: RobotModel, tau_max: np.ndarray):
        self.model = model
        self.tau_max = np.asarray(tau_max, dtype=float)
        if np.any(self.tau_max <= 0):
            raise ValueError(f"torque limits must be positive, got {self.tau_max}")

    def torque(self, cmd: JointCommand, q_msr: np.ndarray, dq_msr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        gravity, inertia = self.model.evaluate(q_msr)
        d = damping_coefficient(cmd.stiffness, cmd.damping, inertia)
        raw = cmd.stiffness * (cmd.q_ref - q_msr) - d * dq_msr + gravity + cmd.tau_add
        return np.clip(raw, -self.tau_max, self.tau_max), raw
