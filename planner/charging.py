"""The segment before the swing: from the held pose (at rest, static equilibrium) onto the VHC.

Why (planner-notes, section II.B): a VHC swing cannot start from a static equilibrium (the
reduced dynamics (8a) has an equilibrium there, the swing would take infinite time), and the
torque-rate limit forbids a torque step. The robot holds its pose before the throw, so the
plan begins with a time-domain segment from that held pose to the start of the swing:
- `onset`: the swing starts at rest at a turning point that is not an equilibrium
  (Y_0 = 0, thetadd_0 > 0); the segment brings the arm there (a short wind-up);
- `charging` (eq. (14)): the swing needs thetad_0 > 0 because no swing from rest reaches the
  release velocity; the segment accelerates the arm to that thetad_0.

Formulation (flatness of the elastic joint, eq. (5)): the link angles are Bezier polynomials of
degree D in sigma = t / T; the motor angle follows exactly from the passive row B^T r = 0
(delta_c = `ChainDynamics.motor_from_links`), so the segment satisfies the plant's dynamics
without integration; torques from the inverse dynamics (8c)-(8f). Start: link coefficients
c_0 = ... = c_4 (at rest, zero acceleration and zero motor acceleration, so the held pose is a
static equilibrium with continuous torques). End: positions, velocities and accelerations of
links and motor equal the swing's at theta_0 (torques continuous at the junction); the motor angle
there follows from the links' by flatness and is checked, not constrained. Limits on
positions, velocities (links and motor), torques, torque rates and the heights of the tool point
and the moving joints (>= z_min) at `grid` + 1 checkpoints (Chebyshev-Lobatto in sigma; `[charging] grid`
before a swing from rest, `charging_grid` before a charging swing, `segment_grid`); duration
T in [duration_min, duration_max]; objective: torque effort + ONSET_TIME_WEIGHT x T.

The NLP is built once per (chain, D, grid) with the junction state and limits as parameters; its exact
Hessian of the Lagrangian is built for one checkpoint and summed over them (`OnsetProblem.hess_lag`).
Inputs: `ChainDynamics`, `PlannerConfig`, `SwingProblem`, `SwingSolution`.
Output: `OnsetSegment` with the coefficients, duration, held pose, and `sample(t)`.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import casadi as ca
import numpy as np

from .bezier import bernstein
from .errors import PlanError
from .nlp import solve_nlp
from .stage2 import LOCAL_INFEASIBILITY, ConstraintRows, expanded_nlp, ipopt_options, violated_blocks


@dataclass
class OnsetSegment:
    kind: str                 # 'onset' | 'charging'
    duration: float
    coeffs: np.ndarray        # (n_links, D+1) in link order
    held_pose: np.ndarray     # full coordinate vector at t = 0
    thetad_end: float         # thetad at the junction (sqrt(Y_0))
    stats: dict
    fun: ca.Function          # sigma, coeffs, T, p -> q, qd, qdd, tau, taudot, heights (full coordinates)
    params: np.ndarray
    w: np.ndarray = None      # NLP solution (warm start of a re-solve)

    def sample(self, t: np.ndarray):
        """q, qd, qdd, tau, taudot at times t in [0, duration] (arrays, columns = samples)."""
        sig = np.clip(np.asarray(t, dtype=float) / self.duration, 0, 1)
        f = self.fun.map(len(sig))
        out = f(sig[None, :], self.coeffs, self.duration, self.params)
        return [np.array(o) for o in out[:5]]


def _segment_function(dyn, D: int) -> ca.Function:
    n = len(dyn.link_idx)
    sig = ca.SX.sym("sigma")
    C = ca.SX.sym("c", n, D + 1)
    T = ca.SX.sym("T")
    p = ca.SX.sym("p", dyn.plant.p.numel())
    bern = bernstein(D, sig)
    ql = ca.mtimes(C, bern)
    d1 = ca.jacobian(ql, sig) / T
    d2 = ca.jacobian(d1, sig) / T
    q = ca.SX.zeros(dyn.npos); v = ca.SX.zeros(dyn.npos); a = ca.SX.zeros(dyn.npos)
    for j, i in enumerate(dyn.link_idx):
        q[i], v[i], a[i] = ql[j], d1[j], d2[j]
    delta = dyn.motor_from_links(q, v, a, p)
    dd1 = ca.jacobian(delta, sig) / T
    dd2 = ca.jacobian(dd1, sig) / T
    q[dyn.i_m], v[dyn.i_m], a[dyn.i_m] = delta, dd1, dd2
    tau = dyn.inverse_dynamics(q, v, a, p)
    taud = ca.jacobian(tau, sig) / T
    return ca.Function("onset", [sig, C, T, p], [q, v, a, tau, taud, dyn.heights(q, p)])


HESSIAN_THREADS = 2       # threads of the segment Hessian map (_hessian_of_lagrangian): fixed, for a deterministic sum
ONSET_TIME_WEIGHT = 0.1   # objective: torque effort + this x T (s); favours a short, decisive wind-up


class OnsetProblem:
    """The onset/charging NLP for one chain, degree D and K checkpoints, built once (parameters).

    Parameters: the swing's start state (link q, v, a; motor q, v, a), plant parameters, limits
    (full-coordinate position/velocity bounds, torque and torque-rate bounds, lowest height).
    Decision variables: c_0 (held pose, n), the interior coefficients c_5..c_{D-3} (n x (D-7)), T.
    Limits are checked at K+1 Chebyshev-Lobatto checkpoints sigma_k = (1 - cos(pi k / K)) / 2, dense at both
    ends, where the segment leaves its held pose and where it meets the swing (torque rates peak there).
    """

    def __init__(self, dyn, D: int, K: int):
        self.dyn, self.D, self.K = dyn, D, K
        self.fun = _segment_function(dyn, D)
        n, npos, nu = len(dyn.link_idx), dyn.npos, dyn.nu
        P = {k: ca.MX.sym(k, m) for k, m in (
            ("qe", n), ("ve", n), ("ae", n), ("m0", 3), ("p", dyn.plant.p.numel()), ("qmin", npos), ("qmax", npos),
            ("vmax", npos), ("taumax", nu), ("ratemax", nu), ("zmin", 1))}
        self.P = P
        self.param_layout = [(k, v.numel()) for k, v in P.items()]
        c0 = ca.MX.sym("c0", n)
        mid = ca.MX.sym("mid", n, D - 7)
        T = ca.MX.sym("T")
        self.w = ca.vertcat(c0, ca.vec(mid), T)
        pvec = ca.vertcat(*P.values())
        C = self._coefficients(self.w, P)
        # dense at both ends: uniform checkpoints let the torque rate near the junction exceed its limit by 10 %
        # between them (tau x 0.8, k = 1.5 charging); the default plan's onset solves faster with these too
        sig = (1 - np.cos(np.pi * np.arange(K + 1) / K)) / 2
        point = self._point_constraints()
        G = point.map(K + 1)(ca.DM(sig).T, self.w, pvec)      # one column per checkpoint
        rows = ConstraintRows()
        for i, (label, lo, hi) in enumerate(self.POINT_BLOCKS):
            rows.add(G[i], lo, hi, label)
        # junction: motor velocity and acceleration equal to the swing's. The motor angle is not a
        # constraint: with the links' q, v, a pinned to the swing's, flatness gives the swing's motor angle
        # identically (the swing satisfies the passive row at theta_0, eq. (8a)); as an equality it has a
        # zero gradient, which broke LICQ and left IPOPT "locally infeasible" at 1e-5 (checked after the solve)
        junction = G[len(self.POINT_BLOCKS)][:, -1]
        for i, label in enumerate(("junction motor velocity", "junction motor acceleration")):
            rows.add(junction[i], 0.0, 0.0, label)
        effort = ca.sum2(G[len(self.POINT_BLOCKS) + 1]) / ((K + 1) * nu)
        self.coeffs = ca.Function("C", [self.w, pvec], [C])
        self.nlp = {"x": self.w, "p": pvec, "f": effort + ONSET_TIME_WEIGHT * T, "g": ca.vertcat(*rows.g)}
        self.lbg, self.ubg, self.gnames = rows.bounds() + (rows.names,)
        self.hess_lag = self._hessian_of_lagrangian(point, sig, pvec)
        self._point, self._sig, self._pvec = point, sig, pvec
        self._solvers = {}
        self._sx = None         # expanded_nlp(self.nlp) with the Jacobian by checkpoint, built with the first solver

    # constraint blocks evaluated at every checkpoint, in the order of g (scaled by their limits)
    POINT_BLOCKS = (("position", -1, 1), ("velocity", -1, 1), ("torque", -1, 1), ("torque rate", -1, 1),
                    ("height z_min", 0, np.inf))
    JUNCTION_SCALE = (0.2, 2.0)   # rad/s, rad/s^2: motor junction residuals of a plan's size

    def _coefficients(self, w, P):
        """Bezier coefficients C (n x D+1) from the decision vector w = (c_0, interior, T) and parameters P:
        c_0..c_4 = c_0 (held pose at rest), c_{D-2}, c_{D-1}, c_D from the junction's q, v, a."""
        n, D = len(self.dyn.link_idx), self.D
        c0, mid, T = w[:n], ca.reshape(w[n: n + n * (D - 7)], n, D - 7), w[-1]
        cD = P["qe"]
        cD1 = cD - P["ve"] * T / D
        cD2 = P["ae"] * T**2 / (D * (D - 1)) - cD + 2 * cD1
        return ca.horzcat(*([c0] * 5), mid, cD2, cD1, cD)

    def _split(self, pvec):
        out, i = {}, 0
        for k, m in self.param_layout:
            out[k] = pvec[i: i + m]
            i += m
        return out

    def _point_constraints(self):
        """SX function (sigma, w, p) -> the scaled constraint blocks at one checkpoint, the motor junction
        residuals (velocity, acceleration; used at sigma = 1) and the checkpoint's torque effort."""
        dyn = self.dyn
        sg = ca.SX.sym("sigma")
        w = ca.SX.sym("w", self.w.numel())
        pv = ca.SX.sym("p", sum(m for _, m in self.param_layout))
        P = self._split(pv)
        C = self._coefficients(w, P)
        q, v, a, tau, taud, hts = self.fun(sg, C, w[-1], P["p"])
        blocks = [(q - (P["qmin"] + P["qmax"]) / 2) / ((P["qmax"] - P["qmin"]) / 2), v / P["vmax"], tau / P["taumax"],
                  taud / P["ratemax"], hts - P["zmin"]]
        junction = ca.vertcat((v[dyn.i_m] - P["m0"][1]) / self.JUNCTION_SCALE[0],
                              (a[dyn.i_m] - P["m0"][2]) / self.JUNCTION_SCALE[1])
        return ca.Function("onset_point", [sg, w, pv], blocks + [junction, ca.sumsqr(tau / P["taumax"])])

    def _hessian_of_lagrangian(self, point, sig, pvec):
        """Hessian of the Lagrangian (IPOPT's `hess_lag`), built for one checkpoint in SX and summed over the
        checkpoints by a reducing map. CasADi's own, from the expanded NLP, cost 5-8 s to build (41 copies of
        the flatness + inverse-dynamics graph differentiated twice); unexpanded it cost 230 ms per evaluation."""
        K = self.K
        nb = len(self.POINT_BLOCKS)
        sg, w, pv = point.sx_in()
        outs = point(sg, w, pv)
        lam = [ca.SX.sym(f"lam{i}", outs[i].numel()) for i in range(nb + 1)]
        lam_f = ca.SX.sym("lam_f")
        lag = lam_f * outs[nb + 1] / ((K + 1) * self.dyn.nu)
        lag += sum(ca.dot(lam[i], outs[i]) for i in range(nb + 1))
        H = ca.triu(ca.hessian(lag, w)[0])
        hp = ca.Function("onset_hess_point", [sg, w, pv, lam_f] + lam, [H])
        # two threads (these machines have 2 cores): the Hessian is most of a segment solve (1.25 -> 0.91 s of the
        # default onset's 36 iterations); fixed at 2, not the core count, so that the sum order and the plan are the same
        hmap = hp.map("onset_hess", "thread", K + 1, [1, 2, 3], [0], {"max_num_threads": HESSIAN_THREADS})
        x, p = self.w, pvec
        lf = ca.MX.sym("lam_f")
        lg = ca.MX.sym("lam_g", self.nlp["g"].numel())
        mats, i = [], 0     # the multipliers of g by checkpoint: one column each (blocks are point-major)
        for j in range(nb):
            m = point.size1_out(j) * (K + 1)
            mats.append(ca.reshape(lg[i: i + m], point.size1_out(j), K + 1))
            i += m
        mats.append(ca.horzcat(ca.MX.zeros(2, K), lg[i: i + 2]))   # the junction rows act at sigma = 1 only
        return ca.Function("nlp_hess_l", [x, p, lf, lg], [hmap(ca.DM(sig).T, x, p, lf, *mats)],
                           ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"])

    def _jacobian_of_constraints(self, g):
        """IPOPT's `jac_g` by checkpoint: the SX Jacobian of one checkpoint's blocks, mapped over the checkpoints
        and stacked in g's order (block, then checkpoint, then row; the junction rows at sigma = 1). CasADi's own,
        from the expanded NLP, differentiated 41 copies of the flatness + inverse-dynamics graph: most of the
        1.5 s that the default onset solver took to build (now 0.6 s); `g` is the expanded constraint vector."""
        point, nb, nw = self._point, len(self.POINT_BLOCKS), self.w.numel()
        sg, w, pv = ca.SX.sym("sigma"), ca.SX.sym("w", nw), ca.SX.sym("p", self._pvec.numel())
        outs = point(sg, w, pv)
        jp = ca.Function("onset_jac_point", [sg, w, pv], [ca.jacobian(outs[i], w) for i in range(nb + 1)])
        J = jp.map(self.K + 1)(ca.DM(self._sig).T, self.w, self._pvec)      # block i: rows x (w per checkpoint)
        rows = [ca.vertcat(*ca.horzsplit(J[i], nw)) for i in range(nb)] + [J[nb][:, -nw:]]
        return ca.Function("nlp_jac_g", [self.w, self._pvec], [g, ca.vertcat(*rows)], ["x", "p"], ["g", "jac_g_x"])

    def solver(self, quiet: bool, max_iter: int):
        key = (quiet, max_iter)
        if key not in self._solvers:
            if self._sx is None:
                # f and g expanded (SX: fast evaluations), Jacobian and Hessian by checkpoint
                nlp, derivatives = expanded_nlp(
                    self.nlp, "onset", jac_g=lambda fg: self._jacobian_of_constraints(fg(self.w, self._pvec)[1]))
                self._sx = (nlp, {**derivatives, "hess_lag": self.hess_lag})
            nlp, derivatives = self._sx
            # exact Hessian: the quasi-Newton one ended in slow multi-second wind-ups (poor local optima)
            opts = ipopt_options(quiet, max_iter, expand=False)
            opts.update(derivatives)
            self._solvers[key] = ca.nlpsol("onset", "ipopt", nlp, opts)
        return self._solvers[key]

    def pack(self, values: dict) -> np.ndarray:
        return np.concatenate([np.atleast_1d(np.asarray(values[k], float)).ravel() for k, _ in self.param_layout])


def swing_start_state(prob, sw):
    """Full-coordinate q, qd, qdd of the swing at theta_0 (eq. (7a)-(7c)): the junction state.

    qd = Phi' thetad_0, qdd = Phi'' Y_0 + Phi' thetadd_0 with thetadd_0 = -(beta Y_0 + gamma) / alpha (8a).
    """
    return prob.motion(sw, 0.0, max(sw.Y0, 0.0))


HELD_POSE_STARTS = 8     # IPOPT starts of check_held_pose (the best points of its grid)


def check_held_pose(dyn, cfg, p) -> dict:
    """The plan starts from a held pose (at rest, static equilibrium): raise PlanError if no link configuration
    within the position limits holds the arm against gravity within the torque limits.

    A necessary condition only (heights and the swing are not looked at), checked before stage 1: without it,
    such limits fail only after the k iteration, with every candidate's segment NLP at its iteration cap and a
    message about segments. min over q of max_i |tau_i(q, 0, 0)| / tau_max_i, the
    motor angle from flatness (spring torque = link c's gravity load, whatever Ks): a grid over the link
    ranges, then IPOPT from its best points until one holds the arm. Returns {'ratio': the lowest found (it stops
    at the first <= 1, so not the minimum then), 'q': the links there}.
    """
    n = len(dyn.link_idx)
    ql = ca.SX.sym("ql", n)
    q = ca.SX.zeros(dyn.npos)
    for j, i in enumerate(dyn.link_idx):
        q[i] = ql[j]
    zero = ca.DM.zeros(dyn.npos)
    q[dyn.i_m] = dyn.motor_from_links(q, zero, zero, p)
    taumax = np.array(cfg.limits.tau_max, float)
    ratio = dyn.inverse_dynamics(q, zero, zero, p) / ca.DM(taumax)
    f = ca.Function("holding_ratio", [ql], [ratio])
    lo, hi = np.array(cfg.limits.q_min, float), np.array(cfg.limits.q_max, float)
    m = max(3, int(round(4000 ** (1.0 / n))))
    grid = np.array(np.meshgrid(*[np.linspace(a, b, m) for a, b in zip(lo, hi)], indexing="ij")).reshape(n, -1)
    worst = np.max(np.abs(np.array(f.map(grid.shape[1])(grid))), axis=0)
    best, qb = float(worst.min()), grid[:, int(np.argmin(worst))]
    if best <= 1:
        return {"ratio": best, "q": qb}
    t = ca.SX.sym("t")
    solver = ca.nlpsol("holding", "ipopt", {"x": ca.vertcat(ql, t), "f": t, "g": ca.vertcat(ratio - t, ratio + t)},
                       ipopt_options(True, 100))
    for i in np.argsort(worst, kind="stable")[:HELD_POSE_STARTS]:   # non-convex: IPOPT from the best grid points
        if best <= 1:
            break
        sol = solve_nlp(solver, x0=np.r_[grid[:, i], worst[i]], lbx=np.r_[lo, 0.0], ubx=np.r_[hi, np.inf],
                     lbg=np.r_[np.full(dyn.nu, -np.inf), np.zeros(dyn.nu)], ubg=np.r_[np.zeros(dyn.nu), np.full(dyn.nu, np.inf)])
        x = np.array(sol["x"]).ravel()[:n]
        r = float(np.max(np.abs(np.array(f(x)).ravel())))
        if solver.stats()["success"] and r < best:
            best, qb = r, x
    if best > 1 + 1e-6:
        r = np.abs(np.array(f(qb)).ravel())
        names = dyn.plant.input_names
        raise PlanError(
            f"{cfg.source} [limits] tau_max: no held pose within the limits. The plan starts at rest, and holding the "
            f"arm still against gravity needs at least {best:.3g} x tau_max somewhere at every link configuration "
            f"within q_min/q_max (best found at {np.degrees(qb).round(1).tolist()} deg)",
            binding=[f"torque {names[i]} at rest {r[i] * taumax[i]:.3g} N m > tau_max {taumax[i]:g} N m"
                     for i in range(dyn.nu) if r[i] > 1 + 1e-6])
    return {"ratio": best, "q": qb}


def segment_degree(cfg, sw) -> int:
    """Bezier degree in time of the segment before swing `sw`: `[charging] degree` before a swing from rest
    (a short onset to a turning point), `charging_degree` before a swing that may start moving (y0_max > 0,
    eq. (14)). Such a segment does the charging itself, over a few tenths of a second: tau x 0.8, k = 1.5 gave
    1.8629 m at degree 11, 1.8349 m at 15, 1.9750-1.9831 m at 17-27 (d_opt 1.9889 m)."""
    return cfg.charging_degree if sw.y0_max > 0 else cfg.onset_degree


def segment_grid(cfg, sw) -> int:
    """Checkpoints of the segment before swing `sw`, chosen as its degree (segment_degree): `[charging] grid`
    before a swing from rest, `charging_grid` before a charging swing. The default onset (0.15 s, degree 11)
    plans the same 1.9840 m with 20 as with 40 (onset + verify 1.6 instead of 2.3 s, its 1 kHz check
    catches what falls between them); a charging segment of degree 23 over 0.34 s needs 40 (at 20: 1.776
    instead of 1.863 m in the charging test at degree 11)."""
    return cfg.charging_grid if sw.y0_max > 0 else cfg.onset_grid


def screened(solve, cfg, sw, *args, **kw):
    """Solve a charging segment's NLP (`solve`: solve_onset or solve_chained, first solve, no margins) on
    `[charging] screen_grid` checkpoints before its own grid, and raise at once if that fails. Fewer
    checkpoints are fewer constraints, so the coarse NLP is a relaxation of the fine one: a segment that is
    not found there is not expected on the fine grid either (both fail by IPOPT's iteration cap). Why: at psi
    45 the one charging candidate's segment, alone and with the swing, cost 45 s of a 71 s plan on the fine
    grid (its wind-up runs into z_min) and 24 s on the coarse one; where the segment exists (the charging
    test) the coarse solve adds about 2 s and the plan is the same. At most `[charging] screen_max_iter` (50)
    IPOPT iterations per guess there: the screens that found a segment took 21-38, the failing ones at psi 45
    ran to the cap of 100 (6 guesses, alone and with the swing: 27.7 -> 23.6 s, the same plan)."""
    g = cfg.charging_screen_grid
    if g and sw.y0_max > 0:
        try:
            solve(*args, cfg=replace(cfg, charging_grid=g, charging_screen_grid=0,
                                     segment_max_iter=min(cfg.segment_max_iter, cfg.charging_screen_max_iter)), sw=sw, **kw)
        except PlanError as e:
            raise PlanError(f"{e.reason} (on the {g}-checkpoint screen, a relaxation of the {cfg.charging_grid}-"
                            "checkpoint segment: [charging] screen_grid)", binding=e.binding) from None
    return solve(*args, cfg=cfg, sw=sw, **kw)


_CACHE = {}


def onset_problem(dyn, D: int, K: int) -> OnsetProblem:
    key = (dyn.plant.name, dyn.stiffness_parameter, D, K)
    if key not in _CACHE:
        _CACHE[key] = OnsetProblem(dyn, D, K)
    return _CACHE[key]


def solve_onset(dyn, cfg, prob, sw, quiet: bool = True, margins: dict | None = None,
                warm: "OnsetSegment | None" = None, max_guesses: int | None = None) -> OnsetSegment:
    """Plan the onset/charging segment ending at the swing's start state (see module doc).

    `margins` tighten the limits (verify loop, realise.py); `warm` is a previous segment used as the
    first initial guess; `max_guesses`: try only the first ones (the warm refinement of an onset first
    solved on a coarse grid: the warm segment alone, realise.realise).
    """
    op = onset_problem(dyn, segment_degree(cfg, sw), segment_grid(cfg, sw))
    p = sw.params
    q0, v0, a0 = swing_start_state(prob, sw)
    Y0 = max(sw.Y0, 0.0)
    kind = "charging" if Y0 > 1e-9 * sw.Y_target else "onset"
    qe, ve = q0[dyn.link_idx], v0[dyn.link_idx]
    pvec = segment_parameters(dyn, op, cfg, getattr(sw, "k", cfg.k), q0, v0, a0, p, margins, kind)
    solver = op.solver(quiet, cfg.segment_max_iter)
    lbw, ubw = segment_bounds(cfg, op)
    # guesses by y0_max, as the degree (segment_degree): a warm segment has the same y0_max, so the same degree
    guesses = ([warm.w] if warm is not None else []) + segment_guesses(
        cfg, op.D, qe, ve, sw.y0_max > 0.0, near=warm.duration if warm is not None else None)
    sol, st, statuses, ok = first_converged(op, solver, guesses[:max_guesses], pvec, lbw, ubw)
    if not ok:
        viol = violated_blocks(op, np.array(sol["g"]).ravel())
        raise PlanError(
            f"the {kind} segment from the held pose to the swing start (theta_0 = {sw.theta0:.3f} m, "
            f"thetad_0 = {np.sqrt(Y0):.3f} m/s) has no solution within the limits (IPOPT: {sorted(set(statuses))})",
            binding=viol or ["duration bounds [charging] duration_min/duration_max"],
        )
    return segment_from_solution(op, np.array(sol["x"]).ravel(), pvec, p, kind, Y0, st, float(sol["f"]), q0)


def first_converged(op, solver, guesses, pvec, lbw, ubw):
    """IPOPT on segment NLP `op` from each guess in turn until one converges: the first success in the fixed
    guess order (deterministic; later guesses cost more). Returns (solution, stats, statuses, converged); if
    none converged, the last try's solution and stats (its constraint values name the binding limits)."""
    statuses = []
    for w0 in guesses:
        sol = solve_nlp(solver, x0=w0, p=pvec, lbx=lbw, ubx=ubw, lbg=op.lbg, ubg=op.ubg)
        st = solver.stats()
        statuses.append(st["return_status"])
        if st["return_status"] in ("Solve_Succeeded", "Solved_To_Acceptable_Level"):
            return sol, st, statuses, True
    return sol, st, statuses, False


def _segment_limits(dyn, cfg, k, margins, kind):
    """The segment NLP's limits (stage2.limit_vectors with the verify margins). Before a swing from rest
    (`kind` "onset") the torque rates ask for (1 - [charging] onset_rate_margin) x their limits: between its
    checkpoints the 1 kHz re-check found them 0.3-2.4 % over (stiff spring, second chain), a verify round each;
    a charging segment's excesses (up to 28 %) are beyond such a margin, and with it the charging test plan
    ended shorter (1.9791 instead of 1.9820 m)."""
    from .stage2 import limit_vectors

    lv = limit_vectors(dyn, cfg, k, margins)
    if kind == "onset":
        lv["ratemax"] = lv["ratemax"] * (1.0 - cfg.onset_rate_margin)
    return lv


def segment_parameters(dyn, op, cfg, k, q0, v0, a0, p, margins, kind):
    """The segment NLP's parameters: the junction state, the plant parameters and its limits (_segment_limits)."""
    lv = _segment_limits(dyn, cfg, k, margins, kind)
    L = dyn.link_idx
    return op.pack(dict(qe=q0[L], ve=v0[L], ae=a0[L], m0=[q0[dyn.i_m], v0[dyn.i_m], a0[dyn.i_m]], p=p, qmin=lv["qmin"],
                        qmax=lv["qmax"], vmax=lv["vmax"], taumax=lv["taumax"], ratemax=lv["ratemax"], zmin=lv["zmin"]))


def segment_bounds(cfg, op, t_range=None):
    """Variable bounds: coefficients free, T within `t_range` (default [charging] duration_min/max)."""
    n, D = len(op.dyn.link_idx), op.D
    t_min, t_max = t_range or (cfg.onset_duration_min, cfg.onset_duration_max)
    lbw = np.r_[np.full(n + n * (D - 7), -np.inf), t_min]
    ubw = np.r_[np.full(n + n * (D - 7), np.inf), t_max]
    return lbw, ubw


# guessed segment durations (s), in the order tried. Before a swing from rest the segment only leaves the held
# pose for a start at rest: the default onset (0.15 s, at duration_min) took 16 IPOPT iterations from 0.5 s and 36
# from 1 s, to the same optimum. A charging segment builds up thetad_0: from 1 s first the charging test plan was
# 1.9831 m, from 0.5 s first 1.9826 m
ONSET_GUESS_T = (0.5, 0.25, 1.0)
CHARGING_GUESS_T = (1.0, 0.5, 0.25)


def segment_guesses(cfg, D, qe, ve, charging: bool, near: float | None = None, t_range=None):
    """Deterministic guesses of a degree-D segment (ONSET_GUESS_T or, for a charging segment, CHARGING_GUESS_T):
    start a little behind the swing's start, interior on the straight line. `near`: the duration of the segment
    that a verify re-solve starts from; its guesses are then tried nearest to it first (a stable sort). Why: the
    charging test's re-solve from its 0.44 s segment failed from the warm point (55 iterations, infeasible),
    then ran the 1 s guess to its cap (100 iterations, 7 s) before the 0.5 s one converged in 34 (to 0.33 s).
    `t_range`: the duration bounds the guesses are clipped to (default [charging] duration_min/max)."""
    durations = CHARGING_GUESS_T if charging else ONSET_GUESS_T
    t_min, t_max = t_range or (cfg.onset_duration_min, cfg.onset_duration_max)
    if near is not None:
        durations = sorted(durations, key=lambda T: abs(T - near))
    out = []
    # durations clipped to the same bound give the same guess, and IPOPT the same result from it: tried once
    for Tg in dict.fromkeys(float(np.clip(T, t_min, t_max)) for T in durations):
        back = qe - ve * Tg / 2
        out.append(np.r_[back, np.linspace(back, qe, D - 7 + 2)[1:-1].T.ravel(order="F"), Tg])
    return out


def segment_from_solution(op, wv, pvec, p, kind, Y0, st, f, q_junction) -> OnsetSegment:
    Cf = np.array(op.coeffs(wv, pvec))
    Tv = float(wv[-1])
    qh = np.array(op.fun(0.0, Cf, Tv, p)[0]).ravel()
    q_end = np.array(op.fun(1.0, Cf, Tv, p)[0]).ravel()
    gap = float(np.max(np.abs(q_end - q_junction)))
    if gap > 1e-6:   # the motor angle follows from flatness (not a constraint): make sure it did
        raise PlanError(f"the {kind} segment ends {gap:.3g} rad away from the swing's configuration at their junction "
                        "(the passive row (8a) does not hold there)", binding=["junction angle"])
    return OnsetSegment(kind=kind, duration=Tv, coeffs=Cf, held_pose=qh, thetad_end=float(np.sqrt(Y0)),
                        stats={"return_status": st["return_status"], "iterations": int(st["iter_count"]), "objective": f,
                               "grid": op.K},      # limit checkpoints: grid + 1 (Chebyshev-Lobatto)
                        fun=op.fun, params=p, w=wv)


# ---------------------------------------------------------------------------------------------
# Segment and swing as one NLP: when the segment to a given swing start has no solution (the
# start state that eq. (14) asks for cannot be reached from a held pose within the limits), the
# swing's start (theta_0, thetad_0, coefficients, Ks) is chosen together with the segment, so the
# junction is feasible by construction. Objective: that of (13) + JOINT_ONSET_WEIGHT x the segment's.
JOINT_ONSET_WEIGHT = 1e-2


class ChainedProblem:
    """Onset/charging segment + swing (13) in one NLP, built once per (chain, N, K, D, grid).

    Decision variables: the swing's (stage2.SwingProblem) then the segment's (OnsetProblem).
    Parameters: the swing's, then the segment's limits (qmin, qmax, vmax, taumax, ratemax, zmin);
    the segment's junction state and plant parameters are the swing's start-state expressions
    (SwingProblem.start_state, eq. (7a)-(7c) at theta_0) with the decision Ks.
    """

    def __init__(self, prob, op: OnsetProblem):
        self.prob, self.op, dyn = prob, op, prob.dyn
        w_sw, p_sw = prob.nlp["x"], prob.nlp["p"]
        front = ("qe", "ve", "ae", "m0", "p")      # the junction state and plant parameters, from the swing
        self.limit_keys = [k for k, _ in op.param_layout if k not in front]   # the rest, in the segment's order
        p_lim = ca.MX.sym("onset_limits", sum(n for k, n in op.param_layout if k not in front))
        q0, v0, a0, pk = prob.start_state(w_sw, p_sw)
        L = list(dyn.link_idx)
        p_on = ca.vertcat(q0[L], v0[L], a0[L], q0[dyn.i_m], v0[dyn.i_m], a0[dyn.i_m], pk, p_lim)
        onset_fg = ca.Function("onset_fg", [op.nlp["x"], op.nlp["p"]], [op.nlp["f"], op.nlp["g"]])
        w_on = ca.MX.sym("w_onset", op.nlp["x"].numel())
        f_on, g_on = onset_fg(w_on, p_on)
        self.n_sw, self.ng_sw = w_sw.numel(), prob.nlp["g"].numel()
        self.nlp = {"x": ca.vertcat(w_sw, w_on), "p": ca.vertcat(p_sw, p_lim),
                    "f": prob.nlp["f"] + JOINT_ONSET_WEIGHT * f_on, "g": ca.vertcat(prob.nlp["g"], g_on)}
        self.lbg = np.r_[prob.lbg, op.lbg]
        self.ubg = np.r_[prob.ubg, op.ubg]
        self._solvers = {}

    def solver(self, quiet: bool, max_iter: int):
        key = (quiet, max_iter)
        if key not in self._solvers:
            # quasi-Newton Hessian, as the swing's: the charging test plan is the same (1.8629 m) in 72 s instead
            # of 118 s (an exact Hessian of segment + swing cost 15 s to build), the stiff case 0.4416 m vs 0.4406 m
            opts = ipopt_options(quiet, max_iter, quasi_newton="sherman-morrison")   # as a charging swing's
            self._solvers[key] = ca.nlpsol("chained", "ipopt", self.nlp, opts)
        return self._solvers[key]


def chained_problem(dyn, prob, D: int, K: int) -> ChainedProblem:
    key = ("chained", dyn.plant.name, dyn.stiffness_parameter, prob.N, prob.K, D, K)
    if key not in _CACHE:
        _CACHE[key] = ChainedProblem(prob, onset_problem(dyn, D, K))
    return _CACHE[key]


def solve_chained(dyn, cfg, prob, st1, sw, quiet: bool = True, margins: dict | None = None,
                  warm_onset: "OnsetSegment | None" = None):
    """Re-plan swing `sw` (its release state, y0_max and alpha sign) together with its segment from a
    held pose. Returns (SwingSolution, OnsetSegment); raises PlanError naming the violated limits.
    `margins`: {'swing': ..., 'onset': ...} from the verify loop; the swing part starts from `sw`.
    """
    from .stage2 import swing_setup, swing_solution

    cp = chained_problem(dyn, prob, segment_degree(cfg, sw), segment_grid(cfg, sw))
    op = cp.op
    margins = margins or {}
    p = sw.params.copy()
    S = swing_setup(prob, cfg, st1, p, sw.y0_max, margins.get("swing"))
    S["pv"]["alpha_sign"] = sw.alpha_sign
    S["pv"]["p"] = p
    pvec_sw = prob.pack_params(S["pv"])
    seg_kind = "charging" if sw.y0_max > 0.0 else "onset"
    lv = _segment_limits(dyn, cfg, sw.k, margins.get("onset"), seg_kind)
    p_lim = np.concatenate([np.atleast_1d(lv[k]) for k in cp.limit_keys])
    lbo, ubo = segment_bounds(cfg, op)
    lbw, ubw = np.r_[S["lbw"], lbo], np.r_[S["ubw"], ubo]
    q0, v0, _ = swing_start_state(prob, sw)
    L = dyn.link_idx
    guesses = ([warm_onset.w] if warm_onset is not None else []) + segment_guesses(
        cfg, op.D, q0[L], v0[L], sw.y0_max > 0.0, near=warm_onset.duration if warm_onset is not None else None)
    solver = cp.solver(quiet, cfg.segment_max_iter)
    w_sw0 = np.array(sw.w, dtype=float).copy()
    w_sw0[S["off"] + 1] = min(w_sw0[S["off"] + 1], sw.y0_max)
    statuses, sol, best = [], None, None
    for w_on0 in guesses:
        sol = solve_nlp(solver, x0=np.r_[w_sw0, w_on0], p=np.r_[pvec_sw, p_lim], lbx=lbw, ubx=ubw, lbg=cp.lbg, ubg=cp.ubg)
        st = solver.stats()
        statuses.append(st["return_status"])
        if st["return_status"] in ("Solve_Succeeded", "Solved_To_Acceptable_Level"):
            if best is None or float(sol["f"]) < float(best[0]["f"]) - 1e-9:
                best = (sol, st)
            # the best of all guesses, the previous segment's (a re-solve) among them: the local optima differ a
            # lot (tau x 0.8, k = 1.5: Y_e/Y_target 0.49 from the 1 s guess, 0.93 from the 0.5 s and 0.25 s ones,
            # and a re-solve under tightened limits warm-started from the 0.93 plan fell to 0.46)
    if best is None:
        gv = np.array(sol["g"]).ravel()
        viol = violated_blocks(prob, gv[: cp.ng_sw]) + violated_blocks(op, gv[cp.ng_sw:]) or [LOCAL_INFEASIBILITY]
        raise PlanError(
            f"the segment from a held pose and the swing, planned together, have no solution within the limits "
            f"(IPOPT: {sorted(set(statuses))}; k = {sw.k:g})", binding=viol)
    sol, st = best
    x = np.array(sol["x"]).ravel()
    f = float(sol["f"])
    swing = swing_solution(prob, cfg, sol, pvec_sw, st, f, sw.alpha_sign, sw.y0_max, S["thd_e"], S["theta_e"],
                           S["sigma"], st1.psi, p, wv=x[: cp.n_sw], g_slice=slice(0, cp.ng_sw))
    swing.k, swing.chained = sw.k, True
    q0, v0, a0 = swing_start_state(prob, swing)
    pvec_on = segment_parameters(dyn, op, cfg, sw.k, q0, v0, a0, swing.params, margins.get("onset"), seg_kind)
    Y0 = max(swing.Y0, 0.0)
    kind = "charging" if Y0 > 1e-9 * swing.Y_target else "onset"
    return swing, segment_from_solution(op, x[cp.n_sw:], pvec_on, swing.params, kind, Y0, st, f, q0)
