"""Per-tick cost of the controller's parts, with baselines measured in the same run.

Run: ``.venv/bin/python bench/bench_controller.py``. Prints microseconds per call and ratios:

- ``SindyModel.f_h_jacobian`` (f + h + J, inputs checked) vs the naive route (build the 91-term
  library row for one sample and multiply by Xi, which gives only f + h, no Jacobian);
- ``Controller.step`` (trajectory sample + STSMC + estimator), as a fraction of the 20 ms tick.
"""

from __future__ import annotations

import timeit

import numpy as np

from core.control.controller import Controller, ControllerParams
from core.control.sindy import SindyModel
from core.control.trajectories import TrajectoryParams, make_trajectory


def per_call_us(fn, number: int) -> float:
    return min(timeit.repeat(fn, number=number, repeat=5)) / number * 1e6


def main() -> None:
    rng = np.random.default_rng(0)
    model = SindyModel(
        rng.normal(size=(6, 91)) * 0.01,
        x_ref=rng.normal(size=6) * 0.1,
        x_scale=np.full(6, 0.05),
        u_ref=np.zeros(6),
        u_scale=np.full(6, 0.5),
    )
    x, u = rng.normal(size=6) * 0.05, rng.normal(size=6) * 0.3
    n = 20000
    fast = per_call_us(lambda: model.f_h_jacobian(x, u), n)
    naive = per_call_us(lambda: model.library(x[None, :], u[None, :])[0] @ model.coefficients.T, n)
    print(f"SindyModel.f_h_jacobian      {fast:8.2f} us/call   (f + h + J)")
    print(f"naive library row @ Xi^T     {naive:8.2f} us/call   (f + h only)")
    print(f"ratio fast / naive           {fast / naive:8.2f}")

    traj = make_trajectory(TrajectoryParams(), np.array([0.0, 0.0, -0.3, 0.0, 0.0, 0.0]))
    ctrl = Controller(model, ControllerParams(), traj, dt_s=0.02, lower_rad=-np.ones(6), upper_rad=np.ones(6))
    ctrl.reset(np.zeros(6))
    k = [0]

    def tick() -> None:
        ctrl.step(k[0], x, None)
        k[0] += 1

    step = per_call_us(tick, 5000)
    print(f"Controller.step              {step:8.2f} us/call")
    print(f"ratio step / f_h_jacobian    {step / fast:8.2f}")
    print(f"share of the 20 ms tick      {step / 20000.0:8.4f}")


if __name__ == "__main__":
    main()
