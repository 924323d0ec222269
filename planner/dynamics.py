"""The chain's dynamics as the planner needs them, derived from the one plant (`model.load_plant`).

Inputs: a `model.Plant` (second-order residual r(q, qd, qdd, u, p) = 0 and outputs
x, z, xd, zd of the ball holder) and the name of the compliant joint's stiffness
parameter. Nothing here knows how many joints the chain has.

Outputs (`ChainDynamics`): the partition of the generalised coordinates of eq. (6)
into link angles and motor angles, the compliant link angle q_c and its motor delta_c,
the input-matrix annihilator B of eq. (9), and CasADi functions

- M̄(q, p) = dr/dqdd, the bias c(q, v, p) = C̄(q, v) v = r(q, v, 0, 0) - r(q, 0, 0, 0)
  and g(q, p) = Ḡ + K̄ = r(q, 0, 0, 0) (eq. (6));
- inverse dynamics u = S^+ r(q, qd, qdd, 0, p), S = -dr/du (eq. (8c)-(8f));
- the passive row B^T r, which does not contain u (eq. (8a));
- the ball-holder kinematics x, z, xd, zd of the plant's outputs (eq. (3), (15)), and the
  joint positions derived from them (for Fig. 3 and the height path constraint z >= z_min);
- the path variable theta(q) of eq. (16) and its sinusoidal dependence on q_c,
  theta = a(q_o) + R(q_o) cos(q_c - phi(q_o)), q_o the other coordinates,
  used to solve q_c from theta by acos (section IV.A).

Assumptions, checked at construction (violations raise `PlanError`): exactly one
passive row (m = 1, as in eq. (9)); a constant input matrix; r quadratic in the
velocities (friction zero, as the paper assumes); the passive row affine in the
motor angle and free of motor velocity/acceleration (a linear spring, eq. (5)); and
the SI units the planner computes in, declared by the ball-holder outputs, the
coordinates and the inputs (`_check_si_units`, with model/units.py).
"""
from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np
import scipy.linalg

from model.kinematics import link_positions

from .errors import PlanError


@dataclass
class ChainDynamics:
    plant: object
    stiffness_parameter: str
    link_names: list[str]        # positions that the kinematics depend on (q_1..q_n)
    motor_names: list[str]       # positions the kinematics do not see (delta)
    compliant_link: str          # q_c: solved from eq. (16)
    compliant_motor: str         # delta_c
    vhc_names: list[str]         # coordinates with a Bezier VHC (eq. (17)), plant position order minus q_c
    B: np.ndarray                # annihilator of S (eq. (9)), shape (npos,)
    S_pinv: np.ndarray           # pseudo-inverse of S = -dr/du

    def __post_init__(self):
        pl = self.plant
        self.npos = len(pl.positions)
        self.nu = len(pl.input_names)
        self.pos_index = {n: i for i, n in enumerate(pl.positions)}
        self.i_c = self.pos_index[self.compliant_link]
        self.i_m = self.pos_index[self.compliant_motor]
        self.link_idx = [self.pos_index[n] for n in self.link_names]
        self.vhc_idx = [self.pos_index[n] for n in self.vhc_names]
        self.ks_index = pl.parameter_names.index(self.stiffness_parameter)
        q = ca.SX.sym("q", self.npos)
        v = ca.SX.sym("v", self.npos)
        a = ca.SX.sym("a", self.npos)
        p = ca.SX.sym("p", pl.p.numel())
        zu = ca.DM.zeros(self.nu)
        z = ca.DM.zeros(self.npos)
        r_full = pl.residual(q, v, a, zu, p)
        g = pl.residual(q, z, z, zu, p)
        self.mass = ca.Function("M", [q, p], [ca.jacobian(r_full, a)])
        self.gravity_spring = ca.Function("GK", [q, p], [g])                          # Ḡ + K̄
        self.bias = ca.Function("Cv", [q, v, p], [pl.residual(q, v, z, zu, p) - g])   # C̄(q, v) v
        self.inverse_dynamics = ca.Function("tau", [q, v, a, p], [ca.mtimes(ca.DM(self.S_pinv), r_full)])
        self.passive_row = ca.Function("Br", [q, v, a, p], [ca.dot(ca.DM(self.B), r_full)])
        # kinematics of the ball holder from the plant outputs (eq. (3), (15))
        names = pl.output_names
        for o in ("x", "z", "xd", "zd"):
            if o not in names:
                raise PlanError(f"plant {pl.name} has no output '{o}' (needed for the ball-holder kinematics of eq. (15))")
        xs = ca.SX.zeros(pl.x.numel())
        for i, n in enumerate(pl.positions):
            xs[pl.state_index(n)] = q[i]
            xs[pl.state_index(pl.velocities[i])] = v[i]
        y = pl.output(xs, ca.DM.zeros(self.nu), p)
        kin = ca.vertcat(*[y[names.index(o)] for o in ("x", "z", "xd", "zd")])
        self.kinematics = ca.Function("kin", [q, v, p], [kin], ["q", "v", "p"], ["xzv"])
        # eq. (16): theta = projection of the ball position on the release direction
        # (the constant z0 sin(psi) of the shoulder height is kept; it only shifts theta).
        psi = ca.SX.sym("psi")
        theta = kin[0] * ca.cos(psi) + kin[1] * ca.sin(psi)
        self.theta = ca.Function("theta", [q, psi, p], [theta])
        # theta is a + b cos(q_c) + c sin(q_c) in q_c (rotation of the distal links about joint c)
        def at(val):
            return self.theta(ca.vertcat(*[q[i] if i != self.i_c else val for i in range(self.npos)]), psi, p)
        f0, f1, f2 = at(0.0), at(np.pi / 2), at(np.pi)
        aa = (f0 + f2) / 2
        bb = (f0 - f2) / 2
        cc = f1 - aa
        self.theta_sinusoid = ca.Function("theta_sin", [q, psi, p], [aa, ca.sqrt(bb**2 + cc**2), ca.atan2(cc, bb)])
        # Flatness of the elastic joint (used by the time-domain onset segment): the passive row is
        # affine in delta_c and free of the motor's velocity and acceleration, so delta_c follows from
        # the link motion: delta_c = -(B^T r at delta_c = 0) / (d B^T r / d delta_c).
        br = ca.dot(ca.DM(self.B), r_full)
        s1 = ca.jacobian(br, q[self.i_m])
        if ca.depends_on(s1, q) or ca.depends_on(ca.jacobian(br, ca.vertcat(v[self.i_m], a[self.i_m])), ca.vertcat(q, v, a)) \
                or not ca.jacobian(br, ca.vertcat(v[self.i_m], a[self.i_m])).is_zero():
            raise PlanError(f"plant {pl.name}: the passive row is not a linear spring in {self.compliant_motor} (eq. (5))")
        q0 = ca.vertcat(*[q[i] if i != self.i_m else 0.0 for i in range(self.npos)])
        self.motor_from_links = ca.Function("delta_c", [q, v, a, p], [-ca.substitute(br, q, q0) / s1])
        # Joint positions (Fig. 3 and the height path constraint): model.kinematics.chain_points' rule (joint j
        # the mean of the tool points at q_j and q_j + pi), built here on the planner's own symbols. Through that
        # Function the graph simplifies otherwise, and the default plan's Bezier coefficients moved by 1e-7 (the
        # swing NLP amplifies round-off: DESIGN_NOTES, stage 1). Columns: joints 1..n, tool.
        tool = kin[:2]
        pts = []
        for i in self.link_idx:
            q_pi = ca.vertcat(*[q[k] if k != i else q[k] + np.pi for k in range(self.npos)])
            pts.append((tool + self.kinematics(q_pi, v, p)[:2]) / 2)
        pts.append(tool)
        self.joint_points = ca.Function("joints", [q, p], [ca.horzcat(*pts)])
        # heights that can move: every joint but the fixed first one, and the tool point
        zs = ca.horzcat(*pts)[1, :].T
        dz = ca.Function("dz", [q, p], [ca.jacobian(zs, q)])
        q_test = np.random.default_rng(1).uniform(-1, 1, self.npos)
        dz_test = np.abs(np.array(dz(q_test, pl.parameter_vector())))
        self.moving_points = [k for k in range(zs.numel()) if dz_test[k].max() > 1e-12]
        self.heights = ca.Function("heights", [q, p], [zs[self.moving_points]])
        self._check_assumptions()

    # --- checks ---------------------------------------------------------------
    def _check_assumptions(self):
        pl = self.plant
        rng = np.random.default_rng(0)
        p0 = pl.parameter_vector()
        for _ in range(3):
            q = rng.uniform(-1, 1, self.npos)
            v = rng.uniform(-1, 1, self.npos)
            psi = rng.uniform(-1, 1)
            a, R, ph = (float(x) for x in self.theta_sinusoid(q, psi, p0))
            th = float(self.theta(q, psi, p0))
            if abs(a + R * np.cos(q[self.i_c] - ph) - th) > 1e-9:
                raise PlanError(f"plant {pl.name}: the path variable of eq. (16) is not sinusoidal in {self.compliant_link}")
            pts = np.array(self.joint_points(q, p0))
            for j, i in enumerate(self.link_idx):   # the tool stays on the circle about joint j
                qq = q.copy(); qq[i] += np.pi / 2
                tip = np.array(self.kinematics(qq, v, p0)).ravel()[:2]
                if abs(np.hypot(*(tip - pts[:, j])) - np.hypot(*(pts[:, -1] - pts[:, j]))) > 1e-9:
                    raise PlanError(f"plant {pl.name}: link angle {self.link_names[j]} does not rotate the distal links about a joint")
        # friction (velocity terms that are not quadratic) is checked by `check_parameters` on the parameters the
        # plan uses, the defaults with the config's overrides: an override to 0 is the cure for a model's friction

    def _quadratic_in_velocities(self, p) -> bool:
        """The velocity terms are C(q, qd) qd at the parameters p: doubling qd quadruples them (3 random states)."""
        rng = np.random.default_rng(0)
        for _ in range(3):
            q = rng.uniform(-1, 1, self.npos)
            v = rng.uniform(-1, 1, self.npos)
            c1 = np.array(self.bias(q, v, p)).ravel()
            c2 = np.array(self.bias(q, 2 * v, p)).ravel()
            if np.max(np.abs(c2 - 4 * c1)) > 1e-8 * (1 + np.max(np.abs(c1))):
                return False
        return True

    def check_parameters(self, p, which: str) -> None:
        """PlanError unless the velocity terms are quadratic at the parameters p, as (8a) and the torques (8c)-(8f)
        assume (C(q, qd) qd, no friction). The message names the parameters that, set to 0 one at a time, make the
        plant friction-free (e.g. a model's `elbow.b = 0.1`), so the user knows what to override."""
        if self._quadratic_in_velocities(p):
            return
        p = np.array(p, dtype=float).ravel()
        culprits = []
        for i, name in enumerate(self.plant.parameter_names):
            if p[i] != 0.0:
                p_zero = p.copy()
                p_zero[i] = 0.0
                if self._quadratic_in_velocities(p_zero):
                    culprits.append(f"{name} = {p[i]:g}")
        cure = (f"set {', '.join(culprits)} to 0 (in the model or in [plant] overrides)" if culprits
                else "set the friction parameters to 0 (in the model or in [plant] overrides)")
        raise PlanError(
            f"plant {self.plant.name} with {which}: the dynamics are not quadratic in the velocities "
            f"(friction?); the reduced dynamics of eq. (8a) need friction-free rows: {cure}"
        )


# the units that the ballistic flight (eq. (1)), the ball holder's kinematics (eq. (15)) and the config's limits
# (degrees and N m converted to rad and N.m) assume of the plant's variables
SI_UNITS = {"x": "m", "z": "m", "xd": "m/s", "zd": "m/s"}


def _check_si_units(plant) -> None:
    """PlanError naming every ball-holder output, coordinate and input whose declared unit is not the SI one the
    planner computes in (a model's `x(unit="mm")` would be planned as metres without a word)."""
    from model.units import same_unit

    expected = {o.name: SI_UNITS[o.name] for o in plant.outputs if o.name in SI_UNITS}
    for st in plant.states:
        if st.name in plant.positions:
            expected[st.name] = "rad"
        elif st.name in plant.velocities:
            expected[st.name] = "rad/s"
    expected.update({u.name: "N.m" for u in plant.inputs})
    declared = {v.name: v.unit for v in plant.outputs + plant.states + plant.inputs}
    wrong = []
    for name, unit in expected.items():
        if not same_unit(declared[name], unit):
            wrong.append(f"{name} has unit {declared[name]!r}, not {unit!r}")
    if wrong:
        raise PlanError(f"plant {plant.name}: {'; '.join(wrong)} (the planner computes in SI units: eq. (1), (15) "
                        "and the config's limits); declare the unit the equations compute in")


def build_dynamics(plant, stiffness_parameter: str, where: str = "config") -> ChainDynamics:
    """Analyse `plant` (eq. (6), (9)): find link/motor coordinates, B, S^+ and the compliant joint. `where` names
    the config that gave `stiffness_parameter`, for the message."""
    if stiffness_parameter not in plant.parameter_names:
        raise PlanError(
            f"{where} [plant]: stiffness_parameter = '{stiffness_parameter}' is not a parameter of {plant.name} "
            f"(has: {', '.join(plant.parameter_names)})"
        )
    npos, nu = len(plant.positions), len(plant.input_names)
    q = ca.SX.sym("q", npos)
    v = ca.SX.sym("v", npos)
    a = ca.SX.sym("a", npos)
    u = ca.SX.sym("u", nu)
    r = plant.residual(q, v, a, u, plant.p)
    S = -ca.jacobian(r, u)
    if ca.depends_on(S, ca.vertcat(q, v, a, plant.p)):
        raise PlanError(f"plant {plant.name}: the input matrix S = -dr/du is not constant; eq. (9) needs a constant annihilator")
    S = np.array(ca.DM(ca.evalf(S)))
    null = scipy.linalg.null_space(S.T)
    m = null.shape[1]
    if m != 1:
        raise PlanError(f"plant {plant.name}: {m} passive rows (npos {npos} - inputs {nu}: coordinates "
                        f"{', '.join(plant.positions)}; inputs {', '.join(plant.input_names)}); the planner handles one "
                        "compliant joint, m = 1 (eq. (9))")
    B = null[:, 0]
    B = B / B[np.argmax(np.abs(B))]  # unit entry on the dominant row: B = [1, 0...] up to row order (eq. (9))
    B[np.abs(B) < 1e-12] = 0.0
    # link angles: positions that the ball-holder kinematics depend on
    names = plant.output_names
    y = plant.y
    kin = ca.vertcat(*[y[names.index(o)] for o in ("x", "z") if o in names])
    if kin.numel() != 2:
        raise PlanError(f"plant {plant.name} lacks outputs 'x' and 'z' of the ball holder (eq. (15))")
    _check_si_units(plant)
    links = link_positions(plant)
    motors = [n for n in plant.positions if n not in links]
    # compliant joint: in eq. (5) the motor row J ddelta = tau + Ks (q_c - delta) couples the motor
    # to exactly one link angle, so the motor's acceleration in the explicit ODE sees only q_c.
    if len(motors) != 1:
        raise PlanError(f"plant {plant.name}: motor angles {motors}; the planner handles one compliant joint (m = 1)")
    motor = motors[0]
    motor_acc = plant.xdot[plant.state_index(plant.velocities[plant.positions.index(motor)])]
    c_links = [n for n in links if ca.depends_on(motor_acc, plant.x[plant.state_index(n)])]
    if len(c_links) != 1:
        raise PlanError(f"plant {plant.name}: motor '{motor}' is coupled to links {c_links}; expected one spring (eq. (5))")
    c_motors = [motor]
    vhc = [n for n in plant.positions if n != c_links[0]]
    return ChainDynamics(
        plant=plant,
        stiffness_parameter=stiffness_parameter,
        link_names=links,
        motor_names=motors,
        compliant_link=c_links[0],
        compliant_motor=c_motors[0],
        vhc_names=vhc,
        B=B,
        S_pinv=np.linalg.pinv(S),
    )


def column_names(dyn: ChainDynamics) -> dict[str, str]:
    """CSV names (trajectory.csv, braking.csv) per plant position and input, whatever the model calls them: link
    i -> 'q{i}', the motor of joint i -> 'delta{i}', the k-th input -> 'tau{k}' (in the plant's input order; the
    co-simulation reads these names, and a model's inputs named otherwise had planned columns it refused)."""
    out = {}
    for k, n in enumerate(dyn.link_names):
        out[n] = f"q{k + 1}"
    ci = dyn.link_names.index(dyn.compliant_link) + 1
    for n in dyn.motor_names:
        out[n] = f"delta{ci}"
    for k, u in enumerate(dyn.plant.input_names):
        out[u] = f"tau{k + 1}"
    return out
