"""TLS between the services and access control on the router: who may command the servos.

A secured deployment has one certificate authority (CA) and one certificate per process, whose common
name (CN) is the service's name (``controller``, ``sim``, ``servos``, ...) and, for the router, the
addresses clients connect to as subject alternative names. Every link is ``tls/HOST:PORT`` with mutual
authentication (``enable_mtls``): the router admits only clients whose certificate the CA signed, and
the clients check the router's. The router then applies Zenoh's access control, deny by default:

- every party (a known CN) may subscribe, query, watch liveliness and receive whatever is published under
  ``softsmith/<robot>/**``;
- each stream has its legitimate publishers only (:data:`STREAM_PUBLISHERS`): the pose the tracker or the
  sim, ``servos/command`` the controller, ``servos/applied`` the sim or the servos service, the correction
  and the predictor's stats the predictor, the reference the reference publisher, the run control the
  launcher (and the sim, whose ``stop`` ends the run it served), the supervision events the launcher...;
- a service's config queryable (``<service>/config``: declaring it, answering on it) and its liveliness token
  (``<service>/alive``) belong to that service alone;
- recovery (``zenoh.ext``, :mod:`common.bus.zenoh_bus`): a stream's publishers alone may declare the cache
  queryable and put the heartbeats under the stream's ``<key>/@adv/**``, and answer with the stream's samples;
  every party may subscribe to the heartbeats and ask the caches (``<robot>/**/@adv/**``) - so a router restart
  is recovered in a secured deployment too, and no one can slip samples of a stream they may not publish into a
  recording by way of its recovery.

Several robots on one router (``certs --robot a --robot b``): every party is ``<robot>.<service>``
(:func:`party_name`), and the router's ACL is each robot's block, its rule and subject ids prefixed with the robot
(:func:`lab_access_control`): robot a's controller may publish robot a's command and nothing of robot b's.
``softsmith up --robot a --router tls/HOST:PORT --secure --certs DIR`` runs robot a's parties of such a deployment
(:func:`robot_deployment`).

So a process without a CA-signed certificate cannot even connect, one with a certificate of another service
(the viewer, say) can neither get a command to the servos nor a pose to the controller, nor answer for the
sim's config or pretend the predictor is alive. ``softsmith replay``, which publishes a recording's every
stream, has no place in a secured deployment.

**Peer links.** The access control is enforced where the traffic flows: Zenoh applies it on every link of a
session that has it, in any mode. The hot-path services that ``softsmith up`` links peer to peer
(``deploy.stack``, ``make_deployment(peers=...)``) each carry the same rules (:func:`peer_access_control`) and
listen on mutual TLS with a certificate that names the host they listen on, so a peer checks every sample that
reaches it over a peer link as the router checks the ones that reach it: a foreign publisher - or a party
without a certificate - is refused on each stream, on whichever link it tries. The one addition is the
router, trusted as a relay (it forwards only what its own access control let in).

Zenoh 1.x configuration keys used (``transport/link/tls``): ``root_ca_certificate``;
``listen_certificate`` / ``listen_private_key`` (router, peers); ``connect_certificate`` /
``connect_private_key`` (clients, peers); ``enable_mtls`` (both sides); and the ``access_control`` block with
``rules`` (id, permission, flows, messages, key_exprs), ``subjects`` (id, cert_common_names) and
``policies`` (rules x subjects). Verified with real sessions in ``tests/deploy/test_security.py``.

Certificates are made in process with the ``cryptography`` package: EC P-256 keys (PKCS#8 PEM, written with
mode 0600), ECDSA SHA-256 signatures, X.509 v3 with subject and authority key identifiers. The CA's has
``basicConstraints`` CA:TRUE and ``keyUsage`` keyCertSign + cRLSign (both critical); every other one CA:FALSE,
``keyUsage`` digitalSignature (critical), ``extendedKeyUsage`` serverAuth + clientAuth, and its hosts as
subject alternative names (IP or DNS): rustls, Zenoh's TLS, checks that the router's certificate names the
host the client connected to.

    python -m deploy.security certs --out certs/ --robot sim0 --host 127.0.0.1 --host lab-router.local
    python -m deploy.security router --listen tls/0.0.0.0:7447 --zenoh-config certs/router.json5

``certs`` writes ``ca.pem`` (+ ``ca.key``, keep it off the lab machines), ``<name>.pem``/``<name>.key``
and ``<name>.json5`` for every service (each file also sets 16 transmission batches per priority,
:func:`tx_queue_config`, unless ``--tx-queue-batches 0``); a service runs with
``SOFTSMITH_ZENOH_CONFIG_FILE=certs/<name>.json5`` and ``SOFTSMITH_ZENOH_CONNECT=tls/ROUTER:7447``.
See ``docs/lab-deployment.md``.
"""

from __future__ import annotations

import argparse
import datetime
import ipaddress
import json
import logging
import os
import signal
import sys
import threading
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from common import dataflow
from common.bus import BusConfig, check_endpoint
from common.errors import ConfigError, SoftsmithError
from common.topics import Topics, check_name
from deploy.router import run_router

log = logging.getLogger("softsmith.security")

#: certificate common names of the processes of a deployment: every service of :mod:`common.dataflow` (the
#: launcher and ``reference``, the external reference publisher, among them)
SERVICE_NAMES = dataflow.service_names()
ROUTER_NAME = "router"
#: topic attribute -> the only parties that may publish on it (:func:`common.dataflow.stream_publishers`)
STREAM_PUBLISHERS: Mapping[str, tuple[str, ...]] = dataflow.stream_publishers()
# Zenoh ACL message kinds every party may use on the robot's namespace, both ways: subscribing and asking
_SHARED_MESSAGES = ("declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query")
# ... and receive (egress only): samples, replies, other parties' queryables and tokens
_RECEIVED_MESSAGES = ("put", "reply", "declare_queryable", "liveliness_token")
# the key of the recovery machinery under a key (Zenoh's advanced publishers and subscribers: zenoh.ext)
_RECOVERY_SUFFIX = "@adv/**"
# every Zenoh ACL message kind: what a peer lets the router relay (the router checked it on its way in)
_RELAYED_MESSAGES = ("put", "delete", "declare_subscriber", "query", "declare_queryable", "reply", "liveliness_token",
                     "declare_liveliness_subscriber", "liveliness_query")
DEFAULT_DAYS = 365
DEFAULT_HOSTS = ("127.0.0.1", "localhost")
#: Zenoh's transmission priorities and the most batches a queue may have (a session refuses more)
TX_PRIORITIES = ("control", "real_time", "interactive_high", "interactive_low", "data_high", "data", "data_low",
                 "background")
MAX_TX_QUEUE_BATCHES = 16


@dataclass(frozen=True)
class Credentials:
    """Paths of one party's PEM files: its certificate, its private key and the CA certificate."""

    name: str
    certificate: Path
    private_key: Path
    ca_certificate: Path


# ---------------------------------------------------------------------------------------------------
# certificates


def _write_private_key(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
    """``key`` as unencrypted PKCS#8 PEM, readable by its owner only from the moment the file exists."""
    path.unlink(missing_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                  serialization.NoEncryption()))


def _certificate(subject: str, key: ec.EllipticCurvePrivateKey, *, issuer: x509.Certificate | None,
                 issuer_key: ec.EllipticCurvePrivateKey, days: int, extensions: list[tuple[Any, bool]]
                 ) -> x509.Certificate:
    """An X.509 v3 certificate for CN = ``subject`` and ``key``, signed by ``issuer_key`` (self-signed when
    ``issuer`` is None), valid from now for ``days``; ``extensions``: (extension, critical) beside the key ids."""
    now = datetime.datetime.now(datetime.UTC)
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, subject)])
    ski = x509.SubjectKeyIdentifier.from_public_key(key.public_key())
    aki = (x509.AuthorityKeyIdentifier.from_issuer_public_key(key.public_key()) if issuer is None else
           x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(
               issuer.extensions.get_extension_for_class(x509.SubjectKeyIdentifier).value))
    builder = (x509.CertificateBuilder().subject_name(name)
               .issuer_name(name if issuer is None else issuer.subject).public_key(key.public_key())
               .serial_number(x509.random_serial_number()).not_valid_before(now)
               .not_valid_after(now + datetime.timedelta(days=int(days))))
    for ext, critical in [*extensions, (ski, False), (aki, False)]:
        builder = builder.add_extension(ext, critical=critical)
    return builder.sign(issuer_key, hashes.SHA256())


def _key_usage(*, digital_signature: bool = False, key_cert_sign: bool = False) -> x509.KeyUsage:
    return x509.KeyUsage(digital_signature=digital_signature, content_commitment=False, key_encipherment=False,
                         data_encipherment=False, key_agreement=False, key_cert_sign=key_cert_sign,
                         crl_sign=key_cert_sign, encipher_only=False, decipher_only=False)


def make_ca(directory: str | Path, *, common_name: str = "softsmith-ca",
            days: int = DEFAULT_DAYS) -> Credentials:
    """A self-signed CA in ``directory``: ``ca.pem`` and ``ca.key`` (mode 0600)."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    key = ec.generate_private_key(ec.SECP256R1())
    cert = _certificate(common_name, key, issuer=None, issuer_key=key, days=days, extensions=[
        (x509.BasicConstraints(ca=True, path_length=None), True), (_key_usage(key_cert_sign=True), True)])
    _write_private_key(d / "ca.key", key)
    (d / "ca.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    return Credentials("ca", d / "ca.pem", d / "ca.key", d / "ca.pem")


def issue(ca: Credentials, name: str, *, hosts: Iterable[str] = DEFAULT_HOSTS, days: int = DEFAULT_DAYS,
          directory: str | Path | None = None) -> Credentials:
    """Key and certificate ``<name>.key``/``<name>.pem`` signed by ``ca``, CN = ``name`` (a service's name, or
    ``<robot>.<service>``: :func:`party_name`).

    ``hosts`` become subject alternative names (IP or DNS): the router's certificate must carry the
    address clients connect to (``tls/HOST:PORT``); a client's only identifies it (its CN is what the
    access control matches). Usable as TLS server and client certificate.
    """
    for part in name.split(".", 1):  # a service, or <robot>.<service> (party_name): each a key chunk
        check_name(part, "certificate name")
    d = Path(directory) if directory is not None else ca.certificate.parent
    d.mkdir(parents=True, exist_ok=True)
    try:
        ca_cert = x509.load_pem_x509_certificate(ca.certificate.read_bytes())
        ca_key = serialization.load_pem_private_key(ca.private_key.read_bytes(), password=None)
    except (OSError, ValueError) as exc:
        raise ConfigError(f"cannot sign {name!r} with the CA {ca.certificate} / {ca.private_key}: {exc}") from exc
    if not isinstance(ca_key, ec.EllipticCurvePrivateKey):
        raise ConfigError(f"the CA key {ca.private_key} is not an EC key")
    extensions: list[tuple[Any, bool]] = [
        (x509.BasicConstraints(ca=False, path_length=None), True), (_key_usage(digital_signature=True), True),
        (x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]), False)]
    sans = [_san(h) for h in hosts]
    if sans:
        extensions.append((x509.SubjectAlternativeName(sans), False))
    key = ec.generate_private_key(ec.SECP256R1())
    cert = _certificate(name, key, issuer=ca_cert, issuer_key=ca_key, days=days, extensions=extensions)
    _write_private_key(d / f"{name}.key", key)
    (d / f"{name}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    return Credentials(name, d / f"{name}.pem", d / f"{name}.key", ca.certificate)


def _san(host: str) -> x509.GeneralName:
    try:
        return x509.IPAddress(ipaddress.ip_address(host))
    except ValueError:
        return x509.DNSName(host)


# ---------------------------------------------------------------------------------------------------
# Zenoh configuration


def party_name(robot: str, service: str, *, scoped: bool) -> str:
    """The certificate CN of ``service``: its name, or in a deployment of several robots (``scoped``)
    ``<robot>.<service>``, so that the ACL tells robot a's controller from robot b's."""
    return f"{robot}.{service}" if scoped else service


def access_control(robot: str, *, services: Sequence[str] = SERVICE_NAMES,
                   publishers: Mapping[str, Sequence[str]] = STREAM_PUBLISHERS, scoped: bool = False) -> dict[str, Any]:
    """The router's ``access_control`` block for ``robot`` (deny by default; see the module docstring):
    ``publishers`` gives each stream its publishers; every party of ``services`` owns its own config
    queryable and liveliness token, and the keys :data:`common.dataflow.FOREIGN_KEYS` gives it. ``scoped``: the
    parties are ``<robot>.<service>`` (:func:`party_name`) and every rule and subject id starts with
    ``<robot>.``, so that the blocks of several robots merge into one router's (:func:`lab_access_control`)."""
    topics = Topics(robot)
    tag = f"{robot}." if scoped else ""
    streams = topics.streams()
    unknown = sorted(set(publishers) - set(streams))
    if unknown:
        raise ConfigError(f"publishers given for {unknown}, which are not streams; valid: {', '.join(sorted(streams))}")
    missing = sorted(set(streams) - set(publishers))
    if missing:
        raise ConfigError(f"no publishers given for the stream(s) {', '.join(missing)}: nobody could publish them")
    for attr, names in publishers.items():
        for n in names:
            if n not in services:
                raise ConfigError(f"{n!r} may publish {attr} but is not among the parties {tuple(services)}")
    namespace = f"{topics.prefix}/**"
    recovery = f"{namespace}/{_RECOVERY_SUFFIX}"  # `**` does not match the verbatim chunk @adv: said apart
    rules: list[dict[str, Any]] = [
        {"id": f"{tag}namespace", "permission": "allow", "flows": ["ingress", "egress"],
         "messages": list(_SHARED_MESSAGES), "key_exprs": [namespace, recovery]},
        {"id": f"{tag}receive", "permission": "allow", "flows": ["egress"], "messages": list(_RECEIVED_MESSAGES),
         "key_exprs": [namespace, recovery]},
    ]
    cn = {name: party_name(robot, name, scoped=scoped) for name in services}
    subjects: list[dict[str, Any]] = [{"id": f"{tag}parties", "cert_common_names": [cn[n] for n in services]}]
    policies: list[dict[str, Any]] = [{"rules": [f"{tag}namespace", f"{tag}receive"], "subjects": [f"{tag}parties"]}]
    # one rule per publisher, listing the streams it may publish (fewer rules than one per stream x party)
    by_party: dict[str, list[str]] = {}
    for attr in sorted(publishers):
        for n in publishers[attr]:
            by_party.setdefault(n, []).append(streams[attr])
    for name in services:
        rule = f"{tag}own-{name}"
        own = [{"id": f"{rule}-config", "permission": "allow", "flows": ["ingress"],
                "messages": ["declare_queryable", "reply"], "key_exprs": [topics.config(name)]},
               {"id": f"{rule}-alive", "permission": "allow", "flows": ["ingress"],
                "messages": ["liveliness_token"], "key_exprs": [topics.alive(name)]}]
        if by_party.get(name):
            # its streams: put on them, and answer a recovery query with their samples (a reply has the sample's key)
            own.append({"id": f"{rule}-publish", "permission": "allow", "flows": ["ingress"],
                        "messages": ["put", "reply"], "key_exprs": by_party[name]})
            own.append({"id": f"{rule}-recovery", "permission": "allow", "flows": ["ingress"],
                        "messages": ["declare_queryable", "put"],
                        "key_exprs": [f"{key}/{_RECOVERY_SUFFIX}" for key in by_party[name]]})
        if name in dataflow.FOREIGN_KEYS:  # keys outside the namespace (the ROS 2 bridge's rmw_zenoh keys)
            data, tokens = (tuple(k.format(robot=robot) for k in keys) for keys in dataflow.FOREIGN_KEYS[name])
            own += [{"id": f"{rule}-foreign-publish", "permission": "allow", "flows": ["ingress", "egress"],
                     "messages": ["put", "declare_subscriber"], "key_exprs": list(data)},
                    {"id": f"{rule}-foreign-alive", "permission": "allow", "flows": ["ingress"],
                     "messages": ["liveliness_token"], "key_exprs": list(tokens)}]
        rules += own
        subjects.append({"id": f"{tag}{name}", "cert_common_names": [cn[name]]})
        policies.append({"rules": [r["id"] for r in own], "subjects": [f"{tag}{name}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def lab_access_control(robots: Sequence[str], *, services: Sequence[str] = SERVICE_NAMES) -> dict[str, Any]:
    """One router's access control for several robots: each robot's block (:func:`access_control`, scoped), merged -
    a party of robot a (CN ``a.<service>``) may publish only on robot a's streams."""
    if len(set(robots)) != len(robots) or not robots:
        raise ConfigError(f"robots {list(robots)}: give each robot once, at least one")
    blocks = [access_control(r, services=services, scoped=True) for r in robots]
    return {"enabled": True, "default_permission": "deny",
            **{part: [item for b in blocks for item in b[part]] for part in ("rules", "subjects", "policies")}}


def peer_access_control(robot: str, *, services: Sequence[str] = SERVICE_NAMES,
                        publishers: Mapping[str, Sequence[str]] = STREAM_PUBLISHERS) -> dict[str, Any]:
    """The ``access_control`` block of a peer (module docstring, "Peer links"): the router's rules
    (:func:`access_control`), and the router (CN ``router``) allowed to relay everything under the robot's
    namespace both ways - it forwards only what its own access control admitted, and a peer that refused it
    would get neither the launcher's start nor give the recorder anything."""
    acl = access_control(robot, services=services, publishers=publishers)
    acl["rules"].append({"id": "relay", "permission": "allow", "flows": ["ingress", "egress"],
                         "messages": list(_RELAYED_MESSAGES),
                         "key_exprs": [f"{Topics(robot).prefix}/**", f"{Topics(robot).prefix}/**/{_RECOVERY_SUFFIX}"]})
    acl["subjects"].append({"id": ROUTER_NAME, "cert_common_names": [ROUTER_NAME]})
    acl["policies"].append({"rules": ["relay"], "subjects": [ROUTER_NAME]})
    return acl


def router_config(router: Credentials, acl: Mapping[str, Any]) -> dict[str, Any]:
    """The router's Zenoh config entries over softsmith's (listen side TLS, mutual auth, the ACL)."""
    return {
        "transport": {"link": {"tls": {
            "root_ca_certificate": str(router.ca_certificate),
            "listen_certificate": str(router.certificate),
            "listen_private_key": str(router.private_key),
            "enable_mtls": True,
        }}},
        "access_control": dict(acl),
    }


def client_config(client: Credentials) -> dict[str, Any]:
    """A client's Zenoh config entries (connect side TLS with its certificate: mutual auth)."""
    return {
        "transport": {"link": {"tls": {
            "root_ca_certificate": str(client.ca_certificate),
            "connect_certificate": str(client.certificate),
            "connect_private_key": str(client.private_key),
            "enable_mtls": True,
        }}},
    }


def peer_config(peer: Credentials, acl: Mapping[str, Any]) -> dict[str, Any]:
    """A peer's Zenoh config entries: TLS on both sides of its links (it listens for the peers that connect to
    it and connects to the others; mutual auth either way) and the access control (:func:`peer_access_control`)."""
    return {
        "transport": {"link": {"tls": {
            "root_ca_certificate": str(peer.ca_certificate),
            "listen_certificate": str(peer.certificate),
            "listen_private_key": str(peer.private_key),
            "connect_certificate": str(peer.certificate),
            "connect_private_key": str(peer.private_key),
            "enable_mtls": True,
        }}},
        "access_control": dict(acl),
    }


def tx_queue_config(batches: int = MAX_TX_QUEUE_BATCHES) -> dict[str, Any]:
    """Zenoh config entries giving every priority's transmission queue ``batches`` batches (Zenoh's
    default is 2). Why more: ``deploy.stack.TX_QUEUE_BATCHES`` (samples lost under CPU contention
    with 2, none with 16; a put still never waits longer than Zenoh's 1 ms ``wait_before_drop``)."""
    if isinstance(batches, bool) or not isinstance(batches, int) or not 1 <= batches <= MAX_TX_QUEUE_BATCHES:
        raise ConfigError(f"transmission queue batches must be an integer 1-{MAX_TX_QUEUE_BATCHES}, got {batches!r}")
    return {"transport": {"link": {"tx": {"queue": {"size": dict.fromkeys(TX_PRIORITIES, batches)}}}}}


def write_config(path: str | Path, config: Mapping[str, Any]) -> Path:
    """Write a Zenoh config file (JSON, which is JSON5) for ``BusConfig.zenoh_config_file``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(config, indent=2) + "\n")
    return path


def secure_bus_config(config_file: str | Path, *, connect: Sequence[str] = (), listen: Sequence[str] = (),
                      mode: str = "client", connect_timeout_ms: int = 5000) -> BusConfig:
    """A BusConfig on ``tls/`` endpoints with its Zenoh config file; ConfigError for a tcp endpoint."""
    for e in (*connect, *listen):
        if not check_endpoint(e, listen=e in listen).startswith("tls/"):
            raise ConfigError(f"endpoint {e!r}: a secured deployment uses tls/HOST:PORT endpoints only")
    return BusConfig(mode=mode, connect=tuple(connect), listen=tuple(listen),
                     connect_timeout_ms=connect_timeout_ms, zenoh_config_file=str(config_file))


@dataclass(frozen=True)
class Deployment:
    """What :func:`make_deployment` wrote: the CA, each party's credentials and Zenoh config file."""

    directory: Path
    robot: str
    ca: Credentials
    credentials: Mapping[str, Credentials]
    config_files: Mapping[str, Path]
    #: the services whose file is a peer's (:func:`peer_config`)
    peers: tuple[str, ...] = ()

    def env(self, name: str, endpoint: str) -> dict[str, str]:
        """The environment a service ``name`` runs with to reach the router at ``endpoint``."""
        return {"SOFTSMITH_ZENOH_CONFIG_FILE": str(self.config_files[name]),
                "SOFTSMITH_ZENOH_CONNECT": endpoint, "SOFTSMITH_ZENOH_MODE": "client"}


def merge_config(base: Mapping[str, Any], extra: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` with ``extra`` merged in, table by table (``extra`` wins for a key both set to a value)."""
    out = dict(base)
    for key, value in extra.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = merge_config(out[key], value)
        else:
            out[key] = value
    return out


def make_deployment(directory: str | Path, robot: str = "sim0", *, hosts: Iterable[str] = DEFAULT_HOSTS,
                    services: Sequence[str] = SERVICE_NAMES, days: int = DEFAULT_DAYS,
                    extra_config: Mapping[str, Any] | None = None,
                    robots: Sequence[str] | None = None, peers: Sequence[str] = ()) -> Deployment:
    """CA, router and service certificates, the router's config (TLS + ACL) and one config per service, all in
    ``directory``: a client's for most, a peer's (:func:`peer_config`: listening on TLS, the access control of
    :func:`peer_access_control`) for the services of ``peers``. ``hosts``: the addresses (names or IPs) clients
    connect to - the router's, and a peer's, whose certificate names them too. ``extra_config``: Zenoh settings
    merged into every one of those files (e.g. transmission queues). ``robots``: a router shared by several robots -
    every party is ``<robot>.<service>`` (its files ``<robot>.<service>.pem/.key/.json5``) and the ACL is
    :func:`lab_access_control`'s; the Deployment returned is ``robot``'s view of it (:func:`robot_deployment`). Peer
    links are for one robot's stack on one machine: a deployment of several robots makes none."""
    d = Path(directory)
    hosts = tuple(hosts)
    unknown = sorted(set(peers) - set(services))
    if unknown:
        raise ConfigError(f"peers {unknown} are not among the parties {tuple(services)}")
    if robots is not None and peers:
        raise ConfigError("peer links are for one robot's stack on one machine: a deployment of several robots "
                          "(robots=...) makes none")
    ca = make_ca(d, days=days)
    creds = {ROUTER_NAME: issue(ca, ROUTER_NAME, hosts=hosts, days=days)}
    scoped = robots is not None
    members = tuple(robots) if scoped else (robot,)
    acl = lab_access_control(members, services=services) if scoped else access_control(robot, services=services)
    extra = extra_config or {}
    files = {ROUTER_NAME: write_config(d / f"{ROUTER_NAME}.json5",
                                       merge_config(router_config(creds[ROUTER_NAME], acl), extra))}
    if scoped:
        for member in members:
            for service in services:
                name = party_name(member, service, scoped=scoped)
                creds[name] = issue(ca, name, hosts=(), days=days)
                files[name] = write_config(d / f"{name}.json5", merge_config(client_config(creds[name]), extra))
        return robot_deployment(d, robot if robot in members else members[0], services=services)
    peer_acl = peer_access_control(robot, services=services) if peers else {}
    for name in services:
        creds[name] = issue(ca, name, hosts=hosts if name in peers else (), days=days)
        own = peer_config(creds[name], peer_acl) if name in peers else client_config(creds[name])
        files[name] = write_config(d / f"{name}.json5", merge_config(own, extra))
    return Deployment(d, robot, ca, creds, files, peers=tuple(peers))


def robot_deployment(directory: str | Path, robot: str, *, services: Sequence[str] = SERVICE_NAMES) -> Deployment:
    """One robot's parties of a deployment of several robots made in ``directory`` (``make_deployment(...,
    robots=...)``): each service's Zenoh config file ``<robot>.<service>.json5`` under its service name, for
    ``softsmith up --router ... --secure --certs DIRECTORY``; ConfigError naming a file that is missing."""
    d = Path(directory)
    files = {service: d / f"{party_name(robot, service, scoped=True)}.json5" for service in services}
    missing = [str(f) for f in files.values() if not f.is_file()]
    if missing:
        raise ConfigError(f"no credentials of robot {robot!r} in {d}: {', '.join(missing[:3])} missing (make them with "
                          f"python -m deploy.security certs --out {d} --robot {robot} --robot ...)")
    creds = {service: Credentials(service, d / f"{robot}.{service}.pem", d / f"{robot}.{service}.key", d / "ca.pem")
             for service in services}
    return Deployment(d, robot, Credentials("ca", d / "ca.pem", d / "ca.key", d / "ca.pem"), creds, files)


# ---------------------------------------------------------------------------------------------------
# the secured router


def run_secure_router(listen: Sequence[str], config_file: str | Path, stop: threading.Event, *,
                      ready: threading.Event | None = None) -> None:
    """:func:`deploy.router.run_router` with the TLS + ACL config file; closes when ``stop`` is set."""
    run_router(listen, stop, ready=ready, zenoh_config_file=str(config_file))


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m deploy.security", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    certs = sub.add_parser("certs", help="make a CA, certificates and Zenoh config files for a deployment")
    certs.add_argument("--out", required=True, metavar="DIR")
    certs.add_argument("--robot", action="append", default=None,
                       help="the robot (default sim0); repeated: one router for several robots, every party "
                       "<robot>.<service> and each robot's streams its own parties' alone")
    certs.add_argument("--host", action="append", default=None, metavar="HOST",
                       help="an address clients use to reach the router (repeatable; "
                       "default 127.0.0.1 and localhost)")
    certs.add_argument("--days", type=int, default=DEFAULT_DAYS)
    certs.add_argument("--peer", action="append", default=[], metavar="SERVICE",
                       help="a service that links peer to peer (repeatable): its file is a peer's - TLS on both "
                       "sides, the access control - and its certificate names the --host addresses")
    certs.add_argument("--tx-queue-batches", type=int, default=MAX_TX_QUEUE_BATCHES, metavar="N",
                       help=f"transmission batches per priority in every config file (default "
                       f"{MAX_TX_QUEUE_BATCHES}; 0: leave Zenoh's default of 2)")
    router = sub.add_parser("router", help="a Zenoh router with TLS and the access control of a config file")
    router.add_argument("--listen", action="append", required=True, metavar="tls/HOST:PORT")
    router.add_argument("--zenoh-config", required=True, metavar="FILE.json5")
    parser.add_argument("--log-level", default="INFO")
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        if args.command == "certs":
            extra = tx_queue_config(args.tx_queue_batches) if args.tx_queue_batches else None
            robots = args.robot or ["sim0"]
            dep = make_deployment(args.out, robots[0], hosts=args.host or DEFAULT_HOSTS, days=args.days,
                                  extra_config=extra, robots=robots if len(robots) > 1 else None, peers=args.peer)
            print(json.dumps({name: str(path) for name, path in dep.config_files.items()}, indent=2))
            return 0
        stop = threading.Event()
        signal.signal(signal.SIGINT, lambda *_: stop.set())
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
        run_secure_router(args.listen, args.zenoh_config, stop)
    except SoftsmithError as exc:
        log.error("%s", exc)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
