"""`python -m cosim --sweep` (cosim/sweep.py): the plan under one model error at a time.

Each case must be the run of the scenario it stands for (checked against that scenario written by hand), the
table must say what each run found, and bad input must stop the sweep before anything is written. On the synthetic
plan (tests/test_cosim_support.py) and the project's CS FMU (the session fixture `fmu_paths`).
"""
from __future__ import annotations

import json

import pandas as pd
import pytest

from cosim.cli import main
from cosim.config import ConfigError, load_config
from test_cosim_support import ROOT, synthetic_plan_dir

CONFIG = ROOT / "cosim" / "configs" / "default.toml"
SMALL_SWEEP = '[sweep]\nbase = "nominal"\nfactors = { "wrist.Ks" = [0.9], "m[3]" = [1.05] }\nextra_delay_ticks = [1]\n'
# the same cases written as scenarios of their own
BY_HAND = ('\n[scenarios.ks_low]\ndescription = "Ks x 0.9"\nmismatch = { "wrist.Ks" = 0.9 }\n'
           '\n[scenarios.m3_high]\ndescription = "m[3] x 1.05"\nmismatch = { "m[3]" = 1.05 }\n'
           '\n[scenarios.delayed]\ndescription = "one tick late"\nextra_delay_ticks = 1\n')


@pytest.fixture(scope="module")
def synplan():
    return synthetic_plan_dir()


def _config(tmp_path, sweep: str = SMALL_SWEEP, extra: str = "", name: str = "sweep.toml"):
    text = CONFIG.read_text()
    cut = text.index("\n[sweep]")      # the default's sweep replaced by the test's
    cfg = tmp_path / name
    cfg.write_text(text[:cut] + "\n" + extra + "\n" + sweep)
    return cfg


def _cli(capsys, config, plan, fmu, out, *extra):
    code = main(["--config", str(config), "--plan", str(plan), "--fmu", str(fmu), "--out", str(out), "--quiet", *extra])
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def test_each_case_is_the_run_of_the_scenario_it_stands_for(tmp_path, synplan, fmu_paths, capsys):
    cfg = _config(tmp_path, extra=BY_HAND)
    code, out, err = _cli(capsys, cfg, synplan, fmu_paths["cs"], tmp_path / "sweep", "--sweep")
    assert code == 0, err
    table = pd.read_csv(tmp_path / "sweep" / "sweep.csv", keep_default_na=False, na_values=[""])
    assert list(table["case"]) == ["nominal (base)", "wrist.Ks x 0.9", "m[3] x 1.05", "delay +1 tick"]
    for case, scenario in zip(table.itertuples(), ("nominal", "ks_low", "m3_high", "delayed")):
        code, _, err = _cli(capsys, cfg, synplan, fmu_paths["cs"], tmp_path / scenario, "--scenario", scenario)
        assert code == 0, err
        m = json.loads((tmp_path / scenario / "metrics.json").read_text())
        assert case.distance_m == pytest.approx(m["cosim_distance_m"], rel=1e-9, abs=0), (case.case, scenario)
        over = sum(v["count"] for v in m["limit_violations"].values()) + sum(
            v["count"] for v in m["after_release"]["limit_violations"].values())
        counts = [getattr(case, f"{k}_over") for k in m["limit_violations"]]     # a kind the run lacks: NaN
        assert sum(counts) == over
        if isinstance(case.parameter, str):     # the value the case's plant had: factor x the plan's
            planned = m["plant_changed_by_scenario"][case.parameter]
            assert case.value == pytest.approx(planned[1]) and planned[1] == pytest.approx(case.factor * planned[0])
    # the errors move the landing, each its own way (a case that ran the base plant would not)
    assert table["distance_m"].nunique() == 4
    assert f"sweep of 4 cases -> {tmp_path / 'sweep'}/" in out
    md = (tmp_path / "sweep" / "sweep.md").read_text()
    assert f"**{int(table['passed'].sum())} of 4 cases pass the checks**" in md
    assert all(f"| {c} |" in md for c in table["case"])


def test_the_sweep_base_and_scenario(tmp_path, synplan, fmu_paths, capsys):
    # --scenario names the base; a case's factor multiplies the base's own mismatch of that parameter
    cfg = _config(tmp_path, sweep='[sweep]\nfactors = { "wrist.Ks" = [0.9] }\n',
                  extra='\n[scenarios.soft]\ndescription = "Ks x 0.8"\nmismatch = { "wrist.Ks" = 0.8 }\n'
                        '\n[scenarios.softer]\ndescription = "Ks x 0.72"\nmismatch = { "wrist.Ks" = 0.72 }\n')
    code, _, err = _cli(capsys, cfg, synplan, fmu_paths["cs"], tmp_path / "sweep", "--sweep", "--scenario", "soft")
    assert code == 0, err
    table = pd.read_csv(tmp_path / "sweep" / "sweep.csv")
    assert list(table["case"]) == ["soft (base)", "wrist.Ks x 0.9"]
    code, _, err = _cli(capsys, cfg, synplan, fmu_paths["cs"], tmp_path / "softer", "--scenario", "softer")
    m = json.loads((tmp_path / "softer" / "metrics.json").read_text())
    assert table["distance_m"][1] == pytest.approx(m["cosim_distance_m"], rel=1e-9, abs=0)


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


@pytest.mark.parametrize("sweep, message", [
    ('[sweep]\nfactors = { "m[9]" = [1.05] }\n', '[sweep] factors names m[9], not parameters of LWRPitch.LWR4PlusPitch'),
    ("", "--sweep needs a [sweep] table"),
])
def test_bad_sweep_input_writes_nothing_and_keeps_earlier_results(tmp_path, synplan, fmu_paths, capsys, sweep,
                                                                  message):
    out = tmp_path / "sweep"
    code, _, err = _cli(capsys, _config(tmp_path), synplan, fmu_paths["cs"], out, "--sweep")
    assert code == 0, err
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    code, _, err = _cli(capsys, _config(tmp_path, sweep=sweep, name="bad.toml"), synplan, fmu_paths["cs"], out,
                        "--sweep")
    assert code == 2 and message in err, err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    code, _, err = _cli(capsys, _config(tmp_path, sweep=sweep, name="bad.toml"), synplan, fmu_paths["cs"],
                        tmp_path / "new", "--sweep")
    assert code == 2 and not (tmp_path / "new").exists()


def test_a_factor_outside_the_declared_range_is_refused_before_any_case_runs(tmp_path, synplan, fmu_paths, capsys,
                                                                            monkeypatch):
    # the default model declares only min = 0, which the factor bounds keep; a model's max is checked the same way
    import cosim.sweep as sweep
    from model.plant import Plant

    real = Plant.out_of_range
    m3 = json.loads((synplan / "plan.json").read_text())["parameters"].get("m[3]", 1.802)
    # the sweep's case alone (the plant record's probe moves every parameter too)
    monkeypatch.setattr(Plant, "out_of_range", lambda self, values: (
        [f"m[3] = {values['m[3]']:g} kg is outside its declared range [0, 1.85]"]
        if abs(values.get("m[3]", 0) - 1.05 * m3) < 1e-12 else real(self, values)))
    runs = []
    monkeypatch.setattr(sweep.CosimSession, "run", lambda self: runs.append(self) or pytest.fail("a case ran"))
    code, _, err = _cli(capsys, _config(tmp_path), synplan, fmu_paths["cs"], tmp_path / "sweep", "--sweep")
    assert code == 2 and "[sweep] factors leave the declared range" in err and "m[3] = 1.8921 kg" in err, err
    assert not runs and not (tmp_path / "sweep").exists()


def test_a_sweep_logs_no_bus_traffic(tmp_path, synplan, fmu_paths, capsys):
    code, _, err = _cli(capsys, _config(tmp_path), synplan, fmu_paths["cs"], tmp_path / "sweep", "--sweep",
                        "--can-log", str(tmp_path / "can.blf"))
    assert code == 2 and "a sweep runs many" in err and not (tmp_path / "sweep").exists()


@pytest.mark.parametrize("sweep, field", [
    ('[sweep]\nfactors = { "m[1]" = [0] }\n', 'factors "m[1]"[0] = 0 must be >= 0.1'),
    ('[sweep]\nfactors = { "m[1]" = [1.05, 100] }\n', 'factors "m[1]"[1] = 100 must be >= 0.1 and <= 10.0'),
    ('[sweep]\nfactors = { "m[1]" = [nan] }\n', 'factors "m[1]"[0] must be a finite number'),
    ('[sweep]\nfactors = { "m[1]" = [] }\n', 'factors "m[1]" must be a non-empty list'),
    ('[sweep]\nfactors = { "m[1]" = 1.05 }\n', 'factors "m[1]" must be a non-empty list'),
    ('[sweep]\nfactors = [1.05]\n', "[sweep] factors must be a table"),
    ('[sweep]\nextra_delay_ticks = [0]\n', "extra_delay_ticks[0] = 0 must be >= 1"),
    ('[sweep]\nextra_delay_ticks = 1\n', "extra_delay_ticks must be a list"),
    ('[sweep]\nbase = "windy"\nextra_delay_ticks = [1]\n', "[sweep] base must name a [scenarios.<name>] table, got 'windy'"),
    ('[sweep]\nbase = "nominal"\n', "[sweep] has no case"),
    ('[sweep]\nfactor = { "m[1]" = [1.05] }\n', "factor"),
])
def test_a_malformed_sweep_table_names_its_field(tmp_path, sweep, field):
    # refused when the config is read, as a bad scenario is, whether or not --sweep is given
    with pytest.raises(ConfigError) as err:
        load_config(_config(tmp_path, sweep=sweep))
    assert field in str(err.value) and "sweep.toml" in str(err.value), str(err.value)


def test_the_default_configs_sweeps_are_valid():
    for name in ("default.toml", "twolink_elbow.toml"):
        spec = load_config(ROOT / "cosim" / "configs" / name).sweep
        assert spec is not None and spec.base == "nominal" and spec.extra_delay_ticks == [1]
        assert all(fs in ([0.95, 1.05], [0.9, 1.1]) for fs in spec.factors.values())
