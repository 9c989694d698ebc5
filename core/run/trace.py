"""The trace of one closed-loop run: every per-tick signal, saved as one compressed ``.npz``.

Row k is tick k (t_k = k dt). Columns (all SI; poses are [position m (3), rotation vector rad (3)]):

- ``t_s`` (N,), ``reference`` (N, 6) r_k, ``pose`` (N, 6) measured x_k, ``true_pose`` (N, 6) noise-free,
- ``predicted_pose`` (N, 6) x_p,k = x_k + y_hat_k (= x_k for the baseline),
- ``command_rad`` (N, 6) u_k, ``applied_rad`` (N, 6) what the servo bus accepted,
- ``correction`` (N, 6) y_hat_k and ``correction_var`` (N, 6) its variance (zeros for the baseline),
- ``target`` (N, 6) x_{k+D} - x_k over the predictor's horizon D, the modelling target (NaN for the last D rows),
- ``velocity_hat`` (N, 6) the observer's velocity.

``meta`` is a JSON-able dict (method, gain, seed, trajectory, dt_s, horizon_ticks, the full config ...).
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from common.errors import RecordingError

ARRAYS = (
    "t_s",
    "reference",
    "pose",
    "true_pose",
    "predicted_pose",
    "command_rad",
    "applied_rad",
    "correction",
    "correction_var",
    "target",
    "velocity_hat",
)
POSE_NAMES = ("x_m", "y_m", "z_m", "rx_rad", "ry_rad", "rz_rad")


@dataclass
class Trace:
    t_s: np.ndarray
    reference: np.ndarray
    pose: np.ndarray
    true_pose: np.ndarray
    predicted_pose: np.ndarray
    command_rad: np.ndarray
    applied_rad: np.ndarray
    correction: np.ndarray
    correction_var: np.ndarray
    target: np.ndarray
    velocity_hat: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.t_s.shape[0])

    @classmethod
    def allocate(cls, n_ticks: int, meta: dict[str, Any] | None = None) -> Trace:
        six = lambda: np.zeros((n_ticks, 6))  # noqa: E731
        return cls(np.zeros(n_ticks), *(six() for _ in ARRAYS[1:]), meta=dict(meta or {}))

    def fill_targets(self, horizon_ticks: int) -> None:
        """target_k = x_{k+D} - x_k on the measured pose, D = ``horizon_ticks``; NaN where k + D is past the end."""
        self.target[:] = np.nan
        if len(self) > horizon_ticks:
            self.target[:-horizon_ticks] = self.pose[horizon_ticks:] - self.pose[:-horizon_ticks]

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = {name: getattr(self, name) for name in ARRAYS}
        np.savez_compressed(path, meta=np.array(json.dumps(self.meta)), **arrays)
        return path

    @classmethod
    def load(cls, path: str | Path) -> Trace:
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as data:
                missing = [n for n in (*ARRAYS, "meta") if n not in data.files]
                if missing:
                    raise RecordingError(f"{path}: not a softsmith trace, missing {', '.join(missing)}")
                arrays = {n: np.asarray(data[n], float) for n in ARRAYS}
                meta = json.loads(str(data["meta"]))
        except FileNotFoundError as exc:
            raise RecordingError(f"trace not found: {path}") from exc
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:  # a truncated or foreign file
            if isinstance(exc, RecordingError):
                raise
            raise RecordingError(f"{path}: unreadable trace ({exc})") from exc
        n = arrays["t_s"].shape[0]
        for name in ARRAYS[1:]:
            if arrays[name].shape != (n, 6):
                raise RecordingError(f"{path}: {name} has shape {arrays[name].shape}, expected ({n}, 6)")
        return cls(**arrays, meta=meta)
