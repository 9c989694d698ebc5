"""The hop probe of ``python -m bench hop``: loaded by a service process whose ``PYTHONPATH`` starts with this
folder (``site`` imports ``sitecustomize`` at start-up), and only when ``SOFTSMITH_HOP_PROBE_DIR`` is set.

It wraps, in that process only, the three places a hop passes through and records their times
(``time.time_ns``, the host clock every process shares): each arrival handler call on Zenoh's receive thread
(:class:`common.service.ArrivalPasses`: entry, exit, whether it woke the main loop), each publisher ``put``
(key, before, after) and, in the predictor, each training step (start, end). At exit the records go to
``$SOFTSMITH_HOP_PROBE_DIR/<pid>.json`` with the process's argv. Nothing of the services' code changes; the
wrappers cost about a microsecond a call.
"""

from __future__ import annotations

import atexit
import json
import os
import sys
import time

_DIR = os.environ.get("SOFTSMITH_HOP_PROBE_DIR")


def _install(directory: str) -> None:
    import common.bus.zenoh_bus as zenoh_bus
    import common.service as service

    records: dict[str, list] = {"arrival": [], "put": [], "learn": []}

    arrival_call = service.ArrivalPasses.__call__

    def arrival(self):
        t0 = time.time_ns()
        woke = arrival_call(self)
        records["arrival"].append((t0, time.time_ns(), bool(woke)))
        return woke

    service.ArrivalPasses.__call__ = arrival
    put_call = zenoh_bus._ZenohPublisher.put

    def put(self, payload, **kwargs):
        t0 = time.time_ns()
        put_call(self, payload, **kwargs)
        records["put"].append((self.key.split("/", 2)[-1], t0, time.time_ns()))

    zenoh_bus._ZenohPublisher.put = put
    if "predictor" in sys.argv:
        import services.predictor.service as predictor

        learn_call = predictor.PredictorService._learn

        def learn(self, pair):
            t0 = time.time_ns()
            learn_call(self, pair)
            records["learn"].append((t0, time.time_ns()))

        predictor.PredictorService._learn = learn

    @atexit.register
    def dump() -> None:
        with open(os.path.join(directory, f"{os.getpid()}.json"), "w") as f:
            json.dump({"argv": sys.argv, **records}, f)


if _DIR:
    _install(_DIR)
