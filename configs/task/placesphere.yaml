# PlaceSphere: Pick up a sphere and place it in a bin.
# control_mode mirrors the task registry (mpcot_rl.envs.tasks) and ManiSkill's baselines.
name: PlaceSphere
obs_mode: state
control_mode: pd_ee_delta_pos
num_demos: 100
action_interface: relative_ee      # C_h(a) = cumulative sum of relative actions
