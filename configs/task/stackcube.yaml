# StackCube: Stack the red cube on the green cube.
# control_mode mirrors the task registry (mpcot_rl.envs.tasks) and ManiSkill's baselines.
name: StackCube
obs_mode: state
control_mode: pd_ee_delta_pos
num_demos: 100
action_interface: relative_ee      # C_h(a) = cumulative sum of relative actions
# The behaviour-cloning recipe, selected on validation seeds 5000-5049 (README, "Measured"):
# task-relative features (cube A/B, TCP), change since the previous step and input noise as for
# PickCube; but the demos keep their post-success tail (StackCube succeeds only once the gripper
# has released cube A, so the release must stay in the data) and actions are z-scored.
state_features: stackcube_relative
state_history: true
input_noise: 0.1
trim_after_success: null
normalization: mean_std
