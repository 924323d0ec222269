"""The 1 kHz closed loop with few Python calls per tick (direct transport, no lost packets).

Same timing and the same controller as cosim/loop.py (read that first), but the controller
tick is one compiled function instead of Python blocks exchanging JointStatus/JointCommand
objects. The function is built from the same CasADi expressions (robot model of
cosim/robot_model.py, the law of cosim/impedance_controller.py, the client of
cosim/pitch_client.py, the sensors of cosim/sensors.py) and compiled to C
(cosim/native.py). The loop stays a Python loop over fmpy's FMU instance: per tick
it calls the controller, then the FMU's own set-inputs, step and get-outputs
functions (fmi2SetReal/fmi2DoStep/fmi2GetReal of a Co-Simulation FMU, or the set/RK4
kernel/get of a Model Exchange one, FMI 3.0 fmi3SetFloat64/fmi3GetFloat64 or FMI 2.0 fmi2SetReal/fmi2GetReal), passing addresses into preallocated log arrays so that nothing is
copied in Python. `tests/test_cosim_loop.py` checks that both loops give the same run.

Controller tick function (one per run, constants baked in):
    inputs:  y (plant outputs at t_k), r = [q_ref, dq_ref, tau_ref, holding](t_k), noise = [n_q, n_dq](t_k),
             y_prev (plant outputs at t_k-1, for the rate of the measured spring torques in the compliant
             joints' hold, pitch_client.py), y_hold and noise_hold (the plant outputs and the sensor noise at the
             hold's first tick, where the hold takes its motor angle)
    output:  [tau_cmd (saturated), tau_raw, q_msr, dq_msr]
"""
from __future__ import annotations

import sys
import time

import casadi as ca
import numpy as np

from .fmu_plant import FmuCallFailed, SimulationDiverged
from .impedance_controller import non_finite_command
from .loop import LoopLog, _diverged
from .native import FastFunction


def controller_tick_function(robot_fn: ca.Function, n: int, n_out: int, stiffness, damping_ratio, compliant,
                             feedforward: bool, tau_max, resolution: float, hold_gains=None,
                             spring_outputs: dict[int, int] | None = None, h: float = 1e-3) -> ca.Function:
    """`hold_gains`: PitchClient.hold_gains (None: no compliant joint is held); `spring_outputs`: joint -> index in
    y of its measured spring torque (the tau_msr of an elastic joint)."""
    y = ca.SX.sym("y", n_out)
    y_prev, y_hold = ca.SX.sym("y_prev", n_out), ca.SX.sym("y_hold", n_out)
    r = ca.SX.sym("r", 3 * n + 1)
    noise, noise_hold = ca.SX.sym("noise", 2 * n), ca.SX.sym("noise_hold", 2 * n)
    dq = y[n:2 * n]
    q_ref, dq_ref, tau_ref, holding = r[0:n], r[n:2 * n], r[2 * n:3 * n], r[3 * n]

    def measured(y_k, noise_k):     # cosim/sensors.py
        q_k = y_k[0:n] + noise_k[0:n]
        return ca.floor(q_k / resolution + 0.5) * resolution if resolution > 0 else q_k

    q_msr, q_msr_hold = measured(y, noise), measured(y_hold, noise_hold)
    dq_msr = dq + noise[n:2 * n]
    gravity, inertia, _ = robot_fn(q_msr)
    k = ca.DM(np.asarray(stiffness, float))
    xi = ca.DM(np.asarray(damping_ratio, float))
    d = 2.0 * xi * ca.sqrt(k * inertia)  # impedance_controller.damping_coefficient
    tau_add = []
    for i in range(n):
        if compliant[i]:
            tau_add.append(d[i] * dq_msr[i] - gravity[i] + tau_ref[i])  # -D(xi) - G(q_msr) + tau_c
        elif feedforward:
            tau_add.append(tau_ref[i] - gravity[i] + d[i] * dq_ref[i])
        else:
            tau_add.append(ca.SX(0))
    if hold_gains is not None:      # PitchClient.motor_hold, the same law
        mask, ks, dh = hold_gains
        for i in np.flatnonzero(mask):
            s = spring_outputs[int(i)]
            delta, delta_hold = q_msr[i] + y[s] / ks[i], q_msr_hold[i] + y_hold[s] / ks[i]
            u = ks[i] * (delta_hold - delta) - dh[i] * (dq_msr[i] + (y[s] - y_prev[s]) / h / ks[i])
            tau_add[i] = tau_add[i] + holding * u
    tau_add = ca.vertcat(*tau_add)
    raw = k * (q_ref - q_msr) - d * dq_msr + gravity + tau_add
    tmax = ca.DM(np.asarray(tau_max, float))
    # a command that is not finite stays NaN (C's fmin/fmax would make a NaN -tau_max): the FMU refuses it, and
    # the loop stops there (impedance_controller.TorqueCommandNotFinite)
    finite = ca.fabs(raw) <= np.finfo(float).max
    sat = ca.if_else(finite, ca.fmin(ca.fmax(raw, -tmax), tmax), np.nan)
    return ca.Function("controller_tick", [y, r, noise, y_prev, y_hold, noise_hold],
                       [ca.vertcat(sat, raw, q_msr, dq_msr)])


def run_fast_loop(plant, tick_fn: ca.Function, ref_rows: np.ndarray, noise_rows: np.ndarray, n_ticks: int,
                  h: float, delay_ticks: int, initial_torque: np.ndarray, n: int,
                  divergence_bound: tuple[np.ndarray, np.ndarray], progress: bool = False, release=None) -> LoopLog:
    calls = plant.raw_calls()
    if calls is None:
        raise ValueError("this plant side has no raw calls (use cosim/loop.py)")
    (set_in, set_head, set_tail), (step, step_head, step_tail), (get_out, get_head, get_tail) = calls
    ctrl = FastFunction(tick_fn)
    if not ctrl.compiled:
        raise ValueError("no C compiler for the controller tick (use cosim/loop.py)")
    n_out = len(plant.outputs)
    Y = np.empty((n_ticks + 1, n_out))
    Y[0] = plant.outputs
    ref_rows = np.ascontiguousarray(ref_rows, dtype=float)
    noise_rows = np.ascontiguousarray(noise_rows, dtype=float)
    # OUT[k + d] = controller output of tick k; OUT[k, :n] is the torque applied over [t_k, t_k+1)
    OUT = np.zeros((n_ticks + delay_ticks, 4 * n))
    OUT[:delay_ticks, :n] = initial_torque
    arg, res = ctrl._arg, ctrl._res
    cfun, cargs = ctrl._cfun, ctrl._args
    y0, ys = Y.ctypes.data, Y.strides[0]
    r0, rs = ref_rows.ctypes.data, ref_rows.strides[0]
    z0, zs = noise_rows.ctypes.data, noise_rows.strides[0]
    o0, os_ = OUT.ctypes.data, OUT.strides[0]
    q_bound, dq_bound = divergence_bound
    report_every = max(n_ticks // 10, 1) if progress else 0
    release_due = release.due if release is not None else None     # the payload's release (payload_release.py)
    holding = ref_rows[:, 3 * n] > 0
    hold_tick = int(np.argmax(holding)) if holding.any() else n_ticks     # the hold's first tick
    wall = time.perf_counter()
    k = 0
    try:
        for k in range(n_ticks):
            arg[0] = y0 + k * ys
            arg[1] = r0 + k * rs
            arg[2] = z0 + k * zs
            arg[3] = y0 + max(k - 1, 0) * ys
            k_h = min(k, hold_tick)     # before the hold its rows are unused (holding = 0)
            arg[4], arg[5] = y0 + k_h * ys, z0 + k_h * zs
            res[0] = o0 + (k + delay_ticks) * os_
            cfun(*cargs)
            if set_in(*set_head, o0 + k * os_, *set_tail) > 1:    # fmi2/fmi3 Error: a non-finite command
                raw = OUT[k, n:2 * n]
                if not np.isfinite(raw).all():
                    raise non_finite_command(raw, (k - delay_ticks) * h)
                raise SimulationDiverged(f"the FMU refused the torque command applied from t = {k * h:.4f} s: "
                                         f"{OUT[k, :n].tolist()} N m")
            status = step(*step_head, k * h, *step_tail)
            if status > 1:
                raise SimulationDiverged(f"the simulation diverged: the FMU's step from t = {k * h:.4f} s failed "
                                         f"(FMI status {status}; non-finite state or integrator failure)")
            if get_out(*get_head, y0 + (k + 1) * ys, *get_tail) > 1:     # an FMU of another tool may fail there
                raise FmuCallFailed(f"the FMU's reading of its outputs after the step from t = {k * h:.4f} s failed")
            if release_due is not None and release_due(k + 1, Y[k + 1]):
                release.apply(plant, k + 1)
                release_due = None
            if k % 16 == 15:
                row = Y[k + 1]
                if not (np.all(np.abs(row[:n]) < q_bound) and np.all(np.abs(row[n:2 * n]) < dq_bound)):
                    _diverged(row, n, q_bound, dq_bound, (k + 1) * h)
            if report_every and k % report_every == 0 and k:
                print(f"  co-simulation {100 * k // n_ticks:3d}%  t = {k * h:.3f} s", file=sys.stderr, flush=True)
    except Exception as exc:  # keep what was simulated for the failed run's log
        ctl = OUT[delay_ticks:delay_ticks + k]
        exc.partial_log = LoopLog(y=Y[: k + 1].copy(), q_msr=ctl[:, 2 * n:3 * n], dq_msr=ctl[:, 3 * n:4 * n],
                                  tau_raw=ctl[:, n:2 * n], tau_cmd=ctl[:, :n], tau_applied=OUT[:k, :n].copy(),
                                  command_lost=np.zeros(k, bool), status_lost=np.zeros(k, bool),
                                  wall_time=time.perf_counter() - wall, ticks=k)
        raise
    wall = time.perf_counter() - wall
    plant.time = n_ticks * h
    plant.outputs[:] = Y[n_ticks]
    if not np.all(np.isfinite(Y)):
        bad = int(np.argmax(~np.all(np.isfinite(Y), axis=1)))
        raise SimulationDiverged(f"plant outputs became non-finite at t = {bad * h:.4f} s")
    ctl = OUT[delay_ticks:]
    return LoopLog(y=Y, q_msr=ctl[:, 2 * n:3 * n].copy(), dq_msr=ctl[:, 3 * n:4 * n].copy(),
                   tau_raw=ctl[:, n:2 * n].copy(), tau_cmd=ctl[:, :n].copy(), tau_applied=OUT[:n_ticks, :n].copy(),
                   command_lost=np.zeros(n_ticks, bool), status_lost=np.zeros(n_ticks, bool), wall_time=wall,
                   ticks=n_ticks)
