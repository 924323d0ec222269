"""The controller's internal robot model: gravity vector and joint inertias from the CasADi plant.

This is what the LWR4+ controller knows about its own arm (KUKA's
`GetCurrentGravityVector` and the mass matrix of FRI's measured data), built
from the same Modelica-derived `Plant` the planner uses (model/plant.py), never
read back from the FMU under test.

Inputs:  q_link (n,)  measured link-side joint angles [rad], one per actuated joint
Outputs: gravity (n,) holding torques G(q) at the motors [N.m]: the inputs u that keep the
                      arm at rest at q (eq. (5)/(6) with qd = qdd = 0; an elastic joint's
                      motor angle is solved with them, so its spring carries the load)
         inertia (n,) apparent inertia 1/(M^-1)_jj of the coordinate each input drives
                      [kg.m^2] (link plus reflected rotor inertia at a rigid joint, the
                      motor inertia J at an elastic one), for the damping design
         spring_stiffness (n,) the spring Ks of an elastic joint as its motor feels it
                      [N.m/rad], 0 at a rigid one (`RobotModel.spring_stiffness`)
Parameters: plant, its parameter overrides (e.g. the planner's wrist.Ks), the names of
            the link coordinates and of the motor coordinates of elastic joints.

`friction_compensation`: the torques that cancel the friction the controller knows of along a planned
motion (a scenario's `friction_compensation`, fed forward by the FRI client), also from the plant's equations.
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from .native import FastFunction


class RobotModelError(ValueError):
    pass


def build_robot_functions(plant, parameters: dict[str, float], link_positions: list[str],
                          drive_positions: list[str]) -> ca.Function:
    """CasADi function q_link -> (gravity, inertia) of the module docstring.

    `drive_positions[j]` is the coordinate input j drives (the link angle of a
    rigid joint, the motor angle of an elastic one).
    """
    p = plant.parameter_vector(parameters)
    n_pos = len(plant.positions)
    for what, names in (("link", link_positions), ("drive", drive_positions)):
        missing = [n for n in names if n not in plant.positions]
        if missing:
            raise RobotModelError(f"plant {plant.name} has no {what} coordinates {missing} (has {plant.positions})")
        if len(names) != len(plant.input_names):
            raise RobotModelError(f"{len(names)} {what} coordinates for the {len(plant.input_names)} inputs of {plant.name}")
    motors = [n for n in plant.positions if n not in link_positions]
    q_link = ca.SX.sym("q_link", len(link_positions))
    delta = ca.SX.sym("delta", len(motors))
    u = ca.SX.sym("u", len(plant.input_names))
    q = ca.SX.zeros(n_pos)
    for k, name in enumerate(link_positions):
        q[plant.positions.index(name)] = q_link[k]
    for k, name in enumerate(motors):
        q[plant.positions.index(name)] = delta[k]
    zero = ca.SX.zeros(n_pos)
    r = plant.residual(q, zero, zero, u, p)
    # Static equilibrium r(q, 0, 0, u) = 0 is affine in (u, delta) (linear springs, inputs enter
    # affinely) and does not depend on how the residual's rows are combined.
    w = ca.vertcat(u, delta)
    jac = ca.jacobian(r, w)
    if ca.depends_on(jac, w):
        raise RobotModelError(f"plant {plant.name}: static equilibrium is nonlinear in the inputs/motor angles")
    w_static = ca.solve(jac, -ca.substitute(r, w, ca.SX.zeros(w.shape)))
    gravity = w_static[: u.numel()]
    # Apparent inertia of each drive, 1 / (M^-1)_jj = 1 / (d qdd_j / d u_j), from the explicit ODE,
    # which is independent of the residual's row order (the residual is not in canonical form).
    x = ca.SX.zeros(len(plant.state_names))
    for name, val in zip(plant.positions, ca.vertsplit(q)):
        x[plant.state_index(name)] = val
    xdot = plant.ode(x, u, p)
    acc = [xdot[plant.state_index(plant.velocities[plant.positions.index(name)])] for name in drive_positions]
    inertia = ca.vertcat(*[1.0 / ca.jacobian(acc[j], u[j]) for j in range(u.numel())])
    # The spring of an elastic joint as its motor feels it, K_j = -(d ddelta_j / d delta_j) / (d ddelta_j / d u_j)
    # (the motor's row J ddelta = u - K (delta - q)); 0 where input j drives a link. The hold after the throw
    # (pitch_client.py) needs it to tell the motor angle from the measured spring torque.
    spring = ca.vertcat(*[-ca.jacobian(acc[j], delta[motors.index(name)]) / ca.jacobian(acc[j], u[j])
                          if name in motors else ca.SX(0.0) for j, name in enumerate(drive_positions)])
    static = ca.vertcat(u, delta)
    inertia, spring = (ca.substitute(e, static, ca.vertcat(gravity, w_static[u.numel():])) for e in (inertia, spring))
    return ca.Function("robot_model", [q_link], [gravity, inertia, spring], ["q_link"],
                       ["gravity", "inertia", "spring_stiffness"])


class RobotModel:
    """Fast evaluation of `build_robot_functions`; `evaluate(q)` returns (gravity, inertia) arrays.

    The result of the last call is reused when called again with the very same
    array object (the controller and the robot side usually look at the same
    measurement), so one tick costs one evaluation.
    """

    def __init__(self, plant, parameters: dict[str, float], link_positions: list[str], drive_positions: list[str],
                 compiled: bool = True):
        self.function = build_robot_functions(plant, parameters, link_positions, drive_positions)
        self._fast = FastFunction(self.function, compiled=compiled)
        self._q_in = self._fast.inputs[0]
        self._g_out, self._m_out, self._k_out = self._fast.outputs
        self._last = None
        self._result = None

    def evaluate(self, q_link: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if q_link is self._last:
            return self._result
        self._q_in[:] = q_link
        self._fast.evaluate()
        self._last = q_link
        self._result = (self._g_out.copy(), self._m_out.copy())
        return self._result

    def spring_stiffness(self, q_link: np.ndarray) -> np.ndarray:
        """Ks of each input's elastic joint at q_link (0 at a rigid joint; constant for a linear spring)."""
        return np.array(self.function(q_link)[2]).ravel()


def friction_compensation(plant, parameters: dict[str, float], friction: dict[str, float], link_positions: list[str],
                          q_link: np.ndarray, dq_link: np.ndarray, motor_q: np.ndarray, motor_dq: np.ndarray) -> np.ndarray:
    """The torques u_f (samples x inputs) that cancel the friction the controller knows of along a planned motion.

    The paper assumes friction "negligible or compensated by control" (section III.A); this is that compensation,
    added by the FRI client to its torque feed-forward (tau_FRI). `friction` gives the controller's values of the
    plant's friction parameters (by name, e.g. {"b1": 15.3, "fc1": 11.5}); their part of the plant's equations at
    the planned positions and velocities (links and motors, the samples of a plan) is
        d = r(q, v, 0, 0; p with `friction`) - r(q, v, 0, 0; p with them 0),
    and since r = r(q, v, a, 0) - S u, the inputs u + u_f with S u_f = d move the plant with that friction as u moves
    it without. u_f = S^+ d; a parameter that acts on a coordinate no input drives (S u_f != d) cannot be
    compensated: RobotModelError. An unknown name is a KeyError, a value outside its Modelica range a
    ParameterRangeError (`plant.parameter_vector`).
    """
    motors = [n for n in plant.positions if n not in link_positions]
    p_with = plant.parameter_vector({**parameters, **friction})
    p_without = plant.parameter_vector({**parameters, **{name: 0.0 for name in friction}})
    n_pos = len(plant.positions)
    order = [plant.positions.index(n) for n in list(link_positions) + motors]
    Q = np.zeros((len(q_link), n_pos))
    V = np.zeros((len(q_link), n_pos))
    Q[:, order] = np.hstack([q_link, motor_q])
    V[:, order] = np.hstack([dq_link, motor_dq])
    zero_a, zero_u = np.zeros(n_pos), np.zeros(len(plant.input_names))
    r = plant.residual.map(len(Q))
    d = np.array(r(Q.T, V.T, zero_a, zero_u, p_with) - r(Q.T, V.T, zero_a, zero_u, p_without))      # (n_pos, samples)
    u = ca.SX.sym("u", len(plant.input_names))
    S = -np.array(ca.evalf(ca.jacobian(plant.residual(ca.DM(Q[0]), ca.DM(V[0]), zero_a, u, p_with), u)))
    u_f = np.linalg.pinv(S) @ d
    off = np.abs(S @ u_f - d).max(axis=1)
    uncompensated = np.flatnonzero(off > 1e-9 * (1.0 + np.abs(d).max()))
    if uncompensated.size:
        rows = [plant.positions[i] for i in uncompensated]
        raise RobotModelError(f"friction compensation {sorted(friction)}: friction on {rows}, which no input of "
                              f"{plant.name} drives, cannot be compensated by the controller")
    return u_f.T
