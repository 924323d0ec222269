"""The ball leaves the plant at the release: the plan's payload parameter set to 0 during the run.

Why: the planner plans the braking after the release on the arm without the ball (planner/braking.py,
`[plant] payload_parameter`, the plant's m_tip: a point mass at the tool point). Kept in the plant, the
ball's mass would brake with the arm, and the co-simulation would check another motion than the one planned.

When: at the first tick at or after the release, by the same rule as the release state that the metrics
report (metrics.release_state): `[run] release = "time"`, the first tick at or after the plan's t_e;
"theta", the first tick after the start where the path variable theta (eq. (16)) of the plant's outputs
reaches theta_e. The ball leaves within the step that ends at that tick: the plant carries it to the
step's end and runs without it from then on. Our planner puts t_e on a sample of its 1 kHz clock
(planner/trajectory.py, plan.json `timing.hold_duration`), so with the 1 ms step of the FRI loop the ball
leaves at t_e itself; a plan whose t_e falls between ticks (another tool's) releases it up to one step late.

How: the parameter is a tunable one (FMI 2.0 CS: set between two steps; FMI 3.0 or 2.0 ME: in Event Mode,
fmu_plant.ModelExchangePlant.set_parameters), checked to be one before the run starts (`check`).

Inputs: the plan's payload (cosim/plan.py `Plan.payload`), the FMU name of its parameter (the config's
[plant] parameter_names mapping), the release rule, the communication step h, and for "theta" a function of
the plant outputs that gives theta. Output: `released_at` (s), None until the release.
"""
from __future__ import annotations

from typing import Callable

import numpy as np


class PayloadRelease:
    """Used by both loops (cosim/loop.py, cosim/fast_loop.py): after each step, `due(tick, outputs)`; when it
    says so, `apply(plant, tick)` once."""

    def __init__(self, fmu_name: str, mass: float, rule: str, t_e: float, h: float,
                 theta_e: float | None = None, theta_of: Callable[[np.ndarray], float] | None = None):
        if rule not in ("time", "theta"):
            raise ValueError(f"release rule must be 'time' or 'theta', got {rule!r}")
        if rule == "theta" and (theta_e is None or theta_of is None):
            raise ValueError("the 'theta' release rule needs theta_e and theta_of")
        self.fmu_name, self.mass, self.rule = fmu_name, float(mass), rule
        self.h, self.theta_e, self.theta_of = float(h), theta_e, theta_of
        # the first tick at or after t_e (a t_e on a tick, to round-off, is that tick)
        self.tick_e = int(np.ceil(t_e / self.h - 1e-9))
        self.released_at: float | None = None

    def check(self, plant) -> None:
        """The plant side can set the parameter during the run (FmuError / ValueError naming it otherwise)."""
        plant.check_tunable([self.fmu_name])

    def due(self, tick: int, outputs: np.ndarray) -> bool:
        """Whether the ball has left by `tick` (the plant outputs there)."""
        if self.released_at is not None:
            return False
        if self.rule == "time":
            return tick >= self.tick_e
        return tick > 0 and self.theta_of(outputs) >= self.theta_e

    def apply(self, plant, tick: int) -> None:
        plant.set_parameters({self.fmu_name: 0.0})
        self.released_at = tick * self.h

    def summary(self) -> dict:
        """metrics.json's `payload`."""
        return {"parameter": self.fmu_name, "mass": self.mass, "rule": self.rule, "released_at_s": self.released_at}
