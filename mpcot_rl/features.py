"""Task-relative state features for state-based policies.

ManiSkill's flat state vectors hold absolute positions (goal, object, TCP) and the arm's joint
angles, which encode the absolute TCP position. From ~100 demonstrations a policy memorises them
and fails on held-out seeds (PLATFORM.md's calibration: 2-14 % held out). Expressing the state
relative to the task, as differences between TCP, object and goal, is what lets behaviour cloning
generalise: on PickCube the 14-D set below took a plain MLP from 0.26-0.76 to 0.99 success_once on
100 held-out seeds (``notes/baseline_calibration.md``).

A feature set is linear in the raw state, so it is a fixed matrix ``W`` [F, S]: ``f = W s``.
The backbone applies it (a buffer saved in the checkpoint, so training and deployment agree).

Example:
    >>> from mpcot_rl.features import feature_matrix
    >>> W = feature_matrix("pickcube_relative", 42)
    >>> W.shape
    torch.Size([14, 42])
"""

from __future__ import annotations

import torch

# PickCube-v1 state (42-D): qpos 0:9 (7 arm joints, 2 fingers), qvel 9:18, is_grasped 18,
# tcp_pose 19:26 (pos 19:22), goal_pos 26:29, obj_pose 29:36 (pos 29:32), tcp_to_obj 36:39,
# obj_to_goal 39:42.
_PICKCUBE_RELATIVE: list[tuple[str, dict[int, float]]] = [
    ("finger_1", {7: 1.0}),
    ("finger_2", {8: 1.0}),
    ("is_grasped", {18: 1.0}),
    ("tcp_z", {21: 1.0}),
    ("obj_z", {31: 1.0}),
    *[(f"tcp_to_obj_{a}", {36 + i: 1.0}) for i, a in enumerate("xyz")],
    *[(f"obj_to_goal_{a}", {39 + i: 1.0}) for i, a in enumerate("xyz")],
    *[(f"tcp_to_goal_{a}", {36 + i: 1.0, 39 + i: 1.0}) for i, a in enumerate("xyz")],
]

# StackCube-v1 state (48-D): qpos 0:9, qvel 9:18, tcp_pose 18:25 (pos 18:21), cubeA_pose 25:32
# (pos 25:28), cubeB_pose 32:39 (pos 32:35), tcp_to_cubeA 39:42, tcp_to_cubeB 42:45,
# cubeA_to_cubeB 45:48. The same construction as PickCube's, with cube B as the goal.
_STACKCUBE_RELATIVE: list[tuple[str, dict[int, float]]] = [
    ("finger_1", {7: 1.0}),
    ("finger_2", {8: 1.0}),
    ("tcp_z", {20: 1.0}),
    ("cubeA_z", {27: 1.0}),
    ("cubeB_z", {34: 1.0}),
    *[(f"tcp_to_cubeA_{a}", {39 + i: 1.0}) for i, a in enumerate("xyz")],
    *[(f"tcp_to_cubeB_{a}", {42 + i: 1.0}) for i, a in enumerate("xyz")],
    *[(f"cubeA_to_cubeB_{a}", {45 + i: 1.0}) for i, a in enumerate("xyz")],
]

#: name -> (raw state width it applies to, rows of (feature name, {state index: coefficient}))
FEATURE_SETS: dict[str, tuple[int, list[tuple[str, dict[int, float]]]]] = {
    "pickcube_relative": (42, _PICKCUBE_RELATIVE),
    "stackcube_relative": (48, _STACKCUBE_RELATIVE),
}


def feature_names(name: str) -> list[str]:
    """The names of a feature set's rows."""
    return [row for row, _ in _lookup(name)[1]]


def _lookup(name: str) -> tuple[int, list[tuple[str, dict[int, float]]]]:
    if name not in FEATURE_SETS:
        raise ValueError(f"unknown state feature set {name!r}; choose from {sorted(FEATURE_SETS)}")
    return FEATURE_SETS[name]


def feature_matrix(name: str, state_dim: int) -> torch.Tensor:
    """The [F, S] matrix of a feature set, checked against the raw state width.

    Raises:
        ValueError: for an unknown set or a state of another width.
    """
    width, rows = _lookup(name)
    if state_dim != width:
        raise ValueError(f"feature set {name!r} needs a {width}-D state, got {state_dim}-D")
    w = torch.zeros(len(rows), state_dim)
    for r, (_, coefs) in enumerate(rows):
        for idx, coef in coefs.items():
            w[r, idx] = coef
    return w
