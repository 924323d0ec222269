"""The released ball's flight in vacuum: eq. (1) of the paper and its landing distance, eq. (2).

Inputs: the release position x_e, z_e [m] (z from the floor plane z = 0) and velocity xd_e, zd_e [m/s] of the
ball, and gravity g [m/s^2] (the plant's parameter: the caller passes it, there is no default).
Outputs: d [m], the x at which the ball reaches the floor, and the flight's duration t_f [s] (eq. (1) at z = 0).

One formula for the three places that need it: stage 1's NLP and the baseline's (CasADi expressions), the
planned distance of a trajectory and the co-simulated landing (floats and numpy arrays).
"""
from __future__ import annotations

import casadi as ca
import numpy as np


def _sqrt(*args):
    symbolic = any(isinstance(a, (ca.SX, ca.MX, ca.DM)) for a in args)
    return ca.sqrt if symbolic else np.sqrt


def flight_time(z, zd, g):
    """The time from the release to the floor: z + zd t - g t^2 / 2 = 0 of eq. (1), t_f = (zd + sqrt(zd^2 + 2 g z)) / g
    (floats, numpy arrays or CasADi expressions)."""
    return (zd + _sqrt(z, zd, g)(zd**2 + 2 * g * z)) / g


def pitch_distance(x, z, xd, zd, g):
    """Eq. (2): d = x_e + xd_e zd_e / g + xd_e sqrt(zd_e^2 / g^2 + 2 z_e / g).

    Works on floats, numpy arrays and CasADi expressions alike (CasADi's sqrt where any argument is symbolic).
    A release below the floor (z_e < 0) has no flight; the caller decides what that means (NaN for floats
    where the root's argument is negative).
    """
    return x + xd * zd / g + xd * _sqrt(x, z, xd, zd, g)(zd**2 / g**2 + 2 * z / g)
