"""load_recording: traces (.npz) and bus recordings (.mcap) give the same Recording; bad files give clear errors.

Oracles: the arrays the files were made from (exact for .npz; the pose through the quaternion of the Pose
message to 1e-12 for .mcap), and hand-built expectations for held commands and the row range.
"""

from __future__ import annotations

import numpy as np
import pytest

from common import messages as m
from common.errors import ConfigError, RecordingError
from common.topics import Topics
from core.run.config import RunConfig, load_run_config
from core.run.trace import Trace
from deploy.cli import main
from experiments.recordings import load_recording
from services.recorder.mcap_io import McapRecorder

CONFIG = RunConfig()
N = 300


def _signals(n: int = N, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    pose = np.cumsum(rng.normal(scale=1e-3, size=(n, 6)), axis=0) + np.array([0.0, 0.0, -0.3, 0.1, -0.2, 0.05])
    applied = 3.0 + np.cumsum(rng.normal(scale=1e-2, size=(n, 6)), axis=0)
    return pose, applied


def _save_trace(path, pose, applied, meta=None):
    tr = Trace.allocate(pose.shape[0], {"dt_s": 0.02, "horizon_ticks": 7} if meta is None else meta)
    tr.pose = pose
    tr.applied_rad = applied
    tr.command_rad[:] = applied
    return tr.save(path)


def _save_mcap(path, pose, applied, *, robot="sim0", first_tick=0, skip_pose=(), skip_applied=(),
               applied_key=None, chunk_size_bytes=256 * 1024):
    t = Topics(robot)
    with McapRecorder(path, chunk_size_bytes=chunk_size_bytes) as rec:
        for row in range(pose.shape[0]):
            k = first_tick + row
            stamp = 1_000_000 + 20_000_000 * k
            if row not in skip_pose:
                rec.write(t.pose, m.encode(m.Pose.from_vector(k, stamp, pose[row])), stamp)
            if row not in skip_applied:
                rec.write(applied_key or t.servo_applied, m.encode(m.ServoApplied(k, stamp, goal_rad=applied[row])),
                          stamp)
    return path


# ------------------------------------------------------------------------------------------- good files
def test_trace_loads_exactly_with_its_own_timing(tmp_path):
    pose, applied = _signals()
    path = _save_trace(tmp_path / "run.npz", pose, applied, {"dt_s": 0.01, "horizon_ticks": 5})
    rec = load_recording(path, config=CONFIG)
    np.testing.assert_array_equal(rec.pose, pose)
    np.testing.assert_array_equal(rec.applied_rad, applied)
    np.testing.assert_array_equal(rec.u_init_rad, applied[0])
    # the trace's tick, not the config's 0.02; the horizon is the config's (what the recording is used for)
    assert (rec.dt_s, rec.horizon_ticks) == (0.01, CONFIG.predictor.horizon_ticks)
    other = load_recording(path, config=load_run_config([], ["predictor.horizon_ticks=9"]))
    assert other.horizon_ticks == 9


def test_trace_without_timing_meta_takes_the_config(tmp_path):
    pose, applied = _signals()
    rec = load_recording(_save_trace(tmp_path / "run.npz", pose, applied, {}), config=CONFIG)
    assert (rec.dt_s, rec.horizon_ticks) == (CONFIG.arm.dt_s, CONFIG.predictor.horizon_ticks)


def test_mcap_equals_the_trace_of_the_same_signals(tmp_path):
    pose, applied = _signals()
    a = load_recording(_save_mcap(tmp_path / "run.mcap", pose, applied), config=CONFIG)
    b = load_recording(_save_trace(tmp_path / "run.npz", pose, applied), config=CONFIG)
    np.testing.assert_allclose(a.pose, pose, rtol=0, atol=1e-12)  # rotation vector -> quaternion -> back
    np.testing.assert_array_equal(a.applied_rad, applied)
    np.testing.assert_allclose(a.pose, b.pose, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(a.u_init_rad, b.u_init_rad)
    assert (a.dt_s, a.horizon_ticks) == (b.dt_s, b.horizon_ticks) == (0.02, 7)


def test_mcap_holds_a_missing_applied_command_and_starts_at_the_first_complete_tick(tmp_path):
    pose, applied = _signals()
    # ticks 40.. ; tick 40 has no pose, so rows start at tick 41 (source row 1); expected[i] = source row i + 1
    path = _save_mcap(tmp_path / "run.mcap", pose, applied, first_tick=40, skip_pose={0}, skip_applied={10, 11, 50})
    rec = load_recording(path, config=CONFIG)
    expected = applied[1:].copy()
    expected[9] = expected[10] = applied[9]  # source rows 10, 11 lack a command: row 9's goal is held
    expected[49] = applied[49]
    np.testing.assert_array_equal(rec.applied_rad, expected)
    np.testing.assert_allclose(rec.pose, pose[1:], rtol=0, atol=1e-12)


def test_mcap_picks_the_robot(tmp_path):
    pose, applied = _signals()
    path = _save_mcap(tmp_path / "run.mcap", pose, applied, robot="arm2")
    rec = load_recording(path, robot="arm2", config=CONFIG)
    assert rec.pose.shape == (N, 6)
    with pytest.raises(RecordingError, match=r"robot\(s\) arm2: pass --robot"):
        load_recording(path, config=CONFIG)


def test_truncated_mcap_reads_its_complete_chunks_when_allowed(tmp_path):
    pose, applied = _signals()
    path = _save_mcap(tmp_path / "run.mcap", pose, applied, chunk_size_bytes=4096)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(RecordingError, match="truncated"):
        load_recording(cut, config=CONFIG)
    rec = load_recording(cut, config=CONFIG, allow_truncated=True)
    n = rec.pose.shape[0]
    assert 4 * 7 < n < N
    np.testing.assert_array_equal(rec.applied_rad, applied[:n])


# ------------------------------------------------------------------------------------------- bad files
def test_missing_and_unknown_files(tmp_path):
    with pytest.raises(RecordingError, match="recording not found"):
        load_recording(tmp_path / "nope.npz", config=CONFIG)
    with pytest.raises(RecordingError, match="is a folder"):
        load_recording(tmp_path, config=CONFIG)
    (tmp_path / "run.csv").write_text("1,2,3\n")
    with pytest.raises(RecordingError, match=r"unknown recording type '\.csv'"):
        load_recording(tmp_path / "run.csv", config=CONFIG)


def test_truncated_and_garbage_traces(tmp_path):
    pose, applied = _signals()
    good = _save_trace(tmp_path / "run.npz", pose, applied)
    cut = tmp_path / "cut.npz"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(RecordingError, match=r"cut\.npz: unreadable trace"):
        load_recording(cut, config=CONFIG)
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip file at all")
    with pytest.raises(RecordingError, match="junk.npz"):
        load_recording(junk, config=CONFIG)


def test_trace_lacking_arrays_or_with_wrong_shapes(tmp_path):
    pose, applied = _signals()
    np.savez(tmp_path / "poses_only.npz", pose=pose)
    with pytest.raises(RecordingError, match="not a softsmith trace, missing .*applied_rad"):
        load_recording(tmp_path / "poses_only.npz", config=CONFIG)
    with pytest.raises(RecordingError, match=r"pose has shape \(300, 5\)"):
        load_recording(_save_trace(tmp_path / "five.npz", pose[:, :5], applied), config=CONFIG)


@pytest.mark.parametrize("name", ["pose", "applied_rad"])
def test_nan_in_a_trace_names_the_signal_and_the_row(tmp_path, name):
    pose, applied = _signals()
    (pose if name == "pose" else applied)[17, 2] = np.nan
    (pose if name == "pose" else applied)[40, 0] = np.inf
    path = _save_trace(tmp_path / "run.npz", pose, applied)
    with pytest.raises(RecordingError, match=rf"{name} is NaN or Inf at 2 ticks \(first: row 17\)"):
        load_recording(path, config=CONFIG)


def test_too_short_and_bad_timing(tmp_path):
    pose, applied = _signals(20)
    with pytest.raises(RecordingError, match=r"too short: 20 ticks \(0\.40 s\), need at least 29"):
        load_recording(_save_trace(tmp_path / "short.npz", pose, applied), config=CONFIG)
    pose, applied = _signals()
    with pytest.raises(RecordingError, match="need at least 500"):
        load_recording(_save_trace(tmp_path / "run.npz", pose, applied), config=CONFIG, min_ticks=500)
    with pytest.raises(RecordingError, match="dt_s must be a positive number"):
        load_recording(_save_trace(tmp_path / "d.npz", pose, applied, {"dt_s": 0.0}), config=CONFIG)
    # a long horizon needs a longer recording: 4 D + 1 ticks
    with pytest.raises(RecordingError, match="need at least 121"):
        load_recording(_save_trace(tmp_path / "run.npz", pose[:100], applied[:100]),
                       config=load_run_config([], ["predictor.horizon_ticks=30"]))


def test_mcap_missing_topics(tmp_path):
    pose, applied = _signals()
    no_pose = _save_mcap(tmp_path / "no_pose.mcap", pose, applied, skip_pose=set(range(N)))
    with pytest.raises(RecordingError, match=r"no poses on softsmith/sim0/tracker/pose \(the file has: "
                       r"softsmith/sim0/servos/applied \(300\)"):
        load_recording(no_pose, config=CONFIG)
    commands_only = _save_mcap(tmp_path / "cmd.mcap", pose, applied, applied_key=Topics().servo_command)
    with pytest.raises(RecordingError, match="no applied commands on softsmith/sim0/servos/applied.*300 "
                       "servos/command messages"):
        load_recording(commands_only, config=CONFIG)
    empty = tmp_path / "empty.mcap"
    McapRecorder(empty).close()
    with pytest.raises(RecordingError, match="holds no messages"):
        load_recording(empty, config=CONFIG)
    with pytest.raises(ConfigError, match="robot"):
        load_recording(no_pose, robot="bad/name", config=CONFIG)


def test_mcap_lost_poses_and_undecodable_payloads(tmp_path):
    pose, applied = _signals()
    gap = _save_mcap(tmp_path / "gap.mcap", pose, applied, skip_pose={100, 101, 150})
    with pytest.raises(RecordingError, match=r"lost 3 poses between ticks 0 and 299 \(first: \[100, 101, 150\]\)"):
        load_recording(gap, config=CONFIG)
    bad = tmp_path / "bad.mcap"
    with McapRecorder(bad) as rec:
        for k in range(50):
            rec.write(Topics().pose, b"\x93garbage", k)
            rec.write(Topics().servo_applied, m.encode(m.ServoApplied(k, k, goal_rad=applied[k])), k)
    with pytest.raises(RecordingError, match="50 messages, none decodes; last error"):
        load_recording(bad, config=CONFIG)


@pytest.mark.parametrize("command", [["tune"], ["identify", "--recording"]])
def test_cli_ends_with_one_line_not_a_traceback(tmp_path, capsys, command):
    pose, applied = _signals()
    good = _save_trace(tmp_path / "run.npz", pose, applied)
    cut = tmp_path / "cut.npz"
    cut.write_bytes(good.read_bytes()[:1000])
    assert main([*command, str(cut), "--out", str(tmp_path / "out.x")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith(f"softsmith {command[0]}: error: {cut}: unreadable trace")
    assert not any("Traceback" in line for line in err)
    assert not (tmp_path / "out.x").exists()


def test_a_trace_as_a_table_holds_every_signal_by_tick():
    from experiments.recordings import trace_frame

    pose, applied = _signals(20)
    tr = Trace.allocate(20, {"dt_s": 0.02, "horizon_ticks": 7})
    tr.t_s[:] = np.arange(20) * 0.02
    tr.pose, tr.applied_rad = pose, applied
    frame = trace_frame(tr)
    assert frame.shape == (20, 10 * 6) and frame.index.name == "t_s"
    assert np.array_equal(frame.index.to_numpy(), tr.t_s)
    assert np.array_equal(frame["pose.y_m"].to_numpy(), pose[:, 1])
    assert np.array_equal(frame["applied_rad.servo5"].to_numpy(), applied[:, 5])
