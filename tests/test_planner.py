"""Planner checks (issue 3): limits at every 1 kHz sample re-evaluated on the plant, distance vs d_opt,
charging segments, spring mode, a second chain, clear failures, determinism.

The plans use small grids and degrees so that the module stays fast; one session-scoped plan per config.
"""
from __future__ import annotations

import copy
import json
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from model import load_plant
from planner import PlanError, plan
from planner.dynamics import build_dynamics, column_names

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ROOT / "planner" / "configs" / "lwr4plus.toml"
RTOL = 1e-6   # relative tolerance of a limit check at 1 kHz: round-off only (the planner's verify loop tightens limits)


def small(cfg: dict, **vhc) -> dict:
    c = copy.deepcopy(cfg)
    c["vhc"].update({"degree": 5, "grid": 24, "starts": 2, **vhc})
    c["release"]["multistart"] = 6
    c["charging"].update({"grid": 40})
    return c


@pytest.fixture(scope="session")
def base_cfg():
    with open(DEFAULT, "rb") as f:
        return tomllib.load(f)


@pytest.fixture(scope="session")
def lwr_plan(base_cfg, tmp_path_factory):
    out = tmp_path_factory.mktemp("plan") / "lwr"
    return plan(small(base_cfg), out_dir=out), out


def check_limits(res, rtol=RTOL):
    """Re-evaluate the plant at every sample: torques by inverse dynamics from plant.residual, limits."""
    cfg = res.config
    plant = load_plant(res.plant_name)
    dyn = build_dynamics(plant, cfg.stiffness_parameter)
    names = column_names(dyn)
    fr = res.trajectory
    p = plant.parameter_vector(res.parameters)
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
    assert np.max(np.abs(fr[mname])) <= max(abs(lim.motor_q_min), abs(lim.motor_q_max)) * (1 + rtol)
    assert np.max(np.abs(fr["d" + mname])) <= lim.motor_qd_max * (1 + rtol), "motor velocity"
    for k, n in enumerate(plant.input_names):
        assert np.max(np.abs(fr[n])) <= lim.tau_max[k] * (1 + rtol), f"torque {n}"
        rate = np.diff(fr[n].to_numpy()) / np.diff(fr["t"].to_numpy())
        assert np.max(np.abs(rate)) <= lim.tau_rate_max[k] * (1 + rtol), f"torque rate {n}: {np.max(np.abs(rate))}"
    # the tool point and every moving joint stay above z_min along the whole plan (not only at release)
    heights = np.array(dyn.heights.map(Q.shape[1])(Q, p))
    assert heights.min() >= lim.z_min - 1e-9, f"height {heights.min():.4f} m below z_min {lim.z_min} m"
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
    # the sampled release matches plan.json
    assert abs(res.trajectory["t"].iloc[-1] - pj["release"]["t_e"]) <= 1.0 / res.config.sample_rate + 1e-9


def test_determinism(base_cfg, lwr_plan):
    res2 = plan(small(base_cfg))
    res1 = lwr_plan[0]
    assert res2.distance == pytest.approx(res1.distance, rel=1e-9)
    assert res2.ks == pytest.approx(res1.ks, rel=1e-9)
    np.testing.assert_allclose(res2.trajectory["q1"].to_numpy(), res1.trajectory["q1"].to_numpy(), rtol=1e-9, atol=1e-12)


def test_charging_segment_when_no_swing_from_rest_suffices(base_cfg):
    c = small(base_cfg)
    c["release"].update({"compliant_mode": "spring", "k": 2.5, "k_min": 2.5})
    res = plan(c)
    seg = res.plan["segments"]
    assert seg[1]["start"] == "charging" and seg[0]["kind"] == "charging", seg
    assert seg[1]["thetad0"] > 0
    check_limits(res)


def test_spring_mode_reports_ks_and_gain(base_cfg):
    c = small(base_cfg)
    c["release"].update({"compliant_mode": "spring", "k": 1.5, "k_min": 1.0})
    res = plan(c)
    sv = res.plan["spring_vs_rigid"]
    assert c["stiffness"]["ks_min"] * (1 - 1e-6) <= sv["Ks_opt"] <= c["stiffness"]["ks_max"] * (1 + 1e-6)
    assert sv["gain_m"] == pytest.approx(res.distance - sv["rigid_d_opt"])
    check_limits(res)


def test_second_chain_two_link_elastic_elbow(base_cfg):
    c = small(base_cfg)
    c["plant"].update({"model": "LWRPitch.TwoLinkElasticElbow", "stiffness_parameter": "elbow.Ks"})
    c["limits"].update({"q_min_deg": [-90.0, -150.0], "q_max_deg": [270.0, 150.0], "qd_max_deg_s": [300.0, 500.0],
                        "motor_q_min_deg": -150.0, "motor_q_max_deg": 150.0, "motor_qd_max_deg_s": 500.0,
                        "tau_max": [40.0, 15.0], "tau_rate_max": [800.0, 400.0]})
    c["stiffness"].update({"ks_min": 20.0, "ks_max": 500.0, "ks_init": 150.0})
    res = plan(c)
    assert list(res.trajectory.columns[:12]) == ["t", "q1", "q2", "dq1", "dq2", "ddq1", "ddq2", "delta2", "ddelta2", "tau1", "tau2", "dddelta2"][:12]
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


def test_infeasible_limits_and_bad_config(base_cfg, tmp_path):
    c = small(base_cfg)
    c["limits"]["tau_max"] = [176.0, 100.0, -1.0]
    with pytest.raises(PlanError, match="tau_max"):
        plan(c)
    c = small(base_cfg)
    c["limits"]["tau_max"] = [1.0, 1.0, 0.05]      # cannot even hold the arm against gravity
    with pytest.raises(PlanError, match="Binding constraints"):
        plan(c)
    with pytest.raises(PlanError, match="stiffness_parameter"):
        c = small(base_cfg); c["plant"]["stiffness_parameter"] = "wrist.nothing"; plan(c)


def test_failed_run_keeps_earlier_results(base_cfg, lwr_plan, tmp_path):
    res, out = lwr_plan
    before = (out / "plan.json").read_text()
    c = small(base_cfg)
    c["limits"]["tau_max"] = [1.0, 1.0, 0.05]
    with pytest.raises(PlanError):
        plan(c, out_dir=out)
    assert (out / "plan.json").read_text() == before
