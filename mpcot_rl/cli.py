"""The ``mpcot`` command line.

Each sub-command lives next to the code it drives and exposes two functions,
``add_arguments(parser)`` and ``run(args) -> int``. Only the module of the command being run is
imported, so ``mpcot --help`` answers instantly and ``mpcot latency`` never imports the simulator.

Example:
    >>> from mpcot_rl.cli import main
    >>> main(["--version"])
    mpcot-rl 0.1.0
    0
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

from mpcot_rl import __version__

# command -> (module defining add_arguments/run, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "quickstart": (
        "mpcot_rl.quickstart",
        "demos -> direct baseline and MPCoT -> (K, M) sweep, on a small default (CPU)",
    ),
    "rollout": (
        "mpcot_rl.rollout",
        "headless rollout of the scripted expert or a checkpoint; prints success, saves a strip",
    ),
    "demos": (
        "mpcot_rl.collectors.demos",
        "generate expert demonstrations (ManiSkill motion planning; scripted LIBERO-Object)",
    ),
    "train": ("mpcot_rl.training", "train a policy from demonstrations (Hydra overrides)"),
    "eval": ("mpcot_rl.evaluation", "success of a checkpoint (or expert/random) on fixed seeds"),
    "finetune": (
        "mpcot_rl.finetune",
        "online path RL: PPO on the path choice in the simulator (TorchRL collectors)",
    ),
    "sweep": ("mpcot_rl.sweep", "one checkpoint over a (K, M) grid: table, CSV, plots"),
    "study": (
        "mpcot_rl.study",
        "the test-time scaling study: settings x seeds x variants x (K, M); resumable report",
    ),
    "bench-env": ("mpcot_rl.envs.benchmark", "env steps/s for state and rgb, 1 and 2 processes"),
    "bench-train": (
        "mpcot_rl.bench_train",
        "training samples/s of MPCoT vs the direct baseline, same process",
    ),
    "bench-eval": (
        "mpcot_rl.bench_eval",
        "closed-loop evaluation wall time of a checkpoint at 1 and 2 workers, same seeds",
    ),
    "latency": ("mpcot_rl.latency", "policy-query latency over a (K, M) grid"),
    "rank-evaluators": (
        "mpcot_rl.progress.ranking",
        "how well a progress evaluator ranks candidates against the ground truth",
    ),
    "serve": ("mpcot_rl.serving", "HTTP policy server: /health, /metadata, /act (JSON, batched)"),
    "bench-serve": (
        "mpcot_rl.serving",
        "policy-server round trip (median, p90) and throughput at 1/4/16 clients vs in-process",
    ),
}


def _top_parser() -> argparse.ArgumentParser:
    lines = "\n".join(f"  {name:<16} {text}" for name, (_, text) in COMMANDS.items())
    parser = argparse.ArgumentParser(
        prog="mpcot",
        description="mpcot-rl: test-time scalable VLA policies with multi-path latent reasoning.",
        epilog=f"commands:\n{lines}\n\nRun `mpcot COMMAND --help` for a command's options.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="store_true", help="print the version and exit")
    parser.add_argument(
        "--log-level",
        default="INFO",
        choices=["DEBUG", "INFO", "WARNING", "ERROR"],
        help="logging level (default: INFO)",
    )
    parser.add_argument("command", nargs="?", help="one of: " + ", ".join(COMMANDS))
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``mpcot`` console script.

    Args:
        argv: arguments without the program name; ``None`` reads ``sys.argv``.

    Returns:
        The process exit status.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    top = _top_parser()
    # Split "global options + command" from the command's own options.
    split = next((i for i, a in enumerate(argv) if a in COMMANDS), len(argv))
    top_args = top.parse_args(argv[: split + 1])
    if top_args.version:
        print(f"mpcot-rl {__version__}")
        return 0
    if top_args.command is None:
        top.print_help()
        return 0
    if top_args.command not in COMMANDS:
        top.error(f"unknown command {top_args.command!r}; choose from: {', '.join(COMMANDS)}")
    logging.basicConfig(
        level=getattr(logging, top_args.log_level),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    module_name, text = COMMANDS[top_args.command]
    module = importlib.import_module(module_name)
    parser = argparse.ArgumentParser(prog=f"mpcot {top_args.command}", description=text)
    module.add_arguments(parser)
    args = parser.parse_args(argv[split + 1 :])
    try:
        return int(module.run(args) or 0)
    except (ValueError, FileNotFoundError) as err:
        # Bad input: a one-line message naming the problem, not a traceback.
        print(f"mpcot {top_args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
