"""LWR4+ FRI joint-impedance law, the robot side of the controller (paper section IV.A).

Discrete block, sample time h (1 ms, the fastest FRI cycle), zero-order hold on its output.

    tau_cmd = k (q_ref - q_msr) + D(xi) + f_dyn + tau_add,     saturated at +-tau_max

- D(xi) = -d dq_msr, with the published DLR damping design for one joint
  (Albu-Schaeffer 2003; KUKA does not document its own):  d = 2 xi sqrt(k m),
  m the apparent inertia of the joint's drive from the robot's own model
  (`RobotModel`). With k = 0 (the paper's compliant joint) d = 0.
- f_dyn = G(q_msr), the gravity vector of the robot's own model (the only
  dynamics compensation of the mode the paper used).

Inputs (per tick):  JointCommand (q_ref, stiffness k, normalized damping xi, tau_add = the
                    paper's delta_tau), measured q_msr, dq_msr [rad, rad/s]
Output:             tau_cmd [N.m] per joint, after saturation, plus the unsaturated value
Parameters:         tau_max (per joint, from plan.json), the robot model, h
Timing (who applies tau_cmd when) is the master's business: see cosim/loop.py.
"""
from __future__ import annotations

import numpy as np

from .robot_model import RobotModel
from .transport import JointCommand


def damping_coefficient(stiffness: np.ndarray, xi: np.ndarray, inertia: np.ndarray) -> np.ndarray:
    """DLR single-joint damping design d = 2 xi sqrt(k m) [N.m.s/rad]."""
    return 2.0 * xi * np.sqrt(np.maximum(stiffness, 0.0) * inertia)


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
