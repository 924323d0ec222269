"""Figures of a run, after the paper: Fig. 4 (joint angles, velocities, torques and torque rates: reference
against co-simulation, each joint's limits as thick lines of its colour, each elastic joint's motor angle and
velocity in black with its motor's velocity limit, the release and the end of the planned braking marked) and Fig. 3 (release configuration and ball flight, planned against co-simulated). Input: a
RunResult; output: PNG files.
"""
from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def figure_joints(result, path):
    fig = joints_figure(result)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def joints_figure(result):
    """Fig. 4 of `result` as a matplotlib Figure (figure_joints saves it): the axes are angles, velocities,
    torques and torque rates, each line labelled with what it shows (e.g. "ddelta3 co-sim")."""
    plan, log, L = result.plan, result.log, result.layout
    n = plan.n_joints
    # to the release, or through the time simulated after it ([run] extra_time), which was left out
    k = len(result.t) if result.metrics.get("after_release") else result.release["tick"] + 2
    t = result.t[:k]
    y = log.y[:k]
    lim = plan.limits
    fig, axes = plt.subplots(4, 1, figsize=(8, 12.5), sharex=True)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    h = result.config.step
    # the applied torque's rate, tick to tick: the limit the realistic scenario exceeds (23 + 8 samples)
    kk = min(k, len(log.tau_applied))
    rate = np.diff(log.tau_applied[:kk], axis=0) / h
    for i in range(n):
        c = colors[i % len(colors)]
        axes[0].plot(t, np.degrees(result.ref["q"][:k, i]), "--", color=c, lw=1.2, label=f"q{i + 1} plan")
        axes[0].plot(t, np.degrees(y[:, L["q"]][:, i]), "-", color=c, lw=1.0, label=f"q{i + 1} co-sim")
        axes[1].plot(t, np.degrees(result.ref["dq"][:k, i]), "--", color=c, lw=1.2, label=f"dq{i + 1} plan")
        axes[1].plot(t, np.degrees(y[:, L["dq"]][:, i]), "-", color=c, lw=1.0, label=f"dq{i + 1} co-sim")
        axes[2].plot(t, result.ref["tau"][:k, i], "--", color=c, lw=1.2, label=f"tau{i + 1} plan")
        axes[2].step(t[:kk], log.tau_applied[:kk, i], where="post", color=c, lw=1.0, label=f"tau{i + 1} applied")
        axes[3].plot(t[1:kk], rate[:, i], "-", color=c, lw=0.8, label=f"dtau{i + 1}/dt applied")
        bounds = [(axes[0], np.degrees(lim.q_min[i]), np.degrees(lim.q_max[i])),
                  (axes[1], -np.degrees(lim.dq_max[i]), np.degrees(lim.dq_max[i])),
                  (axes[2], -lim.tau_max[i], lim.tau_max[i])]
        if lim.tau_rate_max is not None:
            bounds.append((axes[3], -lim.tau_rate_max[i], lim.tau_rate_max[i]))
        for ax, lo, hi in bounds:
            for v in (lo, hi):
                ax.axhline(v, color=c, lw=2.0, alpha=0.35, label=f"limit {i + 1}" if v == hi else None)
    for j in range(plan.motor_q.shape[1]):
        # each elastic joint's motor, in black (its angle and velocity; the limits of its motor thin): the wrist's
        # motor runs open loop (stiffness 0), so its velocity is what a model error moves first (make sweep)
        jid = result.metrics["elastic_joints"][j]
        axes[0].plot(t, np.degrees(result.ref["motor_q"][:k, j]), "-.", color="k", lw=1.0, label=f"delta{jid} plan")
        axes[0].plot(t, np.degrees(y[:, L["motor_q"]][:, j]), ":", color="k", lw=1.0, label=f"delta{jid} co-sim")
        axes[1].plot(t, np.degrees(result.ref["motor_dq"][:k, j]), "-.", color="k", lw=1.0,
                     label=f"ddelta{jid} plan")
        axes[1].plot(t, np.degrees(y[:, L["motor_dq"]][:, j]), ":", color="k", lw=1.0, label=f"ddelta{jid} co-sim")
        if lim.motor_dq_max is not None:
            for v in (-lim.motor_dq_max[j], lim.motor_dq_max[j]):
                axes[1].axhline(np.degrees(v), color="k", lw=0.8, alpha=0.5,
                                label=f"motor limit {jid}" if v > 0 else None)
    axes[0].set_ylabel("joint angle [deg]")
    axes[1].set_ylabel("joint velocity [deg/s]")
    axes[2].set_ylabel("motor torque [N m]")
    axes[3].set_ylabel("torque rate [N m/s]")
    axes[3].set_xlabel("time [s]")
    braking_end = plan.braking_end if result.metrics.get("after_release") else None
    for ax in axes:
        ax.axvline(result.release["time"], color="grey", lw=0.8, label="release")
        if braking_end is not None and braking_end <= t[-1]:
            ax.axvline(braking_end, color="grey", lw=0.8, ls="--", label="planned braking ends")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6, ncol=4, loc="best")
    m = result.metrics
    axes[0].set_title(f"{m['scenario']}: reference (dashed), co-simulation (solid), limits (thick)", fontsize=10)
    fig.tight_layout()
    return fig


def figure_flight(result, path):
    L = result.layout
    k = result.release["tick"] + 2
    ee = result.log.y[:k, L["ee"]]
    fig, ax = plt.subplots(figsize=(9, 5))
    pf, cf = result.release["planned_flight"], result.release["flight"]
    # the planned release state flown with the configured ball model (with drag, not the plan's eq. (2) distance)
    planned = f"planned flight, d = {pf.distance:.3f} m"
    if result.config.ball.get("drag"):
        planned += f" (the plan's eq. (2), no drag: {result.metrics['planned_distance_m']:.3f} m)"
    ax.plot(pf.x, pf.z, "--", color="C0", label=planned)
    ax.plot(cf.x, cf.z, "-", color="C3", label=f"co-simulated flight, d = {cf.distance:.3f} m")
    ax.plot(ee[:, 0], ee[:, 1], "-", color="C2", lw=1.0, label="ball holder to the release (co-sim)")
    arm = result.release.get("arm")
    if arm is not None:  # the arm at the release (eq. (15)), co-simulated
        ax.plot(arm[:, 0], arm[:, 1], "o-", color="0.3", lw=3, ms=5, label="arm at release (co-sim)")
    rp, rc = result.plan.release_ee, result.release["state"]
    ax.plot([rp[0]], [rp[1]], "o", color="C0", label="planned release point")
    ax.plot([rc[0]], [rc[1]], "x", color="C3", label="co-simulated release point")
    ax.axhline(0.0, color="k", lw=1.5)
    z_min = (result.plan.raw.get("limits") or {}).get("z_min")
    if z_min:   # the floor clearance the plan holds the ball holder and the joints to
        ax.axhline(float(z_min), color="k", lw=0.8, ls=":", label=f"z_min = {float(z_min):g} m")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("z [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"ball flight ({'quadratic drag' if result.config.ball.get('drag') else 'eq. (1), no drag'}), "
                 f"scenario {result.metrics['scenario']}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
