"""The export is generic: the second chain (two links, elastic elbow) exports, validates and simulates."""
from __future__ import annotations

import numpy as np
import pytest

from export.verify import check_fmu
from model import load_plant
from test_fmu_support import constant_inputs, initial_state, reference, simulate_states, start_values

MODEL = "LWRPitch.TwoLinkElasticElbow"


@pytest.fixture(scope="module")
def plant():
    return load_plant(MODEL)


@pytest.fixture(scope="module")
def fmus(build_model_fmus):
    return build_model_fmus(MODEL)


def test_files_and_standardness(fmus):
    assert fmus["me"].name == "TwoLinkElasticElbow_me.fmu" and fmus["cs"].name == "TwoLinkElasticElbow_cs.fmu"
    assert check_fmu(fmus["me"]) == [] and check_fmu(fmus["cs"]) == []


def test_both_fmus_follow_the_reference(fmus, plant):
    x0 = initial_state(plant)
    u = constant_inputs(plant, x0)
    t = np.round(np.arange(0.0, 1.0 + 1e-9, 0.01), 12)
    ref = reference(plant, x0, u, plant.parameter_vector(), t)
    sv = start_values(plant, x0, u)
    _, X_me = simulate_states(fmus["me"], plant, sv, 1.0, 0.01, relative_tolerance=1e-13)
    _, X_cs = simulate_states(fmus["cs"], plant, sv, 1.0, 0.01)
    err_me, err_cs = np.abs(X_me - ref).max(), np.abs(X_cs - ref).max()
    print(f"\n{MODEL}: ME error {err_me:.1e}, CS error {err_cs:.1e} over 1 s")
    assert err_me <= 1e-6
    assert err_cs <= 1e-3
    assert np.ptp(ref, axis=0).min() > 1e-2
