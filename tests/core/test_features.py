"""Feature builders: LDN bank and command histories, with the tick-k-sees-u_{k-1} timing."""

from __future__ import annotations

import numpy as np
import pytest

from common.errors import ConfigError, InputError
from core.predict.features import FeatureBuilder, FeatureParams
from core.predict.ldn import LDN, LDNParams


def test_history_is_newest_first_servo_major():
    fb = FeatureBuilder(FeatureParams(method="hist3"), n_servos=2, horizon_ticks=7, dt_s=0.02)
    fb.reset(np.array([0.0, 10.0]))
    for k in range(1, 5):
        f = fb.step(np.array([k, 10.0 + k]))
    # after u = 1..4: servo 0 -> [4, 3, 2], servo 1 -> [14, 13, 12], each centred on its start command
    np.testing.assert_array_equal(f, [4, 3, 2, 4, 3, 2])
    assert fb.dim == 6


def test_hist7_and_overrides():
    assert FeatureBuilder(FeatureParams(method="hist7"), n_servos=6, horizon_ticks=7, dt_s=0.02).dim == 42
    assert FeatureBuilder(FeatureParams(method="ldn3"), n_servos=6, horizon_ticks=7, dt_s=0.02).dim == 18
    fb = FeatureBuilder(FeatureParams(method="ldn3", ldn_order=6), n_servos=6, horizon_ticks=7, dt_s=0.02)
    assert fb.dim == 36
    with pytest.raises(ConfigError, match="valid: ldn3, hist3, hist7"):
        FeatureParams(method="ldn4")


def test_ldn_features_equal_an_ldn_per_servo_with_theta_the_delay():
    rng = np.random.default_rng(0)
    U = np.cumsum(rng.normal(size=(50, 3)) * 0.1, axis=0)
    fb = FeatureBuilder(FeatureParams(method="ldn3"), n_servos=3, horizon_ticks=7, dt_s=0.02)
    fb.reset(np.zeros(3))
    ldns = [LDN(LDNParams(order=3, theta_s=0.14, dt_s=0.02)) for _ in range(3)]
    for u in U:
        f = fb.step(u)
        expect = np.concatenate([ldn.step(float(ui)) for ldn, ui in zip(ldns, u, strict=True)])
        np.testing.assert_allclose(f, expect, atol=1e-12)


def test_reset_settles_ldn_under_the_initial_command():
    fb = FeatureBuilder(FeatureParams(method="ldn3"), n_servos=2, horizon_ticks=7, dt_s=0.02)
    f0 = fb.reset(np.array([0.5, 1.5]))
    np.testing.assert_allclose(f0, [0, 0, 0, 0, 0, 0])  # centred on the start command
    np.testing.assert_allclose(fb.step(np.array([1.5, 1.5]))[:3], LDN(LDNParams()).step(1.0), atol=1e-12)
    fb.reset(np.array([0.5, 1.5]))
    # a settled LDN stays settled under the same input
    np.testing.assert_allclose(fb.step(np.array([0.5, 1.5])), f0, atol=1e-12)


def test_bad_command_rejected_state_unchanged():
    fb = FeatureBuilder(FeatureParams(method="hist3"), n_servos=2, horizon_ticks=7, dt_s=0.02)
    before = fb.features
    with pytest.raises(InputError):
        fb.step(np.array([np.nan, 0.0]))
    with pytest.raises(InputError):
        fb.step(np.zeros(3))
    np.testing.assert_array_equal(fb.features, before)
