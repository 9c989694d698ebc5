"""Where the predictor path's time goes: pose published -> command published, cut into its steps.

The predictor path of ``bench/bench_loop.py`` (this process plays the sim in real time; the predictor and the
controller run as subprocesses, peer to peer by default as ``softsmith up`` links them, or ``--mode client``
through the router) with the hop probe loaded into both services (``bench/hop_probe``: their arrival passes,
puts and training steps, timed on the host clock). Per tick, medians and 90th percentiles in microseconds:

1. transit to the predictor: the pose's put here -> the predictor's arrival pass begins (Zenoh, the link, the
   receive thread's wake-up, the GIL);
2. predictor pass: arrival -> its correction put begins (drain the applied command and the pose, decode and
   validate them, the tick-join, the observer, z_k, KRLST inference, the health check, encode);
3. the correction's put;
4. transit to the controller: the put's end -> the controller's arrival pass on the correction begins;
5. controller pass: arrival -> its command put begins (decode, the tick-join, the control law, encode);
6. the command's put; and the total, pose published -> command put done.

Beside them: the controller's own pass on the pose (it runs while the predictor works), how often an arrival
woke the service's main loop, when the predictor's training step ran relative to the correction and to the
command (the training thread and the GIL: a step still running when the command goes out shares the cores
with the hop), and the CPU cost of the pass's parts measured in this process on the same messages
(decode/validate/encode, observer, inference, control law; warm caches, so a floor of what the passes cost in
the services). In real time the tick-join never waits for ``servos/applied``: the pose is answered with the
newest applied command older than it (late ones are counted in the predictor's status, ``applied_late``).

    python -m bench hop [--mode peer|client] [--ticks 1000]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.bench_loop import MODES, WARMUP_TICKS, _service_latency
from common import messages as msg
from core.plant.arm import Arm
from core.run.config import load_run_config
from core.run.parts import load_model, make_controller, make_observer, make_predictor

PROBE = Path(__file__).resolve().parent / "hop_probe"
REPO = PROBE.parents[1]


def _records(folder: Path) -> dict[str, dict]:
    out = {}
    for f in folder.glob("*.json"):
        rec = json.loads(f.read_text())
        for name in ("predictor", "controller"):
            if name in rec["argv"]:
                out[name] = rec
    return out


def _breakdown(pose_ns: list[int], command_ns: np.ndarray, rec: dict[str, dict]) -> dict[str, np.ndarray]:
    """Per tick (after the warm-up) whose command followed its correction, each step in us (module docstring);
    ``command_ns``: each tick's command stamp (taken just before it was encoded; NaN: no command)."""
    pred, ctl = rec["predictor"], rec["controller"]
    pa = np.array([a[0] for a in pred["arrival"]], dtype=np.int64)
    ca = np.array([a[0] for a in ctl["arrival"]], dtype=np.int64)
    ce = np.array([a[1] for a in ctl["arrival"]], dtype=np.int64)
    corr = {int(t0): (t0, t1) for key, t0, t1 in pred["put"] if key.endswith("predictor/correction")}
    corr_starts = np.array(sorted(corr), dtype=np.int64)
    cmds = np.array([(t0, t1) for key, t0, t1 in ctl["put"] if key.endswith("servos/command")], dtype=np.int64)
    learn = np.array(pred["learn"] or [(0, 0)], dtype=np.int64)
    rows = []
    for k in range(WARMUP_TICKS, len(pose_ns) - 1):
        p0, nxt = pose_ns[k], pose_ns[k + 1]
        if not np.isfinite(command_ns[k]):
            continue
        i = np.searchsorted(pa, p0)
        if i >= len(pa) or pa[i] >= nxt:
            continue
        j = np.searchsorted(corr_starts, pa[i])
        if j >= len(corr_starts) or corr_starts[j] >= nxt:
            continue
        c0, c1 = corr[int(corr_starts[j])]
        jc = np.searchsorted(ca, c1)  # the controller's pass on the correction
        jp = np.searchsorted(ca, p0)  # ... and on the pose
        m = np.searchsorted(cmds[:, 0], command_ns[k])  # the put of this tick's command
        if jc >= len(ca) or m >= len(cmds) or cmds[m, 0] >= nxt or cmds[m, 0] < c1:
            continue  # no command, or one sent on a fallback before the correction came
        m0, m1 = cmds[m]
        li = np.searchsorted(learn[:, 0], c0)
        l0, l1 = (learn[li] if li < len(learn) and learn[li, 0] < nxt else (np.nan, np.nan))
        rows.append([pa[i] - p0, c0 - pa[i], c1 - c0, ca[jc] - c1, m0 - ca[jc], m1 - m0, m1 - p0,
                     ce[jp] - ca[jp] if jp < jc else np.nan, l0 - c1, l1 - l0, l0 - m1])
    cols = ["transit to the predictor", "predictor pass", "correction put", "transit to the controller",
            "controller pass", "command put", "total: pose published -> command put",
            "controller pass on the pose (beside 2)", "training start after the correction", "training step",
            "training start - command put end"]
    arr = np.array(rows, dtype=float) / 1e3
    return {name: arr[:, c] for c, name in enumerate(cols)}


def _compute_costs(n: int = 2000) -> dict[str, float]:
    """The CPU cost of the passes' parts in this process (us, median over ``n`` ticks of a closed loop)."""
    config = load_run_config()
    arm = Arm(config.arm, seed=0)
    x = arm.reset()
    u = arm.initial_command_rad
    predictor, observer = make_predictor(config), make_observer(config)
    observer.reset(x)
    controller = make_controller(config, x, model=load_model(config))
    times: dict[str, list[float]] = {}
    clock = time.perf_counter

    def timed(name: str, fn):
        t0 = clock()
        out = fn()
        times.setdefault(name, []).append(clock() - t0)
        return out

    for k in range(n):
        pose_b = msg.encode(msg.Pose.from_vector(k, 0, x))
        applied_b = msg.encode(msg.ServoApplied(max(k - 1, 0), 0, goal_rad=u))
        pose = timed("decode + validate a Pose", lambda b=pose_b: msg.decode(b, msg.Pose))
        applied = timed("decode + validate a ServoApplied", lambda b=applied_b: msg.decode(b, msg.ServoApplied))
        xv = pose.to_vector()
        xdot = timed("observer step", lambda xv=xv: observer.step(xv))
        z, pair = timed("predictor: z_k and the pair (prepare)",
                        lambda k=k, xv=xv, xd=xdot, u=applied.goal_rad: predictor.prepare(k, xv, xd, u))
        pred = timed("predictor: KRLST inference (infer)", lambda k=k, z=z: predictor.infer(k, z))
        timed("predictor: health check (diverged)", lambda p=pred: predictor.diverged(p, max_abs_normalised=50.0))
        corr_b = timed("build + encode a Correction", lambda k=k, p=pred: msg.encode(msg.Correction(
            k, 0, delta_pose=p.correction, variance=p.variance, healthy=True)))
        corr = timed("decode + validate a Correction", lambda b=corr_b: msg.decode(b, msg.Correction))
        out = timed("controller step", lambda k=k, xv=xv, c=corr: controller.step(k, xv, c.delta_pose))
        timed("build + encode a ServoCommand", lambda k=k, o=out: msg.encode(msg.ServoCommand(k, 0,
                                                                                             goal_rad=o.command_rad)))
        if pair is not None:
            timed("KRLST update (training step)", lambda p=pair: predictor.learn(p))
        u = out.command_rad
        x = arm.step(u).pose
    return {name: float(np.median(v[n // 5:]) * 1e6) for name, v in times.items()}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m bench hop", description=__doc__.splitlines()[0])
    parser.add_argument("--mode", choices=MODES, default="peer")
    parser.add_argument("--ticks", type=int, default=1000)
    args = parser.parse_args([] if argv is None else argv)
    with tempfile.TemporaryDirectory() as probe:
        env = {"SOFTSMITH_HOP_PROBE_DIR": probe, "PYTHONPATH": f"{PROBE}:{REPO}"}
        pose_ns: list[int] = []
        published, _received = _service_latency(args.mode, "predictor", args.ticks, env=env, pose_ns_out=pose_ns)
        time.sleep(0.5)  # the services write their records as they exit
        rec = _records(Path(probe))
    command_ns = np.full(len(pose_ns), np.nan)
    command_ns[WARMUP_TICKS:] = np.array(pose_ns[WARMUP_TICKS:], dtype=float) + published * 1e6
    steps = _breakdown(pose_ns, command_ns, rec)
    n = len(next(iter(steps.values())))
    print(f"the predictor path's hop, {args.mode} mode, {n} real-time ticks (us; median, 90th percentile):")
    for name, col in steps.items():
        ok = col[np.isfinite(col)]
        if ok.size:
            print(f"  {name:<40} {np.median(ok):8.1f}  {np.percentile(ok, 90):8.1f}")
    ok = published[np.isfinite(published)]
    print(f"  (pose published -> command published, from the command's stamp: median {np.median(ok) * 1e3:.1f}, "
          f"p99 {np.percentile(ok, 99) * 1e3:.1f})")
    for name in ("predictor", "controller"):
        woke = np.mean([a[2] for a in rec[name]["arrival"]])
        print(f"  {name}: {len(rec[name]['arrival'])} arrival passes, {100 * woke:.0f} % of them woke the main loop")
    train = steps["training start - command put end"]
    train = train[np.isfinite(train)]
    if train.size:
        print(f"  training steps that began before the command went out: {100 * np.mean(train < 0):.0f} %")
    print("the passes' parts, CPU in this process (us, median, warm):")
    for name, us in _compute_costs().items():
        print(f"  {name:<40} {us:8.1f}")


if __name__ == "__main__":
    main()
