# @package _global_
# A pixel policy on CPU (issue 10): the front and wrist cameras at 64 px, ManiSkill's rgb-mode
# proprioceptive state (qpos, qvel, TCP pose and the task's non-visual inputs such as PickCube's
# goal position), the instruction through FiLM; random shifts of up to 4 px in training.
# Train on a rendered set (`mpcot demos --render-from STATE_SET --out DIR --image-size 64`):
#   mpcot train experiment=rgb_cpu task=pickcube model=direct data.path=DIR
task:
  obs_mode: rgb
policy:
  backbone: vision_language
  image_size: 64
  image_shift: 4
  conv_channels: [16, 32, 64, 64]
  state_features: null    # task-relative feature sets read privileged object poses
  state_history: false
  input_noise: 0.0
  dim: 128
  backbone_hidden: 256
  head_hidden: 256
  head_blocks: 1
  instruction_dim: 32
data:
  seq_len: 2              # each sample decodes 2 control steps (RL returns run over these)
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
  episodes: 20
