"""The shipped examples run as their READMEs say (FMPy's practice of running its examples as tests).

examples/my_arms: a package of one's own outside modelica/ (a two-link arm with an elastic shoulder that uses the
shipped building blocks), exported, planned and co-simulated through the three CLIs with the arguments that
`make cosim MODELICA_DIR=examples/my_arms/modelica MODEL=... PLAN_CONFIG=... COSIM_CONFIG=...` passes, into a
temporary folder instead of fmus/, out/ and runs/.
"""
from __future__ import annotations

import json
from pathlib import Path

PROJECT_DIR = Path(__file__).resolve().parent.parent
MY_ARMS = PROJECT_DIR / "examples" / "my_arms"
MODEL = "MyArms.TwoLinkElasticShoulder"


def test_the_own_package_example_plans_and_co_simulates(tmp_path, capsys):
    from cosim.cli import main as cosim_main
    from export.__main__ import main as export_main
    from planner.__main__ import main as planner_main

    modelica = MY_ARMS / "modelica"
    assert export_main(["--model", MODEL, "--modelica-dir", str(modelica), "--out", str(tmp_path / "fmus"),
                        "--kinds", "cs"]) == 0
    plan = tmp_path / "plan"
    assert planner_main(["--config", str(MY_ARMS / "plan.toml"), "--modelica-dir", str(modelica), "--model", MODEL,
                         "--out", str(plan), "--quiet"]) == 0, capsys.readouterr().err
    doc = json.loads((plan / "plan.json").read_text())
    assert doc["braking"]["planned"], doc["braking"]     # the README says it has one
    assert doc["distance"]["fraction_of_d_opt"] > 0.97
    run = tmp_path / "run"
    assert cosim_main(["--config", str(MY_ARMS / "cosim.toml"), "--modelica-dir", str(modelica), "--model", MODEL,
                       "--plan", str(plan), "--fmu", str(tmp_path / "fmus" / "TwoLinkElasticShoulder_cs.fmu"),
                       "--out", str(run), "--quiet"]) == 0, capsys.readouterr().err
    m = json.loads((run / "metrics.json").read_text())
    assert abs(m["distance_error_rel"]) < 1e-3, m["distance_error_rel"]
    assert all(v["count"] == 0 for v in m["limit_violations"].values()), m["limit_violations"]
    assert all(v["count"] == 0 for v in m["after_release"]["limit_violations"].values())
    assert m["plant_source"]["plan"] == m["plant_source"]["fmu"] == "record matches"
