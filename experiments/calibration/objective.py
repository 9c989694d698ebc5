"""The calibration's objective: the paper's baseline row, a trial's cells over the seeds, and the figures a
search minimises.

The paper reports only its baseline's errors on the real arm (Table I, Baseline row: XY RMS tracking
error in mm, transient = first 22.3 s and stable = last 37.7 s, at the low, medium and high gains;
:func:`experiments.report.paper.paper_baseline_row`). A trial's six cells are the baseline's errors at each
gain and phase, each the mean (or with ``--statistic median`` the median) over the seeds, and it scores

    score = (1/6) sum_cells |ln(sim_cell / paper_cell)|

(0 = every cell equal to the paper's; a cell off by a factor 1.25 either way adds ln 1.25 / 6 = 0.037).
The learned rows are never used: they are what the calibrated simulator predicts.

``--objective`` says what the search minimises. ``mean`` (the default) is the score above; it happily
trades one cell far out for five close ones. ``max`` is the minimax objective

    max_log = max_cells |ln(sim_cell / paper_cell)|

with ties broken by the score (the trials compared as the pair (max_log, score)). ``max_log <= ln 1.25 =
0.223`` puts every cell within a factor 1.25 of the paper's either way, i.e. within [-20 %, +25 %] - a
little stricter on the low side than the "within 25 %" figure ``worst_cell`` = max |sim / paper - 1|.
``worst`` minimises that figure itself, the calibration target (every cell within 25 % of the paper's,
``docs/calibration.md``), again with ties broken by the score.

``target`` asks for the baseline's numbers *and* its character (the acceptance rules of a credible arm,
``docs/calibration.md``), as one figure whose value <= 1 means every rule holds::

    target = max( max_cells |sim / paper - 1| / 0.20,             each cell within 20 %
                  max_cells std_sim / (3 std_paper),              repeatable: at most 3x the paper's spread
                  max_{low, medium} CV_stable / 0.08,             a round path at low and medium gain
                  (high_cut / high) / 0.5,                        the delay makes the high gain fail ...
                  |low_cut / low - 1| / 0.25 )                    ... and not the low gain

``floor`` is the same figure with every cell within 30 % (the hard floor: ``FLOOR_CELL_BAND``) - the character
rules weigh as much as before, the numbers less.

high_cut and low_cut are the stable cells of the same baseline runs with the arm's dead time cut to one tick
(``ArmParams.lag_cut``: the lag chain's transport and tracker latency; the servo loop stays) - the gain ``~cut``
rows of a trial, run with ``target`` only. With the dead time cut the high gain must lose at least half its
error and the low gain change by less than a quarter.

CV_stable is the coefficient of variation of the tip's distance from the circle's centre in the stable phase
(:func:`core.run.metrics.path_character`), the mean over the seeds: a lagging circle has ~0.03-0.06, the
rounded triangle of a drive with a large dead zone ~0.18. Only the baseline's runs enter it, never a learned row.
"""

from __future__ import annotations

import math
import typing
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from common.errors import ConfigError
from experiments.stats import PHASES

if typing.TYPE_CHECKING:
    from experiments.calibration.trials import Trial

STATISTICS = ("mean", "median")


def cell_means(runs: Iterable[dict[str, Any]]) -> dict[tuple[str, str], tuple[float, float, int]]:
    """{(gain, phase): (mean, std, n)} of the tracking error over the runs (dicts with gain, transient,
    stable in mm); a failed run (value None or not finite) makes its cells NaN."""
    return cell_stats(runs, "mean")


def cell_stats(runs: Iterable[dict[str, Any]], statistic: str) -> dict[tuple[str, str], tuple[float, float, int]]:
    """{(gain, phase): (centre, std, n)} with centre the mean or the median over the seeds (see
    ``--statistic``); a failed run (value None or not finite) makes its cells NaN."""
    if statistic not in STATISTICS:
        raise ConfigError(f"unknown statistic {statistic!r}; valid: {', '.join(STATISTICS)}")
    values: dict[tuple[str, str], list[float]] = {}
    for r in runs:
        for p in PHASES:
            v = r.get(p)
            values.setdefault((r["gain"], p), []).append(math.nan if v is None else float(v))
    out = {}
    for key, vs in values.items():
        arr = np.asarray(vs, dtype=float)
        if not np.isfinite(arr).all():
            out[key] = (math.nan, math.nan, len(vs))
        else:
            centre = float(np.median(arr)) if statistic == "median" else float(arr.mean())
            out[key] = (centre, float(arr.std(ddof=1)) if len(vs) > 1 else 0.0, len(vs))
    return out


def _abs_log_ratios(sim_mm: dict[tuple[str, str], float], paper_mm: dict[tuple[str, str], float]) -> list[float] | None:
    """|ln(sim / paper)| per paper cell; None if a cell is missing, non-finite or <= 0."""
    terms = []
    for key, target in paper_mm.items():
        v = sim_mm.get(key, math.nan)
        if not (v is not None and math.isfinite(v) and v > 0):
            return None
        terms.append(abs(math.log(v / target)))
    return terms


def score(sim_mm: dict[tuple[str, str], float], paper_mm: dict[tuple[str, str], float]) -> float:
    """Mean over the paper's cells of |ln(sim / paper)|; inf if a cell is missing, non-finite or <= 0."""
    terms = _abs_log_ratios(sim_mm, paper_mm)
    return math.inf if terms is None else float(np.mean(terms))


def max_log_ratio(sim_mm: dict[tuple[str, str], float], paper_mm: dict[tuple[str, str], float]) -> float:
    """max over the paper's cells of |ln(sim / paper)| (the ``--objective max`` figure); inf if a cell is
    missing, non-finite or <= 0."""
    terms = _abs_log_ratios(sim_mm, paper_mm)
    return math.inf if terms is None else float(max(terms))


#: objective -> the Trial figure it minimises (all but ``mean`` break ties by the mean score)
OBJECTIVE_FIGURES = {"mean": "score", "max": "max_log", "worst": "worst", "target": "target", "floor": "floor"}
#: the ``target`` objective's rules (module doc): cell band, spread over the seeds, roundness
TARGET_CELL_BAND = 0.20
#: the ``floor`` objective's band: the same rules with every cell within 30 % (the acceptance's hard floor)
FLOOR_CELL_BAND = 0.30
TARGET_STD_FACTOR = 3.0
TARGET_ROUNDNESS_CV = 0.08
TARGET_ROUND_GAINS = ("low", "medium")
#: the lag-cut rule: the gains run again with the dead time cut, how their rows are labelled, and the bounds
LAG_CUT_GAINS = ("low", "high")
LAG_CUT_SUFFIX = "~cut"
TARGET_HIGH_CUT_RATIO = 0.5
TARGET_LOW_CUT_CHANGE = 0.25


def lag_cut_label(gain: str) -> str:
    """The gain label of a run with the dead time cut (``low~cut``)."""
    return gain + LAG_CUT_SUFFIX


def lag_cut_ratios(cells: dict[tuple[str, str], tuple[float, float, int]]) -> dict[str, float]:
    """{gain: stable cell with the dead time cut / the stable cell} for the lag-cut gains; NaN where missing."""
    out = {}
    for g in LAG_CUT_GAINS:
        base = cells.get((g, "stable"), (math.nan,))[0]
        cut = cells.get((lag_cut_label(g), "stable"), (math.nan,))[0]
        out[g] = cut / base if math.isfinite(base) and math.isfinite(cut) and base > 0 else math.nan
    return out


def lag_cut_figure(cells: dict[tuple[str, str], tuple[float, float, int]]) -> float:
    """The lag-cut terms of the ``target`` figure (<= 1: with the dead time cut the high gain
    keeps at most half its stable error, the low gain changes by less than 25 %); inf if a cell is missing."""
    ratios = lag_cut_ratios(cells)
    if not all(math.isfinite(r) for r in ratios.values()):
        return math.inf
    return max(ratios["high"] / TARGET_HIGH_CUT_RATIO, abs(ratios["low"] - 1.0) / TARGET_LOW_CUT_CHANGE)
OBJECTIVES = tuple(OBJECTIVE_FIGURES)


def roundness_by_gain(runs: Iterable[dict[str, Any]]) -> dict[str, float]:
    """{gain: mean stable-phase roundness CV over the runs}; NaN for a gain with a failed run."""
    values: dict[str, list[float]] = {}
    for r in runs:
        v = r.get("roundness_cv")
        values.setdefault(r["gain"], []).append(math.nan if v is None else float(v))
    return {g: float(np.mean(vs)) for g, vs in values.items()}


def target_figure(cells: dict[tuple[str, str], tuple[float, float, int]], roundness: dict[str, float],
                  paper_mm: dict[tuple[str, str], float], paper_std_mm: dict[tuple[str, str], float], *,
                  cell_band: float = TARGET_CELL_BAND) -> float:
    """The ``target`` objective (module doc): <= 1 when every cell is within 20 % of the paper's, every
    cell's std over the seeds at most 3x the paper's, the low and medium gains' stable path round (CV <=
    0.08) and the lag-cut rule holds (:func:`lag_cut_figure`); inf if a cell or a roundness is missing or not
    finite."""
    terms = []
    for key, target in paper_mm.items():
        centre, std, _ = cells.get(key, (math.nan, math.nan, 0))
        if not (math.isfinite(centre) and math.isfinite(std)):
            return math.inf
        terms.append(abs(centre / target - 1.0) / cell_band)
        terms.append(std / (TARGET_STD_FACTOR * paper_std_mm[key]))
    for g in TARGET_ROUND_GAINS:
        cv = roundness.get(g, math.nan)
        if not math.isfinite(cv):
            return math.inf
        terms.append(cv / TARGET_ROUNDNESS_CV)
    terms.append(lag_cut_figure(cells))
    return float(max(terms))


def worst_cell(sim_mm: dict[tuple[str, str], float], paper_mm: dict[tuple[str, str], float]) -> float:
    """max over the cells of |sim / paper - 1| (the "within 25 %" figure: <= 0.25); inf if a cell is missing."""
    worst = 0.0
    for key, target in paper_mm.items():
        v = sim_mm.get(key, math.nan)
        if not (v is not None and math.isfinite(v)):
            return math.inf
        worst = max(worst, abs(v / target - 1.0))
    return worst


def check_objective(objective: str) -> None:
    if objective not in OBJECTIVES:
        raise ConfigError(f"unknown objective {objective!r}; valid: {', '.join(OBJECTIVES)}")


def objective_key(trial: Trial, objective: str) -> tuple[float, ...]:
    """What the search minimises: (score,) for ``mean``, (max_log, score) for ``max``, (worst, score) for
    ``worst`` (ties by the mean)."""
    check_objective(objective)
    figure = getattr(trial, OBJECTIVE_FIGURES[objective])
    return (figure,) if objective == "mean" else (figure, trial.score)


def best_trial(trials: Sequence[Trial], objective: str = "mean") -> Trial:
    """The best trial under ``objective``; equal keys go to the earlier trial."""
    return min(trials, key=lambda t: (*objective_key(t, objective), t.index))
