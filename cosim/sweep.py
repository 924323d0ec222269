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
plant; the landing; the checks of report.py and what they are about; per limit kind the samples over it and the
peak use of it, before and after the release together; the largest tracking error of a joint or motor; why the time
after the release ended early, if it did; `error`, a failed run's message); `write_sweep` writes sweep.csv and
sweep.md atomically (atomicdir). Every case's session is made and its plant checked before any case runs, so that
bad input (a parameter the plant lacks or whose base value is 0, a factor that leaves its declared range, a plan or
FMU refused) stops the sweep before anything is written; a case whose simulation fails is a row with its error.
"""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pandas as pd

from atomicdir import atomic_directory

from .config import CosimConfig, Scenario
from .metrics import LIMIT_KINDS
from .report import DISTANCE_CHECK_REL, TRACKING_CHECK_DEG, failed_checks, tracking_spans, violation_spans
from .run import CosimError, CosimSession

SWEEP_FILES = ("sweep.csv", "sweep.md")
NEAR_LIMIT = 0.95       # sweep.md shows the use of each limit kind a case exceeds or comes this close to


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
    base = cfg.scenario_defs[spec.base]
    cases = [SweepCase(f"{base.name} (base)", base)]
    for name, factors in spec.factors.items():
        for f in factors:
            mismatch = {**base.mismatch, name: base.mismatch.get(name, 1.0) * f}
            sc = dataclasses.replace(base, name=f"{base.name}, {name} x {f:g}", mismatch=mismatch,
                                     table=f'[sweep] factors "{name}" = {f:g} of {base.table}')
            cases.append(SweepCase(f"{name} x {f:g}", sc, parameter=name, factor=f))
    for d in spec.extra_delay_ticks:
        sc = dataclasses.replace(base, name=f"{base.name}, delay +{d}", extra_delay_ticks=base.extra_delay_ticks + d,
                                 table=f"[sweep] extra_delay_ticks {d} of {base.table}")
        cases.append(SweepCase(f"delay +{d} tick{'s' if d > 1 else ''}", sc, extra_delay_ticks=d))
    return cases


def _check_factors(cfg: CosimConfig, session: CosimSession) -> None:
    """Every [sweep] factors name is a parameter of the plant, not 0 in the base scenario's plant (a factor of 0 is
    0: the case would run the base again and pass for a tolerated error), and each factor keeps it within its
    declared range: named here with the [sweep] field, before any case runs."""
    plant, spec = session.plant, cfg.sweep
    unknown = [n for n in spec.factors if n not in session.parameter_defaults]
    if unknown:
        raise CosimError(f"{cfg.path}: [sweep] factors names {', '.join(map(repr, unknown))}, not parameters of "
                         f"{plant.name} (its parameters: {', '.join(plant.parameter_names)})")
    values = {**session.parameter_defaults, **session.plant_parameters()}     # the base scenario's plant
    zero = [n for n in spec.factors if values[n] == 0.0]
    if zero:
        raise CosimError(f"{cfg.path}: [sweep] factors \"{zero[0]}\" scales a parameter that is 0 in the plant of "
                         f"{cfg.scenario_defs[spec.base].table}, which no factor changes: set its value in a scenario "
                         "of its own (parameters = {...}) and sweep from there")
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
        return {**row, "distance_m": math.nan, "distance_error_pct": math.nan, "passed": False, "failed": "",
                "checks": "", "max_tracking_error_deg": math.nan, **{f"{k}_over": math.nan for k in LIMIT_KINDS},
                **{f"{k}_use_pct": math.nan for k in LIMIT_KINDS}, "stopped_early": "", "error": error}
    failed = failed_checks(metrics)
    tracking = [v for _, errors in tracking_spans(metrics) for v in errors.values()]
    row.update(distance_m=metrics["cosim_distance_m"], distance_error_pct=100 * metrics["distance_error_rel"],
               passed=not failed, failed=", ".join(dict.fromkeys(kind for kind, _ in failed)),
               checks="; ".join(text for _, text in failed), max_tracking_error_deg=max(tracking, default=0.0))
    spans = [viol for _, viol in violation_spans(metrics)]
    for k in LIMIT_KINDS:
        found = [s[k] for s in spans if k in s]
        row[f"{k}_over"] = sum(v["count"] for v in found) if found else math.nan
        uses = [c["use_of_limit"] for v in found for c in (v.get("closest") or {}).values()]
        row[f"{k}_use_pct"] = 100 * max(uses) if uses else math.nan
    row["stopped_early"] = metrics.get("stopped_early") or ""
    row["error"] = error
    return row


def sweep_table(cfg: CosimConfig, plan_dir, fmu_path, modelica_dir=None, bad_input: tuple = (),
                progress=None) -> pd.DataFrame:
    """Run every case of `sweep_cases(cfg)` (one CosimSession each, so that each is checked as a run is) and
    tabulate it. Before any case runs, every case's session is made and its plant and start checked; an exception
    of `bad_input` (the CLI's: a config, plan or FMU refused) stops the sweep then, or wherever a run raises one;
    any other failure of a case's run is its row's `error`. `progress(i, n, case, row)` after each case."""
    cases = sweep_cases(cfg)

    def session_of(case):
        return CosimSession(dataclasses.replace(cfg, scenario=case.scenario), plan_dir, fmu_path,
                            modelica_dir=modelica_dir)

    for i, case in enumerate(cases):
        session = session_of(case)
        try:
            if i == 0:
                _check_factors(cfg, session)
            session.start_state(session.plant_parameters())     # the checks a run makes of its plant first
        finally:
            session.close()
    rows = []
    for i, case in enumerate(cases):
        session = session_of(case)
        try:
            metrics, error = session.run().metrics, ""
        except bad_input:
            raise
        except Exception as exc:    # noqa: BLE001 - the case's simulation failed: its finding, in its row
            metrics, error = None, f"{type(exc).__name__}: {exc}"
        finally:
            session.close()
        rows.append(_row(case, metrics, error))
        if progress is not None:
            progress(i, len(cases), case, rows[-1])
    return pd.DataFrame(rows)


def _over_text(r) -> str:
    over = [f"{k} {int(r[f'{k}_over'])}" for k in LIMIT_KINDS if pd.notna(r[f"{k}_over"]) and r[f"{k}_over"]]
    return ", ".join(over) or "0"


def _use_text(r) -> str:
    """The peak use of each limit kind the case exceeded or came within NEAR_LIMIT of (a one-sided limit, the floor
    clearance, has no use: its samples over are in the column before)."""
    near = [f"{k} {r[f'{k}_use_pct']:.1f} %" for k in LIMIT_KINDS
            if pd.notna(r[f"{k}_use_pct"]) and r[f"{k}_use_pct"] >= 100 * NEAR_LIMIT]
    return ", ".join(near) or f"all below {100 * NEAR_LIMIT:g} %"


def sweep_markdown(table: pd.DataFrame, cfg: CosimConfig, plan_dir, fmu_path, run_setting: str = "") -> str:
    """sweep.md: what was run, how many cases passed the run's checks, and one line per case."""
    table = table.assign(error=table["error"].astype(object).fillna(""),
                         stopped_early=table["stopped_early"].astype(object).fillna(""))
    ran = table[table["error"] == ""]
    tol, deg = f"{100 * DISTANCE_CHECK_REL:g} %", f"{TRACKING_CHECK_DEG:g} deg"
    lines = [f"# Sweep of model errors: scenario `{cfg.sweep.base}` and one change at a time", "",
             f"Plan `{plan_dir}`, FMU `{fmu_path}`{f' ({run_setting})' if run_setting else ''}, config `{cfg.path}` "
             "[sweep]. Each case runs the plan, its controller and its feed-forward unchanged on a plant that differs "
             "from the model in one parameter (factor x its value in the base scenario) or in its command delay "
             "(ticks the controller does not know of). The checks are a run's (report.md): the landing within "
             f"{tol} of the planned distance, no limit exceeded before or after the release, every joint and motor "
             f"within {deg} of its reference, the arm not back to the ball once it left, and the time after the release "
             "simulated to its end.", "",
             f"**{int(ran['passed'].sum())} of {len(table)} cases pass the checks**"
             + (f"; {len(table) - len(ran)} failed to run" if len(ran) < len(table) else "") + ".", ""]
    if len(ran):
        worst = ran.loc[ran["distance_error_pct"].abs().idxmax()]
        lines += [f"- The landing moved by at most {worst['distance_error_pct']:+.3f} % ({worst['case']}).", ""]
    lines += ["| case | landing | vs planned | checks | samples over a limit | peak use of a limit (those at "
              f"{100 * NEAR_LIMIT:g} % or more) | max tracking error |", "|---|---|---|---|---|---|---|"]
    for _, r in table.iterrows():
        if r["error"]:
            lines.append(f"| {r['case']} | - | - | failed to run: {r['error']} | - | - | - |")
            continue
        verdict = "passed" if r["passed"] else f"FAILED: {r['failed']}"
        if r["stopped_early"]:
            verdict += " (the time after the release ended early)"
        lines.append(f"| {r['case']} | {r['distance_m']:.4f} m | {r['distance_error_pct']:+.3f} % | {verdict} | "
                     f"{_over_text(r)} | {_use_text(r)} | {r['max_tracking_error_deg']:.3f} deg |")
    lines += ["", "Samples over a limit and the peak use of it (100 % at the limit) count the run up to the release "
              "and after it; the tracking error is the largest of any joint or motor from its reference. A failed "
              f"check is about the landing (more than {tol} off), the floor (the ball holder below it at the "
              "release), stopped (the simulation after the release ended early), the ball (the arm back to it after it "
              "left), "
              "limits, or tracking (beyond "
              f"{deg}). Data: `sweep.csv` (every column of every case; `checks` in full, `stopped_early` why the "
              "time after the release ended early).", ""]
    return "\n".join(lines)


def write_sweep(table: pd.DataFrame, cfg: CosimConfig, out_dir, plan_dir, fmu_path, run_setting: str = "") -> Path:
    out_dir = Path(out_dir)
    with atomic_directory(out_dir, SWEEP_FILES) as tmp:
        table.to_csv(tmp / "sweep.csv", index=False, float_format="%.12g")
        (tmp / "sweep.md").write_text(sweep_markdown(table, cfg, plan_dir, fmu_path, run_setting))
    return out_dir
