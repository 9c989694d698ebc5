"""The learned Smith predictor: KRLST on [pose, velocity, command-history features].

Timing (docs/method.md, one convention everywhere). At tick k, with D = ``horizon_ticks`` (the delay the predictor
compensates, ``PredictorParams.horizon_ticks``; not necessarily the arm's whole lag):

- inputs: the measured pose x_k, the observer velocity xdot_hat_k and the applied command u_{k-1};
- ``z_k = [N_x (x_k - x_ref), N_v xdot_hat_k, N_f features_k]`` (features summarise u up to u_{k-1});
- inference: ``y_hat_k = N_y^-1 mean(z_k)``, the predicted pose change x_{k+D} - x_k (6 components:
  position in m, rotation-vector change in rad), with its variance;
- training pair available at tick k: ``(z_{k-D}, N_y (x_k - x_{k-D}))``. The inputs z are *buffered*
  (by tick) when they are built, never recomputed, so the pair is exactly what inference saw.

Per tick the caller does ``prepare`` (build z_k, buffer it, form the pair of tick k), ``infer(z_k)`` and
``learn(pair)``; the in-process runner calls them in this order through :meth:`step`, the predictor
service runs ``learn`` on a worker thread. Inference at tick k therefore uses the model trained on the
pairs up to tick k-1 (the pair of tick k is learned right after the correction is out).

Normalisation (divide by a scale, per group, after centring): the pose is centred on ``x_ref`` (the
first pose seen after ``reset``, i.e. the arm at rest) and divided by ``pose_scale``; the velocity by
``velocity_scale``; the features (commands centred on the start command given to ``reset``) by ``feature_scale``
(one value per LDN state index / per history age, or a single value); the targets by ``target_scale``.
KRLST's back-to-prior forgetting pulls towards a zero-mean, unit-variance prior, so these scales should
put every group and the target at order 1.

Health: :meth:`LearnedSmithPredictor.diverged` says whether the model state stopped being finite
(``KRLST.healthy()``) or a prediction is out of all proportion (a normalised mean beyond a bound: a
model that learned garbage); :meth:`relearn` then empties the model only - the features, the pose
reference and the buffered inputs stay, so learning restarts at once from the next pair - and counts it.
:meth:`state_dict` / :meth:`load_state_dict` give the whole state (model, features, normalisation
reference, buffers) for snapshots (``services/predictor/snapshot.py``); :meth:`restart_timeline` forgets
only the tick bookkeeping, for a predictor resuming from a snapshot into a run whose ticks it never saw.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numba import njit

from common.config import to_dict
from common.errors import ConfigError, InputError
from core.linalg import checked_vector
from core.predict.features import FeatureBuilder, FeatureParams
from core.predict.krlst import KRLST, KRLSTParams

POSE_DIM = 6


def _positive_tuple(name: str, values: tuple[float, ...], n: int | None = None) -> None:
    if n is not None and len(values) not in (1, n):
        raise ConfigError(f"{name} needs 1 or {n} values, got {len(values)}")
    if not values or not all(v > 0 for v in values):
        raise ConfigError(f"{name} must be positive and finite, got {values}")
    if not all(np.isfinite(values)):
        raise ConfigError(f"{name} must be finite, got {values}")


@dataclass(frozen=True)
class NormalisationParams:
    """Divisors per input group and for the target (see the module docstring). The defaults are ``softsmith
    tune``'s on a 60 s baseline recording of the calibrated arm at medium gain (seed 100), refined in closed loop by
    ``softsmith refine`` on seeds 100-104 (docs/calibration.md, "Predictor"); they serve every method."""

    pose_scale: tuple[float, ...] = (0.0549, 0.0364, 0.169, 0.297, 0.383, 1.67)
    velocity_scale: tuple[float, ...] = (0.468, 0.130, 0.0875, 0.135, 0.667, 0.108)
    feature_scale: tuple[float, ...] = (0.190,)
    target_scale: tuple[float, ...] = (0.000350, 0.0117, 0.0102, 0.0577, 0.00599, 0.144)

    def __post_init__(self) -> None:
        _positive_tuple("pose_scale", self.pose_scale, POSE_DIM)
        _positive_tuple("velocity_scale", self.velocity_scale, POSE_DIM)
        _positive_tuple("feature_scale", self.feature_scale)
        _positive_tuple("target_scale", self.target_scale, POSE_DIM)


@dataclass(frozen=True)
class PredictorParams:
    """Everything the learned Smith predictor needs; ``features.method`` picks ldn3 / hist3 / hist7.

    ``enabled`` says whether a run uses the predictor at all (false: the baseline, ``--method baseline``);
    the predictor object itself does not read it.
    """

    enabled: bool = True
    # the delay it compensates, ticks: the paper's 0.14 s at 50 Hz. The LDN's window is this many ticks, the training
    # target x_k - x_{k-D}, the correction the predicted change over it. A property of the predictor, not of the arm
    # (on a real robot there is no simulated arm to read it from); the arm's own lag chain is [arm]'s
    horizon_ticks: int = 7
    # the inputs it keeps to pair them with their target, ticks (the horizon must fit in it)
    buffer_ticks: int = 64
    features: FeatureParams = field(default_factory=FeatureParams)
    normalisation: NormalisationParams = field(default_factory=NormalisationParams)
    krlst: KRLSTParams = field(default_factory=KRLSTParams)

    def __post_init__(self) -> None:
        for name, value, low in (("buffer_ticks", self.buffer_ticks, 2), ("horizon_ticks", self.horizon_ticks, 1)):
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ConfigError(f"predictor.{name} must be an integer >= {low}, got {value!r}")
        if not self.horizon_ticks < self.buffer_ticks:
            raise ConfigError(f"predictor.horizon_ticks = {self.horizon_ticks} does not fit the predictor's buffer: "
                              f"predictor.buffer_ticks = {self.buffer_ticks} must be larger")


#: the sections of PredictorParams that shape the learned state (a snapshot must match them)
LEARNED_SECTIONS = ("features", "normalisation", "krlst")


@dataclass(frozen=True)
class TrainingPair:
    """(z_{k-D}, normalised x_k - x_{k-D}), formed at tick ``tick`` = k."""

    tick: int
    z: np.ndarray
    y: np.ndarray


@dataclass(frozen=True)
class Prediction:
    """The correction for tick ``tick``: y_hat_k ~ x_{k+D} - x_k and its variance (SI units)."""

    tick: int
    correction: np.ndarray
    variance: np.ndarray
    trained: bool


class LearnedSmithPredictor:
    """Learned Smith predictor (see the module docstring for the equations and the timing)."""

    def __init__(
        self, params: PredictorParams, *, n_servos: int = 6, dt_s: float = 0.02
    ) -> None:
        self.params = params
        self.n_servos = n_servos
        self.horizon_ticks = params.horizon_ticks
        self.dt_s = dt_s
        norm = params.normalisation
        self.features = FeatureBuilder(
            params.features,
            n_servos=n_servos,
            horizon_ticks=params.horizon_ticks,
            dt_s=dt_s,
        )
        per = self.features.size_per_servo
        fs = np.asarray(norm.feature_scale, float)
        if fs.size not in (1, per):
            raise ConfigError(f"feature_scale needs 1 or {per} values for {params.features.method}, got {fs.size}")
        # Features are servo-major: [servo0 index0..per-1, servo1 ...] -> tile the per-index scale.
        feature_scale = np.tile(np.broadcast_to(fs, (per,)), n_servos)
        self._input_scale = np.concatenate(
            [
                np.broadcast_to(np.asarray(norm.pose_scale, float), (POSE_DIM,)),
                np.broadcast_to(np.asarray(norm.velocity_scale, float), (POSE_DIM,)),
                feature_scale,
            ]
        )
        self._target_scale = np.broadcast_to(np.asarray(norm.target_scale, float), (POSE_DIM,)).copy()
        self._target_scale2 = self._target_scale**2
        self.input_dim = self._input_scale.size
        self.model = KRLST(params.krlst, n_outputs=POSE_DIM)
        self.reset()

    def reset(self, u_init_rad: np.ndarray | None = None) -> None:
        """Forget everything: the model, the buffers and the pose reference."""
        u0 = np.zeros(self.n_servos) if u_init_rad is None else u_init_rad
        self.features.reset(u0)
        self.model.reset()
        self._x_ref: np.ndarray | None = None
        # Buffered (tick, z, x) of the last ``buffer_ticks`` ticks, newest last: the pair of tick k takes tick k - D.
        self._buffer: deque[tuple[int, np.ndarray, np.ndarray]] = deque(maxlen=self.params.buffer_ticks)
        self._last_tick: int | None = None
        self.updates = 0
        self.relearns = 0

    # -- the three parts of a tick -------------------------------------------------------------------

    def prepare(
        self, k: int, pose: np.ndarray, velocity: np.ndarray, u_prev_rad: np.ndarray
    ) -> tuple[np.ndarray, TrainingPair | None]:
        """Build and buffer z_k from x_k, xdot_hat_k and u_{k-1}; return (z_k, the pair of tick k or None).

        Ticks must increase; a gap is allowed (a missed tick in real time) and simply leaves no pair for
        the ticks whose partner is missing - a pair is only ever formed from ticks exactly D apart.
        """
        x = _check_vec("pose", pose, POSE_DIM)
        v = _check_vec("velocity", velocity, POSE_DIM)
        if self._last_tick is not None and k <= self._last_tick:
            raise InputError(f"tick {k} is not after the last tick {self._last_tick}")
        feats = self.features.step(u_prev_rad)  # validates u, raises before any state changes otherwise
        if self._x_ref is None:
            self._x_ref = x.copy()
        z = np.empty(self.input_dim)
        _scaled_input(x, self._x_ref, v, feats, self._input_scale, z)
        pair = None
        partner = k - self.horizon_ticks
        for tick, z_old, x_old in reversed(self._buffer):
            if tick <= partner:
                if tick == partner:
                    y = np.empty(POSE_DIM)
                    _scaled_change(x, x_old, self._target_scale, y)
                    pair = TrainingPair(tick=k, z=z_old, y=y)
                break
        self._buffer.append((k, z, x.copy()))
        self._last_tick = k
        return z, pair

    def infer(self, k: int, z: np.ndarray) -> Prediction:
        """y_hat_k = N_y^-1 mean(z_k) and its variance; zero with the prior variance before training."""
        if self.model.dictionary_size == 0:
            return Prediction(k, np.zeros(POSE_DIM), self._target_scale2.copy(), trained=False)
        mean, var = self.model.predict(z)
        return Prediction(k, mean[0] * self._target_scale, var[0] * self._target_scale2, trained=True)

    def learn(self, pair: TrainingPair) -> None:
        """One KRLST update on a buffered training pair."""
        self.model.update(pair.z, pair.y)
        self.updates += 1

    def step(self, k: int, pose: np.ndarray, velocity: np.ndarray, u_prev_rad: np.ndarray) -> Prediction:
        """prepare -> infer -> learn, the in-process order (inference before this tick's training)."""
        z, pair = self.prepare(k, pose, velocity, u_prev_rad)
        prediction = self.infer(k, z)
        if pair is not None:
            self.learn(pair)
        return prediction

    # -- health ----------------------------------------------------------------------------------------

    def diverged(self, prediction: Prediction | None = None, *, max_abs_normalised: float = np.inf) -> bool:
        """True if the model state is not finite, or ``prediction`` is not finite or has a normalised
        mean |y_hat_i / N_y,i| above ``max_abs_normalised`` (the targets are order 1 by construction)."""
        if not self.model.healthy():
            return True
        if prediction is None:
            return False
        c, v = prediction.correction, prediction.variance
        if not (np.all(np.isfinite(c)) and np.all(np.isfinite(v))):
            return True
        return bool(np.max(np.abs(c) / self._target_scale) > max_abs_normalised)

    def relearn(self) -> None:
        """Empty the model (KRLST.reset) and keep everything else; counted in ``relearns``."""
        self.model.reset()
        self.relearns += 1

    def restart_timeline(self) -> None:
        """Forget the buffered ticks and the last tick (the next tick may be any), keep the model, the
        features and the pose reference: for resuming from a snapshot."""
        self._buffer.clear()
        self._last_tick = None

    # -- snapshots -----------------------------------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        """The whole state as plain data and numpy arrays (copies): params, model (``KRLST.state_dict``),
        features and their centre, the pose reference, the buffered (tick, z, x), counters."""
        return {
            "params": to_dict(self.params),
            "n_servos": self.n_servos,
            "horizon_ticks": self.horizon_ticks,
            "dt_s": self.dt_s,
            "krlst": self.model.state_dict(),
            "feature_center_rad": self.features.center_rad.copy(),
            "features": self.features.features,
            "x_ref": None if self._x_ref is None else self._x_ref.copy(),
            "buffer_ticks": np.array([t for t, _z, _x in self._buffer], dtype=np.int64),
            "buffer_z": np.array([z for _t, z, _x in self._buffer]).reshape(-1, self.input_dim),
            "buffer_x": np.array([x for _t, _z, x in self._buffer]).reshape(-1, POSE_DIM),
            "last_tick": self._last_tick,
            "updates": self.updates,
            "relearns": self.relearns,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`. A state of a differently configured predictor -> ConfigError;
        missing keys, wrong shapes or non-finite values -> InputError; either way nothing changes."""
        try:
            # a snapshot that holds the horizon under its earlier name, delay_ticks
            if "horizon_ticks" not in state and "delay_ticks" in state:
                state = {**state, "horizon_ticks": state["delay_ticks"]}
            for name in ("n_servos", "horizon_ticks", "dt_s"):
                if state[name] != getattr(self, name):
                    raise ConfigError(f"snapshot {name} = {state[name]!r}, this predictor has "
                                      f"{getattr(self, name)!r}")
            mine = to_dict(self.params)
            for section in LEARNED_SECTIONS:
                value = mine[section]
                if state["params"].get(section) != value:
                    raise ConfigError(f"snapshot predictor.{section} = {state['params'].get(section)!r} "
                                      f"differs from this predictor's {value!r}")
            model = KRLST.from_state_dict(state["krlst"])
            centre = _check_vec("feature_center_rad", state["feature_center_rad"], self.n_servos)
            feats = _check_vec("features", state["features"], self.features.dim)
            x_ref = None if state["x_ref"] is None else _check_vec("x_ref", state["x_ref"], POSE_DIM)
            ticks = np.asarray(state["buffer_ticks"], dtype=np.int64).reshape(-1)
            zs = _check_rows("buffer_z", state["buffer_z"], ticks.size, self.input_dim)
            xs = _check_rows("buffer_x", state["buffer_x"], ticks.size, POSE_DIM)
            last = state["last_tick"]
            last_tick = None if last is None else int(last)
            counters = int(state["updates"]), int(state["relearns"])
        except (ConfigError, InputError):
            raise
        except (KeyError, TypeError, AttributeError, ValueError) as exc:
            raise InputError(f"not a LearnedSmithPredictor state: {exc!r}") from exc
        if model.n_outputs != POSE_DIM or (model.input_dim or self.input_dim) != self.input_dim:
            raise InputError(f"snapshot model has {model.n_outputs} outputs and input_dim {model.input_dim}, "
                             f"expected {POSE_DIM} and {self.input_dim}")
        if ticks.size > self.params.buffer_ticks or (ticks.size and last_tick is None):
            raise InputError(f"snapshot buffer of {ticks.size} ticks does not fit predictor.buffer_ticks = "
                             f"{self.params.buffer_ticks}")
        # everything checked: now change the state
        self.model = model
        self.features.set_state(centre, feats)
        self._x_ref = x_ref
        self._buffer = deque(((int(t), z.copy(), x.copy()) for t, z, x in zip(ticks, zs, xs, strict=True)),
                             maxlen=self.params.buffer_ticks)
        self._last_tick = last_tick
        self.updates, self.relearns = counters


def _check_rows(name: str, value: Any, n_rows: int, n_cols: int) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.size == 0 and n_rows == 0:
        return np.zeros((0, n_cols))
    if arr.shape != (n_rows, n_cols):
        raise InputError(f"{name} must have shape ({n_rows}, {n_cols}), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name} contains NaN or Inf")
    return arr


def _check_vec(name: str, value: np.ndarray, n: int) -> np.ndarray:
    return checked_vector(value, n, name)


@njit(cache=True)
def _scaled_input(x, x_ref, v, feats, scale, z):  # pragma: no cover - compiled
    """z = [x - x_ref, v, feats] / scale, element by element (one call instead of four numpy temporaries)."""
    n_x = x.shape[0]
    for i in range(n_x):
        z[i] = (x[i] - x_ref[i]) / scale[i]
        z[n_x + i] = v[i] / scale[n_x + i]
    for j in range(feats.shape[0]):
        z[2 * n_x + j] = feats[j] / scale[2 * n_x + j]


@njit(cache=True)
def _scaled_change(x, x_old, scale, y):  # pragma: no cover - compiled
    """y = (x - x_old) / scale: the normalised training target x_k - x_{k-D}."""
    for i in range(x.shape[0]):
        y[i] = (x[i] - x_old[i]) / scale[i]
