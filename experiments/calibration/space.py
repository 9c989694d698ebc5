"""The calibration's search space: free parameters named by their dotted config keys, checked and turned into
``--set`` overrides by reflection on the run config's dataclasses (:class:`core.run.config.RunConfig`).

A parameter is a box ``[low, high]`` (log-uniform with ``log``) or a set of string choices
(``--param KEY=LOW:HIGH[:log]`` or ``KEY=A|B``). Its key must name a field of the run config; a tuple field
(e.g. ``controller.stsmc.k1``) gets one value, written as a one-element array; a choice of an integer field
is written as the bare number. Trial 0 of a search is the base config's value of each parameter, clipped
into its box.
"""

from __future__ import annotations

import dataclasses
import json
import math
import typing
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from common.errors import ConfigError


@dataclass(frozen=True)
class Param:
    """One free parameter: a dotted config key over a box [low, high] (log-uniform if ``log``), or one of
    ``choices`` (strings). A tuple-valued config field (e.g. ``controller.stsmc.k1``) gets one value."""

    key: str
    low: float = 0.0
    high: float = 1.0
    log: bool = False
    choices: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.choices:
            return
        if not (math.isfinite(self.low) and math.isfinite(self.high) and self.high > self.low):
            raise ConfigError(f"calibration parameter {self.key}: need low < high, got {self.low}, {self.high}")
        if self.log and self.low <= 0:
            raise ConfigError(f"calibration parameter {self.key}: a log range needs low > 0, got {self.low}")

    def clip(self, value: float | str) -> float | str:
        """``value`` clipped into the box (a choice must be one of the choices)."""
        if self.choices:
            if str(value) not in self.choices:
                raise ConfigError(f"calibration parameter {self.key}: {value!r} is not one of {self.choices}")
            return str(value)
        return min(max(float(value), self.low), self.high)

    def suggest(self, trial: Any) -> float | str:
        """The sampler's value of this parameter for an Optuna ``trial``."""
        if self.choices:
            return str(trial.suggest_categorical(self.key, list(self.choices)))
        return float(trial.suggest_float(self.key, self.low, self.high, log=self.log))

    def describe(self) -> str:
        if self.choices:
            return f"{self.key} in {{{', '.join(self.choices)}}}"
        return f"{self.key} in [{self.low:g}, {self.high:g}]{' log' if self.log else ''}"


# The space of docs/calibration.md (its last search, with the play's law and the tracker's latency fixed): the
# arm's free parameters - the servo loop, the play, the damping; the fixed ones are geometry, masses, stiffnesses
# chosen for the 1.5-3 Hz first mode, servo speed, transport, noise - and the baseline controller's gains, each
# box its plausible range (docs/calibration.md, "Plausible ranges"). It holds every shipped value (tested), so a
# plain `softsmith calibrate --trials 0` re-measures the shipped config as is.
DEFAULT_SPACE: tuple[Param, ...] = (
    Param("arm.servo_tau_s", 0.1, 0.8, log=True),
    Param("arm.backlash_rad", 0.0, 0.1),
    Param("arm.damping_ratio", 0.05, 0.3),
    Param("controller.stsmc.k1", 1.0, 15.0, log=True),
    Param("controller.stsmc.k2", 0.05, 2.0, log=True),
    Param("controller.stsmc.integral_limit", 0.002, 0.1, log=True),
    Param("controller.estimator.gamma", 1.0, 20.0, log=True),
    Param("controller.estimator.centring_gain_per_s", 0.1, 2.0, log=True),
    Param("controller.estimator.damping_mu", 0.02, 1.0, log=True),
)


def parse_param(text: str) -> Param:
    """``KEY=LOW:HIGH`` (uniform), ``KEY=LOW:HIGH:log`` (log-uniform) or ``KEY=A|B|C`` (choices)."""
    if "=" not in text:
        raise ConfigError(f"--param {text!r}: expected KEY=LOW:HIGH[:log] or KEY=A|B")
    key, spec = (s.strip() for s in text.split("=", 1))
    if "|" in spec:
        choices = tuple(c.strip() for c in spec.split("|") if c.strip())
        if len(choices) < 2:
            raise ConfigError(f"--param {text!r}: need at least two choices")
        return Param(key, choices=choices)
    parts = spec.split(":")
    if len(parts) not in (2, 3) or (len(parts) == 3 and parts[2] not in ("log", "lin")):
        raise ConfigError(f"--param {text!r}: expected KEY=LOW:HIGH[:log]")
    try:
        low, high = float(parts[0]), float(parts[1])
    except ValueError as exc:
        raise ConfigError(f"--param {text!r}: {exc}") from exc
    return Param(key, low, high, log=len(parts) == 3 and parts[2] == "log")


def field_type(root: type, key: str) -> Any:
    """The annotated type of dotted ``key`` in the dataclass tree ``root`` (ConfigError naming the choices)."""
    tp: Any = root
    for part in key.split("."):
        if not (isinstance(tp, type) and dataclasses.is_dataclass(tp)):
            raise ConfigError(f"calibration parameter {key}: {part} is below a value, not a table")
        hints = typing.get_type_hints(tp)
        names = [f.name for f in dataclasses.fields(tp)]
        if part not in names:
            raise ConfigError(f"calibration parameter {key}: unknown key {part!r}; valid: {', '.join(names)}")
        tp = hints[part]
    return tp


def is_tuple(tp: Any) -> bool:
    return typing.get_origin(tp) is tuple


def override_text(param: Param, value: float | str) -> str:
    """The ``--set`` text for one value (a tuple field gets a one-element array, a choice a TOML string - or
    the bare number when the field is an int, e.g. ``backtracking_steps=0|3``)."""
    from core.run.config import RunConfig

    tp = field_type(RunConfig, param.key)
    if param.choices:
        if tp is int:
            try:
                return f"{param.key}={int(value)}"
            except ValueError as exc:
                raise ConfigError(f"calibration parameter {param.key} is an integer; choice {value!r} is not") from exc
        return f"{param.key}={json.dumps(str(value))}"
    number = f"{float(value):.6g}"
    return f"{param.key}=[{number}]" if is_tuple(tp) else f"{param.key}={number}"


def current_value(config: Any, param: Param) -> float | str:
    """The value ``config`` holds for the parameter (the first entry of a tuple field)."""
    obj = config
    for part in param.key.split("."):
        obj = getattr(obj, part)
    if isinstance(obj, tuple):
        obj = obj[0]
    return str(obj) if param.choices else float(obj)


def base_params(space: Sequence[Param], base_config: Any) -> dict[str, float | str]:
    """Trial 0: the base config's value of each parameter, clipped into its box."""
    return {p.key: p.clip(current_value(base_config, p)) for p in space}


def x0(space: Sequence[Param], base: dict[str, float | str]) -> dict[str, float]:
    """CMA-ES's start: the base trial's continuous parameters."""
    return {p.key: float(base[p.key]) for p in space if not p.choices}
