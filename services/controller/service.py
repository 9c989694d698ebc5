"""``softsmith controller``: the STSMC + input estimator on the bus, acting on the predicted pose.

Per pose x_k (``tracker/pose``): wait a bounded time for the predictor's correction of tick k
(``predictor/correction``), compute u_k = Controller.step(k, x_k, y_hat_k), publish ``servos/command``
(express) and ``controller/state`` (reference, error, predicted pose, mode).

Which correction (``mode`` in the state); every mode but ``fresh`` and ``stale`` is the baseline law for
that tick (y_hat_k = 0):

- ``fresh``: the correction of tick k arrived in time, marked healthy, finite and (gate on) certain;
- ``stale``: it did not arrive in time: the newest usable correction no older than ``stale_ticks``;
- ``none``: nothing usable arrived - the predictor is late, or absent (its liveliness token is gone:
  then the controller does not wait at all, so a dead predictor costs no latency);
- ``unhealthy``: the correction of tick k says ``healthy=False`` (or is not finite);
- ``uncertain``: the variance gate is on and the predictive standard deviation of tick k exceeds
  ``max_position_std_m`` (any position component) or ``max_rotation_std_rad`` (any rotation one);
- ``baseline``: the run has no predictor.

The wait is ``correction_wait_s`` in real time (the predictor answers in well under a millisecond on
loopback) and ``LOCKSTEP_WAIT_S`` in lockstep, where it only guards against a dead predictor.
The reference is the configured trajectory centred on the first pose, or (``--external-reference``)
the ``controller/reference`` stream (:class:`~core.control.trajectories.StreamedReference`; ``softsmith
reference`` publishes one): each sample of tick j is the reference of time j dt, extrapolated with its rate
until ``reference_stale_after_s`` old and then held (the arm stops where the guide left it) until a newer one
arrives. A sample that came before the first pose is kept and applied with it. A sample that is not a valid
message (NaN/Inf, wrong shape), lies farther than ``reference_max_offset_m`` from the first pose (the
workspace centre, where a run starts) or is older than the newest is refused: counted by reason in the
status (``reference.rejected``), one log line for the first of a run of refusals; the last good reference
stays. Going stale and coming back are logged too (one line each) and counted (``reference.stale_events``).
A controller restarted mid-run (by ``softsmith up``) is given the run's first pose x_0 (``--run-origin``): it
builds the run's controller from x_0 - the trajectory centred there, the rest-rate bias of the run's start -
and takes over from the goal the servos hold, as after a stale tracker; centred on its own first pose the
circle would be off by wherever the arm was.

The status counts the ticks that got no command (``unanswered``: the ticks between two commanded ones - a pose
replaced by a newer one while it waited, lost, or never published - with the newest ranges).

Tracker watchdog (real time): with no valid pose for ``tracker_timeout_s`` the tracker is *stale*: the
controller commands nothing (so the servos' own watchdog holds and then parks them), reports
``tracker: "stale"`` in its status, counts the event and publishes one ``controller/state`` of its last
tick with mode ``tracker_stale``. When poses come back it resumes by itself: the STSMC integral is
cleared and the previous command u_{k-1} is re-initialised to the goal the servos hold now (the newest
``servos/applied``), so the error integrated while blind does not kick the arm. A pose with
``valid=False`` (the tracker flagged it) is never acted on. After the run's ``RunControl("stop")``
silence is expected and not watched.
"""

from __future__ import annotations

import argparse
import collections
import logging
import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from common import config as cfg
from common import messages as msg
from common.bus import Bus
from common.errors import ConfigError, InputError
from common.service import CountingPublisher, Service, add_service_arguments, serve_args
from common.tick_join import BUFFER_TICKS, TickJoin
from common.topics import Topics
from core.control.controller import Controller
from core.control.sindy import SindyModel
from core.control.trajectories import ReferenceRejected, StreamedReference
from core.run.config import RunConfig, gain_of
from core.run.flags import add_run_flags, load_run_and_table
from core.run.parts import initial_command_rad, load_model, make_controller

log = logging.getLogger("softsmith.controller")

CORRECTION_WAIT_S = 0.008
LOCKSTEP_WAIT_S = 2.0
STALE_TICKS = 3
#: how many of the newest ranges of unanswered ticks the status lists (all are counted)
UNANSWERED_RANGES = 64
MODES = ("fresh", "stale", "none", "unhealthy", "uncertain", "baseline")


@dataclass(frozen=True)
class ControllerServiceParams:
    """``[controller_service]``: fallback and watchdog settings of the controller service.

    ``correction_wait_s``: real-time wait for the correction of tick k; ``stale_ticks``: how old a
    correction may be to stand in for a late one. ``variance_gate``: refuse corrections whose predictive
    standard deviation exceeds ``max_position_std_m`` / ``max_rotation_std_rad`` in any component.
    Off by default: on normal runs the predictive standard deviation varies little within a run and
    correlates only weakly with the actual error, so a gate tight enough to act on a normal run would throw
    good corrections away; the default bounds (about 3x the largest values of normal runs) only catch a
    model whose uncertainty has blown up. ``tracker_timeout_s``: no valid
    pose for this long (real time) = the tracker is stale.

    ``external_reference``: follow the ``controller/reference`` stream instead of the configured trajectory
    (``--external-reference`` is an alias). A sample older than ``reference_stale_after_s`` (run time,
    ticks x dt) is stale and its pose held; samples farther than ``reference_max_offset_m`` from the run's
    first pose - or whose rate would carry them there before they go stale - are refused. The default 0.1 m is
    twice the paper's 5 cm circle; the simulated arm's servo limits allow about that much.
    """

    correction_wait_s: float = CORRECTION_WAIT_S
    stale_ticks: int = STALE_TICKS
    variance_gate: bool = False
    max_position_std_m: float = 0.015
    max_rotation_std_rad: float = 0.1
    tracker_timeout_s: float = 0.1
    external_reference: bool = False
    reference_stale_after_s: float = 0.2
    reference_max_offset_m: float = 0.1

    def __post_init__(self) -> None:
        cfg.check_positive("controller_service", self,
                           ("correction_wait_s", "max_position_std_m", "max_rotation_std_rad", "tracker_timeout_s",
                            "reference_stale_after_s", "reference_max_offset_m"))
        cfg.check_count("controller_service", self, ("stale_ticks",), minimum=0)
        if not self.stale_ticks < BUFFER_TICKS // 2:
            raise ConfigError(f"controller_service.stale_ticks must be < {BUFFER_TICKS // 2}")


class ControllerService(Service):
    name = "controller"
    poll_on_arrival = True  # passes run on Zenoh's receive thread (docs/architecture.md, "Concurrency")

    def __init__(
        self,
        bus: Bus,
        config: RunConfig,
        *,
        lockstep: bool,
        topics: Topics,
        external_reference: bool | None = None,
        model: SindyModel | None = None,
        params: ControllerServiceParams | None = None,
        run_origin: np.ndarray | None = None,
    ) -> None:
        self.config = config
        self.run_origin = None if run_origin is None else np.asarray(run_origin, dtype=np.float64)
        self.service_params = params if params is not None else ControllerServiceParams()
        self.gain = gain_of(config)
        self.lockstep = lockstep
        self.use_predictor = config.predictor.enabled
        # None: the config's controller_service.external_reference
        self.external_reference = (self.service_params.external_reference if external_reference is None
                                   else external_reference)
        self.dt_s = config.arm.dt_s
        self.model = model or load_model(config)
        self.u_init = initial_command_rad(config)
        self.controller: Controller | None = None  # built on the first pose (the trajectory is centred on it)
        self.reference: StreamedReference | None = None
        self.decode = msg.DecodeCounter()
        self._bus = bus
        self._predictor_alive_key = topics.alive("predictor")
        # In lockstep with a predictor every pose waits for its correction anyway: the pose wakes nothing
        # and is taken in the pass the correction wakes (one pass per tick instead of two, on a chain
        # where the two cores are the limit). In real time the pose must wake the loop: its arrival
        # starts the bounded wait for the correction.
        self._poses = bus.queue(topics.pose, 4096, wake=not (lockstep and self.use_predictor))
        self._corrections = bus.queue(topics.correction, 4096)
        self._references = bus.queue(topics.reference, 256)
        self._applied = bus.latest(topics.servo_applied, wake=False)  # read on resume only: wakes nothing
        self._run_control = bus.queue(topics.run_control, 64)
        self.run_over = False  # after the sim's RunControl("stop") silence is expected, not a fault
        self._command_pub = CountingPublisher(bus.publisher(topics.servo_command, express=True))
        self._state_pub = CountingPublisher(bus.publisher(topics.controller_state))
        if self.use_predictor:
            bus.wait_alive([self._predictor_alive_key], 0.0)  # declares the liveliness watch now
        # poses of tick k joined with the corrections of tick k; in real time only the newest pose counts
        self.join: TickJoin[msg.Correction] = TickJoin(newest_only=not lockstep)
        self._last_state: msg.ControllerState | None = None
        self._applied_goal: np.ndarray | None = None
        self._last_pose_s: float | None = None
        self.tracker_stale = False
        self.tracker_stale_events = 0
        self._resume = False
        self.modes: dict[str, int] = dict.fromkeys(MODES, 0)
        self.fallback_absent = 0  # 'none' ticks with no predictor alive (the others: it was late)
        # ticks between two commands that got none (their pose replaced by a newer one, lost, or never published)
        self.unanswered_ticks = 0
        self.unanswered_ranges: collections.deque[tuple[int, int]] = collections.deque(maxlen=UNANSWERED_RANGES)
        self.rejected_inputs = 0
        self.invalid_poses = 0
        self._pending_reference: msg.Reference | None = None  # the newest sample before the first pose
        self.reference_accepted = 0
        self.reference_rejected: dict[str, int] = {}
        self.reference_stale_events = 0
        self._refusing_references = False  # in a run of refusals: logged once
        self._reference_stale = False  # the state last seen, to log its changes

    def poll(self, now_s: float) -> bool:
        busy = False
        for _key, payload in self._corrections.drain():
            m = self.decode.decode(payload, msg.Correction)
            if m is not None:
                self.join.add_partner(m.tick, m)
                busy = True
        for _key, payload in self._references.drain():
            self._take_reference(payload)
        for _key, payload in self._run_control.drain():
            m = self.decode.decode(payload, msg.RunControl)
            if m is not None:
                self.run_over = m.command == "stop"
        applied = self._applied.take()
        if applied is not None:
            m = self.decode.decode(applied, msg.ServoApplied)
            if m is not None:
                self._applied_goal = m.goal_rad
        for _key, payload in self._poses.drain():
            m = self.decode.decode(payload, msg.Pose)
            if m is None:
                continue
            busy = True
            if not m.valid:
                self.invalid_poses += 1  # flagged by the tracker: not a pose to act on
                continue
            offered = self.join.offer(m, now_s)
            if offered == "resent":
                self._command_pub.put(self.join.last_answer)  # a re-sent pose: command again
            elif offered == "new":
                self._last_pose_s = now_s
                if self.tracker_stale:
                    self._tracker_back(m.tick)
        for pose, (mode, correction) in self.join.ready(now_s, self._correction_for):
            self._command(pose, mode, correction)
            busy = True
        if not self.lockstep:
            self._watch_tracker(now_s)
        return busy

    # -- the correction of tick k and the fallbacks

    def _correction_for(self, k: int, waited_s: float) -> tuple[str, np.ndarray | None] | None:
        """(mode, correction) for tick k after the pose waited ``waited_s``, or None to keep waiting (see the
        module docstring)."""
        if not self.use_predictor:
            return "baseline", None
        corrections = self.join.partners
        c = corrections.get(k)
        if c is not None:
            verdict = self._judge(c)
            return (verdict, c.delta_pose) if verdict == "fresh" else (verdict, None)
        alive = self._bus.wait_alive([self._predictor_alive_key], 0.0)
        # In lockstep the wait is the only guard (services built without liveliness tokens still work).
        if (alive or self.lockstep) and waited_s < self._correction_wait_s:
            return None
        oldest = k - self.service_params.stale_ticks
        usable = [t for t, m in corrections.items() if oldest <= t < k and self._judge(m) == "fresh"]
        if usable:
            return "stale", corrections[max(usable)].delta_pose
        if not alive:
            self.fallback_absent += 1
        return "none", None

    @property
    def _correction_wait_s(self) -> float:
        """How long a pose waits for its correction (see the module docstring)."""
        return LOCKSTEP_WAIT_S if self.lockstep else self.service_params.correction_wait_s

    def _judge(self, c: msg.Correction) -> str:
        """'fresh' if the correction may be used, else why not ('unhealthy' or 'uncertain')."""
        if not c.healthy:  # (a Correction holds finite numbers only: its constructor refuses NaN and Inf)
            return "unhealthy"
        p = self.service_params
        if p.variance_gate:
            std = np.sqrt(np.maximum(c.variance, 0.0))
            if np.any(std[:3] > p.max_position_std_m) or np.any(std[3:] > p.max_rotation_std_rad):
                return "uncertain"
        return "fresh"

    # -- the external reference

    def _take_reference(self, payload: bytes) -> None:
        before = dict(self.decode.counts)
        m = self.decode.decode(payload, msg.Reference)  # counted with every other bad message too
        if m is None:
            reason = next((r for r, n in self.decode.counts.items() if n > before.get(r, 0)), "garbage")
            self._refuse_reference(reason, f"not a valid Reference message: {self.decode.last_error}")
            return
        if not self.external_reference:
            return  # someone else's stream: this controller follows its own trajectory
        if self.reference is None:  # no first pose yet: keep the newest, apply it with the first pose
            if self._pending_reference is None or m.tick >= self._pending_reference.tick:
                self._pending_reference = m
            return
        self._apply_reference(m)

    def _apply_reference(self, m: msg.Reference) -> None:
        if self.reference is None:
            return
        try:
            self.reference.update(m.tick * self.dt_s, m.pose, m.rate)
        except ReferenceRejected as exc:
            self._refuse_reference(exc.reason, f"tick {m.tick}: {exc}")
            return
        self.reference_accepted += 1
        self._refusing_references = False

    def _refuse_reference(self, reason: str, text: str) -> None:
        self.reference_rejected[reason] = self.reference_rejected.get(reason, 0) + 1
        if not self._refusing_references:
            self._refusing_references = True
            log.warning("controller: refused a reference on controller/reference (%s): %s; keeping the last good "
                        "one (further refusals are counted in the status until one is accepted)", reason, text)

    def _watch_reference(self, k: int) -> None:
        """Log and count the external reference going stale and coming back (seen at tick k)."""
        if self.reference is None:
            return
        stale = self.reference.stale and self.reference.has_sample
        if stale == self._reference_stale:
            return
        self._reference_stale = stale
        if stale:
            self.reference_stale_events += 1
            log.warning("controller: the external reference is stale at tick %d (no sample for more than %g s): "
                        "holding its last pose", k, self.service_params.reference_stale_after_s)
        else:
            log.info("controller: the external reference is back at tick %d", k)

    # -- the tracker watchdog

    def _watch_tracker(self, now_s: float) -> None:
        if self.tracker_stale or self._last_pose_s is None or self.run_over:
            return
        silence_s = now_s - self._last_pose_s
        if silence_s <= self.service_params.tracker_timeout_s:
            return
        self.tracker_stale = True
        self.tracker_stale_events += 1
        self.join.clear()
        log.warning("controller: no valid pose for %.3f s: tracker stale, commanding nothing", silence_s)
        if self._last_state is not None:
            s = self._last_state
            state = msg.ControllerState(s.tick, time.time_ns(), reference=s.reference, error=s.error,
                                        predicted_pose=s.predicted_pose, mode="tracker_stale")
            self._state_pub.put(msg.encode(state))

    def _tracker_back(self, k: int) -> None:
        self.tracker_stale = False
        self._resume = True
        log.info("controller: poses are back (tick %d): resuming", k)

    def _resume_from_hold(self) -> None:
        """Clear the STSMC integral and restart from the goal the servos hold (the newest applied)."""
        assert self.controller is not None
        # the run's start stays the reference for what does not depend on where the servos are now: the
        # rest-rate bias, and the estimator's centre (its null-space pull and, frozen, its Jacobian). Moved to
        # the held goal, the centre took the baseline from 10.7 to 51.7 mm RMS after a resume at tick 320 of
        # 25 s in process (seed 4, medium gain; 10.5 mm without a resume).
        bias = self.controller.rate_bias
        centre = self.controller.estimator.centre_rad.copy()
        held = self._applied_goal if self._applied_goal is not None else self.controller.u_rad
        self.controller.reset(held)
        self.controller.set_estimator_centre(centre)
        self.controller.rate_bias = bias
        self._resume = False

    # -- one command

    def _command(self, pose: msg.Pose, mode: str, correction: np.ndarray | None) -> None:
        k = pose.tick
        x = pose.to_vector()
        if self.controller is None:
            if self.external_reference:
                p = self.service_params
                self.reference = StreamedReference(x, stale_after_s=p.reference_stale_after_s,
                                                   max_offset_m=p.reference_max_offset_m)
                if self._pending_reference is not None:
                    self._apply_reference(self._pending_reference)
                    self._pending_reference = None
            # a controller (re)started mid-run takes over from the goal the servos hold
            held = self._applied_goal if k > 0 else None
            if self.run_origin is not None and self.reference is None:
                # the run's controller as it was built at x_0, resumed from the held goal (module docstring)
                self.controller = make_controller(self.config, self.run_origin, model=self.model)
                self._resume = k > 0
            else:
                self.controller = make_controller(self.config, x, model=self.model, held_rad=held,
                                                  reference=self.reference)
                self._resume = False
        if self._resume:
            self._resume_from_hold()
        try:
            out = self.controller.step(k, x, correction)
        except InputError as exc:
            self.rejected_inputs += 1
            log.warning("controller: tick %d rejected: %s", k, exc)
            return
        self._watch_reference(k)
        stamp = time.time_ns()
        payload = msg.encode(msg.ServoCommand(k, stamp, goal_rad=out.command_rad))
        self._command_pub.put(payload)
        if self.join.last_tick >= 0 and k > self.join.last_tick + 1:  # poses of the ticks between: not answered
            self.unanswered_ticks += k - self.join.last_tick - 1
            self.unanswered_ranges.append((self.join.last_tick + 1, k - 1))
        self.join.answered(k, payload)
        self.modes[mode] += 1
        state = msg.ControllerState(k, stamp, reference=out.reference, error=out.error,
                                    predicted_pose=out.predicted_pose, mode=mode)
        self._state_pub.put(msg.encode(state))
        self._last_state = state

    def idle_wait_s(self, now_s: float) -> float:
        """Idle sleep (``common.service.serve``): to the end of the wait for a pending pose's correction,
        else to the tracker watchdog's deadline (an arriving sample wakes the loop at once)."""
        deadline_s = self.join.deadline_s(self._correction_wait_s)
        if deadline_s is not None and self.use_predictor:
            return deadline_s - now_s
        if self.lockstep or self._last_pose_s is None or self.tracker_stale or self.run_over:
            return math.inf
        return self._last_pose_s + self.service_params.tracker_timeout_s - now_s

    def status(self) -> dict[str, Any]:
        return {
            "service": self.name,
            "gain": self.gain,
            "lockstep": self.lockstep,
            "use_predictor": self.use_predictor,
            "last_tick": self.join.last_tick,
            "unanswered": {"ticks": self.unanswered_ticks, "ranges": [list(r) for r in self.unanswered_ranges]},
            "modes": dict(self.modes),
            "fallback_absent": self.fallback_absent,
            "tracker": "stale" if self.tracker_stale else "ok",
            "tracker_stale_events": self.tracker_stale_events,
            "invalid_poses": self.invalid_poses,
            "rejected_inputs": self.rejected_inputs,
            "rejected_messages": self.decode.rejected,
            "published": {p.key: p.count for p in (self._command_pub, self._state_pub)},
            "reference": self._reference_status(),
        }

    def _reference_status(self) -> dict[str, Any]:
        if not self.external_reference:
            return {"source": "trajectory", "name": self.config.trajectory.name}
        if self.reference is None or not self.reference.has_sample:
            state = "none"  # holding the first pose
        else:
            state = "stale" if self.reference.stale else "live"
        return {"source": "external", "state": state, "accepted": self.reference_accepted,
                "rejected": dict(self.reference_rejected), "stale_events": self.reference_stale_events}

def add_controller_arguments(parser: argparse.ArgumentParser) -> None:
    add_service_arguments(parser)
    add_run_flags(parser, ("method", "gain"))
    parser.add_argument("--external-reference", action="store_true",
                        help="follow the controller/reference stream instead of the configured trajectory; "
                        "alias of controller_service.external_reference = true")
    parser.add_argument("--run-origin", type=_pose_argument, default=None, metavar="JSON",
                        help="the run's first pose x_0 as a JSON list of 6 numbers (position m, rotation vector "
                        "rad): a controller restarted mid-run builds the run's trajectory from it")


def _pose_argument(text: str) -> np.ndarray:
    import json

    try:
        x = np.array(json.loads(text), dtype=np.float64)
    except (ValueError, TypeError) as exc:
        raise argparse.ArgumentTypeError(f"not a JSON list of 6 numbers: {text!r}") from exc
    if x.shape != (6,) or not np.all(np.isfinite(x)):
        raise argparse.ArgumentTypeError(f"expected 6 finite numbers, got {text!r}")
    return x


def controller(args: argparse.Namespace) -> int:
    config, params = load_run_and_table(args, "controller_service", ControllerServiceParams)
    topics = Topics(args.robot)
    return serve_args(
        args,
        lambda bus: ControllerService(bus, config, lockstep=args.lockstep, topics=topics,
                                      external_reference=True if args.external_reference else None, params=params,
                                      run_origin=args.run_origin),
    )
