"""Bad input and failing runs of `python -m cosim`: clear message, non-zero exit, earlier results intact.

Runs the CLI in-process (cosim.cli.main) on the synthetic plan, plus one real subprocess.
Exit codes: 2 bad input, 3 failed simulation (partial log in <out>.failed/ marked FAILED).
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import pytest

from cosim.cli import main
from test_cosim_support import ROOT, synthetic_plan_dir
from test_fmu_support import without_first_output

CONFIG = ROOT / "cosim" / "configs" / "default.toml"


@pytest.fixture(scope="session")
def synplan():
    return synthetic_plan_dir()


def _cli(capsys, plan, fmu, out, *extra, config=CONFIG):
    code = main(["--config", str(config), "--plan", str(plan), "--fmu", str(fmu), "--out", str(out), "--quiet", *extra])
    cap = capsys.readouterr()
    return code, cap.out, cap.err


@pytest.fixture
def good_run(tmp_path, synplan, fmu_paths, capsys):
    out = tmp_path / "run"
    code, stdout, _ = _cli(capsys, synplan, fmu_paths["cs"], out)
    assert code == 0, stdout
    return out


def test_the_cli_warns_of_an_unplanned_stop_that_exceeds_limits(tmp_path, synplan, fmu_paths, capsys):
    # the synthetic plan has no braking: the default extra_time simulates the client's stop after its release, and
    # what it exceeds is said on stderr besides the summary (exit 0: the pitch was co-simulated), naming the counts
    code, stdout, err = _cli(capsys, synplan, fmu_paths["cs"], tmp_path / "run")
    assert code == 0, err
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    over = {k: v["count"] for k, v in m["after_release"]["limit_violations"].items() if v["count"]}
    assert over and not m["after_release"]["braking_planned"]
    warning = [line for line in err.splitlines() if line.startswith("cosim: warning: the plan has no braking")]
    assert len(warning) == 1 and all(f"{k} at {n} samples" in warning[0] for k, n in over.items()), err
    assert "after the release" in stdout and "hold, no braking planned" in stdout
    # with extra_time 0 nothing after the release is simulated, and nothing is claimed of it
    cfg = tmp_path / "zero.toml"
    cfg.write_text(CONFIG.read_text().replace('extra_time = "braking"', "extra_time = 0.0", 1))
    code, stdout, err = _cli(capsys, synplan, fmu_paths["cs"], tmp_path / "run0", config=cfg)
    assert code == 0 and "the plan has no braking" not in err and "not simulated ([run] extra_time = 0)" in stdout


def _unchanged(out, before):
    return (out / "metrics.json").read_text() == before


def test_successful_cli_run_writes_everything(good_run):
    names = {p.name for p in good_run.iterdir()}
    assert {"cosim.csv", "metrics.json", "fig4_joints.png", "fig3_flight.png", "report.md"} <= names
    m = json.loads((good_run / "metrics.json").read_text())
    for key in ("planned_distance_m", "cosim_distance_m", "distance_error_rel", "release_time_s",
                "release_speed_error_rel", "max_tracking_error_rad", "rms_tracking_error_rad", "limit_violations",
                "realtime_factor", "scenario", "transport_stats"):
        assert key in m
    assert not list(good_run.parent.glob(".run.tmp-*"))  # no temp dir left behind


def test_out_that_is_not_a_run_folder_is_refused_before_the_run(tmp_path, synplan, fmu_paths, capsys):
    # `--out .` by mistake: the folder would have been replaced as a whole, its files deleted
    mine = tmp_path / "notes"
    mine.mkdir()
    (mine / "thesis.tex").write_text("mine")
    code, _, err = _cli(capsys, synplan, fmu_paths["cs"], mine)
    assert code == 2 and "thesis.tex" in err and "refusing to replace it" in err
    assert [p.name for p in mine.iterdir()] == ["thesis.tex"] and not (tmp_path / "notes.failed").exists()


def test_missing_fmu(tmp_path, synplan, good_run, capsys):
    before = (good_run / "metrics.json").read_text()
    code, _, err = _cli(capsys, synplan, tmp_path / "nope.fmu", good_run)
    assert code == 2 and "does not exist" in err and "nope.fmu" in err
    assert _unchanged(good_run, before)


def test_corrupt_fmu(tmp_path, synplan, good_run, capsys):
    bad = tmp_path / "corrupt.fmu"
    bad.write_bytes(b"PK\x03\x04 this is not a zip archive")
    before = (good_run / "metrics.json").read_text()
    code, _, err = _cli(capsys, synplan, bad, good_run)
    assert code == 2 and "corrupt" in err and "corrupt.fmu" in err
    assert _unchanged(good_run, before)


def test_fmu_lacking_mapped_variables_is_refused_with_the_list(tmp_path, synplan, fmu_paths, capsys):
    text = CONFIG.read_text().replace('inputs = ["tau1", "tau2", "tau3"]', 'inputs = ["tau1", "motor2", "motor3"]')
    cfg = tmp_path / "renamed.toml"
    cfg.write_text(text)
    code, _, err = _cli(capsys, synplan, fmu_paths["cs"], tmp_path / "run", config=cfg)
    assert code == 2 and "lacks variables that the config's [plant] name mapping names: [plant] inputs: motor2 (the FMU " \
        "has tau2), motor3 (the FMU has tau3). Fix the mapping" in err, err
    assert not (tmp_path / "run").exists()


def test_fmu_of_another_model_is_refused(tmp_path, synplan, build_model_fmus, capsys):
    other = build_model_fmus("LWRPitch.TwoLinkElasticElbow")["cs"]
    code, _, err = _cli(capsys, synplan, other, tmp_path / "run")
    assert code == 2 and "TwoLinkElasticElbow" in err


def _broken_plan(tmp_path, synplan, edit_json=None, edit_csv=None):
    d = tmp_path / "plan"
    shutil.copytree(synplan, d)
    if edit_json:
        data = json.loads((d / "plan.json").read_text())
        edit_json(data)
        (d / "plan.json").write_text(json.dumps(data))
    if edit_csv:
        import pandas as pd

        df = pd.read_csv(d / "trajectory.csv")
        edit_csv(df).to_csv(d / "trajectory.csv", index=False)
    return d


@pytest.mark.parametrize("case, message", [
    ("model", "LWRPitch.SomethingElse"),
    ("parameter", "wrist.Kx"),
    ("joints", "columns"),
    ("json", "not valid JSON"),
    ("truncated", "line 6, column dq2 is empty"),
])
def test_plan_not_matching_the_plant(tmp_path, synplan, fmu_paths, capsys, case, message):
    if case == "model":
        d = _broken_plan(tmp_path, synplan, edit_json=lambda p: p["plant"].update(model="LWRPitch.SomethingElse"))
    elif case == "parameter":
        d = _broken_plan(tmp_path, synplan, edit_json=lambda p: p["parameters"].update({"wrist.Kx": 1.0}))
    elif case == "joints":
        d = _broken_plan(tmp_path, synplan, edit_csv=lambda df: df.drop(columns=["tau3"]))
    elif case == "truncated":
        # a copy cut off in the middle of a line: the last row lacks its columns from dq2 on
        d = _broken_plan(tmp_path, synplan)
        lines = (d / "trajectory.csv").read_text().splitlines()
        head = lines[0].split(",")
        cut = ",".join(lines[5].split(",")[: head.index("dq2")])
        (d / "trajectory.csv").write_text("\n".join(lines[:5] + [cut]) + "\n")
    else:
        d = _broken_plan(tmp_path, synplan)
        (d / "plan.json").write_text("{ not json")
    code, _, err = _cli(capsys, d, fmu_paths["cs"], tmp_path / "run")
    assert code == 2 and message in err
    assert not (tmp_path / "run").exists()


# One edit of a copy of the plan each (a user test on copies of out/plan, 2026-12): exit 2 before the run, one
# message naming plan.json or trajectory.csv and the field, column or line; no run folder, no .failed folder.
# Each was a traceback (exit 1), an exit 3 with a .failed folder, a misleading message or no refusal at all.
def _set(path, value):
    """Edit of plan.json: set the dotted `path` ("limits.tau_max.0" indexes a list) to `value`."""
    def edit(p):
        *parents, last = path.split(".")
        cur = p
        for part in parents:
            cur = cur[int(part)] if isinstance(cur, list) else cur.setdefault(part, {})
        if isinstance(cur, list):
            cur[int(last)] = value
        else:
            cur[last] = value
    return edit


def _cell(line, column, text):
    """Edit of trajectory.csv's text: the cell of `column` on file line `line` (header = line 1) set to `text`."""
    def edit(lines):
        head = lines[0].split(",")
        row = lines[line - 1].split(",")
        row[head.index(column)] = text
        lines[line - 1] = ",".join(row)
        return lines
    return edit


def _write_plan(tmp_path, synplan, json_edits=(), csv_lines=None):
    d = tmp_path / "plan"
    shutil.copytree(synplan, d)
    data = json.loads((d / "plan.json").read_text())
    for edit in json_edits:
        edit(data)
    (d / "plan.json").write_text(json.dumps(data))      # json writes NaN for a float nan, as json.loads reads it
    if csv_lines:
        lines = (d / "trajectory.csv").read_text().splitlines()
        (d / "trajectory.csv").write_text("\n".join(csv_lines(lines)) + "\n")
    return d


NAN = float("nan")
BAD_PLANS = [
    # 1. a non-numeric cell (a pandas ValueError traceback); a non-finite one
    ("csv-text-cell", (), _cell(11, "q3", "abc"), ["trajectory.csv: line 11, column q3 is 'abc', not a number"]),
    ("csv-inf-cell", (), _cell(20, "tau2", "inf"), ["trajectory.csv: line 20, column tau2 is 'inf', not a finite number"]),
    ("csv-text-in-ddq", (), _cell(7, "ddq1", "x"), ["trajectory.csv: line 7, column ddq1 is 'x', not a number"]),
    # 2. the type of every plan.json field the reader uses (a ValueError traceback from cosim/plan.py)
    ("t_e-text", [_set("release.t_e", "abc")], None, ["plan.json: release.t_e must be a finite number, got 'abc'"]),
    ("psi-text", [_set("release.psi", "0.2")], None, ["plan.json: release.psi must be a finite number, got '0.2'"]),
    ("theta_e-bool", [_set("theta_e", True)], None, ["plan.json: theta_e must be a finite number, got True"]),
    ("x-text", [_set("release.x", "abc")], None, ["plan.json: release.x must be a finite number, got 'abc'"]),
    ("q_e-text", [_set("release.q_e.1", "abc")], None, ["plan.json: release.q_e must be a list of numbers"]),
    ("qd_e-scalar", [_set("release.qd_e", 1.0)], None, ["plan.json: release.qd_e must be a list of numbers, got 1.0"]),
    ("distance-bool", [_set("planned_distance", True)], None, ["plan.json: the planned distance must be a positive number"]),
    ("model-number", [_set("plant.model", 3)], None, ["plan.json: the plant model must be a Modelica class name"]),
    # a parameter given as text: float("700") let it through before
    ("parameter-text", [_set("parameters", {"wrist.Ks": "700"})], None,
     ['plan.json: parameters["wrist.Ks"] must be a finite number, got \'700\'']),
    ("release-not-object", [_set("release", "abc")], None, ["plan.json: release must be an object, got 'abc'"]),
    ("limits-not-object", [_set("limits", [1, 2])], None, ["plan.json: limits must be an object, got [1, 2]"]),
    # 3. a plant parameter NaN or outside its declared range (ParameterRangeError traceback, exit 1)
    ("Ks-nan", [_set("plant.parameters_used", {"wrist.Ks": NAN})], None,
     ['plan.json: plant.parameters_used["wrist.Ks"] must be a finite number, got nan']),
    ("Ks-negative", [_set("plant.parameters_used", {"wrist.Ks": -200.0})], None,
     ["plan.json: plant.parameters_used: wrist.Ks = -200 N.m/rad is outside its declared range"]),
    # 4. every limit's sign, finiteness and length (a negative tau_max was exit 3 with a .failed folder)
    ("tau_max-negative", [_set("limits.tau_max.0", -176.0)], None, ["plan.json: limits.tau_max must be > 0 for every joint"]),
    ("z_min-infinite", [_set("limits.z_min", float("inf"))], None, ["plan.json: limits.z_min must be a finite number, got inf"]),
    ("qd_max-zero", [_set("limits.qd_max.2", 0.0)], None, ["plan.json: limits.qd_max must be > 0 for every joint"]),
    ("tau_rate-nan", [_set("limits.tau_rate_max.1", NAN)], None, ["plan.json: limits.tau_rate_max must be finite numbers"]),
    ("q_min-inf", [_set("limits.q_min.0", float("-inf"))], None, ["plan.json: limits.q_min must be finite numbers"]),
    ("q_min-length", [_set("limits.q_min", [-0.6, -2.1])], None, ["plan.json: limits.q_min has 2 entries, expected 3"]),
    ("tau_max-length", [_set("limits.tau_max", [176.0])], None, ["plan.json: limits.tau_max has 1 entries, expected 3"]),
    ("q_min-above-q_max", [_set("limits.q_min.1", 2.5)], None,
     ["plan.json: limits.q_min must be below limits.q_max, entry 2 is 2.5 >= 2.1 rad"]),
    ("tau_max-text", [_set("limits.tau_max.2", "38")], None, ["plan.json: limits.tau_max must be a number or a list of numbers"]),
    ("motor_dq_max-negative", [_set("limits.motor_qd_max", -3.2)], None, ["plan.json: limits.motor_qd_max must be > 0"]),
    ("motor_q-half", [_set("limits.motor_q_min", -2.0)], None,
     ["plan.json: limits.motor_q_min and limits.motor_q_max must be given together"]),
    # 5. a format version this reader does not know (accepted without a word)
    ("format-99", [_set("format", "longest-pitch-plan/99")], None,
     ["plan.json: format 'longest-pitch-plan/99' is not supported; this reader reads 'longest-pitch-plan/1'"]),
    ("format-other", [_set("format", "some-other-plan/1")], None, ["plan.json: format 'some-other-plan/1' is not supported"]),
    ("format-number", [_set("format", 1)], None, ["plan.json: format must be a string"]),
    # 6. a trajectory whose samples the controller's ticks do not land on (accepted, reported as 1 kHz)
    ("500Hz-stated-1kHz", [_set("timing.sample_rate", 1000.0)], lambda L: [L[0]] + L[1::2],
     ["trajectory.csv is sampled every 2 ms (500 Hz), but", "plan.json timing.sample_rate states 1000 Hz"]),
    ("500Hz-unstated", (), lambda L: [L[0]] + L[1::2],
     ["trajectory.csv is sampled every 2 ms (500 Hz)", "controller ticks every 1 ms ([run] step)",
      "[output] sample_rate = 1000"]),
    ("500Hz-as-planned", [_set("timing.sample_rate", 500.0)], lambda L: [L[0]] + L[1::2],
     ["trajectory.csv is sampled every 2 ms (500 Hz) (", "plan.json timing.sample_rate = 500 Hz)",
      "whole number of the plan's sample periods"]),
    ("row-missing", (), lambda L: L[:100] + L[101:], ["trajectory.csv: line 101, t = 0.1 s is off the plan's 1000 Hz grid "
                                                      "(expected 0.099 s"]),
    ("t-not-increasing", (), lambda L: L[:50] + [L[49]] + L[50:], ["trajectory.csv: time column t must be increasing: "
                                                                  "line 51 has t = 0.048 s after t = 0.048 s"]),
    ("sample_rate-text", [_set("timing.sample_rate", "1 kHz")], None, ["plan.json: timing.sample_rate must be a finite number"]),
    # 8. the braking segment after the release (planner/braking.py): plan.json says there is one, but its file is not
    ("braking-file-missing", [_set("braking", {"planned": True, "file": "braking.csv"})], None,
     ["braking.csv does not exist or is not a file, but", "plan.json has braking.planned = true"]),
    ("braking-planned-text", [_set("braking", {"planned": "yes"})], None,
     ["plan.json: field braking.planned must be true or false, got 'yes'"]),
    ("braking-file-path", [_set("braking", {"planned": True, "file": "../braking.csv"})], None,
     ["plan.json: field braking.file must be a file name in the plan folder, got '../braking.csv'"]),
    # 9. the payload that leaves at the release (cosim/payload_release.py): of the plant, a mass
    ("payload-unknown", [_set("release.payload", {"parameter": "m_ball", "mass": 0.057})], None,
     ["plan.json: release.payload.parameter 'm_ball' is not a parameter of LWRPitch.LWR4PlusPitch"]),
    ("payload-negative", [_set("release.payload", {"parameter": "m_tip", "mass": -0.057})], None,
     ["plan.json: release.payload.mass must be >= 0 kg, got -0.057"]),
    # the payload and the ball's gravity are the planned plant's (a link mass named as the payload was set to 0 at
    # the release; a plan of g = 4.6 flew the ball there while the arm swung at 9.81)
    ("payload-another-mass", [_set("release.payload", {"parameter": "m[1]", "mass": 0.057})], None,
     ["plan.json: release.payload.mass = 0.057 kg, but the planned plant's m[1] = 4.606: the payload that leaves "
      "at the release must be that parameter"]),
    ("g-not-the-plants", [_set("plant.gravity_parameter", "g"), _set("release.g", 4.606)], None,
     ["plan.json: release.g = 4.606 m/s2, but the planned plant's g = 9.81: the ball would fly at another gravity "
      "than the arm swings in"]),
    ("payload-text", [_set("release.payload", "ball")], None,
     ["plan.json: release.payload must be null or an object {\"parameter\": name of a plant parameter"]),
    # 7. a trajectory cut short was blamed on plan.json's release time
    ("cut-short", (), lambda L: L[:301],
     ["trajectory.csv ends at t = 0.299 s (300 samples), before the release time release.t = 0.6 s of", "plan.json"]),
]


@pytest.mark.parametrize("json_edits, csv_lines, messages", [c[1:] for c in BAD_PLANS], ids=[c[0] for c in BAD_PLANS])
def test_bad_plan_is_refused_before_the_run_naming_file_and_field(tmp_path, synplan, fmu_paths, capsys, json_edits,
                                                                  csv_lines, messages):
    d = _write_plan(tmp_path, synplan, json_edits, csv_lines)
    code, out, err = _cli(capsys, d, fmu_paths["cs"], tmp_path / "run")
    assert code == 2, err
    for message in messages:
        assert message in err, err
    assert err.count("cosim: error:") == 1 and "Traceback" not in err and err.count("\n") == 1, err
    assert not (tmp_path / "run").exists() and not (tmp_path / "run.failed").exists()


def test_a_plan_without_a_payload_needs_a_ball_mass_only_for_the_drag(tmp_path, synplan, fmu_paths, capsys):
    """[ball] mass = "plan" (the default) takes the mass of the payload the plan releases. A plan of an arm without
    one was refused even with the drag off, where no mass is used; with the drag on it is refused, naming why."""
    d = _write_plan(tmp_path, synplan, [_set("release.payload", None)])
    code, _, err = _cli(capsys, d, fmu_paths["cs"], tmp_path / "run")
    assert code == 0, err
    assert json.loads((tmp_path / "run" / "metrics.json").read_text())["payload"] is None
    text = CONFIG.read_text()
    assert "\ndrag = false" in text
    dragged = tmp_path / "drag.toml"
    dragged.write_text(text.replace("\ndrag = false", "\ndrag = true", 1))
    code, _, err = _cli(capsys, d, fmu_paths["cs"], tmp_path / "run2", config=dragged)
    assert code == 2 and '[ball] mass = "plan" takes the ball\'s mass from the plan, but' in err and \
        "release.payload names none: give the mass in kg for the drag" in err, err
    assert not (tmp_path / "run2").exists()


def test_an_fmu_whose_description_names_a_value_reference_its_binary_lacks(tmp_path, synplan, fmu_paths, capsys):
    """An output's valueReference edited to one the binary does not have: "fmi2GetReal failed at t = 0.0", which
    named no variable; now the output and its reference."""
    import re

    def unknown_reference(md):
        element = re.search(r'<ScalarVariable[^>]*\bname="x"[^>]*>', md).group(0)
        return md.replace(element, re.sub(r'valueReference="\d+"', 'valueReference="999"', element), 1)

    bad = _rewritten_fmu(fmu_paths["cs"], tmp_path / "vr999.fmu", edit_description=unknown_reference)
    code, _, err = _cli(capsys, synplan, bad, tmp_path / "run")
    assert code == 2 and "fmi2GetReal of the outputs failed at t = 0 s: x (value reference 999) cannot be read" in err, err
    assert not (tmp_path / "run").exists()


def test_a_braking_file_of_another_plan_is_refused(tmp_path, synplan, fmu_paths, capsys):
    """braking.csv must continue trajectory.csv's grid from the sample after its last one: rows of another plan
    (here trajectory.csv's own last rows) would be played after the release."""
    d = _write_plan(tmp_path, synplan, [_set("braking", {"planned": True, "file": "braking.csv"})])
    lines = (d / "trajectory.csv").read_text().splitlines()
    (d / "braking.csv").write_text("\n".join([lines[0]] + lines[-5:]) + "\n")
    code, _, err = _cli(capsys, d, fmu_paths["cs"], tmp_path / "run")
    assert code == 2 and f"{d / 'braking.csv'}: t must continue trajectory.csv's grid" in err, err
    assert not (tmp_path / "run").exists() and not (tmp_path / "run.failed").exists()


def test_a_braking_file_cut_short_is_refused(tmp_path, synplan, fmu_paths, capsys):
    """braking.csv must run to plan.json braking.t_end: a file cut at a line end continues the grid, and the hold
    would then start with the arm still moving (the default plan's braking.csv cut to 99 of its 360 samples was
    co-simulated with 46 torque and 28 torque-rate samples over). Whole, it is read, to its t_end."""
    from cosim.plan import load_plan

    lines = (synplan / "trajectory.csv").read_text().splitlines()
    header, last = lines[0].split(","), lines[-1].split(",")
    t_last = float(last[0])
    dt = t_last - float(lines[-2].split(",")[0])
    ts = [t_last + i * dt for i in range(1, 51)]     # 50 samples after the release, at its state (no physics read)
    rows = [",".join([f"{t:.9g}"] + last[1:]) for t in ts]
    # to within one sample, as the release of trajectory.csv (another tool may stop at the sample before the end)
    for t_end, ok in ((ts[-1], True), (ts[-1] + 0.9 * dt, True), (ts[-1] + 30 * dt, False), ("soon", False)):
        d = _write_plan(tmp_path / str(ok) / str(t_end), synplan,
                        [_set("braking", {"planned": True, "file": "braking.csv", "t_end": t_end})])
        (d / "braking.csv").write_text("\n".join([",".join(header)] + rows) + "\n")
        if ok:
            assert load_plan(d).braking_end == pytest.approx(ts[-1], abs=1e-9)
            continue
        code, _, err = _cli(capsys, d, fmu_paths["cs"], tmp_path / "run")
        expected = (f"{d / 'braking.csv'} ends at t = {ts[-1]:.9g} s (50 samples), before the braking's end "
                    f"braking.t_end = {t_end:.9g} s of" if t_end != "soon" else
                    "plan.json: braking.t_end must be a finite number, got 'soon'")
        assert code == 2 and expected in err and err.count("\n") == 1, err
        assert not (tmp_path / "run").exists() and not (tmp_path / "run.failed").exists()


def test_plan_files_that_are_folders_are_named(tmp_path, synplan, fmu_paths, capsys):
    # 8. a plan.json that is a folder was reported as "does not exist"
    for name in ("plan.json", "trajectory.csv"):
        d = tmp_path / name / "plan"
        shutil.copytree(synplan, d)
        (d / name).unlink()
        (d / name).mkdir()
        code, _, err = _cli(capsys, d, fmu_paths["cs"], tmp_path / "run")
        assert code == 2 and f"{d / name} is a folder, not a file" in err and "does not exist" not in err, err
    code, _, err = _cli(capsys, tmp_path / "nowhere", fmu_paths["cs"], tmp_path / "run")
    assert code == 2 and "plan folder" in err and "nowhere does not exist" in err, err
    assert not (tmp_path / "run").exists() and not (tmp_path / "run.failed").exists()


def test_plan_in_the_planners_format_is_read(tmp_path, synplan):
    # what planner/outputs.py writes: its format, its field names and its stated sample rate are accepted
    from cosim.plan import SUPPORTED_FORMATS, load_plan
    from model import load_plant

    d = _write_plan(tmp_path, synplan, [_set("format", "longest-pitch-plan/1"), _set("timing.sample_rate", 1000.0),
                                        _set("release.t_e", 0.6), _set("plant.parameters_used", {"wrist.Ks": 700.0}),
                                        _set("limits.motor_q_min", -2.09), _set("limits.motor_q_max", 2.09),
                                        _set("limits.motor_qd_max", 3.2)])
    plan = load_plan(d, load_plant("LWRPitch.LWR4PlusPitch"))
    assert "longest-pitch-plan/1" in SUPPORTED_FORMATS
    assert plan.release_time == 0.6 and plan.parameters == {"wrist.Ks": 700.0}
    assert plan.limits.motor_q_min.tolist() == [-2.09] and plan.limits.motor_dq_max.tolist() == [3.2]


def test_parameter_range_error_is_bad_input(tmp_path, synplan, fmu_paths, capsys, monkeypatch):
    # a value outside a Modelica range found by any block before the run (the plant's parameter_vector raises
    # ParameterRangeError) is exit 2 with its message, not a traceback (it was exit 1)
    import cosim.run
    from model import ParameterRangeError

    def refuse(*args, **kwargs):
        raise ParameterRangeError("plant LWRPitch.LWR4PlusPitch: wrist.Ks = -200 N.m/rad is outside its declared range")

    monkeypatch.setattr(cosim.run, "load_plan", refuse)
    code, _, err = _cli(capsys, synplan, fmu_paths["cs"], tmp_path / "run")
    assert code == 2 and "cosim: error: plant LWRPitch.LWR4PlusPitch: wrist.Ks = -200" in err, err
    assert not (tmp_path / "run").exists() and not (tmp_path / "run.failed").exists()


def test_malformed_config(tmp_path, synplan, fmu_paths, capsys):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(CONFIG.read_text().replace("stiffness = [2000.0, 2000.0, 0.0]", "stiffness = [2000.0, 2000.0]"))
    code, _, err = _cli(capsys, synplan, fmu_paths["cs"], tmp_path / "run", config=cfg)
    assert code == 2 and "stiffness" in err and "bad.toml" in err
    code, _, err = _cli(capsys, synplan, fmu_paths["cs"], tmp_path / "run", "--scenario", "windy")
    assert code == 2 and "windy" in err
    # a misspelt field would take its default in silence: refused, with the closest field named
    cfg.write_text(CONFIG.read_text().replace("\ndelay_ticks =", "\ndelay_tick ="))
    code, _, err = _cli(capsys, synplan, fmu_paths["cs"], tmp_path / "run", config=cfg)
    assert code == 2 and "bad.toml [controller]: unknown field(s) 'delay_tick' (did you mean 'delay_ticks'?)" in err, err
    assert not (tmp_path / "run").exists()


def test_can_log_inside_the_run_folder_is_refused_before_the_run(tmp_path, synplan, fmu_paths, capsys):
    # the log is written during the run and the folder only after it, as a whole: a log inside it made the whole
    # run end in exit 2, leaving a folder that held only can.blf and that every later run refused
    for out, log in ((tmp_path / "run", tmp_path / "run" / "can.blf"), (tmp_path / "run", tmp_path / "run.failed" / "c.asc")):
        code, _, err = _cli(capsys, synplan, fmu_paths["cs"], out, "--transport", "virtual", "--can-log", str(log))
        assert code == 2 and "--can-log" in err and "inside the run folder" in err, err
        assert not out.exists() and not log.exists() and not log.parent.exists()
    code, _, err = _cli(capsys, synplan, fmu_paths["cs"], tmp_path / "run", "--transport", "virtual",
                        "--can-log", str(tmp_path / "logs.blf"))
    assert code == 0 and (tmp_path / "logs.blf").exists() and (tmp_path / "run" / "metrics.json").exists(), err
    # the same for a log in the config's [bus] table; a [bus] table runs on its bus even with --transport none,
    # and metrics.json says so (it said "none")
    cfg = tmp_path / "bus.toml"
    for log, out in ((tmp_path / "busrun" / "can.blf", tmp_path / "busrun"), (tmp_path / "bus.blf", tmp_path / "busrun")):
        cfg.write_text(CONFIG.read_text().replace("[scenarios.nominal]", f'[bus]\nkind = "virtual"\nlog = "{log}"\n\n'
                                                  "[scenarios.nominal]", 1))
        code, _, err = _cli(capsys, synplan, fmu_paths["cs"], out, config=cfg)
        if log.parent == out:
            assert code == 2 and "[bus] log" in err and not out.exists(), err
        else:
            assert code == 0 and log.exists(), err
            assert json.loads((out / "metrics.json").read_text())["transport"] == "virtual"
    # --transport none given: direct calls over the [bus] table, as its help says (it ran on the bus)
    code, _, err = _cli(capsys, synplan, fmu_paths["cs"], tmp_path / "direct", "--transport", "none",
                        config=_bus_config(tmp_path))
    assert code == 0 and json.loads((tmp_path / "direct" / "metrics.json").read_text())["transport"] == "none", err


# one field of the config set wrong: the message names the file, the section and the field; exit 2, no run folder.
# These are the refusals that no test reached (coverage of the suite, 2026-12-17).
BAD_COSIM_FIELDS = [
    ('integrator = "rk4"', 'integrator = "euler"', r"[run] integrator 'euler' unknown; choose fmu, rk4, rk4-python or cvode"),
    ('interface = "auto"', 'interface = "ME"', "[run] interface 'ME' unknown; choose auto"),
    ('release = "time"', 'release = "never"', "[run] release must be \"time\" or \"theta\", got 'never'"),
    ('loop = "auto"', 'loop = "fast"', "[run] loop must be \"auto\""),
    ("release_payload = true ", "release_payload = 1 ", "[run] release_payload must be true or false, got 1"),
    ("compliant_hold = true ", 'compliant_hold = "yes" ', "[controller] compliant_hold must be true or false, got 'yes'"),
    # a string was taken as true (any non-empty string is)
    ("feedforward = true ", 'feedforward = "false" ', "[controller] feedforward must be true or false, got 'false'"),
    # the ball's mass mapped to an FMU variable that cannot be set during the run
    ("parameter_names = {}", 'parameter_names = { "m_tip" = "q1" }',
     "the ball's mass m_tip (plan.json release.payload), FMU variable 'q1' ([plant] parameter_names), cannot be set "
     "to 0 at the release: FMU"),
    ("substeps = 3", "substeps = 0", "[run] substeps = 0 must be >= 1 and <= 1000"),
    ("step = 0.001", 'step = "1 ms"', "[run] step must be a finite number, got '1 ms'"),
    # TOML's nan and inf: a nan passes every range comparison (an encoder_noise = nan was run as no noise)
    ('extra_time = "braking"', "extra_time = nan", "[run] extra_time must be a finite number, got nan"),
    ('extra_time = "braking"', 'extra_time = "brake"', '[run] extra_time must be a number of seconds in [0, 10] or '
                                                       '"braking"'),
    ("[scenarios.nominal]\n", "[scenarios.nominal]\nencoder_noise = nan\n",
     "[scenarios.nominal] encoder_noise must be a finite number, got nan"),
    ("[scenarios.nominal]\n", '[scenarios.nominal]\nmismatch = { "m[1]" = inf }\n',
     "[scenarios.nominal] mismatch: m[1] = inf must be finite"),
    ('mass = "plan"', "mass = 0.0", "[ball] mass = 0.0 must be > 0.0"),
    ('mass = "plan"', 'mass = "ball"', "[ball] mass must be \"plan\" (the mass of the payload the plan releases) or a "
                                       "number of kg > 0, got 'ball'"),
    ("delay_ticks = 1 ", "delay_ticks = 1.5 ", "[controller] delay_ticks must be an integer, got 1.5"),
    ("stiffness = [2000.0, 2000.0, 0.0]", "stiffness = [2000.0, 2000.0, 10.0]",
     "[controller] joint 3 is compliant, so its stiffness must be 0"),
    ("compliant = [false, false, true]", "compliant = [0, 0, 1]", "[controller] compliant must be a list of true/false"),
    ('q = ["q1", "q2", "q3"]', 'q = ["q1", "q2"]', "[plant] q must have 3 entries, has 2"),
    ('inputs = ["tau1", "tau2", "tau3"]', "inputs = [1, 2, 3]", "[plant] inputs must be a list of variable names"),
    ('model = "LWRPitch.LWR4PlusPitch"', "model = 3", "[plant] model must be the Modelica class name of the plant"),
    ("parameter_names = {}", 'parameter_names = { "m[1]" = 1 }', "[plant] parameter_names must be a table of name = \"FMU variable\""),
    ("fmu_parameters = {}", 'fmu_parameters = { "rk4.h" = "fast" }', "[plant] fmu_parameters must be a table of name = number"),
    ("[scenarios.nominal]\n", '[scenarios.nominal]\nbus_faults = "some"\n', "[scenarios.nominal] bus_faults must be a table"),
    # checked when the config is read, naming the field, whatever the transport (under a CAN one it was refused
    # after the FMU had loaded, as "transport.faults: ...", without the file)
    ("[scenarios.nominal]\n", "[scenarios.nominal]\nbus_faults = { drop_rate = 2.0 }\n",
     "[scenarios.nominal] bus_faults: bus fault 'drop_rate' = 2.0: must be a probability in [0, 1]"),
    ('[scenarios.nominal]\ndescription = "plant equal to the planner\'s model, direct transport, exact sensors"\n',
     "[scenarios.nominal]\n", "[scenarios.nominal] has no description"),
    ("[run]\n", "bus = 3\n[run]\n", "[bus] must be a table"),
    # a bad field in a scenario that is not run (the test runs nominal) surfaced only when that one was run
    ("command_loss_rate = 0.01 ", "command_loss_rate = 1.5 ", "[scenarios.realistic] command_loss_rate = 1.5 must be"),
    # a list was a TypeError (unhashable type) in the lookup of the scenario
    ('scenario = "nominal"', 'scenario = ["nominal"]', "[run] scenario must be the name of a [scenarios.<name>] "
                                                     "table, got ['nominal']; defined: nominal, realistic"),
    ("[ball]\n", "[ballx]\n", "unknown section(s) 'ballx' (did you mean 'ball'?)"),
    # absurd sensor and ball values were run as if real (1254 torque-limit violations; scipy overflow warnings)
    ("[scenarios.nominal]\n", "[scenarios.nominal]\nencoder_noise = 1e300\n",
     "[scenarios.nominal] encoder_noise = 1e+300 must be >= 0.0 and <= 0.1"),
    ("air_density = 1.2 ", "air_density = 1e300 ", "[ball] air_density = 1e+300 must be >= 0.0 and <= 1000.0"),
]


@pytest.mark.parametrize("old,new,message", BAD_COSIM_FIELDS, ids=[m[:40] for _, _, m in BAD_COSIM_FIELDS])
def test_bad_cosim_config_field_is_named(tmp_path, synplan, fmu_paths, capsys, old, new, message):
    text = CONFIG.read_text()
    assert old in text, old
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text.replace(old, new, 1))
    code, _, err = _cli(capsys, synplan, fmu_paths["cs"], tmp_path / "run", config=cfg)
    assert code == 2 and message in err and "bad.toml" in err, err
    assert not (tmp_path / "run").exists()


def test_paths_of_the_wrong_kind_are_named(tmp_path, synplan, fmu_paths, capsys):
    # a folder where a file belongs and the other way round: a message, not a traceback
    binary = tmp_path / "bin.toml"
    binary.write_bytes(b"\x00\x96\xff not text")
    for config, message in ((tmp_path, "cannot be read: Is a directory"), (binary, "is not UTF-8 text")):
        code, _, err = _cli(capsys, synplan, fmu_paths["cs"], tmp_path / "run", config=config)
        assert code == 2 and message in err, err
    code, _, err = _cli(capsys, synplan, tmp_path, tmp_path / "run")
    assert code == 2 and "is a folder, not an .fmu file" in err
    code, _, err = _cli(capsys, synplan / "plan.json", fmu_paths["cs"], tmp_path / "run")
    assert code == 2 and f"is a file: give the planner's output folder (the one that holds plan.json and " \
        f"trajectory.csv, e.g. {synplan})" in err, err
    # a planner config given as the plan: its folder holds no plan, and is not suggested
    code, _, err = _cli(capsys, binary, fmu_paths["cs"], tmp_path / "run")
    assert code == 2 and "is a file" in err and f"e.g. {tmp_path})" not in err and "e.g. out/plan" in err, err
    assert not (tmp_path / "run").exists()


def test_scenario_giving_a_parameter_outside_its_declared_range_is_refused(tmp_path, synplan, fmu_paths, capsys):
    cfg = tmp_path / "negative.toml"
    cfg.write_text(CONFIG.read_text().replace('mismatch = { "m[1]" = 1.03', 'mismatch = { "m[1]" = -1.03'))
    code, _, err = _cli(capsys, synplan, fmu_paths["cs"], tmp_path / "run", "--scenario", "realistic", config=cfg)
    assert code == 2 and "[scenarios.realistic]" in err and "m[1] = -" in err and "outside its declared range" in err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("old,new,message", [
    ('"wrist.fc" = 4.248', '"wrist.fcx" = 4.248', "plant LWRPitch.LWR4PlusPitch has no parameter 'wrist.fcx'"),
    ('friction_compensation = { "b1" = 13.77', 'friction_compensation = { "b1" = -13.77', "b1 = -13.77 N.m.s/rad is outside its declared range"),
    # link 3's mass acts on the compliant link's row too, which no input drives
    ('friction_compensation = { "b1" = 13.77', 'friction_compensation = { "m[3]" = 2.0, "b1" = 13.77',
     "which no input of LWRPitch.LWR4PlusPitch drives, cannot be compensated"),
])
def test_friction_compensation_that_cannot_be_applied_is_refused(tmp_path, synplan, fmu_paths, capsys, old, new, message):
    cfg = tmp_path / "compensation.toml"
    text = CONFIG.read_text()
    assert text.count(old) == 1
    cfg.write_text(text.replace(old, new))
    code, _, err = _cli(capsys, synplan, fmu_paths["cs"], tmp_path / "run", "--scenario", "realistic_compensated",
                        config=cfg)
    assert code == 2 and "[scenarios.realistic_compensated] friction_compensation" in err and message in err, err
    assert not (tmp_path / "run").exists()


def test_value_outside_the_fmus_declared_range_is_refused_before_the_run(tmp_path, synplan, fmu_paths, capsys):
    # an FMU of another tool may declare narrower ranges than our Modelica source: the master reads its XML
    import re
    import zipfile

    ks = json.loads((synplan / "plan.json").read_text())["parameters"]["wrist.Ks"]
    narrow = tmp_path / "narrow_cs.fmu"
    with zipfile.ZipFile(fmu_paths["cs"]) as src, zipfile.ZipFile(narrow, "w") as dst:
        for item in src.infolist():
            data = src.read(item)
            if item.filename == "modelDescription.xml":
                text = data.decode()
                text, n = re.subn(r'(name="wrist\.Ks"[^>]*>\s*<Real [^>]*?)min="0\.0"', rf'\1min="0.0" max="{ks / 2!r}"', text)
                assert n == 1
                data = text.encode()
            dst.writestr(item, data)
    code, _, err = _cli(capsys, synplan, narrow, tmp_path / "run")
    assert code == 2 and "wrist.Ks = " in err and "outside the ranges its modelDescription declares" in err, err
    assert not (tmp_path / "run").exists()


def test_cosim_fields_left_out_take_the_default_config_values(tmp_path):
    """[run], [controller] timing and [ball] fields left out read as in cosim/configs/default.toml (one place for
    the numbers: config.py had 2 RK4 substeps instead of 3 and a ball of 1 kg, and the metrics then failed with a
    KeyError on a ball field left out)."""
    import re
    import tomllib

    from cosim.config import load_config

    text = CONFIG.read_text()
    full = load_config(CONFIG)
    sections = re.split(r"(?m)^(?=\[)", text)
    keep = [sec for sec in sections if not sec.startswith(("[run]", "[ball]"))]
    cfg = tmp_path / "short.toml"
    cfg.write_text("[run]\n[ball]\n" + "".join(keep).replace("\ndelay_ticks = 1 ", "\n# delay_ticks left out "))
    assert "delay_ticks" not in tomllib.loads(cfg.read_text())["controller"]
    short = load_config(cfg)
    for key in ("step", "substeps", "integrator", "release", "loop", "transport", "cvode_rtol", "extra_time"):
        assert getattr(short, key) == getattr(full, key), key
    assert short.ball == full.ball and short.controller == full.controller and short.scenario == full.scenario


def test_a_bus_log_path_that_cannot_be_written_is_refused_before_the_run(tmp_path, synplan, fmu_paths, capsys):
    """--can-log a folder, or a path under a file: the run went ahead and the clean-up (which removed the new log)
    raised IsADirectoryError / NotADirectoryError over the real error, a traceback and exit 1."""
    folder = tmp_path / "logs.blf"
    folder.mkdir()
    (tmp_path / "afile").write_text("x")
    for log, said in ((folder, "is a folder: give a file name"), (tmp_path / "afile" / "x.blf", "afile is a file, not a folder"),
                      (tmp_path / "x.txt", "the suffix must be one of")):
        code, _, err = _cli(capsys, synplan, fmu_paths["cs"], tmp_path / "run", "--transport", "virtual", "--can-log",
                            str(log))
        assert code == 2 and said in err and "Traceback" not in err and err.count("\n") == 1, err
        assert not (tmp_path / "run").exists()
    assert folder.is_dir()


def test_a_lookahead_off_the_command_delay_is_derived_or_warned_of(tmp_path, synplan, fmu_paths, capsys):
    """[controller] lookahead_ticks centres the fed-forward torque on the tick it acts in: delay_ticks + 0.5. A
    config copied from the default and given delay_ticks = 2 had kept 1.5 in silence; left out it is derived, and
    a value given that is not delay + 0.5 is warned of by the CLI."""
    from cosim.config import controller_notes, load_config

    assert load_config(CONFIG).controller["lookahead_ticks"] == 1.5 and controller_notes(load_config(CONFIG)) == []
    text = CONFIG.read_text()
    assert "\ndelay_ticks = 1 " in text
    derived = tmp_path / "delay2.toml"
    derived.write_text(text.replace("\ndelay_ticks = 1 ", "\ndelay_ticks = 2 ", 1))
    cfg = load_config(derived)
    assert cfg.controller["lookahead_ticks"] == 2.5 and controller_notes(cfg) == []
    kept = tmp_path / "delay2_kept.toml"
    kept.write_text(derived.read_text().replace("\ncompliant_hold = ", "\nlookahead_ticks = 1.5\ncompliant_hold = ", 1))
    notes = controller_notes(load_config(kept))
    assert notes == [f"{kept} [controller] lookahead_ticks = 1.5 is not delay_ticks + 0.5 = 2.5: the planned torques "
                     "are fed forward off the centre of the tick they act in (leave lookahead_ticks out to have it so)"]
    code, _, err = _cli(capsys, synplan, fmu_paths["cs"], tmp_path / "run", config=kept)
    assert code == 0 and f"cosim: warning: {notes[0]}" in err, err


def test_diverging_simulation_keeps_partial_log_and_earlier_results(tmp_path, synplan, fmu_paths, good_run, capsys):
    # a spring 10^6 times stiffer: the FMU's RK4 (h = 0.25 ms) is far outside its stability region
    cfg = tmp_path / "stiff.toml"
    cfg.write_text(CONFIG.read_text() + '\n[scenarios.stiff]\ndescription = "unstable"\nmismatch = { "wrist.Ks" = 1e6 }\n')
    before = (good_run / "metrics.json").read_text()
    code, _, err = _cli(capsys, synplan, fmu_paths["cs"], good_run, "--scenario", "stiff", config=cfg)
    assert code == 3 and "diverged" in err
    failed = good_run.parent / f"{good_run.name}.failed"
    assert (failed / "FAILED").is_file() and (failed / "cosim_partial.csv").is_file()
    assert _unchanged(good_run, before) and "earlier results in" in err
    # a later run that succeeds supersedes the failed attempt: its .failed folder went on standing beside it
    code, _, err = _cli(capsys, synplan, fmu_paths["cs"], good_run)
    assert code == 0 and not failed.exists(), err
    # a first run that fails says that nothing was written (it said "earlier results ... are untouched")
    code, _, err = _cli(capsys, synplan, fmu_paths["cs"], tmp_path / "new", "--scenario", "stiff", config=cfg)
    assert code == 3 and "nothing was written to" in err and not (tmp_path / "new").exists(), err


def test_python_dash_m_cosim_exit_code(tmp_path, synplan, fmu_paths):
    proc = subprocess.run([sys.executable, "-m", "cosim", "--config", str(CONFIG), "--plan", str(synplan),
                           "--fmu", str(tmp_path / "missing.fmu"), "--out", str(tmp_path / "r")],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2 and "missing.fmu" in proc.stderr
    proc = subprocess.run([sys.executable, "-m", "cosim", "--config", str(CONFIG), "--plan", str(synplan),
                           "--fmu", str(fmu_paths["cs"]), "--out", str(tmp_path / "r")],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "co-simulated distance" in proc.stdout and (tmp_path / "r" / "metrics.json").is_file()


def test_sections_whose_every_field_has_a_default_may_be_left_out(tmp_path):
    # [run] and [ball]: each field left out takes the default config's value, so the whole section may be too
    # (it was refused as "section [run] is missing")
    import re

    from cosim.config import load_config

    text = CONFIG.read_text()
    for section in ("run", "ball"):
        text = re.sub(rf"^\[{section}\]\n(?:(?!\[).*\n)*", "", text, count=1, flags=re.M)
    assert "[run]" not in text and "[ball]" not in text and "[plant]" in text
    short = tmp_path / "short.toml"
    short.write_text(text)
    full, left_out = load_config(CONFIG), load_config(short)
    for name in ("step", "integrator", "substeps", "extra_time", "release", "loop", "ball"):
        assert getattr(left_out, name) == getattr(full, name), name
    # the sections without defaults are still required
    short.write_text(re.sub(r"^\[controller\]\n(?:(?!\[).*\n)*", "", text, count=1, flags=re.M))
    with pytest.raises(Exception, match=r"section \[controller\] is missing"):
        load_config(short)
    # all of them at once
    short.write_text("[run]\nstep = 0.001\n")
    with pytest.raises(Exception, match=r"sections \[plant\], \[controller\], \[scenarios\] are missing: the "
                                        r"sections \[plant\], \[controller\] and \[scenarios\] describe the robot, "
                                        r"its FMU and the scenarios, so no default fills them"):
        load_config(short)


def test_an_integrator_that_does_not_apply_to_the_fmu_is_refused(tmp_path, synplan, fmu_paths, capsys):
    # they were ignored in silence: a CS FMU integrates itself, an ME FMU has no integrator of its own
    code, _, err = _cli(capsys, synplan, fmu_paths["cs"], tmp_path / "run", "--integrator", "cvode")
    assert code == 2 and "--integrator cvode" in err and "is run as a Co-Simulation FMU" in err, err
    # the FMI 2.0 FMU has a Model Exchange too: the message says how to run that
    assert "it has a Model Exchange interface too: --interface me runs that with --integrator cvode" in err, err
    code, _, err = _cli(capsys, synplan, fmu_paths["me"], tmp_path / "run", "--integrator", "fmu")
    assert code == 2 and "--integrator fmu" in err and "choose rk4, rk4-python or cvode" in err, err
    # the config's integrator (for ME FMUs) still gives way to a CS FMU's own
    code, _, err = _cli(capsys, synplan, fmu_paths["cs"], tmp_path / "run")
    assert code == 0, err
    assert json.loads((tmp_path / "run" / "metrics.json").read_text())["fmu_kind"] == "FMI 2.0 Co-Simulation"


def test_the_interface_of_an_fmu_with_both_is_chosen_by_name(tmp_path, synplan, fmu_paths, capsys):
    """--interface / [run] interface: me runs the FMI 2.0 FMU's Model Exchange with the master's integrator; an
    interface the FMU lacks, or an unknown one, is refused before any run, naming what the FMU has."""
    code, _, err = _cli(capsys, synplan, fmu_paths["cs"], tmp_path / "run", "--interface", "me", "--integrator", "cvode")
    assert code == 0, err
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert (m["fmu_kind"], m["integrator"]) == ("FMI 2.0 Model Exchange", "cvode"), m
    code, _, err = _cli(capsys, synplan, fmu_paths["me"], tmp_path / "run2", "--interface", "cs")
    assert code == 2 and (f"FMU {fmu_paths['me']} is FMI 3.0 (Model Exchange), asked for as Co-Simulation (interface "
                          "'cs'); the master runs FMI 2.0 Co-Simulation") in err, err
    # the API's rule is the CLI's: "auto" runs an FMU with both interfaces as Co-Simulation, which no master
    # integrator drives (it had run the Model Exchange when an integrator was given)
    from cosim.fmu_plant import FmuError, open_plant

    with pytest.raises(FmuError, match=r"is FMI 2.0 \(Model Exchange and Co-Simulation\), asked for with integrator "
                                       r"'rk4'; .* it has a Model Exchange interface too: interface 'me' runs that"):
        open_plant(fmu_paths["cs"], ["tau1", "tau2", "tau3"], ["q1"], 1e-3, integrator="rk4")
    # and a script's session with integrator "fmu" on a Model Exchange FMU (it ran the master's RK4 in silence)
    from cosim.config import load_config
    from cosim.run import CosimSession

    with pytest.raises(FmuError, match=r"is FMI 3.0 \(Model Exchange\), asked for with its own integration \(integrator "
                                       r"'fmu'\)"):
        CosimSession(load_config(CONFIG, integrator="fmu"), synplan, fmu_paths["me"])
    code, _, err = _cli(capsys, synplan, fmu_paths["cs"], tmp_path / "run2", "--interface", "both")
    assert code == 2 and "--interface 'both' unknown; choose auto" in err, err
    code, _, err = _cli(capsys, synplan, fmu_paths["cs"], tmp_path / "run2", "--interface", "me", "--integrator", "fmu")
    assert code == 2 and "--integrator fmu is a Co-Simulation FMU's own integration, but the interface asked for is " \
                         "Model Exchange" in err, err
    assert not (tmp_path / "run2").exists()


def test_an_empty_scenario_name_is_not_the_default_scenario(tmp_path, synplan, fmu_paths, capsys):
    code, _, err = _cli(capsys, synplan, fmu_paths["cs"], tmp_path / "run", "--scenario", "")
    assert code == 2 and "scenario '' is not defined" in err and not (tmp_path / "run").exists(), err
    code, _, err = _cli(capsys, synplan, fmu_paths["cs"], tmp_path / "run", "--scenario", "realistc")
    assert code == 2 and "scenario 'realistc' is not defined (did you mean realistic?); defined: nominal" in err, err
    # nor an empty transport the direct calls (it ran them, reported as "none"), and a command-line value is
    # named as the command line's, not the config's
    code, _, err = _cli(capsys, synplan, fmu_paths["cs"], tmp_path / "run", "--transport", "")
    assert code == 2 and err.startswith("cosim: error: --transport must name a transport") and "got ''" in err, err
    code, _, err = _cli(capsys, synplan, fmu_paths["cs"], tmp_path / "run", "--integrator", "bogus")
    assert code == 2 and "--integrator 'bogus' unknown" in err and "[run]" not in err, err
    assert not (tmp_path / "run").exists()


def test_ctrl_c_ends_the_cli_with_one_line_and_130(tmp_path, synplan, fmu_paths, capsys, monkeypatch):
    # it printed a full traceback of wherever the run was; here the interrupt comes within the run
    import cosim.cli
    import cosim.run

    def interrupted(self):
        raise KeyboardInterrupt

    monkeypatch.setattr(cosim.run.CosimSession, "run", interrupted)
    code, _, err = _cli(capsys, synplan, fmu_paths["cs"], tmp_path / "run")
    assert code == 130 and err.strip() == f"cosim: interrupted; nothing was written to {tmp_path / 'run'}", err
    (tmp_path / "run").mkdir()
    code, _, err = _cli(capsys, synplan, fmu_paths["cs"], tmp_path / "run")
    assert code == 130 and "holds its earlier results" in err and len(err.strip().splitlines()) == 1, err
    # a kill (SIGTERM: atomicdir.sigterm_as_interrupt's SystemExit 143) had ended the run in silence

    def killed(self):
        raise SystemExit(143)

    monkeypatch.setattr(cosim.run.CosimSession, "run", killed)
    code, _, err = _cli(capsys, synplan, fmu_paths["cs"], tmp_path / "run")
    assert code == 143 and err.strip().startswith(f"cosim: terminated; {tmp_path / 'run'} holds its earlier"), err


# --- FMUs that cannot be loaded: a message, exit 2, and no unzipped copy left behind --------------------------------
def _rewritten_fmu(src, dst, binary_length=None, drop_binaries=False, other_guid=False, edit_description=None):
    """A copy of FMU `src` at `dst`: its binary cut to `binary_length` bytes or dropped, another guid, or its
    modelDescription.xml text passed through `edit_description`."""
    import re
    import zipfile

    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for item in zin.infolist():
            data = zin.read(item)
            if item.filename.startswith("binaries/"):
                if drop_binaries:
                    continue
                if binary_length is not None and item.filename.endswith(".so"):
                    data = data[:binary_length]
            if other_guid and item.filename == "modelDescription.xml":
                data = re.sub(rb'\b(guid|instantiationToken)="[^"]*"', rb'\1="{00000000-0000-0000-0000-000000000000}"',
                              data, count=1)
            if edit_description is not None and item.filename == "modelDescription.xml":
                data = edit_description(data.decode()).encode()
            zout.writestr(item, data)
    return dst


@pytest.mark.parametrize("kind", ["cs", "me"])
def test_truncated_fmu_binary_is_refused_before_it_is_loaded(tmp_path, synplan, fmu_paths, kind):
    # in a subprocess: without the check, dlopen of the cut file kills the process with SIGBUS (exit 135)
    bad = _rewritten_fmu(fmu_paths[kind], tmp_path / "halfso.fmu", binary_length=26036)
    binary = "binaries/linux64/LWR4PlusPitch_cs.so" if kind == "cs" else "binaries/x86_64-linux/LWR4PlusPitch_me.so"
    proc = subprocess.run([sys.executable, "-m", "cosim", "--config", str(CONFIG), "--plan", str(synplan),
                           "--fmu", str(bad), "--out", str(tmp_path / "r"), "--quiet",
                           *(("--integrator", "rk4") if kind == "me" else ())],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    assert f"cosim: error: FMU {bad}: its binary {binary} is truncated (the file has 26036 bytes" in proc.stderr
    assert "Traceback" not in proc.stderr and not (tmp_path / "r").exists()


@pytest.mark.parametrize("kind, edit, message", [
    # one variable removed by hand: the <ModelStructure> indices after it point one too far (fmpy: a bare
    # "IndexError: list index out of range"); named by the export's own reader (export.verify.structure_problems)
    ("cs", without_first_output, r"is corrupt or not an FMU: its modelDescription.xml has 2 problems: <ModelStructure> "
                                  r"Outputs \(modelDescription.xml line \d+\): ModelVariables index {last} is not a "
                                  r"declared variable \({declared} declared\); <ModelStructure> InitialUnknowns"),
    # another FMI version (fmpy: "int() argument must be ... not 'NoneType'", an FMI 1.0 attribute missing)
    ("cs", lambda md: md.replace('fmiVersion="2.0"', 'fmiVersion="1.0"'),
     r"not a valid FMU: its modelDescription.xml declares fmiVersion '1.0', not an FMI 2.0 or 3.0 model description"),
    ("me", lambda md: md.replace('fmiVersion="3.0"', 'fmiVersion="4.0"'), r"declares fmiVersion '4.0'"),
    ("cs", lambda md: md[: len(md) // 2], r"not a valid FMU: modelDescription.xml is not well-formed XML"),
    # the schema's problems, one line (fmpy lists one per line), the first three of them shown
    ("cs", lambda md: md.replace('unit="rad"', 'unit="deg"'),
     r'its modelDescription.xml has 8 problems: The unit "deg" of variable "q\[1\]" \(line \d+\) is not defined; '
     r'The unit "deg" of variable "q\[2\]" .*; and 5 more$'),
], ids=["variable_removed", "fmi_1", "fmi_4_me", "not_xml", "schema"])
def test_an_fmu_whose_model_description_is_broken_is_refused_saying_how(tmp_path, fmu_paths, kind, edit, message):
    """An FMU whose modelDescription.xml fmpy cannot read, refused in one line that says what is wrong with it
    (cosim.fmu_plant.description_error), not with fmpy's bare exception."""
    import zipfile

    from cosim.fmu_plant import FmuError, open_plant

    with zipfile.ZipFile(fmu_paths[kind]) as z:     # the FMU's variables: the last index, and one fewer declared
        last = z.read("modelDescription.xml").decode().count("<ScalarVariable ")
    bad = _rewritten_fmu(fmu_paths[kind], tmp_path / f"edited_{kind}.fmu", edit_description=edit)
    with pytest.raises(FmuError, match=message.replace("{last}", str(last)).replace("{declared}", str(last - 1))) as err:
        open_plant(bad, input_names=["tau1", "tau2", "tau3"], output_names=["q1", "q2", "q3"], h=1e-3)
    assert str(err.value).startswith(f"FMU {bad}") and "\n" not in str(err.value)


def test_failed_fmu_load_leaves_no_unzipped_copy(tmp_path, fmu_paths, monkeypatch):
    import tempfile

    import cosim.fmu_plant as fmu_plant

    scratch = tmp_path / "tmp"
    scratch.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(scratch))
    names = dict(input_names=["tau1", "tau2", "tau3"], output_names=["q1", "q2", "q3"], h=1e-3)
    cases = [
        # the FMU's own log line in the error's paragraph, not only above fmpy's generic message
        (_rewritten_fmu(fmu_paths["cs"], tmp_path / "guid.fmu", other_guid=True),
         r"cannot load/instantiate: .*\(the FMU logged: \[ERROR\] LWRPitch\.LWR4PlusPitch: GUID does not match this "
         r"binary\)"),
        (_rewritten_fmu(fmu_paths["me"], tmp_path / "token.fmu", other_guid=True),
         r"cannot load/instantiate: .*\(the FMU logged: \[ERROR\] .*instantiationToken does not match"),
        (_rewritten_fmu(fmu_paths["cs"], tmp_path / "nobin.fmu", drop_binaries=True), "has no binary"),
        (_rewritten_fmu(fmu_paths["cs"], tmp_path / "empty.fmu", binary_length=0), "file too short"),
        (_rewritten_fmu(fmu_paths["me"], tmp_path / "half.fmu", binary_length=3000), "is truncated"),
    ]
    cwd = os.getcwd()
    for path, message in cases:
        with pytest.raises(fmu_plant.FmuError, match=message):
            fmu_plant.open_plant(path, **names)
        assert list(scratch.iterdir()) == [], path
        assert os.getcwd() == cwd  # fmpy leaves a failed load in binaries/<platform>, which is removed
    # any exception after the unzip, here in the ME plant's set-up after instantiation
    def broken(self):
        raise RuntimeError("simulated failure after instantiation")

    with monkeypatch.context() as m:
        m.setattr(fmu_plant.ModelExchangePlant, "_bind", broken)
        with pytest.raises(RuntimeError, match="simulated failure"):
            fmu_plant.open_plant(fmu_paths["me"], **names)
    assert list(scratch.iterdir()) == []
    plant = fmu_plant.open_plant(fmu_paths["cs"], **names)
    assert len(list(scratch.iterdir())) == 1
    plant.close()
    plant.close()  # twice is harmless
    assert list(scratch.iterdir()) == []


def test_non_finite_value_is_refused_before_the_run(tmp_path, synplan, fmu_paths, capsys):
    # an unbounded parameter set to inf passed the range checks; the FMU refused it only in the run (exit 3)
    cfg = tmp_path / "inf.toml"
    cfg.write_text(CONFIG.read_text() + '\n[scenarios.inf]\ndescription = "x"\nparameters = { "z0" = inf }\n')
    code, _, err = _cli(capsys, synplan, fmu_paths["cs"], tmp_path / "run", "--scenario", "inf", config=cfg)
    assert code == 2 and "[scenarios.inf] parameters: z0 = inf must be finite" in err, err
    assert not (tmp_path / "run").exists()
    # a value that only the FMU's boundary sees non-finite (a mismatch factor's product overflows): named by the
    # check of the values against the FMU's declared ranges, before the run
    cfg.write_text(CONFIG.read_text() + '\n[scenarios.inf]\ndescription = "x"\nmismatch = { "wrist.Ks" = 1e308 }\n')
    code, _, err = _cli(capsys, synplan, fmu_paths["cs"], tmp_path / "run", "--scenario", "inf", config=cfg)
    assert code == 2 and "is not a finite number" in err, err
    assert not (tmp_path / "run").exists()


def test_a_plan_sampled_at_the_controllers_tick_or_finer_is_read(tmp_path, synplan, fmu_paths, capsys):
    # a 500 Hz plan under a 2 ms tick, and a 1 kHz plan under it (every other sample), are what the client plays;
    # the reader had insisted on 1 kHz whatever [run] step was. Both are read at their own rate and co-simulate
    # to their planned distance (measured -0.004 % and -0.002 %) within every limit
    import numpy as np
    import pandas as pd

    from cosim.config import load_config
    from cosim.run import CosimSession

    slow = tmp_path / "slow"
    shutil.copytree(synplan, slow)
    df = pd.read_csv(slow / "trajectory.csv")
    df.iloc[::2].to_csv(slow / "trajectory.csv", index=False)
    cfg = load_config(CONFIG, integrator="fmu")
    cfg.step, cfg.progress = 0.002, False
    for plan_dir, period in ((slow, 0.002), (synplan, 0.001)):
        session = CosimSession(cfg, plan_dir, fmu_paths["cs"])
        try:
            assert np.allclose(np.diff(session.plan.t), period, rtol=0, atol=1e-9)
            m = session.run().metrics
        finally:
            session.close()
        assert abs(m["distance_error_rel"]) < 1e-3, m["distance_error_rel"]
        assert not any(v["count"] for v in m["limit_violations"].values()), m["limit_violations"]
    cfg.step = 0.0015           # 1.5 plan samples per tick: interpolated, refused
    with pytest.raises(Exception, match="whole number of the plan's sample periods"):
        CosimSession(cfg, synplan, fmu_paths["cs"])


def _bus_config(tmp_path):
    """The default config with a [bus] table of the virtual bus (no log)."""
    cfg = tmp_path / "bus_nolog.toml"
    cfg.write_text(CONFIG.read_text().replace("[scenarios.nominal]", '[bus]\nkind = "virtual"\n\n[scenarios.nominal]', 1))
    return cfg


def test_a_replay_log_that_is_no_log_is_bad_input(tmp_path, synplan, fmu_paths, capsys):
    # exit 3, "the co-simulation failed", and a .failed folder "with its partial log" that had none (user test)
    pytest.importorskip("can")
    garbage = tmp_path / "garbage.blf"
    garbage.write_bytes(b"not a BLF file at all")
    for log in (garbage, tmp_path / "missing.blf"):
        code, _, err = _cli(capsys, synplan, fmu_paths["cs"], tmp_path / "run", "--transport", f"replay:{log}")
        assert code == 2 and "cannot be set up" in err and str(log) in err, err
        assert not (tmp_path / "run").exists() and not (tmp_path / "run.failed").exists()


def test_every_missing_variable_of_the_mapping_is_named_at_once_and_a_backwards_mapping_is_told(
        tmp_path, synplan, fmu_paths, capsys):
    """An FMU of another tool with an output and a parameter named otherwise: both named in one message, each under
    its [plant] field with the FMU's closest name (the parameter surfaced only in a second run, after the first
    fix, when the run set it); a parameter_names written the other way round, FMU name = model name, is said so."""
    renamed = _rewritten_fmu(fmu_paths["cs"], tmp_path / "renamed.fmu", edit_description=lambda md: md.replace(
        'name="q1"', 'name="theta1"').replace('name="wrist.Ks"', 'name="Ks_wrist"'))
    code, _, err = _cli(capsys, synplan, renamed, tmp_path / "run")
    assert code == 2, err
    assert (f"cosim: error: FMU {renamed} (LWRPitch.LWR4PlusPitch, FMI 2.0 Co-Simulation) lacks variables that the "
            "config's [plant] name mapping names: [plant] q: q1 (the FMU's outputs that the mapping does not name: "
            "theta1); [plant] parameter_names (the parameters this run sets): wrist.Ks (the FMU has Ks_wrist). Fix the "
            "mapping in the [plant] section of the config, or, for a quantity of the model that is not exported (an FMU "
            "has the model's states, inputs, outputs and parameters: a spring torque is none of them), declare it an "
            "output of the Modelica model and export again\n") == err, err
    assert not (tmp_path / "run").exists()
    # a state named otherwise: the message says that the [plant] start values are the FMU's names
    phi = _rewritten_fmu(fmu_paths["cs"], tmp_path / "phi.fmu", edit_description=lambda md: md.replace(
        'name="wrist.delta"', 'name="wristMotor.phi"').replace('name="der(wrist.delta)"', 'name="der(wristMotor.phi)"'))
    code, _, err = _cli(capsys, synplan, phi, tmp_path / "run")
    assert code == 2 and ("[plant] start (its values: the FMU's variables of the model's states): wrist.delta (the FMU's "
                          "states that the mapping does not name: wristMotor.phi)") in err, err
    backwards = tmp_path / "backwards.toml"
    backwards.write_text(CONFIG.read_text().replace("parameter_names = {}", 'parameter_names = { "Ks_wrist" = "wrist.Ks" }'))
    code, _, err = _cli(capsys, synplan, renamed, tmp_path / "run", config=backwards)
    assert code == 2 and ("[plant] parameter_names maps Ks_wrist, which are not parameters of LWRPitch.LWR4PlusPitch: "
                          'its keys are the model\'s names and its values the FMU\'s (parameter_names = { "model name" = '
                          '"FMU name" })') in err, err
    # a typo in a name the run would not set had passed, and turned the FMU's checks off for that parameter
    typo = tmp_path / "typo.toml"
    typo.write_text(CONFIG.read_text().replace("parameter_names = {}", 'parameter_names = { "m[1]" = "mass_1_typo" }'))
    code, _, err = _cli(capsys, synplan, fmu_paths["cs"], tmp_path / "run", config=typo)
    assert code == 2 and ("[plant] parameter_names: mass_1_typo (the FMU's parameters that the mapping does not name: "
                          "m[1], rk4.h)") in err, err
    fixed = tmp_path / "fixed.toml"
    fixed.write_text(CONFIG.read_text().replace("parameter_names = {}", 'parameter_names = { "wrist.Ks" = "Ks_wrist" }')
                     .replace('q = ["q1", "q2", "q3"]', 'q = ["theta1", "q2", "q3"]'))
    code, out, err = _cli(capsys, synplan, renamed, tmp_path / "run", config=fixed)
    assert code == 0, err
