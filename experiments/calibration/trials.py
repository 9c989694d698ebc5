"""The calibration's trials: the record of one trial (:class:`Trial`), how an Optuna study keeps it, and the
search that proposes and runs them.

Search: Optuna (:mod:`experiments.search`), in a study kept in ``OUT/optuna.db`` (or ``--storage URL``),
so a search resumes after an interrupt and several drivers can work on one study. Trial 0 is the base
config itself (clipped into the box, with a warning when a value lies outside it - widen the box to
re-measure such a setting); then the sampler (``--sampler``: TPE by default, CMA-ES for a continuous box,
random; seeded by ``--seed``) proposes trials until the study holds ``1 + --trials`` of them. Optuna minimises
the objective's figure (``score``, ``max_log``, ``worst`` or ``target``:
:mod:`experiments.calibration.objective`); the best trial reported is chosen with the tie break by the score.
The runs of a trial go to the engine (:mod:`experiments.calibration.jobs`), ``--parallel-trials`` trials at a
time (default: as many as keep the workers busy).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from experiments.calibration.jobs import evaluate
from experiments.calibration.objective import OBJECTIVE_FIGURES, check_objective
from experiments.calibration.space import Param, base_params, override_text, x0
from experiments.report.paper import paper_baseline_std
from experiments.search import finished, run_trials


@dataclass
class Trial:
    """One setting of the free parameters (its values and their ``--set`` overrides) and what its runs gave:
    the runs.csv rows, the cells {(gain, phase): (centre, std, n)} and the objective's figures."""

    index: int
    stage: str  # "base" (the base config), else the sampler that proposed it ("tpe", "cmaes", "random")
    values: dict[str, float | str]
    overrides: tuple[str, ...]
    runs: list[dict[str, Any]] = field(default_factory=list)
    model_path: str = ""  # with --identify: the model identified on this trial's arm
    cells: dict[tuple[str, str], tuple[float, float, int]] = field(default_factory=dict)
    score: float = math.inf
    worst: float = math.inf
    max_log: float = math.inf
    target: float = math.inf
    floor: float = math.inf


def trial_attrs(trial: Trial) -> dict[str, Any]:
    """What the study keeps of a trial besides its parameters (Optuna user attributes, JSON)."""
    return {"stage": trial.stage, "overrides": list(trial.overrides), "runs": trial.runs, "model": trial.model_path,
            "cells": {f"{g}/{p}": list(v) for (g, p), v in trial.cells.items()}, "score": trial.score,
            "worst": trial.worst, "max_log": trial.max_log, "target": trial.target,
            "floor": trial.floor}


def trial_from_study(frozen: Any) -> Trial:
    """The :class:`Trial` of a finished Optuna trial (see :func:`trial_attrs`)."""
    a = frozen.user_attrs
    cells = {tuple(k.split("/", 1)): (float(v[0]), float(v[1]), int(v[2])) for k, v in a.get("cells", {}).items()}
    return Trial(frozen.number, a.get("stage", "?"), dict(frozen.params), tuple(a.get("overrides", ())),
                 list(a.get("runs", [])), a.get("model", ""), cells, float(a.get("score", math.inf)),
                 float(a.get("worst", math.inf)), float(a.get("max_log", math.inf)), float(a.get("target", math.inf)),
                 float(a.get("floor", math.inf)))


def search(
    space: Sequence[Param],
    evaluator: Any,
    *,
    base_config: Any,
    seeds: Sequence[int],
    paper: dict[tuple[str, str], float],
    n_trials: int,
    study: Any = None,
    sampler: str = "tpe",
    rng_seed: int = 0,
    statistic: str = "mean",
    objective: str = "mean",
    parallel: int = 1,
    on_trial: Callable[[Trial], None] = lambda t: None,
    stop: threading.Event | None = None,
) -> list[Trial]:
    """Trial 0 = the base config (if the study is new), then sampled trials until ``study`` holds
    ``1 + n_trials`` finished ones; returns them all in order (see the module doc). Without ``study``: a new
    one in memory, with ``sampler`` seeded by ``rng_seed``."""
    import optuna

    from experiments.search import make_sampler

    check_objective(objective)
    base = base_params(space, base_config)
    if study is None:
        optuna.logging.set_verbosity(optuna.logging.WARNING)
        study = optuna.create_study(direction="minimize", sampler=make_sampler(sampler, rng_seed, x0=x0(space, base)))
    if not study.trials:  # (two drivers starting a study at once: the same params are queued once)
        study.enqueue_trial(base, user_attrs={"stage": "base"}, skip_if_exists=True)
    figure = OBJECTIVE_FIGURES[objective]
    paper_std = paper_baseline_std()  # read once, not per trial

    def run(ot: Any) -> float:
        values = {p.key: p.suggest(ot) for p in space}
        stage = ot.user_attrs.get("stage", sampler)
        t = Trial(ot.number, stage, values, tuple(override_text(p, values[p.key]) for p in space))
        evaluate(t, evaluator, seeds, paper, statistic, paper_std, lag_cut=objective in ("target", "floor"))
        for k, v in trial_attrs(t).items():
            ot.set_user_attr(k, v)
        return float(getattr(t, figure))

    run_trials(study, run, total=1 + n_trials, parallel=parallel,
               on_trial=lambda ft: on_trial(trial_from_study(ft)), stop=stop)
    return [trial_from_study(ft) for ft in finished(study)]
