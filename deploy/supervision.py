"""Supervision of the processes of ``softsmith up``: a restart policy per service, as ros2 launch's ``respawn``
and systemd's ``Restart=on-failure`` have it.

Every exit of a service while the run is on is a failure (no service ends by itself before the launcher
stops it), and its policy - ``[supervision.<service>]``, a :class:`RestartPolicy` - says what follows:

- ``restart = true``: the service is started again after ``backoff_s``, doubled for each further exit in the
  window up to ``max_backoff_s`` (systemd's ``RestartSec=``, ``RestartSteps=``, ``RestartMaxDelaySec=``; ros2
  launch's ``respawn_delay``). Its arguments come from its :class:`ServiceSpec` - the same ones, except where
  a restart needs others (a restarted recorder or viewer writes the next file of its series, so the part
  written before the crash survives; a restarted controller gets the run's first pose). A service that exits
  more than ``max_restarts`` times within ``window_s`` keeps crashing (systemd's ``StartLimitBurst=`` within
  ``StartLimitIntervalSec=``; ros2 launch's ``respawn_max_retries``): the run is stopped.
- ``restart = false``: the run is stopped (ros2 launch's ``required``).

Left unset, ``restart`` is the service's default (:data:`RESTART_BY_DEFAULT`): the predictor (it resumes from
its snapshot; meanwhile the controller uses the baseline law), the controller (meanwhile the servos' watchdog
holds them, then moves them to the safe pose; the restarted controller takes over from the goal they hold),
the recorder, the viewer, the ROS 2 bridge and the router (every client reconnects by itself) are restarted;
without the sim, the tracker or the servos service there is no arm, no pose or no servo to command, so their
exit stops the run. Nor is the reference publisher of ``up --external-reference`` restarted: a new one would centre its
trajectory (or start its CSV) again where the arm is, another path than the one the run follows; the
controller holds the last reference meanwhile, and the run stops safely. A service whose spec says it may
finish (``ServiceSpec.may_finish``: the reference at the end of its CSV) ends with exit status 0 without a
failure: a ``finished`` event. "Stopping the run" is the launcher's safe stop (:mod:`deploy.launcher`): the
controller first, the servos parked by their watchdog, then the rest.

:class:`Supervisor` applies the policies to the children of a :class:`deploy.stack.Stack`: the launcher calls
:meth:`Supervisor.poll` from its loop (every ~50 ms), which notices exits, starts what is due and raises
:class:`RunStopped` when a policy says stop; ``on_change`` runs after every start and exit (the launcher
rewrites ``services.json`` there). Downtime runs from the exit (as noticed) to the restarted service's
liveliness token (its port, for the router).
"""

from __future__ import annotations

import collections
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from common import dataflow
from common.errors import ConfigError, SoftsmithError
from deploy.stack import Child, Stack

log = logging.getLogger("softsmith.up")

#: every process ``softsmith up`` starts (:func:`common.dataflow.started_by_up`), the router included: the
#: services a policy may name
SUPERVISED = ("router", *dataflow.started_by_up())
#: ``restart`` of a service whose policy leaves it unset (see the module docstring for why)
RESTART_BY_DEFAULT: dict[str, bool] = {
    "router": True, "sim": False, "tracker": False, "servos": False,
    "predictor": True, "controller": True, "recorder": True, "viz": True, "reference": False, "ros2": True,
}


def _check_seconds(name: str, value: Any, *, positive: bool = False) -> None:
    ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
    if not (ok and (value > 0 if positive else value >= 0)):
        raise ConfigError(f"{name} must be {'> 0' if positive else '>= 0'} s and finite, got {value!r}")


@dataclass(frozen=True)
class RestartPolicy:
    """What an exit of one service does (see the module docstring). ``restart``: None = the service's default.
    Errors name the field; the config loader puts the table (``[supervision.<service>]``) in front."""

    restart: bool | None = None
    max_restarts: int = 3
    window_s: float = 60.0
    backoff_s: float = 0.5
    max_backoff_s: float = 4.0

    def __post_init__(self) -> None:
        if self.restart is not None and not isinstance(self.restart, bool):
            raise ConfigError(f"restart must be true or false, got {self.restart!r}")
        if isinstance(self.max_restarts, bool) or not isinstance(self.max_restarts, int) or self.max_restarts < 0:
            raise ConfigError(f"max_restarts must be an integer >= 0, got {self.max_restarts!r}")
        _check_seconds("window_s", self.window_s, positive=True)
        _check_seconds("backoff_s", self.backoff_s)
        _check_seconds("max_backoff_s", self.max_backoff_s)
        if self.max_backoff_s < self.backoff_s:
            raise ConfigError(f"max_backoff_s ({self.max_backoff_s}) must be >= backoff_s ({self.backoff_s})")

    def backoff_for(self, n: int) -> float:
        """The wait before the ``n``-th restart within the window (n >= 1): backoff_s * 2^(n-1), capped."""
        return min(self.backoff_s * 2.0 ** (n - 1), self.max_backoff_s)


@dataclass(frozen=True)
class SupervisionConfig:
    """``[supervision]``: one :class:`RestartPolicy` per service (``[supervision.predictor]`` ...; a name that
    is not a service is an unknown key, named), and the safe stop: ``park_timeout_s`` - how long the launcher
    waits for the servos to reach their safe pose after it stopped the controller; ``stall_timeout_s`` - a run
    whose pose stream has not advanced for this long (the sim or tracker gone quiet without exiting) is
    stopped the same way."""

    router: RestartPolicy = field(default_factory=RestartPolicy)
    sim: RestartPolicy = field(default_factory=RestartPolicy)
    tracker: RestartPolicy = field(default_factory=RestartPolicy)
    servos: RestartPolicy = field(default_factory=RestartPolicy)
    predictor: RestartPolicy = field(default_factory=RestartPolicy)
    controller: RestartPolicy = field(default_factory=RestartPolicy)
    recorder: RestartPolicy = field(default_factory=RestartPolicy)
    viz: RestartPolicy = field(default_factory=RestartPolicy)
    reference: RestartPolicy = field(default_factory=RestartPolicy)
    ros2: RestartPolicy = field(default_factory=RestartPolicy)
    park_timeout_s: float = 15.0
    stall_timeout_s: float = 30.0

    def __post_init__(self) -> None:
        assert set(SUPERVISED) <= set(self.__dataclass_fields__), "a supervised service without a policy"
        _check_seconds("supervision.park_timeout_s", self.park_timeout_s, positive=True)
        _check_seconds("supervision.stall_timeout_s", self.stall_timeout_s, positive=True)

    def policy(self, name: str) -> RestartPolicy:
        """The policy of service ``name`` with ``restart`` resolved (its default when unset)."""
        if name not in SUPERVISED:
            raise ConfigError(f"no restart policy for {name!r}: the supervised services are {', '.join(SUPERVISED)}")
        p: RestartPolicy = getattr(self, name)
        if p.restart is not None:
            return p
        return RestartPolicy(restart=RESTART_BY_DEFAULT[name], max_restarts=p.max_restarts, window_s=p.window_s,
                             backoff_s=p.backoff_s, max_backoff_s=p.max_backoff_s)


@dataclass
class ServiceSpec:
    """How to start one service: ``python -m module *args`` (``args`` of ``softsmith``), with ``env`` added to
    the stack's environment. ``restart_args(n)`` gives the arguments of the n-th restart (n >= 1) when they
    differ from ``args`` (see the module docstring). ``may_finish``: an exit with status 0 is the service's
    normal end, not a failure. The launcher builds every spec in one place."""

    name: str
    args: list[str]
    module: str = "deploy.cli"
    env: dict[str, str] = field(default_factory=dict)
    restart_args: Callable[[int], list[str]] | None = None
    may_finish: bool = False

    def args_for(self, start: int) -> list[str]:
        """The arguments of start number ``start`` (0: the first start)."""
        if start == 0 or self.restart_args is None:
            return list(self.args)
        return self.restart_args(start)


class RunStopped(SoftsmithError, RuntimeError):
    """A policy stops the run: ``service`` exited (or keeps exiting); ``reason`` says how."""

    def __init__(self, service: str, reason: str) -> None:
        super().__init__(reason)
        self.service = service
        self.reason = reason


@dataclass
class Outage:
    """One exit of a service and what followed: when it was noticed (``exited_s``, launcher clock), the
    restart and the liveliness token again; the launcher fills in the run's ticks (``tick`` at the exit,
    ``fallback_ticks``: ticks commanded on a fallback meanwhile, ``ticks_without_command``)."""

    service: str
    exit_code: int | None
    exited_s: float
    tick: int = -1
    restart_at_s: float | None = None
    restarted_s: float | None = None
    alive_s: float | None = None
    fallback_ticks: int | None = None
    ticks_without_command: int | None = None

    def downtime_s(self, now_s: float) -> float:
        """Exit to liveliness again (to ``now_s`` while it is not back)."""
        return (self.alive_s if self.alive_s is not None else now_s) - self.exited_s

    def record(self, now_s: float, t0_s: float) -> dict[str, Any]:
        def rel(t: float | None) -> float | None:
            return None if t is None else round(t - t0_s, 3)

        return {"service": self.service, "exit_code": self.exit_code, "exited_at_s": rel(self.exited_s),
                "tick": self.tick, "restarted_at_s": rel(self.restarted_s), "alive_at_s": rel(self.alive_s),
                "downtime_s": round(self.downtime_s(now_s), 3), "fallback_ticks": self.fallback_ticks,
                "ticks_without_command": self.ticks_without_command}


@dataclass(frozen=True)
class Event:
    """What :meth:`Supervisor.poll` saw or did (the launcher publishes it as a ``SupervisionEvent``)."""

    service: str
    event: str  # common.messages.SUPERVISION_EVENTS
    detail: str
    outage: Outage | None = None


class _Service:
    """One supervised service: its spec, policy, processes and outages."""

    def __init__(self, spec: ServiceSpec, policy: RestartPolicy) -> None:
        self.spec = spec
        self.policy = policy
        self.children: list[Child] = []
        self.exits: collections.deque[float] = collections.deque()  # exit times within the policy's window
        self.outages: list[Outage] = []

    @property
    def child(self) -> Child:
        return self.children[-1]

    @property
    def pending(self) -> Outage | None:
        """The outage still open (restart due or not alive yet), if any."""
        if self.outages and self.outages[-1].alive_s is None:
            return self.outages[-1]
        return None


class Supervisor:
    """Applies the :class:`SupervisionConfig` to the children of ``stack`` (see the module docstring).

    ``clock`` is the launcher's monotonic clock; ``on_change`` runs after every start and every exit noticed.
    After :meth:`stopping` no exit is a failure any more (the launcher is ending the run)."""

    def __init__(self, stack: Stack, config: SupervisionConfig, *, clock: Callable[[], float],
                 on_change: Callable[[], None] | None = None) -> None:
        self.stack = stack
        self.config = config
        self.clock = clock
        self.on_change = on_change or (lambda: None)
        self.t0_s = clock()
        self.services: dict[str, _Service] = {}
        self.is_stopping = False

    def start(self, spec: ServiceSpec) -> Child:
        """First start of ``spec.name`` (KeyError-free: a name outside SUPERVISED is a ConfigError)."""
        if spec.name in self.services:
            raise ConfigError(f"service {spec.name} is started already")
        svc = _Service(spec, self.config.policy(spec.name))
        self.services[spec.name] = svc
        self._launch(svc)
        return svc.child

    def _launch(self, svc: _Service) -> None:
        start = len(svc.children)
        svc.children.append(self.stack.start(svc.spec.name, svc.spec.args_for(start), env=svc.spec.env,
                                             module=svc.spec.module))
        self.on_change()

    def stopping(self) -> None:
        """The launcher ends the run: from now on exits are expected and nothing is restarted."""
        self.is_stopping = True

    def poll(self, alive: Callable[[str], bool] | None = None) -> list[Event]:
        """Notice exits, restart what is due, mark restarted services alive (``alive(name)``: its token is
        there); the events of this call. Raises RunStopped when a policy stops the run."""
        now = self.clock()
        events: list[Event] = []
        for name, svc in self.services.items():
            child = svc.child
            if child.proc is not None and child.proc.poll() is not None and not child.expected_exit:
                child.expected_exit = True  # noticed once
                if self.is_stopping:  # while stopping, exits are what the launcher asked for
                    pass
                elif svc.spec.may_finish and child.proc.returncode == 0:
                    self.on_change()
                    events.append(Event(name, "finished", "exit code 0: done, as it may be"))
                else:
                    events.append(self._exited(name, svc, child.proc.returncode, now))
            outage = svc.pending
            if outage is None or self.is_stopping:
                continue
            if outage.restarted_s is None and outage.restart_at_s is not None and now >= outage.restart_at_s:
                self._launch(svc)
                outage.restarted_s = now
                events.append(Event(name, "restarted", f"pid {svc.child.proc.pid}, restart {len(svc.outages)}",
                                    outage))
            elif outage.restarted_s is not None and alive is not None and alive(name):
                outage.alive_s = now
                events.append(Event(name, "alive", f"back after {outage.downtime_s(now):.2f} s", outage))
        return events

    def _exited(self, name: str, svc: _Service, code: int | None, now: float) -> Event:
        outage = Outage(name, code, now)
        svc.outages.append(outage)
        self.on_change()
        policy = svc.policy
        if not policy.restart:
            raise RunStopped(name, f"{name} exited with code {code} and is not restarted "
                             f"([supervision.{name}] restart = false)")
        while svc.exits and svc.exits[0] < now - policy.window_s:
            svc.exits.popleft()
        svc.exits.append(now)
        if len(svc.exits) > policy.max_restarts:
            raise RunStopped(name, f"{name} keeps exiting: {len(svc.exits)} exits within {policy.window_s:g} s "
                             f"(last exit code {code}; at most {policy.max_restarts} restarts)")
        backoff = policy.backoff_for(len(svc.exits))
        outage.restart_at_s = now + backoff
        return Event(name, "exited", f"exit code {code}; restarting in {backoff:.2f} s", outage)

    # -- reports

    def restarts(self) -> dict[str, int]:
        """Restarts per service (processes started after the first)."""
        return {name: len(svc.children) - 1 for name, svc in self.services.items()}

    def outages(self) -> list[Outage]:
        return sorted((o for svc in self.services.values() for o in svc.outages), key=lambda o: o.exited_s)

    def records(self, statuses: dict[str, dict[str, Any]] | None = None) -> list[dict[str, Any]]:
        """One entry per service for ``services.json``: the newest process (name, pid, argv, exit code, log,
        final status) and every process it had, its restarts and downtime."""
        now = self.clock()
        out = []
        for name, svc in self.services.items():
            rec = svc.child.record()
            if statuses and name in statuses:
                rec["status"] = statuses[name]
            rec["restart_policy"] = {"restart": svc.policy.restart, "max_restarts": svc.policy.max_restarts,
                                     "window_s": svc.policy.window_s}
            rec["processes"] = [{"pid": c.proc.pid if c.proc else None, "argv": c.argv,
                                 "exit_code": c.proc.returncode if c.proc else None} for c in svc.children]
            rec["restarts"] = len(svc.children) - 1
            rec["downtime_s"] = round(sum(o.downtime_s(now) for o in svc.outages), 3)
            rec["outages"] = [o.record(now, self.t0_s) for o in svc.outages]
            out.append(rec)
        return out


__all__ = ["SUPERVISED", "RESTART_BY_DEFAULT", "RestartPolicy", "SupervisionConfig", "ServiceSpec", "RunStopped",
           "Outage", "Event", "Supervisor"]
