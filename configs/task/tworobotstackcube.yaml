# TwoRobotStackCube: Bimanual stacking, absolute joints.
# control_mode mirrors the task registry (mpcot_rl.envs.tasks) and ManiSkill's baselines.
name: TwoRobotStackCube
obs_mode: state
control_mode: pd_joint_pos
num_demos: 100
action_interface: absolute_joint   # C_h(a) = N(a_h): no cumulative sum
