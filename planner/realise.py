"""A swing made a plan: the segment before it, the 1 kHz verify-and-tighten loop, and the braking after it.

`realise(dyn, cfg, prob, p, st1, sw, quiet)` turns one stage-2 swing that reaches the release state (a
`SwingSolution` of stage2.py, with stage 1's `Stage1Result`) into a plan that holds every limit at every sample:
  1. the swing alone checked at the sample rate and re-solved under tightened limits (`verify_swing_alone`);
  2. the onset or charging segment from the held pose to the swing's start (eq. (14); charging.py), on
     `[charging] first_grid` checkpoints first, or planned together with the swing where no segment from a
     held pose reaches its start (`_first_segment`);
  3. the chained 1 kHz trajectory (trajectory.py) re-evaluated on the plant (verify.py); each limit exceeded is
     tightened in its segment's NLP and the segments re-solved, at most `[output] verify_rounds` times
     (`tighten_and_resolve`, `_refine_coarse_onset`).
It returns (st1, sw, onset, traj, chk, rounds, margins) or raises PlanError. `brakeable_release` then plans the
braking after the release (braking.py), re-planning the swing to the same release state where none is found.

A swing "reaches" the release state when Y_e / Y_target >= 1 - REACHED_TOL (`reached`); the k iteration that
chooses which swings to realise is k_search.py. Inputs and outputs are the planner's own types: nothing here
reads a file or writes one.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from .errors import PlanError

REACHED_TOL = 1e-3   # Y_e / Y_target >= 1 - REACHED_TOL counts as reaching the release state
ONSET_FIRST_MAX_ITER = 30   # IPOPT iterations per guess of an onset on [charging] first_grid and of its warm
                            # refinement (the default's takes 13, psi 45's 19; the stiff spring's, k fixed at 1,
                            # took 99 there, and 21 on its own grid)
JUNCTION_HELD_TOL = 1e-9   # rad, rad/s, rad/s^2: the held start state equals the old one (fixed variables)


def onset_first_grid_on(cfg) -> bool:
    """An onset before a swing from rest is solved on [charging] first_grid checkpoints first (realise)."""
    return 0 < cfg.onset_first_grid < cfg.onset_grid


def first_onset_max_iter(cfg) -> int:
    """IPOPT iterations per guess of an onset's solve on its first grid (ONSET_FIRST_MAX_ITER; realise)."""
    return min(cfg.segment_max_iter, ONSET_FIRST_MAX_ITER)


def reached(sw) -> bool:
    """Whether swing `sw` reaches the release state (Y_e / Y_target within REACHED_TOL of 1)."""
    return bool(sw.Y_e >= (1 - REACHED_TOL) * sw.Y_target)


def distance_fraction(sw) -> float:
    """The release speed of swing `sw` as a fraction of the target's, sqrt(Y_e / Y_target); times d_opt, the
    estimate by which swings short of the release state are ranked (k_search.KSearch)."""
    return float(np.sqrt(max(sw.Y_e, 0.0) / sw.Y_target))


def realise(dyn, cfg, prob, p, st1, sw, quiet):
    """Onset/charging segment from the held pose and the 1 kHz verify-and-tighten loop for one swing.

    If no segment from a held pose reaches the swing's start, segment and swing are re-planned as one
    NLP (charging.solve_chained), and so are their re-solves (plan.json: the swing segment's
    `planned_with_segment`). The 1 kHz samples are re-evaluated on the plant; every limit exceeded
    in a segment is tightened in that segment's NLP by the excess plus a margin (verify.tighten), a limit tightened past the
    shared junction state is moved in the swing too (verify.junction_margins), and the segments are
    re-solved warm-started, at most cfg.verify_rounds times; a swing that alone exceeds a limit is first
    re-solved with its start held, keeping the segment (resolve_holding_start). Before any segment, the swing
    alone is checked and re-solved the same way (verify_swing_alone). Raises PlanError if a segment has no
    solution or limits remain exceeded. Returns (st1, sw, onset, traj, chk, rounds, margins).
    """
    from .trajectory import assemble
    from .verify import check_samples, zero_margins

    margins = {"swing": zero_margins(dyn), "onset": zero_margins(dyn)}
    sw, rounds = verify_swing_alone(dyn, cfg, prob, st1, p, sw, margins, quiet)
    sw, onset, coarse = _first_segment(dyn, cfg, prob, st1, sw, quiet)
    for rnd in range(cfg.verify_rounds + 1):
        traj = assemble(dyn, cfg, prob, st1, sw, onset)
        chk = check_samples(dyn, cfg, sw.k, traj, sw.params)
        rounds.append({"round": rnd, "violations": [v.describe() for v in chk.violations],
                       "distance": traj.distance, "Y_e/Y_target": sw.Y_e / sw.Y_target})
        if not chk.violations:
            return st1, sw, onset, traj, chk, rounds, margins
        if rnd == cfg.verify_rounds:
            raise PlanError(
                f"the plan still exceeds limits at {cfg.sample_rate:g} Hz after {cfg.verify_rounds} verify-and-tighten "
                "rounds (raise [output] verify_rounds, or refine [vhc] grid or [charging] grid)",
                binding=[v.describe() for v in chk.violations])
        on_sw = [v for v in chk.violations if v.segment == "swing"]
        on_on = [v for v in chk.violations if v.segment != "swing"]
        if coarse and on_on and not on_sw and not sw.chained:
            # over a limit between the coarse checkpoints only: the onset on its own grid, no margin yet
            rounds[-1]["onset_grid_refined"] = cfg.onset_grid
            sw, onset = _refine_coarse_onset(dyn, cfg, prob, st1, sw, onset, margins, quiet)
        else:
            sw, onset = tighten_and_resolve(dyn, cfg, prob, st1, p, sw, onset, margins, on_sw, on_on, rounds[-1],
                                             quiet)
        coarse = False


def _refine_coarse_onset(dyn, cfg, prob, st1, sw, onset, margins, quiet):
    """A verify round of `realise` for an onset solved on [charging] first_grid checkpoints that exceeds a
    limit between them: the onset solved on its own grid, warm-started from the coarse one (its variables do
    not depend on the grid: the second chain's refinement takes 14 iterations so, 163 from the guesses) within
    ONSET_FIRST_MAX_ITER; if that fails, from the guesses, as a plan without first_grid starts (the psi 45
    plan's warm start ran to its cap of 100, and with the guesses nearest the coarse onset's duration two more
    did); if no onset is found, segment and swing planned together. Returns (sw, onset)."""
    from .charging import solve_chained, solve_onset

    capped = replace(cfg, segment_max_iter=first_onset_max_iter(cfg))
    try:
        try:
            return sw, solve_onset(dyn, capped, prob, sw, quiet=quiet, margins=margins["onset"], warm=onset,
                                   max_guesses=1)
        except PlanError:
            return sw, solve_onset(dyn, cfg, prob, sw, quiet=quiet, margins=margins["onset"])
    except PlanError:
        return solve_chained(dyn, cfg, prob, st1, sw, quiet=quiet, margins=margins, warm_onset=onset)


def tighten_and_resolve(dyn, cfg, prob, st1, p, sw, onset, margins, on_sw, on_on, record, quiet):
    """A verify round of `realise`: each limit exceeded in a segment (`on_sw` in the swing, `on_on` in the
    segment before it) tightened in that segment's margins (verify.tighten, `margins` updated in place), and
    the segments re-solved warm-started. `record` is the round's entry in plan.json's verify rounds.
    Returns (sw, onset)."""
    from .charging import solve_chained, solve_onset, swing_start_state
    from .verify import junction_margins, tighten

    margins["onset"] = tighten(margins["onset"], on_on)
    # the junction is shared: an onset limit tightened past the swing's start state moves the swing's too
    margins["swing"], moved = junction_margins(dyn, cfg, sw.k, *swing_start_state(prob, sw), sw.params,
                                               margins["onset"], margins["swing"])
    record["junction_margins_shared"] = moved
    if sw.chained:
        # one NLP: both segments' margins, warm-started from both
        margins["swing"] = tighten(margins["swing"], on_sw)
        return solve_chained(dyn, cfg, prob, st1, sw, quiet=quiet, margins=margins, warm_onset=onset)
    if on_sw or moved:
        margins["swing"] = tighten(margins["swing"], on_sw)
        held = resolve_holding_start(prob, cfg, st1, p, sw, margins["swing"], quiet) if not (on_on or moved) else None
        if held is not None:
            # only the swing exceeded a limit and its re-solve kept the junction: the segment stays as it is
            record["segment_kept"] = True
            return held, onset
        sw = resolve_swing(prob, cfg, st1, p, sw, margins["swing"], quiet)
    try:
        return sw, solve_onset(dyn, cfg, prob, sw, quiet=quiet, margins=margins["onset"], warm=onset)
    except PlanError:
        # the tightened segment cannot reach the swing's start any more: plan both together from here on
        return solve_chained(dyn, cfg, prob, st1, sw, quiet=quiet, margins=margins, warm_onset=onset)


def _first_segment(dyn, cfg, prob, st1, sw, quiet):
    """The segment from the held pose to the swing's start, before any verify round: an onset (before a swing
    from rest) on [charging] first_grid checkpoints first (`coarse`: kept if the 1 kHz check passes, else solved
    again on its grid before any limit is tightened, realise), else on its own grid; if no segment from a held
    pose reaches the swing's start, segment and swing planned together (charging.solve_chained). Returns
    (sw, onset, coarse)."""
    from .charging import screened, solve_chained, solve_onset

    coarse = sw.y0_max == 0.0 and onset_first_grid_on(cfg)
    if coarse:
        capped = replace(cfg, segment_max_iter=first_onset_max_iter(cfg), onset_grid=cfg.onset_first_grid)
        try:
            return sw, solve_onset(dyn, capped, prob, sw, quiet=quiet), True
        except PlanError:
            pass            # not found there within its budget: on its own grid at once
    try:
        return sw, screened(solve_onset, cfg, sw, dyn, prob=prob, quiet=quiet), False
    except PlanError as e_onset:
        # the swing's start cannot be reached from a held pose: plan segment and swing together
        try:
            sw, onset = screened(solve_chained, cfg, sw, dyn, prob=prob, st1=st1, quiet=quiet)
        except PlanError as e_joint:
            raise PlanError(f"{e_onset.reason}; planned together with the swing: {e_joint.reason}",
                            binding=e_onset.binding + e_joint.binding) from None
        return sw, onset, False


def verify_swing_alone(dyn, cfg, prob, st1, p, sw, margins, quiet):
    """The swing alone at the sample rate (from its own start at t = 0, before a segment is planned to it),
    re-solved under tightened limits (margins["swing"], updated in place) until no sample exceeds a limit, at
    most cfg.verify_rounds times. Why: the swing's excesses between the NLP's checkpoints sit near the
    release, and a swing re-solved after its segment moves the start, so the segment is re-solved too (the
    default plan's first verify round: 20 IPOPT iterations, 0.67 s). Only a swing from rest: a charging
    swing's start (thetad_0 of eq. (14)) is what its segment must reach, and with it checked alone first the
    charging test plan ended at Y_e/Y_target 0.994 (1.9766 instead of 1.9831 m). Returns the swing and its
    rounds for plan.json (`"segment": "swing alone"`). The chained verify loop (realise) then checks the
    whole plan, whose samples are shifted by the segment's duration."""
    from .trajectory import assemble
    from .verify import check_samples, tighten

    rounds = []
    for rnd in range(cfg.verify_rounds if sw.y0_max == 0.0 else 0):
        traj = assemble(dyn, cfg, prob, st1, sw, None)
        chk = check_samples(dyn, cfg, sw.k, traj, sw.params)
        rounds.append({"round": rnd, "segment": "swing alone", "violations": [v.describe() for v in chk.violations],
                       "Y_e/Y_target": sw.Y_e / sw.Y_target})
        if not chk.violations:
            break
        margins["swing"] = tighten(margins["swing"], chk.violations)
        sw = resolve_swing(prob, cfg, st1, p, sw, margins["swing"], quiet)
    return sw, rounds


def resolve_swing(prob, cfg, st1, p, sw, margins, quiet):
    """Swing `sw` re-solved under the tightened `margins` (its k kept): warm-started from it first; if that
    fails under the tightened limits, the generated guesses follow (stage2.solve_swing)."""
    from .stage2 import solve_swing

    resolved = solve_swing(prob, cfg, st1, p, y0_max=sw.y0_max, quiet=quiet, margins=margins, seeds=[sw])
    resolved.k = sw.k
    return resolved


def resolve_holding_start(prob, cfg, st1, p, sw, margins, quiet):
    """Re-solve swing `sw` under tightened `margins` with its start state held (stage2.solve_swing
    `keep_start`), or None if that fails, loses release speed (Y_e below (1 - REACHED_TOL) of `sw`'s),
    lets a velocity one control period after the release exceed its limit where `sw`'s did not, or
    moves the junction state. Why: verify violations of a swing sit mostly near the release (the torque
    rates between grid points at the highest speed); a re-solve that keeps the start keeps the segment
    planned to it, which is otherwise re-solved too (most of a verify round's time). The tick after the
    release: with the start held, the default plan's first re-solve ended with q1 speeding up at
    9.6 rad/s^2 at its velocity limit, and co-simulation (which checks that tick, the last command still
    held) saw q1 and q3 0.16 % over; a free re-solve does not do that there. With `[release]
    limit_after_release` (default) the held re-solve itself bounds that velocity; the check guards the
    plans made without it."""
    from .charging import swing_start_state
    from .stage2 import limit_vectors, solve_swing, velocity_after_release

    try:
        held = solve_swing(prob, cfg, st1, p, y0_max=sw.y0_max, quiet=quiet, margins=margins, keep_start=sw)
    except PlanError:
        return None
    held.k = sw.k
    if held.Y_e < (1 - REACHED_TOL) * sw.Y_e:
        return None
    vmax = limit_vectors(prob.dyn, cfg, sw.k)["vmax"]
    after = [np.abs(velocity_after_release(prob, s, 1.0 / cfg.sample_rate)) / vmax for s in (held, sw)]
    if np.any((after[0] > 1.0) & (after[0] > after[1])):
        return None
    moved = max(float(np.max(np.abs(a - b))) for a, b in zip(swing_start_state(prob, held), swing_start_state(prob, sw)))
    return held if moved <= JUNCTION_HELD_TOL else None


def brakeable_release(dyn, cfg, prob, p, done, quiet):
    """The braking after the release of plan `done` (a `realise` tuple; planner/braking.py). Where none is
    found, the swing is solved again for each `[braking] release_horizons` T in turn: the same release state
    (so the same distance), with stage 2's velocity limits holding T after the release at the release
    acceleration (stage2.after_release_horizon), which leaves the joints at their velocity limits no longer
    speeding up there; that swing is realised and verified as any other (`realise`), and its braking planned.
    Why: a release at the velocity limits with joints still speeding up leaves no braking within the limits
    (psi 30 deg, the default spring plan and the second chain were 0.2-2 % over), and the release state
    fixes the pitch, not the acceleration there. The first T whose plan reaches the release state and has a
    braking is kept. Returns (done, cfg, braking, no_braking, reshaped): the plan kept, the config it was
    planned with (`release_horizon` set), its BrakingSegment or None with the first PlanError, and the
    horizons tried for plan.json (None if none was). With `[braking] required` no braking is a PlanError."""
    from .braking import plan_braking

    st1, sw, traj = done[0], done[1], done[3]
    # with horizons to try, this release first from its first guess only (the default plan's braking converges
    # from it): a release that has no braking ran every guess to its iteration cap (15 s at psi 30 deg); the
    # other guesses are tried last, after every re-planned release failed
    first_only = slice(1) if cfg.braking_release_horizons else slice(None)
    try:
        return done, cfg, plan_braking(dyn, cfg, prob, sw, traj, quiet, guesses=first_only), None, None
    except PlanError as e:
        first = e
    tried = []
    for horizon in cfg.braking_release_horizons:
        cfg_h = replace(cfg, release_horizon=horizon)
        entry = {"horizon_s": horizon, "braking": False}
        tried.append(entry)
        try:
            resolved = resolve_swing(prob, cfg_h, st1, p, sw, done[6]["swing"], quiet)
            if not reached(resolved):
                raise PlanError(f"its swing ends at Y_e/Y_target {resolved.Y_e / resolved.Y_target:.4f}, short "
                                "of the release state")
            realised = realise(dyn, cfg_h, prob, p, st1, resolved, quiet)
            if not reached(realised[1]):
                raise PlanError("its verified swing ends short of the release state")
            braking = plan_braking(dyn, cfg_h, prob, realised[1], realised[3], quiet)
        except PlanError as e:
            entry["reason"] = e.reason
            continue
        entry.update(braking=True, distance=realised[3].distance)
        return realised, cfg_h, braking, None, {"tried": tried, "distance_before": traj.distance}
    reshaped = {"tried": tried, "distance_before": traj.distance} if tried else None
    if tried:
        try:    # the guesses of this release not tried yet, before it is planned without a braking
            return done, cfg, plan_braking(dyn, cfg, prob, sw, traj, quiet, guesses=slice(1, None)), None, reshaped
        except PlanError:
            pass
        first = PlanError(f"{first.reason}; nor after the swing to the same release was re-planned with the joints "
                          f"at their velocity limits no longer speeding up there ([braking] release_horizons "
                          f"{list(cfg.braking_release_horizons)} s)", binding=first.binding)
    if cfg.braking_required:
        raise first
    return done, cfg, None, first, reshaped
