"""Hand-assembled derivatives of the planner's NLPs against CasADi's automatic ones.

The onset/charging NLP gives IPOPT a Hessian of the Lagrangian built for one checkpoint and summed
over the checkpoints (charging.OnsetProblem.hess_lag); it must equal the Hessian of
lam_f f + lam_g^T g that CasADi derives from the NLP itself, on every chain.
"""
import casadi as ca
import numpy as np
import pytest

from model import load_plant
from planner.charging import OnsetProblem
from planner.dynamics import build_dynamics

CHAINS = [("LWRPitch.LWR4PlusPitch", "wrist.Ks"), ("LWRPitch.TwoLinkElasticElbow", "elbow.Ks")]


@pytest.mark.parametrize("model,ks", CHAINS)
def test_onset_hessian_of_lagrangian_matches_casadi(model, ks):
    plant = load_plant(model)
    dyn = build_dynamics(plant, ks)
    op = OnsetProblem(dyn, 11, 6)
    n, npos, nu = len(dyn.link_idx), dyn.npos, dyn.nu
    rng = np.random.default_rng(1)
    q_j = rng.uniform(-0.5, 0.5, n) + 0.3
    vals = dict(qe=q_j, ve=rng.normal(0, 0.5, n), ae=rng.normal(0, 2, n), m0=[0.1, 0.3, -2.0],
                p=plant.parameter_vector({}), qmin=-2 * np.ones(npos), qmax=3 * np.ones(npos), vmax=3 * np.ones(npos),
                taumax=np.full(nu, 50.0), ratemax=np.full(nu, 900.0), zmin=[0.05])
    pv = op.pack(vals)
    x0 = np.r_[q_j + 0.1, (np.tile(q_j, op.D - 7) + rng.normal(0, 0.2, n * (op.D - 7))), 0.4]
    ng = op.nlp["g"].numel()
    lam_g = rng.normal(size=ng)
    lf, lg = ca.MX.sym("lf"), ca.MX.sym("lg", ng)
    lag = lf * op.nlp["f"] + ca.dot(lg, op.nlp["g"])
    auto = ca.Function("h", [op.nlp["x"], op.nlp["p"], lf, lg], [ca.triu(ca.hessian(lag, op.nlp["x"])[0])])
    H_auto = np.array(auto(x0, pv, 0.7, lam_g))
    H_ours = np.array(op.hess_lag(x0, pv, 0.7, lam_g))
    assert np.max(np.abs(H_auto)) > 1.0          # a non-trivial point: the comparison means something
    np.testing.assert_allclose(H_ours, H_auto, rtol=0, atol=1e-9 * np.max(np.abs(H_auto)))
    # each multiplier block reaches the Hessian (a dropped block would pass with lam_g = 0 there)
    for label, m in op.gnames:
        i = sum(k for _, k in op.gnames[: op.gnames.index((label, m))])
        lam_b = np.zeros(ng)
        lam_b[i: i + m] = lam_g[i: i + m]
        np.testing.assert_allclose(np.array(op.hess_lag(x0, pv, 0.0, lam_b)), np.array(auto(x0, pv, 0.0, lam_b)),
                                   rtol=0, atol=1e-9 * max(1.0, np.max(np.abs(H_auto))), err_msg=label)


def test_the_integral_of_y_and_its_hermite_midpoints_on_a_known_solution():
    """stage2._integrate_Y, eq. (10) as dY/ds = dth (A Y + Bc): RK4 at the nodes, the slopes there, and Y at the
    interval midpoints (where the path constraints are imposed) by the cubic Hermite interpolant. On
    dY/ds = a Y + b (A, Bc constant), Y = (Y0 + b/a) exp(a s) - b/a: a flipped sign of the midpoint's slope term
    had passed every planner test, the 1 kHz re-check absorbing it."""
    from planner.stage2 import _integrate_Y

    K, dth, a, b, y0 = 16, 1.5, 0.8, -0.3, 2.0
    Y, fn, Yf = _integrate_Y(dth, [a] * (2 * K + 1), [b] * (2 * K + 1), y0, K)
    s = np.linspace(0, 1, 2 * K + 1)
    exact = (y0 + b / a) * np.exp(a * dth * s) - b / a
    np.testing.assert_allclose(np.array(ca.DM(ca.vertcat(*Y))).ravel(), exact[::2], rtol=1e-6)
    np.testing.assert_allclose(np.array(ca.DM(ca.vertcat(*fn))).ravel(), dth * (a * exact[::2] + b), rtol=1e-6)
    np.testing.assert_allclose(np.array(ca.DM(Yf)).ravel(), exact, rtol=2e-6)
