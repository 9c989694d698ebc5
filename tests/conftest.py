"""Fixtures shared by the test modules."""

from __future__ import annotations

import threading
from collections.abc import Iterator

import pytest

from deploy.router import run_router
from deploy.stack import free_port

ROUTER_DEADLINE_S = 10.0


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
