"""Optuna runs the searches of ``softsmith calibrate`` and ``softsmith tune``; their trials run on the engine.

A search is an Optuna study kept in an RDB storage: by default a SQLite file in the command's output
folder (:func:`default_storage_url`), or ``--storage URL`` for any SQLAlchemy database a lab shares
(``postgresql://user@host/db``, ``mysql+pymysql://...``). So a search resumes after an interrupt (Ctrl-C
marks the running trials failed; a killed driver's trials are failed by the heartbeat after
:data:`GRACE_S`), and several drivers, on one machine or several, can work on one study: each asks the
storage for its next trial. The study keeps the search's settings (what the objective means: space, seeds,
objective, config); a driver with other settings is refused.

``--trials N`` is the study's goal, not a count per invocation: :func:`run_trials` runs trials until the
study holds N finished ones (an interrupted run counts none twice, and resuming runs only what is missing;
several drivers together may overshoot by the trials they had in flight). The sampler is a choice
(:data:`SAMPLERS`: TPE by default, CMA-ES for a continuous box, random); it is seeded with ``--seed`` plus
the number of trials the study already holds, so a resumed search does not repeat its first draws.

The objective (what a trial is worth) is the command's; a failed trial's runs score ``inf``, and the trial
still counts (a bad region is information). Every search writes ``search.png``: the objective over trials
with the best so far, and Optuna's parameter importances. The study can also be browsed with
optuna-dashboard (``pip install 'softsmith[dashboard]'``, then ``optuna-dashboard sqlite:///runs/calibrate/
optuna.db --host 127.0.0.1``).
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import sys
import threading
import time
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.errors import ConfigError

log = logging.getLogger(__name__)

SAMPLERS = ("tpe", "cmaes", "random")
#: a running trial writes a heartbeat this often (s); one without for GRACE_S is failed by the next driver
HEARTBEAT_S = 30
GRACE_S = 120
STORAGE_FILE = "optuna.db"
_RETRY_S = 0.2


def default_storage_url(folder: str | Path) -> str:
    """The SQLite file of a search in its output folder."""
    return f"sqlite:///{(Path(folder) / STORAGE_FILE).resolve()}"


def describe_url(url: str) -> str:
    """The URL as it may be printed: a password hidden."""
    try:
        from sqlalchemy.engine import make_url

        return make_url(url).render_as_string(hide_password=True)
    except Exception:  # not even a URL: show what was given
        return url


def open_storage(url: str) -> Any:
    """An Optuna RDB storage at ``url`` (tables made if new); a URL that cannot be opened is a ConfigError
    that names it (password hidden) and says why."""
    import optuna

    engine_kwargs: dict[str, Any] = {"connect_args": {"timeout": 30}} if url.startswith("sqlite") else {
        "pool_pre_ping": True}
    for attempt in range(3):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)  # the heartbeat's
                return optuna.storages.RDBStorage(url, engine_kwargs=engine_kwargs, heartbeat_interval=HEARTBEAT_S,
                                                  grace_period=GRACE_S)
        except Exception as exc:  # sqlalchemy's and the drivers' errors: one message that names the URL
            if "already exists" in str(exc) and attempt < 2:  # another driver made the tables just now
                time.sleep(0.5)
                continue
            raise ConfigError(f"cannot open the optuna storage {describe_url(url)}: {type(exc).__name__}: "
                              f"{str(exc).splitlines()[0] if str(exc) else exc!r}") from exc
    raise AssertionError("unreachable")


def make_sampler(name: str, seed: int, *, x0: dict[str, Any] | None = None) -> Any:
    """``tpe`` (multivariate TPE, constant liar for parallel trials), ``cmaes`` (CMA-ES from ``x0``; a
    categorical parameter is sampled independently) or ``random``."""
    import optuna

    if name not in SAMPLERS:
        raise ConfigError(f"unknown sampler {name!r}; valid: {', '.join(SAMPLERS)}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        if name == "tpe":
            return optuna.samplers.TPESampler(seed=seed, multivariate=True, constant_liar=True)
        if name == "cmaes":
            return optuna.samplers.CmaEsSampler(x0=x0, seed=seed, warn_independent_sampling=False)
        return optuna.samplers.RandomSampler(seed=seed)


def check_settings(storage: Any, name: str, settings: dict[str, Any]) -> bool:
    """Refuse a study ``name`` in ``storage`` that holds a search of other settings (reads only); True if
    the study exists."""
    try:
        study_id = storage.get_study_id_from_name(name)
    except KeyError:
        return False
    old = storage.get_study_user_attrs(study_id).get("settings")
    settings = json.loads(json.dumps(settings))  # what the storage gives back: lists, not tuples
    if old is not None and old != settings:
        changed = sorted(k for k in set(old) | set(settings) if old.get(k) != settings.get(k))
        raise ConfigError(f"the study {name!r} in {describe_url(storage.url)} holds a search with other settings "
                          f"({', '.join(changed)} differ): use another --out, --storage or --study-name")
    return True


def open_study(storage: Any, name: str, settings: dict[str, Any], *, sampler: str, seed: int,
               x0: dict[str, Any] | None = None) -> tuple[Any, bool]:
    """(the study ``name`` in ``storage``, created now?); refuses one that holds a search of other settings.

    The sampler is seeded with ``seed`` + the number of trials the study holds (see the module doc)."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)  # the commands show progress bars instead
    existed = check_settings(storage, name, settings)
    study = optuna.create_study(storage=storage, study_name=name, direction="minimize", load_if_exists=True,
                                sampler=optuna.samplers.RandomSampler(seed=seed))
    if "settings" not in study.user_attrs:
        study.set_user_attr("settings", json.loads(json.dumps(settings)))
    study.sampler = make_sampler(sampler, seed + len(study.trials), x0=x0)
    return study, not existed


@dataclass
class Search:
    """An open search: the engine its trials run on, the Optuna study, where it is kept, whether it is new."""

    engine: Any
    study: Any
    url: str
    new: bool


@contextlib.contextmanager
def open_search(*, storage: str | None, default_db: Path, study_name: str, settings: dict[str, Any], sampler: str,
                seed: int, x0: dict[str, Any] | None = None, cluster: str | None = None, workers: int | None = None
                ) -> Iterator[Search]:
    """The storage (``storage``, else the SQLite file ``default_db``) and the engine of a search, reached
    before anything is written: a storage that cannot be opened, a study of other settings or an unreachable
    cluster leave no file behind (a folder made here for ``default_db`` is removed again)."""
    from experiments.engine import open_engine

    url = storage or f"sqlite:///{Path(default_db).resolve()}"
    opened = open_storage(url) if storage or Path(default_db).exists() else None
    if opened is not None:
        check_settings(opened, study_name, settings)
    with open_engine(cluster, workers) as engine:
        folder = Path(default_db).parent
        made = not folder.exists()
        folder.mkdir(parents=True, exist_ok=True)
        try:
            opened = opened or open_storage(url)
            study, new = open_study(opened, study_name, settings, sampler=sampler, seed=seed, x0=x0)
        except ConfigError:
            if made and not any(folder.iterdir()):
                folder.rmdir()
            raise
        done = len(finished(study))
        print(f"study {study_name!r} in {describe_url(url)}: " + (
            "new" if new else f"resumed, {done} finished trial{'s' if done != 1 else ''} of {len(study.trials)}"),
            file=sys.stderr, flush=True)
        yield Search(engine, study, url, new)


def add_search_arguments(parser: Any, *, default_study: str, storage_default: str) -> None:
    """``--sampler``, ``--storage``, ``--study-name`` and ``--parallel-trials`` (a command adds ``--trials``)."""
    parser.add_argument("--sampler", default="tpe", choices=SAMPLERS,
                        help="Optuna's sampler: tpe (default), cmaes (CMA-ES from the start; for a continuous box) "
                        "or random")
    parser.add_argument("--storage", default=None, metavar="URL",
                        help=f"the Optuna study's database, any SQLAlchemy URL (default: {storage_default})")
    parser.add_argument("--study-name", default=default_study, metavar="NAME",
                        help=f"the study in the storage (default {default_study}); drivers with one name share "
                        "a search")
    parser.add_argument("--parallel-trials", type=int, default=None, metavar="P",
                        help="trials evaluated at once (default: enough to keep the workers busy)")


def parallel_trials(requested: int | None, engine: Any, tasks_per_trial: int) -> int:
    """``--parallel-trials``, or as many trials as the cluster's threads can run at once (at least 1)."""
    if requested is not None:
        if requested < 1:
            raise ConfigError(f"--parallel-trials must be >= 1, got {requested}")
        return requested
    return max(1, engine.n_threads() // max(1, tasks_per_trial))


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """SIGTERM ends a search like Ctrl-C (the trials in flight marked failed, the engine closed); restored after."""
    import signal

    def interrupt(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def finished(study: Any) -> list[Any]:
    """The study's finished trials, in order (failed runs score inf: finished too; interrupted ones are not)."""
    from optuna.trial import TrialState

    return study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))


def run_trials(study: Any, objective: Callable[[Any], float], *, total: int, parallel: int = 1,
               on_trial: Callable[[Any], None] = lambda t: None, stop: threading.Event | None = None) -> None:
    """Run ``objective`` trials on ``parallel`` threads until ``study`` holds ``total`` finished ones.

    ``on_trial(frozen_trial)`` runs after each (serialised). Ctrl-C sets ``stop``: the objectives must
    watch it (``Engine.wait(stop=...)``) and raise; their trials are marked failed, and it is re-raised
    here once every thread has ended. Another exception of an objective stops the search and is raised."""
    stop = stop or threading.Event()
    lock = threading.Lock()
    asking = threading.Lock()
    in_flight = [0]
    errors: list[BaseException] = []

    def claim() -> bool | None:  # True: run one; None: wait (trials in flight may reach the goal); False: done
        with lock:
            if stop.is_set():
                return False
            done = len(finished(study))
            if done >= total:
                return False
            if done + in_flight[0] >= total:
                return None
            in_flight[0] += 1
            return True

    def callback(_study: Any, trial: Any) -> None:
        with lock:
            on_trial(trial)

    def work() -> None:
        while (go := claim()) is not False:
            if go is None:
                stop.wait(_RETRY_S)
                continue
            try:
                one_trial()
            except BaseException as exc:  # the objective's (Interrupted included): end every thread
                with lock:
                    errors.append(exc)
                stop.set()
            finally:
                with lock:
                    in_flight[0] -= 1

    def one_trial() -> None:
        # one ask at a time in this process: SQLite has no row locks, and two threads popping the same
        # enqueued trial would both run it (the second tell then fails)
        asking.acquire()
        held = [True]

        def release() -> None:
            if held[0]:
                held[0] = False
                asking.release()

        def run(trial: Any) -> float:
            release()
            return objective(trial)

        try:
            study.optimize(run, n_trials=1, callbacks=[callback])
        finally:
            release()

    threads = [threading.Thread(target=work, name=f"trial-{i}", daemon=True) for i in range(max(1, parallel))]
    for t in threads:
        t.start()
    try:
        for t in threads:
            while t.is_alive():
                t.join(0.2)
    except KeyboardInterrupt:
        stop.set()
        for t in threads:
            t.join()
        raise
    from experiments.engine import Interrupted

    real = [e for e in errors if not isinstance(e, Interrupted)]
    if real:
        raise real[0]
    if errors:
        raise KeyboardInterrupt


def plot_search(study: Any, path: Path, *, title: str, value_label: str) -> Path:
    """``search.png``: the objective of every finished trial (failed ones marked at the top) with the best so
    far, and Optuna's parameter importances (when there are enough finished trials to compute them)."""
    import matplotlib.pyplot as plt
    import numpy as np
    import optuna

    from experiments.plots import save_figure

    trials = finished(study)
    numbers = np.array([t.number for t in trials], dtype=float)
    values = np.array([t.value for t in trials], dtype=float)
    ok = np.isfinite(values)
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4), gridspec_kw={"width_ratios": [3, 2]})
    if ok.any():
        ax.scatter(numbers[ok], values[ok], s=14, color="tab:blue", alpha=0.7, label="trial")
        best = np.minimum.accumulate(np.where(ok, values, np.inf))
        shown = np.isfinite(best)
        ax.step(numbers[shown], best[shown], where="post", color="tab:red", label="best so far")
        first = [i for i, t in enumerate(trials) if t.user_attrs.get("stage") in ("base", "start") and ok[i]]
        if first:  # the starting config (trial 0 of a calibration or a tuning)
            ax.scatter(numbers[first], values[first], s=80, marker="*", color="black", zorder=3,
                       label=trials[first[0]].user_attrs["stage"])
        top = float(values[ok].max())
        if (~ok).any():
            ax.scatter(numbers[~ok], np.full((~ok).sum(), top), marker="x", color="black", label="failed runs (inf)")
    ax.set_xlabel("trial")
    ax.set_ylabel(value_label)
    ax.grid(True, alpha=0.3)
    if len(trials):
        ax.legend(fontsize=8)
    importances: dict[str, float] = {}
    if ok.sum() >= 3:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                finite = float(values[ok].max())
                importances = optuna.importance.get_param_importances(
                    study, target=lambda t: t.value if math.isfinite(t.value) else finite)
        except (ValueError, RuntimeError, ZeroDivisionError) as exc:  # too few or identical trials
            log.info("no parameter importances: %s", exc)
    if importances:
        names = list(importances)[::-1]
        bx.barh(names, [importances[n] for n in names], color="tab:green")
        bx.set_xlabel("importance (Optuna, PED-ANOVA)")
        bx.tick_params(axis="y", labelsize=7)
    else:
        bx.text(0.5, 0.5, "too few finished trials\nfor importances", ha="center", va="center")
        bx.set_axis_off()
    return save_figure(fig, path, title=title)


__all__ = ["SAMPLERS", "default_storage_url", "describe_url", "open_storage", "make_sampler", "check_settings",
           "open_study", "Search", "open_search", "sigterm_as_interrupt", "add_search_arguments", "parallel_trials",
           "finished", "run_trials", "plot_search"]
