"""The launcher's Stack: the Zenoh settings and identities its processes get (no processes started here,
except one router + client session that show Zenoh accepts the written file)."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest
from waiting import wait_for

from common.bus import ENV_CONFIG_FILE, BusConfig
from common.bus.zenoh_bus import ZenohBus, zenoh_config
from common.errors import ConfigError
from deploy.security import make_deployment, tx_queue_config
from deploy.stack import RECONNECT, TX_QUEUE_BATCHES, Stack, free_port, stack_zenoh_config

PRIORITIES = {"control", "real_time", "interactive_high", "interactive_low", "data_high", "data", "data_low",
              "background"}


def test_plain_stack_gives_every_process_the_transport_file(tmp_path):
    port = free_port()
    stack = Stack(tmp_path, port, "st0")
    assert stack.endpoint == f"tcp/127.0.0.1:{port}"
    assert stack.env[ENV_CONFIG_FILE] == stack.zenoh_config_file == str(tmp_path / "zenoh.json5")
    assert stack.bus_config().zenoh_config_file == stack.zenoh_config_file
    # Zenoh reads every priority's queue length from it (Zenoh's own default is 2 batches)
    conf = zenoh_config(stack.bus_config())
    sizes = json.loads(conf.get_json("transport/link/tx/queue/size"))
    assert set(sizes) == PRIORITIES and set(sizes.values()) == {TX_QUEUE_BATCHES} and TX_QUEUE_BATCHES > 2
    # and accepts it when a session opens (it refuses more than 16 batches at open, not at parse time)
    router = BusConfig(mode="router", connect=(), listen=(stack.endpoint,), zenoh_config_file=stack.zenoh_config_file)
    with ZenohBus(router), ZenohBus(stack.bus_config()) as client:
        assert client.session.info.routers_zid()


def test_secured_stack_gives_each_child_its_identity(tmp_path):
    dep = make_deployment(tmp_path / "certs", "st0", hosts=("127.0.0.1",), extra_config=stack_zenoh_config())
    port = free_port()
    stack = Stack(tmp_path, port, "st0", deployment=dep)
    assert stack.endpoint == f"tls/127.0.0.1:{port}" and stack.zenoh_config_file == ""
    assert stack.bus_config().zenoh_config_file == str(dep.config_files["launcher"])
    # the transport settings are merged into each party's own file, next to its TLS and the router's ACL
    router = json.loads(dep.config_files["router"].read_text())
    assert router["access_control"]["default_permission"] == "deny"
    assert router["transport"]["link"]["tls"]["enable_mtls"] is True
    for name in ("router", "controller", "viz"):
        link = json.loads(dep.config_files[name].read_text())["transport"]["link"]
        assert link["tx"]["queue"]["size"]["real_time"] == TX_QUEUE_BATCHES
        if name != "router":
            assert link["tls"]["connect_certificate"] == str(dep.credentials[name].certificate)


def test_certs_command_writes_the_queue_setting(tmp_path, capsys):
    from deploy import security

    assert security.main(["certs", "--out", str(tmp_path / "a"), "--robot", "st0", "--tx-queue-batches", "8"]) == 0
    files = json.loads(capsys.readouterr().out)
    assert set(files) == {"router", *security.SERVICE_NAMES}
    for path in files.values():
        assert json.loads(Path(path).read_text())["transport"]["link"]["tx"]["queue"]["size"]["data"] == 8
    assert security.main(["certs", "--out", str(tmp_path / "b"), "--tx-queue-batches", "0"]) == 0
    plain = json.loads((tmp_path / "b" / "servos.json5").read_text())["transport"]["link"]
    assert "tx" not in plain and "tls" in plain  # Zenoh's default queues
    for bad in (17, -1, True, 2.5):
        with pytest.raises(ConfigError, match="batches"):
            tx_queue_config(bad)


def test_peers_are_linked_to_each_other_and_to_the_router(tmp_path):
    """The stack's topology (deploy.stack, "The topology"): each peer listens on its own endpoint and connects
    to the router and to every other peer; the env a child gets opens exactly that session."""
    stack = Stack(tmp_path, free_port(), "st0", peers=("sim", "predictor", "controller"))
    assert set(stack.peer_endpoints) == {"sim", "predictor", "controller"}
    assert len(set(stack.peer_endpoints.values())) == 3
    env = {**stack.env, **stack.peer_env("predictor")}
    config = BusConfig.from_env(environ=env)
    assert config.mode == "peer" and config.listen == (stack.peer_endpoints["predictor"],)
    assert config.connect == (stack.endpoint, stack.peer_endpoints["sim"], stack.peer_endpoints["controller"])
    assert config.zenoh_config_file == stack.zenoh_config_file
    assert stack.peer_env("recorder") == {}  # everything else stays a client of the router
    conf = zenoh_config(config)
    assert json.loads(conf.get_json("scouting/gossip/enabled")) is False
    assert json.loads(conf.get_json("connect/retry"))["period_max_ms"] == RECONNECT["period_max_ms"]


def test_a_peer_link_carries_the_loop_while_the_router_is_down(tmp_path):
    """Two peers of a stack and a client of its router: the pose reaches the peer once (not again through the
    router) and the client through the router; with the router gone the peer still gets every pose, and once
    the router is back on its port the client gets them again."""
    stack = Stack(tmp_path, free_port(), "st0", peers=("sim", "controller"))
    router_config = BusConfig(mode="router", connect=(), listen=(stack.endpoint,),
                              zenoh_config_file=stack.zenoh_config_file)
    peer = {name: BusConfig.from_env(environ={**stack.env, **stack.peer_env(name)}) for name in ("sim", "controller")}
    key = "softsmith/st0/tracker/pose"
    router = ZenohBus(router_config)
    try:
        with ZenohBus(peer["sim"]) as sim, ZenohBus(peer["controller"]) as ctl, ZenohBus(stack.bus_config()) as client:
            at_peer, at_client = ctl.queue(key, 10_000), client.queue(key, 10_000)
            pub = sim.publisher(key)
            assert pub.wait_matched(10.0)
            sent = 0

            def put(n: int) -> None:
                nonlocal sent
                for _ in range(n):
                    pub.put(str(sent).encode())
                    sent += 1
                    time.sleep(0.002)

            wait_for(lambda: (put(1), at_client.drain() != [])[1], 20.0, "the client hears the peer via the router")
            at_peer.drain()
            first = sent
            put(50)
            router.close()
            put(100)
            router = ZenohBus(router_config)
            wait_for(lambda: (put(1), at_client.drain() != [])[1], 20.0, "the client hears the peer again")
            put(20)
            got: list[int] = []
            wait_for(lambda: (got.extend(int(p) for _k, p in at_peer.drain()), got and got[-1] == sent - 1)[1],
                     10.0, "every pose at the peer")
    finally:
        router.close()
    # every pose once, in order, router or not (from the first after the drain; one put then may still have been
    # on the way)
    assert got[0] <= first and got == list(range(got[0], sent))

