"""The one build of a run's parts from its config (and seed): what the in-process loop and every service make.

- :func:`make_arm` (the plant: the sim services and the in-process loop);
- :func:`make_observer` (the velocity observer: the in-process loop and the predictor service), reset on the
  first pose;
- :func:`make_predictor` (the learned Smith predictor; None for the baseline), reset to the start command;
- :func:`make_controller` (STSMC + input estimator on the configured trajectory centred on the first pose, or
  on a given reference), reset to the command the servos hold and that first pose.

Every part takes the pose *as transmitted* (:func:`common.messages.pose_vector_as_transmitted`), so a part
built here from the same config and seed behaves the same in one process and across the bus.
"""

from __future__ import annotations

import numpy as np

from core.control.controller import Controller, ReferenceTrajectory
from core.control.observer import VelocityObserver
from core.control.sindy import SindyModel
from core.control.trajectories import make_trajectory
from core.plant.arm import Arm, warm_up_kernels
from core.predict.smith import LearnedSmithPredictor
from core.run.config import RunConfig

#: servos of the arm (six cables: three per module); the length of every command and applied goal
N_SERVOS = Arm.n_servos


def initial_command_rad(config: RunConfig) -> np.ndarray:
    """u_init: every servo at ``arm.initial_command_rad``, the command a run starts from (the arm at rest)."""
    return np.full(N_SERVOS, config.arm.initial_command_rad)


def servo_limits_rad(config: RunConfig) -> tuple[np.ndarray, np.ndarray]:
    """The commands the controller may give: ``arm.servo_lower_rad`` .. ``arm.servo_upper_rad`` per servo."""
    return np.full(N_SERVOS, config.arm.servo_lower_rad), np.full(N_SERVOS, config.arm.servo_upper_rad)


def make_arm(config: RunConfig, seed: int) -> Arm:
    """The simulated arm of run ``seed`` (its parameter jitter and noise streams follow the seed)."""
    return Arm(config.arm, seed=seed)


def load_model(config: RunConfig) -> SindyModel:
    """The controller's SINDYc model (``model.path``, or the shipped one)."""
    return SindyModel.load(config.model.resolved())


def make_observer(config: RunConfig, first_pose: np.ndarray | None = None) -> VelocityObserver:
    """The velocity observer at the arm's tick; reset on ``first_pose`` when it is given."""
    observer = VelocityObserver(config.observer, config.arm.dt_s)
    if first_pose is not None:
        observer.reset(first_pose)
    return observer


def make_predictor(config: RunConfig) -> LearnedSmithPredictor | None:
    """The learned Smith predictor, reset to the start command; None when the run has none (the baseline)."""
    if not config.predictor.enabled:
        return None
    predictor = LearnedSmithPredictor(config.predictor, n_servos=N_SERVOS, dt_s=config.arm.dt_s)
    predictor.reset(initial_command_rad(config))
    return predictor


def make_controller(
    config: RunConfig,
    first_pose: np.ndarray,
    *,
    model: SindyModel,
    held_rad: np.ndarray | None = None,
    reference: ReferenceTrajectory | None = None,
) -> Controller:
    """The controller of a run whose first pose is ``first_pose``: the configured trajectory centred on it
    (or ``reference``), reset to ``held_rad`` - the goal the servos hold (a controller restarted mid-run) -
    or the start command."""
    trajectory = reference if reference is not None else make_trajectory(config.trajectory, first_pose)
    lower_rad, upper_rad = servo_limits_rad(config)
    controller = Controller(model, config.controller, trajectory, dt_s=config.arm.dt_s, lower_rad=lower_rad,
                            upper_rad=upper_rad)
    controller.reset(initial_command_rad(config) if held_rad is None else held_rad, first_pose)
    return controller


def warm_up_arm(config: RunConfig) -> None:
    """Load the arm's compiled kernels now (a sim service does this before it declares itself alive)."""
    warm_up_kernels(config.arm)


def warm_up_predictor(config: RunConfig) -> None:
    """Run a throwaway predictor (and the observer beside it) for a few ticks so their compiled kernels are
    loaded now (the predictor service does this before it declares itself alive: the first real tick must not
    pay for it)."""
    scratch = make_predictor(config)
    if scratch is None:
        return
    rng = np.random.default_rng(0)
    observer = make_observer(config, np.zeros(6))
    for k in range(3 * config.predictor.horizon_ticks):
        x = rng.normal(size=6) * 1e-3
        scratch.step(k, x, observer.step(x), rng.normal(size=6) * 1e-2)
