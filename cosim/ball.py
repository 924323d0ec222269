"""Ball flight after the release: eq. (1) in vacuum, optionally with quadratic air drag, to the floor z = 0.

Inputs: release state x_e, z_e [m], xd_e, zd_e [m/s] (ball = point mass, the
end-effector state at release, eq. (15)); g [m/s^2]; drag parameters (mass,
radius, drag coefficient, air density).
Outputs: landing distance d [m] from the world origin (eq. (2) in vacuum) and
the sampled flight path (t, x, z).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_ivp

from model.ballistics import flight_time, pitch_distance


def vacuum_distance(x, z, xd, zd, g) -> float:
    """Eq. (2) (model.ballistics, the planner's formula) for a release above the floor."""
    if z < 0:
        raise ValueError(f"release height z_e = {z} m is below the floor")
    return float(pitch_distance(x, z, xd, zd, g))


@dataclass
class Flight:
    distance: float
    t: np.ndarray
    x: np.ndarray
    z: np.ndarray
    below_floor: bool = False  # released under the floor plane: no flight, d = x_e


def fly(x, z, xd, zd, g, drag: dict | None = None, samples: int = 200) -> Flight:
    """Flight to z = 0. `drag` = {mass, radius, drag_coefficient, air_density} or None for eq. (1).

    A release below the floor (a degraded swing that ends too low) gives no flight: d = x_e, flagged.
    """
    if z < 0:
        return Flight(float(x), np.zeros(1), np.array([x]), np.array([z]), below_floor=True)
    if not drag:
        d = vacuum_distance(x, z, xd, zd, g)
        t_land = float(flight_time(z, zd, g))
        t = np.linspace(0.0, t_land, samples)
        return Flight(d, t, x + xd * t, z + zd * t - 0.5 * g * t**2)
    area = math.pi * drag["radius"] ** 2
    c = 0.5 * drag["air_density"] * drag["drag_coefficient"] * area / drag["mass"]  # 1/m

    def rhs(_t, s):
        v = math.hypot(s[2], s[3])
        return [s[2], s[3], -c * v * s[2], -g - c * v * s[3]]

    def floor(_t, s):
        return s[1]

    floor.terminal, floor.direction = True, -1
    t_max = 10.0 * (abs(zd) + math.sqrt(zd**2 + 2 * g * max(z, 0.0))) / g + 1.0
    sol = solve_ivp(rhs, (0.0, t_max), [x, z, xd, zd], events=floor, rtol=1e-10, atol=1e-12, dense_output=True)
    if not sol.t_events[0].size:
        raise RuntimeError("the ball did not reach the floor")
    t_land = float(sol.t_events[0][0])
    t = np.linspace(0.0, t_land, samples)
    s = sol.sol(t)
    return Flight(float(sol.y_events[0][0][0]), t, s[0], s[1])
