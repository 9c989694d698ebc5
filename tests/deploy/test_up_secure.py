"""``softsmith up --secure``: the whole stack over mutual TLS with the router's access control gives, in
lockstep, exactly the run of the unsecured stack of the same seed (the oracle: lockstep is deterministic,
so security may change nothing but the transport).

The two runs go concurrently (lockstep does not depend on the load), so the test costs about one run.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from common import messages as msg
from core.run.trace import Trace
from services.recorder.mcap_io import read_mcap

DURATION_S = 5.0
SEED = 4
ARRAYS = ("pose", "reference", "command_rad", "applied_rad", "predicted_pose", "correction")


def _start(up, out: Path, *extra: str):
    return up("--lockstep", "--method", "ldn3", "--gain", "high", "--seed", str(SEED), "--duration", str(DURATION_S),
              "--out", str(out), *extra)


def test_secured_lockstep_run_equals_the_unsecured_one(tmp_path, up):
    procs = {"plain": _start(up, tmp_path / "plain"), "secure": _start(up, tmp_path / "secure", "--secure")}
    summaries = {name: p.summary() for name, p in procs.items()}
    plain, secure = summaries["plain"], summaries["secure"]
    assert plain["realtime"]["security"] == "none" and secure["realtime"]["security"] == "tls+acl"

    # secured for real: the TLS router with the ACL file, every service with its own identity
    run_dir = Path(secure["run_dir"])
    services = {s["name"]: s for s in json.loads((run_dir / "services.json").read_text())}
    assert set(services) == {"router", "sim", "predictor", "controller", "recorder", "viz"}
    router_argv = services["router"]["argv"]
    assert router_argv[2] == "deploy.security" and router_argv[router_argv.index("--listen") + 1].startswith("tls/")
    acl = json.loads((run_dir / "certs" / "router.json5").read_text())["access_control"]
    assert acl["enabled"] and acl["default_permission"] == "deny"
    for name in services:
        assert (run_dir / "certs" / f"{name}.pem").exists()
        if name != "router":  # each client's file names its own certificate
            own = json.loads((run_dir / "certs" / f"{name}.json5").read_text())
            tls = own["transport"]["link"]["tls"]
            assert tls["connect_certificate"] == str(run_dir / "certs" / f"{name}.pem")
            # the hot path's peers listen on mutual TLS themselves and enforce the same access control
            peer = name in ("sim", "predictor", "controller")
            assert ("listen_certificate" in tls and tls["enable_mtls"]) == peer, name
            if peer:
                assert own["access_control"]["default_permission"] == "deny"
                assert own["access_control"]["rules"][:len(acl["rules"])] == acl["rules"]
    assert not (run_dir / "certs" / "ca.key").exists()  # nothing more can be signed with the run's CA
    assert all(s["exit_code"] == 0 for s in services.values()), {n: s["exit_code"] for n, s in services.items()}

    # the same run, tick for tick
    a, b = (Trace.load(Path(s["run_dir"]) / "trace.npz") for s in (plain, secure))
    assert len(a) == len(b) == int(DURATION_S / 0.02)
    for name in ARRAYS:
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert secure["tracking_rms_mm"] == plain["tracking_rms_mm"]
    assert secure["realtime"]["correction_modes"] == plain["realtime"]["correction_modes"]
    assert secure["realtime"]["correction_modes"]["fresh"] == len(b)  # the predictor's corrections got through
    # every stream got through the ACL as without it: per key, the same ticks recorded. (Not the same count:
    # a lockstep sim whose command is late by RESEND_AFTER_S publishes its pose again - and the predictor
    # answers it again - so on a loaded machine the duplicates differ from run to run.)
    assert recorded_ticks(Path(secure["run_dir"])) == recorded_ticks(Path(plain["run_dir"]))


def recorded_ticks(run_dir: Path) -> dict[str, set[int]]:
    """key (below softsmith/<robot>/) -> the ticks of the messages recorded on it."""
    out: dict[str, set[int]] = {}
    for key, _t, payload in read_mcap(run_dir / "run.mcap"):
        out.setdefault(key.split("/", 2)[-1], set()).add(msg.decode_any(payload).tick)
    return out
