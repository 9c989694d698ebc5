"""What the launcher sees of the run on the bus (:class:`RunWatch`): the newest pose and controller-state ticks,
the run's first pose, and the ticks each outage of a loop service cost.

The live count of an outage's ticks without a command is what the launcher's own session saw; during a router
outage that session is cut off too, so once the recording is read the count is taken again from it
(:func:`ticks_without_command`, over the ticks :attr:`RunWatch.outage_ticks` gives each outage)."""

from __future__ import annotations

import collections
from dataclasses import dataclass, field
from typing import Any

from common import dataflow
from common import messages as msg

#: controller modes that are a fallback (the baseline law, or an older correction, for that tick)
FALLBACK_MODES = ("stale", "none", "unhealthy", "uncertain")
#: the services whose outage the run's ticks show: the hot path's publishers, and the router that carries it
LOOP_SERVICES = ("router", *dataflow.hot_path_services())


@dataclass
class _OutageTicks:
    """The run's ticks around one outage of a loop service (see :meth:`RunWatch.outage_started`)."""

    outage: Any  # deploy.supervision.Outage
    start_tick: int
    commanded: int = 0
    fallback: int = 0
    #: the first tick commanded (seen) after the service was back; the outage's ticks are those in between
    end_tick: int | None = None


@dataclass
class RunWatch:
    """What the launcher sees of the run on the bus: the newest pose and state ticks, the run's first pose,
    and the ticks each outage of a loop service cost - commanded on a fallback (``fallback_ticks``) and not
    commanded at all (``ticks_without_command``), from the outage's start to the first controller state after
    the service is back (for the predictor: the first ``fresh`` one)."""

    last_state_tick: int = -1
    last_pose_tick: int = -1
    last_pose_s: float | None = None
    first_pose: list[float] | None = None
    #: the tracker frame of the run's tick 0, and the newest pose's tick of the run's clock counted from it
    first_frame: int | None = None
    last_clock_tick: int = -1
    states: int = 0
    _recent: collections.deque = field(default_factory=lambda: collections.deque(maxlen=512))
    _open: list[_OutageTicks] = field(default_factory=list)
    _closed: list[_OutageTicks] = field(default_factory=list)

    def on_pose(self, m: msg.Pose, now_s: float) -> None:
        if m.tick == 0 and self.first_pose is None:
            self.first_pose = [float(v) for v in m.to_vector()]
        if m.tick == 0 and m.frame >= 0 and self.first_frame is None:
            self.first_frame = m.frame
        if self.first_frame is not None and m.frame >= 0:
            self.last_clock_tick = max(self.last_clock_tick, m.frame - self.first_frame)
        if m.tick > self.last_pose_tick:
            self.last_pose_tick = m.tick
            self.last_pose_s = now_s

    def on_state(self, m: msg.ControllerState) -> None:
        if m.mode == "tracker_stale":  # a report of the controller's last tick, not a tick commanded
            return
        self.states += 1
        self._recent.append((m.tick, m.mode))
        self.last_state_tick = max(self.last_state_tick, m.tick)
        for o in list(self._open):
            if m.tick <= o.start_tick:
                continue
            back = o.outage.alive_s is not None
            if back and (o.outage.service != "predictor" or m.mode == "fresh"):
                o.outage.ticks_without_command = max(0, m.tick - o.start_tick - 1 - o.commanded)
                o.outage.fallback_ticks = o.fallback
                o.end_tick = m.tick
                self._open.remove(o)
                self._closed.append(o)
                continue
            o.commanded += 1
            o.fallback += m.mode in FALLBACK_MODES

    def outage_started(self, outage) -> None:
        """Start counting the ticks of ``outage``: from the last tick commanded normally before it (the
        states that arrived on a fallback before the exit was noticed belong to it)."""
        if outage.service not in LOOP_SERVICES:
            return
        start = self.last_state_tick
        for tick, mode in reversed(self._recent):
            if mode not in FALLBACK_MODES:
                start = tick
                break
        outage.tick = start
        self._open.append(_OutageTicks(outage, start))

    def close(self) -> None:
        """The run ended: outages still open count up to the last tick seen."""
        for o in self._open:
            o.outage.ticks_without_command = max(0, self.last_state_tick - o.start_tick - o.commanded)
            o.outage.fallback_ticks = o.fallback
            o.end_tick = self.last_state_tick + 1
            self._closed.append(o)
        self._open.clear()

    def outage_ticks(self) -> list[tuple[Any, int, int]]:
        """``(outage, start_tick, end_tick)`` of every outage counted (after :meth:`close`): its ticks are those
        strictly between the two."""
        return [(o.outage, o.start_tick, o.end_tick) for o in self._closed if o.end_tick is not None]


def ticks_without_command(gap_ranges: list[list], start_tick: int, end_tick: int) -> int:
    """How many ticks strictly between ``start_tick`` and ``end_tick`` the recording has no command for
    (``gap_ranges``: the trace's ``[first, last, kinds]``, :func:`core.run.bus_trace.gaps_of`)."""
    return sum(max(0, min(last, end_tick - 1) - max(first, start_tick + 1) + 1)
               for first, last, kinds in gap_ranges if "command" in kinds.split(","))

