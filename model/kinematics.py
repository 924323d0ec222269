"""The planar chain's points from the plant's own outputs (eq. (15), Fig. 1), with no link length, name or count
typed anywhere: the co-simulation's path variable and arm (cosim/plan.py ChainKinematics) and the planner's link
angles. The planner builds its joint points by the same rule on its own symbols (planner/dynamics.py says why).

Input: a `model.Plant` whose outputs include the ball holder's position `x`, `z` (eq. (15)).
Outputs:
- `link_positions(plant)`: the link angles, the positions that x, z depend on, in the plant's order (the other
  positions are motor angles of elastic joints, which the kinematics do not see);
- `tool_point(plant)`: CasADi Function (q, p) -> (x, z), q the link angles in that order, p the parameter vector;
- `chain_points(plant)`: CasADi Function (q, p) -> 2 x (n + 1) points in the x-z plane, the joints 1..n and the
  tool point (the co-simulation's figures, Fig. 3).

Joint j is the centre of the circle that the tool point traces when q_j turns, i.e. the mean of the tool points at
q_j and q_j + pi: this holds where q_j rotates the distal links about joint j (a chain of relative angles, as
eq. (15)'s); the planner checks it of its plant (planner/dynamics.py).
"""
from __future__ import annotations

import casadi as ca

TOOL_OUTPUTS = ("x", "z")


class KinematicsError(ValueError):
    """A plant without the ball holder's position among its outputs."""


def _tool(plant) -> ca.SX:
    names = plant.output_names
    missing = [o for o in TOOL_OUTPUTS if o not in names]
    if missing:
        raise KinematicsError(f"plant {plant.name} has no output {' or '.join(repr(o) for o in missing)} of the "
                              "ball holder's position (eq. (15))")
    return ca.vertcat(*[plant.y[names.index(o)] for o in TOOL_OUTPUTS])


def link_positions(plant) -> list[str]:
    """The positions that the tool point x, z depends on, in the plant's order: the link angles."""
    tool = _tool(plant)
    return [n for n in plant.positions if ca.depends_on(tool, plant.x[plant.state_index(n)])]


def tool_point(plant) -> ca.Function:
    """(q, p) -> (x, z) of the plant's outputs at the link angles q (inputs 0). The other states are symbols that
    x, z do not depend on (a Function of q and p alone could not be built otherwise): zeros in their place would
    let CasADi simplify the graph another way, and the planner's plans moved by round-off."""
    links = link_positions(plant)
    q = ca.SX.sym("q", len(links))
    p = ca.SX.sym("p", plant.p.numel())
    xs = ca.SX.sym("other_states", plant.x.numel())
    for i, name in enumerate(links):
        xs[plant.state_index(name)] = q[i]
    y = plant.output(xs, ca.DM.zeros(len(plant.input_names)), p)
    names = plant.output_names
    return ca.Function("tool_point", [q, p], [ca.vertcat(*[y[names.index(o)] for o in TOOL_OUTPUTS])], ["q", "p"],
                       ["xz"])


def chain_points(plant) -> ca.Function:
    """(q, p) -> 2 x (n + 1): joint j the mean of the tool points at q_j and q_j + pi (the module docstring), then
    the tool point."""
    tool = tool_point(plant)
    q = ca.SX.sym("q", tool.size1_in(0))
    p = ca.SX.sym("p", tool.size1_in(1))
    at_q = tool(q, p)
    pts = []
    for j in range(q.numel()):
        q_pi = ca.vertcat(*[q[k] if k != j else q[k] + ca.pi for k in range(q.numel())])
        pts.append((at_q + tool(q_pi, p)) / 2)
    pts.append(at_q)
    return ca.Function("chain_points", [q, p], [ca.horzcat(*pts)], ["q", "p"], ["points"])
