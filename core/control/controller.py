"""The baseline controller (STSMC + nonlinear input estimator) acting on the predicted pose.

Per tick k (reads the measured pose x_k and the predictor's correction for tick k, produces the command
u_k sent at tick k)::

    r_k, r_dot_k = trajectory.sample(k dt)
    x_p,k  = x_k + y_hat_k                    (y_hat_k = correction_k; 0 for the baseline / when None)
    e_k    = x_p,k - r_k
    v_SMC  = STSMC.step(e_k, dt)
    v_k    = r_dot_k - f(x_p,k) - v_SMC
    u_k    = InputEstimator.step(x_p,k, u_{k-1}, v_k, dt)      (projected onto the servo limits)

so that an exact model and an exact inversion give e_dot = -v_SMC. (f here is the model's f minus the
rate bias b = f(x0) + h(x0, u0) measured at the rest pose the run starts from, see :meth:`reset`: a
first-order model identified on one arm predicts a drift of several cm/s at the rest point of another
arm whose equilibrium sits a few mm away, which the STSMC would otherwise have to integrate away.)

f and h are evaluated at the *predicted* pose x_p: that is the Smith-predictor idea (the controller acts
as if the delay were not there, on the pose the arm will have when u_k takes effect); with no correction x_p = x_k.

Gains: ``gain_factor_k1`` multiplies k1 only, as in the paper (Section V-B): low = 1, medium = 2,
high = 3 (:data:`GAIN_FACTORS`).

Tracking error for reporting is measured on x_k (DESIGN.md), not on x_p; ``ControlStep.error`` is the
controller's internal error e_k = x_p,k - r_k.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike

from common.errors import ConfigError, InputError
from core.control.estimator import EstimatorParams, InputEstimator
from core.control.sindy import SindyModel
from core.control.stsmc import STSMCParams, SuperTwisting

GAIN_FACTORS: dict[str, float] = {"low": 1.0, "medium": 2.0, "high": 3.0}


class ReferenceTrajectory(Protocol):
    def sample(self, t_s: float) -> tuple[np.ndarray, np.ndarray]: ...


@dataclass(frozen=True)
class ControllerParams:
    """STSMC and estimator settings; ``gain_factor_k1`` scales the STSMC's k1 (see GAIN_FACTORS)."""

    stsmc: STSMCParams = field(default_factory=STSMCParams)
    estimator: EstimatorParams = field(default_factory=EstimatorParams)
    gain_factor_k1: float = 1.0
    zero_model_at_start: bool = True

    def __post_init__(self) -> None:
        if not (self.gain_factor_k1 > 0 and math.isfinite(self.gain_factor_k1)):
            raise ConfigError(f"controller.gain_factor_k1 must be positive and finite, got {self.gain_factor_k1!r}")


@dataclass(frozen=True)
class ControlStep:
    """One tick's output: the command and the signals that produced it (all (6,), SI units)."""

    command_rad: np.ndarray
    reference: np.ndarray
    reference_rate: np.ndarray
    predicted_pose: np.ndarray
    error: np.ndarray
    v_smc: np.ndarray


class Controller:
    """STSMC + input estimator on the predicted pose; state: the previous command and the STSMC integral."""

    def __init__(
        self,
        model: SindyModel,
        params: ControllerParams,
        trajectory: ReferenceTrajectory,
        *,
        dt_s: float,
        lower_rad: np.ndarray,
        upper_rad: np.ndarray,
    ) -> None:
        if not (isinstance(dt_s, int | float) and dt_s > 0 and math.isfinite(dt_s)):
            raise ConfigError(f"dt_s must be positive and finite, got {dt_s!r}")
        self.model = model
        self.params = params
        self.trajectory = trajectory
        self.dt_s = float(dt_s)
        self.n_x = model.n_x
        self.n_u = model.n_u
        stsmc = params.stsmc
        scaled = dataclasses.replace(stsmc, k1=tuple(params.gain_factor_k1 * k for k in stsmc.k1))
        self.stsmc = SuperTwisting(scaled, n_states=self.n_x)
        self.estimator = InputEstimator(params.estimator, model, lower_rad, upper_rad)
        self.reset(0.5 * (self.estimator.lower_rad + self.estimator.upper_rad))

    def reset(self, u0_rad: ArrayLike, x0: ArrayLike | None = None) -> None:
        """u_{-1} = u0 (projected onto the limits: it is the command the servos hold), STSMC integral 0.

        With ``x0`` (the pose the arm rests at under u0) and ``zero_model_at_start``, the model's rate
        at that rest point, b = f(x0) + h(x0, u0), is taken as a bias and removed from f from then on
        (f(x) - b): the arm is known to be still there, so any rate the model predicts is model error.
        """
        u0 = self._check(u0_rad, self.n_u, "u0_rad")
        self.u_rad = np.clip(u0, self.estimator.lower_rad, self.estimator.upper_rad)
        self.estimator.set_centre(self.u_rad)
        self.stsmc.reset()
        self.rate_bias = np.zeros(self.n_x)
        if x0 is not None and self.params.zero_model_at_start:
            x0 = self._check(x0, self.n_x, "x0")
            self.rate_bias = self.model.xdot(x0, self.u_rad)

    @staticmethod
    def _check(value: ArrayLike, n: int, name: str) -> np.ndarray:
        arr = np.asarray(value, dtype=float)
        if arr.shape != (n,):
            raise InputError(f"{name} must have shape ({n},), got {arr.shape}")
        if not np.isfinite(arr).all():
            raise InputError(f"{name} must be finite, got {arr}")
        return arr

    def step(self, k: int, x_k: ArrayLike, correction_k: ArrayLike | None) -> ControlStep:
        """Read (k, x_k, y_hat_k), return the ControlStep with u_k (see the module doc).

        Bad input (shape, NaN/Inf) raises InputError and leaves the state unchanged; so does a failure
        inside the estimator (the STSMC integral is restored).
        """
        if isinstance(k, bool) or not isinstance(k, int | np.integer):
            raise InputError(f"k must be an integer tick, got {k!r}")
        x_k = self._check(x_k, self.n_x, "x_k")
        if correction_k is None:
            x_p = x_k.copy()
        else:
            x_p = x_k + self._check(correction_k, self.n_x, "correction_k")
        r, r_dot = self.trajectory.sample(int(k) * self.dt_s)
        e = x_p - r
        f = self.model.f(x_p) - self.rate_bias
        z_saved = self.stsmc.z.copy()
        try:
            v_smc = self.stsmc.step(e, self.dt_s)
            v = r_dot - f - v_smc
            u = self.estimator.step(x_p, self.u_rad, v, self.dt_s)
        except Exception:
            self.stsmc.z = z_saved  # keep the state as it was; the error is handled by the caller
            raise
        self.u_rad = u
        return ControlStep(
            command_rad=u.copy(),
            reference=r,
            reference_rate=r_dot,
            predicted_pose=x_p,
            error=e,
            v_smc=v_smc,
        )
