"""Offline tuning of the learned predictor on a recording (the paper's first tuning stage).

A recording gives, per tick k, the measured pose x_k and the applied command u_k. Replaying them through
the observer and a fresh :class:`LearnedSmithPredictor` - predict y_hat_k, then learn the pair of tick k,
exactly the online order - gives the *prequential* modelling error: XY RMS of y_hat_k - (x_{k+D} - x_k)
over the ticks after a warm-up. The search varies the normalisation scales (as factors on the current
ones), the kernel length scale, the regularisation and the forgetting factor (and optionally the budget)
with a random log-uniform search around the current values, keeping the best.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from common.errors import ConfigError, RecordingError
from core.control.observer import VelocityObserver
from core.predict.features import FeatureParams
from core.predict.smith import LearnedSmithPredictor, PredictorParams
from core.run.config import RunConfig
from core.run.trace import Trace


@dataclass(frozen=True)
class Recording:
    """What tuning needs: measured poses (N, 6), applied commands (N, 6), the start command, timing."""

    pose: np.ndarray
    applied_rad: np.ndarray
    u_init_rad: np.ndarray
    dt_s: float
    delay_ticks: int

    def __post_init__(self) -> None:
        if self.pose.ndim != 2 or self.pose.shape[1] != 6 or self.applied_rad.shape != self.pose.shape:
            raise RecordingError(f"recording needs poses and commands of shape (N, 6), got {self.pose.shape} "
                                 f"and {self.applied_rad.shape}")
        if self.pose.shape[0] <= 4 * self.delay_ticks:
            raise RecordingError(f"recording too short: {self.pose.shape[0]} ticks")
        if not (np.isfinite(self.pose).all() and np.isfinite(self.applied_rad).all()):
            raise RecordingError("recording contains NaN or Inf")

    @classmethod
    def from_trace(cls, trace: Trace, u_init_rad: np.ndarray | None = None) -> Recording:
        meta = trace.meta
        u0 = trace.applied_rad[0] if u_init_rad is None else u_init_rad
        return cls(trace.pose, trace.applied_rad, np.asarray(u0, float), float(meta.get("dt_s", 0.02)),
                   int(meta.get("delay_ticks", 7)))

    def split(self, fraction: float) -> tuple[Recording, Recording]:
        n = int(round(self.pose.shape[0] * fraction))
        first = replace(self, pose=self.pose[:n], applied_rad=self.applied_rad[:n])
        second = replace(self, pose=self.pose[n:], applied_rad=self.applied_rad[n:], u_init_rad=self.applied_rad[n - 1])
        return first, second


def prequential_xy_rms_mm(rec: Recording, params: PredictorParams, config: RunConfig, *,
                          warmup_ticks: int = 250) -> tuple[float, float]:
    """(modelling XY RMS, No-Pred XY RMS) in mm after ``warmup_ticks``, replaying ``rec`` online."""
    pred = LearnedSmithPredictor(params, n_servos=6, delay_ticks=rec.delay_ticks, dt_s=rec.dt_s)
    pred.reset(rec.u_init_rad)
    obs = VelocityObserver(config.observer, rec.dt_s)
    obs.reset(rec.pose[0])
    n = rec.pose.shape[0]
    y = np.zeros((n, 6))
    u_prev = rec.u_init_rad
    for k in range(n):
        x = rec.pose[k]
        y[k] = pred.step(k, x, obs.step(x), u_prev).correction
        u_prev = rec.applied_rad[k]
    d = rec.delay_ticks
    target = rec.pose[d:] - rec.pose[:-d]
    err = (y[:-d] - target)[warmup_ticks:, :2]
    tgt = target[warmup_ticks:, :2]
    rms = float(np.sqrt(np.mean(np.sum(err**2, axis=1))) * 1e3)
    return rms, float(np.sqrt(np.mean(np.sum(tgt**2, axis=1))) * 1e3)


def with_method(params: PredictorParams, method: str) -> PredictorParams:
    return replace(params, features=replace(params.features, method=method)) if method else params


def perturbed(
    params: PredictorParams, rng: np.random.Generator, *, spread: float, tune_budget: bool
) -> PredictorParams:
    """A random neighbour of ``params``: each knob multiplied by exp(U(-spread, spread))."""

    def f() -> float:
        return float(np.exp(rng.uniform(-spread, spread)))

    n = params.normalisation
    k = params.krlst
    norm = replace(
        n,
        pose_scale=tuple(v * f() for v in _per_group(n.pose_scale)),
        velocity_scale=tuple(v * f() for v in _per_group(n.velocity_scale)),
        feature_scale=tuple(v * f() for v in n.feature_scale),
        target_scale=tuple(v * f() for v in _per_group(n.target_scale)),
    )
    forgetting = 1.0 - min((1.0 - k.forgetting) * f() ** 2, 0.2)
    krlst = replace(k, length_scale=k.length_scale * f(), regularization=k.regularization * f() ** 2,
                    forgetting=forgetting)
    if tune_budget:
        krlst = replace(krlst, budget=int(np.clip(round(k.budget * f()), 10, 400)))
    return replace(params, normalisation=norm, krlst=krlst)


def _per_group(values: tuple[float, ...]) -> tuple[float, ...]:
    """A 1-or-6-valued scale as 6 values, so that every component gets its own random factor."""
    v = np.broadcast_to(np.asarray(values, float), (6,))
    return tuple(v)


@dataclass(frozen=True)
class TuneResult:
    best: PredictorParams
    best_mm: float
    start_mm: float
    no_pred_mm: float
    trials: list[tuple[PredictorParams, float]]


def tune(
    rec: Recording,
    config: RunConfig,
    *,
    method: str = "ldn3",
    trials: int = 60,
    seed: int = 0,
    tune_budget: bool = False,
    progress: Callable[[int, float], None] | None = None,
    warmup_ticks: int = 250,
) -> TuneResult:
    """Random search from ``config.predictor``: first wide (spread 1.5), then around the best (0.5).

    Every candidate is scored by :func:`prequential_xy_rms_mm` over the ticks after ``warmup_ticks``.
    """
    if trials < 1:
        raise ConfigError(f"trials must be >= 1, got {trials}")
    rng = np.random.default_rng(seed)
    start = with_method(config.predictor, method)
    start_mm, no_pred_mm = prequential_xy_rms_mm(rec, start, config, warmup_ticks=warmup_ticks)
    best, best_mm = start, start_mm
    history: list[tuple[PredictorParams, float]] = [(start, start_mm)]
    for i in range(trials):
        spread = 1.5 if i < trials // 2 else 0.5
        cand = perturbed(best, rng, spread=spread, tune_budget=tune_budget)
        try:
            mm, _ = prequential_xy_rms_mm(rec, cand, config, warmup_ticks=warmup_ticks)
        except ConfigError:
            continue
        history.append((cand, mm))
        if mm < best_mm:
            best, best_mm = cand, mm
        if progress is not None:
            progress(i + 1, best_mm)
    return TuneResult(best, best_mm, start_mm, no_pred_mm, history)


__all__ = ["Recording", "prequential_xy_rms_mm", "tune", "TuneResult", "FeatureParams"]
