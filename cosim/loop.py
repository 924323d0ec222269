"""The 1 kHz closed loop: plant side <-> transport <-> controller side, tick by tick.

Timing of tick k (t_k = k h):
  1. the plant outputs y(t_k) are sampled; the sensors give q_msr, dq_msr (quantised/noisy);
  2. the robot sends JointStatus(q_msr, dq_msr, tau_msr) over the transport; the
     client (if the status arrived; else with the last one) computes a JointCommand;
  3. the command goes back over the transport; if it is lost the robot holds the last one;
  4. the robot's joint-impedance law computes tau_cmd from that command and the measurement of
     tick k (the client computed from it too where the status arrived; after a lost one, from an
     older one), saturated at the torque limits;
  5. tau_cmd is applied (zero-order hold) over [t_{k+d}, t_{k+d+1}), d = delay_ticks
     (1 = "measured at one tick, applied at the next"; the realistic scenario adds one);
     before the first command arrives the plant gets the plan's initial torque (the
     robot holding the start pose);
  6. the plant FMU advances one communication step h.

Inputs: a PlantSide (cosim/fmu_plant.py), a JointImpedanceLaw, a PitchClient, a Transport,
JointSensors, the number of ticks, d, the initial torque, and the payload's release (cosim/payload_release.py,
checked after every step; None: the plant keeps its payload). Output: `LoopLog` arrays
(1 kHz): plant outputs at every tick (n_ticks + 1 rows), measured values, commanded
(raw and saturated) and applied torques, lost-packet flags, wall time.
A non-finite output or a state far outside the limits stops the loop with `SimulationDiverged`.
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass

import numpy as np

from .fmu_plant import SimulationDiverged
from .impedance_controller import non_finite_command
from .transport import JointStatus


@dataclass
class LoopLog:
    y: np.ndarray  # (N + 1, n_out) plant outputs at t_0 .. t_N
    q_msr: np.ndarray  # (N, n)
    dq_msr: np.ndarray
    tau_raw: np.ndarray  # (N, n) commanded before saturation
    tau_cmd: np.ndarray  # (N, n) commanded after saturation
    tau_applied: np.ndarray  # (N, n) held over [t_k, t_k+1)
    command_lost: np.ndarray  # (N,) bool
    status_lost: np.ndarray  # (N,) bool
    wall_time: float
    ticks: int


def run_loop(plant, law, client, transport, sensors, n_ticks: int, h: float, delay_ticks: int,
             initial_torque: np.ndarray, n_joints: int, elastic_joints: list[int], spring_slice: slice,
             divergence_bound: tuple[np.ndarray, np.ndarray], progress: bool = False, release=None) -> LoopLog:
    n = n_joints
    n_out = len(plant.outputs)
    Y = np.empty((n_ticks + 1, n_out))
    QM = np.empty((n_ticks, n))
    DQM = np.empty((n_ticks, n))
    RAW = np.empty((n_ticks, n))
    CMD = np.empty((n_ticks, n))
    U = np.empty((n_ticks + delay_ticks, n))
    U[:delay_ticks] = initial_torque
    lost_cmd = np.zeros(n_ticks, dtype=bool)
    lost_status = np.zeros(n_ticks, dtype=bool)
    out = plant.outputs
    q_sl, dq_sl = slice(0, n), slice(n, 2 * n)
    elastic = np.asarray(elastic_joints, dtype=int)
    q_bound, dq_bound = divergence_bound
    measure = sensors.measure
    exchange_status, exchange_command = transport.exchange_status, transport.exchange_command
    command, torque = client.command, law.torque
    set_inputs, step = plant.set_inputs, plant.step
    release_due = release.due if release is not None else None     # the payload's release (payload_release.py)

    # the command the robot holds before the first one arrives: the plan's start pose
    q0, dq0 = measure(0, out[q_sl], out[dq_sl])
    tau0 = np.array(initial_torque, dtype=float)
    last_status = JointStatus(seq=-1, q_msr=q0, dq_msr=dq0, tau_msr=tau0)
    last_cmd = command(0, last_status)
    report_every = max(n_ticks // 10, 1) if progress else 0
    t_wall = time.perf_counter()
    k = 0
    try:
        for k in range(n_ticks):
            t = k * h
            Y[k] = out
            q_msr, dq_msr = measure(k, out[q_sl], out[dq_sl])
            tau_msr = U[k].copy()
            tau_msr[elastic] = out[spring_slice]
            st = exchange_status(k, t, JointStatus(k, q_msr, dq_msr, tau_msr))
            if st is None:
                lost_status[k] = True
            cmd = command(k, st)
            rc = exchange_command(k, t, cmd)
            if rc is None:
                lost_cmd[k] = True
                rc = last_cmd
            else:
                last_cmd = rc
            tau, raw = torque(rc, q_msr, dq_msr)
            if not np.isfinite(raw).all():
                raise non_finite_command(raw, t)
            QM[k] = q_msr
            DQM[k] = dq_msr
            RAW[k] = raw
            CMD[k] = tau
            U[k + delay_ticks] = tau
            set_inputs(U[k])
            step()
            if release_due is not None and release_due(k + 1, out):
                release.apply(plant, k + 1)
                release_due = None
            if k % 16 == 0:
                if not (np.all(np.abs(out[q_sl]) < q_bound) and np.all(np.abs(out[dq_sl]) < dq_bound)):
                    _diverged(out, n, q_bound, dq_bound, (k + 1) * h)
            if report_every and k % report_every == 0 and k:
                print(f"  co-simulation {100 * k // n_ticks:3d}%  t = {t:.3f} s", file=sys.stderr, flush=True)
    except Exception as exc:  # keep what was simulated for the failed run's log
        exc.partial_log = LoopLog(y=Y[: k + 1].copy(), q_msr=QM[:k], dq_msr=DQM[:k], tau_raw=RAW[:k], tau_cmd=CMD[:k],
                                  tau_applied=U[:k].copy(), command_lost=lost_cmd[:k], status_lost=lost_status[:k],
                                  wall_time=time.perf_counter() - t_wall, ticks=k)
        raise
    Y[n_ticks] = out
    if not np.all(np.isfinite(Y)):
        bad = int(np.argmax(~np.all(np.isfinite(Y), axis=1)))
        raise SimulationDiverged(f"plant outputs became non-finite at t = {bad * h:.4f} s")
    wall = time.perf_counter() - t_wall
    return LoopLog(y=Y, q_msr=QM, dq_msr=DQM, tau_raw=RAW, tau_cmd=CMD, tau_applied=U[:n_ticks].copy(),
                   command_lost=lost_cmd, status_lost=lost_status, wall_time=wall, ticks=n_ticks)


def _diverged(out, n, q_bound, dq_bound, t):
    q, dq = out[:n], out[n:2 * n]
    raise SimulationDiverged(
        f"the simulation diverged at t = {t:.4f} s: joint angles {np.round(q, 3).tolist()} rad "
        f"(bound {np.round(q_bound, 2).tolist()}), velocities {np.round(dq, 2).tolist()} rad/s "
        f"(bound {np.round(dq_bound, 1).tolist()}) — non-finite values or limits blown by far")
