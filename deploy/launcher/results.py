"""What a run of ``softsmith up`` leaves and prints: the trace rebuilt from the recording, whether the run
finished (:func:`run_completeness`), ``metrics.json``, ``services.json`` (:func:`write_services`), the table
beside the in-process baseline and the summary line (:func:`report`).

Gaps. A real-time run is measured through its gaps: the ticks without a pose, a command or a controller state
are unmeasured - left out of the errors, counted and listed as tick ranges in ``run.gaps``
(:func:`core.run.bus_trace.gaps_of`) and named in the summary line. What the recording itself holds is in
``recording`` (:func:`recording_account`): per stream the samples recovered from the publishers' caches after
an outage, those that could not be (each gap with the ticks it falls between), and what a failing disk kept
from the file. The run is not complete - ``run.complete`` false, the reason named, the errors of the measured
ticks kept - when the recording is not all on disk, or lost samples of the streams the trace is made of (pose,
command, controller state) that could not be recovered; a gap of the loop itself (a router restart's ticks
without a command, a tracker unplugged for a while) is counted and reported, not a reason."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

from common import messages as msg
from common.errors import RecordingError
from common.topics import Topics
from core.run.bus_trace import metrics_of, trace_from_messages
from core.run.closed_loop import summary_table
from core.run.config import gain_of, method_of, run_meta
from deploy.launcher.arguments import Request
from deploy.launcher.plan import recording_part
from deploy.launcher.session import Session
from deploy.launcher.watch import ticks_without_command
from deploy.supervision import RunStopped, Supervisor
from services.recorder.mcap_io import read_mcap

#: ``up``'s exit status when the run ran but did not finish (metrics.json says why); 2 is a start-up error
EXIT_INCOMPLETE = 3
#: the services whose ``published`` counters cover every stream the recorder should have
PUBLISHING_SERVICES = ("sim", "predictor", "controller")
#: the streams the trace is rebuilt from: a sample of these lost from the recording leaves a false gap
TRACE_STREAMS = ("pose", "servo_command", "controller_state")
#: the gap ranges the summary line names (all are in metrics.json)
SUMMARY_RANGES = 3


def report(request: Request, session: Session, wall_s: float) -> int:
    """Rebuild the trace from the run's recording, write ``trace.npz`` and ``metrics.json``, print the table
    (with the in-process baseline on ``--compare-baseline``), the summary line and, on ``--json``, the summary
    object. Returns ``up``'s exit status: 0, or :data:`EXIT_INCOMPLETE` when the run did not finish."""
    args, config, supervisor, topics = request.args, request.stack.run, session.supervisor, session.topics
    run_dir, statuses, stopped, out = session.plan.run_dir, session.statuses, session.stopped, session.out
    method, gain = method_of(config), gain_of(config)
    dt_s, n_ticks = config.arm.dt_s, config.n_ticks
    meta = {**run_meta(config, args.seed), "clock": "lockstep" if args.lockstep else "real time"}
    meta["devices"] = request.devices
    meta["security"] = "tls+acl" if request.secure else "none"
    recorder = supervisor.services.get("recorder")
    recorded = recorded_messages(run_dir, len(recorder.children) if recorder is not None else 0)
    first_frame = run_first_frame(recorded, topics) if request.real else 0
    trace, trace_error = None, ""
    try:
        trace = trace_from_messages(run_items(recorded, topics, n_ticks, first_frame), topics=topics, meta=meta,
                                    horizon_ticks=config.predictor.horizon_ticks, dt_s=dt_s,
                                    allow_gaps=not args.lockstep,
                                    max_ticks=n_ticks)
        trace.save(run_dir / "trace.npz")
    except RecordingError as exc:
        trace_error = str(exc)
    if trace is not None:  # what the recording says of each outage's ticks (the launcher may have been cut off)
        for outage, start, end in session.watch.outage_ticks():
            outage.ticks_without_command = ticks_without_command(trace.meta["gaps"]["ranges"], start, end)
    tracker_timeout_s = request.stack.tables["controller_service"].tracker_timeout_s
    recording = recording_account(statuses.get("recorder", {}), topics)
    run = run_completeness(
        planned_ticks=n_ticks, pose_clock_ticks=pose_clock_ticks(recorded, topics, first_frame),
        measured_ticks=len(trace or ()), stop_received=session.stop_received, stopped=stopped,
        end_slack_ticks=0 if args.lockstep else round(tracker_timeout_s / dt_s),
        trace_error=trace_error, tracker_status=statuses.get("tracker"), recording=recording,
        gaps=trace.meta["gaps"] if trace is not None else None)
    sim_status = statuses.get("sim", {})
    protocol_s = session.protocol_s
    summary: dict[str, Any] = {
        "method": method, "gain": gain, "seed": args.seed, "trajectory": config.trajectory.name,
        "duration_s": config.protocol.duration_s,
        **(metrics_of(trace).as_dict() if trace is not None else
           {"tracking_rms_mm": None, "modelling_rms_mm": None, "no_pred_rms_mm": None}),
        "wall_s": round(wall_s, 3),
        "run": run,
        "recording": recording,
        "supervision": {
            "restarts": supervisor.restarts(),
            "outages": [o.record(time.monotonic(), supervisor.t0_s) for o in supervisor.outages()],
            "fallback_ticks": sum(o.fallback_ticks or 0 for o in supervisor.outages()),
            "stopped_by": None if stopped is None else {"service": stopped.service, "reason": stopped.reason},
            "safe_stop": session.safe_stop or None,
        },
        "realtime": {
            "clock": meta["clock"],
            "devices": meta["devices"],
            "security": meta["security"],
            "ticks": len(trace or ()),
            "protocol_wall_s": round(protocol_s, 3),
            "ticks_per_s": round(len(trace or ()) / protocol_s, 1) if protocol_s > 0 and trace else None,
            "late_commands": sim_status.get("late_commands"),
            "loop_latency_ms": trace.meta["loop_latency_ms"] if trace else None,
            "unanswered_ticks": trace.meta["unanswered_ticks"] if trace else None,
            "correction_modes": trace.meta["modes"] if trace else None,
            "recorded_messages": statuses.get("recorder", {}).get("messages"),
        },
        "run_dir": str(run_dir),
    }
    rows = [summary] if trace is not None else []
    if args.compare_baseline and method != "baseline" and trace is not None:
        from core.run.closed_loop import run_experiment

        base = run_experiment(config, method="baseline", seed=args.seed).summary()
        summary["baseline_in_process"] = base
        rows.insert(0, base)
    (run_dir / "metrics.json").write_text(json.dumps(summary, indent=2))
    if rows:
        print(summary_table(rows), file=out)
    if len(rows) == 2:
        for phase in ("transient", "stable"):
            b, m = rows[0]["tracking_rms_mm"][phase], rows[1]["tracking_rms_mm"][phase]
            if b and m is not None:
                print(f"{phase:>9}: {method} (distributed) {m:.2f} mm vs baseline (in process) {b:.2f} mm: "
                      f"{100 * (1 - m / b):+.0f} % error reduction", file=out)
    print(summary_line(summary), file=out)
    if args.json:
        print(json.dumps(summary))
    return 0 if run["complete"] else EXIT_INCOMPLETE


def summary_line(summary: dict[str, Any]) -> str:
    """The last line ``up`` prints: where the run is, whether it finished (and why not), what it cost."""
    run, rt, sup = summary["run"], summary["realtime"], summary["supervision"]
    ticks = f"{run['measured_ticks']} of {run['planned_ticks']} ticks"
    if run["lost_ticks"]:
        ticks += f", {run['lost_ticks']} without a pose"
    if run.get("gaps") and run["gaps"]["unmeasured_ticks"]:
        ticks += f", {describe_gaps(run['gaps'])}"
    recovered = sum(summary.get("recording", {}).get("recovered", {}).values())
    unrecovered = sum(summary.get("recording", {}).get("unrecovered", {}).values())
    if recovered or unrecovered:
        ticks += f"; recording: {recovered} samples recovered, {unrecovered} lost"
    state = "complete" if run["complete"] else f"INCOMPLETE: {run['reason']}"
    restarts = {n: k for n, k in sup["restarts"].items() if k}
    extra = ""
    if restarts:
        extra = (f"; restarts: {', '.join(f'{n} {k}' for n, k in restarts.items())}, "
                 f"{sup['fallback_ticks']} ticks on a fallback")
    return (f"run folder: {summary['run_dir']}  ({rt['clock']}, {ticks}, {state}{extra}; late commands: "
            f"{rt['late_commands']}, corrections: {rt['correction_modes']})")


def describe_gaps(gaps: dict[str, Any], limit: int = SUMMARY_RANGES) -> str:
    """``gaps`` (:func:`core.run.bus_trace.gaps_of`) in words: how many ticks are unmeasured, and where."""
    ranges = gaps["ranges"]
    where = ", ".join(f"{a}-{b}: no {kinds.replace(',', '/')}" if a != b else f"{a}: no {kinds.replace(',', '/')}"
                      for a, b, kinds in ranges[:limit])
    more = f", {len(ranges) - limit} more ranges" if len(ranges) > limit else ""
    return f"{gaps['unmeasured_ticks']} unmeasured (ticks {where}{more})"


def recording_account(recorder_status: dict[str, Any], topics: Topics) -> dict[str, Any]:
    """What the recording holds, by stream name, from the recorder's final status: ``recovered`` and
    ``unrecovered`` samples per stream, the ``gaps`` (each: stream, samples, the ticks it falls between),
    ``write_error`` and ``unwritten`` (what a failing disk kept from the file). Keys that are not streams
    keep their key."""
    names = {key: name for name, key in topics.streams().items()}
    recovery = recorder_status.get("recovery", {})

    def by_name(counts: dict[str, int]) -> dict[str, int]:
        return {names.get(k, k): n for k, n in counts.items()}

    return {
        "messages": recorder_status.get("messages"),
        "recovered": by_name(recovery.get("recovered", {})),
        "unrecovered": by_name(recovery.get("unrecovered", {})),
        "gaps": [{**g, "key": names.get(g["key"], g["key"])} for g in recovery.get("gaps", [])],
        "write_error": recorder_status.get("write_error", ""),
        "unwritten": by_name(recorder_status.get("unwritten", {})),
    }


def recording_loss(recording: dict[str, Any] | None) -> str:
    """Why the recording does not hold the run ("" when it does): a disk that failed, or samples of the trace's
    streams that were lost and could not be recovered."""
    if not recording:
        return ""
    if recording.get("write_error"):
        unwritten = sum(recording.get("unwritten", {}).values())
        return f"the recording is not all on disk ({recording['write_error']}): {unwritten} messages not written"
    lost = {s: n for s, n in recording.get("unrecovered", {}).items() if s in TRACE_STREAMS and n}
    if not lost:
        return ""
    where = "; ".join(f"{g['key']}: {g['samples']} between ticks {g['after_tick']} and {g['before_tick']}"
                      for g in recording.get("gaps", []) if g["key"] in lost)
    return (f"the recording lost {sum(lost.values())} samples that could not be recovered "
            f"({', '.join(f'{s} {n}' for s, n in lost.items())}{': ' + where if where else ''})")


def run_completeness(*, planned_ticks: int, pose_clock_ticks: list[int], measured_ticks: int, stop_received: bool,
                     stopped: RunStopped | None, end_slack_ticks: int, trace_error: str = "",
                     tracker_status: dict[str, Any] | None = None, recording: dict[str, Any] | None = None,
                     gaps: dict[str, Any] | None = None) -> dict[str, Any]:
    """Whether a run finished (:mod:`deploy.launcher`, "A run that did not finish says so"). ``pose_clock_ticks``:
    the run-clock tick of every pose recorded; ``end_slack_ticks``: how far before the end the pose stream
    may end (the controller's tracker timeout: a shorter silence is not a stale tracker); ``recording``: the
    :func:`recording_account` (a recording that lost what the trace needs is a reason); ``gaps``: the trace's
    unmeasured ticks, kept in the result (counted, not a reason)."""
    covered = sorted({t for t in pose_clock_ticks if 0 <= t < planned_ticks})
    last = covered[-1] if covered else -1
    reasons = []  # the first cause; what follows from it (no poses after a stop, no trace) is not repeated
    loss = recording_loss(recording)
    if stopped is not None:
        reasons.append(f"stopped: {stopped.reason}")
    elif not stop_received:
        reasons.append("the run's stop never came")
    elif loss:
        reasons.append(loss)  # the pose stream of the recording ending early, or its holes, follow from it
    elif last < planned_ticks - 1 - end_slack_ticks:
        where = f"the pose stream ended at tick {last} of {planned_ticks}"
        if tracker_status:
            where += (f" (tracker: {'connected' if tracker_status.get('connected') else 'device not open'}"
                      f"{', ' + tracker_status['fault'] if tracker_status.get('fault') else ''}, "
                      f"down {tracker_status.get('down_s', 0):.1f} s)")
        reasons.append(where)
    if trace_error and not reasons:
        reasons.append(f"no trace: {trace_error}")
    return {"complete": not reasons, "planned_ticks": planned_ticks, "measured_ticks": measured_ticks,
            "pose_ticks": len(covered), "lost_ticks": planned_ticks - len(covered),
            "first_pose_tick": covered[0] if covered else -1, "last_pose_tick": last, "reason": "; ".join(reasons),
            "gaps": gaps}


def run_first_frame(recorded: list[tuple[str, int, bytes]], topics: Topics) -> int:
    """The tracker frame of the run's first pose (tick 0), the run clock's zero with ``--devices real``: a real
    tracker's frames count from its own start, not from the run's (0 when there is none)."""
    counter = msg.DecodeCounter()
    for key, _t, payload in recorded:
        if key == topics.pose:
            m = counter.decode(payload, msg.Pose)
            if m is not None and m.tick == 0 and m.frame >= 0:
                return m.frame
    return 0


def pose_clock_ticks(recorded: list[tuple[str, int, bytes]], topics: Topics, first_frame: int = 0) -> list[int]:
    """The run-clock tick of every pose recorded (its frame counted from the run's first, else its tick)."""
    counter = msg.DecodeCounter()
    ticks = []
    for key, _t, payload in recorded:
        if key == topics.pose:
            m = counter.decode(payload, msg.Pose)
            if m is not None:
                ticks.append(m.frame - first_frame if m.frame >= 0 else m.tick)
    return ticks


def run_items(recorded: list[tuple[str, int, bytes]], topics: Topics, n_ticks: int, first_frame: int = 0):
    """``(key, payload)`` of the recording without the poses measured after the run's last tick: the
    emulated tracker reports x_n before it hears the stop, and after an outage its tick (a count of poses)
    is below the run's length although the frame is past it."""
    counter = msg.DecodeCounter()
    for key, _t, payload in recorded:
        if key == topics.pose:
            m = counter.decode(payload, msg.Pose)
            if m is not None and m.frame - first_frame >= n_ticks:
                continue
        yield key, payload


def recorded_messages(run_dir: Path, parts: int) -> list[tuple[str, int, bytes]]:
    """Every message of every recorder process of the run, in order (a killed recorder's file is read up to
    where it was cut)."""
    items: list[tuple[str, int, bytes]] = []
    for n in range(parts):
        path = recording_part(run_dir, n)
        if path.exists():
            items += list(read_mcap(path, allow_truncated=True))
    return items


def write_services(run_dir: Path, supervisor: Supervisor, statuses: dict[str, dict[str, Any]]) -> None:
    """``services.json`` (see :mod:`deploy.launcher`), replaced atomically: a reader never sees half a file."""
    path = run_dir / "services.json"
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(supervisor.records(statuses), indent=2))
    os.replace(tmp, path)


def message_counts(run_dir: Path) -> tuple[dict[str, int], dict[str, int], dict[str, dict[str, Any]]]:
    """From a finished run's ``services.json`` (the sim on the bus, ``--devices bus``): messages published
    per key (the sim's, predictor's and controller's counters summed), recorded per key (the recorder's),
    and every service's final status."""
    services = json.loads((Path(run_dir) / "services.json").read_text())
    status = {s["name"]: s["status"] for s in services}
    published: dict[str, int] = {}
    for name in PUBLISHING_SERVICES:
        for key, n in status[name]["published"].items():
            published[key] = published.get(key, 0) + n
    return published, status["recorder"]["per_key"], status
