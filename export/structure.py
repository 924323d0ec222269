"""Structural dependencies of the plant's derivatives and outputs.

Input: a `model.Plant` (xdot = f(x, u, p), y = h(x, u, p) as CasADi SX).
Output: for every derivative and every output, the indices of the states,
inputs and parameters it structurally depends on (the sparsity pattern of
the Jacobians). Both FMUs' <ModelStructure> are written from this one
source, so ME and CS declare identical dependencies.
"""
from __future__ import annotations

from dataclasses import dataclass

import casadi as ca


def _pattern(expr: ca.SX, wrt: ca.SX) -> list[list[int]]:
    rows, cols = ca.jacobian(expr, wrt).sparsity().get_triplet()
    deps: list[list[int]] = [[] for _ in range(expr.numel())]
    for r, c in zip(rows, cols):
        deps[r].append(c)
    return [sorted(d) for d in deps]


@dataclass(frozen=True)
class Dependencies:
    """deps[i] = sorted column indices into x, u or p for row i of xdot or y."""

    xdot_x: list[list[int]]
    xdot_u: list[list[int]]
    xdot_p: list[list[int]]
    y_x: list[list[int]]
    y_u: list[list[int]]
    y_p: list[list[int]]


def dependencies(plant) -> Dependencies:
    return Dependencies(
        xdot_x=_pattern(plant.xdot, plant.x),
        xdot_u=_pattern(plant.xdot, plant.u),
        xdot_p=_pattern(plant.xdot, plant.p),
        y_x=_pattern(plant.y, plant.x),
        y_u=_pattern(plant.y, plant.u),
        y_p=_pattern(plant.y, plant.p),
    )
