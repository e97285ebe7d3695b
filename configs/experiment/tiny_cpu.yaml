# @package _global_
# A laptop-sized run: small widths, few steps, quick evaluation. Finishes in minutes on 2 cores.
policy:
  dim: 128
  backbone_hidden: 256
  backbone_layers: 2
  head_hidden: 256
  head_blocks: 1
  instruction_dim: 32
optim:
  steps: 3000
  decay_steps: 3000
  batch_size: 64
  lr: 1.0e-3
  lr_final: 1.0e-4
logger:
  log_every: 50
checkpoint:
  every: 500
eval:
  every: 0
  episodes: 20
