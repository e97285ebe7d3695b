"""Task-relative state features for state-based policies.

ManiSkill's flat state vectors hold absolute positions (goal, object, TCP) and the arm's joint
angles, which encode the absolute TCP position. From ~100 demonstrations a policy memorises them
and fails on held-out seeds (PLATFORM.md's calibration: 2-14 % held out). Expressing the state
relative to the task, as differences between TCP, object and goal, is what lets behaviour cloning
generalise: on PickCube the 14-D set below took a plain MLP from 0.26-0.76 to 0.99 success_once on
100 held-out seeds (``notes/baseline_calibration.md``).

A feature set is linear in the raw state, a fixed matrix ``W`` [F, S]: ``f = W s``, plus, for a
task that needs them, derived features (a function of the state the set names, e.g. the peg head
in PegInsertionSide's hole frame) after the linear ones (:data:`DERIVED_FEATURES`). The backbone
applies it (``W`` a buffer saved in the checkpoint, the function rebuilt from the set's name, so
training and deployment agree).
Each set is declared with its task (``feature_sets`` of the task's
:class:`~mpcot_rl.envs.TaskSpec`); this module turns a set's name into its matrix.

Example:
    >>> from mpcot_rl.features import feature_matrix
    >>> W = feature_matrix("pickcube_relative", 42)
    >>> W.shape
    torch.Size([14, 42])
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import torch

from mpcot_rl.envs.tasks import RegistryView

#: name -> (raw state width it applies to, rows of (feature name, {state index: coefficient}))
#: (a view of the task registry: each task's ``feature_sets``, later registrations included)
FEATURE_SETS: Mapping[str, tuple[int, list[tuple[str, dict[int, float]]]]] = RegistryView(
    lambda spec: [(fs.name, (fs.state_dim, list(fs.rows))) for fs in spec.feature_sets]
)


#: name -> (derived feature names, function); sets without derived features are absent
DERIVED_FEATURES: Mapping[str, tuple[tuple[str, ...], Callable]] = RegistryView(
    lambda spec: [
        (fs.name, (fs.derived_names, fs.derived)) for fs in spec.feature_sets if fs.derived
    ]
)


def feature_names(name: str) -> list[str]:
    """The names of a feature set's features: its linear rows, then its derived ones."""
    derived = DERIVED_FEATURES[name][0] if name in DERIVED_FEATURES else ()
    return [row for row, _ in _lookup(name)[1]] + list(derived)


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
