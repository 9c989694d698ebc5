"""A raw Zenoh relay for ``bench/bench_loop.py``'s floor: no softsmith code on the path.

Each sample on ``--in`` is re-published on ``--out`` from inside the subscriber callback (the fastest a
Python process can answer: no thread hand-off, no decoding), with this process's ``time.time_ns()``
appended as 8 little-endian bytes - the moment it published. Two relays in a row through the router
have the shape of the predictor path (pose -> predictor -> correction -> controller -> command) with
no work in either hop, so their published -> published time is what the bus alone costs on this
machine.

    python -m bench.raw_relay --connect tcp/127.0.0.1:PORT --in KEY --out KEY
"""

from __future__ import annotations

import argparse
import signal
import struct
import threading
import time

import zenoh


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.raw_relay", description=__doc__.splitlines()[0])
    parser.add_argument("--connect", required=True, metavar="tcp/127.0.0.1:PORT")
    parser.add_argument("--in", dest="key_in", required=True)
    parser.add_argument("--out", dest="key_out", required=True)
    args = parser.parse_args(argv)
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", f'["{args.connect}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    with zenoh.open(conf) as session:
        pub = session.declare_publisher(args.key_out, express=True, priority=zenoh.Priority.REAL_TIME,
                                        congestion_control=zenoh.CongestionControl.DROP)

        def relay(sample: zenoh.Sample) -> None:
            pub.put(sample.payload.to_bytes() + struct.pack("<q", time.time_ns()))

        sub = session.declare_subscriber(args.key_in, zenoh.handlers.Callback(relay, indirect=False))
        while not stop.wait(0.1):
            pass
        sub.undeclare()
        time.sleep(0.01)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
