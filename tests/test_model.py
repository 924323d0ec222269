"""The CasADi model derived from the Modelica source (model/).

The Newton-Euler recursion written in Modelica is checked against an
independent derivation: Lagrange's equations of the same planar chain, built
here from kinetic and potential energy with CasADi's symbolic derivatives,
using the plant's own parameter values (read by name, not retyped).
"""
from __future__ import annotations

import re
import shutil
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from model import MODELICA_DIR, ModelicaError, load_plant

CHAINS = {
    "LWRPitch.LWR4PlusPitch": dict(joint="wrist", elastic=3, rotor={1: "Jr1", 2: "Jr2"}),
    "LWRPitch.TwoLinkElasticElbow": dict(joint="elbow", elastic=2, rotor={}),
}


def lagrange_qdd(plant, joint, elastic, rotor):
    """qdd of the chain + motor from Lagrange's equations (eq. (5)), zero friction."""
    par = {v.name: v.value for v in plant.parameters}
    n = len([s for s in plant.positions if s.startswith("q[")])
    q = ca.SX.sym("q", n)
    qd = ca.SX.sym("qd", n)
    dl = ca.SX.sym("delta")
    ddl = ca.SX.sym("ddelta")
    u = ca.SX.sym("u", len(plant.inputs))
    T, V = 0, 0
    ox, oz, ph = 0, par["z0"], 0
    for k in range(1, n + 1):
        ph = ph + q[k - 1]
        c, l, m, inertia = par[f"c[{k}]"], par[f"l[{k}]"], par[f"m[{k}]"], par[f"I[{k}]"]
        px, pz = ox + c * ca.cos(ph), oz + c * ca.sin(ph)
        pos = ca.vertcat(px, pz)
        vel = ca.jtimes(pos, q, qd)
        w = ca.sum1(qd[:k])
        T += 0.5 * m * ca.dot(vel, vel) + 0.5 * inertia * w**2
        V += m * par["g"] * pz
        ox, oz = ox + l * ca.cos(ph), oz + l * ca.sin(ph)
    # the payload: a point mass at the tool point (PlanarChain's m_tip, the ball until its release)
    tip = ca.vertcat(ox, oz)
    tip_vel = ca.jtimes(tip, q, qd)
    T += 0.5 * par["m_tip"] * ca.dot(tip_vel, tip_vel)
    V += par["m_tip"] * par["g"] * oz
    for i, name in rotor.items():
        T += 0.5 * par[name] * qd[i - 1] ** 2
    Ks, J = par[f"{joint}.Ks"], par[f"{joint}.J"]
    T += 0.5 * J * ddl**2
    V += 0.5 * Ks * (dl - q[elastic - 1]) ** 2
    gen_q = ca.vertcat(q, dl)
    gen_qd = ca.vertcat(qd, ddl)
    L = T - V
    dL_dqd = ca.gradient(L, gen_qd)
    M = ca.jacobian(dL_dqd, gen_qd)
    rhs_force = ca.gradient(L, gen_q) - ca.jtimes(dL_dqd, gen_q, gen_qd)
    # generalised forces: rigid joints get their input, the motor gets the last input
    Q = ca.SX.zeros(n + 1)
    k_in = 0
    for i in range(n):
        if i != elastic - 1:
            Q[i] = u[k_in]
            k_in += 1
    Q[n] = u[k_in]
    qdd = ca.solve(M, rhs_force + Q)
    return ca.Function("lagrange", [gen_q, gen_qd, u], [qdd, M, ca.gradient(V, gen_q)])


@pytest.mark.parametrize("name", sorted(CHAINS))
def test_newton_euler_matches_lagrange(name):
    plant = load_plant(name)
    ref = lagrange_qdd(plant, **CHAINS[name])
    p = plant.parameter_vector()
    rng = np.random.default_rng(1)
    pos_idx = [plant.state_index(s) for s in plant.positions]
    vel_idx = [plant.state_index(s) for s in plant.velocities]
    worst = 0.0
    for _ in range(200):
        x = rng.uniform(-2, 2, len(plant.states))
        u = rng.uniform(-30, 30, len(plant.inputs))
        xdot = np.array(plant.ode(x, u, p)).ravel()
        qdd_ref = np.array(ref(x[pos_idx], x[vel_idx], u)[0]).ravel()
        np.testing.assert_allclose(xdot[pos_idx], x[vel_idx], rtol=0, atol=0)
        worst = max(worst, np.max(np.abs(xdot[vel_idx] - qdd_ref) / (1 + np.abs(qdd_ref))))
    assert worst < 1e-10, worst


@pytest.mark.parametrize("name", sorted(CHAINS))
def test_the_chains_points_of_the_plants_outputs_are_its_joints(name):
    """model/kinematics.py: the link angles are the positions x, z depend on (not the motor angle), and the joints
    (the centre of the circle the tool point traces as q_j turns) are eq. (15)'s link ends, computed here from the
    Modelica source's lengths and shoulder height, as the co-simulation's hand-written kinematics had it."""
    from model.kinematics import chain_points, link_positions, tool_point

    plant = load_plant(name)
    par = {v.name: v.value for v in plant.parameters}
    links = link_positions(plant)
    n = len(links)
    assert links == [f"q[{k}]" for k in range(1, n + 1)]
    lengths = np.array([par[f"l[{k}]"] for k in range(1, n + 1)])
    points, tool, p = chain_points(plant), tool_point(plant), plant.parameter_vector()
    for q in np.random.default_rng(3).uniform(-2, 2, (20, n)):
        phi = np.cumsum(q)
        ends = np.column_stack([np.concatenate([[0.0], np.cumsum(lengths * np.cos(phi))]),
                                par["z0"] + np.concatenate([[0.0], np.cumsum(lengths * np.sin(phi))])])
        np.testing.assert_allclose(np.array(points(q, p)).T, ends, rtol=0, atol=1e-12)
        np.testing.assert_allclose(np.array(tool(q, p)).ravel(), ends[-1], rtol=0, atol=1e-12)


def test_the_bernstein_basis_of_eq_12_symbolic_and_numeric():
    """planner/bezier.py: the symbolic basis (the VHC, the time-domain segments) and the numeric one (the motor
    guess's fit) are the same polynomials, a partition of unity, with b_k's maximum at s = k / N."""
    from planner.bezier import basis, bernstein

    s_sym = ca.SX.sym("s")
    for N in (5, 11):
        f = ca.Function("b", [s_sym], [bernstein(N, s_sym)])
        s = np.linspace(0.0, 1.0, 41)
        B = basis(N, s)
        np.testing.assert_allclose(np.hstack([np.array(f(x)) for x in s]).T, B, rtol=0, atol=1e-14)
        np.testing.assert_allclose(B.sum(axis=1), 1.0, rtol=0, atol=1e-12)
        for k in range(N + 1):
            fine = np.linspace(0.0, 1.0, 2001)
            assert fine[np.argmax(basis(N, fine)[:, k])] == pytest.approx(k / N, abs=1e-3)


def test_the_pitch_distance_is_where_the_flight_of_eq_1_meets_the_floor():
    """model/ballistics.py, eq. (2), which stage 1, the baseline, the trajectory and the co-simulation share: the
    ball's flight x + xd t, z + zd t - g t^2 / 2 (eq. (1)) is at the floor at x = d, for throws up, down and
    level; CasADi expressions (a symbolic g) give the float's value."""
    from model.ballistics import flight_time, pitch_distance

    g_sym = ca.SX.sym("g")
    for x, z, xd, zd, g in [(0.5, 1.2, 6.0, 4.0, 9.81), (-0.2, 0.8, 3.0, -2.0, 9.0), (0.0, 2.0, 4.0, 0.0, 1.62)]:
        d = pitch_distance(x, z, xd, zd, g)
        t = (d - x) / xd
        assert t > 0 and z + zd * t - 0.5 * g * t**2 == pytest.approx(0.0, abs=1e-12)
        assert flight_time(z, zd, g) == pytest.approx(t, rel=1e-12)
        symbolic = ca.Function("d", [g_sym], [pitch_distance(x, z, xd, zd, g_sym)])
        assert float(symbolic(g)) == pytest.approx(d, rel=1e-15)


@pytest.mark.parametrize("name", sorted(CHAINS))
def test_second_order_residual_is_consistent_with_ode(name):
    plant = load_plant(name)
    p = plant.parameter_vector()
    rng = np.random.default_rng(2)
    pos_idx = [plant.state_index(s) for s in plant.positions]
    vel_idx = [plant.state_index(s) for s in plant.velocities]
    for _ in range(50):
        x = rng.uniform(-2, 2, len(plant.states))
        u = rng.uniform(-30, 30, len(plant.inputs))
        qdd = np.array(plant.ode(x, u, p)).ravel()[vel_idx]
        r = np.array(plant.residual(x[pos_idx], x[vel_idx], qdd, u, p)).ravel()
        assert np.max(np.abs(r)) < 1e-9
        # a wrong acceleration must not satisfy it
        r_bad = np.array(plant.residual(x[pos_idx], x[vel_idx], qdd + 0.1, u, p)).ravel()
        assert np.max(np.abs(r_bad)) > 1e-3


@pytest.mark.parametrize("name", sorted(CHAINS))
def test_residual_is_in_lagrange_form(name):
    """r = M qdd + h - S u (eq. (5)): M the mass matrix, S one-hot, r(q,0,0,0) the potential's gradient."""
    plant = load_plant(name)
    ref = lagrange_qdd(plant, **CHAINS[name])
    n, m = len(plant.positions), len(plant.inputs)
    p = plant.parameter_vector()
    zn, zm = np.zeros(n), np.zeros(m)
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = rng.uniform(-2, 2, n)

        def r(qd, qdd, u):
            return np.array(plant.residual(q, qd, qdd, u, p)).ravel()

        G = r(zn, zn, zm)
        M = np.column_stack([r(zn, e, zm) - G for e in np.eye(n)])
        S = -np.column_stack([r(zn, zn, e) - G for e in np.eye(m)])
        _, M_ref, G_ref = ref(q, zn, zm)
        np.testing.assert_allclose(M, np.array(M_ref), atol=1e-12)
        np.testing.assert_allclose(G, np.array(G_ref).ravel(), atol=1e-10)
        one_hot = np.zeros_like(S)
        one_hot[np.argmax(np.abs(S), axis=0), np.arange(m)] = 1.0
        np.testing.assert_allclose(S, one_hot, atol=1e-12)


def test_metadata_units_outputs_and_experiment():
    plant = load_plant()
    assert plant.input_names == ["tau1", "tau2", "tau3"]
    for v in plant.states + plant.inputs + plant.outputs:
        assert v.unit, f"{v.name} has no unit"
    assert {"x", "z", "xd", "zd", "tau_s3", "delta3"} <= set(plant.output_names)
    assert plant.experiment["StopTime"] == 2.0
    ks = next(v for v in plant.parameters if v.name == "wrist.Ks")
    assert ks.unit == "N.m/rad" and ks.description
    # the outputs follow eq. (15): straight arm along x at q = 0
    p = plant.parameter_vector()
    y = dict(zip(plant.output_names, np.array(plant.output(np.zeros(8), np.zeros(3), p)).ravel()))
    par = {v.name: v.value for v in plant.parameters}
    assert y["x"] == pytest.approx(par["l[1]"] + par["l[2]"] + par["l[3]"])
    assert y["z"] == pytest.approx(par["z0"])


EXAMPLE_DIR = Path(__file__).resolve().parents[1] / "examples" / "my_arms" / "modelica"


@pytest.mark.parametrize("package_dir, package", [(MODELICA_DIR, "LWRPitch"), (EXAMPLE_DIR, "MyArms")])
def test_every_shipped_model_is_balanced_on_its_own(package_dir, package):
    """MLS 3.x, balanced models: a non-partial model has as many equations as unknowns by itself, its inputs
    given, as a full Modelica tool's check of a class requires (ElasticJoint had 3 equations for 5 unknowns while
    its motor torque and link angle were plain variables that the arm set by equations; pymoca checks only the
    flattened top level). A component's inputs are bound in its declaration instead."""
    from model.modelica_import import _parse_all, transfer

    classes = _parse_all(package_dir).classes[package].classes
    models = [name for name, c in classes.items() if c.type == "model" and not c.partial]
    assert models
    for name in models:
        pm = transfer(f"{package}.{name}", package_dir)
        assert len(pm.equations) == len(pm.states) + len(pm.alg_states), \
            (name, len(pm.equations), [v.symbol.name() for v in pm.states + pm.alg_states])


def test_parameter_override_by_name():
    plant = load_plant()
    p = plant.parameter_vector({"wrist.Ks": 1234.0})
    assert p[plant.parameter_names.index("wrist.Ks")] == 1234.0
    with pytest.raises(KeyError, match="no parameter 'nope'"):
        plant.parameter_vector({"nope": 1.0})


def _broken_copy(tmp_path: Path, old: str, new: str, file: str = "ElasticJoint.mo") -> Path:
    dst = tmp_path / "modelica"
    shutil.copytree(MODELICA_DIR, dst)
    f = dst / "LWRPitch" / file
    assert old in f.read_text()
    f.write_text(f.read_text().replace(old, new, 1))
    return dst


@pytest.mark.parametrize("old, new, message", [
    # valid Modelica the pipeline cannot plan or export: CasADi's traceback ('variables [time] are free ...
    # allow_free') named neither; now the file, where it is written and why
    ("  q1 = q[1];", "  q1 = if time > 0.5 then q[1] else 2*q[1];",
     r"LWR4PlusPitch\.mo: the equations use time, which the pipeline does not support \(written at "
     r".*LWR4PlusPitch\.mo:\d+\): 'time' makes the plant time-varying"),
    ("  q1 = q[1];", "  q1 = q[1] + der(Jr1);",
     r"LWR4PlusPitch\.mo: the equations use der\(Jr1\), .* der\(\) of a parameter or constant"),
    # pymoca: 'Tried to look up expression before it was reached by the tree walker', no line
    ("  q1 = q[1];", "  q1 = q[1];\n  when q[1] > 1 then\n    reinit(dq[1], 0);\n  end when;",
     r"LWR4PlusPitch\.mo:45: pymoca cannot translate 'LWRPitch\.LWR4PlusPitch', and 'when' here is an event .* "
     r"the plant must be a smooth ODE"),
    # CasADi's ten lines of SWIG prototypes ('new_MX ... You have: (str)')
    ("  q1 = q[1];", '  q1 = "abc";', r"an equation or binding holds a value that is not a Real expression \(a String"),
])
def test_time_events_or_der_of_a_parameter_are_named_with_where_they_are_written(tmp_path, old, new, message):
    src = _broken_copy(tmp_path, old, new, file="LWR4PlusPitch.mo")
    with pytest.raises(ModelicaError, match=message):
        load_plant("LWRPitch.LWR4PlusPitch", src)


def test_a_constant_is_its_value_and_another_models_events_do_not_stop_this_one(tmp_path):
    """A `constant` (valid Modelica; pymoca leaves it a symbol) had been refused as a free variable. A test bench
    with a when-clause beside the arm in its package is not translated, so it does not stop the arm."""
    src = _broken_copy(tmp_path, "  q1 = q[1];", "  q1 = c0*q[1]/2;", file="LWR4PlusPitch.mo")
    arm = src / "LWRPitch" / "LWR4PlusPitch.mo"
    arm.write_text(arm.read_text().replace("  parameter Real Jr1(", "  constant Real c0 = 2.0;\n  parameter Real Jr1(", 1))
    (src / "LWRPitch" / "Counter.mo").write_text(
        "within LWRPitch;\nmodel Counter\n  Integer n(start=0, fixed=true);\n  Real x(start=0, fixed=true);\n"
        "equation\n  der(x) = 1;\n  when x > 1 then\n    n = pre(n) + 1;\n  end when;\nend Counter;\n")
    order = src / "LWRPitch" / "package.order"
    order.write_text(order.read_text() + "Counter\n")
    plant, shipped = load_plant("LWRPitch.LWR4PlusPitch", src), load_plant("LWRPitch.LWR4PlusPitch")
    x, u = np.linspace(-0.5, 0.5, 8), np.ones(3)
    np.testing.assert_array_equal(np.array(plant.output(x, u, plant.parameter_vector())),
                                  np.array(shipped.output(x, u, shipped.parameter_vector())))
    # another error of the arm is its own, not blamed on the test bench's when-clause
    arm.write_text(arm.read_text().replace("JointFriction(dq[1]", "JointFrictio(dq[1]", 1))
    load_plant.cache_clear()        # the process's memo of (model, folder)
    with pytest.raises(ModelicaError, match=r"JointFrictio\b") as err:
        load_plant("LWRPitch.LWR4PlusPitch", src)
    assert "event" not in str(err.value) and "Counter" not in str(err.value), err.value


def test_a_file_that_is_not_utf8_is_named_and_a_folder_named_mo_is_no_source(tmp_path):
    """Both had ended in a traceback (UnicodeDecodeError, IsADirectoryError) from the source reader."""
    src = _broken_copy(tmp_path, "within LWRPitch;", "within LWRPitch;", file="JointFriction.mo")
    (src / "LWRPitch" / "Extra.mo").mkdir()
    assert load_plant("LWRPitch.LWR4PlusPitch", src).input_names == ["tau1", "tau2", "tau3"]
    latin1 = tmp_path / "latin1"       # another folder: load_plant keeps one plant per (model, folder) in a process
    shutil.copytree(MODELICA_DIR, latin1)
    f = latin1 / "LWRPitch" / "JointFriction.mo"
    f.write_bytes(f.read_bytes() + b"// caf\xe9\n")
    lines = f.read_bytes().count(b"\n")
    with pytest.raises(ModelicaError, match=rf"JointFriction\.mo:{lines}: not UTF-8 text \(byte 0xe9 at offset \d+\)"):
        load_plant("LWRPitch.LWR4PlusPitch", latin1)


def test_a_package_order_that_lists_a_class_the_package_lacks_is_named(tmp_path):
    """pymoca does not read package.order: a stale line (a class deleted or renamed) had gone on in silence. The
    plant cache's key holds package.order, so an edit after a cached load is checked too. A constant of
    package.mo may be listed (MLS 13.4.2.2), and a byte-order mark is whitespace."""
    src = _broken_copy(tmp_path, "TwoLinkElasticElbow", "TwoLinkElasticElbow", file="package.order")
    pkg = src / "LWRPitch" / "package.mo"
    pkg.write_text(pkg.read_text().replace("  annotation(Documentation", "  constant Real g0 = 9.81;\n  annotation("
                                           "Documentation", 1))
    order = src / "LWRPitch" / "package.order"
    order.write_text("\ufeffg0\n" + order.read_text())
    assert load_plant("LWRPitch.LWR4PlusPitch", src).input_names == ["tau1", "tau2", "tau3"]
    load_plant.cache_clear()        # the process's memo; the on-disk cache is what is tested
    order.write_text(order.read_text() + "Missing\n")
    with pytest.raises(ModelicaError, match=r"package\.order:7: package LWRPitch lists 'Missing', which it does not "
                                            r"define \(no Missing\.mo, no Missing/package\.mo"):
        load_plant("LWRPitch.LWR4PlusPitch", src)
    # a word of package.mo that is no class or constant there (an annotation's) is no class either
    order.write_text(order.read_text().replace("Missing\n", "Documentation\n"))
    with pytest.raises(ModelicaError, match=r"package\.order:7: package LWRPitch lists 'Documentation'"):
        load_plant("LWRPitch.LWR4PlusPitch", src)


def test_syntax_error_names_file_and_line(tmp_path):
    src = _broken_copy(tmp_path, "tau_s = Ks*(delta - q_link);", "tau_s = Ks*(delta - q_link;")
    with pytest.raises(ModelicaError, match=r"ElasticJoint\.mo:\d+:\d+: Modelica syntax error"):
        load_plant("LWRPitch.LWR4PlusPitch", src)


@pytest.mark.parametrize("file,old,new,message", [
    # pymoca's parser accepted each of these without a word (found by mutating the sources, 2026-12-17)
    ("PlanarChain.mo", "end PlanarChain;", "end PlanarChainX;",
     r"PlanarChain\.mo:\d+: 'end PlanarChainX;' closes model PlanarChain \(opened at line 2\): a class must end "
     r"with its own name"),
    ("ElasticJoint.mo", "end ElasticJoint;", "end ElasticJoint;\nend Spring;",
     r"ElasticJoint\.mo:18: 'end Spring;' closes no class"),
    # the first line a typo: pymoca read nothing of the file, and the package was gone
    ("package.mo", "within;", "withinX;",
     r"package\.mo:1: Modelica syntax error: the parser read no package LWRPitch \(line 2\) from this file"),
])
def test_a_class_structure_that_pymoca_accepts_is_refused(tmp_path, file, old, new, message):
    src = _broken_copy(tmp_path, old, new, file=file)
    with pytest.raises(ModelicaError, match=message):
        load_plant("LWRPitch.LWR4PlusPitch", src)


def test_reduction_expression_is_refused_with_the_model_file(tmp_path):
    src = _broken_copy(
        tmp_path, "tj[k] = tau_j[k];", "tj[k] = tau_j[k] + 0*sum(l[i] for i in 1:n);", file="PlanarChain.mo"
    )
    with pytest.raises(ModelicaError, match=r"LWR4PlusPitch\.mo: pymoca cannot translate.*'i' is not declared "
                                            r"\(written at [^,]*PlanarChain\.mo:\d+\).*reduction"):
        load_plant("LWRPitch.LWR4PlusPitch", src)


def test_undeclared_name_is_named_with_where_it_is_written(tmp_path):
    src = _broken_copy(tmp_path, "J*der(ddelta) = tau_m", "J*der(ddeltaX) = tau_m")
    with pytest.raises(ModelicaError, match=r"the name 'ddeltaX' is not declared \(written at .*ElasticJoint\.mo:16\)"
                                            r"\. Either it is misspelt"):
        load_plant("LWRPitch.LWR4PlusPitch", src)


def test_parameter_ranges_come_from_the_modelica_declarations(tmp_path):
    from model import ParameterRangeError

    plant = load_plant("LWRPitch.LWR4PlusPitch")
    assert {v.name: v.min for v in plant.parameters}["I[2]"] == 0.0
    plant.parameter_vector({"m[2]": 0.0, "wrist.fc": 1.0})          # on and inside the bound
    with pytest.raises(ParameterRangeError, match=r"m\[2\] = -1 kg is outside its declared range \[0, inf\]; "
                                                  r"wrist.fc = -2 N.m is outside"):
        plant.parameter_vector({"m[2]": -1.0, "wrist.fc": -2.0})
    # a default that its own declaration excludes is an error of the model, named with its file
    src = _broken_copy(tmp_path, "wrist(Ks = 700.0, J = 0.39,", "wrist(Ks = 700.0, J = -0.39,", file="LWR4PlusPitch.mo")
    with pytest.raises(ModelicaError, match=r"LWR4PlusPitch\.mo: parameter 'wrist.J' = -0.39 is outside its "
                                            r"declared range \[0, inf\]"):
        load_plant("LWRPitch.LWR4PlusPitch", src)


def test_a_default_outside_its_range_is_named_before_the_structural_checks(tmp_path):
    # a negative rotor inertia failed the check that the rows are Lagrange's equations first, whose message
    # (a mass matrix that is not symmetric positive definite) hid the cause
    src = _broken_copy(tmp_path, 'Jr1(unit="kg.m2", min=0) = 2.0', 'Jr1(unit="kg.m2", min=0) = -2.0',
                       file="LWR4PlusPitch.mo")
    with pytest.raises(ModelicaError, match=r"LWR4PlusPitch\.mo: parameter 'Jr1' = -2 is outside its declared "
                                            r"range \[0, inf\]"):
        load_plant("LWRPitch.LWR4PlusPitch", src)


@pytest.mark.parametrize("old,new,message", [
    ("  tau_s = Ks*(delta - q_link);\n", "", r"71 equations for 72 unknowns; .*1 unknown\(s\) without an equation, "
                                            r"among .*wrist\.tau_s"),
    ("  der(delta) = ddelta;\n", "  der(delta) = ddelta;\n  tau_s = 3*ddelta;\n",
     r"73 equations for 72 unknowns; .*1 equation\(s\) too many, among those of wrist\.q_link, wrist\.tau_s, q3$"),
])
def test_an_unbalanced_model_names_the_variables(tmp_path, old, new, message):
    # it gave the counts alone: pymoca's equations carry no line numbers, so the unknowns are what can be named
    src = _broken_copy(tmp_path, old, new)
    with pytest.raises(ModelicaError, match=message):
        load_plant("LWRPitch.LWR4PlusPitch", src)


@pytest.mark.parametrize("file,old,new,message", [
    ("ElasticJoint.mo", "JointFriction(ddelta", "JointFrictionX(ddelta",
     r"Unknown function JointFrictionX \(written at .*ElasticJoint\.mo:16\)$"),
    ("LWR4PlusPitch.mo", "extends PlanarChain", "extends PlanarChainX",
     r"Extends name PlanarChainX not found in scope LWRPitch\.LWR4PlusPitch \(written at .*LWR4PlusPitch\.mo:7\)$"),
])
def test_an_undeclared_function_or_base_class_is_named_where_it_is_written(tmp_path, file, old, new, message):
    # followed before by a paragraph about unsupported for-loops and reductions, which did not apply
    src = _broken_copy(tmp_path, old, new, file=file)
    with pytest.raises(ModelicaError, match=message):
        load_plant("LWRPitch.LWR4PlusPitch", src)


def test_a_class_nested_in_a_files_packages_is_loaded(tmp_path):
    # the full-name hint below must not refuse a dotted name that the file layout does not show (review)
    src = tmp_path / "modelica"
    shutil.copytree(MODELICA_DIR, src)
    (src / "LWRPitch" / "Examples.mo").write_text(
        "within LWRPitch;\npackage Examples \"variants\"\n  package Variants \"nested\"\n"
        "    model StiffElbow \"the two-link arm with a stiffer elbow\"\n"
        "      extends LWRPitch.TwoLinkElasticElbow(elbow(Ks = 300.0));\n    end StiffElbow;\n"
        "  end Variants;\nend Examples;\n")
    plant = load_plant("LWRPitch.Examples.Variants.StiffElbow", src)
    assert dict(zip(plant.parameter_names, plant.parameter_vector()))["elbow.Ks"] == 300.0


def test_a_model_name_without_its_package_is_given_its_full_name():
    # pymoca failed on it with a paragraph about unsupported constructs
    with pytest.raises(ModelicaError, match=r"there is no class 'LWR4PlusPitch'; a model LWR4PlusPitch is defined "
                                            r"in .*LWR4PlusPitch\.mo: its full name is 'LWRPitch\.LWR4PlusPitch'"):
        load_plant("LWR4PlusPitch")


def test_loop_in_function_is_refused_with_file_and_line(tmp_path):
    # pymoca would translate this silently wrong; we refuse it instead
    src = _broken_copy(
        tmp_path,
        "  tau := b*w + fc*tanh(w/w_eps);",
        "  tau := 0;\n  for i in 1:2 loop\n    tau := tau + b*w;\n  end for;",
        file="JointFriction.mo",
    )
    with pytest.raises(ModelicaError, match=r"JointFriction\.mo:12: function JointFriction uses a for/while loop"):
        load_plant("LWRPitch.LWR4PlusPitch", src)


def test_unknown_model(tmp_path):
    with pytest.raises(ModelicaError, match="not defined"):
        load_plant("LWRPitch.NoSuchArm")
    # not a class name at all (--model ""): it had been looked up, "a model  is defined in ...ElasticJoint.mo"
    for name in ("", "LWRPitch.", "1abc"):
        with pytest.raises(ModelicaError, match=rf"'{re.escape(name)}' is not a Modelica class name"):
            load_plant(name)


def test_a_model_without_states_is_refused_naming_it():
    """LWRPitch.JointFriction (a friction law, no der()): a 0 x 0 mass matrix gave numpy's "zero-size array to
    reduction operation maximum", a traceback in the three CLIs."""
    with pytest.raises(ModelicaError, match=r"JointFriction.*the model has no states \(no der\(\) of any variable\)"):
        load_plant("LWRPitch.JointFriction")


def test_nonlinear_block_names_the_variable(tmp_path):
    src = _broken_copy(tmp_path, "J*der(ddelta) = tau_m", "J*der(ddelta)^2 = tau_m")
    with pytest.raises(ModelicaError, match=r"determine der\(wrist\.ddelta\) are nonlinear"):
        load_plant("LWRPitch.LWR4PlusPitch", src)
