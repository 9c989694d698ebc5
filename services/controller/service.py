"""``softsmith controller``: the STSMC + input estimator on the bus, acting on the predicted pose.

Per pose x_k (``tracker/pose``): wait a bounded time for the predictor's correction of tick k
(``predictor/correction``), compute u_k = Controller.step(k, x_k, y_hat_k), publish ``servos/command``
(express) and ``controller/state`` (reference, error, predicted pose, mode).

Which correction (``mode`` in the state):

- ``fresh``: the correction of tick k arrived (and is marked healthy) in time;
- ``stale``: it did not: the newest healthy correction no older than ``STALE_TICKS`` is used;
- ``none``: nothing usable - the baseline law for this tick (y_hat = 0);
- ``baseline``: the run has no predictor.

The wait is ``CORRECTION_WAIT_S`` in real time (the predictor answers in well under a millisecond on
loopback) and ``LOCKSTEP_WAIT_S`` in lockstep, where it only guards against a dead predictor.
The reference is the configured trajectory centred on the first pose, or (``--external-reference``)
the ``controller/reference`` stream, held when it goes stale.
"""

from __future__ import annotations

import argparse
import logging
import threading
import time
from typing import Any

import numpy as np

from common import messages as msg
from common.bus import Bus
from common.errors import InputError
from common.service import add_service_arguments, bus_config_from_args, install_stop_signals, serve
from common.topics import Topics
from experiments.config import GAIN_CHOICES, ExperimentConfig, check_choice, load_experiment_config
from services.controller.controller import GAIN_FACTORS, Controller
from services.controller.sindy import SindyModel
from services.controller.trajectories import StreamedReference, make_trajectory

log = logging.getLogger("softsmith.controller")

CORRECTION_WAIT_S = 0.008
LOCKSTEP_WAIT_S = 2.0
STALE_TICKS = 3


class ControllerService:
    name = "controller"

    def __init__(
        self,
        bus: Bus,
        config: ExperimentConfig,
        *,
        gain: str,
        use_predictor: bool,
        lockstep: bool,
        topics: Topics,
        external_reference: bool = False,
        model: SindyModel | None = None,
    ) -> None:
        from dataclasses import replace

        check_choice("gain", gain, GAIN_CHOICES)
        self.config = config
        self.gain = gain
        self.lockstep = lockstep
        self.use_predictor = use_predictor
        self.external_reference = external_reference
        self.finished = False
        self.dt_s = config.arm.dt_s
        self.model = model or SindyModel.load(config.model.resolved())
        self.params = replace(config.controller, gain_factor_k1=GAIN_FACTORS[gain])
        self.u_init = np.full(6, config.arm.initial_command_rad)
        self.lower = np.full(6, config.arm.servo_lower_rad)
        self.upper = np.full(6, config.arm.servo_upper_rad)
        self.controller: Controller | None = None  # built on the first pose (the trajectory is centred on it)
        self.reference: StreamedReference | None = None
        self.decode = msg.DecodeCounter()
        self._poses = bus.queue(topics.pose, 4096)
        self._corrections = bus.queue(topics.correction, 4096)
        self._references = bus.queue(topics.reference, 256)
        self._command_pub = bus.publisher(topics.servo_command, express=True)
        self._state_pub = bus.publisher(topics.controller_state)
        self._by_tick: dict[int, msg.Correction] = {}
        self._pending: list[msg.Pose] = []
        self._pending_since_s = 0.0
        self._last_tick = -1
        self._last_command: bytes | None = None
        self.modes: dict[str, int] = {"fresh": 0, "stale": 0, "none": 0, "baseline": 0}
        self.rejected_inputs = 0

    def poll(self, now_s: float) -> bool:
        busy = False
        for _key, payload in self._corrections.drain():
            m = self.decode.decode(payload, msg.Correction)
            if m is not None:
                self._by_tick[m.tick] = m
                busy = True
        if len(self._by_tick) > 64:
            for t in sorted(self._by_tick)[:-32]:
                del self._by_tick[t]
        for _key, payload in self._references.drain():
            m = self.decode.decode(payload, msg.Reference)
            if m is not None and self.reference is not None:
                self.reference.update(m.tick * self.dt_s, m.pose, m.rate)
        for _key, payload in self._poses.drain():
            m = self.decode.decode(payload, msg.Pose)
            if m is None:
                continue
            busy = True
            if m.tick <= self._last_tick:
                if m.tick == self._last_tick and self._last_command is not None:
                    self._command_pub.put(self._last_command)  # a re-sent pose: command again
                continue
            if not self._pending:
                self._pending_since_s = now_s
            self._pending.append(m)
        if not self.lockstep and len(self._pending) > 1:
            self._pending = self._pending[-1:]  # real time: act on the newest pose only
        while self._pending:
            pose = self._pending[0]
            choice = self._correction_for(pose.tick, now_s)
            if choice is None:
                break
            self._pending.pop(0)
            self._pending_since_s = now_s
            self._command(pose, *choice)
            busy = True
        return busy

    def _correction_for(self, k: int, now_s: float) -> tuple[str, np.ndarray | None] | None:
        """(mode, correction) for tick k, or None to keep waiting."""
        if not self.use_predictor:
            return "baseline", None
        c = self._by_tick.get(k)
        if c is not None and c.healthy:
            return "fresh", c.delta_pose
        wait = LOCKSTEP_WAIT_S if self.lockstep else CORRECTION_WAIT_S
        if c is None and now_s - self._pending_since_s < wait:
            return None
        usable = [t for t, m in self._by_tick.items() if k - STALE_TICKS <= t < k and m.healthy]
        if usable:
            return "stale", self._by_tick[max(usable)].delta_pose
        return "none", None

    def _command(self, pose: msg.Pose, mode: str, correction: np.ndarray | None) -> None:
        k = pose.tick
        x = pose.to_vector()
        if self.controller is None:
            if self.external_reference:
                self.reference = StreamedReference(x)
                trajectory = self.reference
            else:
                trajectory = make_trajectory(self.config.trajectory, x)
            self.controller = Controller(self.model, self.params, trajectory, dt_s=self.dt_s, lower_rad=self.lower,
                                         upper_rad=self.upper)
            self.controller.reset(self.u_init, x)
        try:
            out = self.controller.step(k, x, correction)
        except InputError as exc:
            self.rejected_inputs += 1
            log.warning("controller: tick %d rejected: %s", k, exc)
            return
        stamp = time.time_ns()
        payload = msg.encode(msg.ServoCommand(k, stamp, out.command_rad))
        self._command_pub.put(payload)
        self._last_command = payload
        self._last_tick = k
        self.modes[mode] += 1
        state = msg.ControllerState(k, stamp, out.reference, out.error, out.predicted_pose, mode)
        self._state_pub.put(msg.encode(state))

    def status(self) -> dict[str, Any]:
        return {
            "service": self.name,
            "gain": self.gain,
            "lockstep": self.lockstep,
            "use_predictor": self.use_predictor,
            "last_tick": self._last_tick,
            "modes": dict(self.modes),
            "rejected_inputs": self.rejected_inputs,
            "rejected_messages": self.decode.rejected,
        }

    def close(self) -> None:
        pass


def add_controller_arguments(parser: argparse.ArgumentParser) -> None:
    add_service_arguments(parser)
    parser.add_argument("--gain", default="medium", help=f"one of {', '.join(GAIN_CHOICES)}")
    parser.add_argument("--baseline", action="store_true", help="no predictor: act on the measured pose")
    parser.add_argument("--external-reference", action="store_true",
                        help="follow the controller/reference stream instead of the configured trajectory")


def controller(args: argparse.Namespace) -> int:
    config = load_experiment_config(args.config, args.overrides)
    topics = Topics(args.robot)
    stop = threading.Event()
    install_stop_signals(stop)
    serve(
        lambda bus: ControllerService(bus, config, gain=args.gain, use_predictor=not args.baseline,
                                      lockstep=args.lockstep, topics=topics,
                                      external_reference=args.external_reference),
        bus_config=bus_config_from_args(args),
        robot=args.robot,
        stop=stop,
    )
    return 0
