"""``softsmith up`` with every core busy: the loop keeps up.

Two 30 s real-time runs of the protocol (ldn3, medium gain, seed 5, the emulated devices on ptys): one as the
machine is, then the same with a Python spin loop per core beside it (started by the test, each ending by itself
after a bound, and killed by its pid at the end whatever happens). Under load:

- the run completes; late commands are counted (the sim's ``late_commands``), and the loop's latency, pose to
  command (``realtime.loop_latency_ms``: median, p99, max), is reported beside the unloaded run's;
- nothing is lost from the recording: per stream, ``run.mcap`` holds what each publisher says it published;
- the stable phase's tracking error is within 15 % of the unloaded run's.

The unloaded run is the oracle; "unloaded" is this machine as it is when the test runs (other work on it makes
both runs slower alike, but not to the same degree: the 15 % is the bar, not a measured spread).
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from run_files import lost_from_the_recording

pytestmark = pytest.mark.faults

DURATION_S = 30.0
#: how long a spin loop may live at most (s): the loaded run's start-up and its 30 s, with room
SPIN_BOUND_S = 240.0
TOLERANCE = 0.15


@contextlib.contextmanager
def busy_cores(n: int, bound_s: float) -> Iterator[list[subprocess.Popen]]:
    """``n`` processes spinning in Python for at most ``bound_s`` each; killed by their pids at the end."""
    spin = f"import time\nend = time.monotonic() + {bound_s}\nwhile time.monotonic() < end:\n    pass\n"
    procs = [subprocess.Popen([sys.executable, "-c", spin], stdin=subprocess.DEVNULL) for _ in range(n)]
    try:
        yield procs
    finally:
        for p in procs:
            if p.poll() is None:
                os.kill(p.pid, signal.SIGKILL)
            p.wait()


def protocol(up, out: Path) -> dict:
    return up("--duration", str(DURATION_S), "--method", "ldn3", "--gain", "medium", "--seed", "5",
              "--out", str(out)).summary(timeout_s=SPIN_BOUND_S)


def test_with_every_core_busy_the_loop_keeps_its_error_and_the_recording_loses_nothing(up, tmp_path):
    quiet = protocol(up, tmp_path / "quiet")
    cores = os.cpu_count() or 1
    with busy_cores(cores, SPIN_BOUND_S) as spinning:
        loaded = protocol(up, tmp_path / "loaded")
        assert all(p.poll() is None for p in spinning), "a spin loop ended before the run did"
    for summary in (quiet, loaded):
        assert summary["run"]["complete"], summary["run"]
        assert lost_from_the_recording(Path(summary["run_dir"])) == {}
        assert summary["recording"]["unrecovered"] == {}
        assert isinstance(summary["realtime"]["late_commands"], int)
    q, lo = quiet["tracking_rms_mm"]["stable"], loaded["tracking_rms_mm"]["stable"]
    q_rt, lo_rt = quiet["realtime"], loaded["realtime"]
    print(f"\nunloaded: stable {q:.2f} mm, late commands {q_rt['late_commands']}, loop {q_rt['loop_latency_ms']}, "
          f"unmeasured {quiet['run']['gaps']['unmeasured_ticks']}"
          f"\n{cores} cores busy: stable {lo:.2f} mm, late commands {lo_rt['late_commands']}, loop "
          f"{lo_rt['loop_latency_ms']}, unmeasured {loaded['run']['gaps']['unmeasured_ticks']}")
    assert abs(lo - q) <= TOLERANCE * q, (lo, q)
