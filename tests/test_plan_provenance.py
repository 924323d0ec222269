"""A plan is co-simulated only against the plant it was made for (model/provenance.py).

plan.json records every parameter's value and the plant's equations at fixed probe states (`plant.record`); the
co-simulation refuses a plan made before the Modelica source changed, and an FMU whose parameters' start values
are not the source's declarations (exported from another version of the model). Before, both ran: a plan for a
rotor inertia Jr1 of 2 kg m^2 co-simulated against 2.6 reported tracking errors and limit violations as the plan's.
"""
from __future__ import annotations

import copy
import json
import re
import shutil

import pytest

from cosim.cli import main
from model import load_plant
from model.provenance import plant_record, record_differences
from test_cosim_errors import _rewritten_fmu
from test_cosim_support import ROOT, planner_plan_dir, synthetic_plan_dir

CONFIG = ROOT / "cosim" / "configs" / "default.toml"
MODEL = "LWRPitch.LWR4PlusPitch"
JR1 = 'Jr1(unit="kg.m2", min=0) = 2.0'


@pytest.fixture(scope="module")
def plan_dir():
    return planner_plan_dir()


def _edited_source(root, file, old, new):
    """A copy of the project's modelica/ in `root` with `old` replaced by `new` in LWRPitch/`file`."""
    shutil.copytree(ROOT / "modelica", root)
    path = root / "LWRPitch" / file
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, 1))
    return root


def _cli(capsys, plan, fmu, out, *extra):
    code = main(["--config", str(CONFIG), "--plan", str(plan), "--fmu", str(fmu), "--out", str(out), "--quiet", *extra])
    cap = capsys.readouterr()
    return code, cap.out + cap.err


def test_the_plan_records_the_plant_it_was_made_for(plan_dir):
    """Every parameter's planned value (the declared defaults with the planned Ks) and the probe of the equations;
    the plant it was made from agrees with it."""
    doc = json.loads((plan_dir / "plan.json").read_text())
    plant = load_plant(MODEL, ROOT / "modelica")
    record, used = doc["plant"]["record"], doc["plant"]["parameters_used"]
    assert list(record["parameters"]) == plant.parameter_names
    assert record["parameters"]["wrist.Ks"] == doc["Ks"] == used["wrist.Ks"]
    assert record["parameters"]["Jr1"] == 2.0
    assert len(record["probe"]["x"]) == 3 and len(record["probe"]["xdot"][0]) == len(plant.state_names)
    assert record_differences(plant, record, used) == []


@pytest.mark.parametrize("file, old, new, message", [
    ("LWR4PlusPitch.mo", JR1, JR1.replace("2.0", "2.6"), r"Jr1 = 2.6 kg.m2 in the model, 2 kg.m2 in the plan\."),
    # an equation rewritten, no parameter changed: the spring torque 1 % stiffer than Ks
    ("ElasticJoint.mo", "tau_s = Ks*(delta - q_link);", "tau_s = 1.01*Ks*(delta - q_link);",
     r"its equations differ: der\(\S+\) at probe point \d is \S+ in the model, \S+ in the plan \(\d+ of 24 probe "
     r"values of the state derivatives differ\); tau_s3 at probe point \d"),
], ids=["parameter", "equation"])
def test_a_plan_made_before_the_model_changed_is_refused(tmp_path, plan_dir, fmu_paths, capsys, file, old, new,
                                                        message):
    src = _edited_source(tmp_path / "modelica", file, old, new)
    code, said = _cli(capsys, plan_dir, fmu_paths["cs"], tmp_path / "run", "--modelica-dir", str(src))
    assert code == 2, said
    assert re.search(r"cosim: error: \S+plan.json: the plan was made for another plant than model "
                     rf"{MODEL} as {re.escape(str(src / 'LWRPitch'))} declares it now: " + message, said), said
    # the commands that plan it again from that source, into the plan's folder, with its config
    source = json.loads((plan_dir / "plan.json").read_text())["config"]["source"]
    config = "CONFIG" if source.startswith("<") else source
    assert (f"Plan again for this model: python -m planner --config {config} --modelica-dir {src} --out {plan_dir} "
            f"(or make cosim MODELICA_DIR={src} PLAN_CONFIG={config} PLAN_DIR={plan_dir}, which exports the FMUs from "
            "that source too)") in said, said
    assert "Traceback" not in said and not (tmp_path / "run").exists()
    # a run of its own config is told to plan again with it (make cosim had co-simulated the default config then,
    # of another model, and said to edit that)
    own = tmp_path / "my_cosim.toml"
    own.write_text(CONFIG.read_text())
    code, said = _cli(capsys, plan_dir, fmu_paths["cs"], tmp_path / "run", "--modelica-dir", str(src), "--config",
                      str(own))
    assert code == 2 and f"PLAN_DIR={plan_dir} COSIM_CONFIG={own}, which exports" in said, said


def test_an_edit_that_changes_no_equation_keeps_the_plan(tmp_path, plan_dir):
    """A description, a comment: the same plant; the record does not depend on how the source is written."""
    src = _edited_source(tmp_path / "modelica", "LWR4PlusPitch.mo", '"A2 rotor inertia reflected to the link side";',
                         '"A2 rotor inertia (edited)";  // a comment')
    doc = json.loads((plan_dir / "plan.json").read_text())
    plant = load_plant(MODEL, src)
    assert record_differences(plant, doc["plant"]["record"], doc["plant"]["parameters_used"]) == []


def test_the_record_is_compared_by_name_and_a_malformed_one_is_named():
    plant = load_plant(MODEL, ROOT / "modelica")
    p = plant.parameter_vector({"wrist.Ks": 321.0})
    record = plant_record(plant, p)
    assert record_differences(plant, record, {"wrist.Ks": 321.0}) == []
    # Ks set from the plan, so the declared 700 is not compared; every other parameter is
    assert record_differences(plant, record, {}) == ["wrist.Ks = 700 N.m/rad in the model, 321 N.m/rad in the plan"]
    # the states, inputs and outputs in another order: the same plant
    shuffled = copy.deepcopy(record)
    pr = shuffled["probe"]
    for names, tables in (("states", ("x", "xdot")), ("outputs", ("y",))):
        pr[names] = pr[names][::-1]
        for t in tables:
            pr[t] = [row[::-1] for row in pr[t]]
    assert record_differences(plant, shuffled, {"wrist.Ks": 321.0}) == []
    # a parameter the plan did not know: another model
    fewer = copy.deepcopy(record)
    del fewer["parameters"]["m_tip"]
    assert record_differences(plant, fewer, {}) == ["the model's parameters m_tip are not the plan's"]
    renamed = copy.deepcopy(record)
    renamed["probe"]["states"][0] = "q_old"
    assert record_differences(plant, renamed, {"wrist.Ks": 321.0}) == [
        f"the plan's states q_old are not the model's; the model's states {plant.state_names[0]} are not the plan's"]
    broken = copy.deepcopy(record)
    broken["probe"]["xdot"][1] = broken["probe"]["xdot"][1][:-1]
    with pytest.raises(ValueError, match=r"probe.xdot must be 3 x \d+ finite numbers"):
        record_differences(plant, broken, {})
    with pytest.raises(ValueError, match=r'parameters\["g"\] must be a finite number, got \'9.81\''):
        record_differences(plant, {**record, "parameters": {**record["parameters"], "g": "9.81"}}, {})


def test_a_malformed_record_is_refused_naming_the_field(tmp_path, plan_dir, fmu_paths, capsys):
    bad = tmp_path / "plan"
    shutil.copytree(plan_dir, bad)
    doc = json.loads((bad / "plan.json").read_text())
    doc["plant"]["record"]["probe"]["x"] = "none"
    (bad / "plan.json").write_text(json.dumps(doc))
    code, said = _cli(capsys, bad, fmu_paths["cs"], tmp_path / "run")
    assert code == 2 and f"cosim: error: {bad / 'plan.json'}: plant.record probe.x must be" in said, said
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("kind", ["cs", "me"])
def test_an_fmu_whose_start_values_are_not_the_sources_is_refused(tmp_path, fmu_paths, capsys, kind):
    """The FMU's declared start of Jr1 is not the source's, its record is (as in an FMU of another tool, which has
    no record, exported from other numbers): the parameters the session does not set would run another robot."""
    stale = _rewritten_fmu(fmu_paths[kind], tmp_path / f"stale_{kind}.fmu",
                           edit_description=lambda md: re.sub(r'(name="Jr1"[^>]*>\s*<Real[^>]*start=")2.0"|'
                                                              r'(name="Jr1"[^>]*start=")2.0"',
                                                              lambda m: (m.group(1) or m.group(2)) + '2.6"', md))
    code, said = _cli(capsys, synthetic_plan_dir(), stale, tmp_path / "run",
                      *(("--integrator", "rk4") if kind == "me" else ()))
    assert code == 2, said
    assert (f"cosim: error: FMU {stale}: its parameters' start values are not the declarations of model {MODEL} in "
            f"{ROOT / 'modelica' / 'LWRPitch'}: Jr1 = 2 kg.m2 in the model, 2.6 kg.m2 in the FMU. The FMU was "
            "exported from another version of the model: export it again") in said, said
    assert not (tmp_path / "run").exists()


def test_the_fmus_carry_the_record_of_the_plant_they_were_exported_from(fmu_paths):
    """Both FMUs' modelDescription.xml hold the record at the declared parameter values (export/plant_record.py),
    and it is the plant's."""
    import zipfile

    from lxml import etree

    from export.plant_record import read_record

    plant = load_plant(MODEL, ROOT / "modelica")
    for kind in ("cs", "me"):
        with zipfile.ZipFile(fmu_paths[kind]) as z:
            record = read_record(etree.fromstring(z.read("modelDescription.xml")))
        assert record["parameters"]["wrist.Ks"] == 700.0 and record["parameters"]["Jr1"] == 2.0, kind
        assert record_differences(plant, record, {}, of="the FMU") == [], kind


def test_an_fmu_exported_from_other_equations_is_refused(tmp_path, fmu_paths, capsys):
    """The same parameters, another equation (the spring 1 % stiffer than Ks): only the record tells."""
    from export.build import build_fmus

    src = _edited_source(tmp_path / "modelica", "ElasticJoint.mo", "tau_s = Ks*(delta - q_link);",
                         "tau_s = 1.01*Ks*(delta - q_link);")
    stale = build_fmus(MODEL, tmp_path / "fmus", src, kinds=("cs",))["cs"]
    code, said = _cli(capsys, synthetic_plan_dir(), stale, tmp_path / "run")
    assert code == 2, said
    assert re.search(rf"cosim: error: FMU {re.escape(str(stale))} was exported from another plant than model {MODEL} "
                     rf"as {re.escape(str(ROOT / 'modelica' / 'LWRPitch'))} declares it now: its equations differ: "
                     r"der\(\S+\) at probe point \d is \S+ in the model, \S+ in the FMU .*; export it again from this "
                     rf"source: python -m export --model {MODEL} --modelica-dir {re.escape(str(ROOT / 'modelica'))} --out "
                     rf"{re.escape(str(stale.parent))}, which writes {re.escape(str(stale.parent / 'LWR4PlusPitch_me.fmu'))} "
                     rf"and {re.escape(str(stale.parent / 'LWR4PlusPitch_cs.fmu'))} \(give one as --fmu; make fmu does the "
                     r"same into fmus/\), or give --modelica-dir the source it was exported from", said), said
    assert not (tmp_path / "run").exists()
    broken = _rewritten_fmu(fmu_paths["cs"], tmp_path / "broken.fmu",
                            edit_description=lambda md: md.replace('<PlantRecord>{"parameters"', "<PlantRecord>{{", 1))
    code, said = _cli(capsys, synthetic_plan_dir(), broken, tmp_path / "run")
    assert code == 2 and re.search(r"cosim: error: FMU \S+broken.fmu: its plant record cannot be read: <PlantRecord> "
                                   r"\(modelDescription.xml line \d+\) is not JSON", said), said


def test_a_run_says_what_it_checked(tmp_path, plan_dir, fmu_paths, capsys):
    """metrics.json `plant_source` and the report's row: the source read, and how the plan and the FMU were found
    to be made from it; a plan and an FMU without a record say so."""
    code, said = _cli(capsys, plan_dir, fmu_paths["cs"], tmp_path / "run")
    assert code == 0, said
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    source = str(ROOT / "modelica" / "LWRPitch")
    assert m["plant_source"] == {"modelica": source, "plan": "record matches", "fmu": "record matches",
                                 "plan_files": "trajectory.csv and braking.csv, as the planner wrote them"}
    report = (tmp_path / "run" / "report.md").read_text()
    assert f"| plant source | {source} (plan: record matches; FMU: record matches) |" in report
    assert "| plan files | trajectory.csv and braking.csv, as the planner wrote them |" in report
    bare = _rewritten_fmu(fmu_paths["cs"], tmp_path / "bare.fmu", edit_description=lambda md: re.sub(
        r"\s*<VendorAnnotations>.*?</VendorAnnotations>", "", md, flags=re.S))
    code, said = _cli(capsys, synthetic_plan_dir(), bare, tmp_path / "run2")
    assert code == 0, said
    # the parameters the run does not set itself (the synthetic plan sets its Ks, the nominal scenario none)
    from cosim.plan import load_plan

    n_unset = len(load_plant(MODEL, ROOT / "modelica").parameter_names) - len(load_plan(synthetic_plan_dir()).parameters)
    # a Co-Simulation FMU is probed from an initialisation at each probe point
    assert json.loads((tmp_path / "run2" / "metrics.json").read_text())["plant_source"] == {
        "modelica": source, "plan": "no record, not checked",
        "fmu": f"no record, the start values of {n_unset} parameters match (not of those the run sets: wrist.Ks), "
               "and its equations (read after an "
               "initialisation at each point) match the model's at 3 probe points (the state derivatives, 13 of the 13 "
               "outputs by the model's names, and the 13 mapped joint, motor, ball holder and spring torque "
               "variables)",
        "plan_files": "no digests, not checked"}
    assert "FMI 2.0 Co-Simulation" in (tmp_path / "run2" / "report.md").read_text()
    # one that declares no state derivatives cannot be probed (FMI 2.0 makes <Derivatives> optional for CS alone)
    cs_only = _rewritten_fmu(bare, tmp_path / "cs_only.fmu", edit_description=lambda md: re.sub(
        r"\s*<Derivatives>.*?</Derivatives>", "", re.sub(r"\s*<ModelExchange .*?</ModelExchange>", "", md, flags=re.S),
        flags=re.S))
    code, said = _cli(capsys, synthetic_plan_dir(), cs_only, tmp_path / "run3")
    assert code == 0, said
    assert json.loads((tmp_path / "run3" / "metrics.json").read_text())["plant_source"]["fmu"] == (
        f"no record, the start values of {n_unset} parameters match (not of those the run sets: wrist.Ks), equations "
        "not probed (its modelDescription.xml "
        "declares no state derivatives, <ModelStructure> <Derivatives>)")


def test_a_probe_point_outside_the_equations_domain_is_left_out(monkeypatch):
    """A plant of one's own may have a sqrt or a log: a probe point where its equations are not finite is not
    recorded (a record holds finite numbers), and a record without probe points compares the parameters only."""
    import numpy as np

    import model.provenance as provenance

    plant = load_plant(MODEL, ROOT / "modelica")
    evaluate = provenance._evaluate

    def nan_in_row_2(plant_, x, u, p):
        xdot, y = evaluate(plant_, x, u, p)
        xdot[1, 0] = np.nan
        return xdot, y

    monkeypatch.setattr(provenance, "_evaluate", nan_in_row_2)
    record = plant_record(plant, plant.parameter_vector())
    monkeypatch.undo()
    assert len(record["probe"]["x"]) == len(record["probe"]["xdot"]) == 2
    assert json.loads(json.dumps(record, allow_nan=False)) == record
    assert record_differences(plant, record, {}) == []
    for key in ("x", "u", "xdot", "y"):
        record["probe"][key] = []
    assert record_differences(plant, record, {}) == []
    record["parameters"]["g"] = 9.7
    assert record_differences(plant, record, {}) == ["g = 9.81 m/s2 in the model, 9.7 m/s2 in the plan"]


def test_the_plan_lists_the_digests_of_its_files(plan_dir):
    import hashlib

    doc = json.loads((plan_dir / "plan.json").read_text())
    assert set(doc["files"]) == {"trajectory.csv", "braking.csv"}
    for name, entry in doc["files"].items():
        data = (plan_dir / name).read_bytes()
        assert entry == {"sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data)}


@pytest.mark.parametrize("name", ["trajectory.csv", "braking.csv"])
def test_a_plan_file_edited_or_of_another_plan_is_refused(tmp_path, plan_dir, name):
    """One torque cell 10 % higher: played with this plan.json's release time, distance and limits. Without the
    `files` entry (deleted by hand, or a plan of another tool) the same files are read."""
    from cosim.plan import PlanMismatch, load_plan

    d = tmp_path / "plan"
    shutil.copytree(plan_dir, d)
    lines = (d / name).read_text().splitlines()
    header = lines[0].split(",")
    row = lines[10].split(",")
    row[header.index("tau1")] = f"{1.1 * float(row[header.index('tau1')]):.9g}"
    lines[10] = ",".join(row)
    (d / name).write_text("\n".join(lines) + "\n")
    with pytest.raises(PlanMismatch, match=rf"^{re.escape(str(d / name))} is not the file that the planner wrote "
                                           rf"beside {re.escape(str(d / 'plan.json'))} \(it has \d+ bytes, "
                                           r"SHA-256 [0-9a-f]{12}\.\.\.; plan.json files\[\"" + re.escape(name) +
                                           r"\"\]: \d+ bytes, [0-9a-f]{12}\.\.\.\): edited, or copied from "
                                           r"another plan"):
        load_plan(d)
    doc = json.loads((d / "plan.json").read_text())
    del doc["files"]
    (d / "plan.json").write_text(json.dumps(doc))
    with pytest.raises(PlanMismatch, match=r"is not the plan.json that the planner wrote"):
        load_plan(d)            # the seal holds `files`: another plan's CSVs cannot come with their digests
    del doc["seal"]
    (d / "plan.json").write_text(json.dumps(doc))
    assert load_plan(d).braking_end is not None


@pytest.mark.parametrize("edit", [
    lambda doc: doc["plant"]["parameters_used"].update({"wrist.Ks": 2 * doc["plant"]["parameters_used"]["wrist.Ks"]}),
    lambda doc: doc["plant"]["parameters_used"].update({"b1": 3.0}),         # a friction the planner refuses
    lambda doc: doc["limits"].pop("z_min"),                                  # the height check gone
    lambda doc: doc["limits"].update({"z_min": None}),
], ids=["Ks doubled", "friction", "z_min deleted", "z_min null"])
def test_a_plan_json_edited_after_planning_is_refused_by_its_seal(tmp_path, plan_dir, edit):
    """Each of these edits had been co-simulated in silence ("checks: passed"). plan.json's seal (planner/outputs.py
    plan_seal: its other fields, files included) tells it from the plan the planner verified; without the seal
    (deleted by hand, or another tool's plan) it is read as it stands. The seal is the plan file's last check, so
    an edit that another check names keeps its message."""
    from cosim.plan import PlanMismatch, load_plan
    from model import load_plant

    plant = load_plant("LWRPitch.LWR4PlusPitch")
    d = tmp_path / "plan"
    shutil.copytree(plan_dir, d)
    doc = json.loads((d / "plan.json").read_text())
    assert set(doc["seal"]) == {"sha256", "of"}
    load_plan(d, plant)
    (d / "plan.json").write_text(json.dumps(doc))          # the same fields, written otherwise: still the plan
    load_plan(d, plant)
    edit(doc)
    (d / "plan.json").write_text(json.dumps(doc, indent=1))
    with pytest.raises(PlanMismatch, match=rf"^{re.escape(str(d / 'plan.json'))} is not the plan.json that the "
                                           r"planner wrote \(its fields hash to SHA-256 [0-9a-f]{12}\.\.\., its seal "
                                           r"says [0-9a-f]{12}\.\.\.\): edited after planning.*delete its `seal` field"):
        load_plan(d, plant)
    del doc["seal"]
    (d / "plan.json").write_text(json.dumps(doc))
    load_plan(d, plant)
    (d / "plan.json").write_text(json.dumps({**doc, "seal": "abc"}))
    with pytest.raises(PlanMismatch, match=r"field seal must be an object"):
        load_plan(d, plant)


def test_a_trajectory_that_comes_with_its_own_files_entry_is_refused_by_the_seal(tmp_path, plan_dir):
    """A trajectory.csv edited (or another plan's) and plan.json's `files` digest made to match it: the digest
    check passes, the seal, which holds `files`, does not."""
    import hashlib

    from cosim.plan import PlanMismatch, load_plan

    d = tmp_path / "plan"
    shutil.copytree(plan_dir, d)
    lines = (d / "trajectory.csv").read_text().splitlines()
    lines[10] = lines[10].replace(",", ",1", 1)
    (d / "trajectory.csv").write_text("\n".join(lines) + "\n")
    doc = json.loads((d / "plan.json").read_text())
    data = (d / "trajectory.csv").read_bytes()
    doc["files"]["trajectory.csv"] = {"sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data)}
    (d / "plan.json").write_text(json.dumps(doc))
    with pytest.raises(PlanMismatch, match=r"is not the plan.json that the planner wrote"):
        load_plan(d)


def test_a_malformed_files_entry_is_named(tmp_path, plan_dir):
    from cosim.plan import PlanMismatch, load_plan

    d = tmp_path / "plan"
    shutil.copytree(plan_dir, d)
    doc = json.loads((d / "plan.json").read_text())
    for bad, message in (([1, 2], r"field files must be an object"),
                         ({"trajectory.csv": "abc"}, r'files\["trajectory.csv"\] must be a file name in the plan '
                                                     r"folder with an object"),
                         ({"../trajectory.csv": {"sha256": "00"}}, r'files\["../trajectory.csv"\] must be a file name')):
        (d / "plan.json").write_text(json.dumps({**doc, "files": bad}))
        with pytest.raises(PlanMismatch, match=message):
            load_plan(d)


def test_an_edited_friction_law_is_told_although_the_plan_has_no_friction(tmp_path):
    """The planned friction is 0, so at the planned values the friction terms vanish: the probe moves every
    parameter off its value (model.provenance.probe_parameters), and the law the realistic scenarios run is
    compared too."""
    plant = load_plant(MODEL, ROOT / "modelica")
    record = plant_record(plant, plant.parameter_vector())
    src = _edited_source(tmp_path / "modelica", "JointFriction.mo", "tau := b*w + fc*tanh(w/w_eps);",
                         "tau := b*w + 1.5*fc*tanh(w/w_eps);")
    problems = record_differences(load_plant(MODEL, src), record)
    assert len(problems) == 1 and problems[0].startswith("its equations differ: der("), problems


def test_parameters_the_run_sets_are_not_compared_and_names_must_be_unique():
    """A plan with overrides (g here) sets them in the run: the source's declared g need not be the plan's.
    A record that names a variable twice is named as such."""
    plant = load_plant(MODEL, ROOT / "modelica")
    record = plant_record(plant, plant.parameter_vector({"g": 9.7}))
    assert record_differences(plant, record, {"g"}) == []
    assert record_differences(plant, record) == ["g = 9.81 m/s2 in the model, 9.7 m/s2 in the plan"]
    twice = copy.deepcopy(record)
    twice["probe"]["states"][1] = twice["probe"]["states"][0]
    s0, s1 = plant.state_names[:2]
    assert record_differences(plant, twice, {"g"}) == [
        f"the model's states {s1} are not the plan's; the plan names the states {s0} more than once"]


def _edited_record(edit):
    """A modelDescription.xml edit: the plant record's JSON passed through `edit` (a function of the dict)."""
    def edit_description(md):
        start = md.index("<PlantRecord>") + len("<PlantRecord>")
        end = md.index("</PlantRecord>")
        record = json.loads(md[start:end])
        edit(record)
        return md[:start] + json.dumps(record) + md[end:]
    return edit_description


def _swapped_references(a: str, b: str):
    """A modelDescription.xml edit: the value references of variables `a` and `b` swapped (either FMI version's
    element, whatever the order of its attributes)."""
    def edit_description(md):
        refs = {}
        for name in (a, b):
            m = re.search(rf'<[^>]*\bname="{re.escape(name)}"[^>]*>', md)
            refs[name] = (m.group(0), re.search(r'valueReference="(\d+)"', m.group(0)).group(1))
        for name, other in ((a, b), (b, a)):
            element, _ = refs[name]
            md = md.replace(element, re.sub(r'valueReference="\d+"', f'valueReference="{refs[other][1]}"', element), 1)
        return md
    return edit_description


@pytest.mark.parametrize("kind, a, b", [("cs", "x", "z"), ("me", "q1", "q2")])
def test_an_fmu_whose_description_no_longer_fits_its_binary_is_refused(tmp_path, fmu_paths, capsys, kind, a, b):
    """The project's FMUs were checked by the plant record their modelDescription.xml holds, not by their binary:
    with the value references of x and z swapped in the XML the run went ahead and landed at -37 %, "FMU: record
    matches"; of q1 and q2, it diverged (exit 3). The binary is probed at the record's points now (10-20 ms)."""
    integrator = ("--integrator", "rk4") if kind == "me" else ()
    swapped = _rewritten_fmu(fmu_paths[kind], tmp_path / f"swapped_{kind}.fmu", edit_description=_swapped_references(a, b))
    code, said = _cli(capsys, synthetic_plan_dir(), swapped, tmp_path / "run", *integrator)
    assert code == 2, said
    assert (f"cosim: error: FMU {swapped}: its binary computes other values than its modelDescription.xml says, where "
            f"the plant record that the XML holds matches model {MODEL}: ") in said and f" {a} at probe point " in said \
        and "The XML was edited (value references swapped?) or belongs to another build: export it again" in said, said
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("kind", ["cs", "me"])
def test_an_fmu_whose_record_is_of_other_numbers_is_refused_unless_the_run_sets_them(tmp_path, fmu_paths, capsys,
                                                                                       kind):
    """Jr1 of the FMU's record not the source's: refused by the record; Ks not the source's: the plan sets Ks, so
    the run is the planned one and goes ahead. Without its record (the annotation removed) an FMU is checked by
    its start values only, and the run says so."""
    integrator = ("--integrator", "rk4") if kind == "me" else ()
    stale = _rewritten_fmu(fmu_paths[kind], tmp_path / "jr1.fmu",
                           edit_description=_edited_record(lambda r: r["parameters"].update({"Jr1": 2.6})))
    code, said = _cli(capsys, synthetic_plan_dir(), stale, tmp_path / "run", *integrator)
    assert code == 2, said
    assert (f"cosim: error: FMU {stale} was exported from another plant than model {MODEL} as "
            f"{ROOT / 'modelica' / 'LWRPitch'} declares it now: Jr1 = 2 kg.m2 in the model, 2.6 kg.m2 in the FMU; "
            "export it again") in said, said
    ks = _rewritten_fmu(fmu_paths[kind], tmp_path / "ks.fmu",
                        edit_description=_edited_record(lambda r: r["parameters"].update({"wrist.Ks": 900.0})))
    code, said = _cli(capsys, synthetic_plan_dir(), ks, tmp_path / "run", *integrator)
    assert code == 0, said
    bare = _rewritten_fmu(fmu_paths[kind], tmp_path / "bare.fmu", edit_description=lambda md: re.sub(
        r"\s*<(VendorAnnotations|Annotations)>.*?</\1>", "", md, flags=re.S))
    code, said = _cli(capsys, synthetic_plan_dir(), bare, tmp_path / "run3", *integrator)
    assert code == 0, said
    assert json.loads((tmp_path / "run3" / "metrics.json").read_text())["plant_source"]["fmu"].startswith(
        "no record, the start values of ")


@pytest.mark.parametrize("file, old, new, scenario, refused", [
    # the declared viscous friction of A2 moved since the plan: the realistic scenario sets its own b1
    ("LWR4PlusPitch.mo", 'b1(unit="N.m.s/rad", min=0) = 0.0', 'b1(unit="N.m.s/rad", min=0) = 15.3', "realistic", None),
    ("LWR4PlusPitch.mo", 'b1(unit="N.m.s/rad", min=0) = 0.0', 'b1(unit="N.m.s/rad", min=0) = 15.3', "nominal",
     "b1 = 15.3 N.m.s/rad in the model, 0 N.m.s/rad in the plan"),
    # a mismatch scales the declared value: a moved m[1] moves the plant that the realistic scenario runs
    ("LWR4PlusPitch.mo", "m = {4.606,", "m = {4.8,", "realistic", "m[1] = 4.8 kg in the model, 4.606 kg in the plan"),
    # a scenario's parameters, and [plant] fmu_parameters (by FMU name), set a value of their own too
    ("LWR4PlusPitch.mo", JR1, JR1.replace("2.0", "2.6"), "inertia", None),
    ("LWR4PlusPitch.mo", JR1, JR1.replace("2.0", "2.6"), "fmu-fixed", None),
], ids=["friction-set-by-the-scenario", "friction-nominal", "mismatch-scaled", "scenario-parameters",
        "fmu-parameters"])
def test_the_plan_check_leaves_out_what_the_scenario_sets(tmp_path, plan_dir, fmu_paths, file, old, new, scenario,
                                                          refused):
    """A declaration that the run overrides with an absolute value of its own (a scenario's friction or parameters)
    is not the plant the plan runs against, so it may have moved since the plan; one that a mismatch factor scales,
    or that nothing sets, may not."""
    from cosim.config import load_config
    from cosim.plan import PlanMismatch
    from cosim.run import CosimSession

    src = _edited_source(tmp_path / "modelica", file, old, new)
    path = tmp_path / "cosim.toml"
    text = CONFIG.read_text()
    path.write_text(text.replace("fmu_parameters = {}", 'fmu_parameters = { "Jr1" = 2.0 }') if scenario == "fmu-fixed"
                    else text + '\n[scenarios.inertia]\ndescription = "Jr1 set"\nparameters = { "Jr1" = 2.0 }\n')
    config = load_config(path, scenario="nominal" if scenario == "fmu-fixed" else scenario)
    if refused is None:
        session = CosimSession(config, plan_dir, fmu_paths["cs"], modelica_dir=src)
        session.close()
        assert session.plant_source["plan"] == "record matches"
    else:
        with pytest.raises(PlanMismatch, match="the plan was made for another plant") as err:
            CosimSession(config, plan_dir, fmu_paths["cs"], modelica_dir=src)
        assert refused in str(err.value)


def _without_record(fmu, dst, edit=lambda md: md):
    """A copy of one of our FMUs as another tool would export it: no plant record (FMI 2.0 VendorAnnotations, FMI
    3.0 Annotations), its modelDescription.xml further passed through `edit`."""
    return _rewritten_fmu(fmu, dst, edit_description=lambda md: edit(re.sub(
        r"\s*<(VendorAnnotations|Annotations)>.*?</\1>", "", md, flags=re.S)))


def _probe_said(capsys, fmu, run, *extra, integrator=("--integrator", "rk4")):
    code, said = _cli(capsys, synthetic_plan_dir(), fmu, run, *integrator, *extra)
    return code, said, (json.loads((run / "metrics.json").read_text())["plant_source"]["fmu"] if code == 0 else None)


@pytest.mark.parametrize("file, old, new, what", [
    # the spring 1 % stiffer: the same parameters and start values, other state derivatives
    ("ElasticJoint.mo", "tau_s = Ks*(delta - q_link);", "tau_s = 1.01*Ks*(delta - q_link);",
     r"der\(\S+\) at probe point \d is \S+ in the model, \S+ in the FMU \(\d+ of 24 probe values of the state "
     r"derivatives differ\); tau_s3 at probe point \d is \S+ in the model, \S+ in the FMU \(3 of 39 probe values of the "
     r"outputs differ\)"),
    # the ball holder 5 cm further out: the same dynamics, another release point and flight
    ("LWR4PlusPitch.mo", "x = ox[n+1];", "x = ox[n+1] + 0.05;",
     r"x at probe point \d is \S+ in the model, \S+ in the FMU \(3 of 39 probe values of the outputs differ\)"),
], ids=["derivative", "output"])
@pytest.mark.parametrize("kind", ["me", "cs"])
def test_an_fmu_without_a_record_is_probed_with_its_own_equations(tmp_path, fmu_paths, capsys, file, old, new, what,
                                                                  kind):
    """An FMU of another tool: an FMI 3.0 ME FMU (its states set in Continuous-Time Mode), or an FMI 2.0 FMU run as
    Co-Simulation (initialised from each probe point). Its derivatives and outputs at the probe points are the
    model's, so it runs, saying so; exported from an edited equation (the same parameters and start values), it is
    refused naming the derivative or the output."""
    integrator = ("--integrator", "rk4") if kind == "me" else ()
    bare = _without_record(fmu_paths[kind], tmp_path / f"bare_{kind}.fmu")
    code, said, fmu = _probe_said(capsys, bare, tmp_path / "run", integrator=integrator)
    assert code == 0, said
    how = "" if kind == "me" else r" \(read after an initialisation at each point\)"
    assert re.fullmatch(rf"no record, the start values of \d+ parameters match \(not of those the run sets: wrist.Ks\), "
                        rf"and its equations{how} match the model's "
                        r"at 3 probe points \(the state derivatives, 13 of the 13 outputs by the model's names, and the 13 "
                        r"mapped joint, motor, ball holder and spring torque variables\)", fmu), fmu
    from export.build import build_fmus

    src = _edited_source(tmp_path / "modelica", file, old, new)
    other = _without_record(build_fmus(MODEL, tmp_path / "fmus", src, kinds=(kind,))[kind],
                            tmp_path / f"other_{kind}.fmu")
    code, said, _ = _probe_said(capsys, other, tmp_path / "run2", integrator=integrator)
    assert code == 2, said
    assert re.search(rf"cosim: error: FMU {re.escape(str(other))} has other equations than model {MODEL} as "
                     rf"{re.escape(str(ROOT / 'modelica' / 'LWRPitch'))} declares it: {what}, at the probe points of "
                     r"model/provenance.py. Either the \[plant\] mapping of \S+default.toml does not fit this FMU "
                     r"\(start: the states, parameter_names, the order of inputs\), or it was exported from another "
                     r"plant: export it again from this source", said), said
    assert not (tmp_path / "run2").exists()


def test_the_probe_goes_through_the_name_mapping_and_leaves_nothing_in_the_run(tmp_path, fmu_paths, capsys,
                                                                              monkeypatch):
    """An FMU whose names are not the model's (a parameter and a state renamed, the config mapping them) is probed
    through the mapping; one that refuses the probe's values (a narrower declared range, or an error status after it
    took some of them) runs unprobed, saying so, and the same run as an FMU never probed: the instance is reset."""
    from cosim.fmu_plant import ModelExchangePlant
    from fmpy.fmi1 import FMICallException

    def renamed(md):
        md = md.replace('name="Jr1"', 'name="rotor.Jr1"').replace('name="wrist.delta"', 'name="wrist.phi"')
        return md.replace('name="der(wrist.delta)"', 'name="der(wrist.phi)"')
    other = _without_record(fmu_paths["me"], tmp_path / "renamed_me.fmu", edit=renamed)
    text = CONFIG.read_text()
    assert 'parameter_names = {}' in text and '"wrist.delta" = "wrist.delta"' in text
    config = tmp_path / "renamed.toml"
    config.write_text(text.replace('parameter_names = {}', 'parameter_names = { "Jr1" = "rotor.Jr1" }')
                      .replace('"wrist.delta" = "wrist.delta"', '"wrist.delta" = "wrist.phi"'))
    code = main(["--config", str(config), "--plan", str(synthetic_plan_dir()), "--fmu", str(other), "--out",
                 str(tmp_path / "run"), "--quiet", "--integrator", "rk4"])
    said = capsys.readouterr()
    assert code == 0, said
    fmu = json.loads((tmp_path / "run" / "metrics.json").read_text())["plant_source"]["fmu"]
    assert "and its equations match the model's at 3 probe points" in fmu, fmu
    # the reference: the FMU with its record, never probed
    code, said, fmu = _probe_said(capsys, fmu_paths["me"], tmp_path / "recorded")
    assert code == 0 and fmu == "record matches", said
    reference = (tmp_path / "recorded" / "cosim.csv").read_text()
    narrow = _without_record(fmu_paths["me"], tmp_path / "narrow_me.fmu", edit=lambda md: re.sub(
        r'(<Float64 [^>]*name="Jr1"[^>]*?)(\s*/>)', r'\1 max="2.05"\2', md, count=1))
    code, said, fmu = _probe_said(capsys, narrow, tmp_path / "run3")
    assert code == 0, said
    assert re.search(r", equations not probed \(the probe's values could not be set or evaluated: .*Jr1 = 2.25 outside "
                     r"\[0, 2.05\]", fmu), fmu
    # an FMU that stores the probe's values and then returns an error: the run resets it before it runs
    real = ModelExchangePlant.evaluate_at

    def refusing(self, *args):
        set_values = self.fmu.setFloat64

        def store_then_fail(vrs, values):
            set_values(vrs, values)
            raise FMICallException("fmi3SetFloat64", 3)
        self.fmu.setFloat64 = store_then_fail
        try:
            return real(self, *args)
        finally:
            del self.fmu.setFloat64
    monkeypatch.setattr(ModelExchangePlant, "evaluate_at", refusing)
    code, said, fmu = _probe_said(capsys, _without_record(fmu_paths["me"], tmp_path / "bare_me.fmu"), tmp_path / "run4")
    assert code == 0, said
    assert fmu.endswith("equations not probed (the probe's values could not be set or evaluated: fmi3SetFloat64 failed "
                        "with status 3 (error).)"), fmu
    assert (tmp_path / "run4" / "cosim.csv").read_text() == reference


def test_a_probed_co_simulation_fmu_runs_as_one_never_probed(tmp_path, fmu_paths, capsys, monkeypatch):
    """The probe of a Co-Simulation FMU (on an instance of its own) leaves nothing in the run: probed and found
    right, refused a value at its second probe point, its fmi2Reset failing, its initialisation moving a state (an FMU
    that computes its own initial state), or declaring fewer states than the model: each gives the run of the FMU
    with its record, byte for byte, and says what the probe found. So does one that allows a single instance, probed
    on the run's (made anew for the run), its fmi2Reset failing too."""
    from fmpy.fmi1 import FMICallException
    from fmpy.fmi2 import FMU2Slave

    from cosim.fmu_plant import CoSimulationPlant

    code, said, fmu = _probe_said(capsys, fmu_paths["cs"], tmp_path / "recorded", integrator=())
    assert code == 0 and fmu == "record matches", said
    reference = (tmp_path / "recorded" / "cosim.csv").read_text()
    bare = _without_record(fmu_paths["cs"], tmp_path / "bare_cs.fmu")

    def run(name):
        code, said, fmu = _probe_said(capsys, bare, tmp_path / name, integrator=())
        assert code == 0, said
        assert (tmp_path / name / "cosim.csv").read_text() == reference, name
        return fmu
    assert "and its equations (read after an initialisation at each point) match the model's" in run("probed")
    real_reset = CoSimulationPlant.reset
    calls = []

    def second_point_refused(self, parameters, start, inputs=None):
        calls.append(inputs)
        real_reset(self, parameters, start, inputs)
        if inputs and len(calls) == 2:
            raise FMICallException("fmi2SetReal", 3)
    with monkeypatch.context() as m:
        m.setattr(CoSimulationPlant, "reset", second_point_refused)
        assert run("refused").endswith("equations not probed (the probe's values could not be set or evaluated: "
                                       "fmi2SetReal failed with status 3 (error).)")
    def failing(self):
        raise FMICallException("fmi2Reset", 3)
    with monkeypatch.context() as m:
        m.setattr(FMU2Slave, "reset", failing)
        assert run("no_reset").endswith("(the probe's values could not be set or evaluated: fmi2Reset failed with "
                                        "status 3 (error).)")
    # an FMU that allows one instance per process: probed on the run's, which is made anew for the run
    from cosim.fmu_plant import PlantSide

    with monkeypatch.context() as m:
        m.setattr(PlantSide, "instantiated_once_only", property(lambda self: True))
        assert "and its equations (read after an initialisation at each point) match" in run("once_only")
        m.setattr(FMU2Slave, "reset", failing)
        assert run("once_only_no_reset").endswith("fmi2Reset failed with status 3 (error).)")

    def moving(self, parameters, start, inputs=None):
        # its initialisation puts wrist.delta 1 mrad off the value it was given
        real_reset(self, parameters, {**start, "wrist.delta": start["wrist.delta"] + 1e-3} if inputs else start, inputs)
    with monkeypatch.context() as m:
        m.setattr(CoSimulationPlant, "reset", moving)
        assert re.search(r", equations not probed \(its initialisation moves the states it was given: wrist.delta = \S+ "
                         r"set, \S+ after the initialisation\)$", run("moving"))
    # another tool's choice of states: one fewer than the model's (a KeyError had ended the run)
    bare = _rewritten_fmu(bare, tmp_path / "fewer.fmu", edit_description=lambda md: re.sub(
        r'(<Derivatives>.*?)\s*<Unknown index="16"[^>]*/>', r"\1", md, count=1, flags=re.S))
    assert run("fewer").endswith("equations not probed (the model's states wrist.ddelta (wrist.ddelta) are no states "
                                 "of the FMU: its <ModelStructure> <Derivatives> has 7, the model 8)")


def test_an_fmu_of_another_tool_may_name_the_model_otherwise(tmp_path, fmu_paths, capsys):
    """Another tool's modelName (its own, without the package) was refused with no way around it; [plant]
    fmu_model_name accepts it, and the FMU's equations are still probed against the model's."""
    named = _without_record(fmu_paths["me"], tmp_path / "named_me.fmu", edit=lambda md: md.replace(
        'modelName="LWRPitch.LWR4PlusPitch"', 'modelName="LWR4Plus_FromDymola"', 1))
    code, said, _ = _probe_said(capsys, named, tmp_path / "run")
    assert code == 2 and (f"FMU {named} contains model 'LWR4Plus_FromDymola', the co-simulation expects '{MODEL}' "
                          "([plant] fmu_model_name, by default [plant] model). If it is that plant exported by another "
                          'tool under another name, set [plant] fmu_model_name = "LWR4Plus_FromDymola"') in said, said
    config = tmp_path / "named.toml"
    text = CONFIG.read_text()
    config.write_text(text.replace("parameter_names = {}", 'parameter_names = {}\nfmu_model_name = "LWR4Plus_FromDymola"'))
    code = main(["--config", str(config), "--plan", str(synthetic_plan_dir()), "--fmu", str(named), "--out",
                 str(tmp_path / "run"), "--quiet", "--integrator", "rk4"])
    said = capsys.readouterr()
    assert code == 0, said
    assert "its equations match" in json.loads((tmp_path / "run" / "metrics.json").read_text())["plant_source"]["fmu"]
    config.write_text(text.replace("parameter_names = {}", "parameter_names = {}\nfmu_model_name = 3"))
    code = main(["--config", str(config), "--plan", str(synthetic_plan_dir()), "--fmu", str(named), "--out",
                 str(tmp_path / "run2"), "--quiet"])
    assert code == 2 and "[plant] fmu_model_name must be the modelName of the FMU's modelDescription.xml" in \
        capsys.readouterr().err


def test_a_plan_of_another_model_says_where_the_plants_model_comes_from():
    from cosim.plan import PlanMismatch, check_against_plant, load_plan

    with pytest.raises(PlanMismatch, match=r"the plan is for model 'LWRPitch.LWR4PlusPitch', the plant is "
                                           r"'LWRPitch.TwoLinkElasticElbow' \(the co-simulation config's \[plant\] "
                                           r"model\): co-simulate it with a config whose \[plant\] model is "
                                           r"LWRPitch.LWR4PlusPitch, or plan again for LWRPitch.TwoLinkElasticElbow"):
        check_against_plant(load_plan(synthetic_plan_dir()), load_plant("LWRPitch.TwoLinkElasticElbow"))


def test_an_fmu_that_fails_fatally_in_the_probe_is_not_run(tmp_path, fmu_paths, capsys, monkeypatch):
    """fmi3Fatal: the instance is gone (FMI 3.0 section 2.2.3), so the session stops rather than run on it."""
    from cosim.fmu_plant import ModelExchangePlant
    from fmpy.fmi1 import FMICallException

    def fatal(self, *args):
        raise FMICallException("fmi3GetContinuousStateDerivatives", 4)
    monkeypatch.setattr(ModelExchangePlant, "evaluate_at", fatal)
    code, said, _ = _probe_said(capsys, _without_record(fmu_paths["me"], tmp_path / "bare_me.fmu"), tmp_path / "run")
    assert code == 2 and "failed fatally when its equations were probed: fmi3GetContinuousStateDerivatives failed with " \
                         "status 4 (fatal)" in said, said
    assert not (tmp_path / "run").exists()


SWAPPED_Q = (r'\[plant\] q\[1\] = "{a}" is read as the state q\[1\], but its values at the probe points are the '
             r"model's q\[2\] or q2; \[plant\] q\[2\] = \"{b}\" is read as the state q\[2\], but its values at the probe "
             r"points are the model's q\[1\] or q1$")
SWAPPED_EE = (r'\[plant\] end_effector\[1\] = "z" is read as the ball holder\'s x, but its values at the probe points are '
              r"the model's z; \[plant\] end_effector\[2\] = \"x\" is read as the ball holder's z, but its values at the "
              r"probe points are the model's x$")
SPRING = (r'\[plant\] spring_torque\[1\] = "ddelta3" is read as the spring torque of wrist.delta \(the model\'s '
          r"tau_s3\), but its values at the probe points are the model's wrist.ddelta or ddelta3$")


@pytest.mark.parametrize("kind, old, new, expected", [
    # by the outputs' values at the probe points: the other joint's, in every message that names what they are
    ("cs", 'q = ["q1", "q2", "q3"]', 'q = ["q2", "q1", "q3"]', SWAPPED_Q.format(a="q2", b="q1")),
    ("me", 'q = ["q1", "q2", "q3"]', 'q = ["q2", "q1", "q3"]', SWAPPED_Q.format(a="q2", b="q1")),
    # by the FMU's states (the project's FMUs expose them under the model's names)
    ("cs", 'q = ["q1", "q2", "q3"]', 'q = ["q[2]", "q[1]", "q[3]"]', SWAPPED_Q.format(a=r"q\[2\]", b=r"q\[1\]")),
    ("me", 'q = ["q1", "q2", "q3"]', 'q = ["q[2]", "q[1]", "q[3]"]', SWAPPED_Q.format(a=r"q\[2\]", b=r"q\[1\]")),
    # a variable that is no angle at all
    ("cs", 'q = ["q1", "q2", "q3"]', 'q = ["der(q[1])", "q2", "q3"]',
     r'\[plant\] q\[1\] = "der\(q\[1\]\)" \(neither an output nor a state of the FMU\)$'),
    # nor as the ball holder or a spring torque: a parameter (g) had flown 7.4 m, a derivative 0.18 m
    ("cs", 'end_effector = ["x", "z", "xd", "zd"]', 'end_effector = ["der(q[1])", "z", "xd", "g"]',
     r'\[plant\] end_effector\[1\] = "der\(q\[1\]\)" \(neither an output nor a state of the FMU\); '
     r'\[plant\] end_effector\[4\] = "g" \(neither an output nor a state of the FMU\)$'),
    ("cs", 'spring_torque = ["tau_s3"]', 'spring_torque = ["tau3"]',
     r'\[plant\] spring_torque\[1\] = "tau3" \(neither an output nor a state of the FMU\)$'),
    ("me", 'spring_torque = ["tau_s3"]', 'spring_torque = ["der(wrist.ddelta)"]',
     r'\[plant\] spring_torque\[1\] = "der\(wrist.ddelta\)" is read as the spring torque of wrist.delta \(the '
     r"model's tau_s3\), but the spring torque of wrist.delta \(the model's tau_s3\) at probe point \d is \S+ in the "
     r"model, \S+ in the FMU \(3 of 3 probe values of the mapped outputs differ\)$"),
    # the ball holder's outputs (the flight from the release: -37 % had run, "record matches"), and the spring torque
    # the controller reads (the motor velocity had been logged and fed back as it)
    ("cs", 'end_effector = ["x", "z", "xd", "zd"]', 'end_effector = ["z", "x", "xd", "zd"]', SWAPPED_EE),
    ("me", 'end_effector = ["x", "z", "xd", "zd"]', 'end_effector = ["z", "x", "xd", "zd"]', SWAPPED_EE),
    ("cs", 'spring_torque = ["tau_s3"]', 'spring_torque = ["ddelta3"]', SPRING),
    ("me", 'spring_torque = ["tau_s3"]', 'spring_torque = ["ddelta3"]', SPRING),
], ids=["cs-outputs", "me-outputs", "cs-states", "me-states", "cs-derivative", "cs-no-outputs", "cs-spring-input",
        "me-spring-derivative", "cs-ball-holder", "me-ball-holder", "cs-spring", "me-spring"])
def test_a_mapping_that_swaps_two_joints_is_refused(tmp_path, fmu_paths, capsys, kind, old, new, expected):
    """[plant] q naming the second joint's angle for the first and the first's for the second: the controller would
    track each joint with the other's angle (the run diverged). The variables the run reads as joint angles, the
    ball holder's position and velocity and the spring torques must be those of the model: from the record (the
    project's FMUs: at its probe points, a state by its name), or from the FMU itself (one of another tool, probed).
    Each wrong entry is named with its field and position, and what its values are of."""
    fmu = fmu_paths[kind] if kind == "cs" else _without_record(fmu_paths["me"], tmp_path / "bare_me.fmu")
    config = tmp_path / "swapped.toml"
    text = CONFIG.read_text()
    assert old in text
    config.write_text(text.replace(old, new))
    code = main(["--config", str(config), "--plan", str(synthetic_plan_dir()), "--fmu", str(fmu), "--out",
                 str(tmp_path / "run"), "--quiet", *(("--integrator", "rk4") if kind == "me" else ())])
    said = capsys.readouterr().err.strip()
    assert code == 2, said
    assert re.search(rf"{re.escape(str(config))}: the \[plant\] mapping reads FMU variables as other quantities than "
                     r"they are \(\[plant\] q and dq in the order of \[controller\] link_coordinates, motor_q, motor_dq "
                     r"and spring_torque in the model's order of its motors, end_effector as x, z, xd, zd\): " + expected,
                     said), said
    assert not (tmp_path / "run").exists()


def test_a_spring_torque_that_no_output_of_the_model_is_is_not_compared(tmp_path, fmu_paths, capsys, monkeypatch):
    """A model of one's own whose spring torque output is not K (delta - q) (a damper beside the spring): the
    mapped spring torque cannot be told from the model, so it is not compared, and the run says so."""
    import casadi as ca

    import cosim.run

    real = cosim.run.build_robot_functions

    def damped(*args):      # the check's K (delta - q) is no output of the model (the controller's model is left)
        f = real(*args)
        q = ca.SX.sym("q", f.size1_in(0))
        g, m, k = f(q)
        return ca.Function("robot_model", [q], [g, m, 1.5 * k])
    monkeypatch.setattr(cosim.run, "build_robot_functions", damped)
    code, said, fmu = _probe_said(capsys, _without_record(fmu_paths["me"], tmp_path / "bare_me.fmu"), tmp_path / "run")
    assert code == 0, said
    assert fmu.endswith("and the 12 mapped joint, motor, ball holder and spring torque variables; not the spring "
                        "torques tau_s3: no output of the model is K (delta - q) there)"), fmu
    # the project's FMU: its record compared, the spring torque not, said so too
    code, said, fmu = _probe_said(capsys, fmu_paths["cs"], tmp_path / "recorded", integrator=())
    assert code == 0, said
    assert fmu == "record matches; not the spring torques tau_s3: no output of the model is K (delta - q) there", fmu


def test_link_coordinates_out_of_the_models_order_are_refused(tmp_path, fmu_paths):
    """The plan's q1..qn are the links in the model's order: link_coordinates in another order paired the plan's
    angles with the wrong joints (with q and dq reordered to match, a NaN torque at t = 0)."""
    from cosim.config import load_config
    from cosim.run import CosimError, CosimSession

    path = tmp_path / "reordered.toml"
    text = CONFIG.read_text()
    assert 'link_coordinates = ["q[1]", "q[2]", "q[3]"]' in text
    path.write_text(text.replace('link_coordinates = ["q[1]", "q[2]", "q[3]"]', 'link_coordinates = ["q[2]", "q[1]", "q[3]"]'))
    with pytest.raises(CosimError, match=r"\[controller\] link_coordinates must list LWRPitch.LWR4PlusPitch's links "
                                         r"in the model's order, which is the plan's \(q1, q2, ...\): "
                                         r'\["q\[1\]", "q\[2\]", "q\[3\]"\], the config has \["q\[2\]", "q\[1\]", "q\[3\]"\]'):
        CosimSession(load_config(path), synthetic_plan_dir(), fmu_paths["cs"])
