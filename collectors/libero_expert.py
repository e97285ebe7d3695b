"""Scripted LIBERO demonstrations from privileged object poses: an offline LIBERO data source.

No LIBERO demonstrations are available offline (the LeRobot sets must be downloaded), so this
module makes its own: a phase machine (:class:`ScriptedLiberoExpert`) reads the object to move
and its target from the task's BDDL goal (``(In alphabet_soup_1 basket_1_contain_region)``),
reads their poses from the MuJoCo simulation (privileged: object body and geom poses, the target
region's site, the finger positions) and drives robosuite's ``OSC_POSE`` controller with 7-D
delta end-effector actions in exactly the convention of :class:`mpcot_rl.envs.LiberoEnv`
(translation 1 = 0.05 m per step and axis-angle rotation 1 = 0.5 rad per step, both in the
world frame; gripper ``-1`` open, ``+1`` close, LIBERO's own sign).

Phases: turn the fingers across the object's narrow side while moving above it, descend,
close the gripper, lift (re-grasp when the object stayed down), carry above the target, lower
into it, open, retreat upwards; an object that slips out on the way is grasped again. The
episode ends at the task's first success (its BDDL predicates, ``env.check_success()``), as
LiberoEnv's episodes do.

Grasps: an object whose narrow side fits between the fingers (LIBERO-Object's boxes, bottles,
cans) is taken across its middle; a wider one (LIBERO-Spatial's bowls, about 0.11 m across) by
its rim: the fingers straddle the wall on one side, closing along the radius, on the side nearest
the robot whose outer finger clears the other objects, and the grasp offset is carried along so
that the object's centre (not the grasp point) is placed over the target.

:func:`generate_libero_demos` (``mpcot demos --task libero_object --libero-task N``) records
episodes through :class:`~mpcot_rl.envs.LiberoEnv` itself, so the stored keys, shapes, image
orientation (rotated 180 degrees) and state layout are the ones LiberoEnv gives and a
LeRobot-imported LIBERO set has (``mpcot demos --from-lerobot DIR --task libero_object
--control-mode libero_osc``): ``("observation", "image")`` and ``("observation",
"wrist_image")`` uint8 [3, H, W] (``images=False`` records neither, and renders nothing, for
speed), ``("observation", "state")`` float32 [8], ``"language_instruction"``, ``"action"``
float32 [7], ``"init_state_id"`` int64 [1], ``("next", "success" | "reward" | "done" |
"terminated" | "truncated")`` and the storage bookkeeping (``"episode"``, ``"frame"``,
``"seed"`` = the initial-state index, ``"is_init"``; see :mod:`mpcot_rl.collectors.storage`),
plus ``("privileged", "sim_state")``: the flattened MuJoCo state before each action.

Initial states:
    Episodes start from the task's fixed initial states (50 per task), in order from
    ``init_state_start``; only successful episodes are kept and every attempt is counted. The
    fixed states are also the evaluation protocol's (:mod:`mpcot_rl.libero_eval` runs the 50 in
    order), as they are for the LIBERO datasets' regenerated demonstrations: report results on
    held-out states (e.g. train on 25-49 and evaluate on the first 25 trials) to avoid testing
    on the training states.

Resuming:
    Each attempted initial state is written atomically to ``<out>/episodes/ep_<k>/`` (success)
    or ``<out>/episodes/failed_<k>.json`` (with the reason), as :mod:`mpcot_rl.collectors.demos`
    does; a later run with the same ``out`` and settings (``<out>/config.json``) skips them, so
    an interrupted run continues and a finished one can be extended.

Examples:
    >>> import numpy as np
    >>> from mpcot_rl.collectors.libero_expert import parse_libero_goal, rotation_error
    >>> parse_libero_goal([["in", "milk_1", "basket_1_contain_region"]])
    LiberoGoal(predicate='in', obj='milk_1', target='basket_1_contain_region')
    >>> quarter = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # 90 deg about z
    >>> np.round(rotation_error(quarter, np.eye(3)), 4).tolist()
    [0.0, 0.0, 1.5708]
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import itertools
import json
import logging
import os
import shutil
import tempfile
import time
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import NonTensorStack, TensorDict, TensorDictBase

from mpcot_rl.collectors.storage import (
    DEMO_FORMAT_VERSION,
    EPISODES_DIR,
    STORAGE_DIR,
    environment_versions,
    finalize_demo_set,
    prepare_episode_folder,
    scan_episodes,
    write_episode_outcome,
)

__all__ = [
    "CONTROL_MODE",
    "EpisodeOutcome",
    "ExpertConfig",
    "LiberoDemoConfig",
    "LiberoGoal",
    "NoSuccessfulEpisodesError",
    "Phase",
    "ScriptedLiberoExpert",
    "UnsupportedGoalError",
    "generate_libero_demos",
    "make_recording_env",
    "parse_libero_goal",
    "read_outcomes",
    "rotation_error",
    "run_scripted_episode",
]

logger = logging.getLogger(__name__)

#: ``metadata["control_mode"]`` of the stored sets: the label ``mpcot demos --from-lerobot``
#: gives LIBERO's LeRobot sets (``--control-mode libero_osc``), so both train the same way.
CONTROL_MODE = "libero_osc"
#: Suites whose goals are single pick-and-place predicates this expert handles.
SCRIPTED_SUITES: tuple[str, ...] = ("libero_object", "libero_spatial")

_GRIPPER_OPEN = -1.0  # LIBERO's convention (LiberoEnv's default "libero")
_GRIPPER_CLOSE = 1.0
_TRANSLATION_SCALE = 0.05  # m per unit action per control step (robosuite's osc_pose.json)
_ROTATION_SCALE = 0.5  # rad per unit action per control step
_EEF_SITE = "gripper0_grip_site"
_FINGERS = ("gripper0_leftfinger", "gripper0_rightfinger")


class UnsupportedGoalError(ValueError):
    """The task's BDDL goal is not a single pick-and-place predicate the expert can script."""


class NoSuccessfulEpisodesError(RuntimeError):
    """Every attempted initial state failed, so there is nothing to store."""


# ------------------------------------------------------------------ pure helpers
@dataclasses.dataclass(frozen=True)
class LiberoGoal:
    """A single-predicate LIBERO goal: put ``obj`` ``predicate`` (in / on) ``target``.

    Attributes:
        predicate: ``"in"`` or ``"on"`` (BDDL's lower-cased predicate).
        obj: the object to move (a key of the env's ``objects_dict``).
        target: the target region (a site, e.g. ``basket_1_contain_region``) or object.
    """

    predicate: str
    obj: str
    target: str


def parse_libero_goal(goal_state: Sequence[Sequence[str]]) -> LiberoGoal:
    """The object and target of a LIBERO task from its parsed BDDL ``goal_state``.

    Args:
        goal_state: ``env.parsed_problem["goal_state"]``, e.g.
            ``[["in", "alphabet_soup_1", "basket_1_contain_region"]]``.

    Returns:
        The goal.

    Raises:
        UnsupportedGoalError: for goals with several predicates, negations or predicates
            other than ``in`` / ``on`` (drawers, stoves, ...), naming what was found.

    Examples:
        >>> parse_libero_goal([["On", "bowl_1", "plate_1"]]).predicate
        'on'
        >>> try:
        ...     parse_libero_goal([["open", "drawer_1"]])
        ... except UnsupportedGoalError as err:
        ...     print(str(err)[:52])
        the scripted expert handles one ('in' | 'on', object
    """
    goal = [list(map(str, p)) for p in goal_state]
    if len(goal) != 1 or len(goal[0]) != 3 or goal[0][0].lower() not in ("in", "on"):
        raise UnsupportedGoalError(
            "the scripted expert handles one ('in' | 'on', object, target) goal predicate "
            f"(LIBERO-Object's and LIBERO-Spatial's pick-and-place), got {goal}"
        )
    predicate, obj, target = goal[0]
    return LiberoGoal(predicate=predicate.lower(), obj=obj, target=target)


def rotation_error(target: np.ndarray, current: np.ndarray) -> np.ndarray:
    """World-frame axis-angle rotation that turns ``current`` into ``target``.

    robosuite's OSC applies a delta rotation on the left (``R_goal = R(delta) @ R_current``),
    so this is the axis-angle of ``target @ current.T``.

    Args:
        target: [3, 3] rotation matrix.
        current: [3, 3] rotation matrix.

    Returns:
        float64 [3]: unit axis times the angle in [0, pi] (radians).

    Examples:
        >>> np.round(rotation_error(np.eye(3), np.eye(3)), 6).tolist()
        [0.0, 0.0, 0.0]
    """
    r = np.asarray(target, dtype=np.float64) @ np.asarray(current, dtype=np.float64).T
    cos = np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)
    angle = float(np.arccos(cos))
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    norm = np.linalg.norm(axis)
    if angle < 1e-8:
        return np.zeros(3)
    if norm < 1e-8:  # angle ~ pi: the axis is the dominant column of r + I
        sym = (r + np.eye(3)) / 2.0
        axis = sym[:, int(np.argmax(np.diag(sym)))]
        norm = np.linalg.norm(axis)
    return axis / norm * angle


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _wrap_half_turn(angle: float) -> float:
    """An angle modulo pi in [-pi/2, pi/2] (a parallel gripper is symmetric under a half turn)."""
    return float((angle + np.pi / 2) % np.pi - np.pi / 2)


# ------------------------------------------------------------------ the expert
class Phase(enum.Enum):
    """The expert's phases, in order (``REGRASP`` goes back to ``APPROACH``)."""

    APPROACH = "approach"  # above the object at carry height, fingers turned across it
    DESCEND = "descend"  # down to the grasp height
    GRASP = "grasp"  # close the gripper, holding still
    LIFT = "lift"  # up to carry height (checks the object came along)
    REGRASP = "regrasp"  # open and go back up (the object stayed down)
    TRANSPORT = "transport"  # above the target at carry height
    LOWER = "lower"  # down into the target
    RELEASE = "release"  # open the gripper
    RETREAT = "retreat"  # up and away until the task succeeds


@dataclasses.dataclass(frozen=True)
class ExpertConfig:
    """Tuning of :class:`ScriptedLiberoExpert` (metres, control steps).

    Attributes:
        gain: proportional gain from position error to commanded displacement.
        max_speed: largest translation action (1 = 0.05 m per step).
        max_rotation: largest rotation action (1 = 0.5 rad per step).
        position_tolerance: a waypoint is reached within this distance.
        carry_clearance: the held object's bottom clears the target's top by this much.
        min_carry_height: lowest end-effector height while moving between waypoints, above
            the table (the goal object's resting bottom when the episode starts).
        grasp_depth: grasp this far below the object's top (at most half its height).
        close_steps: steps of closing the gripper before lifting.
        open_steps: steps of opening the gripper to release.
        release_height: the held object's bottom above the target region's floor at release.
        lift_check: the object must rise this much with the gripper, or it is re-grasped.
        max_regrasps: re-grasp attempts before the expert gives up (keeps retreating).
        stall_steps: a waypoint is given up (considered reached) after this many steps
            without progress (e.g. the fingers touch the table).
        square_ratio: footprints with a long/short side ratio below this are not turned to.
        max_grasp_width: objects wider than this on their narrow side (bowls: the Panda's
            fingers open to about 0.08 m) are grasped by the rim instead of across the middle.
        rim_inset: the rim grasp point lies this far inside the object's outer edge.
        rim_depth: the rim grasp point lies this far below the object's top.
        rim_clearance: the outer finger of a rim grasp keeps this xy distance from other
            objects (the side of the rim is chosen for it).
        rim_carry_height: ``min_carry_height`` for a rim-grasped object (lower: a bowl held by
            one side pulls the arm over, and high above a table close to the robot the arm
            cannot hold it).
        drop_margin: while carrying, the object's top sinking this much further below the
            gripper than at the grasp counts as dropped (the expert re-grasps it).
    """

    gain: float = 1.0
    max_speed: float = 1.0
    max_rotation: float = 1.0
    position_tolerance: float = 0.01
    carry_clearance: float = 0.04
    min_carry_height: float = 0.2
    grasp_depth: float = 0.03
    close_steps: int = 12
    open_steps: int = 8
    release_height: float = 0.04
    lift_check: float = 0.02
    max_regrasps: int = 2
    stall_steps: int = 15
    square_ratio: float = 1.15
    max_grasp_width: float = 0.07
    rim_inset: float = 0.01
    rim_depth: float = 0.02
    rim_clearance: float = 0.03
    rim_carry_height: float = 0.12
    drop_margin: float = 0.04


class ScriptedLiberoExpert:
    """A phase-machine pick-and-place expert for LIBERO from privileged simulator poses.

    Call :meth:`reset` after each env reset (it reads the goal and the scene), then
    :meth:`act` once per control step; it reads the current simulation state each time and
    returns the next 7-D action in LIBERO's convention (gripper -1 open, +1 close).

    Args:
        env: a :class:`~mpcot_rl.envs.LiberoEnv` with ``gripper_convention="libero"``, or
            LIBERO's own ``OffScreenRenderEnv`` (anything whose ``.env`` or ``._env.env`` is
            LIBERO's problem env with ``sim``, ``parsed_problem``, ``objects_dict``).
        config: tuning (:class:`ExpertConfig`).

    Raises:
        UnsupportedGoalError: at :meth:`reset`, for a goal it cannot script.
        ValueError: for a LiberoEnv that does not use LIBERO's gripper convention.

    Examples:
        >>> import torch
        >>> from mpcot_rl.envs import LiberoEnv
        >>> env = LiberoEnv("libero_object", 0, image_size=128)  # doctest: +SKIP
        >>> expert = ScriptedLiberoExpert(env)  # doctest: +SKIP
        >>> td = env.reset(init_state_id=0)  # doctest: +SKIP
        >>> expert.reset()  # doctest: +SKIP
        >>> td["action"] = torch.as_tensor(expert.act(), dtype=torch.float32)  # doctest: +SKIP
        >>> td = env.step(td)["next"]  # doctest: +SKIP
    """

    def __init__(self, env: Any, config: ExpertConfig | None = None) -> None:
        if getattr(env, "gripper_convention", "libero") != "libero":
            raise ValueError(
                "ScriptedLiberoExpert acts in LIBERO's gripper convention; build the env with "
                f"gripper_convention='libero' (got {env.gripper_convention!r})"
            )
        self._env = env
        self.config = config or ExpertConfig()
        self.phase = Phase.APPROACH
        self.goal: LiberoGoal | None = None
        self.regrasps = 0
        self.rim_grasp = False  # the current grasp is on the object's rim (a bowl)
        self.trace: list[str] = []
        self._table_z = 0.0  # the goal object's resting bottom at reset (the table)
        self._phase_steps = 0
        self._best = np.inf  # closest distance to the current waypoint so far
        self._since_best = 0  # steps without getting closer (a stall ends the waypoint)

    # ------------------------------------------------------------------ simulator access
    @property
    def problem(self) -> Any:
        """LIBERO's problem env (robosuite ``MujocoEnv``); its ``sim`` changes at each reset."""
        inner = getattr(self._env, "_env", self._env)
        return getattr(inner, "env", inner)

    def _eef(self) -> tuple[np.ndarray, np.ndarray]:
        data = self.problem.sim.data
        return data.get_site_xpos(_EEF_SITE).copy(), data.get_site_xmat(_EEF_SITE).copy()

    def _closing_axis(self) -> np.ndarray:
        """World xy direction in which the fingers close (from the finger bodies)."""
        data = self.problem.sim.data
        axis = data.get_body_xpos(_FINGERS[0]) - data.get_body_xpos(_FINGERS[1])
        axis = axis[:2]
        return axis / max(np.linalg.norm(axis), 1e-9)

    def _body_points(self, name: str) -> np.ndarray:
        """World corners of the collision-geom boxes of object ``name`` (its body subtree)."""
        problem = self.problem
        model, data = problem.sim.model._model, problem.sim.data._data
        root = int(problem.obj_body_id[name])
        bodies = {root}
        for b in range(model.nbody):  # bodies are listed after their parents
            if int(model.body_parentid[b]) in bodies and b != 0:
                bodies.add(b)
        signs = np.array(list(itertools.product((-1.0, 1.0), repeat=3)))  # [8, 3]
        points = []
        for g in range(model.ngeom):
            if int(model.geom_bodyid[g]) not in bodies:
                continue
            if not (model.geom_contype[g] or model.geom_conaffinity[g]):
                continue  # visual-only mesh
            center, half = model.geom_aabb[g, :3], model.geom_aabb[g, 3:]
            local = center + signs * half  # [8, 3] in the geom frame
            points.append(data.geom_xpos[g] + local @ data.geom_xmat[g].reshape(3, 3).T)
        if not points:
            raise ValueError(f"object {name!r} has no collision geometry in the simulation")
        return np.concatenate(points)  # [8 G, 3]

    def _object_box(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        points = self._body_points(name)
        return points.min(0), points.max(0)

    def _footprint(self, name: str) -> tuple[np.ndarray, float, float]:
        """The object's xy footprint: unit vector across its narrow side, narrow and long width."""
        xy = self._body_points(name)[:, :2]
        xy = xy - xy.mean(0)
        _, vectors = np.linalg.eigh(xy.T @ xy)  # ascending eigenvalues
        narrow, long = vectors[:, 0], vectors[:, 1]
        return narrow, float(np.ptp(xy @ narrow)), float(np.ptp(xy @ long))

    def _narrow_axis(self, name: str) -> np.ndarray | None:
        """World xy unit vector across the object's narrow side; ``None`` for round/square."""
        narrow, width_narrow, width_long = self._footprint(name)
        if width_long < self.config.square_ratio * width_narrow:
            return None
        return narrow

    def _rim_direction(self, name: str, center: np.ndarray, radius: float) -> np.ndarray:
        """World xy unit vector from ``center`` to the side of the rim to grasp.

        Of eight directions, taken from the robot's side (-x, the shortest reach) outwards, the
        first whose outer finger (just outside the rim) clears every other object's box by
        ``rim_clearance`` in xy; when none does, the one with the largest clearance.
        """
        boxes = [self._object_box(o) for o in self.problem.objects_dict if o != name]
        lows = np.array([lo[:2] for lo, _ in boxes]).reshape(-1, 2)  # [O, 2]
        highs = np.array([hi[:2] for _, hi in boxes]).reshape(-1, 2)
        best, best_clearance = np.array([-1.0, 0.0]), -np.inf
        for step in (0, 1, -1, 2, -2, 3, -3, 4):  # -x, then turning away from it
            angle = np.pi + step * np.pi / 4
            u = np.array([np.cos(angle), np.sin(angle)])
            finger = center + (radius + 0.03) * u
            gaps = np.maximum(np.maximum(lows - finger, finger - highs), 0.0)  # [O, 2]
            clearance = float(np.linalg.norm(gaps, axis=1).min(initial=np.inf))
            if clearance >= self.config.rim_clearance:
                return u
            if clearance > best_clearance:
                best, best_clearance = u, clearance
        return best

    def _target_region(self) -> tuple[np.ndarray, float, float]:
        """Target centre (xy), floor height and top height of the goal's target.

        A region site (``basket_1_contain_region``) gives its box; when the site belongs to a
        movable object (the basket), that object's geometry widens it to the object's rim and
        floor. An object target (``on``) gives its footprint centre and its top as the floor.
        """
        problem, goal = self.problem, self.goal
        assert goal is not None  # reset() sets it
        sim = problem.sim
        if goal.target in getattr(problem, "object_sites_dict", {}):
            center = sim.data.get_site_xpos(goal.target).copy()
            half_height = float(sim.model.site_size[sim.model.site_name2id(goal.target)][2])
            floor, top = center[2] - half_height, center[2] + half_height
            parent = getattr(problem.object_sites_dict[goal.target], "parent_name", None)
            if parent in problem.objects_dict:
                lo, hi = self._object_box(parent)
                top, floor = max(top, float(hi[2])), min(floor, float(lo[2]) + 0.01)
            return center[:2], float(floor), float(top)
        if goal.target in problem.objects_dict:
            lo, hi = self._object_box(goal.target)
            return (lo[:2] + hi[:2]) / 2.0, float(hi[2]), float(hi[2])
        raise UnsupportedGoalError(
            f"goal target {goal.target!r} is neither a region site nor an object of the scene"
        )

    # ------------------------------------------------------------------ the phase machine
    def reset(self) -> None:
        """Read the goal and plan the waypoints for a new episode (after the env's reset)."""
        problem = self.problem
        self.goal = parse_libero_goal(problem.parsed_problem["goal_state"])
        if self.goal.obj not in problem.objects_dict:
            raise UnsupportedGoalError(
                f"goal object {self.goal.obj!r} is not a movable object of the scene "
                f"({sorted(problem.objects_dict)})"
            )
        self.phase = Phase.APPROACH
        self.regrasps = 0
        self.trace = []
        self._phase_steps = 0
        self._best = np.inf
        self._since_best = 0
        self._table_z = float(self._object_box(self.goal.obj)[0][2])
        self._plan_grasp()

    def _plan_grasp(self) -> None:
        cfg = self.config
        lo, hi = self._object_box(self.goal.obj)
        self._object_lo_z, self._object_hi_z = float(lo[2]), float(hi[2])
        height = float(hi[2] - lo[2])
        center_xy = (lo[:2] + hi[:2]) / 2.0
        _, width_narrow, _ = self._footprint(self.goal.obj)
        self.rim_grasp = width_narrow > cfg.max_grasp_width
        if self.rim_grasp:
            # a bowl: the fingers straddle the wall on one side, closing along the radius
            across = self._rim_direction(self.goal.obj, center_xy, width_narrow / 2.0)
            self._grasp_xy = center_xy + (width_narrow / 2.0 - cfg.rim_inset) * across
            self._grasp_z = float(hi[2] - min(cfg.rim_depth, height / 2.0))
        else:
            self._grasp_xy = center_xy
            self._grasp_z = float(hi[2] - min(cfg.grasp_depth, height / 2.0))
            across = self._narrow_axis(self.goal.obj)
        _, rot = self._eef()
        yaw = 0.0
        if across is not None:
            closing = self._closing_axis()
            yaw = _wrap_half_turn(
                np.arctan2(across[1], across[0]) - np.arctan2(closing[1], closing[0])
            )
        self._grasp_rotation = _rot_z(yaw) @ rot
        center, floor, top = self._target_region()
        # the grasp point goes where the object's centre is to go, shifted by the grasp offset
        self._target_xy = center + (self._grasp_xy - center_xy)
        hold = self._grasp_z - self._object_lo_z  # grasp point above the object's bottom
        lowest = self._table_z + (cfg.rim_carry_height if self.rim_grasp else cfg.min_carry_height)
        self._carry_z = max(lowest, top + cfg.carry_clearance + hold)
        self._release_z = floor + cfg.release_height + hold

    def _set_phase(self, phase: Phase) -> None:
        self.trace.append(f"{self.phase.value}:{self._phase_steps}")
        self.phase = phase
        self._phase_steps = 0
        self._best = np.inf
        self._since_best = 0

    def _move(
        self, target: np.ndarray, rotation: np.ndarray, gripper: float
    ) -> tuple[np.ndarray, bool]:
        """The action towards ``target``/``rotation`` and whether the waypoint is reached."""
        cfg = self.config
        pos, rot = self._eef()
        error = target - pos
        distance = float(np.linalg.norm(error))
        move = np.clip(cfg.gain * error / _TRANSLATION_SCALE, -cfg.max_speed, cfg.max_speed)
        turn = rotation_error(rotation, rot)
        spin = np.clip(turn / _ROTATION_SCALE, -cfg.max_rotation, cfg.max_rotation)
        if distance < self._best - 1e-3:
            self._best, self._since_best = distance, 0
        else:
            self._since_best += 1
        reached = (distance < cfg.position_tolerance and np.linalg.norm(turn) < 0.05) or (
            self._since_best >= cfg.stall_steps
        )
        return np.concatenate([move, spin, [gripper]]), bool(reached)

    def _dropped(self) -> bool:
        """The carried object's top fell further below the gripper than at the grasp.

        The top (not the bottom) is compared: a bowl held by its rim tilts, and its far edge
        sinks, while the rim in the fingers stays with them.
        """
        pos, _ = self._eef()
        _, hi = self._object_box(self.goal.obj)
        return float(pos[2] - hi[2]) > self._grasp_z - self._object_hi_z + self.config.drop_margin

    def act(self) -> np.ndarray:
        """The next action (float64 [7], LIBERO's convention) from the current simulation."""
        if self.goal is None:
            raise RuntimeError("call reset() after the env's reset, before act()")
        cfg = self.config
        self._phase_steps += 1
        grasp_rot = self._grasp_rotation
        above_object = np.array([*self._grasp_xy, self._carry_z])
        if self.phase is Phase.APPROACH:
            pos, _ = self._eef()
            # rise first when low, then go over: no sweep through the other objects
            target = (
                above_object
                if pos[2] > self._carry_z - 0.05
                else np.array([*pos[:2], self._carry_z])
            )
            action, reached = self._move(target, grasp_rot, _GRIPPER_OPEN)
            if reached and target is above_object:
                self._set_phase(Phase.DESCEND)
            elif reached:
                self._best, self._since_best = np.inf, 0
            return action
        if self.phase is Phase.DESCEND:
            action, reached = self._move(
                np.array([*self._grasp_xy, self._grasp_z]), grasp_rot, _GRIPPER_OPEN
            )
            if reached:
                self._set_phase(Phase.GRASP)
            return action
        if self.phase is Phase.GRASP:
            action, _ = self._move(
                np.array([*self._grasp_xy, self._grasp_z]), grasp_rot, _GRIPPER_CLOSE
            )
            action[:6] = 0.0
            if self._phase_steps >= cfg.close_steps:
                self._set_phase(Phase.LIFT)
            return action
        if self.phase is Phase.LIFT:
            pos, _ = self._eef()
            action, reached = self._move(
                np.array([*pos[:2], self._carry_z]), grasp_rot, _GRIPPER_CLOSE
            )
            action[:2] = 0.0
            lo, _ = self._object_box(self.goal.obj)
            lifted = lo[2] > self._object_lo_z + cfg.lift_check
            if pos[2] > self._grasp_z + 2 * cfg.lift_check + 0.02 and not lifted:
                self._set_phase(Phase.REGRASP)
            elif reached:
                self._set_phase(Phase.TRANSPORT)
            return action
        if self.phase is Phase.REGRASP:
            pos, _ = self._eef()
            action, _ = self._move(np.array([*pos[:2], self._carry_z]), grasp_rot, _GRIPPER_OPEN)
            if self._phase_steps >= cfg.open_steps:
                self.regrasps += 1
                if self.regrasps > cfg.max_regrasps:
                    self._set_phase(Phase.RETREAT)
                else:
                    self._plan_grasp()
                    self._set_phase(Phase.APPROACH)
            return action
        above_target = np.array([*self._target_xy, self._carry_z])
        if self.phase in (Phase.TRANSPORT, Phase.LOWER) and self._dropped():
            self._set_phase(Phase.REGRASP)  # it slipped out on the way: pick it up again
            return self.act()
        if self.phase is Phase.TRANSPORT:
            action, reached = self._move(above_target, grasp_rot, _GRIPPER_CLOSE)
            if reached:
                self._set_phase(Phase.LOWER)
            return action
        if self.phase is Phase.LOWER:
            action, reached = self._move(
                np.array([*self._target_xy, self._release_z]), grasp_rot, _GRIPPER_CLOSE
            )
            if reached:
                self._set_phase(Phase.RELEASE)
            return action
        if self.phase is Phase.RELEASE:
            pos, _ = self._eef()
            action, _ = self._move(pos, grasp_rot, _GRIPPER_OPEN)
            action[:6] = 0.0
            if self._phase_steps >= cfg.open_steps:
                self._set_phase(Phase.RETREAT)
            return action
        # RETREAT: straight up, gripper open, until the env reports success or the step limit
        pos, _ = self._eef()
        action, _ = self._move(np.array([*pos[:2], self._carry_z]), grasp_rot, _GRIPPER_OPEN)
        return action


# ------------------------------------------------------------------ recording
_PLACEHOLDER_FRAME = np.zeros((2, 2, 3), dtype=np.uint8)  # 1 px: numpy keeps flipped strides


class _NoCameraLibero:
    """LIBERO's ``OffScreenRenderEnv`` built without cameras, with a tiny placeholder frame
    where TorchRL's wrapper reads one (dropped again by :class:`_StateOnlyLiberoEnv`)."""

    def __init__(self, env: Any) -> None:
        self._wrapped = env

    def __getattr__(self, name: str) -> Any:
        return getattr(self._wrapped, name)

    @staticmethod
    def _fill(obs: dict) -> dict:
        return {**obs, "agentview_image": _PLACEHOLDER_FRAME}

    def reset(self) -> dict:
        return self._fill(self._wrapped.reset())

    def set_init_state(self, init_state: np.ndarray) -> dict:
        return self._fill(self._wrapped.set_init_state(init_state))

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, dict]:
        obs, reward, done, info = self._wrapped.step(action)
        return self._fill(obs), reward, done, info


@functools.cache
def _state_only_env_class() -> type:
    from mpcot_rl.envs.libero import LiberoEnv

    class _StateOnlyLiberoEnv(LiberoEnv):
        """:class:`LiberoEnv` that renders nothing: the same keys minus the two images."""

        def __init__(self, task_suite: str, task_id: int, **kwargs: Any) -> None:
            kwargs["env_kwargs"] = {"use_camera_obs": False, "has_offscreen_renderer": False}
            super().__init__(task_suite, task_id, wrist_image=False, **kwargs)

        def _build_env(self, *args: Any, **kwargs: Any) -> Any:
            return _NoCameraLibero(super()._build_env(*args, **kwargs))

        def _make_specs(self, env: Any) -> None:
            super()._make_specs(env)
            del self.observation_spec["observation", "image"]

        def _read_obs(self, obs: dict, *, success: bool) -> TensorDictBase:
            out = super()._read_obs(obs, success=success)
            out.del_(("observation", "image"))
            return out

    return _StateOnlyLiberoEnv


def make_recording_env(
    suite: str,
    task_id: int,
    *,
    images: bool = True,
    image_size: int = 128,
    max_steps: int | None = None,
) -> Any:
    """The :class:`~mpcot_rl.envs.LiberoEnv` the demonstrations are recorded through.

    Args:
        suite: a LIBERO suite name.
        task_id: task index in the suite.
        images: render the agent-view and wrist cameras; ``False`` builds LIBERO without
            cameras or an off-screen renderer (physics and state only, several times faster)
            and the outputs lack the two image keys.
        image_size: side of the square images.
        max_steps: policy steps per episode (``None``: the suite's protocol limit).

    Returns:
        A LiberoEnv (LIBERO's gripper convention, the protocol's 10 settle steps).
    """
    from mpcot_rl.envs.libero import LiberoEnv

    kwargs: dict[str, Any] = {"image_size": image_size, "max_episode_steps": max_steps}
    if images:
        return LiberoEnv(suite, task_id, wrist_image=True, **kwargs)
    return _state_only_env_class()(suite, task_id, **kwargs)


@dataclasses.dataclass
class EpisodeOutcome:
    """What happened in one scripted episode (written next to it as ``outcome.json``).

    Attributes:
        seed: the fixed initial state's index (the ``seed`` of the stored rows).
        ok: the task succeeded within the step limit.
        reason: ``"ok"``, ``"no_success"`` or ``"expert_error"``.
        message: details (the phase trace, or the exception).
        steps: control steps taken (settle steps excluded).
        seconds: wall-clock seconds of the episode (reset included).
        regrasps: re-grasp attempts.
        phases: ``"phase:steps"`` for each finished phase, in order.
        instruction: the task's language instruction.
    """

    seed: int
    ok: bool
    reason: str
    message: str = ""
    steps: int = 0
    seconds: float = 0.0
    regrasps: int = 0
    phases: list[str] = dataclasses.field(default_factory=list)
    instruction: str = ""


_NEXT_KEYS = ("reward", "success", "terminated", "truncated", "done")


def run_scripted_episode(
    env: Any, expert: ScriptedLiberoExpert, init_state_id: int
) -> tuple[EpisodeOutcome, TensorDict | None]:
    """Run the expert for one episode from a fixed initial state and record every step.

    Args:
        env: from :func:`make_recording_env` (or any :class:`~mpcot_rl.envs.LiberoEnv`);
            the episode ends at success or at the env's ``max_episode_steps``.
        expert: the expert bound to ``env``.
        init_state_id: which of the task's fixed initial states to start from.

    Returns:
        ``(outcome, steps)``: ``steps`` is a flat ``[T]`` TensorDict (observation before each
        action, the action, ``("next", ...)`` flags, ``"frame"``, ``"seed"``, ``"is_init"``,
        ``("privileged", "sim_state")``; no ``"episode"`` and no instruction, which the
        consolidation adds) for a successful episode, ``None`` otherwise.
    """
    start = time.perf_counter()
    td = env.reset(init_state_id=int(init_state_id))
    expert.reset()
    rows = []
    success = False
    for _ in range(int(env.max_episode_steps)):
        sim_state = np.asarray(expert.problem.sim.get_state().flatten(), dtype=np.float32)
        action = torch.as_tensor(expert.act(), dtype=torch.float32).clamp(-1.0, 1.0)
        td.set("action", action)
        out = env.step(td)
        nxt = out.get("next")
        row = out.select("observation", "init_state_id", "action")
        for key in _NEXT_KEYS:
            row.set(("next", key), nxt.get(key))
        row.set(("privileged", "sim_state"), torch.from_numpy(sim_state))
        rows.append(row)
        if bool(nxt.get("done").item()):
            success = bool(nxt.get("success").item())
            break
        td = nxt
    seconds = time.perf_counter() - start
    trace = [*expert.trace, f"{expert.phase.value}:{expert._phase_steps}"]
    outcome = EpisodeOutcome(
        seed=int(init_state_id),
        ok=success,
        reason="ok" if success else "no_success",
        message="" if success else f"no success in {len(rows)} steps; phases {trace}",
        steps=len(rows),
        seconds=round(seconds, 3),
        regrasps=expert.regrasps,
        phases=trace,
        instruction=str(env.instruction),
    )
    if not success:
        return outcome, None
    steps = torch.stack(rows).contiguous()
    n = steps.shape[0]
    steps.set("frame", torch.arange(n, dtype=torch.int64))
    steps.set("seed", torch.full((n,), int(init_state_id), dtype=torch.int64))
    is_init = torch.zeros(n, 1, dtype=torch.bool)
    is_init[0] = True
    steps.set("is_init", is_init)
    return outcome, steps


# ------------------------------------------------------------------ demo sets
@dataclasses.dataclass(frozen=True)
class LiberoDemoConfig:
    """What identifies a scripted LIBERO demo set; a resumed run must match ``config.json``.

    Attributes:
        suite: LIBERO suite name.
        task_id: task index in the suite.
        obs_mode: ``"rgb"`` (agent-view and wrist images) or ``"state"`` (no images).
        image_size: side of the square images (rgb mode).
        max_steps: policy steps per episode before it counts as failed.
        init_state_start: first fixed initial state attempted.
    """

    suite: str
    task_id: int
    obs_mode: str
    image_size: int
    max_steps: int
    init_state_start: int = 0

    def to_json(self) -> dict[str, Any]:
        """JSON-ready dict, with the source and the format version."""
        return {
            "source": "libero_scripted",
            **dataclasses.asdict(self),
            "format_version": DEMO_FORMAT_VERSION,
        }


def _check_args(
    suite: str,
    task_id: int,
    num_episodes: int,
    image_size: int,
    init_state_start: int,
    max_steps: int | None,
    max_attempts: int | None,
) -> Any:
    from mpcot_rl.envs.libero import SUITES, check_task_id

    if suite not in SUITES:
        raise ValueError(
            f"unknown LIBERO suite {suite!r}; allowed: {list(SUITES)} (the scripted expert is "
            f"tested on {list(SCRIPTED_SUITES)})"
        )
    protocol = check_task_id(suite, task_id)
    for name, value, low in (
        ("num_episodes", num_episodes, 1),
        ("image_size", image_size, 16),
        ("init_state_start", init_state_start, 0),
        ("max_steps", max_steps, 1),
        ("max_attempts", max_attempts, 1),
    ):
        if value is None:
            continue
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise ValueError(f"{name} must be an int >= {low}, got {value!r}")
    if not init_state_start < protocol.trials_per_task:
        raise ValueError(
            f"init_state_start {init_state_start} is out of range: {suite} tasks have "
            f"{protocol.trials_per_task} fixed initial states (0..{protocol.trials_per_task - 1})"
        )
    return protocol


def generate_libero_demos(
    suite: str,
    task_id: int,
    num_episodes: int,
    out: str | os.PathLike[str],
    *,
    images: bool = True,
    image_size: int = 128,
    init_state_start: int = 0,
    max_attempts: int | None = None,
    max_steps: int | None = None,
    overwrite: bool = False,
    progress: bool = True,
    expert_config: ExpertConfig | None = None,
) -> dict[str, Any]:
    """Generate (or complete) a demo set of scripted, successful LIBERO episodes.

    Initial states ``init_state_start, init_state_start + 1, ...`` of the task are attempted in
    order (one episode each, in this process: one simulator at a time) until ``num_episodes``
    succeeded or ``max_attempts`` were tried; failed episodes are dropped and counted.

    Args:
        suite: LIBERO suite (``"libero_object"`` or ``"libero_spatial"``; other suites work
            where the goal is one ``in`` / ``on`` predicate, untested).
        task_id: task index in the suite.
        num_episodes: successful episodes to store.
        out: demo-set folder; an existing one made with the same settings is resumed.
        images: record the agent-view and wrist images (``obs_mode="rgb"``); ``False``
            renders nothing (``obs_mode="state"``, several times faster).
        image_size: side of the square images.
        init_state_start: first fixed initial state to attempt.
        max_attempts: most initial states tried in total (earlier runs included); default:
            every remaining one (``50 - init_state_start``).
        max_steps: policy steps per episode; default: the suite's evaluation limit (280 for
            LIBERO-Object), so every stored demonstration fits the protocol's episodes.
        overwrite: delete an existing demo set at ``out`` first.
        progress: show a tqdm progress bar.
        expert_config: tuning of the expert (not part of the resume check).

    Returns:
        The demo set's metadata (also in ``<out>/metadata.json``); ``counts`` has the
        attempted, stored and dropped episodes, ``success_rate`` stored / attempted,
        ``seconds_per_episode`` this run's mean.

    Raises:
        ValueError: for a bad suite, task id or count (naming the allowed values), or an
            ``out`` folder that holds something else or other settings.
        UnsupportedGoalError: the task's goal is not a single pick-and-place predicate.
        NoSuccessfulEpisodesError: no attempted episode succeeded (nothing is stored; the
            failures are remembered for a later run).

    Examples:
        >>> meta = generate_libero_demos(  # doctest: +SKIP
        ...     "libero_object", 0, 10, "data/libero_scripted/object0_state", images=False
        ... )
        >>> meta["counts"]["stored"], meta["init_state_ids"][:3]  # doctest: +SKIP
        (10, [0, 1, 2])
    """
    protocol = _check_args(
        suite, task_id, num_episodes, image_size, init_state_start, max_steps, max_attempts
    )
    config = LiberoDemoConfig(
        suite=suite,
        task_id=int(task_id),
        obs_mode="rgb" if images else "state",
        image_size=int(image_size),
        max_steps=int(max_steps or protocol.max_steps),
        init_state_start=int(init_state_start),
    )
    out = Path(out)
    episodes_dir = prepare_episode_folder(out, config.to_json(), overwrite)
    ok, failed = scan_episodes(episodes_dir)
    if ok or failed:
        logger.info("resuming %s: %d episodes done, %d dropped", out, len(ok), len(failed))
    limit = protocol.trials_per_task - init_state_start
    max_attempts = min(max_attempts or limit, limit)
    started = time.perf_counter()
    new: list[dict[str, Any]] = []
    if len(ok) < num_episodes and len(ok) + len(failed) < max_attempts:
        new = _collect(
            config, episodes_dir, ok, failed, num_episodes, max_attempts, progress, expert_config
        )
    elapsed = time.perf_counter() - started
    ok, failed = scan_episodes(episodes_dir)
    meta = _consolidate(out, config, ok, failed, num_episodes, elapsed, new)
    if meta["num_episodes"] < num_episodes:
        logger.warning(
            "only %d of %d episodes succeeded within %d attempted initial states",
            meta["num_episodes"],
            num_episodes,
            max_attempts,
        )
    return meta


def _collect(
    config: LiberoDemoConfig,
    episodes_dir: Path,
    ok: dict[int, dict[str, Any]],
    failed: dict[int, dict[str, Any]],
    num_episodes: int,
    max_attempts: int,
    progress: bool,
    expert_config: ExpertConfig | None,
) -> list[dict[str, Any]]:
    from tqdm.auto import tqdm

    done = set(ok) | set(failed)
    attempts, n_ok = len(done), len(ok)
    results: list[dict[str, Any]] = []
    env = make_recording_env(
        config.suite,
        config.task_id,
        images=config.obs_mode == "rgb",
        image_size=config.image_size,
        max_steps=config.max_steps,
    )
    bar = tqdm(
        total=num_episodes,
        initial=n_ok,
        desc=f"scripted {config.suite} task {config.task_id}",
        unit="ep",
        disable=not progress,
        dynamic_ncols=True,
    )
    try:
        expert = ScriptedLiberoExpert(env, expert_config)
        for index in range(config.init_state_start, env.num_init_states):
            if n_ok >= num_episodes or attempts >= max_attempts:
                break
            if index in done:
                continue
            attempts += 1
            try:
                outcome, steps = run_scripted_episode(env, expert, index)
            except UnsupportedGoalError:
                raise
            except Exception as err:  # one bad episode must not end the run
                outcome = EpisodeOutcome(
                    seed=index, ok=False, reason="expert_error", message=repr(err)
                )
                steps = None
                logger.warning("initial state %d failed with %r", index, err)
            write_episode_outcome(episodes_dir, outcome, steps)
            record = dataclasses.asdict(outcome)
            results.append(record)
            if outcome.ok:
                n_ok += 1
                bar.update(1)
            else:
                logger.info("initial state %d dropped: %s", index, outcome.message)
            bar.set_postfix(dropped=attempts - n_ok, refresh=False)
    finally:
        bar.close()
        env.close()
    return results


def _consolidate(
    out: Path,
    config: LiberoDemoConfig,
    ok: dict[int, dict[str, Any]],
    failed: dict[int, dict[str, Any]],
    num_episodes: int,
    elapsed: float,
    new: list[dict[str, Any]],
) -> dict[str, Any]:
    """Concatenate the first ``num_episodes`` successful episodes into ``<out>/storage``."""
    chosen = sorted(ok)[:num_episodes]
    if not chosen:
        raise NoSuccessfulEpisodesError(
            f"no scripted episode of {config.suite} task {config.task_id} succeeded "
            f"({len(failed)} initial states dropped: "
            f"{dict(Counter(r['reason'] for r in failed.values()))}); nothing to store"
        )
    last = chosen[-1] if len(chosen) == num_episodes else max([*ok, *failed])
    considered = {k: r for k, r in failed.items() if k <= last}
    drops = Counter(r["reason"] for r in considered.values())
    episodes = [TensorDict.load_memmap(out / EPISODES_DIR / f"ep_{k}" / "steps") for k in chosen]
    lengths = [e.shape[0] for e in episodes]
    total = sum(lengths)
    instruction = str(ok[chosen[0]]["instruction"])
    tmp = Path(tempfile.mkdtemp(dir=out, prefix=f".{STORAGE_DIR}."))
    try:
        template = episodes[0][:1].clone()
        template.set("episode", torch.zeros(1, dtype=torch.int64))
        steps = template.expand(total).memmap_like(tmp)
        start = 0
        for index, episode in enumerate(episodes):
            n = episode.shape[0]
            part = episode.to_tensordict()
            part.set("episode", torch.full((n,), index, dtype=torch.int64))
            steps[start : start + n] = part
            start += n
        steps.unlock_().set("language_instruction", NonTensorStack.from_list([instruction] * total))
        steps.memmap_()
        attempted = len(chosen) + sum(drops.values())
        seconds = [r["seconds"] for r in new if r["ok"]]
        meta = {
            **{k: v for k, v in config.to_json().items() if k != "format_version"},
            "task": config.suite,
            "task_name": f"{config.suite}/{config.task_id}",
            "instruction": instruction,
            "control_mode": CONTROL_MODE,
            "gripper_convention": "libero",
            "image_size": config.image_size if config.obs_mode == "rgb" else None,
            "image_orientation": "rotated 180 degrees (LiberoEnv's flip_image=True)",
            "state_dim": int(steps.get(("observation", "state")).shape[-1]),
            "action_dim": int(steps.get("action").shape[-1]),
            "recorder": "mpcot_rl.envs.LiberoEnv",
            "expert": "mpcot_rl.collectors.libero_expert.ScriptedLiberoExpert",
            "num_episodes": len(chosen),
            "counts": {
                "requested": num_episodes,
                "stored": len(chosen),
                "attempted": attempted,
                "planned_ok": attempted,
                "dropped": sum(drops.values()),
                "dropped_by_reason": dict(sorted(drops.items())),
            },
            "success_rate": len(chosen) / attempted,
            "seeds": chosen,
            "init_state_ids": chosen,
            "seed_range": [config.init_state_start, last],
            "seed_convention": (
                "seed = index of the task's fixed initial state (LIBERO's init_states file), "
                "the same states the evaluation protocol runs in order"
            ),
            "episode_length": {
                "mean": total / len(lengths),
                "min": min(lengths),
                "max": max(lengths),
            },
            "eval_horizon": config.max_steps,
            "last_run": {
                "seconds": round(elapsed, 2),
                "new_attempts": len(new),
                "seconds_per_episode": round(sum(seconds) / len(seconds), 3) if seconds else None,
            },
            "versions": {**environment_versions(), **_libero_versions()},
        }
        return finalize_demo_set(out, tmp, steps, meta)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _libero_versions() -> dict[str, str]:
    from importlib import metadata as importlib_metadata

    out = {}
    for name in ("hf-libero", "robosuite", "mujoco"):
        try:
            out[name] = importlib_metadata.version(name)
        except importlib_metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def read_outcomes(out: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """Every attempted episode's outcome in a scripted demo folder, by initial state.

    Args:
        out: the demo-set folder.

    Returns:
        The ``outcome.json`` / ``failed_<k>.json`` records, sorted by initial state.
    """
    records = []
    for path in sorted((Path(out) / EPISODES_DIR).glob("ep_*/outcome.json")):
        records.append(json.loads(path.read_text()))
    for path in sorted((Path(out) / EPISODES_DIR).glob("failed_*.json")):
        records.append(json.loads(path.read_text()))
    return sorted(records, key=lambda r: int(r["seed"]))
