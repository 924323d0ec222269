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


# Loads two ME FMUs with RTLD_GLOBAL (as some importers load FMUs) in a fresh process and prints the second one's
# derivatives at its start values: argv = FMU binaries, instantiationToken of the last one.
_GLOBAL_LOAD = r"""
import ctypes, json, sys
*others, so, token = sys.argv[1:]
for path in others:
    ctypes.CDLL(path, mode=ctypes.RTLD_GLOBAL)
lib = ctypes.CDLL(so, mode=ctypes.RTLD_GLOBAL)
lib.fmi3InstantiateModelExchange.restype = ctypes.c_void_p
lib.fmi3InstantiateModelExchange.argtypes = [ctypes.c_char_p] * 3 + [ctypes.c_bool] * 2 + [ctypes.c_void_p] * 2
c = ctypes.c_void_p(lib.fmi3InstantiateModelExchange(b"x", token.encode(), None, False, False, None, None))
lib.fmi3EnterInitializationMode.argtypes = [ctypes.c_void_p, ctypes.c_bool, ctypes.c_double, ctypes.c_double,
                                            ctypes.c_bool, ctypes.c_double]
status = [lib.fmi3EnterInitializationMode(c, False, 0.0, 0.0, False, 0.0), lib.fmi3ExitInitializationMode(c),
          lib.fmi3EnterContinuousTimeMode(c)]
n = ctypes.c_size_t()
status.append(lib.fmi3GetNumberOfContinuousStates(c, ctypes.byref(n)))
dx = (ctypes.c_double * n.value)()
status.append(lib.fmi3GetContinuousStateDerivatives(c, dx, ctypes.c_size_t(n.value)))
print(json.dumps({"status": status, "dx": list(dx)}))
"""


def test_me_fmu_loaded_after_another_casadi_fmu_computes_its_own_equations(fmus, fmu_paths, plant, tmp_path):
    # CasADi's global names (evaluate, start, x_vr, ...) and the fmi3 functions the binary calls itself were
    # bound to the first FMU's definitions when both were loaded with RTLD_GLOBAL: the two-link chain's
    # derivatives came out as [0, 0, 0, -9.0, -1.8, 0.69] (the LWR4+'s evaluate on its memory) instead of its own
    import json
    import subprocess
    import sys
    import zipfile

    from lxml import etree

    def binary(path):
        """(extracted binary, instantiationToken) of an ME FMU."""
        with zipfile.ZipFile(path) as zf:
            name = next(n for n in zf.namelist() if n.startswith("binaries/x86_64-linux/"))
            token = etree.fromstring(zf.read("modelDescription.xml")).get("instantiationToken")
            return zf.extract(name, tmp_path / path.stem), token

    first, _ = binary(fmu_paths["me"])
    second, token = binary(fmus["me"])
    proc = subprocess.run([sys.executable, "-c", _GLOBAL_LOAD, first, second, token], capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    x0 = np.array([v.start for v in plant.states])
    expected = np.asarray(plant.ode(x0, np.zeros(len(plant.inputs)), plant.parameter_vector())).ravel()
    assert out["status"] == [0] * 5
    np.testing.assert_allclose(out["dx"], expected, rtol=1e-12, atol=1e-12)
