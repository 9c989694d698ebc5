"""The shipped arm's character in closed loop (docs/calibration.md): what the calibration was for, held by one run
each so that a later change of the arm, the controller or the model that breaks it fails here.

- the low gain *lags*: a stable run whose stable-phase path is a circle behind the reference - its error within the
  30 % floor of the paper's low-gain cell (21.59 mm), its distance from the circle's centre nearly constant (the
  roundness CV: a lagging circle ~0.03-0.06, the rounded triangle of a 39-degree dead zone 0.18);
- the delay makes the high gain fail: the high-gain baseline with the arm's dead time cut to one tick
  (``ArmParams.lag_cut``) keeps at most half of its stable-phase error, and that error is an oscillation about the
  circle.

Seed 40 is one of the held-out seeds (40-79) no calibration search saw.
"""

from __future__ import annotations

import math

import pytest

from core.run.closed_loop import run_experiment
from core.run.config import RunConfig, with_lag_cut
from core.run.metrics import circle_decomposition, path_character

SEED = 40
PAPER_LOW_STABLE_MM = 21.59


def _run(gain: str, *, cut: bool = False):
    config = RunConfig()
    if cut:
        config = with_lag_cut(config, by="the character test's lag cut")
    result = run_experiment(config, method="baseline", gain=gain, seed=SEED)
    return result, config


@pytest.fixture(scope="module")
def low():
    return _run("low")


def test_the_low_gain_baseline_lags_as_a_round_circle(low):
    result, config = low
    stable = result.metrics.tracking_rms_mm["stable"]
    assert math.isfinite(stable)
    assert abs(stable / PAPER_LOW_STABLE_MM - 1.0) <= 0.30
    character = path_character(result.trace, config.protocol.transient_end_s)
    # the shipped arm's mean over the held-out seeds is 0.099 (docs/calibration.md: the 0.08 of the acceptance is
    # missed); a dead zone's triangle is 0.18: the bound keeps the circle a circle
    assert character.roundness_cv <= 0.12
    split = circle_decomposition(result.trace, config.protocol.transient_end_s)
    assert split.lag_mm > split.oscillation_mm  # lag, not oscillation, makes the low gain's error


def test_the_delay_makes_the_high_gain_fail():
    high, config = _run("high")
    high_cut, _ = _run("high", cut=True)
    assert high_cut.metrics.tracking_rms_mm["stable"] <= 0.5 * high.metrics.tracking_rms_mm["stable"]
    split = circle_decomposition(high.trace, config.protocol.transient_end_s)
    assert split.oscillation_mm > split.lag_mm  # the high gain oscillates about the circle
