"""The paper's planar coordinates against the KUKA LWR4+ axes (cosim/kuka_joints.py).

Reference: the standard DH table of lwr4plus-facts.md (d, a = 0, alpha), forward kinematics written here
with the held axes A1 = E1 = A4 = A6 = 0. The plant's own kinematics (eq. (15), the Modelica chain) at the
paper's angles must put the elbow (A3), the wrist (A5) and the flange where the DH chain puts them at the
KUKA angles that `kuka_from_paper` gives. The A3 sign is the point: the A3 axis is +y of the base where A2
and A5 are -y, so q2 = -q_A3 (the docs had q2 = q_A3, which sends the forearm the other way on the arm).
"""
from __future__ import annotations

import tomllib

import numpy as np
import pytest

from cosim.kuka_joints import kuka_axis_angles, kuka_from_paper, kuka_rates, paper_from_kuka
from model import load_plant
from test_cosim_support import ROOT

def dh_origins(axes7):
    """Origins of DH frames 1..7 in the base frame (standard DH, a = 0): cosim/kuka_joints.py's, whose table is
    checked here against the facts file's."""
    from cosim.kuka_joints import DH_ALPHA, DH_D, dh_origins as origins

    assert DH_D == (0.3105, 0.0, 0.4, 0.0, 0.39, 0.0, 0.078)                                    # m (facts file)
    assert DH_ALPHA == (np.pi / 2, -np.pi / 2, -np.pi / 2, np.pi / 2, np.pi / 2, -np.pi / 2, 0.0)  # rad (facts file)
    return list(origins(axes7))


@pytest.fixture(scope="module")
def plant():
    return load_plant("LWRPitch.LWR4PlusPitch")


def _tool(plant, q, l2, l3):
    p = plant.parameter_vector({"l[2]": l2, "l[3]": l3})
    x = np.zeros(len(plant.state_names))
    for i, name in enumerate(("q[1]", "q[2]", "q[3]")):
        x[plant.state_index(name)] = q[i]
    y = np.array(plant.output(x, np.zeros(3), p)).ravel()
    names = plant.output_names
    return y[names.index("x")], y[names.index("z")]


def test_plant_kinematics_match_the_lwr4plus_dh_chain_through_the_mapping(plant):
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = rng.uniform([-0.5, -2.0, -2.0], [3.6, 2.0, 2.0])
        elbow, _, wrist, _, flange = dh_origins(kuka_axis_angles(q))[2:7]
        for point, (l2, l3) in ((elbow, (0.0, 0.0)), (wrist, (0.39, 0.0)), (flange, (0.39, 0.078))):
            assert abs(point[1]) < 1e-12                       # the chain stays in the base's x-z plane
            x, z = _tool(plant, q, l2, l3)
            assert x == pytest.approx(point[0], abs=1e-12) and z == pytest.approx(point[2], abs=1e-12)


def test_a3_turns_the_other_way_and_the_limits_map_onto_the_kuka_table():
    # q2 = -q_A3: a positive A3 angle bends the forearm clockwise in the pitch plane
    assert kuka_from_paper([np.pi / 2, 0.3, 0.2]) == pytest.approx([0.0, -0.3, 0.2])
    q = np.array([1.2, -0.7, 0.4])
    assert paper_from_kuka(kuka_from_paper(q)) == pytest.approx(q)
    # the config's paper-coordinate limits are the facts table's +-120 deg on A2, A3, A5
    limits = tomllib.loads((ROOT / "planner" / "configs" / "lwr4plus.toml").read_text())["limits"]
    lo, hi = np.radians(limits["q_min_deg"]), np.radians(limits["q_max_deg"])
    ends = np.sort(np.stack([kuka_from_paper(lo), kuka_from_paper(hi)]), axis=0)
    assert np.degrees(ends) == pytest.approx(np.array([[-120.0] * 3, [120.0] * 3]))
    # velocities are the angles' rates in the KUKA senses (a finite difference of kuka_from_paper), and torques
    # take the same signs, so the power tau . qd is the same in both
    tau, qd = np.array([30.0, -12.0, 4.0]), np.array([-1.9, -2.2, -3.2])
    h = 1e-7
    v = (kuka_from_paper(q + h * qd) - kuka_from_paper(q)) / h
    assert kuka_rates(qd) == pytest.approx(v, rel=1e-6)
    assert kuka_rates(tau) @ v == pytest.approx(tau @ qd, rel=1e-6)
    assert kuka_rates(tau)[1] == -12.0 * -1


def _session_run(cfg, plan, fmu):
    """(the session, closed, and its run's result)."""
    from cosim.run import CosimSession

    s = CosimSession(cfg, plan, fmu)
    try:
        return s, s.run()
    finally:
        s.close()


def test_a_run_writes_the_clients_reference_in_the_kuka_axes(tmp_path, fmu_paths):
    """fri_reference.csv ([controller] kuka_axes), for a run that passed its checks: the FRI client's reference of
    every tick in the seven LWR4+ axes and their senses: mapped back it is the plan at the tick (the torque
    `lookahead_ticks` ahead, as the client feeds it forward) to the CSV's 10 digits, the DH chain at its angles
    puts the flange where the plant does, and the gains are the config's, axis by axis. A run that failed its
    checks writes none, and its report says so."""
    import pandas as pd

    from cosim.config import load_config
    from cosim.report import summary_rows
    from cosim.run import write_run
    from test_cosim_support import synthetic_plan_dir

    cfg = load_config(ROOT / "cosim" / "configs" / "default.toml")
    cfg.progress, cfg.extra_time = False, 0.0      # the synthetic plan has no braking: to the release only
    cfg.controller["damping_ratio"] = [0.5, 0.6, 0.7]
    s, result = _session_run(cfg, synthetic_plan_dir(), fmu_paths["cs"])
    write_run(result, tmp_path / "run")
    assert dict(summary_rows(result.metrics))["FRI reference"].startswith("fri_reference.csv: the client's")
    df = pd.read_csv(tmp_path / "run" / "fri_reference.csv")
    plan, h = result.plan, cfg.step
    assert len(df) == s.n_ticks() and np.allclose(df["t"].to_numpy(), np.arange(len(df)) * h, rtol=0, atol=1e-12)
    t = df["t"].to_numpy()
    q_plan = np.column_stack([np.interp(t, plan.t, plan.q[:, i]) for i in range(3)])
    dq_plan = np.column_stack([np.interp(t, plan.t, plan.dq[:, i]) for i in range(3)])
    tau_plan = np.column_stack([np.interp(t + cfg.controller["lookahead_ticks"] * h, plan.t, plan.tau[:, i])
                                for i in range(3)])
    q_paper = paper_from_kuka(df[["q_A2", "q_A3", "q_A5"]].to_numpy())
    np.testing.assert_allclose(q_paper, q_plan, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(df[["dq_A2", "dq_A3", "dq_A5"]].to_numpy() * [1, -1, 1], dq_plan, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(df[["tau_ff_A2", "tau_ff_A3", "tau_ff_A5"]].to_numpy() * [1, -1, 1], tau_plan,
                               rtol=1e-9, atol=1e-12)
    assert (df[["q_A1", "q_E1", "q_A4", "q_A6"]].to_numpy() == 0).all()
    assert df["hold"].tolist() == result.commanded["holding"].astype(int).tolist()
    ctrl = cfg.controller
    for j, a in enumerate(("A2", "A3", "A5")):
        assert set(df[f"stiffness_{a}"]) == {ctrl["stiffness"][j]} and set(df[f"damping_{a}"]) == {ctrl["damping_ratio"][j]}
        assert set(df[f"compliant_{a}"]) == {int(ctrl["compliant"][j])}
    plant = s.plant
    for k in (0, len(df) // 2, len(df) - 1):
        flange = dh_origins(df.loc[k, ["q_A1", "q_A2", "q_E1", "q_A3", "q_A4", "q_A5", "q_A6"]].to_numpy(float))[6]
        x, z = _tool(plant, q_plan[k], 0.39, 0.078)
        assert flange[0] == pytest.approx(x, abs=1e-8) and flange[2] == pytest.approx(z, abs=1e-8)
    # the same run failing its checks (the synthetic plan's stop after its release exceeds the limits): no file
    cfg.extra_time = "braking"
    _, failed = _session_run(cfg, synthetic_plan_dir(), fmu_paths["cs"])
    write_run(failed, tmp_path / "failed")
    assert not (tmp_path / "failed" / "fri_reference.csv").exists()
    assert "fri_reference.csv not written: the run failed its checks" in (tmp_path / "failed" / "report.md").read_text()


def test_an_arm_the_mapping_is_not_for_is_refused_before_the_run(tmp_path, fmu_paths):
    """kuka_axes on a plant whose joints are not where the LWR4+ DH chain puts A3 and A5 (here the LWR4+ model with
    a forearm of another length, through the plan's parameters): refused naming the joint, before the run (a
    two-link arm had crashed after it, exit 1)."""
    import json
    import shutil

    from cosim.config import load_config
    from cosim.run import CosimError, CosimSession
    from test_cosim_support import synthetic_plan_dir

    cfg = load_config(ROOT / "cosim" / "configs" / "default.toml")
    cfg.progress = False
    plan = tmp_path / "plan"
    shutil.copytree(synthetic_plan_dir(), plan)
    doc = json.loads((plan / "plan.json").read_text())
    doc["parameters"]["l[2]"] = 0.45
    (plan / "plan.json").write_text(json.dumps(doc))
    with pytest.raises(CosimError, match=r"\[controller\] kuka_axes maps the joints onto the LWR4\+ axes, but "
                                         r"LWRPitch\.LWR4PlusPitch is not that arm: .* its joint 3 is at .* the LWR4\+ "
                                         r"DH chain's A5 at"):
        CosimSession(cfg, plan, fmu_paths["cs"]).close()


@pytest.mark.parametrize("axes", ['["A2", "A4", "A5"]', '["A2", "A3"]', '"A2"'])
def test_kuka_axes_other_than_the_known_mapping_are_refused(tmp_path, axes):
    from cosim.config import ConfigError, load_config

    text = (ROOT / "cosim" / "configs" / "default.toml").read_text()
    cfg = tmp_path / "c.toml"
    cfg.write_text(text.replace('kuka_axes = ["A2", "A3", "A5"]', f"kuka_axes = {axes}", 1))
    with pytest.raises(ConfigError, match=r"c\.toml: \[controller\] kuka_axes must be \[\"A2\", \"A3\", \"A5\"\]"):
        load_config(cfg)


def test_another_arms_run_writes_no_kuka_reference():
    from cosim.config import load_config

    assert "kuka_axes" not in load_config(ROOT / "cosim" / "configs" / "twolink_elbow.toml").controller
