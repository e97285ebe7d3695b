"""A vision-language progress evaluator (Qwen3-VL class, transformers) with the paper's prompt.

The model sees the current front and wrist images and a text prompt with the task instruction,
the success condition, the current robot state and one candidate trajectory, and answers
``{"progress": x}``. Decoding is greedy (no sampling) with at most 32 new tokens; an answer that is
not exactly that JSON object is invalid, a number outside [0, 1] is clipped. All candidates of a
state share its images and are scored in batches; no call scores the current state by itself.

Weights are only read from a local folder (``local_files_only=True``); nothing is downloaded.
"""

from __future__ import annotations

import json
import logging
import math
import re
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from .base import EvaluatorInputs, PerStateEvaluator, register_evaluator

__all__ = [
    "ANCHORS",
    "QwenVLInputBuilder",
    "VLMProgressEvaluator",
    "build_system_prompt",
    "build_user_prompt",
    "format_ee_delta_trajectory",
    "format_joint_trajectory",
    "format_robot_state",
    "parse_progress",
]

logger = logging.getLogger(__name__)

#: The five anchor levels the prompt explains (DESIGN.md, paper section III-C).
ANCHORS: tuple[tuple[float, str], ...] = (
    (0.0, "no useful progress or likely failure"),
    (0.25, "a small correct movement"),
    (0.5, "meaningful partial completion"),
    (0.75, "near completion"),
    (1.0, "the success condition is expected to hold"),
)

_ANSWER = '{"progress": <number between 0.0 and 1.0>}'


def build_system_prompt(action_description: str | None = None) -> str:
    """The fixed instructions: what to estimate, the anchors, the trajectory conventions.

    Args:
        action_description: the action convention in words (the task registry's
            ``ActionConvention.description``), appended when given.
    """
    anchors = "; ".join(f"{v:g} = {text}" for v, text in ANCHORS)
    text = (
        "You evaluate candidate robot action trajectories. Estimate the expected task "
        "completion after the robot executes the whole candidate trajectory from the current "
        "state shown in the images; judge task progress, not the size of the motion. Consider "
        "whether the actions come in a sensible order, whether contact or a grasp is plausible, "
        "and the gripper state. Use these anchor levels: "
        f"{anchors}. Trajectories are relative end-effector actions in the robot base frame: "
        "dx, dy, dz translations in metres; droll, dpitch, dyaw rotation increments in radians; "
        "gripper command -1 = close, 1 = open. cumulative_translation is the sum of the "
        "translations, final_gripper_state the last step's gripper command. For absolute-joint "
        "robots the trajectory is given as per-arm end-effector positions (metres) and "
        "orientations (quaternion wxyz) with gripper commands. "
        f"Answer only with the JSON object {_ANSWER}."
    )
    if action_description:
        text += f" Native action convention of this robot: {action_description}."
    return text


def _strip_period(text: str) -> str:
    return text.strip().rstrip(".")


def build_user_prompt(
    instruction: str, success_condition: str, robot_state: str, trajectory: str
) -> str:
    """The paper's compact user prompt, fields in its order.

    Examples:
        >>> print(build_user_prompt("pick up the cube", "the cube is lifted", "tcp at origin", "none"))
        TASK INSTRUCTION: pick up the cube. SUCCESS CONDITION: the cube is lifted. CURRENT ROBOT STATE: tcp at origin. CANDIDATE TRAJECTORY: none. Estimate the expected task progress after executing the complete candidate trajectory from the attached current observation images. Return only: {"progress": <number between 0.0 and 1.0>}.
    """  # noqa: E501
    return (
        f"TASK INSTRUCTION: {_strip_period(instruction)}. "
        f"SUCCESS CONDITION: {_strip_period(success_condition)}. "
        f"CURRENT ROBOT STATE: {_strip_period(robot_state)}. "
        f"CANDIDATE TRAJECTORY: {_strip_period(trajectory)}. "
        "Estimate the expected task progress after executing the complete candidate trajectory "
        f"from the attached current observation images. Return only: {_ANSWER}."
    )


def _fmt(values: Sequence[float], digits: int = 4) -> str:
    return "[" + ", ".join(f"{v:+.{digits}f}" for v in values) + "]"


def _gripper_word(g: float) -> str:
    return "close" if g < 0 else "open"


def format_robot_state(tcp_pose: Tensor, gripper_opening: float | None = None) -> str:
    """Current end-effector position, orientation and gripper state in words.

    Args:
        tcp_pose: ``[7]`` TCP position (m) and quaternion (wxyz) in the robot base/world frame.
        gripper_opening: finger gap in metres (Panda: qpos[7] + qpos[8]), if known.

    Examples:
        >>> format_robot_state(torch.tensor([0.1, 0.0, 0.2, 0.0, 1.0, 0.0, 0.0]), 0.08)
        'end-effector position [+0.1000, +0.0000, +0.2000] m, orientation (quaternion wxyz) [+0.0000, +1.0000, +0.0000, +0.0000], gripper open (0.080 m gap)'
    """  # noqa: E501
    pose = tcp_pose.detach().double().cpu().tolist()
    text = (
        f"end-effector position {_fmt(pose[:3])} m, orientation (quaternion wxyz) {_fmt(pose[3:])}"
    )
    if gripper_opening is not None:
        state = "open" if gripper_opening > 0.01 else "closed"
        text += f", gripper {state} ({gripper_opening:.3f} m gap)"
    return text


def format_ee_delta_trajectory(
    chunk: Tensor,
    *,
    layout: Sequence[str],
    translation_scale: float,
    rotation_scale: float | None = None,
) -> str:
    """A relative end-effector chunk as denormalised 7-D steps plus summary fields.

    Every step is written as ``dx, dy, dz`` (m), ``droll, dpitch, dyaw`` (rad; 0 when the control
    mode holds the orientation) and the gripper command, followed by ``cumulative_translation``
    and ``final_gripper_state``.

    Args:
        chunk: ``[H, A]`` in env action units (normalised to [-1, 1] by ManiSkill).
        layout: names of the action dims (the registry's ``ActionConvention.layout``).
        translation_scale: metres per unit action.
        rotation_scale: radians per unit action, for modes with rotation dims.

    Examples:
        >>> chunk = torch.tensor([[0.1, 0.0, -0.2, 1.0], [0.1, 0.0, -0.2, -1.0]])
        >>> print(format_ee_delta_trajectory(chunk, layout=("dx", "dy", "dz", "gripper"),
        ...                                  translation_scale=0.1))
        step 1: [dx, dy, dz, droll, dpitch, dyaw, gripper] = [+0.0100, +0.0000, -0.0200, +0.0000, +0.0000, +0.0000, +1]; step 2: [dx, dy, dz, droll, dpitch, dyaw, gripper] = [+0.0100, +0.0000, -0.0200, +0.0000, +0.0000, +0.0000, -1]; cumulative_translation = [+0.0200, +0.0000, -0.0400] m; final_gripper_state = -1 (close)
    """  # noqa: E501
    c = chunk.detach().double().cpu()
    idx = {name: i for i, name in enumerate(layout)}
    steps, total = [], [0.0, 0.0, 0.0]
    for h in range(c.shape[0]):
        trans = [float(c[h, idx[k]]) * translation_scale for k in ("dx", "dy", "dz")]
        rot = [
            float(c[h, idx[k]]) * (rotation_scale or 0.0) if k in idx else 0.0
            for k in ("droll", "dpitch", "dyaw")
        ]
        grip = 1 if float(c[h, idx["gripper"]]) >= 0 else -1
        total = [t + d for t, d in zip(total, trans, strict=True)]
        steps.append(
            f"step {h + 1}: [dx, dy, dz, droll, dpitch, dyaw, gripper] = "
            f"{_fmt(trans + rot)[:-1]}, {grip:+d}]"
        )
    final = 1 if float(c[-1, idx["gripper"]]) >= 0 else -1
    return (
        "; ".join(steps)
        + f"; cumulative_translation = {_fmt(total)} m; final_gripper_state = {final:+d} "
        + f"({_gripper_word(final)})"
    )


def format_joint_trajectory(chunk: Tensor, kinematics: Any) -> str:
    """An absolute-joint chunk as per-arm end-effector pose sequences (forward kinematics).

    Args:
        chunk: ``[H, A]`` joint targets (radians) and gripper commands.
        kinematics: a :class:`~mpcot_rl.kinematics.MultiArmKinematics` (or one
            :class:`~mpcot_rl.kinematics.ArmKinematics`).
    """
    arms = (
        kinematics.ee_trajectories(chunk)
        if hasattr(kinematics, "ee_trajectories")
        else [kinematics.ee_trajectory(chunk)]
    )
    parts = []
    for a, traj in enumerate(arms):
        steps = []
        for h in range(chunk.shape[0]):
            grip = "" if traj.gripper is None else f", gripper {float(traj.gripper[h]):+.2f}"
            steps.append(
                f"step {h + 1}: position {_fmt(traj.position[h].tolist())} m, "
                f"orientation {_fmt(traj.quaternion[h].tolist())}{grip}"
            )
        parts.append(f"arm {a + 1}: " + "; ".join(steps))
    return " | ".join(parts)


_JSON_OBJECT = re.compile(r"^\s*(\{.*\})\s*$", re.DOTALL)


def parse_progress(text: str) -> float | None:
    """Parse an answer that is exactly ``{"progress": x}``; clip x to [0, 1]; else ``None``.

    Examples:
        >>> parse_progress('{"progress": 0.6}'), parse_progress(' {"progress": 1.7}\\n')
        (0.6, 1.0)
        >>> parse_progress('The progress is 0.6'), parse_progress(''), parse_progress('{"progress": "high"}')
        (None, None, None)
    """  # noqa: E501
    match = _JSON_OBJECT.match(text or "")
    if match is None:
        return None
    try:
        obj = json.loads(match.group(1))
    except ValueError:
        return None
    if not isinstance(obj, dict) or set(obj) != {"progress"}:
        return None
    value = obj["progress"]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        return None
    return min(1.0, max(0.0, float(value)))


def _qwen_chat_text(system: str, user: str, n_images: int) -> str:
    vision = "<|vision_start|><|image_pad|><|vision_end|>" * n_images
    return (
        f"<|im_start|>system\n{system}<|im_end|>\n"
        f"<|im_start|>user\n{vision}{user}<|im_end|>\n"
        "<|im_start|>assistant\n"
    )


class QwenVLInputBuilder:
    """Turns (system, user, images) prompts into Qwen-VL model inputs.

    With a full transformers processor (``processor``) it delegates to it. Without one (the
    ``Qwen3VLProcessor`` needs torchvision for its video part, which is not installable on CPU-only
    machines) it does the processor's image work itself: the image processor makes
    ``pixel_values`` / ``image_grid_thw``, and each ``<|image_pad|>`` placeholder is expanded to
    ``prod(grid_thw) / merge_size**2`` tokens, as ``Qwen3VLProcessor`` does.

    Args:
        tokenizer: the model's tokenizer.
        image_processor: a Qwen2-VL image processor (e.g. ``Qwen2VLImageProcessorPil``).
        processor: optional full processor (takes precedence).
    """

    image_token = "<|image_pad|>"

    def __init__(
        self, tokenizer: Any = None, image_processor: Any = None, processor: Any = None
    ) -> None:
        if processor is None and (tokenizer is None or image_processor is None):
            raise ValueError("give a processor, or a tokenizer and an image processor")
        self.processor = processor
        self.tokenizer = tokenizer if tokenizer is not None else processor.tokenizer
        self.image_processor = (
            image_processor if image_processor is not None else processor.image_processor
        )
        self.tokenizer.padding_side = "left"  # batched generation continues after the prompt

    def chat_text(self, system: str, user: str, n_images: int) -> str:
        template_owner = self.processor if self.processor is not None else self.tokenizer
        if getattr(template_owner, "chat_template", None):
            messages = [
                {"role": "system", "content": [{"type": "text", "text": system}]},
                {
                    "role": "user",
                    "content": [{"type": "image"}] * n_images + [{"type": "text", "text": user}],
                },
            ]
            return template_owner.apply_chat_template(
                messages, tokenize=False, add_generation_prompt=True
            )
        return _qwen_chat_text(system, user, n_images)

    def __call__(self, texts: list[str], images: list[list[Any]]) -> dict[str, Tensor]:
        flat = [img for row in images for img in row]
        if self.processor is not None:
            return dict(
                self.processor(text=texts, images=flat or None, return_tensors="pt", padding=True)
            )
        vision = dict(self.image_processor(images=flat, return_tensors="pt")) if flat else {}
        if flat:
            merge = int(getattr(self.image_processor, "merge_size", 2))
            counts = iter([int(g.prod()) // merge**2 for g in vision["image_grid_thw"]])
            expanded = []
            for text in texts:
                pieces = text.split(self.image_token)
                out = pieces[0]
                for piece in pieces[1:]:
                    out += "<|placeholder|>" * next(counts) + piece
                expanded.append(out.replace("<|placeholder|>", self.image_token))
            texts = expanded
        enc = self.tokenizer(texts, return_tensors="pt", padding=True)
        return {**dict(enc), **vision}

    def decode(self, ids: Tensor) -> list[str]:
        return self.tokenizer.batch_decode(ids, skip_special_tokens=True)


def _to_hwc(image: Tensor) -> Any:
    img = image.detach().cpu()
    if img.ndim == 3 and img.shape[0] in (1, 3):
        img = img.permute(1, 2, 0)
    return img.contiguous().numpy()


class VLMProgressEvaluator(PerStateEvaluator):
    """Progress from a frozen vision-language model (Qwen3-VL class), one prompt per candidate.

    For each state, every candidate gets the prompt of :func:`build_user_prompt` (after the
    system prompt of :func:`build_system_prompt`) with the front and wrist images attached;
    prompts are generated in batches of ``batch_size`` with greedy decoding and at most
    ``max_new_tokens`` new tokens, and answers are parsed by :func:`parse_progress`
    (invalid when it returns ``None``).

    Keys read: ``("paths", "chunk")`` ``[*B, M, H, A]`` (env action units),
    ``("observation", "image")`` and ``("observation", "wrist_image")`` (uint8 ``[3, h, w]``),
    ``("observation", "state")``; when present, ``"language_instruction"`` (else the
    registry's instruction), ``("privileged", "tcp_pose")`` (the TCP pose; otherwise read from
    the proprioceptive state at ``tcp_slice``) and ``("privileged", "tcp_poses")`` (one pose per
    arm on bimanual tasks).

    Args:
        model: a generation model (``Qwen3VLForConditionalGeneration``), in eval mode.
        inputs: a :class:`QwenVLInputBuilder` for the model.
        task: registry task name: gives the success condition, the instruction fallback and the
            action convention.
        control_mode: the candidates' control mode (``None``: the task's default).
        success_condition: override the registry's success condition text.
        kinematics: for absolute-joint control modes, the per-arm forward kinematics.
        robot_state_fn: override how the current robot state is described
            (``inputs of one state -> str``).
        image_keys: the attached images, in order (front, wrist).
        batch_size: prompts per ``generate`` call.
        max_new_tokens: generation budget (32, as in the paper).
        tcp_slice: where the TCP pose sits in the proprioceptive state (ManiSkill rgb mode:
            qpos 9, qvel 9, then the TCP pose).
    """

    def __init__(
        self,
        model: Any,
        inputs: QwenVLInputBuilder,
        *,
        task: str,
        control_mode: str | None = None,
        success_condition: str | None = None,
        kinematics: Any | None = None,
        robot_state_fn: Callable[[EvaluatorInputs], str] | None = None,
        image_keys: Sequence[Any] = (("observation", "image"), ("observation", "wrist_image")),
        batch_size: int = 8,
        max_new_tokens: int = 32,
        tcp_slice: slice = slice(18, 25),
    ) -> None:
        from mpcot_rl.envs import get_task

        spec = get_task(task)
        self.state_keys = (*image_keys, ("observation", "state"))
        self.optional_keys = (
            "language_instruction",
            ("privileged", "tcp_pose"),
            ("privileged", "tcp_poses"),
        )
        super().__init__()
        self.model = model
        self.builder = inputs
        self.spec = spec
        self.convention = spec.action_convention(control_mode)
        if not self.convention.relative and kinematics is None:
            raise ValueError(
                f"{self.convention.control_mode} needs forward kinematics for the prompt"
            )
        self.kinematics = kinematics
        self.success_condition = success_condition or spec.success_condition
        self.robot_state_fn = robot_state_fn
        self.image_keys = list(image_keys)
        self.batch_size = int(batch_size)
        self.max_new_tokens = int(max_new_tokens)
        self.tcp_slice = tcp_slice
        self.system_prompt = build_system_prompt(self.convention.description)
        self.last_answers: list[str] = []

    @classmethod
    def from_pretrained(
        cls,
        path: str | Path,
        *,
        task: str,
        device: str = "cpu",
        dtype: torch.dtype | None = None,
        **kwargs: Any,
    ) -> VLMProgressEvaluator:
        """Load model, tokenizer and image processor from a local folder (never downloads)."""
        import transformers

        folder = Path(path)
        if not folder.is_dir():
            raise FileNotFoundError(
                f"{folder} is not a local model folder (weights are never downloaded)"
            )
        model = transformers.Qwen3VLForConditionalGeneration.from_pretrained(
            folder, local_files_only=True, dtype=dtype or torch.float32
        ).to(device)
        model.eval()
        try:
            processor = transformers.AutoProcessor.from_pretrained(folder, local_files_only=True)
            builder = QwenVLInputBuilder(processor=processor)
        except Exception as err:  # Qwen3VLProcessor needs torchvision for its video processor
            logger.info("no full processor (%s); using tokenizer + PIL image processor", err)
            tokenizer = transformers.AutoTokenizer.from_pretrained(folder, local_files_only=True)
            image_processor = transformers.Qwen2VLImageProcessorPil.from_pretrained(
                folder, local_files_only=True
            )
            builder = QwenVLInputBuilder(tokenizer, image_processor)
        return cls(model, builder, task=task, **kwargs)

    def robot_state_text(self, one: EvaluatorInputs) -> str:
        """The CURRENT ROBOT STATE field for one state."""
        if self.robot_state_fn is not None:
            return self.robot_state_fn(one)
        state = one[("observation", "state")][0]
        tcps = one.get(("privileged", "tcp_poses"))
        if tcps is not None and tcps.shape[1] > 1:  # bimanual: one pose per arm, left first
            return "; ".join(
                f"arm {i + 1} {format_robot_state(tcps[0, i])}" for i in range(tcps.shape[1])
            )
        tcp = one.get(("privileged", "tcp_pose"))
        tcp_pose = tcp[0] if tcp is not None else state[self.tcp_slice]
        gap = float(state[7] + state[8]) if state.numel() >= 9 else None
        return format_robot_state(tcp_pose, gap)

    def trajectory_text(self, chunk: Tensor) -> str:
        """The CANDIDATE TRAJECTORY field for one ``[H, A]`` chunk."""
        conv = self.convention
        if conv.translation_scale is not None:
            return format_ee_delta_trajectory(
                chunk,
                layout=conv.layout,
                translation_scale=conv.translation_scale,
                rotation_scale=conv.rotation_scale,
            )
        if self.kinematics is None:
            raise ValueError(f"cannot describe {conv.control_mode} candidates without kinematics")
        return format_joint_trajectory(chunk, self.kinematics)

    def prompts(self, one: EvaluatorInputs) -> list[str]:
        """The user prompts of one state's candidates."""
        instruction = one.get("language_instruction", [None])[0] or self.spec.instruction
        state = self.robot_state_text(one)
        cand = one[self.candidates_key][0]  # (M, H, A)
        return [
            build_user_prompt(instruction, self.success_condition, state, self.trajectory_text(c))
            for c in cand
        ]

    @torch.no_grad()
    def score_state(self, inputs: EvaluatorInputs) -> tuple[Tensor, Tensor]:
        user = self.prompts(inputs)
        images = [_to_hwc(inputs[k][0]) for k in self.image_keys]
        texts = [self.builder.chat_text(self.system_prompt, u, len(images)) for u in user]
        answers: list[str] = []
        device = next(self.model.parameters()).device
        for start in range(0, len(texts), self.batch_size):
            batch = texts[start : start + self.batch_size]
            enc = self.builder(batch, [images] * len(batch))
            enc = {k: v.to(device) for k, v in enc.items()}
            out = self.model.generate(
                **enc, do_sample=False, num_beams=1, max_new_tokens=self.max_new_tokens
            )
            answers += self.builder.decode(out[:, enc["input_ids"].shape[1] :])
        self.last_answers = answers
        parsed = [parse_progress(a) for a in answers]
        progress = torch.tensor([p if p is not None else 0.0 for p in parsed])
        valid = torch.tensor([p is not None for p in parsed])
        return progress, valid


@register_evaluator("vlm")
def _build_vlm(task: str, control_mode: str | None, path: str | None) -> torch.nn.Module:
    """The VLM evaluator from local weights, each (state, candidate) scored once."""
    from .cache import CachedEvaluator

    if not path:
        raise ValueError("loss.evaluator=vlm needs loss.evaluator_path (a local model folder)")
    vlm = VLMProgressEvaluator.from_pretrained(path, task=task, control_mode=control_mode)
    return CachedEvaluator(vlm)
