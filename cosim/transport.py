"""Controller <-> plant exchange, one 1 kHz tick at a time.

The co-simulation master has two sides that talk only through a `Transport`:

- the plant side (robot: plant FMU, sensors) publishes a `JointStatus` each tick;
- the controller side (the FRI client: the planned references and the
  joint-impedance command of section IV.A of the paper) answers with a
  `JointCommand`.

A transport delivers each message or reports it lost (`None`), in which case
the receiver holds the last message it got, as FRI does. `DirectTransport`
(the default, `none` in configs) is a function call; the CAN transports of
`cosim/can_bus.py` put the same messages on a python-can bus as DBC frames.

Inputs/outputs of a transport:
    exchange_status(tick, t, JointStatus)   -> JointStatus | None  (at the controller)
    exchange_command(tick, t, JointCommand) -> JointCommand | None (at the plant)
    stats() -> dict with frames_sent, frames_lost, frames_late, frames_rejected
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class JointStatus:
    """Measured joint data for n joints, as the robot reports them (plant side -> controller)."""

    seq: int
    q_msr: np.ndarray  # link-side joint angles [rad]
    dq_msr: np.ndarray  # link-side joint velocities [rad/s]
    tau_msr: np.ndarray  # measured joint torques (spring torque at an elastic joint) [N.m]


@dataclass
class JointCommand:
    """FRI joint-impedance command for n joints (controller -> plant side)."""

    seq: int
    q_ref: np.ndarray  # reference joint angles [rad]
    stiffness: np.ndarray  # joint stiffness k_j [N.m/rad]
    damping: np.ndarray  # normalized damping ratio xi [-]
    tau_add: np.ndarray  # additional torque tau_FRI (delta_tau of the paper) [N.m]


@dataclass
class DirectTransport:
    """No bus: messages are handed over as they are (the fastest transport)."""

    counters: dict = field(default_factory=lambda: dict(frames_sent=0, frames_lost=0, frames_late=0, frames_rejected=0))

    def exchange_status(self, tick: int, t: float, status: JointStatus) -> JointStatus | None:
        self.counters["frames_sent"] += 1
        return status

    def exchange_command(self, tick: int, t: float, command: JointCommand) -> JointCommand | None:
        self.counters["frames_sent"] += 1
        return command

    def stats(self) -> dict:
        return dict(self.counters)

    def close(self) -> None:
        pass
