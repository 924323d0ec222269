"""FMI 3.0 Model Exchange calls as a generic importer makes them (OpenModelica, Dymola, a C master, fmpy's own
solvers): the state machine, the value references and array lengths an importer passes, the output arguments it
reads, and the derivatives the FMU claims to provide (providesDirectionalDerivatives, providesAdjointDerivatives).

CasADi's generated wrapper checked none of these; export/fmi3_me.py wraps its functions (`_GUARDS`).
"""
from __future__ import annotations

import contextlib
import re
import shutil
import zipfile
from ctypes import POINTER, byref, c_bool, c_double, c_size_t, c_void_p

import numpy as np
import pytest
from fmpy import simulate_fmu
from fmpy.fmi1 import FMICallException

from model import load_plant
from test_fmu_support import me_instance

PLANT = "LWRPitch.LWR4PlusPitch"
START = {"q[1]": 0.4, "q[3]": 0.2, "dq[2]": 0.3, "wrist.delta": 0.25, "tau1": 40.0, "tau3": 0.5}


@pytest.fixture(scope="module")
def plant():
    return load_plant(PLANT)


@contextlib.contextmanager
def instantiated(path):
    """An FMI 3.0 ME instance just instantiated (no initialisation): (fmu, {name: vr})."""
    from fmpy import extract, read_model_description
    from fmpy.fmi3 import FMU3Model

    md = read_model_description(str(path))
    unzipdir = extract(str(path))
    fmu = FMU3Model(guid=md.guid, unzipDirectory=unzipdir, modelIdentifier=md.modelExchange.modelIdentifier,
                    instanceName="test")
    fmu.instantiate()
    try:
        yield fmu, {v.name: v.valueReference for v in md.modelVariables}
    finally:
        fmu.freeInstance()
        shutil.rmtree(unzipdir, ignore_errors=True)


def undeclared_value_references(vr: dict[str, int]) -> list[int]:
    """The value references below the last declared one (+ 25) that modelDescription.xml does not declare
    ('time' is 0xFFFFFFFF)."""
    numbered = [r for r in vr.values() if r < 2**31]
    return [r for r in range(max(numbered) + 25) if r not in vr.values()]


def _me_source(fmu) -> str:
    """The C sources of the ME FMU, CasADi's and its wrapper's (which defines N_VAR, CasADi's variable count)."""
    with zipfile.ZipFile(fmu) as z:
        return "\n".join(z.read(n).decode() for n in z.namelist() if n.startswith("sources/") and n.endswith(".c"))


def refused(call) -> bool:
    try:
        call()
    except FMICallException as exc:
        return exc.status == 3  # fmi3Error: the call is refused, the instance stays usable (not fmi3Fatal)
    return False


def test_fmpy_euler_runs_the_me_fmu_like_cvode(fmu_paths, plant):
    # fmi3GetEventIndicators returned fmi3Fatal for a model without event indicators, and fmpy's Euler asks for
    # the (zero) indicators first: solver="Euler" failed at once
    run = dict(start_values=START, stop_time=0.05, output_interval=1e-5, output=plant.state_names)
    euler = simulate_fmu(str(fmu_paths["me"]), solver="Euler", step_size=1e-5, **run)
    cvode = simulate_fmu(str(fmu_paths["me"]), solver="CVode", relative_tolerance=1e-10, **run)
    # first order in 1e-5 s: within 5 % of each state's size after 50 ms (dq[3], the fast wrist link: 2 %)
    for name in plant.state_names:
        scale = max(1.0, np.abs(cvode[name]).max())
        assert np.abs(euler[name] - cvode[name]).max() < 5e-2 * scale, name


def test_no_event_indicators_is_not_fatal(fmu_paths):
    with me_instance(fmu_paths["me"]) as (fmu, vr):
        assert fmu.getNumberOfEventIndicators() == 0
        fmu.getEventIndicators(None, 0)
        assert refused(lambda: fmu.getEventIndicators((c_double * 1)(), 1))


def test_completed_integrator_step_sets_both_flags(fmu_paths):
    # CasADi's fmi3CompletedIntegratorStep left *enterEventMode and *terminateSimulation unset: an importer whose
    # variables held true (uninitialised, or from an earlier call) entered event mode or stopped the simulation
    with me_instance(fmu_paths["me"]) as (fmu, vr):
        f = fmu.dll.fmi3CompletedIntegratorStep
        f.argtypes, f.restype = [c_void_p, c_bool, POINTER(c_bool), POINTER(c_bool)], int
        enter, terminate = c_bool(True), c_bool(True)
        assert f(fmu.component, True, byref(enter), byref(terminate)) == 0
        assert (enter.value, terminate.value) == (False, False)


def test_state_vector_calls_check_their_length(fmu_paths, plant):
    # CasADi copied N_X values whatever length the importer gave: past the end of a shorter array
    n = len(plant.states)
    with me_instance(fmu_paths["me"]) as (fmu, vr):
        buf = np.full(n + 4, 7.0)
        p = buf.ctypes.data_as(POINTER(c_double))
        for call in (fmu.getContinuousStates, fmu.getContinuousStateDerivatives, fmu.getNominalsOfContinuousStates,
                     fmu.setContinuousStates):
            assert refused(lambda: call(p, n - 1)), call.__name__
            assert refused(lambda: call(p, n + 1)), call.__name__
            assert np.all(buf == 7.0), call.__name__
        fmu.getContinuousStateDerivatives(p, n)
        assert np.all(np.isfinite(buf[:n])) and np.all(buf[n:] == 7.0)
        fmu.getNominalsOfContinuousStates(p, n)
        assert np.all(buf[:n] == 1.0)


def test_calculated_and_undeclared_value_references_are_refused(fmu_paths, plant, capsys):
    # an output or a derivative was stored (and overwritten at the next evaluation); value references that
    # modelDescription.xml does not declare (CasADi's removed internal variables, vr 0) were read and written
    with me_instance(fmu_paths["me"]) as (fmu, vr):
        undeclared = undeclared_value_references(vr)
        # vr 0 and every one of CasADi's internal variables (N_VAR of the FMU's C source) that is not declared
        n_var = int(re.search(r"#define N_VAR (\d+)", _me_source(fmu_paths["me"])).group(1))
        internal = set(range(n_var)) - set(vr.values())
        assert 0 in undeclared and internal and internal <= set(undeclared), (n_var, sorted(internal - set(undeclared)))
        for name in ["x", "tau_s3", f"der({plant.state_names[0]})"]:
            fmu.enterEventMode()
            assert refused(lambda: fmu.setFloat64([vr[name]], [1.0])), name
            assert f"'{name}' is calculated and cannot be set" in capsys.readouterr().out
            fmu.enterContinuousTimeMode()
        for r in undeclared:
            assert refused(lambda: fmu.setFloat64([r], [1.0])), r
            assert refused(lambda: fmu.getFloat64([r])), r
        assert f"no variable with value reference {undeclared[0]}" in capsys.readouterr().out
        assert np.isfinite(fmu.getFloat64([vr["x"]])[0])


def test_state_machine(fmu_paths, capsys):
    """Each call only in the states FMI 3.0 allows it (as the Reference FMUs check them): fmi3Error and a log
    message, the instance still usable. CasADi's wrapper accepted every call in every state."""
    with instantiated(fmu_paths["me"]) as (fmu, vr):
        assert refused(fmu.enterContinuousTimeMode)
        assert refused(fmu.exitInitializationMode)
        assert refused(lambda: fmu.setTime(1.0))
        assert refused(fmu.terminate)
        assert "fmi3EnterContinuousTimeMode: not allowed in Instantiated" in capsys.readouterr().out
        fmu.setFloat64([vr["q[1]"], vr["wrist.Ks"], vr["tau1"]], [0.3, 500.0, 2.0])  # start values, parameters
        assert refused(lambda: fmu.enterInitializationMode(startTime=float("nan")))
        fmu.enterInitializationMode()
        assert refused(lambda: fmu.enterInitializationMode())
        fmu.setFloat64([vr["dq[1]"]], [0.1])
        fmu.exitInitializationMode()                         # -> Event Mode
        # a state in Event Mode (reinit = false) and in Continuous-Time Mode: FMI 3.0.2 (3.0.1 allowed only
        # fmi3SetContinuousStates there, and the FMU had refused these)
        fmu.setFloat64([vr["q[1]"]], [0.25])
        fmu.setFloat64([vr["wrist.Ks"]], [600.0])            # a tunable parameter, in Event Mode
        fmu.updateDiscreteStates()
        fmu.enterContinuousTimeMode()
        assert refused(lambda: fmu.setFloat64([vr["wrist.Ks"]], [700.0]))
        assert "'wrist.Ks' cannot be set in Continuous-Time Mode" in capsys.readouterr().out
        fmu.setFloat64([vr["q[2]"]], [0.2])
        assert fmu.getFloat64([vr["q[1]"], vr["q[2]"]]) == [0.25, 0.2]
        assert refused(lambda: fmu.setFloat64([vr["x"]], [0.0]))     # an output: never
        assert refused(fmu.updateDiscreteStates)
        fmu.setFloat64([vr["tau1"]], [3.0])                  # inputs, in Continuous-Time Mode
        assert refused(lambda: fmu.setTime(float("nan")))   # an illegal argument: refused, not the FMU's time
        fmu.setTime(0.1)
        assert fmu.getFloat64([vr["q[1]"], vr["dq[1]"], vr["wrist.Ks"], vr["tau1"]]) == [0.25, 0.1, 600.0, 3.0]
        fmu.enterEventMode()
        fmu.enterContinuousTimeMode()
        fmu.terminate()
        assert refused(fmu.enterEventMode)
        assert refused(lambda: fmu.setFloat64([vr["tau1"]], [0.0]))
        fmu.reset()                                          # any state -> Instantiated, start values
        fmu.setFloat64([vr["q[1]"]], [0.1])
        fmu.enterInitializationMode()
        fmu.exitInitializationMode()
        assert fmu.getFloat64([vr["q[1]"], vr["wrist.Ks"]]) == [0.1, 700.0]


def test_lengths_of_value_arrays_are_checked(fmu_paths):
    # CasADi wrote all values, then returned fmi3Fatal if nValues did not match
    with me_instance(fmu_paths["me"]) as (fmu, vr):
        get = fmu.dll.fmi3GetFloat64
        get.argtypes, get.restype = [c_void_p, c_void_p, c_size_t, c_void_p, c_size_t], int
        vrs = (np.array([vr["x"], vr["z"]], dtype=np.uint32))
        out = np.full(3, 7.0)
        assert get(fmu.component, vrs.ctypes.data, 2, out.ctypes.data, 1) == 3 and np.all(out == 7.0)
        assert get(fmu.component, vrs.ctypes.data, 2, out.ctypes.data, 2) == 0 and out[2] == 7.0


def test_directional_and_adjoint_derivatives_match_finite_differences(fmu_paths, plant):
    """providesDirectionalDerivatives and providesAdjointDerivatives are claimed: both give the Jacobian of the
    derivatives and outputs with respect to states, inputs and parameters, as central differences of fresh
    instances do."""
    knowns = plant.state_names + ["tau1", "tau3", "wrist.Ks", "m[3]", "l[2]"]
    unknowns = [f"der({n})" for n in plant.state_names] + plant.output_names

    def evaluate(values):
        with instantiated(fmu_paths["me"]) as (fmu, vr):
            fmu.setFloat64([vr[k] for k in values], list(values.values()))
            fmu.enterInitializationMode()
            fmu.exitInitializationMode()
            return np.array(fmu.getFloat64([vr[n] for n in unknowns]))

    defaults = {**{v.name: v.value for v in plant.parameters}, **{n: 0.0 for n in plant.input_names},
                **{v.name: v.start for v in plant.states}, **START}
    fd = np.zeros((len(unknowns), len(knowns)))
    for j, k in enumerate(knowns):
        h = 1e-6 * max(1.0, abs(defaults[k]))
        fd[:, j] = (evaluate({**START, k: defaults[k] + h}) - evaluate({**START, k: defaults[k] - h})) / (2 * h)
    with me_instance(fmu_paths["me"], START) as (fmu, vr):
        u_vr, k_vr = [vr[n] for n in unknowns], [vr[n] for n in knowns]
        forward = np.column_stack([fmu.getDirectionalDerivative(u_vr, k_vr, list(np.eye(len(knowns))[j]))
                                   for j in range(len(knowns))])
        adjoint = np.vstack([fmu.getAdjointDerivative(u_vr, k_vr, list(np.eye(len(unknowns))[i]), len(knowns))
                             for i in range(len(unknowns))])
        # an undeclared value reference or a wrong length: refused, not read or written out of bounds
        internal = undeclared_value_references(vr)[-1]
        assert refused(lambda: fmu.getDirectionalDerivative([internal], k_vr, [1.0] * len(knowns)))
        assert refused(lambda: fmu.getDirectionalDerivative(u_vr, k_vr, [1.0]))
        assert refused(lambda: fmu.getAdjointDerivative(u_vr, k_vr, [1.0] * len(unknowns)))  # nSensitivity
    scale = np.abs(fd).max()
    assert np.abs(forward - fd).max() < 1e-7 * scale
    assert np.abs(adjoint - fd).max() < 1e-7 * scale
    # column by column too: the spring's entries (Ks / J, thousands) set the scale above, under which an error in
    # an O(1) entry (dx/dq, dx/dl[2]) would pass (measured: 3.8e-7 of the column's largest entry at most, the
    # central differences' own error)
    col = np.abs(fd).max(axis=0) + 1e-12
    assert (np.abs(forward - fd).max(axis=0) / col).max() < 2e-6
    assert (np.abs(adjoint - fd).max(axis=0) / col).max() < 2e-6
    # a call for some unknowns and knowns after calls of the other kind: the same as on a fresh instance. CasADi
    # left the sensitivities of the variables not asked for in its buffer, and the next call took them as seeds:
    # d x / d dq[1] (0) came out as -4243.7 after one adjoint call, d x / d q[1] by the adjoint 10.8 for -0.286
    i_x, j_q1, j_dq1 = unknowns.index("x"), knowns.index(plant.state_names[0]), knowns.index(plant.state_names[3])
    with me_instance(fmu_paths["me"], START) as (fmu, vr):
        for _ in range(2):
            fmu.getAdjointDerivative(u_vr, k_vr, list(np.ones(len(unknowns))), len(knowns))
            assert fmu.getDirectionalDerivative([vr["x"]], [vr[knowns[j_dq1]]], [1.0]) == [forward[i_x, j_dq1]]
            fmu.getDirectionalDerivative(u_vr, k_vr, list(np.ones(len(knowns))))
            assert fmu.getAdjointDerivative([vr["x"]], [vr[knowns[j_q1]]], [1.0], 1) == [adjoint[i_x, j_q1]]


def test_binary_exports_only_the_fmi_functions(fmu_paths, tmp_path):
    # CasADi's global names (evaluate, start, x_vr, var_offset, ...) were exported: loaded with RTLD_GLOBAL (as
    # some importers load), a second CasADi FMU bound to the first one's and computed its equations on its own
    # memory (the two-link chain's derivatives came out as the LWR4+ ones), silently
    import ctypes
    import zipfile

    from export.verify import FMI3_ME_FUNCTIONS

    with zipfile.ZipFile(fmu_paths["me"]) as zf:
        so = zf.extract("binaries/x86_64-linux/LWR4PlusPitch_me.so", tmp_path)
    lib = ctypes.CDLL(so)
    assert all(hasattr(lib, f) for f in FMI3_ME_FUNCTIONS + ["fmi3GetDirectionalDerivative", "fmi3GetAdjointDerivative"])
    internal = ["evaluate", "evaluate_forward", "start", "x_vr", "var_offset", "LWR4PlusPitch_me",
                "LWR4PlusPitch_me_checkout", "casadi_fmi3SetFloat64", "fmu_settable"]
    assert [name for name in internal if hasattr(lib, name)] == []


def test_what_the_fmu_does_not_provide_is_an_error_not_fatal(fmu_paths, capsys):
    # CasADi answered fmi3Fatal ("every instance is corrupted, stop"), even for fmi3GetBoolean with no value
    # references, a valid call an importer makes for each type (the CS FMU answers it fmi2OK)
    with me_instance(fmu_paths["me"]) as (fmu, vr):
        lib, c = fmu.dll, fmu.component
        for name in ("fmi3GetBoolean", "fmi3GetInt32", "fmi3SetString", "fmi3GetClock"):
            f = getattr(lib, name)
            f.restype = int
            args = [c, None, c_size_t(0), None] + ([] if name.endswith("Clock") else [c_size_t(0)])
            assert f(*args) == 0, name
            one, values = (f.argtypes[1]._type_ * 1)(vr["x"]), (f.argtypes[3]._type_ * 4)()
            args = [c, one, c_size_t(1), values] + ([] if name.endswith("Clock") else [c_size_t(1)])
            assert f(*args) == 3, name
        assert "fmi3GetBoolean: the FMU has no variable of this type" in capsys.readouterr().out
        state = c_void_p()
        lib.fmi3GetFMUState.restype = int
        assert lib.fmi3GetFMUState(c, byref(state)) == 3  # canGetAndSetFMUState is not declared
        assert "fmi3GetFMUState: not provided by this FMU" in capsys.readouterr().out
        assert np.isfinite(fmu.getFloat64([vr["x"]])[0])  # the instance goes on


def test_the_independent_variable_time_can_be_read(fmu_paths, capsys):
    """FMI 3.0 section 2.4.7.4: the independent variable's value is startTime, then what fmi3SetTime set, and an
    importer may read it by fmi3GetFloat64 (the Reference FMUs answer it). CasADi declared it with value reference
    4294967295 and refused to read it; it is not set by fmi3SetFloat64."""
    from fmpy import read_model_description

    md = read_model_description(str(fmu_paths["me"]))
    (time,) = [v for v in md.modelVariables if v.causality == "independent"]
    assert time.name == "time" and time.valueReference < 2**32 - 1
    with instantiated(fmu_paths["me"]) as (fmu, vr):
        assert vr["time"] == time.valueReference
        assert refused(lambda: fmu.getFloat64([vr["time"]]))     # not set before initialisation
        assert "time is not set before fmi3EnterInitializationMode" in capsys.readouterr().out
        fmu.enterInitializationMode(startTime=1.5)
        assert fmu.getFloat64([vr["time"]]) == [1.5]
        assert refused(lambda: fmu.setFloat64([vr["time"]], [2.0]))
        fmu.exitInitializationMode()
        fmu.enterContinuousTimeMode()
        fmu.setTime(2.25)
        x, q1 = fmu.getFloat64([vr["x"], vr["q[1]"]])
        assert fmu.getFloat64([vr["x"], vr["time"], vr["q[1]"]]) == [x, 2.25, q1]      # among other variables
        assert refused(lambda: fmu.getFloat64([vr["time"], 10_000]))                  # the others still checked
