"""What a run of ``softsmith up`` left in its folder, read back for the end-to-end tests: what each service says it
published (its final status in ``services.json``) and what ``run.mcap`` holds."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

from common import messages as msg
from common.topics import Topics
from services.recorder.mcap_io import read_mcap

#: the robot namespace of ``up`` (its default)
UP_TOPICS = Topics("sim0")
#: streams whose publisher goes on after ``up`` takes its final status: the servos' feedback, until they are stopped
#: (the recording may hold a few more than the status counted, never fewer)
COUNTED_BEFORE_THE_END = (UP_TOPICS.servo_state,)


def services_of(run_dir: Path) -> dict[str, dict]:
    """``services.json`` by service name."""
    return {s["name"]: s for s in json.loads((Path(run_dir) / "services.json").read_text())}


def published(services: dict[str, dict]) -> dict[str, int]:
    """Samples published per key by the publishers' own counters (their final statuses), with the emulated devices
    (``--devices pty``): the tracker's poses, the servos' states and applied goals, the predictor's and the
    controller's streams."""
    t = UP_TOPICS
    tracker, servos = services["tracker"]["status"]["counters"], services["servos"]["status"]["counters"]
    counts = {t.pose: tracker["published"], t.servo_state: servos["states"], t.servo_applied: servos["applied"]}
    for name in ("predictor", "controller"):
        if name in services:
            counts.update(services[name]["status"]["published"])
    return counts


def recorded(run_dir: Path) -> tuple[Counter, list[int], set[int]]:
    """From ``run.mcap`` itself: messages per key, the pose ticks in file order, the ticks that have a command."""
    per_key: Counter = Counter()
    pose_ticks: list[int] = []
    command_ticks: set[int] = set()
    for key, _t, payload in read_mcap(Path(run_dir) / "run.mcap"):
        per_key[key] += 1
        if key == UP_TOPICS.pose:
            pose_ticks.append(msg.decode(payload, msg.Pose).tick)
        elif key == UP_TOPICS.servo_command:
            command_ticks.add(msg.decode(payload, msg.ServoCommand).tick)
    return per_key, pose_ticks, command_ticks


def lost_from_the_recording(run_dir: Path) -> dict[str, int]:
    """Per key, published minus recorded where they differ (empty: none lost, none twice), but for the streams of
    :data:`COUNTED_BEFORE_THE_END`, whose recording may hold more than their count."""
    per_key, _poses, _commands = recorded(run_dir)
    return {k: n - per_key[k] for k, n in published(services_of(run_dir)).items()
            if n != per_key[k] and not (k in COUNTED_BEFORE_THE_END and per_key[k] > n)}
