"""Pixel policies on CPU (issue 10): rgb PickCube (or ``--task``) from 100 demos, direct and MPCoT.

Stages, each resumable (a finished stage is skipped):

1. ``demos``: 100 motion-planned PickCube demos recorded in state mode with the rgb robot
   (``panda_wristcam``), so that they render without a robot mismatch;
2. ``render``: the front and wrist cameras at 64 px by restoring each stored simulator state
   (no re-planning); the set's state becomes ManiSkill's rgb-mode state;
3. ``train``: ``mpcot train experiment=rgb_cpu`` per variant and training seed; with
   ``--val-every N`` the checkpoint is chosen every N steps on validation seeds (5000+) and the
   best one (``policy_best``) is evaluated, otherwise the last one;
4. ``eval``: 100 evaluation episodes (seeds 10000-10099) per checkpoint and budget.

Writes ``docs/results/vision_language.{csv,md}`` (the issue's exact columns) and an example
image strip ``docs/results/vision_language_frames.png``.

Usage::

    nice .venv/bin/python scripts/vision_language.py                    # direct, seed 0
    nice .venv/bin/python scripts/vision_language.py --variants direct,mpcot
    nice .venv/bin/python scripts/vision_language.py --variants mpcot --head flow
    nice .venv/bin/python scripts/vision_language.py --steps 20000 --val-every 2000
    nice .venv/bin/python scripts/vision_language.py --task StackCube --val-every 2000
    .venv/bin/python scripts/vision_language.py --report-only
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from mpcot_rl.metrics import atomic_write_text, wilson_interval, write_rows_csv

TASK, DEMOS, SIZE = "PickCube", 100, 64
"""The task of this call (``--task``); runs and cells of every task share one report."""
COLUMNS = (
    "task",
    "obs_mode",
    "policy",
    "variant",
    "train_seed",
    "K",
    "M",
    "episodes",
    "successes_once",
    "successes_at_end",
)
BUDGETS = {"direct": ((0, 1),), "mpcot": ((5, 1), (5, 8))}
MODEL = {"direct": "direct", "mpcot": "mpcot"}
HEADS = ("l1", "flow")
"""Action heads (``--head``): the L1 regression head or the flow-matching head."""
ROOT = Path(os.environ.get("MPCOT_VL_OUT", "outputs/vision_language"))
DATA = Path(os.environ.get("MPCOT_VL_DATA", "data/vision_language"))


def state_set() -> Path:
    return DATA / f"{TASK}-state-wristcam"


def rgb_set() -> Path:
    return DATA / f"{TASK}-rgb{SIZE}"


RECIPE: dict[str, float] = {"steps": 3000, "val_every": 0, "val_episodes": 30, "ema_decay": 0.0}
"""This call's training length, checkpoint selection and weight average (``--steps``,
``--val-every``, ``--val-episodes``, ``--ema``); the first recipe (3000 steps, the last
checkpoint, no average) keeps its names."""


def recipe_tag() -> str:
    """The part of a checkpoint's name that says how it was trained ('' for the first recipe)."""
    tag = "" if RECIPE["steps"] == 3000 else f"steps{RECIPE['steps']}-"
    if RECIPE["val_every"]:
        tag += f"val{RECIPE['val_every']}-"
    if RECIPE["ema_decay"]:
        tag += f"ema{RECIPE['ema_decay']:g}-"
    return tag


def policy_name(variant: str, seed: int, head: str = "l1") -> str:
    """The checkpoint's name (the CSV's ``policy``); the L1 head's keeps its original name."""
    tag = "" if head == "l1" else f"{head}-"
    return f"{TASK}-rgb{SIZE}-{recipe_tag()}{tag}{variant}-s{seed}"


def run_dir(variant: str, seed: int, head: str = "l1") -> Path:
    return ROOT / "runs" / policy_name(variant, seed, head)


def eval_checkpoint(variant: str, seed: int, head: str = "l1") -> Path:
    """The checkpoint that is evaluated: the validation-best one if chosen, else the last."""
    return run_dir(variant, seed, head) / ("policy_best" if RECIPE["val_every"] else "policy")


def cell_dir(variant: str, seed: int, k: int, m: int, head: str = "l1") -> Path:
    return policy_cell(policy_name(variant, seed, head), (k, m))


def policy_cell(policy: str, budget: tuple[int, int]) -> Path:
    """The evaluation cell of the checkpoint named ``policy`` at ``budget``."""
    from mpcot_rl.metrics import cell_dir as _cell_dir

    return _cell_dir(ROOT / "cells", policy, budget)


def stage_data(demos: int) -> dict:
    from mpcot_rl.collectors import generate_demos, render_demos
    from mpcot_rl.collectors.storage import read_metadata

    t0 = time.perf_counter()
    generate_demos(TASK, demos, state_set(), workers=2, robot_uids="panda_wristcam")
    plan_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    meta = render_demos(state_set(), rgb_set(), image_size=SIZE, workers=2)
    render_s = time.perf_counter() - t0
    cost_file = data_cost_file(TASK)
    if not cost_file.exists() or plan_s + render_s > 60:  # keep the figures of the real run
        ROOT.mkdir(parents=True, exist_ok=True)
        storage_bytes = sum(
            f.stat().st_size for f in (rgb_set() / "storage").rglob("*") if f.is_file()
        )
        state_bytes = sum(
            f.stat().st_size for f in (state_set() / "storage").rglob("*") if f.is_file()
        )
        cost = {
            "episodes": int(read_metadata(rgb_set())["num_episodes"]),
            "frames": int(meta["num_steps"]),
            "state_set_bytes": state_bytes,
            "rgb_set_bytes": storage_bytes,
            "plan_seconds_this_call": round(plan_s, 1),
            "render_seconds_this_call": round(render_s, 1),
            "render_last_run": meta["render"].get("last_run"),
        }
        atomic_write_text(cost_file, json.dumps(cost, indent=2) + "\n")
    return json.loads(cost_file.read_text())


def data_cost_file(task: str) -> Path:
    """Where the data figures of ``task``'s sets are kept (PickCube's keeps its first name)."""
    return ROOT / ("data_cost.json" if task == "PickCube" else f"data_cost_{task}.json")


def frames_file(out: Path, task: str) -> Path:
    return out / (
        "vision_language_frames.png" if task == "PickCube" else f"vision_language_frames_{task}.png"
    )


QUICK: list[str] = []
"""Extra training overrides (``--quick``: a few steps)."""


def recipe_overrides() -> list[str]:
    """Training overrides for ``RECIPE``: the length, and validation every ``val_every`` steps."""
    steps = RECIPE["steps"]
    out = [f"optim.steps={steps}", f"optim.decay_steps={steps}"]
    if RECIPE["ema_decay"]:
        out.append(f"optim.ema_decay={RECIPE['ema_decay']}")
    if RECIPE["val_every"]:
        out += [
            f"eval.every={RECIPE['val_every']}",
            f"eval.episodes={RECIPE['val_episodes']}",
            "eval.workers=2",
        ]
    else:
        out.append("eval.episodes=0")
    return out


def stage_train(variant: str, seed: int, head: str = "l1") -> Path:
    from mpcot_rl.study import task_configs
    from mpcot_rl.training import load_config, train

    out = run_dir(variant, seed, head)
    if (out / "DONE").exists():
        write_recipe(variant, seed, head)  # a run finished before its recipe was written
        return eval_checkpoint(variant, seed, head)
    cfg = load_config(
        [
            "experiment=rgb_cpu",
            f"task={task_configs()[TASK]}",
            f"model={MODEL[variant]}",
            f"data.path={rgb_set()}",
            f"seed={seed}",
            f"out_dir={out}",
            f"policy.head={head}",
            *recipe_overrides(),
            *QUICK,
        ]
    )
    t0 = time.perf_counter()
    result = train(cfg, show_progress=True)
    atomic_write_text(
        out / "DONE",
        json.dumps({"seconds": time.perf_counter() - t0, "sps": result.samples_per_second}) + "\n",
    )
    write_recipe(variant, seed, head)
    return eval_checkpoint(variant, seed, head)


def write_recipe(variant: str, seed: int, head: str = "l1") -> None:
    """``recipe.json`` of a finished run: how it was trained and which checkpoint was chosen."""
    out = run_dir(variant, seed, head)
    recipe = {
        "policy": policy_name(variant, seed, head),
        "task": TASK,
        "variant": variant,
        "seed": seed,
        "head": head,
        **RECIPE,
        "chosen": None,
    }
    best = out / "policy_best" / "eval.json"
    if RECIPE["val_every"] and best.exists():
        b = json.loads(best.read_text())
        recipe["chosen"] = (
            f"{b['step']} ({round(b['success_once'] * b['episodes'])}/{b['episodes']})"
        )
    atomic_write_text(out / "recipe.json", json.dumps(recipe, indent=2) + "\n")


def stage_eval(variant: str, seed: int, episodes: int, head: str = "l1") -> None:
    from mpcot_rl.evaluation import evaluate_checkpoint

    for k, m in BUDGETS[variant]:
        out = cell_dir(variant, seed, k, m, head)
        if (out / "summary.json").exists():
            continue
        evaluate_checkpoint(
            eval_checkpoint(variant, seed, head),
            episodes=episodes,
            workers=2,
            budget=(k, m),
            out_dir=out,
            latency=False,
        )


def frames_strip(path: Path) -> None:
    """Front and wrist camera of the first rendered demo at 6 moments."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mpcot_rl.collectors import load_demos

    storage, _ = load_demos(rgb_set())
    ep = storage[:]["episode"]
    rows = (ep == 0).nonzero().reshape(-1)
    picks = [int(rows[int(i * (len(rows) - 1) / 5)]) for i in range(6)]
    fig, axes = plt.subplots(2, 6, figsize=(9, 3.3))
    for j, r in enumerate(picks):
        for i, cam in enumerate(("image", "wrist_image")):
            img = storage[r]["observation", cam].permute(1, 2, 0).numpy()
            axes[i, j].imshow(img)
            axes[i, j].set_xticks([])
            axes[i, j].set_yticks([])
            if j == 0:
                axes[i, j].set_ylabel(cam, fontsize=8)
        axes[0, j].set_title(f"step {int(storage[r]['frame'])}", fontsize=8)
    fig.suptitle(f"{TASK} demo 0 as the policy sees it ({SIZE} px)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def runs_on_disk() -> list[dict]:
    """Every trained run's recipe (``recipe.json``, written by ``stage_train``), by name."""
    found = []
    for f in sorted((ROOT / "runs").glob("*/recipe.json")):
        found.append(json.loads(f.read_text()))
    return found


RECORD = "vision_language_runs.json"
"""Beside the report: what each run's table line and curve say (its recipe, the chosen
checkpoint, the validation curve, env steps/s per cell) and each task's data figures, so that a
regenerated report keeps them for runs and sets that are no longer on disk."""


def _cost_figures(cost: dict) -> dict:
    """The data figures the report prints, from a set's ``data_cost*.json``."""
    per100 = cost["rgb_set_bytes"] / cost["episodes"] * 100 / 2**20
    state100 = cost["state_set_bytes"] / cost["episodes"] * 100 / 2**20
    return {
        "episodes": cost["episodes"],
        "frames": cost["frames"],
        "rgb_mib_per_100": round(per100),
        "rgb128_mib_per_100_estimate": round((per100 - state100) * 4),
        "render_last_run": cost.get("render_last_run"),
    }


def _line(task: str, run: dict, k: int, m: int, once: int, end: int, n: int, steps_s: str) -> str:
    lo, hi = wilson_interval(once, n)
    steps = f"{run.get('steps', 3000)}" + (
        f", EMA {run['ema_decay']:g}" if run.get("ema_decay") else ""
    )
    return (
        f"| {task} | {run['variant']} | {run.get('head', 'l1')} | {steps} | "
        f"{run.get('chosen') or 'last'} | {run['seed']} | ({k}, {m}) | "
        f"{once}/{n} ({100 * lo:.0f}-{100 * hi:.0f} %) | {end}/{n} | {steps_s} |"
    )


def report() -> str:
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True
    ).stdout.strip()
    out = ROOT / "report" if QUICK else Path("docs/results")
    record_file = out / RECORD
    record = json.loads(record_file.read_text()) if record_file.exists() else {}
    kept_runs, kept_costs = record.get("runs", {}), record.get("data_cost", {})
    rows, lines = [], []
    runs = runs_on_disk()
    for run in runs:
        variant, seed = run["variant"], int(run["seed"])
        task = run.setdefault("task", "PickCube")  # runs from before --task are PickCube's
        f = ROOT / "runs" / run["policy"] / "logs" / "scalars" / "eval" / "success_once.csv"
        if run.get("val_every") and f.exists():
            n = int(run["val_episodes"])
            points = [line.split(",") for line in f.read_text().split() if line]
            run["curve"] = [[int(step), round(float(v) * n)] for step, v in points]
        run["env_steps_per_s"] = {}
        for k, m in BUDGETS[variant]:
            f = policy_cell(run["policy"], (k, m)) / "summary.json"
            if not f.exists():
                continue
            s = json.loads(f.read_text())
            n, once = int(s["episodes"]), round(s["success_once"] * s["episodes"])
            end = round(s["success_at_end"] * s["episodes"])
            values = (task, "rgb", run["policy"], variant, seed, k, m, n, once, end)
            rows.append(dict(zip(COLUMNS, values, strict=True)))
            steps_s = (
                f"{s['mean_steps'] * n / s['wall_seconds']:.0f}"
                if s.get("wall_seconds") and s.get("mean_steps")
                else "-"
            )
            run["env_steps_per_s"][f"{k},{m}"] = steps_s
            lines.append(_line(task, run, k, m, once, end, n, steps_s))
        kept_runs[run["policy"]] = run
    # rows of earlier runs whose checkpoints are no longer on disk stay in the table, with what
    # the record says of their recipe (the first recipe where it says nothing)
    earlier = out / "vision_language.csv"
    have = {(r["policy"], r["K"], r["M"]) for r in rows}
    if earlier.exists():
        with open(earlier, newline="") as f:
            old = [
                r for r in csv.DictReader(f) if (r["policy"], int(r["K"]), int(r["M"])) not in have
            ]
        for r in reversed(old):
            rows.insert(0, {c: r[c] for c in COLUMNS})
            k, m, n = int(r["K"]), int(r["M"]), int(r["episodes"])
            run = kept_runs.get(r["policy"]) or {"variant": r["variant"], "seed": r["train_seed"]}
            steps_s = (
                f"{run.get('env_steps_per_s', {}).get(f'{k},{m}', '-')} (earlier run, not on disk)"
            )
            lines.insert(
                0,
                _line(
                    r["task"],
                    run,
                    k,
                    m,
                    int(r["successes_once"]),
                    int(r["successes_at_end"]),
                    n,
                    steps_s,
                ),
            )
    out.mkdir(parents=True, exist_ok=True)
    if rows:
        write_rows_csv(out / "vision_language.csv", rows, COLUMNS, extrasaction="raise")
    tasks = sorted({str(r["task"]) for r in rows} | {TASK}, key=lambda t: (t != "PickCube", t))
    for t in tasks:
        if data_cost_file(t).exists():
            kept_costs[t] = _cost_figures(json.loads(data_cost_file(t).read_text()))
    atomic_write_text(
        record_file,
        json.dumps({"runs": kept_runs, "data_cost": kept_costs}, indent=1, sort_keys=True) + "\n",
    )
    md = [
        f"# Pixel policies: rgb {', '.join(tasks)} from {DEMOS} demos ({SIZE} px, CPU)",
        "",
        "Regenerate: `nice .venv/bin/python scripts/vision_language.py` (direct, L1 head), "
        "`--variants mpcot` and `--head flow` for the other rows, `--task T` for another task "
        f"(report at commit `{commit}`; what each run's line says is kept in `{RECORD}`). "
        f"Front and wrist cameras at {SIZE} px rendered from motion-planned state demos "
        "(`mpcot demos --robot panda_wristcam`, then `--render-from`), ManiSkill's rgb-mode "
        "proprioceptive state (qpos, qvel, TCP pose, goal position; no object pose), the "
        "instruction through FiLM, random shifts of up to 4 px (`experiment=rgb_cpu`). "
        "`--steps N` trains longer, `--ema D` evaluates a weight average (`optim.ema_decay`); "
        "with `--val-every N` the checkpoint is chosen every N steps on validation seeds 5000+ "
        "(`chosen`: its step and validation successes), otherwise the last one is evaluated. "
        "Every cell: evaluation seeds 10000+.",
        "",
        "| task | variant | head | steps | chosen (validation) | train seed | (K, M) | "
        "success_once (95 % CI) | success_at_end | env steps/s |",
        "|---|---|---|---|---|---|---|---|---|---|",
        *lines,
        "",
    ]
    costs = {t: kept_costs[t] for t in tasks if t in kept_costs}
    if costs:
        md += ["## Data cost", ""]
    for task, c in costs.items():
        md += [
            f"- {task}: {c['episodes']} episodes, {c['frames']} frames; the rgb set takes "
            f"{c['rgb_mib_per_100']} MiB per 100 demos at {SIZE} px (measured, uint8, both "
            "cameras, uncompressed memmap); at 128 px the images take 4x as much "
            f"(~{c['rgb128_mib_per_100_estimate']} MiB per 100 demos, computed from the pixel "
            "count, not measured).",
            f"- {task}'s render: {c.get('render_last_run')}.",
        ]
    if costs:
        md.append("")
    curves = [
        f"- {name} (successes of {run['val_episodes']}): "
        + ", ".join(f"{step}: {v}" for step, v in run["curve"])
        + "."
        for name, run in sorted(kept_runs.items())
        if run.get("curve")
    ]
    if curves:
        md += ["## Validation curves (success_once on validation seeds 5000+)", "", *curves, ""]
    shown = [t for t in tasks if frames_file(out, t).exists() or (t == TASK and rgb_set().exists())]
    md += [f"![{t} frames]({frames_file(out, t).name})" for t in shown] + [""]
    text = "\n".join(md)
    atomic_write_text(out / "vision_language.md", text)
    if rgb_set().exists():
        frames_strip(frames_file(out, TASK))
    return text


def main(argv: list[str] | None = None) -> int:
    global TASK
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default=TASK, help="a registered ManiSkill task (PickCube)")
    ap.add_argument("--variants", default="direct")
    ap.add_argument("--seeds", default="0")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--demos", type=int, default=DEMOS)
    ap.add_argument(
        "--head", default="l1", choices=HEADS, help="action head of the trained policies (l1)"
    )
    ap.add_argument("--steps", type=int, default=3000, help="training steps (3000)")
    ap.add_argument(
        "--val-every",
        type=int,
        default=0,
        help="choose the checkpoint every N steps on validation seeds (0: evaluate the last)",
    )
    ap.add_argument("--val-episodes", type=int, default=30, help="validation episodes (30)")
    ap.add_argument(
        "--ema", type=float, default=0.0, help="weight-average decay, optim.ema_decay (0: none)"
    )
    ap.add_argument("--report-only", action="store_true")
    ap.add_argument("--quick", action="store_true", help="smoke run: 2 demos, 4 steps, 1 episode")
    args = ap.parse_args(argv)
    if args.quick:
        global ROOT, DATA
        ROOT, DATA = ROOT / "quick", DATA / "quick"
        args.demos, args.episodes = 2, 1
        QUICK.extend(["optim.steps=4", "optim.batch_size=4", "data.val_fraction=0"])
    for name, least in (("steps", 1), ("val_every", 0), ("val_episodes", 1)):
        if getattr(args, name) < least:
            raise SystemExit(
                f"--{name.replace('_', '-')}: {getattr(args, name)} must be {least} or more"
            )
    if not 0.0 <= args.ema < 1.0:
        raise SystemExit(f"--ema: {args.ema} must be in [0, 1) (0: no weight average)")
    RECIPE.update(
        steps=args.steps,
        val_every=args.val_every,
        val_episodes=args.val_episodes,
        ema_decay=args.ema,
    )
    from mpcot_rl.envs import get_task
    from mpcot_rl.study import task_configs

    TASK = get_task(args.task).name  # an unknown task is refused with the registered ones
    if TASK not in task_configs():
        raise SystemExit(
            f"--task: {TASK} has no configs/task/ entry; use one of {sorted(task_configs())}"
        )
    variants = [v for v in args.variants.split(",") if v]
    seeds = [int(s) for s in args.seeds.split(",") if s]
    for v in variants:
        if v not in BUDGETS:
            raise SystemExit(f"--variants: {v!r} is not one of {sorted(BUDGETS)}")
    if not args.report_only:
        stage_data(args.demos)
        for v in variants:
            for s in seeds:
                stage_train(v, s, args.head)
                stage_eval(v, s, args.episodes, args.head)
    # the report covers every cell on disk, not only this call's
    print(report())
    return 0


if __name__ == "__main__":
    sys.exit(main())
