"""FMI API behaviour of the FMUs that importers rely on, and a run in an independent C importer."""
from __future__ import annotations

import numpy as np
import pytest
from fmpy import simulate_fmu
from fmpy.fmi1 import FMICallException  # raised for FMI 2.0 and 3.0 calls too

from export.call_timer import build_call_timer, run_call_timer
from model import load_plant
from test_fmu_support import cs_instance, me_instance, me_derivatives

PLANT = "LWRPitch.LWR4PlusPitch"
START = {"q[1]": 0.4, "dq[2]": 0.3, "tau1": 40.0, "tau3": 0.5}


@pytest.fixture(scope="module")
def plant():
    return load_plant(PLANT)


def states(fmu, vr, plant):
    return np.array(fmu.getReal([vr[n] for n in plant.state_names]))


def test_reset_restores_start_values(fmu_paths, plant):
    with cs_instance(fmu_paths["cs"], START) as (fmu, vr):
        first = []
        for k in range(20):
            fmu.doStep(k * 1e-3, 1e-3)
        first = states(fmu, vr, plant)
        fmu.reset()
        defaults = states(fmu, vr, plant)
        assert np.array_equal(defaults, [v.start for v in plant.states])
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        fmu.setReal([vr[k] for k in START], list(START.values()))
        fmu.exitInitializationMode()
        for k in range(20):
            fmu.doStep(k * 1e-3, 1e-3)
        assert np.array_equal(states(fmu, vr, plant), first)


def test_fmu_state_save_restore_and_serialize(fmu_paths, plant):
    with cs_instance(fmu_paths["cs"], START) as (fmu, vr):
        fmu.doStep(0.0, 5e-3)
        saved = fmu.getFMUstate()
        blob = fmu.serializeFMUstate(saved)
        fmu.doStep(5e-3, 7e-3)
        after = states(fmu, vr, plant)
        fmu.setFMUstate(saved)
        fmu.doStep(5e-3, 7e-3)
        assert np.array_equal(states(fmu, vr, plant), after)
        restored = fmu.deSerializeFMUstate(blob)
        fmu.setFMUstate(restored)
        fmu.doStep(5e-3, 7e-3)
        assert np.array_equal(states(fmu, vr, plant), after)
        # the same state serializes to the same bytes, padding included (4 bytes were left as the buffer held them):
        # back at blob's state, taken into the buffer of `saved` overwritten with 0xFF first
        import ctypes

        fmu.setFMUstate(restored)
        size = ctypes.c_size_t()
        assert fmu.fmi2SerializedFMUstateSize(fmu.component, saved, ctypes.byref(size)) == 0
        ctypes.memset(saved.value, 0xFF, size.value)
        assert fmu.fmi2GetFMUstate(fmu.component, ctypes.byref(saved)) == 0
        assert bytes(fmu.serializeFMUstate(saved)) == bytes(blob)
        fmu.freeFMUstate(saved)
        fmu.freeFMUstate(restored)


def test_one_long_step_equals_many_internal_steps(fmu_paths, plant):
    """DoStep(H) = floor(H/h) internal steps + remainder: 1 step of 10 ms == 40 steps of 0.25 ms."""
    with cs_instance(fmu_paths["cs"], START) as (fmu, vr):
        fmu.doStep(0.0, 10e-3)
        long_step = states(fmu, vr, plant)
    with cs_instance(fmu_paths["cs"], START) as (fmu, vr):
        for k in range(40):
            fmu.doStep(k * 2.5e-4, 2.5e-4)
        short_steps = states(fmu, vr, plant)
    assert np.abs(long_step - short_steps).max() < 1e-13


def test_internal_step_is_a_parameter(fmu_paths, plant):
    """Changing rk4.h changes the result (slightly), a non-positive value is refused."""
    def run(h):
        with cs_instance(fmu_paths["cs"], {**START, "rk4.h": h}) as (fmu, vr):
            fmu.doStep(0.0, 0.2)
            return states(fmu, vr, plant)
    a, b = run(2.5e-4), run(1e-3)
    assert 1e-12 < np.abs(a - b).max() < 1e-1
    with cs_instance(fmu_paths["cs"]) as (fmu, vr):
        with pytest.raises(FMICallException):
            fmu.setReal([vr["rk4.h"]], [0.0])


def test_outputs_cannot_be_set_and_unknown_vr_is_refused(fmu_paths):
    with cs_instance(fmu_paths["cs"]) as (fmu, vr):
        with pytest.raises(FMICallException):
            fmu.setReal([vr["x"]], [1.0])
        with pytest.raises(FMICallException):
            fmu.getReal([10_000])
        # at the boundary: the references are 0..n-1, and n is one past the wrapper's array (FMU_NVAR)
        n = max(vr.values()) + 1
        assert sorted(vr.values()) == list(range(n))
        fmu.getReal([n - 1])
        for call in (lambda: fmu.getReal([n]), lambda: fmu.setReal([n], [0.0])):
            with pytest.raises(FMICallException):
                call()
        fmu.doStep(0.0, 1e-3)  # the instance is still usable


def test_a_step_from_another_time_than_the_fmus_is_refused(fmu_paths, capsys):
    # it was integrated as asked (a doStep at 5.0 s with the FMU at 0.2 s), shifting the run in time
    with cs_instance(fmu_paths["cs"]) as (fmu, vr):
        for k in range(200):
            fmu.doStep(k * 1e-3, 1e-3)
        with pytest.raises(FMICallException):
            fmu.doStep(5.0, 1e-3)
        fmu.doStep(0.2, 1e-3)          # refused, the instance is still usable from its own time
        state = fmu.getFMUstate()
        fmu.doStep(0.201, 1e-3)
        fmu.setFMUstate(state)         # a restored state's time is the FMU's time
        fmu.doStep(0.201, 1e-3)
        fmu.freeFMUstate(state)
        # a NaN time or step is an illegal argument (FMI 2.0 section 2.1.3): NaN had passed the time check and
        # become the FMU's time, after which a step from 0.202 went through
        for t, h in ((float("nan"), 1e-3), (0.202, float("nan")), (0.202, float("inf"))):
            with pytest.raises(FMICallException):
                fmu.doStep(t, h)
        fmu.doStep(0.202, 1e-3)
        assert fmu.getRealStatus(2) == pytest.approx(0.203)       # fmi2LastSuccessfulTime: a number
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave

    md = read_model_description(str(fmu_paths["cs"]))
    fmu = FMU2Slave(guid=md.guid, unzipDirectory=extract(str(fmu_paths["cs"])),
                    modelIdentifier=md.coSimulation.modelIdentifier, instanceName="nan-start")
    fmu.instantiate()
    try:
        with pytest.raises(FMICallException):
            fmu.setupExperiment(startTime=float("nan"))
        fmu.setupExperiment(startTime=0.0)
    finally:
        fmu.freeInstance()


def test_status_queries(fmu_paths):
    with cs_instance(fmu_paths["cs"], START, start_time=1.5) as (fmu, vr):
        fmu.doStep(1.5, 0.0123)
        assert fmu.getRealStatus(2) == pytest.approx(1.5123)  # fmi2LastSuccessfulTime
        assert not fmu.getBooleanStatus(3)  # fmi2Terminated


def test_divergence_is_reported(fmu_paths):
    """A far too large internal step makes RK4 blow up: DoStep fails with an error, not silent NaNs."""
    with cs_instance(fmu_paths["cs"], {**START, "rk4.h": 0.05}) as (fmu, vr):
        with pytest.raises(FMICallException):
            for k in range(400):
                fmu.doStep(k * 0.05, 0.05)
        # it diverged after good steps (not an FMU that refuses every step), and fmi2LastSuccessfulTime is where
        # the last good step ended (it was the end of the diverged one)
        assert k > 0
        assert fmu.getRealStatus(2) == pytest.approx(k * 0.05)


def test_a_failed_step_leaves_the_states_of_the_last_successful_time(fmu_paths, plant, capsys):
    """A step that diverges puts the states back where it began: those of fmi2LastSuccessfulTime (they had been
    left NaN, so the state the FMU reported as its last good one could not be read back)."""
    with cs_instance(fmu_paths["cs"], START) as (fmu, vr):
        for k in range(3):
            fmu.doStep(k * 1e-3, 1e-3)
        good = states(fmu, vr, plant)
        fmu.setReal([vr["tau3"]], [1e200])      # finite, so the setter takes it; the step overflows
        with pytest.raises(FMICallException):
            fmu.doStep(3e-3, 1e-3)
        assert fmu.getRealStatus(2) == pytest.approx(3e-3)
        assert np.array_equal(states(fmu, vr, plant), good)
    said = capsys.readouterr().out
    assert "is not finite after an internal step from t=0.003" in said
    # a cause a smaller step cannot mend is named too (a scenario's wrist.J = 0 had read as a step-size problem)
    assert "or a parameter makes the model singular, e.g. an inertia of 0" in said


def test_a_step_of_more_internal_steps_than_a_long_counts_is_refused(fmu_paths, capsys):
    """floor(H / h) is cast to a long: a step of 1e300 s (undefined beyond LONG_MAX) had run one internal step and
    reported a divergence. It is refused, naming the internal step."""
    with cs_instance(fmu_paths["cs"], START) as (fmu, vr):
        with pytest.raises(FMICallException):
            fmu.doStep(0.0, 1e300)
        assert "a communication step of 1e+300 s is" in capsys.readouterr().out
        assert fmu.getRealStatus(2) == 0.0


@pytest.mark.parametrize("kind", ["cs", "cs-me", "me"])
def test_a_parameter_that_makes_the_model_singular_is_refused_at_initialisation(fmu_paths, kind, capsys):
    """wrist.J = 0 is within its declared range (min = 0) but divides the motor's equation: the derivatives are
    NaN. The FMUs had returned them with OK, and the error surfaced later as a diverged integrator; now
    fmiExitInitializationMode refuses with fmiError, naming the derivative, where the importer can still change
    the parameter."""
    fmi_type = "ModelExchange" if kind != "cs" else "CoSimulation"
    path = fmu_paths["me" if kind == "me" else "cs"]
    with pytest.raises(FMICallException) as err:
        simulate_fmu(str(path), fmi_type=fmi_type, start_values={"wrist.J": 0.0}, stop_time=0.01)
    out = capsys.readouterr().out
    assert err.value.status == 3 and "ExitInitializationMode" in str(err.value)
    fn = "fmi2ExitInitializationMode: 'der(wrist.ddelta)' is" if kind != "me" else \
        "fmi3ExitInitializationMode: the derivative of 'wrist.ddelta' is"
    assert fn in out and "the model is singular there" in out, out


def test_states_outside_the_models_domain_are_a_discard_in_model_exchange(fmu_paths, plant, capsys):
    """An integrator's trial step can put the states where the equations are not finite (here a velocity of
    1e160 rad/s): in Model Exchange that is fmiDiscard (FMI 2.0 section 2.1.3, FMI 3.0 likewise: the integrator
    may retry with a smaller step), not fmiError, and the instance evaluates again at good states."""
    from test_fmu_fmi2_me import fmi2_model

    good = np.array([v.start for v in plant.states]) + 0.1
    bad = good.copy()
    bad[plant.state_names.index("dq[1]")] = 1e160
    with fmi2_model(fmu_paths["cs"], START) as (fmu, vr):
        with pytest.raises(FMICallException) as err:
            me_derivatives(fmu, bad)
        assert err.value.status == 2 and "outside the model's domain" in capsys.readouterr().out
        assert np.all(np.isfinite(me_derivatives(fmu, good)))
    with me_instance(fmu_paths["me"], START) as (fmu, vr):
        with pytest.raises(FMICallException) as err:
            me_derivatives(fmu, bad)
        assert err.value.status == 2 and "outside the model's domain" in capsys.readouterr().out
        assert np.all(np.isfinite(me_derivatives(fmu, good)))


def test_a_parameter_set_in_event_mode_that_makes_the_model_singular_is_an_error(fmu_paths, plant, capsys):
    """A tunable parameter set in Event Mode (wrist.J = 0, its declared min): the next evaluation's NaN is a
    singular model, fmiError, not the fmiDiscard of states outside the model's domain (a smaller step cannot help)."""
    from test_fmu_fmi2_me import fmi2_model

    x = np.array([v.start for v in plant.states]) + 0.1
    with fmi2_model(fmu_paths["cs"], START) as (fmu, vr):
        fmu.enterEventMode()
        fmu.setReal([vr["wrist.J"]], [0.0])
        fmu.enterContinuousTimeMode()
        with pytest.raises(FMICallException) as err:
            me_derivatives(fmu, x)
        assert err.value.status == 3 and "the model is singular there" in capsys.readouterr().out
    with me_instance(fmu_paths["me"], START) as (fmu, vr):
        fmu.enterEventMode()
        fmu.setFloat64([vr["wrist.J"]], [0.0])
        fmu.enterContinuousTimeMode()
        with pytest.raises(FMICallException) as err:
            me_derivatives(fmu, x)
        out = capsys.readouterr().out
        assert err.value.status == 3 and "fmi3GetContinuousStateDerivatives: 'wrist.ddelta' is" in out and \
            "the model is singular there" in out, out


def test_a_step_that_diverges_at_a_later_internal_step_leaves_the_states_of_its_start(fmu_paths, plant, capsys):
    """With a far too large internal step RK4 blows up within one communication step (at its fourth internal
    step here): the states go back to where that step began, not to where the failing internal step began, and the
    instance is in its error state (a further step is refused)."""
    with cs_instance(fmu_paths["cs"], {**START, "rk4.h": 0.05}) as (fmu, vr):
        start = states(fmu, vr, plant)
        with pytest.raises(FMICallException):
            fmu.doStep(0.0, 0.2)
        assert "is not finite after an internal step from t=0.15" in capsys.readouterr().out
        assert np.array_equal(states(fmu, vr, plant), start) and fmu.getRealStatus(2) == 0.0
        with pytest.raises(FMICallException):
            fmu.doStep(0.0, 0.2)
        assert "only allowed after fmi2ExitInitializationMode" in capsys.readouterr().out


def test_me_unknown_value_reference_is_refused(fmu_paths, plant):
    with me_instance(fmu_paths["me"]) as (fmu, vr):
        with pytest.raises(FMICallException):
            fmu.getFloat64([4_000_000])
        assert np.all(np.isfinite(me_derivatives(fmu, np.array([v.start for v in plant.states]))))


def test_parameters_outside_their_declared_range_are_refused(fmu_paths, plant):
    """The Modelica declarations' min= (a mass, a friction >= 0) are the FMUs' min attributes, and both FMUs
    refuse a value below it with an error instead of simulating a plant that is none."""
    from fmpy import read_model_description

    declared = {v.name: v.min for v in plant.parameters}
    assert declared["m[1]"] == 0.0 and declared["wrist.b"] == 0.0 and declared["wrist.w_eps"] > 0
    assert declared["z0"] == -np.inf          # no min= written: unbounded
    for kind in ("cs", "me"):
        md = {v.name: v for v in read_model_description(str(fmu_paths[kind])).modelVariables}
        assert float(md["m[1]"].min) == 0.0 and md["z0"].min is None
    with cs_instance(fmu_paths["cs"]) as (fmu, vr):
        fmu.setReal([vr["m[1]"]], [3.0])
        with pytest.raises(FMICallException):
            fmu.setReal([vr["m[1]"]], [-3.0])
    with me_instance(fmu_paths["me"], {"wrist.b": 0.5}) as (fmu, vr):  # a parameter is set before Continuous-Time Mode
        with pytest.raises(FMICallException):
            fmu.setFloat64([vr["wrist.b"]], [-0.5])


@pytest.fixture(scope="module")
def call_timer(tmp_path_factory):
    return build_call_timer(tmp_path_factory.mktemp("call_timer"))


def test_independent_c_importer_runs_cs_fmu_like_fmpy(fmu_paths, plant, call_timer):
    res = run_call_timer(call_timer, fmu_paths["cs"], calls=300, step=1e-3, set_values=START,
                         get=plant.state_names + ["x", "z"])
    ref = simulate_fmu(str(fmu_paths["cs"]), start_values=START, stop_time=0.3, output_interval=1e-3,
                       output=plant.state_names + ["x", "z"])
    # every value asked for was printed (the loop below checks only what the importer printed)
    assert set(res.values) == set(plant.state_names + ["x", "z"]), res.values
    for name, value in res.values.items():
        assert value == pytest.approx(ref[name][-1], rel=1e-12, abs=1e-12), name


def test_independent_c_importer_gets_me_derivatives(fmu_paths, plant, call_timer):
    res = run_call_timer(call_timer, fmu_paths["me"], calls=10, set_values=START)
    x = np.array([START.get(v.name, v.start) for v in plant.states])
    u = np.array([START.get(n, 0.0) for n in plant.input_names])
    expected = np.asarray(plant.ode(x, u, plant.parameter_vector())).ravel()
    assert len(res.derivatives) == len(expected), res.derivatives     # one per state, not broadcast
    assert np.abs(np.array(res.derivatives) - expected).max() <= 1e-12 * np.abs(expected).max()


NON_FINITE = [("wrist.Ks", float("nan")), ("m[1]", float("inf")), ("g", float("nan")), ("z0", -float("inf")),
              ("q[1]", float("nan")), ("wrist.ddelta", float("inf")), ("tau1", float("nan"))]


@pytest.mark.parametrize("kind", ["cs", "me"])
@pytest.mark.parametrize("name, value", NON_FINITE, ids=[f"{n}={v}" for n, v in NON_FINITE])
def test_non_finite_values_are_refused_when_set(fmu_paths, capsys, kind, name, value):
    """NaN passed every range comparison and +-Inf lies inside an unbounded range: both FMUs took them (a
    parameter, a state's start value, an input) and the run diverged later with a misleading message. Now
    the set call fails with an error and the FMU logs the variable's name."""
    function = "fmi2SetReal" if kind == "cs" else "fmi3SetFloat64"
    instance = cs_instance if kind == "cs" else me_instance
    with instance(fmu_paths[kind]) as (fmu, vr):
        setter = fmu.setReal if kind == "cs" else fmu.setFloat64
        with pytest.raises(FMICallException):
            setter([vr[name]], [value])
        assert f"{function}: '{name}' = {value} is not a finite number" in capsys.readouterr().out
    with pytest.raises(FMICallException):  # the user's call
        simulate_fmu(str(fmu_paths[kind]), start_values={name: value}, stop_time=0.01)
    assert f"'{name}' = {value} is not a finite number" in capsys.readouterr().out


def test_non_finite_internal_step_and_me_states_are_refused(fmu_paths, plant, capsys):
    with cs_instance(fmu_paths["cs"]) as (fmu, vr):
        with pytest.raises(FMICallException):
            fmu.setReal([vr["rk4.h"]], [float("inf")])
        assert "'rk4.h' = inf is not a finite number" in capsys.readouterr().out
        fmu.doStep(0.0, 1e-3)  # refused values left the instance as it was
    with me_instance(fmu_paths["me"]) as (fmu, vr):
        x = np.array([v.start for v in plant.states])
        x[plant.state_index("dq[2]")] = float("nan")
        with pytest.raises(FMICallException):
            me_derivatives(fmu, x)  # fmi3SetContinuousStates goes through the same check
        assert "'dq[2]' = nan is not a finite number" in capsys.readouterr().out


def test_me_range_refusal_is_logged_with_the_variable(fmu_paths, capsys):
    with me_instance(fmu_paths["me"]) as (fmu, vr):
        with pytest.raises(FMICallException):
            fmu.setFloat64([vr["wrist.b"]], [-0.5])
        assert "fmi3SetFloat64: 'wrist.b' = -0.5 is outside its declared range [0, inf]" in capsys.readouterr().out


def test_cs_calls_follow_the_fmi2_state_machine(fmu_paths, plant, capsys):
    # a state was set mid-run (the integration jumped without the master knowing), a parameter after
    # fmi2Terminate, and fmi2Terminate was accepted before initialisation and twice
    with cs_instance(fmu_paths["cs"], START) as (fmu, vr):
        fmu.doStep(0.0, 1e-3)
        before = states(fmu, vr, plant)
        with pytest.raises(FMICallException):
            fmu.setReal([vr["q[1]"]], [0.0])
        assert "'q[1]' is a state (initial=\"exact\"): settable only before fmi2ExitInitializationMode" \
            in capsys.readouterr().out
        assert np.array_equal(states(fmu, vr, plant), before)
        fmu.setReal([vr["tau1"], vr["wrist.Ks"]], [10.0, 600.0])  # inputs and tunable parameters mid-run
        fmu.doStep(1e-3, 1e-3)
        fmu.terminate()
        with pytest.raises(FMICallException):
            fmu.setReal([vr["wrist.Ks"]], [700.0])
        with pytest.raises(FMICallException):
            fmu.terminate()
        assert "fmi2Terminate: only allowed after fmi2ExitInitializationMode, once" in capsys.readouterr().out
        assert fmu.getReal([vr["wrist.Ks"]]) == [600.0]  # results can still be read
        fmu.reset()
        fmu.setupExperiment(startTime=0.0)
        with pytest.raises(FMICallException):
            fmu.terminate()  # before initialisation
        fmu.setReal([vr["q[1]"]], [0.2])  # a start value, before initialisation
        fmu.enterInitializationMode()
        fmu.exitInitializationMode()
        assert fmu.getReal([vr["q[1]"]]) == [0.2]
