"""One 60 s in-process closed-loop run (3000 ticks): wall time and ticks per second.

Measured for ldn3 (arm + observer + learned predictor + controller) beside the baseline method (arm +
observer + controller, no predictor) in the same process, after a warm-up run that loads the compiled
kernels; best of 3. Target (issue 3): under 1 s per ldn3 run.
"""

from __future__ import annotations

import time

from core.control.sindy import SindyModel
from core.run.config import load_run_config
from experiments.closed_loop import run_experiment


def _best(config, model, method: str, repeats: int = 3) -> float:
    best = float("inf")
    for seed in range(repeats):
        t0 = time.perf_counter()
        run_experiment(config, method=method, gain="medium", seed=seed, model=model)
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    config = load_run_config()
    model = SindyModel.load(config.model.resolved())
    run_experiment(config, method="ldn3", gain="medium", seed=99, model=model)  # warm-up
    n = int(round(config.protocol.duration_s / config.arm.dt_s))
    rows = [(m, _best(config, model, m)) for m in ("baseline", "ldn3", "hist7")]
    base = rows[0][1]
    print(f"one {config.protocol.duration_s:g} s run ({n} ticks), in process, best of 3:")
    for method, wall in rows:
        print(f"  {method:<9} {wall:6.3f} s   {n / wall:8.0f} ticks/s   {wall / base:5.2f}x the baseline method")
    print("  target: ldn3 under 1 s per run")


if __name__ == "__main__":
    main()
