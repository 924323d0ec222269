"""`plan(config, out_dir=None, quiet=True) -> PlanResult`: the whole planner as one call.

Inputs: a config (TOML path or dict, see config.py), an optional output folder, quiet flag
(False prints IPOPT's progress). Output: `PlanResult` (see planner/__init__.py); with
`out_dir`, plan.json, trajectory.csv and release.png are written atomically (outputs.py).

Procedure (section II.B): for k = k, k*k_factor, ... >= k_min:
  1. stage 1 (eq. (4)) with gain k -> release state, d_opt;
  2. stage 2 (13) from rest (a turning point, Y_0 = 0);
  3. if its release speed falls short and charging is enabled: stage 2 again with a charging
     segment in front (Y_0 > 0, eq. (14));
  4. stop at the first k whose plan reaches the release state (within the velocity margin);
     otherwise keep the longest plan and report what stops it and by how much.
Then the time-domain onset/charging segment from the held pose (charging.py), the chained
1 kHz trajectory (trajectory.py) and, in `spring` mode, the best rigid plan with the same motor
limits (stage 1 with the compliant link capped at the motor's velocity, k = 1) for comparison.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .config import PlannerConfig, check_against_plant, load_config
from .errors import PlanError

REACHED_TOL = 1e-3   # Y_e / Y_target >= 1 - REACHED_TOL counts as reaching the release state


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


def plan(config, out_dir: str | Path | None = None, quiet: bool = True) -> PlanResult:
    """Run stage 1 and stage 2 for `config`; write the outputs to `out_dir` if given."""
    from model import ModelicaError, load_plant

    from .charging import solve_onset
    from .dynamics import build_dynamics
    from .outputs import build_plan_dict, write_outputs
    from .stage1 import solve_stage1
    from .stage2 import solve_swing, swing_problem
    from .trajectory import assemble
    from .verify import check_samples, margins_as_dict, tighten, zero_margins

    timings = {}
    t0 = time.perf_counter()
    cfg = load_config(config)
    try:
        plant = load_plant(cfg.model)
    except (ModelicaError, FileNotFoundError, KeyError) as e:
        raise PlanError(f"{cfg.source} [plant]: cannot load model '{cfg.model}': {e}") from None
    dyn = build_dynamics(plant, cfg.stiffness_parameter)
    check_against_plant(cfg, dyn)
    p = plant.parameter_vector(cfg.overrides)
    timings["setup"] = time.perf_counter() - t0

    t1 = time.perf_counter()
    prob = swing_problem(dyn, cfg.degree, cfg.grid)
    timings["build_swing_nlp"] = time.perf_counter() - t1

    attempts, best = [], None
    k = cfg.k
    t_s1 = t_s2 = 0.0
    seeds = []            # solutions of earlier k: warm starts of the next swing NLP
    last_error = None
    while True:
        ta = time.perf_counter()
        st1 = solve_stage1(dyn, cfg, p, k, quiet=quiet)
        tb = time.perf_counter()
        t_s1 += tb - ta
        # a stage-2 failure at this k means "k not reachable": record it and try the next k
        sw, kind, errors = None, "rest", []
        try:
            sw = solve_swing(prob, cfg, st1, p, y0_max=0.0, quiet=quiet, seeds=[s for s in seeds if s.y0_max == 0.0])
        except PlanError as e:
            errors.append(e)
        if (sw is None or sw.Y_e < (1 - REACHED_TOL) * sw.Y_target) and cfg.charging_enabled:
            y0_max = cfg.charging_speed_max**2 / (st1.release["speed"] * (1 - cfg.velocity_margin)) ** 2
            try:
                sw_c = solve_swing(prob, cfg, st1, p, y0_max=y0_max, quiet=quiet,
                                   seeds=([sw] if sw is not None else []) + [s for s in seeds if s.y0_max > 0.0])
                if sw is None or sw_c.Y_e > sw.Y_e:
                    sw, kind = sw_c, "charging"
            except PlanError as e:
                errors.append(e)
        if sw is None:
            t_s2 += time.perf_counter() - tb
            attempts.append({"k": k, "d_opt": st1.d_opt, "Y_e/Y_target": None, "start": None, "reached": False,
                             "binding": [b for e in errors for b in e.binding], "error": str(errors[-1])})
            last_error = errors[-1]
            k_next = k * cfg.k_factor
            if k_next < cfg.k_min - 1e-12:
                break
            k = k_next
            continue
        sw.k = k
        seeds = [sw]
        t_s2 += time.perf_counter() - tb
        reached = sw.Y_e >= (1 - REACHED_TOL) * sw.Y_target
        attempts.append({"k": k, "d_opt": st1.d_opt, "Y_e/Y_target": sw.Y_e / sw.Y_target, "start": kind,
                         "reached": bool(reached), "binding": sw.binding})
        cand = (st1, sw, kind)
        if best is None or _distance_fraction(sw) * st1.d_opt > _distance_fraction(best[1]) * best[0].d_opt or reached:
            best = cand
        if reached:
            break
        k_next = k * cfg.k_factor
        if k_next < cfg.k_min - 1e-12:
            break
        k = k_next
    timings["stage1"] = t_s1
    timings["stage2"] = t_s2
    if best is None:
        raise last_error
    st1, sw, kind = best
    t3 = time.perf_counter()
    onset = solve_onset(dyn, cfg, prob, sw, quiet=quiet)
    timings["onset"] = time.perf_counter() - t3
    # verify-and-tighten: resample at 1 kHz, re-evaluate every limit on the plant; a limit that is
    # exceeded in a segment is tightened in that segment's NLP by the excess plus a margin, and the
    # segments are solved again (warm-started), at most cfg.verify_rounds times.
    t4 = time.perf_counter()
    margins = {"swing": zero_margins(dyn), "onset": zero_margins(dyn)}
    rounds = []
    for rnd in range(cfg.verify_rounds + 1):
        traj = assemble(dyn, cfg, prob, st1, sw, onset)
        chk = check_samples(dyn, cfg, sw.k, traj, sw.params)
        rounds.append({"round": rnd, "violations": [v.describe() for v in chk.violations],
                       "distance": traj.distance, "Y_e/Y_target": sw.Y_e / sw.Y_target})
        if not chk.violations:
            break
        if rnd == cfg.verify_rounds:
            raise PlanError(
                f"the plan still exceeds limits at {cfg.sample_rate:g} Hz after {cfg.verify_rounds} verify-and-tighten "
                "rounds (refine [vhc] grid or [charging] grid)", binding=[v.describe() for v in chk.violations])
        on_sw = [v for v in chk.violations if v.segment == "swing"]
        on_on = [v for v in chk.violations if v.segment != "swing"]
        margins["onset"] = tighten(margins["onset"], on_on)
        if on_sw:
            margins["swing"] = tighten(margins["swing"], on_sw)
            k_sw = sw.k
            sw = solve_swing(prob, cfg, st1, p, y0_max=sw.y0_max, quiet=quiet, margins=margins["swing"], warm=sw)
            sw.k = k_sw
        onset = solve_onset(dyn, cfg, prob, sw, quiet=quiet, margins=margins["onset"], warm=onset)
    kind = "charging" if sw.Y0 > 1e-9 * sw.Y_target else "rest"
    timings["verify_and_tighten"] = time.perf_counter() - t4
    verification = {"sample_rate": cfg.sample_rate, "rounds": rounds,
                    "margins": {seg: margins_as_dict(dyn, m) for seg, m in margins.items()},
                    "worst_ratio_to_limit": chk.worst_ratio,
                    "torque_recomputed_max_diff": chk.torque_mismatch, "passive_row_residual_max": chk.passive_residual}
    rigid = None
    if cfg.mode == "spring":
        rigid = solve_stage1(dyn, cfg, p, 1.0, qd_cap_c=cfg.limits.motor_qd_max, quiet=quiet)
    plan_dict = build_plan_dict(dyn, cfg, p, st1, sw, kind, onset, traj, attempts, rigid, timings)
    plan_dict["verification"] = verification
    timings["total"] = time.perf_counter() - t0
    plan_dict["solver"]["timings_s"] = timings
    if out_dir is not None:
        write_outputs(Path(out_dir), plan_dict, traj, dyn, cfg, st1, sw)
    params = {n: float(v) for n, v in zip(plant.parameter_names, sw.params)}
    return PlanResult(
        config=cfg, plant_name=plant.name, parameters=params, release=plan_dict["release"], d_opt=st1.d_opt,
        distance=plan_dict["distance"]["planned"], ks=sw.ks, swing_time=plan_dict["timing"]["swing_duration"],
        trajectory=traj.frame, plan=plan_dict, timings=timings,
    )


def _distance_fraction(sw) -> float:
    return float(np.sqrt(max(sw.Y_e, 0.0) / sw.Y_target))
