"""CLI handlers for the in-process jobs: ``experiment`` (one run) and ``demo`` (every method at one gain)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from experiments.config import GAIN_CHOICES, METHOD_CHOICES, check_choice, load_experiment_config


def _fmt(v: float | None) -> str:
    return "   -  " if v is None else f"{v:6.2f}"


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", action="append", default=[], metavar="FILE",
                        help="TOML file(s) merged over config/default.toml, in order")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides",
                        help="override one config value, e.g. --set predictor.krlst.forgetting=0.998")


def add_experiment_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--method", default="ldn3", help=f"one of {', '.join(METHOD_CHOICES)} (default ldn3)")
    parser.add_argument("--gain", default="medium", help=f"one of {', '.join(GAIN_CHOICES)} (default medium)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--trajectory", default=None, help="spiral_circle (default), figure_eight, lissajous, "
                        "waypoints, hold")
    parser.add_argument("--duration", type=float, default=None, metavar="S", help="run length in s (default 60)")
    add_config_arguments(parser)
    parser.add_argument("--out", default="runs", help="folder for the trace and the figure (default runs/)")
    parser.add_argument("--json", action="store_true", help="print one JSON summary object last")


def _overrides(args: argparse.Namespace) -> list[str]:
    extra = []
    if getattr(args, "trajectory", None):
        extra.append(f"trajectory.name={json.dumps(args.trajectory)}")
    if getattr(args, "duration", None) is not None:
        extra.append(f"protocol.duration_s={float(args.duration)}")
    return [*args.overrides, *extra]


def print_table(rows: list[dict], file=sys.stdout) -> None:
    print("method    gain     track trans  track stable  model trans  model stable  no-pred trans  no-pred stable",
          file=file)
    for r in rows:
        m = r["modelling_rms_mm"] or {"transient": None, "stable": None}
        print(
            f"{r['method']:<9} {r['gain']:<8} {_fmt(r['tracking_rms_mm']['transient'])} mm   "
            f"{_fmt(r['tracking_rms_mm']['stable'])} mm    {_fmt(m['transient'])} mm    {_fmt(m['stable'])} mm     "
            f"{_fmt(r['no_pred_rms_mm']['transient'])} mm      {_fmt(r['no_pred_rms_mm']['stable'])} mm",
            file=file,
        )


def experiment(args: argparse.Namespace) -> int:
    from experiments.closed_loop import run_experiment
    from experiments.plots import plot_run

    check_choice("method", args.method, METHOD_CHOICES)
    check_choice("gain", args.gain, GAIN_CHOICES)
    config = load_experiment_config(args.config, _overrides(args))
    result = run_experiment(config, method=args.method, gain=args.gain, seed=args.seed)
    out = Path(args.out) / f"{args.method}-{args.gain}-seed{args.seed}-{time.strftime('%Y%m%d-%H%M%S')}"
    trace_path = result.trace.save(out / "trace.npz")
    png_path = plot_run(result.trace, out / "run.png")
    summary = result.summary()
    (out / "metrics.json").write_text(json.dumps(summary, indent=2))
    stream = sys.stderr if args.json else sys.stdout
    print_table([summary], file=stream)
    print(f"trace: {trace_path}\nfigure: {png_path}\nwall: {result.wall_s:.2f} s", file=stream)
    if args.json:
        print(json.dumps(summary))
    return 0


def add_demo_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--gain", default="medium")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--duration", type=float, default=None, metavar="S")
    add_config_arguments(parser)
    parser.add_argument("--out", default="runs")


def demo(args: argparse.Namespace) -> int:
    """One run per method at one gain, in process; a table and one comparison figure."""
    from experiments.closed_loop import run_experiment
    from experiments.plots import plot_comparison

    check_choice("gain", args.gain, GAIN_CHOICES)
    config = load_experiment_config(args.config, _overrides(args))
    print(f"softsmith demo: the simulated two-module arm, spiral-then-circle protocol, {args.gain} gain, "
          f"seed {args.seed}, {config.protocol.duration_s:g} s per run, each method in process")
    rows, traces = [], {}
    for method in METHOD_CHOICES:
        result = run_experiment(config, method=method, gain=args.gain, seed=args.seed)
        rows.append(result.summary())
        traces[method] = result.trace
        print(f"  {method:<9} done in {result.wall_s:.2f} s", flush=True)
    print_table(rows)
    out = Path(args.out) / f"demo-{args.gain}-seed{args.seed}-{time.strftime('%Y%m%d-%H%M%S')}"
    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").write_text(json.dumps(rows, indent=2))
    fig = plot_comparison(traces, out / "comparison.png", title=f"{args.gain} gain, seed {args.seed}")
    base = rows[0]["tracking_rms_mm"]["stable"]
    for r in rows[1:]:
        s = r["tracking_rms_mm"]["stable"]
        if base and s is not None:
            print(f"{r['method']}: stable-phase tracking error {s:.2f} mm vs the baseline's {base:.2f} mm "
                  f"({100 * (1 - s / base):+.0f} % reduction)")
    print(f"figure: {fig}")
    return 0
