"""Predictor health: divergence detection and relearning, snapshots (exact round trip, atomic writes,
version and config checks) and the predictor service's recovery, resume and bounded queue.

Oracles: a predictor restored from a snapshot must continue *bit for bit* like the original (same
predictions, same model after further training); a relearned model must equal a fresh model trained on
the same pairs; the service's answers must equal a twin LearnedSmithPredictor fed the same inputs.
"""

from __future__ import annotations

import os
import threading
from dataclasses import replace

import numpy as np
import pytest

from common import messages as msg
from common.bus import MemoryBus, MemoryHub
from common.errors import ConfigError, InputError, RecordingError
from common.topics import Topics
from core.predict.features import FeatureParams
from core.predict.smith import LearnedSmithPredictor, NormalisationParams, PredictorParams
from core.run.config import load_run_config, with_run
from services.predictor import snapshot as snap
from services.predictor.service import PredictorService, PredictorServiceParams
from services.predictor.snapshot import load_snapshot, resume_from, save_snapshot

D = 7
DT = 0.02
CONFIG = load_run_config([], [])


def make(method: str = "ldn3", **norm) -> LearnedSmithPredictor:
    params = replace(PredictorParams(), horizon_ticks=D, features=FeatureParams(method=method))
    if norm:
        params = replace(params, normalisation=replace(NormalisationParams(), **norm))
    return LearnedSmithPredictor(params, n_servos=6, dt_s=DT)


def inputs(k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A delayed, smooth plant: x follows u from D ticks ago (what the predictor must learn)."""
    u = np.pi + 0.4 * np.sin(0.07 * k + np.arange(6))
    u_late = np.pi + 0.4 * np.sin(0.07 * (k - D) + np.arange(6))
    x = 0.01 * np.r_[u_late[:3] - np.pi, 0.1 * (u_late[3:] - np.pi)]
    phase = 0.07 * (k - D) + np.arange(6)
    v = 0.01 * 0.07 * np.r_[np.cos(phase[:3]), 0.1 * np.cos(phase[3:])]
    return x, v, u


def run(pred: LearnedSmithPredictor, ticks: range) -> list:
    return [pred.step(k, *inputs(k)) for k in ticks]


def states_equal(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        if isinstance(a[key], dict):
            states_equal(a[key], b[key])
        elif isinstance(a[key], np.ndarray) or isinstance(b[key], np.ndarray):
            np.testing.assert_array_equal(np.asarray(a[key]), np.asarray(b[key]), err_msg=key)
        else:
            assert a[key] == b[key], key


# ---------------------------------------------------------------------------------------------------
# snapshots


@pytest.mark.parametrize("method", ["ldn3", "hist7"])
def test_snapshot_round_trip_continues_bit_for_bit(tmp_path, method):
    original = make(method)
    original.reset(np.full(6, np.pi))
    run(original, range(0, 150))
    assert original.model.dictionary_size > 10
    path = save_snapshot(tmp_path / "p.snap", snap.capture(original))
    restored = make(method)
    snap.restore(restored, load_snapshot(path))
    states_equal(original.state_dict(), restored.state_dict())
    # the same future: identical predictions and identical models after more training
    for a, b in zip(run(original, range(150, 230)), run(restored, range(150, 230)), strict=True):
        assert np.array_equal(a.correction, b.correction) and np.array_equal(a.variance, b.variance)
    states_equal(original.state_dict(), restored.state_dict())
    assert [p.name for p in tmp_path.iterdir()] == ["p.snap"]  # no temporary file left behind


def test_resume_from_snapshot_joins_a_new_timeline(tmp_path):
    original = make()
    original.reset(np.full(6, np.pi))
    run(original, range(0, 120))
    save_snapshot(tmp_path / "p.snap", snap.capture(original))
    restarted = make()
    info = resume_from(tmp_path / "p.snap", restarted)
    assert info["dictionary_size"] == original.model.dictionary_size > 0
    # ticks it never saw, even earlier ones (a new run): accepted, and the learned model predicts at once
    x, v, u = inputs(500)
    z, pair = restarted.prepare(3, x, v, u)
    assert pair is None
    p = restarted.infer(3, z)
    assert p.trained and np.any(p.correction != 0.0)
    z_ref, _ = original.prepare(500, x, v, u)
    np.testing.assert_array_equal(z, z_ref)  # same features, same pose reference: the same model input


def test_atomic_write_keeps_the_previous_snapshot_when_a_write_fails(tmp_path, monkeypatch):
    pred = make()
    pred.reset(np.full(6, np.pi))
    run(pred, range(60))
    path = tmp_path / "p.snap"
    save_snapshot(path, snap.capture(pred))
    before = path.read_bytes()
    run(pred, range(60, 90))

    def broken_savez(fh, **arrays):
        fh.write(b"PK\x03\x04 half a zip file")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(snap.np, "savez", broken_savez)
    with pytest.raises(OSError, match="No space"):
        save_snapshot(path, snap.capture(pred))
    assert path.read_bytes() == before and [p.name for p in tmp_path.iterdir()] == ["p.snap"]
    load_snapshot(path)  # still a complete, readable snapshot


def test_bad_snapshots_are_rejected_and_leave_the_predictor_unchanged(tmp_path):
    pred = make()
    pred.reset(np.full(6, np.pi))
    run(pred, range(80))
    good = save_snapshot(tmp_path / "good.snap", snap.capture(pred))
    with pytest.raises(RecordingError, match="not found"):
        load_snapshot(tmp_path / "missing.snap")
    truncated = tmp_path / "truncated.snap"
    truncated.write_bytes(good.read_bytes()[:500])
    with pytest.raises(RecordingError, match="unreadable"):
        load_snapshot(truncated)
    other = tmp_path / "other.npz"
    np.savez(other, a=np.zeros(3))
    with pytest.raises(RecordingError, match="meta"):
        load_snapshot(other)
    state = load_snapshot(good)
    future = save_snapshot(tmp_path / "v2.snap", state)
    monkeypatched = dict(np.load(future))
    monkeypatched["meta"] = np.array(str(monkeypatched["meta"]).replace('"version": 1', '"version": 2'))
    with open(tmp_path / "v2.snap", "wb") as fh:  # a file object: np.savez would add .npz to a name
        np.savez(fh, **monkeypatched)
    with pytest.raises(RecordingError, match="version 2"):
        load_snapshot(tmp_path / "v2.snap")

    fresh = make("hist7")
    before = fresh.state_dict()
    with pytest.raises(ConfigError, match="features"):
        resume_from(good, fresh)  # learned on other features: it means something else
    scaled = make(target_scale=(0.01,) * 6)
    with pytest.raises(ConfigError, match="normalisation"):
        snap.restore(scaled, state)
    inconsistent = dict(state, buffer_z=np.zeros((3, 5)))
    with pytest.raises(InputError, match="buffer_z"):
        snap.restore(fresh := make(), inconsistent)
    nan_model = dict(state, krlst=dict(state["krlst"], Q=np.full_like(state["krlst"]["Q"], np.nan)))
    with pytest.raises(InputError, match="NaN"):
        snap.restore(fresh, nan_model)
    states_equal(make().state_dict(), fresh.state_dict())
    states_equal(before, make("hist7").state_dict())


# ---------------------------------------------------------------------------------------------------
# divergence and relearning


def test_a_non_finite_model_is_detected_and_relearned_like_a_fresh_one():
    pred = make()
    pred.reset(np.full(6, np.pi))
    run(pred, range(100))
    assert not pred.diverged()
    pred.model._mu_t[2, 0] = np.nan  # the state went bad (what a numerical blow-up leaves)
    assert not pred.model.healthy() and pred.diverged()
    pred.relearn()
    assert not pred.diverged() and pred.model.dictionary_size == 0 and pred.relearns == 1
    # relearning: the next pairs train an empty model - exactly as a fresh model trained on them
    fresh = make().model
    pairs = []
    for k in range(100, 140):
        z, pair = pred.prepare(k, *inputs(k))
        if pair is not None:
            pred.learn(pair)
            pairs.append(pair)
    for pair in pairs:
        fresh.update(pair.z, pair.y)
    assert len(pairs) == 40  # the buffers survived the relearn: pairs keep coming at once
    states_equal(pred.model.state_dict(), fresh.state_dict())


def test_an_exploding_prediction_is_detected():
    pred = make()
    pred.reset(np.full(6, np.pi))
    run(pred, range(60))
    z, _ = pred.prepare(60, *inputs(60))
    p = pred.infer(60, z)
    scale = np.asarray(pred.params.normalisation.target_scale)
    bound = float(np.max(np.abs(p.correction) / scale))
    assert not pred.diverged(p, max_abs_normalised=1.01 * bound)
    assert pred.diverged(p, max_abs_normalised=0.99 * bound)
    inf = replace(p, variance=np.full(6, np.inf))
    assert pred.diverged(inf)


# ---------------------------------------------------------------------------------------------------
# the service


class Bench:
    """A PredictorService on a memory bus, fed poses and applied commands like the sim does."""

    def __init__(self, *, lockstep: bool = True, snapshot_path=None, params=None):
        self.topics = Topics("ph")
        hub = MemoryHub()
        spy = MemoryBus(hub)
        self.corrections = spy.queue(self.topics.correction, 10_000)
        self.stats = spy.queue(self.topics.predictor_stats, 10_000)
        self.pose_pub = spy.publisher(self.topics.pose)
        self.applied_pub = spy.publisher(self.topics.servo_applied)
        self.svc = PredictorService(MemoryBus(hub), with_run(CONFIG, method="ldn3"), lockstep=lockstep,
                                    topics=self.topics, params=params, snapshot_path=snapshot_path)

    def tick(self, k: int, now_s: float = 0.0) -> list[msg.Correction]:
        x, _v, u = inputs(k)
        if k > 0:
            self.applied_pub.put(msg.encode(msg.ServoApplied(k - 1, 0, goal_rad=inputs(k - 1)[2])))
        self.pose_pub.put(msg.encode(msg.Pose.from_vector(k, 0, x)))
        self.svc.poll(now_s)
        return [msg.decode(p, msg.Correction) for _k, p in self.corrections.drain()]


def test_service_answers_unhealthy_and_relearns_after_divergence():
    b = Bench()
    for k in range(80):
        (c,) = b.tick(k)
        assert c.healthy
    b.svc.predictor.model._q[0, 0] = np.inf
    (c,) = b.tick(80)  # the update after tick 79 is where it would have been found; here inference finds it
    assert not c.healthy and np.array_equal(c.delta_pose, np.zeros(6))
    st = b.svc.status()
    assert st["relearns"] == 1 and st["unhealthy"] == 1
    answers = [b.tick(k)[0] for k in range(81, 101)]
    assert all(c.healthy for c in answers) and b.svc.predictor.model.dictionary_size > 0
    stats = [msg.decode(p, msg.PredictorStats) for _k, p in b.stats.drain()]
    assert [s.relearns for s in stats if s.tick < 80] == [0] * len([s for s in stats if s.tick < 80])
    assert stats[-1].tick > 80 and stats[-1].relearns == 1  # the stats stream reports it too
    b.svc.close()


def test_service_catches_an_exploding_prediction_of_a_finite_model():
    b = Bench()
    for k in range(80):
        b.tick(k)
    b.svc.predictor.model._mu_t *= 1e6  # finite, but it predicts kilometres
    assert b.svc.predictor.model.healthy()
    (c,) = b.tick(80)
    assert not c.healthy and b.svc.status()["relearns"] >= 1
    b.svc.close()


def test_service_relearns_when_an_update_leaves_the_model_unhealthy(monkeypatch):
    b = Bench()
    for k in range(40):
        b.tick(k)
    real_learn = b.svc.predictor.learn

    def poisoned(pair):
        real_learn(pair)
        b.svc.predictor.model._sigma[0, 0] = np.nan

    monkeypatch.setattr(b.svc.predictor, "learn", poisoned)
    b.tick(40)
    assert b.svc.status()["relearns"] == 1 and b.svc.predictor.model.dictionary_size == 0
    b.svc.close()


def test_service_writes_snapshots_and_a_restarted_one_resumes(tmp_path):
    path = tmp_path / "predictor.snap"
    params = PredictorServiceParams(snapshot_every_s=0.5)
    b = Bench(snapshot_path=path, params=params)
    for k in range(60):
        b.tick(k)
    b.svc.close()  # the final snapshot
    assert path.exists() and b.svc.status()["snapshot"]["written"] >= 1
    learned = b.svc.predictor.model.state_dict()
    again = Bench(snapshot_path=path, params=params)
    st = again.svc.status()["snapshot"]
    assert st["loaded"]["dictionary_size"] == learned["mu"].shape[0] > 0 and st["load_error"] == ""
    states_equal(learned, again.svc.predictor.model.state_dict())
    (c,) = again.tick(0)  # a new run, ticks from 0: answered with the learned model at once
    assert c.healthy and np.any(c.delta_pose != 0.0)
    again.svc.close()
    # a foreign or broken snapshot: logged, ignored, learning from zero
    path.write_bytes(b"garbage")
    broken = Bench(snapshot_path=path, params=params)
    assert "unreadable" in broken.svc.status()["snapshot"]["load_error"]
    assert broken.svc.predictor.model.dictionary_size == 0
    broken.svc.close()


def test_snapshot_every_s_is_honoured_on_the_clock(tmp_path, monkeypatch):
    path = tmp_path / "p.snap"
    b = Bench(snapshot_path=path, params=PredictorServiceParams(snapshot_every_s=2.0))
    clock = [1000.0]
    monkeypatch.setattr("services.predictor.service.time.monotonic", lambda: clock[0])
    b.svc._last_snapshot_s = clock[0]
    for k in range(30):
        b.tick(k)
        clock[0] += 0.02  # 0.6 s: none due
    assert not path.exists()
    clock[0] += 1.5
    b.tick(30)
    assert path.exists() and b.svc.snapshots_written == 1
    mtime = os.stat(path).st_mtime_ns
    b.tick(31)  # just written: not again
    assert b.svc.snapshots_written == 1 and os.stat(path).st_mtime_ns == mtime
    b.svc.close()


def test_training_queue_is_bounded_when_the_worker_falls_behind():
    b = Bench(lockstep=False, params=PredictorServiceParams(max_queued_pairs=4))
    stalled = threading.Event()
    real_learn = b.svc._learn

    def slow_learn(pair):
        stalled.wait(5.0)
        real_learn(pair)

    b.svc._learn = slow_learn
    for k in range(40):
        b.tick(k, now_s=100.0 + k * DT)
    assert b.svc._pairs.qsize() <= 4
    assert b.svc.pairs_dropped >= 40 - D - 4 - 1  # the oldest went; the worker holds at most one
    stalled.set()
    b.svc.close()
    assert b.svc.status()["pairs_dropped"] == b.svc.pairs_dropped


# --- the horizon: the predictor's own key ------------------------------------------------------------------------


def test_the_horizon_reaches_the_predictor_service_without_an_arm_table(tmp_path):
    """predictor.horizon_ticks is read by the predictor service from a config that has no [arm] table at all (a
    robot's), and the simulated arm's lag chain does not move it: its training pairs are (z_{k-H}, x_k - x_{k-H})
    and its LDN window H dt, checked against a twin predictor built with that horizon."""
    from deploy.cli import build_parser
    from services.predictor.service import PredictorServiceParams as ServiceParams

    robot = tmp_path / "robot.toml"
    robot.write_text("[predictor]\nhorizon_ticks = 9\n")
    args = build_parser("predictor").parse_args(["predictor", "--config", str(robot), "--method", "ldn3"])
    from core.run.flags import load_run_and_table

    config, params = load_run_and_table(args, "predictor_service", ServiceParams)
    assert config.predictor.horizon_ticks == 9
    hub = MemoryHub()
    svc = PredictorService(MemoryBus(hub), config, lockstep=True, topics=Topics("hz"), params=params)
    assert svc.status()["horizon_ticks"] == 9
    assert svc.predictor.features._bank.params.theta_s == pytest.approx(9 * config.arm.dt_s)
    twin = LearnedSmithPredictor(config.predictor, n_servos=6, dt_s=config.arm.dt_s)
    twin.reset(np.full(6, config.arm.initial_command_rad))
    pairs = []
    for k in range(12):
        x, v, u = inputs(k)
        _z, pair = twin.prepare(k, x, v, u)
        pairs.append(pair)
    assert [p is None for p in pairs] == [k < 9 for k in range(12)]  # the first pair at tick 9 = H
    # the arm's lag chain is the arm's: a longer transport leaves the predictor's horizon alone
    args = build_parser("predictor").parse_args(["predictor", "--config", str(robot), "--method", "ldn3",
                                                  "--set", "arm.transport_delay_ticks=20"])
    assert load_run_and_table(args, "predictor_service", ServiceParams)[0].predictor.horizon_ticks == 9


@pytest.mark.parametrize("overrides, key", [
    (["predictor.horizon_ticks=0"], "predictor.horizon_ticks"),
    (["predictor.horizon_ticks=64"], "predictor.horizon_ticks"),  # the buffer keeps 64 ticks: H must be shorter
    (["predictor.horizon_ticks=20", "predictor.buffer_ticks=16"], "predictor.buffer_ticks"),
    (["predictor.horizon_ticks=2.5"], "predictor.horizon_ticks"),
    (["arm.transport_delay_ticks=0"], "transport_delay_ticks"),
    (["arm.tracker_latency_ticks=-1"], "tracker_latency_ticks"),
    (["arm.servo_tau_s=-0.1"], "servo_tau_s"),
])
def test_an_ill_posed_lag_or_horizon_is_a_config_error_naming_the_key(overrides, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        load_run_config([], overrides)


def test_a_snapshot_of_the_horizon_under_its_earlier_name_still_loads():
    pred = make()
    run(pred, range(30))
    state = pred.state_dict()
    state["delay_ticks"] = state.pop("horizon_ticks")
    fresh = make()
    fresh.load_state_dict(state)
    states_equal(fresh.state_dict(), pred.state_dict())
