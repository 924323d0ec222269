"""Stage 1: the release state of the longest pitch (eq. (1)-(4)).

Inputs: `ChainDynamics` (kinematics x, z, xd, zd of the plant's outputs), `PlannerConfig`
(limits, psi given or free, mode, gain k), plant parameter vector p.
Output: `Stage1Result` with the optimal release configuration q_e and link velocities
qd_e, the motor velocity at release (qd_c = k * ddelta_c, section II.B), d_opt of eq. (2),
psi, the active limits and every local optimum of the multi-start.

Problem (4): max d(q_e, qd_e) of eq. (2) s.t. q_e in [q_min, q_max], qd_e in velocity
bounds, arctan(zd_e / xd_e) = psi (written as zd cos psi - xd sin psi = 0 with the
velocity pointing forward; dropped when psi is free), the release height z_e >= z_min and the
clearance z_e - zd_e t_c >= z_min (an upward release comes from below z_e; the swing keeps the
ball holder above z_min, so it needs room: t_c = [release] clearance_time), the heights of the moving
joints >= z_min (stage 2's floor clearance of the arm, at the release),
and the acos guard of eq. (16) at the release point (stage 2 solves q_c from theta there).
Velocity bounds of the compliant link: mode `lwr` min(qd_max_c, k * motor_qd_max)
(every joint capped by the LWR limit, section IV.A); mode `spring` k * motor_qd_max
(a physical spring: the motor keeps its limit, the link may go k times faster).
The NLP is non-convex: `multistart` deterministic starts with forward velocities, then `multistart_other_signs`
with the other sign patterns (`other_velocity_signs`; numpy seed `seed`), best kept.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from model.ballistics import pitch_distance

from .errors import PlanError
from .nlp import solve_nlp


@dataclass
class Stage1Result:
    q_e: np.ndarray            # link angles at release (rad), link order
    qd_e: np.ndarray           # link velocities at release (rad/s)
    motor_qd_e: float          # motor velocity of the compliant joint = qd_c / k
    psi: float                 # release angle (rad)
    d_opt: float               # eq. (2) at the optimum (m)
    k: float
    release: dict              # x, z, xd, zd, speed
    active: list[str]
    local_optima: list[float] = field(default_factory=list)
    solver: dict = field(default_factory=dict)


def compliant_velocity_cap(cfg, dyn, k: float) -> float:
    """Bound on |qd_c| at release for mode `lwr` / `spring` (section II.B, IV.A)."""
    ic = dyn.link_names.index(dyn.compliant_link)
    spring_cap = k * cfg.limits.motor_qd_max
    return min(cfg.limits.qd_max[ic], spring_cap) if cfg.mode == "lwr" else spring_cap


def _below_z_min(dyn, cfg, p, qf, ql) -> str:
    """The points (moving joints, ball holder) whose highest position within the joint ranges is below z_min,
    as a phrase for the error, or "": each height maximised over the link angles alone (a small NLP, three
    starts), only after stage 1 has failed."""
    lim = cfg.limits
    heights = dyn.heights(qf, p)
    labels = [f"joint {pt + 1}" for pt in dyn.moving_points[:-1]] + ["the ball holder"]
    low = []
    for j, label in enumerate(labels):
        solver = ca.nlpsol("highest", "ipopt", {"x": ql, "f": -heights[j]},
                           {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes"})
        top = max(-float(solve_nlp(solver, x0=x0, lbx=lim.q_min, ubx=lim.q_max)["f"])
                  for x0 in np.linspace(lim.q_min, lim.q_max, 5)[1:4])
        if top < lim.z_min:
            low.append(f"{label} reaches at most {top:.3f} m")
    return (f"z_min = {lim.z_min} m is out of reach: " + ", ".join(low)) if low else ""


def other_velocity_signs(n: int) -> list[np.ndarray]:
    """Sign patterns of the start velocities after the forward starts, in the order the starts take them: all
    backward first (the default plan's overhead throw has every velocity at its lower limit), then the mixed ones.

    Why: with every start forward (as before 2026-12-17) the multistart missed the overhead throw at psi 25-35
    deg (d_opt 1.12-1.14 instead of 1.92-1.74 m) and the second chain's best throw at psi 45-65 deg; with 12 of
    these after the 6 forward starts, stage 1 found the best known optimum in all of 100 cases, and the optima
    that the forward starts found stay the ones kept (DESIGN_NOTES.md, stage 1)."""
    mixed = [np.array(c, dtype=float) for c in itertools.product((1.0, -1.0), repeat=n) if len(set(c)) > 1]
    return [-np.ones(n)] + mixed


def solve_stage1(dyn, cfg, p: np.ndarray, k: float, *, qd_cap_c: float | None = None, quiet: bool = True,
                 extra_starts: list | None = None) -> Stage1Result:
    """Solve (4) by multi-start IPOPT; `qd_cap_c` overrides the compliant-link velocity cap (rigid comparison).

    `extra_starts`: earlier optima (q_e, qd_e) tried after the random starts, e.g. the rigid optimum in
    `spring` mode, a feasible point of the looser problem: the spring bound is then never below it.
    """
    lim = cfg.limits
    n = len(dyn.link_names)
    ic = dyn.link_names.index(dyn.compliant_link)
    g = float(p[dyn.plant.parameter_names.index(cfg.gravity_parameter)])
    cap_c = compliant_velocity_cap(cfg, dyn, k) if qd_cap_c is None else qd_cap_c
    vmax = np.array(lim.qd_max, dtype=float)
    vmax[ic] = cap_c
    ql = ca.SX.sym("q", n)
    vl = ca.SX.sym("v", n)
    # full coordinate vector: links at their position, the motor does not enter the kinematics
    qf = ca.SX.zeros(dyn.npos)
    vf = ca.SX.zeros(dyn.npos)
    for j, i in enumerate(dyn.link_idx):
        qf[i] = ql[j]
        vf[i] = vl[j]
    x, z, xd, zd = ca.vertsplit(dyn.kinematics(qf, vf, p))
    d = pitch_distance(x, z, xd, zd, g)
    psi = ca.atan2(zd, xd) if cfg.psi is None else cfg.psi
    a, R, ph = dyn.theta_sinusoid(qf, psi, p)
    theta = dyn.theta(qf, psi, p)
    guard_arg = (theta - a) / R
    names, gs, lbg, ubg = [], [], [], []
    names += ["release height z_min"]; gs += [z]; lbg += [lim.z_min]; ubg += [ca.inf]
    # the ball holder must stay above z_min along the whole swing (stage 2 path constraint); a release
    # moving upwards comes from below z_e, so the height the tool had `clearance_time` before release
    # on a straight path, z_e - zd_e t_c, must be above z_min as well
    names += ["release clearance z_e - zd_e t_c >= z_min"]; gs += [z - zd * cfg.clearance_time]; lbg += [lim.z_min]; ubg += [ca.inf]
    names += ["forward release (xd > 0)"]; gs += [xd]; lbg += [1e-3]; ubg += [ca.inf]
    if cfg.psi is not None:
        names += ["release angle psi"]; gs += [zd * np.cos(cfg.psi) - xd * np.sin(cfg.psi)]; lbg += [0.0]; ubg += [0.0]
        names += ["release direction"]; gs += [xd * np.cos(cfg.psi) + zd * np.sin(cfg.psi)]; lbg += [1e-3]; ubg += [ca.inf]
    names += ["acos guard of eq. (16) at release"]; gs += [guard_arg]; lbg += [-1 + cfg.guard]; ubg += [1 - cfg.guard]
    # the moving joints at or above z_min too, as stage 2 keeps them along the whole swing ("height z_min"): a
    # release pose with a joint below it is no stage-2 release state, so its d would be no bound to reach (a
    # z_min of 1 m, above the elbow's reach, passed stage 1 and failed the swings after 46 s)
    joint_heights = dyn.heights(qf, p)[:-1]
    for j, pt in enumerate(dyn.moving_points[:-1]):
        names += [f"height of joint {pt + 1} >= z_min"]; gs += [joint_heights[j]]; lbg += [lim.z_min]; ubg += [ca.inf]
    w = ca.vertcat(ql, vl)
    lbw = np.r_[lim.q_min, -vmax]
    ubw = np.r_[lim.q_max, vmax]
    nlp = {"x": w, "f": -d, "g": ca.vertcat(*gs)}
    # show_eval_warnings off: a trial point where the sqrt of (2) is of a negative number (a release below the
    # landing height, moving down) evaluates to NaN and IPOPT cuts its step back; CasADi's warning per such
    # point was printed even under --quiet (psi 89.5 deg: eight of them, on a plan that then succeeds)
    opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes", "ipopt.max_iter": 500, "ipopt.tol": 1e-10,
            "show_eval_warnings": False}
    solver = ca.nlpsol("stage1", "ipopt", nlp, opts)
    rng = np.random.default_rng(cfg.seed)
    best, optima, stats = None, [], []
    starts = []
    signs = other_velocity_signs(n)
    for s in range(cfg.multistart + cfg.multistart_other_signs):
        w0 = np.r_[rng.uniform(lim.q_min, lim.q_max), rng.uniform(-vmax, vmax)]
        # velocities of 0.5-1 x their caps (the optimum has them at their caps): forward, then of the other signs
        sign = 1.0 if s < cfg.multistart else signs[(s - cfg.multistart) % len(signs)]
        w0[n:] = (np.abs(w0[n:]) * 0.5 + 0.5 * vmax) * sign
        starts.append(w0)
    starts += [np.r_[np.asarray(q, float), np.clip(np.asarray(v, float), -vmax, vmax)] for q, v in (extra_starts or [])]
    for w0 in starts:
        sol = solve_nlp(solver, x0=w0, lbx=lbw, ubx=ubw, lbg=lbg, ubg=ubg)
        st = solver.stats()
        ok = st["success"]
        stats.append(st["return_status"])
        if not ok:
            continue
        dv = -float(sol["f"])
        optima.append(dv)
        if best is None or dv > best[0] + 1e-9:
            best = (dv, np.array(sol["x"]).ravel(), np.array(sol["g"]).ravel())
    if best is None:
        low = _below_z_min(dyn, cfg, p, qf, ql)
        raise PlanError(
            f"stage 1 (eq. (4)) found no feasible release state in {len(starts)} starts (IPOPT: {sorted(set(stats))}); "
            "the limits or the release angle psi cannot be met" + (f"; {low}" if low else ""),
            binding=[f"release angle psi = {np.degrees(cfg.psi):.1f} deg" if cfg.psi is not None else "position/velocity limits",
                     f"release height and joint heights >= z_min = {lim.z_min} m"],
        )
    dv, wopt, gopt = best
    q_e, qd_e = wopt[:n], wopt[n:]
    active = []
    for j in range(n):
        nm = dyn.link_names[j]
        if abs(q_e[j] - lim.q_min[j]) < 1e-5:
            active.append(f"{nm} position min")
        if abs(q_e[j] - lim.q_max[j]) < 1e-5:
            active.append(f"{nm} position max")
        if abs(abs(qd_e[j]) - vmax[j]) < 1e-5 * vmax[j]:
            active.append(f"{nm} velocity {'max' if qd_e[j] > 0 else 'min'}" + (" (compliant cap)" if j == ic else ""))
    for nm, gv, lo, hi in zip(names, gopt, lbg, ubg):
        if lo != hi and (abs(gv - lo) < 1e-6 or abs(gv - hi) < 1e-6):
            active.append(nm)
    qf0 = np.zeros(dyn.npos)
    vf0 = np.zeros(dyn.npos)
    qf0[dyn.link_idx] = q_e
    vf0[dyn.link_idx] = qd_e
    xe, ze, xde, zde = np.array(dyn.kinematics(qf0, vf0, p)).ravel()
    psi_e = float(np.arctan2(zde, xde)) if cfg.psi is None else cfg.psi
    return Stage1Result(
        q_e=q_e, qd_e=qd_e, motor_qd_e=float(qd_e[ic] / k), psi=psi_e, d_opt=dv, k=k,
        release={"x": float(xe), "z": float(ze), "xd": float(xde), "zd": float(zde), "speed": float(np.hypot(xde, zde))},
        active=active, local_optima=sorted(set(round(o, 6) for o in optima), reverse=True),
        solver={"starts": len(starts), "successful": len(optima), "statuses": sorted(set(stats))},
    )
