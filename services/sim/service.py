"""``softsmith sim``: the simulated arm playing the robot on the bus.

Consumes ``servos/command`` and publishes ``servos/applied`` (what the arm's servo bus accepted),
``tracker/pose`` (the measured tip pose) and ``sim/shape`` (the backbone, for the viewer). Nothing
starts until a ``RunControl("start")`` arrives (the launcher sends it once every service is alive);
the sim then publishes x_0 and, after the last tick, ``RunControl("stop")``.

Clocks (DESIGN.md):

- lockstep: the arm advances only when the command of the current tick k arrives: it steps with u_k,
  publishes applied_k and then x_{k+1}. Deterministic, as fast as the machine allows.
- real time: a 50 Hz tick clock. At t_{k+1} the arm steps with the newest command received; if that is
  not the command of tick k it was late or missed - counted (``late_commands``) and the older command
  is held, which is what a servo bus does.
"""

from __future__ import annotations

import argparse
import logging
import time
from typing import Any

import numpy as np

from common import messages as msg
from common.bus import Bus
from common.service import add_service_arguments, bus_config_from_args, install_stop_signals, serve
from common.topics import Topics
from experiments.config import ExperimentConfig, load_experiment_config
from services.sim.arm import Arm

log = logging.getLogger("softsmith.sim")

RESEND_AFTER_S = 0.5


class SimService:
    name = "sim"

    def __init__(
        self,
        bus: Bus,
        config: ExperimentConfig,
        *,
        seed: int,
        lockstep: bool,
        n_ticks: int,
        topics: Topics,
        shape_every: int = 5,
    ) -> None:
        self.config = config
        self.lockstep = lockstep
        self.n_ticks = n_ticks
        self.shape_every = shape_every
        self.arm = Arm(config.arm, seed=seed)
        self.dt_s = config.arm.dt_s
        self.x = self.arm.reset()
        self.k = 0
        self.started = False
        self.finished = False  # a sim process serves one run and then idles until it is stopped
        self.done = False
        self.run_id = ""
        self.late_commands = 0
        self.stale_commands = 0
        self.decode = msg.DecodeCounter()
        self._last_command: np.ndarray = self.arm.initial_command_rad
        self._last_command_tick = -1
        self._next_tick_s = 0.0
        self._last_publish_s = 0.0
        self.resent_poses = 0
        self._pose_pub = bus.publisher(topics.pose)
        self._applied_pub = bus.publisher(topics.servo_applied)
        self._shape_pub = bus.publisher(topics.arm_shape)
        self._run_pub = bus.publisher(topics.run_control)
        self._commands = bus.queue(topics.servo_command, 4096)
        self._control = bus.queue(topics.run_control, 64)

    # -- loop
    def poll(self, now_s: float) -> bool:
        if not self.started:
            return self._wait_start(now_s)
        if self.done:  # the run is over; stay up (status queries) until stopped
            self._commands.drain()
            return False
        busy = self._take_commands()
        if self.lockstep:
            if self._last_command_tick == self.k:
                self._advance(self._last_command)
                return True
            if now_s - self._last_publish_s > RESEND_AFTER_S:
                # A sample published before every route had settled can be lost; in lockstep that would
                # stall the run, so the pose is published again (the consumers ignore duplicates).
                self.resent_poses += 1
                self._publish_pose()
            return busy
        if now_s >= self._next_tick_s:
            if self._last_command_tick != self.k:
                self.late_commands += 1
            self._advance(self._last_command)
            self._next_tick_s += self.dt_s
            return True
        return busy

    def _wait_start(self, now_s: float) -> bool:
        for _key, payload in self._control.drain():
            m = self.decode.decode(payload, msg.RunControl)
            if m is not None and m.command == "start":
                self.started = True
                self.run_id = m.run_id
                log.info("sim: run %s starts (%s, %d ticks)", m.run_id, "lockstep" if self.lockstep else "real time",
                         self.n_ticks)
                self._publish_pose()
                self._next_tick_s = now_s + self.dt_s
                return True
        return False

    def _take_commands(self) -> bool:
        got = False
        for _key, payload in self._commands.drain():
            m = self.decode.decode(payload, msg.ServoCommand)
            if m is None:
                continue
            got = True
            if m.tick < self._last_command_tick or m.tick > self.k:
                self.stale_commands += 1  # an old command, or one for a tick that has not happened
                continue
            self._last_command = m.goal_rad
            self._last_command_tick = m.tick
        return got

    def _advance(self, command: np.ndarray) -> None:
        st = self.arm.step(command)
        stamp = time.time_ns()
        self._applied_pub.put(msg.encode(msg.ServoApplied(self.k, stamp, st.applied_rad)))
        self.k += 1
        self.x = st.pose
        if self.k >= self.n_ticks:
            self.done = True
            self._run_pub.put(msg.encode(msg.RunControl(self.k - 1, stamp, "stop", self.run_id)))
            log.info("sim: run %s done after %d ticks", self.run_id, self.k)
            return
        self._publish_pose()

    def _publish_pose(self) -> None:
        self._last_publish_s = time.monotonic()
        stamp = time.time_ns()
        self._pose_pub.put(msg.encode(msg.Pose.from_vector(self.k, stamp, self.x)))
        if self.k % self.shape_every == 0:
            self._shape_pub.put(msg.encode(msg.ArmShape(self.k, stamp, self.arm.backbone_m())))

    def status(self) -> dict[str, Any]:
        return {
            "service": self.name,
            "tick": self.k,
            "started": self.started,
            "done": self.done,
            "lockstep": self.lockstep,
            "n_ticks": self.n_ticks,
            "late_commands": self.late_commands,
            "stale_commands": self.stale_commands,
            "resent_poses": self.resent_poses,
            "rejected_messages": self.decode.rejected,
        }

    def close(self) -> None:
        pass


def add_sim_arguments(parser: argparse.ArgumentParser) -> None:
    add_service_arguments(parser)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--duration", type=float, default=None, metavar="S", help="run length (default protocol)")


def sim(args: argparse.Namespace) -> int:
    config = load_experiment_config(args.config, args.overrides)
    duration_s = args.duration if args.duration is not None else config.protocol.duration_s
    n_ticks = int(round(duration_s / config.arm.dt_s))
    topics = Topics(args.robot)
    stop = __import__("threading").Event()
    install_stop_signals(stop)
    serve(
        lambda bus: SimService(bus, config, seed=args.seed, lockstep=args.lockstep, n_ticks=n_ticks, topics=topics),
        bus_config=bus_config_from_args(args),
        robot=args.robot,
        stop=stop,
    )
    return 0
