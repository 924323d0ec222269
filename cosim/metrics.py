"""Metrics of one co-simulation run (metrics.json), against the plan.

Inputs: the session (plan, plant, config), the loop log at the ticks, the reference at the ticks.
Outputs (dict, JSON-ready):
- planned_distance_m (plan.json, eq. (2)), cosim_distance_m (the co-simulated release state flown
  with the configured ball model), distance_error_rel = cosim / planned - 1 (with drag on, the
  planned release state is flown with the same drag model for the comparison);
- release_time_s, release state planned vs co-simulated, release_speed_error_rel;
- max_tracking_error_rad / rms_tracking_error_rad per joint (q_cosim - q_plan at the ticks up to
  the release and the tick after it, the span of `limit_violations`; `after_release` starts at the
  second tick after it) and the motor angles' errors;
- vhc_deviation_rad: distance from the virtual holonomic constraints (eq. (7a)): each joint and
  motor angle against the plan's Phi(theta) at the co-simulated path variable theta (eq. (16));
- limit_violations: per kind (position, velocity, motor position/velocity, torque = commanded
  torque clipped at the limit, torque_rate of the applied torque) count of samples over the limit
  and the worst excess, and per joint how close it came (`closest`: the peak use of the limit and the
  least margin to it), for the run and for the plan's own samples (plan_sample_rate_hz) over the same span;
- after_release (with time simulated after the release, [run] extra_time, else None; braking_planned: the plan's
  braking segment was played there): the same limit checks over the time simulated after
  the release, the largest distance of each joint and motor from its reference there (the braking, then the
  hold), the time the client's hold began, and `stopped_early`, why the simulation of that time ended
  before its end (the arm far outside its range: `stopped_early` of compute_metrics);
- ball_clearance: how the ball and the arm part after the release (the time the ball is the contact distance,
  [ball] radius + arm_radius, away from the links' centre lines, and whether the arm comes back within it:
  `ball_clearance`);
- payload: the ball's mass that left the plant at the release (cosim/payload_release.py: its parameter, mass,
  the release rule and the time it was set to 0), None where the plant keeps it;
- realtime_factor (simulated time / wall time of the loop), scenario, seed, transport statistics,
  FMU kind and integrator (with its own setting: RK4 substeps or the CVODE tolerance).
"""
from __future__ import annotations

import math
import platform

import numpy as np

from .ball import fly


def _hermite(t0, t1, p0, p1, v0, v1, t):
    h = t1 - t0
    s = (t - t0) / h
    h00, h10, h01, h11 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2
    return h00 * p0 + h10 * h * v0 + h01 * p1 + h11 * h * v1


def release_state(session, log, t) -> dict:
    """End-effector state at the release (plan's instant, or theta = theta_e), interpolated between ticks."""
    cfg, plan, L = session.config, session.plan, session.layout
    y = log.y
    if cfg.release == "theta":
        theta = session.kinematics.theta(y[:, L["q"]], plan.psi)
        above = np.nonzero(theta >= plan.theta_e)[0]
        above = above[above > 0]
        if above.size == 0:
            raise RuntimeError(f"theta never reached theta_e = {plan.theta_e:.4f} m (max {theta.max():.4f} m)")
        k1 = int(above[0])
        a = (plan.theta_e - theta[k1 - 1]) / (theta[k1] - theta[k1 - 1])
        t_rel = t[k1 - 1] + a * (t[k1] - t[k1 - 1])
    else:
        t_rel = plan.release_time
    k0, s, cosim = _ee_state_at(session, log, t, t_rel)
    k1 = k0 + 1
    g = gravity(session)
    drag = _drag(cfg, session.ball_mass)
    flight = fly(*cosim, g=g, drag=drag)
    planned_flight = fly(*plan.release_ee, g=g, drag=drag)
    q_rel = (1 - s) * y[k0, L["q"]] + s * y[k1, L["q"]]
    return {"time": float(t_rel), "tick": k0, "state": cosim, "flight": flight, "planned_flight": planned_flight,
            "arm": arm_points(session, q_rel)}


def _ee_state_at(session, log, t, t_rel: float):
    """(k0, s, [x, z, xd, zd]): the ball holder's state at t_rel, between ticks k0 and k0 + 1 (s the fraction),
    positions by the cubic Hermite of the ticks' positions and velocities, velocities linearly."""
    cfg, ee = session.config, log.y[:, session.layout["ee"]]
    k0 = min(int(math.floor(t_rel / cfg.step + 1e-9)), len(t) - 2)
    k1 = k0 + 1
    s = (t_rel - t[k0]) / (t[k1] - t[k0])
    x = _hermite(t[k0], t[k1], ee[k0, 0], ee[k1, 0], ee[k0, 2], ee[k1, 2], t_rel)
    z = _hermite(t[k0], t[k1], ee[k0, 1], ee[k1, 1], ee[k0, 3], ee[k1, 3], t_rel)
    return k0, s, np.array([x, z, (1 - s) * ee[k0, 2] + s * ee[k1, 2], (1 - s) * ee[k0, 3] + s * ee[k1, 3]])


def run_kinematics(session):
    """The joints and the tool point of the run's own plant (a scenario's parameters, e.g. a link of another
    length: CosimSession.run_kinematics), for what is physical (the floor clearance, the ball's clearance from the
    arm); the plan's (session.kinematics) is the controller's model, for the path variable theta."""
    return getattr(session, "run_kinematics", None) or session.kinematics


def ball_clearance(session, log, t, release) -> dict | None:
    """How the arm and the ball part after the release: at each tick after it, within the simulated time and the
    ball's flight, the distance from the ball's centre (its co-simulated flight, release["flight"]) to the arm's
    centre lines (each link a segment between its joints, the last one ending at the ball holder; the run's own
    arm, run_kinematics). They touch within the ball's radius plus the links' half-width about their centre lines
    ([ball] radius + [ball] arm_radius, the contact distance). The ball starts in the holder; it has left the arm
    where that distance first reaches the contact distance.
    Returns {radius_m, arm_radius_m, contact_m, left_after_s (None: still within the contact distance when the
    simulated time or its flight ends), simulated_s (the time after the release the check covers), comes_back (the
    arm within the contact distance of the ball again after it left: report.checks fails), and where it does,
    back_at_s (its first tick), back_min_m and back_link (the least distance and the link there, 1 = joint 1 to
    joint 2, n = joint n to the ball holder)}; None where no tick after the release was simulated or the ball was
    released below the floor. A gripper's own shape is not modelled: the holder is the last link's end."""
    flight = release["flight"]
    if flight.below_floor or session.time_after_release() <= 0:
        return None
    k0 = release["tick"] + 1
    tb = t[k0:log.ticks + 1] - release["time"]     # time since the release at the ticks after it
    tb = tb[(tb > 0) & (tb <= flight.t[-1])]
    if not tb.size:
        return None
    ks = np.arange(k0, k0 + tb.size)
    ball = np.column_stack([np.interp(tb, flight.t, flight.x), np.interp(tb, flight.t, flight.z)])    # (N, 2)
    pts = run_kinematics(session).all_points(log.y[ks][:, session.layout["q"]])                     # (N, n+1, 2)
    a, b = pts[:, :-1], pts[:, 1:]                                                                  # the links
    ab, ap = b - a, ball[:, None, :] - a
    s = np.clip(np.sum(ap * ab, axis=2) / np.maximum(np.sum(ab * ab, axis=2), 1e-300), 0.0, 1.0)
    dist = np.linalg.norm(ap - s[..., None] * ab, axis=2)                                           # (N, n)
    nearest, link = dist.min(axis=1), dist.argmin(axis=1)
    radius, arm = float(session.config.ball["radius"]), float(session.config.ball["arm_radius"])
    contact = radius + arm
    out = {"radius_m": radius, "arm_radius_m": arm, "contact_m": contact, "left_after_s": None,
           "simulated_s": float(tb[-1]), "links": int(dist.shape[1]), "comes_back": False, "back_at_s": None,
           "back_link": None, "back_min_m": None}
    away = np.nonzero(nearest >= contact)[0]
    if away.size:
        i0 = int(away[0])
        back = i0 + np.nonzero(nearest[i0:] < contact)[0]
        out["left_after_s"] = float(tb[i0])
        if back.size:
            j = int(back[np.argmin(nearest[back])])
            out.update(comes_back=True, back_at_s=float(tb[back[0]]), back_link=int(link[j]) + 1,
                       back_min_m=float(nearest[j]))
    return out


RELEASE_TIMING_S = (-0.005, 0.005)      # a gripper's opening a few ms off the release instant


def release_timing(session, log, t, release) -> dict:
    """The landing had the ball left the ball holder RELEASE_TIMING_S off the release instant, relative to the
    co-simulated landing, from the co-simulated ball holder's path (after the release the arm's without the ball,
    which a late opening would still carry: a first-order estimate). {"+5 ms": rel, ...}; a time outside the run
    is left out. What a gripper's latency costs: the release is a sample of the plan, the opening is not."""
    g, drag = gravity(session), _drag(session.config, session.ball_mass)
    out = {}
    for dt in RELEASE_TIMING_S:
        t_off = release["time"] + dt
        if not t[0] <= t_off <= t[-1]:
            continue
        state = _ee_state_at(session, log, t, t_off)[2]
        if state[1] < 0:
            continue
        out[f"{1e3 * dt:+g} ms"] = float(fly(*state, g=g, drag=drag).distance / release["flight"].distance - 1.0)
    return out


def arm_points(session, q) -> np.ndarray:
    """Joint positions of the planar chain at q (eq. (15), of the plant's outputs: ChainKinematics): the first
    joint (the shoulder), each link's end, the tool point last."""
    return session.kinematics.points(q)


def gravity(session) -> float:
    """The gravity of the ball's flight: the one the planned distance was computed with (cosim/plan.py `Plan.g`:
    plan.json release.g, the planner's [plant] gravity_parameter). It had been the plant's parameter named g, or a
    typed 9.81 where the plant had none (a model whose gravity has another name flew at 9.81 without a word)."""
    return session.plan.g


def _drag(cfg, mass: float):
    """The drag model's constants ([ball]; the mass resolved by CosimSession.ball_mass), None without drag."""
    b = cfg.ball
    if not b.get("drag"):
        return None
    return {"mass": float(mass), **{k: float(b[k]) for k in ("radius", "drag_coefficient", "air_density")}}


def vhc_deviation(session, y_q, y_motor) -> dict:
    """max |angle - Phi(theta)| per joint and motor along the co-simulated motion (eq. (7a), (16))."""
    plan = session.plan
    q_pitch = plan.q[: plan.pitch_samples]     # Phi is the swing's: not the braking segment after the release
    theta_plan = session.kinematics.theta(q_pitch, plan.psi)
    # Phi(theta) is defined on the swing segment (trajectory.csv `segment`); without that column, on
    # the last part of the plan where theta increases strictly (a charging segment may revisit theta)
    if plan.swing is not None and plan.swing[: len(q_pitch)].any():
        start = int(np.argmax(plan.swing))
    else:
        bad = np.nonzero(np.diff(theta_plan) <= 0)[0]
        start = int(bad[-1]) + 1 if bad.size else 0
    th = theta_plan[start:]
    if th.size < 3 or np.any(np.diff(th) <= 0):
        return {"theta_range_m": None, "samples": 0, "plan_samples": int(th.size)}
    theta_sim = session.kinematics.theta(y_q, plan.psi)
    inside = (theta_sim >= th[0]) & (theta_sim <= th[-1])
    t_swing = plan.t[start]
    inside[: int(np.ceil(t_swing / session.config.step - 1e-9))] = False  # only once the swing has begun
    out = {"theta_range_m": [float(th[0]), float(th[-1])], "samples": int(inside.sum()), "plan_samples": int(th.size)}
    if not inside.any():
        return out
    # Phi sampled at 1 kHz, interpolated by a cubic spline in theta (linear interpolation would add
    # (dtheta^2 / 8) Phi'' of its own where theta moves fast)
    from scipy.interpolate import CubicSpline

    for i in range(plan.n_joints):
        phi = CubicSpline(th, q_pitch[start:, i])(theta_sim[inside])
        out[f"q{i + 1}"] = float(np.max(np.abs(y_q[inside, i] - phi)))
    for j in range(plan.motor_q.shape[1]):
        phi = CubicSpline(th, plan.motor_q[start: len(q_pitch), j])(theta_sim[inside])
        out[f"delta{session.elastic_joints[j] + 1}"] = float(np.max(np.abs(y_motor[inside, j] - phi)))
    return out


def _violations(values: np.ndarray, lo, hi, names) -> dict:
    lo = np.broadcast_to(np.asarray(lo, float), values.shape[1:])
    hi = np.broadcast_to(np.asarray(hi, float), values.shape[1:])
    excess = np.maximum(values - hi, lo - values)
    over = excess > 1e-9
    worst = float(excess.max()) if excess.size else 0.0
    j = int(np.unravel_index(np.argmax(excess), excess.shape)[1]) if excess.size else 0
    # the worst excess relative to the limit it exceeds (the larger bound's magnitude), comparable across joints
    width = np.maximum(np.abs(lo), np.abs(hi))
    rel = float((np.maximum(excess, 0.0) / np.where(width > 0, width, np.inf)).max()) if excess.size else 0.0
    # how close each joint came: the least distance to the nearer bound (negative: over it), and the use of the
    # limit, |v - mid| / half-range at its peak (|v| / limit for a symmetric limit; 1 = at the limit)
    closest = {}
    for i, name in enumerate(names):
        if values.shape[0] and np.isfinite(lo[i]) and np.isfinite(hi[i]) and hi[i] > lo[i]:
            mid, half = (lo[i] + hi[i]) / 2, (hi[i] - lo[i]) / 2
            closest[name] = {"use_of_limit": float(np.max(np.abs(values[:, i] - mid)) / half),
                             "margin": float(np.min(np.minimum(hi[i] - values[:, i], values[:, i] - lo[i])))}
    return {"count": int(over.sum()), "worst_excess": max(worst, 0.0), "worst_joint": names[j] if over.any() else None,
            "worst_excess_of_limit": rel if over.any() else 0.0, "closest": closest}


# the limit kinds of _run_violations, in its order (a run has those its plan's limits define)
LIMIT_KINDS = ("position", "velocity", "torque", "torque_rate", "motor_position", "motor_velocity", "height")


def _run_violations(session, log, states: slice, ticks: slice) -> dict:
    """Every limit of the plan against the logged states (`states`: rows of log.y) and the torques that act in
    the ticks (`ticks`: rows of log.tau_applied, each held over [t_k, t_k+1)): as commanded before saturation,
    which was computed the command delay earlier (log.tau_raw, by the tick it was computed at), and the rate
    between each applied torque and the one before, the tick before the first included."""
    lim, L, step = session.plan.limits, session.layout, session.config.step
    commands = _computed(ticks, session.command_delay_ticks(), len(log.tau_raw))
    y = log.y[states]
    n = session.plan.n_joints
    joint_names = [f"q{i + 1}" for i in range(n)]
    torque_names = [f"tau{i + 1}" for i in range(n)]
    motor_names = [f"delta{j + 1}" for j in session.elastic_joints]
    mq, mdq = y[:, L["motor_q"]], y[:, L["motor_dq"]]
    viol = {
        "position": _violations(y[:, L["q"]], lim.q_min, lim.q_max, joint_names),
        "velocity": _violations(y[:, L["dq"]], -lim.dq_max, lim.dq_max, joint_names),
        "torque": _violations(log.tau_raw[commands], -lim.tau_max, lim.tau_max, torque_names),
    }
    if lim.tau_rate_max is not None and log.ticks > 1:
        first = max((ticks.start or 0) - 1, 0)
        rate = np.diff(log.tau_applied[first:ticks.stop], axis=0) / step
        viol["torque_rate"] = _violations(rate, -lim.tau_rate_max, lim.tau_rate_max, torque_names)
    if lim.motor_q_min is not None and mq.shape[1]:
        viol["motor_position"] = _violations(mq, lim.motor_q_min, lim.motor_q_max, motor_names)
    if lim.motor_dq_max is not None and mq.shape[1]:
        viol["motor_velocity"] = _violations(mdq, -lim.motor_dq_max, lim.motor_dq_max, motor_names)
    if lim.z_min is not None and len(y):
        # the floor clearance the plan holds the moving joints and the ball holder to: drawn before, never checked
        kin = run_kinematics(session)
        heights = kin.heights(y[:, L["q"]])
        cols = heights.shape[1]
        viol["height"] = _violations(heights, np.full(cols, lim.z_min), np.full(cols, np.inf), kin.height_names())
    return viol


def _computed(ticks: slice, delay: int, n_rows: int) -> slice:
    """The rows of log.tau_raw (by the tick a command was computed at, `n_rows` of them) of the commands that act
    in `ticks`: an open end is the run's end, so the last `delay` commands, which never act, are left out."""
    start = max((ticks.start or 0) - delay, 0)
    stop = n_rows if ticks.stop is None else ticks.stop
    return slice(start, max(min(stop, n_rows) - delay, start))


def compute_metrics(session, log, t, ref, release, transport_stats, plant_parameters, stopped_early=None,
                    payload=None) -> dict:
    cfg, plan, L = session.config, session.plan, session.layout
    n = plan.n_joints
    k_rel = release["tick"] + 1
    # tracking is judged where the plan has samples (it may stop one sample short of the release)
    k_trk = min(k_rel, int(np.searchsorted(t, plan.t[-1] + 1e-9)) - 1)
    y = log.y
    q, mq = y[:, L["q"]], y[:, L["motor_q"]]
    err = (q - ref["q"])[: k_trk + 1]
    merr = (mq - ref["motor_q"])[: k_trk + 1]
    joint_names = [f"q{i + 1}" for i in range(n)]
    torque_names = [f"tau{i + 1}" for i in range(n)]
    motor_names = [f"delta{j + 1}" for j in session.elastic_joints]
    lim = plan.limits
    sl = slice(0, k_rel + 1)      # the states until the release and the tick after it (the release may fall between)
    viol = _run_violations(session, log, sl, slice(0, k_rel))
    # the arm after the release ([run] extra_time): the client's hold of the planned pose, not part of the plan
    after = (_run_violations(session, log, slice(k_rel + 1, None), slice(k_rel, None))
             if session.time_after_release() > 0 and log.ticks > k_rel else None)
    # the same checks on the plan's own samples, to tell inherited violations from co-simulation ones, over the
    # run's span (until the release and the tick after it): the braking's samples after it (braking.csv, part of
    # plan.t) had been counted here, so a margin or an excess of the braking showed as one before the release
    n_plan = int(np.searchsorted(plan.t, k_rel * cfg.step + 1e-9))
    pt, pq, pdq, ptau = plan.t[:n_plan], plan.q[:n_plan], plan.dq[:n_plan], plan.tau[:n_plan]
    viol_plan = {
        "position": _violations(pq, lim.q_min, lim.q_max, joint_names),
        "velocity": _violations(pdq, -lim.dq_max, lim.dq_max, joint_names),
        "torque": _violations(ptau, -lim.tau_max, lim.tau_max, torque_names),
    }
    if lim.tau_rate_max is not None:
        viol_plan["torque_rate"] = _violations(np.diff(ptau, axis=0) / np.diff(pt)[:, None], -lim.tau_rate_max,
                                               lim.tau_rate_max, torque_names)
    if lim.z_min is not None and n_plan:
        heights = session.kinematics.heights(pq)
        viol_plan["height"] = _violations(heights, np.full(heights.shape[1], lim.z_min), np.full(heights.shape[1], np.inf),
                                          session.kinematics.height_names())
    planned = {**session.parameter_defaults, **plan.parameters}    # the plant the plan was made for, by name
    planned_d = plan.planned_distance
    compare_d = release["planned_flight"].distance if cfg.ball.get("drag") else planned_d
    d = release["flight"].distance
    v_cos = math.hypot(*release["state"][2:])
    v_plan = math.hypot(*plan.release_ee[2:])
    sim_time = log.ticks * cfg.step
    ps = session.plant_side
    return {
        "scenario": cfg.scenario.name,
        "scenario_description": cfg.scenario.description,
        "seed": cfg.scenario.seed,
        "friction_compensation": dict(cfg.scenario.friction_compensation),   # what the controller compensated
        "planned_distance_m": planned_d,
        "planned_distance_same_ball_model_m": compare_d,
        "cosim_distance_m": d,
        "distance_error_rel": d / compare_d - 1.0,
        "release_mode": cfg.release,
        "release_time_s": release["time"],
        "planned_release_time_s": plan.release_time,
        "release_state_planned": dict(zip(("x", "z", "xd", "zd"), map(float, plan.release_ee))),
        "release_state_cosim": dict(zip(("x", "z", "xd", "zd"), map(float, release["state"]))),
        "release_speed_error_rel": v_cos / v_plan - 1.0,
        "release_below_floor": bool(release["flight"].below_floor),
        "min_ball_holder_height_m": float(np.min(y[sl, L["ee"]][:, 1])),
        # the landing were the ball let go 5 ms early or late (a gripper's latency), relative to the co-simulated one
        "release_timing_rel": release_timing(session, log, t, release),
        # how the ball and the arm part after the release (None without time simulated after it)
        "ball_clearance": ball_clearance(session, log, t, release),
        "release_angle_error_rad": math.atan2(release["state"][3], release["state"][2]) - math.atan2(plan.release_ee[3], plan.release_ee[2]),
        "max_tracking_error_rad": dict(zip(joint_names, map(float, np.max(np.abs(err), axis=0)))),
        "rms_tracking_error_rad": dict(zip(joint_names, map(float, np.sqrt(np.mean(err**2, axis=0))))),
        "max_tracking_error_deg": dict(zip(joint_names, map(float, np.degrees(np.max(np.abs(err), axis=0))))),
        "max_motor_error_rad": dict(zip(motor_names, map(float, np.max(np.abs(merr), axis=0)))) if merr.size else {},
        "vhc_deviation_rad": vhc_deviation(session, q[sl], mq[sl]),
        "limit_violations": viol,
        "limit_violations_of_the_plan": viol_plan,
        "plan_sample_rate_hz": float(1.0 / np.median(np.diff(plan.t))),
        # the velocity limits checked are the plan's (plan.json limits): in spring mode the compliant link's is k x
        # its motor's, above the LWR4+ figure of the planner's config (a variable-stiffness joint, not the LWR's)
        "velocity_limits_checked": {"qd_max_rad_s": dict(zip(joint_names, map(float, lim.dq_max))),
                                    "compliant_rule": (plan.raw.get("limits") or {}).get("qd_max_compliant_rule")},
        # the ball's mass in the plant, set to 0 at the release (cosim/payload_release.py); None: the plan names no
        # payload, or [run] release_payload = false (the plant keeps it)
        "payload": payload,
        # the time after the release that the run was to simulate ([run] extra_time), and why it ended sooner (a
        # diverged arm), also where not one tick after the release was simulated (after_release is None then)
        "time_after_release_s": session.time_after_release(), "stopped_early": stopped_early,
        # the plan's braking segment after the release (braking.csv), or why it has none (plan.json braking.reason)
        "braking": {"planned": plan.braking_end is not None, "end_s": plan.braking_end,
                    "reason": (plan.raw.get("braking") or {}).get("reason") if plan.braking_end is None else None},
        # None without time simulated after the release; else the braking and the hold (PitchClient.reference)
        "after_release": None if after is None else {
            # from the release instant to the run's end (it had been counted from the tick after the release)
            "simulated_s": float(log.ticks * cfg.step - release["time"]), "hold_after_s": session.hold_after(),
            "braking_planned": session.plan.braking_end is not None,
            # the compliant joints held by their motors after the braking ([controller] compliant_hold, PitchClient)
            "compliant_hold": session.compliant_hold(),
            # how far the arm left its reference there: the planned braking and the hold after it
            "max_tracking_error_deg": dict(zip(joint_names + motor_names, map(float, np.degrees(np.max(np.abs(
                np.hstack([q, mq])[k_rel + 1:] - np.hstack([ref["q"], ref["motor_q"]])[k_rel + 1:]), axis=0))))),
            "stopped_early": stopped_early, "limit_violations": after},
        "commanded_torque_saturated_samples": int(np.sum(np.any(
            (log.tau_raw != log.tau_cmd)[_computed(slice(0, k_rel), session.command_delay_ticks(), len(log.tau_raw))],
            axis=1))),
        "realtime_factor": sim_time / log.wall_time if log.wall_time > 0 else None,
        "simulated_time_s": sim_time,
        "wall_time_s": log.wall_time,
        "ticks": log.ticks,
        "step_s": cfg.step,
        "fmu": str(session.fmu_path),
        "fmu_kind": ps.kind,
        "integrator": getattr(ps, "integrator", "fmu"),
        # each integrator's own setting only: sub-steps are RK4's, the tolerance CVODE's
        "substeps": ps.substeps if getattr(ps, "integrator", "fmu").startswith("rk4") else None,
        "cvode_rtol": ps.rtol if getattr(ps, "integrator", "fmu") == "cvode" else None,
        "loop": getattr(session, "loop_used", "python"),
        "transport": session.transport_used,
        # a scenario's bus faults need a CAN transport: with direct calls they were dropped without a word
        "bus_faults_applied": bool(cfg.scenario.bus_faults) and session.transport_used != "none",
        "transport_stats": transport_stats,
        "commands_lost": int(log.command_lost.sum()),     # over the whole run
        "status_lost": int(log.status_lost.sum()),
        # the ticks up to the release (the span of `limit_violations`)
        "commands_lost_before_release": int(log.command_lost[:k_rel].sum()),
        "status_lost_before_release": int(log.status_lost[:k_rel].sum()),
        "plant_parameters": plant_parameters,
        # what the scenario changed of the plant the plan was made for (friction, mismatch, parameters): plan's and
        # run's value; the plant record's "matches" is of the plan and the FMU against the source, not of this
        "plant_changed_by_scenario": {k: [float(planned[k]), float(v)] for k, v in sorted(plant_parameters.items())
                                      if float(v) != float(planned[k])},
        "controller": {k: v for k, v in cfg.controller.items()},
        "elastic_joints": [j + 1 for j in session.elastic_joints],
        "plan_model": plan.model,
        # the Modelica source read, and how the plan and the FMU were found to be made from it (model/provenance.py)
        "plant_source": getattr(session, "plant_source", None),
        "python": platform.python_version(),
    }
