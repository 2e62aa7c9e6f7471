"""The ``safe-suite`` dispatcher and the commands' shared conventions: help, version, envs, closed stdout,
record's kept files, eval's message for a run's other files."""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import re
from pathlib import Path

import gymnasium
import pytest

import safe_suite
from algos.config import ALGORITHMS
from safe_suite.cli import COMMANDS, command_module, main

ROOT = Path(__file__).resolve().parents[1]


def _exit_status(capsys, *argv: str) -> tuple[int, str, str]:
    """``main(argv)``'s status (or its SystemExit code) with what it printed."""
    try:
        status = main(list(argv))
    except SystemExit as exit_info:
        status = exit_info.code
    captured = capsys.readouterr()
    return status, captured.out, captured.err


def test_every_command_module_exposes_help_add_arguments_and_run():
    for name in COMMANDS:
        module = command_module(name)
        assert isinstance(module.HELP, str) and module.HELP, name
        parser = argparse.ArgumentParser()
        module.add_arguments(parser)
        assert callable(module.run), name


def test_help_names_every_algorithm_and_the_velocity_ids(capsys):
    status, out, _ = _exit_status(capsys, "--help")
    assert status == 0
    text = " ".join(out.split())  # argparse wraps lines
    for algo in ALGORITHMS:
        assert algo in text, algo
    for env_id in safe_suite.ENV_IDS:
        assert env_id in text, env_id
    assert "Hopper" in text and "Humanoid" in text and "CRPO / PDO / TRPO" not in text
    for name in COMMANDS:
        assert re.search(rf"^\s+{name}\s", out, re.MULTILINE), name

    status, out, _ = _exit_status(capsys, "train", "--help")
    assert status == 0
    description = " ".join(out.split("options:")[0].split())
    assert all(algo in description for algo in ALGORITHMS) and "velocity-constrained robot" in description
    assert "SafeHopperVelocity-v0" in " ".join(out.split())  # the --env help names a velocity id


def test_version_is_the_installed_distributions_and_the_changelogs(capsys):
    pyproject = (ROOT / "pyproject.toml").read_text()
    version = re.search(r'^version = "([^"]+)"$', pyproject, re.MULTILINE).group(1)
    assert version == "0.2.0"
    assert safe_suite.__version__ == importlib.metadata.version("safe_suite") == version, (
        "the installed metadata is older than pyproject.toml: pip install -e . --no-deps --no-build-isolation")
    status, out, _ = _exit_status(capsys, "--version")
    assert status == 0 and out.strip() == f"safe-suite {version}"
    changelog = (ROOT / "CHANGELOG.md").read_text()
    assert f"## {version}" in changelog and "## 0.1.0" in changelog
    assert "velocity" in pyproject.split("description = ")[1].splitlines()[0]


def test_envs_lists_every_id_with_its_action_space_episode_limit_costs_and_limits(capsys):
    status, out, err = _exit_status(capsys, "envs")
    assert status == 0, err
    lines = out.strip().splitlines()
    assert lines[0].split()[:2] == ["id", "actions"] and set(lines[1]) <= {"-", " "}
    rows = {line.split()[0]: line for line in lines[2:]}
    assert list(rows) == list(safe_suite.ALL_ENV_IDS)
    status, out, _ = _exit_status(capsys, "envs", "--json")
    assert status == 0
    listed = {row["id"]: row for row in json.loads(out)}
    assert list(listed) == list(safe_suite.ALL_ENV_IDS)
    for env_id in safe_suite.ALL_ENV_IDS:
        env = gymnasium.make(env_id)
        task, limit, space = env.unwrapped, env.spec.max_episode_steps, env.action_space
        env.close()
        names, limits = list(task.cost_names), [float(d) for d in task.cost_limits]
        assert (listed[env_id]["cost_names"], listed[env_id]["cost_limits"]) == (names, limits)
        assert listed[env_id]["episode_limit"] == limit
        cells = rows[env_id]
        assert ", ".join(names) in cells and ", ".join(f"{d:g}" for d in limits) in cells
        assert f"{limit} steps" in cells
        kind = type(space).__name__
        assert listed[env_id]["actions"].startswith(kind) and listed[env_id]["actions"] in cells
    assert listed["SafeHopperVelocity-v0"]["actions"] == "Box(-1, 1, (3,))"
    assert listed["SafeCartPole-v0"]["actions"] == "Discrete(2)"
    assert listed["SafePointGoal1-v0"]["cost_names"] == ["cost"] and listed["SafePointGoal1-v0"]["episode_limit"] == 1000


def test_record_out_keeps_an_existing_recording_and_names_the_file_written(tmp_path, capsys):
    old = tmp_path / "cartpole.rrd"
    old.write_bytes(b"an earlier recording")
    status, out, err = _exit_status(capsys, "record", "--env", "SafeCartPole-v0", "--episodes", "1", "--out", str(old))
    assert status == 0, err
    second = tmp_path / "cartpole-2.rrd"
    assert old.read_bytes() == b"an earlier recording" and second.stat().st_size > 1000
    assert f"{old} exists and is kept" in err and str(second) in err
    assert out.strip().splitlines()[-1].startswith(f"wrote {second} ")
    status, out, err = _exit_status(capsys, "record", "--env", "SafeCartPole-v0", "--episodes", "1", "--out", str(old))
    assert status == 0 and f"wrote {tmp_path / 'cartpole-3.rrd'} " in out
    assert old.read_bytes() == b"an earlier recording"
    # A fresh name is written as given, with no note.
    status, out, err = _exit_status(capsys, "record", "--env", "SafeCartPole-v0", "--out", str(tmp_path / "new.rrd"))
    assert status == 0 and "kept" not in err and f"wrote {tmp_path / 'new.rrd'} " in out


@pytest.mark.parametrize("name, what", [("config.json", "the run's settings"), ("metrics.csv", "metrics")])
def test_eval_of_a_run_folders_other_file_says_what_it_is_and_what_eval_reads(tmp_path, capsys, name, what):
    run = tmp_path / "run"
    run.mkdir()
    (run / name).write_text("{}\n")
    status, _, err = _exit_status(capsys, "eval", "--checkpoint", str(run / name))
    assert status == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert what in err and "not a policy" in err
    assert "checkpoint.pt" in err and "policy_out.pt" in err and f"run folder {run}" in err
    assert "0.2" not in err  # no "files written before safe-suite 0.2"
