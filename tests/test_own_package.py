"""A robot of the user's own Modelica package, in a folder of its own (not the project's modelica/): the export,
the planner, the co-simulation and the Makefile all take the folder (`--modelica-dir`, `MODELICA_DIR=`), so
that the FMUs, the plan and the controller's robot model come from the same source.

The package is a self-contained copy of the shipped building blocks with a two-link arm whose compliant joint
is the first one (the shoulder), the case that no shipped chain has.
"""
from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

PROJECT_DIR = Path(__file__).resolve().parent.parent
SHIPPED = PROJECT_DIR / "modelica" / "LWRPitch"
MODEL = "MyArms.TwoLinkElasticShoulder"

# the shipped example of a package of one's own (examples/my_arms), made self-contained here: its uses of the shipped
# building blocks point at the copies that write_own_package puts beside it
EXAMPLE = PROJECT_DIR / "examples" / "my_arms" / "modelica"
SHOULDER_ARM = ((EXAMPLE / "MyArms" / "TwoLinkElasticShoulder.mo").read_text()
                .replace("LWRPitch.PlanarChain", "PlanarChain").replace("LWRPitch.ElasticJoint", "ElasticJoint"))


def write_own_package(root: Path) -> Path:
    """`root`/MyArms: the shipped PlanarChain, ElasticJoint and JointFriction re-homed, plus the shoulder arm."""
    pkg = root / "MyArms"
    pkg.mkdir(parents=True)
    (pkg / "package.mo").write_text('within;\npackage MyArms "my arms"\nend MyArms;\n')
    for name in ("PlanarChain", "ElasticJoint", "JointFriction"):
        text = (SHIPPED / f"{name}.mo").read_text().replace("within LWRPitch;", "within MyArms;")
        (pkg / f"{name}.mo").write_text(text)
    (pkg / "TwoLinkElasticShoulder.mo").write_text(SHOULDER_ARM)
    return root


@pytest.fixture(scope="module")
def own_dir(tmp_path_factory) -> Path:
    return write_own_package(tmp_path_factory.mktemp("own_modelica"))


def shoulder_config(n_limits: int = 2) -> dict:
    return {"plant": {"model": MODEL, "stiffness_parameter": "shoulder.Ks"},
            "limits": {"q_min_deg": [-90.0] * n_limits, "q_max_deg": [270.0] * n_limits,
                       "qd_max_deg_s": [300.0] * n_limits, "motor_q_min_deg": -90.0, "motor_q_max_deg": 270.0,
                       "motor_qd_max_deg_s": 300.0, "tau_max": [40.0, 15.0], "tau_rate_max": [800.0, 400.0],
                       "z_min": 0.05},
            "stiffness": {"ks_min": 20.0, "ks_max": 500.0, "ks_init": 150.0}}


def test_planner_loads_the_model_from_the_modelica_dir(own_dir, tmp_path):
    """The plant comes from --modelica-dir: the config's three-joint limits are checked against its two links
    (before the fix the planner had no such option and looked only in modelica/)."""
    from planner import plan
    from planner.__main__ import main
    from planner.errors import PlanError

    with pytest.raises(PlanError, match=r"q_min_deg has 3 entries but MyArms.TwoLinkElasticShoulder has 2 links"):
        plan(shoulder_config(n_limits=3), modelica_dir=own_dir)
    with pytest.raises(PlanError, match="cannot load model 'MyArms.TwoLinkElasticShoulder'"):
        plan(shoulder_config(n_limits=3))          # not in the project's modelica/
    with pytest.raises(PlanError, match="--modelica-dir .*nowhere: not a directory"):
        plan(shoulder_config(), modelica_dir=tmp_path / "nowhere")
    import tomli_w

    cfg = tmp_path / "shoulder.toml"
    cfg.write_bytes(tomli_w.dumps(shoulder_config(n_limits=3)).encode())
    assert main(["--config", str(cfg), "--modelica-dir", str(own_dir), "--out", str(tmp_path / "plan")]) == 2
    assert not (tmp_path / "plan").exists()



def test_only_the_packages_of_the_modelica_dir_are_read(own_dir, tmp_path):
    """The folder given is read as a Modelica tool reads a MODELICAPATH entry: its .mo files and its package
    folders (with a package.mo), not every .mo file below it. Before, a broken copy in a folder beside the package
    (here old/, an editor's backup) failed the model with that file's syntax error, and `--modelica-dir /tmp`
    failed on a test's broken file four folders down. A package folder without its package.mo is not read, and
    the error says so."""
    import shutil

    from model import ModelicaError, load_plant
    from model.modelica_import import source_files

    root = tmp_path / "mixed"
    shutil.copytree(own_dir / "MyArms", root / "MyArms")
    (root / "old").mkdir()
    (root / "old" / "TwoLinkElasticShoulder.mo").write_text("model TwoLinkElasticShoulder\n  Real x\nend;\n")
    (root / "notes").mkdir()
    (root / "notes" / "readme.txt").write_text("not Modelica")
    files = source_files(root)
    assert root / "old" / "TwoLinkElasticShoulder.mo" not in files
    assert (root / "MyArms" / "package.mo") in files and (root / "MyArms" / "TwoLinkElasticShoulder.mo") in files
    plant = load_plant(MODEL, root)
    assert plant.parameter_names == load_plant(MODEL, own_dir).parameter_names

    # a copy whose package folder is no package (its package.mo left out); load_plant keeps a plant per folder
    bare = tmp_path / "bare"
    shutil.copytree(root, bare, ignore=shutil.ignore_patterns("package.mo"))
    with pytest.raises(ModelicaError, match=r"model 'MyArms.TwoLinkElasticShoulder' is not defined in any .mo file "
                                            r"\(MyArms/, old/ hold .mo files but no package.mo, so they were not "
                                            r"read: a Modelica package folder needs one\)"):
        load_plant(MODEL, bare)



def test_a_folder_that_cannot_be_read_beside_the_package_is_skipped(own_dir, tmp_path, monkeypatch):
    """A --modelica-dir such as /tmp holds other users' folders: one this process may not read is no package, not
    a PermissionError (stat raises it for a file in such a folder; simulated here, the tests run as root)."""
    import shutil
    from pathlib import Path

    from model.modelica_import import source_files

    root = tmp_path / "shared"
    shutil.copytree(own_dir / "MyArms", root / "MyArms")
    (root / "locked").mkdir()
    is_file = Path.is_file

    def denied(self):
        if "locked" in self.parts:
            raise PermissionError(13, "Permission denied", str(self))
        return is_file(self)

    monkeypatch.setattr(Path, "is_file", denied)
    files = source_files(root)
    assert root / "MyArms" / "TwoLinkElasticShoulder.mo" in files and not any("locked" in f.parts for f in files)


def test_cosim_loads_the_controllers_model_from_the_modelica_dir(own_dir, tmp_path, capsys):
    """cosim --modelica-dir: the robot model is read from the user's package, so the run gets as far as the
    plan (here a missing one) instead of failing on the model."""
    from cosim.cli import main

    cosim_cfg = (PROJECT_DIR / "cosim" / "configs" / "twolink_elbow.toml").read_text()
    cosim_cfg = cosim_cfg.replace("LWRPitch.TwoLinkElasticElbow", MODEL).replace("elbow.", "shoulder.")
    cfg = tmp_path / "cosim.toml"
    cfg.write_text(cosim_cfg)
    fmu = tmp_path / "TwoLinkElasticShoulder_cs.fmu"
    fmu.write_bytes(b"")         # never opened: the plan is checked against the plant first
    args = ["--config", str(cfg), "--plan", str(tmp_path / "no_plan"), "--fmu", str(fmu),
            "--out", str(tmp_path / "run"), "--quiet"]
    assert main(args + ["--modelica-dir", str(own_dir)]) == 2
    err = capsys.readouterr().err
    assert "no_plan does not exist" in err and "cannot be loaded" not in err
    assert main(args) == 2
    assert f"[plant] model '{MODEL}' cannot be loaded" in capsys.readouterr().err


def test_make_passes_modelica_dir_to_export_planner_and_cosim(own_dir):
    out = subprocess.run(["make", "-n", "-B", "cosim", f"MODELICA_DIR={own_dir}", f"MODEL={MODEL}"],
                         cwd=PROJECT_DIR, capture_output=True, text=True, check=True).stdout
    lines = [ln for ln in out.splitlines() if any(f"-m {m} " in ln for m in ("export", "planner", "cosim"))]
    assert len(lines) == 3, out
    assert all(f"--modelica-dir {own_dir}" in ln for ln in lines), lines


def test_friction_of_a_model_is_named_and_cured_by_an_override_to_zero(tmp_path):
    """A model with motor friction (`ElasticJoint shoulder(..., b = 0.1)`): the planner names the parameter, and
    the override to 0 that its message asks for is taken (before the fix the check ran on the model's defaults
    before the overrides, so the advised override failed with the same message)."""
    from planner import plan
    from planner.errors import PlanError

    root = write_own_package(tmp_path / "modelica")
    arm = root / "MyArms" / "TwoLinkElasticShoulder.mo"
    arm.write_text(arm.read_text().replace("shoulder(Ks = 150.0, J = 0.2,", "shoulder(Ks = 150.0, J = 0.2, b = 0.1,"))
    with pytest.raises(PlanError, match=r"not quadratic in the velocities .*set shoulder.b = 0.1 to 0"):
        plan(shoulder_config(), modelica_dir=root)
    cfg = shoulder_config()
    cfg["plant"]["overrides"] = {"shoulder.b": 0.0}
    cfg["limits"]["z_min"] = 5.0       # above the arm's reach: the plan ends in stage 1, past the friction check
    with pytest.raises(PlanError) as err:
        plan(cfg, modelica_dir=root)
    assert "quadratic" not in str(err.value) and "z_min" in str(err.value)


@pytest.mark.parametrize("edit, message", [
    # a wrong unit: the equations compute metres, the declaration says mm (the plan would be read as metres)
    (('output Real x(unit="m")', 'output Real x(unit="mm")'), r"x has unit 'mm', not 'm'"),
    (('input Real tau2(unit="N.m")', 'input Real tau2(unit="N.mm")'), r"tau2 has unit 'N.mm', not 'N.m'"),
    # two compliant joints: the planner's eq. (9) has one passive row
    (("  tau_j[2] = tau2 - Jr2*der(dq[2]);",
      '  tau_j[2] = elbow.tau_s;'),
     r"2 passive rows .*coordinates q\[1\], q\[2\], (shoulder|elbow).delta, (shoulder|elbow).delta; inputs tau1, tau2\)"
     r"; the planner handles one compliant joint"),
])
def test_a_users_modelling_mistake_is_one_message_before_planning(tmp_path, edit, message):
    from planner import plan
    from planner.errors import PlanError

    root = write_own_package(tmp_path / "modelica")
    arm = root / "MyArms" / "TwoLinkElasticShoulder.mo"
    text = arm.read_text().replace(*edit)
    if "elbow.tau_s" in text:
        text = text.replace('  input Real tau1', '  ElasticJoint elbow(Ks = 150.0, J = 0.05, tau_m = tau2, q_link = q2) '
                            '"elastic elbow";\n  input Real tau1')
    arm.write_text(text)
    with pytest.raises(PlanError, match=message):
        plan(shoulder_config(), modelica_dir=root, out_dir=tmp_path / "plan")
    assert not (tmp_path / "plan").exists()


@pytest.mark.parametrize("model, ks", [("LWRPitch.LWR4PlusPitch", "wrist.Ks"), ("LWRPitch.TwoLinkElasticElbow", "elbow.Ks")])
def test_the_shipped_chains_declare_si_units(model, ks):
    from model import load_plant
    from planner.dynamics import build_dynamics

    build_dynamics(load_plant(model), ks)


def test_an_equation_left_out_is_one_error_paragraph_from_the_export(tmp_path):
    """The export names the file and the unknown without an equation, and nothing else is printed (pymoca's own
    'System is not balanced' warning came first, on a line of its own, without file or variable). A process of
    its own: pytest's log capture would hide the warning."""
    import os
    import sys

    root = write_own_package(tmp_path / "modelica")
    arm = root / "MyArms" / "TwoLinkElasticShoulder.mo"
    arm.write_text(arm.read_text().replace("  tau_s1 = shoulder.tau_s;\n", ""))
    out = tmp_path / "fmus"
    r = subprocess.run([sys.executable, "-m", "export", "--model", MODEL, "--modelica-dir", str(root), "--out", str(out)],
                       cwd=PROJECT_DIR, capture_output=True, text=True, env={**os.environ, "PLANT_CACHE": "off"})
    assert r.returncode == 2
    err = r.stderr.strip()
    assert err.startswith(f"error: {arm}:") and "tau_s1" in err and "not balanced" in err, err
    assert len(err.splitlines()) == 1, err
    assert not out.exists()


@pytest.mark.parametrize("drives, compliant, stiffness", [
    (["q[1]", "wrist.delta", "q[3]"], [False, True, False], [2000.0, 0.0, 2000.0]),   # the motor on the wrong joint
    (["q[1]", "q[2]", "wrist.delta"], [True, False, False], [0.0, 2000.0, 2000.0]),   # the wrong joint compliant
])
def test_cosim_controller_joints_that_do_not_match_the_plant_are_refused(tmp_path, drives, compliant, stiffness):
    """[controller] written for another chain (a user's copy of a shipped config with the compliant joint moved):
    refused naming the lines the plant asks for (before the fix the first ran with a NaN torque command turned
    into a finite one by the saturation, and ended in a traceback writing metrics.json; exit 1)."""
    from test_cosim_support import synthetic_plan_dir

    from cosim.config import load_config
    from cosim.run import CosimError, CosimSession

    cfg = load_config(PROJECT_DIR / "cosim" / "configs" / "default.toml")
    cfg.controller.update(drive_coordinates=drives, compliant=compliant, stiffness=stiffness)
    with pytest.raises(CosimError, match=r'drive_coordinates = \["q\[1\]", "q\[2\]", "wrist.delta"\] and '
                                         r'compliant = \[false, false, true\]'):
        CosimSession(cfg, synthetic_plan_dir(), tmp_path / "never_opened.fmu")


def test_cosim_controller_joints_of_the_shipped_configs_match_their_plants(tmp_path):
    """The check passes the shipped default config: the session goes on to the FMU (here a missing one). The
    other shipped config, twolink_elbow.toml, passes it on its own plant in
    test_planner.py::test_second_chain_plan_co_simulates_within_its_limits, which co-simulates with it."""
    from test_cosim_support import synthetic_plan_dir

    from cosim.config import load_config
    from cosim.fmu_plant import FmuError
    from cosim.run import CosimSession

    cfg = load_config(PROJECT_DIR / "cosim" / "configs" / "default.toml")
    with pytest.raises(FmuError):
        CosimSession(cfg, synthetic_plan_dir(), tmp_path / "never_opened.fmu")


def test_a_package_of_its_own_may_use_the_shipped_building_blocks(own_dir, tmp_path):
    """`extends LWRPitch.PlanarChain` and `LWRPitch.ElasticJoint shoulder` in a package outside modelica/: the
    shipped package is read as a library (before the fix pymoca answered 'Extends name LWRPitch.PlanarChain not
    found'); the plant is the same as that of the self-contained copy."""
    import numpy as np

    from model import MODELICA_DIR, load_plant

    using = load_plant(MODEL, EXAMPLE)     # examples/my_arms: extends LWRPitch.PlanarChain, LWRPitch.ElasticJoint
    from model.modelica_import import library_dirs

    assert library_dirs(MODELICA_DIR) == [MODELICA_DIR] and library_dirs(own_dir) == [own_dir, MODELICA_DIR]
    assert "LWRPitch.PlanarChain" in (EXAMPLE / "MyArms" / "TwoLinkElasticShoulder.mo").read_text()
    copied = load_plant(MODEL, own_dir)
    assert using.state_names == copied.state_names and using.parameter_names == copied.parameter_names
    x = np.random.default_rng(3).uniform(-1, 1, len(using.state_names))
    u = [1.5, -0.5]
    assert np.allclose(np.array(using.ode(x, u, using.parameter_vector())),
                       np.array(copied.ode(x, u, copied.parameter_vector())), rtol=1e-12, atol=1e-12)


def test_a_modelica_dir_that_does_not_define_the_model_is_warned_about(own_dir, tmp_path, capsys, monkeypatch):
    """A --modelica-dir one folder too high, or without the package: the model comes from the project's modelica/
    (the library read after it), which is right for `--modelica-dir /tmp` but is said, with the package found one
    folder down; the folder that holds the package, and modelica/ itself, say nothing."""
    from export.__main__ import main as export_main
    from model.modelica_import import MODELICA_DIR, library_model_note

    above = own_dir.parent
    assert library_model_note(MODEL, above) is None      # not defined anywhere: loading fails and says so
    copy_root = tmp_path / "work"
    shutil.copytree(PROJECT_DIR / "modelica", copy_root / "mymo")
    note = library_model_note("LWRPitch.LWR4PlusPitch", copy_root)
    assert note == (f"--modelica-dir {copy_root} defines no LWRPitch.LWR4PlusPitch, so the project's is used "
                    f"({MODELICA_DIR / 'LWRPitch' / 'LWR4PlusPitch.mo'}, the library read after that folder); one "
                    "folder down there is mymo/LWRPitch: give --modelica-dir the folder that holds the package")
    (tmp_path / "empty").mkdir()
    assert library_model_note("LWRPitch.LWR4PlusPitch", tmp_path / "empty").endswith(
        "; a package of your own is a folder LWRPitch/ with a package.mo in it")
    monkeypatch.chdir(PROJECT_DIR)      # "modelica", as the Makefile passes it
    for folder in (copy_root / "mymo", MODELICA_DIR, Path("modelica")):
        assert library_model_note("LWRPitch.LWR4PlusPitch", folder) is None, folder
    assert library_model_note(MODEL, own_dir) is None
    # a name that the library does not define either (the export then fails saying so), a link to the library's
    # package (the folder's own), another package one folder down (not named as the model's)
    assert library_model_note("Nope.LWR4PlusPitch", tmp_path / "empty") is None
    (tmp_path / "linked").mkdir()
    (tmp_path / "linked" / "LWRPitch").symlink_to(MODELICA_DIR / "LWRPitch")
    assert library_model_note("LWRPitch.LWR4PlusPitch", tmp_path / "linked") is None
    shutil.copytree(own_dir / "MyArms", copy_root / "other" / "MyArms")
    assert "other/MyArms" not in library_model_note("LWRPitch.LWR4PlusPitch", copy_root)
    # the export's CLI prints it and builds (the planner's and the co-simulation's print it the same way)
    assert export_main(["--model", "LWRPitch.LWR4PlusPitch", "--modelica-dir", str(copy_root), "--out",
                        str(tmp_path / "fmus"), "--kinds", "cs"]) == 0
    assert capsys.readouterr().err == f"warning: {note}\n"


def test_the_planner_and_the_cosim_cli_warn_before_they_work(tmp_path, capsys):
    """The warning comes first: the planner's before it plans (minutes), the co-simulation's before the plan is
    read (a plan of the folder's model is then refused as made for another plant, which alone would mislead)."""
    from cosim.cli import main as cosim_main
    from planner.__main__ import main as planner_main

    (tmp_path / "empty").mkdir()
    out = tmp_path / "out_is_a_file"
    out.write_text("not a plan folder")      # plan() refuses it at once, after the warning
    assert planner_main(["--config", str(PROJECT_DIR / "planner" / "configs" / "lwr4plus.toml"), "--modelica-dir",
                         str(tmp_path / "empty"), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"planner: warning: --modelica-dir {tmp_path / 'empty'} defines no LWRPitch.LWR4PlusPitch"), err
    assert "planner: error: --out" in err
    assert cosim_main(["--config", str(PROJECT_DIR / "cosim" / "configs" / "default.toml"), "--plan",
                       str(tmp_path / "no_plan"), "--fmu", str(tmp_path / "no.fmu"), "--out", str(tmp_path / "run"),
                       "--modelica-dir", str(tmp_path / "empty"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"cosim: warning: --modelica-dir {tmp_path / 'empty'} defines no LWRPitch.LWR4PlusPitch"), err


def test_a_config_that_names_another_model_than_make_is_refused_before_any_work(tmp_path, capsys, own_dir):
    """`make cosim MODEL=...` with a config still naming the shipped model: the FMUs are exported for MODEL, and the
    planner planned the config's model for minutes before the co-simulation refused the pair. The Makefile passes
    --model, which both CLIs check first; the warning about a folder without the config's model names the config."""
    from cosim.cli import main as cosim_main
    from planner.__main__ import main as planner_main

    plan_config = PROJECT_DIR / "planner" / "configs" / "twolink_elbow.toml"
    out = tmp_path / "plan"
    assert planner_main(["--config", str(plan_config), "--modelica-dir", str(own_dir), "--model", MODEL, "--out",
                         str(out)]) == 2
    err = capsys.readouterr().err
    assert err == (f'planner: error: {plan_config}: [plant] model = "LWRPitch.TwoLinkElasticElbow", but --model (the '
                   f"Makefile's MODEL, which the FMUs are exported for) is {MODEL}: set [plant] model = \"{MODEL}\" in "
                   f"{plan_config}, and in the co-simulation's config too\n")
    assert not out.exists()
    cosim_config = PROJECT_DIR / "cosim" / "configs" / "twolink_elbow.toml"
    assert cosim_main(["--config", str(cosim_config), "--plan", str(out), "--fmu", str(tmp_path / "no.fmu"), "--out",
                       str(tmp_path / "run"), "--model", MODEL, "--quiet"]) == 2
    err = capsys.readouterr().err
    assert (f'{cosim_config}: [plant] model = "LWRPitch.TwoLinkElasticElbow", but --model (the Makefile\'s MODEL, '
            f"which the FMUs are exported for) is {MODEL}") in err, err
    assert not (tmp_path / "run").exists()
    # the warning names where the model's name came from: the user's model may be another
    (tmp_path / "empty").mkdir()
    (tmp_path / "out_is_a_file").write_text("not a plan folder")     # plan() refuses it at once, after the warning
    assert planner_main(["--config", str(plan_config), "--modelica-dir", str(tmp_path / "empty"), "--out",
                         str(tmp_path / "out_is_a_file")]) == 2
    err = capsys.readouterr().err
    assert (f"a package of your own is a folder LWRPitch/ with a package.mo in it, and a model of yours of another "
            f"name is named in {plan_config} [plant] model") in err, err


def test_a_model_not_found_names_close_names_or_the_modelica_dir():
    """A typo of a model that is there names it; a model of one's own package looked for in the project's modelica/
    (--modelica-dir forgotten) says which option gives its folder."""
    from model import ModelicaError
    from model.modelica_import import model_file

    with pytest.raises(ModelicaError, match=r"model 'LWRPitch.LWR4PlusPitc' is not defined in any .mo file; classes "
                                            r"of a close name there: LWRPitch.LWR4PlusPitch$"):
        model_file("LWRPitch.LWR4PlusPitc")
    # the README's own example, its folder forgotten: not a "close name" of the shipped package's
    for name in ("MyArms.LongElbow", MODEL):
        with pytest.raises(ModelicaError, match=rf"model '{name}' is not defined in any .mo file; a model of a "
                                                r"package of your own \(MyArms\) is read from the folder that holds "
                                                r"the package: give it as --modelica-dir \(make: MODELICA_DIR=\)$"):
            model_file(name)
