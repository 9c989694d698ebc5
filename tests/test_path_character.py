"""The path character (core.run.metrics.path_character) against paths whose answer is known in closed form."""

from __future__ import annotations

import math

import numpy as np

from core.run.metrics import path_character, xy_rms_mm
from core.run.trace import Trace

R = 0.05
W = 0.5


def circle_trace(pose_xy) -> Trace:
    """A 60 s trace whose reference is the centred 5 cm circle at 0.5 rad/s (no spiral) and whose pose is
    ``pose_xy(theta)`` for the reference angle theta."""
    n = 3000
    tr = Trace.allocate(n, {})
    tr.t_s[:] = np.arange(n) * 0.02
    th = W * tr.t_s
    tr.reference[:] = 0.0
    tr.reference[:, 0] = R * np.cos(th)
    tr.reference[:, 1] = R * np.sin(th)
    tr.reference[0, :2] = 0.0  # the circle's centre: where the spiral starts
    tr.pose[:] = 0.0
    tr.pose[:, :2] = np.array([pose_xy(t) for t in th])
    return tr


def test_a_round_lagging_path():
    phi = math.radians(26.0)
    tr = circle_trace(lambda th: (R * math.cos(th - phi), R * math.sin(th - phi)))
    ch = path_character(tr, 22.3)
    assert ch.roundness_cv < 1e-9 and abs(ch.lag_deg + 26.0) < 1e-6 and abs(ch.radius_mm - 50.0) < 1e-6
    stable = tr.t_s >= 22.3
    rms = xy_rms_mm((tr.pose - tr.reference)[stable])
    assert abs(rms - 2 * 50.0 * math.sin(phi / 2)) < 1e-6  # 22.5 mm, as the docstring says


def test_a_triangle_is_not_round():
    def triangle(th):  # the polar curve of an equilateral triangle's rounded corners: r ~ 1 + a cos 3 th
        rad = R * (1.0 + 0.25 * math.cos(3.0 * th))
        return rad * math.cos(th), rad * math.sin(th)

    ch = path_character(circle_trace(triangle), 22.3)
    # std of 1 + a cos(3 th) over whole turns is a / sqrt(2): 0.177 for a = 0.25
    assert abs(ch.roundness_cv - 0.25 / math.sqrt(2)) < 0.01 and abs(ch.lag_deg) < 0.5
