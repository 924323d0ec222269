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
    while True:
        ta = time.perf_counter()
        st1 = solve_stage1(dyn, cfg, p, k, quiet=quiet)
        tb = time.perf_counter()
        t_s1 += tb - ta
        sw = solve_swing(prob, cfg, st1, p, y0_max=0.0, quiet=quiet)
        kind = "rest"
        if sw.Y_e < (1 - REACHED_TOL) * sw.Y_target and cfg.charging_enabled:
            sw_c = solve_swing(prob, cfg, st1, p, y0_max=cfg.charging_speed_max**2 / sw.Y_target, quiet=quiet)
            if sw_c.Y_e > sw.Y_e:
                sw, kind = sw_c, "charging"
        sw.k = k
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
    st1, sw, kind = best
    t3 = time.perf_counter()
    onset = solve_onset(dyn, cfg, prob, sw, quiet=quiet)
    timings["onset"] = time.perf_counter() - t3
    t4 = time.perf_counter()
    traj = assemble(dyn, cfg, prob, st1, sw, onset)
    timings["trajectory"] = time.perf_counter() - t4
    rigid = None
    if cfg.mode == "spring":
        rigid = solve_stage1(dyn, cfg, p, 1.0, qd_cap_c=cfg.limits.motor_qd_max, quiet=quiet)
    plan_dict = build_plan_dict(dyn, cfg, p, st1, sw, kind, onset, traj, attempts, rigid, timings)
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
