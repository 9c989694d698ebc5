"""The dataflow of softsmith, declared once: every stream on the bus and every service.

A stream (:class:`Stream`) is one key expression under ``softsmith/<robot>/`` carrying one message type, with
the services that publish it, the services that subscribe to it by name, how its samples are sent (its
:class:`~common.bus.qos.Qos`: ``DATA`` or ``EXPRESS``, as the bus declares its publishers) and whether it is on
the hot path - the tick from the pose x_k to the servo command u_k (``docs/architecture.md``, "One tick"),
where a late sample delays the command. A service (:class:`Service`) is one process on the bus: its
``softsmith`` command, when ``softsmith up`` starts it, and whether it observes everything (the recorder and
the viewer subscribe to ``softsmith/<robot>/**``).

What is derived from this module, each checked against it by ``tests/common/test_dataflow.py``:

- the key expressions and message types of :class:`common.topics.Topics`;
- the router's access control (:func:`deploy.security.access_control`): a stream's publishers are the only
  parties that may put on it, and every service is a party (a certificate CN) owning its liveliness token
  and config queryable;
- the launcher's plan (:meth:`deploy.launcher.plan.Plan.services`: which services ``softsmith up`` starts,
  in this order), the processes it supervises (:data:`deploy.supervision.SUPERVISED`), the device drivers it
  stops first (:data:`deploy.stack.DEVICE_DRIVERS`) and the services whose outage the run's ticks show
  (:data:`deploy.launcher.watch.LOOP_SERVICES`: the hot path's publishers and the router);
- ``docs/dataflow.md``, written by ``python -m common.dataflow --write docs/dataflow.md``.

A service may also own keys outside the robot's namespace (:data:`FOREIGN_KEYS`: the ROS 2 bridge's rmw_zenoh keys
and liveliness tokens); the access control gives them to it alone.

The services' code is checked, not derived: the test builds every service on a bus that records what it
declares and compares its publishers (with their QoS) and subscriptions with :func:`publishes` and
:func:`subscribes`.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from common.bus.qos import DATA, EXPRESS, Qos
from common.errors import ConfigError
from common.messages import (
    MESSAGE_TYPES,
    ArmShape,
    ControllerState,
    Correction,
    Message,
    Pose,
    PredictorStats,
    Reference,
    RunControl,
    ServoApplied,
    ServoCommand,
    ServoState,
    SupervisionEvent,
)


@dataclass(frozen=True)
class Stream:
    """One data stream: ``name`` is the :class:`~common.topics.Topics` attribute, ``key`` the path under
    ``softsmith/<robot>/``; ``subscribers`` are the services that subscribe to it by its key (the observers of
    :attr:`Service.observes_all` receive it besides)."""

    name: str
    key: str
    message: type[Message]
    publishers: tuple[str, ...]
    subscribers: tuple[str, ...]
    what: str
    qos: Qos = DATA
    hot_path: bool = False


#: when ``softsmith up`` starts a service (:attr:`Service.started`): condition -> what it means
STARTED_WHEN: dict[str, str] = {
    "always": "always",
    "sim": "unless `--devices real` (the robot is the arm)",
    "learned": "with a learned method (`--method ldn3/hist3/hist7`: `predictor.enabled`)",
    "viewer": "unless `--no-viz`",
    "external_reference": "with `--external-reference` (or `controller_service.external_reference = true`), "
                          "unless the reference comes from ROS 2 (`--reference-ros2`)",
    "ros2": "with `--ros2` (or `--reference-ros2`)",
    "drivers": "with `--devices pty` (once the sim's devices exist) or `--devices real`, after the others",
}


@dataclass(frozen=True)
class Service:
    """One process on the bus: ``softsmith <command>`` runs it; ``started`` is a key of :data:`STARTED_WHEN`
    (None: ``softsmith up`` does not start it - it is ``up`` itself); ``observes_all``: it subscribes to the
    robot's whole namespace (``softsmith/<robot>/**``)."""

    name: str
    command: str
    what: str
    started: str | None
    observes_all: bool = False


# -- the declaration -------------------------------------------------------------------------------------

#: every service, in the order ``softsmith up`` starts them
SERVICES: tuple[Service, ...] = (
    Service("sim", "sim", "the simulated arm: on the bus, or behind a virtual Aurora and Dynamixel bus "
            "(`--devices pty`), then the tracker and servos services publish its pose and applied goals",
            started="sim"),
    Service("predictor", "predictor", "the learned Smith predictor: y_hat_k ~ x_{k+D} - x_k from the LDN summary "
            "of the commands (KRLST)", started="learned"),
    Service("controller", "controller", "STSMC + input estimator on the predicted pose x_k + y_hat_k",
            started="always"),
    Service("recorder", "recorder", "every message of the robot to MCAP", started="always", observes_all=True),
    Service("viz", "viz", "Rerun: an .rrd file, a running viewer, a served web viewer", started="viewer",
            observes_all=True),
    Service("reference", "reference", "the external reference, from a trajectory, a CSV file or stdin",
            started="external_reference"),
    Service("ros2", "ros2", "the ROS 2 face of the run: its streams as rmw_zenoh topics of the node "
            "/softsmith/<robot>/bridge, and a reference from ROS 2 (`docs/ros2.md`)", started="ros2"),
    Service("tracker", "tracker", "the NDI Aurora driver", started="drivers"),
    Service("servos", "servos", "the Dynamixel bus driver: safety clamp, watchdog", started="drivers"),
    Service("launcher", "up", "`softsmith up`: starts the run, follows it, supervises the others", started=None),
)

#: every stream (the recorder and the viewer receive all of them: :attr:`Service.observes_all`)
STREAMS: tuple[Stream, ...] = (
    Stream("pose", "tracker/pose", Pose, ("tracker", "sim"),
           ("predictor", "controller", "reference", "launcher", "ros2"),
           "the measured pose x_k (the sim's own with `--devices bus`)", hot_path=True),
    Stream("servo_command", "servos/command", ServoCommand, ("controller",), ("sim", "servos", "ros2"),
           "u_k, computed from x_k", qos=EXPRESS, hot_path=True),
    Stream("servo_applied", "servos/applied", ServoApplied, ("sim", "servos"), ("predictor", "controller", "ros2"),
           "the goals written for tick k (after the safety clamp); the predictor joins u_{k-1} with x_k",
           hot_path=True),
    Stream("servo_state", "servos/state", ServoState, ("servos",), (), "servo feedback: positions, torque, fault"),
    Stream("correction", "predictor/correction", Correction, ("predictor",), ("controller", "ros2"),
           "y_hat_k for the pose of tick k", qos=EXPRESS, hot_path=True),
    Stream("predictor_stats", "predictor/stats", PredictorStats, ("predictor",), (),
           "the learner's health: dictionary size, training lag, predictive variance"),
    Stream("controller_state", "controller/state", ControllerState, ("controller",), ("launcher", "ros2"),
           "reference, error, predicted pose and mode of tick k"),
    Stream("reference", "controller/reference", Reference, ("reference", "ros2"), ("controller",),
           "the external reference of tick k (`--external-reference`): `softsmith reference`'s, or a ROS 2 node's "
           "through the bridge"),
    Stream("arm_shape", "sim/shape", ArmShape, ("sim",), (), "the simulated arm's backbone, for the viewer"),
    Stream("run_control", "launcher/run", RunControl, ("launcher", "sim"),
           ("sim", "controller", "tracker", "reference", "launcher", "ros2"),
           "start (the launcher) and stop (the sim, when it has served the run; the launcher with `--devices real`)"),
    Stream("supervision", "launcher/supervision", SupervisionEvent, ("launcher",), (),
           "a service exited, restarted, stopped the run (`softsmith up`)"),
)


#: the keys outside ``softsmith/<robot>/`` a service owns, ``{robot}`` standing for the robot's name: (the keys it
#: puts on and subscribes to, the keys of its liveliness tokens). The ROS 2 bridge's are rmw_zenoh's, in every
#: domain: ``<domain_id>/softsmith/<robot>/...`` and the tokens of its node in the namespace ``/softsmith/<robot>``
#: (``@ros2_lv/<domain_id>/<zid>/<node_id>/<entity_id>/<kind>/<enclave>/%softsmith%<robot>/...``)
FOREIGN_KEYS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "ros2": (("*/softsmith/{robot}/**",), ("@ros2_lv/*/*/*/*/*/*/%softsmith%{robot}/**",)),
}


# -- derived views ---------------------------------------------------------------------------------------


def check(streams: Sequence[Stream], services: Sequence[Service]) -> None:
    """ConfigError unless the declaration holds together: unique names and keys, each message type on one
    stream, every publisher and subscriber a declared service, every stream published, every start condition
    known, every owner of foreign keys a service."""
    names = [s.name for s in services]
    for what, values in (("service", names), ("stream", [s.name for s in streams]),
                         ("stream key", [s.key for s in streams]),
                         ("message type", [s.message.__name__ for s in streams])):
        repeated = sorted({v for v in values if values.count(v) > 1})
        if repeated:
            raise ConfigError(f"dataflow: {what} {', '.join(repeated)} declared twice")
    for s in streams:
        if not s.publishers:
            raise ConfigError(f"dataflow: stream {s.name} has no publisher")
        unknown = sorted(set(s.publishers + s.subscribers) - set(names))
        if unknown:
            raise ConfigError(f"dataflow: stream {s.name} names {', '.join(unknown)}, which are not services; "
                              f"the services: {', '.join(names)}")
        if s.message.__name__ not in MESSAGE_TYPES:
            raise ConfigError(f"dataflow: stream {s.name} carries {s.message.__name__}, not a registered message")
    foreign = sorted(set(FOREIGN_KEYS) - set(names))
    if foreign:
        raise ConfigError(f"dataflow: foreign keys of {', '.join(foreign)}, which are not services")
    for svc in services:
        if svc.started is not None and svc.started not in STARTED_WHEN:
            raise ConfigError(f"dataflow: service {svc.name} is started {svc.started!r}; "
                              f"known: {', '.join(STARTED_WHEN)}")


check(STREAMS, SERVICES)


def stream(name: str) -> Stream:
    """The stream called ``name`` (a :class:`~common.topics.Topics` attribute)."""
    for s in STREAMS:
        if s.name == name:
            return s
    raise ConfigError(f"no stream {name!r}; the streams: {', '.join(s.name for s in STREAMS)}")


def service(name: str) -> Service:
    """The service called ``name``."""
    for s in SERVICES:
        if s.name == name:
            return s
    raise ConfigError(f"no service {name!r}; the services: {', '.join(s.name for s in SERVICES)}")


def service_names() -> tuple[str, ...]:
    """Every service's name: the parties of the access control, each with its own certificate."""
    return tuple(s.name for s in SERVICES)


def publishes(name: str) -> tuple[str, ...]:
    """The streams service ``name`` publishes."""
    return tuple(s.name for s in STREAMS if name in s.publishers)


def subscribes(name: str) -> tuple[str, ...]:
    """The streams service ``name`` subscribes to by their key (an observer of everything subscribes to none)."""
    return tuple(s.name for s in STREAMS if name in s.subscribers)


def stream_publishers() -> dict[str, tuple[str, ...]]:
    """Stream name -> the only services that may publish it (the access control's put rules)."""
    return {s.name: s.publishers for s in STREAMS}


def hot_path_services() -> tuple[str, ...]:
    """The services that publish a stream of the hot path, in :data:`SERVICES` order: while one of them is
    down, ticks go without a command or on a fallback."""
    hot = {p for s in STREAMS if s.hot_path for p in s.publishers}
    return tuple(s.name for s in SERVICES if s.name in hot)


def started_by_up(when: str | None = None) -> tuple[str, ...]:
    """The services ``softsmith up`` may start, in start order; with ``when``, those of that condition only."""
    if when is not None and when not in STARTED_WHEN:
        raise ConfigError(f"no start condition {when!r}; known: {', '.join(STARTED_WHEN)}")
    return tuple(s.name for s in SERVICES if s.started is not None and (when is None or s.started == when))


# -- docs/dataflow.md ------------------------------------------------------------------------------------

DOC_PATH = "docs/dataflow.md"


def _names(names: Sequence[str]) -> str:
    return ", ".join(f"`{n}`" for n in names) or "-"


def markdown() -> str:
    """The text of ``docs/dataflow.md``: the tables of streams and services and the hot path's graph."""
    observers = [s.name for s in SERVICES if s.observes_all]
    lines = [
        "# The dataflow",
        "",
        f"Generated from `common/dataflow.py` by `python -m common.dataflow --write {DOC_PATH}`: change the "
        "declaration there, then run that command (`tests/common/test_dataflow.py` fails while this file differs). The "
        "key expressions (`common.topics`), the router's access control (`deploy.security`), the services "
        "`softsmith up` starts (`deploy.launcher.plan`) and this page are derived from it; the services' code is "
        "checked against it (each declares exactly the publishers, QoS and subscriptions below).",
        "",
        "## Streams",
        "",
        "Every key is under `softsmith/<robot>/`. Only a stream's publishers may put on it in a secured "
        f"deployment (`docs/lab-deployment.md`). Besides the subscribers named, {_names(observers)} receive "
        "every stream (they subscribe to `softsmith/<robot>/**`).",
        "",
        "| stream | key | message | published by | subscribed by | QoS | hot path | what |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for s in STREAMS:
        lines.append(f"| `{s.name}` | `{s.key}` | `{s.message.__name__}` | {_names(s.publishers)} | "
                     f"{_names(s.subscribers)} | {s.qos.name} | {'yes' if s.hot_path else ''} | {s.what} |")
    lines += [
        "",
        "QoS, as `common.bus.zenoh_bus` declares the publisher:",
        "",
        "| QoS | express | priority | congestion control |",
        "| --- | --- | --- | --- |",
    ]
    for q in (DATA, EXPRESS):
        lines.append(f"| {q.name} | {'yes' if q.express else 'no'} | `{q.priority.upper()}` | "
                     f"`{q.congestion_control.upper()}` |")
    lines += [
        "",
        "The hot path is the tick from the pose x_k to the command u_k (`docs/architecture.md`, \"One tick\"): a "
        "late sample there delays the command.",
        "",
        "Each service also owns two keys: `<service>/alive`, its liveliness token (the launcher waits for them; the "
        "controller watches the predictor's), and `<service>/config`, its queryable (a get reads its config and "
        "status). `softsmith replay` publishes a recording's every stream again: it has no place in a secured "
        "deployment.",
        "",
        "Keys outside the robot's namespace (`<robot>` the robot's name), owned by one service:",
        "",
        "| service | puts on and subscribes to | liveliness tokens |",
        "| --- | --- | --- |",
        *[f"| `{name}` | {_names(data)} | {_names(tokens)} |" for name, (data, tokens) in FOREIGN_KEYS.items()],
        "",
        "## Services",
        "",
        "In the order `softsmith up` starts them; the router (`deploy.router`) carries every stream and is "
        "started first.",
        "",
        "| service | command | `softsmith up` starts it | publishes | subscribes to | hot path | what |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    hot = hot_path_services()
    for svc in SERVICES:
        started = STARTED_WHEN[svc.started] if svc.started is not None else "it is `softsmith up`"
        subscribed = "everything" if svc.observes_all else _names(subscribes(svc.name))
        lines.append(f"| `{svc.name}` | `softsmith {svc.command}` | {started} | {_names(publishes(svc.name))} | "
                     f"{subscribed} | {'yes' if svc.name in hot else ''} | {svc.what} |")
    lines += ["", "## The hot path", "", "```mermaid", "flowchart LR"]
    for s in STREAMS:  # the edges between the hot path's services
        if s.hot_path:
            lines += [f"    {p} -->|{s.key}| {sub}" for p in s.publishers for sub in s.subscribers if sub in hot]
    lines += ["```", ""]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m common.dataflow", description=__doc__.splitlines()[0])
    parser.add_argument("--write", metavar="FILE", default=None,
                        help=f"write the dataflow page to FILE (the repository's is {DOC_PATH}); default: print it")
    args = parser.parse_args(argv)
    text = markdown()
    if args.write is None:
        sys.stdout.write(text)
    else:
        Path(args.write).write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
