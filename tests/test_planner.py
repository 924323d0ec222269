"""Planner checks (issue 3): limits at every 1 kHz sample re-evaluated on the plant, distance vs d_opt,
charging segments, spring mode, a second chain, clear failures, determinism.

The plans use small grids and degrees so that the module stays fast; one session-scoped plan per config.
"""
from __future__ import annotations

import copy
import json
import math
import re
import subprocess
import sys
import tomllib
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest

from model import load_plant
from planner import PlanError, plan
from planner.config import load_config
from planner.dynamics import build_dynamics, column_names

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ROOT / "planner" / "configs" / "lwr4plus.toml"
RTOL = 1e-6   # relative tolerance of a limit check at 1 kHz: round-off only (the planner's verify loop tightens limits)


def small(cfg: dict, **vhc) -> dict:
    c = copy.deepcopy(cfg)
    c["vhc"].update({"degree": 5, "grid": 24, "starts": 2, **vhc})
    c["release"]["multistart"] = 6
    return c


@pytest.fixture(scope="session")
def base_cfg():
    with open(DEFAULT, "rb") as f:
        return tomllib.load(f)


@pytest.fixture(scope="session")
def lwr_plan(base_cfg, tmp_path_factory):
    out = tmp_path_factory.mktemp("plan") / "lwr"
    return plan(small(base_cfg), out_dir=out), out


def plant_and_dynamics(res):
    """The plan's plant (its Modelica model through pymoca) and the ChainDynamics the planner built on it."""
    plant = load_plant(res.plant_name)
    return plant, build_dynamics(plant, res.config.stiffness_parameter)


def check_limits(res, rtol=RTOL, continuity=True, params=None):
    """Re-evaluate the plant at every sample: torques by inverse dynamics from plant.residual, limits. `params`:
    the plant parameters per sample (columns; default plan.json's at every sample)."""
    cfg = res.config
    plant, dyn = plant_and_dynamics(res)
    names = column_names(dyn)
    fr = res.trajectory
    p = plant.parameter_vector(res.parameters) if params is None else params
    mname = names[dyn.compliant_motor]
    Q = np.array([fr[names[n]] for n in plant.positions])
    V = np.array([fr["d" + names[n]] for n in plant.positions])
    A = np.array([fr["dd" + names[n]] if n != dyn.compliant_motor else fr["dd" + mname] for n in plant.positions])
    u = np.array([fr[n] for n in plant.input_names])
    r = np.array(plant.residual.map(Q.shape[1])(Q, V, A, u, p))
    assert np.max(np.abs(r)) < 1e-6 * max(1.0, np.max(np.abs(u))), "CSV torques are not the plant's inverse dynamics"
    lim = cfg.limits
    for j, n in enumerate(dyn.link_names):
        q = fr[names[n]].to_numpy()
        span = lim.q_max[j] - lim.q_min[j]
        assert q.min() >= lim.q_min[j] - rtol * span and q.max() <= lim.q_max[j] + rtol * span, f"position {n}"
        cap = lim.qd_max[j]
        if n == dyn.compliant_link and cfg.mode == "spring":
            cap = res.release["k"] * lim.motor_qd_max
        assert np.max(np.abs(fr["d" + names[n]])) <= cap * (1 + rtol), f"velocity {n}"
        if cfg.limit_after_release:
            # the tick after the release: the last command is held, the arm keeps its last acceleration
            v_next = fr["d" + names[n]].iloc[-1] + fr["dd" + names[n]].iloc[-1] / cfg.sample_rate
            assert abs(v_next) <= cap * (1 + rtol), f"velocity {n} one tick after the release: {abs(v_next) / cap:.5f}"
    assert np.max(np.abs(fr[mname])) <= max(abs(lim.motor_q_min), abs(lim.motor_q_max)) * (1 + rtol)
    assert np.max(np.abs(fr["d" + mname])) <= lim.motor_qd_max * (1 + rtol), "motor velocity"
    if cfg.limit_after_release:
        v_next = fr["d" + mname].iloc[-1] + fr["dd" + mname].iloc[-1] / cfg.sample_rate
        assert abs(v_next) <= lim.motor_qd_max * (1 + rtol), "motor velocity one tick after the release"
    for k, n in enumerate(plant.input_names):
        assert np.max(np.abs(fr[n])) <= lim.tau_max[k] * (1 + rtol), f"torque {n}"
        rate = np.diff(fr[n].to_numpy()) / np.diff(fr["t"].to_numpy())
        assert np.max(np.abs(rate)) <= lim.tau_rate_max[k] * (1 + rtol), f"torque rate {n}: {np.max(np.abs(rate))}"
    # the tool point and every moving joint stay above z_min along the whole plan (not only at release)
    heights = np.array(dyn.heights.map(Q.shape[1])(Q, p))
    assert heights.min() >= lim.z_min - 1e-9, f"height {heights.min():.4f} m below z_min {lim.z_min} m"
    # the gain of section II.B at the release (stage 1: qd_e of the compliant link = k x its motor's velocity)
    v_link, v_motor = fr["d" + names[dyn.compliant_link]].iloc[-1], fr["d" + mname].iloc[-1]
    assert v_link == pytest.approx(res.release["k"] * v_motor, rel=1e-6), (v_link / v_motor, res.release["k"])
    if not continuity:
        return
    # continuity of the chained trajectory (position and velocity) at 1 kHz
    dt = 1.0 / cfg.sample_rate
    for n in plant.positions:
        q = fr[names[n]].to_numpy()
        v = fr["d" + names[n]].to_numpy()
        assert np.max(np.abs(np.diff(q))) <= np.max(np.abs(v)) * dt * 1.5 + 1e-6, f"position jump {n}"
        acc = np.abs(fr["dd" + (names[n] if n != dyn.compliant_motor else mname)].to_numpy())
        assert np.max(np.abs(np.diff(v))) <= np.max(acc) * dt * 1.5 + 1e-6, f"velocity jump {n}"


def test_lwr_plan_limits_and_outputs(lwr_plan):
    res, out = lwr_plan
    check_limits(res)
    cols = list(pd.read_csv(out / "trajectory.csv", nrows=1).columns)
    assert cols[:15] == ["t", "q1", "q2", "q3", "dq1", "dq2", "dq3", "ddq1", "ddq2", "ddq3", "delta3", "ddelta3", "tau1", "tau2", "tau3"]
    pj = json.loads((out / "plan.json").read_text())
    for key in ("t_e", "theta_e", "psi", "state"):
        assert key in pj["release"]
    assert pj["plant"]["model"] == "LWRPitch.LWR4PlusPitch"
    assert (out / "release.png").stat().st_size > 1000
    d = pj["distance"]
    assert d["within_1_percent"] or d["limited_by"], "a plan short of d_opt must say what stops it"
    assert d["planned"] <= d["d_opt"] * (1 + 1e-3)
    # lwr mode: every k >= 1 has the same d_opt, so the k that gave no plan would plan no longer
    if d["k_search"]["nearest_k_without_plan"] is not None:
        assert d["k_search"]["d_opt_there"] == pytest.approx(d["d_opt"], rel=1e-9)
    # the sampled release matches plan.json (test_the_release_is_on_a_sample: the last sample is at t_e)
    assert abs(res.trajectory["t"].iloc[-1] - pj["release"]["t_e"]) < 1e-12
    # the torque-rate columns are the rates of the torque columns (a 1000 x too small dtau had passed: nothing read
    # them; check_limits recomputes the rates from tau)
    tr = pd.read_csv(out / "trajectory.csv")
    for k in (1, 2, 3):
        np.testing.assert_allclose(tr[f"dtau{k}"], np.gradient(tr[f"tau{k}"], tr["t"]), rtol=1e-6, atol=1e-3)
        assert np.max(np.abs(tr[f"dtau{k}"])) > 100.0


def test_the_release_is_on_a_sample_after_a_hold_at_the_held_pose(lwr_plan):
    """The plan holds its held pose for less than one sample period before the onset (plan.json
    `timing.hold_duration`), so that t_e is a sample's time and trajectory.csv's last row is plan.json's release
    state: a controller commanding at the sample rate opens the gripper at t_e, not up to a period after it
    (before, t_e fell between two samples: 0.86 ms before the next in the default plan)."""
    res, _ = lwr_plan
    tr, pj, rate = res.trajectory, res.plan, res.config.sample_rate
    timing, segments = pj["timing"], pj["segments"]
    hold, t_e = timing["hold_duration"], pj["release"]["t_e"]
    assert 0 <= hold < 1.0 / rate
    assert t_e == pytest.approx(hold + timing["onset_duration"] + timing["swing_duration"], abs=1e-12)
    n_e = round(t_e * rate)
    assert abs(t_e * rate - n_e) < 1e-9 and len(tr) == n_e + 1 == timing["samples"]
    for col, value in pj["release"]["state"].items():
        assert tr[col].iloc[-1] == pytest.approx(value, abs=1e-9), col
    assert segments[0]["t_start"] == hold and segments[1]["t_start"] == pytest.approx(hold + timing["onset_duration"])
    # t = 0 is the held pose at rest; every later sample is the onset's, shifted by the hold
    q0, v0, _, tau0, _ = res.onset.sample(np.array([0.0]))
    q1, v1, _, tau1, _ = res.onset.sample(np.array([1.0 / rate - hold]))
    plant, dyn = plant_and_dynamics(res)
    names = column_names(dyn)
    for n in plant.positions:
        i = dyn.pos_index[n]
        assert tr[names[n]].iloc[0] == segments[0]["held_pose"][names[n]] == q0[i, 0]
        assert abs(tr["d" + names[n]].iloc[0]) < 1e-12
        assert tr["d" + names[n]].iloc[1] == pytest.approx(v1[i, 0], abs=1e-12)
    assert np.allclose(tr[plant.input_names].iloc[0], tau0[:, 0])
    assert np.allclose(tr[plant.input_names].iloc[1], tau1[:, 0])


def test_braking_brings_the_arm_to_rest_within_every_limit(lwr_plan):
    """The segment after the release (planner/braking.py): braking.csv continues trajectory.csv's 1 kHz grid, and
    the two together are one motion of the plant (check_limits: torques by the plant's inverse dynamics, every
    limit, no jump in position or velocity across the release), which ends at rest in a static equilibrium."""
    res, out = lwr_plan
    check_braking(res, out)
    assert "release_reshaped" not in res.plan["braking"]     # the default release has a braking as it is


def test_release_figure_draws_every_segments_path_with_its_length_and_the_rest_after_the_braking(lwr_plan):
    """release.png (Fig. 3): the ball holder's path of each segment, the braking's after the release too, each
    labelled with its length (the onset's, 2 mm, is otherwise hidden under the held pose's marker),
    recomputed here from model/kinematics' tool point; the arm at rest ends the braking's path."""
    import matplotlib.pyplot as plt

    from model.kinematics import link_positions, tool_point
    from planner.outputs import release_figure

    res, _ = lwr_plan
    plant, dyn = plant_and_dynamics(res)
    names = column_names(dyn)
    p = plant.parameter_vector(res.parameters)
    frames = {"trajectory": res.trajectory, "braking": res.braking.frame}
    q_e = np.array([res.trajectory[names[n]].iloc[-1] for n in plant.positions])
    fig = release_figure(dyn, p, frames["trajectory"], q_e, res.plan, frames["braking"])
    try:
        lines = {ln.get_label(): ln for ln in fig.axes[0].get_lines()}
        tool = tool_point(plant)
        expected = []
        for fr in frames.values():
            for seg in dict.fromkeys(fr["segment"]):
                q = fr.loc[fr["segment"] == seg, [names[n] for n in link_positions(plant)]].to_numpy()
                xz = np.array(tool.map(len(q))(q.T, p))
                length = float(np.sum(np.hypot(*np.diff(xz, axis=1))))
                label = f"ball holder path ({seg}, " + (f"{1e3 * length:.1f} mm)" if length < 0.01 else
                                                        f"{1e3 * length:.0f} mm)" if length < 0.1 else f"{length:.2f} m)")
                assert label in lines, (label, list(lines))
                expected.append(seg)
                path = lines[label].get_xydata().T
                np.testing.assert_allclose(path, xz, rtol=0, atol=1e-12)
        assert expected == ["onset", "swing", "braking"]
        rest = lines["at rest after the braking"].get_xydata()
        np.testing.assert_allclose(rest[-1], path[:, -1], rtol=0, atol=1e-9)   # the braking's path ends at its tool
    finally:
        plt.close(fig)


def test_a_sample_that_is_not_finite_fails_the_1khz_check(lwr_plan):
    """A NaN passes every limit comparison (NaN > limit is false): the 1 kHz check of the plan's own samples let
    one through as within the limits; it is a PlanError naming the sample."""
    from planner.verify import check_samples

    res, _ = lwr_plan
    plant, dyn = plant_and_dynamics(res)
    params = plant.parameter_vector(res.parameters)
    frame = res.trajectory.copy()
    assert not check_samples(dyn, res.config, res.swing.k, SimpleNamespace(frame=frame), params).violations
    frame.loc[100, "dq2"] = np.nan
    with pytest.raises(PlanError, match=r"samples are not finite: dq2 = nan at sample 100 \(t = 0\.1000 s"):
        check_samples(dyn, res.config, res.swing.k, SimpleNamespace(frame=frame), params)


@pytest.mark.parametrize("column, factor, message", [
    # the swing's accelerations 10 % off: they no longer integrate to its velocities, and the passive row no longer
    # holds (the ODE of Y without its factor 2, eq. (10), had planned, passed every limit and landed 0.58 m short)
    ("ddq2", 1.1, r"q\[2\]'s velocity and acceleration disagree between t = \S+ and \S+ s \(swing segment\)"),
    ("ddq2", 1.1, r"the passive row of eq\. \(8a\) is [0-9.e-]+ N m at t = \S+ s \(swing segment"),
    # the swing's time stretched by 10 %: its positions and velocities disagree
    ("t", 1.1, r"\S+'s position and velocity disagree"),
])
def test_samples_that_are_not_a_motion_of_the_plant_fail_the_1khz_check(lwr_plan, column, factor, message):
    """verify._require_a_motion: each sample's torques are recomputed on the plant, so a sample alone cannot
    tell a time parametrisation that disagrees with the reduced dynamics; consecutive samples and the passive
    row do. A PlanError, not a violation: no tightened limit mends it."""
    from planner.verify import MOTION_TOL, check_samples

    res, _ = lwr_plan
    plant, dyn = plant_and_dynamics(res)
    params = plant.parameter_vector(res.parameters)
    frame = res.trajectory.copy()
    good = check_samples(dyn, res.config, res.swing.k, SimpleNamespace(frame=frame), params)
    assert max(good.motion_residual.values()) < MOTION_TOL / 4 and good.passive_residual < 1e-9
    assert res.plan["verification"]["motion_residual_max"] == pytest.approx(good.motion_residual)
    swing = frame["segment"] == "swing"
    frame.loc[swing, column] = frame.loc[swing, column] * factor
    with pytest.raises(PlanError, match=message):
        check_samples(dyn, res.config, res.swing.k, SimpleNamespace(frame=frame), params)


@pytest.mark.parametrize("column", ["dddelta3", "ddelta3", "dq2"])
def test_a_one_sample_spike_is_not_a_motion(lwr_plan, column):
    """One sample's motor acceleration (which the passive row does not see), motor velocity or link velocity off by
    a tenth of its peak: an error estimate from the samples' own second differences had excused such a spike."""
    from planner.verify import check_samples

    res, _ = lwr_plan
    plant, dyn = plant_and_dynamics(res)
    params = plant.parameter_vector(res.parameters)
    frame = res.trajectory.copy()
    j = int(np.flatnonzero(frame["segment"].to_numpy() == "swing")[len(frame) // 4])
    frame.loc[j, column] += 0.1 * float(np.max(np.abs(frame[column])))
    with pytest.raises(PlanError, match=r"not a motion of the plant: .*disagree"):
        check_samples(dyn, res.config, res.swing.k, SimpleNamespace(frame=frame), params)


@pytest.mark.parametrize("every", [2, 4, 10])
def test_the_motion_check_passes_the_same_motion_sampled_coarser(lwr_plan, every):
    """[output] sample_rate may be 10 Hz .. 100 kHz: the trapezoid rule's error grows as h^2, and a fixed tolerance
    tuned at 1 kHz had refused the default plan at 500, 200 and 100 Hz (its braking dropped, at 100 Hz every swing
    candidate). The default plan's samples taken every `every`-th (500, 250, 100 Hz) are the same motion."""
    import dataclasses

    from planner.verify import MOTION_TOL, check_samples

    res, _ = lwr_plan
    plant, dyn = plant_and_dynamics(res)
    params = plant.parameter_vector(res.parameters)
    fr = res.trajectory
    rows = sorted(set(range(0, len(fr), every)) | {len(fr) - 1})
    coarse = fr.iloc[rows].reset_index(drop=True)
    cfg = dataclasses.replace(res.config, sample_rate=res.config.sample_rate / every)
    found = check_samples(dyn, cfg, res.swing.k, SimpleNamespace(frame=coarse), params).motion_residual
    assert max(found.values()) < MOTION_TOL, found


def test_the_1khz_check_finds_an_excess_of_a_thousandth_of_each_limit(lwr_plan):
    """verify.check_samples, the planner's own judge of every 1 kHz sample: each limit moved to 0.1 % inside the
    plan's peak (position, velocity, torque, torque rate, height) is a violation of that limit and joint, named.
    A 1 % tolerance put into the check had passed the fast tests (the default plan needs no verify round)."""
    import dataclasses

    from planner.verify import check_samples

    res, _ = lwr_plan
    plant, dyn = plant_and_dynamics(res)
    params = plant.parameter_vector(res.parameters)
    traj = SimpleNamespace(frame=res.trajectory)
    cfg, lim = res.config, res.config.limits
    base = check_samples(dyn, cfg, res.swing.k, traj, params)
    assert not base.violations
    q2, dq2 = res.trajectory["q2"].to_numpy(), res.trajectory["dq2"].to_numpy()
    heights = np.array(dyn.heights.map(len(q2))(np.array([res.trajectory[column_names(dyn)[n]].to_numpy()
                                                          for n in plant.positions]), params))

    def inside(values, limit):      # a limit 0.1 % inside the peak of |values|
        return float(np.max(np.abs(values))) * (1 - 1e-3) if limit else None

    q1, motor_v = res.trajectory["q1"].to_numpy(), res.trajectory["ddelta3"].to_numpy()
    i_q1, i_q2, i_motor = (plant.positions.index(n) for n in ("q[1]", "q[2]", "wrist.delta"))
    moved = [("q_max", "q_max", [lim.q_max[0], float(np.max(q2)) - 1e-3, lim.q_max[2]], i_q2),
             ("q_min", "q_min", [float(np.min(q1)) + 1e-3, lim.q_min[1], lim.q_min[2]], i_q1),
             ("qd", "qd_max", [lim.qd_max[0], inside(dq2, 1), lim.qd_max[2]], i_q2),
             ("qd", "motor_qd_max", inside(motor_v, 1), i_motor),
             ("tau", "tau_max", [lim.tau_max[0], inside(base.tau[1], 1), lim.tau_max[2]], 1),
             ("tau", "tau_max", [inside(base.tau[0], 1), lim.tau_max[1], lim.tau_max[2]], 0),
             ("tau_rate", "tau_rate_max", [lim.tau_rate_max[0], inside(base.tau_rate[1], 1), lim.tau_rate_max[2]], 1),
             ("z", "z_min", float(heights.min()) + 1e-3, None)]
    for kind, field_name, value, index in moved:
        tight = dataclasses.replace(cfg, limits=dataclasses.replace(lim, **{field_name: value}))
        found = check_samples(dyn, tight, res.swing.k, traj, params).violations
        assert found and {v.limit for v in found} == {kind}, (kind, field_name, found)
        assert index is None or {v.index for v in found} == {index}, (kind, field_name, found)


def test_theta_of_time_on_the_fine_table_is_exact_for_a_piecewise_linear_thetad_squared():
    """trajectory.theta_at, the time parametrisation t(theta) inverted (mind the start at rest): with Y = thetad^2
    = 4 theta, thetadd = 2 and theta = t^2 exactly from rest; on a table of other slopes theta is continuous at the
    table's points and its derivative is sqrt(Y) (a quarter of the t^2 term made a half had passed every plan
    test: a mutation review)."""
    from planner.trajectory import theta_at

    def table(theta_f, Y_f):
        dt = 2 * np.diff(theta_f) / (np.sqrt(Y_f[:-1]) + np.sqrt(Y_f[1:]))
        return np.concatenate([[0.0], np.cumsum(dt)])

    theta_f = np.linspace(0.0, 1.0, 11)
    Y_f = 4.0 * theta_f
    t_f = table(theta_f, Y_f)
    t = np.linspace(0.0, t_f[-1], 1001)
    th, Y = theta_at(t, theta_f, Y_f, t_f)
    np.testing.assert_allclose(th, t**2, rtol=0, atol=1e-12)
    np.testing.assert_allclose(Y, 4 * t**2, rtol=0, atol=1e-12)
    # other slopes, from a moving start: continuous, and d theta / dt = sqrt(Y)
    Y_f = np.array([0.5, 0.9, 0.7, 1.6, 2.0, 1.2, 1.3, 2.5, 3.0, 2.2, 2.8])
    t_f = table(theta_f, Y_f)
    th_f, Y_at_f = theta_at(t_f, theta_f, Y_f, t_f)
    np.testing.assert_allclose(th_f, theta_f, rtol=0, atol=1e-12)
    np.testing.assert_allclose(Y_at_f, Y_f, rtol=0, atol=1e-12)
    t = np.linspace(0.0, t_f[-1], 20001)
    th, Y = theta_at(t, theta_f, Y_f, t_f)
    np.testing.assert_allclose(np.gradient(th, t)[1:-1], np.sqrt(Y)[1:-1], rtol=0, atol=2e-3)


def swing_at_release(res, col: str) -> float:
    """trajectory.csv's column `col` at the release t_e: its last sample, which is at t_e (the plan's hold before
    the onset puts t_e on a sample; across t_e the ball's leaving steps the accelerations)."""
    tr, t_e = res.trajectory, res.release["t_e"]
    assert abs(tr["t"].iloc[-1] - t_e) < 1e-12
    return tr[col].iloc[-1]


def test_a_release_without_braking_is_replanned_to_one_with_a_braking(spring_plan):
    """The spring plan's first swing releases with its links at their velocity limits and still speeding up, and
    no braking within the limits follows (so did psi = 30 deg while the ball stayed in the arm).
    realise.brakeable_release then solves the swing again to the same release state with the velocity limits
    holding [braking] release_horizons after the release at the release acceleration: the distance stays, the
    links at their limits no longer speed up there, and the braking is found (check_braking: one motion within
    every limit, to rest). test_spring_plan_co_simulates_within_its_limits co-simulates it, after the release
    too."""
    c, res = spring_plan
    out = res.out_dir
    b = res.plan["braking"]
    shaped = b["release_reshaped"]
    assert shaped["horizon_s"] == c["braking"]["release_horizons"][0] and shaped["tried"][-1]["braking"]
    assert res.distance == pytest.approx(shaped["distance_before"], rel=1e-4)
    check_braking(res, out)
    # the release as re-planned: a link within 1 % of its velocity limit (plan.json's: k x the motor's for the
    # compliant link) accelerates outwards by at most (limit - velocity) / horizon (stage 2's row). The swing's
    # acceleration at t_e: trajectory.csv's last sample (the ball's leaving steps it after t_e)
    horizon, outwards = shaped["horizon_s"], 0
    for i, vmax in enumerate(res.plan["limits"]["qd_max"], start=1):
        v = res.release["state"][f"dq{i}"]
        a = swing_at_release(res, f"ddq{i}")
        if abs(v) > 0.99 * vmax:
            assert np.sign(v) * a <= (vmax - abs(v)) / horizon + 1e-3, (i, v, a)
            outwards += 1
    assert outwards >= 2


def test_the_ball_leaves_at_the_release_and_the_braking_is_planned_without_it(lwr_plan, base_cfg, tmp_path):
    """The ball (the plant's m_tip, [plant] payload_parameter) leaves the arm at the release: braking.csv's
    torques are the inverse dynamics of the plant without it, and the torques are continuous across the release
    (the drives cannot step them): the braking starts with the swing's torques at t_e, which the lighter arm
    turns into other accelerations. With payload_parameter = "" the ball stays (the braking's torques are
    then the plant's with the ball)."""
    res, out = lwr_plan
    assert res.plan["release"]["payload"] == {"parameter": "m_tip", "mass": pytest.approx(0.057)}
    assert res.plan["braking"]["parameters_after_release"] == {"m_tip": 0.0}
    plant, dyn = plant_and_dynamics(res)
    names = column_names(dyn)
    brk = pd.read_csv(out / "braking.csv")

    def residual(frame, overrides):
        cols = [names[n] for n in plant.positions]
        Q = frame[cols].to_numpy().T
        V = frame[["d" + c for c in cols]].to_numpy().T
        A = frame[["dd" + c for c in cols]].to_numpy().T
        U = frame[plant.input_names].to_numpy().T
        return np.abs(np.array(plant.residual.map(Q.shape[1])(Q, V, A, U, plant.parameter_vector(
            {**res.parameters, **overrides})))).max()

    assert residual(brk, {"m_tip": 0.0}) < 1e-5
    assert residual(brk, {}) > 0.1       # with the ball, braking.csv is not a motion of the plant: it matters
    # at the release itself: the braking starts with the swing's torques there, and the lighter arm's
    # accelerations. The swing's values at t_e: swing_at_release.
    q, v, a, tau_after, _ = res.braking.sample(np.array([0.0]))
    tau_before = np.array([swing_at_release(res, u) for u in plant.input_names])
    assert np.max(np.abs(tau_after[:, 0] - tau_before)) < 1e-6      # N m: continuous
    acc_before = np.array([swing_at_release(res, "dd" + names[n]) for n in plant.positions])
    jump = np.abs(a[:, 0] - acc_before)[dyn.link_idx]
    # the ball kept: the braking is planned on the plant with the ball, from the same swing
    c = small(base_cfg)
    c["plant"]["payload_parameter"] = ""
    kept = plan(c, out_dir=tmp_path / "kept")
    assert kept.plan["release"]["payload"] is None and kept.plan["braking"]["parameters_after_release"] == {}
    assert residual(pd.read_csv(tmp_path / "kept" / "braking.csv"), {}) < 1e-5
    assert kept.trajectory.equals(res.trajectory)        # the same swing (NaN equal to NaN)
    # its accelerations are continuous at the release; without the ball they jump: the ball's share of the torques
    # now accelerates the arm
    _, _, a_kept, tau_kept, _ = kept.braking.sample(np.array([0.0]))
    assert np.max(np.abs(tau_kept[:, 0] - tau_before)) < 1e-6
    error = np.abs(a_kept[:, 0] - acc_before)[dyn.link_idx]
    print("acceleration jump at the release without / with the ball [rad/s^2]:", jump, error)
    assert error.max() < 1e-6 and jump.max() > 0.2


def check_braking(res, out):
    """The plan's braking (plan.json, braking.csv) continues its trajectory as one motion within every limit and
    ends at rest holding plan.json's pose with its static torques."""
    b = res.plan["braking"]
    assert b["enabled"] and b["planned"] and b["file"] == "braking.csv"
    assert not b["verification"]["rounds"][-1]["violations"]
    brk = pd.read_csv(out / "braking.csv")
    assert list(brk.columns) == list(pd.read_csv(out / "trajectory.csv", nrows=1).columns)
    assert (brk["segment"] == "braking").all() and len(brk) == b["samples"]
    t_e, dt = res.release["t_e"], 1.0 / res.config.sample_rate
    assert brk["t"].iloc[0] == pytest.approx(res.trajectory["t"].iloc[-1] + dt, abs=1e-9) and brk["t"].iloc[0] > t_e
    assert brk["t"].iloc[-1] >= b["t_end"] > t_e and b["t_end"] == pytest.approx(t_e + b["duration"], rel=1e-12)
    assert np.allclose(np.diff(brk["t"]), dt, atol=1e-9)
    # the plant after the release: without the payload (plan.json release.payload) along braking.csv
    plant, dyn = plant_and_dynamics(res)
    p_after = plant.parameter_vector({**res.parameters, **b["parameters_after_release"]})
    params = np.column_stack([plant.parameter_vector(res.parameters)] * len(res.trajectory) + [p_after] * len(brk))
    joined = SimpleNamespace(**{**vars(res), "trajectory": pd.concat([res.trajectory, brk], ignore_index=True)})
    check_limits(joined, params=params)
    # at rest at the end, holding the pose plan.json names with its static torques
    names = column_names(dyn)
    last = brk.iloc[-1]
    q_end = np.array([last[names[n]] for n in plant.positions])
    assert np.allclose(q_end, [b["held_pose"][names[n]] for n in plant.positions], atol=1e-9)
    assert max(abs(last["d" + names[n]]) for n in plant.positions) < 1e-9
    # one motion across the release: the braking starts at plan.json's release state (links and motor; the
    # 1 kHz continuity of check_limits is global, this is the seam itself)
    q0, v0 = (x[:, 0] for x in res.braking.sample(np.array([0.0]))[:2])
    state = res.plan["release"]["state"]
    assert np.allclose(q0, [state[names[n]] for n in plant.positions], rtol=0, atol=1e-9), (q0, state)
    assert np.allclose(v0, [state["d" + names[n]] for n in plant.positions], rtol=0, atol=1e-6), (v0, state)
    u = np.array([last[u] for u in plant.input_names])
    r = np.array(plant.residual(q_end, np.zeros(dyn.npos), np.zeros(dyn.npos), u, p_after))
    assert np.max(np.abs(r)) < 1e-6 and np.allclose(u, list(b["held_torques"].values()), atol=1e-6)
    # the segment moves: from the release speed to rest
    assert np.max(np.abs(brk["dq1"])) > 0.9 * abs(res.trajectory["dq1"].iloc[-1]) > 0


def test_limits_that_look_like_radians_are_warned_of_before_planning(tmp_path, capsys):
    """Fields of degrees given in radians: positions gave an error of eq. (16)'s acos guard, velocities (1.9-3.2
    "deg/s") a plan of 0.968 m "at 100 % of d_opt" and exit 0. Every entry of a field within 2 pi is warned of, by
    the CLI before it plans; the default config is not."""
    from planner.__main__ import main
    from planner.config import unit_warnings

    text = DEFAULT.read_text()
    for old, new in (("q_min_deg = [-30.0, -120.0, -120.0]", "q_min_deg = [-0.52, -2.09, -2.09]"),
                     ("q_max_deg = [210.0, 120.0, 120.0]", "q_max_deg = [3.66, 2.09, 2.09]"),
                     ("qd_max_deg_s = [110.0, 128.0, 184.0]", "qd_max_deg_s = [1.92, 2.23, 3.21]")):
        assert old in text
        text = text.replace(old, new)
    path = tmp_path / "radians.toml"
    path.write_text(text)
    notes = unit_warnings(load_config(path))
    assert [n.split(" [limits] ")[1].split(" [")[0] for n in notes] == ["q_min_deg and q_max_deg", "qd_max_deg_s"]
    assert "[-0.52, -2.09, -2.09, 3.66, 2.09, 2.09]" in notes[0] and notes[0].endswith("these fields are in deg")
    assert "[1.92, 2.23, 3.21]" in notes[1] and notes[1].endswith("in deg/s") and str(path) in notes[1]
    assert unit_warnings(load_config(DEFAULT)) == []
    capsys.readouterr()
    # refused before planning (another model named), after the warnings
    assert main(["--config", str(path), "--out", str(tmp_path / "out"), "--model", "LWRPitch.TwoLinkElasticElbow"]) == 2
    err = capsys.readouterr().err
    assert [line for line in err.splitlines() if "planner: warning:" in line] == [f"planner: warning: {n}" for n in notes]
    assert "planner: error:" in err and not (tmp_path / "out").exists()
    # a library caller of planner.plan() is warned too (before anything else: here the --out that is a file)
    from planner.config import UnitWarning

    (tmp_path / "a_file").write_text("not a plan folder")
    with pytest.warns(UnitWarning) as caught, pytest.raises(PlanError, match="--out"):
        plan(path, out_dir=tmp_path / "a_file")
    assert [str(w.message) for w in caught] == notes
    # the CLI prints each warning once: plan()'s own is silenced
    assert main(["--config", str(path), "--out", str(tmp_path / "a_file")]) == 2
    err = capsys.readouterr().err
    assert err.count("planner: warning:") == 2 and "UnitWarning" not in err


def test_a_payload_of_the_plant_that_the_config_leaves_in_the_arm_is_warned_of(base_cfg, monkeypatch, capsys):
    """[plant] payload_parameter left out is "": nothing leaves the arm at the release. With the LWR4+ model's m_tip
    of 0.057 kg the ball then stayed in the arm through the braking and the co-simulation without a word (the
    README had said the default config, which names m_tip, fills it). Named, or "" given, it is not warned of;
    the CLI prints the warning as one line."""
    from planner.__main__ import main
    from planner.config import PayloadWarning, payload_warnings

    plant = load_plant("LWRPitch.LWR4PlusPitch")
    assert payload_warnings(load_config(copy.deepcopy(base_cfg)), plant) == []
    c = copy.deepcopy(base_cfg)
    del c["plant"]["payload_parameter"]
    notes = payload_warnings(load_config(c), plant)
    assert len(notes) == 1 and "m_tip = 0.057 kg" in notes[0] and 'payload_parameter = "m_tip"' in notes[0]
    c["plant"]["payload_parameter"] = ""
    assert payload_warnings(load_config(c), plant) == []

    def warned_plan(*_args, **_kwargs):
        import warnings

        warnings.warn(notes[0], PayloadWarning)
        raise PlanError("stopped here")
    monkeypatch.setattr("planner.api.plan", warned_plan)
    capsys.readouterr()
    assert main(["--config", str(DEFAULT), "--out", "/nonexistent/never"]) == 2
    err = capsys.readouterr().err
    assert f"planner: warning: {notes[0]}\n" in err and "PayloadWarning" not in err, err


def test_no_braking_found_is_said_or_fails_the_plan_as_configured(base_cfg, tmp_path, capsys):
    """From the default release (1.9-3.2 rad/s) the arm cannot stop within the torque limits in 50 ms: with
    `[braking] required = false` the pitch is still written, without braking.csv, and plan.json and the CLI say
    why; with `required = true` the plan fails and writes nothing. `enabled = false` plans no braking at all."""
    from planner.__main__ import main

    c = small(base_cfg)
    c["braking"].update({"duration_min": 0.05, "duration_max": 0.05, "required": False, "release_horizons": [0.01]})
    path = tmp_path / "short_braking.toml"
    path.write_text("\n".join(f"[{sec}]\n" + "\n".join(f"{k} = {_toml(v)}" for k, v in d.items())
                              for sec, d in c.items()) + "\n")
    capsys.readouterr()
    assert main(["--config", str(path), "--out", str(tmp_path / "out"), "--quiet"]) == 0
    err = capsys.readouterr().err
    b = json.loads((tmp_path / "out" / "plan.json").read_text())["braking"]
    assert b["enabled"] and not b["planned"] and "[braking]: no braking segment brings the arm" in b["reason"]
    assert "planner: warning: no braking after the release: " in err and b["binding"], err
    assert not (tmp_path / "out" / "braking.csv").exists() and (tmp_path / "out" / "trajectory.csv").exists()
    # the swing re-planned for a brakeable release did not help either (no stop fits in 50 ms): said, and the
    # plan kept is the first
    assert "nor after the swing to the same release was re-planned" in b["reason"]
    assert b["release_reshaped"]["horizon_s"] is None and not b["release_reshaped"]["tried"][0]["braking"]
    c["braking"].update({"required": True, "release_horizons": []})
    with pytest.raises(PlanError, match=r"\[braking\]: no braking segment brings the arm from its release state"):
        plan(c, out_dir=tmp_path / "required")
    assert not (tmp_path / "required").exists()


def test_determinism(base_cfg, lwr_plan):
    res2 = plan(small(base_cfg))
    res1 = lwr_plan[0]
    assert res2.distance == pytest.approx(res1.distance, rel=1e-9)
    assert res2.ks == pytest.approx(res1.ks, rel=1e-9)
    # every column of the trajectory and of the braking, not q1 alone
    pd.testing.assert_frame_equal(res2.trajectory, res1.trajectory, rtol=1e-9, atol=1e-12)
    assert res1.braking is not None and res2.braking is not None      # the small config's plan has one
    pd.testing.assert_frame_equal(res2.braking.frame, res1.braking.frame, rtol=1e-9, atol=1e-12)


def test_fine_table_is_kept_per_vhc_not_per_object(lwr_plan):
    """trajectory.fine_table keeps the swing's fine re-integration for the next assembly of the same VHC (the
    verify loop assembles the swing alone, then the whole plan), keyed by the integration's inputs: a swing with
    another start (a re-solve) gets its own table, equal to a fresh integration; the kept arrays are read-only;
    each plan() starts with none (a plan does not reuse a result of the plan before)."""
    from dataclasses import replace

    from planner.stage2 import swing_problem
    from planner.trajectory import clear_fine_tables, fine_table, integrate_swing

    res = lwr_plan[0]
    cfg = res.config
    _, dyn = plant_and_dynamics(res)
    prob = swing_problem(dyn, cfg.degree, cfg.grid)
    sw = res.swing
    clear_fine_tables()                                       # as every plan() starts
    table = fine_table(prob, sw)
    assert fine_table(prob, replace(sw)) is table            # an equal VHC in another object: the same table
    with pytest.raises(ValueError):
        table[1][0] = 1.0                                     # shared by the trajectories assembled from it
    moved = replace(sw, theta0=sw.theta0 - 1e-3)
    other = fine_table(prob, moved)
    assert other is not table
    for a, b in zip(other, integrate_swing(prob, moved)):
        np.testing.assert_array_equal(a, b)
    clear_fine_tables()
    assert fine_table(prob, sw) is not table


# Low torque: the default arm with 80 % of its torque limits. At the first k (1.5) no swing from a turning
# point reaches the release velocity; speed_max lets a charging swing start fast enough (eq. (14)).
CHARGING = {"limits": {"tau_max": [140.8, 80.0, 30.4]}, "charging": {"speed_max": 3.0}}


@pytest.fixture(scope="module")
def charging_plan(base_cfg):
    c = small(base_cfg)
    for sec, d in CHARGING.items():
        c[sec].update(d)
    return plan(c)


def check_junction(res, samples=True):
    """The chained trajectory is continuous in q and qd where the onset/charging segment meets the swing:
    analytically (the segment's end from its time-domain Bezier and flatness vs the VHC at theta_0 with
    thetad_0, eq. (7)) and on the 1 kHz samples (no jump larger than the local motion explains)."""
    from planner.charging import swing_start_state
    from planner.stage2 import swing_problem

    cfg = res.config
    _, dyn = plant_and_dynamics(res)
    prob = swing_problem(dyn, cfg.degree, cfg.grid)
    q0, v0, a0 = swing_start_state(prob, res.swing)
    q, v, a, _, _ = res.onset.sample(np.array([res.onset.duration]))
    np.testing.assert_allclose(q[:, 0], q0, rtol=0, atol=1e-6)
    np.testing.assert_allclose(v[:, 0], v0, rtol=0, atol=1e-5)
    np.testing.assert_allclose(a[:, 0], a0, rtol=0, atol=1e-3 * max(1.0, np.max(np.abs(a0))))
    if not samples:
        return v0
    fr = res.trajectory
    names = column_names(dyn)
    seg = fr["segment"].to_numpy()
    j = int(np.argmax(seg == "swing"))
    assert j > 0 and seg[j - 1] == res.onset.kind
    dt = float(fr["t"].iloc[j] - fr["t"].iloc[j - 1])
    for n in dyn.plant.positions:
        qn, vn = fr[names[n]].to_numpy(), fr["d" + names[n]].to_numpy()
        an = np.abs(fr["dd" + names[n]].to_numpy())
        amax = max(an[j - 1], an[j])
        assert abs(qn[j] - qn[j - 1] - (vn[j] + vn[j - 1]) / 2 * dt) <= amax * dt**2 + 1e-9, f"position jump {n}"
        assert abs(vn[j] - vn[j - 1]) <= 1.5 * amax * dt + 1e-9, f"velocity jump {n}"
    return v0


def test_low_torque_config_is_planned_within_limits(charging_plan):
    """Torque limits x 0.8: the k iteration finds a swing that reaches the release state, its onset from the
    held pose solves (no motor-angle equality at the junction), and every limit holds at 1 kHz."""
    res = charging_plan
    assert res.plan["distance"]["within_1_percent"], res.plan["distance"]
    assert np.max(np.abs(res.trajectory[["tau1", "tau2", "tau3"]].to_numpy()) / [140.8, 80.0, 30.4]) <= 1 + RTOL
    check_junction(res)
    check_limits(res)


@pytest.fixture(scope="module")
def charging_k_fixed_plan(base_cfg, tmp_path_factory):
    """Torque limits x 0.8 with k held at 1.5 (k_min = k: no k iteration), so that no swing from rest
    reaches the release velocity and the planner has to put a charging segment in front. Written to a
    folder (`result.out_dir`) for the co-simulation test."""
    c = small(base_cfg)
    for sec, d in CHARGING.items():
        c[sec].update(d)
    c["release"].update({"k": 1.5, "k_min": 1.5})
    out = tmp_path_factory.mktemp("plan") / "charging"
    res = plan(c, out_dir=out)
    res.out_dir = out
    return res


def test_charging_segment_when_no_swing_from_rest_suffices(charging_k_fixed_plan):
    """Eq. (14): the swing starts with thetad_0 > 0 after a charging segment from the held pose, the chained
    trajectory is continuous and within every limit at 1 kHz. As measured: the charging swing alone reaches
    the release state, and with the charging segment's degree 23 (`[charging] charging_degree`) a
    segment from the held pose reaches that swing's start (0.33 s to thetad_0 2.77 m/s, then a 26 ms swing) and
    the plan reaches d_opt within 1 % (1.9840 of 1.9889 m; 1.9820 m before the release was on a sample). At
    degree 11 no segment did; segment and swing planned as one NLP (charging.solve_chained) then ended 6 % short
    (1.8629 m), although the direct-collocation baseline reaches 1.9889 m on this target."""
    res = charging_k_fixed_plan
    seg = res.plan["segments"]
    assert seg[0]["kind"] == "charging" and seg[1]["start"] == "charging", seg
    its = res.plan["k_iteration"]
    assert {a["k"] for a in its} == {1.5}
    assert not any(a.get("start") == "rest" and a.get("reached") for a in its), "a swing from rest reaches the release state"
    assert any(a.get("start") == "charging" and a.get("reached") for a in its), "no charging swing reaches the release state"
    thd0 = seg[1]["thetad0"]
    assert thd0 > 0.1 and seg[0]["thetad_end"] == pytest.approx(thd0, rel=1e-12)
    sw = res.swing
    assert sw.E * thd0**2 + sw.Q == pytest.approx(sw.Y_e, rel=1e-9)          # Y_e = E Y_0 + Q, eq. (14)
    # eq. (14): the thetad_0 that this swing shape needs to reach the release velocity
    assert sw.E * seg[1]["thetad0_eq14"] ** 2 + sw.Q == pytest.approx(sw.Y_target, rel=1e-9)
    d = res.plan["distance"]
    # the swing reaches the release state; its verify re-solve (for the tick after the release) aims at the release
    # within the tightened q3 velocity limit (stage2.release_target_scale) and reaches 99.93 % of that Y_target
    # (before that target followed the limits: 99.84 % of the old one, and this tolerance was 2e-3)
    assert d["within_1_percent"] and sw.Y_e >= (1 - 1e-3) * sw.Y_target, d
    assert thd0 == pytest.approx(seg[1]["thetad0_eq14"], rel=2e-3), d
    assert seg[0]["degree"] == res.config.charging_degree and res.onset.coeffs.shape[1] == res.config.charging_degree + 1
    v0 = check_junction(res)
    assert np.linalg.norm(v0) > 0.1          # the arm is moving at the junction
    check_limits(res)


def test_segment_resolve_tries_the_guess_nearest_its_warm_duration_first():
    """A verify re-solve of a segment starts from the segment before it; if that fails, the generated duration
    guesses follow nearest to its duration first (charging.segment_guesses `near`). The charging test's re-solve
    from its 0.44 s segment had run the 1 s guess to its cap (100 iterations, 7 s of the 30 s plan) before the
    0.5 s one converged; now 0.5 s comes first there (that plan 1112 -> 1012 IPOPT iterations, the same
    distance)."""
    from planner.charging import CHARGING_GUESS_T, ONSET_GUESS_T, segment_guesses
    from planner.config import load_config

    cfg = load_config(DEFAULT)
    qe, ve = np.zeros(3), np.ones(3)
    durations = lambda gs: [float(g[-1]) for g in gs]          # noqa: E731  (T is the last variable)
    assert durations(segment_guesses(cfg, cfg.charging_degree, qe, ve, True)) == list(CHARGING_GUESS_T)
    assert durations(segment_guesses(cfg, cfg.onset_degree, qe, ve, False)) == list(ONSET_GUESS_T)
    assert durations(segment_guesses(cfg, cfg.charging_degree, qe, ve, True, near=0.3)) == [0.25, 0.5, 1.0]
    assert durations(segment_guesses(cfg, cfg.charging_degree, qe, ve, True, near=0.44)) == [0.5, 0.25, 1.0]
    assert durations(segment_guesses(cfg, cfg.onset_degree, qe, ve, False, near=0.9)) == [1.0, 0.5, 0.25]


def test_charging_plan_co_simulates_within_1_percent(charging_k_fixed_plan, fmu_paths):
    """The charging plan (a 0.33 s charging segment, then a 26 ms swing) on the plant FMU under the 1 kHz FRI
    joint-impedance controller (cosim/, nominal scenario, the plan's own limits): it lands within 1 % of the
    planned distance (measured -0.03 %) and no co-simulated sample exceeds a limit of the plan. It has no braking
    (none found from its release, k held at 1.5 with tau x 0.8; plan.json says why), so nothing after the
    release is checked."""
    assert "[braking]: no braking segment brings the arm" in charging_k_fixed_plan.plan["braking"].get("reason", "")
    check_co_simulation(charging_k_fixed_plan, fmu_paths, braking=False)


def check_co_simulation(res, fmu_paths, config: str = "default.toml", braking: bool = True):
    """Co-simulate a written plan (`res.out_dir`) on the CS FMU with cosim/configs/`config`, nominal scenario: it
    lands within 1 % of the planned distance and no sample exceeds a limit that plan.json states, nor after the
    release where the plan has a braking, as `braking` says it has (a plan that lost its braking is a failure
    here, not a check skipped)."""
    from cosim.config import load_config as load_cosim_config
    from cosim.run import CosimSession

    cfg = load_cosim_config(ROOT / "cosim" / "configs" / config, scenario="nominal", integrator="fmu")
    cfg.progress = False
    session = CosimSession(cfg, res.out_dir, fmu_paths["cs"])
    try:
        m = session.run().metrics
    finally:
        session.close()
    assert m["planned_distance_m"] == pytest.approx(res.distance, rel=1e-9)
    assert abs(m["distance_error_rel"]) <= 0.01, m["distance_error_rel"]
    assert {k: v["count"] for k, v in m["limit_violations"].items()} == dict.fromkeys(m["limit_violations"], 0), \
        m["limit_violations"]
    # the ball the plan releases left the plant at the release, as its braking assumes
    if res.plan["release"]["payload"] is None:
        assert m["payload"] is None
    else:
        assert 0 <= m["payload"]["released_at_s"] - res.release["t_e"] < cfg.step
    # and after the release, where the plan has a braking (cosim [run] extra_time = "braking": it and 0.1 s of hold)
    after = m["after_release"]
    assert res.plan["braking"]["planned"] == braking, res.plan["braking"]
    if braking:
        assert after["braking_planned"]
        assert {k: v["count"] for k, v in after["limit_violations"].items()} == \
            dict.fromkeys(after["limit_violations"], 0), after["limit_violations"]
    else:   # extra_time "braking" without one: the client's hold of the release pose, simulated and reported
        from cosim.run import STOP_WITHOUT_BRAKING_S

        assert after is not None and not after["braking_planned"], after
        assert after["stopped_early"] or after["simulated_s"] == pytest.approx(STOP_WITHOUT_BRAKING_S, abs=2 * cfg.step)
    # the velocity limits checked are plan.json's, and the summary says so where they are not the config's (spring)
    from cosim.report import summary_rows

    checked = m["velocity_limits_checked"]
    assert list(checked["qd_max_rad_s"].values()) == pytest.approx(res.plan["limits"]["qd_max"], rel=1e-12)
    assert checked["compliant_rule"] == res.plan["limits"]["qd_max_compliant_rule"]
    row = dict(summary_rows(m)).get("velocity limits checked")
    assert (row is not None) == ("spring" in checked["compliant_rule"]), row
    return m


@pytest.fixture(scope="module")
def spring_plan(base_cfg, tmp_path_factory):
    c = small(base_cfg)
    c["release"].update({"compliant_mode": "spring", "k": 1.5, "k_min": 1.0})
    out = tmp_path_factory.mktemp("plan") / "spring"
    res = plan(c, out_dir=out)
    res.out_dir = out
    return c, res


def test_spring_mode_reports_ks_and_gain(spring_plan):
    c, res = spring_plan
    sv = res.plan["spring_vs_rigid"]
    assert c["stiffness"]["ks_min"] * (1 - 1e-6) <= sv["Ks_opt"] <= c["stiffness"]["ks_max"] * (1 + 1e-6)
    assert sv["Ks_opt"] == pytest.approx(res.ks) and res.plan["plant"]["Ks"] == pytest.approx(res.ks)
    assert sv["gain_m"] == pytest.approx(res.distance - sv["rigid_d_opt"])
    # the rigid bound caps the compliant link at the motor's limit: it cannot exceed the spring bound (k >= 1)
    assert 0 < sv["rigid_d_opt"] <= res.d_opt * (1 + 1e-9)
    d = res.plan["distance"]
    assert d["within_1_percent"] or d["limited_by"], "a plan short of d_opt must say what stops it"
    # plan.json states the limits the plan holds, which the co-simulation checks: the compliant link's velocity
    # limit is k x the motor's in spring mode, not the LWR figure of the config (a false violation before)
    cfg = res.config
    _, dyn = plant_and_dynamics(res)
    ic = dyn.link_names.index(dyn.compliant_link)
    qd_stated = res.plan["limits"]["qd_max"]
    assert qd_stated[ic] == pytest.approx(res.release["k"] * cfg.limits.motor_qd_max)
    assert [v for i, v in enumerate(qd_stated) if i != ic] == [v for i, v in enumerate(cfg.limits.qd_max) if i != ic]
    assert res.plan["limits"]["qd_max_compliant_rule"].endswith("(spring mode)")
    # spring mode tries charging at each k at once (d_opt depends on k); plan.json records each charging swing
    # (one that came back to rest too: test_a_charging_swing_that_comes_back_to_rest_is_recorded)
    charging = {a["k"] for a in res.plan["k_iteration"] if a.get("start") == "charging"}
    short = {a["k"] for a in res.plan["k_iteration"] if a.get("start") == "rest" and not a["reached"]}
    assert charging and short <= charging, (short, charging)
    # where the k iteration stopped: the next larger k tried gave no plan, and in spring mode its d_opt is larger,
    # so a k between may plan longer (starting at k 2 the steps passed over the k = 1.084 of this plan)
    ks = d["k_search"]
    assert ks["k"] == pytest.approx(res.release["k"]) and ks["nearest_k_without_plan"] > ks["k"]
    tried = {a["k"]: a["d_opt"] for a in res.plan["k_iteration"] if a.get("start")}
    assert ks["d_opt_there"] == tried[ks["nearest_k_without_plan"]] > d["d_opt"]
    check_junction(res)
    check_limits(res)


def test_a_charging_swing_that_comes_back_to_rest_is_recorded(base_cfg, monkeypatch):
    """A charging swing whose optimum needs no charging (Y_0 = 0: the swing from rest) is recorded in plan.json's
    k_iteration as dropped, not left out as if never tried (the default spring plan had one at k = 1.275 until
    the ball was split out of segment 3 moved its stage 2 by round-off). The swing NLP is stubbed: this is the
    record, not the solve."""
    from types import SimpleNamespace

    import planner.stage2
    from planner.config import load_config
    from planner.k_search import KSearch

    search = object.__new__(KSearch)       # no stage 1 or NLP: only what _charging_candidate reads
    search.cfg, search.prob, search.p, search.quiet = load_config(small(base_cfg)), None, None, True
    search.attempts, search.failed_charging = [], 0
    monkeypatch.setattr(planner.stage2, "solve_swing", lambda *a, **k: SimpleNamespace(
        Y0=0.0, Y_target=4.0, Y_e=3.0, grid=24))
    st1 = SimpleNamespace(d_opt=2.1, release={"speed": 6.0})
    assert search._charging_candidate(st1, 1.275, [], []) is None
    (rec,) = search.attempts
    assert rec["k"] == 1.275 and rec["start"] == "charging" and not rec["reached"]
    assert rec["Y_e/Y_target"] == 0.75 and "needs no charging" in rec["dropped"]


def test_spring_k_refine_bisects_between_the_plans_k_and_the_next_k_tried(spring_plan):
    """[release] k_refine: in spring mode d_opt grows with k, and the k iteration's steps of k_factor can pass over a
    reachable k. Measured on this config: k 1.084 plans 2.0180 m, 1.275 gives no plan; the first bisection step,
    k 1.1755, falls short, the second, k 1.1287, plans 2.0287 m."""

    c0, res0 = spring_plan
    c = copy.deepcopy(c0)
    c["release"]["k_refine"] = 2
    res = plan(c)
    k_lo, k_hi = res0.release["k"], res0.plan["distance"]["k_search"]["nearest_k_without_plan"]
    refined = [a for a in res.plan["k_iteration"] if a.get("k_refine")]
    tried = sorted({a["k"] for a in refined}, reverse=True)
    assert tried[0] == pytest.approx(math.sqrt(k_lo * k_hi)) and len(tried) == 2
    assert tried[1] == pytest.approx(math.sqrt(k_lo * tried[0]))         # the first step gave no longer plan
    assert res.release["k"] == pytest.approx(tried[1]) and res.distance > res0.distance + 5e-3
    assert res.plan["distance"]["k_search"]["nearest_k_without_plan"] == pytest.approx(tried[0])
    check_limits(res)


def test_spring_plan_co_simulates_within_its_limits(spring_plan, fmu_paths):
    """The spring plan on the plant FMU (nominal): within 1 % of its distance and no sample over a limit of
    plan.json. Its link A5 moves faster than the LWR's 184 deg/s (up to k x the motor's, section II.B); with the
    config's figure in plan.json the co-simulation flagged that as velocity violations."""
    _, res = spring_plan
    dq_c = res.trajectory["dq3"].abs().max()
    assert dq_c > res.config.limits.qd_max[2], "the test needs a plan whose link outruns the LWR figure"
    from cosim.report import summary_rows

    m = check_co_simulation(res, fmu_paths)
    row = dict(summary_rows(m))["velocity limits checked"]
    assert f"q3 {math.degrees(res.plan['limits']['qd_max'][2]):.1f} deg/s" in row and "spring mode" in row, row


def test_torque_rate_across_the_junction_counts_for_both_segments(lwr_plan):
    """The verify loop tightens the segment a 1 kHz violation is charged to. A torque-rate difference between the
    last onset sample and the first swing sample is made by both: charged to the swing alone (which starts from
    rest at rate 0), the re-solves never removed it and a stiff-spring plan failed after 4 rounds."""
    import dataclasses

    from planner.verify import check_samples

    res, _ = lwr_plan
    cfg, fr = res.config, res.trajectory
    plant, dyn = plant_and_dynamics(res)
    j = int(np.flatnonzero(fr["segment"].to_numpy()[1:] != fr["segment"].to_numpy()[:-1])[0])
    pair = fr.iloc[j: j + 2].reset_index(drop=True)          # one onset sample, one swing sample
    assert list(pair["segment"]) == ["onset", "swing"]
    p = plant.parameter_vector(res.parameters)
    rate = check_samples(dyn, cfg, res.release["k"], SimpleNamespace(frame=pair), p).tau_rate[:, 0]
    u = int(np.argmax(np.abs(rate)))
    rmax = list(cfg.limits.tau_rate_max)
    rmax[u] = 0.5 * abs(rate[u])                              # only this pair, only input u, exceeds its limit
    low = dataclasses.replace(cfg, limits=dataclasses.replace(cfg.limits, tau_rate_max=rmax))
    viol = check_samples(dyn, low, res.release["k"], SimpleNamespace(frame=pair), p).violations
    assert sorted(v.segment for v in viol if v.limit == "tau_rate") == ["onset", "swing"], [v.describe() for v in viol]


def test_velocity_one_tick_after_the_release(lwr_plan):
    """The tick after the release, the controller still holds its last command: the arm keeps its last
    acceleration, and co-simulation checks that tick. Stage 2 bounds that velocity by the limits
    (`[release] limit_after_release`, default on; without it the stiff-spring plan was 1.3 % over there in
    co-simulation); verify.check_samples extrapolates the last sample by one control period, reports the
    ratio in plan.json and, with the option on, counts an excess as a violation."""
    import dataclasses
    from types import SimpleNamespace

    from planner.verify import check_samples

    res, _ = lwr_plan
    cfg, fr = res.config, res.trajectory
    assert cfg.limit_after_release
    plant, dyn = plant_and_dynamics(res)
    names = column_names(dyn)
    ratios = res.plan["verification"]["worst_ratio_to_limit"]
    lim = cfg.limits
    caps = dict(zip(dyn.link_names, lim.qd_max), **{dyn.compliant_motor: lim.motor_qd_max})
    dt = 1.0 / cfg.sample_rate
    grow = {}
    for n, cap in caps.items():
        v, a = fr["d" + names[n]].iloc[-1], fr["dd" + names[n]].iloc[-1]
        assert ratios[f"velocity {n} one tick after the release"] == pytest.approx(abs(v + a * dt) / cap, rel=1e-12)
        assert abs(v + a * dt) <= cap, f"{n}: {abs(v + a * dt) / cap:.5f} x its velocity limit one tick after the release"
        grow[n] = abs(v + a * dt) - max(np.max(np.abs(fr["d" + names[n]])), abs(v))
    # a limit between the fastest sample and the extrapolation: only the tick after the release exceeds it
    n = max((m for m in dyn.link_names), key=lambda m: grow[m])
    assert grow[n] > 0, "no link speeds up past its fastest sample at the release: nothing to test"
    j = dyn.link_names.index(n)
    qd_max = list(lim.qd_max)
    qd_max[j] = np.max(np.abs(fr["d" + names[n]])) + 0.5 * grow[n]
    p = plant.parameter_vector(res.parameters)
    for on in (True, False):
        low = dataclasses.replace(cfg, limit_after_release=on, limits=dataclasses.replace(lim, qd_max=qd_max))
        viol = check_samples(dyn, low, res.release["k"], SimpleNamespace(frame=fr), p).violations
        assert [v.name for v in viol if v.limit == "qd"] == ([f"{n} one tick after the release"] if on else [])


def test_swing_resolve_with_held_start_keeps_the_junction(lwr_plan):
    """A verify re-solve of the swing alone (stage2.solve_swing keep_start) holds theta_0, Ks, Y_0 and the
    Bezier columns that set q, qd, qdd at theta_0: the segment planned to that start stays valid, so the
    verify loop need not re-solve it (realise.resolve_holding_start). Torque rates tightened by 2 % must hold
    on the NLP grid while the start state stays exactly where it was and the release velocity is still reached."""
    from planner.charging import swing_start_state
    from planner.stage1 import solve_stage1
    from planner.stage2 import solve_swing, swing_problem, swing_setup
    from planner.verify import zero_margins

    res, _ = lwr_plan
    cfg, sw = res.config, res.swing
    plant, dyn = plant_and_dynamics(res)
    p = plant.parameter_vector(cfg.overrides)
    prob = swing_problem(dyn, cfg.degree, cfg.grid)
    st1 = solve_stage1(dyn, cfg, p, sw.k, quiet=True)
    margins = zero_margins(dyn)
    margins["tau_rate"] = 0.02 * np.asarray(cfg.limits.tau_rate_max, float)
    S = swing_setup(prob, cfg, st1, p, sw.y0_max, margins)
    S["pv"]["alpha_sign"] = sw.alpha_sign
    pvec = prob.pack_params(S["pv"])
    limit = 0.98 * np.asarray(cfg.limits.tau_rate_max, float)[:, None]
    rate_of = lambda s: np.array(prob.diag(s.w, pvec)[4])   # noqa: E731  torque rates on the NLP grid
    assert np.max(np.abs(rate_of(sw)) / limit) > 1.0      # the plan as it is exceeds the tightened rates

    held = solve_swing(prob, cfg, st1, p, y0_max=sw.y0_max, margins=margins, keep_start=sw)
    assert np.max(np.abs(rate_of(held)) / limit) <= 1.0 + 1e-6
    for a, b in zip(swing_start_state(prob, held), swing_start_state(prob, sw)):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-9)
    assert held.Y_e >= (1 - 1e-3) * held.Y_target
    assert not np.allclose(held.w, sw.w)                  # the rest of the swing moved to meet the rates


def test_verify_round_on_a_swing_excess_keeps_the_segment(lwr_plan):
    """realise.tighten_and_resolve, a round of the verify loop: a limit exceeded in the swing only (here a
    made-up excess of the tau2 rate, 2 % of its limit) is tightened in the swing's margins, and the swing is
    re-solved with its start held (realise.resolve_holding_start). The segment before it is kept as it is (the
    same object, round flag `segment_kept`), the junction state does not move, and the re-solved swing keeps
    the tightened rate on its grid. With the segment's own limit exceeded too, both are re-solved instead."""
    from planner import realise
    from planner.charging import swing_start_state
    from planner.stage1 import solve_stage1
    from planner.stage2 import swing_problem, swing_setup
    from planner.verify import MARGIN_EXTRA, Violation, zero_margins

    res, _ = lwr_plan
    cfg, sw, onset = res.config, res.swing, res.onset
    plant, dyn = plant_and_dynamics(res)
    p = plant.parameter_vector(cfg.overrides)
    prob = swing_problem(dyn, cfg.degree, cfg.grid)
    st1 = solve_stage1(dyn, cfg, p, sw.k, quiet=True)
    rate2 = cfg.limits.tau_rate_max[1]
    over = Violation("tau_rate", 1, "tau2", "swing", 0.02 * rate2, rate2, res.swing_time)
    margins = {"swing": zero_margins(dyn), "onset": zero_margins(dyn)}
    record = {}
    held, kept = realise.tighten_and_resolve(dyn, cfg, prob, st1, p, sw, onset, margins, [over], [], record, True)
    assert record == {"junction_margins_shared": [], "segment_kept": True}    # no onset limit moved the swing
    assert kept is onset and held is not sw
    assert margins["swing"]["tau_rate"][1] == pytest.approx((0.02 + MARGIN_EXTRA) * rate2)
    for a, b in zip(swing_start_state(prob, held), swing_start_state(prob, sw)):
        np.testing.assert_allclose(a, b, rtol=0, atol=realise.JUNCTION_HELD_TOL)
    S = swing_setup(prob, cfg, st1, p, held.y0_max, margins["swing"])
    S["pv"]["alpha_sign"] = held.alpha_sign
    rates = np.array(prob.diag(held.w, prob.pack_params(S["pv"]))[4])
    assert np.max(np.abs(rates[1])) <= (rate2 - margins["swing"]["tau_rate"][1]) * (1 + 1e-6)
    assert held.Y_e >= (1 - realise.REACHED_TOL) * sw.Y_e

    # the segment's limit exceeded as well: no held re-solve, the segment is planned again to the new start
    seg_over = Violation("tau_rate", 0, "tau1", onset.kind, 0.01 * cfg.limits.tau_rate_max[0],
                         cfg.limits.tau_rate_max[0], 0.05)
    record = {}
    _, again = realise.tighten_and_resolve(dyn, cfg, prob, st1, p, sw, onset,
                                           {"swing": zero_margins(dyn), "onset": zero_margins(dyn)}, [over],
                                           [seg_over], record, True)
    assert "segment_kept" not in record and again is not onset


def test_swing_checked_alone_before_its_segment(base_cfg):
    """A swing from rest is sampled alone and re-solved under tightened limits before its onset is planned
    (realise.verify_swing_alone): its excesses between the NLP's checkpoints sit near the release, and a swing
    re-solved after the onset moved its start, so the onset had to be re-solved too. The default swing passes
    its first check (the release end's extra check points and `[vhc] path_margin`), so the margins are off
    here: the first swing then exceeds the q2, q3 velocities (0.004 %, 0.02 %) and the tau1 rate in its last
    5 ms (measured); once the swing passes alone, the whole plan passes its first check with the onset solved
    once."""
    c = small(base_cfg)
    c["vhc"]["path_margin"] = [0.0, 0.0, 0.0]
    res = plan(c)
    rounds = res.plan["verification"]["rounds"]
    alone = [r for r in rounds if r.get("segment") == "swing alone"]
    whole = [r for r in rounds if r.get("segment") != "swing alone"]
    assert alone and alone[0]["violations"] and not alone[-1]["violations"], alone
    assert len(whole) == 1 and not whole[0]["violations"], whole
    assert rounds.index(alone[-1]) < rounds.index(whole[0])


def test_release_target_follows_tightened_velocity_limits(base_cfg):
    """`[release] velocity_margin = 0`: stage 1 releases on the velocity limits, and the first swing's 1 kHz
    samples just before the release are 0.007-0.03 % over them (measured: q2, q3 and the tick after the
    release). The verify loop tightens those limits below the release target; stage 2 then aims at the
    fastest release within them (stage2.release_target_scale) instead of a target that no swing reaches
    (the re-solve then ended at Y_e/Y_target 0.992 with a stalling swing, and the plan at 1.6150 m, a charging
    plan at another k). k fixed at the value the default iteration ends at, so that the test stays short."""
    from planner.config import load_config
    from planner.stage2 import release_target_scale

    cfg = load_config(DEFAULT)
    ve = np.array([1.0, -2.0, 0.0])
    vmax = np.array([1.5, 2.0, 3.0])
    assert release_target_scale(cfg, ve, vmax) == pytest.approx(1 - cfg.velocity_margin)
    assert release_target_scale(cfg, ve, vmax - np.array([0.0, 0.01, 0.0])) == pytest.approx(1.99 / 2.0)

    c = small(base_cfg)
    c["release"].update({"velocity_margin": 0.0, "k": 1.08375, "k_min": 1.08375})
    res = plan(c)
    rounds = res.plan["verification"]["rounds"]
    assert any(v.startswith("qd ") for v in rounds[0]["violations"]), rounds[0]
    assert not rounds[-1]["violations"]
    r = res.plan["release"]
    assert 0.99 < r["target_speed_fraction"] < 1.0, r
    d = res.plan["distance"]
    assert d["within_1_percent"] and [s["kind"] for s in res.plan["segments"]] == ["onset", "swing"], d
    check_limits(res)


def test_screened_k_is_searched_in_full_when_no_k_reaches(base_cfg):
    """lwr mode: at a k whose next k loses no distance the swing from rest is a screening solve (its first
    converged guess); a k that falls short keeps its other guesses for the case that no k reaches the release
    state, and they are tried then, before the plan ends short and says why
    (k_search.KSearch._search_screened_in_full). Here k = 1.5 and 1.275 without charging: neither reaches
    (Y_e/Y_target 0.07 and 0.16). The screening solve runs on `[vhc] screen_grid` intervals; the last k (no next
    k to screen for) and the full search on `[vhc] grid`."""
    c = small(base_cfg)
    c["release"].update({"k": 1.5, "k_min": 1.275})
    c["charging"]["enabled"] = False
    res = plan(c)
    swings = [a for a in res.plan["k_iteration"] if "start" in a]
    assert [(a["k"], a["start"]) for a in swings] == [(1.5, "rest"), (1.275, "rest"), (1.5, "rest (every guess)")]
    assert [a["grid"] for a in swings] == [res.config.screen_grid, res.config.grid, res.config.grid]
    assert 0 < res.config.screen_grid < res.config.grid
    assert not any(a["reached"] for a in swings)
    d = res.plan["distance"]
    assert not d["within_1_percent"] and d["limited_by"] and d["planned"] < 0.5 * d["d_opt"]
    assert len(set(d["limited_by"])) == len(d["limited_by"]), d["limited_by"]      # each constraint named once
    check_limits(res)


def test_charging_search_stops_after_failed_max(base_cfg, monkeypatch):
    """A charging candidate whose segment from the held pose is not found costs 45-60 s (three guesses alone,
    three planned with the swing); at a release angle of 45 deg all four of the k iteration failed (230 s).
    After `[charging] failed_max` (default 1) failed realisations no more charging candidates are tried, each
    recorded as skipped, and the plan is the longest swing from rest. Here the velocity limits are halved (where
    that happened: 207 s before the cap, 90 s with it): no swing from rest reaches the release state at any k,
    charging swings do, and every charging realisation is made to fail at once."""
    from planner import k_search

    realise, charging_ks = k_search.realise, []

    def no_segment(dyn, cfg, prob, p, st1, sw, quiet):
        if sw.y0_max > 0:
            charging_ks.append(sw.k)
            raise PlanError("no charging segment (test)", binding=["charging segment (test)"])
        return realise(dyn, cfg, prob, p, st1, sw, quiet)

    monkeypatch.setattr(k_search, "realise", no_segment)    # where KSearch looks it up
    c = small(base_cfg)
    c["limits"].update({"qd_max_deg_s": [55.0, 64.0, 92.0], "motor_qd_max_deg_s": 92.0})
    # stage 1 from two forward starts only: its release state there (d_opt 1.1601 m) is one that no swing from
    # rest reaches; more starts find a better one (1.1627 m; the starts of other signs, and since stage 1 bounds
    # the joint heights too, the third forward start) that a swing from rest reaches at k = 1.084 (1.1617 m),
    # with no charging to test
    c["release"].update({"multistart": 2, "multistart_other_signs": 0})
    res = plan(c)
    its = res.plan["k_iteration"]
    assert len(charging_ks) == c["charging"]["failed_max"] == 1, charging_ks
    skipped = [a["k"] for a in its if a.get("start") == "charging" and "failed_max = 1" in a.get("skipped", "")]
    assert skipped and charging_ks[0] not in skipped, its
    assert not any(a.get("start") == "rest" and a.get("reached") for a in its)
    assert res.plan["segments"][1]["start"] == "rest"
    d = res.plan["distance"]
    assert d["within_1_percent"] or d["limited_by"]
    check_limits(res)


def test_stiff_spring_swing_from_rest_reaches_d_opt(base_cfg):
    """Ks fixed at 2000 N m/rad (a mode of several hundred rad/s): the k iteration ends at k = 1, where a swing
    from rest reaches the release state. The first solve of each generated guess is the pitch alone
    (stage2._solve_lexicographic); with the effort term from the start IPOPT found no swing for any k, and
    the plan fell back on a charging segment that reached 22 % of d_opt."""
    c = small(base_cfg)
    c["stiffness"].update({"ks_min": 2000.0, "ks_max": 2000.0, "ks_init": 2000.0})
    res = plan(c)
    d = res.plan["distance"]
    assert d["within_1_percent"], d
    assert res.ks == pytest.approx(2000.0)
    assert [s["kind"] for s in res.plan["segments"]] == ["onset", "swing"]
    # the plan says whether the effort term was optimised: here its warm phase 2 leaves the limits (1.1-1.95
    # over from its 12th iterate, never converging within its 45) and is stopped there (stage2._LimitWatch)
    assert "User_Requested_Stop" in res.plan["solver"]["stage2"]["secondary"]
    check_junction(res)
    check_limits(res)


@pytest.fixture(scope="module")
def second_chain_plan(tmp_path_factory):
    """The shipped example config of the second chain (two links, elastic elbow), planned and written."""
    out = tmp_path_factory.mktemp("plan") / "twolink"
    res = plan(ROOT / "planner" / "configs" / "twolink_elbow.toml", out_dir=out)
    res.out_dir = out
    return res


def test_second_chain_two_link_elastic_elbow(second_chain_plan):
    res = second_chain_plan
    assert list(res.trajectory.columns[:12]) == ["t", "q1", "q2", "dq1", "dq2", "ddq1", "ddq2", "delta2", "ddelta2", "tau1", "tau2", "dddelta2"]
    d = res.plan["distance"]
    assert d["within_1_percent"] or d["limited_by"], d
    check_junction(res, samples=False)
    check_limits(res, continuity=False)


def test_the_csv_names_a_models_inputs_tau_k_whatever_it_calls_them(second_chain_plan, tmp_path):
    """The torque columns of trajectory.csv and braking.csv are tau1..taum in the plant's input order, as the joint
    columns are q1..qn whatever the model calls its coordinates: a model with inputs u_sh, u_el had its columns
    named so, which the co-simulation (tau1..taun) refused after the plan. The 1 kHz check reads them so too."""
    import shutil

    from model import MODELICA_DIR
    from planner.trajectory import sample_frame
    from planner.verify import check_samples

    src = tmp_path / "modelica"
    shutil.copytree(MODELICA_DIR, src)
    mo = src / "LWRPitch" / "TwoLinkElasticElbow.mo"
    text = mo.read_text()
    for old, new in (("input Real tau1(", "input Real u_sh("), ("input Real tau2(", "input Real u_el("),
                     ("tau_j[1] = tau1;", "tau_j[1] = u_sh;"), ("tau_m = tau2,", "tau_m = u_el,")):
        assert old in text
        text = text.replace(old, new, 1)
    mo.write_text(text)
    plant = load_plant("LWRPitch.TwoLinkElasticElbow", src)
    assert plant.input_names == ["u_sh", "u_el"]
    dyn = build_dynamics(plant, second_chain_plan.config.stiffness_parameter)
    names = column_names(dyn)
    assert {u: names[u] for u in plant.input_names} == {"u_sh": "tau1", "u_el": "tau2"}
    # the second chain's plan, sampled again on the renamed plant: the same columns, and its 1 kHz check passes
    res = second_chain_plan
    fr, orig = res.trajectory, column_names(plant_and_dynamics(res)[1])
    Q, V, A = (np.array([fr[p + orig[n]].to_numpy() for n in plant.positions]) for p in ("", "d", "dd"))
    TAU = np.array([fr[f"tau{k + 1}"].to_numpy() for k in range(2)])
    frame = sample_frame(dyn, fr["t"].to_numpy(), Q, V, A, TAU, fr["theta"].to_numpy(), fr["segment"].to_numpy())
    assert list(frame.columns) == list(fr.columns)
    params = plant.parameter_vector(res.parameters)
    assert not check_samples(dyn, res.config, res.swing.k, SimpleNamespace(frame=frame), params).violations


def test_a_braking_re_solve_whose_limits_exclude_its_release_is_not_made(lwr_plan, monkeypatch):
    """The braking NLP starts at the release state, so its rows there are constants: a verify round whose
    tightened limits exclude the release velocity cannot converge, and that grid's verify loop stops at once,
    naming the coordinate and the 1 kHz excesses (braking.release_outside_limits). Found on the second chain,
    where each such re-solve ran its four guesses to IPOPT's cap (16-20 s), three times per plan. Here on the
    default plan, with the verify loop's tightening made to take A3's velocity limit 1 % below the release: one
    braking solve on [braking] grid, one on twice that from it (plan_braking's refinement), then the message,
    which names both grids."""
    import planner.braking as braking
    from planner.stage2 import swing_problem
    from planner.trajectory import assemble

    res, _ = lwr_plan
    cfg = res.config
    _, dyn = plant_and_dynamics(res)
    prob = swing_problem(dyn, cfg.degree, cfg.grid)
    traj = assemble(dyn, cfg, prob, None, res.swing, res.onset)
    i = dyn.pos_index["q[2]"]
    monkeypatch.setattr(braking, "tighten", lambda m, over: {**m, "qd": m["qd"] + 0.01 * cfg.limits.qd_max[1]
                                                              * (np.arange(dyn.npos) == i)})
    grids = []      # (grid, from the generated guesses, a verify re-solve) of each braking solve
    solve = braking._solve
    monkeypatch.setattr(braking, "_solve", lambda *a, **k: grids.append((k["grid"], k["warm"] is None,
                                                                         k.get("resolve", False))) or solve(*a, **k))
    with pytest.raises(PlanError, match=r"lie below the release state that the braking starts from \(q\[2\] "
                                        r"velocity [0-9.]+ above [0-9.]+ \(limit 2.23402\)\)") as err:
        braking.plan_braking(dyn, cfg, prob, res.swing, traj)
    # from the guesses on the config's grid, then warm on the refined one, with the full iteration cap (not a
    # verify re-solve's: the second chain's refined braking took 34 iterations from the braking of 30)
    assert grids == [(cfg.braking_grid, True, False), (2 * cfg.braking_grid, False, False)], grids
    assert f"(on [braking] grid {2 * cfg.braking_grid}, from the braking of grid {cfg.braking_grid}" in str(err.value)
    assert any("in the braking segment" in b for b in err.value.binding), err.value.binding


def test_a_braking_whose_verify_loop_fails_on_its_grid_is_solved_on_a_finer_one(second_chain_plan):
    """The second chain: its braking's 1 kHz samples exceed both link velocity limits 0.1 s after a release at
    99.8 % of them, between the 30 checkpoints, and tightened they leave no room at the release, so that grid's
    verify loop fails. braking.plan_braking then solves it again on 60 checkpoints from the braking of 30, and
    there it holds every limit (after the release re-planned for it, realise.brakeable_release; before the
    refinement the chain had no braking). braking.release_outside_limits at the release: nothing with the
    untightened limits; a velocity margin past the release velocity and a position margin past the release
    pose are each named."""
    from planner.braking import release_outside_limits
    from planner.verify import zero_margins

    b = second_chain_plan.plan["braking"]
    assert b["planned"] and b["grid"] == 2 * second_chain_plan.config.braking_grid and b["grid_refined"], b
    rounds = b["verification"]["rounds"]
    assert rounds[0]["grid"] == second_chain_plan.config.braking_grid and rounds[0]["violations"], rounds
    assert rounds[-1]["grid"] == b["grid"] and not rounds[-1]["violations"], rounds
    check_braking(second_chain_plan, second_chain_plan.out_dir)     # one motion within every limit, to rest
    # the check itself, at the release of the plan: inside untightened limits; outside once a velocity margin
    # takes the limit below the release velocity, or a position margin moves a bound past the release pose
    res = second_chain_plan
    plant, dyn = plant_and_dynamics(res)
    names = column_names(dyn)
    state = res.plan["release"]["state"]
    q = np.array([state[names[n]] for n in plant.positions])
    v = np.array([state["d" + names[n]] for n in plant.positions])
    margins = zero_margins(dyn)
    assert release_outside_limits(dyn, res.config, res.swing.k, q, v, margins) == []
    vmax = res.config.limits.qd_max[0]
    margins["qd"][dyn.pos_index["q[1]"]] = vmax - abs(v[dyn.pos_index["q[1]"]]) + 1e-3
    margins["q_max"][dyn.pos_index["q[2]"]] = res.config.limits.q_max[1] - q[dyn.pos_index["q[2]"]] + 1e-3
    out = release_outside_limits(dyn, res.config, res.swing.k, q, v, margins)
    assert len(out) == 2 and out[0].startswith("q[1] velocity") and out[1].startswith("q[2] position"), out


def test_a_stiff_springs_braking_keeps_its_release_inside_the_tightened_velocity_limit(base_cfg):
    """Ks fixed at 2000: the braking after the re-planned release exceeds the wrist's velocity limit by 0.003 %
    at 1 kHz. verify.tighten's extra (0.2 % of the limit) would take the limit below the release velocity (99.8 %
    of it), which no re-solve can hold; braking.keep_release_inside caps the margin halfway between the excess
    and the release velocity, and the braking passes its second check (before: no braking). The cap itself:
    only where the excess alone leaves room."""
    from planner.braking import keep_release_inside
    from planner.verify import Violation, tighten, zero_margins

    c = small(base_cfg)
    c["stiffness"].update(ks_min=2000.0, ks_max=2000.0, ks_init=2000.0)
    res = plan(c)
    b = res.plan["braking"]
    assert b["planned"], b
    rounds = b["verification"]["rounds"]
    assert any(v.startswith("qd q[3]") for v in rounds[0]["violations"]) and not rounds[-1]["violations"], rounds
    check_limits(res)
    _, dyn = plant_and_dynamics(res)
    vmax = res.config.limits.qd_max[2]
    v = np.zeros(dyn.npos)
    v[dyn.pos_index["q[3]"]] = 0.998 * vmax
    i = dyn.pos_index["q[3]"]
    for excess, capped in ((1e-4, True), (0.0019 * vmax, True), (0.003 * vmax, False)):
        over = [Violation("qd", i, "q[3]", "braking", excess, vmax, 0.5)]
        before = zero_margins(dyn)
        after = tighten(before, over)
        kept = keep_release_inside(dyn, res.config, res.swing.k, v, before, after, over)
        room = 0.002 * vmax
        if capped:
            assert kept["qd"][i] == pytest.approx(excess + 0.5 * (room - excess)) and kept["qd"][i] < room
        else:       # the excess alone excludes the release: left to release_outside_limits
            assert kept["qd"][i] == after["qd"][i] > room


def test_second_chain_plan_co_simulates_within_its_limits(second_chain_plan, build_model_fmus):
    # the whole pipeline on another chain: its FMU, the shipped cosim config, the same master and controller
    check_co_simulation(second_chain_plan, build_model_fmus("LWRPitch.TwoLinkElasticElbow"), "twolink_elbow.toml")


def test_second_chain_1khz_samples_continuous_at_the_junction(second_chain_plan):
    check_junction(second_chain_plan, samples=True)
    check_limits(second_chain_plan)


def test_onset_is_solved_on_its_first_grid_and_refined_only_when_over_a_limit(lwr_plan, second_chain_plan):
    """realise.realise: an onset is solved on `[charging] first_grid` checkpoints first and kept if the whole plan
    passes its 1 kHz check (the default LWR plan); the second chain's onset is over a limit between those
    checkpoints, so it is solved again on `[charging] grid` in the first whole-plan round, before any limit is
    tightened, and the plan passes its check in the end (with the coarse grid alone it stayed over after six
    tightening rounds)."""
    res, _ = lwr_plan
    cfg = res.config
    assert 0 < cfg.onset_first_grid < cfg.onset_grid
    assert res.plan["solver"]["onset"]["grid"] == cfg.onset_first_grid
    assert not any("onset_grid_refined" in r for r in res.plan["verification"]["rounds"])
    res2 = second_chain_plan
    rounds = [r for r in res2.plan["verification"]["rounds"] if r.get("segment") != "swing alone"]
    assert rounds[0]["onset_grid_refined"] == cfg.onset_grid
    assert all("onset segment" in v for v in rounds[0]["violations"]) and rounds[0]["violations"]
    assert res2.plan["solver"]["onset"]["grid"] == cfg.onset_grid
    assert not rounds[-1]["violations"]


def test_stage1_finds_the_overhead_throw_at_every_release_angle(base_cfg):
    """Stage 1's starts after the forward ones take the other velocity sign patterns in turn
    (`[release] multistart_other_signs`, stage1.other_velocity_signs). With forward starts only, as before, the
    multistart missed the overhead throw (every velocity at its lower limit) at psi 25-35 deg: d_opt 1.12-1.14 m
    instead of 1.92-1.74 m, the physical bound that the plan is then measured against. The best known optima
    (64 starts) at k = 1.084: 1.9166, 1.8419, 1.7380 m."""
    from planner.stage1 import other_velocity_signs, solve_stage1

    signs = other_velocity_signs(3)
    assert list(signs[0]) == [-1, -1, -1] and len({tuple(s) for s in signs}) == 7 and [1, 1, 1] not in map(list, signs)
    plant = load_plant(base_cfg["plant"]["model"])
    for psi, best in ((25.0, 1.9166), (30.0, 1.8419), (35.0, 1.7380)):
        c = copy.deepcopy(base_cfg)
        c["release"]["psi_deg"] = psi
        cfg = load_config(c)
        dyn = build_dynamics(plant, cfg.stiffness_parameter)
        st1 = solve_stage1(dyn, cfg, plant.parameter_vector(cfg.overrides), 1.084)
        assert st1.d_opt == pytest.approx(best, abs=2e-4), (psi, st1.d_opt, st1.local_optima)
        assert np.all(st1.qd_e < 0) and st1.psi == pytest.approx(np.radians(psi))


def test_plan_at_a_given_release_angle(base_cfg):
    """`[release] psi_deg` given: the plan releases at that angle (atan2(zd, xd) of its release state, and of
    stage 1's) and reaches d_opt of that angle within 1 % (psi 20 deg: 1.9585 of 1.9639 m, measured)."""
    c = small(base_cfg)
    c["release"]["psi_deg"] = 20.0
    res = plan(c)
    rel = res.plan["release"]
    assert rel["psi_deg"] == pytest.approx(20.0, abs=1e-9)
    assert np.degrees(np.arctan2(rel["stage1"]["zd"], rel["stage1"]["xd"])) == pytest.approx(20.0, abs=1e-6)
    assert np.degrees(np.arctan2(rel["zd"], rel["xd"])) == pytest.approx(20.0, abs=0.05)
    assert res.plan["distance"]["within_1_percent"], res.plan["distance"]
    assert res.d_opt == pytest.approx(1.9639, abs=2e-3)
    check_limits(res)


def test_unreachable_release_angle_fails_cleanly(base_cfg, tmp_path):
    c = small(base_cfg)
    c["release"]["psi_deg"] = 89.0
    c["limits"]["z_min"] = 1.5   # above the arm's reach: no release state at all
    out = tmp_path / "plan"
    cfgfile = tmp_path / "bad.toml"
    import tomli_w
    cfgfile.write_text(tomli_w.dumps(c))
    r = subprocess.run([sys.executable, "-m", "planner", "--config", str(cfgfile), "--out", str(out), "--quiet"],
                       capture_output=True, text=True, cwd=ROOT)
    assert r.returncode != 0
    assert "Binding constraints" in r.stderr and "release" in r.stderr
    assert not out.exists()


@pytest.mark.parametrize("signame,code", [("SIGTERM", 143), ("SIGINT", 130)])
def test_planner_stopped_by_a_signal_exits_with_its_code_and_keeps_earlier_results(base_cfg, lwr_plan, tmp_path,
                                                                                   signame, code):
    # SIGINT (Ctrl-C) printed a 33-line traceback of wherever the plan was; now one line, as SIGTERM
    import shutil
    import signal
    import time

    import tomli_w

    _, earlier = lwr_plan
    out = tmp_path / "plan"
    shutil.copytree(earlier, out)
    before = (out / "plan.json").read_text()
    # a release angle of 45 deg: a plan of 20 s or more, so that the signal surely comes in the middle of it
    c = copy.deepcopy(base_cfg)
    c["release"]["psi_deg"] = 45.0
    cfgfile = tmp_path / "psi45.toml"
    cfgfile.write_text(tomli_w.dumps(c))
    # SIGINT at its default even where this process was started with it ignored (a background job), as a
    # terminal's Ctrl-C finds it
    proc = subprocess.Popen([sys.executable, "-m", "planner", "--config", str(cfgfile), "--out", str(out), "--quiet"],
                            cwd=ROOT, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    time.sleep(2.0)                 # past the imports: in stage 1 or 2
    proc.send_signal(getattr(signal, signame))
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == code, err
    assert "Traceback" not in err, err
    # one line, for a kill too (SIGTERM had ended the planner in silence)
    said = "interrupted" if signame == "SIGINT" else "terminated"
    assert err.strip().splitlines()[-1] == f"planner: {said}; {out} holds its earlier results (or, if the plan was " \
        "just being put in place, the new ones, complete)", err
    assert (out / "plan.json").read_text() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plan", "psi45.toml"]


def test_config_that_is_not_a_toml_file_is_named(tmp_path):
    binary = tmp_path / "bin.toml"
    binary.write_bytes(b"\x00\x96\xff not text")
    with pytest.raises(PlanError, match="cannot be read: Is a directory"):
        plan(tmp_path)
    with pytest.raises(PlanError, match="bin.toml is not UTF-8 text"):
        plan(binary)


def test_out_that_is_not_a_plan_folder_is_refused_before_planning(tmp_path):
    # `--out .` by mistake: the folder would have been replaced as a whole, its files deleted
    from planner.__main__ import main

    mine = tmp_path / "notes"
    mine.mkdir()
    (mine / "thesis.tex").write_text("mine")
    (tmp_path / "afile").write_text("data")
    for out, what in ((mine, "thesis.tex"), (tmp_path / "afile", "is not a folder")):
        with pytest.raises(PlanError, match=f"--out: output folder .*{what}"):
            plan(DEFAULT, out_dir=out)
    assert main(["--out", str(mine), "--quiet"]) == 2
    assert (mine / "thesis.tex").read_text() == "mine" and (tmp_path / "afile").read_text() == "data"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "notes"]


def too_weak_to_swing(base_cfg, swing_iterations: int = 300) -> dict:
    """Torques of 1, 1 and 0.05 N m: the arm can be held upright (no gravity torque) but not swung. With 300
    swing iterations per guess, charging swings reach the release state at two k and their segments from the
    held pose fail (30 segment iterations per guess instead of 100: cheaper, the same failure); with 100,
    stage 2 already fails at every k (a cheap PlanError)."""
    c = small(base_cfg)
    c["limits"]["tau_max"] = [1.0, 1.0, 0.05]
    c["vhc"]["ipopt_max_iter"] = swing_iterations
    c["charging"]["ipopt_max_iter"] = 30
    return c


def test_fields_left_out_take_the_default_config_values(base_cfg):
    """One place for the method's numbers: a config with only the robot ([limits], the compliant joint's
    stiffness parameter, the payload it throws) reads like the default config. Before, a field left out took a
    second, different default written in config.py (grid 40 instead of 24, degree 6 instead of 5, multistart 12,
    k 1.0, ...). The payload is the robot's: left out, nothing leaves the arm."""
    import dataclasses

    from planner.config import load_config

    full = load_config(base_cfg)
    robot = {k: base_cfg["plant"][k] for k in ("stiffness_parameter", "payload_parameter")}
    minimal = load_config({"plant": robot, "limits": copy.deepcopy(base_cfg["limits"])})
    differ = [f.name for f in dataclasses.fields(full)
              if f.name not in ("source", "raw") and getattr(full, f.name) != getattr(minimal, f.name)]
    assert not differ, differ
    del robot["payload_parameter"]
    assert load_config({"plant": robot, "limits": copy.deepcopy(base_cfg["limits"])}).payload_parameter == ""
    with pytest.raises(PlanError, match="missing field 'tau_max'"):
        load_config({"plant": {"stiffness_parameter": "wrist.Ks"},
                     "limits": {k: v for k, v in base_cfg["limits"].items() if k != "tau_max"}})
    # every one left out is named at once (a config of a few lines took a run per field)
    with pytest.raises(PlanError, match=r"<dict config>: missing fields 'stiffness_parameter' of \[plant\] and "
                                        r"'q_min_deg', 'q_max_deg', .*'tau_rate_max' of \[limits\]: they describe "
                                        r"the robot, so no default fills them; \S+lwr4plus.toml has the LWR4\+'s"):
        load_config({"release": {"psi_deg": 30.0}})


def test_a_z_min_above_a_joints_reach_fails_in_stage_1_naming_the_joint(base_cfg):
    # z_min bounds every moving joint and the ball holder along the swing: stage 1 now asks it of the joints at
    # the release too (a z_min of 1 m, above the elbow's reach, passed stage 1 and failed the swings after 46 s)
    from planner.stage1 import solve_stage1

    c = small(base_cfg)
    c["limits"]["z_min"] = 1.0
    with pytest.raises(PlanError, match=r"z_min = 1.0 m is out of reach: joint 2 reaches at most 0.71\d m"):
        plan(c)
    # where it is in reach, the release pose keeps every moving joint above it
    c["limits"]["z_min"] = 0.6
    cfg = load_config(c)
    plant = load_plant(cfg.model)
    dyn = build_dynamics(plant, cfg.stiffness_parameter)
    p = plant.parameter_vector(cfg.overrides)
    st1 = solve_stage1(dyn, cfg, p, cfg.k, quiet=True)
    qf = np.zeros(dyn.npos)
    qf[dyn.link_idx] = st1.q_e
    assert np.array(dyn.heights(qf, p)).min() >= 0.6 - 1e-6


def test_infeasible_limits_and_bad_config(base_cfg, tmp_path):
    c = small(base_cfg)
    c["limits"]["tau_max"] = [176.0, 100.0, -1.0]
    # the config's refusal (later failures of a plan name tau_max too)
    with pytest.raises(PlanError, match=r"\[limits\]: every entry of 'tau_max' must be > 0 \(infeasible limits\), "
                                        r"got \[176.0, 100.0, -1.0\]"):
        plan(c)
    with pytest.raises(PlanError, match=r"could not be realised as a plan: .*has no solution within the limits.*"
                                        r"Binding constraints: "):
        plan(too_weak_to_swing(base_cfg))


# one field of the config set wrong (all else the default): the error names the section, the field and the value
BAD_FIELDS = [
    ("plant", "stiffness_parameter", "wrist.nothing", "stiffness_parameter"),
    ("plant", "payload_parameter", "m_ball", r"\[plant\]: payload_parameter 'm_ball' is not a parameter of "
                                            r"LWRPitch.LWR4PlusPitch .*\"\" if nothing leaves the arm"),
    ("plant", "payload_parameter", 0.057, r"\[plant\]: field 'payload_parameter' must be str, got 0.057"),
    ("plant", "payload_parameter", "l[3]", r"\[plant\]: payload_parameter 'l\[3\]' must be a mass \(unit kg\) .*its "
                                          r"unit is 'm'"),
    ("braking", "degree", 8, r"\[braking\]: degree must be >= 9 .*\(got degree=8, grid=30\)"),
    ("braking", "grid", 3, r"\[braking\]: .*grid >= 4 \(got degree=15, grid=3\)"),
    ("braking", "duration_min", 4.0, r"\[braking\]: need 0 < duration_min <= duration_max \(got duration_min=4, "
                                     r"duration_max=3\)"),
    ("braking", "enabled", 1, r"\[braking\]: field 'enabled' must be bool, got 1"),
    ("braking", "release_horizons", [0.01, 0.0], r"\[braking\]: every entry of release_horizons must be in \(0, 1\] s, "
                                                 r"got \[0.01, 0.0\]"),
    ("braking", "release_horizons", 0.01, r"\[braking\]: field 'release_horizons' must be a list of numbers"),
    ("charging", "weight", 1.0, r"\[charging\].*weight"),
    ("charging", "failed_max", 0, r"\[charging\].*failed_max"),
    ("charging", "charging_grid", 3, r"\[charging\].*charging_grid.*got 20, 3"),
    ("vhc", "screen_grid", 2, r"\[vhc\].*screen_grid must be 0.*or >= 4 \(got 2\)"),
    ("charging", "first_grid", 3, r"\[charging\].*first_grid must be 0.*or >= 4 \(got 3\)"),
    ("charging", "screen_grid", 40, r"\[charging\].*screen_grid.*got 40, charging_grid 40"),
    ("vhc", "path_margin", [5e-4, 0.2], r"\[vhc\].*path_margin must be three numbers in \[0, 0.1\).*got \[0.0005, 0.2\]"),
    ("vhc", "path_margin", 0.001, r"\[vhc\].*'path_margin' must be a list of numbers"),
    ("charging", "onset_rate_margin", -0.01, r"\[charging\].*onset_rate_margin must be in \[0, 0.5\) \(got -0.01\)"),
    ("charging", "screen_max_iter", 0, r"\[charging\].*screen_max_iter must be >= 1 \(got 0\)"),
    ("output", "sample_rate", 0.0, r"\[output\]: sample_rate must be in \[10, 100000\] Hz .*got 0"),
    ("limits", "qd_max_deg_s", [0.0, 128.0, 184.0], r"'qd_max_deg_s' must be > 0 \(infeasible limits\), got \[0.0, 128.0, 184.0\]"),
    ("plant", "overrides", {"m[1]": -5.0}, r"\[plant\] overrides: .*m\[1\] = -5 kg is outside its declared range"),
    # a friction override: the defaults are friction-free, the overridden plant is not (eq. (8a) needs it)
    ("plant", "overrides", {"b1": 5.0}, r"with the overrides of .*not quadratic in the velocities \(friction\?\)"),
    ("vhc", "degre", 7, r"\[vhc\]: unknown field\(s\) 'degre' \(did you mean 'degree'\?\)"),
    ("release", "multistart_other_signs", -1, r"\[release\]: multistart_other_signs must be >= 0 \(got -1\)"),
    ("release", "k_refine", -1, r"\[release\]: k_refine must be >= 0 and <= 10 \(got -1\)"),
    # the refusals that no test reached (coverage of the suite, 2026-12-17)
    ("release", "psi_deg", 95.0, r"\[release\]: psi_deg must be \"free\" or a number in \(-90, 90\), got 95.0"),
    ("release", "psi_deg", "up", r"psi_deg must be \"free\" or a number .*got 'up'"),
    ("release", "compliant_mode", "rigid", r"\[release\]: compliant_mode must be 'lwr' or 'spring', got 'rigid'"),
    ("vhc", "secondary", "speed", r"\[vhc\]: secondary must be 'effort' or 'time', got 'speed'"),
    ("release", "k_min", 2.0, r"\[release\]: need 0 < k_min <= k .*k_min=2.0"),
    # a k iteration of thousands of gains ran for hours (k = 1e300: 4252 gains)
    ("release", "k", 1e300, r"\[release\]: the k iteration from k = 1e\+300 down to k_min = 1 by k_factor = 0.85 "
                            r"would try 4.25e\+03 gains, more than 40"),
    ("release", "k_factor", 0.999, r"k_factor = 0.999 would try 407 gains"),
    # a velocity limit of 1e300 deg/s: stage 1 diverged and said "no feasible release state"
    ("limits", "motor_qd_max_deg_s", 1e300, r"\[limits\]: motor_qd_max_deg_s = 1e\+300 deg/s: a velocity limit "
                                           r"must be <= 36000 deg/s"),
    # NLPs too large to build (grid = 1000000 would not fit in memory)
    ("vhc", "grid", 1000000, r"\[vhc\] grid = 1000000 too large: every Bezier degree must be <= 60 "
                             r"and every grid <= 1000"),
    ("braking", "degree", 61, r"\[braking\] degree = 61 too large"),
    ("release", "k_refine", 11, r"\[release\]: k_refine must be >= 0 and <= 10 \(got 11\)"),
    ("charging", "degree", 8, r"\[charging\]: degree and charging_degree must be >= 9 .*got 8, 23"),
    ("vhc", "ipopt_max_iter", 0, r"ipopt_max_iter must be >= 1"),
    ("release", "multistart", 0, r"multistart and starts must be >= 1"),
    ("release", "clearance_time", 1.5, r"\[release\]: clearance_time must be in \[0, 1\) s"),
    ("output", "verify_rounds", -1, r"\[output\]: verify_rounds must be >= 0"),
    ("release", "velocity_margin", 0.3, r"\[release\]: velocity_margin must be in \[0, 0.2\)"),
    ("release", "k", "fast", r"\[release\]: field 'k' must be float, got 'fast'"),
    ("release", "k", float("inf"), r"\[release\]: field 'k' must be finite, got inf"),
    ("limits", "motor_q_min_deg", 200.0, r"motor_q_min_deg >= motor_q_max_deg \(infeasible limits\)"),
    # the bounds themselves (a mutation review: an empty motor range and k_factor = 1, which never ends, passed)
    ("limits", "motor_q_min_deg", 120.0, r"motor_q_min_deg >= motor_q_max_deg \(infeasible limits\)"),
    ("release", "k_factor", 1.0, r"need 0 < k_min <= k and 0 < k_factor < 1 \(got .*k_factor=1.0\)"),
    ("limits", "motor_qd_max_deg_s", 0.0, r"motor_qd_max_deg_s must be > 0 \(infeasible limits\)"),
    ("limits", "q_min_deg", [-30.0, 120.0, -120.0], r"q_min_deg\[1\] >= q_max_deg\[1\] \(joint 2: empty position range"),
    ("limits", "q_max_deg", [210.0, 120.0], r"q_max_deg has 2 entries and q_min_deg 3: each has one entry per joint of the model"),
    ("limits", "tau_rate_max", [1000.0, 1000.0], r"tau_max has 3 entries and tau_rate_max 2: each has one entry per "
                                                 r"input \(torque\) of the model"),
    ("plant", "overrides", 3.0, r"\[plant\]: 'overrides' must be a table of parameter = number"),
    ("plant", "overrides", {"m[9]": 1.0}, r"\[plant\]: override 'm\[9\]' is not a parameter of LWRPitch.LWR4PlusPitch"),
    ("plant", "gravity_parameter", "gee", r"\[plant\]: gravity_parameter 'gee' is not a parameter of "
                                          r"LWRPitch.LWR4PlusPitch \(its parameters in m/s2: g\)"),
    # a parameter of another role (a link mass as g planned 3.43 m at g = 4.6, as the stiffness a 200 kg arm)
    ("plant", "gravity_parameter", "m[1]", r"\[plant\]: gravity_parameter 'm\[1\]' must be gravity, a parameter in "
                                           r"m/s2; LWRPitch.LWR4PlusPitch declares it in 'kg' \(its parameters in m/s2: g\)"),
    ("plant", "stiffness_parameter", "m[1]", r"\[plant\]: stiffness_parameter 'm\[1\]' must be the compliant joint's "
                                             r"spring stiffness, a parameter in N.m/rad; .* in 'kg' \(its parameters in "
                                             r"N.m/rad: wrist.Ks\)"),
    ("plant", "overrides", {"g": 0.0}, r"\[plant\]: gravity g = 0 m/s2: eq. \(1\)'s ball does not fall"),
    ("limits", "motor_qd_max_deg_s", [128.0, 128.0], r"\[limits\]: field 'motor_qd_max_deg_s' must be float \(one "
                                                     r"number, not a list\), got \[128.0, 128.0\]"),
    ("plant", "model", "LWRPitch.NoSuchArm", r"\[plant\]: cannot load model 'LWRPitch.NoSuchArm'"),
    ("vhc", "grid", 2, r"\[vhc\].*degree must be >= 3 and grid >= 4 \(got degree=5, grid=2\)"),
    ("stiffness", "ks_min", 6000.0, r"\[stiffness\].*ks_init <= ks_max \(got ks_min=6000.0, ks_init=1000.0"),
    # a user test (2026-12-17): values that passed these checks, then crashed (a traceback, exit 1), failed late
    # or were silently ignored or misread
    ("plant", "overrides", {"wrist.Ks": 900.0},
     r"\[plant\]: override 'wrist.Ks' is the stiffness parameter .*optimises within \[stiffness\] ks_min..ks_max "
     r"\(200..5000 N m/rad\); to fix Ks, set ks_min = ks_max"),
    ("plant", "overrides", {"g": True}, r"\[plant\]: override 'g' must be a number, got True"),
    ("plant", "overrides", {"m[1]": float("inf")}, r"\[plant\]: override 'm\[1\]' must be finite, got inf"),
    ("plant", "overrides", {"wrist": {"Ks": 900.0}},
     r"\[plant\]: override 'wrist' must be a number, got the table .*quoted: \"wrist.Ks\" = "),
    ("charging", "duration_min", 5.0, r"\[charging\]: need 0 < duration_min <= duration_max \(got duration_min=5, "
                                      r"duration_max=3\)"),
    ("charging", "duration_min", 0.0, r"\[charging\]: need 0 < duration_min <= duration_max \(got duration_min=0,"),
    ("charging", "speed_max", -2.0, r"\[charging\]: speed_max must be > 0 m/s, got -2"),
    ("vhc", "acos_guard", 1.5, r"\[vhc\]: acos_guard must be in \[0, 1\) .*got 1.5"),
    ("vhc", "acos_guard", -0.5, r"\[vhc\]: acos_guard must be in \[0, 1\) .*got -0.5"),
    ("vhc", "alpha_min", -1.0, r"\[vhc\]: alpha_min must be in \(0, 1\) .*got -1"),
    ("vhc", "alpha_min", 1.0, r"\[vhc\]: alpha_min must be in \(0, 1\) .*got 1"),
    ("vhc", "start_acceleration_min", 0.0, r"\[vhc\]: start_acceleration_min must be > 0 m/s\^2, got 0"),
    ("vhc", "secondary_weight", -1e-3, r"\[vhc\]: secondary_weight must be in \[0, 1\) .*got -0.001"),
    ("vhc", "starts", 6, r"\[vhc\]: starts must be <= 5 .*got 6"),
    ("release", "seed", -1, r"\[release\]: seed must be >= 0 \(got -1\)"),
    ("limits", "qd_max_deg_s", [float("inf"), 128.0, 184.0],
     r"\[limits\]: every entry of 'qd_max_deg_s' must be finite, got \[inf, 128.0, 184.0\]"),
    ("limits", "tau_max", [float("nan"), 100.0, 38.0],
     r"\[limits\]: every entry of 'tau_max' must be finite, got \[nan, 100.0, 38.0\]"),
    ("vhc", "path_margin", [5e-4, float("nan"), 2e-3], r"\[vhc\]: every entry of 'path_margin' must be finite"),
]


def test_limits_of_another_chain_are_refused(base_cfg):
    """Limits written for a chain of another size (arrays of consistent length, but not the plant's): the error
    names the plant's links or inputs (config.check_against_plant)."""
    c = small(base_cfg)
    lim = c["limits"]
    for key in ("q_min_deg", "q_max_deg", "qd_max_deg_s"):
        lim[key] = lim[key][:2]
    with pytest.raises(PlanError, match=r"q_min_deg has 2 entries but LWRPitch.LWR4PlusPitch has 3 links"):
        plan(c)
    c = small(base_cfg)
    c["limits"]["tau_max"], c["limits"]["tau_rate_max"] = [176.0, 100.0], [1000.0, 1000.0]
    with pytest.raises(PlanError, match=r"tau_max has 2 entries but LWRPitch.LWR4PlusPitch has inputs"):
        plan(c)


@pytest.mark.parametrize("section, key, value, message", BAD_FIELDS, ids=[f"{s}.{k}" for s, k, _, _ in BAD_FIELDS])
def test_bad_config_field_is_named(base_cfg, section, key, value, message):
    c = small(base_cfg)
    c[section][key] = value
    with pytest.raises(PlanError, match=message):
        plan(c)


def test_bad_config_field_names_the_file(base_cfg, tmp_path):
    """The refusals above name the config file, as every message of config.py does: one of the user test's
    fields from a TOML file (the stiffness override), through the CLI (exit 2, no output folder)."""
    from planner.__main__ import main

    c = small(base_cfg)
    c["plant"]["overrides"] = {"wrist.Ks": 900.0}
    path = tmp_path / "ks_override.toml"
    path.write_text("\n".join(f"[{sec}]\n" + "\n".join(f"{k} = {_toml(v)}" for k, v in d.items())
                              for sec, d in c.items()) + "\n")
    with pytest.raises(PlanError, match=rf"^{re.escape(str(path))} \[plant\]: override 'wrist.Ks' is the stiffness"):
        plan(str(path))
    assert main(["--config", str(path), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    assert not (tmp_path / "out").exists()


def _toml(v) -> str:
    """A TOML value of the default config's kinds (enough for test_bad_config_field_names_the_file)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(k)} = {_toml(x)}" for k, x in v.items()) + "}"
    if isinstance(v, list):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    return json.dumps(v)


def test_bad_stiffness_parameter_names_the_file(base_cfg):
    c = small(base_cfg)
    c["plant"]["stiffness_parameter"] = "wrist.nothing"
    with pytest.raises(PlanError, match=r"^<dict config> \[plant\]: .*stiffness_parameter.*'wrist.nothing'"):
        plan(c)


def test_parameters_used_hold_the_planned_ks():
    """plan.json's plant.parameters_used, from which the co-simulation builds its plant: the Ks that was planned,
    whatever the overrides say (before, an override of the stiffness parameter overwrote it there while the plan
    had optimised Ks; config.py now refuses such an override, this is the second line)."""
    from types import SimpleNamespace

    from planner.outputs import parameters_used

    cfg = SimpleNamespace(stiffness_parameter="wrist.Ks", overrides={"wrist.Ks": 900.0, "m[1]": 5.0})
    assert parameters_used(cfg, 200.0) == {"wrist.Ks": 200.0, "m[1]": 5.0}
    assert parameters_used(SimpleNamespace(stiffness_parameter="wrist.Ks", overrides={}), 22.5) == {"wrist.Ks": 22.5}


def test_charging_segment_is_screened_on_a_coarse_grid_first(base_cfg):
    """charging.screened: a charging segment's first solve runs on `[charging] screen_grid` checkpoints (a
    relaxation) before its own grid; if the relaxation fails, the fine NLP is not solved and the error says
    so; if it passes, the fine one is solved with the config unchanged. A swing from rest is not screened.
    (In a real plan: the charging test passes through the screen to the same 1.9831 m; at psi 45 the screen
    stops the charging candidate in 24 instead of 45 s.)"""
    from types import SimpleNamespace

    from planner.charging import screened

    cfg = load_config(small(base_cfg))
    assert (cfg.charging_screen_grid, cfg.charging_grid) == (10, 40)
    grids = []

    def solve(dyn, cfg, sw, fail_below=0):
        grids.append(cfg.charging_grid)
        if cfg.charging_grid < fail_below:
            raise PlanError("no segment", binding=["height z_min"])
        return "segment"

    charging_swing, rest_swing = SimpleNamespace(y0_max=0.5), SimpleNamespace(y0_max=0.0)
    assert screened(solve, cfg, charging_swing, None) == "segment" and grids == [10, 40]
    grids.clear()
    with pytest.raises(PlanError, match=r"no segment \(on the 10-checkpoint screen.*screen_grid\)") as err:
        screened(solve, cfg, charging_swing, None, fail_below=20)
    assert grids == [10] and err.value.binding == ["height z_min"]
    grids.clear()
    assert screened(solve, cfg, rest_swing, None, fail_below=20) == "segment" and grids == [40]


def test_every_failed_candidate_is_named_and_more_verify_rounds_realise_one(base_cfg):
    """Torque limits x 0.8 with k held at 1.3: two candidates are realised, the charging swing (it reaches the
    release state) and the swing from rest (Y_e/Y_target 0.12). With no verify round (`[output] verify_rounds`
    0) both fail their first 1 kHz check, and the error names both, not only the last one tried. With the
    default 6 rounds the charging swing's plan passes at its 5th check (measured since the release is on a sample,
    6c0ded5: the charging segment's tau1 rate 13.5 -> 116 -> 62 -> 47 -> 0 N m/s over, tau2 215 -> 0, tau3
    17.3 -> 1.2 -> 0 -> 0.6 -> 0; before it, at its 4th check) and is written, within every limit at 1 kHz and within
    1 % of d_opt (1.9840 of 1.9889 m, 1.9822 m before 6c0ded5; before the charging guesses held Y_0 at its bound
    first, the charging swing reached Y_e/Y_target 0.87 only, a 1.7549 m plan)."""
    c = small(base_cfg)
    for sec, d in CHARGING.items():
        c[sec].update(d)
    c["release"].update({"k": 1.3, "k_min": 1.3})
    none = copy.deepcopy(c)
    none.setdefault("output", {})["verify_rounds"] = 0
    with pytest.raises(PlanError, match=r"no swing candidate could be realised as a plan: charging swing at "
                                        r"k = 1.3 .*after 0 verify-and-tighten rounds.*; rest swing at k = 1.3 "
                                        r"\(Y_e/Y_target 0.1.*after 0 verify-and-tighten rounds") as err:
        plan(none)
    assert any("tau_rate tau1" in b and "charging segment" in b for b in err.value.binding), err.value.binding
    res = plan(c)
    assert res.config.verify_rounds == 6 and res.plan["segments"][0]["kind"] == "charging"
    rounds = [r for r in res.plan["verification"]["rounds"] if r.get("segment") != "swing alone"]
    assert 2 < len(rounds) <= 7 and rounds[0]["violations"] and not rounds[-1]["violations"], rounds
    assert res.plan["distance"]["within_1_percent"], res.plan["distance"]
    check_limits(res)


def test_no_held_pose_within_the_torque_limits_fails_before_planning(base_cfg):
    """Low torques and every link kept within 30 deg of its zero: no link configuration holds the arm at rest, so
    the plan fails at once (charging.check_held_pose) naming tau_max and the joints, not after every segment NLP
    has run to its iteration cap. Mutation check: with the default ranges the arm can stand upright (zero
    gravity torque) and the same torque limits pass the check."""
    from planner.charging import check_held_pose
    from planner.config import load_config

    c = small(base_cfg)
    c["limits"].update({"tau_max": [20.0, 20.0, 5.0], "q_min_deg": [-30.0] * 3, "q_max_deg": [30.0] * 3})
    with pytest.raises(PlanError, match=r"tau_max: no held pose.*Binding constraints: torque tau1 at rest") as e:
        plan(c)
    assert "N m > tau_max 20 N m" in str(e.value) and "tau2" not in str(e.value)
    c["limits"].update({k: base_cfg["limits"][k] for k in ("q_min_deg", "q_max_deg")})
    cfg = load_config(c)
    dyn = build_dynamics(load_plant(cfg.model), cfg.stiffness_parameter)
    held = check_held_pose(dyn, cfg, dyn.plant.parameter_vector(cfg.overrides))
    assert held["ratio"] <= 1


def test_failed_run_keeps_earlier_results(base_cfg, lwr_plan, tmp_path):
    res, out = lwr_plan
    before = (out / "plan.json").read_text()
    # a failure of stage 2 itself, after the out folder was accepted
    with pytest.raises(PlanError, match=r"stage 2 \(problem \(13\)\) failed for every initial guess.*"
                                        r"Binding constraints: torque"):
        plan(too_weak_to_swing(base_cfg, swing_iterations=100), out_dir=out)
    assert (out / "plan.json").read_text() == before


@pytest.mark.parametrize("k_fixed", [None, 1.08375], ids=["screens", "k fixed"])
def test_swings_solved_ahead_give_the_same_plan(base_cfg, k_fixed):
    """[vhc] screen_ahead: the k iteration's first swings solved in a forked child process (planner/ahead.py)
    while the plan builds its later NLPs (the coarse screens; with k fixed, that k's swing on the path grid) are
    the swings it would solve itself: the plan is the same, sample for sample, as with them solved in-process,
    and the k loop took every swing the child solved."""
    from planner import ahead
    from planner.api import clear_problem_caches

    if not ahead.available():
        pytest.skip("no second core, no fork, or a threaded test process: swings are solved in-process")
    c = small(base_cfg)
    if k_fixed is not None:
        c["release"].update(k=k_fixed, k_min=k_fixed)
    clear_problem_caches()          # the child runs only while the path-grid solver is still to be built
    res = plan(c)
    report = res.plan["solver"]["screens_ahead"]
    assert report["solved"] >= (1 if k_fixed else 2) and report["taken"] == report["solved"], report
    assert "build_while_screening" in res.timings
    c["vhc"]["screen_ahead"] = False
    clear_problem_caches()
    seq = plan(c)
    assert seq.plan["solver"]["screens_ahead"] == {"solved": 0, "taken": 0}
    assert res.distance == seq.distance and res.ks == seq.ks
    pd.testing.assert_frame_equal(res.trajectory, seq.trajectory, check_exact=True)
    assert res.plan["k_iteration"] == seq.plan["k_iteration"]


def test_a_config_of_another_type_is_a_plan_error():
    # plan([1]) raised a TypeError from deep inside
    with pytest.raises(PlanError, match="a planner config is a TOML file's path or a dict of its sections, got list"):
        plan([1])


def test_plan_error_reads_as_sentences():
    # the binding list follows the message as a sentence of its own, whether the message ends with a period or not
    assert str(PlanError("psi cannot be met", ["release height >= 5.0 m"])) == (
        "psi cannot be met. Binding constraints: release height >= 5.0 m.")
    assert str(PlanError("no swing.", ["torque"])) == "no swing. Binding constraints: torque."
    assert str(PlanError("no swing")) == "no swing"
    # each constraint once, in the order first named (psi 70 deg listed torque tau1 and torque rate tau3 twice)
    e = PlanError("no swing", ["torque tau1", "height z_min", "torque tau1"])
    assert e.binding == ["torque tau1", "height z_min"] and str(e).count("torque tau1") == 1


@pytest.mark.parametrize("signame", ["SIGTERM", "SIGINT"])
def test_interrupt_within_an_ipopt_solve_is_raised_again(signame):
    """CasADi catches an interrupt that arrives during IPOPT's iterations and returns a failed solve: a `kill`
    during a plan then let the search go on to a finished plan and exit 0. `solve_nlp` raises it again."""
    import os
    import signal
    import threading
    import time

    import casadi as ca

    from atomicdir import sigterm_as_interrupt
    from planner.nlp import solve_nlp

    n = 2000      # a Rosenbrock chain asked for tol 1e-30: IPOPT iterates until it is stopped
    x = ca.SX.sym("x", n)
    f = ca.sum1(100 * (x[1:] - x[:-1] ** 2) ** 2 + (1 - x[:-1]) ** 2)
    # max_wall_time: if the signal went astray, the solve ends (and the test fails) instead of running on
    opts = {"print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes", "ipopt.max_iter": 10**6, "ipopt.tol": 1e-30,
            "ipopt.acceptable_iter": 0, "ipopt.hessian_approximation": "limited-memory", "ipopt.max_wall_time": 20.0}
    solver = ca.nlpsol("endless", "ipopt", {"x": x, "f": f}, opts)
    sig = getattr(signal, signame)
    expected = KeyboardInterrupt if sig == signal.SIGINT else SystemExit

    def solve(call):
        threading.Timer(0.5, os.kill, (os.getpid(), sig)).start()
        t0 = time.perf_counter()
        try:
            call(x0=np.full(n, -1.0))
        except expected as e:
            return e, time.perf_counter() - t0
        return None, time.perf_counter() - t0

    # Python's own SIGINT handler, whatever this process inherited: a job started in the background of a
    # non-interactive shell (`make test &`, a CI runner) has SIGINT ignored, and sigterm_as_interrupt leaves an
    # ignored or a caller's SIGINT as it is
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with sigterm_as_interrupt():
            swallowed, _ = solve(solver)                        # the bare call: CasADi keeps the interrupt
            assert swallowed is None and solver.stats()["return_status"] == "NonIpopt_Exception_Thrown"
        with sigterm_as_interrupt():
            raised, seconds = solve(lambda **a: solve_nlp(solver, **a))
    finally:
        signal.signal(signal.SIGINT, previous)
    assert isinstance(raised, expected) and seconds < 15
    if expected is SystemExit:
        assert raised.code == 143


def test_a_single_failed_candidate_is_named_in_the_error():
    """With one candidate to realise and its realisation failing, the error says which swing it was about (before,
    only the realisation's own message: tau x 0.8 with k held at 1.3 and speed_max 2 on the default grid)."""
    from planner.k_search import KSearch

    search = KSearch.__new__(KSearch)
    search.errors_all = [PlanError("the swing's thetad^2 reaches zero", binding=["thetad^2 > 0"])]
    search.attempts = [
        {"k": 1.3, "start": "charging", "Y_e/Y_target": 0.1215, "dropped": "its optimum needs no charging"},
        {"k": 1.3, "start": "rest", "Y_e/Y_target": 0.1215, "reached": False},
        {"k": 1.3, "candidate": "rest", "realised": False, "Y_e/Y_target": 0.1215,
         "reason": "the swing's thetad^2 reaches zero", "binding": ["thetad^2 > 0"]},
    ]
    err = search.failure()
    assert str(err).startswith("the one swing candidate to realise could not be realised as a plan: rest swing at "
                               "k = 1.3 (Y_e/Y_target 0.121): the swing's thetad^2 reaches zero")
    assert err.binding == ["thetad^2 > 0"]
    search.attempts = search.attempts[:2]          # nothing realised and failed: the last error as it is
    assert search.failure() is search.errors_all[-1]


def test_a_violated_torque_block_names_its_input():
    """stage2.violated_blocks, the failure message of a swing, onset or braking NLP: tau_max = [1, 1, 1] said
    'torque (violated by 176, scaled)', not which input. The torque rows are (input, point), inputs fastest."""
    from planner.stage2 import violated_blocks

    prob = SimpleNamespace(dyn=SimpleNamespace(plant=SimpleNamespace(input_names=["tau1", "tau2"])),
                           gnames=[("velocity", 2), ("torque", 4), ("torque rate", 4)],
                           lbg=-np.ones(10), ubg=np.ones(10))
    g = np.array([0.0, 1.2, 0.5, -0.5, 0.3, -1.5, 0.0, 0.0, 0.0, 0.0])
    assert violated_blocks(prob, g) == ["velocity (violated by 0.2, scaled)", "torque tau2 (violated by 0.5, scaled)"]
