# PullCubeTool: Use an L-shaped tool to pull a cube toward the robot.
# control_mode mirrors the task registry (mpcot_rl.envs.tasks) and ManiSkill's baselines.
name: PullCubeTool
obs_mode: state
control_mode: pd_ee_delta_pose
num_demos: 100
action_interface: relative_ee      # C_h(a) = cumulative sum of relative actions
