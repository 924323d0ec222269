"""Bernstein basis of eq. (12): phi(s) = sum_k a_k C(N,k) s^k (1-s)^(N-k), s in [0, 1].

`basis(N, s)` returns the basis values and their first and second derivatives in s at the
points `s` (numpy arrays, shape (len(s), N+1)); phi = B @ a, phi' = dB @ a / (theta_e - theta_0).
"""
from __future__ import annotations

from math import comb

import numpy as np


def basis(N: int, s: np.ndarray):
    s = np.atleast_1d(np.asarray(s, dtype=float))
    k = np.arange(N + 1)
    C = np.array([comb(N, j) for j in k], dtype=float)

    def b(n, x):
        if n < 0:
            return np.zeros((len(x), N + 1))
        out = np.zeros((len(x), N + 1))
        Cn = np.array([comb(n, j) for j in range(n + 1)], dtype=float)
        out[:, : n + 1] = Cn * x[:, None] ** np.arange(n + 1) * (1 - x[:, None]) ** (n - np.arange(n + 1))
        return out

    B0 = C * s[:, None] ** k * (1 - s[:, None]) ** (N - k)
    # derivative of a Bezier curve: N * sum (a_{k+1} - a_k) b_{k,N-1}
    b1 = b(N - 1, s)
    D1 = np.zeros((len(s), N + 1))
    for j in range(N):
        D1[:, j + 1] += N * b1[:, j]
        D1[:, j] -= N * b1[:, j]
    b2 = b(N - 2, s)
    D2 = np.zeros((len(s), N + 1))
    for j in range(N - 1):
        c = N * (N - 1) * b2[:, j]
        D2[:, j + 2] += c
        D2[:, j + 1] -= 2 * c
        D2[:, j] += c
    return B0, D1, D2
