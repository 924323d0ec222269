"""Stage 2: the swing along virtual holonomic constraints (eq. (7)-(13), (16), (17)).

Inputs: `ChainDynamics`, the stage-1 release state (q_e, qd_e, motor velocity, psi),
limits, Bezier degree N and grid size K (`PlannerConfig`), plant parameters p.
Output: `SwingSolution` (theta_0, Bezier coefficients, Ks, thetad_0^2, Y = thetad^2 on the
grid, binding constraints, IPOPT statistics) and `SwingProblem.point` to evaluate the VHC
anywhere (used by trajectory.py for the fine re-integration and the 1 kHz samples).

Formulation
- Path variable theta of eq. (16): projection of the ball position on the release
  direction, theta = x cos psi + z sin psi (plant outputs x, z); s = (theta - theta_0) /
  (theta_e - theta_0). The plant's z is the height above the floor, the paper's is from the
  shoulder: theta (plan.json `theta0`, `theta_e`) is eq. (16)'s + z0 sin psi (0.067 m in the
  default plan). Only the origin moves: s, the VHC and the dynamics are the same.
- VHC (7a), (12), (17): every coordinate except the compliant link angle q_c (the rigid
  links and the motor angle delta_c) is a Bezier polynomial of degree N in s; the motor's is written
  in spring-torque form, delta_c = q_c + (SPRING_TORQUE_SCALE / Ks) x Bezier, so that the passive row
  (8a) sees Ks (delta_c - q_c) = SPRING_TORQUE_SCALE x Bezier whatever Ks is. The release
  coefficient a_N is q_e (the motor's a_N, i.e. the spring torque at release, is free),
  a_{N-1} follows from the release velocity direction: phi'(theta_e) = qd_e / thetad_e.
- q_c from eq. (16): theta = a(q_o) + R(q_o) cos(q_c - phi(q_o)), so
  q_c = phi + sigma acos((theta - a) / R). Branch sigma = sign of (q_c,e - phi) at the release
  configuration (fixed for the whole swing, it cannot change without passing acos(+-1));
  the argument is kept in [-1 + guard, 1 - guard] at every grid node and midpoint.
- Reduced dynamics (8a) with (9a)-(9c): alpha = B^T M̄ Phi', beta = B^T [M̄ Phi'' + C̄(q, Phi') Phi'],
  gamma = B^T (Ḡ + K̄), B the annihilator of the input matrix. Y = thetad^2 satisfies the
  linear ODE dY/dtheta = -2 beta/alpha Y - 2 gamma/alpha (the differential form of eq. (10));
  it is integrated by RK4 on the theta grid (coefficients at nodes and midpoints), all
  inside CasADi so IPOPT gets exact derivatives. Y_e = E Y_0 + Q with Q of eq. (11).
- Torques (8c)-(8f): tau = S^+ [M̄ (Phi'' Y + Phi' thetadd) + Y C̄(q, Phi') Phi' + Ḡ + K̄] with
  thetadd = -(beta Y + gamma)/alpha; torque rates by differences over the grid with
  dt = 2 h / (sqrt(Y_i) + sqrt(Y_i+1)) (exact for piecewise-linear Y), and on the first interval
  also with thetad at its end (after a start from rest the rate there is twice the mean).
- Problem (13): max Y_e/Y_target - w_c Y_0/Y_target - w secondary over theta_0, the free Bezier
  coefficients, Ks and Y_0 (Y_0 = 0: swing from rest; Y_0 > 0 only with a charging segment,
  eq. (14)), with Y_e <= Y_target (the release velocity of stage 1 is a cap), limits on
  positions, velocities (not at the release node: they are fixed there by stage 1, and doubling
  them with the cap breaks LICQ), torques and torque rates at every node and midpoint;
  Y >= y_min Y_target after the start; a start from rest must accelerate (thetadd_0 >= a_min,
  otherwise it is an equilibrium and the swing never starts); |alpha| >= alpha_min relative to
  |B^T M̄| |Phi'| with the sign of the initial guess. The secondary objective (torque effort
  or swing time) makes the plan unique when the cap is reached (planner-notes).
- A swing from rest, from a generated guess or a swing of another k, is solved first for the pitch alone
  (secondary weight 0) and, if that reaches the release velocity, again with the secondary objective
  from there; phase 1's swing is kept where phase 2 fails (`_solve_lexicographic`: with the effort
  term from the start, IPOPT found no swing at Ks 2000). Verify-loop re-solves of the same release
  state use IPOPT's warm start (`SwingProblem.solver(..., warm_start=True)`), and may hold the start
  state (`solve_swing(keep_start=...)`, `SwingProblem.start_variables`) so that the segment before the
  swing stays valid.
- Scaling: Ks in thousands, Y by Y_target, each constraint by its limit.
- The NLP is built once per (plant, N, K) with everything else as parameters and reused.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from .bezier import basis, bernstein
from .config import SWING_GUESS_DURATIONS
from .errors import PlanError
from .nlp import solve_nlp

UNBOUNDED_AFTER_RELEASE = 1e6   # vmax_after / vmax when [release] limit_after_release is off
WARM_MU_INIT = 1e-4      # IPOPT's initial barrier parameter in a warm re-solve (ipopt_options)
LATER_GUESS_BUDGET = 0.5  # share of ipopt_max_iter for the guesses after a converged one (solve_swing)
PHASE2_WARM_BUDGET = 0.15  # share of ipopt_max_iter for phase 2 warm-started from phase 1 (_solve_lexicographic):
                           # on the 23 test and variant configs a converging one took 4-34 iterations, the six
                           # others (stiff, second chain, N 7, rate limits x 0.5, k 1, spring k 2) ran to the cap
                           # (45 since 2026-12-16, 60 before: 0.15-0.2 s per such plan)
PHASE2_ABORT_OVER = 0.25  # a warm phase 2 stops once an iterate is over a (scaled) limit row by this much
                          # (_LimitWatch): on the test configs a converging phase 2 stayed within 0.024 of its
                          # limits at every iterate, the stiff one that never converges was 1.1-1.95 over from
                          # iteration 12 to its cap of 45
Y_MIN = 1e-4            # Y / Y_target after the start (theta strictly increasing)
CHARGING_HOLD_BUDGET = 0.2  # share of ipopt_max_iter for a charging guess's first solve, Y_0 held (solve_swing);
                            # its last iterate starts the free solve whether it converged or not
TAIL_INTERVALS = 2      # RK intervals before the release with check points at their quarter points too (_build)
SQRT_EPS = 1e-9         # smoothing of sqrt(Y) at Y = 0 (relative to Y_target)
SPRING_TORQUE_SCALE = 20.0  # N m: the motor VHC is delta_c = q_c(theta) + (20 N m / Ks) * Bezier, i.e. the Bezier
                         # describes the spring torque Ks (delta_c - q_c) in units of 20 N m (0.02 rad at Ks 1000)


@dataclass
class SwingSolution:
    theta0: float
    theta_e: float
    coeffs: np.ndarray          # (n_vhc, N+1), rows in dyn.vhc_names order
    ks: float
    Y0: float
    Y_target: float
    Y: np.ndarray               # Y at the grid nodes (NLP discretisation)
    Y_e: float
    sigma: float
    psi: float
    E: float                    # dY_e/dY_0 = exp(-2 int beta/alpha), eq. (14)
    Q: float                    # eq. (11), Y_e for Y_0 = 0
    binding: list[str]
    stats: dict
    params: np.ndarray = field(repr=False, default=None)   # plant parameter vector with the optimal Ks
    w: np.ndarray = field(repr=False, default=None)        # NLP solution (warm start of a re-solve)
    lam_x: np.ndarray = field(repr=False, default=None)    # its multipliers (None if part of a larger NLP)
    lam_g: np.ndarray = field(repr=False, default=None)
    alpha_sign: float = 1.0
    y0_max: float = 0.0
    k: float = 1.0
    chained: bool = False       # planned together with its onset/charging segment (charging.solve_chained)
    grid: int = 0               # K of the SwingProblem that solved it (a screen's coarse grid, k_search._screen)


class SwingProblem:
    """The swing NLP of (13) for one chain, Bezier degree N and grid K; reusable (parameters)."""

    def __init__(self, dyn, N: int, K: int):
        self.dyn, self.N, self.K = dyn, N, K
        nv = len(dyn.vhc_idx)
        self.nv = nv
        npos = dyn.npos
        npar = dyn.plant.p.numel()
        # ---- one point of the path, symbolic in s (exact derivatives by AD) ----
        s = ca.SX.sym("s")
        coef = ca.SX.sym("coef", nv, N + 1)
        th0, the, ks, psi, sig = (ca.SX.sym(n) for n in ("th0", "the", "ks", "psi", "sigma"))
        dscale = ca.SX.sym("dscale")   # motor row: delta_c = q_c(theta) + dscale / Ks * Bezier (spring-torque form)
        p = ca.SX.sym("p", npar)
        pk = ca.vertcat(p[: dyn.ks_index], ks, p[dyn.ks_index + 1:])
        bern = bernstein(N, s)
        phi = ca.mtimes(coef, bern)
        q = ca.SX.zeros(npos)
        for j, i in enumerate(dyn.vhc_idx):
            q[i] = phi[j]
        dth = the - th0
        theta = th0 + s * dth
        a, R, ph = dyn.theta_sinusoid(q, psi, pk)
        arg = (theta - a) / R
        q[dyn.i_c] = ph + sig * ca.acos(arg)
        # the passive row (8a) sees the spring torque Ks (delta_c - q_c) = dscale * Bezier, whatever Ks is: the
        # reduced dynamics does not stiffen with Ks (an angle-deflection Bezier made gamma ~ Ks x coefficient)
        q[dyn.i_m] = q[dyn.i_c] + dscale / ks * q[dyn.i_m]
        dq = ca.jacobian(q, s)
        ddq = ca.jacobian(dq, s)
        P1 = dq / dth
        P2 = ddq / dth**2
        M = dyn.mass(q, pk)
        Bv = ca.DM(dyn.B)
        mrow = ca.mtimes(Bv.T, M)
        alpha = ca.mtimes(mrow, P1)
        cv = dyn.bias(q, P1, pk)
        gk = dyn.gravity_spring(q, pk)
        beta = ca.mtimes(mrow, P2) + ca.dot(Bv, cv)
        gamma = ca.dot(Bv, gk)
        Sp = ca.DM(dyn.S_pinv)
        tauY = ca.mtimes(Sp, ca.mtimes(M, P2) + cv)
        taua = ca.mtimes(Sp, ca.mtimes(M, P1))
        taug = ca.mtimes(Sp, gk)
        alpha_rel = alpha / (ca.norm_2(mrow) * ca.norm_2(P1) + 1e-12)
        heights = dyn.heights(q, pk)
        self.point = ca.Function(
            "vhc_point",
            [s, coef, th0, the, ks, psi, sig, dscale, p],
            [q, P1, P2, arg, alpha, beta, gamma, tauY, taua, taug, alpha_rel, heights],
            ["s", "coef", "theta0", "theta_e", "ks", "psi", "sigma", "dscale", "p"],
            ["q", "dq", "ddq", "arg", "alpha", "beta", "gamma", "tauY", "taua", "taug", "alpha_rel", "heights"],
        )
        # the coefficients of (8a) alone, for the fine re-integration of (10) (a third of `point`'s work)
        self.reduced_dynamics = ca.Function(
            "vhc_reduced_dynamics", [s, coef, th0, the, ks, psi, sig, dscale, p], [alpha, beta, gamma],
            ["s", "coef", "theta0", "theta_e", "ks", "psi", "sigma", "dscale", "p"], ["alpha", "beta", "gamma"])
        self._maps = {}         # (function name, points) -> its map: building one costs ~3 ms, a plan asks ~30 times
        self._build()

    # ------------------------------------------------------------------------
    def _build(self):
        """The NLP (13) on the path grid: parameters, decision variables, the integral (10) of the reduced
        dynamics, torques and rates (8c)-(8f) at the fine points and at the release end's check points, the
        constraint rows and the objective; plus the functions that evaluate a solution (`diag`, `EQ`, ...)."""
        dyn, K, nu = self.dyn, self.K, self.dyn.nu
        nfine = 2 * K + 1
        s_fine = np.linspace(0.0, 1.0, nfine)
        self.s_fine = s_fine
        P = self._parameters()
        pvec = ca.vertcat(*P.values())
        W = self._decision_variables()
        w = ca.vertcat(*[ca.vec(v) for v in W.values()])
        Yt = P["thd_e"] ** 2
        dth = P["theta_e"] - W["theta0"]
        ks = W["ks"] * 1000.0
        coef = self._coefficients(W, P, ks, dth)
        self.coef_expr = ca.Function("coef", [w, pvec], [coef])

        def along(s):
            """`point` at the path points s (columns), on this NLP's symbols."""
            return self.point.map(len(s))(ca.DM(s).T, coef, W["theta0"], P["theta_e"], ks, P["psi"], P["sigma"],
                                          P["dscale"], P["p"])

        q, P1, P2, arg, alpha, beta, gamma, tauY, taua, taug, arel, hts = along(s_fine)
        h = 1.0 / K
        Y, fn, Yf = _integrate_Y(dth, -2 * beta / alpha, -2 * gamma / alpha, W["y0"] * Yt, K)
        thdd, tau = _torques(alpha, beta, gamma, tauY, taua, taug, Yf, nu)
        sq = ca.sqrt(ca.fmax(Yf, 0) + SQRT_EPS * Yt)
        hf = dth / (2 * K)
        dt = 2 * hf / (sq[:-1] + sq[1:])
        T = ca.sum2(dt)
        rate = (tau[:, 1:] - tau[:, :-1]) / ca.repmat(dt, nu, 1)
        # first interval: the rate with thetad at its end (dtau/dtheta * thetad_1), not with its mean speed:
        # after a start from rest thetad grows from 0, tau ~ t^2 there and the rate at the end is twice the mean
        rate = ca.horzcat(rate, (tau[:, 1] - tau[:, 0]) / hf * sq[1])
        # ---- the release end, checked twice as densely: an explosive swing is fastest there, and between the
        # fine points the 1 kHz re-check found velocities 0.02 % and torque rates (tau2, tau3 at the release)
        # 3 % over, each excess a verify re-solve. Check points at the quarter points of the last TAIL_INTERVALS
        # RK intervals, Y there the cubic Hermite interpolant of the integral (10) (value and slope dY/ds at the
        # nodes); with them and [vhc] path_margin the default swing passes the re-check without a re-solve.
        nt = TAIL_INTERVALS                  # <= K: [vhc] grid >= 4
        quarter = [(j, f) for j in range(K - nt, K) for f in (0.25, 0.75)]     # (RK interval, fraction)
        Y_tail = ca.horzcat(*[_hermite(Y[j], fn[j], Y[j + 1], fn[j + 1], h, f) for j, f in quarter])
        q_t, P1_t, _, arg_t, alpha_t, beta_t, gamma_t, tauY_t, taua_t, taug_t, arel_t, hts_t = along(
            np.array([(j + f) * h for j, f in quarter]))
        _, tau_t = _torques(alpha_t, beta_t, gamma_t, tauY_t, taua_t, taug_t, Y_tail, nu)
        sq_t = ca.sqrt(ca.fmax(Y_tail, 0) + SQRT_EPS * Yt)
        # the tail's points in order (fine and quarter points in turn, theta spacing hf / 2) and its rates
        first = nfine - 1 - 2 * nt
        tau_seq = ca.horzcat(*[c for m in range(2 * nt) for c in (tau[:, first + m], tau_t[:, m])], tau[:, -1])
        sq_seq = ca.horzcat(*[c for m in range(2 * nt) for c in (sq[first + m], sq_t[m])], sq[-1])
        rate_t = (tau_seq[:, 1:] - tau_seq[:, :-1]) / ca.repmat(hf / (sq_seq[:-1] + sq_seq[1:]), nu, 1)
        # and the rate at the release itself: dtau/dtheta (second-order one-sided difference) x thetad_e
        rate_e = (3 * tau_seq[:, -1] - 4 * tau_seq[:, -2] + tau_seq[:, -3]) / hf * sq[-1]
        # -------- constraints (named blocks for reporting) --------
        rows = ConstraintRows()
        # the fine points (the release's velocity and thetad^2 have rows of their own, below), then the release
        # end's check points (above)
        _path_rows(rows, P, Yt, q, P1[:, :-1], Yf[:-1], tau, rate, arg, hts, arel, Yf[1:])
        _path_rows(rows, P, Yt, q_t, P1_t, Y_tail, tau_t, ca.horzcat(rate_t, rate_e), arg_t, hts_t, arel_t, Y_tail)
        rows.add(Y[K] / Yt, -np.inf, 1.0, "release velocity cap Y_e <= Y_target")
        rows.add((thdd[0] - P["acc0_min"]) / 1.0, 0.0, np.inf, "start acceleration")
        rows.add(dth, 1e-3, np.inf, "theta_e - theta_0 > 0")
        # the tick after the release: the controller still holds its last command, so the arm keeps its release
        # acceleration for up to one control period. `[release] limit_after_release` bounds that velocity by
        # the limits (vmax_after = vmax, with the verify margins); off, vmax_after is 1e6 x vmax and the row
        # never binds (the ratio is then only reported). The stiff-spring plan was 1.3 % over there in co-simulation.
        v_rel = P1[:, -1] * sq[-1]
        a_rel = P2[:, -1] * Yf[-1] + P1[:, -1] * thdd[-1]
        rows.add((v_rel + a_rel * P["dt_ctrl"]) / P["vmax_after"], -1.0, 1.0,
                 "velocity one control period after the release")
        self.lbg, self.ubg, self.gnames = rows.bounds() + (rows.names,)
        # -------- objective (13), with the secondary term (planner-notes: the cap makes it a feasibility problem)
        effort = ca.sumsqr(tau / ca.repmat(P["taumax"], 1, nfine)) / (nfine * nu)
        sec = P["sec_time"] * T + (1 - P["sec_time"]) * effort
        f = -Y[K] / Yt + P["w_charge"] * W["y0"] + P["w_sec"] * sec
        self.nlp = {"x": w, "p": pvec, "f": f, "g": ca.vertcat(*rows.g)}
        self.objective = ca.Function("objective", [w, pvec], [f])
        # the swing's start state (eq. (7a)-(7c) at theta_0) and its plant parameters with the decision Ks,
        # symbolic in (w, p): the junction of a charging segment solved together with the swing (charging.py)
        Y0 = Yf[0]
        self.start_state = ca.Function(
            "start_state", [w, pvec],
            [q[:, 0], P1[:, 0] * ca.sqrt(Y0 + SQRT_EPS * Yt), P2[:, 0] * Y0 + P1[:, 0] * thdd[0],
             ca.vertcat(P["p"][: dyn.ks_index], ks, P["p"][dyn.ks_index + 1:])])
        self.diag = ca.Function("diag", [w, pvec], [ca.horzcat(*Y), Yf, q, tau, rate, T, arg, arel, thdd, alpha, beta, gamma])
        # eq. (11)/(14): Y_e is affine in Y_0 -> E = dY_e/dY_0, Q = Y_e(Y_0 = 0)
        self.EQ = ca.Function("EQ", [w, pvec], [ca.jacobian(Y[K], W["y0"]) / Yt, ca.substitute(Y[K], W["y0"], 0)])
        self._solvers = {}
        self._watches = {}
        self._sx = None         # expanded_nlp(self.nlp), built with the first solver

    def _parameters(self) -> dict:
        """The NLP's parameters (`pack_params` fills them): the release state, the plant, the limits, the weights."""
        dyn, nv = self.dyn, self.nv
        P = {name: ca.MX.sym(name, n) for name, n in (
            ("q_end", nv),               # a_N of the VHC rows (motor entry unused)
            ("v_end", nv),               # release velocities of the VHC coordinates
            ("thd_e", 1),                # sqrt(Y_target)
            ("theta_e", 1),
            ("psi", 1),
            ("sigma", 1),
            ("dscale", 1),
            ("alpha_sign", 1),
            ("p", dyn.plant.p.numel()),
            ("qmin", dyn.npos),
            ("qmax", dyn.npos),
            ("vmax", dyn.npos),
            ("taumax", dyn.nu),
            ("ratemax", dyn.nu),
            ("acc0_min", 1),
            ("w_sec", 1),
            ("w_charge", 1),             # w_c of (13): cost of Y_0 relative to Y_e
            ("sec_time", 1),             # 1: secondary = time, 0: effort
            ("guard", 1),
            ("alpha_min", 1),
            ("zmin", 1),                 # lowest height of the tool point and the moving joints
            ("dt_ctrl", 1),              # control period (1 / sample rate), or a longer horizon for a brakeable
                                         # release (after_release_horizon)
            ("vmax_after", dyn.npos),    # velocity limits one control period after release
        )}
        self.P = P
        self.param_layout = [(k, v.numel()) for k, v in P.items()]
        return P

    def _decision_variables(self) -> dict:
        """theta_0, the free Bezier coefficients, the motor row's a_N, Ks and Y_0, scaled (`unpack_w`)."""
        W = {}
        W["theta0"] = ca.MX.sym("theta0")
        W["free"] = ca.MX.sym("free", self.nv, self.N - 1)    # a_0 .. a_{N-2}
        W["motor_end"] = ca.MX.sym("motor_end")    # a_N of the motor row (spring torque at release / scale)
        W["ks"] = ca.MX.sym("ks_k")                 # Ks / 1000
        W["y0"] = ca.MX.sym("y0")                   # Y_0 / Y_target
        self.W = W
        self.w_layout = [(k, v.numel()) for k, v in W.items()]
        return W

    def _coefficients(self, W, P, ks, dth):
        """The Bezier coefficients (nv x N+1) of the VHC (12), (17): a_0..a_{N-2} free, a_N the release
        configuration (the motor row's free), a_{N-1} from the release velocity direction."""
        N, nv = self.N, self.nv
        m_idx = self.dyn.vhc_names.index(self.dyn.compliant_motor)
        aN = ca.MX(P["q_end"])
        aN = ca.vertcat(*[aN[j] if j != m_idx else W["motor_end"] for j in range(nv)])
        # release slope of the motor row: the deflection rate (v_end's motor entry) in spring-torque units
        vscale = ca.vertcat(*[1.0 if j != m_idx else ks / P["dscale"] for j in range(nv)])
        aN1 = aN - P["v_end"] * vscale * dth / (N * P["thd_e"])
        return ca.horzcat(W["free"], aN1, aN)

    def needs_build(self) -> bool:
        """True until the first solver is built (the SX graph and its derivatives, shared by all solvers)."""
        return self._sx is None

    def solver(self, quiet: bool, max_iter: int, warm_start: bool = False, charging: bool = False,
               watch: bool = False):
        """IPOPT for (13); `warm_start`: IPOPT's warm start (the initial point and multipliers of a solution
        kept, a small initial barrier) for a re-solve of the same release state under tightened limits;
        `charging`: for a swing after a charging segment (y0_max > 0), whose L-BFGS update keeps IPOPT's
        Sherman-Morrison solves (ipopt_options): with the faster "extended" one the charging test's charging
        swing stayed at the swing-from-rest optimum (Y_e/Y_target 0.07 instead of 1.0); `watch`: stopped by
        `_LimitWatch` once an iterate leaves the limits by PHASE2_ABORT_OVER (phase 2, _solve_lexicographic)."""
        key = (quiet, max_iter, warm_start, charging, watch)
        if key not in self._solvers:
            # expand: SX graph, faster evaluations. Quasi-Newton (L-BFGS) Hessian: with 16 decision variables
            # (default chain) it needs about as many iterations as the exact one (57 vs 51 at k = 1.084), and
            # the exact Hessian was 70 % of the evaluation time and most of the build: stage 2 17 s -> 9 s
            opts = ipopt_options(quiet, max_iter, expand=False, print_every=10, warm_start=warm_start,
                                 quasi_newton="sherman-morrison" if charging else "extended")
            # y0, fixed by its bounds in a swing from rest: IPOPT's default treatment computes its bound multiplier
            # every iteration, and CasADi evaluated grad_f twice per iteration for it (52 calls in 25 iterations
            # of the default plan's phase 1); without that dual the same iterates, its lam_x 0 (never used: y0 stays
            # fixed in every warm re-solve of a swing from rest)
            opts["ipopt.fixed_variable_treatment"] = "make_parameter_nodual"
            # the SX graph and its derivatives are built once and shared by the solvers of every budget and
            # warm-start setting: each built its own before (0.7 s each, three per plan), now 0.45 s once and
            # 0.16 s per solver
            if self._sx is None:
                self._sx = expanded_nlp(self.nlp, "swing")
            nlp, derivatives = self._sx
            opts.update(derivatives)
            name = "swing" + ("_charging" if charging else "") + ("_warm" if warm_start else "")
            if watch:
                # the callback object must live as long as its solver
                self._watches[key] = _LimitWatch(name + "_watch", nlp["x"].numel(), self.lbg, self.ubg, PHASE2_ABORT_OVER)
                opts["iteration_callback"] = self._watches[key]
            self._solvers[key] = ca.nlpsol(name, "ipopt", nlp, opts)
        return self._solvers[key]

    def along(self, sw: "SwingSolution", s, fun: ca.Function | None = None) -> list[np.ndarray]:
        """The outputs of `fun` (default `point`; or `reduced_dynamics`) of solution `sw`'s VHC at path
        coordinates s (array; columns = points)."""
        fun = self.point if fun is None else fun
        s = np.atleast_1d(np.asarray(s, dtype=float))
        out = self.mapped(fun, len(s))(s[None, :], sw.coeffs, sw.theta0, sw.theta_e, sw.ks, sw.psi, sw.sigma,
                                       SPRING_TORQUE_SCALE, sw.params)
        return [np.array(o) for o in out]

    def mapped(self, fun: ca.Function, n: int) -> ca.Function:
        """`fun` mapped over n points, kept (self._maps) for the next call with the same n."""
        key = (fun.name(), n)
        if key not in self._maps:
            if len(self._maps) >= 64:       # sample counts differ from plan to plan: keep the cache bounded
                self._maps.pop(next(iter(self._maps)))
            self._maps[key] = fun.map(n)
        return self._maps[key]

    def release_Y(self, x, pvec) -> float:
        """Y_e = thetad_e^2 of the NLP point x (the integral (10) at the release node)."""
        return float(self.diag(x, pvec)[0][-1])

    def with_objective(self, sol: dict, pvec) -> dict:
        """`sol` of a solve under other parameters (the pitch alone, w_sec = 0) with "f" replaced by the
        objective of (13) under `pvec`, so that it competes with the other guesses on the same terms."""
        return {**sol, "f": self.objective(sol["x"], pvec)}

    def motion(self, sw: "SwingSolution", s: float, Y: float):
        """q, qd, qdd (full coordinates) of solution `sw` at path coordinate s with Y = thetad^2 there
        (eq. (7a)-(7c)): qd = Phi' thetad, qdd = Phi'' Y + Phi' thetadd, thetadd = -(beta Y + gamma) / alpha (8a)."""
        pt = self.along(sw, s)
        q, P1, P2 = (o.ravel() for o in pt[:3])
        alpha, beta, gamma = (o.item() for o in pt[4:7])
        return q, P1 * np.sqrt(Y), P2 * Y - P1 * (beta * Y + gamma) / alpha

    def start_variables(self, charging: bool) -> np.ndarray:
        """Indices in w of the variables that set the start state q, qd, qdd at theta_0 (eq. (7a)-(7c)):
        theta_0, Ks, Y_0 and the Bezier columns a_0, a_1 (q and Phi' at s = 0; with Y_0 = 0, qd = 0 and
        qdd = Phi' thetadd_0, thetadd_0 from (8a) at that point), plus a_2 (Phi'') for a charging start
        (qdd = Phi'' Y_0 + Phi' thetadd_0)."""
        cols = min(3 if charging else 2, self.N - 1)
        off = 1 + self.nv * (self.N - 1) + 1          # Ks, as in swing_setup
        return np.r_[0, np.arange(1, 1 + self.nv * cols), off, off + 1]

    # ------------------------------------------------------------------------
    def pack_params(self, values: dict) -> np.ndarray:
        out = []
        for k, n in self.param_layout:
            v = np.atleast_1d(np.asarray(values[k], dtype=float)).ravel()
            if v.size != n:
                raise ValueError(f"parameter {k}: {v.size} values, expected {n}")
            out.append(v)
        return np.concatenate(out)

    def unpack_w(self, w: np.ndarray) -> dict:
        out, i = {}, 0
        for k, n in self.w_layout:
            out[k] = w[i: i + n]
            i += n
        out["free"] = out["free"].reshape((self.nv, self.N - 1), order="F")
        return out

    def binding(self, gval: np.ndarray, lam: np.ndarray | None, tol=1e-4) -> list[str]:
        """Names of constraints at their bounds (the ones that stop a longer pitch)."""
        out, i = [], 0
        coord = self.dyn.plant.positions
        inputs = self.dyn.plant.input_names
        for label, n in self.gnames:
            lo, hi, gv = self.lbg[i: i + n], self.ubg[i: i + n], gval[i: i + n]
            hits = np.where((np.abs(gv - lo) <= tol * np.maximum(1, np.abs(lo))) | (np.abs(gv - hi) <= tol * np.maximum(1, np.abs(hi))))[0]
            if lam is not None:
                hits = [h for h in hits if abs(lam[i + h]) > 1e-7]
            names = set()
            for h in hits:
                if label in ("position", "velocity"):
                    r = h % self.dyn.npos
                    names.add(f"{label} {coord[r]}")
                elif label in ("torque", "torque rate"):
                    names.add(f"{label} {inputs[h % len(inputs)]}")
                else:
                    names.add(label)
            out += sorted(names)
            i += n
        # a label stands once, in the order first met: the path grid's rows and the release end's name the same
        # limits (psi 70 deg listed "torque tau1" and "torque rate tau3" twice)
        return list(dict.fromkeys(out))


def _integrate_Y(dth, A, Bc, Y0, K: int):
    """Y = thetad^2 along the path, the integral (10) in its differential form dY/ds = dth (A Y + Bc) with
    A = -2 beta/alpha, Bc = -2 gamma/alpha given at the fine points (nodes and midpoints, columns): RK4 on the K
    intervals from Y_0, then the slopes dY/ds at the nodes and Y at the midpoints by the cubic Hermite
    interpolant. Returns Y at the nodes and its slopes there (lists of K + 1) and Y at the fine points (a row)."""
    h = 1.0 / K
    Y = [Y0]
    for j in range(K):
        i0, im, i1 = 2 * j, 2 * j + 1, 2 * j + 2
        y = Y[-1]
        f = lambda i, yy: dth * (A[i] * yy + Bc[i])  # noqa: E731  dY/ds
        k1 = f(i0, y)
        k2 = f(im, y + h / 2 * k1)
        k3 = f(im, y + h / 2 * k2)
        k4 = f(i1, y + h * k3)
        Y.append(y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4))
    fn = [dth * (A[2 * j] * Y[j] + Bc[2 * j]) for j in range(K + 1)]
    Yf = []
    for j in range(K):
        Yf.append(Y[j])
        Yf.append((Y[j] + Y[j + 1]) / 2 + h / 8 * (fn[j] - fn[j + 1]))  # cubic Hermite midpoint
    Yf.append(Y[K])
    return Y, fn, ca.horzcat(*Yf)


def _hermite(y0, d0, y1, d1, h: float, f: float):
    """The cubic Hermite interpolant at the fraction f of an interval of length h, from the values y and
    slopes d at its ends."""
    return (2 * f**3 - 3 * f**2 + 1) * y0 + (f**3 - 2 * f**2 + f) * h * d0 + (3 * f**2 - 2 * f**3) * y1 + (f**3 - f**2) * h * d1


def _torques(alpha, beta, gamma, tauY, taua, taug, Y, nu: int):
    """thetadd from the reduced dynamics (8a) and the torques (8c)-(8f), tau = tauY Y + taua thetadd + taug, at
    path points (columns) where thetad^2 = Y."""
    thdd = -(beta * Y + gamma) / alpha
    tau = tauY * ca.repmat(Y, nu, 1) + taua * ca.repmat(thdd, nu, 1) + taug
    return thdd, tau


class ConstraintRows:
    """The NLP's constraint rows in named blocks (for reporting which limits bind): g and its bounds."""

    def __init__(self):
        self.g, self.lb, self.ub, self.names = [], [], [], []

    def add(self, expr, lo, hi, label: str) -> None:
        expr = ca.vec(expr)
        n = expr.numel()
        self.g.append(expr)
        self.lb.append(np.full(n, lo) if np.isscalar(lo) else lo)
        self.ub.append(np.full(n, hi) if np.isscalar(hi) else hi)
        self.names.append((label, n))

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """lbg, ubg: the bounds of every row, in the order of g."""
        return np.concatenate(self.lb), np.concatenate(self.ub)


def _path_rows(rows: ConstraintRows, P: dict, Yt, q, P1, Yv, tau, rate, arg, hts, arel, Ypos) -> None:
    """The limit rows at a set of path points (columns), scaled by their limits: positions, velocities P1^2 Y
    (Yv: Y at the columns of P1), torques, torque rates, the acos guard, heights, |alpha|, thetad^2 > 0 (Ypos)."""
    n = q.shape[1]
    rows.add((q - ca.repmat((P["qmin"] + P["qmax"]) / 2, 1, n)) / ca.repmat((P["qmax"] - P["qmin"]) / 2, 1, n),
             -1.0, 1.0, "position")
    rows.add((P1 ** 2) * ca.repmat(Yv, P1.shape[0], 1) / ca.repmat(P["vmax"] ** 2, 1, P1.shape[1]), -np.inf, 1.0,
             "velocity")
    rows.add(tau / ca.repmat(P["taumax"], 1, n), -1.0, 1.0, "torque")
    rows.add(rate / ca.repmat(P["ratemax"], 1, rate.shape[1]), -1.0, 1.0, "torque rate")
    rows.add(arg / (1 - P["guard"]), -1.0, 1.0, "acos guard (16)")
    rows.add(hts - P["zmin"], 0.0, np.inf, "height z_min")
    rows.add(P["alpha_sign"] * arel / P["alpha_min"], 1.0, np.inf, "|alpha| away from 0")
    rows.add(Ypos / Yt, Y_MIN, np.inf, "thetad^2 > 0")


class _LimitWatch(ca.Callback):
    """IPOPT's iteration callback for a warm phase 2 of (13): asks IPOPT to stop (User_Requested_Stop) once an
    iterate is more than `over` outside the bounds of its constraint rows g (the limit rows are scaled by
    their limits). Such a phase 2 had left phase 1's optimum for good: on the test configs none that went
    that far converged within its budget, and phase 1's swing is kept in the end either way
    (_solve_lexicographic). Inputs: nlpsol's outputs at the iterate; output: 1 to stop, else 0."""

    def __init__(self, name: str, nx: int, lbg: np.ndarray, ubg: np.ndarray, over: float):
        ca.Callback.__init__(self)
        self._nx, self._lbg, self._ubg, self._over = nx, np.asarray(lbg, float), np.asarray(ubg, float), over
        self._g = ca.nlpsol_out().index("g")
        self.construct(name, {})

    def get_n_in(self):
        return ca.nlpsol_n_out()

    def get_n_out(self):
        return 1

    def get_name_in(self, i):
        return ca.nlpsol_out(i)

    def get_name_out(self, i):
        return "stop"

    def get_sparsity_in(self, i):
        n = ca.nlpsol_out(i)
        if n == "f":
            return ca.Sparsity.scalar()
        if n in ("x", "lam_x"):
            return ca.Sparsity.dense(self._nx)
        if n in ("g", "lam_g"):
            return ca.Sparsity.dense(self._lbg.size)
        return ca.Sparsity(0, 0)

    def eval(self, arg):
        g = np.asarray(arg[self._g], dtype=float).ravel()
        with np.errstate(invalid="ignore"):      # a NaN row (acos beyond +-1) is IPOPT's to handle
            out = np.nanmax(np.maximum(self._lbg - g, g - self._ubg), initial=0.0)
        return [1.0 if out > self._over else 0.0]


def expanded_nlp(nlp: dict, name: str, jac_g=None):
    """`nlp` (MX: x, p, f, g) as an SX graph for IPOPT, and its first derivatives as the `jac_g` and `grad_f`
    options of nlpsol, so that several solvers of one NLP share them instead of each differentiating the
    expanded graph anew (the swing's solvers, the onset's). `jac_g(fg)`: builds a Jacobian of its own from the
    expanded Function fg: (x, p) -> (f, g) (the onset's, by checkpoint)."""
    x, p = nlp["x"], nlp["p"]
    fg = ca.Function(f"{name}_fg", [x, p], [nlp["f"], nlp["g"]]).expand()
    xs, ps = ca.SX.sym("x", x.numel()), ca.SX.sym("p", p.numel())
    f, g = fg(xs, ps)
    jac = (ca.Function("nlp_jac_g", [xs, ps], [g, ca.jacobian(g, xs)], ["x", "p"], ["g", "jac_g_x"])
           if jac_g is None else jac_g(fg))
    grad = ca.Function("nlp_grad_f", [xs, ps], [f, ca.gradient(f, xs)], ["x", "p"], ["f", "grad_f_x"])
    return {"x": xs, "p": ps, "f": f, "g": g}, {"jac_g": jac, "grad_f": grad}


def ipopt_options(quiet: bool, max_iter: int, expand: bool = True, print_every: int | None = None,
                  warm_start: bool = False, quasi_newton: str | None = None) -> dict:
    """IPOPT options shared by the planner's NLPs (swing, onset/charging segment, both chained).

    `warm_start`: IPOPT's warm start for a re-solve from a solution and its multipliers (lam_x0, lam_g0)
    under slightly tightened limits (verify loop): the point kept, a small initial barrier (WARM_MU_INIT).
    `quasi_newton`: IPOPT's L-BFGS Hessian, its low-rank update solved "extended" (put into the augmented
    system, one solve per step) or by "sherman-morrison" back-solves (IPOPT's default, 2 x its history per
    step). The same step in exact arithmetic, not in rounding: on the default plan's recorded swing solves
    "extended" takes 1.01 instead of 1.66 s (same optima, iterations within 1-2), but the charging test's
    charging swing then ends at Y_e/Y_target 0.07 instead of 1.0 (SwingProblem.solver).
    """
    opts = {"ipopt.print_level": 0 if quiet else 5, "print_time": False, "ipopt.sb": "yes",
            "ipopt.max_iter": max_iter, "ipopt.tol": 1e-8, "ipopt.acceptable_tol": 1e-6,
            "ipopt.mu_strategy": "adaptive", "expand": expand,
            # a trial point with an acos argument of (16) beyond +-1 evaluates to NaN; IPOPT cuts the step
            # back by itself, and CasADi's warning per such point was noise on every plan (the final status
            # still says Invalid_Number_Detected if it never recovers)
            "show_eval_warnings": False,
            # no gradient of the Lagrangian w.r.t. the parameters (lam_p, unused here): nlpsol built that by reverse
            # AD of the whole graph for every solver (230 k operations for the swing, 0.11 of its 0.16 s build)
            "no_nlp_grad": True, "calc_lam_p": False}
    if warm_start:
        opts.update({"ipopt.warm_start_init_point": "yes", "ipopt.mu_init": WARM_MU_INIT,
                     "ipopt.warm_start_bound_push": 1e-6, "ipopt.warm_start_slack_bound_push": 1e-6,
                     "ipopt.warm_start_mult_bound_push": 1e-6})
    if quasi_newton:
        opts.update({"ipopt.hessian_approximation": "limited-memory", "ipopt.limited_memory_aug_solver": quasi_newton})
    if print_every and not quiet:
        opts["ipopt.print_frequency_iter"] = print_every
    return opts


_CACHE: dict = {}


def swing_problem(dyn, N: int, K: int) -> SwingProblem:
    """Build (once per process) the swing NLP of (13) for this chain, degree and grid."""
    key = (dyn.plant.name, dyn.stiffness_parameter, N, K)
    if key not in _CACHE:
        _CACHE[key] = SwingProblem(dyn, N, K)
    return _CACHE[key]


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def limit_vectors(dyn, cfg, k: float, margins: dict | None = None):
    """Limits of the full coordinate vector (links and motor), in the plant's position order.

    `margins` (from the 1 kHz verify-and-tighten loop, realise.py) holds absolute amounts taken off
    each limit: 'q_min'/'q_max'/'qd' (npos), 'tau'/'tau_rate' (nu), 'z' (scalar).
    Returns dict qmin, qmax, vmax, taumax, ratemax, zmin.
    """
    lim = cfg.limits
    qmin = np.zeros(dyn.npos); qmax = np.zeros(dyn.npos); vmax = np.zeros(dyn.npos)
    qmin[dyn.link_idx] = lim.q_min; qmax[dyn.link_idx] = lim.q_max; vmax[dyn.link_idx] = lim.qd_max
    qmin[dyn.i_m] = lim.motor_q_min; qmax[dyn.i_m] = lim.motor_q_max; vmax[dyn.i_m] = lim.motor_qd_max
    if cfg.mode == "spring":
        vmax[dyn.i_c] = k * lim.motor_qd_max
    out = {"qmin": qmin, "qmax": qmax, "vmax": vmax, "taumax": np.array(lim.tau_max, float),
           "ratemax": np.array(lim.tau_rate_max, float), "zmin": float(lim.z_min)}
    if margins:
        out["qmin"] = qmin + margins["q_min"]
        out["qmax"] = qmax - margins["q_max"]
        out["vmax"] = vmax - margins["qd"]
        out["taumax"] = out["taumax"] - margins["tau"]
        out["ratemax"] = out["ratemax"] - margins["tau_rate"]
        out["zmin"] = out["zmin"] + margins["z"]
    return out


def velocity_after_release(prob: SwingProblem, sw: SwingSolution, dt: float) -> np.ndarray:
    """qd_e + qdd_e dt (full coordinates): the velocity one control period after the release if the arm keeps
    its release acceleration (the controller holds its last command for that tick). qd_e = Phi' thetad_e,
    qdd_e = Phi'' Y_e + Phi' thetadd_e (eq. (7b), (7c)), thetadd_e from (8a)."""
    _, qd, qdd = prob.motion(sw, 1.0, max(sw.Y_e, 0.0))
    return qd + qdd * dt


def release_target_scale(cfg, ve_stage1: np.ndarray, vmax: np.ndarray) -> float:
    """The release velocity that stage 2 aims at, as a fraction of stage 1's (the same direction, eq. (4)):
    1 - `[release] velocity_margin`, or less where a velocity limit `vmax` (after the verify loop's tightening,
    `limit_vectors`) is below that fraction of a stage-1 release velocity. Why: stage 1 releases on the velocity
    limits; once the 1 kHz check has tightened one below the target, no swing reaches it, and with
    `velocity_margin = 0` the re-solve ended at Y_e/Y_target 0.992 with a stalling swing, and the plan fell back
    to a charging plan at another k (1.6150 instead of 1.9840 m). The path margin (`[vhc] path_margin`) is not
    taken off here: it guards the samples between checkpoints, and the swing ends within it on its own
    (the charging test's re-solve at Y_e/Y_target 0.9993; with it taken off too, that plan lost 6 mm)."""
    scale = 1.0 - cfg.velocity_margin
    moving = np.abs(ve_stage1) > 0
    if np.any(moving):
        scale = min(scale, float(np.min(vmax[moving] / np.abs(ve_stage1[moving]))))
    return scale


def after_release_horizon(cfg) -> float:
    """s: how long after the release the row "velocity one control period after the release" of (13) holds
    the velocity limits, were the release acceleration kept: one control period (the tick after the release,
    `[release] limit_after_release`), or `cfg.release_horizon` where that is longer. Why longer: a joint at
    its velocity limit that is still speeding up at the release leaves no braking within the limits
    (braking.py); over a horizon T the row asks qdd_e <= (vmax - qd_e) / T of it, i.e. a velocity at its peak
    at the release. realise.brakeable_release sets the horizon ([braking] release_horizons) when no braking of
    the plan's release is found."""
    return max(1.0 / cfg.sample_rate, cfg.release_horizon)


def swing_setup(prob, cfg, st1, p, y0_max, margins=None) -> dict:
    """Parameter values and variable bounds of (13) for a stage-1 release state (shared by the joint
    charging + swing problem of charging.py): pv (by name), lbw, ubw, off (index of Ks in w), the
    release coordinates qe_full / ve_full (scaled by the velocity margin), thd_e, theta_e, sigma."""
    dyn, N, nv = prob.dyn, prob.N, prob.nv
    qe_full = np.zeros(dyn.npos)
    ve_full = np.zeros(dyn.npos)
    qe_full[dyn.link_idx] = st1.q_e
    ve_full[dyn.link_idx] = st1.qd_e
    ve_full[dyn.i_m] = st1.motor_qd_e
    theta_e = float(dyn.theta(qe_full, st1.psi, p))
    sigma = _sigma(dyn, qe_full, st1.psi, p)
    lv = limit_vectors(dyn, cfg, st1.k, margins)
    scale = release_target_scale(cfg, ve_full, lv["vmax"])
    ve_full *= scale
    thd_e = st1.release["speed"] * scale
    # [vhc] path_margin: the path rows hold at the check points, the 1 kHz samples between them rose up to 0.02 %
    # over a velocity limit and 0.1 % over a torque-rate limit near the release, and each excess cost a verify
    # re-solve. The velocity one stays below the release target's margin, which it would otherwise contradict.
    m_qd, m_tau, m_rate = cfg.path_margin
    lv["vmax"] = lv["vmax"] * (1.0 - min(m_qd, cfg.velocity_margin / 2))
    lv["taumax"] = lv["taumax"] * (1.0 - m_tau)
    lv["ratemax"] = lv["ratemax"] * (1.0 - m_rate)
    m_idx = dyn.vhc_names.index(dyn.compliant_motor)
    v_end = ve_full[dyn.vhc_idx].copy()
    v_end[m_idx] = ve_full[dyn.i_m] - ve_full[dyn.i_c]   # deflection rate at release (scaled by Ks in the NLP)
    pv = dict(
        q_end=qe_full[dyn.vhc_idx], v_end=v_end, thd_e=thd_e, theta_e=theta_e, psi=st1.psi,
        sigma=sigma, dscale=SPRING_TORQUE_SCALE, alpha_sign=1.0, p=p, qmin=lv["qmin"], qmax=lv["qmax"], vmax=lv["vmax"],
        taumax=lv["taumax"], ratemax=lv["ratemax"], acc0_min=cfg.start_acc_min if y0_max == 0 else -1e6,
        w_sec=cfg.secondary_weight, w_charge=cfg.charging_weight, sec_time=1.0 if cfg.secondary == "time" else 0.0,
        guard=cfg.guard, alpha_min=cfg.alpha_min, zmin=lv["zmin"], dt_ctrl=after_release_horizon(cfg),
        vmax_after=lv["vmax"] * (1.0 if cfg.limit_after_release or cfg.release_horizon > 0
                                 else UNBOUNDED_AFTER_RELEASE),
    )
    nw = prob.nlp["x"].numel()
    # bounds on the decision variables
    lbw = np.full(nw, -np.inf); ubw = np.full(nw, np.inf)
    off = 1 + nv * (N - 1) + 1
    lbw[off], ubw[off] = cfg.ks_min / 1000, cfg.ks_max / 1000
    lbw[off + 1], ubw[off + 1] = 0.0, y0_max
    return dict(pv=pv, lbw=lbw, ubw=ubw, off=off, qe_full=qe_full, ve_full=ve_full, thd_e=thd_e,
                theta_e=theta_e, sigma=sigma)


def solve_swing(prob: SwingProblem, cfg, st1, p: np.ndarray, *, y0_max: float, quiet: bool = True,
                margins: dict | None = None, keep_start: "SwingSolution | None" = None,
                seeds: list | None = None, first_converged: bool = False, pitch_only: bool = False) -> SwingSolution:
    """Solve (13) for the release state of stage 1; Y_0 <= y0_max * Y_target (0: swing from rest).

    `margins`: limits tightened by the verify loop (see `limit_vectors`); `keep_start`: a solution of
    the same release state, re-solved from it (its only guess) with its start state held, i.e. the
    variables of `SwingProblem.start_variables` fixed at its values, so that the segment planned to
    that start (charging.py) stays valid; `seeds`: solutions of earlier k (or from rest) tried before
    the generated guesses.
    Guesses are tried in a fixed order; the first that reaches the release velocity ends the search.
    Once a guess has converged, the later ones only compete for a better local optimum and get half of
    IPOPT's iteration budget (LATER_GUESS_BUDGET): in the default plan they either converge within it
    or run to the cap without converging (3 s each at 300 iterations).
    `first_converged`: stop at the first guess that converges, reached or not (a screening solve of the k
    iteration, k_search.py: a k whose first converged swing falls short is taken as not reachable, and its other
    guesses are only tried if no k reaches the release state). stats["screened"] says that guesses were left.
    `pitch_only`: no phase 2 (_solve_lexicographic) for a swing from rest that reaches the release velocity (the
    k iteration's coarse screen, whose swing only seeds the solve on the path grid).
    """
    S = swing_setup(prob, cfg, st1, p, y0_max, margins)
    pv, lbw, ubw, off = S["pv"], S["lbw"], S["ubw"], S["off"]
    qe_full, ve_full, thd_e, theta_e, sigma = S["qe_full"], S["ve_full"], S["thd_e"], S["theta_e"], S["sigma"]
    dyn = prob.dyn
    if keep_start is not None:
        guesses = [_seed_guess(keep_start, same_release=True)]
        held = prob.start_variables(charging=y0_max > 0.0)
        lbw, ubw = lbw.copy(), ubw.copy()
        lbw[held] = ubw[held] = np.asarray(keep_start.w, dtype=float)[held]
    else:
        # a seed of this k on another grid (the k iteration's coarse screen) starts the solve as a seed of another
        # k does: its point only (the multipliers belong to the other grid's rows)
        guesses = itertools.chain([_seed_guess(sd, same_release=sd.k == st1.k and sd.grid == prob.K) for sd in (seeds or [])],
                                  _initial_guesses(prob, cfg, st1, qe_full, ve_full, thd_e, theta_e, p))
    best, tried, last, screened = None, [], None, False
    for guess in guesses:
        pv["alpha_sign"] = guess["alpha_sign"]
        pvec = prob.pack_params(pv)
        # built on first use (a warm re-solve has a single guess and never needs the later-guess solver)
        short_budget = budget(cfg, LATER_GUESS_BUDGET)
        # a screening swing (pitch_only) gets the later guesses' budget for its first guess too: at psi 45 the
        # k = 1.5 screen's first guess ran to the cap of 300 without converging (1.5 s) and its second converged
        # in 130; the screens that converge take 24-47 in the default plan
        solver = prob.solver(quiet, cfg.ipopt_max_iter if best is None and not pitch_only else short_budget,
                             charging=y0_max > 0.0)
        if "w0" in guess:      # a solution of (13): of another k (seed) or of this one (warm re-solve)
            w0 = np.array(guess["w0"], dtype=float).copy()
            w0[off + 1] = min(w0[off + 1], y0_max)
        else:
            w0 = np.r_[guess["theta0"], guess["free"].ravel(order="F"), guess["motor_end"], cfg.ks_init / 1000, 0.0]
        if y0_max > 0.0:
            # a charging swing: (13) as it is (with the lexicographic solve the charging test plan was 1.7746 m
            # instead of 1.8629 m; its chained re-plan with segment does not gain from it either)
            if "w0" not in guess:
                # a generated guess: first with Y_0 held at its bound, then free from there. From Y_0 = 0 (or
                # halfway) IPOPT went back to the swing-from-rest optimum (Y_e/Y_target 0.07-0.12) in both
                # charging test configs; the held solve gives the path a shape that uses the charged speed
                lbh, ubh = lbw.copy(), ubw.copy()
                lbh[off + 1] = ubh[off + 1] = w0[off + 1] = y0_max
                held = prob.solver(quiet, budget(cfg, CHARGING_HOLD_BUDGET), charging=True)
                w0 = np.array(solve_nlp(held, x0=w0, p=pvec, lbx=lbh, ubx=ubh, lbg=prob.lbg, ubg=prob.ubg)["x"]).ravel()
            sol = solve_nlp(solver, x0=w0, p=pvec, lbx=lbw, ubx=ubw, lbg=prob.lbg, ubg=prob.ubg)
            stats = solver.stats()
        elif guess.get("same_release"):
            # the same release state under tightened limits (verify loop): re-solved as it was found (the
            # pitch alone if _solve_lexicographic kept its phase 1)
            pv_w = {**pv, "w_sec": 0.0} if guess["pitch_only"] else pv
            if guess["lam_x"] is not None:
                solver = prob.solver(quiet, cfg.ipopt_max_iter, warm_start=True)
                sol = solve_nlp(solver, x0=w0, lam_x0=guess["lam_x"], lam_g0=guess["lam_g"], p=prob.pack_params(pv_w),
                             lbx=lbw, ubx=ubw, lbg=prob.lbg, ubg=prob.ubg)
            else:
                sol = solve_nlp(solver, x0=w0, p=prob.pack_params(pv_w), lbx=lbw, ubx=ubw, lbg=prob.lbg, ubg=prob.ubg)
            stats = dict(solver.stats())
            if guess["pitch_only"]:
                sol = prob.with_objective(sol, pvec)
                stats["secondary"] = guess["secondary"]
        else:
            sol, stats = _solve_lexicographic(
                prob, solver, lambda warm: phase2_solver(prob, cfg, quiet, warm), w0, pv, pvec, lbw, ubw, thd_e**2,
                pitch_only=pitch_only)
        tried.append(stats["return_status"])
        if stats["return_status"] not in ("Solve_Succeeded", "Solved_To_Acceptable_Level"):
            last = (sol, pvec, stats)
            continue
        f = float(sol["f"])
        if best is None or f < best[0] - 1e-9:
            best = (f, sol, pvec, stats, guess["alpha_sign"])
        Ye = prob.release_Y(sol["x"], pvec) / thd_e**2
        if Ye >= 1 - 1e-4:
            break          # release velocity reached: further guesses cannot lengthen the pitch
        if first_converged:
            screened = True
            break
    if best is None and last is None:
        raise PlanError(
            "stage 2: every initial guess of the swing passes the singularity of eq. (16) (link "
            f"{dyn.compliant_link} parallel to the release direction); the release configuration is too close to it",
            binding=["acos guard (16)"],
        )
    if best is None:
        sol, pvec, stats = last
        gv = np.array(sol["g"]).ravel()
        viol = violated_blocks(prob, gv) or [LOCAL_INFEASIBILITY]
        raise PlanError(
            f"stage 2 (problem (13)) failed for every initial guess (IPOPT: {sorted(set(tried))}); no swing meets the "
            f"limits for the release state of stage 1 (k = {st1.k:g}, psi = {np.degrees(st1.psi):.2f} deg)",
            binding=viol,
        )
    f, sol, pvec, stats, asign = best
    sw = swing_solution(prob, cfg, sol, pvec, stats, f, asign, y0_max, thd_e, theta_e, sigma, st1.psi, p,
                        tried=tried)
    sw.stats["screened"] = screened
    return sw


def budget(cfg, share: float) -> int:
    """IPOPT iterations for a share of `[vhc] ipopt_max_iter` (LATER_GUESS_BUDGET, PHASE2_WARM_BUDGET, ...)."""
    return max(1, int(cfg.ipopt_max_iter * share))


def phase2_solver(prob: SwingProblem, cfg, quiet: bool, warm: bool):
    """Phase 2's solver (_solve_lexicographic): warm-started from phase 1 within PHASE2_WARM_BUDGET and watched
    (_LimitWatch), or from phase 1's point alone within LATER_GUESS_BUDGET."""
    if warm:
        return prob.solver(quiet, budget(cfg, PHASE2_WARM_BUDGET), warm_start=True, watch=True)
    return prob.solver(quiet, budget(cfg, LATER_GUESS_BUDGET))


def build_rest_solvers(prob: SwingProblem, cfg, quiet: bool) -> None:
    """Build into `prob` the solvers that solve_swing uses for a swing from rest whose first guess reaches the
    release velocity: that guess's and the warm phase 2's (k_search._build_after_screens builds them while
    the first swings are solved in a child process)."""
    prob.solver(quiet, cfg.ipopt_max_iter)
    phase2_solver(prob, cfg, quiet, warm=True)


def _seed_guess(sw: SwingSolution, same_release: bool) -> dict:
    """A solution of (13) as the initial guess of another solve: of the same release state (a re-solve under
    tightened limits) or of an earlier k."""
    note = sw.stats.get("secondary", "optimised")
    return {"w0": sw.w, "lam_x": sw.lam_x, "lam_g": sw.lam_g, "alpha_sign": sw.alpha_sign, "same_release": same_release,
            "pitch_only": note != "optimised", "secondary": note}


def _solve_lexicographic(prob, solver, refine, w0, pv, pvec, lbw, ubw, Y_target, pitch_only=False):
    """(13) from a generated guess or a swing of another k, in two phases: the pitch alone (no secondary
    objective), then with it.

    A generated guess violates the torque limits by far (flatness torques of a guessed path), so the
    effort term is 1e3-1e4 times its size at any swing within the limits and IPOPT, pulled by it, ended
    in its iteration cap: at Ks 200 for every k <= 1.06 and at Ks 2000 for k = 1, where swings within
    all limits that reach the release velocity exist (phase 1 finds them in about 20 iterations). Phase 2
    adds the secondary objective from phase 1's optimum, with `refine(warm)` (its solver): first IPOPT's warm
    start from phase 1's multipliers too, within PHASE2_WARM_BUDGET of the iterations (the default plan's
    phase 2 takes 31 iterations, 0.4 s, to the same optimum as 88 from phase 1's point alone), and if that
    does not converge and the secondary term is the swing time, from the point alone within LATER_GUESS_BUDGET
    (with the effort term that attempt never converged where the warm one had not, measured 2026-12-16 on the
    test and variant configs; the second chain's phase 2 converged only so before the "extended" L-BFGS
    solves). Where neither converges or phase 2 loses pitch (the effort term at Ks 200, k = 1.06 and at
    Ks 2000, k = 1; an exact Hessian did not help), phase 1's swing is kept: it is optimal for the primary
    objective, Y_e, and deterministic.
    stats["secondary"] says which.
    """
    ok = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
    first = solve_nlp(solver, x0=w0, p=prob.pack_params({**pv, "w_sec": 0.0}), lbx=lbw, ubx=ubw, lbg=prob.lbg, ubg=prob.ubg)
    st1 = dict(solver.stats())
    if st1["return_status"] not in ok:
        return first, st1
    Y_e1 = prob.release_Y(first["x"], pvec) / Y_target
    if pitch_only:
        return prob.with_objective(first, pvec), {**st1, "secondary": "not needed (a screening swing)"}
    if Y_e1 < 1 - 1e-4:
        # short of the release velocity: maximising Y_e alone is then a well-defined optimum, and the swing
        # only serves as a candidate and a seed (the secondary term makes a plan unique once Y_e is capped)
        first = prob.with_objective(first, pvec)
        return first, {**st1, "secondary": f"not needed (Y_e/Y_target {Y_e1:.4g} < 1)"}
    # from phase 1's point alone only with the swing time as the secondary term: with the effort term that
    # attempt ran to its cap on every config where the warm one had (9 of the tests' and variants' configs,
    # 0.6-1.3 s each), with the time term it converged where the warm one had not (63 iterations)
    for warm in (True, False) if pv["sec_time"] else (True,):
        phase2 = refine(warm)
        start = {"lam_x0": first["lam_x"], "lam_g0": first["lam_g"]} if warm else {}
        second = solve_nlp(phase2, x0=first["x"], p=pvec, lbx=lbw, ubx=ubw, lbg=prob.lbg, ubg=prob.ubg, **start)
        st2 = dict(phase2.stats())
        Y_e2 = prob.release_Y(second["x"], pvec) / Y_target
        if st2["return_status"] in ok and Y_e2 >= Y_e1 - 1e-6:
            st2["iter_count"] += st1["iter_count"]
            return second, {**st2, "secondary": "optimised"}
    first = prob.with_objective(first, pvec)
    # plan.json solver.stage2.secondary: a phase 2 that converged to a shorter pitch is said so, not "not converged"
    why = "converged to a shorter pitch" if st2["return_status"] in ok else "not converged"
    return first, {**st1, "secondary": f"{why} ({st2['return_status']}, Y_e/Y_target {Y_e2:.4g}, phase 1 "
                                       f"{Y_e1:.4g}): phase-1 optimum of the pitch alone kept"}


def swing_solution(prob, cfg, sol, pvec, stats, f, asign, y0_max, thd_e, theta_e, sigma, psi, p,
                   wv=None, g_slice=slice(None), tried=None) -> SwingSolution:
    """`SwingSolution` from an IPOPT solution of (13) (`wv`, `g_slice`: the swing's part of a larger NLP)."""
    dyn = prob.dyn
    whole = wv is None          # the swing's own NLP (not part of the chained one): its multipliers are kept
    wv = np.array(sol["x"]).ravel() if wv is None else wv
    parts = prob.unpack_w(wv)
    coef = np.array(prob.coef_expr(wv, pvec))
    Ynodes = np.array(prob.diag(wv, pvec)[0]).ravel()
    E, Q = (float(x) for x in prob.EQ(wv, pvec))
    ks = float(parts["ks"][0]) * 1000
    pk = p.copy(); pk[dyn.ks_index] = ks
    gv = np.array(sol["g"]).ravel()[g_slice]
    lam = np.array(sol["lam_g"]).ravel()[g_slice]
    binding = prob.binding(gv, lam)
    if ks <= cfg.ks_min * (1 + 1e-6) or ks >= cfg.ks_max * (1 - 1e-6):
        binding.append(f"Ks bound ({ks:.1f} N m/rad)")
    return SwingSolution(
        theta0=float(parts["theta0"][0]), theta_e=theta_e, coeffs=coef, ks=ks, Y0=float(parts["y0"][0]) * thd_e**2,
        Y_target=thd_e**2, Y=Ynodes, Y_e=float(Ynodes[-1]), sigma=sigma, psi=psi, E=E, Q=Q, binding=binding,
        stats={"return_status": stats["return_status"], "iterations": int(stats["iter_count"]),
               "objective": f, "guesses": tried or [stats["return_status"]],
               "secondary": stats.get("secondary", "optimised")},
        params=pk, w=wv, alpha_sign=asign, y0_max=y0_max,
        lam_x=np.array(sol["lam_x"]).ravel() if whole else None, lam_g=lam if whole else None, grid=prob.K,
    )


def violated_blocks(problem, gv, tol=1e-6) -> list[str]:
    """The named constraint blocks of an NLP (`gnames`, `lbg`, `ubg`: the swing, onset and chained problems)
    that `gv` violates by more than tol, with the largest excess in the NLP's scaling (mostly / the limit)."""
    out, i = [], 0
    inputs = problem.dyn.plant.input_names
    for label, n in problem.gnames:
        v = np.maximum(problem.lbg[i: i + n] - gv[i: i + n], gv[i: i + n] - problem.ubg[i: i + n])
        if np.nanmax(v) > tol:
            # the torque rows are (input, point) with the inputs fastest in every NLP: the worst row's input named
            # ('torque (violated by 176, scaled)' had not said which)
            who = f" {inputs[int(np.nanargmax(v)) % len(inputs)]}" if label in ("torque", "torque rate") else ""
            out.append(f"{label}{who} (violated by {np.nanmax(v):.3g}, scaled)")
        i += n
    return out


LOCAL_INFEASIBILITY = "no single constraint violated at the last iterate (local infeasibility)"


def _initial_guesses(prob, cfg, st1, qe_full, ve_full, thd_e, theta_e, p):
    """Deterministic guesses: the release motion run backwards over durations T_b, Bezier in s.

    The coordinates start at q_e - qd_e T_b / 2 (a swing with linearly growing speed), clipped to
    the limits; the acos guard along the guess decides whether a guess is usable.
    """
    dyn, N = prob.dyn, prob.N
    s = prob.s_fine
    lim = cfg.limits
    durations = SWING_GUESS_DURATIONS[: cfg.swing_starts]
    qe_full = qe_full.copy()
    qe_full[dyn.i_m] = qe_full[dyn.i_c]    # guess: relaxed spring at release (motor = link)
    for Tb in durations:
        q0 = qe_full - ve_full * Tb / 2
        q0[dyn.i_m] = qe_full[dyn.i_c] - ve_full[dyn.i_c] * Tb / 2
        lo = np.full(dyn.npos, -np.inf); hi = np.full(dyn.npos, np.inf)
        lo[dyn.link_idx] = np.array(lim.q_min) + 0.05; hi[dyn.link_idx] = np.array(lim.q_max) - 0.05
        lo[dyn.i_m] = lim.motor_q_min + 0.05; hi[dyn.i_m] = lim.motor_q_max - 0.05
        q0 = np.clip(q0, lo, hi)
        th0 = float(dyn.theta(q0, st1.psi, p))
        if th0 >= theta_e - 1e-3:
            continue
        dth = theta_e - th0
        aN = qe_full[dyn.vhc_idx].copy()
        aN1 = aN - ve_full[dyn.vhc_idx] * dth / (N * thd_e)
        free = np.array([np.linspace(q0[i], aN1[j], N)[:-1] for j, i in enumerate(dyn.vhc_idx)])
        m_idx = dyn.vhc_names.index(dyn.compliant_motor)
        free[m_idx] = 0.0
        aN[m_idx] = 0.0
        aN1[m_idx] = 0.0
        coef = np.hstack([free, aN1[:, None], aN[:, None]])
        pk = p.copy(); pk[dyn.ks_index] = cfg.ks_init
        sig = _sigma(dyn, qe_full, st1.psi, p)
        pts = prob.mapped(prob.point, len(s))
        out = pts(s[None, :], coef, th0, theta_e, cfg.ks_init, st1.psi, sig, SPRING_TORQUE_SCALE, pk)
        # motor guess by flatness: the deflection that makes the passive row hold for the guessed
        # link path with Y = Y_target * s (constant thetadd from a turning point); Bezier least squares
        # with the release coefficients a_N, a_{N-1} kept
        qs, P1, P2 = (np.array(o) for o in out[:3])
        Yg = thd_e**2 * s
        thdd = thd_e**2 / (2 * dth)
        dfl = np.array([float(dyn.motor_from_links(qs[:, i], P1[:, i] * np.sqrt(Yg[i]), P2[:, i] * Yg[i] + P1[:, i] * thdd, pk))
                        for i in range(len(s))]) - qs[dyn.i_c]
        Dv = dfl * cfg.ks_init / SPRING_TORQUE_SCALE
        B0 = basis(N, s)
        m_end = Dv[-1]
        m_end1 = m_end - (ve_full[dyn.i_m] - ve_full[dyn.i_c]) * cfg.ks_init / SPRING_TORQUE_SCALE * dth / (N * thd_e)
        rhs = Dv - B0[:, N] * m_end - B0[:, N - 1] * m_end1
        free[m_idx] = np.linalg.lstsq(B0[:, : N - 1], rhs, rcond=None)[0]
        aN[m_idx] = m_end
        aN1[m_idx] = m_end1
        coef = np.hstack([free, aN1[:, None], aN[:, None]])
        out = pts(s[None, :], coef, th0, theta_e, cfg.ks_init, st1.psi, sig, SPRING_TORQUE_SCALE, pk)
        arg = np.array(out[3]).ravel()
        arel = np.array(out[10]).ravel()
        if np.any(np.abs(arg) > 1 - cfg.guard / 2) or not np.all(np.isfinite(arel)):
            continue
        sign = 1.0 if np.median(arel) >= 0 else -1.0
        yield {"theta0": th0, "free": free.copy(), "motor_end": aN[m_idx], "alpha_sign": sign}


def _sigma(dyn, qe_full, psi, p):
    a, R, ph = (float(x) for x in np.array(dyn.theta_sinusoid(qe_full, psi, p)).ravel())
    return 1.0 if _wrap(qe_full[dyn.i_c] - ph) >= 0 else -1.0
