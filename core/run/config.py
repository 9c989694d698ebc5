"""The configuration of one closed-loop run, as one frozen dataclass tree, and what its flags stand for.

Sections (TOML tables, ``--set section.key=value``): ``arm`` (the simulated plant), ``observer``,
``controller`` (super-twisting + input estimator + ``gain_factor_k1``), ``predictor`` (``enabled``, features,
normalisation, KRLST), ``trajectory``, ``protocol`` (duration, phase split) and ``model`` (which SINDYc model
file the controller uses). ``config/default.toml`` ships the defaults the project was calibrated with; every
field also has a default in code, so a missing key is never an error. The services' own tables sit in the
same files (:data:`common.config.TABLES`) and are set aside here.

The run's *method* and *gain* are config keys like any other; the flags ``--method`` and ``--gain`` are only
their aliases (:func:`method_settings`, :func:`gain_settings`):

- method ``baseline`` = ``predictor.enabled = false``; a learned method (``ldn3``, ``hist3``, ``hist7``) =
  ``predictor.enabled = true`` and ``predictor.features.method = <method>``;
- gain ``low`` / ``medium`` / ``high`` = ``controller.gain_factor_k1 = 1 / 2 / 3`` (k1 scaled, as in the paper).

:func:`method_of` and :func:`gain_of` read them back, so a run's summary names what really ran.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from common import config as cfg
from common.errors import ConfigError
from core.control.controller import GAIN_FACTORS, ControllerParams
from core.control.observer import ObserverParams
from core.control.trajectories import TrajectoryParams
from core.plant.arm import ArmParams
from core.predict.features import METHODS
from core.predict.smith import PredictorParams

METHOD_CHOICES = ("baseline", *METHODS)
GAIN_CHOICES = tuple(GAIN_FACTORS)
CONFIG_DIR = cfg.CONFIG_DIR


@dataclass(frozen=True)
class ProtocolParams:
    """The experiment's protocol: duration and the split into phases."""

    duration_s: float = 60.0
    transient_end_s: float = 22.3

    def __post_init__(self) -> None:
        cfg.check_positive("protocol", self, ("duration_s", "transient_end_s"))


@dataclass(frozen=True)
class ModelParams:
    """The SINDYc model file ('' = the shipped ``config/sindyc_model.json``)."""

    path: str = ""

    def resolved(self) -> Path:
        return Path(self.path) if self.path else CONFIG_DIR / "sindyc_model.json"


@dataclass(frozen=True)
class RunConfig:
    arm: ArmParams = field(default_factory=ArmParams)
    observer: ObserverParams = field(default_factory=ObserverParams)
    controller: ControllerParams = field(default_factory=ControllerParams)
    predictor: PredictorParams = field(default_factory=PredictorParams)
    trajectory: TrajectoryParams = field(default_factory=TrajectoryParams)
    protocol: ProtocolParams = field(default_factory=ProtocolParams)
    model: ModelParams = field(default_factory=ModelParams)

    @property
    def n_ticks(self) -> int:
        """Ticks of one run: the protocol's duration at the arm's tick."""
        return int(round(self.protocol.duration_s / self.arm.dt_s))


#: the top-level tables of :class:`RunConfig`
RUN_TABLES = tuple(f.name for f in fields(RunConfig))


def default_config_path() -> Path:
    return cfg.DEFAULT_CONFIG


def run_config(tables: Mapping[str, Any]) -> RunConfig:
    """The run's sections of :func:`common.config.read_tables` data as a :class:`RunConfig` (the other
    tables belong to the services and are set aside)."""
    return cfg.build(RunConfig, {name: tables[name] for name in RUN_TABLES if name in tables})


def load_run_config(paths: Iterable[str | Path] = (), overrides: Iterable[str] = ()) -> RunConfig:
    """Defaults in code <- config/default.toml <- each ``--config`` file <- each ``--set`` override."""
    return run_config(cfg.read_tables(paths, overrides))


def check_choice(kind: str, value: str, choices: Iterable[str]) -> str:
    choices = tuple(choices)
    if value not in choices:
        raise ConfigError(f"unknown {kind} {value!r}; valid: {', '.join(choices)}")
    return value


# -- the run's method and gain, as config keys


def method_settings(method: str) -> dict[str, Any]:
    """The config keys method ``method`` stands for (module docstring)."""
    check_choice("method", method, METHOD_CHOICES)
    if method == "baseline":
        return {"predictor.enabled": False}
    return {"predictor.enabled": True, "predictor.features.method": method}


def gain_settings(gain: str) -> dict[str, Any]:
    """The config key gain ``gain`` stands for: ``controller.gain_factor_k1``."""
    check_choice("gain", gain, GAIN_CHOICES)
    return {"controller.gain_factor_k1": GAIN_FACTORS[gain]}


def method_of(config: RunConfig) -> str:
    """``baseline`` when the run has no predictor, else its feature method."""
    return config.predictor.features.method if config.predictor.enabled else "baseline"


def gain_of(config: RunConfig) -> str:
    """The gain's name when ``gain_factor_k1`` is one of the paper's, else ``k1x<factor>``."""
    factor = config.controller.gain_factor_k1
    return next((name for name, f in GAIN_FACTORS.items() if f == factor), f"k1x{factor:g}")


def with_method(config: RunConfig, method: str) -> RunConfig:
    """``config`` running ``method`` (what ``--method`` does to the loaded config)."""
    check_choice("method", method, METHOD_CHOICES)
    if method == "baseline":
        return replace(config, predictor=replace(config.predictor, enabled=False))
    features = replace(config.predictor.features, method=method)
    return replace(config, predictor=replace(config.predictor, enabled=True, features=features))


def with_gain(config: RunConfig, gain: str) -> RunConfig:
    """``config`` at gain ``gain`` (what ``--gain`` does to the loaded config)."""
    factor = GAIN_FACTORS[check_choice("gain", gain, GAIN_CHOICES)]
    return replace(config, controller=replace(config.controller, gain_factor_k1=factor))


def with_run(config: RunConfig, *, method: str | None = None, gain: str | None = None) -> RunConfig:
    """``config`` with the given method and gain (None: as configured)."""
    if method is not None:
        config = with_method(config, method)
    if gain is not None:
        config = with_gain(config, gain)
    return config


__all__ = [
    "METHOD_CHOICES",
    "GAIN_CHOICES",
    "RUN_TABLES",
    "ProtocolParams",
    "ModelParams",
    "RunConfig",
    "run_config",
    "load_run_config",
    "check_choice",
    "method_settings",
    "gain_settings",
    "method_of",
    "gain_of",
    "with_method",
    "with_gain",
    "with_run",
]
