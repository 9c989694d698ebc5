"""Offline tuning of the learned predictor on a recording (the paper's first tuning stage).

A recording gives, per tick k, the measured pose x_k and the applied command u_k. Replaying them through
the observer and a fresh :class:`LearnedSmithPredictor` - predict y_hat_k, then learn the pair of tick k,
exactly the online order - gives the *prequential* modelling error: XY RMS of y_hat_k - (x_{k+D} - x_k)
over the ticks after a warm-up. The search (Optuna, :mod:`experiments.search`) varies the normalisation
scales, the kernel length scale, the regularisation and the forgetting factor (and optionally the budget),
each in a log box around the starting value (:func:`knobs`); trial 0 is the start itself. Each trial is one
replay, run on the engine (:mod:`experiments.engine`); the recording travels with it.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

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
    horizon_ticks: int  # the predictor's (config.predictor.horizon_ticks): the target is x_{k+H} - x_k

    def __post_init__(self) -> None:
        if self.pose.ndim != 2 or self.pose.shape[1] != 6 or self.applied_rad.shape != self.pose.shape:
            raise RecordingError(f"recording needs poses and commands of shape (N, 6), got {self.pose.shape} "
                                 f"and {self.applied_rad.shape}")
        if self.pose.shape[0] <= 4 * self.horizon_ticks:
            raise RecordingError(f"recording too short: {self.pose.shape[0]} ticks")
        if not (np.isfinite(self.pose).all() and np.isfinite(self.applied_rad).all()):
            raise RecordingError("recording contains NaN or Inf")

    @classmethod
    def from_trace(cls, trace: Trace, horizon_ticks: int, u_init_rad: np.ndarray | None = None) -> Recording:
        u0 = trace.applied_rad[0] if u_init_rad is None else u_init_rad
        return cls(trace.pose, trace.applied_rad, np.asarray(u0, float), float(trace.meta.get("dt_s", 0.02)),
                   int(horizon_ticks))

    def split(self, fraction: float) -> tuple[Recording, Recording]:
        n = int(round(self.pose.shape[0] * fraction))
        first = replace(self, pose=self.pose[:n], applied_rad=self.applied_rad[:n])
        second = replace(self, pose=self.pose[n:], applied_rad=self.applied_rad[n:], u_init_rad=self.applied_rad[n - 1])
        return first, second


def prequential_xy_rms_mm(rec: Recording, params: PredictorParams, config: RunConfig, *,
                          warmup_ticks: int = 250) -> tuple[float, float]:
    """(modelling XY RMS, No-Pred XY RMS) in mm after ``warmup_ticks``, replaying ``rec`` online."""
    if params.horizon_ticks != rec.horizon_ticks:
        raise ConfigError(f"predictor.horizon_ticks = {params.horizon_ticks}, but the recording was loaded for a "
                          f"horizon of {rec.horizon_ticks} ticks")
    pred = LearnedSmithPredictor(params, n_servos=6, dt_s=rec.dt_s)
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
    d = rec.horizon_ticks
    target = rec.pose[d:] - rec.pose[:-d]
    err = (y[:-d] - target)[warmup_ticks:, :2]
    tgt = target[warmup_ticks:, :2]
    rms = float(np.sqrt(np.mean(np.sum(err**2, axis=1))) * 1e3)
    return rms, float(np.sqrt(np.mean(np.sum(tgt**2, axis=1))) * 1e3)


def with_method(params: PredictorParams, method: str | None) -> PredictorParams:
    """``params`` with feature method ``method`` (None: as they are)."""
    return replace(params, features=replace(params.features, method=method)) if method else params


#: log half-widths of the boxes around the start: factors exp(+-SPREAD) on scales and the length scale,
#: exp(+-2 SPREAD) on the regularisation and on 1 - forgetting (they act over orders of magnitude)
SPREAD = 1.5
POSE_COMPONENTS = ("x", "y", "z", "rx", "ry", "rz")
_GROUPS = ("pose_scale", "velocity_scale", "target_scale")


@dataclass(frozen=True)
class Knob:
    """One tuned number: its name (a trials.csv column), its log box and whether it is an integer."""

    name: str
    low: float
    high: float
    integer: bool = False


def knobs(start: PredictorParams, *, tune_budget: bool) -> list[Knob]:
    """The search space around ``start`` (see :data:`SPREAD`); a knob that is 0 at the start is not tuned."""
    f, f2 = math.exp(SPREAD), math.exp(2 * SPREAD)
    n, k = start.normalisation, start.krlst
    out = []
    for group in _GROUPS:
        for c, v in zip(POSE_COMPONENTS, _per_group(getattr(n, group)), strict=True):
            out.append(Knob(f"{group}.{c}", v / f, v * f))
    out += [Knob(f"feature_scale[{i}]", v / f, v * f) for i, v in enumerate(n.feature_scale)]
    out.append(Knob("length_scale", k.length_scale / f, k.length_scale * f))
    out.append(Knob("regularization", k.regularization / f2, k.regularization * f2))
    if 1.0 - k.forgetting > 0:
        low = (1.0 - k.forgetting) / f2
        out.append(Knob("1 - forgetting", low, max(min((1.0 - k.forgetting) * f2, 0.2), low * 1.0001)))
    if tune_budget:
        out.append(Knob("budget", max(10, math.floor(k.budget / f)), min(400, math.ceil(k.budget * f)), integer=True))
    return [kn for kn in out if kn.low > 0]


def _per_group(values: tuple[float, ...]) -> tuple[float, ...]:
    """A 1-or-6-valued scale as 6 values, so that every component is a knob of its own."""
    return tuple(np.broadcast_to(np.asarray(values, float), (6,)))


def parameter_columns(params: PredictorParams) -> dict[str, float]:
    """The tuned knobs of ``params`` as named scalars (what the figure and the CSV show)."""
    n, k = params.normalisation, params.krlst
    out: dict[str, float] = {}
    for group in _GROUPS:
        out.update({f"{group}.{c}": float(v) for c, v in zip(POSE_COMPONENTS, _per_group(getattr(n, group)),
                                                             strict=True)})
    out.update({f"feature_scale[{i}]": float(v) for i, v in enumerate(n.feature_scale)})
    out["length_scale"] = k.length_scale
    out["regularization"] = k.regularization
    out["1 - forgetting"] = 1.0 - k.forgetting
    out["budget"] = float(k.budget)
    return out


def start_values(start: PredictorParams, space: list[Knob]) -> dict[str, float]:
    """Trial 0: the start's value of every knob."""
    cols = parameter_columns(start)
    return {kn.name: (int(cols[kn.name]) if kn.integer else float(cols[kn.name])) for kn in space}


def with_values(start: PredictorParams, values: dict[str, float]) -> PredictorParams:
    """``start`` with the knobs of ``values`` set (the others as they were)."""
    n, k = start.normalisation, start.krlst

    def group(name: str, current: tuple[float, ...]) -> tuple[float, ...]:
        keys = [f"{name}.{c}" for c in POSE_COMPONENTS]
        if not any(key in values for key in keys):
            return current
        return tuple(float(values.get(key, v)) for key, v in zip(keys, _per_group(current), strict=True))

    norm = replace(n, **{g: group(g, getattr(n, g)) for g in _GROUPS},
                   feature_scale=tuple(float(values.get(f"feature_scale[{i}]", v)) for i, v in
                                       enumerate(n.feature_scale)))
    krlst = replace(k, length_scale=float(values.get("length_scale", k.length_scale)),
                    regularization=float(values.get("regularization", k.regularization)),
                    forgetting=1.0 - float(values.get("1 - forgetting", 1.0 - k.forgetting)),
                    budget=int(values.get("budget", k.budget)))
    return replace(start, normalisation=norm, krlst=krlst)


@dataclass(frozen=True)
class TuneResult:
    best: PredictorParams
    best_mm: float
    start_mm: float
    no_pred_mm: float
    trials: list[tuple[PredictorParams, float]]


def tune_task(rec: Recording, params: PredictorParams, config: RunConfig, warmup_ticks: int) -> tuple[float, float]:
    """One trial on a worker: (prequential XY RMS, No-Pred XY RMS) in mm; inf if the learner diverges."""
    from common.errors import NumericalError

    try:
        return prequential_xy_rms_mm(rec, params, config, warmup_ticks=warmup_ticks)
    except NumericalError:
        return math.inf, math.nan


def tune(
    rec: Recording,
    config: RunConfig,
    *,
    method: str | None = None,
    trials: int = 60,
    seed: int = 0,
    tune_budget: bool = False,
    progress: Callable[[int, float], None] | None = None,
    warmup_ticks: int = 250,
    engine: Any = None,
    study: Any = None,
    sampler: str = "tpe",
    parallel: int | None = None,
    stop: threading.Event | None = None,
) -> TuneResult:
    """Optuna search from ``config.predictor`` (the start is trial 0; ``method``: its feature method, None: the
    config's) until ``study`` holds ``1 + trials`` finished trials; each scored by :func:`prequential_xy_rms_mm`
    over the ticks after ``warmup_ticks``.

    ``progress(i, best_mm)`` after the i-th trial past the start. ``engine``: where the replays run (None: a
    local cluster opened here); ``study``: an Optuna study (None: a new one in memory, ``sampler`` seeded by
    ``seed``). A candidate the predictor's parameters refuse is pruned and does not count."""
    import contextlib

    import optuna

    from experiments.engine import TaskLost, open_engine
    from experiments.search import finished, make_sampler, run_trials

    if trials < 1:
        raise ConfigError(f"trials must be >= 1, got {trials}")
    start = with_method(config.predictor, method)
    space = knobs(start, tune_budget=tune_budget)
    base = start_values(start, space)
    if study is None:
        optuna.logging.set_verbosity(optuna.logging.WARNING)
        study = optuna.create_study(direction="minimize", sampler=make_sampler(sampler, seed, x0=base))
    if not study.trials:  # (two drivers starting a study at once: the same params are queued once)
        study.enqueue_trial(base, user_attrs={"stage": "start"}, skip_if_exists=True)
    with contextlib.ExitStack() as stack:
        if engine is None:
            engine = stack.enter_context(open_engine(quiet=True))

        def objective(trial: Any) -> float:
            values = {kn.name: (trial.suggest_int(kn.name, int(kn.low), int(kn.high), log=True) if kn.integer else
                                trial.suggest_float(kn.name, kn.low, kn.high, log=True)) for kn in space}
            try:
                cand = with_values(start, values)
            except ConfigError as exc:  # a combination the parameters refuse
                raise optuna.TrialPruned(str(exc)) from exc
            task = engine.submit(tune_task, rec, cand, config, warmup_ticks, name=f"tune{trial.number}")
            (out,) = engine.wait([task], stop=stop)
            if isinstance(out, TaskLost):
                raise RuntimeError(f"the replay of trial {trial.number} was lost: {out.error}")
            mm, no_pred = out
            trial.set_user_attr("no_pred_mm", no_pred)
            return float(mm)

        def on_trial(frozen: Any) -> None:
            done = finished(study)
            if progress is not None and len(done) > 1:
                progress(len(done) - 1, min(t.value for t in done))

        run_trials(study, objective, total=1 + trials, parallel=parallel or engine.n_threads(),
                   on_trial=on_trial, stop=stop)
    done = finished(study)
    history = [(with_values(start, t.params), float(t.value)) for t in done]
    first = next((t for t in done if t.user_attrs.get("stage") == "start"), done[0])
    best = min(done, key=lambda t: (t.value, t.number))
    return TuneResult(with_values(start, best.params), float(best.value), float(first.value),
                      float(first.user_attrs["no_pred_mm"]), history)


__all__ = ["Recording", "prequential_xy_rms_mm", "knobs", "Knob", "parameter_columns", "with_values", "tune",
           "tune_task", "TuneResult", "FeatureParams"]
