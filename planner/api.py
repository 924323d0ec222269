"""`plan(config, out_dir=None, quiet=True, modelica_dir=None) -> PlanResult`: the whole planner as one call.

Inputs: a config (TOML path or dict, see config.py), an optional output folder, quiet flag
(False prints IPOPT's progress), the directory holding the Modelica package of the config's model (default: the
project's modelica/). Output: `PlanResult` (see planner/__init__.py); with
`out_dir`, plan.json, trajectory.csv, braking.csv and release.png are written atomically (outputs.py).

The call in turn: the config and the plant, checked before any solve (config.py, dynamics.py); the swing NLP
(stage2.py); the k iteration of section II.B, which chooses the gain k, the release state and the swing and
realises them as a verified plan (k_search.py, realise.py); the braking after the release
(realise.brakeable_release, braking.py); plan.json's contents and the files (outputs.py).
"""
from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

from atomicdir import NotAResultFolder, check_replaceable

from .config import (PayloadWarning, PlannerConfig, UnitWarning, check_against_plant, load_config, payload_warnings,
                     unit_warnings)
from .errors import PlanError
from .k_search import KSearch
from .realise import brakeable_release


@dataclass
class PlanResult:
    config: PlannerConfig
    plant_name: str
    parameters: dict
    release: dict
    d_opt: float
    distance: float
    ks: float
    swing_time: float
    trajectory: object            # pandas.DataFrame
    plan: dict                    # contents of plan.json
    timings: dict = field(default_factory=dict)
    onset: object = None          # charging.OnsetSegment (the onset/charging segment from the held pose)
    swing: object = None          # stage2.SwingSolution (the VHC swing)
    braking: object = None        # braking.BrakingSegment (after the release, to rest); None: off or none found


def _check_out_dir(out_dir) -> None:
    """PlanError unless `out_dir` is new, empty or a folder of an earlier plan (it is replaced as a whole)."""
    from .outputs import PLAN_FILES
    try:
        check_replaceable(out_dir, PLAN_FILES)
    except NotAResultFolder as e:
        raise PlanError(f"--out: {e}") from None


def plan(config, out_dir: str | Path | None = None, quiet: bool = True,
         modelica_dir: str | Path | None = None) -> PlanResult:
    """Run stage 1 and stage 2 for `config`; write the outputs to `out_dir` if given (`_plan`). Ctrl-C, and
    SIGTERM as SystemExit 143, stop the plan even within an IPOPT solve, where CasADi would catch the
    interrupt and the search would go on (`atomicdir.sigterm_as_interrupt`, planner/nlp.py)."""
    from atomicdir import sigterm_as_interrupt

    with sigterm_as_interrupt():
        return _plan(config, out_dir, quiet, modelica_dir)


def _plan(config, out_dir, quiet, modelica_dir=None) -> PlanResult:
    """`plan` in turn: the config, the plant and the checks that fail before any solve; the search of section
    II.B (`k_search.KSearch`); plan.json's contents, the outputs and the `PlanResult`."""
    from model import MODELICA_DIR, ModelicaError, ParameterRangeError, load_plant

    from .charging import check_held_pose
    from .dynamics import build_dynamics
    from .outputs import build_plan_dict, write_outputs
    from .stage2 import swing_problem
    from .trajectory import clear_fine_tables
    from .verify import margins_as_dict

    timings = {}
    t0 = time.perf_counter()
    clear_fine_tables()
    cfg = load_config(config)
    for note in unit_warnings(cfg):     # limits that look like radians: a library caller is told too
        warnings.warn(note, UnitWarning, stacklevel=3)
    if out_dir is not None:
        _check_out_dir(out_dir)     # before the run, not after it
    # a model of the user's own package: the same --modelica-dir as the export's, so that the plan and the FMUs
    # come from the same source
    modelica_dir = Path(modelica_dir) if modelica_dir is not None else MODELICA_DIR
    if not modelica_dir.is_dir():
        raise PlanError(f"--modelica-dir {modelica_dir}: not a directory (the directory holding the Modelica package)")
    try:
        plant = load_plant(cfg.model, modelica_dir)
    except (ModelicaError, FileNotFoundError, KeyError) as e:
        raise PlanError(f"{cfg.source} [plant]: cannot load model '{cfg.model}': {e}") from None
    dyn = build_dynamics(plant, cfg.stiffness_parameter, where=str(cfg.source))
    check_against_plant(cfg, dyn)
    for note in payload_warnings(cfg, plant):
        warnings.warn(note, PayloadWarning, stacklevel=3)
    try:
        p = plant.parameter_vector(cfg.overrides)
    except ParameterRangeError as e:
        raise PlanError(f"{cfg.source} [plant] overrides: {e}") from None
    dyn.check_parameters(p, f"the overrides of {cfg.source} [plant]" if cfg.overrides else "its default parameters")
    check_held_pose(dyn, cfg, p)      # the plan starts at rest: fail at once if no pose can be held
    timings["setup"] = time.perf_counter() - t0

    t1 = time.perf_counter()
    prob = swing_problem(dyn, cfg.degree, cfg.grid)
    timings["build_swing_nlp"] = time.perf_counter() - t1

    search = KSearch(dyn, cfg, prob, p, quiet, timings)
    done = search.run()
    if done is not None:
        done = search.refine_k(done)
    timings["stage1"] = search.t_s1
    timings["stage2"] = search.t_s2
    timings["onset_and_verify"] = search.t_real
    if done is None:
        raise search.failure()
    braking, no_braking, reshaped = None, None, None
    if cfg.braking_enabled:     # the arm brought to rest after the release (planner/braking.py)
        t2 = time.perf_counter()
        done, cfg, braking, no_braking, reshaped = brakeable_release(dyn, cfg, prob, p, done, quiet)
        timings["braking"] = time.perf_counter() - t2
    st1, sw, onset, traj, chk, rounds, margins = done
    kind = "charging" if sw.Y0 > 1e-9 * sw.Y_target else "rest"
    verification = {"sample_rate": cfg.sample_rate, "rounds": rounds,
                    "margins": {seg: margins_as_dict(dyn, m) for seg, m in margins.items()},
                    "worst_ratio_to_limit": chk.worst_ratio,
                    "torque_recomputed_max_diff": chk.torque_mismatch, "passive_row_residual_max": chk.passive_residual,
                    "motion_residual_max": chk.motion_residual}
    plan_dict = build_plan_dict(dyn, cfg, p, st1, sw, kind, onset, traj, search.attempts, search.rigid, timings,
                                braking, no_braking, reshaped)
    plan_dict["verification"] = verification
    timings["total"] = time.perf_counter() - t0
    plan_dict["solver"]["timings_s"] = timings
    # which screens a child process solved ahead and which of them the k loop took ([vhc] screen_ahead)
    plan_dict["solver"]["screens_ahead"] = search.ahead_swings.report()
    if out_dir is not None:
        try:    # atomic_directory checks the folder again: it may have changed while the plan ran
            write_outputs(Path(out_dir), plan_dict, traj, dyn, cfg, st1, sw, braking)
        except NotAResultFolder as e:
            raise PlanError(f"--out: {e}") from None
    params = {n: float(v) for n, v in zip(plant.parameter_names, sw.params)}
    return PlanResult(
        config=cfg, plant_name=plant.name, parameters=params, release=plan_dict["release"], d_opt=st1.d_opt,
        distance=plan_dict["distance"]["planned"], ks=sw.ks, swing_time=plan_dict["timing"]["swing_duration"],
        trajectory=traj.frame, plan=plan_dict, timings=timings, onset=onset, swing=sw, braking=braking,
    )


def clear_problem_caches() -> None:
    """Forget the NLPs built so far in this process (stage 2 swing, onset/charging, chained), so that the next
    `plan()` builds them anew: a cold-start measurement (benchmarks). They are otherwise built once per
    (chain, degree, grid) and reused, with the release state and limits as parameters."""
    from . import charging, stage2

    stage2._CACHE.clear()
    charging._CACHE.clear()
