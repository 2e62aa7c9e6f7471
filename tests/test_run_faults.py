"""Faults injected on purpose into run and bench folders: what each leaves behind (algos.run_folder).

One test or more per numbered item of the "Results you can trust" issue: stale settings (1), two
commands on one folder (2), a corrupted checkpoint (3), hostile files (4), the order of writes (6),
signals (7), file-system errors (8), bad paths and ids (9), file modes (10), sweeps and duplicates
(11), recording a resumed run (12). Runs are tiny; the report's side of (1) and (5) is in
test_report_faults.py, the envs' (14, 15) in test_env_faults.py.
"""

from __future__ import annotations

import csv
import errno
import io
import json
import os
import signal
import stat
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest
import torch

import algos.run_folder as run_folder
from algos.config import ConfigError, TrainConfig, config_for_task
from algos.run_folder import CorruptFile, FolderLock, FolderLocked, RunFolder, load_torch_file, save_torch_file
from algos.train import TrainingError, train
from safe_suite.bench.runner import Sweep, plan_bench
from safe_suite.cli import main

torch.set_num_threads(1)

SMALL = dict(steps_per_iteration=400, hidden_sizes=(16, 16), critic_epochs=1)
TINY_BENCH = ["--set", "steps_per_iteration=400", "--set", "hidden_sizes=16,16", "--set", "critic_epochs=1",
              "--jobs", "1", "--quiet"]
REPO = Path(__file__).resolve().parents[1]


def small_config(**changes) -> TrainConfig:
    """A tiny run of the task's defaults (as the CLI builds it: ``config_for_task``)."""
    values = {**SMALL, "iterations": 3, **changes}
    return config_for_task(values.pop("env_id", "SafeCartPole-v0"), **values)


def rows(folder: Path) -> list[dict[str, str]]:
    with open(folder / "metrics.csv", newline="") as handle:
        return list(csv.DictReader(handle))


def without_wall_time(table: list[dict[str, str]]) -> list[dict[str, str]]:
    return [{k: v for k, v in row.items() if k != "wall_time"} for row in table]


def cli(capsys, *argv: str) -> tuple[int, str, str]:
    status = main(list(argv))
    captured = capsys.readouterr()
    return status, captured.out, captured.err


def one_line(text: str) -> bool:
    return len(text.strip().splitlines()) == 1 and "Traceback" not in text


# --- 1. stale settings --------------------------------------------------------------------------------


def test_bench_with_other_settings_stops_naming_the_run_and_keys_then_overwrite_retrains(tmp_path, capsys):
    out = tmp_path / "bench"
    base = ["bench", "--algos", "pdo", "--iterations", "2", "--out", str(out), *TINY_BENCH, "--seeds", "1"]
    assert cli(capsys, *base)[0] == 0
    run = out / "SafeCartPole-v0" / "pdo" / "seed_0"
    before = (run / "metrics.csv").read_bytes()

    status, out_text, err = cli(capsys, *base, "--set", "dual_lr=0.05")
    assert status == 2 and one_line(err), err
    assert "SafeCartPole-v0/pdo/seed_0" in err and "dual_lr 0.005 -> 0.05" in err
    assert "--overwrite" in err and "another --out" in err
    assert (run / "metrics.csv").read_bytes() == before  # nothing trained, nothing reported

    status, _, err = cli(capsys, *base, "--set", "steps_per_iteration=800")
    assert status == 2 and "steps_per_iteration 400 -> 800" in err

    status, _, err = cli(capsys, *base, "--set", "dual_lr=0.05", "--overwrite")
    assert status == 0, err
    assert json.loads((run / "config.json").read_text())["dual_lr"] == 0.05
    assert (run / "metrics.csv").read_bytes() != before


def test_a_run_folder_from_another_version_is_refused_naming_its_unknown_key(tmp_path, capsys):
    """A config.json with a setting this version lacks (a folder trained by a newer checkout): one short line that
    names the key, not the whole list of valid keys once per folder."""
    out = tmp_path / "bench"
    base = ["bench", "--algos", "trpo", "--iterations", "1", "--out", str(out), *TINY_BENCH, "--seeds", "2"]
    assert cli(capsys, *base)[0] == 0
    for seed in (0, 1):
        path = out / "SafeCartPole-v0" / "trpo" / f"seed_{seed}" / "config.json"
        path.write_text(json.dumps({**json.loads(path.read_text()), "newer_setting": 1.0}))
    status, _, err = cli(capsys, *base)
    assert status == 2 and one_line(err), err
    assert err.count("newer_setting") == 2 and "another version" in err and "valid keys" not in err
    assert len(err) < 800, err


def test_raising_iterations_extends_a_finished_run_and_the_manifest_says_so(tmp_path, capsys):
    out = tmp_path / "bench"
    base = ["bench", "--algos", "trpo", "--out", str(out), *TINY_BENCH, "--seeds", "1"]
    assert cli(capsys, *base, "--iterations", "2")[0] == 0
    run = out / "SafeCartPole-v0" / "trpo" / "seed_0"
    first = rows(run)
    status, _, err = cli(capsys, *base, "--iterations", "3")
    assert status == 0, err
    extended = rows(run)
    assert len(extended) == 3 and without_wall_time(extended[:2]) == without_wall_time(first)
    manifest = run_folder.read_manifest(run)
    assert manifest.finished_at == [2, 3] and manifest.extended_from == 2
    assert run_folder.inspect_run(run).extended_from == 2
    # Lowering it again would report fewer iterations than the run has: refused.
    status, _, err = cli(capsys, *base, "--iterations", "2")
    assert status == 2 and "iterations 3 done -> 2" in err


def test_resume_with_other_settings_names_the_keys(tmp_path):
    train(small_config(iterations=1), tmp_path / "run", progress=False)
    with pytest.raises(TrainingError, match=r"critic_lr 0.003 -> 0.01; eta 0.5 -> 2.0"):
        train(small_config(iterations=2, eta=2.0, critic_lr=0.01), tmp_path / "run", resume=True, progress=False)


# --- 2. two commands, one folder ---------------------------------------------------------------------


def test_a_locked_run_folder_refuses_a_second_command_naming_the_holder(tmp_path, capsys):
    folder = tmp_path / "run"
    with FolderLock(folder):
        with pytest.raises(FolderLocked, match=f"pid {os.getpid()}"):
            train(small_config(iterations=1), folder, progress=False)
        status, _, err = cli(capsys, "train", "--algo", "trpo", "--env", "SafeCartPole-v0", "--iterations", "1",
                             "--out", str(folder), "--set", "hidden_sizes=16,16", "--quiet")
        assert status == 2 and one_line(err) and f"pid {os.getpid()}" in err
    assert not (folder / "config.json").exists()  # the refused command wrote nothing
    train(small_config(iterations=1), folder, progress=False)  # released: works


def test_a_second_bench_on_a_locked_bench_folder_exits_2_before_training(tmp_path, capsys):
    out = tmp_path / "bench"
    holder = subprocess.Popen([sys.executable, "-c", (
        "import sys, time; from algos.run_folder import FolderLock\n"
        f"lock = FolderLock({str(out)!r}); print('locked', flush=True); time.sleep(60)")],
        stdout=subprocess.PIPE, text=True, cwd=REPO)
    try:
        assert holder.stdout.readline().strip() == "locked"
        status, _, err = cli(capsys, "bench", "--algos", "trpo", "--iterations", "1", "--out", str(out),
                             *TINY_BENCH, "--seeds", "1")
        assert status == 2 and one_line(err) and f"pid {holder.pid}" in err
        assert not (out / "SafeCartPole-v0").exists()
    finally:
        holder.kill()
        holder.wait()


# --- 3. corrupted checkpoint -------------------------------------------------------------------------


def _overwrite_middle(path: Path, count: int = 2000) -> None:
    data = bytearray(path.read_bytes())
    middle = len(data) // 2
    data[middle:middle + count] = os.urandom(count)
    path.write_bytes(bytes(data))


def test_a_corrupted_checkpoint_is_refused_on_resume_naming_the_file(tmp_path, capsys):
    folder = tmp_path / "run"
    train(small_config(iterations=2), folder, progress=False)
    _overwrite_middle(folder / "checkpoint.pt")
    with pytest.raises(CorruptFile, match="checkpoint.pt is corrupted"):
        train(small_config(iterations=3), folder, resume=True, progress=False)
    status, _, err = cli(capsys, "train", "--algo", "crpo", "--env", "SafeCartPole-v0", "--iterations", "3",
                         "--out", str(folder), "--steps-per-iteration", "400", "--set", "hidden_sizes=16,16",
                         "--set", "critic_epochs=1", "--resume", "--quiet")
    assert status == 1 and one_line(err) and str(folder / "checkpoint.pt") in err
    assert len(rows(folder)) == 2  # nothing trained on garbage
    status, _, err = cli(capsys, "eval", "--checkpoint", str(folder / "checkpoint.pt"))
    assert status == 2 and one_line(err) and "corrupted" in err
    status, _, err = cli(capsys, "record", "--checkpoint", str(folder / "checkpoint.pt"), "--out",
                         str(tmp_path / "r.rrd"))
    assert status == 2 and one_line(err) and "corrupted" in err


def test_a_bench_marks_the_run_with_a_corrupted_checkpoint_failed_and_trains_the_others(tmp_path, capsys):
    out = tmp_path / "bench"
    base = ["bench", "--algos", "trpo", "--out", str(out), *TINY_BENCH, "--seeds", "2"]
    assert cli(capsys, *base, "--iterations", "1")[0] == 0
    broken = out / "SafeCartPole-v0" / "trpo" / "seed_0"
    _overwrite_middle(broken / "checkpoint.pt")
    status, printed, _ = cli(capsys, *base, "--iterations", "2")
    assert status == 1
    assert "FAILED SafeCartPole-v0/trpo/seed_0" in printed and "corrupted" in printed
    assert "corrupted" in (broken / "error.txt").read_text()
    assert len(rows(out / "SafeCartPole-v0" / "trpo" / "seed_1")) == 2
    assert len(rows(broken)) == 1
    # 5: the report lists the failed run as not counted and exits 1, unless --partial.
    status, printed, err = cli(capsys, "report", str(out))
    assert status == 1 and "not counted" in printed and "SafeCartPole-v0/trpo/seed_0" in printed
    assert "--partial" in err
    status, printed, _ = cli(capsys, "report", str(out), "--partial")
    assert status == 0 and "not counted" in printed


def test_a_checkpoint_cut_short_or_without_its_header_is_refused(tmp_path):
    path = tmp_path / "x.pt"
    save_torch_file(path, {"kind": "checkpoint", "a": torch.zeros(100)})
    assert load_torch_file(path)["a"].shape == (100,)
    path.write_bytes(path.read_bytes()[:-10])
    with pytest.raises(CorruptFile, match="corrupted"):
        load_torch_file(path)
    buffer = io.BytesIO()
    torch.save({"kind": "checkpoint"}, buffer)
    path.write_bytes(buffer.getvalue())  # a plain torch file (an older safe-suite's)
    with pytest.raises(CorruptFile, match="no checksum header"):
        load_torch_file(path)


# --- 4. hostile files ----------------------------------------------------------------------------------


def _rewrite_config(path: Path, **changes) -> None:
    saved = load_torch_file(path)
    saved["config"] = {**saved["config"], **changes}
    save_torch_file(path, saved)


def test_an_env_id_read_from_a_checkpoint_never_imports_a_module(tmp_path, capsys):
    folder = tmp_path / "run"
    train(small_config(iterations=1, algo="trpo"), folder, progress=False)
    _rewrite_config(folder / "checkpoint.pt", env_id="this:SafeCartPole-v0")
    sys.modules.pop("this", None)
    status, _, err = cli(capsys, "eval", "--checkpoint", str(folder / "checkpoint.pt"), "--episodes", "1")
    assert status == 2 and one_line(err) and "does not register" in err and "SafeCartPole-v0" in err
    assert "this" not in sys.modules
    status, _, err = cli(capsys, "record", "--checkpoint", str(folder), "--out", str(tmp_path / "r.rrd"))
    assert status == 2 and "this" not in sys.modules


def test_oversized_networks_in_a_file_are_refused_before_allocating(tmp_path, capsys):
    folder = tmp_path / "run"
    train(small_config(iterations=1, algo="trpo"), folder, progress=False)
    _rewrite_config(folder / "checkpoint.pt", hidden_sizes=[100000, 100000])
    status, _, err = cli(capsys, "eval", "--checkpoint", str(folder / "checkpoint.pt"), "--episodes", "1")
    assert status == 2 and one_line(err) and "hidden_sizes" in err and "4096" in err
    config = json.loads((folder / "config.json").read_text())
    (folder / "config.json").write_text(json.dumps({**config, "env_id": "os:Anything", "num_envs": "2"}))
    with pytest.raises(ConfigError, match="num_envs must be int"):
        run_folder.read_config(folder)
    (folder / "config.json").write_text(json.dumps({**config, "env_id": "os:Anything"}))
    with pytest.raises(ConfigError, match="does not register"):
        run_folder.read_config(folder)
    assert run_folder.inspect_run(folder).state == "broken"


# --- 6. order of writes --------------------------------------------------------------------------------


class Crash(Exception):
    """A process dying between two writes."""


def test_a_crash_at_any_write_point_then_resume_gives_the_uninterrupted_run(tmp_path, monkeypatch):
    config = small_config(iterations=3, algo="crpo")
    train(config, tmp_path / "full", progress=False)
    expected = without_wall_time(rows(tmp_path / "full"))
    original = run_folder.atomic_write
    writes: list[str] = []

    def counting(path, data):
        writes.append(Path(path).name)
        original(path, data)

    monkeypatch.setattr(run_folder, "atomic_write", counting)
    train(config, tmp_path / "count", progress=False)
    monkeypatch.setattr(run_folder, "atomic_write", original)
    assert writes[:3] == ["config.json", "run.json", "checkpoint.pt"] and writes[-1] == "run.json"
    assert writes.index("checkpoint.pt", 3) < writes.index("metrics.csv", 4)  # the checkpoint commits first

    for crash_at in range(len(writes)):
        folder = tmp_path / f"crash_{crash_at}"
        calls = {"n": 0}

        def crashing(path, data, crash_at=crash_at, calls=calls):
            if calls["n"] == crash_at:
                raise Crash(f"write {crash_at} ({Path(path).name})")
            calls["n"] += 1
            original(path, data)

        monkeypatch.setattr(run_folder, "atomic_write", crashing)
        with pytest.raises(Crash):
            train(config, folder, progress=False)
        monkeypatch.setattr(run_folder, "atomic_write", original)
        train(config, folder, resume=True, progress=False)
        assert without_wall_time(rows(folder)) == expected, writes[crash_at]
        assert run_folder.inspect_run(folder).state == "finished"


def test_resume_rewrites_metrics_from_the_checkpoint(tmp_path):
    folder = tmp_path / "run"
    train(small_config(iterations=2), folder, progress=False)
    with open(folder / "metrics.csv", "a") as handle:
        handle.write("99,0,0,0,0,0\n")  # a row no checkpoint holds
    train(small_config(iterations=2), folder, resume=True, progress=False)
    assert [r["iteration"] for r in rows(folder)] == ["1", "2"]


# --- 7. signals ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("signum, status", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_signalled_bench_stops_every_worker_and_exits_with_one_line(tmp_path, signum, status):
    psutil = pytest.importorskip("psutil")
    out = tmp_path / "bench"
    process = subprocess.Popen(
        [sys.executable, "-m", "safe_suite", "bench", "--algos", "trpo", "--seeds", "2", "--jobs", "2",
         "--iterations", "200", "--out", str(out), "--set", "steps_per_iteration=400", "--set", "hidden_sizes=16,16",
         "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO, start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        metrics = out / "SafeCartPole-v0" / "trpo" / "seed_0" / "metrics.csv"
        while not metrics.exists() and time.monotonic() < deadline and process.poll() is None:
            time.sleep(0.2)
        assert metrics.exists(), "the bench never started training"
        children = psutil.Process(process.pid).children(recursive=True)
        assert children
        if signum == signal.SIGINT:
            os.killpg(process.pid, signal.SIGINT)  # Ctrl-C: the whole foreground process group
        else:
            process.send_signal(signal.SIGTERM)
        _, err = process.communicate(timeout=30)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    assert process.returncode == status
    assert one_line(err) and "interrupted" in err and "run the same command again to resume" in err
    gone, alive = psutil.wait_procs(children, timeout=10)
    assert not alive, alive


def test_workers_of_a_killed_bench_exit_instead_of_training_on(tmp_path):
    psutil = pytest.importorskip("psutil")
    out = tmp_path / "bench"
    process = subprocess.Popen(
        [sys.executable, "-m", "safe_suite", "bench", "--algos", "trpo", "--seeds", "1", "--jobs", "1",
         "--iterations", "200", "--out", str(out), "--set", "steps_per_iteration=400", "--set", "hidden_sizes=16,16",
         "--quiet"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=REPO, start_new_session=True)
    deadline = time.monotonic() + 60
    metrics = out / "SafeCartPole-v0" / "trpo" / "seed_0" / "metrics.csv"
    while not metrics.exists() and time.monotonic() < deadline:
        time.sleep(0.2)
    children = psutil.Process(process.pid).children(recursive=True)
    process.kill()  # kill -9: no handler runs
    process.wait()
    gone, alive = psutil.wait_procs(children, timeout=10)
    for orphan in alive:
        orphan.kill()
    assert children and not alive
    rows_then = count_rows(out / "SafeCartPole-v0" / "trpo" / "seed_0")
    time.sleep(1.0)
    assert count_rows(out / "SafeCartPole-v0" / "trpo" / "seed_0") == rows_then


def test_sigterm_of_train_keeps_the_last_iteration_and_exits_143(tmp_path):
    folder = tmp_path / "run"
    process = subprocess.Popen(
        [sys.executable, "-m", "safe_suite", "train", "--algo", "trpo", "--env", "SafeCartPole-v0",
         "--iterations", "500", "--out", str(folder), "--steps-per-iteration", "400", "--set",
         "hidden_sizes=16,16", "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
    deadline = time.monotonic() + 60
    while count_rows(folder) < 2 and time.monotonic() < deadline:
        time.sleep(0.1)
    process.send_signal(signal.SIGTERM)
    _, err = process.communicate(timeout=30)
    assert process.returncode == 143 and one_line(err) and "--resume" in err
    assert run_folder.inspect_run(folder).state == "unfinished"


def count_rows(folder: Path) -> int:
    return run_folder.count_metrics_rows(folder)


# --- 8. file-system errors -----------------------------------------------------------------------------


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EACCES])
def test_a_write_error_is_one_line_naming_the_path_and_leaves_no_half_file(tmp_path, capsys, monkeypatch, code):
    folder = tmp_path / "run"
    train(small_config(iterations=1), folder, progress=False)
    before = {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()}
    real_fdopen = os.fdopen

    class FailingFile(io.RawIOBase):
        def __init__(self, fd):
            self.handle = real_fdopen(fd, "wb")

        def fileno(self):
            return self.handle.fileno()

        def write(self, data):
            self.handle.write(bytes(data[: len(data) // 2]))  # part of it reached the disk
            raise OSError(code, os.strerror(code))

        def close(self):
            self.handle.close()

    monkeypatch.setattr(run_folder.os, "fdopen", lambda fd, mode: FailingFile(fd))
    status, _, err = cli(capsys, "train", "--algo", "crpo", "--env", "SafeCartPole-v0", "--iterations", "2",
                         "--out", str(folder), "--steps-per-iteration", "400", "--set", "hidden_sizes=16,16",
                         "--set", "critic_epochs=1", "--resume", "--quiet")
    assert status == 1 and one_line(err) and str(folder) in err and os.strerror(code) in err
    after = {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()}
    assert after == before  # no temporary file left, every file as it was
    monkeypatch.undo()
    assert run_folder.inspect_run(folder).state == "finished"


# --- 9. bad paths and ids ------------------------------------------------------------------------------


def test_train_into_an_existing_file_and_non_suite_ids_exit_2_with_one_line(tmp_path, capsys):
    existing = tmp_path / "file.txt"
    existing.write_text("not a folder")
    base = ["--iterations", "1", "--set", "hidden_sizes=16,16", "--quiet"]
    status, _, err = cli(capsys, "train", "--algo", "crpo", "--env", "SafeCartPole-v0", "--out", str(existing), *base)
    assert status == 2 and one_line(err) and "existing file" in err
    status, _, err = cli(capsys, "train", "--algo", "crpo", "--env", "CartPole-v1", "--out", str(tmp_path / "r"), *base)
    assert status == 2 and one_line(err) and "SafeAcrobot-v0" in err
    status, _, err = cli(capsys, "bench", "--env", "CartPole-v1", "--out", str(tmp_path / "b"), "--quiet")
    assert status == 2 and one_line(err) and "SafeCartPole-v0" in err
    status, _, err = cli(capsys, "bench", "--out", str(existing), "--quiet")
    assert status == 2 and one_line(err) and "existing file" in err
    status, _, err = cli(capsys, "train", "--algo", "crpo", "--env", "safe_suite:SafeCartPole-v0",
                         "--out", str(tmp_path / "ok"), *base)
    assert status == 0, err


# --- 10. file modes ------------------------------------------------------------------------------------


def test_run_folder_files_follow_the_umask(tmp_path):
    previous = os.umask(0o022)
    try:
        train(small_config(iterations=1, algo="crpo", eta=100.0), tmp_path / "run", progress=False)
    finally:
        os.umask(previous)
    for path in (tmp_path / "run").iterdir():
        if path.is_file():
            assert stat.S_IMODE(path.stat().st_mode) == 0o644, path.name


# --- 11. sweeps and duplicates -------------------------------------------------------------------------


@pytest.mark.parametrize("key, pointer", [("seed", "--seeds"), ("algo", "--algos"), ("env_id", "--env")])
def test_run_naming_keys_are_refused_as_sweep_keys(key, pointer):
    with pytest.raises(ConfigError, match=pointer):
        Sweep.parse(f"{key}=0,1")


def test_repeated_algorithms_and_sweep_values_train_once_with_a_warning(tmp_path):
    with pytest.warns(UserWarning, match="repeated crpo dropped"):
        runs = plan_bench(tmp_path, ["SafeCartPole-v0"], ["crpo", "crpo", "pdo"], 2, 1)
    assert [r.label for r in runs] == [f"SafeCartPole-v0/{a}/seed_{s}" for a in ("crpo", "pdo") for s in (0, 1)]
    with pytest.warns(UserWarning, match="repeated 2 dropped"):
        sweep = Sweep.parse("eta=2,1,2")
    assert sweep.values == ("2", "1")
    with pytest.raises(ConfigError, match="twice"):
        plan_bench(tmp_path, ["SafeCartPole-v0"], ["crpo"], 1, 1, sweeps=[Sweep("eta", ("1",)), Sweep("eta", ("2",))])


def test_the_bench_cli_warns_about_duplicates_once(tmp_path, capsys):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        status, _, _ = cli(capsys, "bench", "--algos", "trpo,trpo", "--iterations", "1", "--out",
                           str(tmp_path / "b"), *TINY_BENCH, "--seeds", "1")
    assert status == 0
    assert sum("repeated trpo dropped" in str(w.message) for w in caught) == 1
    assert len(list((tmp_path / "b" / "SafeCartPole-v0").glob("*/seed_*"))) == 1


# --- 12. recording a resumed run ---------------------------------------------------------------------


def test_a_resumed_run_records_beside_the_earlier_recording(tmp_path, capsys):
    folder, recording = tmp_path / "run", tmp_path / "training.rrd"
    base = ["train", "--algo", "trpo", "--env", "SafeCartPole-v0", "--out", str(folder), "--steps-per-iteration",
            "400", "--set", "hidden_sizes=16,16", "--quiet", "--rerun", f"save:{recording}"]
    assert cli(capsys, *base, "--iterations", "1")[0] == 0
    first = recording.read_bytes()
    status, out, err = cli(capsys, *base, "--iterations", "2", "--resume")
    assert status == 0, err
    second = tmp_path / "training-2.rrd"
    assert recording.read_bytes() == first and second.stat().st_size > 0
    assert f"{recording} exists and is kept" in err and str(second) in out


# --- 13. Ray at a wrong address ----------------------------------------------------------------------


def test_bench_on_an_unreachable_ray_address_exits_1_naming_it(tmp_path, capsys):
    pytest.importorskip("ray")
    import socket

    with socket.socket() as probe:  # a port nobody listens on
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    address = f"127.0.0.1:{port}"
    started = time.monotonic()
    status, _, err = cli(capsys, "bench", "--backend", "ray", "--ray-address", address, "--algos", "trpo",
                         "--iterations", "1", "--out", str(tmp_path / "b"), *TINY_BENCH, "--seeds", "1")
    assert status == 1 and address in err and "Traceback" not in err
    assert time.monotonic() - started < 40


# --- the folder on its own -----------------------------------------------------------------------------


def test_inspect_tells_new_unfinished_failed_finished_and_edited_runs_apart(tmp_path):
    folder = tmp_path / "run"
    assert run_folder.inspect_run(folder).state == "new"
    train(small_config(iterations=1), folder, progress=False)
    assert run_folder.inspect_run(folder).state == "finished"
    assert run_folder.inspect_run(folder, small_config(iterations=2)).state == "unfinished"
    RunFolder(folder).write_error("RuntimeError: boom", "details")
    assert run_folder.inspect_run(folder).state == "failed"
    RunFolder(folder).clear_error()
    with open(folder / "metrics.csv", "a") as handle:
        handle.write("\n")
    status = run_folder.inspect_run(folder)
    assert status.state == "broken" and "changed after the run finished" in status.reason
