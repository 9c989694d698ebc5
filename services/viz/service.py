"""The viewer service: everything under ``softsmith/<robot>/`` -> a Rerun recording.

    softsmith viz --rrd runs/live.rrd                 (a file to open later: ``rerun runs/live.rrd``)
    softsmith viz --viewer rerun+http://127.0.0.1:9876/proxy
                                                      (live, to a Rerun viewer already open: ``rerun`` on a desktop)
    softsmith viz --serve --web-port 9090             (a live web viewer on http://127.0.0.1:9090)

The loop drains one queue on ``Topics.all()``, decodes each payload with ``decode_any`` and hands it to
:class:`~services.viz.logging.RunLogger`, which logs it at its source tick. A bad payload (not a
message, a message on a key that carries another type, a key that is not a stream) is counted by
reason and logged once per reason; it never stops the service. The service declares the liveliness
token ``viz/alive`` (last, so "alive" means "ready") and answers ``viz/config`` queries with its
parameters, counters and viewer URLs as JSON (read-only: a query with a payload gets an error reply).

The queue is a recovering one (``Bus.queue(..., recover=True)``): what a router restart or a short disconnection
kept from the viewer is fetched again from the publishers' caches and logged at its own tick; the counters say
how many samples came that way (``recovered``) and how many could not (``unrecovered``).

A sink that fails (the .rrd file's disk full or gone: Rerun's file writer stops, logs an error and drops what
follows; ``flush`` raises) does not stop the service: every :data:`SINK_CHECK_S` the loop flushes the recording,
and the first failure is said once (a warning with Rerun's reason) and kept in the counters (``sink_error``);
from then on every message logged is counted in ``unsaved`` - the live viewers, if any, still get them.

Sinks, any together: a ``FileSink`` when ``rrd_path`` is set; a ``GrpcSink`` (the SDK's gRPC client) per
``viewer_urls`` entry - the usual Rerun workflow: ``rerun`` runs on a desktop and listens on
``rerun+http://HOST:9876/proxy``, the logging process connects to it; with ``serve_grpc`` a ``GrpcServerSink``
and a web viewer, bound to ``serve_bind`` (127.0.0.1 unless a lab network needs more; see
docs/lab-deployment.md for the caveat and an SSH tunnel instead). A viewer URL is checked when the service
starts: nothing listening there is an error at once, because rerun's client would otherwise buffer the whole
run in memory for a viewer that never comes (and block ~5 s at exit).

Memory stays bounded for a service that runs for hours (what the 10-minute soak checks):

- the file sink writes **no RRD footer** unless ``rrd_footer`` is set. Rerun 0.41's footer is a manifest
  of every chunk, which the sink keeps in memory until the file is closed; at 50 Hz the SDK's
  micro-batcher cuts ~130 chunks/s of this stream (about one per entity and 200 ms flush), and that manifest
  grew the process by 8.8 MB/min (RunLogger with a recorded run's messages, paced at 50 Hz) and 7.8 MB/min
  (pure rerun, ``bench/viz_memory.py``); flat without the footer.
  The file is still a valid recording (``rerun`` and ``RrdReader.stream()`` read it; ``rerun rrd
  optimize run.rrd -o out.rrd`` compacts it and adds the footer afterwards);
- the gRPC server keeps at most ``server_memory_limit`` of history for viewers that connect late
  (rerun's default is 1 GiB; the oldest data goes first, static data stays).

The web viewer is the ``rerun`` binary of the rerun-sdk wheel run as ``rerun --serve-web --bind
127.0.0.1 <grpc url>`` (it only serves the viewer's HTML/Wasm and opens no window), because
``rr.serve_web_viewer`` in 0.41 binds every interface and has no bind parameter (rerun issue #5882).
It is started with ``subprocess`` (fork+exec without running Python in the child, which does not
disturb an open Zenoh session). On stop the recording is flushed and disconnected (the file is
complete; its footer too, with ``rrd_footer``) and the web viewer is terminated.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import ipaddress
import json
import logging
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.parse
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import rerun as rr

from common.bus import Bus, BusConfig
from common.bus.zenoh_bus import ZenohBus
from common.errors import BusError, ConfigError, InputError, SoftsmithError
from common.messages import MessageRejected, Pose, decode_any
from common.topics import Topics, check_name
from services.viz.blueprint import make_blueprint
from services.viz.logging import RunLogger

log = logging.getLogger("softsmith.viz")

SERVICE = "viz"
LOOPBACK = "127.0.0.1"
#: longest wait for a message before the loop answers queries and checks the stop flag (s)
POLL_S = 0.05
#: how long the web viewer / gRPC server may take to start listening (s)
SERVE_TIMEOUT_S = 15.0
#: rejection reasons of the service itself (the decoder's are common.messages.REASONS)
UNKNOWN_KEY = "unknown_key"  # a key under the robot's namespace that is not a data stream
WRONG_TOPIC = "wrong_topic"  # a valid message on a key that carries another type
UNLOGGABLE = "unloggable"  # RunLogger refused it (no entity for the type)
#: a memory size as rerun parses it: a positive amount with a unit, or a percentage of the RAM
_MEMORY_LIMIT_RE = re.compile(r"[1-9][0-9]*(?:[KMGT]i?B|B|%)")
#: a Rerun viewer's gRPC address, as the SDK's client takes it (with the port: it is checked at start)
_VIEWER_URL_RE = re.compile(r"rerun(?:\+https?)?://(?P<host>\[[0-9A-Fa-f:.]+\]|[^/:\[\]]+):(?P<port>[0-9]{1,5})/proxy")
#: how long the start-up check waits for a viewer's port to answer (s)
VIEWER_CONNECT_TIMEOUT_S = 2.0
#: how often the loop flushes the recording to find out whether its sinks still write (s)
SINK_CHECK_S = 1.0
#: the longest that flush may take (s)
SINK_FLUSH_TIMEOUT_S = 2.0


def viewer_address(url: str) -> tuple[str, int]:
    """(host, port) of a viewer URL ``rerun+http://HOST:PORT/proxy`` (also ``rerun://``, ``rerun+https://``);
    ConfigError otherwise."""
    m = _VIEWER_URL_RE.fullmatch(url) if isinstance(url, str) else None
    if m is None or not 0 < int(m["port"]) <= 65535:
        raise ConfigError(f"viewer URL {url!r} is not like rerun+http://HOST:PORT/proxy (what `rerun` prints when "
                          "it starts; its default is rerun+http://127.0.0.1:9876/proxy)")
    return m["host"].strip("[]"), int(m["port"])


def check_viewer_listening(url: str, timeout_s: float = VIEWER_CONNECT_TIMEOUT_S) -> None:
    """BusError unless something accepts a TCP connection at the viewer URL's host and port."""
    host, port = viewer_address(url)
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return
    except OSError as exc:
        raise BusError(f"no Rerun viewer answers at {url} ({exc}): start one there first (`rerun` listens on "
                       "port 9876 by default), or leave out --viewer") from exc


@dataclass(frozen=True)
class VizParams:
    """Viewer service parameters.

    ``rrd_path``: write the recording there ("" = no file); ``rrd_footer``: end the file with Rerun's
    chunk manifest (faster random access, but memory grows with every chunk until the file is closed:
    for short runs only). ``viewer_urls``: stream it live to these running Rerun viewers
    (``rerun+http://HOST:PORT/proxy``). ``serve_grpc``: also serve it live on ``serve_bind`` (an IP address;
    gRPC on ``grpc_port``, web viewer on ``web_port``; 0 = a free port; the URL is printed, logged and in the
    config query), keeping at most
    ``server_memory_limit`` (e.g. "256MiB", "5%" of the RAM) for viewers that connect late. ``dt_s``
    maps ticks to the time timeline, ``delay_ticks`` is the predictor's horizon D (modelling error),
    ``queue_capacity`` bounds the receive queue, ``history_ticks`` the pairing buffers.
    """

    rrd_path: str = ""
    rrd_footer: bool = False
    viewer_urls: tuple[str, ...] = ()
    serve_grpc: bool = False
    serve_bind: str = LOOPBACK
    server_memory_limit: str = "256MiB"
    grpc_port: int = 0
    web_port: int = 0
    robot: str = "sim0"
    dt_s: float = 0.02
    delay_ticks: int = 7
    queue_capacity: int = 4096
    history_ticks: int = 256

    def __post_init__(self) -> None:
        if not isinstance(self.rrd_path, str):
            raise ConfigError(f"viz.rrd_path must be a string, got {self.rrd_path!r}")
        if not isinstance(self.viewer_urls, tuple):
            raise ConfigError(f"viz.viewer_urls must be a tuple of URLs, got {self.viewer_urls!r}")
        for url in self.viewer_urls:
            viewer_address(url)
        if len(set(self.viewer_urls)) != len(self.viewer_urls):
            raise ConfigError(f"viz.viewer_urls: a viewer given twice in {list(self.viewer_urls)}")
        try:
            ipaddress.ip_address(self.serve_bind)
        except ValueError as exc:
            raise ConfigError(f"viz.serve_bind must be an IP address (127.0.0.1, 0.0.0.0, ...), got "
                              f"{self.serve_bind!r}") from exc
        for name in ("rrd_footer", "serve_grpc"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"viz.{name} must be true/false, got {getattr(self, name)!r}")
        # rerun accepts any string here and silently falls back to its default: check it ourselves
        if not isinstance(self.server_memory_limit, str) or not _MEMORY_LIMIT_RE.fullmatch(self.server_memory_limit):
            raise ConfigError(f"viz.server_memory_limit must be like '256MiB', '1GB' or '5%', "
                              f"got {self.server_memory_limit!r}")
        for name in ("grpc_port", "web_port"):
            port = getattr(self, name)
            if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
                raise ConfigError(f"viz.{name} must be an integer 0-65535 (0 = a free port), got {port!r}")
        check_name(self.robot, "viz.robot")
        if not self.dt_s > 0:
            raise ConfigError(f"viz.dt_s must be > 0, got {self.dt_s}")
        for name in ("delay_ticks", "queue_capacity", "history_ticks"):
            value = getattr(self, name)
            low = self.delay_ticks + 1 if name == "history_ticks" else 1  # delay_ticks is checked first
            if isinstance(value, bool) or not isinstance(value, int) or not value >= low:
                raise ConfigError(f"viz.{name} must be an integer >= {low}, got {value!r}")


@dataclass
class VizCounters:
    """What the loop saw: payloads received, messages logged, rejections by reason, queue drops; samples that
    came from a publisher's cache (``recovered``) and that never came (``unrecovered``); the first failure of a
    sink (``sink_error``, "" while they all write) and the messages logged since (``unsaved``)."""

    received: int = 0
    logged: int = 0
    rejected: dict[str, int] = field(default_factory=dict)
    dropped: int = 0
    recovered: int = 0
    unrecovered: int = 0
    sink_error: str = ""
    unsaved: int = 0

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    def as_dict(self) -> dict[str, Any]:
        return {
            "received": self.received,
            "logged": self.logged,
            "rejected": dict(self.rejected),
            "rejected_total": self.rejected_total,
            "dropped": self.dropped,
            "recovered": self.recovered,
            "unrecovered": self.unrecovered,
            "sink_error": self.sink_error,
            "unsaved": self.unsaved,
        }


# ---------------------------------------------------------------------------------------------------
# serving on loopback


def free_port_on(bind: str, port: int = 0) -> int:
    """``port`` if it is free on the address ``bind`` (BusError otherwise), or a free one for 0.

    The port is released before the server binds it; another process could take it in between.
    """
    family = socket.AF_INET6 if ipaddress.ip_address(bind).version == 6 else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        try:
            s.bind((bind, port))
        except OSError as exc:
            raise BusError(f"port {port} on {bind} is not free: {exc}") from exc
        return int(s.getsockname()[1])


def loopback_port(port: int = 0) -> int:
    """:func:`free_port_on` 127.0.0.1."""
    return free_port_on(LOOPBACK, port)


def advertised_host(bind: str) -> str:
    """The host a browser is told to use for a server bound to ``bind``: the address itself, or this machine's
    name for a wildcard bind (0.0.0.0, ::), which no client can connect to."""
    address = ipaddress.ip_address(bind)
    if address.is_unspecified:
        return socket.getfqdn()
    return f"[{bind}]" if address.version == 6 else bind


def _connect_host(bind: str) -> str:
    """Where this process reaches a server bound to ``bind`` (loopback for a wildcard bind)."""
    address = ipaddress.ip_address(bind)
    if address.is_unspecified:
        return "::1" if address.version == 6 else LOOPBACK
    return bind


def _listening(host: str, port: int) -> bool:
    try:
        with socket.create_connection((host, port), timeout=0.2):
            return True
    except OSError:
        return False


def _wait_listening(bind: str, port: int, what: str, alive: Any = None) -> None:
    host = _connect_host(bind)
    deadline = time.monotonic() + SERVE_TIMEOUT_S
    while not _listening(host, port):
        if alive is not None and not alive():
            raise BusError(f"{what} exited before listening on {bind}:{port}")
        if time.monotonic() > deadline:
            raise BusError(f"{what} is not listening on {bind}:{port} after {SERVE_TIMEOUT_S:g} s")
        time.sleep(0.05)


def rerun_binary() -> Path:
    """The ``rerun`` executable shipped in the rerun-sdk wheel (package ``rerun_cli``)."""
    spec = importlib.util.find_spec("rerun_cli")
    if spec is None or spec.origin is None:
        raise BusError("the rerun-sdk wheel's rerun_cli package is missing: cannot serve the web viewer")
    path = Path(spec.origin).parent / ("rerun.exe" if sys.platform.startswith("win") else "rerun")
    if not path.is_file():
        raise BusError(f"rerun binary not found at {path}: cannot serve the web viewer")
    return path


class WebViewer:
    """The Rerun web viewer served on ``bind``:``port``, showing the gRPC server at ``grpc_url`` (the browser
    connects to that URL itself, so it must be one the browser can reach)."""

    def __init__(self, grpc_url: str, port: int, bind: str = LOOPBACK):
        self.grpc_url = grpc_url
        self.port = port
        self.bind = bind
        cmd = [
            str(rerun_binary()),
            "--serve-web",
            "--bind",
            bind,
            "--web-viewer-port",
            str(port),
            grpc_url,
        ]
        self._proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
        try:
            _wait_listening(bind, port, "the rerun web viewer", alive=lambda: self._proc.poll() is None)
        except BusError:
            self.stop()
            raise

    @property
    def url(self) -> str:
        """The address to open in a browser (it connects the viewer to the gRPC server)."""
        host = advertised_host(self.bind)
        return f"http://{host}:{self.port}/?url={urllib.parse.quote(self.grpc_url, safe='')}"

    @property
    def pid(self) -> int:
        return self._proc.pid

    def stop(self) -> None:
        """Terminate the viewer process (kill it if it does not exit within 5 s)."""
        if self._proc.poll() is not None:
            return
        self._proc.terminate()
        try:
            self._proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait(timeout=5.0)


# ---------------------------------------------------------------------------------------------------
# the service loop


class _Viz:
    """State of one run of the loop (kept in one place so the query handler can report it)."""

    def __init__(self, bus: Bus, params: VizParams):
        self.bus = bus
        self.params = params
        self.topics = Topics(params.robot)
        self.types = self.topics.message_types()
        self.kinds = {key: name for name, key in self.topics.streams().items()}
        self.counters = VizCounters()
        self.urls: dict[str, str] = {}
        self._warned: set[str] = set()
        self.logger: RunLogger | None = None
        self.framed = False  # the blueprint framed on the first pose was sent

    def reject(self, reason: str, key: str, text: str) -> None:
        self.counters.rejected[reason] = self.counters.rejected.get(reason, 0) + 1
        if reason not in self._warned:
            self._warned.add(reason)
            log.warning(
                "viz: dropped a payload on %s (%s): %s; further %s rejections are only counted",
                key,
                reason,
                text,
                reason,
            )

    def handle(self, items: list[tuple[str, bytes]]) -> None:
        assert self.logger is not None
        for key, payload in items:
            self.counters.received += 1
            expected = self.types.get(key)
            if expected is None:
                self.reject(UNKNOWN_KEY, key, "not a softsmith data stream")
                continue
            try:
                msg = decode_any(payload)
            except MessageRejected as exc:
                self.reject(exc.reason, key, str(exc))
                continue
            if type(msg) is not expected:
                self.reject(WRONG_TOPIC, key, f"a {msg.TYPE} message where {expected.__name__} is carried")
                continue
            try:
                self.logger.log(self.kinds[key], msg)
            except InputError as exc:
                self.reject(UNLOGGABLE, key, str(exc))
                continue
            self.counters.logged += 1
            self.counters.unsaved += bool(self.counters.sink_error)
            if not self.framed and isinstance(msg, Pose):
                self.framed = True
                self.logger.recording.send_blueprint(make_blueprint(msg.position_m), make_active=True,
                                                     make_default=True)

    def check_sinks(self) -> None:
        """Flush the recording: a sink that stopped writing makes it raise. Said once; counted from then on."""
        assert self.logger is not None
        if self.counters.sink_error:
            return
        try:
            self.logger.recording.flush(timeout_sec=SINK_FLUSH_TIMEOUT_S)
        except RuntimeError as exc:
            self.counters.sink_error = str(exc)
            log.warning("viz: a sink of the recording stopped writing (%s; %s): the viewer goes on, and what it logs "
                        "from now on is counted as unsaved", exc, ", ".join(f"{k} {v}" for k, v in self.urls.items()))

    def answer_config(self, payload: bytes | None) -> bytes:
        if payload:
            raise ConfigError("viz: the configuration is read-only here; restart the service to change it")
        return json.dumps(
            {
                "service": SERVICE,
                "params": dataclasses.asdict(self.params),
                "counters": self.counters.as_dict(),
                "urls": self.urls,
            }
        ).encode()


def run_viz(bus: Bus, params: VizParams, stop: threading.Event,
            announce: Callable[[str], None] | None = None) -> VizCounters:
    """Log everything under ``softsmith/<robot>/`` to the sinks of ``params`` until ``stop`` is set.

    Set-up order: viewers checked, sinks and blueprint, web viewer (its URL given to ``announce``, e.g.
    printed on the console), receive queue, config queryable, then the ``viz/alive`` token (so a live token
    means ready). The first pose re-sends the blueprint framed on it (:func:`make_blueprint`). After ``stop``
    the queue is drained once more, the recording flushed and disconnected, the web viewer stopped. Returns
    the counters. ConfigError when there is nothing to write to (no ``rrd_path``, viewer or ``serve_grpc``);
    BusError when a viewer does not answer, a port is taken or the web viewer does not start.
    """
    if not params.rrd_path and not params.serve_grpc and not params.viewer_urls:
        raise ConfigError("viz: nothing to show to: give an .rrd path (--rrd FILE), --viewer URL and/or --serve")
    for url in params.viewer_urls:
        check_viewer_listening(url)
    state = _Viz(bus, params)
    recording = rr.RecordingStream(f"softsmith-{params.robot}")
    web: WebViewer | None = None
    entities: list[Any] = []
    try:
        sinks: list[Any] = []
        if params.rrd_path:
            path = Path(params.rrd_path)
            path.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(path, write_footer=params.rrd_footer))
            state.urls["rrd"] = str(path)
        for url in params.viewer_urls:
            sinks.append(rr.GrpcSink(url))
        if params.viewer_urls:
            state.urls["viewers"] = list(params.viewer_urls)
        grpc_port = 0
        bind = params.serve_bind
        if params.serve_grpc:
            grpc_port = free_port_on(bind, params.grpc_port)
            server = rr.GrpcServerSink(bind_ip=bind, port=grpc_port, server_memory_limit=params.server_memory_limit)
            sinks.append(server)
            state.urls["grpc"] = f"rerun+http://{advertised_host(bind)}:{grpc_port}/proxy"
        recording.set_sinks(*sinks, default_blueprint=make_blueprint())
        if params.serve_grpc:
            _wait_listening(bind, grpc_port, "the rerun gRPC server")
            web = WebViewer(state.urls["grpc"], free_port_on(bind, params.web_port), bind)
            state.urls["web"] = web.url
            log.info("viz: web viewer at %s", web.url)
            if announce is not None:
                announce(web.url)
        state.logger = RunLogger(
            recording, dt_s=params.dt_s, delay_ticks=params.delay_ticks, history_ticks=params.history_ticks
        )
        queue = bus.queue(state.topics.all(), params.queue_capacity, recover=True)
        entities.append(queue)
        entities.append(bus.queryable(state.topics.config(SERVICE), state.answer_config))
        entities.append(bus.liveliness_token(state.topics.alive(SERVICE)))
        log.info(
            "viz: logging %s to %s", state.topics.all(), ", ".join(f"{k} {v}" for k, v in state.urls.items())
        )
        checked_s = time.monotonic()
        while not stop.is_set():
            state.handle(queue.wait(POLL_S))
            state.counters.dropped = queue.dropped
            state.counters.recovered, state.counters.unrecovered = queue.recovered, queue.missed
            if time.monotonic() - checked_s >= SINK_CHECK_S:
                state.check_sinks()
                checked_s = time.monotonic()
            bus.poll_queries()
        # what had arrived before the stop (bounded: at most a few queue-fulls)
        for _ in range(8):
            items = queue.drain()
            if not items:
                break
            state.handle(items)
        state.counters.dropped = queue.dropped
        state.counters.recovered, state.counters.unrecovered = queue.recovered, queue.missed
    finally:
        for entity in reversed(entities):
            try:
                entity.close()
            except SoftsmithError as exc:  # e.g. the bus was closed under us; nothing left to undeclare
                log.debug("viz: closing %s: %s", type(entity).__name__, exc)
        try:
            recording.flush(timeout_sec=5.0)
        except (
            RuntimeError
        ) as exc:  # a sink died (e.g. the gRPC server thread); the file sink is still closed
            log.warning("viz: flushing the recording: %s", exc)
        recording.disconnect()
        if web is not None:
            web.stop()
    log.info("viz: stopped; %s", json.dumps(state.counters.as_dict()))
    return state.counters


# ---------------------------------------------------------------------------------------------------
# CLI


def add_viz_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``softsmith viz``."""
    parser.add_argument("--rrd", default="", metavar="FILE",
                        help="write the recording to this .rrd file (default: none, only the live viewers)")
    parser.add_argument(
        "--rrd-footer",
        action="store_true",
        help="end the .rrd with rerun's chunk manifest (memory grows with the run: short runs only)",
    )
    parser.add_argument(
        "--viewer", action="append", default=[], metavar="URL",
        help="stream live to a Rerun viewer that is already running, e.g. rerun+http://127.0.0.1:9876/proxy "
        "(what `rerun` prints when it starts; repeatable; beside or instead of --rrd)",
    )
    parser.add_argument(
        "--serve", action="store_true",
        help="serve a live web viewer (and its gRPC server) on --bind; its URL is printed on stdout",
    )
    parser.add_argument(
        "--bind", default=LOOPBACK, metavar="ADDR",
        help=f"--serve: the address to listen on (default {LOOPBACK}; 0.0.0.0 opens it to the network: "
        "read docs/lab-deployment.md first)",
    )
    parser.add_argument(
        "--grpc-port", type=int, default=0, metavar="N", help="gRPC port (default: a free one)"
    )
    parser.add_argument(
        "--web-port", type=int, default=0, metavar="N", help="web viewer port (default: a free one)"
    )
    parser.add_argument(
        "--server-memory-limit",
        default=VizParams.server_memory_limit,
        metavar="SIZE",
        help=f"--serve: history kept for late viewers (default {VizParams.server_memory_limit})",
    )
    parser.add_argument("--robot", default="sim0", metavar="NAME", help="robot namespace (default sim0)")
    parser.add_argument("--dt", type=float, default=0.02, metavar="S", help="tick period in s (default 0.02)")
    parser.add_argument("--horizon-ticks", type=int, default=7, metavar="D",
                        help="the predictor's horizon: the modelling error compares its correction with x_{k+D} - x_k "
                             "(default 7; softsmith up passes predictor.horizon_ticks)")
    parser.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="Zenoh endpoint tcp/HOST:PORT to connect to (repeatable; default from "
        "SOFTSMITH_ZENOH_CONNECT or tcp/127.0.0.1:7447)",
    )


def viz(args: argparse.Namespace) -> int:
    """``softsmith viz``: run the viewer service until SIGINT/SIGTERM."""
    params = VizParams(
        rrd_path=args.rrd,
        rrd_footer=args.rrd_footer,
        viewer_urls=tuple(args.viewer),
        serve_grpc=args.serve,
        serve_bind=args.bind,
        server_memory_limit=args.server_memory_limit,
        grpc_port=args.grpc_port,
        web_port=args.web_port,
        robot=args.robot,
        dt_s=args.dt,
        delay_ticks=args.horizon_ticks,
    )
    config = BusConfig.resolve(args.connect)  # the command line wins over the environment
    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        log.info("viz: signal %s: stopping", signal.Signals(signum).name)
        stop.set()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        with ZenohBus(config) as bus:
            counters = run_viz(bus, params, stop, announce=lambda url: print(f"viz: web viewer at {url}",
                                                                               flush=True))
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    print(json.dumps({"viz": counters.as_dict(), "rrd": params.rrd_path or None}))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m services.viz.service ...`` (same as ``softsmith viz ...``)."""
    parser = argparse.ArgumentParser(prog="softsmith viz", description=__doc__.splitlines()[0])
    add_viz_arguments(parser)
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
        stream=sys.stderr,
    )
    try:
        return viz(args)
    except SoftsmithError as exc:
        print(f"softsmith viz: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
