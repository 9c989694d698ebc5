"""``softsmith refine``: the second stage of the paper's KRLST tuning, closed loop, around the tuned settings.

Paper, Section IV: the offline analysis (``softsmith tune``) "established the normalization parameters ... and
suitable orders of magnitude for the kernel width, regularization and forgetting factor"; "these parameters were
then refined through online experiments, with adjustments of 20-50 % around the initial values to optimize
performance". This command is that refinement on the simulated arm: closed-loop runs of the learned method
(:func:`core.run.closed_loop.run_experiment`, the objects every run uses) at the given gains and seeds, an Optuna
search over factors f_i in [1 / (1 + s), 1 + s] (log-uniform, s = ``--spread``, 0.5 by default: "20-50 %")
applied to the config's values of

- ``predictor.krlst.length_scale``, ``predictor.krlst.regularization`` and 1 - ``predictor.krlst.forgetting``
  (the forgetting factor's distance from 1: the scale that matters);
- each normalisation group (``pose_scale``, ``velocity_scale``, ``feature_scale``, ``target_scale``), scaled as
  a whole (its components keep their ratios from the offline stage);

and minimises the mean XY RMS tracking error over the runs and both phases (the paper's "performance"). Trial 0
is the config itself (all factors 1). The dictionary size stays fixed (the paper's 80).

Use seeds no study or calibration uses (the default 100-104; the study's are 0-19, the held-out calibration
seeds 40-79): nothing is tuned on a seed that is reported. Outputs in ``--out``: ``trials.csv``, ``best.toml``
(the refined ``[predictor.krlst]`` and ``[predictor.normalisation]`` tables, for ``--config``), ``best.json``,
``search.png`` and the study (``optuna.db``, resumable).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import math
import sys
import threading
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from common.config import add_config_arguments, alias_overrides, dump_tables, to_dict
from common.errors import ConfigError
from core.run.config import RunConfig, load_run_config
from core.run.flags import add_run_flags, flag_settings, parse_seeds
from experiments.engine import TaskLost, add_engine_arguments, warm_closed_loop
from experiments.search import add_search_arguments, finished, open_search, plot_search, run_trials
from experiments.stats import GAINS

#: the factors searched (how each applies: ``refined_predictor``)
FACTORS = ("length_scale", "regularization", "one_minus_forgetting", "pose_scale", "velocity_scale",
           "feature_scale", "target_scale")
#: seeds outside every study (0-19) and the calibration's held-out ones (40-79)
DEFAULT_SEEDS = "100-104"


def refined_predictor(params: Any, factors: dict[str, float]) -> Any:
    """``params`` (PredictorParams) with each factor applied (see the module doc); factors of 1 leave it as it is."""
    k, n = params.krlst, params.normalisation
    forgetting = 1.0 - (1.0 - k.forgetting) * factors["one_minus_forgetting"]
    krlst = replace(k, length_scale=k.length_scale * factors["length_scale"],
                    regularization=k.regularization * factors["regularization"], forgetting=forgetting)
    scaled = {g: tuple(v * factors[g] for v in getattr(n, g)) for g in ("pose_scale", "velocity_scale",
                                                                         "feature_scale", "target_scale")}
    return replace(params, krlst=krlst, normalisation=replace(n, **scaled))


def predictor_tables(params: Any) -> dict[str, Any]:
    """The ``[predictor.krlst]`` and ``[predictor.normalisation]`` tables of ``params`` (a ``--config`` file)."""
    data = to_dict(params)
    return {"predictor": {"krlst": data["krlst"], "normalisation": data["normalisation"]}}


@dataclass(frozen=True)
class RefineRun:
    config: RunConfig
    gain: str
    seed: int


def refine_task(run: RefineRun) -> dict[str, Any]:
    """One closed-loop run (on a worker): its tracking errors, or the error that stopped it (a diverged setting)."""
    from core.run.closed_loop import run_experiment

    try:
        tracking = run_experiment(run.config, seed=run.seed, gain=run.gain).metrics.tracking_rms_mm
    except Exception as exc:  # a setting that makes the learner diverge is a bad trial, not the end of the search
        return {"gain": run.gain, "seed": run.seed, "transient": None, "stable": None,
                "error": f"{type(exc).__name__}: {exc}"}
    return {"gain": run.gain, "seed": run.seed, "transient": tracking["transient"], "stable": tracking["stable"],
            "error": ""}


def trial_value(rows: list[dict[str, Any]]) -> float:
    """The mean XY RMS tracking error over the runs and both phases (inf if a run failed)."""
    values = [r[p] for r in rows for p in ("transient", "stable")]
    if not values or any(v is None or not math.isfinite(v) for v in values):
        return math.inf
    return float(np.mean(values))


def add_refine_arguments(parser: argparse.ArgumentParser) -> None:
    add_run_flags(parser, ("method", "horizon", "duration"))
    parser.add_argument("--gains", default="medium,high", metavar="G,G",
                        help="the gains whose runs are scored (default medium,high: where the predictor matters)")
    parser.add_argument("--seeds", default=DEFAULT_SEEDS, metavar="SEEDS",
                        help=f"the runs' seeds (default {DEFAULT_SEEDS}: outside the study's 0-19 and the "
                        "calibration's held-out 40-79)")
    parser.add_argument("--spread", type=float, default=0.5, metavar="S",
                        help="each factor in [1/(1+S), 1+S] (default 0.5: the paper's 20-50 %%)")
    parser.add_argument("--trials", type=int, default=40, metavar="N",
                        help="the search's goal: trials after the start (default 40)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the sampler (default 0)")
    parser.add_argument("--out", default="runs/refine", metavar="DIR", help="output folder (default runs/refine)")
    add_config_arguments(parser)
    add_engine_arguments(parser)
    add_search_arguments(parser, default_study="refine", storage_default="sqlite:///<out>/optuna.db")


def refine(args: argparse.Namespace) -> int:
    """The ``softsmith refine`` handler (see the module docstring)."""
    from tqdm import tqdm

    if args.trials < 0:
        raise ConfigError(f"--trials must be >= 0, got {args.trials}")
    if not (0.0 < args.spread <= 1.0):
        raise ConfigError(f"--spread must be in (0, 1], got {args.spread}")
    gains = tuple(g.strip() for g in args.gains.split(",") if g.strip())
    bad = [g for g in gains if g not in GAINS]
    if bad or not gains:
        raise ConfigError(f"--gains {args.gains!r}: valid gains are {', '.join(GAINS)}")
    seeds = parse_seeds(args.seeds)
    overrides = alias_overrides(flag_settings(args), args.overrides)
    base = load_run_config(args.config, overrides)
    if not base.predictor.enabled:
        raise ConfigError("softsmith refine refines a learned predictor, but the config says predictor.enabled = "
                          "false: give --method ldn3, hist3 or hist7")
    out = Path(args.out)
    settings = {"gains": list(gains), "seeds": list(seeds), "spread": args.spread, "config": list(args.config),
                "overrides": list(overrides), "factors": list(FACTORS)}
    low, high = 1.0 / (1.0 + args.spread), 1.0 + args.spread
    stop = threading.Event()
    with contextlib.ExitStack() as stack:
        found = stack.enter_context(open_search(
            storage=args.storage, default_db=out / "optuna.db", study_name=args.study_name, settings=settings,
            sampler=args.sampler, seed=args.seed, x0={f: 1.0 for f in FACTORS}, cluster=args.cluster,
            workers=args.workers))
        engine, study = found.engine, found.study
        if not study.trials:
            study.enqueue_trial({f: 1.0 for f in FACTORS}, user_attrs={"stage": "base"}, skip_if_exists=True)
        engine.warm(warm_closed_loop)
        bar = stack.enter_context(tqdm(total=1 + args.trials, initial=min(len(finished(study)), 1 + args.trials),
                                       desc="softsmith refine", unit="trial", file=sys.stderr, disable=None))

        def objective(trial: Any) -> float:
            factors = {f: float(trial.suggest_float(f, low, high, log=True)) for f in FACTORS}
            config = replace(base, predictor=refined_predictor(base.predictor, factors))
            futures = [engine.submit(refine_task, RefineRun(config, g, s), name=f"refine{trial.number}-{g}-{s}")
                       for g in gains for s in seeds]
            rows = [{"gain": "?", "seed": -1, "transient": None, "stable": None, "error": f"worker lost: {r.error}"}
                    if isinstance(r, TaskLost) else r for r in engine.wait(futures, stop=stop)]
            trial.set_user_attr("runs", rows)
            return trial_value(rows)

        def on_trial(frozen: Any) -> None:
            write_outputs(out, base, study)
            bar.set_postfix({"error_mm": f"{frozen.value:.3f}", "best": f"{study.best_value:.3f}"})
            bar.update(1)

        try:
            run_trials(study, objective, total=1 + args.trials, on_trial=on_trial, stop=stop)
        finally:
            if finished(study):
                write_outputs(out, base, study)
                plot_search(study, out / "search.png", value_label="mean XY RMS tracking error (mm)",
                            title=f"softsmith refine: {len(finished(study))} trials, seeds {args.seeds}")
    best = min(finished(study), key=lambda t: (t.value, t.number))
    start = next((t for t in finished(study) if t.number == 0), None)
    print(f"softsmith refine: best trial {best.number}: {best.value:.3f} mm"
          + (f" (the config's settings: {start.value:.3f} mm)" if start is not None else "")
          + f"; {out / 'best.toml'}")
    return 0


def write_outputs(out: Path, base: RunConfig, study: Any) -> None:
    """trials.csv, best.json and best.toml from the study's finished trials."""
    trials = finished(study)
    if not trials:
        return
    out.mkdir(parents=True, exist_ok=True)
    with (out / "trials.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["trial", *FACTORS, "mean_tracking_mm", "failed_runs"])
        for t in trials:
            runs = t.user_attrs.get("runs", [])
            w.writerow([t.number, *[f"{t.params[f]:.6g}" for f in FACTORS], f"{t.value:.4f}",
                        sum(1 for r in runs if r["error"])])
    best = min(trials, key=lambda t: (t.value, t.number))
    params = refined_predictor(base.predictor, {f: best.params[f] for f in FACTORS})
    (out / "best.toml").write_text(f"# softsmith refine: trial {best.number}, mean XY RMS tracking error "
                                   f"{best.value:.3f} mm\n" + dump_tables(predictor_tables(params)))
    (out / "best.json").write_text(json.dumps({"trial": best.number, "value_mm": best.value, "factors": best.params,
                                               "runs": best.user_attrs.get("runs", []),
                                               "predictor": predictor_tables(params)}, indent=1))
