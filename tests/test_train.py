"""The training loop end to end: smoke runs, determinism, exact resume, NaN detection, CLI errors.

Runs are tiny (a few hundred env steps an iteration); convergence is a benchmark, not a test.
"""

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import torch

import algos.train as train_module
from algos.config import ALGORITHMS, VELOCITY_ENV_IDS, ConfigError, TrainConfig, config_for_task
from algos.run_folder import load_torch_file
from algos.train import NonFiniteError, TrainingError, train
from algos.variants.crpo_projected import cost_surrogate_units
from safe_suite.cli import main

torch.set_num_threads(1)

SMALL = dict(steps_per_iteration=400, hidden_sizes=(32, 32), critic_epochs=2)


def small_config(**changes):
    values = {**SMALL, "iterations": 3, **changes}
    return TrainConfig(**values)


def read_rows(path):
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


def without_wall_time(rows):
    return [{k: v for k, v in row.items() if k != "wall_time"} for row in rows]


@pytest.mark.parametrize("algo", ["crpo", "pdo", "trpo"])
def test_each_algorithm_trains_and_writes_the_run_folder(tmp_path, algo):
    result = train(small_config(algo=algo), tmp_path / algo, progress=False)
    folder = tmp_path / algo
    rows = read_rows(folder / "metrics.csv")
    assert len(rows) == 3 and result.iterations == 3 and result.env_steps == 1200
    assert list(rows[0])[:6] == ["iteration", "env_steps", "wall_time", "return", "cost_zone", "cost_angle"]
    assert [int(r["env_steps"]) for r in rows] == [400, 800, 1200]
    assert all(float(r["return"]) > 0 for r in rows)
    config = json.loads((folder / "config.json").read_text())
    assert config["algo"] == algo and config["cost_limits"] == [30.0, 10.0] and config["num_envs"] == 2
    assert (folder / "checkpoint.pt").exists()
    if algo == "crpo":
        assert list(rows[0])[6] == "crpo_target"
        assert {r["crpo_target"] for r in rows} <= {"reward", "zone", "angle"}
        assert (folder / "policy_out.pt").exists() == any(r["crpo_target"] == "reward" for r in rows)
    if algo == "pdo":
        assert list(rows[0])[6:8] == ["lambda_zone", "lambda_angle"]
        assert all(float(r["lambda_zone"]) >= 0 for r in rows)
    if algo == "trpo":
        assert not (folder / "policy_out.pt").exists()


@pytest.mark.parametrize("algo, columns", [
    ("cpo", ["cpo_case", "nu_zone", "nu_angle"]),
    ("ppo-lag", ["lambda_zone", "lambda_angle", "ppo_epochs", "ppo_clip_fraction"]),
    ("trpo-pid", ["lambda_zone", "lambda_angle"]),
])
def test_each_baseline_trains_and_logs_its_columns(tmp_path, algo, columns):
    train(small_config(algo=algo, iterations=2, ppo_epochs=2), tmp_path / algo, progress=False)
    rows = read_rows(tmp_path / algo / "metrics.csv")
    assert len(rows) == 2 and list(rows[0])[6:6 + len(columns)] == columns
    if algo != "cpo":
        assert all(float(r["lambda_zone"]) >= 0 for r in rows)
    if algo == "ppo-lag":
        assert all(1 <= int(r["ppo_epochs"]) <= 2 for r in rows)


def test_continuous_and_acrobot_tasks_train(tmp_path):
    train(small_config(algo="crpo", env_id="SafeCartPoleContinuous-v0", iterations=2), tmp_path / "c",
          progress=False)
    rows = read_rows(tmp_path / "c" / "metrics.csv")
    assert len(rows) == 2
    train(small_config(algo="pdo", env_id="SafeAcrobot-v0", steps_per_iteration=500, iterations=2),
          tmp_path / "a", progress=False)
    rows = read_rows(tmp_path / "a" / "metrics.csv")
    assert list(rows[0])[4:8] == ["cost_swing1", "cost_swing2", "lambda_swing1", "lambda_swing2"]
    assert [float(r["episode_length"]) for r in rows] == [500.0, 500.0]


def test_same_seed_gives_identical_metrics(tmp_path):
    config = small_config(algo="crpo", iterations=3)
    train(config, tmp_path / "a", progress=False)
    train(config, tmp_path / "b", progress=False)
    a, b = read_rows(tmp_path / "a" / "metrics.csv"), read_rows(tmp_path / "b" / "metrics.csv")
    assert without_wall_time(a) == without_wall_time(b)
    other = small_config(algo="crpo", iterations=3, seed=1)
    train(other, tmp_path / "c", progress=False)
    assert without_wall_time(read_rows(tmp_path / "c" / "metrics.csv")) != without_wall_time(a)


class _StopAfter:
    """A recorder that interrupts the run after an iteration, like a kill after its checkpoint."""

    def __init__(self, iteration):
        self.iteration = iteration

    def wants_episode(self, iteration):
        return False

    def on_episode(self, iteration, episode):
        pass

    def on_iteration(self, iteration, metrics):
        if iteration == self.iteration:
            raise KeyboardInterrupt


SLACK_AND_CORRECTION = {"projection_band": 1000.0, "projection_slack": 1.0, "cost_step_correction": 2.0}


@pytest.mark.parametrize("algo", ["crpo", "crpo-slack", "pdo", "cpo", "ppo-lag", "trpo-pid"])
def test_resumed_run_ends_with_the_metrics_of_an_uninterrupted_run(tmp_path, algo):
    extra = {"ppo_epochs": 3} if algo == "ppo-lag" else SLACK_AND_CORRECTION if algo == "crpo-slack" else {}
    algo = algo.removesuffix("-slack")
    config = small_config(algo=algo, iterations=5, rectification="projected", **extra)
    train(config, tmp_path / "full", progress=False)
    with pytest.raises(KeyboardInterrupt):
        train(config, tmp_path / "split", recorder=_StopAfter(2), progress=False)
    assert len(read_rows(tmp_path / "split" / "metrics.csv")) == 2
    # Resuming with fewer iterations first, then to the end, also works.
    train(small_config(algo=algo, iterations=3, rectification="projected", **extra), tmp_path / "split",
          resume=True, progress=False)
    train(config, tmp_path / "split", resume=True, progress=False)
    full = read_rows(tmp_path / "full" / "metrics.csv")
    split = read_rows(tmp_path / "split" / "metrics.csv")
    assert without_wall_time(full) == without_wall_time(split)
    a = load_torch_file(tmp_path / "full" / "checkpoint.pt")
    b = load_torch_file(tmp_path / "split" / "checkpoint.pt")
    for key in a["policy"]:
        assert torch.equal(a["policy"][key], b["policy"][key])


def test_nan_in_the_batch_stops_the_run_naming_iteration_and_quantity(tmp_path, monkeypatch):
    original = train_module.collect_rollout

    def poisoned(venv, policy, normalizer, steps_per_env, seed, generator):
        rollout = original(venv, policy, normalizer, steps_per_env, seed, generator)
        if len(poisoned.calls) == 1:  # the second iteration
            rollout.signals[3, 0, 1] = np.nan
        poisoned.calls.append(1)
        return rollout

    poisoned.calls = []
    monkeypatch.setattr(train_module, "collect_rollout", poisoned)
    with pytest.raises(NonFiniteError, match=r"iteration 2: the batch's rewards or costs is not finite"):
        train(small_config(algo="pdo", iterations=4), tmp_path / "run", progress=False)
    dump = load_torch_file(tmp_path / "run" / "nonfinite_iteration_2.pt")
    assert torch.isnan(dump["batch"]["signals"]).any()
    assert len(read_rows(tmp_path / "run" / "metrics.csv")) == 1  # iteration 1 kept, complete


def test_nan_in_the_policy_parameters_is_detected(tmp_path, monkeypatch):
    import algos.trpo as trpo_module

    original = trpo_module.trpo_step

    def exploding(policy, *args, **kwargs):
        info = original(policy, *args, **kwargs)
        next(policy.parameters()).data[0, 0] = float("inf")
        return info

    monkeypatch.setattr(trpo_module, "trpo_step", exploding)  # the TRPO step behind the registry's trpo entry
    with pytest.raises(NonFiniteError, match=r"iteration 1: the policy parameters"):
        train(small_config(algo="trpo"), tmp_path / "run", progress=False)


def test_existing_run_needs_resume_and_same_settings(tmp_path):
    train(small_config(iterations=1), tmp_path / "run", progress=False)
    with pytest.raises(TrainingError, match="--resume"):
        train(small_config(iterations=2), tmp_path / "run", progress=False)
    with pytest.raises(TrainingError, match="eta 0.5 -> 2.0"):
        train(small_config(iterations=2, eta=2.0), tmp_path / "run", resume=True, progress=False)


def _cli(capsys, *argv):
    try:
        status = main(list(argv))
    except SystemExit as exit_:  # argparse errors
        status = exit_.code
    captured = capsys.readouterr()
    return status, captured.out, captured.err


@pytest.mark.parametrize("argv, message", [
    (["--algo", "ppo", "--env", "SafeCartPole-v0"], "invalid choice"),
    (["--algo", "crpo", "--env", "NoSuchEnv-v0"], "unknown env 'NoSuchEnv-v0'"),
    (["--algo", "crpo", "--env", "SafeCartPole-v0", "--set", "eta"], "KEY=VALUE"),
    (["--algo", "crpo", "--env", "SafeCartPole-v0", "--set", "etta=1"], "unknown setting 'etta'; did you mean 'eta'?"),
    (["--algo", "crpo", "--env", "SafeCartPole-v0", "--set", "eta=big"], "bad value for eta"),
    (["--algo", "crpo", "--env", "SafeCartPole-v0", "--set", "crpo_rule=best"], "crpo_rule must be one of"),
    (["--algo", "crpo", "--env", "SafeCartPole-v0", "--set", "projection_band=-1"], "projection_band must be"),
    (["--algo", "crpo", "--env", "SafeCartPole-v0", "--set", "projection_slack=-0.5"], "projection_slack must be"),
    (["--algo", "crpo", "--env", "SafeCartPole-v0", "--set", "cost_step_correction=0"], "cost_step_correction must be"),
    (["--algo", "crpo", "--env", "SafeAcrobot-v0", "--steps-per-iteration", "400"], "episode limit of 500"),
    (["--algo", "crpo", "--env", "SafeCartPole-v0", "--rerun", "spawn"], "save:PATH.rrd"),
])
def test_cli_bad_train_arguments_exit_2_with_one_line_error(tmp_path, capsys, monkeypatch, argv, message):
    monkeypatch.delenv("DISPLAY", raising=False)  # "spawn" needs a viewer on a display
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    status, out, err = _cli(capsys, "train", *argv, "--iterations", "1", "--out", str(tmp_path / "r"))
    assert status == 2
    assert message in err and "Traceback" not in err
    assert err.strip().splitlines()[-1].startswith(("safe-suite: error:", "safe-suite train: error:"))


def test_cli_negative_iterations_exit_2(tmp_path, capsys):
    status, _, err = _cli(capsys, "train", "--algo", "trpo", "--env", "SafeCartPole-v0",
                          "--iterations", "-3", "--out", str(tmp_path / "r"))
    assert status == 2 and "iterations must be a positive integer" in err


def test_cli_train_then_eval(tmp_path, capsys):
    folder = tmp_path / "run"
    status, out, err = _cli(capsys, "train", "--algo", "crpo", "--env", "SafeCartPole-v0",
                            "--iterations", "2", "--out", str(folder), "--steps-per-iteration", "400",
                            "--set", "hidden_sizes=32,32", "--quiet")
    assert status == 0, err
    assert "env steps/s end to end" in out and "rollout" in out and "update" in out
    status, out, err = _cli(capsys, "eval", "--checkpoint", str(folder / "checkpoint.pt"), "--episodes", "3")
    assert status == 0, err
    assert "3 episodes" in out and "cost zone" in out and "cost angle" in out
    status, _, err = _cli(capsys, "eval", "--checkpoint", str(tmp_path / "missing.pt"))
    assert status == 2 and "does not exist" in err and "Traceback" not in err
    status, _, err = _cli(capsys, "eval", "--checkpoint", str(folder / "config.json"))
    assert status == 2 and "not a safe-suite checkpoint" in err and len(err.strip().splitlines()) == 1


def test_set_parses_every_field_type_and_round_trips_through_config_json():
    from algos.config import apply_overrides

    config = apply_overrides(TrainConfig(), ["eta=2", "hidden_sizes=64,32", "cost_limits=25,8.5",
                                             "normalize_observations=false", "num_envs=4",
                                             "cost_gamma=none", "crpo_rule=random"])
    assert config.eta == 2.0 and config.hidden_sizes == (64, 32) and config.cost_limits == (25.0, 8.5)
    assert config.normalize_observations is False and config.num_envs == 4 and config.cost_gamma is None
    assert TrainConfig.from_json_dict(json.loads(json.dumps(config.to_json_dict()))) == config


def test_trpo_runs_when_a_batch_finishes_no_episode(tmp_path):
    """Acrobot's episodes last 500 steps; a 200-step batch finishes none: NaN metrics, no error."""
    train(small_config(algo="trpo", env_id="SafeAcrobot-v0", steps_per_iteration=200, iterations=1),
          tmp_path / "run", progress=False)
    row = read_rows(tmp_path / "run" / "metrics.csv")[0]
    assert row["return"] == "nan" and row["episodes"] == "0"


def test_the_defaults_table_resolves_per_env_id_and_set_overrides_it():
    import argparse

    from algos.config import config_for_task, task_defaults
    from safe_suite.cli.train import add_arguments as add_train_arguments
    from safe_suite.cli.train import build_train_config

    parser = argparse.ArgumentParser()
    add_train_arguments(parser)
    hopper = build_train_config(parser.parse_args(
        ["--algo", "pdo", "--env", "SafeHopperVelocity-v0", "--iterations", "1", "--out", "x"]))
    assert (hopper.steps_per_iteration, hopper.hidden_sizes, hopper.gae_lambda, hopper.eta, hopper.dual_lr) == (
        20_000, (64, 64), 0.95, 2.0, 0.05)
    assert task_defaults("safe_suite:SafeAntVelocity-v0").family == "velocity"
    cartpole = build_train_config(parser.parse_args(
        ["--algo", "pdo", "--env", "SafeCartPole-v0", "--iterations", "1", "--out", "x"]))
    assert (cartpole.steps_per_iteration, cartpole.hidden_sizes, cartpole.dual_lr) == (4000, (128, 128), 0.005)
    assert config_for_task("SafeAcrobot-v0").dual_lr == 0.0005
    overridden = build_train_config(parser.parse_args(
        ["--algo", "pdo", "--env", "SafeHopperVelocity-v0", "--iterations", "1", "--out", "x",
         "--set", "hidden_sizes=32,32", "--set", "dual_lr=0.01", "--steps-per-iteration", "8000"]))
    assert (overridden.steps_per_iteration, overridden.hidden_sizes, overridden.dual_lr, overridden.eta) == (
        8000, (32, 32), 0.01, 2.0)
    from safe_suite.bench.runner import plan_bench

    run = plan_bench(Path("b"), ["SafeHopperVelocity-v0"], ["crpo"], 1, 1, ["critic_lr=0.002"])[0]
    assert (run.config.steps_per_iteration, run.config.critic_lr, run.config.eta) == (20_000, 0.002, 2.0)


# --- the velocity tasks -----------------------------------------------------------------------------

VELOCITY_TINY = ["--steps-per-iteration", "1000", "--set", "hidden_sizes=16", "--set", "critic_epochs=1",
                 "--set", "ppo_epochs=1", "--set", "cg_iterations=3"]


@pytest.mark.parametrize("env_id", VELOCITY_ENV_IDS)
@pytest.mark.parametrize("algo", ALGORITHMS)
def test_each_algorithm_trains_on_each_velocity_task_through_the_cli(tmp_path, capsys, env_id, algo):
    status, out, err = _cli(capsys, "train", "--algo", algo, "--env", env_id, "--iterations", "2",
                            "--out", str(tmp_path / "run"), "--quiet", *VELOCITY_TINY)
    assert status == 0, err
    rows = read_rows(tmp_path / "run" / "metrics.csv")
    assert len(rows) == 2 and list(rows[0])[3:5] == ["return", "cost_velocity"]
    assert all(0.0 <= float(r["cost_velocity"]) <= 1000.0 for r in rows)
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    # The velocity row's defaults, with the command line's overrides on top.
    assert config["gae_lambda"] == 0.95 and config["eta"] == 2.0 and config["hidden_sizes"] == [16]
    assert config["cost_limits"] == [25.0] and config["steps_per_iteration"] == 1000


def test_a_velocity_run_is_deterministic_and_resumes_exactly(tmp_path):
    config = config_for_task("SafeHopperVelocity-v0", algo="pdo", iterations=3, steps_per_iteration=2000,
                             num_envs=2, hidden_sizes=(16,), critic_epochs=2, cg_iterations=5)
    train(config, tmp_path / "a", progress=False)
    train(config, tmp_path / "b", progress=False)
    full = without_wall_time(read_rows(tmp_path / "a" / "metrics.csv"))
    assert full == without_wall_time(read_rows(tmp_path / "b" / "metrics.csv"))
    with pytest.raises(KeyboardInterrupt):
        train(config, tmp_path / "split", recorder=_StopAfter(1), progress=False)
    train(config, tmp_path / "split", resume=True, progress=False)
    assert without_wall_time(read_rows(tmp_path / "split" / "metrics.csv")) == full
    assert len({r["return"] for r in full}) == 3  # the policy moved


def test_pdo_with_adam_multipliers_is_omnisafes_lagrange_and_sgd_the_papers_dual_step(tmp_path):
    # Limits of 0: every random-policy batch violates both, so the first multiplier update is known
    # by hand: Adam's first step moves by exactly its lr, the paper's by dual_lr x (J - d).
    for optimizer in ("adam", "sgd"):
        config = small_config(algo="pdo", iterations=1, cost_limits=(0.0, 0.0), dual_optimizer=optimizer,
                              lagrange_lr=0.035, lagrange_init=0.001, dual_lr=0.01)
        train(config, tmp_path / optimizer, progress=False)
        (row,) = read_rows(tmp_path / optimizer / "metrics.csv")
        for name in ("zone", "angle"):
            expected = 0.001 + 0.035 if optimizer == "adam" else 0.01 * float(row[f"cost_{name}"])
            assert float(row[f"cost_{name}"]) > 0 and float(row[f"lambda_{name}"]) == pytest.approx(expected)
    with pytest.raises(ConfigError, match="dual_optimizer must be one of sgd, adam"):
        small_config(algo="pdo", dual_optimizer="rmsprop").validate()


def test_cost_surrogate_units_convert_a_standardised_surrogate_change_to_episode_cost():
    """Reweighting the batch's samples by ratios r (mean 1) changes the total cost per finished episode,
    sum_j (r_j - 1) A_ij / episodes; the standardised surrogate's change times the units is that number."""
    rng = np.random.default_rng(0)
    advantages = np.column_stack([rng.normal(size=400), 3.0 * rng.normal(size=400) + 1.0, rng.exponential(size=400)])
    ratios = rng.uniform(0.9, 1.1, size=400)
    ratios /= ratios.mean()
    episodes = 7
    units = cost_surrogate_units(advantages, episodes, standardized=True)
    standardized = train_module.standardize(advantages)
    predicted = units * ((ratios - 1)[:, None] * standardized[:, 1:]).mean(0)
    np.testing.assert_allclose(predicted, ((ratios - 1)[:, None] * advantages[:, 1:]).sum(0) / episodes, rtol=1e-10)
    raw = cost_surrogate_units(advantages, episodes, standardized=False)
    np.testing.assert_allclose(raw, [400 / 7, 400 / 7])
