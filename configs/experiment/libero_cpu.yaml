# @package _global_
# A pixel policy for one LIBERO task on CPU (issue 14): agent-view and wrist images, LIBERO's
# 8-D proprioceptive state, the instruction through FiLM, random shifts of up to 4 px. LIBERO
# has no privileged progress evaluator here (loss.evaluator=none) and periodic evaluation runs
# ManiSkill tasks only (eval.every=0): evaluate with `mpcot eval CKPT --suite SUITE --tasks N`.
#   mpcot demos --task libero_object --libero-task 0 --seed-start 25 --num-episodes 25 \
#       --obs-mode rgb --image-size 64 --out DIR
#   mpcot train experiment=libero_cpu model=direct data.path=DIR
defaults:
  - override /task: libero
policy:
  backbone: vision_language
  image_size: 64          # the evaluation renders at this size; collect the set at it too
  image_shift: 4
  conv_channels: [16, 32, 64, 64]
  state_features: null
  state_history: false    # the LIBERO protocol runner feeds the current state only
  input_noise: 0.0
  dim: 128
  backbone_hidden: 256
  head_hidden: 256
  head_blocks: 1
  instruction_dim: 32
loss:
  evaluator: none
data:
  seq_len: 2
optim:
  steps: 3000
  decay_steps: 3000
  batch_size: 32
  lr: 1.0e-3
  lr_final: 1.0e-4
num_threads: 2
logger:
  log_every: 50
checkpoint:
  every: 500
eval:
  every: 0
  episodes: 0
