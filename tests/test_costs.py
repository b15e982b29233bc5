"""Cost derivatives against finite differences, weighting semantics and the quadratic form."""

import numpy as np
import pytest

from gps_idg.maths.action_costs import CoshControlCost, DisturbancePenalty, TorqueCost
from gps_idg.maths.costs import CostSum, TrajectoryCost, quadratic_form
from gps_idg.maths.state_costs import (
    FkEndEffectorCost,
    SmoothAbsStateCost,
    StateEndEffectorCost,
    StateQuadraticCost,
    ramp_multiplier,
)

T, dX, dU, dV = 6, 5, 3, 2


def points_map(x):
    """A nonlinear two-link-like points map p(x) [.., 4] with exact J and H."""
    a, b = x[..., 0], x[..., 1]
    p = np.stack([np.cos(a) + 0.5 * np.cos(a + b), np.sin(a) + 0.5 * np.sin(a + b),
                  x[..., 2] * x[..., 3], x[..., 4] ** 2], axis=-1)
    J = np.zeros(x.shape[:-1] + (4, dX))
    H = np.zeros(x.shape[:-1] + (4, dX, dX))
    s1, c1, s12, c12 = np.sin(a), np.cos(a), np.sin(a + b), np.cos(a + b)
    J[..., 0, 0], J[..., 0, 1] = -s1 - 0.5 * s12, -0.5 * s12
    J[..., 1, 0], J[..., 1, 1] = c1 + 0.5 * c12, 0.5 * c12
    J[..., 2, 2], J[..., 2, 3] = x[..., 3], x[..., 2]
    J[..., 3, 4] = 2 * x[..., 4]
    H[..., 0, 0, 0] = -c1 - 0.5 * c12
    H[..., 0, 0, 1] = H[..., 0, 1, 0] = H[..., 0, 1, 1] = -0.5 * c12
    H[..., 1, 0, 0] = -s1 - 0.5 * s12
    H[..., 1, 0, 1] = H[..., 1, 1, 0] = H[..., 1, 1, 1] = -0.5 * s12
    H[..., 2, 2, 3] = H[..., 2, 3, 2] = 1.0
    H[..., 3, 4, 4] = 2.0
    return p, J, H


def terms():
    rng = np.random.default_rng(0)
    tgt3 = rng.normal(size=3)
    tgt4 = rng.normal(size=4)
    return {
        "torque": TorqueCost(np.array([1.0, 2.0, 0.5])),
        "cosh": CoshControlCost(alpha=0.7, wu=np.array([1.0, -0.5, 0.3])),
        "cosh_elementwise": CoshControlCost(alpha=0.7, wu=np.array([1.0, -0.5, 0.3]),
                                            elementwise=True),
        "dist_quadratic": DisturbancePenalty(gamma=2.0, wv=np.array([1.0, 3.0])),
        "dist_cosh": DisturbancePenalty(gamma=2.0, form="cosh", alpha=0.5, elementwise=False,
                                        wv=np.array([1.0, 0.4])),
        "dist_cosh_elementwise": DisturbancePenalty(gamma=2.0, form="cosh", alpha=0.5),
        "state_quadratic": StateQuadraticCost(tgt3, wx=np.array([1.0, 2.0, 3.0]), index=(0, 2, 4)),
        "smooth_abs": SmoothAbsStateCost(tgt3, wx=np.array([1.0, 1.0, 0.8]), alpha=0.1,
                                         index=(0, 1, 2)),
        "ee_state_log": StateEndEffectorCost(tgt3, wp=np.array([1.0, 2.0, 0.5]), l1=1.0, l2=1e-2,
                                             alpha=1e-3, norm="log_l2", ramp="linear",
                                             wp_final_multiplier=5.0, index=(1, 3, 4)),
        "ee_state_l1l2": StateEndEffectorCost(tgt3, wp=1.0, l1=0.5, l2=2.0, alpha=1e-2,
                                              norm="l1_l2", ramp="quadratic", index=(0, 1, 2)),
        "ee_fk_exact": FkEndEffectorCost(tgt4, wp=np.array([1.0, 1.0, 0.5, 2.0]), l1=1.0, l2=1.0,
                                         alpha=1e-2, norm="log_l2", points=points_map),
    }


def numeric_derivatives(term, x, u, v, h=1e-6):
    """Central differences: gradient from l, Hessian from the analytic gradient."""
    z = np.concatenate([x, u, v], axis=-1)

    def split(z):
        return z[..., :dX], z[..., dX:dX + dU], z[..., dX + dU:]

    def grad(z):
        d = term(*split(z))
        return np.concatenate([d.lx, d.lu], axis=-1)

    n = z.shape[-1]
    g = np.zeros(z.shape)
    Hm = np.zeros(z.shape + (n,))
    for i in range(n):  # each step's cost depends on that step's z only: perturb all steps at once
        e = np.zeros(n)
        e[i] = h
        g[..., i] = (term(*split(z + e)).l - term(*split(z - e)).l) / (2 * h)
        Hm[..., :, i] = (grad(z + e) - grad(z - e)) / (2 * h)
    return g, Hm


@pytest.mark.parametrize("name", list(terms()))
def test_derivatives_match_finite_differences(name):
    term = terms()[name]
    rng = np.random.default_rng(1)
    x, u, v = rng.normal(size=(2, T, dX)), rng.normal(size=(2, T, dU)), rng.normal(size=(2, T, dV))
    d = term(x, u, v)
    assert d.l.shape == (2, T) and d.lu.shape == (2, T, dU + dV) and d.dV == dV
    g, Hm = numeric_derivatives(term, x, u, v)
    analytic_g = np.concatenate([d.lx, d.lu], axis=-1)
    top = np.concatenate([d.lxx, np.swapaxes(d.lux, -1, -2)], axis=-1)
    analytic_H = np.concatenate([top, np.concatenate([d.lux, d.luu], axis=-1)], axis=-2)
    scale = 1.0 + np.abs(analytic_g).max()
    np.testing.assert_allclose(analytic_g, g, atol=1e-6 * scale)
    np.testing.assert_allclose(analytic_H, Hm, atol=1e-5 * (1.0 + np.abs(analytic_H).max()))
    np.testing.assert_allclose(analytic_H, np.swapaxes(analytic_H, -1, -2), atol=1e-12)
    assert np.abs(analytic_g).max() > 0


def test_cosh_hessian_is_rank_one_and_blocks_split():
    rng = np.random.default_rng(2)
    x, u, v = rng.normal(size=(T, dX)), rng.normal(size=(T, dU)), rng.normal(size=(T, dV))
    d = CoshControlCost(alpha=1.0, wu=np.array([1.0, 2.0, 3.0]))(x, u, v)
    assert (np.linalg.matrix_rank(d.luu[:, :dU, :dU]) == 1).all()
    s = u @ np.array([1.0, 2.0, 3.0])
    np.testing.assert_allclose(d.luu[:, :dU, :dU], np.cosh(s)[:, None, None]
                               * np.outer([1.0, 2.0, 3.0], [1.0, 2.0, 3.0]))
    p = DisturbancePenalty(gamma=3.0)(x, u, v)
    np.testing.assert_allclose(p.lv, -3.0 * v)
    np.testing.assert_allclose(p.lvv, np.broadcast_to(-3.0 * np.eye(dV), (T, dV, dV)))
    assert p.lvu.shape == (T, dV, dU) and p.lvx.shape == (T, dV, dX)
    m = p.minimiser()
    assert m.lu.shape == (T, dU) and m.dV == 0 and np.all(m.lu == 0)
    with pytest.raises(ValueError):
        DisturbancePenalty(gamma=1.0)(x, u)


def test_ramps_follow_gps_semantics():
    np.testing.assert_allclose(ramp_multiplier("constant", 4, 10.0), [1, 1, 1, 10])
    np.testing.assert_allclose(ramp_multiplier("linear", 4), [0.25, 0.5, 0.75, 1.0])
    np.testing.assert_allclose(ramp_multiplier("quadratic", 2, 2.0), [0.25, 2.0])
    np.testing.assert_allclose(ramp_multiplier("final_only", 3, 7.0), [0, 0, 7])
    x = np.ones((4, dX))
    c = StateEndEffectorCost(np.zeros(2), l1=0.0, l2=1.0, ramp="final_only",
                             wp_final_multiplier=3.0, index=(0, 1))
    np.testing.assert_allclose(c(x, np.zeros((4, dU))).l, [0, 0, 0, 3.0])  # 0.5 * 3 * (1 + 1)


def test_norm_values():
    x = np.zeros((1, dX))
    x[0, :2] = [3.0, 4.0]  # distance 5
    u = np.zeros((1, dU))
    log = StateEndEffectorCost(np.zeros(2), l1=2.0, l2=1.0, alpha=1e-5, norm="log_l2", index=(0, 1))
    l1l2 = StateEndEffectorCost(np.zeros(2), l1=2.0, l2=1.0, alpha=1e-5, norm="l1_l2", index=(0, 1))
    np.testing.assert_allclose(log(x, u).l, 0.5 * 25 + np.log(25 + 1e-5))
    np.testing.assert_allclose(l1l2(x, u).l, 0.5 * 25 + 2 * np.sqrt(25 + 1e-5))
    sa = SmoothAbsStateCost(np.zeros(2), alpha=0.0, index=(0, 1))
    np.testing.assert_allclose(sa(x, u).l, 5.0)


def test_fk_without_point_hessian_is_gauss_newton():
    rng = np.random.default_rng(3)
    x, u = rng.normal(size=(T, dX)), rng.normal(size=(T, dU))
    tgt = rng.normal(size=4)
    exact = FkEndEffectorCost(tgt, l1=0.0, l2=1.0, points=points_map)(x, u)
    gn = FkEndEffectorCost(tgt, l1=0.0, l2=1.0, points=lambda x: points_map(x)[:2])(x, u)
    np.testing.assert_allclose(gn.lx, exact.lx)
    p, J, _ = points_map(x)
    np.testing.assert_allclose(gn.lxx, np.swapaxes(J, -1, -2) @ J)
    assert np.abs(gn.lxx - exact.lxx).max() > 1e-3


def test_cost_sum_and_trajectory_cost():
    rng = np.random.default_rng(4)
    xs, us = rng.normal(size=(2, T + 1, dX)), rng.normal(size=(2, T, dU))
    tq, sa = TorqueCost(1.0), SmoothAbsStateCost(np.zeros(3), index=(0, 1, 2))
    run = CostSum(("torque", tq, 1e-2), ("pose", sa, 2.0))
    fin = CostSum(("final", StateQuadraticCost(np.zeros(dX), wx=10.0), 1.0))
    cost = TrajectoryCost(run, fin)
    r, f = cost(xs, us)
    np.testing.assert_allclose(r.l, 1e-2 * tq(xs[:, :-1], us).l + 2.0 * sa(xs[:, :-1], us).l)
    np.testing.assert_allclose(f.l, 5.0 * np.sum(xs[:, -1] ** 2, axis=-1))
    np.testing.assert_allclose(f.lx, 10.0 * xs[:, -1])
    assert f.lu.shape == (2, 0)
    np.testing.assert_allclose(cost.total(xs, us), r.l.sum(-1) + f.l)
    vals = run.values(xs[:, :-1], us)
    assert set(vals) == {"torque", "pose"}
    with pytest.raises(ValueError):
        CostSum(("a", tq, 1.0), ("a", sa, 1.0))


def test_quadratic_form_reproduces_expansion():
    rng = np.random.default_rng(5)
    x, u, v = rng.normal(size=(T, dX)), rng.normal(size=(T, dU)), rng.normal(size=(T, dV))
    term = CostSum(("s", SmoothAbsStateCost(np.zeros(3), alpha=0.5, index=(0, 1, 2)), 1.0),
                   ("c", CoshControlCost(alpha=1.0, wu=0.3, elementwise=True), 1.0),
                   ("d", DisturbancePenalty(gamma=2.0), 1.0))
    d = term(x, u, v)
    Cm, cv = quadratic_form(d, x, u, v)
    assert Cm.shape == (T, dX + dU + dV, dX + dU + dV)
    z = np.concatenate([x, u, v], -1)
    dz = 1e-3 * rng.normal(size=z.shape)
    zn = z + dz
    model = 0.5 * np.einsum("ti,tij,tj->t", zn, Cm, zn) + np.einsum("ti,ti->t", zn, cv)
    model0 = 0.5 * np.einsum("ti,tij,tj->t", z, Cm, z) + np.einsum("ti,ti->t", z, cv)
    actual = term(zn[:, :dX], zn[:, dX:dX + dU], zn[:, dX + dU:]).l - d.l
    np.testing.assert_allclose(model - model0, actual, atol=1e-8)
    # The gradient of the quadratic model at z is [lx; lu].
    np.testing.assert_allclose((Cm @ z[..., None])[..., 0] + cv, np.concatenate([d.lx, d.lu], -1),
                               atol=1e-12)
