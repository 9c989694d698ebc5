"""The one console script, ``softsmith``, with a subcommand per job.

The command registry lives here, on the top floor (``docs/architecture.md``): it names modules of every floor
below. Each subcommand's implementation is imported only when it runs, so ``softsmith router`` does not pay for
matplotlib and ``softsmith experiment`` does not import zenoh. Errors that softsmith raises on purpose
(bad config, unknown method, unreadable recording) end the command with a one-line message and exit
status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import re
import sys
from collections.abc import Callable, Sequence

from common.errors import SoftsmithError

# subcommand -> (module, function name, one-line help). The module's ``add_arguments(parser)`` is called
# if it exists under the name ``add_<function>_arguments``.
COMMANDS: dict[str, tuple[str, str, str]] = {
    "config": ("deploy.show_config", "config",
               "print the effective config of --config files, --set overrides and run flags as TOML, every key"),
    "experiment": ("experiments.commands", "experiment", "run one in-process closed-loop experiment"),
    "demo": ("experiments.commands", "demo", "every method at one gain, in process, compared in one figure"),
    "viz": ("services.viz.service", "viz", "Rerun viewer: the bus to an .rrd file and/or a web viewer on 127.0.0.1"),
    "sim": ("services.sim.device_service", "sim",
            "the simulated arm: on the bus (lockstep or real time), or behind virtual devices (--devices pty)"),
    "devices": ("services.sim.emulator", "devices",
                "emulated robot hardware: the simulated arm behind a virtual Aurora and Dynamixel bus on ptys, "
                "their ports in a robot.toml (for up --devices real)"),
    "tracker": ("services.tracker.service", "tracker", "the NDI Aurora tracker: tracker/pose with frame numbers"),
    "servos": ("services.servos.service", "servos",
               "the Dynamixel servo bus: safety clamp, watchdog, servos/applied and servos/state"),
    "alive": ("deploy.health", "alive",
              "exit 0 if the router answers and the named services are alive (for healthchecks)"),
    "predictor": ("services.predictor.service", "predictor", "the learned Smith predictor on the bus"),
    "controller": ("services.controller.service", "controller", "the STSMC controller on the bus"),
    "reference": ("services.reference.service", "reference",
                  "publish controller/reference at 50 Hz from a trajectory, a CSV file or lines on stdin (x y z, m)"),
    "recorder": ("services.recorder.service", "recorder", "record the robot's namespace to MCAP"),
    "ros2": ("services.ros2.service", "ros2",
             "the ROS 2 bridge: the run's streams as rmw_zenoh topics under /softsmith/<robot>/, a reference from "
             "ROS 2"),
    "export": ("services.ros2.export", "export",
               "a recording as a ROS 2 bag (ros2msg schemas, CDR): --ros2 RUN.mcap OUT"),
    "replay": ("services.recorder.service", "replay", "publish an MCAP recording on the bus again"),
    "up": ("deploy.launcher", "up", "bring up router + services, run the protocol, collect the results"),
    "study": ("experiments.study", "study", "run or resume the study: statistics, REPORT.md, figures, results.csv"),
    "identify": ("experiments.identify_cli", "identify",
                 "identify the SINDYc model (pysindy) by exciting the simulated arm or from a recording"),
    "tune": ("experiments.tune_cli", "tune", "tune the learned predictor offline on a recording (paper Sec. IV)"),
    "refine": ("experiments.refine", "refine",
               "refine the tuned predictor in closed loop within 20-50 percent (paper Sec. IV) on seeds no study uses"),
    "calibrate": ("experiments.calibrate", "calibrate",
                  "calibrate the simulated arm and baseline gains against the paper's baseline row (Table I)"),
    "ideal-loop": ("experiments.ideal_loop", "ideal_loop",
                   "the paper's law on an idealised delayed arm: which medium and high errors a loop whose low gain "
                   "lags as the paper's can give"),
}


def plain_text(text: str) -> str:
    """RST markup out of a docstring line shown on a terminal: ````x```` and ``:mod:`x``` become x."""
    return re.sub(r"(?::[a-z]+:)?`+([^`]+)`+", r"\1", text)


class HelpFormatter(argparse.HelpFormatter):
    """argparse's formatter, plus the default of an option whose help does not say it already: every option's
    help line then tells what it does and what it is when not given."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if (action.option_strings and "default" not in text.lower() and default is not argparse.SUPPRESS
                and default not in (None, False, "", [], ())):
            text += " (default: %(default)s)"
        return text


def _register(sub: argparse._SubParsersAction, name: str, module: str, func: str, help_text: str) -> None:
    parser = sub.add_parser(name, help=help_text, description=help_text, formatter_class=HelpFormatter)
    mod = importlib.import_module(module)
    adder: Callable[[argparse.ArgumentParser], None] | None = getattr(mod, f"add_{func}_arguments", None)
    if adder is not None:
        adder(parser)
    parser.set_defaults(_handler=(module, func))


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="softsmith", description=plain_text(__doc__.splitlines()[0]),
                                     formatter_class=HelpFormatter)
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_module, help_text) in PASSTHROUGH.items():
        sub.add_parser(name, help=help_text, add_help=False)
    for name, (module, func, help_text) in COMMANDS.items():
        if only is None or name == only:
            _register(sub, name, module, func, help_text)
        else:
            sub.add_parser(name, help=help_text)
    return parser


# subcommands with their own argparse ``main(argv)``
PASSTHROUGH: dict[str, tuple[str, str]] = {
    "router": ("deploy.router", "a Python Zenoh router (explicit endpoints, multicast scouting off)"),
}


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in PASSTHROUGH:
        try:
            return int(importlib.import_module(PASSTHROUGH[argv[0]][0]).main(argv[1:]) or 0)
        except SoftsmithError as exc:
            print(f"softsmith {argv[0]}: error: {exc}", file=sys.stderr)
            return 2
    # Register only the chosen subcommand fully (its module import may be heavy).
    chosen = next((a for a in argv if a in COMMANDS), None)
    parser = build_parser(only=chosen)
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
        stream=sys.stderr,
    )
    if not getattr(args, "_handler", None):
        parser.print_help()
        return 2
    module, func = args._handler
    try:
        result = getattr(importlib.import_module(module), func)(args)
    except SoftsmithError as exc:
        print(f"softsmith {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"softsmith {args.command}: interrupted", file=sys.stderr)
        return 130
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
