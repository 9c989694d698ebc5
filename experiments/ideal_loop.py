"""The paper's control law on an idealised arm: which baseline rows can a delay-limited loop give at all?

The paper's account of its gains (Section V-B): the low gain is conservative and its error is lag,
a round path behind the reference (21.6 mm in the stable phase, ~26 degrees behind); medium and high are 2x and
3x k1; and the 0.14 s delay is what makes the high gain oscillate about the circle (27.6 mm). This module asks
whether that account is possible for the paper's law, independently of the simulated arm's details, by running
the law on the simplest arm that has a delay and nothing else to blame - and the next-simplest ones.

The loop, per planar axis (x and y independent), tick k (dt = ``arm.dt_s``), with the project's timing
convention (the command sent at tick j first changes the pose of tick j + D)::

    r_k, r_dot_k = the reference (the config's trajectory, by default the paper's spiral and circle)
    e_k   = x_k + n_k - r_k                                  (n: tracker noise, std ``noise_m``)
    v_k   = r_dot_k - v_SMC(e_k)                             (super-twisting, core.control.stsmc; k1 the gain)
    u_k   = u_{k-1} + dt Gamma (v_k - u_{k-1})               (the input estimator on an exact, linear model:
                                                              a first-order lag 1 / Gamma on the rate command)
    s'(t) = g u_{k+1-D}   on [t_k, t_{k+1})                  (the servos' goal; g = the rate the arm realises per
                                                              unit the model expects: g < 1, the model over-rates it)
    a_k   = a_{k-1} + (1 - exp(-dt / tau)) (s_k - a_{k-1})   (the servos' position loop, ``servo_tau_s``: a first-
                                                              order lag, exact for a goal held over the tick; 0: none)
    y     = play(a)                                          (dead zone of total width ``play_m``, tip metres)
    x     = y, or x'' = w_n^2 (y - x) - 2 zeta w_n x'         (the first bending mode, ``mode_hz`` > 0; stepped
                                                              exactly over a tick with y held at the mean of its
                                                              values at the tick's ends)

D is the arm's dead time (``arm.dead_time_ticks``: transport + tracker latency) and tau its servo loop, the
config's lag chain. With g = 1, tau = 0, no play and no mode this is an integrator behind a D-tick dead time, and an
exact model: the Smith-predictor setting of the paper, with the delay the only thing between the law and the arm.

:func:`bound` then fits, for each estimator lag Gamma and input ratio g, the k1 whose 1x stable-phase error is
the paper's low-gain cell (the low gain *is* lag), and runs 2x and 3x that k1 with the dead time D and with it
cut to one tick (the servo lag stays: it is the servo's, not the delay). The stable error is split
(:func:`core.run.metrics.decompose_circle`) into its lag and its oscillation
about the lagging circle. ``--arm`` puts the same question to the simulated arm itself (:class:`ArmLoop`: the
config's arm with its lag chain, controller and model, with Gamma and k1 set per run; the cut column
``ArmParams.lag_cut``). Findings and the commands:
docs/calibration.md.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from common.config import check_count, check_positive
from common.errors import ConfigError
from core.control.stsmc import DISCRETISATIONS, STSMCParams, SuperTwisting
from core.control.trajectories import TrajectoryParams, make_trajectory
from core.run.config import RunConfig
from core.run.metrics import CircleDecomposition, decompose_circle

#: k1 below this is "no feedback" in :func:`fit_k1` (STSMCParams wants it positive)
K1_MIN = 1e-4
K1_MAX = 50.0
#: the shipped run config: where an ideal loop's settings that mirror a config key take their defaults
_RUN = RunConfig()
#: the keys ideal-loop sets itself in every run (k1 fitted, Gamma the --gammas grid, k1 x 1 / 2 / 3 as k1 itself),
#: and with --arm the method: a config or --set that gives one is refused (its value would not take effect)
SET_BY_IDEAL_LOOP = ("controller.stsmc.k1", "controller.estimator.gamma", "controller.gain_factor_k1")


@dataclass(frozen=True)
class IdealLoop:
    """One idealised loop (see the module doc); units SI, the play and the noise in tip metres. The settings that
    mirror a config key (the delay, k2, the integral limit, the discretisation, the noise, the tick, the protocol,
    the trajectory) default to the shipped config's."""

    gamma_per_s: float = 2.0
    input_ratio: float = 1.0
    delay_ticks: int = _RUN.arm.dead_time_ticks
    servo_tau_s: float = _RUN.arm.servo_tau_s
    k2: float = _RUN.controller.stsmc.k2[0]
    integral_limit: float = _RUN.controller.stsmc.integral_limit[0]
    discretisation: str = _RUN.controller.stsmc.discretisation
    mode_hz: float = 0.0
    damping_ratio: float = 0.1
    play_m: float = 0.0
    noise_m: float = _RUN.arm.tracker_noise_position_m
    dt_s: float = _RUN.arm.dt_s
    duration_s: float = _RUN.protocol.duration_s
    transient_end_s: float = _RUN.protocol.transient_end_s
    trajectory: TrajectoryParams = _RUN.trajectory

    def __post_init__(self) -> None:
        check_positive("ideal_loop", self, ("gamma_per_s", "input_ratio", "k2", "integral_limit", "dt_s", "duration_s",
                                            "transient_end_s"))
        check_positive("ideal_loop", self, ("mode_hz", "damping_ratio", "play_m", "noise_m", "servo_tau_s"),
                       allow_zero=True)
        check_count("ideal_loop", self, ("delay_ticks",))
        if self.discretisation not in DISCRETISATIONS:
            raise ConfigError(f"ideal loop: discretisation {self.discretisation!r} unknown; valid: "
                              f"{', '.join(DISCRETISATIONS)}")
        if self.gamma_per_s * self.dt_s >= 2.0:
            raise ConfigError(f"ideal loop: gamma_per_s x dt_s = {self.gamma_per_s * self.dt_s:g} >= 2 makes the "
                              "estimator's Euler step unstable")
        if self.mode_hz >= 0.5 / self.dt_s:
            raise ConfigError(f"ideal loop: mode_hz {self.mode_hz:g} is above the tick's Nyquist frequency")

    def decomposition(self, k1: float, seed: int) -> CircleDecomposition:
        """The stable phase's lag / oscillation split of one run with gain k1."""
        return stable_decomposition(self, *run_loop(self, k1, seed))

    def cut(self) -> IdealLoop:
        """The same loop with its dead time cut to one tick."""
        return replace(self, delay_ticks=1)


@dataclass(frozen=True)
class ArmLoop:
    """The same question put to the simulated arm itself (``--arm``): the baseline of ``config`` (its arm with its
    lag chain, its controller, its model) with the estimator gain ``gamma_per_s`` and k1 set per run; ``lag_cut``:
    the arm's dead time cut to one tick (``ArmParams.lag_cut``)."""

    config: Any
    model: Any
    gamma_per_s: float
    lag_cut: bool = False
    input_ratio: None = None  # the arm has its own; the column stays empty

    @property
    def delay_ticks(self) -> int:
        return 1 if self.lag_cut else self.config.arm.dead_time_ticks

    def cut(self) -> ArmLoop:
        return replace(self, lag_cut=True)

    def decomposition(self, k1: float, seed: int) -> CircleDecomposition:
        from core.run.closed_loop import run_experiment
        from core.run.config import with_keys, with_lag_cut
        from core.run.metrics import circle_decomposition

        # the keys ideal-loop sets (refused up front when a user's config gives them: loops_from_args)
        cfg = with_keys(self.config, {"controller.gain_factor_k1": 1.0, "controller.stsmc.k1": (float(k1),),
                                      "controller.estimator.gamma": (float(self.gamma_per_s),),
                                      "predictor.enabled": False}, by="softsmith ideal-loop --arm")
        if self.lag_cut:  # the column with the dead time cut: beside the configured one
            cfg = with_lag_cut(cfg, by="softsmith ideal-loop's column with the dead time cut to one tick")
        try:
            result = run_experiment(cfg, seed=seed, model=self.model)
        except Exception:  # a loop that diverges is a NaN cell, not the end of the table
            nan = float("nan")
            return CircleDecomposition(nan, nan, nan, nan, nan, nan)
        return circle_decomposition(result.trace, cfg.protocol.transient_end_s)


def run_loop(loop: IdealLoop, k1: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """One run of ``loop`` with gain k1: (pose_xy, reference_xy), both (N, 2) at ticks k = 0 .. N-1."""
    dt = loop.dt_s
    n = int(round(loop.duration_s / dt))
    rng = np.random.default_rng(seed)
    smc = SuperTwisting(STSMCParams(k1=(float(k1),), k2=(loop.k2,), integral_limit=(loop.integral_limit,),
                                    discretisation=loop.discretisation), n_states=2)
    trajectory = make_trajectory(loop.trajectory, np.zeros(6))
    a = dt * loop.gamma_per_s
    g = loop.input_ratio
    half_play = loop.play_m / 2.0
    if loop.mode_hz > 0:
        phi, gain = mode_step(loop.mode_hz, loop.damping_ratio, dt)
    state = np.zeros((2, 2))  # per axis (rows): the tip and its rate (the bending mode's state)
    servo = np.zeros(2)    # the pose the servos are asked for (the integrated rate command)
    shaft = np.zeros(2)    # ... where their position loop has got to (a first-order lag servo_tau_s behind)
    lag = 1.0 - math.exp(-dt / loop.servo_tau_s) if loop.servo_tau_s > 0 else 1.0
    out = np.zeros(2)      # ... after the play
    u = np.zeros(2)
    fifo = [np.zeros(2) for _ in range(loop.delay_ticks - 1)]  # commands sent, not yet acting
    poses = np.empty((n, 2))
    refs = np.empty((n, 2))
    noise = rng.normal(0.0, loop.noise_m, (n, 2)) if loop.noise_m > 0 else np.zeros((n, 2))
    for k in range(n):
        r, r_dot = trajectory.sample(k * dt)
        poses[k] = state[:, 0]
        refs[k] = r[:2]
        v = r_dot[:2] - smc.step(state[:, 0] + noise[k] - r[:2], dt)
        u = u + a * (v - u)
        fifo.append(u)
        acting = fifo.pop(0)  # u_{k+1-D}: drives [t_k, t_{k+1}), so u_j first changes x_{j+D}
        servo = servo + dt * g * acting
        shaft = shaft + lag * (servo - shaft)
        held = out
        out = np.clip(out, shaft - half_play, shaft + half_play)
        if loop.mode_hz > 0:
            state = state @ phi.T + np.outer(0.5 * (held + out), gain)
        else:
            state[:, 0] = out
    return poses, refs


def mode_step(mode_hz: float, damping_ratio: float, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact one-tick step of x'' = w^2 (y - x) - 2 zeta w x' with y held: s_{k+1} = Phi s_k + gain y,
    s = (x, x'), Phi = expm(A dt), gain = A^-1 (Phi - I) b, A = [[0, 1], [-w^2, -2 zeta w]], b = (0, w^2)."""
    from scipy.linalg import expm

    w = 2.0 * math.pi * mode_hz
    a = np.array([[0.0, 1.0], [-w * w, -2.0 * damping_ratio * w]])
    phi = expm(a * dt_s)
    gain = np.linalg.solve(a, (phi - np.eye(2)) @ np.array([0.0, w * w]))
    return phi, gain


def stable_decomposition(loop: IdealLoop, poses: np.ndarray, refs: np.ndarray) -> CircleDecomposition:
    """The stable phase's lag / oscillation split of one run (centre: the spiral's start, the origin)."""
    stable = np.arange(len(poses)) * loop.dt_s >= loop.transient_end_s - 1e-9
    p, q = poses[stable], refs[stable]
    return decompose_circle(p[:, 0] + 1j * p[:, 1], q[:, 0] + 1j * q[:, 1], loop.dt_s)


def mean_decomposition(loop: IdealLoop | ArmLoop, k1: float, seeds: tuple[int, ...]) -> CircleDecomposition:
    """Seed means of the stable-phase split (a run that blows up gives NaN and so a NaN mean)."""
    rows = [loop.decomposition(k1, s) for s in seeds]
    return CircleDecomposition(*(float(np.mean([getattr(r, f) for r in rows]))
                                 for f in (fl.name for fl in fields(CircleDecomposition))))


def fit_k1(loop: IdealLoop | ArmLoop, target_mm: float, seeds: tuple[int, ...], *, grid: int = 16,
           bisections: int = 8) -> float | None:
    """The smallest k1 on [K1_MIN, K1_MAX] whose seed-mean stable error is at most ``target_mm`` (the lag branch,
    where the error falls with k1), by a geometric grid then bisection in log k1; None when even K1_MIN gives
    less error than the target (the loop cannot lag that much) or no k1 gets there."""
    def err(k1: float) -> float:
        e = mean_decomposition(loop, k1, seeds).total_mm
        return e if math.isfinite(e) else math.inf

    ks = np.geomspace(K1_MIN, K1_MAX, grid)
    if err(ks[0]) <= target_mm:
        return None
    lo = ks[0]
    for k in ks[1:]:
        if err(k) <= target_mm:
            hi = k
            break
        lo = k
    else:
        return None
    for _ in range(bisections):
        mid = math.sqrt(lo * hi)
        lo, hi = (mid, hi) if err(mid) > target_mm else (lo, mid)
    return float(hi)


FACTORS = (1.0, 2.0, 3.0)
#: the input ratios g of the grid unless --input-ratios
INPUT_RATIOS = "0.1,0.3,1"


def bound_row(loop: IdealLoop | ArmLoop, target_mm: float, seeds: tuple[int, ...]) -> dict:
    """One (Gamma, g) row of :func:`bound`: the fitted k1 and the 1x/2x/3x splits with the delay and without."""
    k1 = fit_k1(loop, target_mm, seeds)
    row: dict = {"gamma_per_s": loop.gamma_per_s, "input_ratio": loop.input_ratio, "k1": k1}
    for factor in FACTORS:
        for label, variant in (("delay", loop), ("delay1", loop.cut())):
            key = f"{factor:g}x_{label}"
            if k1 is None:
                row.update({f"{key}_{p}": None for p in ("total_mm", "lag_mm", "oscillation_mm", "oscillation_hz")})
                continue
            d = mean_decomposition(variant, factor * k1, seeds)
            row.update({f"{key}_total_mm": d.total_mm, f"{key}_lag_mm": d.lag_mm,
                        f"{key}_oscillation_mm": d.oscillation_mm, f"{key}_oscillation_hz": d.oscillation_hz})
    return row


def _fmt(v: float | None) -> str:
    return "  -  " if v is None or not math.isfinite(v) else f"{v:5.1f}"


def format_row(row: dict) -> str:
    ratio = "arm " if row["input_ratio"] is None else f"{row['input_ratio']:4.2f}"
    head = f"Gamma {row['gamma_per_s']:6.1f}  g {ratio}  "
    if row["k1"] is None:
        return head + "no k1 gives the low-gain lag"
    cells = [f"{f:g}x {_fmt(row[f'{f:g}x_delay_total_mm'])} (osc {_fmt(row[f'{f:g}x_delay_oscillation_mm'])}) / "
             f"{_fmt(row[f'{f:g}x_delay1_total_mm'])}" for f in FACTORS]
    return head + f"k1 {row['k1']:7.4f}  " + "  ".join(cells)


def plot_bound(rows: list[dict], paper: dict[str, float], path: Path) -> None:
    """Medium (2x) against high (3x) stable error of every row, with the delay (filled) and without (hollow),
    beside the paper's baseline: where its point lies outside the cloud, no loop of the family gives it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 5.0))
    ok = [r for r in rows if r["k1"] is not None]
    gammas = sorted({r["gamma_per_s"] for r in ok})
    cmap = plt.get_cmap("viridis")
    for r in ok:
        c = cmap(gammas.index(r["gamma_per_s"]) / max(len(gammas) - 1, 1))
        ax.scatter(r["2x_delay_total_mm"], r["3x_delay_total_mm"], color=c, s=36)
        ax.scatter(r["2x_delay1_total_mm"], r["3x_delay1_total_mm"], facecolors="none", edgecolors=c, s=36)
    for i, gm in enumerate(gammas):
        ax.scatter([], [], color=cmap(i / max(len(gammas) - 1, 1)), label=f"Gamma {gm:g} /s")
    ax.scatter([], [], facecolors="none", edgecolors="grey", label="same k1, delay cut to 1 tick")
    ax.scatter([paper["medium"]], [paper["high"]], marker="*", s=220, color="crimson", label="paper, baseline")
    ax.set_xlabel("medium gain (2x k1): stable XY RMS error (mm)")
    ax.set_ylabel("high gain (3x k1): stable XY RMS error (mm)")
    ax.set_title(f"k1 fitted so that 1x lags {paper['low']:.1f} mm (the paper's low gain)", fontsize=10)
    top = max([paper["high"] * 1.15] + [r["3x_delay_total_mm"] for r in ok if math.isfinite(r["3x_delay_total_mm"])])
    medium = [r[k] for r in ok for k in ("2x_delay_total_mm", "2x_delay1_total_mm") if math.isfinite(r[k])]
    ax.set_xlim(0, max([paper["medium"] * 1.4] + [1.1 * m for m in medium]))
    ax.set_ylim(0, 1.05 * top)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _floats(text: str, name: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError as exc:
        raise ConfigError(f"--{name} {text!r}: expected numbers separated by commas") from exc
    if not values:
        raise ConfigError(f"--{name} {text!r}: no value")
    return values


def add_ideal_loop_arguments(parser: argparse.ArgumentParser) -> None:
    from common.config import add_config_arguments
    from experiments.engine import add_engine_arguments

    parser.add_argument("--gammas", default="1,2,3,5,10,30,80",
                        help="estimator gains Gamma (1/s), comma-separated (default 1,2,3,5,10,30,80)")
    parser.add_argument("--input-ratios", default=None,
                        help=f"g: the rate the arm realises per unit the model expects (default {INPUT_RATIOS})")
    parser.add_argument("--mode-hz", type=float, default=None,
                        help=f"first bending mode of the arm, Hz (default {IdealLoop.mode_hz:g}: none, the arm follows "
                        "the servos)")
    parser.add_argument("--damping-ratio", type=float, default=None,
                        help=f"that mode's damping ratio (default {IdealLoop.damping_ratio:g})")
    parser.add_argument("--play-mm", type=float, default=None,
                        help=f"dead zone between servos and tip, tip millimetres, per axis (default "
                        f"{IdealLoop.play_m * 1e3:g})")
    parser.add_argument("--discretisation", choices=DISCRETISATIONS, default=None,
                        help="the super-twisting step; alias of controller.stsmc.discretisation (default: the "
                        "config's)")
    parser.add_argument("--arm", action="store_true",
                        help="put the question to the simulated arm itself (the config's arm, controller and model; "
                        "--input-ratios, --mode-hz, --damping-ratio and --play-mm do not apply, use --set arm.*)")
    parser.add_argument("--seeds", default="0-2", help="noise seeds, each cell their mean (default 0-2)")
    parser.add_argument("--out", default="runs/ideal-loop", help="folder for bound.csv and bound.png "
                        "(default runs/ideal-loop)")
    add_engine_arguments(parser)
    add_config_arguments(parser)


def loops_from_args(args: argparse.Namespace) -> list[IdealLoop] | list[ArmLoop]:
    """The (Gamma, g) grid, everything else from the config: k2, the integral limit and the discretisation of
    controller.stsmc (``--discretisation`` is its alias), the delay, tick and tracker noise of the arm, the
    trajectory and the protocol. A key ideal-loop sets itself (:data:`SET_BY_IDEAL_LOOP`; with ``--arm`` the
    method too) given by the user's files or overrides is refused by name, as are the ideal arm's options with
    ``--arm``."""
    from common.config import alias_overrides, given_values, refuse_given
    from core.run.config import load_run_config

    if args.arm:
        given_flags = [f for f, v in (("--input-ratios", args.input_ratios), ("--mode-hz", args.mode_hz),
                                      ("--damping-ratio", args.damping_ratio), ("--play-mm", args.play_mm))
                       if v is not None]
        if given_flags:
            raise ConfigError(f"{', '.join(given_flags)}: the ideal arm's options, not the simulated arm's (--arm); "
                              "use --set arm.* there")
    flags = {} if args.discretisation is None else {
        f"--discretisation {args.discretisation}": {"controller.stsmc.discretisation": args.discretisation}}
    overrides = alias_overrides(flags, args.overrides)
    given = given_values(args.config, overrides)
    for key in SET_BY_IDEAL_LOOP:
        if key in given:
            raise ConfigError(f"softsmith ideal-loop sets {key} itself (k1 fitted to the paper's low cell, k1 x 1, "
                              f"2, 3, Gamma from --gammas), but {given[key][1]} sets it: drop it there")
    if args.arm:
        refuse_given({"predictor.enabled": False}, given, by="softsmith ideal-loop --arm (the baseline)")
    cfg = load_run_config(args.config, overrides)
    if args.arm:
        from core.run.parts import load_model

        model = load_model(cfg)
        return [ArmLoop(cfg, model, gm) for gm in _floats(args.gammas, "gammas")]
    st = cfg.controller.stsmc
    ideal_arm = {k: v for k, v in (("mode_hz", args.mode_hz), ("damping_ratio", args.damping_ratio),
                                   ("play_m", None if args.play_mm is None else args.play_mm * 1e-3)) if v is not None}
    base = IdealLoop(k2=st.k2[0], integral_limit=st.integral_limit[0], discretisation=st.discretisation,
                     delay_ticks=cfg.arm.dead_time_ticks, servo_tau_s=cfg.arm.servo_tau_s, **ideal_arm,
                     noise_m=cfg.arm.tracker_noise_position_m, dt_s=cfg.arm.dt_s,
                     duration_s=cfg.protocol.duration_s, transient_end_s=cfg.protocol.transient_end_s,
                     trajectory=cfg.trajectory)
    return [replace(base, gamma_per_s=gm, input_ratio=g) for gm in _floats(args.gammas, "gammas")
            for g in _floats(args.input_ratios or INPUT_RATIOS, "input-ratios")]


def ideal_loop(args: argparse.Namespace) -> int:
    """``softsmith ideal-loop``: the bound table, bound.csv and bound.png (module doc)."""
    from core.run.flags import parse_seeds
    from experiments.engine import open_engine
    from experiments.report.paper import paper_baseline_row

    loops = loops_from_args(args)
    seeds = parse_seeds(args.seeds)
    paper_cells = paper_baseline_row()
    paper = {g: paper_cells[(g, "stable")] for g in ("low", "medium", "high")}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    first = loops[0]
    if isinstance(first, ArmLoop):
        st = first.config.controller.stsmc
        print(f"the simulated arm: dead time {first.delay_ticks} ticks, servo loop {first.config.arm.servo_tau_s:g} s, "
              f"k2 {st.k2[0]:g}, integral limit "
              f"{st.integral_limit[0]:g}, {st.discretisation}, play {first.config.arm.backlash_rad:g} rad "
              f"({first.config.arm.drive_play})", end="", flush=True)
    else:
        print(f"ideal loop: dead time {first.delay_ticks} ticks, servo lag {first.servo_tau_s:g} s, k2 {first.k2:g}, "
              f"integral limit {first.integral_limit:g}, "
              f"{first.discretisation}, mode {first.mode_hz:g} Hz (zeta {first.damping_ratio:g}), play "
              f"{first.play_m * 1e3:g} mm", end="", flush=True)
    print(f"; k1 fitted to the paper's low stable cell {paper['low']:.2f} mm; {len(loops)} loops x seeds "
          f"{list(seeds)}", flush=True)
    print("cells: stable XY RMS mm with the delay (its oscillation part) / with the delay cut to one tick; "
          f"paper baseline {paper['low']:.1f} / {paper['medium']:.1f} / {paper['high']:.1f}", flush=True)
    rows: list[dict] = []
    with open_engine(args.cluster, args.workers) as engine:
        futures = [engine.submit(bound_row, loop, paper["low"], seeds, name="ideal-loop") for loop in loops]
        for i, row in engine.as_completed(futures):
            if not isinstance(row, dict):
                print(f"  [{len(rows) + 1}/{len(loops)}] loop {i} lost: {row}", flush=True)
                continue
            rows.append(row)
            print(f"  [{len(rows)}/{len(loops)}] {format_row(row)}", flush=True)
    rows.sort(key=lambda r: (r["gamma_per_s"], r["input_ratio"] or 0.0))
    if rows:
        with open(out / "bound.csv", "w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
        plot_bound(rows, paper, out / "bound.png")
    fitted = [r for r in rows if r["k1"] is not None]
    if fitted:
        worst = max(fitted, key=lambda r: r["3x_delay_total_mm"] if math.isfinite(r["3x_delay_total_mm"]) else -1)
        print(f"largest high-gain (3x) error of the family: {_fmt(worst['3x_delay_total_mm'])} mm (oscillation "
              f"{_fmt(worst['3x_delay_oscillation_mm'])} mm) at Gamma {worst['gamma_per_s']:g}"
              + ("" if worst["input_ratio"] is None else f", g {worst['input_ratio']:g}")
              + f"; the paper's {paper['high']:.1f} mm", flush=True)
    print(f"wrote {out / 'bound.csv'} and {out / 'bound.png'}" if rows else "no loop finished", flush=True)
    if isinstance(first, IdealLoop):
        print(f"settings: {asdict(first) | {'gamma_per_s': 'grid', 'input_ratio': 'grid'}}", file=sys.stderr)
    return 0
