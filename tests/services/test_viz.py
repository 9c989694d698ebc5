"""The viewer service: bus messages -> Rerun entities, read back from the .rrd and compared with the
values computed here from what was published (the oracle is the published data itself)."""

from __future__ import annotations

import json
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import msgpack
import numpy as np
import pytest
import rerun as rr
from rerun.chunk import RrdReader
from rerun_reading import (
    listen_addresses,
    read_rrd,
    read_stamps,
    read_times,
    saving_rerun_viewer,
    scalar_series,
    static_text,
    strips,
)
from waiting import process_running, wait_for

from common.bus import BusConfig, MemoryBus, QueryError
from common.bus.zenoh_bus import ZenohBus
from common.errors import BusError, ConfigError, InputError
from common.messages import (
    ArmShape,
    ControllerState,
    Correction,
    Pose,
    PredictorStats,
    RunControl,
    ServoApplied,
    ServoCommand,
    decode_any,
    encode,
)
from common.topics import Topics
from core.run.trace import Trace
from services.viz.blueprint import ARM_VIEW_DISTANCE_M, ARM_VIEW_TARGET_ABOVE_TIP_M, make_blueprint
from services.viz.logging import RunLogger
from services.viz.service import VizParams, loopback_port, run_viz

# the service writes no RRD footer by default (see services.viz.service); reading such a file is expected
pytestmark = pytest.mark.filterwarnings("ignore:RRD file has no footer")

ROOT = Path(__file__).resolve().parents[2]
D = 7
DT = 0.02
N = 40
TOPICS = Topics("sim0")


# ---------------------------------------------------------------------------------------------------
# a synthetic run


def synthetic_run(n: int = N, seed: int = 3) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    k = np.arange(n)
    pose = np.zeros((n, 6))
    pose[:, 0] = 0.05 * np.cos(0.15 * k) + 1e-4 * rng.standard_normal(n)
    pose[:, 1] = 0.05 * np.sin(0.15 * k) + 1e-4 * rng.standard_normal(n)
    pose[:, 2] = -0.4 + 1e-3 * np.sin(0.05 * k)
    pose[:, 3:] = 0.1 * rng.standard_normal((n, 3))
    reference = pose + np.concatenate([5e-3 * rng.standard_normal((n, 3)), np.zeros((n, 3))], axis=1)
    correction = 2e-3 * rng.standard_normal((n, 6))
    shapes = np.stack([np.linspace([0, 0, 0], pose[i, :3], 5) for i in range(n)])
    command = 0.5 * rng.standard_normal((n, 6))
    applied = np.clip(command, -0.6, 0.6)
    return {
        "pose": pose,
        "reference": reference,
        "correction": correction,
        "shapes": shapes,
        "command": command,
        "applied": applied,
    }


def mode_at(k: int) -> str:
    return "stale" if 10 <= k < 15 else "fresh"


LATE_CORRECTION_TICK = 3  # its correction is published after pose 3 + D, the other pairing path
STAMP_LAG_NS = 1_000_000  # the other messages of a tick are stamped 1 ms after its pose


def pose_stamp_ns(k: int) -> int:
    """The synthetic pose of tick k was made at this wall time: 7 ms per tick, from late 2023."""
    return 1_700_000_000_000_000_000 + k * 7_000_000


def messages(run: dict[str, np.ndarray]) -> list[tuple[str, bytes]]:
    """(key, payload) in the order a live run would publish them, one tick late correction."""
    out: list[tuple[str, bytes]] = []
    late: list[tuple[str, bytes]] = []
    out.append((TOPICS.run_control, encode(RunControl(0, 0, command="start", run_id="run-1"))))
    for k in range(len(run["pose"])):
        # the producers' clock: not the run's time (a lockstep run goes faster), the pose made first
        pose_stamp = pose_stamp_ns(k)
        stamp = pose_stamp + STAMP_LAG_NS
        x, r = run["pose"][k], run["reference"][k]
        out.append((TOPICS.pose, encode(Pose.from_vector(k, pose_stamp, x))))
        correction = Correction(k, stamp, delta_pose=run["correction"][k], variance=np.full(6, 1e-6), healthy=True)
        corr = (TOPICS.correction, encode(correction))
        (late if k == LATE_CORRECTION_TICK else out).append(corr)
        if k == LATE_CORRECTION_TICK + D + 2:
            out.extend(late)
        out.append((TOPICS.controller_state, encode(ControllerState(k, stamp, reference=r, error=x - r,
                                                                    predicted_pose=x, mode=mode_at(k)))))
        out.append((TOPICS.servo_command, encode(ServoCommand(k, stamp, goal_rad=run["command"][k]))))
        out.append((TOPICS.servo_applied, encode(ServoApplied(k, stamp, goal_rad=run["applied"][k]))))
        out.append((TOPICS.arm_shape, encode(ArmShape(k, stamp, points_m=run["shapes"][k]))))
        out.append((TOPICS.predictor_stats, encode(PredictorStats(k, stamp, dictionary_size=k, training_lag_ticks=D,
                                                                  mean_variance=1e-4 * k, updates=k, rejected=0))))
    return out


def garbage() -> tuple[list[tuple[str, bytes]], dict[str, int]]:
    """Bad payloads and the rejection reason each must be counted under."""
    obj = msgpack.unpackb(encode(Pose.from_vector(5, 0, np.zeros(6))))
    obj["position_m"] = [float("nan"), 0.0, 0.0]
    old = msgpack.unpackb(encode(Pose.from_vector(5, 0, np.zeros(6))))
    old["schema_version"] = 99
    items = [
        (TOPICS.pose, b"\x00\xff\xfe not msgpack"),  # garbage
        (TOPICS.pose, msgpack.packb([1, 2, 3])),  # not_a_map
        (TOPICS.pose, msgpack.packb(obj)),  # non_finite
        (TOPICS.pose, msgpack.packb(old)),  # version
        (TOPICS.correction, encode(Pose.from_vector(5, 0, np.ones(6)))),  # wrong_topic
        (f"{TOPICS.prefix}/somebody/else", encode(Pose.from_vector(5, 0, np.ones(6)))),  # unknown_key
        (TOPICS.pose, b""),  # garbage
    ]
    expected = {
        "garbage": 2,
        "not_a_map": 1,
        "non_finite": 1,
        "version": 1,
        "wrong_topic": 1,
        "unknown_key": 1,
    }
    return items, expected


# ---------------------------------------------------------------------------------------------------
# the service loop on a MemoryBus


def start_viz(bus: MemoryBus, params: VizParams, announce=None) -> tuple[threading.Thread, threading.Event, list]:
    stop = threading.Event()
    result: list = []

    def target() -> None:
        try:
            result.append(run_viz(bus, params, stop, announce=announce))
        except BaseException as exc:  # surfaced by the test, not lost in the thread
            result.append(exc)

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    return thread, stop, result


def query_config(bus, timeout_s: float = 2.0) -> dict:
    reply = bus.get(TOPICS.config("viz"), timeout_s=timeout_s)
    assert reply is not None, "viz/config did not answer"
    return json.loads(reply)


def wait_received(bus, n: int, timeout_s: float = 10.0) -> dict:
    """The viewer's config reply once it has received ``n`` messages (the last reply after ``timeout_s``)."""
    replies = []

    def enough() -> bool:
        replies.append(query_config(bus))
        return replies[-1]["counters"]["received"] >= n

    wait_for(enough, timeout_s, poll_s=0.01)
    return replies[-1]


def stop_viz(thread: threading.Thread, stop: threading.Event, result: list):
    stop.set()
    thread.join(timeout=20)
    assert not thread.is_alive(), "run_viz did not stop"
    assert len(result) == 1
    if isinstance(result[0], BaseException):
        raise result[0]
    return result[0]


@pytest.fixture(scope="module")
def live_run(tmp_path_factory):
    """One synthetic run through run_viz on a MemoryBus: (run data, counters, config reply, records)."""
    rrd = tmp_path_factory.mktemp("viz") / "live.rrd"
    viz_bus = MemoryBus()
    pub = viz_bus.session()
    thread, stop, result = start_viz(viz_bus, VizParams(rrd_path=str(rrd), dt_s=DT, delay_ticks=D))
    assert pub.wait_alive([TOPICS.alive("viz")], 10.0), "viz never became alive"
    run = synthetic_run()
    good = messages(run)
    bad, expected_rejections = garbage()
    publishers: dict = {}
    items = good[:50] + bad + good[50:]
    for key, payload in items:
        if key not in publishers:
            publishers[key] = pub.publisher(key)
        publishers[key].put(payload)
    cfg = wait_received(pub, len(items))
    with pytest.raises(QueryError, match="read-only"):
        pub.get(TOPICS.config("viz"), b'{"dt_s": 1}', timeout_s=2.0)
    counters = stop_viz(thread, stop, result)
    assert not pub.alive(TOPICS.alive("viz")), "the token outlived the service"
    pub.close()
    viz_bus.close()
    return {
        "run": run,
        "counters": counters,
        "config": cfg,
        "rec": read_rrd(rrd),
        "rrd": rrd,
        "n_good": len(good),
        "n_bad": len(bad),
        "rejections": expected_rejections,
    }


def test_counters_and_config_reply(live_run):
    counters, cfg = live_run["counters"], live_run["config"]
    assert counters.received == live_run["n_good"] + live_run["n_bad"]
    assert counters.logged == live_run["n_good"]
    assert {k: v for k, v in counters.rejected.items() if v} == live_run["rejections"]
    assert counters.dropped == 0
    assert cfg["service"] == "viz"
    assert cfg["params"]["delay_ticks"] == D and cfg["params"]["dt_s"] == DT
    assert cfg["counters"]["received"] == counters.received
    assert cfg["urls"]["rrd"] == str(live_run["rrd"])


def test_tracking_error_equals_pose_minus_reference(live_run):
    run, rec = live_run["run"], live_run["rec"]
    e_mm = (run["pose"][:, :2] - run["reference"][:, :2]) * 1000.0
    ex, ey, exy = (scalar_series(rec, f"errors/tracking/{a}_mm") for a in ("x", "y", "xy"))
    assert sorted(exy) == list(range(N))
    for k in range(N):
        assert ex[k] == pytest.approx(e_mm[k, 0], rel=1e-12, abs=1e-12)
        assert ey[k] == pytest.approx(e_mm[k, 1], rel=1e-12, abs=1e-12)
        assert exy[k] == pytest.approx(np.linalg.norm(e_mm[k]), rel=1e-12)
    # spot check written out: tick 10
    assert exy[10] == pytest.approx(1000.0 * np.linalg.norm(run["pose"][10, :2] - run["reference"][10, :2]))


def test_modelling_error_once_the_future_is_known(live_run):
    run, rec = live_run["run"], live_run["rec"]
    x, y_hat = run["pose"], run["correction"]
    model = scalar_series(rec, "errors/modelling/xy_mm")
    # logged at the prediction tick j, only where x_{j+D} exists (the last D ticks have no future)
    assert sorted(model) == list(range(N - D))
    for j in range(N - D):
        want = 1000.0 * np.linalg.norm(y_hat[j, :2] - (x[j + D, :2] - x[j, :2]))
        assert model[j] == pytest.approx(want, rel=1e-12), j
    actual_x = scalar_series(rec, "actual_change/x_mm")
    corr_x = scalar_series(rec, "correction/x_mm")
    corr_y = scalar_series(rec, "correction/y_mm")
    assert actual_x[LATE_CORRECTION_TICK] == pytest.approx(
        1000.0 * (x[LATE_CORRECTION_TICK + D, 0] - x[3, 0])
    )
    assert sorted(corr_x) == list(range(N))
    for j in range(N):
        assert corr_x[j] == pytest.approx(1000.0 * y_hat[j, 0], rel=1e-12)
        assert corr_y[j] == pytest.approx(1000.0 * y_hat[j, 1], rel=1e-12)


def test_backbone_and_paths_equal_published_points(live_run):
    run, rec = live_run["run"], live_run["rec"]
    backbone = strips(rec, "world/arm/backbone")
    assert sorted(backbone) == list(range(N))
    for k in range(N):
        # Rerun stores positions as float32
        np.testing.assert_array_equal(backbone[k][0], run["shapes"][k].astype(np.float32))
    tip = strips(rec, "world/tip/path")
    ref = strips(rec, "world/reference/path")
    xy = strips(rec, "xy/measured")
    for k in range(N):
        prev = max(k - 1, 0)
        want = np.stack([run["pose"][prev, :3], run["pose"][k, :3]]).astype(np.float32)
        np.testing.assert_array_equal(tip[k][0], want)
        want_ref = np.stack([run["reference"][prev, :3], run["reference"][k, :3]]).astype(np.float32)
        np.testing.assert_array_equal(ref[k][0], want_ref)
        np.testing.assert_array_equal(xy[k][0][:, :2], want[:, :2])
        np.testing.assert_array_equal(xy[k][0][:, 2], [0.0, 0.0])


def test_servos_stats_mode_and_time(live_run):
    run, rec = live_run["run"], live_run["rec"]
    for i in (0, 3, 5):
        cmd = scalar_series(rec, f"servos/command/servo{i}_rad")
        app = scalar_series(rec, f"servos/applied/servo{i}_rad")
        assert [cmd[k] for k in range(N)] == run["command"][:, i].tolist()
        assert [app[k] for k in range(N)] == run["applied"][:, i].tolist()
    size = scalar_series(rec, "predictor/dictionary_size")
    var = scalar_series(rec, "predictor/mean_variance")
    lag = scalar_series(rec, "predictor/training_lag_ticks")
    assert size == {k: float(k) for k in range(N)}
    assert lag == {k: float(D) for k in range(N)}
    assert var[20] == pytest.approx(2e-3)
    # the mode is logged when it changes
    modes = rec["controller/mode"]["text"]
    assert {k: v[0][0] for k, v in modes.items()} == {0: "mode: fresh", 10: "mode: stale", 15: "mode: fresh"}
    assert rec["run/events"]["text"][0][0][0] == "run run-1: start at tick 0"
    times = read_times(live_run["rrd"], "errors/tracking/xy_mm")
    assert all(times[k] == pytest.approx(k * DT, abs=1e-9) for k in range(N))


def test_the_stamp_timeline_is_the_messages_source_time(live_run):
    """Each entity is on ``stamp`` at its message's stamp_ns (to the ns); what pairs messages at the stamp of
    the pose of its tick; ``time`` stays the run's time k dt."""
    rrd = live_run["rrd"]
    for entity in ("world/tip/path", "xy/measured", "errors/tracking/xy_mm", "errors/modelling/xy_mm"):
        stamps = read_stamps(rrd, entity)
        assert stamps and all(t == pose_stamp_ns(k) for k, t in stamps.items()), entity
    for entity in ("world/arm/backbone", "correction/x_mm", "world/reference/path", "servos/command/servo0_rad",
                   "predictor/dictionary_size"):
        stamps = read_stamps(rrd, entity)
        assert sorted(stamps) == list(range(N)), entity
        assert all(t == pose_stamp_ns(k) + STAMP_LAG_NS for k, t in stamps.items()), entity
    times = read_times(rrd, "world/tip/path")
    assert all(times[k] == pytest.approx(k * DT, abs=1e-9) for k in range(N))


def eye_controls(rrd: Path) -> list[list[tuple[list[float], list[float]]]]:
    """(look_target, position) of each view's EyeControls3D, per blueprint in the file."""
    reader = RrdReader(rrd)
    out = []
    for store in reader.blueprints():
        eyes = []
        for chunk in reader.stream(store=store):
            data = chunk.to_record_batch().to_pydict()
            if "EyeControls3D:look_target" in data:
                eyes.append((data["EyeControls3D:look_target"][-1][0], data["EyeControls3D:position"][-1][0]))
        out.append(eyes)
    return out


def test_the_blueprint_is_framed_on_the_first_pose(live_run):
    """The file holds the blueprint sent at start (top view over the origin) and the one sent with the first pose:
    the 3-D view looks at the first tip position, the top view straight down on its XY."""
    blueprints = eye_controls(live_run["rrd"])  # (the reader does not list them in file order)
    first = next(eyes for eyes in blueprints if len(eyes) == 1)  # only the top view's eye is set
    framed = next(eyes for eyes in blueprints if len(eyes) == 2)
    assert len(blueprints) == 2
    tip = live_run["run"]["pose"][0, :3].astype(np.float32)
    assert [target for target, _ in first] == [[0.0, 0.0, 0.0]]
    # the top view looks at z = 0, the 3-D view at the tip (z < 0 on this synthetic run)
    targets = sorted(((np.array(t, np.float32), np.array(p, np.float32)) for t, p in framed), key=lambda tp: -tp[0][2])
    (top_target, top_eye), (arm_target, arm_eye) = targets
    np.testing.assert_allclose(arm_target, tip + [0.0, 0.0, ARM_VIEW_TARGET_ABOVE_TIP_M], rtol=0, atol=1e-7)
    assert np.linalg.norm(arm_eye - arm_target) == pytest.approx(ARM_VIEW_DISTANCE_M, rel=1e-6)
    assert arm_eye[2] > arm_target[2]  # from above
    np.testing.assert_array_equal(top_target, [tip[0], tip[1], 0.0])
    np.testing.assert_array_equal(top_eye[:2], tip[:2])
    # the eye height that fits 7 cm each side of the centre in half Rerun's 55 degree field of view
    assert top_eye[2] == pytest.approx(0.07 / np.tan(np.radians(27.5)), rel=1e-6)


def test_the_live_file_has_no_footer_unless_asked(live_run, tmp_path):
    """By default the service's .rrd has no footer (its chunk manifest is what grew a long-running
    service's memory; see services.viz.service), and is read back whole all the same (the other
    live_run tests); ``rrd_footer=True`` writes one."""
    assert not rr.bindings.check_for_rrd_footer(str(live_run["rrd"]))
    rrd = tmp_path / "footer.rrd"
    thread, stop, result = start_viz(MemoryBus(), VizParams(rrd_path=str(rrd), rrd_footer=True))
    stop_viz(thread, stop, result)
    assert rr.bindings.check_for_rrd_footer(str(rrd))
    for ok in ("64MiB", "1GB", "5%", "512KiB"):
        assert VizParams(server_memory_limit=ok).server_memory_limit == ok


# ---------------------------------------------------------------------------------------------------
# RunLogger alone


def memory_logger(**kwargs) -> tuple[rr.RecordingStream, RunLogger]:
    rec = rr.RecordingStream("softsmith-test")
    rec.memory_recording()  # a sink that writes nowhere useful: these tests look at the logger's state
    return rec, RunLogger(rec, **kwargs)


def test_logger_rejects_bad_input_and_keeps_its_state():
    _, logger = memory_logger(delay_ticks=D)
    pose = Pose.from_vector(0, 0, np.zeros(6))
    logger.log("pose", pose)
    before = (dict(logger.logged), dict(logger._pose_m), logger._newest_tick)
    with pytest.raises(InputError, match="softsmith message"):
        logger.log("pose", np.zeros(6))
    with pytest.raises(InputError, match="carries Pose"):
        logger.log("pose", Correction(1, 0, delta_pose=np.zeros(6), variance=np.zeros(6), healthy=True))
    with pytest.raises(InputError, match="unknown stream"):
        logger.log("tracker", Pose.from_vector(1, 0, np.zeros(6)))
    assert (dict(logger.logged), dict(logger._pose_m), logger._newest_tick) == before
    with pytest.raises(ConfigError):
        RunLogger(rr.RecordingStream("x"), dt_s=float("nan"))
    with pytest.raises(ConfigError):
        RunLogger(rr.RecordingStream("x"), delay_ticks=0)


def test_logger_restart_clears_the_pairing_buffers():
    _, logger = memory_logger(delay_ticks=D, history_ticks=16)
    for k in range(100):
        logger.log("pose", Pose.from_vector(k, 0, np.zeros(6)))
    assert len(logger._pose_m) <= 2 * 16 + 1  # pruned, bounded
    logger.log("pose", Pose.from_vector(2, 0, np.zeros(6)))  # far behind: a restarted run
    assert list(logger._pose_m) == [2]
    logger.log("run_control", RunControl(0, 0, command="start", run_id="r2"))
    assert logger._pose_m == {}


# ---------------------------------------------------------------------------------------------------
# a whole Trace with send_columns, and the same run message by message


def make_trace(run: dict[str, np.ndarray]) -> Trace:
    n = len(run["pose"])
    trace = Trace.allocate(n, meta={"method": "ldn3", "gain": "medium", "horizon_ticks": D})
    trace.t_s[:] = np.arange(n) * DT
    trace.pose[:] = run["pose"]
    trace.reference[:] = run["reference"]
    trace.correction[:] = run["correction"]
    trace.command_rad[:] = run["command"]
    trace.applied_rad[:] = run["applied"]
    trace.fill_targets(D)
    return trace


def test_log_trace_round_trip_matches_the_live_stream(tmp_path):
    run = synthetic_run(n=30, seed=11)
    trace = make_trace(run)
    rec_t = rr.RecordingStream("softsmith-trace")
    rec_t.set_sinks(rr.FileSink(tmp_path / "trace.rrd"), default_blueprint=make_blueprint())
    RunLogger(rec_t, dt_s=DT, delay_ticks=D).log_trace(trace)
    rec_t.disconnect()
    got = read_rrd(tmp_path / "trace.rrd")

    # oracle 1: the trace's own arrays
    model = scalar_series(got, "errors/modelling/xy_mm")
    assert sorted(model) == list(range(30 - D))
    want = 1000.0 * np.linalg.norm((trace.correction - trace.target)[: 30 - D, :2], axis=1)
    np.testing.assert_allclose([model[j] for j in range(30 - D)], want, rtol=1e-12)
    exy = scalar_series(got, "errors/tracking/xy_mm")
    np.testing.assert_allclose(
        [exy[k] for k in range(30)],
        1000.0 * np.linalg.norm((trace.pose - trace.reference)[:, :2], axis=1),
        rtol=1e-12,
    )
    tip = strips(got, "world/tip/path")
    np.testing.assert_array_equal(tip[7][0], trace.pose[6:8, :3].astype(np.float32))
    cmd = scalar_series(got, "servos/command/servo2_rad")
    assert [cmd[k] for k in range(30)] == trace.command_rad[:, 2].tolist()
    assert '"method": "ldn3"' in static_text(tmp_path / "trace.rrd", "run/meta")
    times = read_times(tmp_path / "trace.rrd", "errors/tracking/xy_mm")
    assert times[29] == pytest.approx(29 * DT)

    # oracle 2: the same run message by message gives the same values on every shared entity
    rec_l = rr.RecordingStream("softsmith-live")
    rec_l.set_sinks(rr.FileSink(tmp_path / "live.rrd"))
    live = RunLogger(rec_l, dt_s=DT, delay_ticks=D)
    topics_kind = {v: k for k, v in TOPICS.streams().items()}
    for key, payload in messages(run):
        live.log(topics_kind[key], decode_any(payload))
    rec_l.disconnect()
    got_live = read_rrd(tmp_path / "live.rrd")
    for entity in (
        "errors/tracking/x_mm",
        "errors/tracking/xy_mm",
        "errors/modelling/xy_mm",
        "correction/y_mm",
        "actual_change/x_mm",
        "servos/applied/servo4_rad",
    ):
        a, b = scalar_series(got, entity), scalar_series(got_live, entity)
        assert sorted(a) == sorted(b), entity
        np.testing.assert_allclose(
            [a[k] for k in sorted(a)], [b[k] for k in sorted(b)], rtol=1e-12, atol=1e-12
        )
    for entity in ("world/tip/path", "world/reference/path", "xy/reference"):
        a, b = strips(got, entity), strips(got_live, entity)
        assert sorted(a) == sorted(b)
        for k in a:
            np.testing.assert_array_equal(a[k], b[k])


def test_log_trace_rejects_a_bad_trace():
    _, logger = memory_logger()
    trace = make_trace(synthetic_run(n=10))
    trace.pose[3, 0] = np.nan
    with pytest.raises(InputError, match="pose"):
        logger.log_trace(trace)
    trace = make_trace(synthetic_run(n=10))
    trace.reference = trace.reference[:, :3]
    with pytest.raises(InputError, match="shapes"):
        logger.log_trace(trace)


# ---------------------------------------------------------------------------------------------------
# parameters


def test_params_validation():
    VizParams()
    for bad in (
        {"dt_s": float("nan")},
        {"dt_s": 0.0},
        {"grpc_port": 70000},
        {"web_port": -1},
        {"robot": "a/b"},
        {"delay_ticks": 0},
        {"queue_capacity": 0},
        {"history_ticks": 7},
        {"serve_grpc": "yes"},
        {"grpc_port": True},
        {"rrd_footer": 1},
        {"server_memory_limit": "abc"},  # rerun itself would silently fall back to its 1 GiB default
        {"server_memory_limit": "0MiB"},
        {"server_memory_limit": "256 MiB"},
        {"server_memory_limit": "1.5GiB"},
        {"server_memory_limit": 256},
    ):
        with pytest.raises(ConfigError):
            VizParams(**bad)
    with pytest.raises(ConfigError, match="nothing to show"):
        run_viz(MemoryBus(), VizParams(), threading.Event())


def test_port_in_use_is_a_bus_error():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        with pytest.raises(BusError, match="not free"):
            loopback_port(s.getsockname()[1])


# ---------------------------------------------------------------------------------------------------
# serving on loopback


def test_serve_binds_loopback_only(tmp_path):
    bus = MemoryBus()
    pub = bus.session()
    announced: list[str] = []
    fixed_web = loopback_port()
    thread, stop, result = start_viz(bus, VizParams(serve_grpc=True, web_port=fixed_web), announce=announced.append)
    try:
        assert pub.wait_alive([TOPICS.alive("viz")], 30.0), "viz never became alive"
        urls = query_config(pub)["urls"]
        assert announced == [urls["web"]]  # what the CLI prints on the console
        assert urls["web"].startswith(f"http://127.0.0.1:{fixed_web}/?url=")
        grpc_port = int(urls["grpc"].split(":")[-1].split("/")[0])
        web_port = int(urls["web"].split(":")[2].split("/")[0])
        assert urls["grpc"] == f"rerun+http://127.0.0.1:{grpc_port}/proxy"
        for port in (grpc_port, web_port):
            assert listen_addresses(port) == {"0100007F"}, f"port {port} listens beyond 127.0.0.1"
        with urllib.request.urlopen(urls["web"].split("?")[0], timeout=5) as reply:
            assert b"<html" in reply.read(4096).lower()
    finally:
        counters = stop_viz(thread, stop, result)
    assert counters.received == 0
    assert not listen_addresses(web_port), "the web viewer outlived the service"


def test_streams_to_a_running_rerun_viewer(tmp_path):
    """--viewer: the run goes live to a Rerun gRPC server already running in another process - the ``rerun``
    CLI of the wheel, as on a desktop, here told to save what it receives instead of opening a window - beside
    the .rrd. What that process received is read back and compared with what was published."""
    port = loopback_port()
    received = tmp_path / "received.rrd"
    with saving_rerun_viewer(port, received) as viewer:
        url = f"rerun+http://127.0.0.1:{port}/proxy"
        bus = MemoryBus()
        pub = bus.session()
        rrd = tmp_path / "beside.rrd"
        thread, stop, result = start_viz(bus, VizParams(rrd_path=str(rrd), viewer_urls=(url,), dt_s=DT,
                                                        delay_ticks=D))
        assert pub.wait_alive([TOPICS.alive("viz")], 20.0), "viz never became alive"
        assert query_config(pub)["urls"]["viewers"] == [url]
        run = synthetic_run()
        publishers: dict = {}
        for key, payload in messages(run):
            publishers.setdefault(key, pub.publisher(key)).put(payload)
        wait_received(pub, len(messages(run)))
        stop_viz(thread, stop, result)  # flushes and disconnects: everything is sent
        viewer.terminate()
        viewer.communicate(timeout=20)
    got = read_rrd(received)
    exy = scalar_series(got, "errors/tracking/xy_mm")
    e_mm = (run["pose"][:, :2] - run["reference"][:, :2]) * 1000.0
    assert sorted(exy) == list(range(N))
    np.testing.assert_allclose([exy[k] for k in range(N)], np.linalg.norm(e_mm, axis=1), rtol=1e-12)
    tip = strips(got, "world/tip/path")
    for k in range(1, N):
        np.testing.assert_array_equal(tip[k][0], run["pose"][k - 1 : k + 1, :3].astype(np.float32))
    backbone = strips(got, "world/arm/backbone")
    np.testing.assert_array_equal(backbone[N - 1][0], run["shapes"][N - 1].astype(np.float32))
    assert read_stamps(received, "world/tip/path") == {k: pose_stamp_ns(k) for k in range(N)}
    # the same as the .rrd written beside it, entity by entity
    assert got.keys() == read_rrd(rrd).keys()


def test_advertised_host_of_a_bind_address():
    import socket as socket_module

    from services.viz.service import advertised_host

    assert advertised_host("127.0.0.1") == "127.0.0.1"
    assert advertised_host("10.0.0.5") == "10.0.0.5"
    assert advertised_host("::1") == "[::1]"
    assert advertised_host("0.0.0.0") == socket_module.getfqdn()  # no client can connect to 0.0.0.0


def test_a_viewer_that_is_not_there_fails_at_once():
    port = loopback_port()  # nothing listens there
    t0 = time.monotonic()
    with pytest.raises(BusError, match="no Rerun viewer answers"):
        run_viz(MemoryBus(), VizParams(viewer_urls=(f"rerun+http://127.0.0.1:{port}/proxy",)), threading.Event())
    assert time.monotonic() - t0 < 5.0
    for bad in ("http://127.0.0.1:9876/proxy", "rerun+http://127.0.0.1/proxy", "rerun+http://127.0.0.1:9876",
                "rerun+http://127.0.0.1:99999/proxy"):
        with pytest.raises(ConfigError, match="not like"):
            VizParams(viewer_urls=(bad,))
    with pytest.raises(ConfigError, match="IP address"):
        VizParams(serve_bind="localhost")


# ---------------------------------------------------------------------------------------------------
# the CLI entry point over real Zenoh, in a subprocess (signals and session closing matter there)


def test_cli_subprocess_over_zenoh(tmp_path):
    port = loopback_port()
    rrd = tmp_path / "cli.rrd"
    env = dict(
        os.environ,
        SOFTSMITH_ZENOH_MODE="peer",
        SOFTSMITH_ZENOH_LISTEN=f"tcp/127.0.0.1:{port}",
        SOFTSMITH_ZENOH_CONNECT="",
        PYTHONPATH=str(ROOT),
    )
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.viz.service", "--rrd", str(rrd)],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        with ZenohBus(
            BusConfig(mode="peer", connect=(f"tcp/127.0.0.1:{port}",), connect_timeout_ms=-1)
        ) as bus:
            deadline = time.monotonic() + 20.0
            wait_for(lambda: bus.alive(TOPICS.alive("viz")), 20.0, "viz to be alive", poll_s=0.05,
                     between=process_running(proc))
            probe = bus.publisher(f"{TOPICS.prefix}/probe/x")
            # warm up the route: probes (counted as unknown keys) until one is seen
            while query_config(bus)["counters"]["received"] == 0:
                probe.put(b"probe")
                assert time.monotonic() < deadline, "no probe reached viz"
                time.sleep(0.02)
            seen = query_config(bus)["counters"]["received"]
            pose_pub = bus.publisher(TOPICS.pose)
            state_pub = bus.publisher(TOPICS.controller_state)
            x = np.array([0.01, 0.02, -0.4, 0.0, 0.0, 0.0])
            r = np.array([0.015, 0.01, -0.4, 0.0, 0.0, 0.0])
            for k in range(5):
                pose_pub.put(encode(Pose.from_vector(k, 0, x)))
                state_pub.put(encode(ControllerState(k, 0, reference=r, error=x - r, predicted_pose=x,
                                                     mode="baseline")))
            cfg = wait_received(bus, seen + 10)
            assert cfg["counters"]["received"] == seen + 10
            assert cfg["counters"]["logged"] == 10
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["viz"]["logged"] == 10
    exy = scalar_series(read_rrd(rrd), "errors/tracking/xy_mm")
    assert exy == {k: pytest.approx(1000.0 * np.hypot(0.005, 0.01)) for k in range(5)}


def test_a_sink_that_stops_writing_is_said_once_and_the_viewer_goes_on(tmp_path, caplog):
    """The .rrd's disk fills (a 256 KiB tmpfs): Rerun's file writer stops. The viewer says so once, counts what it
    logs from then on as unsaved, and keeps receiving, logging and answering until it is stopped."""
    from mounts import tmpfs

    caplog.set_level(logging.WARNING, logger="softsmith.viz")
    rng = np.random.default_rng(5)
    with tmpfs(tmp_path / "disk", "size=256k") as disk:
        viz_bus = MemoryBus()
        pub = viz_bus.session()
        thread, stop, result = start_viz(viz_bus, VizParams(rrd_path=str(disk / "live.rrd"), dt_s=DT, delay_ticks=D))
        assert pub.wait_alive([TOPICS.alive("viz")], 10.0), "viz never became alive"
        shapes = pub.publisher(TOPICS.arm_shape)
        sent = 0

        def full() -> bool:
            nonlocal sent
            for _ in range(50):  # ~40 KB of points a batch, well past the disk within seconds
                shapes.put(encode(ArmShape(sent, 0, points_m=rng.normal(size=(64, 3)))))
                sent += 1
            return bool(wait_received(pub, sent)["counters"]["sink_error"])

        wait_for(full, 30.0, "the viewer to find its sink failed", poll_s=0.05)
        at_failure = query_config(pub)["counters"]
        poses = pub.publisher(TOPICS.pose)
        for k in range(50):
            poses.put(encode(Pose.from_vector(sent + k, 0, [0.01, 0.02, -0.3, 0.0, 0.0, 0.0])))
        wait_received(pub, sent + 50)
        counters = stop_viz(thread, stop, result)
        pub.close()
        viz_bus.close()
    assert counters.received == counters.logged == sent + 50  # nothing refused, nothing dropped
    assert counters.unsaved >= at_failure["unsaved"] + 50  # what came after the failure is counted
    assert "shut down" in counters.sink_error
    said = [r.getMessage() for r in caplog.records if "a sink of the recording stopped" in r.getMessage()]
    assert len(said) == 1 and "live.rrd" in said[0]
