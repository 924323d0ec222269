"""Joint sensors of the plant side: encoder quantisation and noise (the realistic scenario).

Inputs (per tick k): true link angles q (n,) and velocities dq (n,) from the plant outputs.
Outputs: q_msr = resolution * floor((q + n_q) / resolution + 1/2), dq_msr = dq + n_dq, with
n_q ~ N(0, encoder_noise^2), n_dq ~ N(0, velocity_noise^2) drawn up front from a seeded
PCG64 stream (so a run is reproducible and the per-tick work is two array reads).
Parameters: encoder_resolution [rad/count] (0 = ideal), encoder_noise [rad], velocity_noise
[rad/s], seed, number of ticks, number of joints.
"""
from __future__ import annotations

import numpy as np


class JointSensors:
    def __init__(self, n_joints: int, n_ticks: int, resolution: float = 0.0, noise: float = 0.0,
                 velocity_noise: float = 0.0, seed: int = 0):
        rng = np.random.default_rng([seed, 1])  # stream 1 of the scenario seed: sensors
        self.resolution = float(resolution)
        self.ideal = resolution == 0.0 and noise == 0.0 and velocity_noise == 0.0
        self._nq = rng.normal(0.0, noise, (n_ticks, n_joints)) if noise > 0 else np.zeros((n_ticks, n_joints))
        self._ndq = (rng.normal(0.0, velocity_noise, (n_ticks, n_joints)) if velocity_noise > 0
                     else np.zeros((n_ticks, n_joints)))

    def measure(self, k: int, q: np.ndarray, dq: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.ideal:
            return q.copy(), dq.copy()
        qm = q + self._nq[k]
        if self.resolution > 0:
            qm = np.floor(qm / self.resolution + 0.5) * self.resolution  # nearest count
        return qm, dq + self._ndq[k]
