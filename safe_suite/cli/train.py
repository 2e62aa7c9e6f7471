"""``safe-suite train``: train one algorithm on one env into a run folder, around ``algos.train``.

Heavy imports (torch, the trainers) happen inside :func:`run` so that building the ``safe-suite``
parser stays fast. Bad arguments end with one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import signal
import sys
import textwrap
from pathlib import Path
from typing import TYPE_CHECKING, Optional

from algos.config import (
    ALGORITHMS,
    ConfigError,
    TrainConfig,
    apply_overrides,
    config_for_task,
    config_help,
    preset_assignments,
    presets_help,
    task_defaults_help,
)
from safe_suite.cli._common import fail, keep_earlier_recording, velocity_robots

if TYPE_CHECKING:
    from safe_suite.recording import TrainingRecorder

HELP = f"train one of {', '.join(ALGORITHMS)} on one env into a run folder"
DESCRIPTION = textwrap.fill(
    f"Train one algorithm ({', '.join(ALGORITHMS)}) on one env: constrained CartPole or Acrobot (discrete or "
    f"continuous actions) or a velocity-constrained robot ({', '.join(velocity_robots())}; safe-suite envs lists "
    "the ids). The run folder gets config.json, metrics.csv, checkpoint.pt and, for CRPO, "
    "policy_out.pt (its w_out); --resume continues it.", 100)
ENV_HELP = ("env id: SafeCartPole-v0, SafeAcrobot-v0, their Continuous variants, or a velocity robot such as "
            "SafeHopperVelocity-v0 (safe-suite envs lists them all)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``train``'s options to ``parser``; its epilog lists every ``--set`` key and the task defaults."""
    defaults = TrainConfig()
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.description = DESCRIPTION
    parser.epilog = ("settings for --set KEY=VALUE (name = default: meaning):\n" + config_help()
                     + "\n\neach task family starts from its row of defaults (then --preset, then --set):\n"
                     + task_defaults_help()
                     + "\n\npresets (--preset NAME), the settings the docs recommend:\n" + presets_help())
    parser.add_argument("--algo", required=True, choices=ALGORITHMS, help="the trainer")
    parser.add_argument("--env", required=True, metavar="ID", help=ENV_HELP)
    parser.add_argument("--seed", type=int, default=defaults.seed, help="run seed (default %(default)s)")
    parser.add_argument("--iterations", type=int, required=True, metavar="N",
                        help="training iterations (one batch and one policy step each)")
    parser.add_argument("--out", required=True, metavar="DIR", help="run folder")
    parser.add_argument("--steps-per-iteration", type=int, default=None, metavar="N",
                        help=f"env steps per iteration (default {defaults.steps_per_iteration}, velocity tasks 20000: "
                             "the task family's row below); same as --set steps_per_iteration=N")
    parser.add_argument("--preset", default=None, metavar="NAME",
                        help="a named set of recommended settings (list below), applied before --set")
    parser.add_argument("--set", dest="settings", action="append", default=[], metavar="KEY=VALUE",
                        help="any config field, repeatable (list below)")
    parser.add_argument("--resume", action="store_true",
                        help="continue the run in --out from its checkpoint (a fresh start if none)")
    parser.add_argument("--rerun", default=None, metavar="MODE",
                        help="record training with rerun: save:PATH.rrd, spawn or connect[:URL]")
    parser.add_argument("--rerun-every", type=int, default=10, metavar="K",
                        help="with --rerun, add one episode's 3D replay every K iterations (default %(default)s)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def build_train_config(args: argparse.Namespace) -> TrainConfig:
    """The run config from parsed arguments; raises ConfigError for a bad value."""
    config = config_for_task(args.env, algo=args.algo, seed=args.seed, iterations=args.iterations)
    if getattr(args, "preset", None):
        config = apply_overrides(config, preset_assignments(args.preset, [args.algo])[args.algo])
    config = apply_overrides(config, args.settings)
    if args.steps_per_iteration is not None:
        config = apply_overrides(config, [f"steps_per_iteration={args.steps_per_iteration}"])
    return config.validate()


def make_recorder(mode: Optional[str], config: TrainConfig, replay_every: int) -> Optional[TrainingRecorder]:
    """The rerun training recorder for ``--rerun MODE`` (None without one).

    The target is checked here, before any training: an unwritable ``save:`` path, ``spawn``
    without a display or ``connect`` with no viewer listening is a ConfigError (one line).
    """
    if mode is None:
        return None
    if replay_every < 1:
        raise ConfigError(f"--rerun-every must be a positive integer, got {replay_every}")
    from safe_suite.recording import RecordingModeError, open_training_recording

    try:
        return open_training_recording(mode, config.env_id, config.cost_limits, replay_every=replay_every,
                                       recording_name=f"{config.algo} {config.env_id} seed {config.seed}")
    except (RecordingModeError, ValueError) as error:
        raise ConfigError(str(error)) from None


def _fail(message: str, status: int = 2) -> int:
    return fail("safe-suite", message, status)


def run(args: argparse.Namespace) -> int:
    """Train as asked; 0 when done, 2 for bad arguments, 1 for a run that fails, 128 + signal when interrupted."""
    from algos.run_folder import RunFolderError

    try:
        config = build_train_config(args)
        out = Path(args.out)
        if out.exists() and not out.is_dir():
            raise ConfigError(f"--out {out} is an existing file; expected a run folder (new, or one to --resume)")
        from algos.train import check_env_id

        check_env_id(config.env_id)
        mode, note = keep_earlier_recording(args.rerun)
        recorder = make_recorder(mode, config, args.rerun_every)
        if recorder is not None and not recorder.replays:
            print(f"rerun recording: {config.env_id}'s observations do not hold its state, so the recording has the "
                  "training curves without episode replays (record a trained policy with safe-suite record --checkpoint)")
    except (ConfigError, RunFolderError) as error:
        return _fail(str(error))
    if note:
        print(f"safe-suite train: {note}", file=sys.stderr)
    from algos.run_folder import FolderLocked
    from algos.train import NonFiniteError, TrainingError, format_summary, train

    previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        result = train(config, args.out, resume=args.resume, recorder=recorder,
                       progress=not args.quiet)
    except (ConfigError, FolderLocked) as error:
        return _fail(str(error))
    except (NonFiniteError, RunFolderError) as error:
        return _fail(str(error), status=1)
    except TrainingError as error:
        return _fail(str(error))
    except _Interrupted as interrupt:
        return _fail(f"interrupted ({interrupt}); the last finished iteration is kept; run the same command "
                     f"with --resume to continue", status=128 + signal.SIGTERM)
    except KeyboardInterrupt:
        return _fail("interrupted (SIGINT); the last finished iteration is kept; run the same command "
                     "with --resume to continue", status=128 + signal.SIGINT)
    finally:
        signal.signal(signal.SIGTERM, previous)
        if recorder is not None:
            recorder.close()  # flushes the buffered rows; a saved file gets its footer
    print(format_summary(result))
    if mode:
        print(f"rerun recording: {mode}")
    return 0


class _Interrupted(Exception):
    """SIGTERM during training."""


def _raise_interrupt(signum: int, _frame: object) -> None:
    raise _Interrupted(signal.Signals(signum).name)
