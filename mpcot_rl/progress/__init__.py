"""Progress evaluators: score each candidate chunk's expected task progress in [0, 1].

All evaluators write ``("paths", "progress")`` and ``("paths", "progress_valid")`` ``[*B, M]``:

- :class:`ProgressEvaluator`: the interface (error isolation, clipping, counters).
- :class:`PrivilegedProgressEvaluator`: simulator object/goal/TCP poses, no rollout (CPU training).
- :class:`VLMProgressEvaluator`: a Qwen3-VL-class model with the paper's prompt (local weights).
- :class:`GroundTruthProgressEvaluator`: restores the sim state and executes the candidate.
- :class:`CachedEvaluator`: scores each (state, candidate) pair once.
- :func:`register_evaluator` / :func:`build_evaluator`: the registry ``loss.evaluator`` names.
- :mod:`mpcot_rl.progress.ranking`: Spearman / top-1 agreement of an evaluator vs ground truth.
"""

from __future__ import annotations

from .base import (
    EvaluatorInputs,
    PerStateEvaluator,
    ProgressEvaluator,
    build_evaluator,
    evaluator_names,
    gather_inputs,
    register_evaluator,
)
from .cache import CachedEvaluator, hash_value
from .ground_truth import GroundTruthProgressEvaluator
from .privileged import TASK_FAMILIES, PrivilegedProgressEvaluator, predicted_tcp_path
from .ranking import rank_report, spearman, top1_agreement
from .vlm import VLMProgressEvaluator, build_user_prompt, parse_progress

__all__ = [
    "TASK_FAMILIES",
    "CachedEvaluator",
    "EvaluatorInputs",
    "GroundTruthProgressEvaluator",
    "PerStateEvaluator",
    "PrivilegedProgressEvaluator",
    "ProgressEvaluator",
    "VLMProgressEvaluator",
    "build_evaluator",
    "build_user_prompt",
    "evaluator_names",
    "gather_inputs",
    "hash_value",
    "parse_progress",
    "predicted_tcp_path",
    "rank_report",
    "register_evaluator",
    "spearman",
    "top1_agreement",
]
