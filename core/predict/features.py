"""Feature builders of the learned Smith predictor: a summary of the recently *applied* servo commands.

Timing (docs/method.md): the features of tick k summarise the applied commands over the window that ends at
``u_{k-1}`` - the command of tick k is not known yet when the correction for tick k is inferred.
``FeatureBuilder.step(u_{k-1})`` is therefore called once per tick, before inference, with the previous
tick's applied command; after ``reset(u_init)`` the history is filled with ``u_init`` (the arm at rest
under that command), which is also the LDN's settled state ``m = [u, 0, ..., 0]``.

Variants (paper, Section III-C):

- ``ldn``: one Legendre Delay Network of order p and window theta per servo (``ldn3``: p = 3,
  theta = the delay, 0.14 s): m_{k} = A_d m_{k-1} + B_d u_{k-1}, 6 p features, servo-major.
- ``hist``: the last n applied commands per servo, newest first:
  [u_{k-1}, u_{k-2}, ..., u_{k-n}] for each servo, servo-major (``hist3``: n = 3, ``hist7``: n = 7).

Both are linear in the commands, so centring the commands before the builder is the same as centring
the features; :class:`FeatureBuilder` centres them on the command the run started from (``reset``), so
the arm at rest gives zero features.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.errors import ConfigError, InputError
from core.linalg import checked_vector
from core.predict.ldn import LDNBank, LDNParams

#: The paper's variants: method name -> (kind, default size: LDN order or history length).
METHODS: dict[str, tuple[str, int]] = {"ldn3": ("ldn", 3), "hist3": ("hist", 3), "hist7": ("hist", 7)}


@dataclass(frozen=True)
class FeatureParams:
    """Which summary of the command history the predictor sees.

    ``method`` picks the variant; ``ldn_order`` / ``history_length`` = 0 take the method's default
    (3 for ldn3, 3 for hist3, 7 for hist7), a positive value overrides it (e.g. ``ldn`` of order 6).
    ``ldn_theta_s`` = 0 takes the plant delay (theta = D dt), the paper's choice.
    """

    method: str = "ldn3"
    ldn_order: int = 0
    ldn_theta_s: float = 0.0
    history_length: int = 0

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ConfigError(f"unknown predictor method {self.method!r}; valid: {', '.join(METHODS)}")
        if self.ldn_order < 0 or self.history_length < 0:
            raise ConfigError("ldn_order and history_length must be >= 0 (0 = the method's default)")
        if not self.ldn_theta_s >= 0:
            raise ConfigError(f"ldn_theta_s must be >= 0 (0 = the delay), got {self.ldn_theta_s}")

    @property
    def kind(self) -> str:
        return METHODS[self.method][0]

    @property
    def size_per_servo(self) -> int:
        """LDN order p or history length n."""
        kind, default = METHODS[self.method]
        override = self.ldn_order if kind == "ldn" else self.history_length
        return override or default


class FeatureBuilder:
    """Command-history features for ``n_servos`` servos (see the module docstring for the timing)."""

    def __init__(
        self,
        params: FeatureParams,
        *,
        n_servos: int,
        horizon_ticks: int,
        dt_s: float,
    ) -> None:
        if n_servos < 1 or horizon_ticks < 1 or not dt_s > 0:
            raise ConfigError("n_servos and horizon_ticks must be >= 1 and dt_s > 0")
        self.params = params
        self.n_servos = n_servos
        self.center_rad = np.zeros(n_servos)
        self.size_per_servo = params.size_per_servo
        self.dim = n_servos * self.size_per_servo
        self._bank: LDNBank | None = None
        if params.kind == "ldn":
            theta_s = params.ldn_theta_s or horizon_ticks * dt_s
            self._bank = LDNBank(n_servos, LDNParams(order=self.size_per_servo, theta_s=theta_s, dt_s=dt_s))
        self.reset(self.center_rad)

    def reset(self, u_init_rad: np.ndarray) -> np.ndarray:
        """Start from the arm at rest under ``u_init_rad`` (also the centre of the commands from now on);
        returns the features of tick 0 (zeros)."""
        self.center_rad = self._check(u_init_rad).copy()
        u0 = np.zeros(self.n_servos)
        if self._bank is not None:
            self._bank.reset()
            # The settled state of an LDN under a constant input u is [u, 0, ..., 0].
            state = np.zeros((self.n_servos, self.size_per_servo))
            state[:, 0] = u0
            self._bank.state = state
            self._features = state.reshape(-1).copy()
        else:
            self._history = np.repeat(u0[:, None], self.size_per_servo, axis=1)  # (servo, age)
            self._features = self._history.reshape(-1).copy()
        return self._features.copy()

    def step(self, u_prev_rad: np.ndarray) -> np.ndarray:
        """Take the applied command of tick k-1 and return the features of tick k (shape (dim,))."""
        u = self._check(u_prev_rad) - self.center_rad
        if self._bank is not None:
            self._features = self._bank.step(u)  # a new array every tick: nobody else holds it
        else:
            self._history = np.concatenate([u[:, None], self._history[:, :-1]], axis=1)
            self._features = self._history.reshape(-1).copy()
        return self._features.copy()

    def set_state(self, center_rad: np.ndarray, features: np.ndarray) -> None:
        """Put the builder back into a saved state (a snapshot): its state is exactly its feature vector (the
        LDN states, or the centred history, servo-major), so (centre, features) determine it."""
        centre = self._check(center_rad)
        feats = np.asarray(features, dtype=float)
        if feats.shape != (self.dim,) or not np.all(np.isfinite(feats)):
            raise InputError(f"features must be {self.dim} finite values, got shape {feats.shape}")
        shaped = feats.reshape(self.n_servos, self.size_per_servo)
        self.center_rad = centre.copy()
        if self._bank is not None:
            self._bank.state = shaped
        else:
            self._history = shaped.copy()
        self._features = feats.copy()

    @property
    def features(self) -> np.ndarray:
        return self._features.copy()

    def _check(self, u: np.ndarray) -> np.ndarray:
        return checked_vector(u, self.n_servos, "command")
