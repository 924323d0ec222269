"""Baseline for `make bench`: the pitch swing as a full-state direct-collocation OCP.

This is the planner a user would write without the paper's method: the whole
state x = (q, qd, delta, ddelta) of the plant is a decision variable on a time
mesh, the dynamics xdot = f(x, u, p) of the Modelica plant (`plant.ode`, the one
source of the dynamics) are imposed by orthogonal collocation, and IPOPT looks
for the swing from rest that releases the ball with the longest pitch.

Problem (free final time T, uniform mesh of `n_intervals` intervals h = T/N):

    max  d(x(T))                                    pitch distance, eq. (2)
    s.t. x'(t) = f(x, u, p)                         collocation, Radau/Legendre, degree 3
         qd(0) = 0, f(x(0), u(0), p) = 0            held pose: at rest, spring and motors
                                                    in static equilibrium with u(0)
         q(T) = q_e                                 stage-1 release configuration
         qd(T) = s qd_e, 0 <= s <= s_max            release velocity along stage 1's
                                                    (target 'direction'; s = 1 is d_opt)
         position and velocity limits               at every mesh node AND collocation point
         heights(q) >= z_min (optional)             floor clearance, at the same points
         qd(T) + qdd(T) dt within the velocity      the tick after the release (optional)
           limits
         torque limits, |du/dt| <= torque-rate      u piecewise linear (continuous torque)
         Ks in [Ks_min, Ks_max]                     optional: free stiffness as in eq. (13)

Why these choices: limits only at mesh nodes let the compliant link overshoot
between nodes (planner-notes), so every collocation point is bounded too; a
piecewise-linear torque makes the torque-rate limit exact (a step would be an
infinite rate); the start is the held pose the robot really starts from (the
VHC planner starts there as well, through its charging segment).

Scaling: each state by its limit (positions by 1 rad, velocities by their
velocity limit), torques by their torque limit, T by its initial guess, Ks in
thousands; each collocation equation is divided by its state's scale.

Build: the equations of one mesh interval are one CasADi SX function, mapped over
the mesh on MX decision variables, so that the derivatives IPOPT needs are built
for one interval only (expanding the whole mesh to SX cost 2-10x more to build).

Inputs/outputs of the public API:
    BaselineLimits     bounds by plant variable name (state, input), torque rates
    ReleaseTarget      q_e, qd_e by plant state name (optionally the motor velocity)
    CollocationOptions mesh, scheme, guess, IPOPT settings
    solve_baseline(plant, limits, target, options, params) -> BaselineSolution
        with timing (build, solve), IPOPT status, the trajectory, `sample(rate)`
        (collocation polynomial at e.g. 1 kHz), `simulate()` (feed-forward
        forward simulation of plant.ode with the planned torques, scipy solve_ivp)
        and `collocation_residual()`.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
from scipy.integrate import solve_ivp

from atomicdir import sigterm_as_interrupt
from model.ballistics import pitch_distance

from .nlp import solve_nlp


class BaselineError(RuntimeError):
    """Bad input to the baseline OCP (unknown variable name, empty bound, ...)."""


# --- inputs -------------------------------------------------------------------
@dataclass(frozen=True)
class BaselineLimits:
    """Limits by plant variable name.

    state_bounds:  {state name: (lo, hi)} for positions and velocities, e.g.
                   {'q[1]': (-0.52, 3.67), 'dq[3]': (-3.2, 3.2), 'wrist.ddelta': (-3.2, 3.2)};
                   a state without an entry is unbounded.
    torque_bounds: {input name: (lo, hi)} in N.m, one per plant input.
    torque_rate:   {input name: max |du/dt|} in N.m/s; an input without an entry has no rate limit.
    ks_bounds:     (lo, hi) of the spring stiffness when it is a decision variable.
    heights, z_min: optional floor clearance, the VHC planner's `height z_min`: `heights` is a
                   CasADi Function (q in plant.positions order, p) -> heights of the points that must
                   stay at or above z_min (m), e.g. ChainDynamics.heights (tool point, moving joints).
    after_release_dt: optional control period (s): the velocity bounds hold also one period after the
                   release, v_e + a_e dt (the controller holds its last command for that tick and the arm
                   keeps its release acceleration; the VHC planner's `[release] limit_after_release`).
    """

    state_bounds: dict[str, tuple[float, float]]
    torque_bounds: dict[str, tuple[float, float]]
    torque_rate: dict[str, float] = field(default_factory=dict)
    ks_bounds: tuple[float, float] | None = None
    heights: ca.Function | None = None
    z_min: float | None = None
    after_release_dt: float | None = None


@dataclass(frozen=True)
class ReleaseTarget:
    """Stage-1 release state: q_e and qd_e by plant position / velocity name.

    motor_velocity: optional {velocity state name of a motor: value} to match as well
    (scaled by the same s as qd_e).
    """

    q_e: dict[str, float]
    qd_e: dict[str, float]
    motor_velocity: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class CollocationOptions:
    """Discretisation and solver settings.

    n_intervals: mesh intervals N (uniform in time, h = T / N).
    degree, scheme: collocation polynomial degree and points ('radau' or 'legendre').
    target: 'direction' (qd(T) = s qd_e) or 'configuration' (qd(T) free within limits).
    speed_max: s_max, the largest release speed as a fraction of stage 1's (target 'direction'). The limits
        stop s at 1 anyway; the benchmark's equal-speed run sets 1 - [release] velocity_margin, the release
        speed the VHC planner aims at, so that both plans release at the same speed.
    T_guess, T_bounds: swing duration guess and bounds (s).
    ks: None keeps the plant's Ks (or the `params` override); 'free' optimises it within limits.ks_bounds.
    stiffness_param: plant parameter name of the spring (for ks='free').
    gravity_param: plant parameter name of gravity, for eq. (2) (the planner's [plant] gravity_parameter).
    time_weight: weight of T / T_guess added to -d: among the swings of (nearly) equal
        pitch prefer the shortest (the pitch alone leaves the swing undetermined).
    regularisation: weight of the mean squared scaled torque rate added to -d (smooths
        the torques; long swings lower it, hence the time weight).
    ipopt: extra IPOPT options (e.g. {'max_iter': 500, 'max_wall_time': 60}).
    """

    n_intervals: int = 40
    degree: int = 3
    scheme: str = "radau"
    target: str = "direction"
    speed_max: float = 2.0
    T_guess: float = 0.6
    T_bounds: tuple[float, float] = (0.05, 5.0)
    ks: str | None = None
    stiffness_param: str = "wrist.Ks"
    gravity_param: str = "g"
    time_weight: float = 1e-4
    regularisation: float = 1e-6
    print_level: int = 0
    ipopt: dict = field(default_factory=dict)


# --- eq. (2), from model.ballistics ---------------------------------------------
def _plant_distance(plant, x, u, p, gravity_param: str = "g"):
    """d of eq. (2) from the plant's own ball outputs x, z, xd, zd (no second copy of the kinematics)."""
    y = plant.output(x, u, p)
    names = plant.output_names
    try:
        bx, bz, bxd, bzd = (y[names.index(n)] for n in ("x", "z", "xd", "zd"))
    except ValueError as exc:
        raise BaselineError(f"plant {plant.name} lacks the ball outputs x, z, xd, zd (has {names})") from exc
    if gravity_param not in plant.parameter_names:
        raise BaselineError(f"plant {plant.name} has no gravity parameter '{gravity_param}' "
                            f"(CollocationOptions.gravity_param)")
    g = p[plant.parameter_names.index(gravity_param)]
    return pitch_distance(bx, bz, bxd, bzd, g)


# --- collocation coefficients ---------------------------------------------------
def collocation_coefficients(degree: int, scheme: str):
    """Points tau_0 = 0, tau_1..tau_d, and matrices C (derivatives), D (end values) of the Lagrange basis."""
    if scheme not in ("radau", "legendre"):
        raise BaselineError(f"collocation scheme '{scheme}': expected 'radau' or 'legendre'")
    tau = np.append(0.0, ca.collocation_points(degree, scheme))
    C = np.zeros((degree + 1, degree + 1))
    D = np.zeros(degree + 1)
    for j in range(degree + 1):
        basis = np.poly1d([1.0])
        for r in range(degree + 1):
            if r != j:
                basis *= np.poly1d([1.0, -tau[r]]) / (tau[j] - tau[r])
        D[j] = basis(1.0)
        dbasis = np.polyder(basis)
        for r in range(degree + 1):
            C[j, r] = dbasis(tau[r])
    return tau, C, D


def lagrange_matrix(tau: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Values L[i, j] of the Lagrange basis j over the points `tau` at the local times s[i] in [0, 1]."""
    L = np.ones((len(s), len(tau)))
    for j in range(len(tau)):
        for r in range(len(tau)):
            if r != j:
                L[:, j] *= (s - tau[r]) / (tau[j] - tau[r])
    return L


# --- the solution ---------------------------------------------------------------
@dataclass
class BaselineSolution:
    """Result of `solve_baseline`.

    t_nodes (N+1,), x_nodes (N+1, nx): mesh nodes; x_colloc (N, d+1, nx) the state at
    tau_0..tau_d of each interval; u_nodes (N+1, nu) torques (linear in between).
    """

    plant: object
    params: np.ndarray
    options: CollocationOptions
    tau: np.ndarray
    T: float
    Ks: float
    t_nodes: np.ndarray
    x_nodes: np.ndarray
    x_colloc: np.ndarray
    u_nodes: np.ndarray
    distance: float
    scale_s: float | None
    success: bool
    status: str
    iterations: int
    build_time: float
    solve_time: float
    n_variables: int
    n_constraints: int

    @property
    def wall_time(self) -> float:
        return self.build_time + self.solve_time

    def torque(self, t):
        """Planned torques (piecewise linear) at times t, shape (len(t), nu)."""
        t = np.atleast_1d(t)
        return np.stack([np.interp(t, self.t_nodes, self.u_nodes[:, i]) for i in range(self.u_nodes.shape[1])], 1)

    def sample(self, rate: float = 1000.0):
        """The collocation polynomial at `rate` Hz, plus the release instant T as the last sample.

        Returns t, x (len, nx), u (len, nu), du/dt (len, nu; the slope of the interval).
        """
        n = self.options.n_intervals
        h = self.T / n
        t = np.arange(0.0, self.T, 1.0 / rate)
        t = np.append(t[t < self.T - 1e-9], self.T)
        k = np.minimum((t / h).astype(int), n - 1)
        s = t / h - k
        L = lagrange_matrix(self.tau, s)
        x = np.einsum("ij,ijk->ik", L, self.x_colloc[k])
        du = (self.u_nodes[k + 1] - self.u_nodes[k]) / h
        return t, x, self.torque(t), du

    def simulate(self, rtol: float = 1e-10, atol: float = 1e-10, t_eval=None):
        """Feed-forward forward simulation of plant.ode from x(0) with the planned torques.

        Integrated interval by interval (the torque is smooth inside each) with scipy's
        DOP853; returns (t, x (len(t), nx)) at the mesh nodes, or at `t_eval` if given.
        """
        return simulate_feedforward(self.plant, self.params, self.t_nodes, self.u_nodes, self.x_nodes[0], rtol, atol, t_eval)

    def collocation_residual(self) -> float:
        """Max |sum_r C[r,j] x_r - h f(x_j, u_j)| / (h * state scale) over all intervals and points.

        Recomputed in double precision from the returned solution (not IPOPT's own figure).
        """
        f = self.plant.ode
        n, d = self.options.n_intervals, self.options.degree
        _, C, D = collocation_coefficients(d, self.options.scheme)
        h = self.T / n
        worst = 0.0
        for k in range(n):
            Xk = self.x_colloc[k]
            for j in range(1, d + 1):
                u = self.u_nodes[k] + self.tau[j] * (self.u_nodes[k + 1] - self.u_nodes[k])
                lhs = C[:, j] @ Xk
                rhs = h * np.array(f(Xk[j], u, self.params)).ravel()
                worst = max(worst, float(np.max(np.abs(lhs - rhs)) / h))
            worst = max(worst, float(np.max(np.abs(D @ Xk - self.x_nodes[k + 1]))))
        return worst


def simulate_feedforward(plant, params, t_nodes, u_nodes, x0, rtol=1e-10, atol=1e-10, t_eval=None):
    """Integrate plant.ode from x0 with torques linear between (t_nodes, u_nodes).

    Returns (t, x) at t_nodes, or at the sorted times `t_eval` within [t_nodes[0], t_nodes[-1]]
    (dense output of each interval). Raises BaselineError if the integration fails.
    """
    f = plant.ode
    t_nodes = np.asarray(t_nodes, float)
    x = np.asarray(x0, float)
    at_nodes = [x]
    t_out = t_nodes if t_eval is None else np.asarray(t_eval, float)
    x_out = np.zeros((len(t_out), len(x)))
    for k in range(len(t_nodes) - 1):
        t0, t1 = t_nodes[k], t_nodes[k + 1]
        u0, u1 = np.asarray(u_nodes[k], float), np.asarray(u_nodes[k + 1], float)

        def rhs(t, x, t0=t0, t1=t1, u0=u0, u1=u1):
            return np.array(f(x, u0 + (t - t0) / (t1 - t0) * (u1 - u0), params)).ravel()

        sol = solve_ivp(rhs, (t0, t1), x, method="DOP853", rtol=rtol, atol=atol, dense_output=t_eval is not None)
        if not sol.success:
            raise BaselineError(f"forward simulation failed at t = {t0:.4f} s: {sol.message}")
        if t_eval is not None:
            last = k == len(t_nodes) - 2
            sel = (t_out >= t0) & ((t_out <= t1) if last else (t_out < t1))
            if np.any(sel):
                x_out[sel] = sol.sol(t_out[sel]).T
        x = sol.y[:, -1]
        at_nodes.append(x)
    if t_eval is None:
        return t_nodes, np.array(at_nodes)
    return t_out, x_out


# --- building and solving ---------------------------------------------------------
def _bounds_vector(names, bounds, what):
    lo = np.full(len(names), -np.inf)
    hi = np.full(len(names), np.inf)
    for key, (a, b) in bounds.items():
        if key not in names:
            raise BaselineError(f"{what} bound on '{key}': the plant has no such variable (has {names})")
        if not a < b:
            raise BaselineError(f"{what} bound on '{key}' is empty: [{a}, {b}]")
        i = names.index(key)
        lo[i], hi[i] = a, b
    return lo, hi


def _initial_guess(plant, params, target, x_lo, x_hi, u_lo, u_hi, t_grid, T):
    """A user's obvious guess: joint velocities ramp linearly from 0 to qd_e, torques by least-squares inverse dynamics.

    Positions q(t) = q_e - qd_e (T^2 - t^2) / (2T), clipped to the limits;
    motors follow their links (the spring relaxed).
    """
    names = plant.state_names
    nx = len(names)
    pos = [names.index(n) for n in plant.positions]
    vel = [names.index(n) for n in plant.velocities]
    q_e = np.zeros(len(pos))
    qd_e = np.zeros(len(pos))
    for k, (ip, iv) in enumerate(zip(pos, vel)):
        q_e[k] = target.q_e.get(names[ip], np.nan)
        qd_e[k] = target.qd_e.get(names[iv], target.motor_velocity.get(names[iv], np.nan))
    # a motor without a target follows the link its spring drives (the last free link)
    linked = [k for k in range(len(pos)) if np.isnan(q_e[k])]
    for k in linked:
        q_e[k] = q_e[len(pos) - len(linked) - 1]
        qd_e[k] = qd_e[len(pos) - len(linked) - 1] if np.isnan(qd_e[k]) else qd_e[k]
    X = np.zeros((len(t_grid), nx))
    for i, t in enumerate(t_grid):
        X[i, pos] = q_e - qd_e * (T**2 - t**2) / (2 * T)
        X[i, vel] = qd_e * t / T
    X = np.clip(X, np.where(np.isfinite(x_lo), x_lo, -1e9), np.where(np.isfinite(x_hi), x_hi, 1e9))
    qdd = qd_e / T
    U = np.zeros((len(t_grid), len(plant.input_names)))
    for i in range(len(t_grid)):
        r0 = np.array(plant.residual(X[i, pos], X[i, vel], qdd, np.zeros(U.shape[1]), params)).ravel()
        U[i] = np.linalg.lstsq(_input_matrix(plant, X[i, pos], X[i, vel], qdd, params), r0, rcond=None)[0]
    U = np.clip(U, u_lo, u_hi)
    return X, U


_INPUT_MATRIX: dict[str, ca.Function] = {}


def _input_matrix(plant, q, qd, qdd, params):
    """Input matrix S = -dr/du of the second-order residual r = r0 - S u (model/plant.py), cached per plant."""
    if plant.name not in _INPUT_MATRIX:
        q_s = ca.SX.sym("q", len(plant.positions))
        v_s = ca.SX.sym("v", len(plant.positions))
        a_s = ca.SX.sym("a", len(plant.positions))
        u_s = ca.SX.sym("u", len(plant.input_names))
        p_s = ca.SX.sym("p", len(plant.parameters))
        r = plant.residual(q_s, v_s, a_s, u_s, p_s)
        _INPUT_MATRIX[plant.name] = ca.Function("S", [q_s, v_s, a_s, p_s], [-ca.jacobian(r, u_s)])
    return np.array(_INPUT_MATRIX[plant.name](q, qd, qdd, params))


@dataclass
class _Mesh:
    """The transcription's layout and scaling, from the checked inputs (`_mesh`): what the constraint, bound
    and guess builders below share."""

    names: list[str]                # plant states, in plant.x order
    unames: list[str]               # plant inputs
    N: int                          # mesh intervals
    d: int                          # collocation degree
    tau: np.ndarray                 # collocation points in [0, 1], tau[0] = 0
    C: np.ndarray                   # derivative matrix of the interval's Lagrange basis
    D: np.ndarray                   # the basis at tau = 1 (continuity)
    x_lo: np.ndarray
    x_hi: np.ndarray
    u_lo: np.ndarray
    u_hi: np.ndarray
    rate: np.ndarray                # |du/dt| limits, inf where none
    pos: list[int]                  # indices of positions / velocities in the state
    vel: list[int]
    ks_index: int | None            # the stiffness among the plant parameters
    free_ks: bool
    x_scale: np.ndarray             # positions by 1 rad, velocities by their limit
    u_scale: np.ndarray             # torques by their limit
    T_scale: float                  # T by its guess

    @property
    def nx(self) -> int:
        return len(self.names)

    @property
    def nu(self) -> int:
        return len(self.unames)


def _mesh(plant, limits: BaselineLimits, target: ReleaseTarget, options: CollocationOptions) -> _Mesh:
    """The inputs checked (BaselineError naming the variable, bound or option at fault) and laid out."""
    names = plant.state_names
    unames = plant.input_names
    nu = len(unames)
    N, d = int(options.n_intervals), int(options.degree)
    if N < 1 or d < 1:
        raise BaselineError(f"collocation mesh: n_intervals = {N} and degree = {d} must be >= 1")
    if options.target not in ("direction", "configuration"):
        raise BaselineError(f"collocation target '{options.target}': expected 'direction' or 'configuration'")
    if not options.speed_max > 0.5:     # the initial guess releases at half of stage 1's speed
        raise BaselineError(f"collocation speed_max {options.speed_max}: must be above 0.5 (a fraction of stage 1's "
                            "release speed)")
    tau, C, D = collocation_coefficients(d, options.scheme)

    x_lo, x_hi = _bounds_vector(names, limits.state_bounds, "state")
    u_lo, u_hi = _bounds_vector(unames, limits.torque_bounds, "torque")
    if not (np.all(np.isfinite(u_lo)) and np.all(np.isfinite(u_hi))):
        raise BaselineError(f"torque bounds: every input needs one (inputs {unames}, given {list(limits.torque_bounds)})")
    rate = np.full(nu, np.inf)
    for key, r in limits.torque_rate.items():
        if key not in unames:
            raise BaselineError(f"torque-rate limit on '{key}': the plant has no such input (has {unames})")
        if not r > 0:
            raise BaselineError(f"torque-rate limit on '{key}' must be positive, got {r}")
        rate[unames.index(key)] = r
    pos = [names.index(n) for n in plant.positions]
    vel = [names.index(n) for n in plant.velocities]
    if limits.heights is not None:
        if limits.z_min is None or not np.isfinite(limits.z_min):
            raise BaselineError(f"floor clearance: heights given but z_min = {limits.z_min} (a finite height in m)")
        if limits.heights.n_in() != 2 or limits.heights.size1_in(0) != len(pos):
            raise BaselineError(f"floor clearance: heights must map (q of {len(pos)} positions, p) to heights, "
                                f"got a function of {limits.heights.n_in()} inputs")
    if limits.after_release_dt is not None and not limits.after_release_dt > 0:
        raise BaselineError(f"after_release_dt = {limits.after_release_dt}: a control period in s must be > 0")
    for key in list(target.q_e) + list(target.qd_e) + list(target.motor_velocity):
        if key not in names:
            raise BaselineError(f"release target '{key}': the plant has no such state (has {names})")

    x_scale = np.ones(len(names))
    for i in vel:
        if np.isfinite(x_hi[i]):
            x_scale[i] = max(abs(x_lo[i]), abs(x_hi[i]))

    # Ks: fixed (from params) or a decision variable
    ks_index = plant.parameter_names.index(options.stiffness_param) if options.stiffness_param in plant.parameter_names else None
    if options.ks not in (None, "free"):
        raise BaselineError(f"collocation option ks = '{options.ks}': expected None or 'free'")
    free_ks = options.ks == "free"
    if free_ks and (ks_index is None or limits.ks_bounds is None):
        raise BaselineError(f"ks = 'free' needs plant parameter '{options.stiffness_param}' and limits.ks_bounds")
    return _Mesh(names=names, unames=unames, N=N, d=d, tau=tau, C=C, D=D, x_lo=x_lo, x_hi=x_hi, u_lo=u_lo, u_hi=u_hi,
                 rate=rate, pos=pos, vel=vel, ks_index=ks_index, free_ks=free_ks, x_scale=x_scale,
                 u_scale=np.maximum(np.abs(u_lo), np.abs(u_hi)), T_scale=options.T_guess)


def _transcription(plant, m: _Mesh, limits: BaselineLimits, target: ReleaseTarget, options: CollocationOptions,
                   p_num: np.ndarray):
    """The decision vector w (scaled), the objective and the constraints g with their bounds (g_lo, g_hi
    lists of arrays, in the order of g).

    w: the states at tau_0..tau_d of every interval as the columns of an (nx, N(d+1)) matrix, the release
    state x_N, the torques (nu, N+1), T, s, Ks. The collocation equations of one interval are one SX
    function mapped over the mesh: CasADi then differentiates one small function instead of the whole
    expanded graph, which keeps building the NLP (derivatives for IPOPT) cheap on fine meshes."""
    N, d, nx, nu = m.N, m.d, m.nx, m.nu
    C, D, tau, T_scale = m.C, m.D, m.tau, m.T_scale
    nXc = N * (d + 1) * nx
    nw = nXc + nx + (N + 1) * nu + 3
    w = ca.MX.sym("w", nw)
    Xc = ca.reshape(w[:nXc], nx, N * (d + 1))
    XN = w[nXc:nXc + nx]
    Um = ca.reshape(w[nXc + nx:nXc + nx + (N + 1) * nu], nu, N + 1)
    Ts, ss, Ks_s = w[nw - 3], w[nw - 2], w[nw - 1]
    xs_dm, us_dm = ca.DM(m.x_scale), ca.DM(m.u_scale)

    def with_ks(p_base, ks_scaled):
        if not m.free_ks:
            return p_base
        return ca.vertcat(p_base[:m.ks_index], 1000.0 * ks_scaled, p_base[m.ks_index + 1:])

    f = plant.ode
    fin = [i for i in range(nu) if np.isfinite(m.rate[i])]
    # one interval: scaled states (nx, d+1), scaled torques at both ends, T and Ks (scaled)
    xk = ca.SX.sym("xk", nx, d + 1)
    u0 = ca.SX.sym("u0", nu)
    u1 = ca.SX.sym("u1", nu)
    Tk = ca.SX.sym("T")
    Kk = ca.SX.sym("Ks")
    pk = with_ks(ca.SX(ca.DM(p_num)), Kk)
    hk = T_scale * Tk / N
    Xk = [xs_dm * xk[:, r] for r in range(d + 1)]
    U0, U1 = us_dm * u0, us_dm * u1
    coll = []
    for j in range(1, d + 1):
        xp = sum(C[r, j] * Xk[r] for r in range(d + 1))
        coll.append((xp - hk * f(Xk[j], U0 + tau[j] * (U1 - U0), pk)) / (xs_dm * T_scale / N))
    x_end = sum(D[r] * Xk[r] for r in range(d + 1)) / xs_dm
    du = (U1 - U0) / hk  # torque rate on the interval
    g_rate = ca.vertcat(*[du[i] / m.rate[i] for i in fin]) if fin else ca.SX(0, 1)
    reg_k = ca.sumsqr(du * T_scale / us_dm) / N
    interval = ca.Function("interval", [xk, u0, u1, Tk, Kk], [ca.vertcat(*coll), x_end, g_rate, reg_k])
    G_coll, X_end_s, G_rate, R = interval.map(N)(Xc, Um[:, :N], Um[:, 1:], Ts, Ks_s)

    starts = ca.horzcat(Xc[:, [(d + 1) * k for k in range(1, N)]], XN) if N > 1 else XN
    g = [ca.vec(G_coll), ca.vec(X_end_s - starts), ca.vec(G_rate)]
    g_lo = [np.zeros(nx * d * N), np.zeros(nx * N), -np.ones(len(fin) * N)]
    g_hi = [np.zeros(nx * d * N), np.zeros(nx * N), np.ones(len(fin) * N)]

    p_sym = with_ks(ca.MX(ca.DM(p_num)), Ks_s)
    if limits.heights is not None:
        # floor clearance at every collocation point and the release (the VHC planner checks it along its path;
        # without it the baseline's swing at a release angle of 45 deg passed 35 mm below z_min)
        Q_all = ca.horzcat(Xc, XN)[m.pos, :] * ca.repmat(ca.DM(m.x_scale[m.pos]), 1, N * (d + 1) + 1)
        H = limits.heights.map(N * (d + 1) + 1)(Q_all, p_sym)
        g.append(ca.vec(H) - limits.z_min)
        g_lo.append(np.zeros(H.numel()))
        g_hi.append(np.full(H.numel(), np.inf))
    # held pose at t = 0: zero velocity (bounds below) and static equilibrium (all accelerations zero)
    acc0 = f(xs_dm * Xc[:, 0], us_dm * Um[:, 0], p_sym)
    g.append(ca.vertcat(*[acc0[i] / m.x_scale[i] for i in m.vel]))
    g_lo.append(np.zeros(len(m.vel)))
    g_hi.append(np.zeros(len(m.vel)))
    # release target: velocity along stage 1's
    X_end = xs_dm * XN
    if options.target == "direction":
        items = list(target.qd_e.items()) + list(target.motor_velocity.items())
        g.append(ca.vertcat(*[(X_end[m.names.index(key)] - ss * val) / m.x_scale[m.names.index(key)]
                              for key, val in items]))
        g_lo.append(np.zeros(len(items)))
        g_hi.append(np.zeros(len(items)))

    if limits.after_release_dt is not None:
        # one control period after the release the arm still accelerates as at the release
        xdot_e = f(X_end, us_dm * Um[:, N], p_sym)
        bounded = [i for i in m.vel if np.isfinite(m.x_lo[i]) and np.isfinite(m.x_hi[i])]
        g.append(ca.vertcat(*[(X_end[i] + limits.after_release_dt * xdot_e[i]) / m.x_scale[i] for i in bounded]))
        g_lo.append(np.array([m.x_lo[i] / m.x_scale[i] for i in bounded]))
        g_hi.append(np.array([m.x_hi[i] / m.x_scale[i] for i in bounded]))

    dist = _plant_distance(plant, X_end, us_dm * Um[:, N], p_sym, options.gravity_param)
    objective = -dist + options.time_weight * Ts + options.regularisation * ca.sum2(R)
    return w, objective, g, g_lo, g_hi


def _variable_bounds(m: _Mesh, limits: BaselineLimits, target: ReleaseTarget, options: CollocationOptions,
                     p_num: np.ndarray):
    """(lbw, ubw) of the scaled decision vector: the limits at every mesh node and collocation point, the
    held start at rest, q(T) = q_e, T within T_bounds, 0 <= s <= s_max, Ks within its bounds or fixed."""
    xb_lo, xb_hi = m.x_lo / m.x_scale, m.x_hi / m.x_scale
    lbw, ubw = [], []
    for k in range(m.N):
        for j in range(m.d + 1):
            lo, hi = xb_lo.copy(), xb_hi.copy()
            if k == 0 and j == 0:
                lo[m.vel] = 0.0
                hi[m.vel] = 0.0
            lbw.append(lo)
            ubw.append(hi)
    lo, hi = xb_lo.copy(), xb_hi.copy()
    for key, val in target.q_e.items():
        i = m.names.index(key)
        lo[i] = hi[i] = val / m.x_scale[i]
    lbw.append(lo)
    ubw.append(hi)
    for _ in range(m.N + 1):
        lbw.append(m.u_lo / m.u_scale)
        ubw.append(m.u_hi / m.u_scale)
    lbw.append([options.T_bounds[0] / m.T_scale])
    ubw.append([options.T_bounds[1] / m.T_scale])
    if options.target == "direction":
        lbw.append([0.0])
        ubw.append([options.speed_max])
    else:
        lbw.append([0.0])
        ubw.append([0.0])
    if m.free_ks:
        lbw.append([limits.ks_bounds[0] / 1000.0])
        ubw.append([limits.ks_bounds[1] / 1000.0])
    else:
        ks0 = p_num[m.ks_index] / 1000.0 if m.ks_index is not None else 0.0
        lbw.append([ks0])
        ubw.append([ks0])
    return np.concatenate([np.ravel(a) for a in lbw]), np.concatenate([np.ravel(a) for a in ubw])


def _initial_point(plant, m: _Mesh, limits: BaselineLimits, target: ReleaseTarget, options: CollocationOptions,
                   p_num: np.ndarray, lbw: np.ndarray, ubw: np.ndarray) -> np.ndarray:
    """The scaled initial guess (`_initial_guess` on the collocation points), clipped to the bounds."""
    N, d, tau = m.N, m.d, m.tau
    t_all = np.array([(k + tau[j]) / N * options.T_guess for k in range(N) for j in range(d + 1)] + [options.T_guess])
    Xg, Ug_all = _initial_guess(plant, p_num.copy(), target, m.x_lo, m.x_hi, m.u_lo, m.u_hi, t_all, options.T_guess)
    t_nodes_guess = np.linspace(0, options.T_guess, N + 1)
    Ug = np.stack([np.interp(t_nodes_guess, t_all, Ug_all[:, i]) for i in range(m.nu)], 1)
    ks_guess = (p_num[m.ks_index] / 1000.0) if m.ks_index is not None else 0.0
    if m.free_ks:
        ks_guess = float(np.clip(ks_guess, limits.ks_bounds[0] / 1000.0, limits.ks_bounds[1] / 1000.0))
    w0 = np.concatenate([(Xg / m.x_scale).ravel(), (Ug / m.u_scale).ravel(),
                         [1.0, 0.5 if options.target == "direction" else 0.0, ks_guess]])
    return np.clip(w0, lbw, ubw)


def solve_baseline(plant, limits: BaselineLimits, target: ReleaseTarget, options: CollocationOptions = CollocationOptions(),
                   params: np.ndarray | None = None) -> BaselineSolution:
    """Build and solve the direct-collocation OCP described in the module docstring.

    `params` is the plant parameter vector (default: plant.parameter_vector()). Raises
    BaselineError on malformed input; an IPOPT failure is reported in the solution
    (success=False, status) so that a benchmark can print it.
    """
    t_build = time.perf_counter()
    p_num = plant.parameter_vector() if params is None else np.asarray(params, float)
    m = _mesh(plant, limits, target, options)
    w, objective, g, g_lo, g_hi = _transcription(plant, m, limits, target, options, p_num)
    lbw, ubw = _variable_bounds(m, limits, target, options, p_num)
    w0 = _initial_point(plant, m, limits, target, options, p_num, lbw, ubw)

    nlp = {"x": w, "f": objective, "g": ca.vertcat(*g)}
    ipopt_opts = {"print_level": options.print_level, "sb": "yes", "max_iter": 3000, "tol": 1e-6,
                  "acceptable_tol": 1e-6, "constr_viol_tol": 1e-7, "acceptable_constr_viol_tol": 1e-6,
                  "mu_strategy": "adaptive"}
    ipopt_opts.update(options.ipopt)
    solver = ca.nlpsol("baseline_collocation", "ipopt", nlp,
                       {"ipopt": ipopt_opts, "print_time": False, "error_on_fail": False})
    lbg = np.concatenate(g_lo)
    ubg = np.concatenate(g_hi)
    build_time = time.perf_counter() - t_build

    t_solve = time.perf_counter()
    # through solve_nlp, so that a Ctrl-C or kill during its seconds of IPOPT stops `make bench` at once
    with sigterm_as_interrupt():
        res = solve_nlp(solver, x0=w0, lbx=lbw, ubx=ubw, lbg=lbg, ubg=ubg)
    solve_time = time.perf_counter() - t_solve
    stats = solver.stats()

    N, d, nx, nu = m.N, m.d, m.nx, m.nu
    wv = np.array(res["x"]).ravel()
    nX = N * (d + 1) * nx
    Xc = wv[:nX].reshape(N, d + 1, nx) * m.x_scale
    XNv = wv[nX:nX + nx] * m.x_scale
    Uv = wv[nX + nx:nX + nx + (N + 1) * nu].reshape(N + 1, nu) * m.u_scale
    Tv = float(wv[-3] * m.T_scale)
    sv = float(wv[-2])
    Ksv = float(wv[-1] * 1000.0)
    params_out = p_num.copy()
    if m.ks_index is not None:
        params_out[m.ks_index] = Ksv
    x_nodes = np.vstack([Xc[:, 0, :], XNv])
    dist_val = float(_plant_distance(plant, XNv, Uv[-1], params_out, options.gravity_param))
    return BaselineSolution(
        plant=plant, params=params_out, options=options, tau=m.tau, T=Tv, Ks=Ksv,
        t_nodes=np.linspace(0.0, Tv, N + 1), x_nodes=x_nodes, x_colloc=Xc, u_nodes=Uv,
        distance=dist_val, scale_s=sv if options.target == "direction" else None,
        success=bool(stats["success"]), status=str(stats["return_status"]), iterations=int(stats["iter_count"]),
        build_time=build_time, solve_time=solve_time, n_variables=int(w.numel()), n_constraints=int(lbg.size),
    )
