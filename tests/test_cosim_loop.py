"""Co-simulation building blocks on a short synthetic plan: loops, controller, ball, sensors, packet loss.

The synthetic plan (cosim/synthetic_plan.py) is a dynamics-consistent trajectory of the
plant itself, so a correct master must reproduce it closely; it needs no planner run.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from cosim.ball import fly, vacuum_distance
from cosim.config import load_config
from cosim.run import CosimSession
from test_cosim_support import ROOT, synthetic_plan_dir

CONFIG = ROOT / "cosim" / "configs" / "default.toml"


@pytest.fixture(scope="session")
def synplan():
    return synthetic_plan_dir()


def _session(plan, fmu, integrator="fmu", scenario="nominal", loop="auto", **changes):
    """A session of the default config on `plan`. The synthetic plan has no braking, so the default extra_time
    ("braking") would simulate the client's stop after its release (run.STOP_WITHOUT_BRAKING_S); these tests are of
    the loops to the release, and a test of the time after it sets extra_time itself."""
    cfg = load_config(CONFIG, scenario=scenario, integrator=integrator)
    cfg.loop, cfg.progress, cfg.extra_time = loop, False, 0.0
    for k, v in changes.items():
        setattr(cfg, k, v)
    return CosimSession(cfg, plan, fmu)


@pytest.fixture(scope="session")
def cs_runs(synplan, fmu_paths):
    """Nominal run on the CS FMU with the compiled-tick loop and with the Python blocks."""
    out = {}
    for loop in ("auto", "python"):
        s = _session(synplan, fmu_paths["cs"], loop=loop)
        out[loop] = (s.run(), s.loop_used)
        s.close()
    return out


def test_compiled_tick_and_python_blocks_give_the_same_run(cs_runs):
    (fast, used_fast), (slow, used_slow) = cs_runs["auto"], cs_runs["python"]
    assert (used_fast, used_slow) == ("compiled", "python")
    # cosim/README says they agree to 1e-12: measured 2.2e-12 (states) and 6.9e-13 N m (torques) on this run
    assert np.max(np.abs(fast.log.y - slow.log.y)) < 1e-11
    assert np.max(np.abs(fast.log.tau_applied - slow.log.tau_applied)) < 1e-11


def test_a_command_beyond_the_torque_limit_is_saturated_in_both_loops_and_counted(synplan, fmu_paths, tmp_path):
    """The law's saturation at +-tau_max (plan.json), the arm's last safety net: no test had a command beyond it,
    so either loop could drop the clip, and the metrics could count the clipped command, unnoticed. Here A2's
    limit is below its planned torque: both loops clip alike, the unclipped command is counted over the limit,
    and the torque-rate figures are the applied torques' own (recomputed from the log)."""
    import json
    import shutil

    from cosim.metrics import _violations

    plan = tmp_path / "plan"
    shutil.copytree(synplan, plan)
    doc = json.loads((plan / "plan.json").read_text())
    doc["limits"]["tau_max"][0] = 80.0          # the synthetic plan's tau1 peaks at 105 N m
    (plan / "plan.json").write_text(json.dumps(doc))
    runs = {}
    for loop in ("auto", "python"):
        s = _session(plan, fmu_paths["cs"], loop=loop)
        runs[loop] = (s.run(), s.loop_used, s)
        s.close()
    (fast, used_fast, s), (slow, used_slow, _) = runs["auto"], runs["python"]
    assert (used_fast, used_slow) == ("compiled", "python")
    tmax, step = s.plan.limits.tau_max, s.config.step
    for r in (fast, slow):
        log, m = r.log, r.metrics
        assert np.array_equal(log.tau_cmd, np.clip(log.tau_raw, -tmax, tmax))
        assert np.max(np.abs(log.tau_cmd[:, 0])) == tmax[0] < np.max(np.abs(log.tau_raw[:, 0]))
        k_rel, d = r.release["tick"] + 1, s.command_delay_ticks()
        acting = slice(0, k_rel - d)        # the commands that act before the release
        over = np.abs(log.tau_raw[acting]) > tmax + 1e-9
        assert m["limit_violations"]["torque"]["count"] == int(over.sum()) > 0
        assert m["commanded_torque_saturated_samples"] == int(np.any(over, axis=1).sum())
        rate = np.diff(log.tau_applied[:k_rel], axis=0) / step
        expected = _violations(rate, -s.plan.limits.tau_rate_max, s.plan.limits.tau_rate_max, ["tau1", "tau2", "tau3"])
        assert m["limit_violations"]["torque_rate"] == expected
    assert np.max(np.abs(fast.log.y - slow.log.y)) < 1e-9
    assert np.max(np.abs(fast.log.tau_cmd - slow.log.tau_cmd)) < 1e-8


def test_the_floor_clearance_is_checked_for_the_joints_and_the_ball_holder(synplan, fmu_paths, tmp_path):
    """plan.json limits.z_min (the planner's floor clearance of the moving joints and the ball holder) was drawn in
    the figures and never checked, though "no limit exceeded" claimed every limit of plan.json. Raised above the
    synthetic plan's lowest point, it is exceeded at the samples where a point is below it, and the checks fail."""
    import json
    import shutil

    from cosim.report import checks

    plan = tmp_path / "plan"
    shutil.copytree(synplan, plan)
    doc = json.loads((plan / "plan.json").read_text())
    s = _session(synplan, fmu_paths["cs"])
    r = s.run()
    s.close()
    q = r.log.y[:, r.layout["q"]]
    heights = np.array([s.kinematics.points(row)[1:, 1] for row in q])      # joints 2..n and the tool, row by row
    assert "height" not in r.metrics["limit_violations"]        # the synthetic plan names no z_min
    k_rel = r.release["tick"] + 1
    z_min = float(np.min(heights[:k_rel + 1])) + 0.01
    doc["limits"]["z_min"] = z_min
    (plan / "plan.json").write_text(json.dumps(doc))
    s = _session(plan, fmu_paths["cs"])
    m = s.run().metrics
    s.close()
    below = heights[:k_rel + 1] < z_min - 1e-9
    assert m["limit_violations"]["height"]["count"] == int(below.sum()) > 0
    names = ["joint 2", "joint 3", "ball holder"]
    assert m["limit_violations"]["height"]["worst_joint"] == names[int(np.argmin(heights[:k_rel + 1].min(axis=0)))]
    assert any(c.startswith("samples over a limit before the release: ") and "height" in c for c in checks(m))


def test_nominal_run_reproduces_a_dynamics_consistent_plan(cs_runs):
    m = cs_runs["auto"][0].metrics
    assert abs(m["distance_error_rel"]) < 1e-3
    assert max(m["max_tracking_error_deg"].values()) < 0.05
    assert all(v["count"] == 0 for v in m["limit_violations"].values())


def test_python_loop_with_losses_and_noise_matches_its_own_seed(synplan, fmu_paths):
    s = _session(synplan, fmu_paths["cs"], scenario="realistic")
    a, b = s.run(), s.run()  # the same FMU instance, reset between runs
    s.close()
    assert s.loop_used == "python"
    assert np.array_equal(a.log.y, b.log.y) and np.array_equal(a.log.command_lost, b.log.command_lost)
    assert a.metrics["commands_lost"] == int(a.log.command_lost.sum()) > 0
    # direct calls lose nothing themselves: every lost tick is one that the loss scenario dropped
    ts = a.metrics["transport_stats"]
    assert (ts["scenario_commands_dropped"], ts["scenario_status_dropped"]) == (a.metrics["commands_lost"],
                                                                             a.metrics["status_lost"])


def test_lossy_transport_drops_the_drawn_packets():
    from cosim.packet_loss import LossyTransport
    from cosim.transport import DirectTransport

    lossy = LossyTransport(DirectTransport(), 10, command_loss_rate=0.5, seed=3)
    cmds = []
    for k in range(10):
        got = lossy.exchange_command(k, k * 1e-3, f"cmd{k}")
        cmds.append(got)
    assert [c is None for c in cmds] == list(lossy.command_lost)
    assert lossy.stats()["scenario_commands_dropped"] == int(lossy.command_lost.sum())


@pytest.mark.parametrize("integrator", ["rk4", "rk4-python", "cvode"])
def test_model_exchange_integrators_agree_with_the_cs_fmu(synplan, fmu_paths, cs_runs, integrator):
    s = _session(synplan, fmu_paths["me"], integrator=integrator, substeps=4)
    r = s.run()
    s.close()
    cs = cs_runs["auto"][0]
    tol = 2e-6 if integrator == "cvode" else 1e-8  # RK4 h = 0.25 ms on both sides; CVode at rtol 1e-10
    assert np.max(np.abs(r.log.y[:, :8] - cs.log.y[:, :8])) < tol
    # the run records its integrator's own setting only (a cvode run was recorded as "3 sub-steps")
    rk4 = integrator.startswith("rk4")
    assert (r.metrics["substeps"], r.metrics["cvode_rtol"]) == ((4, None) if rk4 else (None, s.config.cvode_rtol))


def test_gravity_model_holds_the_arm_still(synplan, fmu_paths):
    """The controller's G(q) is the plant's static equilibrium: applied open loop, nothing moves."""
    s = _session(synplan, fmu_paths["cs"])
    q = s.plan.q[0]
    gravity, inertia = s.robot_model.evaluate(q.copy())
    ps = s.plant_side
    ps.reset(s.fmu_parameters(s.plant_parameters()), s.start_state(s.plant_parameters()))
    for _ in range(200):
        ps.set_inputs(gravity)
        ps.step()
    moved = np.max(np.abs(ps.outputs[:3] - q))
    s.close()
    assert moved < 1e-6
    # the apparent inertia of each drive (its damping d = 2 xi sqrt(k m)) is 1 / (M^-1)_ii of the plant's mass
    # matrix M = dr/dqdd (eq. (5)) at that pose, i the coordinate the input drives; the wrist's motor its rotor J
    import casadi as ca

    plant = s.plant
    p = plant.parameter_vector(s.plan.parameters)
    n = len(plant.positions)
    q_full = np.zeros(n)
    for k, name in enumerate(s.config.controller["link_coordinates"]):
        q_full[plant.positions.index(name)] = q[k]
    qdd = ca.SX.sym("qdd", n)
    M = np.array(ca.Function("M", [qdd], [ca.jacobian(plant.residual(q_full, np.zeros(n), qdd, np.zeros(len(
        plant.input_names)), p), qdd)])(np.zeros(n)))
    drives = [plant.positions.index(d) for d in s.config.controller["drive_coordinates"]]
    expected = 1.0 / np.diag(np.linalg.inv(M))[drives]
    np.testing.assert_allclose(inertia, expected, rtol=1e-9)
    assert inertia[2] == pytest.approx(p[plant.parameter_names.index("wrist.J")], rel=1e-12)


def test_a_spring_that_holds_no_torque_at_the_start_is_named(synplan, fmu_paths, tmp_path):
    """A scenario with the compliant joint's Ks = 0 (in its declared range [0, inf]) has no motor angle that holds
    the link at the plan's first pose at rest: a message naming scenario and motor, not the FMU's 'wrist.delta =
    nan' that the division gave."""
    from cosim.run import CosimError

    cfg_path = tmp_path / "slack.toml"
    cfg_path.write_text(CONFIG.read_text() + '\n[scenarios.slack]\ndescription = "no spring"\n'
                        'parameters = { "wrist.Ks" = 0.0 }\n')
    s = CosimSession(load_config(cfg_path, scenario="slack"), synplan, fmu_paths["cs"])
    try:
        with pytest.raises(CosimError, match=r"\[scenarios.slack\]: the plan starts at rest, but .* no angle of the "
                                             r"motor wrist.delta holds the link .* wrist.Ks = 0"):
            s.start_state(s.plant_parameters())
    finally:
        s.close()


def test_the_ball_that_flies_is_the_one_that_the_plant_carried(synplan, fmu_paths, tmp_path):
    """[ball] mass = "plan": the payload's mass in this run's plant, a scenario's too (it used to be the plan's)."""
    from cosim.run import CosimError

    planned = 0.057
    balls = (("heavy", 'parameters = { "m_tip" = 0.1 }', 0.1), ("scaled", 'mismatch = { "m_tip" = 2.0 }', 2 * planned),
             ("nominal_ball", "", planned))
    text = CONFIG.read_text().replace("drag = false", "drag = true")
    for name, table, _ in balls + (("no_ball", 'parameters = { "m_tip" = 0.0 }', 0.0),):
        text += f'\n[scenarios.{name}]\ndescription = "the ball"\n{table}\n'
    cfg_path = tmp_path / "balls.toml"
    cfg_path.write_text(text)
    for name, _, expected in balls:
        s = CosimSession(load_config(cfg_path, scenario=name), synplan, fmu_paths["cs"])
        try:
            assert s.plan.payload["mass"] == pytest.approx(planned)
            assert s.ball_mass == pytest.approx(expected) and s.payload_mass() == pytest.approx(expected)
            assert s.plant_parameters().get("m_tip", planned) == pytest.approx(expected)   # the FMU's m_tip
            assert s.payload_release().mass == pytest.approx(expected)      # metrics.json payload.mass
        finally:
            s.close()
    with pytest.raises(CosimError, match=r"\[scenarios.no_ball\] \(m_tip = 0\) is 0 kg: give the mass in kg for the drag"):
        CosimSession(load_config(cfg_path, scenario="no_ball"), synplan, fmu_paths["cs"])
    # without the drag no mass is used: a ball of 0 kg is no reason to refuse the run
    cfg_path.write_text(text.replace("drag = true", "drag = false"))
    s = CosimSession(load_config(cfg_path, scenario="no_ball"), synplan, fmu_paths["cs"])
    s.close()
    assert s.ball_mass is None


def test_ball_flight_vacuum_and_drag():
    x, z, xd, zd, g = 0.5, 1.2, 6.0, 4.0, 9.81
    f = fly(x, z, xd, zd, g)
    assert f.distance == pytest.approx(vacuum_distance(x, z, xd, zd, g))
    t_land = f.t[-1]
    assert z + zd * t_land - 0.5 * g * t_land**2 == pytest.approx(0.0, abs=1e-9)
    drag = fly(x, z, xd, zd, g, drag={"mass": 0.057, "radius": 0.0335, "drag_coefficient": 0.55, "air_density": 1.2})
    assert x < drag.distance < f.distance
    # against an integration of its own: F = -1/2 rho Cd A |v| v on a 57 g ball of 33.5 mm radius
    from scipy.integrate import solve_ivp

    k = 0.5 * 1.2 * 0.55 * math.pi * 0.0335**2 / 0.057

    def ball(_t, s):
        v = math.hypot(s[2], s[3])
        return [s[2], s[3], -k * v * s[2], -g - k * v * s[3]]

    def floor(_t, s):
        return s[1]
    floor.terminal, floor.direction = True, -1
    ref = solve_ivp(ball, (0, 10), [x, z, xd, zd], method="DOP853", events=floor, rtol=1e-12, atol=1e-12)
    assert drag.distance == pytest.approx(ref.y_events[0][0][0], rel=1e-8)
    # negligible drag -> the vacuum result
    tiny = fly(x, z, xd, zd, g, drag={"mass": 1e6, "radius": 0.0335, "drag_coefficient": 0.55, "air_density": 1.2})
    assert tiny.distance == pytest.approx(f.distance, rel=1e-6)
    # on the moon the ball flies farther: g is the caller's (the plan's release.g), no default
    assert fly(x, z, xd, zd, 1.62).distance > f.distance


def test_the_ball_flies_at_the_gravity_of_the_plan(synplan, fmu_paths, tmp_path):
    # the flight's gravity is plan.json release.g (the planner's [plant] gravity_parameter), not the plant's
    # parameter named g or a typed 9.81; a plan without release.g takes the plant's g (one of a plant without a g
    # is refused, naming release.g: cosim/plan.py)
    import json
    import shutil

    from cosim.plan import PlanMismatch, load_plan
    from model import load_plant

    plant = load_plant("LWRPitch.LWR4PlusPitch")
    assert load_plan(synplan, plant).g == pytest.approx(9.81)
    moved = tmp_path / "plan"
    shutil.copytree(synplan, moved)
    raw = json.loads((moved / "plan.json").read_text())
    del raw["release"]["g"]
    (moved / "plan.json").write_text(json.dumps(raw))
    assert load_plan(moved, plant).g == pytest.approx(float(plant.parameter_vector({})[plant.parameter_names.index("g")]))
    # the plant's g at the plan's parameters, not its default
    raw["parameters"] = {**raw["parameters"], "g": 9.7}
    (moved / "plan.json").write_text(json.dumps(raw))
    assert load_plan(moved, plant).g == 9.7
    raw["release"]["g"] = -9.81
    (moved / "plan.json").write_text(json.dumps(raw))
    with pytest.raises(PlanMismatch, match=r"release.g must be > 0, got -9.81"):
        load_plan(moved, plant)
    # a plan's own gravity is the flight's: the co-simulated release state flown at 9.0
    raw["release"]["g"] = 9.0
    (moved / "plan.json").write_text(json.dumps(raw))
    s = _session(moved, fmu_paths["cs"])
    m = s.run().metrics
    s.close()
    rel = m["release_state_cosim"]
    assert m["cosim_distance_m"] == pytest.approx(vacuum_distance(rel["x"], rel["z"], rel["xd"], rel["zd"], 9.0),
                                                  rel=1e-12)
    assert abs(m["cosim_distance_m"] - vacuum_distance(rel["x"], rel["z"], rel["xd"], rel["zd"], 9.81)) > 1e-3


def test_sensor_quantisation_and_noise_are_seeded():
    from cosim.sensors import JointSensors

    a = JointSensors(3, 50, resolution=1e-3, noise=1e-4, velocity_noise=1e-2, seed=7)
    b = JointSensors(3, 50, resolution=1e-3, noise=1e-4, velocity_noise=1e-2, seed=7)
    q, dq = np.array([0.1234567, -0.2, 1.0]), np.zeros(3)
    qa, dqa = a.measure(5, q, dq)
    qb, dqb = b.measure(5, q, dq)
    assert np.array_equal(qa, qb) and np.array_equal(dqa, dqb)
    assert np.allclose(qa / 1e-3, np.round(qa / 1e-3), atol=1e-9)  # on the encoder grid
    assert np.max(np.abs(qa - q)) < 1e-3
    c = JointSensors(3, 50, resolution=1e-3, noise=1e-4, velocity_noise=1e-2, seed=8)
    assert not np.array_equal(c.measure(5, q, dq)[1], dqa)


def test_damping_design_is_zero_without_stiffness():
    from cosim.impedance_controller import damping_coefficient

    d = damping_coefficient(np.array([2000.0, 0.0]), np.array([0.7, 0.7]), np.array([4.0, 0.39]))
    assert d[0] == pytest.approx(2 * 0.7 * math.sqrt(2000 * 4.0))
    assert d[1] == 0.0


def test_friction_compensation_is_the_plants_friction_at_the_planned_velocities():
    """robot_model.friction_compensation from the plant's equations: b v + fc tanh(v / w_eps) of the Modelica
    JointFriction, on the drive each friction belongs to (A2's on tau1, the wrist motor's on tau3), nothing
    where no friction is named (tau2)."""
    from model import load_plant
    from cosim.robot_model import friction_compensation

    plant = load_plant("LWRPitch.LWR4PlusPitch")
    rng = np.random.default_rng(1)
    q, dq = rng.uniform(-1, 1, (7, 3)), rng.uniform(-3, 3, (7, 3))
    mq, mdq = rng.uniform(-1, 1, (7, 1)), rng.uniform(-3, 3, (7, 1))
    dq[0, 0] = mdq[1, 0] = 1e-3          # within the smooth Coulomb's velocity scale (w_eps 0.01 rad/s)
    u = friction_compensation(plant, {"wrist.Ks": 200.0}, {"b1": 15.3, "fc1": 11.5, "wrist.b": 2.26, "wrist.fc": 4.72},
                              ["q[1]", "q[2]", "q[3]"], q, dq, mq, mdq)
    w_eps = 0.01
    np.testing.assert_allclose(u[:, 0], 15.3 * dq[:, 0] + 11.5 * np.tanh(dq[:, 0] / w_eps), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(u[:, 1], 0.0, atol=1e-12)
    np.testing.assert_allclose(u[:, 2], 2.26 * mdq[:, 0] + 4.72 * np.tanh(mdq[:, 0] / w_eps), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("loop", ["python", "auto"])
def test_an_fmu_that_fails_to_give_its_outputs_after_a_step_stops_the_run(synplan, fmu_paths, loop):
    """The outputs' read after each step (fmi2GetReal) had its status ignored, in both loops: an FMU of another
    tool that fails there gave the run the last outputs again, as if it had stepped."""
    from cosim.fmu_plant import FmuCallFailed

    s = _session(synplan, fmu_paths["cs"], loop=loop)
    ps = s.plant_side
    calls, failing_after = {"n": 0}, 100

    def failing(get):
        def call(*args):
            calls["n"] += 1
            return 3 if calls["n"] > failing_after else get(*args)
        return call

    if loop == "python":
        ps._get_real = failing(ps._get_real)
    else:
        raw = ps.raw_calls

        def raw_calls():
            (set_in, sh, st), step, (get_out, gh, gt) = raw()
            return (set_in, sh, st), step, (failing(get_out), gh, gt)
        ps.raw_calls = raw_calls
    try:
        # a failed simulation (the CLI's exit 3 with the partial log), not bad input
        with pytest.raises(FmuCallFailed, match=r"(fmi2GetReal of the outputs failed|reading of its outputs after the "
                                                r"step) .*0\.1") as caught:
            s.run()
        assert 0 < caught.value.partial_log.ticks <= failing_after     # what was simulated, kept
    finally:
        s.close()
    assert s.loop_used == ("compiled" if loop == "auto" else "python")


def test_fig4_draws_each_motor_against_its_reference(cs_runs, monkeypatch):
    """fig4_joints.png: besides the joints, the elastic joint's motor angle and velocity, planned and co-simulated
    (the motor runs open loop, so its velocity is what a model error moves first: make sweep), with its motor's
    velocity limit; each line the run's own data."""
    import matplotlib.pyplot as plt

    from cosim.figures import joints_figure

    result, _ = cs_runs["auto"]
    assert result.plan.limits.motor_dq_max is None      # the synthetic plan's: a motor limit of its own here
    monkeypatch.setattr(result.plan.limits, "motor_dq_max", np.array([3.0]))
    fig = joints_figure(result)
    try:
        lines = [{ln.get_label(): ln for ln in ax.get_lines()} for ax in fig.axes[:2]]
        y, L, k = result.log.y, result.layout, len(result.t) if result.metrics.get("after_release") else \
            result.release["tick"] + 2
        for ax, role in ((0, "motor_q"), (1, "motor_dq")):
            name = "delta3" if role == "motor_q" else "ddelta3"
            np.testing.assert_allclose(lines[ax][f"{name} co-sim"].get_ydata(), np.degrees(y[:k, L[role]][:, 0]))
            np.testing.assert_allclose(lines[ax][f"{name} plan"].get_ydata(), np.degrees(result.ref[role][:k, 0]))
        limit = lines[1]["motor limit 3"].get_ydata()
        assert limit[0] == pytest.approx(np.degrees(3.0))
    finally:
        plt.close(fig)


def _clearance_case(arm_at, ball_xz, radius=0.03, h=1e-3, n_ticks=200, release_tick=10, arm_radius=0.0):
    """metrics.ball_clearance on a made-up run: `arm_at(tb)` gives the arm's points (n + 1, 2) at the time tb after
    the release, `ball_xz(tb)` the ball's centre; the log's one column is the tick, which the stand-in kinematics
    maps back to the arm's points there."""
    from types import SimpleNamespace

    from cosim.ball import Flight
    from cosim.metrics import ball_clearance

    t = np.arange(n_ticks + 1) * h
    t_rel = (release_tick + 0.4) * h
    tf = np.linspace(0.0, 0.5, 2001)
    xz = np.array([ball_xz(x) for x in tf])
    flight = Flight(float(xz[-1, 0]), tf, xz[:, 0], xz[:, 1])
    kin = SimpleNamespace(all_points=lambda q: np.array([arm_at(t[int(k)] - t_rel) for k in q[:, 0]]))
    session = SimpleNamespace(kinematics=kin, layout={"q": slice(0, 1)},
                              config=SimpleNamespace(ball={"radius": radius, "arm_radius": arm_radius}),
                              time_after_release=lambda: 1.0)
    log = SimpleNamespace(y=np.arange(n_ticks + 1, dtype=float)[:, None], ticks=n_ticks)
    return ball_clearance(session, log, t, {"flight": flight, "tick": release_tick, "time": t_rel})


def test_the_ball_clearance_is_the_distance_from_the_ball_to_the_links():
    """metrics.ball_clearance: the ball's centre against each link as a segment, the first tick it is a radius
    away, and whether the arm comes back within a radius after that (a failed check), on made-up runs whose
    answer is known in closed form."""
    base = np.array([[0.0, 0.0], [0.0, 1.0]])

    def arm(tip):       # a link from (0, 1) to the holder at `tip`, after a fixed one from the origin
        return np.vstack([base, tip])

    # the holder stops at (1, 1), the ball flies off along +x at 1 m/s: a radius (0.03 m) away after 30 ms
    c = _clearance_case(lambda tb: arm([1.0, 1.0]), lambda tb: np.array([1.0 + tb, 1.0]))
    assert c["left_after_s"] == pytest.approx(0.030, abs=1.01e-3) and c["left_after_s"] >= 0.030 - 1e-12
    assert not c["comes_back"] and c["back_at_s"] is None and c["radius_m"] == 0.03 and c["links"] == 2
    assert c["simulated_s"] == pytest.approx(0.2 - 10.4e-3, abs=1e-12)     # the last tick after the release
    # with the arm's half-width the contact distance is the sum: 0.05 m, left after 50 ms
    c = _clearance_case(lambda tb: arm([1.0, 1.0]), lambda tb: np.array([1.0 + tb, 1.0]), arm_radius=0.02)
    assert c["contact_m"] == pytest.approx(0.05) and c["left_after_s"] == pytest.approx(0.050, abs=1.01e-3)
    # the ball rises past the link's middle: its distance is to the segment, not to the joints (0.5 m away)
    c = _clearance_case(lambda tb: arm([1.0, 1.0]), lambda tb: np.array([0.5, 1.0 + tb]))
    assert c["left_after_s"] == pytest.approx(0.030, abs=1.01e-3)
    # after the ball left (up and right at 0.63 m/s), the link swings up through it: the arm comes back (link 2)
    def tip_of(tb):
        return np.array([1.0, 1.0 + 1.5 * max(0.0, tb - 0.06)])

    def ball_of(tb):
        return np.array([1.0 + 0.2 * tb, 1.0 + 0.6 * tb])

    c = _clearance_case(lambda tb: arm(tip_of(tb)), ball_of)
    assert c["comes_back"] and c["back_link"] == 2
    # against the distance to the link sampled along it, at the ticks after the release (t_k - t_e)
    tb = np.arange(1, 190) * 1e-3 - 0.4e-3
    seg = np.linspace(0.0, 1.0, 20001)
    dist = np.array([np.min(np.hypot(seg * tip_of(x)[0] - ball_of(x)[0],
                                     1.0 + seg * (tip_of(x)[1] - 1.0) - ball_of(x)[1])) for x in tb])
    left = np.nonzero(dist >= 0.03)[0][0]
    back = left + np.nonzero(dist[left:] < 0.03)[0]
    assert c["left_after_s"] == pytest.approx(tb[left], abs=1e-9)
    assert c["back_at_s"] == pytest.approx(tb[back[0]], abs=1e-9)
    assert c["back_min_m"] == pytest.approx(dist[back].min(), abs=1e-6)
    # never a radius away in the simulated time: no leaving claimed, nothing to come back from
    c = _clearance_case(lambda tb: arm([1.0 + tb, 1.0]), lambda tb: np.array([1.0 + tb, 1.0]))
    assert c["left_after_s"] is None and not c["comes_back"]


def test_the_clearances_are_of_the_runs_own_arm(synplan, fmu_paths, tmp_path):
    """A scenario may change a link (here the last one 30 mm longer): the floor and ball clearances are the run's
    plant's (CosimSession.run_kinematics, whose tool point is the FMU's ball holder), the path variable the
    controller's model's, the plan's (session.kinematics). The plan's kinematics had put the ball 30 mm from the
    holder at the release, and the ball left the arm 50 ms early."""
    text = CONFIG.read_text()
    cfg_path = tmp_path / "long.toml"
    cfg_path.write_text(text + '\n[scenarios.long]\ndescription = "last link 30 mm longer"\n'
                               'parameters = { "l[3]" = 0.208 }\n')
    cfg = load_config(cfg_path, scenario="long")
    cfg.progress, cfg.extra_time = False, 0.2
    s = CosimSession(cfg, synplan, fmu_paths["cs"])
    try:
        r = s.run()
    finally:
        s.close()
    y, L = r.log.y, r.layout
    held = y[:: 50, L["q"]]
    np.testing.assert_allclose(s.run_kinematics.tool(held), y[:: 50, L["ee"]][:, :2], atol=1e-9)
    assert np.max(np.abs(s.kinematics.tool(held) - y[:: 50, L["ee"]][:, :2])) > 0.02
    np.testing.assert_allclose(s.run_kinematics.heights(held)[:, -1], y[:: 50, L["ee"]][:, 1], atol=1e-9)
    # the ball starts at the run's holder: a radius away within the ticks its speed needs, not at once
    c = r.metrics["ball_clearance"]
    speed = math.hypot(*r.release["state"][2:])
    assert c["left_after_s"] >= 0.8 * c["radius_m"] / speed


def test_the_measured_torque_rate_is_over_the_ticks_between_the_measurements():
    """The compliant joint's motor hold damps with d tau_msr/dt (pitch_client.py): after a lost status the last
    one received is two ticks old, and dividing by one tick had doubled the rate (2000 for 1000 N m/s)."""
    from cosim.pitch_client import measured_torque_rate
    from cosim.transport import JointStatus

    def status(k):      # the spring torque rising 1 N m per tick
        return JointStatus(k, np.zeros(3), np.zeros(3), np.array([0.0, 0.0, 1.0 * k]))

    h = 1e-3
    assert measured_torque_rate(None, status(0), h).tolist() == [0.0, 0.0, 0.0]
    assert measured_torque_rate(status(2), status(3), h)[2] == pytest.approx(1000.0)
    assert measured_torque_rate(status(2), status(4), h)[2] == pytest.approx(1000.0)     # status 3 lost
    assert measured_torque_rate(status(4), status(4), h).tolist() == [0.0, 0.0, 0.0]    # the same again


def test_the_client_computes_a_lost_status_tick_from_the_last_status_and_the_rate_over_the_gap(synplan, fmu_paths):
    """PitchClient.command through a lost status (None): the tick's command is the last status's, with the plan's
    reference of this tick and no torque rate; the next status's rate is over the two ticks since the last one.
    Checked against the motor hold's law written out (pitch_client.py: u = Ks (delta_hold - delta) - d (dq +
    dtau/dt / Ks)) on the compliant wrist, and against a client that lost nothing for the rigid joints."""
    from cosim.pitch_client import PitchClient
    from cosim.transport import JointStatus

    s = _session(synplan, fmu_paths["cs"])
    try:
        plan, model, h = s.plan, s.robot_model, 1e-3
        ctrl = s.config.controller

        def client():
            return PitchClient(model, plan.t, plan.q, plan.dq, plan.tau, 10, h, ctrl["stiffness"],
                               ctrl["damping_ratio"], ctrl["compliant"], hold_after=0.0, hold_compliant=True)
    finally:
        s.close()
    q, dq = plan.q[0] + np.array([0.01, -0.02, 0.03]), np.array([0.1, -0.2, 0.3])
    s1 = JointStatus(1, q, dq, np.array([5.0, 2.0, 0.4]))
    s3 = JointStatus(3, q + 0.001, dq, np.array([5.0, 2.0, 0.6]))     # the spring torque up 0.2 N m over 2 ticks
    lossy, steady = client(), client()
    mask, ks, d = lossy.hold_gains
    assert mask.tolist() == [False, False, True]
    lossy.command(1, s1)
    lost = lossy.command(2, None)
    # the rigid joints: as computed from s1 at tick 2 by a client that received it then
    steady.command(1, s1)
    again = steady.command(2, JointStatus(2, s1.q_msr, s1.dq_msr, s1.tau_msr))
    assert lost.seq == 2 and np.array_equal(lost.q_ref, lossy.q_ref[2])
    np.testing.assert_allclose(lost.tau_add[:2], again.tau_add[:2], rtol=0, atol=1e-12)
    # the wrist: no rate on the lost tick (the status did not change), the rate over 2 ticks on the next
    delta1, delta3 = s1.q_msr + s1.tau_msr / ks, s3.q_msr + s3.tau_msr / ks
    gravity, _ = model.evaluate(s1.q_msr)
    base1 = -gravity + lossy.tau_ref[2]         # the feed-forward of tick 2: in the hold, G(q_hold)
    assert lost.tau_add[2] == pytest.approx(base1[2] + (ks * (delta1 - delta1) - d * s1.dq_msr)[2], abs=1e-12)
    nxt = lossy.command(3, s3)
    gravity3, _ = model.evaluate(s3.q_msr)
    rate = (s3.tau_msr - s1.tau_msr) / (2 * h)
    assert rate[2] == pytest.approx(100.0)
    hold = ks * (delta1 - delta3) - d * (s3.dq_msr + rate / ks)
    assert nxt.tau_add[2] == pytest.approx(-gravity3[2] + lossy.tau_ref[3][2] + hold[2], abs=1e-12)


def test_a_torque_is_checked_in_the_span_it_acts_in_after_the_command_delay():
    """Before/after the release (metrics._run_violations): the command computed at tick k acts over
    [t_k+d, t_k+d+1); it had been counted by the tick it was computed at, so a command computed at the release's
    tick, which acts after it, was counted before it."""
    from types import SimpleNamespace

    from cosim.metrics import _run_violations

    n, ticks, delay = 2, 10, 2
    lim = SimpleNamespace(q_min=-np.ones(n), q_max=np.ones(n), dq_max=np.ones(n), tau_max=np.ones(n),
                          tau_rate_max=None, motor_q_min=None, motor_dq_max=None, z_min=None)
    session = SimpleNamespace(plan=SimpleNamespace(limits=lim, n_joints=n), config=SimpleNamespace(step=1e-3),
                              layout={"q": slice(0, n), "dq": slice(n, 2 * n), "motor_q": slice(0, 0),
                                      "motor_dq": slice(0, 0)},
                              elastic_joints=[], command_delay_ticks=lambda: delay)
    raw = np.zeros((ticks, n))
    raw[4, 1] = 2.0                     # computed at tick 4, acts over [t_6, t_7)
    log = SimpleNamespace(y=np.zeros((ticks + 1, 2 * n)), tau_raw=raw, tau_applied=np.zeros((ticks, n)),
                          ticks=ticks)
    count = [_run_violations(session, log, slice(0, k + 1), slice(0, k))["torque"]["count"] for k in (6, 7)]
    after = [_run_violations(session, log, slice(k + 1, None), slice(k, None))["torque"]["count"] for k in (6, 7)]
    assert count == [0, 1] and after == [1, 0]
    # the last `delay` commands, computed in the final ticks, never act: not counted after the release either
    raw[:] = 0.0
    raw[ticks - 1, 0] = 2.0
    assert _run_violations(session, log, slice(7, None), slice(6, None))["torque"]["count"] == 0
    raw[ticks - 1 - delay, 0] = 2.0     # computed at tick 7, acts over the last tick [t_9, t_10)
    assert _run_violations(session, log, slice(7, None), slice(6, None))["torque"]["count"] == 1


def test_limit_violations_give_the_worst_excess_in_units_and_relative_to_the_limit():
    from cosim.metrics import _violations

    v = _violations(np.array([[0.5, 4.8], [1.1, -0.1]]), [-1.0, -4.0], [1.0, 4.0], ["q1", "q2"])
    assert v["count"] == 2 and v["worst_joint"] == "q2"
    assert v["worst_excess"] == pytest.approx(0.8) and v["worst_excess_of_limit"] == pytest.approx(0.2)
    assert _violations(np.zeros((3, 2)), -1.0, 1.0, ["q1", "q2"])["worst_excess_of_limit"] == 0.0
    # an excess of a micro-unit is one (the threshold is round-off only, 1e-9), one of 1e-10 is not
    small = _violations(np.array([[1.0 + 1e-6, 0.0], [1.0 + 1e-10, -1.0 - 2e-6]]), -1.0, 1.0, ["q1", "q2"])
    assert small["count"] == 2 and small["worst_joint"] == "q2" and small["worst_excess"] == pytest.approx(2e-6)
    # how close each joint came: q1 over by 0.1 (110 % of its limit), q2 within 0.2 of it (mid-range 0)
    assert v["closest"]["q1"] == pytest.approx({"use_of_limit": 1.1, "margin": -0.1})
    assert v["closest"]["q2"] == pytest.approx({"use_of_limit": 1.2, "margin": -0.8})
    pos = _violations(np.array([[0.2], [0.9]]), [0.0], [1.0], ["q1"])["closest"]["q1"]   # asymmetric range
    assert pos == pytest.approx({"use_of_limit": 0.8, "margin": 0.1})


def test_after_the_release_the_client_holds_the_planned_pose_and_the_run_reports_it(synplan, fmu_paths, cs_runs):
    # [run] extra_time: the last planned sample was held before, its velocity (and torque) included, and the
    # time after the release was neither checked nor shown
    runs = {}
    for loop in ("auto", "python"):
        s = _session(synplan, fmu_paths["cs"], loop=loop, extra_time=0.05)
        runs[loop] = s.run()
        s.close()
    r = runs["auto"]
    assert np.max(np.abs(r.log.y - runs["python"].log.y)) < 1e-9          # both loops hold alike
    hold = s.release_window_end()
    assert hold == pytest.approx(s.plan.release_time)
    after = r.t > hold
    assert after.sum() >= 49
    q_hold = np.array([np.interp(hold, s.plan.t, s.plan.q[:, i]) for i in range(s.plan.n_joints)])
    assert np.allclose(r.ref["q"][after], q_hold, rtol=0, atol=1e-12) and not r.ref["dq"][after].any()
    # the hold's gravity torques are the arm's without the ball, which has left the plant at the release
    assert s.plan.payload is not None and r.metrics["payload"]["released_at_s"] is not None
    assert np.allclose(r.ref["tau"][after], s.hold_model.evaluate(q_hold)[0], rtol=0, atol=1e-12)
    assert not np.allclose(r.ref["tau"][after], s.robot_model.evaluate(q_hold)[0], rtol=0, atol=1e-3)
    # up to the release the run is the run without extra time
    nominal = cs_runs["auto"][0]
    k = nominal.release["tick"] + 1
    assert np.array_equal(r.log.y[: k + 1], nominal.log.y[: k + 1])
    assert r.metrics["cosim_distance_m"] == nominal.metrics["cosim_distance_m"]
    assert nominal.metrics["after_release"] is None
    # the time after the release is checked on its own: its velocity count is the log's
    a, k = r.metrics["after_release"], r.release["tick"] + 1
    # from the release instant to the run's end: extra_time (it had been counted from the tick after, 1 ms short)
    assert a["simulated_s"] == pytest.approx(r.log.ticks * s.config.step - r.release["time"], abs=1e-12)
    assert a["simulated_s"] == pytest.approx(0.05, abs=1e-9)
    dq = r.log.y[k + 1:, r.layout["dq"]]
    assert a["limit_violations"]["velocity"]["count"] == int((np.abs(dq) > s.plan.limits.dq_max + 1e-9).sum())


def test_a_plan_without_a_braking_has_the_stop_after_its_release_simulated_and_reported(synplan, fmu_paths, cs_runs):
    # the default extra_time "braking" simulated nothing after the release of a plan without one: a plan of low
    # torque limits whose braking was not found got a clean report, and the stop it would make a real arm do
    # exceeded the torque limits at 777 samples. Now that stop (the hold of the release pose) is simulated
    from cosim.report import summary_rows
    from cosim.run import STOP_WITHOUT_BRAKING_S

    cfg = load_config(CONFIG, scenario="nominal")
    assert cfg.extra_time == "braking"
    s = _session(synplan, fmu_paths["cs"], extra_time="braking")
    assert s.plan.braking_end is None and s.time_after_release() == STOP_WITHOUT_BRAKING_S
    r = s.run()
    s.close()
    a = r.metrics["after_release"]
    assert a is not None and not a["braking_planned"] and not r.metrics["braking"]["planned"]
    assert a["stopped_early"] or a["simulated_s"] == pytest.approx(STOP_WITHOUT_BRAKING_S, abs=2 * s.config.step)
    assert sum(v["count"] for v in a["limit_violations"].values()) > 0      # the synthetic plan's stop is abrupt
    row = dict(summary_rows(r.metrics))["after the release"]
    assert "hold, no braking planned" in row and "not simulated" not in row
    # up to the release it is the run without the time after it
    nominal = cs_runs["auto"][0]
    k = nominal.release["tick"] + 1
    assert np.array_equal(r.log.y[: k + 1], nominal.log.y[: k + 1])
    assert dict(summary_rows(nominal.metrics))["after the release"].startswith("not simulated ([run] extra_time = 0)")
    # with release = "theta" the hold starts 0.05 s after t_e, and 0.5 s of it is simulated
    s = _session(synplan, fmu_paths["cs"], extra_time="braking", release="theta")
    assert s.time_after_release() == pytest.approx(s.release_window_end() - s.plan.release_time + STOP_WITHOUT_BRAKING_S)
    assert s.release_window_end() - s.plan.release_time == pytest.approx(0.05)
    s.close()
    # a time after the release shorter than a tick simulates none of it, and the row says so, not extra_time = 0
    s = _session(synplan, fmu_paths["cs"], extra_time=0.0004)
    r = s.run()
    s.close()
    assert r.metrics["after_release"] is None and r.metrics["time_after_release_s"] == 0.0004
    assert dict(summary_rows(r.metrics))["after the release"].startswith(
        "not simulated (the run ended within one tick of the release)")


def test_the_arm_leaving_its_range_after_the_release_ends_the_simulation_not_the_run(synplan, fmu_paths):
    # with nothing braking the compliant joint (stiffness 0) the wrist spins off after the throw: a run with
    # extra_time 1.5 s or more failed (exit 3) although its pitch was done; now it stops there and says so
    s = _session(synplan, fmu_paths["cs"], extra_time=3.0)
    r = s.run()
    s.close()
    a = r.metrics["after_release"]
    assert r.log.ticks < s.n_ticks() and "diverged" in a["stopped_early"] and len(r.t) == r.log.ticks + 1
    assert a["limit_violations"]["position"]["count"] > 0                # counted, in its own section
    assert np.isfinite(r.metrics["cosim_distance_m"])
    # and said where its counts are: the summary row and the CLI's warning of the unplanned stop
    from cosim.cli import unplanned_stop_warning
    from cosim.report import summary_rows

    assert f"the simulation stopped early: {a['stopped_early']}" in dict(summary_rows(r.metrics))["after the release"]
    assert f"simulated; the simulation stopped early: {a['stopped_early']}" in unplanned_stop_warning(r.metrics)
    # the same divergence before the end of the release window is still a failed run (test_cosim_errors)


def test_a_session_from_the_default_config_runs_the_cs_fmu_and_refuses_a_run_once_closed(synplan, fmu_paths):
    # [run] integrator (rk4) is for ME FMUs: a script's session with the default config and the CS FMU was
    # refused, where the CLI switched in silence; and run() after close() failed inside fmpy
    from cosim.run import CosimError

    s = CosimSession(load_config(CONFIG), synplan, fmu_paths["cs"])
    r = s.run()
    s.close()
    assert r.metrics["integrator"] == "fmu" and np.isfinite(r.metrics["cosim_distance_m"])
    with pytest.raises(CosimError, match="was closed"):
        s.run()


def test_a_session_runs_on_a_plant_side_of_another_kind(synplan, fmu_paths):
    """benchmarks/bench_cosim.py runs the session on its CasADi reference plant (ReferencePlant, no FMU
    instance): the check of a closed session looked for an FMU there and refused it, so `make bench` failed."""
    from cosim.reference_plant import ReferencePlant

    cfg = load_config(CONFIG, scenario="nominal", integrator="fmu")
    cfg.progress = False
    s = CosimSession(cfg, synplan, fmu_paths["cs"])
    fmu_side = s.plant_side
    s.plant_side = ReferencePlant(s.plant, cfg.plant["inputs"], s.output_names, cfg.step, tol=1e-9)
    try:
        ref = s.run()
    finally:
        s.plant_side = fmu_side
        s.close()
    assert abs(ref.metrics["distance_error_rel"]) < 1e-3


def test_an_interrupt_swallowed_inside_cvodes_callback_is_raised_after_the_step(synplan, fmu_paths):
    # fmpy's CVODE calls back into Python through ctypes, which prints and drops an exception raised there: a
    # kill during a cvode run then ended with exit 0 (user test). The signal is recorded, and raised after the step
    import signal

    import atomicdir

    s = _session(synplan, fmu_paths["me"], integrator="cvode")
    ps = s.plant_side
    ps.reset(s.fmu_parameters(s.plant_parameters()), s.start_state(s.plant_parameters()))
    try:
        with atomicdir.sigterm_as_interrupt():
            atomicdir._pending = signal.SIGTERM          # as the handler records it, its exception dropped
            with pytest.raises(SystemExit) as stop:
                ps.step()
            assert stop.value.code == 143
    finally:
        s.close()


@pytest.mark.parametrize("loop", ["auto", "python"])
def test_a_torque_command_that_is_not_finite_stops_the_run_before_it_is_applied(synplan, fmu_paths, loop):
    """A NaN in the torques the client feeds forward (a plan or robot model gone wrong) makes the law's command NaN.
    Saturated, the compiled tick's fmin/fmax made it -tau_max (a full torque), and the FMU refused a NaN input
    and kept the last torque; now both loops stop at that tick with an error naming the joint and the time, and
    every torque applied before it is finite."""
    from cosim.impedance_controller import TorqueCommandNotFinite

    s = _session(synplan, fmu_paths["cs"], loop=loop)
    try:
        s.plan.tau[40, 0] = np.nan
        with pytest.raises(TorqueCommandNotFinite, match=r"torque command of joint 1 is not finite at t = 0\.03\d{2} s"
                                                         r" .*the run stops before applying it") as e:
            s.run()
        assert s.loop_used == ("compiled" if loop == "auto" else "python")
    finally:
        s.close()
    log = e.value.partial_log
    assert 30 < log.ticks < 41 and np.isfinite(log.tau_applied).all() and np.isfinite(log.y).all()


@pytest.mark.parametrize("integrator, per_tick", [("rk4", 4), ("rk4-python", 4), ("cvode", 1)])
def test_an_fmu_that_needs_completed_integrator_step_is_told_of_each_step(synplan, fmu_paths, tmp_path, integrator,
                                                                          per_tick):
    """FMI 3.0 needsCompletedIntegratorStep="true" (an FMU of another tool may declare it): fmi3CompletedIntegratorStep
    after every RK4 sub-step and every CVode step, the same run as without, and not the compiled-tick loop, which
    cannot call it; a step event it asks for gets Event Mode, a termination it asks for stops the run."""
    from cosim.fmu_plant import FmuError
    from test_cosim_errors import _rewritten_fmu

    needs = _rewritten_fmu(fmu_paths["me"], tmp_path / "needs.fmu", edit_description=lambda md: md.replace(
        "<ModelExchange ", '<ModelExchange needsCompletedIntegratorStep="true" ', 1))
    runs = {}
    # the plain FMU on the Python blocks too, so that the two runs differ in the FMU's flag alone
    for name, fmu, loop in (("plain", fmu_paths["me"], "python"), ("needs", needs, "auto")):
        s = _session(synplan, fmu, integrator=integrator, substeps=4, loop=loop)
        ps = s.plant_side
        assert ps.needs_completed_step is (name == "needs")
        assert (ps.raw_calls() is not None) is (name == "plain" and integrator == "rk4")
        calls = []
        real = ps.fmu.completedIntegratorStep
        ps.fmu.completedIntegratorStep = lambda **kw: calls.append(ps.time) or real(**kw)
        runs[name] = (s.run(), calls, s.loop_used)
        s.close()
    (plain, none, _), (told, calls, told_loop) = runs["plain"], runs["needs"]
    assert none == [] and len(calls) == per_tick * (len(told.log.y) - 1) and told_loop == "python"
    assert np.max(np.abs(told.log.y - plain.log.y)) < 1e-12
    s = _session(synplan, needs, integrator=integrator, substeps=4)
    ps = s.plant_side
    try:
        params = s.plant_parameters()
        ps.reset(s.fmu_parameters(params), s.start_state(params))
        events = []
        real_enter = ps.fmu.enterEventMode
        ps.fmu.enterEventMode = lambda: events.append(ps.time) or real_enter()
        ps.fmu.completedIntegratorStep = lambda **kw: (True, False)     # a step event at every step
        x0 = ps.x.copy()
        ps.step()
        assert len(events) == per_tick and not np.array_equal(ps.x, x0)
        ps.fmu.completedIntegratorStep = lambda **kw: (False, True)
        with pytest.raises(FmuError, match=r"needs.fmu asked to terminate the simulation after its integrator step to "
                                           r"t = 0.00\d+ s"):
            ps.step()
    finally:
        s.close()
