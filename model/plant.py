"""The plant as CasADi expressions, derived from the Modelica source.

Data: a `Plant` holds the explicit ODE  xdot = f(x, u, p),  the outputs
y = h(x, u, p), and the second-order residual  r(q, qd, qdd, u, p) = 0  that
the planner uses (the paper's eq. (5)/(6) in implicit form), together with
names, units, descriptions and defaults of every variable. It is built once
per model by `load_plant` and is read-only afterwards (the FMU export, the
planner and the tests all use this one object, so they share one copy of the
dynamics).

Algorithm (`explicit_ode`): pymoca gives implicit equations F(x, xdot, z, u, p)
= 0 with algebraic variables z. They are linear in w = (xdot, z); we sort the
incidence matrix dF/dw into block-triangular form (CasADi's `btf`) and solve
block by block. Inside a block, unknowns that some equation defines with a
constant coefficient are torn (substituted) first, so that what is left to
solve symbolically is the small coupled core (the mass matrix of the chain).
A nonlinear block is an error, not a guess.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import casadi as ca
import numpy as np

from .modelica_import import (
    MODELICA_DIR,
    ModelicaError,
    model_file,
    read_experiment,
    read_symbols,
    scalar_base,
    _where_written,
    source_files,
    transfer,
)


@dataclass(frozen=True)
class Variable:
    """One scalar model variable. `value` is the default of a parameter, `start` the initial value of a state;
    `min`, `max` the range its Modelica declaration gives (attributes min=, max=; unbounded if none)."""

    name: str
    kind: str  # 'state' | 'input' | 'output' | 'parameter'
    unit: str | None
    description: str
    value: float = 0.0
    start: float = 0.0
    min: float = -np.inf
    max: float = np.inf

    def declared_range(self) -> dict[str, float]:
        """{'min': ..., 'max': ...} with the finite bounds only (as FMI's min/max attributes are written)."""
        return {k: float(b) for k, b in (("min", self.min), ("max", self.max)) if np.isfinite(b)}


class ParameterRangeError(ValueError):
    """A parameter value outside the range that its Modelica declaration gives (min=, max=)."""


@dataclass
class Plant:
    name: str
    source_files: list[Path]
    states: list[Variable]
    inputs: list[Variable]
    outputs: list[Variable]
    parameters: list[Variable]
    experiment: dict[str, float]
    x: ca.SX
    u: ca.SX
    p: ca.SX
    xdot: ca.SX
    y: ca.SX
    positions: list[str]  # generalised coordinates (states q with der(q) = v)
    velocities: list[str]  # their velocity states, same order
    residual_expr: ca.SX  # r = M qdd + h - S u (Lagrange form, eq. (5)), row j for coordinate j
    qdd: ca.SX  # symbols for the second derivatives of `positions`
    ode: ca.Function = field(init=False)
    output: ca.Function = field(init=False)
    residual: ca.Function = field(init=False)

    def __post_init__(self):
        self.ode = ca.Function("ode", [self.x, self.u, self.p], [self.xdot], ["x", "u", "p"], ["xdot"])
        self.output = ca.Function("output", [self.x, self.u, self.p], [self.y], ["x", "u", "p"], ["y"])
        q = ca.vertcat(*[self.x[self.state_index(n)] for n in self.positions])
        qd = ca.vertcat(*[self.x[self.state_index(n)] for n in self.velocities])
        self.residual = ca.Function(
            "residual", [q, qd, self.qdd, self.u, self.p], [self.residual_expr], ["q", "qd", "qdd", "u", "p"], ["r"]
        )

    # --- names and defaults -------------------------------------------------
    @property
    def state_names(self) -> list[str]:
        return [v.name for v in self.states]

    @property
    def input_names(self) -> list[str]:
        return [v.name for v in self.inputs]

    @property
    def output_names(self) -> list[str]:
        return [v.name for v in self.outputs]

    @property
    def parameter_names(self) -> list[str]:
        return [v.name for v in self.parameters]

    def state_index(self, name: str) -> int:
        return self.state_names.index(name)

    def parameter_vector(self, overrides: dict[str, float] | None = None) -> np.ndarray:
        """Default parameter values, with `overrides` by name (unknown names are a KeyError, values outside the
        declared min/max a ParameterRangeError naming them all: a negative mass or friction is not a plant)."""
        values = {v.name: v.value for v in self.parameters}
        for key, val in (overrides or {}).items():
            if key not in values:
                raise KeyError(f"plant {self.name} has no parameter '{key}' (has: {', '.join(values)})")
            values[key] = float(val)
        bad = self.out_of_range({k: values[k] for k in (overrides or {})})
        if bad:
            raise ParameterRangeError(f"plant {self.name}: {'; '.join(bad)}")
        return np.array([values[v.name] for v in self.parameters], dtype=float)

    def out_of_range(self, values: dict[str, float]) -> list[str]:
        """'name = v is outside [min, max] (unit)' for each of `values` (by parameter name) outside the range of
        its Modelica declaration; NaN is outside every range."""
        decl = {v.name: v for v in self.parameters}
        out = []
        for name, val in values.items():
            v = decl[name]
            if not v.min <= val <= v.max:
                unit = f" {v.unit}" if v.unit else ""
                out.append(f"{name} = {val:g}{unit} is outside its declared range [{v.min:g}, {v.max:g}]")
        return out

    def start_vector(self) -> np.ndarray:
        return np.array([v.start for v in self.states], dtype=float)

    @property
    def units(self) -> list[str]:
        seen = []
        for v in self.states + self.inputs + self.outputs + self.parameters:
            if v.unit and v.unit not in seen:
                seen.append(v.unit)
        return seen


# --- symbolic solution of the implicit equations ----------------------------
def _solve_linear_block(eqs: ca.SX, unknowns: ca.SX, where: str, names: list[str] | None = None) -> ca.SX:
    """Solve eqs(unknowns) = 0 for unknowns; eqs must be affine in unknowns."""
    jac = ca.jacobian(eqs, unknowns)
    if ca.depends_on(jac, unknowns):
        what = ", ".join(names) if names else str(unknowns)
        raise ModelicaError(
            f"{where}: the equations that determine {what} are nonlinear in them; only equations linear "
            "in the derivatives and algebraic variables are supported (no implicit nonlinear algebraic loops)"
        )
    zero = ca.DM.zeros(unknowns.shape)
    rhs = -ca.substitute(eqs, unknowns, zero)
    n = unknowns.numel()
    if n == 1:
        return rhs / jac
    # Tearing: an unknown that an equation defines with a constant nonzero
    # coefficient is eliminated by substitution before the symbolic solve.
    eq_list = [eqs[i] for i in range(n)]
    unk = [unknowns[i] for i in range(n)]
    solved: dict[int, ca.SX] = {}
    order: list[int] = []
    changed = True
    while changed:
        changed = False
        for i, e in enumerate(eq_list):
            if e is None:
                continue
            remaining = [j for j in range(n) if j not in solved]
            for j in remaining:
                c = ca.jacobian(e, unk[j])
                if c.is_constant() and float(c) != 0.0:
                    others = [unk[k] for k in remaining if k != j]
                    if others and ca.depends_on(c, ca.vertcat(*others)):
                        continue
                    expr = unk[j] - e / c
                    expr = ca.simplify(expr)
                    solved[j] = expr
                    order.append(j)
                    eq_list[i] = None
                    # substitute into the other equations
                    for k, ek in enumerate(eq_list):
                        if ek is not None:
                            eq_list[k] = ca.substitute(ek, unk[j], expr)
                    for k in list(solved):
                        if k != j:
                            solved[k] = ca.substitute(solved[k], unk[j], expr)
                    changed = True
                    break
            if changed:
                break
    core_idx = [j for j in range(n) if j not in solved]
    core_eqs = [e for e in eq_list if e is not None]
    values = [None] * n
    if core_idx:
        core_unk = ca.vertcat(*[unk[j] for j in core_idx])
        core = ca.vertcat(*core_eqs)
        cj = ca.jacobian(core, core_unk)
        sol = ca.solve(cj, -ca.substitute(core, core_unk, ca.DM.zeros(core_unk.shape)))
        for pos, j in enumerate(core_idx):
            values[j] = sol[pos]
        core_subs = (core_unk, sol)
    else:
        core_subs = None
    for j, expr in solved.items():
        values[j] = ca.substitute(expr, *core_subs) if core_subs else expr
    return ca.vertcat(*values)


def _unmatched(residual: ca.SX, inc: ca.Sparsity, names: list[str] | None) -> str:
    """'; one of ... has no equation' / '; one equation too many among those of ...': the unknowns that a
    maximum matching of the equations to their unknowns (scipy) leaves free, with every unknown that could be
    the free one instead (alternating paths), and the same for equations left over, so that an unbalanced
    model's message names variables, not only the counts (pymoca's equations carry no line numbers)."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import maximum_bipartite_matching

    rows, cols = inc.get_triplet()
    m, n = inc.size1(), inc.size2()
    graph = csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(m, n))
    unknown_of = maximum_bipartite_matching(graph, perm_type="column")     # per equation, its unknown or -1
    equation_of = {int(c): i for i, c in enumerate(unknown_of) if c >= 0}
    eq_unknowns = [graph.indices[graph.indptr[i]:graph.indptr[i + 1]] for i in range(m)]
    by_unknown = graph.tocsc()
    unknown_eqs = [by_unknown.indices[by_unknown.indptr[j]:by_unknown.indptr[j + 1]] for j in range(n)]
    label = (lambda j: names[j]) if names else (lambda j: f"unknown {j}")

    # unknowns that could be left free: from a free one, through an equation it appears in, to that equation's
    # matched unknown, and so on
    free = [j for j in range(n) if j not in equation_of]
    seen, todo = set(free), list(free)
    while todo:
        for i in unknown_eqs[todo.pop()]:
            j = int(unknown_of[i])
            if j >= 0 and j not in seen:
                seen.add(j)
                todo.append(j)
    # equations that could be the one left over: from a leftover one, through its unknowns' matched equations
    extra = [i for i in range(m) if unknown_of[i] < 0]
    rows_seen, todo = set(extra), list(extra)
    while todo:
        for j in eq_unknowns[todo.pop()]:
            i = equation_of.get(int(j))
            if i is not None and i not in rows_seen:
                rows_seen.add(i)
                todo.append(i)

    def listed(js):
        js = sorted(js)
        return ", ".join(label(j) for j in js[:10]) + (f" and {len(js) - 10} more" if len(js) > 10 else "")

    parts = []
    if free:
        parts.append(f"{len(free)} unknown(s) without an equation, among {listed(seen)}")
    if extra:
        in_extra = {int(j) for i in rows_seen for j in eq_unknowns[i]}
        parts.append(f"{len(extra)} equation(s) too many, among those of {listed(in_extra)}")
    return "; " + "; ".join(parts) if parts else ""


def explicit_ode(residual: ca.SX, unknowns: ca.SX, where: str, names: list[str] | None = None) -> ca.SX:
    """Solve residual(unknowns) = 0 (linear in unknowns) by block-triangular sorting."""
    n = unknowns.numel()
    inc = ca.jacobian(residual, unknowns).sparsity()
    if residual.numel() != n:
        raise ModelicaError(f"{where}: {residual.numel()} equations for {n} unknowns; the model is not balanced"
                            f"{_unmatched(residual, inc, names)}")
    if ca.sprank(inc) < n:
        raise ModelicaError(f"{where}: the equations are structurally singular (high index or missing equation)"
                            f"{_unmatched(residual, inc, names)}")
    nb, rowperm, colperm, rowblock, colblock, _, _ = inc.btf()
    solution = ca.SX.zeros(n)
    known_syms, known_vals = [], []
    for b in range(nb):
        rows = [rowperm[i] for i in range(rowblock[b], rowblock[b + 1])]
        cols = [colperm[i] for i in range(colblock[b], colblock[b + 1])]
        eqs = ca.vertcat(*[residual[r] for r in rows])
        if known_syms:
            eqs = ca.substitute(eqs, ca.vertcat(*known_syms), ca.vertcat(*known_vals))
        block_unknowns = ca.vertcat(*[unknowns[c] for c in cols])
        vals = _solve_linear_block(eqs, block_unknowns, where, [names[c] for c in cols] if names else None)
        for k, c in enumerate(cols):
            solution[c] = vals[k]
            known_syms.append(unknowns[c])
            known_vals.append(vals[k])
    return solution


@lru_cache(maxsize=None)
def load_plant(model_name: str = "LWRPitch.LWR4PlusPitch", modelica_dir: Path = MODELICA_DIR) -> Plant:
    """The `Plant` of `model_name` from the Modelica package in `modelica_dir`: translated by
    `translate_plant`, through the on-disk cache of `plant_cache` (keyed by the sources), once per process."""
    from .plant_cache import cached_plant

    return cached_plant(model_name, Path(modelica_dir), translate_plant)


def _bound(value, unbounded: float, v, where: str) -> float:
    """A min= or max= attribute as a float (pymoca: a number, or -inf/inf where none is given)."""
    if value is None:
        return unbounded
    try:
        return float(value)
    except (TypeError, ValueError):
        raise ModelicaError(f"{where}: the min/max of parameter '{v.symbol.name()}' must be a number, "
                            f"got {value!r}") from None


def _constant_value(value):
    """A constant's value as an MX: a finite number, or an expression (of parameters, say 2*Jr2); None otherwise."""
    if isinstance(value, ca.MX):
        return value if value.is_scalar() else None
    try:
        number = float(value)
    except (TypeError, ValueError, RuntimeError):
        return None
    return ca.MX(number) if np.isfinite(number) else None


def _refuse_free_symbols(eqs, declared, where: str, modelica_dir: Path) -> None:
    """ModelicaError naming what the equations use beyond the states, variables, inputs and parameters: `time`
    (valid Modelica, but the plant must be time-invariant: the reduced dynamics (8a) and the FMUs' steps take
    their right-hand side from the state, inputs and parameters alone) or der() of a parameter. Why: CasADi
    refused them with a traceback ('variables [time] are free ... allow_free') naming neither file nor line."""
    if not isinstance(eqs, (ca.SX, ca.MX)):     # no equations (an empty DM): nothing free
        return
    known = {s.name() for s in declared}
    free = [s.name() for s in ca.symvar(eqs) if s.name() not in known]
    if not free:
        return
    why = []
    if "time" in free:
        why.append("'time' makes the plant time-varying, and the planner's reduced dynamics (8a) and the FMUs "
                   "assume a time-invariant one: give a time-dependent excitation as an input instead")
    ders = [f for f in free if f.startswith("der(")]
    if ders:
        why.append(f"{', '.join(ders)}: der() of a parameter or constant (zero; write 0, or make it a state)")
    rest = [f for f in free if f != "time" and f not in ders]
    if rest:
        why.append(f"{', '.join(rest)}: neither a state, a variable, an input, a parameter nor a constant of a "
                   "numeric value")
    first = next(iter(ders + rest), "time")
    raise ModelicaError(f"{where}: the equations use {', '.join(free)}, which the pipeline does not support"
                        f"{_where_written(first[4:-1] if first.startswith('der(') else first, modelica_dir)}: "
                        + "; ".join(why))


def translate_plant(model_name: str, modelica_dir: Path = MODELICA_DIR) -> Plant:
    """Translate `model_name` from the Modelica package in `modelica_dir` into a `Plant` (no cache)."""
    modelica_dir = Path(modelica_dir)
    where = str(model_file(model_name, modelica_dir))
    pm = transfer(model_name, modelica_dir)
    info = read_symbols(model_name, modelica_dir)

    def meta(name):
        s = info.get(scalar_base(name)) or info.get(name)
        return (s.unit, s.description) if s else (None, "")

    # Top-level states (the chain's q, dq) before component states (the
    # motors' delta), so that coordinates read [q; delta] as in eq. (5).
    order = sorted(range(len(pm.states)), key=lambda i: ("." in pm.states[i].symbol.name(), i))
    pm_states = [pm.states[i] for i in order]
    X = [v.symbol for v in pm_states]
    XD = [pm.der_states[i].symbol for i in order]
    Z = [v.symbol for v in pm.alg_states]
    U = [v.symbol for v in pm.inputs]
    params = [v for v in pm.parameters if v.python_type is float or isinstance(v.value, float)]
    structural = [v for v in pm.parameters if v not in params]
    P = [v.symbol for v in params]
    Psub = [v.symbol for v in structural]
    # the defaults against their declared ranges before the structural checks below: a negative inertia fails
    # those first, with a message about Lagrange's equations that hides the cause
    parameters = [Variable(v.symbol.name(), "parameter", *meta(v.symbol.name()), value=float(v.value),
                           min=_bound(v.min, -np.inf, v, where), max=_bound(v.max, np.inf, v, where)) for v in params]
    for v in parameters:
        if not np.isfinite(v.value):
            raise ModelicaError(f"{where}: parameter '{v.name}' has no default value")
        if not v.min <= v.value <= v.max:
            raise ModelicaError(f"{where}: parameter '{v.name}' = {v.value:g} is outside its declared range "
                                f"[{v.min:g}, {v.max:g}] (min=, max= of its declaration)")

    x = ca.SX.sym("x", len(X))
    xd = ca.SX.sym("xdot", len(X))
    z = ca.SX.sym("z", len(Z))
    u = ca.SX.sym("u", len(U))
    p = ca.SX.sym("p", len(P))
    eqs = ca.vertcat(*pm.equations)
    # a `constant` by its value, a number or an expression of the parameters (pymoca leaves it a symbol; CasADi
    # had refused it as a free variable); first, since a value may hold a structural parameter
    consts = [(v.symbol, _constant_value(v.value)) for v in getattr(pm, "constants", []) if isinstance(v.symbol, ca.MX)]
    consts = [(sym, val) for sym, val in consts if val is not None]
    if consts and isinstance(eqs, ca.MX):
        eqs = ca.substitute(eqs, ca.vertcat(*[c[0] for c in consts]), ca.vertcat(*[c[1] for c in consts]))
    if Psub:
        eqs = ca.substitute(eqs, ca.vertcat(*Psub), ca.vertcat(*[ca.MX(float(v.value)) for v in structural]))
    _refuse_free_symbols(eqs, X + XD + Z + U + P, where, modelica_dir)
    F = ca.Function("F", [ca.vertcat(*X), ca.vertcat(*XD), ca.vertcat(*Z), ca.vertcat(*U), ca.vertcat(*P)], [eqs])
    F = F.expand()
    res = F(x, xd, z, u, p)
    unknown_names = [f"der({s.name()})" for s in X] + [s.name() for s in Z]
    sol = explicit_ode(res, ca.vertcat(xd, z), where, unknown_names)
    xdot_expr = sol[: len(X)]
    z_expr = sol[len(X):]

    names_x = [s.name() for s in X]
    names_z = [s.name() for s in Z]
    out_names = [str(o) for o in pm.outputs]
    y_list = []
    for o in out_names:
        if o in names_z:
            y_list.append(z_expr[names_z.index(o)])
        elif o in names_x:
            y_list.append(x[names_x.index(o)])
        else:
            raise ModelicaError(f"{where}: output '{o}' is neither a state nor an algebraic variable")
    y_expr = ca.vertcat(*y_list)

    if not len(X):      # a block of equations without a der() (a function-like model, JointFriction)
        raise ModelicaError(f"{where}: the model has no states (no der() of any variable): not a mechanism the "
                            "pipeline can simulate or plan for")
    # Generalised coordinates: states whose derivative is another state.
    positions, velocities = [], []
    for i, name in enumerate(names_x):
        for j in range(len(X)):
            if j != i and ca.is_equal(ca.simplify(xdot_expr[i] - x[j]), ca.SX(0)):
                positions.append(name)
                velocities.append(names_x[j])
                break
    if len(positions) * 2 != len(X):
        raise ModelicaError(f"{where}: cannot split the states into positions and velocities")

    # Second-order residual r(q, qd, qdd, u, p): the implicit equations with
    # der(q) = qd and the algebraic variables eliminated while qdd stays free.
    qdd = ca.SX.sym("qdd", len(positions))
    pos_idx = [names_x.index(n) for n in positions]
    vel_idx = [names_x.index(n) for n in velocities]
    xd_given = ca.SX.zeros(len(X))
    for k, (ip, iv) in enumerate(zip(pos_idx, vel_idx)):
        xd_given[ip] = x[iv]
        xd_given[iv] = qdd[k]
    res2 = F(x, xd_given, z, u, p)
    # der(q) = qd rows vanish identically once der(q) is replaced by qd
    res2 = ca.vertcat(*[res2[i] for i in range(res2.numel()) if not ca.simplify(res2[i]).is_zero()])
    r_rows = _eliminate_algebraics(res2, z, len(positions), where)
    r_rows = _lagrange_order(r_rows, x, qdd, u, p, pos_idx, vel_idx, [float(v.value) for v in params], where)

    experiment = read_experiment(model_name, modelica_dir)

    def start_of(v):
        s = v.start
        try:
            return float(s)
        except Exception:
            return 0.0

    states = [Variable(s.name(), "state", *meta(s.name()), start=start_of(v)) for s, v in zip(X, pm_states)]
    inputs = [Variable(s.name(), "input", *meta(s.name())) for s in U]
    outputs = [Variable(o, "output", *meta(o)) for o in out_names]

    return Plant(
        name=model_name,
        source_files=source_files(modelica_dir),
        states=states,
        inputs=inputs,
        outputs=outputs,
        parameters=parameters,
        experiment=experiment,
        x=x,
        u=u,
        p=p,
        xdot=xdot_expr,
        y=y_expr,
        positions=positions,
        velocities=velocities,
        residual_expr=r_rows,
        qdd=qdd,
    )


def _eliminate_algebraics(res: ca.SX, z: ca.SX, n_rows: int, where: str) -> ca.SX:
    """From len(z) + n_rows equations, solve len(z) of them for z and return the other n_rows.

    The equations solved for z are chosen by a maximum matching on the
    incidence of z; the rest are the dynamics rows r(q, qd, qdd, u) = 0.
    """
    from scipy.optimize import linear_sum_assignment

    inc = np.array(ca.DM(ca.jacobian(res, z).sparsity(), 1)) != 0
    n_eq, n_z = inc.shape
    if n_eq != n_z + n_rows:
        raise ModelicaError(f"{where}: {n_eq} equations, {n_z} algebraic variables and {n_rows} coordinates do not add up")
    # Solve each algebraic variable from an equation that defines it with a
    # unit coefficient where possible (e.g. tau_s from tau_s = Ks*(delta - q),
    # not q from it): then the rows left over are the balance laws with unit
    # scaling, i.e. Lagrange's equations M qdd + h = S u (eq. (5)), and not
    # the same laws divided by a parameter such as Ks.
    jac_z = ca.jacobian(res, z)
    cost = np.full(inc.shape, 1e6)
    for r_i, c_i in zip(*np.nonzero(inc)):
        coeff = jac_z[int(r_i), int(c_i)]
        if coeff.is_constant():
            cost[r_i, c_i] = 0.0 if abs(float(coeff)) == 1.0 else 1.0
        else:
            cost[r_i, c_i] = 2.0
    rows, cols = linear_sum_assignment(cost)
    matched = [(r, c) for r, c in zip(rows, cols) if inc[r, c]]
    if len(matched) < n_z:
        raise ModelicaError(f"{where}: algebraic variables cannot be eliminated (structurally singular)")
    matched_rows = sorted(r for r, _ in matched)
    sub_rows = ca.vertcat(*[res[r] for r in matched_rows])
    zsol = explicit_ode(sub_rows, z, where)
    rest = [r for r in range(n_eq) if r not in set(matched_rows)]
    out = ca.vertcat(*[res[r] for r in rest])
    return ca.substitute(out, z, zsol)


def _lagrange_order(r: ca.SX, x, qdd, u, p, pos_idx, vel_idx, p_default, where: str) -> ca.SX:
    """Order and sign the dynamics rows as Lagrange's equations, row j for coordinate j.

    After unit-coefficient elimination the rows are the balance laws up to a
    signed permutation; we pick the one whose dr/dqdd is symmetric with a
    positive diagonal (the mass matrix of eq. (5)), checked at random states
    and parameter values. Then M = dr/dqdd and S = -dr/du are the mass and
    input matrices, and r(q, 0, 0, 0) is the gravity + spring force G + K.
    """
    import itertools

    n = r.numel()
    M = ca.Function("M", [x, u, p], [ca.jacobian(r, qdd)])
    rng = np.random.default_rng(0)
    p0 = np.asarray(p_default)
    samples = []
    for _ in range(4):
        xs = rng.uniform(-1.5, 1.5, x.numel())
        ps = p0 * rng.uniform(0.7, 1.3, p0.size)
        samples.append(np.array(M(xs, np.zeros(u.numel()), ps)))
    scale = max(np.abs(s).max() for s in samples)
    for perm in itertools.permutations(range(n)) if n <= 7 else []:
        Ms = [s[list(perm), :] for s in samples]
        signs = np.sign(np.diag(Ms[0]))
        if np.any(signs == 0):
            continue
        if all(np.allclose(sg := signs[:, None] * m, sg.T, atol=1e-9 * scale) for m in Ms):
            if all(np.all(np.diag(signs[:, None] * m) > 0) for m in Ms):
                return ca.vertcat(*[signs[j] * r[perm[j]] for j in range(n)])
    raise ModelicaError(
        f"{where}: the dynamics rows are not Lagrange's equations up to sign and order "
        "(dr/dqdd cannot be made a symmetric mass matrix); write balance laws with unit coefficients"
    )
