"""Identify the controller's SINDYc model by exciting the simulated arm (``softsmith identify``).

The arm starts at rest under ``arm.initial_command_rad`` (mid range: the centre of the workspace the
experiments use), and a smooth random multisine excites every servo within +/- ``amplitude_rad`` of
that command, over ``duration_s``. The poses it measures (with the tracker noise) and the commands that
were applied are handed to :func:`services.controller.identify.identify_sindyc`, delay-aligned with the
arm's ``delay_ticks``. The result is a versioned JSON file (``config/sindyc_model.json`` ships with the
project and is what the controller loads by default).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.errors import ConfigError
from services.controller.identify import Identification, excitation_signal, identify_sindyc
from services.sim.arm import Arm, ArmParams


@dataclass(frozen=True)
class IdentificationParams:
    duration_s: float = 240.0
    amplitude_rad: float = 1.2
    f_min_hz: float = 0.02
    f_max_hz: float = 0.8
    threshold: float = 0.02
    smoothing_window: int = 31
    alpha: float = 1e-3
    seed: int = 1000

    def __post_init__(self) -> None:
        if not self.duration_s > 10:
            raise ConfigError(f"identification duration_s must be > 10 s, got {self.duration_s}")
        if not self.amplitude_rad > 0:
            raise ConfigError(f"amplitude_rad must be > 0, got {self.amplitude_rad}")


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


def identify_arm(arm_params: ArmParams, params: IdentificationParams, *, provenance: str = "") -> Identification:
    x, u = excite_arm(arm_params, params)
    return identify_sindyc(
        x,
        u,
        arm_params.dt_s,
        delay_ticks=arm_params.delay_ticks,
        threshold=params.threshold,
        alpha=params.alpha,
        smoothing_window=params.smoothing_window,
        provenance=provenance
        or (f"softsmith identify: simulated arm, {params.duration_s:g} s multisine excitation "
            f"+/-{params.amplitude_rad:g} rad around {arm_params.initial_command_rad:g} rad, seed {params.seed}"),
    )
