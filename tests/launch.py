"""softsmith in a subprocess, as a user runs it: the one launcher of the end-to-end tests.

Every command runs as ``python -m <CLI_MODULE> ARGS`` with this interpreter, stdin closed, in an environment
without ``SOFTSMITH_ZENOH_*`` (the processes of a test find each other through the loopback ports the test or
``softsmith up`` picks, never through the variables of the shell that runs the tests).

- :func:`run_softsmith`: any command, to its end (``CompletedProcess``, text output captured);
- :func:`run_up`: ``softsmith up ARGS --json`` to its end, its summary (the test fails unless it exits 0);
- :class:`UpProcess`: ``softsmith up ARGS --json`` in the background, its console in files; the ``up`` fixture
  of ``conftest.py`` starts them and stops the ones still running when the test ends;
- :class:`WatchedRun`: such a run followed from a session of the test's own on the run's router (found in the
  ``services.json`` it writes while it runs): its ticks, its services' pids and statuses, its config queryables;
- :func:`start_softsmith`: any other long-running command in the background (a ``Popen``).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from run_files import UP_TOPICS
from waiting import wait_for

from common import messages as msg
from common.bus import BusConfig
from common.bus.zenoh_bus import ZenohBus

#: the module of the ``softsmith`` console script
CLI_MODULE = "deploy.cli"
#: the longest an end-to-end command of a test may take (s)
UP_TIMEOUT_S = 240.0
#: how long a stopped ``up`` may take to stop its stack (s)
STOP_TIMEOUT_S = 60.0
#: how long a watched run may take to write services.json and reach a tick (the first start compiles kernels)
START_TIMEOUT_S = 180.0


def softsmith_argv(*args: str) -> list[str]:
    return [sys.executable, "-m", CLI_MODULE, *args]


def softsmith_env() -> dict[str, str]:
    return {k: v for k, v in os.environ.items() if not k.startswith("SOFTSMITH_ZENOH")}


def run_softsmith(*args: str, timeout_s: float = UP_TIMEOUT_S) -> subprocess.CompletedProcess:
    return subprocess.run(softsmith_argv(*args), capture_output=True, text=True, timeout=timeout_s,
                          env=softsmith_env(), stdin=subprocess.DEVNULL)


def start_softsmith(*args: str, **popen) -> subprocess.Popen:
    """``softsmith ARGS`` in the background; ``popen`` as for ``subprocess.Popen`` (stdout, stderr, text ...)."""
    return subprocess.Popen(softsmith_argv(*args), env=softsmith_env(), stdin=subprocess.DEVNULL, **popen)


def summary_of(stdout: str) -> dict:
    """The JSON object a ``--json`` command prints last ({} when it printed nothing)."""
    lines = stdout.strip().splitlines()
    return json.loads(lines[-1]) if lines else {}


def run_up(*args: str, timeout_s: float = UP_TIMEOUT_S) -> dict:
    """``softsmith up ARGS --json`` to its end; its summary. Exit status other than 0: the test fails with the
    end of up's stderr."""
    result = run_softsmith("up", *args, "--json", timeout_s=timeout_s)
    assert result.returncode == 0, result.stderr[-3000:]
    return summary_of(result.stdout)


class UpProcess:
    """``softsmith up ARGS --json`` in the background, its stdout and stderr in ``folder``/up.out and up.err."""

    def __init__(self, folder: Path, *args: str) -> None:
        folder.mkdir(parents=True, exist_ok=True)
        self.folder = folder
        self.stdout_path, self.stderr_path = folder / "up.out", folder / "up.err"
        with self.stdout_path.open("w") as out, self.stderr_path.open("w") as err:
            self.proc = start_softsmith("up", *args, "--json", stdout=out, stderr=err)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def running(self) -> bool:
        return self.proc.poll() is None

    def err(self) -> str:
        return self.stderr_path.read_text()

    def finish(self, timeout_s: float = UP_TIMEOUT_S) -> tuple[int, dict]:
        """Wait for the end: (exit status, the summary - {} when up printed none)."""
        self.proc.wait(timeout_s)
        return self.proc.returncode, summary_of(self.stdout_path.read_text())

    def summary(self, timeout_s: float = UP_TIMEOUT_S) -> dict:
        """Wait for the end; the summary of a run that exited 0 (else the test fails with up's stderr)."""
        code, summary = self.finish(timeout_s)
        assert code == 0, self.err()[-3000:]
        return summary

    def stop(self) -> None:
        """Ctrl-C (up stops its stack on it) when still running; killed if that takes too long."""
        if not self.running():
            return
        self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


class WatchedRun:
    """One ``softsmith up`` of the protocol (an :class:`UpProcess` whose ``--out`` is ``out``) and the test's session on
    its router."""

    def __init__(self, process: UpProcess, out: Path, duration_s: float):
        self.process = process
        self.n_ticks = int(round(duration_s / 0.02))
        written = self._wait(lambda: next(iter(out.glob("*/services.json")), None), "services.json")
        self.run_dir = written.parent
        router = self.services()["router"]
        endpoint = router["argv"][router["argv"].index("--listen") + 1]
        self.bus = ZenohBus(BusConfig(connect=(endpoint,), connect_timeout_ms=-1))
        self.states = self.bus.latest(UP_TOPICS.controller_state)
        self.tick = -1

    def _wait(self, fn, what: str, timeout_s: float = START_TIMEOUT_S, *, until_exit: bool = False):
        def running() -> None:
            assert self.process.running(), \
                f"up ended (code {self.process.proc.returncode}) while waiting for {what}: {self.err()[-3000:]}"

        return wait_for(fn, timeout_s, what, poll_s=0.02, between=None if until_exit else running)

    def err(self) -> str:
        return self.process.err()

    def ended(self) -> bool:
        return not self.process.running()

    def services(self) -> dict[str, dict]:
        while True:  # written atomically; absent only before the first start
            try:
                return {s["name"]: s for s in json.loads((self.run_dir / "services.json").read_text())}
            except FileNotFoundError:
                time.sleep(0.02)

    def wait_tick(self, k: int) -> None:
        def reached() -> bool:
            p = self.states.take()
            if p is not None:
                self.tick = max(self.tick, msg.decode(p, msg.ControllerState).tick)
            return self.tick >= k

        self._wait(reached, f"tick {k}")

    def kill(self, name: str, sig: int = signal.SIGKILL) -> int:
        """Send ``sig`` to service ``name``'s newest process (its pid from services.json); the pid."""
        pid = self.services()[name]["pid"]
        os.kill(pid, sig)
        return pid

    def configure(self, name: str, changes: dict) -> dict:
        return json.loads(self.bus.get(UP_TOPICS.config(name), json.dumps(changes).encode(), timeout_s=5.0))

    def finish(self, timeout_s: float = 240.0) -> tuple[int, dict, dict[str, dict]]:
        code, summary = self.process.finish(timeout_s)
        self.bus.close()
        if summary:
            assert summary == json.loads((self.run_dir / "metrics.json").read_text())
        return code, summary, self.services()

    def close(self) -> None:
        self.process.stop()
        self.bus.close()
