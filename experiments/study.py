"""The study (paper, Section V): the grid methods x gains x seeds of closed-loop runs, parallel and resumable.

Every run is independent and goes to the engine (:mod:`experiments.engine`: a local Dask cluster of worker
processes by default, ``--cluster tcp://HOST:8786`` for a lab's scheduler). The driver builds the run
context once - the config (defaults <- files <- overrides <- the flags ``--duration`` / ``--quick``) and the
SINDYc model - and each task
carries it with its method, gain and seed (a few tens of kB); the worker runs the closed loop and sends the
trace and metrics back, and the driver writes the run's files. Nothing on a worker reads the driver's files,
so a run gives the same numbers on any cluster, and a worker that dies mid-run leaves nothing behind: Dask
runs its tasks elsewhere, and each run is written and counted once, when its future resolves.

The run length is the config's ``protocol.duration_s`` like any other key (its default, the paper's 60 s, is
:class:`core.run.config.ProtocolParams`'); ``--duration`` and ``--quick`` are its aliases. The grid sets each
run's method and gain keys itself (``predictor.enabled``, ``predictor.features.method``,
``controller.gain_factor_k1``), so a config file or ``--set`` that gives one of them another value is refused
before anything runs, naming both (:func:`check_grid`).

A study folder::

    study.json                      the settings; a rerun into the same folder must use the same ones
    runs/<method>-<gain>-seed<N>.npz   the run's trace (``core.run.trace.Trace``)
    runs/<method>-<gain>-seed<N>.json  its metrics, written last: its presence means the run is done
    failed.json                     run name -> error text for runs that raised (retried by a rerun)
    results.csv                     one row per run x phase (the tidy table)
    REPORT.md  tables.json  cells.csv  figure3.png  figure4.png   (``softsmith study``)

Both per-run files are written to a temporary name and renamed, so a killed study never leaves a half
file under a final name, and a rerun skips exactly the runs whose json exists. The engine is reached
before anything is written: an unreachable ``--cluster`` leaves no folder behind.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import logging
import os
import sys
import time
import traceback
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.config import add_config_arguments
from common.errors import ConfigError, RecordingError
from core.run.flags import add_run_flags
from experiments.engine import Engine, TaskLost, add_engine_arguments, open_engine, warm_closed_loop

log = logging.getLogger(__name__)

METHODS = ("baseline", "ldn3", "hist3", "hist7")
GAINS = ("low", "medium", "high")
PHASES = ("transient", "stable")
METRIC_COLUMNS = ("tracking_rms_mm", "modelling_rms_mm", "no_pred_rms_mm")
TABLE_COLUMNS = ("method", "gain", "seed", "phase", *METRIC_COLUMNS, "wall_s")
# --quick: 24 s runs with the protocol shortened in proportion (8 s spiral, transient phase to 9 s)
QUICK_SEEDS = 2
QUICK_SETTINGS = {"protocol.duration_s": 24.0, "trajectory.spiral_s": 8.0, "protocol.transient_end_s": 9.0}


@dataclass(frozen=True)
class StudySpec:
    """The grid: ``methods`` x ``gains`` x ``seeds`` runs.

    ``seeds`` is a count N (seeds 0 .. N-1) or an explicit tuple. ``config_paths`` (TOML files) and
    ``overrides`` (``section.key=value``) are applied over the dataclass defaults for every run;
    ``duration_s``, when given, is the alias of ``protocol.duration_s`` (after the overrides, which must not
    say otherwise); None leaves the run length to the config. The same seed is used for every method and
    gain, so the cells are paired by noise realisation.
    """

    methods: tuple[str, ...] = METHODS
    gains: tuple[str, ...] = GAINS
    seeds: int | tuple[int, ...] = 20
    duration_s: float | None = None
    overrides: tuple[str, ...] = ()
    config_paths: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        for kind, values, choices in (("method", self.methods, METHODS), ("gain", self.gains, GAINS)):
            if not values:
                raise ConfigError(f"the study needs at least one {kind}")
            bad = [v for v in values if v not in choices]
            if bad:
                raise ConfigError(f"unknown {kind} {', '.join(map(repr, bad))}; valid: {', '.join(choices)}")
            if len(set(values)) != len(values):
                raise ConfigError(f"repeated {kind} in {values}")
        if isinstance(self.seeds, bool) or not isinstance(self.seeds, int | tuple):
            raise ConfigError(f"seeds must be a count or a tuple of ints, got {self.seeds!r}")
        if isinstance(self.seeds, int):
            if not self.seeds >= 1:
                raise ConfigError(f"seeds (a count) must be >= 1, got {self.seeds}")
        else:
            if not self.seeds or any(
                isinstance(s, bool) or not isinstance(s, int) or s < 0 for s in self.seeds
            ):
                raise ConfigError(f"seeds must be a non-empty tuple of ints >= 0, got {self.seeds!r}")
            if len(set(self.seeds)) != len(self.seeds):
                raise ConfigError(f"repeated seed in {self.seeds}")
        if self.duration_s is not None and not self.duration_s > 0:
            raise ConfigError(f"duration_s must be > 0, got {self.duration_s}")

    @property
    def seed_list(self) -> tuple[int, ...]:
        return tuple(range(self.seeds)) if isinstance(self.seeds, int) else tuple(self.seeds)

    def all_overrides(self) -> tuple[str, ...]:
        """The ``--set`` list every run uses: the overrides, then the duration's alias when given."""
        from common.config import alias_overrides

        flags = {} if self.duration_s is None else {
            f"duration_s {self.duration_s:g}": {"protocol.duration_s": float(self.duration_s)}}
        return tuple(alias_overrides(flags, self.overrides))

    def grid(self) -> Iterator[tuple[str, str, int]]:
        """(method, gain, seed) in table order: method, then gain, then seed."""
        for method in self.methods:
            for gain in self.gains:
                for seed in self.seed_list:
                    yield method, gain, seed

    def n_runs(self) -> int:
        return len(self.methods) * len(self.gains) * len(self.seed_list)

    def settings(self) -> dict[str, Any]:
        """What a rerun into the same folder must match (the grid itself may grow or shrink)."""
        return {
            "duration_s": None if self.duration_s is None else float(self.duration_s),
            "overrides": list(self.overrides),
            "config_paths": [str(p) for p in self.config_paths],
            "config_sha256": [_sha256(p) for p in self.config_paths],
        }


def run_name(method: str, gain: str, seed: int) -> str:
    return f"{method}-{gain}-seed{seed}"


def _sha256(path: str | Path) -> str:
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except FileNotFoundError as exc:
        raise ConfigError(f"config file not found: {path}") from exc


# ---------------------------------------------------------------------------------------------------------
# the default run: the in-process closed loop


@dataclass(frozen=True)
class RunContext:
    """What every run of a study shares: the experiment config and the SINDYc model the controller uses."""

    config: Any
    model: Any


def check_grid(spec: StudySpec) -> None:
    """Refuse a config that gives a key the grid sets itself - a run's method or gain - another value than a run
    of the grid would: the study would replace it (ConfigError naming the key, the file or ``--set``, both
    values)."""
    from core.run.config import refuse_replaced

    refuse_replaced("softsmith study's grid", [(m, g) for m in spec.methods for g in spec.gains], spec.config_paths,
                    spec.all_overrides())


def load_context(spec: StudySpec) -> RunContext:
    """The default ``setup_fn``: the config (defaults <- files <- overrides <- duration) and the model."""
    from core.control.sindy import SindyModel
    from core.run.config import load_run_config

    config = load_run_config(spec.config_paths, spec.all_overrides())
    return RunContext(config, SindyModel.load(config.model.resolved()))


def run_closed_loop(context: RunContext, *, method: str, gain: str, seed: int):
    """The default ``run_fn``: ``core.run.closed_loop.run_experiment`` with the context's model."""
    from core.run.closed_loop import run_experiment

    return run_experiment(context.config, method=method, gain=gain, seed=seed, model=context.model)


# ---------------------------------------------------------------------------------------------------------
# the worker side


def run_task(run_fn: Callable[..., Any], context: Any, method: str, gain: str, seed: int) -> dict[str, Any]:
    """One grid point on a worker: its record and trace, or a failure record (any exception of the run)."""
    name = run_name(method, gain, seed)
    try:
        result = run_fn(context, method=method, gain=gain, seed=seed)
        record = {
            "name": name,
            "method": method,
            "gain": gain,
            "seed": seed,
            **result.metrics.as_dict(),
            "wall_s": float(result.wall_s),
            "meta": result.trace.meta,
        }
        return {"name": name, "ok": True, "record": record, "trace": result.trace}
    except Exception as exc:  # the study records the run as failed and goes on (the report counts them)
        return {"name": name, "ok": False, "error": f"{type(exc).__name__}: {exc}", "traceback": traceback.format_exc()}


def _atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_run(runs_dir: Path, name: str, trace, record: dict[str, Any]) -> None:
    """Trace first, metrics json last, each via a temporary name + rename (the json marks completion)."""
    runs_dir.mkdir(parents=True, exist_ok=True)
    tmp_npz = runs_dir / f".{name}.{os.getpid()}.tmp.npz"  # np.savez appends .npz to other names
    trace.save(tmp_npz)
    os.replace(tmp_npz, runs_dir / f"{name}.npz")
    _atomic_write_text(runs_dir / f"{name}.json", json.dumps(record, indent=1, allow_nan=True))


# ---------------------------------------------------------------------------------------------------------
# the parent side


def _check_settings(out_dir: Path, spec: StudySpec) -> None:
    """Refuse a folder that holds a study of other settings (before anything is written)."""
    path = out_dir / "study.json"
    settings = spec.settings()
    if path.exists():
        try:
            old = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise RecordingError(f"{path}: unreadable ({exc})") from exc
        if old.get("settings") != settings:
            raise ConfigError(
                f"{out_dir} holds a study run with other settings ({old.get('settings')}), "
                f"this one has {settings}: use another --out, or delete the folder"
            )


def _write_settings(out_dir: Path, spec: StudySpec) -> None:
    _atomic_write_text(
        out_dir / "study.json", json.dumps({"settings": spec.settings(), "spec_last_run": _spec_dict(spec)}, indent=1)
    )


def _spec_dict(spec: StudySpec) -> dict[str, Any]:
    return {
        "methods": list(spec.methods),
        "gains": list(spec.gains),
        "seeds": list(spec.seed_list),
        "duration_s": spec.duration_s,
        "overrides": list(spec.overrides),
        "config_paths": list(spec.config_paths),
    }


def read_failed(out_dir: str | Path) -> dict[str, dict[str, Any]]:
    """``failed.json`` of a study folder (run name -> {method, gain, seed, error, traceback}); {} if none."""
    path = Path(out_dir) / "failed.json"
    if not path.exists():
        return {}
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise RecordingError(f"{path}: unreadable ({exc})") from exc


def _keep_result(out_dir: Path, failed: dict[str, Any], job: tuple[str, str, int], out: Any) -> bool:
    """Write a finished run's files, or record its failure in ``failed`` (and failed.json); True if it ran."""
    method, gain, seed = job
    name = run_name(method, gain, seed)
    if isinstance(out, TaskLost):  # its workers died (allowed-failures times), or it was cancelled
        out = {"name": name, "ok": False, "error": f"worker lost: {out.error}", "traceback": ""}
    if out["ok"]:
        write_run(out_dir / "runs", name, out["trace"], out["record"])
        failed.pop(name, None)
        return True
    failed[name] = {"method": method, "gain": gain, "seed": seed, "error": out["error"], "traceback": out["traceback"]}
    _atomic_write_text(out_dir / "failed.json", json.dumps(failed, indent=1))
    log.warning("run %s failed: %s", name, out["error"].splitlines()[0])
    return False


def run_study(
    spec: StudySpec,
    out_dir: str | Path,
    *,
    workers: int | None = None,
    progress: bool = True,
    run_fn: Callable[..., Any] | None = None,
    setup_fn: Callable[[StudySpec], Any] | None = None,
    cluster: str | None = None,
    engine: Engine | None = None,
):
    """Run (or resume) the grid into ``out_dir`` and return the tidy table (also written as results.csv).

    ``run_fn(context, *, method, gain, seed)`` returns an object with ``.trace`` (a Trace), ``.metrics``
    (``.as_dict()`` -> tracking/modelling/no_pred per phase) and ``.wall_s``; ``context`` is what
    ``setup_fn(spec)`` built once, here, before any run. Defaults: the in-process closed loop and
    :func:`load_context`. Both must be importable module-level functions (pickled by name for the workers).
    The runs go to ``engine`` if given, else to one opened here (:func:`experiments.engine.open_engine` with
    ``cluster`` and ``workers``: by default a local cluster of a process per core).
    """
    import tqdm

    real_loop = run_fn is None
    run_fn = run_fn or run_closed_loop
    setup_fn = setup_fn or load_context
    out_dir = Path(out_dir)
    runs_dir = out_dir / "runs"
    check_grid(spec)  # a config the grid would override fails here, before anything runs
    context = setup_fn(spec)  # a broken setup (config, model file) fails here, before the folder is touched
    _check_settings(out_dir, spec)
    with contextlib.ExitStack() as stack:
        todo_names = [run_name(*g) for g in spec.grid() if not (runs_dir / f"{run_name(*g)}.json").exists()]
        if todo_names and engine is None:  # reached (or refused) before anything is written
            engine = stack.enter_context(open_engine(cluster, workers))
        runs_dir.mkdir(parents=True, exist_ok=True)
        _write_settings(out_dir, spec)
        for stale in runs_dir.glob(".*.tmp*"):  # left by a killed study; never a final name
            stale.unlink()
        failed = read_failed(out_dir)
        todo = []
        for method, gain, seed in spec.grid():
            name = run_name(method, gain, seed)
            if (runs_dir / f"{name}.json").exists():
                failed.pop(name, None)
            else:
                todo.append((method, gain, seed))
        log.info("study %s: %d runs, %d done, %d to run", out_dir, spec.n_runs(), spec.n_runs() - len(todo), len(todo))
        if todo:
            assert engine is not None
            if real_loop:
                engine.warm(warm_closed_loop)
            futures = [engine.submit(run_task, run_fn, context, m, g, s, name=run_name(m, g, s)) for m, g, s in todo]
            bar = stack.enter_context(
                tqdm.tqdm(total=len(todo), desc="study", unit="run", file=sys.stderr, disable=not progress)
            )
            n_failed = 0
            for i, out in stack.enter_context(contextlib.closing(engine.as_completed(futures))):
                n_failed += not _keep_result(out_dir, failed, todo[i], out)
                bar.update(1)
                bar.set_postfix(failed=n_failed)
    if failed:
        _atomic_write_text(out_dir / "failed.json", json.dumps(failed, indent=1))
    elif (out_dir / "failed.json").exists():
        (out_dir / "failed.json").unlink()
    table = results_table(out_dir, spec)
    grid_names = {run_name(*g) for g in spec.grid()}
    table.attrs["failed"] = {k: v["error"] for k, v in failed.items() if k in grid_names}
    table.attrs["n_runs"] = spec.n_runs()
    tmp = out_dir / f".results.csv.{os.getpid()}.tmp"
    table.to_csv(tmp, index=False)
    os.replace(tmp, out_dir / "results.csv")
    return table


def results_table(out_dir: str | Path, spec: StudySpec):
    """The tidy table from the per-run json files of the grid: one row per run x phase, in grid order."""
    import pandas as pd

    runs_dir = Path(out_dir) / "runs"
    rows = []
    for method, gain, seed in spec.grid():
        path = runs_dir / f"{run_name(method, gain, seed)}.json"
        if not path.exists():
            continue
        try:
            rec = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise RecordingError(f"{path}: unreadable run record ({exc})") from exc
        for phase in PHASES:
            row: dict[str, Any] = {"method": method, "gain": gain, "seed": seed, "phase": phase}
            for col in METRIC_COLUMNS:
                per_phase = rec.get(col) or {}
                value = per_phase.get(phase)
                row[col] = float("nan") if value is None else float(value)
            row["wall_s"] = float(rec.get("wall_s", float("nan")))
            rows.append(row)
    return pd.DataFrame(rows, columns=list(TABLE_COLUMNS))


def load_study_table(out_dir: str | Path):
    """``results.csv`` of a finished study (seed as int; NaN where a metric does not apply)."""
    import pandas as pd

    path = Path(out_dir) / "results.csv"
    if not path.exists():
        raise RecordingError(f"no results.csv in {out_dir}")
    return pd.read_csv(path)


# ---------------------------------------------------------------------------------------------------------
# the CLI: softsmith study


def add_study_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--runs",
        type=int,
        default=None,
        metavar="N",
        help=f"seeds per cell (default 20; {QUICK_SEEDS} with --quick)",
    )
    parser.add_argument(
        "--methods",
        nargs="+",
        default=None,
        choices=METHODS,
        metavar="M",
        help=f"methods to run (default all: {' '.join(METHODS)})",
    )
    parser.add_argument(
        "--gains",
        nargs="+",
        default=None,
        choices=GAINS,
        metavar="G",
        help=f"gains to run (default all: {' '.join(GAINS)})",
    )
    add_engine_arguments(parser)
    add_run_flags(parser, ("horizon",))
    parser.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="run length in s; alias of protocol.duration_s (default: the config's, 60)",
    )
    parser.add_argument(
        "--out",
        default=None,
        metavar="DIR",
        help="study folder (default results/study, results/study-quick with --quick); "
        "an existing one is resumed",
    )
    parser.add_argument(
        "--quick",
        action="store_true",
        help=f"{QUICK_SEEDS} seeds and a shortened protocol; alias of "
        f"{', '.join(f'{k}={v:g}' for k, v in QUICK_SETTINGS.items())}",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON summary object last")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_config_arguments(parser)


def spec_from_args(args: argparse.Namespace) -> StudySpec:
    """The grid the CLI arguments ask for. ``--duration`` and ``--quick`` are aliases of their config keys
    (:data:`QUICK_SETTINGS`): appended after the ``--set`` overrides, and refused with a ``--set`` or each other
    when they disagree; ``--runs`` counts the seeds (``--quick``: 2 unless given)."""
    from common.config import alias_overrides
    from core.run.flags import flag_settings

    quick = bool(getattr(args, "quick", False))
    seeds = args.runs if args.runs is not None else (QUICK_SEEDS if quick else 20)
    flags = {**({"--quick": QUICK_SETTINGS} if quick else {}), **flag_settings(args)}
    return StudySpec(
        methods=tuple(args.methods or METHODS),
        gains=tuple(args.gains or GAINS),
        seeds=int(seeds),
        overrides=tuple(alias_overrides(flags, args.overrides)),
        config_paths=tuple(str(p) for p in args.config),
    )


def _run_protocol(spec: StudySpec) -> dict[str, float]:
    """The run length, spiral end and circle speed of the runs' config (for the header and the figures; fails
    fast on a bad file or --set)."""
    from core.run.config import load_run_config

    config = load_run_config(spec.config_paths, spec.all_overrides())
    return {"duration_s": float(config.protocol.duration_s), "spiral_end_s": float(config.trajectory.spiral_s),
            "omega_rad_s": float(config.trajectory.omega_rad_s), "settings": horizon_line(config)}


def horizon_line(config: Any) -> str:
    """What the learned rows predict over, beside the arm's lag (a report of another horizon says so)."""
    arm, h = config.arm, config.predictor.horizon_ticks
    return (f"Predictor horizon D = {h} ticks ({h * arm.dt_s:.2f} s; the paper's 0.14 s is 7). The simulated arm: dead "
            f"time {arm.dead_time_ticks} ticks ({arm.dead_time_ticks * arm.dt_s:.2f} s), whole lag "
            f"{arm.whole_lag_ticks} ticks ({arm.whole_lag_ticks * arm.dt_s:.2f} s: dead time + the servo loop's "
            f"{arm.servo_tau_s:.2f} s). Table II's modelling errors and No-Pred are over D.")


def study(
    args: argparse.Namespace,
    *,
    run_fn: Callable[..., Any] | None = None,
    setup_fn: Callable[[StudySpec], Any] | None = None,
) -> int:
    """``softsmith study``: run or resume the grid, then statistics, REPORT.md, figures, results.csv.

    Exit status 0 when at least one run succeeded, 1 when none did. With ``--json`` the human output
    goes to stderr and one JSON object is printed last on stdout.
    """
    from experiments.report.paper import load_paper_tables
    from experiments.report.render import build_report, render_findings, summary_json, write_report
    from experiments.study_figures import figure3, figure4

    start = time.perf_counter()
    spec = spec_from_args(args)
    check_grid(spec)  # refused before anything is said or started
    out = Path(args.out or ("results/study-quick" if args.quick else "results/study"))
    stream = sys.stderr if args.json else sys.stdout
    # with the real loop, load the config here once: a bad file or --set fails before any worker starts
    protocol = _run_protocol(spec) if setup_fn is None else {}
    duration_s = protocol.pop("duration_s", spec.duration_s)
    settings = protocol.pop("settings", "")
    print(
        f"softsmith study: {len(spec.methods)} methods x {len(spec.gains)} gains x {len(spec.seed_list)} "
        f"seeds = {spec.n_runs()} runs" + (f" of {duration_s:g} s" if duration_s else "") + f" into {out}",
        file=stream,
        flush=True,
    )
    table = run_study(
        spec,
        out,
        workers=args.workers,
        progress=not args.no_progress,
        run_fn=run_fn,
        setup_fn=setup_fn,
        cluster=args.cluster,
    )
    failed = table.attrs.get("failed", {})
    paper = load_paper_tables()
    wall = {
        "study_s": time.perf_counter() - start,
        "runs_total_s": float(table.drop_duplicates(["method", "gain", "seed"])["wall_s"].sum()),
    }
    report = build_report(table, paper, failed=failed, n_runs=spec.n_runs())
    report_path = write_report(table, out, paper, report=report, wall_s=wall, settings=settings)
    figs = [
        figure3(out, gains=spec.gains, seed=spec.seed_list[0],
                **{k: v for k, v in protocol.items() if k == "spiral_end_s"}),
        figure4(out, gains=spec.gains, **protocol),
    ]
    wall["study_s"] = time.perf_counter() - start
    print(render_findings(report), file=stream)
    n_done = spec.n_runs() - len(failed)
    print(
        f"runs: {n_done} of {spec.n_runs()} done, {len(failed)} failed"
        + (f" (see {out / 'failed.json'})" if failed else ""),
        file=stream,
    )
    print(
        f"report: {report_path}\nfigures: {', '.join(str(f) for f in figs)}\nresults: {out / 'results.csv'}",
        file=stream,
    )
    print(f"wall: {wall['study_s']:.1f} s (sum over runs {wall['runs_total_s']:.1f} s)", file=stream)
    if args.json:
        print(json.dumps(summary_json(table, paper, report=report, wall_s=wall)))
    return 0 if n_done > 0 else 1


__all__ = [
    "METHODS",
    "GAINS",
    "QUICK_SETTINGS",
    "StudySpec",
    "RunContext",
    "run_name",
    "check_grid",
    "load_context",
    "run_closed_loop",
    "run_task",
    "write_run",
    "read_failed",
    "run_study",
    "results_table",
    "load_study_table",
    "add_study_arguments",
    "spec_from_args",
    "study",
]
