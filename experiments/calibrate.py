"""``softsmith calibrate``: calibrate the simulated arm and the baseline gains against the paper's baseline row.

A *trial* is one setting of the free parameters (a set of ``--set`` overrides over the base config,
:mod:`experiments.calibration.space`); it is evaluated by running the baseline for every gain and every seed
on the engine (:mod:`experiments.calibration.jobs`) and scored against the paper's Table I Baseline row
(:mod:`experiments.calibration.objective`: ``--objective mean``, ``max``, ``worst`` or ``target``). An Optuna
study proposes the trials and keeps them, so a search resumes after an interrupt
(:mod:`experiments.calibration.trials`). Run a search on a shared machine under ``nice -n 19``.

With ``--statistic median`` a cell's value is the median over the seeds instead of the mean (the paper's
runs spread by 0.5-1.6 mm, so for it the two agree; in the simulator one seed in a different regime - e.g.
an arm that latches off the circle - can otherwise buy a good mean).

Outputs in ``--out``: ``trials.csv``, ``runs.csv``, ``best.json`` (:mod:`experiments.calibration.outputs`),
``search.png`` (the objective over trials, the parameter importances), ``search.json`` (the settings of the
search) and ``optuna.db`` (the study, unless ``--storage``; browse it with optuna-dashboard,
``docs/scale.md``).
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import sys
import threading
import time
from pathlib import Path

from common.errors import ConfigError
from core.run.flags import parse_seeds
from experiments.calibration.jobs import Evaluator, ModelPerArm, identify_overrides
from experiments.calibration.objective import OBJECTIVE_FIGURES, OBJECTIVES, STATISTICS, objective_key
from experiments.calibration.outputs import format_cells, toml_snippet, write_outputs
from experiments.calibration.space import DEFAULT_SPACE, base_params, current_value, field_type, parse_param, x0
from experiments.calibration.trials import Trial, search, trial_from_study
from experiments.engine import Interrupted, add_engine_arguments, warm_closed_loop
from experiments.report.paper import paper_baseline_row
from experiments.search import (
    STORAGE_FILE,
    add_search_arguments,
    describe_url,
    finished,
    open_search,
    parallel_trials,
    plot_search,
    sigterm_as_interrupt,
)
from experiments.stats import GAINS, PHASES


def add_calibrate_arguments(parser: argparse.ArgumentParser) -> None:
    from common.config import add_config_arguments
    from core.run.flags import add_run_flags

    parser.add_argument("--trials", type=int, default=60,
                        help="the search's goal: trials after the base trial (default 60); a resumed study runs the "
                        "ones it lacks")
    parser.add_argument("--seeds", default="0-2", help="seeds averaged per cell, e.g. 0-4 or 0,3,5 (default 0-2)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the sampler (default 0)")
    parser.add_argument("--statistic", default="mean", choices=STATISTICS,
                        help="a cell's value over the seeds: mean (as the paper reports) or median (robust to one "
                        "seed in a different regime; the paper's spread is small enough that the two agree)")
    parser.add_argument("--objective", default="mean", choices=OBJECTIVES,
                        help="what the search minimises: mean (the mean |ln(sim/paper)| over the six cells), max "
                        "(the largest |ln(sim/paper)|; <= 0.223 = every cell within a factor 1.25) or worst (the "
                        "largest |sim/paper - 1|; <= 0.25 = every cell within 25 %%) or target (the credible "
                        "arm's rules in one figure, <= 1 when each cell is within 20 %%, each spread within 3x the "
                        "paper's, the low and medium paths round and the dead time makes the high gain fail) or "
                        "floor (the same rules with the cells within 30 %%; experiments.calibration.objective); "
                        "ties broken by the mean (default mean)")
    parser.add_argument("--param", action="append", default=[], metavar="KEY=LOW:HIGH[:log]|KEY=A|B",
                        help="a free parameter; given once or more, these replace the default space "
                        f"({', '.join(p.key for p in DEFAULT_SPACE)})")
    parser.add_argument("--identify", action="store_true",
                        help="identify the controller's SINDYc model on each trial's arm (the shipped model's "
                        "recipe, ~4 s per distinct arm; models in OUT/models) instead of using the shipped one: "
                        "needed when the search changes the arm's mechanics")
    add_run_flags(parser, ("duration",))
    add_engine_arguments(parser)
    add_search_arguments(parser, default_study="calibrate", storage_default="sqlite:///OUT/optuna.db")
    parser.add_argument("--out", default="runs/calibrate", help="output folder (default runs/calibrate)")
    add_config_arguments(parser)


def calibrate(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from core.run.config import RunConfig, load_run_config, refuse_replaced, run_settings
    from core.run.flags import run_overrides

    if args.trials < 0:
        raise ConfigError("--trials must be >= 0")
    space = tuple(parse_param(p) for p in args.param) if args.param else DEFAULT_SPACE
    keys = [p.key for p in space]
    if len(set(keys)) != len(keys):
        raise ConfigError(f"a calibration parameter is given twice: {keys}")
    for p in space:
        field_type(RunConfig, p.key)  # an unknown key is an error before any run
    seeds = parse_seeds(args.seeds)
    base_overrides = run_overrides(args)  # --duration is the alias of protocol.duration_s
    refuse_replaced("softsmith calibrate", [("baseline", g) for g in GAINS], args.config, base_overrides)
    if any(p.key in run_settings("baseline", "low") for p in space):
        raise ConfigError("--param: softsmith calibrate sets the method and gain keys itself (the baseline at each "
                          "gain); search controller.stsmc.k1 for the gain instead")
    base_config = load_run_config(args.config, base_overrides)
    base = base_params(space, base_config)
    for p in space:
        # trial 0 is the base config clipped into the box: say so, or a --trials 0 re-measure silently
        # measures another setting than the one given with --set
        v = current_value(base_config, p)
        if not p.choices and not p.low <= float(v) <= p.high:
            print(f"softsmith calibrate: warning: the base value {v:g} of {p.key} is outside the box "
                  f"[{p.low:g}, {p.high:g}]; trial 0 uses {base[p.key]:g}", file=sys.stderr)
    if args.identify and base_config.model.path:
        raise ConfigError(f"--identify identifies each trial's model; it cannot be combined with --set model.path "
                          f"or a config that names one (model.path = {base_config.model.path!r})")
    from experiments.identification import MODEL_RECIPE_KEYS

    mechanics = [p.key for p in space if p.key.startswith("arm.") and p.key not in MODEL_RECIPE_KEYS]
    if mechanics and not args.identify:
        print(f"softsmith calibrate: warning: {', '.join(mechanics)} change the arm the controller's model was "
              "identified on, and every trial keeps the shipped model; --identify identifies it on each trial's "
              "arm", file=sys.stderr)
    paper = paper_baseline_row()
    out = Path(args.out)
    # what the objective means: a study that holds other settings is refused (the sampler may change)
    settings = {
        "space": [p.describe() for p in space], "seeds": list(seeds), "statistic": args.statistic,
        "objective": args.objective, "identify": bool(args.identify), "config": list(args.config),
        "config_sha256": [hashlib.sha256(Path(c).read_bytes()).hexdigest() for c in args.config],
        "overrides": list(base_overrides),
    }
    stop = threading.Event()
    with contextlib.ExitStack() as stack:
        found = stack.enter_context(open_search(
            storage=args.storage, default_db=out / STORAGE_FILE, study_name=args.study_name, settings=settings,
            sampler=args.sampler, seed=args.seed, x0=x0(space, base), cluster=args.cluster, workers=args.workers))
        engine, study, url = found.engine, found.study, found.url
        done = len(finished(study))
        (out / "search.json").write_text(json.dumps({
            **settings, "trials": args.trials, "sampler": args.sampler, "search_seed": args.seed,
            "storage": describe_url(url), "study_name": args.study_name,
            "paper_mm": {f"{g}/{p}": paper[(g, p)] for g in GAINS for p in PHASES},
            "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
        }, indent=1))
        engine.warm(warm_closed_loop)
        models = ModelPerArm(args.config, base_overrides, out / "models", engine=engine,
                             stop=stop) if args.identify else None
        evaluator = Evaluator(engine, args.config, base_overrides, models, stop)
        parallel = parallel_trials(args.parallel_trials, engine, len(GAINS) * len(seeds))
        figure = OBJECTIVE_FIGURES[args.objective]
        bar = stack.enter_context(tqdm(total=1 + args.trials, initial=min(done, 1 + args.trials),
                                       desc="softsmith calibrate", unit="trial", file=sys.stderr, disable=None))

        def on_trial(t: Trial) -> None:
            # written after every trial, from the study: an interrupted search keeps what it found
            best = write_outputs(out, space, [trial_from_study(ft) for ft in finished(study)], paper, args.objective)
            bar.set_postfix({figure: f"{getattr(t, figure):.3f}",
                             "best": "/".join(f"{v:.3f}" for v in objective_key(best, args.objective))})
            bar.update(1)

        def plot() -> Path:
            n = len(finished(study))
            return plot_search(study, out / "search.png", value_label=f"objective {args.objective} ({figure})",
                               title=f"softsmith calibrate: {n} trials, {args.sampler}, seeds {args.seeds}")

        with sigterm_as_interrupt():
            try:
                trials = search(space, evaluator, base_config=base_config, seeds=seeds, paper=paper,
                                n_trials=args.trials, study=study, sampler=args.sampler, statistic=args.statistic,
                                objective=args.objective, parallel=parallel, on_trial=on_trial, stop=stop)
            except Interrupted:
                if finished(study):  # an interrupted search still gets its figure of what it found
                    plot()
                raise
    best = write_outputs(out, space, trials, paper, args.objective)
    png = plot()
    print(f"best trial {best.index} ({best.stage}) over seeds {','.join(map(str, seeds))}:")
    print(format_cells(best, paper))
    print("\n".join(f"--set {o}" for o in best.overrides))
    print(toml_snippet(space, best), end="")
    if best.model_path:
        print(f"its model: {best.model_path}; the shipped one is regenerated for it by\n  softsmith identify "
              + " ".join(f"--set {o}" for o in identify_overrides((*base_overrides, *best.overrides))))
    print(f"results: {out / 'trials.csv'}, {out / 'runs.csv'}, {out / 'best.json'}, {png}")
    return 0
