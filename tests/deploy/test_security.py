"""TLS and access control with real Zenoh sessions on loopback (one process: a secured router thread and
client sessions with their own certificates).

What must hold: only a CA-signed certificate connects at all; then each stream reaches its subscribers
from its own publishers only (one test per stream: the pose from the tracker or the sim, a command from the
controller, ...), only a service answers its config queryable and declares its liveliness token. "Not
delivered" is shown without sleeping: the sender's denied puts are followed, on the same session and
priority, by a put on a stream it may publish; once that marker arrives, anything sent before it would have
arrived first (links are FIFO), so its absence means it was dropped.
"""

from __future__ import annotations

import json
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from waiting import wait_for

from common import messages as msg
from common.bus import ENV_CONFIG_FILE, ENV_CONNECT, BusConfig, check_endpoint
from common.bus.zenoh_bus import ZenohBus, zenoh_config
from common.errors import BusError, ConfigError
from common.topics import Topics
from deploy import cli
from deploy.security import (
    SERVICE_NAMES,
    STREAM_PUBLISHERS,
    access_control,
    client_config,
    issue,
    make_ca,
    make_deployment,
    run_secure_router,
    secure_bus_config,
    write_config,
)
from deploy.stack import HOT_PATH, free_port

ROBOT = "sec0"
T = Topics(ROBOT)
DEADLINE_S = 10.0


@pytest.fixture(scope="module")
def deployment(tmp_path_factory):
    d = tmp_path_factory.mktemp("certs")
    dep = make_deployment(d, ROBOT)
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    stop, ready = threading.Event(), threading.Event()
    router = threading.Thread(target=run_secure_router, args=([endpoint], dep.config_files["router"], stop),
                              kwargs={"ready": ready}, daemon=True)
    router.start()
    assert ready.wait(DEADLINE_S)
    yield dep, endpoint
    stop.set()
    router.join(DEADLINE_S)


def session(dep, endpoint: str, name: str) -> ZenohBus:
    return ZenohBus(secure_bus_config(dep.config_files[name], connect=[endpoint]))


def cmd(tick: int) -> bytes:
    return msg.encode(msg.ServoCommand(tick, 0, goal_rad=[1.0] * 6))


def test_certificates_are_signed_by_the_ca_with_the_service_names(deployment):
    dep, _ = deployment
    assert set(dep.credentials) == {"router", *SERVICE_NAMES}
    for name, c in dep.credentials.items():
        out = subprocess.run(["openssl", "verify", "-CAfile", str(dep.ca.certificate), str(c.certificate)],
                             capture_output=True, text=True, check=False)
        assert out.returncode == 0 and out.stdout.strip().endswith("OK"), out
        subject = subprocess.run(["openssl", "x509", "-noout", "-subject", "-in", str(c.certificate)],
                                 capture_output=True, text=True, check=True).stdout
        assert subject.strip() == f"subject=CN = {name}"
        assert c.private_key.stat().st_mode & 0o077 == 0  # keys are private to their owner
    router_pem = str(dep.credentials["router"].certificate)
    router_text = subprocess.run(["openssl", "x509", "-noout", "-text", "-in", router_pem],
                                 capture_output=True, text=True, check=True).stdout
    assert "IP Address:127.0.0.1" in router_text and "DNS:localhost" in router_text


def test_certificates_have_the_extensions_tls_needs(deployment):
    """What rustls (Zenoh's TLS) and the access control need of each certificate, read back with ``cryptography``:
    the CA a critical CA:TRUE with keyCertSign + cRLSign, every other one CA:FALSE, digitalSignature,
    serverAuth + clientAuth, its authority key id the CA's subject key id; the router's SANs the hosts clients
    connect to (an IP as an IP address, a name as a DNS name), a client's none; EC P-256, ECDSA SHA-256."""
    import datetime

    from cryptography import x509
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, SignatureAlgorithmOID

    dep, _ = deployment
    ca = x509.load_pem_x509_certificate(dep.ca.certificate.read_bytes())
    ca_ski = ca.extensions.get_extension_for_class(x509.SubjectKeyIdentifier).value.digest
    ca_bc = ca.extensions.get_extension_for_class(x509.BasicConstraints)
    ca_ku = ca.extensions.get_extension_for_class(x509.KeyUsage)
    assert ca_bc.critical and ca_bc.value.ca and ca_ku.critical
    assert ca_ku.value.key_cert_sign and ca_ku.value.crl_sign and not ca_ku.value.digital_signature
    assert ca.subject == ca.issuer
    for name, c in dep.credentials.items():
        cert = x509.load_pem_x509_certificate(c.certificate.read_bytes())
        ext = cert.extensions
        assert cert.version == x509.Version.v3
        assert cert.signature_algorithm_oid == SignatureAlgorithmOID.ECDSA_WITH_SHA256
        assert isinstance(cert.public_key(), ec.EllipticCurvePublicKey)
        assert cert.public_key().curve.name == "secp256r1"
        assert cert.issuer == ca.subject
        assert ext.get_extension_for_class(x509.AuthorityKeyIdentifier).value.key_identifier == ca_ski
        bc, ku = ext.get_extension_for_class(x509.BasicConstraints), ext.get_extension_for_class(x509.KeyUsage)
        assert bc.critical and not bc.value.ca
        assert ku.critical and ku.value.digital_signature and not ku.value.key_cert_sign
        assert set(ext.get_extension_for_class(x509.ExtendedKeyUsage).value) == {
            ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH}
        days = cert.not_valid_after_utc - cert.not_valid_before_utc
        assert days == datetime.timedelta(days=365)
        sans = [e for e in ext if isinstance(e.value, x509.SubjectAlternativeName)]
        if name == "router":
            san = sans[0].value
            assert [str(a) for a in san.get_values_for_type(x509.IPAddress)] == ["127.0.0.1"]
            assert san.get_values_for_type(x509.DNSName) == ["localhost"]
        else:
            assert sans == []


def test_zenoh_reads_the_written_configs(deployment):
    dep, endpoint = deployment
    conf = zenoh_config(secure_bus_config(dep.config_files["controller"], connect=[endpoint]))
    assert json.loads(conf.get_json("transport/link/tls/connect_certificate")) == str(
        dep.credentials["controller"].certificate)
    assert json.loads(conf.get_json("connect/endpoints")) == [endpoint]
    router = zenoh_config(BusConfig(mode="router", connect=(), listen=(endpoint,),
                                    zenoh_config_file=str(dep.config_files["router"])))
    acl = json.loads(router.get_json("access_control"))
    assert acl["enabled"] is True and acl["default_permission"] == "deny"


# one session per party (the deployment's identities), plus a listener: a session that only subscribes
LISTENER = "recorder"
#: the services linked peer to peer in a stack (deploy.stack.HOT_PATH); the peer-link listener is one of them
PEERS = HOT_PATH
PEER_LISTENER = "controller"


@pytest.fixture(scope="module")
def peer_deployment(tmp_path_factory):
    """A deployment whose hot-path services have peers' files (TLS listen side, the access control)."""
    return make_deployment(tmp_path_factory.mktemp("peer-certs"), ROBOT, hosts=("127.0.0.1",), peers=PEERS)


@pytest.fixture(scope="module", params=["through the router", "on a peer link"])
def parties(request, deployment, peer_deployment):
    """Every party's session and a listener. Through the router: clients of the secured router, the listener a
    second recorder session (a sender's own subscriber is local). On a peer link: the listener is a peer with
    the controller's peer file - listening on mutual TLS, enforcing the access control itself - and every party
    connects straight to it with its own identity (a peer's file for the hot-path services, a client's for the
    others), as a foreign process on the machine could: only the listener's own checks stand in the way."""
    if request.param == "through the router":
        dep, endpoint = deployment
        sessions = {name: session(dep, endpoint, name) for name in SERVICE_NAMES}
        listener = session(dep, endpoint, LISTENER)
    else:
        dep = peer_deployment
        endpoint = f"tls/127.0.0.1:{free_port()}"
        listener = ZenohBus(secure_bus_config(dep.config_files[PEER_LISTENER], listen=[endpoint], mode="peer"))
        sessions = {name: ZenohBus(secure_bus_config(dep.config_files[name], connect=[endpoint],
                                                     mode="peer" if name in dep.peers else "client"))
                    for name in SERVICE_NAMES}
        # each party is linked to the listener itself, not through anything else
        assert len(list(listener.session.info.peers_zid())) == len(dep.peers)
    yield sessions, listener
    for s in [*sessions.values(), listener]:
        s.close()


def _marker_stream(name: str) -> str | None:
    """A stream ``name`` may publish (its marker: once it arrives, ``name``'s earlier puts have too)."""
    return next((attr for attr, who in sorted(STREAM_PUBLISHERS.items()) if name in who), None)


@pytest.mark.parametrize("stream", sorted(T.streams()))
def test_each_stream_reaches_subscribers_only_from_its_own_publishers(parties, stream):
    """Every party puts on ``stream``; only the puts of ``STREAM_PUBLISHERS[stream]`` arrive. Each party with a
    stream of its own follows its put with a marker there, every round (same session, same priority: FIFO, so
    the marker's arrival proves the put was dropped, not late); the viewer and the recorder have none and are
    shown by volume: their puts went first, then rounds of everyone else's markers went through."""
    sessions, listener = parties
    key = T.streams()[stream]
    got = listener.queue(T.all(), 100_000)
    pubs = {(n, attr): bus.publisher(T.streams()[attr]) for n, bus in sessions.items()
            for attr in {stream, _marker_stream(n)} if attr is not None}
    with_marker = [n for n in sessions if _marker_stream(n) is not None]
    without = [n for n in sessions if _marker_stream(n) is None]
    assert set(without) == {"viz", "recorder"}  # they publish nothing at all

    def markers(phase: str, rounds: int, most_rounds: int = 200, puts: tuple = ()) -> set[str]:
        """Every marker sender puts a marker per round (at most ``most_rounds`` of 50 ms), after ``puts`` (the
        stream's puts, repeated each round: a put that congestion control drops on a loaded machine is sent
        again, and one arrival is enough); the senders whose marker of ``phase`` arrived."""
        seen: set[str] = set()
        for round_ in range(most_rounds):
            for pub, payload in puts:
                pub.put(payload)
            for n in with_marker:
                pubs[(n, _marker_stream(n))].put(f"marker|{n}|{phase}".encode())
            for k, payload in got.wait(0.05):
                sender, rest = payload.decode().split("|", 1)
                if sender == "marker" and rest.endswith(f"|{phase}"):
                    seen.add(rest.split("|")[0])
                elif sender != "marker" and k == key:
                    arrived.add(sender)
            if seen == set(with_marker) and round_ + 1 >= rounds:
                break
        return seen

    arrived: set[str] = set()
    # the listener's subscription is in place at the router once every sender's marker gets through (up to
    # 30 s: on a loaded 2-core machine the TLS router once took over 10 s to route a new subscription)
    assert markers("settle", 1, most_rounds=600) == set(with_marker)
    arrived.clear()
    puts = tuple((pubs[(n, stream)], f"{n}|{stream}".encode()) for n in [*without, *with_marker])
    seen = markers("test", 20, puts=puts)
    assert seen == set(with_marker), f"markers lost: {set(with_marker) - seen}"
    got.close()
    assert arrived == set(STREAM_PUBLISHERS[stream]), f"{stream}: published by {sorted(arrived)}"


def test_only_its_service_answers_a_config_queryable(parties):
    """The viewer declares a queryable on the sim's config key and answers it: only the sim's answer comes
    back. (Declarations of one session reach the router in order: the viewer's own queryable answering
    proves the earlier one was seen and refused.)"""
    sessions, listener = parties
    sim_key, viz_key = T.config("sim"), T.config("viz")
    impostor = sessions["viz"].session.declare_queryable(sim_key, lambda q: q.reply(sim_key, b"impostor"))
    own = sessions["viz"].session.declare_queryable(viz_key, lambda q: q.reply(viz_key, b"viz"))
    real = sessions["sim"].session.declare_queryable(sim_key, lambda q: q.reply(sim_key, b"sim"))
    try:
        for _ in range(100):
            if [r.ok.payload.to_bytes() for r in listener.session.get(viz_key, timeout=2.0) if r.ok] == [b"viz"]:
                break
        else:
            raise AssertionError("the viewer's own queryable never answered")
        answers = []
        for _ in range(100):
            answers = sorted(r.ok.payload.to_bytes() for r in listener.session.get(sim_key, timeout=2.0) if r.ok)
            if answers:
                break
        assert answers == [b"sim"]
        real.undeclare()
        assert [r for r in listener.session.get(sim_key, timeout=1.0) if r.ok] == []  # and none without the sim
    finally:
        impostor.undeclare()
        own.undeclare()


def test_only_its_service_declares_a_liveliness_token(parties):
    """The viewer declares ``predictor/alive`` (the controller would stop waiting for a dead predictor's
    corrections - or wait for an absent one) and then its own token: once its own is seen, the stolen one
    is not there."""
    sessions, listener = parties
    stolen = sessions["viz"].session.liveliness().declare_token(T.alive("predictor"))
    own = sessions["viz"].session.liveliness().declare_token(T.alive("viz"))
    try:
        assert listener.wait_alive([T.alive("viz")], DEADLINE_S)
        assert [r for r in listener.session.liveliness().get(T.alive("predictor"), timeout=1.0) if r.ok] == []
        real = sessions["predictor"].liveliness_token(T.alive("predictor"))
        assert listener.wait_alive([T.alive("predictor")], DEADLINE_S)
        real.close()
    finally:
        stolen.undeclare()
        own.undeclare()


def test_no_or_foreign_certificate_cannot_connect(deployment, tmp_path):
    dep, endpoint = deployment
    # no client certificate: the router requires one (mutual TLS)
    ca_only = {"transport": {"link": {"tls": {"root_ca_certificate": str(dep.ca.certificate)}}}}
    anonymous = write_config(tmp_path / "anon.json5", ca_only)
    with pytest.raises(BusError, match="cannot open"):
        ZenohBus(secure_bus_config(anonymous, connect=[endpoint], connect_timeout_ms=0))
    # a certificate named "controller", but from another CA
    rogue_ca = make_ca(tmp_path / "rogue", common_name="rogue-ca")
    rogue = issue(rogue_ca, "controller", hosts=())
    rogue_file = write_config(tmp_path / "rogue.json5", client_config(rogue))
    with pytest.raises(BusError, match="cannot open"):
        ZenohBus(secure_bus_config(rogue_file, connect=[endpoint], connect_timeout_ms=0))
    # plain tcp to the TLS port
    with pytest.raises(BusError, match="cannot open"):
        ZenohBus(BusConfig(connect=(endpoint.replace("tls/", "tcp/"),), connect_timeout_ms=0))


def test_a_known_ca_but_unknown_name_may_do_nothing(deployment):
    """Default deny: a certificate the CA signed for a name the ACL does not know can neither publish
    nor receive. (Across sessions there is no ordering, so this is shown by volume: the stranger puts
    all along while 50 of the controller's markers go through to the sim.)"""
    dep, endpoint = deployment
    stranger = issue(dep.ca, "stranger", hosts=(), directory=dep.directory / "extra")
    path = write_config(dep.directory / "extra" / "stranger.json5", client_config(stranger))
    with session(dep, endpoint, "sim") as sim, session(dep, endpoint, "controller") as ctl, \
            ZenohBus(secure_bus_config(path, connect=[endpoint])) as s:
        marker = sim.queue(T.controller_state, 1000)
        poses = sim.queue(T.pose, 1000)
        overheard = s.queue(T.controller_state, 1000)
        state = msg.encode(msg.ControllerState(0, 0, reference=[0.0] * 6, error=[0.0] * 6, predicted_pose=[0.0] * 6,
                                               mode="fresh"))
        pose_pub, open_pub = s.publisher(T.pose), ctl.publisher(T.controller_state)
        received = 0
        for _ in range(2000):
            pose_pub.put(msg.encode(msg.Pose.from_vector(0, 0, [0.0] * 6)))
            open_pub.put(state)
            received += len(marker.wait(0.01))
            if received >= 50:
                break
        assert received >= 50
        assert poses.drain() == [] and overheard.drain() == []


def test_alive_takes_its_certificate_from_the_environment(deployment, monkeypatch, tmp_path, capsys):
    """``softsmith alive`` (the containers' healthcheck) in a TLS deployment: the endpoint and the
    checking party's Zenoh config file (its certificate) come from SOFTSMITH_ZENOH_CONNECT and
    SOFTSMITH_ZENOH_CONFIG_FILE, as for the services."""
    dep, endpoint = deployment
    monkeypatch.setenv(ENV_CONNECT, endpoint)
    monkeypatch.delenv(ENV_CONFIG_FILE, raising=False)
    assert cli.main(["alive", "--robot", ROBOT]) == 2  # a tls endpoint without certificates: a config error
    assert "zenoh_config_file" in capsys.readouterr().err
    monkeypatch.setenv(ENV_CONFIG_FILE, str(dep.config_files["servos"]))
    assert cli.main(["alive"]) == 0  # the router answers over mutual TLS
    assert cli.main(["alive", "--robot", ROBOT, "--timeout", "0.3"]) == 1  # ... but no service of the robot is there
    assert f"unknown robot '{ROBOT}'" in capsys.readouterr().out
    with session(dep, endpoint, "servos") as servos:
        token = servos.liveliness_token(T.alive("servos"))
        assert cli.main(["alive", "--robot", ROBOT]) == 0  # the robot: some service of it is alive
        assert cli.main(["alive", "--robot", ROBOT, "servos"]) == 0
        assert cli.main(["alive", "--robot", ROBOT, "--timeout", "0.3", "servos", "tracker"]) == 1
        assert "not alive: tracker" in capsys.readouterr().out
        token.close()
    # the CA but no client certificate: the router refuses the session
    ca_only = {"transport": {"link": {"tls": {"root_ca_certificate": str(dep.ca.certificate)}}}}
    monkeypatch.setenv(ENV_CONFIG_FILE, str(write_config(tmp_path / "anon.json5", ca_only)))
    assert cli.main(["alive", "--robot", ROBOT, "--timeout", "1"]) == 1
    assert "does not answer" in capsys.readouterr().out


def test_acl_and_endpoint_checks():
    acl = access_control(ROBOT)
    by_id = {r["id"]: r for r in acl["rules"]}
    # each party's put rule lists exactly the streams it publishes, and nobody else's rule has them
    published = {n: set(by_id.get(f"own-{n}-publish", {}).get("key_exprs", [])) for n in SERVICE_NAMES}
    for attr, key in T.streams().items():
        assert {n for n, keys in published.items() if key in keys} == set(STREAM_PUBLISHERS[attr]), attr
    assert published["controller"] == {T.servo_command, T.controller_state} and not published["viz"]
    assert by_id["own-sim-config"]["key_exprs"] == [T.config("sim")]
    assert all("put" not in r["messages"] or r["flows"] == ["egress"] or r["id"].endswith(("-publish", "-recovery"))
               for r in acl["rules"])
    # the recovery machinery (cache queryables, heartbeats) of a party's own streams, and nobody else's
    for n in SERVICE_NAMES:
        assert set(by_id.get(f"own-{n}-recovery", {}).get("key_exprs", [])) == {f"{k}/@adv/**" for k in published[n]}
    subjects = {s["id"]: s["cert_common_names"] for s in acl["subjects"]}
    assert subjects["controller"] == ["controller"] and set(subjects["parties"]) == set(SERVICE_NAMES)
    with pytest.raises(ConfigError, match="not streams"):
        access_control(ROBOT, publishers={**STREAM_PUBLISHERS, "servo_cmd": ("controller",)})
    with pytest.raises(ConfigError, match="no publishers given for the stream.s. supervision"):
        access_control(ROBOT, publishers={k: v for k, v in STREAM_PUBLISHERS.items() if k != "supervision"})
    with pytest.raises(ConfigError, match="not among the parties"):
        access_control(ROBOT, services=("sim",))
    assert check_endpoint("tls/127.0.0.1:7447", listen=False) == "tls/127.0.0.1:7447"
    for bad in ("tls/127.0.0.1", "tls/127.0.0.1:0", "quic/127.0.0.1:7447", "tls/0.0.0.0:7447"):
        with pytest.raises(ConfigError):
            BusConfig(connect=(bad,), zenoh_config_file="x.json5")
    with pytest.raises(ConfigError, match="zenoh_config_file"):
        BusConfig(connect=("tls/127.0.0.1:7447",))
    with pytest.raises(ConfigError, match="tls/HOST:PORT endpoints only"):
        secure_bus_config("x.json5", connect=["tcp/127.0.0.1:7447"])
    with pytest.raises(ConfigError, match="zenoh_config_file"):
        zenoh_config(BusConfig(zenoh_config_file=str(Path("/nonexistent/x.json5"))))


@pytest.mark.faults
def test_a_secured_stack_runs_in_subprocesses_and_ignores_an_intruder(tmp_path):
    """sim + predictor + controller as processes over TLS through the secured router, lockstep, 2 s; a
    'viz' session floods servos/command meanwhile. Every applied goal must be the controller's command
    of that tick (the intruder's goal, the lower limit everywhere, never gets through)."""
    from core.run.config import load_run_config
    from deploy.stack import Stack, wait_port

    robot = "secstack"
    topics = Topics(robot)
    dep = make_deployment(tmp_path / "certs", robot)
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    stack = Stack(tmp_path, port, robot)
    n_ticks = 100
    try:
        router_file = str(dep.config_files["router"])
        stack.start("router", ["router", "--listen", endpoint, "--zenoh-config", router_file],
                    module="deploy.security")
        assert wait_port(port, 20.0)
        common = ["--robot", robot, "--lockstep"]
        for name, args in (("sim", ["sim", *common, "--duration", str(n_ticks * 0.02)]),
                           ("predictor", ["predictor", *common, "--method", "ldn3"]),
                           ("controller", ["controller", *common, "--gain", "high"])):
            stack.start(name, args, env=dep.env(name, endpoint))
        with session(dep, endpoint, "launcher") as bus, session(dep, endpoint, "viz") as intruder:
            commands = bus.queue(topics.servo_command, 10_000)
            applied = bus.queue(topics.servo_applied, 10_000)
            keys = [topics.alive(n) for n in ("sim", "predictor", "controller")]
            wait_for(lambda: bus.wait_alive(keys, 1.0), 120.0, "sim, predictor and controller alive", poll_s=0.0,
                     between=stack.check_alive)
            start = bus.publisher(topics.run_control)
            evil = intruder.publisher(topics.servo_command, express=True)
            arm = load_run_config([], []).arm
            lower, upper = arm.servo_lower_rad, arm.servo_upper_rad
            status: dict = {}
            deadline = time.monotonic() + 60
            while not status.get("done"):
                assert time.monotonic() < deadline, status
                start.put(msg.encode(msg.RunControl(0, time.time_ns(), command="start", run_id="sec")))
                for k in range(status.get("tick", 0), status.get("tick", 0) + 5):
                    evil.put(msg.encode(msg.ServoCommand(k, 0, goal_rad=[lower] * 6)))
                raw = bus.get(topics.config("sim"), timeout_s=2.0)
                status = json.loads(raw) if raw else {}
            ctl = json.loads(bus.get(topics.config("controller"), timeout_s=2.0))
            sent = {m.tick: m.goal_rad
                    for m in (msg.decode(p, msg.ServoCommand) for _k, p in commands.drain())}
            got = {m.tick: m.goal_rad
                   for m in (msg.decode(p, msg.ServoApplied) for _k, p in applied.drain())}
    finally:
        stack.stop()
    assert status["tick"] == n_ticks and ctl["modes"]["fresh"] == n_ticks  # predictor and controller over TLS
    assert sorted(got) == list(range(n_ticks))
    for k, goal in got.items():
        assert np.array_equal(goal, np.clip(sent[k], lower, upper)), k
        assert not np.all(goal == lower)
