"""The command-line flags of a run - ``--method``, ``--gain``, ``--trajectory``, ``--duration``, ``--horizon`` - as
aliases of their config keys (:mod:`core.run.config`), shared by every command that runs or serves a run.

A flag left out leaves its key to the config files and ``--set``; a flag given becomes ``--set`` overrides
appended after the user's (:func:`common.config.alias_overrides`), so it wins over the files, and a flag and a
``--set`` of the same key with different values are an error naming both (``softsmith experiment --method
ldn3 --set predictor.features.method=hist7``).
"""

from __future__ import annotations

import argparse
from collections.abc import Iterable
from typing import Any, TypeVar

from common import config as cfg
from common.config import alias_overrides
from common.errors import ConfigError
from core.control.trajectories import TRAJECTORY_NAMES
from core.run.config import GAIN_CHOICES, METHOD_CHOICES, RunConfig, gain_settings, method_settings, run_config

T = TypeVar("T")

FLAGS = ("method", "gain", "trajectory", "duration", "horizon")
#: ``--horizon whole-lag``: the predictor's horizon set to the arm's whole lag (``ArmParams.whole_lag_ticks``)
WHOLE_LAG = "whole-lag"


def add_run_flags(parser: argparse.ArgumentParser, flags: Iterable[str] = FLAGS) -> None:
    """Add the run flags named in ``flags`` (each defaults to None: the config decides)."""
    flags = tuple(flags)
    if "method" in flags:
        parser.add_argument("--method", choices=METHOD_CHOICES, default=None,
                            help="the predictor: baseline (none) or a learned one; alias of predictor.enabled "
                            "and predictor.features.method (default: the config's, ldn3)")
    if "gain" in flags:
        parser.add_argument("--gain", choices=GAIN_CHOICES, default=None,
                            help="the paper's gain: k1 x1, x2, x3; alias of controller.gain_factor_k1 "
                            "(default: the config's, medium)")
    if "trajectory" in flags:
        parser.add_argument("--trajectory", choices=TRAJECTORY_NAMES, default=None,
                            help="the reference; alias of trajectory.name (default: the config's, spiral_circle)")
    if "duration" in flags:
        parser.add_argument("--duration", type=float, default=None, metavar="S",
                            help="run length in s; alias of protocol.duration_s (default: the config's, 60)")
    if "horizon" in flags:
        parser.add_argument("--horizon", default=None, metavar="TICKS|whole-lag",
                            help="the predictor's horizon in ticks, or whole-lag: the simulated arm's whole "
                            "input-output lag (arm.whole_lag_ticks: a Smith predictor that knew it); alias of "
                            "predictor.horizon_ticks (default: the config's, 7 = the paper's 0.14 s)")


def add_seed_argument(parser: argparse.ArgumentParser) -> None:
    """``--seed N``: the run's seed (not a config key: the seed is the run's, beside its config)."""
    parser.add_argument("--seed", type=int, default=0,
                        help="the run's seed: the arm's parameter jitter and noise streams (default 0)")


def flag_settings(args: argparse.Namespace) -> dict[str, dict[str, Any]]:
    """The run flags given in ``args`` -> the config keys each stands for (flag text -> {key: value})."""
    out: dict[str, dict[str, Any]] = {}
    method = getattr(args, "method", None)
    if method is not None:
        out[f"--method {method}"] = method_settings(method)
    gain = getattr(args, "gain", None)
    if gain is not None:
        out[f"--gain {gain}"] = gain_settings(gain)
    trajectory = getattr(args, "trajectory", None)
    if trajectory is not None:
        out[f"--trajectory {trajectory}"] = {"trajectory.name": trajectory}
    duration = getattr(args, "duration", None)
    if duration is not None:
        out[f"--duration {duration:g}"] = {"protocol.duration_s": float(duration)}
    horizon = getattr(args, "horizon", None)
    if horizon is not None:
        out[f"--horizon {horizon}"] = {"predictor.horizon_ticks": horizon_ticks(args, horizon)}
    return out


def horizon_ticks(args: argparse.Namespace, horizon: str | int) -> int:
    """The ticks ``--horizon`` stands for: a whole number, or the arm's whole lag under the rest of the config
    (``whole-lag``: read from ``--config`` and ``--set`` without the flag)."""
    if str(horizon) == WHOLE_LAG:
        arm = run_config(cfg.read_tables(getattr(args, "config", []), getattr(args, "overrides", []))).arm
        return arm.whole_lag_ticks
    try:
        ticks = int(str(horizon))
    except ValueError:
        raise ConfigError(f"--horizon {horizon!r}: a number of ticks or {WHOLE_LAG}") from None
    if ticks < 1:
        raise ConfigError(f"--horizon {horizon!r}: at least one tick")
    return ticks


def run_overrides(args: argparse.Namespace) -> list[str]:
    """``args.overrides`` (the ``--set`` values) followed by what the given run flags stand for."""
    return alias_overrides(flag_settings(args), getattr(args, "overrides", []))


def load_run_and_table(args: argparse.Namespace, name: str, cls: type[T]) -> tuple[RunConfig, T]:
    """What a run service reads: the run config and its own table ``name``, from one read of ``--config``,
    ``--set`` and the run flags in ``args``."""
    tables = cfg.read_tables(args.config, run_overrides(args))
    return run_config(tables), cfg.build_table(tables, name, cls)


def parse_seeds(text: str) -> tuple[int, ...]:
    """``0-4`` or ``0,1,2`` (or a mix: ``0-2,7``)."""
    seeds: list[int] = []
    try:
        for part in text.split(","):
            part = part.strip()
            if "-" in part:
                a, b = part.split("-", 1)
                seeds.extend(range(int(a), int(b) + 1))
            elif part:
                seeds.append(int(part))
    except ValueError as exc:
        raise ConfigError(f"--seeds {text!r}: expected e.g. 0-4 or 0,1,2") from exc
    if not seeds:
        raise ConfigError(f"--seeds {text!r}: no seed")
    return tuple(seeds)
