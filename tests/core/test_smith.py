"""The learned Smith predictor: training-pair alignment tick by tick, and learning a delayed plant."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from common.errors import InputError
from core.predict.features import FeatureParams
from core.predict.smith import LearnedSmithPredictor, PredictorParams

D = 7


def _params(method: str = "ldn3") -> PredictorParams:
    return replace(PredictorParams(), horizon_ticks=D, features=FeatureParams(method=method))


def test_training_pair_alignment_tick_by_tick():
    """The pair formed at tick k is exactly (z_{k-D}, N_y (x_k - x_{k-D})) with the z buffered at k-D."""
    pred = LearnedSmithPredictor(_params("hist3"), n_servos=6, dt_s=0.02)
    scale = np.asarray(pred.params.normalisation.target_scale)
    rng = np.random.default_rng(1)
    zs, xs = {}, {}
    for k in range(40):
        x = rng.normal(size=6) * 0.01
        v = rng.normal(size=6) * 0.01
        u = rng.normal(size=6) * 0.1
        z, pair = pred.prepare(k, x, v, u)
        zs[k], xs[k] = z, x
        if k < D:
            assert pair is None
        else:
            assert pair.tick == k
            np.testing.assert_array_equal(pair.z, zs[k - D])
            np.testing.assert_allclose(pair.y, (x - xs[k - D]) / scale, rtol=0, atol=1e-15)
        # z_k carries x_k - x_0 first, so the buffered z really is the one of tick k - D
        np.testing.assert_allclose(z[:6] * np.asarray(pred.params.normalisation.pose_scale), x - xs[0],
                                   atol=1e-15)


def test_pairs_only_from_ticks_exactly_d_apart_across_a_gap():
    pred = LearnedSmithPredictor(_params("hist3"), n_servos=6, dt_s=0.02)
    ticks = [0, 1, 2, 3, 5, 6, 7, 8, 9, 10, 11, 12, 13]  # tick 4 missing
    got = {}
    for k in ticks:
        _, pair = pred.prepare(k, np.full(6, 0.001 * k), np.zeros(6), np.zeros(6))
        got[k] = pair
    assert got[7] is not None and got[8] is not None  # partners 0 and 1 exist
    assert got[11] is None  # its partner, tick 4, was missed
    assert got[12] is not None
    with pytest.raises(InputError, match="not after"):
        pred.prepare(12, np.zeros(6), np.zeros(6), np.zeros(6))


def test_untrained_prediction_is_zero_and_bad_input_rejected():
    pred = LearnedSmithPredictor(_params(), n_servos=6, dt_s=0.02)
    p = pred.step(0, np.zeros(6), np.zeros(6), np.zeros(6))
    assert not p.trained and np.all(p.correction == 0) and np.all(p.variance > 0)
    with pytest.raises(InputError):
        pred.step(1, np.full(6, np.nan), np.zeros(6), np.zeros(6))
    with pytest.raises(InputError):
        pred.step(1, np.zeros(6), np.zeros(5), np.zeros(6))
    # nothing was consumed by the rejected calls: tick 1 is still accepted
    pred.step(1, np.zeros(6), np.zeros(6), np.zeros(6))


class DelayedPlant:
    """A nonlinear 6-output plant with a 7-tick input delay (same convention as the simulated arm).

    x_dot = -a (x - g(u_{k-D+1})) with g(u) = W tanh(u) + c (u0 u1, u2^2, ...), so x_{k+D} - x_k depends
    on x_k and the last D commands; u_k first shows in x_{k+D}.
    """

    def __init__(self, seed: int) -> None:
        rng = np.random.default_rng(seed)
        self.W = rng.normal(size=(6, 6)) * 0.012
        self.a = 2.5
        self.fifo = [np.zeros(6)] * (D - 1)
        self.x = np.zeros(6)

    def g(self, u):
        quad = np.array([u[0] * u[1], u[2] ** 2, u[3] * u[4], u[5] ** 2, u[0] * u[5], u[1] ** 2])
        return self.W @ np.tanh(u) + 0.006 * quad

    def step(self, u, dt=0.02):
        self.fifo.append(u.copy())
        active = self.fifo.pop(0)
        for _ in range(4):
            self.x = self.x + dt / 4 * (-self.a * (self.x - self.g(active)))
        return self.x.copy()


def _smooth_excitation(n, seed):
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 0.02
    freqs = rng.uniform(0.1, 0.6, size=(6, 3))
    phases = rng.uniform(0, 2 * np.pi, size=(6, 3))
    return np.stack([np.sum(np.sin(2 * np.pi * freqs[i][:, None] * t + phases[i][:, None]), axis=0) * 0.5
                     for i in range(6)], axis=1)


@pytest.mark.parametrize("method", ["ldn3", "hist3", "hist7"])
def test_prequential_modelling_error_well_below_no_pred(method):
    n = 1500
    plant = DelayedPlant(seed=3)
    U = _smooth_excitation(n, seed=4)
    params = _params(method)
    # Normalisation set to this plant's signal ranges (the paper's offline stage): poses ~2 cm,
    # velocities ~5 cm/s, commands ~1 rad.
    params = replace(
        params,
        krlst=replace(params.krlst, length_scale=5.0, forgetting=0.999),
        normalisation=replace(params.normalisation, pose_scale=(0.02,), velocity_scale=(0.05,), feature_scale=(1.0,)),
    )
    pred = LearnedSmithPredictor(params, n_servos=6, dt_s=0.02)
    x, x_prev, u_prev = np.zeros(6), np.zeros(6), np.zeros(6)
    xs, ys = [], []
    for k in range(n):
        vel = (x - x_prev) / 0.02  # an exact-enough velocity for the test
        p = pred.step(k, x, vel, u_prev)
        xs.append(x)
        ys.append(p.correction)
        x_prev, x = x, plant.step(U[k])
        u_prev = U[k]
    xs, ys = np.array(xs), np.array(ys)
    target = xs[D:] - xs[:-D]
    err = ys[:-D] - target
    warm = 300
    rms = np.sqrt(np.mean(err[warm:] ** 2))
    no_pred = np.sqrt(np.mean(target[warm:] ** 2))
    assert rms < 0.4 * no_pred, f"{method}: modelling {rms:.2e} vs No-Pred {no_pred:.2e}"
