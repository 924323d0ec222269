"""The co-simulation of the planner's pitch (issue 4, "What it must show").

Plan: out/plan when current, else the planner run once into a temporary directory
(tests/test_cosim_support.py); FMUs: the session fixture `fmu_paths` (tests/conftest.py).

Stated tolerances:
- nominal: landing distance within 1 % of the planned one; rigid joints' max tracking
  error <= 0.5 deg;
- virtual constraints (eq. (7a)): every joint and motor angle within VHC_TOL_DEG of the
  plan's Phi(theta) at the co-simulated path variable theta (eq. (16)), nominal scenario;
- ME and CS FMUs: landing distances within 0.5 % of each other;
- realistic: completes, all logged values finite, the degradation is reported; with the friction
  compensated (realistic_compensated), the distance error is under a third of the realistic one;
- the same seed gives byte-identical outputs, another seed different ones.
"""
from __future__ import annotations

import copy
import json
import math
import re

import numpy as np
import pandas as pd
import pytest

from cosim.config import load_config
from cosim.report import summary_rows
from cosim.run import CosimSession, write_run
from test_cosim_support import ROOT, planner_plan_dir

CONFIG = ROOT / "cosim" / "configs" / "default.toml"
VHC_TOL_DEG = 0.1


@pytest.fixture(scope="session")
def plan_dir():
    return planner_plan_dir()


def _run(plan_dir, fmu, scenario="nominal", integrator="fmu", seed=None, out=None):
    cfg = load_config(CONFIG, scenario=scenario, integrator=integrator)
    cfg.progress = False
    if seed is not None:
        cfg.scenario.seed = seed
    s = CosimSession(cfg, plan_dir, fmu)
    try:
        r = s.run()
    finally:
        s.close()
    if out is not None:
        write_run(r, out)
    return r


@pytest.fixture(scope="session")
def nominal_cs(plan_dir, fmu_paths, tmp_path_factory):
    out = tmp_path_factory.mktemp("cosim") / "nominal"
    return _run(plan_dir, fmu_paths["cs"], out=out), out


@pytest.fixture(scope="session")
def nominal_me(plan_dir, fmu_paths):
    return _run(plan_dir, fmu_paths["me"], integrator="rk4")


def test_nominal_landing_distance_within_1_percent(nominal_cs):
    m = nominal_cs[0].metrics
    assert abs(m["distance_error_rel"]) <= 0.01, m["distance_error_rel"]
    assert m["cosim_distance_m"] > 0


def test_the_report_says_what_a_release_5_ms_off_would_cost(nominal_cs):
    """metrics.json release_timing_rel: the landing had the ball left 5 ms early or late, from the co-simulated ball
    holder's state then (here on ticks: the release is at a sample, t_e = 0.627 s), and the report's row."""
    from cosim.ball import vacuum_distance
    from cosim.report import summary_rows

    r = nominal_cs[0]
    m, ee = r.metrics, r.log.y[:, r.layout["ee"]]
    k = round(m["release_time_s"] / r.config.step)
    assert abs(k * r.config.step - m["release_time_s"]) < 1e-12
    for key, dk in (("-5 ms", -5), ("+5 ms", 5)):
        d = vacuum_distance(*ee[k + dk], g=r.plan.g)
        assert m["release_timing_rel"][key] == pytest.approx(d / m["cosim_distance_m"] - 1.0, rel=1e-9, abs=1e-12)
    assert m["release_timing_rel"]["+5 ms"] < -0.005 < m["release_timing_rel"]["-5 ms"] < 0     # late costs more
    row = dict(summary_rows(m))["release timing"]
    assert row.startswith("landing -0.2") and "% if released 5 ms early, -0.8" in row and "5 ms late" in row, row


def test_nominal_rigid_joints_track_within_half_a_degree(nominal_cs):
    r = nominal_cs[0]
    rigid = [f"q{i + 1}" for i, c in enumerate(r.config.controller["compliant"]) if not c]
    assert rigid
    for j in rigid:
        assert r.metrics["max_tracking_error_deg"][j] <= 0.5, (j, r.metrics["max_tracking_error_deg"])


def test_nominal_stays_on_the_virtual_constraints(nominal_cs):
    vhc = nominal_cs[0].metrics["vhc_deviation_rad"]
    assert vhc["plan_samples"] > 20 and vhc["samples"] >= 0.9 * vhc["plan_samples"]
    dev = {k: math.degrees(v) for k, v in vhc.items() if k.startswith(("q", "delta"))}
    assert dev and max(dev.values()) <= VHC_TOL_DEG, dev


def test_nominal_outputs_written(nominal_cs):
    r, out = nominal_cs
    m = json.loads((out / "metrics.json").read_text())
    assert m["scenario"] == "nominal" and m["planned_distance_m"] == pytest.approx(r.plan.planned_distance)
    df = pd.read_csv(out / "cosim.csv")
    assert len(df) == r.log.ticks + 1 and np.all(np.isfinite(df.to_numpy()))
    assert df["t"].diff().dropna().round(9).eq(0.001).all()  # 1 kHz
    for col in ("q1_ref", "q1", "dq3", "delta3", "ddelta3_ref", "tau3_cmd", "tau3_applied", "tau_s3", "x", "zd",
                "command_lost"):
        assert col in df.columns
    report = (out / "report.md").read_text()
    assert "fig4_joints.png" in report and "| velocity | 0 | 0 rad/s | 0 % | - |" in report
    assert all("worst_excess_of_limit" in v for v in m["limit_violations"].values())
    assert "## How close each joint came to its limits" in report
    # the planned braking moves the arm away from the ball: it is the contact distance (the ball's radius and the
    # arm's half-width, 98.5 mm) from the links after 136 ms on the default plan (2026-12-18), and the arm does not
    # come back to it
    c = m["ball_clearance"]
    assert 0.10 < c["left_after_s"] < 0.17 and c["comes_back"] is False and c["contact_m"] == pytest.approx(0.0985)
    assert "ms after the release; the arm does not come back to it" in report
    # an arm that came back to the ball fails the run's checks, naming the link and the time
    from cosim.report import checks, summary_rows

    came_back = {**m, "ball_clearance": {**c, "comes_back": True, "back_at_s": 0.25, "back_link": 3,
                                         "back_min_m": 0.012}}
    assert checks(m) == [] and checks(came_back) == [
        "the arm comes back to the ball after the release: within 98.5 mm of its centre from 0.250 s after the "
        "release on, 12 mm at the closest (link 3, joint 3 to the ball holder)"]
    assert dict(summary_rows(came_back))["checks"].startswith("FAILED: the arm comes back")


def test_the_ball_clearance_is_of_the_runs_own_arm(plan_dir, fmu_paths, tmp_path):
    """A scenario whose last link is 30 mm longer: the ball starts at the run's own holder, so it leaves the arm
    about when the nominal's does; measured against the plan's links (the controller's model) it had left after
    28 ms instead of 78 ms, with the ball's radius alone as the contact distance (cosim/metrics.py
    run_kinematics)."""
    cfg_path = tmp_path / "long.toml"
    cfg_path.write_text(CONFIG.read_text() + '\n[scenarios.long]\ndescription = "last link 30 mm longer"\n'
                                             'parameters = { "l[3]" = 0.208 }\n')
    left = {}
    for scenario in ("nominal", "long"):
        cfg = load_config(cfg_path, scenario=scenario)
        cfg.progress, cfg.ball["arm_radius"] = False, 0.0     # the ball's radius alone: a change of 30 mm shows
        s = CosimSession(cfg, plan_dir, fmu_paths["cs"])
        try:
            left[scenario] = s.run().metrics["ball_clearance"]["left_after_s"]
        finally:
            s.close()
    assert left["long"] == pytest.approx(left["nominal"], rel=0.25), left


def test_nominal_braking_after_the_release_holds_every_limit_and_ends_at_rest(nominal_cs):
    """The default config simulates the plan's braking segment (braking.csv, `[run] extra_time = "braking"`) and
    0.1 s of the hold after it. Held at the release pose instead, the arm exceeded its torque limits 2.4 x and
    its torque rates 90 x there; with the planned braking no limit is exceeded and the arm is at rest."""
    r, out = nominal_cs
    a = r.metrics["after_release"]
    assert r.plan.braking_end is not None and a["braking_planned"] and a["stopped_early"] is None
    assert a["hold_after_s"] == r.plan.braking_end
    assert r.t[-1] >= r.plan.braking_end + 0.1 - 1e-9
    assert {k: v["count"] for k, v in a["limit_violations"].items()} == dict.fromkeys(a["limit_violations"], 0)
    df = pd.read_csv(out / "cosim.csv")
    end = df[df["t"] >= r.plan.braking_end]
    for i in range(r.plan.n_joints):
        # the reference is the plan's, braking included, and the arm follows it to rest
        assert np.max(np.abs(end[f"dq{i + 1}_ref"])) == 0.0 and np.max(np.abs(end[f"dq{i + 1}"])) < 0.01
        assert np.max(np.abs(df[f"q{i + 1}"] - df[f"q{i + 1}_ref"])) < np.radians(0.5)
    assert a["compliant_hold"] is True
    report = (out / "report.md").read_text()
    # what the client plays, not a claim about the arm (the realistic run's wrist ends 51 deg off the planned rest)
    assert "The plan's braking segment (braking.csv), played by the client, is planned to bring the arm to rest" in \
        report and "the compliant joint by its motor, where it is then" in report
    assert "| checks | passed: the landing within 1 % of the planned distance, no limit exceeded, every joint and motor " \
        "within 1 deg of its reference (after the release too), the arm not back to the ball once it left |" in report


def test_after_the_braking_the_compliant_joint_is_held_by_its_motor(plan_dir, fmu_paths):
    """PitchClient's motor hold: after the planned braking the compliant joint's motor is held where it came to
    rest (its angle told from the measured link angle and spring torque). In pure torque mode, as during the
    pitch, the wrist drifted off the hold: 0.20 deg after 3 s of hold and 39 deg 10 s after the release on the
    default plan. Both loops (the compiled tick and the Python blocks) run the same law."""
    runs = {}
    for loop, hold in (("auto", True), ("python", True), ("auto", False)):
        cfg = load_config(CONFIG)
        cfg.progress, cfg.loop, cfg.extra_time = False, loop, 4.0
        cfg.controller["compliant_hold"] = hold     # false: the pure torque mode kept after the braking
        s = CosimSession(cfg, plan_dir, fmu_paths["cs"])
        try:
            runs[loop, hold] = r = s.run()
        finally:
            s.close()
        assert r.metrics["after_release"]["stopped_early"] is None
    r = runs["auto", True]
    assert np.max(np.abs(r.log.y - runs["python", True].log.y)) < 1e-9
    end = r.t >= r.plan.braking_end
    q3 = r.log.y[end, r.layout["q"]][:, 2]
    drift = {hold: np.degrees(np.max(np.abs(runs["auto", hold].log.y[end, r.layout["q"]][:, 2] - q3[0])))
             for hold in (True, False)}
    assert drift[True] < 0.01 and drift[False] > 10 * drift[True], drift
    assert np.max(np.abs(r.log.y[r.t >= r.plan.braking_end + 3.0, r.layout["dq"]])) < 2e-3     # at rest
    assert {k: v["count"] for k, v in r.metrics["after_release"]["limit_violations"].items()} == \
        dict.fromkeys(r.metrics["after_release"]["limit_violations"], 0)


def test_the_ball_leaves_the_plant_at_the_release_as_the_braking_was_planned(nominal_cs, nominal_me, plan_dir,
                                                                             fmu_paths):
    """The plan's braking is planned without the ball (plan.json release.payload, planner/braking.py). The
    co-simulation sets its mass (the plant's m_tip) to 0 from the first tick at or after t_e (t_e's own), in the CS FMU
    between two steps and in the ME FMU in Event Mode, and the wrist then follows the planned braking. With
    `[run] release_payload = false` the arm keeps the ball, and the wrist, driven by the ball-less torques
    without stiffness (FRI k = 0 on the compliant joint), leaves the planned braking by far more."""
    r, out = nominal_cs
    t_e, h = r.plan.release_time, r.config.step
    assert r.plan.payload == {"parameter": "m_tip", "mass": pytest.approx(0.057)}
    for run in (r, nominal_me):
        pay = run.metrics["payload"]
        # at t_e itself: the planner puts t_e on a tick of the 1 kHz loop (plan.json timing.hold_duration)
        assert pay["parameter"] == "m_tip" and pay["rule"] == "time" and abs(pay["released_at_s"] - t_e) < 1e-9
    assert json.loads((out / "metrics.json").read_text())["payload"]["released_at_s"] == r.metrics["payload"]["released_at_s"]
    assert f"| ball left the plant | at {r.metrics['payload']['released_at_s']:.4f} s (m_tip 0.057 kg -> 0) |" in \
        (out / "report.md").read_text()

    def braking_deviation(run):     # the wrist's largest distance from the planned braking [rad]
        after = run.t > t_e + h     # from the second tick after the release on, as metrics.json after_release
        dev = np.max(np.abs(run.log.y[after, run.layout["q"]][:, 2] - run.ref["q"][after, 2]))
        assert run.metrics["after_release"]["max_tracking_error_deg"]["q3"] == pytest.approx(np.degrees(dev))
        return dev

    released, me = braking_deviation(r), braking_deviation(nominal_me)
    assert released < np.radians(0.2) and me < np.radians(0.2)
    cfg = load_config(CONFIG, scenario="nominal", integrator="fmu")
    cfg.progress, cfg.release_payload = False, False
    s = CosimSession(cfg, plan_dir, fmu_paths["cs"])
    try:
        kept = s.run()
    finally:
        s.close()
    assert kept.metrics["payload"] is None
    assert "ball left the plant" not in dict(summary_rows(kept.metrics))
    assert kept.metrics["cosim_distance_m"] == pytest.approx(r.metrics["cosim_distance_m"], abs=1e-6)    # thrown before
    assert braking_deviation(kept) > 10 * released, (braking_deviation(kept), released)


def test_closest_approach_to_the_velocity_limits_is_the_logs(nominal_cs):
    """metrics.json `closest`: the peak use of each velocity limit equals max |dq| / limit in cosim.csv up to
    the release tick; the plan releases at its velocity limits (margin 0.2 %), and the tracking run with it."""
    r, out = nominal_cs
    m = json.loads((out / "metrics.json").read_text())
    df = pd.read_csv(out / "cosim.csv")
    upto = df[df["t"] <= m["release_time_s"] + 1.5e-3]          # ticks 0 .. release tick + 1, as the metrics
    lim = r.plan.limits.dq_max
    for i, c in enumerate(m["limit_violations"]["velocity"]["closest"].values()):
        assert c["use_of_limit"] == pytest.approx(upto[f"dq{i + 1}"].abs().max() / lim[i], rel=1e-9)
        assert c["margin"] == pytest.approx(lim[i] - upto[f"dq{i + 1}"].abs().max(), rel=1e-6, abs=1e-12)
    plan_use = [c["use_of_limit"] for c in m["limit_violations_of_the_plan"]["velocity"]["closest"].values()]
    assert 0.99 <= max(plan_use) <= 1.0, plan_use
    run_use = [c["use_of_limit"] for c in m["limit_violations"]["velocity"]["closest"].values()]
    assert max(run_use) == pytest.approx(max(plan_use), abs=0.01), (run_use, plan_use)
    # the plan's figures are of its samples over the run's span, trajectory.csv's (and the tick after the release,
    # which is braking.csv's first): the braking's q1 goes down to 1.19 rad, 18 % of its range where the swing's
    # 11 % is, and had been counted here
    samples = pd.concat([pd.read_csv(r.plan.directory / "trajectory.csv"), pd.read_csv(r.plan.directory / "braking.csv")])
    span = samples[samples["t"] <= m["release_time_s"] + 1.5e-3]
    assert samples["t"].max() > m["release_time_s"] + 0.1          # the plan has a braking, and it is left out
    lo, hi = r.plan.limits.q_min, r.plan.limits.q_max
    for i, c in enumerate(m["limit_violations_of_the_plan"]["position"]["closest"].values()):
        mid, half = (lo[i] + hi[i]) / 2, (hi[i] - lo[i]) / 2
        assert c["use_of_limit"] == pytest.approx((span[f"q{i + 1}"] - mid).abs().max() / half, rel=1e-9), i


def test_me_and_cs_fmus_land_within_half_a_percent(nominal_cs, nominal_me):
    d_cs, d_me = nominal_cs[0].metrics["cosim_distance_m"], nominal_me.metrics["cosim_distance_m"]
    assert abs(d_me / d_cs - 1.0) <= 0.005, (d_cs, d_me)


def test_the_fmi2_fmus_model_exchange_runs_as_the_fmi3_fmu(plan_dir, fmu_paths, nominal_me, nominal_cs):
    """The FMI 2.0 FMU runs as Co-Simulation by default ([run] interface "auto"); with interface "me" its Model
    Exchange is integrated by the master's RK4, sample for sample the FMI 3.0 ME FMU's run (the same equations, the
    same integrator and inputs)."""
    from cosim.run import cosim_table

    assert nominal_cs[0].metrics["fmu_kind"] == "FMI 2.0 Co-Simulation"
    cfg = load_config(CONFIG, scenario="nominal", integrator="rk4", interface="me")
    cfg.progress = False
    s = CosimSession(cfg, plan_dir, fmu_paths["cs"])
    try:
        r = s.run()
    finally:
        s.close()
    assert (r.metrics["fmu_kind"], nominal_me.metrics["fmu_kind"]) == ("FMI 2.0 Model Exchange", "FMI 3.0 Model Exchange")
    pd.testing.assert_frame_equal(cosim_table(r), cosim_table(nominal_me), check_exact=True)
    assert r.metrics["cosim_distance_m"] == nominal_me.metrics["cosim_distance_m"]


@pytest.fixture(scope="session")
def realistic_runs(plan_dir, fmu_paths, tmp_path_factory):
    base = tmp_path_factory.mktemp("realistic")
    a = _run(plan_dir, fmu_paths["cs"], scenario="realistic", out=base / "a")
    b = _run(plan_dir, fmu_paths["cs"], scenario="realistic", out=base / "b")
    c = _run(plan_dir, fmu_paths["cs"], scenario="realistic", seed=12345, out=base / "c")
    return a, b, c, base


def test_realistic_completes_without_nan_and_reports_degradation(realistic_runs, nominal_cs):
    a = realistic_runs[0]
    assert np.all(np.isfinite(a.log.y)) and np.all(np.isfinite(a.log.tau_applied))
    m = a.metrics
    for key in ("cosim_distance_m", "distance_error_rel", "release_speed_error_rel"):
        assert math.isfinite(m[key])
    assert a.config.scenario.command_loss_rate > 0 and m["commands_lost"] == int(a.log.command_lost.sum())
    # the summary's lost packets: the whole run's, and how many before the release (the span of its violations)
    t_before = np.arange(a.log.ticks) * a.config.step <= m["release_time_s"] + 1e-9     # tick k at k x step
    assert 0 < m["commands_lost_before_release"] == int(a.log.command_lost[t_before].sum()) < m["commands_lost"]
    assert (f"commands {m['commands_lost']} ({m['commands_lost_before_release']} before the release)"
            in dict(summary_rows(m))["lost packets"])
    # friction, mismatch and delay must show: tracking is worse than nominal
    nom = nominal_cs[0].metrics
    assert max(m["max_tracking_error_rad"].values()) > max(nom["max_tracking_error_rad"].values())
    # and the summary says so in one row, with the plant the scenario made (its report gave numbers, no verdict,
    # and "record matches" as if the planned plant had run)
    rows = dict(summary_rows(m))
    assert rows["checks"].startswith("FAILED: the landing is ") and "samples over a limit before the release: " \
        in rows["checks"] and re.search(r"more than 1 deg from the reference before the release: [^;]*q3 2\d\.", rows["checks"])
    assert "wrist.Ks 200 -> 190" in rows["plant changed by the scenario"] and "wrist.fc 0 -> 4.72" in \
        rows["plant changed by the scenario"]
    assert m["plant_changed_by_scenario"]["b1"] == [0.0, 15.3]
    angles = [float(a) for a in re.findall(r"(-?[\d.]+) deg", rows["release angle"])]
    assert angles[0] == pytest.approx(math.degrees(a.plan.psi), abs=0.01) and abs(angles[1] - angles[0]) > 1
    assert "checks" in dict(summary_rows(nom)) and dict(summary_rows(nom))["checks"].startswith("passed")
    # a motor off its reference before the release fails the checks too (they had held the joints alone there)
    from cosim.report import checks

    motor = next(iter(nom["max_motor_error_rad"]))
    off = {**nom, "max_motor_error_rad": {**nom["max_motor_error_rad"], motor: math.radians(1.5)}}
    assert checks(off) == [f"more than 1 deg from the reference before the release: {motor} 1.50 deg"]
    assert "plant changed by the scenario" not in dict(summary_rows(nom))


def test_friction_compensation_recovers_most_of_the_distance_lost_to_friction(plan_dir, fmu_paths, realistic_runs):
    """The paper assumes friction "negligible or compensated by control": with 90 % of the identified friction fed
    forward at the planned velocities (same friction, noise, delay, losses and mismatch), the compliant wrist no
    longer sticks, and most of the distance the realistic scenario loses comes back."""
    comp = _run(plan_dir, fmu_paths["cs"], scenario="realistic_compensated")
    real = realistic_runs[0].metrics
    m = comp.metrics
    assert m["friction_compensation"] and not real["friction_compensation"]
    assert abs(m["distance_error_rel"]) < abs(real["distance_error_rel"]) / 3, (m["distance_error_rel"],
                                                                               real["distance_error_rel"])
    assert max(m["max_tracking_error_deg"].values()) < max(real["max_tracking_error_deg"].values()) / 2


def test_same_seed_gives_identical_outputs(realistic_runs):
    a, b, c, base = realistic_runs
    assert (base / "a" / "cosim.csv").read_bytes() == (base / "b" / "cosim.csv").read_bytes()
    assert not np.array_equal(a.log.q_msr, c.log.q_msr)


def test_release_at_theta_e_and_with_drag(plan_dir, fmu_paths, nominal_cs):
    """Release when theta (eq. (16)) reaches theta_e: same landing within 1 %; quadratic drag shortens the throw."""
    cfg = load_config(CONFIG, scenario="nominal", integrator="fmu")
    cfg.progress, cfg.release = False, "theta"
    cfg.ball["drag"] = True
    s = CosimSession(cfg, plan_dir, fmu_paths["cs"])
    try:
        r = s.run()
    finally:
        s.close()
    m = r.metrics
    # the nominal run tracks the plan to micro-radians: theta reaches theta_e within microseconds of t_e, and the
    # release state is interpolated there (a release snapped to the tick after it is 1 ms and 2 mm off)
    assert abs(m["release_time_s"] - r.plan.release_time) < 1e-4
    planned, cosim = m["release_state_planned"], m["release_state_cosim"]
    assert all(abs(cosim[k] - planned[k]) < 2e-4 for k in ("x", "z")), (cosim, planned)
    assert all(abs(cosim[k] - planned[k]) < 2e-3 for k in ("xd", "zd")), (cosim, planned)
    # the ball left the plant at the first tick at or after that release
    assert m["payload"]["rule"] == "theta" and 0 <= m["payload"]["released_at_s"] - m["release_time_s"] < cfg.step
    assert abs(m["distance_error_rel"]) <= 0.01  # against the planned release flown with the same drag
    assert m["planned_distance_same_ball_model_m"] < m["planned_distance_m"]


def test_the_summary_says_why_the_distance_from_the_vhc_was_not_measured(nominal_cs):
    """A plan whose swing does not increase theta strictly (hand-edited) defines no VHC, and a run that never
    enters the swing's theta range has no sample to measure: the row says which, instead of disappearing."""
    m = copy.deepcopy(nominal_cs[0].metrics)
    assert dict(summary_rows(m))["max distance from the VHC"].startswith("q1 ")
    m["vhc_deviation_rad"] = {"theta_range_m": None, "samples": 0, "plan_samples": 40}
    assert dict(summary_rows(m))["max distance from the VHC"].startswith("not measured: theta does not increase")
    m["vhc_deviation_rad"] = {"theta_range_m": [0.1, 0.9], "samples": 0, "plan_samples": 400}
    assert dict(summary_rows(m))["max distance from the VHC"] == ("not measured: no co-simulated sample within the "
                                                                  "theta range of the plan's swing")
