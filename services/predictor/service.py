"""``softsmith predictor``: answers each pose with the learned Smith correction for that tick.

Per pose x_k (``tracker/pose``): take the applied command u_{k-1} (``servos/applied`` of tick k-1; u_init
before the first), xdot_hat_k = observer.step(x_k), z_k and the training pair of tick k
(``LearnedSmithPredictor.prepare``), y_hat_k = infer(z_k) -> ``predictor/correction`` of tick k. Then the
pair is learned: in lockstep right away (so a distributed run equals the in-process one exactly), in
real time by a worker thread (inference stays on the hot path; a lock serialises the two, since KRLST
shares scratch buffers), :data:`TRAIN_AFTER_S` after the correction went out, once the hop it started is over.
``predictor/stats`` every ``STATS_EVERY`` ticks: dictionary size, training lag
(ticks between the newest pose and the newest learned pair), mean predictive variance, counters.

In real time the applied command of tick k-1 may not be in yet when x_k arrives: the newest applied
command older than k is used instead and counted (``applied_late``). The applied stream does not wake
the loop (``Bus.queue(..., wake=False)``): it is drained when a pose arrives (the sim publishes u_{k-1}
just before x_k on the same connection, so it is normally there already); a pose still waiting for it
in lockstep re-polls every ``APPLIED_POLL_S``. That saves one loop wake-up per tick on the lockstep
chain. A pose seen twice (the lockstep sim re-sends when it hears nothing) gets its correction again,
unchanged.

Fault tolerance:

- bad inputs (NaN/Inf poses never decode; a pose or command the predictor rejects) are counted and skipped;
  a non-finite or exploding prediction (normalised |mean| above ``max_abs_normalised``) is answered with
  ``healthy=False`` and a zero correction, so the controller falls back for that tick;
- a diverged model (``KRLST.healthy()`` false after an update, or an exploding prediction) is emptied and
  relearned from the next pair (:meth:`LearnedSmithPredictor.relearn`), counted in ``relearns`` (status);
- bounded memory: the model has a fixed budget, the buffers keep the newest ticks, the training queue
  holds at most ``max_queued_pairs`` (the oldest is dropped and counted when the worker falls behind);
- ``--snapshot PATH``: the learned state is written to PATH atomically every ``snapshot_every_s`` (when it
  changed) and at exit; a predictor started with an existing PATH resumes from it (same config only),
  so a restarted predictor corrects at once instead of learning from zero.
"""

from __future__ import annotations

import argparse
import logging
import math
import queue
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from common import config as cfg
from common import messages as msg
from common.bus import Bus
from common.errors import ConfigError, InputError, RecordingError
from common.service import CountingPublisher, Service, add_service_arguments, serve_args
from common.tick_join import TickJoin
from common.topics import Topics
from core.predict.smith import Prediction, TrainingPair
from core.run.config import RunConfig
from core.run.flags import add_run_flags, load_run_and_table
from core.run.parts import initial_command_rad, make_observer, make_predictor, warm_up_predictor
from services.predictor.snapshot import capture, resume_from, save_snapshot

log = logging.getLogger("softsmith.predictor")

STATS_EVERY = 25
APPLIED_WAIT_S = 2.0  # lockstep: how long to wait for u_{k-1} before using the newest one
APPLIED_POLL_S = 0.0002  # lockstep: how often a pose waiting for u_{k-1} looks again
#: real time: a pair is learned this long after its correction went out, not at once. Meanwhile the correction
#: travels and the controller computes and publishes the command (about a millisecond); a training step then
#: would take a core from that hop (``python -m bench hop``: a third of the steps were still running when the
#: command went out). It still ends long before the next pose, 20 ms later, so the next inference uses it.
TRAIN_AFTER_S = 0.004


@dataclass(frozen=True)
class PredictorServiceParams:
    """``[predictor_service]``: health and snapshot settings of the predictor service.

    ``max_abs_normalised``: a prediction whose normalised mean (y_hat / target_scale, order 1 by
    construction) exceeds this in any component is "exploding" (50 = 25 cm of tip motion in 0.14 s with
    the default scales). ``snapshot_every_s``: how often the learned state is written (with
    ``--snapshot``). ``max_queued_pairs``: bound of the real-time training queue.
    """

    max_abs_normalised: float = 50.0
    snapshot_every_s: float = 2.0
    max_queued_pairs: int = 256

    def __post_init__(self) -> None:
        cfg.check_positive("predictor_service", self, ("max_abs_normalised", "snapshot_every_s"))
        cfg.check_count("predictor_service", self, ("max_queued_pairs",))


def require_learned_method(config: RunConfig) -> None:
    """ConfigError unless the run has a learned predictor (``--method baseline`` runs without one)."""
    if not config.predictor.enabled:
        raise ConfigError("the predictor service needs a learned method (--method ldn3, hist3 or hist7); "
                          "the config says predictor.enabled = false")


class PredictorService(Service):
    name = "predictor"
    poll_on_arrival = True  # passes run on Zenoh's receive thread (docs/architecture.md, "Concurrency")

    def __init__(
        self,
        bus: Bus,
        config: RunConfig,
        *,
        lockstep: bool,
        topics: Topics,
        params: PredictorServiceParams | None = None,
        snapshot_path: str | Path | None = None,
    ) -> None:
        require_learned_method(config)
        predictor = make_predictor(config)
        assert predictor is not None
        self.predictor = predictor
        self.lockstep = lockstep
        self.service_params = params if params is not None else PredictorServiceParams()
        self.method = config.predictor.features.method
        self.dt_s = config.arm.dt_s
        self.u_init = initial_command_rad(config)
        warm_up_predictor(config)
        self.snapshot_path = Path(snapshot_path) if snapshot_path else None
        self.snapshot_loaded: dict[str, Any] | None = None
        self.snapshot_error = ""
        self.snapshots_written = 0
        self.snapshot_write_errors = 0
        self._snapshot_updates = -1  # predictor.updates at the last snapshot
        self._last_snapshot_s = time.monotonic()
        if self.snapshot_path is not None and self.snapshot_path.exists():
            self._resume()
        self.observer = make_observer(config)
        self._observer_ready = False
        self._lock = threading.Lock()
        self._pairs: queue.Queue[tuple[float, TrainingPair] | None] = queue.Queue(
            maxsize=self.service_params.max_queued_pairs)
        self.pairs_dropped = 0
        self.relearns = 0
        self.decode = msg.DecodeCounter()
        self._poses = bus.queue(topics.pose, 4096)
        self._applied = bus.queue(topics.servo_applied, 4096, wake=False)
        self._correction_pub = CountingPublisher(bus.publisher(topics.correction, express=True))
        self._stats_pub = CountingPublisher(bus.publisher(topics.predictor_stats))
        # poses of tick k joined with the applied command of tick k-1
        self.join: TickJoin[np.ndarray] = TickJoin()
        self.last_trained_tick = -1
        self.answered = 0
        self.applied_late = 0
        self.rejected_inputs = 0
        self.unhealthy = 0
        self._worker: threading.Thread | None = None
        if not lockstep:
            self._worker = threading.Thread(target=self._train_forever, name="krlst-train", daemon=True)
            self._worker.start()

    def _resume(self) -> None:
        """Start from the snapshot at ``snapshot_path``; a bad or foreign one is logged and ignored."""
        assert self.snapshot_path is not None
        try:
            self.snapshot_loaded = resume_from(self.snapshot_path, self.predictor)
        except (RecordingError, ConfigError) as exc:
            self.snapshot_error = str(exc)
            log.warning("predictor: not resuming from %s (starting from zero): %s", self.snapshot_path, exc)
            return
        self._snapshot_updates = self.predictor.updates
        log.info("predictor: resumed from %s (%d bases, %d updates)", self.snapshot_path,
                 self.snapshot_loaded["dictionary_size"], self.snapshot_loaded["updates"])

    # -- loop
    def poll(self, now_s: float) -> bool:
        busy = False
        for _key, payload in self._applied.drain():
            m = self.decode.decode(payload, msg.ServoApplied)
            if m is not None:
                self.join.add_partner(m.tick, m.goal_rad)
                busy = True
        for _key, payload in self._poses.drain():
            m = self.decode.decode(payload, msg.Pose)
            if m is None:
                continue
            busy = True
            if self.join.offer(m, now_s) == "resent":
                self._correction_pub.put(self.join.last_answer)  # a re-sent pose: answer again
        for pose, u_prev in self.join.ready(now_s, self._applied_for):
            self._answer(pose, u_prev)
            busy = True
        return busy

    def _applied_for(self, k: int, waited_s: float) -> np.ndarray | None:
        """u_{k-1} for the pose of tick k; in lockstep None (wait) until it is in or the wait ran out."""
        if k == 0:
            return self.u_init
        applied = self.join.partners
        u = applied.get(k - 1)
        if u is not None:
            return u
        if self.lockstep and waited_s < APPLIED_WAIT_S:
            return None
        self.applied_late += 1
        older = [t for t in applied if t < k]
        return applied[max(older)] if older else self.u_init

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
                bound = self.service_params.max_abs_normalised
                healthy = not self.predictor.diverged(pred, max_abs_normalised=bound)
                if not healthy:
                    self._relearn(f"tick {k}: prediction not finite or beyond the bound")
        except InputError as exc:
            self.rejected_inputs += 1
            log.warning("predictor: tick %d rejected: %s", k, exc)
            return
        if not healthy:
            self.unhealthy += 1
            pred = Prediction(k, np.zeros(6), np.full(6, 1.0), trained=False)
        payload = msg.encode(msg.Correction(k, time.time_ns(), delta_pose=pred.correction, variance=pred.variance,
                                            healthy=healthy))
        self._correction_pub.put(payload)
        self.join.answered(k, payload)
        self.answered += 1
        if pair is not None:
            if self.lockstep:
                self._learn_or_count(pair)
                self._maybe_snapshot(time.monotonic())
            else:
                self._enqueue(pair)
        if k % STATS_EVERY == 0:
            self._publish_stats(k, pred)

    def _enqueue(self, pair: TrainingPair | None) -> None:
        """Hand a pair (and when it was answered) to the worker; when it is behind by ``max_queued_pairs``, drop
        the oldest."""
        item = None if pair is None else (time.monotonic(), pair)
        while True:
            try:
                self._pairs.put_nowait(item)
                return
            except queue.Full:
                try:
                    self._pairs.get_nowait()
                    self.pairs_dropped += 1
                except queue.Empty:
                    pass

    def _relearn(self, why: str) -> None:
        """Called under the lock: empty the diverged model; it relearns from the next pair."""
        self.predictor.relearn()
        self.relearns += 1
        log.warning("predictor: model diverged (%s): emptied, relearning (%d so far)", why, self.relearns)

    def _learn(self, pair: TrainingPair) -> None:
        with self._lock:
            self.predictor.learn(pair)
            if self.predictor.diverged():
                self._relearn(f"after the update of tick {pair.tick}")
        self.last_trained_tick = pair.tick

    def _learn_or_count(self, pair: TrainingPair) -> None:
        try:
            self._learn(pair)
        except InputError as exc:  # a pair that does not fit is dropped and counted
            self.rejected_inputs += 1
            log.warning("predictor: training pair of tick %d rejected: %s", pair.tick, exc)

    def _train_forever(self) -> None:
        while True:
            item = self._pairs.get()
            if item is None:
                return
            answered_s, pair = item
            # the hop this correction started (controller -> command) is still going: leave it the cores
            time.sleep(max(0.0, answered_s + TRAIN_AFTER_S - time.monotonic()))
            self._learn_or_count(pair)
            self._maybe_snapshot(time.monotonic())

    def _maybe_snapshot(self, now_s: float, *, force: bool = False) -> None:
        """Write the snapshot if one is configured, the state changed and ``snapshot_every_s`` passed.

        The state is copied under the lock (about 0.1 ms); the file is written outside it, on the
        training thread in real time (never on the answering path)."""
        if self.snapshot_path is None or self.predictor.updates == self._snapshot_updates:
            return
        if not force and now_s - self._last_snapshot_s < self.service_params.snapshot_every_s:
            return
        with self._lock:
            state = capture(self.predictor)
        self._last_snapshot_s = now_s
        try:
            save_snapshot(self.snapshot_path, state)
        except OSError as exc:
            self.snapshot_write_errors += 1
            log.warning("predictor: snapshot not written to %s: %s", self.snapshot_path, exc)
            return
        self._snapshot_updates = state["updates"]
        self.snapshots_written += 1

    def _publish_stats(self, k: int, pred: Prediction) -> None:
        lag = k - self.last_trained_tick if self.last_trained_tick >= 0 else 0
        stats = msg.PredictorStats(
            k, time.time_ns(), dictionary_size=self.predictor.model.dictionary_size,
            training_lag_ticks=max(lag, 0), mean_variance=float(np.mean(pred.variance)),
            updates=self.predictor.updates, rejected=self.rejected_inputs, relearns=self.relearns,
        )
        self._stats_pub.put(msg.encode(stats))

    def idle_wait_s(self, now_s: float) -> float:
        """Idle sleep (``common.service.serve``): in lockstep, a pending pose polls for u_{k-1} (which
        wakes nothing) until the end of its wait; otherwise until something arrives (the worker thread
        trains on its own)."""
        deadline_s = self.join.deadline_s(APPLIED_WAIT_S)
        if deadline_s is not None and self.lockstep:
            return min(APPLIED_POLL_S, deadline_s - now_s)
        return math.inf

    def status(self) -> dict[str, Any]:
        return {
            "service": self.name,
            "method": self.method,
            "horizon_ticks": self.predictor.horizon_ticks,
            "lockstep": self.lockstep,
            "answered": self.answered,
            "last_tick": self.join.last_tick,
            "last_trained_tick": self.last_trained_tick,
            "dictionary_size": self.predictor.model.dictionary_size,
            "applied_late": self.applied_late,
            "rejected_inputs": self.rejected_inputs,
            "unhealthy": self.unhealthy,
            "relearns": self.relearns,
            "updates": self.predictor.updates,
            "pairs_dropped": self.pairs_dropped,
            "rejected_messages": self.decode.rejected,
            "snapshot": {
                "path": None if self.snapshot_path is None else str(self.snapshot_path),
                "loaded": self.snapshot_loaded,
                "load_error": self.snapshot_error,
                "written": self.snapshots_written,
                "write_errors": self.snapshot_write_errors,
            },
            "published": {p.key: p.count for p in (self._correction_pub, self._stats_pub)},
        }

    def close(self) -> None:
        if self._worker is not None:
            self._enqueue(None)  # the worker's stop sign
            self._worker.join(timeout=2.0)
        self._maybe_snapshot(time.monotonic(), force=True)


def add_predictor_arguments(parser: argparse.ArgumentParser) -> None:
    add_service_arguments(parser)
    add_run_flags(parser, ("method", "horizon"))
    parser.add_argument("--snapshot", default=None, metavar="PATH",
                        help="resume from this snapshot if it exists, and keep writing the learned "
                        "state to it")


def predictor(args: argparse.Namespace) -> int:
    config, params = load_run_and_table(args, "predictor_service", PredictorServiceParams)
    require_learned_method(config)  # before anything connects
    topics = Topics(args.robot)
    return serve_args(
        args,
        lambda bus: PredictorService(bus, config, lockstep=args.lockstep, topics=topics, params=params,
                                     snapshot_path=args.snapshot),
    )
