"""``softsmith reference``: publishes ``controller/reference`` once per tick of the run (50 Hz), for a controller
started with ``--external-reference`` - a person guiding the arm, a planner, a recorded path.

    softsmith reference --trajectory figure_eight           # the built-in curves, centred where the arm is
    softsmith reference --csv path.csv                      # one row "x y z" (m) per tick
    my_wand_reader | softsmith reference --stdin            # lines "x y z" (m) as they come

Sources (one of):

- a **trajectory** (the default: the config's ``[trajectory]``, ``--trajectory NAME`` is an alias of
  ``trajectory.name``): the same curves as the controller's built-in reference, centred on the first pose the
  publisher sees (``--center X Y Z`` puts the centre elsewhere), their time counted from that pose's tick, with
  their exact rate. Started before the run, it gives the controller the built-in reference of the same config;
- ``--csv FILE``: positions ``x y z`` in m in the robot's base frame (the tracker's frame), one row per tick - a
  recorded wand path replayed at the run's rate; commas or blanks between the numbers, an optional header
  ``x_m,y_m,z_m``, ``#`` comments. A timed path (``t_s,x_m,y_m,z_m``) is the ``waypoints`` trajectory instead.
  After the last row the publisher ends and the controller holds the last position;
- ``--stdin``: the same lines as they arrive (a tracked wand, another program): each tick publishes the newest
  line that arrived since the previous tick (the ones it superseded are counted as ``skipped``); when none
  arrived nothing is published, so a guide that stops goes stale at the controller, which holds the last pose
  (``controller_service.reference_stale_after_s``). End of input ends the publisher.

The clock is the run's own: the publisher follows ``tracker/pose`` and, on the pose of tick k, publishes the
reference of tick k + 1, so it is there before the controller computes u_{k+1} - in real time and in lockstep
alike (a late one costs nothing: the controller extrapolates the previous sample with its rate). A point's rate
is the backward difference (p_k - p_j) / ((k - j) dt) from the previous point published (tick j); zero for the
first. The orientation is the first pose's (the controller tracks x and y). A ``RunControl("start")``, or ticks
that go back, start over: a new centre, a new first tick.

A line that is not three finite numbers is refused and counted (``bad_lines``), with one log line for the first
of a run of bad lines; the workspace is the controller's to check (``reference_max_offset_m``).

``--print`` publishes nothing: it writes the trajectory's positions as ``x y z`` lines on stdout, paced at 1/dt
for ``protocol.duration_s`` (``--duration``), around ``--center`` (required: there is no pose to centre on) - to
look at, or to pipe into ``softsmith reference --stdin`` through a filter of your own.
"""

from __future__ import annotations

import argparse
import io
import logging
import math
import sys
import threading
import time
from collections.abc import Iterable
from pathlib import Path
from typing import IO, Any, TextIO

import numpy as np

from common import config as cfg
from common import messages as msg
from common.bus import Bus
from common.errors import ConfigError, InputError
from common.service import CountingPublisher, Service, add_service_arguments, serve_args
from common.topics import Topics
from core.control.trajectories import Trajectory, make_trajectory
from core.run.config import RunConfig, run_config
from core.run.flags import add_run_flags, run_overrides

log = logging.getLogger("softsmith.reference")

SERVICE = "reference"
#: the header a CSV file may start with
CSV_HEADER = ("x_m", "y_m", "z_m")


def parse_point(line: str) -> np.ndarray | None:
    """The position (3,) in m of one line ``x y z`` (blanks or commas between), None for a blank line or a ``#``
    comment; InputError for anything else (not three numbers, NaN/Inf)."""
    text = line.split("#", 1)[0].replace(",", " ").split()
    if not text:
        return None
    if len(text) != 3:
        raise InputError(f"expected three numbers x y z (m), got {len(text)} field(s): {line.strip()!r}")
    try:
        point = np.array([float(v) for v in text])
    except ValueError as exc:
        raise InputError(f"not a number in {line.strip()!r}: {exc}") from exc
    if not np.isfinite(point).all():
        raise InputError(f"NaN or Inf in {line.strip()!r}")
    return point


def read_points_csv(path: str | Path) -> list[np.ndarray]:
    """Every position of a ``--csv`` file (module docstring); ConfigError naming the file and line otherwise."""
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except OSError as exc:
        raise ConfigError(f"reference file {path} unreadable: {exc}") from exc
    points = []
    for number, line in enumerate(lines, start=1):
        if not points and [h.strip() for h in line.split(",")] == list(CSV_HEADER):
            continue
        try:
            point = parse_point(line)
        except InputError as exc:
            raise ConfigError(f"reference file {path}, line {number}: {exc}") from exc
        if point is not None:
            points.append(point)
    if not points:
        raise ConfigError(f"reference file {path} holds no position")
    return points


class LineFeed:
    """Positions from a text stream read on a thread of its own (``--stdin``): :meth:`take` returns the newest
    that arrived since the previous call. ``bad_lines`` counts refused lines, ``skipped`` the positions a newer
    one superseded before they were taken; ``ended`` is set at the end of the stream."""

    def __init__(self, stream: TextIO) -> None:
        self._lock = threading.Lock()
        self._newest: np.ndarray | None = None
        self.bad_lines = 0
        self.skipped = 0
        self.ended = threading.Event()
        self._refusing = False
        self._thread = threading.Thread(target=self._read, args=(stream,), name="reference-stdin", daemon=True)
        self._thread.start()

    def _read(self, stream: TextIO) -> None:
        try:
            for line in stream:
                self.push_line(line)
        finally:
            self.ended.set()

    def push_line(self, line: str) -> None:
        try:
            point = parse_point(line)
        except InputError as exc:
            with self._lock:
                self.bad_lines += 1
                first = not self._refusing
                self._refusing = True
            if first:
                log.warning("reference: refused an input line: %s (further bad lines are counted until a good one)",
                            exc)
            return
        if point is None:
            return
        with self._lock:
            if self._newest is not None:
                self.skipped += 1
            self._newest = point
            self._refusing = False

    def take(self) -> np.ndarray | None:
        with self._lock:
            point, self._newest = self._newest, None
        return point

    @property
    def done(self) -> bool:
        """The stream ended and its last position was taken."""
        with self._lock:
            return self.ended.is_set() and self._newest is None


class ReferenceService(Service):
    """Publishes the reference of tick k + 1 on each pose of tick k (module docstring). ``source``: None for the
    config's trajectory, a list of positions (``--csv``), or a :class:`LineFeed` (``--stdin``); ``center_m`` moves
    the trajectory's centre (default: the first pose's position)."""

    name = SERVICE
    poll_on_arrival = True  # the reference of tick k + 1 should be out before the pose of k + 1 comes

    def __init__(self, bus: Bus, config: RunConfig, *, topics: Topics,
                 source: list[np.ndarray] | LineFeed | None = None, center_m: Iterable[float] | None = None) -> None:
        self.config = config
        self.dt_s = config.arm.dt_s
        self.center_m = None if center_m is None else _check_center(center_m)
        if isinstance(source, list) and not source:
            raise ConfigError("reference: an empty list of positions")
        self.source = source
        self._next_row = 0  # --csv: the row the next tick takes
        self.decode = msg.DecodeCounter()
        self._poses = bus.latest(topics.pose)
        self._control = bus.queue(topics.run_control, 64)
        self._pub = CountingPublisher(bus.publisher(topics.reference))
        self.runs = 0
        self._new_run()

    @property
    def kind(self) -> str:
        if self.source is None:
            return f"trajectory {self.config.trajectory.name}"
        return "csv" if isinstance(self.source, list) else "stdin"

    def _new_run(self) -> None:
        self._centre: np.ndarray | None = None  # the first pose (6,), centre moved to center_m if given
        self._first_tick = 0
        self._trajectory: Trajectory | None = None
        self._last_tick: int | None = None
        self._last_point: tuple[int, np.ndarray] | None = None  # (tick, position) of the previous point sent

    def poll(self, now_s: float) -> bool:
        if self.finished:  # the input is used up: the loop is ending
            return False
        busy = False
        for _key, payload in self._control.drain():
            m = self.decode.decode(payload, msg.RunControl)
            if m is not None and m.command == "start":
                self._new_run()
                busy = True
        if isinstance(self.source, LineFeed) and self.source.done:
            self.finished = True  # the input ended and its last line went out
        payload = self._poses.take()
        if payload is None:
            return busy
        pose = self.decode.decode(payload, msg.Pose)
        if pose is None:
            return True
        if self._last_tick is not None and pose.tick < self._last_tick:
            log.info("reference: ticks went back (%d -> %d): a new run, a new centre", self._last_tick, pose.tick)
            self._new_run()
        if self._last_tick is None or pose.tick > self._last_tick:
            self._last_tick = pose.tick
            self._publish_after(pose)
        return True

    def _publish_after(self, pose: msg.Pose) -> None:
        if self._centre is None:
            self._start(pose)
        assert self._centre is not None
        k = pose.tick + 1
        if self._trajectory is not None:
            r, r_dot = self._trajectory.sample((k - self._first_tick) * self.dt_s)
        else:
            point = self._next_point()
            if point is None:
                return
            r, r_dot = point_reference(k, point, self._centre, self._last_point, self.dt_s)
            self._last_point = (k, point)
        self._pub.put(msg.encode(msg.Reference(k, time.time_ns(), pose=r, rate=r_dot)))

    def _start(self, pose: msg.Pose) -> None:
        centre = pose.to_vector()
        if self.center_m is not None:
            centre[:3] = self.center_m
        self._centre, self._first_tick = centre, pose.tick
        self.runs += 1
        if self.source is None:
            self._trajectory = make_trajectory(self.config.trajectory, centre)
        log.info("reference: %s from tick %d, centre %s m", self.kind, pose.tick + 1, np.round(centre[:3], 4).tolist())

    def _next_point(self) -> np.ndarray | None:
        if isinstance(self.source, list):
            point = self.source[self._next_row]
            self._next_row += 1
            if self._next_row == len(self.source):
                self.finished = True  # the last row is out: the loop ends after this pass
            return point
        assert isinstance(self.source, LineFeed)
        point = self.source.take()
        if point is None and self.source.done:
            self.finished = True
        return point

    def idle_wait_s(self, now_s: float) -> float:
        """Nothing to do until a pose arrives (it wakes the loop)."""
        return math.inf

    def status(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "service": self.name,
            "source": self.kind,
            "published": self._pub.count,
            "last_tick": self._last_tick,
            "centre_m": None if self._centre is None else self._centre[:3].tolist(),
            "rejected_messages": self.decode.rejected,
        }
        if isinstance(self.source, LineFeed):
            out |= {"bad_lines": self.source.bad_lines, "skipped": self.source.skipped}
        return out


def point_reference(k: int, point: np.ndarray, centre: np.ndarray, previous: tuple[int, np.ndarray] | None,
                    dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """The reference (6,) and its rate (6,) of a position ``point`` (3,) for tick ``k``: the ``centre`` pose (6,)
    with its position replaced, and the rate (p_k - p_j) / ((k - j) dt) from the ``previous`` point sent (tick j,
    position; zero for the first) - the rule of ``--csv`` and ``--stdin``, and of the ROS 2 bridge's reference."""
    r = centre.copy()
    r[:3] = point
    r_dot = np.zeros(6)
    if previous is not None:
        j, p_j = previous
        r_dot[:3] = (point - p_j) / ((k - j) * dt_s)
    return r, r_dot


def _check_center(center_m: Iterable[float]) -> np.ndarray:
    c = np.asarray(tuple(center_m), dtype=float)
    if c.shape != (3,) or not np.isfinite(c).all():
        raise ConfigError(f"--center must be three finite numbers x y z (m), got {center_m!r}")
    return c


# ---------------------------------------------------------------------------------------------------
# --print: the trajectory's positions on stdout


def print_trajectory(config: RunConfig, center_m: Iterable[float], out: IO[str], *, pace: bool = True) -> int:
    """Write ``x y z`` (m) of the configured trajectory around ``center_m`` once per tick for the run's length,
    paced at 1/dt on the wall clock unless ``pace`` is False; returns the number of lines written (stops quietly
    when the reader goes away)."""
    centre = np.zeros(6)
    centre[:3] = _check_center(center_m)
    trajectory = make_trajectory(config.trajectory, centre)
    dt_s = config.arm.dt_s
    start = time.monotonic()
    for k in range(config.n_ticks):
        if pace:
            delay = start + k * dt_s - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        r, _ = trajectory.sample(k * dt_s)
        try:
            out.write(f"{r[0]:.6f} {r[1]:.6f} {r[2]:.6f}\n")
            out.flush()
        except BrokenPipeError:
            return k
    return config.n_ticks


# ---------------------------------------------------------------------------------------------------
# CLI


def add_reference_arguments(parser: argparse.ArgumentParser) -> None:
    add_service_arguments(parser)
    add_run_flags(parser, ("trajectory", "duration"))
    source = parser.add_mutually_exclusive_group()
    source.add_argument("--csv", metavar="FILE", help="positions x y z (m), one row per tick")
    source.add_argument("--stdin", action="store_true", help="positions x y z (m), one line each, as they arrive")
    parser.add_argument("--center", nargs=3, type=float, metavar=("X", "Y", "Z"),
                        help="the trajectory's centre in m (default: the first pose's position)")
    parser.add_argument("--print", action="store_true",
                        help="write the trajectory's positions on stdout at 1/dt, publish nothing (needs --center)")


def reference(args: argparse.Namespace) -> int:
    config = run_config(cfg.read_tables(args.config, run_overrides(args)))
    if args.print:
        if args.csv or args.stdin or args.center is None:
            raise ConfigError("--print writes the configured trajectory: it needs --center X Y Z and takes no "
                              "--csv/--stdin")
        print_trajectory(config, args.center, sys.stdout)
        return 0
    source: list[np.ndarray] | LineFeed | None = None
    if args.csv:
        source = read_points_csv(args.csv)
    elif args.stdin:
        source = LineFeed(io.TextIOWrapper(sys.stdin.buffer, encoding="utf-8", line_buffering=True))
    topics = Topics(args.robot)
    return serve_args(args, lambda bus: ReferenceService(bus, config, topics=topics, source=source,
                                                         center_m=args.center))
