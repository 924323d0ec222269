"""Benchmark: the VHC planner against a full-state direct-collocation baseline (issue 3, `make bench`).

Both plan the same swing on the same plant (model.load_plant), with the same limits
(positions, velocities, torques, torque rates, the floor clearance z_min of the tool point
and the moving joints, and with `[release] limit_after_release` the velocity limits one control
period after the release; from the planner config) and the same
release target (stage 1's q_e, qd_e, computed once by the VHC planner): the VHC planner
by eq. (7)-(13), the baseline by planner/baseline_collocation.py (collocation of
plant.ode, free final time, held-pose start, limits at mesh nodes and collocation points).

Both plans are then judged the same way:
- limits re-checked at every 1 kHz sample (the baseline's collocation polynomial, the VHC
  planner's trajectory) with torque rates as finite differences of those samples, heights
  against z_min, and the velocities at the first control tick after the release;
- the landing point: d of eq. (2) at the planned release sample, and after a feed-forward
  forward simulation (scipy solve_ivp of plant.ode, torques linear between the 1 kHz
  samples, no feedback) from the plan's first sample to its last.

Printed: wall times (building + solving, and solving only), their ratio (target: VHC at
least 20x faster at an equal or longer pitch), both distances, the re-check results, and the
like-for-like ratio: the VHC planner run again with k fixed at the value its section II.B
iteration ended at, so that it plans exactly the baseline's release target in one pass, once
cold (its NLPs built anew) and once warm (reusing the NLPs, built once per process); then
the same for a stiff spring (Ks fixed near 2000 N.m/rad), where the baseline needs a finer
mesh. Figures only: nothing here asserts on times.

Usage: python -m benchmarks.bench_planner [--config FILE] [--mesh N] [--stiff-ks KS]
       [--stiff-mesh N ...] [--cases default stiff psi45]
"""
from __future__ import annotations

import argparse
import copy
import math
import resource
import time

import numpy as np

DEFAULT_CONFIG = "planner/configs/lwr4plus.toml"


# --- inputs of the baseline, from the VHC planner's parsed config and stage-1 result -------
def baseline_inputs(result):
    """BaselineLimits, ReleaseTarget and the plant for a `PlanResult` (limits of its config, its release state)."""
    from model import load_plant
    from planner.baseline_collocation import BaselineLimits, ReleaseTarget
    from planner.dynamics import build_dynamics
    from planner.stage1 import compliant_velocity_cap

    cfg = result.config
    plant = load_plant(result.plant_name)
    dyn = build_dynamics(plant, cfg.stiffness_parameter)
    lim = cfg.limits
    vel_of = dict(zip(plant.positions, plant.velocities))
    ic = dyn.link_names.index(dyn.compliant_link)
    bounds = {}
    for i, name in enumerate(dyn.link_names):
        vmax = compliant_velocity_cap(cfg, dyn, result.release["k"]) if i == ic else lim.qd_max[i]
        bounds[name] = (lim.q_min[i], lim.q_max[i])
        bounds[vel_of[name]] = (-vmax, vmax)
    bounds[dyn.compliant_motor] = (lim.motor_q_min, lim.motor_q_max)
    bounds[vel_of[dyn.compliant_motor]] = (-lim.motor_qd_max, lim.motor_qd_max)
    limits = BaselineLimits(
        state_bounds=bounds,
        torque_bounds={u: (-m, m) for u, m in zip(plant.input_names, lim.tau_max)},
        torque_rate=dict(zip(plant.input_names, lim.tau_rate_max)),
        ks_bounds=(cfg.ks_min, cfg.ks_max),
        heights=dyn.heights, z_min=float(lim.z_min),
        after_release_dt=1.0 / cfg.sample_rate if cfg.limit_after_release else None,
    )
    rel = result.release
    target = ReleaseTarget(
        q_e={n: float(v) for n, v in zip(dyn.link_names, rel["q_e"])},
        qd_e={vel_of[n]: float(v) for n, v in zip(dyn.link_names, rel["qd_e"])},
    )
    return plant, dyn, limits, target


def vhc_samples(result, plant, dyn):
    """t, states (plant order), inputs of the VHC plan's 1 kHz trajectory, ending at the release.

    The release instant t_e falls between two samples; the planned release state
    (plan.json `release.state`) is appended at t_e, with the torque continued by the
    last sample's torque rate, so that both plans are judged up to their release.
    """
    from planner.dynamics import column_names

    frame = result.trajectory
    cols = column_names(dyn)
    t = frame["t"].to_numpy()
    X = np.zeros((len(frame), len(plant.state_names)))
    for pos, vel in zip(plant.positions, plant.velocities):
        X[:, plant.state_index(pos)] = frame[cols[pos]].to_numpy()
        X[:, plant.state_index(vel)] = frame["d" + cols[pos]].to_numpy()
    U = frame[[cols[u] for u in plant.input_names]].to_numpy()
    rel = result.release
    t_e = float(rel.get("t_e", t[-1]))
    if t_e > t[-1] + 1e-9 and "state" in rel:
        x_e = np.array([rel["state"][cols[pos]] for pos in plant.positions] +
                       [rel["state"]["d" + cols[pos]] for pos in plant.positions])
        order = plant.positions + plant.velocities
        x_row = np.zeros(len(plant.state_names))
        for name, val in zip(order, x_e):
            x_row[plant.state_index(name)] = val
        rate_cols = ["d" + cols[u] for u in plant.input_names]
        du = frame[rate_cols].to_numpy()[-1] if all(c in frame for c in rate_cols) else np.zeros(len(plant.input_names))
        t = np.append(t, t_e)
        X = np.vstack([X, x_row])
        U = np.vstack([U, U[-1] + du * (t_e - t[-2])])
    return t, X, U


# --- judging: the same for both plans ---------------------------------------------------------
def judge(plant, params, t, X, U, limits, gravity_param: str = "g"):
    """Re-check every limit at the samples and forward-simulate the landing point.

    Returns a dict: worst[group] = largest value / limit over the samples (<= 1 holds; for
    positions the excess beyond the range in degrees), violations (count of samples over a
    limit by more than 1e-6 relative), d_plan (eq. (2) at the last sample), d_sim (eq. (2)
    after the feed-forward simulation), sim_err (largest |simulated - planned| link velocity
    at release, rad/s), sim_max_velocity_ratio (the simulated states against the velocity limits).
    """
    from model.ballistics import pitch_distance
    from planner.baseline_collocation import BaselineError, simulate_feedforward

    names = plant.state_names
    out = {"worst": {}, "violations": 0}

    def ratio_to_limit(key, values):
        lo, hi = limits.state_bounds[key]
        return np.max(np.where(values >= 0, values / hi, values / lo)) if lo < 0 < hi else np.nan

    pos_excess = 0.0
    for key, (lo, hi) in limits.state_bounds.items():
        v = X[:, names.index(key)]
        if key in plant.positions:
            exc = max(0.0, float(np.max(v - hi)), float(np.max(lo - v)))
            pos_excess = max(pos_excess, math.degrees(exc))
            out["violations"] += int(np.sum((v > hi + 1e-6) | (v < lo - 1e-6)))
        else:
            r = ratio_to_limit(key, v)
            out["worst"][key] = float(r)
            out["violations"] += int(np.sum(np.abs(v) > max(abs(lo), abs(hi)) * (1 + 1e-6)))
    out["worst"]["positions (deg over)"] = pos_excess
    dt = np.diff(t)
    for i, u in enumerate(plant.input_names):
        lo, hi = limits.torque_bounds[u]
        out["worst"][u] = float(np.max(np.abs(U[:, i])) / hi)
        out["violations"] += int(np.sum(np.abs(U[:, i]) > hi * (1 + 1e-6)))
        if u in limits.torque_rate and len(dt):
            rate = np.abs(np.diff(U[:, i])) / dt
            out["worst"][u + " rate"] = float(np.max(rate) / limits.torque_rate[u])
            out["violations"] += int(np.sum(rate > limits.torque_rate[u] * (1 + 1e-6)))

    if limits.heights is not None:
        # floor clearance of the tool point and the moving joints (the planner's `height z_min`)
        pos = [names.index(n) for n in plant.positions]
        H = np.array(limits.heights.map(len(t))(X[:, pos].T, params))
        out["worst"]["height above z_min (m, min)"] = float(H.min() - limits.z_min)
        out["violations"] += int(np.sum(np.any(H < limits.z_min - 1e-6, axis=0)))

    if limits.after_release_dt is not None:
        # the first control tick after the release: the command of the last tick at or before it is held, so
        # the velocity there is that tick's plus its acceleration (plant.ode) times the period, as the VHC
        # planner's 1 kHz check and the co-simulation take it (both plans end with the release instant
        # appended after their last tick)
        dt = limits.after_release_dt
        j = len(t) - 2 if len(t) > 1 and t[-1] - t[-2] < dt * (1 - 1e-9) else len(t) - 1
        xdot = np.array(plant.ode(X[j], U[j], params)).ravel()
        for n_vel in plant.velocities:
            if n_vel not in limits.state_bounds:
                continue
            lo, hi = limits.state_bounds[n_vel]
            i = names.index(n_vel)
            v_next = X[j, i] + dt * xdot[i]
            out["worst"][n_vel + " tick after release"] = float(v_next / hi if v_next >= 0 else v_next / lo)
            out["violations"] += int(v_next > hi * (1 + 1e-6) or v_next < lo * (1 + 1e-6))

    def d_of(x, u):
        y = np.array(plant.output(x, u, params)).ravel()
        o = plant.output_names
        return float(pitch_distance(*(y[o.index(k)] for k in ("x", "z", "xd", "zd")),
                                    params[plant.parameter_names.index(gravity_param)]))

    out["d_plan"] = d_of(X[-1], U[-1])
    vel = [names.index(n) for n in plant.velocities]
    try:
        _, Xs = simulate_feedforward(plant, params, t, U, X[0], rtol=1e-9, atol=1e-9, t_eval=t)
        out["d_sim"] = d_of(Xs[-1], U[-1])
        out["sim_err"] = float(np.max(np.abs(Xs[-1, vel] - X[-1, vel])))
        out["sim_max_velocity_ratio"] = max(ratio_to_limit(names[i], Xs[:, i]) for i in vel if names[i] in limits.state_bounds)
    except BaselineError as exc:
        out["d_sim"], out["sim_err"], out["sim_max_velocity_ratio"] = float("nan"), float("nan"), float("nan")
        out["sim_error"] = str(exc)
    return out


# --- running both ------------------------------------------------------------------------------
def import_planners():
    """Both planners' modules imported before anything is timed. The VHC planner imports its modules (pandas,
    scipy.linalg, ...) on its first plan: 0.65 s of the default case's end-to-end figure until 2026-12-16, which
    the baseline, run after it in the same process, did not pay."""
    import importlib

    for name in ("model", "planner.api", "planner.stage1", "planner.stage2", "planner.charging", "planner.dynamics",
                 "planner.trajectory", "planner.verify", "planner.outputs", "planner.baseline_collocation"):
        importlib.import_module(name)


def cpu_time() -> float:
    """CPU seconds of this process and of its reaped children (the planner's screening child, planner/ahead.py):
    the VHC planner may use a second core end to end, the baseline does not."""
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def without_braking(config) -> dict:
    """The config with `[braking] enabled = false`: the baseline plans the pitch to the release, so the VHC
    planner's braking segment after it (planner/braking.py, not in the paper) is left out of the comparison."""
    from planner import load_config

    raw = copy.deepcopy(config if isinstance(config, dict) else load_config(config).raw)
    raw.setdefault("braking", {})["enabled"] = False
    return raw


def run_vhc(config):
    from planner import plan

    config = without_braking(config)       # before the clock: reading the TOML is not planning
    c0 = cpu_time()
    t0 = time.perf_counter()
    result = plan(config, out_dir=None, quiet=True)
    wall = time.perf_counter() - t0
    cpu = cpu_time() - c0
    tm = result.timings
    # the screens solved ahead in a child happen within build_while_screening (with the builds)
    solve = sum(tm.get(k, 0.0) for k in ("stage1", "stage2", "onset_and_verify", "build_while_screening"))
    swing_solve = sum(tm.get(k, 0.0) for k in ("stage2", "onset_and_verify", "build_while_screening"))
    return result, wall, solve, swing_solve, cpu


def stage1_target(config):
    """Stage 1 alone (eq. (4), the config's first k): the release target when the VHC planner gives no plan."""
    from types import SimpleNamespace

    from model import load_plant
    from planner import load_config
    from planner.dynamics import build_dynamics
    from planner.stage1 import solve_stage1

    cfg = load_config(config)
    plant = load_plant(cfg.model)
    dyn = build_dynamics(plant, cfg.stiffness_parameter)
    st1 = solve_stage1(dyn, cfg, plant.parameter_vector(cfg.overrides), cfg.k, quiet=True)
    return SimpleNamespace(config=cfg, plant_name=plant.name, d_opt=st1.d_opt,
                           release={"q_e": list(st1.q_e), "qd_e": list(st1.qd_e), "k": st1.k})


def run_baseline(result, mesh, ks_mode, ks_value, T_guess, speed_max=2.0):
    """The baseline on the release target of `result`, and its plan judged at 1 kHz (`judge`): (solution, wall
    time, judgment). `speed_max` < 1 caps its release speed (the fraction of stage 1's release velocity,
    CollocationOptions.speed_max)."""
    from planner.baseline_collocation import CollocationOptions, solve_baseline

    plant, dyn, limits, target = baseline_inputs(result)
    cfg = result.config
    overrides = dict(cfg.overrides)
    overrides[cfg.stiffness_parameter] = ks_value
    params = plant.parameter_vector(overrides)
    opts = CollocationOptions(n_intervals=mesh, ks=ks_mode, stiffness_param=cfg.stiffness_parameter, gravity_param=cfg.gravity_parameter, T_guess=T_guess,
                              speed_max=speed_max, ipopt={"max_wall_time": 600.0})
    c0 = cpu_time()
    t0 = time.perf_counter()
    sol = solve_baseline(plant, limits, target, opts, params)
    wall = time.perf_counter() - t0
    sol.cpu_time = cpu_time() - c0
    t, X, U, _ = sol.sample(1000.0)
    return sol, wall, judge(plant, sol.params, t, X, U, limits, cfg.gravity_parameter)


def _fmt_judge(j):
    w = j["worst"]
    parts = [f"{k} {v:.3f}" for k, v in w.items()]
    s = f"      1 kHz re-check (value/limit, max): {', '.join(parts)}\n"
    s += f"      samples over a limit: {j['violations']}\n"
    s += f"      d planned {j['d_plan']:.4f} m, d forward-simulated (feed-forward) {j['d_sim']:.4f} m, " \
         f"release velocity error {j['sim_err']:.2e} rad/s, simulated max |v|/limit {j['sim_max_velocity_ratio']:.3f}"
    if "sim_error" in j:
        s += f"\n      simulation failed: {j['sim_error']}"
    return s


def compare(title, config, meshes, ks_mode, ks_value_of, T_guess, extra_first_k=False, equal_speed=False):
    """Run the VHC planner once and the baseline on each mesh; print the figures. `equal_speed`: also the
    baseline on the first mesh released at the speed the VHC plan released at (the target's "equal or longer
    pitch" compared at the same release speed: the VHC planner keeps [release] velocity_margin below the
    velocity limits that bind at the release, the baseline's plan touches them)."""
    from planner import PlanError

    t_case = time.perf_counter()
    print(f"\n=== {title} ===")
    jv = None
    from planner.api import clear_problem_caches

    clear_problem_caches()     # each case's first run builds its NLPs (cold), whatever ran before it
    try:
        result, vhc_wall, vhc_solve, vhc_swing, vhc_cpu = run_vhc(config)
    except PlanError as exc:
        # no VHC plan: the baseline still gets stage 1's release target (same config, first k)
        print(f"VHC planner failed ({time.perf_counter() - t_case:.1f} s): {exc}")
        result = stage1_target(config)
        print(f"    baseline alone, on stage 1's release target (k = {result.release['k']:.3g}, d_opt {result.d_opt:.4f} m)")
    if hasattr(result, "trajectory"):
        plant, dyn, limits, _ = baseline_inputs(result)
        params_vhc = plant.parameter_vector(result.parameters)
        tv, Xv, Uv = vhc_samples(result, plant, dyn)
        jv = judge(plant, params_vhc, tv, Xv, Uv, limits, result.config.gravity_parameter)
        print(f"VHC planner: wall {vhc_wall:.2f} s (build + solve, stages 1 and 2, 1 kHz trajectory), "
              f"solve {vhc_solve:.2f} s (stage 1 {result.timings.get('stage1', 0):.2f} s, swing + onset + verify {vhc_swing:.2f} s, "
              f"with the builds while the screens run ahead {result.timings.get('build_while_screening', 0):.2f} s), "
              f"CPU {vhc_cpu:.2f} s (with the screening child)")
        print(f"    d_opt {result.d_opt:.4f} m, planned d {result.distance:.4f} m, Ks {result.ks:.0f} N.m/rad, "
              f"swing {result.swing_time:.3f} s, trajectory {tv[-1]:.3f} s")
        print(_fmt_judge(jv))
    fixed = None
    if hasattr(result, "trajectory"):
        # like for like: the VHC planner given the baseline's release target, i.e. with k fixed at the
        # value its own section II.B iteration ended at (stage 1 once, stage 2 once, onset, 1 kHz verify)
        raw = copy.deepcopy(result.config.raw)
        raw.setdefault("release", {}).update(k=float(result.release["k"]), k_min=float(result.release["k"]))
        # twice: cold (its NLPs built anew, as the baseline builds its own) and warm (the NLPs built by the run
        # before reused, as a tool planning several pitches in one process does)
        try:
            fixed = {}
            for kind in ("cold", "warm"):
                if kind == "cold":
                    clear_problem_caches()
                r_fixed, fixed_wall, _, fixed_swing, fixed_cpu = run_vhc(raw)
                fixed[kind] = (fixed_wall, r_fixed.distance, fixed_cpu)
                print(f"VHC planner on the same target (k fixed at {result.release['k']:.4g}), {kind}: wall "
                      f"{fixed_wall:.2f} s (stage 2 + onset + 1 kHz verify {fixed_swing:.2f} s), CPU {fixed_cpu:.2f} s, "
                      f"planned d {r_fixed.distance:.4f} m")
        except PlanError as exc:
            fixed = None
            print(f"VHC planner on the same target (k fixed at {result.release['k']:.4g}) failed: {exc}")
    rows = []
    for mesh in meshes:
        ks_value = ks_value_of(result)
        sol, wall, jb = run_baseline(result, mesh, ks_mode, ks_value, T_guess)
        print(f"Baseline, {mesh} intervals x Radau-{sol.options.degree} ({sol.n_variables} variables, "
              f"{sol.n_constraints} constraints): {sol.status}, {sol.iterations} iterations")
        print(f"    wall {wall:.2f} s (build {sol.build_time:.2f} s + solve {sol.solve_time:.2f} s); "
              f"d {sol.distance:.4f} m, Ks {sol.Ks:.0f} N.m/rad, swing {sol.T:.3f} s, "
              f"collocation residual {sol.collocation_residual():.1e}")
        print(_fmt_judge(jb))
        rows.append((mesh, wall, sol.solve_time, sol.distance, jb["d_sim"], sol.success))
        if jv is None:
            continue
        # speed-up of the VHC planner = baseline time / VHC time (target >= 20 at an equal or longer pitch)
        print(f"    VHC speed-up (baseline time / VHC time): wall {wall / vhc_wall:.3g}x, solve {sol.solve_time / vhc_solve:.3g}x "
              f"(baseline solve / VHC swing + onset solve {sol.solve_time / max(vhc_swing, 1e-9):.3g}x); "
              f"CPU {sol.cpu_time / max(vhc_cpu, 1e-9):.3g}x; "
              f"pitch VHC - baseline: planned {jv['d_plan'] - jb['d_plan']:+.4f} m, simulated {jv['d_sim'] - jb['d_sim']:+.4f} m")
        if fixed is not None:
            print(f"    like for like (same release target): baseline wall / VHC wall {wall / fixed['cold'][0]:.3g}x "
                  f"cold, {wall / fixed['warm'][0]:.3g}x warm (target >= 20x); CPU {sol.cpu_time / fixed['cold'][2]:.3g}x "
                  f"cold, {sol.cpu_time / fixed['warm'][2]:.3g}x warm; "
                  f"planned d VHC - baseline {fixed['cold'][1] - sol.distance:+.4f} m")
    if equal_speed and jv is not None:
        frac = float(result.release["target_speed_fraction"])
        sol, wall, jb = run_baseline(result, meshes[0], ks_mode, ks_value_of(result), T_guess, speed_max=frac)
        print(f"Baseline released at the VHC plan's release speed ({frac:.4g} of stage 1's), {meshes[0]} intervals: "
              f"{sol.status}, {sol.iterations} iterations, wall {wall:.2f} s, d {sol.distance:.4f} m, Ks {sol.Ks:.0f} N.m/rad")
        print(_fmt_judge(jb))
        line = (f"    at that speed: VHC speed-up wall {wall / vhc_wall:.3g}x end to end")
        if fixed is not None:
            line += f", {wall / fixed['cold'][0]:.3g}x cold, {wall / fixed['warm'][0]:.3g}x warm like for like"
        print(line + f"; pitch VHC - baseline: planned {jv['d_plan'] - jb['d_plan']:+.5f} m, "
                     f"simulated {jv['d_sim'] - jb['d_sim']:+.5f} m")
    if extra_first_k and hasattr(result, "trajectory"):
        # if the VHC planner lowered k (section II.B iteration), its target is shorter than
        # stage 1's first one: show whether the baseline reaches that first target
        first = stage1_target(config)
        if abs(first.d_opt - result.d_opt) <= 1e-9 * first.d_opt:
            return result, rows
        sol, wall, jb = run_baseline(first, meshes[0], ks_mode, ks_value_of(first), T_guess)
        print(f"Baseline on stage 1's first target (k = {first.release['k']:.3g}, d_opt {first.d_opt:.4f} m), "
              f"{meshes[0]} intervals: {sol.status}, wall {wall:.2f} s, d {sol.distance:.4f} m, Ks {sol.Ks:.0f} N.m/rad")
        print(_fmt_judge(jb))
    return result, rows


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m benchmarks.bench_planner", description=__doc__.split("\n")[0])
    ap.add_argument("--config", default=DEFAULT_CONFIG, help="planner config (default %(default)s)")
    ap.add_argument("--mesh", type=int, nargs="+", default=[40], help="baseline mesh intervals, default case")
    ap.add_argument("--T-guess", type=float, default=0.6, help="baseline swing-time guess (s)")
    ap.add_argument("--stiff-ks", type=float, default=2000.0, help="Ks of the stiff case (N.m/rad)")
    ap.add_argument("--stiff-mesh", type=int, nargs="+", default=[40, 160], help="baseline meshes of the stiff case")
    ap.add_argument("--cases", nargs="+", choices=["default", "stiff", "psi45"], default=["default", "stiff"],
                    help="which cases to run (default: default and stiff; psi45, a release angle fixed at 45 deg "
                         "where the VHC planner's charging segments are not found, takes minutes)")
    args = ap.parse_args(argv)

    from planner import load_config

    import_planners()
    print("Planner benchmark: VHC planner (eq. (7)-(13)) vs full-state direct collocation (CasADi + IPOPT)")
    print("(both plan to the release: the VHC planner's [braking] segment after it is off, the baseline has none)")
    # default case: the baseline optimises Ks within the config's bounds, as eq. (13) does,
    # starting from the config's ks_init
    if "default" in args.cases:
        compare(f"default config {args.config}: Ks free", args.config, args.mesh, "free",
                lambda r: r.config.ks_init, args.T_guess, extra_first_k=True, equal_speed=True)
    if "stiff" in args.cases:
        raw = copy.deepcopy(load_config(args.config).raw)
        raw.setdefault("stiffness", {}).update(ks_min=args.stiff_ks, ks_max=args.stiff_ks, ks_init=args.stiff_ks)
        compare(f"stiff spring: Ks fixed at {args.stiff_ks:.0f} N.m/rad", raw, args.stiff_mesh, None,
                lambda r: args.stiff_ks, args.T_guess)
    if "psi45" in args.cases:
        # a release angle a user may well fix: no swing from rest reaches the release state there and no charging
        # segment from the held pose is found, so the VHC plan takes minutes (README, planner known limits)
        raw = copy.deepcopy(load_config(args.config).raw)
        raw.setdefault("release", {}).update(psi_deg=45.0)
        compare("release angle fixed at 45 deg: Ks free", raw, args.mesh, "free", lambda r: r.config.ks_init,
                args.T_guess)
    print("\n(figures only; times depend on the machine and its load)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
