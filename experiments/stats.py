"""The study's statistics (paper, Section V): one-way ANOVA, then Tukey HSD, per gain and phase.

For each (metric, gain, phase) the runs of each method form one group (tracking error: all four methods;
modelling error: the three learners). With k groups, group sizes n_i, N = sum n_i, group means ybar_i and
the grand mean ybar:

- SS_between = sum_i n_i (ybar_i - ybar)^2,  SS_within = sum_i sum_j (y_ij - ybar_i)^2,
- F = (SS_between / (k - 1)) / (SS_within / (N - k)),  p = P(F_{k-1, N-k} > F)   (``scipy.stats.f_oneway``);
- Tukey-Kramer, for each pair i < j: MSE = SS_within / (N - k),
  q = |ybar_i - ybar_j| / sqrt(MSE / 2 (1/n_i + 1/n_j)),  p = P(Q_{k, N-k} > q) with Q the studentized
  range (``scipy.stats.tukey_hsd``); the pair is significant when p < alpha, the CI is at 1 - alpha.

Degenerate inputs (fewer than two groups, a group with fewer than two finite samples, no variance within
the groups) give NaN statistics and a note saying why, never an exception.
"""

from __future__ import annotations

import functools
import math
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy import stats as sps

from common.errors import ConfigError

LEARNERS = ("ldn3", "hist3", "hist7")
TRACKING_GROUPS = ("baseline", *LEARNERS)
PHASES = ("transient", "stable")
GAINS = ("low", "medium", "high")
# metric column of the tidy table -> the methods compared on it
METRIC_GROUPS = {"tracking_rms_mm": TRACKING_GROUPS, "modelling_rms_mm": LEARNERS}


@dataclass(frozen=True)
class TukeyPair:
    """One Tukey HSD comparison: mean_diff_mm = mean(a) - mean(b), CI at 1 - alpha."""

    a: str
    b: str
    mean_diff_mm: float
    p: float
    ci_low_mm: float
    ci_high_mm: float
    significant: bool


@dataclass(frozen=True)
class GroupComparison:
    """One-way ANOVA over the groups and the Tukey pairs; ``note`` is '' unless the input was degenerate."""

    groups: tuple[str, ...]
    n: tuple[int, ...]
    means_mm: tuple[float, ...]
    F: float
    p: float
    pairs: tuple[TukeyPair, ...] = ()
    note: str = ""

    def pair(self, a: str, b: str) -> TukeyPair | None:
        """The comparison of a and b, oriented as mean(a) - mean(b), or None if not computed."""
        for pr in self.pairs:
            if (pr.a, pr.b) == (a, b):
                return pr
            if (pr.a, pr.b) == (b, a):
                return TukeyPair(a, b, -pr.mean_diff_mm, pr.p, -pr.ci_high_mm, -pr.ci_low_mm, pr.significant)
        return None


@functools.lru_cache(maxsize=64)
def _studentized_range_quantile(level: float, k: int, df: int) -> float:
    """q_{level; k, df}; cached because the inverse of the studentized range costs ~0.1 s per call."""
    return float(sps.studentized_range.ppf(level, k, df))


def anova_tukey(samples: Mapping[str, Sequence[float]], *, alpha: float = 0.05) -> GroupComparison:
    """One-way ANOVA of the groups in ``samples`` (name -> values; NaN dropped), then Tukey HSD at ``alpha``.

    The groups keep the mapping's order; pairs are (groups[i], groups[j]) for i < j.
    """
    if not 0 < alpha < 1:
        raise ConfigError(f"alpha must be in (0, 1), got {alpha}")
    names = tuple(samples)
    data = []
    for name in names:
        v = np.asarray(samples[name], dtype=float).ravel()
        data.append(v[np.isfinite(v)])
    n = tuple(int(v.size) for v in data)
    means = tuple(float(v.mean()) if v.size else math.nan for v in data)
    nan = math.nan

    def degenerate(note: str) -> GroupComparison:
        return GroupComparison(names, n, means, nan, nan, (), note)

    if len(names) < 2:
        return degenerate(f"needs at least 2 groups, got {len(names)}")
    small = [f"{name} (n={size})" for name, size in zip(names, n, strict=True) if size < 2]
    if small:
        return degenerate(f"fewer than 2 samples in {', '.join(small)}")
    ss_within = float(sum(np.sum((v - v.mean()) ** 2) for v in data))
    allv = np.concatenate(data)
    if ss_within == 0.0:
        if np.all(allv == allv[0]):
            return degenerate("all values identical: no variance at all")
        return degenerate("zero variance within every group: F is infinite, Tukey undefined")
    k, n_total = len(names), int(allv.size)
    with warnings.catch_warnings(record=True) as caught:
        # the degenerate cases scipy warns about were caught above; anything else goes into the note
        warnings.simplefilter("always")
        f_res = sps.f_oneway(*data)
        hsd = sps.tukey_hsd(*data)
        q_crit = _studentized_range_quantile(1.0 - alpha, k, n_total - k)
    note = "; ".join(sorted({str(w.message) for w in caught}))
    mse = ss_within / (n_total - k)
    pairs = []
    for i in range(k):
        for j in range(i + 1, k):
            p = float(hsd.pvalue[i, j])
            diff = float(hsd.statistic[i, j])
            # the same interval as hsd.confidence_interval(), with the quantile computed once per (k, df)
            half = q_crit * math.sqrt(mse / 2.0 * (1.0 / n[i] + 1.0 / n[j]))
            pairs.append(TukeyPair(names[i], names[j], diff, p, diff - half, diff + half, bool(p < alpha)))
    return GroupComparison(names, n, means, float(f_res.statistic), float(f_res.pvalue), tuple(pairs), note)


@dataclass(frozen=True)
class StudyStatistics:
    """All comparisons of a study, keyed (metric, gain, phase), with tidy DataFrame views."""

    comparisons: dict[tuple[str, str, str], GroupComparison] = field(default_factory=dict)
    alpha: float = 0.05

    def get(self, metric: str, gain: str, phase: str) -> GroupComparison | None:
        return self.comparisons.get((metric, gain, phase))

    def anova_frame(self):
        """One row per (metric, gain, phase): k, n_total, F, p, note."""
        import pandas as pd

        rows = [
            {
                "metric": m,
                "gain": g,
                "phase": ph,
                "groups": " ".join(c.groups),
                "k": len(c.groups),
                "n_total": int(sum(c.n)),
                "F": c.F,
                "p": c.p,
                "note": c.note,
            }
            for (m, g, ph), c in self.comparisons.items()
        ]
        return pd.DataFrame(
            rows, columns=["metric", "gain", "phase", "groups", "k", "n_total", "F", "p", "note"]
        )

    def tukey_frame(self):
        """One row per Tukey pair: mean difference a - b, p, CI, significant."""
        import pandas as pd

        cols = [
            "metric",
            "gain",
            "phase",
            "a",
            "b",
            "mean_diff_mm",
            "p",
            "ci_low_mm",
            "ci_high_mm",
            "significant",
        ]
        rows = [
            {"metric": m, "gain": g, "phase": ph, **pr.__dict__}
            for (m, g, ph), c in self.comparisons.items()
            for pr in c.pairs
        ]
        return pd.DataFrame(rows, columns=cols)


def study_statistics(table, *, alpha: float = 0.05) -> StudyStatistics:
    """ANOVA + Tukey for every metric in METRIC_GROUPS, gain and phase present in the tidy study table.

    ``table`` has one row per run x phase with columns method, gain, phase and the metric columns (the
    ``results.csv`` of a study). Methods absent from the table are left out of the groups.
    """
    for col in ("method", "gain", "phase"):
        if col not in table.columns:
            raise ConfigError(f"study table lacks column {col!r}")
    present_methods = set(table["method"])
    gains = [g for g in GAINS if g in set(table["gain"])]
    phases = [p for p in PHASES if p in set(table["phase"])]
    out: dict[tuple[str, str, str], GroupComparison] = {}
    for metric, groups in METRIC_GROUPS.items():
        if metric not in table.columns:
            continue
        methods = [m for m in groups if m in present_methods]
        for gain in gains:
            for phase in phases:
                sel = table[(table["gain"] == gain) & (table["phase"] == phase)]
                samples = {m: sel.loc[sel["method"] == m, metric].to_numpy(dtype=float) for m in methods}
                out[(metric, gain, phase)] = anova_tukey(samples, alpha=alpha)
    return StudyStatistics(out, alpha)


__all__ = [
    "LEARNERS",
    "TRACKING_GROUPS",
    "PHASES",
    "GAINS",
    "METRIC_GROUPS",
    "TukeyPair",
    "GroupComparison",
    "anova_tukey",
    "StudyStatistics",
    "study_statistics",
]
