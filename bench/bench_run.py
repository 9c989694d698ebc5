"""One 60 s in-process closed-loop run (3000 ticks): wall time, ticks per second and us per tick, shipped vs old.

- shipped: the shipped config (compiled controller, Newmark arm at 4 substeps);
- old: the same run with the readable controller (``controller.implementation = "reference"``) and the arm's
  explicit integrator (semi-implicit Euler, 20 substeps) - the two parts the compiled tick makes faster; the
  rest of the tick (observer, features, KRLST, trace) is the same code in both.

For ldn3 (arm + observer + learned predictor + controller), the baseline method (no predictor) and hist7, after
a warm-up run of each that loads the compiled kernels; old and shipped alternate (seeds 0 to 4; the median of
the five is reported, every run printed). Beside the wall time, the process's CPU time of the same runs: on a
machine shared with other jobs the wall time also counts the time the process waited for a core. Target:
ldn3 at most 0.25 s per run, the median of five.

Run: ``python -m bench run``.
"""

from __future__ import annotations

import dataclasses
import statistics
import time

from core.run.closed_loop import run_experiment
from core.run.config import load_run_config
from core.run.parts import load_model

METHODS = ("ldn3", "baseline", "hist7")
REPEATS = 5


def _old(config):
    return dataclasses.replace(
        config,
        controller=dataclasses.replace(config.controller, implementation="reference"),
        arm=dataclasses.replace(config.arm, integrator="semi_implicit_euler", substeps=20),
    )


def main() -> None:
    shipped = load_run_config()
    variants = {"shipped": shipped, "old": _old(shipped)}
    model = load_model(shipped)
    for config in variants.values():
        for method in METHODS:
            run_experiment(config, method=method, gain="medium", seed=99, model=model)  # warm-up
    n = shipped.n_ticks
    walls: dict[tuple[str, str], list[float]] = {}
    cpus: dict[tuple[str, str], list[float]] = {}
    for method in METHODS:
        for seed in range(REPEATS):
            for name, config in variants.items():
                t0, c0 = time.perf_counter(), time.process_time()
                run_experiment(config, method=method, gain="medium", seed=seed, model=model)
                walls.setdefault((method, name), []).append(time.perf_counter() - t0)
                cpus.setdefault((method, name), []).append(time.process_time() - c0)
    print(f"one {shipped.protocol.duration_s:g} s run ({n} ticks), in process, medium gain, median of {REPEATS} "
          "(all runs: s)")
    for method in METHODS:
        med = {name: statistics.median(walls[(method, name)]) for name in variants}
        cpu = {name: statistics.median(cpus[(method, name)]) for name in variants}
        for name in variants:
            runs = ", ".join(f"{w:.3f}" for w in walls[(method, name)])
            print(f"  {method:<9} {name:<8} {med[name]:6.3f} s  {n / med[name]:6.0f} ticks/s  "
                  f"{1e6 * med[name] / n:6.1f} us/tick  (wall: {runs}; CPU median {cpu[name]:.3f} s)")
        print(f"  {method:<9} ratio    old / shipped {med['old'] / med['shipped']:.2f}x wall, "
              f"{cpu['old'] / cpu['shipped']:.2f}x CPU")
    ldn3 = statistics.median(walls[("ldn3", "shipped")])
    print(f"  target: ldn3 at most 0.25 s per run, median of {REPEATS} -> {'met' if ldn3 <= 0.25 else 'NOT met'} "
          f"({ldn3:.3f} s)")


if __name__ == "__main__":
    main()
