"""``softsmith tune RECORDING``: the first stage of the paper's KRLST tuning, offline on a recording.

Paper, Section IV: "offline analysis with pre-recorded data established the normalization parameters
for each of the KRLST inputs, and suitable orders of magnitude for the kernel width sigma^2, regularization
parameter nu, and forgetting factor lambda" (refined online afterwards by 20-50 %; the dictionary size
is fixed at 80). This command does that stage:

1. load the recording (:func:`experiments.recordings.load_recording`: a trace ``.npz`` or an ``.mcap``);
2. split it by time: the first ``1 - holdout`` for tuning, the rest held out;
3. :func:`experiments.tuning.tune` on the first part: an Optuna search (TPE by default) in a log box
   around the config's predictor settings, each candidate scored by the *prequential* XY RMS error
   (replay online: predict y_hat_k ~ x_{k+D} - x_k, then learn the pair of tick k), after a warm-up; the
   replays run on the engine (a local Dask cluster, or ``--cluster``), the study is kept in
   ``<fragment>-optuna.db`` (or ``--storage``), so an interrupted tuning resumes;
4. score the start and the tuned settings on the held-out part (fresh predictor, same replay), next to
   No-Pred (the error of predicting no motion);
5. write the TOML fragment (``[predictor.normalisation]``, ``[predictor.krlst]``) that ``--config``
   accepts, the figure (error of every trial against each parameter), the search's figure (the error over
   trials, the parameter importances: ``-search.png``), the trials (CSV) and a summary (JSON) next to it,
   and print the table.

The fragment holds the tuned values of *one* feature method (the normalisation of the command
features depends on it); its header says which, and from what recording.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import hashlib
import json
import math
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from common.config import add_config_arguments, alias_overrides, dump_tables, to_dict
from common.errors import ConfigError
from core.predict.features import METHODS
from core.predict.smith import PredictorParams
from core.run.config import RunConfig, check_choice, load_run_config
from core.run.flags import add_run_flags, flag_settings
from experiments import tuning
from experiments.engine import add_engine_arguments
from experiments.recordings import load_recording
from experiments.search import (
    add_search_arguments,
    describe_url,
    finished,
    open_search,
    parallel_trials,
    plot_search,
    sigterm_as_interrupt,
)
from experiments.tuning import Recording, TuneResult, parameter_columns, prequential_xy_rms_mm, with_method

#: ticks each part must score after the warm-up (fewer make the RMS a noisy verdict)
MIN_SCORED_TICKS = 50


@dataclass(frozen=True)
class TuneReport:
    """Outcome of :func:`tune_recording`; errors are prequential XY RMS in mm."""

    result: TuneResult
    start: PredictorParams
    method: str
    first_ticks: int
    held_out_ticks: int
    first_mm: dict[str, float]  # start, tuned, no_pred on the tuning part
    held_out_mm: dict[str, float]  # the same on the held-out part


def split_recording(rec: Recording, holdout: float, warmup_ticks: int) -> tuple[Recording, Recording]:
    """(tuning part, held-out part); a split that leaves a part too short to score is a ConfigError."""
    if not 0 < holdout < 1:
        raise ConfigError(f"--holdout must be in (0, 1), got {holdout}")
    if warmup_ticks < 0:
        raise ConfigError(f"the warm-up must be >= 0 ticks, got {warmup_ticks}")
    first, held_out = rec.split(1.0 - holdout)
    need = warmup_ticks + rec.horizon_ticks + MIN_SCORED_TICKS
    for name, part in (("tuning part", first), ("held-out part", held_out)):
        if part.pose.shape[0] < need:
            raise ConfigError(
                f"the {name} has {part.pose.shape[0]} ticks; with a {warmup_ticks}-tick warm-up and D = "
                f"{rec.horizon_ticks} it needs at least {need}: use a longer recording, a shorter --warmup or "
                f"another --holdout")
    return first, held_out


def tune_recording(
    rec: Recording,
    config: RunConfig,
    *,
    method: str | None = None,
    trials: int = 60,
    seed: int = 0,
    holdout: float = 0.5,
    warmup_ticks: int = 250,
    tune_budget: bool = False,
    progress: Callable[[int, float], None] | None = None,
    **search: Any,
) -> TuneReport:
    """Tune on the first ``1 - holdout`` of ``rec``, score start and tuned settings on the rest (``method``: the
    feature method, None: the config's); ``search`` (engine, study, sampler, parallel, stop) goes to
    :func:`experiments.tuning.tune`."""
    method = config.predictor.features.method if method is None else check_choice("method", method, METHODS)
    first, held_out = split_recording(rec, holdout, warmup_ticks)
    result = tuning.tune(first, config, method=method, trials=trials, seed=seed, tune_budget=tune_budget,
                         progress=progress, warmup_ticks=warmup_ticks, **search)
    start = with_method(config.predictor, method)
    start_ho, no_pred_ho = prequential_xy_rms_mm(held_out, start, config, warmup_ticks=warmup_ticks)
    tuned_ho, _ = prequential_xy_rms_mm(held_out, result.best, config, warmup_ticks=warmup_ticks)
    return TuneReport(
        result=result,
        start=start,
        method=method,
        first_ticks=first.pose.shape[0],
        held_out_ticks=held_out.pose.shape[0],
        first_mm={"start": result.start_mm, "tuned": result.best_mm, "no_pred": result.no_pred_mm},
        held_out_mm={"start": start_ho, "tuned": tuned_ho, "no_pred": no_pred_ho},
    )


# ------------------------------------------------------------------------------------------ outputs
def fragment_toml(params: PredictorParams, header: list[str]) -> str:
    """The ``[predictor.normalisation]`` and ``[predictor.krlst]`` tables of ``params``, every field, under
    ``header`` as comment lines (written by :func:`common.config.dump_tables`)."""
    lines = [f"# {h}".rstrip() for text in header for h in text.splitlines()]
    tables = {"predictor": {name: to_dict(getattr(params, name)) for name in ("normalisation", "krlst")}}
    return "\n".join(lines) + "\n\n" + dump_tables(tables)


def trial_table(trials: list[tuple[PredictorParams, float]]) -> tuple[list[str], np.ndarray, np.ndarray]:
    """(column names, values (n_trials, n_columns), errors mm (n_trials,)) of the columns that vary."""
    rows = [parameter_columns(p) for p, _ in trials]
    names = [c for c in rows[0] if all(c in r for r in rows)]
    values = np.array([[r[c] for c in names] for r in rows])
    varies = np.ptp(values, axis=0) > 1e-12 * np.abs(values).max(axis=0)
    return [c for c, v in zip(names, varies, strict=True) if v], values[:, varies], np.array([e for _, e in trials])


def plot_trials(report: TuneReport, path: Path, title: str) -> Path:
    """One panel per tuned parameter: the tuning-part error of every trial against its value (log x)."""
    import matplotlib.pyplot as plt
    from matplotlib.ticker import NullFormatter

    from experiments.plots import save_figure  # sets the Agg backend

    names, values, errors = trial_table(report.result.trials)
    best = int(np.argmin(errors))
    ncols = min(5, max(1, len(names)))
    nrows = max(1, math.ceil(len(names) / ncols))
    fig, axes = plt.subplots(nrows, ncols, figsize=(3.2 * ncols, 2.6 * nrows), squeeze=False, sharey=True)
    for i, ax in enumerate(axes.flat):
        if i >= len(names):
            ax.set_visible(False)
            continue
        ax.scatter(values[:, i], errors, s=10, color="tab:blue", alpha=0.6, label="trial")
        ax.scatter(values[0, i], errors[0], s=70, marker="*", color="black", zorder=3, label="start")
        ax.scatter(values[best, i], errors[best], s=50, facecolors="none", edgecolors="tab:red", linewidths=1.5,
                   zorder=3, label="tuned")
        ax.axhline(report.first_mm["no_pred"], color="grey", linestyle="--", linewidth=1, label="No-Pred")
        if (values[:, i] > 0).all():
            ax.set_xscale("log")
            ax.xaxis.set_minor_formatter(NullFormatter())  # minor labels collide over narrow ranges
        ax.set_xlabel(names[i])
        if i % ncols == 0:
            ax.set_ylabel("XY RMS (mm)")
        ax.grid(True, alpha=0.3)
    # clip the y range to what is informative (a diverged trial would flatten the rest), No-Pred included
    finite = errors[np.isfinite(errors)]
    if finite.size:
        low, no_pred = float(finite.min()), report.first_mm["no_pred"]
        top = max(min(float(finite.max()), 3.0 * max(no_pred, low)), no_pred, 1.1 * low)
        axes[0, 0].set_ylim(0.9 * low, 1.05 * top)
    axes[0, 0].legend(fontsize=7, loc="best")
    return save_figure(fig, path, title=title)


def write_trials_csv(trials: list[tuple[PredictorParams, float]], path: Path) -> Path:
    rows = [parameter_columns(p) for p, _ in trials]
    names = list(rows[0])
    with path.open("w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["trial", "xy_rms_mm", *names])
        for i, ((_, err), row) in enumerate(zip(trials, rows, strict=True)):
            w.writerow([i, repr(float(err)), *(repr(row.get(c, float("nan"))) for c in names)])
    return path


def format_table(report: TuneReport) -> str:
    f, h = report.first_mm, report.held_out_mm
    lines = [
        f"| prequential XY RMS, {report.method} (mm) | tuning part ({report.first_ticks} ticks) | "
        f"held-out part ({report.held_out_ticks} ticks) |",
        "| --- | ---: | ---: |",
        f"| start (config) | {f['start']:.3f} | {h['start']:.3f} |",
        f"| tuned | {f['tuned']:.3f} | {h['tuned']:.3f} |",
        f"| No-Pred | {f['no_pred']:.3f} | {h['no_pred']:.3f} |",
    ]
    change = 100.0 * (h["tuned"] / h["start"] - 1.0) if h["start"] > 0 else float("nan")
    lines.append(f"\nheld-out change, tuned vs start: {change:+.1f} %")
    return "\n".join(lines)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


# ------------------------------------------------------------------------------------------ CLI
def add_tune_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", metavar="RECORDING", help="a trace (.npz) or a bus recording (.mcap)")
    add_run_flags(parser, ("method", "horizon"))
    parser.add_argument("--budget", type=int, default=None, metavar="N",
                        help="KRLST dictionary size M, fixed during the search (default: the config's)")
    parser.add_argument("--tune-budget", action="store_true", help="let the search vary M as well")
    parser.add_argument("--trials", type=int, default=60, metavar="N",
                        help="the search's goal: trials after the start (default 60); a resumed study runs the ones it "
                        "lacks")
    parser.add_argument("--seed", type=int, default=0, help="seed of the sampler (default 0)")
    parser.add_argument("--holdout", type=float, default=0.5, metavar="FRACTION",
                        help="last part of the recording held out for the evaluation (default 0.5)")
    parser.add_argument("--warmup", type=float, default=5.0, metavar="S",
                        help="seconds at the start of each part not scored (the learner is empty; default 5)")
    parser.add_argument("--robot", default="sim0", help="robot namespace in an .mcap recording (default sim0)")
    parser.add_argument("--allow-truncated", action="store_true",
                        help="read the complete chunks of an .mcap file the recorder never closed")
    parser.add_argument("--out", default=None, metavar="FILE",
                        help="the TOML fragment (default runs/tune-<recording>-<method>.toml); the figure (.png), "
                        "the trials (-trials.csv) and a summary (.json) go next to it")
    add_config_arguments(parser)
    add_engine_arguments(parser)
    add_search_arguments(parser, default_study="tune", storage_default="sqlite:///<fragment>-optuna.db")
    parser.add_argument("--json", action="store_true", help="print one JSON summary object last")


def tune(args: argparse.Namespace) -> int:
    """The ``softsmith tune`` handler (see the module docstring)."""
    from tqdm import tqdm

    if args.trials < 1:
        raise ConfigError(f"--trials must be >= 1, got {args.trials}")
    if not (args.warmup >= 0 and math.isfinite(args.warmup)):
        raise ConfigError(f"--warmup must be >= 0 s, got {args.warmup}")
    flags = flag_settings(args)
    if args.budget is not None:  # an alias of predictor.krlst.budget, like the run flags
        flags[f"--budget {args.budget}"] = {"predictor.krlst.budget": args.budget}
    config = load_run_config(args.config, alias_overrides(flags, args.overrides))
    if not config.predictor.enabled:
        raise ConfigError("softsmith tune tunes a learned predictor, but the config says predictor.enabled = false "
                          "(a file, --set or --method baseline): give --method ldn3, hist3 or hist7")
    method = config.predictor.features.method
    path = Path(args.recording)
    rec = load_recording(path, robot=args.robot, config=config, allow_truncated=args.allow_truncated)
    warmup_ticks = int(round(args.warmup / rec.dt_s))
    out = Path(args.out) if args.out else Path("runs") / f"tune-{path.stem}-{method}.toml"
    stream = sys.stderr if args.json else sys.stdout

    split_recording(rec, args.holdout, warmup_ticks)  # a bad split is refused before the search opens
    # what the score means: a study that holds other settings is refused
    start = tuning.with_method(config.predictor, method)
    settings = {"recording_sha256": _sha256(path), "method": method, "holdout": args.holdout,
                "warmup_ticks": warmup_ticks, "tune_budget": bool(args.tune_budget), "start": repr(start),
                "config": {k: repr(v) for k, v in sorted(vars(config).items()) if k != "predictor"}}
    stop = threading.Event()
    with contextlib.ExitStack() as stack:
        found = stack.enter_context(open_search(
            storage=args.storage, default_db=out.with_name(out.stem + "-optuna.db"), study_name=args.study_name,
            settings=settings, sampler=args.sampler, seed=args.seed,
            x0=tuning.start_values(start, tuning.knobs(start, tune_budget=args.tune_budget)),
            cluster=args.cluster, workers=args.workers))
        done = max(0, len(finished(found.study)) - 1)
        # tqdm decides itself (disable=None): a bar on a terminal, nothing in a log file
        bar = stack.enter_context(tqdm(total=args.trials, initial=min(done, args.trials), desc="softsmith tune",
                                       unit="trial", file=sys.stderr, disable=None))

        def progress(i: int, best_mm: float) -> None:
            bar.update(i - bar.n)
            bar.set_postfix_str(f"best {best_mm:.3f} mm")

        with sigterm_as_interrupt():
            report = tune_recording(rec, config, method=method, trials=args.trials, seed=args.seed,
                                    holdout=args.holdout, warmup_ticks=warmup_ticks, tune_budget=args.tune_budget,
                                    progress=progress, engine=found.engine, study=found.study,
                                    sampler=args.sampler,
                                    parallel=parallel_trials(args.parallel_trials, found.engine, 1), stop=stop)

    n = rec.pose.shape[0]
    sources = ["the defaults in code", *map(str, args.config), *(f"--set {o}" for o in args.overrides)]
    f, h = report.first_mm, report.held_out_mm
    header = [
        f"softsmith tune: predictor settings for method {method}, tuned offline (paper Sec. IV, first stage)",
        f"recording: {path.resolve()} (sha256 {_sha256(path)[:16]}, {n} ticks = {n * rec.dt_s:g} s, "
        f"dt {rec.dt_s:g} s, delay {rec.horizon_ticks} ticks)",
        f"tuned on ticks 0..{report.first_ticks - 1}, evaluated on ticks {report.first_ticks}..{n - 1}; "
        f"{args.trials} trials, seed {args.seed}, warm-up {warmup_ticks} ticks, budget "
        f"{'searched' if args.tune_budget else f'fixed at {report.result.best.krlst.budget}'}",
        f"started from: {', '.join(sources)}",
        f"prequential XY RMS (mm): tuning part start {f['start']:.3f} -> tuned {f['tuned']:.3f} (No-Pred "
        f"{f['no_pred']:.3f}); held-out start {h['start']:.3f} -> tuned {h['tuned']:.3f} (No-Pred {h['no_pred']:.3f})",
        f"written {time.strftime('%Y-%m-%d %H:%M:%S')}; use: softsmith experiment --method {method} --config "
        f"{out.name}",
    ]
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(fragment_toml(report.result.best, header), encoding="utf-8")
    png = plot_trials(report, out.with_suffix(".png"),
                      f"softsmith tune {method}: prequential XY RMS of {len(report.result.trials)} settings "
                      f"on the tuning part of {path.name}")
    csv_path = write_trials_csv(report.result.trials, out.with_name(out.stem + "-trials.csv"))
    search_png = plot_search(found.study, out.with_name(out.stem + "-search.png"), value_label="XY RMS (mm)",
                             title=f"softsmith tune {method}: {len(report.result.trials)} trials, {args.sampler}, "
                             f"on the tuning part of {path.name}")
    summary = {
        "recording": str(path),
        "method": method,
        "trials": args.trials,
        "seed": args.seed,
        "warmup_ticks": warmup_ticks,
        "ticks": {"tuning": report.first_ticks, "held_out": report.held_out_ticks},
        "tuning_mm": report.first_mm,
        "held_out_mm": report.held_out_mm,
        "fragment": str(out),
        "figure": str(png),
        "trials_csv": str(csv_path),
        "search_figure": str(search_png),
        "storage": describe_url(found.url),
    }
    out.with_suffix(".json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    print(format_table(report), file=stream)
    if h["tuned"] >= h["start"]:
        print("warning: the tuned settings do not beat the start on the held-out part (they fit the tuning part "
              "only): use a longer recording or fewer trials", file=stream)
    print(f"config fragment: {out}\nfigure: {png}, {search_png}\ntrials: {csv_path}", file=stream)
    if args.json:
        print(json.dumps(summary))
    return 0


__all__ = ["tune_recording", "TuneReport", "fragment_toml", "parameter_columns", "trial_table", "plot_trials",
           "add_tune_arguments", "tune"]
