"""The calibration's outputs in ``--out``, rewritten from the study after every trial (so they hold every
driver's trials), each through a temporary name:

- ``trials.csv``: one row per finished trial: parameters, the six cell values (mean or median) and standard
  deviations over the seeds, score, max |ln| ratio, worst cell, target, the roundness per gain;
- ``runs.csv``: one row per run: its errors, the stable path's roundness and lag, its lag / oscillation split
  (:func:`core.run.metrics.decompose_circle`);
- ``best.json``: the best trial under the objective, with its ``--set`` lines and the same values as TOML
  tables (:func:`toml_snippet`, written by :func:`common.config.dump_tables`).
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from common.config import apply_overrides, dump_tables
from experiments.calibration.objective import LAG_CUT_GAINS, best_trial, lag_cut_ratios, roundness_by_gain
from experiments.calibration.space import Param, override_text
from experiments.calibration.trials import Trial
from experiments.stats import GAINS, PHASES


def _cell_columns() -> list[str]:
    return [f"{g}_{p}_{s}" for g in GAINS for p in PHASES for s in ("mm", "std_mm")]


def write_trials_csv(path: Path, space: Sequence[Param], trials: Sequence[Trial]) -> None:
    cols = ["trial", "stage", *[p.key for p in space], *_cell_columns(), "score", "max_log_ratio", "worst_cell",
            "target", "floor", "low_cv", "medium_cv", "high_cv", *[f"{g}_cut_ratio" for g in LAG_CUT_GAINS],
            "failed_runs", "model"]
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        for t in trials:
            cells = []
            for g in GAINS:
                for p in PHASES:
                    mean, std, _ = t.cells.get((g, p), (math.nan, math.nan, 0))
                    cells += [f"{mean:.4f}", f"{std:.4f}"]
            failed = sum(1 for r in t.runs if r["error"])
            cv = roundness_by_gain(t.runs)
            cut = lag_cut_ratios(t.cells)
            w.writerow([t.index, t.stage, *[t.values[p.key] for p in space], *cells, f"{t.score:.6f}",
                        f"{t.max_log:.6f}", f"{t.worst:.4f}", f"{t.target:.4f}", f"{t.floor:.4f}",
                        *[f"{cv.get(g, math.nan):.4f}" for g in GAINS], *[f"{cut[g]:.4f}" for g in LAG_CUT_GAINS],
                        failed, t.model_path])


def write_runs_csv(path: Path, trials: Sequence[Trial]) -> None:
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["trial", "gain", "seed", "transient_mm", "stable_mm", "roundness_cv", "lag_deg", "lag_mm",
                    "oscillation_mm", "oscillation_hz", "wall_s", "error"])
        for t in trials:
            for r in t.runs:
                w.writerow([r["trial"], r["gain"], r["seed"], r["transient"], r["stable"], r.get("roundness_cv"),
                            r.get("lag_deg"), r.get("lag_mm"), r.get("oscillation_mm"), r.get("oscillation_hz"),
                            r["wall_s"], r["error"]])


def toml_snippet(space: Sequence[Param], trial: Trial) -> str:
    """The trial's values as TOML tables: the data its ``--set`` lines (:func:`override_text`) set."""
    return dump_tables(apply_overrides({}, [override_text(p, trial.values[p.key]) for p in space]))


def format_cells(trial: Trial, paper: dict[tuple[str, str], float]) -> str:
    lines = ["gain     phase      sim centre +/- std (mm) paper (mm)   sim/paper"]
    for g in GAINS:
        for p in PHASES:
            mean, std, n = trial.cells.get((g, p), (math.nan, math.nan, 0))
            lines.append(f"{g:<8} {p:<10} {mean:8.2f} +/- {std:5.2f} (n={n})  {paper[(g, p)]:8.2f}     "
                         f"{mean / paper[(g, p)]:6.3f}")
    cv = roundness_by_gain(trial.runs)
    lines.append("stable roundness CV: " + ", ".join(f"{g} {cv.get(g, math.nan):.3f}" for g in GAINS))
    cut = lag_cut_ratios(trial.cells)
    if any(math.isfinite(v) for v in cut.values()):
        lines.append("stable error with the dead time cut to one tick / without: "
                     + ", ".join(f"{g} {cut[g]:.3f}" for g in LAG_CUT_GAINS))
    lines.append(f"score {trial.score:.4f} (mean |ln(sim/paper)|), max |ln(sim/paper)| {trial.max_log:.4f}, "
                 f"worst cell {trial.worst:+.1%} off, target {trial.target:.3f} (<= 1: every rule holds)")
    return "\n".join(lines)


def best_record(space: Sequence[Param], trial: Trial, paper: dict[tuple[str, str], float],
                objective: str = "mean") -> dict[str, Any]:
    return {
        "trial": trial.index,
        "stage": trial.stage,
        "objective": objective,
        "score": trial.score,
        "max_log_ratio": trial.max_log,
        "worst_cell": trial.worst,
        "target": trial.target,
        "floor": trial.floor,
        "roundness_cv": roundness_by_gain(trial.runs),
        "lag_cut_ratio": lag_cut_ratios(trial.cells),
        "values": trial.values,
        "set": [f"--set {o}" for o in trial.overrides],
        "model": trial.model_path,
        "toml": toml_snippet(space, trial),
        "cells_mm": {f"{g}/{p}": {"value": trial.cells[(g, p)][0], "std": trial.cells[(g, p)][1],
                                  "paper": paper[(g, p)]} for g in GAINS for p in PHASES if (g, p) in trial.cells},
    }


def write_outputs(out: Path, space: Sequence[Param], trials: Sequence[Trial], paper: dict[tuple[str, str], float],
                  objective: str) -> Trial:
    """trials.csv, runs.csv and best.json from the finished trials (each via a temporary name); the best."""
    best = best_trial(trials, objective)
    for name, write in (("trials.csv", lambda path: write_trials_csv(path, space, trials)),
                        ("runs.csv", lambda path: write_runs_csv(path, trials)),
                        ("best.json", lambda path: path.write_text(
                            json.dumps(best_record(space, best, paper, objective), indent=1)))):
        tmp = out / f".{name}.tmp"
        write(tmp)
        tmp.replace(out / name)
    return best
