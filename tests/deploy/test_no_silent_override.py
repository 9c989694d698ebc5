"""No silent override (docs/configuration.md): every value a user gives takes effect or is refused by name.

- a key given twice in the ``--set`` list with two values is an error naming both;
- a key a command sets itself (a grid's method and gain, ideal-loop's fitted k1, the ports of ``up --devices
  pty``) given by the user's files or overrides is refused before anything runs, naming the key, where it was
  given and both values; ``with_keys`` refuses to replace a value someone set;
- the ``SOFTSMITH_ZENOH_*`` environment: the defaults <- the environment <- the command line, per process;
- per command (``study``, ``calibrate``, ``tune``, ``demo``, ``ideal-loop``, ``up``), a ``--config`` file's value
  either reaches what the command runs or the command refuses it, naming it. (``study``:
  tests/experiments/test_study.py, ``test_a_config_files_duration_is_honoured_and_a_grid_key_refused``; ``demo``
  and ``up`` take a file's value in their end-to-end runs, tests/experiments/test_demo.py and
  tests/deploy/test_up_wiring.py.)

Oracles: the built objects and the files the commands write, compared with the values given.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
from pathlib import Path

import pytest

from common.bus import DEFAULT_ENDPOINT, ENV_CONFIG_FILE, ENV_CONNECT, ENV_LISTEN, ENV_MODE, BusConfig
from common.config import apply_overrides, given_values, refuse_given
from common.errors import ConfigError
from common.service import add_service_arguments, bus_config_from_args
from core.run.closed_loop import run_experiment
from core.run.config import RunConfig, load_run_config, with_keys, with_run
from deploy import router
from deploy.cli import build_parser, main
from deploy.health import add_alive_arguments, alive_bus_config
from deploy.launcher import note_replaced_environment


def _toml(tmp_path: Path, name: str, text: str) -> str:
    path = tmp_path / name
    path.write_text(text)
    return str(path)


# ---------------------------------------------------------------------------------------------------------
# the overrides and the keys a command sets


def test_a_key_set_twice_with_two_values_is_an_error_naming_both(capsys):
    with pytest.raises(ConfigError, match=r"arm.substeps is set twice: --set arm.substeps=5 and --set arm.substeps=6"):
        apply_overrides({}, ["arm.substeps=5", "arm.dt_s=0.02", "arm.substeps=6"])
    assert apply_overrides({}, ["arm.substeps=5", "arm.substeps=5.0"]) == {"arm": {"substeps": 5.0}}  # one value
    assert main(["experiment", "--set", "protocol.duration_s=1", "--set", "protocol.duration_s=2"]) == 2
    err = capsys.readouterr().err
    assert "protocol.duration_s=1" in err and "protocol.duration_s=2" in err


def test_given_values_name_where_each_key_was_set(tmp_path):
    a = _toml(tmp_path, "a.toml", "[arm]\nsubsteps = 5\ndt_s = 0.01\n")
    b = _toml(tmp_path, "b.toml", "[arm]\nsubsteps = 6\n")
    given = given_values([a, b], ["arm.dt_s=0.02"])
    assert given == {"arm.substeps": (6, b), "arm.dt_s": (0.02, "--set arm.dt_s=0.02")}
    refuse_given({"arm.substeps": 6.0}, given, by="x")  # the same value: fine
    with pytest.raises(ConfigError, match=rf"x sets arm.substeps = 4 itself, but {b} sets arm.substeps = 6"):
        refuse_given({"arm.substeps": 4}, given, by="x")


def test_with_keys_refuses_to_replace_a_value_someone_set():
    shipped = RunConfig()
    low = with_run(shipped, method="baseline", gain="low")  # the defaults are nobody's setting: replaced
    assert (low.predictor.enabled, low.controller.gain_factor_k1) == (False, 1.0)
    assert with_run(low, gain="low") == low  # the same value again: fine
    with pytest.raises(ConfigError, match=r"the run's gain high sets controller.gain_factor_k1 = 3.0, but the "
                                          r"config holds controller.gain_factor_k1 = 1.0"):
        with_run(low, gain="high")
    set_by_user = load_run_config([], ["controller.stsmc.k1=[4.0]"])
    with pytest.raises(ConfigError, match="controller.stsmc.k1"):
        with_keys(set_by_user, {"controller.stsmc.k1": (2.0,)}, by="a search")
    # a named variant beside the configured run (ideal-loop's delay-cut column) is allowed, and typed
    cut = with_keys(load_run_config([], ["arm.transport_delay_ticks=5"]), {"arm.transport_delay_ticks": 1}, by="cut",
                    variant=True)
    assert cut.arm.transport_delay_ticks == 1
    assert with_keys(shipped, {"controller.stsmc.k1": [2]}, by="x").controller.stsmc.k1 == (2.0,)
    with pytest.raises(ConfigError, match="unknown config key arm.substep"):
        with_keys(shipped, {"arm.substep": 3}, by="x")


def test_run_experiment_refuses_a_method_against_the_config():
    hist7 = load_run_config([], ["predictor.features.method=hist7", "protocol.duration_s=0.1"])
    assert run_experiment(hist7, seed=0, method="hist7").trace.meta["method"] == "hist7"
    with pytest.raises(ConfigError, match="predictor.features.method"):
        run_experiment(hist7, seed=0, method="ldn3")


# ---------------------------------------------------------------------------------------------------------
# the environment


def _args(add, argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add(parser)
    return parser.parse_args(argv)


ENV = {ENV_CONNECT: "tcp/10.0.0.5:7447", ENV_MODE: "peer", ENV_LISTEN: "tcp/127.0.0.1:7460",
       ENV_CONFIG_FILE: "/etc/zenoh.json5"}


def test_a_service_session_defaults_then_environment_then_command_line():
    assert bus_config_from_args(_args(add_service_arguments, []), environ={}) == BusConfig()
    from_env = bus_config_from_args(_args(add_service_arguments, []), environ=ENV)
    assert (from_env.connect, from_env.mode, from_env.listen, from_env.zenoh_config_file) == (
        ("tcp/10.0.0.5:7447",), "peer", ("tcp/127.0.0.1:7460",), "/etc/zenoh.json5")
    flagged = bus_config_from_args(_args(add_service_arguments, ["--connect", "tcp/10.0.0.9:7447"]), environ=ENV)
    assert flagged.connect == ("tcp/10.0.0.9:7447",)  # the command line wins over the environment ...
    assert (flagged.mode, flagged.zenoh_config_file) == ("peer", "/etc/zenoh.json5")  # ... for what it gives
    assert BusConfig.resolve(["tcp/10.0.0.9:7447"], ENV) == flagged  # viz resolves its session the same way
    with pytest.raises(ConfigError, match="--connect udp/127.0.0.1:7447"):
        BusConfig.resolve(["udp/127.0.0.1:7447"], {})


def test_the_router_and_the_healthcheck_put_the_command_line_first():
    assert router.listen_endpoints(None, {}) == [DEFAULT_ENDPOINT]
    assert router.listen_endpoints(None, {ENV_LISTEN: "tcp/127.0.0.1:7460, tcp/127.0.0.1:7461"}) == [
        "tcp/127.0.0.1:7460", "tcp/127.0.0.1:7461"]
    assert router.listen_endpoints(["tcp/127.0.0.1:7470"], {ENV_LISTEN: "tcp/127.0.0.1:7460"}) == ["tcp/127.0.0.1:7470"]
    check = alive_bus_config(_args(add_alive_arguments, []), ENV)
    assert (check.mode, check.connect, check.zenoh_config_file) == ("client", ("tcp/10.0.0.5:7447",),
                                                                    "/etc/zenoh.json5")
    assert alive_bus_config(_args(add_alive_arguments, ["--connect", "tcp/10.0.0.9:7447"]), ENV).connect == (
        "tcp/10.0.0.9:7447",)
    assert alive_bus_config(_args(add_alive_arguments, []), {}).connect == (DEFAULT_ENDPOINT,)


def test_up_says_which_variables_it_replaces():
    out = io.StringIO()
    assert note_replaced_environment({**ENV, "HOME": "/root"}, file=out) == sorted(ENV)
    assert all(name in out.getvalue() for name in ENV) and "not used" in out.getvalue()
    quiet = io.StringIO()
    assert note_replaced_environment({"HOME": "/root"}, file=quiet) == [] and quiet.getvalue() == ""


# ---------------------------------------------------------------------------------------------------------
# per command: a --config value takes effect or is refused by name


def test_calibrate_refuses_a_gain_in_the_config_and_runs_the_files_arm(tmp_path, capsys):
    gain = _toml(tmp_path, "gain.toml", "[controller]\ngain_factor_k1 = 2.5\n")
    out = tmp_path / "refused"
    assert main(["calibrate", "--config", gain, "--trials", "0", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "softsmith calibrate (its baseline run at low gain) sets controller.gain_factor_k1 = 1.0 itself" in err
    assert gain in err and not out.exists()
    assert main(["calibrate", "--param", "controller.gain_factor_k1=1:3", "--trials", "0", "--out", str(out)]) == 2
    assert "sets the method and gain keys itself" in capsys.readouterr().err
    # a file's arm and protocol reach every run of trial 0
    arm = _toml(tmp_path, "arm.toml", "[arm]\nbacklash_rad = 0.25\n[protocol]\nduration_s = 3.0\n"
                                      "transient_end_s = 2.0\n[trajectory]\nspiral_s = 2.5\n")
    out = tmp_path / "cal"
    assert main(["calibrate", "--config", arm, "--trials", "0", "--seeds", "0", "--workers", "1", "--param",
                 "arm.backlash_rad=0:0.5", "--out", str(out)]) == 0
    with (out / "trials.csv").open() as fh:
        (trial,) = list(csv.DictReader(fh))
    assert float(trial["arm.backlash_rad"]) == 0.25
    with (out / "runs.csv").open() as fh:
        runs = list(csv.DictReader(fh))
    assert sorted(r["gain"] for r in runs) == ["high", "low", "medium"] and all(r["error"] == "" for r in runs)
    expect = run_experiment(load_run_config([arm]), method="baseline", gain="medium", seed=0)
    medium = next(r for r in runs if r["gain"] == "medium")
    assert float(medium["stable_mm"]) == pytest.approx(expect.metrics.tracking_rms_mm["stable"], rel=1e-9)


def test_demo_refuses_a_method_in_the_config(tmp_path, capsys):
    method = _toml(tmp_path, "method.toml", "[predictor.features]\nmethod = \"hist7\"\n")
    assert main(["demo", "--config", method, "--out", str(tmp_path / "demo")]) == 2
    err = capsys.readouterr().err
    assert "softsmith demo (its ldn3 run) sets predictor.features.method" in err and method in err
    assert not (tmp_path / "demo").exists()


def _ideal_args(argv: list[str]) -> argparse.Namespace:
    top = build_parser(only="ideal-loop")
    return top.parse_args(["ideal-loop", *argv])


def test_ideal_loop_takes_the_files_law_and_refuses_what_it_sets(tmp_path):
    from experiments.ideal_loop import ArmLoop, IdealLoop, loops_from_args

    law = _toml(tmp_path, "law.toml", "[controller.stsmc]\nk2 = [0.5]\ndiscretisation = \"implicit\"\n"
                                      "[arm]\ntransport_delay_ticks = 5\ntracker_latency_ticks = 0\n"
                                      "[protocol]\nduration_s = 30.0\n")
    loops = loops_from_args(_ideal_args(["--config", law, "--gammas", "2", "--input-ratios", "1"]))
    assert loops == [IdealLoop(gamma_per_s=2.0, input_ratio=1.0, k2=0.5, discretisation="implicit", delay_ticks=5,
                               duration_s=30.0)]
    (arm_loop,) = loops_from_args(_ideal_args(["--arm", "--config", law, "--gammas", "2"]))
    assert isinstance(arm_loop, ArmLoop) and arm_loop.delay_ticks == 5 and arm_loop.config.controller.stsmc.k2 == (0.5,)
    with pytest.raises(ConfigError, match="--discretisation explicit sets controller.stsmc.discretisation"):
        loops_from_args(_ideal_args(["--config", law, "--set", "controller.stsmc.discretisation=implicit",
                                     "--discretisation", "explicit"]))
    for text, key in (("[controller.estimator]\ngamma = [5.0]\n", "controller.estimator.gamma"),
                      ("[controller.stsmc]\nk1 = [3.0]\n", "controller.stsmc.k1"),
                      ("[controller]\ngain_factor_k1 = 3.0\n", "controller.gain_factor_k1")):
        path = _toml(tmp_path, "set.toml", text)
        with pytest.raises(ConfigError, match=rf"ideal-loop sets {key} itself.*but {path} sets it"):
            loops_from_args(_ideal_args(["--config", path]))
    with pytest.raises(ConfigError, match="predictor.enabled"):
        loops_from_args(_ideal_args(["--arm", "--set", "predictor.enabled=true"]))
    with pytest.raises(ConfigError, match="--play-mm: the ideal arm's options"):
        loops_from_args(_ideal_args(["--arm", "--play-mm", "1"]))


def test_tune_takes_the_files_method_and_start_and_refuses_a_baseline(tmp_path, capsys):
    from core.run.closed_loop import run_experiment as run

    rec = run(load_run_config([], ["protocol.duration_s=16"]), method="baseline", gain="medium", seed=5)
    recording = rec.trace.save(tmp_path / "rec.npz")
    start = _toml(tmp_path, "start.toml", "[predictor.features]\nmethod = \"hist3\"\n[predictor.krlst]\n"
                                          "length_scale = 7.5\n")
    out = tmp_path / "tuned.toml"
    assert main(["tune", str(recording), "--config", start, "--trials", "1", "--warmup", "1", "--workers", "1",
                 "--out", str(out)]) == 0
    assert json.loads(out.with_suffix(".json").read_text())["method"] == "hist3"
    with open(out.with_name("tuned-trials.csv"), newline="") as fh:
        first = next(csv.DictReader(fh))
    assert float(first["length_scale"]) == 7.5  # the start row is the file's setting
    baseline = _toml(tmp_path, "baseline.toml", "[predictor]\nenabled = false\n")
    assert main(["tune", str(recording), "--config", baseline, "--out", str(tmp_path / "no.toml")]) == 2
    assert "predictor.enabled = false" in capsys.readouterr().err


def test_up_refuses_a_port_it_sets_and_a_trajectory_twice(tmp_path, capsys):
    port = _toml(tmp_path, "port.toml", "[tracker.aurora]\nport = \"/dev/ttyUSB3\"\n")
    out = tmp_path / "runs"
    assert main(["up", "--config", port, "--duration", "1", "--no-viz", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "--devices pty sets tracker.aurora.port itself" in err and port in err and "/dev/ttyUSB3" in err
    assert main(["up", "--lockstep", "--trajectory", "lissajous", "--external-reference", "--reference-trajectory",
                 "figure_eight", "--duration", "1", "--no-viz", "--out", str(out)]) == 2
    assert "--reference-trajectory figure_eight sets trajectory.name" in capsys.readouterr().err
    assert not out.exists()  # refused before a run folder, a router or a service
