"""Inputs for the co-simulation tests (no tests here), built once per process: the planner's plan and a synthetic plan.

- `planner_plan_dir()`: out/plan when it is newer than every source it is made from
  (modelica/, model/, planner/ and the planner config), else the planner run once
  through its Python API into a temporary directory on the default config with the
  small VHC degree/grids the planner's own tests use (the full config takes tens of
  minutes on two cores); out/ is never written by tests.
- `synthetic_plan_dir()`: cosim/synthetic_plan.py's short stand-in plan in a temporary directory.
"""
from __future__ import annotations

import atexit
import copy
import shutil
import tempfile
import tomllib
from functools import lru_cache
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PLANNER_CONFIG = ROOT / "planner" / "configs" / "lwr4plus.toml"


def _sources() -> list[Path]:
    files = [PLANNER_CONFIG]
    for d in ("modelica", "model", "planner"):
        files += [p for p in (ROOT / d).rglob("*") if p.suffix in (".mo", ".py", ".toml", ".order")]
    return files


def plan_is_current(plan_dir: Path) -> bool:
    pj, tc = plan_dir / "plan.json", plan_dir / "trajectory.csv"
    if not (pj.is_file() and tc.is_file()):
        return False
    built = min(pj.stat().st_mtime, tc.stat().st_mtime)
    return all(p.stat().st_mtime <= built for p in _sources() if p.is_file())


@lru_cache(maxsize=None)
def planner_plan_dir() -> Path:
    out = ROOT / "out" / "plan"
    if plan_is_current(out):
        return out
    from planner import plan

    cfg = tomllib.loads(PLANNER_CONFIG.read_text())
    small = copy.deepcopy(cfg)
    small["vhc"].update({"degree": 5, "grid": 24, "starts": 2})
    small["release"]["multistart"] = 6
    tmp = _tmpdir("cosim-test-plan-")
    plan(small, out_dir=tmp / "plan", quiet=True)
    return tmp / "plan"


def _tmpdir(prefix: str) -> Path:
    d = Path(tempfile.mkdtemp(prefix=prefix))
    atexit.register(shutil.rmtree, d, True)
    return d


@lru_cache(maxsize=None)
def synthetic_plan_dir() -> Path:
    from cosim.synthetic_plan import write_synthetic_plan

    return write_synthetic_plan(_tmpdir("cosim-test-synplan-") / "plan")
