"""End to end: ``softsmith up --lockstep`` spins up the router and every service as subprocesses over
Zenoh on 127.0.0.1 and its trace equals the in-process run of the same config and seed, to the bit (the same
objects built by the same functions, fed the same floats: msgpack carries float64 as it is) - with the hot path
linked peer to peer (the default) and with every service a client of the router (``--hot-path router``)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from launch import run_up

from core.run.closed_loop import run_experiment
from core.run.config import load_run_config
from core.run.trace import Trace

DURATION_S = 10.0


def _pids_gone(run_dir: Path) -> None:
    services = json.loads((run_dir / "services.json").read_text())
    assert {s["name"] for s in services} >= {"router", "sim", "controller", "recorder", "viz"}
    for s in services:
        assert s["exit_code"] is not None, f"{s['name']} still running"
        with pytest.raises(ProcessLookupError):
            os.kill(s["pid"], 0)


@pytest.mark.parametrize(("method", "hot_path"), [("baseline", "router"), ("ldn3", "peer")])
def test_distributed_lockstep_equals_in_process(tmp_path, method, hot_path):
    summary = run_up("--lockstep", "--method", method, "--gain", "high", "--seed", "2", "--duration", str(DURATION_S),
                     "--hot-path", hot_path, "--out", str(tmp_path))
    run_dir = Path(summary["run_dir"])
    got = Trace.load(run_dir / "trace.npz")
    config = load_run_config([], [f"protocol.duration_s={DURATION_S}"])
    ref = run_experiment(config, method=method, gain="high", seed=2)
    assert len(got) == len(ref.trace) == int(DURATION_S / 0.02)
    for name in ("pose", "command_rad", "applied_rad", "reference", "predicted_pose", "correction"):
        np.testing.assert_array_equal(getattr(got, name), getattr(ref.trace, name), err_msg=name)
    assert summary["tracking_rms_mm"] == ref.metrics.tracking_rms_mm
    assert (run_dir / "run.mcap").stat().st_size > 0 and (run_dir / "run.rrd").stat().st_size > 0
    _pids_gone(run_dir)
