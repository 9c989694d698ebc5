"""The hop probe of ``python -m bench hop`` (``bench/hop_probe/sitecustomize.py``) wraps a service's publisher
``put`` and arrival passes: a wrapper that drops an argument the wrapped call takes breaks the service it is
loaded into, so the bench measures nothing. Checked in a subprocess, where the probe loads as it does in a service."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
PROBE = REPO / "bench" / "hop_probe"

SCRIPT = """
import common.bus.zenoh_bus as zb
seen = []
class Bus:
    def _call(self, what, fn, *args, **kwargs):
        return fn(*args, **kwargs)
class Pub:
    def put(self, data, **kwargs):
        seen.append((bytes(data), {k: bytes(v) for k, v in kwargs.items()}))
publisher = zb._ZenohPublisher.__new__(zb._ZenohPublisher)
publisher.key, publisher._bus, publisher._pub = "softsmith/sim0/ros2/x", Bus(), Pub()
publisher.put(b"plain")
publisher.put(b"with", attachment=b"meta")
assert seen == [(b"plain", {}), (b"with", {"attachment": b"meta"})], seen
"""


def test_the_probe_passes_every_argument_through_and_records_each_put(tmp_path):
    env = {**os.environ, "SOFTSMITH_HOP_PROBE_DIR": str(tmp_path), "PYTHONPATH": f"{PROBE}{os.pathsep}{REPO}"}
    done = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    (record,) = tmp_path.glob("*.json")
    puts = json.loads(record.read_text())["put"]
    assert [key for key, _t0, _t1 in puts] == ["ros2/x", "ros2/x"]
    assert all(t0 <= t1 for _key, t0, t1 in puts)
