"""softsmith calibrate: the score against hand-computed numbers, the parameter space, the Optuna search on a
known objective, a tiny end-to-end search, its resumption after an interrupt, and bad storage URLs."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from launch import softsmith_argv
from waiting import process_running, wait_for

from common.errors import ConfigError
from core.control.sindy import SindyModel
from core.run.config import CONFIG_DIR, load_run_config
from core.run.flags import parse_seeds
from deploy.cli import main
from experiments.calibration.jobs import ModelPerArm, evaluate, identify_overrides
from experiments.calibration.objective import (
    best_trial,
    cell_means,
    cell_stats,
    max_log_ratio,
    objective_key,
    score,
    target_figure,
    worst_cell,
)
from experiments.calibration.space import DEFAULT_SPACE, Param, current_value, override_text, parse_param
from experiments.calibration.trials import Trial, search
from experiments.identification import MODEL_RECIPE_OVERRIDES, IdentificationParams, identify_arm
from experiments.report.paper import paper_baseline_row
from experiments.stats import GAINS, PHASES

PAPER = paper_baseline_row()


def test_the_target_is_the_papers_baseline_row():
    assert PAPER == {
        ("low", "transient"): 22.92, ("low", "stable"): 21.59,
        ("medium", "transient"): 11.11, ("medium", "stable"): 14.36,
        ("high", "transient"): 15.94, ("high", "stable"): 27.63,
    }


def test_score_is_the_mean_absolute_log_ratio():
    factors = {("low", "transient"): 1.25, ("low", "stable"): 0.8, ("medium", "transient"): 1.0,
               ("medium", "stable"): 1.0, ("high", "transient"): 2.0, ("high", "stable"): 0.5}
    sim = {k: PAPER[k] * f for k, f in factors.items()}
    # by hand: (ln 1.25 + ln 1.25 + 0 + 0 + ln 2 + ln 2) / 6 = (0.2231436 * 2 + 0.6931472 * 2) / 6
    assert score(sim, PAPER) == pytest.approx(0.3054302, abs=1e-7)
    assert worst_cell(sim, PAPER) == pytest.approx(1.0)
    assert score(dict(PAPER), PAPER) == 0.0
    # 25 % off in every cell, both ways: ln(1.25) and ln(1/0.75) differ - the score is symmetric in the ratio
    assert score({k: 1.25 * v for k, v in PAPER.items()}, PAPER) == pytest.approx(math.log(1.25))
    assert worst_cell({k: 0.75 * v for k, v in PAPER.items()}, PAPER) == pytest.approx(0.25)


def test_max_objective_is_the_largest_absolute_log_ratio():
    factors = {("low", "transient"): 1.25, ("low", "stable"): 0.8, ("medium", "transient"): 1.0,
               ("medium", "stable"): 1.0, ("high", "transient"): 1.1, ("high", "stable"): 0.6}
    sim = {k: PAPER[k] * f for k, f in factors.items()}
    # by hand: the largest of ln 1.25, ln 1.25, 0, 0, ln 1.1, |ln 0.6| is |ln 0.6| = 0.5108256
    assert max_log_ratio(sim, PAPER) == pytest.approx(0.5108256, abs=1e-7)
    # ... while worst_cell, |sim / paper - 1|, gives 0.4 for that cell
    assert worst_cell(sim, PAPER) == pytest.approx(0.4)
    # every cell within a factor 1.25 either way: max |ln| = ln 1.25 = 0.2231436; 0.75 x is outside (ln 4/3)
    assert max_log_ratio({k: v * (1.25 if i % 2 else 0.8) for i, (k, v) in enumerate(PAPER.items())},
                         PAPER) == pytest.approx(0.2231436, abs=1e-7)
    assert max_log_ratio({k: 0.75 * v for k, v in PAPER.items()}, PAPER) == pytest.approx(0.2876821, abs=1e-7)
    assert max_log_ratio(dict(PAPER), PAPER) == 0.0
    bad = dict(PAPER)
    bad[("low", "stable")] = math.nan
    assert max_log_ratio(bad, PAPER) == math.inf
    bad[("low", "stable")] = 0.0
    assert max_log_ratio(bad, PAPER) == math.inf


def _trial(index: int, factors: dict[tuple[str, str], float]) -> Trial:
    sim = {k: PAPER[k] * factors.get(k, 1.0) for k in PAPER}
    return Trial(index, "tpe", {}, (), score=score(sim, PAPER), worst=worst_cell(sim, PAPER),
                 max_log=max_log_ratio(sim, PAPER))


def test_mean_and_max_objectives_pick_different_trials():
    # one cell a factor 2 out, five exact: mean = ln 2 / 6 = 0.1155245, max = ln 2 = 0.6931472
    one_far = _trial(0, {("low", "stable"): 2.0})
    # every cell a factor 1.2 out: mean = max = ln 1.2 = 0.1823216
    all_close = _trial(1, {k: 1.2 for k in PAPER})
    # the same max as all_close, but two cells exact: mean = 4 ln 1.2 / 6 = 0.1215477 (the tie-break)
    fewer_off = _trial(2, {k: (1.0 if k[0] == "medium" else 1.2) for k in PAPER})
    assert one_far.score == pytest.approx(0.1155245, abs=1e-7) and one_far.max_log == pytest.approx(0.6931472)
    assert all_close.score == pytest.approx(0.1823216, abs=1e-7) == all_close.max_log
    assert fewer_off.score == pytest.approx(0.1215477, abs=1e-7) and fewer_off.max_log == all_close.max_log
    assert objective_key(one_far, "mean") == (one_far.score,)
    assert objective_key(one_far, "max") == (one_far.max_log, one_far.score)
    trials = [one_far, all_close, fewer_off]
    assert best_trial(trials).index == 0 and best_trial(trials, "mean").index == 0
    assert best_trial(trials, "max").index == 2
    assert best_trial([all_close, fewer_off], "max").index == 2
    with pytest.raises(ConfigError, match="valid: mean, max, worst"):
        best_trial(trials, "median")


def test_the_worst_objective_is_the_25_percent_target_and_differs_from_max_on_the_low_side():
    # 0.78 x the paper in one cell: -22 % (inside 25 %), but ln 0.78 = -0.2485 (outside a factor 1.25)
    low_side = _trial(0, {("high", "stable"): 0.78})
    # 1.24 x in one cell: +24 % and ln 1.24 = 0.2151: the max objective prefers this one
    high_side = _trial(1, {("high", "stable"): 1.24})
    assert low_side.worst == pytest.approx(0.22) and low_side.max_log == pytest.approx(0.2484614, abs=1e-7)
    assert high_side.worst == pytest.approx(0.24) and high_side.max_log == pytest.approx(0.2151114, abs=1e-7)
    assert objective_key(low_side, "worst") == (low_side.worst, low_side.score)
    assert best_trial([low_side, high_side], "worst").index == 0
    assert best_trial([low_side, high_side], "max").index == 1


class _FakeEvaluator:
    """Cells as a known function of the one parameter b = backlash: the low-stable cell off by a factor
    exp(b - 0.8), the other five by exp(b - 0.2). The mean objective (|b - 0.8| + 5 |b - 0.2|) / 6 is least at
    b = 0.2, the max objective max(|b - 0.8|, |b - 0.2|) at b = 0.5."""

    models = None  # no --identify

    def run(self, jobs):
        rows = []
        for j in jobs:
            b = float(j.overrides[0].split("=")[1])
            row = {"trial": j.trial, "gain": j.gain, "seed": j.seed, "wall_s": 0.0, "error": ""}
            for p in PHASES:
                shift = b - 0.8 if (j.gain, p) == ("low", "stable") else b - 0.2
                row[p] = PAPER[(j.gain, p)] * math.exp(shift)
            rows.append(row)
        return rows


@pytest.mark.parametrize(("objective", "optimum"), [("mean", 0.2), ("max", 0.5)])
def test_the_search_moves_to_the_optimum_of_its_objective(objective, optimum):
    space = (Param("arm.backlash_rad", 0.0, 1.0),)
    trials = search(space, _FakeEvaluator(), base_config=SimpleNamespace(arm=SimpleNamespace(backlash_rad=0.9)),
                    seeds=(0, 1), paper=PAPER, n_trials=30, rng_seed=0, objective=objective)
    assert len(trials) == 31 and trials[0].stage == "base" and trials[0].values == {"arm.backlash_rad": 0.9}
    best = best_trial(trials, objective)
    assert best.values["arm.backlash_rad"] == pytest.approx(optimum, abs=0.03)
    b = float(best.overrides[0].split("=")[1])  # the value the runs saw (the --set text, 6 digits)
    assert best.max_log == pytest.approx(max(abs(b - 0.8), abs(b - 0.2)), abs=1e-9)
    assert best.score == pytest.approx((abs(b - 0.8) + 5 * abs(b - 0.2)) / 6, abs=1e-9)


def test_a_missing_or_failed_cell_scores_infinity():
    sim = dict(PAPER)
    sim[("high", "stable")] = math.nan
    assert score(sim, PAPER) == math.inf
    assert worst_cell(sim, PAPER) == math.inf
    del sim[("high", "stable")]
    assert score(sim, PAPER) == math.inf
    sim[("high", "stable")] = 0.0
    assert score(sim, PAPER) == math.inf


def test_cell_means_over_seeds():
    runs = [{"gain": "low", "transient": 10.0, "stable": 1.0}, {"gain": "low", "transient": 20.0, "stable": 3.0},
            {"gain": "high", "transient": None, "stable": 2.0}]
    cells = cell_means(runs)
    assert cells[("low", "transient")] == pytest.approx((15.0, math.sqrt(50.0), 2))  # std with ddof = 1
    assert cells[("low", "stable")] == pytest.approx((2.0, math.sqrt(2.0), 2))
    assert math.isnan(cells[("high", "transient")][0])  # a failed run fails its cell
    assert cells[("high", "stable")] == (2.0, 0.0, 1)


def test_median_statistic():
    runs = [{"gain": "low", "transient": v, "stable": v} for v in (10.0, 11.0, 40.0)]
    assert cell_stats(runs, "median")[("low", "transient")][0] == 11.0
    assert cell_stats(runs, "mean")[("low", "stable")][0] == pytest.approx(61.0 / 3)
    with pytest.raises(ConfigError, match="valid: mean, median"):
        cell_stats(runs, "mode")


def test_parameter_box_and_choices():
    import optuna

    p = Param("controller.stsmc.k1", 0.1, 10.0, log=True)
    assert p.clip(100.0) == 10.0 and p.clip(0.01) == 0.1 and p.clip(1.5) == 1.5  # clipped into the box
    c = Param("controller.stsmc.discretisation", choices=("explicit", "implicit"))
    assert c.clip("implicit") == "implicit"
    with pytest.raises(ConfigError, match="not one of"):
        c.clip("exact")
    # what Optuna samples: the box (log-uniform for a log parameter) and the choices
    trial = optuna.create_study().ask()
    assert p.low <= p.suggest(trial) <= p.high and c.suggest(trial) in c.choices
    assert trial.distributions == {
        p.key: optuna.distributions.FloatDistribution(0.1, 10.0, log=True),
        c.key: optuna.distributions.CategoricalDistribution(["explicit", "implicit"]),
    }
    with pytest.raises(ConfigError):
        Param("arm.backlash_rad", 1.0, 0.5)
    with pytest.raises(ConfigError):
        Param("arm.backlash_rad", 0.0, 0.5, log=True)


def test_parse_param_and_seeds():
    assert parse_param("arm.damping_ratio=0.04:0.2:log") == Param("arm.damping_ratio", 0.04, 0.2, log=True)
    assert parse_param("arm.backlash_rad=0:0.7") == Param("arm.backlash_rad", 0.0, 0.7)
    assert parse_param("controller.stsmc.discretisation=explicit|implicit").choices == ("explicit", "implicit")
    for bad in ("arm.backlash_rad", "arm.backlash_rad=0", "arm.backlash_rad=a:b", "x=1:2:cubic", "x=only|"):
        with pytest.raises(ConfigError):
            parse_param(bad)
    assert parse_seeds("0-2,7") == (0, 1, 2, 7)
    with pytest.raises(ConfigError):
        parse_seeds("zero")


def test_overrides_are_valid_set_lines():
    k1 = override_text(Param("controller.stsmc.k1", 0.1, 10.0), 1.5)
    backlash = override_text(Param("arm.backlash_rad", 0.0, 1.0), 0.3)
    disc = override_text(Param("controller.stsmc.discretisation", choices=("explicit", "implicit")), "implicit")
    assert (k1, backlash, disc) == ("controller.stsmc.k1=[1.5]", "arm.backlash_rad=0.3",
                                    'controller.stsmc.discretisation="implicit"')
    cfg = load_run_config((), [k1, backlash, disc])
    assert cfg.controller.stsmc.k1 == (1.5,) and cfg.arm.backlash_rad == 0.3
    assert cfg.controller.stsmc.discretisation == "implicit"
    with pytest.raises(ConfigError, match="valid: .*backlash_rad"):
        override_text(Param("arm.backlsh_rad", 0.0, 1.0), 0.3)


def test_the_default_space_holds_every_shipped_value():
    """So trial 0 of a plain re-measure (--trials 0) is the shipped config itself, unclipped."""
    shipped = load_run_config()
    for p in DEFAULT_SPACE:
        assert p.low <= current_value(shipped, p) <= p.high, p.key


def test_integer_choices_are_bare_numbers_and_the_base_value_is_one_of_them():
    steps = parse_param("controller.estimator.backtracking_steps=0|3")
    assert override_text(steps, "3") == "controller.estimator.backtracking_steps=3"
    assert load_run_config((), [override_text(steps, "3")]).controller.estimator.backtracking_steps == 3
    assert current_value(load_run_config(), steps) == "3"  # shipped: on
    assert steps.clip(current_value(load_run_config(), steps)) == "3"  # a valid base trial for Optuna
    with pytest.raises(ConfigError, match="is an integer; choice 'many' is not"):
        override_text(Param("controller.estimator.backtracking_steps", choices=("0", "many")), "many")


def test_tiny_search_end_to_end(tmp_path: Path, capsys):
    """Base + 2 sampled trials on 4 s runs; the files agree with each other and with the paper."""
    out = tmp_path / "cal"
    rc = main(["calibrate", "--trials", "2", "--seeds", "0", "--duration", "4", "--workers", "1",
               "--set", "trajectory.spiral_s=2.5", "--set", "protocol.transient_end_s=3",
               "--param", "controller.stsmc.k1=1:2:log", "--param", "arm.backlash_rad=0:0.3",
               "--out", str(out)])
    assert rc == 0
    with (out / "trials.csv").open() as fh:
        trials = list(csv.DictReader(fh))
    with (out / "runs.csv").open() as fh:
        runs = list(csv.DictReader(fh))
    assert [t["stage"] for t in trials] == ["base", "tpe", "tpe"]
    assert len(runs) == 3 * len(GAINS)
    assert all(r["error"] == "" for r in runs)
    # the base trial holds the config's values (the shipped k1 and backlash, clipped into the box)
    base_cfg = load_run_config()
    assert float(trials[0]["controller.stsmc.k1"]) == pytest.approx(min(max(base_cfg.controller.stsmc.k1[0], 1), 2))
    # each trial's score recomputed from its runs (one seed: the cell mean is the run's value)
    for t in trials:
        sim = {(r["gain"], p): float(r[f"{p}_mm"]) for r in runs if r["trial"] == t["trial"] for p in PHASES}
        assert float(t["score"]) == pytest.approx(score(sim, PAPER), abs=1e-6)
        assert float(t["max_log_ratio"]) == pytest.approx(max_log_ratio(sim, PAPER), abs=1e-6)
        for g in GAINS:
            assert float(t[f"{g}_stable_mm"]) == pytest.approx(sim[(g, "stable")], abs=1e-4)
    best = json.loads((out / "best.json").read_text())
    assert best["score"] == pytest.approx(min(float(t["score"]) for t in trials), abs=1e-6)
    assert set(best["cells_mm"]) == {f"{g}/{p}" for g in GAINS for p in PHASES}
    # the printed --set lines load, and give the best trial's values
    overrides = [line.removeprefix("--set ") for line in best["set"]]
    cfg = load_run_config((), overrides)
    assert cfg.controller.stsmc.k1[0] == pytest.approx(best["values"]["controller.stsmc.k1"], rel=1e-5)
    assert cfg.arm.backlash_rad == pytest.approx(best["values"]["arm.backlash_rad"], rel=1e-5, abs=1e-9)
    captured = capsys.readouterr()
    printed = captured.out
    # the shipped k1 is outside the box [1, 2]: trial 0 runs the clipped value, and says so
    assert "of controller.stsmc.k1 is outside the box [1, 2]; trial 0 uses 2" in captured.err
    assert "[controller.stsmc]" in printed and "k1 = [" in printed and "--set arm.backlash_rad=" in printed
    settings = json.loads((out / "search.json").read_text())
    assert settings["seeds"] == [0] and len(settings["space"]) == 2 and settings["sampler"] == "tpe"
    assert (out / "search.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    import optuna

    study = optuna.load_study(study_name="calibrate", storage=f"sqlite:///{out / 'optuna.db'}")
    assert [t.number for t in study.trials] == [0, 1, 2]
    assert [t.value for t in study.trials] == pytest.approx([float(t["score"]) for t in trials], abs=1e-6)


def test_bad_arguments_are_clear_errors(tmp_path: Path, capsys):
    assert main(["calibrate", "--param", "arm.nope=0:1", "--out", str(tmp_path)]) == 2
    assert "unknown key 'nope'" in capsys.readouterr().err
    assert main(["calibrate", "--trials", "-1", "--out", str(tmp_path)]) == 2
    with pytest.raises(SystemExit) as exc:  # argparse's own choice check
        main(["calibrate", "--objective", "median", "--out", str(tmp_path)])
    assert exc.value.code == 2
    assert "invalid choice: 'median'" in capsys.readouterr().err


def test_the_search_is_seeded_and_stays_in_the_box():
    space = (Param("arm.backlash_rad", 0.0, 1.0), Param("controller.stsmc.discretisation",
                                                        choices=("explicit", "implicit")))
    base = SimpleNamespace(arm=SimpleNamespace(backlash_rad=0.9),
                           controller=SimpleNamespace(stsmc=SimpleNamespace(discretisation="explicit")))

    def values(seed, sampler):
        trials = search(space, _FakeEvaluator(), base_config=base, seeds=(0,), paper=PAPER, n_trials=12,
                        rng_seed=seed, sampler=sampler)
        return [t.values for t in trials]

    for sampler in ("tpe", "random"):
        first = values(3, sampler)
        assert first == values(3, sampler)  # one seed, one sequence
        assert first != values(4, sampler)
        assert all(0.0 <= v["arm.backlash_rad"] <= 1.0 for v in first)
        assert {v["controller.stsmc.discretisation"] for v in first} <= {"explicit", "implicit"}


def test_model_per_arm_identifies_each_distinct_arm_once(tmp_path: Path):
    """Trials whose arms agree once the recipe is applied (backlash, damping and the servo range are the
    recipe's) share one model; another stiffness is another arm. Each model is the recipe arm's own."""
    short = IdentificationParams(duration_s=20.0)
    models = ModelPerArm((), (), tmp_path, params=short)
    a = models.model_path(("arm.backlash_rad=0.5", "controller.stsmc.k1=[2]"))
    b = models.model_path(("arm.backlash_rad=0.1", "arm.damping_ratio=0.05"))
    assert a == b and models.identified == 1
    c = models.model_path(("arm.bending_stiffness_nm_per_rad=0.4",))
    assert c != a and models.identified == 2
    recipe_arm = load_run_config((), ("arm.bending_stiffness_nm_per_rad=0.4", *MODEL_RECIPE_OVERRIDES)).arm
    assert recipe_arm.backlash_rad == 0 and recipe_arm.damping_ratio == 0.1
    np.testing.assert_array_equal(SindyModel.load(c).coefficients,
                                  identify_arm(recipe_arm, short, shift_ticks=7).model.coefficients)
    assert not np.array_equal(SindyModel.load(a).coefficients, SindyModel.load(c).coefficients)


class _RecordingEvaluator:
    def __init__(self, models):
        self.models, self.jobs = models, []

    def run(self, jobs):
        self.jobs += jobs
        return [{"trial": j.trial, "gain": j.gain, "seed": j.seed, "transient": 10.0, "stable": 10.0,
                 "wall_s": 0.0, "error": ""} for j in jobs]


def test_evaluate_runs_each_trial_on_its_arms_model_and_a_refused_arm_is_a_failed_trial():
    class Models:
        def model_path(self, overrides):
            if "arm.pretension_n=99" in overrides:
                raise ConfigError("refused")
            return Path("/m/model_0000.json")

    ev = _RecordingEvaluator(Models())
    trial = evaluate(Trial(0, "base", {}, ("arm.pretension_n=1",)), ev, (0, 1), PAPER)
    assert len(ev.jobs) == 6 and all(j.overrides == ("arm.pretension_n=1", "model.path=/m/model_0000.json")
                                     for j in ev.jobs)
    assert trial.model_path == "/m/model_0000.json" and math.isfinite(trial.score)
    ev.jobs.clear()
    bad = evaluate(Trial(1, "tpe", {}, ("arm.pretension_n=99",)), ev, (0, 1), PAPER)
    assert ev.jobs == [] and bad.score == math.inf and len(bad.runs) == 6
    assert all(r["error"] == "identification: ConfigError: refused" for r in bad.runs)


def test_calibrate_identify_re_identifies_the_shipped_model_on_the_shipped_arm(tmp_path: Path, capsys):
    """--identify: the base trial's arm is the shipped arm, so its model is the shipped model to the bit."""
    out = tmp_path / "cal"
    rc = main(["calibrate", "--identify", "--trials", "0", "--seeds", "0", "--duration", "4",
               "--workers", "1", "--set", "trajectory.spiral_s=2.5", "--set", "protocol.transient_end_s=3",
               "--param", "arm.pretension_n=1:3", "--out", str(out)])
    assert rc == 0
    best = json.loads((out / "best.json").read_text())
    shipped = SindyModel.load(CONFIG_DIR / "sindyc_model.json").coefficients
    np.testing.assert_allclose(SindyModel.load(best["model"]).coefficients, shipped, rtol=0,
                               atol=1e-9 * np.abs(shipped).max())
    assert json.loads((out / "search.json").read_text())["identify"] is True
    printed = capsys.readouterr().out
    assert "softsmith identify --set arm.pretension_n=2 --set arm.backlash_rad=0 --set" in printed


def test_identify_overrides_keep_the_last_arm_setting_and_end_with_the_recipe():
    got = identify_overrides(["arm.pretension_n=1", "controller.stsmc.k1=[2]", "arm.backlash_rad=0.5",
                              "arm.pretension_n=3", "arm.cable_stiffness_n_per_m=1500"])
    assert got == ["arm.pretension_n=3", "arm.cable_stiffness_n_per_m=1500", *MODEL_RECIPE_OVERRIDES]
    arm = load_run_config((), got).arm
    assert (arm.pretension_n, arm.backlash_rad, arm.damping_ratio) == (3, 0, 0.1)


def test_mechanics_without_identify_warn_and_identify_refuses_a_given_model(tmp_path: Path, capsys):
    assert main(["calibrate", "--identify", "--set", "model.path=x.json", "--out", str(tmp_path)]) == 2
    assert "cannot be combined with --set model.path" in capsys.readouterr().err
    rc = main(["calibrate", "--trials", "0", "--seeds", "0", "--duration", "2", "--workers", "1",
               "--set", "trajectory.spiral_s=2.5", "--set", "protocol.transient_end_s=1",
               "--param", "arm.pretension_n=1:3", "--param", "arm.backlash_rad=0:0.5", "--out", str(tmp_path)])
    assert rc == 0
    err = capsys.readouterr().err
    assert "warning: arm.pretension_n change the arm the controller's model was identified on" in err


_TINY = ["--seeds", "0", "--duration", "4", "--workers", "1", "--set", "trajectory.spiral_s=2.5", "--set",
         "protocol.transient_end_s=3", "--param", "controller.stsmc.k1=1:4:log", "--param", "arm.backlash_rad=0:0.5"]


@pytest.mark.slow
def test_an_interrupted_search_resumes_from_its_storage(tmp_path: Path):
    """Ctrl-C after N finished trials; a rerun of the same command goes on from trial N: the finished trials
    are kept as they were, the count goes on, and the best trial is the best of all (so never worse)."""
    import subprocess

    import optuna
    import psutil
    import sqlalchemy

    out = tmp_path / "cal"
    cmd = softsmith_argv("calibrate", "--trials", "5", "--out", str(out), *_TINY)
    url = f"sqlite:///{out / 'optuna.db'}"

    def complete() -> list:  # read only: the driver makes the tables (a second maker would race it)
        if not (out / "optuna.db").exists():
            return []
        try:
            storage = optuna.storages.RDBStorage(url, skip_table_creation=True)
            study = optuna.load_study(study_name="calibrate", storage=storage)
        except (KeyError, sqlalchemy.exc.OperationalError):  # tables or study not made yet
            return []
        return [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]

    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_for(lambda: len(complete()) >= 2, 240.0, "two complete trials", poll_s=0.1, between=process_running(proc))
    children = psutil.Process(proc.pid).children(recursive=True)  # the local cluster's processes
    proc.send_signal(2)  # SIGINT: Ctrl-C
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err[-2000:]
    assert "softsmith calibrate: interrupted" in err
    _, alive = psutil.wait_procs(children, timeout=15)  # the cluster's processes end with the driver
    assert not alive, [" ".join(c.cmdline()) for c in alive]
    before = {t.number: (t.params, t.value) for t in complete()}
    study = optuna.load_study(study_name="calibrate", storage=url)
    assert 2 <= len(before) < 6
    assert {t.state for t in study.trials} <= {optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.FAIL}
    best_before = min(v for _, v in before.values())
    with (out / "trials.csv").open() as fh:  # the outputs written after each trial hold what was finished
        assert {int(r["trial"]) for r in csv.DictReader(fh)} == set(before)

    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert f"resumed, {len(before)} finished trials" in proc.stderr
    after = {t.number: (t.params, t.value) for t in complete()}
    assert len(after) == 6  # the goal: the base + 5
    assert {n: after[n] for n in before} == before  # kept as they were
    assert min(set(after) - set(before)) > max(before)  # the count goes on
    best = json.loads((out / "best.json").read_text())
    assert best["score"] == min(v for _, v in after.values()) <= best_before
    assert best["trial"] == min(after, key=lambda n: (after[n][1], n))


def test_a_storage_that_cannot_be_opened_names_itself_and_nothing_is_written(tmp_path: Path, capsys):
    out = tmp_path / "cal"
    bad = f"sqlite:///{tmp_path / 'no' / 'such' / 'dir' / 'x.db'}"
    assert main(["calibrate", "--storage", bad, "--out", str(out), *_TINY]) == 2
    err = capsys.readouterr().err
    assert f"cannot open the optuna storage {bad}" in err
    assert main(["calibrate", "--storage", "postgresql://lab:secret@127.0.0.1:1/optuna", "--out", str(out),
                 *_TINY]) == 2
    err = capsys.readouterr().err
    assert "cannot open the optuna storage postgresql://lab:***@127.0.0.1:1/optuna" in err and "secret" not in err
    assert main(["calibrate", "--storage", "nonsense", "--out", str(out), *_TINY]) == 2
    assert "cannot open the optuna storage nonsense" in capsys.readouterr().err
    assert not out.exists()


def test_a_study_of_other_settings_is_refused_before_any_run(tmp_path: Path, capsys):
    import optuna

    out = tmp_path / "cal"
    out.mkdir()
    storage = optuna.storages.RDBStorage(f"sqlite:///{out / 'optuna.db'}")
    study = optuna.create_study(storage=storage, study_name="calibrate")
    study.set_user_attr("settings", {"seeds": [7], "objective": "max"})
    assert main(["calibrate", "--out", str(out), *_TINY]) == 2
    err = capsys.readouterr().err
    assert "holds a search with other settings" in err and "seeds" in err and "objective" in err
    assert sorted(p.name for p in out.iterdir()) == ["optuna.db"]


def test_target_figure_is_the_worst_rule_in_its_band():
    """The ``target`` objective by hand: each rule's value over its bound, the largest wins; <= 1 only when
    every cell is within 20 %, every spread within 3x the paper's, the low/medium paths round, and with the dead
    time cut the high gain keeps at most half its stable error and the low gain changes by less than 25 %."""
    import math

    paper = {(g, p): 10.0 for g in ("low", "medium", "high") for p in ("transient", "stable")}
    paper_std = {k: 1.0 for k in paper}
    # the cut rows: high at 0.2 of its error (0.4 of the bound), low 5 % lower (0.2 of the bound)
    cut = {("high~cut", "stable"): (2.0, 0.1, 20), ("low~cut", "stable"): (9.5, 0.1, 20)}
    cells = {**{k: (10.0, 1.0, 20) for k in paper}, **cut}
    round_paths = {"low": 0.04, "medium": 0.04, "high": 0.3}  # high's roundness is not a rule
    assert target_figure(cells, round_paths, paper, paper_std) == pytest.approx(max(1.0 / 3.0, 0.5, 0.4, 0.2))
    off = {**cells, ("medium", "stable"): (13.0, 1.0, 20)}  # +30 %: 1.5 bands
    assert target_figure(off, round_paths, paper, paper_std) == pytest.approx(1.5)
    spread = {**cells, ("high", "stable"): (10.0, 4.5, 20)}  # 4.5 > 3 x 1.0
    assert target_figure(spread, round_paths, paper, paper_std) == pytest.approx(1.5)
    triangle = {"low": 0.18, "medium": 0.04}
    assert target_figure(cells, triangle, paper, paper_std) == pytest.approx(0.18 / 0.08)
    assert target_figure({**cells, ("low", "stable"): (math.nan, 0.0, 20)}, round_paths, paper, paper_std) == math.inf
    assert target_figure(cells, {"low": 0.04}, paper, paper_std) == math.inf  # medium's roundness missing
    # the lag-cut rule: the delay does not make the high gain fail (0.8 of its error kept: 1.6 bounds), or the low
    # gain is the delay's (40 % lower with the cut: 1.6 bounds); without the cut rows the figure is inf
    assert target_figure({**cells, ("high~cut", "stable"): (8.0, 0.1, 20)}, round_paths, paper, paper_std) \
        == pytest.approx(1.6)
    assert target_figure({**cells, ("low~cut", "stable"): (6.0, 0.1, 20)}, round_paths, paper, paper_std) \
        == pytest.approx(1.6)
    assert target_figure({k: v for k, v in cells.items() if k not in cut}, round_paths, paper, paper_std) \
        == math.inf


def test_a_trials_value_of_a_searched_key_replaces_the_bases_start():
    """``--set KEY=V --param KEY=...``: V is where the search starts (trial 0), a trial's KEY its own value; the two
    are not a key given twice (which the config loader refuses)."""
    from experiments.calibration.jobs import trial_overrides

    base = ("arm.servo_tau_s=0.5", "arm.backlash_rad=0.05")
    trial = ("arm.servo_tau_s=0.3",)
    with pytest.raises(ConfigError, match="set twice"):
        load_run_config([], (*base, *trial))
    config = load_run_config([], trial_overrides(base, trial))
    assert (config.arm.servo_tau_s, config.arm.backlash_rad) == (0.3, 0.05)
    assert trial_overrides(base, ()) == list(base)
