"""A raw Zenoh relay for ``bench/bench_loop.py``'s floors: no softsmith code on the path.

Each sample on ``--in`` is re-published on ``--out`` from inside the subscriber callback (the fastest a
Python process can answer: no thread hand-off, no decoding), with this process's ``time.time_ns()``
appended as 8 little-endian bytes - the moment it published. Two relays in a row have the shape of the
predictor path (pose -> predictor -> correction -> controller -> command) with no work in either hop, so
their published -> published time is what the bus alone costs on this machine; the same two relays closed
into a ring by the bench (pinger -> relay -> relay -> pinger) are the floor of a lockstep tick.

The session is the one a service of the same stack opens - ``SOFTSMITH_ZENOH_*`` from the environment, which
``deploy.stack.Stack`` sets for a client of the router or for a peer of the hot path - so the floor has the
topology and the transport settings of the loop it is compared with. (Only the session's config is built with
softsmith's code; what is measured is plain Zenoh.)

    python -m bench.raw_relay --in KEY --out KEY          (the session from SOFTSMITH_ZENOH_*)
"""

from __future__ import annotations

import argparse
import signal
import struct
import threading
import time

import zenoh

from common.bus import BusConfig
from common.bus.zenoh_bus import zenoh_config


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.raw_relay", description=__doc__.splitlines()[0])
    parser.add_argument("--in", dest="key_in", required=True)
    parser.add_argument("--out", dest="key_out", required=True)
    args = parser.parse_args(argv)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    with zenoh.open(zenoh_config(BusConfig.from_env())) as session:
        pub = session.declare_publisher(args.key_out, express=True, priority=zenoh.Priority.REAL_TIME,
                                        congestion_control=zenoh.CongestionControl.DROP)

        def relay(sample: zenoh.Sample) -> None:
            pub.put(sample.payload.to_bytes() + struct.pack("<q", time.time_ns()))

        sub = session.declare_subscriber(args.key_in, zenoh.handlers.Callback(relay, indirect=False))
        token = session.liveliness().declare_token(f"{args.key_out}/alive")
        while not stop.wait(0.1):
            pass
        token.undeclare()
        sub.undeclare()
        time.sleep(0.01)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
