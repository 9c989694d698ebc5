"""Servo safety clamp and command watchdog: a pure object between the controller and the servo driver.

Recurrence (one call per servo-service tick, at time ``t_k = now_s``; ``g_{k-1}`` the last goal sent,
``dt = t_k - t_{k-1} >= 0``, ``r = max_rate_rad_s``):

- fresh finite command ``c``: ``target = clip(c, lower, upper)``,
  ``g_k = clip(g_{k-1} + clip(target - g_{k-1}, -r dt, r dt), lower, upper)``; the watchdog is fed;
- no command (None) or a rejected one (NaN/Inf): with ``s = t_k - t_fed`` the time since the last
  fresh command,
  - ``s < watchdog_s``: hold, ``g_k = g_{k-1}``;
  - ``watchdog_s <= s < watchdog_s + safe_after_s``: hold (``watchdog_hold``);
  - later: approach the safe pose, ``g_k = g_{k-1} + clip(safe - g_{k-1}, -a dt, a dt)`` with
    ``a = safe_approach_rad_s <= r`` (``watchdog_safe``).

So whatever arrives (NaN, 1e300, a jump, irregular or repeated timestamps), every output lies inside
``[lower_rad, upper_rad]`` and moves at most ``max_rate_rad_s * dt`` per call. Timing: ``step`` reads
the command received for this tick and produces the goal to write now (``ServoApplied`` of tick k).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from common.errors import ConfigError, InputError

STATUS_OK = "ok"  # command applied unchanged (or, with no command, the goal held within the watchdog)
STATUS_CLAMPED = "clamped"  # command limited in position and/or rate
STATUS_REJECTED = "rejected"  # non-finite command: ignored, last goal held
STATUS_WATCHDOG_HOLD = "watchdog_hold"  # no fresh command for watchdog_s: last goal held
STATUS_WATCHDOG_SAFE = "watchdog_safe"  # no fresh command for watchdog_s + safe_after_s: moving to safe pose
STATUSES = (STATUS_OK, STATUS_CLAMPED, STATUS_REJECTED, STATUS_WATCHDOG_HOLD, STATUS_WATCHDOG_SAFE)


@dataclass(frozen=True)
class SafetyParams:
    """Position limits (rad, per servo), rate limit, watchdog timing and the safe pose.

    Defaults suit the simulated arm's servos (winding angle 0..2 pi, 4.8 rad/s); on a real arm set the
    limits to the calibrated range.
    """

    lower_rad: tuple[float, ...] = (0.0,) * 6
    upper_rad: tuple[float, ...] = (2.0 * math.pi,) * 6
    max_rate_rad_s: float = 4.8
    watchdog_s: float = 0.1
    safe_after_s: float = 1.0
    safe_pose_rad: tuple[float, ...] = (0.0,) * 6
    safe_approach_rad_s: float = 0.5

    def __post_init__(self) -> None:
        n = len(self.lower_rad)
        if n == 0:
            raise ConfigError("SafetyParams.lower_rad must have one entry per servo")
        for name in ("upper_rad", "safe_pose_rad"):
            if len(getattr(self, name)) != n:
                raise ConfigError(
                    f"SafetyParams.{name} has {len(getattr(self, name))} entries, lower_rad has {n}"
                )
        lower, upper, safe = (np.array(v, dtype=np.float64) for v in (self.lower_rad, self.upper_rad,
                                                                      self.safe_pose_rad))
        if not (np.all(np.isfinite(lower)) and np.all(np.isfinite(upper)) and np.all(upper > lower)):
            raise ConfigError(
                f"SafetyParams.upper_rad {self.upper_rad} must be finite and above lower_rad {self.lower_rad}"
            )
        if not np.all((safe >= lower) & (safe <= upper)):
            raise ConfigError(f"SafetyParams.safe_pose_rad {self.safe_pose_rad} must lie within the limits")
        for name in ("max_rate_rad_s", "watchdog_s", "safe_approach_rad_s"):
            value = getattr(self, name)
            if not (value > 0 and math.isfinite(value)):
                raise ConfigError(f"SafetyParams.{name} must be positive and finite, got {value!r}")
        if not (self.safe_after_s >= 0 and math.isfinite(self.safe_after_s)):
            raise ConfigError(f"SafetyParams.safe_after_s must be >= 0 and finite, got {self.safe_after_s!r}")
        if not self.safe_approach_rad_s <= self.max_rate_rad_s:
            raise ConfigError(
                f"SafetyParams.safe_approach_rad_s ({self.safe_approach_rad_s}) must not exceed "
                f"max_rate_rad_s ({self.max_rate_rad_s})"
            )


class ServoSafety:
    """Clamp, rate-limit and watchdog servo goals (see the module docstring for the recurrence)."""

    def __init__(self, params: SafetyParams, initial_goal_rad: ArrayLike | None = None, start_s: float = 0.0):
        self.params = params
        self.lower_rad = np.array(params.lower_rad, dtype=np.float64)
        self.upper_rad = np.array(params.upper_rad, dtype=np.float64)
        self.safe_pose_rad = np.array(params.safe_pose_rad, dtype=np.float64)
        self.reset(initial_goal_rad, start_s)

    @property
    def size(self) -> int:
        return self.lower_rad.shape[0]

    def reset(self, initial_goal_rad: ArrayLike | None = None, start_s: float = 0.0) -> None:
        """Start from ``initial_goal_rad`` (default: the safe pose) at time ``start_s``.

        Pass the servos' present positions so the first goals move away from where the servos are; a
        value outside the limits is clipped onto them (that first step may exceed the rate limit, the
        limits come first). The watchdog counts from ``start_s``.
        """
        start = _finite_time(start_s, "start_s")
        goal = self.safe_pose_rad.copy() if initial_goal_rad is None else self._vector(initial_goal_rad)
        if not np.all(np.isfinite(goal)):
            raise InputError("initial_goal_rad contains NaN or Inf")
        self.goal_rad = np.clip(goal, self.lower_rad, self.upper_rad)
        self.last_step_s = start
        self.last_fed_s = start
        self.status = STATUS_OK

    def step(self, command_rad: ArrayLike | None, now_s: float) -> tuple[np.ndarray, str]:
        """Goal for this tick from the command received for it (None: nothing new arrived).

        Returns ``(goal_rad (n,), status)`` with status one of :data:`STATUSES`. A command of the wrong
        shape, or a ``now_s`` that is non-finite or earlier than the previous call, raises InputError with
        the state unchanged. A rejected (non-finite) command is reported as ``rejected`` while the
        watchdog has not expired, and as the watchdog state after that.
        """
        now = _finite_time(now_s, "now_s")
        if now < self.last_step_s:
            raise InputError(f"now_s {now!r} is earlier than the previous step at {self.last_step_s!r}")
        command = None if command_rad is None else self._vector(command_rad)
        dt = now - self.last_step_s
        max_step = self.params.max_rate_rad_s * dt
        last = self.goal_rad
        fresh = command is not None and bool(np.all(np.isfinite(command)))

        if fresh:
            target = np.clip(command, self.lower_rad, self.upper_rad)
            delta = np.clip(target - last, -max_step, max_step)
            # clipping onto the interval only moves toward `last` (inside it), so the rate bound holds
            goal = np.clip(last + delta, self.lower_rad, self.upper_rad)
            status = STATUS_OK if np.array_equal(goal, command) else STATUS_CLAMPED
            self.last_fed_s = now
        else:
            silence = now - self.last_fed_s
            if silence < self.params.watchdog_s:
                goal = last.copy()
                status = STATUS_OK if command is None else STATUS_REJECTED
            elif silence < self.params.watchdog_s + self.params.safe_after_s:
                goal = last.copy()
                status = STATUS_WATCHDOG_HOLD
            else:
                approach = self.params.safe_approach_rad_s * dt
                delta = np.clip(self.safe_pose_rad - last, -approach, approach)
                goal = np.clip(last + delta, self.lower_rad, self.upper_rad)
                status = STATUS_WATCHDOG_SAFE

        self.goal_rad = goal
        self.last_step_s = now
        self.status = status
        return goal.copy(), status

    def _vector(self, value: ArrayLike) -> np.ndarray:
        try:
            arr = np.array(value, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise InputError(f"command_rad: not numeric ({exc})") from exc
        if arr.shape != (self.size,):
            raise InputError(f"command_rad: expected shape ({self.size},), got {arr.shape}")
        return arr


def _finite_time(value: float, name: str) -> float:
    try:
        t = float(value)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name}: not a number ({value!r})") from exc
    if not math.isfinite(t):
        raise InputError(f"{name} must be finite, got {value!r}")
    return t
