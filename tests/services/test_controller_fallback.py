"""Controller service fallbacks on an in-memory bus, with the clock driven by the test.

Oracle: a twin :class:`Controller` built like the service builds its own and fed what the service should
have used (the correction, or None for the baseline law); each command on the bus must equal the twin's
bit for bit, and the mode must say which case it was.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from common import messages as msg
from common.bus import MemoryBus, MemoryHub
from common.config import build_table, read_tables
from common.errors import ConfigError
from common.topics import Topics
from core.control.controller import GAIN_FACTORS, Controller
from core.control.sindy import SindyModel
from core.control.trajectories import make_trajectory
from core.plant.arm import Arm
from core.run.config import load_run_config, run_config, with_run
from services.controller.service import ControllerService, ControllerServiceParams

CONFIG = load_run_config([], [])
MODEL = SindyModel.load(CONFIG.model.resolved())
DT = CONFIG.arm.dt_s
X0 = Arm(CONFIG.arm, seed=0).reset()
U0 = np.full(6, CONFIG.arm.initial_command_rad)
RNG = np.random.default_rng(7)


def pose_at(k: int) -> msg.Pose:
    """A plausible measured pose near the rest pose (the service sees it through the codec)."""
    x = X0 + np.r_[0.002 * np.sin(0.3 * k), 0.002 * np.cos(0.2 * k), 0.0, 0.0, 0.0, 0.01 * np.sin(0.1 * k)]
    return msg.Pose.from_vector(k, 1000 + k, x)


class Harness:
    def __init__(self, params: ControllerServiceParams | None = None, *, predictor_alive: bool = True):
        self.topics = Topics("fb")
        self.hub = MemoryHub()
        spy = MemoryBus(self.hub)
        self.spy = spy
        self.commands = spy.queue(self.topics.servo_command, 10_000)
        self.states = spy.queue(self.topics.controller_state, 10_000)
        self.pose_pub = spy.publisher(self.topics.pose)
        self.correction_pub = spy.publisher(self.topics.correction)
        self.applied_pub = spy.publisher(self.topics.servo_applied)
        self.run_pub = spy.publisher(self.topics.run_control)
        self.token = spy.liveliness_token(self.topics.alive("predictor")) if predictor_alive else None
        self.ctl = ControllerService(MemoryBus(self.hub), with_run(CONFIG, method="ldn3", gain="high"),
                                     lockstep=False, topics=self.topics, model=MODEL, params=params)
        self.twin: Controller | None = None

    def make_twin(self, x0: np.ndarray) -> Controller:
        params = replace(CONFIG.controller, gain_factor_k1=GAIN_FACTORS["high"])
        twin = Controller(MODEL, params, make_trajectory(CONFIG.trajectory, x0), dt_s=DT,
                          lower_rad=np.full(6, CONFIG.arm.servo_lower_rad),
                          upper_rad=np.full(6, CONFIG.arm.servo_upper_rad))
        twin.reset(U0, x0)
        return twin

    def pose(self, k: int) -> msg.Pose:
        p = pose_at(k)
        self.pose_pub.put(msg.encode(p))
        if self.twin is None:
            self.twin = self.make_twin(p.to_vector())
        return p

    def correction(self, k: int, delta: np.ndarray, variance: np.ndarray, healthy: bool = True) -> None:
        self.correction_pub.put(msg.encode(msg.Correction(k, 0, delta_pose=delta, variance=variance, healthy=healthy)))

    def out(self) -> list[tuple[msg.ServoCommand, msg.ControllerState]]:
        cmds = [msg.decode(p, msg.ServoCommand) for _k, p in self.commands.drain()]
        states = [msg.decode(p, msg.ControllerState) for _k, p in self.states.drain()]
        assert [c.tick for c in cmds] == [s.tick for s in states if s.mode != "tracker_stale"]
        return list(zip(cmds, [s for s in states if s.mode != "tracker_stale"], strict=True))

    def expect(self, k: int, pose: msg.Pose, correction: np.ndarray | None, mode: str) -> None:
        (cmd, state), = self.out()
        ref = self.twin.step(k, pose.to_vector(), correction)
        assert (cmd.tick, state.mode) == (k, mode)
        assert np.array_equal(cmd.goal_rad, ref.command_rad)
        assert np.array_equal(state.predicted_pose, ref.predicted_pose)


SMALL_VAR = np.full(6, 1e-6)


def delta() -> np.ndarray:
    return RNG.normal(size=6) * np.r_[1e-3, 1e-3, 1e-3, 1e-2, 1e-2, 1e-2]


def test_fresh_correction_is_used_and_a_late_one_falls_back_after_the_wait():
    h = Harness()
    wait = h.ctl.service_params.correction_wait_s
    p = h.pose(0)
    d = delta()
    h.correction(0, d, SMALL_VAR)
    h.ctl.poll(10.0)
    h.expect(0, p, d, "fresh")
    p = h.pose(1)  # no correction for tick 1: wait, then the stale one of tick 0 stands in
    h.ctl.poll(10.02)
    assert h.out() == []
    h.ctl.poll(10.02 + 0.5 * wait)
    assert h.out() == []
    h.ctl.poll(10.02 + 1.01 * wait)
    h.expect(1, p, d, "stale")
    # beyond stale_ticks nothing is usable: the baseline law ('none')
    for k in range(2, 2 + h.ctl.service_params.stale_ticks + 1):
        p = h.pose(k)
        h.ctl.poll(10.0 + k * DT)
        h.ctl.poll(10.0 + k * DT + 1.01 * wait)
        (cmd, state), = h.out()
        want = d if k - 0 <= h.ctl.service_params.stale_ticks else None
        ref = h.twin.step(k, p.to_vector(), want)
        assert state.mode == ("stale" if want is not None else "none")
        assert np.array_equal(cmd.goal_rad, ref.command_rad)
    assert wait < DT  # the fallback happens within the tick


def test_absent_predictor_falls_back_at_once_without_waiting():
    h = Harness(predictor_alive=False)
    for k in range(5):
        p = h.pose(k)
        h.ctl.poll(20.0 + k * DT)  # one poll, no time passes: no wait for a predictor that is not there
        h.expect(k, p, None, "none")
    assert h.ctl.fallback_absent == 5
    # the predictor comes (back): its corrections are taken again
    h.token = h.spy.liveliness_token(h.topics.alive("predictor"))
    p = h.pose(5)
    d = delta()
    h.correction(5, d, SMALL_VAR)
    h.ctl.poll(20.0 + 5 * DT)
    h.expect(5, p, d, "fresh")
    h.token.close()  # and dies again: no wait
    p = h.pose(6)
    h.ctl.poll(20.0 + 6 * DT)
    (cmd, state), = h.out()
    assert state.mode in ("stale", "none")  # tick 5's correction may stand in for tick 6


def test_unhealthy_correction_gives_the_baseline_law_for_that_tick():
    h = Harness()
    p = h.pose(0)
    h.correction(0, delta(), SMALL_VAR, healthy=False)
    h.ctl.poll(1.0)
    h.expect(0, p, None, "unhealthy")
    p = h.pose(1)
    d = delta()
    h.correction(1, d, SMALL_VAR)
    h.ctl.poll(1.02)
    h.expect(1, p, d, "fresh")
    # an unhealthy correction never stands in as a stale one either
    p = h.pose(2)
    h.correction(2, delta(), SMALL_VAR, healthy=False)
    h.ctl.poll(1.04)
    h.expect(2, p, None, "unhealthy")
    assert h.ctl.status()["modes"]["unhealthy"] == 2


@pytest.mark.parametrize("gate", [True, False])
def test_variance_gate(gate):
    params = ControllerServiceParams(variance_gate=gate, max_position_std_m=0.01, max_rotation_std_rad=0.1)
    h = Harness(params)
    big_pos = np.r_[0.011**2, 1e-6, 1e-6, 1e-6, 1e-6, 1e-6]  # one position std just above 1 cm
    big_rot = np.r_[1e-6, 1e-6, 1e-6, 1e-6, 0.101**2, 1e-6]
    ok = np.r_[np.full(3, 0.0099**2), np.full(3, 0.099**2)]
    for k, var in enumerate((big_pos, big_rot, ok)):
        p = h.pose(k)
        d = delta()
        h.correction(k, d, var)
        h.ctl.poll(5.0 + k * DT)
        refused = gate and var is not ok
        h.expect(k, p, None if refused else d, "uncertain" if refused else "fresh")


def test_tracker_stale_stops_commanding_reports_and_resumes_from_the_held_goal():
    params = ControllerServiceParams(tracker_timeout_s=0.1)
    h = Harness(params, predictor_alive=False)
    t = 100.0
    for k in range(10):
        p = h.pose(k)
        h.ctl.poll(t + k * DT)
        h.expect(k, p, None, "none")
    last = t + 9 * DT
    h.ctl.poll(last + 0.099)
    assert h.ctl.status()["tracker"] == "ok"
    h.ctl.poll(last + 0.101)
    st = h.ctl.status()
    assert st["tracker"] == "stale" and st["tracker_stale_events"] == 1
    states = [msg.decode(p, msg.ControllerState) for _k, p in h.states.drain()]
    assert [(s.tick, s.mode) for s in states] == [(9, "tracker_stale")]  # reported once, on the bus too
    for i in range(50):
        h.ctl.poll(last + 0.2 + i * 0.05)
    assert h.commands.drain() == [] and h.states.drain() == []  # nothing commanded while blind
    # the servos' watchdog meanwhile moved them; the applied goal says where they are
    held = U0 - 0.3
    h.applied_pub.put(msg.encode(msg.ServoApplied(60, 0, goal_rad=held)))
    k = 80
    p = h.pose(k)
    h.ctl.poll(last + 3.0)
    assert h.ctl.status()["tracker"] == "ok"
    # oracle: the twin restarts from the held goal with the integral cleared, the start bias and the
    # estimator's centre kept (tests/deploy/test_up_supervision.py: moving the centre wrecked the tracking)
    bias, centre = h.twin.rate_bias, h.twin.estimator.centre_rad.copy()
    h.twin.reset(held)
    h.twin.set_estimator_centre(centre)
    h.twin.rate_bias = bias
    h.expect(k, p, None, "none")
    p = h.pose(k + 1)
    h.ctl.poll(last + 3.02)
    h.expect(k + 1, p, None, "none")


def test_invalid_poses_are_not_acted_on_and_count_as_silence():
    h = Harness(ControllerServiceParams(tracker_timeout_s=0.1), predictor_alive=False)
    p = h.pose(0)
    h.ctl.poll(0.0)
    h.expect(0, p, None, "none")
    for k in range(1, 10):
        bad = msg.Pose(k, 0, position_m=p.position_m, orientation_xyzw=p.orientation_xyzw, valid=False)
        h.pose_pub.put(msg.encode(bad))
        h.ctl.poll(k * DT)
    assert h.out() == [] and h.ctl.invalid_poses == 9
    assert h.ctl.status()["tracker"] == "stale"


def test_no_tracker_watch_after_the_run_stopped():
    h = Harness(ControllerServiceParams(tracker_timeout_s=0.1), predictor_alive=False)
    p = h.pose(0)
    h.ctl.poll(0.0)
    h.expect(0, p, None, "none")
    h.run_pub.put(msg.encode(msg.RunControl(0, 0, command="stop", run_id="r")))
    h.ctl.poll(5.0)
    assert h.ctl.status()["tracker"] == "ok" and h.states.drain() == []


def test_params_are_validated_and_load_from_their_own_table(tmp_path):
    for bad in ({"correction_wait_s": 0.0}, {"correction_wait_s": float("nan")}, {"tracker_timeout_s": -1.0},
                {"max_position_std_m": float("inf")}, {"stale_ticks": -1}, {"stale_ticks": 40}):
        with pytest.raises(ConfigError):
            ControllerServiceParams(**bad)
    toml = tmp_path / "run.toml"
    toml.write_text("[controller_service]\nvariance_gate = true\n[sim_service]\nwatchdog_s = 0.2\n"
                    "[arm]\ntransport_delay_ticks = 7\n")
    tables = read_tables([toml], ["controller_service.max_position_std_m=0.02"])
    own = build_table(tables, "controller_service", ControllerServiceParams)
    assert own == ControllerServiceParams(variance_gate=True, max_position_std_m=0.02)
    assert run_config(tables) == CONFIG  # the other service's table is set aside, the rest is the run's config
    with pytest.raises(ConfigError, match="controller_service.max_std"):
        build_table(read_tables([], ["controller_service.max_std=1"]), "controller_service", ControllerServiceParams)
