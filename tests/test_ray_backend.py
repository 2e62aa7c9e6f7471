"""``safe-suite bench --backend ray`` on a real local Ray cluster: same results as local, retries, errors."""

from __future__ import annotations

import csv
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from algos.config import TrainConfig
from algos.run_folder import RunFolder, inspect_run
from safe_suite.bench import ray_backend
from safe_suite.cli import main

ray = pytest.importorskip("ray")

TINY = ["--set", "steps_per_iteration=400", "--quiet"]


def metrics_without_wall_time(run_dir: Path) -> list[dict[str, str]]:
    with open(run_dir / "metrics.csv", newline="") as handle:
        return [{k: v for k, v in row.items() if k != "wall_time"} for row in csv.DictReader(handle)]


def run_folders(out: Path) -> list[Path]:
    return sorted(p.relative_to(out) for p in out.glob("*/*/seed_*"))


def test_ray_backend_gives_the_local_backends_layout_and_numbers(tmp_path):
    common = ["--algos", "crpo,pdo", "--seeds", "2", "--iterations", "2", "--jobs", "2", *TINY]
    local, distributed = tmp_path / "local", tmp_path / "ray"
    assert main(["bench", *common, "--out", str(local)]) == 0
    assert main(["bench", *common, "--out", str(distributed), "--backend", "ray"]) == 0
    assert run_folders(local) == run_folders(distributed) and len(run_folders(local)) == 4
    for relative in run_folders(local):
        assert sorted(p.name for p in (distributed / relative).iterdir()) == sorted(
            p.name for p in (local / relative).iterdir())
        assert metrics_without_wall_time(local / relative) == metrics_without_wall_time(distributed / relative)
    assert not (distributed / ray_backend.TOKEN_FILE).exists()
    # A second run skips everything, as on the local backend.
    assert main(["bench", *common, "--out", str(distributed), "--backend", "ray"]) == 0


def _ray_task_pids() -> list[int]:
    import psutil

    pids = []
    for process in psutil.process_iter(["pid", "cmdline"]):
        cmdline = " ".join(process.info["cmdline"] or [])
        if cmdline.startswith("ray::_train_task"):
            pids.append(process.info["pid"])
    return pids


def test_a_killed_ray_worker_is_retried_and_the_bench_completes(tmp_path):
    out = tmp_path / "bench"
    command = [sys.executable, "-m", "safe_suite", "bench", "--backend", "ray", "--algos", "trpo", "--seeds", "2",
               "--iterations", "6", "--jobs", "2", "--out", str(out), *TINY]
    bench = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    killed = None
    deadline = time.monotonic() + 240
    try:
        while killed is None and time.monotonic() < deadline and bench.poll() is None:
            started = [p for p in out.glob("*/*/seed_*/metrics.csv") if p.stat().st_size > 0]
            pids = _ray_task_pids()
            if started and pids:
                killed = pids[0]
                os.kill(killed, signal.SIGKILL)
            time.sleep(0.2)
        output, _ = bench.communicate(timeout=300)
    finally:
        if bench.poll() is None:
            bench.kill()
    assert killed is not None, "no Ray task process was found to kill"
    assert bench.returncode == 0, output
    for seed in (0, 1):
        rows = metrics_without_wall_time(out / "SafeCartPole-v0" / "trpo" / f"seed_{seed}")
        assert [int(r["iteration"]) for r in rows] == list(range(1, 7))


def test_a_task_without_the_shared_folder_returns_its_files(tmp_path):
    config = TrainConfig(algo="trpo", seed=0, iterations=1, steps_per_iteration=400)
    token = tmp_path / ray_backend.TOKEN_FILE
    token.write_text("the driver's token")
    files = ray_backend._train_task(config.to_json_dict(), str(tmp_path / "unseen"), str(token), "another token", {})
    assert {"config.json", "metrics.csv", "checkpoint.pt"} <= set(files)
    assert not (tmp_path / "unseen").exists()
    ray_backend.write_returned_files(tmp_path / "written", files)
    assert len(metrics_without_wall_time(tmp_path / "written")) == 1
    assert inspect_run(tmp_path / "written", config).state == "finished"


def test_returned_files_replace_a_stale_error_and_leave_the_lock_alone(tmp_path):
    # The task trained the run to its end on a node without the bench folder; the driver's copy
    # still holds the error.txt of an earlier attempt, which would make the run read as failed.
    trained = tmp_path / "trained"
    config = TrainConfig(algo="trpo", seed=0, iterations=1, cost_limits=(30.0, 10.0))
    folder = RunFolder(trained)
    manifest = folder.start(config)
    folder.write_derived([{"iteration": 1, "env_steps": 400, "wall_time": 1.0, "return": 9.0,
                           "cost_zone": 0.0, "cost_angle": 0.0}], None)
    folder.finish(manifest, 1)
    (trained / ".lock").write_text("999\n")
    files = ray_backend._folder_files(trained)
    assert ".lock" not in files and {"config.json", "run.json", "metrics.csv"} <= set(files)

    driver = tmp_path / "driver"
    driver.mkdir()
    RunFolder(driver).write_error("RuntimeError: the earlier attempt", "trace")
    (driver / ".lock").write_text("123\n")
    ray_backend.write_returned_files(driver, files)
    assert not (driver / "error.txt").exists()
    assert (driver / ".lock").read_text() == "123\n"
    assert inspect_run(driver, config).state == "finished"
    assert not list(driver.glob(".*.tmp"))


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


CONNECT_BOUND_S = 10.0


@pytest.mark.parametrize("address", ["127.0.0.1:{free_port}", "10.255.255.1:6379"])
def test_a_cluster_address_that_does_not_answer_fails_within_the_bound_with_one_line_naming_it(address):
    # 10.255.255.1 is unroutable on most networks (the probe times out); where a sandbox answers
    # every TCP connect, ray.init would retry for ever and the bounded wait ends it. Run in a child
    # process: a ray.init left waiting in a thread must not share a process with the other tests.
    address = address.format(free_port=_free_port())
    script = (
        "import sys\n"
        "from safe_suite.bench.ray_backend import RayExecutor\n"
        "try:\n"
        f"    RayExecutor(address={address!r}, connect_timeout_s={CONNECT_BOUND_S}).run_all([], lambda: None)\n"
        "except Exception as error:\n"
        "    print(type(error).__name__, error, sep=': ')\n"
        "    sys.exit(1)\n"
    )
    started = time.monotonic()
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=CONNECT_BOUND_S + 60)
    elapsed = time.monotonic() - started
    assert done.returncode == 1, done.stdout + done.stderr
    (line,) = done.stdout.strip().splitlines()
    assert line.startswith(f"RayConnectionError: cannot connect to the Ray cluster at {address}: ")
    assert "--ray-address" in line
    assert elapsed < CONNECT_BOUND_S + 15  # the bound, plus starting Python and importing Ray
    assert ray_backend.CONNECT_TIMEOUT_S <= 30


def test_backend_ray_without_ray_installed_says_how_to_install(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # makes `import ray` raise ImportError
    assert main(["bench", "--backend", "ray", "--out", str(tmp_path), "--quiet"]) == 2
    assert "pip install -e '.[ray]'" in capsys.readouterr().err


@pytest.mark.parametrize("address, expected", [
    ("10.0.0.5:6379", ("10.0.0.5", 6379)),
    ("ray://head.example:10001", ("head.example", 10001)),
    ("[::1]:6379", ("::1", 6379)),
    ("auto", None),
    ("head.example", None),
])
def test_split_address_reads_host_and_port_of_every_address_form(address, expected):
    assert ray_backend.split_address(address) == expected
