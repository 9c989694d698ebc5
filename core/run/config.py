"""The configuration of one closed-loop run, as one frozen dataclass tree, and what its flags stand for.

Sections (TOML tables, ``--set section.key=value``): ``arm`` (the simulated plant), ``observer``,
``controller`` (super-twisting + input estimator + ``gain_factor_k1``), ``predictor`` (``enabled``, features,
normalisation, KRLST), ``trajectory``, ``protocol`` (duration, phase split) and ``model`` (which SINDYc model
file the controller uses). Every field's default is the value the project was calibrated with, written once, in
its dataclass (a missing key is never an error); ``softsmith config`` prints them all. The services' own tables
sit in the same files (:data:`common.config.TABLES`) and are set aside here.

The run's *method* and *gain* are config keys like any other; the flags ``--method`` and ``--gain`` are only
their aliases (:func:`method_settings`, :func:`gain_settings`):

- method ``baseline`` = ``predictor.enabled = false``; a learned method (``ldn3``, ``hist3``, ``hist7``) =
  ``predictor.enabled = true`` and ``predictor.features.method = <method>``;
- gain ``low`` / ``medium`` / ``high`` = ``controller.gain_factor_k1 = 1 / 2 / 3`` (k1 scaled, as in the paper).

:func:`method_of` and :func:`gain_of` read them back, so a run's summary names what really ran. Code that
changes a built config's keys - :func:`with_run` for a method and a gain, a search's per-run settings - does
it through :func:`with_keys`, which refuses to replace a value someone set.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, fields, is_dataclass, replace
from pathlib import Path
from typing import Any, get_type_hints

from common import config as cfg
from common.errors import ConfigError
from core.control.controller import GAIN_FACTORS, ControllerParams
from core.control.observer import ObserverParams
from core.control.trajectories import TrajectoryParams
from core.plant.arm import LAG_CUT, ArmParams
from core.predict.features import METHODS
from core.predict.smith import PredictorParams

METHOD_CHOICES = ("baseline", *METHODS)
GAIN_CHOICES = tuple(GAIN_FACTORS)
CONFIG_DIR = cfg.CONFIG_DIR


@dataclass(frozen=True)
class ProtocolParams:
    """The experiment's protocol: duration and the split into phases."""

    duration_s: float = 60.0  # the paper's protocol: 20 s spiral, then the circle
    transient_end_s: float = 22.3  # the paper's transient phase: the first 22.3 s, the stable the last 37.7 s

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


def run_config(tables: Mapping[str, Any]) -> RunConfig:
    """The run's sections of :func:`common.config.read_tables` data as a :class:`RunConfig` (the other
    tables belong to the services and are set aside)."""
    return cfg.build(RunConfig, {name: tables[name] for name in RUN_TABLES if name in tables})


def load_run_config(paths: Iterable[str | Path] = (), overrides: Iterable[str] = ()) -> RunConfig:
    """The dataclass defaults <- each ``--config`` file <- each ``--set`` override."""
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


def run_meta(config: RunConfig, seed: int) -> dict[str, Any]:
    """The trace's ``meta`` of a run (in process or distributed): what it ran, its timing and its horizon."""
    return {
        "method": method_of(config),
        "gain": gain_of(config),
        "seed": seed,
        "trajectory": config.trajectory.name,
        "duration_s": config.protocol.duration_s,
        "dt_s": config.arm.dt_s,
        "horizon_ticks": config.predictor.horizon_ticks,  # the modelling target's: x_{k+H} - x_k
        "dead_time_ticks": config.arm.dead_time_ticks,  # the arm's (the simulated one's; a robot's tables name none)
        "transient_end_s": config.protocol.transient_end_s,
    }


def gain_of(config: RunConfig) -> str:
    """The gain's name when ``gain_factor_k1`` is one of the paper's, else ``k1x<factor>``."""
    factor = config.controller.gain_factor_k1
    return next((name for name, f in GAIN_FACTORS.items() if f == factor), f"k1x{factor:g}")


def _key_path(key: str) -> tuple[list[str], Any]:
    """The parts of dotted ``key`` in :class:`RunConfig` and its annotated type (ConfigError naming the key)."""
    parts = key.split(".")
    tp: Any = RunConfig
    for part in parts:
        if not is_dataclass(tp):
            raise ConfigError(f"{key}: {part} is below a value, not a table")
        hints = get_type_hints(tp)
        if part not in hints or part not in {f.name for f in fields(tp)}:
            raise ConfigError(f"unknown config key {key}; valid in its table: {', '.join(f.name for f in fields(tp))}")
        tp = hints[part]
    return parts, tp


def _get(obj: Any, parts: list[str]) -> Any:
    for part in parts:
        obj = getattr(obj, part)
    return obj


def _set(obj: Any, parts: list[str], value: Any) -> Any:
    if len(parts) == 1:
        return replace(obj, **{parts[0]: value})
    return replace(obj, **{parts[0]: _set(getattr(obj, parts[0]), parts[1:], value)})


def with_keys(config: RunConfig, settings: Mapping[str, Any], *, by: str, variant: bool = False) -> RunConfig:
    """``config`` with each dotted key of ``settings`` set to its value (converted as a TOML value of that key).

    A key that ``config`` holds at a value other than its default was set by a file, an override or a caller,
    and replacing it with another value is a ConfigError naming both and ``by`` (what sets it): a built config is
    never changed silently. Commands check their keys against the user's files and overrides themselves, before
    any run (:func:`common.config.refuse_given`: that also sees a value given equal to the default).
    ``variant``: the run is a named second run beside the configured one (its output says what it changed), so
    the configured value is not lost; the check is skipped.
    """
    default = RunConfig()
    for key, value in settings.items():
        parts, tp = _key_path(key)
        new = cfg.coerce(list(value) if isinstance(value, tuple) else value, tp, key)
        old = _get(config, parts)
        if not variant and old != new and old != _get(default, parts):
            raise ConfigError(f"{by} sets {key} = {cfg.toml_value(cfg.to_dict(new))}, but the config holds "
                              f"{key} = {cfg.toml_value(cfg.to_dict(old))}: drop one of them")
        config = _set(config, parts, new)
    return config


def with_lag_cut(config: RunConfig, *, by: str) -> RunConfig:
    """``config`` with the arm's dead time cut to one tick (``ArmParams.lag_cut``), a named variant beside the
    configured run (``by`` says which)."""
    return with_keys(config, {f"arm.{name}": value for name, value in LAG_CUT.items()}, variant=True, by=by)


def run_settings(method: str | None = None, gain: str | None = None) -> dict[str, Any]:
    """The config keys the run's method and gain stand for (None: none)."""
    return {**(method_settings(method) if method is not None else {}),
            **(gain_settings(gain) if gain is not None else {})}


def refuse_replaced(by: str, runs: Iterable[tuple[str | None, str | None]], paths: Iterable[str | Path] = (),
                    overrides: Iterable[str] = ()) -> None:
    """A command that runs each (method, gain) of ``runs`` (None: as configured) sets those keys itself: a file of
    ``paths`` or an override that gives one of them another value is refused, naming both
    (:func:`common.config.refuse_given`), before anything runs."""
    given = cfg.given_values(paths, overrides)
    for method, gain in runs:
        what = " at ".join(x for x in (f"{method} run" if method else "run", f"{gain} gain" if gain else "") if x)
        cfg.refuse_given(run_settings(method, gain), given, by=f"{by} (its {what})")


def with_run(config: RunConfig, *, method: str | None = None, gain: str | None = None) -> RunConfig:
    """``config`` with the given method and gain (None: as configured), through :func:`with_keys`."""
    settings = run_settings(method, gain)
    if not settings:
        return config
    what = " ".join(f"{k} {v}" for k, v in (("method", method), ("gain", gain)) if v is not None)
    return with_keys(config, settings, by=f"the run's {what}")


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
    "with_keys",
    "run_settings",
    "refuse_replaced",
    "with_run",
]
