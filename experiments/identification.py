"""Identify the controller's SINDYc model by exciting the simulated arm (``softsmith identify``).

The arm starts at rest under ``arm.initial_command_rad`` (mid range: the centre of the workspace the
experiments use), and a smooth random multisine excites every servo within +/- ``amplitude_rad`` of
that command, over ``duration_s``. The poses it measures (with the tracker noise) and the commands that
were applied are handed to :func:`core.control.identify.identify_sindyc`, delay-aligned with the
arm's ``delay_ticks``. The result is a versioned JSON file (``config/sindyc_model.json`` ships with the
project and is what the controller loads by default).

``softsmith identify`` (``experiments/identify_cli.py``) also identifies from a recording's poses and
applied commands (:func:`identify_data`, the same fit), and judges the result beyond the fit figures of
:func:`identify_sindyc` with two checks defined here:

- :func:`multi_step_error`: open-loop simulation of the model over windows of W ticks from measured
  starts on the held-out rows (the one-step figure hides drift that builds up over the delay and beyond);
- :func:`input_jacobian_check`: the controller inverts the weighted input Jacobian W dh/du, so a model
  whose weighted Jacobian is near singular on most of the data is refused (no file written).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from common.errors import ConfigError, InputError
from core.control.identify import Identification, excitation_signal, identify_sindyc
from core.control.sindy import SindyModel
from core.plant.arm import Arm, ArmParams

STATE_NAMES = ("x", "y", "z", "rx", "ry", "rz")

#: The overrides under which the shipped model was identified (docs/calibration.md, "The controller's model"):
#: the arm's mechanics as designed - no play, damping ratio 0.1, the servos' full turn - with the servos at a stiff
#: position loop (30 ms) and the paper's 0.14 s of dead time only, integrated by semi-implicit Euler at 20
#: substeps (the shipped arm runs Newmark at 4, within the tracker noise of it, tests/core/test_arm_integrators.py).
#: The rest of the shipped arm's lag chain (its compliant servo loop, the tracker's latency) is what the
#: first-order model leaves out. ``softsmith identify`` with these (and the default excitation) regenerates
#: ``config/sindyc_model.json`` to the bit; ``softsmith calibrate --identify`` applies them to each trial's arm.
MODEL_RECIPE_OVERRIDES = ("arm.backlash_rad=0", "arm.damping_ratio=0.1", "arm.servo_lower_rad=0",
                          f"arm.servo_upper_rad={2.0 * math.pi!r}", "arm.integrator=semi_implicit_euler",
                          "arm.substeps=20", "arm.servo_tau_s=0.03", "arm.transport_delay_ticks=7",
                          "arm.tracker_latency_ticks=0", "arm.servo_profile_velocity_rad_per_s=0.0",
                          "arm.servo_profile_acceleration_rad_per_s2=0.0")
#: the keys the recipe sets: the identified model does not depend on a run's values of these
MODEL_RECIPE_KEYS = frozenset(o.split("=", 1)[0] for o in MODEL_RECIPE_OVERRIDES)


@dataclass(frozen=True)
class IdentificationParams:
    duration_s: float = 300.0
    amplitude_rad: float = 1.2
    f_min_hz: float = 0.02
    f_max_hz: float = 0.3
    threshold: float = 0.02
    smoothing_window: int = 61
    alpha: float = 1e-3
    seed: int = 1000
    holdout_fraction: float = 0.2

    def __post_init__(self) -> None:
        if not self.duration_s > 10:
            raise ConfigError(f"identification duration_s must be > 10 s, got {self.duration_s}")
        if not self.amplitude_rad > 0:
            raise ConfigError(f"amplitude_rad must be > 0, got {self.amplitude_rad}")
        if not 0 <= self.holdout_fraction < 1:
            raise ConfigError(f"holdout_fraction must be in [0, 1), got {self.holdout_fraction}")


def excite_arm(arm_params: ArmParams, params: IdentificationParams) -> tuple[np.ndarray, np.ndarray]:
    """Run the excitation on the simulated arm; returns (x (N, 6) measured poses, u (N, 6) applied)."""
    arm = Arm(arm_params, seed=params.seed)
    x0 = arm.reset()
    n = int(round(params.duration_s / arm_params.dt_s))
    centre = arm.initial_command_rad
    lower = np.maximum(centre - params.amplitude_rad, arm.servo_lower_rad)
    upper = np.minimum(centre + params.amplitude_rad, arm.servo_upper_rad)
    # The excitation is centred on mid-range of [lower, upper]; shift it so it starts at the initial command.
    u_cmd = excitation_signal(
        n, lower, upper, params.seed, dt_s=arm_params.dt_s, f_min_hz=params.f_min_hz, f_max_hz=params.f_max_hz
    )
    u_cmd = u_cmd - u_cmd[0] + centre
    u_cmd = np.clip(u_cmd, arm.servo_lower_rad, arm.servo_upper_rad)
    xs = np.empty((n, 6))
    us = np.empty((n, 6))
    x = x0
    for k in range(n):
        xs[k] = x
        st = arm.step(u_cmd[k])
        us[k] = st.applied_rad
        x = st.pose
    return xs, us


def excitation_provenance(arm_params: ArmParams, params: IdentificationParams) -> str:
    return (f"softsmith identify: simulated arm, {params.duration_s:g} s multisine excitation "
            f"+/-{params.amplitude_rad:g} rad around {arm_params.initial_command_rad:g} rad, seed {params.seed}")


def identify_data(
    x: ArrayLike, u: ArrayLike, dt_s: float, delay_ticks: int, params: IdentificationParams, *, provenance: str
) -> Identification:
    """:func:`identify_sindyc` on poses ``x`` (N, 6) and applied commands ``u`` (N, 6) of ticks 0..N-1.

    The fit settings (threshold, ridge, smoothing, held-out fraction) come from ``params``; the
    excitation fields of ``params`` are not used. A command applied at tick j first shows in x_{j+D}.
    """
    return identify_sindyc(
        x,
        u,
        dt_s,
        delay_ticks=delay_ticks,
        threshold=params.threshold,
        alpha=params.alpha,
        smoothing_window=params.smoothing_window,
        holdout_fraction=params.holdout_fraction,
        provenance=provenance,
    )


def identify_arm(arm_params: ArmParams, params: IdentificationParams, *, shift_ticks: int,
                 provenance: str = "") -> Identification:
    """Excite the simulated arm and identify the model with the commands shifted by ``shift_ticks`` (the delay the
    lab knows: ``predictor.horizon_ticks``, the paper's 0.14 s)."""
    x, u = excite_arm(arm_params, params)
    return identify_data(x, u, arm_params.dt_s, shift_ticks, params,
                         provenance=provenance or excitation_provenance(arm_params, params))


# --------------------------------------------------------------------------------------- multi-step error
#: a simulated pose component beyond this (m or rad) counts as diverged (before it overflows)
DIVERGED_ABOVE = 1e3


@dataclass(frozen=True)
class MultiStepError:
    """Open-loop error of the model over windows of ``window_ticks`` from measured starts.

    ``rms`` (n_x,) over every step 1..W of every window that stayed finite, ``rms_hold`` (n_x,) the same
    for the zero-motion prediction x_hat = x_s (the scale to read ``rms`` against), ``diverged`` the
    windows whose simulation left +/- ``DIVERGED_ABOVE`` (excluded from ``rms``, counted here).
    """

    window_ticks: int
    n_windows: int
    diverged: int
    rms: np.ndarray
    rms_hold: np.ndarray

    @property
    def xy_rms_mm(self) -> float:
        """XY RMS sqrt(mean(e_x^2 + e_y^2)) in mm, the tracking metric's form."""
        return float(np.hypot(self.rms[0], self.rms[1]) * 1e3)

    @property
    def xy_rms_hold_mm(self) -> float:
        return float(np.hypot(self.rms_hold[0], self.rms_hold[1]) * 1e3)


def multi_step_error(
    model: SindyModel,
    x: ArrayLike,
    u: ArrayLike,
    *,
    dt_s: float,
    delay_ticks: int,
    window_ticks: int,
    first_start: int = 0,
    stride_ticks: int | None = None,
) -> MultiStepError:
    """Simulate the model open loop from measured starts and compare with the measured poses.

    For each window start s = first_start, first_start + stride, ... (s >= D - 1, s + W <= N - 1)::

        x_hat_s = x_s                                                   (measured)
        x_hat_k = x_hat_{k-1} + dt f(x_hat_{k-1}, u_{k-D}),  k = s+1 .. s+W   (the applied commands)
        e_k     = x_hat_k - x_k

    the same Euler step as the one-step figure of :func:`identify_sindyc`, but fed its own state instead
    of the measured one. ``stride_ticks`` defaults to W (windows that do not overlap). Too few rows for
    one window raise InputError.
    """
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    if x.ndim != 2 or u.ndim != 2 or x.shape[0] != u.shape[0]:
        raise InputError(f"need x (N, n_x) and u (N, n_u) with the same N, got {x.shape} and {u.shape}")
    if not (np.isfinite(x).all() and np.isfinite(u).all()):
        raise InputError("x and u must be finite")
    if window_ticks < 1 or delay_ticks < 1:
        raise ConfigError(f"window_ticks and delay_ticks must be >= 1, got {window_ticks}, {delay_ticks}")
    stride = window_ticks if stride_ticks is None else stride_ticks
    if stride < 1:
        raise ConfigError(f"stride_ticks must be >= 1, got {stride}")
    n = x.shape[0]
    starts = np.arange(max(first_start, delay_ticks - 1), n - window_ticks, stride)
    if starts.size == 0:
        raise InputError(f"no {window_ticks}-tick window fits in rows {first_start}..{n - 1}")
    x_hat = x[starts].copy()
    alive = np.ones(starts.size, dtype=bool)
    sq = np.zeros((starts.size, x.shape[1]))
    sq_hold = np.zeros_like(sq)
    for j in range(1, window_ticks + 1):
        k = starts + j
        live = np.flatnonzero(alive)
        if live.size:
            with np.errstate(over="ignore", invalid="ignore"):  # a diverging window is caught just below
                x_hat[live] = x_hat[live] + dt_s * model.xdot_batch(x_hat[live], u[k[live] - delay_ticks])
        gone = ~(np.abs(x_hat) <= DIVERGED_ABOVE).all(axis=1)  # also catches NaN/Inf
        alive &= ~gone
        x_hat[~alive] = x[k[~alive]]  # keep dead windows finite; they are excluded below
        sq += (x_hat - x[k]) ** 2
        sq_hold += (x[starts] - x[k]) ** 2
    keep = alive
    count = max(int(keep.sum()), 1) * window_ticks
    return MultiStepError(
        window_ticks=int(window_ticks),
        n_windows=int(starts.size),
        diverged=int((~keep).sum()),
        rms=np.sqrt(sq[keep].sum(axis=0) / count) if keep.any() else np.full(x.shape[1], np.inf),
        rms_hold=np.sqrt(sq_hold.sum(axis=0) / (starts.size * window_ticks)),
    )


# --------------------------------------------------------------------------------------- Jacobian check
@dataclass(frozen=True)
class JacobianCheck:
    """The smallest singular value of the weighted input Jacobian at every data sample, and the verdict.

    ``sigma_min`` (n_samples,) in the units of J ((m/s)/rad, (rad/s)/rad, times the weights); ``rows``
    the state components with a positive weight (the others are dropped, as the controller ignores
    them); ``weakest`` (n_x,) the mean |left singular vector| of sigma_min over the samples below the
    threshold (which state components form the direction the servos cannot drive).
    """

    sigma_min: np.ndarray
    threshold: float
    max_fraction: float
    rows: tuple[int, ...]
    weakest: np.ndarray

    @property
    def fraction_below(self) -> float:
        return float(np.mean(self.sigma_min < self.threshold))

    @property
    def accepted(self) -> bool:
        return self.fraction_below <= self.max_fraction

    def describe(self) -> str:
        s = self.sigma_min
        names = ", ".join(STATE_NAMES[i] if i < len(STATE_NAMES) else f"x{i}" for i in self.rows)
        text = (f"smallest singular value of W dh/du (rows {names}) over {s.size} samples: median {np.median(s):.3g}, "
                f"5 % {np.percentile(s, 5):.3g}; below {self.threshold:.3g} on {100 * self.fraction_below:.1f} % "
                f"(refused above {100 * self.max_fraction:.0f} %)")
        if self.fraction_below > 0:
            top = int(np.argmax(self.weakest))
            name = STATE_NAMES[top] if top < len(STATE_NAMES) else f"x{top}"
            text += f"; the weakest direction is mostly {name} ({self.weakest[top]:.2f})"
        return text


def input_jacobian_check(
    model: SindyModel,
    x: ArrayLike,
    u: ArrayLike,
    *,
    delay_ticks: int,
    residual_weights: tuple[float, ...],
    threshold: float,
    max_fraction: float = 0.5,
) -> JacobianCheck:
    """sigma_min,k = smallest singular value of (W J(x_k, u_{k-D}))[rows with w > 0], k = D .. N-1.

    J = dh/du is the model's analytic input Jacobian, evaluated on the pairs the model was fitted on
    (the pose of tick k and the command applied D ticks before). W = diag(``residual_weights``) (one
    value or n_x) is what the controller's input estimator applies before inverting J: a component
    with weight 0 is not controlled, so its row is dropped. The damped least squares inverse of the
    estimator turns a direction of singular value s into a rate response s^2 / (s^2 + mu^2): below
    s ~ mu the controller cannot drive that direction at all, so the natural ``threshold`` is the
    estimator's ``damping_mu``. The model is refused when sigma_min < threshold on more than
    ``max_fraction`` of the samples ("singular on most of the data", not at a few odd points).
    """
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    n_x = model.n_x
    if x.ndim != 2 or u.ndim != 2 or x.shape[0] != u.shape[0] or x.shape[1] != n_x or u.shape[1] != model.n_u:
        raise InputError(f"need x (N, {n_x}) and u (N, {model.n_u}), got {x.shape} and {u.shape}")
    if x.shape[0] <= delay_ticks:
        raise InputError(f"{x.shape[0]} rows leave no sample for delay_ticks={delay_ticks}")
    if len(residual_weights) not in (1, n_x):
        raise ConfigError(f"residual_weights has {len(residual_weights)} entries, need 1 or {n_x}")
    w = np.broadcast_to(np.asarray(residual_weights, dtype=float), (n_x,))
    rows = tuple(int(i) for i in np.flatnonzero(w > 0))
    if not rows:
        raise ConfigError("residual_weights are all zero: the controller would control nothing")
    if not (threshold > 0 and np.isfinite(threshold)):
        raise ConfigError(f"the singular value threshold must be positive, got {threshold!r}")
    if not 0 <= max_fraction < 1:
        raise ConfigError(f"max_fraction must be in [0, 1), got {max_fraction!r}")
    k = np.arange(delay_ticks, x.shape[0])
    wj = np.empty((k.size, len(rows), model.n_u))
    for i, kk in enumerate(k):
        wj[i] = (w[:, None] * model.jacobian_u(x[kk], u[kk - delay_ticks]))[list(rows)]
    left, sv, _ = np.linalg.svd(wj)
    sigma_min = sv[:, -1]
    below = sigma_min < threshold
    pick = below if below.any() else np.ones_like(below)
    weakest = np.zeros(n_x)
    weakest[list(rows)] = np.abs(left[pick, :, -1]).mean(axis=0)
    return JacobianCheck(sigma_min=sigma_min, threshold=float(threshold), max_fraction=float(max_fraction),
                         rows=rows, weakest=weakest)
