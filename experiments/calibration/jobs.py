"""The calibration's engine jobs: a trial's baseline runs (one per gain and seed) and, with ``--identify``, the
SINDYc model of the trial's own arm, sent to the engine (:mod:`experiments.engine`: a local Dask cluster of
``--workers`` processes, or ``--cluster``).

Each run is :func:`core.run.closed_loop.run_experiment` with the baseline - the same objects every
experiment uses - on the trial's config (base files <- base overrides <- the trial's overrides), loaded once
per distinct setting on the driver and sent with the run. A run that fails (a setting that makes the loop
diverge, a config or model file refused, a lost worker) is a ``runs.csv`` row with its error, and its cells
fail, so the trial scores infinity; it never stops the search.

With ``--identify`` each trial runs the controller on a SINDYc model identified on that trial's own arm
(:class:`ModelPerArm`: the shipped model's recipe, ~4 s per distinct arm, files in ``OUT/models``) instead of
the shipped model; it is what a search over the arm's mechanics (stiffnesses, pretension, masses) needs, and
without it such a search warns.
"""

from __future__ import annotations

import hashlib
import math
import threading
import typing
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from experiments.calibration.objective import (
    FLOOR_CELL_BAND,
    LAG_CUT_GAINS,
    cell_stats,
    lag_cut_label,
    max_log_ratio,
    roundness_by_gain,
    score,
    target_figure,
    worst_cell,
)
from experiments.engine import Engine, Interrupted, TaskLost
from experiments.report.paper import paper_baseline_std
from experiments.stats import GAINS

if typing.TYPE_CHECKING:
    from experiments.calibration.trials import Trial
    from experiments.identification import IdentificationParams


@dataclass(frozen=True)
class RunJob:
    trial: int
    gain: str
    seed: int
    overrides: tuple[str, ...]
    lag_cut: bool = False  # the arm's dead time cut to one tick (ArmParams.lag_cut); the row's gain is "<gain>~cut"


@dataclass(frozen=True)
class RunPayload:
    """What one baseline run needs on a worker: the trial's loaded config and the controller's model."""

    trial: int
    gain: str
    seed: int
    config: Any
    model: Any


def run_task(payload: RunPayload) -> dict[str, Any]:
    """One baseline run of one trial (on a worker); a failure is a row with the error, not an exception."""
    from core.run.closed_loop import run_experiment

    p = payload
    try:
        result = run_experiment(p.config, method="baseline", gain=p.gain, seed=p.seed, model=p.model)
    except Exception as exc:  # a setting that makes the loop diverge is a bad trial, not a crash of the search
        return failed_run(p.trial, p.gain, p.seed, f"{type(exc).__name__}: {exc}")
    from core.run.metrics import circle_decomposition, path_character

    tracking = result.metrics.tracking_rms_mm
    character = path_character(result.trace, p.config.protocol.transient_end_s)
    split = circle_decomposition(result.trace, p.config.protocol.transient_end_s)
    return {"trial": p.trial, "gain": p.gain, "seed": p.seed, "transient": tracking["transient"],
            "stable": tracking["stable"], "roundness_cv": character.roundness_cv, "lag_deg": character.lag_deg,
            "lag_mm": split.lag_mm, "oscillation_mm": split.oscillation_mm, "oscillation_hz": split.oscillation_hz,
            "wall_s": result.wall_s, "error": ""}


def failed_run(trial: int, gain: str, seed: int, error: str) -> dict[str, Any]:
    """The runs.csv row of a run that did not finish (its cells fail, so the trial scores infinity)."""
    return {"trial": trial, "gain": gain, "seed": seed, "transient": None, "stable": None, "roundness_cv": None,
            "lag_deg": None, "lag_mm": None, "oscillation_mm": None, "oscillation_hz": None, "wall_s": math.nan,
            "error": error}


def identify_overrides(overrides: Iterable[str]) -> list[str]:
    """The ``--set`` lines of ``softsmith identify`` for the arm of ``overrides``: their ``arm.*`` settings
    (the last one of each key) that the model's recipe does not set, then the recipe."""
    from experiments.identification import MODEL_RECIPE_KEYS, MODEL_RECIPE_OVERRIDES

    arm: dict[str, str] = {}
    for o in overrides:
        key = o.split("=", 1)[0].strip()
        if key.startswith("arm.") and key not in MODEL_RECIPE_KEYS:
            arm.pop(key, None)
            arm[key] = o
    return [*arm.values(), *MODEL_RECIPE_OVERRIDES]


def identify_task(arm: Any, params: Any, shift_ticks: int) -> Any:
    """On a worker: the SINDYc model identified on ``arm`` with the excitation ``params``, the commands shifted by
    ``shift_ticks`` (the predictor's horizon: the delay the lab knows)."""
    from experiments.identification import identify_arm

    return identify_arm(arm, params, shift_ticks=shift_ticks).model


class ModelPerArm:
    """``--identify``: the controller's SINDYc model of each trial's own arm, as the lab would identify it.

    A trial that changes the arm's mechanics (stiffness, pretension, masses, ...) changes what the shipped
    model was identified on; running the controller with that model would calibrate the model's mismatch
    along with the arm. With this, each trial's arm - the base config plus the trial's overrides plus
    :data:`experiments.identification.MODEL_RECIPE_OVERRIDES`, the recipe of the shipped model - is excited
    and identified with the default excitation (:func:`experiments.identification.identify_arm`; on the
    engine when one is given), and the trial's runs load that model (a ``model.path`` override). Arms equal
    after the recipe (e.g. trials that differ only in backlash or gains) share one model; the files go to
    ``folder``, named by the arm (``model_<hash>.json``), so a resumed search finds the models it made. The
    base trial of the shipped arm re-identifies the shipped model itself (to the bit:
    ``tests/core/test_shipped_model.py``).
    """

    def __init__(self, config_paths: Sequence[str], base_overrides: Sequence[str], folder: Path,
                 params: IdentificationParams | None = None, engine: Engine | None = None,
                 stop: threading.Event | None = None) -> None:
        from experiments.identification import IdentificationParams

        self.config_paths = tuple(config_paths)
        self.base_overrides = tuple(base_overrides)
        self.folder = Path(folder)
        self.params = params or IdentificationParams()  # the default excitation: the shipped model's
        self.engine = engine
        self.stop = stop
        self._paths: dict[str, Path] = {}
        self._lock = threading.Lock()

    @property
    def identified(self) -> int:
        """How many arms were identified (or found identified) so far."""
        return len(self._paths)

    def model_path(self, trial_overrides: Sequence[str]) -> Path:
        """The model file of the arm of ``trial_overrides`` (identified on first use; raises what the
        identification raises)."""
        from core.run.config import load_run_config

        config = load_run_config(self.config_paths, identify_overrides((*self.base_overrides, *trial_overrides)))
        arm, shift = config.arm, config.predictor.horizon_ticks
        key = repr((arm, self.params, shift))
        with self._lock:  # parallel trials: one identification per arm
            if key not in self._paths:
                path = self.folder / f"model_{hashlib.sha256(key.encode()).hexdigest()[:16]}.json"
                if not path.exists():
                    if self.engine is None:
                        model = identify_task(arm, self.params, shift)
                    else:
                        task = self.engine.submit(identify_task, arm, self.params, shift, name="identify")
                        (model,) = self.engine.wait([task], stop=self.stop)
                        if isinstance(model, TaskLost):
                            raise RuntimeError(f"the identification's worker was lost: {model.error}")
                    self.folder.mkdir(parents=True, exist_ok=True)
                    tmp = path.with_name(f".{path.name}.tmp")
                    model.save(tmp)
                    tmp.replace(path)
                self._paths[key] = path
            return self._paths[key]


class Evaluator:
    """Runs the jobs of a trial on the engine: each job's config (base files <- base overrides <- the
    trial's) and its model are loaded here, once per distinct setting, and travel with the run."""

    def __init__(self, engine: Engine, config_paths: Sequence[str], base_overrides: Sequence[str],
                 models: ModelPerArm | None = None, stop: threading.Event | None = None) -> None:
        self.engine = engine
        self.config_paths = tuple(config_paths)
        self.base_overrides = tuple(base_overrides)
        self.models = models
        self.stop = stop
        self._model_cache: dict[str, Any] = {}

    def _model(self, path: Path) -> Any:
        from core.control.sindy import SindyModel

        key = str(path)
        if key not in self._model_cache:
            self._model_cache[key] = SindyModel.load(path)
        return self._model_cache[key]

    def run(self, jobs: list[RunJob]) -> list[dict[str, Any]]:
        from core.run.config import load_run_config

        rows: list[dict[str, Any] | None] = [None] * len(jobs)
        payloads, where = [], []
        configs: dict[tuple[tuple[str, ...], bool], Any] = {}
        for i, j in enumerate(jobs):
            try:
                if (j.overrides, j.lag_cut) not in configs:
                    config = load_run_config(self.config_paths, trial_overrides(self.base_overrides, j.overrides))
                    if j.lag_cut:
                        config = lag_cut_config(config)
                    configs[(j.overrides, j.lag_cut)] = (config, self._model(config.model.resolved()))
                config, model = configs[(j.overrides, j.lag_cut)]
            except Exception as exc:  # a setting the config or the model file refuses: a bad trial
                rows[i] = failed_run(j.trial, j.gain, j.seed, f"{type(exc).__name__}: {exc}")
                continue
            payloads.append(RunPayload(j.trial, j.gain, j.seed, config, model))
            where.append(i)
        futures = [self.engine.submit(run_task, p, name=f"trial{p.trial}-{p.gain}-seed{p.seed}") for p in payloads]
        for i, out in zip(where, self.engine.wait(futures, stop=self.stop), strict=True):
            j = jobs[i]
            rows[i] = failed_run(j.trial, j.gain, j.seed, f"worker lost: {out.error}") if isinstance(out, TaskLost) \
                else out
        for row, j in zip(rows, jobs, strict=True):
            if row is not None and j.lag_cut:
                row["gain"] = lag_cut_label(j.gain)
        return [r for r in rows if r is not None]


def trial_overrides(base_overrides: Sequence[str], overrides: Sequence[str]) -> list[str]:
    """A trial's ``--set`` lines over the base's: a key the trial sets (a ``--param``) takes the trial's value, and
    its ``--set`` among the base overrides is only where the search started (trial 0's value), not a second value."""
    searched = {o.split("=", 1)[0].strip() for o in overrides}
    return [*(o for o in base_overrides if o.split("=", 1)[0].strip() not in searched), *overrides]


def lag_cut_config(config: Any) -> Any:
    """``config`` with the arm's dead time cut to one tick (``ArmParams.lag_cut``), beside the configured one."""
    from core.run.config import with_lag_cut

    return with_lag_cut(config, by="softsmith calibrate's lag cut")


def evaluate(trial: Trial, evaluator: Any, seeds: Sequence[int], paper: dict[tuple[str, str], float],
             statistic: str = "mean", paper_std: dict[tuple[str, str], float] | None = None, *,
             lag_cut: bool = False) -> Trial:
    """Run the trial's baseline runs and fill in its cells and figures; ``paper_std`` (the paper's spreads, for
    the ``target`` figure) defaults to the shipped table's; ``lag_cut``: also the low and high gains with the dead
    time cut (the ``target`` figure's rule; without them that figure is inf)."""
    if paper_std is None:
        paper_std = paper_baseline_std()
    overrides = trial.overrides
    if evaluator.models is not None:
        try:
            trial.model_path = str(evaluator.models.model_path(trial.overrides))
        except Interrupted:  # Ctrl-C while the model is identified: the trial is not finished
            raise
        except Exception as exc:  # an arm the identification refuses is a bad trial, not a crash of the search
            trial.runs = [failed_run(trial.index, g, s, f"identification: {type(exc).__name__}: {exc}")
                          for g in GAINS for s in seeds]
            trial.cells = {}
            return trial
        overrides = (*overrides, f"model.path={trial.model_path}")
    jobs = [RunJob(trial.index, g, s, overrides) for g in GAINS for s in seeds]
    if lag_cut:
        jobs += [RunJob(trial.index, g, s, overrides, lag_cut=True) for g in LAG_CUT_GAINS for s in seeds]
    trial.runs = evaluator.run(jobs)
    trial.cells = cell_stats(trial.runs, statistic)
    means = {k: v[0] for k, v in trial.cells.items()}
    trial.score = score(means, paper)
    trial.worst = worst_cell(means, paper)
    trial.max_log = max_log_ratio(means, paper)
    roundness = roundness_by_gain(trial.runs)
    trial.target = target_figure(trial.cells, roundness, paper, paper_std)
    trial.floor = target_figure(trial.cells, roundness, paper, paper_std, cell_band=FLOOR_CELL_BAND)
    return trial
