"""A short dynamics-consistent stand-in plan, for tests and benchmarks that must not wait for the planner.

It is NOT an optimised pitch: the plant (model.load_plant) is integrated under a
continuous-time PD + gravity law that swings the rigid joints along quintic
polynomials while the wrist motor gets gravity plus a smooth torque pulse. The
resulting states and torques satisfy the plant's dynamics exactly (up to the
integrator tolerance), so the co-simulation must reproduce them; the release is
the last sample. Written in the planner's format (cosim/plan.py): plan.json +
trajectory.csv at 1 kHz.

Its limits (plan.json `limits`) are its own, not the LWR4+'s of planner/configs/lwr4plus.toml: velocities of 6, 6
and 10 rad/s and torque rates ten times the config's, so that a swing that no planner shaped stays within them
(the torque limits are the config's figures). A co-simulation checks a plan against the limits it states.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import casadi as ca
import numpy as np
import pandas as pd
from scipy.integrate import solve_ivp

from .ball import vacuum_distance
from .plan import ChainKinematics
from .robot_model import build_robot_functions


def write_synthetic_plan(out_dir: str | Path, plant=None, duration: float = 0.6, ks: float = 700.0,
                         rate: float = 1000.0) -> Path:
    from model import load_plant

    plant = plant or load_plant("LWRPitch.LWR4PlusPitch")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    params = {"wrist.Ks": ks}
    p = plant.parameter_vector(params)
    links = [n for n in plant.positions if n.startswith("q[")]
    drives = links[:-1] + [n for n in plant.positions if n not in links]
    grav = build_robot_functions(plant, params, links, drives)
    q0, qe = np.array([0.0, 0.8]), np.array([0.9, 0.1])
    n_state = len(plant.state_names)
    iq = [plant.state_index(n) for n in links]
    idq = [plant.state_index(plant.velocities[plant.positions.index(n)]) for n in links]
    x = ca.SX.sym("x", n_state)
    t_sym = ca.SX.sym("t")
    # rigid references as CasADi expressions of t (quintic), wrist: gravity + pulse
    s = ca.fmin(ca.fmax(t_sym / duration, 0), 1)
    qr = ca.vertcat(*[q0[i] + (qe[i] - q0[i]) * (10 * s**3 - 15 * s**4 + 6 * s**5) for i in range(2)])
    dqr = ca.vertcat(*[(qe[i] - q0[i]) * (30 * s**2 - 60 * s**3 + 30 * s**4) / duration for i in range(2)])
    qlink = ca.vertcat(*[x[i] for i in iq])
    G = grav(qlink)[0]
    u = ca.vertcat(
        G[0] + 3000 * (qr[0] - x[iq[0]]) + 150 * (dqr[0] - x[idq[0]]),
        G[1] + 3000 * (qr[1] - x[iq[1]]) + 150 * (dqr[1] - x[idq[1]]),
        G[2] + 4.0 * ca.sin(math.pi * s) ** 2,
    )
    f = ca.Function("f", [t_sym, x], [plant.ode(x, u, p), u])
    # start at rest in static equilibrium at q(0)
    q_start = np.array([q0[0], q0[1], 0.2])
    x0 = np.zeros(n_state)
    for k, i in enumerate(iq):
        x0[i] = q_start[k]
    g0 = np.array(grav(q_start)[0]).ravel()
    motor = [n for n in plant.positions if n not in links][0]
    x0[plant.state_index(motor)] = q_start[2] + g0[2] / ks
    tgrid = np.arange(0.0, duration + 0.5 / rate, 1.0 / rate)
    sol = solve_ivp(lambda t, y: np.array(f(t, y)[0]).ravel(), (0.0, tgrid[-1]), x0, method="DOP853",
                    t_eval=tgrid, rtol=1e-11, atol=1e-12)
    X = sol.y.T
    U = np.array([np.array(f(t, xk)[1]).ravel() for t, xk in zip(tgrid, X)])
    XD = np.array([np.array(f(t, xk)[0]).ravel() for t, xk in zip(tgrid, X)])
    Y = np.array([np.array(plant.output(xk, uk, p)).ravel() for xk, uk in zip(X, U)])
    yi = {n: i for i, n in enumerate(plant.output_names)}
    mv = plant.velocities[plant.positions.index(motor)]
    df = pd.DataFrame({"t": tgrid})
    for k in range(3):
        df[f"q{k + 1}"] = X[:, iq[k]]
    for k in range(3):
        df[f"dq{k + 1}"] = X[:, idq[k]]
    for k in range(3):
        df[f"ddq{k + 1}"] = XD[:, idq[k]]
    df["delta3"] = X[:, plant.state_index(motor)]
    df["ddelta3"] = X[:, plant.state_index(mv)]
    df["ddelta3_acc"] = XD[:, plant.state_index(mv)]
    df = df.rename(columns={"ddelta3_acc": "dddelta3"})
    for k in range(3):
        df[f"tau{k + 1}"] = U[:, k]
    ee = [float(Y[-1, yi[n]]) for n in ("x", "z", "xd", "zd")]
    psi = math.atan2(ee[3], ee[2])
    q_e = df[["q1", "q2", "q3"]].to_numpy()[-1]
    g = float(p[plant.parameter_names.index("g")])
    plan = {
        "plant": {"model": plant.name}, "parameters": params,
        "release": {"t": float(tgrid[-1]), "q_e": q_e.tolist(), "qd_e": df[["dq1", "dq2", "dq3"]].to_numpy()[-1].tolist(),
                    "x": ee[0], "z": ee[1], "xd": ee[2], "zd": ee[3], "psi": psi, "g": g,
                    # the ball in the holder leaves at the release, as in the planner's plans
                    "payload": {"parameter": "m_tip", "mass": float(p[plant.parameter_names.index("m_tip")])}
                    if "m_tip" in plant.parameter_names else None},
        "psi": psi, "theta_e": float(ChainKinematics(plant, params).theta(q_e[None, :], psi)[0]),
        "planned_distance": vacuum_distance(*ee, g=g),
        "limits": {"q_min": [-0.6, -2.1, -2.1], "q_max": [3.7, 2.1, 2.1], "qd_max": [6.0, 6.0, 10.0],
                   "tau_max": [176.0, 100.0, 38.0], "tau_rate_max": [20000.0, 20000.0, 8000.0]},
        "note": "synthetic stand-in plan (cosim/synthetic_plan.py), not an optimised pitch",
    }
    df.to_csv(out / "trajectory.csv", index=False)
    (out / "plan.json").write_text(json.dumps(plan, indent=2))
    return out
