"""The launcher's bus session during a run (:class:`Session`): it brings the services up, waits for them, starts
the run and follows it to the sim's stop while it supervises every process, stops the run safely when a policy
or a stall says so, and settles the stack (every service's status, the device drivers stopped, the recorder
caught up) before the processes are stopped."""

from __future__ import annotations

import json
import time
from typing import Any

from tqdm import tqdm

from common import messages as msg
from common.errors import BusError, SoftsmithError
from common.topics import Topics
from deploy.launcher.plan import Plan
from deploy.launcher.watch import RunWatch
from deploy.stack import DEVICE_DRIVERS, Stack, wait_port
from deploy.supervision import Event, RunStopped, SupervisionConfig, Supervisor

ALIVE_TIMEOUT_S = 90.0  # the first start compiles the numba kernels
DEVICES_TIMEOUT_S = 60.0  # sim start-up (imports, arm reset) until its devices file is written
#: how often the launcher looks at its processes and the bus during a run (s): an exit is noticed within it
LOOP_PERIOD_S = 0.02


class Session:
    """The launcher's bus session during a run: subscriptions, the supervisor's events, the run's watch, and
    what the run came to - ``stopped`` (the RunStopped of a policy or a stall) with ``safe_stop`` (what the safe
    stop did), ``protocol_s`` (the protocol's wall time), ``stop_received`` and ``statuses`` (every service's
    status at the end, the dict the supervisor's ``services.json`` is written from)."""

    def __init__(self, bus, stack: Stack, supervisor: Supervisor, plan: Plan, topics: Topics, out,
                 statuses: dict[str, dict[str, Any]]) -> None:
        self.bus = bus
        self.stack = stack
        self.supervisor = supervisor
        self.plan = plan
        self.topics = topics
        self.out = out
        self.statuses = statuses
        self.watch = RunWatch()
        self.states = bus.queue(topics.controller_state, 4096)
        self.poses = bus.queue(topics.pose, 4096)
        # recovering: the sim's stop is sent once, and a router restart near the run's end must not lose it
        self.control = bus.queue(topics.run_control, 64, recover=True)
        self.events_pub = bus.publisher(topics.supervision)
        self.run_pub = bus.publisher(topics.run_control)
        self.counter = msg.DecodeCounter()
        self.stop_received = False
        self.run_id = ""
        self.viewer_url: str | None = None
        self.stopped: RunStopped | None = None
        self.safe_stop: dict[str, Any] = {}
        self.protocol_s = 0.0

    def run(self, run_id: str, n_ticks: int, supervision: SupervisionConfig) -> None:
        """Start the services of the plan, run the protocol (a RunStopped ends in the safe stop), then settle."""
        plan, supervisor = self.plan, self.supervisor
        try:
            for name in plan.services():
                supervisor.start(plan.spec(name))
            names = plan.services()
            if plan.real:  # the robot's devices are there already; the run starts once both drivers opened them
                for name in DEVICE_DRIVERS:
                    supervisor.start(plan.spec(name))
                names += list(DEVICE_DRIVERS)
                self.wait_devices_open()
            if plan.pty:  # the drivers start once the sim's devices exist, the run once they are open
                self.wait(plan.devices_file.exists, DEVICES_TIMEOUT_S, f"the sim's {plan.devices_file.name}")
                device_paths = json.loads(plan.devices_file.read_text())
                for name in DEVICE_DRIVERS:
                    supervisor.start(plan.spec(name, device_paths))
                names += list(DEVICE_DRIVERS)
                self.wait_devices_open()
            self.protocol_s = self.run_protocol(names, run_id, n_ticks, supervision)
        except RunStopped as exc:
            self.stopped = exc
            self.safe_stop = self.stop_safely(exc, supervision)
        self.statuses.update({name: self.query_status(name) for name in supervisor.services if name != "router"})
        supervisor.stopping()
        if plan.drivers:  # the servos' feedback never stops: end it, so the recording can settle
            self.stack.stop_named(DEVICE_DRIVERS)
        self.wait_recorder_settled()
        self.statuses["recorder"] = self.query_status("recorder")
        self.watch.close()

    def alive(self, name: str) -> bool:
        if name == "router":
            return wait_port(self.stack.port, 0.05, self.stack.host)
        return self.bus.alive(self.topics.alive(name))

    def pump(self) -> None:
        """One look at everything: the supervisor (may raise RunStopped), then what arrived."""
        for event in self.supervisor.poll(self.alive):
            self.report(event)
        now = time.monotonic()
        for _key, p in self.poses.drain():
            m = self.counter.decode(p, msg.Pose)
            if m is not None:
                self.watch.on_pose(m, now)
        if self.plan.run_origin is None and self.watch.first_pose is not None:
            self.plan.run_origin = self.watch.first_pose
        for _key, p in self.states.drain():
            m = self.counter.decode(p, msg.ControllerState)
            if m is not None:
                self.watch.on_state(m)
        for _key, p in self.control.drain():
            m = self.counter.decode_any(p)
            if isinstance(m, msg.RunControl) and m.command == "stop" and m.run_id == self.run_id:
                self.stop_received = True

    def report(self, event: Event) -> None:
        if event.event == "exited" and event.outage is not None:
            self.watch.outage_started(event.outage)
        self.say(f"{event.service} {event.event}: {event.detail}")
        self.publish(event.service, event.event, event.detail)
        if event.service == "viz" and event.event == "alive":
            self.announce_viewer()

    def announce_viewer(self) -> None:
        """Print the served web viewer's URL (``--serve-viewer``), as the viewer service reports it once it is
        alive; again after a restart when it changed (a free port)."""
        if not self.plan.args.serve_viewer:
            return
        url = self.query_status("viz").get("urls", {}).get("web")
        if url and url != self.viewer_url:
            self.viewer_url = url
            self.say(f"web viewer at {url}")

    def publish(self, service: str, event: str, detail: str) -> None:
        tick = max(self.watch.last_state_tick, self.watch.last_pose_tick, 0)
        self.events_pub.put(msg.encode(msg.SupervisionEvent(tick, time.time_ns(), service=service, event=event,
                                                            detail=detail)))

    def say(self, line: str) -> None:
        tqdm.write(f"softsmith up: {line}", file=self.out)

    def wait(self, cond, timeout_s: float, what: str) -> None:
        """Pump until ``cond()``; BusError naming ``what`` at the deadline."""
        deadline = time.monotonic() + timeout_s
        while not cond():
            self.pump()
            if time.monotonic() > deadline:
                raise BusError(f"{what}: not within {timeout_s:.0f} s")
            time.sleep(0.05)

    def query_status(self, name: str) -> dict[str, Any]:
        """Service ``name``'s status, as its config queryable answers a get ({} when it does not answer)."""
        try:
            raw = self.bus.get(self.topics.config(name), timeout_s=2.0)
        except SoftsmithError:
            return {}
        return json.loads(raw) if raw else {}

    def wait_devices_open(self) -> None:
        """Wait until the tracker and servos services are alive and report their device open."""
        statuses: dict[str, dict[str, Any]] = {}
        keys = [self.topics.alive(n) for n in DEVICE_DRIVERS]

        def open_() -> bool:
            nonlocal statuses
            if not self.bus.wait_alive(keys, timeout_s=0.5):
                return False
            statuses = {n: self.query_status(n) for n in DEVICE_DRIVERS}
            return all(st.get("connected") for st in statuses.values())

        try:
            self.wait(open_, ALIVE_TIMEOUT_S, "the device services opening their devices")
        except BusError as exc:
            faults = "; ".join(f"{n}: {st.get('fault', 'no status')}" for n, st in statuses.items())
            raise BusError(f"{exc} ({faults or 'not alive'})") from exc

    def run_protocol(self, services: list[str], run_id: str, n_ticks: int, supervision: SupervisionConfig) -> float:
        """Wait for the services, start the run, follow it to the sim's stop; returns the run's wall time (s).
        Without a sim (``--devices real``) the tracker is the clock: the run has started when the tracker took
        the start, and the launcher sends the stop once a pose of the run's last tick (by the tracker's frames)
        came. Raises RunStopped when a policy stops the run or the pose stream stalls."""
        bus, topics, watch = self.bus, self.topics, self.watch
        clock = "sim" if "sim" in services else "tracker"
        keys = [topics.alive(s) for s in services]
        deadline = time.monotonic() + ALIVE_TIMEOUT_S
        while not bus.wait_alive(keys, timeout_s=0.5):
            self.pump()
            if time.monotonic() > deadline:
                missing = [k for k in keys if not bus.alive(k)]
                raise BusError(f"services not alive after {ALIVE_TIMEOUT_S:.0f} s: {', '.join(missing)}")
        if "viz" in services:
            self.announce_viewer()
        self.run_id = run_id
        bar = tqdm(total=n_ticks, desc="softsmith up", unit="tick", file=self.out, disable=not self.out.isatty())
        last_start = 0.0
        started_s: float | None = None  # when the sim said it started
        asked_s = time.monotonic()
        shown = -1
        t_start = None  # the first controller state: the protocol's wall time counts from there
        try:
            while not self.stop_received:
                self.pump()
                now = time.monotonic()
                if started_s is None and now - last_start > 0.5:
                    # resent until the sim says it started: a sample sent right after declaration can be lost
                    self.run_pub.put(msg.encode(msg.RunControl(0, time.time_ns(), command="start", run_id=run_id)))
                    last_start = now
                    status = self.query_status(clock)
                    if status.get("started") if clock == "sim" else status.get("run_id") == run_id:
                        started_s = now
                    elif now - asked_s > ALIVE_TIMEOUT_S:
                        raise BusError(f"the sim did not start the run within {ALIVE_TIMEOUT_S:.0f} s")
                if watch.states and t_start is None:
                    started_s = started_s or now
                    t_start = now
                if watch.last_state_tick > shown:
                    bar.update(watch.last_state_tick - shown)
                    shown = watch.last_state_tick
                if clock == "tracker" and watch.last_clock_tick >= n_ticks - 1:
                    self.run_pub.put(msg.encode(msg.RunControl(watch.last_pose_tick, time.time_ns(), command="stop",
                                                               run_id=run_id)))
                    self.stop_received = True
                    break
                since = watch.last_pose_s if watch.last_pose_s is not None else started_s
                if since is not None and now - since > supervision.stall_timeout_s:
                    source = "tracker" if "tracker" in services else "sim"
                    raise RunStopped(source, f"no pose for {now - since:.0f} s (last pose tick "
                                     f"{watch.last_pose_tick}; [supervision] stall_timeout_s = "
                                     f"{supervision.stall_timeout_s:g})")
                time.sleep(LOOP_PERIOD_S)
        finally:
            bar.close()
        return time.monotonic() - (t_start or time.monotonic())

    def stop_safely(self, stopped: RunStopped, supervision: SupervisionConfig) -> dict[str, Any]:
        """The safe stop: no more restarts, the controller stopped first, the servos parked by their watchdog
        (hold, then the safe pose), waited for at most ``park_timeout_s``. Returns what was done."""
        sup, stack = self.supervisor, self.stack
        sup.stopping()
        self.say(f"stopping the run: {stopped.reason}")
        self.publish(stopped.service, "stopping", stopped.reason)
        stack.stop_named(("controller",))
        servo_side = "servos" if self.plan.drivers else "sim"
        child = sup.services.get(servo_side)
        result: dict[str, Any] = {"controller_stopped": True, "servo_side": servo_side}
        if not self.watch.states:
            result.update(parked=None, detail="the run had not started: nothing was commanded, nothing to park")
        elif child is None or child.child.proc is None or child.child.proc.poll() is not None:
            gone = ("the sim is gone, and the simulated arm with it: nothing to park" if servo_side == "sim" else
                    "the servos service is gone: the servos hold the last goal they were given (not parked)")
            result.update(parked=False, detail=gone)
        elif self.plan.args.lockstep:
            result.update(parked=None, detail="lockstep: the arm waits for the next command (nothing moves)")
        else:
            t0 = time.monotonic()
            status: dict[str, Any] = {}

            def parked() -> bool:
                nonlocal status
                status = self.query_status(servo_side)
                return bool(status.get("at_safe_pose"))

            try:
                self.wait(parked, supervision.park_timeout_s, "the servos parking")
                result.update(parked=True, park_s=round(time.monotonic() - t0, 2),
                              detail=f"servos at the safe pose after {time.monotonic() - t0:.1f} s")
            except BusError:
                last = status.get("servo_status") or status.get("safety")
                result.update(parked=False, detail=f"the servos did not reach the safe pose within "
                              f"{supervision.park_timeout_s:g} s (last status: {last})")
        self.say(result["detail"])
        return result

    def wait_recorder_settled(self) -> None:
        """Wait (at most 10 s) until the recorder's message count has not changed for 0.3 s."""
        last, same_since = -1, time.monotonic()
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            n = self.query_status("recorder").get("messages", -1)
            if n != last:
                last, same_since = n, time.monotonic()
            elif time.monotonic() - same_since > 0.3:
                return
            time.sleep(0.05)
