"""``safe-suite report`` over broken bench folders: every folder counted or listed with its reason,
failed and unfinished runs never counted, exit 1 unless ``--partial``; extended runs said; figures
with clipped cost bands, fixed colours per algorithm, 150 dpi PNG and a PDF beside it."""

from __future__ import annotations

import colorsys
import json
import shutil
import subprocess
import sys
from pathlib import Path

import matplotlib.colors
import numpy as np
import pytest

from algos.config import TrainConfig
from algos.run_folder import RunFolder
from safe_suite.bench import data, figures, report, summaries, tables

ENV = "SafeCartPole-v0"


def rows_of(returns, costs) -> list[dict]:
    return [{"iteration": k + 1, "env_steps": 1000 * (k + 1), "wall_time": 2.0 * (k + 1), "return": r,
             "cost_zone": zone, "cost_angle": angle}
            for k, (r, (zone, angle)) in enumerate(zip(returns, costs))]


def settings(variant: str, seed: int, iterations: int, env: str = ENV, **config) -> TrainConfig:
    return TrainConfig(algo=variant.split("-", 1)[0], env_id=env, seed=seed, iterations=iterations,
                       cost_limits=(30.0, 10.0), **config)


def finished_run(bench: Path, variant: str, seed: int, returns=(1.0,) * 3, costs=((0.0, 0.0),) * 3,
                 env: str = ENV, **config) -> Path:
    """A run folder as train leaves a finished run (config.json, metrics.csv, run.json), no training."""
    path = bench / env / variant / f"seed_{seed}"
    folder = RunFolder(path)
    manifest = folder.start(settings(variant, seed, len(returns), env, **config))
    folder.write_derived(rows_of(returns, costs), None)
    folder.finish(manifest, len(returns))
    return path


def unfinished_run(bench: Path, variant: str, seed: int, done: int, iterations: int, **config) -> Path:
    """A run that committed ``done`` of its ``iterations`` (killed, or still going)."""
    path = bench / ENV / variant / f"seed_{seed}"
    folder = RunFolder(path)
    folder.start(settings(variant, seed, iterations, **config))
    folder.write_derived(rows_of([1.0] * done, [(0.0, 0.0)] * done), None)
    return path


def extend(path: Path, variant: str, seed: int, returns, costs) -> None:
    """Raise a finished run's iterations to len(returns) and finish it again (bench --iterations N+k)."""
    folder = RunFolder(path)
    manifest = folder.start(settings(variant, seed, len(returns)))
    folder.write_derived(rows_of(returns, costs), None)
    folder.finish(manifest, len(returns))


def test_every_folder_is_either_counted_or_listed_with_its_state_and_reason(tmp_path):
    bench = tmp_path / "bench"
    finished_run(bench, "crpo", 0)
    (finished_run(bench, "crpo", 1) / "config.json").unlink()
    (finished_run(bench, "crpo", 2) / "metrics.csv").unlink()
    (finished_run(bench, "crpo", 3) / "config.json").write_text("{not json")
    (finished_run(bench, "crpo", 4) / "metrics.csv").write_bytes(b"\xff\xfe\x00 not text")
    with open(finished_run(bench, "crpo", 5) / "metrics.csv", "a") as handle:
        handle.write("4,4000,8.0,1.0,0.0,0.0\n")  # a row added after the run finished
    finished_run(bench, "crpo", 6, returns=("abc", 1.0, 1.0))  # checksums fine, a value is not a number
    unfinished_run(bench, "pdo", 0, done=2, iterations=5)
    RunFolder(unfinished_run(bench, "pdo", 1, done=2, iterations=5)).write_error("RuntimeError: boom", "trace")
    (bench / ENV / "pdo" / "seed_2").mkdir()  # planned, not started
    shutil.copytree(bench / ENV / "crpo" / "seed_0", bench / ENV / "crpo" / "seed_7")  # seed 0's run
    finished_run(bench, "crpo-eta=2", 0, eta=0.5)  # the variant says eta=2, the config 0.5
    (bench / ENV / "crpo" / "seed_x").mkdir()
    (bench / ENV / "crpo" / "run_0").mkdir()
    (bench / ENV / "seed_0").mkdir()
    (bench / ENV / "trpo").mkdir()
    (bench / ENV / "trpo" / "config.json").write_text("{}")
    (bench / "notes").mkdir()
    (bench / "summary.json").write_text("{}")  # the report's own files are not folders to count

    contents = data.load_bench(bench)

    assert [run.label for run in contents.runs] == [f"{ENV}/crpo/seed_0"]
    listed = {n.label: (n.state, n.reason) for n in contents.not_counted}
    expected_states = {
        f"{ENV}/crpo/seed_1": "broken", f"{ENV}/crpo/seed_2": "unfinished", f"{ENV}/crpo/seed_3": "broken",
        f"{ENV}/crpo/seed_4": "broken", f"{ENV}/crpo/seed_5": "broken", f"{ENV}/crpo/seed_6": "broken",
        f"{ENV}/crpo/seed_7": "misplaced", f"{ENV}/crpo-eta=2/seed_0": "misplaced",
        f"{ENV}/crpo/seed_x": "misplaced", f"{ENV}/crpo/run_0": "misplaced", f"{ENV}/seed_0": "misplaced",
        f"{ENV}/trpo": "misplaced", "notes": "misplaced",
        f"{ENV}/pdo/seed_0": "unfinished", f"{ENV}/pdo/seed_1": "failed", f"{ENV}/pdo/seed_2": "new",
    }
    assert {label: state for label, (state, _) in listed.items()} == expected_states
    # Every seed_<k> folder at the run depth is in exactly one of the two lists.
    run_depth = {p.relative_to(bench).as_posix() for p in bench.glob("*/*/*") if p.is_dir()}
    counted = {run.label for run in contents.runs}
    assert run_depth <= counted | set(listed) and not counted & set(listed)
    reasons = {label: reason for label, (_, reason) in listed.items()}
    assert "config.json is missing" in reasons[f"{ENV}/crpo/seed_1"]
    assert "metrics.csv" in reasons[f"{ENV}/crpo/seed_2"]
    assert "not valid JSON" in reasons[f"{ENV}/crpo/seed_3"]
    assert "metrics.csv" in reasons[f"{ENV}/crpo/seed_4"]
    assert "changed after the run finished" in reasons[f"{ENV}/crpo/seed_5"]
    assert "row 1: return is 'abc', not a number" in reasons[f"{ENV}/crpo/seed_6"]
    assert "seed 0" in reasons[f"{ENV}/crpo/seed_7"]
    assert "eta 0.5" in reasons[f"{ENV}/crpo-eta=2/seed_0"]
    assert "seed_<int>" in reasons[f"{ENV}/crpo/seed_x"]
    assert "2/5 iterations" in reasons[f"{ENV}/pdo/seed_0"]
    assert reasons[f"{ENV}/pdo/seed_1"] == "RuntimeError: boom"
    assert "not started" in reasons[f"{ENV}/pdo/seed_2"]
    assert all("\n" not in reason and reason for reason in reasons.values())


def test_failed_and_unfinished_runs_are_never_counted_feasible(tmp_path):
    # Seed 0 finished above the zone limit (30); seeds 1 (failed) and 2 (killed) ended within it.
    finished_run(tmp_path, "crpo", 0, returns=[5.0] * 3, costs=[(40.0, 0.0)] * 3)
    failed = unfinished_run(tmp_path, "crpo", 1, done=2, iterations=3)
    RunFolder(failed).write_error("FloatingPointError: non-finite loss", "trace")
    unfinished_run(tmp_path, "crpo", 2, done=2, iterations=3)
    (summary,) = summaries.summarize(data.load_bench(tmp_path).runs)
    assert summary.seeds == 1 and summary.feasible_fraction == 0.0
    assert [s["seed"] for s in summary.per_seed] == [0]


def test_report_exits_1_listing_what_is_not_counted_and_0_with_partial(tmp_path, capsys):
    finished_run(tmp_path, "crpo", 0)
    finished_run(tmp_path, "crpo", 1)
    unfinished_run(tmp_path, "crpo", 2, done=1, iterations=3)
    (finished_run(tmp_path, "pdo", 0) / "config.json").unlink()

    assert report.report_command(tmp_path) == 1
    captured = capsys.readouterr()
    lines = captured.out.rstrip().splitlines()
    block = lines.index("not counted: 2 of 4 folders, left out of the table, the summaries' numbers and the figures:")
    assert [line.split() for line in lines[block + 1:block + 3]] == [
        [f"{ENV}/crpo/seed_2", "unfinished", "1/3", "iterations"],
        [f"{ENV}/pdo/seed_0", "broken", "config.json", "is", "missing"],
    ]
    assert "summaries:" in lines[-1]  # the block closes the report, before where it was written
    error = captured.err.strip()
    assert "2 folder(s) not counted" in error and "--partial" in error and "\n" not in error
    assert f"{ENV}: mean ± std" in captured.out

    assert report.report_command(tmp_path, partial=True) == 0
    assert "not counted: 2 of 4 folders" in capsys.readouterr().out
    assert report.build_report(tmp_path).exit_code == 1
    assert report.build_report(tmp_path, partial=True).exit_code == 0


def test_a_folder_with_no_counted_run_gives_one_line_and_exit_1(tmp_path, capsys):
    unfinished_run(tmp_path, "crpo", 0, done=1, iterations=3)
    assert report.report_command(tmp_path, partial=True) == 1
    captured = capsys.readouterr()
    error = captured.err.strip()
    assert "no finished run to report" in error and "\n" not in error and "Traceback" not in error
    assert f"{ENV}/crpo/seed_0  unfinished" in captured.out
    with pytest.raises(data.NothingToReport):
        report.build_report(tmp_path)


def test_a_training_run_folder_given_as_the_bench_is_named_as_such(tmp_path, capsys):
    run = finished_run(tmp_path, "crpo", 0)
    assert report.report_command(run) == 1
    captured = capsys.readouterr()
    assert "a training run's folder?" in captured.out and "no finished run to report" in captured.err


def test_summary_json_lists_what_is_not_counted_and_which_seeds_were_extended(tmp_path):
    first = finished_run(tmp_path, "crpo", 0, returns=[1.0] * 2, costs=[(0.0, 0.0)] * 2)
    extend(first, "crpo", 0, returns=[1.0] * 3, costs=[(0.0, 0.0)] * 3)
    finished_run(tmp_path, "crpo", 1, returns=[1.0] * 3, costs=[(0.0, 0.0)] * 3)
    RunFolder(unfinished_run(tmp_path, "pdo", 0, done=1, iterations=3)).write_error("ValueError: bad", "trace")

    built = report.build_report(tmp_path, partial=True)

    summary = json.loads((tmp_path / tables.SUMMARY_JSON).read_text())
    assert summary["not_counted"] == [{"run": f"{ENV}/pdo/seed_0", "state": "failed", "reason": "ValueError: bad"}]
    (group,) = summary["groups"]
    assert [(s["seed"], s["iterations"], s["extended_from"]) for s in group["per_seed"]] == [(0, 3, 2), (1, 3, None)]
    lines = built.table.splitlines()
    note = next(k for k, line in enumerate(lines) if line.startswith("extended: 1 counted run(s)"))
    assert lines[note + 1].split() == [f"{ENV}/crpo/seed_0", "2", "->", "3", "iterations"]


def test_a_group_whose_seeds_ran_different_lengths_shows_the_range(tmp_path):
    finished_run(tmp_path, "crpo", 0, returns=[1.0] * 2, costs=[(0.0, 0.0)] * 2)
    extend(finished_run(tmp_path, "crpo", 1, returns=[1.0] * 2, costs=[(0.0, 0.0)] * 2),
           "crpo", 1, returns=[1.0] * 4, costs=[(0.0, 0.0)] * 4)
    table = report.build_report(tmp_path).table
    row = next(line for line in table.splitlines() if line.startswith("crpo "))
    assert row.split()[:3] == ["crpo", "2", "2-4"]


def test_reading_and_reporting_a_bench_never_imports_torch(tmp_path):
    finished_run(tmp_path, "crpo", 0)
    script = ("import sys; from safe_suite.bench import report; built = report.build_report(sys.argv[1]); "
              "print(len(built.runs), 'torch' in sys.modules)")
    done = subprocess.run([sys.executable, "-c", script, str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert done.stdout.split() == ["1", "False"], done.stderr


# --- figures ---------------------------------------------------------------------------------------


def runs_of(bench: Path) -> dict[str, list[data.RunData]]:
    curves: dict[str, list[data.RunData]] = {}
    for run in data.load_bench(bench).runs:
        curves.setdefault(run.variant, []).append(run)
    return curves


def test_cost_bands_are_clipped_at_zero_and_return_bands_are_not(tmp_path):
    # Zone costs 0, 0, 30 over three seeds: mean 10, std 14.1, so mean - std < 0 before clipping.
    for seed, (final, zone) in enumerate([(-10.0, 0.0), (0.0, 0.0), (10.0, 30.0)]):
        finished_run(tmp_path, "pdo", seed, returns=[final] * 3, costs=[(zone, 0.0)] * 3)
    figure = figures.draw_figure("t", runs_of(tmp_path))
    return_axis, zone_axis, _ = figure.axes[:3]
    (return_band,) = return_axis.collections
    (zone_band,) = zone_axis.collections
    assert return_band.get_paths()[0].vertices[:, 1].min() == pytest.approx(-np.std([-10.0, 0.0, 10.0]))
    assert zone_band.get_paths()[0].vertices[:, 1].min() == 0.0
    assert zone_band.get_paths()[0].vertices[:, 1].max() == pytest.approx(10.0 + np.std([0.0, 0.0, 30.0]))
    assert "cost bands clipped at 0" in figures.figure_curves(data.load_bench(tmp_path).runs)[f"curves_{ENV}.png"][0]


def line_colors(figure) -> dict[str, tuple[str, str]]:
    """Curve name -> (hex colour, line style), from the return panel."""
    return {line.get_label().split(" (")[0]: (matplotlib.colors.to_hex(line.get_color()), line.get_linestyle())
            for line in figure.axes[0].get_lines()}


def hue_and_lightness(color: str) -> tuple[float, float]:
    hue, lightness, _ = colorsys.rgb_to_hls(*matplotlib.colors.to_rgb(color))
    return hue, lightness


def test_each_algorithm_keeps_one_colour_in_every_figure_and_sweep_values_are_its_shades(tmp_path):
    small, large = tmp_path / "small", tmp_path / "large"
    for variant in ("pdo", "trpo"):
        finished_run(small, variant, 0)
    for variant in ("crpo", "crpo-rectification=projected", "pdo", "trpo"):
        finished_run(large, variant, 0, **({"rectification": "projected"} if "projected" in variant else {}))
    in_small = line_colors(figures.draw_figure("small", runs_of(small)))
    in_large = line_colors(figures.draw_figure("large", runs_of(large)))
    for algo in ("pdo", "trpo"):
        assert in_small[algo] == in_large[algo] == (figures.ALGORITHM_COLORS[algo].lower(), "-")
    assert in_large["crpo"] == (figures.ALGORITHM_COLORS["crpo"].lower(), "-")
    projected_color, projected_style = in_large["crpo-rectification=projected"]
    assert projected_style != "-" and projected_color != in_large["crpo"][0]
    assert hue_and_lightness(projected_color)[0] == pytest.approx(hue_and_lightness(in_large["crpo"][0])[0], abs=0.02)
    assert len(set(figures.ALGORITHM_COLORS.values())) == len(figures.ALGORITHM_COLORS)
    assert {"crpo", "pdo", "trpo", "cpo", "ppo-lag", "trpo-pid"} <= set(figures.ALGORITHM_COLORS)

    sweep = tmp_path / "sweep"
    for eta in (10.0, 2.0, 0.5):
        finished_run(sweep, f"crpo-eta={eta:g}", 0, eta=eta)
    name, (title, curves) = next((n, f) for n, f in figures.figure_curves(data.load_bench(sweep).runs).items()
                                 if n.startswith("sweep_"))
    colors = line_colors(figures.draw_figure(title, curves, sweep=True))
    ordered = [colors[label][0] for label in curves]  # eta=10, eta=2, eta=0.5
    hues, lightness = zip(*(hue_and_lightness(c) for c in ordered))
    assert len(set(ordered)) == 3 and list(lightness) == sorted(lightness)
    assert hues == pytest.approx([hue_and_lightness(figures.ALGORITHM_COLORS["crpo"])[0]] * 3, abs=0.02)


def test_figures_are_150_dpi_png_with_a_pdf_beside_and_stale_ones_go(tmp_path):
    from PIL import Image

    finished_run(tmp_path, "crpo", 0)
    (tmp_path / "curves_SafeAcrobot-v0.png").write_bytes(b"from an earlier report")
    written = figures.plot_figures(tmp_path, data.load_bench(tmp_path).runs)
    png, pdf = tmp_path / f"curves_{ENV}.png", tmp_path / f"curves_{ENV}.pdf"
    assert written == [png, pdf]
    with Image.open(png) as image:
        assert image.info["dpi"] == pytest.approx((figures.FIGURE_DPI, figures.FIGURE_DPI), abs=0.5)
        assert image.size == (round(12.0 * figures.FIGURE_DPI), round(3.2 * figures.FIGURE_DPI))  # 3 panels, 4 x 3.2 in
    assert figures.FIGURE_DPI >= 150
    assert pdf.read_bytes().startswith(b"%PDF")
    assert not (tmp_path / "curves_SafeAcrobot-v0.png").exists()
    assert not list(tmp_path.glob(".*.tmp"))


def test_the_bench_modules_import_one_another_without_a_cycle():
    """Walks the imports of safe_suite/bench/*.py (top level and inside functions)."""
    import ast

    folder = Path(__file__).resolve().parents[1] / "safe_suite" / "bench"
    imports: dict[str, set[str]] = {}
    for path in folder.glob("*.py"):
        found = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module] + [f"{node.module}.{alias.name}" for alias in node.names]
            elif isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            else:
                continue
            found |= {name.rsplit(".", 1)[-1] for name in names if name.startswith("safe_suite.bench.")}
        imports[path.stem] = {name for name in found if (folder / f"{name}.py").exists()} - {path.stem}

    def visit(module: str, chain: tuple[str, ...]) -> None:
        assert module not in chain, "import cycle: " + " -> ".join((*chain, module))
        for imported in imports[module]:
            visit(imported, (*chain, module))

    for module in imports:
        visit(module, ())
    assert imports["claims"] <= {"data", "summaries"} and "report" not in set().union(*imports.values())
