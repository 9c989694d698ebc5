"""Speed of the simulated arm: Arm.step over 3000 ticks (one 60 s run at 50 Hz).

Baseline, measured in the same run: the *same* code with numba disabled (``NUMBA_DISABLE_JIT=1``,
pure-Python substeps) in a subprocess, for a few ticks, extrapolated linearly to 3000 ticks (every
tick does the same work: ``substeps`` substeps). The child also returns its last pose so the two
paths are checked to compute the same thing. Compilation is excluded (the arm is warmed up first).

Run: ``.venv/bin/python bench/bench_arm.py [--ticks 3000] [--baseline-ticks 3]``
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

import numpy as np


def _commands(n: int) -> np.ndarray:
    """A smooth excitation inside the servo limits (cables go taut and slack)."""
    t = np.arange(n)[:, None] * 0.02
    phase = np.arange(6)[None, :] * 1.1
    return 2.5 + 1.5 * np.sin(2 * np.pi * 0.4 * t + phase)


def _run(ticks: int) -> tuple[float, np.ndarray]:
    from core.plant.arm import Arm

    arm = Arm(seed=0)
    u = _commands(ticks)
    start = time.perf_counter()
    for k in range(ticks):
        out = arm.step(u[k])
    return time.perf_counter() - start, out.true_pose


def _interpreted_child(ticks: int) -> None:
    seconds, pose = _run(ticks)
    print(json.dumps({"seconds": seconds, "ticks": ticks, "pose": pose.tolist()}))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=3000)
    parser.add_argument("--baseline-ticks", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--interpreted-child", type=int, default=0, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.interpreted_child:
        _interpreted_child(args.interpreted_child)
        return

    from core.plant.arm import Arm, ArmParams

    _run(10)  # warm-up: load (or compile) the numba kernels
    times = [_run(args.ticks)[0] for _ in range(args.repeats)]
    jit_s = statistics.median(times)
    _, pose_short = _run(args.baseline_ticks)

    env = dict(os.environ, NUMBA_DISABLE_JIT="1")
    child = subprocess.run([sys.executable, __file__, "--interpreted-child", str(args.baseline_ticks)],
                           env=env, capture_output=True, text=True, check=True)
    res = json.loads(child.stdout.strip().splitlines()[-1])
    base_per_tick = res["seconds"] / res["ticks"]
    base_s = base_per_tick * args.ticks
    diff = float(np.max(np.abs(np.array(res["pose"]) - pose_short)))

    p = ArmParams()
    print(f"Arm.step, {args.ticks} ticks ({args.ticks * p.dt_s:.0f} s simulated, {p.substeps} substeps/tick):")
    print(f"  numba:        {jit_s:.3f} s (median of {args.repeats}: "
          f"{', '.join(f'{t:.3f}' for t in times)}) = {args.ticks / jit_s:,.0f} ticks/s, "
          f"{1e6 * jit_s / (args.ticks * p.substeps):.2f} us/substep, real-time factor "
          f"{args.ticks * p.dt_s / jit_s:.0f}x")
    print(f"  baseline:     pure Python (same code, NUMBA_DISABLE_JIT=1), {res['ticks']} ticks measured "
          f"({1e3 * base_per_tick:.1f} ms/tick), extrapolated {base_s:.1f} s = {1 / base_per_tick:,.1f} ticks/s")
    print(f"  ratio:        {base_s / jit_s:,.0f}x faster than the baseline")
    print(f"  target:       < 0.3 s per 3000 ticks -> {'met' if jit_s * 3000 / args.ticks < 0.3 else 'NOT met'}")
    print(f"  same result:  max |pose difference| after {res['ticks']} ticks = {diff:.2e}")
    del Arm


if __name__ == "__main__":
    main()
