"""The study's report assembled (:class:`StudyReport`: the cells, the statistics, the findings, the run counts)
and rendered: ``REPORT.md`` (Tables I and II beside the paper's, the ANOVA and Tukey tables, the findings),
``tables.json``, ``cells.csv`` and the ``softsmith study --json`` object.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from experiments.report.findings import Finding, evaluate_findings, format_p
from experiments.report.paper import BASELINE, DISPLAY, NO_PRED, Cells, cell_table, load_paper_tables
from experiments.stats import GAINS, LEARNERS, PHASES, StudyStatistics, study_statistics


@dataclass(frozen=True)
class StudyReport:
    """Everything REPORT.md shows: the cells, the statistics, the findings, and the run counts."""

    cells: Any
    stats: StudyStatistics
    findings: tuple[Finding, ...]
    n_runs: int
    n_done: int
    failed: dict[str, str] = field(default_factory=dict)


def build_report(
    table,
    paper: Mapping[str, Any] | None = None,
    *,
    failed: Mapping[str, Any] | None = None,
    n_runs: int | None = None,
    alpha: float = 0.05,
) -> StudyReport:
    """Cells, statistics and findings of a tidy study table; ``failed`` = run name -> error text."""
    paper = paper if paper is not None else load_paper_tables()
    failed = dict(failed if failed is not None else table.attrs.get("failed", {}))
    failed = {k: (v["error"] if isinstance(v, Mapping) else str(v)) for k, v in failed.items()}
    n_done = int(table.drop_duplicates(["method", "gain", "seed"]).shape[0]) if len(table) else 0
    n_runs = int(n_runs if n_runs is not None else table.attrs.get("n_runs", n_done + len(failed)))
    cells = cell_table(table, paper)
    stats = study_statistics(table, alpha=alpha)
    return StudyReport(cells, stats, evaluate_findings(cells, stats), n_runs, n_done, failed)


def _cell_text(c: Cells, kind: str, phase: str, method: str, gain: str) -> str:
    mean = c.mean(kind, phase, method, gain)
    if mean is None:
        ours = "-"
    else:
        std = c.std(kind, phase, method, gain)
        ours = f"{mean:.2f} ± {std:.2f}" if std is not None else f"{mean:.2f} ± -"
    r = c.row(kind, phase, method, gain)
    paper = (
        ""
        if r is None or not math.isfinite(r.paper_mean_mm)
        else f" (paper {r.paper_mean_mm:.2f} ± {r.paper_std_mm:.2f})"
    )
    return ours + paper


def _markdown_table(report: StudyReport, kind: str) -> list[str]:
    c = Cells(report.cells)
    sub = report.cells[report.cells["table"] == kind]
    gains = [g for g in GAINS if g in set(sub["gain"])]
    order = (BASELINE, *LEARNERS) if kind == "tracking" else (NO_PRED, *LEARNERS)
    methods = [m for m in order if m in set(sub["method"])]
    lines = [
        "| Phase | Method | " + " | ".join(f"{g.capitalize()} gain" for g in gains) + " |",
        "| --- | --- | " + " | ".join("---" for _ in gains) + " |",
    ]
    for phase in PHASES:
        for m in methods:
            lines.append(
                f"| {phase.capitalize()} | {DISPLAY[m]} | "
                + " | ".join(_cell_text(c, kind, phase, m, g) for g in gains)
                + " |"
            )
    return lines


def render_findings(report: StudyReport) -> str:
    """The findings as Markdown list items (also what ``softsmith study`` prints)."""
    lines = []
    for f in report.findings:
        lines.append(f"- **{f.id}** {f.claim}: **{f.label}** - {f.evidence}")
        if f.reason:
            lines.append(f"  - likely reason: {f.reason}")
    return "\n".join(lines)


def render_report(report: StudyReport, *, wall_s: Mapping[str, float] | None = None,
                  settings: str = "") -> str:
    n_ok = sum(1 for f in report.findings if f.verdict)
    lines = [
        "# softsmith study report",
        "",
        f"Runs: {report.n_done} of {report.n_runs} finished, {len(report.failed)} failed. "
        f"Findings reproduced: {n_ok} of {len(report.findings)}.",
    ]
    if settings:
        lines += ["", settings]
    if wall_s:
        lines.append("Wall time: " + ", ".join(f"{k} {v:.1f} s" for k, v in wall_s.items()) + ".")
    if report.failed:
        lines += ["", "Failed runs (see failed.json for the tracebacks):", ""]
        for name, err in sorted(report.failed.items())[:20]:
            lines.append(f"- `{name}`: {err.splitlines()[0] if err else ''}")
        if len(report.failed) > 20:
            lines.append(f"- ... and {len(report.failed) - 20} more")
    lines += ["", "## Table I: XY RMS tracking error (mm), mean ± std, the paper's value beside", ""]
    lines += _markdown_table(report, "tracking")
    lines += [
        "",
        "## Table II: XY RMS modelling error (mm), mean ± std, the paper's value beside",
        "",
        "No-Pred = the RMS of x_{k+D} - x_k over the learning runs' own data.",
        "",
    ]
    lines += _markdown_table(report, "modelling")
    lines += [
        "",
        "## Statistics",
        "",
        f"One-way ANOVA per gain and phase, then Tukey HSD (alpha = {report.stats.alpha}). Paper: tracking "
        "ANOVA p = 0.1787 at low gain, p < 0.0001 at medium and high gain.",
        "",
        "| Metric | Gain | Phase | Groups | F | p | Note |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for (metric, gain, phase), comp in report.stats.comparisons.items():
        f_text = "nan" if not math.isfinite(comp.F) else f"{comp.F:.2f}"
        lines.append(
            f"| {metric.split('_')[0]} | {gain} | {phase} | {', '.join(DISPLAY[g] for g in comp.groups)} "
            f"| {f_text} | {format_p(comp.p)} | {comp.note} |"
        )
    lines += [
        "",
        "Tukey pairs (difference = first - second):",
        "",
        "| Metric | Gain | Phase | Pair | Difference (mm) | CI (mm) | p | Significant |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for (metric, gain, phase), comp in report.stats.comparisons.items():
        for pr in comp.pairs:
            lines.append(
                f"| {metric.split('_')[0]} | {gain} | {phase} | {DISPLAY[pr.a]} - {DISPLAY[pr.b]} | "
                f"{pr.mean_diff_mm:+.2f} | [{pr.ci_low_mm:+.2f}, {pr.ci_high_mm:+.2f}] | {format_p(pr.p)} | "
                f"{'yes' if pr.significant else 'no'} |"
            )
    lines += ["", "## Findings", "", render_findings(report), ""]
    return "\n".join(lines)


def _clean(obj: Any) -> Any:
    """JSON-safe: NaN / inf become null, numpy scalars plain numbers."""
    if isinstance(obj, Mapping):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    if hasattr(obj, "item") and not isinstance(obj, str):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _tables_json(report: StudyReport) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for r in report.cells.itertuples(index=False):
        out.setdefault(f"{r.table}_mm", {}).setdefault(r.phase, {}).setdefault(r.method, {})[r.gain] = {
            "mean": r.mean_mm,
            "std": r.std_mm,
            "n": int(r.n),
            "paper": [r.paper_mean_mm, r.paper_std_mm],
        }
    return _clean(out)


def _atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_report(
    table,
    out_dir: str | Path,
    paper: Mapping[str, Any] | None = None,
    *,
    report: StudyReport | None = None,
    failed: Mapping[str, Any] | None = None,
    wall_s: Mapping[str, float] | None = None,
    settings: str = "",
) -> Path:
    """Write ``REPORT.md``, ``tables.json`` and ``cells.csv`` into ``out_dir``; return the REPORT.md path.
    ``settings``: a line on what the runs were (the predictor's horizon beside the arm's lag), shown under the
    run counts."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    report = report or build_report(table, paper, failed=failed)
    _atomic_write_text(out_dir / "tables.json", json.dumps(_tables_json(report), indent=1))
    _atomic_write_text(out_dir / "cells.csv", report.cells.to_csv(index=False))
    path = out_dir / "REPORT.md"
    _atomic_write_text(path, render_report(report, wall_s=wall_s, settings=settings))
    return path


def summary_json(
    table,
    paper: Mapping[str, Any] | None = None,
    *,
    report: StudyReport | None = None,
    failed: Mapping[str, Any] | None = None,
    wall_s: Mapping[str, float] | None = None,
) -> dict:
    """The ``softsmith study --json`` object: cells, ANOVA p-values, finding verdicts, run counts, wall_s."""
    report = report or build_report(table, paper, failed=failed)
    anova = [
        {"metric": m, "gain": g, "phase": ph, "F": c.F, "p": c.p, "note": c.note}
        for (m, g, ph), c in report.stats.comparisons.items()
    ]
    return _clean(
        {
            "runs": {"planned": report.n_runs, "done": report.n_done, "failed": len(report.failed)},
            "cells": report.cells.to_dict(orient="records"),
            "anova": anova,
            "findings": {f.id: f.as_dict() for f in report.findings},
            "reproduced": sum(1 for f in report.findings if f.verdict),
            "wall_s": dict(wall_s or {}),
        }
    )
