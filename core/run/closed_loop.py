"""The in-process closed loop: the same pure objects the services use, composed in one process.

One tick k (t_k = k dt), exactly the order the distributed system runs in:

1. x_k = the measured pose (from ``Arm.step`` of the previous tick, or ``Arm.reset`` at k = 0);
2. xdot_hat_k = observer.step(x_k);
3. learned methods: y_hat_k = predictor.step(k, x_k, xdot_hat_k, u_{k-1})  (infer, then learn the pair
   (z_{k-D}, x_k - x_{k-D})); the baseline uses no correction;
4. u_k = controller.step(k, x_k, y_hat_k)   (error on x_p,k = x_k + y_hat_k);
5. the arm applies u_k (clipped to the servo limits) and returns x_{k+1}; u_k enters its delay FIFO and
   first shows in x_{k+D}.

The pose is taken as the tracker message carries it (:func:`common.messages.pose_vector_as_transmitted`); the
parts are built by :mod:`core.run.parts`, as the services build theirs. The trace records row
k after step 4; targets x_{k+D} - x_k are filled at the end from the measured poses.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from common.messages import pose_vector_as_transmitted as as_transmitted
from core.control.sindy import SindyModel
from core.run.config import RunConfig, run_meta, with_run
from core.run.metrics import RunMetrics, run_metrics
from core.run.parts import initial_command_rad, load_model, make_arm, make_controller, make_observer, make_predictor
from core.run.trace import Trace


def _mm(value: float | None) -> str:
    return "   -  " if value is None else f"{value:6.2f}"


def summary_table(rows: list[dict]) -> str:
    """Run summaries (:meth:`RunResult.summary`) as the text table ``experiment``, ``demo`` and ``up`` print:
    tracking, modelling and No-Pred XY RMS errors per phase, mm."""
    lines = ["method    gain     track trans  track stable  model trans  model stable  no-pred trans  no-pred stable"]
    for r in rows:
        m = r["modelling_rms_mm"] or {"transient": None, "stable": None}
        lines.append(
            f"{r['method']:<9} {r['gain']:<8} {_mm(r['tracking_rms_mm']['transient'])} mm   "
            f"{_mm(r['tracking_rms_mm']['stable'])} mm    {_mm(m['transient'])} mm    {_mm(m['stable'])} mm     "
            f"{_mm(r['no_pred_rms_mm']['transient'])} mm      {_mm(r['no_pred_rms_mm']['stable'])} mm")
    return "\n".join(lines)


@dataclass(frozen=True)
class RunResult:
    trace: Trace
    metrics: RunMetrics
    wall_s: float

    def summary(self) -> dict:
        """The ``softsmith experiment --json`` object."""
        meta = self.trace.meta
        return {
            "method": meta["method"],
            "gain": meta["gain"],
            "seed": meta["seed"],
            "trajectory": meta["trajectory"],
            "duration_s": meta["duration_s"],
            **self.metrics.as_dict(),
            "wall_s": round(self.wall_s, 4),
        }


def run_experiment(
    config: RunConfig,
    *,
    seed: int,
    method: str | None = None,
    gain: str | None = None,
    model: SindyModel | None = None,
) -> RunResult:
    """Run one experiment in process and return its trace and the paper's metrics.

    ``method`` and ``gain`` (None: as ``config`` says) set their config keys first (:func:`with_run`)."""
    start = time.perf_counter()
    config = with_run(config, method=method, gain=gain)
    dt_s = config.arm.dt_s
    arm = make_arm(config, seed)
    x = arm.reset()
    x0 = as_transmitted(x)
    observer = make_observer(config, x0)
    controller = make_controller(config, x0, model=model or load_model(config))
    predictor = make_predictor(config)
    meta = run_meta(config, seed)
    tr = Trace.allocate(config.n_ticks, meta)
    true_x = arm.true_pose.copy()
    u_prev = initial_command_rad(config)
    for k in range(config.n_ticks):
        # The pose as the tracker message carries it (rotation vector -> quaternion -> rotation vector),
        # so this loop and the distributed one see bit-identical inputs.
        x = as_transmitted(x)
        xdot = observer.step(x)
        correction = None
        if predictor is not None:
            pred = predictor.step(k, x, xdot, u_prev)
            correction = pred.correction
            tr.correction[k] = pred.correction
            tr.correction_var[k] = pred.variance
        out = controller.step(k, x, correction)
        st = arm.step(out.command_rad)
        tr.t_s[k] = k * dt_s
        tr.reference[k] = out.reference
        tr.pose[k] = x
        tr.true_pose[k] = true_x
        tr.predicted_pose[k] = out.predicted_pose
        tr.command_rad[k] = out.command_rad
        tr.applied_rad[k] = st.applied_rad
        tr.velocity_hat[k] = xdot
        x, true_x, u_prev = st.pose, st.true_pose, st.applied_rad
    tr.fill_targets(config.predictor.horizon_ticks)
    metrics = run_metrics(tr, config.protocol.transient_end_s, learned=predictor is not None)
    return RunResult(tr, metrics, time.perf_counter() - start)
