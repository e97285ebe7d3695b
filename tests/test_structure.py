"""The package's structure: no import cycles (lazy imports included), one home for each thing."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# source folder -> import prefix (the repository maps envs/, losses/, collectors/ into mpcot_rl)
PACKAGES = {
    "mpcot_rl": "mpcot_rl",
    "envs": "mpcot_rl.envs",
    "losses": "mpcot_rl.losses",
    "collectors": "mpcot_rl.collectors",
}


def _modules() -> dict[str, Path]:
    out = {}
    for folder, prefix in PACKAGES.items():
        for path in (ROOT / folder).rglob("*.py"):
            rel = path.relative_to(ROOT / folder).with_suffix("").parts
            parts = [prefix, *rel]
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _imports(module: str, path: Path, known: set[str]) -> set[str]:
    """Project modules ``module`` imports anywhere (function bodies included), except under
    ``if TYPE_CHECKING:`` (annotations only, never executed)."""
    found: set[str] = set()

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.If) and _is_type_checking(node):
            for child in node.orelse:
                visit(child)
            return
        names: list[str] = []
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".")
                if path.name != "__init__.py":
                    base = base[:-1]
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            names = [target] + [f"{target}.{a.name}" for a in node.names]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        for name in names:
            if name in known and name != module:
                found.add(name)
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(ast.parse(path.read_text()))
    return found


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def connect(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                connect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            connect(v)
    return out


def _graph() -> dict[str, set[str]]:
    mods = _modules()
    known = set(mods)
    return {m: _imports(m, p, known) for m, p in mods.items()}


def test_the_checker_sees_lazy_imports_and_ignores_type_checking(tmp_path) -> None:
    src = (
        "from typing import TYPE_CHECKING\n"
        "if TYPE_CHECKING:\n    from mpcot_rl.b import X\n"
        "def f():\n    from mpcot_rl.c import Y\n"
    )
    path = tmp_path / "a.py"
    path.write_text(src)
    known = {"mpcot_rl.a", "mpcot_rl.b", "mpcot_rl.c"}
    assert _imports("mpcot_rl.a", path, known) == {"mpcot_rl.c"}
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == [["a", "b", "c"]]


def test_no_import_cycles_between_project_modules() -> None:
    graph = _graph()
    assert "mpcot_rl.evaluation" in graph and "mpcot_rl.collectors.demos" in graph
    cycles = _cycles(graph)
    detail = [
        " <-> ".join(c) + ": " + "; ".join(f"{m} -> {sorted(graph[m] & set(c))}" for m in c)
        for c in cycles
    ]
    assert not cycles, "import cycles:\n" + "\n".join(detail)


def _definitions(name: str) -> list[str]:
    """Modules that define ``name`` at top level (def, class or assignment)."""
    where = []
    for module, path in _modules().items():
        for node in ast.parse(path.read_text()).body:
            targets: list[str] = []
            if isinstance(node, ast.FunctionDef | ast.ClassDef):
                targets = [node.name]
            elif isinstance(node, ast.Assign):
                targets = [t.id for t in node.targets if isinstance(t, ast.Name)]
            elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
                targets = [node.target.id]
            if name in targets:
                where.append(module)
    return where


@pytest.mark.parametrize(
    ("name", "home"),
    [
        ("parse_grid", "mpcot_rl.reasoning"),
        ("EVAL_SEED_START", "mpcot_rl.seeds"),
        ("VALIDATION_SEED_START", "mpcot_rl.seeds"),
        ("DEMO_SEED_START", "mpcot_rl.seeds"),
        ("episode_seeds", "mpcot_rl.seeds"),
        ("SUPPORTED_CONTROL_MODES", "mpcot_rl.envs.tasks"),
        ("DemoSequences", "mpcot_rl.data"),
        ("split_episodes", "mpcot_rl.data"),
        ("evaluate_server", "mpcot_rl.evaluation"),
        ("PolicyClient", "mpcot_rl.client"),
        ("__version__", "mpcot_rl._version"),
        ("AGGREGATIONS", "mpcot_rl.reasoning"),
        ("categorical_entropy", "mpcot_rl.functional"),
        ("resolve_device", "mpcot_rl.device"),
    ],
)
def test_one_home_for_each_thing(name: str, home: str) -> None:
    assert _definitions(name) == [home]


def test_the_tests_load_study_scripts_one_way() -> None:
    # tests/_scripts.load_script is the one loader of scripts/*.py; nine copies once drifted
    needle = "spec_from_" + "file_location"  # split, so this file does not match itself
    copies = sorted(
        path.name
        for path in (ROOT / "tests").glob("*.py")
        if path.name != "_scripts.py" and needle in path.read_text()
    )
    assert copies == [], f"load scripts with tests._scripts.load_script, not by hand: {copies}"


def test_moved_names_stay_importable_from_their_old_modules() -> None:
    from mpcot_rl import client, data, evaluation, latency, reasoning, seeds, serving, sweep
    from mpcot_rl import training as tr
    from mpcot_rl.collectors import _expert, demos, expert

    assert sweep.parse_grid is latency.parse_grid is reasoning.parse_grid
    assert evaluation.EVAL_SEED_START == demos.EVAL_SEED_START == seeds.EVAL_SEED_START
    assert evaluation.episode_seeds is seeds.episode_seeds
    assert evaluation.VALIDATION_SEED_START == seeds.VALIDATION_SEED_START == 5000
    assert evaluation.SPLITS is seeds.SPLITS and demos.DEMO_SEED_START == 0
    assert tr.DemoSequences is data.DemoSequences and tr.split_episodes is data.split_episodes
    assert serving.evaluate_server is evaluation.evaluate_server
    assert serving.PolicyClient is client.PolicyClient
    assert _expert.ExpertEpisodeMaker is expert.ExpertEpisodeMaker
    assert sweep.AGGREGATIONS is reasoning.AGGREGATIONS


def test_device_resolver_names_what_it_accepts() -> None:
    import torch

    from mpcot_rl.device import resolve_device

    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto").type in ("cpu", "cuda")
    with pytest.raises(ValueError, match="unknown device 'gpu0': use auto, cpu, cuda or cuda:N"):
        resolve_device("gpu0")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no CUDA device is available"):
            resolve_device("cuda")


# ---------------------------------------------------------------- a task lives in one place
def test_every_registered_task_ships_one_matching_recipe() -> None:
    """Registry entry + one YAML: each task's configs/task file names the task and its mode."""
    import yaml

    from mpcot_rl.envs import get_task, list_tasks

    files = {p.stem: p for p in (ROOT / "configs" / "task").glob("*.yaml")}
    # LIBERO's suites are not ManiSkill registry entries: one YAML, its name a suite
    from mpcot_rl.envs import is_libero_suite

    libero = yaml.safe_load(files.pop("libero").read_text())
    assert is_libero_suite(libero["name"]) and libero["control_mode"] == "libero_osc"
    names = {get_task(t).config_name: t for t in list_tasks()}
    assert set(files) == set(names), "a YAML without a task, or a task without a YAML"
    for stem, task in names.items():
        cfg = yaml.safe_load(files[stem].read_text())
        spec = get_task(task)
        assert cfg["name"] == spec.name
        assert cfg["control_mode"] == spec.default_control_mode, stem


def test_a_new_task_brings_its_features_and_progress_family_in_its_registry_entry() -> None:
    """No edit of features.py or progress/ is needed for a task that declares both."""
    import torch

    from mpcot_rl.envs import get_task, register_task
    from mpcot_rl.envs.tasks import _TASKS, FeatureSet, replace
    from mpcot_rl.features import FEATURE_SETS, feature_matrix, feature_names
    from mpcot_rl.progress import TASK_FAMILIES, PrivilegedProgressEvaluator
    from mpcot_rl.study import task_configs

    fs = FeatureSet("toycube_relative", 42, (("tcp_minus_obj_x", {19: 1.0, 29: -1.0}),))
    spec = replace(
        get_task("PickCube"),
        name="ToyCube",
        env_id="ToyCube-v1",
        feature_sets=(fs,),
        progress_family="stack",
    )
    assert "toycube_relative" not in FEATURE_SETS and "ToyCube" not in TASK_FAMILIES
    register_task(spec)
    try:
        assert feature_names("toycube_relative") == ["tcp_minus_obj_x"]
        w = feature_matrix("toycube_relative", 42)
        assert w[0, 19] == 1.0 and w[0, 29] == -1.0 and float(w.abs().sum()) == 2.0
        assert TASK_FAMILIES["ToyCube"] == "stack"
        assert PrivilegedProgressEvaluator("ToyCube").family == "stack"
        assert "ToyCube" not in task_configs()  # no YAML shipped: not a study setting
    finally:
        del _TASKS["ToyCube"]
    assert "toycube_relative" not in FEATURE_SETS
    with pytest.raises(ValueError, match="outside the 4-D state"):
        FeatureSet("bad", 4, (("x", {7: 1.0}),))
    with pytest.raises(ValueError, match="progress_family must be one of"):
        replace(get_task("PickCube"), name="Bad", progress_family="fly")
    assert torch.equal(
        feature_matrix("pickcube_relative", 42), feature_matrix("pickcube_relative", 42)
    )


# ------------------------------------------------------- backbones and evaluators by registry
def test_a_registered_backbone_is_a_policy_config_choice() -> None:
    """A new backbone is its own builder plus a name: PolicyConfig, build and needs follow."""
    import torch
    from tensordict import TensorDict

    from mpcot_rl import MPCoTPolicy, PolicyConfig
    from mpcot_rl.backbones import _BACKBONES, StateBackbone, backbone_names, register_backbone

    with pytest.raises(ValueError, match=r"backbone must be one of \('state'.*got 'toy'"):
        PolicyConfig(backbone="toy", state_dim=4)

    @register_backbone("toy", pixels=False, needs_state=True)
    def _toy(config):
        return StateBackbone(config.state_dim, config.dim, hidden=8, use_instruction=False)

    try:
        assert "toy" in backbone_names()
        with pytest.raises(ValueError, match="already registered"):
            register_backbone("toy", pixels=False)(_toy)
        config = PolicyConfig(backbone="toy", state_dim=4, dim=16, horizon=2, action_dim=3)
        assert config.observation_needs().obs_mode == "state"
        policy = MPCoTPolicy(config)
        assert (
            isinstance(policy.backbone, StateBackbone) and policy.backbone.mlp[0].out_features == 8
        )
        out = policy(TensorDict({"observation": {"state": torch.zeros(2, 4)}}, batch_size=[2]))
        assert out["vla_action", "chunk"].shape == (2, 2, 3)
    finally:
        _BACKBONES.pop("toy")


def test_a_task_without_a_progress_family_says_to_train_without_the_progress_reward() -> None:
    """LiftPegUpright has no privileged scoring family: the privileged evaluator is refused with
    the way out (loss.evaluator=none), and the recipe trains with it off."""
    from omegaconf import OmegaConf

    from mpcot_rl.training import build_progress_evaluator

    cfg = OmegaConf.create(
        {
            "task": {"name": "LiftPegUpright", "control_mode": "pd_ee_delta_pose"},
            "loss": {"evaluator": "privileged", "evaluator_path": None},
        }
    )
    with pytest.raises(ValueError, match=r"'LiftPegUpright'.*loss\.evaluator=none"):
        build_progress_evaluator(cfg)
    cfg.loss.evaluator = "none"
    assert build_progress_evaluator(cfg) is None


def test_a_registered_evaluator_is_a_loss_evaluator_choice() -> None:
    from omegaconf import OmegaConf

    from mpcot_rl.progress import PrivilegedProgressEvaluator, evaluator_names, register_evaluator
    from mpcot_rl.progress.base import _EVALUATORS
    from mpcot_rl.training import build_progress_evaluator

    cfg = OmegaConf.create(
        {
            "task": {"name": "PickCube", "control_mode": "pd_ee_delta_pos"},
            "loss": {"evaluator": "toy", "evaluator_path": "/some/where"},
        }
    )
    with pytest.raises(ValueError, match=r"must be one of \['privileged', 'vlm', 'none'\]"):
        build_progress_evaluator(cfg)
    seen = []

    @register_evaluator("toy")
    def _toy(task, control_mode, path):
        seen.append((task, control_mode, path))
        return PrivilegedProgressEvaluator(task, control_mode=control_mode)

    try:
        assert evaluator_names()[:2] == ("privileged", "vlm") and "toy" in evaluator_names()
        assert isinstance(build_progress_evaluator(cfg), PrivilegedProgressEvaluator)
        assert seen == [("PickCube", "pd_ee_delta_pos", "/some/where")]
    finally:
        _EVALUATORS.pop("toy")
    cfg.loss.evaluator = "none"
    assert build_progress_evaluator(cfg) is None
