"""``softsmith refine``: the factors act on the predictor's settings as documented (oracle: the values by hand), the
score is the mean tracking error of the runs (inf when one failed), and a short search writes a ``best.toml`` that
the config loader reads back to the refined settings, trial 0 being the config itself."""

from __future__ import annotations

import json
import math

import pytest

from common.errors import ConfigError
from core.run.config import RunConfig, load_run_config
from deploy.cli import main
from experiments.refine import FACTORS, refined_predictor, trial_value


def test_factors_of_one_leave_the_predictor_as_it_is():
    params = RunConfig().predictor
    assert refined_predictor(params, dict.fromkeys(FACTORS, 1.0)) == params


def test_each_factor_scales_what_it_names():
    params = RunConfig().predictor
    factors = {**dict.fromkeys(FACTORS, 1.0), "length_scale": 1.5, "one_minus_forgetting": 0.5, "pose_scale": 0.8}
    out = refined_predictor(params, factors)
    assert out.krlst.length_scale == pytest.approx(1.5 * params.krlst.length_scale)
    assert 1.0 - out.krlst.forgetting == pytest.approx(0.5 * (1.0 - params.krlst.forgetting))
    assert out.krlst.regularization == params.krlst.regularization
    assert out.normalisation.pose_scale == pytest.approx(tuple(0.8 * v for v in params.normalisation.pose_scale))
    assert out.normalisation.velocity_scale == params.normalisation.velocity_scale


def test_the_score_is_the_mean_of_both_phases_and_a_failed_run_is_inf():
    rows = [{"transient": 10.0, "stable": 12.0}, {"transient": 8.0, "stable": 6.0}]
    assert trial_value(rows) == pytest.approx(9.0)
    assert trial_value([*rows, {"transient": None, "stable": None}]) == math.inf
    assert trial_value([]) == math.inf


def test_bad_arguments_are_refused_by_name(tmp_path, capsys):
    assert main(["refine", "--gains", "fast", "--out", str(tmp_path / "a")]) == 2
    assert "--gains" in capsys.readouterr().err
    assert main(["refine", "--method", "baseline", "--out", str(tmp_path / "b")]) == 2
    assert "learned predictor" in capsys.readouterr().err
    assert main(["refine", "--spread", "2", "--out", str(tmp_path / "c")]) == 2
    assert "--spread" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())  # nothing written


def test_a_short_search_writes_settings_the_config_reads_back(tmp_path):
    out = tmp_path / "refine"
    rc = main(["refine", "--method", "ldn3", "--gains", "medium", "--seeds", "100", "--trials", "2",
               "--duration", "3", "--set", "protocol.transient_end_s=1.5", "--set", "trajectory.spiral_s=2.5",
               "--workers", "1", "--out", str(out)])
    assert rc == 0
    best = json.loads((out / "best.json").read_text())
    rows = (out / "trials.csv").read_text().splitlines()
    assert len(rows) == 1 + 3 and rows[1].startswith("0,")  # trial 0 (the config) and the two sampled ones
    refined = load_run_config([out / "best.toml"]).predictor
    base = load_run_config().predictor
    assert refined == refined_predictor(base, best["factors"])
    assert all(run["error"] == "" for run in best["runs"]) and len(best["runs"]) == 1


def test_the_horizon_flag_and_a_set_of_the_same_key_must_agree(tmp_path):
    with pytest.raises(ConfigError, match="predictor.horizon_ticks"):
        from core.run.flags import flag_settings

        class Args:
            horizon = "9"
            config: list = []
            overrides = ["predictor.horizon_ticks=7"]

        from common.config import alias_overrides

        alias_overrides(flag_settings(Args), Args.overrides)
