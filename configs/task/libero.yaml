# LIBERO (issue 14): a policy for tasks of one LIBERO suite, from `mpcot demos --task SUITE
# --libero-task N` (scripted, LIBERO-Object) or `mpcot demos --from-lerobot DIR` sets.
# name is the suite (libero_spatial, libero_object, libero_goal, libero_10, libero_90; the task
# index lives in the data); pick it with task.name=..., e.g.
#   mpcot train experiment=libero_cpu task.name=libero_object data.path=DIR
# Evaluate with the standard protocol: mpcot eval CKPT --suite libero_object --tasks N.
name: libero_object
obs_mode: rgb
control_mode: libero_osc           # 7-D OSC_POSE deltas + gripper (LIBERO's sign: -1 opens)
num_demos: 50
action_interface: relative_ee      # C_h(a) = cumulative sum of relative actions
normalization: mean_std
