"""plan.json, trajectory.csv, braking.csv and release.png, written atomically.

Inputs: the stage results, the trajectory, the config. `build_plan_dict` gathers everything
the co-simulation needs (plant name and parameter overrides, the record of the plant planned on
(model/provenance.py, by which a plan made before the Modelica source changed is refused), limits used, release time t_e,
theta_e, psi, release state) and the report (d_opt, planned distance and what limits it,
Ks, Bezier coefficients, segments, active constraints, solver statistics, the braking segment after the
release). braking.csv (with `[braking] enabled`) has trajectory.csv's columns, from the first sample after t_e
to rest.
`write_outputs(out_dir, ...)` writes into a temporary sibling folder and renames it over
`out_dir` only when every file is complete, so a failed run leaves earlier results intact.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from atomicdir import atomic_directory
from model.ballistics import flight_time
from model.provenance import json_digest, plant_record

from .dynamics import column_names
from .stage2 import SPRING_TORQUE_SCALE, limit_vectors


def _f(x):
    return float(x)


def _limits_used(dyn, cfg, k: float) -> dict:
    """The limits the plan holds (and the co-simulation checks): the config's, with the compliant link's
    velocity limit as enforced. In `spring` mode that is k x the motor's (section II.B), not the LWR figure
    of `qd_max_deg_s`: a plan at k > 1 moves the link faster than that, by design."""
    lim = cfg.limits.as_dict()
    qd = np.asarray(limit_vectors(dyn, cfg, k)["vmax"])[dyn.link_idx]
    lim["qd_max"] = [float(v) for v in qd]
    lim["qd_max_compliant_rule"] = ("k x motor_qd_max (spring mode)" if cfg.mode == "spring"
                                    else "qd_max of the config (lwr mode)")
    lim["units"] = "rad, rad/s, N m, N m/s, m"
    return lim


def parameters_used(cfg, ks: float) -> dict:
    """plan.json's `plant.parameters_used`: the overrides and the Ks that was planned. The co-simulation runs the
    plant of these values, so the optimised Ks wins over an override of the stiffness parameter (config.py
    refuses one; before, the override overwrote the planned Ks here and the co-simulation ran another plant)."""
    others = {k: float(v) for k, v in cfg.overrides.items() if k != cfg.stiffness_parameter}
    return {cfg.stiffness_parameter: _f(ks), **others}


def planned_plant(plant, cfg, p, ks: float) -> dict:
    """plan.json's `plant.record` (model/provenance.py): every parameter's value as planned, `p` with the planned
    Ks, and the plant's equations at its probe points, by which the co-simulation tells a plan made for another
    version of the model."""
    p = np.array(p, dtype=float)
    p[plant.parameter_names.index(cfg.stiffness_parameter)] = ks
    return plant_record(plant, p)


def build_plan_dict(dyn, cfg, p, st1, sw, kind, onset, traj, attempts, rigid, timings, braking=None,
                    no_braking=None, reshaped=None) -> dict:
    plant = dyn.plant
    names = column_names(dyn)
    vhc_rows = {names.get(n, n): [float(c) for c in row] for n, row in zip(dyn.vhc_names, sw.coeffs)}
    frac = traj.distance / st1.d_opt
    reached = frac >= 0.99
    release_state = {names[n]: _f(traj.release_q[dyn.pos_index[n]]) for n in plant.positions}
    release_state.update({"d" + names[n]: _f(traj.release_qd[dyn.pos_index[n]]) for n in plant.positions})
    g = float(p[plant.parameter_names.index(cfg.gravity_parameter)])
    d = {
        "format": "longest-pitch-plan/1",
        "plant": {"model": plant.name, "parameter_overrides": dict(cfg.overrides),
                  "stiffness_parameter": cfg.stiffness_parameter, "gravity_parameter": cfg.gravity_parameter,
                  "Ks": _f(sw.ks),
                  "parameters_used": parameters_used(cfg, sw.ks),
                  "coordinates": plant.positions, "inputs": plant.input_names, "csv_names": names,
                  "record": planned_plant(plant, cfg, p, sw.ks)},
        "config": {"source": cfg.source, "mode": cfg.mode, "psi": "free" if cfg.psi is None else _f(cfg.psi),
                   "degree": cfg.degree, "grid": cfg.grid, "secondary": cfg.secondary},
        "limits": _limits_used(dyn, cfg, sw.k),
        "release": {
            "t_e": _f(traj.t_release), "theta_e": _f(sw.theta_e), "psi": _f(sw.psi), "psi_deg": _f(np.degrees(sw.psi)),
            "state": release_state, **traj.release_xz,
            "speed": _f(np.hypot(traj.release_xz["xd"], traj.release_xz["zd"])),
            # the release speed that stage 2 aimed at / stage 1's: 1 - [release] velocity_margin, or less where the
            # 1 kHz verify loop tightened a velocity limit below it (stage2.release_target_scale)
            "target_speed_fraction": _f(np.sqrt(sw.Y_target) / st1.release["speed"]),
            "stage1": {"q_e": [float(x) for x in st1.q_e], "qd_e": [float(x) for x in st1.qd_e],
                       "motor_qd_e": _f(st1.motor_qd_e), **st1.release, "k": _f(st1.k)},
            "q_e": [float(x) for x in st1.q_e], "qd_e": [float(x) for x in st1.qd_e],
            "motor_qd_e": _f(st1.motor_qd_e), "k": _f(st1.k), "x_e": _f(traj.release_xz["x"]), "z_e": _f(traj.release_xz["z"]),
            "g": g,
            # the mass that leaves the arm here (the ball; [plant] payload_parameter), None if nothing does
            "payload": {"parameter": cfg.payload_parameter,
                        "mass": _f(p[plant.parameter_names.index(cfg.payload_parameter)])}
            if cfg.payload_parameter else None,
        },
        "distance": {
            "d_opt": _f(st1.d_opt), "planned": _f(traj.distance), "fraction_of_d_opt": _f(frac),
            "within_1_percent": bool(reached),
            "shortfall_m": _f(st1.d_opt - traj.distance),
            "limited_by": [] if reached else sw.binding,
            "stage1_local_optima": st1.local_optima, "stage1_active": st1.active,
        },
        "Ks": _f(sw.ks),
        "bezier": {"degree": cfg.degree, "theta0": _f(sw.theta0), "theta_e": _f(sw.theta_e), "sigma_acos_branch": _f(sw.sigma),
                   "motor_form": f"delta = q_c(theta) + ({SPRING_TORQUE_SCALE:g} N m / Ks) * Bezier (spring torque)", "coefficients": vhc_rows},
        # hold_duration: the held pose kept before the onset (< 1 sample period) so that t_e is a sample's time
        "timing": {"hold_duration": _f(traj.hold_duration), "onset_duration": _f(traj.onset_duration),
                   "swing_duration": _f(traj.swing_duration),
                   "t_e": _f(traj.t_release), "sample_rate": _f(cfg.sample_rate), "samples": int(len(traj.frame))},
        "segments": [
            {"kind": onset.kind, "t_start": _f(traj.hold_duration), "t_end": _f(traj.hold_duration + onset.duration),
             "held_pose": {names[n]: _f(onset.held_pose[dyn.pos_index[n]]) for n in plant.positions},
             "form": "time-domain Bezier of the links, motor by flatness", "degree": int(onset.coeffs.shape[1] - 1),
             "thetad_end": _f(onset.thetad_end)},
            {"kind": "swing", "t_start": _f(traj.hold_duration + onset.duration), "t_end": _f(traj.t_release), "theta0": _f(sw.theta0),
             "theta_e": _f(sw.theta_e), "thetad0": _f(np.sqrt(max(sw.Y0, 0))), "start": kind,
             "form": "VHC (eq. (7), (17))", "E": _f(sw.E), "Q": _f(sw.Q),
             "planned_with_segment": bool(getattr(sw, "chained", False)),   # charging.solve_chained
             "thetad0_eq14": _f(np.sqrt(max((sw.Y_target - sw.Q) / sw.E, 0.0))) if sw.E > 0 else None},
        ],
        "active_constraints": {"stage1": st1.active, "stage2": sw.binding},
        "k_iteration": attempts,
        "solver": {"stage1": st1.solver, "stage2": sw.stats, "onset": onset.stats},
    }
    d["distance"]["k_search"] = _k_search(st1, attempts)
    d["braking"] = _braking(dyn, cfg, braking, no_braking, reshaped)
    if rigid is not None:
        d["spring_vs_rigid"] = {
            "rigid_d_opt": _f(rigid.d_opt),
            "rigid_definition": "stage 1 with the compliant link capped at the motor velocity limit (k = 1): the kinematic bound of a rigid arm with the same motor limits",
            "planned_distance": _f(traj.distance), "gain_m": _f(traj.distance - rigid.d_opt),
            "gain_percent": _f(100 * (traj.distance / rigid.d_opt - 1)), "Ks_opt": _f(sw.ks),
        }
    return d


def _k_search(st1, attempts) -> dict:
    """Where the k iteration (section II.B) stopped: the plan's k and the nearest larger k it tried, which gave no
    plan (its swings fell short, or could not be realised), with d_opt there. The iteration steps k by [release] k_factor, so the largest
    reachable k lies between the two; in `spring` mode d_opt grows with k, and a k between may plan a longer pitch
    (user test: starting at k 2.0 the steps missed 1.084 and planned 2.0018 instead of 2.0180 m)."""
    nearest = nearest_k_without_plan(attempts, st1.k)
    if nearest is None:
        return {"k": _f(st1.k), "nearest_k_without_plan": None, "d_opt_there": None}
    return {"k": _f(st1.k), "nearest_k_without_plan": _f(nearest["k"]), "d_opt_there": _f(nearest["d_opt"])}


def nearest_k_without_plan(attempts, k: float) -> dict | None:
    """The attempt (plan.json k_iteration entry) of the smallest k tried above `k`, or None. Every k tried above
    the plan's gave no plan: swings short of the release state, none solved (start None), or none realised.
    Shared by plan.json's k_search and k_search.KSearch.refine_k."""
    above = [a for a in attempts if a.get("k", 0.0) > k * (1 + 1e-12) and a.get("d_opt") is not None]
    return min(above, key=lambda a: a["k"]) if above else None


def _figure(path: Path, dyn, traj, sw, plan, braking=None):
    """release.png (`release_figure`)."""
    import matplotlib.pyplot as plt

    fig = release_figure(dyn, sw.params, traj.frame, traj.release_q, plan,
                         braking.frame if braking is not None else None)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def release_figure(dyn, p, frame, release_q, plan: dict, braking_frame=None):
    """Fig. 3 of the paper, as a matplotlib Figure: the whole arm (base, joints, tool) at release and at the held
    pose, the ball-holder path of the whole plan (onset/charging, swing and, with a braking (`braking_frame`), the
    stop after the release and the arm at its end), each path labelled with its length, the ballistic flight, the
    floor and z_min. `p`: the plant's parameters along the swing; `frame`: trajectory.csv's."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = column_names(dyn)
    npt = len(dyn.link_idx) + 1

    def tool_path(fr):
        Q = np.array([fr[names[n]].to_numpy() for n in dyn.plant.positions])
        return np.array(dyn.joint_points.map(Q.shape[1])(Q, p))[:, npt - 1:: npt]       # (2, samples)

    fig, ax = plt.subplots(figsize=(9, 5))
    frames = [frame] + ([braking_frame] if braking_frame is not None else [])
    colors = {"swing": "C0", "braking": "C4"}
    for fr in frames:
        tool, seg = tool_path(fr), fr["segment"].to_numpy()
        for sname in dict.fromkeys(seg):
            m = seg == sname
            length = float(np.sum(np.hypot(*np.diff(tool[:, m], axis=1))))
            # the length in the label: the onset's path is a few mm, hidden under the held pose's marker
            size = (f"{1e3 * length:.1f} mm" if length < 0.01 else f"{1e3 * length:.0f} mm" if length < 0.1 else
                    f"{length:.2f} m")
            ax.plot(tool[0, m], tool[1, m], "-" if sname == "swing" else ":", color=colors.get(sname, "C2"),
                    lw=1.5, label=f"ball holder path ({sname}, {size})")
    r = plan["release"]

    def arm(q, color, label, lw):
        jp = np.array(dyn.joint_points(q, p))
        xs = np.r_[jp[0, 0], jp[0]]
        zs = np.r_[0.0, jp[1]]                       # base on the floor below the first joint
        ax.plot(xs, zs, "-", color=color, lw=lw, label=label, solid_capstyle="round")
        ax.plot(jp[0, :-1], jp[1, :-1], "o", color=color, ms=6)
        ax.plot(jp[0, -1], jp[1, -1], "s", color=color, ms=6)

    arm(np.array(plan_state(dyn, plan["segments"][0]["held_pose"], names)), "0.6", "held pose (t = 0)", 3)
    arm(release_q, "k", "release configuration", 4)
    if braking_frame is not None:
        arm(np.array(plan_state(dyn, plan["braking"]["held_pose"], names)), "C4", "at rest after the braking", 1.5)
    g = r["g"]
    tf = flight_time(r["z"], r["zd"], g)
    t = np.linspace(0, tf, 200)
    ax.plot(r["x"] + r["xd"] * t, r["z"] + r["zd"] * t - g * t**2 / 2, "--", color="C1", label="ballistic flight (eq. (1))")
    ax.axhline(0, color="0.3", lw=0.8)
    ax.axhline(plan["limits"]["z_min"], color="C3", lw=0.6, ls=":", label="z_min")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]"); ax.set_ylabel("z [m]")
    ax.set_title(f"release psi = {r['psi_deg']:.1f} deg, d = {plan['distance']['planned']:.3f} m (d_opt {plan['distance']['d_opt']:.3f} m)")
    ax.legend(loc="upper right", fontsize=7)
    fig.tight_layout()
    return fig


def plan_state(dyn, state: dict, names: dict) -> list[float]:
    """Full coordinate vector (plant position order) from a {csv name: value} dict."""
    return [float(state[names[n]]) for n in dyn.plant.positions]


PLAN_FILES = ("plan.json", "trajectory.csv", "braking.csv", "release.png")   # what a plan's folder holds (write_outputs)


def _braking(dyn, cfg, braking, no_braking=None, reshaped=None) -> dict:
    """plan.json's `braking`: the segment after the release (planner/braking.py), or why there is none
    (`no_braking`: the PlanError of a search that found none, [braking] required = false); `release_reshaped`:
    the swings re-planned for a brakeable release (realise.brakeable_release: each horizon tried, and the
    distance of the plan before), absent where the first release had a braking."""
    if not cfg.braking_enabled:
        return {"enabled": False, "planned": False,
                "reason": f"{cfg.source} [braking] enabled = false: the plan ends at the release"}
    extra = {} if reshaped is None else {"release_reshaped": {
        # the horizon of the release kept, None if the plan kept is the first (with or without its braking)
        "horizon_s": _f(cfg.release_horizon) if cfg.release_horizon > 0 else None,
        "distance_before": _f(reshaped["distance_before"]),
        "tried": [{k: (_f(v) if isinstance(v, float) else v) for k, v in t.items()} for t in reshaped["tried"]]}}
    if braking is None:
        return {"enabled": True, "planned": False, "reason": no_braking.reason, "binding": no_braking.binding,
                **extra}
    names, plant = column_names(dyn), dyn.plant
    chk = braking.check
    return {**extra,
        "enabled": True, "planned": True, "file": "braking.csv", "t_start": _f(braking.t_release),
        "t_end": _f(braking.t_release + braking.duration), "duration": _f(braking.duration),
        "samples": int(len(braking.frame)),
        "form": "the onset NLP in reversed time (time-domain Bezier of the links, motor by flatness)",
        # the checkpoints it was solved on: [braking] grid, or twice that where its verify loop failed there
        "degree": cfg.braking_degree, "grid": braking.grid, "grid_refined": braking.grid != cfg.braking_grid,
        "held_pose": {names[n]: _f(braking.held_pose[dyn.pos_index[n]]) for n in plant.positions},
        "held_torques": dict(zip(plant.input_names, map(_f, braking.held_torques))),
        # the plant parameters along braking.csv that differ from the swing's: the payload gone (release.payload)
        "parameters_after_release": {cfg.payload_parameter: 0.0} if cfg.payload_parameter else {},
        "solver": braking.reversed_onset.stats,
        "verification": {"rounds": braking.rounds, "worst_ratio_to_limit": chk.worst_ratio,
                         "torque_recomputed_max_diff": chk.torque_mismatch,
                         "passive_row_residual_max": chk.passive_residual,
                         "motion_residual_max": chk.motion_residual},
    }


SEAL_OF = "every other field, files included, as JSON with sorted keys and no spaces (json.dumps sort_keys, separators)"


def plan_seal(plan: dict) -> str:
    """SHA-256 of plan.json's fields but `seal` (SEAL_OF, model.provenance.json_digest), as they read back from
    the file: by it the co-simulation tells a plan.json edited after planning (a plant parameter, a limit deleted,
    the `files` digests of another plan's CSVs) from the one verified here (cosim/plan.py)."""
    return json_digest(json.loads(json.dumps({k: v for k, v in plan.items() if k != "seal"}, default=_jsonable)))


def file_digest(path: Path) -> dict:
    """plan.json `files` entry of one written file: its SHA-256 and size, by which the co-simulation tells a
    trajectory edited, or copied from another plan, from the one verified here (cosim/plan.py)."""
    data = Path(path).read_bytes()
    return {"sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data)}


def write_outputs(out_dir: Path, plan: dict, traj, dyn, cfg, st1, sw, braking=None) -> None:
    """The plan's folder, atomically; `plan` gains `files`, the digests of the CSVs written beside it."""
    with atomic_directory(out_dir, PLAN_FILES) as tmp:
        traj.frame.to_csv(tmp / "trajectory.csv", index=False, float_format="%.9g")
        if braking is not None:
            braking.frame.to_csv(tmp / "braking.csv", index=False, float_format="%.9g")
        plan["files"] = {name: file_digest(tmp / name) for name in ("trajectory.csv", "braking.csv")
                         if (tmp / name).is_file()}
        plan["seal"] = {"sha256": plan_seal(plan), "of": SEAL_OF}
        with open(tmp / "plan.json", "w") as f:
            json.dump(plan, f, indent=2, default=_jsonable)
        _figure(tmp / "release.png", dyn, traj, sw, plan, braking)


def _jsonable(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.bool_):
        return bool(o)
    raise TypeError(f"not JSON serialisable: {type(o)}")
