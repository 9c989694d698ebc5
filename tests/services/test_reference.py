"""The external reference: ``softsmith reference`` publishing ``controller/reference`` and the controller
following it (``--external-reference``), holding it when it stops, refusing what it must not follow.

The oracles: the controller's own built-in trajectory (the same config and seed, run without the stream), the
positions published, and the rule of :class:`~core.control.trajectories.StreamedReference` written out here.
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
from launch import softsmith_argv
from memory_stack import run_lockstep
from waiting import process_running, wait_for

from common import messages as msg
from common.bus import BusConfig, MemoryBus, MemoryHub
from common.bus.zenoh_bus import ZenohBus
from common.errors import ConfigError, InputError
from common.topics import Topics
from core.control.trajectories import ReferenceRejected, StreamedReference, make_trajectory
from core.run.bus_trace import trace_from_messages
from core.run.config import load_run_config, with_run
from services.controller.service import ControllerService, ControllerServiceParams
from services.reference.service import LineFeed, ReferenceService, parse_point, read_points_csv

ROOT = Path(__file__).resolve().parents[2]
DT = 0.02
TOPICS = Topics("ref")
#: 4 s of spiral, then the 5 cm circle: 16 s in all (the constant-speed spiral needs |w| T > 1: 0.5 x 4 = 2)
CIRCLE = ["protocol.duration_s=16", "trajectory.spiral_s=4", "protocol.transient_end_s=4"]


def circle_config(extra: tuple[str, ...] = ()):
    """The circle's config with ``extra`` overrides in place of CIRCLE's of the same key."""
    keys = {o.split("=", 1)[0] for o in extra}
    base = [o for o in CIRCLE if o.split("=", 1)[0] not in keys]
    return with_run(load_run_config([], [*base, *extra]), method="baseline", gain="medium")


def states(sent: list[tuple[str, bytes]]) -> dict[int, msg.ControllerState]:
    return {m.tick: m for m in (msg.decode(p, msg.ControllerState) for k, p in sent if k == TOPICS.controller_state)}


def tracking_rms_mm(sent, config, seed) -> float:
    meta = {"method": "baseline", "gain": "medium", "seed": seed, "transient_end_s": 4.0}
    trace = trace_from_messages(sent, topics=TOPICS, meta=meta, horizon_ticks=config.predictor.horizon_ticks, dt_s=DT)
    e = (trace.pose[:, :2] - trace.reference[:, :2]) * 1e3
    return float(np.sqrt(np.mean(np.sum(e[200:] ** 2, axis=1))))  # the circle: after the 4 s build-up


def controller(config, *, external: bool, params: ControllerServiceParams | None = None):
    return lambda bus: ControllerService(bus, config, lockstep=True, topics=TOPICS, external_reference=external,
                                         params=params)


@pytest.fixture(scope="module")
def built_in_and_published():
    """The built-in circle and the same circle published by ReferenceService, seeds 0-4 of the built-in."""
    config = circle_config()
    builtin = {seed: run_lockstep(config, [controller(config, external=False)], topics=TOPICS, seed=seed)[0]
               for seed in range(5)}
    sent, services = run_lockstep(config, [lambda bus: ReferenceService(bus, config, topics=TOPICS),
                                           controller(config, external=True)], topics=TOPICS, seed=0)
    return config, builtin, sent, services


def test_the_controller_follows_a_published_circle_like_the_built_in_one(built_in_and_published):
    config, builtin, sent, services = built_in_and_published
    ours, theirs = states(sent), states(builtin[0])
    assert sorted(ours) == sorted(theirs) == list(range(config.n_ticks))
    # the reference it used: the built-in one from tick 1 on (the sample of tick k was published on pose k - 1);
    # at tick 0 only the sample of tick 1 is there, extrapolated back one tick
    diff_m = np.array([np.max(np.abs(ours[k].reference - theirs[k].reference)) for k in range(config.n_ticks)])
    assert np.max(diff_m[1:]) == 0.0
    first = next(msg.decode(p, msg.Pose) for k, p in sent if k == TOPICS.pose)
    trajectory = make_trajectory(config.trajectory, first.to_vector())
    r1, r1_dot = trajectory.sample(DT)
    np.testing.assert_allclose(ours[0].reference, r1 - r1_dot * DT, rtol=0, atol=1e-15)
    # the same tracking error: closer to the built-in run of the same seed than that run is to the other seeds' (the
    # mean distance over four of them: one other seed alone may land close by chance)
    same_seed = abs(tracking_rms_mm(sent, config, 0) - tracking_rms_mm(builtin[0], config, 0))
    noise = float(np.mean([abs(tracking_rms_mm(builtin[s], config, s) - tracking_rms_mm(builtin[0], config, 0))
                           for s in range(1, 5)]))
    assert same_seed < 0.1 * noise, (same_seed, noise)
    status = services[-1].status()["reference"]
    assert status == {"source": "external", "state": "live", "accepted": config.n_ticks, "rejected": {},
                      "stale_events": 0}
    assert services[1].status()["published"] == config.n_ticks


def circle_at(k: int, centre: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A 2 cm circle at 1 rad/s around ``centre`` at tick k: pose and rate."""
    w, r = 1.0, 0.02
    pose, rate = centre.copy(), np.zeros(6)
    pose[:2] += r * np.array([np.cos(w * k * DT) - 1.0, np.sin(w * k * DT)])
    rate[:2] = r * w * np.array([-np.sin(w * k * DT), np.cos(w * k * DT)])
    return pose, rate


class Guide:
    """Publishes the reference of tick k + 1 after each round of a run (the hook of run_lockstep), except on the
    ticks ``silent`` says; ``extra(k)`` may add payloads of its own."""

    def __init__(self, hub: MemoryHub, silent=lambda k: False, extra=None) -> None:
        self.bus = MemoryBus(hub)
        self.pub = self.bus.publisher(TOPICS.reference)
        self.poses = self.bus.latest(TOPICS.pose)
        self.centre: np.ndarray | None = None
        self.sent: dict[int, np.ndarray] = {}
        self.silent, self.extra = silent, extra

    def __call__(self, k_next: int) -> None:
        payload = self.poses.take()
        if payload is None:
            return
        pose = msg.decode(payload, msg.Pose)
        if self.centre is None:
            self.centre = pose.to_vector()
        k = pose.tick + 1
        if self.extra is not None:
            self.extra(self, k)
        if not self.silent(k):
            r, r_dot = circle_at(k, self.centre)
            self.pub.put(msg.encode(msg.Reference(k, 0, pose=r, rate=r_dot)))
            self.sent[k] = r


def test_holds_the_last_pose_when_the_stream_stops_and_resumes(caplog):
    """No sample for ticks 101-200: the reference is extrapolated until it is stale_after_s old (0.1 s here,
    from the config key), then held still; at tick 201 it follows the stream again."""
    config = circle_config(("protocol.duration_s=6",))
    params = ControllerServiceParams(reference_stale_after_s=0.1)
    hub = MemoryHub()
    guide = Guide(hub, silent=lambda k: 100 < k <= 200)
    with caplog.at_level(logging.INFO, logger="softsmith.controller"):
        sent, services = run_lockstep(config, [controller(config, external=True, params=params)], topics=TOPICS,
                                      hub=hub, between=guide)
    got = {k: s.reference for k, s in states(sent).items()}
    last_pose, last_rate = circle_at(100, guide.centre)
    for k in range(101, 300):
        if k <= 105:  # 0.1 s = 5 ticks after the sample of tick 100: extrapolated
            want = last_pose + last_rate * (k - 100) * DT
        elif k <= 200:  # stale: held where the extrapolation stopped
            want = last_pose + last_rate * 0.1
        else:
            want = guide.sent[k]
        np.testing.assert_allclose(got[k], want, rtol=0, atol=1e-12, err_msg=f"tick {k}")
    status = services[-1].status()["reference"]
    assert status["stale_events"] == 1 and status["state"] == "live" and status["rejected"] == {}
    lines = [r.getMessage() for r in caplog.records if "external reference" in r.getMessage()]
    assert len(lines) == 2 and "stale at tick 106" in lines[0] and "back at tick 201" in lines[1]


def test_refuses_and_counts_non_finite_and_out_of_workspace_references(caplog):
    """Ticks 50-59 send a NaN reference (built by hand: the message class itself refuses NaN) and one 0.3 m away
    instead of the good one; the controller keeps the last good sample (extrapolated, then held), counts each
    refusal by reason, says so in one log line, and takes the stream again from tick 60."""
    config = circle_config(("protocol.duration_s=2",))
    hub = MemoryHub()

    def bad(guide: Guide, k: int) -> None:
        if 50 <= k < 60:
            wire = msgpack.unpackb(msg.encode(msg.Reference(k, 0, pose=np.zeros(6), rate=np.zeros(6))))
            wire["pose"] = [float("nan")] * 6
            guide.pub.put(msgpack.packb(wire))
            far = guide.centre.copy()
            far[0] += 0.3
            guide.pub.put(msg.encode(msg.Reference(k, 0, pose=far, rate=np.zeros(6))))

    guide = Guide(hub, silent=lambda k: 50 <= k < 60, extra=bad)
    with caplog.at_level(logging.WARNING, logger="softsmith.controller"):
        sent, services = run_lockstep(config, [controller(config, external=True)], topics=TOPICS, hub=hub,
                                      between=guide)
    got = {k: s.reference for k, s in states(sent).items()}
    assert len(got) == config.n_ticks  # a command every tick: nothing stopped the loop
    last_pose, last_rate = circle_at(49, guide.centre)
    for k in range(50, 60):  # within the default stale_after_s (0.2 s = 10 ticks) of the sample of tick 49
        np.testing.assert_allclose(got[k], last_pose + last_rate * (k - 49) * DT, rtol=0, atol=1e-12)
    np.testing.assert_allclose(got[60], guide.sent[60], rtol=0, atol=0)
    ctl = services[-1].status()
    assert ctl["reference"]["rejected"] == {"non_finite": 10, "workspace": 10}
    assert ctl["reference"]["accepted"] == config.n_ticks - 10
    assert ctl["rejected_messages"] == 10
    lines = [r.getMessage() for r in caplog.records if "refused a reference" in r.getMessage()]
    assert len(lines) == 1, lines
    assert "non_finite" in lines[0] and "NaN" in lines[0]


def test_a_reference_sent_before_the_first_pose_is_kept():
    """The reference of tick 0 published before the run starts: the controller's reference of tick 0 is it."""
    config = circle_config(("protocol.duration_s=0.2",))
    hub = MemoryHub()
    early = np.array([0.01, -0.01, -0.38, 0.0, 0.0, 0.0])
    pub = MemoryBus(hub).publisher(TOPICS.reference)
    # the controller is up before the sim's first pose: publish between its start and the run's
    ctl = ControllerService(MemoryBus(hub), config, lockstep=True, topics=TOPICS, external_reference=True)
    pub.put(msg.encode(msg.Reference(0, 0, pose=early, rate=np.zeros(6))))
    sent, _ = run_lockstep(config, [lambda bus: ctl], topics=TOPICS, hub=hub)
    got = states(sent)
    np.testing.assert_array_equal(got[0].reference, early)
    np.testing.assert_array_equal(got[5].reference, early)  # still within 0.2 s, zero rate
    assert ctl.status()["reference"]["accepted"] == 1


# ---------------------------------------------------------------------------------------------------
# StreamedReference alone


def test_streamed_reference_rule():
    hold = np.array([0.0, 0.0, -0.4, 0.1, 0.0, 0.0])
    ref = StreamedReference(hold, stale_after_s=0.1, max_offset_m=0.05)
    np.testing.assert_array_equal(ref.sample(0.0)[0], hold)
    assert not ref.has_sample and ref.stale
    pose = hold + np.array([0.01, 0.0, 0.0, 0.0, 0.0, 0.0])
    rate = np.array([0.1, 0.0, 0.0, 0.0, 0.0, 0.0])
    ref.update(1.0, pose, rate)
    # ahead of its time: extrapolated back
    np.testing.assert_allclose(ref.sample(0.98)[0], pose - 0.002 * np.eye(6)[0], atol=1e-15)
    np.testing.assert_allclose(ref.sample(1.05)[0], pose + 0.005 * np.eye(6)[0], atol=1e-15)
    assert not ref.stale
    r, r_dot = ref.sample(2.0)
    np.testing.assert_allclose(r, pose + 0.01 * np.eye(6)[0], atol=1e-15)
    assert ref.stale and not r_dot.any()
    # the workspace: 5 cm around the hold pose, for the position and for where the rate takes it
    for bad_pose, bad_rate in ((hold + 0.06 * np.eye(6)[1], np.zeros(6)), (pose, 0.5 * np.eye(6)[0])):
        with pytest.raises(ReferenceRejected, match="farther than 0.05 m") as info:
            ref.update(2.0, bad_pose, bad_rate)
        assert info.value.reason == "workspace"
    with pytest.raises(ReferenceRejected, match="older") as info:
        ref.update(0.5, pose, rate)
    with pytest.raises(ReferenceRejected) as info:
        ref.update(2.0, np.full(6, np.nan), rate)
    assert info.value.reason == "non_finite"
    with pytest.raises(ConfigError):
        StreamedReference(hold, stale_after_s=0.0)
    with pytest.raises(ConfigError):
        StreamedReference(hold, max_offset_m=float("nan"))


def test_controller_service_params_of_the_reference():
    assert ControllerServiceParams().reference_stale_after_s == 0.2
    for bad in ({"reference_stale_after_s": 0.0}, {"reference_max_offset_m": -1.0},
                {"reference_stale_after_s": float("nan")}):
        with pytest.raises(ConfigError):
            ControllerServiceParams(**bad)


# ---------------------------------------------------------------------------------------------------
# the publisher's inputs


def test_parse_point_and_csv(tmp_path):
    np.testing.assert_array_equal(parse_point("0.1 -0.2, 0.3  # comment"), [0.1, -0.2, 0.3])
    assert parse_point("   ") is None and parse_point("# only a comment") is None
    for bad in ("1 2", "1 2 3 4", "a b c", "nan 0 0", "1e999 0 0"):
        with pytest.raises(InputError):
            parse_point(bad)
    path = tmp_path / "path.csv"
    path.write_text("x_m,y_m,z_m\n0.01,0.02,-0.38\n\n0.02,0.02,-0.38\n")
    assert [p.tolist() for p in read_points_csv(path)] == [[0.01, 0.02, -0.38], [0.02, 0.02, -0.38]]
    path.write_text("x_m,y_m,z_m\n0.01,0.02,-0.38\n0.02,zero,-0.38\n")
    with pytest.raises(ConfigError, match="line 3"):
        read_points_csv(path)
    with pytest.raises(ConfigError, match="unreadable"):
        read_points_csv(tmp_path / "none.csv")


def test_csv_rows_one_per_tick_then_the_publisher_ends(tmp_path):
    """A CSV of 20 rows: the references of ticks 1-20 are the rows, rates the backward differences; then the
    publisher is finished and the controller holds the last row."""
    config = circle_config(("protocol.duration_s=1",))
    rows = [np.array([0.001 * i, 0.0005 * i, -0.381]) for i in range(20)]
    path = tmp_path / "rows.csv"
    path.write_text("\n".join(" ".join(str(v) for v in r) for r in rows) + "\n")
    sent, services = run_lockstep(config, [
        lambda bus: ReferenceService(bus, config, topics=TOPICS, source=read_points_csv(path)),
        controller(config, external=True)], topics=TOPICS)
    refs = {m.tick: m for m in (msg.decode(p, msg.Reference) for k, p in sent if k == TOPICS.reference)}
    assert sorted(refs) == list(range(1, 21))
    for i, k in enumerate(range(1, 21)):
        np.testing.assert_array_equal(refs[k].pose[:3], rows[i])
        want_rate = np.zeros(3) if i == 0 else (rows[i] - rows[i - 1]) / DT
        np.testing.assert_allclose(refs[k].rate[:3], want_rate, rtol=1e-12, atol=1e-15)
    assert services[1].finished
    got = states(sent)
    np.testing.assert_allclose(got[45].reference[:3], rows[-1] + refs[20].rate[:3] * 0.2, atol=1e-12)  # held


def test_line_feed_takes_the_newest_and_counts_bad_lines(caplog):
    import io

    with caplog.at_level(logging.WARNING, logger="softsmith.reference"):
        feed = LineFeed(io.StringIO("0 0 -0.38\nbad line\nnan 1 2\n0.01 0 -0.38\n"))
        assert feed.ended.wait(5.0)
    np.testing.assert_array_equal(feed.take(), [0.01, 0.0, -0.38])
    assert feed.take() is None and feed.done
    assert feed.bad_lines == 2 and feed.skipped == 1
    assert len([r for r in caplog.records if "refused an input line" in r.getMessage()]) == 1


# ---------------------------------------------------------------------------------------------------
# the command over Zenoh, in a subprocess: lines on stdin -> controller/reference


def test_cli_publishes_stdin_lines_over_zenoh(router):
    env = dict(os.environ, SOFTSMITH_ZENOH_CONNECT=router, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen(softsmith_argv("reference", "--robot", "ref", "--stdin"), cwd=ROOT,
                            env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        with ZenohBus(BusConfig(connect=(router,))) as bus:
            refs = bus.queue(TOPICS.reference, 100)
            poses = bus.publisher(TOPICS.pose)
            deadline = time.monotonic() + 30.0
            wait_for(lambda: bus.alive(TOPICS.alive("reference")), 30.0, "the reference publisher to be alive",
                     poll_s=0.05, between=process_running(proc))
            assert proc.stdin is not None
            x = np.array([0.0, 0.0, -0.38, 0.0, 0.0, 0.0])
            got: list[msg.Reference] = []
            points = [(0.001 * i, -0.002 * i, -0.38) for i in range(5)]
            tick, pose_ticks = 10, []
            for i, p in enumerate(points):
                proc.stdin.write(f"{p[0]} {p[1]} {p[2]}\n" + ("not a point\n" if i == 2 else ""))
                proc.stdin.flush()
                while len(got) <= i:  # a pose whose pass finds no new line publishes nothing: the next one
                    assert time.monotonic() < deadline, f"no reference for line {i}"
                    poses.put(msg.encode(msg.Pose.from_vector(tick, 0, x)))
                    pose_ticks.append(tick)
                    tick += 1
                    got += [msg.decode(pl, msg.Reference) for _k, pl in refs.wait(0.05)]
            status = json.loads(bus.get(TOPICS.config("reference"), timeout_s=5.0))
        out, err = proc.communicate(timeout=20)  # closes stdin: the end of input ends the publisher
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    ticks = [m.tick for m in got]
    assert ticks == sorted(set(ticks)) and all(k - 1 in pose_ticks for k in ticks)  # the reference of the next tick
    for m, p in zip(got, points, strict=True):
        np.testing.assert_array_equal(m.pose[:3], p)
    gap_s = (ticks[1] - ticks[0]) * DT
    np.testing.assert_allclose(got[1].rate[:3], (np.array(points[1]) - points[0]) / gap_s, rtol=1e-9)
    assert status["bad_lines"] == 1 and status["source"] == "stdin"
    assert "refused an input line" in err
