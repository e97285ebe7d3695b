"""The shared study-of-arms layer (``mpcot_rl.arm_study``) the issue-9 mode studies run on."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from mpcot_rl.arm_study import COHERENT, Arm, ArmStudy, DemoSet, parse_seeds
from mpcot_rl.metrics import EpisodeRecord, write_records_csv

ARMS = {
    "direct": Arm("direct", "two"),
    "direct_50": Arm("direct", "two", demos=50, val_every=1000),
    "mcl": Arm("mpcot", "two", ("loss.lambda_bc=0.0",), (5, 4)),
}
DATA = {"two": DemoSet("two_sets", grasp_modes=2, mode_assignment="alternate")}
EPISODES = [10000, 10001, 10002, 10003]


def _study(tmp_path: Path, **kw) -> ArmStudy:
    lay = ArmStudy(
        "t", "PickCube", "pd_ee_delta_pos", ARMS, DATA, design_prefix="tt", seeds=(0, 1), **kw
    )
    lay.root, lay.report, lay.data = tmp_path / "out", tmp_path / "report", tmp_path / "data"
    lay.episodes = len(EPISODES)
    return lay


def _cell(lay: ArmStudy, arm: str, seed: int, cell, wins: list[int]) -> None:
    records = [
        EpisodeRecord("PickCube", i, s, bool(w), False, 10)
        for i, (s, w) in enumerate(zip(EPISODES, wins, strict=True))
    ]
    write_records_csv(lay.cell(arm, seed, cell) / "episodes.csv", records)


def test_bad_arms_and_sets_are_refused_by_name() -> None:
    with pytest.raises(ValueError, match="'diffusion'"):
        Arm("diffusion", "two")
    with pytest.raises(ValueError, match=r"demo sets \['three'\]"):
        ArmStudy("t", "PickCube", "c", {"a": Arm("direct", "three")}, DATA, design_prefix="x")


def test_layout_per_arm_demos_and_validation(tmp_path: Path) -> None:
    lay = ArmStudy("t", "PickCube", "c", ARMS, DATA, design_prefix="tt", root=tmp_path)
    assert lay.demos_of("direct") == 100 and lay.demos_of("direct_50") == 50
    assert lay.val_every_of("direct") == 500 and lay.val_every_of("direct_50") == 1000
    assert lay.run("direct_50", 2) == tmp_path / "runs/PickCube-50/design-tt-direct_50-s2"
    # a cell as one tuple or as three arguments, the aggregation as its suffix
    assert lay.cell("mcl", 1, (5, 4, "hard")) == lay.cell("mcl", 1, 5, 4, "hard")
    assert lay.cell("mcl", 1, (5, 1, None)).name == "mcl-s1_K5_M1"
    assert lay.data_dir("two").name == "two_sets" and lay.demo_dir("two").name == "PickCube"
    quick = ArmStudy("t", "PickCube", "c", ARMS, DATA, design_prefix="tt", quick=True)
    assert quick.root == Path("outputs/t/quick") and quick.demos_of("direct_50") == 4
    assert (quick.seeds, quick.episodes, quick.val_every_of("direct_50")) == ((0,), 2, 5)


def test_train_composes_the_overrides_in_order(tmp_path: Path, monkeypatch) -> None:
    from mpcot_rl.study import Study

    lay = _study(tmp_path)
    meta = lay.demo_dir("two") / "metadata.json"
    meta.parent.mkdir(parents=True)
    meta.write_text(json.dumps({"num_episodes": 100, "episode_length": {"max": 151}}))
    lay.common = ("task.state_features=x",)
    seen = {}

    def fake_train(self, setting, variant, seed, extra, design=None):
        seen.update(setting=setting, variant=variant, seed=seed, extra=list(extra), design=design)

    monkeypatch.setattr(Study, "train", fake_train)
    out = lay.train("mcl", 1)
    assert lay.horizon() == 190  # 1.2 x 151, up to the next ten
    assert seen["variant"] == "mpcot" and seen["design"] == "tt-mcl" and seen["seed"] == 1
    assert seen["extra"] == [
        "task.state_features=x",
        "task.max_episode_steps=190",
        "loss.lambda_bc=0.0",
        "eval.every=500",
        "eval.episodes=50",
        "eval.budget=[5,4]",
    ]
    assert out == lay.run("mcl", 1) / "policy_best"
    lay.train("direct_50", 0)
    assert seen["variant"] == "direct" and "eval.every=1000" in seen["extra"]
    assert seen["setting"].demos == 50


def test_pooled_table_and_paired_tests(tmp_path: Path) -> None:
    lay = _study(tmp_path)
    cells = {"direct": [(0, 1, None)], "mcl": [(5, 4, "hard"), (5, 4, COHERENT)]}
    _cell(lay, "direct", 0, (0, 1, None), [1, 0, 0, 0])
    _cell(lay, "direct", 1, (0, 1, None), [1, 1, 0, 0])
    _cell(lay, "mcl", 0, (5, 4, "hard"), [1, 1, 1, 1])
    _cell(lay, "mcl", 1, (5, 4, "hard"), [1, 1, 1, 0])
    _cell(lay, "mcl", 0, (5, 4, COHERENT), [0, 0, 0, 0])  # seed 1 missing: not pooled
    rows, pooled = lay.outcomes(["direct", "mcl"], lambda arm: cells[arm])
    assert len(rows) == 5 and list(pooled) == [("direct", 0, 1, None), ("mcl", 5, 4, "hard")]
    assert rows[-1]["aggregation"] == COHERENT and rows[-1]["successes_once"] == 0
    direct = ("direct", 0, 1, None)
    table = lay.success_table(pooled, lambda key: direct, "vs direct", name_reference=True)
    assert table[0] == "| cell | successes of 8 | 95 % interval | per training seed | vs direct |"
    assert table[2].startswith("| direct (0, 1) | 3 | ") and table[2].endswith("| 1 / 2 | - |")
    # mcl solves 4 episodes direct fails and fails none it solves: 4 / 0, p = 0.125
    assert table[3].endswith("| 4 / 3 | direct (0, 1): 4 / 0, p = 0.125 |")
    lines = lay.pair_lines(
        pooled, [(("mcl", 5, 4, "hard"), direct), (("mcl", 5, 4, COHERENT), direct)]
    )
    assert lines == ["- mcl (5, 4) hard vs direct (0, 1): 4 / 0, p = 0.125"]  # unpooled: left out
    lay.write_csv(rows, lay.report / "t.csv")
    assert (lay.report / "t.csv").read_text().splitlines()[0].startswith("task,demos,arm,")
    lay.plot(pooled, lay.report / "t.png", "title", "x")
    assert (lay.report / "t.png").stat().st_size > 0


def test_oracle_rows_pair_with_the_own_and_direct_cells_per_episode(tmp_path: Path) -> None:
    lay = _study(tmp_path)
    _cell(lay, "direct", 0, (0, 1, None), [1, 0, 0, 0])
    _cell(lay, "mcl", 0, (5, 4, "hard"), [0, 1, 0, 0])
    _cell(lay, "direct", 1, (0, 1, None), [1, 1, 1, 1])  # seed 1: no own cell, left out
    run = "outputs/t/runs/PickCube-100/design-tt-mcl-s{}/policy_best"
    rows = [  # path_oracle.py's rows, out of episode order
        dict(checkpoint=run.format(0), seed="10001", success_once="1", top1_agreement="0.5"),
        dict(checkpoint=run.format(0), seed="10000", success_once="0", top1_agreement="0.5"),
        dict(checkpoint=run.format(1), seed="10000", success_once="1", top1_agreement="0.9"),
        dict(checkpoint=run.replace("mcl", "mcl_long").format(0), seed="10002", success_once="1"),
    ]
    paired, firsts = lay.oracle_pairs(rows, "mcl", "direct", (5, 4))
    assert paired == {"oracle": [0, 1], "own": [0, 1], "direct": [1, 0]}
    assert [r["top1_agreement"] for r in firsts] == ["0.5"]
    assert lay.oracle_pairs(rows, "mcl", "direct", (5, 8)) == (
        {"oracle": [], "own": [], "direct": []},
        [],
    )


def test_rollouts_read_the_cache_of_finished_runs_only(tmp_path: Path) -> None:
    lay = _study(tmp_path)
    (lay.run("mcl", 0)).mkdir(parents=True)
    (lay.run("mcl", 0) / "DONE").write_text("{}")
    for seed in (0, 1):  # seed 1's run is not done: its cache is not read
        path = lay.cell("mcl", seed, (5, 4, "hard"))
        path.parent.mkdir(parents=True, exist_ok=True)
        cache = path.with_name(path.name + "_x.json")
        cache.write_text(json.dumps([{"episode_seed": 10000, "success_once": 1, "route": "l"}]))

    def never(*_):
        raise AssertionError("nothing is rolled out without rollout=True")

    rows = lay.rollouts(
        ["mcl"], lambda arm: [(5, 4, "hard"), (5, 1, None)], 1, never, "_x.json", False
    )
    assert rows == [
        dict(
            arm="mcl",
            train_seed=0,
            K=5,
            M=4,
            aggregation="hard",
            episode_seed=10000,
            success_once=1,
            route="l",
        )
    ]


def test_rollouts_roll_a_stale_cache_out_again(tmp_path: Path, monkeypatch) -> None:
    import torch
    from tensordict import TensorDict

    import mpcot_rl.evaluation as evaluation

    lay = _study(tmp_path)
    lay.seeds = (0,)
    lay.run("mcl", 0).mkdir(parents=True)
    (lay.run("mcl", 0) / "DONE").write_text("{}")
    path = lay.cell("mcl", 0, (5, 4, "hard"))
    path.parent.mkdir(parents=True, exist_ok=True)
    cache = path.with_name(path.name + "_x.json")
    cache.write_text(json.dumps([{"episode_seed": 10000, "success_once": 1, "route": "l"}]))
    calls = []

    def fake_trajectories(policy, budget, seeds, **kw):
        calls.append((policy, budget, list(seeds), kw["aggregation"]))
        record = EpisodeRecord("PickCube", 0, seeds[0], False, False, 3)
        return [record], {seeds[0]: TensorDict({"x": torch.ones(3)}, [3])}

    monkeypatch.setattr(evaluation, "checkpoint_trajectories", fake_trajectories)

    def measure(episode, policy):
        return {"route": "r", "steps": int(episode["x"].sum())}

    cells = lambda arm: [(5, 4, "hard")]  # noqa: E731
    rows = lay.rollouts(["mcl"], cells, 1, measure, "_x.json", fields=("steps",))
    assert calls == [(lay.run("mcl", 0) / "policy_best", (5, 4), [10000], "hard")]
    assert rows[0]["steps"] == 3 and rows[0]["success_once"] == 0 and rows[0]["route"] == "r"
    assert json.loads(cache.read_text())[0]["steps"] == 3  # the cache rewritten
    assert lay.rollouts(["mcl"], cells, 1, measure, "_x.json", fields=("steps",)) == rows
    assert len(calls) == 1  # a fresh cache is read, not rolled out again


def test_parse_seeds_names_what_is_wrong() -> None:
    assert parse_seeds("1", (0, 1, 2)) == [1]
    with pytest.raises(ValueError, match="comma-separated integers, got '0,x'"):
        parse_seeds("0,x", (0, 1, 2))
    with pytest.raises(ValueError, match=r"training seeds \[7\]"):
        parse_seeds("7", (0, 1, 2))
