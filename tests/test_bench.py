"""``safe-suite bench`` / ``report``: layout, skipping and resuming, failures, sweeps, the summary numbers."""

from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from algos.config import TrainConfig
from algos.run_folder import RunFolder
from safe_suite.bench import data, figures, report, summaries
from safe_suite.cli import main

TINY = ["--set", "steps_per_iteration=400", "--quiet"]


def metrics_rows(run_dir: Path) -> list[dict[str, str]]:
    with open(run_dir / "metrics.csv", newline="") as handle:
        return list(csv.DictReader(handle))


def test_tiny_bench_layout_summary_figures_then_skip_resume_and_report(tmp_path, capsys):
    out = tmp_path / "bench"
    args = ["bench", "--algos", "crpo,pdo", "--seeds", "2", "--iterations", "2", "--out", str(out), *TINY]
    assert main(args) == 0
    runs = [out / "SafeCartPole-v0" / algo / f"seed_{seed}" for algo in ("crpo", "pdo") for seed in (0, 1)]
    for run in runs:
        for name in ("config.json", "metrics.csv", "checkpoint.pt"):
            assert (run / name).is_file(), run / name
        assert len(metrics_rows(run)) == 2
    summary = json.loads((out / "summary.json").read_text())
    assert [(g["env_id"], g["variant"], g["seeds"]) for g in summary["groups"]] == [
        ("SafeCartPole-v0", "crpo", 2), ("SafeCartPole-v0", "pdo", 2)]
    with open(out / "summary.csv", newline="") as handle:
        assert [row["variant"] for row in csv.DictReader(handle)] == ["crpo", "pdo"]
    assert (out / "curves_SafeCartPole-v0.png").stat().st_size > 1000
    printed = capsys.readouterr().out
    assert "SafeCartPole-v0: mean ± std" in printed and "zone (d=30)" in printed

    # The same command again trains nothing.
    stamps = {run: (run / "checkpoint.pt").stat().st_mtime_ns for run in runs}
    assert main(args) == 0
    assert "trained 0 runs, skipped 4 already finished" in capsys.readouterr().out
    assert stamps == {run: (run / "checkpoint.pt").stat().st_mtime_ns for run in runs}

    # report rebuilds the summaries and figures from the folder alone.
    (out / "summary.json").unlink()
    (out / "curves_SafeCartPole-v0.png").unlink()
    assert main(["report", str(out)]) == 0
    assert json.loads((out / "summary.json").read_text()) == summary
    assert (out / "curves_SafeCartPole-v0.png").is_file()

    # More iterations: every run resumes from its checkpoint and keeps its first rows.
    before = metrics_rows(runs[0])
    longer = ["bench", "--algos", "crpo,pdo", "--seeds", "2", "--iterations", "3", "--out", str(out), *TINY]
    assert main(longer) == 0
    after = metrics_rows(runs[0])
    assert len(after) == 3
    assert [row["return"] for row in after[:2]] == [row["return"] for row in before]


def test_a_failing_run_is_reported_while_the_others_finish_and_a_sweep_makes_one_variant_per_value(tmp_path, capsys):
    out = tmp_path / "bench"
    broken = out / "SafeCartPole-v0" / "crpo-eta=2" / "seed_0"
    broken.mkdir(parents=True)
    (broken / "checkpoint.pt").write_bytes(b"not a checkpoint")  # resuming it must fail
    args = ["bench", "--algos", "crpo", "--sweep", "eta=1,2", "--seeds", "1", "--iterations", "2", "--out", str(out), *TINY]
    assert main(args) == 1
    printed = capsys.readouterr().out
    assert "FAILED SafeCartPole-v0/crpo-eta=2/seed_0" in printed
    assert (broken / "error.txt").is_file()
    assert sorted(p.name for p in (out / "SafeCartPole-v0").iterdir()) == ["crpo-eta=1", "crpo-eta=2"]
    assert len(metrics_rows(out / "SafeCartPole-v0" / "crpo-eta=1" / "seed_0")) == 2
    config = json.loads((out / "SafeCartPole-v0" / "crpo-eta=1" / "seed_0" / "config.json").read_text())
    assert config["eta"] == 1.0
    assert (out / "sweep_SafeCartPole-v0_crpo_eta.png").is_file()


@pytest.mark.parametrize(
    "extra, fragment",
    [
        (["--algos", "crpo,sac"], "--algos"),
        (["--sweep", "eta"], "--sweep"),
        (["--set", "no_such_key=1"], "unknown setting"),
        (["--env", "NoSuchEnv-v0"], "unknown env"),
        (["--seeds", "0"], "--seeds"),
    ],
)
def test_bad_bench_arguments_exit_2_with_one_line(tmp_path, capsys, extra, fragment):
    assert main(["bench", "--out", str(tmp_path / "b"), "--quiet", *extra]) == 2
    error = capsys.readouterr().err.strip()
    assert fragment in error and "\n" not in error and "Traceback" not in error


def test_report_on_a_folder_without_runs_exits_1_and_on_a_missing_folder_2(tmp_path, capsys):
    assert report.report_command(tmp_path) == 1
    error = capsys.readouterr().err.strip()
    assert "no run folders" in error and "\n" not in error
    assert report.report_command(tmp_path / "nowhere") == 2
    assert "does not exist" in capsys.readouterr().err


# --- the summary numbers, on synthetic run folders -------------------------------------------------


ENV = "SafeCartPole-v0"  # synthetic runs name a registered env (a config read from a file must)


def write_run(folder: Path, env: str, variant: str, seed: int, returns, costs, limits=(30.0, 10.0),
              **config) -> Path:
    """A finished run folder as train writes one (config.json, metrics.csv, run.json), without training."""
    run = folder / env / variant / f"seed_{seed}"
    settings = TrainConfig(algo=variant.split("-", 1)[0], env_id=env, seed=seed, iterations=len(returns),
                           cost_limits=tuple(limits), **config)
    rows = [{"iteration": k + 1, "env_steps": 1000 * (k + 1), "wall_time": 2.0 * (k + 1), "return": r,
             "cost_zone": zone, "cost_angle": angle}
            for k, (r, (zone, angle)) in enumerate(zip(returns, costs))]
    run_folder = RunFolder(run)
    manifest = run_folder.start(settings)
    run_folder.write_derived(rows, None)
    run_folder.finish(manifest, settings.iterations)
    return run


def test_summary_matches_a_hand_computation(tmp_path):
    # seed 0: feasible from iteration 13 on (trailing 10-mean of zone <= 30); seed 1 never feasible.
    zone0 = [50.0] * 12 + [20.0] * 18
    write_run(tmp_path, ENV, "crpo", 0, returns=list(range(30)), costs=[(z, 1.0) for z in zone0])
    write_run(tmp_path, ENV, "crpo", 1, returns=[100.0] * 30, costs=[(40.0, 1.0)] * 30)
    (summary,) = summaries.summarize(data.load_bench(tmp_path).runs)
    final0, final1 = np.mean(range(20, 30)), 100.0
    assert summary.final_return.mean == pytest.approx((final0 + final1) / 2)
    assert summary.final_return.std == pytest.approx(abs(final0 - final1) / 2)
    assert summary.final_costs["zone"].mean == pytest.approx(30.0)
    assert summary.feasible_fraction == 0.5
    # trailing mean at iteration k (1-based) <= 30 first holds for good when the window has <= 4 of the 50s
    rolling = [np.mean(zone0[max(0, k - 10):k]) for k in range(1, 31)]
    first_kept = next(k for k in range(30) if all(r <= 30 for r in rolling[k:]))
    assert summary.steps_to_feasible.mean == 1000 * (first_kept + 1)
    assert summary.seeds_kept_feasible == 1
    assert summary.wall_time.mean == 60.0


def test_report_window_and_min_return_column_count_seeds_by_hand(tmp_path, capsys):
    # seed 0 ends at return 50 feasible over the last 2 iterations but not over the last 4; seed 1 at 10.
    write_run(tmp_path, ENV, "crpo", 0, returns=[0.0, 0.0, 50.0, 50.0], costs=[(90.0, 0.0)] * 2 + [(10.0, 0.0)] * 2)
    write_run(tmp_path, ENV, "crpo", 1, returns=[10.0] * 4, costs=[(0.0, 0.0)] * 4)
    (summary,) = summaries.summarize(data.load_bench(tmp_path).runs, window=2)
    assert summary.final_return.mean == pytest.approx(30.0)
    assert summary.feasible_fraction == 1.0
    assert summary.steps_per_second.mean == pytest.approx(4000 / 8.0)  # 1000 steps and 2 s per iteration
    assert main(["report", str(tmp_path), "--window", "2", "--min-return", "40"]) == 0
    table = capsys.readouterr().out
    assert "last 2 iterations" in table and "feasible & return >= 40" in table
    assert " 1/2 " in table and "500" in table
    assert json.loads((tmp_path / "summary.json").read_text())["window"] == 2
    assert main(["report", str(tmp_path), "--window", "4", "--min-return", "40"]) == 0
    assert " 0/2 " in capsys.readouterr().out  # over 4 iterations seed 0 is infeasible (zone 50 > 30)
    with pytest.raises(SystemExit) as exit_info:
        main(["report", str(tmp_path), "--window", "0"])
    assert exit_info.value.code == 2
    assert "expected a positive integer, got '0'" in capsys.readouterr().err


def test_a_sweep_figure_takes_the_default_run_and_figure_one_leaves_multi_valued_sweeps_out(tmp_path):
    flat = dict(returns=[1.0] * 3, costs=[(0.0, 0.0)] * 3)
    write_run(tmp_path, ENV, "crpo", 0, eta=0.5, **flat)
    write_run(tmp_path, ENV, "crpo-eta=2", 0, eta=2.0, **flat)
    write_run(tmp_path, ENV, "crpo-eta=10", 0, eta=10.0, **flat)
    write_run(tmp_path, ENV, "crpo-rectification=projected", 0, rectification="projected", **flat)
    write_run(tmp_path, ENV, "trpo", 0, eta=0.5, **flat)
    drawn = figures.figure_curves(data.load_bench(tmp_path).runs)
    assert list(drawn[f"curves_{ENV}.png"][1]) == ["crpo", "crpo-rectification=projected", "trpo"]
    assert list(drawn[f"sweep_{ENV}_crpo_eta.png"][1]) == ["eta=10", "eta=2", "eta=0.5 (default)"]
    # The default run's rectification (plain, from its config.json) joins the one-value sweep.
    assert list(drawn[f"sweep_{ENV}_crpo_rectification.png"][1]) == [
        "rectification=plain (default)", "rectification=projected"]


def test_variant_settings_parse_values_with_minus_signs():
    assert data.variant_settings("pdo-dual_lr=1e-4") == {"dual_lr": "1e-4"}
    assert data.variant_settings("crpo-eta=2-rectification=projected") == {"eta": "2", "rectification": "projected"}
    assert data.variant_settings("trpo") == {}


def test_never_feasible_is_nan():
    run = data.RunData("E", "trpo", 0, Path("."), ("zone",), (1.0,), np.arange(1, 4.0), np.zeros(3),
                         np.array([[0.0], [0.0], [5.0]]), 1.0)
    assert math.isnan(summaries.steps_to_kept_feasibility(run, window=1))


def test_claims_on_synthetic_runs_match_hand_computed_numbers(tmp_path):
    from safe_suite.bench.claims import claims_for_folder

    def runs(variant, finals, costs, **config):
        for seed, final in enumerate(finals):
            write_run(tmp_path, ENV, variant, seed, returns=[final] * 12, costs=[costs] * 12, **config)

    runs("crpo", [100.0, 110.0], (30.0, 10.0), eta=0.5)  # on the limits (30, 10): tracking error 0
    runs("pdo", [90.0, 90.0], (15.0, 5.0), dual_lr=0.005)  # half the limits: tracking error 0.5
    runs("crpo-eta=2", [104.0, 104.0], (30.0, 10.0), eta=2.0)
    runs("pdo-dual_lr=0.05", [10.0, 20.0], (0.0, 0.0), dual_lr=0.05)
    runs("cpo", [120.0, 100.0], (33.0, 10.0))  # zone 10% over its limit: tracking error 0.05
    text = claims_for_folder(tmp_path)
    # CPO in PDO's place: 105 - 110 = -5, s.e. sqrt(5^2 + 10^2) = 11.2; CPO is never feasible (zone 33 > 30)
    assert ("  CRPO vs CPO: (a) return 105.0 vs 110.0, -5.0 ± 11.2 -> a tie within noise; feasible seeds "
            "105.0 (2/2 seeds) vs none feasible (0/2); (b) |J/d - 1| 0.00 vs 0.05 -> holds; (c) 1,000 steps "
            "(2/2 seeds) vs never (0/2) -> holds") in text
    assert "TRPO-PID" not in text and "CRPO projected" not in text  # not in the folder: no line
    # (a) 105 - 90 = 15, s.e. sqrt(5^2 / 1 + 0^2 / 1) = 5
    assert "CRPO - PDO = +15.0 ± 5.0 (s.e.) -> holds" in text
    assert "feasible seeds only: CRPO 105.0 (2/2 seeds) vs PDO 90.0 (2/2 seeds)" in text
    assert "mean |J/d - 1| CRPO 0.00 vs PDO 0.50 -> holds" in text
    assert "CRPO 1,000 steps (2/2 seeds) vs PDO 1,000 steps (2/2 seeds) -> a tie within noise" in text
    # (d) means 104 and 105: range 1, seed stds 0 and 5 -> 2.5, ratio 0.4
    assert ("(d) CRPO over eta: return 2: 104.0, 0.5: 105.0; feasible 100%, 100%; "
            "range of means 1.0 = 0.4 x the seed std 2.5 -> holds") in text
    # (e) means 90 and 15: range 75, seed stds 0 and 5 -> 2.5, ratio 30
    assert "(e) PDO over dual_lr: return 0.05: 15.0, 0.005: 90.0" in text
    assert "range of means 75.0 = 30.0 x the seed std 2.5 -> holds" in text


def test_a_presets_settings_go_to_their_algorithms_runs_and_set_and_sweeps_come_after(tmp_path):
    from safe_suite.bench import runner
    from safe_suite.bench.runner import Sweep

    preset = {"crpo": ["num_envs=2", "eta=0.0"], "pdo": ["num_envs=2", "dual_lr=0.005"]}
    runs = runner.plan_bench(tmp_path, ["SafeHopperVelocity-v0"], ["crpo", "pdo"], seeds=1, iterations=1,
                             overrides=["num_envs=4"], sweeps=[Sweep.parse("max_kl=0.02")], algo_overrides=preset)
    by_algo = {run.config.algo: run.config for run in runs}
    assert (by_algo["crpo"].eta, by_algo["crpo"].num_envs, by_algo["crpo"].max_kl) == (0.0, 4, 0.02)
    assert (by_algo["pdo"].dual_lr, by_algo["pdo"].eta, by_algo["pdo"].num_envs) == (0.005, 2.0, 4)


def test_a_killed_local_worker_fails_only_its_run_and_a_fresh_worker_takes_the_rest(tmp_path):
    import multiprocessing
    import os
    import signal

    from safe_suite.bench import runner

    runs = runner.plan_bench(tmp_path, ["SafeCartPole-v0"], ["trpo"], seeds=3, iterations=3,
                             overrides=["steps_per_iteration=400"])
    killed = []

    def kill_the_first_worker_once():
        children = multiprocessing.active_children()
        if not killed and children:
            killed.append(children[0].pid)
            os.kill(children[0].pid, signal.SIGKILL)

    outcomes = runner.LocalExecutor(jobs=1, poll_seconds=0.05).run_all(runs, kill_the_first_worker_once)
    statuses = sorted(o.status for o in outcomes)
    assert killed and statuses == ["failed", "finished", "finished"]
    (failed,) = [o for o in outcomes if o.status == "failed"]
    assert failed.run is runs[0] and "worker exited with code -9" in failed.error
    # Resuming the killed run later works as for any unfinished run.
    (again,) = runner.LocalExecutor(jobs=1).run_all([runs[0]], lambda: None)
    assert again.status == "finished" and runner.is_finished(runs[0])


def test_a_cost_panel_far_above_its_limit_is_log_scaled_above_the_limit(tmp_path):
    write_run(tmp_path, ENV, "trpo", 0, returns=[1.0] * 3, costs=[(300.0, 1.0)] * 3)  # zone 10x its limit of 30
    write_run(tmp_path, ENV, "crpo", 0, returns=[1.0] * 3, costs=[(29.0, 1.0)] * 3)
    runs = data.load_bench(tmp_path).runs
    figure = figures.draw_figure("t", {"crpo": [r for r in runs if r.variant == "crpo"],
                                      "trpo": [r for r in runs if r.variant == "trpo"]})
    _, zone, angle = figure.axes[:3]
    assert zone.get_yscale() == "symlog" and "log above the limit" in zone.get_title()
    assert angle.get_yscale() == "linear"  # angle 1.0 against a limit of 10


# --- a closed stdout, claim (b)'s ties, the averaged window ------------------------------------------


def _with_closed_stdout(*argv: str, cwd: Path) -> subprocess.CompletedProcess:
    """``python -m safe_suite ARGV`` writing into a pipe whose reader has already gone (``| head -0``)."""
    read_end, write_end = os.pipe()
    os.close(read_end)
    try:
        return subprocess.run([sys.executable, "-m", "safe_suite", *argv], stdout=write_end, stderr=subprocess.PIPE,
                              text=True, cwd=cwd, timeout=300)
    finally:
        os.close(write_end)


def test_a_reader_that_closes_stdout_early_ends_report_and_bench_quietly(tmp_path):
    write_run(tmp_path / "bench", ENV, "crpo", 0, returns=[1.0] * 3, costs=[(0.0, 0.0)] * 3)
    done = _with_closed_stdout("report", str(tmp_path / "bench"), cwd=tmp_path)
    assert done.returncode == 141 and done.stderr == "", done.stderr
    done = _with_closed_stdout("bench", "--algos", "trpo", "--seeds", "1", "--iterations", "1", "--quiet",
                               "--set", "steps_per_iteration=400", "--out", str(tmp_path / "b"), cwd=tmp_path)
    assert done.returncode == 141 and done.stderr == "", done.stderr
    assert not (tmp_path / "b" / ENV / "trpo" / "seed_0" / "metrics.csv").exists()  # stopped at its first line
    done = _with_closed_stdout("--help", cwd=tmp_path)  # argparse swallows the failed write: 0 or 141, quietly
    assert done.returncode in (0, 141) and done.stderr == "", done.stderr


def test_claim_b_is_a_tie_not_held_when_both_track_their_limits_alike(tmp_path):
    from safe_suite.bench.claims import claims_for_folder

    for variant in ("crpo", "pdo"):  # both at half their limits: |J/d - 1| = 0.50 each
        for seed in (0, 1):
            write_run(tmp_path, ENV, variant, seed, returns=[100.0 + seed] * 12, costs=[(15.0, 5.0)] * 12)
    text = claims_for_folder(tmp_path)
    assert "mean |J/d - 1| CRPO 0.50 vs PDO 0.50 -> a tie" in text
    line = next(line for line in text.splitlines() if "(b) tracking" in line)
    assert "-> holds" not in line
    # Equal as printed is a tie too: CRPO's 0.499 (zone 15.06 of 30) prints as PDO's 0.50.
    other = tmp_path / "printed"
    for seed in (0, 1):
        write_run(other, ENV, "crpo", seed, returns=[100.0] * 12, costs=[(15.06, 5.0)] * 12)
        write_run(other, ENV, "pdo", seed, returns=[100.0] * 12, costs=[(15.0, 5.0)] * 12)
    assert "CRPO 0.50 vs PDO 0.50 -> a tie" in claims_for_folder(other)


def test_the_table_names_the_iterations_it_averaged_when_runs_are_shorter_than_the_window(tmp_path, capsys):
    for seed in (0, 1):
        write_run(tmp_path, ENV, "crpo", seed, returns=[1.0, 2.0], costs=[(0.0, 0.0)] * 2)
    assert main(["report", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "of the last 2 iterations (all the runs have; the window is 10)" in out and "last 10 iterations" not in out
    # Runs of different lengths: the range, and the window.
    write_run(tmp_path, ENV, "pdo", 0, returns=[1.0] * 12, costs=[(0.0, 0.0)] * 12)
    assert main(["report", str(tmp_path)]) == 0
    assert "of the last 2-10 iterations (the window of 10, or all a shorter run has)" in capsys.readouterr().out
    # As long as the window or longer: as before.
    assert main(["report", str(tmp_path), "--window", "2"]) == 0
    assert "of the last 2 iterations\n" in capsys.readouterr().out
