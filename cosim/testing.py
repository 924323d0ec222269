"""Inputs for the co-simulation tests, built once per process: the planner's plan and a synthetic plan.

- `planner_plan_dir()`: out/plan when it is newer than every source it is made from
  (modelica/, model/, planner/ and the planner config), else the planner run once
  through its Python API into a temporary directory (out/ is never written by tests).
- `synthetic_plan_dir()`: cosim/synthetic_plan.py's short stand-in plan in a temporary directory.
"""
from __future__ import annotations

import tempfile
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

    tmp = Path(tempfile.mkdtemp(prefix="cosim-test-plan-"))
    plan(str(PLANNER_CONFIG), out_dir=tmp / "plan", quiet=True)
    return tmp / "plan"


@lru_cache(maxsize=None)
def synthetic_plan_dir() -> Path:
    from .synthetic_plan import write_synthetic_plan

    return write_synthetic_plan(Path(tempfile.mkdtemp(prefix="cosim-test-synplan-")) / "plan")
