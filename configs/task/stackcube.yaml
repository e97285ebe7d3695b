# StackCube: Stack the red cube on the green cube.
# control_mode mirrors the task registry (mpcot_rl.envs.tasks) and ManiSkill's baselines.
name: StackCube
obs_mode: state
control_mode: pd_ee_delta_pos
num_demos: 100
action_interface: relative_ee      # C_h(a) = cumulative sum of relative actions
# PickCube's behaviour-cloning recipe carried over unchanged (no StackCube-specific tuning):
# task-relative features (cube A/B, TCP), change since the previous step, input noise, trimming.
state_features: stackcube_relative
state_history: true
input_noise: 0.1
trim_after_success: 2
