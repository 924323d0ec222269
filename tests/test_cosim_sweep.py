"""`python -m cosim --sweep` (cosim/sweep.py): the plan under one model error at a time.

Each case must be the run of the scenario it stands for (checked against that scenario written by hand, column by
column), the table must say what each run found, and bad input must stop the sweep before anything is written. On
the synthetic plan (tests/test_cosim_support.py) and the project's CS FMU (the session fixture `fmu_paths`).
"""
from __future__ import annotations

import json
import math

import pandas as pd
import pytest

from cosim.cli import main
from cosim.config import ConfigError, load_config
from cosim.metrics import LIMIT_KINDS
from cosim.report import checks
from test_cosim_support import ROOT, synthetic_plan_dir

CONFIG = ROOT / "cosim" / "configs" / "default.toml"
SMALL_SWEEP = '[sweep]\nbase = "{base}"\nfactors = {{ "wrist.Ks" = [0.9], "m[3]" = [1.05] }}\nextra_delay_ticks = [1]\n'
# a base of its own mismatch and delay: a case multiplies the one and adds to the other
LOSSY = '\n[scenarios.lossy]\ndescription = "m[3] x 1.02, one tick late"\nmismatch = { "m[3]" = 1.02 }\nextra_delay_ticks = 1\n'
# the cases of SMALL_SWEEP written as scenarios of their own, for each base
BY_HAND = {
    "nominal": ('\n[scenarios.h1]\ndescription = "Ks x 0.9"\nmismatch = { "wrist.Ks" = 0.9 }\n'
                '\n[scenarios.h2]\ndescription = "m[3] x 1.05"\nmismatch = { "m[3]" = 1.05 }\n'
                '\n[scenarios.h3]\ndescription = "one tick late"\nextra_delay_ticks = 1\n'),
    "lossy": ('\n[scenarios.h1]\ndescription = "lossy, Ks x 0.9"\nmismatch = { "m[3]" = 1.02, "wrist.Ks" = 0.9 }\n'
              'extra_delay_ticks = 1\n'
              '\n[scenarios.h2]\ndescription = "lossy, m[3] x 1.05"\nmismatch = { "m[3]" = 1.071 }\nextra_delay_ticks = 1\n'
              '\n[scenarios.h3]\ndescription = "lossy, a tick later"\nmismatch = { "m[3]" = 1.02 }\n'
              'extra_delay_ticks = 2\n'),
}


@pytest.fixture(scope="module")
def synplan():
    return synthetic_plan_dir()


def _config(tmp_path, sweep: str = SMALL_SWEEP.format(base="nominal"), extra: str = "", name: str = "sweep.toml",
            edit=lambda text: text):
    text = edit(CONFIG.read_text())
    cut = text.index("\n[sweep]")      # the default's sweep replaced by the test's
    cfg = tmp_path / name
    cfg.write_text(text[:cut] + "\n" + LOSSY + extra + "\n" + sweep)
    return cfg


def _cli(capsys, config, plan, fmu, out, *extra):
    code = main(["--config", str(config), "--plan", str(plan), "--fmu", str(fmu), "--out", str(out), "--quiet", *extra])
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def _read(path):
    return pd.read_csv(path, keep_default_na=False, na_values=[""])


@pytest.mark.parametrize("base", ["nominal", "lossy"])
def test_each_case_is_the_run_of_the_scenario_it_stands_for(tmp_path, synplan, fmu_paths, capsys, base):
    cfg = _config(tmp_path, sweep=SMALL_SWEEP.format(base=base), extra=BY_HAND[base])
    code, out, err = _cli(capsys, cfg, synplan, fmu_paths["cs"], tmp_path / "sweep", "--sweep")
    assert code == 0, err
    table = _read(tmp_path / "sweep" / "sweep.csv")
    assert list(table["case"]) == [f"{base} (base)", "wrist.Ks x 0.9", "m[3] x 1.05", "delay +1 tick"]
    md = (tmp_path / "sweep" / "sweep.md").read_text()
    for case, scenario in zip(table.itertuples(), (base, "h1", "h2", "h3")):
        code, _, err = _cli(capsys, cfg, synplan, fmu_paths["cs"], tmp_path / scenario, "--scenario", scenario)
        assert code == 0, err
        m = json.loads((tmp_path / scenario / "metrics.json").read_text())
        assert case.distance_m == pytest.approx(m["cosim_distance_m"], rel=1e-11, abs=0), (case.case, scenario)
        assert case.distance_error_pct == pytest.approx(100 * m["distance_error_rel"], rel=1e-9)
        assert case.passed == (checks(m) == []) and case.checks == "; ".join(checks(m))
        spans = [m["limit_violations"], m["after_release"]["limit_violations"]]
        assert set(m["limit_violations"]) <= set(LIMIT_KINDS)
        for k in LIMIT_KINDS:       # per kind: the samples over the limit and the peak use, both spans
            if k not in m["limit_violations"]:
                assert math.isnan(getattr(case, f"{k}_over")), k
                continue
            assert getattr(case, f"{k}_over") == sum(s[k]["count"] for s in spans), k
            uses = [c["use_of_limit"] for s in spans for c in (s[k].get("closest") or {}).values()]
            if uses:
                assert getattr(case, f"{k}_use_pct") == pytest.approx(100 * max(uses), rel=1e-9), k
        tracking = [*m["max_tracking_error_deg"].values(), *m["after_release"]["max_tracking_error_deg"].values(),
                    *(math.degrees(v) for v in m["max_motor_error_rad"].values())]
        assert case.max_tracking_error_deg == pytest.approx(max(tracking), rel=1e-9)
        if isinstance(case.parameter, str):     # the value the case's plant had: factor x the base's
            planned = m["plant_changed_by_scenario"][case.parameter]
            assert case.value == pytest.approx(planned[1])
        # its line in sweep.md, from the run's own metrics
        over = ", ".join(f"{k} {sum(s[k]['count'] for s in spans)}" for k in m["limit_violations"]
                         if sum(s[k]["count"] for s in spans)) or "0"
        verdict = "passed" if not checks(m) else "FAILED: "
        assert f"| {case.case} | {m['cosim_distance_m']:.4f} m | {100 * m['distance_error_rel']:+.3f} % | {verdict}" in md
        assert f"| {over} |" in md.split(f"| {case.case} |")[1].split("\n")[0], case.case
    # the errors move the landing, each its own way (a case that ran the base plant would not)
    assert table["distance_m"].nunique() == 4
    assert f"sweep of 4 cases -> {tmp_path / 'sweep'}/" in out
    assert f"**{int(table['passed'].sum())} of 4 cases pass the checks**" in md
    worst = table.loc[table["distance_error_pct"].abs().idxmax()]
    assert f"moved by at most {worst['distance_error_pct']:+.3f} % ({worst['case']})" in md
    # the largest move is by size: a shorter landing counts as much as a longer one
    from cosim.sweep import sweep_markdown

    short = table.copy()
    short.loc[2, "distance_error_pct"] = -50.0
    assert "moved by at most -50.000 % (m[3] x 1.05)" in sweep_markdown(short, load_config(cfg), "p", "f")


def test_the_sweep_base_is_the_run_scenario_or_the_command_lines(tmp_path, synplan, fmu_paths, capsys):
    # left out, the base is [run] scenario; --scenario names another
    cfg = _config(tmp_path, sweep='[sweep]\nfactors = { "wrist.Ks" = [0.9] }\n',
                  edit=lambda t: t.replace('scenario = "nominal"', 'scenario = "lossy"', 1))
    code, _, err = _cli(capsys, cfg, synplan, fmu_paths["cs"], tmp_path / "a", "--sweep")
    assert code == 0, err
    assert list(_read(tmp_path / "a" / "sweep.csv")["case"]) == ["lossy (base)", "wrist.Ks x 0.9"]
    code, _, err = _cli(capsys, cfg, synplan, fmu_paths["cs"], tmp_path / "b", "--sweep", "--scenario", "nominal")
    assert code == 0, err
    assert list(_read(tmp_path / "b" / "sweep.csv")["case"]) == ["nominal (base)", "wrist.Ks x 0.9"]


def test_a_case_that_fails_to_run_is_a_row_not_the_end_of_the_sweep(tmp_path, synplan, fmu_paths, capsys,
                                                                       monkeypatch):
    import cosim.sweep as sweep

    real_run = sweep.CosimSession.run

    def run(self):
        if self.config.scenario.extra_delay_ticks:
            raise RuntimeError("the FMU stopped")       # as a failed simulation would
        return real_run(self)

    monkeypatch.setattr(sweep.CosimSession, "run", run)
    code, out, err = _cli(capsys, _config(tmp_path), synplan, fmu_paths["cs"], tmp_path / "sweep", "--sweep")
    assert code == 0, err
    table = pd.read_csv(tmp_path / "sweep" / "sweep.csv", keep_default_na=False)
    assert list(table["error"]) == ["", "", "", "RuntimeError: the FMU stopped"]
    assert "1 failed to run" in out and "failed to run: RuntimeError: the FMU stopped" in out
    assert "| delay +1 tick | - | - | failed to run: RuntimeError: the FMU stopped |" in (
        tmp_path / "sweep" / "sweep.md").read_text()
    # the base failing to run: the table is written, and the exit says the sweep measured nothing
    code, out, err = _cli(capsys, _config(tmp_path, sweep=SMALL_SWEEP.format(base="lossy")), synplan,
                          fmu_paths["cs"], tmp_path / "sweep2", "--sweep")
    assert code == 3 and "the sweep's base, scenario 'lossy', failed to run" in err, err
    assert (tmp_path / "sweep2" / "sweep.csv").is_file()


def test_bad_input_in_a_later_case_stops_the_sweep_before_anything_is_written(tmp_path, synplan, fmu_paths, capsys,
                                                                              monkeypatch):
    import cosim.sweep as sweep

    real_run = sweep.CosimSession.run

    def run(self):
        if self.config.scenario.extra_delay_ticks:
            raise ConfigError("refused by the case")
        return real_run(self)

    monkeypatch.setattr(sweep.CosimSession, "run", run)
    code, _, err = _cli(capsys, _config(tmp_path), synplan, fmu_paths["cs"], tmp_path / "sweep", "--sweep")
    assert code == 2 and "refused by the case" in err and not (tmp_path / "sweep").exists()
    # a case's plant that no motor angle holds at the start is refused before any case runs
    runs = []
    monkeypatch.setattr(sweep.CosimSession, "run", lambda self: runs.append(self) or pytest.fail("a case ran"))
    code, _, err = _cli(capsys, _config(tmp_path, sweep='[sweep]\nfactors = { "wrist.Ks" = [0.1] }\n',
                                        extra='\n[scenarios.weak]\ndescription = "no spring"\n'
                                              'parameters = { "wrist.Ks" = 5e-9 }\n', name="weak.toml"),
                        synplan, fmu_paths["cs"], tmp_path / "sweep", "--sweep", "--scenario", "weak")
    assert code == 2 and not runs and not (tmp_path / "sweep").exists(), err
    assert '[sweep] factors "wrist.Ks" = 0.1 of [scenarios.weak]: the plan starts at rest' in err, err


@pytest.mark.parametrize("sweep, message", [
    ('[sweep]\nfactors = { "m[9]" = [1.05] }\n', "[sweep] factors names 'm[9]', not parameters of LWRPitch.LWR4PlusPitch"),
    ('[sweep]\nfactors = { "b1" = [1.1] }\n', '[sweep] factors "b1" scales a parameter that is 0 in the plant of '
                                            '[scenarios.nominal]'),
    ("", "--sweep needs a [sweep] table"),
])
def test_bad_sweep_input_writes_nothing_and_keeps_earlier_results(tmp_path, synplan, fmu_paths, capsys, sweep,
                                                                  message):
    out = tmp_path / "sweep"
    code, _, err = _cli(capsys, _config(tmp_path), synplan, fmu_paths["cs"], out, "--sweep")
    assert code == 0, err
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    bad = _config(tmp_path, sweep=sweep, name="bad.toml")
    code, _, err = _cli(capsys, bad, synplan, fmu_paths["cs"], out, "--sweep")
    assert code == 2 and message in err, err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    code, _, err = _cli(capsys, bad, synplan, fmu_paths["cs"], tmp_path / "new", "--sweep")
    assert code == 2 and not (tmp_path / "new").exists()


def test_a_factor_outside_the_declared_range_is_refused_before_any_case_runs(tmp_path, synplan, fmu_paths, capsys,
                                                                            monkeypatch):
    # the default model declares only min = 0, which the factor bounds keep; a model's max is checked the same way,
    # on the base's plant (here lossy's m[3], 1.02 x the plan's) and for every factor of a list
    import cosim.sweep as sweep
    from model.plant import Plant

    real = Plant.out_of_range
    m3 = json.loads((synplan / "plan.json").read_text())["parameters"].get("m[3]", 1.802)
    flagged = 1.02 * 1.05 * m3
    monkeypatch.setattr(Plant, "out_of_range", lambda self, values: (
        [f"m[3] = {values['m[3]']:g} kg is outside its declared range [0, 1.9]"]
        if abs(values.get("m[3]", 0) - flagged) < 1e-12 else real(self, values)))
    runs = []
    monkeypatch.setattr(sweep.CosimSession, "run", lambda self: runs.append(self) or pytest.fail("a case ran"))
    cfg = _config(tmp_path, sweep='[sweep]\nbase = "lossy"\nfactors = { "m[3]" = [0.95, 1.05] }\n')
    code, _, err = _cli(capsys, cfg, synplan, fmu_paths["cs"], tmp_path / "sweep", "--sweep")
    assert code == 2 and "[sweep] factors leave the declared range" in err and f"m[3] = {flagged:g} kg" in err, err
    assert not runs and not (tmp_path / "sweep").exists()


def test_what_a_sweep_cannot_do_is_refused_or_said(tmp_path, synplan, fmu_paths, capsys):
    code, _, err = _cli(capsys, _config(tmp_path), synplan, fmu_paths["cs"], tmp_path / "sweep", "--sweep",
                        "--can-log", str(tmp_path / "can.blf"))
    assert code == 2 and "a sweep runs many" in err and not (tmp_path / "sweep").exists()
    code, _, err = _cli(capsys, _config(tmp_path), synplan, fmu_paths["cs"], tmp_path / "sweep", "--sweep",
                        "--transport", f"replay:{tmp_path / 'can.blf'}")
    assert code == 2 and "a sweep cannot replay a bus log" in err and not (tmp_path / "sweep").exists()
    # a [bus] log is not written by a sweep (each case would overwrite it), and the sweep says so
    log = tmp_path / "logs" / "bus.blf"
    cfg = _config(tmp_path, sweep='[sweep]\nextra_delay_ticks = [1]\n', name="bus.toml",
                  edit=lambda t: t.replace("\n[scenarios.nominal]", f'\n[bus]\nkind = "virtual"\nlog = "{log}"\n'
                                                                     "\n[scenarios.nominal]", 1))
    code, _, err = _cli(capsys, cfg, synplan, fmu_paths["cs"], tmp_path / "sweep", "--sweep")
    assert code == 0 and "bus.toml [bus] log is not written by a sweep" in err, err
    assert not log.exists()


@pytest.mark.parametrize("sweep, field", [
    ('[sweep]\nfactors = { "m[1]" = [0] }\n', 'factors "m[1]"[0] = 0 must be >= 0.1'),
    ('[sweep]\nfactors = { "m[1]" = [1.05, 100] }\n', 'factors "m[1]"[1] = 100 must be >= 0.1 and <= 10.0'),
    ('[sweep]\nfactors = { "m[1]" = [nan] }\n', 'factors "m[1]"[0] must be a finite number'),
    ('[sweep]\nfactors = { "m[1]" = [] }\n', 'factors "m[1]" must be a non-empty list'),
    ('[sweep]\nfactors = { "m[1]" = 1.05 }\n', 'factors "m[1]" must be a non-empty list'),
    ('[sweep]\nfactors = { "m[1]" = [1.05, 1.05] }\n', 'factors "m[1]" = [1.05, 1.05]: 1.05 is given twice'),
    ('[sweep]\nfactors = { "m[1]" = [1.0] }\n', 'factors "m[1]" = [1.0]: 1 is the base itself'),
    ('[sweep]\nfactors = [1.05]\n', "[sweep] factors must be a table"),
    ('[sweep]\nextra_delay_ticks = [0]\n', "extra_delay_ticks[0] = 0 must be >= 1"),
    ('[sweep]\nextra_delay_ticks = [1, 1]\n', "extra_delay_ticks = [1, 1] gives a delay twice"),
    ('[sweep]\nbase = "lossy"\nextra_delay_ticks = [100]\n', "extra_delay_ticks 100 with the 1 of [scenarios.lossy] "
                                                             "is more than 100 ticks"),
    ('[sweep]\nextra_delay_ticks = 1\n', "extra_delay_ticks must be a list"),
    ('[sweep]\nbase = "windy"\nextra_delay_ticks = [1]\n', "[sweep] base must name a [scenarios.<name>] table, got 'windy'"),
    ('[sweep]\nbase = "nominal"\n', "[sweep] has no case"),
    ('[sweep]\nfactor = { "m[1]" = [1.05] }\n', "factors"),
])
def test_a_malformed_sweep_table_names_its_field(tmp_path, sweep, field):
    # refused when the config is read, as a bad scenario is, whether or not --sweep is given
    with pytest.raises(ConfigError) as err:
        load_config(_config(tmp_path, sweep=sweep))
    assert field in str(err.value) and "sweep.toml" in str(err.value), str(err.value)


def test_the_default_configs_sweeps_are_valid():
    from model import load_plant

    for name, model in (("default.toml", "LWRPitch.LWR4PlusPitch"), ("twolink_elbow.toml", "LWRPitch.TwoLinkElasticElbow")):
        cfg = load_config(ROOT / "cosim" / "configs" / name)
        spec = cfg.sweep
        assert spec is not None and spec.base == "nominal" and spec.extra_delay_ticks == [1]
        assert all(fs in ([0.95, 1.05], [0.9, 1.1]) for fs in spec.factors.values())
        assert set(spec.factors) <= set(load_plant(model).parameter_names), name


def test_bus_faults_without_a_bus_are_warned_of_by_a_run_and_by_a_sweep(tmp_path, synplan, fmu_paths, capsys):
    # a scenario's bus_faults act on a CAN transport only: with direct calls a run and a sweep say they are dropped
    cfg = _config(tmp_path, sweep='[sweep]\nbase = "faulty"\nextra_delay_ticks = [1]\n',
                  extra='\n[scenarios.faulty]\ndescription = "lossy bus"\nbus_faults = { drop_rate = 0.01 }\n')
    said = "cosim: warning: scenario 'faulty' has bus_faults, which need a CAN transport"
    code, _, err = _cli(capsys, cfg, synplan, fmu_paths["cs"], tmp_path / "run", "--scenario", "faulty")
    assert code == 0 and said in err, err
    code, _, err = _cli(capsys, cfg, synplan, fmu_paths["cs"], tmp_path / "sweep", "--sweep")
    assert code == 0 and said in err, err
