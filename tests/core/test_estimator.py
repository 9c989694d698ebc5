"""InputEstimator: converges to the inverse of a known static h; the documented Euler bound holds."""

from __future__ import annotations

import numpy as np
import pytest

from common.config import build
from common.errors import ConfigError, InputError, NumericalError
from core.control.estimator import EstimatorParams, InputEstimator
from core.control.sindy import SindyModel, feature_names

DT = 0.02
LOWER, UPPER = -np.ones(6), np.ones(6)
#: the estimator these tests' closed forms are written for: every residual weighted, no centring, J at (x, u), the
#: plain step (no backtracking); the shipped defaults (EstimatorParams) are the calibrated arm's
REFERENCE_ESTIMATOR = dict(gamma=(20.0,), damping_mu=0.01, residual_weights=(1.0,), centring_gain_per_s=0.0,
                           jacobian="state", backtracking_steps=0)


def estimator_params(**kw) -> EstimatorParams:
    """The reference estimator (:data:`REFERENCE_ESTIMATOR`) with ``kw``."""
    return EstimatorParams(**{**REFERENCE_ESTIMATOR, **kw})


def static_model(b1: np.ndarray, quad: float = 0.03) -> SindyModel:
    """h(u) = B1 u + g(u), no state dependence (x_dot = h(u))."""
    names = feature_names(6, 6)
    col = {n: i for i, n in enumerate(names)}
    xi = np.zeros((6, len(names)))
    for i in range(6):
        for j in range(6):
            xi[i, col[f"u{j}"]] = b1[i, j]
    xi[0, col["u0^2"]] = quad
    xi[1, col["u1 u2"]] = -quad
    xi[4, col["u3 u5"]] = quad
    return SindyModel(xi)


B1 = 0.1 * np.eye(6) + np.random.default_rng(5).uniform(-0.02, 0.02, (6, 6))


class TanhMap:
    """A non-polynomial static map h(u) = W tanh(u) with an analytic inverse."""

    n_x = 6
    n_u = 6

    def __init__(self, w: np.ndarray):
        self.w = w

    def h_and_jacobian_u(self, x, u):
        return self.w @ np.tanh(u), self.w * (1.0 - np.tanh(u) ** 2)[None, :]


def iterate(est: InputEstimator, v: np.ndarray, u0: np.ndarray, n: int) -> np.ndarray:
    u = u0
    for _ in range(n):
        u = est.step(np.zeros(6), u, v, DT)
    return u


@pytest.mark.parametrize("method, gamma", [("dls", 20.0), ("transpose", 4000.0)])
def test_converges_to_the_inverse_of_a_static_map(method, gamma):
    model = static_model(B1)
    est = InputEstimator(estimator_params(gamma=gamma, method=method, damping_mu=1e-3), model, LOWER, UPPER)
    u_star = np.array([0.3, -0.2, 0.5, 0.1, -0.6, 0.25])
    v = model.h(np.zeros(6), u_star)
    assert est.stability_number(np.zeros(6), u_star, DT) < 2.0
    u = iterate(est, v, np.zeros(6), 400)
    np.testing.assert_allclose(u, u_star, atol=1e-6)
    np.testing.assert_allclose(model.h(np.zeros(6), u), v, atol=1e-9)


def test_dls_converges_at_rate_gamma():
    """With mu -> 0 and full-rank J the residual shrinks by (1 - dt gamma) per step near u*."""
    model = static_model(B1, quad=0.0)  # linear: the contraction factor is exact
    gamma = 10.0
    est = InputEstimator(estimator_params(gamma=gamma, damping_mu=0.0), model, LOWER, UPPER)
    v = model.h(np.zeros(6), np.full(6, 0.1))
    u = np.zeros(6)
    r0 = np.linalg.norm(v - model.h(np.zeros(6), u))
    for _ in range(10):
        u = est.step(np.zeros(6), u, v, DT)
    r10 = np.linalg.norm(v - model.h(np.zeros(6), u))
    assert r10 / r0 == pytest.approx((1 - DT * gamma) ** 10, rel=1e-9)


def test_non_polynomial_map():
    w = 0.1 * np.eye(6) + 0.01
    est = InputEstimator(estimator_params(gamma=20.0), TanhMap(w), LOWER, UPPER)
    u_star = np.array([0.4, -0.3, 0.2, 0.0, -0.5, 0.6])
    v = w @ np.tanh(u_star)
    u = iterate(est, v, np.zeros(6), 300)
    np.testing.assert_allclose(u, np.arctanh(np.linalg.solve(w, v)), atol=1e-6)


def test_euler_stability_bound_for_the_transpose_method():
    """Linear h = B1 u: dt gamma s_max^2 is the documented number; < 2 converges, > 2 diverges."""
    model = static_model(B1, quad=0.0)
    s_max = np.linalg.svd(B1, compute_uv=False).max()
    u_star = np.full(6, 0.05)
    v = model.h(np.zeros(6), u_star)
    wide = (-1e6 * np.ones(6), 1e6 * np.ones(6))  # no projection in the way
    for ratio, converges in ((1.9, True), (2.1, False)):
        gamma = ratio / (DT * s_max**2)
        est = InputEstimator(estimator_params(gamma=gamma, method="transpose"), model, *wide)
        assert est.stability_number(np.zeros(6), u_star, DT) == pytest.approx(ratio, rel=1e-9)
        u = iterate(est, v, np.zeros(6), 2000)
        err = np.abs(u - u_star).max()
        assert (err < 1e-6) if converges else (err > 1.0), (ratio, err)


def test_dls_scalar_gamma_bound_is_dt_gamma():
    model = static_model(B1)
    est = InputEstimator(estimator_params(gamma=30.0, damping_mu=0.0), model, LOWER, UPPER)
    assert est.stability_number(np.zeros(6), np.full(6, 0.2), DT) == pytest.approx(DT * 30.0, rel=1e-9)


def test_projection_onto_limits():
    model = static_model(B1)
    est = InputEstimator(estimator_params(gamma=20.0), model, LOWER, UPPER)
    v = model.h(np.zeros(6), np.full(6, 3.0))  # needs u outside the limits
    u = np.zeros(6)
    for _ in range(300):
        u = est.step(np.zeros(6), u, v, DT)
        assert (u >= LOWER).all() and (u <= UPPER).all()
    assert np.isclose(np.abs(u), 1.0).any()


def test_singular_jacobian():
    b1 = B1.copy()
    b1[:, 2] = 0.0  # servo 2 has no effect
    model = static_model(b1, quad=0.0)
    est = InputEstimator(estimator_params(gamma=20.0, damping_mu=0.01), model, LOWER, UPPER)
    u = iterate(est, np.full(6, 0.05), np.zeros(6), 50)
    assert np.isfinite(u).all() and u[2] == 0.0
    undamped = InputEstimator(estimator_params(gamma=20.0, damping_mu=0.0), static_model(np.zeros((6, 6)), 0.0),
                              LOWER, UPPER)
    with pytest.raises(NumericalError):
        undamped.step(np.zeros(6), np.zeros(6), np.ones(6), DT)


def test_bad_input():
    est = InputEstimator(estimator_params(), static_model(B1), LOWER, UPPER)
    with pytest.raises(InputError):
        est.step(np.zeros(6), np.zeros(6), np.array([0, 0, np.nan, 0, 0, 0]), DT)
    with pytest.raises(InputError):
        est.step(np.zeros(6), np.zeros(5), np.zeros(6), DT)
    with pytest.raises(InputError):
        est.step(np.zeros(6), np.zeros(6), np.zeros(6), -DT)


def test_params():
    assert EstimatorParams(gamma=5).gamma == (5.0,)
    assert build(EstimatorParams, {"gamma": [1, 2, 3, 4, 5, 6], "method": "transpose"}).gamma == (1, 2, 3, 4, 5, 6)
    with pytest.raises(ConfigError, match="valid: dls, transpose"):
        EstimatorParams(method="pinv")
    with pytest.raises(ConfigError):
        EstimatorParams(gamma=(1.0, float("nan")))
    with pytest.raises(ConfigError):
        EstimatorParams(damping_mu=-1.0)
    with pytest.raises(ConfigError, match="need 1 or 6"):
        InputEstimator(estimator_params(gamma=(1.0, 2.0)), static_model(B1), LOWER, UPPER)
    with pytest.raises(ConfigError):
        InputEstimator(estimator_params(), static_model(B1), UPPER, LOWER)


def test_zero_residual_weight_leaves_that_component_free():
    """With W = diag(1,1,1,1,1,0) the estimator solves only the first five rows: the map of a 6x6 W J has
    a one-dimensional null space and the sixth rate is whatever the solution gives (not chased)."""
    w = np.eye(6) + np.random.default_rng(2).uniform(-0.1, 0.1, (6, 6))
    est = InputEstimator(estimator_params(gamma=20.0, damping_mu=1e-4, residual_weights=(1, 1, 1, 1, 1, 0)),
                         TanhMap(w), LOWER, UPPER)
    v = np.array([0.2, -0.1, 0.15, 0.05, -0.2, 5.0])  # the last target is unreachable: ignored
    u = iterate(est, v, np.zeros(6), 400)
    h, _ = TanhMap(w).h_and_jacobian_u(None, u)
    np.testing.assert_allclose(h[:5], v[:5], atol=1e-4)
    assert abs(h[5]) < 1.0  # not driven to 5


def test_null_space_centring_pulls_back_without_disturbing_the_weighted_rates():
    w = np.eye(6) + np.random.default_rng(3).uniform(-0.1, 0.1, (6, 6))
    params = estimator_params(gamma=20.0, damping_mu=1e-4, residual_weights=(1, 1, 1, 1, 0, 0), centring_gain_per_s=2.0)
    est = InputEstimator(params, TanhMap(w), LOWER, UPPER)
    est.set_centre(np.zeros(6))
    v = np.array([0.2, -0.1, 0.15, 0.05, 0.0, 0.0])
    free = InputEstimator(estimator_params(gamma=20.0, damping_mu=1e-4, residual_weights=(1, 1, 1, 1, 0, 0)),
                          TanhMap(w), LOWER, UPPER)
    u0 = np.array([0.0, 0.0, 0.0, 0.0, 0.6, -0.6])  # start away from the centre in the free directions
    u_c = iterate(est, v, u0, 800)
    u_f = iterate(free, v, u0, 800)
    for u in (u_c, u_f):
        h, _ = TanhMap(w).h_and_jacobian_u(None, u)
        np.testing.assert_allclose(h[:4], v[:4], atol=1e-3)
    assert np.linalg.norm(u_c) < np.linalg.norm(u_f) - 0.1  # centring removed the null-space offset


def test_weights_with_zero_need_damping():
    with pytest.raises(ConfigError, match="damping_mu"):
        EstimatorParams(damping_mu=0.0, residual_weights=(1, 0))
    with pytest.raises(ConfigError):
        EstimatorParams(residual_weights=(-1.0,))


def test_centre_jacobian_step_uses_J_at_the_centre_and_converges_to_the_inverse():
    """jacobian = "centre": M from J0 = dh/du at the centre command, h(u_k) in the residual; the fixed point
    is still h(u) = v (the exact inverse), reached while J(u) M(J0) stays in the right half plane."""
    w = 0.1 * np.eye(6) + 0.01
    mu = 1e-3
    est = InputEstimator(estimator_params(gamma=20.0, damping_mu=mu, jacobian="centre"), TanhMap(w), LOWER, UPPER)
    centre = np.full(6, 0.1)
    est.set_centre(centre)
    j0 = w * (1.0 - np.tanh(centre) ** 2)[None, :]
    np.testing.assert_allclose(est.jacobian_centre, j0)
    u = np.array([0.4, -0.3, 0.2, 0.0, -0.5, 0.6])
    v = np.full(6, 0.02)
    h = w @ np.tanh(u)
    expected = u + DT * 20.0 * j0.T @ np.linalg.solve(j0 @ j0.T + mu**2 * np.eye(6), v - h)
    np.testing.assert_allclose(est.step(np.zeros(6), u, v, DT), expected, rtol=1e-12)
    # the number the Euler bound is stated for: dt max|eig(gamma J(u) M(J0))|
    j = w * (1.0 - np.tanh(u) ** 2)[None, :]
    m0 = j0.T @ np.linalg.inv(j0 @ j0.T + mu**2 * np.eye(6))
    assert est.stability_number(np.zeros(6), u, DT) == pytest.approx(
        DT * np.abs(np.linalg.eigvals(20.0 * j @ m0)).max(), rel=1e-9)
    u_star = np.array([0.4, -0.3, 0.2, 0.0, -0.5, 0.6])
    v = w @ np.tanh(u_star)
    u = iterate(est, v, np.zeros(6), 600)
    np.testing.assert_allclose(u, u_star, atol=1e-6)


def test_centre_jacobian_is_evaluated_at_the_models_operating_point():
    model = static_model(B1)
    xi = model.coefficients.copy()
    names = feature_names(6, 6)
    xi[0, names.index("x0 u0")] = 0.05  # J depends on x: dh0/du0 = B1[0, 0] + 0.05 x~0
    model = SindyModel(xi, x_ref=np.full(6, 0.3))
    est = InputEstimator(estimator_params(jacobian="centre"), model, LOWER, UPPER)
    est.set_centre(np.full(6, 0.2))
    np.testing.assert_allclose(est.jacobian_centre, model.jacobian_u(np.full(6, 0.3), np.full(6, 0.2)))
    assert abs(est.jacobian_centre[0, 0] - model.jacobian_u(np.zeros(6), np.full(6, 0.2))[0, 0]) > 1e-3
    with pytest.raises(ConfigError, match="valid: state, centre"):
        EstimatorParams(jacobian="somewhere")


class FlippedMap:
    """h(u) = w u0 (1 - u0) in the first component: dh/du0 = w (1 - 2 u0) turns round at u0 = 1/2."""

    n_x = 6
    n_u = 6

    def h_and_jacobian_u(self, x, u):
        h = np.zeros(6)
        h[0] = u[0] * (1.0 - u[0])
        h[1:] = 0.1 * u[1:]
        jac = np.diag([1.0 - 2.0 * u[0], 0.1, 0.1, 0.1, 0.1, 0.1])
        return h, jac


def test_backtracking_never_steps_where_the_model_residual_grows():
    """With J frozen at the centre u0 = 0 (slope +1) and a target rate above the map's maximum (1/4 at
    u0 = 1/2), the plain step walks u0 past the maximum and on, where the residual grows again; with
    backtracking the residual never increases and u0 stays at the maximum."""
    big = (-10 * np.ones(6), 10 * np.ones(6))
    v = np.array([0.5, 0, 0, 0, 0, 0])
    plain = InputEstimator(estimator_params(gamma=20.0, damping_mu=1e-3, jacobian="centre"), FlippedMap(), *big)
    safe = InputEstimator(estimator_params(gamma=20.0, damping_mu=1e-3, jacobian="centre", backtracking_steps=4),
                          FlippedMap(), *big)
    for est in (plain, safe):
        est.set_centre(np.zeros(6))
    u_p, u_s = np.zeros(6), np.zeros(6)
    residuals = []
    for _ in range(200):
        u_p = plain.step(np.zeros(6), u_p, v, DT)
        u_s = safe.step(np.zeros(6), u_s, v, DT)
        residuals.append(abs(v[0] - FlippedMap().h_and_jacobian_u(None, u_s)[0][0]))
    assert u_p[0] > 2.0  # ran away past the maximum (the snapping mechanism in one dimension)
    # an accepted step may cross the maximum to a point of no larger residual: at most one step
    # dt gamma |v - h| = 0.1 away from it
    assert u_s[0] == pytest.approx(0.5, abs=0.1)
    assert all(b <= a + 1e-15 for a, b in zip(residuals, residuals[1:], strict=False))
    with pytest.raises(ConfigError):
        EstimatorParams(backtracking_steps=-1)
