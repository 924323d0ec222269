"""Golden results: a short open-loop run of each FMU, committed in tests/golden/, must not change.

An accidental change of the physics (Modelica source, model layer, export)
shows up here as a difference. To accept an intended change, regenerate:
    UPDATE_GOLDEN=1 .venv/bin/python -m pytest tests/test_fmu_golden.py
and commit tests/golden/*.csv with a message saying why the physics changed.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from fmpy import simulate_fmu

from model import load_plant

GOLDEN_DIR = Path(__file__).resolve().parent / "golden"
PLANT = "LWRPitch.LWR4PlusPitch"
# Open-loop scenario: bent, moving arm, wrist spring pre-loaded, constant torques.
SCENARIO = {
    "q[1]": 0.3, "q[2]": -0.25, "q[3]": 0.4, "dq[1]": -0.4, "dq[2]": 0.5, "dq[3]": -0.2,
    "wrist.delta": 0.42, "wrist.ddelta": -0.1, "tau1": 45.0, "tau2": 12.0, "tau3": 1.0,
}
STOP, INTERVAL = 0.5, 0.005
# ME: CVode at rtol 1e-10 (deterministic for one binary; margin for other compilers)
TOLERANCE = {"me": dict(rtol=1e-7, atol=1e-8), "cs": dict(rtol=1e-9, atol=1e-10)}


def run(path, plant, extra=None) -> pd.DataFrame:
    res = simulate_fmu(str(path), validate=True, start_values={**SCENARIO, **(extra or {})}, stop_time=STOP,
                       output_interval=INTERVAL, relative_tolerance=1e-10,
                       output=plant.state_names + plant.output_names)
    return pd.DataFrame({name: res[name] for name in res.dtype.names})


def differences(run_df: pd.DataFrame, golden: pd.DataFrame, rtol, atol) -> list[str]:
    if list(run_df.columns) != list(golden.columns) or len(run_df) != len(golden):
        return [f"columns/rows differ: {list(run_df.columns)} x {len(run_df)} vs {list(golden.columns)} x {len(golden)}"]
    bad = []
    for col in golden.columns:
        a, b = run_df[col].to_numpy(), golden[col].to_numpy()
        if not np.allclose(a, b, rtol=rtol, atol=atol):
            bad.append(f"{col}: max |diff| {np.abs(a - b).max():.3e}")
    return bad


@pytest.fixture(scope="module")
def plant():
    return load_plant(PLANT)


@pytest.mark.parametrize("kind", ["me", "cs"])
def test_golden_result(fmu_paths, plant, kind):
    golden_file = GOLDEN_DIR / f"LWR4PlusPitch_{kind}.csv"
    result = run(fmu_paths[kind], plant)
    if os.environ.get("UPDATE_GOLDEN"):
        GOLDEN_DIR.mkdir(exist_ok=True)
        result.to_csv(golden_file, index=False, float_format="%.17g")
        pytest.skip(f"{golden_file.name} regenerated (UPDATE_GOLDEN): compared with itself, nothing checked")
    golden = pd.read_csv(golden_file)
    bad = differences(result, golden, **TOLERANCE[kind])
    assert not bad, f"{kind} FMU differs from {golden_file.name}: " + "; ".join(bad)


@pytest.mark.parametrize("kind", ["me", "cs"])
def test_golden_comparison_catches_a_small_physics_change(fmu_paths, plant, kind):
    """A 1 % heavier last link must fail the golden comparison (the check is not vacuous)."""
    changed = run(fmu_paths[kind], plant, {"m[3]": 1.01 * next(p.value for p in plant.parameters if p.name == "m[3]")})
    golden = pd.read_csv(GOLDEN_DIR / f"LWR4PlusPitch_{kind}.csv")
    assert differences(changed, golden, **TOLERANCE[kind])


def test_me_and_cs_golden_files_agree(plant):
    """The two golden runs are the same physics: ME (CVode) and CS (RK4 0.25 ms) agree closely."""
    me = pd.read_csv(GOLDEN_DIR / "LWR4PlusPitch_me.csv")
    cs = pd.read_csv(GOLDEN_DIR / "LWR4PlusPitch_cs.csv")
    assert list(me.columns) == list(cs.columns)
    assert np.abs(me.to_numpy() - cs.to_numpy()).max() < 1e-3
