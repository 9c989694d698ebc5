"""Fixtures shared by the test modules (their helpers are modules of their own: ``waiting``, ``launch``,
``memory_stack``)."""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator

import pytest
from launch import UpProcess, WatchedRun

from deploy.router import run_router
from deploy.stack import free_port

ROUTER_DEADLINE_S = 10.0


def pytest_sessionstart(session: pytest.Session) -> None:
    """With pytest-xdist workers (``-n N``), compile the numba kernels of the loop here, once, before the workers
    start (xdist starts them after this hook): in a fresh clone each worker - and each service process a test
    starts - would otherwise compile them itself, tens of seconds of CPU each. One short in-process run per
    method writes numba's cache (``cache=True``), which every process after it loads."""
    config = session.config
    if hasattr(config, "workerinput") or not getattr(config.option, "numprocesses", None):
        return
    from core.run.closed_loop import run_experiment
    from core.run.config import load_run_config

    short = load_run_config([], ["protocol.duration_s=0.2"])
    for method in ("baseline", "ldn3", "hist3", "hist7"):
        run_experiment(short, method=method, gain="medium", seed=0)


@pytest.fixture(scope="module")
def router() -> Iterator[str]:
    """A softsmith router on a free loopback port, in a thread of the test process; its endpoint."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    stop, ready = threading.Event(), threading.Event()
    thread = threading.Thread(target=run_router, args=([endpoint], stop), kwargs={"ready": ready}, daemon=True)
    thread.start()
    assert ready.wait(ROUTER_DEADLINE_S), "router did not start"
    yield endpoint
    stop.set()
    thread.join(ROUTER_DEADLINE_S)
    assert not thread.is_alive()


@pytest.fixture
def up(tmp_path) -> Iterator[Callable[..., UpProcess]]:
    """``up(*args)`` starts ``softsmith up ARGS --json`` in the background (:class:`launch.UpProcess`, its console
    in a folder of its own under ``tmp_path``); each one still running when the test ends is stopped."""
    started: list[UpProcess] = []

    def start(*args: str) -> UpProcess:
        started.append(UpProcess(tmp_path / f"up{len(started)}", *args))
        return started[-1]

    yield start
    for process in started:
        process.stop()


@pytest.fixture
def watched_up(up, tmp_path) -> Iterator[Callable[..., WatchedRun]]:
    """``watched_up(duration_s, *args)``: ``softsmith up --duration S ARGS`` started by :func:`up`, its ``--out`` a
    folder of its own, watched from a session on its router (:class:`launch.WatchedRun`); closed at the end."""
    runs: list[WatchedRun] = []

    def start(duration_s: float, *args: str) -> WatchedRun:
        out = tmp_path / f"runs{len(runs)}"
        runs.append(WatchedRun(up("--duration", str(duration_s), "--out", str(out), *args), out, duration_s))
        return runs[-1]

    yield start
    for r in runs:
        r.close()
