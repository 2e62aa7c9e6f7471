"""The house: algorithms as registry entries, settings grouped per algorithm, no import cycles, and the
numbers unchanged across the refactor (runs recorded before it, re-run bit for bit)."""

import ast
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

import algos.config as config_module
import algos.registry as registry
from algos.config import ALGORITHMS, SETTINGS_GROUPS, ConfigError, TrainConfig, apply_overrides, config_for_task
from algos.core import RewardOnly
from algos.reproduce import compare_rows, read_metrics_rows, reproduce, same_arithmetic
from algos.train import format_summary, train
from algos.trpo import TRPOStep

torch.set_num_threads(1)

ROOT = Path(__file__).resolve().parents[1]
UNCHANGED = ROOT / "tests" / "fixtures" / "unchanged"


# --- the numbers did not change ------------------------------------------------------------------------------


@pytest.mark.parametrize("run", sorted(p.name for p in UNCHANGED.iterdir() if p.is_dir()))
def test_runs_recorded_before_the_refactor_reproduce_bit_for_bit(run):
    """Each fixture is a 3-iteration run of one algorithm or variant, trained by `safe-suite bench` on the
    code before the registry and the variants' module existed; re-running its config.json gives the same
    metrics.csv text in every column but wall_time (on a machine with the recording machine's arithmetic)."""
    reason = same_arithmetic(UNCHANGED)
    if reason:
        pytest.skip(reason)
    assert reproduce(UNCHANGED / run) == []


def test_reproduce_names_the_first_column_that_differs(tmp_path):
    stored = read_metrics_rows(UNCHANGED / "SafeCartPole-v0__trpo" / "metrics.csv")
    changed = [dict(row) for row in stored]
    changed[1]["return"] = "1.0"
    assert compare_rows(stored, changed) == [f"iteration 2: return {stored[1]['return']} != 1.0"]
    assert compare_rows(stored, stored[:1]) == ["3 rows stored, 1 re-run"]


def test_config_json_of_the_earlier_version_loads_with_the_same_flat_keys_in_the_same_order():
    data = json.loads((UNCHANGED / "SafeCartPole-v0__crpo-projection_band=10" / "config.json").read_text())
    config = TrainConfig.from_json_dict(data)
    assert config.to_json_dict() == data and list(config.to_json_dict()) == list(data)
    assert config.crpo_variant.projection_band == 10.0 and config.projection_band == 10.0


# --- the registry ---------------------------------------------------------------------------------------------


def test_the_registry_has_one_entry_per_algo_name():
    assert tuple(registry.ALGORITHMS) == ALGORITHMS
    with pytest.raises(ConfigError, match="unknown algo 'sac'; expected one of crpo"):
        registry.algorithm("sac")


def test_the_training_loop_names_no_algorithm():
    """algos/train.py holds no algorithm name as a string and imports no algorithm module: the registry says."""
    tree = ast.parse((ROOT / "algos" / "train.py").read_text())
    strings = {node.value for node in ast.walk(tree) if isinstance(node, ast.Constant) and isinstance(node.value, str)}
    assert not strings & set(ALGORITHMS)
    imported = {node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)}
    assert not imported & {"algos.crpo", "algos.pdo", "algos.pid", "algos.cpo", "algos.ppo", "algos.lagrange",
                           "algos.trpo", "algos.variants.crpo_projected"}


def test_a_new_algorithm_is_one_registry_entry(tmp_path, monkeypatch):
    """An algorithm the loop has never heard of (here TRPO on the reward with the costs' rule of nobody)
    trains, checkpoints and resumes from a registry entry alone."""
    entry = registry.Algorithm(
        rule=lambda config, names, limits: RewardOnly(len(names)),
        step=lambda config, policy, names: TRPOStep(policy, config.max_kl, config.cg_iterations, config.cg_damping,
                                                    config.line_search_steps, config.line_search_backtrack),
        estimate=lambda config: "episodes")
    monkeypatch.setitem(registry.ALGORITHMS, "trpo-again", entry)
    monkeypatch.setattr(config_module, "ALGORITHMS", (*ALGORITHMS, "trpo-again"))
    small = dict(steps_per_iteration=400, hidden_sizes=(16, 16), critic_epochs=1)
    result = train(TrainConfig(algo="trpo-again", iterations=2, **small), tmp_path / "new", progress=False)
    reference = train(TrainConfig(algo="trpo", iterations=2, **small), tmp_path / "trpo", progress=False)
    assert result.iterations == 2
    assert read_metrics_rows(tmp_path / "new" / "metrics.csv")[1]["return"] == \
        read_metrics_rows(tmp_path / "trpo" / "metrics.csv")[1]["return"] == str(reference.last_metrics["return"])


def test_crpo_without_its_research_options_is_the_papers_rule_and_step():
    from algos.crpo import CRPOWeighting
    from algos.variants.crpo_projected import ProtectedCRPOWeighting, ProtectedTRPOStep

    plain = TrainConfig(algo="crpo")
    names, limits = ("zone", "angle"), np.array([30.0, 10.0])
    assert type(registry.algorithm("crpo").rule(plain, names, limits)) is CRPOWeighting
    policy = torch.nn.Linear(1, 1)
    assert type(registry.algorithm("crpo").step(plain, policy, names)) is TRPOStep
    for variant in (dict(rectification="projected"), dict(cost_step_correction=2.0)):
        config = TrainConfig(algo="crpo", **variant)
        assert isinstance(registry.algorithm("crpo").rule(config, names, limits), ProtectedCRPOWeighting)
        assert isinstance(registry.algorithm("crpo").step(config, policy, names), ProtectedTRPOStep)


# --- no import cycles; shared types in one small module ------------------------------------------------------


def _module_imports(path: Path, package_root: Path) -> set[str]:
    """The project modules a file imports at module level (not inside functions or TYPE_CHECKING)."""
    tree = ast.parse(path.read_text())
    found = set()
    for node in tree.body:
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
            found |= {f"{node.module}.{alias.name}" for alias in node.names}
    return {name for name in found if name.split(".")[0] in ("algos", "safe_suite")}


def test_no_import_cycles_among_the_projects_modules():
    modules = {}
    for path in list((ROOT / "algos").rglob("*.py")) + list((ROOT / "safe_suite").rglob("*.py")):
        name = ".".join(path.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")
        modules[name] = path
    graph = {name: {m for m in _module_imports(path, ROOT) if m in modules and m != name}
             for name, path in modules.items()}
    state: dict[str, int] = {}

    def visit(name, trail):
        state[name] = 1
        for other in graph[name]:
            if state.get(other) == 1:
                pytest.fail("import cycle: " + " -> ".join([*trail, name, other]))
            if other not in state:
                visit(other, [*trail, name])
        state[name] = 2

    for name in sorted(graph):
        if name not in state:
            visit(name, [])
    assert "algos.core" in graph and graph["algos.core"] == set()  # the seams import no other module of ours


# --- settings grouped per algorithm, flat keys kept ---------------------------------------------------------


def test_each_algorithms_settings_are_a_group_and_keep_their_flat_keys():
    config = TrainConfig(algo="pdo", eta=2.0, dual_lr=0.01, ppo_clip=0.3)
    assert config.crpo.eta == config.eta == 2.0 and config.pdo.dual_lr == 0.01 and config.ppo.ppo_clip == 0.3
    changed = apply_overrides(config, ["pid_kp=0.5", "rectification=projected"])
    assert changed.pid.pid_kp == 0.5 and changed.crpo_variant.rectification == "projected"
    assert dataclasses.replace(changed, seed=4).pid.pid_kp == 0.5
    names = [f.name for group in SETTINGS_GROUPS.values() for f in dataclasses.fields(group)]
    assert len(names) == len(set(names))  # one flat name per setting
    with pytest.raises(AttributeError, match="with_settings"):
        config.eta = 3.0
    with pytest.raises(TypeError, match="did you mean 'eta'"):
        TrainConfig(etaa=1.0)


def test_an_unknown_setting_suggests_the_closest_key():
    with pytest.raises(ConfigError) as error:
        apply_overrides(TrainConfig(), ["etaa=1"])
    assert "did you mean 'eta'?" in str(error.value) and "valid keys" not in str(error.value)


def test_train_help_documents_every_key_under_its_algorithms_heading():
    help_text = config_module.config_help()
    for name in config_module.flat_field_names(TrainConfig):
        assert f"  {name} = " in help_text
    assert help_text.index("PID-Lagrangian") < help_text.index("pid_kp = ")


def test_the_crpo_projected_preset_gives_the_recommended_settings():
    config = apply_overrides(config_for_task("SafeCartPole-v0", algo="crpo"),
                             config_module.preset_assignments("crpo-projected", ["crpo"])["crpo"])
    assert (config.rectification, config.projection_band, config.critic_epochs) == ("projected", 10.0, 10)
    with pytest.raises(ConfigError, match="is for crpo, not pdo"):
        config_module.preset_assignments("crpo-projected", ["crpo", "pdo"])
    with pytest.raises(ConfigError, match="did you mean 'crpo-projected'"):
        config_module.preset_assignments("crpo-projectd", ["crpo"])


def test_the_sample_efficient_preset_gives_each_algorithm_only_its_own_keys():
    """The 2M row's settings, and the config of docs/reference_2m's runs: PDO gets no eta, CRPO no dual step."""
    settings = config_module.preset_assignments("sample-efficient", ["crpo", "pdo"])
    assert settings == {"crpo": ["steps_per_iteration=2048", "num_envs=2", "eta=0.0"],
                        "pdo": ["steps_per_iteration=2048", "num_envs=2", "dual_lr=0.005"]}
    pdo = apply_overrides(config_for_task("SafeHopperVelocity-v0", algo="pdo"), settings["pdo"])
    assert (pdo.steps_per_iteration, pdo.num_envs, pdo.dual_lr, pdo.eta) == (2048, 2, 0.005, 2.0)
    crpo = apply_overrides(config_for_task("SafeHopperVelocity-v0", algo="crpo"), settings["crpo"])
    assert (crpo.eta, crpo.dual_lr) == (0.0, config_for_task("SafeHopperVelocity-v0", algo="crpo").dual_lr)
    with pytest.raises(ConfigError, match="is for crpo, pdo, not cpo"):
        config_module.preset_assignments("sample-efficient", ["pdo", "cpo"])


def test_zero_iterations_is_refused():
    with pytest.raises(ConfigError, match="iterations must be a positive integer"):
        TrainConfig(iterations=0).validate()


def test_the_summary_labels_costs_as_costs():
    from algos.train import TrainResult

    result = TrainResult(Path("run"), 3, 60000, last_metrics={"iteration": 3, "return": 44.0, "cost_velocity": 7.3},
                         cost_names=("velocity",), cost_limits=(25.0,))
    assert format_summary(result).splitlines()[0] == "iteration 3: return 44.0, cost velocity 7.3 (limit 25)"
