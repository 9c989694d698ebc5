"""The tick-join of the controller and predictor services: each pose of tick k waits for its partner.

The controller answers the pose of tick k once the predictor's correction of tick k is in (or its wait ran
out); the predictor answers it once the applied command of tick k-1 is in. Both need the same bookkeeping,
which lives here (pure: no bus, no clock of its own - the caller passes ``now_s``):

- poses wait in arrival order (:meth:`TickJoin.offer`); a pose of a tick already answered is a *re-send*
  (the lockstep sim publishes its pose again when it hears nothing) and gets the same answer again
  (:attr:`TickJoin.last_answer`), a pose of an older tick or of a tick already waiting is dropped;
- the head pose is answered when ``partner_for(tick, waited_s)`` gives something (:meth:`TickJoin.ready`):
  the caller decides from the partners it has and how long the head has waited (``waited_s``, counted from
  when that pose reached the head) whether to answer now or keep waiting;
- bounded memory: at most ``buffer_ticks`` poses wait (the newest kept), and the partners by tick are cut
  to the newest half when they exceed ``buffer_ticks`` (:meth:`TickJoin.add_partner`);
- ``newest_only`` (the controller in real time): only the newest waiting pose is kept - acting on an old
  pose after a newer one arrived would command the past.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Generic, TypeVar

from common.messages import Pose

P = TypeVar("P")  # the partner's type
A = TypeVar("A")  # what partner_for returns

#: poses waiting and partners kept, by default (ticks)
BUFFER_TICKS = 64


class TickJoin(Generic[P]):
    """Poses waiting for their partners (module docstring)."""

    def __init__(self, *, buffer_ticks: int = BUFFER_TICKS, newest_only: bool = False) -> None:
        if not buffer_ticks >= 2:
            raise ValueError(f"buffer_ticks must be >= 2, got {buffer_ticks}")
        self.buffer_ticks = buffer_ticks
        self.newest_only = newest_only
        self.partners: dict[int, P] = {}
        self.pending: list[Pose] = []
        self.last_tick = -1  # the newest tick answered
        self.last_answer: bytes | None = None  # the payload that answered it (for a re-sent pose)
        self._head_since_s = 0.0

    def add_partner(self, tick: int, partner: P) -> None:
        """File the partner of ``tick``; beyond ``buffer_ticks`` partners only the newest half is kept."""
        self.partners[tick] = partner
        if len(self.partners) > self.buffer_ticks:
            for t in sorted(self.partners)[: -self.buffer_ticks // 2]:
                del self.partners[t]

    def offer(self, pose: Pose, now_s: float) -> str:
        """Queue ``pose``; returns ``"new"`` (queued), ``"resent"`` (its tick was answered: send
        :attr:`last_answer` again) or ``"old"`` (older than the last answer, or already waiting: dropped)."""
        if pose.tick <= self.last_tick:
            return "resent" if pose.tick == self.last_tick and self.last_answer is not None else "old"
        if self.pending and pose.tick <= self.pending[-1].tick:
            return "old"
        if not self.pending:
            self._head_since_s = now_s
        self.pending.append(pose)
        if self.newest_only:
            del self.pending[:-1]
        elif len(self.pending) > self.buffer_ticks:
            del self.pending[: -self.buffer_ticks]
        return "new"

    def ready(self, now_s: float, partner_for: Callable[[int, float], A | None]) -> Iterator[tuple[Pose, A]]:
        """The waiting poses that can be answered now, oldest first, each with ``partner_for(tick,
        waited_s)``; stops at the first for which it returns None (that pose keeps waiting). The caller
        answers each and calls :meth:`answered`."""
        while self.pending:
            pose = self.pending[0]
            partner = partner_for(pose.tick, now_s - self._head_since_s)
            if partner is None:
                return
            self.pending.pop(0)
            self._head_since_s = now_s
            yield pose, partner

    def answered(self, tick: int, payload: bytes) -> None:
        """Record the answer to the pose of ``tick`` (a re-send of that pose gets it again)."""
        self.last_tick = tick
        self.last_answer = payload

    def deadline_s(self, wait_s: float) -> float | None:
        """When the head pose's wait of ``wait_s`` ends (None: no pose waits)."""
        return self._head_since_s + wait_s if self.pending else None

    def clear(self) -> None:
        """Drop every waiting pose (e.g. the tracker went stale: they are out of date)."""
        self.pending.clear()
