# mpcot train: defaults follow the paper's Table I where it states them.
# Compose with overrides, e.g.  mpcot train task=stackcube model=direct optim.steps=2000
#                          or   mpcot train experiment=tiny_cpu
defaults:
  - mpcot_train_schema  # policy / reasoner typed from PolicyConfig (mpcot_rl.config_schema)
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

# policy and reasoner: every PolicyConfig field exists here with the dataclass default
# (mpcot_rl/policy.py documents each one: dim 512, horizon 8, tau 0.7, code_scale 0.02, ...);
# the lines below are only where this training recipe differs from it, or reads the task.
policy:
  backbone_hidden: 512  # recipe (dataclass: 256)
  backbone_layers: 3    # recipe (dataclass: 2)
  head_hidden: 512      # recipe (dataclass: null = dim)
  image_size: 128       # recipe (dataclass: null = as the env gives them); vision_language only
  state_features: ${oc.select:task.state_features,null}  # task-relative features (mpcot_rl.features)
  state_history: ${oc.select:task.state_history,false}    # + change since the previous env step
  input_noise: ${oc.select:task.input_noise,0.0}          # train-time noise on standardised inputs
  normalization: ${oc.select:task.normalization,min_max}  # actions: min_max ([-1, 1]) | mean_std

reasoner:
  jitter_scale: 0.01    # recipe (dataclass: null = code_scale / 2); the paper leaves it unstated
  compute_dropout: true # recipe (dataclass: false): training draws K_hat <= K, M_hat <= M per step
  bypass_prob: 0.1      # recipe (dataclass: 0): P(a compute-dropout step is the (0, 1) bypass)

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
