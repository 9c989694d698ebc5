"""A lab network in a box: ``softsmith up`` with its router, its device side and its control side on three
network namespaces the test makes, joined by veth links - "deploy across lab machines" tested as such.

    the launcher (this process) --h-- [lab-R: the router] --d-- [lab-D: sim behind its devices, tracker, servos]
                                                           --c-- [lab-C: predictor, controller, recorder]

Addresses from the benchmarking range (198.18.0.0/15): 198.18.1.0/24 on the R-D link, 198.18.2.0/24 on R-C, and a
/24 of 198.19.0.0/16 on the launcher's link (which the router listens on); the device and control sides reach
it through R, and nothing has a route out of the namespaces. The run is this process's own ``up`` (as the bench
of ``bench/recorder_loss.py`` runs it) with its :class:`~deploy.stack.Stack` told where each child runs
(``placement``: ``ip netns exec``, which execs, so every pid is the service's own) and where the router is.

- On the lab network a run completes and its stable error equals the loopback run's (same seed, same launcher)
  within 10 %; with ``tc netem`` on the links (1 ms delay, 0.5 ms jitter, 0.5 % loss) too - where the kernel has
  netem: the test says so and skips that case otherwise.
- The device side's link pulled for 2 s (``ip link set d down``, then up) is survived, measured, recovered and
  counted like the router kill: the run completes, the recording holds what every service published, the metrics
  are there, and the ticks without a command are counted (by the trace, and read again from ``run.mcap``).

Where the machine refuses namespaces (not root, no ``ip``), the tests skip with the reason. Every process of a
run is stopped by ``up`` itself; whatever is left in a namespace at the end is killed by its pid (``ip netns
pids``), and the namespaces - with their links - are removed at the end even on failure.
"""

from __future__ import annotations

import contextlib
import functools
import io
import json
import os
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from run_files import lost_from_the_recording, recorded, services_of

pytestmark = pytest.mark.faults

DURATION_S = 30.0
TOLERANCE = 0.10
PULL_TICK = 400
PULL_S = 2.0
NETEM = ("delay", "1ms", "0.5ms", "loss", "0.5%")
DEVICE_SIDE = ("sim", "tracker", "servos")
CONTROL_SIDE = ("predictor", "controller", "recorder")


class Refused(Exception):
    """An ``ip`` or ``tc`` command failed (the command and its error are the message)."""


def ip(*args: str, ns: str | None = None) -> str:
    cmd = ["ip", *(["-n", ns] if ns else []), *args]
    try:
        result = subprocess.run(cmd, capture_output=True, text=True, timeout=20)
    except FileNotFoundError as exc:
        raise Refused(f"no `ip` command: {exc}") from exc
    if result.returncode != 0:
        raise Refused(f"`{' '.join(cmd)}` failed: {result.stderr.strip()}")
    return result.stdout


class Lab:
    """The three namespaces and their links (module docstring); :meth:`remove` undoes everything."""

    def __init__(self) -> None:
        tag = os.getpid() % 100000
        self.router_ns, self.device_ns, self.control_ns = (f"softsmith-{tag}-{s}" for s in ("r", "d", "c"))
        self.host_link = f"ssl{tag}h"  # the launcher's end, in this namespace (15 characters at most)
        net = 1 + os.getpid() % 250  # one /24 per test process, so two runs of the test never share a subnet
        self.host_address, self.router_address = f"198.19.{net}.2", f"198.19.{net}.1"
        self.made: list[str] = []

    def probe(self) -> None:
        """Refused unless this machine lets the test add a network namespace (the first of the three)."""
        ip("netns", "add", self.router_ns)
        self.made.append(self.router_ns)

    def make(self) -> None:
        r, d, c = self.router_ns, self.device_ns, self.control_ns
        for ns in (d, c):
            ip("netns", "add", ns)
            self.made.append(ns)
        for ns in (r, d, c):
            ip("link", "set", "dev", "lo", "up", ns=ns)
        for end, side, subnet in (("d", d, "198.18.1"), ("c", c, "198.18.2")):
            ip("link", "add", "tmp-r", "netns", r, "type", "veth", "peer", "name", "tmp-s", "netns", side)
            ip("link", "set", "dev", "tmp-r", "name", end, ns=r)
            ip("link", "set", "dev", "tmp-s", "name", "r", ns=side)
            ip("addr", "add", f"{subnet}.1/24", "dev", end, ns=r)
            ip("addr", "add", f"{subnet}.2/24", "dev", "r", ns=side)
            ip("link", "set", "dev", end, "up", ns=r)
            ip("link", "set", "dev", "r", "up", ns=side)
            # the router's address is on R's link to the launcher: reached through R (a route inside the lab)
            ip("route", "add", f"{self.router_address.rsplit('.', 1)[0]}.0/24", "via", f"{subnet}.1", ns=side)
        ip("link", "add", self.host_link, "type", "veth", "peer", "name", "h", "netns", r)
        ip("addr", "add", f"{self.router_address}/24", "dev", "h", ns=r)
        ip("link", "set", "dev", "h", "up", ns=r)
        ip("addr", "add", f"{self.host_address}/24", "dev", self.host_link)
        ip("link", "set", "dev", self.host_link, "up")

    def links(self) -> list[tuple[str, str]]:
        """(namespace, device) of both ends of the R-D and R-C links."""
        return [(self.router_ns, "d"), (self.device_ns, "r"), (self.router_ns, "c"), (self.control_ns, "r")]

    def netem(self, *spec: str) -> None:
        for ns, dev in self.links():
            ip("netns", "exec", ns, "tc", "qdisc", "replace", "dev", dev, "root", "netem", *spec)

    def clear_netem(self) -> None:
        for ns, dev in self.links():
            with contextlib.suppress(Refused):
                ip("netns", "exec", ns, "tc", "qdisc", "del", "dev", dev, "root")

    def placement(self) -> dict[str, list[str]]:
        where = {"router": self.router_ns, **dict.fromkeys(DEVICE_SIDE, self.device_ns),
                 **dict.fromkeys(CONTROL_SIDE, self.control_ns)}
        return {name: ["ip", "netns", "exec", ns] for name, ns in where.items()}

    def remove(self) -> None:
        for ns in self.made:
            with contextlib.suppress(Refused):
                for pid in ip("netns", "pids", ns).split():  # left by a run that broke: started by this test
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(int(pid), signal.SIGKILL)
        for ns in reversed(self.made):
            with contextlib.suppress(Refused):
                ip("netns", "del", ns)  # its links go with it, and their peers here
        with contextlib.suppress(Refused):
            ip("link", "del", self.host_link)
        self.made.clear()


@pytest.fixture(scope="module")
def lab() -> Iterator[Lab]:
    if os.geteuid() != 0:
        pytest.skip("the lab network needs root (ip netns add)")
    built = Lab()
    try:
        built.probe()
    except Refused as exc:
        pytest.skip(f"this machine refuses network namespaces: {exc}")
    try:
        built.make()  # from here a failure is the test's, not the machine's refusal
        yield built
    finally:
        built.remove()


def run_up(monkeypatch, out: Path, *, lab: Lab | None = None, during=None) -> dict:
    """``softsmith up`` of the protocol (ldn3, medium, seed 5, 30 s, no viewer) in this process - on the lab's
    namespaces when ``lab`` is given - with ``during(run_dir)`` run beside it (a thread) once it is going; its
    summary (the run must exit 0)."""
    import threading

    import deploy.launcher.command as command
    from deploy import cli
    from deploy.stack import Stack

    for key in [k for k in os.environ if k.startswith("SOFTSMITH_ZENOH")]:
        monkeypatch.delenv(key)
    with monkeypatch.context() as patch:
        if lab is not None:
            patch.setattr(command, "Stack", functools.partial(Stack, host=lab.router_address,
                                                              placement=lab.placement()))
        side: list[BaseException] = []
        thread = None
        if during is not None:
            def beside() -> None:
                try:
                    during(out)
                except BaseException as exc:  # noqa: BLE001 - raised by the test below
                    side.append(exc)

            thread = threading.Thread(target=beside, daemon=True)
            thread.start()
        printed = io.StringIO()
        with contextlib.redirect_stdout(printed):
            # the services of three machines are each a client of the lab's router (peer links are for co-located
            # services, on this machine's loopback): --hot-path router, the loopback run too, so the two compare
            code = cli.main(["up", "--duration", str(DURATION_S), "--method", "ldn3", "--gain", "medium", "--seed", "5",
                             "--no-viz", "--hot-path", "router", "--out", str(out), "--json"])
        if thread is not None:
            thread.join(60)
        if side:
            raise side[0]
    summary = json.loads(printed.getvalue().strip().splitlines()[-1])
    assert code == 0, summary.get("run")
    return summary


@pytest.fixture(scope="module")
def loopback(tmp_path_factory) -> dict:
    with pytest.MonkeyPatch.context() as monkeypatch:
        return run_up(monkeypatch, tmp_path_factory.mktemp("loopback"))


def check_run(summary: dict) -> dict:
    """A complete run whose recording holds what every service published, with its metrics; the numbers."""
    r = summary["run"]
    assert r["complete"] and r["reason"] == "", r
    run_dir = Path(summary["run_dir"])
    assert lost_from_the_recording(run_dir) == {}
    assert summary["recording"]["unrecovered"] == {} and summary["recording"]["write_error"] == ""
    assert summary["tracking_rms_mm"]["stable"] is not None
    _per_key, _poses, command_ticks = recorded(run_dir)
    without = [k for k in range(r["measured_ticks"]) if k not in command_ticks]
    assert r["gaps"]["ticks_without_command"] == len(without)
    return {"stable_mm": summary["tracking_rms_mm"]["stable"], "without_command": len(without),
            "ranges": r["gaps"]["ranges"], "recovered": summary["recording"]["recovered"],
            "loop_ms": summary["realtime"]["loop_latency_ms"], "late": summary["realtime"]["late_commands"]}


@pytest.mark.parametrize("impairment", ["clean links", "netem"])
def test_a_run_on_the_lab_network_equals_the_loopback_run(lab, loopback, impairment, monkeypatch, tmp_path):
    if impairment == "netem":
        try:
            lab.netem(*NETEM)
        except Refused as exc:
            pytest.skip(f"no tc netem on this machine ({exc}): the impaired links cannot be made")
    try:
        summary = run_up(monkeypatch, tmp_path / "lab", lab=lab)
    finally:
        lab.clear_netem()
    services = services_of(Path(summary["run_dir"]))
    assert services["tracker"]["argv"][:4] == ["ip", "netns", "exec", lab.device_ns]  # where each one ran
    assert services["controller"]["argv"][:4] == ["ip", "netns", "exec", lab.control_ns]
    on_lab, on_loopback = check_run(summary), check_run(loopback)
    print(f"\nlab network ({impairment}): stable {on_lab['stable_mm']:.2f} mm vs loopback "
          f"{on_loopback['stable_mm']:.2f} mm; loop {on_lab['loop_ms']} vs {on_loopback['loop_ms']}; late commands "
          f"{on_lab['late']} vs {on_loopback['late']}; ticks without a command {on_lab['without_command']} vs "
          f"{on_loopback['without_command']}")
    assert abs(on_lab["stable_mm"] - on_loopback["stable_mm"]) <= TOLERANCE * on_loopback["stable_mm"]


def test_the_device_sides_link_pulled_for_2_s_is_survived_recovered_and_counted(lab, monkeypatch, tmp_path):
    from run_files import UP_TOPICS
    from waiting import wait_for

    from common import messages as msg
    from common.bus import BusConfig
    from common.bus.zenoh_bus import ZenohBus

    pulled: dict[str, float] = {}

    def pull(out: Path) -> None:
        """Once the run is at PULL_TICK (seen from a session of the test's on the router): R's end of the device
        link down for 2 s, then up."""
        run_dir = wait_for(lambda: next(iter(out.glob("*/services.json")), None), 240.0, "services.json",
                           poll_s=0.1).parent
        router = wait_for(lambda: services_of(run_dir).get("router"), 60.0, "the router", poll_s=0.1)
        endpoint = router["argv"][router["argv"].index("--listen") + 1]
        with ZenohBus(BusConfig(connect=(endpoint,), connect_timeout_ms=-1)) as bus:
            states = bus.latest(UP_TOPICS.controller_state)

            def reached() -> bool:
                p = states.take()
                return p is not None and msg.decode(p, msg.ControllerState).tick >= PULL_TICK

            wait_for(reached, 240.0, f"tick {PULL_TICK}", poll_s=0.02)
        ip("link", "set", "dev", "d", "down", ns=lab.router_ns)
        pulled["down"] = time.monotonic()
        try:
            time.sleep(PULL_S)  # the pull itself
        finally:
            ip("link", "set", "dev", "d", "up", ns=lab.router_ns)
            pulled["up"] = time.monotonic()

    summary = run_up(monkeypatch, tmp_path / "pull", lab=lab, during=pull)
    assert pulled["up"] - pulled["down"] >= PULL_S
    numbers = check_run(summary)
    print(f"\ndevice link pulled for {PULL_S:g} s after tick {PULL_TICK}: {numbers['without_command']} ticks without "
          f"a command ({numbers['ranges']}); recovered {numbers['recovered']}, unrecovered 0; stable tracking "
          f"{numbers['stable_mm']:.2f} mm of the measured ticks; loop {numbers['loop_ms']}")
