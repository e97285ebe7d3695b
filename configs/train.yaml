# mpcot train: defaults follow the paper's Table I where it states them.
# Compose with overrides, e.g.  mpcot train task=stackcube model=direct optim.steps=2000
#                          or   mpcot train experiment=tiny_cpu
defaults:
  - task: pickcube
  - model: mpcot
  - ablation: full
  - _self_
  - optional experiment: null

seed: 0
device: auto            # auto | cpu | cuda | cuda:N
num_threads: 1          # torch CPU threads; these small models step fastest on one core, and
                        # multi-threaded matmuls stall badly when the cores are shared
out_dir: runs/${task.name}-${model.name}${ablation.suffix}

data:
  path: data/${task.name}-${task.control_mode}   # folder written by `mpcot demos`
  seq_len: 4            # T control steps per training sequence (returns run over these)
  stride: 8             # env steps between consecutive control steps (= executed chunk length)
  val_fraction: 0.1     # episodes held out for the validation loss (never evaluation seeds)
  max_episodes: null    # use only the first N demonstrations (low-data studies); null: all
  trim_after_success: ${oc.select:task.trim_after_success,null}  # keep N steps after first success

policy:
  backbone: state       # state | vision_language | vlm
  dim: 512              # latent width d
  horizon: 8            # H: action chunk length (8 in simulation)
  backbone_hidden: 512
  backbone_layers: 3
  state_features: ${oc.select:task.state_features,null}  # task-relative features (mpcot_rl.features)
  state_history: ${oc.select:task.state_history,false}    # + change since the previous env step
  input_noise: ${oc.select:task.input_noise,0.0}          # train-time noise on standardised inputs
  normalization: ${oc.select:task.normalization,min_max}  # actions: min_max ([-1, 1]) | mean_std
  head_hidden: 512
  head_blocks: 2
  instruction_dim: 64
  image_size: 128       # vision_language backbone only
  vlm_path: null        # vlm backbone only: local folder with transformers weights
  lora_rank: 32         # vlm backbone only (paper: LoRA r=32); 0 disables LoRA

reasoner:
  tau: 0.7
  code_scale: 0.02      # sigma_e (paper); with code_scale_mode=relative: code / context RMS
  code_scale_mode: absolute  # absolute (paper) | relative (codes scaled by the context's RMS)
  jitter_scale: 0.01    # per-step training jitter std (the paper leaves it unstated; see README)
  dropout: 0.1          # refiner dropout; one mask per state, shared by its M paths
  compute_dropout: true # training draws K_hat <= K, M_hat <= M per step
  bypass_prob: 0.1      # P(a compute-dropout step is the (0, 1) bypass): the checkpoint decodes at (0, 1)

loss:               # the reward weights, lambda_RL, lambda_div and aggregation come from `ablation`
  gamma_div: null       # null -> d / 4 (paper) | median (median pairwise squared path distance) | a number
  lambda_bc: 1.0        # L1 BC on the decoded aggregate
  lambda_wta: 0.0       # winner-takes-all: L1 of the best branch + scorer CE to the winner (0: off)
  physical_units: true  # action/endpoint rewards on translation (rotation) in m (rad); gripper apart
  beta_grip: 1.0        # weight of the gripper reward (with physical_units)
  gamma: 0.9            # return discount over the T control steps (unstated in the paper)
  rl_objective: exact   # exact expectation over the M paths | reinforce (one sampled path)
  evaluator: privileged # privileged | vlm | none (progress reward off when none)
  evaluator_path: null  # vlm evaluator: local folder with a transformers VL model

optim:
  lr: 5.0e-4
  lr_final: 5.0e-5
  decay_steps: 100000   # linear decay from lr to lr_final over this many steps (Table I: 100K)
  steps: 150000
  batch_size: 64        # sequences per step
  weight_decay: 0.0
  grad_clip: 1.0

logger:
  backend: csv          # csv | tensorboard
  log_every: 50

checkpoint:
  every: 1000           # steps between checkpoints (written atomically)
  resume: true          # continue from out_dir/checkpoint.pt when it exists

eval:
  every: 0              # steps between evaluations during training (0: only at the end)
  episodes: 50
  workers: 2
  budget: null          # (K, M) used for periodic evaluation; null -> model.inference_budget
