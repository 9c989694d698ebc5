"""The idealised loop (experiments.ideal_loop) against its closed forms.

With the super-twisting gains negligible the loop is open: the reference rate goes through the estimator's
first-order lag, the D-tick dead time, the input ratio g, the integrator (and the bending mode), so on the
circle the tip is rho times the reference with rho the discrete transfer function at the circle's frequency::

    rho = dt g z^(1-D) a (j w) / ((z - 1)(1 - (1 - a) z^-1)) * M(j w),   z = e^(j w dt), a = dt Gamma

(M = 1 without the mode, w_n^2 / (w_n^2 - w^2 + 2 j zeta w_n w) with it). The same timing the arm has: the
command of tick j first moves the pose of tick j + D.
"""

from __future__ import annotations

import cmath
import math

import numpy as np
import pytest

from common.errors import ConfigError
from experiments.ideal_loop import IdealLoop, fit_k1, mean_decomposition, mode_step, run_loop, stable_decomposition

#: the loop these tests' numbers are for (the implicit step; k2 and the integral limit of the calibrated
#: baseline, rounded); the open loop: the super-twisting's feedback made negligible
LOOP = {"k2": 0.677, "integral_limit": 0.0278, "discretisation": "implicit"}
OPEN = {**LOOP, "k2": 1e-9, "integral_limit": 1e-12, "noise_m": 0.0}


def open_loop_gain(loop: IdealLoop) -> complex:
    dt, w = loop.dt_s, loop.trajectory.omega_rad_s
    z = cmath.exp(1j * w * dt)
    a = dt * loop.gamma_per_s
    rho = dt * loop.input_ratio * z ** (1 - loop.delay_ticks) * a * 1j * w / ((z - 1) * (1 - (1 - a) / z))
    if loop.servo_tau_s > 0:  # the position loop: a_k = a_{k-1} + b (s_k - a_{k-1}), b = 1 - exp(-dt / tau)
        b = 1 - math.exp(-dt / loop.servo_tau_s)
        rho *= b * z / (z - (1 - b))
    if loop.mode_hz > 0:
        wn = 2 * math.pi * loop.mode_hz
        rho *= wn * wn / (wn * wn - w * w + 2j * loop.damping_ratio * wn * w)
    return rho


@pytest.mark.parametrize("delay_ticks,gamma,ratio,mode_hz,servo_tau_s", [
    (7, 2.0, 1.0, 0.0, 0.0), (1, 10.0, 0.3, 0.0, 0.0), (4, 30.0, 1.0, 0.0, 0.0), (7, 5.0, 0.5, 2.65, 0.0),
    (7, 10.0, 1.0, 0.0, 0.35), (12, 5.0, 0.3, 0.0, 0.03)])
def test_the_open_loop_follows_its_transfer_function(delay_ticks, gamma, ratio, mode_hz, servo_tau_s):
    loop = IdealLoop(gamma_per_s=gamma, input_ratio=ratio, delay_ticks=delay_ticks, mode_hz=mode_hz,
                     damping_ratio=0.094, servo_tau_s=servo_tau_s, **OPEN)
    d = stable_decomposition(loop, *run_loop(loop, 1e-9))
    rho = open_loop_gain(loop)
    tol = 1e-5 if mode_hz == 0 else 2e-3  # the mode is stepped with its input held at the tick's mean
    assert abs(d.radius_ratio / abs(rho) - 1) < tol
    assert abs(d.lag_deg - math.degrees(cmath.phase(rho))) < 1e3 * tol


@pytest.mark.parametrize("delay_ticks", [1, 7])
def test_the_tip_trails_by_the_delay_less_half_a_tick(delay_ticks):
    # Gamma dt = 1: u_k = r_dot_k exactly. u_j first moves x_{j+D} and acts over a whole tick (forward Euler of the
    # rate: half a tick ahead of the exact integral), so the tip trails the reference by D - 1/2 ticks
    loop = IdealLoop(gamma_per_s=50.0, delay_ticks=delay_ticks, servo_tau_s=0.0, **OPEN)
    d = stable_decomposition(loop, *run_loop(loop, 1e-9))
    lag_ticks = -math.radians(d.lag_deg) / (loop.trajectory.omega_rad_s * loop.dt_s)
    assert abs(lag_ticks - (delay_ticks - 0.5)) < 0.01


def test_the_mode_step_is_exact_for_a_held_input():
    # x'' = w^2 (y - x) - 2 zeta w x' from rest with y = 1: the underdamped step response in closed form
    hz, zeta, dt = 2.0, 0.1, 0.02
    phi, gain = mode_step(hz, zeta, dt)
    s = np.zeros(2)
    w = 2 * math.pi * hz
    wd = w * math.sqrt(1 - zeta ** 2)
    for k in range(1, 60):
        s = phi @ s + gain
        t = k * dt
        x = 1 - math.exp(-zeta * w * t) * (math.cos(wd * t) + zeta / math.sqrt(1 - zeta ** 2) * math.sin(wd * t))
        assert abs(s[0] - x) < 1e-9


def test_the_fitted_k1_brackets_the_target():
    loop = IdealLoop(gamma_per_s=3.0, input_ratio=0.3, servo_tau_s=0.0, delay_ticks=7, **LOOP)
    k1 = fit_k1(loop, 21.59, (0,), bisections=6)
    assert k1 is not None
    assert mean_decomposition(loop, k1, (0,)).total_mm <= 21.59
    assert mean_decomposition(loop, k1 / 1.2, (0,)).total_mm > 21.59  # the bracket after 6 halvings is < 1.2


def test_an_exact_fast_loop_cannot_lag_as_much_as_the_low_gain():
    # g = 1 (an exact model) and Gamma = 10: the integral term takes up the feedforward and the lag is the delay's
    assert fit_k1(IdealLoop(gamma_per_s=10.0, input_ratio=1.0, servo_tau_s=0.0, delay_ticks=7, **LOOP), 21.59,
                  (0,)) is None


@pytest.mark.parametrize("field,value", [("gamma_per_s", 0.0), ("gamma_per_s", 150.0), ("input_ratio", -1.0),
                                         ("delay_ticks", 0), ("play_m", -0.001), ("damping_ratio", math.nan),
                                         ("servo_tau_s", -0.1),
                                         ("mode_hz", 30.0), ("discretisation", "trapezoid")])
def test_an_ill_posed_loop_is_a_config_error_naming_the_field(field, value):
    with pytest.raises(ConfigError, match=field.split("_")[0]):
        IdealLoop(**{field: value})


def test_the_arm_variant_runs_the_baseline_it_names():
    # ArmLoop with the shipped low k1 and Gamma is the shipped low-gain baseline run: same stable error
    from core.run.closed_loop import run_experiment
    from core.run.config import load_run_config
    from core.run.parts import load_model
    from experiments.ideal_loop import ArmLoop

    cfg = load_run_config()
    model = load_model(cfg)
    est, st = cfg.controller.estimator, cfg.controller.stsmc
    d = ArmLoop(cfg, model, est.gamma[0]).decomposition(st.k1[0], 3)
    run = run_experiment(cfg, method="baseline", gain="low", seed=3, model=model)
    assert abs(d.total_mm - run.metrics.tracking_rms_mm["stable"]) < 1e-9
