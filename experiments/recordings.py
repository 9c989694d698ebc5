"""Load a recording for offline tuning and identification: a trace (``.npz``) or a bus recording (``.mcap``).

What comes out is a :class:`~experiments.tuning.Recording`: row k is tick k, ``pose[k]`` the measured
pose x_k and ``applied_rad[k]`` the command applied at tick k (u_k, after the servo clamp). By the
timing convention x_k reflects the applied commands up to about u_{k-D}.

- ``.npz``: a :class:`~core.run.trace.Trace` (``softsmith experiment``, or the ``trace.npz`` of
  ``softsmith up``): ``pose`` and ``applied_rad``; ``dt_s`` from its meta, else from ``config.arm``.
- ``.mcap``: the recorder's file of ``softsmith up``. ``<robot>/tracker/pose`` of tick k gives x_k and
  ``<robot>/servos/applied`` of tick k gives u_k; ``dt_s`` comes from ``config.arm`` (the bus carries no run
  metadata). Rows run from the first tick that has both to the last one. A
  pose missing inside that range is an error (the recording lost data and the pose sequence would
  no longer be evenly sampled); an applied command missing there (a real-time tick the controller
  did not answer) holds the previous one, as the servos hold their last goal, and is logged.

The horizon (the delay the predictor being tuned compensates, and the shift the identification assumes) is
``config.predictor.horizon_ticks``: a property of what is done with the recording, not of the file.
The start command (what the predictor's command features are centred on) is the first applied
command. Every problem - missing or truncated file, missing topics, wrong shapes, NaN/Inf, too few
ticks - is a :class:`~common.errors.RecordingError` that names the file and what is wrong, so the
CLI ends with one line instead of a traceback.

:func:`trace_frame` is the other direction: a trace as a pandas table, for analysis (pandas stays off the pure
floor, so the trace itself does not offer it).
"""

from __future__ import annotations

import logging
import math
import zipfile
from collections import Counter
from pathlib import Path

import numpy as np

from common import messages as msg
from common.errors import RecordingError
from common.topics import Topics
from core.run.config import RunConfig
from core.run.trace import ARRAYS, POSE_NAMES, Trace
from experiments.tuning import Recording

log = logging.getLogger("softsmith.recordings")

SUFFIXES = (".npz", ".mcap")


def load_recording(
    path: str | Path,
    *,
    robot: str = "sim0",
    config: RunConfig,
    min_ticks: int = 0,
    allow_truncated: bool = False,
) -> Recording:
    """Read ``path`` (``.npz`` trace or ``.mcap`` bus recording) into a :class:`Recording`.

    ``robot`` picks the namespace in an MCAP file; ``config`` supplies the horizon, and dt where the file
    does not carry it; ``min_ticks`` is the least number of ticks the caller can use (at least
    4 D + 1 always, what :class:`Recording` needs); ``allow_truncated`` reads the complete chunks of an
    MCAP file the recorder never closed. Raises RecordingError (ConfigError for a bad robot name).
    """
    path = Path(path)
    if not path.exists():
        raise RecordingError(f"recording not found: {path}")
    if path.is_dir():
        raise RecordingError(f"{path} is a folder; give the trace.npz or run.mcap inside it")
    suffix = path.suffix.lower()
    if suffix == ".npz":
        pose, applied, dt_s = _from_trace(path, config)
    elif suffix == ".mcap":
        pose, applied, dt_s = _from_mcap(path, Topics(robot), config, allow_truncated)
    else:
        raise RecordingError(f"{path}: unknown recording type {suffix or '(no suffix)'!r}; expected a trace "
                             f"(.npz) or a bus recording (.mcap)")
    horizon_ticks = config.predictor.horizon_ticks
    _validate(path, pose, applied, dt_s, horizon_ticks, min_ticks)
    return Recording(pose, applied, applied[0].copy(), dt_s, horizon_ticks)


def _from_trace(path: Path, config: RunConfig) -> tuple[np.ndarray, np.ndarray, float]:
    try:
        trace = Trace.load(path)
    except RecordingError:
        raise
    except (zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError) as exc:
        # Trace.load does not translate every zip failure: a cut file is "not a zip file" to zipfile.
        raise RecordingError(f"{path}: unreadable trace - truncated, or not a softsmith .npz ({exc})") from exc
    meta = trace.meta if isinstance(trace.meta, dict) else {}
    dt_s = meta.get("dt_s", config.arm.dt_s)
    if isinstance(dt_s, bool) or not isinstance(dt_s, int | float) or not (dt_s > 0 and math.isfinite(dt_s)):
        raise RecordingError(f"{path}: meta dt_s must be a positive number, got {dt_s!r}")
    return trace.pose, trace.applied_rad, float(dt_s)


def _from_mcap(
    path: Path, topics: Topics, config: RunConfig, allow_truncated: bool
) -> tuple[np.ndarray, np.ndarray, float]:
    from services.recorder.mcap_io import read_mcap  # imported here: only MCAP files need the mcap package

    poses: dict[int, np.ndarray] = {}
    applied: dict[int, np.ndarray] = {}
    seen: Counter[str] = Counter()
    pose_codec, applied_codec = msg.DecodeCounter(), msg.DecodeCounter()
    for key, _log_time_ns, payload in read_mcap(path, allow_truncated=allow_truncated):
        seen[key] += 1
        if key == topics.pose:
            m = pose_codec.decode(payload, msg.Pose)
            if m is not None:
                poses[m.tick] = m.to_vector()
        elif key == topics.servo_applied:
            a = applied_codec.decode(payload, msg.ServoApplied)
            if a is not None:
                applied[a.tick] = np.asarray(a.goal_rad, dtype=float)
    if not poses:
        raise RecordingError(f"{path}: no poses on {topics.pose}{_why_missing(topics.pose, pose_codec, seen)}")
    if not applied:
        hint = ""
        if seen.get(topics.servo_command):
            hint = (f"; it has {seen[topics.servo_command]} servos/command messages, but the predictor's features "
                    f"and the identification need the goals the servos applied (record servos/applied)")
        raise RecordingError(f"{path}: no applied commands on {topics.servo_applied}"
                             f"{_why_missing(topics.servo_applied, applied_codec, seen)}{hint}")
    both = sorted(set(poses) & set(applied))
    if not both:
        raise RecordingError(f"{path}: no tick has both a pose and an applied command (poses at ticks "
                             f"{min(poses)}..{max(poses)}, applied at {min(applied)}..{max(applied)})")
    first, last = both[0], both[-1]
    lost = [k for k in range(first, last + 1) if k not in poses]
    if lost:
        raise RecordingError(f"{path}: the recording lost {len(lost)} poses between ticks {first} and {last} "
                             f"(first: {lost[:5]}); the pose sequence has gaps")
    n = last - first + 1
    pose = np.empty((n, 6))
    u = np.empty((n, 6))
    held = 0
    for row, k in enumerate(range(first, last + 1)):
        pose[row] = poses[k]
        if k in applied:
            u[row] = applied[k]
        else:
            u[row] = u[row - 1]  # row 0 always has one: ``first`` is in both
            held += 1
    if held:
        log.warning("%s: %d of %d ticks have no applied command; the previous goal is held", path, held, n)
    if first:
        log.info("%s: rows start at tick %d (the first with a pose and an applied command)", path, first)
    return pose, u, float(config.arm.dt_s)


def _why_missing(key: str, codec: msg.DecodeCounter, seen: Counter[str]) -> str:
    """The rest of a 'no messages on KEY' error: rejected payloads, or what the file does hold."""
    if seen.get(key):
        return f" ({seen[key]} messages, none decodes; last error: {codec.last_error})"
    if not seen:
        return " (the file holds no messages)"
    leaf = key.split("/", 2)[-1]
    other = sorted({k.split("/")[1] for k in seen if k.endswith("/" + leaf) and k.count("/") >= 2})
    robots = f"; this topic exists for robot(s) {', '.join(other)}: pass --robot" if other else ""
    listing = ", ".join(f"{k} ({c})" for k, c in seen.most_common(8))
    return f" (the file has: {listing}{' ...' if len(seen) > 8 else ''}{robots})"


def _validate(path: Path, pose: np.ndarray, applied: np.ndarray, dt_s: float, horizon_ticks: int,
              min_ticks: int) -> None:
    for name, arr in (("pose", pose), ("applied_rad", applied)):
        if arr.ndim != 2 or arr.shape[1] != 6:
            raise RecordingError(f"{path}: {name} must have shape (N, 6), got {arr.shape}")
    if pose.shape != applied.shape:
        raise RecordingError(f"{path}: pose {pose.shape} and applied_rad {applied.shape} differ in length")
    for name, arr in (("pose", pose), ("applied_rad", applied)):
        bad = np.flatnonzero(~np.isfinite(arr).all(axis=1))
        if bad.size:
            raise RecordingError(f"{path}: {name} is NaN or Inf at {bad.size} ticks (first: row {bad[0]})")
    n = pose.shape[0]
    need = max(int(min_ticks), 4 * horizon_ticks + 1)
    if n < need:
        raise RecordingError(f"{path}: recording too short: {n} ticks ({n * dt_s:.2f} s), need at least {need} "
                             f"({need * dt_s:.2f} s)")


def trace_frame(trace: Trace):
    """One row per tick, columns ``<signal>.<component>`` (``pose.x_m``, ``command_rad.servo0``), indexed by
    ``t_s``: the trace as a pandas DataFrame."""
    import pandas as pd

    cols: dict[str, np.ndarray] = {"t_s": trace.t_s}
    for name in ARRAYS[1:]:
        names = POSE_NAMES if "rad" not in name else tuple(f"servo{i}" for i in range(6))
        for i, comp in enumerate(names):
            cols[f"{name}.{comp}"] = getattr(trace, name)[:, i]
    return pd.DataFrame(cols).set_index("t_s")


__all__ = ["load_recording", "trace_frame", "SUFFIXES"]
