"""The sim, predictor and controller services in lockstep on an in-memory bus equal the in-process loop, to the
bit (the same objects, built by the same functions, fed the same floats)."""

from __future__ import annotations

import numpy as np
import pytest
from memory_stack import run_lockstep

from common import messages as msg
from common.topics import Topics
from core.run.bus_trace import trace_from_messages
from core.run.closed_loop import run_experiment
from core.run.config import load_run_config, with_run
from services.controller.service import ControllerService
from services.predictor.service import PredictorService

DURATION_S = 4.0


def run_on_memory_bus(config, method: str, gain: str, seed: int):
    """The run of ``method`` at ``gain`` on the memory bus: (its trace rebuilt from the messages, the services)."""
    topics = Topics("t0")
    config = with_run(config, method=method, gain=gain)
    makers = [lambda bus: ControllerService(bus, config, lockstep=True, topics=topics)]
    if method != "baseline":
        makers.append(lambda bus: PredictorService(bus, config, lockstep=True, topics=topics))
    messages, services = run_lockstep(config, makers, topics=topics, seed=seed)
    meta = {"method": method, "gain": gain, "seed": seed, "transient_end_s": 22.3}
    return trace_from_messages(messages, topics=topics, meta=meta,
                               horizon_ticks=config.predictor.horizon_ticks, dt_s=config.arm.dt_s), services


@pytest.mark.parametrize("method", ["baseline", "ldn3"])
def test_lockstep_services_equal_the_in_process_loop(method):
    config = load_run_config([], [f"protocol.duration_s={DURATION_S}"])
    ref = run_experiment(config, method=method, gain="high", seed=3).trace
    got, services = run_on_memory_bus(config, method, "high", 3)
    assert len(got) == len(ref)
    for name in ("pose", "command_rad", "applied_rad", "reference", "predicted_pose", "correction"):
        np.testing.assert_array_equal(getattr(got, name), getattr(ref, name), err_msg=name)
    modes = got.meta["modes"]
    assert modes == ({"fresh": 0, "stale": 0, "none": 0, "baseline": len(got)} if method == "baseline"
                     else {"fresh": len(got), "stale": 0, "none": 0, "baseline": 0})


def test_controller_falls_back_when_the_predictor_is_silent():
    """No predictor answers: after the wait each tick is commanded with mode 'none' (the baseline law)."""
    import services.controller.service as cs

    config = with_run(load_run_config([], ["protocol.duration_s=0.2"]), method="ldn3", gain="low")
    topics = Topics("t1")
    n_ticks = config.n_ticks
    messages, _ = run_lockstep(config, [lambda bus: ControllerService(bus, config, lockstep=False, topics=topics)],
                               topics=topics)
    modes = [msg.decode(p, msg.ControllerState).mode for k, p in messages if k == topics.controller_state]
    assert modes == ["none"] * n_ticks
    assert cs.CORRECTION_WAIT_S < 0.02  # the fallback happens within one tick


def test_trace_leaves_out_the_ticks_after_the_run():
    """A tracker may report x_n after the run's last tick n - 1 (before it hears the stop) and the
    controller answers it: with max_ticks = n that tick is not in the trace; without, it would be."""
    topics = Topics("t0")
    x = np.array([0.01, 0.02, -0.3, 0.0, 0.0, 0.0])
    items = []
    for k in range(6):
        items.append((topics.pose, msg.encode(msg.Pose.from_vector(k, 0, x + k * 1e-3))))
        items.append((topics.servo_command, msg.encode(msg.ServoCommand(k, 0, goal_rad=np.full(6, 3.0)))))
        items.append((topics.controller_state, msg.encode(
            msg.ControllerState(k, 0, reference=x, error=np.zeros(6), predicted_pose=x, mode="baseline"))))
    meta = {"method": "baseline", "gain": "low", "seed": 0, "transient_end_s": 22.3}
    kwargs = dict(topics=topics, meta=meta, horizon_ticks=2, dt_s=0.02, allow_gaps=True)
    assert len(trace_from_messages(items, **kwargs)) == 6
    cut = trace_from_messages(items, **kwargs, max_ticks=5)
    assert len(cut) == 5
    np.testing.assert_allclose(cut.pose[4], x + 4e-3, atol=1e-12)
