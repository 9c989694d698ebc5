"""``softsmith predictor``: answers each pose with the learned Smith correction for that tick.

Per pose x_k (``tracker/pose``): take the applied command u_{k-1} (``servos/applied`` of tick k-1; u_init
before the first), xdot_hat_k = observer.step(x_k), z_k and the training pair of tick k
(``LearnedSmithPredictor.prepare``), y_hat_k = infer(z_k) -> ``predictor/correction`` of tick k. Then the
pair is learned: in lockstep right away (so a distributed run equals the in-process one exactly), in
real time by a worker thread (inference stays on the hot path; a lock serialises the two, since KRLST
shares scratch buffers). ``predictor/stats`` every ``STATS_EVERY`` ticks: dictionary size, training lag
(ticks between the newest pose and the newest learned pair), mean predictive variance, counters.

In real time the applied command of tick k-1 may not be in yet when x_k arrives: the newest applied
command older than k is used instead and counted (``applied_late``). A pose seen twice (the lockstep sim
re-sends when it hears nothing) gets its correction again, unchanged.
"""

from __future__ import annotations

import argparse
import logging
import queue
import threading
import time
from dataclasses import replace
from typing import Any

import numpy as np

from common import messages as msg
from common.bus import Bus
from common.errors import InputError
from common.service import add_service_arguments, bus_config_from_args, install_stop_signals, serve
from common.topics import Topics
from experiments.config import ExperimentConfig, load_experiment_config
from services.controller.observer import VelocityObserver
from services.predictor.smith import LearnedSmithPredictor, Prediction, TrainingPair

log = logging.getLogger("softsmith.predictor")

STATS_EVERY = 25
APPLIED_WAIT_S = 2.0  # lockstep: how long to wait for u_{k-1} before using the newest one


def _warm_up(params, config: ExperimentConfig) -> None:
    """Run a throwaway predictor for a few ticks so the compiled KRLST kernels are loaded before the
    service declares itself alive (the first real tick must not pay for it)."""
    scratch = LearnedSmithPredictor(params, n_servos=6, delay_ticks=config.arm.delay_ticks, dt_s=config.arm.dt_s)
    rng = np.random.default_rng(0)
    for k in range(3 * config.arm.delay_ticks):
        scratch.step(k, rng.normal(size=6) * 1e-3, rng.normal(size=6) * 1e-3, rng.normal(size=6) * 1e-2)


class PredictorService:
    name = "predictor"

    def __init__(self, bus: Bus, config: ExperimentConfig, *, method: str, lockstep: bool, topics: Topics) -> None:
        self.lockstep = lockstep
        self.finished = False
        params = config.predictor
        if params.features.method != method:
            params = replace(params, features=replace(params.features, method=method))
        self.method = method
        self.dt_s = config.arm.dt_s
        self.predictor = LearnedSmithPredictor(params, n_servos=6, delay_ticks=config.arm.delay_ticks, dt_s=self.dt_s)
        self.u_init = np.full(6, config.arm.initial_command_rad)
        _warm_up(params, config)
        self.predictor.reset(self.u_init)
        self.observer = VelocityObserver(config.observer, self.dt_s)
        self._observer_ready = False
        self._lock = threading.Lock()
        self._pairs: queue.Queue[TrainingPair | None] = queue.Queue()
        self._worker: threading.Thread | None = None
        if not lockstep:
            self._worker = threading.Thread(target=self._train_forever, name="krlst-train", daemon=True)
            self._worker.start()
        self.decode = msg.DecodeCounter()
        self._poses = bus.queue(topics.pose, 4096)
        self._applied = bus.queue(topics.servo_applied, 4096)
        self._correction_pub = bus.publisher(topics.correction, express=True)
        self._stats_pub = bus.publisher(topics.predictor_stats)
        self._applied_by_tick: dict[int, np.ndarray] = {}
        self._pending: list[msg.Pose] = []
        self._pending_since_s = 0.0
        self._last_tick = -1
        self._last_answer: bytes | None = None
        self.last_trained_tick = -1
        self.answered = 0
        self.applied_late = 0
        self.rejected_inputs = 0
        self.unhealthy = 0

    # -- loop
    def poll(self, now_s: float) -> bool:
        busy = False
        for _key, payload in self._applied.drain():
            m = self.decode.decode(payload, msg.ServoApplied)
            if m is not None:
                self._applied_by_tick[m.tick] = m.goal_rad
                busy = True
        if len(self._applied_by_tick) > 64:  # bounded memory: keep the newest
            for t in sorted(self._applied_by_tick)[:-32]:
                del self._applied_by_tick[t]
        for _key, payload in self._poses.drain():
            m = self.decode.decode(payload, msg.Pose)
            if m is None:
                continue
            busy = True
            if m.tick <= self._last_tick:
                if m.tick == self._last_tick and self._last_answer is not None:
                    self._correction_pub.put(self._last_answer)  # a re-sent pose: answer again
                continue
            if not self._pending:
                self._pending_since_s = now_s
            self._pending.append(m)
        while self._pending:
            pose = self._pending[0]
            u_prev = self._applied_for(pose.tick, now_s)
            if u_prev is None:
                break  # lockstep: wait for u_{k-1}
            self._pending.pop(0)
            self._pending_since_s = now_s
            self._answer(pose, u_prev)
            busy = True
        return busy

    def _applied_for(self, k: int, now_s: float) -> np.ndarray | None:
        if k == 0:
            return self.u_init
        u = self._applied_by_tick.get(k - 1)
        if u is not None:
            return u
        if self.lockstep and now_s - self._pending_since_s < APPLIED_WAIT_S:
            return None
        self.applied_late += 1
        older = [t for t in self._applied_by_tick if t < k]
        return self._applied_by_tick[max(older)] if older else self.u_init

    def _answer(self, pose: msg.Pose, u_prev: np.ndarray) -> None:
        k = pose.tick
        x = pose.to_vector()
        if not self._observer_ready:
            self.observer.reset(x)
            self._observer_ready = True
        xdot = self.observer.step(x)
        try:
            with self._lock:
                z, pair = self.predictor.prepare(k, x, xdot, u_prev)
                pred = self.predictor.infer(k, z)
        except InputError as exc:
            self.rejected_inputs += 1
            log.warning("predictor: tick %d rejected: %s", k, exc)
            return
        healthy = bool(np.all(np.isfinite(pred.correction)) and np.all(np.isfinite(pred.variance)))
        if not healthy:
            self.unhealthy += 1
            pred = Prediction(k, np.zeros(6), np.full(6, 1.0), trained=False)
        payload = msg.encode(msg.Correction(k, time.time_ns(), pred.correction, pred.variance, healthy))
        self._correction_pub.put(payload)
        self._last_answer = payload
        self._last_tick = k
        self.answered += 1
        if pair is not None:
            if self.lockstep:
                self._learn(pair)
            else:
                self._pairs.put(pair)
        if k % STATS_EVERY == 0:
            self._publish_stats(k, pred)

    def _learn(self, pair: TrainingPair) -> None:
        with self._lock:
            self.predictor.learn(pair)
        self.last_trained_tick = pair.tick

    def _train_forever(self) -> None:
        while True:
            pair = self._pairs.get()
            if pair is None:
                return
            try:
                self._learn(pair)
            except InputError as exc:  # a pair that does not fit is dropped and counted
                self.rejected_inputs += 1
                log.warning("predictor: training pair of tick %d rejected: %s", pair.tick, exc)

    def _publish_stats(self, k: int, pred: Prediction) -> None:
        lag = k - self.last_trained_tick if self.last_trained_tick >= 0 else 0
        stats = msg.PredictorStats(
            k, time.time_ns(), self.predictor.model.dictionary_size, max(lag, 0),
            float(np.mean(pred.variance)), self.predictor.updates, self.rejected_inputs,
        )
        self._stats_pub.put(msg.encode(stats))

    def status(self) -> dict[str, Any]:
        return {
            "service": self.name,
            "method": self.method,
            "lockstep": self.lockstep,
            "answered": self.answered,
            "last_tick": self._last_tick,
            "last_trained_tick": self.last_trained_tick,
            "dictionary_size": self.predictor.model.dictionary_size,
            "applied_late": self.applied_late,
            "rejected_inputs": self.rejected_inputs,
            "unhealthy": self.unhealthy,
            "rejected_messages": self.decode.rejected,
        }

    def close(self) -> None:
        if self._worker is not None:
            self._pairs.put(None)
            self._worker.join(timeout=2.0)


def add_predictor_arguments(parser: argparse.ArgumentParser) -> None:
    add_service_arguments(parser)
    parser.add_argument("--method", default="ldn3", help="ldn3, hist3 or hist7")


def predictor(args: argparse.Namespace) -> int:
    config = load_experiment_config(args.config, args.overrides)
    topics = Topics(args.robot)
    stop = threading.Event()
    install_stop_signals(stop)
    serve(
        lambda bus: PredictorService(bus, config, method=args.method, lockstep=args.lockstep, topics=topics),
        bus_config=bus_config_from_args(args),
        robot=args.robot,
        stop=stop,
    )
    return 0
