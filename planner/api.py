"""`plan(config, out_dir=None, quiet=True, modelica_dir=None) -> PlanResult`: the whole planner as one call.

Inputs: a config (TOML path or dict, see config.py), an optional output folder, quiet flag
(False prints IPOPT's progress), the directory holding the Modelica package of the config's model (default: the
project's modelica/). Output: `PlanResult` (see planner/__init__.py); with
`out_dir`, plan.json, trajectory.csv, braking.csv and release.png are written atomically (outputs.py).

Procedure (section II.B): for k = k, k*k_factor, ..., k_min (the last step clamped to k_min):
  1. stage 1 (eq. (4)) with gain k -> release state, d_opt;
  2. stage 2 (13) from rest (a turning point, Y_0 = 0);
  3. if its release speed falls short and charging is enabled: stage 2 again with a charging
     segment in front (Y_0 > 0, eq. (14)), at once if the next k has a shorter d_opt (`spring`
     mode), else only after no k gave a swing from rest that reaches (`lwr` mode: d_opt does not
     depend on k, so a swing from rest at a smaller k loses nothing and needs no charging);
  4. each candidate that reaches the release state is realised: the time-domain onset/charging
     segment from the held pose (charging.py), the chained 1 kHz trajectory (trajectory.py) and
     the verify-and-tighten loop; if that fails (e.g. the charging segment to the required
     thetad_0 is infeasible), the next candidate is tried (charging after a rest swing whose
     onset fails), then the next k. The first realised candidate ends the iteration.
If no k reaches the release state, the longest realisable candidate is kept and the plan reports
what stops it and by how much. `_KSearch` runs this search, one method per step (`_iterate_k`, then
`_search_screened_in_full`, `_deferred_charging`, `_longest_short`). In `spring` mode, the best rigid plan with the same motor limits
(stage 1 with the compliant link capped at the motor's velocity, k = 1) is the comparison.
In `lwr` mode step 2 is first a coarse screening swing ([vhc] screen_grid); in the first plan of a process
those screens (or, without screens, the first k's swing) are solved ahead in a forked child while the later
NLPs are built ([vhc] screen_ahead, ahead.py), and taken only where their inputs are bit for bit the k loop's
own.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from atomicdir import NotAResultFolder, check_replaceable

from .ahead import Ahead
from .ahead import available as ahead_available
from .config import PlannerConfig, check_against_plant, load_config
from .errors import PlanError

REACHED_TOL = 1e-3   # Y_e / Y_target >= 1 - REACHED_TOL counts as reaching the release state


@dataclass
class PlanResult:
    config: PlannerConfig
    plant_name: str
    parameters: dict
    release: dict
    d_opt: float
    distance: float
    ks: float
    swing_time: float
    trajectory: object            # pandas.DataFrame
    plan: dict                    # contents of plan.json
    timings: dict = field(default_factory=dict)
    onset: object = None          # charging.OnsetSegment (the onset/charging segment from the held pose)
    swing: object = None          # stage2.SwingSolution (the VHC swing)
    braking: object = None        # braking.BrakingSegment (after the release, to rest); None: off or none found


def _check_out_dir(out_dir) -> None:
    """PlanError unless `out_dir` is new, empty or a folder of an earlier plan (it is replaced as a whole)."""
    from .outputs import PLAN_FILES
    try:
        check_replaceable(out_dir, PLAN_FILES)
    except NotAResultFolder as e:
        raise PlanError(f"--out: {e}") from None


def plan(config, out_dir: str | Path | None = None, quiet: bool = True,
         modelica_dir: str | Path | None = None) -> PlanResult:
    """Run stage 1 and stage 2 for `config`; write the outputs to `out_dir` if given (`_plan`). Ctrl-C, and
    SIGTERM as SystemExit 143, stop the plan even within an IPOPT solve, where CasADi would catch the
    interrupt and the search would go on (`atomicdir.sigterm_as_interrupt`, planner/nlp.py)."""
    from atomicdir import sigterm_as_interrupt

    with sigterm_as_interrupt():
        return _plan(config, out_dir, quiet, modelica_dir)


def _plan(config, out_dir, quiet, modelica_dir=None) -> PlanResult:
    """`plan` in turn: the config, the plant and the checks that fail before any solve; the search of section
    II.B (`_KSearch`); plan.json's contents, the outputs and the `PlanResult`."""
    from model import MODELICA_DIR, ModelicaError, ParameterRangeError, load_plant

    from .charging import check_held_pose
    from .dynamics import build_dynamics
    from .outputs import build_plan_dict, write_outputs
    from .stage2 import swing_problem
    from .trajectory import clear_fine_tables
    from .verify import margins_as_dict

    timings = {}
    t0 = time.perf_counter()
    clear_fine_tables()
    cfg = load_config(config)
    if out_dir is not None:
        _check_out_dir(out_dir)     # before the run, not after it
    # a model of the user's own package: the same --modelica-dir as the export's, so that the plan and the FMUs
    # come from the same source
    modelica_dir = Path(modelica_dir) if modelica_dir is not None else MODELICA_DIR
    if not modelica_dir.is_dir():
        raise PlanError(f"--modelica-dir {modelica_dir}: not a directory (the directory holding the Modelica package)")
    try:
        plant = load_plant(cfg.model, modelica_dir)
    except (ModelicaError, FileNotFoundError, KeyError) as e:
        raise PlanError(f"{cfg.source} [plant]: cannot load model '{cfg.model}': {e}") from None
    dyn = build_dynamics(plant, cfg.stiffness_parameter, where=str(cfg.source))
    check_against_plant(cfg, dyn)
    try:
        p = plant.parameter_vector(cfg.overrides)
    except ParameterRangeError as e:
        raise PlanError(f"{cfg.source} [plant] overrides: {e}") from None
    dyn.check_parameters(p, f"the overrides of {cfg.source} [plant]" if cfg.overrides else "its default parameters")
    check_held_pose(dyn, cfg, p)      # the plan starts at rest: fail at once if no pose can be held
    timings["setup"] = time.perf_counter() - t0

    t1 = time.perf_counter()
    prob = swing_problem(dyn, cfg.degree, cfg.grid)
    timings["build_swing_nlp"] = time.perf_counter() - t1

    search = _KSearch(dyn, cfg, prob, p, quiet, timings)
    done = search.run()
    if done is not None:
        done = search.refine_k(done)
    timings["stage1"] = search.t_s1
    timings["stage2"] = search.t_s2
    timings["onset_and_verify"] = search.t_real
    if done is None:
        raise search.failure()
    braking, no_braking, reshaped = None, None, None
    if cfg.braking_enabled:     # the arm brought to rest after the release (planner/braking.py)
        t2 = time.perf_counter()
        done, cfg, braking, no_braking, reshaped = _brakeable_release(dyn, cfg, prob, p, done, quiet)
        timings["braking"] = time.perf_counter() - t2
    st1, sw, onset, traj, chk, rounds, margins = done
    kind = "charging" if sw.Y0 > 1e-9 * sw.Y_target else "rest"
    verification = {"sample_rate": cfg.sample_rate, "rounds": rounds,
                    "margins": {seg: margins_as_dict(dyn, m) for seg, m in margins.items()},
                    "worst_ratio_to_limit": chk.worst_ratio,
                    "torque_recomputed_max_diff": chk.torque_mismatch, "passive_row_residual_max": chk.passive_residual}
    plan_dict = build_plan_dict(dyn, cfg, p, st1, sw, kind, onset, traj, search.attempts, search.rigid, timings,
                                braking, no_braking, reshaped)
    plan_dict["verification"] = verification
    timings["total"] = time.perf_counter() - t0
    plan_dict["solver"]["timings_s"] = timings
    # which screens a child process solved ahead and which of them the k loop took ([vhc] screen_ahead)
    plan_dict["solver"]["screens_ahead"] = search.ahead_swings.report()
    if out_dir is not None:
        try:    # atomic_directory checks the folder again: it may have changed while the plan ran
            write_outputs(Path(out_dir), plan_dict, traj, dyn, cfg, st1, sw, braking)
        except NotAResultFolder as e:
            raise PlanError(f"--out: {e}") from None
    params = {n: float(v) for n, v in zip(plant.parameter_names, sw.params)}
    return PlanResult(
        config=cfg, plant_name=plant.name, parameters=params, release=plan_dict["release"], d_opt=st1.d_opt,
        distance=plan_dict["distance"]["planned"], ks=sw.ks, swing_time=plan_dict["timing"]["swing_duration"],
        trajectory=traj.frame, plan=plan_dict, timings=timings, onset=onset, swing=sw, braking=braking,
    )


class _KSearch:
    """The k iteration of section II.B with its fallbacks: the search that `plan` runs between its setup and its
    outputs (the module docstring gives the procedure).

    Inputs: the chain, config, swing NLP and plant parameters of `plan`, and its timings dict (the build while
    the first swings run ahead is recorded there). `run()` returns the kept plan, a tuple (st1, sw, onset,
    traj, check, rounds, margins) of `_realise`, or None, and then `failure()` is the error to raise.
    State, read by `plan` afterwards: `attempts` (every candidate tried: plan.json `k_iteration`), `rigid`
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
                if coarse and _reached(sw):
                    sw = solve_swing(prob, cfg, st1, p, y0_max=0.0, quiet=quiet, seeds=[sw] + seeds_rest,
                                     first_converged=True)
                    sw.k = k
                cands.append((sw, "rest"))
                if (sw.stats["screened"] or sw.grid != cfg.grid) and not _reached(sw):
                    self.screened.append((st1, k, seeds_rest, sw))
            except PlanError as e:
                errors.append(e)
            seeds_c = [c[0] for c in cands] + [s for s in self.seeds if s.y0_max > 0.0]
            rest_reached = bool(cands) and _reached(cands[0][0])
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
            cands.sort(key=lambda c: (not _reached(c[0]), c[1] != "rest" and _reached(c[0]), -_distance_fraction(c[0])))
            for sw, kind in cands:
                self.attempts.append({"k": k, "d_opt": st1.d_opt, "Y_e/Y_target": sw.Y_e / sw.Y_target,
                                      "start": kind, "reached": _reached(sw), "grid": sw.grid, "binding": sw.binding})
            if cands:
                self.seeds = [cands[0][0]]
            done = None
            for sw, kind in cands:
                if not _reached(sw):
                    self.partial.append((_distance_fraction(sw) * st1.d_opt, len(self.partial), st1, sw))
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
                                  "start": "rest (every guess)", "reached": _reached(sw), "grid": sw.grid,
                                  "binding": sw.binding})
            if _reached(sw):
                done = _keep(self._realise(st1_s, sw, "rest"), self.short)
                if done is not None:
                    return done
            else:   # the full search replaces the screening swing as a partial candidate
                self.partial[:] = [(_distance_fraction(sw) * st1_s.d_opt, i, s1, sw) if c is sw_s else (d, i, s1, c)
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
            sub = _KSearch(self.dyn, replace(cfg, k=k_mid, k_min=k_mid), self.prob, self.p, self.quiet, self.timings)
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
            return _realise(self.dyn, self.cfg, self.prob, self.p, st1, sw, self.quiet)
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
                              "start": "charging", "reached": _reached(sw_c), "binding": sw_c.binding})
        if _reached(sw_c):
            return _keep(self._realise(st1, sw_c, "charging"), self.short)
        self.partial.append((_distance_fraction(sw_c) * st1.d_opt, len(self.partial), st1, sw_c))
        return None


def _no_loss_next(cfg, stage1_at, k) -> bool:
    """The k iteration's next k loses no distance (lwr mode: d_opt does not depend on k)."""
    k_next = _next_k(cfg, k)
    return k_next is not None and stage1_at(k_next).d_opt >= stage1_at(k).d_opt * (1 - REACHED_TOL)


def _screens_at(cfg, stage1_at, k) -> bool:
    """The swing from rest at k is a coarse screening solve ([vhc] screen_grid; plan's k loop)."""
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
    """The first swings from rest of plan's k loop, as it solves them (run ahead in a child process): the
    screens from `[release] k` on, each seeded by the one before, up to the first that reaches the release
    state or the first k that is not screened; or, if the first k is not screened, its swing on the path grid.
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
            if _reached(sw):
                break
        k = _next_k(cfg, k)
    return out


class _SwingsAhead:
    """The swings a child process solved (_swings_ahead), taken by plan's k loop where its own stage-1 result,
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
    if _onset_first_grid_on(cfg):
        onset_problem(dyn, cfg.onset_degree, cfg.onset_first_grid).solver(quiet, _first_onset_max_iter(cfg))
    else:
        onset_problem(dyn, cfg.onset_degree, cfg.onset_grid).solver(quiet, cfg.segment_max_iter)


def _onset_first_grid_on(cfg) -> bool:
    """An onset before a swing from rest is solved on [charging] first_grid checkpoints first (_realise)."""
    return 0 < cfg.onset_first_grid < cfg.onset_grid


def _first_onset_max_iter(cfg) -> int:
    """IPOPT iterations per guess of an onset's solve on its first grid (ONSET_FIRST_MAX_ITER; _realise)."""
    return min(cfg.segment_max_iter, ONSET_FIRST_MAX_ITER)


def clear_problem_caches() -> None:
    """Forget the NLPs built so far in this process (stage 2 swing, onset/charging, chained), so that the next
    `plan()` builds them anew: a cold-start measurement (benchmarks). They are otherwise built once per
    (chain, degree, grid) and reused, with the release state and limits as parameters."""
    from . import charging, stage2

    stage2._CACHE.clear()
    charging._CACHE.clear()


def _next_k(cfg, k):
    """The k iteration's next gain, or None after k_min. The last step lands on k_min itself (k = 1: the
    link moves with its motor, which a stiff spring can always follow) instead of stopping just above it."""
    if k <= cfg.k_min * (1 + 1e-12):
        return None
    return max(k * cfg.k_factor, cfg.k_min)


def _keep(realised, short):
    """`realised` if its swing still reaches the release state, else None (and it joins `short`)."""
    if realised is not None and not _reached(realised[1]):
        short.append(realised)
        return None
    return realised


def _reached(sw) -> bool:
    return bool(sw.Y_e >= (1 - REACHED_TOL) * sw.Y_target)


def _brakeable_release(dyn, cfg, prob, p, done, quiet):
    """The braking after the release of plan `done` (a `_realise` tuple; planner/braking.py). Where none is
    found, the swing is solved again for each `[braking] release_horizons` T in turn: the same release state
    (so the same distance), with stage 2's velocity limits holding T after the release at the release
    acceleration (stage2.after_release_horizon), which leaves the joints at their velocity limits no longer
    speeding up there; that swing is realised and verified as any other (`_realise`), and its braking planned.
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
            resolved = _resolve_swing(prob, cfg_h, st1, p, sw, done[6]["swing"], quiet)
            if not _reached(resolved):
                raise PlanError(f"its swing ends at Y_e/Y_target {resolved.Y_e / resolved.Y_target:.4f}, short "
                                "of the release state")
            realised = _realise(dyn, cfg_h, prob, p, st1, resolved, quiet)
            if not _reached(realised[1]):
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


def _realise(dyn, cfg, prob, p, st1, sw, quiet):
    """Onset/charging segment from the held pose and the 1 kHz verify-and-tighten loop for one swing.

    If no segment from a held pose reaches the swing's start, segment and swing are re-planned as one
    NLP (charging.solve_chained), and so are their re-solves (plan.json: the swing segment's
    `planned_with_segment`). The 1 kHz samples are re-evaluated on the plant; every limit exceeded
    in a segment is tightened in that segment's NLP by the excess plus a margin (verify.tighten), a limit tightened past the
    shared junction state is moved in the swing too (verify.junction_margins), and the segments are
    re-solved warm-started, at most cfg.verify_rounds times; a swing that alone exceeds a limit is first
    re-solved with its start held, keeping the segment (_resolve_holding_start). Before any segment, the swing
    alone is checked and re-solved the same way (_verify_swing_alone). Raises PlanError if a segment has no
    solution or limits remain exceeded. Returns (st1, sw, onset, traj, chk, rounds, margins).
    """
    from .trajectory import assemble
    from .verify import check_samples, zero_margins

    margins = {"swing": zero_margins(dyn), "onset": zero_margins(dyn)}
    sw, rounds = _verify_swing_alone(dyn, cfg, prob, st1, p, sw, margins, quiet)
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
            sw, onset = _tighten_and_resolve(dyn, cfg, prob, st1, p, sw, onset, margins, on_sw, on_on, rounds[-1],
                                             quiet)
        coarse = False


def _refine_coarse_onset(dyn, cfg, prob, st1, sw, onset, margins, quiet):
    """A verify round of `_realise` for an onset solved on [charging] first_grid checkpoints that exceeds a
    limit between them: the onset solved on its own grid, warm-started from the coarse one (its variables do
    not depend on the grid: the second chain's refinement takes 14 iterations so, 163 from the guesses) within
    ONSET_FIRST_MAX_ITER; if that fails, from the guesses, as a plan without first_grid starts (the psi 45
    plan's warm start ran to its cap of 100, and with the guesses nearest the coarse onset's duration two more
    did); if no onset is found, segment and swing planned together. Returns (sw, onset)."""
    from .charging import solve_chained, solve_onset

    capped = replace(cfg, segment_max_iter=_first_onset_max_iter(cfg))
    try:
        try:
            return sw, solve_onset(dyn, capped, prob, sw, quiet=quiet, margins=margins["onset"], warm=onset,
                                   max_guesses=1)
        except PlanError:
            return sw, solve_onset(dyn, cfg, prob, sw, quiet=quiet, margins=margins["onset"])
    except PlanError:
        return solve_chained(dyn, cfg, prob, st1, sw, quiet=quiet, margins=margins, warm_onset=onset)


def _tighten_and_resolve(dyn, cfg, prob, st1, p, sw, onset, margins, on_sw, on_on, record, quiet):
    """A verify round of `_realise`: each limit exceeded in a segment (`on_sw` in the swing, `on_on` in the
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
        held = _resolve_holding_start(prob, cfg, st1, p, sw, margins["swing"], quiet) if not (on_on or moved) else None
        if held is not None:
            # only the swing exceeded a limit and its re-solve kept the junction: the segment stays as it is
            record["segment_kept"] = True
            return held, onset
        sw = _resolve_swing(prob, cfg, st1, p, sw, margins["swing"], quiet)
    try:
        return sw, solve_onset(dyn, cfg, prob, sw, quiet=quiet, margins=margins["onset"], warm=onset)
    except PlanError:
        # the tightened segment cannot reach the swing's start any more: plan both together from here on
        return solve_chained(dyn, cfg, prob, st1, sw, quiet=quiet, margins=margins, warm_onset=onset)


def _first_segment(dyn, cfg, prob, st1, sw, quiet):
    """The segment from the held pose to the swing's start, before any verify round: an onset (before a swing
    from rest) on [charging] first_grid checkpoints first (`coarse`: kept if the 1 kHz check passes, else solved
    again on its grid before any limit is tightened, _realise), else on its own grid; if no segment from a held
    pose reaches the swing's start, segment and swing planned together (charging.solve_chained). Returns
    (sw, onset, coarse)."""
    from .charging import screened, solve_chained, solve_onset

    coarse = sw.y0_max == 0.0 and _onset_first_grid_on(cfg)
    if coarse:
        capped = replace(cfg, segment_max_iter=_first_onset_max_iter(cfg), onset_grid=cfg.onset_first_grid)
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


def _verify_swing_alone(dyn, cfg, prob, st1, p, sw, margins, quiet):
    """The swing alone at the sample rate (from its own start at t = 0, before a segment is planned to it),
    re-solved under tightened limits (margins["swing"], updated in place) until no sample exceeds a limit, at
    most cfg.verify_rounds times. Why: the swing's excesses between the NLP's checkpoints sit near the
    release, and a swing re-solved after its segment moves the start, so the segment is re-solved too (the
    default plan's first verify round: 20 IPOPT iterations, 0.67 s). Only a swing from rest: a charging
    swing's start (thetad_0 of eq. (14)) is what its segment must reach, and with it checked alone first the
    charging test plan ended at Y_e/Y_target 0.994 (1.9766 instead of 1.9831 m). Returns the swing and its
    rounds for plan.json (`"segment": "swing alone"`). The chained verify loop (_realise) then checks the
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
        sw = _resolve_swing(prob, cfg, st1, p, sw, margins["swing"], quiet)
    return sw, rounds


def _resolve_swing(prob, cfg, st1, p, sw, margins, quiet):
    """Swing `sw` re-solved under the tightened `margins` (its k kept): warm-started from it first; if that
    fails under the tightened limits, the generated guesses follow (stage2.solve_swing)."""
    from .stage2 import solve_swing

    resolved = solve_swing(prob, cfg, st1, p, y0_max=sw.y0_max, quiet=quiet, margins=margins, seeds=[sw])
    resolved.k = sw.k
    return resolved


def _resolve_holding_start(prob, cfg, st1, p, sw, margins, quiet):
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


ONSET_FIRST_MAX_ITER = 30   # IPOPT iterations per guess of an onset on [charging] first_grid and of its warm
                            # refinement (the default's takes 13, psi 45's 19; the stiff spring's, k fixed at 1,
                            # took 99 there, and 21 on its own grid)
JUNCTION_HELD_TOL = 1e-9   # rad, rad/s, rad/s^2: the held start state equals the old one (fixed variables)


def _distance_fraction(sw) -> float:
    return float(np.sqrt(max(sw.Y_e, 0.0) / sw.Y_target))
