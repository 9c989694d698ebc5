"""The paper's metrics (Section V): XY RMS tracking and modelling errors per phase.

- tracking error at tick k: e_k = x_k - r_k on the *measured* pose (never on x_p); XY RMS over a phase:
  sqrt(mean_k (e_x^2 + e_y^2));
- modelling error at tick k: y_hat_k - (x_{k+D} - x_k), XY RMS over the ticks of the phase whose target
  exists; No-Pred is the same with y_hat = 0, i.e. the RMS of the XY target itself;
- phases: transient = t < ``transient_end_s`` (22.3 s in the paper), stable = the rest (37.7 s).
Values are returned in millimetres, as in the paper's tables.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.run.trace import Trace

PHASES = ("transient", "stable")


def phase_masks(t_s: np.ndarray, transient_end_s: float) -> dict[str, np.ndarray]:
    return {"transient": t_s < transient_end_s - 1e-9, "stable": t_s >= transient_end_s - 1e-9}


def xy_rms_mm(error: np.ndarray) -> float | None:
    """sqrt(mean(e_x^2 + e_y^2)) in mm over the finite rows; None when there is no row."""
    e = error[:, :2]
    ok = np.all(np.isfinite(e), axis=1)
    if not ok.any():
        return None
    return float(np.sqrt(np.mean(np.sum(e[ok] ** 2, axis=1))) * 1e3)


@dataclass(frozen=True)
class RunMetrics:
    tracking_rms_mm: dict[str, float | None]
    modelling_rms_mm: dict[str, float | None] | None
    no_pred_rms_mm: dict[str, float | None]

    def as_dict(self) -> dict:
        return {
            "tracking_rms_mm": self.tracking_rms_mm,
            "modelling_rms_mm": self.modelling_rms_mm,
            "no_pred_rms_mm": self.no_pred_rms_mm,
        }


def run_metrics(trace: Trace, transient_end_s: float, *, learned: bool) -> RunMetrics:
    """Tracking, modelling (None for the baseline) and No-Pred XY RMS errors per phase, in mm."""
    masks = phase_masks(trace.t_s, transient_end_s)
    tracking = {p: xy_rms_mm((trace.pose - trace.reference)[m]) for p, m in masks.items()}
    no_pred = {p: xy_rms_mm(trace.target[m]) for p, m in masks.items()}
    modelling = None
    if learned:
        modelling = {p: xy_rms_mm((trace.correction - trace.target)[m]) for p, m in masks.items()}
    return RunMetrics(tracking, modelling, no_pred)
