"""``softsmith identify``: the controller's SINDYc model, from the simulated arm or from a recording.

Without ``--recording`` the simulated arm (``[arm]`` of the config) is excited by a smooth random
multisine around its start command (:func:`experiments.identification.excite_arm`, ``--duration``,
``--amplitude``, ``--seed``); with ``--recording FILE`` (a trace ``.npz`` or an ``.mcap`` of ``softsmith
up``) the recording's measured poses x_k and applied commands u_k are used instead. Both go through the
same fit (:func:`experiments.identification.identify_data`: delay-aligned pysindy STLSQ, the last
``--holdout`` of the rows held out).

Fit quality, on the held-out rows: R^2 of the rate, the one-step pose error
x_{k-1} + dt xdot(x_{k-1}, u_{k-D}) - x_k, and the multi-step error of the model simulated open loop
for ``--window`` seconds from measured starts (``multi_step_error``), next to the error of predicting no
motion over the same windows.

Acceptance (the model file is written only if it passes): the controller's input estimator inverts
W dh/du (W = ``controller.estimator.residual_weights``; rows of weight 0 are not controlled). The
smallest singular value of that weighted Jacobian is computed at every data sample (x_k, u_{k-D}); when
it is below ``--min-singular`` (default: the estimator's ``damping_mu``, below which its damped least
squares inverse barely responds) on more than ``--max-singular-fraction`` (default half) of the samples,
the model is refused with an error naming the weakest state direction, and no file is written. Typical
causes: servos that did not move in the recording, commands that do not belong to the poses, or a
weighted component the cables cannot drive.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from common.config import add_config_arguments
from common.errors import ConfigError, NumericalError
from core.run.config import CONFIG_DIR, load_run_config
from experiments.identification import (
    STATE_NAMES,
    IdentificationParams,
    JacobianCheck,
    MultiStepError,
    excitation_provenance,
    excite_arm,
    identify_data,
    input_jacobian_check,
    multi_step_error,
)

#: --min-singular when the estimator has no damping (method "transpose" or mu = 0), in units of J
FALLBACK_MIN_SINGULAR = 1e-3


def add_identify_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--recording", default=None, metavar="FILE",
                        help="identify from this trace (.npz) or bus recording (.mcap) instead of exciting the sim")
    parser.add_argument("--robot", default="sim0", help="robot namespace in an .mcap recording (default sim0)")
    parser.add_argument("--allow-truncated", action="store_true",
                        help="read the complete chunks of an .mcap file the recorder never closed")
    parser.add_argument("--out", default=str(CONFIG_DIR / "sindyc_model.json"), metavar="FILE",
                        help="the model file, written only when accepted (default config/sindyc_model.json)")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help=f"excitation length (default {IdentificationParams.duration_s:g} s; not with --recording)")
    parser.add_argument("--amplitude", type=float, default=None, metavar="RAD",
                        help=f"excitation amplitude around the start command (default "
                        f"{IdentificationParams.amplitude_rad:g} rad; not with --recording)")
    parser.add_argument("--seed", type=int, default=None,
                        help=f"excitation seed (default {IdentificationParams.seed}; not with --recording)")
    parser.add_argument("--holdout", type=float, default=IdentificationParams.holdout_fraction, metavar="FRACTION",
                        help="last part of the rows held out for the fit figures (default 0.2)")
    parser.add_argument("--window", type=float, default=1.0, metavar="S",
                        help="open-loop window of the multi-step error (default 1 s)")
    parser.add_argument("--min-singular", type=float, default=None, metavar="VALUE",
                        help="threshold on the smallest singular value of W dh/du (default: "
                        "controller.estimator.damping_mu)")
    parser.add_argument("--max-singular-fraction", type=float, default=0.5, metavar="F",
                        help="refuse the model when more than this fraction of samples is below (default 0.5)")
    parser.add_argument("--dry-run", action="store_true", help="report only, write no file")
    add_config_arguments(parser)
    parser.add_argument("--json", action="store_true", help="print one JSON summary object last")


def _fmt_table(idn, multi: MultiStepError | None) -> str:
    ho = idn.holdout
    rows = "held-out" if ho else "training rows"  # with --holdout 0 the windows run over the training rows
    lines = ["| component | R2 xdot train | R2 xdot held-out | one-step RMS held-out | "
             f"{f'open-loop {multi.window_ticks}-tick RMS {rows} (model / no motion)' if multi else ''} |",
             "| --- | ---: | ---: | ---: | ---: |"]
    for i, name in enumerate(STATE_NAMES[: idn.model.n_x]):
        unit, scale = ("mm", 1e3) if i < 3 else ("mrad", 1e3)
        r2_ho = f"{ho.r2_xdot[i]:.3f}" if ho else "-"
        one = f"{ho.rms_one_step[i] * scale:.3f} {unit}" if ho else "-"
        ms = f"{multi.rms[i] * scale:.2f} / {multi.rms_hold[i] * scale:.2f} {unit}" if multi else "-"
        lines.append(f"| {name} | {idn.train.r2_xdot[i]:.3f} | {r2_ho} | {one} | {ms} |")
    return "\n".join(lines)


def _json_floats(values) -> list[float | None] | float | None:
    """Plain floats for JSON, with a non-finite value (a diverged figure) as null: JSON has no Infinity."""
    if np.ndim(values) == 0:
        return float(values) if np.isfinite(values) else None
    return [float(v) if np.isfinite(v) else None for v in np.asarray(values, dtype=float)]


def _summary(idn, multi: MultiStepError | None, check: JacobianCheck, source: str) -> dict:
    ho = idn.holdout
    return {
        "source": source,
        "train_rows": idn.train.n_rows,
        "holdout_rows": ho.n_rows if ho else 0,
        "nonzero_terms": int(np.count_nonzero(idn.model.coefficients)),
        "r2_xdot_train": _json_floats(idn.train.r2_xdot),
        "r2_xdot_holdout": _json_floats(ho.r2_xdot) if ho else None,
        "rms_one_step_holdout": _json_floats(ho.rms_one_step) if ho else None,
        "multi_step": None if multi is None else {
            "window_ticks": multi.window_ticks,
            "windows": multi.n_windows,
            "diverged": multi.diverged,
            "rms": _json_floats(multi.rms),
            "rms_no_motion": _json_floats(multi.rms_hold),
            "xy_rms_mm": _json_floats(multi.xy_rms_mm),
            "xy_rms_no_motion_mm": _json_floats(multi.xy_rms_hold_mm),
        },
        "jacobian": {
            "rows": list(check.rows),
            "threshold": check.threshold,
            "fraction_below": check.fraction_below,
            "max_fraction": check.max_fraction,
            "sigma_min_median": float(np.median(check.sigma_min)),
            "sigma_min_p05": float(np.percentile(check.sigma_min, 5)),
            "accepted": check.accepted,
        },
    }


def identify(args: argparse.Namespace) -> int:
    """The ``softsmith identify`` handler (see the module docstring)."""
    from experiments.recordings import load_recording

    config = load_run_config(args.config, args.overrides)
    excitation = {"duration_s": args.duration, "amplitude_rad": args.amplitude, "seed": args.seed}
    given = {k: v for k, v in excitation.items() if v is not None}
    params = replace(IdentificationParams(), holdout_fraction=args.holdout, **given)
    if not (args.window > 0 and np.isfinite(args.window)):
        raise ConfigError(f"--window must be > 0 s, got {args.window}")
    est = config.controller.estimator
    threshold = args.min_singular
    if threshold is None:
        threshold = est.damping_mu if est.method == "dls" and est.damping_mu > 0 else FALLBACK_MIN_SINGULAR
    stream = sys.stderr if args.json else sys.stdout

    if args.recording:
        if given:
            raise ConfigError(f"--{', --'.join(k.split('_')[0] for k in given)} describe the excitation of the "
                              "simulated arm; with --recording they do not apply")
        path = Path(args.recording)
        rec = load_recording(path, robot=args.robot, config=config, allow_truncated=args.allow_truncated)
        x, u, dt_s, delay_ticks = rec.pose, rec.applied_rad, rec.dt_s, rec.horizon_ticks
        source = f"recording {path}"
        provenance = (f"softsmith identify: recording {path.resolve()} ({x.shape[0]} ticks, {x.shape[0] * dt_s:g} s"
                      f"{', robot ' + args.robot if path.suffix.lower() == '.mcap' else ''})")
    else:
        x, u = excite_arm(config.arm, params)
        dt_s, delay_ticks = config.arm.dt_s, config.predictor.horizon_ticks
        source = f"simulated arm, {params.duration_s:g} s excitation, seed {params.seed}"
        provenance = excitation_provenance(config.arm, params)
    print(f"softsmith identify: {source}: {x.shape[0]} ticks ({x.shape[0] * dt_s:g} s), dt {dt_s:g} s, "
          f"delay {delay_ticks} ticks; fitting (pysindy) ...", file=stream, flush=True)
    idn = identify_data(x, u, dt_s, delay_ticks, params, provenance=provenance)

    window_ticks = max(1, int(round(args.window / dt_s)))
    # held-out intervals end at k >= D + n_train: a window starting at the last training pose predicts only them
    first_start = delay_ticks + idn.train.n_rows - 1 if idn.holdout is not None else delay_ticks - 1
    multi = None
    if x.shape[0] - first_start > window_ticks:
        # windows start every W/5 ticks: overlapping, so a short held-out part still gives a steady figure
        multi = multi_step_error(idn.model, x, u, dt_s=dt_s, delay_ticks=delay_ticks, window_ticks=window_ticks,
                                 first_start=first_start, stride_ticks=max(1, window_ticks // 5))
    check = input_jacobian_check(idn.model, x, u, delay_ticks=delay_ticks, residual_weights=est.residual_weights,
                                 threshold=threshold, max_fraction=args.max_singular_fraction)

    nz = int(np.count_nonzero(idn.model.coefficients))
    print(f"{idn.train.n_rows} training rows, {idn.holdout.n_rows if idn.holdout else 0} held-out rows; "
          f"{nz} of {idn.model.coefficients.size} coefficients nonzero", file=stream)
    print(_fmt_table(idn, multi), file=stream)
    xy = []
    if idn.holdout is not None:
        xy.append(f"one-step {float(np.hypot(*idn.holdout.rms_one_step[:2]) * 1e3):.3f} mm (held-out)")
    if multi is not None:
        div = f", {multi.diverged} of {multi.n_windows} windows diverged (excluded)" if multi.diverged else ""
        xy.append(f"open loop over {multi.window_ticks * dt_s:g} s {multi.xy_rms_mm:.2f} mm (no motion: "
                  f"{multi.xy_rms_hold_mm:.2f} mm), {multi.n_windows} windows{div}")
    else:
        xy.append(f"open loop: the held-out part is shorter than one {args.window:g} s window")
    print(f"XY: {'; '.join(xy)}", file=stream)
    if multi is not None and multi.diverged > multi.n_windows // 2:
        print(f"warning: the model diverges open loop in {multi.diverged} of {multi.n_windows} {args.window:g} s "
              f"windows (overfitted or unstable: a longer, richer excitation helps)", file=stream)
    print(f"input Jacobian: {check.describe()}", file=stream)
    summary = _summary(idn, multi, check, source)
    if not check.accepted:
        raise NumericalError(
            f"refusing the identified model, nothing written: its weighted input Jacobian W dh/du is near singular - "
            f"{check.describe()}. The controller could not drive that direction. Check that the servos moved and "
            f"the commands belong to the poses, set controller.estimator.residual_weights to 0 for components the "
            f"arm cannot move, or lower --min-singular")
    out = Path(args.out)
    if args.dry_run:
        print(f"accepted; --dry-run: {out} not written", file=stream)
    else:
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_name(out.name + ".tmp")
        idn.model.save(tmp)
        os.replace(tmp, out)  # the old model stays whole if anything above failed
        print(f"accepted; model written: {out}", file=stream)
    summary["model_file"] = None if args.dry_run else str(out)
    if args.json:
        print(json.dumps(summary))
    return 0


__all__ = ["add_identify_arguments", "identify", "FALLBACK_MIN_SINGULAR"]
