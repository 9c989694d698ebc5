"""Snapshots of the learned Smith predictor: its whole learned state in one file, written atomically.

A snapshot holds :meth:`LearnedSmithPredictor.state_dict` - the KRLST state (dictionary, Q, Sigma, mu,
signal power, counters), the feature state and its centre, the pose reference of the normalisation, the
buffered inputs of the last D + 1 ticks, the counters - plus the predictor's parameters and a format
version. A predictor restarted with it resumes with the model it had learned instead of starting from
an empty dictionary; the parameters must match (a model learned under other scales or features means
something else), which :func:`restore` checks.

File format: a NumPy ``.npz`` (no pickles): every array under its dotted name (``krlst.Q``,
``features``, ...) and one ``meta`` entry, a JSON text with the version, the parameters and the scalars.
:func:`save_snapshot` writes a temporary file in the target's folder, flushes and fsyncs it, then renames
it over the target (``os.replace``, atomic on POSIX), so a reader - or a predictor killed mid-write -
only ever sees the previous complete snapshot or the new complete one.
"""

from __future__ import annotations

import json
import os
import tempfile
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from common.errors import ConfigError, InputError, RecordingError
from core.predict.smith import LearnedSmithPredictor

SNAPSHOT_FORMAT = "softsmith-predictor-snapshot"
SNAPSHOT_VERSION = 1

# state_dict entries that are arrays (the rest are JSON scalars/None), and the KRLST ones
_ARRAYS = ("feature_center_rad", "features", "x_ref", "buffer_ticks", "buffer_z", "buffer_x")
_KRLST_ARRAYS = ("dictionary", "kernel_matrix", "Q", "Sigma", "mu", "num", "s02")


def capture(predictor: LearnedSmithPredictor) -> dict[str, Any]:
    """The predictor's state (copies), ready for :func:`save_snapshot`; take it under the lock that
    serialises inference and training, then write it outside."""
    return predictor.state_dict()


def restore(predictor: LearnedSmithPredictor, state: dict[str, Any]) -> None:
    """Load ``state`` (from :func:`load_snapshot`) into ``predictor``: ConfigError if it was made by a
    differently configured predictor, InputError if inconsistent; the predictor is unchanged on error."""
    predictor.load_state_dict(state)


def save_snapshot(path: str | Path, state: dict[str, Any]) -> Path:
    """Write ``state`` to ``path`` atomically (temp file + fsync + rename); returns the path.

    OSError (disk full, no permission) propagates after the temporary file is removed.
    """
    path = Path(path)
    arrays: dict[str, np.ndarray] = {}
    meta: dict[str, Any] = {"format": SNAPSHOT_FORMAT, "version": SNAPSHOT_VERSION}
    for key, value in state.items():
        if key == "krlst":
            continue
        if key in _ARRAYS:
            if value is not None:
                arrays[key] = np.asarray(value)
            else:
                meta[key] = None
        else:
            meta[key] = value
    krlst = state["krlst"]
    meta["krlst"] = {k: v for k, v in krlst.items() if k not in _KRLST_ARRAYS}
    for key in _KRLST_ARRAYS:
        arrays[f"krlst.{key}"] = np.asarray(krlst[key])
    text = json.dumps(meta, allow_nan=False)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    renamed = False
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, meta=np.array(text), **arrays)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
        renamed = True
    finally:
        if not renamed and os.path.exists(tmp):
            os.unlink(tmp)  # a failed write leaves the previous snapshot and no litter
    try:  # make the rename itself durable
        dir_fd = os.open(path.parent, os.O_RDONLY)
    except OSError:
        return path
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
    return path


def load_snapshot(path: str | Path) -> dict[str, Any]:
    """Read a snapshot back into a ``state_dict``; RecordingError if the file is missing, not a snapshot,
    truncated, or of another format version."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            entries = {name: data[name] for name in data.files}
    except FileNotFoundError as exc:
        raise RecordingError(f"snapshot not found: {path}") from exc
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise RecordingError(f"snapshot {path} is unreadable: {exc}") from exc
    try:
        meta = json.loads(str(entries.pop("meta")))
    except (KeyError, ValueError) as exc:
        raise RecordingError(f"snapshot {path} has no readable meta entry: {exc}") from exc
    if not isinstance(meta, dict) or meta.get("format") != SNAPSHOT_FORMAT:
        raise RecordingError(f"{path} is not a {SNAPSHOT_FORMAT} file")
    if meta.get("version") != SNAPSHOT_VERSION:
        raise RecordingError(f"snapshot {path} has version {meta.get('version')!r}, this build reads "
                             f"{SNAPSHOT_VERSION}")
    state = {k: v for k, v in meta.items() if k not in ("format", "version", "krlst")}
    for key in _ARRAYS:
        if key in entries:
            state[key] = entries[key]
    try:
        krlst = dict(meta["krlst"])
        for key in _KRLST_ARRAYS:
            krlst[key] = entries[f"krlst.{key}"]
    except (KeyError, TypeError, ValueError) as exc:
        raise RecordingError(f"snapshot {path} lacks the model: {exc}") from exc
    state["krlst"] = krlst
    return state


def resume_from(path: str | Path, predictor: LearnedSmithPredictor) -> dict[str, Any]:
    """Load the snapshot at ``path`` into ``predictor`` and forget its tick bookkeeping
    (:meth:`~LearnedSmithPredictor.restart_timeline`), so it serves the ticks of the run it joins.

    Returns a short summary (dictionary size, updates) for the log. RecordingError for a missing or
    unreadable file, ConfigError for a snapshot of a differently configured predictor, InputError for
    an inconsistent one (wrapped as RecordingError: the file is bad); the predictor is unchanged then.
    """
    state = load_snapshot(path)
    try:
        restore(predictor, state)
    except ConfigError:
        raise
    except InputError as exc:
        raise RecordingError(f"snapshot {path} is inconsistent: {exc}") from exc
    predictor.restart_timeline()
    return {"path": str(path), "dictionary_size": predictor.model.dictionary_size,
            "updates": predictor.updates}


__all__ = ["SNAPSHOT_VERSION", "capture", "restore", "save_snapshot", "load_snapshot", "resume_from"]
