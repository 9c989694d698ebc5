"""The in-process closed loop: the same pure objects the services use, composed in one process.

One tick k (t_k = k dt), exactly the order the distributed system runs in:

1. x_k = the measured pose (from ``Arm.step`` of the previous tick, or ``Arm.reset`` at k = 0);
2. xdot_hat_k = observer.step(x_k);
3. learned methods: y_hat_k = predictor.step(k, x_k, xdot_hat_k, u_{k-1})  (infer, then learn the pair
   (z_{k-D}, x_k - x_{k-D})); the baseline uses no correction;
4. u_k = controller.step(k, x_k, y_hat_k)   (error on x_p,k = x_k + y_hat_k);
5. the arm applies u_k (clipped to the servo limits) and returns x_{k+1}; u_k enters its delay FIFO and
   first shows in x_{k+D}.

The pose is taken as the tracker message carries it (see :func:`as_transmitted`). The trace records row
k after step 4; targets x_{k+D} - x_k are filled at the end from the measured poses.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from common.messages import _QUAT_RENORMALISE_ABOVE as QUAT_RENORMALISE_ABOVE
from common.rotations import quat_to_rotvec, rotvec_to_quat
from experiments.config import GAIN_CHOICES, METHOD_CHOICES, ExperimentConfig, check_choice
from experiments.metrics import RunMetrics, run_metrics
from experiments.trace import Trace
from services.controller.controller import GAIN_FACTORS, Controller
from services.controller.observer import VelocityObserver
from services.controller.sindy import SindyModel
from services.controller.trajectories import make_trajectory
from services.predictor.smith import LearnedSmithPredictor
from services.sim.arm import Arm


def as_transmitted(x: np.ndarray) -> np.ndarray:
    """x after a round trip through the Pose message (its orientation travels as a quaternion).

    The same arithmetic as ``Pose.from_vector(k, t, x).to_vector()`` after encode/decode - rotation vector
    to quaternion, renormalised only when its norm is off by more than the message's threshold (msgpack
    carries float64 exactly) - without building the message (this runs every tick of every study run).
    ``tests/test_up_integration.py`` holds it to the bus bit for bit.
    """
    q = rotvec_to_quat(x[3:])
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > QUAT_RENORMALISE_ABOVE:
        q = q / norm
    return np.concatenate([x[:3], quat_to_rotvec(q)])


@dataclass(frozen=True)
class RunResult:
    trace: Trace
    metrics: RunMetrics
    wall_s: float

    def summary(self) -> dict:
        """The ``softsmith experiment --json`` object."""
        meta = self.trace.meta
        return {
            "method": meta["method"],
            "gain": meta["gain"],
            "seed": meta["seed"],
            "trajectory": meta["trajectory"],
            "duration_s": meta["duration_s"],
            **self.metrics.as_dict(),
            "wall_s": round(self.wall_s, 4),
        }


@dataclass
class LoopParts:
    """The pure objects of one run, built from one config and one seed."""

    arm: Arm
    observer: VelocityObserver
    controller: Controller
    predictor: LearnedSmithPredictor | None
    n_ticks: int


def build_parts(config: ExperimentConfig, *, method: str, gain: str, seed: int, model: SindyModel | None = None):
    check_choice("method", method, METHOD_CHOICES)
    check_choice("gain", gain, GAIN_CHOICES)
    dt_s = config.arm.dt_s
    arm = Arm(config.arm, seed=seed)
    model = model or SindyModel.load(config.model.resolved())
    x0 = arm.reset()
    trajectory = make_trajectory(config.trajectory, as_transmitted(x0))
    params = replace(config.controller, gain_factor_k1=GAIN_FACTORS[gain])
    controller = Controller(
        model, params, trajectory, dt_s=dt_s, lower_rad=arm.servo_lower_rad, upper_rad=arm.servo_upper_rad
    )
    observer = VelocityObserver(config.observer, dt_s)
    predictor = None
    if method != "baseline":
        pred_params = config.predictor
        if pred_params.features.method != method:
            pred_params = replace(pred_params, features=replace(pred_params.features, method=method))
        predictor = LearnedSmithPredictor(
            pred_params, n_servos=arm.n_servos, delay_ticks=config.arm.delay_ticks, dt_s=dt_s
        )
    n_ticks = int(round(config.protocol.duration_s / dt_s))
    return LoopParts(arm, observer, controller, predictor, n_ticks), x0


def run_experiment(
    config: ExperimentConfig,
    *,
    method: str,
    gain: str,
    seed: int,
    model: SindyModel | None = None,
) -> RunResult:
    """Run one experiment in process and return its trace and the paper's metrics."""
    start = time.perf_counter()
    parts, x = build_parts(config, method=method, gain=gain, seed=seed, model=model)
    arm, observer, controller, predictor = parts.arm, parts.observer, parts.controller, parts.predictor
    dt_s = config.arm.dt_s
    u_rest = arm.initial_command_rad
    observer.reset(as_transmitted(x))
    controller.reset(u_rest, as_transmitted(x))
    if predictor is not None:
        predictor.reset(u_rest)
    meta = {
        "method": method,
        "gain": gain,
        "seed": seed,
        "trajectory": config.trajectory.name,
        "duration_s": config.protocol.duration_s,
        "dt_s": dt_s,
        "delay_ticks": config.arm.delay_ticks,
        "transient_end_s": config.protocol.transient_end_s,
    }
    tr = Trace.allocate(parts.n_ticks, meta)
    true_x = arm.true_pose.copy()
    u_prev = u_rest
    for k in range(parts.n_ticks):
        # The pose as the tracker message carries it (rotation vector -> quaternion -> rotation vector),
        # so this loop and the distributed one see bit-identical inputs.
        x = as_transmitted(x)
        xdot = observer.step(x)
        correction = None
        if predictor is not None:
            pred = predictor.step(k, x, xdot, u_prev)
            correction = pred.correction
            tr.correction[k] = pred.correction
            tr.correction_var[k] = pred.variance
        out = controller.step(k, x, correction)
        st = arm.step(out.command_rad)
        tr.t_s[k] = k * dt_s
        tr.reference[k] = out.reference
        tr.pose[k] = x
        tr.true_pose[k] = true_x
        tr.predicted_pose[k] = out.predicted_pose
        tr.command_rad[k] = out.command_rad
        tr.applied_rad[k] = st.applied_rad
        tr.velocity_hat[k] = xdot
        x, true_x, u_prev = st.pose, st.true_pose, st.applied_rad
    tr.fill_targets(config.arm.delay_ticks)
    metrics = run_metrics(tr, config.protocol.transient_end_s, learned=predictor is not None)
    return RunResult(tr, metrics, time.perf_counter() - start)
