"""The FMI 2.0 FMU's Model Exchange interface (export/c/fmi2_wrapper.c), as an FMI 2.0 importer uses it (FMPy,
Simulink, OMSimulator, Dymola): the same equations as the FMI 3.0 ME FMU and the FMU's own Co-Simulation, the FMI
2.0 ME state machine, and the calls of one interface refused on an instance of the other."""
from __future__ import annotations

import contextlib
import shutil
from ctypes import POINTER, c_double

import numpy as np
import pytest
from fmpy import read_model_description, simulate_fmu
from fmpy.fmi1 import FMICallException

from model import load_plant
from test_fmu_me_api import PLANT, START
from test_fmu_support import me_derivatives, me_instance


@pytest.fixture(scope="module")
def plant():
    return load_plant(PLANT)


@contextlib.contextmanager
def fmi2_model(path, start: dict[str, float] | None = None, initialise: bool = True):
    """An FMI 2.0 ME instance of the `_cs.fmu`: initialised and in Continuous-Time Mode, or (initialise False) just
    instantiated; (fmu, {name: vr})."""
    from fmpy import extract
    from fmpy.fmi2 import FMU2Model

    md = read_model_description(str(path))
    unzipdir = extract(str(path))
    fmu = FMU2Model(guid=md.guid, unzipDirectory=unzipdir, modelIdentifier=md.modelExchange.modelIdentifier,
                    instanceName="test")
    fmu.instantiate()
    vr = {v.name: v.valueReference for v in md.modelVariables}
    try:
        if initialise:
            fmu.setupExperiment(startTime=0.0)
            if start:
                fmu.setReal([vr[k] for k in start], [float(v) for v in start.values()])
            fmu.enterInitializationMode()
            fmu.exitInitializationMode()
            fmu.newDiscreteStates()
            fmu.enterContinuousTimeMode()
        yield fmu, vr
    finally:
        fmu.freeInstance()
        shutil.rmtree(unzipdir, ignore_errors=True)


def do_step(fmu, t: float, h: float) -> int:
    """fmi2DoStep by hand (fmpy's FMU2Model binds only the Model Exchange functions): its status."""
    from ctypes import c_double, c_int, c_void_p

    f = fmu.dll.fmi2DoStep
    f.argtypes, f.restype = [c_void_p, c_double, c_double, c_int], c_int
    return f(fmu.component, t, h, 1)


def refused(call) -> bool:
    try:
        call()
    except FMICallException as exc:
        return exc.status == 3  # fmi2Error: refused, the instance stays usable
    return False


def test_one_fmi2_fmu_declares_both_interfaces_in_one_binary(fmu_paths):
    md = read_model_description(str(fmu_paths["cs"]))
    assert md.fmiVersion == "2.0"
    assert md.modelExchange.modelIdentifier == md.coSimulation.modelIdentifier == "LWR4PlusPitch_cs"
    assert md.numberOfEventIndicators == 0
    assert not md.modelExchange.needsCompletedIntegratorStep    # completedIntegratorStepNotNeeded="true"


def test_the_derivatives_are_the_fmi3_fmus(fmu_paths, plant):
    """At the same states, inputs and parameters: bit for bit the FMI 3.0 ME FMU's (the same CasADi expressions)."""
    rng = np.random.default_rng(3)
    x0 = np.array([v.start for v in plant.states]) + 0.3 * rng.standard_normal(len(plant.states))
    params = {"wrist.Ks": 750.0, "tau1": 12.0, "tau2": -4.0, "tau3": 1.5}
    with fmi2_model(fmu_paths["cs"], params) as (fmu2, _), me_instance(fmu_paths["me"], params) as (fmu3, _):
        for k in range(5):
            x = x0 + 0.1 * k
            assert np.array_equal(me_derivatives(fmu2, x), me_derivatives(fmu3, x))


def test_fmpy_integrates_the_model_exchange_like_the_fmi3_fmu_and_the_co_simulation(fmu_paths, plant):
    """FMPy's own solvers, as another tool would: its CVode on the FMI 2.0 ME gives the FMI 3.0 ME's trajectory to
    1e-12 and the FMU's own RK4 co-simulation's (on a fine internal step) to 1e-6 (CVode's own error there); its Euler runs it too."""
    kw = dict(start_values=START, stop_time=0.3, output_interval=1e-3, output=plant.state_names)
    me2 = simulate_fmu(str(fmu_paths["cs"]), fmi_type="ModelExchange", relative_tolerance=1e-12, **kw)
    me3 = simulate_fmu(str(fmu_paths["me"]), relative_tolerance=1e-12, **kw)
    # the co-simulation's RK4 on a tenth of its default internal step: its error 1e4 times smaller
    cs = simulate_fmu(str(fmu_paths["cs"]), fmi_type="CoSimulation", **{**kw, "start_values": {**START, "rk4.h": 2.5e-5}})
    rows = lambda r: np.array([list(row)[1:] for row in r])  # noqa: E731
    assert len(me2) == len(me3) == len(cs)
    assert np.abs(rows(me2) - rows(me3)).max() < 1e-12
    assert np.abs(rows(me2) - rows(cs)).max() < 1e-6
    euler = simulate_fmu(str(fmu_paths["cs"]), fmi_type="ModelExchange", solver="Euler", step_size=1e-5,
                         **{**kw, "stop_time": 0.05})
    assert np.isfinite(rows(euler)).all() and len(euler) == 51


def test_the_fmi2_model_exchange_state_machine(fmu_paths, capsys):
    """Each call only where FMI 2.0 ME allows it: fmi2Error and a log message, the instance still usable."""
    with fmi2_model(fmu_paths["cs"], initialise=False) as (fmu, vr):
        assert refused(fmu.enterContinuousTimeMode)
        assert refused(lambda: fmu.setTime(0.5))
        assert refused(fmu.terminate)
        assert "fmi2EnterContinuousTimeMode: not allowed in this state" in capsys.readouterr().out
        fmu.setupExperiment(startTime=0.0)
        fmu.setReal([vr["q[1]"], vr["wrist.Ks"]], [0.3, 500.0])     # a start value, a parameter
        fmu.enterInitializationMode()
        nx = read_model_description(str(fmu_paths["cs"])).numberOfContinuousStates
        x = np.zeros(nx)
        fmu.getContinuousStates(x.ctypes.data_as(POINTER(c_double)), nx)    # the initial states, before they are final
        assert x[0] == 0.3
        fmu.exitInitializationMode()                                 # -> Event Mode
        assert refused(lambda: fmu.setReal([vr["q[1]"]], [0.0]))     # a state, after initialisation
        assert "then by fmi2SetContinuousStates" in capsys.readouterr().out
        fmu.setReal([vr["wrist.Ks"]], [600.0])                       # a tunable parameter, in Event Mode
        assert fmu.newDiscreteStates()[:2] == (False, False)         # nothing to iterate, no termination
        fmu.enterContinuousTimeMode()
        assert refused(fmu.newDiscreteStates)
        assert refused(lambda: fmu.setReal([vr["wrist.Ks"]], [700.0]))
        assert "settable in Event Mode, not in Continuous-Time Mode" in capsys.readouterr().out
        assert do_step(fmu, 0.0, 1e-3) == 3                          # a CS call on a ME instance
        assert "a Model Exchange instance is not stepped" in capsys.readouterr().out
        fmu.setReal([vr["tau1"]], [3.0])                             # an input, in Continuous-Time Mode
        fmu.setTime(0.1)
        assert fmu.completedIntegratorStep() == (False, False)
        assert fmu.getReal([vr["q[1]"], vr["wrist.Ks"], vr["tau1"]]) == [0.3, 600.0, 3.0]
        assert refused(lambda: fmu.getContinuousStates(x.ctypes.data_as(POINTER(c_double)), nx - 1))
        assert f"{nx - 1} states asked for, the FMU has {nx}" in capsys.readouterr().out
        assert refused(lambda: me_derivatives(fmu, np.full(nx, np.nan)))
        assert "is not a finite number" in capsys.readouterr().out
        fmu.enterEventMode()
        fmu.enterContinuousTimeMode()
        fmu.terminate()
        assert refused(fmu.enterEventMode)
        fmu.reset()                                                  # -> Instantiated, start values
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        fmu.exitInitializationMode()
        starts = {v.name: float(v.start) for v in read_model_description(str(fmu_paths["cs"])).modelVariables
                  if v.name in ("q[1]", "wrist.Ks")}
        assert starts["wrist.Ks"] != 600.0 and starts["q[1]"] != 0.3
        assert fmu.getReal([vr["q[1]"], vr["wrist.Ks"]]) == [starts["q[1]"], starts["wrist.Ks"]]


def test_model_exchange_calls_are_refused_on_a_co_simulation_instance(fmu_paths, capsys):
    from test_fmu_support import cs_instance

    from ctypes import c_int, c_void_p

    with cs_instance(fmu_paths["cs"], START) as (fmu, vr):
        for call in ("fmi2EnterEventMode", "fmi2EnterContinuousTimeMode"):
            f = getattr(fmu.dll, call)
            f.argtypes, f.restype = [c_void_p], c_int
            assert f(fmu.component) == 3
        assert "a Co-Simulation instance has no Model Exchange functions" in capsys.readouterr().out
        fmu.doStep(0.0, 1e-3)           # still usable


def test_an_fmu_state_of_one_interface_is_refused_by_the_other(fmu_paths, capsys):
    """fmi2SetFMUstate of a Co-Simulation instance's state on a Model Exchange instance (deserialized there) left it
    in a mode of the other interface, where every Model Exchange call was refused."""
    from test_fmu_support import cs_instance

    with cs_instance(fmu_paths["cs"], START) as (cs, _):
        blob = cs.serializeFMUstate(cs.getFMUstate())
    with fmi2_model(fmu_paths["cs"], START) as (fmu, vr):
        state = fmu.deSerializeFMUstate(blob)
        assert refused(lambda: fmu.setFMUstate(state))
        assert "fmi2SetFMUstate: a state of a Co-Simulation instance, this is a Model Exchange one" in \
            capsys.readouterr().out
        own = fmu.getFMUstate()
        fmu.setFMUstate(own)                    # its own is taken
        fmu.enterEventMode()
        me_blob = fmu.serializeFMUstate(own)
        fmu.freeFMUstate(state)
        fmu.freeFMUstate(own)
        assert refused(lambda: fmu.deSerializeFMUstate(me_blob[:-8]))
        assert "fmi2DeSerializeFMUstate: " in capsys.readouterr().out
    with cs_instance(fmu_paths["cs"], START) as (cs, _):     # and the other way round
        state = cs.deSerializeFMUstate(me_blob)
        assert refused(lambda: cs.setFMUstate(state))
        assert "a state of a Model Exchange instance, this is a Co-Simulation one" in capsys.readouterr().out
        cs.freeFMUstate(state)
        cs.doStep(0.0, 1e-3)


def test_directional_derivatives_are_the_jacobian_of_the_equations(fmu_paths, plant, capsys):
    """fmi2GetDirectionalDerivative (providesDirectionalDerivative = true, both interfaces): for seeds on the states
    and inputs, and on a parameter in Initialization Mode, it is the Jacobian of the derivatives and outputs by
    central differences (an FMI 2.0 importer's implicit integrator had had to take those itself); a parameter after
    initialisation, or an unknown that is no derivative or output, is refused with a message."""
    from fmpy import read_model_description

    md = read_model_description(str(fmu_paths["cs"]))
    assert md.modelExchange.providesDirectionalDerivative and md.coSimulation.providesDirectionalDerivative
    start = {**START, "q[2]": 0.6, "dq[3]": -0.8, "wrist.delta": 0.05}
    unknowns = [f"der({n})" for n in plant.state_names] + list(plant.output_names)
    knowns = list(plant.state_names) + list(plant.input_names)
    rng = np.random.default_rng(5)
    seed = rng.normal(size=len(knowns))

    nx = len(plant.state_names)
    x0 = np.array([start.get(k, 0.0) for k in plant.state_names])
    u0 = np.array([start.get(k, 0.0) for k in plant.input_names])

    def values_at(fmu, vr, offset):
        x = (x0 + offset[:nx]).astype(float)
        fmu.setContinuousStates((c_double * nx)(*x), nx)
        fmu.setReal([vr[k] for k in plant.input_names], list(u0 + offset[nx:]))
        return np.array(fmu.getReal([vr[n] for n in unknowns]))

    with fmi2_model(fmu_paths["cs"], start) as (fmu, vr):
        values_at(fmu, vr, 0 * seed)
        d = np.array(fmu.getDirectionalDerivative([vr[n] for n in unknowns], [vr[k] for k in knowns], list(seed)))
        h = 1e-6
        fd = (values_at(fmu, vr, h * seed) - values_at(fmu, vr, -h * seed)) / (2 * h)
        scale = np.maximum(1.0, np.abs(fd))
        assert np.max(np.abs(d - fd) / scale) < 1e-5, np.max(np.abs(d - fd) / scale)
        assert np.max(np.abs(d)) > 1.0      # the seed moves them
        with pytest.raises(FMICallException):
            fmu.getDirectionalDerivative([vr[unknowns[0]]], [vr["wrist.Ks"]], [1.0])
        assert "known" in capsys.readouterr().out
        with pytest.raises(FMICallException):
            fmu.getDirectionalDerivative([vr["q[1]"]], [vr["q[1]"]], [1.0])
        assert "is not a derivative or an output" in capsys.readouterr().out
    # a parameter is a known in Initialization Mode: d der(wrist.ddelta) / d wrist.Ks by differences
    with fmi2_model(fmu_paths["cs"], initialise=False) as (fmu, vr):
        fmu.setupExperiment(startTime=0.0)
        fmu.setReal([vr[k] for k in start], list(start.values()))
        fmu.enterInitializationMode()
        target = vr["der(wrist.ddelta)"]
        d = fmu.getDirectionalDerivative([target], [vr["wrist.Ks"]], [1.0])[0]
        ks = fmu.getReal([vr["wrist.Ks"]])[0]
        vals = []
        for k in (ks + 1e-3, ks - 1e-3):
            fmu.setReal([vr["wrist.Ks"]], [k])
            vals.append(fmu.getReal([target])[0])
        assert d == pytest.approx((vals[0] - vals[1]) / 2e-3, rel=1e-6)
