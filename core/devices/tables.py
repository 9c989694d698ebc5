"""The device services' config tables: ``[servos]`` (:class:`ServosConfig`) and ``[tracker]``
(:class:`TrackerConfig`), in the same files every softsmith process reads (``config/emulated.toml`` for the
simulated arm's emulated devices, a lab's ``robot.toml`` for the real ones).

Pure data, validated on construction: the device services (``softsmith servos``, ``softsmith tracker``) build
only their own table (:func:`common.config.load_table`), the emulator behind the simulated arm reads both, and
``softsmith up`` builds all of them before it starts anything.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from common import config as cfg
from common.errors import ConfigError
from core.devices.aurora_protocol import AuroraParams
from core.devices.dynamixel_protocol import DynamixelParams
from core.devices.safety import SafetyParams

#: joint count of a ServoCommand (6 goals)
N_SERVOS = 6
_LIMIT_TOLERANCE_RAD = 1e-9


@dataclass(frozen=True)
class ServosConfig:
    """The ``[servos]`` table: the bus, the safety clamp and the service's timing.

    ``rate_hz``: watchdog and feedback rate; ``reopen_s``: how often a lost bus is reopened;
    ``lost_after_failures``: failed transfers without a good read in between before the bus is closed and
    reopened. The safety limits must lie within the calibration limits of ``bus`` (the driver would clip
    otherwise, so the clamp would not describe what is sent); the default clamp spans the default
    calibration (identity, +-pi/2) with the safe pose at its centre.
    """

    bus: DynamixelParams = field(default_factory=DynamixelParams)
    safety: SafetyParams = field(default_factory=lambda: SafetyParams(
        lower_rad=(-math.pi / 2,) * N_SERVOS, upper_rad=(math.pi / 2,) * N_SERVOS,
        safe_pose_rad=(0.0,) * N_SERVOS))
    rate_hz: float = 50.0
    reopen_s: float = 1.0
    lost_after_failures: int = 3

    def __post_init__(self) -> None:
        cfg.check_positive("servos", self, ("rate_hz", "reopen_s"))
        cfg.check_count("servos", self, ("lost_after_failures",))
        if len(self.bus.ids) != N_SERVOS:
            raise ConfigError(f"servos.bus.ids must list {N_SERVOS} servos (a ServoCommand has "
                              f"{N_SERVOS} goals), got {list(self.bus.ids)}")
        if len(self.safety.lower_rad) != N_SERVOS:
            raise ConfigError(f"servos.safety limits must have {N_SERVOS} entries, "
                              f"got {len(self.safety.lower_rad)}")
        ticks = self.bus.tick_map()
        lower, upper = np.array(self.safety.lower_rad), np.array(self.safety.upper_rad)
        tol = _LIMIT_TOLERANCE_RAD
        outside = (lower < ticks.lower_rad - tol) | (upper > ticks.upper_rad + tol)
        if np.any(outside):
            i = int(np.flatnonzero(outside)[0])
            raise ConfigError(
                f"servos.safety limits of servo {self.bus.ids[i]} [{lower[i]:.6g}, {upper[i]:.6g}] rad "
                f"exceed its calibration limits [{ticks.lower_rad[i]:.6g}, {ticks.upper_rad[i]:.6g}] rad"
            )


PACES = ("frames", "fixed")


@dataclass(frozen=True)
class TrackerConfig:
    """The ``[tracker]`` table: the Aurora, the pace and the reconnect policy (``services.tracker.service``).

    ``pace``: ``frames`` publishes each new tracker frame once (the tracker sets the pace), ``fixed`` every
    poll; ``poll_hz``: how often the Aurora is polled; ``reopen_s``: how often a lost device is reopened;
    ``lost_after_failures``: failed polls without a good one before the port is closed and reopened.
    """

    aurora: AuroraParams = field(default_factory=AuroraParams)
    pace: str = "frames"
    poll_hz: float = 200.0
    reopen_s: float = 1.0
    lost_after_failures: int = 3

    def __post_init__(self) -> None:
        if self.pace not in PACES:
            raise ConfigError(f"tracker.pace {self.pace!r} not in {PACES}")
        if not (0 < self.poll_hz <= 1000):
            raise ConfigError(f"tracker.poll_hz must be in (0, 1000], got {self.poll_hz!r}")
        cfg.check_positive("tracker", self, ("reopen_s",))
        cfg.check_count("tracker", self, ("lost_after_failures",))
