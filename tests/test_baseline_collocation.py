"""The direct-collocation baseline of `make bench` (planner/baseline_collocation.py).

A coarse mesh keeps these fast (a few seconds each). Checked here: IPOPT converges; the
returned trajectory satisfies the collocation equations of plant.ode (recomputed, not
IPOPT's figure); a feed-forward forward simulation of plant.ode with the planned torques
ends at the planned release state (tolerance: 1e-3 rad on positions, 2e-2 rad/s on
velocities, 5 mm on the pitch of ~2 m: the 15-interval mesh is coarse); every limit holds at every mesh node and collocation
point; the start is a held pose (zero velocity, static equilibrium); bad input is refused.

The limits are the LWR4+ figures of the facts file in the paper's coordinates
(q1 = q_A2 + 90 deg) with a torque-rate limit of 1000 N.m/s; they are test data for the
OCP, not the planner's config.
"""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from model import load_plant
from model.ballistics import pitch_distance
from planner.baseline_collocation import (
    BaselineError,
    BaselineLimits,
    CollocationOptions,
    ReleaseTarget,
    solve_baseline,
)

DEG = math.pi / 180
VMAX = {"dq[1]": 110 * DEG, "dq[2]": 128 * DEG, "dq[3]": 184 * DEG, "wrist.ddelta": 184 * DEG}
LIMITS = BaselineLimits(
    state_bounds={
        "q[1]": (-30 * DEG, 210 * DEG), "q[2]": (-120 * DEG, 120 * DEG), "q[3]": (-120 * DEG, 120 * DEG),
        "wrist.delta": (-150 * DEG, 150 * DEG),
        **{k: (-v, v) for k, v in VMAX.items()},
    },
    torque_bounds={"tau1": (-176.0, 176.0), "tau2": (-100.0, 100.0), "tau3": (-38.0, 38.0)},
    torque_rate={"tau1": 1000.0, "tau2": 1000.0, "tau3": 1000.0},
    ks_bounds=(100.0, 3000.0),
)
# a release state with every link velocity at its limit (the shape of stage 1's optimum)
TARGET = ReleaseTarget(
    q_e={"q[1]": -0.233, "q[2]": -0.335, "q[3]": -0.161},
    qd_e={"dq[1]": VMAX["dq[1]"], "dq[2]": VMAX["dq[2]"], "dq[3]": VMAX["dq[3]"]},
)
OPTIONS = CollocationOptions(n_intervals=15, T_guess=0.4)


@pytest.fixture(scope="session")
def plant():
    return load_plant("LWRPitch.LWR4PlusPitch")


@pytest.fixture(scope="session")
def solution(plant):
    return solve_baseline(plant, LIMITS, TARGET, OPTIONS, plant.parameter_vector({"wrist.Ks": 700.0}))


def _d_of_state(plant, p, x):
    y = np.array(plant.output(x, np.zeros(3), p)).ravel()
    n = plant.output_names
    return pitch_distance(*(y[n.index(k)] for k in ("x", "z", "xd", "zd")), p[plant.parameter_names.index("g")])


def test_solves_and_reaches_release_configuration(plant, solution):
    assert solution.success, solution.status
    names = plant.state_names
    for key, val in TARGET.q_e.items():
        assert solution.x_nodes[-1, names.index(key)] == pytest.approx(val, abs=1e-8)
    # release velocity along qd_e; velocity limits cap s at 1 (the target's velocities are at their limits)
    assert 0.5 < solution.scale_s <= 1.0 + 1e-6
    qd_end = np.array([solution.x_nodes[-1, names.index(k)] for k in TARGET.qd_e])
    assert np.allclose(qd_end, solution.scale_s * np.array(list(TARGET.qd_e.values())), atol=1e-6)
    assert solution.distance == pytest.approx(_d_of_state(plant, solution.params, solution.x_nodes[-1]), abs=1e-9)
    assert solution.build_time > 0 and solution.solve_time > 0


def test_collocation_equations_hold(solution):
    # max residual of the collocation equations in state units per second (rad/s, rad/s^2),
    # where the accelerations reach ~100 rad/s^2: 1e-4 is a relative 1e-6
    assert solution.collocation_residual() < 1e-4


def test_forward_simulation_matches_plan(plant, solution):
    t, xs = solution.simulate()
    names = plant.state_names
    pos = [names.index(n) for n in plant.positions]
    vel = [names.index(n) for n in plant.velocities]
    err = np.abs(xs - solution.x_nodes)
    assert err[:, pos].max() < 1e-3
    assert err[:, vel].max() < 2e-2
    assert _d_of_state(plant, solution.params, xs[-1]) == pytest.approx(solution.distance, abs=5e-3)


def test_limits_hold_at_nodes_and_collocation_points(plant, solution):
    names = plant.state_names
    X = solution.x_colloc.reshape(-1, len(names))
    for key, (lo, hi) in LIMITS.state_bounds.items():
        col = X[:, names.index(key)]
        assert col.min() >= lo - 1e-7 and col.max() <= hi + 1e-7, key
    U = solution.u_nodes
    h = solution.T / OPTIONS.n_intervals
    for i, key in enumerate(plant.input_names):
        lo, hi = LIMITS.torque_bounds[key]
        assert U[:, i].min() >= lo - 1e-7 and U[:, i].max() <= hi + 1e-7
        assert np.abs(np.diff(U[:, i]) / h).max() <= LIMITS.torque_rate[key] * (1 + 1e-6)


def test_start_is_a_held_pose(plant, solution):
    names = plant.state_names
    x0, u0 = solution.x_nodes[0], solution.u_nodes[0]
    assert np.all(x0[[names.index(n) for n in plant.velocities]] == 0.0)
    xdot0 = np.array(plant.ode(x0, u0, solution.params)).ravel()
    # static equilibrium to IPOPT's tolerance: accelerations below 1e-5 rad/s^2
    # (a free start would accelerate at tens of rad/s^2)
    assert np.abs(xdot0).max() < 1e-5


def test_sampled_polynomial_follows_the_simulation(plant, solution):
    # the collocation polynomial at 1 kHz (what the benchmark re-checks limits on) against
    # the feed-forward simulation at the same instants, not only at the mesh nodes
    t, x, u, du = solution.sample(1000.0)
    assert t[0] == 0.0 and t[-1] == solution.T and np.all(np.diff(t) > 0)
    assert np.allclose(x[0], solution.x_nodes[0], atol=1e-12)
    assert np.allclose(x[-1], solution.x_nodes[-1], atol=1e-9)
    ts, xs = solution.simulate(t_eval=t)
    names = plant.state_names
    pos = [names.index(n) for n in plant.positions]
    vel = [names.index(n) for n in plant.velocities]
    assert np.abs(x[:, pos] - xs[:, pos]).max() < 1e-3
    assert np.abs(x[:, vel] - xs[:, vel]).max() < 5e-2
    # the torques piecewise linear between the nodes, and du/dt their slope: the finite difference of two samples
    # in the same mesh interval
    nodes = np.stack([np.interp(t, solution.t_nodes, solution.u_nodes[:, i]) for i in range(u.shape[1])], 1)
    assert np.allclose(u, nodes, rtol=0, atol=1e-12) and du.shape == u.shape
    k = np.minimum((t / (solution.T / solution.options.n_intervals)).astype(int), solution.options.n_intervals - 1)
    same = np.flatnonzero(k[1:] == k[:-1])
    assert len(same) > len(t) // 2
    slope = (u[same + 1] - u[same]) / np.diff(t)[same][:, None]
    assert np.allclose(du[same], slope, rtol=1e-6, atol=1e-6 * np.abs(du).max())


def test_free_stiffness(plant):
    # Ks as a decision variable within its bounds, as in eq. (13)
    opts = CollocationOptions(n_intervals=12, T_guess=0.4, ks="free")
    sol = solve_baseline(plant, LIMITS, TARGET, opts, plant.parameter_vector({"wrist.Ks": 1000.0}))
    assert sol.success, sol.status
    assert LIMITS.ks_bounds[0] - 1e-6 <= sol.Ks <= LIMITS.ks_bounds[1] + 1e-6
    assert sol.params[plant.parameter_names.index("wrist.Ks")] == sol.Ks
    assert sol.collocation_residual() < 1e-4
    assert sol.scale_s == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize("scheme", ["radau", "legendre"])
def test_second_chain(scheme):
    # nothing is wired to three joints: a two-link arm with an elastic elbow, both schemes
    two = load_plant("LWRPitch.TwoLinkElasticElbow")
    lim = BaselineLimits(
        state_bounds={"q[1]": (-math.pi, math.pi), "q[2]": (-2.0, 2.0), "dq[1]": (-4.0, 4.0), "dq[2]": (-8.0, 8.0),
                      "elbow.ddelta": (-8.0, 8.0)},
        torque_bounds={"tau1": (-30.0, 30.0), "tau2": (-10.0, 10.0)},
        torque_rate={"tau1": 500.0, "tau2": 500.0},
    )
    # arm below the horizontal turning up: the ball leaves forward and upward
    tgt = ReleaseTarget(q_e={"q[1]": -0.4, "q[2]": 0.3}, qd_e={"dq[1]": 4.0, "dq[2]": 6.0})
    sol = solve_baseline(two, lim, tgt, CollocationOptions(n_intervals=12, T_guess=0.5, scheme=scheme), two.parameter_vector())
    assert sol.success, sol.status
    assert sol.collocation_residual() < 1e-4
    assert sol.scale_s == pytest.approx(1.0, abs=1e-6)  # the full release velocity is reachable
    _, xs = sol.simulate()
    # 12 intervals are coarse for the elbow spring: 0.1 rad/s on the release state
    assert np.abs(xs[-1] - sol.x_nodes[-1]).max() < 0.1


@pytest.mark.parametrize(
    "limits,target,options,message",
    [
        (BaselineLimits({"q[9]": (0, 1)}, LIMITS.torque_bounds), TARGET, OPTIONS, r"q\[9\]"),
        (BaselineLimits({"q[1]": (1, 0)}, LIMITS.torque_bounds), TARGET, OPTIONS, "empty"),
        (BaselineLimits(LIMITS.state_bounds, {"tau1": (-1, 1)}), TARGET, OPTIONS, "every input"),
        (LIMITS, ReleaseTarget({"nope": 0.0}, {}), OPTIONS, "nope"),
        (LIMITS, TARGET, CollocationOptions(scheme="gauss"), "scheme"),
        (LIMITS, TARGET, CollocationOptions(n_intervals=0), "n_intervals"),
        (LIMITS, TARGET, CollocationOptions(speed_max=0.4), "speed_max 0.4"),
    ],
)
def test_bad_input_is_refused(plant, limits, target, options, message):
    with pytest.raises(BaselineError, match=message):
        solve_baseline(plant, limits, target, options)


def test_speed_max_caps_the_release_speed(plant, solution):
    """The benchmark's equal-speed run: s <= speed_max, and a slower release lands shorter than the full one."""
    assert solution.scale_s == pytest.approx(1.0, abs=1e-6)      # the limits stop s at 1 without the cap
    capped = solve_baseline(plant, LIMITS, TARGET, replace(OPTIONS, speed_max=0.9),
                            plant.parameter_vector({"wrist.Ks": 700.0}))
    assert capped.success, capped.status
    assert capped.scale_s == pytest.approx(0.9, abs=1e-6)
    assert capped.distance < solution.distance - 0.05


def test_benchmark_judge_catches_violations(plant, solution):
    # the benchmark's 1 kHz re-check and feed-forward landing (benchmarks/bench_planner.judge),
    # applied to the baseline's own samples, then to samples pushed over a velocity limit
    from benchmarks.bench_planner import judge

    t, x, u, _ = solution.sample(1000.0)
    clean = judge(plant, solution.params, t, x, u, LIMITS)
    assert clean["violations"] == 0
    assert clean["d_plan"] == pytest.approx(solution.distance, abs=1e-9)
    assert clean["d_sim"] == pytest.approx(solution.distance, abs=5e-3)
    bad = x.copy()
    i = plant.state_index("dq[2]")
    bad[:, i] *= 1.1
    over = judge(plant, solution.params, t, bad, u, LIMITS)
    assert over["violations"] > 0 and over["worst"]["dq[2]"] == pytest.approx(1.1 * clean["worst"]["dq[2]"])
    fast = u.copy()
    fast[len(t) // 2, 0] += 0.01 * LIMITS.torque_rate["tau1"]  # a 10 ms-worth torque step in one 1 ms sample
    assert judge(plant, solution.params, t, x, fast, LIMITS)["worst"]["tau1 rate"] > 1.0


def _heights_at_points(plant, sol, heights):
    """Heights of the tool point and moving joints at every mesh node, collocation point and the release."""
    names = plant.state_names
    X = np.vstack([sol.x_colloc.reshape(-1, len(names)), sol.x_nodes[-1:]])
    Q = X[:, [names.index(n) for n in plant.positions]].T
    return np.array(heights.map(Q.shape[1])(Q, sol.params))


def test_floor_clearance_holds_when_given(plant, solution):
    """The VHC planner keeps the tool point and the moving joints at or above z_min along its path; the baseline
    does the same when given `heights` and `z_min` (without it, its swing at a 45 deg release angle passed 35 mm
    below z_min). Here z_min is put 3 cm above the lowest point of the unconstrained solution, so it binds."""
    from benchmarks.bench_planner import judge
    from planner.dynamics import build_dynamics

    heights = build_dynamics(plant, "wrist.Ks").heights
    z_free = _heights_at_points(plant, solution, heights).min()
    z_min = float(z_free + 0.03)
    lim = BaselineLimits(LIMITS.state_bounds, LIMITS.torque_bounds, LIMITS.torque_rate, heights=heights, z_min=z_min)
    sol = solve_baseline(plant, lim, TARGET, OPTIONS, plant.parameter_vector({"wrist.Ks": 700.0}))
    assert sol.success, sol.status
    assert _heights_at_points(plant, sol, heights).min() >= z_min - 1e-7
    # the judge checks the floor at 1 kHz: the unconstrained swing is over this limit, the constrained one
    # only by the polynomial between its points (within 1 mm)
    t, x, u, _ = solution.sample(1000.0)
    assert judge(plant, solution.params, t, x, u, lim)["violations"] > 0
    t, x, u, _ = sol.sample(1000.0)
    assert judge(plant, sol.params, t, x, u, lim)["worst"]["height above z_min (m, min)"] > -1e-3


def test_floor_clearance_needs_a_height(plant):
    from planner.dynamics import build_dynamics

    heights = build_dynamics(plant, "wrist.Ks").heights
    lim = BaselineLimits(LIMITS.state_bounds, LIMITS.torque_bounds, heights=heights)
    with pytest.raises(BaselineError, match="z_min"):
        solve_baseline(plant, lim, TARGET, OPTIONS)


def test_velocity_limits_hold_one_period_after_the_release(plant, solution):
    """With `after_release_dt` (the planner's `[release] limit_after_release`: the controller holds its last
    command for a tick and the arm keeps its release acceleration) v_e + a_e dt stays within the velocity
    limits. The target's velocities are at their limits, so the unconstrained swing, still accelerating at the
    release, is over them one period later, and the judge says so."""
    from benchmarks.bench_planner import judge

    dt = 1e-3
    lim = BaselineLimits(LIMITS.state_bounds, LIMITS.torque_bounds, LIMITS.torque_rate, after_release_dt=dt)
    names = plant.state_names

    def worst_next(sol):
        x, u = sol.x_nodes[-1], sol.u_nodes[-1]
        xdot = np.array(plant.ode(x, u, sol.params)).ravel()
        return max(abs(x[names.index(k)] + dt * xdot[names.index(k)]) / VMAX[k] for k in VMAX)

    assert worst_next(solution) > 1 + 1e-4
    t, x, u, _ = solution.sample(1000.0)
    assert judge(plant, solution.params, t, x, u, lim)["violations"] > 0
    sol = solve_baseline(plant, lim, TARGET, OPTIONS, plant.parameter_vector({"wrist.Ks": 700.0}))
    assert sol.success, sol.status
    assert worst_next(sol) <= 1 + 1e-6


def test_after_release_period_must_be_positive(plant):
    lim = BaselineLimits(LIMITS.state_bounds, LIMITS.torque_bounds, after_release_dt=0.0)
    with pytest.raises(BaselineError, match="after_release_dt"):
        solve_baseline(plant, lim, TARGET, OPTIONS)
