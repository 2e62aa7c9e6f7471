"""Smoke test of an installed safe_suite: run by .ci/run with the Python of a fresh venv that holds
torch and the built wheel (not an editable install), from a folder outside the checkout.

Each step prints one line, `smoke: <step> ... ok (1.2 s)` or `... FAILED` followed by what went
wrong; the last line is `smoke: N passed, M failed`, and the exit status is 1 when any step failed.
A model file or a module missing from the wheel fails here, although the tests (which import the
checkout) pass.

    python .ci/smoke.py [--checkout DIR] [--work DIR]

--checkout: the source tree; the script fails when safe_suite or algos is imported from it.
--work: a folder for the run folders and recordings (default: a new temporary folder).
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path

RESULTS: list[tuple[str, bool]] = []
CLI = str(Path(sys.executable).with_name("safe-suite"))  # the console script the wheel installed


def step(name: str, function, *args) -> None:
    start = time.perf_counter()
    try:
        detail = function(*args)
    except Exception as error:  # every failure is reported, then the next step runs
        RESULTS.append((name, False))
        print(f"smoke: {name} ... FAILED ({time.perf_counter() - start:.1f} s)", flush=True)
        text = error.args[0] if isinstance(error, StepFailed) else traceback.format_exc()
        print("    " + str(text).rstrip().replace("\n", "\n    "), flush=True)
        return
    RESULTS.append((name, True))
    suffix = f": {detail}" if detail else ""
    print(f"smoke: {name} ... ok ({time.perf_counter() - start:.1f} s){suffix}", flush=True)


class StepFailed(Exception):
    pass


def run_cli(*arguments: str, cwd: Path) -> str:
    result = subprocess.run([CLI, *arguments], cwd=cwd, capture_output=True, text=True, timeout=600)
    if result.returncode != 0:
        tail = (result.stdout + result.stderr).strip().splitlines()[-15:]
        raise StepFailed(f"safe-suite {' '.join(arguments)} exited {result.returncode}:\n" + "\n".join(tail))
    return result.stdout


def check_installed(checkout: Path | None) -> str:
    import algos
    import safe_suite

    places = {module.__name__: Path(module.__file__).resolve() for module in (safe_suite, algos)}
    if checkout is not None:
        for name, place in places.items():
            if place.is_relative_to(checkout.resolve()):
                raise StepFailed(f"{name} was imported from the checkout ({place}), not from the installed wheel")
    if not Path(CLI).exists():
        raise StepFailed(f"no console script at {CLI}")
    return f"safe_suite from {places['safe_suite'].parent}"


def check_env(env_id: str) -> str:
    import gymnasium
    import numpy as np

    import safe_suite  # noqa: F401 - registers the ids

    env = gymnasium.make(env_id)
    env.reset(seed=0)
    env.action_space.seed(0)
    _, _, _, _, info = env.step(env.action_space.sample())
    names = env.unwrapped.cost_names
    if np.shape(info["costs"]) != (len(names),) or len(env.unwrapped.cost_limits) != len(names):
        raise StepFailed(f"{env_id}: costs {info['costs']!r} do not match cost_names {names}")
    env.close()
    venv = gymnasium.make_vec(env_id, num_envs=2, vectorization_mode="vector_entry_point")
    venv.reset(seed=0)
    venv.action_space.seed(0)
    _, _, _, _, info = venv.step(venv.action_space.sample())
    if np.shape(info["costs"]) != (2, len(names)):
        raise StepFailed(f"{env_id} make_vec(num_envs=2): costs of shape {np.shape(info['costs'])}")
    venv.close()
    return f"costs {names}"


def check_train(work: Path, name: str, *arguments: str) -> str:
    out = work / name
    run_cli("train", "--algo", "crpo", "--iterations", "1", "--out", str(out), "--quiet", *arguments, cwd=work)
    for file in ("config.json", "metrics.csv", "checkpoint.pt"):
        if not (out / file).is_file():
            raise StepFailed(f"train wrote no {file} in {out}")
    return f"{out.name}/: " + ", ".join(sorted(path.name for path in out.iterdir() if not path.name.startswith(".")))


def check_eval(work: Path) -> str:
    output = run_cli("eval", "--checkpoint", str(work / "cartpole_crpo"), "--episodes", "2", cwd=work)
    return output.strip().splitlines()[-1] if output.strip() else ""


def check_record(work: Path, *arguments: str) -> str:
    path = work / "x.rrd"
    path.unlink(missing_ok=True)
    run_cli("record", *arguments, "--out", str(path), cwd=work)
    if not path.is_file() or path.stat().st_size == 0:
        raise StepFailed(f"record wrote no recording at {path}")
    return f"{path.name}, {path.stat().st_size:,} bytes"


def check_help(work: Path) -> str:
    output = run_cli("--help", cwd=work)
    if "train" not in output or "bench" not in output:
        raise StepFailed("safe-suite --help lists no train or bench command:\n" + output)
    return ""


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkout", type=Path, default=None)
    parser.add_argument("--work", type=Path, default=None)
    arguments = parser.parse_args()
    work = arguments.work or Path(tempfile.mkdtemp(prefix="safe_suite_smoke_"))
    work.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("MPLBACKEND", "Agg")

    step("installed, not the checkout", check_installed, arguments.checkout)
    if RESULTS[-1][1]:
        import safe_suite

        for env_id in safe_suite.ALL_ENV_IDS:
            step(f"make and make_vec {env_id}", check_env, env_id)
    step("safe-suite --help", check_help, work)
    step("train crpo SafeCartPole-v0, 1 iteration", check_train, work, "cartpole_crpo", "--env", "SafeCartPole-v0")
    step(
        "train crpo SafeHopperVelocity-v0, 1 iteration of 1000 steps",
        check_train,
        work,
        "hopper_crpo",
        "--env",
        "SafeHopperVelocity-v0",
        "--steps-per-iteration",
        "1000",
        "--set",
        "num_envs=1",
    )
    step("eval the CartPole run", check_eval, work)
    step("record SafeCartPole-v0, random policy", check_record, work, "--env", "SafeCartPole-v0")
    step("record the Hopper run", check_record, work, "--checkpoint", str(work / "hopper_crpo"))

    if arguments.work is None:
        shutil.rmtree(work, ignore_errors=True)
    passed = sum(ok for _, ok in RESULTS)
    failed = len(RESULTS) - passed
    if failed:
        print("smoke: failed steps: " + "; ".join(name for name, ok in RESULTS if not ok), flush=True)
    print(f"smoke: {passed} passed, {failed} failed", flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
