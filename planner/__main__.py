"""CLI: python -m planner --config FILE --out DIR [--modelica-dir DIR] [--model NAME] [--quiet]. Exit 0 on success, 2 on
PlanError, 130 on Ctrl-C (143 on SIGTERM)."""
from __future__ import annotations

import argparse
import sys
import warnings

from .config import DEFAULT_CONFIG, PlannerWarning, UnitWarning
from .errors import PlanError


def _check_model(config: str, modelica_dir: str | None, model: str | None) -> str | None:
    """Before planning (minutes): the config's [plant] model must be `model` when one is given (--model, the
    Makefile's MODEL, which names the FMUs: a config left naming another model planned it in silence, and only
    the co-simulation found out); a --modelica-dir that does not define the config's model is warned about
    (model.modelica_import.library_model_note), and so are limits that look like radians in fields of degrees
    (config.unit_warnings). The error, or None. A config that cannot be read is left to plan(), which says why."""
    from model.modelica_import import library_model_note

    from .config import load_config, unit_warnings

    try:
        cfg = load_config(config)
    except PlanError:
        return None
    for note in unit_warnings(cfg):
        print(f"planner: warning: {note}", file=sys.stderr)
    if model is None and modelica_dir is None:
        return None
    named = cfg.model
    from tomlconfig import model_mismatch

    wrong = model_mismatch(config, named, model, "the co-simulation's config")
    if wrong:
        return wrong
    note = library_model_note(named, modelica_dir, f"{config} [plant] model") if modelica_dir is not None else None
    if note:
        print(f"planner: warning: {note}", file=sys.stderr)
    return None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m planner", description="Longest-pitch planner (Kolyubin and Shiriaev)")
    ap.add_argument("--config", default=str(DEFAULT_CONFIG), help="planner TOML (default: %(default)s)")
    ap.add_argument("--out", required=True, help="output folder (plan.json, trajectory.csv, braking.csv, release.png)")
    ap.add_argument("--modelica-dir", help="directory holding the Modelica package of [plant] model (default: the "
                                           "project's modelica/), as for python -m export")
    ap.add_argument("--model", help="the model that the config's [plant] model must name (the Makefile passes its "
                                    "MODEL); refused before planning if it names another")
    ap.add_argument("--quiet", action="store_true", help="silence IPOPT's progress output")
    a = ap.parse_args(argv)
    from .api import plan
    wrong = _check_model(a.config, a.modelica_dir, a.model)
    if wrong:
        print(f"planner: error: {wrong}", file=sys.stderr)
        return 2
    try:
        # within sigterm_as_interrupt: a `kill` cleans up
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UnitWarning)     # printed by _check_model, before the plan
            default_show = warnings.showwarning

            def show(message, category, *args, **kwargs):   # the planner's own as one line, when they arise
                if issubclass(category, PlannerWarning):
                    print(f"planner: warning: {message}", file=sys.stderr)
                else:
                    default_show(message, category, *args, **kwargs)
            warnings.showwarning = show
            r = plan(a.config, out_dir=a.out, quiet=a.quiet, modelica_dir=a.modelica_dir)
    except PlanError as e:
        print(f"planner: error: {e}", file=sys.stderr)
        return 2
    except (KeyboardInterrupt, SystemExit) as exc:    # Ctrl-C or a kill: one line, not a traceback or nothing
        from atomicdir import interruption

        code, note = interruption(exc, a.out, "plan")
        print(f"planner: {note}", file=sys.stderr)
        return code
    d = r.plan["distance"]
    print(f"planner: d_opt = {d['d_opt']:.4f} m, planned = {d['planned']:.4f} m ({100 * d['fraction_of_d_opt']:.2f} %), "
          f"Ks = {r.ks:.1f} N m/rad, swing {r.swing_time:.3f} s, t_e = {r.plan['release']['t_e']:.3f} s -> {a.out}")
    b = r.plan["braking"]
    if b["enabled"] and not b["planned"]:
        print(f"planner: warning: no braking after the release: {b['reason']}"
              + (f" Binding constraints: {', '.join(b['binding'])}." if b["binding"] else ""), file=sys.stderr)
    shaped = b.get("release_reshaped")
    if b["planned"] and shaped is not None and shaped["horizon_s"] is not None:
        print(f"planner: no braking from the first swing's release, whose joints at their velocity limits were "
              f"still speeding up: the swing to the same release was re-planned without that ([braking] "
              f"release_horizons, {shaped['horizon_s']:g} s), {shaped['distance_before']:.4f} m before, "
              f"{d['planned']:.4f} m now")
    if not d["within_1_percent"]:
        print(f"planner: the pitch is {d['shortfall_m']:.3f} m short of d_opt, limited by: {', '.join(d['limited_by'])}")
    ks = d["k_search"]
    if ks["d_opt_there"] is not None and ks["d_opt_there"] > d["d_opt"] * (1 + 1e-6):
        # spring mode: d_opt grows with k, and the k iteration's steps may have passed over a reachable larger k
        print(f"planner: planned at k = {ks['k']:.4g}; k = {ks['nearest_k_without_plan']:.4g} (d_opt "
              f"{ks['d_opt_there']:.4f} m) gave no plan: a k between may plan a longer pitch ([release] k_refine "
              "searches there; k and k_factor set the k tried)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
