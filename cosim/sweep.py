"""How far a model error moves the pitch: the plan co-simulated under one error at a time (`python -m cosim --sweep`).

A plan uses its limits to the last percent (the longest pitch), so a robot that is not quite the model may exceed
them. The sweep answers, before a real arm moves, which model errors the plan tolerates: it runs the config's
[sweep] `base` scenario, then one case per entry of the [sweep] table (cosim/configs/default.toml documents it):
- `factors = { "<plant parameter>" = [f1, f2, ...] }`: the run's plant with that parameter at f x its value in the
  base scenario (the plan, its controller and its feed-forward unchanged: the robot differs from the model);
- `extra_delay_ticks = [d1, ...]`: d ticks of command delay more than the base's, which the controller does not
  know of.

Input: a CosimConfig with a [sweep] (cosim/config.py SweepSpec), the plan folder and the FMU, as for one run.
Output: `sweep_table` -> pandas DataFrame, one row per case (what it changes and the parameter's value in its
plant; the landing; the checks of report.py; per limit kind the samples over it and the peak use of it, before and
after the release together; the largest tracking error; `error`, a failed run's message);
`write_sweep` writes sweep.csv and sweep.md atomically (atomicdir). A case whose simulation fails is a row with its
error; bad input (a parameter the plant lacks, a factor that leaves its declared range, a plan or FMU refused)
stops the sweep before anything is written.
"""
from __future__ import annotations

import dataclasses
import math
import sys
from pathlib import Path

import pandas as pd

from atomicdir import atomic_directory

from .config import CosimConfig, Scenario
from .report import checks
from .run import CosimError, CosimSession

SWEEP_FILES = ("sweep.csv", "sweep.md")
LIMIT_KINDS = ("position", "velocity", "torque", "torque_rate", "motor_position", "motor_velocity", "height")


@dataclasses.dataclass
class SweepCase:
    label: str              # what the case changes, e.g. "m[1] x 0.95"
    scenario: Scenario
    parameter: str = ""     # the plant parameter scaled ("" for the base and the delay cases)
    factor: float = math.nan
    extra_delay_ticks: int = 0      # added to the base scenario's


def sweep_cases(cfg: CosimConfig) -> list[SweepCase]:
    """The base scenario, then one case per factor of each parameter, then one per added delay ([sweep] order)."""
    spec = cfg.sweep
    if spec is None:
        raise CosimError(f"{cfg.path}: --sweep needs a [sweep] table (its cases: factors of plant parameters, "
                         f"extra_delay_ticks); cosim/configs/default.toml has one to copy")
    base = _scenario_named(cfg, spec.base)
    cases = [SweepCase(f"{base.name} (base)", base)]
    for name, factors in spec.factors.items():
        for f in factors:
            mismatch = {**base.mismatch, name: base.mismatch.get(name, 1.0) * f}
            sc = dataclasses.replace(base, name=f"{base.name}, {name} x {f:g}", mismatch=mismatch,
                                     table=f'sweep] factors "{name}" = {f:g} of [{base.table}')
            cases.append(SweepCase(f"{name} x {f:g}", sc, parameter=name, factor=f))
    for d in spec.extra_delay_ticks:
        sc = dataclasses.replace(base, name=f"{base.name}, delay +{d}", extra_delay_ticks=base.extra_delay_ticks + d,
                                 table=f"sweep] extra_delay_ticks {d} of [{base.table}")
        cases.append(SweepCase(f"delay +{d} tick{'s' if d > 1 else ''}", sc, extra_delay_ticks=d))
    return cases


def _scenario_named(cfg: CosimConfig, name: str) -> Scenario:
    from .config import load_config

    return cfg.scenario if cfg.scenario.name == name else load_config(cfg.path, scenario=name).scenario


def _check_factors(cfg: CosimConfig, session: CosimSession) -> None:
    """Every [sweep] factors name is a parameter of the plant, and each factor keeps it within its declared range:
    named here with the [sweep] field, before any case runs (the run's own messages name a scenario table)."""
    plant, spec = session.plant, cfg.sweep
    unknown = [n for n in spec.factors if n not in session.parameter_defaults]
    if unknown:
        raise CosimError(f"{cfg.path}: [sweep] factors names {', '.join(unknown)}, not parameters of {plant.name} "
                         f"(its parameters: {', '.join(plant.parameter_names)})")
    values = {**session.parameter_defaults, **session.plant_parameters()}     # the base scenario's plant
    bad = [p for n, fs in spec.factors.items() for f in fs for p in plant.out_of_range({n: f * values[n]})]
    if bad:
        raise CosimError(f"{cfg.path}: [sweep] factors leave the declared range of {plant.name}'s Modelica source: "
                         f"{'; '.join(bad)}")


def _row(case: SweepCase, metrics: dict | None, error: str = "") -> dict:
    row = {"case": case.label, "parameter": case.parameter, "factor": case.factor,
           # the parameter's value in the case's plant, as the run set it (metrics.json plant_parameters)
           "value": (metrics or {}).get("plant_parameters", {}).get(case.parameter, math.nan),
           "extra_delay_ticks": case.extra_delay_ticks}
    if metrics is None:
        return {**row, "distance_m": math.nan, "distance_error_pct": math.nan, "passed": False, "checks": "",
                "max_tracking_error_deg": math.nan, **{f"{k}_over": math.nan for k in LIMIT_KINDS},
                **{f"{k}_use_pct": math.nan for k in LIMIT_KINDS}, "error": error}
    spans = [metrics["limit_violations"]] + ([metrics["after_release"]["limit_violations"]]
                                             if metrics.get("after_release") else [])
    tracking = list(metrics["max_tracking_error_deg"].values()) + list(
        (metrics.get("after_release") or {}).get("max_tracking_error_deg", {}).values())
    failed = checks(metrics)
    row.update(distance_m=metrics["cosim_distance_m"], distance_error_pct=100 * metrics["distance_error_rel"],
               passed=not failed, checks="; ".join(failed), max_tracking_error_deg=max(tracking, default=0.0))
    for k in LIMIT_KINDS:
        found = [s[k] for s in spans if k in s]
        row[f"{k}_over"] = sum(v["count"] for v in found) if found else math.nan
        uses = [c["use_of_limit"] for v in found for c in (v.get("closest") or {}).values()]
        row[f"{k}_use_pct"] = 100 * max(uses) if uses else math.nan
    row["error"] = error
    return row


def sweep_table(cfg: CosimConfig, plan_dir, fmu_path, modelica_dir=None, bad_input: tuple = (),
                can_log=None) -> pd.DataFrame:
    """Run every case of `sweep_cases(cfg)` (one CosimSession each, so that each is checked as a run is) and
    tabulate it. An exception of `bad_input` (the CLI's: a config, plan or FMU refused) stops the sweep; any other
    failure of a case's run is its row's `error`."""
    cases = sweep_cases(cfg)
    rows = []
    for i, case in enumerate(cases):
        session = CosimSession(dataclasses.replace(cfg, scenario=case.scenario), plan_dir, fmu_path,
                               modelica_dir=modelica_dir)
        try:
            if i == 0:
                _check_factors(cfg, session)
            session.can_log = can_log if i == 0 else None
            try:
                metrics, error = session.run().metrics, ""
            except bad_input:
                raise
            except Exception as exc:    # noqa: BLE001 - the case's simulation failed: its finding, in its row
                metrics, error = None, f"{type(exc).__name__}: {exc}"
        finally:
            session.close()
        rows.append(_row(case, metrics, error))
        if cfg.progress:
            r = rows[-1]
            what = (f"failed: {error}" if error else f"{r['distance_m']:.4f} m ({r['distance_error_pct']:+.3f} %), "
                    f"{'passed' if r['passed'] else 'FAILED the checks'}")
            print(f"cosim: sweep {i + 1}/{len(cases)} {case.label}: {what}", file=sys.stderr, flush=True)
    return pd.DataFrame(rows)


# what each of report.checks' sentences is about, for sweep.md's short "checks" cell
_CHECK_TAGS = (("the landing", "landing"), ("the ball holder", "floor"), ("the arm comes back", "ball"),
               ("samples over", "limits"), ("more than", "tracking"))


def _checks_text(r) -> str:
    if r["passed"]:
        return "passed"
    tags = [tag for start, tag in _CHECK_TAGS if any(c.startswith(start) for c in r["checks"].split("; "))]
    return "FAILED: " + ", ".join(dict.fromkeys(tags))


def _over_text(r) -> str:
    over = [f"{k} {int(r[f'{k}_over'])}" for k in LIMIT_KINDS if r[f"{k}_over"] == r[f"{k}_over"] and r[f"{k}_over"]]
    return ", ".join(over) or "0"


def _use_text(r) -> str:
    # the kinds a pitch runs close to (positions and torques stay far from theirs in the default plan)
    return ", ".join(f"{k} {r[f'{k}_use_pct']:.1f} %" for k in ("velocity", "torque_rate", "motor_velocity")
                     if r[f"{k}_use_pct"] == r[f"{k}_use_pct"])


def sweep_markdown(table: pd.DataFrame, cfg: CosimConfig, plan_dir, fmu_path) -> str:
    """sweep.md: what was run, how many cases passed the run's checks, and one line per case."""
    ran = table[table["error"] == ""]
    lines = [f"# Sweep of model errors: scenario `{cfg.sweep.base}` and one change at a time", "",
             f"Plan `{plan_dir}`, FMU `{fmu_path}`, config `{cfg.path}` [sweep]. Each case runs the plan, its "
             "controller and its feed-forward unchanged on a plant that differs from the model in one parameter "
             "(factor x its value in the base scenario) or in its command delay (ticks the controller does not "
             "know of). The checks are a run's (report.md): the landing within 1 % of the planned distance, no "
             "limit exceeded before or after the release, every joint and motor within 1 deg of its reference.", "",
             f"**{int(ran['passed'].sum())} of {len(table)} cases pass the checks**"
             + (f"; {len(table) - len(ran)} failed to run" if len(ran) < len(table) else "") + ".", ""]
    if len(ran):
        worst = ran.loc[ran["distance_error_pct"].abs().idxmax()]
        lines += [f"- The landing moved by at most {worst['distance_error_pct']:+.3f} % ({worst['case']}).", ""]
    lines += ["| case | landing | vs planned | checks | samples over a limit | peak use of the limit | max tracking "
              "error |", "|---|---|---|---|---|---|---|"]
    for _, r in table.iterrows():
        if r["error"]:
            lines.append(f"| {r['case']} | - | - | failed to run: {r['error']} | - | - | - |")
            continue
        lines.append(f"| {r['case']} | {r['distance_m']:.4f} m | {r['distance_error_pct']:+.3f} % | "
                     f"{_checks_text(r)} | {_over_text(r)} | {_use_text(r)} | "
                     f"{r['max_tracking_error_deg']:.3f} deg |")
    lines += ["", "Samples over a limit and the peak use of it (100 % at the limit) count the run up to the release "
              "and after it; the tracking error is the largest of any joint or motor from its reference. A failed "
              "check: the landing more than 1 % off, the ball holder below the floor at the release, the arm back "
              "within a ball radius of the ball after it left, a limit exceeded, or tracking beyond 1 deg. Data: `sweep.csv` (every column of every case; `checks` in "
              "full).", ""]
    return "\n".join(lines)


def write_sweep(table: pd.DataFrame, cfg: CosimConfig, out_dir, plan_dir, fmu_path) -> Path:
    out_dir = Path(out_dir)
    with atomic_directory(out_dir, SWEEP_FILES) as tmp:
        table.to_csv(tmp / "sweep.csv", index=False, float_format="%.10g")
        (tmp / "sweep.md").write_text(sweep_markdown(table, cfg, plan_dir, fmu_path))
    return out_dir
