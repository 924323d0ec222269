"""The FMUs compute the plant of the Modelica source: reference, order, energy, derivatives, parameters.

Reference: scipy DOP853 of plant.ode at rtol = atol = 1e-12 (test_fmu_support).
Scenario: nonzero initial state (bent, moving arm, wrist spring pre-loaded),
constant torques that about hold the arm plus a push, 2 s.
"""
from __future__ import annotations

import numpy as np
import pytest

from model import load_plant
from test_fmu_support import (
    constant_inputs,
    cs_instance,
    energy_function,
    frictionless,
    initial_state,
    me_derivatives,
    me_instance,
    reference,
    simulate_states,
    start_values,
)

PLANT = "LWRPitch.LWR4PlusPitch"
T_END = 2.0
INTERVAL = 0.01


@pytest.fixture(scope="module")
def plant():
    return load_plant(PLANT)


@pytest.fixture(scope="module")
def scenario(plant):
    x0 = initial_state(plant)
    u = constant_inputs(plant, x0)
    t = np.round(np.arange(0.0, T_END + INTERVAL / 2, INTERVAL), 12)
    return dict(x0=x0, u=u, t=t, ref=reference(plant, x0, u, plant.parameter_vector(), t))


def test_me_matches_reference(fmu_paths, plant, scenario):
    """Max state error <= 1e-6 over 2 s under fmpy's CVode at rtol 1e-13."""
    t, X = simulate_states(fmu_paths["me"], plant, start_values(plant, scenario["x0"], scenario["u"]),
                           T_END, INTERVAL, relative_tolerance=1e-13, solver="CVode")
    assert np.allclose(t, scenario["t"])
    err = np.abs(X - scenario["ref"]).max()
    print(f"\nME FMU (CVode rtol 1e-13) max state error vs DOP853 reference over {T_END} s: {err:.2e}")
    assert err <= 1e-6
    assert np.ptp(scenario["ref"], axis=0).min() > 0.05, "scenario does not move every state"


def cs_error(path, plant, scenario, h):
    sv = start_values(plant, scenario["x0"], scenario["u"], {"rk4.h": h})
    _, X = simulate_states(path, plant, sv, T_END, INTERVAL)
    return np.abs(X - scenario["ref"]).max()


def test_cs_error_has_rk4_order(fmu_paths, plant, scenario):
    """Halving the internal step cuts the error ~16x (classical RK4, order 4)."""
    errors = {h: cs_error(fmu_paths["cs"], plant, scenario, h) for h in (1e-3, 5e-4, 2.5e-4)}
    r1 = errors[1e-3] / errors[5e-4]
    r2 = errors[5e-4] / errors[2.5e-4]
    print("\nCS FMU max state error: " + ", ".join(f"h={h:g}: {e:.2e}" for h, e in errors.items())
          + f"; ratios {r1:.1f}, {r2:.1f}")
    assert 12 < r1 < 20 and 12 < r2 < 20
    assert errors[2.5e-4] < 1e-3


def test_cs_default_step_accuracy(fmu_paths, plant, scenario):
    """Default internal step (0.25 ms), 1 ms communication step: error small against the 2 s reference."""
    sv = start_values(plant, scenario["x0"], scenario["u"])
    t, X = simulate_states(fmu_paths["cs"], plant, sv, T_END, 1e-3)
    keep = np.isin(np.round(t, 9), np.round(scenario["t"], 9))
    err = np.abs(X[keep] - scenario["ref"]).max()
    print(f"\nCS FMU default step, 1 ms communication: max state error {err:.2e}")
    assert err < 1e-3


def test_cs_arbitrary_communication_steps(fmu_paths, plant, scenario):
    """Irregular communication steps (whole internal steps plus a remainder) land exactly on the reference."""
    rng = np.random.default_rng(3)
    steps = rng.uniform(1e-4, 7.3e-3, 400)
    steps = steps[np.cumsum(steps) < 1.0]
    times = np.concatenate([[0.0], np.cumsum(steps)])
    ref = reference(plant, scenario["x0"], scenario["u"], plant.parameter_vector(), times)
    sv = start_values(plant, scenario["x0"], scenario["u"])
    x_vrs = None
    errs = []
    with cs_instance(fmu_paths["cs"], sv) as (fmu, vr):
        x_vrs = [vr[n] for n in plant.state_names]
        for k, h in enumerate(steps):
            fmu.doStep(times[k], h)
            errs.append(np.abs(np.array(fmu.getReal(x_vrs)) - ref[k + 1]).max())
        assert fmu.getRealStatus(2) == pytest.approx(times[-1])  # fmi2LastSuccessfulTime
    print(f"\nCS FMU, {len(steps)} irregular communication steps: max state error {max(errs):.2e}")
    # RK4 at 0.25 ms over this 45 Hz wrist mode: ~1e-3 rad/s phase error on dq[3] per second
    assert max(errs) < 1e-3


def energy_drift(E, X):
    e = E(X)
    return np.abs(e - e[0]).max(), e[0]


def test_energy_is_conserved_without_friction_and_torque(fmu_paths, plant, scenario):
    """Friction and torques zero: T + V constant in the reference and in both FMUs (drift reported)."""
    overrides = frictionless(plant)
    p = plant.parameter_vector(overrides)
    E = energy_function(plant, p)
    u0 = np.zeros(len(plant.inputs))
    ref = reference(plant, scenario["x0"], u0, p, scenario["t"])
    sv = start_values(plant, scenario["x0"], u0, overrides)
    _, X_me = simulate_states(fmu_paths["me"], plant, sv, T_END, INTERVAL, relative_tolerance=1e-12)
    _, X_cs = simulate_states(fmu_paths["cs"], plant, sv, T_END, INTERVAL)
    drift_ref, e0 = energy_drift(E, ref)
    drift_me, _ = energy_drift(E, X_me)
    drift_cs, _ = energy_drift(E, X_cs)
    print(f"\nenergy E0 = {e0:.6f} J; max |E - E0| over {T_END} s: reference {drift_ref:.1e} J, "
          f"ME (CVode 1e-12) {drift_me:.1e} J, CS (RK4 0.25 ms) {drift_cs:.1e} J")
    assert drift_ref < 1e-8
    assert drift_me < 1e-6
    assert drift_cs < 1e-4


def test_energy_check_detects_dissipation(plant, scenario):
    """The energy function is not vacuous: viscous friction makes E fall."""
    p = plant.parameter_vector({**frictionless(plant), "b1": 0.5})
    E = energy_function(plant, p)
    e = E(reference(plant, scenario["x0"], np.zeros(len(plant.inputs)), p, scenario["t"]))
    assert e[-1] < e[0] - 1e-3
    assert np.all(np.diff(e) <= 1e-9)


def random_points(plant, n, seed):
    rng = np.random.default_rng(seed)
    x = rng.uniform(-np.pi, np.pi, (n, len(plant.states)))
    for name in plant.velocities:
        x[:, plant.state_index(name)] = rng.uniform(-5, 5, n)
    u = rng.uniform(-50, 50, (n, len(plant.inputs)))
    return x, u


def test_me_derivatives_equal_planner_model(fmu_paths, plant):
    """fmi3GetContinuousStateDerivatives == plant.ode to 1e-12 relative at 1000 random states and inputs."""
    x, u = random_points(plant, 1000, seed=1)
    p = plant.parameter_vector()
    expected = np.asarray(plant.ode.map(len(x))(x.T, u.T, p)).T
    got = np.empty_like(expected)
    with me_instance(fmu_paths["me"]) as (fmu, vr):
        u_vrs = [vr[n] for n in plant.input_names]
        for i in range(len(x)):
            fmu.setFloat64(u_vrs, list(u[i]))
            got[i] = me_derivatives(fmu, x[i])
    rel = np.abs(got - expected) / np.maximum(np.abs(expected), 1e-300)
    rel_vec = np.abs(got - expected).max(axis=1) / np.abs(expected).max(axis=1)
    print(f"\nME derivatives vs plant.ode at 1000 states: max componentwise rel {rel.max():.1e}, "
          f"max vector-relative {rel_vec.max():.1e}")
    assert rel_vec.max() <= 1e-12


def test_cs_derivatives_and_outputs_equal_planner_model(fmu_paths, plant):
    """The CS FMU's der(x) and outputs at given states equal plant.ode / plant.output."""
    x, u = random_points(plant, 200, seed=2)
    p = plant.parameter_vector()
    with cs_instance(fmu_paths["cs"]) as (fmu, vr):
        x_vrs = [vr[n] for n in plant.state_names]
        u_vrs = [vr[n] for n in plant.input_names]
        d_vrs = [vr[f"der({n})"] for n in plant.state_names]
        y_vrs = [vr[n] for n in plant.output_names]
        for i in range(len(x)):
            # a state is set in initialisation mode (the FMI 2.0 state machine refuses it after)
            fmu.reset()
            fmu.setupExperiment(startTime=0.0)
            fmu.enterInitializationMode()
            fmu.setReal(x_vrs + u_vrs, list(x[i]) + list(u[i]))
            dx = np.array(fmu.getReal(d_vrs))
            y = np.array(fmu.getReal(y_vrs))
            fmu.exitInitializationMode()
            ex_dx = np.asarray(plant.ode(x[i], u[i], p)).ravel()
            ex_y = np.asarray(plant.output(x[i], u[i], p)).ravel()
            assert np.abs(dx - ex_dx).max() <= 1e-12 * np.abs(ex_dx).max()
            assert np.abs(y - ex_y).max() <= 1e-12 * max(np.abs(ex_y).max(), 1.0)


def test_every_parameter_tunable_by_name(fmu_paths, plant):
    """Each parameter, set by name before initialisation, changes the FMUs exactly as it changes plant.ode/output."""
    base = {**{name: 0.1 for name in frictionless(plant)}}  # friction on, so w_eps etc. matter
    x, u = random_points(plant, 1, seed=4)
    x, u = x[0], u[0]
    for par in plant.parameters:
        overrides = {**base, par.name: par.value * 1.3 + 0.05}
        p_new = plant.parameter_vector(overrides)
        p_base = plant.parameter_vector(base)
        ex = np.concatenate([np.asarray(plant.ode(x, u, p_new)).ravel(), np.asarray(plant.output(x, u, p_new)).ravel()])
        ex_base = np.concatenate([np.asarray(plant.ode(x, u, p_base)).ravel(),
                                  np.asarray(plant.output(x, u, p_base)).ravel()])
        assert np.abs(ex - ex_base).max() > 1e-9, f"{par.name} has no effect at the test point"
        sv = {**overrides, **dict(zip(plant.state_names, x)), **dict(zip(plant.input_names, u))}
        with me_instance(fmu_paths["me"], sv) as (fmu, vr):
            dx = me_derivatives(fmu, x)
            y = np.array(fmu.getFloat64([vr[n] for n in plant.output_names]))
        got = np.concatenate([dx, y])
        assert np.abs(got - ex).max() <= 1e-12 * np.abs(ex).max(), f"ME FMU ignores parameter {par.name}"
        with cs_instance(fmu_paths["cs"], sv) as (fmu, vr):
            got = np.array(fmu.getReal([vr[f"der({n})"] for n in plant.state_names] + [vr[n] for n in plant.output_names]))
        assert np.abs(got - ex).max() <= 1e-12 * np.abs(ex).max(), f"CS FMU ignores parameter {par.name}"


@pytest.mark.parametrize("kind", ["me", "cs"])
def test_spring_stiffness_via_start_values(fmu_paths, plant, scenario, kind):
    """simulate_fmu(start_values={'wrist.Ks': 900}) follows the reference with Ks = 900, not 700."""
    t = scenario["t"][:51]
    ref_new = reference(plant, scenario["x0"], scenario["u"], plant.parameter_vector({"wrist.Ks": 900.0}), t)
    sv = start_values(plant, scenario["x0"], scenario["u"], {"wrist.Ks": 900.0})
    _, X = simulate_states(fmu_paths[kind], plant, sv, t[-1], INTERVAL, relative_tolerance=1e-12)
    err = np.abs(X - ref_new).max()
    assert err < (1e-6 if kind == "me" else 1e-3)
    assert np.abs(ref_new - scenario["ref"][:51]).max() > 100 * err
