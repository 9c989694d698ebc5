"""Super-twisting sliding-mode control law, explicit or implicit (backward Euler) discretisation.

Continuous law (paper eq. 2), component-wise with k1, k2 positive diagonal::

    v_SMC = k1 |e|^(1/2) sgn(e) + z,      z_dot = k2 sgn(e)

``z`` (the integral term, in the units of v: m/s or rad/s) is clamped to [-integral_limit, +integral_limit]
(anti-windup). On the nominal loop e_dot = -v_SMC + d the error reaches 0 in finite time for a
disturbance with |d_dot| < k2 (and k1 large enough).

Per tick k (reads the error e_k of tick k, produces v_k held over [t_k, t_{k+1})):

explicit (forward Euler)::

    v_k     = k1 |e_k|^(1/2) sgn(e_k) + z_k
    z_{k+1} = clamp(z_k + dt k2 sgn(e_k))

  At 50 Hz and large k1 this chatters: the square-root term alone has a period-2 orbit of amplitude
  (k1 dt / 2)^2, and sgn(e_k) flips z by dt k2 every tick.

implicit (backward Euler of the nominal closed loop e_dot = -v, in the style of Brogliato, Polyakov,
Efimov, IEEE TAC 65(8) 2020): v_k is the rate that takes the error, per the nominal model, to the
next value e~ = e_k - dt v_k where the law is evaluated *at e~*::

    e~ = e_k - dt (k1 |e~|^(1/2) sgn(e~) + z_k + dt k2 s),    s in Sgn(e~)   (set-valued at 0)

  Closed form per component, with w = e_k - dt z_k:

    |w| <= dt^2 k2:  e~ = 0, s = w / (dt^2 k2)             (the sign's set-valuedness absorbs w)
    otherwise:       e~ = sgn(w) y^2, s = sgn(w),  y^2 + dt k1 y + dt^2 k2 = |w|, y > 0
    z_{k+1} = clamp(z_k + dt k2 s),   v_k = k1 sgn(e~) y + z_{k+1} = (e_k - e~) / dt

  Where the clamp is active, z_{k+1} is the limit and e~ solves e~ + dt k1 |e~|^(1/2) sgn(e~) = e_k - dt z_{k+1}.

  On the nominal plant the error then becomes exactly 0 in finite steps and v stays constant: no
  discretisation chattering at any gain. With a disturbance d, the error settles to the one-tick
  integral of d (|e| <= dt max |d|) and v changes by at most dt max |d_dot| per tick, as long as
  |d_dot| <= k2.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from common.errors import ConfigError, InputError

DISCRETISATIONS = ("implicit", "explicit")


def _positive_tuple(values: tuple[float, ...], name: str) -> None:
    if not isinstance(values, tuple) or len(values) < 1:
        raise ConfigError(f"stsmc.{name} must be a non-empty tuple of numbers, got {values!r}")
    for v in values:
        if not (isinstance(v, int | float) and v > 0 and math.isfinite(v)):
            raise ConfigError(f"stsmc.{name} entries must be positive and finite, got {values!r}")


@dataclass(frozen=True)
class STSMCParams:
    """Gains per component (length 1 = the same for all, or one per component).

    ``k1`` (units of v per sqrt(unit of e), e.g. (m/s)/sqrt(m)), ``k2`` (units of v per second),
    ``integral_limit`` bound on |z| (units of v), ``discretisation`` "implicit" or "explicit".
    """

    # the calibrated baseline controller (softsmith calibrate): k1 is the low gain, scaled by gain_factor_k1
    k1: tuple[float, ...] = (5.51313,)
    k2: tuple[float, ...] = (1.59466,)
    discretisation: str = "explicit"  # forward Euler, as a 50 Hz implementation of the paper's law would be
    integral_limit: tuple[float, ...] = (0.07392,)

    def __post_init__(self) -> None:
        _positive_tuple(self.k1, "k1")
        _positive_tuple(self.k2, "k2")
        _positive_tuple(self.integral_limit, "integral_limit")
        if self.discretisation not in DISCRETISATIONS:
            raise ConfigError(
                f"stsmc.discretisation {self.discretisation!r} unknown; valid: {', '.join(DISCRETISATIONS)}"
            )


def _per_component(values: tuple[float, ...], n: int, name: str) -> np.ndarray:
    if len(values) == 1:
        return np.full(n, float(values[0]))
    if len(values) != n:
        raise ConfigError(f"stsmc.{name} has {len(values)} entries, need 1 or {n}")
    return np.asarray(values, dtype=float)


class SuperTwisting:
    """Super-twisting law with state z (the clamped integral term); see the module doc for the recurrences."""

    def __init__(self, params: STSMCParams, *, n_states: int = 6) -> None:
        self.params = params
        self.n_states = int(n_states)
        self.k1 = _per_component(params.k1, self.n_states, "k1")
        self.k2 = _per_component(params.k2, self.n_states, "k2")
        self.integral_limit = _per_component(params.integral_limit, self.n_states, "integral_limit")
        self.implicit = params.discretisation == "implicit"
        self.reset()

    def reset(self, z0: ArrayLike | None = None) -> None:
        """z_0 = z0 (zeros when None), clamped to the integral limit."""
        if z0 is None:
            self.z = np.zeros(self.n_states)
        else:
            z0 = np.asarray(z0, dtype=float)
            if z0.shape != (self.n_states,) or not np.isfinite(z0).all():
                raise InputError(f"z0 must be a finite ({self.n_states},) vector, got {z0!r}")
            self.z = np.clip(z0, -self.integral_limit, self.integral_limit)

    def step(self, e: ArrayLike, dt_s: float) -> np.ndarray:
        """Read e_k, return v_k (the rate to subtract, units of e per second) and advance z.

        Bad input (shape, NaN/Inf, dt_s <= 0) raises InputError and leaves z unchanged.
        """
        e = np.asarray(e, dtype=float)
        if e.shape != (self.n_states,):
            raise InputError(f"e must have shape ({self.n_states},), got {e.shape}")
        if not np.isfinite(e).all():
            raise InputError(f"e must be finite, got {e}")
        if not (isinstance(dt_s, int | float) and dt_s > 0 and math.isfinite(dt_s)):
            raise InputError(f"dt_s must be positive and finite, got {dt_s!r}")
        if self.implicit:
            v, z_next = self._implicit(e, float(dt_s))
        else:
            v = self.k1 * np.sqrt(np.abs(e)) * np.sign(e) + self.z
            z_next = np.clip(self.z + dt_s * self.k2 * np.sign(e), -self.integral_limit, self.integral_limit)
        self.z = z_next
        return v

    def _implicit(self, e: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        w = e - dt * self.z
        thr = dt * dt * self.k2
        inside = np.abs(w) <= thr
        s = np.where(inside, w / np.maximum(thr, 1e-300), np.sign(w))
        z_free = self.z + dt * self.k2 * s
        z_next = np.clip(z_free, -self.integral_limit, self.integral_limit)
        # Where the clamp is active z_next is fixed, the set-valued term drops out and the implicit
        # equation is e~ + dt k1 |e~|^1/2 sgn(e~) = e - dt z_next (so v = (e - e~) / dt still holds).
        clamped = z_next != z_free
        w = np.where(clamped, e - dt * z_next, w)
        excess = np.where(clamped, np.abs(w), np.maximum(np.abs(w) - thr, 0.0))
        b = dt * self.k1
        # Root of y^2 + b y - excess = 0 written without cancellation: y = 2 excess / (b + sqrt(b^2 + 4 excess)).
        y = 2.0 * excess / (b + np.sqrt(b * b + 4.0 * excess))
        v = self.k1 * np.sign(w) * y + z_next
        return v, z_next
