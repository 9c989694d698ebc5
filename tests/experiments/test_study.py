"""The study grid runner with a cheap fake run function: table, resume, failures, spawn, CLI, figure data.

The fake run builds a small synthetic Trace (a circle plus a method- and gain-dependent tracking error,
a learner's correction = target + noise) and computes the real metrics on it, so every value in the
table can be checked against running the same fake in this process. The runs go to a real local Dask
cluster (one for the module; the CLI test opens its own). matplotlib is imported inside the figure tests
only: the spawned workers import this module to unpickle the fake, and should start fast.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import os
import uuid
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from common.errors import ConfigError
from core.run.config import ProtocolParams
from core.run.metrics import RunMetrics, run_metrics
from core.run.trace import Trace
from deploy.cli import main
from experiments.engine import open_engine
from experiments.study import (
    QUICK_SETTINGS,
    StudySpec,
    add_study_arguments,
    check_grid,
    load_context,
    read_failed,
    run_name,
    run_study,
    spec_from_args,
    study,
)

DT_S = 0.02
DELAY_TICKS = 7
# set by the parent right before a study: a forked child would inherit it, a spawned child cannot
PARENT_MARK: list[str] = []
ERROR_AMPLITUDE_M = {  # tracking error amplitude per (method, gain): learners help at medium/high gain
    "baseline": {"low": 0.020, "medium": 0.014, "high": 0.026},
    "ldn3": {"low": 0.020, "medium": 0.008, "high": 0.010},
    "hist3": {"low": 0.020, "medium": 0.008, "high": 0.010},
    "hist7": {"low": 0.020, "medium": 0.008, "high": 0.010},
}


@dataclass(frozen=True)
class FakeResult:
    trace: Trace
    metrics: RunMetrics
    wall_s: float


def _option(spec: StudySpec, key: str, default: str | None = None) -> str | None:
    for text in spec.all_overrides():
        k, _, v = text.partition("=")
        if k == key:
            return v
    return default


def fake_setup(spec: StudySpec) -> dict:
    """Runs once per study, in the driver: what the real setup would load (config, model) is a small dict."""
    duration_s = float(_option(spec, "protocol.duration_s"))  # the tests give it: --duration, or the spec's
    return {
        "duration_s": duration_s,
        "transient_end_s": float(_option(spec, "protocol.transient_end_s", str(0.37 * duration_s))),
        "log_dir": _option(spec, "fake.log_dir"),
        "fail": _option(spec, "fake.fail"),
        "setup_pid": os.getpid(),
    }


def fake_setup_broken(spec: StudySpec) -> dict:
    raise FileNotFoundError("no model file sindyc_model.json")


def synthetic_trace(method: str, gain: str, seed: int, duration_s: float, transient_end_s: float) -> Trace:
    n = int(round(duration_s / DT_S))
    tr = Trace.allocate(
        n,
        {
            "method": method,
            "gain": gain,
            "seed": seed,
            "duration_s": duration_s,
            "dt_s": DT_S,
            "horizon_ticks": DELAY_TICKS,
            "transient_end_s": transient_end_s,
        },
    )
    rng = np.random.default_rng([seed, zlib.crc32(f"{method}-{gain}".encode())])
    t = np.arange(n) * DT_S
    tr.t_s[:] = t
    radius = 0.05 * np.minimum(t / (0.33 * duration_s), 1.0)
    tr.reference[:, 0] = radius * np.cos(0.5 * t)
    tr.reference[:, 1] = radius * np.sin(0.5 * t)
    tr.reference[:, 2] = 0.2
    amp = ERROR_AMPLITUDE_M[method][gain] * (1 + 0.01 * rng.standard_normal())
    tr.pose[:] = tr.reference
    tr.pose[:, 0] += amp * np.cos(3.0 * t) + 3e-4 * rng.standard_normal(n)
    tr.pose[:, 1] += amp * np.sin(3.0 * t) + 3e-4 * rng.standard_normal(n)
    tr.true_pose[:] = tr.pose
    tr.fill_targets(DELAY_TICKS)
    if method != "baseline":
        tr.correction[:] = np.nan_to_num(tr.target) + 1e-3 * rng.standard_normal((n, 6))
    tr.predicted_pose[:] = tr.pose + tr.correction
    return tr


def fake_run(context: dict, *, method: str, gain: str, seed: int) -> FakeResult:
    name = run_name(method, gain, seed)
    if context["log_dir"]:  # one file per execution, so a test can count what ran
        (Path(context["log_dir"]) / f"{name}.{uuid.uuid4().hex}").touch()
    if context["fail"] == name:
        raise ValueError(f"synthetic divergence in {name}")
    tr = synthetic_trace(method, gain, seed, context["duration_s"], context["transient_end_s"])
    tr.meta["worker"] = {
        "pid": os.getpid(),
        "setup_pid": context["setup_pid"],
        "parent_mark_seen": list(PARENT_MARK),
        "omp_threads": os.environ.get("OMP_NUM_THREADS"),
    }
    metrics = run_metrics(tr, context["transient_end_s"], learned=method != "baseline")
    return FakeResult(tr, metrics, 0.125)


@pytest.fixture(scope="module")
def engine():
    """One local cluster of two worker processes for the module's studies."""
    with open_engine(workers=2, quiet=True) as e:
        yield e


def _executions(log_dir: Path) -> list[str]:
    return sorted(p.name.rsplit(".", 1)[0] for p in log_dir.iterdir())


def _spec(log_dir: Path, **kw) -> StudySpec:
    base = {
        "methods": ("baseline", "ldn3"),
        "gains": ("medium", "high"),
        "seeds": 2,
        "duration_s": 4.0,
        "overrides": (f"fake.log_dir={log_dir}",),
    }
    base.update(kw)
    if "extra" in base:
        base["overrides"] = (*base["overrides"], *base.pop("extra"))
    return StudySpec(**base)


def test_grid_table_matches_each_run_and_resume_runs_nothing_new(tmp_path, engine):
    log_dir = tmp_path / "calls"
    log_dir.mkdir()
    spec = _spec(log_dir)
    out = tmp_path / "study"
    table = run_study(spec, out, engine=engine, progress=False, run_fn=fake_run, setup_fn=fake_setup)
    names = [run_name(m, g, s) for m, g, s in spec.grid()]
    assert _executions(log_dir) == sorted(names)
    # tidy table: one row per run x phase, in grid order
    assert list(table.columns) == [
        "method",
        "gain",
        "seed",
        "phase",
        "tracking_rms_mm",
        "modelling_rms_mm",
        "no_pred_rms_mm",
        "wall_s",
    ]
    assert len(table) == 8 * 2
    assert list(table["phase"][:2]) == ["transient", "stable"]
    assert list(zip(table.method[::2], table.gain[::2], table.seed[::2], strict=True)) == list(spec.grid())
    # every value equals the fake run's own metrics computed here (oracle)
    ctx = fake_setup(spec) | {"log_dir": None}
    for row in table.itertuples():
        expect = fake_run(ctx, method=row.method, gain=row.gain, seed=row.seed).metrics
        assert row.tracking_rms_mm == pytest.approx(expect.tracking_rms_mm[row.phase], rel=1e-12)
        assert row.no_pred_rms_mm == pytest.approx(expect.no_pred_rms_mm[row.phase], rel=1e-12)
        if row.method == "baseline":
            assert math.isnan(row.modelling_rms_mm)
        else:
            assert row.modelling_rms_mm == pytest.approx(expect.modelling_rms_mm[row.phase], rel=1e-12)
        assert row.wall_s == 0.125
    # per-run files: a loadable trace and its metrics json; no temporary file left
    tr = Trace.load(out / "runs" / "ldn3-high-seed1.npz")
    assert tr.meta["seed"] == 1 and len(tr) == 200
    assert not list((out / "runs").glob(".*"))
    import pandas as pd

    pd.testing.assert_frame_equal(pd.read_csv(out / "results.csv"), table, check_dtype=False)
    # resume: nothing runs again, the table is the same
    mtime = (out / "runs" / "ldn3-high-seed1.json").stat().st_mtime_ns
    again = run_study(spec, out, engine=engine, progress=False, run_fn=fake_run, setup_fn=fake_setup)
    assert _executions(log_dir) == sorted(names)
    pd.testing.assert_frame_equal(again, table)
    assert (out / "runs" / "ldn3-high-seed1.json").stat().st_mtime_ns == mtime
    # a missing json (a run killed before its metrics were written) is run again, and only it;
    # a stale temporary file of a killed worker is cleared
    (out / "runs" / "baseline-medium-seed0.json").unlink()
    (out / "runs" / ".baseline-medium-seed0.999.tmp.npz").write_bytes(b"partial")
    run_study(spec, out, engine=engine, progress=False, run_fn=fake_run, setup_fn=fake_setup)
    assert _executions(log_dir) == sorted([*names, "baseline-medium-seed0"])
    assert not list((out / "runs").glob(".*"))
    # a bigger grid in the same folder runs only the new seeds
    bigger = _spec(log_dir, seeds=3)
    table3 = run_study(bigger, out, engine=engine, progress=False, run_fn=fake_run, setup_fn=fake_setup)
    new = [n for n in _executions(log_dir) if n.endswith("seed2")]
    assert sorted(new) == sorted(run_name(m, g, 2) for m in spec.methods for g in spec.gains)
    assert len(table3) == 12 * 2


def test_a_failing_run_is_recorded_and_the_study_goes_on(tmp_path, engine):
    log_dir = tmp_path / "calls"
    log_dir.mkdir()
    out = tmp_path / "study"
    spec = _spec(log_dir, extra=("fake.fail=ldn3-high-seed1",))
    table = run_study(spec, out, engine=engine, progress=False, run_fn=fake_run, setup_fn=fake_setup)
    failed = read_failed(out)
    assert list(failed) == ["ldn3-high-seed1"]
    assert failed["ldn3-high-seed1"]["error"] == "ValueError: synthetic divergence in ldn3-high-seed1"
    assert "Traceback" in failed["ldn3-high-seed1"]["traceback"]
    assert table.attrs["failed"] == {"ldn3-high-seed1": failed["ldn3-high-seed1"]["error"]}
    assert len(table) == 7 * 2
    assert not (out / "runs" / "ldn3-high-seed1.json").exists()
    # a rerun retries only the failed run; still failing, it stays recorded
    before = _executions(log_dir)
    run_study(spec, out, engine=engine, progress=False, run_fn=fake_run, setup_fn=fake_setup)
    assert _executions(log_dir) == sorted([*before, "ldn3-high-seed1"])
    assert list(read_failed(out)) == ["ldn3-high-seed1"]


def test_a_run_that_now_succeeds_leaves_failed_json(tmp_path, engine):
    log_dir = tmp_path / "calls"
    log_dir.mkdir()
    out = tmp_path / "study"
    spec = _spec(log_dir, methods=("hist3",), gains=("low",))
    (out).mkdir()
    (out / "failed.json").write_text(json.dumps({"hist3-low-seed0": {"error": "old"}}))
    table = run_study(spec, out, engine=engine, progress=False, run_fn=fake_run, setup_fn=fake_setup)
    assert not (out / "failed.json").exists()
    assert table.attrs["failed"] == {}


def test_a_broken_setup_is_an_error_before_the_folder_is_touched(tmp_path):
    spec = _spec(tmp_path, methods=("baseline",), gains=("low",))
    with pytest.raises(FileNotFoundError, match="sindyc_model.json"):
        run_study(spec, tmp_path / "s", workers=1, progress=False, run_fn=fake_run, setup_fn=fake_setup_broken)
    assert not (tmp_path / "s").exists()


def _child_sees_mark(queue) -> None:
    queue.put(list(PARENT_MARK))


def test_workers_are_spawned_not_forked(tmp_path):
    omp_before = os.environ.get("OMP_NUM_THREADS")
    PARENT_MARK.append("set-in-parent")
    try:
        # control: a forked child does inherit the mark, so the check below can fail
        fork = multiprocessing.get_context("fork")
        q = fork.Queue()
        p = fork.Process(target=_child_sees_mark, args=(q,))
        p.start()
        assert q.get(timeout=30) == ["set-in-parent"]
        p.join(30)
        spec = _spec(tmp_path, methods=("baseline",), gains=("low",))
        # the study's own local cluster, started while the mark is set: forked workers would see it
        run_study(spec, tmp_path / "s", workers=2, progress=False, run_fn=fake_run, setup_fn=fake_setup)
    finally:
        PARENT_MARK.clear()
    for seed in (0, 1):
        meta = json.loads((tmp_path / "s" / "runs" / f"baseline-low-seed{seed}.json").read_text())["meta"]
        worker = meta["worker"]
        assert worker["parent_mark_seen"] == []  # a fresh interpreter: spawned
        assert worker["pid"] != os.getpid()
        assert worker["setup_pid"] == os.getpid()  # the context was built once, in the driver, and shipped
        assert worker["omp_threads"] == (omp_before or "1")  # one BLAS thread per worker unless set
    assert os.environ.get("OMP_NUM_THREADS") == omp_before  # the parent's environment is restored


def test_other_settings_in_the_same_folder_are_refused(tmp_path, engine):
    spec = _spec(tmp_path, methods=("baseline",), gains=("low",), seeds=1)
    run_study(spec, tmp_path / "s", engine=engine, progress=False, run_fn=fake_run, setup_fn=fake_setup)
    with pytest.raises(ConfigError, match="other settings"):
        run_study(
            _spec(tmp_path, methods=("baseline",), gains=("low",), seeds=1, duration_s=5.0),
            tmp_path / "s",
            workers=1,
            progress=False,
            run_fn=fake_run,
            setup_fn=fake_setup,
        )


@pytest.mark.parametrize(
    "kw",
    [
        {"methods": ("lqr",)},
        {"gains": ()},
        {"seeds": 0},
        {"seeds": (1, 1)},
        {"seeds": (-1,)},
        {"duration_s": float("nan")},
        {"methods": ("ldn3", "ldn3")},
        {"seeds": True},
    ],
)
def test_bad_specs_are_config_errors(kw):
    with pytest.raises(ConfigError):
        StudySpec(**kw)


def test_spec_defaults_are_the_papers_grid():
    spec = StudySpec()
    assert spec.n_runs() == 240
    assert spec.seed_list == tuple(range(20))
    # the run length is the config's: the study adds nothing, so ProtocolParams' 60 s is the one default
    assert spec.all_overrides() == ()
    assert load_context(spec).config.protocol.duration_s == ProtocolParams().duration_s == 60.0
    assert StudySpec(seeds=(3, 5)).seed_list == (3, 5)
    assert StudySpec(duration_s=12).all_overrides() == ("protocol.duration_s=12.0",)
    with pytest.raises(ConfigError, match="protocol.duration_s=30"):
        StudySpec(duration_s=12, overrides=("protocol.duration_s=30",)).all_overrides()


def _args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_study_arguments(parser)
    return parser.parse_args(argv)


def _duration_s(spec: StudySpec) -> float:
    return load_context(spec).config.protocol.duration_s


def test_quick_and_duration_are_aliases_of_their_keys():
    spec = spec_from_args(_args(["--quick", "--set", "protocol.transient_end_s=9"]))
    assert spec.seed_list == (0, 1) and len(spec.methods) == 4 and len(spec.gains) == 3
    assert spec.overrides == ("protocol.transient_end_s=9", *(f"{k}={v!r}" for k, v in QUICK_SETTINGS.items()))
    config = load_context(spec).config
    assert (config.protocol.duration_s, config.trajectory.spiral_s, config.protocol.transient_end_s) == (24, 8, 9)
    spec = spec_from_args(_args(["--quick", "--runs", "3", "--gains", "high"]))
    assert spec.seed_list == (0, 1, 2) and spec.gains == ("high",)
    # an alias and a --set (or another alias) of one key with two values: an error naming both
    with pytest.raises(ConfigError, match=r"--quick sets protocol.transient_end_s = 9.0, but --set "
                                          r"protocol.transient_end_s=10"):
        spec_from_args(_args(["--quick", "--set", "protocol.transient_end_s=10"]))
    with pytest.raises(ConfigError, match="--duration 30 sets protocol.duration_s = 30.0, but --quick"):
        spec_from_args(_args(["--quick", "--duration", "30"]))
    with pytest.raises(ConfigError, match="--duration 30"):
        spec_from_args(_args(["--duration", "30", "--set", "protocol.duration_s=12"]))
    # --duration, a --set of the key or a config file: each sets the length, nothing after it
    assert _duration_s(spec_from_args(_args(["--duration", "30"]))) == 30.0
    assert _duration_s(spec_from_args(_args(["--set", "protocol.duration_s=12"]))) == 12.0
    full = spec_from_args(_args([]))
    assert full.n_runs() == 240 and full.overrides == () and _duration_s(full) == 60.0
    with pytest.raises(SystemExit):
        _args(["--methods", "pid"])


def test_a_config_files_duration_is_honoured_and_a_grid_key_refused(tmp_path, capsys):
    """softsmith study --config F: F's protocol.duration_s is the runs' length (nothing overrides it); F's
    gain or method keys, which every run of the grid sets itself, are refused naming F and both values."""
    honoured = tmp_path / "short.toml"
    honoured.write_text("[protocol]\nduration_s = 7.5\n[trajectory]\nspiral_s = 3.0\n")
    spec = spec_from_args(_args(["--config", str(honoured)]))
    assert _duration_s(spec) == 7.5
    check_grid(spec)
    refused = tmp_path / "gain.toml"
    refused.write_text("[controller]\ngain_factor_k1 = 3.0\n")
    with pytest.raises(ConfigError, match=rf"its baseline run at low gain\) sets controller.gain_factor_k1 = 1.0 "
                                          rf"itself, but {refused} sets controller.gain_factor_k1 = 3.0"):
        check_grid(spec_from_args(_args(["--config", str(refused)])))
    check_grid(spec_from_args(_args(["--config", str(refused), "--gains", "high"])))  # the same value: fine
    with pytest.raises(ConfigError, match="predictor.features.method"):
        check_grid(spec_from_args(_args(["--set", "predictor.features.method=hist7", "--methods", "ldn3"])))
    # the command refuses before anything runs (no engine, no folder)
    out = tmp_path / "never"
    assert main(["study", "--config", str(refused), "--out", str(out), "--no-progress"]) == 2
    assert str(refused) in capsys.readouterr().err and not out.exists()


def test_cli_runs_the_study_and_prints_one_json_object_last(tmp_path, capsys):
    out = tmp_path / "study"
    args = _args(
        [
            "--runs",
            "2",
            "--duration",
            "8",
            "--out",
            str(out),
            "--workers",
            "2",
            "--json",
            "--no-progress",
            "--set",
            "fake.fail=hist7-low-seed1",
        ]
    )
    assert study(args, run_fn=fake_run, setup_fn=fake_setup) == 0
    captured = capsys.readouterr()
    summary = json.loads(captured.out.strip().splitlines()[-1])
    assert summary["runs"] == {"planned": 24, "done": 23, "failed": 1}
    assert set(summary["findings"]) == {f"F{i}" for i in range(1, 9)}
    assert summary["wall_s"]["runs_total_s"] == pytest.approx(23 * 0.125)
    # the fake's baseline degrades at high gain and the learners remove most of it (F3 holds on it), but
    # it is the same in both phases (F4 does not), and the failed Hist-7 run leaves n = 1 at low gain
    assert summary["findings"]["F3"]["verdict"] == "reproduced"
    assert summary["findings"]["F4"]["verdict"] == "not reproduced"
    assert "does not degrade at high gain" in summary["findings"]["F4"]["reason"]
    assert summary["findings"]["F8"]["verdict"] == "not evaluated"
    low = [a for a in summary["anova"] if a["gain"] == "low" and a["metric"] == "tracking_rms_mm"]
    assert low[0]["p"] is None and "hist7 (n=1)" in low[0]["note"]
    assert "F1" in captured.err and "1 failed" in captured.err
    for name in ("REPORT.md", "results.csv", "tables.json", "cells.csv", "figure3.png", "figure4.png"):
        assert (out / name).stat().st_size > 0
    report = (out / "REPORT.md").read_text()
    assert "23 of 24 finished, 1 failed" in report and "hist7-low-seed1" in report


def test_figure4_curves_are_the_mean_error_magnitudes(tmp_path):
    from experiments.study_figures import modelling_error_curves

    traces = {m: [synthetic_trace(m, "high", s, 4.0, 1.5) for s in (0, 1)] for m in ("ldn3", "hist3")}
    t_s, curves = modelling_error_curves(traces)
    k = 17
    for m in ("ldn3", "hist3"):
        hand = np.mean([math.hypot(*(tr.correction[k, :2] - tr.target[k, :2])) * 1e3 for tr in traces[m]])
        assert curves[m][k] == pytest.approx(hand, rel=1e-12)
    all_runs = [tr for trs in traces.values() for tr in trs]
    hand_np = np.mean([math.hypot(*tr.target[k, :2]) * 1e3 for tr in all_runs])
    assert curves["no_pred"][k] == pytest.approx(hand_np, rel=1e-12)
    assert np.isnan(curves["no_pred"][-1])  # the last D ticks have no target
    assert t_s[k] == pytest.approx(k * DT_S)


def test_revolutions_start_at_the_spiral_end_every_2pi_over_omega():
    from experiments.study_figures import revolution_marks

    marks = revolution_marks(20.0, 0.5, 60.0)
    period = 4 * math.pi
    assert [r for _, _, r in marks] == [0, 1, 2, 3]
    assert [s for s, _, _ in marks] == pytest.approx([20.0, 20 + period, 20 + 2 * period, 20 + 3 * period])
    assert marks[-1][1] == 60.0  # Rev. 3 is partial: 57.70 .. 60 s
    assert 60.0 - marks[-1][0] == pytest.approx(40 - 3 * period)


def test_figures_are_written_from_a_study_folder(tmp_path, engine):
    from experiments.study_figures import figure3, figure4

    spec = _spec(tmp_path, methods=("baseline", "ldn3", "hist3"), gains=("high",), seeds=1, duration_s=6.0)
    run_study(spec, tmp_path / "s", engine=engine, progress=False, run_fn=fake_run, setup_fn=fake_setup)
    p3 = figure3(tmp_path / "s", gains=("high", "low"), spiral_end_s=2.0)
    p4 = figure4(tmp_path / "s", gains=("high",), spiral_end_s=2.0)
    for p in (p3, p4):
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
