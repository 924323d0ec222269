"""Bernstein basis of eq. (12): phi(s) = sum_k a_k C(N,k) s^k (1-s)^(N-k), s in [0, 1].

- `bernstein(N, s)`: the N + 1 basis polynomials at a CasADi symbol s (a column), for the VHC of the swing
  (stage2, eq. (12), (17)) and the time-domain Bezier of the onset, charging and braking segments (charging.py);
  their derivatives are CasADi's, not a second hand-written formula;
- `basis(N, s)`: the same at numeric points (shape (len(s), N+1)), phi = B @ a: the least-squares fit of a
  guessed motor path to Bezier coefficients (stage2).
"""
from __future__ import annotations

from math import comb

import numpy as np


def bernstein(N: int, s):
    """The Bernstein polynomials b_{k,N}(s), k = 0..N, of a CasADi expression s, as a column."""
    import casadi as ca

    return ca.vertcat(*[comb(N, k) * s**k * (1 - s) ** (N - k) for k in range(N + 1)])


def basis(N: int, s: np.ndarray) -> np.ndarray:
    s = np.atleast_1d(np.asarray(s, dtype=float))
    k = np.arange(N + 1)
    C = np.array([comb(N, j) for j in k], dtype=float)
    return C * s[:, None] ** k * (1 - s[:, None]) ** (N - k)
