"""The k iteration of section II.B: which gain k, which release state and which swing become the plan.

Inputs: the chain (`ChainDynamics`), the `PlannerConfig`, the swing NLP (`SwingProblem`) and the plant's
parameter vector, from api.plan. Output: `KSearch.run()`, the kept plan as realise.realise returns it, or None
with `KSearch.failure()` the error; `attempts`, every candidate tried, for plan.json's k_iteration.

Procedure (section II.B): for k = k, k*k_factor, ..., k_min (the last step clamped to k_min):
  1. stage 1 (eq. (4)) with gain k -> release state, d_opt;
  2. stage 2 (13) from rest (a turning point, Y_0 = 0);
  3. if its release speed falls short and charging is enabled: stage 2 again with a charging
     segment in front (Y_0 > 0, eq. (14)), at once if the next k has a shorter d_opt (`spring`
     mode), else only after no k gave a swing from rest that reaches (`lwr` mode: d_opt does not
     depend on k, so a swing from rest at a smaller k loses nothing and needs no charging);
  4. each candidate that reaches the release state is realised: the time-domain onset/charging
     segment from the held pose (charging.py), the chained 1 kHz trajectory (trajectory.py) and
     the verify-and-tighten loop (realise.py); if that fails (e.g. the charging segment to the required
     thetad_0 is infeasible), the next candidate is tried (charging after a rest swing whose
     onset fails), then the next k. The first realised candidate ends the iteration.
If no k reaches the release state, the longest realisable candidate is kept and the plan reports
what stops it and by how much. `KSearch` runs this search, one method per step (`_iterate_k`, then
`_search_screened_in_full`, `_deferred_charging`, `_longest_short`). In `spring` mode, the best rigid plan
with the same motor limits (stage 1 with the compliant link capped at the motor's velocity, k = 1) is the
comparison, and `KSearch.refine_k` bisects k between the kept plan's and the next larger one tried.
In `lwr` mode step 2 is first a coarse screening swing ([vhc] screen_grid); in the first plan of a process
those screens (or, without screens, the first k's swing) are solved ahead in a forked child while the later
NLPs are built ([vhc] screen_ahead, ahead.py), and taken only where their inputs are bit for bit the k loop's
own.
"""
from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from .ahead import Ahead
from .ahead import available as ahead_available
from .errors import PlanError
from .realise import (REACHED_TOL, distance_fraction, first_onset_max_iter, onset_first_grid_on, realise,
                      reached)


class KSearch:
    """The k iteration of section II.B with its fallbacks: the search that api.plan runs between its setup and
    its outputs (the module docstring gives the procedure).

    Inputs: the chain, config, swing NLP and plant parameters of api.plan, and its timings dict (the build while
    the first swings run ahead is recorded there). `run()` returns the kept plan, a tuple (st1, sw, onset,
    traj, check, rounds, margins) of `realise`, or None, and then `failure()` is the error to raise.
    State, read by api.plan afterwards: `attempts` (every candidate tried: plan.json `k_iteration`), `rigid`
    (spring mode: the rigid plan compared with), `ahead_swings`, and the times `t_s1` (stage 1), `t_s2`
    (stage 2) and `t_real` (onset segments and the 1 kHz verify loop)."""

    def __init__(self, dyn, cfg, prob, p, quiet: bool, timings: dict):
        from .stage1 import solve_stage1

        self.dyn, self.cfg, self.prob, self.p, self.quiet, self.timings = dyn, cfg, prob, p, quiet, timings
        self.attempts = []
        self.t_s1 = self.t_s2 = self.t_real = 0.0
        self.seeds = []          # solutions of earlier k: warm starts of the next swing NLP
        self.partial = []        # (distance, order, st1, sw): swings short of the release state, realised last
        self.errors_all = []
        self.short = []          # realised plans that end short of the release state (their segment, planned
                                 # together with the swing, cost release speed): kept if no k reaches it
        self.failed_charging = 0     # charging candidates whose realisation failed ([charging] failed_max caps them)
        self.deferred = []       # (st1, k, seeds): charging that waits for the swings from rest at the smaller k
        self.screened = []       # (st1, k, seeds, swing): screening solves that fell short, their other guesses left
        self._stage1_memo = {}       # k -> Stage1Result
        self._stage1_by_cap = {}     # compliant velocity cap -> the Stage1Result solved for it
        self.rigid = None
        if cfg.mode == "spring":
            # the best rigid plan with the same motor limits (comparison, and a start of every spring stage 1)
            self.rigid = solve_stage1(dyn, cfg, p, 1.0, qd_cap_c=cfg.limits.motor_qd_max, quiet=quiet)
        self.ahead_swings = _SwingsAhead(None)

    # --- the steps -------------------------------------------------------------------------------------
    def run(self):
        """The kept plan (see the class doc) or None: the k iteration, then its fallbacks in turn."""
        self._solve_first_swings_ahead()
        done = self._iterate_k()
        if done is None:
            done = self._search_screened_in_full()
        if done is None:
            done = self._deferred_charging()
        if done is None:
            done = self._longest_short()
        return done

    def failure(self) -> PlanError:
        """The error when no candidate could be realised: each failed candidate named, or the last error."""
        failed = [a for a in self.attempts if a.get("realised") is False]
        if failed:
            # every candidate failed in its own way: name each, not only the last one tried; a single one is named
            # too, so that the message says which swing the error is about
            lead = ("no swing candidate could be realised as a plan: " if len(failed) > 1 else
                    "the one swing candidate to realise could not be realised as a plan: ")
            return PlanError(lead + "; ".join(
                f"{a['candidate']} swing at k = {a['k']:.4g} (Y_e/Y_target {a['Y_e/Y_target']:.3g}): {a['reason']}"
                for a in failed), binding=[b for a in failed for b in a["binding"]])
        return self.errors_all[-1]

    def _solve_first_swings_ahead(self) -> None:
        """The k iteration's first swings from rest (its coarse screens, or the first k's swing where there are
        none) solved ahead in a child process while this one builds the NLPs needed after them ([vhc]
        screen_ahead): only where those are not built yet (the first plan of a process)."""
        dyn, cfg, prob, p, quiet = self.dyn, self.cfg, self.prob, self.p, self.quiet
        if not (cfg.screen_ahead and prob.needs_build() and ahead_available()):
            return
        try:
            ahead = Ahead(lambda: _swings_ahead(dyn, cfg, prob, p, self.stage1_at, quiet))
        except OSError:     # no process to be had (fork refused): the swings are solved here, as without
            return
        ta = time.perf_counter()
        try:
            _build_after_screens(dyn, cfg, prob, quiet)
            self.ahead_swings = _SwingsAhead(ahead.result(), ahead.error)
        finally:
            ahead.close()
        # the builds and the wait for the child; the swings' IPOPT statistics come with them
        self.timings["build_while_screening"] = time.perf_counter() - ta

    def _iterate_k(self):
        """k = k, k * k_factor, ..., k_min: at each k the swing from rest (a coarse screen first where the next
        k loses no distance), then, if it falls short, the swing after a charging segment (now, or deferred in
        lwr mode); the first candidate that reaches the release state and can be realised ends the search."""
        from .stage2 import solve_swing

        dyn, cfg, prob, p, quiet = self.dyn, self.cfg, self.prob, self.p, self.quiet
        k = cfg.k
        while True:
            st1 = self.stage1_at(k)
            k_next = _next_k(cfg, k)
            # the next k loses no distance (lwr mode: d_opt does not depend on k): a shorter swing at this k only
            # matters if no k reaches the release state, so the swing from rest is a screening solve
            no_loss_next = _no_loss_next(cfg, self.stage1_at, k)
            tb = time.perf_counter()
            # a stage-2 failure at this k means "k not reachable": record it and try the next k.
            # Candidates in order: the swing from rest, then (if it falls short, or if its onset segment
            # is infeasible) the swing after a charging segment (eq. (14)).
            errors = []
            cands = []
            seeds_rest = [s for s in self.seeds if s.y0_max == 0.0]
            # the screening solve on [vhc] screen_grid intervals (fewer path rows: about a relaxation of the
            # swing's NLP): a k whose coarse swing falls short is taken as not reachable, one that reaches is
            # solved on the grid from the coarse optimum
            coarse = _screens_at(cfg, self.stage1_at, k)
            try:
                if coarse:
                    sw = (self.ahead_swings.take(st1, seeds_rest, "screen")
                          or _screen(dyn, cfg, st1, p, seeds_rest, quiet))
                else:
                    sw = self.ahead_swings.take(st1, seeds_rest, "rest") or solve_swing(
                        prob, cfg, st1, p, y0_max=0.0, quiet=quiet, seeds=seeds_rest, first_converged=no_loss_next)
                sw.k = k
                if coarse and reached(sw):
                    sw = solve_swing(prob, cfg, st1, p, y0_max=0.0, quiet=quiet, seeds=[sw] + seeds_rest,
                                     first_converged=True)
                    sw.k = k
                cands.append((sw, "rest"))
                if (sw.stats["screened"] or sw.grid != cfg.grid) and not reached(sw):
                    self.screened.append((st1, k, seeds_rest, sw))
            except PlanError as e:
                errors.append(e)
            seeds_c = [c[0] for c in cands] + [s for s in self.seeds if s.y0_max > 0.0]
            rest_reached = bool(cands) and reached(cands[0][0])
            if not rest_reached and cfg.charging_enabled:
                if no_loss_next:
                    # the next k loses no distance (lwr mode: d_opt does not depend on k): a swing from rest
                    # there is tried first, charging at this k only if no k reaches the release state
                    self.deferred.append((st1, k, seeds_c))
                else:
                    sw_c = self._charging_candidate(st1, k, seeds_c, errors)
                    if sw_c is not None:
                        cands.append((sw_c, "charging"))
            self.t_s2 += time.perf_counter() - tb
            if not cands:
                self.attempts.append({"k": k, "d_opt": st1.d_opt, "Y_e/Y_target": None, "start": None,
                                      "reached": False, "binding": list(dict.fromkeys(b for e in errors for b in e.binding)),
                                      "error": str(errors[-1])})
                self.errors_all.append(errors[-1])
            # reached first; among reached ones the swing from rest (charging only when needed); then longer first
            cands.sort(key=lambda c: (not reached(c[0]), c[1] != "rest" and reached(c[0]), -distance_fraction(c[0])))
            for sw, kind in cands:
                self.attempts.append({"k": k, "d_opt": st1.d_opt, "Y_e/Y_target": sw.Y_e / sw.Y_target,
                                      "start": kind, "reached": reached(sw), "grid": sw.grid, "binding": sw.binding})
            if cands:
                self.seeds = [cands[0][0]]
            done = None
            for sw, kind in cands:
                if not reached(sw):
                    self.partial.append((distance_fraction(sw) * st1.d_opt, len(self.partial), st1, sw))
                    continue
                done = _keep(self._realise(st1, sw, kind), self.short)
                if done is not None:
                    break
            if done is None and rest_reached and cfg.charging_enabled:
                # the swing from rest reaches the release state but its onset is infeasible: charging instead
                tc = time.perf_counter()
                sw_c = self._charging_candidate(st1, k, seeds_c, errors)
                self.t_s2 += time.perf_counter() - tc
                if sw_c is not None:
                    done = self._take_charging(st1, sw_c)
            if done is not None or k_next is None:
                return done
            k = k_next

    def _search_screened_in_full(self):
        """No k's screening solve reached the release state: each screened k solved in full on the path grid
        (the guesses its screen left, and the first one again if the screen ran on [vhc] screen_grid), largest
        k first (a swing from rest before any charging, as in the k iteration); in the default plan only
        k = 1.5 and 1.275 are screened, and their other guesses (3.4 s) did not reach either."""
        from .stage2 import solve_swing

        for st1_s, k_s, seeds_s, sw_s in self.screened:
            tc = time.perf_counter()
            sw = solve_swing(self.prob, self.cfg, st1_s, self.p, y0_max=0.0, quiet=self.quiet, seeds=seeds_s)
            self.t_s2 += time.perf_counter() - tc
            sw.k = k_s
            self.attempts.append({"k": k_s, "d_opt": st1_s.d_opt, "Y_e/Y_target": sw.Y_e / sw.Y_target,
                                  "start": "rest (every guess)", "reached": reached(sw), "grid": sw.grid,
                                  "binding": sw.binding})
            if reached(sw):
                done = _keep(self._realise(st1_s, sw, "rest"), self.short)
                if done is not None:
                    return done
            else:   # the full search replaces the screening swing as a partial candidate
                self.partial[:] = [(distance_fraction(sw) * st1_s.d_opt, i, s1, sw) if c is sw_s else (d, i, s1, c)
                                   for d, i, s1, c in self.partial]
        return None

    def _deferred_charging(self):
        """No swing from rest reaches the release state at any k: the deferred charging candidates, largest k
        first; the last deferred charging swing seeds the next (as the k iteration seeds each k)."""
        prev_c = []
        for st1_d, k_d, seeds_d in self.deferred:
            tc = time.perf_counter()
            sw_c = self._charging_candidate(st1_d, k_d, seeds_d + prev_c, self.errors_all)
            self.t_s2 += time.perf_counter() - tc
            if sw_c is None:
                continue
            prev_c = [sw_c]
            done = self._take_charging(st1_d, sw_c)
            if done is not None:
                return done
        return None

    def _longest_short(self):
        """No candidate reaches the release state: the longest one that can be realised, reported as short
        (a realised plan whose joint segment + swing re-plan fell short competes with the partial swings;
        realising one can cost most of its distance, so the next is tried while its estimate is longer)."""
        realised_est = []   # estimates of the partial swings realised here
        for d_est, _, st1_p, sw_p in sorted(self.partial, key=lambda c: (-c[0], c[1])):
            if self.short and d_est <= max(r[3].distance for r in self.short):
                break      # an upper estimate (its swing alone) that cannot beat a realised plan
            if any(d_est >= (1 - REACHED_TOL) * e for e in realised_est):
                # as long as one realised before it, within what counts as reaching: realising it too cost
                # 3 s at psi 45 (the swings from rest at k = 1.084 and 1, 98.14 % of Y_target each,
                # realised to 1.48056 and 1.48067 m)
                continue
            if sw_p.y0_max > 0 and self._charging_capped(sw_p.k, st1_p.d_opt):
                continue
            r = self._realise(st1_p, sw_p, "charging" if sw_p.y0_max > 0 else "rest")
            if r is not None:
                self.short.append(r)
                realised_est.append(d_est)
        return max(self.short, key=lambda r: r[3].distance) if self.short else None

    def refine_k(self, done):
        """[release] k_refine steps of a geometric bisection in k between the kept plan's k and the nearest larger k
        tried, which gave no plan, in `spring` mode, where d_opt grows with k: the k iteration's steps of k_factor
        can pass over a reachable k (the default spring plan: 2.0180 m at k 1.084, none at 1.275, and 2.0363 m at
        k 1.15). Each step is the search at that k alone, warm-started from this one's swings; its plan is kept
        if it is longer. Returns the kept plan."""
        import math

        from .outputs import nearest_k_without_plan

        cfg = self.cfg
        k_lo = done[0].k
        nearest = nearest_k_without_plan(self.attempts, k_lo)
        if cfg.mode != "spring" or cfg.k_refine == 0 or nearest is None:
            return done
        k_hi = nearest["k"]
        for _ in range(cfg.k_refine):
            k_mid = math.sqrt(k_lo * k_hi)
            sub = KSearch(self.dyn, replace(cfg, k=k_mid, k_min=k_mid), self.prob, self.p, self.quiet, self.timings)
            sub.seeds = list(self.seeds)
            found = sub.run()
            self.attempts += [{**a, "k_refine": True} for a in sub.attempts]
            self.t_s1, self.t_s2, self.t_real = self.t_s1 + sub.t_s1, self.t_s2 + sub.t_s2, self.t_real + sub.t_real
            if found is not None and found[3].distance > done[3].distance:
                done, k_lo = found, k_mid
            else:
                k_hi = k_mid
        return done

    # --- shared by the steps ---------------------------------------------------------------------------
    def stage1_at(self, kk):
        """Stage 1 at gain kk (memoised: the charging decision looks one k ahead). k enters problem (4) only
        through the compliant link's velocity cap, so an NLP of the same cap is solved once: in `lwr` mode the
        LWR limit caps every k >= 1 alike (the default plan's three k), and only k itself and the motor
        velocity qd_c / k of the result differ."""
        from .stage1 import compliant_velocity_cap, solve_stage1

        if kk not in self._stage1_memo:
            ta = time.perf_counter()
            cap = compliant_velocity_cap(self.cfg, self.dyn, kk)
            same = self._stage1_by_cap.get(cap)
            if same is not None:
                ic = self.dyn.link_names.index(self.dyn.compliant_link)
                self._stage1_memo[kk] = replace(same, k=kk, motor_qd_e=float(same.qd_e[ic] / kk))
            else:
                extra = [(self.rigid.q_e, self.rigid.qd_e)] if self.rigid is not None else None
                self._stage1_memo[kk] = self._stage1_by_cap[cap] = solve_stage1(
                    self.dyn, self.cfg, self.p, kk, quiet=self.quiet, extra_starts=extra)
            self.t_s1 += time.perf_counter() - ta
        return self._stage1_memo[kk]

    def _realise(self, st1, sw, label):
        """Onset/charging segment + 1 kHz verify-and-tighten for one swing candidate, or None (recorded)."""
        tr = time.perf_counter()
        try:
            return realise(self.dyn, self.cfg, self.prob, self.p, st1, sw, self.quiet)
        except PlanError as e:
            if label == "charging":
                self.failed_charging += 1
            self.errors_all.append(e)
            self.attempts.append({"k": sw.k, "candidate": label, "realised": False, "Y_e/Y_target": sw.Y_e / sw.Y_target,
                                  "error": str(e), "reason": e.reason, "binding": list(e.binding)})
            return None
        finally:
            self.t_real += time.perf_counter() - tr

    def _charging_capped(self, k, d_opt) -> bool:
        """True (and recorded) once [charging] failed_max charging candidates could not be realised: each such
        failure costs 45-60 s (the segment's guesses alone and planned with the swing), and at a release angle
        of 45 deg all four candidates of the k iteration failed."""
        if self.failed_charging < self.cfg.charging_failed_max:
            return False
        self.attempts.append({"k": k, "d_opt": d_opt, "Y_e/Y_target": None, "start": "charging", "reached": False,
                              "skipped": f"{self.failed_charging} charging candidate(s) could not be realised "
                                         f"([charging] failed_max = {self.cfg.charging_failed_max})"})
        return True

    def _charging_candidate(self, st1, k, seeds_c, errors):
        """Stage 2 after a charging segment (eq. (14)), or None if it fails, needs no charging or is capped."""
        from .stage2 import solve_swing

        cfg = self.cfg
        if self._charging_capped(k, st1.d_opt):
            return None
        y0_max = cfg.charging_speed_max**2 / (st1.release["speed"] * (1 - cfg.velocity_margin)) ** 2
        try:
            sw_c = solve_swing(self.prob, cfg, st1, self.p, y0_max=y0_max, quiet=self.quiet, seeds=seeds_c)
        except PlanError as e:
            errors.append(e)
            self.attempts.append({"k": k, "d_opt": st1.d_opt, "Y_e/Y_target": None, "start": "charging",
                                  "reached": False, "binding": list(e.binding), "error": str(e)})
            return None
        sw_c.k = k
        if sw_c.Y0 <= 1e-9 * sw_c.Y_target:
            # the optimum needs no charging: the same as the swing from rest. Recorded, so that plan.json (and a
            # failed plan's reader) can tell a charging swing that came back to rest from one never tried
            self.attempts.append({"k": k, "d_opt": st1.d_opt, "Y_e/Y_target": sw_c.Y_e / sw_c.Y_target,
                                  "start": "charging", "reached": False, "grid": sw_c.grid,
                                  "dropped": "its optimum needs no charging (Y_0 = 0): the swing from rest"})
            return None
        return sw_c

    def _take_charging(self, st1, sw_c):
        """Record a charging swing solved outside a k's candidate list; realise it if it reaches the release
        state (the kept plan, or None), else keep it as a partial candidate."""
        self.attempts.append({"k": sw_c.k, "d_opt": st1.d_opt, "Y_e/Y_target": sw_c.Y_e / sw_c.Y_target,
                              "start": "charging", "reached": reached(sw_c), "binding": sw_c.binding})
        if reached(sw_c):
            return _keep(self._realise(st1, sw_c, "charging"), self.short)
        self.partial.append((distance_fraction(sw_c) * st1.d_opt, len(self.partial), st1, sw_c))
        return None


def _no_loss_next(cfg, stage1_at, k) -> bool:
    """The k iteration's next k loses no distance (lwr mode: d_opt does not depend on k)."""
    k_next = _next_k(cfg, k)
    return k_next is not None and stage1_at(k_next).d_opt >= stage1_at(k).d_opt * (1 - REACHED_TOL)


def _screens_at(cfg, stage1_at, k) -> bool:
    """The swing from rest at k is a coarse screening solve ([vhc] screen_grid; KSearch._iterate_k)."""
    return _no_loss_next(cfg, stage1_at, k) and 0 < cfg.screen_grid < cfg.grid


def _screen(dyn, cfg, st1, p, seeds, quiet):
    """The coarse screening swing from rest at st1.k: phase 1 only, on [vhc] screen_grid intervals, stopped at
    the first converged guess. Raises PlanError as solve_swing does."""
    from .stage2 import solve_swing, swing_problem

    sw = solve_swing(swing_problem(dyn, cfg.degree, cfg.screen_grid), cfg, st1, p, y0_max=0.0, quiet=quiet,
                     seeds=seeds, first_converged=True, pitch_only=True)
    sw.k = st1.k
    return sw


def _stage1_key(st1) -> tuple:
    return (st1.k, st1.psi, st1.motor_qd_e, tuple(np.asarray(st1.q_e).ravel()), tuple(np.asarray(st1.qd_e).ravel()))


def _swings_ahead(dyn, cfg, prob, p, stage1_at, quiet) -> list:
    """The first swings from rest of the k loop (KSearch._iterate_k), as it solves them (run ahead in a child
    process): the screens from `[release] k` on, each seeded by the one before, up to the first that reaches the
    release state or the first k that is not screened; or, if the first k is not screened, its swing on the path
    grid.
    [(stage-1 key, the seeds' w, "screen" or "rest", SwingSolution or (reason, binding) of its PlanError)]."""
    from .stage2 import solve_swing

    out, seeds, k = [], [], cfg.k
    if not _screens_at(cfg, stage1_at, k):
        st1 = stage1_at(k)
        try:
            sw = solve_swing(prob, cfg, st1, p, y0_max=0.0, quiet=quiet, first_converged=_no_loss_next(cfg, stage1_at, k))
            sw.k = k
        except PlanError as e:
            return [(_stage1_key(st1), [], "rest", (e.reason, list(e.binding)))]
        return [(_stage1_key(st1), [], "rest", sw)]
    while k is not None and _screens_at(cfg, stage1_at, k):
        st1 = stage1_at(k)
        key = (_stage1_key(st1), [np.asarray(s.w).copy() for s in seeds], "screen")
        try:
            sw = _screen(dyn, cfg, st1, p, seeds, quiet)
        except PlanError as e:
            out.append((*key, (e.reason, list(e.binding))))
        else:
            out.append((*key, sw))
            seeds = [sw]
            if reached(sw):
                break
        k = _next_k(cfg, k)
    return out


class _SwingsAhead:
    """The swings a child process solved (_swings_ahead), taken by the k loop where its own stage-1 result,
    seeds and kind of solve are the child's, bit for bit (so the swing is the one it would solve itself); else
    None."""

    def __init__(self, chain: list | None, error: str | None = None):
        self._chain = list(chain or [])
        self._solved, self._taken, self._error = len(self._chain), 0, error

    def report(self) -> dict:
        return {"solved": self._solved, "taken": self._taken, **({"error": self._error} if self._error else {})}

    def take(self, st1, seeds, kind: str):
        key = _stage1_key(st1)
        for i, (k1, seed_ws, kind1, outcome) in enumerate(self._chain):
            if k1 == key and kind1 == kind and len(seed_ws) == len(seeds) and all(
                    np.array_equal(a, np.asarray(s.w)) for a, s in zip(seed_ws, seeds)):
                del self._chain[i]
                self._taken += 1
                if isinstance(outcome, tuple):
                    raise PlanError(outcome[0], binding=outcome[1])
                return outcome
        return None


def _build_after_screens(dyn, cfg, prob, quiet) -> None:
    """Build the NLP solvers that a plan whose swing from rest reaches the release state needs (its swing on
    the path grid, its onset on the first onset grid), while a child process solves its first swings."""
    from .charging import onset_problem
    from .stage2 import build_rest_solvers

    build_rest_solvers(prob, cfg, quiet)
    if onset_first_grid_on(cfg):
        onset_problem(dyn, cfg.onset_degree, cfg.onset_first_grid).solver(quiet, first_onset_max_iter(cfg))
    else:
        onset_problem(dyn, cfg.onset_degree, cfg.onset_grid).solver(quiet, cfg.segment_max_iter)


def _next_k(cfg, k):
    """The k iteration's next gain, or None after k_min. The last step lands on k_min itself (k = 1: the
    link moves with its motor, which a stiff spring can always follow) instead of stopping just above it."""
    if k <= cfg.k_min * (1 + 1e-12):
        return None
    return max(k * cfg.k_factor, cfg.k_min)


def _keep(realised, short):
    """`realised` if its swing still reaches the release state, else None (and it joins `short`)."""
    if realised is not None and not reached(realised[1]):
        short.append(realised)
        return None
    return realised
