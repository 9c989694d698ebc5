"""Zenoh session parameters (:class:`BusConfig`), explicit endpoints and their environment overrides.

Pure data: no Zenoh import (:mod:`common.bus.zenoh_bus` turns a BusConfig into a ``zenoh.Config``).

The precedence of a process's session (:meth:`BusConfig.resolve`; ``docs/configuration.md``): the defaults here
<- the ``SOFTSMITH_ZENOH_*`` environment <- the command line's endpoints (``--connect``): the command line wins.
The session's keys are not config-file keys (no table of :data:`common.config.TABLES` holds them).
"""

from __future__ import annotations

import dataclasses
import ipaddress
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from common.errors import ConfigError

ENV_MODE = "SOFTSMITH_ZENOH_MODE"
ENV_CONNECT = "SOFTSMITH_ZENOH_CONNECT"
ENV_LISTEN = "SOFTSMITH_ZENOH_LISTEN"
ENV_CONFIG_FILE = "SOFTSMITH_ZENOH_CONFIG_FILE"
MODES = ("client", "peer", "router")
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"

_ENDPOINT_RE = re.compile(
    r"(?P<proto>tcp|tls)/(?P<host>\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9][A-Za-z0-9.-]*):(?P<port>[0-9]{1,5})"
)


def check_endpoint(endpoint: object, *, listen: bool) -> str:
    """Return ``endpoint`` if it is an explicit ``tcp/HOST:PORT`` or ``tls/HOST:PORT`` (port 1-65535),
    else ConfigError.

    Rejected: other protocols, a missing or zero port (a random port is not explicit), Zenoh endpoint
    metadata (``?``/``#``), multicast addresses, and the unspecified address (``0.0.0.0``, ``[::]``)
    as a connect target. (A TLS client checks the router's certificate against the HOST it connects
    to, so a ``tls/`` HOST must be a name or address the router's certificate carries.)
    """
    if not isinstance(endpoint, str):
        raise ConfigError(f"endpoint {endpoint!r} must be a string like {DEFAULT_ENDPOINT!r}")
    m = _ENDPOINT_RE.fullmatch(endpoint)
    if m is None:
        raise ConfigError(
            f"endpoint {endpoint!r} is not an explicit tcp/HOST:PORT or tls/HOST:PORT "
            f"like {DEFAULT_ENDPOINT!r}"
        )
    port = int(m["port"])
    if not 1 <= port <= 65535:
        raise ConfigError(f"endpoint {endpoint!r}: port must be 1-65535 (a random port 0 is not explicit)")
    host = m["host"].strip("[]")
    try:
        addr = ipaddress.ip_address(host)
    except ValueError:
        return endpoint  # a host name
    if addr.is_multicast:
        raise ConfigError(f"endpoint {endpoint!r}: multicast addresses are not allowed")
    if addr.is_unspecified and not listen:
        raise ConfigError(f"endpoint {endpoint!r}: cannot connect to the unspecified address")
    return endpoint


@dataclass(frozen=True)
class BusConfig:
    """Zenoh session parameters.

    ``mode``: "client" (default; talks through a router), "peer" or "router". ``connect``/``listen``:
    explicit ``tcp/HOST:PORT`` (or ``tls/HOST:PORT``) endpoints. ``connect_timeout_ms``: how long the open
    waits for the connect endpoints (-1 = forever; a client with 0 fails at once). A peer's open returns after
    it either way and keeps trying the endpoints it has not reached in the background (Zenoh gives up on them
    for good when the timeout is 0, so a peer's must be > 0). ``multicast_scouting`` and
    ``gossip_scouting`` stay False except on purpose: a peer or router then links exactly with the endpoints
    it is given (gossip would have peers learn of each other through the router and connect on their own).
    ``zenoh_config_file``: a Zenoh JSON5 config read first (TLS certificates, access control); the keys above
    are set over it. Any ``tls/`` endpoint needs one.
    """

    mode: str = "client"
    connect: tuple[str, ...] = (DEFAULT_ENDPOINT,)
    listen: tuple[str, ...] = ()
    multicast_scouting: bool = False
    gossip_scouting: bool = False
    connect_timeout_ms: int = 5000
    zenoh_config_file: str = ""

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"bus.mode {self.mode!r} not in {MODES}")
        for e in self.connect:
            check_endpoint(e, listen=False)
        for e in self.listen:
            check_endpoint(e, listen=True)
        if isinstance(self.connect_timeout_ms, bool) or not isinstance(self.connect_timeout_ms, int):
            raise ConfigError(f"bus.connect_timeout_ms must be an integer, got {self.connect_timeout_ms!r}")
        if not (self.connect_timeout_ms == -1 or self.connect_timeout_ms >= 0):
            raise ConfigError(f"bus.connect_timeout_ms must be -1 or >= 0, got {self.connect_timeout_ms}")
        if self.mode == "peer" and self.connect and self.connect_timeout_ms == 0:
            raise ConfigError("bus: a peer's connect_timeout_ms must be -1 or > 0 (with 0 Zenoh never retries an "
                              "endpoint that was not up at open)")
        if self.mode == "client" and not self.connect and not self.multicast_scouting:
            raise ConfigError("bus: a client needs at least one connect endpoint")
        if self.mode == "router" and not self.listen:
            raise ConfigError("bus: a router needs at least one listen endpoint")
        if not isinstance(self.zenoh_config_file, str):
            raise ConfigError(f"bus.zenoh_config_file must be a path string, got {self.zenoh_config_file!r}")
        tls = [e for e in (*self.connect, *self.listen) if e.startswith("tls/")]
        if tls and not self.zenoh_config_file:
            raise ConfigError(
                f"bus: tls endpoints {tls} need bus.zenoh_config_file (the certificates; see deploy.security)"
            )

    @classmethod
    def resolve(cls, connect: Sequence[str] = (), environ: Mapping[str, str] | None = None) -> BusConfig:
        """A process's session: the defaults <- SOFTSMITH_ZENOH_* (:meth:`from_env`) <- ``connect``, the
        command line's ``--connect`` endpoints when any are given."""
        config = cls.from_env(environ=environ)
        if connect:
            try:
                config = dataclasses.replace(config, connect=tuple(connect))
            except ConfigError as exc:
                raise ConfigError(f"--connect {' '.join(connect)}: {exc}") from exc
        return config

    @classmethod
    def from_env(cls, base: BusConfig | None = None, environ: Mapping[str, str] | None = None) -> BusConfig:
        """``base`` with SOFTSMITH_ZENOH_MODE / _CONNECT / _LISTEN (comma-separated; an empty value means
        no endpoints) and SOFTSMITH_ZENOH_CONFIG_FILE applied where set."""
        base = base if base is not None else cls()
        env = os.environ if environ is None else environ
        changes: dict[str, Any] = {}
        if ENV_MODE in env:
            changes["mode"] = env[ENV_MODE].strip()
        if ENV_CONNECT in env:
            changes["connect"] = _split_endpoints(env[ENV_CONNECT])
        if ENV_LISTEN in env:
            changes["listen"] = _split_endpoints(env[ENV_LISTEN])
        if ENV_CONFIG_FILE in env:
            changes["zenoh_config_file"] = env[ENV_CONFIG_FILE].strip()
        try:
            return dataclasses.replace(base, **changes)
        except ConfigError as exc:
            raise ConfigError(f"from environment ({', '.join(sorted(changes))}): {exc}") from exc


def _split_endpoints(text: str) -> tuple[str, ...]:
    return tuple(part.strip() for part in text.split(",") if part.strip())


def zenoh_config_entries(config: BusConfig) -> dict[str, Any]:
    """The Zenoh config keys softsmith sets (key -> JSON value), over Zenoh's defaults."""
    entries: dict[str, Any] = {
        "mode": config.mode,
        "connect/endpoints": list(config.connect),
        # peers and routers listen on tcp/[::]:0 / tcp/[::]:7447 by default: be explicit instead
        "listen/endpoints": list(config.listen),
        "scouting/multicast/enabled": config.multicast_scouting,
        "connect/timeout_ms": config.connect_timeout_ms,
    }
    if config.mode != "client":  # clients take no part in gossip
        entries["scouting/gossip/enabled"] = config.gossip_scouting
    return entries


