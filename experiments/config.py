"""The full configuration of one closed-loop run, as one frozen dataclass tree.

Sections (TOML tables, ``--set section.key=value``): ``arm`` (the simulated plant), ``observer``,
``controller`` (super-twisting + input estimator; the gain factor comes from ``--gain``), ``predictor``
(features, normalisation, KRLST), ``trajectory``, ``protocol`` (duration, phase split) and ``model``
(which SINDYc model file the controller uses). ``config/default.toml`` ships the defaults the project
was calibrated with; every field also has a default in code so a missing key is never an error.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

from common import config as cfg
from common.errors import ConfigError
from experiments.metrics import ProtocolParams
from services.controller.controller import GAIN_FACTORS, ControllerParams
from services.controller.observer import ObserverParams
from services.controller.trajectories import TrajectoryParams
from services.predictor.features import METHODS
from services.predictor.smith import PredictorParams
from services.sim.arm import ArmParams

METHOD_CHOICES = ("baseline", *METHODS)
GAIN_CHOICES = tuple(GAIN_FACTORS)
CONFIG_DIR = Path(__file__).resolve().parent.parent / "config"


@dataclass(frozen=True)
class ModelParams:
    """The SINDYc model file ('' = the shipped ``config/sindyc_model.json``)."""

    path: str = ""

    def resolved(self) -> Path:
        return Path(self.path) if self.path else CONFIG_DIR / "sindyc_model.json"


@dataclass(frozen=True)
class ExperimentConfig:
    arm: ArmParams = field(default_factory=ArmParams)
    observer: ObserverParams = field(default_factory=ObserverParams)
    controller: ControllerParams = field(default_factory=ControllerParams)
    predictor: PredictorParams = field(default_factory=PredictorParams)
    trajectory: TrajectoryParams = field(default_factory=TrajectoryParams)
    protocol: ProtocolParams = field(default_factory=ProtocolParams)
    model: ModelParams = field(default_factory=ModelParams)


def default_config_path() -> Path:
    return CONFIG_DIR / "default.toml"


def load_experiment_config(paths: Iterable[str | Path] = (), overrides: Iterable[str] = ()) -> ExperimentConfig:
    """Defaults in code <- config/default.toml <- each ``--config`` file <- each ``--set`` override."""
    base_files = [default_config_path()] if default_config_path().exists() else []
    return cfg.load(ExperimentConfig, [*base_files, *paths], overrides)


def check_choice(kind: str, value: str, choices: Iterable[str]) -> str:
    choices = tuple(choices)
    if value not in choices:
        raise ConfigError(f"unknown {kind} {value!r}; valid: {', '.join(choices)}")
    return value


__all__ = [
    "METHOD_CHOICES",
    "GAIN_CHOICES",
    "ExperimentConfig",
    "ModelParams",
    "load_experiment_config",
    "check_choice",
]
