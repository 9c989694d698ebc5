"""The latency floor of a softsmith service: answers each ``tracker/pose`` with a ``servos/command`` of
the same tick at once (decode, encode, publish; no algorithm), in the same :func:`common.service.serve`
loop as the real services. ``bench/bench_loop.py`` measures it beside the controller, so the bus and
loop cost is separated from the control law's.

    python -m bench.echo_service --robot bench [--connect tcp/127.0.0.1:PORT]
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

import numpy as np

from common import messages as msg
from common.bus import Bus
from common.service import Service, add_service_arguments, serve_args
from common.topics import Topics


class EchoService(Service):
    name = "echo"
    poll_on_arrival = True  # as the hot-path services (docs/architecture.md, "Concurrency")

    def __init__(self, bus: Bus, topics: Topics) -> None:
        self._poses = bus.queue(topics.pose, 256)
        self._command_pub = bus.publisher(topics.servo_command, express=True)
        self._goal_rad = np.full(6, np.pi)
        self.answered = 0

    def poll(self, now_s: float) -> bool:
        busy = False
        for _key, payload in self._poses.drain():
            pose = msg.decode(payload, msg.Pose)
            self._command_pub.put(msg.encode(msg.ServoCommand(pose.tick, time.time_ns(), goal_rad=self._goal_rad)))
            self.answered += 1
            busy = True
        return busy

    def idle_wait_s(self, now_s: float) -> float:
        return float("inf")  # purely data-driven

    def status(self) -> dict[str, Any]:
        return {"service": self.name, "answered": self.answered}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.echo_service", description=__doc__.splitlines()[0])
    add_service_arguments(parser)
    args = parser.parse_args(argv)
    return serve_args(args, lambda bus: EchoService(bus, Topics(args.robot)))


if __name__ == "__main__":
    sys.exit(main())
