"""Time parametrisation of the swing and the chained, resampled trajectory.

Inputs: `ChainDynamics`, `PlannerConfig`, `SwingProblem` (point function of the VHC),
stage-1 result, `SwingSolution`, `OnsetSegment`.
Output: `Trajectory` with a pandas DataFrame at `sample_rate` (default 1 kHz) and the release
time/state. Columns: t, q1..qn, dq1..dqn, ddq1..ddqn, delta<c>, ddelta<c> (motor angle and
velocity), the plant's inputs (tau1..), then extra columns dddelta<c> (motor acceleration),
dtau1.. (torque rates), theta, segment.

Swing (after the optimiser): Y = thetad^2 is integrated again on a fine theta grid (RK4 on the
exact VHC of the solution, `fine` intervals) so that the samples follow the VHC's reduced
dynamics (8a) closely rather than the optimiser's coarse grid; t(theta) is the sum of
2 h / (sqrt(Y_k) + sqrt(Y_k+1)) (exact for piecewise-linear Y, finite at the start where
Y_0 = 0). At each sample time theta and Y are found on that table by `theta_at` (constant
thetadd within a fine interval, the same piecewise-linear Y), and q, qd = Phi' thetad,
qdd = Phi'' Y + Phi' thetadd with thetadd = -(beta Y + gamma)/alpha, and the torques are
the inverse dynamics (8c)-(8f) of the plant at that state.

The release on a sample: a plan that starts with a segment from its held pose first holds that pose for
T_hold = ceil(T_e rate) / rate - T_e (less than one sample period, T_e = onset + swing), so that the
release time t_e is a sample's and the last sample is the release state. A controller that commands at the
sample rate then opens the gripper at t_e, not up to a period after it. The hold is exact: the held pose is
a static equilibrium with the onset's start torques.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from model.ballistics import pitch_distance

from .dynamics import column_names

FINE = 4000


@dataclass
class Trajectory:
    frame: pd.DataFrame
    t_release: float            # on a sample when the plan starts with a segment (hold_duration)
    hold_duration: float        # the held pose before the onset, < 1 sample period: puts t_release on a sample
    onset_duration: float
    swing_duration: float
    release_q: np.ndarray       # full coordinates at theta_e
    release_qd: np.ndarray
    release_Y: float
    release_xz: dict
    distance: float
    swing_table: dict           # theta, Y, t on the fine grid


def integrate_swing(prob, sw, fine: int = FINE):
    """Fine RK4 integration of dY/dtheta = -2 beta/alpha Y - 2 gamma/alpha for the solution's VHC."""
    s = np.linspace(0, 1, 2 * fine + 1)
    alpha, beta, gamma = (o.ravel() for o in prob.along(sw, s, prob.reduced_dynamics))
    A = -2 * beta / alpha
    B = -2 * gamma / alpha
    dth = sw.theta_e - sw.theta0
    h = dth / fine
    Y = np.empty(fine + 1)
    Y[0] = max(sw.Y0, 0.0)
    for j in range(fine):
        y = Y[j]
        i0, im, i1 = 2 * j, 2 * j + 1, 2 * j + 2
        k1 = A[i0] * y + B[i0]
        k2 = A[im] * (y + h / 2 * k1) + B[im]
        k3 = A[im] * (y + h / 2 * k2) + B[im]
        k4 = A[i1] * (y + h * k3) + B[i1]
        Y[j + 1] = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    theta = sw.theta0 + dth * s[::2]
    sq = np.sqrt(np.maximum(Y, 0.0))
    with np.errstate(divide="ignore"):
        dt = 2 * h / (sq[:-1] + sq[1:])
    t = np.r_[0.0, np.cumsum(dt)]
    return theta, Y, t


_TABLES: dict = {}      # fine tables of this plan's swings: the verify loop assembles the swing alone, then the whole plan
_TABLES_MAX = 8


def clear_fine_tables() -> None:
    """Forget the fine tables: api.plan starts each plan with none, so that a plan never reuses a result of the
    one before (an identical config would otherwise find its swing's table ready)."""
    _TABLES.clear()


def fine_table(prob, sw):
    """`integrate_swing(prob, sw)`, kept for the next call on the same VHC within a plan (keyed by the problem
    and every input of the integration, not by the object, so that a re-solved swing is integrated anew): 30
    of the 800 ms of a warm default plan were its second integration."""
    key = (prob.dyn.plant.name, prob.dyn.stiffness_parameter, prob.N, prob.K, sw.theta0, sw.theta_e, sw.ks, sw.Y0,
           sw.psi, sw.sigma, np.asarray(sw.coeffs, float).tobytes(), np.asarray(sw.params, float).tobytes())
    if key not in _TABLES:
        if len(_TABLES) >= _TABLES_MAX:
            _TABLES.pop(next(iter(_TABLES)))
        table = integrate_swing(prob, sw)
        for a in table:
            a.setflags(write=False)     # shared by the trajectories assembled from it
        _TABLES[key] = table
    return _TABLES[key]


def theta_at(t, theta_f, Y_f, t_f):
    """theta(t) and Y(t) on the fine table, exact for Y piecewise linear in theta.

    On [theta_k, theta_k+1] with Y = Y_k + m (theta - theta_k), thetadd = m / 2 is constant, so
    theta = theta_k + sqrt(Y_k) tau + m tau^2 / 4 and thetad = sqrt(Y_k) + m tau / 2 (tau = t - t_k),
    consistent with t_k+1 - t_k = 2 h / (sqrt(Y_k) + sqrt(Y_k+1)). A linear interpolation of theta in t
    would be wrong right after a start from rest, where theta grows like t^2 over the first
    fine interval (tens of 1 kHz samples).
    """
    k = np.clip(np.searchsorted(t_f, t, side="right") - 1, 0, len(t_f) - 2)
    tau = np.clip(t - t_f[k], 0.0, t_f[k + 1] - t_f[k])
    h = theta_f[k + 1] - theta_f[k]
    m = (Y_f[k + 1] - Y_f[k]) / h
    r0 = np.sqrt(np.maximum(Y_f[k], 0.0))
    thd = np.maximum(r0 + m * tau / 2, 0.0)
    th = np.minimum(theta_f[k] + r0 * tau + m * tau**2 / 4, theta_f[k + 1])
    return th, thd**2


def sample_frame(dyn, ts, Q, V, A, TAU, TH, SEG) -> pd.DataFrame:
    """The columns of trajectory.csv (module doc) from full-coordinate samples Q, V, A (npos x n), the torques
    TAU (nu x n), theta and the segment labels at times ts; torque rates by np.gradient. Used for the plan up
    to the release and for the braking segment after it (planner/braking.py)."""
    names = column_names(dyn)
    cols = {"t": ts}
    for n in dyn.link_names:
        cols[names[n]] = Q[dyn.pos_index[n]]
    for n in dyn.link_names:
        cols["d" + names[n]] = V[dyn.pos_index[n]]
    for n in dyn.link_names:
        cols["dd" + names[n]] = A[dyn.pos_index[n]]
    mname = names[dyn.compliant_motor]
    cols[mname] = Q[dyn.i_m]
    cols["d" + mname] = V[dyn.i_m]
    for k, u in enumerate(dyn.plant.input_names):
        cols[names[u]] = TAU[k]
    cols["dd" + mname] = A[dyn.i_m]
    dtau = np.gradient(TAU, ts, axis=1) if len(ts) > 2 else np.zeros_like(TAU)
    for k, u in enumerate(dyn.plant.input_names):
        cols["d" + names[u]] = dtau[k]
    cols["theta"] = TH
    cols["segment"] = SEG
    return pd.DataFrame(cols)


def assemble(dyn, cfg, prob, st1, sw, onset) -> Trajectory:
    """The plan (the held pose for less than a sample period, the onset/charging segment, then the swing, the
    release on a sample: module doc) sampled at cfg.sample_rate; `onset` None: the swing alone from t = 0 (realise.py's
    check of the swing before a segment is planned to it)."""
    theta_f, Y_f, t_f = fine_table(prob, sw)
    if np.any(Y_f[1:] <= 0) or not np.all(np.isfinite(t_f)):
        from .errors import PlanError
        raise PlanError("the swing's thetad^2 reaches zero on the fine re-integration (theta not increasing); the VHC "
                        "solution is not a valid swing (refine [vhc] grid)", binding=["thetad^2 > 0"])
    T_sw = float(t_f[-1])
    T_on = onset.duration if onset is not None else 0.0
    rate = cfg.sample_rate
    # the release on a sample (module doc): the held pose kept for T_hold before the onset
    T_tot = int(np.ceil((T_on + T_sw) * rate - 1e-9)) / rate if onset is not None else T_sw
    T_hold = max(T_tot - T_on - T_sw, 0.0)
    ts = np.arange(0, int(np.floor(T_tot * rate + 1e-9)) + 1) / rate
    npos = dyn.npos
    Q = np.zeros((npos, len(ts))); V = np.zeros_like(Q); A = np.zeros_like(Q)
    TAU = np.zeros((dyn.nu, len(ts))); TH = np.full(len(ts), np.nan); SEG = np.empty(len(ts), dtype=object)
    m_on = ts < T_hold + T_on
    if m_on.any():
        # before the onset (t < T_hold) its start: the held pose at rest (OnsetSegment.sample clips to it)
        q, v, a, tau, _ = onset.sample(ts[m_on] - T_hold)
        Q[:, m_on], V[:, m_on], A[:, m_on], TAU[:, m_on] = q, v, a, tau
        SEG[m_on] = onset.kind
    m_sw = ~m_on
    if m_sw.any():
        tt = np.minimum(ts[m_sw] - T_hold - T_on, T_sw)
        th, Yv = theta_at(tt, theta_f, Y_f, t_f)
        s = (th - sw.theta0) / (sw.theta_e - sw.theta0)
        out = prob.along(sw, s)
        q, P1, P2 = (np.array(o) for o in out[:3])
        alpha, beta, gamma = (np.array(o).ravel() for o in out[4:7])
        thdd = -(beta * Yv + gamma) / alpha
        v = P1 * np.sqrt(np.maximum(Yv, 0))
        a = P2 * Yv + P1 * thdd
        tau = np.array(dyn.inverse_dynamics.map(len(s))(q, v, a, sw.params))
        Q[:, m_sw], V[:, m_sw], A[:, m_sw], TAU[:, m_sw] = q, v, a, tau
        TH[m_sw] = th
        SEG[m_sw] = "swing"
    frame = sample_frame(dyn, ts, Q, V, A, TAU, TH, SEG)
    # release state at theta_e (exact end of the table)
    out = prob.along(sw, 1.0)
    qe = np.array(out[0]).ravel()
    qde = np.array(out[1]).ravel() * np.sqrt(Y_f[-1])
    x, z, xd, zd = np.array(dyn.kinematics(qe, qde, sw.params)).ravel()
    g = float(sw.params[dyn.plant.parameter_names.index(cfg.gravity_parameter)])
    dist = float(pitch_distance(x, z, xd, zd, g))
    return Trajectory(
        frame=frame, t_release=T_tot, hold_duration=T_hold, onset_duration=T_on, swing_duration=T_sw,
        release_q=qe, release_qd=qde,
        release_Y=float(Y_f[-1]), release_xz={"x": float(x), "z": float(z), "xd": float(xd), "zd": float(zd)},
        distance=dist, swing_table={"theta": theta_f, "Y": Y_f, "t": t_f},
    )
