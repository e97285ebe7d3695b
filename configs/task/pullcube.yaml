# PullCube: Pull a cube onto a goal region.
# control_mode mirrors the task registry (mpcot_rl.envs.tasks) and ManiSkill's baselines.
name: PullCube
obs_mode: state
control_mode: pd_ee_delta_pos
num_demos: 100
action_interface: relative_ee      # C_h(a) = cumulative sum of relative actions
