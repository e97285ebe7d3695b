# PickCube: Grasp a cube and move it to a goal position.
# control_mode mirrors the task registry (mpcot_rl.envs.tasks) and ManiSkill's baselines.
name: PickCube
obs_mode: state
control_mode: pd_ee_delta_pos
num_demos: 100
action_interface: relative_ee      # C_h(a) = cumulative sum of relative actions
# The behaviour-cloning recipe that generalises from 100 demos, selected on validation seeds
# 5000-5049 (README "Measured", notes/baseline_calibration.md): task-relative features, their
# change since the previous step, input noise, z-scored actions, full demos (cutting them after
# success keeps success_once but halves success_at_end: the policy never learns to stay).
state_features: pickcube_relative
state_history: true
input_noise: 0.1
trim_after_success: null
normalization: mean_std
