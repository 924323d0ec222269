"""Longest-pitch planner: stage 1 release state, stage 2 VHC swing (Kolyubin and Shiriaev).

Public API (used by the CLI `python -m planner` and by benchmarks/bench_planner.py):

    from planner import plan, PlanResult, PlanError, load_config
    result = plan("planner/configs/lwr4plus.toml", out_dir=None, quiet=True)   # or plan(dict_config)

`plan(config, out_dir=None, quiet=True, modelica_dir=None) -> PlanResult` runs stage 1 (eq. (1)-(4)), stage 2
(eq. (7)-(13), with charging segments of eq. (14) when needed), the braking after the release (`[braking]`) and,
if `out_dir` is given, writes plan.json, trajectory.csv, braking.csv and release.png there atomically;
`modelica_dir` is the folder holding the Modelica package of the config's model (default: the project's
modelica/). It raises `PlanError`
(message names the binding constraints) when the input is invalid or no plan exists.

`PlanResult` fields a baseline can reuse: `config` (parsed `PlannerConfig`, with
`config.limits` in radians and SI units), `plant_name`, `parameters` (dict of the plant
parameter values used, Ks the optimised one), `release` (plan.json's release dict: t_e, theta_e, psi, q_e,
qd_e, motor_qd_e, x, z, xd, zd, k, ...), `d_opt`, `distance` (planned), `ks`, `swing_time`, `trajectory`
(pandas DataFrame at the sample rate), `plan` (the plan.json dict), `timings` (s per stage),
`onset` (charging.OnsetSegment: the onset/charging segment), `swing` (stage2.SwingSolution) and `braking`
(braking.BrakingSegment, or None where the braking is off or none was found).

Threads: the linear algebra under IPOPT (MUMPS on OpenBLAS) runs on one thread (OPENBLAS_NUM_THREADS = 1 unless
the environment sets it), so that the rounding, and so the plan, does not depend on the machine's core count;
OpenBLAS threads on these small systems also cost time (the default warm plan 0.68 -> 0.63 s on 2 cores). It
takes effect for the BLAS loaded after this import (IPOPT's is loaded with the first solver).
"""
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from .api import PlanResult, plan  # noqa: E402
from .config import PlannerConfig, load_config  # noqa: E402
from .errors import PlanError  # noqa: E402

__all__ = ["plan", "PlanResult", "PlanError", "PlannerConfig", "load_config"]
