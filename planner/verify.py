"""Check of the resampled plan against every limit, by re-evaluating the plant (not the optimiser).

Inputs: `ChainDynamics`, `PlannerConfig`, the compliant-link velocity gain k (spring mode cap),
the `Trajectory` (1 kHz samples of q, qd, qdd of every coordinate, segment labels) and the plant
parameter vector with the plan's Ks.
Output: `check_samples(...) -> SampleCheck`: the torques recomputed from `plant.residual`
(u = S^+ r(q, qd, qdd, 0, p), eq. (8c)-(8f)), the residual of the passive row (eq. (8a), must be
~0: the samples are a motion of the plant), and a list of `Violation`s: limit name, index,
segment, worst excess and where. Torque rates are finite differences of consecutive samples
(what a controller sampling at 1 kHz sees); heights are the tool point and the moving joints.
Samples that are not a motion of the plant (the passive row not ~0, or q, qd, qdd that disagree in
time) are a PlanError, not a violation: no tightened limit mends them.

`tighten(margins, violations, limits)` turns violations into larger margins for the NLPs of the
segment where they occur: margin += excess + MARGIN_EXTRA x limit (realise.py's verify-and-tighten loop).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .dynamics import column_names
from .errors import PlanError

MARGIN_EXTRA = 2e-3      # added to each excess when tightening, relative to the limit
TOL = 1e-9               # relative tolerance of the check (round-off only)
PASSIVE_TOL = 1e-6       # passive-row residual over the largest torque limit: round-off (1.8e-14 N m, default plan)
MOTION_TOL = 0.03        # trapezoid residual of two consecutive samples over h x the coordinate's velocity limit
                         # (largest |acceleration|): at 1 kHz at most 0.0036 on the default plan, 0.011 on a braking
                         # planned with 3 % margins; 0.5-1.5 with the ODE of Y (eq. (10)) off by its factor 2 while
                         # thetadd kept the reduced dynamics
MOTION_H = 1e-3          # s: a sample period longer than this widens the ratio's scale by h / MOTION_H


@dataclass
class Violation:
    limit: str            # 'q_min' | 'q_max' | 'qd' | 'tau' | 'tau_rate' | 'z'
    index: int            # coordinate (plant position order) or input index; 0 for 'z'
    name: str             # variable name (e.g. 'q[1]', 'tau2', 'height of point 3')
    segment: str          # 'swing' or the onset/charging segment kind
    excess: float         # worst amount over the limit (SI)
    limit_value: float
    t: float              # time of the worst sample

    def describe(self) -> str:
        return f"{self.limit} {self.name} over by {self.excess:.4g} (limit {self.limit_value:.4g}) at t = {self.t:.3f} s in the {self.segment} segment"


@dataclass
class SampleCheck:
    tau: np.ndarray                   # (nu, n_samples) recomputed from plant.residual
    tau_rate: np.ndarray              # (nu, n_samples - 1)
    passive_residual: float           # max |B^T r| over the samples (N m)
    torque_mismatch: float            # max |tau_csv - tau_recomputed| (N m)
    motion_residual: dict = field(default_factory=dict)  # 'velocity' / 'acceleration' -> worst ratio (_motion_residuals)
    violations: list[Violation] = field(default_factory=list)
    worst_ratio: dict = field(default_factory=dict)   # limit name -> max |value| / limit over the samples


def zero_margins(dyn) -> dict:
    return {"q_min": np.zeros(dyn.npos), "q_max": np.zeros(dyn.npos), "qd": np.zeros(dyn.npos),
            "tau": np.zeros(dyn.nu), "tau_rate": np.zeros(dyn.nu), "z": 0.0}


def check_samples(dyn, cfg, k: float, traj, params, tick_after_end: bool = True) -> SampleCheck:
    """Every limit at every sample of `traj.frame` (module doc). `tick_after_end`: the last sample is the
    release, and the tick after it is checked too (not for the braking segment, which ends at rest)."""
    from .stage2 import limit_vectors

    plant = dyn.plant
    fr = traj.frame
    names = column_names(dyn)
    acc_name = {n: ("dd" + names[n]) for n in plant.positions}
    Q = np.array([fr[names[n]].to_numpy() for n in plant.positions])
    V = np.array([fr["d" + names[n]].to_numpy() for n in plant.positions])
    A = np.array([fr[acc_name[n]].to_numpy() for n in plant.positions])
    ns = Q.shape[1]
    _require_finite(fr, [names[n] for n in plant.positions] + ["d" + names[n] for n in plant.positions]
                    + list(acc_name.values()) + [names[u] for u in plant.input_names] + ["t"])
    r0 = np.array(plant.residual.map(ns)(Q, V, A, np.zeros((dyn.nu, ns)), params))   # = S u at the samples
    tau = dyn.S_pinv @ r0
    passive_rows = np.atleast_2d(dyn.B @ r0) if ns else np.zeros((0, 0))      # B^T r, eq. (8a): ~0 at every sample
    passive = float(np.max(np.abs(passive_rows))) if ns else 0.0
    tau_csv = np.array([fr[names[u]].to_numpy() for u in plant.input_names])
    mismatch = float(np.max(np.abs(tau_csv - tau))) if ns else 0.0
    t = fr["t"].to_numpy()
    seg = fr["segment"].to_numpy()
    lv = limit_vectors(dyn, cfg, k)
    motion = _require_a_motion(plant, cfg, t, seg, Q, V, A, passive_rows, lv["vmax"])
    rate = np.diff(tau, axis=1) / np.diff(t)[None, :]
    H = np.array(dyn.heights.map(ns)(Q, params))
    out: list[Violation] = []
    ratios = {}

    def scan(limit, idx, name, excess, lim_value, seg_of, pairs=False):
        # excess: array over samples (value - limit), or over consecutive sample pairs (pairs=True, one shorter
        # than seg_of); a violation per segment. A pair across a junction counts for both segments: the rate
        # there is made by the end of one and the start of the other (a swing from rest starts at rate 0, so
        # charging it to the swing alone left it untouched by the re-solves)
        for sname in dict.fromkeys(seg_of):
            m = ((seg_of[1:] == sname) | (seg_of[:-1] == sname)) if pairs else seg_of == sname
            e = np.where(m, excess, -np.inf)
            j = int(np.argmax(e))
            if e[j] > TOL * max(1.0, abs(lim_value)):
                tj = t[min(j, len(t) - 1)]     # a pair: its first sample
                out.append(Violation(limit, idx, name, str(sname), float(e[j]), float(lim_value), float(tj)))

    # the tick after the last sample (the first after the release, which co-simulation checks too): the
    # controller still holds its last command, so the velocity is about the last one plus one control period
    # of the last acceleration
    v_next = V[:, -1] + A[:, -1] / cfg.sample_rate if ns else np.zeros(dyn.npos)
    for i, n in enumerate(plant.positions):
        scan("q_min", i, n, lv["qmin"][i] - Q[i], lv["qmin"][i], seg)
        scan("q_max", i, n, Q[i] - lv["qmax"][i], lv["qmax"][i], seg)
        scan("qd", i, n, np.abs(V[i]) - lv["vmax"][i], lv["vmax"][i], seg)
        ratios[f"velocity {n}"] = float(np.max(np.abs(V[i])) / lv["vmax"][i])
        if ns and tick_after_end:     # a violation if [release] limit_after_release (stage 2 bounds it), else reported
            ratios[f"velocity {n} one tick after the release"] = float(abs(v_next[i]) / lv["vmax"][i])
            ex = abs(v_next[i]) - lv["vmax"][i]
            if cfg.limit_after_release and ex > TOL * max(1.0, lv["vmax"][i]):
                out.append(Violation("qd", i, f"{n} one tick after the release", str(seg[-1]), float(ex),
                                     float(lv["vmax"][i]), float(t[-1] + 1.0 / cfg.sample_rate)))
    # torque rates: finite differences of consecutive samples (pairs)
    for k_u, u in enumerate(plant.input_names):
        scan("tau", k_u, u, np.abs(tau[k_u]) - lv["taumax"][k_u], lv["taumax"][k_u], seg)
        scan("tau_rate", k_u, u, np.abs(rate[k_u]) - lv["ratemax"][k_u], lv["ratemax"][k_u], seg, pairs=True)
        ratios[f"torque {u}"] = float(np.max(np.abs(tau[k_u])) / lv["taumax"][k_u])
        ratios[f"torque rate {u}"] = float(np.max(np.abs(rate[k_u])) / lv["ratemax"][k_u]) if rate.size else 0.0
    for j in range(H.shape[0]):
        point = dyn.moving_points[j] + 1
        label = "tool point" if point == len(dyn.link_idx) + 1 else f"joint {point}"
        scan("z", 0, f"height of the {label}", lv["zmin"] - H[j], lv["zmin"], seg)
    ratios["lowest height [m]"] = float(H.min()) if H.size else float("nan")
    return SampleCheck(tau=tau, tau_rate=rate, passive_residual=passive, torque_mismatch=mismatch,
                       motion_residual=motion, violations=out, worst_ratio=ratios)


def _motion_residuals(t, seg, Q, V, A, vmax) -> dict:
    """Whether the samples are one motion in time: for each pair of consecutive samples and each coordinate, the
    trapezoid rule's residual |q_k+1 - q_k - h (qd_k + qd_k+1) / 2| over h x the coordinate's velocity limit
    `vmax`, and the same of qd against qdd over h x its largest |qdd| within a segment (qdd may jump at a
    junction: the ball's release); below 1 kHz over h / MOTION_H times that too, since the rule's own error grows
    with h (as h^1.7 on the default plan's braking: 0.0026 of the ratio at 1 kHz, 0.12 at 100 Hz). Returns
    {'velocity' | 'acceleration': (worst ratio, coordinate index, first sample of the pair)}."""
    out = {}
    h = np.diff(t)[None, :]
    same = seg[1:] == seg[:-1]
    for kind, X, D, pairs in (("velocity", Q, V, np.ones_like(same)), ("acceleration", V, A, same)):
        if X.shape[1] < 2 or not pairs.any():
            out[kind] = (0.0, 0, 0)
            continue
        res = np.abs(np.diff(X, axis=1) - h * (D[:, 1:] + D[:, :-1]) / 2)
        peak = np.asarray(vmax, float)[:, None] if kind == "velocity" else np.max(np.abs(D), axis=1, keepdims=True)
        # the pair's own h widens it: a stretched time widens its own tolerance too, but only as h, where the
        # defects this is for (a time parametrisation off, a wrong qdd) grow the residual as h itself
        scale = h * np.maximum(peak, 1e-12) * np.maximum(1.0, h / MOTION_H)
        ratio = np.where(pairs[None, :], res / scale, 0.0)
        i, j = np.unravel_index(int(np.argmax(ratio)), ratio.shape)
        out[kind] = (float(ratio[i, j]), int(i), int(j))
    return out


def _require_a_motion(plant, cfg, t, seg, Q, V, A, passive_rows, vmax) -> dict:
    """PlanError unless the samples are a motion of the plant: the passive row (eq. (8a), B^T r = 0) holds at
    every sample, and q, qd, qdd agree in time (_motion_residuals). Why: the limit checks and the torques
    recomputed from plant.residual judge each sample alone, so a time parametrisation that disagreed with the
    reduced dynamics (the ODE of Y, eq. (10)) or a wrong beta (eq. (9)) planned, passed every limit and landed
    elsewhere in a simulation. Returns the motion residuals ({kind: worst ratio}) for plan.json."""
    scale = max(1.0, float(np.max(np.abs(cfg.limits.tau_max))))
    found = []
    if passive_rows.size and np.max(np.abs(passive_rows)) > PASSIVE_TOL * scale:
        j = int(np.argmax(np.max(np.abs(passive_rows), axis=0)))
        found.append(f"the passive row of eq. (8a) is {float(np.max(np.abs(passive_rows[:, j]))):.3g} N m at t = "
                     f"{t[j]:.4f} s ({seg[j]} segment; round-off is below {PASSIVE_TOL * scale:.2g})")
    motion = _motion_residuals(t, seg, Q, V, A, vmax)
    for kind, (ratio, i, j) in motion.items():
        if ratio > MOTION_TOL:
            what, scale = (("position and velocity", "velocity limit") if kind == "velocity" else
                           ("velocity and acceleration", "largest acceleration"))
            found.append(f"{plant.positions[i]}'s {what} disagree between t = {t[j]:.4f} and {t[j + 1]:.4f} s "
                         f"({seg[j]} segment) by {ratio:.3g} x h x its {scale} (at most {MOTION_TOL:g})")
    if found:
        raise PlanError("the plan's samples are not a motion of the plant: " + "; ".join(found) + ". A defect of "
                        "the time parametrisation or of the reduced dynamics, not of a limit, so no re-solve can "
                        "mend it")
    return {kind: ratio for kind, (ratio, _, _) in motion.items()}


def _require_finite(frame, columns: list[str]) -> None:
    """PlanError naming the first sample that is not finite. Why: every limit test below is a comparison, and a
    NaN passes each one (NaN > limit is false), so a numerically broken sample would pass as within the limits."""
    vals = frame[columns].to_numpy(dtype=float)
    bad = ~np.isfinite(vals)
    if bad.any():
        row, col = np.argwhere(bad)[0]
        t = frame["t"].iloc[row]
        raise PlanError(f"the plan's samples are not finite: {columns[col]} = {vals[row, col]} at sample {row} "
                        f"(t = {t:.4f} s, segment {frame['segment'].iloc[row]}), so no limit check can pass them; "
                        "a numerically broken solution (time parametrisation or segment) is not a plan",
                        binding=[f"{columns[col]} not finite"])


def tighten(margins: dict, violations: list[Violation]) -> dict:
    """margins[limit][index] += excess + MARGIN_EXTRA x |limit| for each violation (z: scalar)."""
    m = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in margins.items()}
    for v in violations:
        add = v.excess + MARGIN_EXTRA * max(abs(v.limit_value), 1e-3 if v.limit == "z" else 1e-6)
        if v.limit == "z":
            m["z"] = max(m["z"], 0.0) + add
        else:
            m[v.limit][v.index] += add
    return m


def margins_as_dict(dyn, margins: dict) -> dict:
    """JSON form of the margins (names per coordinate/input)."""
    pos, inp = dyn.plant.positions, dyn.plant.input_names
    return {"q_min": dict(zip(pos, map(float, margins["q_min"]))), "q_max": dict(zip(pos, map(float, margins["q_max"]))),
            "qd": dict(zip(pos, map(float, margins["qd"]))), "tau": dict(zip(inp, map(float, margins["tau"]))),
            "tau_rate": dict(zip(inp, map(float, margins["tau_rate"]))), "z": float(margins["z"])}


def junction_margins(dyn, cfg, k: float, q0, v0, a0, params, onset_margins: dict, swing_margins: dict):
    """Swing margins that keep the junction state inside the onset's tightened limits.

    The onset/charging segment ends exactly at the swing's start state (q, qd, qdd and so the
    torques are continuous there). When the verify loop tightens a limit of the onset segment
    that the swing's start lies at (e.g. a swing starting at a joint's position limit), the onset
    NLP becomes infeasible unless the swing starts inside the tightened limit too. For every
    limit (position, velocity, torque, height) that the start state q0, v0, a0 (full coordinates)
    violates under `onset_margins`, the swing's margin is raised to the onset's plus
    MARGIN_EXTRA x |limit|. Returns (new swing margins, list of the limit names moved).
    """
    from .stage2 import limit_vectors

    lv = limit_vectors(dyn, cfg, k, onset_margins)
    base = limit_vectors(dyn, cfg, k)
    tau = np.array(dyn.inverse_dynamics(q0, v0, a0, params)).ravel()
    hts = np.array(dyn.heights(q0, params)).ravel()
    m = {key: (val.copy() if isinstance(val, np.ndarray) else val) for key, val in swing_margins.items()}
    moved = []

    def share(key, idx, over, lim_value, name):
        if over <= 0:
            return
        extra = MARGIN_EXTRA * max(abs(lim_value), 1e-3 if key == "z" else 1e-6)
        if key == "z":
            m["z"] = max(m["z"], onset_margins["z"]) + extra
        else:
            m[key][idx] = max(m[key][idx], onset_margins[key][idx]) + extra
        moved.append(f"{key} {name}")

    for i, n in enumerate(dyn.plant.positions):
        share("q_min", i, lv["qmin"][i] - q0[i], base["qmin"][i], n)
        share("q_max", i, q0[i] - lv["qmax"][i], base["qmax"][i], n)
        share("qd", i, abs(v0[i]) - lv["vmax"][i], base["vmax"][i], n)
    for i, u in enumerate(dyn.plant.input_names):
        share("tau", i, abs(tau[i]) - lv["taumax"][i], base["taumax"][i], u)
    if hts.size:
        share("z", 0, lv["zmin"] - hts.min(), base["zmin"], "height")
    return m, moved
