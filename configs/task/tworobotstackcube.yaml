# TwoRobotStackCube: Bimanual stacking, absolute joints.
# control_mode mirrors the task registry (mpcot_rl.envs.tasks) and ManiSkill's baselines.
name: TwoRobotStackCube
obs_mode: state
control_mode: pd_joint_pos
num_demos: 100
action_interface: absolute_joint   # C_h(a) = N(a_h): no cumulative sum
# The state recipe, by analogy with PickCube's validated one (not tuned on this task): the raw
# ManiSkill state (no task-relative feature set), its change since the previous step, input
# noise, z-scored actions. Demos: the scripted pair of mpcot_rl.collectors.bimanual_expert.
state_features: null
state_history: true
input_noise: 0.1
normalization: mean_std
