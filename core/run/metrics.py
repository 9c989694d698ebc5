"""The paper's metrics (Section V): XY RMS tracking and modelling errors per phase.

- tracking error at tick k: e_k = x_k - r_k on the *measured* pose (never on x_p); XY RMS over a phase:
  sqrt(mean_k (e_x^2 + e_y^2));
- modelling error at tick k: y_hat_k - (x_{k+D} - x_k), XY RMS over the ticks of the phase whose target
  exists; No-Pred is the same with y_hat = 0, i.e. the RMS of the XY target itself;
- phases: transient = t < ``transient_end_s`` (22.3 s in the paper), stable = the rest (37.7 s).
Values are returned in millimetres, as in the paper's tables.
"""

from __future__ import annotations

import dataclasses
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


def measured_metrics(trace: Trace, transient_end_s: float, *, learned: bool, unmeasured: np.ndarray) -> RunMetrics:
    """:func:`run_metrics` over the measured ticks only: a tick where ``unmeasured`` is True (a run rebuilt
    from a recording with gaps: no pose, command or controller state there) is in neither phase's RMS - its
    error e_k, its modelling error and its No-Pred target are left out, as :func:`xy_rms_mm` leaves out a row
    that is not finite."""
    gone = np.asarray(unmeasured, bool)
    if not gone.any():
        return run_metrics(trace, transient_end_s, learned=learned)
    blank = lambda a: np.where(gone[:, None], np.nan, a)  # noqa: E731
    measured = dataclasses.replace(trace, pose=blank(trace.pose), reference=blank(trace.reference),
                                   correction=blank(trace.correction), target=blank(trace.target))
    return run_metrics(measured, transient_end_s, learned=learned)


@dataclass(frozen=True)
class PathCharacter:
    """How the tip went round the circle in the stable phase (the character of a run, beside its error).

    With c the circle's centre (the spiral starts there: ``reference[0]``), p_k the measured tip and r_k the
    reference, both relative to c in the XY plane:

    - ``roundness_cv`` = std_k |p_k| / mean_k |p_k|: 0 for a round path of any radius, ~0.17 for the rounded
      triangle a large per-cable play draws;
    - ``lag_deg`` = mean_k arg(p_k / r_k) in degrees: negative when the tip trails the reference;
    - ``radius_mm`` = mean_k |p_k|.
    A round circle of radius R lagging by phi has an XY RMS error of 2 R sin(phi / 2) (22.5 mm for R = 50 mm,
    phi = 26 deg: the paper's low gain).
    """

    roundness_cv: float
    lag_deg: float
    radius_mm: float


def _stable_circle_points(trace: Trace, transient_end_s: float) -> tuple[np.ndarray, np.ndarray]:
    """The stable phase's tip p_k and reference q_k relative to the circle's centre (the spiral starts there:
    ``reference[0]``), XY as complex numbers; rows with a non-finite value or q_k = 0 are left out."""
    centre = trace.reference[0, :2]
    stable = phase_masks(trace.t_s, transient_end_s)["stable"]
    p = trace.pose[stable, :2] - centre
    r = trace.reference[stable, :2] - centre
    ok = np.all(np.isfinite(p), axis=1) & np.all(np.isfinite(r), axis=1) & (np.hypot(r[:, 0], r[:, 1]) > 0)
    return p[ok, 0] + 1j * p[ok, 1], r[ok, 0] + 1j * r[ok, 1]


def path_character(trace: Trace, transient_end_s: float) -> PathCharacter:
    """The stable phase's :class:`PathCharacter` (a spiral-then-circle run; NaN rows are left out)."""
    p, q = _stable_circle_points(trace, transient_end_s)
    if not len(p):
        return PathCharacter(float("nan"), float("nan"), float("nan"))
    radius = np.abs(p)
    return PathCharacter(float(np.std(radius) / np.mean(radius)), float(np.degrees(np.mean(np.angle(p / q)))),
                         float(np.mean(radius) * 1e3))


@dataclass(frozen=True)
class CircleDecomposition:
    """The stable phase's XY error split into a lag (a round circle behind the reference) and an oscillation
    about that circle; see :func:`decompose_circle`. Errors in mm, ``oscillation_hz`` the dominant frequency
    of the oscillation part (NaN when there is none)."""

    total_mm: float
    lag_mm: float
    oscillation_mm: float
    lag_deg: float
    radius_ratio: float
    oscillation_hz: float


def decompose_circle(p: np.ndarray, q: np.ndarray, dt_s: float) -> CircleDecomposition:
    """Least-squares lagging circle of a circular run, with p_k, q_k (complex arrays) the tip and the reference
    relative to the circle's centre, XY as complex numbers::

        rho = sum conj(q_k) p_k / sum |q_k|^2          (|rho| the radius ratio, arg rho the lag, < 0 behind)
        lag_mm = RMS |(rho - 1) q_k|,  oscillation_mm = RMS |p_k - rho q_k|,  total_mm = RMS |p_k - q_k|

    The residual p - rho q is orthogonal to q (least squares), so total^2 = lag^2 + oscillation^2 exactly. The
    paper's account of its gains reads off these two parts: at low gain the error is lag (a round path behind
    the reference), at high gain an oscillation about the circle. Rows with a non-finite value are left out.
    ``oscillation_hz`` is the residual's spectral peak: where the oscillation part is small it is a harmonic of
    the circle's own frequency (the path's shape, e.g. 3x for a rounded triangle), not an oscillation.
    """
    ok = np.isfinite(p) & np.isfinite(q)
    p, q = p[ok], q[ok]
    nan = float("nan")
    if len(q) < 2 or not np.any(q != 0):
        return CircleDecomposition(nan, nan, nan, nan, nan, nan)
    rho = complex(np.vdot(q, p) / np.vdot(q, q).real)
    residual = p - rho * q
    lag_mm = float(np.sqrt(np.mean(np.abs((rho - 1.0) * q) ** 2)) * 1e3)
    oscillation_mm = float(np.sqrt(np.mean(np.abs(residual) ** 2)) * 1e3)
    total_mm = float(np.sqrt(np.mean(np.abs(p - q) ** 2)) * 1e3)
    spectrum = np.abs(np.fft.fft(residual - residual.mean()))
    freqs = np.abs(np.fft.fftfreq(len(residual), dt_s))
    hz = float(freqs[int(np.argmax(spectrum))]) if spectrum.max() > 0 else nan
    return CircleDecomposition(total_mm, lag_mm, oscillation_mm, float(np.degrees(np.angle(rho))), abs(rho), hz)


def circle_decomposition(trace: Trace, transient_end_s: float) -> CircleDecomposition:
    """:func:`decompose_circle` of a spiral-then-circle run's stable phase (the points of :func:`path_character`)."""
    dt_s = float(np.median(np.diff(trace.t_s))) if len(trace.t_s) > 1 else 1.0
    return decompose_circle(*_stable_circle_points(trace, transient_end_s), dt_s)
