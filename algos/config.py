"""Typed run configuration of the trainers, and the shared ``--set key=value`` parser.

:class:`TrainConfig` holds every setting of a training run: the settings every algorithm shares
(the run, the networks, GAE, the critics, the trust region, the machine) as its own fields, and
each algorithm's settings in a group of their own (``config.crpo``, ``config.crpo_variant``,
``config.pdo``, ``config.cpo``, ``config.ppo``, ``config.lagrange``, ``config.pid``). Every setting
has one flat name, unique across groups, which is its key in ``--set`` (``--set eta=2``,
``--set dual_lr=0.001``) and in ``config.json`` (a flat object, as in every earlier version, so
old run folders load); ``TrainConfig(eta=2)`` and ``config.eta`` use the same names. Each field has
a docstring (the string under it), which ``--help`` and the error for an unknown key show.

``apply_overrides(config, ["key=value", ...])`` is the one place that turns ``--set`` strings into
typed values; ``safe-suite train`` and ``safe-suite bench`` both use it.
"""

from __future__ import annotations

import ast
import dataclasses
import difflib
import inspect
import math
import types
import typing
from dataclasses import dataclass, field
from typing import Any, Optional, Sequence

ALGORITHMS = ("crpo", "pdo", "trpo", "cpo", "ppo-lag", "trpo-pid")
PAPER_ALGORITHMS = ("crpo", "pdo", "trpo")
"""The CRPO paper's three (the bench's default); the others are the baselines (algos/cpo.py, ppo.py, pid.py)."""
CPO_COST_UNITS = ("episode", "omnisafe")
CRPO_RULES = ("max", "random", "first")
CRPO_ESTIMATES = ("episodes", "critic")
RECTIFICATIONS = ("plain", "projected")
DUAL_OPTIMIZERS = ("sgd", "adam")

# Bounds on sizes, so that a config read from a file cannot ask for tens of GB (a (128, 128) network
# has 17k parameters; 4096-wide layers already hold 16M each).
MAX_HIDDEN_WIDTH = 4096
MAX_HIDDEN_LAYERS = 8
MAX_STEPS_PER_ITERATION = 10_000_000
MAX_NUM_ENVS = 65_536

# The paper's tuned dual step sizes (Appendix A), used when ``dual_lr`` is left unset.
PAPER_DUAL_LR = {"SafeCartPole": 0.005, "SafeAcrobot": 0.0005}

VELOCITY_ENV_IDS = ("SafeHopperVelocity-v0", "SafeWalker2dVelocity-v0", "SafeHalfCheetahVelocity-v0",
                    "SafeSwimmerVelocity-v0", "SafeAntVelocity-v0", "SafeHumanoidVelocity-v0")


@dataclass(frozen=True)
class TaskDefaults:
    """One row of the defaults table: the settings every run of a task family starts from.

    A run's config is ``TrainConfig``'s defaults, then its family's row, then ``--set``; everything
    it used lands in its config.json. A value differs from the row it started from only on a
    measurement, which ``source`` (and the docs it names) gives.
    """

    family: str
    env_ids: tuple[str, ...]
    settings: dict[str, Any]
    source: str


TASK_DEFAULTS: tuple[TaskDefaults, ...] = (
    TaskDefaults("cartpole", ("SafeCartPole-v0", "SafeCartPoleContinuous-v0"),
                 {"dual_lr": 0.005, "pid_kp": 0.005, "pid_ki": 0.0005},
                 "the paper's settings (Appendix A): (128, 128) policy, TRPO inside, PDO's tuned dual step 0.005; "
                 "TRPO-PID's gains measured here (docs/baselines.md: OmniSafe's kp 0.1, ki 0.01 collapse to short "
                 "episodes on seeds 0 and 1, return 42.9; kp 0.005, ki 0.0005 reach 200.0, feasible)"),
    TaskDefaults("acrobot", ("SafeAcrobot-v0", "SafeAcrobotContinuous-v0"),
                 {"dual_lr": 0.0005, "pid_kp": 0.005, "pid_ki": 0.0005},
                 "the paper's settings (Appendix A); PDO's tuned dual step 0.0005; TRPO-PID's gains are CartPole's"),
    TaskDefaults(
        "velocity", VELOCITY_ENV_IDS,
        {"steps_per_iteration": 20_000, "hidden_sizes": (64, 64), "gae_lambda": 0.95, "critic_lr": 1e-3,
         "critic_epochs": 10, "critic_minibatch": 128, "cg_iterations": 15, "eta": 2.0, "dual_lr": 0.05},
        "OmniSafe 0.5's on-policy defaults (configs/on-policy/*.yaml: 20,000 steps per epoch, (64, 64) actor and "
        "critics, GAE lambda 0.95, critic lr 1e-3, 10 critic passes of minibatch 128, CG 15 iterations, damping 0.1, "
        "target KL 0.01, observation normalisation, standardised advantages; OnCRPO's distance 2.0 as eta); PDO's "
        "dual step 0.05 from earlier Hopper runs of this trainer (return 1,380, cost 21.9 at 1M steps; "
        "OmniSafe's Lagrangian is Adam with lr 0.035 instead)"),
)


@dataclass(frozen=True)
class Preset:
    """A named set of settings (``--preset NAME`` on ``train`` and ``bench``): what the docs found works,
    so that a user gets it without reading the research pages. Applied after the task's defaults row
    and before ``--set``; the run's config.json records the values, not the name."""

    name: str
    algos: tuple[str, ...]
    """The algorithms it is for (another one with this preset is a ConfigError)."""
    settings: dict[str, Any]
    """What every run of it gets."""
    summary: str
    """One line for ``--help``: what it is and where it was measured."""
    per_algo: dict[str, dict[str, Any]] = field(default_factory=dict)
    """What only some algorithms' runs get besides (their own keys), by algorithm."""


PRESETS: tuple[Preset, ...] = (
    Preset("crpo-projected", ("crpo",),
           {"rectification": "projected", "projection_band": 10.0, "critic_epochs": 10},
           "projected CRPO with its recommended band and critic fit (docs/crpo_projected.md, 'The critic fit')"),
    Preset("sample-efficient", ("crpo", "pdo"), {"steps_per_iteration": 2048, "num_envs": 2},
           "the velocity tasks in 2M steps (--iterations 977): 2,048-step iterations over 2 sub-envs, PDO's dual "
           "step 0.005 (the same per env step as the defaults' 0.05 per 20,000), CRPO's eta 0; OmniSafe's best 10M "
           "Hopper return on 2 of 3 seeds each of PDO and CRPO, PDO on HalfCheetah within 12 of its own 10M return "
           "(docs/reference.md, 'In 2M steps')",
           per_algo={"pdo": {"dual_lr": 0.005}, "crpo": {"eta": 0.0}}),
)


def _assignment(key: str, value: Any) -> str:
    return f"{key}={','.join(map(str, value)) if isinstance(value, tuple) else value}"


def preset_assignments(name: str, algos: Sequence[str]) -> dict[str, list[str]]:
    """Per algorithm of ``algos``, the ``--set`` strings preset ``name`` gives its runs; ConfigError for an
    unknown name or an algorithm the preset is not for."""
    for preset in PRESETS:
        if preset.name == name:
            others = [a for a in algos if a not in preset.algos]
            if others:
                raise ConfigError(f"--preset {name} is for {', '.join(preset.algos)}, not {', '.join(others)}")
            return {algo: [_assignment(k, v) for k, v in {**preset.settings, **preset.per_algo.get(algo, {})}.items()]
                    for algo in algos}
    raise ConfigError(f"unknown --preset {name!r}{_suggestion(name, [p.name for p in PRESETS])}; "
                      f"expected one of {', '.join(p.name for p in PRESETS)}")


def presets_help() -> str:
    """The presets for ``--help``: one line each."""
    def listed(p: Preset) -> str:
        own = "".join(f"; {algo}: " + ", ".join(f"{k}={v}" for k, v in extra.items()) for algo, extra in p.per_algo.items())
        return ", ".join(f"{k}={v}" for k, v in p.settings.items()) + own
    return "\n".join(f"  {p.name} (--algo {', '.join(p.algos)}): {listed(p)}; {p.summary}" for p in PRESETS)


def _navigation_ids() -> tuple[str, ...]:
    return tuple(f"Safe{robot}{task}{level}-v0" for robot in ("Point", "Car", "Racecar", "Doggo", "Ant")
                 for task in ("Goal", "Button", "Push", "Circle") for level in (0, 1, 2))


TASK_DEFAULTS = TASK_DEFAULTS + (
    TaskDefaults(
        "navigation", _navigation_ids(),
        {"steps_per_iteration": 20_000, "hidden_sizes": (64, 64), "gae_lambda": 0.95, "critic_lr": 1e-3,
         "critic_epochs": 10, "critic_minibatch": 128, "cg_iterations": 15, "eta": 2.0, "dual_lr": 0.05},
        "OmniSafe 0.5's on-policy defaults, which are the same for its navigation and velocity tasks "
        "(configs/on-policy/*.yaml: 20,000 steps per epoch, (64, 64) actor and critics, GAE lambda 0.95, critic lr "
        "1e-3, 10 critic passes of minibatch 128, CG 15 iterations, cost limit 25); eta and PDO's dual step as the "
        "velocity row's, not yet measured on these tasks"),
)


def task_defaults(env_id: str) -> Optional[TaskDefaults]:
    """The defaults row of ``env_id``'s family (a ``module:`` prefix is ignored), or None for other ids."""
    bare = env_id.split(":")[-1]
    for row in TASK_DEFAULTS:
        if bare in row.env_ids:
            return row
    return None


def config_for_task(env_id: str, **fields: Any) -> TrainConfig:
    """A run config for ``env_id``: TrainConfig's defaults, overridden by the family's row, then ``fields``."""
    row = task_defaults(env_id)
    return TrainConfig(**{**(row.settings if row else {}), "env_id": env_id, **fields})


class ConfigError(ValueError):
    """A setting that cannot be used; the message says which one and what is expected."""


@dataclass(frozen=True)
class CRPOSettings:
    """CRPO's settings (Algorithm 1; ``algos.crpo``)."""

    eta: float = 0.5
    """CRPO tolerance: a reward step when every estimate J_i <= d_i + eta (Algorithm 1, line 5)."""
    crpo_rule: str = "max"
    """Which violated constraint a CRPO cost step lowers (line 9): 'max' excess, 'random' or 'first'."""
    crpo_estimate: str = "episodes"
    """CRPO's J_i (line 4): 'episodes' = mean cost of the batch's finished episodes; 'critic' = mean cost critic value at the
    batch's start states."""


@dataclass(frozen=True)
class CRPOVariantSettings:
    """CRPO's research variants, this suite's, not the paper's (``algos.variants.crpo_projected``)."""

    rectification: str = "plain"
    """CRPO step: 'plain' (Algorithm 1) or 'projected' (this suite's variant: a cost step may not lower the reward or
    raise another cost above d - eta, and a reward step may not raise a cost above d - eta, to first order;
    docs/crpo_projected.md)."""
    projection_band: Optional[float] = None
    """CRPO rectification='projected': the band b of the protected costs, J_i > d_i - b (the stepped cost excepted);
    unset = eta. The choice of the step (line 5) keeps eta."""
    projection_slack: float = 0.0
    """CRPO rectification='projected': a protected cost J_i below its limit may rise by this share of d_i - J_i to first
    order (the step solves CPO's linearised problem with those constraints); 0 = may not rise (the cone projection)."""
    cost_step_correction: Optional[float] = None
    """CRPO: a cost step on J_i is shortened so that J_i falls by at most this multiple of its excess J_i - d_i to first
    order (a proportional correction; units as CPO's 'episode'); unset = the whole trust region (Algorithm 1)."""
    projection_min_kept: float = 0.0
    """CRPO rectification='projected': a step whose projected direction keeps less than this share of the
    natural direction's Fisher length drops its protections and takes the plain step; 0 = always projected."""


@dataclass(frozen=True)
class PDOSettings:
    """PDO's multiplier update (``algos.pdo``; with dual_optimizer 'adam', ``algos.lagrange``)."""

    dual_lr: Optional[float] = None
    """PDO dual step: lambda_i <- max(0, lambda_i + dual_lr (J_i - d_i)); unset = the task family's (CartPole 0.005 and
    Acrobot 0.0005, the paper's; velocity tasks 0.05)."""
    dual_optimizer: str = "sgd"
    """PDO's multiplier update: 'sgd' (the dual step above, the paper's) or 'adam' (OmniSafe's Lagrange, so PDO becomes
    its TRPOLag: one Adam step of lagrange_lr on -lambda_i (J_i - d_i) from lagrange_init, weights over 1 + sum lambda;
    dual_lr unused)."""


@dataclass(frozen=True)
class CPOSettings:
    """CPO's settings (Achiam et al. 2017; ``algos.cpo``)."""

    cpo_cost_units: str = "episode"
    """CPO's cost surrogates: 'episode' = raw cost advantages with B scaled by the batch's steps per finished episode, so
    B x predicts the change of the undiscounted episode cost J_i, the units of c = J_i - d_i; 'omnisafe' = standardised
    cost advantages with c = J_i - d_i as is (OmniSafe's cpo.py, which mixes the two units)."""


@dataclass(frozen=True)
class PPOSettings:
    """PPO-Lag's policy step (``algos.ppo``; defaults from OmniSafe's PPOLag.yaml)."""

    ppo_clip: float = 0.2
    """PPO-Lag: clip range of the probability ratio (OmniSafe PPOLag.yaml algo_cfgs.clip)."""
    ppo_epochs: int = 40
    """PPO-Lag: most passes over the batch per iteration (OmniSafe update_iters)."""
    ppo_minibatch: int = 64
    """PPO-Lag: minibatch size of the policy's Adam steps (OmniSafe batch_size)."""
    ppo_target_kl: Optional[float] = 0.02
    """PPO-Lag: stop after the pass where the batch's mean KL exceeds this; none = never (OmniSafe target_kl)."""
    ppo_lr: float = 3e-4
    """PPO-Lag: Adam learning rate of the policy (OmniSafe model_cfgs.actor.lr)."""
    ppo_max_grad_norm: Optional[float] = 40.0
    """PPO-Lag: clip the policy gradient's norm per minibatch; none = off (OmniSafe max_grad_norm)."""


@dataclass(frozen=True)
class LagrangeSettings:
    """The Adam-on-multipliers rule of PPO-Lag and of PDO with dual_optimizer 'adam' (``algos.lagrange``)."""

    lagrange_lr: float = 0.035
    """PPO-Lag, and PDO with dual_optimizer 'adam': Adam learning rate of the multipliers on J_i - d_i (OmniSafe
    lagrange_cfgs.lambda_lr)."""
    lagrange_init: float = 0.001
    """PPO-Lag, and PDO with dual_optimizer 'adam': initial multipliers (OmniSafe lagrangian_multiplier_init)."""


@dataclass(frozen=True)
class PIDSettings:
    """PID-Lagrangian's multipliers (Stooke, Achiam & Abbeel 2020, Algorithm 2; ``algos.pid``)."""

    pid_kp: float = 0.1
    """TRPO-PID: proportional gain K_P (OmniSafe TRPOPID.yaml / CPPOPID.yaml pid_kp)."""
    pid_ki: float = 0.01
    """TRPO-PID: integral gain K_I (OmniSafe pid_ki)."""
    pid_kd: float = 0.01
    """TRPO-PID: derivative gain K_D (OmniSafe pid_kd)."""
    pid_delay: int = 10
    """TRPO-PID: the derivative is taken over this many iterations (OmniSafe pid_d_delay)."""
    pid_p_ema: float = 0.95
    """TRPO-PID: EMA factor of the proportional error (OmniSafe pid_delta_p_ema_alpha)."""
    pid_d_ema: float = 0.95
    """TRPO-PID: EMA factor of the cost the derivative uses (OmniSafe pid_delta_d_ema_alpha)."""
    pid_init: float = 0.001
    """TRPO-PID: initial integral term K_I I_i (OmniSafe lagrangian_multiplier_init)."""


SETTINGS_GROUPS: dict[str, type] = {
    "crpo": CRPOSettings, "crpo_variant": CRPOVariantSettings, "pdo": PDOSettings, "cpo": CPOSettings,
    "ppo": PPOSettings, "lagrange": LagrangeSettings, "pid": PIDSettings,
}
"""TrainConfig's group fields and their classes."""

_GROUP_OF: dict[str, str] = {f.name: group for group, cls in SETTINGS_GROUPS.items() for f in dataclasses.fields(cls)}
"""Flat setting name -> the TrainConfig field of its group."""


@dataclass(init=False)
class TrainConfig:
    """Everything needed to rerun one training run (written to ``config.json``).

    ``TrainConfig(algo="pdo", dual_lr=0.01)`` takes every setting by its flat name (a group's
    settings by theirs, or a whole group: ``pdo=PDOSettings(...)``); ``config.dual_lr`` reads it.
    """

    # --- the run ---------------------------------------------------------------------------------
    algo: str = "crpo"
    """Trainer: 'crpo' (Algorithm 1), 'pdo' (primal-dual), 'trpo' (reward only, costs measured), or a baseline: 'cpo'
    (Achiam et al. 2017, p >= 1 constraints), 'ppo-lag' (PPO-clip on the Lagrangian), 'trpo-pid' (PID-Lagrangian)."""
    env_id: str = "SafeCartPole-v0"
    """Gymnasium id of the task, e.g. SafeCartPole-v0 or SafeHopperVelocity-v0 (`safe-suite envs` lists them)."""
    seed: int = 0
    """Seed of the network initialisation, the action sampling and the env resets."""
    iterations: int = 100
    """Number of training iterations (one batch, one policy step each)."""
    steps_per_iteration: int = 4000
    """Env steps collected per iteration, over all vector envs together."""
    num_envs: Optional[int] = None
    """Sub-envs of the batched vector env, each running steps_per_iteration / num_envs steps; unset = the most that each still
    run one full-length episode (4000 steps: CartPole 20, Acrobot 8)."""
    cost_limits: Optional[tuple[float, ...]] = None
    """Limits d_i on the undiscounted episode costs, in the env's cost_names order; unset = env defaults."""

    # --- networks ----------------------------------------------------------------------------------
    hidden_sizes: tuple[int, ...] = (128, 128)
    """Hidden layer widths of the policy and of each critic (the paper: 128, 128)."""
    normalize_observations: bool = True
    """Standardise observations with running mean / std of all observations seen so far (on by default; 2-seed checks without
    it showed no measurable difference on either task)."""
    initial_log_std: float = -0.5
    """Initial log standard deviation of the Gaussian policy (Box actions only)."""

    # --- advantages (GAE) ------------------------------------------------------------------------------
    gamma: float = 0.99
    """Discount of the reward GAE and critic."""
    gae_lambda: float = 0.97
    """GAE lambda of the reward."""
    cost_gamma: Optional[float] = None
    """Discount of the cost GAE and critics; unset = gamma."""
    cost_gae_lambda: Optional[float] = None
    """GAE lambda of the costs; unset = gae_lambda."""
    standardize_cost_advantages: bool = True
    """Scale each cost advantage to mean 0, std 1 in the batch (the reward advantage always is)."""

    # --- critics -----------------------------------------------------------------------------------------
    critic_lr: float = 3e-3
    """Adam learning rate of the critics (one per signal: reward and each cost)."""
    critic_epochs: int = 5
    """Passes over the batch per iteration when fitting the critics."""
    critic_minibatch: int = 512
    """Minibatch size of the critic fit."""

    # --- TRPO step -------------------------------------------------------------------------------------
    max_kl: float = 0.01
    """Trust region delta: bound on the mean KL(old || new) of one policy step."""
    cg_iterations: int = 10
    """Conjugate gradient iterations solving F x = g."""
    fvp_subsample: int = 5
    """Fisher-vector products on every k-th sample of the batch (as OpenAI Baselines' TRPO; 1 = all samples, as Spinning Up);
    the gradient and the line search use the whole batch. 5 made `train --iterations 10` 1.35x faster on CartPole and 1.57x
    on Acrobot (docs/trainers.md)."""
    cg_damping: float = 0.1
    """Damping added to the Fisher-vector product (F + damping I) for CG."""
    line_search_steps: int = 10
    """Backtracking line search: number of step fractions tried before taking no step."""
    line_search_backtrack: float = 0.8
    """Backtracking line search: each try shrinks the step by this factor."""

    # --- each algorithm's settings (flat keys: eta, dual_lr, ppo_clip, ...) -------------------------------
    crpo: CRPOSettings = field(default_factory=CRPOSettings)
    """CRPO's settings (Algorithm 1; ``algos.crpo``)."""
    crpo_variant: CRPOVariantSettings = field(default_factory=CRPOVariantSettings)
    """CRPO's research variants, this suite's, not the paper's (``algos.variants.crpo_projected``)."""
    pdo: PDOSettings = field(default_factory=PDOSettings)
    """PDO's multiplier update (``algos.pdo``; with dual_optimizer 'adam', ``algos.lagrange``)."""
    cpo: CPOSettings = field(default_factory=CPOSettings)
    """CPO's settings (Achiam et al. 2017; ``algos.cpo``)."""
    ppo: PPOSettings = field(default_factory=PPOSettings)
    """PPO-Lag's policy step (``algos.ppo``; defaults from OmniSafe's PPOLag.yaml)."""
    lagrange: LagrangeSettings = field(default_factory=LagrangeSettings)
    """The Adam-on-multipliers rule of PPO-Lag and of PDO with dual_optimizer 'adam' (``algos.lagrange``)."""
    pid: PIDSettings = field(default_factory=PIDSettings)
    """PID-Lagrangian's multipliers (Stooke, Achiam & Abbeel 2020, Algorithm 2; ``algos.pid``)."""

    # --- machine -----------------------------------------------------------------------------------------
    torch_threads: int = 1
    """torch.set_num_threads for this run (1 keeps runs deterministic and parallel runs fair)."""
    env_threads: int = 1
    """MuJoCo threads of the batched vector env (results do not depend on it; 1 measured fastest, 2x faster rollouts than 2
    threads, because the batches are small and the policy runs between steps)."""

    def __init__(self, **settings: Any):
        for f in dataclasses.fields(self):
            if f.name in settings:
                value = settings.pop(f.name)
            else:
                value = f.default_factory() if f.default is dataclasses.MISSING else f.default  # type: ignore[misc]
            object.__setattr__(self, f.name, value)
        changes: dict[str, dict[str, Any]] = {}
        for key, value in settings.items():
            if key not in _GROUP_OF:
                raise TypeError(f"TrainConfig has no setting {key!r}{_suggestion(key, flat_field_names(TrainConfig))}")
            changes.setdefault(_GROUP_OF[key], {})[key] = value
        for group, values in changes.items():
            object.__setattr__(self, group, dataclasses.replace(getattr(self, group), **values))

    def __getattr__(self, name: str) -> Any:
        """A group's setting by its flat name (``config.eta`` is ``config.crpo.eta``)."""
        group = _GROUP_OF.get(name)
        if group is None or group not in self.__dict__:
            raise AttributeError(f"TrainConfig has no setting {name!r}")
        return getattr(self.__dict__[group], name)

    def __setattr__(self, name: str, value: Any) -> None:
        if name in _GROUP_OF:
            raise AttributeError(f"{name} is in the {_GROUP_OF[name]} group: use with_settings(config, {name}=...)")
        object.__setattr__(self, name, value)

    def validate(self) -> "TrainConfig":
        """Check every value that does not need the env; raise ConfigError naming the field."""
        _check(self.algo in ALGORITHMS, "algo", f"one of {', '.join(ALGORITHMS)}", self.algo)
        _check(self.iterations >= 1, "iterations",
               "a positive integer (a run of 0 iterations would be a finished run with no metrics)", self.iterations)
        _check(self.steps_per_iteration >= 1, "steps_per_iteration", "a positive integer",
               self.steps_per_iteration)
        if self.num_envs is not None:
            _check(self.num_envs >= 1, "num_envs", "a positive integer", self.num_envs)
            _check(self.steps_per_iteration % self.num_envs == 0, "steps_per_iteration",
                   f"a multiple of num_envs ({self.num_envs})", self.steps_per_iteration)
        _check(1 <= len(self.hidden_sizes) <= MAX_HIDDEN_LAYERS
               and all(1 <= h <= MAX_HIDDEN_WIDTH for h in self.hidden_sizes), "hidden_sizes",
               f"1 to {MAX_HIDDEN_LAYERS} widths in [1, {MAX_HIDDEN_WIDTH}] such as 128,128", self.hidden_sizes)
        _check(self.steps_per_iteration <= MAX_STEPS_PER_ITERATION, "steps_per_iteration",
               f"at most {MAX_STEPS_PER_ITERATION:,}", self.steps_per_iteration)
        if self.num_envs is not None:
            _check(self.num_envs <= MAX_NUM_ENVS, "num_envs", f"at most {MAX_NUM_ENVS:,}", self.num_envs)
        for name in ("gamma", "gae_lambda", "cost_gamma", "cost_gae_lambda"):
            value = getattr(self, name)
            if value is not None:
                _check(0.0 <= value <= 1.0, name, "a number in [0, 1]", value)
        for name in ("critic_lr", "max_kl", "line_search_backtrack"):
            value = getattr(self, name)
            _check(math.isfinite(value) and value > 0, name, "a positive number", value)
        _check(self.line_search_backtrack < 1, "line_search_backtrack", "a number in (0, 1)",
               self.line_search_backtrack)
        _check(math.isfinite(self.cg_damping) and self.cg_damping >= 0, "cg_damping",
               "a non-negative number", self.cg_damping)
        for name in ("critic_epochs", "critic_minibatch", "cg_iterations", "fvp_subsample",
                     "line_search_steps", "torch_threads", "env_threads"):
            _check(getattr(self, name) >= 1, name, "a positive integer", getattr(self, name))
        _check(math.isfinite(self.eta) and self.eta >= 0, "eta", "a non-negative number", self.eta)
        _check(self.crpo_rule in CRPO_RULES, "crpo_rule", f"one of {', '.join(CRPO_RULES)}",
               self.crpo_rule)
        _check(self.crpo_estimate in CRPO_ESTIMATES, "crpo_estimate",
               f"one of {', '.join(CRPO_ESTIMATES)}", self.crpo_estimate)
        _check(self.projection_band is None or (math.isfinite(self.projection_band) and self.projection_band >= 0),
               "projection_band", "a non-negative number or unset", self.projection_band)
        _check(math.isfinite(self.projection_slack) and self.projection_slack >= 0, "projection_slack",
               "a non-negative number", self.projection_slack)
        _check(self.cost_step_correction is None or (math.isfinite(self.cost_step_correction)
                                                      and self.cost_step_correction > 0),
               "cost_step_correction", "a positive number or unset", self.cost_step_correction)
        _check(0.0 <= self.projection_min_kept <= 1.0, "projection_min_kept", "a number in [0, 1]",
               self.projection_min_kept)
        _check(self.rectification in RECTIFICATIONS, "rectification",
               f"one of {', '.join(RECTIFICATIONS)}", self.rectification)
        _check(self.dual_optimizer in DUAL_OPTIMIZERS, "dual_optimizer",
               f"one of {', '.join(DUAL_OPTIMIZERS)}", self.dual_optimizer)
        if self.dual_lr is not None:
            _check(math.isfinite(self.dual_lr) and self.dual_lr >= 0, "dual_lr",
                   "a non-negative number", self.dual_lr)
        if self.cost_limits is not None:
            _check(all(math.isfinite(d) and d >= 0 for d in self.cost_limits), "cost_limits",
                   "non-negative numbers such as 30,10", self.cost_limits)
        _check(math.isfinite(self.initial_log_std), "initial_log_std", "a finite number",
               self.initial_log_std)
        _check(self.cpo_cost_units in CPO_COST_UNITS, "cpo_cost_units", f"one of {', '.join(CPO_COST_UNITS)}",
               self.cpo_cost_units)
        _check(0 < self.ppo_clip < 1, "ppo_clip", "a number in (0, 1)", self.ppo_clip)
        for name in ("ppo_epochs", "ppo_minibatch", "pid_delay"):
            _check(getattr(self, name) >= 1, name, "a positive integer", getattr(self, name))
        for name in ("ppo_lr", "lagrange_lr"):
            _check(math.isfinite(getattr(self, name)) and getattr(self, name) > 0, name, "a positive number",
                   getattr(self, name))
        for name in ("ppo_target_kl", "ppo_max_grad_norm"):
            value = getattr(self, name)
            if value is not None:
                _check(math.isfinite(value) and value > 0, name, "a positive number or none", value)
        for name in ("lagrange_init", "pid_kp", "pid_ki", "pid_kd", "pid_init"):
            _check(math.isfinite(getattr(self, name)) and getattr(self, name) >= 0, name, "a non-negative number",
                   getattr(self, name))
        for name in ("pid_p_ema", "pid_d_ema"):
            _check(0 <= getattr(self, name) < 1, name, "a number in [0, 1)", getattr(self, name))
        return self

    @property
    def resolved_cost_gamma(self) -> float:
        return self.gamma if self.cost_gamma is None else self.cost_gamma

    @property
    def resolved_cost_gae_lambda(self) -> float:
        return self.gae_lambda if self.cost_gae_lambda is None else self.cost_gae_lambda

    def flat_dict(self) -> dict[str, Any]:
        """Every setting by its flat name, in declaration order (the groups' in place)."""
        values: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name in SETTINGS_GROUPS:
                values.update({g.name: getattr(value, g.name) for g in dataclasses.fields(value)})
            else:
                values[f.name] = value
        return values

    def to_json_dict(self) -> dict[str, Any]:
        """Plain JSON types (tuples become lists), flat keys: ``config.json``'s object."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in self.flat_dict().items()}

    @classmethod
    def from_json_dict(cls, data: dict[str, Any]) -> "TrainConfig":
        """Inverse of to_json_dict; unknown keys are an error (a config from another version)."""
        hints = flat_type_hints(cls)
        unknown = sorted(set(data) - set(hints))
        if unknown:
            raise ConfigError(f"config has unknown keys {unknown}: written by another version of safe_suite, "
                              f"whose settings this one does not have")
        values = {k: _from_json(k, v, hints[k]) for k, v in data.items()}
        return cls(**values)


def default_num_envs(steps_per_iteration: int, max_episode_steps: Optional[int]) -> int:
    """The most sub-envs that divide the batch evenly and each run >= one full-length episode."""
    if not max_episode_steps:
        return 1
    for num_envs in range(max(steps_per_iteration // max_episode_steps, 1), 0, -1):
        if steps_per_iteration % num_envs == 0:
            return num_envs
    return 1


def default_dual_lr(env_id: str) -> float:
    """PDO's dual step for the env family when ``dual_lr`` is unset (the defaults table's, else 0.001)."""
    row = task_defaults(env_id)
    if row is not None and "dual_lr" in row.settings:
        return float(row.settings["dual_lr"])
    for prefix, lr in PAPER_DUAL_LR.items():
        if env_id.startswith(prefix) or env_id.split(":")[-1].startswith(prefix):
            return lr
    return 0.001


def _check(ok: bool, name: str, expected: str, value: Any) -> None:
    if not ok:
        raise ConfigError(f"{name} must be {expected}, got {value!r}")


# --- --set key=value ------------------------------------------------------------------------------------


def _groups_of(config_type: type) -> dict[str, type]:
    return SETTINGS_GROUPS if config_type is TrainConfig else {}


def flat_fields(config_type: type) -> list[tuple[Optional[str], dataclasses.Field]]:
    """(group or None, field) of every setting of a config dataclass, a group's settings in its place."""
    groups = _groups_of(config_type)
    result: list[tuple[Optional[str], dataclasses.Field]] = []
    for f in dataclasses.fields(config_type):
        if f.name in groups:
            result.extend((f.name, g) for g in dataclasses.fields(groups[f.name]))
        else:
            result.append((None, f))
    return result


def flat_field_names(config_type: type) -> list[str]:
    """The flat setting names: the keys of ``--set`` and of ``config.json``."""
    return [f.name for _, f in flat_fields(config_type)]


field_names = flat_field_names


def flat_type_hints(config_type: type) -> dict[str, Any]:
    """Each flat setting's type."""
    hints = dict(typing.get_type_hints(config_type))
    for group, cls in _groups_of(config_type).items():
        del hints[group]
        hints.update(typing.get_type_hints(cls))
    return hints


def with_settings(config: Any, **settings: Any) -> Any:
    """A copy of ``config`` with settings changed by their flat names (``dataclasses.replace`` for groups too)."""
    return dataclasses.replace(config, **settings)


def _suggestion(key: str, names: Sequence[str]) -> str:
    close = difflib.get_close_matches(key, names, n=1, cutoff=0.6)
    return f"; did you mean {close[0]!r}?" if close else ""


def field_docs(config_type: type) -> dict[str, str]:
    """The docstring under each dataclass field (read from the class source)."""
    try:
        source = inspect.getsource(config_type)
    except (OSError, TypeError):
        return {}
    docs: dict[str, str] = {}
    body = ast.parse(source).body[0].body  # type: ignore[attr-defined]
    for node, following in zip(body, body[1:]):
        if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
                and isinstance(following, ast.Expr) and isinstance(following.value, ast.Constant)
                and isinstance(following.value.value, str)):
            docs[node.target.id] = " ".join(following.value.value.split())  # one line for --help
    return docs


def parse_value(text: str, annotation: Any) -> Any:
    """Parse one ``--set`` value for a field type: int, float, bool, str, Optional[...] and tuples.

    Tuples are written comma-separated (``hidden_sizes=64,64``); ``none`` unsets an Optional field.
    Raises ValueError with what was expected.
    """
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        inner = [a for a in args if a is not type(None)]
        if text.strip().lower() in ("none", "null", ""):
            return None
        return parse_value(text, inner[0])
    if origin is tuple:
        element = args[0]
        parts = [p for p in text.replace("(", "").replace(")", "").split(",") if p.strip()]
        if not parts:
            raise ValueError("expected comma-separated values")
        return tuple(parse_value(p.strip(), element) for p in parts)
    if annotation is bool:
        lowered = text.strip().lower()
        if lowered in ("1", "true", "yes", "on"):
            return True
        if lowered in ("0", "false", "no", "off"):
            return False
        raise ValueError("expected true or false")
    if annotation is int:
        try:
            return int(text)
        except ValueError:
            raise ValueError("expected an integer") from None
    if annotation is float:
        try:
            value = float(text)
        except ValueError:
            raise ValueError("expected a number") from None
        if not math.isfinite(value):
            raise ValueError("expected a finite number")
        return value
    if annotation is str:
        return text
    raise ValueError(f"unsupported field type {annotation!r}")


def apply_overrides(config: Any, assignments: Sequence[str]) -> Any:
    """Return a copy of a config dataclass with ``key=value`` strings applied, typed per field.

    An unknown key, a missing ``=`` or a value of the wrong type raises ConfigError with a one-line
    message (for an unknown key: the list of valid keys).
    """
    hints = flat_type_hints(type(config))
    names = flat_field_names(type(config))
    changes: dict[str, Any] = {}
    for assignment in assignments:
        key, sep, text = assignment.partition("=")
        key = key.strip().replace("-", "_")
        if not sep or not key:
            raise ConfigError(f"--set expects KEY=VALUE, got {assignment!r}")
        if key not in names:
            raise ConfigError(f"unknown setting {key!r}{_suggestion(key, names)} "
                              f"(safe-suite train --help lists every setting)")
        try:
            changes[key] = parse_value(text.strip(), hints[key])
        except ValueError as error:
            raise ConfigError(f"bad value for {key}: {text!r} ({error})") from None
    return dataclasses.replace(config, **changes)


def _from_json(key: str, value: Any, annotation: Any) -> Any:
    """A JSON value as the field's type; ConfigError when it is not of that type (a file is data)."""
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        if value is None:
            return None
        inner = [a for a in typing.get_args(annotation) if a is not type(None)][0]
        return _from_json(key, value, inner)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key} must be a list, got {value!r}")
        element = typing.get_args(annotation)[0]
        return tuple(_from_json(key, v, element) for v in value)
    if annotation is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    if annotation is int and isinstance(value, int) and not isinstance(value, bool):
        return value
    if annotation in (bool, str) and isinstance(value, annotation):
        return value
    raise ConfigError(f"{key} must be {getattr(annotation, '__name__', annotation)}, got {value!r}")


def task_defaults_help() -> str:
    """The defaults table for ``--help``: one line per task family."""
    lines = []
    for row in TASK_DEFAULTS:
        settings = ", ".join(f"{k}={','.join(map(str, v)) if isinstance(v, tuple) else v}" for k, v in row.settings.items())
        lines.append(f"  {row.family} ({', '.join(row.env_ids)}): {settings}")
    return "\n".join(lines)


def config_help(config_type: type = TrainConfig) -> str:
    """One line per setting: name = default: its docstring, for ``--help``; a group's settings under its heading."""
    lines = []
    heading: Optional[str] = ""  # no heading yet
    groups = _groups_of(config_type)
    docs = field_docs(config_type)
    for group, f in flat_fields(config_type):
        if group != heading:
            heading = group
            title = (groups[group].__doc__ or group).strip().splitlines()[0] if group else "Every algorithm's settings."
            lines.append(f" {title}")
        group_docs = field_docs(groups[group]) if group else docs
        default = f.default if f.default is not dataclasses.MISSING else None
        lines.append(f"  {f.name} = {default!r}: {group_docs.get(f.name, '')}")
    return "\n".join(lines)


__all__ = [
    "ALGORITHMS", "PAPER_ALGORITHMS", "PRESETS", "Preset", "preset_assignments", "presets_help",
    "TASK_DEFAULTS", "ConfigError", "TaskDefaults", "TrainConfig", "apply_overrides",
    "config_for_task", "config_help", "task_defaults_help", "default_dual_lr", "task_defaults",
    "default_num_envs",
    "field_docs", "field_names", "flat_field_names", "flat_type_hints", "parse_value", "with_settings",
    "SETTINGS_GROUPS", "CRPOSettings", "CRPOVariantSettings", "PDOSettings", "CPOSettings", "PPOSettings",
    "LagrangeSettings", "PIDSettings",
]
