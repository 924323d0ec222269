"""The two-phase solve of a swing from rest (stage2._solve_lexicographic), with stand-in solvers: which
phase-2 attempts are made, and what is kept when they fail."""
import numpy as np

from planner.stage2 import _solve_lexicographic

OK, CAP = "Solve_Succeeded", "Maximum_Iterations_Exceeded"


class StandInProblem:
    """The parts of SwingProblem that _solve_lexicographic uses; Y_e = x[0] * Y_target."""

    lbg = ubg = np.zeros(0)

    def pack_params(self, values):
        return dict(values)

    def release_Y(self, x, pvec):
        return float(np.asarray(x).ravel()[0])

    def with_objective(self, sol, pvec):
        return {**sol, "f": -float(np.asarray(sol["x"]).ravel()[0])}


class StandInSolver:
    def __init__(self, status, x, log, tag):
        self.status, self.x, self.log, self.tag = status, np.array(x, float), log, tag

    def __call__(self, **kw):
        self.log.append(self.tag)
        return {"x": self.x, "f": -self.x[0], "lam_x": np.zeros(1), "lam_g": np.zeros(0)}

    def stats(self):
        return {"return_status": self.status, "iter_count": 7}


# each stand-in's point, told apart by which one _solve_lexicographic returns (Y_e / Y_target = x[0])
X_PHASE1, X_WARM, X_COLD = 1.0, 1.0 + 1e-7, 1.0 + 2e-7


def _run(sec_time, warm_status, cold_status, x_warm=X_WARM):
    log = []
    phase1 = StandInSolver(OK, [X_PHASE1], log, "phase 1")
    phase2 = {True: StandInSolver(warm_status, [x_warm], log, "warm"),
              False: StandInSolver(cold_status, [X_COLD], log, "cold")}
    pv = {"w_sec": 1e-3, "sec_time": float(sec_time)}
    sol, stats = _solve_lexicographic(StandInProblem(), phase1, lambda warm: phase2[warm], np.zeros(1), pv, pv,
                                      None, None, 1.0)
    return log, stats, float(np.asarray(sol["x"]).ravel()[0])


def test_effort_phase_2_is_tried_warm_only_and_phase_1_kept_when_it_fails():
    log, stats, x = _run(sec_time=0, warm_status=CAP, cold_status=OK)
    assert log == ["phase 1", "warm"], "with the effort term the attempt from phase 1's point alone is not made"
    assert stats["secondary"].startswith("not converged") and "phase-1 optimum" in stats["secondary"]
    assert x == X_PHASE1


def test_time_phase_2_falls_back_to_the_point_alone():
    log, stats, x = _run(sec_time=1, warm_status=CAP, cold_status=OK)
    assert log == ["phase 1", "warm", "cold"]
    assert stats["secondary"] == "optimised" and x == X_COLD


def test_phase_2_that_converges_warm_is_kept():
    log, stats, x = _run(sec_time=0, warm_status=OK, cold_status=OK)
    assert log == ["phase 1", "warm"] and stats["secondary"] == "optimised" and x == X_WARM
    assert stats["iter_count"] == 14      # both phases' iterations


def test_phase_2_that_converges_but_loses_pitch_keeps_phase_1():
    """Converged, but with Y_e more than 1e-6 below phase 1's: phase 1's swing is kept (the pitch is the
    primary objective)."""
    log, stats, x = _run(sec_time=0, warm_status=OK, cold_status=OK, x_warm=X_PHASE1 - 1e-3)
    assert log == ["phase 1", "warm"] and x == X_PHASE1
    assert stats["secondary"].startswith(f"converged to a shorter pitch ({OK}, Y_e/Y_target 0.999, phase 1 1)"), \
        stats["secondary"]


def test_limit_watch_stops_an_iterate_far_outside_the_limits_only():
    """stage2._LimitWatch, IPOPT's iteration callback of a warm phase 2: 1 (stop) once a row of g is more than
    `over` outside [lbg, ubg], on either side or on a one-sided row; a NaN row (acos beyond +-1) alone is not."""
    from planner.stage2 import _LimitWatch

    lbg, ubg = np.array([-1.0, 0.0, 1.0]), np.array([1.0, np.inf, np.inf])
    watch = _LimitWatch("watch_test", 2, lbg, ubg, over=0.25)

    def stop(g):
        return float(watch(x=np.zeros(2), g=np.array(g, float))["stop"])

    assert stop([0.5, 3.0, 1.0]) == 0.0
    assert stop([1.2, 0.0, 1.0]) == 0.0          # within `over` of the bound
    assert stop([1.3, 0.0, 1.0]) == 1.0
    assert stop([0.0, -0.3, 1.0]) == 1.0
    assert stop([0.0, 0.0, 0.7]) == 1.0
    assert stop([np.nan, 0.0, 1.0]) == 0.0
