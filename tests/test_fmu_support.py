"""Helpers for the FMU tests (no tests here): scenarios, an independent reference, energy.

The reference integrates the plant's own equations (plant.ode, the CasADi
model the planner uses) with scipy's DOP853 at rtol = atol = 1e-12; it shares
nothing with the FMUs' generated C code or their integrators.

The mechanical energy is derived from the plant's second-order residual
r(q, qd, qdd, u, p) (eq. (5) in implicit form), not from retyped parameters:
  kinetic    T = 1/2 qd^T M(q) qd,  M = d(W r)/dqdd,
  potential  V(q) = integral_0^1 g(s q) . q ds,
             g(q) = W r(q, 0, 0, 0, p)  (gravity and spring torques),
where W is the constant row combination that puts r into Lagrange form
(`lagrange_rows`: model/ may return, e.g., the spring law divided by Ks as a
row, so r's own dr/dqdd need not be symmetric);
which is a line integral of a gradient field, so V is exact up to the
quadrature (Gauss-Legendre, 40 nodes: machine precision for these smooth
trigonometric integrands). If r carries the opposite overall sign, M and g
flip together; W's sign is chosen so that M is positive definite.
"""
from __future__ import annotations

import contextlib
import shutil
from ctypes import POINTER, c_double

import casadi as ca
import numpy as np
from scipy.integrate import solve_ivp

FRICTION_PARAMETERS = ("b1", "b2", "fc1", "fc2", "wrist.b", "wrist.fc", "elbow.b", "elbow.fc")


def initial_state(plant) -> np.ndarray:
    """A nonzero state: a bent, moving arm; each motor slightly ahead of its link.

    Motor coordinates are the component states (names with a dot); in both
    chains of the package the elastic joint is the last one, so a motor is
    placed relative to the last link coordinate (a small spring torque).
    """
    x = np.zeros(len(plant.states))
    links = [(p, v) for p, v in zip(plant.positions, plant.velocities) if "." not in p]
    motors = [(p, v) for p, v in zip(plant.positions, plant.velocities) if "." in p]
    for k, (pos, vel) in enumerate(links):
        x[plant.state_index(pos)] = 0.3 * (-1) ** k + 0.05 * k
        x[plant.state_index(vel)] = 0.4 * (-1) ** (k + 1) + 0.1 * k
    last_pos, last_vel = links[-1]
    for pos, vel in motors:
        x[plant.state_index(pos)] = x[plant.state_index(last_pos)] + 0.02
        x[plant.state_index(vel)] = x[plant.state_index(last_vel)] + 0.1
    return x


def constant_inputs(plant, x0) -> np.ndarray:
    """Torques that about hold the arm at x0's configuration, plus a nonzero push (N.m).

    Holding torques solve r(q0, 0, 0, u, p) = 0 for u in the least-squares
    sense (r is affine in u); the push makes the motion non-trivial while
    keeping it a smooth swing rather than a chaotic fall.
    """
    n = len(plant.positions)
    q0 = x0[[plant.state_index(name) for name in plant.positions]]
    u = ca.SX.sym("u", len(plant.inputs))
    r = plant.residual(q0, ca.DM.zeros(n), ca.DM.zeros(n), u, plant.parameter_vector())
    B = np.asarray(ca.evalf(ca.jacobian(r, u)))
    r0 = np.asarray(ca.evalf(ca.substitute(r, u, ca.DM.zeros(u.shape)))).ravel()
    hold = np.linalg.lstsq(B, -r0, rcond=None)[0]
    push = np.array([2.0 * (-1) ** k / (k + 1) for k in range(len(plant.inputs))])
    return hold + push


def start_values(plant, x0, u, overrides=None) -> dict[str, float]:
    sv = {name: float(v) for name, v in zip(plant.state_names, x0)}
    sv.update({name: float(v) for name, v in zip(plant.input_names, u)})
    sv.update(overrides or {})
    return sv


def reference(plant, x0, u, p, t_eval) -> np.ndarray:
    """States at t_eval (rows) by scipy DOP853 of plant.ode at rtol = atol = 1e-12."""
    f = plant.ode
    sol = solve_ivp(lambda t, x: np.asarray(f(x, u, p)).ravel(), (t_eval[0], t_eval[-1]), x0,
                    method="DOP853", rtol=1e-12, atol=1e-12, t_eval=t_eval,
                    )
    assert sol.success, sol.message
    return sol.y.T


def lagrange_rows(plant, p, samples: int = 6, seed: int = 0) -> np.ndarray:
    """Constant W such that W r(q, qd, qdd, u, p) is in Lagrange form M qdd + c + dV/dq - S u.

    model/ returns a residual whose rows are *some* invertible combination of
    the Lagrange equations (e.g. the spring law divided by Ks), so dr/dqdd is
    not the symmetric mass matrix. W is the (unique up to scale) solution of
    the linear conditions that W dr/dqdd and W dg/dq (g = r at rest) be
    symmetric at random configurations; its sign makes M positive definite.
    """
    n = len(plant.positions)
    q, qd = ca.SX.sym("q", n), ca.SX.sym("qd", n)
    zu = ca.DM.zeros(len(plant.inputs))
    r = plant.residual(q, qd, plant.qdd, zu, p)
    A = ca.Function("A", [q, qd], [ca.jacobian(r, plant.qdd)])
    g_expr = plant.residual(q, ca.DM.zeros(n), ca.DM.zeros(n), zu, p)
    G = ca.Function("G", [q], [ca.jacobian(g_expr, q)])
    rng = np.random.default_rng(seed)
    rows = []
    for _ in range(samples):
        qk, qdk = rng.uniform(-2, 2, n), rng.uniform(-2, 2, n)
        for mat in (np.asarray(A(qk, qdk)), np.asarray(G(qk))):
            for i in range(n):
                for j in range(i + 1, n):
                    # (W mat)_ij - (W mat)_ji = sum_k W_ik mat_kj - W_jk mat_ki
                    row = np.zeros((n, n))
                    row[i, :] += mat[:, j]
                    row[j, :] -= mat[:, i]
                    rows.append(row.ravel())
    _, sv, vt = np.linalg.svd(np.array(rows))
    assert sv[-1] < 1e-9 * sv[0] < sv[-2], f"Lagrange form of the residual not unique: singular values {sv[-3:]}"
    W = vt[-1].reshape(n, n)
    M0 = W @ np.asarray(A(np.zeros(n), np.zeros(n)))
    if np.trace(M0) < 0:
        W = -W
    # Scale: in Lagrange form each motor torque enters with unit gain, which
    # makes T + V come out in joules.
    u = ca.SX.sym("u", len(plant.inputs))
    S = -np.asarray(ca.evalf(ca.jacobian(plant.residual(ca.DM.zeros(n), ca.DM.zeros(n), ca.DM.zeros(n), u, p), u)))
    return W / np.abs(W @ S).max()


def energy_function(plant, p):
    """E(x) = T + V as a numpy-callable for rows of states (see module docstring)."""
    pos = [plant.state_index(n) for n in plant.positions]
    vel = [plant.state_index(n) for n in plant.velocities]
    n = len(pos)
    W = ca.DM(lagrange_rows(plant, p))
    q, qd = ca.SX.sym("q", n), ca.SX.sym("qd", n)
    zeros_u = ca.DM.zeros(len(plant.inputs))
    r = ca.mtimes(W, plant.residual(q, qd, plant.qdd, zeros_u, p))
    M = ca.jacobian(r, plant.qdd)
    kinetic = ca.Function("T", [q, qd], [0.5 * ca.dot(qd, ca.mtimes(M, qd))])
    g = ca.Function("g", [q], [ca.mtimes(W, plant.residual(q, ca.DM.zeros(n), ca.DM.zeros(n), zeros_u, p))])
    nodes, weights = np.polynomial.legendre.leggauss(40)
    s = 0.5 * (nodes + 1.0)
    w = 0.5 * weights
    g_nodes = g.map(len(s))

    def energy(x_rows):
        x_rows = np.atleast_2d(x_rows)
        out = np.empty(len(x_rows))
        for i, x in enumerate(x_rows):
            qi, qdi = x[pos], x[vel]
            gv = np.asarray(g_nodes(np.outer(qi, s)))  # path q0 = 0 -> qi, n x nodes
            out[i] = float(kinetic(qi, qdi)) + float(np.sum(w * (qi @ gv)))
        return out

    return energy


def frictionless(plant) -> dict[str, float]:
    return {name: 0.0 for name in FRICTION_PARAMETERS if name in plant.parameter_names}


@contextlib.contextmanager
def me_instance(path, start: dict[str, float] | None = None):
    """An initialised FMI 3.0 ME instance in continuous-time mode: (fmu, {name: vr})."""
    from fmpy import extract, read_model_description
    from fmpy.fmi3 import FMU3Model

    md = read_model_description(str(path))
    unzipdir = extract(str(path))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    fmu = FMU3Model(guid=md.guid, unzipDirectory=unzipdir, modelIdentifier=md.modelExchange.modelIdentifier,
                    instanceName="test")
    fmu.instantiate()
    try:
        if start:
            fmu.setFloat64([vr[k] for k in start], [float(v) for v in start.values()])
        fmu.enterInitializationMode()
        fmu.exitInitializationMode()
        fmu.enterContinuousTimeMode()
        yield fmu, vr
        fmu.terminate()
    finally:
        fmu.freeInstance()
        shutil.rmtree(unzipdir, ignore_errors=True)


def me_derivatives(fmu, x: np.ndarray) -> np.ndarray:
    """fmi3SetContinuousStates(x) then fmi3GetContinuousStateDerivatives (FMI 2.0: fmi2SetContinuousStates, then
    fmi2GetDerivatives)."""
    x = np.ascontiguousarray(x, dtype=float)
    dx = np.zeros_like(x)
    fmu.setContinuousStates(x.ctypes.data_as(POINTER(c_double)), len(x))
    get = getattr(fmu, "getContinuousStateDerivatives", None) or fmu.getDerivatives
    get(dx.ctypes.data_as(POINTER(c_double)), len(x))
    return dx


@contextlib.contextmanager
def cs_instance(path, start: dict[str, float] | None = None, start_time: float = 0.0):
    """An initialised FMI 2.0 CS instance: (fmu, {name: vr})."""
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave

    md = read_model_description(str(path))
    unzipdir = extract(str(path))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    fmu = FMU2Slave(guid=md.guid, unzipDirectory=unzipdir, modelIdentifier=md.coSimulation.modelIdentifier,
                    instanceName="test")
    fmu.instantiate()
    try:
        fmu.setupExperiment(startTime=start_time)
        fmu.enterInitializationMode()
        if start:
            fmu.setReal([vr[k] for k in start], [float(v) for v in start.values()])
        fmu.exitInitializationMode()
        yield fmu, vr
        fmu.terminate()
    finally:
        fmu.freeInstance()
        shutil.rmtree(unzipdir, ignore_errors=True)


def simulate_states(path, plant, sv: dict[str, float], stop_time: float, interval: float, **kw) -> tuple[np.ndarray, np.ndarray]:
    """fmpy.simulate_fmu (validation on) recording the plant's states: (t, X rows)."""
    from fmpy import simulate_fmu

    res = simulate_fmu(str(path), validate=True, start_values=sv, stop_time=stop_time, output_interval=interval,
                       output=plant.state_names + plant.output_names, **kw)
    return res["time"], np.column_stack([res[n] for n in plant.state_names])


def without_first_output(model_description: str) -> str:
    """The FMI 2.0 modelDescription.xml text with its first output variable removed, as a hand edit would: the
    1-based <ModelStructure> indices after it then point one too far."""
    import re

    m = re.search(r"<ScalarVariable[^>]*causality=\"output\".*?</ScalarVariable>", model_description, re.S)
    return model_description.replace(m.group(0), "", 1)
