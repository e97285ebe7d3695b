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

# Every node is typed in mpcot_rl/config_schema.py (DataNode, LossNode, OptimNode, ...) with its
# defaults and what each key means; the lines here are only this recipe's interpolations.
data:
  path: data/${task.name}-${task.control_mode}   # folder written by `mpcot demos`
  trim_after_success: ${oc.select:task.trim_after_success,null}  # keep N steps after first success

# policy and reasoner: every PolicyConfig field exists here with the dataclass default
# (mpcot_rl/policy.py documents each one: dim 512, horizon 8, tau 0.7, code_scale 0.02, ...);
# the lines below are only where this training recipe differs from it, or reads the task.
policy:
  backbone_hidden: 512  # recipe (dataclass: 256)
  backbone_layers: 3    # recipe (dataclass: 2)
  head_hidden: 512      # recipe (dataclass: null = dim)
  image_size: 128       # recipe (dataclass: null = as the env gives them); vision_language only
  image_shift: 4        # recipe (dataclass: 0): random shift of up to 4 px in training (DrQ)
  state_features: ${oc.select:task.state_features,null}  # task-relative features (mpcot_rl.features)
  state_history: ${oc.select:task.state_history,false}    # + change since the previous env step
  input_noise: ${oc.select:task.input_noise,0.0}          # train-time noise on standardised inputs
  normalization: ${oc.select:task.normalization,min_max}  # actions: min_max ([-1, 1]) | mean_std

reasoner:
  jitter_scale: 0.01    # recipe (dataclass: null = code_scale / 2); the paper leaves it unstated
  compute_dropout: true # recipe (dataclass: false): training draws K_hat <= K, M_hat <= M per step
  bypass_prob: 0.1      # recipe (dataclass: 0): P(a compute-dropout step is the (0, 1) bypass)
