"""The segment after the release: from the release state to rest, within every limit (`[braking]`).

Why: the pitch, as the paper plans it, ends at the release with the joints at their velocity limits (the
default plan: 1.9-3.2 rad/s). Held at its release pose instead, the co-simulated arm exceeded its torque
limits 2.4 x and its torque rates 90 x in the 0.5 s after the release (cosim `[run] extra_time`,
2026-12-17): no plan to send to a real arm. The paper plans no stop; this module plans one.

Formulation: the onset segment's NLP run backwards in time (charging.OnsetProblem, the same NLP, built once
per (chain, degree, grid)). The plant has no friction (dynamics.build_dynamics checks that r is quadratic in
the velocities), so its equations M(q) qdd + C(q, qd) qd + G(q) + K(q) = S u are even in the velocities:
q(t) is a motion under the torques u(t) exactly when q(T - t) is one under u(T - t). A braking segment from
the release state (q_e, qd_e, qdd_e) to a held pose is therefore an onset from a held pose to
(q_e, -qd_e, qdd_e), played backwards; velocities and torque rates change sign, and their limits are
symmetric. The release state is the swing's at theta_e (eq. (7a)-(7c), thetadd from (8a)) with thetad^2 from
the fine re-integration, as in trajectory.csv. The end is a static equilibrium (the held pose: the first
four derivatives zero), whose gravity torques the robot then holds.

The ball leaves at the release (`[plant] payload_parameter`, the plant's m_tip: a point mass at the tool
point): the segment is planned on the plant with that parameter 0 (`after_release_parameters`). Positions,
velocities and the motor's state are continuous across the release, and so are the torques, which the
drives cannot step: the torques that accelerated the arm with the ball, u_e, accelerate it without the ball
from the release on, M(q_e, p') qdd_e' = S u_e - C(q_e, qd_e, p') qd_e - G(q_e, p') - K (`released_acceleration`).
The segment starts from that qdd_e', and its torques at the release are u_e. Without a payload parameter
qdd_e' = qdd_e (the arm keeps its load).

Limits (positions, link and motor velocities, torques, torque rates, heights >= z_min): at the checkpoints
in the NLP, then at every sample (`[output] sample_rate`) on the plant (verify.check_samples), the pair of
samples across the release included; exceeded ones are tightened (verify.tighten) and the segment
re-solved from the one before, at most `[output] verify_rounds` times. Where that loop fails on `[braking] grid`
checkpoints, it runs once more on REFINE_FACTOR times as many (plan_braking).

Inputs: `ChainDynamics`, `PlannerConfig`, `SwingProblem`, `SwingSolution`, `Trajectory` (the plan up to
the release). Output: `BrakingSegment`: the duration, the held pose, the samples after the release
(braking.csv: trajectory.csv's columns, t continuing the plan's clock), solver statistics, verify rounds.
`plan_braking` raises a PlanError where no braking within the limits is found (a release at the velocity
limits with joints still speeding up can leave no room); realise.brakeable_release then re-plans the swing to
the same release state with those joints no longer speeding up (`[braking] release_horizons`), and applies
`[braking] required`: the plan fails, or is written without braking.csv, saying why.
"""
from __future__ import annotations

from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
import pandas as pd

from .config import MAX_GRID
from .charging import (OnsetSegment, first_converged, onset_problem, segment_bounds, segment_from_solution,
                       segment_guesses, segment_parameters)
from .errors import PlanError
from .stage2 import limit_vectors, violated_blocks
from .trajectory import sample_frame
from .verify import SampleCheck, check_samples, tighten, zero_margins

SEGMENT = "braking"     # the label of its samples (trajectory.csv's `segment` column)
# IPOPT iterations per guess: the braking solves that converged took 8-43 (default plan, degrees 13-23; psi 30 with
# velocity_margin 0.005), and one that finds none costs 3 guesses x this
BRAKING_MAX_ITER = 60
# IPOPT iterations of a verify re-solve (warm from the round before, on its grid): those that converged took 6-12
# (default, stiff, spring, charging test, psi 20 and 30, halved velocity limits, the second chain; 2026-12-17),
# those that did not ran to BRAKING_MAX_ITER with the infeasibility stalled at 0.1-0.6 (the second chain: 3.8 and 7 s)
BRAKING_RESOLVE_MAX_ITER = 25
# a braking whose verify loop fails on [braking] grid is solved again on this many times its checkpoints
REFINE_FACTOR = 2


@dataclass
class BrakingSegment:
    duration: float
    t_release: float
    held_pose: np.ndarray           # full coordinates at rest, where the braking ends
    held_torques: np.ndarray        # the inputs that hold it (static equilibrium)
    reversed_onset: OnsetSegment    # the NLP's solution, whose time runs backwards
    parameters: np.ndarray          # the plant parameters it was planned with (the payload gone: after_release_parameters)
    frame: pd.DataFrame             # the samples after the release (braking.csv)
    check: SampleCheck
    rounds: list
    grid: int                       # its checkpoints: [braking] grid, or REFINE_FACTOR x that (plan_braking)

    def sample(self, t):
        """q, qd, qdd, tau, taudot (full coordinates) at times t in [0, duration] after the release."""
        return after_release(self.reversed_onset, t)


def after_release(reversed_onset: OnsetSegment, t):
    """The braking's q, qd, qdd, tau, taudot at times t in [0, T] after the release, from the NLP's solution
    (module doc: played backwards, so velocities and torque rates change sign)."""
    q, v, a, tau, taud = reversed_onset.sample(reversed_onset.duration - np.asarray(t, dtype=float))
    return q, -v, a, tau, -taud


def after_release_parameters(dyn, cfg, p) -> np.ndarray:
    """The plant parameters after the release: `p` with `[plant] payload_parameter` (the thrown ball's mass) 0."""
    out = np.array(p, dtype=float).ravel()
    if cfg.payload_parameter:
        out[dyn.plant.parameter_names.index(cfg.payload_parameter)] = 0.0
    return out


def released_acceleration(dyn, q, v, a, p_before, p_after) -> np.ndarray:
    """qdd just after the release (module doc): the torques u_e that give `a` with the payload (p_before) are
    continuous across the release, so M(q, p_after) qdd = S u_e - C(q, v, p_after) v - G(q, p_after) - K, with
    S u_e the residual's value with the payload (the passive row holds there, B^T S = 0)."""
    if np.array_equal(p_before, p_after):
        return np.asarray(a, dtype=float)
    s_u = (np.array(dyn.mass(q, p_before)) @ a + np.array(dyn.bias(q, v, p_before)).ravel()
           + np.array(dyn.gravity_spring(q, p_before)).ravel())
    rhs = s_u - np.array(dyn.bias(q, v, p_after)).ravel() - np.array(dyn.gravity_spring(q, p_after)).ravel()
    return np.linalg.solve(np.array(dyn.mass(q, p_after)), rhs)


def plan_braking(dyn, cfg, prob, sw, traj, quiet: bool = True, guesses: slice = slice(None)) -> BrakingSegment:
    """The braking segment after the release of swing `sw` (module doc), checked at the sample rate on the
    plant; PlanError, naming the binding limits, if no segment is found or its samples stay over a limit.
    `guesses`: which of the generated guesses the first solve tries (all; realise.brakeable_release tries the
    first, then re-plans the release, and the others only if no re-planned release has a braking).

    Where a braking converges on `[braking] grid` but its verify loop cannot hold the samples there (a
    re-solve that does not converge, tightened limits that exclude the release, or the rounds used up), it is
    solved again on REFINE_FACTOR times as many checkpoints, from the last braking that converged (its
    variables do not depend on the grid) with the margins reset, and verified as before. Why: the second
    chain's 1 kHz velocity excesses (0.1 %, 0.1 s after a release 0.2 % below the limits) fell between the 30
    checkpoints; tightened, they excluded its release and it had no braking; on 60 it has one."""
    p_after = after_release_parameters(dyn, cfg, sw.params)
    release = prob.motion(sw, 1.0, traj.release_Y)      # q, qd, qdd at theta_e (the swing's, with the payload)
    coarse, rounds = cfg.braking_grid, []
    try:
        return _verified(dyn, cfg, sw, traj, release, p_after, coarse, None, guesses, rounds, quiet)
    except _GridTooCoarse as e:
        failed = e
    finer = min(REFINE_FACTOR * coarse, MAX_GRID)
    if finer <= coarse:
        raise failed.error
    try:
        return _verified(dyn, cfg, sw, traj, release, p_after, finer, failed.segment, guesses, rounds, quiet)
    except (_GridTooCoarse, PlanError) as e:
        err = e.error if isinstance(e, _GridTooCoarse) else e
        raise PlanError(f"{err.reason} (on [braking] grid {finer}, from the braking of grid {coarse}, whose verify "
                        f"loop had failed: {failed.error.reason})", binding=err.binding) from None


class _GridTooCoarse(Exception):
    """A braking converged on this grid but its verify loop cannot go on: why (`error`, a PlanError) and the
    last braking that converged (`segment`, the warm start of the same loop on a finer grid)."""

    def __init__(self, error: PlanError, segment: OnsetSegment):
        super().__init__(error.reason)
        self.error, self.segment = error, segment


def _verified(dyn, cfg, sw, traj, release, p_after, grid, warm, guesses, rounds, quiet) -> BrakingSegment:
    """The verify loop of plan_braking on `grid` checkpoints: solved from `warm` (a braking of a coarser grid)
    or the generated guesses, checked at 1 kHz, tightened and re-solved from the round before. `rounds`
    (plan.json's verify rounds, each with its grid) is appended to. Raises _GridTooCoarse once a braking has
    converged, else PlanError."""
    margins, seg = zero_margins(dyn), None
    q_rel, v_rel, _ = release
    for _ in range(cfg.verify_rounds + 1):
        beyond = release_outside_limits(dyn, cfg, sw.k, q_rel, v_rel, margins) if seg is not None else []
        if beyond:
            raise _GridTooCoarse(PlanError(
                f"{cfg.source} [braking]: the braking segment after the release exceeds limits at {cfg.sample_rate:g} Hz, "
                f"and those limits, tightened by the excesses, lie below the release state that the braking starts "
                f"from ({'; '.join(beyond)}): no re-solve can hold them. A release further below the velocity limits "
                "leaves room to stop: [release] velocity_margin (0.01 gave the second chain a 0.39 s braking at "
                "grid 30); [braking] enabled = false plans no stop", binding=rounds[-1]["violations"]), seg)
        try:
            new = _solve(dyn, cfg, sw, release, margins, quiet, warm=warm if seg is None else seg, which=guesses,
                         p_after=p_after, grid=grid, resolve=seg is not None)
        except PlanError as e:
            if seg is None:
                raise
            raise _GridTooCoarse(e, seg) from None
        seg = new
        frame = _samples(dyn, cfg, seg, traj.t_release)
        # the release sample first (trajectory.csv's last): the torque rate across the release is the braking's
        # too; that sample is the swing's, with the payload
        joined = pd.concat([traj.frame.iloc[-1:], frame], ignore_index=True)
        params = np.column_stack([sw.params] + [p_after] * len(frame))
        chk = check_samples(dyn, cfg, sw.k, SimpleNamespace(frame=joined), params, tick_after_end=False)
        over = [v for v in chk.violations if v.segment == SEGMENT]
        rounds.append({"round": len(rounds), "grid": grid, "violations": [v.describe() for v in over],
                       "duration": seg.duration, "iterations": seg.stats["iterations"]})
        if not over:
            held = np.array(dyn.inverse_dynamics(seg.held_pose, np.zeros(dyn.npos), np.zeros(dyn.npos),
                                                 p_after)).ravel()
            return BrakingSegment(duration=seg.duration, t_release=traj.t_release, held_pose=seg.held_pose,
                                  held_torques=held, reversed_onset=seg, parameters=p_after, frame=frame, check=chk,
                                  rounds=rounds, grid=grid)
        margins = keep_release_inside(dyn, cfg, sw.k, v_rel, margins, tighten(margins, over), over)
    raise _GridTooCoarse(PlanError(
        f"{cfg.source} [braking]: the braking segment after the release still exceeds limits at "
        f"{cfg.sample_rate:g} Hz after {cfg.verify_rounds} verify-and-tighten rounds (raise [braking] grid or "
        "[output] verify_rounds; [braking] enabled = false plans the pitch without a stop)",
        binding=rounds[-1]["violations"]), seg)


def keep_release_inside(dyn, cfg, k: float, v, before: dict, after: dict, violations: list) -> dict:
    """The velocity margins of a braking re-solve (`after`: verify.tighten of `before` by the 1 kHz
    `violations`), each capped halfway between the excess and the release velocity `v` where tighten's extra
    (MARGIN_EXTRA of the limit) would take the limit below the release velocity but the excess itself would
    not. Why: the release is 0.2 % below the velocity limits ([release] velocity_margin), and the extra is
    0.2 % of the limit, so any velocity excess of a joint released at its limit excluded the release (see
    release_outside_limits). The stiff spring's braking was 0.003 % over one: capped, it passes at its second
    check; tightened past the release, the plan had none."""
    lv0 = limit_vectors(dyn, cfg, k)
    room = lv0["vmax"] - np.abs(np.asarray(v, dtype=float))
    out = {key: (val.copy() if isinstance(val, np.ndarray) else val) for key, val in after.items()}
    for viol in violations:
        if viol.limit != "qd":
            continue
        i = viol.index
        need = before["qd"][i] + viol.excess
        if out["qd"][i] >= room[i] > need:
            out["qd"][i] = need + 0.5 * (room[i] - need)
    return out


def release_outside_limits(dyn, cfg, k: float, q, v, margins) -> list[str]:
    """The release positions and velocities (full coordinates) outside the limits tightened by the verify loop's
    `margins`, described. The braking NLP starts at the release state: its rows there are constants (the motor's
    velocity pinned by its junction row), so a re-solve with a coordinate beyond its tightened limit cannot
    converge. Found on the second chain: each such re-solve ran its four guesses to the iteration cap (16-20 s)
    before failing. The tolerance (1e-5 of the limit) is above what IPOPT accepts as converged."""
    lv, lv0 = limit_vectors(dyn, cfg, k, margins), limit_vectors(dyn, cfg, k)
    out = []
    for i, n in enumerate(dyn.plant.positions):
        tol = 1e-5 * lv0["vmax"][i]
        if abs(v[i]) > lv["vmax"][i] + tol:
            out.append(f"{n} velocity {abs(v[i]):.6g} above {lv['vmax'][i]:.6g} (limit {lv0['vmax'][i]:.6g})")
        span = 1e-5 * (lv0["qmax"][i] - lv0["qmin"][i])
        if not lv["qmin"][i] - span <= q[i] <= lv["qmax"][i] + span:
            out.append(f"{n} position {q[i]:.6g} outside [{lv['qmin'][i]:.6g}, {lv['qmax'][i]:.6g}]")
    return out


def _solve(dyn, cfg, sw, release, margins, quiet, warm, which: slice, p_after, grid: int,
           resolve: bool = False) -> OnsetSegment:
    """The reversed segment on the plant of `p_after`, on `grid` checkpoints: the onset NLP from a held pose to
    the release state (`release`: q, qd, qdd of the swing at theta_e) with negated velocities and the
    acceleration after the release; from `warm` alone (a verify round's re-solve, or a coarser grid's braking),
    else from the generated guesses `which`. Why warm alone: every braking re-solve that converged (default,
    stiff, spring, psi 20 and 30, second chain) did so from it, and the generated guesses after a warm start
    that failed ran to their iteration cap (the second chain: 3 x BRAKING_MAX_ITER iterations, 11-18 s).
    `resolve`: a verify round's re-solve, capped at BRAKING_RESOLVE_MAX_ITER iterations."""
    op = onset_problem(dyn, cfg.braking_degree, grid)
    q, v, a = release
    a = released_acceleration(dyn, q, v, a, sw.params, p_after)
    v = -v
    L = dyn.link_idx
    pvec = segment_parameters(dyn, op, cfg, sw.k, q, v, a, p_after, margins, SEGMENT)
    t_range = (cfg.braking_duration_min, cfg.braking_duration_max)
    lbw, ubw = segment_bounds(cfg, op, t_range)
    if warm is not None:
        guesses = [warm.w]
    else:
        guesses = segment_guesses(cfg, op.D, q[L], v[L], False, t_range=t_range)[which]
    if not guesses:     # `which` past the guesses (identical clipped ones are tried once)
        raise PlanError(f"{cfg.source} [braking]: no braking guesses left to try", binding=[])
    solver = op.solver(quiet, min(cfg.segment_max_iter, BRAKING_RESOLVE_MAX_ITER if resolve else BRAKING_MAX_ITER))
    sol, st, statuses, ok = first_converged(op, solver, guesses, pvec, lbw, ubw)
    if not ok:
        raise PlanError(
            f"{cfg.source} [braking]: no braking segment brings the arm from its release state to rest within the "
            f"limits (IPOPT: {sorted(set(statuses))}). What may leave room to stop: a release further below the "
            f"velocity limits ([release] velocity_margin), or looser [limits] tau_rate_max (to brake, the torques "
            f"must reverse); [braking] enabled = false plans no stop. (On the LWR4+ pitch a margin of 0.005 was "
            f"enough at a psi of 30 deg, and not even 0.1 at 45 deg: planner/README.md and DESIGN_NOTES.md on the braking.)",
            binding=violated_blocks(op, np.array(sol["g"]).ravel()) or
            ["duration bounds [braking] duration_min/duration_max"])
    return segment_from_solution(op, np.array(sol["x"]).ravel(), pvec, p_after, SEGMENT, 0.0, st, float(sol["f"]), q)


def _samples(dyn, cfg, seg: OnsetSegment, t_release: float) -> pd.DataFrame:
    """The samples of the plan's clock after t_release, to the first at or after the end (at rest there)."""
    rate, T = cfg.sample_rate, seg.duration
    first = int(np.floor(t_release * rate + 1e-9)) + 1       # trajectory.assemble's last sample is at the release
    last = int(np.ceil((t_release + T) * rate - 1e-9))
    ts = np.arange(first, last + 1) / rate
    tl = np.clip(ts - t_release, 0.0, T)
    q, v, a, tau, _ = after_release(seg, tl)
    return sample_frame(dyn, ts, q, v, a, tau, np.full(len(ts), np.nan), np.full(len(ts), SEGMENT, dtype=object))
