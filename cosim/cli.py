"""Command line: python -m cosim --config cosim/configs/default.toml --plan out/plan --fmu fmus/LWR4PlusPitch_cs.fmu
--out runs/nominal [--scenario realistic] [--transport none|virtual|...] [--can-log FILE.blf|.asc]
[--interface auto|cs|me] [--integrator rk4|rk4-python|cvode] [--modelica-dir DIR] [--model NAME] [--sweep]

Runs one co-simulation (cosim/run.py), prints a summary table, writes the results atomically to --out. With
--sweep, the config's [sweep] cases instead (cosim/sweep.py: one model error at a time), their table to --out.
Exit codes: 0 ok, 2 bad input (config, plan, FMU, mismatch), 3 the simulation failed (diverged) --
a failed run's partial log goes to <out>.failed/ and the earlier results in <out> stay intact --, 4 a replay
(--transport replay:<log>) that differs from its log (the run's results are written), 130 Ctrl-C, 143 SIGTERM.
"""
from __future__ import annotations

import argparse
import os
import shutil
import sys
import time
from contextlib import contextmanager
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m cosim", description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", required=True, type=Path)
    ap.add_argument("--plan", required=True, type=Path, help="planner output directory (plan.json, trajectory.csv)")
    ap.add_argument("--fmu", required=True, type=Path, help="plant FMU: FMI 2.0 CS, FMI 3.0 or 2.0 ME")
    ap.add_argument("--out", required=True, type=Path, help="run directory, e.g. runs/nominal")
    ap.add_argument("--scenario", help="scenario of the config (default: [run] scenario)")
    ap.add_argument("--transport", help="none | virtual | <python-can interface>:<channel> | replay:<log.blf|.asc> "
                                        "(default: [run] transport)")
    ap.add_argument("--can-log", type=Path, help="log all bus traffic to this .blf or .asc file (needs a CAN transport)")
    ap.add_argument("--interface", help="auto | cs | me: which interface of an FMU that has both (default: [run] "
                                        "interface; auto: its Co-Simulation)")
    ap.add_argument("--integrator", help="ME FMU: rk4 | rk4-python | cvode (default: [run] integrator)")
    ap.add_argument("--modelica-dir", type=Path, help="directory holding the Modelica package of [plant] model (default: "
                                                      "the project's modelica/), as for python -m export")
    ap.add_argument("--model", help="the model that the config's [plant] model must name (the Makefile passes its "
                                    "MODEL); refused if it names another")
    ap.add_argument("--quiet", action="store_true", help="no progress output")
    ap.add_argument("--sweep", action="store_true",
                    help="run the config's [sweep] cases (one model error each, on [sweep] base or --scenario) and "
                         "write their table (sweep.csv, sweep.md) to --out")
    args = ap.parse_args(argv)
    from atomicdir import interruption, sigterm_as_interrupt

    try:
        with sigterm_as_interrupt():        # a `kill` cleans up as Ctrl-C does: no half-written run folder
            return _sweep(args) if args.sweep else _run(args)
    except (KeyboardInterrupt, SystemExit) as exc:    # Ctrl-C or a kill: one line, not a traceback or nothing
        code, note = interruption(exc, args.out, "run")
        print(f"cosim: {note}", file=sys.stderr)
        return code


def _bad_input() -> tuple[type[BaseException], ...]:
    """The exceptions that are bad input (exit 2): a config, plan or FMU refused, whichever block finds it."""
    from .config import ConfigError
    from .fmu_plant import FmuError
    from .plan import PlanMismatch
    from .robot_model import RobotModelError
    from .run import CosimError

    from atomicdir import NotAResultFolder

    from model import ParameterRangeError

    # ParameterRangeError: a parameter value outside its Modelica declaration's range (a plan's or a scenario's) is
    # bad input, whichever block finds it first
    bad_input = (ConfigError, PlanMismatch, FmuError, CosimError, RobotModelError, NotAResultFolder, ParameterRangeError)
    try:
        from .can_bus import TransportConfigError
        from .can_faults import FaultConfigError

        bad_input = bad_input + (TransportConfigError, FaultConfigError)
    except ImportError:  # CAN transports not installed: only 'none'
        pass
    return bad_input


def _configured(args):
    """The config of the command line, checked against the FMU's kind and --model, its warnings printed."""
    from .config import ConfigError, controller_notes, load_config
    from .fmu_plant import fmu_kind

    from model.modelica_import import library_model_note

    cfg = load_config(args.config, scenario=args.scenario, transport=args.transport, integrator=args.integrator,
                      interface=args.interface, sweep_base=args.scenario if getattr(args, "sweep", False) else None)
    if args.quiet:
        cfg.progress = False
    kind = fmu_kind(args.fmu, cfg.interface)
    if kind == "cs":
        # a CS FMU integrates itself: the config's [run] integrator is for ME FMUs, but one asked for by name
        # on the command line would be ignored in silence
        if args.integrator not in (None, "fmu"):
            also = (f"; it has a Model Exchange interface too: --interface me runs that with --integrator "
                    f"{args.integrator}" if fmu_kind(args.fmu, "me") == "me" else "")
            raise ConfigError(f"--integrator {args.integrator}: {args.fmu} is run as a Co-Simulation FMU, which "
                              "integrates itself; the integrators rk4, rk4-python and cvode are for a Model "
                              f"Exchange FMU{also}")
        cfg.integrator = "fmu"
    elif kind == "me" and cfg.integrator == "fmu":
        where = "--integrator fmu" if args.integrator else f"{args.config}: [run] integrator = \"fmu\""
        raise ConfigError(f"{where} is a Co-Simulation FMU's own integration, but {args.fmu} is not one: choose "
                          "rk4, rk4-python or cvode for a Model Exchange FMU")
    # before the session: a plan made for the folder's model is then refused as made for another plant
    from tomlconfig import model_mismatch

    wrong = model_mismatch(args.config, cfg.plant["model"], args.model, "the planner's config")
    if wrong:
        raise ConfigError(wrong)
    note = (library_model_note(cfg.plant["model"], args.modelica_dir, f"{args.config} [plant] model")
            if args.modelica_dir is not None else None)
    for note in ([note] if note else []) + controller_notes(cfg):
        print(f"cosim: warning: {note}", file=sys.stderr)
    return cfg


def _run(args) -> int:
    from .report import summary_rows
    from .run import FAILED_FILES, RUN_FILES, CosimSession, failed_dir, partial_table, write_failed, write_run

    from atomicdir import check_replaceable

    bad_input = _bad_input()
    session = None
    try:
        cfg = _configured(args)
        # the run's folder and its .failed sibling are replaced as a whole: refuse foreign ones before the run
        check_replaceable(args.out, RUN_FILES)
        check_replaceable(failed_dir(args.out), FAILED_FILES)
        bus_log = cfg.bus.get("log")          # [bus] is a table (config.py)
        _check_can_log_outside(args.can_log or (Path(bus_log) if isinstance(bus_log, str) else None), args.out,
                               failed_dir(args.out))
        t0 = time.perf_counter()
        if cfg.progress:
            print(f"cosim: loading plant, plan {args.plan} and FMU {args.fmu} ...", file=sys.stderr, flush=True)
        session = CosimSession(cfg, args.plan, args.fmu, modelica_dir=args.modelica_dir)
        session.can_log = args.can_log
        if cfg.progress:
            print(f"cosim: scenario '{cfg.scenario.name}', {session.n_ticks()} ticks of {cfg.step * 1e3:g} ms, "
                  f"transport {session.transport_used}", file=sys.stderr, flush=True)
        _warn_of_bus_faults_without_a_bus(cfg.scenario, session.transport_used)
        with _earlier_bus_log_kept(args.can_log or (Path(bus_log) if isinstance(bus_log, str) else None)):
            try:
                result = session.run()
            except bad_input:
                raise
            except Exception as exc:  # noqa: BLE001 - any failure of the run itself: keep its log, exit 3
                partial = getattr(exc, "partial_log", None)
                failed = write_failed(args.out, exc, partial_table(session, partial) if partial is not None else None)
                earlier = (f"earlier results in {args.out}/ are untouched" if Path(args.out).exists()
                           else f"nothing was written to {args.out}/")
                kept = "partial log and error" if partial is not None else "error"
                print(f"cosim: the co-simulation failed: {exc}\n  {kept} kept in {failed}/ (marked FAILED); {earlier}",
                      file=sys.stderr)
                return 3
            write_run(result, args.out)
    except bad_input as exc:
        print(f"cosim: error: {exc}", file=sys.stderr)
        return 2
    finally:
        if session is not None:
            session.close()
    rows = summary_rows(result.metrics)
    w = max(len(a) for a, _ in rows)
    print(f"co-simulation results -> {args.out}/ ({time.perf_counter() - t0:.1f} s)")
    for a, b in rows:
        print(f"  {a:<{w}}  {b}")
    warning = unplanned_stop_warning(result.metrics)
    if warning:
        print(f"cosim: warning: {warning}", file=sys.stderr)
    ts = result.metrics.get("transport_stats") or {}
    if ts.get("frames_mismatched") or ts.get("ticks_without_log"):
        # a replay checks the controller against a recorded run: a difference is its finding (exit 0 hid it)
        print(f"cosim: the replay differs from the log: {ts['frames_mismatched']} command frames differ, "
              f"{ts['ticks_without_log']} ticks have no logged traffic (metrics.json transport_stats."
              "first_mismatches)", file=sys.stderr)
        return 4
    if ts.get("unchecked"):
        # nor is a replay that compared nothing, or only part of its log, a pass (it had exited 0)
        print(f"cosim: the replay did not check the whole log: {ts['unchecked']} (metrics.json transport_stats)",
              file=sys.stderr)
        return 4
    return 0


def _warn_of_bus_faults_without_a_bus(scenario, transport: str) -> None:
    """A scenario's bus_faults are injected on a CAN transport only: with direct calls ("none") they were dropped."""
    if scenario.bus_faults and transport == "none":
        print(f"cosim: warning: scenario '{scenario.name}' has bus_faults, which need a CAN transport (--transport "
              "virtual or a [bus] table): with direct calls they are not injected", file=sys.stderr)


def _sweep(args) -> int:
    """--sweep: every [sweep] case run (cosim/sweep.py), the table written as a whole. Exit 0 when the sweep ran,
    whether or not its cases pass the checks (what they find is the sweep's result); 3 when its base failed to run
    (the table is written: a sweep around a base that does not run measures nothing); 2 for bad input."""
    from .config import ConfigError
    from .run import transport_spec
    from .sweep import SWEEP_FILES, sweep_table, write_sweep

    from atomicdir import check_replaceable

    try:
        if args.can_log is not None:
            raise ConfigError("--can-log logs one run's bus traffic, and a sweep runs many: log a case by running "
                              "it alone (--scenario)")
        cfg = _configured(args)
        if cfg.sweep is None:
            raise ConfigError(f"{args.config}: --sweep needs a [sweep] table (its cases: factors of plant parameters, "
                              "extra_delay_ticks); cosim/configs/default.toml has one to copy")
        base = cfg.scenario_defs[cfg.sweep.base]
        transport = transport_spec(cfg)
        kind = transport if isinstance(transport, str) else str(transport.get("kind", ""))
        if kind.startswith("replay"):
            # in a replay the controller works from the log's recorded status, not from the case's own plant
            raise ConfigError(f"a sweep cannot replay a bus log ({kind}): each case needs a plant of its own; replay "
                              "the log in one run (without --sweep)")
        if "log" in cfg.bus:   # each case would overwrite the one log
            print(f"cosim: warning: {args.config} [bus] log is not written by a sweep, which runs many runs: log a "
                  "case by running it alone (--scenario)", file=sys.stderr)
            cfg.bus = {k: v for k, v in cfg.bus.items() if k != "log"}
        _warn_of_bus_faults_without_a_bus(base, transport if isinstance(transport, str) else kind)
        check_replaceable(args.out, SWEEP_FILES)
        t0 = time.perf_counter()

        def progress(i, n, case, r):
            if cfg.progress:
                what = (f"failed to run: {r['error']}" if r["error"] else f"{r['distance_m']:.4f} m "
                        f"({r['distance_error_pct']:+.3f} %), {'passed' if r['passed'] else 'FAILED the checks'}")
                print(f"cosim: sweep {i + 1}/{n} {case.label}: {what}", file=sys.stderr, flush=True)

        table = sweep_table(cfg, args.plan, args.fmu, modelica_dir=args.modelica_dir, bad_input=_bad_input(),
                            progress=progress)
        setting = (f"{cfg.interface} interface, integrator {cfg.integrator}, transport "
                   f"{transport if isinstance(transport, str) else kind}, release by {cfg.release}")
        write_sweep(table, cfg, args.out, args.plan, args.fmu, run_setting=setting)
    except _bad_input() as exc:
        print(f"cosim: error: {exc}", file=sys.stderr)
        return 2
    ran = table[table["error"] == ""]
    print(f"sweep of {len(table)} cases -> {args.out}/ ({time.perf_counter() - t0:.1f} s): {int(ran['passed'].sum())} "
          f"pass the checks" + (f", {len(table) - len(ran)} failed to run" if len(ran) < len(table) else ""))
    for _, r in table.iterrows():
        what = (f"failed to run: {r['error']}" if r["error"] else
                f"{r['distance_m']:.4f} m ({r['distance_error_pct']:+.3f} %), "
                + ("passed" if r["passed"] else f"FAILED: {r['checks']}")
                + (f" (the time after the release ended early: {r['stopped_early']})" if r["stopped_early"] else ""))
        print(f"  {r['case']:<20}  {what}")
    if table["error"].iloc[0]:
        print(f"cosim: the sweep's base, scenario '{cfg.sweep.base}', failed to run: {table['error'].iloc[0]}",
              file=sys.stderr)
        return 3
    return 0


def unplanned_stop_warning(metrics: dict) -> str | None:
    """What the stop after the release of a plan without a braking exceeded (None if nothing, or planned): that
    stop is the client's hold of the release pose, which no plan checked, and a real arm would make it."""
    after = metrics.get("after_release")
    if not after or after.get("braking_planned"):
        return None
    over = {k: v["count"] for k, v in after["limit_violations"].items() if v["count"]}
    if not over:
        return None
    stopped = f"; the simulation stopped early: {after['stopped_early']}" if after.get("stopped_early") else ""
    return (f"the plan has no braking, and the client's stop after the release (its hold of the release pose, "
            f"{after['simulated_s']:.3f} s simulated{stopped}) exceeds the limits: "
            + ", ".join(f"{k} at {n} samples" for k, n in over.items())
            + " (report.md \"After the release\"). A real arm would make this stop: give it a plan with a braking "
            "(the planner's plan.json braking.reason says why one has none)")


@contextmanager
def _earlier_bus_log_kept(log: Path | None):
    """The bus log as it was before the run, put back if the command ends by an exception after the run wrote it
    (the transport writes its log when the loop ends, the run folder comes after the metrics and figures: a
    Ctrl-C between them left a new log beside the earlier results it did not belong to), or none if there was
    none (a Ctrl-C there left the new log although the CLI said nothing was written)."""
    if log is None or not log.is_file():
        # no earlier log: one the run wrote is removed if the command then fails (it would stand beside no results)
        try:
            yield
        except BaseException:
            if log is not None and log.is_file():     # never a folder given as the log (refused before the run)
                log.unlink()
            raise
        return
    backup = log.with_name(f".{log.name}.before-run")
    shutil.copy2(log, backup)
    try:
        yield
    except BaseException:
        os.replace(backup, log)
        raise
    backup.unlink(missing_ok=True)


def _check_can_log_outside(can_log: Path | None, *run_dirs: Path) -> None:
    """The bus log is written during the run, the run's folders only after it, as a whole: a log inside one
    of them would make that folder foreign (refused after the whole run, and by every later run)."""
    from .run import CosimError

    if can_log is None:
        return
    # before the plant and the FMU are loaded: a folder, or a path under a file or where nothing can be written,
    # had failed after the run with a traceback (of the clean-up, over the real error)
    from .can_log import LogPathError, check_log_path

    try:
        check_log_path(can_log)
    except LogPathError as exc:
        raise CosimError(f"--can-log (or [bus] log): {exc}") from None
    existing = next(p for p in [can_log.parent, *can_log.parent.parents] if p.exists())
    if not existing.is_dir():
        raise CosimError(f"--can-log (or [bus] log) {can_log}: {existing} is a file, not a folder")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise CosimError(f"--can-log (or [bus] log) {can_log}: {existing} cannot be written to")
    where = can_log.resolve()
    for d in run_dirs:
        if where.is_relative_to(Path(d).resolve()):
            raise CosimError(f"--can-log (or [bus] log) {can_log} is inside the run folder {d}, which is written as a whole after the "
                             f"run and holds only the run's files: give a path outside it (e.g. logs/can.blf)")
